"""Train a PSL (or baseline) agent: `python train.py` trains configs/default.py.

  python train.py --config=configs/psl.py --config.ppo.num_envs=512 --name=psl-big
  python train.py --config=configs/psl.py:spm_gvs          # a row of the paper's Table 4
  python train.py --resume runs/default-20260101-120000    # continue exactly where it stopped

Writes runs/<name>-<YYYYmmdd-HHMMSS>/ (config.json, metrics.csv, TensorBoard events, orbax
checkpoints). The loop only calls the jitted `update_chunk`. Ctrl-C or SIGTERM ends the run after the
chunk in flight with a final checkpoint (Ctrl-C twice leaves at once); a non-finite loss stops
training, naming the update, and keeps the last good checkpoint.
"""
from __future__ import annotations

import argparse
import ast
import datetime
import difflib
import importlib.util
import inspect
import json
import math
import os
import signal
import sys
import threading
import time

from ml_collections import ConfigDict

from envs.cli import cli

DEFAULT_CONFIG = os.path.join(os.path.dirname(os.path.abspath(__file__)), "configs", "default.py")


# ----------------------------------------------------------------------------- config
def load_config_file(spec: str) -> ConfigDict:
    """'path.py' or 'path.py:variant' -> get_config() or get_config(variant) of that file;
    ValueError naming the file when it has no get_config or does not take (or needs) a variant."""
    path, _, arg = spec.partition(":")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"--config={spec}: no such file {path!r}")
    root = os.path.dirname(os.path.abspath(__file__))
    if root not in sys.path:
        sys.path.insert(0, root)
    mod_spec = importlib.util.spec_from_file_location(f"_config_{os.path.basename(path)[:-3]}", path)
    module = importlib.util.module_from_spec(mod_spec)
    try:
        mod_spec.loader.exec_module(module)
    except SyntaxError as err:
        raise ValueError(f"--config={spec}: {path} line {err.lineno}: {err.msg}") from None
    get_config = getattr(module, "get_config", None)
    if not callable(get_config):
        raise ValueError(f"--config={spec}: {path} defines no get_config() (a recipe returns its ConfigDict from it)")
    params = inspect.signature(get_config).parameters.values()
    if arg and not params:
        raise ValueError(f"--config={spec}: {path} has no variants (its get_config takes no argument); "
                         f"drop ':{arg}'")
    if not arg and any(p.default is p.empty for p in params):
        raise ValueError(f"--config={spec}: get_config of {path} needs a variant: --config={path}:<variant>")
    try:
        config = get_config(arg) if arg else get_config()
    except TypeError as err:  # ml_collections refuses a value of the wrong type for a recipe field
        raise ValueError(f"--config={spec}: get_config() of {path} failed: {err}") from None
    if not isinstance(config, ConfigDict):
        raise ValueError(f"--config={spec}: get_config() of {path} returned a {type(config).__name__}, "
                         f"not an ml_collections ConfigDict")
    return config


def flat_keys(config: ConfigDict, prefix: str = "") -> list[str]:
    out = []
    for k, v in config.items():
        name = f"{prefix}{k}"
        out.extend(flat_keys(v, name + ".") if isinstance(v, ConfigDict) else [name])
    return out


def _parse_value(text: str, current, key: str):
    """Command-line text -> a value of the type of `current` (ml_collections override style)."""
    if isinstance(current, bool):
        if text.lower() in ("true", "1", "yes"):
            return True
        if text.lower() in ("false", "0", "no"):
            return False
        raise ValueError(f"--config.{key}={text}: expected true or false")
    if isinstance(current, str):
        return text
    try:
        value = ast.literal_eval(text)
    except (ValueError, SyntaxError) as err:
        if current is None:
            return text
        raise ValueError(f"--config.{key}={text}: not a {type(current).__name__} literal") from err
    if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if isinstance(current, (tuple, list)) and isinstance(value, (tuple, list)):
        value = tuple(value)
    if current is not None and not isinstance(value, type(current)):
        raise ValueError(f"--config.{key}={text}: expected a {type(current).__name__}, got {type(value).__name__}")
    return value


