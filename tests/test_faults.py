"""Fault tests (issue 15): one or more per class of bad input. Each ends in a clear one-line error (exit
1), a usage error (exit 2) or is handled right, and a finished WORK's files stay byte-identical."""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from pram import PramError
from pram.cli import main
from pram.datasets.layout import load_dataset, read_colmap_text_model
from pram.geometry import Camera
from helpers import tiny_dataset

PROGRESS = re.compile(r"\d+%\||\d+/\d+ \[|\?\w+/s\]")  # a tqdm bar
SRC = Path(__file__).resolve().parents[1] / "src"
FINISHED = ("map.h5", "recognizer.pt", "recognizer_last.pt", "features.h5", "matches.h5", "datasets.json",
            "sfm/images.bin", "sfm/points3D.bin")


def run_cli(capsys, *argv):
    """(exit code, stdout, stderr without progress bars)."""
    try:
        code = main([str(a) for a in argv])
    except SystemExit as e:  # argparse
        code = e.code
    out = capsys.readouterr()
    return code, out.out, "\n".join(error_lines(out.err))


def error_lines(err: str) -> list[str]:
    """stderr without tqdm progress bars."""
    return [ln for ln in err.replace("\r", "\n").splitlines() if ln.strip() and not PROGRESS.search(ln)]


def digests(work: Path) -> dict[str, str]:
    return {n: hashlib.sha256((work / n).read_bytes()).hexdigest() for n in FINISHED if (work / n).is_file()}


def one_line_error(code, err, *words):
    assert code == 1, err
    assert err.startswith("pram: error:") and err.count("\n") == 0, err
    for w in words:
        assert w in err, err


@pytest.fixture(scope="session")
def scene(tmp_path_factory):
    from pram.demo.scene import generate_scene
    return generate_scene(tmp_path_factory.mktemp("faults") / "scene", seed=3, num_mapping=16, num_queries=3,
                          width=320, height=240)


@pytest.fixture(scope="session")
def trained_work(scene, tmp_path_factory):
    """A tiny WORK mapped and trained (30 steps): read-only, copy it to change it."""
    work = tmp_path_factory.mktemp("faults") / "W"
    assert main(["run", str(scene), "--out", str(work), "--features", "sift", "--max-steps", "30"]) == 0
    return work


@pytest.fixture
def work_copy(trained_work, tmp_path):
    dst = tmp_path / "W"
    shutil.copytree(trained_work, dst)
    return dst


def _gt_lines(ds: Path) -> list[str]:
    return (ds / "gt" / "images.txt").read_text().splitlines()


# ---------------------------------------------------------------------------------------------
# Names


@pytest.mark.parametrize("name", ["../../escape/x.png", "/etc/hostname", "a b.png", "./img000.png", "dir/../x.png"])
def test_bad_mapping_names_refused_before_work(capsys, tmp_path, name):
    ds = tiny_dataset(tmp_path / "ds")
    (ds / "mapping.txt").write_text(f"img000.png\n{name}\n")
    work = tmp_path / "W"
    code, out, err = run_cli(capsys, "map", ds, "--out", work, "--features", "sift")
    one_line_error(code, err, "image name")
    assert not work.exists() or not any(work.iterdir())
    assert not (tmp_path / "escape").exists()


