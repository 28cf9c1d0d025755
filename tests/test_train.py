"""train.py end to end on the tiny recipe (one real 2-room house, real NavEnv, tiny random CLIP):
exact resume, learning beats a random policy, CLI overrides and bad inputs failing early."""
import csv
import glob
import json
import os
import signal
import subprocess
import sys
import time
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import train
from configs.tiny import get_config
from conftest import damage_checkpoint
from envs.physics import NUM_ACTIONS
from psljax import checkpoint, config_check, experiment, training


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return str(tmp_path_factory.mktemp("store-cache"))


def params_of(runner):
    return [np.asarray(x) for x in jax.tree.leaves(jax.device_get(runner.learner.params))]


def test_resume_continues_exactly(tmp_path, cache_dir, capsys):
    """4 updates straight == 2 updates, then --resume for 2 more (identical parameters, counters,
    and checkpoints written where the config says). The resumed config.json lacks the keys added
    after runs were made (config_check.ADDED_KEYS), as an older run's does."""
    config = get_config()
    per_update = config.ppo.num_envs * config.ppo.rollout_len
    config.total_steps = 4 * per_update
    straight, _ = training.train(config, str(tmp_path / "straight"), cache_dir=cache_dir, progress=False)

    config = get_config()
    config.total_steps = 2 * per_update
    training.train(config, str(tmp_path / "split"), cache_dir=cache_dir, progress=False)
    older = json.load(open(tmp_path / "split" / "config.json"))
    del older["encoder_init"], older["agent"]["goal_fusion"]
    json.dump(older, open(tmp_path / "split" / "config.json", "w"))
    cfg, run_dir = train.resolve_config(*train.parse_args(["--resume", str(tmp_path / "split"),
                                                           f"--config.total_steps={4 * per_update}",
                                                           "--no-progress", f"--cache-dir={cache_dir}"]))
    assert "predates the config keys agent.goal_fusion, encoder_init" in capsys.readouterr().err
    config_check.load_run_config(run_dir)            # a second read of the same file: no second note
    assert "predates" not in capsys.readouterr().err
    assert (cfg.agent.goal_fusion, cfg.encoder_init) == ("late", "")
    resumed, last = training.train(cfg, run_dir, resume=True, cache_dir=cache_dir, progress=False)

    assert int(resumed.learner.update_step) == int(straight.learner.update_step) == 4
    for a, b in zip(params_of(straight), params_of(resumed)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(jax.random.key_data(straight.learner.key), jax.random.key_data(resumed.learner.key))
    assert last["env_steps"] == 4 * per_update
    rows = open(tmp_path / "split" / "metrics.csv").read().strip().splitlines()
    assert len(rows) == 1 + 4 and rows[0].startswith("env_steps,")
    assert checkpoint.latest_step(str(tmp_path / "split")) == 4
    saved = json.load(open(tmp_path / "split" / "config.json"))
    assert saved["ppo"]["num_envs"] == config.ppo.num_envs
    # lean checkpoints: every env's state but no frames (rendered again on resume, bit for bit above)
    import orbax.checkpoint as ocp
    shapes = checkpoint.manager(str(tmp_path / "split"), 1).restore(
        2, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]["shapes"]
    assert any("agent_xy" in k for k in shapes) and not any("obs" in k for k in shapes)


def test_added_keys_fill_only_what_is_absent():
    """with_added_keys sets an absent added key to its old behaviour, keeps one that is present,
    and creates no section the config lacks; validate reads the encoder_init file at a run's
    start only."""
    from psljax import config_check
    filled, added = config_check.with_added_keys({"agent": {"kind": "psl"}, "encoder_init": "x.npz"})
    assert filled == {"agent": {"kind": "psl", "goal_fusion": "late", "num_actions": NUM_ACTIONS}, "encoder_init": "x.npz",
                      "encoder_frozen": False, "init_from": ""}
    assert added == ["agent.goal_fusion", "encoder_frozen", "init_from", "agent.num_actions"]
    assert config_check.with_added_keys({}) == ({"encoder_init": "", "encoder_frozen": False, "init_from": ""},
                                               ["encoder_init", "encoder_frozen", "init_from"])
    config = get_config()
    config.encoder_init = "/nonexistent/encoder.npz"
    with pytest.raises(ValueError, match="encoder_init"):
        config_check.validate(config)
    config_check.validate(config, resumed=True)


def test_bad_resumes_change_nothing(tmp_path, cache_dir):
    config = get_config()
    config.total_steps = config.ppo.num_envs * config.ppo.rollout_len * 2
    training.train(config, str(tmp_path), cache_dir=cache_dir, progress=False)
    config.agent.core_hidden = 32
    with pytest.raises(ValueError, match=r"agent.core_hidden: 64 \(checkpoint\) vs 32 \(now\)"):
        training.train(config, str(tmp_path), resume=True, cache_dir="/nonexistent/never-built", progress=False)


    # a damaged checkpoint, found only after the houses and store are built: one line naming it, and
    # the run's config.json keeps the values it had (it was rewritten before the restore once)
    config = get_config()
    config.total_steps *= 10
    saved = (tmp_path / "config.json").read_text()
    damage_checkpoint(tmp_path, 2, "state")
    with pytest.raises(checkpoint.DamagedCheckpoint, match="checkpoint 2 .* is damaged"):
        training.train(config, str(tmp_path), resume=True, cache_dir=cache_dir, progress=False)
    assert (tmp_path / "config.json").read_text() == saved


def test_init_from_starts_a_new_run_from_a_shipped_policy(tmp_path, cache_dir, capsys):
    """init_from = an exported folder (params alone): the new run's params are the folder's, its
    Adam moments, env steps and environments are fresh, and train.py trains it on with other PPO
    settings. A missing folder or another architecture fails in validate, before anything is built."""
    from psljax import export, policy, ppo
    per_update = get_config().ppo.num_envs * get_config().ppo.rollout_len
    config = get_config()
    config.total_steps = 2 * per_update
    first, _ = training.train(config, str(tmp_path / "first"), cache_dir=cache_dir, progress=False)
    shipped = export.export_policy(str(tmp_path / "first"), str(tmp_path / "ship"))

    config = get_config()
    config.init_from, config.seed, config.ppo.lr = shipped, 5, 1e-4
    config_check.validate(config)
    ex = experiment.build(config, cache_dir)
    trainer = ppo.make_train(config, ex.env, ex.clip_fn)
    frozen = experiment.frozen_params(ex, config)
    runner = training.initial_runner(trainer, config, jax.random.key(5), frozen)
    assert "policy params from init_from" in capsys.readouterr().out
    for a, b in zip(params_of(first), params_of(runner)):
        np.testing.assert_array_equal(a, b)
    fresh = trainer.init(jax.random.key(5), frozen)
    assert not all(np.array_equal(a, b) for a, b in zip(params_of(first), params_of(fresh)))
    for a, b in zip(jax.tree.leaves(runner.learner.opt_state), jax.tree.leaves(fresh.learner.opt_state)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # Adam's moments: zero, as a new run's
    assert int(runner.learner.update_step) == 0

    cfg, run_dir = train.resolve_config(*train.parse_args(["--config=configs/tiny.py", f"--config.init_from={shipped}",
                                                           "--config.ppo.lr=1e-4",
                                                           f"--config.total_steps={per_update}",
                                                           f"--workdir={tmp_path}", "--name=tuned"]))
    training.train(cfg, run_dir, cache_dir=cache_dir, progress=False)
    with open(os.path.join(run_dir, "metrics.csv")) as f:
        assert int(float(next(csv.DictReader(f))["env_steps"])) == per_update  # counted from 0
    assert json.load(open(os.path.join(run_dir, "config.json")))["init_from"] == shipped

    config = get_config()
    config.init_from = str(tmp_path / "missing")
    with pytest.raises(ValueError, match=r"init_from = '.*missing': .*no checkpoint"):
        training.train(config, str(tmp_path / "x"), cache_dir="/nonexistent/never-built", progress=False)
    config.init_from, config.agent.core_hidden = shipped, 32
    with pytest.raises(ValueError, match=r"init_from = '.*ship' \(update 2\) holds another policy than this "
                                         r"config's: agent.core_hidden: 64 \(checkpoint\) vs 32 \(now\)"):
        training.train(config, str(tmp_path / "x"), cache_dir="/nonexistent/never-built", progress=False)
    assert not os.path.exists(tmp_path / "x")
    assert policy.load_policy(shipped).step == 2


def test_training_beats_a_random_policy(tmp_path, cache_dir):
    """ImageNav on one small house (goals 1-2.5 m away): the sampled policy's success over the last
    32 of 320 updates clearly beats uniformly random actions on the same env (fixed seeds)."""
    config = get_config()
    config.total_steps = 320 * config.ppo.num_envs * config.ppo.rollout_len
    training.train(config, str(tmp_path), cache_dir=cache_dir, progress=False)
    with open(tmp_path / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    tail = rows[-32:]
    count = np.array([float(r["episode/count"]) for r in tail])
    success = np.nan_to_num(np.array([float(r["episode/success"]) for r in tail]))
    trained = float((success * count).sum() / count.sum())

    env = experiment.build(config, cache_dir).env
    n, steps = 64, 96

    @jax.jit
    def random_success(key):
        states = env.reset_batch(jax.random.split(key, n))

        def step(s, k):
            s = env.step_batch(s, jax.random.randint(k, (n,), 0, env.action_size))
            return s, (s.done, s.metrics["success"])
        _, (done, succ) = jax.lax.scan(step, states, jax.random.split(key, steps))
        return jnp.sum(done * succ), jnp.sum(done)

    hits, episodes = (float(x) for x in random_success(jax.random.key(1)))
    random = hits / episodes
    print(f"success: trained {trained:.3f} of {count.sum():.0f} episodes, random {random:.3f} of {episodes:.0f}")
    # measured (2-core CPUs, seeds fixed): trained 0.153 on one machine and 0.095 on another (XLA's
    # CPU code differs between them), random 0.038. So the test asks for a gain beyond chance: a
    # one-sided two-proportion z above 3.3 (p < 5e-4), and at least twice the random rate.
    pooled = (trained * count.sum() + hits) / (count.sum() + episodes)
    z = (trained - random) / np.sqrt(pooled * (1 - pooled) * (1 / count.sum() + 1 / episodes))
    assert z > 3.3 and trained > 2 * random, (trained, random, z)


def test_cli_overrides_and_variants():
    config, run_dir = train.resolve_config(*train.parse_args([
        "--config", "configs/psl.py:spm_gvs", "--config.ppo.num_envs=512", "--config.store.pitches_deg=(0, 30)",
        "--config.augment.enabled=false", "--config.ppo.lr=3e-4", "--config.clip.pretrained=",
        "--config.env.success_distance=0.75", "--config.store.zson_views=true", "--config.store.temperature=50"]))
    assert experiment.task_config(config).success_distance == 0.75  # training's STOP radius (reward and metric)
    settings = experiment.store_settings(config, types.SimpleNamespace(model_id="RN50/openai"))  # reads the id only
    assert settings.zson_views and settings.views_kept == config.store.num_keep + 4  # the goal-view mix reaches the store
    assert config.ppo.num_envs == 512 and config.store.pitches_deg == (0, 30) and config.augment.enabled is False
    assert config.ppo.lr == 3e-4 and isinstance(config.ppo.lr, float)
    assert config.clip.pretrained == ""  # the model's own weights (random for RN50), as bench_train's --random-clip
    tiny, _ = train.resolve_config(*train.parse_args(["--config=configs/tiny.py", "--config.clip.pretrained=openai"]))
    assert tiny.clip.pretrained == "openai"  # a recipe's None stays a str field the command line can set
    with pytest.raises(AttributeError, match="locked"):  # a typo in code cannot add a key after the CLI
        config.ppo.num_env = 3
    assert config.name == "psl-spm_gvs" and config.agent.kind == "psl" and config.env.reward_type == "zson"
    assert os.path.basename(run_dir).startswith("psl-spm_gvs-")
    with pytest.raises(ValueError, match="unknown config key 'ppo.num_env'; did you mean 'ppo.num_envs'"):
        train.resolve_config(*train.parse_args(["--config.ppo.num_env=3"]))
    with pytest.raises(ValueError, match="--config.ppo.lr=fast: could not convert string to float"):
        train.resolve_config(*train.parse_args(["--config.ppo.lr=fast"]))
    with pytest.raises(ValueError, match="unknown ablation row 'nope'"):
        train.resolve_config(*train.parse_args(["--config=configs/psl.py:nope"]))


@pytest.mark.parametrize("override,error,match", [
    ({"ppo.num_minibatches": 3}, ValueError, "ppo.num_minibatches = 3 does not divide"),
    ({"env.goal_store": "/nonexistent/store.npz"}, FileNotFoundError, "env.goal_store = '/nonexistent/store.npz'"),
    ({"env.houses": "train"}, ValueError, "env.houses = 'train'"),
    ({"agent.core": "rnn"}, ValueError, "agent.core = 'rnn'"),
])
def test_bad_inputs_fail_before_compiling(tmp_path, cache_dir, override, error, match):
    config = get_config()
    for k, v in override.items():
        section, field = k.split(".")
        config[section][field] = v
    with pytest.raises(error, match=match):
        training.train(config, str(tmp_path), cache_dir=cache_dir, progress=False)


def test_curriculum_opens_every_house_and_goal_at_its_step(tmp_path, cache_dir, capsys):
    """env.curriculum_houses = 1 of 2 houses, env.curriculum_goals = 2 of 8 goals and starts within
    env.curriculum_max_geodesic = 2 m until 2 updates' env steps: the stage is a function of the
    env steps (so a resumed run picks it up), and training switches program once, on time."""
    config = get_config()
    per_update = config.ppo.num_envs * config.ppo.rollout_len
    config.env.houses, config.total_steps = "train:2", 4 * per_update
    config.env.curriculum_houses, config.env.curriculum_goals, config.env.curriculum_steps = 1, 2, 2 * per_update
    config.ppo.updates_per_chunk = 1
    config.env.curriculum_max_geodesic = 2.0
    assert [training.curriculum_stage(config, k * per_update) for k in range(4)] == [(1, 2, 2.0), (1, 2, 2.0),
                                                                                    (0, 0, 0.0), (0, 0, 0.0)]
    _, last = training.train(config, str(tmp_path / "run"), cache_dir=cache_dir, progress=False)
    out = capsys.readouterr().out
    assert out.count("curriculum: ") == 1
    assert (f"episodes from 2 houses and {config.env.num_goals} goals a house, starts up to "
            f"{config.env.max_geodesic:g} m from the goal, from {2 * per_update} env steps on") in out
    assert last["env_steps"] == 4 * per_update
    config.env.curriculum_houses = 0
    assert training.curriculum_stage(config, 0) == (0, 2, 2.0)


def test_nonfinite_loss_names_the_update():
    metrics = {"loss/loss": np.array([0.3, np.nan, 0.1]), "update_step": np.array([7, 8, 9])}
    assert training.first_nonfinite(metrics) == 8
    assert training.first_nonfinite({"loss/loss": np.array([0.3]), "update_step": np.array([7])}) is None


def logged_rows(run_dir) -> int:
    """Updates written to a run's metrics.csv so far (0 before its first write)."""
    path = os.path.join(run_dir, "metrics.csv")
    return max(0, len(open(path).read().splitlines()) - 1) if os.path.exists(path) else 0


def test_ctrl_c_writes_a_final_checkpoint(tmp_path, cache_dir):
    """SIGINT to a running `python train.py`: it exits cleanly after writing a checkpoint of the
    latest state (no periodic checkpoint is due in this run), and the metrics logged so far stay."""
    from conftest import _CACHE  # the suite's persistent compilation cache
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    cmd = [sys.executable, "train.py", "--config=configs/tiny.py", "--config.total_steps=100000000",
           "--config.log.checkpoint_every=1000000000", f"--workdir={tmp_path}", "--name=sigint",
           f"--cache-dir={cache_dir}", "--no-progress"]
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=os.path.abspath(_CACHE), PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(cmd, cwd=root, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    try:
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("compile "):
                break
        run_dir = glob.glob(str(tmp_path / "sigint-*"))[0]
        deadline = time.time() + 120
        while time.time() < deadline and logged_rows(run_dir) < 2:
            time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=300)
    finally:
        proc.kill()
    out = "".join(lines) + out
    assert proc.returncode == 0, out[-3000:]
    assert "interrupted (SIGINT): writing a final checkpoint" in out
    assert "final checkpoint of update" in out
    logged = logged_rows(run_dir)
    assert logged >= 2
    assert checkpoint.latest_step(run_dir) >= logged


def test_store_prebuild_cli_builds_what_training_reuses(tmp_path, capsys):
    """`python -m psljax.experiment --config=...` builds the recipe's store on the host (for a GPU
    run that carries it); a later build of the same recipe reuses the file as it is."""
    experiment._main(["--config=configs/tiny.py", "--config.env.num_goals=4", f"--cache-dir={tmp_path}"])
    assert "1 houses, goal-view store (1, 4, 4, 32)" in capsys.readouterr().out
    (path,) = glob.glob(str(tmp_path / "store-*.npz"))
    stamp = os.stat(path).st_mtime_ns
    config = get_config()
    config.env.num_goals = 4
    ex = experiment.build(config, str(tmp_path))
    assert os.stat(path).st_mtime_ns == stamp and ex.store.embeddings.shape == (1, 4, 4, 32)


def test_training_benchmark_writes_its_figures(tmp_path, cache_dir):
    """`python -m psljax.bench_train` on the tiny recipe runs to the end and writes its JSON: the
    GPU sweep reads that file, so a crash after the timing loses the figures."""
    from psljax import bench_train
    out = tmp_path / "train.json"
    printed = bench_train.main(["--config=configs/tiny.py", "--repeats", "1", "--cache-dir", cache_dir,
                                "--json", str(out), "--config.ppo.updates_per_chunk=1"])
    written = json.loads(out.read_text())
    assert written == printed and written["name"] == "tiny" and written["num_envs"] == 8
    parts = [written[k] for k in ("env_step_s", "clip_s", "agent_forward_s", "ppo_epochs_s")]
    assert min(parts) >= 0 and written["clip_s"] > 0 and written["train_frames_per_s"] > 0
    assert sum(parts) <= 1.5 * written["update_s"] + 1e-3


def test_training_benchmark_keeps_the_figures_of_a_cut_off_run(tmp_path, cache_dir, monkeypatch):
    """A sweep's time limit that stops the benchmark during the env-only timing leaves the JSON
    with the compile time and the training frames/s already measured, and nothing after them."""
    from psljax import bench_train
    calls, best = [], bench_train._best

    def best_then_cut_off(fn, repeats):
        calls.append(fn)
        if len(calls) == 2:  # the env-only rollout, after the training chunk
            raise KeyboardInterrupt
        return best(fn, repeats)

    monkeypatch.setattr(bench_train, "_best", best_then_cut_off)
    out = tmp_path / "train.json"
    with pytest.raises(KeyboardInterrupt):
        bench_train.main(["--config=configs/tiny.py", "--repeats", "1", "--cache-dir", cache_dir,
                          "--json", str(out), "--config.ppo.updates_per_chunk=1"])
    written = json.loads(out.read_text())
    assert written["compile_s"] > 0 and written["train_frames_per_s"] > 0 and written["build_s"] >= 0
    assert "env_frames_per_s" not in written and "ppo_epochs_s" not in written
