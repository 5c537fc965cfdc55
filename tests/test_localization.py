"""Localization (Algorithm 1) on a synthetic map with exact geometry."""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from pram import PramError
from pram.config import LocalizerConfig
from pram.features.base import Features
from pram.features.sift import NearestNeighborMatcher
from pram.geometry import Camera, pose_error, project_points, qvec_to_rotmat, rotmat_to_qvec
from pram.localization.base import LocalizationResult
from pram.localization.localizer import Localizer, rank_landmarks
from pram.localization.matching import landmark_view
from pram.localization.pose import estimate_pose
from pram.localization.refine import covisible_landmarks, match_by_projection
from pram.mapfile import LandmarkMap
from pram.posefile import read_poses, write_poses
from helpers import look_at_rt as look_at

W, H = 640, 480
CAM = Camera("PINHOLE", W, H, np.array([500.0, 500.0, W / 2, H / 2]))


def synthetic_map(num_landmarks=4, points_per_landmark=300, dim=64, seed=0, width=8.0) -> LandmarkMap:
    """Points on a thick wall at x ~ 5, split into landmarks along y; each VRF looks at its landmark."""
    rng = np.random.default_rng(seed)
    L, n = num_landmarks, points_per_landmark
    edges = np.linspace(-width / 2, width / 2, L + 1)
    xyz, labels = [], []
    for lab in range(1, L + 1):
        y = rng.uniform(edges[lab - 1], edges[lab], n)
        xyz.append(np.stack([rng.uniform(4.6, 5.4, n), y, rng.uniform(0.0, 3.0, n)], 1))
        labels.append(np.full(n, lab, np.int32))
    xyz = np.concatenate(xyz)
    desc = rng.normal(size=(len(xyz), max(dim, 1))).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    qv, tv = [], []
    for lab in range(1, L + 1):
        yc = (edges[lab - 1] + edges[lab]) / 2
        R, t = look_at([1.5, yc, 1.5], [5.0, yc, 1.5])
        qv.append(rotmat_to_qvec(R))
        tv.append(t)
    cov = np.array([[a, a + 1, 50] for a in range(1, L)], np.int32).reshape(-1, 3)
    params = np.zeros((L, 8))
    params[:, :4] = CAM.params
    return LandmarkMap(
        map_id="synthetic", feature_name="xfeat", descriptor_dim=dim, scene_names=["synth"], xyz=xyz,
        descriptors=desc[:, :dim].astype(np.float16), point_landmark=np.concatenate(labels),
        landmark_scene=np.zeros(L, np.int32), vrf_camera_model=["PINHOLE"] * L,
        vrf_camera_size=np.tile([W, H], (L, 1)).astype(np.int32), vrf_camera_params=params,
        vrf_qvec=np.array(qv), vrf_tvec=np.array(tv), covisibility=cov)


def query_pose(y=0.3):
    return look_at([0.2, y, 1.4], [5.0, y + 0.2, 1.6])


def synthetic_query(m: LandmarkMap, R, t, noise_px=0.5, desc_noise=0.05, num_distractors=200, seed=1,
                    full_dim=64, max_points=None):
    """Query features: every visible map point projected (+ pixel noise) with its descriptor (+ noise),
    plus distractor keypoints with random descriptors. Returns (features, true label per keypoint)."""
    rng = np.random.default_rng(seed)
    uv, z = project_points(m.xyz, R, t, CAM)
    vis = np.nonzero((z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] < H - 1))[0]
    if max_points is not None:
        vis = rng.permutation(vis)[:max_points]
    kp = uv[vis] + rng.normal(scale=noise_px, size=(len(vis), 2))
    d = np.asarray(m.descriptors[vis], np.float32)
    if d.shape[1] < full_dim:  # the extractor gives more dims than the map keeps
        d = np.concatenate([d, rng.normal(size=(len(vis), full_dim - d.shape[1])).astype(np.float32) * 0.1], 1)
    d = d + rng.normal(scale=desc_noise, size=d.shape)
    kp_x = rng.uniform(0, W - 1, (num_distractors, 2)) * [1, (H - 1) / (W - 1)]
    d_x = rng.normal(size=(num_distractors, full_dim))
    kp = np.concatenate([kp, kp_x]).astype(np.float32)
    d = np.concatenate([d, d_x]).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    labels = np.concatenate([m.point_landmark[vis], np.zeros(num_distractors, np.int32)])
    perm = rng.permutation(len(kp))
    return Features(kp[perm], np.ones(len(kp), np.float32), d[perm], (W, H)), labels[perm]


def one_hot_probs(labels, num_landmarks, p=0.9, seed=2):
    """Recognizer output that puts p on the true label (label 0 included) and spreads the rest."""
    rng = np.random.default_rng(seed)
    prob = rng.uniform(0, 1, (len(labels), num_landmarks + 1))
    prob[np.arange(len(labels)), labels] = 0
    prob = prob / prob.sum(1, keepdims=True) * (1 - p)
    prob[np.arange(len(labels)), labels] = p
    prob[labels == 0, 0] = 0.95  # distractors: confidently "no 3D point"
    return prob.astype(np.float32)


class FakeRecognizer:
    """Returns the probabilities it was given for exactly that keypoint set, else "all label 0"."""

    def __init__(self, keypoints, prob):
        self.keypoints, self.prob = keypoints, prob
        self.num_classes = prob.shape[1]

    def predict(self, keypoints, descriptors, image_size, max_tokens=None):
        if len(keypoints) == len(self.keypoints) and np.array_equal(keypoints, self.keypoints):
            return self.prob
        out = np.zeros((len(keypoints), self.num_classes), np.float32)
        out[:, 0] = 1
        return out


