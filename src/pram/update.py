"""`pram update WORK`: a finished map changed without building it again (docs/architecture.md,
"Updating a map").

- `--remove LIST`: the listed reference images leave every file of WORK: their observations and the
  points only they (or fewer than two images left) saw leave the reference models, their features and
  matches leave features.h5 / matches.h5, their augmented views leave recognizer_views.h5, the map is
  made again with the landmarks kept (those left without points retired, their labels never given
  again), and what cannot be filtered (the *.prev files, the HM's retrieval index, a run's report)
  is deleted. A dataset inside WORK (the demo's scene/, an own place's dataset/) loses the images too.
- `--add DATASET... [--into SCENE]`: posed images join scene SCENE (the same world frame) or, without
  --into, become new scenes of the multi-scene map (a single-scene WORK becomes multi-scene: its names
  take their scene's prefix). Images without poses join --into SCENE only: each is registered against
  that scene's model first (pram.mapping.register: retrieval pairs, 2D-3D matches, absolute pose; those
  that do not register are left out with a warning). Only the new images are extracted, only the pairs
  that touch one are matched, their points are triangulated into the existing model; landmarks keep
  their labels, new points join them or form new landmarks (pram.landmarks.update).

The recognizer is kept and stamped for the updated map (new classes added to its head; pram train then
fine-tunes it). Nothing is lost: an update writes every file it changes into WORK/.update/, then a
journal of the renames that put them in place, then renames them. Killed before the journal, WORK is
as it was (the next `pram update` removes the stage); killed during the renames, the next `pram update`
(or `pram train`) finishes them (`recover_update`).
"""
from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import shutil
import tempfile
import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable, Iterator, Sequence

from . import PramError
from .config import PramConfig
from .io_utils import read_json, write_json
from .work import WorkDir, WorkInfo

logger = logging.getLogger("pram")

JOURNAL = "journal.json"  # in WORK/.update/: written when every staged file is complete
# what a removal deletes rather than filters: made from the previous map or with the removed images,
# and not needed by the updated one (the previous map and recognizer, the last training checkpoint,
# partial features, the HM's retrieval index); any other file of WORK that names a removed image (a
# run's report, pose files, metrics) is deleted too
DERIVED_FILES = ("map.h5.prev", "recognizer.pt.prev", "recognizer_last.pt", "recognizer_last.pt.prev",
                 "features.partial.h5", "matches.partial.h5", "retrieval.h5")


# ---------------------------------------------------------------------------------------------
# the stage and its journal


def _replace(src: Path, dst: Path) -> None:
    """src onto dst by renames (a folder too); repeated after a kill it finishes what is left."""
    if not src.exists():
        return  # renamed before the kill
    if src.is_dir():
        old = dst.with_name("." + dst.name + ".old")
        if dst.exists():
            shutil.rmtree(old, ignore_errors=True)
            os.replace(dst, old)
        os.replace(src, dst)
        shutil.rmtree(old, ignore_errors=True)
    else:
        dst.parent.mkdir(parents=True, exist_ok=True)
        os.replace(src, dst)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


def apply_journal(work: WorkDir) -> None:
    """The renames and deletions of a complete stage, then the stage is gone."""
    stage = work.update_stage
    journal = read_json(stage / JOURNAL)
    for rel in journal["moves"]:
        _replace(stage / rel, work.root / rel)
    for rel in journal["delete"]:
        _remove(work.root / rel)
    shutil.rmtree(stage, ignore_errors=True)


def recover_update(work: WorkDir) -> str | None:
    """An update killed midway: its renames finished when its journal was written ("finished"), else its
    stage removed ("discarded", WORK as before it). None: no update was interrupted."""
    stage = work.update_stage
    if not stage.exists():
        return None
    try:
        complete = isinstance(read_json(stage / JOURNAL), dict)
    except (OSError, ValueError):
        complete = False
    if complete:
        apply_journal(work)
        logger.warning("an interrupted map update was finished (%s)", work.root)
        return "finished"
    shutil.rmtree(stage, ignore_errors=True)
    logger.warning("an interrupted map update was discarded; %s is as it was before it", work.root)
    return "discarded"


