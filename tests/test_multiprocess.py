"""train.py over two processes (jax.distributed on localhost, one CPU device each, gloo collectives)
== the same run in one process with two CPU devices; only process 0 writes the run's logs."""
import csv
import glob
import os
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from configs.tiny import get_config
from psljax import checkpoint, distributed, experiment

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
UPDATES = 2
# Process 1 always compiles afresh: on CPU, JAX 0.10.2's cache key differs per process and only
# process 0 writes the persistent cache (about 40 s on 2 idle cores; a cold cache, minutes).
TIMEOUT_S = 600

# `python train.py ARGS` that also saves the final params and last loss to argv[1] (.npz).
WORKER = """
import sys
import jax, numpy as np
import train
runner, last = train.main(sys.argv[2:])
np.savez(sys.argv[1], *jax.tree.leaves(jax.device_get(runner.learner.params)), loss=last["loss/loss"])
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def losses(run_dir) -> list[float]:
    with open(os.path.join(run_dir, "metrics.csv")) as f:
        return [float(r["loss/loss"]) for r in csv.DictReader(f)]


def test_two_processes_train_like_one_process_with_two_devices(tmp_path):
    """Processes 0 and 1 (one device each) end with the same params, equal to one process with two
    devices; the run has one directory, process 0's metrics only, and a checkpoint of both."""
    from conftest import _CACHE  # the suite's persistent compilation cache
    config = get_config()
    store_dir = str(tmp_path / "store")
    experiment.build(config, store_dir)  # the goal-view store, built once for the three runs below
    steps = UPDATES * config.ppo.num_envs * config.ppo.rollout_len
    args = ["--config=configs/tiny.py", f"--config.total_steps={steps}", f"--cache-dir={store_dir}", "--no-progress"]
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_COMPILATION_CACHE_DIR=os.path.abspath(_CACHE), XLA_FLAGS="")
    port = free_port()
    runs = {"single": (args + [f"--workdir={tmp_path / 'single'}"],
                       dict(env, XLA_FLAGS="--xla_force_host_platform_device_count=2"))}
    for i in range(2):
        runs[f"process{i}"] = (args + [f"--workdir={tmp_path / 'multi'}", "--config.distributed=true"],
                               dict(env, JAX_COORDINATOR_ADDRESS=f"localhost:{port}", JAX_NUM_PROCESSES="2",
                                    JAX_PROCESS_ID=str(i)))
    procs, deadline = {}, time.time() + TIMEOUT_S
    log = lambda name: (tmp_path / f"{name}.log").read_text()[-3000:]  # noqa: E731
    try:
        for name, (argv, e) in runs.items():
            with open(tmp_path / f"{name}.log", "w") as out:
                procs[name] = subprocess.Popen([sys.executable, "-c", WORKER, str(tmp_path / f"{name}.npz"), *argv],
                                               cwd=ROOT, env=e, stdout=out, stderr=subprocess.STDOUT)
        for name, proc in procs.items():
            try:
                proc.wait(timeout=max(1.0, deadline - time.time()))
            except subprocess.TimeoutExpired:
                pytest.fail(f"{name} still running after {TIMEOUT_S}s:\n{log(name)}")
            assert proc.returncode == 0, f"{name} failed:\n{log(name)}"
    finally:
        for proc in procs.values():
            proc.kill()
            proc.wait()

    p0, p1, single = (np.load(tmp_path / f"{name}.npz") for name in ("process0", "process1", "single"))
    params = [k for k in single.files if k != "loss"]
    for k in params + ["loss"]:
        np.testing.assert_array_equal(p0[k], p1[k])  # replicated: the same on both processes
        np.testing.assert_allclose(p0[k], single[k], rtol=1e-5, atol=1e-6)
    (run_dir,) = glob.glob(str(tmp_path / "multi" / "*"))  # process 1 took process 0's run name
    (single_dir,) = glob.glob(str(tmp_path / "single" / "*"))
    assert len(losses(run_dir)) == UPDATES  # one row per update: process 1 wrote none
    np.testing.assert_allclose(losses(run_dir), losses(single_dir), rtol=1e-5, atol=1e-6)
    assert checkpoint.latest_step(run_dir) == UPDATES


def test_half_a_process_layout_is_refused(monkeypatch):
    monkeypatch.setenv("JAX_NUM_PROCESSES", "2")
    monkeypatch.delenv("JAX_PROCESS_ID", raising=False)
    with pytest.raises(ValueError, match="JAX_NUM_PROCESSES = '2', JAX_PROCESS_ID = None: set both or neither"):
        distributed.initialize()