def test_bad_names_in_query_list_and_gt(tmp_path):
    ds = tiny_dataset(tmp_path / "ds")
    q = ds / "queries_with_intrinsics.txt"
    q.write_text("../img004.png PINHOLE 64 48 50 50 32 24\n")
    with pytest.raises(PramError, match="leaves"):
        load_dataset(ds)
    tiny_dataset(ds)
    lines = _gt_lines(ds)
    lines[1] = lines[1].replace("img000.png", "/abs/img000.png")
    (ds / "gt" / "images.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(PramError, match="absolute"):
        read_colmap_text_model(ds / "gt")


def test_link_images_never_leaves_its_folder(tmp_path):
    from pram.mapping.reconstruction import _link_images
    with pytest.raises(PramError):
        _link_images(tmp_path / "t", {"../../../escape/images/x.png": tmp_path / "x.png"})
    assert not (tmp_path.parent / "escape").exists() and not (tmp_path / "escape").exists()


def test_localize_query_names_stay_inside_images(capsys, trained_work, scene, tmp_path):
    (tmp_path / "outside.png").write_bytes((scene / "images" / sorted(os.listdir(scene / "images"))[0]).read_bytes())
    qlist = tmp_path / "q.txt"
    qlist.write_text("../outside.png PINHOLE 320 240 300 300 160 120\n")
    code, out, err = run_cli(capsys, "localize", trained_work, "--queries", qlist, "--images", scene / "images",
                             "--out", tmp_path / "p.txt")
    one_line_error(code, err, "image name")
    assert not (tmp_path / "p.txt").exists()


# ---------------------------------------------------------------------------------------------
# Cameras and poses


@pytest.mark.parametrize("line,word", [
    ("PINHOLE 64 48 -50 50 32 24", "focal"), ("PINHOLE 64 48 0 50 32 24", "focal"),
    ("PINHOLE 64 48 nan 50 32 24", "finite"), ("PINHOLE 0 48 50 50 32 24", "size"),
    ("FISHEYE_X 64 48 50 50 32 24", "unsupported"), ("SIMPLE_PINHOLE 64 48 inf 32 24", "finite")])
def test_bad_cameras_refused_with_file_and_line(tmp_path, line, word):
    ds = tiny_dataset(tmp_path / "ds")
    (ds / "queries_with_intrinsics.txt").write_text(f"img004.png {line}\nimg005.png PINHOLE 64 48 50 50 32 24\n")
    with pytest.raises(PramError, match=word) as e:
        load_dataset(ds)
    assert "queries_with_intrinsics.txt:1" in str(e.value)
    cams = (ds / "gt" / "cameras.txt").read_text().splitlines()
    cams[1] = "1 " + line
    (ds / "gt" / "cameras.txt").write_text("\n".join(cams) + "\n")
    with pytest.raises(PramError, match=word):
        read_colmap_text_model(ds / "gt")
    with pytest.raises(PramError):
        Camera(line.split()[0], int(line.split()[1]), int(line.split()[2]),
               np.array([float(v) for v in line.split()[3:]]))


@pytest.mark.parametrize("q", ["nan 0 0 0", "0 0 0 0", "1 0 0 0 inf"])
def test_bad_gt_poses_refused(capsys, tmp_path, q):
    ds = tiny_dataset(tmp_path / "ds")
    lines = _gt_lines(ds)
    p = lines[1].split()
    vals = q.split()
    p[1:1 + len(vals)] = vals
    lines[1] = " ".join(p)
    (ds / "gt" / "images.txt").write_text("\n".join(lines) + "\n")
    code, out, err = run_cli(capsys, "map", ds, "--out", tmp_path / "W", "--features", "sift")
    one_line_error(code, err, "images.txt:2")


def test_images_txt_with_or_without_points2d_lines(tmp_path):
    ds = tiny_dataset(tmp_path / "ds")
    cams, poses = read_colmap_text_model(ds / "gt")
    lines = _gt_lines(ds)
    no_empty = [ln for ln in lines if ln.strip()]
    (ds / "gt" / "images.txt").write_text("\n".join(no_empty) + "\n")
    cams2, poses2 = read_colmap_text_model(ds / "gt")
    assert list(poses2) == list(poses)
    for n in poses:
        np.testing.assert_allclose(poses2[n].R, poses[n].R)
    # POINTS2D lines with observations (x y point3D_id triples, 12 numbers) are skipped too
    with_pts = []
    for ln in no_empty:
        with_pts.append(ln)
        if not ln.startswith("#"):
            with_pts.append("10.5 20.5 -1 11 21 3 12.5 22.5 -1 13 23 4")
    (ds / "gt" / "images.txt").write_text("\n".join(with_pts) + "\n")
    assert list(read_colmap_text_model(ds / "gt")[1]) == list(poses)


def test_mapping_image_without_pose_is_an_error_not_sfm(tmp_path):
    ds = tiny_dataset(tmp_path / "ds")
    lines = [ln for ln in _gt_lines(ds) if "img001.png" not in ln]
    (ds / "gt" / "images.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(PramError, match="img001.png.*without a pose|without a pose.*img001.png"):
        load_dataset(ds)


def test_image_size_checked_against_gt_camera_before_work(capsys, tmp_path):
    ds = tiny_dataset(tmp_path / "ds")
    img = cv2.imread(str(ds / "images" / "img002.png"))
    cv2.imwrite(str(ds / "images" / "img002.png"), cv2.resize(img, (128, 96)))
    work = tmp_path / "W"
    code, out, err = run_cli(capsys, "map", ds, "--out", work, "--features", "sift")
    one_line_error(code, err, "img002.png", "128x96", "64x48")
    assert not (work / "features.partial.h5").exists()


# ---------------------------------------------------------------------------------------------
# Outputs and finished artefacts


def test_outputs_that_are_inputs_or_folders_refused(capsys, trained_work, scene, tmp_path):
    before = digests(trained_work)
    q = scene / "queries_with_intrinsics.txt"
    for out, word in ((trained_work / "map.h5", "inputs"), (trained_work / "recognizer.pt", "inputs"),
                      (q, "inputs"), (tmp_path, "folder"), (q / "x.txt", "not a folder")):
        code, _, err = run_cli(capsys, "localize", trained_work, "--queries", q, "--images", scene / "images",
                               "--out", out)
        one_line_error(code, err, word)
    poses = tmp_path / "p.txt"
    poses.write_text("")
    code, _, err = run_cli(capsys, "evaluate", poses, "--gt", scene / "gt", "--queries", scene / "queries.txt",
                           "--json", poses)
    one_line_error(code, err, "inputs")
    assert digests(trained_work) == before


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write anywhere")
def test_unwritable_out_refused(capsys, trained_work, scene, tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    code, _, err = run_cli(capsys, "localize", trained_work, "--queries", scene / "queries_with_intrinsics.txt",
                           "--images", scene / "images", "--out", ro / "p.txt")
    one_line_error(code, err, "cannot write")


def test_finished_map_replaced_only_with_force_and_kept(capsys, scene, work_copy):
    before = digests(work_copy)
    code, _, err = run_cli(capsys, "map", scene, "--out", work_copy, "--features", "sift")
    one_line_error(code, err, "--force")
    code, _, err = run_cli(capsys, "run", scene, "--out", work_copy, "--features", "sift", "--max-steps", "1")
    one_line_error(code, err, "--force")
    assert digests(work_copy) == before
    code, _, err = run_cli(capsys, "map", scene, "--out", work_copy, "--features", "sift", "--force")
    assert code == 0, err
    assert hashlib.sha256((work_copy / "map.h5.prev").read_bytes()).hexdigest() == before["map.h5"]


def test_train_never_replaces_a_better_recognizer(capsys, work_copy):
    before = digests(work_copy)
    (work_copy / "recognizer_last.pt").unlink()
    code, out, err = run_cli(capsys, "train", work_copy, "--max-minutes", "0")  # an untrained model
    assert code == 0, err
    assert digests(work_copy)["recognizer.pt"] == before["recognizer.pt"]
    assert json.loads((work_copy / "training_summary.json").read_text())["kept_existing_recognizer"]
    # another preset: its checkpoint would replace recognizer_last.pt, so only with --force
    before = digests(work_copy)
    code, out, err = run_cli(capsys, "train", work_copy, "--preset", "paper", "--max-steps", "1")
    one_line_error(code, err, "--force")
    assert digests(work_copy) == before


def test_train_follows_the_work_s_own_train_config(capsys, work_copy):
    """`pram train WORK` trains with the train section WORK was built with, as `pram run` does; the
    command line's --max-steps still wins."""
    info = json.loads((work_copy / "datasets.json").read_text())
    info["config"]["train"].update(max_steps=4, eval_every_steps=2)
    (work_copy / "datasets.json").write_text(json.dumps(info))
    for name in ("recognizer_last.pt", "training_summary.json"):
        (work_copy / name).unlink()
    code, out, err = run_cli(capsys, "train", work_copy, "--force", "--max-minutes", "0.3")  # cap: fails fast
    assert code == 0, err
    assert json.loads((work_copy / "training_summary.json").read_text())["steps"] == 4
    (work_copy / "recognizer_last.pt").unlink()
    code, out, err = run_cli(capsys, "train", work_copy, "--max-steps", "6", "--force")
    assert code == 0, err
    assert json.loads((work_copy / "training_summary.json").read_text())["steps"] == 6


def test_better_model_replaces_and_old_is_kept(tmp_path):
    from test_recognition import TINY, fast_config, synthetic_data, tiny_map
    from pram.recognition.train import TrainOptions, train_recognizer
    torch.set_num_threads(1)
    data = synthetic_data()
    opts = TrainOptions(model_overrides=TINY, data=data, landmark_map=tiny_map(), progress=False, resume=False)
    s1 = train_recognizer(tmp_path, fast_config(max_steps=1), opts)
    old = (tmp_path / "recognizer.pt").read_bytes()
    s2 = train_recognizer(tmp_path, fast_config(max_steps=150), opts)
    assert s2["validation_precision"] > s1["validation_precision"] and not s2["kept_existing_recognizer"]
    assert (tmp_path / "recognizer.pt.prev").read_bytes() == old
    good = (tmp_path / "recognizer.pt").read_bytes()
    s3 = train_recognizer(tmp_path, fast_config(max_steps=1), opts)
    assert s3["kept_existing_recognizer"] and (tmp_path / "recognizer.pt").read_bytes() == good
    train_recognizer(tmp_path, fast_config(max_steps=1), dataclasses.replace(opts, force=True))  # --force: replaced
    assert (tmp_path / "recognizer.pt").read_bytes() != good
    assert (tmp_path / "recognizer.pt.prev").read_bytes() == good


# ---------------------------------------------------------------------------------------------
# Feature cache


def test_features_reextracted_when_an_image_changes(tmp_path):
    import h5py
    from pram.features.io import extract_images

    class CountingExtractor:
        name, descriptor_dim, calls = "fake", 4, 0

        def extract(self, image):
            from pram.features.base import Features
            CountingExtractor.calls += 1
            v = float(image.mean())
            return Features(np.full((2, 2), v, np.float32), np.ones(2, np.float32), np.ones((2, 4), np.float32),
                            (image.shape[1], image.shape[0]))

    ds = tiny_dataset(tmp_path / "ds", n_map=3, n_query=0)
    paths = {n: ds / "images" / n for n in ("img000.png", "img001.png", "img002.png")}
    images = [(n, (lambda p=p: cv2.imread(str(p)))) for n, p in paths.items()]
    out = tmp_path / "f.h5"
    extract_images(CountingExtractor(), images, out, sources=paths)
    assert CountingExtractor.calls == 3
    s = extract_images(CountingExtractor(), images, out, sources=paths)
    assert CountingExtractor.calls == 3 and s["skipped"] == 3
    time.sleep(0.01)
    cv2.imwrite(str(paths["img001.png"]), np.zeros((48, 64, 3), np.uint8))  # "fixed" image
    s = extract_images(CountingExtractor(), images, out, sources=paths)
    assert CountingExtractor.calls == 4 and s["reextracted"] == ["img001.png"]
    with h5py.File(out) as f:
        assert float(f["img001.png/keypoints"][0, 0]) == 0.0


def test_killed_map_resumes_extraction(scene, tmp_path, monkeypatch):
    import pram.mapping.build as mapping
    from pram.config import PramConfig
    from pram.datasets.layout import load_datasets
    from pram.io_utils import ImageSource
    from pram.work import WorkDir
    cfg = PramConfig().updated({"features": {"name": "sift"}})
    datasets = load_datasets([scene])
    calls = {"n": 0}
    real = ImageSource.__call__

    def dying(source):
        calls["n"] += 1
        if calls["n"] == 6:
            raise KeyboardInterrupt
        return real(source)

    monkeypatch.setattr(ImageSource, "__call__", dying)
    work = tmp_path / "W"
    with pytest.raises(KeyboardInterrupt):
        mapping.build_reference_models(datasets, WorkDir(work), cfg)
    assert (work / "features.partial.h5").is_file() and not (work / "features.h5").exists()
    calls["n"] = 100
    s = mapping.build_reference_models(datasets, WorkDir(work), cfg)
    assert s["features"]["skipped"] == 5 and s["features"]["extracted"] == 11
    assert (work / "features.h5").is_file() and not (work / "features.partial.h5").exists()


# ---------------------------------------------------------------------------------------------
# evaluate


def test_evaluate_duplicates_nan_and_strict_json(capsys, trained_work, scene, tmp_path):
    poses = (trained_work / "poses.txt").read_text()
    gt_lines = [ln for ln in _gt_lines(scene) if ln.strip() and not ln.startswith("#")]
    queries = (scene / "queries.txt").read_text().split()
    line = next(ln for ln in gt_lines if ln.split()[-1] == queries[0]).split()
    est = tmp_path / "est.txt"
    est.write_text(poses + f"{queries[0]} {' '.join(line[1:8])}\n" * 2)
    code, _, err = run_cli(capsys, "evaluate", est, "--gt", scene / "gt", "--queries", scene / "queries.txt")
    one_line_error(code, err, "second pose", queries[0])
    est.write_text(f"{queries[0]} {' '.join(line[1:8])}\n")  # one query of three: infinite errors for two
    out = tmp_path / "m.json"
    code, _, err = run_cli(capsys, "evaluate", est, "--gt", scene / "gt", "--queries", scene / "queries.txt",
                           "--json", out)
    assert code == 0, err
    m = json.loads(out.read_text(), parse_constant=lambda c: pytest.fail(f"not JSON: {c}"))
    assert m["num_localized"] == 1 and m["median_translation_m"] is None
    assert (out.stat().st_mode & 0o777) == (0o666 & ~_umask())
    gt = tmp_path / "gt"
    shutil.copytree(scene / "gt", gt)
    txt = (gt / "images.txt").read_text().replace(" ".join(line[5:8]), "nan 0 0", 1)
    (gt / "images.txt").write_text(txt)
    code, _, err = run_cli(capsys, "evaluate", est, "--gt", gt, "--queries", scene / "queries.txt")
    one_line_error(code, err, "finite")


def _umask() -> int:
    m = os.umask(0o022)
    os.umask(m)
    return m


# ---------------------------------------------------------------------------------------------
# Usage, exit codes, signals


@pytest.mark.parametrize("argv", [
    ["map", "D", "--out", "W", "--dataset-preset", "foo"], ["train", "W", "--max-minutes", "nan"],
    ["train", "W", "--max-minutes", "-1"], ["train", "W", "--max-steps", "-3"], ["run", "D", "--out", "W",
                                                                                 "--max-minutes", "inf"]])
def test_usage_errors_exit_2(capsys, argv):
    code, out, err = run_cli(capsys, *argv)
    assert code == 2 and "Traceback" not in err and "usage:" in err


def test_localize_fails_when_every_image_is_missing(capsys, caplog, trained_work, scene, tmp_path):
    code, _, err = run_cli(capsys, "localize", trained_work, "--queries", scene / "queries_with_intrinsics.txt",
                           "--images", tmp_path, "--out", tmp_path / "p.txt")
    one_line_error(code, err, "none of the 3 query images")
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    first = (scene / "queries.txt").read_text().split()[0]
    shutil.copy(scene / "images" / first, imgs / first)
    code, out, err = run_cli(capsys, "localize", trained_work, "--queries", scene / "queries_with_intrinsics.txt",
                             "--images", imgs, "--out", tmp_path / "p.txt")
    assert code == 0 and "2 of 3 query images are missing" in caplog.text


def _env():
    return {**os.environ, "PYTHONPATH": str(SRC), "OMP_NUM_THREADS": "1"}


def test_closed_stdout_pipe_is_not_an_error(trained_work, scene, tmp_path):
    out = tmp_path / "m.json"
    p = subprocess.Popen([sys.executable, "-m", "pram", "evaluate", str(trained_work / "poses.txt"), "--gt",
                          str(scene / "gt"), "--queries", str(scene / "queries.txt"), "--json", str(out)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=_env())
    p.stdout.close()  # `| head` that has already gone
    err = p.stderr.read().decode()
    assert p.wait(timeout=120) == 141, err
    assert "Traceback" not in err and "internal error" not in err
    assert json.loads(out.read_text())["num_queries"] == 3  # the file is written before printing


def test_sigterm_exits_143_without_a_native_dump(work_copy):
    before = digests(work_copy)
    p = subprocess.Popen([sys.executable, "-m", "pram", "train", str(work_copy), "--max-steps", "100000"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=_env())
    time.sleep(12)  # imports, training data, then resumed training
    assert p.poll() is None
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=60)
    err = err.decode()
    lines = error_lines(err)
    assert p.returncode == 143, err[-2000:]
    assert "pram: terminated" in err and "SIGTERM" not in err and "Traceback" not in err
    assert len(lines) <= 3, lines
    assert not [f for f in work_copy.iterdir() if f.name.endswith(".tmp")], "no temporary file left"
    assert digests(work_copy)["map.h5"] == before["map.h5"]


def test_sigterm_inside_a_weakref_callback_still_ends_the_command():
    """Python ignores an exception raised in a weakref callback or __del__: a SIGTERM whose handler runs
    there (Ray's object references have many) is sent again and ends the command all the same."""
    code = """
import os, signal, sys, time, weakref
from pram import cli
cli.install_signal_handlers()
class A: pass
def callback(_):
    os.kill(os.getpid(), signal.SIGTERM)
    for _ in range(1000):  # bytecode: the handler runs in here, and its Terminated is ignored
        pass
a = A(); r = weakref.ref(a, callback); del a
try:
    time.sleep(20)
except cli.Terminated:
    sys.exit(143)
sys.exit(0)
"""
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=_env(), timeout=120)
    assert r.returncode == 143, r.stderr
    assert time.monotonic() - t0 < 15 and "Exception ignored" not in r.stderr


def test_atomic_outputs_get_the_usual_mode(tmp_path):
    from pram.io_utils import atomic_dir, atomic_path
    with atomic_path(tmp_path / "a.txt") as t:
        t.write_text("x")
    with atomic_dir(tmp_path / "d") as d:
        (d / "f").write_text("y")
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o666 & ~_umask()
    assert (tmp_path / "d").stat().st_mode & 0o777 == 0o777 & ~_umask()


def test_no_3d_points_names_the_images(capsys, tmp_path):
    ds = tiny_dataset(tmp_path / "ds", size=(96, 72))
    for n in ("img000.png", "img001.png"):
        cv2.imwrite(str(ds / "images" / n), np.full((72, 96, 3), 128, np.uint8))  # constant colour
    code, _, err = run_cli(capsys, "map", ds, "--out", tmp_path / "W", "--features", "sift")
    one_line_error(code, err, "fewest keypoints", "img000.png (0)", "img001.png (0)")


# ---------------------------------------------------------------------------------------------
# Reproducible training (issue 16, part 3)


def test_same_seed_and_steps_give_identical_weights(tmp_path, monkeypatch):
    from test_recognition import TINY, fast_config, synthetic_data, tiny_map
    from pram.recognition import samples, train
    torch.set_num_threads(1)
    real_batch = samples.BatchSampler.batch
    weights, best = [], []
    for i, slow_steps in enumerate((0, 10)):
        calls = {"n": 0}

        def batch(self, *a, **k):  # a busy machine: the first steps take 0.3 s each
            calls["n"] += 1
            if calls["n"] <= slow_steps:
                time.sleep(0.3)
            return real_batch(self, *a, **k)
        monkeypatch.setattr(train.BatchSampler, "batch", batch)
        # a clock-driven schedule would be 60 % through a 5 s budget after the slow steps, not 25 %
        cfg = fast_config(max_steps=40, eval_every_steps=10, max_minutes=5 / 60)
        s = train.train_recognizer(tmp_path / f"r{i}", cfg, train.TrainOptions(
            model_overrides=TINY, data=synthetic_data(), landmark_map=tiny_map(), progress=False))
        assert s["steps"] == 40 and s["stopped_by"] == "max_steps" and s["reproducible"]
        weights.append(torch.load(tmp_path / f"r{i}" / "recognizer_last.pt", weights_only=False)["state_dict"])
        best.append(torch.load(tmp_path / f"r{i}" / "recognizer.pt", weights_only=False))
    assert weights[0].keys() == weights[1].keys()
    for k in weights[0]:
        assert torch.equal(weights[0][k], weights[1][k]), k
    assert best[0]["step"] == best[1]["step"]
    assert all(torch.equal(best[0]["state_dict"][k], best[1]["state_dict"][k]) for k in best[0]["state_dict"])


def test_default_training_stops_on_a_plateau(tmp_path):
    from test_recognition import TINY, fast_config, synthetic_data, tiny_map
    from pram.recognition.train import TrainOptions, train_recognizer
    torch.set_num_threads(1)
    cfg = fast_config(max_steps=None, horizon_steps=5000, eval_every_steps=10, plateau_patience=2,
                      plateau_max_cuts=1, max_minutes=2.0)
    s = train_recognizer(tmp_path, cfg, TrainOptions(model_overrides=TINY, data=synthetic_data(),
                                                     landmark_map=tiny_map(), progress=False))
    assert s["stopped_by"] == "plateau" and s["reproducible"] and s["steps"] % 10 == 0 and s["steps"] < 5000
    ck = torch.load(tmp_path / "recognizer_last.pt", weights_only=False)
    assert ck["state"]["lr_cuts"] == 1 and ck["state"]["step"] == s["steps"]


def test_no_plateau_during_the_warmup_and_validations_spread_over_a_long_run(tmp_path):
    """A model that cannot move (learning rate 0) is flat from its first validation: the plateau is only
    counted after the warmup (the first half here), and a 1,000-step run is validated at most 20 times
    (every 50 steps, not the 10 asked for), so the two validations of patience end it at step 600."""
    from test_recognition import TINY, fast_config, synthetic_data, tiny_map
    from pram.recognition.train import TrainOptions, train_recognizer
    torch.set_num_threads(1)
    cfg = fast_config(lr=0.0, max_steps=None, horizon_steps=1000, warmup_fraction=0.5, eval_every_steps=10,
                      plateau_patience=2, plateau_max_cuts=0, max_minutes=5.0)
    s = train_recognizer(tmp_path, cfg, TrainOptions(model_overrides=TINY, data=synthetic_data(),
                                                     landmark_map=tiny_map(), progress=False))
    assert s["stopped_by"] == "plateau" and s["steps"] == 600
    ck = torch.load(tmp_path / "recognizer_last.pt", weights_only=False)
    assert [e["step"] for e in ck["state"]["evals"]] == list(range(50, 601, 50))


def test_baseline_never_rebuilds_a_finished_pram_work(capsys, trained_work, scene):
    before = digests(trained_work)
    code, _, err = run_cli(capsys, "baseline", scene, "--out", trained_work, "--features", "xfeat")
    one_line_error(code, err, "finished map")
    assert digests(trained_work) == before


# ---------------------------------------------------------------------------------------------
# --set on a WORK: on top of its datasets.json for one command; `pram map` saves it


def test_set_takes_effect_on_localize_and_track_and_is_not_saved(capsys, trained_work, scene, tmp_path):
    before = digests(trained_work)
    base = ["--queries", scene / "queries_with_intrinsics.txt", "--images", scene / "images"]
    code, out, err = run_cli(capsys, "localize", trained_work, *base, "--out", tmp_path / "a.txt",
                             "--set", "localizer.min_inliers=1")
    assert code == 0 and re.search(r"localized [1-3] / 3", out), out + err  # the recognizer is a 30-step one
    code, out, err = run_cli(capsys, "localize", trained_work, *base, "--out", tmp_path / "b.txt",
                             "--set", "localizer.min_inliers=100000")
    assert code == 0 and "localized 0 / 3" in out, out + err
    code, out, err = run_cli(capsys, "track", trained_work, "--images", scene / "images", "--list",
                             scene / "queries_with_intrinsics.txt", "--out", tmp_path / "t.txt",
                             "--set", "tracker.passes=2", "--set", "localizer.min_inliers=100000")
    assert code == 0 and "0 poses" in out, out + err
    code, out, err = run_cli(capsys, "track", trained_work, "--images", scene / "images", "--list",
                             scene / "queries_with_intrinsics.txt", "--out", tmp_path / "t.txt",
                             "--set", "tracker.pases=2")
    one_line_error(code, err, "tracker.passes")
    assert digests(trained_work) == before  # datasets.json too: --set is for this command only


def test_set_on_train_and_map_saved_into_the_work(capsys, scene, work_copy, tmp_path):
    code, out, err = run_cli(capsys, "train", work_copy, "--force", "--set", "train.max_steps=3",
                             "--set", "train.eval_every_steps=3", "--set", "recognizer.width=32")
    assert code == 0, err
    assert json.loads((work_copy / "training_summary.json").read_text())["steps"] == 3
    ck = torch.load(work_copy / "recognizer.pt", weights_only=False)
    assert ck["config"]["width"] == 32 and ck["config"]["num_blocks"] == 3  # the cpu preset, one key changed
    assert json.loads((work_copy / "datasets.json").read_text())["config"]["train"]["max_steps"] is None
    work = tmp_path / "W2"
    code, out, err = run_cli(capsys, "map", scene, "--out", work, "--features", "sift", "--landmarks", "3",
                             "--set", "pairs.num_neighbors=4", "--set", "localizer.num_candidates=2")
    assert code == 0, err
    saved = json.loads((work / "datasets.json").read_text())["config"]
    assert saved["pairs"]["num_neighbors"] == 4 and saved["localizer"]["num_candidates"] == 2
    assert saved["landmarks"]["num_landmarks"] == 3
    from pram.work import WorkDir
    assert WorkDir(work).config().localizer.num_candidates == 2  # what localize / track / serve start from
    stats = json.loads((work / "map_stats.json").read_text())
    # the summary names each count as map_stats.json does
    for label, key in (("3D points reconstructed", "points3d_reconstructed"), ("3D points filtered", "points3d_filtered"),
                       ("3D points kept", "points3d_kept"), ("3D points stored", "points3d_stored")):
        line = next(ln for ln in out.splitlines() if ln.strip().startswith(label + " "))
        assert f"{stats[key]:,}" in line, (label, line)


def test_served_maps_keep_the_set_values_on_reload(trained_work):
    from pram.config import PramConfig
    from pram.localization.localizer import Localizer
    from pram.service.maps import MapRegistry
    cfg = PramConfig().updated({"localizer": {"num_candidates": 1}})
    registry = MapRegistry.load([trained_work], loader=lambda w: Localizer.from_work(w, cfg))
    assert registry.get().localizer.cfg.num_candidates == 1
    assert registry.reload(registry.default).localizer.cfg.num_candidates == 1
