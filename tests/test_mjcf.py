"""scene_to_mjcf: every primitive becomes a matching geom; proxies, planes and the agent exist."""
import dataclasses
import math

import mujoco
import numpy as np
import pytest

from envs.config import AgentConfig
from envs.mjcf import GROUP_AGENT, GROUP_PROXY, collision_proxies, load_mjcf, scene_to_mjcf
from envs.scene import Primitive, Room, Scene, SceneObject, generate_house

GRAY = (0.5, 0.5, 0.5)
MJ_TYPE = {"box": mujoco.mjtGeom.mjGEOM_BOX, "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
           "sphere": mujoco.mjtGeom.mjGEOM_SPHERE, "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE}
USED_SIZES = {"box": 3, "cylinder": 2, "capsule": 2, "sphere": 1}


def hand_built_scene() -> Scene:
    """One 4 x 4 m room, a lintel above the agent, and a yawed object of all four kinds."""
    wall = lambda pos, size: Primitive("box", pos, 0.0, size, GRAY, "stone")
    structure = (wall((0, 2, 1.3), (0.05, 2, 1.3)), wall((4, 2, 1.3), (0.05, 2, 1.3)),
                 wall((2, 0, 1.3), (2, 0.05, 1.3)), wall((2, 4, 1.3), (2, 0.05, 1.3)),
                 wall((2, 2, 2.3), (0.5, 0.05, 0.3)))
    red = (0.8, 0.1, 0.1)
    parts = (Primitive("box", (1.0, 1.0, 0.45), 0.5, (0.25, 0.2, 0.05), red, "wood", 0),
             Primitive("cylinder", (1.2, 1.1, 0.2), 0.0, (0.03, 0.2, 0.0), red, "metal", 0),
             Primitive("sphere", (0.6, 0.8, 1.5), 0.0, (0.1, 0.0, 0.0), red, "glass", 0),
             Primitive("capsule", (1.5, 1.0, 0.5), 0.0, (0.1, 0.2, 0.0), red, "plastic", 0))
    chair = SceneObject(0, "chair", "red", "wood", "medium", (1.0, 1.0, 0.0), 0.5,
                        ((0.5, 0.6, 0.0), (1.6, 1.4, 1.6)), 0, parts)
    room = Room(0, "bedroom", (0, 0, 4, 4), GRAY, "wood", GRAY, "stone")
    return Scene(seed=7, split="train", rooms=(room,), structure=structure, objects=(chair,))


def scenes():
    return [hand_built_scene()] + [generate_house(seed) for seed in (0, 1, 2)]


def _geom(m, name):
    gid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
    assert gid >= 0, name
    return gid


@pytest.mark.parametrize("scene", scenes(), ids=lambda s: f"seed{s.seed}")
def test_every_primitive_is_a_matching_geom(scene):
    m = mujoco.MjModel.from_xml_string(scene_to_mjcf(scene))
    prims = scene.primitives
    proxies = collision_proxies(scene)
    assert m.ngeom == len(prims) + 2 + len(proxies) + 1  # + floor, ceiling, proxies, agent capsule
    for i, p in enumerate(prims):
        g = _geom(m, f"prim_{i}")
        assert m.geom_type[g] == MJ_TYPE[p.kind]
        k = USED_SIZES[p.kind]
        np.testing.assert_allclose(m.geom_size[g][:k], p.size[:k], rtol=1e-6)
        np.testing.assert_allclose(m.geom_pos[g], p.pos, atol=1e-6)
        quat = np.array([math.cos(p.yaw / 2), 0, 0, math.sin(p.yaw / 2)])
        assert np.allclose(m.geom_quat[g], quat, atol=1e-6) or np.allclose(m.geom_quat[g], -quat, atol=1e-6)
        np.testing.assert_allclose(m.geom_rgba[g], (*p.color, 1.0), atol=1e-6)
        assert m.geom_group[g] == 0 and m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0


@pytest.mark.parametrize("scene", scenes(), ids=lambda s: f"seed{s.seed}")
def test_planes_agent_and_contact_pairs(scene):
    m = mujoco.MjModel.from_xml_string(scene_to_mjcf(scene))
    floor, ceiling = _geom(m, "floor"), _geom(m, "ceiling")
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    np.testing.assert_allclose(d.geom_xmat[floor].reshape(3, 3)[:, 2], (0, 0, 1), atol=1e-6)
    np.testing.assert_allclose(d.geom_xmat[ceiling].reshape(3, 3)[:, 2], (0, 0, -1), atol=1e-6)
    assert d.geom_xpos[ceiling][2] == pytest.approx(scene.ceiling_height)
    x0, y0, x1, y1 = scene.bounds
    assert m.geom_size[floor][0] * 2 >= x1 - x0 and m.geom_size[floor][1] * 2 >= y1 - y0
    assert m.geom_group[floor] == 1 and m.geom_group[ceiling] == 1

    body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "agent")
    agent_geoms = np.flatnonzero(m.geom_bodyid == body)
    assert len(agent_geoms) == 1 and m.geom_group[agent_geoms[0]] == GROUP_AGENT
    cfg = AgentConfig()
    g = agent_geoms[0]
    assert m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE
    assert m.geom_size[g][0] == pytest.approx(cfg.radius)
    assert m.geom_size[g][1] + m.geom_size[g][0] == pytest.approx(cfg.height / 2)  # standing on z = 0
    assert m.geom_pos[g][2] == pytest.approx(cfg.height / 2)
    assert m.nq == 3 and m.nmat == 1
    # Collisions: agent-vs-proxy only, one candidate pair per proxy.
    colliding = np.flatnonzero((m.geom_contype | m.geom_conaffinity) > 0)
    assert set(m.geom_group[colliding]) <= {GROUP_PROXY, GROUP_AGENT}
    assert np.sum(m.geom_group == GROUP_PROXY) == len(collision_proxies(scene))


