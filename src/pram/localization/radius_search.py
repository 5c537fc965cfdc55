"""Mutual-best pairs between projected points and keypoints within a pixel radius (the inner loop of
matching by projection), in C (`_radius_search.c`, built by pip install).

The keypoints are bucketed in a grid of cells no smaller than the radius, so each point only visits
the keypoints of its 3 x 3 cells and only pairs inside the radius cost a descriptor product. The
dense per-tile products in numpy this replaces spent most of their work on pairs outside a narrow
radius: on 7Scenes rounds 5-6x faster at 15 px, 1.0-1.2x at 60 px, the same pairs
(docs/benchmarks.md, 2026-12-18 evening).
"""
from __future__ import annotations

import numpy as np

from .. import PramError

try:
    from . import _radius_search
except ImportError as e:  # pragma: no cover - a source tree that was never built
    raise PramError(f"pram's compiled radius search is missing ({e}): reinstall with `pip install -e .`") from None

# a tiny radius over a wide extent would otherwise allocate a huge grid (two int64 per cell)
MAX_CELLS_PER_SIDE = 1024


def mutual_best_in_radius(uv: np.ndarray, kp_xy: np.ndarray, p: np.ndarray | None, q: np.ndarray | None,
                          radius: float, min_sim: float) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (keypoint index, point index) that are each other's best partner among the pairs within
    `radius` pixels whose score is at least min_sim. Score: the cosine of the unit descriptors p
    (points, (M, D)) and q (keypoints, (N, D)), or minus the pixel distance when they are None (min_sim
    then unused). Ties go to the lower index. Points are returned in increasing order."""
    uv = np.ascontiguousarray(uv, np.float64).reshape(-1, 2)
    kp_xy = np.ascontiguousarray(kp_xy, np.float64).reshape(-1, 2)
    M, N = len(uv), len(kp_xy)
    if M == 0 or N == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    if not (np.isfinite(uv).all() and np.isfinite(kp_xy).all()):
        raise ValueError("pixel coordinates must be finite")
    use_desc = p is not None
    if use_desc:
        p = np.ascontiguousarray(p, np.float32).reshape(M, -1)
        q = np.ascontiguousarray(q, np.float32).reshape(N, -1)
        if p.shape[1] != q.shape[1]:
            raise ValueError(f"point descriptors are {p.shape[1]}-d, keypoint descriptors {q.shape[1]}-d")
        dim = p.shape[1]
    else:
        p = q = np.zeros(1, np.float32)
        dim = 0
    extent = float(np.max(np.ptp(np.concatenate([uv, kp_xy]), axis=0)))
    cell = max(float(radius), extent / MAX_CELLS_PER_SIDE, 1e-6)
    best_kp = np.empty(M, np.int64)
    best_pt = np.empty(N, np.int64)
    _radius_search.best(uv, kp_xy, p, q, dim, float(radius), float(min_sim), use_desc, cell, best_kp, best_pt)
    pts = np.nonzero(best_kp >= 0)[0]
    mutual = best_pt[best_kp[pts]] == pts
    return best_kp[pts[mutual]], pts[mutual]
