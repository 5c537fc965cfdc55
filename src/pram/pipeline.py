"""Whole jobs, used by the CLI, the benchmarks and the Python API: map, localize, evaluate, run.

The stages themselves live in their packages (the reference models in pram.mapping, the landmark map in
pram.landmarks, training in pram.recognition, localization in pram.localization, metrics in
pram.evaluation); this module only chains them over a WORK folder (pram.work.WorkDir), which the
entry points open once (`WorkDir.of`: a path or an open WorkDir) and pass down. Configuration arrives
complete: command-line overrides are applied by the CLI (or the caller) before a job starts.
"""
from __future__ import annotations

import logging
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from tqdm import tqdm

from . import PramError
from .config import PramConfig, preset_config
from .datasets.layout import PosedDataset, load_datasets, read_queries_with_intrinsics
from .datasets.prepare import detect_preset
from .engine.base import Engine
from .evaluation.metrics import pose_errors, pose_metrics
from .geometry import Camera
from .io_utils import read_json, write_json
from .localization.base import LocalizationResult, median_timings
from .memory import peak_rss_mb
from .posefile import write_poses
from .work import WorkDir

logger = logging.getLogger("pram")

QueryItem = tuple[str, Path, Camera]  # (name in pose files and metrics, image file, camera)


def detect_preset_for(datasets: Sequence[PosedDataset]) -> str | None:
    """The preset the datasets were tagged with by `pram data prepare` (pram.json); one for all."""
    presets = {detect_preset(ds.root) for ds in datasets} - {None}
    if len(presets) > 1:
        raise PramError(f"datasets with different presets given together: {sorted(presets)}")
    return presets.pop() if presets else None


def config_for(datasets: Sequence[PosedDataset], preset: str | None = None) -> PramConfig:
    """The configuration of a job on these datasets: `preset` or the datasets' own, else the defaults."""
    return preset_config(preset or detect_preset_for(datasets))


# map -----------------------------------------------------------------------------------------
def map_datasets(datasets: Sequence[PosedDataset], work: WorkDir | Path | str, cfg: PramConfig,
                 engine: Engine | None = None) -> dict:
    """`pram map`: reference models (extraction and matching on `engine`, default in this process), then
    the landmark map. Returns the summary."""
    from .landmarks.build import build_landmark_map
    from .mapping.build import build_reference_models

    work = WorkDir.of(work)
    t0 = time.perf_counter()
    summary = build_reference_models(datasets, work, cfg, engine)
    t1 = time.perf_counter()
    stats = build_landmark_map(work.load_scene_models(), work.features, work, cfg.landmarks,
                               cfg.features.name)
    summary["timings_s"]["landmarks"] = time.perf_counter() - t1
    summary["peak_rss_mb"]["landmarks"] = peak_rss_mb()  # this process's peak so far, after each stage
    summary["timings_s"]["total"] = time.perf_counter() - t0
    stats["metric"] = all(s.get("metric", True) for s in summary["scenes"].values())
    write_json(work.map_stats, stats)
    summary["map_stats"] = stats
    write_json(work.map_summary, summary)
    return summary


def _set_metric(work: WorkDir, metric: bool) -> None:
    """Whether the map's unit is the metre, in map_stats.json and datasets.json."""
    for path in (work.map_stats, work.datasets_json):
        if path.is_file():
            d = read_json(path)
            d["metric"] = metric
            write_json(path, d)


def scale_to_known_distance(work: WorkDir | Path | str, cfg: PramConfig, a: str, b: str, metres: float) -> float:
    """Scale WORK's SfM model so that the camera centres of images a and b are `metres` apart, then
    rebuild the landmark map from it (the map becomes metric). Returns the scale factor."""
    from .landmarks.build import build_landmark_map
    from .mapping.scale import scale_reference_model
    work = WorkDir.of(work)
    factor = scale_reference_model(work, a, b, metres)
    build_landmark_map(work.load_scene_models(), work.features, work, cfg.landmarks, cfg.features.name)
    return factor


