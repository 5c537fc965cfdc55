"""One multi-scene map of several datasets against each dataset's own map (issue 33: the paper's one
recognizer for all scenes).

    python benchmarks/union.py [DATASET...] --work DIR --json OUT.json [--max-steps N] [--max-minutes M]
        [--features NAME] [--tolerance 0.02]

Without datasets: every dataset of ../shared/data. Each dataset is mapped, trained and localized on its
own (WORK/own/<name>), then all of them as one multi-scene map with one recognizer over every scene's
landmarks (WORK/union), each as `pram run` does it (the datasets' preset, the default training schedule
unless --max-steps / --max-minutes say otherwise). Each dataset's queries are then evaluated on both:
recall at every threshold of EvalConfig on its own map and on the union, and the difference. A dataset
holds on the union when none of its recalls falls by more than --tolerance (the issue's 0.02).

A WORK whose run.json exists is read back, not run again: an interrupted benchmark continues with the
next map. OUT.json holds {"own": {name: metrics}, "union": metrics, "datasets": [{"name", "queries",
"own": recall, "union": recall, "drop": {...}, "holds"}]}; OUT.md the table, with the command, machine
and date.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT / "benchmarks") not in sys.path:  # benchmarks/_common.py, also when the tests load this file
    sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import BenchError, one_line_errors, shared_datasets, write_results  # noqa: E402


def run_map(datasets: list[Path], work: Path, features: str | None, max_steps: int | None,
            max_minutes: float | None) -> dict:
    """`pram run` of the datasets into WORK (one map of them all); its metrics, kept in WORK/run.json."""
    from pram.datasets.layout import load_datasets
    from pram.io_utils import atomic_path
    from pram.pipeline import config_for, run_pram
    done = work / "run.json"
    if done.is_file():
        return json.loads(done.read_text())
    sets = load_datasets(datasets)
    cfg = config_for(sets)
    if features:
        cfg = cfg.updated({"features": {"name": features}})
    metrics = run_pram(sets, work, cfg, max_minutes=max_minutes, max_steps=max_steps, force=True)
    with atomic_path(done) as tmp:
        tmp.write_text(json.dumps(metrics, indent=1, default=str))
    return metrics


def scene_recall(work: Path, datasets: list[Path]) -> dict[str, dict]:
    """Per dataset of a (multi-scene) WORK: its queries' recall and median errors from WORK/poses.txt."""
    from pram.datasets.layout import load_datasets
    from pram.evaluation.metrics import pose_errors, pose_metrics
    from pram.posefile import read_poses
    from pram.work import WorkDir
    wd = WorkDir(work)
    est = read_poses(wd.poses)
    thresholds = wd.config().evaluation.thresholds
    out = {}
    for ds in load_datasets(datasets):
        gt = {ds.prefix + n: p for n, p in ds.poses.items()}
        queries = [ds.prefix + q for q in ds.queries]
        out[ds.name] = {"queries": len(queries), **pose_metrics(pose_errors(est, gt, queries), thresholds)}
    return out


def compare_recalls(own: dict, union: dict, tolerance: float) -> dict:
    """One dataset's row from its own map's metrics and its share of the union's (scene_recall): both
    recalls, the drop own - union per threshold, and whether it holds."""
    drop = {k: own["recall"][k] - union["recall"][k] for k in own["recall"]}
    return {"queries": union["queries"], "own": own["recall"], "union": union["recall"], "drop": drop,
            "own_median": [own["median_translation_m"], own["median_rotation_deg"]],
            "union_median": [union["median_translation_m"], union["median_rotation_deg"]],
            "holds": all(d <= tolerance + 1e-9 for d in drop.values())}


