"""What every localizer shares: its result, its interface (one image, many images, timings).

PRAM (pram.localization.localizer.Localizer) and the hierarchical method
(pram.baseline.hierarchical.HierarchicalLocalizer) both implement `BaseLocalizer`: its `localize_features`
holds the steps they share (the camera checked against the features, the result, an empty query, the
time) and calls their own `localize_into`. The CLI, `pram run`, the report, the service and the
benchmarks read a `LocalizationResult` and never recompute what it holds; a frame of a tracked sequence
(pram.localization.tracker.Tracker) is one too, with its tracking fields set.
"""
from __future__ import annotations

import dataclasses
import logging
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np
from tqdm import tqdm

from .. import PramError
from ..features.base import Extractor, Features
from ..geometry import Camera, Pose, camera_center, rotmat_to_qvec
from ..io_utils import read_image

logger = logging.getLogger("pram")

STAGES = ("features", "recognition", "ranking", "matching", "pose", "refinement", "total")


def zero_timings(stages: Sequence[str] = STAGES) -> dict[str, float]:
    return {k: 0.0 for k in stages}


@dataclass
class CandidateAttempt:
    """One landmark tried by the progressive verification (paper Algorithm 1)."""
    label: int
    mean_confidence: float
    num_keypoints: int  # query keypoints assigned to it
    num_matches: int = 0  # landmark-wise 2D-3D matches
    num_inliers: int = 0  # of the RANSAC pose from them (0: no pose)
    matching: str = "matcher"  # how the matches came: the learned matcher, or "nearest" neighbours


@dataclass
class LocalizationResult:
    success: bool
    R: np.ndarray | None = None  # world->camera
    t: np.ndarray | None = None
    num_inliers: int = 0
    num_matches: int = 0  # 2D-3D matches the final pose was estimated from
    landmark: int | None = None  # label whose verification gave the pose
    scene: str | None = None
    reason: str = ""  # why it failed ("" on success)
    timings_ms: dict[str, float] = field(default_factory=zero_timings)
    num_keypoints: int = 0
    num_kept_keypoints: int = 0  # after the outlier removal
    candidates: list[int] = field(default_factory=list)  # ranked candidate labels
    candidates_tried: int = 0
    initial_inliers: int = 0  # of the verified pose, before the refinement
    refined: bool = False  # the refined pose replaced the initial one
    verified_by_covisible: bool = False  # accepted by the co-visible check (LocalizerConfig.covisible_verification_ratio)
    verified_by_nearest: bool = False  # the verified landmark's matches were mutual nearest neighbours (match_nn_first)
    refine_passes_run: int = 0  # passes of matching by projection the refinement ran
    # In [0, 1], for a caller to threshold: 0 on failure; min(1, inliers / (2 lambda_i)) times the
    # inlier ratio of the final matches (a pose with twice the inliers verification asks for, all of
    # its matches inliers, scores 1).
    confidence: float = 0.0
    # What the localizer saw and did, for the report, the tracker and the evaluation (not in to_dict):
    features: Features | None = field(default=None, repr=False)  # the query's keypoints + descriptors
    labels: np.ndarray | None = field(default=None, repr=False)  # (N,) landmark per keypoint, 0 = rejected
    label_confidence: np.ndarray | None = field(default=None, repr=False)  # (N,) its probability
    attempts: list[CandidateAttempt] = field(default_factory=list, repr=False)  # the candidates tried, in order
    # the verified landmark's matches (keypoint index, map point index) and their inliers
    verification_matches: np.ndarray | None = field(default=None, repr=False)  # (M, 2)
    verification_inliers: np.ndarray | None = field(default=None, repr=False)  # (M,) bool
    initial_pose: Pose | None = field(default=None, repr=False)  # the verified pose, before refinement
    # the final pose's 2D-3D matches and inlier mask
    matches: np.ndarray | None = field(default=None, repr=False)  # (K, 2)
    inliers: np.ndarray | None = field(default=None, repr=False)  # (K,) bool
    # A frame of a tracked sequence (pram.localization.Tracker); None / "" for a single image:
    name: str = ""  # the frame's name
    mode: str | None = None  # tracked | relocalized | lost (success is mode != "lost")
    frame_index: int | None = None  # its place in the track, from 0
    note: str = ""  # why a localized frame was relocalized, or why its tracked pose was kept over Algorithm 1's
    # Algorithm 1's own result on the frame, when it ran (relocalized, or a tracked pose it checked)
    relocalization: LocalizationResult | None = field(default=None, repr=False)

    @property
    def qvec(self) -> np.ndarray | None:
        return None if self.R is None else rotmat_to_qvec(self.R)

    @property
    def pose(self) -> Pose | None:
        return None if self.R is None else Pose(np.asarray(self.R), np.asarray(self.t, np.float64).reshape(3))

    @property
    def center(self) -> np.ndarray | None:
        return None if self.R is None else camera_center(self.R, self.t)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (the arrays of what the localizer saw are left out, and the tracking
        fields unless this is a tracked frame)."""
        skip = {"features", "labels", "label_confidence", "attempts", "verification_matches",
                "verification_inliers", "initial_pose", "matches", "inliers", "relocalization"}
        if self.mode is None:
            skip |= {"name", "mode", "frame_index", "note"}
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in skip}
        d["timings_ms"] = dict(self.timings_ms)
        d["candidates"] = [int(c) for c in self.candidates]
        d["R"] = None if self.R is None else np.asarray(self.R).tolist()
        d["t"] = None if self.t is None else np.asarray(self.t).tolist()
        d["qvec"] = None if self.R is None else self.qvec.tolist()
        d["center"] = None if self.R is None else self.center.tolist()
        d["attempts"] = [dataclasses.asdict(a) for a in self.attempts]
        return d


def pose_confidence(num_inliers: int, num_matches: int, min_inliers: int) -> float:
    if num_inliers <= 0 or num_matches <= 0:
        return 0.0
    return float(min(1.0, num_inliers / (2.0 * max(min_inliers, 1))) * num_inliers / num_matches)


def check_camera(camera: Camera, width: int, height: int, what: str = "image") -> None:
    if (int(camera.width), int(camera.height)) != (int(width), int(height)):
        raise PramError(f"camera intrinsics are for {camera.width}x{camera.height} but the {what} is "
                        f"{width}x{height}: the query's intrinsics line does not belong to this image")


def query_image(image: np.ndarray, camera: Camera) -> np.ndarray:
    """The query as RGB (H, W, 3) uint8, checked against the size its intrinsics are for."""
    image = np.asarray(image)
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    if image.ndim != 3 or image.shape[2] != 3 or image.size == 0:
        raise PramError(f"expected an RGB image (H, W, 3), got an array of shape {image.shape}")
    check_camera(camera, image.shape[1], image.shape[0])
    return image


def extract_features(extractor: Extractor, image: np.ndarray, camera: Camera) -> tuple[Features, float]:
    """The query's features (the image checked against its camera first) and the extraction time (ms)."""
    image = query_image(image, camera)
    t0 = time.perf_counter()
    feats = extractor.extract(image)
    return feats, (time.perf_counter() - t0) * 1000


