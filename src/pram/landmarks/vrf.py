"""Virtual reference frames (paper Sec. 3.2): per landmark, the reference image that observes the most
of its points. A VRF keeps only that image's intrinsics and pose."""
from __future__ import annotations

import numpy as np


def landmark_image_counts(labels: np.ndarray, obs_point: np.ndarray, obs_image: np.ndarray, num_landmarks: int,
                          num_images: int) -> np.ndarray:
    """(L, I) number of points of landmark l observed by image i (each point counted once per image)."""
    key = np.unique(obs_point.astype(np.int64) * num_images + obs_image)  # one entry per (point, image)
    pts, imgs = key // num_images, key % num_images
    return np.bincount(labels[pts] * num_images + imgs, minlength=num_landmarks * num_images).reshape(
        num_landmarks, num_images)


def image_order(counts: np.ndarray) -> list[np.ndarray]:
    """Per landmark, the images observing it by decreasing count (ties: lower index first)."""
    out = []
    for row in counts:
        idx = np.nonzero(row)[0]
        out.append(idx[np.argsort(-row[idx], kind="stable")])
    return out


def select_vrfs(counts: np.ndarray) -> np.ndarray:
    """(L,) index of the VRF image of each landmark (-1 for a landmark no image observes)."""
    vrf = np.argmax(counts, axis=1)
    vrf[counts.max(axis=1) == 0] = -1
    return vrf


def vrf_coverage(labels: np.ndarray, counts: np.ndarray, vrf: np.ndarray) -> np.ndarray:
    """(L,) share of each landmark's points that its VRF observes."""
    sizes = np.bincount(labels, minlength=len(counts))
    seen = np.where(vrf >= 0, counts[np.arange(len(counts)), np.maximum(vrf, 0)], 0)
    return seen / np.maximum(sizes, 1)
