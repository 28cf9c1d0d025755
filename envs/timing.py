"""The one timer every benchmark uses (envs and psljax alike): a first call that includes
compilation, then timed repeats. Benchmarks are scripts that print figures, never timed tests."""
from __future__ import annotations

import statistics
import time
from typing import Any, Callable, NamedTuple

import jax


class Timing(NamedTuple):
    first_s: float    # the first call, compilation included
    best_s: float     # fastest repeat (per call)
    median_s: float   # median repeat (per call)
    result: Any       # what the last call returned


def timed(fn: Callable[[], Any], repeats: int = 3, sync: Callable = jax.block_until_ready,
          pipelined: bool = False, warmup: int = 1) -> Timing:
    """Time `fn()` (no arguments) after `warmup` untimed-but-reported calls (first_s is the first
    one's time). sync(x) waits for x and returns it: jax.block_until_ready, or a torch peer's
    cuda synchronize. Each repeat is timed alone, or with pipelined=True the repeats are
    dispatched back to back and waited for once (throughput of a stream of calls; best = median =
    the mean per call)."""
    if repeats < 1 or warmup < 1:
        raise ValueError(f"timed: repeats = {repeats} and warmup = {warmup} must be >= 1")
    t0 = time.perf_counter()
    result = sync(fn())
    first = time.perf_counter() - t0
    for _ in range(warmup - 1):
        result = sync(fn())
    if pipelined:
        t0 = time.perf_counter()
        for _ in range(repeats):
            result = fn()
        sync(result)
        mean = (time.perf_counter() - t0) / repeats
        return Timing(first, mean, mean, result)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = sync(fn())
        times.append(time.perf_counter() - t0)
    return Timing(first, min(times), statistics.median(times), result)
