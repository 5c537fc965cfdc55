"""The synthetic building's surfaces and their rendering (the plan: pram.demo.floorplan).

Surfaces. Every cell (room, corridor segment) is closed by textured quads: floor, ceiling, walls (a
wall with a door or a partition opening is cut into the pieces around it), and in rooms furniture boxes
and posters. Each surface's texture comes from its own seed, lit by its cell's ceiling light, and is made
when first seen (kept in a cache of bounded size, so a building of thousands of images fits in memory).
The identical offices of a template take their floor, ceiling, walls and furniture from the template's
seeds in their own room frame, so that their textures are the same arrays; only their posters differ.

Rendering. From the cell holding the camera, the cell tree is walked through the portals in view; a
cell behind portals is drawn only inside the bounding box of their projections (the z-buffer does the
rest), which gives the same image as drawing every quad of the building, in time that does not grow with
the building.
"""
from __future__ import annotations

import logging
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from ..geometry import Camera, Pose, camera_center
from .common import ROOM_TO_WORLD_R, ROOM_TO_WORLD_T, TEXELS_PER_METRE, model_to_world, moved_quad, textured_quad
from .floorplan import DOOR_HEIGHT, DOOR_WIDTH, PARTITION_HEIGHT, PARTITION_OPENING, FloorPlan, Room
from .render import Quad, Rect, RenderOutput, clip_near, opencv_K, render

logger = logging.getLogger("pram")

_FAMILY = {"template": 0, "room": 1, "corridor": 2, "poster": 3}


@dataclass(frozen=True)
class Surface:
    """A textured rectangle in the frame of room `frame` (-1: the model frame). key: its texture's cache
    key and seed (the identical offices' surfaces share theirs)."""
    key: tuple[int, ...]
    centre: tuple[float, float, float]
    normal: tuple[float, float, float]
    down: tuple[float, float, float]
    size: tuple[float, float]
    light: tuple[float, float, float]
    frame: int
    name: str
    density: float = 90.0


def _t(v) -> tuple[float, float, float]:
    return tuple(float(x) for x in v)  # type: ignore[return-value]


def _wall(key, a: float, b: float, holes: list[tuple[float, float]], hole_top: float, height: float, point,
          normal, light, frame: int, name: str) -> list[Surface]:
    """A vertical wall from a to b along its axis (point(u, z) gives the 3D point of axis coordinate u at
    height z), cut round openings holes = [(u0, u1)] from the floor to hole_top."""
    pieces, u = [], a
    for h0, h1 in sorted(holes):
        if h0 > u + 1e-6:
            pieces.append((u, h0, 0.0, height))
        pieces.append((h0, h1, hole_top, height))
        u = h1
    if b > u + 1e-6:
        pieces.append((u, b, 0.0, height))
    return [Surface((*key, j), _t(point((u0 + u1) / 2, (z0 + z1) / 2)), _t(normal), (0.0, 0.0, -1.0),
                    (u1 - u0, z1 - z0), _t(light), frame, f"{name}{j}") for j, (u0, u1, z0, z1) in enumerate(pieces)]


def room_surfaces(seed: int, room: Room, height: float) -> list[Surface]:
    """Floor, ceiling, walls, furniture (from the layout's seeds) and posters (the room's own)."""
    lay = room.layout
    W, D, H = lay.width, lay.depth, height
    key = (seed, _FAMILY[lay.key[0]], lay.key[1])
    light = (W / 2 + 0.3, D / 2 - 0.2, H - 0.1)
    f, i = room.index, 0

    def s(name, centre, normal, down, size, density=90.0):
        nonlocal i
        i += 1
        return Surface((*key, i), _t(centre), _t(normal), _t(down), size, light, f, name, density)

    out = [s("floor", (W / 2, D / 2, 0), (0, 0, 1), (0, -1, 0), (W, D)),
           s("ceiling", (W / 2, D / 2, H), (0, 0, -1), (0, 1, 0), (W, D)),
           s("wall_back", (W / 2, D, H / 2), (0, -1, 0), (0, 0, -1), (W, H)),
           s("wall_left", (0, D / 2, H / 2), (1, 0, 0), (0, 0, -1), (D, H)),
           s("wall_right", (W, D / 2, H / 2), (-1, 0, 0), (0, 0, -1), (D, H))]
    e = DOOR_WIDTH / 2
    out += _wall((*key, 100), 0.0, W, [(lay.door_x - e, lay.door_x + e)], DOOR_HEIGHT, H,
                 lambda u, z: (u, 0.0, z), (0, 1, 0), light, f, "wall_door")
    for k, box in enumerate(lay.furniture):
        (sx, sy, sz), yaw = box.size, np.radians(box.yaw_deg)
        c = np.array([*box.centre, 0.0])
        e1, e2 = np.array([np.cos(yaw), np.sin(yaw), 0.0]), np.array([-np.sin(yaw), np.cos(yaw), 0.0])
        out.append(s(f"box{k}_top", c + [0, 0, sz], (0, 0, 1), -e2, (sx, sy)))
        for n, half, width in ((e1, sx / 2, sy), (-e1, sx / 2, sy), (e2, sy / 2, sx), (-e2, sy / 2, sx)):
            out.append(s(f"box{k}_side", c + n * half + [0, 0, sz / 2], n, (0, 0, -1), (width, sz)))
    for j, p in enumerate(room.posters):
        normal, centre = {0: ((0, -1, 0), (p.along, D - 0.01, p.z)), 1: ((1, 0, 0), (0.01, p.along, p.z)),
                          2: ((-1, 0, 0), (W - 0.01, p.along, p.z))}[p.wall]
        out.append(Surface((seed, _FAMILY["poster"], room.index, j), _t(centre), _t(normal), (0.0, 0.0, -1.0),
                           (p.width, p.height), light, f, f"poster{j}", 250.0))
    return out


