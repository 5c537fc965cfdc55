"""benchmarks/compare.py, ablation.py, labelling.py, misses.py, latency.py, descriptors.py and
mapping_options.py end to end on a tiny generated scene; union.py on two of them; sfm_mappers.py on a
small building; cost_model.py on synthetic scale.json files."""
from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _script(name: str):
    spec = importlib.util.spec_from_file_location(f"bench_{name}", ROOT / "benchmarks" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory):
    from pram.demo.scene import generate_scene
    return generate_scene(tmp_path_factory.mktemp("bench") / "scene", seed=3, num_mapping=24, num_queries=3,
                          width=320, height=240)


def test_compare_runs_both_methods_and_writes_the_table(tiny_scene, tmp_path, monkeypatch):
    compare = _script("compare")
    out = tmp_path / "bench.md"
    monkeypatch.setattr(sys, "argv", ["compare.py", str(tiny_scene), "--work", str(tmp_path / "w"),
                                      "--max-minutes", "0.05", "--features", "sift", "--out", str(out)])
    compare.main()
    text = out.read_text()
    assert "| scene | PRAM |" in text and "| scene | HM |" in text
    assert (tmp_path / "bench_chart.png").stat().st_size > 1000
    pair = json.loads((tmp_path / "w" / "scene" / "compare.json").read_text())
    assert pair["pram"]["method"] == "pram" and pair["hierarchical"]["method"] == "hierarchical"
    assert pair["pram"]["num_queries"] == pair["hierarchical"]["num_queries"] == 3
    # the PRAM/HM map ratio in the table is the one of the two METRICS dicts
    ratio = 100 * pair["pram"]["map_bytes"] / pair["hierarchical"]["map_bytes"]
    assert f"{ratio:.1f} %" in text
    # --reuse: both methods localize again, the map and the recognizer are not rebuilt
    work = tmp_path / "w" / "scene"
    built = {f: (work / f).stat().st_mtime_ns for f in ("map.h5", "recognizer.pt")}
    monkeypatch.setattr(sys, "argv", ["compare.py", str(tiny_scene), "--work", str(tmp_path / "w"),
                                      "--features", "sift", "--reuse"])
    compare.main()
    again = json.loads((work / "compare.json").read_text())
    assert {f: (work / f).stat().st_mtime_ns for f in built} == built
    assert again["pram"]["reused_map_and_recognizer"] and again["pram"]["map_bytes"] == pair["pram"]["map_bytes"]
    assert again["pram"]["num_queries"] == again["hierarchical"]["num_queries"] == 3
    assert again["pram"]["training"]["steps"] == pair["pram"]["training"]["steps"]
    # --query-blocks: both methods over every frame of the query blocks, on the same map
    monkeypatch.setattr(sys, "argv", ["compare.py", str(tiny_scene), "--work", str(tmp_path / "w"),
                                      "--features", "sift", "--reuse", "--query-blocks", "10"])
    compare.main()
    qb = json.loads((work / "compare.json").read_text())["query_blocks"]
    assert qb["num_frames"] == qb["pram"]["num_queries"] == qb["hierarchical"]["num_queries"] == 3
    assert (work / "poses_query_blocks_hierarchical.txt").is_file()
    assert {f: (work / f).stat().st_mtime_ns for f in built} == built


def test_ablation_rows_reuse_or_retrain_as_their_switch_needs(tiny_scene, tmp_path, monkeypatch):
    ablation = _script("ablation")
    # SIFT keeps it quick; the other feature rows are left out of a unit test
    rows = [r for r in ablation.rows_to_run(128, "sift") if r[0] != "features"]
    monkeypatch.setattr(ablation, "rows_to_run", lambda dim, features: rows)
    out = tmp_path / "abl.md"
    work = tmp_path / "w"
    monkeypatch.setattr(sys, "argv", ["ablation.py", str(tiny_scene), "--work", str(work), "--max-minutes", "0.05",
                                      "--features", "sift", "--out", str(out)])
    ablation.main()
    table = [ln for ln in out.read_text().splitlines() if ln.startswith("| ") and "switch" not in ln]
    assert len(table) == len(rows)
    from pram.mapfile import load_map
    base = load_map(work / "default" / "map.h5")
    kmeans = load_map(work / "01-clustering" / "map.h5")
    unpruned = load_map(work / "04-pruning" / "map.h5")
    no_desc = load_map(work / "08-descriptors" / "map.h5")
    # other clustering -> other landmarks -> its own recognizer; pruning / descriptors keep the landmarks
    assert kmeans.recognizer_key != base.recognizer_key
    assert unpruned.recognizer_key == base.recognizer_key == no_desc.recognizer_key
    # every map stores the pruned points for the refinement; pruning decides which form the VRFs
    assert unpruned.num_points == base.num_points
    assert int(unpruned.point_in_vrf.sum()) > int(base.point_in_vrf.sum()) and no_desc.descriptor_dim == 0
    assert json.loads((work / "row_01.json").read_text())["training_s"] > 0
    assert json.loads((work / "row_04.json").read_text())["training_s"] == 0
    # SIFT + NN cannot match coordinates alone: that row says so instead of stopping the table
    assert "not possible" in table[8] and "learned matcher" in table[8]


@pytest.fixture(scope="module")
def tiny_work(tiny_scene, tmp_path_factory):
    """A tiny `pram run` (SIFT, seconds of training), read by the benchmarks below."""
    from pram.config import PramConfig
    from pram.pipeline import run_pram
    work = tmp_path_factory.mktemp("tiny_run") / "w"
    run_pram([tiny_scene], work, PramConfig().updated({"features": {"name": "sift"}}), max_minutes=0.05)
    return work


