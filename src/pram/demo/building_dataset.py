"""The synthetic building as a posed-image dataset (benchmarks/scale.py): `generate_building`.

The building grows with the mapping set: num_rooms_for(num_mapping) rooms (about 50 mapping images a
room, the corridor's share included), so the images per room and the walk's step (~0.3 m) stay about the
same from 100 to thousands of images. Everything is a deterministic function of the seed: the plan, the
textures, the walks and the sensor noise (the same seed writes the same bytes).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .. import PramError
from ..datasets.layout import write_dataset
from ..geometry import Pose
from ..io_utils import atomic_dir, read_json, write_json
from .building import Building
from .common import (ROOM_TO_WORLD_R, ROOM_TO_WORLD_T, TEXELS_PER_METRE, WORLD_UP, demo_camera, look_pose, sensor,
                     write_png)
from .floorplan import FloorPlan, make_plan, num_rooms_for
from .walk import View, mapping_walk, query_views

logger = logging.getLogger("pram")

GENERATOR = "pram.demo.building"
VERSION = 1  # bumped whenever the same arguments would give other images
MIN_MAPPING = 40
MARKER = "building.json"


def default_num_queries(num_mapping: int) -> int:
    return max(20, num_mapping // 20)


@dataclass
class BuildingViews:
    plan: FloorPlan
    mapping: list[View]
    queries: list[View]

    def poses(self) -> tuple[list[Pose], list[Pose]]:
        def pose(v: View) -> Pose:
            return look_pose(np.array(v.centre), v.yaw_deg, v.pitch_deg, v.roll_deg)
        return [pose(v) for v in self.mapping], [pose(v) for v in self.queries]


def building_views(seed: int, num_mapping: int, num_queries: int | None = None) -> BuildingViews:
    """The plan of the building of `seed` sized for num_mapping images, its mapping walk and queries."""
    check_size(seed, num_mapping, default_num_queries(num_mapping) if num_queries is None else num_queries)
    plan = make_plan(seed, num_rooms_for(num_mapping))
    mapping = mapping_walk(plan, num_mapping, seed)
    queries = query_views(plan, mapping, default_num_queries(num_mapping) if num_queries is None else num_queries,
                          seed)
    return BuildingViews(plan, mapping, queries)


def check_size(seed: int, num_mapping: int, num_queries: int, width: int = 640, height: int = 480) -> None:
    if num_mapping < MIN_MAPPING:
        raise PramError(f"a building needs at least {MIN_MAPPING} mapping images, not {num_mapping}")
    if num_queries < 1:
        raise PramError(f"a building needs at least 1 query, not {num_queries}")
    if width < 16 or height < 16:
        raise PramError(f"images of at least 16x16 pixels, not {width}x{height}")
    if seed < 0:
        raise PramError(f"the seed must be >= 0, not {seed}")


def dataset_settings(seed: int, num_mapping: int, num_queries: int | None, width: int, height: int,
                     texels_per_metre: float, supersample: int) -> dict:
    """What makes a building dataset (MARKER holds it too): equal settings, equal bytes."""
    return {"generator": GENERATOR, "version": VERSION, "seed": int(seed), "num_mapping": int(num_mapping),
            "num_queries": int(default_num_queries(num_mapping) if num_queries is None else num_queries),
            "width": int(width), "height": int(height), "texels_per_metre": float(texels_per_metre),
            "supersample": int(supersample)}


def is_building(root: Path, settings: dict | None = None) -> bool:
    """root holds a finished building dataset (with these settings, when given)."""
    marker = Path(root) / MARKER
    if not marker.is_file() or not (Path(root) / "queries_with_intrinsics.txt").is_file():
        return False
    if settings is None:
        return True
    try:
        found = read_json(marker).get("settings")
    except (OSError, ValueError, AttributeError):
        return False
    return found == settings


_README = """# pram synthetic building (seed {seed})

A corridor of {length:.1f} m with {rooms} rooms on both sides ({identical} of them identical offices:
same size, furniture and textures, only their posters differ), rendered by `pram.demo` (exact pinhole
geometry). Units are metres.

- images/: {nm} mapping images (`map_*.png`, one walk through every room) and {nq} queries
  (`query_*.png`, off the walk: moved 12-30 cm sideways and turned 5-15 degrees). {w}x{h} PNG.
