"""Matching guided by known poses (posed mapping): each keypoint of image A may only match keypoints of B
within a few pixels of its epipolar line, and the matches are the mutual nearest neighbours on the
descriptors among those candidates, with a ratio test inside the band.

The band (Sampson distance <= `MatcherConfig.guided_epipolar_px`, the same measure the verification of the known-pose
triangulation applies) leaves a keypoint a handful of candidates instead of B's thousands, so plain
descriptor nearest neighbours become reliable, and the matches pass the verification by construction.
Costs: two (N0, N1) products (descriptors, epipolar residuals) per pair, in row chunks so memory stays
flat: ~0.05 s for 2048 x 2048 keypoints on one core against ~0.6 s of LighterGlue.
"""
from __future__ import annotations

import numpy as np

from ..config import MatcherConfig
from ..features.base import Features, Matches, empty_matches
from ..geometry import Camera, Pose
from .reconstruction import fundamental_from_poses, midpoint_depths, undistorted_pixels

ROWS_PER_CHUNK = 1024  # (chunk, N1) float32 matrices: 8 MB for 2048 keypoints in B


def _unit(d: np.ndarray) -> np.ndarray:
    d = np.asarray(d, np.float32)
    n = np.linalg.norm(d, axis=1, keepdims=True)
    return d / np.maximum(n, 1e-12)


def _in_front(x0: np.ndarray, x1: np.ndarray, cam0: Camera, pose0: Pose, cam1: Camera, pose1: Pose) -> np.ndarray:
    """Cheirality of matched pinhole pixels: the two rays meet in front of both cameras (parallel rays
    count as in front)."""
    s, u, _ = midpoint_depths(x0, x1, cam0, pose0, cam1, pose1)
    return np.isnan(s) | ((s > 0) & (u > 0))


def guided_match(f0: Features, f1: Features, cam0: Camera, pose0: Pose, cam1: Camera, pose1: Pose,
                 cfg: MatcherConfig | None = None) -> Matches:
    """Mutual nearest neighbours on the descriptors among the keypoint pairs within
    cfg.guided_epipolar_px (Sampson distance) of each other's epipolar lines under the known poses, with
    cfg.guided_ratio and cfg.guided_min_similarity. Scores are the cosine similarities."""
    cfg = cfg or MatcherConfig()
    if len(f0) == 0 or len(f1) == 0:
        return empty_matches()
    x0, x1 = undistorted_pixels(cam0, f0.keypoints), undistorted_pixels(cam1, f1.keypoints)
    F = fundamental_from_poses(cam0, pose0, cam1, pose1)
    h0 = np.concatenate([x0, np.ones((len(x0), 1))], 1)
    h1 = np.concatenate([x1, np.ones((len(x1), 1))], 1)
    lines1 = (h0 @ F.T).astype(np.float32)  # epipolar lines of A's keypoints in B
    lines0 = (h1 @ F).astype(np.float32)  # ... of B's keypoints in A
    den1 = lines1[:, 0] ** 2 + lines1[:, 1] ** 2
    den0 = lines0[:, 0] ** 2 + lines0[:, 1] ** 2
    h1t = h1.astype(np.float32).T
    d0, d1t = _unit(f0.descriptors), _unit(f1.descriptors).T
    n0, n1 = len(f0), len(f1)
    best_j = np.full(n0, -1, np.int64)
    best_s = np.full(n0, -np.inf, np.float32)
    second_s = np.full(n0, -np.inf, np.float32)
    col_best_s = np.full(n1, -np.inf, np.float32)
    col_best_i = np.full(n1, -1, np.int64)
    thr2 = np.float32(cfg.guided_epipolar_px ** 2)
    for r0 in range(0, n0, ROWS_PER_CHUNK):
        r = slice(r0, min(n0, r0 + ROWS_PER_CHUNK))
        num = lines1[r] @ h1t  # x1^T F x0 per (row, column)
        band = num * num <= thr2 * (den1[r, None] + den0[None])  # squared Sampson <= thr^2
        sim = np.where(band, d0[r] @ d1t, -np.inf)
        if n1 >= 2:
            top2 = np.argpartition(-sim, 1, axis=1)[:, :2]
            v = np.take_along_axis(sim, top2, 1)
            first = np.argmax(v, 1)
            rows = np.arange(len(v))
            best_j[r] = top2[rows, first]
            best_s[r] = v[rows, first]
            second_s[r] = v[rows, 1 - first]
        else:
            best_j[r], best_s[r] = 0, sim[:, 0]
        cb = np.argmax(sim, 0)
        cv = sim[cb, np.arange(n1)]
        better = cv > col_best_s
        col_best_s[better], col_best_i[better] = cv[better], cb[better] + r0
    i = np.nonzero(np.isfinite(best_s) & (best_s >= cfg.guided_min_similarity))[0]
    j = best_j[i]
    keep = col_best_i[j] == i
    # ratio of descriptor distances, sqrt(2 - 2 sim) for unit descriptors; no second candidate passes
    dist1 = np.sqrt(np.maximum(2 - 2 * best_s[i], 0))
    dist2 = np.sqrt(np.maximum(2 - 2 * np.where(np.isfinite(second_s[i]), second_s[i], -1.0), 0))
    keep &= dist1 <= cfg.guided_ratio * dist2
    i, j = i[keep], j[keep]
    front = _in_front(x0[i], x1[j], cam0, pose0, cam1, pose1) if len(i) else np.zeros(0, bool)
    i, j = i[front], j[front]
    return Matches(np.stack([i, j], 1).astype(np.int64), best_s[i].astype(np.float32))


class GuidedPairMatcher:
    """Matches named mapping images by guided_match under their known cameras and poses."""
    name = "guided"

    def __init__(self, cameras: dict[str, Camera], poses: dict[str, Pose], cfg: MatcherConfig):
        self.cameras, self.poses, self.cfg = cameras, poses, cfg

    def match_pair(self, a: str, b: str, fa: Features, fb: Features) -> Matches:
        return guided_match(fa, fb, self.cameras[a], self.poses[a], self.cameras[b], self.poses[b], self.cfg)
