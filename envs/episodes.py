"""Evaluation datasets on disk (training's ImageNav goal pools are `envs.goal_pools`).

`generate_dataset` writes habitat-style episodes for held-out houses (`python -m
envs.episodes --task objectnav --split val ...`); `load_episodes` reads and validates them,
`dataset_scenes` returns their houses, and `build_eval_episodes` turns them into device arrays
(`EvalEpisodes`: starts, goal cameras, distance fields for `eval_distance` inside jit).
Departures from habitat, kept everywhere:
  * frame: our world is z-up, so positions are [x, y, z] with z the height above the floor (0 for
    agent and viewpoint positions) and rotations are quaternions [x, y, z, w] about +z
    (`yaw_quaternion`); habitat is y-up.
  * scene_id is the house seed (int): `envs.scene.generate_house(scene_id)` rebuilds the house;
    the CLI also writes `scenes/{seed}.json` beside the dataset.
  * view_points are plain [x, y, 0] positions: free cells of the house's main floor component on a
    `VIEWPOINT_SPACING` lattice whose centre is within `VIEWPOINT_RADIUS` (1 m) of the object's
    footprint rectangle (distance from its edge, `geodesic.object_footprint` with all primitives),
    from which the object is seen (`visible_fraction` > 0: a camera at the agent's camera height
    aimed at the object shows at least one of its pixels; the renderer's ray caster decides
    occlusion). A 0.1 m lattice keeps every point of the region within 0.071 m of a viewpoint,
    inside the 0.1 m success radius.
  * InstanceNav is one file for both goal kinds: every episode has the image-goal camera
    (`goal_camera`: position, yaw, pitch, hfov_deg; rendered at eval time) and the text goal
    (`attribute_data`); instances whose description fits another same-category instance of the
    house are left out of the dataset.
  * ObjectNav and InstanceNav store each goal list once, in a top-level `goals_by_category`
    ("{seed}_{category}": every instance of the category) or `goals_by_instance`
    ("{seed}_{object_id}"), as habitat's ObjectNav files do; `load_episodes` puts it back in each
    episode's `goals`. goal_object_id is the object's index in `Scene.objects` (int).
  * info.geodesic_distance is to the nearest viewpoint (ObjectNav, InstanceNav) or to the goal
    position (ImageNav), on the occupancy grid (`envs.geodesic`), and is always finite.
"""
from __future__ import annotations

import argparse
import collections
import dataclasses
import functools
import gzip
import json
import math
import os
import zlib
from typing import Any

import flax.struct
import jax.numpy as jnp
import numpy as np
import tqdm

from envs import geodesic, render
from envs.cli import cli
from envs.config import GOAL_VIEW_HFOV_DEG, GRID_CELL, AgentConfig, TaskConfig
from envs.files import replacing
from envs.geodesic import Grid
from envs.goal_pools import goal_candidates, main_component
from envs.scene import GOAL_CATEGORIES, OBJECT_CATEGORIES, Scene, SceneObject, generate_house, house_seeds, stack_scenes

TASKS = ("imagenav", "objectnav", "instancenav")
DATASET_VERSION = 1
VIEWPOINT_RADIUS = 1.0    # m from the object's footprint edge
VIEWPOINT_SPACING = 0.1   # m between viewpoints (a multiple of the grid cell)
NEIGHBOUR_RADIUS = 1.5    # m: objects this close count as "next to" an instance
UNCOLOURED = ("window",)  # categories a description names without their colour
VISIBILITY_VIEW = dict(height=16, width=16, hfov_deg=60.0)  # the camera that checks what a point sees
MIN_GOAL_IMAGE_FRACTION = 0.02  # of VISIBILITY_VIEW pixels the goal object fills seen from a goal camera
# InstanceNav goal cameras: height and distance (m) uniform in these ranges; hfov (deg) one of
# these values (the renderer compiles once per hfov, so a few values keep eval cheap).
GOAL_CAMERA = dict(hfov_deg=(60.0, 70.0, 80.0, 90.0, 100.0), height=(0.4, 1.6), distance=(1.0, 2.5))
FRAME_NOTE = ("z-up world frame: positions [x, y, z] in metres, z above the floor; rotations are "
              "quaternions [x, y, z, w] about +z; yaw from +x towards +y, pitch > 0 looks up")


# ----------------------------------------------------------------------------------------------
# Geometry shared by the evaluation datasets.


def yaw_quaternion(yaw: float) -> list[float]:
    """Quaternion [x, y, z, w] of a rotation by `yaw` about +z."""
    return [0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]


def quaternion_yaw(q) -> float:
    """Inverse of `yaw_quaternion` (ignores any tilt)."""
    return 2.0 * math.atan2(q[2], q[3])


