"""Navigation environment: pure `reset(key)` / `step(state, action)` over a stacked set of houses,
for training and evaluation alike.

One `NavEnv` serves S houses at once: the renderer's packed primitives and MJX collision geoms are
stacked over houses and gathered by the episode's house index, so one compiled program runs every
house. Episodes come from a source:
- `ImageNavSampler` (training): ImageNav episodes drawn on device from an episode space (goal pool
  with geodesic distance fields) and a goal-view table;
- `DatasetEpisodes` (evaluation): fixed episodes of a dataset (start pose, goal embedding or image,
  distance field to every goal point, success radius), started with
  `reset_batch(rngs, source.episode(indices))` and run under `FreezeDone`, which turns automatic
  resets off and keeps each finished episode's final state and metrics. `reset` and `step` act on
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

Training goals: the caller supplies a goal-view table (`GoalViews`) for every pool goal of every house,
e.g. the goal-view store's kept views with their CLIP embeddings (envs never imports the method).
Each episode draws one valid view of its goal, uniformly (the paper gives an episode 4 of the 10
kept views and its goal sensor shows one: each kept view has the same 1/10 chance either way, so
we draw that view directly); the view's embedding is `obs["goal"]`, and its
yaw/pitch is the goal orientation of the reward (ZSON: full rotation; PSL: yaw only).

Observations: `rgb` (H, W, 3) uint8 (4x less rollout memory than float32; the renderer's [0, 1]
floats rounded), `depth` (H, W, 1) float32 metres (z-depth, `max_depth` where nothing is hit),
`goal` (D,) float32 goal-view embedding, `pointgoal` (3,) float32, the goal point in the
agent's frame (`pointgoal`; privileged: a diagnostic oracle may read it, an auxiliary loss may
predict it), with `expert_action=True` also `expert_action` () int32, a teacher's action
greedy on the geodesic field (`NavEnv._expert_action`; privileged too: only a training loss may
read it), and with `goal_rgb=True` also `goal_rgb` (H, W, 3) uint8, the goal view rendered at
HFOV 90 (ZSON's goal camera; a second render every step) or, from a dataset, its stored goal image.
"""
from __future__ import annotations

import copy
import dataclasses
import math
from typing import Any

import brax.envs.base
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from envs import episodes, goal_pools, metrics, mjcf, physics, render, rewards
from envs.config import GOAL_VIEW_HFOV_DEG, AgentConfig, CameraConfig, TaskConfig
from envs.episodes import EvalEpisodes
from envs.goal_pools import EpisodeSpace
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
    """The world NavEnv gathers per house, stacked over S houses.

    packed: the renderer's PackedScene (leading S axis); geoms: physics' per-house collision
    geoms (leading S axis).
    """

    packed: PackedScene
    geoms: Any

    @property
    def num_houses(self) -> int:
        return int(np.shape(self.packed.kind)[0])


def build_houses(scenes: list[Scene], *, max_primitives: int | None = None, max_geoms: int | None = None,
                 agent: AgentConfig = AgentConfig()) -> Houses:
    """Stack `scenes` for NavEnv (host work: packing, collision proxies).

    max_primitives / max_geoms: padding budgets of the renderer's primitives and the collision
    proxies (default: the largest house's counts, at least physics.DEFAULT_SLOTS proxies).
    """
    if not scenes:
        raise ValueError("build_houses: no scenes")
    if max_geoms is None:
        max_geoms = max(physics.DEFAULT_SLOTS, max(len(mjcf.collision_proxies(s, agent)) for s in scenes))
    return Houses(packed=stack_scenes(scenes, max_primitives),
                  geoms=physics.build_world_geoms(scenes, max_geoms, agent))


@flax.struct.dataclass
class EpisodeStart:
    """Where an episode starts and what it seeks, as an episode source gives it (one episode, or a
    leading batch axis). house, goal, view: int32 (goal indexes the source's goals: a pool goal of
    the house, or a dataset episode); xy (2,) m and yaw (rad) of the start; goal_xy (2,) m;
    goal_yaw, goal_pitch (rad) of the goal view (the reward's goal orientation)."""

    house: Any
    goal: Any
    view: Any
    xy: Any
    yaw: Any
    goal_xy: Any
    goal_yaw: Any
    goal_pitch: Any


