"""Where a query's time goes, against the feature-extraction floor, on this machine.

    python benchmarks/latency.py WORK DATASET [WORK DATASET ...] [--max-queries N] [--threads T]
                                 [--query-blocks B] [--variant 'NAME:SECTION.KEY=VALUE;...' ...]
                                 [--json OUT.json] [--out docs/benchmarks.md]

For each (WORK, DATASET) pair, one child process loads the localizer (`Localizer.from_work`) and, for
every query image of DATASET, times: image decode (`read_image`), the floor (feature extraction alone,
the same extractor on the same decoded image) and then `Localizer.localize` on that image with its
stages (extraction, recognition, candidate ranking, landmark-wise matching, PnP + RANSAC, refinement).
Floor and localization alternate query by query, so a busy machine slows both alike; the ratio
median total / median floor is the figure to compare. The first query is a warm-up and is not counted.
The child also reports its peak RSS (VmHWM) and the recall of the poses it computed.
Prints a markdown table (times are medians over the queries, in ms; p90 of the total beside its median)
and appends it, with the command, machine and date, to --out.

--variant NAME:KEY=VALUE;KEY=VALUE runs every pair again with these `--set` values on top of the WORK's
own configuration ("as built", the first row of a pair unless --variants-only), e.g.
`--variant 'lm:localizer.pose_backend=pycolmap-lm'`; each further row of a pair also shows how its recall
differs from the pair's first row, and the share of queries on each path: verified by nearest neighbours
(localizer.match_nn_first) and the refinement's passes. --query-blocks B: the queries are every frame of
the dataset's query blocks of B frames (as benchmarks/compare.py --query-blocks), not queries.txt.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT / "benchmarks") not in sys.path:  # benchmarks/_common.py, also when the tests load this file
    sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import machine, one_line_errors, query_block_frames  # noqa: E402

from pram.memory import peak_rss_mb  # noqa: E402
STAGE_COLUMNS = (("decode", "decode"), ("features", "extraction"), ("recognition", "recognition"),
                 ("ranking", "ranking"), ("matching", "matching"), ("pose", "PnP+RANSAC"),
                 ("refinement", "refinement"), ("total", "total"))


def rss_parts_mb() -> dict[str, float]:
    """Current anonymous / file-backed resident memory (Linux /proc; empty elsewhere). A CUDA build of
    torch maps several hundred MB of shared library pages that count in the RSS but are shared."""
    out = {}
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            key, _, val = line.partition(":")
            if key in ("RssAnon", "RssFile"):
                out[key] = int(val.split()[0]) / 1024
    except OSError:
        pass
    return out


def parse_variant(text: str) -> tuple[str, list[str]]:
    """'NAME:KEY=VALUE;KEY=VALUE' -> (NAME, [KEY=VALUE, ...]), the --set items checked against the
    configuration's keys; SystemExit with one line when malformed."""
    from pram import PramError
    from pram.config import config_sections, parse_overrides
    name, sep, items = text.partition(":")
    sets = [i.strip() for i in items.split(";") if i.strip()]
    if not sep or not name.strip() or not sets:
        raise SystemExit(f"--variant takes NAME:SECTION.KEY=VALUE[;...], not {text!r}")
    try:
        parse_overrides(sets, config_sections())
    except (PramError, ValueError) as e:
        raise SystemExit(f"--variant {name}: {e}") from None
    return name.strip(), sets


