"""Pose refinement with co-visible landmarks (paper Algorithm 1, step 4).

The 3D points of the landmarks co-visible with the one that gave the initial pose (itself included)
are projected into the query with that pose. Each projection is matched to a query keypoint within
`radius` pixels by descriptor similarity: a pair is kept when it is the mutual best inside the radius
and its cosine similarity is at least `min_sim`. Without descriptors (descriptor_dim 0) the mutual
nearest keypoint by pixel distance is taken. The pose is then re-estimated (RANSAC + refinement) from
all these 2D-3D matches.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..config import LocalizerConfig
from ..geometry import in_image, project_points
from .pose import PoseEstimate, estimate_pose
from .radius_search import mutual_best_in_radius


def covisible_landmarks(covisibility: np.ndarray, label: int, min_count: int = 1) -> np.ndarray:
    """Labels seen together with `label` (rows (label_a, label_b, count)), `label` included, sorted."""
    cov = np.asarray(covisibility).reshape(-1, 3)
    cov = cov[cov[:, 2] >= min_count]
    others = np.concatenate([cov[cov[:, 0] == label, 1], cov[cov[:, 1] == label, 0]])
    return np.unique(np.concatenate([[label], others]).astype(np.int64))


def unit_rows(d: np.ndarray) -> np.ndarray:
    """Rows scaled to unit L2 norm (float32); row-wise, so unit_rows(d)[i] == unit_rows(d[i:i + 1])[0]."""
    return _unit(d)


def query_unit_rows(descriptors: np.ndarray, point_descriptors: np.ndarray) -> np.ndarray:
    """Query descriptors as `normalized=True` takes them: cut to the points' dimension and unit rows
    (unchanged when the points carry no descriptors)."""
    dim = point_descriptors.shape[1] if np.ndim(point_descriptors) == 2 else 0
    return _unit(np.asarray(descriptors)[:, :dim]) if dim > 0 else np.asarray(descriptors)


def _unit(d: np.ndarray) -> np.ndarray:
    d = np.asarray(d, np.float32)
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-8)


def match_by_projection(keypoints: np.ndarray, descriptors: np.ndarray, xyz: np.ndarray,
                        point_descriptors: np.ndarray, R: np.ndarray, t: np.ndarray, camera,
                        radius: float, min_sim: float, normalized: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Mutual-best matches between query keypoints (OpenCV pixels) and 3D points projected with (R, t),
    within `radius` pixels. Returns (keypoint indices, point indices). normalized: both descriptor
    arrays are already unit rows (the query's cut to the points' dimension), as unit_rows gives them."""
    none = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    if len(keypoints) == 0 or len(xyz) == 0:
        return none
    uv, z = project_points(xyz, R, t, camera)
    w, h = int(camera.width), int(camera.height)
    vis = np.nonzero((z > 0) & in_image(uv, w, h, margin=radius))[0]
    if len(vis) == 0:
        return none
    dim = point_descriptors.shape[1] if point_descriptors.ndim == 2 else 0
    p = q = None
    if dim > 0:
        # normalising the full arrays once is cheaper than per tile
        q = np.asarray(descriptors, np.float32) if normalized else _unit(np.asarray(descriptors)[:, :dim])
        p = np.asarray(point_descriptors if normalized else _unit(point_descriptors), np.float32)[vis]
    kp, pt = mutual_best_in_radius(uv[vis], np.asarray(keypoints, np.float64), p, q, radius, min_sim)
    return kp, vis[pt]


@dataclass
class Refinement:
    pose: PoseEstimate | None  # None: the re-estimation failed
    num_matches: int
    keypoint_ids: np.ndarray  # the 2D-3D matches used (indices into the given keypoints / points)
    point_ids: np.ndarray
    passes: int = 1  # passes run (the last one may have stopped early)
    shift_px: float | None = None  # how far the first pass moved the inliers' projections (refine_again_shift_px)


