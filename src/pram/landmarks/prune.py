"""Adaptive landmark-wise 3D point pruning (paper Sec. 3.2, Fig. 3).

For one landmark, walk its reference images F_1, F_2, ... by decreasing number of observed points.
F_1 (the VRF) keeps all its points. At F_i, each point it observes that is still undecided is
projected into every earlier image F_j (j < i); it is dropped if, in one of them, it lands within
lambda_o pixels of a point kept at step j (the points kept at step j are observed by F_j and their
positions there are their projections). Otherwise it is kept. A decided point is never revisited:
a dropped point does not shadow later points, and points observed by the same image are never
compared with each other (F_i keeps all its non-overlapping points).

prune_landmark_to_coverage picks the radius per landmark: the smallest of a grid after which the VRF
observes a given share of the kept points (LandmarkConfig.prune_min_vrf_coverage).
"""
from __future__ import annotations

from typing import Callable, Sequence

import numpy as np
import pycolmap
from scipy.spatial import cKDTree

from ..geometry import in_image, project_points

Projector = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


def make_projector(camera: pycolmap.Camera, R: np.ndarray, t: np.ndarray) -> Projector:
    """xyz (M, 3) -> (uv (M, 2) OpenCV pixels, valid (M,): in front of the camera and inside the image)."""
    W, H = camera.width, camera.height

    def project(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        uv, z = project_points(xyz, R, t, camera)
        valid = (z > 1e-6) & np.isfinite(uv).all(1) & in_image(uv, W, H)
        return uv, valid

    return project


def prune_landmark(xyz: np.ndarray, image_points: Sequence[np.ndarray], projectors: Sequence[Projector],
                   radius: float = 25.0) -> np.ndarray:
    """Keep-mask over the landmark's (M, 3) points. image_points[i]: indices (into xyz) of the points
    observed by the i-th image, images sorted by decreasing observation count; projectors[i] projects
    into that image."""
    M = len(xyz)
    keep = np.zeros(M, dtype=bool)
    decided = np.zeros(M, dtype=bool)
    trees: list[cKDTree | None] = []  # kept points of step j, at their positions in image j
    for i, (pts, proj) in enumerate(zip(image_points, projectors)):
        pts = np.asarray(pts, dtype=np.int64)
        cand = pts[~decided[pts]]
        ok = np.ones(len(cand), dtype=bool)
        for j in range(i):
            if trees[j] is None or not ok.any():
                continue
            live = np.nonzero(ok)[0]
            uv, valid = projectors[j](xyz[cand[live]])
            if not valid.any():
                continue
            hit = np.zeros(len(live), dtype=bool)
            d, _ = trees[j].query(uv[valid], k=1, distance_upper_bound=radius)
            hit[valid] = d < radius
            ok[live[hit]] = False
        keep[cand[ok]] = True
        decided[cand] = True
        new = cand[ok]
        tree = None
        if len(new):
            uv, valid = proj(xyz[new])
            if valid.any():
                tree = cKDTree(uv[valid])
        trees.append(tree)
    return keep


def radius_steps(radius: float, max_radius: float, factor: float = 1.25) -> list[float]:
    """radius, radius * factor, ... up to and including max_radius."""
    out = [radius]
    while out[-1] * factor < max_radius:
        out.append(out[-1] * factor)
    if max_radius > out[-1]:
        out.append(max_radius)
    return out


def prune_landmark_to_coverage(xyz: np.ndarray, image_points: Sequence[np.ndarray], projectors: Sequence[Projector],
                               radii: Sequence[float], min_coverage: float) -> tuple[np.ndarray, float]:
    """prune_landmark at the smallest of radii (ascending) after which the first image (the VRF, which
    keeps all its points) observes >= min_coverage of the kept points; the last radius if none does.
    Returns (keep-mask, radius used)."""
    if not len(radii):
        raise ValueError("no pruning radius given")
    n_first = len(np.unique(image_points[0])) if len(image_points) else 0
    for r in radii:
        keep = prune_landmark(xyz, image_points, projectors, r)
        if n_first >= min_coverage * keep.sum():
            break
    return keep, r
