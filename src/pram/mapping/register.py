"""Images without poses registered against a scene's reference model (`pram update --add` of a capture
session that has no poses).

Each new image is paired with its retrieval neighbours among the scene's reference images and, apart,
among the other new images (`registration_pairs`: VLAD top-k in each set, and the new images'
sequential neighbours, as SfM pairs them). After matching, every keypoint of the new
image matched to a reference keypoint that observes a 3D point of the model gives a 2D-3D
correspondence (`model_correspondences`), and pycolmap's LO-RANSAC with refinement gives its pose in the
model's world frame (`register_images`). An image with fewer than `sfm.register_min_inliers` inliers is
not registered (the caller leaves it out). The caller goes in rounds: after each, the registered images
are bundle-adjusted (`bundle_adjust_new_images`) with the points their pairs triangulate, and the
images still unregistered try again against those points. From there the update takes the posed path:
the new images' points are triangulated with these poses fixed.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Sequence

import h5py
import numpy as np
import pycolmap

from ..config import PramConfig, SfmConfig
from ..geometry import Camera, Pose
from .reconstruction import pair_key
from .sfm import pairs_sequential

logger = logging.getLogger("pram")


def registration_pairs(old: Sequence[str], new: Sequence[str], features_path: Path, cfg: PramConfig
                       ) -> list[tuple[str, str]]:
    """The pairs that register the new images: each new image with its top sfm.retrieval_neighbors
    reference images and its top sfm.retrieval_neighbors other new images by VLAD retrieval (one
    vocabulary over both), and with its next sfm.sequential_neighbors new images by name; each pair once.
    The reference neighbours are chosen among the reference images alone: a session's own frames are
    nearly always each other's best matches and would crowd the model out of a shared top-k."""
    from ..retrieval import build_retrieval_index
    fresh = set(new)
    old, new = [n for n in old if n not in fresh], list(new)
    k = cfg.sfm.retrieval_neighbors
    candidates: list[tuple[str, str]] = []
    if k > 0 and new:
        index = build_retrieval_index(features_path, old + new, cfg.baseline)
        row = {n: i for i, n in enumerate(index.names)}
        fresh_rows = [row[n] for n in new]
        for columns in ([row[n] for n in old], fresh_rows):
            candidates += [(index.names[i], index.names[j]) for i, j in index.top_k_between(fresh_rows, columns, k)]
    candidates += pairs_sequential(new, cfg.sfm.sequential_neighbors)
    pairs, seen = [], set()
    for a, b in candidates:
        key = frozenset((a, b))
        if a != b and key not in seen:
            seen.add(key)
            pairs.append((a, b))
    return pairs


def _point_ids(im: pycolmap.Image) -> np.ndarray:
    """The 3D point id of every keypoint of a model image (-1: none)."""
    return np.array([p.point3D_id if p.has_point3D() else -1 for p in im.points2D], np.int64)


