"""The reference models of `pram map`: datasets -> features.h5 -> matches -> 3D model(s) in WORK/sfm."""
from __future__ import annotations

import logging
import os
import shutil
import time
from pathlib import Path
from typing import Sequence

import h5py
import pycolmap

from .. import PramError
from ..config import PramConfig
from ..datasets.layout import PosedDataset
from ..engine.base import Engine, local_engine
from ..features import matcher_name
from ..features.base import Matcher
from ..features.io import ExtractionStage, extract_images, read_keypoints_group
from ..io_utils import ImageSource, atomic_dir
from ..memory import peak_rss_mb
from ..work import WorkDir, WorkInfo
from .guided import GuidedPairMatcher
from .overlap import overlap_pairs, seed_depths
from .reconstruction import (
    MatchingStage, match_pairs, model_summary, pairs_from_poses, triangulate_known_poses,
)
from .sfm import check_mapper, reconstruct_unposed, sfm_pairs

logger = logging.getLogger("pram")


def _signature_of(path: Path) -> str | None:
    try:
        with h5py.File(path, "r") as f:
            return f.attrs.get("signature")
    except OSError:
        return None


# MatcherConfig keys of the posed-mapping matcher, added after WORKs were first built: in the signature
# only for guided matching, so that features.h5 / matches.h5 of a WORK built before them still resume
_MAPPING_MATCHER_KEYS = ("mapping", "guided_epipolar_px", "guided_ratio", "guided_min_similarity")
MAPPING_MATCHERS = ("learned", "guided")
PAIR_RULES = ("nearest", "overlap")


def feature_signature(cfg: PramConfig) -> str:
    """The settings features.h5 and matches.h5 were made with (another signature starts them anew)."""
    items = sorted(cfg.matcher.__dict__.items())
    matcher = [(k, v) for k, v in items if k not in _MAPPING_MATCHER_KEYS or cfg.matcher.mapping != "learned"]
    return repr((sorted(cfg.features.__dict__.items()), matcher))


def mapping_matcher(cfg: PramConfig, ds: PosedDataset, learned: Matcher | MatchingStage
                    ) -> Matcher | MatchingStage | GuidedPairMatcher:
    """The matcher of a scene's pairs: MatcherConfig.mapping "guided" for a scene with known poses
    (pram.mapping.guided), else the learned one."""
    check_mapping_options(cfg)
    if cfg.matcher.mapping == "guided" and ds.has_mapping_poses:
        return GuidedPairMatcher({ds.prefix + n: ds.cameras[n] for n in ds.mapping},
                                 {ds.prefix + n: ds.poses[n] for n in ds.mapping}, cfg.matcher)
    return learned


def check_mapping_options(cfg: PramConfig) -> None:
    """The posed-mapping options (MatcherConfig.mapping and guided_*, PairsConfig.rule and its overlap
    keys) and the SfM mapper (SfmConfig.mapper) are possible values: checked before any work, a one-line
    PramError otherwise."""
    m, p = cfg.matcher, cfg.pairs
    check_mapper(cfg.sfm.mapper)
    if m.mapping not in MAPPING_MATCHERS:
        raise PramError(f"matcher.mapping must be one of {', '.join(MAPPING_MATCHERS)}, not {m.mapping!r}")
    if p.rule not in PAIR_RULES:
        raise PramError(f"pairs.rule must be one of {', '.join(PAIR_RULES)}, not {p.rule!r}")
    checks = [("matcher.guided_epipolar_px", m.guided_epipolar_px, m.guided_epipolar_px > 0, "> 0"),
              ("matcher.guided_ratio", m.guided_ratio, 0 < m.guided_ratio <= 1, "in (0, 1]"),
              ("matcher.guided_min_similarity", m.guided_min_similarity, -1 <= m.guided_min_similarity <= 1,
               "in [-1, 1]"),
              ("pairs.seed_neighbors", p.seed_neighbors, p.seed_neighbors >= 1, ">= 1"),
              ("pairs.max_pairs_per_image", p.max_pairs_per_image, p.max_pairs_per_image >= 0, ">= 0"),
              ("pairs.min_overlap", p.min_overlap, 0 <= p.min_overlap <= 1, "in [0, 1]"),
              ("pairs.good_angle_deg", p.good_angle_deg, p.good_angle_deg >= 0, ">= 0")]
    for key, value, ok, rule in checks:
        if not ok:
            raise PramError(f"{key} must be {rule}, not {value}")


def _feature_files(work: WorkDir, signature: str) -> tuple[Path, Path]:
    """features.h5 / matches.h5 of an earlier run are reused (resumed) when made with the same settings;
    otherwise new ones are built beside them and replace them only when the whole map succeeds."""
    final = work.features, work.matches
    if final[0].exists() and _signature_of(final[0]) == signature:
        return final
    partial = work.features_partial, work.matches_partial
    if partial[0].exists() and _signature_of(partial[0]) != signature:
        for p in partial:
            p.unlink(missing_ok=True)
    return partial


