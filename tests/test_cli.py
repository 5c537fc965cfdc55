from __future__ import annotations

import subprocess
import sys


from pram.cli import main
from helpers import tiny_dataset


def run_cli(capsys, *argv):
    """Returns (exit code, stdout, the error lines of stderr: progress bars are dropped)."""
    code = main(list(argv))
    out = capsys.readouterr()
    lines = [ln for ln in out.err.replace("\r", "\n").splitlines() if ln.strip() and "it/s" not in ln
             and "img/s" not in ln and "pair/s" not in ln and "?img" not in ln and "?pair" not in ln]
    return code, out.out, "\n".join(lines)


def test_bad_dataset_path_one_line_error(capsys, tmp_path):
    code, out, err = run_cli(capsys, "map", str(tmp_path / "missing"), "--out", str(tmp_path / "W"))
    assert code == 1
    assert err.strip().count("\n") == 0 and "dataset folder not found" in err
    assert "Traceback" not in err


def test_corrupt_image_one_line_error_and_work_kept(capsys, tmp_path):
    ds = tiny_dataset(tmp_path / "ds", size=(96, 72))
    (ds / "images" / "img002.png").write_bytes(b"\x89PNG broken")
    work = tmp_path / "W"
    (work / "sfm").mkdir(parents=True)
    (work / "sfm" / "images.bin").write_bytes(b"earlier model")
    (work / "map.h5").write_bytes(b"earlier map")
    code, out, err = run_cli(capsys, "map", str(ds), "--out", str(work), "--features", "sift", "--force")
    assert code == 1
    assert "cannot read image" in err and "img002.png" in err
    assert err.strip().count("\n") == 0
    assert (work / "sfm" / "images.bin").read_bytes() == b"earlier model"
    assert (work / "map.h5").read_bytes() == b"earlier map"


def test_failed_reconstruction_keeps_earlier_model(capsys, tmp_path):
    # random-noise images give no verified matches: the run fails in reconstruction, after features
    ds = tiny_dataset(tmp_path / "ds", size=(96, 72))
    work = tmp_path / "W"
    (work / "sfm").mkdir(parents=True)
    (work / "sfm" / "images.bin").write_bytes(b"earlier model")
    code, out, err = run_cli(capsys, "map", str(ds), "--out", str(work), "--features", "sift")
    assert code == 1
    assert err.startswith("pram: error:")
    assert (work / "sfm" / "images.bin").read_bytes() == b"earlier model"
    assert not any(p.name.startswith(".sfm") for p in work.iterdir()), "no temporary folder left behind"


def test_landmarks_argument_checked(capsys, tmp_path):
    ds = tiny_dataset(tmp_path / "ds")
    code, out, err = run_cli(capsys, "map", str(ds), "--out", str(tmp_path / "W"), "--landmarks", "many")
    assert code == 1 and "--landmarks" in err


def test_console_entry_point_help():
    r = subprocess.run([sys.executable, "-m", "pram", "--help"], capture_output=True, text=True)
    assert r.returncode == 0
    for cmd in ("map", "train", "localize", "evaluate", "run", "baseline", "demo", "data"):
        assert cmd in r.stdout


def test_evaluate_missing_pose_file(capsys, tmp_path):
    ds = tiny_dataset(tmp_path / "ds")
    code, out, err = run_cli(capsys, "evaluate", str(tmp_path / "none.txt"), "--gt", str(ds / "gt"),
                             "--queries", str(ds / "queries.txt"))
    assert code == 1 and "pose file not found" in err