def visible_fraction(scene: Scene, eyes: np.ndarray, obj: SceneObject, batch: int = 128) -> np.ndarray:
    """How much of a view shows `obj`: (N,) fraction of pixels whose visible primitive is one of
    obj's, for cameras at eyes (N, 3) aimed at the centre of obj's bbox, with VISIBILITY_VIEW
    (renderer `envs.render.render_depth_batch`, so occlusion is the renderer's exact 3-D first
    hit). Cameras are cast `batch` at a time (the last batch padded) and the scene is packed to
    a multiple of 64 primitives, so houses share a few compiled programs."""
    eyes = np.asarray(eyes, np.float32).reshape(-1, 3)
    if len(eyes) == 0:
        return np.zeros(0, np.float32)
    centre = np.mean(np.array(obj.bbox, np.float64), axis=0)
    delta = centre - eyes
    yaw = np.arctan2(delta[:, 1], delta[:, 0]).astype(np.float32)
    pitch = np.arctan2(delta[:, 2], np.linalg.norm(delta[:, :2], axis=-1)).astype(np.float32)
    budget = 64 * int(np.ceil(len(scene.primitives) / 64))
    packed = stack_scenes([scene], budget)
    mine = np.flatnonzero(np.asarray(packed.object_id[0]) == obj.object_id)
    n = len(eyes)
    pad = (-n) % batch
    eyes, yaw, pitch = (np.concatenate([a, np.repeat(a[:1], pad, 0)]) for a in (eyes, yaw, pitch))
    out = []
    for i in range(0, len(eyes), batch):
        _, ids = render.render_depth_batch(packed, np.zeros(batch, np.int32), eyes[i:i + batch], yaw[i:i + batch],
                                           pitch[i:i + batch], return_ids=True, **VISIBILITY_VIEW)
        out.append(np.isin(np.asarray(ids), mine).mean(axis=(1, 2)))
    return np.concatenate(out)[:n].astype(np.float32)


def view_points(scene: Scene, grid: Grid, floor: np.ndarray, obj: SceneObject,
                camera_height: float = AgentConfig.camera_height) -> np.ndarray:
    """Viewpoints of an object (V, 2) world xy: see the module docstring."""
    stride = max(1, int(round(VIEWPOINT_SPACING / grid.cell)))
    lattice = np.zeros_like(floor)
    lattice[::stride, ::stride] = True
    cells = np.argwhere(floor & lattice)
    xy = geodesic.cell_to_world(grid, cells).astype(np.float64)
    near = geodesic.rect_distance(xy, geodesic.object_footprint(obj)[None])[:, 0] <= VIEWPOINT_RADIUS
    xy = xy[near]
    eyes = np.concatenate([xy, np.full((len(xy), 1), camera_height)], -1)
    return xy[visible_fraction(scene, eyes, obj) > 0].astype(np.float32)


# ----------------------------------------------------------------------------------------------
# Instance descriptions (InstanceNav text goal).


def category_text(category: str) -> str:
    return category.replace("_", " ")


def neighbours(scene: Scene, obj: SceneObject, radius: float = NEIGHBOUR_RADIUS) -> list[SceneObject]:
    """Other objects of obj's room within `radius` m of it, nearest first (what is across a wall
    is not "next to" it). Distance between footprints = the smaller of corner-to-rectangle
    distances either way (exact for disjoint rectangles)."""
    me = geodesic.object_footprint(obj)
    found = []
    for other in scene.objects:
        if other.object_id == obj.object_id or other.room_id != obj.room_id:
            continue
        them = geodesic.object_footprint(other)
        d = min(geodesic.rect_distance(_rect_corners(them), me[None]).min(),
                geodesic.rect_distance(_rect_corners(me), them[None]).min())
        if d <= radius:
            found.append((d, other.object_id, other))
    return [o for _, _, o in sorted(found, key=lambda t: (t[0], t[1]))]


def _rect_corners(box: np.ndarray) -> np.ndarray:
    cx, cy, hx, hy, yaw = box
    c, s = math.cos(yaw), math.sin(yaw)
    uv = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy], [0.0, 0.0]])
    return np.stack([cx + c * uv[:, 0] - s * uv[:, 1], cy + s * uv[:, 0] + c * uv[:, 1]], -1)


def _room_type(scene: Scene, obj: SceneObject) -> str:
    for room in scene.rooms:
        if room.room_id == obj.room_id:
            return room.room_type
    raise ValueError(f"scene {scene.seed}: object {obj.object_id} has room_id {obj.room_id}, not a room of the scene")


def _article(word: str) -> str:
    return "an" if word[0] in "aeiou" else "a"


def _plural(noun: str) -> str:
    return noun + ("es" if noun.endswith(("s", "sh", "ch", "x")) else "s")


def _neighbour_key(obj: SceneObject) -> tuple[str | None, str]:
    """(colour, category) a description names a neighbour by; windows go without a colour."""
    return (None if obj.category in UNCOLOURED else obj.color), obj.category


