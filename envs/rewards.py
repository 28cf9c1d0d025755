"""ImageNav rewards: ZSON's exact view matching and PSL's perspective-relaxed reward (paper Eq. 2).

Per step t, with d the geodesic distance to the goal (m) and theta the angle to the goal view:
  r = 5*1[success] + 5*1[success and theta_t < 25 deg] + (d_{t-1} - d_t) + angle_t - 0.01
      + failed_stop_reward * 1[STOP and not success]   (0 in ZSON and PSL; a departure when set)
success = STOP called with d_t < 1 m (habitat's TrainSuccess: the success terms are paid on the STOP
step, which ends the episode). The angle term has two forms (TaskConfig.angle_reward):
  "gated"   angle_t = 1[d_t <= 1 m] (theta_{t-1} - theta_t): REFERENCE.md's formula and ZSON's
            training default (its `USE_ATG_FIX` off); entering the disc pays nothing;
  "atg_fix" angle_t = phi_{t-1} - phi_t, phi_t = theta_t if d_t <= 1 m else pi: ZSON's
            `USE_ATG_FIX`; entering the disc pays (pi - theta), leaving it costs as much, so no
            loop through the disc's edge earns reward.
ZSON's `ATG_REWARD_DISTANCE` equals its success distance (1.0 m); we use `success_distance` for both.

theta: ZSON ('zson') compares the agent's body rotation with the goal view's full orientation
(habitat's `AngleToGoal`: the body never pitches, so tilting the camera changes nothing; a goal
view with pitch keeps its pitch in the angle); PSL ('psl') compares yaw only. With goal views at
pitch 0 the two agree exactly.
"""
from __future__ import annotations

import math

import jax.numpy as jnp

from envs import metrics
from envs.config import ANGLE_REWARDS, TaskConfig  # noqa: F401  (ANGLE_REWARDS re-exported)

REWARD_TYPES = ("zson", "psl")
REWARD_TERMS = ("success", "angle_success", "distance", "angle", "slack", "failed_stop")


def check_reward_type(reward_type: str) -> str:
    if reward_type not in REWARD_TYPES:
        raise ValueError(f"reward_type = {reward_type!r}: must be one of {REWARD_TYPES}")
    return reward_type


def _camera_quaternion(yaw, pitch):
    """(w, x, y, z) of Rz(yaw) Ry(-pitch): camera forward +x turned to (cos p cos y, cos p sin y, sin p)."""
    cz, sz = jnp.cos(yaw / 2), jnp.sin(yaw / 2)
    cp, sp = jnp.cos(pitch / 2), jnp.sin(pitch / 2)
    return jnp.stack([cz * cp, sz * sp, -cz * sp, sz * cp], axis=-1)


def rotation_angle(yaw_a, pitch_a, yaw_b, pitch_b):
    """Angle (rad, in [0, pi]) of the rotation between camera frames a and b (radians in).

    = 2 atan2(|vec(q_a^* q_b)|, |w(q_a^* q_b)|); precise for small angles, unlike acos."""
    qa, qb = _camera_quaternion(yaw_a, pitch_a), _camera_quaternion(yaw_b, pitch_b)
    w = jnp.sum(qa * qb, axis=-1)
    # vector part of conj(qa) * qb
    va, vb = qa[..., 1:], qb[..., 1:]
    vec = qa[..., :1] * vb - qb[..., :1] * va - jnp.cross(va, vb)
    return 2.0 * jnp.arctan2(jnp.linalg.norm(vec, axis=-1), jnp.abs(w))


def angle_to_goal(reward_type: str, yaw, goal_yaw, goal_pitch):
    """theta (rad) between the agent's body (yaw; bodies do not pitch) and the goal view: the full
    rotation to the goal view's (yaw, pitch) for 'zson', the yaw difference only for 'psl'."""
    zero = jnp.zeros_like(jnp.asarray(yaw, jnp.float32))
    if check_reward_type(reward_type) == "psl":
        return rotation_angle(yaw, zero, goal_yaw, zero)
    return rotation_angle(yaw, zero, goal_yaw, goal_pitch)


def angle_term(distance, prev_distance, angle, prev_angle, task: TaskConfig):
    """The angle reward of one step (module docstring), by `task.angle_reward`."""
    inside = distance <= task.success_distance
    if task.angle_reward == "gated":
        return jnp.where(inside, jnp.asarray(prev_angle, jnp.float32) - angle, 0.0)
    inside_before = prev_distance <= task.success_distance
    return jnp.where(inside_before, prev_angle, jnp.pi) - jnp.where(inside, angle, jnp.pi)


def imagenav_reward(task: TaskConfig, stop, distance, prev_distance, angle, prev_angle):
    """One step's reward (module docstring). stop: bool (); distance, prev_distance: d_t, d_{t-1}
    (m); angle, prev_angle: theta_t, theta_{t-1} (rad, from `angle_to_goal`).

    Returns (total (), {term: ()}) with the terms of REWARD_TERMS, float32."""
    succ = metrics.success(stop, distance, task.success_distance)
    facing = (jnp.asarray(angle) < math.radians(task.angle_success_deg)).astype(jnp.float32)
    terms = {
        "success": task.success_reward * succ,
        "angle_success": task.angle_success_reward * succ * facing,
        "distance": jnp.asarray(prev_distance, jnp.float32) - distance,
        "angle": angle_term(distance, prev_distance, angle, prev_angle, task),
        "slack": jnp.full_like(succ, task.slack_reward),
        "failed_stop": task.failed_stop_reward * (jnp.asarray(stop, jnp.float32) - succ),
    }
    return sum(terms.values()), terms
