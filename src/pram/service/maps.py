"""The maps a service holds: each WORK folder loaded once, swapped whole on reload.

A request takes a reference to one `ServedMap` and keeps it to the end, so a reload that replaces the
registry entry never changes a map under a running localization (in-flight requests finish on the old
map object, new ones get the new one); a map that fails to load is refused and the old one keeps
serving. A map has no lock: `Localizer.localize` is thread-safe (nothing is written during a query),
so the workers of a service localize on one map at once.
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
    loaded_at: float = field(default_factory=time.time)
    generation: int = 1  # 1 at start, +1 per successful reload

    def localize(self, image: np.ndarray, camera):
        """Any number of threads at once (Localizer.localize is thread-safe)."""
        return self.localizer.localize(image, camera)


def work_metric(work: Path) -> bool | None:
    """Whether the map is in metres, as the WORK's own record says (WorkInfo.metric in datasets.json:
    False for an SfM or imported map until scaled, `--colmap --metric` or `--scale` make it True).
    None: the WORK has no readable record."""
    from ..work import WorkDir
    wd = WorkDir(work)
    if not wd.datasets_json.is_file():
        return None
    try:
        return bool(wd.info().metric)
    except PramError as e:
        logger.warning("map %s: metric unknown: %s", work, e)
        return None


def point_counts(work: Path, m) -> dict[str, int | None]:
    """The map's 3D point counts, each named by what it is: `points_kept` (its landmarks' VRF points,
    the ones landmark-wise matching uses), `points_stored` (every point map.h5 holds: the kept ones and
    the pruned ones kept for the refinement) and `points_reconstructed` (in the reference models
    before filtering, from map_stats.json; None without it)."""
    from ..io_utils import read_json
    from ..work import WorkDir
    kept = int(m.num_points if m.point_in_vrf is None else np.count_nonzero(m.point_in_vrf))
    reconstructed = None
    stats = WorkDir(work).map_stats
    if stats.is_file():
        try:
            reconstructed = int(read_json(stats)["points3d_reconstructed"])
        except (ValueError, KeyError, TypeError, OSError):
            reconstructed = None
    return {"points_kept": kept, "points_stored": int(m.num_points), "points_reconstructed": reconstructed}


def map_info(name: str, work: Path, loc) -> dict[str, Any]:
    """What GET /v1/maps says about a map. `metric`: the map's unit is the metre, from the WORK's
    record (see work_metric); an SfM map has an arbitrary scale."""
    m = loc.map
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
        **point_counts(work, m),
        "bytes": int((work / "map.h5").stat().st_size),
        "metric": work_metric(work),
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
        self.loader: Callable | None = None  # what reload uses when given none (load's loader)

    @classmethod
    def load(cls, works: Sequence[Path | str], loader: Callable | None = None) -> "MapRegistry":
        registry = cls([load_served_map(n, w, loader) for n, w in zip(map_names(works), works)])
        registry.loader = loader
        return registry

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
            new = load_served_map(old.name, old.work, loader or self.loader)
            new.generation = old.generation + 1
            with self._swap:
                self._maps[old.name] = new
        logger.info("map %s reloaded (generation %d)", name, new.generation)
        return new
