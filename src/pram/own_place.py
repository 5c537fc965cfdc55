"""Map your own place: `pram map IMAGES_DIR`, `pram map DATASET --sfm`, `pram map --colmap MODEL --images
DIR`. Each becomes a dataset (pram.datasets.own), then the ordinary map job (pram.pipeline.map_datasets):
SfM for images without poses, triangulation with the known poses of an imported model."""
from __future__ import annotations

import logging
import shutil
from collections.abc import Sequence
from pathlib import Path

from . import PramError
from .config import PramConfig
from .datasets.layout import PosedDataset, load_datasets
from .datasets.own import (
    add_mapping_intrinsics,
    is_plain_images_dir,
    load_own_dataset,
    without_poses,
    write_colmap_dataset,
    write_images_dataset,
)
from .geometry import parse_camera
from .io_utils import read_json, write_json
from .work import WorkDir

logger = logging.getLogger("pram")


def own_datasets(inputs: Sequence[str | Path], work: Path | str, *, sfm: bool = False, camera: str | None = None,
                 colmap: str | Path | None = None, images: str | Path | None = None
                 ) -> tuple[list[PosedDataset], Path | None]:
    """The datasets `pram map` maps for these arguments, and the dataset folder made inside WORK (None
    when the inputs were datasets already)."""
    work = WorkDir(work)
    cam = parse_camera(camera) if camera else None
    if colmap is not None:
        if inputs:
            raise PramError("--colmap takes no DATASET arguments (give the images with --images)")
        if images is None:
            raise PramError("--colmap needs --images DIR (the folder the model's image names are relative to)")
        root = write_colmap_dataset(colmap, images, work.own_dataset)
        return [load_own_dataset(root)], root
    if images is not None:
        raise PramError("--images goes with --colmap; a plain image folder is given as IMAGES_DIR")
    if not inputs:
        raise PramError("give DATASET..., an IMAGES_DIR, or --colmap MODEL_DIR --images DIR")
    if len(inputs) == 1 and is_plain_images_dir(inputs[0]):
        root = write_images_dataset(inputs[0], work.own_dataset, cam)
        try:
            return [load_own_dataset(root)], root
        except PramError:
            shutil.rmtree(root, ignore_errors=True)
            raise
    datasets = [add_mapping_intrinsics(ds) for ds in load_datasets(inputs)]
    if cam is not None:
        for ds in datasets:
            for n in ds.mapping:
                ds.cameras[n] = cam
    if sfm:
        datasets = [without_poses(ds) for ds in datasets]
    return datasets, None


def _set_metric(work: Path | str, metric: bool) -> None:
    """Whether the map's unit is the metre, in map_stats.json and datasets.json."""
    work = WorkDir(work)
    for path in (work.map_stats, work.datasets_json):
        if path.is_file():
            d = read_json(path)
            d["metric"] = metric
            write_json(path, d)


def parse_known_distance(text: str) -> tuple[str, str, float]:
    """'NAME_A NAME_B METRES' (as in --scale) -> (a, b, metres)."""
    parts = text.split()
    try:
        a, b, d = parts[0], parts[1], float(parts[2])
    except (IndexError, ValueError):
        raise PramError(f"--scale expects 'IMAGE_A IMAGE_B METRES', got {text!r}") from None
    if len(parts) != 3 or not d > 0:
        raise PramError(f"--scale expects 'IMAGE_A IMAGE_B METRES' with a positive distance, got {text!r}")
    return a, b, d