def segment_surfaces(seed: int, plan: FloorPlan, k: int) -> list[Surface]:
    """Floor, ceiling, side walls (cut round the doors), end walls and partition faces of segment k."""
    a, b = plan.segments[k]
    hw, H, L = plan.corridor_width / 2, plan.height, plan.length
    key = (seed, _FAMILY["corridor"], k)
    light = ((a + b) / 2, 0.0, H - 0.1)
    mid, e = (a + b) / 2, DOOR_WIDTH / 2
    out = [Surface((*key, 1), (mid, 0.0, 0.0), (0, 0, 1), (0, -1, 0), (b - a, 2 * hw), light, -1, "floor"),
           Surface((*key, 2), (mid, 0.0, H), (0, 0, -1), (0, 1, 0), (b - a, 2 * hw), light, -1, "ceiling")]
    for side, j in ((1, 100), (-1, 200)):
        holes = [(r.door_x - e, r.door_x + e) for r in plan.rooms if r.side == side and a <= r.door_x <= b]
        out += _wall((*key, j), a, b, holes, DOOR_HEIGHT, H, lambda u, z, s=side: (u, s * hw, z), (0, -side, 0),
                     light, -1, f"wall_{'north' if side > 0 else 'south'}")
    pe = PARTITION_OPENING / 2
    for x, normal, j in ((a, 1.0, 300), (b, -1.0, 400)):
        if x in (0.0, L):
            out += _wall((*key, j), -hw, hw, [], 0.0, H, lambda u, z, x=x: (x, u, z), (normal, 0, 0), light, -1, "end")
        elif x in plan.partitions:
            out += _wall((*key, j), -hw, hw, [(-pe, pe)], PARTITION_HEIGHT, H, lambda u, z, x=x: (x, u, z),
                         (normal, 0, 0), light, -1, "partition")
    return out


