"""ImageNav rewards: ZSON's exact view matching and PSL's perspective-relaxed reward (paper Eq. 2).

Per step t, with d the geodesic distance to the goal (m) and theta the angle to the goal view:
  r = 5*1[success] + 5*1[success and theta_t < 25 deg] + (d_{t-1} - d_t)
      + (phi_{t-1} - phi_t) - 0.01,        phi_t = theta_t if d_t <= 1 m else pi
success = STOP called with d_t < 1 m (habitat's TrainSuccess: the success terms are paid on the STOP
step, which ends the episode). phi is ZSON's `USE_ATG_FIX` form of the brief's
1[d_t <= 1]*(theta_{t-1} - theta_t): outside the 1 m disc the angle counts as pi, so entering the
disc pays (pi - theta), leaving it costs as much, and no loop through the disc's edge earns reward.
ZSON's `ATG_REWARD_DISTANCE` equals its success distance (1.0 m); we use `success_distance` for both.

theta: ZSON ('zson') compares the full camera orientation, the angle of the rotation between the
agent's camera frame and the goal view's (yaw and pitch, habitat's `angle_between_quaternions`);
PSL ('psl') compares yaw only (pitch ignored). With equal pitches the two agree exactly.
"""
from __future__ import annotations

import math

import jax.numpy as jnp

from envs import metrics
from envs.config import TaskConfig

REWARD_TYPES = ("zson", "psl")
REWARD_TERMS = ("success", "angle_success", "distance", "angle", "slack")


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


def angle_to_goal(reward_type: str, yaw, pitch, goal_yaw, goal_pitch):
    """theta (rad): full camera-rotation angle for 'zson', yaw difference only for 'psl'."""
    if check_reward_type(reward_type) == "psl":
        zero = jnp.zeros_like(jnp.asarray(pitch, jnp.float32))
        return rotation_angle(yaw, zero, goal_yaw, zero)
    return rotation_angle(yaw, pitch, goal_yaw, goal_pitch)


def shaped_angle(distance, angle, task: TaskConfig):
    """phi = theta inside the disc d <= success_distance, pi outside (ZSON's ATG fix)."""
    return jnp.where(distance <= task.success_distance, angle, jnp.pi)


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
        "angle": shaped_angle(prev_distance, prev_angle, task) - shaped_angle(distance, angle, task),
        "slack": jnp.full_like(succ, task.slack_reward),
    }
    return sum(terms.values()), terms
