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


def covisible_landmarks(covisibility: np.ndarray, label: int, min_count: int = 1) -> np.ndarray:
    """Labels seen together with `label` (rows (label_a, label_b, count)), `label` included, sorted."""
    cov = np.asarray(covisibility).reshape(-1, 3)
    cov = cov[cov[:, 2] >= min_count]
    others = np.concatenate([cov[cov[:, 0] == label, 1], cov[cov[:, 1] == label, 0]])
    return np.unique(np.concatenate([[label], others]).astype(np.int64))


def unit_rows(d: np.ndarray) -> np.ndarray:
    """Rows scaled to unit L2 norm (float32); row-wise, so unit_rows(d)[i] == unit_rows(d[i:i + 1])[0]."""
    return _unit(d)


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


def mutual_best_in_radius(uv: np.ndarray, kp_xy: np.ndarray, p: np.ndarray | None, q: np.ndarray | None,
                          radius: float, min_sim: float, tiles: int = 256, max_block: int = 1 << 21
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (keypoint, point) that are each other's best partner among the pairs within `radius`
    pixels whose score is at least min_sim. Score: the cosine of the unit descriptors p (points) and q
    (keypoints), or minus the pixel distance when they are None (min_sim then unused).

    The image is cut into about `tiles` square tiles, none smaller than the radius: the points of a
    tile can only pair with keypoints of its 3 x 3 tiles, so each tile costs one small dense product.
    A wide radius gives every point tens of keypoints, and these products cost far less than gathering
    two descriptors per pair; few tiles keep the per-tile overhead small at narrow radii. A tile's
    points are taken in blocks of at most max_block (point, keypoint) entries, so a radius as wide as
    the image does not build one image-sized matrix."""
    none = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    M, N = len(uv), len(kp_xy)
    if M == 0 or N == 0:
        return none
    both = np.concatenate([uv, kp_xy])
    extent = np.maximum(both.max(0) - both.min(0), 1.0)
    cell = max(float(radius), float(np.sqrt(extent[0] * extent[1] / tiles)), 1e-6)
    origin = both.min(0)
    pc = np.floor((uv - origin) / cell).astype(np.int64) + 1
    kc = np.floor((kp_xy - origin) / cell).astype(np.int64) + 1
    ny = int(max(pc[:, 1].max(), kc[:, 1].max())) + 2
    nx = int(max(pc[:, 0].max(), kc[:, 0].max())) + 2
    pkey, kkey = pc[:, 0] * ny + pc[:, 1], kc[:, 0] * ny + kc[:, 1]
    k_order = np.argsort(kkey, kind="stable")
    k_off = np.concatenate([[0], np.cumsum(np.bincount(kkey, minlength=nx * ny))])
    p_order = np.argsort(pkey, kind="stable")
    p_tiles, starts = np.unique(pkey[p_order], return_index=True)
    ends = np.r_[starts[1:], M]
    r2 = float(radius) ** 2
    best_kp = np.full(M, -1, np.int64)  # of each point
    best_pt = np.full(N, -1, np.int64)  # of each keypoint
    best_pt_score = np.full(N, -np.inf)
    neighbours = np.array([dx * ny + dy for dx in (-1, 0, 1) for dy in (-1, 0, 1)])
    blocks = []  # (points, candidate keypoints) per tile, the points cut so a block stays small
    for tile, a, b in zip(p_tiles, starts, ends):
        cand = np.concatenate([k_order[k_off[c]:k_off[c + 1]] for c in tile + neighbours])
        if len(cand):
            rows = max(1, max_block // len(cand))
            blocks += [(p_order[r:min(r + rows, b)], cand) for r in range(a, b, rows)]
    for pts, cand in blocks:
        dx = uv[pts, 0, None] - kp_xy[None, cand, 0]
        dy = uv[pts, 1, None] - kp_xy[None, cand, 1]
        d2 = dx * dx
        d2 += dy * dy
        if p is None:
            score = np.where(d2 <= r2, -np.sqrt(d2), -np.inf)
        else:
            score = p[pts] @ q[cand].T
            score[(d2 > r2) | (score < min_sim)] = -np.inf
        j = score.argmax(1)
        ok = np.isfinite(score[np.arange(len(pts)), j])
        best_kp[pts[ok]] = cand[j[ok]]
        i = score.argmax(0)
        col = score[i, np.arange(len(cand))]
        up = col > best_pt_score[cand]
        best_pt_score[cand[up]] = col[up]
        best_pt[cand[up]] = pts[i[up]]
    pts = np.nonzero(best_kp >= 0)[0]
    mutual = best_pt[best_kp[pts]] == pts
    return best_kp[pts[mutual]], pts[mutual]


@dataclass
class Refinement:
    pose: PoseEstimate | None  # None: the re-estimation failed
    num_matches: int
    keypoint_ids: np.ndarray  # the 2D-3D matches used (indices into the given keypoints / points)
    point_ids: np.ndarray


def refine_with_covisible(keypoints: np.ndarray, descriptors: np.ndarray, xyz: np.ndarray,
                          point_descriptors: np.ndarray, initial: PoseEstimate, camera, cfg: LocalizerConfig,
                          radius: float | Sequence[float] | None = None, normalized: bool = False,
                          passes: int = 1) -> Refinement:
    """Match the points to keypoints by projection with the current pose and re-estimate the pose, one
    round per radius of `radius` (default cfg.refine_radius_px; a number: one round): a wide first round
    can pull in a pose that is off by many pixels, the narrower ones then drop the wrong matches the wide
    one let in. Returns the last successful re-estimate (or pose None if the first fails). normalized:
    point_descriptors are unit rows already (see match_by_projection).

    passes: the rounds are run again from the pose of the last pass, up to this many passes in all, as
    long as each pass ends with more inliers than the one before (the first pass from a pose far off
    often stops halfway; a start that is already right gains nothing and ends it after one more)."""
    radii = [float(r) for r in np.atleast_1d(cfg.refine_radius_px if radius is None else radius)]
    dim = point_descriptors.shape[1] if np.ndim(point_descriptors) == 2 else 0
    if dim > 0:  # once for all rounds, not per round
        descriptors = _unit(np.asarray(descriptors)[:, :dim])
        if not normalized:
            point_descriptors = _unit(point_descriptors)
    keypoints = np.asarray(keypoints)

    def one_pass(start: PoseEstimate) -> Refinement:
        pose: PoseEstimate | None = None
        current = start
        kp = pt = np.zeros(0, np.int64)
        for radius_i in radii:
            kp_i, pt_i = match_by_projection(keypoints, descriptors, xyz, point_descriptors, current.R, current.t,
                                             camera, radius_i, cfg.refine_descriptor_min_sim, normalized=True)
            est = estimate_pose(keypoints[kp_i], xyz[pt_i], camera, cfg.ransac, cfg.min_matches, cfg.pose_backend)
            if est is None:
                if pose is None:  # report what the failed first attempt had
                    kp, pt = kp_i, pt_i
                break
            pose, current, kp, pt = est, est, kp_i, pt_i
        return Refinement(pose, len(kp), kp, pt)

    result = one_pass(initial)
    for _ in range(max(1, int(passes)) - 1):
        if result.pose is None:
            break
        again = one_pass(result.pose)
        if again.pose is None or again.pose.num_inliers <= result.pose.num_inliers:
            break
        result = again
    return result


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
