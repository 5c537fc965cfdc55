"""Posed-mapping options side by side on one dataset: the default `pram map` against variants given as
configuration overrides (`matcher.mapping=guided`: epipolar-guided matching; `pairs.rule=overlap`:
pairs by view overlap), each mapped from an empty WORK in a child process of its own, one after the
other.

    python benchmarks/mapping_options.py DATASET --out DIR --json OUT.json
        [--variant "SECTION.KEY=VALUE [SECTION.KEY=VALUE ...]"]... [--set SECTION.KEY=VALUE]...
        [--mapping-images N] [--queries Q] [--recall-steps STEPS] [--rerun]

The lead's run on the kitchen (the three variants beside the default, recall after 3,000 steps each):

    nice -n 19 env OMP_NUM_THREADS=1 python benchmarks/mapping_options.py \\
        ../shared/data/7scenes-redkitchen-a --out /tmp/mapping-options --json mapping_options.json \\
        --recall-steps 3000

Variants: `default` (no override; always run, the reference) and one per --variant, whose overrides
are separated by spaces (quote the argument); without --variant: `matcher.mapping=guided`,
`pairs.rule=overlap` and both together. --set applies to every variant, the default one included
(`--set features.name=sift`). Every override is read by pram.config.parse_overrides and checked before
anything runs (a mistake is one line `mapping_options.py: error: ...`).

--mapping-images N maps an evenly spaced N of the dataset's mapping images (a subset dataset in
DIR/dataset/, images linked, queries limited to --queries): a quick check of the set-up, not a
measurement.

Per variant (OUT.json's "variants", in the order run): images, pairs and pairs per image, matches and
the share verified under the known poses, points3d_reconstructed and points3d_kept, mean track length,
mean reprojection error, seconds per stage (features, pairs, matching, reconstruction, landmarks) and
per mapping image (all stages; `model` without the landmarks), seconds per matched pair, the map's peak
RSS and, with --recall-steps, the recognizer trained for exactly STEPS steps (`pram train
--max-steps`), then PRAM on the queries: recall as in METRICS.json, precision@1, median ms per query.
Prints a markdown table, writes OUT.json and OUT's .md beside it.

Resumable: a finished variant is kept in DIR/<variant>/row.json with the settings it ran with and not
run again unless they change or --rerun is given (the map of a variant run again is always built from
an empty WORK, so its times are a cold build). Timings on a shared machine are indicative only.
"""
from __future__ import annotations

import argparse
import json
import re
import shlex
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT / "benchmarks") not in sys.path:  # benchmarks/_common.py, also when the tests load this file
    sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import BenchError, child_main, one_line_errors, run_child, write_results  # noqa: E402

STAGES = ("features", "pairs", "matching", "reconstruction", "landmarks")
MODEL_STAGES = STAGES[:-1]  # the reference model; the landmarks come after it
DEFAULT_VARIANTS = ("matcher.mapping=guided", "pairs.rule=overlap", "matcher.mapping=guided pairs.rule=overlap")
RECALL_KEYS = ("0.01m_1deg", "0.02m_2deg", "0.05m_5deg", "0.25m_2deg")


# input ---------------------------------------------------------------------------------------
def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="mapping_options.py", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", help="a posed dataset (poses for every mapping image)")
    ap.add_argument("--out", required=True, help="folder of the variants' WORKs, logs and rows (DIR/<variant>/)")
    ap.add_argument("--json", required=True, help="OUT.json: the rows of every variant")
    ap.add_argument("--variant", action="append", default=[], dest="variants",
                    help='overrides of one variant, space-separated: "matcher.mapping=guided pairs.rule=overlap"')
    ap.add_argument("--set", action="append", default=[], dest="sets", metavar="SECTION.KEY=VALUE",
                    help="an override of every variant (pram map --set)")
    ap.add_argument("--mapping-images", type=int, default=None,
                    help="map an evenly spaced N of the mapping images (a quick check, not a measurement)")
    ap.add_argument("--queries", type=int, default=None, help="with --mapping-images: queries kept (default 10)")
    ap.add_argument("--recall-steps", type=int, default=None,
                    help="train each variant's recognizer this many steps, then localize the queries")
    ap.add_argument("--rerun", action="store_true", help="run variants again whose rows are in DIR")
    return ap.parse_args(argv)


