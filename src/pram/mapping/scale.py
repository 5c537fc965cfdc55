"""`pram map --scale 'IMAGE_A IMAGE_B METRES'`: an SfM reference model (arbitrary scale) scaled so that
the camera centres of two of its images are a known distance apart."""
from __future__ import annotations

import numpy as np
import pycolmap

from .. import PramError
from ..work import WorkDir


def parse_known_distance(text: str) -> tuple[str, str, float]:
    """'NAME_A NAME_B METRES' (as in --scale) -> (a, b, metres)."""
    parts = text.split()
    try:
        a, b, d = parts[0], parts[1], float(parts[2])
    except (IndexError, ValueError):
        raise PramError(f"--scale expects 'IMAGE_A IMAGE_B METRES', got {text!r}") from None
    if len(parts) != 3 or not d > 0:
        raise PramError(f"--scale expects 'IMAGE_A IMAGE_B METRES' with a positive distance, got {text!r}")
    return a, b, d


def scale_reference_model(work: WorkDir, a: str, b: str, metres: float) -> float:
    """Scale WORK's reference model in place so that the camera centres of images a and b are `metres`
    apart. Returns the scale factor (the landmark map built from the model is then stale)."""
    dirs = work.scene_model_dirs()
    if len(dirs) != 1:
        raise PramError("--scale works on a single-scene map")
    d = next(iter(dirs.values()))
    rec = pycolmap.Reconstruction(str(d))
    centres = {img.name: np.asarray(img.projection_center()) for img in (rec.images[i] for i in rec.reg_image_ids())}
    for n in (a, b):
        if n not in centres:
            raise PramError(f"--scale: image {n} is not a registered image of the map")
    dist = float(np.linalg.norm(centres[a] - centres[b]))
    if dist <= 0:
        raise PramError(f"--scale: {a} and {b} have the same camera centre")
    factor = metres / dist
    rec.transform(pycolmap.Sim3d(factor, pycolmap.Rotation3d(), np.zeros(3)))
    rec.write(str(d))
    return factor
