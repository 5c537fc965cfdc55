"""Tracking vs single-image localization on ordered sequences, side by side in one run.

    python benchmarks/tracking.py [--work7 W7 --data7 DATASET] [--demo DEMO_WORK] [--json OUT.json]
        [--demo-frames 60]

Every frame of a sequence is localized twice, interleaved frame by frame so that both methods see the
same machine load: by the single-image Localizer (Algorithm 1 on every frame) and by the Tracker
(projection of the landmarks seen last, relocalization with Algorithm 1 when that fails). Sequences:

- 7Scenes (WORK `--work7`, the map of `--data7`, whose gt/ holds the poses of all its frames):
  the 50 queries in frame order (blocks of 10 frames 5 apart, the blocks 55 frames apart); a dense run
  (every 2nd frame of 250-299, what a tracker sees); and a run with a cut (every 2nd frame of 150-199,
  then of 350-399: the camera jumps about 1.4 m to another part of the kitchen).
- the demo room (WORK `--demo`, built on the generated scene in DEMO/scene): views rendered along a
  smooth path at the mapping height (about 2 cm and 2 deg per frame), a run with a cut (half the
  path, then the same path turned 180 deg about the room centre, facing the opposite walls), the path
  at 4x the speed (about 9 cm and 7 deg per frame: a fast camera or a low frame rate) and the path
  with a hand-held camera's jitter (1 cm and 1 deg, independent per frame, on top of the motion).

Recall is over all frames of a sequence (a lost frame is not recalled). Recovery after a cut: the
first frame after it that the single-image localizer localizes within (25 cm, 2 deg) must be localized
within (25 cm, 2 deg) by the tracker too.
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT / "src") not in sys.path:
    sys.path.insert(0, str(ROOT / "src"))
if str(ROOT / "benchmarks") not in sys.path:  # benchmarks/_common.py, also when the tests load this file
    sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import machine, one_line_errors  # noqa: E402

from pram.evaluation.metrics import pose_errors, pose_metrics  # noqa: E402
from pram.geometry import Pose  # noqa: E402


@dataclass
class Sequence:
    name: str
    frames: list  # (name, image path or RGB array or a callable giving it, camera)
    gt: dict[str, Pose]
    cut: int | None = None  # index of the first frame after the cut
    results: dict = field(default_factory=dict)


def run_sequence(loc, seq: Sequence, single_cache: dict, tracker_cfg=None) -> dict:
    """Localize every frame both ways; the single-image results of a frame seen before are reused."""
    from pram.io_utils import read_image
    from pram.localization.tracker import Tracker
    tracker = Tracker(loc, tracker_cfg)
    single, tracked = {}, {}
    for name, source, camera in seq.frames:
        image = source() if callable(source) else source if isinstance(source, np.ndarray) else read_image(source)
        if name not in single_cache:
            single_cache[name] = loc.localize(image, camera)
        single[name] = single_cache[name]
        tracked[name] = tracker.track(image, camera, name)
    return {"single": single, "tracker": tracked}


def summarize(seq: Sequence, out: dict) -> dict:
    names = [n for n, _, _ in seq.frames]
    rows = {}
    for method, res in out.items():
        est = {n: Pose(r.R, np.asarray(r.t).reshape(3)) for n, r in res.items() if r.success}
        errs = pose_errors(est, seq.gt, names)
        m = pose_metrics(errs, ((0.01, 1.0), (0.02, 2.0), (0.05, 5.0), (0.25, 2.0)))
        totals = [res[n].timings_ms["total"] for n in names]
        m["median_ms"], m["mean_ms"] = float(np.median(totals)), float(np.mean(totals))
        m["median_stage_ms"] = {k: float(np.median([res[n].timings_ms.get(k, 0.0) for n in names]))
                                for k in res[names[0]].timings_ms}
        if method == "tracker":
            modes = [res[n].mode for n in names]
            for k in ("tracked", "relocalized", "lost"):
                m[f"{k}_share"] = modes.count(k) / len(modes)
            m["frames"] = {n: {"mode": res[n].mode, "inliers": int(res[n].num_inliers), "reason": res[n].reason,
                               "note": res[n].note} for n in names}
        else:
            m["frames"] = {n: {"inliers": int(res[n].num_inliers)} for n in names}
        m["errors"] = errs
        rows[method] = m
    if seq.cut is not None:
        ok = {meth: [np.isfinite(rows[meth]["errors"][n][0]) and rows[meth]["errors"][n][0] <= 0.25
                     and rows[meth]["errors"][n][1] <= 2.0 for n in names] for meth in rows}
        first = next((i for i in range(seq.cut, len(names)) if ok["single"][i]), None)
        rec_t = next((i for i in range(seq.cut, len(names)) if ok["tracker"][i]), None)
        rows["recovery"] = {
            "cut_frame": names[seq.cut], "first_single_localized": None if first is None else names[first],
            "frames_after_cut_single": None if first is None else first - seq.cut,
            "frames_after_cut_tracker": None if rec_t is None else rec_t - seq.cut,
            "tracker_localizes_it": None if first is None else bool(ok["tracker"][first]),
            "tracker_mode_there": None if first is None else out["tracker"][names[first]].mode}
    for meth in ("single", "tracker"):
        rows[meth]["errors"] = {n: list(e) for n, e in rows[meth]["errors"].items()}
    return rows


# ----------------------------------------------------------------------------------------------
# sequences


def sevenscenes_sequences(data: Path) -> list[Sequence]:
    from pram.datasets.layout import read_queries_with_intrinsics
    from pram.evaluation.metrics import load_gt_poses
    gt = load_gt_poses(data / "gt")
    cams = read_queries_with_intrinsics(data / "queries_with_intrinsics.txt")
    camera = next(iter(cams.values()))

    def frames(idx):
        return [(f"frame-{i:06d}.color.jpg", data / "images" / f"frame-{i:06d}.color.jpg", camera) for i in idx]

    queries = [(n, data / "images" / n, c) for n, c in cams.items()]
    queries.sort(key=lambda x: x[0])
    a, b = list(range(150, 200, 2)), list(range(350, 400, 2))
    return [Sequence("7scenes queries in order", queries, gt),
            Sequence("7scenes dense (250-299, every 2nd)", frames(range(250, 300, 2)), gt),
            Sequence("7scenes cut (150-199 -> 350-399, every 2nd)", frames(a + b), gt, cut=len(a))]


def demo_path(num_frames: int, start_deg: float, span_deg: float, shake_m: float = 0.0, shake_deg: float = 0.0,
              seed: int = 0) -> list[Pose]:
    """A smooth path between the mapping loop (radius ~0.9 m, looking outwards) and the room centre,
    with a slowly varying height, heading, pitch and roll; shake_m / shake_deg: a hand-held camera's
    jitter, independent Gaussian offsets of every frame's position (m, per axis) and angles (deg)."""
    from pram.demo import scene as scene_mod
    from pram.demo.common import look_pose
    c = np.array([scene_mod.ROOM_SIZE[0] / 2, scene_mod.ROOM_SIZE[1] / 2])
    poses = []
    rng = np.random.default_rng(seed)
    for k in range(num_frames):
        s = k / max(num_frames - 1, 1)
        th = np.radians(start_deg + span_deg * s)
        r = 0.75 + 0.08 * np.sin(2 * np.pi * s)
        pos = np.array([*(c + r * np.array([np.cos(th), np.sin(th)])), 1.5 + 0.08 * np.sin(3 * np.pi * s)])
        dp, da = rng.normal(0.0, shake_m, 3), rng.normal(0.0, shake_deg, 3)
        poses.append(look_pose(pos + dp, np.degrees(th) + 8 * np.sin(2 * np.pi * s) + da[0],
                               -20 + 4 * np.sin(np.pi * s) + da[1], 1.5 * np.sin(4 * np.pi * s) + da[2]))
    return poses