@flax.struct.dataclass
class ImageNavSampler:
    """Training's episode source: ImageNav episodes drawn on device (module docstring).

    space: the houses' EpisodeSpace (goal pool, distance fields, start cells); goal_views: the
    goal-view table of its pool goals; num_open: episodes are drawn from houses 0..num_open-1
    only (a curriculum stage; static, so a new stage is a new program), 0 for all S houses;
    open_goals: likewise from each house's pool goals 0..open_goals-1 only, 0 for all G.
    """

    space: EpisodeSpace
    goal_views: GoalViews
    num_open: int = flax.struct.field(pytree_node=False, default=0)
    open_goals: int = flax.struct.field(pytree_node=False, default=0)

    def check(self, num_houses: int) -> None:
        if self.space.num_houses != num_houses:
            raise ValueError(f"the episode space has {self.space.num_houses} houses, the world {num_houses}")
        if not 0 <= self.num_open <= num_houses:
            raise ValueError(f"ImageNavSampler.num_open = {self.num_open}: must be in [0, {num_houses}] "
                             f"(0 opens every house)")
        if not 0 <= self.open_goals <= self.space.num_goals:
            raise ValueError(f"ImageNavSampler.open_goals = {self.open_goals}: must be in [0, {self.space.num_goals}] "
                             f"(0 opens every pool goal)")
        check_goal_views(self.goal_views, num_houses, self.space.num_goals)

    @property
    def goal_dim(self) -> int:
        return int(self.goal_views.embedding.shape[-1])

    def sample(self, key, task: TaskConfig) -> EpisodeStart:
        """An open house, a start pose in the task's geodesic range and one valid view of a pool goal."""
        k_house, k_episode, k_view = jax.random.split(key, 3)
        house = jax.random.randint(k_house, (), 0, self.num_open or self.space.num_houses)
        xy, yaw, goal, _ = goal_pools.sample_imagenav_episode(k_episode, self.space, house, task.min_geodesic,
                                                            task.max_geodesic, num_open_goals=self.open_goals)
        gv = self.goal_views
        view = jax.random.categorical(k_view, jnp.where(gv.valid[house, goal], 0.0, -jnp.inf))
        return EpisodeStart(house=house, goal=goal, view=view, xy=xy, yaw=yaw, goal_xy=self.space.goal_xy[house, goal],
                            goal_yaw=gv.yaw[house, goal, view], goal_pitch=gv.pitch[house, goal, view])

    def distance(self, house, goal, xy):
        """Geodesic distance (m) from xy (..., 2) to the pool goal."""
        return goal_pools.distance_to_goal(self.space, house, goal, xy)

    def goal_embedding(self, house, goal, view):
        """The goal view's embedding (..., D) float32."""
        return self.goal_views.embedding[house, goal, view].astype(jnp.float32)

    def goal_image(self, goal):
        """None: NavEnv renders the goal view."""
        return None

    def success_distance(self, goal, task: TaskConfig):
        return task.success_distance


@flax.struct.dataclass
class DatasetEpisodes:
    """Evaluation's episode source: E fixed episodes (a loaded dataset, `episodes.build_eval_episodes`).

    episodes: EvalEpisodes (starts, distance fields to every goal point of each episode: one goal
    position for ImageNav, all viewpoints of the goal objects for ObjectNav / InstanceNav, goal
    cameras); goal (E, D) float32 goal embeddings; goal_rgb (E, H, W, 3) uint8 goal images or
    None; success_distance (E,) m (1.0 ImageNav, 0.1 ObjectNav / InstanceNav). The success
    metric uses it; the reward keeps `TaskConfig.success_distance` (evaluation reads metrics only).
    """

    episodes: EvalEpisodes
    goal: Any
    goal_rgb: Any
    success_radius: Any

    @property
    def num_episodes(self) -> int:
        return int(np.shape(self.goal)[0])

    def check(self, num_houses: int) -> None:
        e = self.num_episodes
        if np.ndim(self.goal) != 2:
            raise ValueError(f"goal embeddings have shape {np.shape(self.goal)}: expected ({e}, D)")
        for name, arr in (("episodes.house", self.episodes.house), ("success_distance", self.success_radius)):
            if np.shape(arr) != (e,):
                raise ValueError(f"{name} has shape {np.shape(arr)}: expected ({e},) like the goal embeddings")
        if self.goal_rgb is not None and np.shape(self.goal_rgb)[0] != e:
            raise ValueError(f"goal_rgb has shape {np.shape(self.goal_rgb)}: expected ({e}, H, W, 3)")
        if e and int(np.max(self.episodes.house)) >= num_houses:
            raise ValueError(f"episodes use house {int(np.max(self.episodes.house))}; the world has {num_houses}")

    @property
    def goal_dim(self) -> int:
        return int(np.shape(self.goal)[-1])

    def episode(self, index) -> EpisodeStart:
        """Episode(s) `index` (int32 (), or (B,) for a batch) as dataset starts (camera level)."""
        ev = self.episodes
        zero = jnp.zeros_like(index)
        return EpisodeStart(house=ev.house[index], goal=index, view=zero, xy=ev.start_xy[index],
                            yaw=ev.start_yaw[index], goal_xy=ev.goal_xy[index], goal_yaw=ev.camera_yaw[index],
                            goal_pitch=ev.camera_pitch[index])

    def sample(self, key, task: TaskConfig) -> EpisodeStart:
        """A uniformly drawn episode (automatic resets over a dataset)."""
        return self.episode(jax.random.randint(key, (), 0, self.num_episodes))

    def distance(self, house, goal, xy):
        """Geodesic distance (m) from xy (..., 2) to episode `goal`'s nearest goal point."""
        return episodes.eval_distance(self.episodes, goal, xy)

    def goal_embedding(self, house, goal, view):
        return self.goal[goal]

    def goal_image(self, goal):
        """The episode's goal image (..., H, W, 3) uint8, or None when the dataset has none."""
        return None if self.goal_rgb is None else self.goal_rgb[goal]

    def success_distance(self, goal, task: TaskConfig):
        return self.success_radius[goal]


