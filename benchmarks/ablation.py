"""The paper's ablation (its Table 8) on one dataset, every row a configuration switch.

    python benchmarks/ablation.py DATASET --work /tmp/ablation [--max-minutes 6 | --max-steps 4000] [--out FILE]

Rows: feature + matcher (XFeat+LighterGlue, ALIKED+LightGlue, SIFT+NN), clustering (BIRCH, k-means++,
BIRCH with `--landmarks auto`),
pruning (default radius, the paper's 25 px, off), refinement on / off, stored descriptor dimension
(full, 1/2, 1/4, none: coordinates only), candidate landmarks lambda_c (20, 10, 5, 1).

What each row rebuilds: another feature set builds its own reference map and recognizer; another
clustering re-cuts the landmarks of the default reference map and trains a recognizer for them; pruning
and the stored descriptors change only the landmark map, whose landmarks stay the same, so the default
recognizer is reused (pram binds a recognizer to the landmark labels, not to the stored points);
refinement and lambda_c change only the localizer.
"""
from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT / "benchmarks") not in sys.path:  # benchmarks/_common.py, also when the tests load this file
    sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import machine, one_line_errors  # noqa: E402


def _link_or_copy(src: Path, dst: Path) -> None:
    if dst.exists() or not src.exists():
        return
    if src.is_dir():
        shutil.copytree(src, dst)
    else:
        try:
            os.link(src, dst)
        except OSError:
            shutil.copy2(src, dst)


FEATURE_LABELS = {"xfeat": "XFeat + LighterGlue", "aliked": "ALIKED + LightGlue", "sift": "SIFT + NN (ratio 0.8)"}


def rows_to_run(descriptor_dim: int, features: str = "xfeat") -> list[tuple[str, str, dict]]:
    """(group, label, config overrides) of every row; the first is the default configuration."""
    half, quarter = descriptor_dim // 2, descriptor_dim // 4
    base = {"features": {"name": features}}
    return [
        ("default", f"{FEATURE_LABELS[features]}, BIRCH, pruning, refinement, full descriptors, lambda_c 20", base),
        *[("features", FEATURE_LABELS[f], {"features": {"name": f}}) for f in FEATURE_LABELS if f != features],
        ("clustering", "k-means++", {**base, "landmarks": {"clustering": "kmeans"}}),
        ("clustering", "BIRCH, landmark count auto", {**base, "landmarks": {"num_landmarks": "auto"}}),
        ("pruning", "lambda_o 25 px (paper)", {**base, "landmarks": {"prune_radius_px": 25.0}}),
        ("pruning", "off", {**base, "landmarks": {"prune": False}}),
        ("refinement", "off", {**base, "localizer": {"refine": False}}),
        ("descriptors", f"{half}-d (first half, NN matching)", {**base, "landmarks": {"descriptor_dim": half}}),
        ("descriptors", f"{quarter}-d (first quarter, NN matching)",
         {**base, "landmarks": {"descriptor_dim": quarter}}),
        ("descriptors", "none (coordinates only, matcher on positions)", {**base, "landmarks": {"descriptor_dim": 0}}),
        *[("candidates", f"lambda_c {c}", {**base, "localizer": {"num_candidates": c}}) for c in (10, 5, 1)],
    ]


def evaluate_work(work: Path, datasets, cfg, precision: bool = True) -> dict:
    from pram.pipeline import localize_and_evaluate
    metrics = localize_and_evaluate(work, datasets, cfg, precision)[0]
    stats = json.loads((work / "map_stats.json").read_text())
    metrics["map_bytes"] = int(stats["map_bytes"])
    metrics["hierarchical_map_bytes"] = int(stats["hierarchical_map_bytes"])
    metrics["points3d_kept"] = int(stats["points3d_kept"])  # in the VRFs (the map also stores the pruned ones)
    return metrics


def landmark_variant(base: Path, work: Path, cfg, max_minutes: float) -> float:
    """Re-cut the landmarks of `base`'s reference map into `work`; reuse base's recognizer when the
    landmarks are the same, else train one. Returns the training seconds (0 when reused)."""
    from pram.landmarks.build import build_landmark_map
    from pram.mapfile import load_map
    from pram.work import WorkDir
    from pram.recognition.train import TrainOptions, train_config, train_recognizer
    work.mkdir(parents=True, exist_ok=True)
    for name in ("sfm", "features.h5", "matches.h5", "datasets.json"):
        _link_or_copy(base / name, work / name)
    wd = WorkDir(work)
    build_landmark_map(wd.load_scene_models(), wd.features, wd, cfg.landmarks, cfg.features.name)
    if load_map(work / "map.h5").recognizer_key == load_map(base / "map.h5").recognizer_key:
        for name in ("recognizer.pt", "recognizer_last.pt"):
            (work / name).unlink(missing_ok=True)
            _link_or_copy(base / name, work / name)
        return 0.0
    t0 = time.perf_counter()
    train_recognizer(work, train_config(cfg.train, max_minutes), TrainOptions(preset="cpu"))
    return time.perf_counter() - t0