def describe(scene: Scene, obj: SceneObject, max_neighbours: int = 2) -> dict:
    """Text goal of an instance: intrinsic ("a large beige leather sofa") and extrinsic ("next to
    a green plant and two white lamps in the living room") attributes, plus the facts they state.
    The extrinsic part names obj's `max_neighbours` nearest neighbours (`neighbours`) and room."""
    if not 0 <= max_neighbours <= 4:
        raise ValueError(f"describe: max_neighbours = {max_neighbours} must be in [0, 4]")
    near = neighbours(scene, obj)[:max_neighbours]
    counts = collections.Counter(_neighbour_key(o) for o in near)
    named = []
    for (color, category), k in counts.items():
        words = ([color] if color else []) + [category_text(category)]
        phrase = " ".join(words[:-1] + [words[-1] if k == 1 else _plural(words[-1])])
        named.append(f"{_article(phrase)} {phrase}" if k == 1 else f"{('two', 'three', 'four')[k - 2]} {phrase}")
    room = _room_type(scene, obj)
    extrinsic = (f"next to {' and '.join(named)} in the {room}" if named else f"in the {room}")
    return {
        "intrinsic_attributes": f"{_article(obj.size)} {obj.size} {obj.color} {obj.material} {category_text(obj.category)}",
        "extrinsic_attributes": extrinsic,
        "facts": {"category": obj.category, "color": obj.color, "material": obj.material, "size": obj.size,
                  "room": room, "neighbours": [list(_neighbour_key(o)) for o in near]},
    }


def fits(scene: Scene, facts: dict, obj: SceneObject) -> bool:
    """True when everything a description states holds for `obj` (the neighbours it names are
    among obj's neighbours within NEIGHBOUR_RADIUS, with multiplicity)."""
    if (obj.category, obj.color, obj.material, obj.size, _room_type(scene, obj)) != (
            facts["category"], facts["color"], facts["material"], facts["size"], facts["room"]):
        return False
    have = collections.Counter(_neighbour_key(o) for o in neighbours(scene, obj))
    want = collections.Counter(tuple(n) for n in facts["neighbours"])
    return all(have[k] >= v for k, v in want.items())


# ----------------------------------------------------------------------------------------------
# Evaluation dataset generation.


@dataclasses.dataclass
class _House:
    """What episode generation needs of one house."""

    scene: Scene
    grid: Grid
    graph: Any
    floor: np.ndarray    # main-component free cells (H, W)
    cells: np.ndarray    # their (iy, ix), (N, 2)


def _house(scene: Scene, agent: AgentConfig) -> _House:
    grid = geodesic.occupancy_grid(scene, inflate=agent.radius + agent.clearance, agent_height=agent.height)
    graph = geodesic.grid_graph(np.asarray(grid.free), grid.cell)
    floor = main_component(grid, graph)
    return _House(scene, grid, graph, floor, np.argwhere(floor))


def _start(house: _House, field: np.ndarray, rng: np.random.Generator, task: TaskConfig):
    """A random main-floor start with a goal geodesic in [min, max]: (xy, yaw, geodesic) or None."""
    d = field[house.cells[:, 0], house.cells[:, 1]]
    ok = np.flatnonzero((d >= task.min_geodesic) & (d <= task.max_geodesic))
    if len(ok) == 0:
        return None
    i = ok[rng.integers(len(ok))]
    return geodesic.cell_to_world(house.grid, house.cells[i]), float(rng.uniform(-math.pi, math.pi)), float(d[i])


def _round_robin(house: _House, fields: list[np.ndarray], n: int, rng: np.random.Generator, task: TaskConfig):
    """Up to n (goal index, start) pairs cycling over the goals' fields (balanced goals), at most
    20 * n tries; a goal with no start in range is skipped that turn."""
    out = []
    for i in range(20 * n if fields else 0):
        if len(out) == n:
            break
        start = _start(house, fields[i % len(fields)], rng, task)
        if start is not None:
            out.append((i % len(fields), start))
    return out


def _xyz(xy, z: float = 0.0) -> list[float]:
    return [round(float(xy[0]), 4), round(float(xy[1]), 4), round(float(z), 4)]


def _episode(house: _House, start, **fields) -> dict:
    xy, yaw, dist = start
    return {"scene_id": house.scene.seed, "start_position": _xyz(xy), "start_rotation": yaw_quaternion(yaw),
            **fields, "info": {"geodesic_distance": round(dist, 4)}}


def _object_goal(obj: SceneObject, points: np.ndarray) -> dict:
    return {"object_id": obj.object_id, "object_category": obj.category, "position": _xyz(obj.position[:2], obj.position[2]),
            "bbox": [list(map(float, b)) for b in obj.bbox], "view_points": [_xyz(p) for p in points]}


