"""Training samples of the recognizer from the map's reference images.

A reference keypoint takes the landmark label of its 3D point (WORK/point_labels.h5); one without a 3D
point takes the landmark of a map point projecting within TrainConfig.densify_labels_px (the rule the
evaluation labels query keypoints with), else 0.
Query-like inputs come from two sources:
- once, at build time: photometric + homography copies of each reference image, features re-extracted
  (labels moved over by the nearest keypoint under the known warp; unmatched keypoints are ignored in
  the loss, label -1), cached in WORK/recognizer_views.h5;
- every step (cheap, in torch): random keypoint subsets and counts, keypoint jitter, scale changes.
"""
from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import h5py
import numpy as np
import torch
from tqdm import tqdm

from .. import PramError
from ..features.base import Extractor, Features
from ..features.io import read_features_group, write_features
from ..work import WorkDir
from .labels import labelled_points, nearest_labels, read_point_labels, scene_models

logger = logging.getLogger("pram")

IGNORE = -1  # label of keypoints whose class is unknown (augmented views): no loss, still context


@dataclass
class Sample:
    name: str
    keypoints: np.ndarray  # (N, 2) float32 pixels
    descriptors: np.ndarray  # (N, D) float32
    image_size: tuple[int, int]  # (W, H)
    labels: np.ndarray  # (N,) int64: 0..L, or IGNORE
    # (N,) int64: the keypoint's 3D point, unique over the scenes of a WORK; -1 for none or unknown
    point_ids: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.keypoints)


@dataclass
class TrainingData:
    train: list[Sample]
    validation: list[Sample]
    num_classes: int
    descriptor_dim: int


# ---------------------------------------------------------------------------------------------
# Reading the WORK folder


def _observations(model_dir: Path) -> dict[str, tuple[np.ndarray, np.ndarray, Any, Any]]:
    """image name -> (point2D indices with a 3D point, their point3D ids, cam_from_world (3, 4), camera)."""
    import pycolmap
    rec = pycolmap.Reconstruction(str(model_dir))
    out = {}
    for img in rec.images.values():
        idx, pid = [], []
        for i, p in enumerate(img.points2D):
            if p.has_point3D():
                idx.append(i)
                pid.append(p.point3D_id)
        out[img.name] = (np.asarray(idx, np.int64), np.asarray(pid, np.int64),
                         np.asarray(img.cam_from_world().matrix()), rec.cameras[img.camera_id])
    return out


def densified_labels(keypoints: np.ndarray, labels: np.ndarray, has_point: np.ndarray, xyz: np.ndarray,
                     point_labels: np.ndarray, R: np.ndarray, t: np.ndarray, camera, radius_px: float) -> np.ndarray:
    """Labels of a reference image's keypoints, where those without a 3D point take the landmark of the
    nearest labelled point projecting within radius_px (points of the map only: the image's own pose)."""
    from ..geometry import project_points
    out = labels.copy()
    free = np.nonzero(~has_point)[0]
    if len(free) == 0 or len(xyz) == 0:
        return out
    uv, z = project_points(xyz, R, t, camera)
    ok = (z > 0) & np.isfinite(uv).all(1)
    found = nearest_labels(uv[ok], point_labels[ok], keypoints[free], radius_px, fill=-1)
    near = found >= 0
    out[free[near]] = found[near]
    return out


