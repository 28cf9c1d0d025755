"""Procedural houses: `generate_house(seed)` builds a house deterministically from its seed (which
also fixes its split). The scene schema, its packing and the seed splits are in `envs.schema`,
re-exported here so that `envs.scene.Scene` and friends keep working; furniture designs (parts in
an object's own frame) live in `envs.furniture`.
"""
from __future__ import annotations

import collections
import dataclasses
from typing import NamedTuple

import numpy as np
import scipy.ndimage

from envs import furniture
from envs.config import GRID_CELL, AgentConfig
from envs.schema import (  # noqa: F401  (the schema's names, re-exported)
    BOX, CYLINDER, SPHERE, CAPSULE, PRIMITIVE_KINDS, COLORS, COLOR_NAMES, MATERIALS, ROOM_TYPES,
    GOAL_CATEGORIES, OBJECT_CATEGORIES, SIZES, STRUCTURE, CEILING_HEIGHT, Primitive, Room,
    SceneObject, Scene, PackedScene, MAX_ROOMS, pack_scene, stack_scenes, SPLIT_SEEDS, split_of,
    house_seeds,
)

# ----------------------------------------------------------------------------------------------
# Procedural houses.
#
# Layout: a rectangular footprint is split recursively into rooms (optionally with a hallway strip
# across it); rooms that share a wall of >= DOOR_EDGE_MIN metres can get a doorway, and doorways
# join the rooms along a random spanning tree of that adjacency (plus a few extra doors). Each
# room's wall lies on its side of the shared line (WALL_T / 2 thick), exterior walls straddle the
# line (WALL_T thick), so every room's free interior is its rect shrunk by WALL_T / 2. Furniture
# is placed by room-type rules, against walls mostly, never over doorway zones, and only where a
# 0.05 m raster of the room shows that its doorways stay connected, through a free region of at
# least MIN_FREE_FRACTION of the room, for an agent of radius AgentConfig.radius. (Room centres
# are not kept free: a double bed or a dining table may stand there.)

WALL_T = 0.1            # m, full wall thickness
DOOR_HEIGHT = 2.1       # m, underside of a doorway's lintel
DOOR_WIDTHS = (0.9, 1.0, 1.1)
DOOR_EDGE_MIN = 1.6     # m of shared wall needed for a doorway
DOOR_ZONE = 0.6         # m kept free on both sides of a doorway
MIN_FREE_FRACTION = 0.3  # of a room's cells reachable from its doorways
TALL = 1.2              # m: furniture taller than this stays out of the way of windows
WINDOW_TOP = 2.0        # m
WINDOW_SILLS = (0.8, 0.9)
GLASS_RGB = (0.70, 0.85, 0.95)
MIN_ROOM_SIDE, MAX_ROOM_SIDE = 2.5, 6.5
HALLWAY_WIDTH = (1.4, 1.8)
_SNAP = 0.05            # room and doorway coordinates sit on this lattice

_WALL_COLORS = ((0.93, 0.92, 0.88), (0.90, 0.86, 0.78), (0.80, 0.82, 0.84), (0.78, 0.86, 0.92),
                (0.82, 0.90, 0.80), (0.95, 0.90, 0.72), (0.93, 0.82, 0.80), (0.72, 0.74, 0.77))
_FLOOR_COLORS = {
    "wood": ((0.55, 0.38, 0.22), (0.68, 0.50, 0.32), (0.40, 0.27, 0.16), (0.78, 0.65, 0.48)),
    "ceramic": ((0.86, 0.86, 0.84), (0.60, 0.60, 0.62), (0.76, 0.71, 0.63), (0.30, 0.30, 0.32)),
    "stone": ((0.62, 0.60, 0.56), (0.45, 0.45, 0.47), (0.80, 0.78, 0.72)),
    "fabric": ((0.55, 0.55, 0.58), (0.45, 0.50, 0.65), (0.70, 0.62, 0.50), (0.60, 0.45, 0.42)),
}
_FLOOR_MATERIALS = {
    "bedroom": ("wood", "fabric"), "living room": ("wood", "fabric", "stone"),
    "kitchen": ("ceramic", "stone", "wood"), "bathroom": ("ceramic", "stone"),
    "office": ("wood", "fabric"), "dining room": ("wood", "stone"), "hallway": ("wood", "ceramic", "stone"),
}
_WALL_MATERIALS = {"bathroom": ("ceramic", "plastic"), "kitchen": ("ceramic", "plastic"),
                   "living room": ("plastic", "plastic", "wood", "stone")}