def scale_to_known_distance(work: Path | str, cfg: PramConfig, a: str, b: str, metres: float) -> float:
    """Scale WORK's SfM model so that the camera centres of images a and b are `metres` apart, then
    rebuild the landmark map from it (the map becomes metric). Returns the scale factor."""
    import numpy as np
    import pycolmap
    from .landmarks.build import build_landmark_map
    work = WorkDir(work)
    dirs = work.scene_model_dirs()
    if len(dirs) != 1:
        raise PramError("--scale works on a single-scene map")
    d = next(iter(dirs.values()))
    rec = pycolmap.Reconstruction(str(d))
    centres = {img.name: np.asarray(img.projection_center()) for img in (rec.images[i] for i in rec.reg_image_ids())}
    for n in (a, b):
        if n not in centres:
            raise PramError(f"--scale: image {n} is not a registered image of the map")
    dist = float(np.linalg.norm(centres[a] - centres[b]))
    if dist <= 0:
        raise PramError(f"--scale: {a} and {b} have the same camera centre")
    factor = metres / dist
    rec.transform(pycolmap.Sim3d(factor, pycolmap.Rotation3d(), np.zeros(3)))
    rec.write(str(d))
    build_landmark_map(work.load_scene_models(), work.features, work.root, cfg.landmarks, cfg.features.name)
    return factor


def checked_datasets(inputs: Sequence[str | Path], work: Path | str, *, force: bool = False, **kinds
                     ) -> tuple[list[PosedDataset], Path | None]:
    """own_datasets after the checks that come before any work: WORK may be (re)built (a finished map
    only with force), and the datasets' names, cameras and image sizes are valid. `kinds`: the
    keyword arguments of own_datasets."""
    from .validation import check_map_target, validate_datasets
    check_map_target(work, force)
    datasets, made = own_datasets(inputs, work, **kinds)
    try:
        validate_datasets(datasets)
    except BaseException:
        if made is not None:
            shutil.rmtree(made, ignore_errors=True)
        raise
    return datasets, made


def map_prepared(datasets: Sequence[PosedDataset], made: Path | None, work: Path | str, cfg: PramConfig, *,
                 imported: bool = False, metric: bool = False, known_distance: str | None = None,
                 force: bool = False) -> dict:
    """The map job on datasets from checked_datasets; the dataset folder made in WORK is removed again
    if the map fails (nothing half-made is left looking finished). force: the finished map WORK holds is
    kept as map.h5.prev."""
    from .pipeline import map_datasets
    from .validation import keep_previous
    known = parse_known_distance(known_distance) if known_distance else None
    if force:
        keep_previous(WorkDir(work).map)
    try:
        summary = map_datasets(datasets, work, cfg)
        if known:
            factor = scale_to_known_distance(work, cfg, *known)
            summary["map_stats"] = read_json(WorkDir(work).map_stats)
            for s in summary["scenes"].values():
                s["metric"], s["scale_factor"] = True, factor
            _set_metric(work, True)
            summary["map_stats"]["metric"] = True
    except BaseException:
        if made is not None:
            shutil.rmtree(made, ignore_errors=True)
        raise
    if imported:
        for s in summary["scenes"].values():
            s["method"] = "triangulation (poses of the imported COLMAP model)"
            s["metric"] = metric
        if not metric and not known:
            _set_metric(work, False)
            summary["map_stats"]["metric"] = False
    summary["dataset"] = str(made) if made else None
    write_json(WorkDir(work).map_summary, summary)
    return summary


def map_own_place(inputs: Sequence[str | Path], work: Path | str, cfg: PramConfig | None = None, *,
                  sfm: bool = False, camera: str | None = None, colmap: str | Path | None = None,
                  images: str | Path | None = None, metric: bool = False,
                  known_distance: str | None = None, force: bool = False) -> dict:
    """`pram map` for every kind of input (the Python API of the command), with its checks: a WORK
    holding a finished map is only rebuilt with force, and bad inputs fail before any work."""
    from .pipeline import config_for
    datasets, made = checked_datasets(inputs, work, force=force, sfm=sfm, camera=camera, colmap=colmap,
                                      images=images)
    return map_prepared(datasets, made, work, cfg or config_for(datasets), imported=colmap is not None,
                        metric=metric, known_distance=known_distance, force=force)
