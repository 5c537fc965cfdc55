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
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from .. import PramError
from ..config import LocalizerConfig, PramConfig
from ..features.base import Features
from ..geometry import Camera, Pose
from ..quantization import descriptor_rows
from ..work import WorkDir
from .base import BaseLocalizer, CandidateAttempt, LocalizationResult, pose_confidence
from .matching import LandmarkMatcher, landmark_views
from .pose import BACKENDS, PoseEstimate, estimate_pose
from .refine import (Refinement, covisible_landmarks, match_by_projection, query_unit_rows, refine_with_covisible,
                     refine_with_matcher, unit_rows)

logger = logging.getLogger("pram")


# what a verified and refined candidate sets in a LocalizationResult (Localizer.check_alternative
# copies these from the alternative it keeps), and what belongs to the query whichever candidate wins;
# tests/test_localization.py checks that the two split LocalizationResult's fields
_POSE_FIELDS = ("success", "R", "t", "num_inliers", "num_matches", "landmark", "scene", "initial_inliers",
                "refined", "initial_pose", "matches", "inliers", "confidence", "verification_matches",
                "verification_inliers", "verified_by_covisible", "verified_by_nearest", "refine_passes_run")
_QUERY_FIELDS = ("reason", "timings_ms", "num_keypoints", "num_kept_keypoints", "candidates", "candidates_tried",
                 "features", "labels", "label_confidence", "attempts", "name", "mode", "frame_index", "note",
                 "relocalization")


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


def quantized_int8(model):
    """The model with its linear layers in int8 (dynamic quantization); unchanged off the CPU, where
    torch has no such kernels."""
    import warnings

    import torch
    if next(model.parameters()).device.type != "cpu":
        logger.info("recognition_int8: the recognizer is not on the CPU, kept in float")
        return model
    with warnings.catch_warnings():  # torch.ao.quantization announces its move to torchao
        warnings.simplefilter("ignore")
        return torch.ao.quantization.quantize_dynamic(model, {torch.nn.Linear}, dtype=torch.qint8)


@dataclass
class Verified:
    """The first candidate whose landmark-wise matches gave a pose with >= lambda_i inliers."""
    label: int
    pose: PoseEstimate
    matches: np.ndarray  # (M, 2) query keypoint index, map point index


