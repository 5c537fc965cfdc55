"""Evaluation of a map with arbitrary scale and frame (SfM): a robust similarity transform from WORK's
mapping-image camera centres to the ground truth's (same names), then the query poses transformed into
the GT frame and the usual recalls in metres and degrees (`pram evaluate --align WORK`)."""
from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import PramError
from ..geometry import Pose, model_cameras_poses, rotation_angle_deg
from ..posefile import read_poses
from ..work import WorkDir
from .metrics import load_gt_poses, pose_errors, pose_metrics, read_query_list

logger = logging.getLogger("pram")


@dataclass
class Sim3:
    """x_dst = scale * R @ x_src + t."""
    scale: float
    R: np.ndarray
    t: np.ndarray

    def apply(self, x: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(x, np.float64) @ self.R.T + self.t

    def transform_pose(self, pose: Pose) -> Pose:
        """A world->camera pose in the source frame -> the same camera in the destination frame."""
        R = pose.R @ self.R.T
        c = self.apply(pose.center[None])[0]
        return Pose(R, -R @ c)


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> Sim3:
    """Least-squares similarity dst ~ s R src + t (Umeyama 1991)."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    if len(src) < 3 or src.shape != dst.shape:
        raise PramError("a similarity transform needs at least 3 corresponding points")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var_s = (xs ** 2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var_s) if with_scale and var_s > 0 else 1.0
    return Sim3(s, R, mu_d - s * R @ mu_s)


def ransac_sim3(src: np.ndarray, dst: np.ndarray, threshold: float, iterations: int = 2000,
                seed: int = 0) -> tuple[Sim3, np.ndarray]:
    """Umeyama on 3 random correspondences inside RANSAC (threshold in dst units), refitted on the
    inliers of the best hypothesis. Returns (transform, inlier mask)."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    n = len(src)
    if n < 3:
        raise PramError(f"{n} common camera centres: at least 3 are needed to align")
    rng = np.random.default_rng(seed)
    best = np.zeros(n, bool)
    for _ in range(iterations if n > 3 else 1):
        idx = rng.choice(n, 3, replace=False)
        try:
            sim = umeyama(src[idx], dst[idx])
        except np.linalg.LinAlgError:
            continue
        if not np.isfinite(sim.scale) or sim.scale <= 0:
            continue
        inl = np.linalg.norm(sim.apply(src) - dst, axis=1) <= threshold
        if inl.sum() > best.sum():
            best = inl
            if best.all():
                break
    if best.sum() < 3:
        raise PramError(f"no similarity transform brings 3 camera centres within {threshold:g} of the GT")
    for _ in range(3):  # refit on the inliers, which may grow
        sim = umeyama(src[best], dst[best])
        inl = np.linalg.norm(sim.apply(src) - dst, axis=1) <= threshold
        if inl.sum() < 3 or (inl == best).all():
            break
        best = inl
    return umeyama(src[best], dst[best]), best


def work_camera_poses(work: WorkDir) -> dict[str, Pose]:
    """Image name -> pose of every registered image of WORK's reference model(s)."""
    out = {}
    for rec in work.load_scene_models().values():
        out.update(model_cameras_poses(rec)[1])
    if not out:
        raise PramError(f"no registered images in the reference model of {work.root}")
    return out


def work_camera_centres(work: WorkDir) -> dict[str, np.ndarray]:
    """Image name -> camera centre of every image of WORK's reference model(s)."""
    return {n: p.center for n, p in work_camera_poses(work).items()}


def _with_axes(centres: np.ndarray, rotations: np.ndarray, length: float) -> np.ndarray:
    """Each camera centre followed by the points `length` along its three camera axes (world frame)."""
    ends = centres[:, None, :] + length * rotations  # rows of R: the camera axes in the world frame
    return np.concatenate([centres[:, None, :], ends], 1).reshape(-1, 3)


def rotation_error_deg(sim: Sim3, src: Sequence[Pose], dst: Sequence[Pose]) -> np.ndarray:
    out = []
    for a, b in zip(src, dst):
        R = sim.transform_pose(a).R
        out.append(rotation_angle_deg(R.T @ b.R))
    return np.array(out)


def _match_names(names: Sequence[str], gt: dict) -> dict[str, str]:
    """WORK image name -> GT name: identical, or without a multi-scene '<scene>/' prefix."""
    out = {}
    for n in names:
        if n in gt:
            out[n] = n
        elif "/" in n and n.split("/", 1)[1] in gt:
            out[n] = n.split("/", 1)[1]
    return out


def align_to_gt(work: WorkDir, gt_dir: Path | str, threshold: float | None = None,
                use_orientations: bool = False) -> tuple[Sim3, dict]:
    """The similarity from WORK's frame to the GT's: RANSAC over the mapping-image camera centres, then
    (use_orientations) a least-squares fit on the inliers' centres and camera axes. The residual (centre
    error in GT units, rotation error in degrees) is over every common image, outliers included."""
    gt = load_gt_poses(gt_dir)
    poses = work_camera_poses(work)
    centres = {n: p.center for n, p in poses.items()}
    pairs = _match_names(list(centres), gt)
    if len(pairs) < 3:
        raise PramError(f"only {len(pairs)} images of {work.root}'s map have a GT pose in {gt_dir}: cannot align "
                        f"(names must be the same)")
    names = sorted(pairs)
    src = np.stack([centres[n] for n in names])
    dst = np.stack([gt[pairs[n]].center for n in names])
    if threshold is None:  # 5 % of the GT cameras' spread: centimetres in a room, metres on a street
        threshold = 0.05 * float(np.median(np.linalg.norm(dst - dst.mean(0), axis=1)))
        threshold = max(threshold, 1e-9)
    sim, inliers = ransac_sim3(src, dst, threshold)
    if use_orientations:
        # Centres alone leave the rotation about a near-straight camera path (a hand-held sweep)
        # unconstrained: the inliers' camera axes, as points at the scene's scale, pin it down.
        length = float(np.median(np.linalg.norm(dst - dst.mean(0), axis=1))) or 1.0
        src_r = np.stack([poses[n].R for n in names])[inliers]
        dst_r = np.stack([gt[pairs[n]].R for n in names])[inliers]
        sim = umeyama(_with_axes(src[inliers], src_r, length / sim.scale), _with_axes(dst[inliers], dst_r, length))
    err = np.linalg.norm(sim.apply(src) - dst, axis=1)
    rot = rotation_error_deg(sim, [poses[n] for n in names], [gt[pairs[n]] for n in names])
    stats = {"images": len(names), "inliers": int(inliers.sum()), "threshold": float(threshold),
             "scale": float(sim.scale), "used_orientations": bool(use_orientations),
             "median_centre_error": float(np.median(err)), "max_centre_error": float(err.max()),
             "mean_centre_error": float(err.mean()), "median_rotation_error_deg": float(np.median(rot)),
             "max_rotation_error_deg": float(rot.max())}
    return sim, stats


def evaluate_pose_file_aligned(poses_path: Path | str, gt_dir: Path | str, queries_path: Path | str,
                               work: WorkDir | Path | str, thresholds=None, use_orientations: bool = False,
                               rotation_warn_deg: float | None = None) -> dict:
    """`pram evaluate --align WORK`: METRICS.json's accuracy part after the alignment, with an
    `alignment` section (scale, inliers, median / max camera-centre error of the mapping images)."""
    from ..config import EvalConfig
    sim, stats = align_to_gt(WorkDir.of(work), gt_dir, use_orientations=use_orientations)
    warn = EvalConfig.align_rotation_warn_deg if rotation_warn_deg is None else rotation_warn_deg
    if stats["median_rotation_error_deg"] > warn:
        logger.warning("after the alignment the map's mapping cameras are turned a median %.1f deg (max %.1f) "
                       "from the GT's: the map and the GT disagree on more than their frame, and recall at "
                       "the degree thresholds measures that too (benchmarks/gt_consistency.py tells whether "
                       "the GT agrees with the images)", stats["median_rotation_error_deg"],
                       stats["max_rotation_error_deg"])
    gt = load_gt_poses(gt_dir)
    est = read_poses(poses_path)
    queries = read_query_list(queries_path)
    aligned = {}
    for n, p in est.items():
        key = n if n in gt or "/" not in n else n.split("/", 1)[1]
        aligned[key] = sim.transform_pose(p)
    m = pose_metrics(pose_errors(aligned, gt, queries), thresholds)
    m["alignment"] = stats
    return m