def _commit(work: WorkDir, stage: WorkDir, delete: Sequence[str] = ()) -> list[str]:
    """Journal every file of the stage (its path inside the stage is its path in WORK; the reference
    models' folder moves whole) and the files to delete, then apply it. Returns what was replaced."""
    sfm = stage.sfm.relative_to(stage.root)
    moves = [str(sfm)] if stage.sfm.is_dir() else []
    moves += sorted(str(p.relative_to(stage.root)) for p in stage.root.rglob("*")
                    if p.is_file() and not p.relative_to(stage.root).is_relative_to(sfm))
    write_json(stage.root / JOURNAL, {"moves": moves, "delete": [d for d in delete if d not in moves]})
    apply_journal(work)
    return moves


@contextlib.contextmanager
def _staged(work: WorkDir) -> Iterator[WorkDir]:
    """An empty stage (a WORK-shaped folder); removed again if the update fails before its journal."""
    stage = WorkDir(work.update_stage)
    shutil.rmtree(stage.root, ignore_errors=True)
    stage.root.mkdir(parents=True)
    try:
        yield stage
    except BaseException:
        if not (stage.root / JOURNAL).is_file():
            shutil.rmtree(stage.root, ignore_errors=True)
        raise


# ---------------------------------------------------------------------------------------------
# checks before any work


def _check_map(work: WorkDir) -> None:
    if not work.map.is_file() or not work.has_models():
        raise PramError(f"{work.root} holds no finished map (map.h5 and sfm/); run `pram map` first")
    work.info()


def read_name_list(path: Path | str) -> list[str]:
    """Image names, one a line (blank lines and '#' comments skipped)."""
    from .validation import check_image_name
    path = Path(path)
    if not path.is_file():
        raise PramError(f"list of images to remove not found: {path}")
    names = [ln.strip() for ln in path.read_text().splitlines()]
    names = [check_image_name(n, str(path)) for n in names if n and not n.startswith("#")]
    if not names:
        raise PramError(f"{path} lists no image")
    return list(dict.fromkeys(names))


def _scene_images(models: dict) -> dict[str, str]:
    return {im.name: scene for scene, rec in models.items() for im in rec.images.values()}


# ---------------------------------------------------------------------------------------------
# the steps both kinds of update share


def _previous_scenes(work: WorkDir, models: dict) -> dict:
    from .landmarks.update import read_previous_scenes
    stats = read_json(work.map_stats) if work.map_stats.is_file() else {}
    ups = {s: v.get("up") for s, v in stats.get("scenes", {}).items() if isinstance(v, dict)}
    return read_previous_scenes(work.point_labels, models, ups)


def _stage_map(work: WorkDir, stage: WorkDir, models: dict, previous: dict, cfg: PramConfig, what: dict
               ) -> tuple[dict, dict]:
    """The updated landmark map, map_stats.json and map_summary.json in the stage."""
    from .landmarks.update import update_landmark_map
    from .mapfile import load_map
    from .mapping.build import images_without_points
    from .mapping.reconstruction import model_summary
    old = load_map(work.map)
    label_scenes = {i + 1: old.scene_names[s] for i, s in enumerate(old.landmark_scene)}
    features = stage.features if stage.features.is_file() else work.features
    stats, changes = update_landmark_map(models, features, stage, cfg.landmarks, old.feature_name, previous,
                                         old.num_landmarks, label_scenes, old.revision + 1)
    before = read_json(work.map_stats) if work.map_stats.is_file() else {}
    record = {**what, "revision": old.revision + 1, "date": time.strftime("%Y-%m-%d %H:%M:%S"),
              "landmarks_before": before.get("landmarks"), "landmarks_after": stats["landmarks"],
              "scenes": changes}
    stats["updates"] = list(before.get("updates", [])) + [record]
    stats["metric"] = before.get("metric", True)
    write_json(stage.map_stats, stats)
    summary = read_json(work.map_summary) if work.map_summary.is_file() else {"scenes": {}, "timings_s": {}}
    for scene, rec in models.items():
        s = summary.setdefault("scenes", {}).setdefault(scene, {})
        s.update(model_summary(rec))
        s["images_without_points"] = images_without_points(rec)
        s["images"] = len(rec.images)
    summary["scenes"] = {scene: summary["scenes"][scene] for scene in models}
    summary["map_stats"] = stats
    summary.setdefault("updates", []).append({k: v for k, v in record.items() if k != "scenes"})
    write_json(stage.map_summary, summary)
    return stats, record


