"""Posed mapping: epipolar-guided matching and pairs by view overlap (pram.mapping.guided, overlap)."""
from __future__ import annotations

import numpy as np

from pram.config import MatcherConfig, PairsConfig
from pram.features.base import Features
from pram.geometry import Camera
from pram.mapping.guided import guided_match
from pram.mapping.overlap import ViewDepths, overlap_pairs, triangulate_depths
from pram.mapping.reconstruction import fundamental_from_poses, sampson_distance
from helpers import look_at

CAM = Camera("PINHOLE", 640, 480, np.array([500.0, 500.0, 320.0, 240.0]))


def _project(pose, X):
    x = (X @ pose.R.T + pose.t) @ CAM.K.T
    return x[:, :2] / x[:, 2:] - 0.5  # OpenCV pixels


def _wall_scene(rng, n=400):
    """Points on a wall 4 m in front of two cameras 0.5 m apart, each seen by both."""
    X = np.column_stack([rng.uniform(-2, 2, n), np.full(n, 4.0), rng.uniform(-1.5, 1.5, n)])
    p0 = look_at([0, 0, 0], [0, 4, 0])
    p1 = look_at([0.5, 0, 0.1], [0.3, 4, 0])
    return X, p0, p1


def test_guided_matching_resolves_repeated_descriptors_by_the_epipolar_lines():
    rng = np.random.default_rng(0)
    X, p0, p1 = _wall_scene(rng)
    # 40 distinct descriptors for 400 points: each one repeats 10 times across the wall, so descriptor
    # nearest neighbours alone are ambiguous; the epipolar band leaves one candidate of each
    words = rng.normal(size=(40, 64))
    desc = words[np.arange(len(X)) % 40]
    desc0 = desc + rng.normal(0, 0.05, desc.shape)
    desc1 = desc + rng.normal(0, 0.05, desc.shape)
    k0 = _project(p0, X) + rng.normal(0, 0.3, (len(X), 2))
    k1 = _project(p1, X) + rng.normal(0, 0.3, (len(X), 2))
    perm = rng.permutation(len(X))  # B's keypoints in another order
    f0 = Features(k0.astype(np.float32), np.ones(len(X), np.float32), desc0.astype(np.float32), (640, 480))
    f1 = Features(k1[perm].astype(np.float32), np.ones(len(X), np.float32), desc1[perm].astype(np.float32),
                  (640, 480))
    m = guided_match(f0, f1, CAM, p0, CAM, p1, MatcherConfig())
    truth = np.argsort(perm)  # keypoint i of A is keypoint truth[i] of B
    correct = truth[m.indices[:, 0]] == m.indices[:, 1]
    # the misses and the few errors: points of one word close to one epipolar line
    assert len(m) > 0.7 * len(X) and correct.mean() > 0.95
    # descriptors alone (mutual nearest neighbours over all of B) mostly pick another copy of the word
    sim = f0.descriptors @ f1.descriptors.T
    j = sim.argmax(1)
    mutual = sim.argmax(0)[j] == np.arange(len(X))
    assert (truth[mutual] == j[mutual]).mean() < 0.5
    assert np.all(m.scores >= MatcherConfig().guided_min_similarity)
    # with the poses of another pair the lines miss the true matches: few, and wrong, matches
    wrong = guided_match(f0, f1, CAM, p0, CAM, look_at([0, 0, 1.0], [0, 4, -1.0]), MatcherConfig())
    assert (truth[wrong.indices[:, 0]] == wrong.indices[:, 1]).sum() < 0.1 * len(X)
    # every match lies inside the band, a narrow one too (where fewer candidates are ambiguous)
    F = fundamental_from_poses(CAM, p0, CAM, p1)
    for px in (4.0, 0.7):
        mm = guided_match(f0, f1, CAM, p0, CAM, p1, MatcherConfig(guided_epipolar_px=px))
        d = sampson_distance(F, f0.keypoints[mm.indices[:, 0]] + 0.5, f1.keypoints[mm.indices[:, 1]] + 0.5)
        assert len(mm) > 0.5 * len(X) and d.max() <= px + 1e-4


def test_guided_matching_undistorts_and_keeps_only_points_in_front_of_both_cameras():
    from pram.geometry import project_points
    rng = np.random.default_rng(4)
    X, p0, p1 = _wall_scene(rng, 300)
    radial = Camera("SIMPLE_RADIAL", 640, 480, np.array([500.0, 320.0, 240.0, -0.15]))
    k0 = project_points(X, p0.R, p0.t, radial)[0]
    k1 = project_points(X, p1.R, p1.t, radial)[0]
    desc = rng.normal(size=(len(X), 32)).astype(np.float32)
    f0 = Features(k0.astype(np.float32), np.ones(len(X), np.float32), desc, (640, 480))
    f1 = Features(k1.astype(np.float32), np.ones(len(X), np.float32), desc + 0.01, (640, 480))
    narrow = MatcherConfig(guided_epipolar_px=0.5)
    m = guided_match(f0, f1, radial, p0, radial, p1, narrow)
    assert len(m) == len(X) and np.all(m.indices[:, 0] == m.indices[:, 1])
    # the distorted pixels taken as pinhole ones lie off their lines near the image borders
    pinhole = Camera("SIMPLE_PINHOLE", 640, 480, np.array([500.0, 320.0, 240.0]))
    assert len(guided_match(f0, f1, pinhole, p0, pinhole, p1, narrow)) < 0.85 * len(X)
    # camera 1 with its translation negated: the same epipolar lines (F changes sign only), but every
    # pair of rays meets behind the cameras, so nothing is matched
    from pram.geometry import Pose
    flipped = Pose(p1.R, -p1.t)
    assert len(guided_match(f0, f1, radial, p0, radial, flipped, narrow)) == 0


