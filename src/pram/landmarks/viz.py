"""Pictures of a landmark map: an interactive, self-contained HTML 3D view (plotly.js inlined, works
offline) and a top-down PNG per scene on its ground plane."""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from ..geometry import camera_center, qvec_to_rotmat
from ..io_utils import atomic_path
from ..mapfile import LandmarkMap
from .ground import ground_basis

_MAX_POINTS = 60_000  # per picture; more are subsampled


def landmark_colors(n: int) -> np.ndarray:
    """(n, 3) RGB in [0, 1], distinct neighbours (tab20 then golden-ratio hues)."""
    import matplotlib
    base = np.asarray(matplotlib.colormaps["tab20"].colors)
    if n <= len(base):
        return base[:n]
    import colorsys
    return np.asarray([colorsys.hsv_to_rgb((i * 0.618034) % 1, 0.75, 0.9) for i in range(n)])


def _hex(c: np.ndarray) -> str:
    return "#%02x%02x%02x" % tuple(int(round(255 * v)) for v in c[:3])


def _subsample(n: int, max_n: int, seed: int = 0) -> np.ndarray:
    if n <= max_n:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, max_n, replace=False))


def vrf_centers(m: LandmarkMap) -> np.ndarray:
    return np.stack([camera_center(qvec_to_rotmat(q), t) for q, t in zip(m.vrf_qvec, m.vrf_tvec)]) if m.num_landmarks else \
        np.zeros((0, 3))


def _frustum_lines(m: LandmarkMap, label: int, depth: float) -> np.ndarray:
    """(16, 3) polyline (with NaN breaks) of the VRF of `label` as a pyramid of the given depth."""
    cam = m.vrf_camera(label)
    i = label - 1
    R, t = qvec_to_rotmat(m.vrf_qvec[i]), m.vrf_tvec[i]
    W, H = cam.width, cam.height
    corners = np.array([[0, 0], [W, 0], [W, H], [0, H]], dtype=np.float64)
    rays = np.asarray(cam.cam_from_img(corners))
    pts_c = np.concatenate([rays, np.ones((4, 1))], 1) * depth
    pts_w = (pts_c - t) @ R  # R^T (p - t)
    c = camera_center(R, t)
    nan = np.full(3, np.nan)
    seq = [c, pts_w[0], nan, c, pts_w[1], nan, c, pts_w[2], nan, c, pts_w[3], nan,
           pts_w[0], pts_w[1], pts_w[2], pts_w[3], pts_w[0]]
    return np.asarray(seq)


def write_landmarks_html(path: Path | str, m: LandmarkMap, max_points: int = _MAX_POINTS) -> Path:
    """3D view: points coloured by landmark, VRFs as small frusta; one toggle button per scene."""
    fig = landmark_figure(m, max_points)
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.write_html(str(tmp), include_plotlyjs=True, full_html=True)
    return path


