"""Cost model: the hours of a map and its recognizer for N mapping images on K machines, from the rows of
benchmarks/scale.py (README, "Large places on a cluster"; docs/benchmarks.md, "Scale benchmark").

    python benchmarks/cost_model.py --local scale.json [--ray scale-ray.json] [--machines 1,2,4,8,16]
        [--sizes 2000,6697] [--json OUT.json]

From the rows of the local engine (--local; two sizes or more for the growth of the serial stages):
  parallel  (Ray tasks on K machines) extraction seconds per image, pairs per image and matching seconds
            per pair, each from the largest measured size;
  serial    (on the machine pram runs on) pairs selection, reconstruction (triangulation), landmarks
            (clustering, VRFs, pruning), the rest of the map's total, and the training data: each a fit
            t = a * N^b through the measured sizes (least squares in log-log; one size: b = 1, and the
            output says so);
  training  seconds per step (fitted the same way) and the step count of the largest measured size (the
            step budget is max_steps or the horizon, not N); DDP over K machines keeps the steps and
            divides a step's compute by K;
  queries   ms per query (fitted the same way; one query's latency does not depend on K, the batch
            throughput of `pram localize --engine ray` grows with K: K * 1000 / ms).
With --ray (scale.py --engine ray rows), for the largest size measured on both engines on the same CPU
count: the Ray overhead per stage, ray_seconds / local_seconds - 1, applied to the parallel stages; and,
if that Ray run trained on more than one DDP worker (its --workers), the overhead of a DDP step. Without
them these overheads are 0, and the output says they are assumed.

Each machine is taken to be like the measured one. Per requested size N and machine count K:
  map hours = serial(N) + (1 + overhead) * parallel(N) / K,
  training hours = data(N) + steps * step(N) * (1 + DDP overhead) / K,
the total and the share of it that is serial (Amdahl: it grows with K). Prints the per-unit costs with
their source and a markdown table; --json writes OUT.json and OUT's .md. Bad input is one line
`cost_model.py: error: ...` (exit 1).
"""
from __future__ import annotations

import argparse
import json
import math
import re
import sys
from pathlib import Path
from typing import NamedTuple

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT / "benchmarks") not in sys.path:  # benchmarks/_common.py, also when the tests load this file
    sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import BenchError, comma_separated_ints, one_line_errors, write_results  # noqa: E402

STAGES = ("features", "pairs", "matching", "reconstruction", "landmarks")
PARALLEL = ("features", "matching")
SERIAL = ("pairs", "reconstruction", "landmarks", "other")  # other: the map's total minus its stages


class Fit(NamedTuple):
    """t = a * N^b through the measured (N, t) with t > 0 (a NamedTuple: the tests load this file
    without a module of its own, where a dataclass cannot be made)."""
    a: float
    b: float
    sizes: list[int]
    note: str

    def __call__(self, n: float) -> float:
        return self.a * n ** self.b

    def text(self) -> str:
        return f"{self.a:.3g} * N^{self.b:.2f}"


def fit_power(points: list[tuple[int, float]]) -> Fit:
    """Least squares of log t = log a + b log N; one size: b = 1; no t > 0: t = 0."""
    pts = sorted((n, t) for n, t in points if t > 0)
    sizes = sorted({n for n, _ in pts})
    if not pts:
        return Fit(0.0, 0.0, [], "0 at every measured size")
    if len(sizes) == 1:
        return Fit(sum(t for _, t in pts) / len(pts) / sizes[0], 1.0, sizes, "one size: b = 1 assumed")
    xs, ys = [math.log(n) for n, _ in pts], [math.log(t) for _, t in pts]
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    b = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sum((x - mx) ** 2 for x in xs)
    return Fit(math.exp(my - b * mx), b, sizes, "least squares in log-log")


