"""Recognizer: loss weights, overfitting a tiny synthetic map, resuming, map binding, precision."""
from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from pram import PramError
from pram.config import TrainConfig
from pram.features.base import Features
from pram.recognition.labels import LabelledPoints
from pram.recognition.model import Recognizer, load_recognizer, predicted_labels, recognizer_config, save_recognizer
from pram.recognition.precision import query_labels, recognition_precision
from pram.recognition.samples import IGNORE, BatchSampler, Sample, TrainingData, transfer_labels
from pram.recognition.train import TrainOptions, loss_weights, train_recognizer, weighted_cross_entropy

TINY = dict(num_blocks=1, num_heads=2, width=32, pos_hidden=(16, 32))


def tiny_map(map_id="map-a", num_landmarks=3):
    return SimpleNamespace(map_id=map_id, num_landmarks=num_landmarks)


def synthetic_data(num_landmarks=3, images=6, points_per_landmark=20, dim=16, seed=0) -> TrainingData:
    """Each landmark's points have their own descriptor; an image sees two landmarks plus clutter."""
    rng = np.random.default_rng(seed)
    desc = rng.normal(size=(num_landmarks, points_per_landmark, dim)).astype(np.float32)
    samples = []
    for i in range(images):
        kp, de, lab = [], [], []
        for l in (i % num_landmarks, (i + 1) % num_landmarks):
            kp.append(rng.uniform(0, 100, (points_per_landmark, 2)))
            de.append(desc[l] + 0.05 * rng.normal(size=desc[l].shape))
            lab.append(np.full(points_per_landmark, l + 1))
        kp.append(rng.uniform(0, 100, (10, 2)))
        de.append(rng.normal(size=(10, dim)))
        lab.append(np.zeros(10))
        samples.append(Sample(f"im{i}", np.concatenate(kp).astype(np.float32),
                              np.concatenate(de).astype(np.float32), (100, 80), np.concatenate(lab).astype(np.int64)))
    return TrainingData(samples, samples, num_landmarks + 1, dim)


def fast_config(**kw) -> TrainConfig:
    base = dict(lr=3e-3, batch_size=4, min_keypoints=30, max_keypoints=60, max_steps=150, max_minutes=60.0,
                eval_every_steps=10**9, checkpoint_every_s=1e9, warmup_fraction=0.05, jitter_px=0.5, scale_range=0.05)
    base.update(kw)
    return TrainConfig(**base)


def test_loss_weights_match_formula():
    labels = torch.tensor([0, 0, 3, 1, 1, 0, 2, 5])  # m0 = 3, m = 8
    w = loss_weights(labels)
    expected = torch.tensor([5 / 8, 5 / 8, 3 / 8, 3 / 8, 3 / 8, 5 / 8, 3 / 8, 3 / 8])
    torch.testing.assert_close(w, expected)
    logits = torch.randn(8, 6)
    ce = -torch.log_softmax(logits, -1)[torch.arange(8), labels]
    torch.testing.assert_close(weighted_cross_entropy(logits, labels), (expected * ce).sum() / 8)
    # ignored entries (augmented keypoints without a known label) are out of m and m0
    lab2 = torch.cat([labels, torch.tensor([IGNORE, IGNORE])])
    lg2 = torch.cat([logits, torch.randn(2, 6)])
    torch.testing.assert_close(weighted_cross_entropy(lg2, lab2), (expected * ce).sum() / 8)


def test_tiny_model_overfits_tiny_map(tmp_path):
    torch.set_num_threads(1)
    data = synthetic_data()
    summary = train_recognizer(tmp_path, fast_config(), TrainOptions(preset="cpu", model_overrides=TINY, data=data,
                                                                     landmark_map=tiny_map(), progress=False))
    assert summary["steps"] == 150
    assert summary["validation_precision"] > 0.95
    model = load_recognizer(tmp_path / "recognizer.pt", "map-a")
    s = data.train[0]
    prob = model.predict(s.keypoints, s.descriptors, s.image_size)
    assert prob.shape == (len(s), 4) and np.allclose(prob.sum(1), 1, atol=1e-5)
    assert (prob.argmax(1) == s.labels).mean() > 0.95
    assert (model.predict_labels(s.keypoints, s.descriptors, s.image_size) == s.labels).mean() > 0.95
    assert model.config.train_label0_share == pytest.approx(10 / 50)  # 10 clutter of 50 keypoints per image
    assert (tmp_path / "training_curves.png").stat().st_size > 1000


