"""The posed-image dataset layout: reading, validating, multi-scene naming and writing.

    images/<name>                  the images
    gt/cameras.txt, images.txt     COLMAP text model (world->camera poses), optional for SfM datasets
    mapping.txt, queries.txt       names, one a line
    queries_with_intrinsics.txt    "name MODEL W H params..." per query
"""
from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from .. import PramError
from ..geometry import Camera, Pose, parse_camera
from ..io_utils import read_image
from ..validation import check_image_name, check_pose_values

@dataclass
class PosedDataset:
    root: Path
    name: str
    cameras: dict[str, Camera]  # every image with known intrinsics (gt or query list)
    poses: dict[str, Pose]  # gt poses (mapping images; query poses for evaluation only)
    mapping: list[str]
    queries: list[str]
    prefix: str = ""  # "<dataset>/" in a multi-scene map

    @property
    def images_dir(self) -> Path:
        return self.root / "images"

    def image_path(self, name: str) -> Path:
        return self.images_dir / name

    @property
    def has_mapping_poses(self) -> bool:
        return all(n in self.poses for n in self.mapping)

    def read_image(self, name: str) -> np.ndarray:
        return read_image(self.image_path(name))


def _read_list(path: Path) -> list[str]:
    if not path.is_file():
        raise PramError(f"missing list file: {path}")
    names = [ln.strip() for ln in path.read_text().splitlines()]
    names = [n for n in names if n and not n.startswith("#")]
    for n in names:
        check_image_name(n, str(path))
    dup = _duplicates(names)
    if dup:
        raise PramError(f"duplicate image names in {path}: {', '.join(dup[:3])}")
    return names


def _duplicates(names: Iterable[str]) -> list[str]:
    seen, dup = set(), []
    for n in names:
        if n in seen:
            dup.append(n)
        seen.add(n)
    return dup


def read_queries_with_intrinsics(path: Path | str) -> dict[str, Camera]:
    path = Path(path)
    if not path.is_file():
        raise PramError(f"missing query list: {path}")
    cams: dict[str, Camera] = {}
    for i, ln in enumerate(path.read_text().splitlines(), 1):
        ln = ln.strip()
        if not ln or ln.startswith("#"):
            continue
        parts = ln.split()
        if len(parts) < 4:
            raise PramError(f"{path}:{i}: expected 'name MODEL W H params...', got {ln!r}")
        name = check_image_name(parts[0], f"{path}:{i}")
        if name in cams:
            raise PramError(f"{path}:{i}: duplicate query name {name}")
        try:
            cams[name] = parse_camera(" ".join(parts[1:]))
        except PramError as e:
            raise PramError(f"{path}:{i}: {e}") from None
    return cams


def read_colmap_text_model(gt_dir: Path) -> tuple[dict[str, Camera], dict[str, Pose]]:
    """Minimal reader of cameras.txt + images.txt (so reading needs no pycolmap and gives clear errors)."""
    cam_file, img_file = gt_dir / "cameras.txt", gt_dir / "images.txt"
    for f in (cam_file, img_file):
        if not f.is_file():
            raise PramError(f"missing {f}")
    cam_by_id: dict[int, Camera] = {}
    for i, ln in enumerate(cam_file.read_text().splitlines(), 1):
        if not ln.strip() or ln.startswith("#"):
            continue
        p = ln.split()
        try:
            cam_by_id[int(p[0])] = Camera(p[1], int(p[2]), int(p[3]), np.array([float(x) for x in p[4:]]))
        except (ValueError, IndexError):
            raise PramError(f"{cam_file}:{i}: malformed camera line") from None
        except PramError as e:
            raise PramError(f"{cam_file}:{i}: {e}") from None
    cameras: dict[str, Camera] = {}
    poses: dict[str, Pose] = {}
    ids: set[int] = set()
    lines = img_file.read_text().splitlines()
    i = 0
    while i < len(lines):
        ln = lines[i]
        i += 1
        if not ln.strip() or ln.startswith("#"):
            continue
        p = ln.split()
        if not _is_image_line(p):
            raise PramError(f"{img_file}:{i}: malformed image line "
                            "(expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME')")
        q = [float(x) for x in p[1:5]]
        t = [float(x) for x in p[5:8]]
        cid = int(p[8])
        name = check_image_name(" ".join(p[9:]), f"{img_file}:{i}")
        if name in poses or int(p[0]) in ids:
            raise PramError(f"{img_file}:{i}: duplicate image {name if name in poses else 'id ' + p[0]}")
        if cid not in cam_by_id:
            raise PramError(f"{img_file}:{i}: image {name} uses unknown camera {cid}")
        check_pose_values(q, t, f"{img_file}:{i}: image {name}")
        ids.add(int(p[0]))
        cameras[name] = cam_by_id[cid]
        poses[name] = Pose.from_qt(q, t)
        # COLMAP follows every image line by its POINTS2D line (empty when the model has no points);
        # some writers leave the empty ones out: the next line is consumed only if it is not an image.
        if i < len(lines) and not lines[i].startswith("#") and not _is_image_line(lines[i].split()):
            i += 1
    return cameras, poses


def _is_image_line(p: list[str]) -> bool:
    """IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME; a POINTS2D line (X Y POINT3D_ID triples) has no
    integer ids at these places or a numeric last token where the name is."""
    if len(p) < 10:
        return False
    try:
        int(p[0]), int(p[8])
        [float(x) for x in p[1:8]]
    except ValueError:
        return False
    if len(p) % 3 == 0:
        try:
            [float(x) for x in p[9:]]
            return False  # all numbers: a POINTS2D line
        except ValueError:
            pass
    return True


