"""World and task constants: the one source of truth for REFERENCE.md's values (ZSON config B).

Degrees appear only here (configs); code converts with `math.radians`. Every field is validated on
construction so an impossible value fails with its name before anything compiles.
"""
from __future__ import annotations

import dataclasses
import math


def _check(cond: bool, owner: str, name: str, value, want: str) -> None:
    if not cond:
        raise ValueError(f"{owner}.{name} = {value!r}: must be {want}")


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    """The embodied agent: a cylinder-like body (capsule in MJX), a pinhole RGB-D camera on top."""

    radius: float = 0.18          # m
    clearance: float = 0.01       # m: a forward step is blocked when it would come closer than this
    height: float = 0.88          # m
    camera_height: float = 0.88   # m above the floor
    forward_step: float = 0.25    # m per MOVE_FORWARD
    turn_deg: float = 30.0        # TURN_LEFT / TURN_RIGHT
    tilt_deg: float = 30.0        # LOOK_UP / LOOK_DOWN
    pitch_limit_deg: float = 60.0  # |pitch| kept within this

    def __post_init__(self):
        for f in ("radius", "height", "camera_height", "forward_step", "turn_deg", "tilt_deg"):
            v = getattr(self, f)
            _check(v > 0, "agent", f, v, "> 0")
        _check(0 <= self.clearance < self.radius, "agent", "clearance", self.clearance, "in [0, radius)")
        _check(0 <= self.pitch_limit_deg <= 90, "agent", "pitch_limit_deg", self.pitch_limit_deg, "in [0, 90]")
        _check(self.height > 2 * self.radius, "agent", "height", self.height, "> 2 * radius")


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """Render settings. The paper's camera is 640x480, HFOV 79; we render far smaller."""

    height: int = 64
    width: int = 64
    hfov_deg: float = 79.0
    max_depth: float = 10.0       # m; depth where nothing is hit

    def __post_init__(self):
        for f in ("height", "width"):
            v = getattr(self, f)
            _check(isinstance(v, int) and v > 0, "camera", f, v, "a positive integer")
        _check(0 < self.hfov_deg < 180, "camera", "hfov_deg", self.hfov_deg, "in (0, 180)")
        _check(self.max_depth > 0, "camera", "max_depth", self.max_depth, "> 0")

    @property
    def hfov(self) -> float:
        return math.radians(self.hfov_deg)


# Forms of the ImageNav angle reward (envs.rewards docstring).
ANGLE_REWARDS = ("gated", "atg_fix")

# ZSON renders goal views at HFOV 90 (REFERENCE.md).
GOAL_VIEW_HFOV_DEG = 90.0


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    """Episode and reward constants (REFERENCE.md, ZSON ImageNav; PSL Eq. 2)."""

    max_steps: int = 500
    success_distance: float = 1.0     # m, ImageNav
    angle_success_deg: float = 25.0
    success_reward: float = 5.0       # gamma_suc
    angle_success_reward: float = 5.0
    slack_reward: float = -0.01       # -gamma_delay
    failed_stop_reward: float = 0.0   # paid on a STOP that fails; 0 in ZSON and PSL (a departure if set)
    min_geodesic: float = 1.0         # m, ImageNav episode sampling
    max_geodesic: float = 10.0        # m
    angle_reward: str = "gated"       # ANGLE_REWARDS (envs.rewards docstring)

    def __post_init__(self):
        _check(isinstance(self.max_steps, int) and self.max_steps > 0, "task", "max_steps", self.max_steps,
               "a positive integer")
        _check(self.success_distance > 0, "task", "success_distance", self.success_distance, "> 0")
        _check(0 < self.angle_success_deg <= 180, "task", "angle_success_deg", self.angle_success_deg,
               "in (0, 180]")
        _check(0 <= self.min_geodesic < self.max_geodesic, "task", "min_geodesic", self.min_geodesic,
               "in [0, max_geodesic)")
        _check(self.failed_stop_reward <= 0, "task", "failed_stop_reward", self.failed_stop_reward, "<= 0 (a penalty)")
        _check(self.angle_reward in ANGLE_REWARDS, "task", "angle_reward", self.angle_reward,
               f"one of {ANGLE_REWARDS}")


# ObjectNav / InstanceNav success radius around a viewpoint (REFERENCE.md).
OBJECT_SUCCESS_DISTANCE = 0.1
# Occupancy-grid cell for geodesics, m.
GRID_CELL = 0.05
