"""`pram baseline`: the hierarchical method on the same reference map and features as PRAM."""
from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path
from typing import Sequence


from .. import PramError
from ..config import BaselineConfig, EvalConfig, PramConfig
from ..datasets.layout import PosedDataset, load_datasets
from ..io_utils import write_json
from ..work import WorkDir
from .hierarchical import HierarchicalLocalizer

logger = logging.getLogger("pram")

def reusable_work(work: WorkDir, datasets: Sequence[PosedDataset], features: str | None = None) -> bool:
    """True when WORK already holds the reference model of exactly these datasets (and features)."""
    if not work.datasets_json.is_file() or not work.features.is_file():
        return False
    try:
        info = work.info()
    except PramError:
        return False
    if [str(Path(d).resolve()) for d in info.datasets] != [str(ds.root.resolve()) for ds in datasets]:
        return False
    if features and features != info.features:
        return False
    return work.has_models()


def ensure_reference_map(datasets: Sequence[PosedDataset], work: WorkDir, features: str | None = None,
                         cfg: PramConfig | None = None,
                         overrides: dict[str, dict] | None = None) -> tuple[PramConfig, float]:
    """Reuse WORK's reference model when it matches, else build it (pram.mapping.build resumes). Returns
    the configuration to localize with (the map's features and matcher, cfg's baseline settings) and the
    seconds spent building. overrides ({section: {key: value}}, the command line's --set) apply on top
    of both the configuration a model is built with and the one a reused model was built with."""
    from ..mapping.build import build_reference_models
    from ..pipeline import config_for
    overrides = overrides or {}
    features = features or overrides.get("features", {}).get("name")
    wanted = features or (cfg.features.name if cfg is not None else None)
    t_build = 0.0
    if reusable_work(work, datasets, wanted):
        logger.info("baseline: reusing the reference model in %s", work.root)
    else:
        if work.map.is_file():  # rebuilding would orphan a finished PRAM map
            raise PramError(f"{work.root} holds a finished map of other datasets or features; the baseline "
                            "would replace its reference model: choose another --out")
        build_cfg = (cfg if cfg is not None else config_for(datasets)).updated(overrides)
        if features:
            build_cfg = build_cfg.updated({"features": {"name": features}})
        t0 = time.perf_counter()
        build_reference_models(datasets, work, build_cfg)
        t_build = time.perf_counter() - t0
    map_cfg = work.config()
    # the map's features and matcher; the baseline settings are the caller's (or today's defaults)
    # (and its evaluation settings: recall thresholds as today's, not as the WORK's were)
    map_cfg = dataclasses.replace(map_cfg, baseline=cfg.baseline if cfg is not None else BaselineConfig(),
                                  evaluation=cfg.evaluation if cfg is not None else EvalConfig())
    return map_cfg.updated(overrides), t_build


def evaluate_hierarchical(loc: HierarchicalLocalizer, datasets: Sequence[PosedDataset], work: WorkDir,
                          cfg: PramConfig | None = None) -> dict:
    """Localize every query of the datasets, write WORK/poses_hierarchical.txt, return METRICS.json."""
    from ..pipeline import evaluate_results, localize_items, query_items
    items = query_items(datasets)
    if not items:
        raise PramError("the datasets list no queries to localize")
    run = localize_items(loc, items, work.poses_hierarchical)
    results = run.results
    metrics = evaluate_results(results, datasets, cfg)
    mb = loc.map_bytes()
    K, D = loc.index.centers.shape
    metrics.update({
        "recognition_precision_at_1": None,
        "map_bytes": int(mb["total"]),
        # HM's map is the reference model: every reconstructed point
        # points3d: SPEC's METRICS.json key, the HM's map points (every reconstructed point)
        "map": {"landmarks": 0, "points3d": mb["num_points3d"], "points3d_reconstructed": mb["num_points3d"], "vrfs": 0,
                "reference_images": mb["num_images"]},
        "map_bytes_parts": mb,
        "timing_ms": run.timing_ms,
        "features": loc.index.features or "",
        "matcher": getattr(loc.matcher, "name", ""),
        "method": "hierarchical",
        "num_retrieved": int(loc.cfg.num_retrieved),
        "global_descriptor": f"VLAD {K} words x {D}-d, intra + power {loc.index.power_norm:g} + L2 normalised",
        "index_build_s": float(loc.index.build_s),
        "failures": {n: r.reason for n, r in results.items() if not r.success},
    })
    return metrics


def run_baseline(dataset_args: Sequence[str | Path], work: WorkDir | Path | str, features: str | None = None,
                 cfg: PramConfig | None = None, overrides: dict[str, dict] | None = None) -> dict:
    """`pram baseline DATASET... --out WORK`: reference model (reused when WORK has it), retrieval index,
    localize every query with the hierarchical method. Writes WORK/poses_hierarchical.txt and
    WORK/metrics_hierarchical.json; returns the METRICS.json dict (method "hierarchical")."""
    datasets = load_datasets(dataset_args)
    work = WorkDir.of(work)
    t0 = time.perf_counter()
    loc_cfg, t_build = ensure_reference_map(datasets, work, features, cfg, overrides)
    loc = HierarchicalLocalizer.from_work(work, loc_cfg)
    t_map = time.perf_counter() - t0
    metrics = evaluate_hierarchical(loc, datasets, work, loc_cfg)
    metrics["map_build_s"] = t_build
    metrics["setup_s"] = t_map - t_build  # load the map, build or load the retrieval index
    metrics["training_s"] = float(loc.index.build_s)  # HM "trains" only its vocabulary
    write_json(work.metrics_hierarchical, metrics)
    return metrics
