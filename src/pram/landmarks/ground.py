"""The scene's up direction from the reference cameras, and the projection onto the ground plane.

Camera frames are COLMAP/OpenCV (x right, y down, z forward), so a camera's "up" in world coordinates
is -R^T [0, 1, 0] for a world->camera rotation R. Two estimates:

- mean camera up: the normalised mean of the cameras' up vectors (hand-held or vehicle cameras are
  roughly upright, rolls and pitches average out);
- camera plane: when the camera centres lie close to a plane that is spread in two directions (people
  walking around a room or a square at eye height), its normal is a better up than the mean of noisy
  orientations. It is used only if it agrees with the mean up within `max_plane_angle_deg` (cameras
  along a vertical facade also form a plane, whose normal is horizontal); its sign follows the mean up.
"""
from __future__ import annotations

import numpy as np


def camera_up_vectors(R: np.ndarray) -> np.ndarray:
    """(N, 3, 3) world->camera rotations -> (N, 3) world up vectors of the cameras."""
    return -np.asarray(R)[:, 1, :]  # row 1 of R = R^T e_y


def estimate_up(R: np.ndarray, centers: np.ndarray, flatness: float = 0.05, max_plane_angle_deg: float = 30.0
                ) -> tuple[np.ndarray, str]:
    """Unit up vector of the scene and which estimate gave it ("plane" or "mean_up")."""
    ups = camera_up_vectors(R)
    mean_up = ups.sum(0)
    n = np.linalg.norm(mean_up)
    if n < 1e-9:  # cameras disagree completely (e.g. rolled 180 deg): fall back to the centres' plane
        mean_up = np.array([0.0, 0.0, 1.0])
    else:
        mean_up = mean_up / n
    centers = np.asarray(centers, dtype=np.float64)
    if len(centers) >= 3:
        c = centers - centers.mean(0)
        w, v = np.linalg.eigh(c.T @ c / len(c))  # ascending
        normal = v[:, 0]
        planar = w[1] > 1e-12 and w[0] <= flatness * w[1] and w[1] >= flatness * w[2]
        if planar:
            if normal @ mean_up < 0:
                normal = -normal
            if normal @ mean_up >= np.cos(np.radians(max_plane_angle_deg)):
                return normal, "plane"
    return mean_up, "mean_up"


def ground_basis(up: np.ndarray) -> np.ndarray:
    """(2, 3) orthonormal rows spanning the plane orthogonal to `up` (right-handed with up)."""
    up = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    helper = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = helper - (helper @ up) * up
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    return np.stack([e1, e2])


def project_to_ground(xyz: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(P, 3) points -> (P, 2) coordinates in the plane orthogonal to `up`."""
    return np.asarray(xyz, dtype=np.float64) @ ground_basis(up).T


def viewing_directions(xyz: np.ndarray, obs_point: np.ndarray, obs_image: np.ndarray, centers: np.ndarray,
                       up: np.ndarray) -> np.ndarray:
    """(P, 2) unit direction in the ground plane from which each point is seen: the mean of the unit
    rays from its observing cameras to it, projected onto the plane orthogonal to `up`. Zero for a point
    without observations or seen from straight above or below."""
    xyz = np.asarray(xyz, np.float64)
    rays = xyz[obs_point] - np.asarray(centers, np.float64)[obs_image]
    rays /= np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-12)
    mean = np.zeros_like(xyz)
    np.add.at(mean, obs_point, rays)
    flat = mean @ ground_basis(up).T
    norm = np.linalg.norm(flat, axis=1, keepdims=True)
    count = np.maximum(np.bincount(obs_point, minlength=len(xyz)), 1)[:, None]
    return np.where(norm / count > 0.1, flat / np.maximum(norm, 1e-12), 0.0)


def clustering_features(xyz: np.ndarray, obs_point: np.ndarray, obs_image: np.ndarray, centers: np.ndarray,
                        up: np.ndarray, direction_weight: float = 0.0) -> np.ndarray:
    """What the landmarks are clustered on: the ground-plane coordinates (the paper), and with
    direction_weight > 0 also the points' viewing directions (viewing_directions) times that many
    metres, so that the walls of one room that face each other fall into different landmarks."""
    xy = project_to_ground(xyz, up)
    if direction_weight <= 0:
        return xy
    return np.hstack([xy, direction_weight * viewing_directions(xyz, obs_point, obs_image, centers, up)])
