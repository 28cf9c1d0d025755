"""The training loop behind `python train.py`: build, compile, then call the jitted `update_chunk`
chunk after chunk, logging every update and checkpointing. Ctrl-C or SIGTERM ends the run after
the chunk in flight with a final checkpoint (Ctrl-C twice leaves at once); a non-finite loss stops
training, naming the update, and keeps the last good checkpoint."""
from __future__ import annotations

import json
import math
import os
import signal
import threading
import time

from ml_collections import ConfigDict


def _row(metrics: dict, i: int) -> dict:
    return {k: v[i] for k, v in metrics.items()}


def train(config: ConfigDict, run_dir: str, resume: bool = False, cache_dir: str = ".cache",
          progress: bool = True, unique: bool = False):
    """Train `config` into `run_dir` (checks, builds, compiles, loops). Returns (the final training
    state `ppo.Runner`, the last update's metrics). Raises FloatingPointError on a non-finite loss.

    Every input is checked before anything is built, and nothing is written until the program has
    compiled: then a new run claims `run_dir` (`run_log.claim_run_dir`; one that already holds a
    run is an error, or with `unique` the next free `run_dir-2`, ...), a resumed one replaces its
    config.json."""
    import jax
    if config.distributed:  # before anything touches a device (the imports below may)
        from psljax import distributed
        distributed.initialize()
        run_dir = distributed.from_process_0(run_dir)
    primary = jax.process_index() == 0  # the one process that writes config, logs and the bank
    from tqdm import tqdm

    from envs.files import write_text
    from psljax import checkpoint, config_check, experiment, ppo, run_log, support_bank
    from psljax.run_log import RunLog

    config_check.validate(config, resumed=resume)
    ppo.check_config(config, jax.device_count())
    config_json = config.to_json(indent=1)
    if resume:
        step = checkpoint.check_compatible(run_dir, json.loads(config_json))
    else:
        run_log.check_claimable(run_dir, unique)

    t0 = time.time()
    ex = experiment.build(config, cache_dir)
    # the trainer of one curriculum stage ((open houses, open goals a house, max start distance); 0: all),
    # compiled separately
    stage_trainer = lambda stage: ppo.make_train(config, ex.env.with_curriculum_stage(*stage), ex.clip_fn)  # noqa: E731
    steps_per_update = int(config.ppo.num_envs) * int(config.ppo.rollout_len)  # as ppo.make_train's
    stage = curriculum_stage(config, (step if resume else 0) * steps_per_update)
    trainer = stage_trainer(stage)
    frozen = jax.device_put(experiment.frozen_params(ex, config), trainer.shardings.learner)
    key = jax.random.key(int(config.seed))
    t_setup, t0 = time.time() - t0, time.time()
    if resume:
        abstract = trainer.lean(jax.eval_shape(trainer.init, key, frozen))
        abstract = jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract,
                                _leaf_shardings(abstract, trainer.shardings))
        runner = trainer.unlean(checkpoint.restore(checkpoint.manager(run_dir, 1), step, abstract))
    else:
        runner = initial_runner(trainer, config, key, frozen)
    compiled = trainer.update_chunk.lower(runner, frozen).compile()
    jax.block_until_ready(runner)
    if resume:
        if primary:
            write_text(os.path.join(run_dir, "config.json"), config_json)
    elif primary:
        run_dir = run_log.claim_run_dir(run_dir, config_json, unique=unique)
    if config.distributed:  # every process writes its checkpoint shards into the folder process 0 claimed
        run_dir = distributed.from_process_0(run_dir)
    mngr = checkpoint.manager(run_dir, int(config.log.keep_checkpoints))
    if config.support_bank.enabled and not resume and primary:
        bank = support_bank.support_bank_from_store(ex.store, threshold=float(config.support_bank.threshold),
                                                    capacity=int(config.support_bank.capacity))
        support_bank.save_support_bank(bank, os.path.join(run_dir, support_bank.SUPPORT_BANK_FILE))
        print(f"support bank: {int(bank.count)} of {ex.store.embeddings[..., 0].size} goal views")
    print(f"run {run_dir}: {jax.device_count()} device(s) {jax.devices()[0].platform}, "
          f"{config.ppo.num_envs} envs, {trainer.steps_per_update} steps/update, set-up {t_setup:.1f}s")
    if resume:
        print(f"resumed from update {step}")
    print(f"compile {time.time() - t0:.1f}s")

    def save(r):
        step = int(r.learner.update_step)
        if mngr.latest_step() != step:  # lean: every env's frame is rendered again on resume
            checkpoint.save(mngr, step, trainer.lean(r), config_json)

    log = RunLog(run_dir, bool(config.log.tensorboard)) if primary else None
    total = int(config.total_steps)
    done = int(runner.learner.update_step) * trainer.steps_per_update
    next_ckpt = (math.floor(done / config.log.checkpoint_every) + 1) * config.log.checkpoint_every
    bar = tqdm(total=total, initial=int(done), unit="step", unit_scale=True, disable=not (progress and primary),
               dynamic_ncols=True)
    last, t_train = {}, time.time()
    stop = StopRequest()
    try:
        while done < total and not stop.requested:
            if curriculum_stage(config, done) != stage:  # the curriculum's next stage: a new program
                t, stage = time.time(), curriculum_stage(config, done)
                trainer = stage_trainer(stage)
                compiled = trainer.update_chunk.lower(runner, frozen).compile()
                print(f"curriculum: episodes from {stage[0] or len(ex.house_seeds)} houses and "
                      f"{stage[1] or int(config.env.num_goals)} goals a house, starts up to "
                      f"{stage[2] or float(config.env.max_geodesic):g} m from the goal, from {done} env steps on "
                      f"(compile {time.time() - t:.1f}s)", flush=True)
            t = time.time()
            runner, metrics = compiled(runner, frozen)  # donates the old runner
            metrics = ppo.episode_means(jax.device_get(metrics))
            sps = trainer.steps_per_update * len(metrics["loss/loss"]) / (time.time() - t)
            bad = first_nonfinite(metrics)
            if bad is not None:
                raise FloatingPointError(f"non-finite loss at update {bad}; training stopped, the last good "
                                         f"checkpoint is kept in {run_dir}")
            for i in range(len(metrics["loss/loss"])):
                last = dict(_row(metrics, i), sps=sps, env_steps=int(metrics["update_step"][i]) * trainer.steps_per_update)
                if log:
                    log.write(last["env_steps"], last)
            done = last["env_steps"]
            bar.update(int(done) - bar.n)
            bar.set_postfix(sps=f"{sps:.0f}", ret=f"{last['episode/return']:.2f}",
                            success=f"{last.get('episode/success', float('nan')):.2f}")
            if done >= next_ckpt:
                save(runner)
                next_ckpt = (math.floor(done / config.log.checkpoint_every) + 1) * config.log.checkpoint_every
    except KeyboardInterrupt:  # a second Ctrl-C: leave at once
        print("interrupted twice: leaving without a final checkpoint; the last periodic one is kept")
        raise
    finally:
        stop.restore()
        bar.close()
        if log:
            log.close()
    save(runner)
    if stop.requested:
        print(f"interrupted: final checkpoint of update {int(runner.learner.update_step)} written")
    print(f"trained {done} steps in {time.time() - t_train:.1f}s; run dir {run_dir}")
    return runner, last


