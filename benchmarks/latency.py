"""Where a query's time goes, against the feature-extraction floor, on this machine.

    python benchmarks/latency.py WORK DATASET [WORK DATASET ...] [--max-queries N] [--threads T]
                                 [--json OUT.json] [--out docs/benchmarks.md]

For each (WORK, DATASET) pair, one child process loads the localizer (`Localizer.from_work`) and, for
every query image of DATASET, times: image decode (`read_image`), the floor (feature extraction alone,
the same extractor on the same decoded image) and then `Localizer.localize` on that image with its
stages (extraction, recognition, candidate ranking, landmark-wise matching, PnP + RANSAC, refinement).
Floor and localization alternate query by query, so a busy machine slows both alike; the ratio
median total / median floor is the figure to compare. The first query is a warm-up and is not counted.
The child also reports its peak RSS (resource.getrusage) and the recall of the poses it computed.
Prints a markdown table (times are medians over the queries, in ms) and appends it, with the command,
machine and date, to --out.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT / "benchmarks") not in sys.path:  # benchmarks/_common.py, also when the tests load this file
    sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import machine  # noqa: E402
STAGE_COLUMNS = (("decode", "decode"), ("features", "extraction"), ("recognition", "recognition"),
                 ("ranking", "ranking"), ("matching", "matching"), ("pose", "PnP+RANSAC"),
                 ("refinement", "refinement"), ("total", "total"))


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # kB on Linux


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


def measure(work: Path, dataset: Path, max_queries: int | None = None, threads: int | None = None) -> dict:
    """Time every query of `dataset` with the localizer of `work` (in this process); see the module doc."""
    import torch
    from pram.datasets.layout import load_datasets
    from pram.evaluation.metrics import pose_errors, pose_metrics
    from pram.geometry import Pose
    from pram.io_utils import read_image
    from pram.localization.localizer import Localizer

    if threads:
        torch.set_num_threads(int(threads))
    rss_start = peak_rss_mb()
    t0 = time.perf_counter()
    loc = Localizer.from_work(work)
    load_s = time.perf_counter() - t0
    rss_loaded = peak_rss_mb()
    ds = load_datasets([dataset])[0]
    queries = list(ds.queries)
    if max_queries:
        queries = queries[: max_queries + 1]
    if not queries:
        raise SystemExit(f"{dataset} lists no queries")
    rows, estimates = [], {}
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
        rows.append({"name": name, "decode": decode_ms, "floor": floor_ms, **res.timings_ms, "success": res.success})
        if res.success:
            estimates[name] = Pose(res.R, res.t)
    counted = [r["name"] for r in rows]
    metrics = pose_metrics(pose_errors(estimates, ds.poses, counted)) if counted else {}
    med = {k: float(np.median([r.get(k, 0.0) for r in rows])) for k, _ in STAGE_COLUMNS + (("floor", ""),)}
    return {
        "work": str(work), "dataset": str(dataset), "dataset_name": ds.name, "queries": len(rows),
        "localized": int(sum(r["success"] for r in rows)), "recall": metrics.get("recall", {}),
        "median_ms": med, "ratio_total_floor": med["total"] / med["floor"] if med["floor"] > 0 else None,
        "ratio_median_per_query": float(np.median([r["total"] / r["floor"] for r in rows])) if rows else None,
        "load_s": load_s, "peak_rss_mb": peak_rss_mb(), "rss_before_load_mb": rss_start,
        "rss_after_load_mb": rss_loaded, "rss_end_mb": rss_parts_mb(), "torch_threads": torch.get_num_threads(),
        "points3d_stored": loc.map.num_points, "points3d_kept": loc.map.num_points_kept, "descriptor_encoding": getattr(loc.map, "descriptor_encoding", "float16"),
        "per_query": rows,
    }


def run_child(work: Path, dataset: Path, max_queries: int | None, threads: int | None) -> dict:
    """measure() in a fresh process, so the peak RSS is that of one localizer alone."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "m.json"
        cmd = [sys.executable, str(Path(__file__).resolve()), "--child", str(work), str(dataset), "--json", str(out)]
        if max_queries:
            cmd += ["--max-queries", str(max_queries)]
        if threads:
            cmd += ["--threads", str(threads)]
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "src")] + [p for p in [env.get("PYTHONPATH")] if p])
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            tail = proc.stderr.strip().splitlines()[-1:] or ["(no output)"]
            raise SystemExit(f"latency run for {work} failed: {tail[0]}")
        return json.loads(out.read_text())


def table(results: list[dict]) -> str:
    head = (["dataset", "WORK (descriptors)", "queries"] + [c for _, c in STAGE_COLUMNS]
            + ["floor (extraction alone)", "total / floor", "recall 1cm,1° / 2cm,2° / 5cm,5°", "peak RSS (anon at end)"])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in results:
        m = r["median_ms"]
        rec = "/".join(f"{r['recall'][k]:.2f}" if k in r["recall"] else "-"
                       for k in ("0.01m_1deg", "0.02m_2deg", "0.05m_5deg"))
        ratio = r["ratio_total_floor"]
        anon = r["rss_end_mb"].get("RssAnon", float("nan"))
        cells = ([r["dataset_name"], f"{Path(r['work']).name} ({r['descriptor_encoding']})",
                  f"{r['localized']}/{r['queries']}"] + [f"{m[k]:.0f}" for k, _ in STAGE_COLUMNS]
                 + [f"{m['floor']:.0f}", f"{ratio:.2f}x" if ratio else "-", rec,
                    f"{r['peak_rss_mb']:.0f} MB ({anon:.0f})"])
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("pairs", nargs="+", help="WORK DATASET [WORK DATASET ...]")
    ap.add_argument("--max-queries", type=int, default=None, help="time at most this many queries per dataset")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's own)")
    ap.add_argument("--json", default=None, help="write every measurement (per query too) here")
    ap.add_argument("--out", default=None, help="markdown file to append the table to")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if len(args.pairs) % 2:
        ap.error("give WORK DATASET pairs")
    pairs = [(Path(args.pairs[i]), Path(args.pairs[i + 1])) for i in range(0, len(args.pairs), 2)]
    if args.child:
        r = measure(*pairs[0], args.max_queries, args.threads)
        Path(args.json).write_text(json.dumps(r, indent=1))
        return
    for work, ds in pairs:
        if not (work / "map.h5").is_file():
            ap.error(f"{work} has no map.h5")
        if not (ds / "queries.txt").is_file():
            ap.error(f"{ds} is not a dataset (no queries.txt)")
    results = [run_child(w, d, args.max_queries, args.threads) for w, d in pairs]
    text = table(results)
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
    main()