def load_reference_samples(work: WorkDir, features_path: Path | str | None = None,
                           densify_px: float = 0.0) -> list[Sample]:
    """One sample per registered reference image of WORK/sfm, labelled from WORK/point_labels.h5.
    Sample names are the feature names (prefixed '<scene>/' in a multi-scene map). densify_px > 0:
    keypoints without a 3D point take the label of a point of the 10 nearest reference views projecting
    within that many pixels (densified_labels), else 0."""
    features_path = Path(features_path or work.features)
    if not features_path.is_file():
        raise PramError(f"missing {features_path}; run `pram map` first")
    models = scene_models(work)
    point_labels = read_point_labels(work.point_labels, list(models))
    samples = []
    points = None
    if densify_px > 0:
        points = labelled_points(work)
    with h5py.File(features_path, "r") as f:
        for scene_index, (scene, model_dir) in enumerate(models.items()):
            labels_of = point_labels[scene]
            for name, (idx, pid, cam_from_world, camera) in sorted(_observations(model_dir).items()):
                fname = name if name in f or not scene else f"{scene}/{name}"
                if fname not in f:
                    raise PramError(f"reference image {name} of {model_dir} has no features in {features_path}")
                feats = read_features_group(f[fname])
                labels = np.zeros(len(feats), np.int64)
                if len(idx) and idx.max() >= len(feats):
                    raise PramError(f"{model_dir}: image {name} has more 2D points than keypoints in features.h5")
                labels[idx] = [labels_of.get(p, 0) for p in pid.tolist()]
                if points is not None:
                    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
                    xyz, lab = points.visible_from(scene_index, R, t, 10)
                    has_point = np.zeros(len(feats), bool)
                    has_point[idx] = True
                    labels = densified_labels(feats.keypoints, labels, has_point, xyz, lab, R, t, camera, densify_px)
                point_ids = np.full(len(feats), -1, np.int64)
                point_ids[idx] = pid + (scene_index << 32)
                samples.append(Sample(fname, feats.keypoints, feats.descriptors, feats.image_size, labels,
                                      point_ids))
    if not samples:
        raise PramError(f"no reference images in {work.sfm}")
    n_lab = sum(int((s.labels > 0).sum()) for s in samples)
    n_all = sum(len(s) for s in samples)
    logger.info("recognizer: %d reference images, %d keypoints, %.0f%% labelled",
                len(samples), n_all, 100 * n_lab / max(n_all, 1))
    return samples


# ---------------------------------------------------------------------------------------------
# Augmented views, extracted once


def random_view(image: np.ndarray, rng: np.random.Generator, strength: float = 1.0
                ) -> tuple[np.ndarray, np.ndarray]:
    """Photometric change (brightness, contrast, gamma, blur, noise) + a small rotation / scale /
    perspective homography. Returns (image, H) with x_view ~ H @ x_image (pixel centres at integers)."""
    import cv2
    h, w = image.shape[:2]
    ang = np.radians(rng.uniform(-12, 12) * strength)
    s = float(np.exp(rng.uniform(-0.2, 0.2) * strength))
    c, sn = np.cos(ang) * s, np.sin(ang) * s
    cx, cy = (w - 1) / 2, (h - 1) / 2
    tx, ty = rng.uniform(-0.05, 0.05, 2) * (w, h) * strength
    A = np.array([[c, -sn, cx - c * cx + sn * cy + tx], [sn, c, cy - sn * cx - c * cy + ty], [0, 0, 1]])
    P = np.eye(3)
    P[2, :2] = rng.uniform(-1.5e-4, 1.5e-4, 2) * strength * 640 / max(w, h)
    T = np.array([[1, 0, cx], [0, 1, cy], [0, 0, 1.0]])
    H = A @ (T @ P @ np.linalg.inv(T))
    view = cv2.warpPerspective(image, H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    x = view.astype(np.float32)
    x = (x - 127.5) * rng.uniform(0.7, 1.3) + 127.5 + rng.uniform(-30, 30)
    x = 255.0 * (np.clip(x, 0, 255) / 255.0) ** rng.uniform(0.75, 1.33)
    if rng.random() < 0.5:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.5, 1.5))
    x = x + rng.normal(0, rng.uniform(0, 5), x.shape)
    return np.clip(x, 0, 255).astype(np.uint8), H