def _evaluated_precision(work, queries) -> float:
    """precision@1 as the evaluation computes it (recognition_precision per query, pooled)."""
    from pram.config import PramConfig
    from pram.localization.localizer import Localizer
    from pram.recognition.labels import labelled_points
    from pram.recognition.precision import aggregate_precision, recognition_precision
    from pram.work import WorkDir
    loc, ev, pts = Localizer.from_work(work), PramConfig().evaluation, labelled_points(WorkDir.of(work))
    res = [recognition_precision(loc.recognizer, pts, q["features"], q["K"], q["pose"].R, q["pose"].t,
                                 radius_px=ev.recognition_radius_px,
                                 visibility_neighbors=ev.recognition_visibility_neighbors,
                                 max_tokens=loc.cfg.recognition_max_keypoints) for q in queries]
    return aggregate_precision(res)["precision_at_1"]


def test_labelling_checks_the_precision_labels_on_a_tiny_run(tiny_scene, tiny_work):
    from pram.work import WorkDir
    labelling = _script("labelling")
    work = WorkDir(tiny_work)
    agree = labelling.agreement(work, [0, 10], 3.0)
    assert set(agree) == {0, 10} and all(0 < r["agreement"] <= 1 for r in agree.values())
    d = labelling.query_consistency(work, [tiny_scene], min_score=0.0)
    assert len(d["query"]) == len(d["reference"]) > 0
    # rendered images with exact poses: both sides reproject within a few pixels
    assert np.median(d["reference"]) < 1.5 and np.median(d["query"]) < 1.5
    queries = labelling.matched_labels(work, [tiny_scene])
    assert len(queries) == 3 and any((q["truth"] > 0).any() for q in queries)
    rows = labelling.rule_agreement(work, queries, [0, 10], [1.0, 5.0])
    assert [(r["neighbors"], r["radius"]) for r in rows] == [(0, 1.0), (0, 5.0), (10, 1.0), (10, 5.0)]
    assert all(0 <= r["agreement"] <= 1 and 0 <= r["zero_share"] <= 1 for r in rows)
    # a wider radius labels more keypoints; with exact GT poses a tight one agrees better
    assert rows[1]["zero_share"] <= rows[0]["zero_share"]
    assert rows[0]["agreement"] > rows[1]["agreement"]
    a = labelling.recognizer_agreement(work, queries)
    assert a["keypoints"] == sum(len(q["truth"]) for q in queries)
    assert all(0 <= a[k] <= 1 for k in ("vs_rule", "vs_matched", "rules_agree_share", "where_rules_agree"))
    # the precision@1 against the projection rule is the one the evaluation reports
    assert abs(a["vs_rule"] - _evaluated_precision(work, queries)) < 1e-9

    # benchmarks/misses.py on the same run: every query gets a cause or none, consistent with its error
    misses = _script("misses")
    result = misses.analyse(work, [str(tiny_scene)])
    assert result["queries"] == 3 and len(result["rows"]) == 3
    for r in result["rows"]:
        assert r["cause"] in (None, *misses.CAUSES)
        assert (r["cause"] is None) == misses.within(r["error"])
        assert len(r["candidate_matches"]) == len(r["candidates"])
        assert all(0 <= c["correct"] <= c["matches"] for c in r["candidate_matches"])
    assert sum(len(v) for v in result["causes"].values()) == sum(r["cause"] is not None for r in result["rows"])
    assert "| cause | misses | queries |" in misses.table(result)

def test_misses_counts_the_localizers_own_landmark_matches():
    """misses.correct_matches makes a candidate's landmark-wise matches by the Localizer's own matching:
    for every candidate Algorithm 1 tried they are as many as it made (widened to the co-visible
    keypoints too), and on exact synthetic geometry the verified landmark's are nearly all correct."""
    from test_localization import CAM, make_localizer, one_hot_probs, query_pose, synthetic_map, synthetic_query
    misses = _script("misses")
    m = synthetic_map()
    R, t = query_pose()
    feats, labels = synthetic_query(m, R, t)
    for cfg in ({}, {"match_covisible_keypoints": True}, {"min_inliers": 1000, "min_candidate_keypoints": 8}):
        loc = make_localizer(m, feats, one_hot_probs(labels, m.num_landmarks), **cfg)
        res = loc.localize_features(feats, CAM)
        assert res.attempts
        for a in res.attempts:
            n, ok = misses.correct_matches(loc, res, a.label, R, t, CAM, 10.0)
            assert n == a.num_matches and 0 <= ok <= n, (cfg, a)
        if res.success:
            n, ok = misses.correct_matches(loc, res, res.landmark, R, t, CAM, 10.0)
            assert ok >= 0.9 * n and n >= res.initial_inliers


