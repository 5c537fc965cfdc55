"""The floor plan of the synthetic building (pram.demo.building): a corridor with rooms on both sides.

Model frame (pram.demo.common, moved into the world by its fixed transform): metres, z up, floor at
z = 0, ceiling at HEIGHT. The corridor runs along +x from x = 0 to x = length, between y = -w/2 and
y = +w/2 (w = CORRIDOR_WIDTH). Rooms of different sizes line it on both sides, side by side from
x = ROOM_X0: north rooms (side +1) at y > w/2, south rooms (side -1) at y < -w/2. Every room has one
door (an opening of DOOR_WIDTH x DOOR_HEIGHT) in the wall it shares with the corridor; long corridors
are cut by partition walls (fire doors) with an opening in the middle, at room boundaries clear of the
doors and at least PARTITION_EVERY metres apart, so that no view runs down the whole building.

Room frame (a room's own): door wall at y = 0, interior y in [0, depth], x in [0, width], z up. A north
room's frame is the model frame moved by (x0, w/2); a south room's is turned by 180 degrees about z, so
that identical offices (rooms of one template: same size, door, furniture and textures) on either side
are rigid copies of each other, never mirror images.

Cells: every room and every corridor segment (the corridor cut between doors and at the partitions) is a
closed box whose only openings are portals (doors, segment boundaries, partition openings) to its
neighbours. The cells form a tree, which pram.demo.building walks to render only what can be seen.
"""
from __future__ import annotations

import bisect
from dataclasses import dataclass, field

import numpy as np

from .. import PramError

HEIGHT = 2.8
CORRIDOR_WIDTH = 2.2
DOOR_WIDTH = 1.1
DOOR_HEIGHT = 2.1
PARTITION_OPENING = 1.4  # width of the opening in a partition wall, centred on the corridor's axis
PARTITION_HEIGHT = 2.2
PARTITION_EVERY = 16.0  # metres of corridor between partition walls (at least)
ROOM_X0 = 0.5  # where the first room of each side starts
END_PAD = 1.2  # corridor beyond the longer side's last room
IDENTICAL_SHARE = 0.3  # share of the rooms that are identical offices (from 3 rooms on)
WALL_CLEARANCE = 1.0  # the mapping loop keeps this far from the walls


@dataclass(frozen=True)
class Furniture:
    """A box on the floor (room frame): centre (x, y), size (sx, sy, sz), turned by yaw_deg about z."""
    centre: tuple[float, float]
    size: tuple[float, float, float]
    yaw_deg: float

    @property
    def radius(self) -> float:
        return 0.5 * float(np.hypot(self.size[0], self.size[1]))


@dataclass(frozen=True)
class Layout:
    """What the identical offices of one template share (room frame). key names the texture family:
    ("template", k) or ("room", i)."""
    width: float
    depth: float
    door_x: float
    loop_radius: float
    furniture: tuple[Furniture, ...]
    key: tuple[str, int]

    @property
    def loop_centre(self) -> tuple[float, float]:
        return self.door_x, self.depth / 2


@dataclass(frozen=True)
class Poster:
    """A picture on a wall of one room, its own in every room (what tells identical offices apart).
    wall: 0 the back wall (y = depth), 1 the left (x = 0), 2 the right (x = width); along: its centre's
    coordinate along the wall (x on the back wall, y on the side walls); z: its centre's height."""
    wall: int
    along: float
    z: float
    width: float
    height: float


@dataclass
class Room:
    index: int
    side: int  # +1 north, -1 south
    x0: float  # the room's extent along the corridor starts here
    layout: Layout
    template: int | None  # identical offices share a template
    posters: tuple[Poster, ...]
    corridor_width: float = CORRIDOR_WIDTH

    @property
    def rotation(self) -> np.ndarray:
        """Room frame -> model frame rotation (3x3)."""
        return np.eye(3) if self.side > 0 else np.diag([-1.0, -1.0, 1.0])

    @property
    def translation(self) -> np.ndarray:
        if self.side > 0:
            return np.array([self.x0, self.corridor_width / 2, 0.0])
        return np.array([self.x0 + self.layout.width, -self.corridor_width / 2, 0.0])

    @property
    def yaw_deg(self) -> float:
        """Headings in the room frame + this = headings in the model frame."""
        return 0.0 if self.side > 0 else 180.0

    def to_model(self, p) -> np.ndarray:
        """Room-frame points (..., 2) or (..., 3) in the model frame."""
        p = np.asarray(p, np.float64)
        d = p.shape[-1]
        return p @ self.rotation[:d, :d].T + self.translation[:d]

    @property
    def footprint(self) -> tuple[float, float, float, float]:
        """x0, x1, y0, y1 in the model frame."""
        w, d, h = self.layout.width, self.layout.depth, self.corridor_width / 2
        return (self.x0, self.x0 + w, h, h + d) if self.side > 0 else (self.x0, self.x0 + w, -h - d, -h)

    @property
    def door_x(self) -> float:
        """The door's centre along the corridor (model x)."""
        return float(self.to_model([self.layout.door_x, 0.0])[0])


