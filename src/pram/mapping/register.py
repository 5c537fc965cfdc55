"""Images without poses registered against a scene's reference model (`pram update --add` of a capture
session that has no poses).

Each new image is paired with its retrieval neighbours among the scene's reference images and, apart,
among the other new images (`registration_pairs`: VLAD top-k in each set, and the new images'
sequential neighbours, as SfM pairs them). After matching, every keypoint of the new
image matched to a reference keypoint that observes a 3D point of the model gives a 2D-3D
correspondence (`model_correspondences`), and pycolmap's LO-RANSAC with refinement gives its pose in the
model's world frame (`register_images`). An image with fewer than `sfm.register_min_inliers` inliers is
not registered (the caller leaves it out). The caller goes in rounds: after each, the registered images
are bundle-adjusted (`bundle_adjust_new_images`) with the points their pairs triangulate, every
registered image is posed again from the other images' points alone (`contradicted_poses`: a pose that
a repeated room or texture gave enough inliers is contradicted by the points its true neighbours place,
and the image goes back to the unregistered ones), and the images still unregistered try again against
those points. From there the update takes the posed path: the new images' points are triangulated with
these poses fixed.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Sequence

import h5py
import numpy as np
import pycolmap

from ..config import PramConfig, SfmConfig
from ..geometry import Camera, Pose, project_points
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


def _by_image(names: Sequence[str], pairs: Sequence[tuple[str, str]]) -> dict[str, list[tuple[str, str]]]:
    by_image: dict[str, list[tuple[str, str]]] = {n: [] for n in names}
    for a, b in pairs:
        for n in (a, b):
            if n in by_image:
                by_image[n].append((a, b))
    return by_image


class _ModelPoses:
    """Absolute poses of images from their 2D-3D correspondences with one model (see register_images)."""

    def __init__(self, rec: pycolmap.Reconstruction, cameras: dict[str, Camera], features: h5py.File,
                 matches_path: Path, pairs: Sequence[tuple[str, str]], names: Sequence[str], cfg: SfmConfig):
        self.rec, self.cameras, self.features, self.matches_path, self.cfg = rec, cameras, features, matches_path, cfg
        self.by_image = _by_image(names, pairs)
        self.by_name = {im.name: im for im in rec.images.values()}
        self.point_ids: dict[str, np.ndarray] = {}
        self.opts = pycolmap.AbsolutePoseEstimationOptions()
        self.opts.ransac.max_error = float(cfg.register_max_error_px)
        self.opts.ransac.random_seed = 0

    def correspondences(self, n: str) -> tuple[np.ndarray, np.ndarray]:
        """(OpenCV keypoints of n, the xyz of their model points), without the points n observes itself
        when n is in the model (a pose is judged by the rest of the model, not by its own triangulation)."""
        kp_idx, pid = model_correspondences(self.rec, n, self.by_image[n], self.matches_path, self.point_ids,
                                            self.by_name)
        if n in self.by_name and len(pid):
            if n not in self.point_ids:
                self.point_ids[n] = _point_ids(self.by_name[n])
            pid_own = self.point_ids[n]
            keep = ~np.isin(pid, pid_own[pid_own >= 0])
            kp_idx, pid = kp_idx[keep], pid[keep]
        kp = self.features[n]["keypoints"][()].astype(np.float64)[kp_idx]
        return kp, np.array([self.rec.points3D[int(i)].xyz for i in pid], np.float64).reshape(-1, 3)

    def estimate(self, kp: np.ndarray, xyz: np.ndarray, n: str) -> tuple[Pose | None, int]:
        """LO-RANSAC + refinement pose and its inlier count (None, 0 with too few correspondences)."""
        if len(kp) < max(self.cfg.register_min_inliers, 4):
            return None, 0
        uv = kp + 0.5  # OpenCV -> COLMAP pixels
        ret = pycolmap.estimate_and_refine_absolute_pose(uv, xyz, self.cameras[n].to_pycolmap(), self.opts)
        if ret is None:
            return None, 0
        return Pose.from_rigid3d(ret["cam_from_world"]), int(np.asarray(ret["inlier_mask"], bool).sum())

    def explained(self, kp: np.ndarray, xyz: np.ndarray, n: str, pose: Pose) -> int:
        """How many correspondences `pose` reprojects within the RANSAC threshold."""
        if not len(kp):
            return 0
        uv, z = project_points(xyz, pose.R, pose.t, self.cameras[n])
        err = np.linalg.norm(uv - kp, axis=1)
        return int(np.sum((z > 0) & (err <= self.cfg.register_max_error_px)))


def register_images(rec: pycolmap.Reconstruction, names: Sequence[str], cameras: dict[str, Camera],
                    features_path: Path, matches_path: Path, pairs: Sequence[tuple[str, str]], cfg: SfmConfig
                    ) -> tuple[dict[str, Pose], dict[str, dict]]:
    """The world->camera pose of each of `names` from its 2D-3D correspondences with rec (its pairs'
    matches in matches_path, keypoints in features_path, intrinsics `cameras`, kept fixed; an image that
    is in rec already is posed by the points of the others). Returns (the poses of the images
    registered, per image: correspondences, inliers, registered)."""
    poses: dict[str, Pose] = {}
    report: dict[str, dict] = {}
    with h5py.File(features_path, "r") as ff:
        model = _ModelPoses(rec, cameras, ff, matches_path, pairs, names, cfg)
        for n in names:
            kp, xyz = model.correspondences(n)
            pose, inliers = model.estimate(kp, xyz, n)
            ok = pose is not None and inliers >= cfg.register_min_inliers
            if ok:
                poses[n] = pose
            report[n] = {"correspondences": int(len(kp)), "inliers": inliers, "registered": ok}
    logger.info("registration: %d of %d images registered against the model", len(poses), len(names))
    return poses, report


def contradicted_poses(rec: pycolmap.Reconstruction, poses: dict[str, Pose], cameras: dict[str, Camera],
                       features_path: Path, matches_path: Path, pairs: Sequence[tuple[str, str]], cfg: SfmConfig
                       ) -> dict[str, dict]:
    """The registered images whose pose the rest of the working model rec contradicts: each is posed
    again from the points of the other images alone (register_images), and a pose that reprojects fewer
    than sfm.register_consistent_share of that competing pose's inliers within the RANSAC threshold
    is wrong (a repeated room or texture gave it its inliers; the points its true neighbours place say
    otherwise). An image without enough correspondences for a competing pose keeps its own. Returns,
    per contradicted image: its pose's support and the competing pose's inliers."""
    out: dict[str, dict] = {}
    with h5py.File(features_path, "r") as ff:
        model = _ModelPoses(rec, cameras, ff, matches_path, pairs, list(poses), cfg)
        for n, pose in poses.items():
            kp, xyz = model.correspondences(n)
            competing, inliers = model.estimate(kp, xyz, n)
            if competing is None or inliers < cfg.register_min_inliers:
                continue
            support = model.explained(kp, xyz, n, pose)
            if support < cfg.register_consistent_share * inliers:
                out[n] = {"support": support, "competing_inliers": inliers}
    if out:
        logger.info("registration: %d registered poses contradicted by the rest of the model: %s", len(out),
                    ", ".join(sorted(out)[:5]))
    return out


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
