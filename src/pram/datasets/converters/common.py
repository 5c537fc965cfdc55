"""Helpers shared by the benchmark converters: poses, image sizes, writing a prepared dataset."""
from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from tqdm import tqdm

from ... import PramError
from ...geometry import Camera, Pose
from ...io_utils import atomic_dir, write_json
from ..layout import write_dataset

logger = logging.getLogger("pram")

MARKER = "pram.json"


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """Closest proper rotation (the poses of 7/12Scenes are stored with a few digits and drift from SO(3))."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=np.float64))
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    return R


def pose_from_cam_to_world(T: np.ndarray) -> Pose:
    """A 4x4 camera->world matrix -> world->camera Pose."""
    T = np.asarray(T, dtype=np.float64)
    R_wc = nearest_rotation(T[:3, :3])
    R = R_wc.T
    return Pose(R, -R @ T[:3, 3])


def pose_from_center(R: np.ndarray, center: Sequence[float]) -> Pose:
    """World->camera rotation and camera centre -> Pose (t = -R c)."""
    R = np.asarray(R, dtype=np.float64)
    return Pose(R, -R @ np.asarray(center, dtype=np.float64))


def read_matrix4(path: Path) -> np.ndarray | None:
    """A 4x4 matrix written as 16 numbers; None when it holds inf/NaN (an invalid frame)."""
    try:
        vals = [float(v) for v in path.read_text().split()]
    except ValueError:
        raise PramError(f"malformed pose file (not 16 numbers): {path}") from None
    if len(vals) != 16:
        raise PramError(f"malformed pose file ({len(vals)} numbers, expected 16): {path}")
    T = np.array(vals).reshape(4, 4)
    if not np.all(np.isfinite(T)):
        return None
    return T


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the file header (PIL), falling back to decoding with OpenCV."""
    if not path.is_file():
        raise PramError(f"image not found: {path}")
    try:
        from PIL import Image
        with Image.open(path) as im:
            return int(im.size[0]), int(im.size[1])
    except ImportError:
        pass
    except Exception:
        raise PramError(f"cannot read image (corrupt or not an image): {path}") from None
    import cv2
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise PramError(f"cannot read image (corrupt or not an image): {path}")
    return int(img.shape[1]), int(img.shape[0])


def place_image(src: Path, dst: Path, link: bool) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    if link:
        os.symlink(src.resolve(), dst)
    else:
        shutil.copy2(src, dst)


def check_sources(sources: Mapping[str, Path], what: str) -> None:
    missing = [str(p) for p in sources.values() if not p.is_file()]
    if missing:
        raise PramError(f"{len(missing)} {what} image(s) missing from the source, e.g. {missing[0]}")


def _check_overwrite(root: Path) -> None:
    if root.exists() and any(root.iterdir()) and not (root / MARKER).is_file():
        raise PramError(f"output folder exists and is not a prepared dataset (no {MARKER}); "
                        f"refusing to overwrite: {root}")


def write_prepared(root: Path, *, cameras: dict[str, Camera], poses: dict[str, Pose],
                   mapping: Sequence[str], queries: Sequence[str], sources: Mapping[str, Path],
                   link: bool, preset: str, source: Path, readme: str,
                   extra: dict[str, Any] | None = None) -> Path:
    """Write one dataset (metadata + linked/copied images + pram.json) atomically at `root`."""
    root = Path(root)
    src, dst = Path(source).resolve(), root.resolve()
    if src == dst or dst in src.parents:
        raise PramError(f"the output folder must not contain the source: {root}")
    _check_overwrite(root)
    check_sources({n: sources[n] for n in list(mapping) + list(queries)}, root.name)
    with atomic_dir(root) as tmp:
        write_dataset(tmp, cameras, poses, mapping, queries, readme=readme)
        for n in tqdm(list(mapping) + list(queries), desc=f"{'linking' if link else 'copying'} {root.name}",
                      unit="img", leave=False, disable=None):
            place_image(sources[n], tmp / "images" / n, link)
        write_json(tmp / MARKER, {"preset": preset, "source": str(Path(source).resolve()),
                                  "mapping": len(mapping), "queries": len(queries), **(extra or {})})
    logger.info("prepared %s: %d mapping, %d query images", root, len(mapping), len(queries))
    return root


def write_group_marker(out: Path, preset: str, source: Path, datasets: Sequence[Path]) -> None:
    """OUT/pram.json for a folder of per-scene datasets (one multi-scene map)."""
    write_json(Path(out) / MARKER, {"preset": preset, "source": str(Path(source).resolve()),
                                    "datasets": [Path(d).name for d in datasets]})


def convert_scenes(found: Mapping[str, Path], out: Path, src: Path, preset: str,
                   convert_scene: Callable[..., Path], **options: Any) -> list[Path]:
    """Each scene found -> OUT/<name>/ (`convert_scene(dir, OUT/name, name=name, **options)`), then
    OUT/pram.json: OUT is one multi-scene map."""
    done = [convert_scene(d, Path(out) / name, name=name, **options) for name, d in found.items()]
    write_group_marker(out, preset, src, done)
    return done


def select_scenes(found: dict[str, Path], wanted: Sequence[str] | None, kind: str) -> dict[str, Path]:
    """Filter scenes by name (case-insensitive, '/' and '-' interchangeable)."""
    if not found:
        raise PramError(f"no {kind} scene found in the source folder")
    if not wanted:
        return found
    norm = {k.lower().replace("/", "-"): k for k in found}
    out: dict[str, Path] = {}
    for w in wanted:
        key = w.lower().replace("/", "-")
        if key not in norm:
            raise PramError(f"scene {w!r} not found in the source; available: {', '.join(sorted(found))}")
        out[norm[key]] = found[norm[key]]
    return out


def stride(items: Sequence[str], step: int) -> list[str]:
    if step < 1:
        raise PramError(f"stride must be >= 1, got {step}")
    return list(items[::step])
