"""Localization by sparse landmark recognition (paper Algorithm 1).

1. extract keypoints of the query; 2. the recognizer gives each keypoint a probability per landmark
(column 0 = "no 3D point"); 3. keypoints with P(label 0) > lambda_s are dropped; every other keypoint
takes its most likely landmark among 1..L, with that landmark's probability as its confidence (so a
keypoint whose argmax is 0 but P(0) <= lambda_s is kept, with its best real landmark and the low
confidence it has for it); 4. landmarks are ranked by the mean confidence of the keypoints assigned
to them, and the top lambda_c become candidates (a landmark assigned fewer keypoints than can give
lambda_i inliers is skipped before ranking, as it could never pass); 5. progressive verification:
for each candidate, its query keypoints are matched against its points projected into its VRF, the
pose comes from RANSAC + refinement, and the first pose with >= lambda_i inliers is accepted; 6. the
points of the landmarks co-visible with the accepted one are projected with that pose, matched to the
query keypoints close by, and the pose is re-estimated from all these matches; the refined pose is
kept only when it has at least as many inliers as the initial one.
"""
from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np
from tqdm import tqdm

from .. import PramError
from ..config import LocalizerConfig, PramConfig
from ..datasets.layout import Camera, read_image
from ..features.base import Features
from ..geometry import rotmat_to_qvec
from .matching import LandmarkMatcher, landmark_views
from .pose import PoseEstimate, estimate_pose
from .refine import covisible_landmarks, refine_with_covisible, refine_with_matcher, unit_rows

logger = logging.getLogger("pram")

STAGES = ("features", "recognition", "ranking", "matching", "pose", "refinement", "total")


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
    timings_ms: dict[str, float] = field(default_factory=lambda: {k: 0.0 for k in STAGES})
    num_keypoints: int = 0
    num_kept_keypoints: int = 0  # after the outlier removal
    candidates: list[int] = field(default_factory=list)  # ranked candidate labels
    candidates_tried: int = 0
    initial_inliers: int = 0  # of the verified pose, before the refinement
    refined: bool = False  # the refined pose replaced the initial one

    @property
    def qvec(self) -> np.ndarray | None:
        return None if self.R is None else rotmat_to_qvec(self.R)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["R"] = None if self.R is None else np.asarray(self.R).tolist()
        d["t"] = None if self.t is None else np.asarray(self.t).tolist()
        d["qvec"] = None if self.R is None else self.qvec.tolist()
        return d


@dataclass
class Candidates:
    kept: np.ndarray  # (K,) indices of the keypoints kept by the outlier removal
    labels: np.ndarray  # (K,) their landmark (1..L)
    confidence: np.ndarray  # (K,) their probability of that landmark
    ranked: list[tuple[int, float, int]]  # (label, mean confidence, keypoints), best first, <= lambda_c


def rank_landmarks(prob: np.ndarray, outlier_threshold: float = 0.9, num_candidates: int = 20,
                   min_keypoints: int = 1) -> Candidates:
    """Steps 3-4 of Algorithm 1 on the recognizer's (N, L+1) probabilities."""
    prob = np.asarray(prob, np.float32)
    kept = np.nonzero(prob[:, 0] <= outlier_threshold)[0]
    if len(kept) == 0 or prob.shape[1] < 2:
        return Candidates(kept, np.zeros(0, np.int64), np.zeros(0, np.float32), [])
    p = prob[kept, 1:]
    labels = p.argmax(1) + 1
    conf = p[np.arange(len(kept)), labels - 1]
    L = prob.shape[1] - 1
    count = np.bincount(labels, minlength=L + 1)
    total = np.bincount(labels, weights=conf, minlength=L + 1)
    ranked = [(int(lab), float(total[lab] / count[lab]), int(count[lab]))
              for lab in np.nonzero(count >= max(1, min_keypoints))[0] if lab > 0]
    ranked.sort(key=lambda x: (-x[1], -x[2], x[0]))
    return Candidates(kept, labels.astype(np.int64), conf.astype(np.float32), ranked[:num_candidates])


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


