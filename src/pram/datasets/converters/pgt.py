"""Pseudo ground truth files for 7-Scenes and 12-Scenes (Brachmann et al., "On the Limits of Pseudo Ground
Truth in Visual Camera Re-localisation", ICCV 2021).

One line per frame, `seq-XX/frame-NNNNNN.color.png qw qx qy qz tx ty tz f`: world->camera, the RGB focal
length f of a 640x480 frame with its principal point at the centre. A pGT PATH is one such file or a
folder of them in the public layout (`<scene>_train.txt`, `<scene>_test.txt`).
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ... import PramError
from ...geometry import Camera, Pose

# the frame size the pGT's focal length refers to (7-Scenes' RGB frames; 12-Scenes' in their 640x480 form)
PGT_WIDTH, PGT_HEIGHT = 640, 480


@dataclass(frozen=True)
class PgtEntry:
    pose: Pose
    focal: float
    source: str  # "file:line" the entry was read from


def _frame_key(name: str) -> str:
    """A frame's name for matching a pGT line to a source frame: the path without its image extension
    (the public files say `.color.png`, 12-Scenes' frames are `.color.jpg`)."""
    return re.sub(r"\.(png|jpe?g)$", "", name.strip().replace("\\", "/"), flags=re.IGNORECASE)


def read_pgt_file(path: Path) -> dict[str, PgtEntry]:
    """Every frame of one pGT file, keyed by `_frame_key`. A malformed line is a PramError naming file:line."""
    path = Path(path)
    if not path.is_file():
        raise PramError(f"pseudo ground truth file not found: {path}")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise PramError(f"cannot read pseudo ground truth file {path}: {e}") from None
    out: dict[str, PgtEntry] = {}
    for i, ln in enumerate(text.splitlines(), 1):
        ln = ln.strip()
        if not ln or ln.startswith("#"):
            continue
        parts = ln.split()
        where = f"{path}:{i}"
        if len(parts) != 9:
            raise PramError(f"{where}: expected 'NAME qw qx qy qz tx ty tz f' (9 fields), got {len(parts)}")
        try:
            vals = [float(v) for v in parts[1:]]
        except ValueError:
            raise PramError(f"{where}: a pose or focal value is not a number: {ln!r}") from None
        if not all(math.isfinite(v) for v in vals):
            raise PramError(f"{where}: non-finite value in {ln!r}")
        q, t, f = np.array(vals[:4]), np.array(vals[4:7]), vals[7]
        norm = float(np.linalg.norm(q))
        if norm < 1e-6:
            raise PramError(f"{where}: zero quaternion")
        if f <= 0:
            raise PramError(f"{where}: focal length must be positive, got {f:g}")
        key = _frame_key(parts[0])
        if key in out:
            raise PramError(f"{where}: frame {parts[0]} already given at {out[key].source}")
        out[key] = PgtEntry(Pose.from_qt(q / norm, t), f, where)
    if not out:
        raise PramError(f"pseudo ground truth file lists no frame: {path}")
    return out


def pgt_files(path: Path, scene: str) -> list[Path]:
    """The pGT files that hold a scene's frames: PATH itself, or `<scene>_train.txt` / `<scene>_test.txt`
    (12-Scenes: `apt1_kitchen_*` for the scene `apt1-kitchen`) in the folder PATH."""
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise PramError(f"pseudo ground truth not found (neither a file nor a folder): {path}")
    stems = {scene, scene.replace("-", "_"), scene.replace("/", "_")}
    found = sorted({p for s in stems for split in ("train", "test") for p in [path / f"{s}_{split}.txt"]
                    if p.is_file()})
    if not found:
        raise PramError(f"{path}: no pseudo ground truth for scene {scene!r} "
                        f"(expected {scene.replace('-', '_')}_train.txt / _test.txt)")
    return found


class PseudoGT:
    """A scene's pseudo ground truth: poses and per-frame cameras looked up by frame name."""

    def __init__(self, path: Path, scene: str):
        self.path = Path(path)
        self.files = pgt_files(self.path, scene)
        self.entries: dict[str, PgtEntry] = {}
        for f in self.files:
            for k, e in read_pgt_file(f).items():
                if k in self.entries:
                    raise PramError(f"{e.source}: frame {k} already given at {self.entries[k].source}")
                self.entries[k] = e

    def entry(self, name: str, *alternatives: str) -> PgtEntry:
        """The entry of a source frame (by its name, or one of the alternative spellings); a frame the
        pGT lacks is a PramError naming the pGT file(s)."""
        for n in (name, *alternatives):
            e = self.entries.get(_frame_key(n))
            if e is not None:
                return e
        files = ", ".join(str(f) for f in self.files)
        raise PramError(f"{files}: no pseudo ground truth pose for frame {name}")

    @staticmethod
    def camera(entry: PgtEntry, width: int = PGT_WIDTH, height: int = PGT_HEIGHT) -> Camera:
        """PINHOLE with the pGT's focal length and a centred principal point; a frame of another size than
        640x480 (12-Scenes' full-resolution colour frames) takes the focal scaled by its width / 640."""
        s = width / PGT_WIDTH
        f = entry.focal * s
        return Camera("PINHOLE", width, height, np.array([f, f, width / 2.0, height / 2.0]))

    def describe(self) -> str:
        return f"SfM pseudo ground truth from {', '.join(str(f.resolve()) for f in self.files)}"


def truth_record(truth: PseudoGT | None, default: str) -> dict:
    """pram.json's record of where a converted dataset's poses came from."""
    if truth is None:
        return {"truth": default}
    return {"truth": "pgt", "pgt": [str(f.resolve()) for f in truth.files]}
