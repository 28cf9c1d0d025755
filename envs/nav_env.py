"""ImageNav environment: pure `reset(key)` / `step(state, action)` over a stacked set of houses.

One `NavEnv` serves S houses at once: the renderer's packed primitives, MJX collision geoms and the
episode space (goal pool with geodesic distance fields) are stacked over houses and gathered by
the episode's house index, so one compiled program runs every house. `reset` and `step` act on
ONE environment; batch them with `jax.vmap(env.reset)(keys)` and `jax.vmap(env.step)(states,
actions)` (PureJaxRL style) or brax's `VmapWrapper` (NavEnv is a `brax.envs.base.Env`).
`reset_batch` / `step_batch` give the same states for a batch but call the renderer once for the
whole batch, which lets it cull primitives per batch (under vmap its `lax.cond` runs both
branches): use them in training loops.

Episode handling lives inside `step`, so one render per step suffices:
- time limit: `done` = terminated (STOP called) or truncated (`TaskConfig.max_steps` reached);
  `info["truncation"]` = 1 only for the time limit (brax's EpisodeWrapper convention).
- automatic reset (brax's AutoReset convention): when a step ends an episode, its `reward`, `done`
  and `metrics` belong to the finished episode, while the pose, `obs` and `info["steps"]` (0) are
  already those of a freshly sampled episode (new house, start and goal). brax's own
  AutoResetWrapper does not fit: it replays one stored first state per environment forever, and
  rendering a fresh episode's observation after the step would cost a second render per step.
  The terminal observation is not kept: a trainer bootstraps a truncated step from what it has
  (e.g. the value of the step's own observation).
- `metrics` hold habitat's running measures after each step (success, spl, soft_spl,
  distance_to_goal, num_steps, collisions) and the step's reward terms (`reward/<term>`); on a
  step with `done` they are the finished episode's result: average them over done steps.

Goals: the caller supplies a goal-view table (`GoalViews`) for every pool goal of every house,
e.g. the goal-view store's kept views with their CLIP embeddings (envs never imports the method).
Each episode draws one valid view of its goal, uniformly (the paper gives an episode 4 of the 10
kept views and its goal sensor shows one: each kept view has the same 1/10 chance either way, so
we draw that view directly); the view's embedding is `obs["goal"]`, and its
yaw/pitch is the goal orientation of the reward (ZSON: full rotation; PSL: yaw only).

Observations: `rgb` (H, W, 3) uint8 (4x less rollout memory than float32; the renderer's [0, 1]
floats rounded), `depth` (H, W, 1) float32 metres (z-depth, `max_depth` where nothing is hit),
`goal` (D,) float32 goal-view embedding, and with `goal_rgb=True` also `goal_rgb` (H, W, 3) uint8,
the goal view rendered at HFOV 90 (ZSON's goal camera); that costs a second render every step.
"""
from __future__ import annotations

from typing import Any

import brax.envs.base
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from envs import episodes, metrics, mjcf, physics, render, rewards
from envs.config import GOAL_VIEW_HFOV_DEG, AgentConfig, CameraConfig, TaskConfig
from envs.episodes import EpisodeSpace
from envs.physics import (  # noqa: F401  (re-exported: the action codes NavEnv takes)
    LOOK_DOWN, LOOK_UP, MOVE_FORWARD, NUM_ACTIONS, STOP, TURN_LEFT, TURN_RIGHT)
from envs.scene import PackedScene, Scene, stack_scenes


@flax.struct.dataclass
class GoalViews:
    """Goal views per house and pool goal: S houses, G goals, V stored views, D embedding size.

    embedding (S, G, V, D) float16/32; yaw, pitch (S, G, V) float32 radians of each view's camera
    (at the goal point, camera height); valid (S, G, V) bool (padding views are False).
    """

    embedding: Any
    yaw: Any
    pitch: Any
    valid: Any


@flax.struct.dataclass
class Houses:
    """Everything NavEnv gathers per house, stacked over S houses.

    packed: the renderer's PackedScene (leading S axis); geoms: physics' per-house collision
    geoms (leading S axis); space: the episode space (goal pool, distance fields, start cells).
    """

    packed: PackedScene
    geoms: Any
    space: EpisodeSpace

    @property
    def num_houses(self) -> int:
        return int(np.shape(self.packed.kind)[0])

    @property
    def num_goals(self) -> int:
        return int(np.shape(self.space.goal_xy)[1])


