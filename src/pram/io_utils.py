"""Small I/O helpers: atomic writes, JSON, reading an image, an image file a worker reads (`ImageSource`)."""
from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Iterator


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def default_file_mode() -> int:
    """The mode open() would give a new file (0644 under the usual umask); mkstemp's is 0600."""
    return 0o666 & ~_umask()


@contextlib.contextmanager
def atomic_path(path: Path | str) -> Iterator[Path]:
    """Yield a temporary path beside `path`; rename it onto `path` only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix="." + path.name + ".", suffix=".tmp")
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if tmp_path.exists():
            os.chmod(tmp_path, default_file_mode())
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


@contextlib.contextmanager
def atomic_dir(path: Path | str) -> Iterator[Path]:
    """Yield a temporary folder beside `path`; it replaces `path` only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix="." + path.name + "."))
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_umask())
        if path.exists():
            old = path.with_name("." + path.name + ".old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def write_json(path: Path | str, data: Any) -> None:
    """Strict JSON: NaN and infinities (a query never localized has an infinite error) become null."""
    text = json.dumps(_finite(json.loads(json.dumps(data, default=_json_default))), indent=2, allow_nan=False)
    with atomic_path(path) as tmp:
        tmp.write_text(text + "\n")


def _finite(o: Any) -> Any:
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, list):
        return [_finite(v) for v in o]
    return o


def _json_default(o: Any) -> Any:
    import numpy as np
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")


def read_json(path: Path | str) -> Any:
    return json.loads(Path(path).read_text())


def read_image(path: Path | str):
    """RGB uint8 HxWx3; a one-line PramError for missing or unreadable files."""
    import numpy as np
    from . import PramError
    path = Path(path)
    if not path.is_file():
        raise PramError(f"image not found: {path}")
    return decode_image(np.fromfile(str(path), dtype=np.uint8), str(path))


def decode_image(data, source: str = "upload"):
    """RGB uint8 HxWx3 from encoded image bytes (what read_image does after reading the file)."""
    import cv2
    import numpy as np
    from . import PramError
    data = np.frombuffer(data, dtype=np.uint8) if isinstance(data, (bytes, bytearray, memoryview)) else data
    img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if img is None:
        raise PramError(f"cannot read image (corrupt or not an image): {source}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


@dataclass(frozen=True)
class ImageSource:
    """An image file as a stage's item: calling it reads the RGB image (read_image), from the path or from
    the file's bytes when the driver shipped them (`shipped`, `--ship-images`); with `size` (W, H) an
    image of another size is a PramError naming `size_of` (what the size comes from)."""
    path: str
    size: tuple[int, int] | None = None
    size_of: str = "its camera"
    data: bytes | None = None

    def __call__(self):
        from . import PramError
        img = read_image(self.path) if self.data is None else decode_image(self.data, self.path)
        if self.size is not None and (img.shape[1], img.shape[0]) != tuple(self.size):
            raise PramError(f"{self.path} is {img.shape[1]}x{img.shape[0]} but {self.size_of} is "
                            f"{self.size[0]}x{self.size[1]}")
        return img

    def shipped(self) -> "ImageSource":
        """This source with the file's bytes in it (a file that cannot be read is left to the worker to
        report, by its path)."""
        if self.data is not None:
            return self
        try:
            return replace(self, data=Path(self.path).read_bytes())
        except OSError:
            return self
