"""The geometry layer: cameras, poses and projection. Poses are world->camera: x_cam = R @ x_world + t.

Pixel conventions: COLMAP puts the centre of the top-left pixel at (0.5, 0.5), OpenCV at (0, 0). Camera
parameters are COLMAP's; keypoints are OpenCV pixels (`project_points` and `in_image` work in them).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from . import PramError



def qvec_to_rotmat(q: np.ndarray) -> np.ndarray:
    """COLMAP quaternion (w, x, y, z) -> 3x3 rotation."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def rotmat_to_qvec(R: np.ndarray) -> np.ndarray:
    """3x3 rotation -> COLMAP quaternion (w, x, y, z) with w >= 0."""
    R = np.asarray(R, dtype=np.float64).T  # the symmetric K below is written for the transposed layout
    K = np.array([
        [R[0, 0] - R[1, 1] - R[2, 2], 0, 0, 0],
        [R[1, 0] + R[0, 1], R[1, 1] - R[0, 0] - R[2, 2], 0, 0],
        [R[2, 0] + R[0, 2], R[2, 1] + R[1, 2], R[2, 2] - R[0, 0] - R[1, 1], 0],
        [R[1, 2] - R[2, 1], R[2, 0] - R[0, 2], R[0, 1] - R[1, 0], R[0, 0] + R[1, 1] + R[2, 2]],
    ]) / 3.0
    vals, vecs = np.linalg.eigh(K)
    q = vecs[[3, 0, 1, 2], np.argmax(vals)]
    return q if q[0] >= 0 else -q


def camera_center(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Centre of a world->camera pose (R, t) in the world frame."""
    return -np.asarray(R).T @ np.asarray(t).reshape(3)


def world_to_camera(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(N, 3) world points -> (N, 3) camera-frame points."""
    return np.asarray(points, np.float64).reshape(-1, 3) @ np.asarray(R, np.float64).T \
        + np.asarray(t, np.float64).reshape(1, 3)


def project_points(points3d: np.ndarray, R: np.ndarray, t: np.ndarray, camera) -> tuple[np.ndarray, np.ndarray]:
    """World points -> (OpenCV pixels (N, 2), depths (N,)) through the full camera model (distortion
    included; `camera` a Camera or a pycolmap.Camera). Points behind the camera get NaN pixels."""
    pc = world_to_camera(points3d, R, t)
    z = pc[:, 2]
    uv = np.full((len(pc), 2), np.nan)
    front = z > 1e-9
    if front.any():
        cam = camera.to_pycolmap() if isinstance(camera, Camera) else camera
        uv[front] = np.asarray(cam.img_from_cam(np.ascontiguousarray(pc[front]), check_cheirality=False)) - 0.5
    return uv, z


def project_pinhole(points3d: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """World points -> (pixels (N, 2) in K's own convention, depths (N,)) with a 3x3 intrinsic matrix;
    NaN pixels behind the camera."""
    pc = world_to_camera(points3d, R, t)
    z = pc[:, 2]
    uv = np.full((len(pc), 2), np.nan)
    front = z > 1e-9
    proj = pc[front] @ np.asarray(K, np.float64).T
    uv[front] = proj[:, :2] / proj[:, 2:3]
    return uv, z


def in_image(uv: np.ndarray, width: int, height: int, margin: float = 0.0) -> np.ndarray:
    """Pixels (OpenCV convention) inside the image [-0.5, W - 0.5] x [-0.5, H - 0.5], grown by margin."""
    with np.errstate(invalid="ignore"):
        return ((uv[:, 0] >= -0.5 - margin) & (uv[:, 0] <= width - 0.5 + margin)
                & (uv[:, 1] >= -0.5 - margin) & (uv[:, 1] <= height - 0.5 + margin))


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of the rotation R in degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def pose_error(R_est: np.ndarray, t_est: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray) -> tuple[float, float]:
    """(translation error of the camera centre in map units, rotation error in degrees)."""
    dt = float(np.linalg.norm(camera_center(R_est, t_est) - camera_center(R_gt, t_gt)))
    return dt, rotation_angle_deg(np.asarray(R_est).T @ R_gt)


# Camera models the pipeline handles, with their parameter counts (COLMAP names).
SUPPORTED_MODELS = {
    "SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8,
}


def check_camera_values(model: str, width: int, height: int, params: Sequence[float], where: str = "") -> None:
    """Sizes positive, parameters finite, focal lengths positive, a known model (SUPPORTED_MODELS)."""
    at = f"{where}: " if where else ""
    if model not in SUPPORTED_MODELS:
        raise PramError(f"{at}unsupported camera model {model!r} (supported: {', '.join(SUPPORTED_MODELS)})")
    params = np.asarray(params, dtype=np.float64).ravel()
    if len(params) != SUPPORTED_MODELS[model]:
        raise PramError(f"{at}camera model {model} needs {SUPPORTED_MODELS[model]} parameters, got {len(params)}")
    if int(width) <= 0 or int(height) <= 0:
        raise PramError(f"{at}camera size {width}x{height} must be positive")
    if not np.all(np.isfinite(params)):
        raise PramError(f"{at}camera parameters must be finite numbers, got {params.tolist()}")
    focal = params[:1] if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL") else params[:2]
    if np.any(focal <= 0):
        raise PramError(f"{at}camera focal length must be positive, got {focal.tolist()}")


@dataclass
class Camera:
    model: str
    width: int
    height: int
    params: np.ndarray

    def __post_init__(self) -> None:
        self.params = np.asarray(self.params, dtype=np.float64)
        check_camera_values(self.model, self.width, self.height, self.params)

    @property
    def K(self) -> np.ndarray:
        p = self.params
        if self.model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
            f, cx, cy = p[0], p[1], p[2]
            fx = fy = f
        else:
            fx, fy, cx, cy = p[:4]
        return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])

    def to_pycolmap(self, camera_id: int = 1):
        import pycolmap
        return pycolmap.Camera(model=self.model, width=int(self.width), height=int(self.height),
                               params=self.params.tolist(), camera_id=camera_id)

    @classmethod
    def from_pycolmap(cls, cam) -> "Camera":
        return cls(cam.model.name, int(cam.width), int(cam.height), np.array(cam.params))

    def line(self) -> str:
        return f"{self.model} {self.width} {self.height} " + " ".join(f"{v:.6f}" for v in self.params)