# Room type -> furniture slots (group, placement, required, reference group). Required slots are
# always tried; optional ones with probability `furniture_density`. Placements: "wall" (back to a
# wall, facing in), "free" (anywhere, axis-aligned), "facing" (wall opposite the reference, facing
# it), "front" (in front of the reference), "beside" (next to the reference on its wall).
_ROOM_RULES: dict[str, tuple[tuple[str, str, bool, str | None], ...]] = {
    "bedroom": (("bed", "wall", True, None), ("nightstand", "beside", False, "bed"),
                ("wardrobe", "wall", False, None), ("plant", "wall", True, None),
                ("chair", "wall", False, None), ("lamp", "wall", False, None)),
    "living room": (("sofa", "wall", True, None), ("tv_group", "facing", True, "sofa"),
                    ("coffee_table", "front", False, "sofa"), ("plant", "wall", True, None),
                    ("chair", "wall", False, None), ("bookshelf", "wall", False, None),
                    ("lamp", "wall", False, None)),
    "kitchen": (("counter", "wall", True, None), ("fridge", "beside", True, "counter"),
                ("sink", "wall", False, None), ("kitchen_group", "free", False, None),
                ("plant", "wall", False, None)),
    "bathroom": (("toilet", "wall", True, None), ("sink", "wall", True, None),
                 ("bathtub", "wall", False, None), ("plant", "wall", False, None)),
    "office": (("desk_group", "wall", True, None), ("plant", "wall", True, None),
               ("bookshelf", "wall", False, None), ("cabinet", "wall", False, None)),
    "dining room": (("dining_group", "free", True, None), ("plant", "wall", True, None),
                    ("cabinet", "wall", False, None)),
    "hallway": (("plant", "wall", True, None), ("shelf", "wall", False, None)),
}
_YAW_JITTER = {"chair": 0.25, "plant": np.pi}  # rad, for standalone pieces
_OPTION_DEFAULTS = {"furniture_density": 0.5, "max_primitives": None}


def _snap(v: float) -> float:
    return round(round(v / _SNAP) * _SNAP, 4)


def _r4(v) -> float:
    return round(float(v), 4)


# Room sides: 0 bottom (y = y0), 1 right (x = x1), 2 top (y = y1), 3 left (x = x0). A side is
# (line, a, b, horizontal) with [a, b] its extent along the line; _INWARD is the normal into the
# room and _SIDE_YAW the yaw of something facing into the room from that side.
_INWARD = ((0.0, 1.0), (-1.0, 0.0), (0.0, -1.0), (1.0, 0.0))
_SIDE_YAW = (np.pi / 2, np.pi, -np.pi / 2, 0.0)


def _side(rect, k: int) -> tuple[float, float, float, bool]:
    x0, y0, x1, y1 = rect
    return ((y0, x0, x1, True), (x1, y0, y1, False), (y1, x0, x1, True), (x0, y0, y1, False))[k]


def _side_on(rect, horizontal: bool, line: float) -> int:
    """The side of rect that lies on the given line."""
    return next(k for k in range(4) if _side(rect, k)[3] == horizontal and abs(_side(rect, k)[0] - line) < 1e-6)


def _to_world(line: float, along: float, depth: float, k: int) -> tuple[float, float]:
    """Point `depth` metres into the room from side k's line at coordinate `along`."""
    nx, ny = _INWARD[k]
    return (along, line + ny * depth) if k in (0, 2) else (line + nx * depth, along)


# -- layout --------------------------------------------------------------------------------------


def _split(rng, rect, k: int, out: list) -> None:
    """Split rect into k rooms by recursive cuts across its longer side."""
    if k == 1:
        out.append(rect)
        return
    x0, y0, x1, y1 = rect
    k1 = k // 2 if rng.random() < 0.5 else k - k // 2
    frac = k1 / k + rng.uniform(-0.07, 0.07)
    if x1 - x0 >= y1 - y0:
        cut = _snap(x0 + frac * (x1 - x0))
        _split(rng, (x0, y0, cut, y1), k1, out)
        _split(rng, (cut, y0, x1, y1), k - k1, out)
    else:
        cut = _snap(y0 + frac * (y1 - y0))
        _split(rng, (x0, y0, x1, cut), k1, out)
        _split(rng, (x0, cut, x1, y1), k - k1, out)


def _layout(rng, n: int) -> tuple[list, int | None]:
    """Room rects tiling a footprint with origin (0, 0), and the hallway's index (or None)."""
    hallway = n >= 4 and rng.random() < 0.6
    n_main = n - hallway
    area = n_main * rng.uniform(11.0, 20.0)
    aspect = rng.uniform(1.0, 1.6)
    w, h = np.sqrt(area * aspect), np.sqrt(area / aspect)
    if not hallway:
        rects: list = []
        _split(rng, (0.0, 0.0, _snap(w), _snap(h)), n, rects)
        return rects, None
    hw = _snap(rng.uniform(*HALLWAY_WIDTH))
    xh = _snap(rng.uniform(0.35, 0.65) * w)
    n_left = int(np.clip(round(n_main * xh / w), 1, n_main - 1))
    hh = _snap(h)
    left, right = [], []
    _split(rng, (0.0, 0.0, xh, hh), n_left, left)
    _split(rng, (round(xh + hw, 4), 0.0, _snap(w + hw), hh), n_main - n_left, right)
    return left + [(xh, 0.0, round(xh + hw, 4), hh)] + right, len(left)


def _layout_ok(rects, hallway: int | None) -> bool:
    for i, (x0, y0, x1, y1) in enumerate(rects):
        if i == hallway:
            continue
        lo, hi = sorted((x1 - x0, y1 - y0))
        if lo < MIN_ROOM_SIDE - 1e-6 or hi > MAX_ROOM_SIDE + 1e-6 or hi / lo > 2.0:
            return False
    return True


