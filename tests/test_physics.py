"""MJX motion and collision: exact kinematics, blocked steps, and no penetration on long random
rollouts, checked against a NumPy circle-vs-rectangle reference and CPU MuJoCo on the scene MJCF."""
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs.config import AgentConfig
from envs.mjcf import collision_proxies, scene_to_mjcf
from envs.scene import generate_house
from envs.physics import (LOOK_DOWN, LOOK_UP, MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT, AgentPose,
                          build_world_geoms, free_start_poses, in_collision, make_rollout, make_template,
                          move_agent)
from test_mjcf import hand_built_scene

AGENT = AgentConfig()
SLOTS = 8
MAX_GEOMS = 96


def clearance_reference(xy: np.ndarray, scene) -> np.ndarray:
    """Signed planar distance (N,) from points xy (N, 2) to the nearest proxy rectangle, by a loop
    over rectangles: clamp the point into the rectangle's frame; inside, minus the depth."""
    best = np.full(len(xy), np.inf)
    for p in collision_proxies(scene):
        c, s = math.cos(p.yaw), math.sin(p.yaw)
        d = xy.astype(np.float64) - p.pos[:2]
        lx, ly = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
        hx, hy = p.size[0], p.size[1]
        gap = np.hypot(np.maximum(np.abs(lx) - hx, 0), np.maximum(np.abs(ly) - hy, 0))
        depth = np.minimum(hx - np.abs(lx), hy - np.abs(ly))
        best = np.minimum(best, np.where(depth > 0, -depth, gap))
    return best


@pytest.fixture(scope="module")
def houses():
    return [generate_house(0), generate_house(1)]


@pytest.fixture(scope="module")
def world(houses):
    return build_world_geoms(houses, MAX_GEOMS)


@pytest.fixture(scope="module")
def template():
    return make_template(SLOTS)


@pytest.fixture(scope="module")
def room():
    """The hand-built 4 x 4 m room (walls' inner faces at 0.05 and 3.95) and its one-house geoms."""
    scene = hand_built_scene()
    return scene, jax.tree.map(lambda x: jnp.asarray(x[0]), build_world_geoms([scene], 16))


@pytest.fixture(scope="module")
def step_in_room(template, room):
    _, mjx_model = template
    geoms = room[1]
    return jax.jit(jax.vmap(lambda p, a: move_agent(mjx_model, geoms, p, a)))


def poses(xy, yaw, pitch=None):
    n = len(yaw)
    return AgentPose(xy=jnp.asarray(xy, jnp.float32).reshape(n, 2), yaw=jnp.asarray(yaw, jnp.float32),
                     pitch=jnp.zeros(n) if pitch is None else jnp.asarray(pitch, jnp.float32))


def test_template_is_agent_plus_slots(template):
    mj_model, mjx_model = template
    assert mj_model.ngeom == SLOTS + 1 and mj_model.nq == 3
    # one candidate pair (sphere-box, one contact) per slot: agent-vs-static only
    assert mujoco.mjx.make_data(mjx_model)._impl.contact.dist.shape == (SLOTS,)


