"""NavEnv on two small generated houses, 8 environments, 32x32 renders, a 10-step time limit.

Compiled once per module: reset_batch, step_batch and jax.vmap(reset); every test reuses them.
References are independent of the env: host geodesic fields (envs.geodesic), the goal-view table,
the action semantics (0.25 m forward, 30 deg turns).
"""
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import episodes, geodesic, goal_pools
from envs.config import CameraConfig, TaskConfig
from envs.nav_env import (LOOK_UP, MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT, DatasetEpisodes, FreezeDone, GoalViews,
                          ImageNavSampler, NavEnv, build_houses, random_goal_views)
from envs.scene import generate_house, house_seeds

N, SIZE, MAX_STEPS, GOALS, VIEWS, DIM = 8, 32, 10, 4, 3, 16
TASK = TaskConfig(max_steps=MAX_STEPS)


@pytest.fixture(scope="module")
def world():
    scenes = [generate_house(s, num_rooms=2) for s in house_seeds("train", 2)]
    houses = build_houses(scenes)
    space = goal_pools.build_episode_space(scenes, GOALS)
    gv = random_goal_views(space, VIEWS, DIM, seed=1)
    # Views at three pitches; the last view of house 1's goals is padding (never sampled).
    pitch = np.broadcast_to(np.radians([0.0, 30.0, -30.0]).astype(np.float32), gv.pitch.shape).copy()
    valid = np.ones(gv.valid.shape, bool)
    valid[1, :, -1] = False
    gv = gv.replace(pitch=pitch, valid=valid)
    env = NavEnv(houses, ImageNavSampler(space, gv), reward_type="psl", task=TASK,
                 camera=CameraConfig(height=SIZE, width=SIZE), render_options=dict(method="brute"))
    grids = [geodesic.occupancy_grid(s) for s in scenes]
    # The env is a jit argument (its arrays are program inputs), or closed over (constants).
    reset, step = jax.jit(NavEnv.reset_batch), jax.jit(NavEnv.step_batch)
    return dict(env=env, space=space, scenes=scenes, grids=grids, gv=gv, reset=lambda keys: reset(env, keys),
                step=lambda s, a: step(env, s, a), vreset=jax.jit(jax.vmap(env.reset)))


@pytest.fixture(scope="module")
def start(world):
    return world["reset"](jax.random.split(jax.random.key(0), N))


def _host_distance(world, state):
    """Geodesic distance (m) of each env's agent to its goal from a host field (independent path)."""
    out = []
    for i in range(N):
        h, g = int(state.episode.house[i]), int(state.episode.goal[i])
        grid = world["grids"][h]
        field = geodesic.distance_field(grid, np.asarray(world["space"].goal_xy[h, g]))
        iy, ix = geodesic.world_to_cell_np(grid, np.asarray(state.agent_xy[i]))
        out.append(field[iy, ix])
    return np.array(out)


def _actions(a):
    return jnp.full((N,), a, jnp.int32)


