"""Pose files and pose-accuracy metrics (the METRICS.json of SPEC.md)."""
from __future__ import annotations

from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from .. import PramError
from ..datasets.layout import read_colmap_text_model
from ..geometry import Pose, pose_error
from ..posefile import read_poses


def recall_key(t_m: float, r_deg: float) -> str:
    """METRICS.json's name of a recall threshold: (0.05, 5.0) -> "0.05m_5deg"."""
    return f"{t_m:g}m_{r_deg:g}deg"


def read_query_list(path: Path | str) -> list[str]:
    path = Path(path)
    if not path.is_file():
        raise PramError(f"query list not found: {path}")
    names = [ln.split()[0] for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise PramError(f"{path}: query listed twice: {', '.join(dup[:3])}")
    return names


def pose_errors(estimates: dict[str, Pose], gt: dict[str, Pose], queries: Sequence[str]) -> dict[str, tuple[float, float]]:
    """Per query (translation error, rotation error in degrees); inf for queries without an estimate."""
    errs = {}
    for q in queries:
        if q not in gt:
            raise PramError(f"no ground-truth pose for query {q}")
        if q in estimates:
            errs[q] = pose_error(estimates[q].R, estimates[q].t, gt[q].R, gt[q].t)
        else:
            errs[q] = (float("inf"), float("inf"))
    return errs


def pose_metrics(errors: dict[str, tuple[float, float]],
                 thresholds: Iterable[tuple[float, float]] | None = None) -> dict:
    """Recall over all queries (a miss counts as not recalled) and median errors over all queries."""
    n = len(errors)
    if n == 0:
        raise PramError("no queries to evaluate")
    dt = np.array([e[0] for e in errors.values()])
    dr = np.array([e[1] for e in errors.values()])
    if thresholds is None:
        from ..config import EvalConfig
        thresholds = EvalConfig().thresholds
    recall = {}
    for t_m, r_deg in thresholds:
        key = recall_key(t_m, r_deg)
        recall[key] = float(np.mean((dt <= t_m) & (dr <= r_deg)))
    return {"num_queries": n, "num_localized": int(np.isfinite(dt).sum()),
            "median_translation_m": float(np.median(dt)), "median_rotation_deg": float(np.median(dr)),
            "recall": recall}


def load_gt_poses(gt_dir: Path | str) -> dict[str, Pose]:
    gt_dir = Path(gt_dir)
    if not gt_dir.is_dir():
        raise PramError(f"ground-truth folder not found: {gt_dir}")
    return read_colmap_text_model(gt_dir)[1]


def evaluate_pose_file(poses_path: Path | str, gt_dir: Path | str, queries_path: Path | str,
                       prefix: str = "", thresholds: Iterable[tuple[float, float]] | None = None) -> dict:
    """`pram evaluate`: compare a pose file with GT. Names in the pose file may carry a scene prefix.
    thresholds: the recall thresholds (metres, degrees); None: EvalConfig's."""
    est = read_poses(poses_path)
    gt = {prefix + k: v for k, v in load_gt_poses(gt_dir).items()}
    queries = [prefix + q for q in read_query_list(queries_path)]
    if not any(q in est for q in queries):
        # a multi-scene pose file evaluated against one scene's gt: match on the un-prefixed name
        stripped = {k.split("/", 1)[-1]: v for k, v in est.items() if "/" in k}
        if any(q in stripped for q in queries):
            est = stripped
    return pose_metrics(pose_errors(est, gt, queries), thresholds)
