"""Small synthetic datasets for tests."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from pram.datasets.layout import write_dataset
from pram.geometry import Camera, Pose


def look_at_rt(center, target, up=(0, 0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """World->camera (R, t) of an upright camera (OpenCV axes) at center looking at target (z up)."""
    center = np.asarray(center, float)
    z = np.asarray(target, float) - center
    z = z / np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ center


def look_at(center, target, up=(0, 0, 1.0)) -> Pose:
    return Pose(*look_at_rt(center, target, up))


def tiny_dataset(root: Path, n_map: int = 4, n_query: int = 2, size=(64, 48), seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    cam = Camera("PINHOLE", size[0], size[1], np.array([50.0, 50.0, size[0] / 2, size[1] / 2]))
    names = [f"img{i:03d}.png" for i in range(n_map + n_query)]
    poses, cams = {}, {}
    for i, n in enumerate(names):
        c = np.array([np.cos(i * 0.3), np.sin(i * 0.3), 0.0]) * 3
        poses[n] = look_at(c, np.zeros(3))
        cams[n] = cam
        img = (rng.random((size[1], size[0], 3)) * 255).astype(np.uint8)
        (root / "images").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(root / "images" / n), img)
    write_dataset(root, cams, poses, names[:n_map], names[n_map:])
    return root