@flax.struct.dataclass
class Episode:
    """The current episode of one environment.

    house, goal, view: int32 indices (house in [0, S), the source's goal: pool goal or dataset
    episode, stored view); goal_xy (2,) m;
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


def random_goal_views(space: EpisodeSpace, num_views: int, dim: int, seed: int = 0) -> GoalViews:
    """A goal-view table with random unit embeddings (float16), for tests and benchmarks that run
    without a VLM. Views of a goal: a random base yaw plus `num_views` evenly spaced offsets (ZSON's
    plain store: 4 views, 90 deg apart), pitch 0, all valid."""
    rng = np.random.default_rng(seed)
    s, g = space.num_houses, space.num_goals
    emb = rng.standard_normal((s, g, num_views, dim)).astype(np.float32)
    emb /= np.linalg.norm(emb, axis=-1, keepdims=True)
    yaw = rng.uniform(-np.pi, np.pi, (s, g, 1)) + 2 * np.pi * np.arange(num_views) / num_views
    yaw = physics.wrap_angle(yaw)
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


def pointgoal(agent_xy, agent_yaw, goal_xy):
    """The goal point in the agent's frame, (..., 3) float32: (rho, cos phi, sin phi), rho the
    straight-line distance (m), phi the bearing from the heading (rad, counter-clockwise):
    habitat's PointGoalWithGPSCompass sensor in polar form, phi as cos/sin (no wrap at +-pi)."""
    d = jnp.asarray(goal_xy, jnp.float32) - agent_xy
    phi = jnp.arctan2(d[..., 1], d[..., 0]) - agent_yaw
    return jnp.stack([jnp.linalg.norm(d, axis=-1), jnp.cos(phi), jnp.sin(phi)], -1).astype(jnp.float32)


def tree_where(cond, a, b):
    """Trees a where cond else b; cond () or (B,), broadcast over each leaf's trailing axes."""
    cond = jnp.asarray(cond)
    return jax.tree.map(lambda x, y: jnp.where(cond.reshape(cond.shape + (1,) * (jnp.ndim(x) - cond.ndim)), x, y),
                        a, b)


