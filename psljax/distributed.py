"""One run over several processes (hosts): jax.distributed set-up from the environment, and values
that every process must share (the run directory) taken from process 0."""
from __future__ import annotations

import os

import jax
import numpy as np
from jax.experimental import multihost_utils

_MAX_TEXT = 4096  # bytes of a broadcast string (a path)


def initialize() -> None:
    """`jax.distributed.initialize()` with the process layout from the environment:
    JAX_COORDINATOR_ADDRESS (host:port of process 0; JAX reads it), JAX_NUM_PROCESSES and
    JAX_PROCESS_ID. With the last two unset, JAX detects the layout (Slurm, Open MPI, Cloud TPU)."""
    num, index = os.environ.get("JAX_NUM_PROCESSES"), os.environ.get("JAX_PROCESS_ID")
    if (num is None) != (index is None):
        raise ValueError(f"JAX_NUM_PROCESSES = {num!r}, JAX_PROCESS_ID = {index!r}: set both or neither")
    jax.distributed.initialize(num_processes=None if num is None else int(num),
                               process_id=None if index is None else int(index))


def from_process_0(text: str) -> str:
    """Process 0's `text` on every process (e.g. a run directory named by each host's own clock)."""
    data = text.encode()
    if len(data) > _MAX_TEXT:
        raise ValueError(f"{text[:80]!r}...: longer than {_MAX_TEXT} bytes")
    buf = np.zeros(_MAX_TEXT, np.uint8)
    buf[:len(data)] = np.frombuffer(data, np.uint8)
    return bytes(multihost_utils.broadcast_one_to_all(buf)).rstrip(b"\0").decode()
