"""The procedural demo scene: a textured room with boxes, seen along a mapping and a query path.

The room is modelled in the model frame of pram.demo.common (metres, x in [0, 6], y in [0, 5],
z in [0, 2.8], z up, floor at z = 0) and moved into the world frame by its fixed rigid transform, so that
the world's up direction (`WORLD_UP`) is not a coordinate axis: code that needs the up direction has to
estimate it (e.g. from the cameras) rather than assume z or -y. Poses and intrinsics: pram.demo.common.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .. import PramError
from ..datasets.layout import write_dataset
from ..geometry import Camera, Pose
from ..io_utils import atomic_dir, write_json
from .common import (ROOM_TO_WORLD_R, ROOM_TO_WORLD_T, TEXELS_PER_METRE, WORLD_UP, demo_camera, look_pose,
                     model_to_world, sensor, textured_quad, write_png)
from .render import Quad, RenderOutput, opencv_K, render

logger = logging.getLogger("pram")

ROOM_SIZE = (6.0, 5.0, 2.8)


@dataclass
class Scene:
    quads: list[Quad]  # in the world frame
    seed: int
    boxes: list[dict] = field(default_factory=list)  # room frame: centre_xy, size (sx, sy, sz), yaw_deg
    room_size: tuple[float, float, float] = ROOM_SIZE
    up: np.ndarray = field(default_factory=lambda: WORLD_UP.copy())

    def room_to_world(self, x: np.ndarray) -> np.ndarray:
        return model_to_world(x)


def build_scene(seed: int = 0, num_boxes: int = 6, texels_per_metre: float = TEXELS_PER_METRE) -> Scene:
    """The room (floor, 4 walls, ceiling) and `num_boxes` textured boxes on the floor, in the world frame."""
    rng = np.random.default_rng([seed, 1])
    L, W, H = ROOM_SIZE
    texel_m = 1.0 / texels_per_metre
    light = np.array([L / 2 + 0.4, W / 2 - 0.3, H - 0.1])
    z, x, y = np.eye(3)[2], np.eye(3)[0], np.eye(3)[1]
    hue0 = rng.uniform(0, 1)
    hues = [hue0 + 0.618034 * k for k in range(6 + num_boxes)]  # well-spread tints, one per surface/box
    quads = [
        textured_quad([L / 2, W / 2, 0.0], z, -y, L, W, rng, texel_m, light, "floor", hues[0]),
        textured_quad([L / 2, W / 2, H], -z, y, L, W, rng, texel_m, light, "ceiling", hues[1]),
        textured_quad([L / 2, 0.0, H / 2], y, -z, L, H, rng, texel_m, light, "wall_y0", hues[2]),
        textured_quad([L / 2, W, H / 2], -y, -z, L, H, rng, texel_m, light, "wall_y1", hues[3]),
        textured_quad([0.0, W / 2, H / 2], x, -z, W, H, rng, texel_m, light, "wall_x0", hues[4]),
        textured_quad([L, W / 2, H / 2], -x, -z, W, H, rng, texel_m, light, "wall_x1", hues[5]),
    ]
    boxes = _place_boxes(rng, num_boxes)
    for bi, box in enumerate(boxes):
        c, (sx, sy, sz), yaw = np.array([*box["centre_xy"], 0.0]), box["size"], np.radians(box["yaw_deg"])
        e1 = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        e2 = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
        quads.append(textured_quad(c + [0, 0, sz], z, -e2, sx, sy, rng, texel_m, light, f"box{bi}_top", hues[6 + bi]))
        for n, half, width in ((e1, sx / 2, sy), (-e1, sx / 2, sy), (e2, sy / 2, sx), (-e2, sy / 2, sx)):
            quads.append(textured_quad(c + n * half + [0, 0, sz / 2], n, -z, width, sz, rng, texel_m, light,
                               f"box{bi}_side", hues[6 + bi]))
    for q in quads:  # room frame -> world frame
        q.origin = q.origin @ ROOM_TO_WORLD_R.T + ROOM_TO_WORLD_T
        q.axis_u = ROOM_TO_WORLD_R @ q.axis_u
        q.axis_v = ROOM_TO_WORLD_R @ q.axis_v
    return Scene(quads=quads, seed=seed, boxes=boxes)


def _place_boxes(rng: np.random.Generator, n: int) -> list[dict]:
    """Boxes on the floor between the camera paths (radius < 1.4 m from the room centre) and the walls."""
    L, W, _ = ROOM_SIZE
    centre = np.array([L / 2, W / 2])
    boxes: list[dict] = []
    for _ in range(2000):
        if len(boxes) == n:
            break
        size = (rng.uniform(0.35, 0.8), rng.uniform(0.35, 0.8), rng.uniform(0.3, 1.2))
        r = 0.5 * np.hypot(size[0], size[1])  # bounding circle
        ang = rng.uniform(0, 2 * np.pi)
        dist = rng.uniform(1.75 + r, 3.0)
        p = centre + dist * np.array([np.cos(ang), np.sin(ang)])
        if not (0.15 + r < p[0] < L - 0.15 - r and 0.15 + r < p[1] < W - 0.15 - r):
            continue
        if any(np.linalg.norm(p - b["centre_xy"]) < r + b["radius"] + 0.3 for b in boxes):
            continue
        boxes.append({"centre_xy": p, "size": size, "yaw_deg": float(rng.uniform(0, 90)), "radius": r})
    return boxes


def camera_paths(seed: int = 0, num_mapping: int = 30, num_queries: int = 15) -> tuple[list[Pose], list[Pose]]:
    """Mapping path: a loop of radius ~0.9 m around the room centre looking outwards, with smooth
    height, heading, pitch and roll variation. Query path: positions and orientations in between
    the mapping views, randomly perturbed (never equal to a mapping view)."""
    rng = np.random.default_rng([seed, 2])
    L, W, _ = ROOM_SIZE
    c = np.array([L / 2, W / 2])
    ph = rng.uniform(0, 2 * np.pi, 5)
    mapping = []
    for i in range(num_mapping):
        th = 2 * np.pi * i / num_mapping
        r = 0.9 + 0.1 * np.sin(3 * th + ph[0])
        pos = np.array([*(c + r * np.array([np.cos(th), np.sin(th)])), 1.5 + 0.15 * np.sin(4 * th + ph[1])])
        mapping.append(look_pose(pos, np.degrees(th) + 10 * np.sin(3 * th + ph[2]),
                             -20 + 5 * np.sin(2 * th + ph[3]), 2 * np.sin(5 * th + ph[4])))
    queries = []
    for k in range(num_queries):
        # between two neighbouring mapping views, then perturbed
        th = 2 * np.pi * (k + 0.5 * num_queries / num_mapping + rng.uniform(-0.15, 0.15)) / num_queries
        r = rng.uniform(0.7, 1.1)
        pos = np.array([*(c + r * np.array([np.cos(th), np.sin(th)])), rng.uniform(1.3, 1.7)])
        queries.append(look_pose(pos, np.degrees(th) + rng.uniform(-12, 12), rng.uniform(-26, -14),
                             rng.uniform(-4, 4)))
    return mapping, queries


def render_view(scene: Scene, camera: Camera, pose: Pose, supersample: int = 2,
                with_depth: bool = False) -> RenderOutput:
    """Noise-free rendering of the scene by a dataset camera (COLMAP-convention K)."""
    return render(scene.quads, opencv_K(camera.K), pose.R, pose.t, camera.width, camera.height,
                  supersample=supersample, with_depth=with_depth)


_README = """# pram demo scene (procedural, seed {seed})