def test_latency_times_every_stage_against_the_floor(tiny_scene, tiny_work, tmp_path):
    latency = _script("latency")
    out, js = tmp_path / "lat.md", tmp_path / "lat.json"
    latency.main([str(tiny_work), str(tiny_scene), "--max-queries", "2", "--threads", "1", "--out", str(out),
                  "--json", str(js), "--variant", "one-pass:localizer.refine_passes=1;localizer.match_nn_first=true"])
    r, v = json.loads(js.read_text())
    assert r["variant"] == "as built" and r["sets"] == [] and v["variant"] == "one-pass"
    assert v["sets"] == ["localizer.refine_passes=1", "localizer.match_nn_first=true"]
    assert set(v["refine_passes_histogram"]) <= {"0", "1"}  # one pass at most (0: not refined)
    assert v["p90_total_ms"] >= v["median_ms"]["total"] > 0
    assert 0.0 <= r["recognition_precision_at_1"] <= 1.0 and 0.0 <= v["recognition_precision_at_1"] <= 1.0
    support = v["first_pose_support"]
    assert support["right"]["queries"] + support["wrong"]["queries"] == v["localized"]
    assert r["queries"] == 2 and len(r["per_query"]) == 2  # the warm-up query is not counted
    assert r["torch_threads"] == 1 and r["peak_rss_mb"] >= r["rss_after_load_mb"] > 0
    med = r["median_ms"]
    assert med["floor"] > 0 and med["decode"] > 0 and med["features"] > 0
    for q in r["per_query"]:  # the stages are parts of the total, extraction included
        parts = sum(q[k] for k in ("features", "recognition", "ranking", "matching", "pose", "refinement"))
        assert parts <= q["total"] + 1e-6 and q["features"] > 0
    assert abs(r["ratio_total_floor"] - med["total"] / med["floor"]) < 1e-9
    text = out.read_text()
    assert "Latency per stage" in text and "| scene | " in text and "python benchmarks/latency.py" in text
    assert "The verified pose's support" in text
    row = [ln for ln in text.splitlines() if ln.startswith("| scene") and "| as built |" in ln][0]
    assert f"{r['ratio_total_floor']:.2f}x" in row
    vrow = [ln for ln in text.splitlines() if "| one-pass |" in ln][0]
    assert f"{v['ratio_total_floor']:.2f}x" in vrow and ("NN " in vrow) == (v["localized"] > 0)
    with pytest.raises(SystemExit):
        latency.main([str(tiny_work)])  # not a pair
    for bad in ("no-colon", "x:localizer.no_such_key=1", "x:"):
        with pytest.raises(SystemExit, match="--variant"):
            latency.main([str(tiny_work), str(tiny_scene), "--variant", bad])


def test_landmark_stage_times_each_step_without_touching_the_work(tiny_work, tmp_path, capsys):
    stage = _script("landmark_stage")
    before = {p.name: p.stat().st_mtime_ns for p in tiny_work.iterdir()}
    js = tmp_path / "stage.json"
    stage.main([str(tiny_work), "--repeat", "2", "--json", str(js)])
    (row,) = json.loads(js.read_text())["rows"]
    assert row["repeat"] == 2 and row["seconds"] > 0
    (scene,) = row["scenes"].values()
    assert scene["images"] == 24 and scene["landmarks"] >= 1 and scene["points3d_filtered"] > 0
    assert set(scene["seconds"]) == set(stage.STEPS) and set(row["map_seconds"]) == set(stage.MAP_STEPS)
    assert sum(scene["seconds"].values()) + sum(row["map_seconds"].values()) <= row["seconds"]
    out = capsys.readouterr().out
    assert "| pruning |" in out.splitlines()[1]  # the header, after the date and machine line
    assert f"| {row['seconds']:.2f} |" in out
    assert row["peak_rss_mb"] > 0 and f"| {row['peak_rss_mb']:.0f} |" in out
    assert {p.name: p.stat().st_mtime_ns for p in tiny_work.iterdir()} == before
    assert 1 <= scene["landmark_points_min"] <= scene["landmark_points_median"]
    assert (scene["landmarks_under_64_points"] > 0) == (scene["landmark_points_min"] < 64)
    assert 0 <= scene["points3d_distance_outliers"] < scene["points3d_filtered"]
    # a landmark setting changed for the rebuild: the paper's filter alone keeps at least as many points
    stage.main([str(tiny_work), "--set", "landmarks.filter_max_distance_factor=0", "--json", str(js)])
    (paper,) = json.loads(js.read_text())["rows"][0]["scenes"].values()
    assert paper["points3d_distance_outliers"] == 0
    assert paper["points3d_filtered"] == scene["points3d_filtered"] + scene["points3d_distance_outliers"]
    for bad in (["--set", "localizer.num_candidates=3"], ["--set", "landmarks.no_such=1"]):
        with pytest.raises(SystemExit, match="--set"):
            stage.main([str(tiny_work), *bad])
    with pytest.raises(SystemExit, match="not a finished WORK"):
        stage.main([str(tmp_path)])


def test_descriptor_encodings_share_the_recognizer_and_shrink_the_map(tiny_scene, tiny_work, tmp_path):
    descriptors = _script("descriptors")
    out, js = tmp_path / "desc.md", tmp_path / "desc.json"
    descriptors.main([str(tiny_work), str(tiny_scene), "--maps", str(tmp_path / "maps"), "--out", str(out),
                      "--json", str(js), "--seeds", "0", "1"])
    r = json.loads(js.read_text())
    assert set(r) == {"float16", "int8", "pq"}
    for v in r.values():  # recalls are the means over the seeds
        per_seed = v["metrics"]["recall_per_seed"]
        assert set(per_seed) == {"0", "1"}
        assert v["metrics"]["recall"]["0.25m_2deg"] == sum(x["0.25m_2deg"] for x in per_seed.values()) / 2
    assert len({v["map"]["landmarks_id"] for v in r.values()}) == 1  # one recognizer for all
    assert len({v["map"]["map_id"] for v in r.values()}) == 3
    b = {k: v["map"]["descriptor_bytes"] for k, v in r.items()}
    assert b["pq"] < b["int8"] < b["float16"] and r["int8"]["map"]["map_bytes"] < r["float16"]["map"]["map_bytes"]
    # the map rebuilt with the WORK's own encoding is the WORK's map (same landmarks, same stored form)
    from pram.mapfile import load_map
    own = load_map(tiny_work / "map.h5")
    assert load_map(tmp_path / "maps" / own.descriptor_encoding / "map.h5").map_id == own.map_id
    assert all(v["metrics"]["num_queries"] == 3 for v in r.values())
    rows = [ln for ln in out.read_text().splitlines() if ln.startswith(("| float16", "| int8", "| pq"))]
    assert len(rows) == 3


