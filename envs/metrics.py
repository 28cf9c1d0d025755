"""Navigation metrics with habitat-lab's names and formulas, pure and per episode (vmap for batches).

success   = 1[STOP called and d_T < success_distance]
spl       = success * l* / max(l, l*)
soft_spl  = max(0, 1 - d_T / d_0) * l* / max(l, l*)
with d the geodesic distance to the goal, d_0 its value at the episode start, l* the shortest path
length (habitat takes l* = d_0), and l the length the agent actually travelled, accumulated from
its real displacements (a blocked MOVE_FORWARD adds nothing). All values are float32 scalars.
"""
from __future__ import annotations

from typing import Any

import flax.struct
import jax.numpy as jnp


def success(stop, distance, success_distance: float):
    """Habitat `Success`: STOP called (bool ()) with geodesic `distance` (m) strictly inside."""
    return jnp.logical_and(stop, distance < success_distance).astype(jnp.float32)


def _path_efficiency(path_length, shortest_path_length):
    """l* / max(l, l*); 1 when both are 0 (start on the goal, never moved)."""
    denom = jnp.maximum(path_length, shortest_path_length)
    return jnp.where(denom > 0, shortest_path_length / jnp.where(denom > 0, denom, 1.0), 1.0)


def spl(success_, path_length, shortest_path_length):
    """Success weighted by path length: success * l* / max(l, l*) (Anderson et al. 2018)."""
    return success_ * _path_efficiency(path_length, shortest_path_length)


def soft_spl(distance, start_distance, path_length, shortest_path_length):
    """Habitat `SoftSPL`: max(0, 1 - d_T/d_0) * l* / max(l, l*); d_0 = 0 counts as fully done."""
    progress = jnp.where(start_distance > 0, 1.0 - distance / jnp.where(start_distance > 0, start_distance, 1.0), 1.0)
    return jnp.maximum(0.0, progress) * _path_efficiency(path_length, shortest_path_length)


@flax.struct.dataclass
class EpisodeStats:
    """What the metrics need to remember through an episode (all float32 scalars per env).

    start_distance: d_0 (m), also used as l*. path_length: l (m). num_steps: actions taken.
    collisions: blocked MOVE_FORWARD steps.
    """

    start_distance: Any
    path_length: Any
    num_steps: Any
    collisions: Any

    @classmethod
    def start(cls, start_distance) -> "EpisodeStats":
        zero = jnp.zeros((), jnp.float32)
        return cls(start_distance=jnp.asarray(start_distance, jnp.float32), path_length=zero,
                   num_steps=zero, collisions=zero)

    def update(self, xy_before, xy_after, collided) -> "EpisodeStats":
        """One action: add the actual displacement |xy_after - xy_before| (m) and the collision flag."""
        moved = jnp.linalg.norm(jnp.asarray(xy_after, jnp.float32) - jnp.asarray(xy_before, jnp.float32))
        return self.replace(path_length=self.path_length + moved, num_steps=self.num_steps + 1.0,
                            collisions=self.collisions + jnp.asarray(collided, jnp.float32))


def navigation_metrics(stats: EpisodeStats, stop, distance, success_distance: float) -> dict:
    """Habitat's measures after the latest step: {success, spl, soft_spl, distance_to_goal,
    num_steps, collisions}, float32 scalars. At the step that ends an episode they are its result."""
    succ = success(stop, distance, success_distance)
    return {
        "success": succ,
        "spl": spl(succ, stats.path_length, stats.start_distance),
        "soft_spl": soft_spl(distance, stats.start_distance, stats.path_length, stats.start_distance),
        "distance_to_goal": jnp.asarray(distance, jnp.float32),
        "num_steps": stats.num_steps,
        "collisions": stats.collisions,
    }
