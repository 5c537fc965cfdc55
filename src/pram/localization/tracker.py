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

import dataclasses

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import torch
from tqdm import tqdm

from .. import PramError
from ..config import TrackerConfig
from ..geometry import Camera
from ..io_utils import read_image
from ..features.base import Features
from ..geometry import pose_error, rotmat_to_qvec
from .base import LocalizationResult, check_camera, query_image
from .localizer import Localizer
from .pose import PoseEstimate, estimate_pose
from .refine import match_by_projection, query_unit_rows, refine_with_covisible

logger = logging.getLogger("pram")

MODES = ("tracked", "relocalized", "lost")
FRAME_STAGES = ("features", "tracking", "relocalization", "total")


@dataclass
class TrackedFrame:
    name: str
    mode: str  # tracked | relocalized | lost
    R: np.ndarray | None = None  # world->camera
    t: np.ndarray | None = None
    num_inliers: int = 0
    num_matches: int = 0
    num_keypoints: int = 0
    landmark: int | None = None  # the landmark that verified a relocalization
    reason: str = ""  # why tracking was not used (relocalized) or why the frame is lost
    timings_ms: dict[str, float] = field(default_factory=lambda: {k: 0.0 for k in FRAME_STAGES})
    relocalization: LocalizationResult | None = None  # the Algorithm 1 result, when it ran

    @property
    def success(self) -> bool:
        return self.mode != "lost"

    @property
    def qvec(self) -> np.ndarray | None:
        return None if self.R is None else rotmat_to_qvec(self.R)

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "mode": self.mode, "num_inliers": self.num_inliers,
                "num_matches": self.num_matches, "num_keypoints": self.num_keypoints, "landmark": self.landmark,
                "reason": self.reason, "timings_ms": dict(self.timings_ms),
                "qvec": None if self.R is None else self.qvec.tolist(),
                "tvec": None if self.t is None else np.asarray(self.t).tolist()}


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
    """Tracks one sequence at a time through a loaded Localizer (its map, extractor and Algorithm 1)."""

    def __init__(self, localizer: Localizer, cfg: TrackerConfig | None = None):
        self.localizer = localizer
        self.cfg = cfg or TrackerConfig()
        lcfg = localizer.cfg
        self.min_inliers = int(self.cfg.min_inliers if self.cfg.min_inliers is not None else lcfg.min_inliers)
        self.min_sim = float(self.cfg.descriptor_min_sim if self.cfg.descriptor_min_sim is not None
                             else lcfg.refine_descriptor_min_sim)
        self.point_landmark = np.asarray(localizer.map.point_landmark, np.int64)
        self._points_cache: dict[tuple[int, ...], np.ndarray] = {}
        self.reset()

    def reset(self) -> None:
        """Forget the track: the next frame is relocalized."""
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
    def track(self, image: np.ndarray, camera: Camera, name: str = "") -> TrackedFrame:
        """Localize the next frame of the sequence (RGB uint8 (H, W, 3) taken with `camera`)."""
        extractor = self.localizer.extractor
        if extractor is None:
            raise PramError("this Localizer has no feature extractor: use track_features")
        image = query_image(image, camera)
        t0 = time.perf_counter()
        with torch.inference_mode():
            feats = extractor.extract(image)
        t_feat = (time.perf_counter() - t0) * 1000
        frame = self.track_features(feats, camera, name)
        frame.timings_ms["features"] = t_feat
        frame.timings_ms["total"] += t_feat
        return frame

    def track_features(self, features: Features, camera: Camera, name: str = "") -> TrackedFrame:
        """Localize the next frame from its already extracted features (OpenCV pixel keypoints)."""
        t_start = time.perf_counter()
        check_camera(camera, *features.image_size, what="feature set's image")
        frame = TrackedFrame(name, "lost", num_keypoints=len(features))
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
                    kept = (frame.R, frame.t, frame.num_inliers, frame.num_matches) if frame.mode == "tracked" else None
                    state = (self._pending, list(self._history), self._last_pose, list(self._steps))
                    frame.mode, frame.R, frame.t, frame.num_inliers, frame.num_matches = "lost", None, None, 0, 0
                    t0 = time.perf_counter()
                    self._relocalize(features, camera, frame, why)
                    tm["relocalization"] = (time.perf_counter() - t0) * 1000
                    if kept is not None and (frame.mode == "lost" or frame.num_inliers < kept[2]):
                        worse = "failed" if frame.mode == "lost" else f"gave {frame.num_inliers} inliers"
                        frame.mode, frame.reason = "tracked", f"{why}; relocalization {worse}, kept"
                        frame.R, frame.t, frame.num_inliers, frame.num_matches = kept
                        frame.landmark = None
                        pending, self._history, self._last_pose, self._steps = state  # the relocalization is undone
                        self._accept(*pending)
                    if frame.mode != "lost":
                        self._anchor_inliers = frame.num_inliers
        tm["total"] = (time.perf_counter() - t_start) * 1000
        logger.debug("%s: %s, %d inliers%s", name, frame.mode, frame.num_inliers,
                     f" ({frame.reason})" if frame.reason else "")
        return frame

    def track_sequence(self, items: Iterable[tuple[str, Path | str | np.ndarray, Camera]],
                       total: int | None = None, desc: str = "track") -> list[TrackedFrame]:
        """Track (name, image path or RGB array, camera) frames in order, from a fresh track. An
        unreadable image is a lost frame; intrinsics that do not fit a frame raise PramError."""
        self.reset()
        if total is None and hasattr(items, "__len__"):
            total = len(items)  # type: ignore[arg-type]
        frames: list[TrackedFrame] = []
        for name, source, camera in tqdm(items, desc=desc, unit="frame", total=total):
            t0 = time.perf_counter()
            try:
                image = source if isinstance(source, np.ndarray) else read_image(source)
            except PramError as e:
                logger.warning("%s: %s", name, e)
                self.reset()
                frame = TrackedFrame(name, "lost", reason=str(e))
                frame.timings_ms["total"] = (time.perf_counter() - t0) * 1000
                frames.append(frame)
                continue
            try:
                frames.append(self.track(image, camera, name))
            except PramError as e:
                raise PramError(f"frame {name}: {e}") from None
        return frames

    # ------------------------------------------------------------------------------------------
    def _points(self, landmarks: tuple[int, ...]) -> np.ndarray:
        if landmarks not in self._points_cache:
            if len(self._points_cache) > 256:
                self._points_cache.clear()
            ids = [self.localizer.point_ids[lab] for lab in landmarks if lab in self.localizer.point_ids]
            self._points_cache[landmarks] = np.concatenate(ids) if ids else np.zeros(0, np.int64)
        return self._points_cache[landmarks]

    def _track(self, features: Features, camera: Camera, frame: TrackedFrame) -> str:
        """Pose by projection from the prediction; fills `frame` and returns "" on success, else why not."""
        loc, cfg, lcfg = self.localizer, self.cfg, self.localizer.cfg
        R_pred, t_pred = predict_pose(self._history, cfg.constant_velocity)
        pose = PoseEstimate(R_pred, t_pred, np.zeros(0, bool))
        radii = [float(r) for r in np.atleast_1d(cfg.radius_px)]
        kps, desc = features.keypoints, features.descriptors
        # the projection matching's descriptor test is the tracker's own (stricter than the refinement's)
        track_cfg = dataclasses.replace(lcfg, refine_descriptor_min_sim=self.min_sim)
        seeds = self._seed_points
        point_desc = loc.point_descriptors_unit  # normalised once per map, as the refinement's
        desc = query_unit_rows(desc, point_desc)  # once per frame, for every round below
        if len(seeds) and len(radii) > 1:
            # the wide first round only needs enough points for an intermediate pose: last frame's inliers
            kp, pt = match_by_projection(kps, desc, loc.xyz[seeds], point_desc[seeds], R_pred, t_pred,
                                         camera, radii[0], self.min_sim, normalized=True)
            est = estimate_pose(kps[kp], loc.xyz[seeds[pt]], camera, lcfg.ransac, lcfg.min_matches,
                                lcfg.pose_backend)
            if est is None:
                return f"tracking found no pose ({len(kp)} matches by projection of last frame's inliers)"
            pose, radii = est, radii[1:]
        pts = self._points(self._landmarks)
        ref = refine_with_covisible(kps, desc, loc.xyz[pts], point_desc[pts], pose, camera, track_cfg,
                                    radii, normalized=True, passes=cfg.passes)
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
            pol = refine_with_covisible(kps, desc, loc.xyz[pts], point_desc[pts], ref.pose, camera,
                                        lcfg, cfg.polish_radius_px, normalized=True)
            if pol.pose is not None and pol.pose.num_inliers >= n_in:
                ref, n_in = pol, pol.pose.num_inliers
        frame.mode, frame.R, frame.t = "tracked", ref.pose.R, ref.pose.t
        frame.num_inliers, frame.num_matches = n_in, ref.num_matches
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
        labels = self.point_landmark[point_ids]
        counts = np.bincount(labels, minlength=self.localizer.map.num_landmarks + 1)
        counts[0] = 0
        seen = np.nonzero(counts)[0]
        dominant = int(np.argmax(counts))
        return tuple(int(x) for x in np.union1d(seen, self.localizer.covisible.get(dominant, [dominant])))

    def _relocalize(self, features: Features, camera: Camera, frame: TrackedFrame, why: str) -> None:
        res = self.localizer.localize_features(features, camera)
        frame.relocalization = res
        if not res.success:
            self.reset()
            frame.reason = f"{why}; relocalization failed: {res.reason}" if why else res.reason
            return
        frame.mode, frame.R, frame.t = "relocalized", res.R, res.t
        frame.num_inliers, frame.num_matches, frame.landmark = res.num_inliers, res.num_matches, res.landmark
        frame.reason = why
        # the motion into a relocalized frame is extrapolated only between two relocalized frames (from
        # a tracked frame it may hold the correction of a drifted pose) that are not a cut apart: a
        # camera too fast for the radii from the last pose is relocalized frame after frame, and
        # predicted from the last pose alone it would never be tracked again
        if not (self._history and self._last_relocalized and self._plausible_step(res.R, res.t)):
            self._history = []
        self._accept(res.R, res.t, tuple(int(x) for x in self.localizer.covisible[res.landmark]), res.num_inliers,
                     relocalized=True)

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


def tracking_stats(frames: list[TrackedFrame]) -> dict[str, Any]:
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
    out["frames"] = [f.to_dict() for f in frames]
    return out
