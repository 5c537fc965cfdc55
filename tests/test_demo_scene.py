"""The demo scene's renderer geometry, determinism and dataset output."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from pram import PramError
from pram.datasets.layout import load_dataset
from pram.demo.render import Quad, opencv_K, render
from pram.demo.common import WORLD_UP, demo_camera
from pram.demo.scene import Scene, build_scene, camera_paths, generate_scene, render_view
from pram.geometry import Pose, project_pinhole as project


def _rot(rvec) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3, 1))[0]


def _look_at(C, target, up=(0.0, -1.0, 0.0)) -> Pose:
    z = np.asarray(target, float) - C
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return Pose(R, -R @ np.asarray(C, float))


def _marker_quad(marker_ab=(57, 38), size_texels=(120, 80), texel_m=0.01) -> Quad:
    """A dark quad with one bright 3x3-texel marker centred at texel marker_ab, tilted in space."""
    tex = np.full((size_texels[1], size_texels[0], 3), 20, np.uint8)
    a, b = marker_ab
    tex[b - 1:b + 2, a - 1:a + 2] = 255
    Rq = _rot([0.3, -0.5, 0.2])
    return Quad(origin=np.array([-0.6, -0.4, 2.0]), axis_u=Rq[:, 0], axis_v=Rq[:, 1],
                size=(size_texels[0] * texel_m, size_texels[1] * texel_m), texture=tex, double_sided=True)


def _centroid(img: np.ndarray, around: np.ndarray, radius: int = 12) -> np.ndarray:
    g = img[..., 0].astype(np.float64) - 20.0
    x0, y0 = np.round(around).astype(int) - radius
    win = np.clip(g[y0:y0 + 2 * radius + 1, x0:x0 + 2 * radius + 1], 0, None)
    ys, xs = np.mgrid[y0:y0 + 2 * radius + 1, x0:x0 + 2 * radius + 1]
    return np.array([(win * xs).sum(), (win * ys).sum()]) / win.sum()


@pytest.mark.parametrize("supersample", [1, 2, 3])
@pytest.mark.parametrize("view", range(3))
def test_marker_lands_at_projected_pixel(supersample, view):
    quad = _marker_quad()
    X = quad.texel_to_world(57, 38)
    K = np.array([[480.0, 0, 151.3], [0, 470.0, 118.6], [0, 0, 1]])  # off-centre on purpose
    rng = np.random.default_rng(view)
    C = X + np.array([0.3, -0.2, -1.6]) + rng.uniform(-0.3, 0.3, 3)
    pose = _look_at(C, X + rng.uniform(-0.15, 0.15, 3))
    uv, z = project(X[None], pose.R, pose.t, K)
    assert z[0] > 0
    img = render([quad], K, pose.R, pose.t, 301, 237, supersample=supersample, background=(20, 20, 20)).image
    c = _centroid(img, uv[0])
    # half a pixel would be a pixel-convention error; bilinear texture sampling keeps the centroid
    assert np.linalg.norm(c - uv[0]) < 0.15, (c, uv[0])


def test_dataset_camera_agrees_with_colmap_projection():
    """render_view takes the dataset's COLMAP-convention camera; COLMAP's own projection minus 0.5
    must be where the marker appears."""
    pytest.importorskip("pycolmap")
    quad = _marker_quad()
    X = quad.texel_to_world(57, 38)
    cam = demo_camera(161, 121)
    pose = _look_at(X + np.array([-0.2, 0.1, -1.4]), X + np.array([0.05, -0.04, 0.0]), up=(0.1, -1.0, 0.0))
    xy_colmap = cam.to_pycolmap().img_from_cam((pose.R @ X + pose.t)[None])[0]
    scene = Scene(quads=[quad], seed=0)
    img = render_view(scene, cam, pose).image
    c = _centroid(img, xy_colmap - 0.5)
    assert np.linalg.norm(c - (xy_colmap - 0.5)) < 0.15, (c, xy_colmap)


def test_depth_is_the_ray_plane_intersection():
    quad = _marker_quad()
    K = np.array([[500.0, 0, 99.5], [0, 500.0, 79.5], [0, 0, 1]])
    pose = _look_at(np.array([0.2, 0.1, -0.3]), quad.texel_to_world(60, 40))
    out = render([quad], K, pose.R, pose.t, 200, 160, with_depth=True)
    hit = np.isfinite(out.depth)
    assert 0.2 < hit.mean() < 1.0  # the quad covers part of the view
    assert np.all((out.quad_index == 0) == hit)
    ys, xs = np.nonzero(hit)
    d = out.depth[ys, xs].astype(np.float64)
    Xc = np.stack([(xs - K[0, 2]) / K[0, 0] * d, (ys - K[1, 2]) / K[1, 1] * d, d], axis=1)
    Xw = (Xc - pose.t) @ pose.R
    rel = Xw - quad.origin
    # on the plane, inside the rectangle
    assert np.abs(rel @ quad.normal).max() < 1e-4
    su, sv = rel @ quad.axis_u, rel @ quad.axis_v
    assert su.min() > -1e-4 and su.max() < quad.size[0] + 1e-4
    assert sv.min() > -1e-4 and sv.max() < quad.size[1] + 1e-4
    # and the pixels next to the hit region see the plane outside the rectangle
    miss = ~hit & (cv2.dilate(hit.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0)
    ys, xs = np.nonzero(miss)
    rays = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones(len(xs))], axis=1)
    n_c, o_c = pose.R @ quad.normal, pose.R @ quad.origin + pose.t
    lam = (o_c @ n_c) / (rays @ n_c)
    rel = (rays * lam[:, None] - pose.t) @ pose.R - quad.origin
    a, b = rel @ quad.axis_u, rel @ quad.axis_v
    outside = (a < 0) | (a > quad.size[0]) | (b < 0) | (b > quad.size[1])
    assert outside.all()


def test_silhouette_area_matches_projected_polygon():
    tex = np.full((40, 60, 3), 255, np.uint8)
    quad = Quad(origin=[-0.3, -0.2, 1.5], axis_u=[1, 0, 0], axis_v=[0, 1, 0], size=(0.6, 0.4), texture=tex)
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    pose = _look_at(np.array([0.4, -0.1, 0.2]), [0.05, 0.02, 1.5], up=(0.2, -1.0, 0.0))
    img = render([quad], K, pose.R, pose.t, 160, 120, supersample=4).image
    uv, _ = project(quad.corners(), pose.R, pose.t, K)
    assert (uv > 5).all() and (uv[:, 0] < 155).all() and (uv[:, 1] < 115).all()  # fully in view
    area = img[..., 0].astype(np.float64).sum() / 255.0
    x, y = uv[:, 0], uv[:, 1]
    poly_area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    assert abs(area - poly_area) / poly_area < 0.01


def test_zbuffer_and_back_faces():
    red = np.zeros((10, 10, 3), np.uint8)
    red[..., 0] = 255
    blue = np.zeros((10, 10, 3), np.uint8)
    blue[..., 2] = 255
    far = Quad(origin=[-2, -2, 3], axis_u=[1, 0, 0], axis_v=[0, 1, 0], size=(4, 4), texture=red)
    near = Quad(origin=[-0.2, -0.2, 2], axis_u=[1, 0, 0], axis_v=[0, 1, 0], size=(0.4, 0.4), texture=blue)
    K = np.array([[100.0, 0, 49.5], [0, 100.0, 49.5], [0, 0, 1]])
    R, t = np.eye(3), np.zeros(3)
    for order in ([far, near], [near, far]):
        out = render(order, K, R, t, 100, 100, with_depth=True)
        assert tuple(out.image[50, 50]) == (0, 0, 255)
        assert tuple(out.image[5, 5]) == (255, 0, 0)
        assert out.depth[50, 50] == pytest.approx(2.0, abs=1e-5)
        assert out.depth[5, 5] == pytest.approx(3.0, abs=1e-5)
    # seen from behind (camera beyond z = 3 looking back), single-sided quads are culled
    R_back = np.diag([-1.0, 1.0, -1.0])
    out = render([far, near], K, R_back, -R_back @ np.array([0, 0, 5.0]), 100, 100, with_depth=True)
    assert np.isinf(out.depth).all()
    # a quad crossing the camera plane is clipped, not mirrored behind the camera
    wall = Quad(origin=[1, 3, -2], axis_u=[0, 0, 1], axis_v=[0, -1, 0], size=(6, 6), texture=red)
    out = render([wall], K, R, t, 100, 100, with_depth=True)
    assert np.isfinite(out.depth[:, 99]).all() and np.isinf(out.depth[:, 0]).all()
    assert (out.depth[np.isfinite(out.depth)] > 0).all()


def test_scene_geometry_up_and_paths():
    scene = build_scene(0, texels_per_metre=40)
    up = scene.up
    assert np.linalg.norm(up) == pytest.approx(1.0)
    assert np.abs(up).max() < 0.8  # not a coordinate axis
    np.testing.assert_allclose(up, WORLD_UP)
    mapping, queries = camera_paths(0, 30, 15)
    assert len(mapping) == 30 and len(queries) == 15
    cam = demo_camera(160, 120)
    K = opencv_K(cam.K)
    floor_h = scene.room_to_world(np.zeros(3)) @ up
    for p in mapping + queries:
        # cameras are upright (image y axis roughly along gravity) and inside the room
        assert -(p.R[1] @ up) > np.cos(np.radians(35))
        assert 1.0 < p.center @ up - floor_h < 2.0
    for q in queries:
        assert min(np.linalg.norm(q.center - m.center) for m in mapping) > 0.01
    # neighbouring mapping views overlap by at least half (pixels of one seen by the next)
    ys, xs = np.mgrid[0:120:4, 0:160:4]
    for i in range(0, 30, 3):
        a, b = mapping[i], mapping[(i + 1) % 30]
        d = render_view(scene, cam, a, supersample=1, with_depth=True).depth[ys, xs].astype(np.float64)
        assert np.isfinite(d).all() and d.max() < 5.0  # inside the closed room, walls within reach
        Xc = np.stack([(xs - K[0, 2]) / K[0, 0] * d, (ys - K[1, 2]) / K[1, 1] * d, d], -1).reshape(-1, 3)
        uv, z = project((Xc - a.t) @ a.R, b.R, b.t, K)
        inside = (z > 0) & (uv[:, 0] > -0.5) & (uv[:, 0] < 159.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < 119.5)
        assert inside.mean() >= 0.5
    # the bottom of a mapping image sees points below the camera (gravity points down in the image)
    out = render_view(scene, cam, mapping[0], supersample=1, with_depth=True)
    row = out.depth[-1].astype(np.float64)
    Xc = np.stack([(np.arange(160) - K[0, 2]) / K[0, 0] * row, (119 - K[1, 2]) / K[1, 1] * row, row], -1)
    heights = ((Xc - mapping[0].t) @ mapping[0].R) @ up
    assert (heights < mapping[0].center @ up).all()


def _small(out, seed=0, **kw):
    kw = dict(num_mapping=4, num_queries=2, width=96, height=72, texels_per_metre=60) | kw
    return generate_scene(out, seed=seed, **kw)


def test_generate_is_deterministic(tmp_path):
    a, b, c = _small(tmp_path / "a"), _small(tmp_path / "b"), _small(tmp_path / "c", seed=1)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert {p.relative_to(b) for p in b.rglob("*") if p.is_file()} == set(files)
    for f in files:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    assert (a / "images" / "map_000.png").read_bytes() != (c / "images" / "map_000.png").read_bytes()
    # regenerating over a previous demo scene is allowed; over anything else it is refused
    _small(a)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "x.txt").write_text("keep me")
    with pytest.raises(PramError):
        _small(tmp_path / "other")
    assert (tmp_path / "other" / "x.txt").read_text() == "keep me"


def test_dataset_loads_with_the_generator_poses(tmp_path):
    root = _small(tmp_path / "demo", seed=3, num_mapping=5, num_queries=3)
    ds = load_dataset(root)
    assert ds.mapping == [f"map_{i:03d}.png" for i in range(5)]
    assert ds.queries == [f"query_{i:03d}.png" for i in range(3)]
    mapping, queries = camera_paths(3, 5, 3)
    cam = demo_camera(96, 72)
    for name, pose in zip(ds.mapping + ds.queries, mapping + queries):
        assert name in ds.poses  # queries too (evaluation)
        np.testing.assert_allclose(ds.poses[name].R, pose.R, atol=1e-9)
        np.testing.assert_allclose(ds.poses[name].t, pose.t, atol=1e-9)
        c = ds.cameras[name]
        assert c.model == "PINHOLE" and (c.width, c.height) == (96, 72)
        np.testing.assert_allclose(c.params, cam.params)
        # COLMAP convention in the dataset: the principal point is the image centre, W/2
        assert c.params[2] == pytest.approx(48.0) and c.params[3] == pytest.approx(36.0)
        img = ds.read_image(name)
        assert img.shape == (72, 96, 3) and img.std() > 10
    meta = json.loads((root / "scene.json").read_text())
    np.testing.assert_allclose(meta["up"], WORLD_UP)


def test_written_image_matches_renderer_up_to_sensor_noise(tmp_path):
    root = _small(tmp_path / "demo", num_mapping=3, num_queries=0)
    ds = load_dataset(root)
    scene = build_scene(0, texels_per_metre=60)
    name = ds.mapping[1]
    clean = render_view(scene, ds.cameras[name], ds.poses[name]).image.astype(np.float64)
    written = ds.read_image(name).astype(np.float64)
    # written = gain * clean + offset + noise: a near-perfect linear fit
    A = np.stack([clean.ravel(), np.ones(clean.size)], 1)
    coef, *_ = np.linalg.lstsq(A, written.ravel(), rcond=None)
    resid = written.ravel() - A @ coef
    assert 0.8 < coef[0] < 1.2 and resid.std() < 3.0


@pytest.mark.slow  # ~5 s unloaded: full-resolution textures + the XFeat model
def test_xfeat_finds_many_keypoints():
    torch = pytest.importorskip("torch")
    torch.set_num_threads(1)
    from pram.config import FeatureConfig
    from pram.features import get_extractor
    scene = build_scene(0)
    mapping, queries = camera_paths(0)
    cam = demo_camera()
    ex = get_extractor(FeatureConfig(), device=torch.device("cpu"))
    for pose in (mapping[5], queries[2]):
        feats = ex.extract(render_view(scene, cam, pose).image)
        assert len(feats) >= 500