@jax.tree_util.register_pytree_node_class
class NavEnv(brax.envs.base.Env):
    """ImageNav over a stacked house set (module docstring). Pure and jittable; one environment
    per call (vmap to batch).

    NavEnv is a pytree whose leaves are the house arrays, the episode source and the MJX model:
    pass it as an argument of the jitted function (`jax.jit(NavEnv.step_batch)(env, states,
    actions)`) so that a large house set is an input of the compiled program; closed over, jit
    embeds every array in the program as a constant.

    houses: `Houses` for S houses; source: where episodes come from, `ImageNavSampler` (training)
    or `DatasetEpisodes` (evaluation); reward_type: 'zson' (full camera rotation) or 'psl' (yaw
    only, paper Eq. 2); expert_action: also give `obs["expert_action"]` (12 more collision
    queries a step); goal_rgb: also give the goal image as `obs["goal_rgb"]` (the source's
    stored image, else the goal view rendered); collision_slots: proxies MJX checks per step
    (physics.make_template); render_options: method / tile / k / chunk for `render.render_batch`
    (its defaults when None); auto_reset: start a new episode when one ends (off under
    `FreezeDone`, evaluation's wrapper).
    """

    def __init__(self, houses: Houses, source, *, reward_type: str = "psl", task: TaskConfig = TaskConfig(),
                 agent: AgentConfig = AgentConfig(), camera: CameraConfig = CameraConfig(), goal_rgb: bool = False,
                 expert_action: bool = False,
                 collision_slots: int = physics.DEFAULT_SLOTS, render_options: dict | None = None,
                 auto_reset: bool = True):
        self.reward_type = rewards.check_reward_type(reward_type)
        source.check(houses.num_houses)
        self.houses = jax.tree.map(jnp.asarray, houses)
        self.source = jax.tree.map(jnp.asarray, source)
        self.task, self.agent, self.camera, self.goal_rgb = task, agent, camera, goal_rgb
        self.expert_action = expert_action
        _, self.mjx_model = physics.make_template(collision_slots, agent)
        self.render_options = dict(render_options or {})
        self.auto_reset = auto_reset

    def tree_flatten(self):
        static = (self.reward_type, self.task, self.agent, self.camera, self.goal_rgb, self.expert_action,
                  tuple(sorted(self.render_options.items())), self.auto_reset)
        return (self.houses, self.source, self.mjx_model), static

    @classmethod
    def tree_unflatten(cls, static, leaves):
        env = object.__new__(cls)
        env.houses, env.source, env.mjx_model = leaves
        env.reward_type, env.task, env.agent, env.camera, env.goal_rgb, env.expert_action, options, env.auto_reset = static
        env.render_options = dict(options)
        return env

    def with_curriculum_stage(self, num_open: int, open_goals: int = 0, max_geodesic: float = 0.0) -> "NavEnv":
        """A copy whose training sampler draws episodes from houses 0..num_open-1 only (0: every
        house), from each house's pool goals 0..open_goals-1 only (0: every goal), and with starts
        at most max_geodesic m from the goal (0: the task's max_geodesic): a stage of a
        curriculum. Raises ValueError outside [0, S], [0, G] or (task.min_geodesic, task.max_geodesic]."""
        source = self.source.replace(num_open=int(num_open), open_goals=int(open_goals))
        source.check(self.houses.num_houses)
        task = self.task
        if max_geodesic:
            if not task.min_geodesic < max_geodesic <= task.max_geodesic:
                raise ValueError(f"curriculum max_geodesic = {max_geodesic}: must be in (task.min_geodesic, "
                                 f"task.max_geodesic] = ({task.min_geodesic}, {task.max_geodesic}] m (0: the task's)")
            task = dataclasses.replace(task, max_geodesic=float(max_geodesic))
        return self.replace(source=source, task=task)

    def replace(self, **changes) -> "NavEnv":
        """A copy with some attributes changed (e.g. `auto_reset=False`), sharing the arrays."""
        env = copy.copy(self)
        vars(env).update(changes)
        return env

    # -- brax Env interface ----------------------------------------------------------------------
    @property
    def observation_size(self) -> dict:
        h, w = self.camera.height, self.camera.width
        size = {"rgb": (h, w, 3), "depth": (h, w, 1), "goal": (self.source.goal_dim,), "pointgoal": (3,)}
        if self.expert_action:
            size["expert_action"] = ()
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
    def _angle(self, yaw, episode: Episode):
        return rewards.angle_to_goal(self.reward_type, yaw, episode.goal_yaw, episode.goal_pitch)

    def _new_episode(self, start: EpisodeStart):
        """The pose and Episode of a source's episode start: (xy, yaw, pitch, Episode)."""
        pitch = jnp.zeros((), jnp.float32)
        distance = self.source.distance(start.house, start.goal, start.xy)
        angle = rewards.angle_to_goal(self.reward_type, start.yaw, start.goal_yaw, start.goal_pitch)
        episode = Episode(house=start.house, goal=start.goal, view=start.view, goal_xy=start.goal_xy,
                          goal_yaw=start.goal_yaw, goal_pitch=start.goal_pitch, distance=distance, angle=angle,
                          stats=metrics.EpisodeStats.start(distance))
        return start.xy, start.yaw, pitch, episode

    def _render_batch(self, house, xy, yaw, pitch, hfov_deg: float):
        position = jnp.concatenate([xy, jnp.full(xy.shape[:-1] + (1,), self.agent.camera_height, xy.dtype)], -1)
        return render.render_batch(self.houses.packed, house, position, yaw, pitch, height=self.camera.height,
                                   width=self.camera.width, hfov_deg=hfov_deg, max_depth=self.camera.max_depth,
                                   **self.render_options)

    def _expert_action(self, ep: Episode, xy, yaw):
        """One env's privileged teacher action () int32, greedy on the geodesic field d: STOP
        within the success distance. Else, of the headings yaw + k * turn_deg, the one whose
        points one and two forward steps ahead have the lowest max d among those where a forward
        step does not collide (`physics.move_agent`, as `_advance` moves); MOVE_FORWARD when that
        is the current heading, else the shorter turn towards it. It never looks up or down."""
        step, turn = self.agent.forward_step, math.radians(self.agent.turn_deg)
        offsets = turn * jnp.arange(round(360.0 / self.agent.turn_deg))          # (K,) rad, 0 first
        heading = jnp.stack([jnp.cos(yaw + offsets), jnp.sin(yaw + offsets)], -1)  # (K, 2)
        d = lambda r: self.source.distance(ep.house, ep.goal, xy + r * heading)  # noqa: E731
        score = jnp.maximum(d(step), d(2 * step))
        geoms = jax.tree.map(lambda a: a[ep.house], self.houses.geoms)
        blocked = jax.vmap(lambda o: physics.move_agent(  # (K,): a forward step at that heading collides
            self.mjx_model, geoms, physics.AgentPose(xy=xy, yaw=yaw + o, pitch=jnp.zeros_like(yaw)),
            jnp.int32(MOVE_FORWARD), self.agent)[1])(offsets)
        best = jnp.argmin(jnp.where(blocked, jnp.inf, score))
        k = offsets.shape[0]
        move = jnp.where(best == 0, MOVE_FORWARD, jnp.where(best <= k // 2, TURN_LEFT, TURN_RIGHT))
        return jnp.where(ep.distance <= self.source.success_distance(ep.goal, self.task), STOP, move).astype(jnp.int32)

    def _observe_batch(self, state: State) -> State:
        """Fill `obs` of a batch of states (leading axis B) with one batched render."""
        ep = state.episode
        rgb, depth = self._render_batch(ep.house, state.agent_xy, state.agent_yaw, state.camera_pitch,
                                        self.camera.hfov_deg)
        obs = {"rgb": render.to_uint8(rgb), "depth": depth[..., None],
               "goal": self.source.goal_embedding(ep.house, ep.goal, ep.view),
               "pointgoal": pointgoal(state.agent_xy, state.agent_yaw, ep.goal_xy)}
        if self.expert_action:
            obs["expert_action"] = jax.vmap(self._expert_action)(ep, state.agent_xy, state.agent_yaw)
        if self.goal_rgb:
            goal_rgb = self.source.goal_image(ep.goal)
            if goal_rgb is None:
                goal_rgb = render.to_uint8(self._render_batch(ep.house, ep.goal_xy, ep.goal_yaw, ep.goal_pitch,
                                                        GOAL_VIEW_HFOV_DEG)[0])
            obs["goal_rgb"] = goal_rgb
        return state.replace(obs=obs)

    def _observe(self, state: State) -> State:
        """`_observe_batch` for one state (a batch of one)."""
        batch = self._observe_batch(jax.tree.map(lambda x: x[None], state))
        return jax.tree.map(lambda x: x[0], batch)

    def _reset_state(self, rng, start: EpisodeStart | None = None) -> State:
        """A fresh episode without its observation (obs = {}): `start`, else one the source draws."""
        rng, key = jax.random.split(rng)
        xy, yaw, pitch, episode = self._new_episode(self.source.sample(key, self.task) if start is None else start)
        zero = jnp.zeros((), jnp.float32)
        nav = metrics.navigation_metrics(episode.stats, False, episode.distance,
                                         self.source.success_distance(episode.goal, self.task))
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
        distance = self.source.distance(ep.house, ep.goal, pose.xy)
        angle = self._angle(pose.yaw, ep)
        stop = action == STOP
        reward, terms = rewards.imagenav_reward(self.task, stop, distance, ep.distance, angle, ep.angle)
        stats = ep.stats.update(state.agent_xy, pose.xy, collided)
        nav = metrics.navigation_metrics(stats, stop, distance, self.source.success_distance(ep.goal, self.task))
        steps = state.info["steps"] + 1
        truncated = jnp.logical_and(steps >= self.task.max_steps, ~stop)
        done = jnp.logical_or(stop, truncated)

        rng, key = jax.random.split(state.rng)
        xy, yaw, pitch, episode = (pose.xy, pose.yaw, pose.pitch, ep.replace(distance=distance, angle=angle, stats=stats))
        if self.auto_reset:
            xy, yaw, pitch, episode = tree_where(done, self._new_episode(self.source.sample(key, self.task)),
                                             (xy, yaw, pitch, episode))
            steps = jnp.where(done, 0, steps)
        return State(
            agent_xy=xy, agent_yaw=yaw, camera_pitch=pitch, obs={}, reward=reward, done=done.astype(jnp.float32),
            metrics={**nav, **{f"reward/{t}": v for t, v in terms.items()}},
            info={"truncation": truncated.astype(jnp.float32), "collided": jnp.asarray(collided, jnp.float32),
                  "steps": steps.astype(jnp.int32)},
            episode=episode, rng=rng)

    # -- reset / step ----------------------------------------------------------------------------
    def reset(self, rng, start: EpisodeStart | None = None) -> State:
        """A fresh episode of one environment; `rng` a PRNG key; `start` an EpisodeStart (e.g.
        `DatasetEpisodes.episode(i)`), else the source draws one with `rng`. Metrics are their
        values before any action; reward/<term> are 0."""
        return self._observe(self._reset_state(rng, start))

    def step(self, state: State, action) -> State:
        """Apply `action` (int (), STOP .. LOOK_DOWN) to one environment, score it, and start a new
        episode if it ended one (module docstring)."""
        return self._observe(self._advance(state, action))

    def reset_batch(self, rngs, starts: EpisodeStart | None = None) -> State:
        """`jax.vmap(reset)(rngs, starts)` for keys (B, ...) and optional starts (B,), rendering the
        batch in one renderer call."""
        return self._observe_batch(self.start_batch(rngs, starts))

    def start_batch(self, rngs, starts: EpisodeStart | None = None) -> State:
        """`reset_batch` without the render (obs = {}; `observe_batch` fills it)."""
        if starts is None:
            return jax.vmap(self._reset_state)(rngs)
        return jax.vmap(self._reset_state)(rngs, starts)

    def observe_batch(self, states: State) -> State:
        """`states` (leading axis B) with `obs` rendered again from their poses and episodes: obs is
        a pure function of the rest of the state, so a saved state may leave it out."""
        return self._observe_batch(states)

    def step_batch(self, states: State, actions) -> State:
        """`jax.vmap(step)(states, actions)` with one batched render: the same states, faster when
        the renderer culls per batch (a vmapped `lax.cond` runs both of its branches)."""
        return self._observe_batch(self.advance_batch(states, actions))

    def advance_batch(self, states: State, actions) -> State:
        """`step_batch` without the render (obs = {}; `observe_batch` fills it): a caller may
        change some states (e.g. start new episodes) before the one render of the step."""
        return jax.vmap(self._advance)(states, actions)


@jax.tree_util.register_pytree_node_class
class FreezeDone(brax.envs.base.Wrapper):
    """Evaluation's wrapper (brax style): no automatic reset, and an episode that has ended keeps
    its final state (pose, obs, reward, done = 1, metrics = its result) whatever actions follow.
    Metrics read after the last step are every episode's result."""

    def __init__(self, env: NavEnv):
        super().__init__(env.replace(auto_reset=False))

    def tree_flatten(self):
        return (self.env,), None

    @classmethod
    def tree_unflatten(cls, static, leaves):
        wrapper = object.__new__(cls)
        wrapper.env, = leaves
        return wrapper

    def reset(self, rng, start: EpisodeStart | None = None) -> State:
        return self.env.reset(rng, start)

    def reset_batch(self, rngs, starts: EpisodeStart | None = None) -> State:
        return self.env.reset_batch(rngs, starts)

    def step(self, state: State, action) -> State:
        return tree_where(state.done > 0, state, self.env.step(state, action))

    def step_batch(self, states: State, actions) -> State:
        """`step` for a batch (B,) with one batched render."""
        return self.env.observe_batch(self.advance_batch(states, actions))

    def advance_batch(self, states: State, actions) -> State:
        """`step_batch` without the render (obs = {}): ended episodes stay as they are."""
        return tree_where(states.done > 0, states.replace(obs={}), self.env.advance_batch(states, actions))
