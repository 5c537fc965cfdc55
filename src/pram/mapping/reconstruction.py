"""The reference 3D map: mapping pairs, matching, geometric verification and pycolmap triangulation /
incremental SfM / import of an existing COLMAP model."""
from __future__ import annotations

import logging
import tempfile
import time
from pathlib import Path
from typing import Sequence

import h5py
import numpy as np
import pycolmap
from tqdm import tqdm

from .. import PramError
from ..config import ReconstructionConfig
from ..datasets.layout import write_colmap_text_model
from ..features.base import Features, Matcher
from ..features.io import read_features_group
from ..geometry import Camera, Pose

logger = logging.getLogger("pram")
pycolmap.logging.minloglevel = 2  # COLMAP's INFO/WARNING chatter goes nowhere; errors still show


def _link_images(tmp: Path, image_paths: dict[str, Path]) -> Path:
    """A folder where each model image name resolves to its file (names may carry a scene prefix)."""
    from ..validation import check_image_name
    root = tmp / "images"
    for name, src in image_paths.items():
        dst = root / check_image_name(name, "reference model")  # never a link outside tmp
        dst.parent.mkdir(parents=True, exist_ok=True)
        if not dst.exists():
            dst.symlink_to(Path(src).resolve())
    return root


# ---------------------------------------------------------------------------------------------
# Pairs


def pairs_from_poses(names: Sequence[str], poses: dict[str, Pose], num_neighbors: int = 10,
                     max_view_angle_deg: float = 60.0) -> list[tuple[str, str]]:
    """Each image with its k nearest mapping images by camera centre, among those whose viewing
    direction is within max_view_angle_deg (a cheap co-visibility proxy)."""
    names = list(names)
    if len(names) < 2:
        return []
    centers = np.stack([poses[n].center for n in names])
    axes = np.stack([poses[n].R[2] for n in names])  # optical axis in world frame
    dist = np.linalg.norm(centers[:, None] - centers[None], axis=-1)
    cos = np.clip(axes @ axes.T, -1, 1)
    dist[cos < np.cos(np.radians(max_view_angle_deg))] = np.inf
    np.fill_diagonal(dist, np.inf)
    pairs = set()
    for i in range(len(names)):
        order = np.argsort(dist[i], kind="stable")[:num_neighbors]
        for j in order:
            if np.isfinite(dist[i, j]):
                pairs.add((min(i, j), max(i, j)))
    return [(names[i], names[j]) for i, j in sorted(pairs)]


def pairs_exhaustive(names: Sequence[str]) -> list[tuple[str, str]]:
    names = list(names)
    return [(names[i], names[j]) for i in range(len(names)) for j in range(i + 1, len(names))]


# ---------------------------------------------------------------------------------------------
# Matching


def pair_key(a: str, b: str) -> str:
    return f"{a.replace('/', '-')}__{b.replace('/', '-')}"


def _open_matches(path: Path) -> h5py.File:
    try:
        return h5py.File(path, "a")
    except OSError:  # a run killed while writing leaves a damaged file: its matches are only a cache
        logger.warning("%s is damaged (an interrupted run?); matching all pairs again", path)
        path.unlink()
        return h5py.File(path, "a")