def _stage_recognizer(work: WorkDir, stage: WorkDir, stats: dict, num_classes: int, added: list[str],
                      removed: set[str], rename: Callable[[str], str] | None = None) -> dict | None:
    """recognizer.pt stamped for the updated map (grown by its new classes) and recognizer_views.h5
    without the removed images' views, in the stage."""
    from .recognition.update import adapt_recognizer, copy_views
    record = None
    if work.recognizer.is_file():
        record = adapt_recognizer(work.recognizer, stage.recognizer, stats["landmarks_id"], num_classes, added,
                                  removed, rename)
    if work.recognizer_views.is_file() and (removed or rename):
        copy_views(work.recognizer_views, stage.recognizer_views, removed, rename)
    return record


def _write_models(stage: WorkDir, models: dict) -> None:
    for scene, rec in models.items():
        d = stage.model_dir(scene, len(models))
        d.mkdir(parents=True, exist_ok=True)
        rec.write(str(d))


# ---------------------------------------------------------------------------------------------
# --remove


def _stage_dataset_edits(work: WorkDir, stage: WorkDir, removed: dict[str, set[str]]) -> list[str]:
    """Datasets inside WORK lose the removed images: their list files and gt/ in the stage, and the
    image files (those really inside WORK) to delete. removed: dataset folder -> names in it."""
    from .datasets.edit import dataset_without_images
    delete = []
    root = work.root.resolve()
    for folder, names in removed.items():
        folder = Path(folder).resolve()
        if not folder.is_relative_to(root) or folder == root:
            continue
        rel = folder.relative_to(root)
        dataset_without_images(folder, names, stage.root / rel)
        for n in sorted(names):
            p = folder / "images" / n
            if p.is_file() and p.resolve().is_relative_to(root):
                delete.append(str(rel / "images" / n))
            elif p.exists():
                logger.warning("%s stays where it is (outside %s)", p.resolve(), work.root)
    return delete


def _files_naming(work: WorkDir, stage: WorkDir, names: set[str], skip: set[str]) -> list[str]:
    """Files of WORK an update neither replaces nor deletes already that name one of `names`."""
    staged = {str(p.relative_to(stage.root)) for p in stage.root.rglob("*") if p.is_file()}
    needles = [n.encode() for n in names]
    out = []
    for p in sorted(work.root.rglob("*")):
        rel = p.relative_to(work.root)
        if not p.is_file() or p.is_symlink() or str(rel) in staged | skip or rel.parts[0] in (
                stage.root.name, work.sfm.name):
            continue
        data = p.read_bytes()
        if any(nd in data for nd in needles):
            logger.warning("update: %s names a removed image; deleted", rel)
            out.append(str(rel))
    return out


def _dataset_of(work: WorkDir, name: str, num_scenes: int) -> tuple[str, str]:
    """(dataset folder, name inside it) of a reference image."""
    locate = work.image_locator()
    path = locate(name) if locate else None
    if path is None:
        return "", name
    rel = name if num_scenes == 1 else name.partition("/")[2]
    return str(path.parents[len(Path(rel).parts)]), rel