def curriculum_stage(config: ConfigDict, env_steps: int) -> tuple[int, int, float]:
    """The curriculum's stage after `env_steps`, (open houses, open goals a house, max start
    distance in m): episodes come from the first env.curriculum_houses houses and their first
    env.curriculum_goals pool goals, with starts at most env.curriculum_max_geodesic m from the goal,
    before env.curriculum_steps, then from all ((0, 0, 0.0); a 0 key opens all of its kind throughout)."""
    if env_steps >= int(config.env.curriculum_steps):
        return 0, 0, 0.0
    return (int(config.env.curriculum_houses), int(config.env.curriculum_goals),
            float(config.env.curriculum_max_geodesic))


def initial_runner(trainer, config: ConfigDict, key, frozen):
    """A new run's training state: `trainer.init`, with the policy params of config.init_from's
    latest checkpoint when set, else the learnable encoder's weights read from config.encoder_init
    when it names a file (Adam's moments start at 0 either way)."""
    runner = trainer.init(key, frozen)
    if config.init_from:
        import jax

        from psljax import checkpoint, policy
        mngr = checkpoint.manager(config.init_from, keep=1_000_000)
        step = mngr.latest_step()
        where = f"init_from = {config.init_from!r} (update {step})"
        old = runner.learner.params
        params = policy.read_params(mngr, step, checkpoint.read_step_meta(mngr, step),
                                    jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype), old), where)
        params = jax.tree.map(lambda p, o: jax.device_put(p, o.sharding), params, old)
        print(f"policy params from {where}; optimiser, RNG and environments start fresh", flush=True)
        runner = runner.replace(learner=runner.learner.replace(params=params))
    elif config.encoder_init:
        from psljax import encoder_pretrain, networks
        encoder = encoder_pretrain.load_encoder(config.encoder_init, networks.agent_config(config.agent))
        params = encoder_pretrain.with_encoder(runner.learner.params, encoder, config.encoder_init)
        runner = runner.replace(learner=runner.learner.replace(params=params))
    return runner


class StopRequest:
    """The first SIGINT or SIGTERM only sets `requested`; the loop ends after the chunk in flight and
    checkpoints it (a signal landing mid-call would otherwise lose the donated state). A second
    SIGINT raises KeyboardInterrupt as usual."""

    def __init__(self):
        self.requested = False
        self._previous = {}
        if threading.current_thread() is threading.main_thread():  # handlers only install there
            self._previous = {s: signal.signal(s, self._handle) for s in (signal.SIGINT, signal.SIGTERM)}

    def _handle(self, signum, frame):
        if self.requested and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.requested = True
        print(f"interrupted ({signal.Signals(signum).name}): writing a final checkpoint after this chunk "
              f"(Ctrl-C again to leave without one)", flush=True)

    def restore(self):
        for s, handler in self._previous.items():
            signal.signal(s, handler)


def first_nonfinite(metrics: dict) -> int | None:
    """The update number of the first update in a chunk whose loss is not finite, else None."""
    import numpy as np
    bad = np.flatnonzero(~np.isfinite(np.asarray(metrics["loss/loss"])))
    return int(metrics["update_step"][bad[0]]) if len(bad) else None


def _leaf_shardings(abstract, prefix):
    """Expand the trainer's sharding prefix (Runner(learner=..., actors=...)) to every leaf."""
    import jax
    return type(abstract)(jax.tree.map(lambda _: prefix.learner, abstract.learner),
                          jax.tree.map(lambda _: prefix.actors, abstract.actors))