class FakeExtractor:
    name, descriptor_dim = "fake", 64

    def __init__(self, feats):
        self.feats = feats

    def extract(self, image):
        return self.feats


def make_localizer(m, feats, prob, extractor=None, **cfg):
    return Localizer(m, FakeRecognizer(feats.keypoints, prob), extractor, NearestNeighborMatcher(ratio_test=0.9),
                     LocalizerConfig(**cfg))


@pytest.fixture(scope="module")
def scene():
    m = synthetic_map()
    R, t = query_pose()
    feats, labels = synthetic_query(m, R, t)
    return m, R, t, feats, labels


# ----------------------------------------------------------------------------------------------


def test_landmark_view_projects_into_vrf(scene):
    m = scene[0]
    v = landmark_view(m, 2)
    assert 0.9 * 300 <= len(v) <= 300
    assert np.all(m.point_landmark[v.point_ids] == 2)
    kp = v.features.keypoints
    assert kp[:, 0].min() >= -0.5 and kp[:, 0].max() <= W - 0.5 and kp[:, 1].max() <= H - 0.5
    assert v.features.descriptors.dtype == np.float32 and v.features.descriptors.shape == (len(v), 64)
    assert v.features.image_size == (W, H)


def test_estimate_pose_conventions_exact():
    """OpenCV-convention pixels in, the true pose out, with both backends."""
    rng = np.random.default_rng(0)
    X = rng.uniform([-2, -2, 4], [2, 2, 8], (200, 3))
    R, t = look_at([0.1, -0.2, 0.0], [0.3, 0.2, 6.0])
    uv, _ = project_points(X, R, t, CAM)
    K = CAM.K
    pc = X @ R.T + t
    manual = pc[:, :2] / pc[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2] - 0.5
    np.testing.assert_allclose(uv, manual, atol=1e-9)
    for backend in ("pycolmap", "pycolmap-lm", "poselib"):
        est = estimate_pose(uv, X, CAM, backend=backend)
        dt, dr = pose_error(est.R, est.t, R, t)
        assert est.num_inliers == 200 and dt < 1e-6 and dr < 1e-5, backend
    assert estimate_pose(uv[:3], X[:3], CAM) is None


@pytest.mark.parametrize("camera", [CAM, Camera("OPENCV", 640, 480, [500, 510, 320, 240, 0.1, -0.05, 1e-3, 2e-3])])
def test_pose_refinement_reaches_the_minimum_pycolmap_reaches(camera):
    """refine_pose minimises the objective of pycolmap's (Ceres) refinement: from the same start on the
    same noisy inliers (10 % of them far off) both end at the same pose, which is not the start."""
    import pycolmap
    from pram.localization.pose import refine_pose
    rng = np.random.default_rng(3)
    X = rng.uniform([-2, -2, 3], [2, 2, 7], (400, 3))
    R, t = look_at([0.1, -0.2, 0.0], [0.3, 0.2, 6.0])
    uv, _ = project_points(X, R, t, camera)
    uv = uv + 0.5 + rng.normal(0, 2.0, uv.shape)  # COLMAP pixels
    uv[:40] += rng.uniform(-15, 15, (40, 2))
    R0, t0 = cv2.Rodrigues(np.array([0.004, -0.006, 0.003]))[0] @ R, t + [0.01, -0.02, 0.015]
    cam = camera.to_pycolmap()
    R1, t1 = refine_pose(R0, t0, uv, X, cam)
    ref = pycolmap.refine_absolute_pose(pycolmap.Rigid3d(pycolmap.Rotation3d(R0), t0), uv, X,
                                        np.ones(len(X), bool), cam)
    m = np.asarray(ref["cam_from_world"].matrix())
    dt, dr = pose_error(R1, t1, m[:, :3], m[:, 3])
    assert dt < 2e-4 and dr < 5e-3
    moved, _ = pose_error(R0, t0, R1, t1)
    assert moved > 10 * dt


def test_rank_landmarks_orders_by_mean_confidence():
    prob = np.zeros((10, 4), np.float32)
    # label 1: 4 keypoints at 0.6; label 2: 3 at 0.8; label 3: 1 at 0.99; one outlier; one argmax-0 kept
    prob[:4] = [0.1, 0.6, 0.2, 0.1]
    prob[4:7] = [0.1, 0.05, 0.8, 0.05]
    prob[7] = [0.005, 0.0, 0.005, 0.99]
    prob[8] = [0.95, 0.02, 0.02, 0.01]
    prob[9] = [0.6, 0.3, 0.05, 0.05]  # argmax 0 but P(0) <= 0.9: kept, as landmark 1 with 0.3
    c = rank_landmarks(prob, 0.9, 20, min_keypoints=1)
    assert 8 not in c.kept and 9 in c.kept
    assert [x[0] for x in c.ranked] == [3, 2, 1]
    assert c.ranked[2][2] == 5 and np.isclose(c.ranked[2][1], (4 * 0.6 + 0.3) / 5)
    c = rank_landmarks(prob, 0.9, 20, min_keypoints=2)
    assert [x[0] for x in c.ranked] == [2, 1]
    assert [x[0] for x in rank_landmarks(prob, 0.9, 1, 1).ranked] == [3]


def test_covisible_landmarks():
    cov = np.array([[1, 2, 10], [3, 1, 4], [2, 3, 1]])
    assert covisible_landmarks(cov, 1).tolist() == [1, 2, 3]
    assert covisible_landmarks(cov, 1, min_count=5).tolist() == [1, 2]
    assert covisible_landmarks(np.zeros((0, 3)), 4).tolist() == [4]