def _imagenav_house(house: _House, n: int, rng: np.random.Generator, task: TaskConfig, agent: AgentConfig):
    goals = goal_candidates(house.floor, house.grid.cell)
    out = []
    for _ in range(20 * n):
        if len(out) == n:
            break
        g = goals[rng.integers(len(goals))]
        field = geodesic.distance_field(house.grid, g, goals_are_cells=True, graph=house.graph)
        start = _start(house, field, rng, task)
        if start is None:
            continue
        yaw = float(rng.uniform(-math.pi, math.pi))
        xy = geodesic.cell_to_world(house.grid, g)
        out.append(_episode(house, start, goals=[{
            "position": _xyz(xy), "rotation": yaw_quaternion(yaw), "yaw": yaw, "pitch": 0.0,
            "camera_height": agent.camera_height, "hfov_deg": GOAL_VIEW_HFOV_DEG}]))
    return out, {}


def _objectnav_house(house: _House, n: int, rng: np.random.Generator, task: TaskConfig, agent: AgentConfig,
                     categories: tuple[str, ...] = GOAL_CATEGORIES):
    scene = house.scene
    by_cat, fields = {}, {}
    for cat in categories:
        goals = []
        for obj in scene.objects:
            if obj.category == cat:
                pts = view_points(scene, house.grid, house.floor, obj, agent.camera_height)
                if len(pts):
                    goals.append((obj, pts))
        if goals:
            key = f"{scene.seed}_{cat}"
            by_cat[key] = [_object_goal(o, p) for o, p in goals]
            fields[cat] = geodesic.distance_field(house.grid, np.concatenate([p for _, p in goals]), graph=house.graph)
    cats = sorted(fields)
    out = [_episode(house, start, object_category=cats[k])
           for k, start in _round_robin(house, [fields[c] for c in cats], n, rng, task)]
    return out, by_cat


def goal_camera(house: _House, obj: SceneObject, rng: np.random.Generator, tries: int = 32) -> dict | None:
    """A goal-image camera unlike the agent's, framing `obj`: hfov, height and distance drawn
    independently from GOAL_CAMERA, placed on a main-floor cell around the object, yaw and pitch
    aimed at the centre of the object's bbox. Kept when the object fills at least MIN_GOAL_IMAGE_FRACTION of
    the visibility view from there (that view is narrower than any goal camera's, same axis).
    `tries` candidates are checked in one batch; the first that passes wins; None if none does."""
    centre = np.mean(np.array(obj.bbox, np.float64), axis=0)
    hfov = rng.choice(GOAL_CAMERA["hfov_deg"], tries)
    height = rng.uniform(*GOAL_CAMERA["height"], tries)
    dist = rng.uniform(*GOAL_CAMERA["distance"], tries)
    ang = rng.uniform(-math.pi, math.pi, tries)
    xy = centre[:2] + dist[:, None] * np.stack([np.cos(ang), np.sin(ang)], -1)
    ij = geodesic.world_to_cell_np(house.grid, xy)
    h, w = house.grid.shape
    ok = (ij[:, 0] >= 0) & (ij[:, 0] < h) & (ij[:, 1] >= 0) & (ij[:, 1] < w)
    ok[ok] = house.floor[ij[ok, 0], ij[ok, 1]]
    if not ok.any():
        return None
    eyes = np.concatenate([xy, height[:, None]], -1)[ok]
    seen = visible_fraction(house.scene, eyes, obj) >= MIN_GOAL_IMAGE_FRACTION
    if not seen.any():
        return None
    i = np.flatnonzero(ok)[np.argmax(seen)]
    return {"position": _xyz(xy[i], height[i]), "yaw": math.atan2(centre[1] - xy[i, 1], centre[0] - xy[i, 0]),
            "pitch": math.atan2(centre[2] - height[i], dist[i]), "hfov_deg": float(hfov[i])}


def _instancenav_house(house: _House, n: int, rng: np.random.Generator, task: TaskConfig, agent: AgentConfig):
    scene = house.scene
    targets = []
    for obj in scene.objects:
        if obj.category not in GOAL_CATEGORIES:
            continue
        text = describe(scene, obj)
        if sum(fits(scene, text["facts"], o) for o in scene.objects) != 1:
            continue
        pts = view_points(scene, house.grid, house.floor, obj, agent.camera_height)
        camera = goal_camera(house, obj, rng) if len(pts) else None
        if camera is not None:
            field = geodesic.distance_field(house.grid, pts, graph=house.graph)
            targets.append((obj, pts, camera, text, field))
    out = []
    for k, start in _round_robin(house, [t[4] for t in targets], n, rng, task):
        obj, _, camera, text, _ = targets[k]
        out.append(_episode(
            house, start, goal_object_id=obj.object_id, object_category=obj.category, goal_camera=camera,
            attribute_data={key: text[key] for key in ("intrinsic_attributes", "extrinsic_attributes")}))
    return out, {f"{scene.seed}_{obj.object_id}": [_object_goal(obj, pts)] for obj, pts, *_ in targets}


