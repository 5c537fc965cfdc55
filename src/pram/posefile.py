"""Pose files: `name qw qx qy qz tx ty tz`, world->camera, one image a line (the community format)."""
from __future__ import annotations

from pathlib import Path
from typing import Iterator, Mapping, Sequence

import numpy as np

from . import PramError
from .geometry import Pose
from .io_utils import atomic_path
from .validation import check_pose_values


def write_poses(path: Path | str, poses: Mapping[str, Pose]) -> int:
    """Write the poses atomically in the given order. Returns the number of lines written."""
    for name in poses:
        if not name or any(c.isspace() for c in name):
            raise PramError(f"image name with whitespace cannot go into a pose file: {name!r}")
    with atomic_path(path) as tmp:
        with open(tmp, "w") as f:
            for name, p in poses.items():
                q, t = p.qvec, np.asarray(p.t, np.float64).reshape(3)
                f.write(name + " " + " ".join(f"{v:.10f}" for v in (*q, *t)) + "\n")
    return len(poses)


def pose_lines(path: Path | str, extra: Sequence[str] = (), what: str = "pose file") -> Iterator[tuple[str, str, Pose, list[float]]]:
    """The lines `name qw qx qy qz tx ty tz [extra...]` of a text file, checked: (where "file:line", name,
    world->camera pose, the extra values). Blank and '#' lines are skipped; anything else malformed is
    a PramError naming file:line."""
    path = Path(path)
    if not path.is_file():
        raise PramError(f"{what} not found: {path}")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise PramError(f"cannot read {what} {path}: {e}") from None
    form = " ".join(["name qw qx qy qz tx ty tz", *extra])
    for i, ln in enumerate(text.splitlines(), 1):
        ln = ln.strip()
        if not ln or ln.startswith("#"):
            continue
        p, where = ln.split(), f"{path}:{i}"
        if len(p) != 8 + len(extra):
            raise PramError(f"{where}: expected '{form}', got {ln!r}")
        try:
            v = [float(x) for x in p[1:]]
        except ValueError:
            raise PramError(f"{where}: non-numeric values in {ln!r}") from None
        check_pose_values(v[:4], v[4:7], where)
        yield where, p[0], Pose.from_qt(np.array(v[:4]) / np.linalg.norm(v[:4]), v[4:7]), v[7:]


def read_poses(path: Path | str) -> dict[str, Pose]:
    out: dict[str, Pose] = {}
    for where, name, pose, _ in pose_lines(path):
        if name in out:
            raise PramError(f"{where}: a second pose for {name} (one line per query)")
        out[name] = pose
    return out
