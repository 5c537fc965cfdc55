"""Pose files: `name qw qx qy qz tx ty tz`, world->camera, one image a line (the community format)."""
from __future__ import annotations

from pathlib import Path
from typing import Mapping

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


def read_poses(path: Path | str) -> dict[str, Pose]:
    path = Path(path)
    if not path.is_file():
        raise PramError(f"pose file not found: {path}")
    out: dict[str, Pose] = {}
    for i, ln in enumerate(path.read_text().splitlines(), 1):
        ln = ln.strip()
        if not ln or ln.startswith("#"):
            continue
        p = ln.split()
        if len(p) != 8:
            raise PramError(f"{path}:{i}: expected 'name qw qx qy qz tx ty tz', got {ln!r}")
        try:
            v = [float(x) for x in p[1:]]
        except ValueError:
            raise PramError(f"{path}:{i}: non-numeric pose values") from None
        check_pose_values(v[:4], v[4:], f"{path}:{i}")
        if p[0] in out:
            raise PramError(f"{path}:{i}: a second pose for {p[0]} (one line per query)")
        out[p[0]] = Pose.from_qt(v[:4], v[4:])
    return out