def variant_name(items: list[str]) -> str:
    return " ".join(items) if items else "default"


def folder_name(items: list[str]) -> str:
    """DIR/<this>/ of a variant: its overrides as a file name."""
    return re.sub(r"[^A-Za-z0-9._=,-]+", "_", "+".join(items)) if items else "default"


def check(args: argparse.Namespace) -> list[list[str]]:
    """Every variant's override items (--set first, its own after), checked as `pram map` would;
    BenchError for bad input."""
    from pram import PramError
    from pram.config import PramConfig, parse_overrides
    from pram.datasets.layout import load_dataset
    from pram.mapping.build import check_mapping_options
    try:
        ds = load_dataset(args.dataset)
    except PramError as e:
        raise BenchError(str(e)) from None
    if not ds.has_mapping_poses:
        raise BenchError(f"{args.dataset}: the mapping images have no poses (the options are for posed mapping)")
    if args.mapping_images is not None and not 2 <= args.mapping_images:
        raise BenchError(f"--mapping-images must be >= 2, not {args.mapping_images}")
    if args.queries is not None and (args.mapping_images is None or args.queries < 1):
        raise BenchError("--queries goes with --mapping-images and must be >= 1")
    if args.recall_steps is not None and args.recall_steps < 1:
        raise BenchError(f"--recall-steps must be >= 1, not {args.recall_steps}")
    if args.recall_steps is not None and not [q for q in ds.queries if q in ds.poses]:
        raise BenchError(f"{args.dataset}: no query has a ground-truth pose: --recall-steps has nothing to measure")
    for flag, p in (("--out", Path(args.out)), ("--json", Path(args.json))):
        if p.exists() and (p.is_dir() != (flag == "--out")):
            raise BenchError(f"{flag} {p} is {'a file' if flag == '--out' else 'a folder'}")
    variants: list[list[str]] = [[]]
    for text in args.variants or DEFAULT_VARIANTS:
        try:
            items = shlex.split(text)
        except ValueError as e:
            raise BenchError(f"--variant {text!r}: {e}") from None
        if not items:
            raise BenchError("--variant names no override")
        variants.append(items)
    names = [variant_name(v) for v in variants]
    if len(set(names)) < len(names):
        raise BenchError(f"a variant is given twice: {sorted({n for n in names if names.count(n) > 1})[0]}")
    out = []
    for items in variants:
        for option, group in (("--set", args.sets), ("--variant", items)):
            try:
                parse_overrides(group, option=option)
            except PramError as e:
                raise BenchError(str(e)) from None
        full = [*args.sets, *items]
        try:
            cfg = PramConfig().updated(parse_overrides(full))
            check_mapping_options(cfg)
        except PramError as e:
            raise BenchError(f"{variant_name(items)}: {e}") from None
        out.append(items)
    return out


def subset_dataset(src: Path, dst: Path, num_mapping: int, num_queries: int) -> Path:
    """An evenly spaced num_mapping of src's mapping images and its first num_queries queries as a
    dataset in dst (images linked, pram.json copied); dst/<src's name>, made again only if it differs."""
    from pram.datasets.layout import load_dataset, write_dataset
    ds = load_dataset(src)
    n = min(num_mapping, len(ds.mapping))
    mapping = [ds.mapping[round(i * (len(ds.mapping) - 1) / max(1, n - 1))] for i in range(n)]
    queries = ds.queries[:num_queries]
    root = dst / ds.name
    key = {"source": str(Path(src).resolve()), "mapping": mapping, "queries": queries}
    stamp = root / "subset.json"
    if stamp.is_file() and json.loads(stamp.read_text()) == key:
        return root
    if root.exists():
        shutil.rmtree(root)
    names = mapping + queries
    write_dataset(root, {m: ds.cameras[m] for m in names}, {m: ds.poses[m] for m in names if m in ds.poses},
                  mapping, queries, readme=f"{n} mapping images of {ds.root} (benchmarks/mapping_options.py)\n")
    for m in names:
        link = root / "images" / m
        link.parent.mkdir(parents=True, exist_ok=True)
        link.symlink_to(ds.image_path(m).resolve())
    if (ds.root / "pram.json").is_file():
        shutil.copy2(ds.root / "pram.json", root / "pram.json")
    stamp.write_text(json.dumps(key))
    return root


