"""The synthetic building (pram.demo.floorplan / walk / building / building_dataset) and
benchmarks/scale.py end to end on a tiny building."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from pram import PramError
from pram.datasets.layout import load_dataset
from pram.datasets.prepare import detect_preset
from pram.demo.building import Building
from pram.demo.building_dataset import building_views, generate_building
from pram.demo.common import WORLD_UP, demo_camera
from pram.demo.floorplan import make_plan
from pram.demo.render import Quad, opencv_K, render
from pram.demo.walk import MIN_QUERY_DISTANCE
from pram.geometry import project_pinhole

ROOT = Path(__file__).resolve().parents[1]


def _local(room, xy) -> np.ndarray:
    return (np.asarray(xy) - room.translation[:2]) @ room.rotation[:2, :2]


def _same(q1, q2) -> bool:
    return q1.texture.shape == q2.texture.shape and np.array_equal(q1.texture, q2.texture)


def test_plan_and_walks_are_a_function_of_the_seed():
    a, b, c = building_views(3, 300), building_views(3, 300), building_views(4, 300)
    assert a.mapping == b.mapping and a.queries == b.queries
    assert [r.layout for r in a.plan.rooms] == [r.layout for r in b.plan.rooms]
    assert [r.layout.width for r in a.plan.rooms] != [r.layout.width for r in c.plan.rooms]
    assert a.mapping[10] != c.mapping[10]
    # a bigger mapping set is a bigger building, about the same number of images per room
    rooms = [len(building_views(3, n).plan.rooms) for n in (140, 700, 2100)]
    assert rooms == [2, 10, 30]


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("num_mapping", [150, 700])
def test_every_seed_makes_a_joined_building_walked_through_every_room(seed, num_mapping):
    v = building_views(seed, num_mapping)
    plan = v.plan
    assert len(v.mapping) == num_mapping and len(v.queries) >= 20
    if len(plan.rooms) >= 3:
        assert plan.num_identical >= 2
    # the cells form one connected building
    reached, todo = {0}, [0]
    while todo:
        for pi in plan.cells[todo.pop()].portals:
            for c in (plan.portals[pi].a, plan.portals[pi].b):
                if c not in reached:
                    reached.add(c)
                    todo.append(c)
    assert reached == set(range(len(plan.cells)))
    centres = np.array([m.centre for m in v.mapping])
    step = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    assert step.max() < 0.6 and 0.2 < np.median(step) < 0.45
    turn = np.abs((np.diff([m.yaw_deg for m in v.mapping]) + 180) % 360 - 180)
    assert turn.max() < 60
    cells = [plan.cell_at(x, y) for x, y, _ in centres]
    assert min(cells) >= 0 and set(range(len(plan.rooms))) <= set(cells)  # inside, and in every room
    for (x, y, z), c in zip(centres, cells):
        assert 1.2 < z < 1.8
        if c < len(plan.rooms):  # clear of the furniture
            room = plan.rooms[c]
            for f in room.layout.furniture:
                assert np.hypot(*(_local(room, (x, y)) - f.centre)) > f.radius + 0.5
    # queries: in free space, off the walk
    for q in v.queries:
        assert plan.is_free(q.centre[0], q.centre[1], 0.3)
        assert np.linalg.norm(centres - q.centre, axis=1).min() >= MIN_QUERY_DISTANCE
    m_poses, q_poses = v.poses()
    for p in m_poses + q_poses:  # upright cameras: the image's y axis roughly along gravity
        assert -(p.R[1] @ WORLD_UP) > np.cos(np.radians(35))


def test_identical_offices_share_their_textures_and_differ_by_their_posters():
    plan = make_plan(5, 4)
    copies = [r for r in plan.rooms if r.template is not None]
    assert len(copies) >= 2 and len({r.template for r in copies}) == 1
    unique = next(r for r in plan.rooms if r.template is None)
    b = Building(plan, texels_per_metre=30)
    a, c = b.quads(copies[0].index), b.quads(copies[1].index)
    shared = [i for i, s in enumerate(b.surfaces[copies[0].index]) if not s.name.startswith("poster")]
    assert len(shared) >= 8
    for i in shared:
        assert a[i].name == c[i].name and np.array_equal(a[i].texture, c[i].texture)
        assert np.linalg.norm(a[i].origin - c[i].origin) > 1.0  # the same surface in another place
    poster_a = [q for q in a if q.name.startswith("poster")]
    poster_c = [q for q in c if q.name.startswith("poster")]
    assert poster_a and poster_c and not _same(poster_a[0], poster_c[0])
    assert not _same(b.quads(unique.index)[0], a[0])  # another room's floor is its own


def test_a_clip_rectangle_bounds_what_a_quad_draws():
    tex = np.full((10, 10, 3), 200, np.uint8)
    wall = Quad(origin=[-2, -2, 3], axis_u=[1, 0, 0], axis_v=[0, 1, 0], size=(4, 4), texture=tex)
    K = np.array([[100.0, 0, 49.5], [0, 100.0, 39.5], [0, 0, 1]])
    for s in (1, 2, 3):
        out = render([wall], K, np.eye(3), np.zeros(3), 100, 80, supersample=s, with_depth=True,
                     clips=[(20.0, 10.0, 59.0, 49.0)])
        drawn = np.isfinite(out.depth)  # the rectangle, widened by at most a pixel (conservative)
        assert drawn[10:50, 20:60].all() and drawn.sum() <= 42 * 42 and not drawn[:, 61:].any()
        assert (out.image[12:48, 22:58] == 200).all() and (out.image[:, 62:] == 0).all()
        assert not out.image[:8].any() and not out.image[52:].any() and not out.image[:, :18].any()
    with pytest.raises(ValueError):
        render([wall], K, np.eye(3), np.zeros(3), 100, 80, clips=[])


def test_rendering_through_portals_is_the_full_rendering():
    v = building_views(0, 840)  # 12 rooms, a partition wall across the corridor
    assert len(v.plan.partitions) == 1
    b = Building(v.plan, texels_per_metre=30)
    m, q = v.poses()
    x = v.plan.partitions[0]
    near = [i for i, view in enumerate(v.mapping) if abs(view.centre[0] - x) < 2.0 and abs(view.centre[1]) < 1.1]
    assert len(near) >= 20  # walking through its opening, both ways
    cam = demo_camera(96, 72)
    for pose in [m[i] for i in near[::4]] + m[::60] + q[::6]:
        culled = b.render(cam, pose, with_depth=True)
        full = b.render(cam, pose, with_depth=True, cull=False)
        assert np.array_equal(culled.image, full.image) and np.array_equal(culled.depth, full.depth)
        assert np.isfinite(full.depth).all()  # a closed building: every ray hits a surface
        assert culled.image.std() > 10


@pytest.fixture(scope="module")
def tiny_building(tmp_path_factory):
    return generate_building(tmp_path_factory.mktemp("building") / "b", seed=1, num_mapping=40, num_queries=3,
                             width=96, height=72, texels_per_metre=40)


def test_generate_is_deterministic_and_refuses_other_folders(tiny_building, tmp_path):
    again = generate_building(tmp_path / "again", seed=1, num_mapping=40, num_queries=3, width=96, height=72,
                              texels_per_metre=40)
    files = sorted(p.relative_to(tiny_building) for p in tiny_building.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    for f in files:
        assert (tiny_building / f).read_bytes() == (again / f).read_bytes(), f
    other = generate_building(tmp_path / "again", seed=2, num_mapping=40, num_queries=3, width=96, height=72,
                              texels_per_metre=40)  # over a previous building: replaced
    name = "images/map_00005.png"
    assert (other / name).read_bytes() != (tiny_building / name).read_bytes()
    (tmp_path / "keep").mkdir()
    (tmp_path / "keep" / "x.txt").write_text("keep me")
    with pytest.raises(PramError, match="refusing to overwrite"):
        generate_building(tmp_path / "keep", num_mapping=40, num_queries=1, width=32, height=24)
    (tmp_path / "file").write_text("")
    with pytest.raises(PramError, match="not a folder"):
        generate_building(tmp_path / "file", num_mapping=40, num_queries=1, width=32, height=24)
    with pytest.raises(PramError, match="at least 40 mapping images"):
        generate_building(tmp_path / "small", num_mapping=10)
    assert (tmp_path / "keep" / "x.txt").read_text() == "keep me" and not (tmp_path / "small").exists()


def test_dataset_loads_and_its_gt_poses_agree_with_its_images(tiny_building):
    ds = load_dataset(tiny_building)
    assert len(ds.mapping) == 40 and len(ds.queries) == 3 and detect_preset(tiny_building) == "building"
    views = building_views(1, 40, 3)
    m, q = views.poses()
    for name, pose in zip(ds.mapping + ds.queries, m + q):
        np.testing.assert_allclose(ds.poses[name].R, pose.R, atol=1e-9)
        np.testing.assert_allclose(ds.poses[name].t, pose.t, atol=1e-9)
    # a point rendered in one image, moved into its neighbour by the GT poses, lands where the neighbour
    # shows the same surface point: the colours agree there (and not a few pixels off)
    b = Building(views.plan, texels_per_metre=40)
    cam = ds.cameras[ds.mapping[0]]
    K = opencv_K(cam.K)
    checked = 0
    for i in range(39):
        na, nb = ds.mapping[i], ds.mapping[i + 1]
        pa, pb = ds.poses[na], ds.poses[nb]
        da = b.render(cam, pa, with_depth=True).depth.astype(np.float64)
        db = b.render(cam, pb, with_depth=True).depth.astype(np.float64)
        ia, ib = ds.read_image(na).mean(2), ds.read_image(nb).mean(2)
        ys, xs = np.mgrid[4:68:2, 4:92:2]
        d = np.where(np.isfinite(da[ys, xs]), da[ys, xs], 1.0)
        Xc = np.stack([(xs - K[0, 2]) / K[0, 0] * d, (ys - K[1, 2]) / K[1, 1] * d, d], -1).reshape(-1, 3)
        uv, z = project_pinhole((Xc - pa.t) @ pa.R, pb.R, pb.t, K)
        uv = np.nan_to_num(uv, nan=-1.0, posinf=-1.0, neginf=-1.0)
        ui, vi = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        ok = (z > 0.05) & (ui >= 3) & (ui < 93) & (vi >= 3) & (vi < 69)
        ok[ok] &= np.abs(db[vi[ok], ui[ok]] - z[ok]) < 0.01 * z[ok]  # not hidden in b
        if ok.sum() < 100:
            continue
        a_val = ia[ys, xs].ravel()[ok]
        good = np.corrcoef(a_val, ib[vi[ok], ui[ok]])[0, 1]
        off = np.corrcoef(a_val, ib[vi[ok], np.clip(ui[ok] + 3, 0, 95)])[0, 1]
        assert good > 0.8 and good > off + 0.2, (na, nb, good, off)
        checked += 1
    assert checked >= 8
    meta = json.loads((tiny_building / "building.json").read_text())
    np.testing.assert_allclose(meta["up"], WORLD_UP)
    assert meta["settings"]["seed"] == 1 and len(meta["rooms"]) == len(views.plan.rooms)


# benchmarks/scale.py ---------------------------------------------------------------------------
def _scale_script():
    spec = importlib.util.spec_from_file_location("bench_scale", ROOT / "benchmarks" / "scale.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


ROW_KEYS = {"mapping_images", "query_images", "landmarks", "map_seconds", "seconds_per_mapping_image", "train_steps",
            "recognition_precision_at_1", "recall", "ms_per_query", "hm_ms_per_query", "map_bytes",
            "hierarchical_map_bytes", "peak_rss_mb"}


def test_scale_benchmark_end_to_end_and_resumed(tmp_path, capsys):
    scale = _scale_script()
    out, js = tmp_path / "runs", tmp_path / "res" / "scale.json"
    argv = ["--sizes", "40", "--out", str(out), "--json", str(js), "--seed", "2", "--max-steps", "3",
            "--features", "sift", "--queries", "3", "--width", "160", "--height", "120", "--texels-per-metre", "80"]
    scale.main(argv)
    record = json.loads(js.read_text())
    assert record["seed"] == 2 and "cores" in record["machine"] and len(record["sizes"]) == 1
    row = record["sizes"][0]
    assert ROW_KEYS <= set(row)
    assert row["mapping_images"] == 40 and row["query_images"] == 3 and row["train_steps"] == 3
    assert {"0.05m_5deg", "0.25m_2deg"} <= set(row["recall"]) and row["landmarks"] >= 1
    assert set(row["peak_rss_mb"]) >= {"map", "train", "localize"} and min(row["peak_rss_mb"].values()) > 50
    assert row["seconds_per_mapping_image"] == pytest.approx(row["map_seconds"] / 40)
    after = row["map_peak_rss_mb_after_stage"]
    assert list(after) == ["features", "matching", "reconstruction", "landmarks"]
    assert list(after.values()) == sorted(after.values()) and after["landmarks"] <= row["peak_rss_mb"]["map"] + 1
    assert set(row["map_seconds_per_stage"]) == {"features", "pairs", "matching", "reconstruction", "landmarks"}
    assert sum(row["map_seconds_per_stage"].values()) <= row["map_seconds"] + 1e-6
    assert 0 < row["map_bytes"] < row["hierarchical_map_bytes"] and row["ms_per_query"] > 0 < row["hm_ms_per_query"]
    stats = json.loads((out / "40" / "work" / "map_stats.json").read_text())
    assert row["map_bytes"] == stats["map_bytes"] and row["landmarks"] == stats["landmarks"]
    printed = capsys.readouterr().out
    assert "| mapping images |" in printed and "\n| 40 | 3 |" in printed
    assert (js.with_suffix(".png")).stat().st_size > 5000 and "| 40 | 3 |" in js.with_suffix(".md").read_text()
    # again: nothing is measured again (the dataset is only checked)
    kept = {p: p.stat().st_mtime_ns for p in [*(out / "40" / "phases").glob("*.json"), out / "40" / "work" / "map.h5"]
            if p.name != "dataset.json"}
    scale.main(argv)
    assert {p: p.stat().st_mtime_ns for p in kept} == kept
    assert json.loads(js.read_text())["sizes"][0]["map_bytes"] == row["map_bytes"]
    # other training steps: the map is kept, training and what follows it measured again
    scale.main([*argv[:argv.index("--max-steps") + 1], "4", *argv[argv.index("--max-steps") + 2:]])
    again = json.loads(js.read_text())["sizes"][0]
    assert again["train_steps"] == 4 and again["map_bytes"] == row["map_bytes"]
    map_files = [p for p in kept if p.name in ("map.json", "map.h5")]
    assert {p: p.stat().st_mtime_ns for p in map_files} == {p: kept[p] for p in map_files}


@pytest.mark.parametrize("argv, message", [
    (["--sizes", "100,20"], "size 20: a building needs at least 40 mapping images"),
    (["--sizes", "1x"], "--sizes takes comma-separated numbers"),
    (["--sizes", "100", "--max-steps", "-1"], "--max-steps must be >= 0"),
    (["--sizes", "100", "--seed", "-3"], "the seed must be >= 0"),
    (["--sizes", "100", "--ray-address", "127.0.0.1:6379"], "--ray-address and --workers are for --engine ray"),
    (["--sizes", "100", "OUT=FILE"], "is a file"),
    (["--sizes", "100", "JSON=DIR"], "is a folder"),
    (["--sizes", "100", "--set", "matcher.min_scor=0.2"], "(closest: matcher.min_score"),
])
def test_scale_benchmark_bad_input_is_one_line(tmp_path, argv, message):
    scale = _scale_script()
    (tmp_path / "file").write_text("")
    out = tmp_path / ("file" if "OUT=FILE" in argv else "runs")
    js = tmp_path if "JSON=DIR" in argv else tmp_path / "r.json"
    argv = [a for a in argv if a not in ("OUT=FILE", "JSON=DIR")] + ["--out", str(out), "--json", str(js)]
    with pytest.raises(SystemExit) as e:
        scale.main(argv)
    assert str(e.value.code).startswith("scale.py: error: ") and message in str(e.value.code)
    assert "\n" not in str(e.value.code) and not (tmp_path / "runs").exists()
