"""The maps a service holds: each WORK folder loaded once, swapped whole on reload.

A request takes a reference to one `ServedMap` and keeps it to the end, so a reload that replaces the
registry entry never changes a map under a running localization; a map that fails to load is refused
and the old one keeps serving.
"""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from .. import PramError

logger = logging.getLogger("pram")


@dataclass
class ServedMap:
    name: str
    work: Path
    localizer: Any  # pram.localization.Localizer
    info: dict[str, Any]
    # The recognizer toggles eval/train per predict call, so one localization at a time per Localizer.
    lock: threading.Lock = field(default_factory=threading.Lock)
    loaded_at: float = field(default_factory=time.time)
    generation: int = 1  # 1 at start, +1 per successful reload

    def localize(self, image: np.ndarray, camera):
        with self.lock:
            return self.localizer.localize(image, camera)


def map_info(name: str, work: Path, loc) -> dict[str, Any]:
    """What GET /v1/maps says about a map. `metric`: every scene was triangulated from known (GT)
    poses, so the map is in the GT's units; an SfM map has an arbitrary scale (None: not recorded)."""
    from ..io_utils import read_json
    m = loc.map
    metric = None
    summary = work / "map_summary.json"
    if summary.is_file():
        try:
            methods = [s.get("method", "") for s in read_json(summary).get("scenes", {}).values()]
            metric = bool(methods) and all("known poses" in x for x in methods)
        except (ValueError, AttributeError, OSError):
            metric = None
    first = 0
    cam = None
    if m.num_landmarks:
        model = m.vrf_camera_model[first]
        from ..geometry import SUPPORTED_MODELS
        n = SUPPORTED_MODELS.get(model, 0)
        w, h = (int(v) for v in m.vrf_camera_size[first])
        cam = f"{model} {w} {h} " + " ".join(f"{v:g}" for v in m.vrf_camera_params[first][:n])
    return {
        "name": name,
        "work": str(work),
        "map_id": m.map_id,
        "features": m.feature_name,
        "scenes": list(m.scene_names),
        "landmarks": int(m.num_landmarks),
        "points": int(m.num_points),
        "bytes": int((work / "map.h5").stat().st_size),
        "metric": metric,
        # the diagonal of the points' 2-98 percentile box, in map units (the page sizes its camera by it)
        "extent": float(np.linalg.norm(np.subtract(*np.percentile(m.xyz, [98, 2], axis=0)))) if m.num_points else 0.0,
        "example_camera": cam,  # a mapping camera of the map, a hint for clients (e.g. the web page)
    }


def load_served_map(name: str, work: Path | str, loader: Callable | None = None) -> ServedMap:
    """Load WORK's map + recognizer (Localizer.from_work, as `pram localize` does). Any failure,
    whatever its kind, is one PramError: a corrupt file can raise from h5py or torch."""
    work = Path(work)
    if loader is None:
        from ..localization.localizer import Localizer
        loader = Localizer.from_work
    t0 = time.perf_counter()
    if not (work / "map.h5").is_file():
        raise PramError(f"map {name!r}: {work / 'map.h5'} not found")
    try:
        loc = loader(work)
        info = map_info(name, work, loc)
    except PramError as e:
        raise PramError(f"map {name!r}: {e}") from None
    except Exception as e:  # noqa: BLE001 - corrupt files fail in many libraries
        raise PramError(f"map {name!r}: cannot load {work}: {type(e).__name__}: {e}") from None
    logger.info("map %s loaded from %s in %.1f s (%d landmarks)", name, work, time.perf_counter() - t0,
                info["landmarks"])
    return ServedMap(name, work, loc, info)


def map_names(works: Sequence[Path | str]) -> list[str]:
    """A map is named by its WORK folder; two folders of one name get their parent's name too."""
    works = [Path(w).resolve() for w in works]
    names = [w.name for w in works]
    for i, w in enumerate(works):
        if names.count(w.name) > 1:
            names[i] = f"{w.parent.name}-{w.name}"
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise PramError(f"two WORK folders give the same map name: {', '.join(sorted(dup))}")
    return names


class MapRegistry:
    """name -> ServedMap; reads are one dict lookup, a reload swaps the entry under a lock."""

    def __init__(self, maps: Sequence[ServedMap]):
        if not maps:
            raise PramError("no map to serve")
        self._maps = {m.name: m for m in maps}
        self.default = maps[0].name
        self._swap = threading.Lock()
        self._reloading = threading.Lock()  # one reload at a time: two would load twice for nothing

    @classmethod
    def load(cls, works: Sequence[Path | str], loader: Callable | None = None) -> "MapRegistry":
        return cls([load_served_map(n, w, loader) for n, w in zip(map_names(works), works)])

    def names(self) -> list[str]:
        return list(self._maps)

    def get(self, name: str | None = None) -> ServedMap:
        with self._swap:
            m = self._maps.get(name or self.default)
        if m is None:
            raise KeyError(name)
        return m

    def all(self) -> list[ServedMap]:
        with self._swap:
            return list(self._maps.values())

    def reload(self, name: str, loader: Callable | None = None) -> ServedMap:
        """Load the map again from its WORK folder and swap it in; on failure raise PramError and
        keep the old one."""
        old = self.get(name)
        with self._reloading:
            new = load_served_map(old.name, old.work, loader)
            new.generation = old.generation + 1
            with self._swap:
                self._maps[old.name] = new
        logger.info("map %s reloaded (generation %d)", name, new.generation)
        return new
