"""Why PRAM misses: the cause of every query that falls outside (5 cm, 5 deg). EVALUATION ONLY.

    python benchmarks/misses.py WORK DATASET [DATASET...] [--set SECTION.KEY=VALUE ...] [--out misses.md]
        [--json misses.json]

Each query is localized once with WORK's Localizer (single image, as `pram localize`); ground truth is
used only here, after the fact:

- the landmarks the query really sees: its keypoints labelled from the GT pose as recognition
  precision@1 labels them (`recognition.precision`: the nearest labelled map point within 5 px among
  the points seen by the 10 reference images nearest to the query); a landmark is seen with at least
  `--seen-keypoints` (32) such keypoints;
- for each of the lambda_c ranked candidates, its landmark-wise matches are made again by the
  localizer's own matching (`Localizer.match_landmark` on the keypoints Algorithm 1 gives that
  landmark) and counted as correct when the matched map point projects within `--correct-px` (10)
  pixels of the query keypoint under the GT pose; RANSAC inliers as the localizer counts them (the
  tried candidates' inliers come from the result itself);
- the error of the verified pose before refinement (`LocalizationResult.initial_pose`) and after it.

Causes, first that applies:
  recognition     no landmark the query sees is among the candidates
  matching        a seen landmark is a candidate, but none gives lambda_i correct matches
  verification    a candidate has >= lambda_i correct matches, yet no candidate passed lambda_i inliers
  wrong landmark  the verified landmark's matches are mostly wrong (< half of its inliers correct)
  refinement      the verified pose was within (5 cm, 5 deg), refinement moved it out
  accuracy        right landmark, both poses outside: the error split into < 25 cm / larger
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

CAUSES = ("recognition", "matching", "verification", "wrong landmark", "refinement", "accuracy (< 25 cm)",
          "accuracy (>= 25 cm)")


def within(err: tuple[float, float] | None, t_m: float = 0.05, r_deg: float = 5.0) -> bool:
    return err is not None and err[0] <= t_m and err[1] <= r_deg


def correct_matches(loc, res, label: int, R: np.ndarray, t: np.ndarray, camera, px: float) -> tuple[int, int]:
    """(matches, correct matches) of the localizer's landmark-wise matching of `label` for the query of
    result `res` (the keypoints Algorithm 1 matches with that landmark, Localizer.landmark_keypoints),
    counted against the GT pose."""
    from pram.geometry import project_points
    if res.labels is None:
        return 0, 0
    q_idx = loc.landmark_keypoints(res.labels, label)
    if len(q_idx) == 0:
        return 0, 0
    pairs = loc.match_landmark(res.features, label, q_idx)
    if len(pairs) == 0:
        return 0, 0
    uv, z = project_points(loc.xyz[pairs[:, 1]], R, t, camera)
    ok = (z > 0) & (np.linalg.norm(uv - res.features.keypoints[pairs[:, 0]], axis=1) <= px)
    return len(pairs), int(ok.sum())


def analyse_query(loc, points, ds, q: str, scene: str | None, seen_keypoints: int, correct_px: float) -> dict:
    from pram.geometry import pose_error
    from pram.recognition.precision import query_labels
    cam, gt = ds.cameras[q], ds.poses[q]
    res = loc.localize(ds.read_image(q), cam)
    row = {"query": ds.prefix + q, "success": res.success, "reason": res.reason,
           "keypoints": res.num_keypoints, "kept": res.num_kept_keypoints, "candidates": list(res.candidates),
           "landmark": res.landmark, "inliers": res.num_inliers, "initial_inliers": res.initial_inliers,
           "verified_by_covisible": res.verified_by_covisible, "total_ms": res.timings_ms["total"]}
    err = pose_error(res.R, res.t, gt.R, gt.t) if res.success else None
    ini = pose_error(res.initial_pose.R, res.initial_pose.t, gt.R, gt.t) if res.initial_pose is not None else None
    row["error"], row["initial_error"] = err, ini
    seen: dict[int, int] = {}
    if res.features is not None and len(res.features):
        xyz, lab = points.visible_from(scene, gt.R, gt.t, 10)
        gt_lab = query_labels(res.features.keypoints, xyz, lab, cam.K, gt.R, gt.t, res.features.image_size, 5.0)
        counts = np.bincount(gt_lab, minlength=loc.map.num_landmarks + 1)
        seen = {int(k): int(counts[k]) for k in np.nonzero(counts >= seen_keypoints)[0] if k > 0}
    row["seen"] = seen
    tried = {a.label: a for a in res.attempts}
    cands = []
    for lab in res.candidates:
        n, ok = correct_matches(loc, res, lab, gt.R, gt.t, cam, correct_px)
        a = tried.get(lab)
        cands.append({"label": lab, "seen": lab in seen, "matches": n, "correct": ok,
                      "inliers": a.num_inliers if a else None})
    row["candidate_matches"] = cands
    min_in = loc.cfg.min_inliers
    if within(err):
        row["cause"] = None
    elif not any(c["seen"] for c in cands):
        row["cause"] = "recognition"
    elif not res.success:
        row["cause"] = "verification" if any(c["correct"] >= min_in for c in cands) else "matching"
    else:
        acc = next(c for c in cands if c["label"] == res.landmark)
        if acc["correct"] < 0.5 * res.initial_inliers:
            row["cause"] = "wrong landmark"
            better = [c["label"] for c in cands if c["correct"] > acc["correct"] and c["correct"] >= min_in]
            row["better_candidates"] = better
        elif within(ini):
            row["cause"] = "refinement"
        else:
            row["cause"] = "accuracy (< 25 cm)" if err[0] < 0.25 else "accuracy (>= 25 cm)"
    return row


def analyse(work: Path, dataset_args: list[str], seen_keypoints: int = 32, correct_px: float = 10.0,
            overrides: dict[str, dict] | None = None) -> dict:
    from tqdm import tqdm
    from pram.datasets.layout import load_datasets
    from pram.localization.localizer import Localizer
    from pram.recognition.labels import labelled_points
    datasets = load_datasets(dataset_args)
    from pram.work import WorkDir
    work = WorkDir.of(work)
    cfg = work.config()
    loc = Localizer.from_work(work, cfg.updated(overrides) if overrides else cfg)
    points = labelled_points(work)
    rows = []
    for ds in datasets:
        scene = ds.name if len(datasets) > 1 else None
        for q in tqdm([q for q in ds.queries if q in ds.poses], desc="misses", unit="img"):
            rows.append(analyse_query(loc, points, ds, q, scene, seen_keypoints, correct_px))
    return {"work": str(work.root), "datasets": [ds.name for ds in datasets], "queries": len(rows),
            "recall_5cm_5deg": float(np.mean([r["cause"] is None for r in rows])) if rows else 0.0,
            "recall_25cm_2deg": float(np.mean([within(r["error"], 0.25, 2.0) for r in rows])) if rows else 0.0,
            "median_ms": float(np.median([r["total_ms"] for r in rows])) if rows else 0.0,
            "verified_by_covisible": sum(r["verified_by_covisible"] for r in rows),
            "causes": {c: [r["query"] for r in rows if r["cause"] == c] for c in CAUSES}, "rows": rows}


def table(result: dict) -> str:
    lines = [f"{', '.join(result['datasets'])}: {result['queries']} queries, recall (5 cm, 5 deg) "
             f"{result['recall_5cm_5deg']:.2f}, (25 cm, 2 deg) {result['recall_25cm_2deg']:.2f}, median "
             f"{result['median_ms']:.0f} ms per query, {result['verified_by_covisible']} verified by the "
             "co-visible check", "", "| cause | misses | queries |", "|---|---|---|"]
    for c in CAUSES:
        qs = result["causes"][c]
        lines.append(f"| {c} | {len(qs)} | {', '.join(q.rsplit('/', 1)[-1] for q in qs[:8])}"
                     f"{' ...' if len(qs) > 8 else ''} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("work", type=Path)
    p.add_argument("datasets", nargs="+")
    p.add_argument("--seen-keypoints", type=int, default=32)
    p.add_argument("--correct-px", type=float, default=10.0)
    p.add_argument("--set", action="extend", nargs="+", default=[], metavar="SECTION.KEY=VALUE",
                   help="configuration overrides as `pram ... --set` reads them (pram.config.parse_overrides), "
                        "e.g. localizer.covisible_verification_ratio=0")
    p.add_argument("--out", type=Path, default=None, help="also write the table here (markdown)")
    p.add_argument("--json", type=Path, default=None, help="per-query rows")
    args = p.parse_args(argv)
    from pram import PramError
    from pram.config import parse_overrides
    try:
        overrides = parse_overrides(args.set)
    except PramError as e:
        p.error(str(e))
    result = analyse(args.work, args.datasets, args.seen_keypoints, args.correct_px, overrides)
    text = table(result)
    print(text)
    if args.out:
        args.out.write_text(text)
    if args.json:
        args.json.write_text(json.dumps(result, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