def demo_sequences(demo_work: Path, num_frames: int) -> list[Sequence]:
    from pram.demo.common import demo_camera
    from pram.demo.scene import build_scene, render_view
    from pram.io_utils import read_json
    info = read_json(demo_work / "scene" / "scene.json")
    scene = build_scene(int(info["seed"]))
    camera = demo_camera(640, 480)
    rng = np.random.default_rng(7)
    rendered: dict[str, np.ndarray] = {}

    def frames(prefix, poses):
        out = []
        for i, p in enumerate(poses):
            name = f"{prefix}_{i:03d}.png"

            def image(name=name, p=p):
                if name not in rendered:  # noise-free rendering + sensor-like noise, once per frame
                    img = render_view(scene, camera, p).image.astype(np.float32)
                    img = img * rng.uniform(0.9, 1.1) + rng.normal(0, 1.5, img.shape)
                    rendered[name] = np.clip(img + 0.5, 0, 255).astype(np.uint8)
                return rendered[name]
            out.append((name, image, camera))
        return out

    span = 1.7 * num_frames  # degrees of the loop: ~1.7 deg and ~2.2 cm per frame
    a = demo_path(num_frames, 15.0, span)
    b = demo_path(num_frames, 195.0, span)
    fast = demo_path(num_frames, 15.0, 4 * span)  # ~9 cm and ~7 deg per frame
    shaky = demo_path(num_frames, 15.0, span, shake_m=0.01, shake_deg=1.0, seed=3)
    fa, fb, ff, fs = frames("path_a", a), frames("path_b", b), frames("path_fast", fast), frames("path_shaky", shaky)
    gt = {n: p for (n, _, _), p in zip(fa + fb + ff + fs, a + b + fast + shaky)}
    half = num_frames // 2
    return [Sequence(f"demo smooth path ({num_frames} frames)", fa, gt),
            Sequence("demo cut (half a path -> the opposite side)", fa[:half] + fb[:num_frames - half], gt, cut=half),
            Sequence("demo fast path (4x the speed)", ff, gt),
            Sequence("demo hand-held path (1 cm, 1 deg of jitter per frame)", fs, gt)]


