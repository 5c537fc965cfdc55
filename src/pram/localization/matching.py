"""Landmark-wise 2D-3D matching (paper Sec. 3.4).

A landmark's 3D points are projected into its virtual reference frame (VRF: intrinsics + pose of the
reference image that saw most of them). The projections, with the points' stored descriptors, form a
synthetic feature set that the 2D-2D matcher (LighterGlue for XFeat, LightGlue for ALIKED, mutual NN
for SIFT) matches against the query keypoints predicted as that landmark. A match to VRF keypoint j is
a 2D-3D match to the 3D point `view.point_ids[j]`.

Maps whose descriptors do not have the extractor's dimension (the descriptor-size ablation):
- truncated (0 < D_map < D_query): the learned matchers need their full input dimension, so matching
  is mutual nearest neighbours (cosine, ratio test) on the first D_map dimensions of both sides (the
  map keeps the first dimensions);
- none (D_map = 0): a learned matcher gets all-zero descriptors on both sides, i.e. it matches on
  keypoint positions only (the paper's "0-d" row, which it reports as failing most queries); the
  nearest-neighbour matcher has nothing to compare and is refused.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from .. import PramError
from ..features.base import Features, Matcher, Matches, empty_matches
from ..features.sift import mutual_nn
from ..geometry import in_image, project_points, qvec_to_rotmat
from ..quantization import descriptor_rows

logger = logging.getLogger("pram")


@dataclass
class LandmarkView:
    """The 3D points of one landmark as seen from its VRF."""
    label: int
    point_ids: np.ndarray  # (K,) indices into the map's points, one per VRF keypoint
    keypoints: np.ndarray  # (K, 2) the points projected into the VRF (OpenCV pixels)
    image_size: tuple[int, int]  # the VRF's (width, height)
    map_descriptors: Any  # the map's (P, D_map) descriptors (quantization.descriptor_rows)

    def __len__(self) -> int:
        return len(self.point_ids)

    @property
    def descriptors(self) -> np.ndarray:
        """The points' descriptors (K, D_map) float32, gathered when asked for (held once per map, not
        once per view)."""
        return np.asarray(self.map_descriptors[self.point_ids], np.float32)

    @property
    def features(self) -> Features:
        """The synthetic feature set: the projections with the points' descriptors."""
        return Features(self.keypoints, np.ones(len(self.point_ids), np.float32), self.descriptors, self.image_size)


def landmark_view(m, label: int, descriptors=None) -> LandmarkView:
    """Project the VRF points of landmark `label` into its VRF; points behind it or outside its image
    are dropped (they, and the points the pruning took out of the VRF, still take part in the
    refinement, which projects with the query pose). descriptors: the map's as descriptor_rows gives
    them (made here when None)."""
    i = label - 1
    cam = m.vrf_camera(label)
    R, t = qvec_to_rotmat(m.vrf_qvec[i]), np.asarray(m.vrf_tvec[i], np.float64)
    ids = m.vrf_points(label)
    uv, z = project_points(m.xyz[ids], R, t, cam)
    keep = (z > 0) & in_image(uv, int(cam.width), int(cam.height))
    ids = ids[keep]
    if len(ids) < len(keep):
        logger.debug("landmark %d: %d of %d points outside its VRF", label, len(keep) - len(ids), len(keep))
    rows = descriptor_rows(m.descriptors, len(m.xyz)) if descriptors is None else descriptors
    return LandmarkView(label, ids, uv[keep].astype(np.float32), (int(cam.width), int(cam.height)), rows)


def landmark_views(m, descriptors=None) -> dict[int, LandmarkView]:
    rows = descriptor_rows(m.descriptors, len(m.xyz)) if descriptors is None else descriptors
    return {label: landmark_view(m, label, rows) for label in range(1, m.num_landmarks + 1)}


class LandmarkMatcher:
    """Matches query keypoints against a LandmarkView, choosing the strategy from the descriptor
    dimensions (see the module doc)."""

    def __init__(self, matcher: Matcher, map_dim: int, query_dim: int, ratio_test: float = 0.9):
        self.matcher = matcher
        self.map_dim = int(map_dim)
        self.query_dim = int(query_dim)
        self.ratio_test = ratio_test
        if self.map_dim > self.query_dim:
            raise PramError(f"map descriptors are {self.map_dim}-d but the features give {self.query_dim}-d: "
                            "the map was built with other features")
        if self.map_dim == self.query_dim:
            self.mode = "matcher"
        elif self.map_dim > 0:
            self.mode = "nn"
        elif getattr(matcher, "learned", False):
            self.mode = "positions"
        else:
            raise PramError("the map stores no descriptors (descriptor_dim 0): position-only matching needs a "
                            f"learned matcher (lighterglue / lightglue), not {getattr(matcher, 'name', matcher)!r}")
        if self.mode != "matcher":
            logger.info("landmark matching: %s (map descriptors %d-d, query %d-d)", self.mode, self.map_dim,
                        self.query_dim)

    def match_nearest(self, query: Features, view: LandmarkView) -> Matches:
        """Mutual nearest neighbours (cosine, ratio test) on the descriptor dimensions both sides share:
        no learned matcher, a fraction of its time (LocalizerConfig.match_nn_first)."""
        if len(query) == 0 or len(view) == 0:
            return empty_matches()
        dim = self.map_dim
        d0 = torch.nn.functional.normalize(torch.from_numpy(
            np.ascontiguousarray(query.descriptors[:, :dim], np.float32)), dim=1)
        d1 = torch.nn.functional.normalize(torch.from_numpy(
            np.ascontiguousarray(view.descriptors)), dim=1)
        idx, scores = mutual_nn(d0, d1, ratio=self.ratio_test, mutual=True)
        return Matches(idx, scores)

    def match(self, query: Features, view: LandmarkView) -> Matches:
        """Matches (index into `query`, index into the view's keypoints)."""
        if len(query) == 0 or len(view) == 0:
            return empty_matches()
        if self.mode == "matcher":
            return self.matcher.match(query, view.features)
        if self.mode == "positions":
            z0 = np.zeros((len(query), self.query_dim), np.float32)
            z1 = np.zeros((len(view), self.query_dim), np.float32)
            return self.matcher.match(Features(query.keypoints, query.scores, z0, query.image_size),
                                      Features(view.keypoints, np.ones(len(view), np.float32), z1,
                                               view.image_size))
        return self.match_nearest(query, view)