def _shared_edges(rects) -> list[tuple[int, int, bool, float, float, float]]:
    """Walls two rooms share: (i, j, horizontal, line, a, b) with i < j, [a, b] the overlap."""
    edges = []
    for i, ri in enumerate(rects):
        for j in range(i + 1, len(rects)):
            rj = rects[j]
            for horizontal in (False, True):
                lo, hi = (1, 3) if horizontal else (0, 2)   # across the line
                a0, a1 = (0, 2) if horizontal else (1, 3)   # along it
                if abs(ri[hi] - rj[lo]) < 1e-6:
                    line = ri[hi]
                elif abs(rj[hi] - ri[lo]) < 1e-6:
                    line = ri[lo]
                else:
                    continue
                a, b = max(ri[a0], rj[a0]), min(ri[a1], rj[a1])
                if b - a > 1e-6:
                    edges.append((i, j, horizontal, line, a, b))
    return edges


# Room types drawn without replacement with these weights (repeats allow a second bedroom etc.).
_TYPE_POOL = ("living room", "bedroom", "bathroom", "kitchen", "office", "dining room", "bedroom", "bathroom",
              "office", "bedroom")
_TYPE_WEIGHTS = np.array([4.0, 4.0, 3.5, 3.0, 1.5, 1.5, 1.5, 1.0, 0.5, 0.5])


def _room_types(rng, rects, hallway: int | None) -> list[str]:
    """Types per rect: bathrooms take the smallest rooms, the living room the largest."""
    main = [i for i in range(len(rects)) if i != hallway]
    weights = _TYPE_WEIGHTS * [len(main) > 2 or t != "dining room" for t in _TYPE_POOL]  # no 2-room dining
    pick = rng.choice(len(_TYPE_POOL), len(main), replace=False, p=weights / weights.sum())
    kinds = [_TYPE_POOL[i] for i in pick]
    area = {i: (rects[i][2] - rects[i][0]) * (rects[i][3] - rects[i][1]) for i in main}
    by_area = sorted(main, key=lambda i: area[i])
    types: dict[int, str] = {}
    while "bathroom" in kinds:
        kinds.remove("bathroom")
        types[next(i for i in by_area if i not in types)] = "bathroom"
    if "living room" in kinds:
        kinds.remove("living room")
        types[next(i for i in reversed(by_area) if i not in types)] = "living room"
    rest = [i for i in main if i not in types]
    for i, t in zip(rest, rng.permutation(kinds)):
        types[i] = str(t)
    if hallway is not None:
        types[hallway] = "hallway"
    return [types[i] for i in range(len(rects))]


def _doors(rng, rects, types, edges) -> list[tuple[int, int, bool, float, float, float]] | None:
    """Doorways (i, j, horizontal, line, centre, width) joining all rooms, or None if impossible."""
    usable = [e for e in edges if e[5] - e[4] >= DOOR_EDGE_MIN]
    start = next((types.index(t) for t in ("hallway", "living room") if t in types), 0)
    seen, tree = {start}, []
    while len(seen) < len(rects):
        frontier = [e for e in usable if (e[0] in seen) != (e[1] in seen)]
        if not frontier:
            return None
        weight = np.array([1.0 + 4.0 * ("hallway" in (types[e[0]], types[e[1]])) for e in frontier])
        e = frontier[rng.choice(len(frontier), p=weight / weight.sum())]
        tree.append(e)
        seen |= {e[0], e[1]}
    extra = [e for e in usable if e not in tree and "bathroom" not in (types[e[0]], types[e[1]])
             and rng.random() < 0.25]
    doors = []
    for i, j, horizontal, line, a, b in tree + extra:
        w = float(rng.choice([d for d in DOOR_WIDTHS if d <= b - a - 0.7]))
        c = _snap(rng.uniform(a + 0.35 + w / 2, b - 0.35 - w / 2))
        doors.append((i, j, horizontal, line, c, w))
    return doors


def _exterior_spans(rects, edges, r: int, k: int) -> list[tuple[float, float]]:
    """Parts of room r's side k that no other room shares (exterior wall), as (a, b)."""
    line, a, b, horizontal = _side(rects[r], k)
    shared = sorted((e[4], e[5]) for e in edges if r in e[:2] and e[2] == horizontal and abs(e[3] - line) < 1e-6)
    spans, cur = [], a
    for s, e in shared:
        if s - cur > 1e-6:
            spans.append((cur, s))
        cur = max(cur, e)
    if b - cur > 1e-6:
        spans.append((cur, b))
    return spans


def _windows(rng, rects, types, edges) -> list[tuple[int, int, float, float, float]]:
    """Windows (room, side, a, b, sill) on exterior walls, at most two per room."""
    out = []
    for r in range(len(rects)):
        if types[r] == "hallway":
            continue
        spans = [(k, s, e) for k in range(4) for s, e in _exterior_spans(rects, edges, r, k) if e - s >= 1.8]
        rng.shuffle(spans)
        for n, (k, s, e) in enumerate(spans[:2]):
            if rng.random() > (0.85 if n == 0 else 0.3):
                continue
            w = round(np.floor(rng.uniform(0.8, min(1.6, e - s - 1.0)) / _SNAP + 1e-9) * _SNAP, 4)
            c = _snap(rng.uniform(s + 0.5 + w / 2, e - 0.5 - w / 2))
            out.append((r, k, round(c - w / 2, 4), round(c + w / 2, 4), float(rng.choice(WINDOW_SILLS))))
    return out


