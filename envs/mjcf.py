"""MJCF for a Scene: visual geoms for every primitive, collision proxies, and the agent.

Geom groups: 0 visual primitives (`prim_{i}`, i = index in `scene.primitives`, no collisions),
1 floor and ceiling planes, 3 collision proxies (`proxy_{j}`), 5 the agent (never rendered).

Collision proxies are what the agent collides with (MJX 3.17 has no cylinder-box collision, and
few simple geoms keep MJX fast): one yawed box per object, its footprint (the union of its
primitives that reach into the agent's height band, in the object's own frame), plus one box per
structure primitive (walls) that reaches into the band. Every proxy spans z in [0, agent height],
so for the vertical agent capsule the MJX contact distance equals the planar distance between the
agent's centre circle and the proxy rectangle: a 2-D obstacle map of the house.

Contact bits: agent contype=1 conaffinity=2, proxies contype=2 conaffinity=1, everything else 0,
so the only candidate pairs are agent-vs-proxy.
"""
from __future__ import annotations

import math

import mujoco
import numpy as np

from envs.config import AgentConfig
from envs.scene import STRUCTURE, Primitive, Scene

GROUP_VISUAL, GROUP_PLANES, GROUP_PROXY, GROUP_AGENT = 0, 1, 3, 5
AGENT_BITS = 'contype="1" conaffinity="2"'
PROXY_BITS = 'contype="2" conaffinity="1"'
VISUAL_BITS = 'contype="0" conaffinity="0"'
PLANE_MARGIN = 1.0  # m by which floor and ceiling planes overhang the house bounds


def yaw_quat(yaw: float) -> tuple[float, float, float, float]:
    """MuJoCo quaternion (w, x, y, z) of a rotation by `yaw` radians about +z."""
    return math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)


def _floats(values) -> str:
    return " ".join(f"{float(v):.9g}" for v in values)


def _mj_size(p: Primitive) -> tuple[float, ...]:
    """MuJoCo's `size` attribute for a primitive (the entries its kind uses)."""
    return {"box": p.size[:3], "cylinder": p.size[:2], "capsule": p.size[:2], "sphere": p.size[:1]}[p.kind]


def _geom_xml(name: str, p: Primitive, group: int, bits: str) -> str:
    return (f'<geom name="{name}" type="{p.kind}" size="{_floats(_mj_size(p))}" pos="{_floats(p.pos)}" '
            f'quat="{_floats(yaw_quat(p.yaw))}" rgba="{_floats(p.color)} 1" group="{group}" {bits}/>')


def _check_primitive(scene: Scene, i: int, p: Primitive) -> None:
    values = np.array([*p.pos, p.yaw, *p.size, *p.color], np.float64)
    if not np.all(np.isfinite(values)):
        raise ValueError(f"scene {scene.seed}: primitive {i} ({p.kind}) has a non-finite pos/yaw/size/color")
    if min(_mj_size(p)) <= 0:
        raise ValueError(f"scene {scene.seed}: primitive {i} ({p.kind}) has size {p.size}: the entries "
                         f"{p.kind} uses must be > 0")


def _footprint_local(p: Primitive, origin: np.ndarray, yaw: float) -> np.ndarray:
    """Planar points (N, 2) whose bounding box is p's footprint in the frame (origin, yaw)."""
    c, s = math.cos(yaw), math.sin(yaw)
    to_local = np.array([[c, s], [-s, c]])
    centre = to_local @ (np.asarray(p.pos[:2], np.float64) - origin)
    if p.kind == "box":
        cp, sp = math.cos(p.yaw - yaw), math.sin(p.yaw - yaw)
        hx, hy = p.size[0], p.size[1]
        corners = np.array([[hx, hy], [hx, -hy], [-hx, hy], [-hx, -hy]])
        return centre + corners @ np.array([[cp, sp], [-sp, cp]])
    r = p.size[0]  # vertical cylinder, capsule or sphere: a disc of radius size[0]
    return centre + np.array([[r, r], [-r, -r]])


def _z_range(p: Primitive) -> tuple[float, float]:
    half = {"box": p.size[2], "cylinder": p.size[1], "sphere": p.size[0], "capsule": p.size[0] + p.size[1]}
    return p.pos[2] - half[p.kind], p.pos[2] + half[p.kind]


def _in_band(p: Primitive, agent: AgentConfig) -> bool:
    lo, hi = _z_range(p)
    return hi > 0.0 and lo < agent.height


def _proxy(prims: list[Primitive], origin, yaw: float, agent: AgentConfig, object_id: int) -> Primitive:
    origin = np.asarray(origin[:2], np.float64)
    pts = np.concatenate([_footprint_local(p, origin, yaw) for p in prims])
    lo, hi = pts.min(0), pts.max(0)
    c, s = math.cos(yaw), math.sin(yaw)
    mid = (lo + hi) / 2
    centre = origin + np.array([c * mid[0] - s * mid[1], s * mid[0] + c * mid[1]])
    half = (hi - lo) / 2
    return Primitive(kind="box", pos=(float(centre[0]), float(centre[1]), agent.height / 2), yaw=float(yaw),
                     size=(float(half[0]), float(half[1]), agent.height / 2), color=(0.5, 0.5, 0.5),
                     material=prims[0].material, object_id=object_id)


