"""SIFT (OpenCV, RootSIFT-normalised) and mutual nearest neighbours with Lowe's ratio test."""
from __future__ import annotations

import cv2
import numpy as np
import torch

from .base import (
    Extractor, Features, Matcher, Matches, default_device, empty_matches, float_tensor, resize_for_extraction,
)


class SiftExtractor(Extractor):
    name = "sift"
    descriptor_dim = 128

    def __init__(self, max_keypoints: int = 2048, detection_threshold: float | None = None,
                 resize_max: int | None = 1024, device: torch.device | None = None):
        self.max_keypoints = max_keypoints
        self.resize_max = resize_max
        self.sift = cv2.SIFT_create(nfeatures=max_keypoints,
                                    contrastThreshold=0.04 if detection_threshold is None else detection_threshold)

    def extract(self, image: np.ndarray) -> Features:
        h, w = image.shape[:2]
        img, scale = resize_for_extraction(image, self.resize_max)
        gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        kps, desc = self.sift.detectAndCompute(gray, None)
        if desc is None or not kps:
            return Features(np.zeros((0, 2), np.float32), np.zeros(0, np.float32),
                            np.zeros((0, 128), np.float32), (w, h))
        pts = np.array([k.pt for k in kps], np.float32)
        resp = np.array([k.response for k in kps], np.float32)
        # OpenCV keeps several orientations of one point beyond nfeatures: keep the strongest ones
        order = np.argsort(-resp, kind="stable")[: self.keypoint_budget(w, h)]
        desc = desc[order].astype(np.float32)
        desc /= np.maximum(desc.sum(1, keepdims=True), 1e-8)  # RootSIFT
        desc = np.sqrt(desc)
        pts = pts[order]
        if scale != 1.0:
            pts = (pts + 0.5) * scale - 0.5
        return Features(pts.astype(np.float32), resp[order], desc.astype(np.float32), (w, h))


def mutual_nn(d0: torch.Tensor, d1: torch.Tensor, ratio: float | None = 0.8, mutual: bool = True,
              min_sim: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Nearest neighbours of L2-normalised descriptors by cosine similarity."""
    sim = d0 @ d1.T
    k = 2 if ratio and sim.shape[1] > 1 else 1
    top, idx = sim.topk(k, dim=1)
    i0 = torch.arange(sim.shape[0], device=sim.device)
    keep = torch.ones(sim.shape[0], dtype=torch.bool, device=sim.device)
    if k == 2:
        dist = torch.sqrt(torch.clamp(2 - 2 * top, min=0))
        keep &= dist[:, 0] <= ratio * dist[:, 1]
    if mutual:
        back = sim.argmax(0)
        keep &= back[idx[:, 0]] == i0
    if min_sim is not None:
        keep &= top[:, 0] >= min_sim
    m = torch.stack([i0[keep], idx[keep, 0]], 1).cpu().numpy().astype(np.int64)
    return m, top[keep, 0].cpu().numpy().astype(np.float32)


class NearestNeighborMatcher(Matcher):
    name = "nn"

    @classmethod
    def from_config(cls, cfg, features: str, device=None) -> "NearestNeighborMatcher":
        return cls(ratio_test=cfg.ratio_test, mutual=cfg.mutual, device=device)

    def __init__(self, ratio_test: float = 0.8, mutual: bool = True, device: torch.device | None = None):
        self.ratio = ratio_test
        self.mutual = mutual
        self.device = device or default_device()

    @torch.inference_mode()
    def match(self, f0: Features, f1: Features) -> Matches:
        if len(f0) == 0 or len(f1) == 0:
            return empty_matches()
        d0 = torch.nn.functional.normalize(float_tensor(f0.descriptors, self.device), dim=1)
        d1 = torch.nn.functional.normalize(float_tensor(f1.descriptors, self.device), dim=1)
        idx, scores = mutual_nn(d0, d1, self.ratio, self.mutual)
        return Matches(idx, scores)