# -- walls ---------------------------------------------------------------------------------------


def _wall_box(k: int, line: float, a: float, b: float, z0: float, z1: float, exterior: bool,
              room: Room) -> Primitive:
    """The box of room side k between a and b (along the line) and heights z0..z1."""
    nx, ny = _INWARD[k]
    # An interior half wall reaches 1 mm past the shared line so that its neighbour's half overlaps
    # it: no crack between the two halves for a ray or a raster to slip through.
    half_t = WALL_T / 2 if exterior else WALL_T / 4 + 0.0005
    off = 0.0 if exterior else WALL_T / 4 - 0.0005
    mid, half = (a + b) / 2, (b - a) / 2
    if k in (0, 2):
        pos, size = (mid, line + ny * off, (z0 + z1) / 2), (half, half_t, (z1 - z0) / 2)
    else:
        pos, size = (line + nx * off, mid, (z0 + z1) / 2), (half_t, half, (z1 - z0) / 2)
    return Primitive("box", tuple(_r4(v) for v in pos), 0.0, tuple(_r4(v) for v in size),
                     room.wall_color, room.wall_material)


def _walls(rooms, edges, doors, windows, height: float) -> list[Primitive]:
    """Wall, lintel, sill and window-head boxes of every room (see the layout note above)."""
    rects = [room.rect for room in rooms]
    prims = []
    for r, room in enumerate(rooms):
        for k in range(4):
            line, a, b, horizontal = _side(room.rect, k)
            exterior = _exterior_spans(rects, edges, r, k)
            gaps = [(d[4] - d[5] / 2, d[4] + d[5] / 2) for d in doors
                    if r in d[:2] and d[2] == horizontal and abs(d[3] - line) < 1e-6]
            wins = [w for w in windows if w[0] == r and w[1] == k]
            gaps += [(w[2], w[3]) for w in wins]
            cuts = sorted({a, b} | {v for g in gaps for v in g} | {v for s in exterior for v in s})
            runs: list[list] = []
            for p, q in zip(cuts[:-1], cuts[1:]):
                m = (p + q) / 2
                if q - p < 1e-6 or any(s < m < e for s, e in gaps):
                    continue
                ext = any(s < m < e for s, e in exterior)
                if runs and abs(runs[-1][1] - p) < 1e-6 and runs[-1][2] == ext:
                    runs[-1][1] = q
                else:
                    runs.append([p, q, ext])
            prims += [_wall_box(k, line, p, q, 0.0, height, ext, room) for p, q, ext in runs]
            for _, _, s, e, sill in wins:
                prims.append(_wall_box(k, line, s, e, 0.0, sill, True, room))
                prims.append(_wall_box(k, line, s, e, WINDOW_TOP, height, True, room))
    for i, j, horizontal, line, c, w in doors:
        k = _side_on(rooms[i].rect, horizontal, line)
        prims.append(_wall_box(k, line, c - w / 2, c + w / 2, DOOR_HEIGHT, height, True, rooms[i]))
    return prims


# -- furniture -----------------------------------------------------------------------------------


def primitive_bounds(p: Primitive) -> tuple[np.ndarray, np.ndarray]:
    """World axis-aligned bounds (lo (3,), hi (3,)) of one primitive, in metres."""
    r = p.size[0]
    if p.kind == "box":
        c, s = abs(np.cos(p.yaw)), abs(np.sin(p.yaw))
        ext = np.array([c * p.size[0] + s * p.size[1], s * p.size[0] + c * p.size[1], p.size[2]])
    elif p.kind == "cylinder":
        ext = np.array([r, r, p.size[1]])
    elif p.kind == "sphere":
        ext = np.array([r, r, r])
    else:
        ext = np.array([r, r, p.size[1] + r])
    pos = np.array(p.pos, np.float64)
    return pos - ext, pos + ext


class _Member(NamedTuple):
    """One object of a furniture group, posed in the group frame (+x = the group's front)."""

    name: str                    # key of furniture.BUILDERS
    design: furniture.Design
    attrs: tuple[str, str, str]  # colour, material, size
    x: float
    y: float
    yaw: float
    z: float                     # base height (> 0: stands on another member)


class _Anchor(NamedTuple):
    """Where a placed group went: its wall side (or None), coordinate along that wall, world pose
    and group-frame extents (lo_x, hi_x, lo_y, hi_y)."""

    side: int | None
    along: float
    x: float
    y: float
    yaw: float
    ext: tuple[float, float, float, float]