def test_proxy_covers_object_footprint_in_band():
    """Every in-band point of the object's primitives lies inside the proxy rectangle; parts above
    the agent (the sphere at z=1.5, the lintel) are not obstacles."""
    scene = hand_built_scene()
    proxies = collision_proxies(scene)
    assert len(proxies) == 5  # four walls + the chair; the lintel is above the agent
    chair = proxies[-1]
    assert chair.object_id == 0 and chair.yaw == pytest.approx(0.5)
    c, s = math.cos(chair.yaw), math.sin(chair.yaw)
    rng = np.random.default_rng(0)
    for p in scene.objects[0].primitives[:2] + scene.objects[0].primitives[3:]:
        if p.kind == "box":
            local = rng.uniform(-1, 1, (200, 2)) * p.size[:2]
            cp, sp = math.cos(p.yaw), math.sin(p.yaw)
            pts = np.array(p.pos[:2]) + local @ np.array([[cp, sp], [-sp, cp]])
        else:
            ang = rng.uniform(0, 2 * math.pi, 200)
            pts = np.array(p.pos[:2]) + p.size[0] * np.stack([np.cos(ang), np.sin(ang)], 1)
        rel = pts - np.array(chair.pos[:2])
        lx, ly = rel @ np.array([c, s]), rel @ np.array([-s, c])
        assert np.all(np.abs(lx) <= chair.size[0] + 1e-9) and np.all(np.abs(ly) <= chair.size[1] + 1e-9)
    # the sphere (x 0.5..0.7) does not widen the footprint: the tight box ends at the cylinder/box
    assert chair.size[0] < 0.5


def test_bad_primitive_names_scene_and_index():
    scene = hand_built_scene()
    bad = dataclasses.replace(scene.structure[1], size=(0.0, 2.0, 1.3))
    broken = dataclasses.replace(scene, structure=(scene.structure[0], bad) + scene.structure[2:])
    with pytest.raises(ValueError, match=r"scene 7: primitive 1 \(box\)"):
        scene_to_mjcf(broken)
    nan = dataclasses.replace(scene.structure[0], pos=(float("nan"), 0.0, 1.0))
    with pytest.raises(ValueError, match=r"scene 7: primitive 0 .*non-finite"):
        scene_to_mjcf(dataclasses.replace(scene, structure=(nan,) + scene.structure[1:]))


def test_load_failure_names_the_scene():
    with pytest.raises(ValueError, match="scene 3: MJCF failed to load"):
        load_mjcf('<mujoco><worldbody><geom type="box" size="1"/></worldbody></mujoco>', "scene 3")