def measure(work: Path, dataset: Path, max_queries: int | None = None, threads: int | None = None,
            sets: list[str] | None = None, query_blocks: int | None = None) -> dict:
    """Time every query of `dataset` with the localizer of `work` (in this process), its configuration
    with the --set items `sets` on top; see the module doc."""
    import torch
    from pram.config import config_sections, parse_overrides
    from pram.datasets.layout import load_datasets
    from pram.evaluation.metrics import pose_errors, pose_metrics
    from pram.geometry import Pose
    from pram.io_utils import read_image
    from pram.localization.localizer import Localizer
    from pram.pipeline import query_recognition_precision
    from pram.recognition.labels import labelled_points
    from pram.work import WorkDir

    if threads:
        torch.set_num_threads(int(threads))
    rss_start = peak_rss_mb()
    t0 = time.perf_counter()
    wd = WorkDir(work)
    loc_cfg = wd.config()
    if sets:
        loc_cfg = loc_cfg.updated(parse_overrides(sets, config_sections()))
    loc = Localizer.from_work(work, loc_cfg)
    load_s = time.perf_counter() - t0
    rss_loaded = peak_rss_mb()
    ds = load_datasets([dataset])[0]
    queries = query_block_frames(ds, query_blocks) if query_blocks else list(ds.queries)
    if max_queries:
        queries = queries[: max_queries + 1]
    if not queries:
        raise SystemExit(f"{dataset} lists no queries")
    rows, estimates = [], {}
    points = labelled_points(wd)  # precision@1 of every query's labels (outside the timings)
    correct = labelled = 0
    for i, name in enumerate(queries):
        t0 = time.perf_counter()
        image = read_image(ds.image_path(name))
        decode_ms = (time.perf_counter() - t0) * 1000
        t0 = time.perf_counter()
        loc.extractor.extract(image)
        floor_ms = (time.perf_counter() - t0) * 1000
        res = loc.localize(image, ds.cameras[name])
        if i == 0:
            continue  # warm-up
        if name in ds.poses and res.features is not None:
            p = query_recognition_precision(loc, points, res.features, ds, name, loc_cfg,
                                            scene=ds.name if len(loc.map.scene_names) > 1 else None)
            correct, labelled = correct + p["correct"], labelled + p["keypoints"]
        nver = len(res.verification_matches) if res.verification_matches is not None else 0
        rows.append({"name": name, "decode": decode_ms, "floor": floor_ms, **res.timings_ms, "success": res.success,
                     "nearest": res.verified_by_nearest, "passes": res.refine_passes_run,
                     "initial_inliers": res.initial_inliers, "initial_ratio": res.initial_inliers / nver if nver else 0.0})
        if res.success:
            estimates[name] = Pose(res.R, res.t)
    counted = [r["name"] for r in rows]
    errors = pose_errors(estimates, ds.poses, counted) if counted else {}
    metrics = pose_metrics(errors) if counted else {}
    for r in rows:
        r["error_m"], r["error_deg"] = (float(e) for e in errors[r["name"]])
    med = {k: float(np.median([r.get(k, 0.0) for r in rows])) for k, _ in STAGE_COLUMNS + (("floor", ""),)}
    done = [r for r in rows if r["success"]]
    passes = np.bincount([r["passes"] for r in done], minlength=2) if done else np.zeros(2, int)
    return {
        "work": str(work), "dataset": str(dataset), "dataset_name": ds.name, "queries": len(rows),
        "sets": list(sets or []), "query_blocks": query_blocks,
        "p90_total_ms": float(np.percentile([r["total"] for r in rows], 90)) if rows else None,
        "share_verified_by_nearest": float(np.mean([r["nearest"] for r in done])) if done else None,
        "refine_passes_histogram": {int(k): int(v) for k, v in enumerate(passes) if v},
        "first_pose_support": first_pose_support(done),
        "localized": int(sum(r["success"] for r in rows)), "recall": metrics.get("recall", {}),
        "recognition_precision_at_1": correct / labelled if labelled else None,
        "median_ms": med, "ratio_total_floor": med["total"] / med["floor"] if med["floor"] > 0 else None,
        "ratio_median_per_query": float(np.median([r["total"] / r["floor"] for r in rows])) if rows else None,
        "load_s": load_s, "peak_rss_mb": peak_rss_mb(), "rss_before_load_mb": rss_start,
        "rss_after_load_mb": rss_loaded, "rss_end_mb": rss_parts_mb(), "torch_threads": torch.get_num_threads(),
        "points3d_stored": loc.map.num_points, "points3d_kept": loc.map.num_points_kept, "descriptor_encoding": getattr(loc.map, "descriptor_encoding", "float16"),
        "per_query": rows,
    }