def test_reset_observations_and_episode(world, start):
    s = start
    chex.assert_shape(s.obs["rgb"], (N, SIZE, SIZE, 3))
    chex.assert_type(s.obs["rgb"], jnp.uint8)
    chex.assert_shape(s.obs["depth"], (N, SIZE, SIZE, 1))
    chex.assert_type(s.obs["depth"], jnp.float32)
    depth = np.asarray(s.obs["depth"])
    assert np.all(np.isfinite(depth)) and depth.min() > 0 and depth.max() <= CameraConfig.max_depth
    chex.assert_shape(s.obs["goal"], (N, DIM))
    chex.assert_type(s.obs["goal"], jnp.float32)
    chex.assert_shape(s.agent_xy, (N, 2))
    chex.assert_shape([s.agent_yaw, s.camera_pitch], (N,))
    assert np.all(np.asarray(s.done) == 0) and np.all(np.asarray(s.info["steps"]) == 0)
    np.testing.assert_array_equal(s.camera_pitch, 0.0)
    # The goal is the sampled view of the table; padding views are never drawn.
    gv, ep = world["gv"], s.episode
    h, g, v = (np.asarray(x) for x in (ep.house, ep.goal, ep.view))
    assert np.all(gv.valid[h, g, v])
    np.testing.assert_array_equal(s.obs["goal"], np.asarray(gv.embedding, np.float32)[h, g, v])
    np.testing.assert_array_equal(ep.goal_yaw, gv.yaw[h, g, v])
    np.testing.assert_array_equal(ep.goal_pitch, gv.pitch[h, g, v])
    # The start distance is the host geodesic, in the task's range; the start cell is free.
    d = _host_distance(world, s)
    np.testing.assert_allclose(s.metrics["distance_to_goal"], d, atol=0.01)
    assert np.all((d >= TASK.min_geodesic - 0.01) & (d <= TASK.max_geodesic + 0.01))
    expected = {"success", "spl", "soft_spl", "distance_to_goal", "num_steps", "collisions",
                "reward/success", "reward/angle_success", "reward/distance", "reward/angle", "reward/slack",
                "reward/failed_stop"}
    assert expected <= set(s.metrics)
    assert {"truncation", "collided", "steps"} <= set(s.info)


def test_vmapped_reset_equals_batched_reset(world, start):
    single = world["vreset"](jax.random.split(jax.random.key(0), N))
    for a, b in zip(jax.tree.leaves(single), jax.tree.leaves(start)):
        if jnp.issubdtype(a.dtype, jax.dtypes.prng_key):
            a, b = jax.random.key_data(a), jax.random.key_data(b)
        np.testing.assert_allclose(np.asarray(a, np.float32), np.asarray(b, np.float32), atol=1e-6)


def test_deterministic(world, start):
    again = world["reset"](jax.random.split(jax.random.key(0), N))
    np.testing.assert_array_equal(again.obs["rgb"], start.obs["rgb"])
    a, b = world["step"](start, _actions(MOVE_FORWARD)), world["step"](again, _actions(MOVE_FORWARD))
    np.testing.assert_array_equal(a.agent_xy, b.agent_xy)
    np.testing.assert_array_equal(a.obs["depth"], b.obs["depth"])
    other = world["reset"](jax.random.split(jax.random.key(1), N))
    assert not np.array_equal(other.agent_xy, start.agent_xy)


def test_forward_motion_reward_and_path_length(world, start):
    s0 = start
    s1 = world["step"](s0, _actions(MOVE_FORWARD))
    collided = np.asarray(s1.info["collided"]) > 0
    heading = np.stack([np.cos(s0.agent_yaw), np.sin(s0.agent_yaw)], -1)
    want = np.where(collided[:, None], s0.agent_xy, np.asarray(s0.agent_xy) + 0.25 * heading)
    np.testing.assert_allclose(s1.agent_xy, want, atol=1e-5)
    np.testing.assert_allclose(s1.metrics["collisions"], collided.astype(np.float32))
    np.testing.assert_allclose(s1.metrics["reward/distance"],
                               np.asarray(s0.metrics["distance_to_goal"]) - _host_distance(world, s1), atol=0.01)
    np.testing.assert_allclose(s1.metrics["reward/slack"], TASK.slack_reward)
    total = sum(np.asarray(s1.metrics[f"reward/{t}"]) for t in
                ("success", "angle_success", "distance", "angle", "slack", "failed_stop"))
    np.testing.assert_allclose(s1.reward, total, atol=1e-6)
    # A moved agent stays on free floor.
    for i in np.flatnonzero(~collided):
        grid = world["grids"][int(s1.episode.house[i])]
        iy, ix = geodesic.world_to_cell_np(grid, np.asarray(s1.agent_xy[i]))
        assert grid.free[iy, ix]
    # Path length counts real displacements only: 0.25 m per unblocked step.
    s2 = world["step"](s1, _actions(MOVE_FORWARD))
    moved = (~collided).astype(np.float32) + (1 - np.asarray(s2.info["collided"]))
    np.testing.assert_allclose(s2.metrics["num_steps"], 2.0)
    np.testing.assert_allclose(s2.episode.stats.path_length, 0.25 * moved, atol=1e-5)
    np.testing.assert_allclose(s2.metrics["collisions"], 2.0 - moved)