@pytest.mark.parametrize("images, budget", [(6, 20), (24, 60)])
def test_default_horizon_grows_with_the_training_samples(tmp_path, images, budget):
    """Without max_steps a run takes horizon_steps, or horizon_epochs passes over its samples where that
    is more (10 passes of 24 samples at batch 4: 60 steps), and its time cap follows the budget."""
    torch.set_num_threads(1)
    cfg = fast_config(max_steps=None, max_minutes=None, horizon_steps=20, horizon_epochs=10.0)
    summary = train_recognizer(tmp_path, cfg, TrainOptions(preset="cpu", model_overrides=TINY,
                                                           data=synthetic_data(images=images),
                                                           landmark_map=tiny_map(), progress=False))
    assert summary["steps"] == summary["step_budget"] == budget
    assert summary["stopped_by"] == "horizon" and summary["reproducible"]
    assert summary["cap_minutes"] == 30.0  # the floor: 3 minutes per 1,000 steps is less


def test_time_cap_follows_the_step_budget_unless_given():
    from pram.config import PramConfig
    from pram.recognition.train import cap_minutes, horizon_steps
    cfg = TrainConfig()
    assert horizon_steps(cfg, 2_000) == 10_000  # the 400-image building: 30 passes already
    assert horizon_steps(cfg, 9_960) == 41_500  # the 2,000-image building: 25 passes of batch 6
    assert cap_minutes(cfg, 10_000) == 30.0 and cap_minutes(cfg, 41_500) == pytest.approx(124.5)
    assert cap_minutes(dataclasses.replace(cfg, max_minutes=12.0), 41_500) == 12.0
    # a WORK made before the cap grew recorded the old fixed default: it takes the growing one
    assert PramConfig.from_dict({"train": {"max_minutes": 30.0}}).train.max_minutes is None
    assert PramConfig.from_dict({"train": {"max_minutes": 45.0}}).train.max_minutes == 45.0


def test_predicted_labels_undo_the_loss_weights():
    # r = 0.2: the loss raised the odds of 0 against a landmark by (1 - r) / r = 4
    prob = np.array([[0.6, 0.3, 0.1], [0.9, 0.05, 0.05], [0.2, 0.1, 0.7]])
    assert predicted_labels(prob, 0.2).tolist() == [1, 0, 2]  # 0.6 / 4 = 0.15 < 0.3; 0.9 / 4 > 0.05
    assert predicted_labels(prob, 0.0).tolist() == [0, 0, 2]  # unknown share: plain argmax
    assert predicted_labels(prob, 0.5).tolist() == [0, 0, 2]  # balanced data: unweighted
    t = predicted_labels(torch.tensor(prob), 0.2)
    assert t.tolist() == [1, 0, 2] and prob[0, 0] == 0.6  # input left alone


def test_checkpoint_resumes(tmp_path):
    torch.set_num_threads(1)
    data = synthetic_data()
    cfg = fast_config(max_steps=10)
    opts = TrainOptions(model_overrides=TINY, data=data, landmark_map=tiny_map(), progress=False)
    train_recognizer(tmp_path, cfg, opts)
    ck1 = torch.load(tmp_path / "recognizer_last.pt", weights_only=False)
    assert ck1["state"]["step"] == 10
    assert ck1["optimizer"]["state"][0]["step"] == 10
    summary = train_recognizer(tmp_path, dataclasses.replace(cfg, max_steps=25), opts)
    ck2 = torch.load(tmp_path / "recognizer_last.pt", weights_only=False)
    assert summary["steps"] == 25 and ck2["state"]["step"] == 25
    assert ck2["optimizer"]["state"][0]["step"] == 25  # Adam moments continued, not restarted
    assert ck2["state"]["elapsed_s"] >= ck1["state"]["elapsed_s"]
    assert len(ck2["state"]["history"]) == 25
    # another map: the old checkpoint is not resumed
    summary = train_recognizer(tmp_path, dataclasses.replace(cfg, max_steps=5),
                               dataclasses.replace(opts, landmark_map=tiny_map("map-b")))
    assert summary["steps"] == 5