def map_prepared(datasets: Sequence[PosedDataset], made: Path | None, work: WorkDir, cfg: PramConfig, *,
                 imported: bool = False, metric: bool = False, known_distance: str | None = None,
                 force: bool = False, engine: Engine | None = None) -> dict:
    """`pram map` on datasets from datasets.own.checked_datasets (own place or posed datasets); the
    dataset folder made in WORK is removed again if the map fails (nothing half-made is left looking
    finished). force: the finished map WORK holds is kept as map.h5.prev. known_distance: --scale."""
    from .mapping.scale import parse_known_distance
    from .validation import keep_previous
    known = parse_known_distance(known_distance) if known_distance else None
    if force:
        keep_previous(work.map)
    try:
        summary = map_datasets(datasets, work, cfg, engine)
        if known:
            factor = scale_to_known_distance(work, cfg, *known)
            summary["map_stats"] = read_json(work.map_stats)
            for s in summary["scenes"].values():
                s["metric"], s["scale_factor"] = True, factor
            _set_metric(work, True)
            summary["map_stats"]["metric"] = True
    except BaseException:
        if made is not None:
            shutil.rmtree(made, ignore_errors=True)
        raise
    if imported:
        for s in summary["scenes"].values():
            s["method"] = "triangulation (poses of the imported COLMAP model)"
            s["metric"] = metric
        if not metric and not known:
            _set_metric(work, False)
            summary["map_stats"]["metric"] = False
    summary["dataset"] = str(made) if made else None
    write_json(work.map_summary, summary)
    return summary


def map_own_place(inputs: Sequence[str | Path], work: WorkDir | Path | str, cfg: PramConfig | None = None, *,
                  sfm: bool = False, camera: str | None = None, colmap: str | Path | None = None,
                  images: str | Path | None = None, metric: bool = False,
                  known_distance: str | None = None, force: bool = False, engine: Engine | None = None) -> dict:
    """`pram map` for every kind of input (the Python API of the command), with its checks: a WORK
    holding a finished map is only rebuilt with force, and bad inputs fail before any work."""
    from .datasets.own import checked_datasets
    work = WorkDir.of(work)
    datasets, made = checked_datasets(inputs, work, force=force, sfm=sfm, camera=camera, colmap=colmap,
                                      images=images)
    return map_prepared(datasets, made, work, cfg or config_for(datasets), imported=colmap is not None,
                        metric=metric, known_distance=known_distance, force=force, engine=engine)


# localize ------------------------------------------------------------------------------------
def query_items(datasets: Sequence[PosedDataset]) -> list[QueryItem]:
    """(prefixed name, image path, camera) of every query of the datasets."""
    return [(ds.prefix + q, ds.image_path(q), ds.cameras[q]) for ds in datasets for q in ds.queries]


def items_from_list(queries_file: Path, images_dir: Path) -> list[QueryItem]:
    cams = read_queries_with_intrinsics(queries_file)
    if not Path(images_dir).is_dir():
        raise PramError(f"image folder not found: {images_dir}")
    if not cams:
        raise PramError(f"{queries_file} lists no queries")
    return [(n, Path(images_dir) / n, c) for n, c in cams.items()]


@dataclass
class LocalizationRun:
    results: dict[str, LocalizationResult]
    timing_ms: dict[str, float]  # median per query and stage

    @property
    def num_localized(self) -> int:
        return sum(r.success for r in self.results.values())


def localize_items(localizer, items: Sequence[QueryItem], out: Path | str) -> LocalizationRun:
    """Localize queries with a loaded localizer (PRAM or HM) and write the pose file of the localized
    ones."""
    results = localizer.localize_many(items)
    write_poses(out, {n: r.pose for n, r in results.items() if r.success})
    return LocalizationRun(results, median_timings(results.values(), localizer.stages))