def _numpy_pointgoal(state):
    """The goal point in each agent's frame by a rotation matrix (an independent path)."""
    out = []
    for i in range(N):
        yaw = float(state.agent_yaw[i])
        d = np.asarray(state.episode.goal_xy[i], np.float64) - np.asarray(state.agent_xy[i], np.float64)
        local = np.array([[math.cos(yaw), math.sin(yaw)], [-math.sin(yaw), math.cos(yaw)]]) @ d
        rho = np.linalg.norm(local)
        out.append([rho, local[0] / rho, local[1] / rho])
    return np.array(out)


def test_pointgoal_is_the_goal_in_the_agent_frame(world, start):
    """obs['pointgoal'] = (rho, cos phi, sin phi) at reset and after a turn and a step forward;
    facing the goal point gives phi = 0."""
    s = start
    for action in (None, TURN_LEFT, MOVE_FORWARD):
        s = s if action is None else world["step"](s, _actions(action))
        chex.assert_shape(s.obs["pointgoal"], (N, 3))
        chex.assert_type(s.obs["pointgoal"], jnp.float32)
        np.testing.assert_allclose(s.obs["pointgoal"], _numpy_pointgoal(s), atol=1e-5)
    d = np.asarray(start.episode.goal_xy) - np.asarray(start.agent_xy)
    facing = start.replace(agent_yaw=jnp.asarray(np.arctan2(d[:, 1], d[:, 0]), jnp.float32))
    s = world["step"](facing, _actions(LOOK_UP))
    np.testing.assert_allclose(s.obs["pointgoal"][:, 1:], np.tile([1.0, 0.0], (N, 1)), atol=1e-5)


def test_look_up_changes_pitch_not_position(world, start):
    s = world["step"](start, _actions(LOOK_UP))
    np.testing.assert_allclose(s.camera_pitch, math.radians(30.0), atol=1e-6)
    np.testing.assert_array_equal(s.agent_xy, start.agent_xy)


def test_time_limit_truncates_and_resets(world, start):
    s = start
    for t in range(1, MAX_STEPS + 1):
        prev = s
        s = world["step"](s, _actions(TURN_LEFT))
        if t < MAX_STEPS:
            assert np.all(np.asarray(s.done) == 0) and np.all(np.asarray(s.info["steps"]) == t)
            np.testing.assert_array_equal(s.agent_xy, start.agent_xy)
    np.testing.assert_array_equal(s.done, 1.0)
    np.testing.assert_array_equal(s.info["truncation"], 1.0)
    np.testing.assert_array_equal(s.metrics["num_steps"], float(MAX_STEPS))
    np.testing.assert_array_equal(s.metrics["success"], 0.0)
    np.testing.assert_array_equal(s.metrics["reward/distance"], 0.0)
    # The finished episode turned 10 x 30 deg in place; the returned pose is a new episode's.
    np.testing.assert_allclose(s.metrics["distance_to_goal"], prev.metrics["distance_to_goal"])
    np.testing.assert_array_equal(s.info["steps"], 0)
    assert not np.allclose(s.agent_xy, start.agent_xy)
    np.testing.assert_array_equal(s.camera_pitch, 0.0)
    np.testing.assert_allclose(s.episode.distance, _host_distance(world, s), atol=0.01)
    # And it runs on: the next step is step 1 of the new episode.
    s = world["step"](s, _actions(TURN_LEFT))
    np.testing.assert_array_equal(s.info["steps"], 1)
    np.testing.assert_array_equal(s.done, 0.0)


