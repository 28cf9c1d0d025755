"""Scene specification: rooms, primitives and object instances of a house, and their packing.

A `Scene` is plain Python data (JSON round-trip exact). Everything the renderer draws and MJX
collides with is a `Primitive`: a box (yawed), a vertical cylinder, a sphere or a vertical capsule,
in MuJoCo's size conventions. Floor and ceiling are the planes z = 0 and z = `ceiling_height`;
the floor takes the colour and material of the room whose rectangle contains the hit point.

`pack_scene` turns a Scene into fixed-shape arrays (`PackedScene`) padded to a primitive budget so
that one compiled program serves every house; `stack_scenes` stacks several for batched worlds.
A house's seed fixes its split (`SPLIT_SEEDS`, `split_of`, `house_seeds`), so train, val and
test houses never coincide. The procedural generator is `envs.scene.generate_house`.
"""
from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

import flax.struct
import numpy as np

from envs import furniture

# Primitive kinds: the integer codes are shared by the renderer, MJCF writer and packers.
BOX, CYLINDER, SPHERE, CAPSULE = 0, 1, 2, 3
PRIMITIVE_KINDS = ("box", "cylinder", "sphere", "capsule")

# Named colours (sRGB in [0, 1]); attribute text uses these names.
COLORS: dict[str, tuple[float, float, float]] = {
    "white": (0.92, 0.92, 0.90),
    "black": (0.08, 0.08, 0.09),
    "gray": (0.50, 0.50, 0.52),
    "red": (0.78, 0.12, 0.12),
    "green": (0.16, 0.58, 0.22),
    "blue": (0.15, 0.30, 0.80),
    "yellow": (0.93, 0.82, 0.18),
    "orange": (0.95, 0.50, 0.10),
    "purple": (0.50, 0.20, 0.62),
    "pink": (0.95, 0.55, 0.70),
    "brown": (0.45, 0.28, 0.14),
    "beige": (0.85, 0.76, 0.58),
    "teal": (0.10, 0.55, 0.55),
    "navy": (0.08, 0.12, 0.38),
}
COLOR_NAMES = tuple(COLORS)

# Materials; the renderer gives each its own procedural texture (index = material id).
MATERIALS = ("wood", "metal", "fabric", "leather", "plastic", "ceramic", "glass", "stone")

# Room types the generator knows.
ROOM_TYPES = ("bedroom", "living room", "kitchen", "bathroom", "office", "dining room", "hallway")

# The six goal categories of PSL/ZSON (REFERENCE.md); the generator places more categories.
GOAL_CATEGORIES = ("chair", "bed", "plant", "toilet", "tv_monitor", "sofa")

SIZES = tuple(furniture.SIZE_SCALE)  # size names of furniture designs
OBJECT_CATEGORIES = tuple(sorted(set(furniture.CATEGORY_OF.values()) | {"window"}))
STRUCTURE = -1  # object_id of walls and other non-object primitives
CEILING_HEIGHT = 2.6  # m


@dataclasses.dataclass(frozen=True)
class Primitive:
    """One analytic shape. Units: metres, radians.

    kind: one of PRIMITIVE_KINDS. pos: centre (x, y, z). yaw: rotation about +z (boxes only matter).
    size: MuJoCo sizes padded to 3: box (hx, hy, hz) half-extents; cylinder (radius, half_height, 0);
    sphere (radius, 0, 0); capsule (radius, half_height of the straight part, 0). Cylinders and
    capsules are vertical. color: sRGB (3,) in [0, 1]. material: a name in MATERIALS.
    object_id: index into Scene.objects, or STRUCTURE for walls, doors frames and the like.
    """

    kind: str
    pos: tuple[float, float, float]
    yaw: float
    size: tuple[float, float, float]
    color: tuple[float, float, float]
    material: str
    object_id: int = STRUCTURE


@dataclasses.dataclass(frozen=True)
class Room:
    """An axis-aligned room. rect = (x0, y0, x1, y1) in metres, x0 < x1, y0 < y1."""

    room_id: int
    room_type: str
    rect: tuple[float, float, float, float]
    floor_color: tuple[float, float, float]
    floor_material: str
    wall_color: tuple[float, float, float]
    wall_material: str