def build_houses(scenes: list[Scene], num_goals: int, *, seed: int = 0, max_primitives: int | None = None,
                 max_geoms: int | None = None, task: TaskConfig = TaskConfig(),
                 agent: AgentConfig = AgentConfig()) -> Houses:
    """Stack `scenes` for NavEnv (host work: occupancy grids, geodesic fields, proxies).

    max_primitives / max_geoms: padding budgets of the renderer's primitives and the collision
    proxies (default: the largest house's counts, at least physics.DEFAULT_SLOTS proxies);
    num_goals pool goals per house (`episodes.goal_pool`, rng seeded by (seed, house seed)).
    """
    if not scenes:
        raise ValueError("build_houses: no scenes")
    if max_geoms is None:
        max_geoms = max(physics.DEFAULT_SLOTS, max(len(mjcf.collision_proxies(s, agent)) for s in scenes))
    return Houses(packed=stack_scenes(scenes, max_primitives),
                  geoms=physics.build_world_geoms(scenes, max_geoms, agent),
                  space=episodes.build_episode_space(scenes, num_goals, seed, task, agent))


@flax.struct.dataclass
class Episode:
    """The current episode of one environment.

    house, goal, view: int32 indices (house in [0, S), pool goal, stored view); goal_xy (2,) m;
    goal_yaw, goal_pitch (rad) of the goal view; distance, angle: d_t (m) and theta_t (rad) at the
    current pose, the d_{t-1}, theta_{t-1} of the next reward; stats: metrics' EpisodeStats.
    """

    house: Any
    goal: Any
    view: Any
    goal_xy: Any
    goal_yaw: Any
    goal_pitch: Any
    distance: Any
    angle: Any
    stats: metrics.EpisodeStats


@flax.struct.dataclass
class State:
    """One environment (brax's State fields plus the pose and the episode).

    agent_xy (2,) m; agent_yaw (rad, from +x towards +y); camera_pitch (rad, > 0 looks up);
    obs: dict (module docstring); reward, done: float32 (); metrics: dict of float32 ();
    info: {"truncation", "collided" (float32 ()), "steps" (int32 (), of the current episode)};
    episode: Episode; rng: the key for the next automatic reset.
    """

    agent_xy: Any
    agent_yaw: Any
    camera_pitch: Any
    obs: dict
    reward: Any
    done: Any
    metrics: dict
    info: dict
    episode: Episode
    rng: Any


def random_goal_views(houses: Houses, num_views: int, dim: int, seed: int = 0) -> GoalViews:
    """A goal-view table with random unit embeddings (float16), for tests and benchmarks that run
    without a VLM. Views of a goal: a random base yaw plus `num_views` evenly spaced offsets (ZSON's
    plain store: 4 views, 90 deg apart), pitch 0, all valid."""
    rng = np.random.default_rng(seed)
    s, g = houses.num_houses, houses.num_goals
    emb = rng.standard_normal((s, g, num_views, dim)).astype(np.float32)
    emb /= np.linalg.norm(emb, axis=-1, keepdims=True)
    yaw = rng.uniform(-np.pi, np.pi, (s, g, 1)) + 2 * np.pi * np.arange(num_views) / num_views
    yaw = np.mod(yaw + np.pi, 2 * np.pi) - np.pi
    return GoalViews(embedding=emb.astype(np.float16), yaw=yaw.astype(np.float32),
                     pitch=np.zeros((s, g, num_views), np.float32), valid=np.ones((s, g, num_views), bool))


def check_goal_views(goal_views: GoalViews, num_houses: int, num_goals: int) -> None:
    """Raise ValueError naming the field (or house and goal) if the table does not fit the pool."""
    emb = np.shape(goal_views.embedding)
    if len(emb) != 4 or emb[:2] != (num_houses, num_goals):
        raise ValueError(f"goal_views.embedding has shape {emb}: expected (S={num_houses}, G={num_goals}, V, D)")
    for name in ("yaw", "pitch", "valid"):
        shape = np.shape(getattr(goal_views, name))
        if shape != emb[:3]:
            raise ValueError(f"goal_views.{name} has shape {shape}: expected {emb[:3]} like the embeddings")
    valid = np.asarray(goal_views.valid, bool)
    empty = np.argwhere(~valid.any(-1))
    if len(empty):
        s, g = empty[0]
        raise ValueError(f"goal_views.valid: house {s} goal {g} has no valid view")
    for name in ("embedding", "yaw", "pitch"):
        if not np.all(np.isfinite(np.asarray(getattr(goal_views, name), np.float32)[valid])):
            raise ValueError(f"goal_views.{name} has non-finite values in valid views")


def _to_uint8(rgb):
    return jnp.round(jnp.clip(rgb, 0.0, 1.0) * 255.0).astype(jnp.uint8)


def _where(cond, a, b):
    return jax.tree.map(lambda x, y: jnp.where(cond, x, y), a, b)