# Goals stored once per dataset, not per episode: task -> (top-level key, episode field naming the entry).
SHARED_GOALS = {"objectnav": ("goals_by_category", "object_category"),
                "instancenav": ("goals_by_instance", "goal_object_id")}
_GENERATORS = {"imagenav": _imagenav_house, "objectnav": _objectnav_house, "instancenav": _instancenav_house}
# ObjectNav categories outside the GVS prompt list (Supp. Table IV's "unseen" ones); windows, which
# every room has in its walls, are left out.
UNSEEN_CATEGORIES = tuple(c for c in OBJECT_CATEGORIES if c not in GOAL_CATEGORIES and c != "window")


def generate_dataset(task_name: str, scenes: list[Scene], num_episodes: int, seed: int = 0,
                     task: TaskConfig = TaskConfig(), agent: AgentConfig = AgentConfig(), progress: bool = False,
                     categories: tuple[str, ...] | None = None) -> dict:
    """Episodes of `task_name` spread evenly over `scenes` (house h gets num_episodes // S, the
    first num_episodes % S one more); starts have a geodesic in [task.min_geodesic,
    task.max_geodesic] to the goal. Deterministic in (seed, house seeds). A house that cannot
    supply its share (no reachable goal in range) gives fewer episodes; returns the dataset dict.
    categories: ObjectNav's goal categories (default GOAL_CATEGORIES; any of OBJECT_CATEGORIES,
    e.g. `UNSEEN_CATEGORIES` for the paper's Supp. Table IV).
    """
    if task_name not in TASKS:
        raise ValueError(f"task = {task_name!r}: expected one of {TASKS}")
    if not scenes:
        raise ValueError("generate_dataset: no scenes")
    generator = _GENERATORS[task_name]
    if categories is not None:
        bad = [c for c in categories if c not in OBJECT_CATEGORIES]
        if task_name != "objectnav" or bad or not categories:
            raise ValueError(f"categories {list(categories)}: ObjectNav only, each one of {OBJECT_CATEGORIES}"
                             + (f" ({bad} are not)" if bad else ""))
        generator = functools.partial(_objectnav_house, categories=tuple(categories))
    episodes, shared = [], {}
    for h, scene in enumerate(tqdm.tqdm(scenes, desc=f"{task_name} houses", disable=not progress)):
        share = num_episodes // len(scenes) + (h < num_episodes % len(scenes))
        rng = np.random.default_rng([seed, scene.seed])
        eps, goals = generator(_house(scene, agent), share, rng, task, agent)
        episodes += eps
        shared.update(goals)
    out = {"version": DATASET_VERSION, "task": task_name, "split": scenes[0].split, "frame": FRAME_NOTE,
           "episodes": [{"episode_id": str(i), **ep} for i, ep in enumerate(episodes)]}
    if task_name in SHARED_GOALS:
        out[SHARED_GOALS[task_name][0]] = shared
    return out


def write_dataset(path: str, dataset: dict) -> None:
    """Write a dataset dict as gzip-compressed JSON (creating parent folders), replacing `path`
    whole (`envs.files.replacing`)."""
    with replacing(path, "wb") as raw, gzip.open(raw, "wt", encoding="utf-8") as f:
        json.dump(dataset, f, allow_nan=False)


# ----------------------------------------------------------------------------------------------
# Loading and validation.


def _fail(path: str, ep_id, msg: str):
    raise ValueError(f"{path}: episode {ep_id}: {msg}")


def _vec(path, ep_id, name, v, n):
    if not (isinstance(v, list) and len(v) == n and all(isinstance(x, (int, float)) and math.isfinite(x) for x in v)):
        _fail(path, ep_id, f"'{name}' must be a list of {n} finite numbers, got {v!r}")


def _check_view_goal(path, ep_id, goals, name):
    if not isinstance(goals, list) or not goals:
        _fail(path, ep_id, f"'{name}' must be a non-empty list of goals")
    for j, g in enumerate(goals):
        if not isinstance(g, dict):
            _fail(path, ep_id, f"{name}[{j}] must be an object")
        if "view_points" in g:
            vps = g["view_points"]
            if not isinstance(vps, list) or not vps:
                _fail(path, ep_id, f"{name}[{j}] has no view_points (unreachable goal)")
            for k, vp in enumerate(vps):
                _vec(path, ep_id, f"{name}[{j}].view_points[{k}]", vp, 3)
        _vec(path, ep_id, f"{name}[{j}].position", g.get("position"), 3)