def remove_images(work: WorkDir | Path | str, list_file: Path | str, cfg: PramConfig | None = None) -> dict:
    """`pram update WORK --remove LIST` (see the module doc). Returns the summary."""
    from .mapping.update import copy_features, copy_matches, model_without_images
    work = WorkDir.of(work)
    recover_update(work)
    _check_map(work)
    names = read_name_list(list_file)
    cfg = cfg or work.config()
    t0 = time.perf_counter()
    models = work.load_scene_models()
    where = _scene_images(models)
    unknown = [n for n in names if n not in where]
    if unknown:
        raise PramError(f"{list_file}: {len(unknown)} of {len(names)} names are no reference image of {work.root} "
                        f"(e.g. {', '.join(unknown[:3])})")
    drop = set(names)
    for scene, rec in models.items():
        left = sum(im.name not in drop for im in rec.images.values())
        if left < 2:
            raise PramError(f"removing these images would leave scene {scene or 'of the map'} with {left} "
                            f"reference image{'s' if left != 1 else ''}; a scene needs at least 2")
    with _staged(work) as stage:
        locate = work.image_locator()
        updated, counts = {}, {"images_removed": 0, "points_removed": 0, "points_retriangulated": 0}
        for scene, rec in models.items():
            paths = {im.name: locate(im.name) for im in rec.images.values()} if locate else None
            updated[scene], s = model_without_images(rec, drop, cfg.reconstruction, paths)
            for k in counts:
                counts[k] += s[k]
        _write_models(stage, updated)
        copy_features(work.features, stage.features, drop)
        if work.matches.is_file():
            copy_matches(work.matches, stage.matches, drop)
        previous = _previous_scenes(work, models)
        stats, record = _stage_map(work, stage, updated, previous, cfg, {"removed_images": len(drop)})
        num_classes = stats["landmark_ids"] + 1
        _stage_recognizer(work, stage, stats, num_classes, [], drop)
        per_dataset: dict[str, set[str]] = {}
        for n in drop:
            folder, rel = _dataset_of(work, n, len(models))
            if folder:
                per_dataset.setdefault(folder, set()).add(rel)
        delete = _stage_dataset_edits(work, stage, per_dataset)
        delete += [f for f in DERIVED_FILES if (work.root / f).exists()]
        delete += _files_naming(work, stage, drop, set(delete))
        stage_files = _commit(work, stage, delete)
    summary = {**counts, "landmarks": stats["landmarks"], "landmarks_retired": stats["landmarks_retired"],
               "points3d_kept": stats["points3d_kept"], "revision": record["revision"], "files": stage_files,
               "deleted": delete, "seconds": time.perf_counter() - t0}
    logger.info("update: %d images removed, %d landmarks left", len(drop), stats["landmarks"])
    return summary


# ---------------------------------------------------------------------------------------------
# --add


@dataclasses.dataclass
class _Addition:
    """The plan of an --add: where each dataset's images go and under which names."""
    datasets: list  # PosedDataset
    scene_of: dict[str, str]  # dataset name -> scene (existing with --into, else its own name)
    names: dict[str, list[str]]  # dataset name -> the names its mapping images get in the map
    multi: bool  # the updated map has several scenes
    rename: Callable[[str], str] | None  # old names -> names in the updated map (a map becoming multi-scene)