@dataclasses.dataclass(frozen=True)
class SceneObject:
    """An object instance. position: footprint centre (x, y, z of its base); bbox: (2, 3) world
    axis-aligned bounds [[xmin, ymin, zmin], [xmax, ymax, zmax]]; size: 'small'|'medium'|'large'."""

    object_id: int
    category: str
    color: str
    material: str
    size: str
    position: tuple[float, float, float]
    yaw: float
    bbox: tuple[tuple[float, float, float], tuple[float, float, float]]
    room_id: int
    primitives: tuple[Primitive, ...]


@dataclasses.dataclass(frozen=True)
class Scene:
    """A whole house. `structure` holds walls (and window frames); objects hold their own
    primitives. `primitives` lists structure first, then objects in order."""

    seed: int
    split: str
    rooms: tuple[Room, ...]
    structure: tuple[Primitive, ...]
    objects: tuple[SceneObject, ...]
    ceiling_height: float = CEILING_HEIGHT

    @property
    def primitives(self) -> tuple[Primitive, ...]:
        return self.structure + tuple(p for o in self.objects for p in o.primitives)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1) of the union of room rectangles."""
        r = np.array([room.rect for room in self.rooms])
        return float(r[:, 0].min()), float(r[:, 1].min()), float(r[:, 2].max()), float(r[:, 3].max())

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "Scene":
        """Inverse of `to_json`. Raises ValueError naming the missing or bad field."""
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise ValueError(f"scene JSON is not valid JSON: {e}") from None
        return _scene_from_dict(d)


# What from_json accepts per field: "int", "num", "str", "list", n (n numbers) or (2, 3) (a 2x3 matrix).
_FIELD_KINDS: dict[type, dict[str, Any]] = {
    Primitive: {"kind": "str", "pos": 3, "yaw": "num", "size": 3, "color": 3, "material": "str", "object_id": "int"},
    Room: {"room_id": "int", "room_type": "str", "rect": 4, "floor_color": 3, "floor_material": "str",
           "wall_color": 3, "wall_material": "str"},
    SceneObject: {"object_id": "int", "category": "str", "color": "str", "material": "str", "size": "str",
                  "position": 3, "yaw": "num", "bbox": (2, 3), "room_id": "int", "primitives": "list"},
    Scene: {"seed": "int", "split": "str", "rooms": "list", "structure": "list", "objects": "list",
            "ceiling_height": "num"},
}


def _choices(klass: type, name: str) -> tuple | None:
    """The names a string field may take (None: any)."""
    if name in ("material", "floor_material", "wall_material"):
        return MATERIALS
    return {(Primitive, "kind"): PRIMITIVE_KINDS, (Room, "room_type"): ROOM_TYPES,
            (SceneObject, "category"): OBJECT_CATEGORIES, (SceneObject, "color"): COLOR_NAMES,
            (SceneObject, "size"): SIZES, (Scene, "split"): tuple(SPLIT_SEEDS)}.get((klass, name))


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _field(klass: type, name: str, v: Any, where: str) -> Any:
    """Check one JSON value against _FIELD_KINDS and return it with lists made tuples."""
    kind = _FIELD_KINDS[klass][name]
    bad = f"scene JSON: {where}.{name} = {v!r}"
    if kind == "int":
        if not isinstance(v, int) or isinstance(v, bool):
            raise ValueError(f"{bad} must be an integer")
    elif kind == "num":
        if not _is_num(v):
            raise ValueError(f"{bad} must be a finite number")
    elif kind == "str":
        if not isinstance(v, str):
            raise ValueError(f"{bad} must be a string")
        allowed = _choices(klass, name)
        if allowed is not None and v not in allowed:
            raise ValueError(f"{bad} is not one of {allowed}")
    elif kind == "list":
        if not isinstance(v, list):
            raise ValueError(f"{bad} must be a list")
        return v
    else:
        rows, cols = (1, kind) if isinstance(kind, int) else kind
        m = [v] if rows == 1 else v
        if (not isinstance(m, list) or len(m) != rows
                or not all(isinstance(r, list) and len(r) == cols and all(map(_is_num, r)) for r in m)):
            want = f"{cols} finite numbers" if rows == 1 else f"{rows} lists of {cols} finite numbers"
            raise ValueError(f"{bad} must be {want}")
        return tuple(tuple(r) for r in v) if rows > 1 else tuple(v)
    return v


def _build(klass, d: Any, where: str, **override):
    if not isinstance(d, dict):
        raise ValueError(f"scene JSON: {where} must be an object, got {type(d).__name__}")
    names = {f.name for f in dataclasses.fields(klass)}
    extra = sorted(set(d) - names)
    if extra:
        raise ValueError(f"scene JSON: {where} has unknown field(s) {extra}")
    kwargs = {}
    for f in dataclasses.fields(klass):
        if f.name not in d:
            if f.default is dataclasses.MISSING:
                raise ValueError(f"scene JSON: {where} is missing field '{f.name}'")
            continue
        value = _field(klass, f.name, d[f.name], where)
        kwargs[f.name] = override.get(f.name, value)
    return klass(**kwargs)


def _primitives(items: list, owner: int, where: str) -> tuple[Primitive, ...]:
    prims = tuple(_build(Primitive, p, f"{where}[{i}]") for i, p in enumerate(items))
    for i, p in enumerate(prims):
        if p.object_id != owner:
            raise ValueError(f"scene JSON: {where}[{i}].object_id = {p.object_id}, expected {owner}")
    return prims


def _scene_from_dict(d: Any) -> Scene:
    if not isinstance(d, dict):
        raise ValueError("scene JSON: top level must be an object")
    for key in ("rooms", "structure", "objects"):
        if key not in d:
            raise ValueError(f"scene JSON: scene is missing field '{key}'")
        _field(Scene, key, d[key], "scene")
    rooms = tuple(_build(Room, r, f"rooms[{i}]") for i, r in enumerate(d["rooms"]))
    for i, r in enumerate(rooms):
        if r.room_id != i:
            raise ValueError(f"scene JSON: rooms[{i}].room_id = {r.room_id}, expected {i}")
        if not (r.rect[0] < r.rect[2] and r.rect[1] < r.rect[3]):
            raise ValueError(f"scene JSON: rooms[{i}].rect = {r.rect} must have x0 < x1 and y0 < y1")
    structure = _primitives(d["structure"], STRUCTURE, "structure")
    objects = []
    for i, o in enumerate(d["objects"]):
        where = f"objects[{i}]"
        items = o.get("primitives", []) if isinstance(o, dict) else []
        obj = _build(SceneObject, o, where, primitives=_primitives(
            _field(SceneObject, "primitives", items, where), i, f"{where}.primitives"))
        if obj.object_id != i:
            raise ValueError(f"scene JSON: {where}.object_id = {obj.object_id}, expected {i}")
        if not 0 <= obj.room_id < len(rooms):
            raise ValueError(f"scene JSON: {where}.room_id = {obj.room_id} names no room")
        objects.append(obj)
    return _build(Scene, d, "scene", rooms=rooms, structure=structure, objects=tuple(objects))


# ----------------------------------------------------------------------------------------------
# Packed arrays for the renderer and batched worlds.




@flax.struct.dataclass
class PackedScene:
    """Fixed-shape arrays of one scene (or, stacked, of S scenes with a leading axis).

    P = primitive budget, R = room budget. Padding primitives have kind -1; padding rooms have an
    empty rect. Shapes for one scene:
      kind (P,) int32; pos (P, 3); yaw (P,); size (P, 3); color (P, 3); material (P,) int32;
      object_id (P,) int32; room_rect (R, 4); floor_color (R, 3); floor_material (R,) int32;
      ceiling_height (); num_primitives () int32.
    """

    kind: Any
    pos: Any
    yaw: Any
    size: Any
    color: Any
    material: Any
    object_id: Any
    room_rect: Any
    floor_color: Any
    floor_material: Any
    ceiling_height: Any
    num_primitives: Any


MAX_ROOMS = 8


def _check_values(scene: Scene, pos, yaw, size, color, room_rect) -> None:
    """ValueError naming the primitive (or room) of `scene` whose packed value makes no physical sense."""
    finite = np.isfinite
    for name, values, ok, want in (
            ("pos", pos, finite, "finite"), ("yaw", yaw[:, None], finite, "finite"),
            ("size", size, lambda x: finite(x) & (x >= 0), "finite and >= 0 (m)"),
            ("color", color, lambda x: (x >= 0) & (x <= 1), "in [0, 1] (sRGB)")):
        bad = np.flatnonzero(~np.all(ok(values), axis=-1))
        if len(bad):
            raise ValueError(f"scene {scene.seed}: primitive {bad[0]}'s {name} = {values[bad[0]].tolist()}: "
                             f"must be {want}")
    bad = np.flatnonzero(~np.all(finite(room_rect[:len(scene.rooms)]), axis=-1))
    if len(bad):
        raise ValueError(f"scene {scene.seed}: room {bad[0]}'s rect = {room_rect[bad[0]].tolist()}: must be finite")
    if not (math.isfinite(scene.ceiling_height) and scene.ceiling_height > 0):
        raise ValueError(f"scene {scene.seed}: ceiling_height = {scene.ceiling_height!r}: must be finite and > 0 (m)")


def pack_scene(scene: Scene, max_primitives: int | None = None, max_rooms: int = MAX_ROOMS) -> PackedScene:
    """Pack `scene` into numpy arrays padded to `max_primitives` (default: exactly its count)."""
    prims = scene.primitives
    n = len(prims)
    p = n if max_primitives is None else max_primitives
    if n > p:
        raise ValueError(f"scene {scene.seed} has {n} primitives, more than max_primitives={p}")
    if len(scene.rooms) > max_rooms:
        raise ValueError(f"scene {scene.seed} has {len(scene.rooms)} rooms, more than max_rooms={max_rooms}")
    kind = np.full((p,), -1, np.int32)
    pos = np.zeros((p, 3), np.float32)
    yaw = np.zeros((p,), np.float32)
    size = np.zeros((p, 3), np.float32)
    color = np.zeros((p, 3), np.float32)
    material = np.zeros((p,), np.int32)
    object_id = np.full((p,), STRUCTURE, np.int32)
    for i, q in enumerate(prims):
        kind[i] = PRIMITIVE_KINDS.index(q.kind)
        pos[i], yaw[i], size[i], color[i] = q.pos, q.yaw, q.size, q.color
        material[i] = MATERIALS.index(q.material)
        object_id[i] = q.object_id
    room_rect = np.zeros((max_rooms, 4), np.float32)
    floor_color = np.zeros((max_rooms, 3), np.float32)
    floor_material = np.zeros((max_rooms,), np.int32)
    for i, r in enumerate(scene.rooms):
        room_rect[i], floor_color[i] = r.rect, r.floor_color
        floor_material[i] = MATERIALS.index(r.floor_material)
    _check_values(scene, pos, yaw, size, color, room_rect)
    return PackedScene(
        kind=kind, pos=pos, yaw=yaw, size=size, color=color, material=material, object_id=object_id,
        room_rect=room_rect, floor_color=floor_color, floor_material=floor_material,
        ceiling_height=np.float32(scene.ceiling_height), num_primitives=np.int32(n),
    )


def stack_scenes(scenes: list[Scene], max_primitives: int | None = None) -> PackedScene:
    """Pack several scenes to a common budget and stack them: every field gains a leading (S,)."""
    budget = max_primitives or max(len(s.primitives) for s in scenes)
    packed = [pack_scene(s, budget) for s in scenes]
    return PackedScene(**{
        f.name: np.stack([getattr(q, f.name) for q in packed]) for f in dataclasses.fields(PackedScene)
    })


# ----------------------------------------------------------------------------------------------
# Seeds and splits.

# Disjoint seed ranges: a house's split is a function of its seed alone.
SPLIT_SEEDS: dict[str, range] = {
    "train": range(0, 1_000_000),
    "val": range(1_000_000, 1_100_000),
    "test": range(1_100_000, 1_200_000),
}


def split_of(seed: int) -> str:
    """The split whose seed range holds `seed`; ValueError naming the seed if none does."""
    for name, seeds in SPLIT_SEEDS.items():
        if seed in seeds:
            return name
    raise ValueError(f"house seed {seed!r} is outside every split range {SPLIT_SEEDS}")


def house_seeds(split: str, n: int, offset: int = 0) -> list[int]:
    """The seeds of houses offset .. offset+n-1 of `split`."""
    if split not in SPLIT_SEEDS:
        raise ValueError(f"unknown split {split!r}, expected one of {tuple(SPLIT_SEEDS)}")
    seeds = SPLIT_SEEDS[split]
    if n < 0 or offset < 0 or offset + n > len(seeds):
        raise ValueError(f"house_seeds({split!r}, n={n}, offset={offset}): split holds {len(seeds)} seeds")
    return list(seeds[offset:offset + n])
