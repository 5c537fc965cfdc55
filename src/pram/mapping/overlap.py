"""Mapping pairs by view overlap under known poses (PairsConfig.rule = "overlap").

1. Seeds: each image with its `seed_neighbors` nearest view-compatible cameras (pairs_from_poses). They
   are matched first; their matches, kept within the epipolar threshold and triangulated two-view,
   give each image sparse depths where it sees the scene.
2. Each image's view is sampled: a GRID of pixels, each at the median depth of the image's nearest
   seed depths (the scene's median depth when an image has too few). The overlap of i in j is the share
   of i's samples that j sees: in front of j, inside its image, viewed from directions at most
   max_view_angle_deg apart and at distances at most MAX_SCALE_RATIO apart. A pair's overlap is the
   smaller of its two directions.
3. Each image keeps its `max_pairs_per_image` best candidates with overlap >= min_overlap, ranked by
   overlap x min(1, median triangulation angle / good_angle_deg) (a pair of almost equal views adds
   little that its neighbours do not); the seeds stay; then the best remaining candidate pairs join
   the pair graph's components (Kruskal), and components that no candidate joins are joined by their
   nearest cameras, so the pair graph is connected.

Memory and time are O(N): candidates come from a k-d tree over the camera centres (at most
MAX_CANDIDATES nearest within twice the scene's far depth), never an N x N matrix.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import h5py
import numpy as np
from scipy.spatial import cKDTree

from ..config import PairsConfig
from ..geometry import Camera, Pose
from .reconstruction import (
    fundamental_from_poses, midpoint_depths, pair_key, pixel_rays, sampson_distance, undistorted_pixels,
)

logger = logging.getLogger("pram")

GRID = (10, 8)  # view samples across the width and height of an image
MAX_CANDIDATES = 64  # nearest cameras considered per image
MAX_SCALE_RATIO = 2.0  # a sample seen from distances further apart is not matchable
MIN_DEPTHS = 20  # seed depths an image needs for depths of its own
DEPTH_NEIGHBORS = 5  # seed depths a sample's depth is the median of
MAX_DEPTHS_PER_IMAGE = 1000
MIN_SEED_ANGLE_DEG = 0.5  # seed matches triangulated at a smaller angle give no depth


@dataclass
class ViewDepths:
    """Sparse depths of one image: OpenCV pixels (M, 2) and camera-frame depths (M,)."""
    xy: np.ndarray
    z: np.ndarray


def triangulate_depths(x0: np.ndarray, x1: np.ndarray, cam0: Camera, pose0: Pose, cam1: Camera, pose1: Pose,
                       min_angle_deg: float = MIN_SEED_ANGLE_DEG) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Midpoint triangulation of matched pinhole pixels: (depth in camera 0, depth in camera 1, valid)
    where valid = in front of both and rays at least min_angle_deg apart."""
    s, u, cos = midpoint_depths(x0, x1, cam0, pose0, cam1, pose1)
    return s, u, (s > 0) & (u > 0) & (cos <= np.cos(np.radians(min_angle_deg)))


def seed_depths(names: Sequence[str], cameras: dict[str, Camera], poses: dict[str, Pose],
                keypoints: dict[str, np.ndarray], matches_path: Path, seeds: Sequence[tuple[str, str]],
                epipolar_px: float, seed: int = 0) -> dict[str, ViewDepths]:
    """Depths of each image's keypoints matched in the seed pairs (within epipolar_px under the poses)."""
    parts: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {n: [] for n in names}
    with h5py.File(matches_path, "r") as fm:
        for a, b in seeds:
            key = pair_key(a, b)
            if key not in fm:
                continue
            m = fm[key]["matches"][()].astype(np.int64)
            if len(m) == 0:
                continue
            ka, kb = keypoints[a][m[:, 0]], keypoints[b][m[:, 1]]
            x0, x1 = undistorted_pixels(cameras[a], ka), undistorted_pixels(cameras[b], kb)
            F = fundamental_from_poses(cameras[a], poses[a], cameras[b], poses[b])
            za, zb, ok = triangulate_depths(x0, x1, cameras[a], poses[a], cameras[b], poses[b])
            ok &= sampson_distance(F, x0, x1) <= epipolar_px
            parts[a].append((ka[ok], za[ok]))
            parts[b].append((kb[ok], zb[ok]))
    rng = np.random.default_rng(seed)
    out = {}
    for n, ps in parts.items():
        xy = np.concatenate([p[0] for p in ps]) if ps else np.zeros((0, 2))
        z = np.concatenate([p[1] for p in ps]) if ps else np.zeros(0)
        if len(z) > MAX_DEPTHS_PER_IMAGE:
            keep = rng.choice(len(z), MAX_DEPTHS_PER_IMAGE, replace=False)
            xy, z = xy[keep], z[keep]
        out[n] = ViewDepths(np.asarray(xy, np.float64), np.asarray(z, np.float64))
    return out


