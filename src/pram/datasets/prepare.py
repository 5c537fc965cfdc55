"""`pram data prepare`: official benchmark distributions -> posed-image datasets tagged with their preset.

Every prepared dataset holds `pram.json` {"preset": ..., "source": ...}; a multi-scene benchmark is written
as OUT/<scene>/ (one dataset each) plus OUT/pram.json, so OUT is a folder of datasets that the other
commands take as one multi-scene map. `detect_preset` reads the tag back for `pram map` / `pram run`.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Callable, Mapping

from .. import PramError
from ..config import DATASET_PRESETS
from ..geometry import Pose
from ..io_utils import read_json
from .converters import aachen, cambridge, sevenscenes, twelvescenes
from .converters.common import MARKER

logger = logging.getLogger("pram")

CONVERTERS: dict[str, Callable[..., list[Path]]] = {
    "7scenes": sevenscenes.convert,
    "12scenes": twelvescenes.convert,
    "cambridge": cambridge.convert,
    "aachen": aachen.convert,
}
KINDS = tuple(CONVERTERS)


PGT_KINDS = ("7scenes", "12scenes")


def prepare_dataset(kind: str, src: Path, out: Path, *, scenes: list[str] | None = None,
                    link_images: bool = True, mapping_stride: int = 1, query_stride: int = 1,
                    pgt: Path | None = None) -> list[Path]:
    """Convert the benchmark `kind` found in SRC; returns the dataset folders written.

    7scenes, 12scenes, cambridge: OUT/<scene>/ per scene (`scenes` picks some); aachen: OUT itself.
    Images are symlinked (absolute targets) unless link_images=False, which copies them. The strides keep
    every n-th mapping / query frame of each sequence (smaller CPU runs; not the benchmark protocol).
    `pgt` (7scenes, 12scenes): a pseudo ground truth file or folder that gives the poses and focal lengths."""
    if kind not in CONVERTERS:
        raise PramError(f"unknown benchmark {kind!r}; choose from {', '.join(KINDS)}")
    src, out = Path(src), Path(out)
    if not src.is_dir():
        raise PramError(f"source folder not found: {src}")
    if src.resolve() == out.resolve():
        raise PramError(f"the output folder must differ from the source: {out}")
    extra = {}
    if pgt is not None:
        if kind not in PGT_KINDS:
            raise PramError(f"--pgt applies to {' and '.join(PGT_KINDS)} only, not {kind}")
        pgt = Path(pgt)
        if not pgt.exists():
            raise PramError(f"pseudo ground truth not found: {pgt}")
        extra["pgt"] = pgt
    return CONVERTERS[kind](src, out, scenes=scenes, link_images=link_images,
                            mapping_stride=mapping_stride, query_stride=query_stride, **extra)


def dataset_truth(dataset_root: Path) -> str | None:
    """Where a prepared dataset's GT poses came from, as its pram.json records it (None: not recorded)."""
    marker = Path(dataset_root) / MARKER
    if not marker.is_file():
        return None
    try:
        rec = read_json(marker)
    except (OSError, ValueError):
        return None
    truth = rec.get("truth") if isinstance(rec, dict) else None
    if truth == "pgt" and rec.get("pgt"):
        return "pgt: " + ", ".join(map(str, rec["pgt"]))
    return truth


def _read_preset(path: Path) -> str | None:
    try:
        preset = read_json(path).get("preset")
    except (OSError, ValueError, AttributeError):
        logger.warning("unreadable %s: no dataset preset", path)
        return None
    if preset not in DATASET_PRESETS:
        logger.warning("%s names an unknown preset %r: ignored", path, preset)
        return None
    return preset


def detect_preset(dataset_root: Path) -> str | None:
    """The preset a prepared dataset (or folder of them) was tagged with in pram.json; None if untagged.

    A folder of datasets without its own pram.json gets its datasets' preset when they all agree."""
    root = Path(dataset_root)
    if (root / MARKER).is_file():
        return _read_preset(root / MARKER)
    if root.is_dir() and not (root / "mapping.txt").is_file():
        presets = {_read_preset(d / MARKER) for d in sorted(root.iterdir()) if (d / MARKER).is_file()}
        if len(presets) == 1:
            return presets.pop()
        if len(presets) > 1:
            logger.warning("%s: its datasets have different presets %s: none chosen", root, sorted(map(str, presets)))
    return None


def write_submission(kind: str, poses: Mapping[str, Pose], path: Path | str) -> Path:
    """Poses in the benchmark's submission format. Only Aachen has an online benchmark; the others are
    evaluated locally with `pram evaluate` from the community pose file."""
    if kind == "aachen":
        return aachen.write_submission(poses, path)
    raise PramError(f"{kind} has no online submission format: evaluate with `pram evaluate` on the pose file")
