"""Your own place: plain images / video -> SfM map, COLMAP import, evaluation after alignment."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from pram import PramError
from pram.config import PramConfig
from pram.datasets.layout import (
    load_datasets,
    read_colmap_text_model,
    write_colmap_text_model,
    write_dataset,
)
from pram.datasets.own import list_images, write_images_dataset
from pram.datasets.video import VideoConfig, dataset_from_video
from pram.evaluation.align import Sim3, evaluate_pose_file_aligned, ransac_sim3, umeyama
from pram.geometry import Pose, qvec_to_rotmat
from pram.pipeline import map_datasets, map_own_place, scale_to_known_distance
from pram.posefile import write_poses

KITCHEN = "7scenes-redkitchen-a"
SIFT = PramConfig().updated({"features": {"name": "sift"}})
SMALL = PramConfig().updated({"landmarks": {"num_landmarks": 3}})


def _random_sim(rng) -> Sim3:
    q = rng.normal(size=4)
    return Sim3(float(rng.uniform(0.2, 5.0)), qvec_to_rotmat(q / np.linalg.norm(q)), rng.normal(size=3) * 3)


def _cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pram", *map(str, args)], check=False, capture_output=True,
                          text=True, timeout=600)


def _one_line_error(stderr: str, message: str = "") -> bool:
    """The CLI's one error line (progress bars aside), no traceback."""
    lines = [ln for ln in stderr.replace("\r", "\n").splitlines() if ln.strip() and "it/s" not in ln
             and "/s]" not in ln and "?" not in ln[:40]]
    return "Traceback" not in stderr and len(lines) == 1 and lines[0].startswith("pram: error:") and message in lines[0]


def _no_temporaries(folder: Path) -> bool:
    return not any(p.name.startswith(".") for p in folder.iterdir()) if folder.is_dir() else True


# alignment -----------------------------------------------------------------------------------
def test_umeyama_and_ransac_recover_a_known_similarity():
    rng = np.random.default_rng(3)
    sim = _random_sim(rng)
    src = rng.normal(size=(40, 3))
    dst = sim.apply(src)
    dst[:6] += rng.normal(size=(6, 3)) * 5  # outliers
    est = umeyama(src[6:], dst[6:])
    assert est.scale == pytest.approx(sim.scale, rel=1e-10)
    np.testing.assert_allclose(est.R, sim.R, atol=1e-10)
    est, inliers = ransac_sim3(src, dst, threshold=0.01)
    assert inliers[6:].all() and not inliers[:6].any()
    np.testing.assert_allclose(est.t, sim.t, atol=1e-9)
    # a pose moves with its camera: centre and viewing direction
    p = Pose(qvec_to_rotmat([0.9, 0.1, -0.2, 0.3]), np.array([0.3, -1.0, 2.0]))
    moved = est.transform_pose(p)
    np.testing.assert_allclose(moved.center, sim.apply(p.center[None])[0], atol=1e-9)
    np.testing.assert_allclose(moved.R @ sim.R, p.R, atol=1e-9)