def test_stop_terminates_and_scores_success(world, start):
    # Envs 0-3 teleported onto their goal (0, 1 facing the goal yaw, 2, 3 turned 90 deg away); 4-7 stay.
    ep = start.episode
    near = np.arange(N) < 4
    xy = np.where(near[:, None], ep.goal_xy, start.agent_xy)
    yaw = np.where(near, np.asarray(ep.goal_yaw) + np.where(np.arange(N) < 2, 0.0, math.pi / 2), start.agent_yaw)
    s = start.replace(agent_xy=jnp.asarray(xy, jnp.float32), agent_yaw=jnp.asarray(yaw, jnp.float32))
    d = _host_distance(world, s)
    out = world["step"](s, _actions(STOP))
    np.testing.assert_array_equal(out.done, 1.0)
    np.testing.assert_array_equal(out.info["truncation"], 0.0)
    success = (d < TASK.success_distance).astype(np.float32)
    np.testing.assert_array_equal(success[:4], 1.0)
    np.testing.assert_array_equal(out.metrics["success"], success)
    np.testing.assert_allclose(out.metrics["reward/success"], 5.0 * success)
    np.testing.assert_allclose(out.metrics["reward/angle_success"], 5.0 * success * (np.arange(N) < 2))
    # No path walked: spl = success; soft spl from the start distance d_0 kept in the episode.
    np.testing.assert_allclose(out.metrics["spl"], success)
    d0 = np.asarray(start.metrics["distance_to_goal"])
    np.testing.assert_allclose(out.metrics["soft_spl"], np.maximum(0, 1 - d / d0), atol=0.01)
    np.testing.assert_array_equal(out.info["steps"], 0)


def test_the_expert_action_walks_to_the_goal(world):
    """Following obs['expert_action'] for 120 steps (time limit 200) finishes episodes by STOP and
    succeeds in nearly all of them; its forward steps never collide, and it never tilts."""
    env = world["env"]
    env = NavEnv(env.houses, env.source, reward_type="psl", task=TaskConfig(max_steps=200), camera=env.camera,
                 render_options=env.render_options, expert_action=True)
    assert "expert_action" not in world["env"].observation_size and env.observation_size["expert_action"] == ()

    @jax.jit
    def follow(key):
        def step(s, _):
            a = s.obs["expert_action"]
            nxt = env.step_batch(s, a)
            return nxt, (a, nxt.done, nxt.metrics["success"], nxt.info["collided"], nxt.info["truncation"])
        return jax.lax.scan(step, env.reset_batch(jax.random.split(key, N)), None, length=120)[1]

    action, done, success, collided, truncated = (np.asarray(x) for x in follow(jax.random.key(3)))
    done = done > 0
    assert done.sum() >= 2 * N and not truncated.any()
    assert success[done].mean() >= 0.95
    assert not collided[action == MOVE_FORWARD].any()
    assert set(np.unique(action)) <= {STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT}


def test_reward_type_reaches_the_angle(world, start):
    env = world["env"]
    zson = NavEnv(env.houses, env.source, reward_type="zson", task=TASK, camera=env.camera)
    ep = jax.tree.map(lambda x: x[0], start.episode).replace(goal_yaw=0.4, goal_pitch=math.radians(-30.0))
    assert float(env._angle(0.4, ep)) == pytest.approx(0.0, abs=1e-6)
    # zson: the body (yaw 0.4, never pitched) against the goal view's full orientation
    assert float(zson._angle(0.4, ep)) == pytest.approx(math.radians(30.0), abs=1e-5)


def test_bad_inputs_name_the_field(world):
    env = world["env"]
    gv, space = world["gv"], world["space"]
    with pytest.raises(ValueError, match="reward_type"):
        NavEnv(env.houses, env.source, reward_type="exact")
    with pytest.raises(ValueError, match="goal_views.embedding"):
        NavEnv(env.houses, ImageNavSampler(space, gv.replace(embedding=gv.embedding[:, :2])))
    with pytest.raises(ValueError, match="goal_views.pitch"):
        NavEnv(env.houses, ImageNavSampler(space, gv.replace(pitch=gv.pitch[..., :1])))
    valid = np.array(gv.valid)
    valid[1, 2] = False
    with pytest.raises(ValueError, match="house 1 goal 2"):
        NavEnv(env.houses, ImageNavSampler(space, gv.replace(valid=valid)))
    assert isinstance(gv, GoalViews)


