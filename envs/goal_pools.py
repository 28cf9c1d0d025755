"""ImageNav training episodes: per-house goal pools, stacked on device and sampled inside jit.

`goal_pool` picks spread-out goal points in a house (geodesic farthest-point sampling over
well-clear cells of the house's main connected floor) and their distance fields;
`build_episode_space` stacks S houses into an `EpisodeSpace` padded to common grid sizes, and
`sample_imagenav_episode` draws (start, yaw, goal, geodesic) inside jit. Evaluation datasets on
disk are `envs.episodes`.
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import multiprocessing
import os
from typing import Any, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import scipy.ndimage
import scipy.sparse.csgraph

from envs import geodesic
from envs.config import GRID_CELL, AgentConfig, TaskConfig
from envs.geodesic import Grid
from envs.scene import Scene

MIN_VALID_FRACTION = 0.2  # of (start, goal) pairs in range, per house, for device sampling


# ----------------------------------------------------------------------------------------------
# Floors and goal pools (host).


def main_component(grid: Grid, graph=None) -> np.ndarray:
    """Free cells of the largest 8-connected floor component: (H, W) bool. Starts and goals are
    drawn from it so every pair is reachable."""
    free = np.asarray(grid.free)
    if not free.any():
        raise ValueError("main_component: the grid has no free cell")
    graph = geodesic.grid_graph(free, grid.cell) if graph is None else graph
    _, labels = scipy.sparse.csgraph.connected_components(graph, directed=False)
    labels = labels.reshape(grid.shape)
    counts = np.bincount(labels[free])
    return free & (labels == np.argmax(counts))


def goal_candidates(floor: np.ndarray, cell: float, min_clearance: float = 0.3) -> np.ndarray:
    """Cells (K, 2) of `floor` with more than `min_clearance` m of floor around them, so goal
    views do not stare into a wall at point-blank range (all floor cells if none qualify)."""
    clearance = scipy.ndimage.distance_transform_edt(floor) * cell
    cand = np.argwhere(floor & (clearance > min_clearance))
    return cand if len(cand) else np.argwhere(floor)


@dataclasses.dataclass(frozen=True)
class HouseGoals:
    """ImageNav goal pool of one house (host arrays). nav_cells (N, 2) (iy, ix) of the main floor
    component; goal_cells (G, 2); goal_xy (G, 2) m; fields (G, H, W) float32 m, inf unreachable."""

    seed: int
    grid: Grid
    nav_cells: np.ndarray
    goal_cells: np.ndarray
    goal_xy: np.ndarray
    fields: np.ndarray


def goal_pool(scene: Scene, grid: Grid, num_goals: int, rng: np.random.Generator,
              min_clearance: float = 0.3) -> HouseGoals:
    """Pick `num_goals` goal points spread over the house and compute their distance fields.

    Candidates: `goal_candidates` of the main floor component (all its cells when fewer than
    num_goals qualify). Farthest-point sampling by geodesic distance: a random first
    goal, then each next goal maximises its geodesic distance to the goals already chosen.
    """
    if num_goals < 1:
        raise ValueError(f"goal_pool: num_goals = {num_goals} must be >= 1")
    graph = geodesic.grid_graph(np.asarray(grid.free), grid.cell)
    floor = main_component(grid, graph)
    nav = np.argwhere(floor)
    if len(nav) < num_goals:
        raise ValueError(f"scene {scene.seed}: {len(nav)} navigable cells, fewer than num_goals={num_goals}")
    cand = goal_candidates(floor, grid.cell, min_clearance)
    cand = cand if len(cand) >= num_goals else nav
    chosen = [cand[rng.integers(len(cand))]]
    fields = [geodesic.distance_field(grid, chosen[0], goals_are_cells=True, graph=graph)]
    nearest = fields[0][cand[:, 0], cand[:, 1]]
    for _ in range(num_goals - 1):
        chosen.append(cand[np.argmax(nearest)])
        fields.append(geodesic.distance_field(grid, chosen[-1], goals_are_cells=True, graph=graph))
        nearest = np.minimum(nearest, fields[-1][cand[:, 0], cand[:, 1]])
    goal_cells = np.array(chosen)
    return HouseGoals(seed=scene.seed, grid=grid, nav_cells=nav, goal_cells=goal_cells,
                      goal_xy=geodesic.cell_to_world(grid, goal_cells), fields=np.stack(fields))


# ----------------------------------------------------------------------------------------------
# Device episode space (ImageNav training).


@flax.struct.dataclass
class EpisodeSpace:
    """S houses stacked for batched worlds, grids padded to (Hm, Wm) at the high-index end (the
    origin, cell (0, 0)'s centre, is unchanged; padding is blocked and unreachable).

    free (S, Hm, Wm) bool; origin (S, 2) float32; goal_xy (S, G, 2) float32 m;
    goal_field (S, G, Hm, Wm) (float16 by default) m, UNREACHABLE where no path;
    nav_cells (S, Nm, 2) int32 (iy, ix) of main-component cells, the first num_nav[s] valid;
    num_nav (S,) int32; seed (S,) int32 house seeds; cell: grid cell (m, static).
    """

    free: Any
    origin: Any
    goal_xy: Any
    goal_field: Any
    nav_cells: Any
    num_nav: Any
    seed: Any
    cell: float = flax.struct.field(pytree_node=False, default=GRID_CELL)

    @property
    def num_houses(self) -> int:
        return self.free.shape[0]

    @property
    def num_goals(self) -> int:
        return self.goal_xy.shape[1]


def valid_fraction(pool: HouseGoals, min_geodesic: float, max_geodesic: float) -> float:
    """Fraction of (navigable start cell, goal) pairs whose geodesic lies in [min, max]."""
    d = pool.fields[:, pool.nav_cells[:, 0], pool.nav_cells[:, 1]]
    return float(((d >= min_geodesic) & (d <= max_geodesic)).mean())


def stack_pools(pools: list[HouseGoals], task: TaskConfig = TaskConfig(), field_dtype=jnp.float16,
                device_fields: list[np.ndarray] | None = None) -> EpisodeSpace:
    """Pad and stack per-house goal pools into an EpisodeSpace (device arrays). device_fields: each
    pool's `geodesic.device_field` (G, H, W) when already computed (`house_goals`), else computed here.

    Raises ValueError naming the house seed when its grids use another cell, its goal count
    differs, or fewer than MIN_VALID_FRACTION of its (start, goal) pairs have a geodesic in
    [task.min_geodesic, task.max_geodesic] (device sampling could then miss the range).
    """
    if not pools:
        raise ValueError("stack_pools: no houses")
    cell, g = pools[0].grid.cell, len(pools[0].goal_xy)
    for p in pools:
        if p.grid.cell != cell or len(p.goal_xy) != g:
            raise ValueError(f"house {p.seed}: cell {p.grid.cell} / {len(p.goal_xy)} goals differ from "
                             f"house {pools[0].seed}: cell {cell} / {g} goals")
        frac = valid_fraction(p, task.min_geodesic, task.max_geodesic)
        if frac < MIN_VALID_FRACTION:
            raise ValueError(f"house {p.seed}: only {frac:.1%} of (start, goal) pairs have a geodesic in "
                             f"[{task.min_geodesic}, {task.max_geodesic}] m (need {MIN_VALID_FRACTION:.0%})")
    hm = max(p.grid.shape[0] for p in pools)
    wm = max(p.grid.shape[1] for p in pools)
    nm = max(len(p.nav_cells) for p in pools)
    if device_fields is None:
        device_fields = [geodesic.device_field(p.fields, cell, np.float32) for p in pools]

    def pad(a, shape, value):
        out = np.full(shape, value, a.dtype)
        out[tuple(slice(0, n) for n in a.shape)] = a
        return out

    return EpisodeSpace(
        free=jnp.asarray(np.stack([pad(np.asarray(p.grid.free), (hm, wm), False) for p in pools])),
        origin=jnp.asarray(np.stack([p.grid.origin for p in pools]).astype(np.float32)),
        goal_xy=jnp.asarray(np.stack([p.goal_xy for p in pools]).astype(np.float32)),
        goal_field=jnp.asarray(np.stack([
            pad(np.asarray(f, field_dtype), (g, hm, wm), geodesic.UNREACHABLE) for f in device_fields])),
        nav_cells=jnp.asarray(np.stack([pad(p.nav_cells.astype(np.int32), (nm, 2), 0) for p in pools])),
        num_nav=jnp.asarray(np.array([len(p.nav_cells) for p in pools], np.int32)),
        seed=jnp.asarray(np.array([p.seed for p in pools], np.int32)),
        cell=cell,
    )


# Spawning processes (each imports JAX) and sending the fields back cost seconds: on 2 cores, 128
# houses took 9.1 s in 2 processes against 8.8 s in one, 512 houses 33.8 s against 41.7 s.
PROCESS_MIN_HOUSES = 256   # fewer houses stay in this process
HOUSES_PER_PROCESS = 32


def house_goals(scene: Scene, num_goals: int, seed: int = 0, agent: AgentConfig = AgentConfig(),
                cell: float = GRID_CELL, field_dtype=jnp.float16) -> tuple[HouseGoals, np.ndarray]:
    """One house's occupancy grid and goal pool (rng seeded by (seed, house seed)), and the pool's
    `geodesic.device_field` (G, H, W) in field_dtype: the host work of `build_episode_space`."""
    grid = geodesic.occupancy_grid(scene, cell=cell, inflate=agent.radius + agent.clearance, agent_height=agent.height)
    pool = goal_pool(scene, grid, num_goals, np.random.default_rng([seed, scene.seed]))
    return pool, geodesic.device_field(pool.fields, cell, np.float32).astype(field_dtype)


def build_episode_space(scenes: list[Scene], num_goals: int, seed: int = 0, task: TaskConfig = TaskConfig(),
                        agent: AgentConfig = AgentConfig(), cell: float = GRID_CELL,
                        field_dtype=jnp.float16, processes: int | None = 1) -> EpisodeSpace:
    """`house_goals` of every scene, stacked. processes: host processes sharing the houses, 1 (this
    process) by default; None gives one to every HOUSES_PER_PROCESS houses, at most one a CPU core,
    from PROCESS_MIN_HOUSES houses on (fewer stay in this process).
    They are spawned, so none inherits JAX's threads, and the calling script must keep its work
    under `if __name__ == "__main__":` (train.py and eval.py do). A house's result is the same in
    any process."""
    if processes is None:
        processes = min(os.cpu_count() or 1, len(scenes) // HOUSES_PER_PROCESS) if len(scenes) >= PROCESS_MIN_HOUSES else 1
    one = functools.partial(house_goals, num_goals=num_goals, seed=seed, agent=agent, cell=cell,
                            field_dtype=np.dtype(field_dtype))
    if processes > 1:
        with concurrent.futures.ProcessPoolExecutor(processes, mp_context=multiprocessing.get_context("spawn")) as ex:
            results = list(ex.map(one, scenes, chunksize=max(1, len(scenes) // (4 * processes))))
    else:
        results = [one(scene) for scene in scenes]
    return stack_pools([pool for pool, _ in results], task, field_dtype, [field for _, field in results])


class ImageNavEpisode(NamedTuple):
    """One sampled training episode: start_xy (2,) m, start_yaw () rad, goal_idx () int32 into
    the house's goal pool, geodesic () m from start to goal."""

    start_xy: jax.Array
    start_yaw: jax.Array
    goal_idx: jax.Array
    geodesic: jax.Array


def distance_to_goal(space: EpisodeSpace, house_idx, goal_idx, xy):
    """Geodesic distance (m) from world points xy (..., 2) to pool goal `goal_idx` of house
    `house_idx`: a nearest-cell gather (`geodesic.lookup`), UNREACHABLE off the floor."""
    return geodesic.lookup(space.goal_field[house_idx, goal_idx], space.origin[house_idx], space.cell, xy)


def sample_imagenav_episode(key, space: EpisodeSpace, house_idx, min_geodesic: float = TaskConfig.min_geodesic,
                            max_geodesic: float = TaskConfig.max_geodesic, num_tries: int = 64,
                            num_open_goals: int = 0) -> ImageNavEpisode:
    """Draw an ImageNav episode in house `house_idx` (jittable, vmappable over key and house_idx).

    `num_tries` candidate (start cell, goal) pairs are drawn uniformly at once: start among the
    house's navigable cells, goal among its pool (its first `num_open_goals` only, when not 0: a
    curriculum stage); the first whose geodesic lies in
    [min_geodesic, max_geodesic] is kept. If none does (probability below
    (1 - MIN_VALID_FRACTION) ** num_tries, ~6e-7 for 64 tries, as `stack_pools` checks), the
    candidate nearest to the range is kept; it is still reachable. The start is a cell centre
    (collision-free for the agent's disc); the yaw is uniform in [-pi, pi).
    """
    k_start, k_goal, k_yaw = jax.random.split(key, 3)
    idx = jax.random.randint(k_start, (num_tries,), 0, space.num_nav[house_idx])
    cells = space.nav_cells[house_idx, idx]
    goals = jax.random.randint(k_goal, (num_tries,), 0, num_open_goals or space.num_goals)
    d = space.goal_field[house_idx, goals, cells[:, 0], cells[:, 1]].astype(jnp.float32)
    miss = jnp.maximum(min_geodesic - d, 0.0) + jnp.maximum(d - max_geodesic, 0.0)
    pick = jnp.argmin(miss)  # argmin returns the first of the zeros
    start_xy = space.origin[house_idx] + cells[pick, ::-1].astype(jnp.float32) * space.cell
    yaw = jax.random.uniform(k_yaw, (), jnp.float32, -jnp.pi, jnp.pi)
    return ImageNavEpisode(start_xy, yaw, goals[pick].astype(jnp.int32), d[pick])