def landmark_figure(m: LandmarkMap, max_points: int = _MAX_POINTS):
    """The plotly figure of write_landmarks_html (also embedded in reports)."""
    import plotly.graph_objects as go

    colors = landmark_colors(m.num_landmarks)
    fig = go.Figure()
    scene_of_trace: list[int] = []
    for s, scene in enumerate(m.scene_names):
        pts = np.nonzero(m.landmark_scene[m.point_landmark - 1] == s)[0]
        pts = pts[_subsample(len(pts), max(1, max_points // len(m.scene_names)))]
        if len(pts) == 0:
            continue
        xyz = m.xyz[pts]
        lab = m.point_landmark[pts]
        lo, hi = np.percentile(xyz, [2, 98], axis=0)
        depth = 0.05 * float(np.linalg.norm(hi - lo))
        fig.add_trace(go.Scatter3d(
            x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], mode="markers", name=f"{scene}: points stored",
            marker=dict(size=1.6, color=[_hex(colors[l - 1]) for l in lab]),
            text=[f"landmark {l}" for l in lab], hoverinfo="text"))
        scene_of_trace.append(s)
        labels = np.nonzero(m.landmark_scene == s)[0] + 1
        lines = np.concatenate([np.vstack([_frustum_lines(m, int(l), depth), np.full((1, 3), np.nan)])
                                for l in labels])
        line_colors = np.concatenate([[_hex(colors[l - 1])] * 18 for l in labels])
        fig.add_trace(go.Scatter3d(
            x=lines[:, 0], y=lines[:, 1], z=lines[:, 2], mode="lines", name=f"{scene}: VRFs",
            line=dict(width=3, color=list(line_colors)), hoverinfo="skip"))
        scene_of_trace.append(s)
    buttons = []
    if len(m.scene_names) > 1:
        for s, scene in enumerate(m.scene_names):
            buttons.append(dict(label=scene, method="update",
                                args=[{"visible": [ts == s for ts in scene_of_trace]}]))
        fig.update_traces(visible=False)
        for k, ts in enumerate(scene_of_trace):
            fig.data[k].visible = ts == 0
    fig.update_layout(
        title=f"pram landmark map: {m.num_landmarks} landmarks, {m.num_points_kept:,} points kept (landmark-wise "
              f"matching), {m.num_points:,} stored (refinement), {len(m.scene_names)} scene(s)",
        scene=dict(aspectmode="data"), margin=dict(l=0, r=0, t=40, b=0), legend=dict(itemsizing="constant"),
        updatemenus=[dict(buttons=buttons, direction="down", x=0.0, y=1.0)] if buttons else [])
    return fig


def write_topdown_png(path: Path | str, m: LandmarkMap, ups: Sequence[np.ndarray],
                      removed: Sequence[np.ndarray] | None = None, max_points: int = _MAX_POINTS) -> Path:
    """Top-down view per scene on its ground plane: kept points by landmark, pruned points grey,
    VRF centres as triangles with their viewing direction, landmark numbers at the centroids."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = landmark_colors(m.num_landmarks)
    S = len(m.scene_names)
    fig, axes = plt.subplots(1, S, figsize=(7 * S, 7), squeeze=False)
    centers = vrf_centers(m)
    for s, (scene, ax) in enumerate(zip(m.scene_names, axes[0])):
        B = ground_basis(ups[s])
        if removed is not None and len(removed[s]):
            r = np.asarray(removed[s])[_subsample(len(removed[s]), max_points)] @ B.T
            ax.scatter(r[:, 0], r[:, 1], s=1, c="0.8", linewidths=0, label="pruned")
        in_scene = m.landmark_scene[m.point_landmark - 1] == s
        kept = in_scene if m.point_in_vrf is None else in_scene & np.asarray(m.point_in_vrf, bool)
        pts = np.nonzero(kept)[0]  # the pruned ones the map stores for the refinement are in the grey
        pts = pts[_subsample(len(pts), max_points)]
        xy = m.xyz[pts] @ B.T
        ax.scatter(xy[:, 0], xy[:, 1], s=2, c=colors[m.point_landmark[pts] - 1], linewidths=0)
        labels = np.nonzero(m.landmark_scene == s)[0] + 1
        span = float(np.ptp(xy, axis=0).max()) if len(xy) else 1.0
        for l in labels:
            sel = m.point_landmark[pts] == l
            c2 = centers[l - 1] @ B.T
            view = qvec_to_rotmat(m.vrf_qvec[l - 1])[2] @ B.T  # optical axis on the ground
            ax.plot(*c2, marker="^", ms=8, mec="k", mfc=colors[l - 1])
            ax.arrow(c2[0], c2[1], *(0.06 * span * view / max(np.linalg.norm(view), 1e-9)), color=colors[l - 1],
                     width=0.002 * span, length_includes_head=True)
            if sel.any():
                ax.text(*np.median(xy[sel], axis=0), str(l), fontsize=9, weight="bold", ha="center",
                        bbox=dict(boxstyle="round,pad=0.15", fc="white", alpha=0.7, lw=0))
        ax.set_aspect("equal")
        pruned = f", {len(removed[s]):,} pruned (grey)" if removed is not None else ""
        ax.set_title(f"{scene}: {len(labels)} landmarks, {int(kept.sum()):,} points kept{pruned}, "
                     f"{int(in_scene.sum()):,} stored (triangles: VRFs)")
        ax.set_xlabel("ground axis 1")
        ax.set_ylabel("ground axis 2")
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return path