def test_localizer_recovers_pose(scene):
    m, R, t, feats, labels = scene
    loc = make_localizer(m, feats, one_hot_probs(labels, m.num_landmarks))
    r = loc.localize_features(feats, CAM)
    assert r.success, r.reason
    dt, dr = pose_error(r.R, r.t, R, t)
    assert dt < 0.01 and dr < 0.1, (dt, dr)
    assert r.num_inliers >= 64 and r.landmark in range(1, 5) and r.scene == "synth"
    assert r.candidates_tried == 1 and r.refined and r.num_inliers >= r.initial_inliers
    assert set(r.timings_ms) == {"features", "recognition", "ranking", "matching", "pose", "refinement", "total"}
    assert r.timings_ms["total"] >= r.timings_ms["matching"] + r.timings_ms["pose"]
    np.testing.assert_allclose(np.abs(r.qvec), np.abs(rotmat_to_qvec(R)), atol=1e-3)


def test_refinement_uses_covisible_points(scene):
    m, R, t, feats, labels = scene
    prob = one_hot_probs(labels, m.num_landmarks)
    base = make_localizer(m, feats, prob, refine=False).localize_features(feats, CAM)
    ref = make_localizer(m, feats, prob).localize_features(feats, CAM)
    assert base.success and ref.success and not base.refined
    # the refined pose draws on the co-visible landmarks' points too
    assert ref.num_inliers > base.num_inliers
    assert pose_error(ref.R, ref.t, R, t)[0] <= pose_error(base.R, base.t, R, t)[0] + 1e-3


def test_wide_first_refinement_round_recovers_a_pose_many_pixels_off(scene):
    from pram.localization.pose import PoseEstimate
    from pram.localization.refine import refine_with_covisible
    m, R, t, feats, labels = scene
    a = np.radians(4.5)  # about the camera's y axis: every projection moves ~40 px sideways
    Ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    off = PoseEstimate(Ry @ R, Ry @ t, np.ones(1, bool))
    desc = np.asarray(m.descriptors, np.float32)

    def refined(radius):
        return refine_with_covisible(feats.keypoints, feats.descriptors, m.xyz, desc, off, CAM,
                                     LocalizerConfig(refine_descriptor_min_sim=0.5, min_matches=8), radius).pose

    narrow, schedule = refined(25.0), refined((60.0, 30.0, 15.0))
    assert narrow is None or pose_error(narrow.R, narrow.t, R, t)[1] > 2.0
    assert schedule is not None
    dt, dr = pose_error(schedule.R, schedule.t, R, t)
    assert dt < 0.05 and dr < 0.5


def test_more_refinement_passes_finish_what_one_pass_left_halfway(scene):
    from pram.localization.pose import PoseEstimate
    from pram.localization.refine import refine_with_covisible
    m, R, t, feats, labels = scene
    a = np.radians(2.0)  # with a 5 cm shift: projections ~25 px off, at the edge of one 25 px round
    Ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    off = PoseEstimate(Ry @ R, Ry @ t + np.array([0.05, 0.0, 0.0]), np.ones(1, bool))
    desc = np.asarray(m.descriptors, np.float32)

    def refined(start, passes):
        return refine_with_covisible(feats.keypoints, feats.descriptors, m.xyz, desc, start, CAM,
                                     LocalizerConfig(min_matches=8), 25.0, passes=passes).pose

    one, four = refined(off, 1), refined(off, 4)
    assert one is not None and four is not None
    assert four.num_inliers > 1.5 * one.num_inliers  # the first pass matched only part of the points
    assert pose_error(four.R, four.t, R, t)[0] <= pose_error(one.R, one.t, R, t)[0]
    # from the true pose the first pass is already complete: the extra passes change nothing
    true = PoseEstimate(R, t, np.ones(1, bool))
    assert refined(true, 4).num_inliers == refined(true, 1).num_inliers


def test_a_pass_that_stays_put_ends_after_its_widest_round(scene, monkeypatch):
    """From the true pose the second pass's widest round lands where the first pass ended: with
    refine_still_px the pass stops there (one pose estimate instead of three) and the result is the
    first pass's; without it every round runs."""
    from pram.localization import refine
    from pram.localization.pose import PoseEstimate
    m, R, t, feats, labels = scene
    desc = np.asarray(m.descriptors, np.float32)
    calls = []
    real = refine.estimate_pose
    monkeypatch.setattr(refine, "estimate_pose", lambda *a, **k: calls.append(1) or real(*a, **k))
    true = PoseEstimate(R, t, np.ones(1, bool))

    def run(still_px, passes):
        calls.clear()
        cfg = LocalizerConfig(min_matches=8, refine_still_px=still_px, refine_again_shift_px=0.0)
        out = refine.refine_with_covisible(feats.keypoints, feats.descriptors, m.xyz, desc, true, CAM, cfg,
                                           (60.0, 30.0, 15.0), passes=passes)
        return out, len(calls)

    one, n_one = run(0.5, 1)
    still, n_still = run(0.5, 4)
    full, n_full = run(0.0, 4)
    assert n_one == 3 and n_still == 4 and n_full >= 6
    np.testing.assert_allclose(still.pose.t, one.pose.t)
    assert still.pose.num_inliers == one.pose.num_inliers
    assert pose_error(full.pose.R, full.pose.t, one.pose.R, one.pose.t)[0] < 0.01


