"""The hierarchical method (HM, the approach of hloc) on pram's reference map and features.

Per query: extract local features; retrieve the top k reference images by global descriptor (VLAD,
pram.retrieval) over every scene of the map; match the query against each retrieved image with
the same matcher PRAM uses; lift each match whose reference keypoint has a 3D point to a 2D-3D match;
P3P LO-RANSAC (12 px) then non-linear refinement on the inliers (pycolmap's estimate_absolute_pose +
refine_absolute_pose, i.e. estimate_and_refine_absolute_pose split in two so each half is timed).

Lifting: a query keypoint matched to several reference keypoints may reach several 3D points; it keeps
the one with the highest summed match score (ties: most retrieved), so RANSAC sees one 3D point per
query keypoint. 3D points of different scenes live in different frames, so a multi-scene map gives one
pose attempt per scene present in the retrieved list, and the pose with most inliers wins.

The reference keypoints, descriptors and 3D points are held in memory (the map is loaded once, as PRAM's
map.h5 is), so the matching time is the matcher's, not disk reads.
"""
from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import h5py
import numpy as np
import pycolmap

from .. import PramError
from ..config import BaselineConfig, PramConfig
from ..features.base import Extractor, Features, Matcher
from ..features.io import read_features_group
from ..geometry import Camera
from ..localization.base import BaseLocalizer, LocalizationResult, pose_confidence, zero_timings
from ..localization.pose import PoseEstimate, _as_pycolmap_camera, ransac_options
from ..retrieval import RetrievalIndex, load_or_build_index
from ..work import WorkDir

logger = logging.getLogger("pram")

# "recognition" carries the retrieval time too, so PRAM and HM share the METRICS timing schema
STAGES = ("features", "retrieval", "recognition", "matching", "pose", "refinement", "total")


@dataclass
class HierarchicalResult(LocalizationResult):
    """LocalizationResult of the hierarchical method (landmark / candidates unused)."""
    retrieved: list[str] = field(default_factory=list)  # top-k reference images, best first
    retrieval_scores: list[float] = field(default_factory=list)
    timings_ms: dict[str, float] = field(default_factory=lambda: zero_timings(STAGES))


@dataclass
class ReferenceImage:
    name: str
    scene: str
    features: Features
    point3D_ids: np.ndarray  # (N,) int64 per keypoint, -1 without a 3D point
    xyz: np.ndarray  # (N, 3) float64, NaN without a 3D point


@dataclass
class LiftedMatches:
    """2D-3D matches of one scene after the per-keypoint dedupe."""
    scene: str
    query_idx: np.ndarray  # (M,) query keypoint indices
    point3D_ids: np.ndarray  # (M,)
    xyz: np.ndarray  # (M, 3)
    votes: np.ndarray  # (M,) summed match score
    num_raw: int  # 2D-3D correspondences before the dedupe


def reference_images(models: dict[str, pycolmap.Reconstruction], features_path: Path | str
                     ) -> dict[str, ReferenceImage]:
    """Every registered image of the scene models with its features and per-keypoint 3D points."""
    out: dict[str, ReferenceImage] = {}
    with h5py.File(features_path, "r") as f:
        for scene, rec in models.items():
            points = {pid: p.xyz for pid, p in rec.points3D.items()}
            for image in rec.images.values():
                if image.name not in f:
                    raise PramError(f"no features for reference image {image.name} in {features_path}")
                feats = read_features_group(f[image.name])
                p2d = image.points2D
                if len(p2d) != len(feats):
                    raise PramError(f"{image.name}: the model has {len(p2d)} 2D points but features.h5 "
                                    f"{len(feats)} keypoints; rebuild the map")
                ids = np.full(len(feats), -1, np.int64)
                xyz = np.full((len(feats), 3), np.nan)
                for i, p in enumerate(p2d):
                    if p.has_point3D():
                        ids[i] = p.point3D_id
                        xyz[i] = points[p.point3D_id]
                out[image.name] = ReferenceImage(image.name, scene, feats, ids, xyz)
    if not out:
        raise PramError("the reference model has no registered images")
    return out


