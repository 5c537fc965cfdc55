"""What the demo scene (scene.py) and the synthetic building (building.py) share: the fixed
model->world frame, the camera, textured quads, camera poses, sensor noise and PNG output.

Frames. Both are modelled in a "model frame" (metres, z up, floor at z = 0) and moved into the world
frame of the dataset by a fixed, deliberately non-trivial rigid transform (`ROOM_TO_WORLD_R`,
`ROOM_TO_WORLD_T`), so that the world's up direction (`WORLD_UP`, gravity is -WORLD_UP) is not a
coordinate axis. All poses are world->camera (x_cam = R x_world + t) with OpenCV camera axes (x right,
y down, z forward).

Intrinsics. PINHOLE, f = 500 px for a 640 px wide image (scaled with the width), principal point at the
image centre in COLMAP's pixel convention (cx = W / 2); the renderer works in OpenCV's (cx = (W - 1) / 2).
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .. import PramError
from ..geometry import Camera, Pose
from .render import Quad
from .texture import bake_lighting, make_texture


TEXELS_PER_METRE = 320.0  # 3.1 mm texels: about 1 px at 1.5 m for f = 500 px


def rotation(axis, angle_deg: float) -> np.ndarray:
    """The rotation matrix of angle_deg about axis (right-handed)."""
    r, _ = cv2.Rodrigues(np.asarray(axis, np.float64).reshape(3, 1) / np.linalg.norm(axis) * np.radians(angle_deg))
    return r


def _room_to_world_rotation() -> np.ndarray:
    # up = a direction 52-60 deg away from every world axis; the room is also turned about it
    up = np.array([0.5, -0.6, 0.62]) / np.linalg.norm([0.5, -0.6, 0.62])
    ez = np.array([0.0, 0.0, 1.0])
    tilt = rotation(np.cross(ez, up), np.degrees(np.arccos(up @ ez)))
    return rotation(up, 30.0) @ tilt


# model -> world: x_world = ROOM_TO_WORLD_R @ x_model + ROOM_TO_WORLD_T (fixed for every seed)
ROOM_TO_WORLD_R = _room_to_world_rotation()
ROOM_TO_WORLD_T = np.array([1.5, -2.0, 4.0])
WORLD_UP = ROOM_TO_WORLD_R @ np.array([0.0, 0.0, 1.0])


def demo_camera(width: int = 640, height: int = 480, focal: float | None = None) -> Camera:
    """PINHOLE camera in COLMAP's pixel convention (principal point at the image centre)."""
    f = 500.0 * width / 640.0 if focal is None else float(focal)
    return Camera("PINHOLE", int(width), int(height), np.array([f, f, width / 2.0, height / 2.0]))


def textured_quad(centre, normal, down, w: float, h: float, tex_rng: np.random.Generator, texel_m: float,
                  light: np.ndarray, name: str, hue: float | None = None, density: float = 90.0) -> Quad:
    """A quad of w x h metres centred at `centre`, visible from `normal`'s side, `down` its texture rows,
    with a procedural texture lit by a point light at `light` (all in one frame)."""
    normal, down = np.asarray(normal, float), np.asarray(down, float)
    u = np.cross(normal, down)
    origin = np.asarray(centre, float) - u * w / 2 - down * h / 2
    tw = max(8, int(round(w / texel_m / 8)) * 8)
    th = max(8, int(round(h / texel_m / 8)) * 8)
    tex = make_texture(tex_rng, tw, th, texel_m, density=density, hue=hue)
    q = Quad(origin, u, down, (w, h), tex, name=name)
    q.texture = bake_lighting(tex, q.texel_to_world, normal, light)
    return q


def moved_quad(q: Quad, R: np.ndarray, T: np.ndarray) -> Quad:
    """The quad moved by x -> R x + T (R a rotation: the texture is not mirrored)."""
    return Quad(R @ q.origin + T, R @ q.axis_u, R @ q.axis_v, q.size, q.texture, name=q.name,
                double_sided=q.double_sided)


def model_to_world(x: np.ndarray) -> np.ndarray:
    return np.asarray(x, np.float64) @ ROOM_TO_WORLD_R.T + ROOM_TO_WORLD_T


def look_pose(centre_model: np.ndarray, yaw_deg: float, pitch_deg: float, roll_deg: float) -> Pose:
    """World->camera pose of a camera at centre_model (model frame) with the given heading (0: +x, 90: +y),
    pitch (positive: up) and roll."""
    yaw, pitch = np.radians(yaw_deg), np.radians(pitch_deg)
    fwd = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)])
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    cam_to_room = np.column_stack([right, down, fwd]) @ rotation([0, 0, 1], roll_deg)
    R = cam_to_room.T @ ROOM_TO_WORLD_R.T
    C = ROOM_TO_WORLD_R @ np.asarray(centre_model, np.float64) + ROOM_TO_WORLD_T
    return Pose(R, -R @ C)


def sensor(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Per-image brightness/contrast change and a little Gaussian sensor noise (deterministic)."""
    gain, offset = rng.uniform(0.85, 1.15), rng.uniform(-10, 10)
    noisy = image.astype(np.float32) * gain + offset + rng.normal(0, 1.5, image.shape).astype(np.float32)
    return np.clip(noisy + 0.5, 0, 255).astype(np.uint8)


def write_png(path: Path, image: np.ndarray) -> None:
    """An RGB image as a PNG file (deterministic bytes)."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    if not ok:
        raise PramError(f"cannot encode {path.name}")
    Path(path).write_bytes(buf.tobytes())