class Localizer:
    """Loads once, localizes many: map + recognizer + extractor + matcher."""

    def __init__(self, map, recognizer, extractor, matcher, cfg: LocalizerConfig | None = None):
        self.map = map
        self.recognizer = recognizer
        self.extractor = extractor
        self.matcher = matcher
        self.cfg = cfg or LocalizerConfig()
        if self.cfg.pose_backend not in ("pycolmap", "poselib"):
            raise PramError(f"unknown pose backend {self.cfg.pose_backend!r}; choose pycolmap or poselib")
        n = getattr(recognizer, "num_classes", None)
        if isinstance(n, int) and n != map.num_landmarks + 1:
            raise PramError(f"the recognizer predicts {n - 1} landmarks but the map has {map.num_landmarks}")
        L = map.num_landmarks
        self.views = landmark_views(map)
        self.point_ids = {lab: map.landmark_points(lab) for lab in range(1, L + 1)}
        self.covisible = {lab: covisible_landmarks(map.covisibility, lab) for lab in range(1, L + 1)}
        self.xyz = np.asarray(map.xyz, np.float64)
        self.point_descriptors = np.asarray(map.descriptors, np.float32).reshape(map.num_points, -1)
        self.point_descriptors_unit = unit_rows(self.point_descriptors)  # for the refinement, once per map
        self._matchers: dict[int, LandmarkMatcher] = {}
        if extractor is not None:  # refuse an impossible descriptor setup before the first query
            self._landmark_matcher(int(extractor.descriptor_dim))

    @classmethod
    def from_work(cls, work: Path | str, cfg: PramConfig | None = None, device=None) -> "Localizer":
        """WORK/map.h5 + WORK/recognizer.pt + the map's feature models. cfg None: the configuration the
        WORK folder was built with (datasets.json), else the defaults."""
        from ..features import get_extractor, get_matcher
        from ..mapfile import load_map
        try:
            from ..recognition import load_recognizer
        except ImportError:
            from ..recognition.model import load_recognizer
        work = Path(work)
        m = load_map(work / "map.h5")
        if cfg is None:
            cfg = _work_config(work)
        fcfg = dataclasses.replace(cfg.features, name=m.feature_name)
        recognizer = load_recognizer(work / "recognizer.pt", m.recognizer_key, device=device)
        extractor = get_extractor(fcfg, device=device)
        mcfg = cfg.matcher
        if cfg.localizer.match_min_score is not None:
            mcfg = dataclasses.replace(mcfg, min_score=cfg.localizer.match_min_score)
        matcher = get_matcher(m.feature_name, mcfg, device=device)
        return cls(m, recognizer, extractor, matcher, cfg.localizer)

    def _landmark_matcher(self, query_dim: int) -> LandmarkMatcher:
        if query_dim not in self._matchers:
            self._matchers[query_dim] = LandmarkMatcher(self.matcher, self.map.descriptor_dim, query_dim,
                                                        self.cfg.nn_ratio_test)
        return self._matchers[query_dim]

    # ------------------------------------------------------------------------------------------
    def localize(self, image: np.ndarray, camera: Camera) -> LocalizationResult:
        """Pose of an RGB uint8 image (H, W, 3) taken with `camera` (COLMAP intrinsics of this size)."""
        if self.extractor is None:
            raise PramError("this Localizer has no feature extractor: use localize_features")
        image = query_image(image, camera)
        t0 = time.perf_counter()
        feats = self.extractor.extract(image)
        t_feat = (time.perf_counter() - t0) * 1000
        res = self.localize_features(feats, camera)
        res.timings_ms["features"] = t_feat
        res.timings_ms["total"] += t_feat
        return res

    def localize_features(self, query: Features, camera: Camera) -> LocalizationResult:
        """Algorithm 1 from already extracted query features (OpenCV pixel keypoints)."""
        cfg = self.cfg
        tm = {k: 0.0 for k in STAGES}
        t_start = time.perf_counter()
        check_camera(camera, *query.image_size, what="feature set's image")
        res = LocalizationResult(False, timings_ms=tm, num_keypoints=len(query))

        def done(reason: str = "") -> LocalizationResult:
            res.reason = reason
            tm["total"] = (time.perf_counter() - t_start) * 1000
            if reason:
                logger.debug("not localized: %s", reason)
            return res

        if len(query) == 0:
            return done("no keypoints")
        t0 = time.perf_counter()
        prob = np.asarray(self.recognizer.predict(query.keypoints, query.descriptors, query.image_size))
        tm["recognition"] = (time.perf_counter() - t0) * 1000
        if prob.shape != (len(query), self.map.num_landmarks + 1):
            raise PramError(f"the recognizer returned probabilities of shape {prob.shape}, expected "
                            f"({len(query)}, {self.map.num_landmarks + 1}) for this map")

        t_rank = time.perf_counter()
        min_kpts = cfg.min_candidate_keypoints if cfg.min_candidate_keypoints is not None else cfg.min_inliers
        min_kpts = max(min_kpts, cfg.min_matches, 1)
        # with widened matching the candidate's own count is not the one that limits it
        cand = rank_landmarks(prob, cfg.outlier_threshold,
                              cfg.num_candidates if not cfg.match_covisible_keypoints else self.map.num_landmarks,
                              1 if cfg.match_covisible_keypoints else min_kpts)
        res.num_kept_keypoints = len(cand.kept)
        if len(cand.kept) == 0:
            return done("all keypoints rejected as outliers")
        ranked = [c[0] for c in cand.ranked]
        query_sets: dict[int, np.ndarray] = {}
        for lab in ranked:
            members = self.covisible[lab] if cfg.match_covisible_keypoints else np.array([lab])
            query_sets[lab] = cand.kept[np.isin(cand.labels, members)]
        if cfg.match_covisible_keypoints:
            ranked = [lab for lab in ranked if len(query_sets[lab]) >= min_kpts][: cfg.num_candidates]
        res.candidates = ranked
        tm["ranking"] = (time.perf_counter() - t_rank) * 1000
        if not ranked:
            return done(f"no landmark predicted for at least {min_kpts} keypoints")

        matcher = self._landmark_matcher(query.descriptors.shape[1])
        accepted: tuple[int, PoseEstimate, int] | None = None
        best = (0, None)  # (inliers, label) of the best failed candidate, for the reason
        for lab in ranked:
            res.candidates_tried += 1
            q_idx = query_sets[lab]
            view = self.views[lab]
            t0 = time.perf_counter()
            m = matcher.match(query.subset(q_idx), view)
            tm["matching"] += (time.perf_counter() - t0) * 1000
            if len(m) < max(cfg.min_matches, 4):
                continue
            p2d = query.keypoints[q_idx[m.indices[:, 0]]]
            p3d = self.xyz[view.point_ids[m.indices[:, 1]]]
            t0 = time.perf_counter()
            est = estimate_pose(p2d, p3d, camera, cfg.ransac_threshold_px, cfg.min_matches,
                                cfg.ransac_max_iterations, cfg.ransac_seed, cfg.pose_backend)
            tm["pose"] += (time.perf_counter() - t0) * 1000
            n_in = est.num_inliers if est is not None else 0
            logger.debug("landmark %d: %d keypoints, %d matches, %d inliers", lab, len(q_idx), len(m), n_in)
            if est is not None and n_in >= cfg.min_inliers:
                accepted = (lab, est, len(m))
                break
            if n_in > best[0]:
                best = (n_in, lab)
        if accepted is None:
            extra = f" (best: landmark {best[1]} with {best[0]} inliers < {cfg.min_inliers})" if best[1] else ""
            return done(f"no landmark passed verification{extra}")

        lab, est, n_matches = accepted
        res.initial_inliers = est.num_inliers
        final, final_matches = est, n_matches
        if cfg.refine:
            t0 = time.perf_counter()
            ref_kp = np.arange(len(query)) if cfg.refine_all_keypoints else cand.kept
            pts = np.concatenate([self.point_ids[x] for x in self.covisible[lab]])
            if cfg.refine_with_matcher and matcher.mode == "matcher":
                ref = refine_with_matcher(query, ref_kp, self.xyz[pts], self.point_descriptors[pts], est, camera,
                                          self.matcher, cfg.ransac_threshold_px, cfg.min_matches,
                                          cfg.ransac_max_iterations, cfg.ransac_seed, cfg.pose_backend)
            else:
                ref = refine_with_covisible(query.keypoints[ref_kp], query.descriptors[ref_kp], self.xyz[pts],
                                            self.point_descriptors_unit[pts], est, camera, cfg.refine_radius_px,
                                            cfg.refine_descriptor_min_sim, cfg.ransac_threshold_px,
                                            cfg.min_matches, cfg.ransac_max_iterations, cfg.ransac_seed,
                                            cfg.pose_backend, normalized=True)
            tm["refinement"] = (time.perf_counter() - t0) * 1000
            if ref.pose is not None and ref.pose.num_inliers >= est.num_inliers:
                final, final_matches, res.refined = ref.pose, ref.num_matches, True
        res.success = True
        res.R, res.t = final.R, final.t
        res.num_inliers, res.num_matches = final.num_inliers, final_matches
        res.landmark = int(lab)
        scene_idx = int(self.map.landmark_scene[lab - 1])
        res.scene = self.map.scene_names[scene_idx] if 0 <= scene_idx < len(self.map.scene_names) else None
        return done()

    # ------------------------------------------------------------------------------------------
    def localize_many(self, items: Iterable[tuple[str, Path | str, Camera]], desc: str = "localize"
                      ) -> dict[str, LocalizationResult]:
        """Localize (name, image path, camera) queries. A missing or unreadable image gives a failed
        result with the reason; intrinsics that do not fit the image raise PramError (a broken list)."""
        items = list(items)
        out: dict[str, LocalizationResult] = {}
        for name, path, camera in tqdm(items, desc=desc, unit="img", disable=not items):
            t0 = time.perf_counter()
            try:
                image = read_image(path)
            except PramError as e:
                logger.warning("%s: %s", name, e)
                r = LocalizationResult(False, reason=str(e))
                r.timings_ms["total"] = (time.perf_counter() - t0) * 1000
                out[name] = r
                continue
            try:
                out[name] = self.localize(image, camera)
            except PramError as e:
                raise PramError(f"query {name}: {e}") from None
        n_ok = sum(r.success for r in out.values())
        logger.info("localized %d of %d queries", n_ok, len(out))
        return out


def _work_config(work: Path) -> PramConfig:
    p = work / "datasets.json"
    if p.is_file():
        from ..io_utils import read_json
        try:
            d = read_json(p).get("config") or {}
            return PramConfig.from_dict(d)
        except (ValueError, TypeError, AttributeError) as e:
            logger.warning("ignoring the configuration in %s (%s)", p, e)
    return PramConfig()
