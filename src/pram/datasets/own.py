"""Your own place as a dataset: a plain folder of images, a posed dataset seen without its poses, or an
existing COLMAP (or hloc `sfm`) model with its images.

A plain folder or a COLMAP model becomes a dataset folder inside WORK (WORK/dataset/: images/ a link to
the images, mapping.txt listing every image, gt/ for an imported model's poses, and
mapping_intrinsics.txt "name MODEL W H params..." when one camera was given), so that `pram train` and
`pram localize` work on it unchanged. `checked_datasets` turns the inputs of `pram map` into its datasets.
"""
from __future__ import annotations

import dataclasses
import shutil
from collections.abc import Sequence
from pathlib import Path

from .. import PramError
from ..geometry import Camera, Pose, model_cameras_poses, parse_camera
from ..io_utils import atomic_dir
from ..work import WorkDir
from .layout import (
    PosedDataset,
    load_dataset,
    load_datasets,
    read_queries_with_intrinsics,
    write_colmap_text_model,
)

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm"}
MAPPING_INTRINSICS = "mapping_intrinsics.txt"


def list_images(folder: Path) -> list[str]:
    """Image files under folder (recursively), as paths relative to it, sorted."""
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*")
                  if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file() and not p.name.startswith("."))


def is_plain_images_dir(path: Path | str) -> bool:
    """A folder of images that is not in the posed-image layout."""
    p = Path(path)
    return p.is_dir() and not (p / "mapping.txt").is_file() and not (p / "images").is_dir() \
        and any(q.suffix.lower() in IMAGE_SUFFIXES for q in p.rglob("*"))


def without_poses(ds: PosedDataset) -> PosedDataset:
    """The dataset as SfM sees it: images and intrinsics, no poses at all (query GT poses are only for
    evaluation, which reads them from DATASET/gt itself)."""
    return dataclasses.replace(ds, poses={})


def write_images_dataset(images_dir: Path | str, root: Path | str, camera: Camera | None = None) -> Path:
    """A dataset folder at root for a plain folder of images (every image a mapping image)."""
    images_dir, root = Path(images_dir).resolve(), Path(root)
    if not images_dir.is_dir():
        raise PramError(f"image folder not found: {images_dir}")
    names = list_images(images_dir)
    if len(names) < 2:
        raise PramError(f"{images_dir} holds {len(names)} image(s); SfM needs at least 2 overlapping images")
    bad = [n for n in names if any(c.isspace() for c in n)]
    if bad:
        raise PramError(f"image names with spaces are not supported in pose files: {bad[0]}")
    with atomic_dir(root) as tmp:
        (tmp / "images").symlink_to(images_dir)
        (tmp / "mapping.txt").write_text("".join(f"{n}\n" for n in names))
        (tmp / "queries.txt").write_text("")
        if camera is not None:
            (tmp / MAPPING_INTRINSICS).write_text("".join(f"{n} {camera.line()}\n" for n in names))
    return root


def add_mapping_intrinsics(ds: PosedDataset) -> PosedDataset:
    """The mapping images' intrinsics of DATASET/mapping_intrinsics.txt (written by from-video and for
    a plain folder given --camera), where gt/ gives none."""
    extra = ds.root / MAPPING_INTRINSICS
    if extra.is_file():
        for n, c in read_queries_with_intrinsics(extra).items():
            ds.cameras.setdefault(n, c)
    return ds


def load_own_dataset(root: Path | str) -> PosedDataset:
    """load_dataset plus the mapping images' intrinsics of mapping_intrinsics.txt."""
    return add_mapping_intrinsics(load_dataset(root))


def read_colmap_model(model_dir: Path | str) -> tuple[dict[str, Camera], dict[str, Pose]]:
    """Cameras and poses of the registered images of a COLMAP model (binary or text); an hloc output
    folder stands for its sfm/ model."""
    import pycolmap
    d = Path(model_dir)
    if not d.is_dir():
        raise PramError(f"COLMAP model folder not found: {d}")
    for cand in (d, d / "sfm", d / "sparse" / "0", d / "sparse", d / "0"):
        if any((cand / f"{part}.{ext}").is_file() for part in ("images",) for ext in ("bin", "txt")) \
                and any((cand / f"cameras.{ext}").is_file() for ext in ("bin", "txt")):
            d = cand
            break
    else:
        raise PramError(f"{model_dir} is not a COLMAP model (no cameras.bin/.txt and images.bin/.txt)")
    try:
        rec = pycolmap.Reconstruction(str(d))
    except Exception as e:  # noqa: BLE001 - pycolmap raises plain RuntimeErrors for damaged files
        raise PramError(f"cannot read the COLMAP model in {d} ({type(e).__name__}: {str(e).splitlines()[0][:120]})") \
            from None
    cameras, poses = model_cameras_poses(rec)  # the model's order, so pairs and matches are the same
    if len(poses) < 2:
        raise PramError(f"the COLMAP model in {d} has {len(poses)} registered image(s); at least 2 are needed")
    return cameras, poses


def write_colmap_dataset(model_dir: Path | str, images_dir: Path | str, root: Path | str) -> Path:
    """A posed dataset at root from an existing COLMAP model: its registered images are the mapping
    images, its cameras and poses the ground truth the map is triangulated with."""
    images_dir, root = Path(images_dir).resolve(), Path(root)
    if not images_dir.is_dir():
        raise PramError(f"image folder not found: {images_dir}")
    cameras, poses = read_colmap_model(model_dir)
    names = list(poses)
    missing = [n for n in names if not (images_dir / n).is_file()]
    if missing:
        raise PramError(f"{len(missing)} image(s) of the model are not in {images_dir} (e.g. {missing[0]})")
    with atomic_dir(root) as tmp:
        (tmp / "images").symlink_to(images_dir)
        write_colmap_text_model(tmp / "gt", names, cameras, poses)
        (tmp / "mapping.txt").write_text("".join(f"{n}\n" for n in names))
        (tmp / "queries.txt").write_text("")
    return root


def own_datasets(inputs: Sequence[str | Path], work: WorkDir, *, sfm: bool = False, camera: str | None = None,
                 colmap: str | Path | None = None, images: str | Path | None = None
                 ) -> tuple[list[PosedDataset], Path | None]:
    """The datasets `pram map` maps for these arguments, and the dataset folder made inside WORK (None
    when the inputs were datasets already)."""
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


def checked_datasets(inputs: Sequence[str | Path], work: WorkDir, *, force: bool = False, **kinds
                     ) -> tuple[list[PosedDataset], Path | None]:
    """own_datasets after the checks that come before any work: WORK may be (re)built (a finished map
    only with force), and the datasets' names, cameras and image sizes are valid. `kinds`: the
    keyword arguments of own_datasets."""
    from ..validation import check_map_target, validate_datasets
    check_map_target(work, force)
    datasets, made = own_datasets(inputs, work, **kinds)
    try:
        validate_datasets(datasets)
    except BaseException:
        if made is not None:
            shutil.rmtree(made, ignore_errors=True)
        raise
    return datasets, made