def test_resume_required_goes_on_or_says_why_not(tmp_path):
    """`pram train --resume`: it goes on from the checkpoint of this map and configuration, and is a
    clear error where there is none to go on from (no checkpoint, or one of another map)."""
    torch.set_num_threads(1)
    data = synthetic_data()
    cfg = fast_config(max_steps=8)
    opts = TrainOptions(model_overrides=TINY, data=data, landmark_map=tiny_map(), progress=False,
                        require_resume=True)
    with pytest.raises(PramError, match="--resume: no training to resume"):
        train_recognizer(tmp_path, cfg, opts)
    assert not (tmp_path / "recognizer.pt").exists()
    train_recognizer(tmp_path, cfg, dataclasses.replace(opts, require_resume=False))
    summary = train_recognizer(tmp_path, dataclasses.replace(cfg, max_steps=12), opts)
    assert summary["steps"] == 12
    assert torch.load(tmp_path / "recognizer_last.pt", weights_only=False)["optimizer"]["state"][0]["step"] == 12
    with pytest.raises(PramError, match="--resume: .* another map"):
        train_recognizer(tmp_path, cfg, dataclasses.replace(opts, landmark_map=tiny_map("map-b")))


def test_checkpoint_of_another_training_config_is_not_resumed(tmp_path):
    """A checkpoint resumes only under the training configuration it was made with (caps such as
    max_steps / max_minutes may change): otherwise a clear error, and with force a fresh start."""
    torch.set_num_threads(1)
    data = synthetic_data()
    cfg = fast_config(max_steps=6)
    opts = TrainOptions(model_overrides=TINY, data=data, landmark_map=tiny_map(), progress=False)
    train_recognizer(tmp_path, cfg, opts)
    with pytest.raises(PramError, match="another training configuration.*jitter_px"):
        train_recognizer(tmp_path, dataclasses.replace(cfg, jitter_px=2.0, max_steps=8), opts)
    summary = train_recognizer(tmp_path, dataclasses.replace(cfg, jitter_px=2.0, max_steps=3),
                               dataclasses.replace(opts, force=True))
    assert summary["steps"] == 3  # started afresh, not resumed at step 6
    assert (tmp_path / "recognizer_last.pt.prev").is_file()


def test_recognizer_refuses_other_map(tmp_path):
    model = Recognizer(recognizer_config("cpu", 16, 4, **TINY))
    path = save_recognizer(tmp_path / "r.pt", model, "map-a")
    assert isinstance(load_recognizer(path, "map-a"), Recognizer)
    with pytest.raises(PramError, match="trained for map"):
        load_recognizer(path, "map-b")
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(PramError):
        load_recognizer(tmp_path / "bad.pt", "map-a")
    with pytest.raises(PramError, match="not found"):
        load_recognizer(tmp_path / "missing.pt", "map-a")


def test_presets_and_predict_shapes():
    for preset in ("cpu", "paper"):
        m = Recognizer(recognizer_config(preset, 64, 17))
        p = m.predict(np.random.rand(50, 2).astype(np.float32) * 100, np.random.randn(50, 64).astype(np.float32),
                      (640, 480))
        assert p.shape == (50, 17)
    assert len(Recognizer(recognizer_config("paper", 64, 17)).blocks) == 15
    with pytest.raises(PramError):
        recognizer_config("gpu", 64, 17)