def match_pairs(matcher: Matcher, features_path: Path, pairs: Sequence[tuple[str, str]], matches_path: Path,
                desc: str = "matching") -> dict:
    """Match every pair into matches_path (group per pair: matches (M,2) int32, scores (M,) float16).
    Pairs already in the file are skipped, so an interrupted run resumes."""
    cache: dict[str, Features] = {}
    t0 = time.perf_counter()
    done = 0
    with h5py.File(features_path, "r") as ff, _open_matches(Path(matches_path)) as fm:
        todo = [(a, b) for a, b in pairs if pair_key(a, b) not in fm]

        def get(n: str) -> Features:
            if n not in cache:
                if n not in ff:
                    raise PramError(f"no features for {n} in {features_path}")
                cache[n] = read_features_group(ff[n])
            return cache[n]

        for a, b in tqdm(todo, desc=desc, unit="pair", disable=not todo):
            m = matcher.match(get(a), get(b))
            g = fm.create_group(pair_key(a, b))
            g.attrs["name0"], g.attrs["name1"] = a, b
            g.create_dataset("matches", data=m.indices.astype(np.int32))
            g.create_dataset("scores", data=m.scores.astype(np.float16))
            done += 1
    dt = time.perf_counter() - t0
    return {"matched": done, "skipped": len(pairs) - done, "seconds": dt,
            "seconds_per_pair": dt / done if done else 0.0}


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def fundamental_from_poses(cam0: Camera, pose0: Pose, cam1: Camera, pose1: Pose) -> np.ndarray:
    R = pose1.R @ pose0.R.T
    t = pose1.t - R @ pose0.t
    E = _skew(t) @ R
    return np.linalg.inv(cam1.K).T @ E @ np.linalg.inv(cam0.K)