def test_gt_consistency_keeps_an_exact_gt_and_flags_inflated_rotations(tiny_scene, tiny_work, tmp_path):
    import pycolmap
    from scipy.spatial.transform import Rotation
    gt_consistency = _script("gt_consistency")
    rows = gt_consistency.rows_for(tiny_work, tiny_scene)
    by_label = {r[1]: r for r in rows}
    _, _, reproj, disc, ratio, _ = by_label["BA from the GT poses"]
    assert disc < 0.5 and abs(ratio - 1) < 0.02 and reproj < 2.0  # the demo scene's GT is exact

    # The same scene with every GT rotation turned 25 % further from the first camera's: the tracks
    # (from the images) now disagree with the "GT", and the model's relative rotations show it.
    bad = tmp_path / "inflated"
    (bad / "gt").mkdir(parents=True)
    rec = pycolmap.Reconstruction(str(tiny_scene / "gt"))
    ids = sorted(rec.images)
    R0 = rec.images[ids[0]].cam_from_world().rotation.matrix()
    for image_id in ids:
        image = rec.images[image_id]
        pose = image.cam_from_world()
        rel = Rotation.from_matrix(pose.rotation.matrix() @ R0.T).as_rotvec()
        R = Rotation.from_rotvec(1.25 * rel).as_matrix() @ R0
        rec.frames[image.frame_id].rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(R), pose.translation)
    rec.write_text(str(bad / "gt"))
    stats = gt_consistency.relative_rotation_stats(
        pycolmap.Reconstruction(str(gt_consistency.model_dir(tiny_work))),
        gt_consistency.load_gt_poses(bad / "gt"), min_angle=1.0)
    assert stats["angle_ratio"] < 0.9


def test_update_benchmark_splits_maps_updates_and_compares(tiny_scene, tmp_path, monkeypatch, capsys):
    """benchmarks/update.py: a dataset cut in two, the first half mapped and updated with the second
    (--into), against the fresh map of the whole; recall of each half and the time share."""
    bench = _script("update")
    names = (tiny_scene / "mapping.txt").read_text().split()
    first, rest = bench.split_dataset(tiny_scene, names[12], tmp_path / "parts", "nearest")
    assert (first / "mapping.txt").read_text().split() == names[:12]
    assert (rest / "mapping.txt").read_text().split() == names[12:]
    out = tmp_path / "update.md"
    monkeypatch.setattr(sys, "argv", [
        "update.py", "run", str(first), str(rest), "--into", "--fresh", str(tiny_scene), "--work",
        str(tmp_path / "w"), "--max-steps", "5", "--json", str(tmp_path / "u.json"), "--out", str(out),
        "--set", "features.name=sift", "--set", "landmarks.num_landmarks=4", "--set", "train.num_augmented=0",
        "--set", "train.num_validation_views=4", "--set", "localizer.min_inliers=20"])
    bench.main()
    r = json.loads((tmp_path / "u.json").read_text())
    assert r["update"]["fine_tuned"] and r["update"]["steps"] == 5
    assert set(r["recall"]) == {"first, base", "first, updated", "second, updated", "first, fresh", "second, fresh"}
    assert "| first, updated" in out.read_text() and r["update_share_of_fresh_time"] > 0


def _part(src: Path, dst: Path, mapping: list[str]) -> Path:
    """A posed dataset of src's images `mapping` (images and gt/ linked, no queries)."""
    dst.mkdir(parents=True)
    (dst / "images").symlink_to((src / "images").resolve())
    (dst / "gt").symlink_to((src / "gt").resolve())
    (dst / "mapping.txt").write_text("".join(f"{n}\n" for n in mapping))
    return dst


def test_update_benchmark_registers_images_without_poses(tmp_path, monkeypatch, capsys):
    """benchmarks/update.py register: every other view of a room walked with 48 views mapped, the views
    between them on half of the walk added without their poses; the registered poses against the truth."""
    from pram.demo.scene import generate_scene
    bench = _script("update")
    room = generate_scene(tmp_path / "room", seed=3, num_mapping=48, num_queries=1, width=320, height=240)
    names = (room / "mapping.txt").read_text().split()
    first = _part(room, tmp_path / "even", names[0::2])
    second = _part(room, tmp_path / "odd", names[1:24:2])
    out = tmp_path / "register.md"
    monkeypatch.setattr(sys, "argv", [
        "update.py", "register", str(first), str(second), "--work", str(tmp_path / "w"), "--json",
        str(tmp_path / "r.json"), "--out", str(out), "--set", "features.name=sift",
        "--set", "landmarks.num_landmarks=4"])
    bench.main()
    r = json.loads((tmp_path / "r.json").read_text())
    assert r["images"] == 12 and r["registered"] >= 8 and len(r["not_registered"]) == 12 - r["registered"]
    assert r["translation_m"]["median"] < 0.05 and r["rotation_deg"]["median"] < 2.0
    assert r["within"]["0.05m_5deg"] >= 0.6 and r["update_timings_s"]["registration"] > 0
    assert not (tmp_path / "w" / "odd-unposed" / "gt").exists()
    assert "without poses" in out.read_text() and "| 12 |" in out.read_text()


