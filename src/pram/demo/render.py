"""A small exact renderer of textured planar quads (pure numpy + OpenCV).

Pixel convention: OpenCV's. The centre of the top-left pixel is (0, 0), pixel (row i, column j) has
its centre at (x, y) = (j, i), and a camera point (x, y, z) lands at u = fx x / z + cx, v = fy y / z + cy
with the K given to `render`. COLMAP puts the top-left pixel centre at (0.5, 0.5): a COLMAP K has
cx_colmap = cx_opencv + 0.5 (see `opencv_K`).

Each quad is drawn by inverse mapping: for every pixel of the quad's bounding box the inverse of the
plane-induced homography gives the texel it sees and, in its third row, the exact inverse depth 1/z
of the ray-plane intersection; pixels outside the quad or behind the camera are dropped and a z-buffer
on 1/z resolves occlusions between quads. Anti-aliasing: the image is rendered `supersample` times
larger (with K scaled so that geometry stays exact) and box-filtered down.

Clip rectangles (optional, one per quad, output pixels): a quad is only drawn inside its rectangle. A
caller that knows a quad can only be seen through an opening (a door: pram.demo.building's portals)
passes the opening's projected bounding box, which saves the work without changing the image as long as
the rectangle holds every pixel where the quad is visible.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry import camera_center


@dataclass
class Quad:
    """A textured rectangle. Texel (column a, row b) covers the square
    origin + axis_u * [a, a+1] * size_u / W + axis_v * [b, b+1] * size_v / H.

    The quad is visible from the side its `normal` (axis_v x axis_u) points to; seen from there
    axis_u points right and axis_v down, so the texture is not mirrored."""
    origin: np.ndarray
    axis_u: np.ndarray
    axis_v: np.ndarray
    size: tuple[float, float]  # metres along axis_u, axis_v
    texture: np.ndarray  # (H, W, 3) uint8 RGB
    name: str = ""
    double_sided: bool = False

    def __post_init__(self) -> None:
        self.origin = np.asarray(self.origin, np.float64)
        self.axis_u = np.asarray(self.axis_u, np.float64)
        self.axis_v = np.asarray(self.axis_v, np.float64)

    @property
    def normal(self) -> np.ndarray:
        return np.cross(self.axis_v, self.axis_u)

    @property
    def texel_size(self) -> tuple[float, float]:
        h, w = self.texture.shape[:2]
        return self.size[0] / w, self.size[1] / h

    def corners(self) -> np.ndarray:
        u, v = self.axis_u * self.size[0], self.axis_v * self.size[1]
        return np.stack([self.origin, self.origin + u, self.origin + u + v, self.origin + v])

    def texel_to_world(self, a, b) -> np.ndarray:
        """World points of texel coordinates (a, b) (texel centres at integers, OpenCV-like)."""
        su, sv = self.texel_size
        a = np.asarray(a, np.float64)[..., None]
        b = np.asarray(b, np.float64)[..., None]
        return self.origin + self.axis_u * (a + 0.5) * su + self.axis_v * (b + 0.5) * sv

    def texture_homography(self, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """H with z * (x, y, 1) = H @ (a, b, 1): texel coordinates -> pixels, z the camera depth."""
        su, sv = self.texel_size
        A = np.column_stack([R @ self.axis_u * su, R @ self.axis_v * sv,
                             R @ self.texel_to_world(0.0, 0.0) + t])
        return K @ A


@dataclass
class RenderOutput:
    image: np.ndarray  # (H, W, 3) uint8 RGB
    depth: np.ndarray | None = None  # (H, W) float32 z in the camera, inf where nothing was hit
    quad_index: np.ndarray | None = None  # (H, W) int16, -1 where nothing was hit


def opencv_K(colmap_K: np.ndarray) -> np.ndarray:
    K = np.array(colmap_K, np.float64)
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return K


def supersampled_K(K: np.ndarray, s: int) -> np.ndarray:
    """K of an image s times larger covering the same field of view (OpenCV pixel convention):
    a large pixel's centre x maps to s * (x + 0.5) - 0.5."""
    Ks = np.array(K, np.float64)
    Ks[:2, :] *= s
    Ks[0, 2] = s * (K[0, 2] + 0.5) - 0.5
    Ks[1, 2] = s * (K[1, 2] + 0.5) - 0.5
    return Ks


def clip_near(points: np.ndarray, near: float) -> np.ndarray:
    """Clip a convex polygon (camera frame, (N, 3)) to z >= near (Sutherland-Hodgman, one plane)."""
    out = []
    n = len(points)
    for i in range(n):
        p, q = points[i], points[(i + 1) % n]
        pin, qin = p[2] >= near, q[2] >= near
        if pin:
            out.append(p)
        if pin != qin:
            s = (near - p[2]) / (q[2] - p[2])
            out.append(p + s * (q - p))
    return np.array(out).reshape(-1, 3)


Rect = tuple[float, float, float, float]  # x0, y0, x1, y1 (pixel centres, OpenCV convention)


