"""Frame-to-frame localization of an ordered image sequence.

Once a frame is localized, the landmarks it sees, and which of their map points fall into the next
frame, are known without the recognizer. Per frame: extract the features once; predict the pose from
the previous ones (constant velocity on the world->camera pose); project the points of the landmarks
seen last (those that gave inliers in the last frame and the landmarks co-visible with the one that
gave most, or after a relocalization the accepted landmark and its co-visible ones) with the
prediction; match them to the keypoints by projection and descriptor; estimate the pose and verify it
(at least lambda_i inliers, and no jump from the prediction). A frame without a usable prediction, or
whose tracked pose fails verification, is relocalized by the full Algorithm 1 on the same features.
A tracked pose that lost many inliers (against the last frame, or the last frame Algorithm 1 ran on),
or that landed far from the prediction, is checked by Algorithm 1 too, and the pose with more inliers
is kept.
A frame that neither gives is "lost" and the next one starts again from relocalization.
"""
from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import torch
from tqdm import tqdm

from .. import PramError
from ..config import TrackerConfig
from ..features.base import Features
from ..geometry import Camera, pose_error
from ..io_utils import read_image
from .base import (LocalizationResult, add_feature_time, check_camera, extract_features, pose_confidence, zero_timings)
from .localizer import Localizer
from .pose import PoseEstimate

logger = logging.getLogger("pram")

MODES = ("tracked", "relocalized", "lost")
POINTS_CACHE_BYTES = 64 << 20  # the landmark sets' points and unit descriptors kept between frames
FRAME_STAGES = ("features", "tracking", "relocalization", "total")
# what a frame's pose is made of: set together, kept together when Algorithm 1's check loses
POSE_FIELDS = ("success", "mode", "R", "t", "num_inliers", "num_matches", "matches", "inliers", "confidence",
               "landmark", "scene")