def test_evaluate_align_recovers_the_gt_frame(shared_data, tmp_path):
    """A WORK whose model is the GT under a known similarity: the query poses given in that frame
    evaluate to zero error after --align, and are far off without it."""
    src = shared_data(KITCHEN)
    cams, poses = read_colmap_text_model(src / "gt")
    mapping = (src / "mapping.txt").read_text().split()
    queries = (src / "queries.txt").read_text().split()[:10]
    sim = _random_sim(np.random.default_rng(1))
    inv = Sim3(1 / sim.scale, sim.R.T, -(sim.R.T @ sim.t) / sim.scale)  # GT -> the map's frame
    moved = {n: inv.transform_pose(poses[n]) for n in mapping + queries}
    write_colmap_text_model(tmp_path / "text", mapping, cams, moved)
    (tmp_path / "W" / "sfm").mkdir(parents=True)
    pycolmap.Reconstruction(str(tmp_path / "text")).write(str(tmp_path / "W" / "sfm"))
    write_poses(tmp_path / "poses.txt", {q: moved[q] for q in queries})
    (tmp_path / "queries.txt").write_text("\n".join(queries) + "\n")
    m = evaluate_pose_file_aligned(tmp_path / "poses.txt", src / "gt", tmp_path / "queries.txt", tmp_path / "W")
    assert m["alignment"]["images"] == len(mapping) and m["alignment"]["inliers"] == len(mapping)
    assert m["alignment"]["scale"] == pytest.approx(sim.scale, rel=1e-6)
    assert m["alignment"]["max_centre_error"] < 1e-5
    assert m["recall"]["0.05m_5deg"] == 1.0 and m["median_translation_m"] < 1e-5
    m = evaluate_pose_file_aligned(tmp_path / "poses.txt", src / "gt", tmp_path / "queries.txt", tmp_path / "W",
                                   use_orientations=True)
    assert m["alignment"]["max_rotation_error_deg"] < 1e-3 and m["median_translation_m"] < 1e-5
    r = _cli("evaluate", tmp_path / "poses.txt", "--gt", src / "gt", "--queries", tmp_path / "queries.txt",
             "--json", tmp_path / "plain.json")
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "plain.json").read_text())["recall"]["0.05m_5deg"] == 0.0
    # --align WORK reads the WORK's model: --json may not overwrite one of its files
    model_file = next(p for p in (tmp_path / "W").rglob("*") if p.is_file())
    before = model_file.read_bytes()
    r = _cli("evaluate", tmp_path / "poses.txt", "--gt", src / "gt", "--queries", tmp_path / "queries.txt",
             "--align", tmp_path / "W", "--json", model_file)
    assert r.returncode == 1 and _one_line_error(r.stderr, "one of this command's inputs"), r.stderr
    assert model_file.read_bytes() == before
    # the aligned cameras' orientation error is printed; past EvalConfig.align_rotation_warn_deg the
    # command says the map and the GT disagree on more than their frame
    r = _cli("evaluate", tmp_path / "poses.txt", "--gt", src / "gt", "--queries", tmp_path / "queries.txt",
             "--align", tmp_path / "W")
    assert r.returncode == 0 and "camera orientation error after alignment" in r.stdout
    assert "disagree on more than their frame" not in r.stderr
    turn, _ = cv2.Rodrigues(np.array([0.0, np.radians(6.0), 0.0]))  # every camera turned on the spot
    turned = {n: Pose(turn @ p.R, -(turn @ p.R) @ p.center) for n, p in moved.items()}
    write_colmap_text_model(tmp_path / "text2", mapping, cams, turned)
    (tmp_path / "W2" / "sfm").mkdir(parents=True)
    pycolmap.Reconstruction(str(tmp_path / "text2")).write(str(tmp_path / "W2" / "sfm"))
    r = _cli("evaluate", tmp_path / "poses.txt", "--gt", src / "gt", "--queries", tmp_path / "queries.txt",
             "--align", tmp_path / "W2")
    assert r.returncode == 0 and "disagree on more than their frame" in r.stderr, r.stderr


# from-video ----------------------------------------------------------------------------------
def _write_video(path: Path, frames: list[np.ndarray], fps: float = 10.0) -> Path:
    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    assert vw.isOpened()
    for f in frames:
        vw.write(f)
    vw.release()
    return path


def _kitchen_frames(shared_data, n: int, stride: int = 1) -> list[np.ndarray]:
    src = shared_data(KITCHEN)
    names = (src / "mapping.txt").read_text().split()[::stride][:n]
    return [cv2.imread(str(src / "images" / name)) for name in names]


def test_from_video_keeps_sharp_distinct_frames(shared_data, tmp_path):
    frames = _kitchen_frames(shared_data, 20)
    seq = []
    for i, f in enumerate(frames):
        seq.append(f)
        if i % 4 == 0:
            seq.append(f.copy())  # a repeated frame
        if i == 10:
            seq.append(cv2.GaussianBlur(f, (0, 0), 6))  # a blurred one
    video = _write_video(tmp_path / "walk.avi", seq)
    cam = "PINHOLE 640 480 525.505 525.505 320 240"  # the SfM pseudo GT's RGB focal length
    r = _cli("data", "from-video", video, "--out", tmp_path / "DS", "--fps", 0, "--camera", cam)
    assert r.returncode == 0, r.stderr
    ds = tmp_path / "DS"
    mapping = (ds / "mapping.txt").read_text().split()
    queries = (ds / "queries.txt").read_text().split()
    assert len(mapping) + len(queries) == 20, "the 5 repeats and the blurred frame are skipped"
    assert len(queries) == 4 and not set(queries) & set(mapping)
    assert all((ds / "images" / n).is_file() for n in mapping + queries)
    assert mapping[0] == "frame_000000.png" and sorted(mapping) == mapping
    lines = (ds / "queries_with_intrinsics.txt").read_text().splitlines()
    assert [ln.split()[0] for ln in lines] == queries and lines[0].split()[1:4] == ["PINHOLE", "640", "480"]
    assert load_datasets([ds])[0].queries == queries
    assert _no_temporaries(tmp_path)