@dataclasses.dataclass
class _RoomPlan:
    """Mutable bookkeeping while one room is furnished (generator internals only)."""

    room: Room
    keepout: list          # yawed rects (cx, cy, hx, hy, yaw) nothing may cover
    window_zone: list      # rects tall furniture may not cover
    footprints: list       # placed floor footprints
    grid_x: np.ndarray     # (H, W) cell-centre coordinates
    grid_y: np.ndarray
    occupied: np.ndarray   # (H, W) bool
    probes: list           # (iy, ix) cells that must stay connected
    anchors: dict          # group name -> _Anchor
    members: list          # (member, world x, world y, world yaw)


def _draw_attributes(rng, category: str, used: dict) -> tuple[str, str, str]:
    """(colour, material, size) from the category's palette, unlike earlier instances in the house."""
    palette = furniture.PALETTES[category]
    for _ in range(12):
        material, colors = palette[rng.integers(len(palette))]
        color = str(colors[rng.integers(len(colors))])
        if (color, material) not in used.setdefault(category, set()):
            break
    used[category].add((color, material))
    return color, material, SIZES[rng.integers(len(SIZES))]


def _design(rng, name: str, attrs, **kw) -> furniture.Design:
    color, material, size = attrs
    builder = furniture.BUILDERS[name]
    return builder(rng, furniture.SIZE_SCALE[size], COLORS[color], material, **kw)


def _member(rng, name: str, used: dict) -> _Member:
    """A freshly drawn instance of builder `name` at the group origin."""
    attrs = _draw_attributes(rng, furniture.CATEGORY_OF[name], used)
    return _Member(name, _design(rng, name, attrs), attrs, 0.0, 0.0, 0.0, 0.0)


def _seating(rng, table: _Member, used: dict, ends: bool) -> list[_Member]:
    """Chairs around a table (long along y), facing it, in two colours alternating."""
    first = _draw_attributes(rng, "chair", used)
    second = _draw_attributes(rng, "chair", used)[:2] + first[2:]   # one size for the set
    chair_hx = _design(rng, "chair", first).hx
    hx, hy = table.design.hx, table.design.hy
    per_side = 1 if 2 * hy < 1.3 else 2 if 2 * hy < 1.9 else 3
    poses = [(sx * (hx + 0.05 + chair_hx), -hy + 2 * hy * (k + 0.5) / per_side, np.pi if sx > 0 else 0.0)
             for sx in (-1, 1) for k in range(per_side)]
    if ends:
        poses += [(0.0, sy * (hy + 0.05 + chair_hx), -sy * np.pi / 2) for sy in (-1, 1)]
    sets = (first, second)
    return [_Member("chair", _design(rng, "chair", sets[n % 2]), sets[n % 2], x, y, yaw, 0.0)
            for n, (x, y, yaw) in enumerate(poses)]


def _group(rng, name: str, used: dict) -> list[_Member]:
    """The objects of one furniture slot (a group name of _ROOM_RULES or a builder name)."""
    if name == "tv_group":
        stand = _member(rng, "tv_stand", used)
        attrs = _draw_attributes(rng, "tv_monitor", used)
        s = furniture.SIZE_SCALE[attrs[2]]
        width = min(float(rng.uniform(0.9, 1.3)), (2 * stand.design.hy - 0.1) / s)
        tv = furniture.screen(rng, s, COLORS[attrs[0]], attrs[1], width=width, height=0.6)
        return [stand, _Member("tv", tv, attrs, 0.0, 0.0, 0.0, stand.design.height)]
    if name == "desk_group":
        desk = _member(rng, "desk", used)
        screen = _member(rng, "monitor", used)
        screen = screen._replace(x=-desk.design.hx + screen.design.hx + 0.05, z=desk.design.height)
        chair = _member(rng, "chair", used)
        chair = chair._replace(x=desk.design.hx + 0.06 + chair.design.hx, yaw=np.pi)
        return [desk, screen, chair]
    if name in ("dining_group", "kitchen_group"):
        table = _member(rng, "dining_table" if name == "dining_group" else "kitchen_table", used)
        return [table] + _seating(rng, table, used, ends=name == "dining_group" and rng.random() < 0.5)
    return [_member(rng, name, used)]


def _footprint(m: _Member, ax: float, ay: float, ayaw: float) -> tuple[float, float, float, float, float]:
    """World footprint (cx, cy, hx, hy, yaw) of a member of a group anchored at (ax, ay, ayaw)."""
    c, s = np.cos(ayaw), np.sin(ayaw)
    return (ax + c * m.x - s * m.y, ay + s * m.x + c * m.y, m.design.hx, m.design.hy, ayaw + m.yaw)


def _extents(members: list[_Member]) -> tuple[float, float, float, float]:
    """Group-frame bounds (lo_x, hi_x, lo_y, hi_y) of the members' floor footprints."""
    lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
    for m in members:
        c, s = abs(np.cos(m.yaw)), abs(np.sin(m.yaw))
        e = np.array([c * m.design.hx + s * m.design.hy, s * m.design.hx + c * m.design.hy])
        lo, hi = np.minimum(lo, np.array([m.x, m.y]) - e), np.maximum(hi, np.array([m.x, m.y]) + e)
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])


def _corners(r) -> np.ndarray:
    cx, cy, hx, hy, yaw = r
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
    return np.array([cx, cy]) + local @ np.array([[c, s], [-s, c]])


