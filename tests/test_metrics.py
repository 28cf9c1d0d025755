"""Habitat metrics on hand-made trajectories: straight path, detour, failure, blocked step."""
import jax
import numpy as np
import pytest

from envs import metrics

SUCCESS_DISTANCE = 1.0


def _run(xys, collided, stop_last, final_distance, start_distance):
    """Feed a trajectory of positions (T+1, 2) through EpisodeStats; metrics after the last step."""
    stats = metrics.EpisodeStats.start(start_distance)
    for a, b, c in zip(xys[:-1], xys[1:], collided):
        stats = stats.update(np.float32(a), np.float32(b), c)
    out = metrics.navigation_metrics(stats, stop_last, final_distance, SUCCESS_DISTANCE)
    return {k: float(v) for k, v in out.items()}


def test_straight_path_spl_one():
    # Start 3 m from the goal (geodesic = euclidean here); 8 steps of 0.25 m, then STOP at 1 m - 1 cm.
    xys = [(0.25 * i, 0.0) for i in range(9)] + [(2.0, 0.0)]
    m = _run(xys, [False] * 9, True, 0.99, 2.99)
    assert m["success"] == 1.0
    assert m["num_steps"] == 9 and m["collisions"] == 0
    # l = 2.0 < l* = 2.99, so spl = 1.
    assert m["spl"] == pytest.approx(1.0)
    assert m["soft_spl"] == pytest.approx(1 - 0.99 / 2.99)
    assert m["distance_to_goal"] == pytest.approx(0.99)


def test_detour():
    # l* = 2 m, the agent walks 1 m up, 2 m across, 1 m down (l = 4 m) and stops on the goal.
    xys = [(0, 0), (0, 1), (1, 1), (2, 1), (2, 0)]
    m = _run(xys, [False] * 4, True, 0.0, 2.0)
    assert m["spl"] == pytest.approx(2.0 / 4.0)
    assert m["soft_spl"] == pytest.approx(2.0 / 4.0)


def test_failure_soft_spl():
    # STOP 1.5 m away after 1 m of straight progress from d_0 = 2.5: no success, soft spl from progress.
    xys = [(0, 0), (0.5, 0), (1.0, 0)]
    m = _run(xys, [False, False], True, 1.5, 2.5)
    assert m["success"] == 0.0 and m["spl"] == 0.0
    assert m["soft_spl"] == pytest.approx((1 - 1.5 / 2.5) * 1.0)
    # Ending farther than the start: soft spl clipped at 0; not stopping: no success even when close.
    assert _run(xys, [False, False], True, 3.0, 2.5)["soft_spl"] == 0.0
    assert _run(xys, [False, False], False, 0.2, 2.5)["success"] == 0.0


def test_blocked_step_adds_no_length():
    # The second MOVE_FORWARD is blocked: position unchanged, a collision counted, l unchanged.
    xys = [(0, 0), (0.25, 0), (0.25, 0), (0.5, 0)]
    m = _run(xys, [False, True, False], True, 0.5, 0.4)
    assert m["collisions"] == 1 and m["num_steps"] == 3
    # l = 0.5 > l* = 0.4
    assert m["spl"] == pytest.approx(0.4 / 0.5, rel=1e-6)


def test_zero_start_distance_and_vmap():
    m = _run([(0, 0)], [], True, 0.0, 0.0)
    assert m["success"] == 1.0 and m["spl"] == 1.0 and m["soft_spl"] == 1.0
    n = 8
    d = np.linspace(0.0, 2.0, n, dtype=np.float32)
    stats = jax.vmap(metrics.EpisodeStats.start)(np.full(n, 2.0, np.float32))
    stats = jax.vmap(metrics.EpisodeStats.update)(stats, np.zeros((n, 2), np.float32),
                                                  np.ones((n, 2), np.float32), np.zeros(n, bool))
    out = jax.jit(jax.vmap(lambda s, x: metrics.navigation_metrics(s, True, x, SUCCESS_DISTANCE)))(stats, d)
    np.testing.assert_allclose(out["success"], (d < 1.0).astype(np.float32))
    np.testing.assert_allclose(out["spl"], np.where(d < 1.0, 1.0, 0.0), rtol=1e-6)
    np.testing.assert_allclose(stats.path_length, np.sqrt(2.0), rtol=1e-6)
