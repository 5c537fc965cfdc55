"""Map bytes and recall per stored-descriptor encoding, with one recognizer, side by side.

    python benchmarks/descriptors.py WORK DATASET [--encodings float16 int8 pq] [--maps DIR] [--seeds 0 1 2]
                                     [--json OUT.json] [--out docs/benchmarks.md]

WORK is a trained WORK folder (read only). For each encoding the landmark map is rebuilt from WORK's
reference model and features.h5 into DIR/ENCODING (same landmarks and labels, so WORK's recognizer
fits every one of them: the recognizer key does not depend on the descriptors). The queries of DATASET
are then extracted once each and localized with every map by the same recognizer, extractor and matcher
in this process. Prints a markdown table: map bytes, map / HM, stored descriptor bytes, recall at
(5 cm, 5 deg) and (25 cm, 2 deg), median inliers and median errors; appends it to --out.
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

if str(Path(__file__).resolve().parent) not in sys.path:  # benchmarks/_common.py, also when the tests load this file
    sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, one_line_errors  # noqa: E402


def build_maps(work: Path, encodings: list[str], out_dir: Path) -> dict[str, dict]:
    from pram.landmarks.build import build_landmark_map
    from pram.work import WorkDir
    wd = WorkDir(work)
    cfg = wd.config()
    models = wd.load_scene_models()
    stats = {}
    for enc in encodings:
        lcfg = dataclasses.replace(cfg.landmarks, descriptor_encoding=enc)
        stats[enc] = build_landmark_map(models, wd.features, WorkDir(out_dir / enc), lcfg, cfg.features.name)
    return stats


def localize_side_by_side(work: Path, dataset: Path, map_paths: dict[str, Path],
                          seeds: list[int | None] = (None,)) -> dict[str, dict]:
    """Every query extracted once, localized with every map under every RANSAC seed (None: WORK's).
    Recalls are means over the seeds (each seed's in `recall_per_seed`); errors and inliers are the
    first seed's."""
    from pram.datasets.layout import load_datasets
    from pram.evaluation.metrics import pose_errors, pose_metrics
    from pram.geometry import Pose
    from pram.io_utils import read_image
    from pram.localization.localizer import Localizer
    from pram.mapfile import load_map
    maps = {k: load_map(p) for k, p in map_paths.items()}
    keys = {m.recognizer_key for m in maps.values()}
    if len(keys) != 1:
        raise SystemExit(f"the maps need different recognizers ({sorted(keys)}): not comparable")
    # WORK's own recognizer, extractor and matcher, shared by a localizer per map
    base = Localizer.from_work(work)
    if base.map.recognizer_key not in keys:
        raise SystemExit("the rebuilt maps do not fit WORK's recognizer: not comparable")
    extractor = base.extractor
    locs = {k: Localizer(m, base.recognizer, extractor, base.matcher, base.cfg) for k, m in maps.items()}
    ds = load_datasets([dataset])[0]
    default_seed = base.cfg.ransac.seed
    runs = [(k, s) for s in seeds for k in locs]
    estimates = {r: {} for r in runs}
    inliers = {r: [] for r in runs}
    for name in ds.queries:
        feats = extractor.extract(read_image(ds.image_path(name)))
        for k, s in runs:
            base.cfg.ransac.seed = default_seed if s is None else s  # the config all localizers share
            r = locs[k].localize_features(feats, ds.cameras[name])
            inliers[(k, s)].append(r.num_inliers)
            if r.success:
                estimates[(k, s)][name] = Pose(r.R, r.t)
    base.cfg.ransac.seed = default_seed
    out = {}
    for k in locs:
        per_seed = [pose_metrics(pose_errors(estimates[(k, s)], ds.poses, list(ds.queries))) for s in seeds]
        m = per_seed[0]
        m["recall_per_seed"] = {str(s): x["recall"] for s, x in zip(seeds, per_seed)}
        m["recall"] = {t: float(np.mean([x["recall"][t] for x in per_seed])) for t in m["recall"]}
        m["median_inliers"] = float(np.median(inliers[(k, seeds[0])])) if inliers[(k, seeds[0])] else 0.0
        out[k] = m
    return out


def table(stats: dict[str, dict], metrics: dict[str, dict]) -> str:
    lines = ["| descriptors | map bytes | map / HM | stored descriptor bytes | recall 1cm,1° | 2cm,2° | 5cm,5° | 25cm,2° "
             "| localized | median inliers | median error |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for enc, st in stats.items():
        m = metrics[enc]
        lines.append(
            f"| {enc} | {st['map_bytes']:,} | {100 * st['ratio']:.2f} % | {st['descriptor_bytes']:,} "
            f"| {m['recall'].get('0.01m_1deg', float('nan')):.3f} | {m['recall'].get('0.02m_2deg', float('nan')):.3f} "
            f"| {m['recall']['0.05m_5deg']:.3f} | {m['recall']['0.25m_2deg']:.3f} "
            f"| {m['num_localized']}/{m['num_queries']} | {m['median_inliers']:.0f} "
            f"| {100 * m['median_translation_m']:.1f} cm, {m['median_rotation_deg']:.2f}° |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("work")
    ap.add_argument("dataset")
    ap.add_argument("--encodings", nargs="+", default=["float16", "int8", "pq"],
                    choices=["float16", "int8", "pq"])
    ap.add_argument("--maps", default=None, help="folder for the rebuilt maps (default: a temporary one)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--out", default=None, help="markdown file to append the table to")
    ap.add_argument("--seeds", type=int, nargs="+", default=[None],
                    help="RANSAC seeds: recalls are their means (the seed alone moves 7Scenes recall)")
    args = ap.parse_args(argv)
    work, dataset = Path(args.work), Path(args.dataset)
    for f in ("map.h5", "recognizer.pt", "features.h5"):
        if not (work / f).is_file():
            ap.error(f"{work} has no {f}: give a trained WORK folder")
    with tempfile.TemporaryDirectory() as tmp:
        out_dir = Path(args.maps) if args.maps else Path(tmp)
        stats = build_maps(work, args.encodings, out_dir)
        metrics = localize_side_by_side(work, dataset, {e: out_dir / e / "map.h5" for e in args.encodings},
                                       args.seeds)
    text = table(stats, metrics)
    print(text)
    if args.json:
        keep = ("descriptor_encoding", "map_bytes", "hierarchical_map_bytes", "ratio", "ratio_all_descriptors",
                "descriptor_bytes", "points3d_kept", "map_id", "landmarks_id")
        Path(args.json).write_text(json.dumps({e: {"map": {k: stats[e][k] for k in keep}, "metrics": metrics[e]}
                                               for e in args.encodings}, indent=1))
    if args.out:
        cmd = "python benchmarks/descriptors.py " + " ".join(sys.argv[1:] if argv is None else argv)
        with open(args.out, "a") as f:
            f.write(f"\n### Stored descriptor encodings, {datetime.date.today()}\n\nCommand: `{cmd}`  \n"
                    f"Machine: {machine()}\n\n{text}\n")


if __name__ == "__main__":
    with one_line_errors("descriptors.py", "nothing written"):
        main()