def lift_matches(matches: Iterable[tuple[ReferenceImage, np.ndarray, np.ndarray]]) -> dict[str, LiftedMatches]:
    """(reference image, (M, 2) query/reference indices, (M,) scores) per retrieved image -> the 2D-3D
    matches of each scene, one 3D point per query keypoint."""
    per_scene: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]] = {}
    for ref, idx, scores in matches:
        if len(idx) == 0:
            continue
        pid = ref.point3D_ids[idx[:, 1]]
        ok = pid >= 0
        if ok.any():
            per_scene.setdefault(ref.scene, []).append(
                (idx[ok, 0], pid[ok], ref.xyz[idx[ok, 1]], np.asarray(scores, np.float64)[ok]))
    out = {}
    for scene, parts in per_scene.items():
        q = np.concatenate([p[0] for p in parts])
        pid = np.concatenate([p[1] for p in parts])
        xyz = np.concatenate([p[2] for p in parts])
        sc = np.concatenate([p[3] for p in parts])
        pairs, first, inv = np.unique(np.stack([q, pid], 1), axis=0, return_index=True, return_inverse=True)
        inv = inv.reshape(-1)
        votes = np.bincount(inv, weights=sc, minlength=len(pairs))
        count = np.bincount(inv, minlength=len(pairs))
        # per query keypoint keep the pair with most votes: sort by (keypoint, -votes, -count)
        order = np.lexsort((-count, -votes, pairs[:, 0]))
        keep = order[np.r_[True, pairs[order[1:], 0] != pairs[order[:-1], 0]]]
        out[scene] = LiftedMatches(scene, pairs[keep, 0], pairs[keep, 1], xyz[first[keep]], votes[keep], len(q))
    return out


def estimate_and_refine(points2d: np.ndarray, points3d: np.ndarray, camera, cfg: BaselineConfig
                        ) -> tuple[PoseEstimate | None, float, float]:
    """LO-RANSAC pose then refinement on its inliers (points2d in OpenCV pixels).
    Returns (pose or None, RANSAC ms, refinement ms)."""
    uv = np.asarray(points2d, np.float64).reshape(-1, 2) + 0.5  # OpenCV -> COLMAP pixels
    p3 = np.asarray(points3d, np.float64).reshape(-1, 3)
    cam = _as_pycolmap_camera(camera)
    t0 = time.perf_counter()
    ret = pycolmap.estimate_absolute_pose(uv, p3, cam, ransac_options(cfg.ransac)) if len(uv) >= 4 else None
    t_pose = (time.perf_counter() - t0) * 1000
    if ret is None:
        return None, t_pose, 0.0
    pose = ret["cam_from_world"]
    mask = np.asarray(ret["inlier_mask"], bool).reshape(-1)
    t_ref = 0.0
    if cfg.refine and mask.sum() >= 4:
        t0 = time.perf_counter()
        ref = pycolmap.refine_absolute_pose(pose, uv, p3, mask, cam, pycolmap.AbsolutePoseRefinementOptions())
        t_ref = (time.perf_counter() - t0) * 1000
        if ref is not None:
            pose = ref["cam_from_world"]
    m = np.asarray(pose.matrix())
    return PoseEstimate(m[:, :3].copy(), m[:, 3].copy(), mask), t_pose, t_ref