def _check_episode(path: str, task: str, ep: Any, shared: dict) -> dict:
    if not isinstance(ep, dict):
        _fail(path, "?", f"entry must be an object, got {type(ep).__name__}")
    ep_id = ep.get("episode_id", "?")
    required = ["episode_id", "scene_id", "start_position", "start_rotation", "info"]
    required += {"imagenav": ["goals"], "objectnav": ["object_category"],
                 "instancenav": ["goal_object_id", "object_category", "goal_camera", "attribute_data"]}[task]
    for key in required:
        if key not in ep:
            _fail(path, ep_id, f"missing field '{key}'")
    if not isinstance(ep["episode_id"], str):
        _fail(path, ep_id, "'episode_id' must be a string")
    if not isinstance(ep["scene_id"], int):
        _fail(path, ep_id, f"'scene_id' must be the house seed (int), got {ep['scene_id']!r}")
    _vec(path, ep_id, "start_position", ep["start_position"], 3)
    _vec(path, ep_id, "start_rotation", ep["start_rotation"], 4)
    if abs(np.linalg.norm(ep["start_rotation"]) - 1.0) > 1e-3:
        _fail(path, ep_id, "'start_rotation' is not a unit quaternion")
    dist = ep["info"].get("geodesic_distance") if isinstance(ep["info"], dict) else None
    if not isinstance(dist, (int, float)) or not math.isfinite(dist) or dist < 0:
        _fail(path, ep_id, f"info.geodesic_distance = {dist!r}: the goal is unreachable or the value is missing")
    allowed = OBJECT_CATEGORIES if task == "objectnav" else GOAL_CATEGORIES
    if task in ("objectnav", "instancenav") and ep["object_category"] not in allowed:
        _fail(path, ep_id, f"object_category {ep['object_category']!r} is not one of {allowed}")
    if task in SHARED_GOALS:
        table, field = SHARED_GOALS[task]
        key = f"{ep['scene_id']}_{ep[field]}"
        if key not in shared:
            _fail(path, ep_id, f"{table} has no entry '{key}'")
        ep = {**ep, "goals": shared[key]}
    _check_view_goal(path, ep_id, ep["goals"], "goals")
    if task == "imagenav":
        for j, g in enumerate(ep["goals"]):
            for key in ("yaw", "pitch", "hfov_deg", "camera_height"):
                if not isinstance(g.get(key), (int, float)) or not math.isfinite(g[key]):
                    _fail(path, ep_id, f"goals[{j}].{key} must be a finite number")
    if task == "instancenav":
        cam = ep["goal_camera"]
        if not isinstance(cam, dict):
            _fail(path, ep_id, "'goal_camera' must be an object")
        _vec(path, ep_id, "goal_camera.position", cam.get("position"), 3)
        for key in ("yaw", "pitch", "hfov_deg"):
            if not isinstance(cam.get(key), (int, float)) or not math.isfinite(cam[key]):
                _fail(path, ep_id, f"goal_camera.{key} must be a finite number")
        attrs = ep["attribute_data"]
        for key in ("intrinsic_attributes", "extrinsic_attributes"):
            if not isinstance(attrs, dict) or not isinstance(attrs.get(key), str) or not attrs[key]:
                _fail(path, ep_id, f"attribute_data.{key} must be a non-empty string")
        if len(ep["goals"]) != 1 or ep["goals"][0].get("object_id") != ep["goal_object_id"]:
            _fail(path, ep_id, "goals must hold exactly the goal_object_id instance")
    return ep


