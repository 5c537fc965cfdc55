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


# ---------------------------------------------------------------------------------------------
# --set SECTION.KEY=VALUE


def test_set_values_are_parsed_to_their_field_types():
    from pram.config import PramConfig, parse_overrides
    over = parse_overrides([
        "localizer.num_candidates=5", "localizer.match_min_score=none", "train.lr=1e-3", "landmarks.prune=false",
        "features.name=sift", "landmarks.num_landmarks=auto", "localizer.refine_radius_px=60,30",
        "evaluation.thresholds=0.05,5;0.25,2", "localizer.ransac.seed=7", 'matcher.name="nn"',
        "baseline.ransac={\"threshold_px\": 8}", "train.max_steps=3"])
    assert over["localizer"] == {"num_candidates": 5, "match_min_score": None, "refine_radius_px": (60.0, 30.0),
                                 "ransac": {"seed": 7}}
    assert over["train"] == {"lr": 0.001, "max_steps": 3} and over["landmarks"] == {"prune": False,
                                                                                    "num_landmarks": "auto"}
    assert over["evaluation"]["thresholds"] == ((0.05, 5.0), (0.25, 2.0))
    assert over["matcher"] == {"name": "nn"} and over["features"] == {"name": "sift"}
    # JSON says the same as the plain syntax
    assert parse_overrides(["evaluation.thresholds=[[0.05, 5], [0.25, 2]]"]) == {
        "evaluation": {"thresholds": ((0.05, 5.0), (0.25, 2.0))}}
    assert parse_overrides(["landmarks.num_landmarks=16"]) == {"landmarks": {"num_landmarks": 16}}
    # applied: a nested section is merged key by key, the rest keeps its values
    cfg = PramConfig().updated(over)
    assert cfg.localizer.ransac.seed == 7 and cfg.localizer.ransac.threshold_px == 12.0
    assert cfg.baseline.ransac.threshold_px == 8.0 and cfg.baseline.ransac.max_iterations == 10000
    assert cfg.localizer.num_candidates == 5 and cfg.localizer.min_inliers == 64
    assert cfg.evaluation.thresholds == ((0.05, 5.0), (0.25, 2.0))


def _one_line(code, err, *words):
    assert code == 1, err
    assert err.startswith("pram: error:") and err.count("\n") == 0, err
    for w in words:
        assert w in err, err


def test_set_unknown_key_or_section_names_the_closest(capsys, tmp_path):
    # checked before any work: the WORK does not even exist
    loc = ["localize", str(tmp_path / "W"), "--queries", "q.txt", "--images", str(tmp_path), "--out",
           str(tmp_path / "p.txt")]
    code, _, err = run_cli(capsys, *loc, "--set", "localizer.num_candidate=1")
    _one_line(code, err, "unknown configuration key 'localizer.num_candidate'", "localizer.num_candidates")
    code, _, err = run_cli(capsys, *loc, "--set", "locaizer.min_inliers=3")
    _one_line(code, err, "unknown configuration section 'locaizer'", "localizer.min_inliers")
    code, _, err = run_cli(capsys, *loc, "--set", "num_candidates=3")
    _one_line(code, err, "SECTION.KEY=VALUE", "localizer.num_candidates")
    code, _, err = run_cli(capsys, *loc, "--set", "localizer.ransac.sed=3")
    _one_line(code, err, "localizer.ransac.seed")
    code, _, err = run_cli(capsys, *loc, "--set", "train.lr=0.1")
    _one_line(code, err, "pram localize does not use the train section", "localizer")
    code, _, err = run_cli(capsys, "train", str(tmp_path / "W"), "--set", "recognizer.num_classes=3")
    _one_line(code, err, "filled at training time")
    assert not (tmp_path / "p.txt").exists()