# running -------------------------------------------------------------------------------------
def run_variant(items: list[str], sets: list[str], dataset: Path, d: Path, recall_steps: int | None) -> dict:
    """Map (and train, localize) one variant from an empty WORK in d/work; its row."""
    work, logs = d / "work", d / "logs"
    if work.exists():
        shutil.rmtree(work)
    overrides = [a for s in [*sets, *items] for a in ("--set", s)]
    done = {"map": run_child(__file__, "cli", ["-v", "map", str(dataset), "--out", str(work), *overrides],
                             d / "map.result.json", logs / "map.log")}
    if recall_steps is not None:
        done["train"] = run_child(__file__, "cli", ["-v", "train", str(work), "--max-steps", str(recall_steps)],
                                  d / "train.result.json", logs / "train.log")
        done["localize"] = run_child(__file__, "localize", [str(work), str(dataset)], d / "localize.result.json",
                                     logs / "localize.log")
    for phase in done:
        (d / f"{phase}.result.json").unlink(missing_ok=True)
    return variant_row(items, work, done)


def variant_row(items: list[str], work: Path, done: dict[str, dict]) -> dict:
    summary = json.loads((work / "map_summary.json").read_text())
    stats = summary["map_stats"]
    scenes = list(summary["scenes"].values())
    images = sum(int(s["images"]) for s in scenes)
    points = sum(int(s["points3d"]) for s in scenes)
    matches = sum(int(s.get("matches", 0)) for s in scenes)
    t = summary["timings_s"]
    stages = {k: float(t.get(k, 0.0)) for k in STAGES}

    def per_point(key: str) -> float:  # a scene's mean weighted by its points
        return sum(float(s[key]) * int(s["points3d"]) for s in scenes) / max(1, points)

    row = {
        "variant": variant_name(items), "overrides": items, "images": images,
        "pairs": sum(int(s["pairs"]) for s in scenes), "pairs_per_image": sum(int(s["pairs"]) for s in scenes) / images,
        "pair_rule": "+".join(sorted({str(s.get("pair_rule", "nearest")) for s in scenes})),
        "matcher": "+".join(sorted({str(s.get("matcher", "")) for s in scenes})),
        "matches": matches, "matches_verified": sum(int(s.get("matches_verified", 0)) for s in scenes),
        "points3d_reconstructed": int(stats["points3d_reconstructed"]), "points3d_kept": int(stats["points3d_kept"]),
        "landmarks": int(stats["landmarks"]),
        "mean_track_length": per_point("mean_track_length"),
        "mean_reprojection_error_px": per_point("mean_reprojection_error_px"),
        "map_seconds": float(t["total"]), "map_seconds_per_stage": stages,
        "seconds_per_mapping_image": float(t["total"]) / images,
        "model_seconds_per_mapping_image": sum(stages[k] for k in MODEL_STAGES) / images,
        "seconds_per_mapping_image_per_stage": {k: v / images for k, v in stages.items()},
        "seconds_per_pair": summary["matching"].get("seconds_per_pair"),
        "peak_rss_mb": {"map": float(done["map"]["peak_rss_mb"])},
    }
    row["verified_share"] = row["matches_verified"] / matches if matches else None
    if "localize" in done:
        train = json.loads((work / "training_summary.json").read_text())
        loc = done["localize"]["metrics"]
        row.update({"train_steps": int(train["steps"]), "train_minutes": float(train["train_minutes"]),
                    "recognition_precision_at_1": loc.get("recognition_precision_at_1"), "recall": loc["recall"],
                    "num_queries": int(loc["num_queries"]), "median_translation_m": loc["median_translation_m"],
                    "median_rotation_deg": loc["median_rotation_deg"], "ms_per_query": float(loc["timing_ms"]["total"])})
        row["peak_rss_mb"].update(train=float(done["train"]["peak_rss_mb"]),
                                  localize=float(done["localize"]["peak_rss_mb"]))
    return row