def apply_overrides(config: ConfigDict, overrides: list[str]) -> ConfigDict:
    """Apply '--config.a.b=value' overrides; an unknown key is an error naming the closest one."""
    valid = flat_keys(config)
    for item in overrides:
        body = item[len("--config."):]
        key, sep, text = body.partition("=")
        if not sep:
            raise ValueError(f"{item}: expected --config.<key>=<value>")
        if key not in valid:
            close = difflib.get_close_matches(key, valid, n=1, cutoff=0.0)
            raise ValueError(f"unknown config key {key!r}" + (f"; did you mean {close[0]!r}?" if close else ""))
        *sections, field = key.split(".")
        node = config
        for s in sections:
            node = node[s]
        node[field] = _parse_value(text, node[field], key)
    return config


def parse_args(argv: list[str]):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default=None, help="recipe file, optionally 'file.py:variant' (default: configs/default.py)")
    p.add_argument("--workdir", default=None, help="parent folder of run directories (default: runs)")
    p.add_argument("--name", default=None, help="run name (default: the config's name)")
    p.add_argument("--resume", default="", metavar="RUN_DIR", help="continue this run from its latest checkpoint")
    p.add_argument("--cache-dir", default=".cache", help="where goal-view stores built on the fly are kept")
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar (logs still printed)")
    overrides = [a for a in argv if a.startswith("--config.")]
    args = p.parse_args([a for a in argv if not a.startswith("--config.")])
    if args.resume:
        given = [f"--{k}" for k in ("config", "name", "workdir") if getattr(args, k) is not None]
        if given:
            raise ValueError(f"--resume continues {args.resume} with its own config.json, name and folder: "
                             f"drop {', '.join(given)} (change values with --config.<key>=<value>)")
    return args, overrides


def resolve_config(args, overrides) -> tuple[ConfigDict, str]:
    """(config, run_dir). A resumed run starts from its own config.json. The config is validated
    (`psljax.config_check`)."""
    from psljax import config_check
    if args.resume:
        config = apply_overrides(config_check.load_run_config(args.resume), overrides)
        config_check.validate(config)
        return config, args.resume
    config = apply_overrides(load_config_file(args.config or DEFAULT_CONFIG), overrides)
    config_check.validate(config)
    name = config.name if args.name is None else args.name
    if not config_check.NAME.ok(name):
        raise ValueError(f"--name {name!r}: must be {config_check.NAME.want}")
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    return config, os.path.join(args.workdir or "runs", f"{name}-{stamp}")


# ----------------------------------------------------------------------------- training loop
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

    config_check.validate(config)
    ppo.check_config(config, jax.device_count())
    config_json = config.to_json(indent=1)
    if resume:
        step = checkpoint.check_compatible(run_dir, json.loads(config_json))
    else:
        run_log.check_claimable(run_dir, unique)

    t0 = time.time()
    ex = experiment.build(config, cache_dir)
    trainer = ppo.make_train(config, ex.env, ex.clip_fn)
    frozen = jax.device_put(experiment.frozen_params(ex, config), trainer.shardings.learner)
    key = jax.random.key(int(config.seed))
    t_setup, t0 = time.time() - t0, time.time()
    if resume:
        abstract = jax.eval_shape(trainer.init, key, frozen)
        abstract = jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract,
                                _leaf_shardings(abstract, trainer.shardings))
        runner = checkpoint.restore(checkpoint.manager(run_dir, 1), step, abstract)
    else:
        runner = trainer.init(key, frozen)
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
        if mngr.latest_step() != step:
            checkpoint.save(mngr, step, r, config_json)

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


@cli
def main(argv=None):
    args, overrides = parse_args(sys.argv[1:] if argv is None else argv)
    config, run_dir = resolve_config(args, overrides)
    return train(config, run_dir, resume=bool(args.resume), cache_dir=args.cache_dir, progress=not args.no_progress,
                 unique=not args.resume)


if __name__ == "__main__":
    main()