def localize_on_engine(engine: Engine, work: WorkDir, items: Sequence[QueryItem], out: Path | str,
                       cfg: PramConfig | None = None) -> LocalizationRun:
    """Localize queries with WORK's map and recognizer on the engine's workers (pram.localization.batch)
    and write the pose file of the localized ones."""
    from .localization.base import STAGES
    from .localization.batch import localize_on
    results = localize_on(engine, work, items, cfg or work.config())
    logger.info("localize: localized %d of %d queries on %s", sum(r.success for r in results.values()),
                len(results), engine.name)
    write_poses(out, {n: r.pose for n, r in results.items() if r.success})
    return LocalizationRun(results, median_timings(results.values(), STAGES))


def localize_work(work: WorkDir | Path | str, items: Sequence[QueryItem], out: Path | str,
                  cfg: PramConfig | None = None, engine: Engine | None = None) -> LocalizationRun:
    """`pram localize`: WORK's map and recognizer, queries -> pose file (on `engine`: default in this
    process)."""
    from .localization.localizer import Localizer
    if engine is not None and not engine.is_local:
        return localize_on_engine(engine, WorkDir.of(work), items, out, cfg)
    return localize_items(Localizer.from_work(work, cfg), items, out)


# evaluate ------------------------------------------------------------------------------------
def evaluate_results(results: dict[str, LocalizationResult], datasets: Sequence[PosedDataset],
                     cfg: PramConfig | None = None) -> dict:
    """Pose accuracy of the results against the datasets' GT (METRICS.json's accuracy part)."""
    gt = {ds.prefix + n: p for ds in datasets for n, p in ds.poses.items()}
    queries = [ds.prefix + q for ds in datasets for q in ds.queries]
    est = {n: r.pose for n, r in results.items() if r.success}
    thresholds = (cfg or PramConfig()).evaluation.thresholds
    metrics = pose_metrics(pose_errors(est, gt, queries), thresholds)
    gts = [str((ds.root / "gt").resolve()) for ds in datasets]
    metrics["gt"] = gts[0] if len(gts) == 1 else gts
    return metrics


def recognition_precision_on_queries(loc, results: dict[str, LocalizationResult],
                                     datasets: Sequence[PosedDataset], cfg: PramConfig, work: WorkDir) -> float | None:
    """Evaluation only: the keypoints the localizer extracted, labelled from the query's GT pose (never
    seen by the localizer) with every labelled 3D point of WORK (pruned ones too: they are still on their
    landmark's surface)."""
    from .recognition.labels import labelled_points
    points = labelled_points(work)
    correct = total = 0
    for ds in datasets:
        for q in tqdm(ds.queries, desc="recognition precision", unit="img", leave=False):
            r = results.get(ds.prefix + q)
            if q not in ds.poses or r is None or r.features is None:
                continue
            p = query_recognition_precision(loc, points, r.features, ds, q, cfg,
                                            scene=ds.name if len(datasets) > 1 else None)
            correct += p["correct"]
            total += p["keypoints"]
    return correct / total if total else None


def query_recognition_precision(loc, points, features, ds: PosedDataset, name: str, cfg: PramConfig,
                                scene: str | None = None) -> dict:
    """recognition.precision.recognition_precision of one query of `ds` (its GT pose and intrinsics),
    with the evaluation's label radius and visibility and the localizer's recognizer and token sets."""
    from .recognition.precision import recognition_precision
    pose = ds.poses[name]
    return recognition_precision(loc.recognizer, points, features, ds.cameras[name].K, pose.R, pose.t, scene=scene,
                                 radius_px=cfg.evaluation.recognition_radius_px,
                                 visibility_neighbors=cfg.evaluation.recognition_visibility_neighbors,
                                 max_tokens=loc.cfg.recognition_max_keypoints)


