"""Map updates against a fresh map (issue 35): map the first part of a place, update the map with the
rest, fine-tune; compare with one map of both built from nothing.

    python benchmarks/update.py split DATASET --at NAME --out DIR [--queries-by name|nearest]
    python benchmarks/update.py run FIRST SECOND (--into | --new-scene) --work DIR [--fresh DATASET...]
        [--max-steps N] [--set SECTION.KEY=VALUE ...] [--json OUT.json] [--out TABLE.md] [--reuse]
        [--query-blocks B]
    python benchmarks/update.py register FIRST SECOND --work DIR [--set SECTION.KEY=VALUE ...] [--json OUT.json]
        [--out TABLE.md] [--reuse]

`split` cuts a posed dataset at a name: the mapping images that sort before NAME form
DIR/<dataset>-first, the others DIR/<dataset>-rest (images linked, gt/ shared); a query goes with the
mapping images it sorts among (`--queries-by name`) or with the mapping image whose camera centre is
nearest to its own (`--queries-by nearest`, GT poses: the building's queries are named apart from its
walk). 7-Scenes kitchen, first 250 frames then the rest: `--at frame-000250.color.jpg`; the synthetic
building: `--at` a name half way through its walk, `--queries-by nearest`.

`run` builds, in DIR:
- `base/`: FIRST mapped (`pram map`) and its recognizer trained;
- `updated/`: a copy of base/ updated with SECOND (`pram update --add SECOND --into <FIRST's scene>`
  with --into, a new scene with --new-scene), its recognizer fine-tuned (`pram train`);
- `fresh/`: the map of both from nothing (`--fresh DATASET...`; default: FIRST SECOND as two scenes
  with --new-scene; with --into give the whole dataset) and its recognizer trained.
Then the queries of FIRST and of SECOND are localized with updated/ and fresh/ (and FIRST's with base/),
recall at (5 cm, 5 deg) and (2 cm, 2 deg), and the times: update + fine-tune against the fresh map +
training (the issue asks <= 0.4 of it, recall within 0.03 on every half). Every phase runs in this
process, one after the other; `--reuse` skips the phases whose output is there already. `--set` changes
the configuration of both maps (as `pram map --set`; the update and the fine-tune use the base map's).

`register` measures the update of a map with images without poses: FIRST is mapped (DIR/base-map/, no
training), SECOND's mapping images are given to `pram update --add ... --into` without their poses (a
copy of SECOND in DIR/<second>-unposed/: the images linked, their intrinsics kept, no gt/), and each
image the update registers is compared with its GT pose: the share registered, the errors of the
camera centres and rotations (median, p90, max), the share within (5 cm, 5 deg) and (2 cm, 2 deg), the
update's time per stage.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT / "src") not in sys.path:
    sys.path.insert(0, str(ROOT / "src"))
if str(ROOT / "benchmarks") not in sys.path:
    sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import machine, one_line_errors  # noqa: E402

THRESHOLDS = ((0.05, 5.0), (0.02, 2.0))


def split_dataset(src: Path, at: str, out: Path, queries_by: str = "name") -> tuple[Path, Path]:
    """src -> out/<name>-first (mapping names sorting before `at`) and out/<name>-rest (the others);
    queries by name or with their nearest mapping camera."""
    import numpy as np
    from pram.datasets.layout import load_dataset
    ds = load_dataset(src)
    first_half = {n: n < at for n in ds.mapping}
    if queries_by == "nearest":
        centres = np.stack([ds.poses[n].center for n in ds.mapping])
        for q in ds.queries:
            first_half[q] = first_half[ds.mapping[int(np.argmin(np.linalg.norm(centres - ds.poses[q].center, axis=1)))]]
    else:
        first_half.update({q: q < at for q in ds.queries})
    parts = []
    for suffix, keep in (("first", lambda n: first_half[n]), ("rest", lambda n: not first_half[n])):
        dst = out / f"{ds.name}-{suffix}"
        if dst.exists():
            shutil.rmtree(dst)
        dst.mkdir(parents=True)
        (dst / "images").symlink_to(ds.images_dir.resolve())
        (dst / "gt").symlink_to((src / "gt").resolve())
        mapping = [n for n in ds.mapping if keep(n)]
        queries = [n for n in ds.queries if keep(n)]
        if not mapping:
            raise SystemExit(f"{dst.name}: no mapping image on this side of {at}")
        (dst / "mapping.txt").write_text("".join(f"{n}\n" for n in mapping))
        (dst / "queries.txt").write_text("".join(f"{n}\n" for n in queries))
        lines = (src / "queries_with_intrinsics.txt").read_text().splitlines()
        (dst / "queries_with_intrinsics.txt").write_text(
            "".join(f"{ln}\n" for ln in lines if ln.split() and ln.split()[0] in set(queries)))
        if (src / "pram.json").is_file():
            shutil.copy2(src / "pram.json", dst / "pram.json")
        parts.append(dst)
        print(f"{dst}: {len(mapping)} mapping images, {len(queries)} queries")
    return parts[0], parts[1]


def _timed(fn, *args, **kwargs) -> tuple[object, float]:
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0


def _map_and_train(datasets: list[Path], work: Path, max_steps: int | None, reuse: bool,
                   overrides: dict | None = None) -> dict:
    from pram.datasets.layout import load_datasets
    from pram.pipeline import config_for, map_datasets
    from pram.recognition.train import TrainOptions, train_config, train_recognizer
    done = work / "phase.json"
    if reuse and done.is_file():
        return json.loads(done.read_text())
    if work.exists():
        shutil.rmtree(work)
    ds = load_datasets(datasets)
    cfg = config_for(ds).updated(overrides or {})
    _, map_s = _timed(map_datasets, ds, work, cfg)
    _, train_s = _timed(train_recognizer, work, train_config(cfg.train, max_steps=max_steps), TrainOptions())
    out = {"map_s": map_s, "train_s": train_s}
    done.write_text(json.dumps(out))
    return out


def _update_and_fine_tune(base: Path, work: Path, second: Path, into: str | None, max_steps: int | None,
                          reuse: bool) -> dict:
    from pram.recognition.train import TrainOptions, train_config, train_recognizer
    from pram.update import add_datasets
    from pram.work import WorkDir
    done = work / "phase.json"
    if reuse and done.is_file():
        return json.loads(done.read_text())
    if work.exists():
        shutil.rmtree(work)
    shutil.copytree(base, work, symlinks=True)
    (work / "phase.json").unlink(missing_ok=True)
    w = WorkDir(work)
    summary, update_s = _timed(add_datasets, w, [second], into)
    cfg = w.config()
    ft, train_s = _timed(train_recognizer, w, train_config(cfg.train, max_steps=max_steps), TrainOptions())
    out = {"update_s": update_s, "train_s": train_s, "fine_tuned": ft["fine_tuned"],
           "steps": ft["steps"], "landmarks_new": len(summary["landmarks_new"]),
           "landmarks_changed": len(summary["landmarks_changed"]), "update_timings_s": summary["timings_s"]}
    done.write_text(json.dumps(out))
    return out


def _recall(work: Path, dataset: Path, scene_prefix: str, query_blocks: int | None = None,
            mapping: set[str] | None = None) -> dict | None:
    """Recall of the dataset's queries with WORK's map (names prefixed as the map names its scene);
    None when the dataset has no queries. query_blocks B: every frame of the queries' blocks of B
    frames instead (_common.query_block_frames), none of them a mapping image of either part (`mapping`)."""
    import dataclasses
    from _common import query_block_frames
    from pram.datasets.layout import load_dataset
    from pram.pipeline import localize_and_evaluate
    from pram.work import WorkDir
    ds = load_dataset(dataset)
    ds.prefix = scene_prefix
    if query_blocks:
        ds = dataclasses.replace(ds, queries=[n for n in query_block_frames(ds, query_blocks)
                                              if n not in (mapping or set())])
    if not ds.queries:
        return None
    w = WorkDir(work)
    cfg = w.config().updated({"evaluation": {"thresholds": [list(t) for t in THRESHOLDS]}})
    metrics, _, _ = localize_and_evaluate(w, [ds], cfg, precision=False)
    return {"queries": metrics["num_queries"], **metrics["recall"],
            "median_ms": sum(metrics["timing_ms"].values())}


def run(args) -> dict:
    from pram.datasets.layout import load_dataset
    first, second, root = Path(args.first), Path(args.second), Path(args.work)
    root.mkdir(parents=True, exist_ok=True)
    first_ds, second_ds = load_dataset(first), load_dataset(second)
    first_name, second_name = first_ds.name, second_ds.name
    into = first_name if args.into else None
    fresh_inputs = [Path(p) for p in args.fresh] if args.fresh else [first, second]
    if args.into and not args.fresh:
        raise SystemExit("--into: give --fresh DATASET (the whole place as one dataset)")
    from pram.config import parse_overrides
    over = parse_overrides(args.set)
    base = _map_and_train([first], root / "base", args.max_steps, args.reuse, over)
    upd = _update_and_fine_tune(root / "base", root / "updated", second, into, args.max_steps, args.reuse)
    fresh = _map_and_train(fresh_inputs, root / "fresh", args.max_steps, args.reuse, over)
    mapping = set(first_ds.mapping) | set(second_ds.mapping)
    blocks = {"query_blocks": args.query_blocks, "mapping": mapping}
    # how each map names the halves' images: prefixed in a multi-scene map
    multi_updated = not args.into
    multi_fresh = len(fresh_inputs) > 1
    fresh_prefix = {first: f"{first_name}/" if multi_fresh else "", second: f"{second_name}/" if multi_fresh else ""}
    rows = {
        "first, base": _recall(root / "base", first, "", **blocks),
        "first, updated": _recall(root / "updated", first, f"{first_name}/" if multi_updated else "", **blocks),
        "second, updated": _recall(root / "updated", second, f"{second_name}/" if multi_updated else "", **blocks),
        "first, fresh": _recall(root / "fresh", first, fresh_prefix[first], **blocks),
        "second, fresh": _recall(root / "fresh", second, fresh_prefix[second], **blocks),
    }
    fresh_total = fresh["map_s"] + fresh["train_s"]
    update_total = upd["update_s"] + upd["train_s"]
    out = {"machine": machine(), "first": str(first), "second": str(second), "into": into,
           "fresh_inputs": [str(p) for p in fresh_inputs], "max_steps": args.max_steps,
           "query_blocks": args.query_blocks, "base": base,
           "update": upd, "fresh": fresh, "update_share_of_fresh_time": update_total / fresh_total,
           "recall": rows, "date": time.strftime("%Y-%m-%d")}
    return out


def unposed_copy(src: Path, dst: Path) -> Path:
    """dst: dataset src without poses (images linked, mapping.txt, the mapping images' intrinsics in
    queries_with_intrinsics.txt, no gt/, no queries)."""
    from pram.datasets.layout import load_dataset
    ds = load_dataset(src)
    if dst.exists():
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    (dst / "images").symlink_to(ds.images_dir.resolve())
    (dst / "mapping.txt").write_text("".join(f"{n}\n" for n in ds.mapping))
    (dst / "queries_with_intrinsics.txt").write_text("".join(f"{n} {ds.cameras[n].line()}\n" for n in ds.mapping))
    return dst


def register(args) -> dict:
    """`register`: FIRST mapped, SECOND added without poses, the registered poses against SECOND's GT."""
    import numpy as np
    from pram.config import parse_overrides
    from pram.datasets.layout import load_dataset, load_datasets
    from pram.evaluation.metrics import pose_errors, pose_metrics, recall_key
    from pram.geometry import model_cameras_poses
    from pram.pipeline import config_for, map_datasets
    from pram.update import add_datasets
    from pram.work import WorkDir
    first, second, root = Path(args.first), Path(args.second), Path(args.work)
    root.mkdir(parents=True, exist_ok=True)
    truth = load_dataset(second)
    base = root / "base-map"
    done = base / "phase.json"
    if not (args.reuse and done.is_file()):
        if base.exists():
            shutil.rmtree(base)
        ds = load_datasets([first])
        _, map_s = _timed(map_datasets, ds, base, config_for(ds).updated(parse_overrides(args.set)))
        done.write_text(json.dumps({"map_s": map_s}))
    bare = unposed_copy(second, root / f"{truth.name}-unposed")
    work = root / "registered"
    if work.exists():
        shutil.rmtree(work)
    shutil.copytree(base, work, symlinks=True)
    w = WorkDir(work)
    scene = w.info().scenes[0]
    summary, update_s = _timed(add_datasets, w, [bare], scene)
    reg = summary["registration"][bare.name]
    _, poses = model_cameras_poses(w.load_scene_models()[scene])
    errors = pose_errors(poses, truth.poses, [n for n in truth.mapping if n in poses])
    dt = np.array([e[0] for e in errors.values()])
    dr = np.array([e[1] for e in errors.values()])

    def stats(x):
        return {"median": float(np.median(x)), "p90": float(np.percentile(x, 90)), "max": float(x.max())} \
            if len(x) else None
    within = pose_metrics(errors, THRESHOLDS)["recall"] if errors else {recall_key(t, d): 0.0 for t, d in THRESHOLDS}
    return {"machine": machine(), "first": str(first), "second": str(second), "date": time.strftime("%Y-%m-%d"),
            "images": reg["images"], "registered": reg["registered"], "not_registered": reg["not_registered"],
            "registration_pairs": reg["pairs"], "translation_m": stats(dt), "rotation_deg": stats(dr),
            "within": within, "update_s": update_s, "update_timings_s": summary["timings_s"],
            "landmarks_new": len(summary["landmarks_new"]), "base_map_s": json.loads(done.read_text())["map_s"]}


