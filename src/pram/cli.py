"""The `pram` command: parse arguments, call a stage, print its summary."""
from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from . import PramError, __version__

logger = logging.getLogger("pram")


EXIT_INPUT, EXIT_USAGE, EXIT_INTERNAL, EXIT_INTERRUPT, EXIT_TERMINATED, EXIT_PIPE = 1, 2, 3, 130, 143, 141


class Terminated(BaseException):
    """SIGTERM, raised in the main thread so that temporary files are cleaned up on the way out."""


def _on_sigterm(signum, frame):
    raise Terminated()


def _on_unraisable(unraisable) -> None:
    """A signal's exception (Terminated, KeyboardInterrupt) that Python ignored because the handler ran
    inside a __del__ or a weakref callback (Ray's object references have many): the same signal again a
    moment later, so that it reaches the command. Anything else as Python reports it."""
    import signal
    import threading
    sig = {Terminated: signal.SIGTERM, KeyboardInterrupt: signal.SIGINT}.get(type(unraisable.exc_value))
    if sig is None:
        sys.__unraisablehook__(unraisable)
        return
    threading.Timer(0.05, os.kill, (os.getpid(), sig)).start()


def install_signal_handlers() -> None:
    """Python's handlers for SIGTERM (and SIGINT), installed after pycolmap, whose native handler prints
    a stack dump on SIGTERM; a signal whose exception was raised where Python ignores exceptions is sent
    again (`_on_unraisable`)."""
    import signal
    try:
        import pycolmap  # noqa: F401 - installs its handlers at import: ours must come after
    except ImportError:
        pass
    signal.signal(signal.SIGTERM, _on_sigterm)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    sys.unraisablehook = _on_unraisable


def _minutes(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not v >= 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}")
    return v