def test_a_close_start_takes_one_pass_a_far_one_more(scene, monkeypatch):
    """refine_again_shift_px: from the true pose the first pass moves the inliers' projections by well
    under a pixel, so no second pass runs; from a start ~25 px off the first pass moves them by more,
    and the passes go on as without the option."""
    from pram.localization import refine
    from pram.localization.pose import PoseEstimate
    m, R, t, feats, labels = scene
    desc = np.asarray(m.descriptors, np.float32)
    a = np.radians(2.0)
    Ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    off = PoseEstimate(Ry @ R, Ry @ t + np.array([0.05, 0.0, 0.0]), np.ones(1, bool))
    true = PoseEstimate(R, t, np.ones(1, bool))

    def run(start, again_px):
        cfg = LocalizerConfig(min_matches=8, refine_still_px=0.0, refine_again_shift_px=again_px)
        return refine.refine_with_covisible(feats.keypoints, feats.descriptors, m.xyz, desc, start, CAM, cfg,
                                            25.0, passes=4)

    close = run(true, 3.0)
    assert close.passes == 1 and close.shift_px is not None and close.shift_px < 1.0
    assert run(true, 0.0).passes >= 2  # without the option a second pass runs
    far, far_plain = run(off, 3.0), run(off, 0.0)
    assert far.shift_px > 3.0 and far.passes == far_plain.passes >= 2
    assert far.pose.num_inliers == far_plain.pose.num_inliers


def test_the_widest_round_on_a_subset_of_points_ends_at_the_same_pose(scene, monkeypatch):
    """refine_wide_round_max_points: the widest round matches only that many points (spread over all),
    the narrower rounds every point; from a start ~40 px off the result is as good as with every point."""
    from pram.localization import refine
    from pram.localization.pose import PoseEstimate
    m, R, t, feats, labels = scene
    desc = np.asarray(m.descriptors, np.float32)
    a = np.radians(4.5)
    Ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    off = PoseEstimate(Ry @ R, Ry @ t, np.ones(1, bool))
    seen = []
    real = refine.match_by_projection
    monkeypatch.setattr(refine, "match_by_projection", lambda kp, d, xyz, *a, **k: seen.append(len(xyz)) or
                        real(kp, d, xyz, *a, **k))

    def run(max_points):
        seen.clear()
        cfg = LocalizerConfig(min_matches=8, refine_wide_round_max_points=max_points)
        return refine.refine_with_covisible(feats.keypoints, feats.descriptors, m.xyz, desc, off, CAM, cfg,
                                            (60.0, 30.0, 15.0), passes=1).pose, list(seen)

    full, n_full = run(0)
    sub, n_sub = run(400)
    assert n_full == [len(m.xyz)] * 3 and n_sub == [400, len(m.xyz), len(m.xyz)]
    for pose in (full, sub):
        dt, dr = pose_error(pose.R, pose.t, R, t)
        assert dt < 0.05 and dr < 0.5
    assert sub.num_inliers >= 0.95 * full.num_inliers
    # one round only: nothing narrower follows, so it keeps every point
    seen.clear()
    refine.refine_with_covisible(feats.keypoints, feats.descriptors, m.xyz, desc, off, CAM,
                                 LocalizerConfig(min_matches=8, refine_wide_round_max_points=400), 60.0)
    assert seen == [len(m.xyz)]


def test_match_by_projection_finds_true_pairs(scene):
    m, R, t, feats, labels = scene
    kp, pt = match_by_projection(feats.keypoints, feats.descriptors, m.xyz, np.asarray(m.descriptors, np.float32),
                                 R, t, CAM, radius=10.0, min_sim=0.5)
    assert len(kp) > 0.9 * (labels > 0).sum()
    uv, _ = project_points(m.xyz[pt], R, t, CAM)
    assert np.median(np.linalg.norm(uv - feats.keypoints[kp], axis=1)) < 2.0
    assert len(np.unique(kp)) == len(kp) and len(np.unique(pt)) == len(pt)


def brute_force_mutual_best(uv, kp_xy, p, q, radius, min_sim):
    d = np.linalg.norm(uv[:, None] - kp_xy[None], axis=2)
    score = -d if p is None else p @ q.T
    ok = d <= radius
    if p is not None:
        ok &= score >= min_sim
    score = np.where(ok, score, -np.inf)
    pairs = set()
    for i in range(len(uv)):
        j = int(np.argmax(score[i]))
        if np.isfinite(score[i, j]) and int(np.argmax(score[:, j])) == i:
            pairs.add((j, i))
    return pairs


@pytest.mark.parametrize("radius", [3.0, 15.0, 60.0, 400.0])
@pytest.mark.parametrize("with_descriptors", [True, False])
def test_mutual_best_in_radius_equals_brute_force(radius, with_descriptors):
    """The grid search returns exactly the mutual-best pairs of the all-pairs search, at radii from
    narrow to wider than the image, with points outside the image and clustered keypoints."""
    from pram.localization.radius_search import mutual_best_in_radius
    rng = np.random.default_rng(int(radius) + with_descriptors)
    kp_xy = np.concatenate([rng.random((300, 2)) * [640, 480], 320 + rng.normal(size=(100, 2)) * 5])
    uv = np.concatenate([kp_xy[:250] + rng.normal(size=(250, 2)) * 4, rng.random((200, 2)) * [720, 560] - 40])
    p = q = None
    if with_descriptors:
        q = rng.normal(size=(len(kp_xy), 16)).astype(np.float32)
        p = np.concatenate([q[:250] + 0.5 * rng.normal(size=(250, 16)), rng.normal(size=(200, 16))]).astype(np.float32)
        p /= np.linalg.norm(p, axis=1, keepdims=True)
        q /= np.linalg.norm(q, axis=1, keepdims=True)
    kp, pt = mutual_best_in_radius(uv, kp_xy, p, q, radius, 0.5)
    want = brute_force_mutual_best(uv, kp_xy, p, q, radius, 0.5)
    assert set(zip(kp.tolist(), pt.tolist())) == want
    assert len(want) > (20 if radius >= 15 else 5)