def register_table(r: dict) -> str:
    t, d = r["translation_m"], r["rotation_deg"]
    errs = (f"{t['median'] * 100:.2f} / {t['p90'] * 100:.2f} / {t['max'] * 100:.2f} cm, "
            f"{d['median']:.2f} / {d['p90']:.2f} / {d['max']:.2f} deg") if t else "-"
    within = " / ".join(f"{v:.2f}" for v in r["within"].values())
    return "\n".join([f"{Path(r['first']).name} + {Path(r['second']).name} without poses (--into), {r['date']}, "
                      f"{r['machine']}", "",
                      "| images | registered | pose error median / p90 / max | within (5 cm, 5 deg) / (2 cm, 2 deg) | update s |",
                      "|---|---|---|---|---|",
                      f"| {r['images']} | {r['registered']} | {errs} | {within} | {r['update_s']:.1f} |", ""])


def table(r: dict) -> str:
    from pram.evaluation.metrics import recall_key
    keys = [f"({t * 100:g} cm, {d:g} deg)" for t, d in THRESHOLDS]
    lines = [f"{Path(r['first']).name} + {Path(r['second']).name} ({'--into' if r['into'] else 'new scene'}), "
             f"{r['date']}, {r['machine']}"
             + (f"; queries: every frame of their blocks of {r['query_blocks']}" if r.get("query_blocks") else ""), "",
             "| queries, map | " + " | ".join(keys) + " |", "|---|" + "---|" * len(keys)]
    for name, row in r["recall"].items():
        if row is None:
            lines.append(f"| {name} (no queries) |" + " - |" * len(keys))
            continue
        vals = [row[recall_key(t, d)] for t, d in THRESHOLDS]
        lines.append(f"| {name} ({row['queries']}) | " + " | ".join(f"{v:.2f}" for v in vals) + " |")
    u, f = r["update"], r["fresh"]
    lines += ["", f"update {u['update_s'] / 60:.1f} min + fine-tune {u['train_s'] / 60:.1f} min ({u['steps']} steps) "
              f"= {r['update_share_of_fresh_time']:.2f} x the fresh map {f['map_s'] / 60:.1f} min + training "
              f"{f['train_s'] / 60:.1f} min; {u['landmarks_new']} new landmarks, {u['landmarks_changed']} changed", ""]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    sp = sub.add_parser("split")
    sp.add_argument("dataset")
    sp.add_argument("--at", required=True, help="the first name of the second part")
    sp.add_argument("--out", required=True)
    sp.add_argument("--queries-by", choices=["name", "nearest"], default="name",
                    help="a query goes with the mapping images it sorts among, or with its nearest mapping camera")
    gp = sub.add_parser("register")
    gp.add_argument("first")
    gp.add_argument("second")
    gp.add_argument("--work", required=True)
    gp.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="a configuration value of the base map (pram.config.parse_overrides), repeatable")
    gp.add_argument("--json", default=None)
    gp.add_argument("--out", default=None, help="markdown file to append the table to")
    gp.add_argument("--reuse", action="store_true", help="keep the base map already in --work")
    rp = sub.add_parser("run")
    rp.add_argument("first")
    rp.add_argument("second")
    how = rp.add_mutually_exclusive_group(required=True)
    how.add_argument("--into", action="store_true", help="SECOND joins FIRST's scene")
    how.add_argument("--new-scene", action="store_true", help="SECOND becomes a scene of its own")
    rp.add_argument("--work", required=True)
    rp.add_argument("--fresh", nargs="+", default=None, help="the datasets of the fresh map")
    rp.add_argument("--max-steps", type=int, default=None, help="training steps (default: the default schedules)")
    rp.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="a configuration value of both maps (pram.config.parse_overrides), repeatable")
    rp.add_argument("--json", default=None)
    rp.add_argument("--out", default=None, help="markdown file to append the table to")
    rp.add_argument("--reuse", action="store_true", help="keep the phases already done in --work")
    rp.add_argument("--query-blocks", type=int, default=None, metavar="B",
                    help="localize every frame of each listed query's block of B frames (7-Scenes: 50), "
                         "mapping images left out, instead of the listed queries")
    args = ap.parse_args()
    if args.command == "split":
        split_dataset(Path(args.dataset), args.at, Path(args.out), args.queries_by)
        return
    os.environ.setdefault("OMP_NUM_THREADS", str(os.cpu_count() or 1))
    r = register(args) if args.command == "register" else run(args)
    text = register_table(r) if args.command == "register" else table(r)
    print(text)
    if args.json:
        Path(args.json).write_text(json.dumps(r, indent=2) + "\n")
    if args.out:
        with open(args.out, "a") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    with one_line_errors("update.py", "nothing written"):
        main()