def _has_stale(features_path: Path, sources: dict[str, Path]) -> bool:
    from ..features.io import stale_names
    try:
        with h5py.File(features_path, "r") as f:
            return bool(stale_names(f, sources))
    except OSError:
        return False


def _sign(features_path: Path, signature: str) -> None:
    try:
        with h5py.File(features_path, "a") as f:
            f.attrs["signature"] = signature
    except OSError:  # a run killed while writing it: the partial file is only a cache
        logger.warning("%s is damaged (an interrupted run?); extracting again", features_path)
        features_path.unlink()
        with h5py.File(features_path, "a") as f:
            f.attrs["signature"] = signature


def _drop_matches_of(matches_path: Path, names: set[str]) -> None:
    """Matches of images whose features were extracted again refer to the old keypoints."""
    try:
        with h5py.File(matches_path, "a") as fm:
            for key in [k for k in fm if fm[k].attrs.get("name0") in names or fm[k].attrs.get("name1") in names]:
                del fm[key]
    except OSError:
        matches_path.unlink(missing_ok=True)


def mapping_image(ds: PosedDataset, name: str) -> ImageSource:
    """A mapping image as an extraction item: its file, checked against its camera's size."""
    cam = ds.cameras.get(name)
    size = None if cam is None else (int(cam.width), int(cam.height))
    return ImageSource(str(ds.image_path(name)), size=size, size_of="its camera in gt/cameras.txt")


def _pairs_of_scene(ds: PosedDataset, cfg: PramConfig, matcher: Matcher | MatchingStage | GuidedPairMatcher,
                    features_path: Path, matches_path: Path, desc: str, msums: list[dict], engine: Engine
                    ) -> tuple[list[tuple[str, str]], dict]:
    """The pairs of one scene (PairsConfig.rule under known poses, SfM pairs otherwise) and a summary of
    how they were chosen. The overlap rule matches its seed pairs here, on the engine (their summary into
    msums)."""
    names = [ds.prefix + n for n in ds.mapping]
    if not ds.has_mapping_poses:
        return sfm_pairs(names, features_path, cfg), {}
    poses = {ds.prefix + n: ds.poses[n] for n in ds.mapping}
    pc = cfg.pairs
    if pc.rule == "nearest":
        return pairs_from_poses(names, poses, pc.num_neighbors, pc.max_view_angle_deg), {}
    cams = {ds.prefix + n: ds.cameras[n] for n in ds.mapping}
    seeds = pairs_from_poses(names, poses, pc.seed_neighbors, pc.max_view_angle_deg)
    msums.append(match_pairs(matcher, features_path, seeds, matches_path, desc=desc + " (seeds)", engine=engine))
    with h5py.File(features_path, "r") as ff:
        kps = {n: ff[n]["keypoints"][()] for n in names}  # (N, 2) float32 each: O(keypoints) memory
    depths = seed_depths(names, cams, poses, kps, matches_path, seeds, cfg.reconstruction.epipolar_threshold_px)
    return overlap_pairs(names, cams, poses, depths, pc, seeds)


def _merged_match_summaries(parts: list[dict]) -> dict:
    matched = sum(p["matched"] for p in parts)
    seconds = sum(p["seconds"] for p in parts)
    return {"matched": matched, "skipped": sum(p["skipped"] for p in parts), "seconds": seconds,
            "seconds_per_pair": seconds / matched if matched else 0.0,
            "matcher": "+".join(sorted({p["matcher"] for p in parts if p["matched"]})),
            "feature_reads": sum(p["feature_reads"] for p in parts)}


def images_without_points(rec: pycolmap.Reconstruction) -> list[str]:
    return sorted(im.name for im in rec.images.values() if im.num_points3D == 0)