class HierarchicalLocalizer(BaseLocalizer):
    """Retrieval index + reference images + extractor + matcher, loaded once."""

    stages = STAGES
    result_type = HierarchicalResult
    name = "hierarchical"

    def __init__(self, index: RetrievalIndex, references: dict[str, ReferenceImage], extractor: Extractor | None,
                 matcher: Matcher, cfg: BaselineConfig | None = None):
        self.index = index
        self.references = references
        self.extractor = extractor
        self.matcher = matcher
        self.cfg = cfg or BaselineConfig()
        missing = [n for n in index.names if n not in references]
        if missing:
            raise PramError(f"the retrieval index lists {len(missing)} images not in the reference model "
                            f"(e.g. {missing[0]}); delete WORK/retrieval.h5 to rebuild it")

    @classmethod
    def from_work(cls, work: WorkDir | Path | str, cfg: PramConfig | None = None, device=None,
                  index_path: Path | str | None = None) -> "HierarchicalLocalizer":
        """WORK/features.h5 + WORK/sfm (pram.mapping.build) and WORK/retrieval.h5 (built here when missing or
        out of date; index_path puts it elsewhere, e.g. for a read-only WORK). Queries are always
        extracted with the feature settings the WORK was built with; cfg gives the matcher and the
        BaselineConfig (None: the WORK's configuration and the default BaselineConfig)."""
        from ..features import get_extractor, get_matcher
        work = WorkDir.of(work)
        info = work.info()
        work_cfg = PramConfig.from_dict(info.config or {})
        if cfg is None:  # the baseline section saved with a map is only the defaults of that day
            cfg = dataclasses.replace(work_cfg, baseline=BaselineConfig())
        features_path = work.features
        if not features_path.is_file():
            raise PramError(f"{features_path} not found; run `pram map` first")
        models = work.load_scene_models()
        refs = reference_images(models, features_path)
        index = load_or_build_index(index_path or work.retrieval, features_path, list(refs), cfg.baseline)
        fcfg = dataclasses.replace(work_cfg.features if info.config else cfg.features, name=info.features)
        extractor = get_extractor(fcfg, device=device)
        matcher = get_matcher(info.features, cfg.matcher, device=device)
        if index.features and index.features != info.features:
            raise PramError(f"retrieval index built from {index.features} features, map from {info.features}")
        return cls(index, refs, extractor, matcher, cfg.baseline)

    # ------------------------------------------------------------------------------------------
    def map_bytes(self) -> dict[str, int]:
        """Everything HM stores: every reference keypoint (float32 x y) and its descriptor (float16, as
        hloc stores features with as_half), the vocabulary (float32) and global descriptors (float16),
        the 3D points (xyz float64) with their tracks ((image_id, point2D_idx) uint32 each)."""
        n_kp = sum(len(r.features) for r in self.references.values())
        dim = self.index.descriptor_dim
        obs = sum(int((r.point3D_ids >= 0).sum()) for r in self.references.values())
        pts = len({(r.scene, int(p)) for r in self.references.values() for p in r.point3D_ids[r.point3D_ids >= 0]})
        parts = {"keypoints": n_kp * 2 * 4, "local_descriptors": n_kp * dim * 2, **self.index.stored_bytes(),
                 "points3d": pts * 3 * 8, "tracks": obs * 2 * 4}
        parts["total"] = int(sum(parts.values()))
        parts.update({"num_keypoints": n_kp, "num_points3d": pts, "num_observations": obs,
                      "num_images": len(self.references), "descriptor_dim": dim})
        return parts

    def retrieve(self, query: Features, k: int | None = None) -> list[tuple[str, float]]:
        return self.index.query(query.descriptors, k or self.cfg.num_retrieved)

    def match(self, query: Features, names: Iterable[str]) -> list[tuple[ReferenceImage, np.ndarray, np.ndarray]]:
        """2D-2D matches of the query against each named reference image: (reference, (M, 2) indices
        query/reference, (M,) scores)."""
        out = []
        for n in names:
            ref = self.references[n]
            m = self.matcher.match(query, ref.features)
            out.append((ref, m.indices, m.scores))
        return out

    def localize_features(self, query: Features, camera: Camera, k: int | None = None,
                          matches: list | None = None) -> HierarchicalResult:
        """Retrieval, matching, lifting and pose from already extracted query features. `matches` (from
        an earlier call's `match` on the same query, best retrieved first) skips the retrieval and the
        matching: the first k of them are used (k-ablation without matching again)."""
        return super().localize_features(query, camera, k=k, matches=matches)

    def localize_into(self, query: Features, camera: Camera, res: HierarchicalResult, k: int | None = None,
                      matches: list | None = None) -> str:
        """The hierarchical method on a query with keypoints: fills `res`, returns "" on success, else
        why the query failed."""
        cfg = self.cfg
        k = int(k or cfg.num_retrieved)
        tm = res.timings_ms
        if matches is None:
            t0 = time.perf_counter()
            retrieved = self.retrieve(query, k)
            tm["retrieval"] = tm["recognition"] = (time.perf_counter() - t0) * 1000
            res.retrieved = [n for n, _ in retrieved]
            res.retrieval_scores = [s for _, s in retrieved]
            if not retrieved:
                return "retrieval found no reference image (empty global descriptor)"
            t0 = time.perf_counter()
            matches = self.match(query, res.retrieved)
            tm["matching"] = (time.perf_counter() - t0) * 1000
        else:
            matches = list(matches)[:k]
            res.retrieved = [m[0].name for m in matches]
        lifted = lift_matches(matches)
        if not lifted:
            return f"no 2D-3D matches with the {len(matches)} retrieved images"
        # scenes in the order of their best retrieved image
        scene_order = list(dict.fromkeys(m[0].scene for m in matches if m[0].scene in lifted))
        best: tuple[PoseEstimate, LiftedMatches] | None = None
        for scene in scene_order:
            lm = lifted[scene]
            if len(lm.query_idx) < max(cfg.min_matches, 4):
                continue
            est, t_pose, t_ref = estimate_and_refine(query.keypoints[lm.query_idx], lm.xyz, camera, cfg)
            tm["pose"] += t_pose
            tm["refinement"] += t_ref
            if est is not None and (best is None or est.num_inliers > best[0].num_inliers):
                best = (est, lm)
        if best is None:
            n = max(len(v.query_idx) for v in lifted.values())
            if n < max(cfg.min_matches, 4):
                return f"only {n} 2D-3D matches (< {max(cfg.min_matches, 4)})"
            return f"RANSAC found no pose from {n} 2D-3D matches"
        est, lm = best
        res.num_matches, res.num_inliers, res.initial_inliers = len(lm.query_idx), est.num_inliers, est.num_inliers
        res.scene = lm.scene
        if est.num_inliers < cfg.min_inliers:
            return f"only {est.num_inliers} inliers (< {cfg.min_inliers})"
        res.success, res.R, res.t, res.refined = True, est.R, est.t, bool(cfg.refine)
        res.matches = np.stack([lm.query_idx, lm.point3D_ids], 1).astype(np.int64)
        res.inliers = est.inliers
        res.confidence = pose_confidence(est.num_inliers, len(lm.query_idx), cfg.min_inliers or 64)  # 64: lambda_i indoor
        return ""