def test_batch_sampler_masks_short_images():
    data = synthetic_data()
    short = Sample("short", data.train[0].keypoints[:5], data.train[0].descriptors[:5], (100, 80),
                   data.train[0].labels[:5])
    s = BatchSampler([short])
    b = s.batch(torch.Generator().manual_seed(0), 2, 3, 3)
    assert b["keypoints"].shape == (2, 3, 2) and b["mask"] is None
    s = BatchSampler([short, data.train[1]])
    b = s.batch(torch.Generator().manual_seed(0), 4, 40, 40)
    if b["mask"] is not None:
        assert (b["labels"][~b["mask"]] == IGNORE).all()


def test_batch_sampler_that_releases_the_descriptors_draws_the_same_batches():
    """release=True moves the samples' descriptors into the sampler (each kept once in memory): its
    batches are those of a sampler that copies them, the released samples hold no descriptors, the
    kept ones (validation's) still do, and a released sample cannot be packed again by mistake."""
    import copy
    data = synthetic_data(images=5)
    mine = copy.deepcopy(data.train)
    ref = BatchSampler(data.train)
    got = BatchSampler(mine, release=True, keep=mine[:1])
    for seed in range(3):
        a = ref.batch(torch.Generator().manual_seed(seed), 3, 20, 40, jitter_px=0.5, scale_range=0.1)
        b = got.batch(torch.Generator().manual_seed(seed), 3, 20, 40, jitter_px=0.5, scale_range=0.1)
        for k in ("keypoints", "descriptors", "labels"):
            assert torch.equal(a[k], b[k]), k
    assert len(mine[0].descriptors) == len(mine[0]) and all(len(s.descriptors) == 0 for s in mine[1:])
    assert all(len(s.descriptors) == len(s) for s in data.train)  # the copying sampler left them alone
    with pytest.raises(PramError, match="descriptors for"):
        BatchSampler(mine)


def test_batch_sampler_shift_and_rotation_move_the_whole_keypoint_set():
    kp = np.array([[10, 10], [90, 10], [50, 70]], np.float32)
    s = BatchSampler([Sample("a", kp, np.eye(3, 4, dtype=np.float32), (100, 80), np.array([1, 2, 0]))])
    b = s.batch(torch.Generator().manual_seed(1), 8, 3, 3, rotation_deg=30, shift_range=0.2)
    out, lab = b["keypoints"].numpy(), b["labels"].numpy()
    moved = False
    for o, lb in zip(out, lab):
        o = o[np.argsort(lb)]  # labels 0, 1, 2 -> kp rows 2, 0, 1
        ref = kp[[2, 0, 1]]
        # rigid: pairwise distances kept, so labels still sit on their own keypoints' geometry
        assert np.allclose(np.linalg.norm(o[:, None] - o[None], axis=-1),
                           np.linalg.norm(ref[:, None] - ref[None], axis=-1), atol=1e-3)
        moved |= not np.allclose(o, ref, atol=1.0)
    assert moved
    still = s.batch(torch.Generator().manual_seed(1), 2, 3, 3)["keypoints"].numpy()
    assert all(np.allclose(np.sort(x, axis=0), np.sort(kp, axis=0)) for x in still)


def test_batch_sampler_track_swap_takes_descriptors_of_the_same_point_only():
    """With track_swap, a keypoint's descriptor may come from another image's keypoint of the same 3D
    point (scenes apart: ids carry the scene); positions and labels stay; keypoints without a point,
    and samples without point ids, keep their own."""
    kp = np.zeros((3, 2), np.float32)
    desc_a = np.array([[1, 0], [2, 0], [3, 0]], np.float32)
    desc_b = np.array([[10, 0], [20, 0], [30, 0]], np.float32)
    a = Sample("a", kp, desc_a, (10, 10), np.array([1, 2, 0]), np.array([5, 6, -1]))
    b = Sample("b", kp, desc_b, (10, 10), np.array([2, 1, 1]), np.array([6, 5, (1 << 32) + 5]))
    c = Sample("c", kp, desc_a * 100, (10, 10), np.array([1, 2, 0]))
    s = BatchSampler([a, b, c])
    allowed = {1: {1, 20}, 2: {2, 10}, 3: {3}, 10: {10, 2}, 20: {20, 1}, 30: {30}, 100: {100}, 200: {200},
               300: {300}}
    seen = set()
    for seed in range(20):
        out = s.batch(torch.Generator().manual_seed(seed), 3, 3, 3, track_swap=1.0)
        plain = s.batch(torch.Generator().manual_seed(seed), 3, 3, 3)
        assert torch.equal(out["labels"], plain["labels"])
        for own, got in zip(plain["descriptors"][..., 0].flatten().tolist(),
                            out["descriptors"][..., 0].flatten().tolist()):
            assert got in allowed[int(own)]
            seen.add((int(own), int(got)))
    assert (1, 20) in seen and (20, 1) in seen and (2, 10) in seen  # swaps happen both ways
    assert (30, 30) in seen  # the other scene's point 5 is not point 5 of the first scene


