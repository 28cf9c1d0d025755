"""MJCF for a Scene: visual geoms for every primitive, collision proxies, and the agent.

Geom groups: 0 visual primitives (`prim_{i}`, i = index in `scene.primitives`, no collisions),
1 floor and ceiling planes, 3 collision proxies (`proxy_{j}`), 5 the agent (never rendered).

Collision proxies are what the agent collides with (MJX 3.17 has no cylinder-box collision, and
few simple geoms keep MJX fast): the footprint rectangles of `envs.geodesic.footprint_boxes` (one
yawed box per object: the union of its primitives whose bottom is below the agent's top, in the
object's own frame; one per such structure primitive), so MJX and the occupancy grid agree on
what blocks. Every proxy spans z in [0, agent height],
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
from envs.geodesic import footprint_boxes
from envs.scene import Primitive, Scene

GROUP_VISUAL, GROUP_PLANES, GROUP_PROXY, GROUP_AGENT = 0, 1, 3, 5
AGENT_BITS = 'contype="1" conaffinity="2"'
PROXY_BITS = 'contype="2" conaffinity="1"'
VISUAL_BITS = 'contype="0" conaffinity="0"'
PROXY_COLOR = (0.5, 0.5, 0.5)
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


def collision_proxies(scene: Scene, agent: AgentConfig = AgentConfig()) -> tuple[Primitive, ...]:
    """The boxes the agent collides with: `envs.geodesic.footprint_boxes` (structure first, then
    one per object; the same rectangles the occupancy grid uses) as box Primitives spanning z in
    [0, agent.height]; `object_id` names the owning object (or STRUCTURE)."""
    boxes, owner = footprint_boxes(scene, agent.height)
    half_h = agent.height / 2
    return tuple(
        Primitive(kind="box", pos=(float(cx), float(cy), half_h), yaw=float(yaw),
                  size=(float(hx), float(hy), half_h), color=PROXY_COLOR, material="stone", object_id=int(o))
        for (cx, cy, hx, hy, yaw), o in zip(boxes, owner))


def agent_xml(agent: AgentConfig = AgentConfig(), collider: str = "capsule", clearance: float = 0.0) -> str:
    """The agent body: slide x, slide y, hinge z (qpos = (x, y, yaw)) and one group-5 geom named
    `agent_geom` standing on z = 0: a vertical capsule of radius `agent.radius` and total height
    `agent.height`, or (collider="sphere") a sphere of that radius at half the height. Against
    proxies spanning [0, agent.height] both give the same contacts: the planar disc test.
    `clearance` (m) inflates the radius."""
    r, mid = agent.radius + clearance, agent.height / 2
    shape = {"capsule": f'type="capsule" size="{_floats((r, mid - r))}"', "sphere": f'type="sphere" size="{r:.9g}"'}
    if collider not in shape:
        raise ValueError(f"agent collider = {collider!r}: must be one of {tuple(shape)}")
    return (f'<body name="agent" pos="0 0 0">'
            f'<joint name="agent_x" type="slide" axis="1 0 0"/>'
            f'<joint name="agent_y" type="slide" axis="0 1 0"/>'
            f'<joint name="agent_yaw" type="hinge" axis="0 0 1"/>'
            f'<geom name="agent_geom" {shape[collider]} pos="0 0 {mid:.9g}" rgba="1 0 0 1" '
            f'group="{GROUP_AGENT}" {AGENT_BITS}/>'
            f'</body>')


def mjcf_document(model_name: str, world_geoms: list[str], agent_body: str) -> str:
    """Wrap world geoms and the agent body into a whole MJCF (with the dummy material mjx.ray needs)."""
    return "\n".join([
        f'<mujoco model="{model_name}">',
        '<asset><material name="dummy" rgba="1 1 1 1"/></asset>',
        '<worldbody>', *world_geoms, agent_body, '</worldbody>',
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
    xml = mjcf_document(f"house_{scene.seed}", geoms, agent_xml(agent))
    load_mjcf(xml, f"scene {scene.seed}")
    return xml