def test_free_space_kinematics(step_in_room):
    yaws = np.array([0.0, 0.4, -2.0, 3.0, math.pi - 0.1, -math.pi + 0.1, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2])
    pitch = np.radians([0, 0, 0, 0, 0, 0, 50, 60, -50, -60, 10, 10])
    acts = np.array([MOVE_FORWARD] * 4 + [TURN_LEFT, TURN_RIGHT, LOOK_UP, LOOK_UP, LOOK_DOWN, LOOK_DOWN, STOP,
                                             TURN_LEFT])
    start = poses(np.tile([2.5, 2.5], (12, 1)), yaws, pitch)
    new, collided = jax.device_get(step_in_room(start, jnp.asarray(acts)))
    assert not collided.any()
    heading = np.stack([np.cos(yaws[:4]), np.sin(yaws[:4])], 1)
    np.testing.assert_allclose(new.xy[:4], 2.5 + AGENT.forward_step * heading, atol=1e-6)
    np.testing.assert_allclose(new.xy[4:], 2.5, atol=0)
    turned = np.angle(np.exp(1j * (new.yaw[[4, 5, 11]] - yaws[[4, 5, 11]])))
    np.testing.assert_allclose(turned, np.radians([30, -30, 30]), atol=1e-6)
    assert np.all((new.yaw >= -math.pi) & (new.yaw < math.pi))
    np.testing.assert_allclose(new.pitch[6:10], np.radians([60, 60, -60, -60]), atol=1e-6)
    np.testing.assert_allclose(new.yaw[:4], yaws[:4], atol=0)
    np.testing.assert_allclose(new.pitch[10], pitch[10], atol=0)
    np.testing.assert_allclose(new.yaw[10], yaws[10], atol=0)
    assert new.pitch[11] == pytest.approx(pitch[11])


def test_forward_into_wall_is_blocked(step_in_room):
    # Wall face at x = 3.95. From x = 3.50 the step ends 0.20 m from it (free, > r + clearance);
    # from 3.53 it would end 0.17 m away: inside the radius, so it does not happen.
    # Facing the yawed chair (proxy centre ~(1.15, 1.01)) from 0.6 m away along its axis.
    xs = np.array([[3.50, 2.0], [3.53, 2.0], [3.53, 2.0], [1.15 + 0.6, 1.01]])
    yaws = np.array([0.0, 0.0, math.pi, math.pi])
    new, collided = jax.device_get(step_in_room(poses(xs, yaws), jnp.full(4, MOVE_FORWARD)))
    np.testing.assert_array_equal(collided, [False, True, False, True])
    np.testing.assert_allclose(new.xy[1], xs[1], atol=0)
    np.testing.assert_allclose(new.xy[3], xs[3], atol=0)
    np.testing.assert_allclose(new.xy[0], [3.75, 2.0], atol=1e-6)


@pytest.mark.parametrize("slots", [SLOTS, MAX_GEOMS], ids=["culled8", "all"])
def test_mjx_verdict_matches_reference(houses, world, slots):
    """Random positions over each house: MJX blocked <=> reference distance < r + clearance."""
    _, mjx_model = make_template(slots)
    verdict = jax.jit(jax.vmap(lambda g, p: in_collision(mjx_model, g, p), in_axes=(None, 0)))
    rng = np.random.default_rng(1)
    for i, scene in enumerate(houses):
        x0, y0, x1, y1 = scene.bounds
        xy = rng.uniform([x0, y0], [x1, y1], (2048, 2)).astype(np.float32)
        blocked = np.asarray(verdict(jax.tree.map(lambda x: x[i], world), xy))
        ref = clearance_reference(xy, scene) - (AGENT.radius + AGENT.clearance)
        sure = np.abs(ref) > 1e-4
        np.testing.assert_array_equal(blocked[sure], ref[sure] < 0)
        assert 0.05 < blocked.mean() < 0.95  # both verdicts occur


def test_free_start_poses_clear_and_fewer_than_scenes(houses):
    """Every pose clears the proxies by radius + 2 clearance (loop reference); one pose over two
    scenes leaves a scene with none, which once failed on an empty assignment."""
    index, xy = free_start_poses(houses, 64, np.random.default_rng(0))
    assert set(index) == {0, 1}
    for s, scene in enumerate(houses):
        assert (clearance_reference(xy[index == s], scene) > AGENT.radius + 2 * AGENT.clearance - 1e-5).all()
    index, xy = free_start_poses(houses, 1, np.random.default_rng(0))
    assert index.shape == (1,) and xy.shape == (1, 2)
    assert clearance_reference(xy, houses[index[0]])[0] > AGENT.radius + 2 * AGENT.clearance - 1e-5