def test_house_curriculum_draws_from_the_open_houses_only(world):
    """`with_curriculum_stage(k)` (a curriculum stage) samples houses 0..k-1 only; 0 opens both."""
    env = world["env"]
    keys = jax.random.split(jax.random.key(3), 256)
    houses = {k: np.asarray(jax.jit(jax.vmap(lambda key, e=env.with_curriculum_stage(k): e.source.sample(key, TASK).house))(keys))
              for k in (1, 0)}
    assert set(houses[1].tolist()) == {0}
    assert set(houses[0].tolist()) == {0, 1}
    assert env.source.num_open == 0 and env.with_curriculum_stage(1).houses is env.houses  # a copy; arrays shared
    with pytest.raises(ValueError, match="num_open = 3"):
        env.with_curriculum_stage(3)


def test_goal_curriculum_draws_from_the_open_goals_only(world):
    """`with_curriculum_stage(0, g)` samples each house's pool goals 0..g-1 only, every start still in
    the task's geodesic range; 0 opens every goal; g above the pool raises."""
    env = world["env"]
    num_goals = env.source.space.num_goals
    keys = jax.random.split(jax.random.key(4), 512)
    draw = lambda e: jax.jit(jax.vmap(lambda key: e.source.sample(key, TASK)))(keys)  # noqa: E731
    few, every = draw(env.with_curriculum_stage(0, 2)), draw(env.with_curriculum_stage(0, 0))
    assert set(np.asarray(few.goal).tolist()) == {0, 1}
    assert set(np.asarray(every.goal).tolist()) == set(range(num_goals))
    d = np.asarray(jax.vmap(env.source.distance)(few.house, few.goal, few.xy))
    assert np.all((d >= TASK.min_geodesic - 1e-3) & (d <= TASK.max_geodesic + 1e-3))
    with pytest.raises(ValueError, match=f"open_goals = {num_goals + 1}"):
        env.with_curriculum_stage(0, num_goals + 1)


def test_distance_curriculum_draws_near_starts_only(world):
    """`with_curriculum_stage(0, 0, r)` draws starts within [task.min_geodesic, r] m of their goal
    (the geodesic, as `source.distance` measures it), from every house; r outside
    (min_geodesic, max_geodesic] raises."""
    env = world["env"].replace(task=TASK)
    r = TASK.min_geodesic + 0.5
    keys = jax.random.split(jax.random.key(5), 512)
    near = jax.jit(jax.vmap(lambda key, e=env.with_curriculum_stage(0, 0, r): e.source.sample(key, e.task)))(keys)
    d = np.asarray(jax.vmap(env.source.distance)(near.house, near.goal, near.xy))
    inside = (d >= TASK.min_geodesic - 0.05) & (d <= r + 0.05)   # one 5 cm cell: lookup between cell centres
    # a start whose 64 tries all miss the narrow band is the try nearest to it (sample_imagenav_episode)
    assert inside.mean() >= 0.99 and d.max() < r + 0.25 and d.max() > TASK.min_geodesic + 0.25
    assert set(np.asarray(near.house).tolist()) == {0, 1}
    assert env.with_curriculum_stage(0, 0, r).task.max_geodesic == r and env.task.max_geodesic == TASK.max_geodesic
    for bad in (TASK.min_geodesic, TASK.max_geodesic + 1.0):
        with pytest.raises(ValueError, match="curriculum max_geodesic"):
            env.with_curriculum_stage(0, 0, bad)


def test_goal_rgb_flag_and_brax_wrapper_shapes(world):
    """Traced, not compiled: the goal_rgb observation and brax's VmapWrapper composition."""
    from brax.envs.wrappers.training import VmapWrapper

    env = world["env"]
    with_goal = NavEnv(env.houses, env.source, task=TASK, camera=env.camera, goal_rgb=True)
    s = jax.eval_shape(with_goal.reset, jax.random.key(0))
    chex.assert_shape(s.obs["goal_rgb"], (SIZE, SIZE, 3))
    chex.assert_type(s.obs["goal_rgb"], jnp.uint8)
    assert {k: v.shape for k, v in s.obs.items()} == with_goal.observation_size
    batched = jax.eval_shape(VmapWrapper(env, batch_size=N).reset, jax.random.key(0))
    chex.assert_shape(batched.obs["rgb"], (N, SIZE, SIZE, 3))
    chex.assert_shape(batched.done, (N,))
    assert env.action_size == 6


