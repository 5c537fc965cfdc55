"""PRAM vs the hierarchical method (HM) on the same data, features and machine, in one process run.

    python benchmarks/compare.py [DATASET_GROUP...] --work /tmp/bench [--max-steps N] [--max-minutes CAP] [--out docs/bench.md]
        [--reuse]

Training runs as `pram run` trains (TrainConfig: a 10,000-step schedule or a validation plateau, 30
minutes as a cap) unless --max-steps / --max-minutes say otherwise.

A DATASET_GROUP is a dataset folder or several joined by '+', mapped as one multi-scene map. Without
arguments: every dataset of ../shared/data, the Strecha scenes as one group. Prints a markdown table
(recall, median errors, time per stage, map bytes and the PRAM/HM ratio, training time) and writes it,
with the command, machine and date, to --out; a PNG chart of accuracy vs time vs map size beside it.

--query-blocks B: also localize every frame of the datasets' query blocks (frames numbered by the digits
in their names, cut into blocks of B; a block that holds a listed query is a query block), from a list
this script writes to WORK/query_blocks.txt; on 7scenes-redkitchen-a, B = 50 gives the 250 frames of the
odd blocks, five times the listed queries and none a neighbour in time of a mapping frame. Both methods,
the same map, reported as a row of their own.

--reuse: a group whose WORK holds a finished map and recognizer (from an earlier run of this script)
is not mapped and trained again: both methods localize and are evaluated again, side by side in this
run, with the current code (the training columns are those of the run that trained the recognizer).
"""
from __future__ import annotations

import argparse
import datetime
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT / "benchmarks") not in sys.path:  # benchmarks/_common.py, also when the tests load this file
    sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import machine, one_line_errors, query_block_datasets, shared_datasets  # noqa: E402


def default_groups() -> list[list[Path]]:
    sets = shared_datasets()
    strecha = [p for p in sets if p.name.startswith("strecha-")]
    groups = [[p] for p in sets if not p.name.startswith("strecha-")]
    if strecha:
        groups.insert(1, strecha)
    return groups


def group_name(group: list[Path]) -> str:
    return "+".join(p.name for p in group) if len(group) < 3 else f"{group[0].name.split('-')[0]} ({len(group)} scenes)"


def relocalize_pram(datasets, work: Path) -> dict:
    """PRAM's metrics as run_pram reports them, from WORK's finished map and recognizer (not rebuilt)."""
    import json
    from pram.pipeline import add_run_metrics, localize_and_evaluate
    from pram.work import WorkDir
    wd = WorkDir(work)
    cfg = wd.config()
    metrics, results, _ = localize_and_evaluate(wd, datasets, cfg)
    st = json.loads((work / "map_stats.json").read_text())
    train = json.loads((work / "training_summary.json").read_text())
    previous = json.loads((work / "compare.json").read_text())["pram"] if (work / "compare.json").is_file() else {}
    add_run_metrics(metrics, results, st, train, cfg, previous.get("map_build_s"),
                    previous.get("training_s", 60 * train["train_minutes"]))
    metrics["reused_map_and_recognizer"] = True
    return metrics


def run_query_blocks(group: list[Path], work: Path, block: int, hm: bool = True) -> dict:
    """PRAM and HM over every frame of the query blocks, on the group's finished map (WORK/compare.json's
    "query_blocks"); the pose files of this run are WORK/poses_query_blocks*.txt."""
    import json
    import shutil
    from pram.baseline.hierarchical import HierarchicalLocalizer
    from pram.baseline.run import ensure_reference_map, evaluate_hierarchical
    from pram.datasets.layout import load_datasets
    from pram.pipeline import localize_and_evaluate
    from pram.work import WorkDir
    saved = json.loads((work / "compare.json").read_text())
    if "query_blocks" in saved and saved["query_blocks"].get("block") == block \
            and (saved["query_blocks"].get("hierarchical") is not None or not hm):
        return saved["query_blocks"]
    datasets = query_block_datasets(load_datasets(group), block, work)
    wd = WorkDir(work)
    keep = {p: p.with_suffix(".listed.txt") for p in (wd.poses, wd.poses_hierarchical) if p.is_file()}
    for p, k in keep.items():
        shutil.copy2(p, k)
    pram, _, _ = localize_and_evaluate(wd, datasets, wd.config())
    shutil.move(wd.poses, work / "poses_query_blocks.txt")
    if hm:
        loc_cfg, _ = ensure_reference_map(datasets, wd)
        hm = evaluate_hierarchical(HierarchicalLocalizer.from_work(wd, loc_cfg), datasets, wd)
        shutil.move(wd.poses_hierarchical, work / "poses_query_blocks_hierarchical.txt")
    else:
        hm = None
    for p, k in keep.items():
        shutil.move(k, p)
    pram.update({"map_bytes": saved["pram"]["map_bytes"], "training_s": saved["pram"].get("training_s", 0)})
    out = {"block": block, "num_frames": pram["num_queries"], "pram": pram, "hierarchical": hm}
    saved["query_blocks"] = out
    (work / "compare.json").write_text(json.dumps(saved, indent=1, default=str))
    return out


