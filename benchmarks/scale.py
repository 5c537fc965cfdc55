"""Scale benchmark: PRAM and the hierarchical method (HM) on synthetic buildings that grow with the
mapping set (pram.demo.building_dataset: rooms of different sizes along a corridor, identical offices,
walks with exact poses; about 70 mapping images a room).

    python benchmarks/scale.py --sizes 100,400[,...] --out DIR --json OUT.json [--seed S] [--max-steps N]
        [--features xfeat|aliked|sift] [--queries Q] [--width W --height H] [--set SECTION.KEY=VALUE ...]
        [--rerun] [--engine local|ray [--ray-address ADDR] [--workers N]]

Per size N (N mapping images), each phase in a child process of its own, whose peak RSS (VmHWM) it
reports:
  dataset   the building of --seed for N images in DIR/N/dataset (kept and reused while its settings
            are the same: generator version, seed, N, queries, image size, texture density)
  map       `pram map DIR/N/dataset --out DIR/N/work --landmarks auto` from an empty WORK
  train     `pram train DIR/N/work [--max-steps N]`
  localize  PRAM on the queries with recognition precision@1 (pram.pipeline.localize_and_evaluate;
            its peak RSS is the localization's alone, as `pram localize` holds it, taken before the
            evaluation-only precision, which loads every labelled reference point)
  hm        the HM on the same reference map (`pram baseline`)
The size's row (OUT.json's "sizes"): mapping / query images, landmarks, map seconds (and per stage,
from map_summary.json), seconds per mapping image, training steps and minutes, precision@1, recall as in
METRICS.json, median ms per query of PRAM and of the HM, map bytes and HM map bytes (map_stats.json),
peak RSS of map / train / localize (and hm). Prints a markdown table, writes OUT.json, OUT's .md and a
PNG of the growth curves beside it (OUT's stem + .png).

--engine ray runs map, train and localize on Ray (`pram ... --engine ray`; --ray-address: a running
cluster, else a local Ray per phase; --workers: train's DDP workers, and the parallel tasks otherwise); the
HM stays local. Each phase's engine is in its saved settings, so a size measured on one engine is measured
again on the other. On a machine where Ray binds the network address (see README, "Large places on a
cluster"), run the cluster and this script in a network namespace.

Resumable: each finished phase is kept in DIR/N/phases/<phase>.json with the settings it ran with; a
size whose phases are all there is not run again (unless --rerun), and a missing or stale phase is run
again with every phase after it (the map always from an empty WORK, so that its time is a cold build).
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT / "benchmarks") not in sys.path:  # benchmarks/_common.py, also when the tests load this file
    sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import (  # noqa: E402
    BenchError, child_main, comma_separated_ints, one_line_errors, run_child, write_results,
)

PHASES = ("dataset", "map", "train", "localize", "hm")
STAGES = ("features", "pairs", "matching", "reconstruction", "landmarks")
TRAIN_FILES = ("recognizer.pt", "recognizer_last.pt", "recognizer_views.h5", "training_summary.json",
               "training_curves.png", "recognizer.pt.prev", "recognizer_last.pt.prev")


# the child side ------------------------------------------------------------------------------
def _child_dataset(path: str, settings_json: str) -> dict:
    from pram.demo.building_dataset import generate_building, is_building
    s = json.loads(settings_json)
    if is_building(Path(path), s):
        return {"reused": True}
    t0 = time.perf_counter()
    generate_building(path, seed=s["seed"], num_mapping=s["num_mapping"], num_queries=s["num_queries"],
                      width=s["width"], height=s["height"], texels_per_metre=s["texels_per_metre"],
                      supersample=s["supersample"])
    dt = time.perf_counter() - t0
    return {"reused": False, "generation_seconds": dt, "images_per_second": (s["num_mapping"] + s["num_queries"]) / dt}


# the parent side -----------------------------------------------------------------------------
def engine_options(args: argparse.Namespace) -> dict:
    """The --engine / --ray-address / --workers of pram's commands, as EngineOptions fields."""
    if args.engine == "local":
        return {}
    return {"name": args.engine, "address": args.ray_address, "workers": args.workers}


def engine_flags(args: argparse.Namespace) -> list[str]:
    e = engine_options(args)
    if not e:
        return []
    return (["--engine", e["name"]] + (["--ray-address", e["address"]] if e["address"] else [])
            + (["--workers", str(e["workers"])] if e["workers"] else []))