def load_dataset(root: Path | str, check_images: bool = True) -> PosedDataset:
    """Read and validate a dataset folder. Raises PramError with a one-line reason on any problem."""
    root = Path(root)
    if not root.is_dir():
        raise PramError(f"dataset folder not found: {root}")
    if not (root / "images").is_dir():
        raise PramError(f"not a posed-image dataset (no images/ folder): {root}")
    mapping = _read_list(root / "mapping.txt")
    queries = _read_list(root / "queries.txt") if (root / "queries.txt").is_file() else []
    if not mapping:
        raise PramError(f"mapping.txt lists no images: {root}")
    both = set(mapping) & set(queries)
    if both:
        raise PramError(f"images listed both as mapping and query: {sorted(both)[:3]}")
    cameras: dict[str, Camera] = {}
    poses: dict[str, Pose] = {}
    if (root / "gt").is_dir() and (root / "gt" / "images.txt").is_file():
        cameras, poses = read_colmap_text_model(root / "gt")
    unposed = [n for n in mapping if n not in poses]
    if poses and unposed and len(unposed) < len(mapping):
        raise PramError(f"{root}: mapping image{'s' if len(unposed) > 1 else ''} without a pose in gt/images.txt: "
                        f"{', '.join(unposed[:3])}{' ...' if len(unposed) > 3 else ''} (give every mapping image "
                        "a pose, or none for SfM)")
    qfile = root / "queries_with_intrinsics.txt"
    if qfile.is_file():
        for n, c in read_queries_with_intrinsics(qfile).items():
            cameras.setdefault(n, c)
    for n in queries:
        if n not in cameras:
            raise PramError(f"query {n} has no intrinsics (queries_with_intrinsics.txt or gt/)")
    if check_images:
        for n in mapping + queries:
            if not (root / "images" / n).is_file():
                raise PramError(f"image listed but absent: {root / 'images' / n}")
    return PosedDataset(root=root, name=root.resolve().name, cameras=cameras, poses=poses,
                        mapping=mapping, queries=queries)


def expand_dataset_args(paths: Sequence[Path | str]) -> list[Path]:
    """DATASET... -> dataset folders; a folder holding several datasets stands for all of them."""
    out: list[Path] = []
    for p in map(Path, paths):
        if not p.is_dir():
            raise PramError(f"dataset folder not found: {p}")
        if (p / "mapping.txt").is_file() or (p / "images").is_dir():
            out.append(p)
        else:
            subs = sorted(d for d in p.iterdir() if (d / "mapping.txt").is_file())
            if not subs:
                raise PramError(f"not a posed-image dataset nor a folder of them: {p}")
            out.extend(subs)
    names = [p.resolve().name for p in out]
    dup = _duplicates(names)
    if dup:
        raise PramError(f"two datasets with the same folder name: {dup[0]}")
    return out


def load_datasets(paths: Sequence[Path | str], check_images: bool = True) -> list[PosedDataset]:
    """Several datasets form one multi-scene map: names get the '<dataset>/' prefix."""
    folders = expand_dataset_args(paths)
    sets = [load_dataset(f, check_images=check_images) for f in folders]
    if len(sets) > 1:
        for ds in sets:
            ds.prefix = ds.name + "/"
    return sets


# ---------------------------------------------------------------------------------------------
# Writing


def _atomic_write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    from ..io_utils import default_file_mode
    os.chmod(tmp, default_file_mode())
    os.replace(tmp, path)


def write_colmap_text_model(gt_dir: Path, names: Sequence[str], cameras: dict[str, Camera],
                            poses: dict[str, Pose]) -> None:
    gt_dir = Path(gt_dir)
    cam_lines = ["# Camera list: CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]"]
    img_lines = ["# Image list: IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, then an empty POINTS2D line"]
    for i, n in enumerate(names, 1):
        cam_lines.append(f"{i} {cameras[n].line()}")
        q, t = poses[n].qvec, poses[n].t
        img_lines.append(f"{i} " + " ".join(f"{v:.12f}" for v in (*q, *t)) + f" {i} {n}")
        img_lines.append("")
    _atomic_write_text(gt_dir / "cameras.txt", "\n".join(cam_lines) + "\n")
    _atomic_write_text(gt_dir / "images.txt", "\n".join(img_lines) + "\n")
    _atomic_write_text(gt_dir / "points3D.txt", "")


def write_dataset(root: Path | str, cameras: dict[str, Camera], poses: dict[str, Pose],
                  mapping: Sequence[str], queries: Sequence[str], readme: str | None = None) -> Path:
    """Write the metadata of a posed-image dataset (images/ must be filled by the caller).

    Poses may be given for mapping images only (or none: an SfM dataset); query poses, where known,
    go to gt/ for evaluation."""
    root = Path(root)
    (root / "images").mkdir(parents=True, exist_ok=True)
    names = [n for n in list(mapping) + list(queries) if n in poses]
    if names:
        write_colmap_text_model(root / "gt", names, cameras, poses)
    _atomic_write_text(root / "mapping.txt", "".join(f"{n}\n" for n in mapping))
    _atomic_write_text(root / "queries.txt", "".join(f"{n}\n" for n in queries))
    _atomic_write_text(root / "queries_with_intrinsics.txt",
                       "".join(f"{n} {cameras[n].line()}\n" for n in queries))
    if readme:
        _atomic_write_text(root / "README.md", readme)
    return root