def collision_proxies(scene: Scene, agent: AgentConfig = AgentConfig()) -> tuple[Primitive, ...]:
    """The boxes the agent collides with: structure primitives first, then one per object.

    Only primitives whose z range overlaps (0, agent.height) count. Each proxy is a `Primitive`
    of kind box, spanning z in [0, agent.height]; its `object_id` names the object (or STRUCTURE).
    This is the single source of truth for obstacles (MJX, occupancy grids, tests).
    """
    proxies = [_proxy([p], p.pos, p.yaw if p.kind == "box" else 0.0, agent, STRUCTURE)
               for p in scene.structure if _in_band(p, agent)]
    for obj in scene.objects:
        prims = [p for p in obj.primitives if _in_band(p, agent)]
        if prims:
            proxies.append(_proxy(prims, obj.position, obj.yaw, agent, obj.object_id))
    return tuple(proxies)


def agent_xml(agent: AgentConfig = AgentConfig()) -> str:
    """The agent body: slide x, slide y, hinge z, and a vertical capsule of radius `agent.radius`
    and total height `agent.height` standing on z = 0 (group 5). qpos = (x, y, yaw)."""
    half = agent.height / 2 - agent.radius
    return (f'<body name="agent" pos="0 0 0">'
            f'<joint name="agent_x" type="slide" axis="1 0 0"/>'
            f'<joint name="agent_y" type="slide" axis="0 1 0"/>'
            f'<joint name="agent_yaw" type="hinge" axis="0 0 1"/>'
            f'<geom name="agent_capsule" type="capsule" size="{_floats((agent.radius, half))}" '
            f'pos="0 0 {agent.height / 2:.9g}" rgba="1 0 0 1" group="{GROUP_AGENT}" {AGENT_BITS}/>'
            f'</body>')


def mjcf_document(model_name: str, world_geoms: list[str], agent: AgentConfig = AgentConfig()) -> str:
    """Wrap world geoms and the agent into a whole MJCF (with the dummy material mjx.ray needs)."""
    return "\n".join([
        f'<mujoco model="{model_name}">',
        '<asset><material name="dummy" rgba="1 1 1 1"/></asset>',
        '<worldbody>', *world_geoms, agent_xml(agent), '</worldbody>',
        '</mujoco>',
    ])


def load_mjcf(xml: str, what: str) -> mujoco.MjModel:
    """`mujoco.MjModel.from_xml_string`, re-raising a load failure as ValueError naming `what`."""
    try:
        return mujoco.MjModel.from_xml_string(xml)
    except ValueError as e:
        raise ValueError(f"{what}: MJCF failed to load: {e}") from None


def scene_to_mjcf(scene: Scene, agent: AgentConfig = AgentConfig()) -> str:
    """MJCF text of `scene`: `prim_{i}` for every primitive, floor/ceiling planes, proxies, agent.

    Raises ValueError naming the scene seed for bad primitives or if MuJoCo cannot load it.
    """
    prims = scene.primitives
    for i, p in enumerate(prims):
        _check_primitive(scene, i, p)
    if not scene.rooms:
        raise ValueError(f"scene {scene.seed}: has no rooms")
    x0, y0, x1, y1 = scene.bounds
    centre = ((x0 + x1) / 2, (y0 + y1) / 2)
    half = ((x1 - x0) / 2 + PLANE_MARGIN, (y1 - y0) / 2 + PLANE_MARGIN)
    geoms = [_geom_xml(f"prim_{i}", p, GROUP_VISUAL, VISUAL_BITS) for i, p in enumerate(prims)]
    geoms += [
        f'<geom name="floor" type="plane" size="{_floats(half)} 0.5" pos="{_floats(centre)} 0" '
        f'rgba="0.6 0.6 0.6 1" group="{GROUP_PLANES}" {VISUAL_BITS}/>',
        f'<geom name="ceiling" type="plane" size="{_floats(half)} 0.5" '
        f'pos="{_floats(centre)} {scene.ceiling_height:.9g}" quat="0 1 0 0" '
        f'rgba="0.9 0.9 0.9 1" group="{GROUP_PLANES}" {VISUAL_BITS}/>',
    ]
    geoms += [_geom_xml(f"proxy_{j}", p, GROUP_PROXY, PROXY_BITS)
              for j, p in enumerate(collision_proxies(scene, agent))]
    xml = mjcf_document(f"house_{scene.seed}", geoms, agent)
    load_mjcf(xml, f"scene {scene.seed}")
    return xml