def _as_dataset(world, state) -> DatasetEpisodes:
    """The episodes the training sampler drew in `state`, as a fixed dataset: the same houses,
    starts, goal distance fields, goal embeddings and goal views, the task's success radius."""
    ep, space = state.episode, world["env"].source.space
    ev = episodes.EvalEpisodes(
        house=ep.house, start_xy=state.agent_xy, start_yaw=state.agent_yaw, geodesic=ep.distance,
        field_idx=jnp.arange(N), goal_field=space.goal_field[ep.house, ep.goal], origin=space.origin,
        goal_xy=ep.goal_xy, camera_position=jnp.zeros((N, 3)), camera_yaw=ep.goal_yaw, camera_pitch=ep.goal_pitch,
        camera_hfov_deg=jnp.full((N,), 90.0), cell=space.cell)
    return DatasetEpisodes(ev, state.obs["goal"], None, jnp.full((N,), TASK.success_distance, jnp.float32))


def test_training_and_evaluation_paths_agree(world, start):
    """The sampler's episodes replayed as a dataset under FreezeDone (evaluation's path) with the
    same actions: identical observations, rewards, metrics and poses up to each episode's end;
    after it, training has reset while evaluation keeps the final state."""
    env = world["env"]
    data = _as_dataset(world, start)
    ev_env = FreezeDone(NavEnv(env.houses, data, reward_type=env.reward_type, task=TASK, camera=env.camera,
                               render_options=env.render_options))
    ev_reset, ev_step = jax.jit(FreezeDone.reset_batch), jax.jit(FreezeDone.step_batch)
    ev = ev_reset(ev_env, jax.random.split(jax.random.key(5), N), data.episode(jnp.arange(N)))
    compared = ("agent_xy", "agent_yaw", "camera_pitch", "reward", "done", "obs", "metrics")

    def same(a, b, rows, what):
        for name in compared:
            for x, y in zip(jax.tree.leaves(getattr(a, name)), jax.tree.leaves(getattr(b, name))):
                np.testing.assert_array_equal(np.asarray(x)[rows], np.asarray(y)[rows], err_msg=f"{what} {name}")

    same(start, ev, np.arange(N), "reset")
    rng = np.random.default_rng(0)
    train, running, ends = start, np.ones(N, bool), []
    for t in range(MAX_STEPS + 2):
        actions = jnp.asarray(rng.choice(6, N, p=[0.06, 0.5, 0.12, 0.12, 0.1, 0.1]), jnp.int32)
        train, before = world["step"](train, actions), ev
        ev = ev_step(ev_env, ev, actions)
        done = running & (np.asarray(train.done) > 0)
        for name in ("truncation", "collided"):
            np.testing.assert_array_equal(train.info[name][running], ev.info[name][running], err_msg=f"step {t} {name}")
        np.testing.assert_array_equal(np.asarray(ev.info["steps"])[done], t + 1)  # not reset to 0
        same(train, ev, running & ~done, f"step {t}")  # a finished episode's obs and pose: reset in training
        for name in ("reward", "done", "metrics"):
            for x, y in zip(jax.tree.leaves(getattr(train, name)), jax.tree.leaves(getattr(ev, name))):
                np.testing.assert_array_equal(np.asarray(x)[running], np.asarray(y)[running], err_msg=f"step {t} {name}")
        same(before, ev, ~running, f"frozen at step {t}")
        ends += [(t, "stop" if np.asarray(train.info["truncation"])[i] == 0 else "time") for i in np.flatnonzero(done)]
        running &= ~done
    assert not running.any()
    assert {"stop", "time"} <= {kind for _, kind in ends}
