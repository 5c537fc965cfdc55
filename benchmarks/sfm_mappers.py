"""SfM mappers side by side: pycolmap's incremental mapper and its global one (GLOMAP; `pram map --sfm
--mapper`) on the synthetic building's mapping images without their poses (pram.demo.building_dataset,
as benchmarks/scale.py makes it), each model then aligned to the building's exact poses by a similarity
as `pram evaluate --align` does it (pram.evaluation.align.align_to_gt).

    python benchmarks/sfm_mappers.py --images N --out DIR --json OUT.json [--seed S]
        [--mappers incremental,global] [--queries Q] [--width W --height H] [--texels-per-metre T]
        [--set SECTION.KEY=VALUE ...] [--rerun]

The first mapper maps from an empty WORK (features, SfM pairs, matching, two-view verification, the
mapper, landmarks), each in a child process of its own whose peak RSS (VmHWM) it reports. Every other
mapper starts from a WORK that holds the first one's features.h5 and matches.h5: the same images and
the same pairs, so its matching finds every pair done and the mappers see the same matches; the columns
to compare are the reconstruction stage (two-view verification + the mapper) and the alignment.

Per mapper (OUT.json's "mappers", in the order run): images registered of the mapping images, 3D points,
mean track length, mean reprojection error, seconds per stage (map_summary.json) and in all, the map's
peak RSS, and after the alignment (RANSAC over the camera centres, threshold 5 % of the GT cameras'
spread, then a fit on the inliers' centres and camera axes): inliers, median / max camera-centre error
in cm and median / max rotation error in degrees over every registered image, and the images whose
centre is within 5 and 25 cm of the GT's; of those further off, the median shift (GT frame, m) and the
rooms their GT centres lie in (the building's identical offices are where SfM can put a room onto its
twin). Prints a markdown table, writes OUT.json and OUT's .md beside it.

Resumable: the building is reused while its settings are the same, and a finished mapper's row is kept
in DIR/<mapper>/row.json with the settings it ran with; it is not run again unless they change, the
first mapper ran again, or --rerun is given. The alignment takes seconds and is done again on every run.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT / "benchmarks") not in sys.path:  # benchmarks/_common.py, also when the tests load this file
    sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import BenchError, child_main, one_line_errors, run_child, write_results  # noqa: E402

STAGES = ("features", "pairs", "matching", "reconstruction", "landmarks")
SHARED = ("features.h5", "matches.h5")  # what the later mappers take from the first one's WORK
WITHIN_CM = (5, 25)  # camera centres this close to the GT's after the alignment are counted


def _child_align(work: str, gt_dir: str) -> dict:
    import numpy as np
    from pram.evaluation.align import align_to_gt, work_camera_poses
    from pram.evaluation.metrics import load_gt_poses
    from pram.work import WorkDir
    sim, stats = align_to_gt(WorkDir(work), gt_dir, use_orientations=True)
    poses, gt = work_camera_poses(WorkDir(work)), load_gt_poses(gt_dir)
    names = [n for n in poses if n in gt]
    err = np.linalg.norm(sim.apply(np.stack([poses[n].center for n in names]))
                         - np.stack([gt[n].center for n in names]), axis=1)
    off = [n for n, e in zip(names, err) if e > WITHIN_CM[-1] / 100]
    shift = [sim.apply(poses[n].center[None])[0] - gt[n].center for n in off]
    return {"alignment": {**stats, **{f"within_{cm}cm": int((err <= cm / 100).sum()) for cm in WITHIN_CM}},
            "off": {"images": len(off), "median_shift_m": np.median(shift, 0).tolist() if off else None,
                    "by_room": _rooms_of(Path(gt_dir).parent / "building.json", [gt[n].center for n in off])}}


def _rooms_of(building_json: Path, centres: list) -> dict[str, int]:
    """How many of the camera centres (GT frame) lie in each room of the building ('corridor': none)."""
    import numpy as np
    b = json.loads(building_json.read_text())
    R, t = np.asarray(b["model_to_world_R"]), np.asarray(b["model_to_world_t"])
    out: dict[str, int] = {}
    for c in centres:
        x, y = (R.T @ (np.asarray(c) - t))[:2]
        room = next((r for r in b["rooms"] if r["footprint"][0] <= x <= r["footprint"][1]
                     and r["footprint"][2] <= y <= r["footprint"][3]), None)
        name = "corridor" if room is None else (f"room {room['index']}" + (
            f" (identical office, template {room['template']})" if room["template"] is not None else ""))
        out[name] = out.get(name, 0) + 1
    return dict(sorted(out.items()))


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="sfm_mappers.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--images", type=int, required=True, help="mapping images of the building (>= 500 for the issue)")
    ap.add_argument("--out", required=True, help="folder of the building, the WORKs and the rows")
    ap.add_argument("--json", required=True, help="OUT.json: a row per mapper")
    ap.add_argument("--seed", type=int, default=0, help="the building's seed (default 0)")
    ap.add_argument("--mappers", default="incremental,global", help="comma-separated, the first maps cold")
    ap.add_argument("--queries", type=int, default=1, help="query images of the building (unused here; default 1)")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--texels-per-metre", type=float, default=None, help="texture density (default 320; tests: less)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="a configuration override for every mapper's `pram map` (repeatable)")
    ap.add_argument("--rerun", action="store_true", help="map again with every mapper")
    return ap.parse_args(argv)


def check(args: argparse.Namespace) -> tuple[list[str], dict]:
    """The mappers and the building's settings; BenchError for bad input."""
    from pram import PramError
    from pram.config import PramConfig, parse_overrides
    from pram.demo.building_dataset import check_size, dataset_settings
    from pram.demo.common import TEXELS_PER_METRE
    from pram.mapping.build import check_mapping_options
    from pram.mapping.sfm import MAPPERS
    mappers = [m.strip() for m in args.mappers.split(",") if m.strip()]
    bad = [m for m in mappers if m not in MAPPERS]
    if not mappers or bad or len(set(mappers)) != len(mappers):
        raise BenchError(f"--mappers must name some of {', '.join(MAPPERS)} once each, not {args.mappers!r}")
    try:
        overrides = parse_overrides(args.set)
        check_size(args.seed, args.images, args.queries, args.width, args.height)
        check_mapping_options(PramConfig().updated(overrides))
    except PramError as e:
        raise BenchError(str(e)) from None
    if "mapper" in overrides.get("sfm", {}):
        raise BenchError("--set sfm.mapper: the mappers are given by --mappers")
    if Path(args.out).is_file() or Path(args.json).is_dir():
        raise BenchError("--out is a folder and --json a file")
    texels = TEXELS_PER_METRE if args.texels_per_metre is None else args.texels_per_metre
    return mappers, dataset_settings(args.seed, args.images, args.queries, args.width, args.height, texels, 2)