def test_set_malformed_value_names_key_and_type(capsys, tmp_path):
    ds = tiny_dataset(tmp_path / "ds")
    ev = ["evaluate", str(tmp_path / "p.txt"), "--gt", str(ds / "gt"), "--queries", str(ds / "queries.txt")]
    for item, words in [("localizer.num_candidates=abc", ("localizer.num_candidates", "a whole number", "'abc'")),
                        ("evaluation.thresholds=0.05", ("evaluation.thresholds", "0.05,5;0.25,2")),
                        ("evaluation.thresholds=[[0.05, 5]", ("evaluation.thresholds", "not valid JSON")),
                        ("evaluation.recognition_radius_px=five", ("evaluation.recognition_radius_px", "a number")),
                        ("evaluation.recognition_radius_px=nan", ("a number", "not finite"))]:
        code, _, err = run_cli(capsys, *ev, "--set", item)
        _one_line(code, err, *words)
    code, _, err = run_cli(capsys, "map", str(ds), "--out", str(tmp_path / "W"), "--set", "landmarks.prune=maybe")
    _one_line(code, err, "landmarks.prune takes true or false")
    code, _, err = run_cli(capsys, "map", str(ds), "--out", str(tmp_path / "W"),
                           "--set", "features.max_keypoints=none")
    _one_line(code, err, "features.max_keypoints takes a whole number")
    assert not (tmp_path / "W").exists()


def test_set_and_the_named_options(capsys, tmp_path):
    from pram.cli import _config, build_parser
    ds = tiny_dataset(tmp_path / "ds")
    args = build_parser().parse_args(["map", "DS", "--out", "W", "--landmarks", "3", "--descriptors", "int8",
                                      "--set", "landmarks.num_landmarks=3", "--set", "localizer.ransac.seed=5",
                                      "--set", "landmarks.prune_radius_px=7.5"])
    cfg = _config(args)
    assert cfg.landmarks.num_landmarks == 3 and cfg.landmarks.descriptor_encoding == "int8"
    assert cfg.landmarks.prune_radius_px == 7.5 and cfg.localizer.ransac.seed == 5
    code, _, err = run_cli(capsys, "map", str(ds), "--out", str(tmp_path / "W"), "--features", "sift",
                           "--set", "features.name=xfeat")
    _one_line(code, err, "--features sift and --set features.name=xfeat disagree")
    code, _, err = run_cli(capsys, "train", str(tmp_path / "W"), "--max-steps", "5", "--set", "train.max_steps=6")
    _one_line(code, err, "--max-steps 5 and --set train.max_steps=6 disagree")


def test_evaluate_set_thresholds_takes_effect(capsys, tmp_path):
    import json
    from pram.datasets.layout import load_dataset
    from pram.posefile import write_poses
    ds = tiny_dataset(tmp_path / "ds")
    d = load_dataset(ds)
    write_poses(tmp_path / "p.txt", {q: d.poses[q] for q in d.queries})
    code, out, err = run_cli(capsys, "evaluate", str(tmp_path / "p.txt"), "--gt", str(ds / "gt"), "--queries",
                             str(ds / "queries.txt"), "--json", str(tmp_path / "m.json"),
                             "--set", "evaluation.thresholds=0.05,5;0.25,2")
    assert code == 0, err
    m = json.loads((tmp_path / "m.json").read_text())
    assert m["recall"] == {"0.05m_5deg": 1.0, "0.25m_2deg": 1.0}
    assert "recall 0.05m_5deg" in out and "0.01m_1deg" not in out


def test_serve_set_reaches_the_service_config_and_the_map_loader(capsys, tmp_path):
    from pram.cli import build_parser, serve_settings
    parse = build_parser().parse_args
    cfg, loader = serve_settings(parse(["serve", str(tmp_path), "--port", "8123", "--set", "serve.graceful_timeout_s=5",
                                        "--set", "serve.port=8123"]))
    assert cfg.port == 8123 and cfg.graceful_timeout_s == 5.0 and cfg.queue_size == 8
    assert loader is None  # no localizer key set: each WORK is loaded with its own configuration
    _, loader = serve_settings(parse(["serve", str(tmp_path), "--set", "localizer.num_candidates=2"]))
    assert callable(loader)
    code, _, err = run_cli(capsys, "serve", str(tmp_path), "--queue", "3", "--set", "serve.queue_size=4")
    _one_line(code, err, "--queue 3 and --set serve.queue_size=4 disagree")
    code, _, err = run_cli(capsys, "serve", str(tmp_path), "--set", "serve.port=http")
    _one_line(code, err, "serve.port takes a whole number")