def test_radius_search_edge_cases():
    from pram.localization.radius_search import mutual_best_in_radius
    one = np.array([[10.0, 10.0]])
    kp, pt = mutual_best_in_radius(one, one + 1.0, None, None, 2.0, 0.0)
    assert kp.tolist() == [0] and pt.tolist() == [0]
    assert len(mutual_best_in_radius(one, one + 5.0, None, None, 2.0, 0.0)[0]) == 0  # outside the radius
    assert len(mutual_best_in_radius(np.zeros((0, 2)), one, None, None, 2.0, 0.0)[0]) == 0
    d = np.ones((1, 4), np.float32) / 2
    assert len(mutual_best_in_radius(one, one, d, -d, 2.0, 0.5)[0]) == 0  # under min_sim
    assert len(mutual_best_in_radius(one, one, d, d, 2.0, 0.5)[0]) == 1
    with pytest.raises(ValueError):
        mutual_best_in_radius(one, one, d, np.ones((1, 3), np.float32), 2.0, 0.5)
    with pytest.raises(ValueError):
        mutual_best_in_radius(np.array([[np.nan, 0.0]]), one, None, None, 2.0, 0.0)
    # equal distances: the lower keypoint index wins, as an all-pairs argmax would choose
    kp, pt = mutual_best_in_radius(one, np.array([[12.0, 10.0], [8.0, 10.0]]), None, None, 3.0, 0.0)
    assert kp.tolist() == [0]


def test_progressive_verification_moves_on(scene):
    m, R, t, feats, labels = scene
    # the top-ranked landmark's keypoints carry wrong descriptors: its verification must fail
    prob = one_hot_probs(labels, m.num_landmarks, p=0.7)
    counts = np.bincount(labels, minlength=m.num_landmarks + 1)
    wrong = int(np.argmax(counts[1:]) + 1)
    prob[labels == wrong] = 0.0
    prob[labels == wrong, wrong] = 0.99
    prob[labels == wrong, 0] = 0.01
    rng = np.random.default_rng(5)
    d = feats.descriptors.copy()
    d[labels == wrong] = rng.normal(size=((labels == wrong).sum(), 64))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    bad = dataclasses.replace(feats, descriptors=d.astype(np.float32))
    r = make_localizer(m, bad, prob).localize_features(bad, CAM)
    assert r.success, r.reason
    assert r.candidates[0] == wrong and r.candidates_tried >= 2 and r.landmark != wrong
    assert r.landmark == r.candidates[r.candidates_tried - 1]
    dt, dr = pose_error(r.R, r.t, R, t)
    assert dt < 0.02 and dr < 0.2


def test_recognizer_ranking_a_wrong_landmark_first(scene):
    m, R, t, feats, labels = scene
    # landmark `fake` is predicted, with top confidence, only for keypoints of another landmark (its
    # own keypoints are predicted as "no 3D point")
    L = m.num_landmarks
    prob = one_hot_probs(labels, L, p=0.7)
    counts = np.bincount(labels, minlength=L + 1)
    src = int(np.argmax(counts[1:]) + 1)
    fake = 1 if src != 1 else 2
    prob[labels == fake] = 0.0
    prob[labels == fake, 0] = 0.95
    prob[labels == fake, src] = 0.05
    sel = np.nonzero(labels == src)[0][:100]
    prob[sel] = 0.0
    prob[sel, fake] = 0.99
    prob[sel, 0] = 0.01
    r = make_localizer(m, feats, prob).localize_features(feats, CAM)
    assert r.success and r.candidates[0] == fake and r.landmark != fake


def test_no_landmark_passes(scene):
    m, R, t, feats, labels = scene
    rng = np.random.default_rng(3)
    d = rng.normal(size=feats.descriptors.shape).astype(np.float32)
    bad = dataclasses.replace(feats, descriptors=d / np.linalg.norm(d, axis=1, keepdims=True))
    r = make_localizer(m, bad, one_hot_probs(labels, m.num_landmarks)).localize_features(bad, CAM)
    assert not r.success and r.reason.startswith("no landmark passed verification") and r.R is None
    assert r.candidates_tried == len(r.candidates) > 0


def test_no_keypoints_and_all_outliers(scene):
    m, R, t, feats, labels = scene
    loc = make_localizer(m, feats, one_hot_probs(labels, m.num_landmarks))
    empty = Features(np.zeros((0, 2), np.float32), np.zeros(0, np.float32), np.zeros((0, 64), np.float32), (W, H))
    r = loc.localize_features(empty, CAM)
    assert not r.success and r.reason == "no keypoints"
    prob = np.zeros((len(feats), m.num_landmarks + 1), np.float32)
    prob[:, 0] = 0.95
    prob[:, 1] = 0.05
    r = make_localizer(m, feats, prob).localize_features(feats, CAM)
    assert not r.success and r.reason == "all keypoints rejected as outliers"
    few = feats.subset(np.arange(30))
    r = make_localizer(m, few, one_hot_probs(labels[:30], m.num_landmarks)).localize_features(few, CAM)
    assert not r.success and "no landmark predicted for at least" in r.reason


def test_wrong_size_intrinsics_raise(scene):
    m, R, t, feats, labels = scene
    loc = make_localizer(m, feats, one_hot_probs(labels, m.num_landmarks), extractor=FakeExtractor(feats))
    small = Camera("PINHOLE", 320, 240, np.array([250.0, 250.0, 160, 120]))
    with pytest.raises(PramError, match="320x240.*640x480"):
        loc.localize(np.zeros((H, W, 3), np.uint8), small)
    with pytest.raises(PramError, match="intrinsics"):
        loc.localize_features(feats, small)


def test_recognizer_map_mismatch_raises(scene):
    m, R, t, feats, labels = scene
    with pytest.raises(PramError, match="landmarks"):
        make_localizer(m, feats, one_hot_probs(labels, m.num_landmarks + 2))


