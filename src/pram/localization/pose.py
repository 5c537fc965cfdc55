"""Absolute pose from 2D-3D matches: RANSAC (P3P minimal solver, LO-RANSAC) + non-linear refinement.

The paper names EPnP + RANSAC; both backends here use a P3P minimal solver inside LO-RANSAC followed by
a least-squares refinement on the inliers, which is the same estimator family and more robust.

2D points are given in OpenCV pixel convention (centre of the top-left pixel at (0, 0)); the camera is
a COLMAP camera (principal point in COLMAP's convention), so 0.5 is added before calling the solvers.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import PramError
from ..config import RansacConfig
from ..geometry import Camera, project_points

BACKENDS = ("pycolmap", "poselib")


@dataclass
class PoseEstimate:
    R: np.ndarray  # (3, 3) world->camera
    t: np.ndarray  # (3,)
    inliers: np.ndarray  # (M,) bool over the input matches

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())


def _as_pycolmap_camera(camera):
    if isinstance(camera, Camera):
        return camera.to_pycolmap()
    return camera  # already a pycolmap.Camera


def _as_camera(camera) -> Camera:
    if isinstance(camera, Camera):
        return camera
    return Camera.from_pycolmap(camera)


def ransac_options(ransac: RansacConfig):
    """pycolmap's absolute pose options for a RansacConfig."""
    import pycolmap
    opts = pycolmap.AbsolutePoseEstimationOptions()
    opts.ransac.max_error = float(ransac.threshold_px)
    opts.ransac.max_num_trials = int(ransac.max_iterations)
    opts.ransac.random_seed = int(ransac.seed)
    return opts


def estimate_pose(points2d: np.ndarray, points3d: np.ndarray, camera, ransac: RansacConfig | None = None,
                  min_matches: int = 4, backend: str = "pycolmap") -> PoseEstimate | None:
    """Robust absolute pose of a camera from M 2D-3D matches (points2d in OpenCV pixels).
    Returns None when there are too few matches or the solver finds no pose."""
    points2d = np.asarray(points2d, np.float64).reshape(-1, 2)
    points3d = np.asarray(points3d, np.float64).reshape(-1, 3)
    if len(points2d) != len(points3d):
        raise ValueError(f"{len(points2d)} 2D points but {len(points3d)} 3D points")
    if len(points2d) < max(min_matches, 4):
        return None
    uv = points2d + 0.5  # OpenCV -> COLMAP pixel convention
    ransac = ransac or RansacConfig()
    if backend == "pycolmap":
        import pycolmap
        ret = pycolmap.estimate_and_refine_absolute_pose(uv, points3d, _as_pycolmap_camera(camera),
                                                         ransac_options(ransac))
        if ret is None:
            return None
        m = np.asarray(ret["cam_from_world"].matrix())
        inliers = np.asarray(ret["inlier_mask"], bool).reshape(-1)
        return PoseEstimate(m[:, :3].copy(), m[:, 3].copy(), inliers)
    if backend == "poselib":
        import poselib
        cam = _as_camera(camera)
        cam_dict = {"model": cam.model, "width": int(cam.width), "height": int(cam.height),
                    "params": cam.params.tolist()}
        opts = {"max_reproj_error": float(ransac.threshold_px), "max_iterations": int(ransac.max_iterations)}
        if ransac.seed >= 0:
            opts["seed"] = int(ransac.seed)
        pose, info = poselib.estimate_absolute_pose(uv, points3d, cam_dict, opts, {})
        inliers = np.asarray(info["inliers"], bool).reshape(-1)
        if inliers.sum() < 4:
            return None
        return PoseEstimate(np.asarray(pose.R), np.asarray(pose.t), inliers)
    raise PramError(f"unknown pose backend {backend!r}; choose from {', '.join(BACKENDS)}")


def reprojection_errors(points2d: np.ndarray, points3d: np.ndarray, R: np.ndarray, t: np.ndarray,
                        camera) -> np.ndarray:
    """Pixel distance between points2d (OpenCV) and the projections of points3d; inf behind the camera."""
    uv, z = project_points(points3d, R, t, camera)
    err = np.linalg.norm(uv - np.asarray(points2d, np.float64).reshape(-1, 2), axis=1)
    err[~(z > 0)] = np.inf
    return err