def run_group(group: list[Path], work: Path, max_minutes: float | None, features: str | None = None,
              rerun: bool = False, max_steps: int | None = None, reuse: bool = False) -> dict:
    """PRAM then HM on the same reference map; the pair is kept in WORK/compare.json and read back from
    there by a later run (unless rerun or reuse), so an interrupted benchmark continues with the next
    group. reuse: a finished map and recognizer in WORK are localized with again, not rebuilt."""
    import json
    from pram.baseline.run import run_baseline
    from pram.datasets.layout import load_datasets
    from pram.pipeline import config_for, run_pram
    if (work / "compare.json").is_file() and not (rerun or reuse):
        return json.loads((work / "compare.json").read_text())
    datasets = load_datasets(group)
    finished = all((work / f).is_file() for f in ("map.h5", "recognizer.pt", "map_stats.json", "training_summary.json"))
    if reuse and finished:
        pram = relocalize_pram(datasets, work)
    else:
        cfg = config_for(datasets)
        if features:
            cfg = cfg.updated({"features": {"name": features}})
        pram = run_pram(datasets, work, cfg, max_minutes=max_minutes, max_steps=max_steps, force=True)
    hm = run_baseline([str(p) for p in group], work, features=features)
    out = {"pram": pram, "hierarchical": hm}
    (work / "compare.json").write_text(json.dumps(out, indent=1, default=str))
    return out


def table(rows: list[tuple[str, dict]]) -> str:
    head = ("| dataset | method | recall 1cm/1° | 2cm/2° | 5cm/5° | 25cm/2° | 50cm/5° | median err | features | recog./retr. | matching "
            "| pose | refine | total | map bytes | PRAM/HM map | PRAM/HM time | training |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for name, r in rows:
        p, h = r["pram"], r["hierarchical"]
        for label, m in (("PRAM", p), ("HM", h)):
            if m is None:
                continue
            t = m["timing_ms"]
            rec = m["recall"]
            ratio_map = f"{100 * p['map_bytes'] / h['map_bytes']:.1f} %" if label == "PRAM" and h else ""
            ratio_t = f"{p['timing_ms']['total'] / h['timing_ms']['total']:.2f}" if label == "PRAM" and h else ""
            train = f"{m.get('training_s', 0) / 60:.1f} min" if label == "PRAM" else "-"
            lines.append(
                f"| {name} | {label} | {rec.get('0.01m_1deg', float('nan')):.2f} | {rec.get('0.02m_2deg', float('nan')):.2f} "
                f"| {rec['0.05m_5deg']:.2f} | {rec['0.25m_2deg']:.2f} | {rec['0.5m_5deg']:.2f} "
                f"| {100 * m['median_translation_m']:.2f} cm, {m['median_rotation_deg']:.2f}° "
                f"| {t['features']:.0f} | {t['recognition']:.0f} | {t['matching']:.0f} | {t['pose']:.0f} "
                f"| {t['refinement']:.0f} | {t['total']:.0f} | {m['map_bytes']:,} | {ratio_map} | {ratio_t} | {train} |")
    return "\n".join(lines)


def chart(rows: list[tuple[str, dict]], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for i, (name, r) in enumerate(rows):
        for label, marker in (("pram", "o"), ("hierarchical", "s")):
            m = r[label]
            if m is None:
                continue
            ax.scatter(m["timing_ms"]["total"], m["recall"]["0.25m_2deg"], s=30 + m["map_bytes"] / 2e5,
                       marker=marker, color=f"C{i}", alpha=0.7, label=f"{name} {label}")
    ax.set_xscale("log")
    ax.set_xlabel("median time per query (ms)")
    ax.set_ylabel("recall at (25 cm, 2°)")
    ax.set_title("accuracy vs time (marker area ~ map bytes)")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.savefig(path, dpi=110, bbox_inches="tight")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("groups", nargs="*", help="dataset folders; join several with '+' for one multi-scene map")
    ap.add_argument("--work", default="/tmp/pram-bench")
    ap.add_argument("--max-minutes", type=float, default=None,
                    help="cap on the recognizer's training per map (default: TrainConfig.max_minutes, 30)")
    ap.add_argument("--max-steps", type=int, default=None,
                    help="train exactly this many steps (default: the 10,000-step schedule or a plateau)")
    ap.add_argument("--features", default=None, choices=["xfeat", "aliked", "sift"],
                    help="features of both methods (default: the datasets' preset, XFeat)")
    ap.add_argument("--rerun", action="store_true", help="run groups again that have WORK/<group>/compare.json")
    ap.add_argument("--reuse", action="store_true",
                    help="localize again with a group's finished map and recognizer instead of rebuilding them")
    ap.add_argument("--query-blocks", type=int, default=None, metavar="B",
                    help="also every frame of the query blocks of B frames (7scenes-redkitchen-a: 50)")
    ap.add_argument("--query-blocks-pram-only", action="store_true",
                    help="--query-blocks for PRAM alone (the HM takes ~35 min for 7Scenes' 250 frames)")
    ap.add_argument("--out", default=None, help="markdown file to append the results to")
    args = ap.parse_args()
    groups = [[Path(x) for x in g.split("+")] for g in args.groups] if args.groups else default_groups()
    rows = []
    for g in groups:
        name = group_name(g)
        print(f"== {name}", flush=True)
        work = Path(args.work) / name.replace(" ", "_")
        rows.append((name, run_group(g, work, args.max_minutes, args.features, args.rerun, args.max_steps,
                                     args.reuse)))
        if args.query_blocks:
            qb = run_query_blocks(g, work, args.query_blocks, hm=not args.query_blocks_pram_only)
            rows.append((f"{name}, every frame of its query blocks ({qb['num_frames']})", qb))
    md = table(rows)
    print(md)
    if args.out:
        out = Path(args.out)
        png = out.with_name(out.stem + "_chart.png")
        chart(rows, png)
        cmd = "python benchmarks/compare.py " + " ".join(sys.argv[1:])
        with open(out, "a") as f:
            f.write(f"\n### PRAM vs HM, {datetime.date.today()}\n\nCommand: `{cmd}`  \nMachine: {machine()}\n\n"
                    f"{md}\n\nTimes are medians per query in ms. ![chart]({png.name})\n")


if __name__ == "__main__":
    with one_line_errors("compare.py", "stopped"):
        main()