def test_truncated_and_missing_descriptors():
    m = synthetic_map(dim=32)
    R, t = query_pose()
    feats, labels = synthetic_query(m, R, t, full_dim=64)
    r = make_localizer(m, feats, one_hot_probs(labels, m.num_landmarks)).localize_features(feats, CAM)
    assert r.success, r.reason
    assert pose_error(r.R, r.t, R, t)[0] < 0.02
    m0 = synthetic_map(dim=0)
    f0, l0 = synthetic_query(m0, R, t)
    with pytest.raises(PramError, match="no descriptors"):
        Localizer(m0, FakeRecognizer(f0.keypoints, one_hot_probs(l0, 4)), FakeExtractor(f0),
                  NearestNeighborMatcher(), LocalizerConfig())


def test_poselib_backend(scene):
    m, R, t, feats, labels = scene
    r = make_localizer(m, feats, one_hot_probs(labels, m.num_landmarks), pose_backend="poselib"
                       ).localize_features(feats, CAM)
    assert r.success and pose_error(r.R, r.t, R, t)[0] < 0.01


def test_localize_many_and_pose_file(scene, tmp_path):
    m, R, t, feats, labels = scene
    loc = make_localizer(m, feats, one_hot_probs(labels, m.num_landmarks), extractor=FakeExtractor(feats))
    good = tmp_path / "good.png"
    cv2.imwrite(str(good), np.full((H, W, 3), 128, np.uint8))
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"not a jpeg at all")
    items = [("q/good.png", good, CAM), ("q/bad.jpg", bad, CAM), ("q/missing.png", tmp_path / "nope.png", CAM)]
    res = loc.localize_many(items)
    assert list(res) == ["q/good.png", "q/bad.jpg", "q/missing.png"]
    assert res["q/good.png"].success
    assert not res["q/bad.jpg"].success and "corrupt" in res["q/bad.jpg"].reason
    assert not res["q/missing.png"].success and "not found" in res["q/missing.png"].reason
    out = tmp_path / "poses.txt"
    assert write_poses(out, {n: r.pose for n, r in res.items() if r.success}) == 1
    poses = read_poses(out)
    assert list(poses) == ["q/good.png"]
    Rr, tr = poses["q/good.png"].R, poses["q/good.png"].t
    assert pose_error(Rr, tr, res["q/good.png"].R, res["q/good.png"].t)[0] < 1e-6
    with pytest.raises(PramError, match="q/good.png"):
        loc.localize_many([("q/good.png", good, Camera("PINHOLE", 10, 10, np.array([5.0, 5, 5, 5])))])


def test_blank_image_with_xfeat(scene):
    """A real XFeat extractor finds nothing (or nothing usable) on a blank image: a clean miss."""
    from pram.config import FeatureConfig
    from pram.features import get_extractor
    m, R, t, feats, labels = scene
    ext = get_extractor(FeatureConfig(name="xfeat"), device="cpu")
    loc = make_localizer(m, feats, one_hot_probs(labels, m.num_landmarks), extractor=ext)
    r = loc.localize(np.full((H, W, 3), 255, np.uint8), CAM)
    assert not r.success and r.R is None
    assert r.reason == "no keypoints" or r.reason.startswith(("all keypoints rejected", "no landmark"))
    assert r.timings_ms["features"] > 0


def test_from_work_loads_everything(tmp_path):
    torch = pytest.importorskip("torch")
    from pram.mapfile import compute_map_id, save_map
    from pram.recognition.model import Recognizer, recognizer_config, save_recognizer
    m = synthetic_map(num_landmarks=3, points_per_landmark=100, dim=128)
    m = dataclasses.replace(m, feature_name="sift")
    m.map_id = compute_map_id(m)
    save_map(m, tmp_path / "map.h5")
    torch.manual_seed(0)
    model = Recognizer(recognizer_config("cpu", 128, m.num_landmarks + 1))
    save_recognizer(tmp_path / "recognizer.pt", model, m.map_id)
    loc = Localizer.from_work(tmp_path, device="cpu")
    assert loc.map.map_id == m.map_id and loc.extractor.name == "sift" and loc.matcher.name == "nn"
    r = loc.localize(np.zeros((H, W, 3), np.uint8), CAM)
    assert not r.success and r.reason
    # recognition_int8: the linear layers quantized, probabilities close to the float model's
    from pram.config import PramConfig
    cfg = PramConfig()
    cfg.localizer.recognition_int8 = True
    q = Localizer.from_work(tmp_path, cfg, device="cpu")
    assert not any(isinstance(mod, torch.nn.Linear) for mod in q.recognizer.modules())
    rng = np.random.default_rng(0)
    kp = rng.uniform(0, 600, (300, 2)).astype(np.float32)
    d = rng.normal(size=(300, 128)).astype(np.float32)
    p_float, p_int8 = (x.recognizer.predict(kp, d, (W, H)) for x in (loc, q))
    assert p_int8.shape == p_float.shape and np.abs(p_int8 - p_float).max() < 0.1
    assert any(isinstance(mod, torch.nn.Linear) for mod in loc.recognizer.modules())  # the float one untouched
    save_recognizer(tmp_path / "recognizer.pt", model, "another-map")
    with pytest.raises(PramError, match="trained for map"):
        Localizer.from_work(tmp_path, device="cpu")


