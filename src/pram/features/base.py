"""The one small interface every local feature and matcher implements."""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class Features:
    """Keypoints of one image. Pixel coordinates with the centre of the top-left pixel at (0, 0)
    (OpenCV convention; +0.5 gives COLMAP's)."""
    keypoints: np.ndarray  # (N, 2) float32, x y
    scores: np.ndarray  # (N,) float32
    descriptors: np.ndarray  # (N, D) float32
    image_size: tuple[int, int]  # (width, height)

    def __len__(self) -> int:
        return len(self.keypoints)

    def subset(self, idx: np.ndarray) -> "Features":
        return Features(self.keypoints[idx], self.scores[idx], self.descriptors[idx], self.image_size)


@dataclass
class Matches:
    """Index pairs into two feature sets, with a confidence each."""
    indices: np.ndarray  # (M, 2) int64: (index in set 0, index in set 1)
    scores: np.ndarray  # (M,) float32

    def __len__(self) -> int:
        return len(self.indices)


def default_device() -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


class Extractor(ABC):
    name: str
    descriptor_dim: int
    max_keypoints: int = 4096
    keypoint_density: float | None = None
    min_keypoints: int = 1024

    def keypoint_budget(self, width: int, height: int) -> int:
        """How many keypoints to keep for an image of this size."""
        if not self.keypoint_density:
            return self.max_keypoints
        k = int(round(width * height * self.keypoint_density))
        return max(min(self.max_keypoints, k), min(self.min_keypoints, self.max_keypoints))

    @abstractmethod
    def extract(self, image: np.ndarray) -> Features:
        """image: HxWx3 uint8 RGB -> Features, keypoints sorted by decreasing score."""


class Matcher(ABC):
    name: str
    learned = False  # True: matches from positions too (LightGlue family), so descriptor-free maps work

    @classmethod
    def from_config(cls, cfg, features: str, device=None) -> "Matcher":
        """The matcher for a MatcherConfig, for features of the named extractor."""
        return cls(min_score=cfg.min_score, device=device)

    @abstractmethod
    def match(self, f0: Features, f1: Features) -> Matches:
        """Match two feature sets. Keypoint positions may be synthetic (projected 3D points)."""


def resize_for_extraction(image: np.ndarray, resize_max: int | None) -> tuple[np.ndarray, float]:
    """Downscale so the longest side is at most resize_max. Returns (image, scale of original / resized)."""
    import cv2
    h, w = image.shape[:2]
    if not resize_max or max(h, w) <= resize_max:
        return image, 1.0
    s = resize_max / max(h, w)
    img = cv2.resize(image, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
    return img, 1.0 / s


def inside_image(f: Features) -> np.ndarray:
    """Keypoints clamped into the image: learned matchers reject positions outside it, which synthetic
    keypoints (3D points projected into a virtual frame) can reach by a fraction of a pixel."""
    w, h = f.image_size
    return np.clip(f.keypoints, 0, [w - 1, h - 1]).astype(np.float32)


def float_tensor(a: np.ndarray, device: torch.device | str) -> torch.Tensor:
    """a as a float32 tensor on device; a read-only array (features fetched from Ray's object store) is
    copied, since torch cannot share memory it may not write."""
    if not a.flags.writeable:
        a = np.array(a)
    return torch.from_numpy(a).float().to(device)


def empty_features(dim: int, image_size: tuple[int, int]) -> Features:
    return Features(np.zeros((0, 2), np.float32), np.zeros(0, np.float32), np.zeros((0, dim), np.float32),
                    image_size)


def empty_matches() -> Matches:
    return Matches(np.zeros((0, 2), np.int64), np.zeros(0, np.float32))
