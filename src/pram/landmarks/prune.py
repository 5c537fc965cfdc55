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


class LandmarkProjections:
    """The landmark's points projected into each of its reference images, on first use and once: the
    radii that prune_landmark_to_coverage tries share them."""

    def __init__(self, xyz: np.ndarray, projectors: Sequence[Projector]):
        self.xyz, self.projectors = xyz, projectors
        self._cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def __getitem__(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        if i not in self._cache:
            self._cache[i] = self.projectors[i](self.xyz)
        return self._cache[i]


def prune_landmark(xyz: np.ndarray, image_points: Sequence[np.ndarray], projectors: Sequence[Projector],
                   radius: float = 25.0, projections: LandmarkProjections | None = None) -> np.ndarray:
    """Keep-mask over the landmark's (M, 3) points. image_points[i]: indices (into xyz) of the points
    observed by the i-th image, images sorted by decreasing observation count; projectors[i] projects
    into that image.

    The points kept at step j never change afterwards, so right after step j every point still
    undecided is tested once against them in image j ("shadowed"); at step i a candidate is dropped
    if an earlier step shadowed it. The same decisions as testing each candidate against every earlier
    image at its own step, with one k-d tree query per image instead of one per pair of images (the
    images of a landmark grow with the density of the capture: the pairs grew quadratically)."""
    M = len(xyz)
    proj = projections if projections is not None else LandmarkProjections(xyz, projectors)
    keep = np.zeros(M, dtype=bool)
    decided = np.zeros(M, dtype=bool)
    shadowed = np.zeros(M, dtype=bool)  # within radius of a point kept at an earlier step, in its image
    last = len(image_points) - 1
    for i, pts in enumerate(image_points):
        pts = np.asarray(pts, dtype=np.int64)
        cand = pts[~decided[pts]]
        new = cand[~shadowed[cand]]
        keep[new] = True
        decided[cand] = True
        if not len(new) or i == last:
            continue
        uv, valid = proj[i]
        src = new[valid[new]]
        if not len(src):
            continue
        rest = np.nonzero(~decided & ~shadowed & valid)[0]
        if len(rest):
            d, _ = cKDTree(uv[src]).query(uv[rest], k=1, distance_upper_bound=radius)
            shadowed[rest[d < radius]] = True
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
    projections = LandmarkProjections(xyz, projectors)
    for r in radii:
        keep = prune_landmark(xyz, image_points, projectors, r, projections)
        if n_first >= min_coverage * keep.sum():
            break
    return keep, r