def test_one_localizer_serves_two_threads():
    from concurrent.futures import ThreadPoolExecutor
    m = synthetic_map()
    queries = []
    for i, y in enumerate((-1.5, -0.4, 0.3, 1.2, 2.0)):
        R, t = query_pose(y)
        feats, labels = synthetic_query(m, R, t, seed=10 + i)
        queries.append((feats, one_hot_probs(labels, m.num_landmarks, seed=20 + i)))

    class ByKeypoints:
        num_classes = m.num_landmarks + 1

        def predict(self, keypoints, descriptors, image_size, max_tokens=None):
            return next(p for f, p in queries if np.array_equal(f.keypoints, keypoints))

    loc = Localizer(m, ByKeypoints(), None, NearestNeighborMatcher(ratio_test=0.9), LocalizerConfig())
    alone = [loc.localize_features(f, CAM) for f, _ in queries]
    assert all(r.success for r in alone)
    with ThreadPoolExecutor(2) as pool:
        together = list(pool.map(lambda q: loc.localize_features(q[0], CAM), queries * 4))
    for a, b in zip(alone * 4, together):
        assert b.success and b.landmark == a.landmark and b.num_inliers == a.num_inliers
        np.testing.assert_array_equal(a.R, b.R)
        np.testing.assert_array_equal(a.t, b.t)


def test_result_holds_what_the_localizer_saw(scene):
    m, R, t, feats, labels = scene
    loc = make_localizer(m, feats, one_hot_probs(labels, m.num_landmarks))
    r = loc.localize_features(feats, CAM)
    assert r.success and r.features is feats
    # per-keypoint labels: 0 where rejected as an outlier, else the landmark it was assigned
    assert r.labels.shape == (len(feats),) and set(np.unique(r.labels)) <= set(range(m.num_landmarks + 1))
    assert np.all(r.labels[labels == 0] == 0) and np.mean(r.labels[labels > 0] == labels[labels > 0]) > 0.95
    assert r.attempts and r.attempts[0].label == r.candidates[0] and r.attempts[-1].label == r.landmark
    assert r.attempts[-1].num_inliers == r.initial_inliers >= loc.cfg.min_inliers
    # the final 2D-3D matches and their inlier mask reproduce the pose's inlier count
    assert r.matches.shape == (r.num_matches, 2) and r.inliers.sum() == r.num_inliers
    uv, _ = project_points(m.xyz[r.matches[r.inliers, 1]], r.R, r.t, CAM)
    assert np.median(np.linalg.norm(uv - feats.keypoints[r.matches[r.inliers, 0]], axis=1)) < 2.0
    assert 0 < r.confidence <= 1
    d = r.to_dict()
    assert d["success"] and len(d["qvec"]) == 4 and len(d["center"]) == 3 and "features" not in d
    failed = loc.localize_features(Features(np.zeros((0, 2), np.float32), np.zeros(0, np.float32),
                                            np.zeros((0, 64), np.float32), (W, H)), CAM)
    assert not failed.success and failed.confidence == 0 and failed.reason == "no keypoints"


def test_second_chance_accepts_a_pose_its_covisible_landmarks_confirm(scene):
    m, R, t, feats, labels = scene
    prob = one_hot_probs(labels, m.num_landmarks)
    n_own = max(np.bincount(labels)[1:])  # no landmark alone can reach lambda_i below
    strict = dict(min_inliers=int(n_own) + 40, min_candidate_keypoints=8)
    paper = make_localizer(m, feats, prob, covisible_verification_ratio=0.0, **strict).localize_features(feats, CAM)
    assert not paper.success and "no landmark passed verification" in paper.reason
    r = make_localizer(m, feats, prob, **strict).localize_features(feats, CAM)
    assert r.success and r.verified_by_covisible and r.refined and r.num_inliers >= strict["min_inliers"]
    assert r.initial_inliers < strict["min_inliers"]
    dt, dr = pose_error(r.R, r.t, R, t)
    assert dt < 0.02 and dr < 0.2
    # a candidate too far below lambda_i is not refined at all
    far = make_localizer(m, feats, prob, covisible_verification_ratio=0.5, min_inliers=4 * int(n_own),
                         min_candidate_keypoints=8).localize_features(feats, CAM)
    assert not far.success and not far.verified_by_covisible


def test_pooled_pose_adds_the_matches_of_covisible_landmarks(scene):
    m, R, t, feats, labels = scene
    prob = one_hot_probs(labels, m.num_landmarks)
    loc = make_localizer(m, feats, prob, refine_pooled_landmarks=2)
    res = LocalizationResult(False)
    cand, query_sets, _ = loc.rank(prob, res)
    verified, _ = loc.verify(feats, CAM, cand, query_sets, res)
    pooled = loc.pooled_pose(feats, CAM, cand, verified)
    # two more landmarks' keypoints matched with their VRFs: more inliers than one landmark alone
    assert pooled is not verified.pose and pooled.num_inliers > verified.pose.num_inliers
    dt, dr = pose_error(pooled.R, pooled.t, R, t)
    assert dt < 0.02 and dr < 0.2
    r = loc.localize_features(feats, CAM)
    assert r.success and r.refined
    dt, dr = pose_error(r.R, r.t, R, t)
    assert dt < 0.02 and dr < 0.2
    # nothing to pool with: the verified pose is the start
    alone = make_localizer(m, feats, prob, refine_pooled_landmarks=1)
    alone.covisible = {lab: np.array([lab]) for lab in alone.covisible}
    assert alone.pooled_pose(feats, CAM, cand, verified) is verified.pose


class CountingMatcher(NearestNeighborMatcher):
    """The test's stand-in for a learned matcher: mutual nearest neighbours with a looser ratio test
    than LocalizerConfig.nn_ratio_test, and a count of its calls."""

    def __init__(self):
        super().__init__(ratio_test=1.0)
        self.calls = 0

    def match(self, f0, f1):
        self.calls += 1
        return super().match(f0, f1)