def test_from_video_bad_inputs(tmp_path):
    (tmp_path / "empty.mp4").write_bytes(b"")
    (tmp_path / "text.avi").write_text("not a video at all\n" * 100)
    black = [np.zeros((120, 160, 3), np.uint8)] * 3
    _write_video(tmp_path / "still.avi", black)  # frames, but all the same: fewer than 2 usable
    for video in ("empty.mp4", "text.avi", "still.avi", "missing.mp4"):
        r = _cli("data", "from-video", tmp_path / video, "--out", tmp_path / "DS")
        assert r.returncode == 1, (video, r.stderr)
        assert _one_line_error(r.stderr), (video, r.stderr)
        assert not (tmp_path / "DS").exists() and _no_temporaries(tmp_path)
    with pytest.raises(PramError, match="no readable frames|cannot open"):
        dataset_from_video(tmp_path / "text.avi", tmp_path / "DS", VideoConfig())


# plain folders -------------------------------------------------------------------------------
def test_images_folder_becomes_a_dataset(tmp_path):
    img = np.full((40, 60, 3), 128, np.uint8)
    for rel in ("b.jpg", "a.png", "sub/c.jpg"):
        (tmp_path / "imgs" / rel).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(tmp_path / "imgs" / rel), img)
    (tmp_path / "imgs" / "notes.txt").write_text("x")
    assert list_images(tmp_path / "imgs") == ["a.png", "b.jpg", "sub/c.jpg"]
    from pram.datasets.own import load_own_dataset
    from pram.geometry import parse_camera
    root = write_images_dataset(tmp_path / "imgs", tmp_path / "W" / "dataset", parse_camera("PINHOLE 60 40 50 50 30 20"))
    ds = load_own_dataset(root)
    assert ds.mapping == ["a.png", "b.jpg", "sub/c.jpg"] and not ds.has_mapping_poses
    assert ds.cameras["sub/c.jpg"].model == "PINHOLE" and ds.image_path("sub/c.jpg").is_file()
    assert _no_temporaries(tmp_path / "W")


def _noise_images(folder: Path, sizes) -> Path:
    rng = np.random.default_rng(0)
    folder.mkdir(parents=True)
    for i, (w, h) in enumerate(sizes):
        img = cv2.GaussianBlur(rng.integers(0, 255, (h, w, 3), dtype=np.uint8), (0, 0), 1.5)
        cv2.imwrite(str(folder / f"img{i}.png"), img)
    return folder


def _nothing_finished(work: Path) -> bool:
    return not (work / "map.h5").exists() and not (work / "dataset").exists() and not (work / "sfm").exists() \
        and not (work / "datasets.json").exists()


def test_bad_inputs_give_one_line_errors(tmp_path):
    cases = {
        "no overlap": (["map", _noise_images(tmp_path / "noise", [(320, 240)] * 3), "--features", "sift"],
                       "do not overlap"),
        "mixed sizes": (["map", _noise_images(tmp_path / "mixed", [(320, 240), (300, 240)]), "--features", "sift"],
                        "different sizes"),
        "not a model": (["map", "--colmap", tmp_path, "--images", tmp_path / "noise"], "not a COLMAP model"),
    }
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "cameras.bin").write_bytes(b"\x01\x02")
    (tmp_path / "broken" / "images.bin").write_bytes(b"\x03")
    cases["damaged model"] = (["map", "--colmap", tmp_path / "broken", "--images", tmp_path / "noise"],
                              "cannot read the COLMAP model")
    for i, (what, (args, message)) in enumerate(cases.items()):
        work = tmp_path / f"W{i}"
        r = _cli(*args, "--out", work)
        assert r.returncode == 1, (what, r.stderr)
        assert _one_line_error(r.stderr, message), (what, r.stderr)
        assert _nothing_finished(work), (what, sorted(p.name for p in work.iterdir()))


def test_python_api_checks_like_the_command(tmp_path):
    """map_own_place refuses what `pram map` refuses, before any work: a WORK holding a finished map
    (unless force) and mapping images of different sizes without intrinsics."""
    work = tmp_path / "W"
    work.mkdir()
    (work / "map.h5").write_bytes(b"a finished map")
    folder = _noise_images(tmp_path / "imgs", [(320, 240)] * 3)
    with pytest.raises(PramError, match="already holds a finished map"):
        map_own_place([folder], work)
    assert sorted(p.name for p in work.iterdir()) == ["map.h5"]
    mixed = _noise_images(tmp_path / "mixed", [(320, 240), (300, 240)])
    with pytest.raises(PramError, match="different sizes"):
        map_own_place([mixed], tmp_path / "W2")
    assert _nothing_finished(tmp_path / "W2")


