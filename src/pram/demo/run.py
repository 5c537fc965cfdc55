"""`pram demo`: generate a scene, map it, train, localize, evaluate and write the report."""
from __future__ import annotations

import logging
import time
from pathlib import Path

from ..config import PramConfig
from ..work import WorkDir
from .scene import generate_scene

logger = logging.getLogger("pram")


def demo_config() -> PramConfig:
    """The paper's values except where a 5-minute budget on 2 CPU cores needs less work. Training is
    bounded by steps (about 2.5 min on 2 free cores) so a busy machine takes longer, not worse."""
    return PramConfig().updated({
        "pairs": {"num_neighbors": 6},
        "train": {"max_steps": 1500},
    })


def run_demo(out: WorkDir | Path | str, seed: int = 0, max_minutes: float | None = 8.0, num_mapping: int = 30,
             num_queries: int = 15, force: bool = False, cfg: PramConfig | None = None,
             model_overrides: dict | None = None) -> dict:
    """cfg: the configuration (default demo_config()); max_minutes None: cfg.train.max_minutes."""
    from ..pipeline import run_pram
    from ..validation import check_map_target
    work = WorkDir.of(out)
    check_map_target(work, force)  # before the scene is generated into it
    t0 = time.perf_counter()
    scene = generate_scene(work.demo_scene, seed=seed, num_mapping=num_mapping, num_queries=num_queries)
    logger.info("scene generated in %.1f s", time.perf_counter() - t0)
    metrics = run_pram([scene], work, preset="cpu", max_minutes=max_minutes, report=True, cfg=cfg or demo_config(),
                       force=force, model_overrides=model_overrides)
    metrics["demo_total_s"] = time.perf_counter() - t0
    from ..io_utils import write_json
    write_json(work.metrics, metrics)
    return metrics