def _overlap(a, b, margin: float) -> bool:
    """Separating-axis test of two yawed rectangles, each grown by margin / 2."""
    a = (a[0], a[1], a[2] + margin / 2, a[3] + margin / 2, a[4])
    b = (b[0], b[1], b[2] + margin / 2, b[3] + margin / 2, b[4])
    ca, cb = _corners(a), _corners(b)
    for yaw in (a[4], b[4]):
        for axis in (np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])):
            pa, pb = ca @ axis, cb @ axis
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def _side_zone(room: Room, k: int, a: float, b: float, depth: float) -> tuple:
    """Axis-aligned rect covering side k between a and b, from its line `depth` metres in."""
    line = _side(room.rect, k)[0]
    cx, cy = _to_world(line, (a + b) / 2, depth / 2, k)
    ha, hd = (b - a) / 2, depth / 2
    return (cx, cy, ha, hd, 0.0) if k in (0, 2) else (cx, cy, hd, ha, 0.0)


def _room_plan(room: Room, doors, windows) -> _RoomPlan:
    x0, y0, x1, y1 = room.rect
    mine = [(_side_on(room.rect, horizontal, line), c, w)
            for i, j, horizontal, line, c, w in doors if room.room_id in (i, j)]
    keepout = [_side_zone(room, k, c - w / 2 - 0.1, c + w / 2 + 0.1, WALL_T / 2 + DOOR_ZONE) for k, c, w in mine]
    window_zone = [_side_zone(room, k, s - 0.05, e + 0.05, WALL_T / 2 + 0.45)
                   for r, k, s, e, _ in windows if r == room.room_id]
    cell = GRID_CELL
    gx = x0 + (np.arange(int(round((x1 - x0) / cell))) + 0.5) * cell
    gy = y0 + (np.arange(int(round((y1 - y0) / cell))) + 0.5) * cell
    grid_y, grid_x = np.meshgrid(gy, gx, indexing="ij")
    half = WALL_T / 2
    band = [grid_y < y0 + half, grid_x > x1 - half, grid_y > y1 - half, grid_x < x0 + half]
    occupied = np.zeros(grid_x.shape, bool)
    for k in range(4):
        along = grid_x if k in (0, 2) else grid_y
        opening = np.zeros_like(occupied)
        for kk, c, w in mine:
            if kk == k:
                opening |= (along > c - w / 2) & (along < c + w / 2)
        occupied |= band[k] & ~opening
    points = [_to_world(_side(room.rect, k)[0], c, half + 0.3, k) for k, c, w in mine]
    probes = [(min(int((py - y0) / cell), len(gy) - 1), min(int((px - x0) / cell), len(gx) - 1)) for px, py in points]
    return _RoomPlan(room, keepout, window_zone, [], grid_x, grid_y, occupied, probes, {}, [])


def _raster(plan: _RoomPlan, r) -> np.ndarray:
    cx, cy, hx, hy, yaw = r
    dx, dy = plan.grid_x - cx, plan.grid_y - cy
    c, s = np.cos(yaw), np.sin(yaw)
    return (np.abs(c * dx + s * dy) <= hx) & (np.abs(-s * dx + c * dy) <= hy)


def _navigable(plan: _RoomPlan, occupied: np.ndarray) -> bool:
    """True when the doorway probe cells are clear for the agent and in one component that covers
    at least MIN_FREE_FRACTION of the room."""
    clear = scipy.ndimage.distance_transform_edt(~occupied) * GRID_CELL > AgentConfig.radius + 0.04
    labels, _ = scipy.ndimage.label(clear)
    first = labels[plan.probes[0]]
    return bool(first > 0 and all(labels[p] == first for p in plan.probes)
                and (labels == first).sum() >= MIN_FREE_FRACTION * labels.size)


def _inside(plan: _RoomPlan, r) -> bool:
    x0, y0, x1, y1 = plan.room.rect
    m = WALL_T / 2 + 0.01
    c = _corners(r)
    return bool((c[:, 0] >= x0 + m).all() and (c[:, 0] <= x1 - m).all()
                and (c[:, 1] >= y0 + m).all() and (c[:, 1] <= y1 - m).all())