def test_mapping_options_maps_each_variant_from_an_empty_work_and_resumes(tiny_scene, tmp_path, capsys):
    opts = _script("mapping_options")
    out, js = tmp_path / "runs", tmp_path / "res" / "options.json"
    argv = [str(tiny_scene), "--out", str(out), "--json", str(js), "--set", "features.name=sift",
            "--mapping-images", "12", "--queries", "2", "--variant", "matcher.mapping=guided pairs.rule=overlap"]
    opts.main(argv)
    record = json.loads(js.read_text())
    assert record["mapping_images"] == 12 and "cores" in record["machine"]
    default, both = record["variants"]
    assert default["variant"] == "default" and both["overrides"] == ["matcher.mapping=guided", "pairs.rule=overlap"]
    assert (default["matcher"], default["pair_rule"]) == ("nn", "nearest")
    assert (both["matcher"], both["pair_rule"]) == ("guided", "overlap")
    for r in (default, both):
        assert r["images"] == 12 and r["pairs"] > 0 and r["points3d_reconstructed"] >= r["points3d_kept"] > 0
        assert 0 < r["matches_verified"] <= r["matches"] and r["mean_track_length"] >= 2
        assert set(r["map_seconds_per_stage"]) == {"features", "pairs", "matching", "reconstruction", "landmarks"}
        assert sum(r["map_seconds_per_stage"].values()) <= r["map_seconds"] + 1e-6
        assert r["seconds_per_mapping_image"] == pytest.approx(r["map_seconds"] / 12) and r["peak_rss_mb"]["map"] > 50
        assert "recall" not in r
        summary = json.loads((out / opts.folder_name(r["overrides"]) / "work" / "map_summary.json").read_text())
        assert summary["map_stats"]["points3d_kept"] == r["points3d_kept"]
    subset = out / "dataset" / tiny_scene.name
    assert len((subset / "mapping.txt").read_text().split()) == 12 and (subset / "images").is_dir()
    printed = capsys.readouterr().out
    assert "| variant |" in printed and "\n| default | " in printed and "| matcher.mapping=guided pairs.rule=overlap |" in printed
    assert "| default |" in js.with_suffix(".md").read_text()
    # again: the rows are kept, nothing is mapped again
    rows = {p: p.stat().st_mtime_ns for p in out.glob("*/row.json")}
    assert len(rows) == 2
    opts.main(argv)
    assert {p: p.stat().st_mtime_ns for p in out.glob("*/row.json")} == rows
    assert json.loads(js.read_text())["variants"] == record["variants"]

    # the recall columns, from a work of this run with a training summary and METRICS beside it
    work = out / "default" / "work"
    (work / "training_summary.json").write_text(json.dumps({"steps": 7, "train_minutes": 0.1}))
    metrics = {"recall": {"0.01m_1deg": 0.0, "0.02m_2deg": 0.5, "0.05m_5deg": 0.5, "0.25m_2deg": 1.0}, "num_queries": 2, "median_translation_m": 0.01,
               "median_rotation_deg": 0.2, "timing_ms": {"total": 90.0}, "recognition_precision_at_1": 0.8}
    done = {"map": {"peak_rss_mb": 500.0}, "train": {"peak_rss_mb": 600.0},
            "localize": {"metrics": metrics, "peak_rss_mb": 400.0}}
    row = opts.variant_row([], work, done)
    assert row["train_steps"] == 7 and row["recall"] == metrics["recall"] and row["ms_per_query"] == 90.0
    assert row["peak_rss_mb"] == {"map": 500.0, "train": 600.0, "localize": 400.0}
    md = opts.table([row, both])
    assert "| 7 | 0.80 | 0.00 | 0.50 | 0.50 | 1.00 | 90 |" in md
    assert md.splitlines()[-1].endswith(" - | - | - | - | - | - | - |")


@pytest.mark.parametrize("argv, message", [
    (["--variant", "matcher.maping=guided"], "unknown configuration key 'matcher.maping'"),
    (["--set", "pairs.rule=all"], "default: pairs.rule must be one of nearest, overlap, not 'all'"),
    (["--variant", "matcher.mapping=guided matcher.guided_ratio=2"], "matcher.guided_ratio must be in (0, 1]"),
    (["--variant", "pairs.rule=overlap", "--variant", "pairs.rule=overlap"], "a variant is given twice"),
    (["--variant", ""], "--variant names no override"),
    (["--recall-steps", "0"], "--recall-steps must be >= 1"),
    (["--queries", "3"], "--queries goes with --mapping-images"),
    (["OUT=FILE"], "is a file"),
])
def test_mapping_options_bad_input_is_one_line_before_any_work(tiny_scene, tmp_path, argv, message):
    opts = _script("mapping_options")
    (tmp_path / "file").write_text("")
    out = tmp_path / ("file" if "OUT=FILE" in argv else "runs")
    argv = [str(tiny_scene), *[a for a in argv if a != "OUT=FILE"], "--out", str(out), "--json", str(tmp_path / "r.json")]
    with pytest.raises(SystemExit) as e:
        opts.main(argv)
    text = str(e.value.code)
    assert text.startswith("mapping_options.py: error: ") and message in text and "\n" not in text
    assert not (tmp_path / "runs").exists()