def predict_pose(history: list[tuple[np.ndarray, np.ndarray]], constant_velocity: bool = True
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Pose of the next frame from the poses of the previous frames (oldest first, at least one):
    the motion between the last two applied once more, or the last pose."""
    R1, t1 = history[-1]
    if not constant_velocity or len(history) < 2:
        return R1, t1
    R0, t0 = history[-2]
    Rv = R1 @ R0.T  # camera(t-1) -> camera(t), in the camera frame
    tv = t1 - Rv @ t0
    return Rv @ R1, Rv @ t1 + tv


class Tracker:
    """Tracks one sequence at a time through a loaded Localizer (its map, extractor, its matching steps
    and Algorithm 1). Every frame gives a LocalizationResult with its tracking fields set: `mode`
    (tracked, relocalized or lost), `frame_index`, `note` (why a localized frame was relocalized, or
    why its tracked pose was kept) and, when Algorithm 1 ran, its result as `relocalization`; its
    timings are FRAME_STAGES."""

    def __init__(self, localizer: Localizer, cfg: TrackerConfig | None = None):
        self.localizer = localizer
        self.cfg = cfg or TrackerConfig()
        lcfg = localizer.cfg
        self.min_inliers = int(self.cfg.min_inliers if self.cfg.min_inliers is not None else lcfg.min_inliers)
        self.min_sim = float(self.cfg.descriptor_min_sim if self.cfg.descriptor_min_sim is not None
                             else lcfg.refine_descriptor_min_sim)
        self._points_cache: dict[tuple[int, ...], tuple[np.ndarray, np.ndarray]] = {}
        self.num_frames = 0  # frames given to this tracker (the next frame's frame_index)
        self.reset()

    def reset(self) -> None:
        """Forget the track: the next frame is relocalized (frame_index goes on counting)."""
        self._history: list[tuple[np.ndarray, np.ndarray]] = []  # poses of the last consecutive frames
        self._landmarks: tuple[int, ...] = ()  # landmarks whose points are projected into the next frame
        self._seed_points = np.zeros(0, np.int64)  # last frame's inlier points (a subset), if it was tracked
        self._last_inliers = 0
        self._anchor_inliers = 0  # inliers of the last frame Algorithm 1 ran on
        self._last_pose: tuple[np.ndarray, np.ndarray] | None = None  # also across relocalizations
        self._steps: list[tuple[float, float]] = []  # the camera's last motions (m, deg) between frames
        self._pending: tuple = ()
        self._last_relocalized = False  # the last frame's pose came from Algorithm 1

    @property
    def is_tracking(self) -> bool:
        return bool(self._history) and bool(self._landmarks)

    # ------------------------------------------------------------------------------------------
    def track(self, image: np.ndarray, camera: Camera, name: str = "") -> LocalizationResult:
        """Localize the next frame of the sequence (RGB uint8 (H, W, 3) taken with `camera`)."""
        extractor = self.localizer.extractor
        if extractor is None:
            raise PramError("this Localizer has no feature extractor: use track_features")
        with torch.inference_mode():
            feats, t_feat = extract_features(extractor, image, camera)
        return add_feature_time(self.track_features(feats, camera, name), t_feat)

    def track_features(self, features: Features, camera: Camera, name: str = "") -> LocalizationResult:
        """Localize the next frame from its already extracted features (OpenCV pixel keypoints)."""
        t_start = time.perf_counter()
        check_camera(camera, *features.image_size, what="feature set's image")
        frame = self._new_frame(name, num_keypoints=len(features), features=features)
        tm = frame.timings_ms
        if len(features) == 0:
            self.reset()
            frame.reason = "no keypoints"
        else:
            with torch.inference_mode():
                if self.is_tracking:
                    t0 = time.perf_counter()
                    why = self._track(features, camera, frame)
                    tm["tracking"] = (time.perf_counter() - t0) * 1000
                else:
                    why = "no previous pose"
                if frame.mode != "tracked" or why:
                    # a tracked pose that failed a check (inliers, distance from the prediction) is compared
                    # with Algorithm 1 on the same features, and kept if that fails or finds fewer inliers
                    kept = {k: getattr(frame, k) for k in POSE_FIELDS} if frame.mode == "tracked" else None
                    state = (self._pending, list(self._history), self._last_pose, list(self._steps))
                    set_pose(frame, "lost")
                    t0 = time.perf_counter()
                    self._relocalize(features, camera, frame, why)
                    tm["relocalization"] = (time.perf_counter() - t0) * 1000
                    if kept is not None and (frame.mode == "lost" or frame.num_inliers < kept["num_inliers"]):
                        worse = "failed" if frame.mode == "lost" else f"gave {frame.num_inliers} inliers"
                        for k, v in kept.items():
                            setattr(frame, k, v)
                        frame.reason, frame.note = "", f"{why}; relocalization {worse}, kept"
                        pending, self._history, self._last_pose, self._steps = state  # the relocalization is undone
                        self._accept(*pending)
                    if frame.mode != "lost":
                        self._anchor_inliers = frame.num_inliers
        tm["total"] = (time.perf_counter() - t_start) * 1000
        logger.debug("%s: %s, %d inliers%s", name, frame.mode, frame.num_inliers,
                     f" ({frame.reason or frame.note})" if frame.reason or frame.note else "")
        return frame

    def track_sequence(self, items: Iterable[tuple[str, Path | str | np.ndarray, Camera]],
                       total: int | None = None, desc: str = "track") -> list[LocalizationResult]:
        """Track (name, image path or RGB array, camera) frames in order, from a fresh track (frame_index
        from 0). An unreadable image is a lost frame; intrinsics that do not fit a frame raise PramError."""
        self.reset()
        self.num_frames = 0
        if total is None and hasattr(items, "__len__"):
            total = len(items)  # type: ignore[arg-type]
        frames: list[LocalizationResult] = []
        for name, source, camera in tqdm(items, desc=desc, unit="frame", total=total):
            t0 = time.perf_counter()
            try:
                image = source if isinstance(source, np.ndarray) else read_image(source)
            except PramError as e:
                logger.warning("%s: %s", name, e)
                self.reset()
                frame = self._new_frame(name, reason=str(e))
                frame.timings_ms["total"] = (time.perf_counter() - t0) * 1000
                frames.append(frame)
                continue
            try:
                frames.append(self.track(image, camera, name))
            except PramError as e:
                raise PramError(f"frame {name}: {e}") from None
        return frames

    # ------------------------------------------------------------------------------------------
    def _new_frame(self, name: str, **fields: Any) -> LocalizationResult:
        """The next frame's result, lost until a pose is set."""
        frame = LocalizationResult(False, name=name, mode="lost", frame_index=self.num_frames,
                                   timings_ms=zero_timings(FRAME_STAGES), **fields)
        self.num_frames += 1
        return frame

    def _points(self, landmarks: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
        """The landmarks' point ids and their unit descriptors, kept for the next frames (a track stays on
        the same landmarks for many; the map holds its descriptors as codes)."""
        if landmarks not in self._points_cache:
            if sum(a.nbytes + b.nbytes for a, b in self._points_cache.values()) > POINTS_CACHE_BYTES:
                self._points_cache.clear()
            pts = self.localizer.landmark_points(landmarks)
            self._points_cache[landmarks] = (pts, self.localizer.unit_point_descriptors(pts))
        return self._points_cache[landmarks]

    def _track(self, features: Features, camera: Camera, frame: LocalizationResult) -> str:
        """Pose by projection from the prediction; fills `frame` and returns "" on success, else why not."""
        loc, cfg = self.localizer, self.cfg
        R_pred, t_pred = predict_pose(self._history, cfg.constant_velocity)
        pose = PoseEstimate(R_pred, t_pred, np.zeros(0, bool))
        radii = [float(r) for r in np.atleast_1d(cfg.radius_px)]
        kps = features.keypoints
        desc = loc.unit_descriptors(features.descriptors)  # once per frame, for every round below
        seeds = self._seed_points
        if len(seeds) and len(radii) > 1:
            # the wide first round only needs enough points for an intermediate pose: last frame's inliers
            kp, pt = loc.match_by_projection(kps, desc, seeds, pose, camera, radii[0], self.min_sim)
            est = loc.pose_from_matches(kps[kp], seeds[pt], camera)
            if est is None:
                return f"tracking found no pose ({len(kp)} matches by projection of last frame's inliers)"
            pose, radii = est, radii[1:]
        pts, unit = self._points(self._landmarks)
        # the projection matching's descriptor test is the tracker's own (stricter than the refinement's)
        ref = loc.refine_by_projection(kps, desc, pts, pose, camera, radii, passes=cfg.passes, min_sim=self.min_sim,
                                       unit=unit)
        if ref.pose is None:
            return f"tracking found no pose ({ref.num_matches} matches by projection)"
        n_in = ref.pose.num_inliers
        if n_in < self.min_inliers:
            return f"tracking gave {n_in} inliers < {self.min_inliers}"
        dt, dr = pose_error(ref.pose.R, ref.pose.t, R_pred, t_pred)
        if dt > cfg.max_translation_m or dr > cfg.max_rotation_deg:
            return f"tracked pose jumps {dt:.2f} m / {dr:.1f} deg from the prediction"
        if cfg.polish_radius_px:
            # the pose is verified: one more round with the refinement's looser descriptor test, as
            # Algorithm 1's refinement does after its verification
            pol = loc.refine_by_projection(kps, desc, pts, ref.pose, camera, cfg.polish_radius_px, unit=unit)
            if pol.pose is not None and pol.pose.num_inliers >= n_in:
                ref, n_in = pol, pol.pose.num_inliers
        set_pose(frame, "tracked", ref.pose.R, ref.pose.t, n_in, ref.num_matches,
                 np.stack([ref.keypoint_ids, pts[ref.point_ids]], 1).astype(np.int64), ref.pose.inliers,
                 pose_confidence(n_in, ref.num_matches, self.min_inliers))
        inlier_points = pts[ref.point_ids[ref.pose.inliers]]
        self._pending = (ref.pose.R, ref.pose.t, self._landmarks_seen(inlier_points), n_in, inlier_points)
        if n_in < cfg.min_inlier_ratio * self._last_inliers:
            return f"tracked inliers fell from {self._last_inliers} to {n_in}"
        if n_in < cfg.check_inlier_ratio * self._anchor_inliers:
            return (f"tracked inliers {n_in} < {cfg.check_inlier_ratio:g} x {self._anchor_inliers} "
                    "of the last relocalization")
        if self._steps:
            step_t, step_r = np.median(np.asarray(self._steps), axis=0)
            if dt > max(cfg.check_translation_m, 3 * step_t) or dr > max(cfg.check_rotation_deg, 3 * step_r):
                return f"tracked pose moved {dt:.2f} m / {dr:.1f} deg from the prediction"
        self._accept(*self._pending)
        return ""

    def _landmarks_seen(self, point_ids: np.ndarray) -> tuple[int, ...]:
        """Landmarks of the inlier points and those co-visible with the one holding most of them."""
        loc = self.localizer
        counts = np.bincount(loc.point_landmarks(point_ids), minlength=loc.map.num_landmarks + 1)
        counts[0] = 0
        seen = np.nonzero(counts)[0]
        dominant = int(np.argmax(counts))
        return tuple(int(x) for x in np.union1d(seen, loc.covisible_with(dominant)))

    def _relocalize(self, features: Features, camera: Camera, frame: LocalizationResult, why: str) -> None:
        res = self.localizer.localize_features(features, camera)
        frame.relocalization = res
        if not res.success:
            self.reset()
            frame.reason = f"{why}; relocalization failed: {res.reason}" if why else res.reason
            return
        set_pose(frame, "relocalized", res.R, res.t, res.num_inliers, res.num_matches, res.matches, res.inliers,
                 res.confidence, res.landmark, res.scene)
        frame.note = why
        # the motion into a relocalized frame is extrapolated only between two relocalized frames (from
        # a tracked frame it may hold the correction of a drifted pose) that are not a cut apart: a
        # camera too fast for the radii from the last pose is relocalized frame after frame, and
        # predicted from the last pose alone it would never be tracked again
        if not (self._history and self._last_relocalized and self._plausible_step(res.R, res.t)):
            self._history = []
        self._accept(res.R, res.t, tuple(int(x) for x in self.localizer.covisible_with(res.landmark)),
                     res.num_inliers, relocalized=True)
    def _plausible_step(self, R: np.ndarray, t: np.ndarray) -> bool:
        """Whether the motion from the last frame's pose to (R, t) is within what the tracker accepts
        as motion (TrackerConfig.max_translation_m / max_rotation_deg)."""
        dt, dr = pose_error(np.asarray(R, np.float64), np.asarray(t, np.float64).reshape(3), *self._history[-1])
        return dt <= self.cfg.max_translation_m and dr <= self.cfg.max_rotation_deg

    def _accept(self, R: np.ndarray, t: np.ndarray, landmarks: tuple[int, ...], num_inliers: int,
                inlier_points: np.ndarray | None = None, relocalized: bool = False) -> None:
        self._last_relocalized = relocalized
        pose = (np.asarray(R, np.float64), np.asarray(t, np.float64).reshape(3))
        if self._last_pose is not None:
            self._steps = (self._steps + [pose_error(*pose, *self._last_pose)])[-5:]
        self._last_pose = pose
        self._history = (self._history + [pose])[-2:]
        self._landmarks = landmarks
        self._last_inliers = int(num_inliers)
        seeds = np.zeros(0, np.int64) if inlier_points is None else np.asarray(inlier_points, np.int64)
        n = self.cfg.max_seed_points
        if len(seeds) > n:  # evenly over the list (deterministic)
            seeds = seeds[np.linspace(0, len(seeds) - 1, n).round().astype(np.int64)]
        self._seed_points = seeds


def set_pose(frame: LocalizationResult, mode: str, R: np.ndarray | None = None, t: np.ndarray | None = None,
             num_inliers: int = 0, num_matches: int = 0, matches: np.ndarray | None = None,
             inliers: np.ndarray | None = None, confidence: float = 0.0, landmark: int | None = None,
             scene: str | None = None) -> None:
    """A frame's pose and mode (no pose: lost)."""
    frame.success, frame.mode, frame.R, frame.t = mode != "lost", mode, R, t
    frame.num_inliers, frame.num_matches, frame.matches, frame.inliers = num_inliers, num_matches, matches, inliers
    frame.confidence, frame.landmark, frame.scene = confidence, landmark, scene


def frame_record(frame: LocalizationResult) -> dict[str, Any]:
    """One frame in STATS.json."""
    return {"name": frame.name, "frame_index": frame.frame_index, "mode": frame.mode,
            "num_inliers": frame.num_inliers, "num_matches": frame.num_matches, "num_keypoints": frame.num_keypoints,
            "landmark": frame.landmark, "reason": frame.reason, "note": frame.note, "timings_ms": dict(frame.timings_ms),
            "qvec": None if frame.R is None else frame.qvec.tolist(),
            "tvec": None if frame.t is None else np.asarray(frame.t).tolist()}


def tracking_stats(frames: list[LocalizationResult]) -> dict[str, Any]:
    """The STATS.json of `pram track`: shares of the modes, median time per frame, the frames."""
    n = len(frames)
    if n == 0:
        raise PramError("no frames were tracked")
    modes = [f.mode for f in frames]
    total = np.array([f.timings_ms["total"] for f in frames])
    out: dict[str, Any] = {
        "num_frames": n, "num_localized": sum(f.success for f in frames),
        "median_ms_per_frame": float(np.median(total)), "mean_ms_per_frame": float(np.mean(total)),
    }
    for m in MODES:
        out[f"{m}_share"] = modes.count(m) / n
    out["median_timings_ms"] = {k: float(np.median([f.timings_ms[k] for f in frames])) for k in FRAME_STAGES}
    out["frames"] = [frame_record(f) for f in frames]
    return out