class Building:
    """A floor plan with its surfaces, rendered through its portals."""

    def __init__(self, plan: FloorPlan, texels_per_metre: float = TEXELS_PER_METRE, cache_mb: float = 1024.0):
        self.plan = plan
        self.texel_m = 1.0 / texels_per_metre
        self.surfaces = [room_surfaces(plan.seed, r, plan.height) for r in plan.rooms]
        self.surfaces += [segment_surfaces(plan.seed, plan, k) for k in range(len(plan.segments))]
        self._cache: OrderedDict[tuple[int, ...], Quad] = OrderedDict()
        self._cache_bytes, self._budget = 0, int(cache_mb * 2 ** 20)
        self.textures_made = 0
        self._portal_world = [(model_to_world(p.corners), ROOM_TO_WORLD_R @ p.normal) for p in plan.portals]
        self._geometry = [self._world_geometry(ss) for ss in self.surfaces]

    def _world_geometry(self, surfaces: list[Surface]) -> tuple[np.ndarray, np.ndarray]:
        """Corners (S, 4, 3) and normals (S, 3) of surfaces in the world frame (no texture needed)."""
        corners, normals = [], []
        for s in surfaces:
            n, down = np.array(s.normal), np.array(s.down)
            u = np.cross(n, down)
            c = np.array(s.centre)
            local = np.array([c + a * u * s.size[0] / 2 + b * down * s.size[1] / 2
                              for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
            if s.frame >= 0:
                room = self.plan.rooms[s.frame]
                local, n = room.to_model(local), room.rotation @ n
            corners.append(model_to_world(local))
            normals.append(ROOM_TO_WORLD_R @ n)
        return np.array(corners).reshape(-1, 4, 3), np.array(normals).reshape(-1, 3)

    def _local_quad(self, s: Surface) -> Quad:
        q = self._cache.get(s.key)
        if q is not None:
            self._cache.move_to_end(s.key)
            return q
        rng = np.random.default_rng(list(s.key))
        q = textured_quad(s.centre, s.normal, s.down, s.size[0], s.size[1], rng, self.texel_m, np.array(s.light),
                          s.name, density=s.density)
        self.textures_made += 1
        self._cache[s.key] = q
        self._cache_bytes += q.texture.nbytes
        while self._cache_bytes > self._budget and len(self._cache) > 1:
            _, old = self._cache.popitem(last=False)
            self._cache_bytes -= old.texture.nbytes
        return q

    def quads(self, cell: int, which: list[int] | None = None) -> list[Quad]:
        """The cell's quads (those of index `which`) in the world frame (textures made on first use)."""
        out = []
        for j in range(len(self.surfaces[cell])) if which is None else which:
            s = self.surfaces[cell][j]
            q = self._local_quad(s)
            if s.frame >= 0:
                room = self.plan.rooms[s.frame]
                q = moved_quad(q, room.rotation, room.translation)
            out.append(moved_quad(q, ROOM_TO_WORLD_R, ROOM_TO_WORLD_T))
        return out

    def visible_cells(self, K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int) -> dict[int, Rect]:
        """Cells that may be seen by the camera (OpenCV K), each with the rectangle (output pixels) it may be
        seen in; None when the camera is in no cell (then everything is drawn)."""
        C = camera_center(R, t)
        cm = ROOM_TO_WORLD_R.T @ (C - ROOM_TO_WORLD_T)
        start = self.plan.cell_at(cm[0], cm[1])
        if start < 0:
            return {c: (0.0, 0.0, width - 1.0, height - 1.0) for c in range(len(self.plan.cells))}
        rects: dict[int, Rect] = {start: (0.0, 0.0, width - 1.0, height - 1.0)}
        stack = [(start, rects[start], {start})]
        while stack:
            cell, rect, seen = stack.pop()
            for pi in self.plan.cells[cell].portals:
                portal = self.plan.portals[pi]
                nxt = portal.b if portal.a == cell else portal.a
                if nxt in seen:
                    continue
                r = self._through(pi, cell, C, K, R, t, rect)
                if r is None:
                    continue
                old = rects.get(nxt)
                rects[nxt] = r if old is None else (min(old[0], r[0]), min(old[1], r[1]), max(old[2], r[2]),
                                                    max(old[3], r[3]))
                stack.append((nxt, r, seen | {nxt}))
        return rects

    def _through(self, pi: int, cell: int, C, K, R, t, rect: Rect) -> Rect | None:
        """The part of rect in which portal pi (seen from `cell`) can be looked through, or None."""
        corners, normal = self._portal_world[pi]
        if self.plan.portals[pi].a != cell:
            normal = -normal
        d = float((C - corners[0]) @ normal)  # < 0: the camera is on this cell's side
        if abs(d) < 0.05:
            e1, e2 = corners[1] - corners[0], corners[3] - corners[0]
            u, v = (C - corners[0]) @ e1 / (e1 @ e1), (C - corners[0]) @ e2 / (e2 @ e2)
            if -0.1 <= u <= 1.1 and -0.1 <= v <= 1.1:
                return rect  # standing in the opening: anything may be seen through it
        if d >= 0:
            return None
        poly = clip_near(corners @ R.T + t, 1e-4)
        if len(poly) < 3:
            return None
        p = poly @ K.T
        uv = p[:, :2] / p[:, 2:3]
        x0, y0 = max(rect[0], uv[:, 0].min()), max(rect[1], uv[:, 1].min())
        x1, y1 = min(rect[2], uv[:, 0].max()), min(rect[3], uv[:, 1].max())
        return (x0, y0, x1, y1) if x0 <= x1 and y0 <= y1 else None

    def _in_view(self, cell: int, rect: Rect, K: np.ndarray, pose: Pose) -> list[int]:
        """The cell's surfaces that face the camera and reach into rect: the only ones the rasterizer would
        draw (the others' textures need not be made)."""
        corners, normals = self._geometry[cell]
        C = pose.center
        out = []
        for j in np.nonzero(((C - corners[:, 0]) * normals).sum(1) > 1e-9)[0]:
            poly = clip_near(corners[j] @ pose.R.T + pose.t, 0.05)
            if len(poly) < 3:
                continue
            p = poly @ K.T
            uv = p[:, :2] / p[:, 2:3]
            lo, hi = uv.min(0), uv.max(0)
            if lo[0] <= rect[2] + 1 and hi[0] >= rect[0] - 1 and lo[1] <= rect[3] + 1 and hi[1] >= rect[1] - 1:
                out.append(int(j))
        return out

    def render(self, camera: Camera, pose: Pose, supersample: int = 2, with_depth: bool = False,
               cull: bool = True) -> RenderOutput:
        """The view of a dataset camera (COLMAP-convention K); cull=False draws every quad (a check)."""
        K = opencv_K(camera.K)
        if cull:
            cells = self.visible_cells(K, pose.R, pose.t, camera.width, camera.height)
        else:
            cells = {c: (0.0, 0.0, camera.width - 1.0, camera.height - 1.0) for c in range(len(self.plan.cells))}
        quads: list[Quad] = []
        clips: list[Rect] = []
        for c in sorted(cells):
            qs = self.quads(c, self._in_view(c, cells[c], K, pose) if cull else None)
            quads += qs
            clips += [cells[c]] * len(qs)
        return render(quads, K, pose.R, pose.t, camera.width, camera.height, supersample=supersample,
                      with_depth=with_depth, clips=clips)