def test_sfm_mappers_share_the_matches_align_each_model_and_resume(tmp_path, capsys):
    """Both mappers on a small building without its poses: the second starts from the first's features and
    matches (its matching finds every pair done), each model is aligned to the building's exact poses, and
    the same command again keeps both rows."""
    sm = _script("sfm_mappers")
    out, js = tmp_path / "runs", tmp_path / "res" / "mappers.json"
    argv = ["--images", "40", "--out", str(out), "--json", str(js), "--width", "320", "--height", "240"]
    sm.main(argv)
    record = json.loads(js.read_text())
    inc, glo = record["mappers"]
    assert (inc["mapper"], inc["cold"], glo["mapper"], glo["cold"]) == ("incremental", True, "global", False)
    assert inc["pairs"] == glo["pairs"] > 0
    assert glo["seconds"]["matching"] < 0.5 * inc["seconds"]["matching"]
    for r in (inc, glo):
        assert r["images"] == 40 and 3 <= r["images_registered"] <= 40 and r["points3d"] > 0
        assert r["alignment"]["images"] == r["images_registered"] >= r["alignment"]["inliers"] >= 3
        assert r["median_centre_error_cm"] == pytest.approx(100 * r["alignment"]["median_centre_error"])
        assert r["max_centre_error_cm"] >= r["median_centre_error_cm"] >= 0 and r["peak_rss_mb"] > 50
        al, off = r["alignment"], r["off_by_more_than_25cm"]
        assert al["within_5cm"] <= al["within_25cm"] and off["images"] == r["images_registered"] - al["within_25cm"]
        assert sum(off["by_room"].values()) == off["images"]
        summary = json.loads((out / r["mapper"] / "work" / "map_summary.json").read_text())
        assert summary["scenes"]["dataset"]["mapper"] == r["mapper"]
    printed = capsys.readouterr().out
    assert "| incremental | " in printed and "| global | " in printed and "(matches reused)" in printed
    assert "| global |" in js.with_suffix(".md").read_text()
    rows = {p: p.stat().st_mtime_ns for p in out.glob("*/row.json")}
    sm.main(argv)
    assert {p: p.stat().st_mtime_ns for p in out.glob("*/row.json")} == rows
    assert json.loads(js.read_text())["mappers"] == record["mappers"]


@pytest.mark.parametrize("argv, message", [
    (["--mappers", "incremental,hierarchical"], "--mappers must name some of incremental, global"),
    (["--mappers", "global,global"], "once each"),
    (["--images", "10"], "at least 40 mapping images"),
    (["--set", "sfm.mapper=global"], "the mappers are given by --mappers"),
    (["--set", "pairs.rule=all"], "pairs.rule must be one of nearest, overlap, not 'all'"),
])
def test_sfm_mappers_bad_input_is_one_line_before_any_work(tmp_path, argv, message):
    sm = _script("sfm_mappers")
    argv = ["--images", "40", *argv, "--out", str(tmp_path / "runs"), "--json", str(tmp_path / "r.json")]
    with pytest.raises(SystemExit) as e:
        sm.main(argv)
    text = str(e.value.code)
    assert text.startswith("sfm_mappers.py: error: ") and message in text and "\n" not in text
    assert not (tmp_path / "runs").exists()


@pytest.fixture(scope="module")
def second_scene(tmp_path_factory):
    from pram.demo.scene import generate_scene
    return generate_scene(tmp_path_factory.mktemp("bench2") / "other", seed=5, num_mapping=24, num_queries=3,
                          width=320, height=240)


def test_union_evaluates_each_dataset_on_its_own_map_and_on_the_union(tiny_scene, second_scene, tmp_path, capsys):
    """Two scenes alone and as one multi-scene map: the union holds both scenes' landmarks, its queries
    carry the scene prefix, the per-scene recalls make up its overall one, and a second run reads back."""
    union = _script("union")
    work, js = tmp_path / "w", tmp_path / "res" / "union.json"
    argv = [str(tiny_scene), str(second_scene), "--work", str(work), "--json", str(js), "--features", "sift",
            "--max-minutes", "0.05"]
    union.main(argv)
    record = json.loads(js.read_text())
    own, un = record["own"], record["union"]
    assert set(own) == {"scene", "other"}
    assert un["map"]["landmarks"] == sum(m["map"]["landmarks"] for m in own.values())
    assert un["num_queries"] == 6
    rows = {r["name"]: r for r in record["datasets"]}
    assert [r["queries"] for r in rows.values()] == [3, 3]
    for key, overall in un["recall"].items():
        # each scene's share of the union's queries, recalled on the union, adds up to its recall
        assert sum(r["union"][key] * r["queries"] for r in rows.values()) / 6 == pytest.approx(overall)
        for name, r in rows.items():
            assert r["own"][key] == pytest.approx(own[name]["recall"][key])
            assert r["drop"][key] == pytest.approx(r["own"][key] - r["union"][key])
    for r in rows.values():
        assert r["holds"] == all(d <= 0.02 + 1e-9 for d in r["drop"].values())
    assert record["all_hold"] == all(r["holds"] for r in rows.values())
    printed = capsys.readouterr().out
    assert "| scene | 3 | own |" in printed and "| other | 3 | own |" in printed and "every dataset holds" in printed
    # the union's pose file is split by the scene prefix: the GT poses of one scene's queries only
    from pram.datasets.layout import load_datasets
    from pram.posefile import write_poses
    sets = load_datasets([tiny_scene, second_scene])
    poses = work / "union" / "poses.txt"
    kept = poses.read_bytes()
    write_poses(poses, {sets[0].prefix + q: sets[0].poses[q] for q in sets[0].queries})
    split = union.scene_recall(work / "union", [tiny_scene, second_scene])
    assert split["scene"]["queries"] == split["other"]["queries"] == 3
    assert set(split["scene"]["recall"].values()) == {1.0} and set(split["other"]["recall"].values()) == {0.0}
    poses.write_bytes(kept)
    done = {p: p.stat().st_mtime_ns for p in work.rglob("run.json")}
    assert len(done) == 3
    union.main(argv)
    assert {p: p.stat().st_mtime_ns for p in work.rglob("run.json")} == done
    assert json.loads(js.read_text())["datasets"] == record["datasets"]