# input ---------------------------------------------------------------------------------------
def load_rows(path: str, flag: str, engine: str) -> tuple[dict, list[dict]]:
    """The record of a scale.py OUT.json and its rows (by size) of `engine`; BenchError otherwise."""
    p = Path(path)
    if not p.is_file():
        raise BenchError(f"{flag} {path}: no such file")
    try:
        record = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise BenchError(f"{flag} {path}: not JSON ({e})") from None
    if not isinstance(record, dict) or not isinstance(record.get("sizes"), list):
        raise BenchError(f"{flag} {path} has no `sizes` (not an OUT.json of benchmarks/scale.py)")
    if not record["sizes"]:
        raise BenchError(f"{flag} {path}: `sizes` has no row (the model needs one size, two to fit growth)")
    rows = []
    for r in record["sizes"]:
        try:
            n, st = int(r["mapping_images"]), r["map_seconds_per_stage"]
            row = {"n": n, "stages": {k: float(st[k]) for k in STAGES}, "total": float(r["map_seconds"]),
                   "pairs": int(r["map_counts"]["pairs"]), "steps": int(r["train_steps"]),
                   "train_s": 60 * float(r["train_minutes"]), "data_s": float(r.get("train_data_seconds") or 0),
                   "ms_per_query": float(r["ms_per_query"]), "engine": r.get("engine") or {"engine": "local"}}
        except (KeyError, TypeError, ValueError) as e:
            raise BenchError(f"{flag} {path}: a row without {e} (not a row of benchmarks/scale.py)") from None
        if n <= 0:
            raise BenchError(f"{flag} {path}: a row of {n} mapping images")
        if row["engine"].get("engine") != engine:
            raise BenchError(f"{flag} {path}: size {n} was mapped on the {row['engine'].get('engine')} engine, "
                             f"not {engine}")
        rows.append(row)
    if len({r["n"] for r in rows}) != len(rows):
        raise BenchError(f"{flag} {path}: a size is measured twice")
    return record, sorted(rows, key=lambda r: r["n"])


def machine_cores(record: dict) -> int | None:
    """The core count of the machine line write_results records ('x86_64, 2 cores, ...')."""
    m = re.search(r"(\d+) cores", str(record.get("machine", "")))
    return int(m.group(1)) if m else None


# the model -----------------------------------------------------------------------------------
def ray_overheads(local: list[dict], cores: int | None, ray_record: dict, ray: list[dict],
                  path: str) -> dict:
    """Per stage ray / local - 1 at the largest size on both engines; the DDP step's if it had workers > 1."""
    by_n = {r["n"]: r for r in local}
    common = [r for r in ray if r["n"] in by_n]
    if not common:
        raise BenchError(f"--ray {path}: no size of it is measured locally ({', '.join(str(r['n']) for r in ray)} "
                         f"against {', '.join(map(str, by_n))})")
    r = common[-1]
    loc = by_n[r["n"]]
    cpus = r["engine"].get("cpus")
    if cores is not None and cpus is not None and int(cpus) != cores:
        raise BenchError(f"--ray {path}: size {r['n']} ran on {cpus:g} CPUs, the local rows on {cores} cores "
                         f"(the overhead needs the same CPU count)")
    stages = {k: r["stages"][k] / loc["stages"][k] - 1 for k in STAGES if loc["stages"][k] > 0}
    workers = int((ray_record.get("engine") or {}).get("workers") or 1)  # scale.py's --workers: train's DDP
    ddp = None
    if workers > 1 and r["steps"] > 0 and loc["steps"] > 0:
        ddp = (r["train_s"] / r["steps"]) / (loc["train_s"] / loc["steps"]) - 1
    return {"size": r["n"], "cpus": cpus, "stages": stages, "train_workers": workers, "ddp_step": ddp}