def _steps(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return v


def _positive(text: str) -> int:
    v = _steps(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {text!r}")
    return v


# --set SECTION.KEY=VALUE ---------------------------------------------------------------------
# Which configuration sections each command uses. map saves every section but the recognizer's into
# WORK/datasets.json (later commands read it); the recognizer is shaped by `train` / `run` / `demo`.
_PRAM_SECTIONS = ("features", "matcher", "pairs", "reconstruction", "sfm", "landmarks", "recognizer", "train",
                  "localizer", "baseline", "evaluation")
SET_SECTIONS: dict[str, tuple[str, ...]] = {
    "map": tuple(s for s in _PRAM_SECTIONS if s != "recognizer"),
    "run": _PRAM_SECTIONS,
    "demo": _PRAM_SECTIONS,
    "train": ("train", "recognizer"),
    "localize": ("features", "matcher", "localizer"),
    "track": ("features", "matcher", "localizer", "tracker"),
    "evaluate": ("evaluation",),
    "baseline": ("features", "matcher", "pairs", "reconstruction", "sfm", "baseline", "evaluation"),
    "serve": ("features", "matcher", "localizer", "serve"),
    "update": ("pairs", "reconstruction", "landmarks", "sfm"),
}
# named options that set a configuration key: (argparse dest, option) -> section.key
SET_SHORTHANDS: dict[tuple[str, str], str] = {
    ("features", "--features"): "features.name", ("landmarks", "--landmarks"): "landmarks.num_landmarks",
    ("descriptors", "--descriptors"): "landmarks.descriptor_encoding", ("mapper", "--mapper"): "sfm.mapper",
    ("max_steps", "--max-steps"): "train.max_steps", ("max_minutes", "--max-minutes"): "train.max_minutes",
    ("host", "--host"): "serve.host", ("port", "--port"): "serve.port", ("workers", "--workers"): "serve.workers",
    ("queue", "--queue"): "serve.queue_size", ("max_upload_mb", "--max-upload-mb"): "serve.max_upload_mb",
    ("max_pixels", "--max-pixels"): "serve.max_pixels", ("max_tracks", "--max-tracks"): "serve.max_tracks",
}
# recognizer keys pram fills itself
_SET_BY_PRAM = {"recognizer.preset": "chosen by --preset",
                **{f"recognizer.{k}": "filled at training time"
                   for k in ("descriptor_dim", "num_classes", "train_label0_share")}}


def _override_schema() -> dict[str, type]:
    from .config import ServeConfig, TrackerConfig, config_sections
    return {**config_sections(), "tracker": TrackerConfig, "serve": ServeConfig}


def _overrides(args) -> dict[str, dict]:
    """The command's --set values ({section: {key: value}}), checked before any work: known keys of the
    sections the command uses, values of the keys' types, and no disagreement with a named option."""
    if hasattr(args, "overrides"):
        return args.overrides
    items = getattr(args, "set", None) or []
    over: dict[str, dict] = {}
    if items:
        from .config import override_keys, parse_overrides, parse_value
        schema = _override_schema()
        over = parse_overrides(items, schema)
        allowed = SET_SECTIONS.get(args.command, ())
        keys = override_keys(schema)
        for item in items:
            key = item.partition("=")[0].strip()
            section = key.split(".")[0]
            if section not in allowed:
                where = "; the recognizer is shaped by pram train / run / demo" if section == "recognizer" else ""
                raise PramError(f"--set {item}: pram {args.command} does not use the {section} section "
                                f"(it takes {', '.join(allowed)}{where})")
            if key in _SET_BY_PRAM:
                raise PramError(f"--set {item}: {key} is {_SET_BY_PRAM[key]}")
        for (dest, option), key in SET_SHORTHANDS.items():
            flag = getattr(args, dest, None)
            section, name = key.split(".")
            if flag is None or name not in over.get(section, {}) or section not in allowed:
                continue
            try:
                same = parse_value(str(flag), keys[key]) == over[section][name]
            except ValueError:
                continue  # the option's own check says what is wrong with it
            if not same:
                raise PramError(f"{option} {flag} and --set {key}={over[section][name]} disagree: give one of them")
    args.overrides = over
    return over


def _pram_overrides(over: dict[str, dict]) -> dict[str, dict]:
    """The PramConfig part of a command's --set values (not tracker / serve)."""
    return {k: v for k, v in over.items() if k not in ("tracker", "serve")}


def _work_config(work, over: dict[str, dict]):
    """A WORK's own configuration (datasets.json) with the command's --set values on top; None without
    --set (the callee then reads the WORK's own)."""
    from .work import WorkDir
    over = _pram_overrides(over)
    return WorkDir.of(work).config().updated(over) if over else None


def _config(args, datasets=None):
    """The job's configuration: the dataset preset, then the command line's overrides (parsed only here)."""
    from .config import PramConfig
    from .pipeline import config_for
    cfg = config_for(datasets, getattr(args, "preset_name", None)) if datasets else PramConfig()
    over: dict[str, dict] = {}
    if getattr(args, "features", None):
        over.setdefault("features", {})["name"] = args.features
    if getattr(args, "landmarks", None):
        v = args.landmarks
        if v != "auto":
            try:
                v = int(v)
            except ValueError:
                raise PramError(f"--landmarks takes a number or 'auto', not {v!r}") from None
            if v < 1:
                raise PramError("--landmarks must be at least 1")
        over.setdefault("landmarks", {})["num_landmarks"] = v
    if getattr(args, "descriptors", None):
        over.setdefault("landmarks", {})["descriptor_encoding"] = args.descriptors
    if getattr(args, "mapper", None):
        over.setdefault("sfm", {})["mapper"] = args.mapper
    cfg = cfg.updated(over) if over else cfg
    sets = _pram_overrides(_overrides(args))  # after the named options (_overrides: the two agree)
    return cfg.updated(sets) if sets else cfg


def _engine(args):
    """The engine of --engine / --ray-address / --workers / --ship-images (a context manager); a one-line
    PramError for Ray missing, an address that does not answer, or Ray options with the local engine."""
    from .engine.base import EngineOptions
    from .engine.choose import engine_for
    return engine_for(EngineOptions(name=getattr(args, "engine", "local") or "local",
                                    address=getattr(args, "ray_address", None), workers=getattr(args, "workers", None),
                                    ship_images=bool(getattr(args, "ship_images", False))))


def _engine_line(d: dict) -> str:
    """The engine of a summary, for the printed tables."""
    if d.get("engine", "local") == "local":
        return "local (this process)"
    return (f"ray at {d.get('address')}: {d.get('nodes')} node(s), {d.get('cpus', 0):g} CPUs, "
            f"{d.get('workers')} workers" + (", images shipped" if d.get("ship_images") else ""))


def _print_table(rows: list[tuple[str, str]], title: str | None = None) -> None:
    if title:
        print(title)
    w = max(len(k) for k, _ in rows) if rows else 0
    for k, v in rows:
        print(f"  {k:<{w}}  {v}")


def _fmt_s(s: float) -> str:
    return f"{s:.1f} s" if s < 600 else f"{s / 60:.1f} min"


def print_map_summary(summary: dict) -> None:
    for scene, s in summary["scenes"].items():
        _print_table([
            ("method", s["method"]),
            ("images registered", f"{s['images_registered']} / {s['images']}"),
            ("image pairs", str(s["pairs"])),
            ("3D points reconstructed", str(s["points3d"])),
            ("mean track length", f"{s['mean_track_length']:.2f}"),
            ("mean reprojection error", f"{s['mean_reprojection_error_px']:.2f} px"),
            *([("matches verified", f"{s['matches_verified']:,} of {s['matches']:,} (epipolar, known poses)")]
              if "matches_verified" in s else []),
        ], title=f"reference model {scene}:")
        if "intrinsics" in s:
            rows = [("intrinsics", s["intrinsics"]), ("verified pairs", str(s["pairs_verified"])),
                    ("models", f"{s['models']} (kept the largest"
                     + (f"; left out models of {s['other_models_images']} images)" if s["other_models_images"] else ")")),
                    ("scale", f"metric (--scale: x {s['scale_factor']:.4g})" if s.get("scale_factor") else
                     "arbitrary (SfM): --scale from a known distance, or evaluate with --align")]
            if s.get("camera_refined"):
                rows.insert(1, ("camera after refinement", s["camera_refined"]))
            if s["unregistered"]:
                rows.append(("not registered", ", ".join(s["unregistered"][:5])
                             + (" ..." if len(s["unregistered"]) > 5 else "")))
            _print_table(rows)
    st = summary.get("map_stats")
    if st:
        rows = [("landmarks", str(st["landmarks"])), ("VRFs", str(st["vrfs"])),
                ("3D points reconstructed", f"{st['points3d_reconstructed']:,}"),
                ("3D points filtered", f"{st['points3d_filtered']:,} (through the covariance filter; "
                                       f"{st.get('points3d_distance_outliers', 0):,} far from the rest dropped)"),
                ("3D points kept", f"{st['points3d_kept']:,} (in the VRFs: landmark-wise matching)"),
                ("3D points stored", f"{st.get('points3d_stored', st['points3d_kept']):,} (map.h5: the kept ones "
                                     "and the pruned ones the refinement uses)"),
                ("pruned from the VRFs", f"{100 * st.get('pruned_share', 0):.1f} % of the filtered points"),
                ("VRF observes (min over landmarks)", f"{100 * st.get('vrf_coverage_kept_min', 0):.0f} % of its points"),
                ("map bytes", f"{st['map_bytes']:,}"),
                ("stored descriptors", f"{st.get('descriptor_encoding', 'float16')}, "
                                       f"{st.get('descriptor_bytes', 0):,} bytes"),
                ("hierarchical map bytes", f"{st['hierarchical_map_bytes']:,}"),
                ("map / hierarchical", f"{100 * st['map_bytes'] / max(st['hierarchical_map_bytes'], 1):.2f} %")]
        if st.get("hierarchical_map_bytes_all_descriptors"):
            rows.append(("map / hierarchical, every keypoint's descriptor",
                         f"{100 * st['map_bytes'] / st['hierarchical_map_bytes_all_descriptors']:.2f} %"))
        _print_table(rows, title="landmark map:")
    _print_table([(k, _fmt_s(v)) for k, v in summary["timings_s"].items()]
                 + [("engine", _engine_line(summary.get("engine", {})))], title="time per stage:")


def print_metrics(m: dict) -> None:
    rows = [("queries localized", f"{m['num_localized']} / {m['num_queries']}"),
            ("median error", f"{100 * m['median_translation_m']:.2f} cm, {m['median_rotation_deg']:.2f} deg")]
    rows += [(f"recall {k}", f"{100 * v:.1f} %") for k, v in m["recall"].items()]
    if m.get("recognition_precision_at_1") is not None:
        rows.append(("recognition precision@1", f"{100 * m['recognition_precision_at_1']:.1f} %"))
    if "timing_ms" in m:
        rows += [(f"time {k} (median)", f"{v:.0f} ms") for k, v in m["timing_ms"].items()]
    counts = m.get("map") if isinstance(m.get("map"), dict) else {}
    if counts.get("landmarks"):
        rows.append(("landmarks", str(counts["landmarks"])))
    for name, key in (("3D points kept", "points3d_kept"), ("3D points stored", "points3d_stored"),
                      ("3D points reconstructed", "points3d_reconstructed")):
        if key in counts:
            rows.append((name, f"{counts[key]:,}"))
    if "map_bytes" in m:
        rows.append(("map bytes", f"{m['map_bytes']:,}"))
    if isinstance(m.get("gt"), str):
        rows.append(("ground truth", m["gt"] + (f" ({m['gt_truth']})" if m.get("gt_truth") else "")))
    _print_table(rows, title=f"{m.get('method', 'pram')} results:")


# ---------------------------------------------------------------------------------------------
# commands


def cmd_map(args) -> int:
    from .datasets.own import checked_datasets
    from .pipeline import map_prepared
    from .work import WorkDir
    work = WorkDir(args.out)
    if getattr(args, "mapper", None) is not None:
        from .mapping.sfm import check_mapper
        check_mapper(args.mapper)  # before any work (a choices= error would be argparse's two lines)
    datasets, made = checked_datasets(args.datasets, work, force=args.force, sfm=args.sfm,
                                      camera=args.camera, colmap=args.colmap, images=args.images)
    cfg = _config(args, datasets)
    with _engine(args) as engine:
        summary = map_prepared(datasets, made, work, cfg, imported=args.colmap is not None,
                               metric=args.metric, known_distance=args.scale, force=args.force, engine=engine)
    print_map_summary(summary)
    if made is not None:
        print(f"dataset of the images: {made} (train / localize use it)")
    print(f"map written to {work.map}")
    return 0


def cmd_update(args) -> int:
    from .update import add_datasets, recover_update, remove_images
    from .work import WorkDir
    work = WorkDir(args.work)
    if bool(args.add) == bool(args.remove):
        if not args.add and not args.remove and work.update_stage.exists():
            print(f"interrupted update {recover_update(work)}")
            return 0
        raise PramError("give --add DATASET... or --remove LIST (one of them)")
    if args.into and not args.add:
        raise PramError("--into goes with --add")
    cfg = _work_config(work, _overrides(args)) if work.datasets_json.is_file() else None
    if args.remove:
        s = remove_images(work, Path(args.remove), cfg)
        _print_table([("images removed", str(s["images_removed"])), ("3D points removed", f"{s['points_removed']:,}"),
                      ("3D points triangulated again", f"{s['points_retriangulated']:,}"),
                      ("landmarks", f"{s['landmarks']} ({len(s['landmarks_retired'])} retired)"),
                      ("3D points kept", f"{s['points3d_kept']:,}"), ("map revision", str(s["revision"])),
                      ("files deleted", ", ".join(s["deleted"]) or "none"),
                      ("time", _fmt_s(s["seconds"]))], title="map update:")
    else:
        s = add_datasets(work, args.add, args.into, cfg)
        _print_table([("images added", str(s["added_images"])), ("scenes", ", ".join(s["scenes"])),
                      ("pairs matched", str(s["matching"]["matched"])),
                      ("landmarks", f"{s['landmarks']} ({len(s['landmarks_new'])} new, "
                                    f"{len(s['landmarks_changed'])} changed)"),
                      ("3D points kept", f"{s['points3d_kept']:,}"), ("map revision", str(s["revision"]))]
                     + [(f"time {k}", _fmt_s(v)) for k, v in s["timings_s"].items()], title="map update:")
        print(f"run `pram train {args.work}` to fine-tune the recognizer for the new landmarks")
    return 0


def cmd_train(args) -> int:
    from .recognition.train import TrainOptions, train_config, train_recognizer
    from .update import recover_update
    from .work import WorkDir
    work = WorkDir(args.work)
    work.info()  # a WORK folder, before any work
    recover_update(work)  # an update killed during its renames is finished first
    over = _overrides(args)
    with _engine(args) as engine:
        s = train_recognizer(work, train_config(work.config().updated(over).train, args.max_minutes, args.max_steps),
                             TrainOptions(preset=args.preset, force=args.force, model_overrides=over.get("recognizer"),
                                          require_resume=args.resume, from_scratch=args.from_scratch,
                                          engine=engine))
    _print_table([(k, str(v)) for k, v in s.items() if not isinstance(v, (dict, list))], title="training:")
    return 0


def cmd_localize(args) -> int:
    from .pipeline import items_from_list, localize_work
    from .validation import check_output_file, image_size_of
    from .work import WorkDir
    work = WorkDir(args.work)
    check_output_file(args.out, [*work.inputs(), args.queries])
    items = items_from_list(Path(args.queries), Path(args.images))
    present = [it for it in items if Path(it[1]).is_file()]
    if not present:
        raise PramError(f"none of the {len(items)} query images is in {args.images} (first: {items[0][1]})")
    if len(present) < len(items):
        logger.warning("%d of %d query images are missing from %s", len(items) - len(present), len(items),
                       args.images)
    for name, path, cam in present:  # before the model is loaded
        size = image_size_of(path)
        if size is not None and size != (int(cam.width), int(cam.height)):
            raise PramError(f"query {name}: intrinsics in {args.queries} are for {cam.width}x{cam.height}, "
                            f"the image is {size[0]}x{size[1]}")
    with _engine(args) as engine:
        run = localize_work(work, items, Path(args.out), _work_config(work, _overrides(args)), engine=engine)
    unread = [n for n, r in run.results.items() if not r.success and r.reason and "image" in r.reason
              and ("not found" in r.reason or "cannot read" in r.reason)]
    if len(unread) == len(items):
        raise PramError(f"none of the {len(items)} query images could be read (first: {unread[0]})")
    print(f"localized {run.num_localized} / {len(items)} queries -> {args.out} (engine: {args.engine})")
    _print_table([(k, f"{v:.0f} ms") for k, v in run.timing_ms.items()], title="median time per query:")
    return 0


def gt_record(gt: Path) -> dict:
    """METRICS.json's record of the ground truth it was measured against: the GT folder and, where the
    dataset's pram.json says, where its poses came from (a pseudo GT file, KinectFusion, ...)."""
    from .datasets.prepare import dataset_truth
    rec = {"gt": str(gt.resolve())}
    truth = dataset_truth(gt.resolve().parent)
    if truth:
        rec["gt_truth"] = truth
    return rec


def cmd_evaluate(args) -> int:
    from .evaluation.metrics import evaluate_pose_file
    from .io_utils import write_json
    from .validation import check_output_file
    if args.json:
        gt = Path(args.gt)
        inputs = [args.poses, args.queries, gt / "images.txt", gt / "cameras.txt"]
        if args.align and Path(args.align).is_dir():  # the WORK's files (its model, datasets.json, ...) too
            inputs += [p for p in Path(args.align).rglob("*") if p.is_file()]
        check_output_file(args.json, inputs, "--json")
    from .config import PramConfig
    ecfg = PramConfig().updated(_overrides(args)).evaluation  # the defaults and --set (no WORK's)
    if args.align:
        from .evaluation.align import evaluate_pose_file_aligned
        from .work import WorkDir
        m = evaluate_pose_file_aligned(Path(args.poses), Path(args.gt), Path(args.queries), WorkDir(args.align),
                                       thresholds=ecfg.thresholds, rotation_warn_deg=ecfg.align_rotation_warn_deg)
    else:
        m = evaluate_pose_file(Path(args.poses), Path(args.gt), Path(args.queries), thresholds=ecfg.thresholds)
    m["method"] = "pram"
    m.update(gt_record(Path(args.gt)))
    if "alignment" in m:
        a = m["alignment"]
        _print_table([("mapping images aligned", f"{a['inliers']} inliers / {a['images']}"),
                      ("scale", f"{a['scale']:.6g}"),
                      ("centre error after alignment (median / max)",
                       f"{a['median_centre_error']:.4f} / {a['max_centre_error']:.4f} (GT units)"),
                      ("camera orientation error after alignment (median / max)",
                       f"{a['median_rotation_error_deg']:.2f} / {a['max_rotation_error_deg']:.2f} deg")],
                     title="alignment to the ground truth:")
    if args.json:  # before printing: a closed stdout must not lose the file
        write_json(args.json, m)
    print_metrics(m)
    return 0


def cmd_run(args) -> int:
    from .datasets.layout import load_datasets
    from .pipeline import run_pram
    from .validation import check_map_target, check_output_file
    from .work import WorkDir
    work = WorkDir(args.out)
    check_map_target(work, args.force)
    if args.json:
        check_output_file(args.json, work.inputs(), "--json")
    datasets = load_datasets(args.datasets)
    cfg = _config(args, datasets)
    with _engine(args) as engine:
        m = run_pram(datasets, work, cfg, preset=args.preset,
                     max_minutes=args.max_minutes, max_steps=args.max_steps, report=args.report, force=args.force,
                     model_overrides=_overrides(args).get("recognizer"), engine=engine)
    if args.json:
        from .io_utils import write_json
        write_json(args.json, m)
    print_metrics(m)
    return 0


def cmd_baseline(args) -> int:
    from .baseline.run import run_baseline
    from .validation import check_output_dir, check_output_file
    from .work import WorkDir
    work = WorkDir(args.out)
    check_output_dir(work.root)
    if args.json:
        check_output_file(args.json, work.inputs(), "--json")
    m = run_baseline(args.datasets, work, features=args.features, overrides=_overrides(args) or None)
    if args.json:
        from .io_utils import write_json
        write_json(args.json, m)
    print_metrics(m)
    return 0


def cmd_demo(args) -> int:
    from .demo.run import demo_config, run_demo
    from .validation import check_map_target
    from .work import WorkDir
    work = WorkDir(args.out)
    check_map_target(work, args.force)
    over = _overrides(args)
    max_minutes = args.max_minutes
    if max_minutes is None and "max_minutes" not in over.get("train", {}):
        max_minutes = 8.0  # the demo's cap; --set train.max_minutes=M sets another
    m = run_demo(work, seed=args.seed, max_minutes=max_minutes, force=args.force,
                 cfg=demo_config().updated(over), model_overrides=over.get("recognizer"))
    print_metrics(m)
    print(f"report: {work.report}")
    return 0


def cmd_track(args) -> int:
    from .geometry import parse_camera
    from .localization.sequence import read_frame_list, track_to_files, video_frame_count, video_frames
    from .work import WorkDir
    try:
        camera = parse_camera(args.camera) if args.camera else None
    except PramError as e:
        raise PramError(f"--camera: {e}") from None
    if args.video:
        if args.images or args.list:
            raise PramError("give either --video or --images with --list, not both")
        if camera is None:
            raise PramError("--video needs --camera 'MODEL W H PARAMS...'")
        frames = video_frames(Path(args.video), camera, args.step, args.max_frames)
        n = video_frame_count(args.video)
        total = None if n is None else -(-n // args.step)
        if args.max_frames is not None and total is not None:
            total = min(total, args.max_frames)
    else:
        if not (args.images and args.list):
            raise PramError("give --images DIR and --list ORDERED_LIST (or --video FILE)")
        frames = read_frame_list(Path(args.list), Path(args.images), camera)[::args.step][:args.max_frames]
        total = len(frames)
    over = _overrides(args)
    tracker_cfg = None
    if "tracker" in over:
        from .config import TrackerConfig, updated_section
        tracker_cfg = updated_section(TrackerConfig(), over["tracker"], "tracker")
    s = track_to_files(WorkDir(args.work), frames, Path(args.out), args.json, total=total, cfg=tracker_cfg,
                       config=_work_config(args.work, over))
    _print_table([("frames", str(s["num_frames"])),
                  ("tracked / relocalized / lost", f"{100 * s['tracked_share']:.0f} / "
                   f"{100 * s['relocalized_share']:.0f} / {100 * s['lost_share']:.0f} %"),
                  ("median time per frame", f"{s['median_ms_per_frame']:.0f} ms")], title="tracking:")
    print(f"{s['num_localized']} poses -> {args.out}")
    return 0


def cmd_data_prepare(args) -> int:
    from .datasets.prepare import dataset_truth, prepare_dataset
    out = prepare_dataset(args.kind, Path(args.src), Path(args.out), link_images=not args.copy,
                          scenes=args.scenes, mapping_stride=args.mapping_stride, query_stride=args.query_stride,
                          pgt=Path(args.pgt) if args.pgt else None)
    for p in out:
        truth = dataset_truth(p)
        print(f"prepared {p}" + (f" (poses: {truth})" if truth else ""))
    return 0


def serve_settings(args):
    """`pram serve`'s ServeConfig (its flags, then --set serve.*) and the map loader (None: each WORK
    with its own configuration; with --set of a localization key, a loader that applies it)."""
    from .config import ServeConfig
    given = dict(host=args.host, port=args.port, workers=args.workers, queue_size=args.queue,
                 max_upload_mb=args.max_upload_mb, max_pixels=args.max_pixels, max_tracks=args.max_tracks,
                 torch_threads=args.torch_threads)
    cfg = ServeConfig(**{k: v for k, v in given.items() if v is not None})
    over = _overrides(args)
    if "serve" in over:
        from .config import updated_section
        cfg = updated_section(cfg, over["serve"], "serve")
    loader = None
    if _pram_overrides(over):
        def loader(work):  # each WORK's own configuration with --set on top, at load and at reload
            from .localization.localizer import Localizer
            return Localizer.from_work(work, _work_config(work, over))
    return cfg, loader


def cmd_serve(args) -> int:
    from .service.server import serve
    cfg, loader = serve_settings(args)

    def ready(url, names, threads=""):
        print(f"pram serve: {len(names)} map(s) ({', '.join(names)}) at {url}" + (f" ({threads})" if threads else ""),
              flush=True)
    serve(args.works, cfg, args.token_file, log_level="info" if args.verbose else "warning", on_ready=ready,
          loader=loader)
    return 0


def cmd_query(args) -> int:
    from .client import PramClient, pose_line
    from .service.server import read_token
    client = PramClient(args.url, read_token(args.token_file))
    if args.track:
        answer = client.track(args.track, Path(args.image), args.camera, args.map)
    else:
        answer = client.localize(Path(args.image), args.camera, args.map)
    if not answer.get("success"):
        raise PramError(f"{Path(args.image).name} not localized: {answer.get('reason')}")
    print(pose_line(Path(args.image).name, answer))
    return 0


def cmd_data_from_video(args) -> int:
    from .geometry import parse_camera
    from .datasets.video import VideoConfig, dataset_from_video
    cfg = VideoConfig(fps=args.fps or None, query_every=args.query_every)
    if args.blur_ratio is not None:
        cfg.blur_ratio = args.blur_ratio
    s = dataset_from_video(Path(args.video), Path(args.out), cfg,
                           camera=parse_camera(args.camera) if args.camera else None)
    _print_table([("frames sampled", str(s["sampled"])), ("blurred (skipped)", str(s["blurred"])),
                  ("near-duplicates (skipped)", str(s["duplicates"])), ("mapping images", str(s["mapping"])),
                  ("queries", str(s["queries"])), ("frame size", s["size"])], title=f"dataset {args.out}:")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pram", description="Visual localization by sparse 3D landmark recognition.")
    p.add_argument("--version", action="version", version=f"pram {__version__}")
    p.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = p.add_subparsers(dest="command", required=True)
    from .config import OVERRIDE_SYNTAX

    def set_option(sp, command):
        sp.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help=f"a configuration value, repeatable ({OVERRIDE_SYNTAX}); sections: "
                             f"{', '.join(SET_SECTIONS[command])}")

    def feats(sp):
        from .features import EXTRACTORS
        sp.add_argument("--features", choices=list(EXTRACTORS), default=None,
                        help="local features (default xfeat + LighterGlue)")

    def train_limits(sp):
        sp.add_argument("--max-steps", type=_steps, default=None,
                        help="train exactly this many steps; default: 10,000 steps or fewer when the validation "
                             "precision stops rising (either way the same WORK and seed give the same model)")
        sp.add_argument("--max-minutes", type=_minutes, default=None,
                        help="training time cap, 30 by default (a run it stops is not reproducible)")

    def engine(sp, what):
        sp.add_argument("--engine", choices=["local", "ray"], default="local",
                        help=f"where {what} runs: local (this process, the default) or ray (a Ray cluster; "
                             'pip install "pram[ray]")')
        sp.add_argument("--ray-address", default=None, metavar="ADDR",
                        help="--engine ray: join the running cluster at ADDR (host:port of `ray start --head`, "
                             "or auto); default $RAY_ADDRESS, else a local Ray started for this command")
        sp.add_argument("--workers", type=_positive, default=None, metavar="N",
                        help="--engine ray: parallel workers (default: one per CPU of the cluster); training: "
                             "N DDP workers (default 1)")
        sp.add_argument("--ship-images", action="store_true",
                        help="--engine ray: send the images' bytes to the workers (default: workers read the "
                             "image files, which must be on a path every node sees)")

    def preset(sp):
        from .config import DATASET_PRESETS
        sp.add_argument("--dataset-preset", dest="preset_name", default=None, choices=sorted(DATASET_PRESETS),
                        help="dataset preset (7scenes, 12scenes, cambridge, aachen, indoor, building); "
                             "default: from the dataset's pram.json")

    sp = sub.add_parser("map", help="build the landmark map of datasets, a folder of images or a COLMAP model")
    sp.add_argument("datasets", nargs="*", help="DATASET... or one plain IMAGES_DIR (structure from motion)")
    sp.add_argument("--out", required=True)
    sp.add_argument("--sfm", action="store_true", help="map the datasets as if their images had no poses")
    sp.add_argument("--mapper", default=None, metavar="incremental|global",
                    help="SfM of images without poses (a plain IMAGES_DIR, --sfm): pycolmap's incremental "
                         "mapper (the default) or its global one (GLOMAP); sets sfm.mapper")
    sp.add_argument("--camera", default=None, help="one shared camera 'MODEL W H params...' for the mapping images")
    sp.add_argument("--colmap", default=None, metavar="MODEL_DIR", help="import an existing COLMAP / hloc model")
    sp.add_argument("--images", default=None, help="with --colmap: the folder of the model's images")
    sp.add_argument("--metric", action="store_true", help="with --colmap: the model's scale is metres")
    sp.add_argument("--scale", default=None, metavar="'IMAGE_A IMAGE_B METRES'",
                    help="make an SfM / imported map metric: the two images' camera centres are METRES apart")
    feats(sp)
    preset(sp)
    sp.add_argument("--landmarks", default=None, help="landmarks per scene: a number or 'auto'")
    sp.add_argument("--force", action="store_true",
                    help="rebuild a WORK that holds a finished map (the old one is kept as map.h5.prev)")
    sp.add_argument("--descriptors", choices=["float16", "int8", "pq"], default=None,
                    help="how the map stores point descriptors (default: LandmarkConfig.descriptor_encoding)")
    engine(sp, "feature extraction and pair matching")
    set_option(sp, "map")
    sp.set_defaults(func=cmd_map)

    sp = sub.add_parser("train", help="train the landmark recognizer of a map")
    sp.add_argument("work")
    sp.add_argument("--preset", choices=["cpu", "paper"], default="cpu")
    train_limits(sp)
    sp.add_argument("--force", action="store_true",
                    help="start afresh from a checkpoint of another preset and replace recognizer.pt even by "
                         "a worse model (the old ones are kept as *.prev)")
    sp.add_argument("--resume", action="store_true",
                    help="go on from the last checkpoint (WORK/recognizer_last.pt, written every minute and at the "
                         "end) of this map and training configuration, e.g. after a --max-minutes cap or a kill; "
                         "an error when there is none (without --resume a matching checkpoint is resumed too, and "
                         "a missing one starts afresh)")
    engine(sp, "training")
    sp.add_argument("--from-scratch", action="store_true",
                    help="after `pram update`: train a new recognizer instead of fine-tuning the updated one")
    set_option(sp, "train")
    sp.set_defaults(func=cmd_train)

    sp = sub.add_parser("update", help="add images to a map or remove images from it, without a rebuild")
    sp.add_argument("work")
    sp.add_argument("--add", nargs="+", default=None, metavar="DATASET",
                    help="datasets whose mapping images join the map: posed ones as new scenes or --into SCENE, "
                         "unposed ones --into SCENE (registered against its model)")
    sp.add_argument("--into", default=None, metavar="SCENE",
                    help="with --add: the scene the images join (the same world frame)")
    sp.add_argument("--remove", default=None, metavar="LIST",
                    help="a file of reference image names, one a line: they leave every file of WORK")
    set_option(sp, "update")
    sp.set_defaults(func=cmd_update)

    sp = sub.add_parser("localize", help="localize query images")
    sp.add_argument("work")
    sp.add_argument("--queries", required=True, help="list 'name MODEL W H params...'")
    sp.add_argument("--images", required=True)
    sp.add_argument("--out", required=True)
    engine(sp, "localization")
    set_option(sp, "localize")
    sp.set_defaults(func=cmd_localize)

    sp = sub.add_parser("track", help="localize an ordered image sequence or a video frame to frame")
    sp.add_argument("work")
    sp.add_argument("--images", default=None, help="folder the names of --list are relative to")
    sp.add_argument("--list", default=None, help="ordered frames: 'name' or 'name MODEL W H PARAMS...' a line")
    sp.add_argument("--video", default=None, help="a video file instead of --images/--list (OpenCV)")
    sp.add_argument("--camera", default=None, help="'MODEL W H PARAMS...' (COLMAP intrinsics of the frames)")
    sp.add_argument("--out", required=True, help="POSES.txt of the localized frames")
    sp.add_argument("--json", default=None, help="STATS.json: shares of tracked/relocalized/lost frames, times")
    sp.add_argument("--step", type=_positive, default=1, help="use every N-th frame")
    sp.add_argument("--max-frames", type=_positive, default=None, help="stop after this many frames")
    set_option(sp, "track")
    sp.set_defaults(func=cmd_track)

    sp = sub.add_parser("evaluate", help="compare a pose file with ground truth")
    sp.add_argument("poses")
    sp.add_argument("--gt", required=True)
    sp.add_argument("--queries", required=True)
    sp.add_argument("--json", default=None)
    sp.add_argument("--align", default=None, metavar="WORK",
                    help="first align WORK's map (SfM, any scale) to the GT by its mapping-image centres")
    set_option(sp, "evaluate")
    sp.set_defaults(func=cmd_evaluate)

    sp = sub.add_parser("run", help="map + train + localize + evaluate")
    sp.add_argument("datasets", nargs="+")
    sp.add_argument("--out", required=True)
    sp.add_argument("--json", default=None)
    feats(sp)
    preset(sp)
    sp.add_argument("--landmarks", default=None)
    sp.add_argument("--preset", choices=["cpu", "paper"], default="cpu", help="recognizer preset")
    train_limits(sp)
    sp.add_argument("--report", action="store_true", help="also write WORK/report.html")
    sp.add_argument("--force", action="store_true", help="rebuild a WORK that holds a finished map")
    engine(sp, "extraction, matching, training and localization")
    set_option(sp, "run")
    sp.set_defaults(func=cmd_run)

    sp = sub.add_parser("baseline", help="hierarchical baseline (retrieval + 2D-2D matching)")
    sp.add_argument("datasets", nargs="+")
    sp.add_argument("--out", required=True)
    sp.add_argument("--json", default=None)
    feats(sp)
    set_option(sp, "baseline")
    sp.set_defaults(func=cmd_baseline)

    sp = sub.add_parser("demo", help="self-contained demo on a generated scene")
    sp.add_argument("--out", default="pram-demo")
    sp.add_argument("--seed", type=int, default=0)
    sp.add_argument("--max-minutes", type=_minutes, default=None,
                    help="training time cap, 8 by default (the demo trains 1500 steps, about 2.5 min on 2 free cores)")
    sp.add_argument("--force", action="store_true", help="replace an earlier demo in --out")
    set_option(sp, "demo")
    sp.set_defaults(func=cmd_demo)

    from .config import ServeConfig
    serve_defaults = ServeConfig()
    sp = sub.add_parser("serve", help="serve localization over HTTP (POST /v1/localize)")
    sp.add_argument("works", nargs="+", metavar="WORK")
    sp.add_argument("--host", default=None, help=f"default {serve_defaults.host} (loopback only)")
    sp.add_argument("--port", type=int, default=None, help=f"default {serve_defaults.port}")
    sp.add_argument("--token-file", default=None, help="require 'Authorization: Bearer <first line of F>'")
    sp.add_argument("--workers", type=int, default=None,
                    help="localization threads (default 0: one per core, at most 2)")
    sp.add_argument("--queue", type=int, default=None,
                    help=f"requests waiting for a worker; past it 503 with Retry-After (default {serve_defaults.queue_size})")
    sp.add_argument("--torch-threads", type=int, default=None,
                    help="torch threads per worker (default 0: cores // workers, at least 1)")
    sp.add_argument("--max-upload-mb", type=float, default=None, help=f"default {serve_defaults.max_upload_mb:g}")
    sp.add_argument("--max-pixels", type=int, default=None, help=f"default {serve_defaults.max_pixels:,}")
    sp.add_argument("--max-tracks", type=_positive, default=None,
                    help=f"streaming tracks (POST /v1/track) kept at once, least recently used out "
                         f"(default {serve_defaults.max_tracks})")
    set_option(sp, "serve")
    sp.set_defaults(func=cmd_serve)

    sp = sub.add_parser("query", help="localize one image with a running pram serve")
    sp.add_argument("url")
    sp.add_argument("image")
    sp.add_argument("--camera", required=True, help="'MODEL W H PARAMS...'")
    sp.add_argument("--map", default=None)
    sp.add_argument("--token-file", default=None)
    sp.add_argument("--track", default=None, metavar="ID",
                    help="the image is the next frame of the stream ID (POST /v1/track, one tracker per ID)")
    sp.set_defaults(func=cmd_query)

    sp = sub.add_parser("data", help="dataset tools")
    dsub = sp.add_subparsers(dest="data_command", required=True)
    dp = dsub.add_parser("prepare", help="convert an official benchmark into the posed-image layout")
    dp.add_argument("kind", choices=["7scenes", "12scenes", "cambridge", "aachen"])
    dp.add_argument("src")
    dp.add_argument("--out", required=True)
    dp.add_argument("--copy", action="store_true", help="copy images instead of symlinking")
    dp.add_argument("--scenes", nargs="+", default=None, help="convert only these scenes")
    dp.add_argument("--mapping-stride", type=_positive, default=1, help="keep every N-th mapping image")
    dp.add_argument("--query-stride", type=_positive, default=1, help="keep every N-th query")
    dp.add_argument("--pgt", default=None, metavar="PATH",
                    help="7scenes / 12scenes: poses and focal lengths from a pseudo ground truth file, or a folder "
                         "of <scene>_train.txt / <scene>_test.txt (lines 'NAME qw qx qy qz tx ty tz f'); "
                         "without it, the dataset's own poses")
    dp.set_defaults(func=cmd_data_prepare)
    dv = dsub.add_parser("from-video", help="a video -> a dataset of its sharp, distinct frames")
    dv.add_argument("video")
    dv.add_argument("--out", required=True)
    dv.add_argument("--fps", type=float, default=2.0, help="frames sampled per second (0: every frame)")
    dv.add_argument("--query-every", type=int, default=5, help="every k-th kept frame is a query (0: none)")
    dv.add_argument("--camera", default=None, help="'MODEL W H params...' of the video's camera")
    dv.add_argument("--blur-ratio", type=float, default=None, help="skip frames whose sharpness is below this x the median (default 0.2)")
    dv.set_defaults(func=cmd_data_from_video)
    return p


def main(argv: list[str] | None = None) -> int:
    """Exit codes: 0 done, 1 bad input (one line `pram: error: ...`), 2 bad usage (argparse), 3 internal
    error (a bug: please report it), 130 interrupted (Ctrl-C), 143 terminated (SIGTERM), 141 stdout
    closed (`pram ... | head`)."""
    import signal
    signal.signal(signal.SIGTERM, _on_sigterm)  # at once; again after pycolmap's import below
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        install_signal_handlers()
        _overrides(args)  # --set checked before any work
        code = int(args.func(args) or 0)
        sys.stdout.flush()  # here, so that a closed pipe is seen now and not at interpreter exit
        return code
    except PramError as e:
        print(f"pram: error: {e}", file=sys.stderr)
        return EXIT_INPUT
    except KeyboardInterrupt:
        print("\npram: interrupted", file=sys.stderr)  # on its own line after a progress bar
        return EXIT_INTERRUPT
    except Terminated:
        print("\npram: terminated", file=sys.stderr)
        return EXIT_TERMINATED
    except BrokenPipeError:
        # the reader of stdout went away: nothing more to say, and Python's exit flush must not fail
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        return EXIT_PIPE
    except Exception as e:  # noqa: BLE001 - one line for users, the traceback with --debug
        if args.debug or os.environ.get("PRAM_DEBUG"):
            raise
        print(f"pram: internal error: {type(e).__name__}: {e} (run with --debug for the traceback)",
              file=sys.stderr)
        return EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