@dataclass
class Portal:
    """An opening between cells a and b: a rectangle (corners, model frame), normal from a into b."""
    a: int
    b: int
    corners: np.ndarray
    normal: np.ndarray


@dataclass
class Cell:
    kind: str  # "room" or "corridor"
    box: tuple[float, float, float, float]  # x0, x1, y0, y1 (model frame)
    index: int  # the room's index, or the segment's
    portals: list[int] = field(default_factory=list)


@dataclass
class FloorPlan:
    seed: int
    rooms: list[Room]
    length: float  # of the corridor
    segments: list[tuple[float, float]]  # corridor cells along x
    partitions: list[float]  # x of the partition walls (segment boundaries)
    cells: list[Cell]  # rooms first (cell i is room i), then the corridor segments
    portals: list[Portal]
    corridor_width: float = CORRIDOR_WIDTH
    height: float = HEIGHT

    def segment_cell(self, x: float) -> int:
        starts = [a for a, _ in self.segments]
        k = min(max(bisect.bisect_right(starts, x) - 1, 0), len(self.segments) - 1)
        return len(self.rooms) + k

    def cell_at(self, x: float, y: float) -> int:
        """The cell holding the model point (x, y) (the corridor on a door's plane); -1 outside."""
        if abs(y) <= self.corridor_width / 2 and 0.0 <= x <= self.length:
            return self.segment_cell(x)
        for room in self.rooms:
            x0, x1, y0, y1 = room.footprint
            if x0 <= x <= x1 and y0 <= y <= y1:
                return room.index
        return -1

    def is_free(self, x: float, y: float, margin: float) -> bool:
        """(x, y) is inside a room or the corridor, at least margin from its walls, the partitions and
        (in a room) its furniture."""
        c = self.cell_at(x, y)
        if c < 0:
            return False
        if self.cells[c].kind == "corridor":
            h = self.corridor_width / 2 - margin
            return (abs(y) <= h and margin <= x <= self.length - margin
                    and all(abs(x - p) >= margin for p in self.partitions))
        room = self.rooms[c]
        x0, x1, y0, y1 = room.footprint
        if not (x0 + margin <= x <= x1 - margin and y0 + margin <= y <= y1 - margin):
            return False
        local = (np.array([x, y]) - room.translation[:2]) @ room.rotation[:2, :2]
        return all(np.hypot(*(local - f.centre)) >= f.radius + margin for f in room.layout.furniture)

    @property
    def num_identical(self) -> int:
        return sum(r.template is not None for r in self.rooms)


def num_rooms_for(num_mapping: int, images_per_room: float = 70.0) -> int:
    """Rooms of a building whose mapping walk takes num_mapping images (about images_per_room each,
    the corridor's share included)."""
    return max(2, int(round(num_mapping / images_per_room)))


def _layout(rng: np.random.Generator, key: tuple[str, int], width_range, depth_range) -> Layout:
    w, d = float(rng.uniform(*width_range)), float(rng.uniform(*depth_range))
    r = float(np.clip(min(w, d) / 2 - WALL_CLEARANCE, 0.6, 1.1))
    lo, hi = r + WALL_CLEARANCE, w - r - WALL_CLEARANCE
    door_x = float(rng.uniform(lo, hi)) if hi > lo else w / 2
    return Layout(w, d, door_x, r, _furniture(rng, w, d, (door_x, d / 2), r, int(rng.integers(2, 6))), key)


def _furniture(rng: np.random.Generator, w: float, d: float, c: tuple[float, float], r: float,
               n: int) -> tuple[Furniture, ...]:
    """Boxes between the mapping loop and the walls, clear of the way from the door to the loop."""
    out: list[Furniture] = []
    for _ in range(2000):
        if len(out) == n:
            break
        f = Furniture((0.0, 0.0), (float(rng.uniform(0.4, 0.9)), float(rng.uniform(0.4, 0.9)),
                                   float(rng.uniform(0.4, 1.1))), float(rng.uniform(0, 90)))
        rad = f.radius
        if w - 0.3 - 2 * rad <= 0 or d - 0.3 - 2 * rad <= 0:
            continue
        p = np.array([rng.uniform(0.15 + rad, w - 0.15 - rad), rng.uniform(0.15 + rad, d - 0.15 - rad)])
        if np.hypot(*(p - c)) < r + 0.65 + rad:
            continue
        if abs(p[0] - c[0]) < DOOR_WIDTH / 2 + 0.35 + rad and p[1] < c[1]:
            continue  # the way in from the door
        if any(np.hypot(*(p - np.array(o.centre))) < rad + o.radius + 0.25 for o in out):
            continue
        out.append(Furniture((float(p[0]), float(p[1])), f.size, f.yaw_deg))
    return tuple(out)