class Localizer(BaseLocalizer):
    """Loads once, localizes many: map + recognizer + extractor + matcher. Thread-safe: one Localizer
    can serve several threads (nothing is written during a query). Besides Algorithm 1 (`localize`,
    `localize_features`) it offers the map and the matching steps Algorithm 1 is made of, on which
    the tracker and the benchmarks build (`covisible_with`, `landmark_points`, `point_landmarks`,
    `landmark_keypoints`, `match_landmark`, `pose_from_matches`, `unit_descriptors`,
    `match_by_projection`, `refine_by_projection`)."""

    def __init__(self, map, recognizer, extractor, matcher, cfg: LocalizerConfig | None = None):
        self.map = map
        self.recognizer = recognizer
        self.extractor = extractor
        self.matcher = matcher
        self.cfg = cfg or LocalizerConfig()
        if self.cfg.pose_backend not in BACKENDS:
            raise PramError(f"unknown pose backend {self.cfg.pose_backend!r}; choose from {', '.join(BACKENDS)}")
        n = getattr(recognizer, "num_classes", None)
        if isinstance(n, int) and n != map.num_landmarks + 1:
            raise PramError(f"the recognizer predicts {n - 1} landmarks but the map has {map.num_landmarks}")
        L = map.num_landmarks
        # (P, D) float32 rows on demand: a map loaded with lazy_descriptors keeps only its codes, and no
        # decoded or unit copy of every point is held; the rows a query needs are gathered per call
        self.point_descriptors = descriptor_rows(map.descriptors, map.num_points)
        self.views = landmark_views(map, self.point_descriptors)
        self.point_ids = {lab: map.landmark_points(lab) for lab in range(1, L + 1)}
        self.covisible = {lab: covisible_landmarks(map.covisibility, lab) for lab in range(1, L + 1)}
        self.xyz = np.asarray(map.xyz, np.float64)
        self.point_landmark = np.asarray(map.point_landmark, np.int64)
        # landmarks a map update left without points (their labels are never reused): never candidates
        self.retired = np.nonzero(np.bincount(self.point_landmark, minlength=L + 1)[1:] == 0)[0] + 1
        self._matchers: dict[int, LandmarkMatcher] = {}
        if extractor is not None:  # refuse an impossible descriptor setup before the first query
            self.landmark_matcher(int(extractor.descriptor_dim))

    @classmethod
    def from_work(cls, work: WorkDir | Path | str, cfg: PramConfig | None = None, device=None) -> "Localizer":
        """WORK/map.h5 + WORK/recognizer.pt + the map's feature models. cfg None: the configuration the
        WORK folder was built with (datasets.json), else the defaults."""
        from ..features import get_extractor, get_matcher
        from ..mapfile import load_map
        from ..recognition.model import load_recognizer
        work = WorkDir.of(work)
        m = load_map(work.map, lazy_descriptors=True)
        if cfg is None:
            cfg = work.config()
        fcfg = dataclasses.replace(cfg.features, name=m.feature_name)
        recognizer = load_recognizer(work.recognizer, m.recognizer_key, device=device)
        if cfg.localizer.recognition_int8:
            recognizer = quantized_int8(recognizer)
        extractor = get_extractor(fcfg, device=device)
        mcfg = cfg.matcher
        if cfg.localizer.match_min_score is not None:
            mcfg = dataclasses.replace(mcfg, min_score=cfg.localizer.match_min_score)
        matcher = get_matcher(m.feature_name, mcfg, device=device)
        return cls(m, recognizer, extractor, matcher, cfg.localizer)

    def landmark_matcher(self, query_dim: int) -> LandmarkMatcher:
        # built at the first query of each descriptor size; dict assignment is atomic, and two threads
        # racing here build equal matchers
        if query_dim not in self._matchers:
            self._matchers[query_dim] = LandmarkMatcher(self.matcher, self.map.descriptor_dim, query_dim,
                                                        self.cfg.nn_ratio_test)
        return self._matchers[query_dim]

    # The map and the matching steps, for the tracker and the benchmarks as for Algorithm 1 ----------
    def covisible_with(self, label: int) -> np.ndarray:
        """The landmarks co-visible with `label`, itself included, sorted (an unknown label: itself)."""
        return self.covisible.get(label, np.array([label], np.int64))

    def landmark_points(self, labels: Iterable[int]) -> np.ndarray:
        """The map point indices of these landmarks, landmark after landmark (unknown labels skipped)."""
        ids = [self.point_ids[lab] for lab in labels if lab in self.point_ids]
        return np.concatenate(ids) if ids else np.zeros(0, np.int64)

    def point_landmarks(self, point_ids: np.ndarray) -> np.ndarray:
        """The landmark of each of these map points."""
        return self.point_landmark[np.asarray(point_ids, np.int64)]

    def landmark_keypoints(self, labels: np.ndarray, label: int) -> np.ndarray:
        """The query keypoints Algorithm 1 matches with landmark `label`'s VRF, from the per-keypoint
        labels of the outlier removal (LocalizationResult.labels, 0 = rejected): those of the landmark,
        or with LocalizerConfig.match_covisible_keypoints those of it and its co-visible landmarks."""
        members = self.covisible_with(label) if self.cfg.match_covisible_keypoints else np.array([label])
        return np.nonzero(np.isin(labels, members))[0]

    def match_landmark(self, query: Features, label: int, keypoints: np.ndarray, nearest: bool = False) -> np.ndarray:
        """Landmark-wise matching: the query keypoints `keypoints` (indices) against landmark `label`'s
        VRF by the map's matcher (nearest: by mutual nearest neighbours). (M, 2) rows of query keypoint
        index, map point index."""
        matcher = self.landmark_matcher(query.descriptors.shape[1])
        view = self.views[label]
        sub = query.subset(keypoints)
        m = matcher.match_nearest(sub, view) if nearest else matcher.match(sub, view)
        return np.stack([keypoints[m.indices[:, 0]], view.point_ids[m.indices[:, 1]]], 1).astype(np.int64)

    def pose_from_matches(self, points2d: np.ndarray, point_ids: np.ndarray, camera: Camera) -> PoseEstimate | None:
        """RANSAC + refinement pose from query keypoint positions (OpenCV pixels) matched to these map
        points, with the localizer's RANSAC settings and pose backend; None without a pose."""
        cfg = self.cfg
        return estimate_pose(points2d, self.xyz[point_ids], camera, cfg.ransac, cfg.min_matches, cfg.pose_backend)

    def unit_descriptors(self, descriptors: np.ndarray) -> np.ndarray:
        """Query descriptors as the matching by projection takes them: cut to the map's descriptor
        dimension and scaled to unit rows (once per query, for every round)."""
        return query_unit_rows(descriptors, self.point_descriptors)

    def unit_point_descriptors(self, point_ids: np.ndarray) -> np.ndarray:
        """The descriptors of these map points as unit rows (float32)."""
        return unit_rows(self.point_descriptors[np.asarray(point_ids, np.int64)])

    def match_by_projection(self, keypoints: np.ndarray, descriptors: np.ndarray, point_ids: np.ndarray,
                            pose: PoseEstimate, camera: Camera, radius: float, min_sim: float,
                            unit: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Mutual-best matches between the query keypoints (descriptors from unit_descriptors) and these
        map points projected with `pose`, within `radius` pixels and of cosine similarity >= min_sim.
        Returns (keypoint indices, indices into point_ids). unit: unit_point_descriptors(point_ids), when
        the caller keeps them."""
        unit = self.unit_point_descriptors(point_ids) if unit is None else unit
        return match_by_projection(keypoints, descriptors, self.xyz[point_ids], unit, pose.R, pose.t, camera, radius,
                                   min_sim, normalized=True)

    def refine_by_projection(self, keypoints: np.ndarray, descriptors: np.ndarray, point_ids: np.ndarray,
                             start: PoseEstimate, camera: Camera, radius: float | Sequence[float] | None = None,
                             passes: int = 1, min_sim: float | None = None, shortcuts: bool = False,
                             unit: np.ndarray | None = None) -> Refinement:
        """Step 6's matching by projection and pose re-estimation (refine.refine_with_covisible) of the
        query keypoints (descriptors from unit_descriptors) against these map points, from `start`:
        one round per radius (None: LocalizerConfig.refine_radius_px), `passes` passes, descriptor
        test min_sim (None: LocalizerConfig.refine_descriptor_min_sim). shortcuts: with Algorithm 1's
        refine_wide_round_max_points and refine_again_shift_px (else every round takes every point and
        every pass may run, as the tracker's rounds do). The Refinement's keypoint_ids index
        `keypoints`, its point_ids index `point_ids`. unit: unit_point_descriptors(point_ids), when the
        caller keeps them."""
        changes: dict = {} if shortcuts else {"refine_wide_round_max_points": 0, "refine_again_shift_px": 0.0}
        if min_sim is not None:
            changes["refine_descriptor_min_sim"] = min_sim
        cfg = dataclasses.replace(self.cfg, **changes)
        unit = self.unit_point_descriptors(point_ids) if unit is None else unit
        return refine_with_covisible(keypoints, descriptors, self.xyz[point_ids], unit, start, camera, cfg, radius,
                                     normalized=True, passes=passes)

    # Algorithm 1 ------------------------------------------------------------------------------
    def localize_into(self, query: Features, camera: Camera, res: LocalizationResult) -> str:
        """Algorithm 1 on a query with keypoints (BaseLocalizer.localize_features runs it): recognize,
        rank the candidate landmarks, verify them in turn, refine with the co-visible landmarks.
        Returns "" on success, else why the query failed."""
        t0 = time.perf_counter()
        prob = np.asarray(self.recognizer.predict(query.keypoints, query.descriptors, query.image_size,
                                                  max_tokens=self.cfg.recognition_max_keypoints))
        res.timings_ms["recognition"] = (time.perf_counter() - t0) * 1000
        if prob.shape != (len(query), self.map.num_landmarks + 1):
            raise PramError(f"the recognizer returned probabilities of shape {prob.shape}, expected "
                            f"({len(query)}, {self.map.num_landmarks + 1}) for this map")
        cand, query_sets, min_kpts = self.rank(prob, res)
        if len(cand.kept) == 0:
            return "all keypoints rejected as outliers"
        if not res.candidates:
            return f"no landmark predicted for at least {min_kpts} keypoints"
        ok, best = self.verify_and_refine(query, camera, cand, query_sets, res)
        if ok:
            self.check_alternative(query, camera, cand, query_sets, res)
            return ""
        extra = (f" (best: landmark {best.label} with {best.pose.num_inliers} inliers < {self.cfg.min_inliers})"
                 if best is not None else "")
        return f"no landmark passed verification{extra}"

    def verify_and_refine(self, query: Features, camera: Camera, cand: Candidates,
                          query_sets: dict[int, np.ndarray], res: LocalizationResult
                          ) -> tuple[bool, Verified | None]:
        """Steps 5-6 on the candidates of `cand`: the first that verifies, refined, else the second
        chance of the best failed one. Returns (localized, the best failed candidate or None)."""
        verified, best = self.verify(query, camera, cand, query_sets, res)
        if verified is not None:
            return self.refine(query, camera, cand, verified, res), best
        return best is not None and self.second_chance(query, camera, cand, best, res), best

    def check_alternative(self, query: Features, camera: Camera, cand: Candidates,
                          query_sets: dict[int, np.ndarray], res: LocalizationResult) -> None:
        """LocalizerConfig.check_alternative: the candidates after the verified one that are not
        co-visible with it are verified and refined as well, as one more run of steps 5-6; the pose with
        more inliers after the refinement is kept. Identical rooms give the same landmark-wise matches,
        but only the right room's pose is confirmed by the points around it."""
        if not self.cfg.check_alternative or res.landmark is None:
            return
        near = set(int(v) for v in self.covisible_with(res.landmark))
        after = [i for i, c in enumerate(cand.ranked) if c[0] == res.landmark]
        rest = [c for c in cand.ranked[(after[0] + 1 if after else 0):] if c[0] not in near]
        if not rest:
            return
        alt = LocalizationResult(False, timings_ms=res.timings_ms)
        ok, _ = self.verify_and_refine(query, camera, Candidates(cand.kept, cand.labels, cand.confidence, rest),
                                       query_sets, alt)
        res.attempts.extend(alt.attempts)
        res.candidates_tried += alt.candidates_tried
        logger.debug("alternative to landmark %d (%d inliers): %s", res.landmark, res.num_inliers,
                     f"landmark {alt.landmark} with {alt.num_inliers}" if ok else "none")
        if ok and alt.num_inliers > res.num_inliers:
            for name in _POSE_FIELDS:
                setattr(res, name, getattr(alt, name))

    def second_chance(self, query: Features, camera: Camera, cand: Candidates, best: Verified,
                      res: LocalizationResult) -> bool:
        """When no candidate reaches lambda_i inliers on its own, the best one (with at least
        covisible_verification_ratio x lambda_i) is checked against its co-visible landmarks instead:
        its pose is refined with their points and accepted when the refined pose has >= lambda_i
        inliers. A compact landmark seen from far rarely has lambda_i matches, but a right pose is
        confirmed by the points around it, a wrong one is not."""
        cfg = self.cfg
        if (cfg.covisible_verification_ratio <= 0 or not cfg.refine
                or best.pose.num_inliers < cfg.covisible_verification_ratio * cfg.min_inliers):
            return False
        ok = self.refine(query, camera, cand, best, res, require_inliers=cfg.min_inliers)
        if ok:
            res.verification_matches, res.verification_inliers = best.matches, best.pose.inliers
            res.verified_by_covisible = True
        return ok

    def rank(self, prob: np.ndarray, res: LocalizationResult
             ) -> tuple[Candidates, dict[int, np.ndarray], int]:
        """Steps 3-4: outlier removal and the ranked candidates. Returns the candidates, the query
        keypoints each candidate is matched with, and the keypoint count a candidate needs."""
        cfg = self.cfg
        t_rank = time.perf_counter()
        if len(self.retired):  # their recognizer classes are masked
            prob = np.array(prob, np.float32)
            prob[:, self.retired] = 0.0
        min_kpts = cfg.min_candidate_keypoints if cfg.min_candidate_keypoints is not None else cfg.min_inliers
        min_kpts = max(min_kpts, cfg.min_matches, 1)
        # with widened matching the candidate's own count is not the one that limits it
        cand = rank_landmarks(prob, cfg.outlier_threshold,
                              cfg.num_candidates if not cfg.match_covisible_keypoints else self.map.num_landmarks,
                              1 if cfg.match_covisible_keypoints else min_kpts)
        res.num_kept_keypoints = len(cand.kept)
        res.labels = np.zeros(len(prob), np.int64)
        res.label_confidence = np.zeros(len(prob), np.float32)
        res.labels[cand.kept] = cand.labels
        res.label_confidence[cand.kept] = cand.confidence
        query_sets = {lab: self.landmark_keypoints(res.labels, lab) for lab, _, _ in cand.ranked}
        if cfg.match_covisible_keypoints:
            cand.ranked = [c for c in cand.ranked if len(query_sets[c[0]]) >= min_kpts][: cfg.num_candidates]
        res.candidates = [c[0] for c in cand.ranked]
        res.timings_ms["ranking"] = (time.perf_counter() - t_rank) * 1000
        return cand, query_sets, min_kpts

    def verify(self, query: Features, camera: Camera, cand: Candidates, query_sets: dict[int, np.ndarray],
               res: LocalizationResult) -> tuple[Verified | None, Verified | None]:
        """Step 5, progressive verification: the first candidate whose landmark-wise matches give a pose
        with >= lambda_i inliers. Returns (it or None, the failed candidate with most inliers or None)."""
        cfg, tm = self.cfg, res.timings_ms
        best: Verified | None = None
        # mutual nearest neighbours first: when they verify a landmark, its learned matching is saved
        nearest_first = cfg.match_nn_first and self.landmark_matcher(query.descriptors.shape[1]).mode == "matcher"
        for lab, conf, _ in cand.ranked:
            q_idx = query_sets[lab]
            attempt = CandidateAttempt(lab, conf, len(q_idx))
            res.attempts.append(attempt)
            res.candidates_tried += 1
            ways = ("nearest", "matcher") if nearest_first else ("matcher",)
            for way in ways:
                t0 = time.perf_counter()
                pairs = self.match_landmark(query, lab, q_idx, nearest=way == "nearest")
                tm["matching"] += (time.perf_counter() - t0) * 1000
                attempt.num_matches, attempt.num_inliers, attempt.matching = len(pairs), 0, way
                if len(pairs) < max(cfg.min_matches, 4):
                    continue
                t0 = time.perf_counter()
                est = self.pose_from_matches(query.keypoints[pairs[:, 0]], pairs[:, 1], camera)
                tm["pose"] += (time.perf_counter() - t0) * 1000
                attempt.num_inliers = est.num_inliers if est is not None else 0
                logger.debug("landmark %d (%s): %d keypoints, %d matches, %d inliers", lab, way, len(q_idx),
                             len(pairs), attempt.num_inliers)
                if est is None:
                    continue
                if est.num_inliers >= cfg.min_inliers:
                    res.verification_matches, res.verification_inliers = pairs, est.inliers
                    res.verified_by_nearest = way == "nearest"
                    return Verified(lab, est, pairs), best
                if way == "matcher" and (best is None or est.num_inliers > best.pose.num_inliers):
                    best = Verified(lab, est, pairs)
        return None, best

    def pooled_pose(self, query: Features, camera: Camera, cand: Candidates, verified: Verified) -> PoseEstimate:
        """The verified landmark's matches pooled with landmark-wise matches of the co-visible landmarks
        most predicted in the query (cfg.refine_pooled_landmarks of them); their pose when it has more
        inliers than the verified one, else the verified pose."""
        cfg = self.cfg
        others = [lab for lab in self.covisible_with(verified.label) if lab != verified.label]
        counts = np.bincount(cand.labels, minlength=self.map.num_landmarks + 1)
        others = sorted((lab for lab in others if counts[lab] >= cfg.min_matches), key=lambda lab: -counts[lab])
        pooled = [verified.matches]
        for lab in others[: cfg.refine_pooled_landmarks]:
            pooled.append(self.match_landmark(query, lab, cand.kept[cand.labels == lab]))
        if len(pooled) == 1:
            return verified.pose
        pairs = np.unique(np.concatenate(pooled), axis=0)
        est = self.pose_from_matches(query.keypoints[pairs[:, 0]], pairs[:, 1], camera)
        return est if est is not None and est.num_inliers > verified.pose.num_inliers else verified.pose

    def refine(self, query: Features, camera: Camera, cand: Candidates, verified: Verified,
               res: LocalizationResult, require_inliers: int | None = None) -> bool:
        """Step 6: the points of the landmarks co-visible with the verified one, matched by projection
        with its pose; the refined pose replaces the initial one when it has at least as many inliers.
        require_inliers: accept only a refined pose with that many inliers (else leave `res` failed and
        return False)."""
        cfg = self.cfg
        est = verified.pose
        final, final_matches = est, verified.matches
        if cfg.refine:
            t0 = time.perf_counter()
            start = self.pooled_pose(query, camera, cand, verified) if cfg.refine_pooled_landmarks > 0 else est
            ref_kp = np.arange(len(query)) if cfg.refine_all_keypoints else cand.kept
            pts = self.landmark_points(self.covisible_with(verified.label))
            if cfg.refine_with_matcher and self.landmark_matcher(query.descriptors.shape[1]).mode == "matcher":
                ref = refine_with_matcher(query, ref_kp, self.xyz[pts], self.point_descriptors[pts], start, camera,
                                          self.matcher, cfg)
                kp_ids = ref.keypoint_ids
            else:
                ref = self.refine_by_projection(query.keypoints[ref_kp], self.unit_descriptors(query.descriptors[ref_kp]),
                                                pts, start, camera, passes=cfg.refine_passes, shortcuts=True)
                kp_ids = ref_kp[ref.keypoint_ids]
            res.timings_ms["refinement"] += (time.perf_counter() - t0) * 1000
            res.refine_passes_run = ref.passes
            if ref.pose is not None and ref.pose.num_inliers >= est.num_inliers:
                final = ref.pose
                final_matches = np.stack([kp_ids, pts[ref.point_ids]], 1).astype(np.int64)
        if require_inliers is not None and (final is est or final.num_inliers < require_inliers):
            return False
        res.refined = final is not est
        res.initial_inliers = est.num_inliers
        res.initial_pose = Pose(est.R, est.t)
        lab = verified.label
        res.success = True
        res.R, res.t = final.R, final.t
        res.num_inliers, res.num_matches = final.num_inliers, len(final_matches)
        res.matches, res.inliers = final_matches, final.inliers
        res.confidence = pose_confidence(res.num_inliers, res.num_matches, cfg.min_inliers)
        res.landmark = int(lab)
        scene_idx = int(self.map.landmark_scene[lab - 1])
        res.scene = self.map.scene_names[scene_idx] if 0 <= scene_idx < len(self.map.scene_names) else None
        return True
