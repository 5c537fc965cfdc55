"""The reference 3D map: mapping pairs, matching, geometric verification and pycolmap triangulation /
incremental SfM / import of an existing COLMAP model."""
from __future__ import annotations

import logging
import tempfile
import time
from collections import OrderedDict
from pathlib import Path
from typing import Any, Callable, Iterator, Protocol, Sequence

import h5py
import numpy as np
import pycolmap
from scipy.spatial import cKDTree
from tqdm import tqdm

from .. import PramError
from ..config import MatcherConfig, ReconstructionConfig
from ..datasets.layout import write_colmap_text_model
from ..engine.base import Engine, Stage, local_engine
from ..features.base import Features, Matcher, Matches
from ..features.io import read_features_group
from ..geometry import Camera, Pose

logger = logging.getLogger("pram")
pycolmap.logging.minloglevel = 2  # COLMAP's INFO/WARNING chatter goes nowhere; errors still show
FEATURE_CACHE_IMAGES = 256  # images whose features match_pairs keeps (~0.5 MB each at 2048 x 64-d)
FLUSH_EVERY_S = 5.0  # matches.h5 reaches the disk at least this often while matching


def _link_images(tmp: Path, image_paths: dict[str, Path]) -> Path:
    """A folder where each model image name resolves to its file (names may carry a scene prefix)."""
    from ..validation import check_image_name
    root = tmp / "images"
    root.mkdir(parents=True, exist_ok=True)  # pycolmap wants the folder even with no image in it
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
    direction is within max_view_angle_deg (a cheap co-visibility proxy); ties by name order. A k-d tree
    over the centres: O(N k) memory, never an N x N matrix."""
    names = list(names)
    n = len(names)
    if n < 2 or num_neighbors <= 0:
        return []
    centers = np.stack([poses[m].center for m in names])
    axes = np.stack([poses[m].R[2] for m in names])  # optical axis in world frame
    cos_min = np.cos(np.radians(max_view_angle_deg))
    tree = cKDTree(centers)
    pairs: set[tuple[int, int]] = set()
    todo = np.arange(n)
    k = min(n, 4 * num_neighbors + 1)
    while len(todo):
        dist, idx = tree.query(centers[todo], k=k)
        dist, idx = dist.reshape(len(todo), -1), idx.reshape(len(todo), -1)
        again = []
        for i, d, j in zip(todo, dist, idx):
            ok = (j != i) & (axes[j] @ axes[i] >= cos_min)
            order = np.lexsort((j[ok], d[ok]))[:num_neighbors]
            chosen, chosen_d = j[ok][order], d[ok][order]
            # the k-th accepted neighbour must be nearer than the farthest retrieved, or a tie or a
            # nearer acceptable camera may lie beyond: ask for more
            if k < n and (len(chosen) < num_neighbors or chosen_d[-1] >= d[-1]):
                again.append(i)
                continue
            pairs.update((min(i, int(m)), max(i, int(m))) for m in chosen)
        todo = np.asarray(again, dtype=np.int64)
        k = min(n, 2 * k)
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


class PairMatcher(Protocol):
    """A matcher that sees the images' names, so it can use what is known about them (their poses:
    pram.mapping.guided.GuidedPairMatcher)."""
    name: str

    def match_pair(self, a: str, b: str, fa: Features, fb: Features) -> Matches: ...


class FeatureCache:
    """The features of the images matched lately, read from features.h5 on demand: pairs come grouped by
    their first image, so a few hundred images in memory serve any N (never every image's features).
    `share` (an engine's) turns each image's features into what a pair's item holds: the features
    themselves on the local engine, an object-store handle on Ray (put once for all the pairs that come
    while it is held)."""

    def __init__(self, ff: h5py.File, capacity: int | None = None, share: Callable[[Features], Any] | None = None):
        self.ff, self.capacity = ff, FEATURE_CACHE_IMAGES if capacity is None else capacity
        self.share = share or (lambda feats: feats)
        self.items: OrderedDict[str, Any] = OrderedDict()
        self.reads = 0

    def get(self, name: str) -> Any:
        if name in self.items:
            self.items.move_to_end(name)
            return self.items[name]
        if name not in self.ff:
            raise PramError(f"no features for {name} in {self.ff.filename}")
        feats = self.items[name] = self.share(read_features_group(self.ff[name]))
        self.reads += 1
        if len(self.items) > self.capacity:
            self.items.popitem(last=False)
        return feats


class MatchingStage(Stage):
    """The matches of one image pair: item (name a, name b, features a, features b) -> Matches. The learned
    matcher is made on the worker from (features name, MatcherConfig) (`setup`); a given matcher is used
    as it is: a PairMatcher (guided matching: poses and cameras, no model) travels to workers with the
    stage, a loaded learned Matcher only runs on the local engine."""

    batch_size = 16

    def __init__(self, features: str = "", config: MatcherConfig | None = None,
                 matcher: Matcher | PairMatcher | None = None):
        if (config is None) == (matcher is None):
            raise ValueError("give a MatchingStage either a MatcherConfig or a matcher")
        self.features, self.config, self.matcher = features, config, matcher

    @property
    def name(self) -> str:
        if self.matcher is not None:
            return getattr(self.matcher, "name", "")
        from ..features import matcher_name
        return matcher_name(self.features, self.config)

    def __getstate__(self) -> dict:
        if isinstance(self.matcher, Matcher):
            if self.config is None:
                raise PramError(f"a loaded {self.matcher.name} matcher cannot be sent to workers; give the "
                                "matching its MatcherConfig")
            return {**self.__dict__, "matcher": None}
        return dict(self.__dict__)

    def setup(self) -> None:
        if self.matcher is None:
            from ..features import get_matcher
            self.matcher = get_matcher(self.features, self.config)

    def run(self, item: tuple[str, str, Features, Features]) -> Matches:
        a, b, fa, fb = item
        if hasattr(self.matcher, "match_pair"):
            return self.matcher.match_pair(a, b, fa, fb)
        return self.matcher.match(fa, fb)


def match_pairs(matcher: Matcher | PairMatcher | MatchingStage, features_path: Path,
                pairs: Sequence[tuple[str, str]], matches_path: Path, desc: str = "matching",
                engine: Engine | None = None) -> dict:
    """Match every pair into matches_path (group per pair: matches (M,2) int32, scores (M,) float16) on
    `engine` (default: in this process), each written as its result arrives and flushed every few
    seconds. The features come from a FeatureCache (each image shared once with the engine while it is
    held). Pairs already in the file are skipped, so an interrupted run resumes."""
    stage = matcher if isinstance(matcher, MatchingStage) else MatchingStage(matcher=matcher)
    engine = local_engine(engine)
    t0 = time.perf_counter()
    done = 0
    with h5py.File(features_path, "r") as ff, _open_matches(Path(matches_path)) as fm:
        todo = [(a, b) for a, b in pairs if pair_key(a, b) not in fm]
        cache = FeatureCache(ff, share=engine.share)
        items = ((a, b, cache.get(a), cache.get(b)) for a, b in todo)
        last_flush = time.perf_counter()
        for i, m in tqdm(engine.map(stage, items, len(todo)), total=len(todo), desc=desc, unit="pair",
                         disable=not todo):
            a, b = todo[i]
            g = fm.create_group(pair_key(a, b))
            g.attrs["name0"], g.attrs["name1"] = a, b
            g.create_dataset("matches", data=m.indices.astype(np.int32))
            g.create_dataset("scores", data=m.scores.astype(np.float16))
            done += 1
            if time.perf_counter() - last_flush > FLUSH_EVERY_S:
                fm.flush()
                last_flush = time.perf_counter()
    dt = time.perf_counter() - t0
    return {"matched": done, "skipped": len(pairs) - done, "seconds": dt,
            "seconds_per_pair": dt / done if done else 0.0, "matcher": stage.name,
            "feature_reads": cache.reads if todo else 0}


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


def pixel_rays(cam: Camera, pose: Pose, x: np.ndarray) -> np.ndarray:
    """World directions (M, 3) of pinhole pixels x (M, 2) in COLMAP convention (undistorted_pixels), scaled
    to a camera-frame z of 1: a point at depth z along a ray is centre + z * ray."""
    h = np.concatenate([np.asarray(x, np.float64), np.ones((len(x), 1))], 1) @ np.linalg.inv(cam.K).T
    return h @ pose.R  # R^T applied row-wise: camera -> world


def midpoint_depths(x0: np.ndarray, x1: np.ndarray, cam0: Camera, pose0: Pose, cam1: Camera, pose1: Pose
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Midpoint triangulation of matched pinhole pixels (COLMAP convention): the depth of each match in
    camera 0 and in camera 1 (NaN where the rays are parallel) and the cosine of the angle between them."""
    d0, d1 = pixel_rays(cam0, pose0, x0), pixel_rays(cam1, pose1, x1)
    b = pose1.center - pose0.center
    a00, a01, a11 = np.sum(d0 * d0, 1), np.sum(d0 * d1, 1), np.sum(d1 * d1, 1)
    r0, r1 = d0 @ b, d1 @ b
    det = a00 * a11 - a01 ** 2
    parallel = det <= 1e-12 * a00 * a11
    det = np.where(parallel, 1.0, det)
    s = np.where(parallel, np.nan, (r0 * a11 - r1 * a01) / det)
    u = np.where(parallel, np.nan, (r0 * a01 - r1 * a00) / det)
    return s, u, a01 / np.sqrt(a00 * a11)


def undistorted_pixels(cam: Camera, kpts: np.ndarray) -> np.ndarray:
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


def verified_pairs(features: dict[str, Features], matches_path: Path, pairs: Sequence[tuple[str, str]],
                   cameras: dict[str, Camera], poses: dict[str, Pose], cfg: ReconstructionConfig
                   ) -> Iterator[tuple[str, str, int, np.ndarray | None]]:
    """(a, b, matches in matches.h5, the (M, 2) ones within cfg.epipolar_threshold_px under the known
    poses or None where fewer than cfg.min_matches are), read and verified one pair at a time: the
    caller writes each pair on, so the matches of all pairs are never in memory together."""
    with h5py.File(matches_path, "r") as fm:
        for a, b in pairs:
            key = pair_key(a, b)
            if key not in fm:
                raise PramError(f"no matches of the pair {a}, {b} in {matches_path}")
            m = fm[key]["matches"][()].astype(np.int64)
            if len(m) < cfg.min_matches:
                yield a, b, len(m), None
                continue
            F = fundamental_from_poses(cameras[a], poses[a], cameras[b], poses[b])
            x0 = undistorted_pixels(cameras[a], features[a].keypoints[m[:, 0]])
            x1 = undistorted_pixels(cameras[b], features[b].keypoints[m[:, 1]])
            ok = sampson_distance(F, x0, x1) <= cfg.epipolar_threshold_px
            yield a, b, len(m), (m[ok] if ok.sum() >= cfg.min_matches else None)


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
                            image_paths: dict[str, Path] | None = None) -> tuple[pycolmap.Reconstruction, dict]:
    """Verify matches under the known poses, then triangulate and refine points with the poses fixed.
    Returns the model and a summary: pairs_verified, matches (in matches.h5), matches_verified."""
    with tempfile.TemporaryDirectory(prefix="pram-tri-") as tmp:
        rec = empty_model_from_poses(names, cameras, poses, Path(tmp) / "empty")
        return triangulate_into(rec, cameras, poses, features, matches_path, pairs, out_dir, cfg, image_paths)


def triangulate_into(rec: pycolmap.Reconstruction, cameras: dict[str, Camera], poses: dict[str, Pose],
                     features: dict[str, Features], matches_path: Path, pairs: Sequence[tuple[str, str]],
                     out_dir: Path, cfg: ReconstructionConfig, image_paths: dict[str, Path] | None = None,
                     clear_points: bool = True) -> tuple[pycolmap.Reconstruction, dict]:
    """Verify the pairs' matches under the model's known poses, then triangulate and refine points with
    the poses fixed; clear_points False keeps the points `rec` holds and extends them (a map update:
    pairs that touch its new images). features: every image of rec. Returns the model and a summary
    (as triangulate_known_poses)."""
    stats = {"pairs_verified": 0, "matches": 0, "matches_verified": 0}
    with tempfile.TemporaryDirectory(prefix="pram-tri-") as tmp:
        tmp = Path(tmp)
        ids, db = _write_database(tmp / "database.db", rec, features)
        for a, b, num, m in verified_pairs(features, matches_path, pairs, cameras, poses, cfg):
            stats["matches"] += num
            if m is None:
                continue
            stats["pairs_verified"] += 1
            stats["matches_verified"] += len(m)
            db.write_matches(ids[a], ids[b], m.astype(np.uint32))
            tvg = pycolmap.TwoViewGeometry(config=pycolmap.TwoViewGeometryConfiguration.CALIBRATED,
                                           inlier_matches=m.astype(np.uint32))
            db.write_two_view_geometry(ids[a], ids[b], tvg)
        db.close()
        if not stats["pairs_verified"]:
            raise PramError("no image pair kept enough geometrically verified matches to triangulate")
        out_dir.mkdir(parents=True, exist_ok=True)
        image_root = _link_images(tmp, image_paths or {})
        result = pycolmap.triangulate_points(rec, str(tmp / "database.db"), str(image_root), str(out_dir),
                                             clear_points=clear_points, options=_triangulation_options(cfg))
    return result, stats


def model_summary(rec: pycolmap.Reconstruction) -> dict:
    pts = rec.points3D
    tracks = [p.track.length() for p in pts.values()]
    errors = [p.error for p in pts.values()]
    return {"images_registered": int(rec.num_reg_images()), "points3d": int(len(pts)),
            "mean_track_length": float(np.mean(tracks)) if tracks else 0.0,
            "mean_reprojection_error_px": float(np.mean(errors)) if errors else float("nan")}