- gt/: COLMAP text model with the ground-truth world->camera poses of all images (queries too, for
  evaluation only) and their PINHOLE intrinsics (COLMAP pixel convention: cx = W/2).
- mapping.txt, queries.txt, queries_with_intrinsics.txt: the posed-image layout of pram; pram.json: the
  "building" preset (landmarks auto, pairs matched under the known poses). building.json: the settings, the plan and the world frame.

World frame: up = ({up[0]:.6f}, {up[1]:.6f}, {up[2]:.6f}) (not a coordinate axis; gravity along -up).
"""


def _plan_record(plan: FloorPlan) -> dict:
    return {"corridor": {"length": plan.length, "width": plan.corridor_width, "height": plan.height,
                         "segments": plan.segments, "partitions": plan.partitions},
            "rooms": [{"index": r.index, "side": r.side, "footprint": r.footprint, "door_x": r.door_x,
                       "template": r.template, "furniture": len(r.layout.furniture), "posters": len(r.posters)}
                      for r in plan.rooms],
            "identical_rooms": plan.num_identical}


def generate_building(out: Path | str, seed: int = 0, num_mapping: int = 100, num_queries: int | None = None,
                      width: int = 640, height: int = 480, *, texels_per_metre: float = TEXELS_PER_METRE,
                      supersample: int = 2) -> Path:
    """Write the building of `seed` for num_mapping mapping images as a posed-image dataset in `out`
    (absent, empty or a previous building: replaced as a whole, atomically)."""
    out = Path(out)
    settings = dataset_settings(seed, num_mapping, num_queries, width, height, texels_per_metre, supersample)
    check_size(seed, num_mapping, settings["num_queries"], width, height)
    if out.exists() and not out.is_dir():
        raise PramError(f"not a folder: {out}")
    if out.is_dir() and any(out.iterdir()) and not (out / MARKER).is_file():
        raise PramError(f"refusing to overwrite {out}: not empty and not a pram building")
    t0 = time.perf_counter()
    views = building_views(seed, num_mapping, settings["num_queries"])
    building = Building(views.plan, texels_per_metre)
    map_poses, query_poses = views.poses()
    camera = demo_camera(width, height)
    mapping = [f"map_{i:05d}.png" for i in range(num_mapping)]
    queries = [f"query_{i:04d}.png" for i in range(len(query_poses))]
    poses = dict(zip(mapping + queries, map_poses + query_poses))
    # render the queries beside their mapping views: the surfaces they see are still in the cache
    centres = np.array([v.centre for v in views.mapping])
    near = [int(np.argmin(np.linalg.norm(centres - np.array(q.centre), axis=1))) for q in views.queries]
    order = sorted(range(len(poses)), key=lambda i: (i, 0) if i < num_mapping else (near[i - num_mapping], 1))
    names = mapping + queries
    logger.info("building of seed %d: %d rooms (%d identical), %.1f m of corridor; %d mapping images, %d queries",
                seed, len(views.plan.rooms), views.plan.num_identical, views.plan.length, num_mapping, len(queries))
    with atomic_dir(out) as tmp:
        (tmp / "images").mkdir()
        t1 = time.perf_counter()
        for i in tqdm(order, desc="rendering building", unit="img"):
            img = building.render(camera, poses[names[i]], supersample=supersample).image
            write_png(tmp / "images" / names[i], sensor(img, np.random.default_rng([seed, 23, i])))
        render_s = time.perf_counter() - t1
        write_dataset(tmp, {n: camera for n in names}, poses, mapping, queries,
                      readme=_README.format(seed=seed, length=views.plan.length, rooms=len(views.plan.rooms),
                                            identical=views.plan.num_identical, nm=num_mapping, nq=len(queries),
                                            w=width, h=height, up=WORLD_UP))
        write_json(tmp / "pram.json", {"preset": "building", "source": GENERATOR, "mapping": num_mapping,
                                       "queries": len(queries)})
        write_json(tmp / MARKER, {"settings": settings, "units": "metres", "up": WORLD_UP,
                                  "model_to_world_R": ROOM_TO_WORLD_R, "model_to_world_t": ROOM_TO_WORLD_T,
                                  **_plan_record(views.plan)})
    logger.info("building written to %s in %.1f s (%.2f images/s rendered, %d textures made)", out,
                time.perf_counter() - t0, len(names) / max(render_s, 1e-9), building.textures_made)
    return out
