"""The landmark stage of `pram map` alone, per step, on the reference models of finished WORKs (issue 33:
which step of the map build grows faster than the place).

    python benchmarks/landmark_stage.py WORK [WORK ...] [--repeat N] [--set landmarks.KEY=VALUE ...] [--json OUT.json]

For each WORK: its scene models and features.h5 through pram.landmarks.build.build_landmark_map with
the WORK's own landmark settings (--set: changed), into a temporary folder (WORK is not touched), N
times; prints the median seconds of each step (model arrays, filter, landmarks, pruning with the VRFs,
descriptors, coverage) per scene, with the images, the points (filtered, and of them dropped by the
filter's distance rule), the landmarks (and of them those under 64 points, lambda_i) and the
filtered points of the smallest and the median one, the seconds per reference image, and the process's
peak RSS (VmHWM) when the WORK is done: with one WORK per run, the stage's own peak with its inputs.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT / "src") not in sys.path:
    sys.path.insert(0, str(ROOT / "src"))
if str(ROOT / "benchmarks") not in sys.path:
    sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import machine, peak_rss_mb  # noqa: E402

STEPS = ("model_arrays", "filter", "landmarks", "pruning", "descriptors", "coverage")
MAP_STEPS = ("assemble", "encode_and_write", "pictures")  # once per map, after the scenes


def time_landmark_stage(work_dir: Path, repeat: int = 1, overrides: dict | None = None) -> dict:
    """Median seconds of the whole stage and of each step per scene, over `repeat` builds.
    overrides: {"landmarks": {key: value}} on top of the WORK's settings."""
    from pram.landmarks.build import build_landmark_map
    from pram.work import WorkDir
    work = WorkDir(work_dir)
    cfg = work.config().updated(overrides or {})
    models = work.load_scene_models()
    runs = []
    for _ in range(repeat):
        with tempfile.TemporaryDirectory(prefix="pram-landmarks-") as tmp:
            t0 = time.perf_counter()
            stats = build_landmark_map(models, work.features, WorkDir(Path(tmp)), cfg.landmarks, cfg.features.name)
            runs.append((time.perf_counter() - t0, stats))
    total = float(np.median([r[0] for r in runs]))
    scenes = {}
    for scene, s in runs[0][1]["scenes"].items():
        steps = {k: float(np.median([r[1]["scenes"][scene].get("timings_s", {}).get(k, 0.0) for r in runs])) for k in STEPS}
        scenes[scene] = {"images": s["images"], "points3d_filtered": s["points3d_filtered"],
                         "points3d_distance_outliers": s.get("points3d_distance_outliers", 0),
                         "landmarks": s["landmarks"], "landmark_points_min": s.get("landmark_points_min"),
                         "landmark_points_median": s.get("landmark_points_median"),
                         "landmarks_under_64_points": s.get("landmarks_under_64_points"), "seconds": steps}
    whole = {k: float(np.median([r[1].get("timings_s", {}).get(k, 0.0) for r in runs])) for k in MAP_STEPS}
    return {"work": str(work_dir), "seconds": total, "repeat": repeat, "scenes": scenes, "map_seconds": whole,
            "peak_rss_mb": peak_rss_mb()}


def table(rows: list[dict]) -> str:
    head = ("| WORK | scene | images | points (filtered) | of them far, dropped | landmarks | of them under 64 "
            "points | points of the smallest / median landmark | stage s | " + " | ".join(STEPS + MAP_STEPS) + " | stage s / image |")
    lines = [head, "|" + "---|" * (10 + len(STEPS) + len(MAP_STEPS))]
    for r in rows:
        images = sum(s["images"] for s in r["scenes"].values())
        for n, (scene, s) in enumerate(r["scenes"].items()):
            cells = [f"{s['seconds'][k]:.2f}" for k in STEPS]
            cells += [f"{r['map_seconds'][k]:.2f}" if n == 0 else "" for k in MAP_STEPS]
            whole = ((f"{r['seconds']:.2f}", f"{r['seconds'] / max(images, 1):.3f}", f"{r['peak_rss_mb']:.0f}")
                     if n == 0 else ("", "", ""))
            sizes = f"{s['landmark_points_min']} / {s['landmark_points_median']:g}" if s.get("landmark_points_min") \
                is not None else "-"
            lines.append(f"| {Path(r['work']).name} | {scene} | {s['images']} | {s['points3d_filtered']:,} | "
                         f"{s.get('points3d_distance_outliers', 0):,} | {s['landmarks']} | "
                         f"{s.get('landmarks_under_64_points', '-')} | {sizes} | {whole[0]} | "
                         + " | ".join(cells) + f" | {whole[1]} | {whole[2]} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    from pram import PramError
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("works", nargs="+")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--set", action="append", default=[], metavar="landmarks.KEY=VALUE",
                    help="a landmark setting changed for the rebuild (repeatable)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if args.repeat < 1:
        raise SystemExit("--repeat must be at least 1")
    from pram.config import parse_overrides
    try:
        overrides = parse_overrides(args.set)
    except PramError as e:
        raise SystemExit(f"--set: {e}") from None
    if set(overrides) - {"landmarks"}:
        raise SystemExit("--set: only landmarks.KEY=VALUE changes the landmark stage")
    rows = []
    for w in args.works:
        if not (Path(w) / "map.h5").is_file():
            raise SystemExit(f"{w}: not a finished WORK (no map.h5)")
        try:
            rows.append(time_landmark_stage(Path(w), args.repeat, overrides))
        except PramError as e:
            raise SystemExit(f"{w}: {e}") from None
    print(f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {machine()}")
    print(table(rows))
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": machine(), "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