def _candidates(rng, plan: _RoomPlan, placement: str, ref: str | None, ext, jitter: float, tries: int):
    """Anchor poses (side, along, x, y, yaw) to try for a group with extents `ext`."""
    lo_x, hi_x, lo_y, hi_y = ext
    half_along = max(abs(lo_y), abs(hi_y)) + 0.02
    anchor = plan.anchors.get(ref)
    if anchor is None and placement in ("facing", "front", "beside"):
        placement = "wall"
    x0, y0, x1, y1 = plan.room.rect
    if placement == "front":
        for gap in (0.35, 0.45, 0.55):
            d = anchor.ext[1] + gap - lo_x
            yield None, 0.0, anchor.x + d * np.cos(anchor.yaw), anchor.y + d * np.sin(anchor.yaw), anchor.yaw
        return
    for n in range(tries):
        if placement == "free":
            r = max(abs(lo_x), hi_x, half_along)
            if x1 - x0 <= 2 * r + WALL_T or y1 - y0 <= 2 * r + WALL_T:
                return
            yield (None, 0.0, rng.uniform(x0 + r, x1 - r), rng.uniform(y0 + r, y1 - r),
                   float(rng.integers(4)) * np.pi / 2)
            continue
        k = int(rng.integers(4))
        if placement == "facing" and n < tries // 2:
            k = (anchor.side + 2) % 4
        elif placement == "beside" and n < tries // 2:
            k = anchor.side
        line, a, b, _ = _side(plan.room.rect, k)
        lo, hi = a + WALL_T / 2 + half_along, b - WALL_T / 2 - half_along
        if lo > hi:
            continue
        along = rng.uniform(lo, hi)
        if placement == "facing" and n < 3:
            along = float(np.clip(anchor.along, lo, hi))
        elif placement == "beside" and n < tries // 2:
            ref_half = max(abs(anchor.ext[2]), abs(anchor.ext[3]))
            along = anchor.along + (1 if n % 2 else -1) * (ref_half + 0.05 + half_along)
        gap = 0.02 + (0.1 if jitter else 0.0)
        x, y = _to_world(line, along, WALL_T / 2 + gap - lo_x, k)
        yield k, along, x, y, _SIDE_YAW[k] + (float(rng.uniform(-jitter, jitter)) if jitter else 0.0)


def _place(rng, plan: _RoomPlan, members: list[_Member], placement: str, ref: str | None,
           name: str, tries: int) -> bool:
    """Put a group into the room at the first candidate pose that passes every check."""
    floor = [m for m in members if m.z == 0.0]
    ext = _extents(floor)
    jitter = _YAW_JITTER.get(name, 0.0) if len(members) == 1 else 0.0
    for side, along, ax, ay, ayaw in _candidates(rng, plan, placement, ref, ext, jitter, tries):
        rects = [_footprint(m, ax, ay, ayaw) for m in floor]
        tall = [m.design.height > TALL for m in floor]
        if not all(_inside(plan, r) for r in rects):
            continue
        if any(_overlap(r, q, 0.03) for r in rects for q in plan.footprints + plan.keepout):
            continue
        if any(t and _overlap(r, q, 0.0) for r, t in zip(rects, tall) for q in plan.window_zone):
            continue
        occupied = plan.occupied.copy()
        for r in rects:
            occupied |= _raster(plan, r)
        if not _navigable(plan, occupied):
            continue
        plan.occupied = occupied
        plan.footprints += rects
        plan.anchors[name] = _Anchor(side, along, ax, ay, ayaw, ext)
        plan.members += [(m,) + _footprint(m, ax, ay, ayaw)[:2] + (ayaw + m.yaw,) for m in members]
        return True
    return False


def _scene_object(oid: int, room_id: int, category: str, attrs, design: furniture.Design,
                  x: float, y: float, z: float, yaw: float) -> SceneObject:
    """Pose a design's parts in the world; bbox is the exact bounds of the resulting primitives."""
    yaw = round(float(np.arctan2(np.sin(yaw), np.cos(yaw))), 6)
    c, s = np.cos(yaw), np.sin(yaw)
    prims = tuple(
        Primitive(p.kind, (_r4(x + c * p.pos[0] - s * p.pos[1]), _r4(y + s * p.pos[0] + c * p.pos[1]),
                           _r4(z + p.pos[2])),
                  yaw + p.yaw if p.kind == "box" else 0.0, tuple(_r4(v) for v in p.size),
                  tuple(_r4(v) for v in p.color), p.material, oid)
        for p in design.parts)
    bounds = [primitive_bounds(p) for p in prims]
    lo, hi = np.min([b[0] for b in bounds], 0), np.max([b[1] for b in bounds], 0)
    return SceneObject(oid, category, attrs[0], attrs[1], attrs[2], (_r4(x), _r4(y), _r4(z)), yaw,
                       (tuple(float(v) for v in lo), tuple(float(v) for v in hi)), room_id, prims)


def _window_object(oid: int, room: Room, k: int, a: float, b: float, sill: float) -> SceneObject:
    """The glass pane filling a window opening (a SceneObject so that text can mention it)."""
    line = _side(room.rect, k)[0]
    x, y = _to_world(line, (a + b) / 2, 0.0, k)
    w = b - a
    size = "small" if w < 1.0 else "medium" if w < 1.3 else "large"
    pane = furniture.Part("box", (0.0, 0.0, (WINDOW_TOP - sill) / 2), 0.0, (0.01, w / 2, (WINDOW_TOP - sill) / 2),
                          GLASS_RGB, "glass")
    design = furniture.Design((pane,), 0.01, w / 2, WINDOW_TOP)
    return _scene_object(oid, room.room_id, "window", ("blue", "glass", size), design, x, y, sill, _SIDE_YAW[k])


def _furnish(rng, plan: _RoomPlan, density: float, used: dict) -> None:
    for name, placement, required, ref in _ROOM_RULES[plan.room.room_type]:
        # A required slot gets fresh draws (other sizes, widths) when one does not fit.
        for _ in range(3 if required else 1 if rng.random() < density else 0):
            if _place(rng, plan, _group(rng, name, used), placement, ref, name, 40 if required else 25):
                break


