"""Map updates (issue 35): `pram update WORK --remove LIST` leaves no trace of the removed images in any
file of WORK, `--add DATASET... [--into SCENE]` extends a map with its landmarks kept, `pram train` then
fine-tunes the kept recognizer, and an update that fails or is killed loses nothing."""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from pram.datasets.layout import load_dataset
from test_faults import SRC, one_line_error, run_cli

SCENE_ARGS = dict(seed=3, num_mapping=24, num_queries=4, width=320, height=240)


def tree_digests(work: Path) -> dict[str, str]:
    """Every file of WORK (the update stage aside) -> its SHA-256."""
    return {str(p.relative_to(work)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(work.rglob("*"))
            if p.is_file() and ".update" not in p.relative_to(work).parts}


def split_dataset(src: Path, dst: Path, names: list[str]) -> Path:
    """A copy of dataset src whose mapping images are `names` (the images are links to src's)."""
    dst.mkdir(parents=True)
    (dst / "images").mkdir()
    for p in (src / "images").iterdir():
        (dst / "images" / p.name).symlink_to(p.resolve())
    shutil.copytree(src / "gt", dst / "gt")
    for f in ("queries.txt", "queries_with_intrinsics.txt"):
        shutil.copy2(src / f, dst / f)
    (dst / "mapping.txt").write_text("".join(f"{n}\n" for n in names))
    return dst


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """One generated room, its mapping images cut in two halves: A (inside the WORK folder, as the
    demo's scene) and B (the other half, a dataset of its own)."""
    from pram.demo.scene import generate_scene
    root = tmp_path_factory.mktemp("update")
    full = generate_scene(root / "full", **SCENE_ARGS)
    names = (full / "mapping.txt").read_text().split()
    work = root / "W"
    work.mkdir()
    a = work / "scene"
    shutil.copytree(full, a)
    (a / "mapping.txt").write_text("".join(f"{n}\n" for n in names[:12]))
    b = split_dataset(full, root / "B", names[12:])
    return root, a, b


@pytest.fixture(scope="module")
def base(scenes):
    """WORK: half A mapped (SIFT, 4 landmarks), a recognizer trained 120 steps (one augmented view per
    image), its queries localized (`pram run`). Read-only: copy it to change it."""
    from pram.config import PramConfig
    from pram.pipeline import run_pram
    root, a, _ = scenes
    cfg = PramConfig().updated({"features": {"name": "sift"}, "landmarks": {"num_landmarks": 4},
                                "localizer": {"min_inliers": 20},
                                "train": {"max_steps": 120, "num_augmented": 1, "num_validation_views": 6}})
    run_pram([a], root / "W", cfg, max_minutes=60, report=True)
    return root / "W"


@pytest.fixture
def work(base, tmp_path):
    dst = tmp_path / "W"
    shutil.copytree(base, dst, symlinks=True)
    info = json.loads((dst / "datasets.json").read_text())  # the copy's own dataset folder
    info["datasets"] = [str((dst / "scene").resolve())]
    (dst / "datasets.json").write_text(json.dumps(info))
    return dst


def mapping_items(ds_root: Path, names: list[str]):
    ds = load_dataset(ds_root)
    return [(n, ds.image_path(n), ds.cameras[n]) for n in names]


def localized(work: Path, items) -> int:
    from pram.localization.localizer import Localizer
    loc = Localizer.from_work(work)
    return sum(r.success for r in loc.localize_many(items).values())


# ---------------------------------------------------------------------------------------------
# --remove


def removed_needles(work: Path, names: list[str]) -> dict[str, bytes]:
    """What of the removed images a file could hold: their names, keypoints, descriptor rows and
    columns (as float32 and float16, the features' and the augmented views'), from the WORK before."""
    out = {}
    with h5py.File(work / "features.h5", "r") as f, h5py.File(work / "recognizer_views.h5", "r") as v:
        groups = [(n, f[n]) for n in names] + [(k, v[k]) for k in
                                                 (f"{t}/{i}/{n}" for t in ("train", "val") for i in range(4)
                                                  for n in names) if k in v]
        for key, g in groups:
            out[key] = key.rpartition("/")[2].encode()
            d, kp = g["descriptors"][()], g["keypoints"][()]
            out[f"{key} keypoints"] = kp[:8].astype(np.float32).tobytes()
            out[f"{key} descriptor row"] = d[0, :32].astype(np.float32).tobytes()
            for i in (0, d.shape[1] // 2, d.shape[1] - 1):
                col = np.ascontiguousarray(d[:, i])
                out[f"{key} descriptor {i}"] = col.astype(np.float32).tobytes()
                out[f"{key} descriptor {i} f16"] = col.astype(np.float16).tobytes()
    return out


def test_remove_leaves_no_trace_and_localizes(work, capsys):
    from pram.mapfile import load_map
    from pram.recognition.model import read_checkpoint
    names = (work / "scene" / "mapping.txt").read_text().split()
    removed, left = names[:5], names[5:]
    needles = removed_needles(work, removed)
    before = localized(work, mapping_items(work / "scene", left))
    lst = work.parent / "remove.txt"
    lst.write_text("\n".join(removed) + "\n")
    code, out, err = run_cli(capsys, "update", work, "--remove", lst)
    assert code == 0, err
    assert "images removed" in out
    hits = [f"{p.relative_to(work)}: {what}" for p in sorted(work.rglob("*")) if p.is_file() and not p.is_symlink()
            for what, nd in needles.items() if nd in p.read_bytes()]
    assert not hits, hits
    assert not (work / ".update").exists()
    assert not any((work / "scene" / "images" / n).exists() for n in removed)
    assert (work / "scene" / "mapping.txt").read_text().split() == left
    m = load_map(work / "map.h5")
    assert m.revision == 1 and not set(m.vrf_image_names) & set(removed)
    stats = json.loads((work / "map_stats.json").read_text())
    assert stats["revision"] == 1 and stats["reference_images"] == len(left)
    assert stats["landmark_ids"] == 4 == m.num_landmarks  # labels kept; none given again
    ck = read_checkpoint(work / "recognizer.pt")
    assert ck["map_id"] == m.recognizer_key and ck["config"]["num_classes"] == 5
    # the landmarks left without points are masked, the rest still localizes the images left
    from pram.localization.localizer import Localizer
    loc = Localizer.from_work(work)
    retired = [lab for lab in range(1, 5) if len(m.landmark_points(lab)) == 0]
    assert list(loc.retired) == retired == stats["landmarks_retired"] and retired  # half the images: one goes
    from pram.localization.base import LocalizationResult
    prob = np.full((40, 5), 0.05, np.float32)
    prob[:, retired[0]] = 0.8  # the recognizer's first choice is a retired landmark: never a candidate
    loc.rank(prob, res := LocalizationResult(False))
    assert retired[0] not in res.candidates and res.candidates
    assert localized(work, mapping_items(work / "scene", left)) >= max(1, before - 2)


def test_remove_bad_input_changes_nothing(work, capsys, tmp_path):
    digest = tree_digests(work)
    lst = tmp_path / "l.txt"
    lst.write_text("map_000.png\nnot_an_image.png\n")
    code, _, err = run_cli(capsys, "update", work, "--remove", lst)
    one_line_error(code, err, "not_an_image.png", "no reference image")
    names = (work / "scene" / "mapping.txt").read_text().split()
    lst.write_text("\n".join(names[:-1]) + "\n")
    code, _, err = run_cli(capsys, "update", work, "--remove", lst)
    one_line_error(code, err, "at least 2")
    code, _, err = run_cli(capsys, "update", work, "--remove", tmp_path / "absent.txt")
    one_line_error(code, err, "not found")
    code, _, err = run_cli(capsys, "update", work)
    one_line_error(code, err, "--add", "--remove")
    empty = tmp_path / "empty"
    empty.mkdir()
    lst.write_text("map_000.png\n")
    code, _, err = run_cli(capsys, "update", empty, "--remove", lst)
    one_line_error(code, err, "no finished map")
    assert tree_digests(work) == digest and not (work / ".update").exists()


# ---------------------------------------------------------------------------------------------
# --add


def point_labels(work: Path) -> dict[int, int]:
    with h5py.File(work / "point_labels.h5", "r") as f:
        g = f[next(iter(f))]
        return dict(zip(g["point3D_ids"][()].tolist(), g["labels"][()].tolist()))


def test_add_into_scene_keeps_landmarks_then_fine_tunes(work, scenes, capsys):
    from pram.mapfile import load_map
    from pram.recognition.model import read_checkpoint
    from pram.update import add_datasets
    _, a, b = scenes
    old_names = (work / "scene" / "mapping.txt").read_text().split()
    new_names = (b / "mapping.txt").read_text().split()
    with h5py.File(work / "features.h5", "r") as f:
        old_desc = {n: f[n]["descriptors"][()] for n in old_names}
    with h5py.File(work / "matches.h5", "r") as f:
        old_pairs = set(f)
    labels_before, m0 = point_labels(work), load_map(work / "map.h5")
    from pram.service.maps import MapRegistry
    served = MapRegistry.load([work])
    old_served = served.get()
    s = add_datasets(work, [b], into="scene")
    # `pram serve` picks the updated map up with its reload; a request on the old map still finishes
    new_served = served.reload(served.default)
    assert new_served.generation == 2 and new_served.localizer.map.num_landmarks > m0.num_landmarks
    assert old_served.localizer.map.map_id == m0.map_id
    assert s["features"]["extracted"] == 12 and s["features"]["skipped"] == 0  # only the new images
    with h5py.File(work / "features.h5", "r") as f:
        assert all(np.array_equal(f[n]["descriptors"][()], old_desc[n]) for n in old_names)
        assert all(n in f for n in new_names)
    with h5py.File(work / "matches.h5", "r") as f:
        added = set(f) - old_pairs
        assert old_pairs <= set(f) and len(added) == s["matching"]["matched"] > 0
        assert all({f[k].attrs["name0"], f[k].attrs["name1"]} & set(new_names) for k in added)
    labels_after, m = point_labels(work), load_map(work / "map.h5")
    kept = {p: lab for p, lab in labels_before.items() if p in labels_after}
    assert len(kept) > 0.9 * len(labels_before)
    assert all(labels_after[p] == lab for p, lab in kept.items())  # landmarks keep their labels
    fresh = {lab for p, lab in labels_after.items() if p not in labels_before}
    assert s["landmarks_new"] and set(s["landmarks_new"]) <= fresh and min(s["landmarks_new"]) > m0.num_landmarks
    assert m.revision == 1 and m.num_landmarks == m0.num_landmarks + len(s["landmarks_new"])
    assert set(new_names) & set(m.vrf_image_names)  # the new ground's landmarks have VRFs among the new images
    info = json.loads((work / "datasets.json").read_text())
    assert info["scenes"] == ["scene"] and info["additions"] == [{"dataset": str(b.resolve()), "scene": "scene"}]
    ck = read_checkpoint(work / "recognizer.pt")
    assert ck["config"]["num_classes"] == m.num_landmarks + 1 and ck["map_id"] == m.recognizer_key
    assert ck["pending_update"]["added_images"] == new_names
    assert (work / "map.h5.prev").is_file() and (work / "recognizer.pt.prev").is_file()
    # the old places localize as before, with the grown recognizer
    assert localized(work, mapping_items(a, old_names[::3])) >= 2
    code, out, err = run_cli(capsys, "train", work, "--max-steps", "20")
    assert code == 0, err
    summary = json.loads((work / "training_summary.json").read_text())
    assert summary["fine_tuned"] and summary["new_classes"] == len(s["landmarks_new"]) and summary["steps"] == 20
    code, out, err = run_cli(capsys, "train", work, "--max-steps", "20", "--from-scratch", "--force")
    assert code == 0, err
    assert not json.loads((work / "training_summary.json").read_text())["fine_tuned"]


def test_add_to_a_guided_map_matches_the_new_pairs_under_the_poses(work, scenes):
    """A WORK mapped with matcher.mapping=guided is updated with the same matcher: each new pair's
    matches are guided_match's under the two images' poses (the old image's from the model)."""
    from pram.datasets.layout import load_dataset
    from pram.features.io import read_features
    from pram.geometry import model_cameras_poses
    from pram.mapping.guided import guided_match
    from pram.update import add_datasets
    from pram.work import WorkDir
    _, _, b = scenes
    w = WorkDir.of(work)
    cfg = w.config().updated({"matcher": {"mapping": "guided"}})
    cameras, poses = model_cameras_poses(w.load_scene_models()["scene"])
    ds = load_dataset(b)
    cameras.update(ds.cameras)
    poses.update(ds.poses)
    with h5py.File(work / "matches.h5", "r") as f:
        old_pairs = set(f)
    s = add_datasets(work, [b], into="scene", cfg=cfg)
    assert s["matching"]["matcher"] == "guided" and s["matching"]["matched"] > 0
    with h5py.File(work / "matches.h5", "r") as f:
        added = sorted(set(f) - old_pairs)
        assert len(added) == s["matching"]["matched"]
        checked = 0
        for key in added[:: max(1, len(added) // 4)]:
            a, c = str(f[key].attrs["name0"]), str(f[key].attrs["name1"])
            fa, fc = read_features(work / "features.h5", a), read_features(work / "features.h5", c)
            want = guided_match(fa, fc, cameras[a], poses[a], cameras[c], poses[c], cfg.matcher)
            assert np.array_equal(f[key]["matches"][()], want.indices.astype(np.int32))
            checked += 1
    assert checked >= 2


def test_registration_pairs_reach_the_model_when_a_session_resembles_itself_most(tmp_path):
    """A session whose frames look far more like each other than like any reference image (as a video's
    do) still gets each new image paired with its k most similar reference images."""
    from pram.config import PramConfig
    from pram.features.base import Features
    from pram.features.io import write_features
    from pram.mapping.register import registration_pairs
    rng = np.random.default_rng(4)
    dim = 32
    words = rng.normal(size=(8, dim)) * 3
    old = [f"map_{j:02d}" for j in range(12)]
    new = [f"again_{j:02d}" for j in range(6)]
    session = rng.normal(0, 0.3, (300, dim))  # one set of descriptors, nearly the same in every frame
    with h5py.File(tmp_path / "features.h5", "w") as f:
        for j, n in enumerate(old + new):
            if n in old:
                d = words[rng.integers(0, 8, 300)] + rng.normal(0, 0.3, (300, dim))
            else:
                d = words[np.arange(300) % 8] + session + rng.normal(0, 0.01, (300, dim))
            write_features(f, n, Features(rng.uniform(0, 100, (300, 2)).astype(np.float32),
                                          np.ones(300, np.float32), d.astype(np.float32), (100, 100)))
    cfg = PramConfig()
    cfg.sfm.retrieval_neighbors, cfg.sfm.sequential_neighbors = 4, 1
    cfg.baseline.vocabulary_size = 8
    pairs = registration_pairs(old, new, tmp_path / "features.h5", cfg)
    assert len({frozenset(p) for p in pairs}) == len(pairs)
    for n in new:
        partners = {b if a == n else a for a, b in pairs if n in (a, b)}
        assert len(partners & set(old)) == 4 and len(partners & set(new)) >= 4
    assert all(set(p) & set(new) for p in pairs)


def test_bundle_adjustment_brings_a_registered_image_to_its_pose_and_keeps_the_model_frame():
    """Points 1 cm off (as a model's points are, seen from a new viewpoint) and a new image registered
    3 cm / 0.5 deg off: the adjustment with the model's poses fixed brings the new image within 5 mm and
    0.1 deg, the reference images do not move."""
    import pycolmap

    from pram.geometry import Camera, Pose, pose_error
    from pram.mapping.register import bundle_adjust_new_images
    from helpers import look_at
    rng = np.random.default_rng(7)
    cam = Camera("PINHOLE", 640, 480, np.array([500.0, 500.0, 320.0, 240.0]))
    xyz = np.column_stack([rng.uniform(-2, 2, 400), rng.uniform(3.5, 4.5, 400), rng.uniform(-1.5, 1.5, 400)])
    truth = {f"ref{i}": look_at([0.4 * i - 0.6, 0, 0.1 * i], [0, 4, 0]) for i in range(4)}
    truth["new"] = look_at([0.9, -0.3, 0.2], [0.2, 4, 0.1])
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(cam.to_pycolmap(1))
    tracks: dict[int, list] = {}
    for k, (n, pose) in enumerate(truth.items()):
        x = (xyz @ pose.R.T + pose.t) @ cam.K.T
        uv = x[:, :2] / x[:, 2:] + rng.normal(0, 0.3, (len(xyz), 2))
        start = pose if n != "new" else Pose(pose.R @ cv_rotation(0.5), pose.t + np.array([0.03, -0.01, 0.01]))
        rec.add_image_with_trivial_frame(pycolmap.Image(name=n, keypoints=uv.astype(np.float64), camera_id=1,
                                                        image_id=k + 1), start.to_rigid3d())
        for j in range(len(xyz)):
            tracks.setdefault(j, []).append((k + 1, j))
    for j, el in tracks.items():
        track = pycolmap.Track()
        for iid, i in el:
            track.add_element(iid, i)
        rec.add_point3D(xyz[j] + rng.normal(0, 0.01, 3), track)
    poses = bundle_adjust_new_images(rec, ["new"])
    dt, dr = pose_error(poses["new"].R, poses["new"].t, truth["new"].R, truth["new"].t)
    assert dt < 0.005 and dr < 0.1
    for i in range(4):
        im = rec.find_image_with_name(f"ref{i}")
        got = Pose.from_rigid3d(im.cam_from_world())
        assert np.allclose(got.R, truth[f"ref{i}"].R, atol=1e-9) and np.allclose(got.t, truth[f"ref{i}"].t, atol=1e-9)


def test_a_registered_pose_the_rest_of_the_model_contradicts_is_found(tmp_path):
    """Two new images in the working model, each with points of its own (what its triangulation added)
    and matches to the reference images' points: the one placed 40 cm / 8 deg off (as a repeated room
    places it) is contradicted, since the reference points give another pose with far more inliers; the
    one at its true pose is not. register_images of the wrong one from that model finds its true pose."""
    import pycolmap

    from pram.geometry import Camera, Pose, pose_error, project_points
    from pram.config import SfmConfig
    from pram.mapping.reconstruction import pair_key
    from pram.mapping.register import contradicted_poses, register_images
    from helpers import look_at
    rng = np.random.default_rng(8)
    cam = Camera("PINHOLE", 640, 480, np.array([500.0, 500.0, 320.0, 240.0]))
    ref_xyz = np.column_stack([rng.uniform(-2, 2, 300), rng.uniform(3.5, 4.5, 300), rng.uniform(-1.5, 1.5, 300)])
    truth = {f"ref{i}": look_at([0.4 * i - 0.6, 0, 0.1 * i], [0, 4, 0]) for i in range(3)}
    truth["good"] = look_at([0.9, -0.3, 0.2], [0.2, 4, 0.1])
    truth["bad"] = look_at([-0.5, -0.2, 0.0], [-0.1, 4, 0.0])
    placed = dict(truth)
    placed["bad"] = Pose(truth["bad"].R @ cv_rotation(8.0), truth["bad"].t + np.array([0.4, 0.0, 0.1]))
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(cam.to_pycolmap(1))
    keypoints, own = {}, {}
    for k, (n, pose) in enumerate(truth.items()):
        uv, _ = project_points(ref_xyz, pose.R, pose.t, cam)
        uv = uv + rng.normal(0, 0.5, uv.shape)
        if n in ("good", "bad"):  # points only this image observes, where its placed pose puts them
            p = placed[n]
            depth = rng.uniform(3.0, 5.0, 80)
            pix = np.column_stack([rng.uniform(20, 620, 80), rng.uniform(20, 460, 80)])
            rays = np.column_stack([(pix + 0.5 - [320, 240]) / 500.0, np.ones(80)]) * depth[:, None]
            own[n] = (rays - p.t) @ p.R  # camera -> world under the placed pose
            uv = np.vstack([uv, pix])
        keypoints[n] = uv
        rec.add_image_with_trivial_frame(pycolmap.Image(name=n, keypoints=(uv + 0.5).astype(np.float64), camera_id=1,
                                                        image_id=k + 1), placed[n].to_rigid3d())
    for j in range(len(ref_xyz)):
        track = pycolmap.Track()
        for k in range(3):
            track.add_element(k + 1, j)
        rec.add_point3D(ref_xyz[j], track)
    for n, iid in (("good", 4), ("bad", 5)):
        for j, x in enumerate(own[n]):
            track = pycolmap.Track()
            track.add_element(iid, len(ref_xyz) + j)
            rec.add_point3D(x, track)
    with h5py.File(tmp_path / "features.h5", "w") as f:
        for n, uv in keypoints.items():
            f.create_group(n).create_dataset("keypoints", data=uv.astype(np.float32))
    pairs = [(n, f"ref{i}") for n in ("good", "bad") for i in range(3)]
    with h5py.File(tmp_path / "matches.h5", "w") as f:
        for a, b in pairs:
            g = f.create_group(pair_key(a, b))
            g.attrs["name0"], g.attrs["name1"] = a, b
            idx = np.arange(len(ref_xyz))
            g.create_dataset("matches", data=np.stack([idx, idx], 1).astype(np.int32))
    cams = {n: cam for n in truth}
    cfg = SfmConfig()
    poses = {"good": placed["good"], "bad": placed["bad"]}
    found = contradicted_poses(rec, poses, cams, tmp_path / "features.h5", tmp_path / "matches.h5", pairs, cfg)
    assert set(found) == {"bad"}
    assert found["bad"]["competing_inliers"] >= 0.9 * len(ref_xyz) and found["bad"]["support"] < 0.1 * len(ref_xyz)
    again, rep = register_images(rec, ["bad"], cams, tmp_path / "features.h5", tmp_path / "matches.h5", pairs, cfg)
    dt, dr = pose_error(again["bad"].R, again["bad"].t, truth["bad"].R, truth["bad"].t)
    assert dt < 0.02 and dr < 0.5 and rep["bad"]["correspondences"] == len(ref_xyz)
    # a looser share lets the wrong pose stand; with the true pose placed, nothing is contradicted
    import dataclasses
    assert contradicted_poses(rec, poses, cams, tmp_path / "features.h5", tmp_path / "matches.h5", pairs,
                              dataclasses.replace(cfg, register_consistent_share=0.0)) == {}


def cv_rotation(deg: float) -> np.ndarray:
    """A rotation by deg about an oblique axis."""
    import cv2
    axis = np.array([0.3, 1.0, 0.2])
    return cv2.Rodrigues(axis / np.linalg.norm(axis) * np.radians(deg))[0]


@pytest.fixture(scope="module")
def second_session(scenes, tmp_path_factory):
    """Another capture of half A's side of the room: the same room (seed) walked with twice as many
    views, the ones half-way between A's (its odd views on A's half of the loop), renamed
    `again_*.png`. Returns (the images' camera line, {new name: (full dataset, its name there)})."""
    from pram.demo.scene import generate_scene
    root = tmp_path_factory.mktemp("again")
    args = {**SCENE_ARGS, "num_mapping": 2 * SCENE_ARGS["num_mapping"]}
    full = generate_scene(root / "full48", **args)
    half = SCENE_ARGS["num_mapping"] // 2
    picked = {f"again_{i:03d}.png": f"map_{i:03d}.png" for i in range(1, 2 * half, 2)}
    cam = next(ln.split(None, 1)[1] for ln in (full / "queries_with_intrinsics.txt").read_text().splitlines()
               if ln.split())
    return full, cam, picked


def unposed_dataset(full: Path, cam: str, picked: dict[str, str], dst: Path, keep_intrinsics: bool) -> Path:
    """A dataset of the picked images of `full` without poses (no gt/); with keep_intrinsics, their
    camera in queries_with_intrinsics.txt."""
    (dst / "images").mkdir(parents=True)
    for new, old in picked.items():
        (dst / "images" / new).symlink_to((full / "images" / old).resolve())
    (dst / "mapping.txt").write_text("".join(f"{n}\n" for n in picked))
    if keep_intrinsics:
        (dst / "queries_with_intrinsics.txt").write_text("".join(f"{n} {cam}\n" for n in picked))
    return dst


@pytest.mark.parametrize("keep_intrinsics", [True, False])
def test_add_images_without_poses_registers_them_into_the_scene(work, second_session, capsys, tmp_path,
                                                                 keep_intrinsics):
    """A capture session without poses joins a scene: each image registered against the scene's model
    (its pose within 5 cm / 2 deg of the truth it was not given; intrinsics its own or, without them,
    the scene's camera of its size), its points triangulated; without --into it is one clear error and
    nothing changes."""
    from pram.geometry import model_cameras_poses, pose_error
    from pram.update import add_datasets
    from pram.work import WorkDir
    full, cam, picked = second_session
    truth = load_dataset(full)
    bare = unposed_dataset(full, cam, picked, tmp_path / "again", keep_intrinsics)
    ds = load_dataset(bare)
    assert not ds.has_mapping_poses and (all(n in ds.cameras for n in ds.mapping) == keep_intrinsics)
    before = tree_digests(work)
    code, out, err = run_cli(capsys, "update", work, "--add", bare)
    one_line_error(code, err, "--into")
    assert tree_digests(work) == before
    points_before = WorkDir.of(work).load_scene_models()["scene"].num_points3D()
    s = add_datasets(work, [bare], into="scene")
    reg = s["registration"][bare.name]
    assert reg["images"] == len(picked) and reg["registered"] >= len(picked) // 2 and reg["pairs"] > 0
    assert s["added_images"] == reg["registered"]
    rec = WorkDir.of(work).load_scene_models()["scene"]
    assert rec.num_points3D() > points_before
    _, poses = model_cameras_poses(rec)
    registered = [n for n in picked if n in poses]
    assert len(registered) == reg["registered"] and set(reg["not_registered"]) == set(picked) - set(registered)
    for n in registered:
        gt = truth.poses[picked[n]]
        dt, dr = pose_error(poses[n].R, poses[n].t, gt.R, gt.t)
        assert dt < 0.05 and dr < 2.0, (n, dt, dr)
    with h5py.File(work / "features.h5", "r") as f:
        assert set(reg["not_registered"]).isdisjoint(f) and set(registered) <= set(f)


def test_a_session_beyond_the_mapped_ground_registers_in_rounds(work, second_session, tmp_path):
    """The second capture walked on past the end of the mapped half: its views there see none of the
    model's points, only those of its own earlier views. One round registers fewer of them than the
    default rounds, which triangulate the registered views' points for the next."""
    from pram.geometry import model_cameras_poses, pose_error
    from pram.update import add_datasets
    from pram.work import WorkDir
    full, cam, _ = second_session
    truth = load_dataset(full)
    half = SCENE_ARGS["num_mapping"]  # views of the 48-view walk on A's half: 0 .. half - 1
    onward = {f"onward_{i:03d}.png": f"map_{i:03d}.png" for i in range(half - 7, half + 9, 2)}
    one = unposed_dataset(full, cam, onward, tmp_path / "one", keep_intrinsics=True)
    w1 = tmp_path / "W1"
    shutil.copytree(work, w1, symlinks=True)
    cfg1 = WorkDir.of(w1).config().updated({"sfm": {"register_rounds": 1}})
    single = add_datasets(w1, [one], into="scene", cfg=cfg1)["registration"][one.name]
    again = unposed_dataset(full, cam, onward, tmp_path / "again", keep_intrinsics=True)
    rounds = add_datasets(work, [again], into="scene")["registration"][again.name]
    assert single["rounds"] == 1 and rounds["rounds"] >= 2
    assert rounds["registered"] > single["registered"]
    _, poses = model_cameras_poses(WorkDir.of(work).load_scene_models()["scene"])
    for n in (n for n in onward if n in poses):
        gt = truth.poses[onward[n]]
        dt, dr = pose_error(poses[n].R, poses[n].t, gt.R, gt.t)
        assert dt < 0.05 and dr < 2.0, (n, dt, dr)


def test_add_images_that_do_not_register_is_one_error(work, scenes, capsys, tmp_path):
    """Unposed images of the room's other side (half B: none of A's points in view) do not register:
    one line, nothing changed."""
    _, _, b = scenes
    names = (b / "mapping.txt").read_text().split()
    cam = next(ln.split(None, 1)[1] for ln in (b / "queries_with_intrinsics.txt").read_text().splitlines()
               if ln.split())
    far = {f"far_{n}": n for n in names[3:9]}  # the middle of B's half: A's points are behind these cameras
    bare = unposed_dataset(b, cam, far, tmp_path / "far", keep_intrinsics=True)
    before = tree_digests(work)
    code, out, err = run_cli(capsys, "update", work, "--add", bare, "--into", "scene")
    one_line_error(code, err, "registered")
    assert tree_digests(work) == before


def test_add_new_scene_makes_a_multi_scene_map(work, scenes, capsys):
    from pram.demo.scene import generate_scene
    from pram.mapfile import load_map
    root = scenes[0]
    other = root / "room5"
    if not other.exists():
        generate_scene(other, seed=5, num_mapping=16, num_queries=1, width=320, height=240)
    code, out, err = run_cli(capsys, "update", work, "--add", other)
    assert code == 0, err
    info = json.loads((work / "datasets.json").read_text())
    assert info["scenes"] == ["scene", "room5"]
    assert (work / "sfm" / "scene" / "images.bin").is_file() and (work / "sfm" / "room5" / "images.bin").is_file()
    assert not (work / "sfm" / "images.bin").exists()
    with h5py.File(work / "features.h5", "r") as f:
        assert "scene/map_000.png" in f and "room5/map_000.png" in f and "map_000.png" not in f
    m = load_map(work / "map.h5")
    assert m.scene_names == ["scene", "room5"] and all(n.partition("/")[0] in m.scene_names for n in m.vrf_image_names)
    assert localized(work, [(f"scene/{n}", p, c) for n, p, c in mapping_items(work / "scene", ["map_003.png"])]) == 1
    code, out, err = run_cli(capsys, "train", work, "--max-steps", "10")
    assert code == 0, err


def test_add_bad_input_changes_nothing(work, scenes, capsys, tmp_path):
    b = scenes[2]
    digest = tree_digests(work)
    code, _, err = run_cli(capsys, "update", work, "--add", b, "--into", "elsewhere")
    one_line_error(code, err, "--into elsewhere", "no such scene")
    code, _, err = run_cli(capsys, "update", work, "--add", work / "scene", "--into", "scene")
    one_line_error(code, err, "already in the map")
    code, _, err = run_cli(capsys, "update", work, "--add", work / "scene")
    one_line_error(code, err, "--into scene")
    unposed = split_dataset(b, tmp_path / "unposed", (b / "mapping.txt").read_text().split())
    shutil.rmtree(unposed / "gt")
    code, _, err = run_cli(capsys, "update", work, "--add", unposed, "--into", "scene")  # another place
    one_line_error(code, err, "none of its", "registered against scene scene")
    code, _, err = run_cli(capsys, "update", work, "--remove", tmp_path / "x.txt", "--add", b)
    one_line_error(code, err, "one of them")
    assert tree_digests(work) == digest and not (work / ".update").exists()


# ---------------------------------------------------------------------------------------------
# nothing lost


def test_failed_update_changes_nothing(work, scenes, monkeypatch):
    import pram.landmarks.update as lu
    from pram.update import add_datasets

    def broken(*args, **kwargs):
        raise RuntimeError("injected failure")

    digest = tree_digests(work)
    monkeypatch.setattr(lu, "update_landmark_map", broken)
    with pytest.raises(RuntimeError, match="injected"):
        add_datasets(work, [scenes[2]], into="scene")
    assert tree_digests(work) == digest and not (work / ".update").exists()


def test_killed_update_loses_nothing(work, scenes, capsys):
    """SIGKILL while the update stages its files: WORK is as before and still localizes; the next
    `pram update` discards the stage."""
    digest = tree_digests(work)
    env = {**os.environ, "PYTHONPATH": str(SRC), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "pram", "update", str(work), "--add", str(scenes[2]), "--into",
                             "scene"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    stage = work / ".update"
    deadline = time.time() + 1200  # a busy machine imports slowly
    while time.time() < deadline and proc.poll() is None and not (stage / "matches.h5").exists():
        time.sleep(0.05)
    assert proc.poll() is None, "the update ended before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert stage.exists() and tree_digests(work) == digest
    assert localized(work, mapping_items(work / "scene", ["map_003.png"])) == 1
    code, out, err = run_cli(capsys, "update", work)
    assert code == 0 and "discarded" in out, err
    assert not stage.exists() and tree_digests(work) == digest


def test_update_killed_during_its_renames_is_finished(work, scenes, monkeypatch):
    """A failure after the journal (half the renames done): the next update or train finishes it."""
    import pram.update as up
    from pram.mapfile import load_map
    real, calls = up._replace, []

    def flaky(src, dst):
        calls.append(dst)
        if len(calls) == 4:
            raise OSError("injected failure during the renames")
        real(src, dst)

    monkeypatch.setattr(up, "_replace", flaky)
    with pytest.raises(OSError, match="injected"):
        up.add_datasets(work, [scenes[2]], into="scene")
    monkeypatch.setattr(up, "_replace", real)
    assert (work / ".update" / "journal.json").is_file()
    assert up.recover_update(up.WorkDir(work)) == "finished"
    assert not (work / ".update").exists() and load_map(work / "map.h5").revision == 1
    assert localized(work, mapping_items(work / "scene", ["map_003.png"])) == 1


def test_new_ground_is_judged_on_the_ground_plane_when_directions_are_clustered_too():
    """With direction_weight the clustering features are 4-D (ground xy + w x viewing direction). New
    points on mapped ground that face another way join the nearest landmark; only points beyond the
    mapped ground make new landmarks."""
    from types import SimpleNamespace

    from pram.config import LandmarkConfig
    from pram.landmarks.update import _new_point_labels

    rng = np.random.default_rng(0)
    w = 2.0

    def cloud(n, x0, facing):
        xyz = np.column_stack([rng.uniform(x0, x0 + 10, n), rng.uniform(0, 10, n), rng.uniform(0, 3, n)])
        return xyz, np.column_stack([xyz[:, :2], np.tile(w * np.asarray(facing, float), (n, 1))])

    old_xyz, old_f = cloud(800, 0, (1, 0))
    turned_xyz, turned_f = cloud(300, 0, (-1, 0))  # the same room seen from the other side
    beyond_xyz, beyond_f = cloud(300, 30, (1, 0))  # a new room
    xyz = np.vstack([old_xyz, turned_xyz, beyond_xyz])
    feats = np.vstack([old_f, turned_f, beyond_f])
    ids = np.arange(1, len(xyz) + 1)
    quadrant = 1 + (old_xyz[:, 0] > 5).astype(int) + 2 * (old_xyz[:, 1] > 5).astype(int)
    prev = SimpleNamespace(labels={int(p): int(q) for p, q in zip(ids[:800], quadrant)},
                           sd=SimpleNamespace(point_ids=ids[:800]))
    sd = SimpleNamespace(point_ids=ids, xyz=xyz)
    cfg = LandmarkConfig(direction_weight=w)
    lab, info = _new_point_labels(sd, prev, feats, cfg, next_label=5)
    assert np.array_equal(lab[:800], quadrant)
    assert set(lab[800:1100].tolist()) <= {1, 2, 3, 4}, "turned points on mapped ground made new landmarks"
    assert lab[1100:].min() >= 5 and info["points_new_ground"] == 300
    assert info["points_joined"] == 300 and info["landmarks_new"]