def build_reference_models(datasets: Sequence[PosedDataset], work: WorkDir, cfg: PramConfig,
                           engine: Engine | None = None) -> dict:
    """Extract features, match and reconstruct every scene. Extraction and matching run on `engine`
    (default: in this process; features.h5 and matches.h5 are written here as results arrive), the
    pairs and the reconstruction here. WORK/sfm is replaced only on success."""
    check_mapping_options(cfg)
    posed = [ds.name for ds in datasets if ds.has_mapping_poses]
    if cfg.sfm.mapper != "incremental" and posed:
        logger.warning("sfm.mapper=%s is for images without poses; %s (known poses) are triangulated "
                       "(--sfm maps them as if they had none)", cfg.sfm.mapper, ", ".join(posed[:3]))
    work.root.mkdir(parents=True, exist_ok=True)
    engine = local_engine(engine)
    timings: dict[str, float] = {}
    extractor = ExtractionStage(config=cfg.features)
    matcher = MatchingStage(cfg.features.name, config=cfg.matcher)
    signature = feature_signature(cfg)
    features_path, matches_path = _feature_files(work, signature)
    sources = {ds.prefix + n: ds.image_path(n) for ds in datasets for n in ds.mapping}
    if features_path == work.features and _has_stale(features_path, sources):
        # images changed since the finished WORK's features: work on copies, replaced only on success
        partial = work.features_partial, work.matches_partial
        for src, dst in zip((features_path, matches_path), partial):
            if src.exists():
                shutil.copy2(src, dst)
        features_path, matches_path = partial
    _sign(features_path, signature)  # at the start, so that a killed run resumes its extraction
    t0 = time.perf_counter()
    images = [(ds.prefix + n, mapping_image(ds, n)) for ds in datasets for n in ds.mapping]
    fsum = extract_images(extractor, images, features_path, desc="features", sources=sources, engine=engine)
    if fsum["reextracted"] and matches_path.exists():
        _drop_matches_of(matches_path, set(fsum["reextracted"]))
    timings["features"] = time.perf_counter() - t0
    peak = {"features": peak_rss_mb()}

    scene_pairs: dict[str, list[tuple[str, str]]] = {}
    pair_stats: dict[str, dict] = {}
    matcher_names: dict[str, str] = {}
    msums: list[dict] = []
    t0 = time.perf_counter()
    for ds in datasets:
        scene_matcher = mapping_matcher(cfg, ds, matcher)
        matcher_names[ds.name] = getattr(scene_matcher, "name", "")
        desc = f"matching {ds.name}" if len(datasets) > 1 else "matching"
        scene_pairs[ds.name], stats = _pairs_of_scene(ds, cfg, scene_matcher, features_path, matches_path, desc,
                                                      msums, engine)
        if stats:
            pair_stats[ds.name] = stats
        msums.append(match_pairs(scene_matcher, features_path, scene_pairs[ds.name], matches_path, desc=desc,
                                 engine=engine))
    msum = _merged_match_summaries(msums)
    timings["pairs"] = time.perf_counter() - t0 - msum["seconds"]  # choosing them (retrieval, overlap)
    timings["matching"] = msum["seconds"]
    peak["matching"] = peak_rss_mb()

    t0 = time.perf_counter()
    summaries = {}
    with atomic_dir(work.sfm) as sfm_tmp, h5py.File(features_path, "r") as ff:
        for ds in datasets:
            names = [ds.prefix + n for n in ds.mapping]
            feats = {n: read_keypoints_group(ff[n]) for n in names}  # no descriptors: O(keypoints) memory
            cams = {ds.prefix + n: c for n, c in ds.cameras.items()}
            out_dir = sfm_tmp / work.model_dir(ds.name, len(datasets)).relative_to(work.sfm)
            paths = {ds.prefix + n: ds.image_path(n) for n in ds.mapping}
            fewest = ", ".join(f"{n} ({len(feats[n].keypoints)})"
                               for n in sorted(names, key=lambda n: len(feats[n].keypoints))[:3])
            try:
                if ds.has_mapping_poses:
                    poses = {ds.prefix + n: ds.poses[n] for n in ds.mapping}
                    rec, extra = triangulate_known_poses(names, cams, poses, feats, matches_path,
                                                         scene_pairs[ds.name], out_dir, cfg.reconstruction, paths)
                    extra["metric"] = True
                else:
                    rec, extra = reconstruct_unposed(names, cams, feats, matches_path, scene_pairs[ds.name],
                                                     out_dir, cfg, paths)
            except PramError as e:
                raise PramError(f"{ds.name}: {e}; images with the fewest keypoints: {fewest}") from None
            empty = images_without_points(rec)
            if rec.num_points3D() == 0:
                raise PramError(f"{ds.name}: the reference model has no 3D points (no image pair kept enough "
                                f"verified matches); images with the fewest keypoints: {fewest}")
            if empty:
                logger.warning("%s: %d images see no 3D point (constant colour, mis-sized or unlike the others?): %s",
                               ds.name, len(empty), ", ".join(empty[:5]))
            rec.write(str(out_dir))
            s = model_summary(rec)
            s.update(extra)
            s["images_without_points"] = empty
            s["images"] = len(names)
            s["pairs"] = len(scene_pairs[ds.name])
            s["pairs_per_image"] = len(scene_pairs[ds.name]) / max(1, len(names))
            s["pair_rule"] = (cfg.pairs.rule if ds.has_mapping_poses else "sfm")
            if ds.name in pair_stats:
                s["overlap_pairs"] = pair_stats[ds.name]
            s["matcher"] = matcher_names[ds.name]
            s["method"] = "triangulation (known poses)" if ds.has_mapping_poses else f"{s['mapper']} SfM"
            summaries[ds.name] = s
    timings["reconstruction"] = time.perf_counter() - t0
    peak["reconstruction"] = peak_rss_mb()
    for final, path in ((work.features, features_path), (work.matches, matches_path)):
        if path != final:
            os.replace(path, final)
    work.save_info(WorkInfo(datasets=[str(ds.root.resolve()) for ds in datasets], scenes=[ds.name for ds in datasets],
                            features=cfg.features.name, matcher=matcher_name(cfg.features.name, cfg.matcher),
                            config=cfg.to_dict(), metric=all(s["metric"] for s in summaries.values())))
    return {"scenes": summaries, "timings_s": timings, "peak_rss_mb": peak, "features": fsum, "matching": msum,
            "engine": engine.describe()}
