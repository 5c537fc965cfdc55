"""A dataset folder without some of its mapping images (`pram update --remove` on a dataset that lives
inside the WORK folder: the demo's scene/, an own place's dataset/)."""
from __future__ import annotations

from pathlib import Path

from .layout import read_colmap_text_model, write_colmap_text_model

# the per-image list files of the layout (one image a line, its name first)
LIST_FILES = ("mapping.txt", "queries.txt", "queries_with_intrinsics.txt", "mapping_intrinsics.txt")


def without_lines(path: Path, names: set[str]) -> str | None:
    """The text of a list file without the lines of `names` (the first word of a line is its image);
    None when no line goes."""
    lines = path.read_text().splitlines()
    keep = [ln for ln in lines if not ln.strip() or ln.split()[0] not in names]
    return None if len(keep) == len(lines) else "".join(f"{ln}\n" for ln in keep)


def dataset_without_images(root: Path, names: set[str], out: Path) -> list[Path]:
    """Write into `out` (a folder laid out as root) the files of dataset `root` that name any of the
    images `names` (relative to root/images), without them: the list files, gt/ (a COLMAP text model
    of the images left). Returns the files written, relative to out."""
    written = []
    for rel in LIST_FILES:
        p = root / rel
        if p.is_file():
            text = without_lines(p, names)
            if text is not None:
                (out / rel).parent.mkdir(parents=True, exist_ok=True)
                (out / rel).write_text(text)
                written.append(Path(rel))
    gt = root / "gt"
    if (gt / "images.txt").is_file():
        cameras, poses = read_colmap_text_model(gt)
        if names & set(poses):
            left = [n for n in poses if n not in names]
            write_colmap_text_model(out / "gt", left, cameras, poses)
            written += [Path("gt") / f for f in ("cameras.txt", "images.txt", "points3D.txt")]
    return written
