"""envs.timing.timed, the one benchmark timer: what it calls and what it reports."""
import jax.numpy as jnp
import pytest

from envs.timing import timed


@pytest.mark.parametrize("pipelined", [False, True])
def test_timed_calls_warmup_then_repeats_and_returns_the_last_result(pipelined):
    calls = []

    def fn():
        calls.append(len(calls))
        return jnp.asarray(len(calls))

    t = timed(fn, repeats=4, pipelined=pipelined, warmup=2)
    assert len(calls) == 2 + 4 and int(t.result) == 6
    assert t.first_s > 0 and 0 < t.best_s <= t.median_s
    if pipelined:
        assert t.best_s == t.median_s  # the mean per call of one stream


def test_timed_refuses_no_repeats():
    with pytest.raises(ValueError, match="repeats = 0"):
        timed(lambda: 0, repeats=0)