def _scaled_clips(clips: list[Rect] | None, s: int) -> list[tuple[int, int, int, int]] | None:
    """Clip rectangles in the pixels of an s times larger image, widened by a pixel (conservative)."""
    if clips is None:
        return None
    out = []
    for x0, y0, x1, y1 in clips:
        out.append((int(np.floor(s * (x0 + 0.5) - 0.5)) - 1, int(np.floor(s * (y0 + 0.5) - 0.5)) - 1,
                    int(np.ceil(s * (x1 + 0.5) - 0.5)) + 1, int(np.ceil(s * (y1 + 0.5) - 0.5)) + 1))
    return out


def render(quads: list[Quad], K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int,
           supersample: int = 2, near: float = 0.05, background: tuple[int, int, int] = (0, 0, 0),
           with_depth: bool = False, clips: list[Rect] | None = None) -> RenderOutput:
    """Render quads seen by the camera x_cam = R x_world + t with intrinsics K (OpenCV convention).

    Returns the anti-aliased RGB image; with_depth also gives the depth and the index of the quad seen
    at every pixel centre, computed at the output resolution (exact, not filtered). clips: one rectangle
    per quad (output pixels) outside which it is not drawn."""
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64)
    s = max(1, int(supersample))
    if clips is not None and len(clips) != len(quads):
        raise ValueError(f"{len(clips)} clip rectangles for {len(quads)} quads")
    img, _, _ = _rasterize(quads, supersampled_K(K, s), R, t, width * s, height * s, near, background,
                           need_index=False, clips=_scaled_clips(clips, s))
    if s > 1:  # box filter: a large pixel is the mean of its s x s small pixels (exact geometry)
        img = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
    out = RenderOutput(np.clip(img + 0.5, 0, 255).astype(np.uint8))
    if with_depth:
        _, invz, idx = _rasterize(quads, np.asarray(K, np.float64), R, t, width, height, near, background,
                                  need_index=True, need_image=False, clips=_scaled_clips(clips, 1))
        with np.errstate(divide="ignore"):
            out.depth = np.where(invz > 0, 1.0 / invz, np.inf).astype(np.float32)
        out.quad_index = idx
    return out


def _rasterize(quads, K, R, t, width, height, near, background, need_index, need_image=True, clips=None):
    img = np.empty((height, width, 3), np.float32) if need_image else None
    if need_image:
        img[:] = background
    invz = np.zeros((height, width), np.float32)  # 0: nothing hit yet (infinitely far)
    idx = np.full((height, width), -1, np.int16) if need_index else None
    C = camera_center(R, t)
    for qi, quad in enumerate(quads):
        if not quad.double_sided and np.dot(C - quad.origin, quad.normal) <= 1e-9:
            continue  # back face
        poly = clip_near(quad.corners() @ R.T + t, near)
        if len(poly) < 3:
            continue
        proj = poly @ K.T
        uv = proj[:, :2] / proj[:, 2:3]
        x0, y0 = np.floor(uv.min(axis=0)).astype(int)
        x1, y1 = np.ceil(uv.max(axis=0)).astype(int)
        x0, y0 = max(x0, 0), max(y0, 0)
        x1, y1 = min(x1, width - 1), min(y1, height - 1)
        if clips is not None:
            cx0, cy0, cx1, cy1 = clips[qi]
            x0, y0, x1, y1 = max(x0, cx0), max(y0, cy0), min(x1, cx1), min(y1, cy1)
        if x0 > x1 or y0 > y1:
            continue
        G = np.linalg.inv(quad.texture_homography(K, R, t)).astype(np.float32)
        xs = np.arange(x0, x1 + 1, dtype=np.float32)[None, :]
        ys = np.arange(y0, y1 + 1, dtype=np.float32)[:, None]
        # G @ (x, y, 1) = (a, b, 1) / z exactly, so the third row is the inverse depth
        q3 = G[2, 0] * xs + G[2, 1] * ys + G[2, 2]
        zb = invz[y0:y1 + 1, x0:x1 + 1]
        mask = (q3 > 1e-6) & (q3 > zb)
        if not mask.any():
            continue
        with np.errstate(divide="ignore", invalid="ignore"):
            a = (G[0, 0] * xs + G[0, 1] * ys + G[0, 2]) / q3
            b = (G[1, 0] * xs + G[1, 1] * ys + G[1, 2]) / q3
        th, tw = quad.texture.shape[:2]
        mask &= (a >= -0.5) & (a <= tw - 0.5) & (b >= -0.5) & (b <= th - 0.5)
        if not mask.any():
            continue
        zb[mask] = q3[mask]
        if need_index:
            idx[y0:y1 + 1, x0:x1 + 1][mask] = qi
        if need_image:
            a = np.where(mask, a, -1.0).astype(np.float32)
            b = np.where(mask, b, -1.0).astype(np.float32)
            # BORDER_REPLICATE: texels at the quad's edge do not blend with a black border
            sample = cv2.remap(quad.texture, a, b, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            img[y0:y1 + 1, x0:x1 + 1][mask] = sample[mask]
    return img, invz, idx