def test_union_holds_only_within_the_tolerance():
    union = _script("union")
    own = {"queries": 50, "recall": {"a": 1.0, "b": 0.9}, "median_translation_m": 0.01, "median_rotation_deg": 0.2}
    worse = {"queries": 50, "recall": {"a": 0.98, "b": 0.9}, "median_translation_m": 0.01, "median_rotation_deg": 0.2}
    much_worse = {**worse, "recall": {"a": 0.96, "b": 0.92}}
    assert union.compare_recalls(own, worse, 0.02)["holds"]
    row = union.compare_recalls(own, much_worse, 0.02)
    assert not row["holds"] and row["drop"] == pytest.approx({"a": 0.04, "b": -0.02})
    assert union.compare_recalls(own, much_worse, 0.05)["holds"]


@pytest.mark.parametrize("which, extra, message", [
    ("one", [], "a union needs at least two datasets"),
    ("twice", [], "two datasets share a folder name: scene"),
    ("missing", [], "not found"),
    ("two", ["--tolerance", "-0.1"], "--tolerance must be >= 0"),
])
def test_union_bad_input_is_one_line_before_any_work(tiny_scene, second_scene, tmp_path, which, extra, message):
    union = _script("union")
    sets = {"one": [tiny_scene], "twice": [tiny_scene, tiny_scene], "missing": [tiny_scene, tmp_path / "nowhere"],
            "two": [tiny_scene, second_scene]}[which]
    argv = [*map(str, sets), "--work", str(tmp_path / "w"), "--json", str(tmp_path / "r.json"), *extra]
    with pytest.raises(SystemExit) as e:
        union.main(argv)
    text = str(e.value.code)
    assert text.startswith("union.py: error: ") and message in text and "\n" not in text
    assert not (tmp_path / "w").exists()


# benchmarks/cost_model.py on synthetic scale.json files -------------------------------------------
def _cost_row(n: int, engine: dict | None = None, features_per_image: float = 0.5, recon=(2e-3, 1.5),
              step_s: float = 0.1, steps: int = 1000) -> dict:
    """A row of benchmarks/scale.py as size_row writes it (only what the cost model reads, and a bit more):
    parallel stages linear in N, reconstruction a * N^b, the other serial stages small power laws."""
    pairs = 10 * n
    stages = {"features": features_per_image * n, "pairs": 1e-3 * n ** 1.2, "matching": 0.02 * pairs,
              "reconstruction": recon[0] * n ** recon[1], "landmarks": 0.01 * n ** 1.1}
    return {"mapping_images": n, "map_seconds": sum(stages.values()) + 5.0, "map_seconds_per_stage": stages,
            "map_counts": {"pairs": pairs}, "seconds_per_pair": 0.02, "train_steps": steps,
            "train_minutes": steps * step_s / 60, "train_data_seconds": 0.05 * n, "ms_per_query": 120.0,
            "engine": engine or {"engine": "local"}, "phase_wall_seconds": {"map": 1.0}}


def _cost_file(path, rows, machine="x86_64, 2 cores, Python 3.11.7, no GPU", engine=None) -> str:
    path.write_text(json.dumps({"command": "python benchmarks/scale.py", "machine": machine,
                                "engine": engine or {"name": "local"}, "sizes": rows}))
    return str(path)


def test_cost_model_fits_the_serial_growth_and_its_serial_share_grows_with_machines(tmp_path, capsys):
    cost = _script("cost_model")
    local = _cost_file(tmp_path / "scale.json", [_cost_row(n) for n in (100, 400, 1600)])
    out = tmp_path / "cost.json"
    cost.main(["--local", local, "--sizes", "2000,6697", "--machines", "1,4,16", "--json", str(out)])
    r = json.loads(out.read_text())
    rec = r["serial_fits"]["reconstruction"]
    assert rec["b"] == pytest.approx(1.5, abs=1e-9) and rec["a"] == pytest.approx(2e-3, rel=1e-9)
    assert rec["sizes"] == [100, 400, 1600]
    assert r["serial_fits"]["other"]["b"] == pytest.approx(0.0, abs=1e-9)  # 5 s at every size
    assert r["per_unit"] == pytest.approx({"extraction_seconds_per_image": 0.5, "pairs_per_image": 10.0,
                                           "matching_seconds_per_pair": 0.02})
    assert r["train_step_fit"]["b"] == pytest.approx(0.0, abs=1e-9) and r["train_steps"] == 1000
    assert r["ray_overhead"] is None and not r["ddp_overhead_measured"]
    preds = {(p["mapping_images"], p["machines"]): p for p in r["predictions"]}
    assert len(preds) == 6
    n = 6697
    serial = 1e-3 * n ** 1.2 + 2e-3 * n ** 1.5 + 0.01 * n ** 1.1 + 5.0
    parallel = 0.5 * n + 10 * n * 0.02
    for k in (1, 4, 16):
        p = preds[(n, k)]
        assert p["map_hours"] == pytest.approx((serial + parallel / k) / 3600, rel=1e-6)
        assert p["train_hours"] == pytest.approx((0.05 * n + 1000 * 0.1 / k) / 3600, rel=1e-6)
        assert p["total_hours"] == pytest.approx(p["map_hours"] + p["train_hours"])
        assert p["ms_per_query"] == pytest.approx(120.0) and p["queries_per_second"] == pytest.approx(k * 1000 / 120)
    for size in (2000, n):  # Amdahl: the serial share grows with K
        shares = [preds[(size, k)]["serial_share"] for k in (1, 4, 16)]
        assert shares == sorted(shares) and shares[0] < shares[-1] < 1
    printed = capsys.readouterr().out
    assert "| 6,697 | 16 |" in printed and "assumed (no --ray row)" in printed
    assert "least squares in log-log" in printed and "| mapping images | machines |" in out.with_suffix(".md").read_text()
    # one size: b = 1, and the table says so
    one = _cost_file(tmp_path / "one.json", [_cost_row(400)])
    cost.main(["--local", one, "--json", str(out)])
    r = json.loads(out.read_text())
    assert r["serial_fits"]["reconstruction"]["b"] == 1.0 and "b = 1 assumed" in capsys.readouterr().out
    assert r["predictions"][0]["measured_local_map_hours"] == pytest.approx(_cost_row(400)["map_seconds"] / 3600)