@dataclass
class Pose:
    """world->camera."""
    R: np.ndarray
    t: np.ndarray

    @classmethod
    def from_qt(cls, qvec: Sequence[float], tvec: Sequence[float]) -> "Pose":
        return cls(qvec_to_rotmat(np.asarray(qvec, float)), np.asarray(tvec, dtype=np.float64))

    @property
    def qvec(self) -> np.ndarray:
        return rotmat_to_qvec(self.R)

    @property
    def center(self) -> np.ndarray:
        return camera_center(self.R, self.t)

    def to_rigid3d(self):
        import pycolmap
        return pycolmap.Rigid3d(pycolmap.Rotation3d(np.ascontiguousarray(self.R)), np.asarray(self.t, float))

    @classmethod
    def from_rigid3d(cls, rig) -> "Pose":
        m = np.asarray(rig.matrix())
        return cls(m[:, :3].copy(), m[:, 3].copy())


def model_cameras_poses(rec) -> tuple[dict[str, Camera], dict[str, Pose]]:
    """Camera and world->camera pose of every registered image of a pycolmap Reconstruction, by name,
    in the model's image id order."""
    cams, poses = {}, {}
    for image_id in sorted(rec.reg_image_ids()):
        im = rec.images[image_id]
        cams[im.name] = Camera.from_pycolmap(rec.cameras[im.camera_id])
        poses[im.name] = Pose.from_rigid3d(im.cam_from_world())
    return cams, poses


def parse_camera(text: str) -> Camera:
    """A camera from "MODEL W H PARAMS..." (a queries_with_intrinsics line without its name)."""
    parts = str(text).split()
    if len(parts) < 3:
        raise PramError(f"expected a camera 'MODEL W H PARAMS...', got {text!r}")
    try:
        w, h = int(parts[1]), int(parts[2])
        params = [float(x) for x in parts[3:]]
    except ValueError:
        raise PramError(f"non-numeric intrinsics in {text!r}") from None
    return Camera(parts[0].upper(), w, h, np.array(params))