def test_densified_labels_fill_only_keypoints_without_a_point():
    """A keypoint without a 3D point takes the landmark of the nearest point projecting within the
    radius (in OpenCV pixels through the camera model); keypoints with a point keep their own label;
    points behind the camera or farther than the radius give nothing."""
    from pram.geometry import Camera
    from pram.recognition.samples import densified_labels
    cam = Camera("PINHOLE", 100, 80, np.array([50.0, 50.0, 50.5, 40.5]))  # COLMAP principal point
    R, t = np.eye(3), np.zeros(3)
    xyz = np.array([[0.0, 0.0, 1.0], [0.4, 0.0, 1.0], [0.0, 0.0, -1.0]])  # -> (50, 40), (70, 40), behind
    point_labels = np.array([3, 5, 7])
    kp = np.array([[50.0, 41.0], [69.0, 40.0], [90.0, 10.0], [50.0, 40.0], [50.2, 40.0]], np.float32)
    labels = np.array([0, 0, 0, 2, 0])
    has_point = np.array([False, False, False, True, False])
    out = densified_labels(kp, labels, has_point, xyz, point_labels, R, t, cam, radius_px=2.0)
    assert out.tolist() == [3, 5, 0, 2, 3]
    assert labels.tolist() == [0, 0, 0, 2, 0]  # not changed in place
    assert densified_labels(kp, labels, has_point, xyz, point_labels, R, t, cam, 0.5).tolist() == [0, 0, 0, 2, 3]


def test_transfer_labels_under_warp():
    src = np.array([[10, 10], [50, 20], [30, 60]], np.float32)
    H = np.array([[1, 0, 5], [0, 1, -3], [0, 0, 1.0]])
    dst = np.array([[15.5, 7], [55, 17], [90, 90]], np.float32)
    out = transfer_labels(src, np.array([2, 0, 1]), H, dst, radius_px=2)
    assert out.tolist() == [2, 0, IGNORE]


def test_query_labels_and_precision():
    K = np.array([[100, 0, 50], [0, 100, 40], [0, 0, 1.0]])
    xyz = np.array([[0, 0, 2.0], [0.5, 0, 2.0], [0, 0, -2.0]])
    labels = np.array([1, 2, 3])
    kps = np.array([[50, 40], [75.5, 40], [10, 10], [50.5, 41]], np.float32)
    gt = query_labels(kps, xyz, labels, K, np.eye(3), np.zeros(3), (100, 80), radius_px=3)
    assert gt.tolist() == [1, 2, 0, 1]  # the point behind the camera labels nothing
    pts = LabelledPoints(xyz, labels, np.zeros(3, np.int64), ["s"])
    feats = Features(kps, np.ones(4, np.float32), np.zeros((4, 8), np.float32), (100, 80))
    probs = np.eye(4)[[1, 2, 0, 0]]  # three right, the last one wrong
    r = recognition_precision(None, pts, feats, K, np.eye(3), np.zeros(3), probabilities=probs)
    assert r["precision_at_1"] == pytest.approx(0.75)
    assert r["precision_at_1_labelled"] == pytest.approx(2 / 3)