def _plan_addition(work: WorkDir, models: dict, datasets: Sequence, into: str | None) -> _Addition:
    info = work.info()
    scenes = list(info.scenes)
    unposed = [ds for ds in datasets if not ds.has_mapping_poses]
    if unposed and into is None:
        raise PramError(f"{unposed[0].root}: its mapping images have no poses in gt/: give --into SCENE to register "
                        "them against that scene (a new scene needs poses, or its own `pram map`)")
    if into is not None and into not in scenes:
        raise PramError(f"--into {into}: no such scene in {work.root} (scenes: {', '.join(scenes)})")
    if into is None:
        clash = [ds.name for ds in datasets if ds.name in scenes]
        if clash:
            raise PramError(f"scene {clash[0]} is already in {work.root}: give --into {clash[0]} to add images to it")
    multi = len(scenes) + (0 if into else len(datasets)) > 1
    rename = (lambda n, s=scenes[0]: f"{s}/{n}") if multi and len(scenes) == 1 else None
    scene_of = {ds.name: into or ds.name for ds in datasets}
    names = {ds.name: [(f"{scene_of[ds.name]}/" if multi else "") + n for n in ds.mapping] for ds in datasets}
    existing = {(rename or (lambda n: n))(n) for n in _scene_images(models)}
    seen: set[str] = set()
    for ds in datasets:
        for n in names[ds.name]:
            if n in existing or n in seen:
                raise PramError(f"{ds.root}: image {n} is already in the map (a dataset added twice?)")
            seen.add(n)
    return _Addition(list(datasets), scene_of, names, multi, rename)


def _updated_info(info: WorkInfo, plan: _Addition) -> WorkInfo:
    new = dataclasses.replace(info, datasets=list(info.datasets), scenes=list(info.scenes),
                              additions=list(info.additions))
    for ds in plan.datasets:
        path = str(ds.root.resolve())
        if plan.scene_of[ds.name] == ds.name:
            new.datasets.append(path)
            new.scenes.append(ds.name)
        else:
            new.additions.append({"dataset": path, "scene": plan.scene_of[ds.name]})
    return new


def _registration_cameras(ds, names: Sequence[str], raw: dict[str, str], rec, features_path: Path) -> dict:
    """The intrinsics of each new image: its dataset's, else the scene's camera when the model has
    exactly one camera of the image's size."""
    import h5py
    from .geometry import Camera
    by_size: dict[tuple[int, int], dict[str, Camera]] = {}  # distinct intrinsics (by their line) per size
    for c in rec.cameras.values():
        cam = Camera.from_pycolmap(c)
        by_size.setdefault((c.width, c.height), {})[cam.line()] = cam
    cams = {}
    with h5py.File(features_path, "r") as ff:
        for n in names:
            if raw[n] in ds.cameras:
                cams[n] = ds.cameras[raw[n]]
                continue
            w, h = (int(v) for v in ff[n]["image_size"][()])
            same = by_size.get((w, h), {})
            if len(same) != 1:
                raise PramError(f"{ds.root}: image {raw[n]} has no intrinsics (gt/cameras.txt or "
                                f"queries_with_intrinsics.txt) and the scene has {len(same) or 'no'} cameras of its "
                                f"size {w}x{h} to take them from")
            cams[n] = next(iter(same.values()))
    return cams


def _drop_new_images(stage: WorkDir, names: Sequence[str]) -> None:
    """New images left out of an update (not registered): their features and pairs leave the staged files."""
    import h5py
    drop = set(names)
    with h5py.File(stage.features, "a") as f:
        for n in drop:
            if n in f:
                del f[n]
    if stage.matches.is_file():
        with h5py.File(stage.matches, "a") as f:
            for key in [k for k in f if {str(f[k].attrs["name0"]), str(f[k].attrs["name1"])} & drop]:
                del f[key]