def build_model(local: list[dict], cores: int | None, overhead: dict | None) -> dict:
    """Per-unit costs (the largest local size), the serial fits, training, queries and the overheads."""
    big = local[-1]
    n = big["n"]
    trained = [r for r in local if r["steps"] > 0]
    if not trained:
        raise BenchError("--local: no row trained a step (no seconds per step)")
    other = [(r["n"], r["total"] - sum(r["stages"].values())) for r in local]
    serial = {k: fit_power(other if k == "other" else [(r["n"], r["stages"][k]) for r in local]) for k in SERIAL}
    stage_over = (overhead or {}).get("stages", {})
    ddp = (overhead or {}).get("ddp_step")
    return {
        "source_size": n, "local_cores": cores,
        "per_unit": {"extraction_seconds_per_image": big["stages"]["features"] / n,
                     "pairs_per_image": big["pairs"] / n,
                     "matching_seconds_per_pair": big["stages"]["matching"] / big["pairs"] if big["pairs"] else 0.0},
        "serial": serial,
        "train_data": fit_power([(r["n"], r["data_s"]) for r in local]),
        "train_step": fit_power([(r["n"], r["train_s"] / r["steps"]) for r in trained]),
        "train_steps": trained[-1]["steps"], "train_steps_size": trained[-1]["n"],
        "ms_per_query": fit_power([(r["n"], r["ms_per_query"]) for r in local]),
        "overhead": {k: stage_over.get(k, 0.0) for k in PARALLEL},
        "overhead_source": overhead,
        "ddp_overhead": 0.0 if ddp is None else ddp,
        "ddp_measured": ddp is not None,
        "measured_map_seconds": {r["n"]: r["total"] for r in local},
    }


def predict(m: dict, n: int, k: int) -> dict:
    """Hours on K machines for N mapping images, and the serial share (Amdahl)."""
    u, o = m["per_unit"], m["overhead"]
    parallel = {"features": u["extraction_seconds_per_image"] * n,
                "matching": u["pairs_per_image"] * n * u["matching_seconds_per_pair"]}
    map_serial = sum(f(n) for f in m["serial"].values())
    map_parallel = sum((1 + o[s]) * parallel[s] for s in PARALLEL) / k
    data = m["train_data"](n)
    train = data + m["train_steps"] * m["train_step"](n) * (1 + m["ddp_overhead"]) / k
    total = map_serial + map_parallel + train
    ms = m["ms_per_query"](n)
    measured = m["measured_map_seconds"].get(n) if k == 1 else None
    return {"mapping_images": n, "machines": k, "map_hours": (map_serial + map_parallel) / 3600,
            "map_serial_hours": map_serial / 3600, "train_hours": train / 3600, "total_hours": total / 3600,
            "serial_share": (map_serial + data) / total if total else 0.0, "ms_per_query": ms,
            "queries_per_second": k * 1000 / ms if ms else None,
            "measured_local_map_hours": None if measured is None else measured / 3600}


# output --------------------------------------------------------------------------------------
def cpus_text(cpus: float | None) -> str:
    return "?" if cpus is None else f"{cpus:g}"


def fit_src(f: Fit) -> str:
    return f"fit over sizes {', '.join(map(str, f.sizes)) or '-'} ({f.note})"


def costs_table(m: dict) -> str:
    n, u, src = m["source_size"], m["per_unit"], m["overhead_source"]
    lines = ["| cost | value | source |", "|---|---|---|",
             f"| extraction s / image (parallel) | {u['extraction_seconds_per_image']:.4g} | local, size {n} |",
             f"| pairs / image | {u['pairs_per_image']:.4g} | local, size {n} |",
             f"| matching s / pair (parallel) | {u['matching_seconds_per_pair']:.4g} | local, size {n} |"]
    for k, label in (("pairs", "pairs selection"), ("reconstruction", "reconstruction (triangulation)"),
                     ("landmarks", "landmarks (clustering, VRFs, pruning)"), ("other", "rest of the map's total")):
        f = m["serial"][k]
        lines.append(f"| {label} s (serial) | {f.text()} | local, {fit_src(f)} |")
    lines += [f"| training data s (serial) | {m['train_data'].text()} | local, {fit_src(m['train_data'])} |",
              f"| training s / step | {m['train_step'].text()} | local, {fit_src(m['train_step'])} |",
              f"| training steps | {m['train_steps']:,} | local, size {m['train_steps_size']} (kept for every N) |",
              f"| ms / query | {m['ms_per_query'].text()} | local, {fit_src(m['ms_per_query'])} |"]
    for k in PARALLEL:
        where = (f"Ray / local - 1, size {src['size']}, {cpus_text(src['cpus'])} CPUs" if src and k in src["stages"]
                 else "assumed (no --ray row)")
        lines.append(f"| Ray overhead, {k} | {100 * m['overhead'][k]:+.1f} % | {where} |")
    if src:
        rest = ", ".join(f"{k} {100 * v:+.1f} %" for k, v in src["stages"].items() if k not in PARALLEL)
        lines.append(f"| Ray overhead, serial stages (not applied) | {rest or '-'} | Ray / local - 1, size {src['size']} |")
    if m["ddp_measured"]:
        where = f"Ray / local - 1 per step, {src['train_workers']} DDP workers, size {src['size']}"
    else:
        where = "assumed (no --ray run trained on more than one DDP worker)"
    lines.append(f"| DDP overhead per step | {100 * m['ddp_overhead']:+.1f} % | {where} |")
    return "\n".join(lines)