def test_visible_points_come_from_the_nearest_reference_views():
    from pram.recognition.labels import ReferenceViews
    xyz = np.array([[0, 0, 2.0], [0.1, 0, 2.0], [0, 0.1, 2.0], [5, 5, 5.0]])
    labels = np.array([1, 2, 3, 4])
    z = np.array([0, 0, 1.0])
    views = ReferenceViews(centers=np.array([[0.1, 0, 0], [3.0, 0, 0], [0, 0.2, 0], [0, 0, 0.05]]),
                           directions=np.array([z, z, z, -z]), scene=np.zeros(4, np.int64),
                           points=[np.array([0]), np.array([1]), np.array([2]), np.array([3])])
    pts = LabelledPoints(xyz, labels, np.zeros(4, np.int64), ["s"], views)
    # the nearest view looks the other way, so the two nearest usable ones are views 0 and 2
    _, lab = pts.visible_from(None, np.eye(3), np.zeros(3), neighbors=2)
    assert sorted(lab.tolist()) == [1, 3]
    _, lab = pts.visible_from(None, np.eye(3), np.zeros(3), neighbors=0)
    assert sorted(lab.tolist()) == [1, 2, 3, 4]
    # keypoint on the projection of point 2 (seen only by the far view): label 0 with visibility, 2 without
    K = np.array([[100, 0, 50], [0, 100, 40], [0, 0, 1.0]])
    feats = Features(np.array([[55.0, 40.0]], np.float32), np.ones(1, np.float32), np.zeros((1, 8), np.float32),
                     (100, 80))
    probs = np.eye(5)[[2]]
    assert recognition_precision(None, pts, feats, K, np.eye(3), np.zeros(3), probabilities=probs,
                                 visibility_neighbors=2)["correct"] == 0
    assert recognition_precision(None, pts, feats, K, np.eye(3), np.zeros(3), probabilities=probs,
                                 visibility_neighbors=0)["correct"] == 1


def test_predict_is_thread_safe_and_keeps_the_mode():
    from concurrent.futures import ThreadPoolExecutor
    torch.manual_seed(0)
    m = Recognizer(recognizer_config("cpu", 64, 9, dropout=0.2)).eval()
    rng = np.random.default_rng(0)
    inputs = [(rng.random((n, 2), np.float32) * 600, rng.normal(size=(n, 64)).astype(np.float32))
              for n in (40, 300, 120, 700, 64, 256)]
    alone = [m.predict(k, d, (640, 480)) for k, d in inputs]
    with ThreadPoolExecutor(2) as pool:
        together = list(pool.map(lambda kd: m.predict(kd[0], kd[1], (640, 480)), inputs * 3))
    for a, b in zip(alone * 3, together):
        np.testing.assert_array_equal(a, b)
    assert not m.training
    # a model in training mode (dropout on) answers as in eval mode and stays in training mode
    m.train()
    with ThreadPoolExecutor(2) as pool:
        during = list(pool.map(lambda kd: m.predict(kd[0], kd[1], (640, 480)), inputs))
    assert m.training
    for a, b in zip(alone, during):
        np.testing.assert_array_equal(a, b)


def test_predict_in_interleaved_sets_equals_predicting_each_set_alone():
    """max_tokens cuts the keypoints into ceil(N / max_tokens) sets (keypoint i in set i mod k), seen
    apart in one padded batch: each keypoint gets what the model gives it within its own set."""
    torch.manual_seed(0)
    m = Recognizer(recognizer_config("cpu", 16, 5, **TINY)).eval()
    rng = np.random.default_rng(0)
    n, size = 23, (640, 480)
    kp = rng.uniform(0, 480, (n, 2)).astype(np.float32)
    de = rng.normal(size=(n, 16)).astype(np.float32)
    whole = m.predict(kp, de, size)
    np.testing.assert_array_equal(m.predict(kp, de, size, max_tokens=n), whole)
    sets = m.predict(kp, de, size, max_tokens=8)  # 3 sets of 8, 8 and 7 keypoints
    assert sets.shape == whole.shape and np.allclose(sets.sum(1), 1, atol=1e-5)
    for j in range(3):
        alone = m.predict(kp[j::3], de[j::3], size)
        np.testing.assert_allclose(sets[j::3], alone, atol=1e-5)
    assert not np.allclose(sets, whole, atol=1e-3)  # attention across sets is really cut