def run_row(group: str, overrides: dict, datasets, base: Path, work: Path, max_minutes: float) -> dict:
    from pram.pipeline import config_for, run_pram
    cfg = config_for(datasets).updated(overrides)
    if group in ("default", "features"):
        summary = work / "training_summary.json"
        if summary.is_file() and (work / "map.h5").is_file():  # mapped and trained already (say by compare.py)
            m = evaluate_work(work, datasets, cfg)
            m["training_s"] = 60 * json.loads(summary.read_text())["train_minutes"]
            return m
        m = run_pram(datasets, work, cfg, max_minutes=max_minutes)
        m["points3d_kept"] = m["map"]["points3d_kept"]
        return m
    if group in ("clustering", "pruning", "descriptors"):
        t_train = landmark_variant(base, work, cfg, max_minutes)
        m = evaluate_work(work, datasets, cfg)
        m["training_s"] = t_train
        return m
    m = evaluate_work(base, datasets, cfg, precision=False)  # localizer-only switch
    m["training_s"] = 0.0
    return m


def _median_error(m: dict) -> str:
    t, r = m["median_translation_m"], m["median_rotation_deg"]
    if not (math.isfinite(t) and math.isfinite(r)):
        return "- (under half localized)"
    return f"{100 * t:.1f} cm, {r:.2f}°"


def table(rows: list[tuple[str, str, dict]]) -> str:
    head = ("| switch | setting | recall 1cm/1° | 2cm/2° | 5cm/5° | 25cm/2° | 50cm/5° | median err | precision@1 | matching ms "
            "| refine ms | total ms | points kept | map bytes | map/HM | training |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for group, label, m in rows:
        if "error" in m:
            lines.append(f"| {group} | {label} | not possible: {m['error']} |" + " |" * (head.count("|") - 4))
            continue
        rec, t = m["recall"], m["timing_ms"]
        p = m.get("recognition_precision_at_1")
        train = f"{m['training_s'] / 60:.1f} min" if m.get("training_s") else "(default's)"
        lines.append(
            f"| {group} | {label} | {rec.get('0.01m_1deg', float('nan')):.2f} "
            f"| {rec.get('0.02m_2deg', float('nan')):.2f} | {rec['0.05m_5deg']:.2f} | {rec['0.25m_2deg']:.2f} | {rec['0.5m_5deg']:.2f} "
            f"| {_median_error(m)} "
            f"| {'-' if p is None else f'{p:.2f}'} | {t['matching']:.0f} | {t['refinement']:.0f} | {t['total']:.0f} "
            f"| {m.get('points3d_kept', m.get('points3d', 0)):,} | {m['map_bytes']:,} | {100 * m['map_bytes'] / m['hierarchical_map_bytes']:.1f} % "
            f"| {train} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("datasets", nargs="+", help="dataset folder(s), mapped as one map")
    ap.add_argument("--work", default="/tmp/pram-ablation")
    ap.add_argument("--max-minutes", type=float, default=6.0, help="recognizer training budget per trained row")
    ap.add_argument("--max-steps", type=int, default=None,
                    help="train every recognizer this many steps instead (a busy machine is then slower, not worse)")
    ap.add_argument("--features", default="xfeat", choices=sorted(FEATURE_LABELS), help="features of the default row")
    ap.add_argument("--out", default=None, help="markdown file to append the table to")
    args = ap.parse_args()
    from pram.datasets.layout import load_datasets
    from pram import PramError
    from pram.features import get_extractor
    from pram.pipeline import config_for
    datasets = load_datasets(args.datasets)
    work = Path(args.work)
    base = work / "default"
    fcfg = config_for(datasets).updated({"features": {"name": args.features}}).features
    dim = int(get_extractor(fcfg).descriptor_dim)
    results = []
    for i, (group, label, over) in enumerate(rows_to_run(dim, args.features)):
        if args.max_steps:
            over = {**over, "train": {"max_steps": args.max_steps}}
        row_work = base if group in ("default", "refinement", "candidates") else work / f"{i:02d}-{group}"
        cache = work / f"row_{i:02d}.json"
        if cache.is_file():  # a rerun after an interruption continues where it stopped
            m = json.loads(cache.read_text())
        else:
            print(f"== {group}: {label}", flush=True)
            try:
                m = run_row(group, over, datasets, base, row_work, args.max_minutes)
            except PramError as e:  # a setting the features cannot do is a row of the table, not a crash
                if i == 0:
                    raise
                m = {"error": str(e)}
            cache.write_text(json.dumps(m, indent=1, default=str))
        results.append((group, label, m))
    md = table(results)
    print(md)
    if args.out:
        cmd = "python benchmarks/ablation.py " + " ".join(sys.argv[1:])
        with open(args.out, "a") as f:
            f.write(f"\n### Ablation (paper Table 8) on {', '.join(d.name for d in datasets)}, "
                    f"{datetime.date.today()}\n\nCommand: `{cmd}`  \nMachine: {machine()}\n\n{md}\n")


if __name__ == "__main__":
    with one_line_errors("ablation.py", "stopped"):
        main()
