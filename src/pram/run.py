"""`pram run`: map + train + localize + evaluate, producing METRICS.json."""
from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any, Sequence

from tqdm import tqdm

from . import PramError
from .config import PramConfig
from .datasets.layout import PosedDataset, load_datasets
from .evaluation import pose_errors, pose_metrics
from .io_utils import write_json

logger = logging.getLogger("pram")


def recognition_precision_on_queries(loc, datasets: Sequence[PosedDataset], cfg: PramConfig,
                                     work: Path) -> float | None:
    """Evaluation only: query keypoints labelled from the GT pose (never seen by the localizer) with
    every labelled 3D point of WORK (pruned ones too: they are still on their landmark's surface)."""
    from .recognition.precision import labelled_points, recognition_precision
    points = labelled_points(work)
    correct = total = 0
    for ds in datasets:
        for q in tqdm(ds.queries, desc="recognition precision", unit="img", leave=False):
            if q not in ds.poses:
                continue
            try:
                feats = loc.extractor.extract(ds.read_image(q))
            except PramError:
                continue
            pose = ds.poses[q]
            r = recognition_precision(loc.recognizer, points, feats, ds.cameras[q].K, pose.R, pose.t,
                                      scene=ds.name if len(datasets) > 1 else None,
                                      radius_px=cfg.evaluation.recognition_radius_px,
                                      visibility_neighbors=cfg.evaluation.recognition_visibility_neighbors)
            correct += r["correct"]
            total += r["keypoints"]
    return correct / total if total else None


def evaluate_results(results: dict, datasets: Sequence[PosedDataset]) -> dict:
    from .datasets.layout import Pose
    gt = {ds.prefix + n: p for ds in datasets for n, p in ds.poses.items()}
    queries = [ds.prefix + q for ds in datasets for q in ds.queries]
    est = {n: Pose(r.R, r.t) for n, r in results.items() if r.success}
    return pose_metrics(pose_errors(est, gt, queries))


def localize_and_evaluate(work: Path, datasets: Sequence[PosedDataset], cfg: PramConfig,
                          precision: bool = True) -> tuple[dict, dict, Any]:
    """Localize every query of the datasets with WORK's map and recognizer (WORK/poses.txt), compare
    with GT. Returns (metrics with recall, errors, median timing_ms and recognition precision, the
    per-query results, the Localizer)."""
    from .pipeline import localize_items, query_items
    items = query_items(datasets)
    if not items:
        raise PramError("the datasets list no queries to localize")
    out = localize_items(work, items, Path(work) / "poses.txt", cfg)
    results, loc = out["results"], out["localizer"]
    metrics = evaluate_results(results, datasets)
    metrics["timing_ms"] = out["timing_ms"]
    metrics["recognition_precision_at_1"] = None
    if precision:
        try:
            metrics["recognition_precision_at_1"] = recognition_precision_on_queries(loc, datasets, cfg, work)
        except ImportError:
            pass
    return metrics, results, loc


def run_pram(dataset_args: Sequence[str | Path], work: Path, features: str | None = None,
             landmarks: str | None = None, preset: str = "cpu", max_minutes: float = 15.0,
             report: bool = False, cfg: PramConfig | None = None, skip_existing: bool = True,
             max_steps: int | None = None, force: bool = False, preset_name: str | None = None) -> dict:
    """force: rebuild a WORK that holds a finished map (kept as map.h5.prev) and train afresh."""
    from .pipeline import config_for, map_datasets
    from .recognition.train import train_recognizer
    from .validation import check_map_target, keep_previous, validate_datasets

    check_map_target(work, force)
    datasets = load_datasets(dataset_args)
    validate_datasets(datasets)
    if cfg is None:
        cfg = config_for(datasets, preset_name)
        over: dict = {}
        if features:
            over["features"] = {"name": features}
        if landmarks:
            over["landmarks"] = {"num_landmarks": landmarks if landmarks == "auto" else int(landmarks)}
        cfg = cfg.updated(over) if over else cfg
    work = Path(work)
    if force:
        keep_previous(work / "map.h5")
    t0 = time.perf_counter()
    map_summary = map_datasets(datasets, work, cfg)
    t_map = time.perf_counter() - t0
    t0 = time.perf_counter()
    train_summary = train_recognizer(work, preset=preset, max_minutes=max_minutes, config=cfg.train,
                                     max_steps=max_steps, force=force)
    t_train = time.perf_counter() - t0
    metrics, results, loc = localize_and_evaluate(work, datasets, cfg)
    st = map_summary["map_stats"]
    metrics.update({
        "map_bytes": int(st["map_bytes"]),
        "hierarchical_map_bytes": int(st["hierarchical_map_bytes"]),
        "map": {"landmarks": int(st["landmarks"]), "points3d": int(st["points3d_kept"]), "vrfs": int(st["vrfs"])},
        "features": cfg.features.name,
        "method": "pram",
        "map_build_s": t_map,
        "training_s": t_train,
        "training": {k: v for k, v in train_summary.items() if not isinstance(v, (dict, list))},
        "failures": {n: r.reason for n, r in results.items() if not r.success},
    })
    write_json(work / "metrics.json", metrics)
    if report:
        from .demo.report import write_report
        write_report(work, datasets, results, metrics, loc=loc)
    return metrics
