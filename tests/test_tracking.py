"""Frame-to-frame tracking on a synthetic map whose frames are projections of its points."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from pram.cli import main
from pram.config import LocalizerConfig, TrackerConfig
from pram.features.base import Features
from pram.features.sift import NearestNeighborMatcher
from pram.geometry import Camera, pose_error, project_points, rotmat_to_qvec
from pram.localization.localizer import Localizer
from pram.localization.tracker import Tracker, predict_pose, tracking_stats
from pram.mapfile import LandmarkMap
from helpers import look_at_rt as look_at

W, H = 640, 480
CAM = Camera("PINHOLE", W, H, np.array([500.0, 500.0, W / 2, H / 2]))
L = 6  # landmarks along the wall, 1.5 m each


def wall_map(points_per_landmark=400, dim=64, seed=0) -> LandmarkMap:
    """Points on a thick wall at x ~ 5 split into L landmarks along y; neighbours are co-visible."""
    rng = np.random.default_rng(seed)
    edges = np.linspace(-4.5, 4.5, L + 1)
    n = points_per_landmark
    xyz = np.concatenate([np.stack([rng.uniform(4.7, 5.3, n), rng.uniform(edges[k], edges[k + 1], n),
                                    rng.uniform(0.0, 3.0, n)], 1) for k in range(L)])
    labels = np.repeat(np.arange(1, L + 1, dtype=np.int32), n)
    desc = rng.normal(size=(len(xyz), dim)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    qv, tv = [], []
    for k in range(L):
        yc = (edges[k] + edges[k + 1]) / 2
        R, t = look_at([2.5, yc, 1.5], [5.0, yc, 1.5])
        qv.append(rotmat_to_qvec(R))
        tv.append(t)
    params = np.zeros((L, 8))
    params[:, :4] = CAM.params
    return LandmarkMap(
        map_id="wall", feature_name="xfeat", descriptor_dim=dim, scene_names=["wall"], xyz=xyz,
        descriptors=desc.astype(np.float16), point_landmark=labels, landmark_scene=np.zeros(L, np.int32),
        vrf_camera_model=["PINHOLE"] * L, vrf_camera_size=np.tile([W, H], (L, 1)).astype(np.int32),
        vrf_camera_params=params, vrf_qvec=np.array(qv), vrf_tvec=np.array(tv),
        covisibility=np.array([[a, a + 1, 50] for a in range(1, L)], np.int32))


def frame_features(m: LandmarkMap, R, t, seed, noise_px=0.5, num_distractors=300):
    """The visible map points projected (+ noise) with their descriptors (+ noise), plus distractors.
    Returns (features, true landmark of each keypoint, 0 for distractors)."""
    rng = np.random.default_rng(seed)
    uv, z = project_points(m.xyz, R, t, CAM)
    vis = np.nonzero((z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] < H - 1))[0]
    kp = uv[vis] + rng.normal(scale=noise_px, size=(len(vis), 2))
    d = np.asarray(m.descriptors[vis], np.float32) + rng.normal(scale=0.05, size=(len(vis), m.descriptor_dim))
    kp = np.concatenate([kp, rng.uniform([0, 0], [W - 1, H - 1], (num_distractors, 2))]).astype(np.float32)
    d = np.concatenate([d, rng.normal(size=(num_distractors, m.descriptor_dim))]).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    labels = np.concatenate([m.point_landmark[vis], np.zeros(num_distractors, np.int32)])
    perm = rng.permutation(len(kp))
    return Features(kp[perm], np.ones(len(kp), np.float32), d[perm], (W, H)), labels[perm]


class OracleRecognizer:
    """The true landmark with probability 0.9 for registered keypoint sets; "no 3D point" otherwise.
    Counts its calls: a tracked frame must not need it."""

    def __init__(self, num_landmarks):
        self.num_classes = num_landmarks + 1
        self.known: dict[bytes, np.ndarray] = {}
        self.calls = 0

    def register(self, feats: Features, labels: np.ndarray) -> None:
        prob = np.full((len(labels), self.num_classes), 0.1 / (self.num_classes - 1), np.float32)
        prob[np.arange(len(labels)), labels] = 0.9
        prob[labels == 0, 0] = 0.95
        self.known[feats.keypoints.tobytes()] = prob

    def predict(self, keypoints, descriptors, image_size, max_tokens=None):
        self.calls += 1
        prob = self.known.get(np.asarray(keypoints).tobytes())
        if prob is None:
            prob = np.zeros((len(keypoints), self.num_classes), np.float32)
            prob[:, 0] = 1.0
        return prob


def path_pose(s):
    """A smooth hand-held-like path along the wall (s in metres along y), gently weaving and turning."""
    c = np.array([2.2 + 0.1 * np.sin(3 * s), s, 1.5 + 0.05 * np.sin(5 * s)])
    return look_at(c, [5.0, s + 0.3 * np.sin(2 * s), 1.5])


@pytest.fixture(scope="module")
def wall():
    m = wall_map()
    rec = OracleRecognizer(m.num_landmarks)
    loc = Localizer(m, rec, None, NearestNeighborMatcher(ratio_test=0.9), LocalizerConfig())
    return m, rec, loc


def sequence(m, rec, ys, seed=10):
    out = []
    for i, y in enumerate(ys):
        R, t = path_pose(y)
        f, lab = frame_features(m, R, t, seed + i)
        rec.register(f, lab)
        out.append((f, R, t))
    return out


# ----------------------------------------------------------------------------------------------


def test_predict_pose_constant_velocity_exact():
    poses = [look_at([0.1 * k, 0.02 * k * k, 1.0], [5.0, 0.2 * k, 1.0]) for k in range(2)]
    # a screw motion applied twice: the prediction of the third pose is exact
    R0, t0 = poses[0]
    R1, t1 = poses[1]
    Rv, tv = R1 @ R0.T, t1 - R1 @ R0.T @ t0
    R2, t2 = Rv @ R1, Rv @ t1 + tv
    Rp, tp = predict_pose(poses)
    assert pose_error(Rp, tp, R2, t2)[0] < 1e-9 and pose_error(Rp, tp, R2, t2)[1] < 1e-6
    Rp, tp = predict_pose(poses, constant_velocity=False)
    assert np.allclose(Rp, R1) and np.allclose(tp, t1)
    Rp, tp = predict_pose(poses[:1])
    assert np.allclose(Rp, R0) and np.allclose(tp, t0)


def test_synthetic_sequence_is_tracked_exactly(wall):
    m, rec, loc = wall
    frames = sequence(m, rec, np.linspace(-2.0, 0.25, 16))  # 15 cm and up to 3 deg per frame
    tracker = Tracker(loc)
    calls = rec.calls
    out = [tracker.track_features(f, CAM, f"f{i}") for i, (f, _, _) in enumerate(frames)]
    assert [o.mode for o in out] == ["relocalized"] + ["tracked"] * 15, [(o.mode, o.reason) for o in out]
    assert rec.calls - calls == 1  # the recognizer ran for the first frame only
    for o, (_, R, t) in zip(out, frames):
        dt, dr = pose_error(o.R, o.t, R, t)
        assert dt < 0.01 and dr < 0.1, (o.name, dt, dr)
        assert o.num_inliers >= 64 and set(o.timings_ms) == {"features", "tracking", "relocalization", "total"}
    assert out[0].note == "no previous pose" and out[0].landmark is not None and out[0].reason == ""
    assert all(o.timings_ms["relocalization"] == 0 for o in out[1:])
    # one result type, tracked or not: the frame's place, its 2D-3D matches and their inliers
    assert [o.frame_index for o in out] == list(range(16)) and [o.name for o in out[:2]] == ["f0", "f1"]
    assert out[0].relocalization is not None and out[0].relocalization.landmark == out[0].landmark
    for o in out[:3]:
        assert o.success and o.matches.shape == (o.num_matches, 2) and o.inliers.sum() == o.num_inliers
        uv, _ = project_points(m.xyz[o.matches[o.inliers, 1]], o.R, o.t, CAM)
        assert np.median(np.linalg.norm(uv - o.features.keypoints[o.matches[o.inliers, 0]], axis=1)) < 2.0
        assert 0 < o.confidence <= 1 and o.to_dict()["mode"] == o.mode
    # the camera moves over 2.5 m: landmarks it did not see at the start are picked up on the way
    first_seen = set(tracker.localizer.covisible_with(out[0].landmark).tolist())
    assert tracker._landmarks and not set(tracker._landmarks) <= first_seen
    s = tracking_stats(out)
    assert s["tracked_share"] == 15 / 16 and s["relocalized_share"] == 1 / 16 and s["lost_share"] == 0
    assert s["median_ms_per_frame"] > 0 and len(s["frames"]) == 16 and s["frames"][1]["mode"] == "tracked"
    assert s["frames"][0]["note"] == "no previous pose" and s["frames"][15]["frame_index"] == 15


def test_cut_is_recovered_by_relocalization(wall):
    m, rec, loc = wall
    frames = sequence(m, rec, list(np.linspace(-3.0, -2.5, 6)) + list(np.linspace(2.0, 2.3, 4)), seed=40)
    tracker = Tracker(loc)
    out = [tracker.track_features(f, CAM, f"f{i}") for i, (f, _, _) in enumerate(frames)]
    modes = [o.mode for o in out]
    assert modes == ["relocalized"] + ["tracked"] * 5 + ["relocalized"] + ["tracked"] * 3, modes
    assert out[6].note.startswith("tracking")  # it tried to track first, and verification refused
    for o, (_, R, t) in zip(out, frames):
        dt, dr = pose_error(o.R, o.t, R, t)
        assert dt < 0.01 and dr < 0.1, (o.name, o.mode, dt, dr)


def test_fast_camera_is_tracked_once_its_motion_is_known(wall):
    """35 cm a frame moves the wall's points ~60 px, beyond the first radius (40 px) from the last pose:
    the second frame is relocalized, and the motion between the two relocalized frames predicts the
    third well enough to track it, and the frames after it."""
    m, rec, loc = wall
    frames = sequence(m, rec, np.linspace(-3.0, 1.2, 13), seed=60)
    tracker = Tracker(loc)
    out = [tracker.track_features(f, CAM, f"f{i}") for i, (f, _, _) in enumerate(frames)]
    modes = [o.mode for o in out]
    assert modes[:3] == ["relocalized"] * 2 + ["tracked"], [(o.mode, o.reason) for o in out]
    # from then on Algorithm 1 runs where an inlier check asks for it; tracking fails only on the frame
    # after such a check (predicted from the last pose), and the frame after that is tracked again
    reasons = [(o.mode, o.note) for o in out]
    for i in range(2, len(out)):
        if out[i].note.startswith("tracking"):
            assert out[i - 1].note.startswith("tracked "), reasons
            assert i + 1 == len(out) or out[i + 1].mode == "tracked", reasons
    assert modes.count("tracked") >= 8, reasons
    for o, (_, R, t) in zip(out, frames):
        dt, dr = pose_error(o.R, o.t, R, t)
        assert dt < 0.01 and dr < 0.1, (o.name, o.mode, dt, dr)


def test_motion_check_refuses_a_jump(wall):
    """A pose far from the prediction is not accepted as tracked even with many inliers."""
    from pram.config import TrackerConfig
    m, rec, loc = wall
    frames = sequence(m, rec, [-1.0, -0.9, -0.8], seed=70)
    tracker = Tracker(loc, TrackerConfig(max_translation_m=1e-4, max_rotation_deg=1e-3))
    out = [tracker.track_features(f, CAM) for f, _, _ in frames]
    assert [o.mode for o in out] == ["relocalized"] * 3
    assert "jumps" in out[1].note and "jumps" in out[2].note


def test_look_alike_frame_at_the_prediction_is_not_tracked(wall):
    """Keypoints exactly where the prediction projects the map points, with descriptors only alike
    (cosine ~0.65, as repeated texture seen from elsewhere): any pose near the prediction collects
    matches within the radius, so the descriptor test has to refuse them."""
    from pram.config import TrackerConfig
    m, rec, loc = wall
    frames = sequence(m, rec, [-1.0, -0.95, -0.9], seed=60)
    R2, t2 = predict_pose([(frames[1][1], frames[1][2]), (frames[2][1], frames[2][2])])
    f, _ = frame_features(m, R2, t2, seed=61, num_distractors=0)
    rng = np.random.default_rng(62)
    alike = f.descriptors + rng.normal(size=f.descriptors.shape) * (1.15 / np.sqrt(64))
    alike /= np.linalg.norm(alike, axis=1, keepdims=True)
    sim = np.sum(alike * f.descriptors, 1)
    assert 0.55 < np.median(sim) < 0.75
    look_alike = Features(f.keypoints, f.scores, alike.astype(np.float32), (W, H))
    for cfg, expected in ((TrackerConfig(), "lost"), (TrackerConfig(descriptor_min_sim=0.5), "tracked")):
        tracker = Tracker(loc, cfg)
        out = [tracker.track_features(x, CAM) for x in [frames[0][0], frames[1][0], frames[2][0], look_alike]]
        assert [o.mode for o in out] == ["relocalized", "tracked", "tracked", expected], (cfg, out[-1].reason)


def test_inlier_drop_is_checked_by_relocalization(wall):
    m, rec, loc = wall
    frames = sequence(m, rec, [0.5, 0.6, 0.7, 0.8], seed=100)
    f3 = frames[3][0]
    few = f3.subset(np.arange(0, len(f3), 3))  # a third of the keypoints: the tracked inliers fall
    for known, reason in ((True, "tracked inliers fell from"), (False, "relocalization failed, kept")):
        if known:
            uv, _ = project_points(m.xyz, frames[3][1], frames[3][2], CAM)
            near = np.linalg.norm(uv[None, :, :] - few.keypoints[:, None, :], axis=2)
            lab = np.where(near.min(1) < 3.0, m.point_landmark[near.argmin(1)], 0)
            rec.register(few, lab)
        else:
            rec.known.pop(few.keypoints.tobytes(), None)
        tracker = Tracker(loc)
        out = [tracker.track_features(f, CAM) for f in [frames[0][0], frames[1][0], frames[2][0], few]]
        assert [o.mode for o in out[:3]] == ["relocalized", "tracked", "tracked"], [o.reason for o in out]
        assert reason in out[3].note and out[3].num_inliers < 0.6 * out[2].num_inliers and out[3].reason == ""
        reloc = out[3].relocalization
        assert reloc is not None and reloc.success == known  # Algorithm 1 checked the tracked pose
        if known:  # the pose with more inliers of the two is kept
            assert out[3].num_inliers >= reloc.num_inliers
            assert out[3].mode == ("relocalized" if out[3].num_inliers == reloc.num_inliers else "tracked")
        else:
            assert out[3].mode == "tracked"
        assert pose_error(out[3].R, out[3].t, frames[3][1], frames[3][2])[0] < 0.01
        nxt = tracker.track_features(frames[3][0], CAM)  # the track goes on from the kept pose
        assert nxt.mode == "tracked"


def test_frame_without_keypoints_does_not_end_the_track(wall):
    m, rec, loc = wall
    frames = sequence(m, rec, np.linspace(-1.0, -0.2, 7), seed=80)
    empty = Features(np.zeros((0, 2), np.float32), np.zeros(0, np.float32), np.zeros((0, 64), np.float32), (W, H))
    feats = [f for f, _, _ in frames]
    feats.insert(3, empty)
    tracker = Tracker(loc)
    out = [tracker.track_features(f, CAM, f"f{i}") for i, f in enumerate(feats)]
    modes = [o.mode for o in out]
    assert modes == ["relocalized", "tracked", "tracked", "lost", "relocalized", "tracked", "tracked", "tracked"]
    assert out[3].reason == "no keypoints" and out[3].R is None
    for o, (_, R, t) in zip([o for o in out if o.success], frames):
        assert pose_error(o.R, o.t, R, t)[0] < 0.01


def test_unrecognizable_frame_is_lost_and_next_relocalizes(wall):
    m, rec, loc = wall
    frames = sequence(m, rec, [0.0, 0.1, 0.2], seed=90)
    rng = np.random.default_rng(0)
    noise = Features(rng.uniform([0, 0], [W - 1, H - 1], (500, 2)).astype(np.float32), np.ones(500, np.float32),
                     rng.normal(size=(500, 64)).astype(np.float32), (W, H))
    tracker = Tracker(loc)
    out = [tracker.track_features(f, CAM) for f in [frames[0][0], noise, frames[1][0], frames[2][0]]]
    assert [o.mode for o in out] == ["relocalized", "lost", "relocalized", "tracked"]
    assert "relocalization failed" in out[1].reason


def test_track_sequence_reads_images_and_checks_intrinsics(wall, tmp_path):
    from pram import PramError
    m, rec, _ = wall
    feats = sequence(m, rec, [0.0, 0.1], seed=95)

    class ListExtractor:  # gives the prepared features of the frames in order
        name, descriptor_dim = "list", 64

        def __init__(self, fs):
            self.fs = list(fs)

        def extract(self, image):
            return self.fs.pop(0)

    loc2 = Localizer(m, rec, ListExtractor(f for f, _, _ in feats), NearestNeighborMatcher(ratio_test=0.9),
                     LocalizerConfig())
    img = tmp_path / "a.png"
    cv2.imwrite(str(img), np.full((H, W, 3), 100, np.uint8))
    bad = tmp_path / "b.png"
    bad.write_bytes(b"not an image")
    out = Tracker(loc2).track_sequence([("a.png", img, CAM), ("b.png", bad, CAM),
                                        ("c.png", np.zeros((H, W, 3), np.uint8), CAM)])
    assert [o.mode for o in out] == ["relocalized", "lost", "relocalized"]
    assert "corrupt" in out[1].reason and [o.frame_index for o in out] == [0, 1, 2]
    small = Camera("PINHOLE", 320, 240, np.array([250.0, 250.0, 160, 120]))
    with pytest.raises(PramError, match="frame a.png: camera intrinsics are for 320x240"):
        Tracker(loc2).track_sequence([("a.png", img, small)])


# ----------------------------------------------------------------------------------------------
# the command


def run_cli(capsys, *argv):
    code = main([str(a) for a in argv])
    err = capsys.readouterr().err
    return code, err


def write_video(path, frames, size=(64, 48)):
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, size)
    assert vw.isOpened()
    for i in range(frames):
        vw.write(np.full((size[1], size[0], 3), 20 * i, np.uint8))
    vw.release()


def test_cli_bad_inputs_one_line_errors(capsys, tmp_path):
    cam = "PINHOLE 640 480 500 500 320 240"
    (tmp_path / "imgs").mkdir()
    lst = tmp_path / "list.txt"
    lst.write_text("a.png\n")
    cases = [
        (["--images", tmp_path / "imgs", "--list", tmp_path / "nope.txt", "--camera", cam], "frame list not found"),
        (["--images", tmp_path / "nodir", "--list", lst, "--camera", cam], "image folder not found"),
        (["--images", tmp_path / "imgs", "--list", lst, "--camera", cam], "image not found"),
        (["--images", tmp_path / "imgs", "--list", lst], "no intrinsics for a.png"),
        (["--images", tmp_path / "imgs", "--list", lst, "--camera", "PINHOLE 640 x"], "--camera"),
        (["--video", tmp_path / "nope.avi", "--camera", cam], "video not found"),
        (["--video", lst, "--camera", cam], "cannot open video"),
        (["--camera", cam], "give --images DIR and --list"),
    ]
    empty = tmp_path / "empty.avi"
    write_video(empty, 0)
    if empty.is_file():
        cases.append((["--video", empty, "--camera", cam], "video"))
    clip = tmp_path / "clip.avi"
    write_video(clip, 3)
    cases.append((["--video", clip, "--camera", cam], "--camera is for 640x480 images but the video's "
                                                     "frames are 64x48"))
    cases.append((["--video", clip], "--video needs --camera"))
    for extra, msg in cases:
        code, err = run_cli(capsys, "track", tmp_path / "work", "--out", tmp_path / "p.txt", *extra)
        assert code == 1, (extra, err)
        assert err.startswith("pram: error: ") and msg in err and err.count("\n") == 1, (extra, err)
    code, err = run_cli(capsys, "track", tmp_path / "work", "--out", tmp_path / "p.txt", "--video", clip,
                        "--camera", "PINHOLE 64 48 50 50 32 24")
    assert code == 1 and "no map in" in err
    assert not (tmp_path / "p.txt").exists()


def test_cli_tracks_a_video_end_to_end(capsys, tmp_path):
    """A real WORK (synthetic SIFT map, untrained recognizer) on a real video: nothing can be localized,
    every frame is reported lost, and the pose file and statistics are written."""
    pytest.importorskip("torch")
    import dataclasses

    import torch

    from pram.mapfile import compute_map_id, save_map
    from pram.recognition.model import Recognizer, recognizer_config, save_recognizer
    m = dataclasses.replace(wall_map(points_per_landmark=50, dim=128), feature_name="sift")
    m.map_id = compute_map_id(m)
    work = tmp_path / "work"
    work.mkdir()
    save_map(m, work / "map.h5")
    torch.manual_seed(0)
    save_recognizer(work / "recognizer.pt", Recognizer(recognizer_config("cpu", 128, m.num_landmarks + 1)), m.map_id)
    clip = tmp_path / "clip.avi"
    write_video(clip, 4, size=(160, 120))
    out, stats = tmp_path / "poses.txt", tmp_path / "stats.json"
    code = main(["track", str(work), "--video", str(clip), "--camera", "PINHOLE 160 120 120 120 80 60",
                 "--out", str(out), "--json", str(stats), "--step", "2"])
    assert code == 0, capsys.readouterr().err
    assert out.is_file() and out.read_text() == ""
    s = json.loads(stats.read_text())
    assert s["num_frames"] == 2 and [f["name"] for f in s["frames"]] == ["frame_000000.png", "frame_000002.png"]
    assert s["lost_share"] == 1.0 and s["tracked_share"] == 0.0 and s["median_ms_per_frame"] > 0


def test_tracking_benchmark_table_and_recovery(wall):
    """benchmarks/tracking.py's comparison on the synthetic wall: both methods, shares, recovery."""
    import importlib.util
    import sys
    from pathlib import Path

    from pram.geometry import Pose
    spec = importlib.util.spec_from_file_location(
        "bench_tracking", Path(__file__).resolve().parents[1] / "benchmarks" / "tracking.py")
    bench = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = bench  # its dataclasses resolve their module
    spec.loader.exec_module(bench)
    m, rec, _ = wall
    frames = sequence(m, rec, list(np.linspace(-3.0, -2.6, 5)) + list(np.linspace(2.0, 2.4, 5)), seed=120)
    by_image = {}

    class ImageExtractor:  # each frame's image is its index drawn in one pixel
        name, descriptor_dim = "by-image", 64

        def extract(self, image):
            return by_image[int(image[0, 0, 0])]

    loc = Localizer(m, rec, ImageExtractor(), NearestNeighborMatcher(ratio_test=0.9), LocalizerConfig())
    items, gt = [], {}
    for i, (f, R, t) in enumerate(frames):
        img = np.zeros((H, W, 3), np.uint8)
        img[0, 0, 0] = i
        by_image[i] = f
        items.append((f"f{i}", img, CAM))
        gt[f"f{i}"] = Pose(R, t)
    seq = bench.Sequence("wall with a cut", items, gt, cut=5)
    rows = bench.summarize(seq, bench.run_sequence(loc, seq, {}))
    assert rows["single"]["recall"]["0.05m_5deg"] == 1.0 and rows["tracker"]["recall"]["0.05m_5deg"] == 1.0
    assert rows["tracker"]["tracked_share"] == 0.8 and rows["tracker"]["relocalized_share"] == 0.2
    r = rows["recovery"]
    assert r["first_single_localized"] == "f5" and r["tracker_localizes_it"]
    assert r["tracker_mode_there"] == "relocalized"
    per_frame = rows["tracker"]["frames"]  # the JSON's per-frame record
    assert [per_frame[f"f{i}"]["mode"] for i in (0, 1, 5)] == ["relocalized", "tracked", "relocalized"]
    assert all(v["inliers"] >= 64 for v in per_frame.values()) and rows["single"]["frames"]["f3"]["inliers"] >= 64
    md = bench.table([(seq.name, rows)])
    assert "| wall with a cut | 10 | single image | 1.00 | 1.00 | 1.00 | 1.00 |" in md and "80 / 20 / 0 %" in md
    # several seeds: one mean row per sequence; --tracker FIELD=VALUE sets TrackerConfig fields
    means = bench.seed_means([(f"{seq.name}, seed 0", rows), (f"{seq.name}, seed 1", rows)], [0, 1])
    assert [n for n, _ in means] == ["wall with a cut, mean of seeds 0/1"]
    assert means[0][1]["tracker"]["recall"] == rows["tracker"]["recall"]
    assert bench.tracker_config(["polish_radius_px=15", "passes=2"]).polish_radius_px == 15
    assert bench.localizer_overrides(["pose_backend=pycolmap-lm"]) == {"localizer": {"pose_backend": "pycolmap-lm"}}
    with pytest.raises(SystemExit, match="--localizer"):
        bench.localizer_overrides(["no_such_field=1"])
    with pytest.raises(SystemExit):
        bench.tracker_config(["no_such_field=1"])