def load_episodes(path: str) -> list[dict]:
    """Read a dataset written by `write_dataset` and validate every episode.

    Returns the episodes as dicts, each with its `goals` (ObjectNav and InstanceNav files store
    them once, in goals_by_category / goals_by_instance, keyed "{scene_id}_{category or
    object_id}"). Raises ValueError naming the file and episode id for a missing field, a
    malformed entry, a duplicate id or an unreachable goal (no viewpoints, non-finite geodesic).
    """
    try:
        with gzip.open(path, "rt", encoding="utf-8") as f:
            data = json.load(f)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such episode dataset (write one with `python -m envs.episodes`)") from None
    except EOFError:
        raise ValueError(f"{path}: the file is truncated (cut short while written or copied); write it again "
                         f"with `python -m envs.episodes`") from None
    except (OSError, zlib.error, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not a gzip-compressed JSON dataset: {e}") from None
    if not isinstance(data, dict) or not isinstance(data.get("episodes"), list):
        raise ValueError(f"{path}: top level must be an object with an 'episodes' list")
    task = data.get("task")
    if task not in TASKS:
        raise ValueError(f"{path}: 'task' = {task!r}, expected one of {TASKS}")
    shared = data.get(SHARED_GOALS[task][0], {}) if task in SHARED_GOALS else {}
    if not isinstance(shared, dict):
        raise ValueError(f"{path}: '{SHARED_GOALS[task][0]}' must be an object")
    episodes, seen = [], set()
    for ep in data["episodes"]:
        ep = _check_episode(path, task, ep, shared)
        if ep["episode_id"] in seen:
            _fail(path, ep["episode_id"], "duplicate episode_id")
        seen.add(ep["episode_id"])
        episodes.append(ep)
    return episodes


def dataset_scenes(path: str, eps: list[dict]) -> list[Scene]:
    """The houses of loaded episodes, in order of first appearance: `scenes/{seed}.json` beside
    the dataset file when it is there (the exact house the episodes were made in), else
    `envs.scene.generate_house(seed)`."""
    folder = os.path.join(os.path.dirname(os.path.abspath(path)), "scenes")
    scenes = []
    for seed in dict.fromkeys(ep["scene_id"] for ep in eps):
        file = os.path.join(folder, f"{seed}.json")
        if os.path.exists(file):
            with open(file) as f:
                scenes.append(Scene.from_json(f.read()))
        else:
            scenes.append(generate_house(seed))
    return scenes


# ----------------------------------------------------------------------------------------------
# Evaluation episodes on device.


@flax.struct.dataclass
class EvalEpisodes:
    """E loaded episodes over S houses, as device arrays for a jitted evaluation.

    house (E,) int32 index into the scenes they were built with; start_xy (E, 2) m; start_yaw (E,)
    rad; geodesic (E,) m (the dataset's info.geodesic_distance); field_idx (E,) int32 into
    goal_field (F, Hm, Wm) (float16; m to the nearest goal point, UNREACHABLE where no path; one
    field per distinct goal set: ObjectNav episodes of one house and category share one);
    origin (S, 2) float32 grid origins; goal_xy (E, 2) goal position (ImageNav) or object
    position (others); goal camera of the goal image (ImageNav: the goal view at camera height,
    InstanceNav: `goal_camera`, ObjectNav: zeros): camera_position (E, 3), camera_yaw,
    camera_pitch, camera_hfov_deg (E,). cell: grid cell (m, static).
    """

    house: Any
    start_xy: Any
    start_yaw: Any
    geodesic: Any
    field_idx: Any
    goal_field: Any
    origin: Any
    goal_xy: Any
    camera_position: Any
    camera_yaw: Any
    camera_pitch: Any
    camera_hfov_deg: Any
    cell: float = flax.struct.field(pytree_node=False, default=GRID_CELL)


def goal_points(ep: dict) -> np.ndarray:
    """Goal points (K, 2) of a loaded episode: every viewpoint of every goal, else goal positions."""
    return np.array([p[:2] for g in ep["goals"] for p in g.get("view_points", [g["position"]])], np.float64)


def _goal_camera(ep: dict) -> tuple[list[float], float, float, float]:
    if "goal_camera" in ep:
        c = ep["goal_camera"]
        return c["position"], c["yaw"], c["pitch"], c["hfov_deg"]
    g = ep["goals"][0]
    if "yaw" in g:
        return [*g["position"][:2], g["camera_height"]], g["yaw"], g["pitch"], g["hfov_deg"]
    return [0.0, 0.0, 0.0], 0.0, 0.0, 0.0


def build_eval_episodes(eps: list[dict], scenes: list[Scene], agent: AgentConfig = AgentConfig(),
                        cell: float = GRID_CELL, tolerance: float = 0.1, field_dtype=jnp.float16) -> EvalEpisodes:
    """Device arrays for loaded episodes (`load_episodes`) in `scenes` (looked up by seed).

    Rebuilds each house's occupancy grid and each goal set's distance field, and checks that the
    start's geodesic matches the dataset's info.geodesic_distance within `tolerance` m: a
    mismatch (a house generated differently from the one the dataset was made in, or another
    agent) raises ValueError naming the episode, as does a missing scene.
    """
    by_seed = {s.seed: i for i, s in enumerate(scenes)}
    if len(by_seed) != len(scenes):
        raise ValueError(f"build_eval_episodes: scene seeds {[s.seed for s in scenes]} repeat")
    grids, graphs, fields, field_of = [], [], [], {}
    for s in scenes:
        grids.append(geodesic.occupancy_grid(s, cell=cell, inflate=agent.radius + agent.clearance, agent_height=agent.height))
        graphs.append(geodesic.grid_graph(np.asarray(grids[-1].free), cell))
    rows = []
    for ep in eps:
        if ep["scene_id"] not in by_seed:
            raise ValueError(f"episode {ep['episode_id']}: scene {ep['scene_id']} is not among the scenes given")
        h = by_seed[ep["scene_id"]]
        pts = goal_points(ep)
        key = (h, pts.round(4).tobytes())
        if key not in field_of:
            try:
                field = geodesic.distance_field(grids[h], pts, graph=graphs[h])
            except ValueError as e:
                raise ValueError(f"episode {ep['episode_id']}: {e}") from None
            field_of[key] = len(fields)
            fields.append(geodesic.device_field(field, cell, np.float32))
        f = field_of[key]
        start = np.array(ep["start_position"][:2])
        iy, ix = geodesic.world_to_cell_np(grids[h], start)
        inside = 0 <= iy < grids[h].shape[0] and 0 <= ix < grids[h].shape[1]
        d = float(fields[f][iy, ix]) if inside else geodesic.UNREACHABLE
        if abs(d - ep["info"]["geodesic_distance"]) > tolerance:
            raise ValueError(f"episode {ep['episode_id']}: geodesic from the start is {d:.3f} m in scene "
                             f"{ep['scene_id']}, the dataset says {ep['info']['geodesic_distance']:.3f} m")
        obj_xy = ep["goals"][0]["position"][:2]
        rows.append((h, start, quaternion_yaw(ep["start_rotation"]), ep["info"]["geodesic_distance"], f, obj_xy,
                     *_goal_camera(ep)))
    if not rows:
        raise ValueError("build_eval_episodes: no episodes")
    hm = max(g.shape[0] for g in grids)
    wm = max(g.shape[1] for g in grids)
    padded = np.full((len(fields), hm, wm), geodesic.UNREACHABLE, np.float32)
    for i, f in enumerate(fields):
        padded[i, :f.shape[0], :f.shape[1]] = f
    col = list(zip(*rows))
    f32 = lambda x: jnp.asarray(np.array(x, np.float32))  # noqa: E731
    return EvalEpisodes(
        house=jnp.asarray(np.array(col[0], np.int32)), start_xy=f32(col[1]), start_yaw=f32(col[2]),
        geodesic=f32(col[3]), field_idx=jnp.asarray(np.array(col[4], np.int32)),
        goal_field=jnp.asarray(padded.astype(field_dtype)),
        origin=f32([g.origin for g in grids]), goal_xy=f32(col[5]), camera_position=f32(col[6]),
        camera_yaw=f32(col[7]), camera_pitch=f32(col[8]), camera_hfov_deg=f32(col[9]), cell=cell)


def eval_distance(ev: EvalEpisodes, episode_idx, xy):
    """Geodesic distance (m) from world points xy (..., 2) to episode `episode_idx`'s nearest goal
    point (habitat's distance_to_goal; success = STOP with it <= the success distance)."""
    return geodesic.lookup(ev.goal_field[ev.field_idx[episode_idx]], ev.origin[ev.house[episode_idx]], ev.cell, xy)


@cli
def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description="Write an evaluation episode dataset (habitat-style json.gz).")
    parser.add_argument("--task", choices=TASKS, required=True)
    parser.add_argument("--split", choices=("val", "test"), default="val")
    parser.add_argument("--num-episodes", type=int, default=1000)
    parser.add_argument("--num-houses", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0, help="episode sampling seed")
    parser.add_argument("--min-geodesic", type=float, default=TaskConfig.min_geodesic)
    parser.add_argument("--max-geodesic", type=float, default=TaskConfig.max_geodesic)
    parser.add_argument("--out", default=None, help="default: data/datasets/{task}/{split}/{split}.json.gz")
    parser.add_argument("--no-scenes", action="store_true", help="do not write scenes/{seed}.json beside the dataset")
    parser.add_argument("--num-rooms", type=int, default=0, help="rooms per house (0: drawn, 3 to 6)")
    parser.add_argument("--categories", default=None, help="ObjectNav goal categories, comma-separated, or "
                        "'unseen' (the object categories outside the GVS prompt list); default: GOAL_CATEGORIES")
    args = parser.parse_args(argv)
    cats = None if args.categories is None else (
        UNSEEN_CATEGORIES if args.categories == "unseen" else tuple(args.categories.split(",")))
    if args.num_episodes < 1 or args.num_houses < 1:
        raise ValueError(f"--num-episodes {args.num_episodes}, --num-houses {args.num_houses}: both must be >= 1")
    if not 0 <= args.min_geodesic < args.max_geodesic:
        raise ValueError(f"--min-geodesic {args.min_geodesic}, --max-geodesic {args.max_geodesic}: need "
                         f"0 <= min < max (m)")
    task = TaskConfig(min_geodesic=args.min_geodesic, max_geodesic=args.max_geodesic)
    out = args.out or os.path.join("data", "datasets", args.task, args.split, f"{args.split}.json.gz")
    scenes = [generate_house(s, num_rooms=args.num_rooms or None) for s in house_seeds(args.split, args.num_houses)]
    dataset = generate_dataset(args.task, scenes, args.num_episodes, args.seed, task, progress=True, categories=cats)
    write_dataset(out, dataset)
    if not args.no_scenes:
        folder = os.path.join(os.path.dirname(os.path.abspath(out)), "scenes")
        os.makedirs(folder, exist_ok=True)
        for s in scenes:
            with open(os.path.join(folder, f"{s.seed}.json"), "w") as f:
                f.write(s.to_json())
    load_episodes(out)
    print(f"wrote {len(dataset['episodes'])} {args.task} episodes from {len(scenes)} houses to {out}")


if __name__ == "__main__":
    main()