def table(rows: list[dict], own: dict, union: dict) -> str:
    keys = list(rows[0]["own"])
    head = "| dataset | queries | map | " + " | ".join(k.replace("m_", " m, ").replace("deg", "°") for k in keys) \
        + " | median error | landmarks | training steps | holds |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]

    def err(m):
        return f"{100 * m[0]:.2f} cm, {m[1]:.2f}°"
    for r in rows:
        o = own[r["name"]]
        lines.append(f"| {r['name']} | {r['queries']} | own | " + " | ".join(f"{r['own'][k]:.2f}" for k in keys)
                     + f" | {err(r['own_median'])} | {o['map']['landmarks']} | {o['training'].get('steps', '-')} | |")
        lines.append("| | | union | " + " | ".join(f"{r['union'][k]:.2f} ({r['union'][k] - r['own'][k]:+.2f})" for k in keys)
                     + f" | {err(r['union_median'])} | {union['map']['landmarks']} | "
                     f"{union['training'].get('steps', '-')} | {'yes' if r['holds'] else 'no'} |")
    return "\n".join(lines)


def summary_lines(own: dict, union: dict) -> str:
    def line(name, m):
        p = m.get("recognition_precision_at_1")
        return (f"- {name}: {m['map']['landmarks']} landmarks, {m['map_bytes']:,} map bytes, training "
                f"{m['training'].get('steps', '-')} steps in {m.get('training_s', 0) / 60:.1f} min "
                f"(stopped by {m['training'].get('stopped_by', '-')}), precision@1 "
                + (f"{p:.3f}" if p is not None else "-") + f", {m['timing_ms']['total']:.0f} ms per query")
    return "\n".join([line(f"own map of {n}", m) for n, m in own.items()] + [line("union", union)])


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("datasets", nargs="*", help="dataset folders (default: every dataset of ../shared/data)")
    ap.add_argument("--work", required=True)
    ap.add_argument("--json", required=True, help="OUT.json (and OUT.md beside it)")
    ap.add_argument("--max-steps", type=int, default=None, help="train exactly this many steps per map")
    ap.add_argument("--max-minutes", type=float, default=None,
                    help="cap on each map's training (default: TrainConfig.max_minutes)")
    ap.add_argument("--features", default=None, choices=["xfeat", "aliked", "sift"])
    ap.add_argument("--tolerance", type=float, default=0.02, help="largest recall drop on the union that holds")
    args = ap.parse_args(argv)
    with one_line_errors("union.py", "finished maps are kept: the same command continues"):
        run(args, argv)


def check(args) -> list[Path]:
    """The datasets, checked before any work: at least two, distinct folder names, each a valid dataset."""
    from pram.datasets.layout import load_datasets
    datasets = [Path(d) for d in args.datasets] or shared_datasets()
    if len(datasets) < 2:
        raise BenchError("a union needs at least two datasets")
    names = [d.name for d in datasets]
    if len(set(names)) != len(names):
        raise BenchError(f"two datasets share a folder name: {', '.join(sorted({n for n in names if names.count(n) > 1}))}")
    if args.tolerance < 0:
        raise BenchError(f"--tolerance must be >= 0, not {args.tolerance}")
    load_datasets(datasets)  # a missing folder or a broken list: its own one-line error
    return datasets


def run(args, argv: list[str]) -> None:
    datasets = check(args)
    work = Path(args.work)
    own = {}
    for d in datasets:
        print(f"== own map of {d.name}", flush=True)
        own[d.name] = run_map([d], work / "own" / d.name, args.features, args.max_steps, args.max_minutes)
    print(f"== union of {len(datasets)} datasets", flush=True)
    union = run_map(datasets, work / "union", args.features, args.max_steps, args.max_minutes)
    per_union = scene_recall(work / "union", datasets)
    rows = [{"name": d.name, **compare_recalls(own[d.name], per_union[d.name], args.tolerance)} for d in datasets]
    md = table(rows, own, union)
    tail = (f"\n{summary_lines(own, union)}\n\nholds: no recall of the dataset falls by more than "
            f"{args.tolerance} on the union; every dataset holds: "
            f"{'yes' if all(r['holds'] for r in rows) else 'no'}\n")
    print(md + tail)
    write_results(args.json, "union.py", argv, md,
                  {"tolerance": args.tolerance, "own": own, "union": union, "datasets": rows,
                   "all_hold": all(r["holds"] for r in rows)}, tail)


if __name__ == "__main__":
    main()
