"""Checks every command runs on its inputs and outputs before any work starts.

Image names, cameras, poses and output paths are refused here with a one-line `PramError`, so that a
bad input never ends as an internal error after minutes of extraction, never reads or writes outside
the folders given and never replaces a finished artefact by accident.
"""
from __future__ import annotations

import math
import os
import shutil
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from . import PramError
from .work import WorkDir

PREVIOUS_SUFFIX = ".prev"  # a replaced finished artefact is kept under its name + this


def check_image_name(name: str, where: str = "") -> str:
    """A relative POSIX path inside its image folder, usable in every text format pram writes."""
    at = f"{where}: " if where else ""
    if not isinstance(name, str) or not name:
        raise PramError(f"{at}empty image name")
    if any(c.isspace() for c in name):
        raise PramError(f"{at}image name {name!r} contains whitespace (pose and list files are "
                        "space-separated); rename the image")
    if any(ord(c) < 32 or ord(c) == 127 for c in name) or "\\" in name:
        raise PramError(f"{at}image name {name!r} contains a control character or a backslash")
    if name.startswith("/") or (len(name) > 1 and name[1] == ":"):
        raise PramError(f"{at}image name {name!r} is an absolute path; names are relative to the image folder")
    if any(p in ("..", ".", "") for p in name.split("/")):
        raise PramError(f"{at}image name {name!r} leaves or aliases its image folder ('..' or '.')")
    return name


def check_image_names(names: Iterable[str], where: str = "") -> None:
    for n in names:
        check_image_name(n, where)


def check_pose_values(qvec: Sequence[float], tvec: Sequence[float], where: str = "") -> None:
    at = f"{where}: " if where else ""
    q, t = np.asarray(qvec, dtype=np.float64), np.asarray(tvec, dtype=np.float64)
    if q.shape != (4,) or t.shape != (3,):
        raise PramError(f"{at}a pose needs 4 quaternion and 3 translation values")
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(t))):
        raise PramError(f"{at}pose values must be finite numbers (NaN or inf found)")
    if np.linalg.norm(q) < 1e-8:
        raise PramError(f"{at}zero quaternion (not a rotation)")


def check_minutes(value: float, what: str = "--max-minutes") -> float:
    if value is None or not math.isfinite(value) or value < 0:
        raise PramError(f"{what} must be a finite number >= 0, got {value}")
    return float(value)


# ---------------------------------------------------------------------------------------------
# Datasets


def image_size_of(path: Path) -> tuple[int, int] | None:
    """(width, height) from the file header (no decoding); None if unknown (left to the reader)."""
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - Pillow comes with matplotlib
        return None
    try:
        with Image.open(path) as im:
            return int(im.size[0]), int(im.size[1])
    except Exception:  # noqa: BLE001 - an unreadable file is reported by read_image with its reason
        return None


def check_mapping_image_sizes(datasets: Sequence, max_report: int = 3) -> None:
    """Each mapping image with a GT camera must have that camera's size (a mis-sized image would get
    no 3D points and the map would still call it registered)."""
    bad = []
    for ds in datasets:
        for n in ds.mapping:
            cam = ds.cameras.get(n)
            if cam is None:
                continue
            size = image_size_of(ds.image_path(n))
            if size is not None and size != (int(cam.width), int(cam.height)):
                bad.append(f"{ds.image_path(n)} is {size[0]}x{size[1]}, its camera {cam.width}x{cam.height}")
    if bad:
        more = f" (and {len(bad) - max_report} more)" if len(bad) > max_report else ""
        raise PramError("image size does not match its camera in gt/cameras.txt: " + "; ".join(bad[:max_report]) + more)


def validate_datasets(datasets: Sequence, check_sizes: bool = True) -> None:
    """Names, cameras and poses were checked when read (datasets.layout); here what needs the images."""
    for ds in datasets:
        check_image_names(ds.mapping + ds.queries, str(ds.root))
    if check_sizes:
        check_mapping_image_sizes(datasets)


# ---------------------------------------------------------------------------------------------
# Outputs


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def _nearest_existing(path: Path) -> Path:
    p = path.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def check_output_file(path: Path | str, protected: Iterable[Path | str] = (), what: str = "--out") -> Path:
    """An output file pram may write: not a folder, not one of the command's own inputs, in a folder
    that exists or can be made and is writable."""
    path = Path(path)
    if str(path) == "" or path.name in ("", ".", ".."):
        raise PramError(f"{what} {str(path)!r} is not a file name")
    if path.is_dir():
        raise PramError(f"{what} {path} is a folder; give a file name")
    for p in protected:
        p = Path(p)
        if path.absolute() == p.absolute() or _same_file(path, p):
            raise PramError(f"{what} {path} is one of this command's inputs; choose another file")
    parent = _nearest_existing(path.parent)
    if not parent.is_dir():
        raise PramError(f"{what} {path}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise PramError(f"{what} {path}: cannot write in {parent}")
    return path


def check_output_dir(path: Path | str, what: str = "--out") -> Path:
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise PramError(f"{what} {path} is a file, not a folder")
    parent = _nearest_existing(path)
    if not parent.is_dir():
        raise PramError(f"{what} {path}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise PramError(f"{what} {path}: cannot write in {parent}")
    return path


def check_map_target(work: WorkDir, force: bool) -> None:
    """`pram map/run --out WORK`: a WORK holding a finished map is only rebuilt with --force."""
    check_output_dir(work.root)
    finished = work.map
    if finished.is_file() and not force:
        raise PramError(f"{work.root} already holds a finished map ({finished.name}); give --force to rebuild it "
                        f"(the old map is kept as {finished.name}{PREVIOUS_SUFFIX}) or choose another --out")


def keep_previous(path: Path | str) -> Path | None:
    """Keep the current `path` as `path.prev` before it is replaced (a hard link where possible, so the
    atomic rename that replaces `path` leaves the old content under the .prev name)."""
    path = Path(path)
    if not path.is_file():
        return None
    prev = path.with_name(path.name + PREVIOUS_SUFFIX)
    tmp = path.with_name("." + prev.name + ".tmp")
    tmp.unlink(missing_ok=True)
    try:
        os.link(path, tmp)
    except OSError:
        shutil.copy2(path, tmp)
    os.replace(tmp, prev)
    return prev
