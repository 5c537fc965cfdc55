"""3D point filter (paper Sec. 3.1): keep points that are spatially consistent with their neighbours.

The paper keeps X if V(X, lambda_n) <= lambda_v, "the covariance of X with its lambda_n nearest
neighbours", without defining V. We use the share of the neighbourhood's total variance that X alone
accounts for:

    S = {X} + its n nearest neighbours,  c = mean(S)
    V(X) = |X - c|^2 / sum_{p in S} |p - c|^2          (= |X - c|^2 / ((n+1) trace(cov S)))

V is scale free and lies in [0, n/(n+1)). A point inside a homogeneous neighbourhood accounts for
about 1/(n+1) (~0.05 for n = 20) of it; a point far from its neighbours accounts for nearly all of it.
With d = distance of X from its neighbours' centroid and s^2 their mean squared spread,
V = n d^2 / ((n+1)((n+1) s^2 + d^2)), so lambda_v = 0.2 keeps X while d < ~2.4 s: points on the
border of a surface or at the end of a line (V ~ 0.1) are kept, isolated mis-triangulations are not.

Being scale free, V cannot see a diffuse cloud of wrong points far from the scene (matches across
repeated textures triangulated metres behind a wall or under the floor): each of them sits inside a
neighbourhood of other wrong points as sparse as itself. So a point is also dropped when its
lambda_n-th neighbour is farther than `max_distance_factor` times the median of that distance over
the scene (distance_outliers). On the synthetic building (400 images, seed 1) these clouds were 55 of
its 93 `auto` landmarks, 1 to 80 points each; on the shared real sets the rule drops 0-10 points.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..config import LandmarkConfig


VARIANCE_BLOCK_POINTS = 32768  # points whose neighbourhoods are held at once


def variance_share(xyz: np.ndarray, num_neighbors: int = 20) -> np.ndarray:
    """V(X) above for every point of (P, 3) xyz. Points with fewer than 2 neighbours get 0."""
    xyz = np.asarray(xyz, dtype=np.float64)
    P = len(xyz)
    k = min(num_neighbors, P - 1)
    if k < 2:
        return np.zeros(P)
    tree = cKDTree(xyz)
    v = np.zeros(P)
    # in blocks of points: the (block, k+1, 3) neighbourhoods of every point at once were ~1.8 KB a point
    for b0 in range(0, P, VARIANCE_BLOCK_POINTS):
        block = xyz[b0:b0 + VARIANCE_BLOCK_POINTS]
        _, idx = tree.query(block, k=k + 1)  # includes the point itself (distance 0)
        nbh = xyz[idx]  # (block, k+1, 3)
        c = nbh.mean(axis=1, keepdims=True)
        total = np.sum((nbh - c) ** 2, axis=(1, 2))
        own = np.sum((block - c[:, 0]) ** 2, axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            v[b0:b0 + len(block)] = np.where(total > 0, own / total, 0.0)
    return v


def filter_points(xyz: np.ndarray, num_neighbors: int = 20, threshold: float = 0.2) -> np.ndarray:
    """Boolean keep-mask: V(X, num_neighbors) <= threshold."""
    return variance_share(xyz, num_neighbors) <= threshold


def distance_outliers(xyz: np.ndarray, num_neighbors: int = 20, max_distance_factor: float = 10.0) -> np.ndarray:
    """Boolean mask of the points whose num_neighbors-th nearest neighbour is farther than
    max_distance_factor x the median of that distance over all points (none when the factor is <= 0
    or there are too few points)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    k = min(num_neighbors, len(xyz) - 1)
    out = np.zeros(len(xyz), bool)
    if k < 2 or max_distance_factor <= 0:
        return out
    tree = cKDTree(xyz)
    dist = np.concatenate([tree.query(xyz[b0:b0 + VARIANCE_BLOCK_POINTS], k=k + 1)[0][:, -1]
                           for b0 in range(0, len(xyz), VARIANCE_BLOCK_POINTS)])
    median = float(np.median(dist))
    return dist > max_distance_factor * median if median > 0 else out


def keep_mask(xyz: np.ndarray, cfg: LandmarkConfig) -> tuple[np.ndarray, int]:
    """The landmark stage's filter: the covariance test (lambda_n, lambda_v), then the distance test
    on the points it kept (cfg.filter_max_distance_factor). Returns the keep-mask and how many points
    the distance test dropped."""
    keep = filter_points(xyz, cfg.filter_neighbors, cfg.filter_threshold)
    kept = np.nonzero(keep)[0]
    far = kept[distance_outliers(np.asarray(xyz)[kept], cfg.filter_neighbors, cfg.filter_max_distance_factor)]
    keep[far] = False
    return keep, len(far)