def _register_unposed(stage: WorkDir, models: dict, plan: _Addition, datasets: Sequence, cfg: PramConfig,
                      matcher) -> dict:
    """The datasets without poses registered against their scene's model (pram.mapping.register): the
    poses of the images that register are set in their dataset, the others leave the update (with a
    warning; none registered is a PramError). Returns a summary per dataset."""
    import numpy as np
    from .mapping.reconstruction import match_pairs
    from .mapping.register import (bundle_adjust_new_images, contradicted_poses, register_images,
                                   registration_pairs)
    from .mapping.update import add_posed_images, triangulate_new_images
    out = {}
    for ds in datasets:
        if ds.has_mapping_poses:
            continue
        scene = plan.scene_of[ds.name]
        rec = models[scene]
        names = list(plan.names[ds.name])
        raw = dict(zip(names, ds.mapping))
        cams = _registration_cameras(ds, names, raw, rec, stage.features)
        old = sorted(im.name for im in rec.images.values())
        in_model = set(old)
        pairs = registration_pairs(old, names, stage.features, cfg)
        match_pairs(matcher, stage.features, pairs, stage.matches, desc=f"matching (registering {ds.name})")
        poses, report, rounds = {}, {}, 0
        working = rec
        with tempfile.TemporaryDirectory(prefix="pram-register-", dir=stage.root) as tmp:
            # a round: the images not registered yet against the working model, then every registered one
            # bundle-adjusted with the points of its pairs; the next round registers against those points
            while rounds < max(1, cfg.sfm.register_rounds):
                rounds += 1
                pending = [n for n in names if n not in poses]
                if pending:
                    got, rep = register_images(working, pending, cams, stage.features, stage.matches, pairs, cfg.sfm)
                    report.update(rep)
                    poses.update(got)
                if not poses:
                    break
                done = list(poses)
                placed = in_model | set(poses)  # the model's images and the registered new ones
                between = [(a, b) for a, b in pairs if a in placed and b in placed and (a in poses or b in poses)]
                try:
                    working = add_posed_images(rec, done, {n: cams[n] for n in done}, {n: poses[n] for n in done})
                    working, _ = triangulate_new_images(working, stage.features, stage.matches, between,
                                                        Path(tmp) / f"round{rounds}", cfg.reconstruction)
                except PramError:  # nothing to triangulate between them: the PnP poses stand
                    break
                poses.update(bundle_adjust_new_images(working, done))
                for n, why in contradicted_poses(working, poses, cams, stage.features, stage.matches, pairs,
                                                 cfg.sfm).items():
                    del poses[n]  # back with the unregistered ones: the next round tries it again
                    report[n] = {**report[n], "registered": False, "contradicted": why}
        if not poses:
            best = max((r["inliers"] for r in report.values()), default=0)
            raise PramError(f"{ds.root}: none of its {len(names)} images registered against scene {scene} (at most "
                            f"{best} inliers, {cfg.sfm.register_min_inliers} needed): do they show the same place?")
        missed = [n for n in names if n not in poses]
        if missed:
            logger.warning("update: %d of %d images of %s did not register against scene %s and are left out: %s%s",
                           len(missed), len(names), ds.name, scene, ", ".join(missed[:3]), " ..." if len(missed) > 3 else "")
            _drop_new_images(stage, missed)
        for n in names:
            ds.cameras.setdefault(raw[n], cams[n])
            if n in poses:
                ds.poses[raw[n]] = poses[n]
        keep = [n for n in names if n in poses]
        ds.mapping = [raw[n] for n in keep]
        plan.names[ds.name] = keep
        out[ds.name] = {"images": len(names), "registered": len(keep), "not_registered": missed,
                        "contradicted": sorted(n for n in missed if "contradicted" in report.get(n, {})),
                        "pairs": len(pairs), "rounds": rounds,
                        "inliers_median": float(np.median([report[n]["inliers"] for n in keep]))}
    return out


