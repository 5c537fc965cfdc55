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
    parse_camera,
    without_poses,
    write_colmap_dataset,
    write_images_dataset,
)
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


def mark_not_metric(work: Path | str) -> None:
    """An imported model's scale is unknown: record it in map_stats.json and datasets.json."""
    work = WorkDir(work)
    for path in (work.map_stats, work.datasets_json):
        if path.is_file():
            d = read_json(path)
            d["metric"] = False
            write_json(path, d)


def map_prepared(datasets: Sequence[PosedDataset], made: Path | None, work: Path | str, cfg: PramConfig, *,
                 imported: bool = False, metric: bool = False) -> dict:
    """The map job on datasets from own_datasets; the dataset folder made in WORK is removed again if
    the map fails (nothing half-made is left looking finished)."""
    from .pipeline import map_datasets
    try:
        summary = map_datasets(datasets, work, cfg)
    except BaseException:
        if made is not None:
            shutil.rmtree(made, ignore_errors=True)
        raise
    if imported:
        for s in summary["scenes"].values():
            s["method"] = "triangulation (poses of the imported COLMAP model)"
            s["metric"] = metric
        if not metric:
            mark_not_metric(work)
            summary["map_stats"]["metric"] = False
    summary["dataset"] = str(made) if made else None
    write_json(WorkDir(work).map_summary, summary)
    return summary


def map_own_place(inputs: Sequence[str | Path], work: Path | str, cfg: PramConfig | None = None, *,
                  sfm: bool = False, camera: str | None = None, colmap: str | Path | None = None,
                  images: str | Path | None = None, metric: bool = False) -> dict:
    """`pram map` for every kind of input (the Python API of the command)."""
    from .pipeline import config_for
    datasets, made = own_datasets(inputs, work, sfm=sfm, camera=camera, colmap=colmap, images=images)
    return map_prepared(datasets, made, work, cfg or config_for(datasets), imported=colmap is not None,
                        metric=metric)