@jax.tree_util.register_pytree_node_class
class NavEnv(brax.envs.base.Env):
    """ImageNav over a stacked house set (module docstring). Pure and jittable; one environment
    per call (vmap to batch).

    NavEnv is a pytree whose leaves are the house arrays, the goal-view table and the MJX model:
    pass it as an argument of the jitted function (`jax.jit(NavEnv.step_batch)(env, states,
    actions)`) so that a large house set is an input of the compiled program; closed over, jit
    embeds every array in the program as a constant.

    houses: `Houses` for S houses; goal_views: `GoalViews` for their pool goals;
    reward_type: 'zson' (full camera rotation) or 'psl' (yaw only, paper Eq. 2);
    goal_rgb: also render the goal view as `obs["goal_rgb"]`; collision_slots: proxies MJX
    checks per step (physics.make_template); render_options: method / tile / k / chunk for
    `render.render_batch` (its defaults when None).
    """

    def __init__(self, houses: Houses, goal_views: GoalViews, *, reward_type: str = "psl",
                 task: TaskConfig = TaskConfig(), agent: AgentConfig = AgentConfig(),
                 camera: CameraConfig = CameraConfig(), goal_rgb: bool = False,
                 collision_slots: int = physics.DEFAULT_SLOTS, render_options: dict | None = None):
        self.reward_type = rewards.check_reward_type(reward_type)
        check_goal_views(goal_views, houses.num_houses, houses.num_goals)
        self.houses = jax.tree.map(jnp.asarray, houses)
        self.goal_views = jax.tree.map(jnp.asarray, goal_views)
        self.task, self.agent, self.camera, self.goal_rgb = task, agent, camera, goal_rgb
        _, self.mjx_model = physics.make_template(collision_slots, agent)
        self.render_options = dict(render_options or {})

    def tree_flatten(self):
        static = (self.reward_type, self.task, self.agent, self.camera, self.goal_rgb,
                  tuple(sorted(self.render_options.items())))
        return (self.houses, self.goal_views, self.mjx_model), static

    @classmethod
    def tree_unflatten(cls, static, leaves):
        env = object.__new__(cls)
        env.houses, env.goal_views, env.mjx_model = leaves
        env.reward_type, env.task, env.agent, env.camera, env.goal_rgb, options = static
        env.render_options = dict(options)
        return env

    # -- brax Env interface ----------------------------------------------------------------------
    @property
    def observation_size(self) -> dict:
        h, w = self.camera.height, self.camera.width
        size = {"rgb": (h, w, 3), "depth": (h, w, 1), "goal": (int(self.goal_views.embedding.shape[-1]),)}
        if self.goal_rgb:
            size["goal_rgb"] = (h, w, 3)
        return size

    @property
    def action_size(self) -> int:
        """Number of discrete actions (STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT, LOOK_UP, LOOK_DOWN)."""
        return NUM_ACTIONS

    @property
    def backend(self) -> str:
        return "mjx"

    # -- pieces ----------------------------------------------------------------------------------
    def _distance(self, house, goal, xy):
        return episodes.distance_to_goal(self.houses.space, house, goal, xy)

    def _angle(self, yaw, episode: Episode):
        return rewards.angle_to_goal(self.reward_type, yaw, episode.goal_yaw, episode.goal_pitch)

    def _new_episode(self, key):
        """Sample a house, a start pose and a goal view: (xy, yaw, pitch, Episode)."""
        k_house, k_episode, k_view = jax.random.split(key, 3)
        house = jax.random.randint(k_house, (), 0, self.houses.num_houses)
        xy, yaw, goal, _ = episodes.sample_imagenav_episode(k_episode, self.houses.space, house,
                                                            self.task.min_geodesic, self.task.max_geodesic)
        gv = self.goal_views
        view = jax.random.categorical(k_view, jnp.where(gv.valid[house, goal], 0.0, -jnp.inf))
        pitch = jnp.zeros((), jnp.float32)
        goal_yaw, goal_pitch = gv.yaw[house, goal, view], gv.pitch[house, goal, view]
        distance = self._distance(house, goal, xy)
        angle = rewards.angle_to_goal(self.reward_type, yaw, goal_yaw, goal_pitch)
        episode = Episode(house=house, goal=goal, view=view, goal_xy=self.houses.space.goal_xy[house, goal],
                          goal_yaw=goal_yaw, goal_pitch=goal_pitch, distance=distance, angle=angle,
                          stats=metrics.EpisodeStats.start(distance))
        return xy, yaw, pitch, episode

    def _render_batch(self, house, xy, yaw, pitch, hfov_deg: float):
        position = jnp.concatenate([xy, jnp.full(xy.shape[:-1] + (1,), self.agent.camera_height, xy.dtype)], -1)
        return render.render_batch(self.houses.packed, house, position, yaw, pitch, height=self.camera.height,
                                   width=self.camera.width, hfov_deg=hfov_deg, max_depth=self.camera.max_depth,
                                   **self.render_options)

    def _observe_batch(self, state: State) -> State:
        """Fill `obs` of a batch of states (leading axis B) with one batched render."""
        ep = state.episode
        rgb, depth = self._render_batch(ep.house, state.agent_xy, state.agent_yaw, state.camera_pitch,
                                        self.camera.hfov_deg)
        obs = {"rgb": _to_uint8(rgb), "depth": depth[..., None],
               "goal": self.goal_views.embedding[ep.house, ep.goal, ep.view].astype(jnp.float32)}
        if self.goal_rgb:
            goal_rgb, _ = self._render_batch(ep.house, ep.goal_xy, ep.goal_yaw, ep.goal_pitch, GOAL_VIEW_HFOV_DEG)
            obs["goal_rgb"] = _to_uint8(goal_rgb)
        return state.replace(obs=obs)

    def _observe(self, state: State) -> State:
        """`_observe_batch` for one state (a batch of one)."""
        batch = self._observe_batch(jax.tree.map(lambda x: x[None], state))
        return jax.tree.map(lambda x: x[0], batch)

    def _reset_state(self, rng) -> State:
        """A fresh episode without its observation (obs = {})."""
        rng, key = jax.random.split(rng)
        xy, yaw, pitch, episode = self._new_episode(key)
        zero = jnp.zeros((), jnp.float32)
        nav = metrics.navigation_metrics(episode.stats, False, episode.distance, self.task.success_distance)
        return State(
            agent_xy=xy, agent_yaw=yaw, camera_pitch=pitch, obs={},
            reward=zero, done=zero, metrics={**nav, **{f"reward/{t}": zero for t in rewards.REWARD_TERMS}},
            info={"truncation": zero, "collided": zero, "steps": jnp.zeros((), jnp.int32)},
            episode=episode, rng=rng)

    def _advance(self, state: State, action) -> State:
        """One action of one environment, with its reward, metrics and automatic reset; obs = {}."""
        ep = state.episode
        action = jnp.asarray(action, jnp.int32)
        geoms = jax.tree.map(lambda a: a[ep.house], self.houses.geoms)
        pose = physics.AgentPose(xy=state.agent_xy, yaw=state.agent_yaw, pitch=state.camera_pitch)
        pose, collided = physics.move_agent(self.mjx_model, geoms, pose, action, self.agent)
        distance = self._distance(ep.house, ep.goal, pose.xy)
        angle = self._angle(pose.yaw, ep)
        stop = action == STOP
        reward, terms = rewards.imagenav_reward(self.task, stop, distance, ep.distance, angle, ep.angle)
        stats = ep.stats.update(state.agent_xy, pose.xy, collided)
        nav = metrics.navigation_metrics(stats, stop, distance, self.task.success_distance)
        steps = state.info["steps"] + 1
        truncated = jnp.logical_and(steps >= self.task.max_steps, ~stop)
        done = jnp.logical_or(stop, truncated)

        rng, key = jax.random.split(state.rng)
        continued = (pose.xy, pose.yaw, pose.pitch, ep.replace(distance=distance, angle=angle, stats=stats))
        xy, yaw, pitch, episode = _where(done, self._new_episode(key), continued)
        return State(
            agent_xy=xy, agent_yaw=yaw, camera_pitch=pitch, obs={}, reward=reward, done=done.astype(jnp.float32),
            metrics={**nav, **{f"reward/{t}": v for t, v in terms.items()}},
            info={"truncation": truncated.astype(jnp.float32), "collided": jnp.asarray(collided, jnp.float32),
                  "steps": jnp.where(done, 0, steps).astype(jnp.int32)},
            episode=episode, rng=rng)

    # -- reset / step ----------------------------------------------------------------------------
    def reset(self, rng) -> State:
        """A fresh episode of one environment; `rng` a PRNG key. Metrics are their values before
        any action; reward/<term> are 0."""
        return self._observe(self._reset_state(rng))

    def step(self, state: State, action) -> State:
        """Apply `action` (int (), STOP .. LOOK_DOWN) to one environment, score it, and start a new
        episode if it ended one (module docstring)."""
        return self._observe(self._advance(state, action))

    def reset_batch(self, rngs) -> State:
        """`jax.vmap(reset)(rngs)` for keys (B, ...), rendering the batch in one renderer call."""
        return self._observe_batch(jax.vmap(self._reset_state)(rngs))

    def step_batch(self, states: State, actions) -> State:
        """`jax.vmap(step)(states, actions)` with one batched render: the same states, faster when
        the renderer culls per batch (a vmapped `lax.cond` runs both of its branches)."""
        return self._observe_batch(jax.vmap(self._advance)(states, actions))