def test_slow_inlier_loss_is_checked_against_the_last_relocalization(wall):
    """7/8, then 5/8 of the keypoints: never under min_inlier_ratio of the last frame, but the second
    falls under check_inlier_ratio of the relocalized frame, so Algorithm 1 runs on it."""
    m, rec, loc = wall
    frames = sequence(m, rec, [0.5, 0.6, 0.7], seed=100)
    f1, f2 = frames[1][0], frames[2][0]
    thin1 = f1.subset(np.arange(len(f1))[np.arange(len(f1)) % 8 != 0])  # 7/8
    thin2 = f2.subset(np.arange(len(f2))[np.arange(len(f2)) % 8 < 5])  # 5/8
    tracker = Tracker(loc, TrackerConfig(check_inlier_ratio=0.8))
    out = [tracker.track_features(f, CAM) for f in (frames[0][0], thin1, thin2)]
    assert out[0].mode == "relocalized" and out[1].mode == "tracked" and out[1].relocalization is None
    assert out[2].num_inliers >= 0.6 * out[1].num_inliers
    assert out[2].relocalization is not None and "of the last relocalization" in out[2].note
    assert pose_error(out[2].R, out[2].t, frames[2][1], frames[2][2])[0] < 0.01
    off = Tracker(loc, TrackerConfig(check_inlier_ratio=0.0))
    out = [off.track_features(f, CAM) for f in (frames[0][0], thin1, thin2)]
    assert out[2].mode == "tracked" and out[2].relocalization is None