def table(rows: list[dict]) -> str:
    recall = any("recall" in r for r in rows)
    head = ("| variant | pairs (per image) | matches verified | points reconstructed | points kept | track length "
            "| reproj. px | map s | s / image (model) | features / pairs / matching / reconstruction / landmarks s "
            "| s / pair | map RSS MB |")
    if recall:
        head += " train steps | precision@1 | recall 1 cm, 1° | 2 cm, 2° | 5 cm, 5° | 25 cm, 2° | ms / query |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        st, share, spp = r["map_seconds_per_stage"], r["verified_share"], r["seconds_per_pair"]
        verified = "-" if share is None else f"{100 * share:.0f} % of {r['matches']:,}"
        line = (f"| {r['variant']} | {r['pairs']:,} ({r['pairs_per_image']:.1f}) | {verified} "
                f"| {r['points3d_reconstructed']:,} | {r['points3d_kept']:,} | {r['mean_track_length']:.2f} "
                f"| {r['mean_reprojection_error_px']:.2f} | {r['map_seconds']:.0f} "
                f"| {r['seconds_per_mapping_image']:.2f} ({r['model_seconds_per_mapping_image']:.2f}) "
                f"| {' / '.join(f'{st[k]:.1f}' for k in STAGES)} | {'-' if spp is None else f'{spp:.3f}'} "
                f"| {r['peak_rss_mb']['map']:.0f} |")
        if recall:
            p1 = r.get("recognition_precision_at_1")
            line += (f" {r['train_steps']:,} | {'-' if p1 is None else f'{p1:.2f}'} | "
                     + " | ".join("-" if r["recall"].get(k) is None else f"{r['recall'][k]:.2f}" for k in RECALL_KEYS) + f" | {r['ms_per_query']:.0f} |"
                     if "recall" in r else " - |" * (3 + len(RECALL_KEYS)))
        lines.append(line)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["_child"]:
        sys.exit(child_main(argv[1:]))
    args = parse_args(argv)
    out_dir = Path(args.out)
    with one_line_errors("mapping_options.py", "finished variants are kept: the same command resumes"):
        variants = check(args)
        out_dir.mkdir(parents=True, exist_ok=True)
        dataset = Path(args.dataset)
        if args.mapping_images is not None:
            dataset = subset_dataset(dataset, out_dir / "dataset", args.mapping_images,
                                     10 if args.queries is None else args.queries)
        rows = []
        for items in variants:
            d = out_dir / folder_name(items)
            key = {"dataset": str(dataset.resolve()), "overrides": [*args.sets, *items],
                   "recall_steps": args.recall_steps}
            saved = json.loads((d / "row.json").read_text()) if (d / "row.json").is_file() else None
            if saved and saved.get("key") == key and not args.rerun:
                print(f"== {variant_name(items)}: kept from {d / 'row.json'}", flush=True)
                rows.append(saved["row"])
                continue
            print(f"== {variant_name(items)}", flush=True)
            row = run_variant(items, args.sets, dataset, d, args.recall_steps)
            (d / "row.json").write_text(json.dumps({"key": key, "row": row}, indent=1))
            print(f"   map {row['map_seconds']:.0f} s ({row['seconds_per_mapping_image']:.2f} s per image), "
                  f"{row['points3d_reconstructed']:,} points", flush=True)
            rows.append(row)
    md = table(rows)
    print(md)
    write_results(args.json, "mapping_options.py", argv, md,
                  {"dataset": str(Path(args.dataset).resolve()), "mapping_images": args.mapping_images,
                   "sets": args.sets, "recall_steps": args.recall_steps, "variants": rows})


if __name__ == "__main__":
    main()
