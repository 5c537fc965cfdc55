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

import cv2
import numpy as np

from .. import PramError
from ..geometry import qvec_to_rotmat, rotmat_to_qvec

# Camera models the pipeline handles, with their parameter counts (COLMAP names).
SUPPORTED_MODELS = {
    "SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8,
}


@dataclass
class Camera:
    model: str
    width: int
    height: int
    params: np.ndarray

    def __post_init__(self) -> None:
        self.params = np.asarray(self.params, dtype=np.float64)
        if self.model not in SUPPORTED_MODELS:
            raise PramError(f"unsupported camera model {self.model!r} (supported: {', '.join(SUPPORTED_MODELS)})")
        if len(self.params) != SUPPORTED_MODELS[self.model]:
            raise PramError(
                f"camera model {self.model} needs {SUPPORTED_MODELS[self.model]} parameters, got {len(self.params)}")
        if self.width <= 0 or self.height <= 0 or not np.all(np.isfinite(self.params)):
            raise PramError(f"invalid camera {self.model} {self.width}x{self.height} {self.params.tolist()}")

    @property
    def K(self) -> np.ndarray:
        p = self.params
        if self.model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
            f, cx, cy = p[0], p[1], p[2]
            fx = fy = f
        else:
            fx, fy, cx, cy = p[:4]
        return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])

    def to_pycolmap(self, camera_id: int = 1):
        import pycolmap
        return pycolmap.Camera(model=self.model, width=int(self.width), height=int(self.height),
                               params=self.params.tolist(), camera_id=camera_id)

    @classmethod
    def from_pycolmap(cls, cam) -> "Camera":
        return cls(cam.model.name, int(cam.width), int(cam.height), np.array(cam.params))

    def line(self) -> str:
        return f"{self.model} {self.width} {self.height} " + " ".join(f"{v:.6f}" for v in self.params)


@dataclass
class Pose:
    """world->camera."""
    R: np.ndarray
    t: np.ndarray

    @classmethod
    def from_qt(cls, qvec: Sequence[float], tvec: Sequence[float]) -> "Pose":
        return cls(qvec_to_rotmat(np.asarray(qvec, float)), np.asarray(tvec, dtype=np.float64))

    @property
    def qvec(self) -> np.ndarray:
        return rotmat_to_qvec(self.R)

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t

    def to_rigid3d(self):
        import pycolmap
        return pycolmap.Rigid3d(pycolmap.Rotation3d(np.ascontiguousarray(self.R)), np.asarray(self.t, float))

    @classmethod
    def from_rigid3d(cls, rig) -> "Pose":
        m = np.asarray(rig.matrix())
        return cls(m[:, :3].copy(), m[:, 3].copy())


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


def read_image(path: Path | str) -> np.ndarray:
    """RGB uint8 HxWx3; a one-line PramError for missing or unreadable files."""
    path = Path(path)
    if not path.is_file():
        raise PramError(f"image not found: {path}")
    return decode_image(np.fromfile(str(path), dtype=np.uint8), str(path))


def decode_image(data: bytes | np.ndarray, source: str = "upload") -> np.ndarray:
    """RGB uint8 HxWx3 from encoded image bytes (what read_image does after reading the file)."""
    data = np.frombuffer(data, dtype=np.uint8) if isinstance(data, (bytes, bytearray, memoryview)) else data
    img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if img is None:
        raise PramError(f"cannot read image (corrupt or not an image): {source}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _read_list(path: Path) -> list[str]:
    if not path.is_file():
        raise PramError(f"missing list file: {path}")
    names = [ln.strip() for ln in path.read_text().splitlines()]
    names = [n for n in names if n and not n.startswith("#")]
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
        name = parts[0]
        if name in cams:
            raise PramError(f"{path}:{i}: duplicate query name {name}")
        try:
            cams[name] = parse_camera(" ".join(parts[1:]))
        except PramError as e:
            raise PramError(f"{path}:{i}: {e}") from None
    return cams


def parse_camera(text: str) -> Camera:
    """A camera from "MODEL W H PARAMS..." (a queries_with_intrinsics line without its name)."""
    parts = str(text).split()
    if len(parts) < 3:
        raise PramError(f"expected a camera 'MODEL W H PARAMS...', got {text!r}")
    try:
        w, h = int(parts[1]), int(parts[2])
        params = [float(x) for x in parts[3:]]
    except ValueError:
        raise PramError(f"non-numeric intrinsics in {text!r}") from None
    return Camera(parts[0], w, h, np.array(params))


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
    lines = img_file.read_text().splitlines()
    i = 0
    while i < len(lines):
        ln = lines[i]
        i += 1
        if not ln.strip() or ln.startswith("#"):
            continue
        p = ln.split()
        if len(p) < 10:
            raise PramError(f"{img_file}:{i}: malformed image line")
        try:
            q = [float(x) for x in p[1:5]]
            t = [float(x) for x in p[5:8]]
            cid = int(p[8])
        except ValueError:
            raise PramError(f"{img_file}:{i}: malformed image line") from None
        name = " ".join(p[9:])
        if name in poses:
            raise PramError(f"{img_file}: duplicate image name {name}")
        if cid not in cam_by_id:
            raise PramError(f"{img_file}:{i}: image {name} uses unknown camera {cid}")
        cameras[name] = cam_by_id[cid]
        poses[name] = Pose.from_qt(q, t)
        i += 1  # the POINTS2D line follows every image line
    return cameras, poses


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