# ----------------------------------------------------------------------------------------------


def table(summaries: list[tuple[str, dict]]) -> str:
    lines = ["| sequence | frames | method | recall 1 cm, 1° | 2 cm, 2° | 5 cm, 5° | recall 25 cm, 2° | median error | median ms / frame "
             "| mean ms / frame | tracked / relocalized / lost |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, rows in summaries:
        for meth in ("single", "tracker"):
            m = rows[meth]
            share = (f"{100 * m['tracked_share']:.0f} / {100 * m['relocalized_share']:.0f} / "
                     f"{100 * m['lost_share']:.0f} %" if meth == "tracker" else "")
            ratio = (f" ({m['median_ms'] / rows['single']['median_ms']:.2f}x)" if meth == "tracker" else "")
            mean_ratio = (f" ({m['mean_ms'] / rows['single']['mean_ms']:.2f}x)" if meth == "tracker" else "")
            err = (f"{100 * m['median_translation_m']:.1f} cm, {m['median_rotation_deg']:.2f}°"
                   if np.isfinite(m["median_translation_m"]) else "-")
            lines.append(f"| {name if meth == 'single' else ''} | {m['num_queries'] if meth == 'single' else ''} "
                         f"| {'single image' if meth == 'single' else 'tracker'} "
                         f"| {m['recall'].get('0.01m_1deg', float('nan')):.2f} "
                         f"| {m['recall'].get('0.02m_2deg', float('nan')):.2f} | {m['recall']['0.05m_5deg']:.2f} "
                         f"| {m['recall']['0.25m_2deg']:.2f} | {err} | {m['median_ms']:.0f}{ratio} "
                         f"| {m['mean_ms']:.0f}{mean_ratio} | {share} |")
    rec = [(n, r["recovery"]) for n, r in summaries if "recovery" in r]
    if rec:
        lines += ["", "| sequence with a cut | first frame after the cut | first one single-image localizes "
                      "(frames after the cut) | tracker there | tracker's first localized frame after the cut |",
                  "|---|---|---|---|---|"]
        for n, r in rec:
            there = "-" if r["tracker_localizes_it"] is None else \
                f"{'localized' if r['tracker_localizes_it'] else 'NOT localized'} ({r['tracker_mode_there']})"
            lines.append(f"| {n} | {r['cut_frame']} | {r['first_single_localized']} ({r['frames_after_cut_single']}) "
                         f"| {there} | {r['frames_after_cut_tracker']} |")
    return "\n".join(lines)


def tracker_config(assignments: list[str]):
    """--tracker FIELD=VALUE... -> TrackerConfig, each value parsed as `pram track --set tracker.FIELD=VALUE`
    parses it (pram.config.parse_overrides)."""
    from pram import PramError
    from pram.config import TrackerConfig, parse_overrides, updated_section
    try:
        over = parse_overrides([f"tracker.{a}" for a in assignments], {"tracker": TrackerConfig}, option="--tracker")
        return updated_section(TrackerConfig(), over.get("tracker", {}), "tracker")
    except PramError as e:
        raise SystemExit(f"tracking.py: error: {e}") from None


def localizer_overrides(assignments: list[str]) -> dict:
    """--localizer FIELD=VALUE... -> {"localizer": {...}} for PramConfig.updated, each value parsed as
    `pram track --set localizer.FIELD=VALUE` parses it."""
    from pram import PramError
    from pram.config import LocalizerConfig, parse_overrides
    try:
        return parse_overrides([f"localizer.{a}" for a in assignments], {"localizer": LocalizerConfig},
                               option="--localizer")
    except PramError as e:
        raise SystemExit(f"tracking.py: error: {e}") from None


def seed_means(summaries: list[tuple[str, dict]], seeds: list[int]) -> list[tuple[str, dict]]:
    """One row per sequence: each method's recalls and times averaged over the seeds."""
    out = []
    base = [n.rsplit(", seed ", 1)[0] for n, _ in summaries]
    for name in dict.fromkeys(base):
        runs = [r for b, (_, r) in zip(base, summaries) if b == name]
        rows = {}
        for meth in ("single", "tracker"):
            ms = [r[meth] for r in runs]
            m = dict(ms[0])
            m["recall"] = {k: float(np.mean([x["recall"][k] for x in ms])) for k in ms[0]["recall"]}
            for k in ("median_ms", "mean_ms", "median_translation_m", "median_rotation_deg", "tracked_share",
                      "relocalized_share", "lost_share"):
                if k in m:
                    m[k] = float(np.mean([x[k] for x in ms]))
            rows[meth] = m
        out.append((f"{name}, mean of seeds {'/'.join(map(str, seeds))}", rows))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work7", default=None, help="WORK of 7scenes-redkitchen-a (e.g. runs/fixtures/w7)")
    ap.add_argument("--data7", default=str(ROOT.parent / "shared" / "data" / "7scenes-redkitchen-a"))
    ap.add_argument("--demo", default=None, help="WORK of `pram demo` (its scene in DEMO/scene)")
    ap.add_argument("--demo-frames", type=int, default=60)
    ap.add_argument("--json", default=None,
                    help="write every number here, and per frame the errors, inliers and the tracker's mode")
    ap.add_argument("--seeds", type=int, nargs="+", default=[None],
                    help="RANSAC seeds (LocalizerConfig.ransac.seed) to run everything with, one after the "
                         "other: the seed alone moves 7Scenes recall by a few frames (default: WORK's)")
    ap.add_argument("--tracker", action="append", default=[], metavar="FIELD=VALUE",
                    help="a TrackerConfig field for this run, e.g. polish_radius_px=15 (repeatable)")
    ap.add_argument("--localizer", action="append", default=[], metavar="FIELD=VALUE",
                    help="a LocalizerConfig field on top of the WORK's, e.g. pose_backend=pycolmap-lm (repeatable)")
    args = ap.parse_args()
    tracker_cfg = tracker_config(args.tracker)
    loc_over = localizer_overrides(args.localizer)
    if not args.work7 and not args.demo:
        ap.error("give --work7 and/or --demo")
    from pram.localization.localizer import Localizer
    from pram.work import WorkDir
    summaries: list[tuple[str, dict]] = []
    jobs = []
    if args.work7:
        jobs.append((Path(args.work7), lambda: sevenscenes_sequences(Path(args.data7))))
    if args.demo:
        jobs.append((Path(args.demo), lambda: demo_sequences(Path(args.demo), args.demo_frames)))
    t0 = time.perf_counter()
    for work, make in jobs:
        for seed in args.seeds:
            loc = Localizer.from_work(work, WorkDir(work).config().updated(loc_over) if loc_over else None)
            if seed is not None:
                loc.cfg.ransac.seed = seed
            cache: dict = {}
            for seq in make():
                name = seq.name if seed is None else f"{seq.name}, seed {seed}"
                print(f"== {name}: {len(seq.frames)} frames", flush=True)
                rows = summarize(seq, run_sequence(loc, seq, cache, tracker_cfg))
                summaries.append((name, rows))
                s, t = rows["single"], rows["tracker"]
                print(f"   single {s['recall']['0.05m_5deg']:.2f} / {s['median_ms']:.0f} ms (mean {s['mean_ms']:.0f}); "
                      f"tracker {t['recall']['0.05m_5deg']:.2f} / {t['median_ms']:.0f} ms (mean {t['mean_ms']:.0f}), "
                      f"tracked {t['tracked_share']:.2f}",
                      flush=True)
    if len(args.seeds) > 1:
        summaries += seed_means(summaries, args.seeds)
    md = table(summaries)
    print(md)
    print(f"\ncommand: python benchmarks/tracking.py {' '.join(sys.argv[1:])}\nmachine: {machine()}\n"
          f"date: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {time.perf_counter() - t0:.0f} s")
    if args.json:
        from pram.io_utils import write_json
        write_json(args.json, {n: r for n, r in summaries})


if __name__ == "__main__":
    with one_line_errors("tracking.py", "nothing written"):
        main()