def localize_and_evaluate(work: WorkDir | Path | str, datasets: Sequence[PosedDataset], cfg: PramConfig,
                          precision: bool = True, engine: Engine | None = None
                          ) -> tuple[dict, dict[str, LocalizationResult], Any]:
    """Localize every query of the datasets with WORK's map and recognizer (WORK/poses.txt; on `engine`,
    default in this process), compare with GT. Returns (metrics with recall, errors, median timing_ms and
    recognition precision, the per-query results, the Localizer)."""
    from .localization.localizer import Localizer
    work = WorkDir.of(work)
    items = query_items(datasets)
    if not items:
        raise PramError("the datasets list no queries to localize")
    loc = Localizer.from_work(work, cfg)  # here too for the recognition precision and the report
    if engine is not None and not engine.is_local:
        run = localize_on_engine(engine, work, items, work.poses, cfg)
    else:
        run = localize_items(loc, items, work.poses)
    metrics = evaluate_results(run.results, datasets, cfg)
    metrics["timing_ms"] = run.timing_ms
    metrics["recognition_precision_at_1"] = (
        recognition_precision_on_queries(loc, run.results, datasets, cfg, work) if precision else None)
    return metrics, run.results, loc


# run -----------------------------------------------------------------------------------------
def add_run_metrics(metrics: dict, results: dict, map_stats: dict, train_summary: dict, cfg: PramConfig,
                    map_build_s: float | None, training_s: float | None) -> dict:
    """What `pram run` adds to localize_and_evaluate's metrics: map size, training and failures."""
    st = map_stats
    metrics.update({
        "map_bytes": int(st["map_bytes"]),
        "hierarchical_map_bytes": int(st["hierarchical_map_bytes"]),
        # points3d: SPEC's METRICS.json key, the map's points (those kept for landmark-wise matching)
        "map": {"landmarks": int(st["landmarks"]), "points3d": int(st["points3d_kept"]),
                "points3d_kept": int(st["points3d_kept"]),
                "points3d_stored": int(st.get("points3d_stored", st["points3d_kept"])), "vrfs": int(st["vrfs"])},
        "features": cfg.features.name,
        "method": "pram",
        "map_build_s": map_build_s,
        "training_s": training_s,
        "training": {k: v for k, v in train_summary.items() if not isinstance(v, (dict, list))},
        "failures": {n: r.reason for n, r in results.items() if not r.success},
    })
    return metrics


def run_pram(datasets: Sequence[PosedDataset] | Sequence[str | Path], work: WorkDir | Path | str,
             cfg: PramConfig | None = None,
             preset: str = "cpu", max_minutes: float | None = None, max_steps: int | None = None,
             report: bool = False, force: bool = False, model_overrides: dict[str, Any] | None = None,
             engine: Engine | None = None) -> dict:
    """`pram run`: map + train + localize + evaluate; writes WORK/metrics.json (and WORK/report.html).
    A WORK that holds a finished map is only rebuilt with force (the old map kept as map.h5.prev).
    model_overrides: recognizer settings over the preset's (TrainOptions.model_overrides). engine: where
    extraction, matching, training and localization run (default: in this process)."""
    from .recognition.train import TrainOptions, train_config, train_recognizer
    from .validation import check_map_target, keep_previous, validate_datasets

    if not datasets:
        raise PramError("no dataset given")
    work = WorkDir.of(work)
    check_map_target(work, force)
    if not isinstance(datasets[0], PosedDataset):
        datasets = load_datasets(datasets)
    validate_datasets(datasets)
    cfg = cfg or config_for(datasets)
    if force:
        keep_previous(work.map)
    t0 = time.perf_counter()
    map_summary = map_datasets(datasets, work, cfg, engine)
    t_map = time.perf_counter() - t0
    t0 = time.perf_counter()
    train_summary = train_recognizer(work, train_config(cfg.train, max_minutes, max_steps),
                                     TrainOptions(preset=preset, force=force, model_overrides=model_overrides,
                                                  engine=engine))
    t_train = time.perf_counter() - t0
    metrics, results, loc = localize_and_evaluate(work, datasets, cfg, engine=engine)
    add_run_metrics(metrics, results, map_summary["map_stats"], train_summary, cfg, t_map, t_train)
    metrics["engine"] = (engine.describe() if engine is not None else {"engine": "local"})["engine"]
    write_json(work.metrics, metrics)
    if report:
        from .report import write_report
        write_report(work, datasets, results, metrics, loc=loc)
    return metrics