A {L:g} m x {W:g} m x {H:g} m room (floor, four walls, ceiling) with {nb} textured boxes on the floor,
rendered by `pram.demo` (pure numpy/OpenCV, exact pinhole geometry). Units are metres.

- images/: {nm} mapping images (`map_*.png`, a loop around the room centre looking at the walls)
  and {nq} queries (`query_*.png`, between the mapping views). {w}x{h} PNG.
- gt/: COLMAP text model with the ground-truth world->camera poses of all images (queries too,
  for evaluation only) and their PINHOLE intrinsics (COLMAP pixel convention: cx = W/2).
- mapping.txt, queries.txt, queries_with_intrinsics.txt: the posed-image layout of pram.

World frame: the room is rotated so that "up" is not a coordinate axis:
up = ({up[0]:.6f}, {up[1]:.6f}, {up[2]:.6f}) (gravity points along -up). The floor is the plane
through ({f0[0]:.4f}, {f0[1]:.4f}, {f0[2]:.4f}) with normal up. scene.json holds the same values.
"""


def generate_scene(out: Path, seed: int = 0, num_mapping: int = 30, num_queries: int = 15,
                   width: int = 640, height: int = 480, *,
                   texels_per_metre: float = TEXELS_PER_METRE) -> Path:
    """Write the demo scene as a posed-image dataset in `out`, deterministic from `seed`.

    `out` must be absent, empty or a previous demo scene (it is replaced as a whole).
    A lower texels_per_metre makes a quick, blurrier scene (tests)."""
    out = Path(out)
    if num_mapping < 3 or num_queries < 0 or width < 16 or height < 16:
        raise PramError(f"invalid demo scene size: {num_mapping} mapping, {num_queries} queries, {width}x{height}")
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not (out / "scene.json").is_file())):
        raise PramError(f"refusing to overwrite {out}: not empty and not a pram demo scene")
    t0 = time.perf_counter()
    scene = build_scene(seed, texels_per_metre=texels_per_metre)
    t_build = time.perf_counter() - t0
    logger.info("demo scene: %d surfaces textured in %.1f s", len(scene.quads), t_build)
    map_poses, query_poses = camera_paths(seed, num_mapping, num_queries)
    camera = demo_camera(width, height)
    mapping = [f"map_{i:03d}.png" for i in range(num_mapping)]
    queries = [f"query_{i:03d}.png" for i in range(num_queries)]
    poses = dict(zip(mapping + queries, map_poses + query_poses))
    cameras = {n: camera for n in poses}
    with atomic_dir(out) as tmp:
        (tmp / "images").mkdir()
        for i, name in enumerate(tqdm(mapping + queries, desc="rendering demo scene", unit="img")):
            img = render_view(scene, camera, poses[name]).image
            write_png(tmp / "images" / name, sensor(img, np.random.default_rng([seed, 3, i])))
        floor_point = scene.room_to_world(np.zeros(3))
        L, W, H = ROOM_SIZE
        readme = _README.format(seed=seed, L=L, W=W, H=H, nb=len(scene.boxes), nm=num_mapping, nq=num_queries,
                                w=width, h=height, up=scene.up, f0=floor_point)
        write_dataset(tmp, cameras, poses, mapping, queries, readme=readme)
        write_json(tmp / "scene.json", {
            "generator": "pram.demo", "seed": seed, "units": "metres", "up": scene.up,
            "room_size": list(ROOM_SIZE), "room_to_world_R": ROOM_TO_WORLD_R, "room_to_world_t": ROOM_TO_WORLD_T,
            "boxes": [{k: v for k, v in b.items() if k != "radius"} for b in scene.boxes],
        })
    logger.info("demo scene written to %s in %.1f s", out, time.perf_counter() - t0)
    return out