def test_nearest_neighbours_first_skip_the_matcher_when_they_verify(scene):
    m, R, t, feats, labels = scene
    prob = one_hot_probs(labels, m.num_landmarks)
    matcher = CountingMatcher()
    loc = Localizer(m, FakeRecognizer(feats.keypoints, prob), None, matcher, LocalizerConfig(match_nn_first=True))
    r = loc.localize_features(feats, CAM)
    assert r.success and r.verified_by_nearest and matcher.calls == 0
    assert r.attempts[0].matching == "nearest" and r.attempts[0].num_inliers >= 64
    dt, dr = pose_error(r.R, r.t, R, t)
    assert dt < 0.01 and dr < 0.1
    assert r.refine_passes_run >= 1
    # the same query with the option off: the matcher verifies, the pose is as good
    plain = Localizer(m, FakeRecognizer(feats.keypoints, prob), None, CountingMatcher(),
                      LocalizerConfig(match_nn_first=False))
    p = plain.localize_features(feats, CAM)
    assert p.success and not p.verified_by_nearest and p.attempts[0].matching == "matcher"
    assert abs(pose_error(p.R, p.t, R, t)[0] - dt) < 0.005


def test_nearest_neighbours_that_fail_fall_back_to_the_matcher(scene):
    m, R, t, feats, labels = scene
    prob = one_hot_probs(labels, m.num_landmarks)
    # a strict ratio test leaves too few nearest-neighbour matches for lambda_i: the learned matcher
    # (here a ratio test of 1.0) runs for that candidate and verifies it
    matcher = CountingMatcher()
    loc = Localizer(m, FakeRecognizer(feats.keypoints, prob), None, matcher,
                    LocalizerConfig(match_nn_first=True, nn_ratio_test=0.05))
    r = loc.localize_features(feats, CAM)
    assert r.success and not r.verified_by_nearest and matcher.calls >= 1
    assert r.attempts[-1].matching == "matcher" and r.attempts[-1].num_inliers >= 64
    dt, dr = pose_error(r.R, r.t, R, t)
    assert dt < 0.01 and dr < 0.1


def map_with_twin(m: LandmarkMap, src: int, shift=(0.0, 20.0, 0.0)) -> LandmarkMap:
    """m plus landmark L+1: a copy of landmark `src` (same descriptors) moved by `shift`, with its VRF
    moved alike and no co-visible landmark, as the same office in another part of a building."""
    shift = np.asarray(shift, np.float64)
    ids = np.nonzero(m.point_landmark == src)[0]
    i = src - 1
    R = qvec_to_rotmat(m.vrf_qvec[i])
    twin_t = m.vrf_tvec[i] - R @ shift  # the VRF's centre moves by `shift`
    return dataclasses.replace(
        m, xyz=np.concatenate([m.xyz, m.xyz[ids] + shift]),
        descriptors=np.concatenate([m.descriptors, m.descriptors[ids]]),
        point_landmark=np.concatenate([m.point_landmark, np.full(len(ids), m.num_landmarks + 1, np.int32)]),
        landmark_scene=np.concatenate([m.landmark_scene, [0]]).astype(np.int32),
        vrf_camera_model=[*m.vrf_camera_model, m.vrf_camera_model[i]],
        vrf_camera_size=np.concatenate([m.vrf_camera_size, m.vrf_camera_size[i:i + 1]]),
        vrf_camera_params=np.concatenate([m.vrf_camera_params, m.vrf_camera_params[i:i + 1]]),
        vrf_qvec=np.concatenate([m.vrf_qvec, m.vrf_qvec[i:i + 1]]),
        vrf_tvec=np.concatenate([m.vrf_tvec, twin_t[None]]))


def test_check_alternative_copies_every_pose_field():
    """check_alternative copies a kept alternative's pose through _POSE_FIELDS: every field of
    LocalizationResult is either the pose's or the query's, so a new field has to be placed."""
    import dataclasses

    from pram.localization.base import LocalizationResult
    from pram.localization.localizer import _POSE_FIELDS, _QUERY_FIELDS

    names = {f.name for f in dataclasses.fields(LocalizationResult)}
    assert not set(_POSE_FIELDS) & set(_QUERY_FIELDS)
    assert set(_POSE_FIELDS) | set(_QUERY_FIELDS) == names


def test_check_alternative_takes_the_room_its_surroundings_confirm(scene):
    m, R, t, feats, labels = scene
    counts = np.bincount(labels, minlength=m.num_landmarks + 1)
    src = int(np.argmax(counts[1:]) + 1)
    twin_map = map_with_twin(m, src)
    twin = twin_map.num_landmarks
    # the recognizer names the twin, with top confidence, for the keypoints of `src`
    prob = np.zeros((len(labels), twin + 1), np.float32)
    prob[:, :-1] = one_hot_probs(labels, m.num_landmarks)
    prob[labels == src] = 0.0
    prob[labels == src, twin] = 0.99
    prob[labels == src, 0] = 0.01
    first = make_localizer(twin_map, feats, prob).localize_features(feats, CAM)
    assert first.success and first.candidates[0] == twin and first.landmark == twin
    assert pose_error(first.R, first.t, R, t)[0] > 10  # the twin's place, 20 m away
    checked = make_localizer(twin_map, feats, prob, check_alternative=True).localize_features(feats, CAM)
    assert checked.success and checked.landmark != twin
    assert checked.num_inliers > first.num_inliers
    assert checked.candidates_tried > first.candidates_tried
    dt, dr = pose_error(checked.R, checked.t, R, t)
    assert dt < 0.02 and dr < 0.2
    # with no twin, checking the alternative changes nothing
    plain = make_localizer(m, feats, one_hot_probs(labels, m.num_landmarks)).localize_features(feats, CAM)
    again = make_localizer(m, feats, one_hot_probs(labels, m.num_landmarks),
                           check_alternative=True).localize_features(feats, CAM)
    assert again.landmark == plain.landmark and np.allclose(again.t, plain.t)