def warp_points(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    p = np.c_[pts, np.ones(len(pts))] @ H.T
    return (p[:, :2] / p[:, 2:3]).astype(np.float32)


def transfer_labels(src_kpts: np.ndarray, src_labels: np.ndarray, H: np.ndarray, dst_kpts: np.ndarray,
                    radius_px: float = 3.0, fill: int = IGNORE) -> np.ndarray:
    """Labels of dst keypoints: the label of the nearest src keypoint warped by H within radius_px,
    else `fill` (IGNORE: a new detection, whose 3D point is unknown). Any per-keypoint integer moves
    over the same way (the point ids, with fill -1)."""
    if len(src_kpts) == 0:
        return np.full(len(dst_kpts), fill, np.int64)
    return nearest_labels(warp_points(H, src_kpts), src_labels, dst_kpts, radius_px, fill)


def build_views(samples: Sequence[Sample], locate: Callable[[str], Path], extractor: Extractor,
                copies: int, cache_path: Path, seed: int, strength: float = 1.0, tag: str = "train"
                ) -> list[Sample]:
    """`copies` augmented views per sample, features extracted once and cached in cache_path
    (group '<tag>/<k>/<name>'); an interrupted build resumes."""
    from ..io_utils import read_image
    views: list[Sample] = []
    if copies <= 0 or not samples:
        return views
    cache_path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(cache_path, "a") as f:
        if f.attrs.get("features", extractor.name) != extractor.name:
            raise PramError(f"{cache_path} holds {f.attrs['features']} views; delete it")
        f.attrs["features"] = extractor.name
        jobs = [(k, s) for k in range(copies) for s in samples]
        for k, s in tqdm(jobs, desc=f"augmented views ({tag})", unit="img"):
            key = f"{tag}/{k}/{s.name}"
            if key not in f or "H" not in f[key]:
                rng = np.random.default_rng([seed, k, *s.name.encode()])
                view, H = random_view(read_image(locate(s.name)), rng, strength)
                feats = extractor.extract(view)
                write_features(f, key, feats)
                f[key].create_dataset("H", data=H)
                f.flush()
            g = f[key]
            feats = read_features_group(g)
            labels = transfer_labels(s.keypoints, s.labels, g["H"][()], feats.keypoints)
            point_ids = None if s.point_ids is None else \
                transfer_labels(s.keypoints, s.point_ids, g["H"][()], feats.keypoints, fill=-1)
            views.append(Sample(key, feats.keypoints, feats.descriptors, feats.image_size, labels, point_ids))
    return views


def training_data(work: WorkDir, num_classes: int, num_augmented: int = 2, num_validation_views: int = 40,
                  extractor: Extractor | None = None, seed: int = 0, densify_px: float = 0.0) -> TrainingData:
    """Reference samples + augmented views for training; held-out augmented views (of a spread of
    reference images, with their own warps) for model selection. Without images (no datasets.json or
    no extractor) training uses the reference samples only and validation re-uses them."""
    ref = load_reference_samples(work, densify_px=densify_px)
    top = max(int(s.labels.max()) for s in ref)
    if top >= num_classes:
        raise PramError(f"point labels go up to {top} but the map has {num_classes - 1} landmarks; "
                        "point_labels.h5 and map.h5 disagree, run `pram map` again")
    locate = work.image_locator()
    train, val = list(ref), []
    if locate is not None and extractor is None and (num_augmented > 0 or num_validation_views > 0):
        from ..features import get_extractor
        extractor = get_extractor(dataclasses.replace(work.config().features, name=work.info().features))
    if locate is not None and extractor is not None:
        missing = [s.name for s in ref if not locate(s.name).is_file()]
        if missing:
            logger.warning("recognizer: images not found (e.g. %s); no augmented views", locate(missing[0]))
        else:
            cache = work.recognizer_views
            train += build_views(ref, locate, extractor, num_augmented, cache, seed, tag="train")
            if num_validation_views > 0:
                pick = np.linspace(0, len(ref) - 1, min(num_validation_views, len(ref))).round().astype(int)
                val = build_views([ref[i] for i in sorted(set(pick))], locate, extractor, 1, cache,
                                  seed + 1000, strength=1.2, tag="val")
    else:
        logger.warning("recognizer: reference images not available; training without augmented views")
    if not val:
        val = list(ref)
    dim = ref[0].descriptors.shape[1]
    return TrainingData(train, val, num_classes, dim)


# ---------------------------------------------------------------------------------------------
# Batches, drawn from tensors precomputed once


# the freed samples' memory goes back to the system every this many bytes while the sampler packs them
RELEASE_TRIM_BYTES = 256 << 20


def return_freed_memory() -> None:
    """Give the heap's free pages back to the system (glibc's malloc_trim; elsewhere nothing). Arrays of
    a few hundred kB, as one image's descriptors are, live in malloc's heap once its mmap threshold has
    grown, and freeing them does not lower the process's resident memory without this."""
    global _malloc_trim
    if _malloc_trim is None:
        import ctypes
        import ctypes.util
        try:
            _malloc_trim = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim
        except (OSError, AttributeError):
            _malloc_trim = False
    if _malloc_trim:
        _malloc_trim(0)


_malloc_trim = None


class BatchSampler:
    """All samples packed in flat tensors; a batch is `batch_size` samples with the same random number
    of keypoints (a random subset of each, padded and masked when an image has fewer), jittered and
    rescaled, and optionally with descriptors swapped along the 3D points' tracks."""

    def __init__(self, samples: Sequence[Sample], device: torch.device | str = "cpu",
                 weights: np.ndarray | None = None, release: bool = False, keep: Sequence[Sample] = ()):
        """weights (len(samples),): how often each sample is drawn (None: uniformly). release: each
        sample's descriptors, once packed, are dropped from the sample (an empty (0, D) array), so that
        the training set's descriptors (most of its memory: 2,048 x 64 float32 per view) are held once,
        not twice; the samples in `keep` (e.g. those validation also uses) keep theirs."""
        if not samples:
            raise PramError("no training samples")
        self.device = torch.device(device)
        self.weights = None if weights is None else torch.as_tensor(np.asarray(weights, np.float64))
        self.kpts = torch.from_numpy(np.concatenate([s.keypoints for s in samples])).float()
        dim = samples[0].descriptors.shape[1]
        self.desc = torch.empty((len(self.kpts), dim), dtype=torch.float32)
        kept = {id(s) for s in keep}
        row = freed = 0
        for s in samples:
            if len(s.descriptors) != len(s):
                raise PramError(f"training sample {s.name} has {len(s.descriptors)} descriptors for {len(s)} keypoints")
            self.desc[row:row + len(s)] = torch.from_numpy(np.asarray(s.descriptors, np.float32))
            row += len(s)
            if release and id(s) not in kept:
                freed += s.descriptors.nbytes
                s.descriptors = np.zeros((0, dim), np.float32)
                if freed >= RELEASE_TRIM_BYTES:
                    return_freed_memory()
                    freed = 0
        if freed:
            return_freed_memory()
        self.labels = torch.from_numpy(np.concatenate([s.labels for s in samples])).long()
        self.point_ids = np.concatenate([s.point_ids if s.point_ids is not None else np.full(len(s), -1, np.int64)
                                         for s in samples])
        self.track_rows: torch.Tensor | None = None  # built on the first batch that swaps (_index_tracks)
        self.sizes = torch.tensor([s.image_size for s in samples], dtype=torch.float32)
        self.counts = torch.tensor([len(s) for s in samples])
        self.offsets = torch.cumsum(self.counts, 0) - self.counts
        self.num_samples = len(samples)

    def _index_tracks(self) -> None:
        """For every row, where the other observations of its 3D point are: rows of one point are
        contiguous in `track_rows` from `track_start[row]`, `track_count[row]` of them (1: itself)."""
        pid = self.point_ids
        rows = np.arange(len(pid))
        has = pid >= 0
        order = np.argsort(pid[has], kind="stable")
        sorted_rows = rows[has][order]
        _, first, count = np.unique(pid[has][order], return_index=True, return_counts=True)
        start, cnt = rows.copy(), np.ones(len(pid), np.int64)
        track_rows = np.concatenate([rows, sorted_rows])  # rows without a point point at themselves
        group = np.repeat(np.arange(len(first)), count)
        start[sorted_rows] = len(pid) + first[group]
        cnt[sorted_rows] = count[group]
        self.track_rows = torch.from_numpy(track_rows)
        self.track_start = torch.from_numpy(start)
        self.track_count = torch.from_numpy(cnt)

    def batch(self, gen: torch.Generator, batch_size: int, min_kpts: int, max_kpts: int,
              jitter_px: float = 0.0, scale_range: float = 0.0, shift_range: float = 0.0,
              rotation_deg: float = 0.0, track_swap: float = 0.0) -> dict[str, torch.Tensor]:
        ids = torch.randint(self.num_samples, (batch_size,), generator=gen) if self.weights is None else \
            torch.multinomial(self.weights, batch_size, replacement=True, generator=gen)
        n = int(torch.randint(min_kpts, max_kpts + 1, (1,), generator=gen))
        n = min(n, int(self.counts[ids].max()))
        rows, mask = [], []
        for i in ids.tolist():
            c = int(self.counts[i])
            perm = torch.randperm(c, generator=gen)[:n]
            valid = torch.ones(n, dtype=torch.bool)
            if c < n:
                valid[c:] = False
                perm = torch.cat([perm, torch.zeros(n - c, dtype=torch.long)])
            rows.append(perm + self.offsets[i])
            mask.append(valid)
        idx = torch.stack(rows)
        mask = torch.stack(mask)
        kpts = self.kpts[idx].clone()
        size = self.sizes[ids]
        if scale_range > 0:  # zoom about a random centre
            s = 1 + (torch.rand(batch_size, 1, 1, generator=gen) * 2 - 1) * scale_range
            ctr = torch.rand(batch_size, 1, 2, generator=gen) * size[:, None]
            kpts = ctr + (kpts - ctr) * s
        if rotation_deg > 0:  # in-plane rotation about the image centre
            a = torch.deg2rad((torch.rand(batch_size, generator=gen) * 2 - 1) * rotation_deg)
            rot = torch.stack([torch.stack([a.cos(), -a.sin()], -1), torch.stack([a.sin(), a.cos()], -1)], -2)
            ctr = size[:, None] / 2
            kpts = ctr + (kpts - ctr) @ rot.transpose(1, 2)
        if shift_range > 0:  # the whole keypoint set moves, as under a small camera pan
            kpts = kpts + (torch.rand(batch_size, 1, 2, generator=gen) * 2 - 1) * shift_range * size[:, None]
        if jitter_px > 0:
            kpts = kpts + torch.randn(kpts.shape, generator=gen) * jitter_px
        labels = self.labels[idx].masked_fill(~mask, IGNORE)
        desc_rows = idx
        if track_swap > 0:  # the descriptor of the same 3D point as another reference image saw it
            if self.track_rows is None:
                self._index_tracks()
            pick = (torch.rand(idx.shape, generator=gen) * self.track_count[idx]).long()
            other = self.track_rows[self.track_start[idx] + pick]
            desc_rows = torch.where(torch.rand(idx.shape, generator=gen) < track_swap, other, idx)
        out = {"keypoints": kpts, "descriptors": self.desc[desc_rows], "image_size": size, "labels": labels,
               "mask": None if bool(mask.all()) else mask}
        return {k: (v.to(self.device) if v is not None else None) for k, v in out.items()}


def sample_features(s: Sample) -> Features:
    return Features(s.keypoints, np.ones(len(s), np.float32), s.descriptors, s.image_size)