def _check_options(num_rooms, options: dict) -> dict:
    unknown = sorted(set(options) - set(_OPTION_DEFAULTS))
    if unknown:
        raise TypeError(f"generate_house: unknown option(s) {unknown}; known: {sorted(_OPTION_DEFAULTS)}")
    opts = _OPTION_DEFAULTS | options
    if num_rooms is not None and (not isinstance(num_rooms, (int, np.integer)) or isinstance(num_rooms, bool)
                                  or not 2 <= num_rooms <= 8):
        raise ValueError(f"generate_house: num_rooms = {num_rooms!r} must be an integer in [2, 8]")
    d = opts["furniture_density"]
    if isinstance(d, bool) or not isinstance(d, (int, float)) or not 0.0 <= d <= 1.0:
        raise ValueError(f"generate_house: furniture_density = {d!r} must be a number in [0, 1]")
    m = opts["max_primitives"]
    if m is not None and (isinstance(m, bool) or not isinstance(m, (int, np.integer)) or m < 1):
        raise ValueError(f"generate_house: max_primitives = {m!r} must be a positive integer or None")
    return opts


def generate_house(seed: int, *, split: str | None = None, num_rooms: int | None = None, **options) -> Scene:
    """A procedural house, a pure function of `seed` (see the layout note above).

    split: if given, must be the split whose SPLIT_SEEDS range holds the seed. num_rooms: 2..8
    (default drawn from 3..6). options: furniture_density in [0, 1] (default 0.5; chance of each
    optional furniture slot), max_primitives (raise ValueError if the house has more).
    Primitives at the default density (median, 10th-90th percentile over seeds 0-39): 2 rooms 56
    (42-65; 42 (31-48) with furniture_density=0, the small house for fast tests), 3 rooms 90 (74-109), 4 rooms 123 (97-143), 5 rooms 143 (112-162), 6 rooms 184
    (158-211), 8 rooms 244 (221-267); default room count 134 (89-184, max 217 over seeds 0-99).
    About 5 objects per room, windows included. furniture_density=0 keeps only required pieces.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise ValueError(f"generate_house: seed = {seed!r} must be an integer")
    seed = int(seed)
    home = split_of(seed)
    if split is not None and split != home:
        raise ValueError(f"generate_house: seed {seed} belongs to split {home!r}, not {split!r}")
    opts = _check_options(num_rooms, options)
    rng = np.random.default_rng(seed)
    n = int(num_rooms) if num_rooms is not None else int(rng.integers(3, 7))
    for _ in range(200):
        rects, hallway = _layout(rng, n)
        if not _layout_ok(rects, hallway):
            continue
        types = _room_types(rng, rects, hallway)
        edges = _shared_edges(rects)
        doors = _doors(rng, rects, types, edges)
        if doors is not None:
            break
    else:
        raise RuntimeError(f"generate_house: no valid {n}-room layout for seed {seed}")
    rooms = []
    for i, (rect, kind) in enumerate(zip(rects, types)):
        floor = str(rng.choice(_FLOOR_MATERIALS[kind]))
        floor_colors = _FLOOR_COLORS[floor]
        rooms.append(Room(i, kind, tuple(float(v) for v in rect), floor_colors[rng.integers(len(floor_colors))], floor,
                          _WALL_COLORS[rng.integers(len(_WALL_COLORS))],
                          str(rng.choice(_WALL_MATERIALS.get(kind, ("plastic",))))))
    windows = _windows(rng, rects, types, edges)
    structure = _walls(rooms, edges, doors, windows, CEILING_HEIGHT)

    used: dict = {}
    plans = [_room_plan(room, doors, windows) for room in rooms]
    for plan in plans:
        _furnish(rng, plan, float(opts["furniture_density"]), used)
    counts = collections.Counter(furniture.CATEGORY_OF[m.name] for p in plans for m, *_ in p.members)
    if n >= 3 and max(counts.values(), default=0) < 2:
        # Every house of 3+ rooms gets two instances of one category (they differ: see
        # _draw_attributes), so that instance goals need their attributes.
        for r in rng.permutation(len(plans)):
            if _place(rng, plans[r], _group(rng, "plant", used), "wall", None, "plant", 60):
                break

    objects = [_window_object(i, rooms[r], k, a, b, sill) for i, (r, k, a, b, sill) in enumerate(windows)]
    for plan in plans:
        for m, x, y, yaw in plan.members:
            objects.append(_scene_object(len(objects), plan.room.room_id, furniture.CATEGORY_OF[m.name], m.attrs,
                                         m.design, x, y, m.z, yaw))
    scene = Scene(seed=seed, split=home, rooms=tuple(rooms), structure=tuple(structure), objects=tuple(objects),
                  ceiling_height=CEILING_HEIGHT)
    cap = opts["max_primitives"]
    if cap is not None and len(scene.primitives) > cap:
        raise ValueError(f"generate_house: seed {seed} has {len(scene.primitives)} primitives, "
                         f"more than max_primitives={cap}")
    return scene
