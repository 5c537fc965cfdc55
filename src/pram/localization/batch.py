"""Batch localization on an engine: PRAM's `Localizer` as a `Stage`, one loaded localizer per worker.

The map (map.h5) and the recognizer (recognizer.pt) travel as bytes shared once by the engine, so the
workers need no access to WORK; each query image is read by its path on the worker, or shipped with
its bytes when the engine ships images. The results are those `Localizer.localize_file` gives in this
process.
"""
from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any, Sequence

from tqdm import tqdm

from .. import PramError
from ..config import PramConfig
from ..engine.base import Engine, Stage
from ..geometry import Camera
from ..io_utils import ImageSource
from ..work import WorkDir
from .base import LocalizationResult


class LocalizationStage(Stage):
    """(name, image loader, camera) -> LocalizationResult with the localizer of one WORK's files."""

    batch_size = 2

    def __init__(self, map_file: Any, recognizer_file: Any, config: PramConfig, origin: str):
        self.map_file, self.recognizer_file = map_file, recognizer_file  # bytes (or the engine's handles)
        self.config, self.origin = config, origin  # origin: the WORK the files come from (for messages)
        self.localizer = None
        self._dir: tempfile.TemporaryDirectory | None = None

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "localizer": None, "_dir": None}

    def setup(self) -> None:
        from .localizer import Localizer
        self._dir = tempfile.TemporaryDirectory(prefix="pram-localizer-")
        work = WorkDir(self._dir.name)
        work.map.write_bytes(self.map_file)
        work.recognizer.write_bytes(self.recognizer_file)
        self.map_file = self.recognizer_file = None
        try:
            self.localizer = Localizer.from_work(work, self.config)
        except PramError as e:
            raise PramError(str(e).replace(self._dir.name, self.origin)) from None

    def run(self, item: tuple[str, Any, Camera]) -> LocalizationResult:
        name, image, camera = item
        return self.localizer.localize_file(name, image, camera)


def localize_on(engine: Engine, work: WorkDir, items: Sequence[tuple[str, Path, Camera]], cfg: PramConfig,
                desc: str = "localize") -> dict[str, LocalizationResult]:
    """Localize (name, image path, camera) queries with WORK's map and recognizer on the engine's workers;
    the results in the order of `items`."""
    for path, what in ((work.map, "pram map"), (work.recognizer, "pram train")):
        if not path.is_file():
            raise PramError(f"missing {path}; run `{what}` first")
    stage = LocalizationStage(engine.share(work.map.read_bytes()), engine.share(work.recognizer.read_bytes()),
                              cfg, str(work.root))
    ship = engine.ship_images

    def queries():
        for name, path, camera in items:
            source = ImageSource(str(path))
            yield name, (source.shipped() if ship else source), camera

    got: dict[int, LocalizationResult] = {}
    for i, r in tqdm(engine.map(stage, queries(), len(items)), total=len(items), desc=desc, unit="img", disable=not items):
        got[i] = r
    return {items[i][0]: got[i] for i in range(len(items))}