def view_samples(cam: Camera, pose: Pose, depths: ViewDepths, fallback_depth: float) -> np.ndarray:
    """(GRID[0] * GRID[1], 3) world points sampling the view: a pixel grid at the local seed depth."""
    gx = (np.arange(GRID[0]) + 0.5) * cam.width / GRID[0] - 0.5
    gy = (np.arange(GRID[1]) + 0.5) * cam.height / GRID[1] - 0.5
    px = np.stack(np.meshgrid(gx, gy), -1).reshape(-1, 2)
    if len(depths.z) >= MIN_DEPTHS:
        _, idx = cKDTree(depths.xy).query(px, k=min(DEPTH_NEIGHBORS, len(depths.z)))
        z = np.median(depths.z[idx.reshape(len(px), -1)], axis=1)
    else:
        z = np.full(len(px), fallback_depth)
    rays = pixel_rays(cam, pose, px + 0.5)
    return pose.center + rays * z[:, None]


def directed_overlap(samples: np.ndarray, center_i: np.ndarray, cams: Sequence[Camera], poses: Sequence[Pose],
                     max_view_angle_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """For each camera j: the share of `samples` (seen from center_i) that j sees, and the median angle
    (degrees) between the two viewing rays over the samples j sees (0 if none). Pinhole projection
    (distortion is left out of an estimate)."""
    if not len(cams):
        return np.zeros(0), np.zeros(0)
    R = np.stack([p.R for p in poses])  # (M, 3, 3)
    t = np.stack([p.t for p in poses])
    c = np.stack([p.center for p in poses])
    K = np.stack([cam.K for cam in cams])
    size = np.array([[cam.width, cam.height] for cam in cams], np.float64)
    pc = np.einsum("mij,sj->msi", R, samples) + t[:, None]  # (M, S, 3) in each camera j
    z = pc[..., 2]
    front = z > 1e-9
    xy = pc[..., :2] / np.where(front, z, 1.0)[..., None]
    uv = xy * K[:, None, [0, 1], [0, 1]] + K[:, None, :2, 2]  # COLMAP pixels: inside is [0, W] x [0, H]
    inside = front & np.all((uv >= 0) & (uv <= size[:, None]), axis=-1)
    vi = samples - center_i  # (S, 3)
    vj = samples[None] - c[:, None]  # (M, S, 3)
    di = np.linalg.norm(vi, axis=1)
    dj = np.linalg.norm(vj, axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        cos = np.einsum("sk,msk->ms", vi, vj) / (di[None] * dj)
        ratio = dj / di[None]
    seen = inside & (cos >= np.cos(np.radians(max_view_angle_deg))) & (ratio <= MAX_SCALE_RATIO) \
        & (ratio >= 1 / MAX_SCALE_RATIO)
    share = seen.mean(axis=1)
    angle = np.zeros(len(cams))
    rows = seen.any(axis=1)
    if rows.any():
        angles = np.degrees(np.arccos(np.clip(np.where(seen[rows], cos[rows], np.nan), -1, 1)))
        angle[rows] = np.nanmedian(angles, axis=1)
    return share, angle


class _Components:
    def __init__(self, n: int):
        self.parent = list(range(n))

    def find(self, i: int) -> int:
        while self.parent[i] != i:
            self.parent[i] = self.parent[self.parent[i]]
            i = self.parent[i]
        return i

    def join(self, i: int, j: int) -> bool:
        a, b = self.find(i), self.find(j)
        if a == b:
            return False
        self.parent[max(a, b)] = min(a, b)
        return True


def overlap_pairs(names: Sequence[str], cameras: dict[str, Camera], poses: dict[str, Pose],
                  depths: dict[str, ViewDepths], cfg: PairsConfig,
                  seeds: Sequence[tuple[str, str]] = ()) -> tuple[list[tuple[str, str]], dict]:
    """The pairs of the module docstring (seeds included), ordered by name index; and a summary."""
    names = list(names)
    n = len(names)
    if n < 2:
        return [], {"pairs": 0}
    index = {m: i for i, m in enumerate(names)}
    centers = np.stack([poses[m].center for m in names])
    axes = np.stack([poses[m].R[2] for m in names])
    all_z = np.concatenate([depths[m].z for m in names if len(depths[m].z)] or [np.zeros(0)])
    own = sum(len(depths[m].z) >= MIN_DEPTHS for m in names)
    if len(all_z):
        median_z, far_z = float(np.median(all_z)), float(np.percentile(all_z, 95))
    else:  # no seed depth at all: a depth of the typical camera spacing's scale
        spacing = cKDTree(centers).query(centers, k=2)[0][:, 1]
        median_z = far_z = max(float(np.median(spacing)) * 10, 1e-6)
    samples = [view_samples(cameras[m], poses[m], depths[m], median_z) for m in names]
    tree = cKDTree(centers)
    k = min(n, MAX_CANDIDATES + 1)
    dist, idx = tree.query(centers, k=k, distance_upper_bound=2 * far_z * MAX_SCALE_RATIO)
    dist, idx = dist.reshape(n, -1), idx.reshape(n, -1)
    cos_min = np.cos(np.radians(cfg.max_view_angle_deg))
    cand: dict[tuple[int, int], list[float]] = {}  # (i, j) i < j -> [share i in j, share j in i, angle]
    for i in range(n):
        js = [int(j) for j in idx[i] if j < n and j != i and axes[j] @ axes[i] >= cos_min]
        if not js:
            continue
        share, angle = directed_overlap(samples[i], centers[i], [cameras[names[j]] for j in js],
                                        [poses[names[j]] for j in js], cfg.max_view_angle_deg)
        for j, s, a in zip(js, share, angle):
            e = cand.setdefault((min(i, j), max(i, j)), [0.0, 0.0, 0.0])
            e[0 if i < j else 1] = s
            e[2] = max(e[2], a)
    score = {}
    for e, (s_ij, s_ji, a) in cand.items():
        ov = min(s_ij, s_ji)
        if ov > 0:
            w = min(1.0, a / cfg.good_angle_deg) if cfg.good_angle_deg > 0 else 1.0
            score[e] = (ov, ov * w)
    chosen = {(min(index[a], index[b]), max(index[a], index[b])) for a, b in seeds}
    per_image: list[list[tuple[float, int]]] = [[] for _ in range(n)]
    for (i, j), (ov, s) in score.items():
        if ov >= cfg.min_overlap:
            per_image[i].append((s, j))
            per_image[j].append((s, i))
    for i, lst in enumerate(per_image):
        for _, j in sorted(lst, key=lambda t: (-t[0], t[1]))[:cfg.max_pairs_per_image]:
            chosen.add((min(i, j), max(i, j)))
    comps = _Components(n)
    for i, j in chosen:
        comps.join(i, j)
    joined = 0
    for (i, j), _ in sorted(score.items(), key=lambda t: (-t[1][0], t[0])):
        if comps.join(i, j):
            chosen.add((i, j))
            joined += 1
    nearest_joins = _join_by_nearest(centers, comps, chosen)
    if nearest_joins:
        logger.warning("overlap pairs: %d groups of images overlap no other group; joined by their nearest "
                       "cameras", nearest_joins)
    pairs = [(names[i], names[j]) for i, j in sorted(chosen)]
    summary = {"pairs": len(pairs), "pairs_per_image": len(pairs) / n, "seed_pairs": len(set(seeds)),
               "candidates": len(cand), "images_with_seed_depths": own, "median_depth": median_z,
               "far_depth": far_z, "joined_by_overlap": joined, "joined_by_nearest": nearest_joins}
    return pairs, summary


def _join_by_nearest(centers: np.ndarray, comps: _Components, chosen: set[tuple[int, int]]) -> int:
    """Join the remaining components, each to its nearest camera of another one; how many joins."""
    joins = 0
    tree = cKDTree(centers)
    n = len(centers)
    while True:
        roots = np.array([comps.find(i) for i in range(n)])
        labels, sizes = np.unique(roots, return_counts=True)
        if len(labels) <= 1:
            return joins
        small = labels[np.argmin(sizes)]
        members = np.nonzero(roots == small)[0]
        best = (np.inf, -1, -1)
        k = min(n, len(members) + 1)
        while best[1] < 0:
            d, j = tree.query(centers[members], k=k)
            d, j = d.reshape(len(members), -1), j.reshape(len(members), -1)
            other = roots[j] != small
            if other.any():
                r, c = np.unravel_index(np.argmin(np.where(other, d, np.inf)), d.shape)
                best = (d[r, c], int(members[r]), int(j[r, c]))
            k = min(n, 2 * k)
        _, a, b = best
        comps.join(a, b)
        chosen.add((min(a, b), max(a, b)))
        joins += 1
