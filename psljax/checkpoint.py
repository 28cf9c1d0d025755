"""Run checkpoints: orbax directories `<run>/checkpoints/<update>/` holding the whole training state
(params, Adam state, RNG, step counters, every env's state and recurrent state, so a resumed run
continues exactly; train.py leaves out the envs' observations, which are rendered again from their
states on resume: `ppo.Trainer.lean`) and the config JSON beside it.

PRNG key arrays are stored as their uint32 key data and wrapped again on restore.
"""
from __future__ import annotations

import json
import os
from typing import Any

import jax
import orbax.checkpoint as ocp

from psljax import config_check

# Config sections whose change makes a checkpoint unusable (architecture, batch layout, world).
BINDING_KEYS = ("agent", "clip", "env", "store", "ppo.num_envs", "ppo.rollout_len", "ppo.lr_decay")  # lr_decay: the Adam state's shape


def _is_key(x) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _keys_to_data(tree):
    return jax.tree.map(lambda x: jax.random.key_data(x) if _is_key(x) else x, tree)


def _abstract_data(abstract):
    """Abstract tree with key leaves replaced by their key-data shapes (shardings kept)."""
    def one(x):
        if _is_key(x):
            data = jax.eval_shape(jax.random.key_data, x)
            return jax.ShapeDtypeStruct(data.shape, data.dtype, sharding=getattr(x, "sharding", None))
        return x
    return jax.tree.map(one, abstract)


def _wrap_keys(tree, abstract):
    return jax.tree.map(lambda x, a: jax.random.wrap_key_data(x) if _is_key(a) else x, tree, abstract)


def _shapes(tree) -> dict:
    return {jax.tree_util.keystr(p): list(x.shape) for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]}


class DamagedCheckpoint(ValueError):
    """A checkpoint that cannot be read back; the message names the step and how to go on."""


class _Manager(ocp.CheckpointManager):
    """A CheckpointManager whose restore reports a damaged checkpoint in one line (DamagedCheckpoint)
    instead of orbax's and tensorstore's pages."""

    def restore(self, step, *args, **kwargs):
        try:
            return super().restore(step, *args, **kwargs)
        except Exception as err:  # orbax raises ValueError, KeyError, OSError, RuntimeError, ... for damage
            folder = os.path.join(str(self.directory), str(step))
            earlier = [s for s in self.all_steps() if s < step]
            how = (f"evaluate an earlier one with --checkpoint {earlier[-1]}, or resume from it by moving "
                   f"{folder} out of the way" if earlier else "no earlier checkpoint is left to fall back on")
            first = " ".join(str(err).split())[:200]
            raise DamagedCheckpoint(f"checkpoint {step} ({folder}) is damaged ({type(err).__name__}: {first}); "
                                    f"{how}") from None


def manager(run_dir: str, keep: int) -> ocp.CheckpointManager:
    """A synchronous CheckpointManager over `<run_dir>/checkpoints`, keeping the last `keep`; it
    creates the folder only when it first saves. Restoring a damaged checkpoint raises
    DamagedCheckpoint."""
    return _Manager(
        os.path.abspath(os.path.join(run_dir, "checkpoints")),
        options=ocp.CheckpointManagerOptions(max_to_keep=keep, enable_async_checkpointing=False, create=False),
        item_names=("state", "meta"))


def save(mngr: ocp.CheckpointManager, step: int, state: Any, config_json: str) -> None:
    """Write checkpoint `step`: state (any pytree; keys as data) and the config."""
    data = _keys_to_data(state)
    items = {"state": ocp.args.StandardSave(data),
             "meta": ocp.args.JsonSave({"config": json.loads(config_json), "step": int(step),
                                        "shapes": _shapes(data)})}
    mngr.save(int(step), args=ocp.args.Composite(**items))
    mngr.wait_until_finished()


def _get(cfg: dict, dotted: str):
    for part in dotted.split("."):
        cfg = cfg.get(part, {}) if isinstance(cfg, dict) else {}
    return cfg


def _flat(d, prefix=""):
    if not isinstance(d, dict):
        return {prefix: d}
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}.{k}" if prefix else k))
    return out


def config_mismatch(saved: dict, wanted: dict, keys=BINDING_KEYS) -> list[str]:
    """'key: saved vs wanted' for each config value under `keys` (dotted) that differs."""
    diffs = []
    for key in keys:
        a, b = _flat(_get(saved, key), key), _flat(_get(wanted, key), key)
        for k in sorted(set(a) | set(b)):
            va, vb = a.get(k), b.get(k)
            if json.dumps(va) != json.dumps(vb):
                diffs.append(f"{k}: {va!r} (checkpoint) vs {vb!r} (now)")
    return diffs


def latest_step(run_dir: str) -> int | None:
    mngr = manager(run_dir, keep=1_000_000)
    return mngr.latest_step()


def read_meta(run_dir: str, step: int | None = None) -> tuple[int, dict]:
    """(step, saved config dict) of checkpoint `step` (default: the latest), keys added since it was
    written filled in with their old behaviour (config_check.with_added_keys); FileNotFoundError if none."""
    mngr = manager(run_dir, keep=1_000_000)
    step = mngr.latest_step() if step is None else step
    if step is None:
        raise FileNotFoundError(f"{run_dir}: no checkpoint under {os.path.join(run_dir, 'checkpoints')}")
    return step, read_step_meta(mngr, step)["config"]


def read_step_meta(mngr: ocp.CheckpointManager, step: int) -> dict:
    """The meta saved with checkpoint `step`: {"config": dict (keys added since filled in, as in
    config_check.with_added_keys), "shapes": {leaf path: shape}}."""
    meta = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
    return dict(meta, config=config_check.with_added_keys(meta["config"])[0])


def check_compatible(run_dir: str, wanted_config: dict, step: int | None = None) -> int:
    """Raise ValueError listing the binding config fields that differ from the checkpoint's; the step."""
    step, saved = read_meta(run_dir, step)
    diffs = config_mismatch(saved, wanted_config)
    if diffs:
        raise ValueError(f"checkpoint {run_dir} step {step} does not match this config: " + "; ".join(diffs))
    return step


def restore(mngr: ocp.CheckpointManager, step: int, abstract_state: Any):
    """The state of checkpoint `step` shaped (and sharded) like `abstract_state` (jax.eval_shape
    of the trainer's init, with shardings); ValueError naming the first leaf whose shape differs."""
    target = _abstract_data(abstract_state)
    saved = read_step_meta(mngr, step)["shapes"]
    wanted = _shapes(target)
    for path in sorted(set(saved) | set(wanted)):
        if saved.get(path) != wanted.get(path):
            raise ValueError(f"checkpoint step {step}: state{path} has shape {saved.get(path)}, "
                             f"this architecture needs {wanted.get(path)}")
    out = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(target)))
    return _wrap_keys(out["state"], abstract_state)