def test_pose_far_from_the_prediction_is_checked(wall):
    """The camera moves 0.02 per frame along the path, then 0.12: the tracked pose lands farther from
    the constant-velocity prediction than check_translation_m and 3x the recent motion, so Algorithm 1
    checks it (the better pose is kept); the smooth frames before are not checked."""
    m, rec, loc = wall
    cfg = TrackerConfig(check_translation_m=0.05)  # the synthetic track holds a 0.10 miss, not 0.15
    frames = sequence(m, rec, [0.5, 0.52, 0.54, 0.56, 0.68], seed=100)
    steps = [pose_error(*frames[i][1:], *frames[i - 1][1:])[0] for i in range(1, 4)]
    miss = pose_error(*frames[4][1:], *predict_pose([frames[2][1:], frames[3][1:]]))[0]
    assert max(cfg.check_translation_m, 3 * max(steps)) < miss < cfg.max_translation_m
    tracker = Tracker(loc, cfg)
    out = [tracker.track_features(f, CAM) for f, _, _ in frames]
    assert [o.relocalization is None for o in out] == [False, True, True, True, False], [o.reason for o in out]
    assert "from the prediction" in out[4].note and out[4].success
    assert pose_error(out[4].R, out[4].t, frames[4][1], frames[4][2])[0] < 0.01
    off = Tracker(loc, TrackerConfig(check_translation_m=10.0, check_rotation_deg=180.0))  # no such check
    out = [off.track_features(f, CAM) for f, _, _ in frames]
    assert out[4].mode == "tracked" and out[4].relocalization is None