def _posters(rng: np.random.Generator, layout: Layout) -> tuple[Poster, ...]:
    out = []
    for wall, length in ((0, layout.width), (1, layout.depth), (2, layout.depth)):
        slots = 2 if length >= 3.0 else 1
        for k in range(slots):
            a, b = 0.3 + k * length / slots, (k + 1) * length / slots - 0.3
            if (rng.random() > 0.85 and out) or b - a < 0.7:
                continue
            pw = float(rng.uniform(0.6, min(1.1, b - a - 0.1)))
            out.append(Poster(wall, float(rng.uniform(a + pw / 2, b - pw / 2)), float(rng.uniform(1.2, 1.7)),
                              pw, float(rng.uniform(0.5, 0.85))))
    return tuple(out)


def _template_groups(rng: np.random.Generator, num_rooms: int) -> list[list[int]]:
    """Which rooms are identical offices: groups of 2-4 rooms (none below 3 rooms)."""
    n = 0 if num_rooms < 3 else max(2, int(round(IDENTICAL_SHARE * num_rooms)))
    chosen = [int(i) for i in rng.permutation(num_rooms)[:n]]
    groups: list[list[int]] = []
    while chosen:
        g = min(len(chosen), int(rng.integers(2, 5)))
        if len(chosen) - g == 1:
            g += 1
        groups.append(sorted(chosen[:g]))
        chosen = chosen[g:]
    return groups


def make_plan(seed: int, num_rooms: int) -> FloorPlan:
    """The building of `seed` with num_rooms rooms (deterministic: the same seed, the same plan)."""
    if num_rooms < 2:
        raise PramError(f"a building needs at least 2 rooms, not {num_rooms}")
    rng = np.random.default_rng([seed, 20])
    groups = _template_groups(rng, num_rooms)
    templates = [_layout(rng, ("template", k), (3.2, 4.4), (3.6, 5.0)) for k in range(len(groups))]
    template_of = {i: k for k, g in enumerate(groups) for i in g}
    ends = {1: ROOM_X0, -1: ROOM_X0}
    rooms = []
    for i in range(num_rooms):
        k = template_of.get(i)
        layout = templates[k] if k is not None else _layout(rng, ("room", i), (3.2, 5.6), (3.4, 5.6))
        side = 1 if ends[1] <= ends[-1] else -1
        rooms.append(Room(i, side, ends[side], layout, k, _posters(rng, layout)))
        ends[side] += layout.width
    length = max(ends.values()) + END_PAD
    return _cells(seed, rooms, length)


def _cells(seed: int, rooms: list[Room], length: float) -> FloorPlan:
    doors = sorted(r.door_x for r in rooms)
    partitions: list[float] = []
    for x in sorted({r.x0 for r in rooms if r.x0 > ROOM_X0}):
        if x >= (partitions[-1] if partitions else 0.0) + PARTITION_EVERY and x <= length - 3.0 \
                and min(abs(x - d) for d in doors) >= 1.3:
            partitions.append(x)
    cuts = [0.5 * (a + b) for a, b in zip(doors, doors[1:]) if b - a > DOOR_WIDTH + 0.2]
    cuts = sorted([c for c in cuts if all(abs(c - p) > 0.6 for p in partitions)] + partitions)
    bounds = [0.0] + cuts + [length]
    segments = list(zip(bounds, bounds[1:]))
    hw = CORRIDOR_WIDTH / 2
    cells = [Cell("room", r.footprint, r.index) for r in rooms]
    cells += [Cell("corridor", (a, b, -hw, hw), k) for k, (a, b) in enumerate(segments)]
    plan = FloorPlan(seed, rooms, length, segments, partitions, cells, [])

    def connect(a: int, b: int, corners: list, normal) -> None:
        plan.portals.append(Portal(a, b, np.array(corners, np.float64), np.array(normal, np.float64)))
        cells[a].portals.append(len(plan.portals) - 1)
        cells[b].portals.append(len(plan.portals) - 1)

    for r in rooms:
        x, y, e = r.door_x, r.side * hw, DOOR_WIDTH / 2
        connect(r.index, plan.segment_cell(x), [[x - e, y, 0], [x + e, y, 0], [x + e, y, DOOR_HEIGHT],
                                                [x - e, y, DOOR_HEIGHT]], [0, -r.side, 0])
    for k, b in enumerate(cuts):
        e, top = (PARTITION_OPENING / 2, PARTITION_HEIGHT) if b in partitions else (hw, HEIGHT)
        connect(len(rooms) + k, len(rooms) + k + 1, [[b, -e, 0], [b, e, 0], [b, e, top], [b, -e, top]], [1, 0, 0])
    return plan