def test_triangulated_seed_depths_are_the_camera_depths():
    rng = np.random.default_rng(1)
    X, p0, p1 = _wall_scene(rng, 50)
    z0, z1, ok = triangulate_depths(_project(p0, X) + 0.5, _project(p1, X) + 0.5, CAM, p0, CAM, p1)
    assert ok.all()
    assert np.allclose(z0, (X @ p0.R.T + p0.t)[:, 2]) and np.allclose(z1, (X @ p1.R.T + p1.t)[:, 2])
    # the same pixel in both images of cameras looking the same way: rays parallel, no depth
    _, _, ok = triangulate_depths(_project(p0, X) + 0.5, _project(p0, X) + 0.5, CAM, p0, CAM, p0)
    assert not ok.any()


def _room(x0, n, name):
    """n cameras in a row along x, looking at a wall 3 m away (+y), 0.25 m apart."""
    return {f"{name}{i:02d}": look_at([x0 + 0.25 * i, 0, 0], [x0 + 0.25 * i, 3, 0]) for i in range(n)}


def test_overlap_pairs_pair_the_views_that_overlap_cap_them_and_connect_the_graph():
    # two rooms of 12 cameras each, 50 m apart: no view of one overlaps a view of the other
    poses = {**_room(0.0, 12, "a"), **_room(50.0, 12, "b")}
    names = sorted(poses)
    cams = {n: CAM for n in names}
    depths = {n: ViewDepths(np.zeros((0, 2)), np.zeros(0)) for n in names}  # the scene median is used
    depths["a00"] = ViewDepths(np.array([[320.0, 240.0]] * 30), np.full(30, 3.0))
    cfg = PairsConfig(rule="overlap", max_pairs_per_image=2, min_overlap=0.3, good_angle_deg=0.0)
    pairs, summary = overlap_pairs(names, cams, poses, depths, cfg)
    assert summary["median_depth"] == 3.0 and summary["joined_by_nearest"] == 1
    width = 2 * 3.0 * 320 / 500  # the wall's width one camera sees at 3 m: 3.84 m
    cross = [(a, b) for a, b in pairs if a[0] != b[0]]
    assert len(cross) == 1  # the one join between the rooms
    for a, b in pairs:
        if a[0] == b[0]:  # within a room: cameras whose views overlap by >= min_overlap
            assert abs(poses[a].center[0] - poses[b].center[0]) <= width * (1 - cfg.min_overlap) + 1e-6
    degree = {n: 0 for n in names}
    for a, b in pairs:
        degree[a] += 1
        degree[b] += 1
    # each image adds at most 2; every one is reached from the others (a connected pair graph)
    assert len(pairs) - len(cross) <= 2 * len(names) and min(degree.values()) >= 1
    seen, todo = {names[0]}, [names[0]]
    while todo:
        n = todo.pop()
        for a, b in pairs:
            for u, v in ((a, b), (b, a)):
                if u == n and v not in seen:
                    seen.add(v)
                    todo.append(v)
    assert seen == set(names)
    # seeds stay pairs whatever their overlap
    seeds = [("a00", "a11")]
    assert ("a00", "a11") in overlap_pairs(names, cams, poses, depths, cfg, seeds)[0]


def test_overlap_pairs_prefer_a_wider_baseline_among_overlapping_views():
    poses = _room(0.0, 12, "a")
    names = sorted(poses)
    depths = {n: ViewDepths(np.zeros((0, 2)), np.zeros(0)) for n in names}
    depths["a00"] = ViewDepths(np.array([[320.0, 240.0]] * 30), np.full(30, 3.0))
    near = PairsConfig(rule="overlap", max_pairs_per_image=1, min_overlap=0.3, good_angle_deg=0.0)
    wide = PairsConfig(rule="overlap", max_pairs_per_image=1, min_overlap=0.3, good_angle_deg=20.0)
    gap = lambda pairs: np.mean([abs(poses[a].center[0] - poses[b].center[0]) for a, b in pairs])  # noqa: E731
    p_near = overlap_pairs(names, {n: CAM for n in names}, poses, depths, near)[0]
    p_wide = overlap_pairs(names, {n: CAM for n in names}, poses, depths, wide)[0]
    assert gap(p_near) < gap(p_wide)