@pytest.fixture(scope="module")
def rollout(houses, world, template):
    n, steps = 8, 300
    index, xy = free_start_poses(houses, n, np.random.default_rng(0))
    yaw = np.random.default_rng(1).uniform(-math.pi, math.pi, n)
    start = poses(xy, yaw)
    run = jax.jit(make_rollout(template[1], steps))
    traj, actions, collided = jax.device_get(run(jax.device_put(world), jnp.asarray(index), start,
                                                 jax.random.key(0)))
    return index, start, traj, actions, collided


def test_random_rollouts_never_penetrate(houses, rollout):
    index, start, traj, actions, collided = rollout
    prev_xy = np.concatenate([np.asarray(start.xy)[None], traj.xy[:-1]])
    prev_yaw = np.concatenate([np.asarray(start.yaw)[None], traj.yaw[:-1]])
    forward = actions == MOVE_FORWARD
    assert collided.sum() >= 10 and (forward & ~collided).sum() >= 100  # not vacuous
    assert not collided[~forward].any()
    step = np.linalg.norm(traj.xy - prev_xy, axis=-1)
    np.testing.assert_allclose(step[forward & ~collided], AGENT.forward_step, atol=1e-5)
    assert np.all(step[~(forward & ~collided)] == 0)
    for s, scene in enumerate(houses):
        env = index == s
        # every visited pose keeps the clearance (independent NumPy reference)
        xy = np.concatenate([np.asarray(start.xy)[env], traj.xy[:, env].reshape(-1, 2)])
        assert clearance_reference(xy, scene).min() >= AGENT.radius + AGENT.clearance - 1e-4
        # every collided flag is what the reference says about the proposed position and the
        # point halfway there
        heading = np.stack([np.cos(prev_yaw), np.sin(prev_yaw)], -1)
        ref = np.minimum.reduce([
            clearance_reference((prev_xy + f * AGENT.forward_step * heading)[:, env][forward[:, env]], scene)
            for f in (0.5, 1.0)]) - (AGENT.radius + AGENT.clearance)
        sure = np.abs(ref) > 1e-4
        np.testing.assert_array_equal(collided[:, env][forward[:, env]][sure], ref[sure] < 0)
        # no step cuts a corner: along every step taken (21 points) the collider keeps its
        # clearance up to the bound of move_agent's docstring (the body enters no proxy by 1 mm)
        taken = (forward & ~collided)[:, env]
        a, b = prev_xy[:, env][taken], traj.xy[:, env][taken]
        path = np.stack([a + (b - a) * f for f in np.linspace(0, 1, 21)], 1).reshape(-1, 2)
        r_c, quarter = AGENT.radius + AGENT.clearance, AGENT.forward_step / 4
        assert clearance_reference(path, scene).min() >= math.sqrt(r_c ** 2 - quarter ** 2) - 1e-4
        # CPU MuJoCo on the scene's own MJCF (capsule agent, exact): no contact at any 25th pose
        m = mujoco.MjModel.from_xml_string(scene_to_mjcf(scene))
        d = mujoco.MjData(m)
        for t in range(0, traj.xy.shape[0], 25):
            for e in np.flatnonzero(env):
                d.qpos[:] = [*traj.xy[t, e], traj.yaw[t, e]]
                mujoco.mj_forward(m, d)
                assert d.ncon == 0, (scene.seed, t, e, traj.xy[t, e])


def test_bad_input_is_named(houses, template):
    with pytest.raises(ValueError, match=rf"scene {houses[0].seed} has \d+ collision proxies, more than max_geoms=2"):
        build_world_geoms(houses, 2)
    with pytest.raises(ValueError, match="num_slots"):
        make_template(0)
    with pytest.raises(ValueError, match="forward_step"):
        move_agent(template[1], None, None, MOVE_FORWARD, AgentConfig(forward_step=0.4))
    geoms = jax.tree.map(lambda x: jnp.asarray(x[0]), build_world_geoms([hand_built_scene()], SLOTS - 2))
    with pytest.raises(ValueError, match=f"fewer than the template's {SLOTS} slots"):
        in_collision(template[1], geoms, jnp.zeros(2))