def add_feature_time(res: LocalizationResult, ms: float) -> LocalizationResult:
    res.timings_ms["features"] = ms
    res.timings_ms["total"] += ms
    return res


def median_timings(results: Iterable[LocalizationResult], stages: Sequence[str] = STAGES) -> dict[str, float]:
    """Median time per query of each stage."""
    results = list(results)
    return {k: float(np.median([r.timings_ms.get(k, 0.0) for r in results])) if results else 0.0 for k in stages}


class BaseLocalizer(ABC):
    """Localize one image (`localize`), its extracted features (`localize_features`) or a list of image
    files (`localize_many`). Subclasses set `extractor`, `stages` and `result_type` and implement
    `localize_into`."""

    extractor: Extractor | None
    stages: Sequence[str] = STAGES
    result_type: type[LocalizationResult] = LocalizationResult
    name = "localize"

    @abstractmethod
    def localize_into(self, query: Features, camera: Camera, res: LocalizationResult, **options: Any) -> str:
        """The method's own steps on a query with keypoints (camera already checked): fill `res` (its
        timings, and the pose on success) and return "" on success, else why the query failed."""

    def localize_features(self, query: Features, camera: Camera, **options: Any) -> LocalizationResult:
        """The pose from already extracted query features (OpenCV pixel keypoints): intrinsics of
        another image size raise PramError, a query without keypoints fails with "no keypoints", else
        `localize_into` (options go to it); timings_ms["total"] covers it all."""
        t_start = time.perf_counter()
        check_camera(camera, *query.image_size, what="feature set's image")
        res = self.result_type(False, timings_ms=zero_timings(self.stages), num_keypoints=len(query), features=query)
        res.reason = self.localize_into(query, camera, res, **options) if len(query) else "no keypoints"
        res.timings_ms["total"] = (time.perf_counter() - t_start) * 1000
        if res.reason:
            logger.debug("not localized: %s", res.reason)
        return res

    def failed(self, reason: str, **fields: Any) -> LocalizationResult:
        return self.result_type(False, reason=reason, timings_ms=zero_timings(self.stages), **fields)

    def localize(self, image: np.ndarray, camera: Camera) -> LocalizationResult:
        """Pose of an RGB uint8 image (H, W, 3) taken with `camera` (COLMAP intrinsics of this size)."""
        if self.extractor is None:
            raise PramError(f"this {type(self).__name__} has no feature extractor: use localize_features")
        feats, t_feat = extract_features(self.extractor, image, camera)
        return add_feature_time(self.localize_features(feats, camera), t_feat)

    def localize_file(self, name: str, image: Path | str | Callable[[], np.ndarray], camera: Camera
                      ) -> LocalizationResult:
        """Localize one query given by its file (a path, or a loader such as pram.io_utils.ImageSource). A
        missing or unreadable image gives a failed result with the reason; intrinsics that do not fit the
        image raise PramError naming the query."""
        t0 = time.perf_counter()
        try:
            img = image() if callable(image) else read_image(image)
        except PramError as e:
            logger.warning("%s: %s", name, e)
            r = self.failed(str(e))
            r.timings_ms["total"] = (time.perf_counter() - t0) * 1000
            return r
        try:
            return self.localize(img, camera)
        except PramError as e:
            raise PramError(f"query {name}: {e}") from None

    def localize_many(self, items: Iterable[tuple[str, Path | str, Camera]], desc: str | None = None
                      ) -> dict[str, LocalizationResult]:
        """Localize (name, image path, camera) queries (`localize_file` each)."""
        items = list(items)
        out: dict[str, LocalizationResult] = {}
        for name, path, camera in tqdm(items, desc=desc or self.name, unit="img", disable=not items):
            out[name] = self.localize_file(name, path, camera)
        logger.info("%s: localized %d of %d queries", self.name, sum(r.success for r in out.values()), len(out))
        return out