def phase_args(phase: str, ds: Path, work: Path, args: argparse.Namespace) -> tuple[str, list[str]]:
    if phase == "map":
        feats = ["--features", args.features] if args.features else []
        sets = [a for kv in args.set for a in ("--set", kv)]
        return "cli", ["-v", "map", str(ds), "--out", str(work), "--landmarks", "auto", *feats, *sets,
                       *engine_flags(args)]
    if phase == "train":
        steps = ["--max-steps", str(args.max_steps)] if args.max_steps is not None else []
        return "cli", ["-v", "train", str(work), *steps, *engine_flags(args)]
    if phase == "localize":
        return "localize", [str(work), str(ds), json.dumps(engine_options(args))]
    return "cli", ["-v", "baseline", str(ds), "--out", str(work), "--json", str(work / "metrics_hierarchical.json")]


def clean_before(phase: str, work: Path) -> None:
    """What a phase must not find in WORK for its measurement to be a cold run."""
    if phase == "map" and work.exists():
        shutil.rmtree(work)
    elif phase == "train":
        for name in TRAIN_FILES:
            (work / name).unlink(missing_ok=True)
    elif phase == "hm":
        (work / "retrieval.h5").unlink(missing_ok=True)


def _load(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.is_file() else None


def _phase_key(phase: str, key: dict | None) -> dict | None:
    """What of the settings key a phase's result depends on: the map not on the training steps."""
    if phase == "map" and isinstance(key, dict):
        return {k: v for k, v in key.items() if k != "max_steps"}
    return key


def run_size(n: int, args: argparse.Namespace, settings: dict) -> dict:
    """Every phase of one size that is not in DIR/N/phases yet (or all with --rerun); the size's row."""
    d = Path(args.out) / str(n)
    ds, work, phases, logs = d / "dataset", d / "work", d / "phases", d / "logs"
    key = {**settings, "features": args.features, "max_steps": args.max_steps, "set": sorted(args.set)}
    if args.engine != "local":  # (a local key stays as before: results measured before engines are reused)
        key["engine"] = engine_options(args)
    print(f"== {n} mapping images: dataset", flush=True)
    r = run_child(__file__, "dataset", [str(ds), json.dumps(settings)], phases / "dataset.result.json",
                  logs / "dataset.log")
    saved = _load(phases / "dataset.json")
    if r["reused"] and saved and saved.get("key") == settings:
        r = {**saved, "reused": True}
    r["key"] = settings
    done = {"dataset": r}
    (phases / "dataset.json").write_text(json.dumps(r, indent=1))
    stale = args.rerun or not r["reused"]  # a new building: every measurement again
    for phase in PHASES[1:]:
        saved = _load(phases / f"{phase}.json")
        if not stale and saved and _phase_key(phase, saved.get("key")) == _phase_key(phase, key):
            done[phase] = saved
            continue
        stale = True
        print(f"== {n} mapping images: {phase}", flush=True)
        clean_before(phase, work)
        kind, cmd = phase_args(phase, ds, work, args)
        r = run_child(__file__, kind, cmd, phases / f"{phase}.result.json", logs / f"{phase}.log")
        r["key"] = key
        (phases / f"{phase}.json").write_text(json.dumps(r, indent=1))
        done[phase] = r
        print(f"   {phase}: {r['wall_seconds']:.0f} s, peak RSS {r['peak_rss_mb']:.0f} MB", flush=True)
    for phase in PHASES:
        (phases / f"{phase}.result.json").unlink(missing_ok=True)
    return size_row(n, d, done)


def size_row(n: int, d: Path, done: dict[str, dict]) -> dict:
    work = d / "work"
    summary = json.loads((work / "map_summary.json").read_text())
    stats = json.loads((work / "map_stats.json").read_text())
    train = json.loads((work / "training_summary.json").read_text())
    hm = json.loads((work / "metrics_hierarchical.json").read_text())
    building = json.loads((d / "dataset" / "building.json").read_text())
    loc = done["localize"]["metrics"]
    t = summary["timings_s"]
    stages = {k: float(t.get(k, 0.0)) for k in STAGES}
    scenes = summary["scenes"].values()
    return {
        "mapping_images": n, "query_images": int(loc["num_queries"]),
        "rooms": len(building["rooms"]), "identical_rooms": int(building["identical_rooms"]),
        "corridor_m": float(building["corridor"]["length"]),
        "landmarks": int(stats["landmarks"]),
        "map_seconds": float(t["total"]), "map_seconds_per_stage": stages,
        "seconds_per_mapping_image": float(t["total"]) / n,
        "seconds_per_mapping_image_per_stage": {k: v / n for k, v in stages.items()},
        "map_counts": {"pairs": sum(int(sc["pairs"]) for sc in scenes),
                       "points3d_reconstructed": int(stats["points3d_reconstructed"]),
                       "points3d_kept": int(stats["points3d_kept"]), "vrfs": int(stats["vrfs"]),
                       "images_without_points": sum(len(sc["images_without_points"]) for sc in scenes)},
        "seconds_per_pair": summary["matching"].get("seconds_per_pair"),
        "landmarks_build_seconds": stats.get("seconds"),  # the landmarks stage without its pictures
        "train_steps": int(train["steps"]), "train_minutes": float(train["train_minutes"]),
        "train_stopped_by": train.get("stopped_by"), "train_data_seconds": train.get("data_seconds"),
        "recognition_precision_at_1": loc.get("recognition_precision_at_1"),
        "recall": loc["recall"], "median_translation_m": loc["median_translation_m"],
        "median_rotation_deg": loc["median_rotation_deg"],
        "ms_per_query": float(loc["timing_ms"]["total"]), "ms_per_query_per_stage": loc["timing_ms"],
        "hm_ms_per_query": float(hm["timing_ms"]["total"]), "hm_recall": hm["recall"],
        "map_bytes": int(stats["map_bytes"]), "hierarchical_map_bytes": int(stats["hierarchical_map_bytes"]),
        "map_share_of_hm": int(stats["map_bytes"]) / int(stats["hierarchical_map_bytes"]),
        # localize: the localization alone, as `pram localize` (older results: with the precision too)
        "peak_rss_mb": {**{p: float(done[p]["peak_rss_mb"]) for p in ("map", "train", "localize", "hm")},
                        "localize": float(done["localize"].get("localization_peak_rss_mb",
                                                               done["localize"]["peak_rss_mb"])),
                        "localize_with_evaluation": float(done["localize"]["peak_rss_mb"])},
        # `pram map`'s peak so far after each of its stages: the stage where it rises sets the peak
        "map_peak_rss_mb_after_stage": summary.get("peak_rss_mb"),
        "phase_wall_seconds": {p: float(done[p]["wall_seconds"]) for p in PHASES if "wall_seconds" in done[p]},
        "dataset_images_per_second": done["dataset"].get("images_per_second"),
        "engine": summary.get("engine", {"engine": "local"}),
    }


def table(rows: list[dict]) -> str:
    head = ("| mapping images | queries | rooms (identical) | landmarks | map s | s / mapping image "
            "| features / pairs / matching / reconstruction / landmarks s per image | train steps | train min | precision@1 "
            "| recall 5 cm, 5° | 25 cm, 2° | PRAM ms / query | HM ms / query | map MB | HM map MB | map / HM "
            "| peak RSS MB map / train / localize |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        st, rss, p1 = r["seconds_per_mapping_image_per_stage"], r["peak_rss_mb"], r["recognition_precision_at_1"]
        lines.append(
            f"| {r['mapping_images']:,} | {r['query_images']} | {r['rooms']} ({r['identical_rooms']}) "
            f"| {r['landmarks']} "
            f"| {r['map_seconds']:.0f} | {r['seconds_per_mapping_image']:.3f} "
            f"| {' / '.join(f'{st[k]:.3f}' for k in STAGES)} | {r['train_steps']:,} | {r['train_minutes']:.1f} "
            f"| {'-' if p1 is None else f'{p1:.2f}'} | {r['recall']['0.05m_5deg']:.2f} "
            f"| {r['recall']['0.25m_2deg']:.2f} "
            f"| {r['ms_per_query']:.0f} | {r['hm_ms_per_query']:.0f} | {r['map_bytes'] / 1e6:.2f} "
            f"| {r['hierarchical_map_bytes'] / 1e6:.1f} | {100 * r['map_share_of_hm']:.1f} % "
            f"| {rss['map']:.0f} / {rss['train']:.0f} / {rss['localize']:.0f} |")
    return "\n".join(lines)


def chart(rows: list[dict], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    n = [r["mapping_images"] for r in rows]
    fig, ax = plt.subplots(2, 2, figsize=(10, 7.5))
    a = ax[0, 0]
    a.plot(n, [r["seconds_per_mapping_image"] for r in rows], "o-k", label="total")
    for k in STAGES:
        a.plot(n, [r["seconds_per_mapping_image_per_stage"][k] for r in rows], ".--", label=k)
    a.set_ylabel("map build s per mapping image")
    a = ax[0, 1]
    a.plot(n, [r["ms_per_query"] for r in rows], "o-", label="PRAM")
    a.plot(n, [r["hm_ms_per_query"] for r in rows], "s-", label="HM")
    a.set_yscale("log")
    a.set_ylabel("median ms per query")
    a = ax[1, 0]
    a.plot(n, [r["map_bytes"] / 1e6 for r in rows], "o-", label="PRAM")
    a.plot(n, [r["hierarchical_map_bytes"] / 1e6 for r in rows], "s-", label="HM")
    a.set_yscale("log")
    a.set_ylabel("map MB")
    a = ax[1, 1]
    for key, label, colour in (("0.05m_5deg", "(5 cm, 5°)", "C0"), ("0.25m_2deg", "(25 cm, 2°)", "C2")):
        a.plot(n, [r["recall"][key] for r in rows], "o-", color=colour, label=f"PRAM {label}")
        a.plot(n, [r["hm_recall"][key] for r in rows], "s:", color=colour, label=f"HM {label}")
    a.plot(n, [r["recognition_precision_at_1"] or 0.0 for r in rows], "^--", color="C3", label="PRAM precision@1")
    a.set_ylim(0, 1.05)
    a.set_ylabel("recall / precision@1")
    for a in ax.ravel():
        a.set_xscale("log")
        a.set_xlabel("mapping images")
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.suptitle("scale benchmark: synthetic buildings")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", required=True, help="mapping images per building, comma-separated: 100,400,2000")
    ap.add_argument("--out", required=True, help="folder of the buildings, WORKs and phase results (DIR/N/...)")
    ap.add_argument("--json", required=True, help="OUT.json: the rows of every size")
    ap.add_argument("--seed", type=int, default=0, help="the building's seed (default 0)")
    ap.add_argument("--max-steps", type=int, default=None, help="train exactly this many steps")
    ap.add_argument("--features", default=None, choices=["xfeat", "aliked", "sift"],
                    help="local features of both methods (default: pram map's, XFeat)")
    ap.add_argument("--queries", type=int, default=None, help="queries per building (default max(20, N / 20))")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--texels-per-metre", type=float, default=None, help="texture density (default 320; tests: less)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="a configuration value for `pram map` (repeatable; kept in WORK, so training and "
                         "localization use it too), e.g. pairs.num_neighbors=5")
    ap.add_argument("--rerun", action="store_true", help="measure sizes again whose results are in DIR")
    ap.add_argument("--engine", choices=["local", "ray"], default="local",
                    help="where map, train and localize run (pram's --engine; the HM stays local)")
    ap.add_argument("--ray-address", default=None, help="--engine ray: a running cluster (default: a local Ray)")
    ap.add_argument("--workers", type=int, default=None, help="--engine ray: pram's --workers")
    return ap.parse_args(argv)


def check(args: argparse.Namespace) -> tuple[list[int], dict[int, dict]]:
    """Sizes and their dataset settings; BenchError for bad input."""
    from pram import PramError
    from pram.demo.common import TEXELS_PER_METRE
    from pram.demo.building_dataset import check_size, dataset_settings
    sizes = comma_separated_ints(args.sizes, "--sizes", "numbers of mapping images")
    from pram.config import parse_overrides
    try:
        parse_overrides(args.set)
    except PramError as e:
        raise BenchError(str(e)) from None
    if args.max_steps is not None and args.max_steps < 0:
        raise BenchError(f"--max-steps must be >= 0, not {args.max_steps}")
    if args.engine == "local" and (args.ray_address or args.workers):
        raise BenchError("--ray-address and --workers are for --engine ray")
    if args.workers is not None and args.workers < 1:
        raise BenchError(f"--workers must be >= 1, not {args.workers}")
    for flag, p in (("--out", Path(args.out)), ("--json", Path(args.json))):
        if p.exists() and (p.is_dir() != (flag == "--out")):
            raise BenchError(f"{flag} {p} is {'a file' if flag == '--out' else 'a folder'}")
    texels = TEXELS_PER_METRE if args.texels_per_metre is None else args.texels_per_metre
    settings = {}
    for n in sizes:
        s = dataset_settings(args.seed, n, args.queries, args.width, args.height, texels, 2)
        try:
            check_size(args.seed, n, s["num_queries"], args.width, args.height)
        except PramError as e:
            raise BenchError(f"size {n}: {e}") from None
        settings[n] = s
    return sizes, settings


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["_child"]:
        sys.exit(child_main(argv[1:], {"dataset": _child_dataset}))
    args = parse_args(argv)
    with one_line_errors("scale.py", "finished phases are kept: the same command resumes"):
        sizes, settings = check(args)
        Path(args.out).mkdir(parents=True, exist_ok=True)
        rows = [run_size(n, args, settings[n]) for n in sizes]
    md = table(rows)
    print(md)
    png = Path(args.json).with_suffix(".png")
    png.parent.mkdir(parents=True, exist_ok=True)
    chart(rows, png)
    write_results(args.json, "scale.py", argv, md, {"seed": args.seed, "max_steps": args.max_steps,
                                                     "engine": engine_options(args) or {"name": "local"},
                                                     "sizes": rows},
                  f"\nEngine: {' '.join(engine_flags(args)) or 'local'}\n\n![growth curves]({png.name})\n")


if __name__ == "__main__":
    main()