def model_correspondences(rec: pycolmap.Reconstruction, name: str, pairs: Sequence[tuple[str, str]],
                          matches_path: Path, point_ids: dict[str, np.ndarray] | None = None,
                          by_name: dict[str, pycolmap.Image] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(keypoint indices of `name`, 3D point ids of rec): its keypoints matched, in the pairs that join it
    to an image of rec, to keypoints that observe a point. A keypoint matched to several points keeps
    the one most of its matches vote for. point_ids: a cache of _point_ids by image name; by_name: rec's
    images by name (made here if not given: callers with many images make it once)."""
    point_ids = {} if point_ids is None else point_ids
    by_name = {im.name: im for im in rec.images.values()} if by_name is None else by_name
    kp, pid = [], []
    with h5py.File(matches_path, "r") as fm:
        for a, b in pairs:
            other = b if a == name else a if b == name else None
            if other is None or other not in by_name or pair_key(a, b) not in fm:
                continue
            g = fm[pair_key(a, b)]
            m = g["matches"][()].astype(np.int64).reshape(-1, 2)
            mine, theirs = (m[:, 0], m[:, 1]) if str(g.attrs["name0"]) == name else (m[:, 1], m[:, 0])
            if other not in point_ids:
                point_ids[other] = _point_ids(by_name[other])
            ids = point_ids[other]
            ok = (theirs >= 0) & (theirs < len(ids))
            ids = ids[theirs[ok]]
            seen = ids >= 0
            kp.append(mine[ok][seen])
            pid.append(ids[seen])
    kp = np.concatenate(kp) if kp else np.zeros(0, np.int64)
    pid = np.concatenate(pid) if pid else np.zeros(0, np.int64)
    if not len(kp):
        return kp, pid
    combos, votes = np.unique(np.stack([kp, pid], 1), axis=0, return_counts=True)
    # per keypoint the point with the most votes (ties: the smallest id)
    order = np.lexsort((combos[:, 1], -votes, combos[:, 0]))
    combos = combos[order]
    first = np.r_[True, combos[1:, 0] != combos[:-1, 0]]
    return combos[first, 0], combos[first, 1]


def register_images(rec: pycolmap.Reconstruction, names: Sequence[str], cameras: dict[str, Camera],
                    features_path: Path, matches_path: Path, pairs: Sequence[tuple[str, str]], cfg: SfmConfig
                    ) -> tuple[dict[str, Pose], dict[str, dict]]:
    """The world->camera pose of each of `names` from its 2D-3D correspondences with rec (its pairs'
    matches in matches_path, keypoints in features_path, intrinsics `cameras`, kept fixed). Returns (the
    poses of the images registered, per image: correspondences, inliers, registered)."""
    point_ids: dict[str, np.ndarray] = {}
    by_name = {im.name: im for im in rec.images.values()}
    poses: dict[str, Pose] = {}
    report: dict[str, dict] = {}
    by_image: dict[str, list[tuple[str, str]]] = {n: [] for n in names}
    for a, b in pairs:
        for n in (a, b):
            if n in by_image:
                by_image[n].append((a, b))
    opts = pycolmap.AbsolutePoseEstimationOptions()
    opts.ransac.max_error = float(cfg.register_max_error_px)
    opts.ransac.random_seed = 0
    with h5py.File(features_path, "r") as ff:
        for n in names:
            kp_idx, pid = model_correspondences(rec, n, by_image[n], matches_path, point_ids, by_name)
            inliers, ret = 0, None
            if len(kp_idx) >= max(cfg.register_min_inliers, 4):
                uv = ff[n]["keypoints"][()].astype(np.float64)[kp_idx] + 0.5  # OpenCV -> COLMAP pixels
                xyz = np.array([rec.points3D[int(i)].xyz for i in pid], np.float64)
                ret = pycolmap.estimate_and_refine_absolute_pose(uv, xyz, cameras[n].to_pycolmap(), opts)
                inliers = int(np.asarray(ret["inlier_mask"], bool).sum()) if ret is not None else 0
            ok = ret is not None and inliers >= cfg.register_min_inliers
            if ok:
                poses[n] = Pose.from_rigid3d(ret["cam_from_world"])
            report[n] = {"correspondences": int(len(kp_idx)), "inliers": inliers, "registered": ok}
    logger.info("registration: %d of %d images registered against the model", len(poses), len(names))
    return poses, report


def bundle_adjust_new_images(rec: pycolmap.Reconstruction, new: Sequence[str]) -> dict[str, Pose]:
    """The world->camera poses of the images `new` of rec after a bundle adjustment of rec (in place):
    the other images' poses and every camera's intrinsics fixed (they keep the world frame), the points
    free, a Cauchy loss on the reprojection errors. A single image's PnP pose stops at the accuracy of
    the model's points as seen from a new viewpoint (centimetres on the 7-Scenes kitchen); adjusted with
    the points its own matches triangulate, it comes within millimetres of the truth."""
    fresh = set(new)
    config = pycolmap.BundleAdjustmentConfig()
    for im in rec.images.values():
        config.add_image(im.image_id)
        config.set_constant_cam_intrinsics(im.camera_id)
        if im.name not in fresh:
            config.set_constant_rig_from_world_pose(im.frame_id)
    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = opts.refine_extra_params = opts.refine_principal_point = False
    opts.print_summary = False
    opts.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    opts.ceres.loss_function_scale = 1.0
    pycolmap.create_default_bundle_adjuster(opts, config, rec).solve()
    out = {}
    for n in new:
        im = rec.find_image_with_name(n)
        if im is not None:
            out[n] = Pose.from_rigid3d(im.cam_from_world())
    return out
