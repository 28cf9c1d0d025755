"""ZSON / PSL ImageNav rewards against hand-computed values and a rotation-matrix reference."""
import math

import chex
import jax
import numpy as np
import pytest

from envs import rewards
from envs.config import TaskConfig

TASK = TaskConfig()
DEG = math.pi / 180


def _rot(yaw, pitch):
    """Camera rotation as a matrix: Rz(yaw) @ Ry(-pitch), NumPy float64."""
    cz, sz, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(-pitch), math.sin(-pitch)
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    return rz @ ry


def test_camera_frame_matches_design_forward():
    yaw, pitch = 0.7, 0.3
    forward = _rot(yaw, pitch) @ np.array([1.0, 0, 0])
    want = [math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)]
    np.testing.assert_allclose(forward, want, atol=1e-12)
    q = np.asarray(rewards._camera_quaternion(yaw, pitch), np.float64)
    w, x, y, z = q
    qmat = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    np.testing.assert_allclose(qmat, _rot(yaw, pitch), atol=1e-6)


def test_rotation_angle_matches_matrix_reference():
    rng = np.random.default_rng(0)
    ya, yb = rng.uniform(-4, 4, (2, 200))
    pa, pb = rng.uniform(-1.0, 1.0, (2, 200))
    got = np.asarray(jax.jit(rewards.rotation_angle)(ya, pa, yb, pb))
    want = [math.acos(np.clip((np.trace(_rot(a, p).T @ _rot(b, q)) - 1) / 2, -1, 1))
            for a, p, b, q in zip(ya, pa, yb, pb)]
    np.testing.assert_allclose(got, want, atol=2e-5)
    # Small angles stay precise (acos of a float32 dot would give 0 here).
    assert float(rewards.rotation_angle(0.0, 0.0, 1e-4, 0.0)) == pytest.approx(1e-4, rel=1e-3)


def test_zson_and_psl_differ_exactly_when_goal_pitch_differs():
    # Goal view at pitch 0: both are the wrapped yaw difference.
    z = rewards.angle_to_goal("zson", 0.2, 0.2 + 100 * DEG, 0.0)
    p = rewards.angle_to_goal("psl", 0.2, 0.2 + 100 * DEG, 0.0)
    assert float(z) == pytest.approx(100 * DEG, abs=1e-5)
    assert float(p) == pytest.approx(100 * DEG, abs=1e-5)
    # Wrap-around: 350 deg apart is 10 deg.
    assert float(rewards.angle_to_goal("psl", 0.0, 350 * DEG, 0.0)) == pytest.approx(10 * DEG, abs=1e-5)
    # Goal view pitched 30 deg, same yaw: ZSON (body vs full goal orientation) sees the tilt, PSL does not.
    assert float(rewards.angle_to_goal("zson", 1.0, 1.0, 30 * DEG)) == pytest.approx(30 * DEG, abs=1e-5)
    assert float(rewards.angle_to_goal("psl", 1.0, 1.0, 30 * DEG)) == pytest.approx(0.0, abs=1e-6)
    # The full form against the matrix reference: body (yaw a, pitch 0) vs goal (yaw b, pitch q).
    rng = np.random.default_rng(1)
    for a, b, q in zip(*rng.uniform(-3, 3, (2, 20)), rng.uniform(-1, 1, 20)):
        want = math.acos(np.clip((np.trace(_rot(a, 0.0).T @ _rot(b, q)) - 1) / 2, -1, 1))
        assert float(rewards.angle_to_goal("zson", a, b, q)) == pytest.approx(want, abs=2e-5)


def test_camera_tilt_is_never_penalised():
    """Habitat's AngleToGoal reads the body rotation: LOOK_UP/LOOK_DOWN leave theta unchanged, so
    the angle term of a pure tilt is 0 for both reward types."""
    import envs.nav_env as nav_env
    import inspect
    assert "pitch" not in inspect.signature(nav_env.NavEnv._angle).parameters
    for kind in rewards.REWARD_TYPES:
        assert float(rewards.angle_to_goal(kind, 0.4, 0.9, 0.0)) == pytest.approx(0.5, abs=1e-5)


def _reward(**kw):
    total, terms = rewards.imagenav_reward(TASK, **kw)
    return float(total), {k: float(v) for k, v in terms.items()}


def test_far_move_terms():
    # 3 m away, moved 0.25 m closer, not stopping: distance progress and slack only.
    total, t = _reward(stop=False, distance=3.0, prev_distance=3.25, angle=0.5, prev_angle=0.9)
    assert t == pytest.approx({"success": 0, "angle_success": 0, "distance": 0.25, "angle": 0, "slack": -0.01,
                               "failed_stop": 0})
    assert total == pytest.approx(0.24)
    assert tuple(t) == rewards.REWARD_TERMS