def first_pose_support(rows: list[dict], right: tuple[float, float] = (0.05, 5.0)) -> dict:
    """The verified (first) pose's inlier count and inlier ratio, median and 10th percentile, over the
    localized queries whose final pose is right (within `right`: metres, degrees) and those it is not:
    what an adaptive refinement could decide on."""
    out = {}
    for kind in ("right", "wrong"):
        sel = [r for r in rows if (r["error_m"] <= right[0] and r["error_deg"] <= right[1]) == (kind == "right")]
        inl = [r["initial_inliers"] for r in sel]
        ratio = [r["initial_ratio"] for r in sel]
        out[kind] = {"queries": len(sel),
                     **({"inliers_median": float(np.median(inl)), "inliers_p10": float(np.percentile(inl, 10)),
                         "ratio_median": float(np.median(ratio)), "ratio_p10": float(np.percentile(ratio, 10))}
                        if sel else {})}
    return out


def run_child(work: Path, dataset: Path, max_queries: int | None, threads: int | None,
              variant: tuple[str, list[str]] | None = None, query_blocks: int | None = None) -> dict:
    """measure() in a fresh process, so the peak RSS is that of one localizer alone."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "m.json"
        cmd = [sys.executable, str(Path(__file__).resolve()), "--child", str(work), str(dataset), "--json", str(out)]
        if max_queries:
            cmd += ["--max-queries", str(max_queries)]
        if threads:
            cmd += ["--threads", str(threads)]
        if query_blocks:
            cmd += ["--query-blocks", str(query_blocks)]
        if variant:
            cmd += ["--variant", f"{variant[0]}:" + ";".join(variant[1])]
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "src")] + [p for p in [env.get("PYTHONPATH")] if p])
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            tail = proc.stderr.strip().splitlines()[-1:] or ["(no output)"]
            raise SystemExit(f"latency run for {work} failed: {tail[0]}")
        r = json.loads(out.read_text())
        r["variant"] = variant[0] if variant else "as built"
        return r


def paths(r: dict) -> str:
    """The share of localized queries verified by nearest neighbours and by passes of the refinement."""
    hist = r.get("refine_passes_histogram") or {}
    total = sum(hist.values())
    if not total:
        return "-"
    nearest = r.get("share_verified_by_nearest") or 0.0
    passes = " ".join(f"{k}p {v / total:.0%}" for k, v in sorted(hist.items(), key=lambda kv: int(kv[0])))
    return f"NN {nearest:.0%}; {passes}"


def table(results: list[dict]) -> str:
    keys = ("0.01m_1deg", "0.02m_2deg", "0.05m_5deg")
    head = (["dataset", "WORK (descriptors)", "variant", "queries"] + [c for _, c in STAGE_COLUMNS]
            + ["p90 total", "floor (extraction alone)", "total / floor", "recall 1cm,1° / 2cm,2° / 5cm,5°",
               "recall - first row", "precision@1", "paths", "peak RSS (anon at end)"])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    built: dict[tuple[str, str], dict] = {}
    for r in results:
        m = r["median_ms"]
        rec = "/".join(f"{r['recall'][k]:.2f}" if k in r["recall"] else "-" for k in keys)
        key = (r["work"], r["dataset"])
        ref = built.setdefault(key, r)  # the pair's first row: as built, or the first variant
        delta = "-" if ref is r else "/".join(
            f"{r['recall'].get(k, 0) - ref['recall'].get(k, 0):+.3f}" for k in keys)
        ratio = r["ratio_total_floor"]
        anon = r["rss_end_mb"].get("RssAnon", float("nan"))
        p90 = r.get("p90_total_ms")
        cells = ([r["dataset_name"], f"{Path(r['work']).name} ({r['descriptor_encoding']})", r.get("variant", "as built"),
                  f"{r['localized']}/{r['queries']}"] + [f"{m[k]:.0f}" for k, _ in STAGE_COLUMNS]
                 + [f"{p90:.0f}" if p90 is not None else "-", f"{m['floor']:.0f}", f"{ratio:.2f}x" if ratio else "-",
                    rec, delta, f"{r['recognition_precision_at_1']:.3f}" if r.get("recognition_precision_at_1") is not None
                    else "-", paths(r), f"{r['peak_rss_mb']:.0f} MB ({anon:.0f})"])
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def support_table(results: list[dict]) -> str:
    """The verified pose's support (first_pose_support) per row: right poses against wrong ones."""
    head = ["dataset", "variant", "right: queries", "inliers median / p10", "inlier ratio median / p10",
            "wrong: queries", "inliers median / p10", "inlier ratio median / p10"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in results:
        cells = [r["dataset_name"], r.get("variant", "as built")]
        for kind in ("right", "wrong"):
            s = (r.get("first_pose_support") or {}).get(kind, {"queries": 0})
            cells += [str(s["queries"])] + ([f"{s['inliers_median']:.0f} / {s['inliers_p10']:.0f}",
                                             f"{s['ratio_median']:.2f} / {s['ratio_p10']:.2f}"]
                                            if s["queries"] else ["-", "-"])
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("pairs", nargs="+", help="WORK DATASET [WORK DATASET ...]")
    ap.add_argument("--max-queries", type=int, default=None, help="time at most this many queries per dataset")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's own)")
    ap.add_argument("--query-blocks", type=int, default=None, metavar="B",
                    help="every frame of the query blocks of B frames as queries (see benchmarks/compare.py)")
    ap.add_argument("--variant", action="append", default=[], metavar="NAME:KEY=VALUE;...",
                    help="also run every pair with these --set values (repeatable)")
    ap.add_argument("--variants-only", action="store_true",
                    help="run only the variants (recall changes then against the first variant)")
    ap.add_argument("--json", default=None, help="write every measurement (per query too) here")
    ap.add_argument("--out", default=None, help="markdown file to append the table to")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if len(args.pairs) % 2:
        ap.error("give WORK DATASET pairs")
    pairs = [(Path(args.pairs[i]), Path(args.pairs[i + 1])) for i in range(0, len(args.pairs), 2)]
    variants = [parse_variant(v) for v in args.variant]
    if args.query_blocks is not None and args.query_blocks < 1:
        ap.error("--query-blocks takes a number >= 1")
    if args.child:
        sets = variants[0][1] if variants else None
        r = measure(*pairs[0], args.max_queries, args.threads, sets, args.query_blocks)
        Path(args.json).write_text(json.dumps(r, indent=1))
        return
    for work, ds in pairs:
        if not (work / "map.h5").is_file():
            ap.error(f"{work} has no map.h5")
        if not (ds / "queries.txt").is_file():
            ap.error(f"{ds} is not a dataset (no queries.txt)")
    if args.variants_only and not variants:
        ap.error("--variants-only needs at least one --variant")
    runs = variants if args.variants_only else [None, *variants]
    results = [run_child(w, d, args.max_queries, args.threads, v, args.query_blocks) for w, d in pairs for v in runs]
    text = table(results) + "\n\nThe verified pose's support, for final poses right (within 5 cm, 5°) and wrong:\n\n" \
        + support_table(results)
    print(text)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    if args.out:
        cmd = "python benchmarks/latency.py " + " ".join(sys.argv[1:] if argv is None else argv)
        threads = ", ".join(sorted({str(r["torch_threads"]) for r in results}))
        with open(args.out, "a") as f:
            f.write(f"\n### Latency per stage vs the extraction floor, {datetime.date.today()}\n\n"
                    f"Command: `{cmd}`  \nMachine: {machine()}, torch threads {threads}\n\n{text}\n")


if __name__ == "__main__":
    with one_line_errors("latency.py", "nothing written"):
        main()