# COLMAP import -------------------------------------------------------------------------------
def _tiny_kitchen(shared_data, root: Path, n: int = 6) -> Path:
    src = shared_data(KITCHEN)
    cams, poses = read_colmap_text_model(src / "gt")
    mapping = (src / "mapping.txt").read_text().split()[::6][:n]  # consecutive frames barely move
    write_dataset(root, cams, poses, mapping, [])
    (root / "images").rmdir()
    (root / "images").symlink_to(src / "images")
    return root


def test_colmap_import_of_the_gt_model_gives_the_posed_map(shared_data, tmp_path):
    ds_root = _tiny_kitchen(shared_data, tmp_path / "tiny")
    ds = load_datasets([ds_root])
    posed = map_datasets(ds, tmp_path / "W_posed", SMALL)
    model = tmp_path / "model"
    model.mkdir()
    pycolmap.Reconstruction(str(ds_root / "gt")).write(str(model))  # the GT as a binary COLMAP model
    imported = map_own_place([], tmp_path / "W_colmap", SMALL, colmap=model, images=ds_root / "images")
    a = pycolmap.Reconstruction(str(tmp_path / "W_posed" / "sfm"))
    b = pycolmap.Reconstruction(str(tmp_path / "W_colmap" / "sfm"))
    assert a.num_points3D() == b.num_points3D() > 100
    pa = np.array(sorted(p.xyz.tolist() for p in a.points3D.values()))
    pb = np.array(sorted(p.xyz.tolist() for p in b.points3D.values()))
    np.testing.assert_allclose(pa, pb, atol=1e-6)
    for k in ("landmarks", "vrfs", "points3d_reconstructed", "points3d_filtered", "points3d_kept"):
        assert posed["map_stats"][k] == imported["map_stats"][k], k
    assert imported["map_stats"]["metric"] is False and posed["map_stats"]["metric"] is True
    info = json.loads((tmp_path / "W_colmap" / "datasets.json").read_text())
    assert info["metric"] is False and Path(info["datasets"][0]) == tmp_path / "W_colmap" / "dataset"
    # --scale from a known distance: twice the true distance doubles the map and makes it metric
    names = ds[0].mapping
    true = float(np.linalg.norm(ds[0].poses[names[0]].center - ds[0].poses[names[-1]].center))
    factor = scale_to_known_distance(tmp_path / "W_colmap", SMALL, names[0], names[-1], 2 * true)
    assert factor == pytest.approx(2.0, rel=1e-6)
    c = pycolmap.Reconstruction(str(tmp_path / "W_colmap" / "sfm"))
    pc = np.array(sorted(p.xyz.tolist() for p in c.points3D.values()))
    np.testing.assert_allclose(pc, 2 * pb, atol=1e-5)
    with pytest.raises(PramError, match="not a registered image"):
        scale_to_known_distance(tmp_path / "W_colmap", SMALL, names[0], "nope.jpg", 1.0)


# end to end ----------------------------------------------------------------------------------
@pytest.mark.slow
def test_video_to_map_to_localize(shared_data, tmp_path):
    """A video of 20 real frames -> from-video -> map (SfM, no poses) -> train -> localize."""
    video = _write_video(tmp_path / "walk.avi", _kitchen_frames(shared_data, 20, stride=2))
    cam = "PINHOLE 640 480 525.505 525.505 320 240"  # the SfM pseudo GT's RGB focal length
    ds = tmp_path / "DS"
    assert _cli("data", "from-video", video, "--out", ds, "--fps", 0, "--camera", cam).returncode == 0
    r = _cli("map", ds, "--out", tmp_path / "W", "--landmarks", 4)
    assert r.returncode == 0, r.stderr
    assert "incremental SfM" in r.stdout and "given" in r.stdout
    stats = json.loads((tmp_path / "W" / "map_stats.json").read_text())
    assert stats["metric"] is False and stats["points3d_kept"] > 500
    summary = json.loads((tmp_path / "W" / "map_summary.json").read_text())
    assert summary["scenes"]["DS"]["images_registered"] == 16
    from pram.config import TrainConfig
    from pram.recognition.train import TrainOptions, train_config, train_recognizer
    train_recognizer(tmp_path / "W", train_config(TrainConfig(max_steps=150, num_augmented=1), max_minutes=60),
                     TrainOptions(progress=False))
    r = _cli("localize", tmp_path / "W", "--queries", ds / "queries_with_intrinsics.txt", "--images", ds / "images",
             "--out", tmp_path / "poses.txt")
    assert r.returncode == 0, r.stderr
    poses = (tmp_path / "poses.txt").read_text().splitlines()
    assert len(poses) >= 3, r.stdout
