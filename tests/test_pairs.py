from __future__ import annotations

import numpy as np

from pram.geometry import Camera
from pram.mapping.reconstruction import fundamental_from_poses, pairs_exhaustive, pairs_from_poses, sampson_distance
from helpers import look_at


def ring_poses(n=12, radius=3.0):
    poses = {}
    for i in range(n):
        a = 2 * np.pi * i / n
        c = np.array([np.cos(a), np.sin(a), 0]) * radius
        poses[f"{i:02d}"] = look_at(c, np.zeros(3))
    return poses


def test_pairs_from_poses_k_nearest_and_angle():
    poses = ring_poses()
    names = sorted(poses)
    pairs = pairs_from_poses(names, poses, num_neighbors=2, max_view_angle_deg=60)
    # on a ring looking inward, each camera's 2 nearest are its ring neighbours
    expected = {tuple(sorted((names[i], names[(i + 1) % 12]))) for i in range(12)}
    assert set(pairs) == expected
    assert all(a < b for a, b in pairs)
    # opposite cameras look 180 deg apart: never paired, however many neighbours are asked for
    many = pairs_from_poses(names, poses, num_neighbors=11, max_view_angle_deg=60)
    for a, b in many:
        ang = np.degrees(np.arccos(np.clip(poses[a].R[2] @ poses[b].R[2], -1, 1)))
        assert ang <= 60 + 1e-6


def _pairs_from_poses_dense(names, poses, num_neighbors, max_view_angle_deg):
    """The N x N rule pairs_from_poses replaced: the reference it must agree with."""
    centers = np.stack([poses[n].center for n in names])
    axes = np.stack([poses[n].R[2] for n in names])
    dist = np.linalg.norm(centers[:, None] - centers[None], axis=-1)
    dist[np.clip(axes @ axes.T, -1, 1) < np.cos(np.radians(max_view_angle_deg))] = np.inf
    np.fill_diagonal(dist, np.inf)
    pairs = set()
    for i in range(len(names)):
        for j in np.argsort(dist[i], kind="stable")[:num_neighbors]:
            if np.isfinite(dist[i, j]):
                pairs.add((min(i, j), max(i, j)))
    return [(names[i], names[j]) for i, j in sorted(pairs)]


def test_pairs_from_poses_agrees_with_the_dense_rule():
    from pram.geometry import Pose
    from scipy.spatial.transform import Rotation
    rng = np.random.default_rng(3)
    # a random walk with random headings (many neighbours fail the angle test), and a grid of equal
    # spacings (ties in distance, broken by name order)
    walk = {f"w{i:03d}": Pose(Rotation.from_euler("z", rng.uniform(0, 360), degrees=True).as_matrix()
                              @ Rotation.from_euler("x", 90, degrees=True).as_matrix(), rng.normal(size=3) * 2)
            for i in range(150)}
    grid = {f"g{i:03d}": look_at(np.array([i % 8, i // 8, 0.0]), np.array([i % 8, i // 8 + 5.0, 0.3]))
            for i in range(64)}
    for poses in (walk, grid, ring_poses(30)):
        names = sorted(poses)
        for k, angle in ((1, 60.0), (5, 30.0), (10, 60.0), (40, 90.0)):
            assert pairs_from_poses(names, poses, k, angle) == _pairs_from_poses_dense(names, poses, k, angle)


def test_pairs_exhaustive():
    p = pairs_exhaustive(["a", "b", "c", "d"])
    assert len(p) == 6 and len(set(p)) == 6


def test_sampson_zero_for_true_correspondences():
    poses = ring_poses()
    cam = Camera("PINHOLE", 640, 480, np.array([500, 500, 320, 240.0]))
    a, b = poses["00"], poses["01"]
    X = np.random.default_rng(0).normal(size=(50, 3)) * 0.5
    def proj(p):
        x = (X @ p.R.T + p.t) @ cam.K.T
        return x[:, :2] / x[:, 2:]
    F = fundamental_from_poses(cam, a, cam, b)
    d = sampson_distance(F, proj(a), proj(b))
    assert d.max() < 1e-6
    d_bad = sampson_distance(F, proj(a), proj(b) + np.array([0, 10.0]))
    assert np.median(d_bad) > 1.0


def test_match_pairs_restarts_a_damaged_matches_file(tmp_path):
    import h5py
    from pram.features.base import Features, Matcher, Matches
    from pram.features.io import write_features
    from pram.mapping.reconstruction import match_pairs

    class Identity(Matcher):
        name = "identity"

        def match(self, f0, f1):
            n = min(len(f0), len(f1))
            return Matches(np.stack([np.arange(n)] * 2, 1), np.ones(n, np.float32))

    feats = tmp_path / "features.h5"
    with h5py.File(feats, "w") as f:
        for n in ("a", "b", "c"):
            write_features(f, n, Features(np.zeros((5, 2), np.float32), np.ones(5, np.float32),
                                          np.zeros((5, 4), np.float32), (64, 48)))
    matches = tmp_path / "matches.partial.h5"
    matches.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 100)  # what a killed writer can leave behind
    match_pairs(Identity(), feats, [("a", "b"), ("b", "c")], matches)
    with h5py.File(matches, "r") as f:
        assert len(f.keys()) == 2


def test_match_pairs_keeps_a_bounded_number_of_images_in_memory(tmp_path, monkeypatch):
    import h5py

    import pram.mapping.reconstruction as rec
    from pram.features.base import Features, Matcher, Matches
    from pram.features.io import write_features

    names = [f"im{i:02d}" for i in range(30)]
    feats = tmp_path / "features.h5"
    with h5py.File(feats, "w") as f:
        for i, n in enumerate(names):
            write_features(f, n, Features(np.full((6, 2), i, np.float32), np.ones(6, np.float32),
                                          np.full((6, 4), i, np.float32), (64, 48)))
    held = []

    class Recording(Matcher):
        name = "recording"

        def match(self, f0, f1):
            return Matches(np.stack([np.arange(6)] * 2, 1), np.ones(6, np.float32))

    real_get = rec.FeatureCache.get

    def get(self, name):
        out = real_get(self, name)
        held.append(len(self.items))
        assert int(out.keypoints[0, 0]) == names.index(name)  # the features of that image
        return out

    monkeypatch.setattr(rec, "FEATURE_CACHE_IMAGES", 4)
    monkeypatch.setattr(rec.FeatureCache, "get", get)
    # each image with its next 3 (pairs grouped by their first image, as the pair rules give them)
    pairs = [(names[i], names[j]) for i in range(30) for j in range(i + 1, min(30, i + 4))]
    s = rec.match_pairs(Recording(), feats, pairs, tmp_path / "matches.h5")
    assert s["matched"] == len(pairs) and max(held) == 4
    assert s["feature_reads"] == 30  # the window of 4 images holds every image a pair needs next
    with h5py.File(tmp_path / "matches.h5", "r") as f:
        assert len(f) == len(pairs)
