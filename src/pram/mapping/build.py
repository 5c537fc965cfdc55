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
from ..features import get_extractor, get_matcher, matcher_name
from ..features.io import extract_images, read_features_group
from ..io_utils import atomic_dir
from ..work import WorkDir, WorkInfo
from .reconstruction import (
    match_pairs, model_summary, pairs_from_poses, triangulate_known_poses,
)
from .sfm import reconstruct_unposed, sfm_pairs

logger = logging.getLogger("pram")


def _signature_of(path: Path) -> str | None:
    try:
        with h5py.File(path, "r") as f:
            return f.attrs.get("signature")
    except OSError:
        return None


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


def _read_mapping_image(ds: PosedDataset, name: str):
    img = ds.read_image(name)
    cam = ds.cameras.get(name)
    if cam is not None and (img.shape[1], img.shape[0]) != (int(cam.width), int(cam.height)):
        raise PramError(f"{ds.image_path(name)} is {img.shape[1]}x{img.shape[0]} but its camera in gt/cameras.txt "
                        f"is {cam.width}x{cam.height}")
    return img


def images_without_points(rec: pycolmap.Reconstruction) -> list[str]:
    return sorted(im.name for im in rec.images.values() if im.num_points3D == 0)


def build_reference_models(datasets: Sequence[PosedDataset], work: WorkDir, cfg: PramConfig) -> dict:
    """Extract features, match and reconstruct every scene. WORK/sfm is replaced only on success."""
    work.root.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    extractor = get_extractor(cfg.features)
    matcher = get_matcher(cfg.features.name, cfg.matcher)
    signature = repr((sorted(cfg.features.__dict__.items()), sorted(cfg.matcher.__dict__.items())))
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
    images = [(ds.prefix + n, (lambda d=ds, n=n: _read_mapping_image(d, n))) for ds in datasets for n in ds.mapping]
    fsum = extract_images(extractor, images, features_path, desc="features", sources=sources)
    if fsum["reextracted"] and matches_path.exists():
        _drop_matches_of(matches_path, set(fsum["reextracted"]))
    timings["features"] = time.perf_counter() - t0

    scene_pairs = {}
    for ds in datasets:
        names = [ds.prefix + n for n in ds.mapping]
        if ds.has_mapping_poses:
            poses = {ds.prefix + n: ds.poses[n] for n in ds.mapping}
            scene_pairs[ds.name] = pairs_from_poses(names, poses, cfg.pairs.num_neighbors,
                                                    cfg.pairs.max_view_angle_deg)
        else:
            scene_pairs[ds.name] = sfm_pairs(names, features_path, cfg)
    t0 = time.perf_counter()
    all_pairs = [p for ps in scene_pairs.values() for p in ps]
    msum = match_pairs(matcher, features_path, all_pairs, matches_path)
    timings["matching"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    summaries = {}
    with atomic_dir(work.sfm) as sfm_tmp, h5py.File(features_path, "r") as ff:
        for ds in datasets:
            names = [ds.prefix + n for n in ds.mapping]
            feats = {n: read_features_group(ff[n]) for n in names}
            cams = {ds.prefix + n: c for n, c in ds.cameras.items()}
            out_dir = sfm_tmp / work.model_dir(ds.name, len(datasets)).relative_to(work.sfm)
            paths = {ds.prefix + n: ds.image_path(n) for n in ds.mapping}
            fewest = ", ".join(f"{n} ({len(feats[n].keypoints)})"
                               for n in sorted(names, key=lambda n: len(feats[n].keypoints))[:3])
            try:
                if ds.has_mapping_poses:
                    poses = {ds.prefix + n: ds.poses[n] for n in ds.mapping}
                    rec = triangulate_known_poses(names, cams, poses, feats, matches_path, scene_pairs[ds.name],
                                                  out_dir, cfg.reconstruction, paths)
                    extra = {"metric": True}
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
            s["method"] = "triangulation (known poses)" if ds.has_mapping_poses else "incremental SfM"
            summaries[ds.name] = s
    timings["reconstruction"] = time.perf_counter() - t0
    for final, path in ((work.features, features_path), (work.matches, matches_path)):
        if path != final:
            os.replace(path, final)
    work.save_info(WorkInfo(datasets=[str(ds.root.resolve()) for ds in datasets], scenes=[ds.name for ds in datasets],
                            features=cfg.features.name, matcher=matcher_name(cfg.features.name, cfg.matcher),
                            config=cfg.to_dict(), metric=all(s["metric"] for s in summaries.values())))
    return {"scenes": summaries, "timings_s": timings, "features": fsum, "matching": msum}
