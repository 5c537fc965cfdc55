"""VisualSFM NVM_V3 models: reading, and their cameras in COLMAP terms.

File layout (first model only is read):

    NVM_V3
    <num cameras>
    <name> <focal> <qw qx qy qz> <cx cy cz> <k> 0      world->camera rotation, camera centre
    <num points>
    <x y z> <r g b> <num measurements> (<image index> <feature index> <mx my>)...

`NVM_V3_R9T` stores a row-major rotation matrix and the translation t instead (handled too).
Measurements (mx, my) are pixels relative to the principal point, which NVM puts at the image centre;
the image size itself is not stored.

Distortion convention. VisualSFM/PBA store one radial coefficient k, normalised by the focal length, as
a *measurement* (undistortion) model: a distorted point x_d (normalised, x_d = m / f) is undistorted by

    x_u = x_d * (1 + k * |x_d|^2)

(PBA's `SetNormalizedMeasurementDistortion(k)` sets radial = k / f^2 on pixel measurements). COLMAP's
SIMPLE_RADIAL is the opposite direction, it distorts: x_d = x_u * (1 + k' * |x_u|^2). To first order
k' = -k; at the image corners that is off by about k^2 r^5 (more than a pixel for |k| = 0.05 at
1920 px), so `colmap_camera_from_nvm` fits k' by least squares over the image area and falls back to
RADIAL (k1, k2) when SIMPLE_RADIAL cannot match the NVM model within `max_error_px`.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ... import PramError
from ...geometry import Camera, Pose, camera_center, qvec_to_rotmat

logger = logging.getLogger("pram")


@dataclass
class NvmCamera:
    name: str
    focal: float
    R: np.ndarray  # world->camera
    center: np.ndarray
    k: float  # normalised measurement distortion: x_u = x_d (1 + k |x_d|^2)
    # max |mx|, |my| over this camera's measurements (pixels from the centre); None without points
    extent: np.ndarray | None = None

    @property
    def pose(self) -> Pose:
        return Pose(self.R.copy(), -self.R @ self.center)


@dataclass
class NvmModel:
    cameras: list[NvmCamera]
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (N, 3), when read
    # observations (M, 4): point index, camera index, mx, my (pixels from the centre), when read
    observations: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))

    def by_name(self) -> dict[str, NvmCamera]:
        return {c.name: c for c in self.cameras}


def read_nvm(path: Path | str, read_points: bool = True) -> NvmModel:
    """Read the first model of an NVM_V3 file. With read_points=False only the cameras are parsed."""
    path = Path(path)
    if not path.is_file():
        raise PramError(f"missing NVM model: {path}")
    with open(path, "r", errors="replace") as f:
        header = f.readline().split()
        if not header or not header[0].startswith("NVM_V3"):
            raise PramError(f"{path}: not an NVM_V3 file (first line {' '.join(header)!r})")
        r9t = header[0] == "NVM_V3_R9T"
        if "FixedK" in header:
            raise PramError(f"{path}: NVM files with a FixedK calibration header are not supported")

        def next_line() -> list[str]:
            for ln in f:
                p = ln.split()
                if p:
                    return p
            return []

        p = next_line()
        try:
            num_cams = int(p[0])
        except (IndexError, ValueError):
            raise PramError(f"{path}: expected the number of cameras after the header") from None
        cams: list[NvmCamera] = []
        nrot = 9 if r9t else 4
        for i in range(num_cams):
            p = next_line()
            if len(p) < 2 + nrot + 4:
                raise PramError(f"{path}: camera {i}: malformed line {' '.join(p)!r}")
            try:
                vals = [float(x) for x in p[1:2 + nrot + 4]]
            except ValueError:
                raise PramError(f"{path}: camera {i}: non-numeric values") from None
            focal, rot, vec, k = vals[0], np.array(vals[1:1 + nrot]), np.array(vals[1 + nrot:4 + nrot]), vals[4 + nrot]
            if r9t:
                R = rot.reshape(3, 3)
                center = camera_center(R, vec)
            else:
                R = qvec_to_rotmat(rot)
                center = vec
            cams.append(NvmCamera(p[0].replace("\\", "/"), focal, R, center, k))
        model = NvmModel(cams)
        if not read_points:
            return model
        p = next_line()
        num_pts = int(p[0]) if p else 0
        points = np.zeros((num_pts, 3))
        obs_chunks = []
        for j in range(num_pts):
            p = next_line()
            try:
                points[j] = [float(x) for x in p[:3]]
                n = int(p[6])
                m = np.array(p[7:7 + 4 * n], dtype=np.float64).reshape(n, 4)
            except (IndexError, ValueError):
                raise PramError(f"{path}: point {j}: malformed line") from None
            obs_chunks.append(np.column_stack([np.full(n, j, float), m[:, 0], m[:, 2], m[:, 3]]))
        model.points = points
        if obs_chunks:
            model.observations = np.concatenate(obs_chunks)
            obs = model.observations
            cam_idx = obs[:, 1].astype(int)
            if cam_idx.size and (cam_idx.min() < 0 or cam_idx.max() >= num_cams):
                raise PramError(f"{path}: measurement refers to a camera index out of range")
            ext = np.zeros((num_cams, 2))
            np.maximum.at(ext, cam_idx, np.abs(obs[:, 2:4]))
            seen = np.bincount(cam_idx, minlength=num_cams) > 0
            for i, c in enumerate(cams):
                c.extent = ext[i] if seen[i] else None
    return model


def nvm_undistort(xd: np.ndarray, k: float) -> np.ndarray:
    """Normalised distorted (N, 2) -> undistorted, the NVM model."""
    xd = np.asarray(xd, dtype=np.float64)
    return xd * (1.0 + k * np.sum(xd * xd, axis=-1, keepdims=True))


def nvm_distort(xu: np.ndarray, k: float, iterations: int = 50) -> np.ndarray:
    """Inverse of `nvm_undistort` (Newton on the radius), for projecting with an NVM camera."""
    xu = np.asarray(xu, dtype=np.float64)
    ru = np.linalg.norm(xu, axis=-1, keepdims=True)
    rd = ru.copy()
    for _ in range(iterations):
        g = rd * (1 + k * rd * rd) - ru
        rd = rd - g / (1 + 3 * k * rd * rd)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(ru > 0, rd / ru, 1.0)
    return xu * s


def _fit_radial(xd: np.ndarray, xu: np.ndarray, n: int) -> np.ndarray:
    """Least-squares k1..kn of x_d = x_u (1 + k1 r^2 + ... + kn r^2n), r = |x_u|."""
    r2 = np.sum(xu * xu, axis=1)
    A = np.concatenate([(xu * (r2 ** (i + 1))[:, None]).reshape(-1, 1) for i in range(n)], axis=1)
    b = (xd - xu).reshape(-1)
    return np.linalg.lstsq(A, b, rcond=None)[0]


def colmap_camera_from_nvm(focal: float, k: float, width: int, height: int, scale: float = 1.0,
                           max_error_px: float = 0.1) -> tuple[Camera, float]:
    """An NVM camera as a COLMAP camera for an image of `width` x `height` pixels.

    `scale` = (actual image size) / (the size the NVM was computed at): it multiplies the focal length;
    the principal point is the centre of the actual image (COLMAP convention: (w/2, h/2)); k, being
    normalised, does not change. Returns the camera and the largest difference in pixels between its
    projection and the NVM model's over the image."""
    f = focal * scale
    cx, cy = width / 2.0, height / 2.0
    if k == 0.0:
        return Camera("SIMPLE_RADIAL", width, height, np.array([f, cx, cy, 0.0])), 0.0
    u, v = np.meshgrid(np.linspace(-cx, cx, 25), np.linspace(-cy, cy, 25))
    xd = np.column_stack([u.ravel(), v.ravel()]) / f
    xu = nvm_undistort(xd, k)
    r2 = np.sum(xu * xu, axis=1, keepdims=True)
    best = None
    for n, model in ((1, "SIMPLE_RADIAL"), (2, "RADIAL")):
        ks = _fit_radial(xd, xu, n)
        pred = xu * (1 + sum(ks[i] * r2 ** (i + 1) for i in range(n)))
        err = float(f * np.max(np.linalg.norm(pred - xd, axis=1)))
        best = (Camera(model, width, height, np.array([f, cx, cy, *ks])), err)
        if err <= max_error_px:
            break
    assert best is not None
    if best[1] > max_error_px:
        logger.warning("NVM distortion k=%.4g: best COLMAP model differs by %.2f px at the image edge", k, best[1])
    return best
