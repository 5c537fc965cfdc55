"""Absolute pose from 2D-3D matches: RANSAC (P3P minimal solver, LO-RANSAC) + non-linear refinement.

The paper names EPnP + RANSAC; both backends here use a P3P minimal solver inside LO-RANSAC followed by
a least-squares refinement on the inliers, which is the same estimator family and more robust.

Backends: "pycolmap" is pycolmap's LO-RANSAC and its Ceres refinement; "pycolmap-lm" (the default) the
same LO-RANSAC, then `refine_pose` below, a Levenberg-Marquardt on the objective pycolmap's refinement
minimises (reprojection error of the inliers under a Cauchy loss of scale 1 px, through the full camera
model) in a fraction of the time; "poselib" uses PoseLib for both. The two pycolmap backends end within
a millimetre of each other. Against the old KinectFusion poses "pycolmap-lm" localized a few 7Scenes
queries fewer over three RANSAC seeds (docs/history/2026-12.md); on the SfM pseudo GT, temple and
Strecha it holds recall within 0.004 and halves the refinement's time (docs/benchmarks.md, "Speed").

2D points are given in OpenCV pixel convention (centre of the top-left pixel at (0, 0)); the camera is
a COLMAP camera (principal point in COLMAP's convention), so 0.5 is added before calling the solvers.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .. import PramError
from ..config import RansacConfig
from ..geometry import Camera, project_points

BACKENDS = ("pycolmap", "pycolmap-lm", "poselib")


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
    if backend in ("pycolmap", "pycolmap-lm"):
        import pycolmap
        cam = _as_pycolmap_camera(camera)
        if backend == "pycolmap":
            ret = pycolmap.estimate_and_refine_absolute_pose(uv, points3d, cam, ransac_options(ransac))
        else:
            ret = pycolmap.estimate_absolute_pose(uv, points3d, cam, ransac_options(ransac))
        if ret is None:
            return None
        m = np.asarray(ret["cam_from_world"].matrix())
        inliers = np.asarray(ret["inlier_mask"], bool).reshape(-1)
        R, t = m[:, :3].copy(), m[:, 3].copy()
        if backend == "pycolmap-lm" and inliers.sum() >= 4:
            R, t = refine_pose(R, t, uv[inliers], points3d[inliers], cam)
        return PoseEstimate(R, t, inliers)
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


def refine_pose(R: np.ndarray, t: np.ndarray, points2d: np.ndarray, points3d: np.ndarray, camera,
                loss_scale: float = 1.0, max_iterations: int = 100, function_tolerance: float = 1e-6
                ) -> tuple[np.ndarray, np.ndarray]:
    """Levenberg-Marquardt refinement of a world->camera pose on 2D-3D inliers: minimises
    sum_i b log(1 + |e_i|^2 / b), b = loss_scale^2 (Ceres' Cauchy loss, as pycolmap's refinement), e_i
    the pixel reprojection error through the full camera model, and stops as Ceres does when a step
    lowers the cost by less than function_tolerance of it. points2d in COLMAP pixels; camera a
    pycolmap.Camera. The update is x_cam <- exp(w) x_cam + v. Pinhole models get their Jacobian in
    closed form, the others (distortion) by finite differences through the camera model."""
    X = np.asarray(points3d, np.float64)
    obs = np.asarray(points2d, np.float64)
    b = float(loss_scale) ** 2
    model = camera.model.name if hasattr(camera.model, "name") else str(camera.model)
    params = np.asarray(camera.params, np.float64)
    focal = {"SIMPLE_PINHOLE": (params[0], params[0]), "PINHOLE": (params[0], params[1])}.get(model)

    def residuals(R_, t_):
        pc = X @ R_.T + t_
        e = np.asarray(camera.img_from_cam(pc, check_cheirality=False)) - obs
        s = np.einsum("ij,ij->i", e, e)
        return pc, e, s, float(np.sum(b * np.log1p(s / b)))

    def camera_jacobian(pc, uv):  # (N, 2, 3): d pixel / d x_cam
        J = np.zeros((len(pc), 2, 3))
        if focal is not None:
            iz = 1.0 / pc[:, 2]
            J[:, 0, 0], J[:, 1, 1] = focal[0] * iz, focal[1] * iz
            J[:, 0, 2], J[:, 1, 2] = -focal[0] * pc[:, 0] * iz * iz, -focal[1] * pc[:, 1] * iz * iz
            return J
        h = 1e-6 * np.maximum(np.abs(pc[:, 2:3]), 1e-3)
        for k in range(3):
            d = pc.copy()
            d[:, k:k + 1] += h
            J[:, :, k] = (np.asarray(camera.img_from_cam(d, check_cheirality=False)) - uv) / h
        return J

    pc, e, s, cost = residuals(R, t)
    if not np.isfinite(cost):
        return R, t
    lam = 1e-4
    for _ in range(max_iterations):
        J_pc = camera_jacobian(pc, e + obs)
        # d e / d (w, v): d x_cam = w x x_cam + v, and row a of J_pc times -[x_cam]_x is x_cam x a
        J = np.empty((len(X), 2, 6))
        J[:, :, 3:] = J_pc
        x, y, z = (pc[:, i, None] for i in range(3))
        J[:, :, 0] = y * J_pc[:, :, 2] - z * J_pc[:, :, 1]
        J[:, :, 1] = z * J_pc[:, :, 0] - x * J_pc[:, :, 2]
        J[:, :, 2] = x * J_pc[:, :, 1] - y * J_pc[:, :, 0]
        J = J.reshape(-1, 6)
        # Gauss-Newton on the robust cost: per point the weight rho' = 1 / (1 + s / b) on both pixel
        # axes, and along the error direction the loss' curvature rho' + 2 s rho'' (negative past the
        # scale, so clamped): far fewer iterations than rho' alone (IRLS) for the same minimum
        rho1 = 1.0 / (1.0 + s / b)
        along = np.maximum(rho1 * (1.0 - s / b) / (1.0 + s / b), 0.05 * rho1)
        w = np.repeat(rho1, 2)
        Jw = J * w[:, None]
        H, g = Jw.T @ J, Jw.T @ e.reshape(-1)
        r_hat = e / np.sqrt(np.maximum(s, 1e-24))[:, None]
        u = np.einsum("nk,nkj->nj", r_hat, J.reshape(-1, 2, 6))
        H += (u * (along - rho1)[:, None]).T @ u
        while True:
            delta = np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-12), -g)
            dR = cv2.Rodrigues(delta[:3].reshape(3, 1))[0]
            R_new, t_new = dR @ R, dR @ t + delta[3:]
            pc_n, e_n, s_n, cost_n = residuals(R_new, t_new)
            if np.isfinite(cost_n) and cost_n <= cost:
                break
            lam *= 10
            if lam > 1e10:
                return R, t
        gain = cost - cost_n
        R, t, pc, e, s, cost = R_new, t_new, pc_n, e_n, s_n, cost_n
        lam = max(lam / 10, 1e-12)
        if gain <= function_tolerance * cost or float(np.abs(delta).max()) < 1e-12:
            break
    return R, t


def reprojection_errors(points2d: np.ndarray, points3d: np.ndarray, R: np.ndarray, t: np.ndarray,
                        camera) -> np.ndarray:
    """Pixel distance between points2d (OpenCV) and the projections of points3d; inf behind the camera."""
    uv, z = project_points(points3d, R, t, camera)
    err = np.linalg.norm(uv - np.asarray(points2d, np.float64).reshape(-1, 2), axis=1)
    err[~(z > 0)] = np.inf
    return err