def test_cost_model_applies_the_ray_overhead_to_the_parallel_stages(tmp_path, capsys):
    cost = _script("cost_model")
    local = _cost_file(tmp_path / "scale.json", [_cost_row(n) for n in (100, 400)])
    ray_engine = {"engine": "ray", "nodes": 1, "cpus": 2.0, "workers": 2}
    # features 20 % slower on Ray, matching as local, reconstruction 50 % slower (serial: not applied);
    # training on 2 DDP workers 30 % slower per step
    ray_row = _cost_row(400, ray_engine, features_per_image=0.6, recon=(3e-3, 1.5), step_s=0.13, steps=500)
    ray = _cost_file(tmp_path / "scale-ray.json", [ray_row], engine={"name": "ray", "address": None, "workers": 2})
    out = tmp_path / "cost.json"
    cost.main(["--local", local, "--ray", ray, "--sizes", "1000", "--machines", "1,8", "--json", str(out)])
    r = json.loads(out.read_text())
    o = r["ray_overhead"]
    assert o["size"] == 400 and o["train_workers"] == 2
    assert o["stages"]["features"] == pytest.approx(0.2) and o["stages"]["matching"] == pytest.approx(0.0)
    assert o["stages"]["reconstruction"] == pytest.approx(0.5)
    assert r["overhead_applied"] == pytest.approx({"features": 0.2, "matching": 0.0})
    assert r["ddp_overhead_measured"] and r["ddp_overhead"] == pytest.approx(0.3)
    n = 1000
    serial = 1e-3 * n ** 1.2 + 2e-3 * n ** 1.5 + 0.01 * n ** 1.1 + 5.0
    for p in r["predictions"]:
        k = p["machines"]
        assert p["map_hours"] == pytest.approx((serial + (1.2 * 0.5 * n + 10 * n * 0.02) / k) / 3600, rel=1e-6)
        assert p["train_hours"] == pytest.approx((0.05 * n + 1000 * 0.1 * 1.3 / k) / 3600, rel=1e-6)
    printed = capsys.readouterr().out
    assert "+20.0 %" in printed and "2 DDP workers" in printed
    # a Ray run with one training worker: the DDP overhead stays assumed
    one = _cost_file(tmp_path / "ray1.json", [ray_row], engine={"name": "ray", "address": None, "workers": None})
    cost.main(["--local", local, "--ray", one, "--json", str(out)])
    r = json.loads(out.read_text())
    assert not r["ddp_overhead_measured"] and r["ddp_overhead"] == 0.0
    assert r["overhead_applied"]["features"] == pytest.approx(0.2)


@pytest.mark.parametrize("case, message", [
    ("missing", "--local {d}/nope.json: no such file"),
    ("no_sizes", "has no `sizes`"),
    ("not_json", "not JSON"),
    ("no_rows", "`sizes` has no row"),
    ("bad_row", "a row without 'train_steps'"),
    ("ray_engine_local", "size 400 was mapped on the local engine, not ray"),
    ("ray_other_size", "no size of it is measured locally"),
    ("ray_other_cpus", "ran on 4 CPUs, the local rows on 2 cores"),
    ("machines", "--machines takes numbers >= 1"),
])
def test_cost_model_bad_input_is_one_line(tmp_path, case, message):
    cost = _script("cost_model")
    local = _cost_file(tmp_path / "scale.json", [_cost_row(100), _cost_row(400)])
    ray_row = _cost_row(400, {"engine": "ray", "cpus": 2.0})
    argv = ["--local", local]
    if case == "missing":
        argv = ["--local", str(tmp_path / "nope.json")]
    elif case == "no_sizes":
        (tmp_path / "x.json").write_text(json.dumps({"command": "x", "rows": []}))
        argv = ["--local", str(tmp_path / "x.json")]
    elif case == "not_json":
        (tmp_path / "x.json").write_text("{ not json")
        argv = ["--local", str(tmp_path / "x.json")]
    elif case == "no_rows":
        argv = ["--local", _cost_file(tmp_path / "x.json", [])]
    elif case == "bad_row":
        row = _cost_row(100)
        del row["train_steps"]
        argv = ["--local", _cost_file(tmp_path / "x.json", [row])]
    elif case == "ray_engine_local":
        argv += ["--ray", _cost_file(tmp_path / "r.json", [_cost_row(400)])]
    elif case == "ray_other_size":
        argv += ["--ray", _cost_file(tmp_path / "r.json", [_cost_row(800, {"engine": "ray", "cpus": 2.0})])]
    elif case == "ray_other_cpus":
        argv += ["--ray", _cost_file(tmp_path / "r.json", [{**ray_row, "engine": {"engine": "ray", "cpus": 4.0}}])]
    elif case == "machines":
        argv += ["--machines", "0,2"]
    with pytest.raises(SystemExit) as e:
        cost.main([*argv, "--json", str(tmp_path / "out.json")])
    text = str(e.value.code)
    assert text.startswith("cost_model.py: error: ") and message.format(d=tmp_path) in text and "\n" not in text
    assert not (tmp_path / "out.json").exists()