def prediction_table(rows: list[dict]) -> str:
    head = ("| mapping images | machines | map h | of it serial h | training h | total h | serial share "
            "| ms / query | queries / s (batch) | measured map h (local) |")
    lines = [head, "|" + "---|" * 10]
    for r in rows:
        meas = r["measured_local_map_hours"]
        lines.append(f"| {r['mapping_images']:,} | {r['machines']} | {r['map_hours']:.3g} | {r['map_serial_hours']:.3g} "
                     f"| {r['train_hours']:.3g} | {r['total_hours']:.3g} | {100 * r['serial_share']:.1f} % "
                     f"| {r['ms_per_query']:.0f} | {r['queries_per_second'] or 0:.3g} "
                     f"| {'-' if meas is None else f'{meas:.3g}'} |")
    return "\n".join(lines)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--local", required=True, help="OUT.json of benchmarks/scale.py on the local engine")
    ap.add_argument("--ray", default=None, help="OUT.json of benchmarks/scale.py --engine ray (same CPU count)")
    ap.add_argument("--machines", default="1,2,4,8,16", help="machine counts K, comma-separated (default 1,2,4,8,16)")
    ap.add_argument("--sizes", default=None, help="mapping images N to predict, comma-separated (default: the measured)")
    ap.add_argument("--json", default=None, help="OUT.json (and OUT's .md) of the model and its predictions")
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    args = parse_args(argv)
    with one_line_errors("cost_model.py", "nothing written"):
        machines = comma_separated_ints(args.machines, "--machines")
        local_record, local = load_rows(args.local, "--local", "local")
        sizes = comma_separated_ints(args.sizes, "--sizes") if args.sizes else [r["n"] for r in local]
        cores = machine_cores(local_record)
        overhead = None
        if args.ray:
            ray_record, ray = load_rows(args.ray, "--ray", "ray")
            overhead = ray_overheads(local, cores, ray_record, ray, args.ray)
        model = build_model(local, cores, overhead)
    rows = [predict(model, n, k) for n in sizes for k in machines]
    md = (f"Per-unit costs (local rows of {args.local}, measured on {local_record.get('machine', '?')}; "
          f"each machine like the measured one):\n\n{costs_table(model)}"
          f"\n\n{prediction_table(rows)}")
    print(md)
    if args.json:
        fits = {k: f._asdict() for k, f in model["serial"].items()}
        write_results(args.json, "cost_model.py", argv, md, {
            "local": args.local, "ray": args.ray, "source_size": model["source_size"], "local_cores": cores,
            "per_unit": model["per_unit"], "serial_fits": fits, "train_data_fit": model["train_data"]._asdict(),
            "train_step_fit": model["train_step"]._asdict(), "train_steps": model["train_steps"],
            "ms_per_query_fit": model["ms_per_query"]._asdict(), "ray_overhead": overhead,
            "overhead_applied": model["overhead"], "ddp_overhead": model["ddp_overhead"],
            "ddp_overhead_measured": model["ddp_measured"], "predictions": rows})


if __name__ == "__main__":
    main()
