"""Camera walks through the synthetic building (pram.demo.floorplan): the mapping walk and the queries.

Mapping walk: one continuous path. It starts at the corridor's west end and goes east in the south lane,
turning into every north room on the way; at the east end it turns round and comes back west in the
north lane, turning into every south room. In a room it walks from the door to the far side of a loop
round the room's centre (looking into the room), goes once round the loop looking outwards at the walls,
turns round on the spot and walks back out through the door looking at it. In the corridor it looks
along the corridor, swaying from side to side to see the walls. Height, pitch and roll vary smoothly.

The path is drawn densely and then cut into the requested number of images at equal steps of
sqrt(ds^2 + (KAPPA dtheta)^2) (position and heading together), so that turning on the spot also
yields images. Queries: each near a mapping view spread along the walk, moved sideways by 12-30 cm and
turned by 5-15 degrees (never within MIN_QUERY_DISTANCE of a mapping camera), in free space.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import PramError
from .floorplan import FloorPlan, Room

STEP = 0.01  # m of dense path
KAPPA = 0.6  # m of path that a radian of turning counts as
LANE = 0.3  # the lanes' distance from the corridor's axis
TURN_RADIUS = 0.7  # of the turns between a lane and a door
MIN_QUERY_DISTANCE = 0.1  # m from every mapping camera
QUERY_MARGIN = 0.35  # m from walls and furniture


@dataclass(frozen=True)
class View:
    """A camera in the model frame: centre (x, y, z), heading (0: +x, 90: +y), pitch (up positive), roll."""
    centre: tuple[float, float, float]
    yaw_deg: float
    pitch_deg: float
    roll_deg: float


class _Path:
    """The dense path: positions (model xy), headings (radians) and a kind per point (room / corridor)."""

    def __init__(self) -> None:
        self.xy: list[np.ndarray] = []
        self.heading: list[np.ndarray] = []
        self.room: list[np.ndarray] = []

    def add(self, xy: np.ndarray, heading: np.ndarray, in_room: bool) -> None:
        self.xy.append(xy)
        self.heading.append(heading)
        self.room.append(np.full(len(xy), in_room))

    def line(self, p0, p1, heading: float | None = None, in_room: bool = False) -> None:
        p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
        if np.linalg.norm(p1 - p0) < 1e-9:
            return
        n = max(1, int(np.ceil(np.linalg.norm(p1 - p0) / STEP)))
        s = np.arange(n)[:, None] / n
        h = np.arctan2(*(p1 - p0)[::-1]) if heading is None else heading
        self.add(p0 + s * (p1 - p0), np.full(n, h), in_room)

    def arc(self, centre, radius: float, a0: float, a1: float, outward: bool = False, in_room: bool = False) -> None:
        """Counter-clockwise from angle a0 to a1 (radians); heading the tangent, or outward."""
        n = max(1, int(np.ceil(max(radius * (a1 - a0) / STEP, np.degrees(a1 - a0)))))
        a = a0 + (a1 - a0) * np.arange(n) / n
        xy = np.asarray(centre, float) + radius * np.stack([np.cos(a), np.sin(a)], 1)
        self.add(xy, a if outward else a + np.pi / 2, in_room)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.concatenate(self.xy), np.concatenate(self.heading), np.concatenate(self.room)


def _room_visit(path: _Path, room: Room, clockwise_turn: bool) -> None:
    """Door -> far side of the loop -> once round it looking out -> turn on the spot -> back out."""
    lay = room.layout
    cx, cy = lay.loop_centre
    r, yaw = lay.loop_radius, np.radians(room.yaw_deg)
    local = _Path()
    local.line((cx, 0.0), (cx, cy + r), np.pi / 2, True)
    local.arc((cx, cy), r, np.pi / 2, np.pi / 2 + 2 * np.pi, outward=True, in_room=True)
    # turning on the spot: along a 10 cm circle, always looking out of it
    turn = _Path()
    turn.arc((0.0, 0.0), 0.1, 0.0, np.pi, outward=True, in_room=True)
    txy, th, _ = turn.arrays()
    if clockwise_turn:
        txy, th = txy * [1.0, -1.0], -th  # mirrored: clockwise from 0 to -pi
    rot = np.array([[0.0, -1.0], [1.0, 0.0]])  # turn starts looking +y
    local.add(np.array([cx, cy + r - 0.1]) + txy @ rot.T, th + np.pi / 2, True)
    local.line((cx, cy + r - 0.2), (cx, 0.0), -np.pi / 2, True)
    xy, h, _ = local.arrays()
    path.add(room.to_model(xy), h + yaw, True)


def _dense_walk(plan: FloorPlan, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    hw, rho, L = plan.corridor_width / 2, TURN_RADIUS, plan.length
    north = sorted((r for r in plan.rooms if r.side > 0), key=lambda r: r.x0)
    south = sorted((r for r in plan.rooms if r.side < 0), key=lambda r: -r.x0)
    path = _Path()
    cur, ye = np.array([0.9, -LANE]), -LANE
    for room in north:
        xd = room.door_x
        path.line(cur, (xd - rho, ye))
        path.arc((xd - rho, ye + rho), rho, -np.pi / 2, 0.0)
        path.line((xd, ye + rho), (xd, hw))
        _room_visit(path, room, bool(rng.random() < 0.5))
        path.line((xd, hw), (xd, ye + rho))
        path.arc((xd + rho, ye + rho), rho, np.pi, 1.5 * np.pi)
        cur = np.array([xd + rho, ye])
    path.line(cur, (L - 1.1, ye))
    path.arc((L - 1.1, 0.0), LANE, -np.pi / 2, np.pi / 2)
    cur, yw = np.array([L - 1.1, LANE]), LANE
    for room in south:
        xd = room.door_x
        path.line(cur, (xd + rho, yw))
        path.arc((xd + rho, yw - rho), rho, np.pi / 2, np.pi)
        path.line((xd, yw - rho), (xd, -hw))
        _room_visit(path, room, bool(rng.random() < 0.5))
        path.line((xd, -hw), (xd, yw - rho))
        path.arc((xd - rho, yw - rho), rho, 0.0, np.pi / 2)
        cur = np.array([xd - rho, yw])
    path.line(cur, (0.9, yw))
    path.add(np.array([[0.9, yw]]), np.array([np.pi]), False)
    return path.arrays()


def _smooth(x: np.ndarray, n: int) -> np.ndarray:
    """Moving average over n points (the ends padded with their values)."""
    pad = np.concatenate([np.full(n, x[0]), x, np.full(n, x[-1])])
    c = np.cumsum(np.concatenate([[0.0], pad]))
    return ((c[2 * n + 1:] - c[:-2 * n - 1]) / (2 * n + 1))[:len(x)]


def mapping_walk(plan: FloorPlan, num_images: int, seed: int) -> list[View]:
    """num_images views along the walk through every room (deterministic from plan and seed)."""
    if num_images < 2:
        raise PramError(f"a mapping walk needs at least 2 images, not {num_images}")
    rng = np.random.default_rng([seed, 21])
    xy, heading, in_room = _dense_walk(plan, rng)
    hv = np.stack([np.cos(heading), np.sin(heading)], 1)
    ds = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    dth = np.arccos(np.clip((hv[1:] * hv[:-1]).sum(1), -1.0, 1.0))
    s = np.concatenate([[0.0], np.cumsum(np.hypot(ds, KAPPA * dth))])
    room = _smooth(in_room.astype(float), 60)  # ~0.6 m: sway and pitch change gently at doors
    ph = rng.uniform(0, 2 * np.pi, 5)
    sway = (25.0 - 15.0 * room) * np.sin(2 * np.pi * s / 5.3 + ph[0])
    pitch = -8.0 - 10.0 * room + 5.0 * np.sin(2 * np.pi * s / 7.1 + ph[1])
    height = 1.5 + 0.12 * np.sin(2 * np.pi * s / 6.3 + ph[2])
    roll = 2.0 * np.sin(2 * np.pi * s / 4.7 + ph[3])
    yaw = heading + np.radians(sway)
    at = (np.arange(num_images) + 0.5) * s[-1] / num_images
    hx, hy = np.interp(at, s, np.cos(yaw)), np.interp(at, s, np.sin(yaw))
    x, y = np.interp(at, s, xy[:, 0]), np.interp(at, s, xy[:, 1])
    z, p, rl = np.interp(at, s, height), np.interp(at, s, pitch), np.interp(at, s, roll)
    return [View((float(x[i]), float(y[i]), float(z[i])), float(np.degrees(np.arctan2(hy[i], hx[i]))),
                 float(p[i]), float(rl[i])) for i in range(num_images)]


def query_views(plan: FloorPlan, mapping: list[View], num_queries: int, seed: int) -> list[View]:
    """num_queries views off the mapping walk: each near a mapping view (spread evenly along the walk),
    moved sideways and forwards, turned, in free space and never within MIN_QUERY_DISTANCE of a mapping
    camera."""
    rng = np.random.default_rng([seed, 22])
    centres = np.array([m.centre for m in mapping])
    out: list[View] = []
    n = len(mapping)
    for k in range(num_queries):
        i0 = int((k + rng.uniform(0.2, 0.8)) * n / num_queries)
        for attempt in range(400):
            m = mapping[(i0 + attempt // 20) % n]
            yaw = np.radians(m.yaw_deg)
            side = rng.choice([-1.0, 1.0]) * rng.uniform(0.12, 0.3)
            fwd = rng.uniform(-0.15, 0.15)
            c = np.array(m.centre) + side * np.array([-np.sin(yaw), np.cos(yaw), 0.0]) \
                + fwd * np.array([np.cos(yaw), np.sin(yaw), 0.0])
            c[2] += rng.uniform(-0.1, 0.1)
            turn = rng.choice([-1.0, 1.0]) * rng.uniform(5.0, 15.0)
            if not plan.is_free(c[0], c[1], QUERY_MARGIN):
                continue
            if np.linalg.norm(centres - c, axis=1).min() < MIN_QUERY_DISTANCE:
                continue
            out.append(View((float(c[0]), float(c[1]), float(c[2])), m.yaw_deg + float(turn),
                            m.pitch_deg + float(rng.uniform(-5, 5)), float(rng.uniform(-3, 3))))
            break
        else:
            raise PramError(f"no free place for query {k} of the building of seed {plan.seed}")
    return out