def test_failed_stop_reward_is_paid_on_a_failed_stop_only():
    """failed_stop_reward (a departure, 0 by default) is paid on a STOP outside the success
    distance, never on a successful STOP or a move; a positive value is refused."""
    task = TaskConfig(failed_stop_reward=-2.0)
    for stop, distance, want in ((True, 1.5, -2.0), (True, 0.5, 0.0), (False, 1.5, 0.0)):
        total, t = rewards.imagenav_reward(task, stop=stop, distance=distance, prev_distance=distance,
                                           angle=0.1, prev_angle=0.1)
        base, _ = rewards.imagenav_reward(TASK, stop=stop, distance=distance, prev_distance=distance,
                                          angle=0.1, prev_angle=0.1)
        assert float(t["failed_stop"]) == want and float(total) == pytest.approx(float(base) + want)
    with pytest.raises(ValueError, match="failed_stop_reward"):
        TaskConfig(failed_stop_reward=1.0)


def test_angle_term_inside_disc_and_on_entry():
    atg = TaskConfig(angle_reward="atg_fix")
    for task in (TASK, atg):
        # Inside the 1 m disc, turning from 90 to 60 deg pays pi/6 in both forms.
        t = rewards.imagenav_reward(task, False, 0.8, 0.8, 60 * DEG, 90 * DEG)[1]
        assert float(t["angle"]) == pytest.approx(30 * DEG, abs=1e-6)
    # Gated form (the default, REFERENCE.md): 1[d_t <= 1] (theta_{t-1} - theta_t).
    assert TASK.angle_reward == "gated"
    t = rewards.imagenav_reward(TASK, False, 0.9, 1.15, 60 * DEG, 90 * DEG)[1]   # entering, turning 30
    assert float(t["angle"]) == pytest.approx(30 * DEG, abs=1e-6)
    assert float(t["distance"]) == pytest.approx(0.25)
    t = rewards.imagenav_reward(TASK, False, 1.15, 0.9, 60 * DEG, 90 * DEG)[1]   # leaving: outside, nothing
    assert float(t["angle"]) == 0.0
    # ATG fix: entering the disc facing 60 deg pays pi - 60 deg; leaving costs as much.
    t = rewards.imagenav_reward(atg, False, 0.9, 1.15, 60 * DEG, 60 * DEG)[1]
    assert float(t["angle"]) == pytest.approx(math.pi - 60 * DEG, abs=1e-6)
    t = rewards.imagenav_reward(atg, False, 1.15, 0.9, 60 * DEG, 60 * DEG)[1]
    assert float(t["angle"]) == pytest.approx(-(math.pi - 60 * DEG), abs=1e-6)
    with pytest.raises(ValueError, match="task.angle_reward"):
        TaskConfig(angle_reward="fixed")


def test_success_and_angle_success():
    # STOP inside 1 m facing 10 deg off: 5 + 5 - 0.01.
    total, t = _reward(stop=True, distance=0.5, prev_distance=0.5, angle=10 * DEG, prev_angle=10 * DEG)
    assert (t["success"], t["angle_success"]) == (5.0, 5.0)
    assert total == pytest.approx(9.99)
    # Facing 40 deg off: success only.
    _, t = _reward(stop=True, distance=0.5, prev_distance=0.5, angle=40 * DEG, prev_angle=40 * DEG)
    assert (t["success"], t["angle_success"]) == (5.0, 0.0)
    # Close and facing but not stopping: no success terms.
    _, t = _reward(stop=False, distance=0.5, prev_distance=0.5, angle=0.0, prev_angle=0.0)
    assert (t["success"], t["angle_success"]) == (0.0, 0.0)
    # STOP outside the success distance (habitat's strict <): nothing.
    _, t = _reward(stop=True, distance=1.0, prev_distance=1.0, angle=0.0, prev_angle=0.0)
    assert (t["success"], t["angle_success"]) == (0.0, 0.0)


def test_zson_vs_psl_reward_when_goal_view_looks_down():
    # Goal view pitched 30 deg down, agent level and facing the goal yaw, STOP at 0.5 m:
    # ZSON sees 30 deg (> 25): no angle success; PSL: angle success.
    def r(kind):
        a = rewards.angle_to_goal(kind, 0.3, 0.3, -30 * DEG)
        return _reward(stop=True, distance=0.5, prev_distance=0.5, angle=a, prev_angle=a)[1]
    assert r("zson")["angle_success"] == 0.0
    assert r("psl")["angle_success"] == 5.0


def test_vmappable_and_bad_type():
    n = 8
    d = np.linspace(0.2, 3.0, n).astype(np.float32)
    total, terms = jax.vmap(lambda s, x: rewards.imagenav_reward(TASK, s, x, x + 0.1, 0.1, 0.2))(
        np.ones(n, bool), d)
    chex.assert_shape([total, *terms.values()], (n,))
    np.testing.assert_allclose(terms["success"], np.where(d < 1.0, 5.0, 0.0))
    with pytest.raises(ValueError, match="reward_type"):
        rewards.angle_to_goal("exact", 0.0, 0.0, 0.0)