def _load(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.is_file() else None


def run_mapper(mapper: str, first: Path | None, ds: Path, out: Path, key: dict, args: argparse.Namespace) -> dict:
    """`pram map ds --sfm --mapper M` from an empty WORK (first is None) or from one holding the first
    mapper's features and matches; the alignment; the row."""
    d = out / mapper
    work = d / "work"
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    if first is not None:
        for name in SHARED:
            shutil.copy2(first / name, work / name)
    print(f"== {mapper}: map", flush=True)
    sets = [a for kv in args.set for a in ("--set", kv)]
    m = run_child(__file__, "cli", ["-v", "map", str(ds), "--out", str(work), "--sfm", "--mapper", mapper,
                                    "--landmarks", "auto", *sets], d / "map.result.json", d / "map.log")
    print(f"   map: {m['wall_seconds']:.0f} s, peak RSS {m['peak_rss_mb']:.0f} MB", flush=True)
    summary = json.loads((work / "map_summary.json").read_text())
    (scene,) = summary["scenes"].values()
    row = {"mapper": mapper, "cold": first is None, "images": scene["images"],
           "images_registered": scene["images_registered"], "points3d": scene["points3d"],
           "mean_track_length": scene["mean_track_length"],
           "mean_reprojection_error_px": scene["mean_reprojection_error_px"],
           "pairs": scene["pairs"], "pairs_verified": scene.get("pairs_verified"),
           "seconds": {k: summary["timings_s"].get(k) for k in (*STAGES, "total")},
           "map_wall_seconds": m["wall_seconds"], "peak_rss_mb": m["peak_rss_mb"], "key": key}
    (d / "map.result.json").unlink(missing_ok=True)
    (d / "row.json").write_text(json.dumps(row, indent=1))
    return row


def with_alignment(row: dict, ds: Path, out: Path) -> dict:
    """The row with its model aligned to the GT (a few seconds: done on every run, never kept)."""
    d = out / row["mapper"]
    a = run_child(__file__, "align", [str(d / "work"), str(ds / "gt")], d / "align.result.json", d / "align.log")
    (d / "align.result.json").unlink(missing_ok=True)
    al = a["alignment"]
    return {**{k: v for k, v in row.items() if k != "key"}, "alignment": al, "off_by_more_than_25cm": a["off"],
            "median_centre_error_cm": 100 * al["median_centre_error"],
            "max_centre_error_cm": 100 * al["max_centre_error"],
            "median_rotation_error_deg": al["median_rotation_error_deg"],
            "max_rotation_error_deg": al["max_rotation_error_deg"]}


def table(rows: list[dict]) -> str:
    head = ("| mapper | registered / images | 3D points | track | reproj. px | reconstruction s | map s (cold?) "
            "| peak RSS MB | aligned: inliers | within 5 / 25 cm | centre error median / max cm "
            "| rotation error median / max ° |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        lines.append(f"| {r['mapper']} | {r['images_registered']} / {r['images']} | {r['points3d']:,} "
                     f"| {r['mean_track_length']:.2f} | {r['mean_reprojection_error_px']:.2f} "
                     f"| {r['seconds']['reconstruction']:.0f} | {r['seconds']['total']:.0f} "
                     f"({'cold' if r['cold'] else 'matches reused'}) | {r['peak_rss_mb']:.0f} "
                     f"| {r['alignment']['inliers']} / {r['alignment']['images']} "
                     f"| {r['alignment']['within_5cm']} / {r['alignment']['within_25cm']} "
                     f"| {r['median_centre_error_cm']:.2f} / {r['max_centre_error_cm']:.2f} "
                     f"| {r['median_rotation_error_deg']:.3f} / {r['max_rotation_error_deg']:.3f} |")
    for r in rows:
        off = r["off_by_more_than_25cm"]
        if off["images"]:
            shift = ", ".join(f"{v:+.2f}" for v in off["median_shift_m"])
            shift += f"; {sum(v * v for v in off['median_shift_m']) ** 0.5:.2f}"
            rooms = ", ".join(f"{k}: {v}" for k, v in off["by_room"].items())
            lines.append(f"\n{r['mapper']}: {off['images']} images more than 25 cm off, median shift ({shift}) m; "
                         f"their places: {rooms}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["_child"]:
        sys.exit(child_main(argv[1:], {"align": _child_align}))
    args = parse_args(argv)
    with one_line_errors("sfm_mappers.py", "finished mappers are kept: the same command resumes"):
        mappers, settings = check(args)
        out = Path(args.out)
        ds = out / "dataset"
        print("== dataset", flush=True)
        r = run_child(ROOT / "benchmarks" / "scale.py", "dataset", [str(ds), json.dumps(settings)],
                      out / "dataset.result.json", out / "dataset.log")  # the scale benchmark's building
        (out / "dataset.result.json").unlink(missing_ok=True)
        key = {**settings, "set": sorted(args.set)}
        stale = args.rerun or not r["reused"]
        rows, first = [], None
        for i, mapper in enumerate(mappers):
            saved = _load(out / mapper / "row.json")
            if not stale and saved and saved.get("key") == {**key, "first": mappers[0]}:
                rows.append(saved)
            else:
                stale = stale or i == 0  # a first mapper run again: the others take its matches again
                rows.append(run_mapper(mapper, first, ds, out, {**key, "first": mappers[0]}, args))
            if i == 0:
                first = out / mapper / "work"
        rows = [with_alignment(r, ds, out) for r in rows]
    md = table(rows)
    print(md)
    write_results(args.json, "sfm_mappers.py", argv, md, {"seed": args.seed, "mappers": rows})


if __name__ == "__main__":
    main()