def refine_with_covisible(keypoints: np.ndarray, descriptors: np.ndarray, xyz: np.ndarray,
                          point_descriptors: np.ndarray, initial: PoseEstimate, camera, cfg: LocalizerConfig,
                          radius: float | Sequence[float] | None = None, normalized: bool = False,
                          passes: int = 1) -> Refinement:
    """Match the points to keypoints by projection with the current pose and re-estimate the pose, one
    round per radius of `radius` (default cfg.refine_radius_px; a number: one round): a wide first round
    can pull in a pose that is off by many pixels, the narrower ones then drop the wrong matches the wide
    one let in. Returns the last successful re-estimate (or pose None if the first fails). normalized:
    both descriptor arrays are unit rows already, the query's cut to the points' dimension
    (query_unit_rows), as in match_by_projection.

    passes: the rounds are run again from the pose of the last pass, up to this many passes in all, as
    long as each pass ends with more inliers than the one before (the first pass from a pose far off
    often stops halfway; a start that is already right gains nothing and ends it after one more). A
    pass after the first stops after its widest round when that round's pose moves the inliers'
    projections by less than cfg.refine_still_px (median) from where the last pass ended; and no pass
    after the first runs when the first moved them by at most cfg.refine_again_shift_px from `initial`
    (a start that was close already). The widest round of each pass matches at most
    cfg.refine_wide_round_max_points of the points."""
    radii = [float(r) for r in np.atleast_1d(cfg.refine_radius_px if radius is None else radius)]
    if not normalized:  # once for all rounds, not per round
        descriptors = query_unit_rows(descriptors, point_descriptors)
        if np.ndim(point_descriptors) == 2 and point_descriptors.shape[1] > 0:
            point_descriptors = _unit(point_descriptors)
    keypoints = np.asarray(keypoints)

    still_px = float(cfg.refine_still_px)
    # the widest round of a pass only moves the pose closer for the narrower ones: a subset of the
    # points, spread evenly over them, does that for a fraction of its cost (the widest is the dearest)
    wide_max = int(cfg.refine_wide_round_max_points or 0)
    wide = None
    if len(radii) > 1 and 0 < wide_max < len(xyz):
        wide = np.unique(np.linspace(0, len(xyz) - 1, wide_max).astype(np.int64))
        wide_xyz = xyz[wide]
        wide_desc = point_descriptors[wide] if np.ndim(point_descriptors) == 2 else point_descriptors

    def round_matches(i: int, radius_i: float, current: PoseEstimate) -> tuple[np.ndarray, np.ndarray]:
        if i == 0 and wide is not None:
            kp_i, pt_i = match_by_projection(keypoints, descriptors, wide_xyz, wide_desc, current.R, current.t,
                                             camera, radius_i, cfg.refine_descriptor_min_sim, normalized=True)
            return kp_i, wide[pt_i]
        return match_by_projection(keypoints, descriptors, xyz, point_descriptors, current.R, current.t,
                                   camera, radius_i, cfg.refine_descriptor_min_sim, normalized=True)

    def one_pass(start: PoseEstimate, again: bool = False) -> Refinement | None:
        pose: PoseEstimate | None = None
        current = start
        kp = pt = np.zeros(0, np.int64)
        for i, radius_i in enumerate(radii):
            kp_i, pt_i = round_matches(i, radius_i, current)
            est = estimate_pose(keypoints[kp_i], xyz[pt_i], camera, cfg.ransac, cfg.min_matches, cfg.pose_backend)
            if est is None:
                if pose is None:  # report what the failed first attempt had
                    kp, pt = kp_i, pt_i
                break
            if again and i == 0 and len(radii) > 1 and still_px > 0 and \
                    projection_shift_px(xyz[pt_i[est.inliers]], start, est, camera) < still_px:
                return None  # the widest round stays where the last pass ended: so would the narrower ones
            pose, current, kp, pt = est, est, kp_i, pt_i
        return Refinement(pose, len(kp), kp, pt)

    result = one_pass(initial)
    run = 1
    again_px = float(cfg.refine_again_shift_px)
    shift = None
    if result.pose is not None and again_px > 0 and int(passes) > 1:
        # a start close to the pose the first pass ended in needs no second pass
        shift = projection_shift_px(xyz[result.point_ids[result.pose.inliers]], initial, result.pose, camera)
        if shift <= again_px:
            passes = 1
    for _ in range(max(1, int(passes)) - 1):
        if result.pose is None:
            break
        again = one_pass(result.pose, again=True)
        run += 1
        if again is None or again.pose is None or again.pose.num_inliers <= result.pose.num_inliers:
            break
        result = again
    result.passes, result.shift_px = run, shift
    return result


def projection_shift_px(xyz: np.ndarray, a: PoseEstimate, b: PoseEstimate, camera) -> float:
    """Median distance (pixels) between the projections of the points with pose a and with pose b."""
    if len(xyz) == 0:
        return float("inf")
    ua, _ = project_points(xyz, a.R, a.t, camera)
    ub, _ = project_points(xyz, b.R, b.t, camera)
    return float(np.median(np.linalg.norm(ua - ub, axis=1)))


def refine_with_matcher(query, keypoint_ids: np.ndarray, xyz: np.ndarray, point_descriptors: np.ndarray,
                        initial: PoseEstimate, camera, matcher, cfg: LocalizerConfig) -> Refinement:
    """Like refine_with_covisible, but the 2D-3D matches come from the learned matcher (LighterGlue /
    LightGlue): the points projected with the initial pose form a virtual image of the query, and the
    matcher sees both their positions and their stored descriptors."""
    from ..features.base import Features
    none = Refinement(None, 0, np.zeros(0, np.int64), np.zeros(0, np.int64))
    uv, z = project_points(xyz, initial.R, initial.t, camera)
    w, h = int(camera.width), int(camera.height)
    vis = np.nonzero((z > 0) & in_image(uv, w, h))[0]
    if len(vis) < cfg.min_matches or len(keypoint_ids) == 0:
        return none
    virtual = Features(uv[vis].astype(np.float32), np.ones(len(vis), np.float32),
                       np.ascontiguousarray(point_descriptors[vis], dtype=np.float32), (w, h))
    m = matcher.match(query.subset(keypoint_ids), virtual)
    if len(m) < cfg.min_matches:
        return none
    kp, pt = keypoint_ids[m.indices[:, 0]], vis[m.indices[:, 1]]
    est = estimate_pose(query.keypoints[kp], xyz[pt], camera, cfg.ransac, cfg.min_matches, cfg.pose_backend)
    return Refinement(est, len(kp), kp, pt)