def sampson_distance(F: np.ndarray, x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
    """Sampson distance (pixels) of correspondences in COLMAP pixel convention."""
    h0 = np.concatenate([x0, np.ones((len(x0), 1))], 1)
    h1 = np.concatenate([x1, np.ones((len(x1), 1))], 1)
    Fx0 = h0 @ F.T
    Ftx1 = h1 @ F
    num = np.sum(h1 * Fx0, 1) ** 2
    den = Fx0[:, 0] ** 2 + Fx0[:, 1] ** 2 + Ftx1[:, 0] ** 2 + Ftx1[:, 1] ** 2
    return np.sqrt(num / np.maximum(den, 1e-12))


def _undistorted_pixels(cam: Camera, kpts: np.ndarray) -> np.ndarray:
    """COLMAP-convention pixels of an equivalent pinhole camera (identity for pinhole models)."""
    xy = kpts + 0.5
    if cam.model in ("PINHOLE", "SIMPLE_PINHOLE"):
        return xy
    pc = cam.to_pycolmap()
    normalized = np.asarray(pc.cam_from_img(xy.astype(np.float64)))
    return normalized @ cam.K[:2, :2].T + cam.K[:2, 2]


# ---------------------------------------------------------------------------------------------
# pycolmap models


def _write_database(db_path: Path, rec: pycolmap.Reconstruction, features: dict[str, Features]) -> dict[str, int]:
    db = pycolmap.Database.open(str(db_path))
    ids: dict[str, int] = {}
    for cam_id, cam in rec.cameras.items():
        db.write_camera(cam, use_camera_id=True)
    for rig_id, rig in rec.rigs.items():
        db.write_rig(rig, use_rig_id=True)
    for frame_id, frame in rec.frames.items():
        db.write_frame(frame, use_frame_id=True)
    for image_id, image in rec.images.items():
        img = pycolmap.Image(name=image.name, camera_id=image.camera_id, image_id=image_id)
        img.frame_id = image.frame_id
        db.write_image(img, use_image_id=True)
        kp = features[image.name].keypoints.astype(np.float32) + 0.5
        db.write_keypoints(image_id, kp)
        ids[image.name] = image_id
    return ids, db


def empty_model_from_poses(names: Sequence[str], cameras: dict[str, Camera], poses: dict[str, Pose],
                           tmp: Path) -> pycolmap.Reconstruction:
    """A pycolmap model holding only these images with their known poses (read from a text model so
    that pycolmap builds its own rigs and frames)."""
    write_colmap_text_model(tmp, names, cameras, poses)
    return pycolmap.Reconstruction(str(tmp))


def verify_with_poses(rec: pycolmap.Reconstruction, features: dict[str, Features], matches_path: Path,
                      pairs: Sequence[tuple[str, str]], cameras: dict[str, Camera], poses: dict[str, Pose],
                      cfg: ReconstructionConfig) -> dict[tuple[str, str], np.ndarray]:
    verified = {}
    with h5py.File(matches_path, "r") as fm:
        for a, b in pairs:
            m = fm[pair_key(a, b)]["matches"][()].astype(np.int64)
            if len(m) < cfg.min_matches:
                continue
            F = fundamental_from_poses(cameras[a], poses[a], cameras[b], poses[b])
            x0 = _undistorted_pixels(cameras[a], features[a].keypoints[m[:, 0]])
            x1 = _undistorted_pixels(cameras[b], features[b].keypoints[m[:, 1]])
            ok = sampson_distance(F, x0, x1) <= cfg.epipolar_threshold_px
            if ok.sum() >= cfg.min_matches:
                verified[(a, b)] = m[ok]
    return verified


def _triangulation_options(cfg: ReconstructionConfig) -> pycolmap.IncrementalPipelineOptions:
    opts = pycolmap.IncrementalPipelineOptions()
    opts.min_num_matches = cfg.min_matches
    opts.mapper.filter_max_reproj_error = cfg.max_reprojection_error_px
    opts.mapper.filter_min_tri_angle = cfg.min_triangulation_angle_deg
    opts.extract_colors = True
    return opts


def triangulate_known_poses(names: Sequence[str], cameras: dict[str, Camera], poses: dict[str, Pose],
                            features: dict[str, Features], matches_path: Path, pairs: Sequence[tuple[str, str]],
                            out_dir: Path, cfg: ReconstructionConfig,
                            image_paths: dict[str, Path] | None = None) -> pycolmap.Reconstruction:
    """Verify matches under the known poses, then triangulate and refine points with the poses fixed."""
    with tempfile.TemporaryDirectory(prefix="pram-tri-") as tmp:
        rec = empty_model_from_poses(names, cameras, poses, Path(tmp) / "empty")
        return triangulate_into(rec, cameras, poses, features, matches_path, pairs, out_dir, cfg, image_paths)


def triangulate_into(rec: pycolmap.Reconstruction, cameras: dict[str, Camera], poses: dict[str, Pose],
                     features: dict[str, Features], matches_path: Path, pairs: Sequence[tuple[str, str]],
                     out_dir: Path, cfg: ReconstructionConfig, image_paths: dict[str, Path] | None = None,
                     clear_points: bool = True) -> pycolmap.Reconstruction:
    """Verify the pairs' matches under the model's known poses, then triangulate and refine points with
    the poses fixed; clear_points False keeps the points `rec` holds and extends them (a map update:
    pairs that touch its new images). features: every image of rec."""
    with tempfile.TemporaryDirectory(prefix="pram-tri-") as tmp:
        tmp = Path(tmp)
        ids, db = _write_database(tmp / "database.db", rec, features)
        verified = verify_with_poses(rec, features, matches_path, pairs, cameras, poses, cfg)
        for (a, b), m in verified.items():
            db.write_matches(ids[a], ids[b], m.astype(np.uint32))
            tvg = pycolmap.TwoViewGeometry(config=pycolmap.TwoViewGeometryConfiguration.CALIBRATED,
                                           inlier_matches=m.astype(np.uint32))
            db.write_two_view_geometry(ids[a], ids[b], tvg)
        db.close()
        if not verified:
            raise PramError("no image pair kept enough geometrically verified matches to triangulate")
        out_dir.mkdir(parents=True, exist_ok=True)
        image_root = _link_images(tmp, image_paths or {})
        result = pycolmap.triangulate_points(rec, str(tmp / "database.db"), str(image_root), str(out_dir),
                                             clear_points=clear_points, options=_triangulation_options(cfg))
    return result


def model_summary(rec: pycolmap.Reconstruction) -> dict:
    pts = rec.points3D
    tracks = [p.track.length() for p in pts.values()]
    errors = [p.error for p in pts.values()]
    return {"images_registered": int(rec.num_reg_images()), "points3d": int(len(pts)),
            "mean_track_length": float(np.mean(tracks)) if tracks else 0.0,
            "mean_reprojection_error_px": float(np.mean(errors)) if errors else float("nan")}