def add_datasets(work: WorkDir | Path | str, dataset_paths: Sequence[Path | str], into: str | None = None,
                 cfg: PramConfig | None = None) -> dict:
    """`pram update WORK --add DATASET... [--into SCENE]` (see the module doc). Returns the summary."""
    from .datasets.layout import load_datasets
    from .features import get_extractor, get_matcher
    from .features.io import extract_images, read_features
    from .mapping.reconstruction import match_pairs, pairs_from_poses, triangulate_known_poses
    from .geometry import model_cameras_poses
    from .mapping.guided import GuidedPairMatcher
    from .mapping.update import (add_posed_images, copy_features, copy_matches, new_image_pairs, renamed_model,
                                 triangulate_new_images)
    from .validation import validate_datasets
    work = WorkDir.of(work)
    recover_update(work)
    _check_map(work)
    if not dataset_paths:
        raise PramError("--add needs at least one DATASET")
    datasets = load_datasets(dataset_paths)
    for ds in datasets:
        ds.prefix = ""
    validate_datasets(datasets)
    cfg = cfg or work.config()
    info = work.info()
    old_models = work.load_scene_models()
    plan = _plan_addition(work, old_models, datasets, into)
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    with _staged(work) as stage:
        new_info = _updated_info(info, plan)
        locate_old = work.image_locator()
        models = {s: (renamed_model(r, plan.rename) if plan.rename else r) for s, r in old_models.items()}
        unrename = {plan.rename(n): n for n in _scene_images(old_models)} if plan.rename else {}

        def old_path(n: str) -> Path | None:
            return locate_old(unrename.get(n, n)) if locate_old else None

        # features: the old ones (renamed for a map becoming multi-scene), then the new images only
        if plan.rename:
            copy_features(work.features, stage.features, rename=plan.rename)
        else:
            shutil.copy2(work.features, stage.features)
        if work.matches.is_file():  # an imported COLMAP model has none: only the new pairs then
            if plan.rename:
                copy_matches(work.matches, stage.matches, rename=plan.rename)
            else:
                shutil.copy2(work.matches, stage.matches)
        extractor = get_extractor(dataclasses.replace(cfg.features, name=info.features))
        sources = {n: ds.image_path(r) for ds in datasets for n, r in zip(plan.names[ds.name], ds.mapping)}
        images = [(n, (lambda d=ds, r=r: d.read_image(r))) for ds in datasets
                  for n, r in zip(plan.names[ds.name], ds.mapping)]
        fsum = extract_images(extractor, images, stage.features, desc="features (new images)", sources=sources)
        timings["features"] = time.perf_counter() - t0
        learned = get_matcher(info.features, cfg.matcher)
        t1 = time.perf_counter()
        registration = _register_unposed(stage, models, plan, datasets, cfg, learned)
        if registration:
            timings["registration"] = time.perf_counter() - t1

        # pairs that touch a new image, matched; the new images triangulated into their scene
        t1 = time.perf_counter()
        by_scene: dict[str, list] = {}
        for ds in datasets:
            by_scene.setdefault(plan.scene_of[ds.name], []).append(ds)
        scene_pairs, scene_views = {}, {}
        for scene, sets in by_scene.items():
            new_names = [n for ds in sets for n in plan.names[ds.name]]
            poses = {n: ds.poses[r] for ds in sets for n, r in zip(plan.names[ds.name], ds.mapping)}
            cameras = {n: ds.cameras[r] for ds in sets for n, r in zip(plan.names[ds.name], ds.mapping)}
            if scene in models:
                old_cameras, old_poses = model_cameras_poses(models[scene])
                scene_pairs[scene] = new_image_pairs(list(old_poses), new_names, {**old_poses, **poses}, cfg.pairs)
                cameras, poses = {**old_cameras, **cameras}, {**old_poses, **poses}
            else:
                scene_pairs[scene] = pairs_from_poses(new_names, poses, cfg.pairs.num_neighbors,
                                                      cfg.pairs.max_view_angle_deg)
            scene_views[scene] = (cameras, poses)
        if cfg.pairs.rule != "nearest":
            logger.warning("update: the new images are paired by the nearest rule (the WORK was mapped with "
                           "pairs.rule=%s)", cfg.pairs.rule)
        msums = []
        for scene, pairs in scene_pairs.items():
            # the matcher pram map used: guided by the known poses (old and new images) when so configured
            matcher = GuidedPairMatcher(*scene_views[scene], cfg.matcher) if cfg.matcher.mapping == "guided" \
                else learned
            msums.append(match_pairs(matcher, stage.features, pairs, stage.matches, desc="matching (new pairs)"))
        msum = {"matched": sum(m["matched"] for m in msums), "skipped": sum(m["skipped"] for m in msums),
                "matcher": cfg.matcher.mapping}
        timings["matching"] = time.perf_counter() - t1

        t1 = time.perf_counter()
        previous = _previous_scenes(work, models)  # before the models take the new images
        order = list(models) + [s for s in by_scene if s not in models]
        updated = {}
        with tempfile.TemporaryDirectory(prefix="pram-update-", dir=stage.root) as tmp:
            for scene in order:
                if scene not in by_scene:
                    updated[scene] = models[scene]
                    continue
                sets = by_scene[scene]
                names = [n for ds in sets for n in plan.names[ds.name]]
                cams = {n: ds.cameras[r] for ds in sets for n, r in zip(plan.names[ds.name], ds.mapping)}
                poses = {n: ds.poses[r] for ds in sets for n, r in zip(plan.names[ds.name], ds.mapping)}
                out_dir = Path(tmp) / (scene or "scene")
                try:
                    if scene in models:
                        rec = add_posed_images(models[scene], names, cams, poses)
                        paths = {**{n: old_path(n) for n in _scene_images({scene: models[scene]}) if old_path(n)},
                                 **sources}
                        updated[scene], _ = triangulate_new_images(rec, stage.features, stage.matches,
                                                                   scene_pairs[scene], out_dir, cfg.reconstruction,
                                                                   paths)
                    else:
                        feats = {n: read_features(stage.features, n) for n in names}
                        updated[scene], _ = triangulate_known_poses(names, cams, poses, feats, stage.matches,
                                                                    scene_pairs[scene], out_dir, cfg.reconstruction,
                                                                    {n: sources[n] for n in names})
                except PramError as e:
                    raise PramError(f"{scene}: {e}") from None
            _write_models(stage, updated)
        timings["reconstruction"] = time.perf_counter() - t1

        t1 = time.perf_counter()
        added = [n for ds in datasets for n in plan.names[ds.name]]
        what = {"added_images": len(added), "datasets": [str(ds.root.resolve()) for ds in datasets],
                "into": into, "new_scenes": [s for s in by_scene if s not in models]}
        stats, record = _stage_map(work, stage, updated, previous, cfg, what)
        timings["landmarks"] = time.perf_counter() - t1
        _stage_recognizer(work, stage, stats, stats["landmark_ids"] + 1, added, set(), plan.rename)
        new_info.metric = info.metric
        write_json(stage.datasets_json, asdict(new_info))
        # the finished map and recognizer this update replaces are kept as *.prev (hard links: the renames
        # below leave their content under those names)
        for path in (work.map, work.recognizer):
            if path.is_file():
                prev = stage.root / (path.name + ".prev")
                try:
                    os.link(path, prev)
                except OSError:
                    shutil.copy2(path, prev)
        timings["total"] = time.perf_counter() - t0
        files = _commit(work, stage)
    new_landmarks = sorted(i for s in record["scenes"].values() for i in s.get("landmarks_new", []))
    changed = sorted(i for s in record["scenes"].values() for i in s.get("landmarks_changed", []))
    logger.info("update: %d images added, %d new landmarks, %d changed", len(added), len(new_landmarks), len(changed))
    return {"added_images": len(added), "features": fsum, "registration": registration, "matching": msum,
            "landmarks": stats["landmarks"],
            "landmarks_new": new_landmarks, "landmarks_changed": changed, "points3d_kept": stats["points3d_kept"],
            "scenes": list(updated), "revision": record["revision"], "timings_s": timings, "files": files}
