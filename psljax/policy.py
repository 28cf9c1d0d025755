"""The navigation policy, one for training, evaluation and videos (Brax's `make_policy`).

`make_policy(agent_cfg, clip_fn)` owns what lies between an environment's observation and an
action: uint8 frames -> [0, 1] floats, z_s from the frozen CLIP image tower, the previous action
and the episode-start flag (kept in the policy's carry), the NavAgent, and sampling:

    policy = make_policy(agent_cfg, clip_fn)
    carry = policy.init_carry(B)
    action, carry, extras = policy.act((agent_params, frozen), env_obs, carry, key, deterministic)
    carry = carry.replace(first=done)       # after an env step: which envs start a new episode

`load_policy(run_dir, step)` restores one from a run folder (train.py's, or a shipped navigator)
with its params only: neither the optimiser nor the env-state arrays of the checkpoint are read.
`psljax.export` writes such a shipped folder.
"""
from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp

from psljax import augment as augment_lib
from psljax import categorical, networks
from psljax.config_check import load_run_config


@flax.struct.dataclass
class PolicyCarry:
    """What a policy remembers between steps of B envs: core (the NavAgent's recurrent state),
    prev_action (B,) int32 (the last action), first (B,) bool (the next observation starts an
    episode: the core state and previous action are reset)."""

    core: Any
    prev_action: Any
    first: Any


class Policy(NamedTuple):
    """init_carry(B) -> carry; act(params, obs, carry, key, deterministic=False) -> (action (B,)
    int32, carry, extras). obs: the env's observation dict (B, ...); key: one key or keys (B,)
    (`categorical.sample`). An agent policy (`make_policy`) also has agent (the NavAgent),
    prepare (frozen, obs, carry) -> the observation a rollout stores (frames still uint8, z_s,
    prev_action, first) and inputs (stored obs (T, B, ...), aug_key (T, B, 2) or None) -> the
    NavAgent's inputs."""

    init_carry: Callable
    act: Callable
    agent: Any = None
    prepare: Callable | None = None
    inputs: Callable | None = None


def env_inputs(agent_cfg: networks.NetworkConfig) -> tuple:
    """The env observation keys an agent reads (z_s is computed from 'rgb')."""
    return tuple(k for k in ("rgb", "goal", "goal_rgb", "pointgoal") if k in agent_cfg.inputs)


def to_float(frames):
    """uint8 frames -> float32 in [0, 1] (float frames pass through as float32)."""
    return frames.astype(jnp.float32) / 255.0 if frames.dtype == jnp.uint8 else frames.astype(jnp.float32)


def make_policy(agent_cfg: networks.NetworkConfig, clip_fn: Callable | None = None, augment=None,
                store_z_o: bool = False) -> Policy:
    """The NavAgent of `agent_cfg` as a Policy (module docstring); params = (agent params, frozen
    CLIP image params or None).

    clip_fn(frozen, rgb (B, H, W, 3) in [0, 1]) -> (B, D): the frozen CLIP image tower, for kinds
    that read z_s. augment: settings with `jitter` and `pad` (`psljax.augment`), applied to rgb
    where an aug_key is given (training); None: never. Actions: sampled from the categorical
    over the logits, or its argmax when deterministic. store_z_o: `act` stores the learnable
    encoder's output z_o (B, embed_dim) in place of the frame, and `inputs` hands it on, so a
    learner whose encoder is frozen (`encoder_frozen`) never runs the encoder again.
    """
    if "z_s" in agent_cfg.inputs and clip_fn is None:
        raise ValueError(f"agent.kind = {agent_cfg.kind!r} reads the CLIP observation embedding z_s: "
                         "make_policy needs clip_fn")
    agent = networks.NavAgent(agent_cfg)
    keys = env_inputs(agent_cfg)

    def init_carry(b: int) -> PolicyCarry:
        return PolicyCarry(agent.initial_carry(b), jnp.zeros((b,), jnp.int32), jnp.ones((b,), bool))

    def prepare(frozen, obs, carry: PolicyCarry) -> dict:
        stored = {k: obs[k] for k in keys}
        stored.update(prev_action=carry.prev_action, first=carry.first)
        if "z_s" in agent_cfg.inputs:
            stored["z_s"] = jax.lax.stop_gradient(clip_fn(frozen, to_float(obs["rgb"]))).astype(jnp.float32)
        return stored

    def inputs(obs, aug_key=None) -> dict:
        x = {"prev_action": obs["prev_action"], "first": obs["first"]}
        x.update({k: obs[k] for k in ("z_s", "goal", "pointgoal", "z_o") if k in obs})
        for k in ("rgb", "goal_rgb"):
            if k in obs:
                x[k] = to_float(obs[k])
        if "rgb" in x and augment is not None and aug_key is not None:
            x["rgb"] = augment_lib.augment(jax.random.wrap_key_data(aug_key), x["rgb"], augment.jitter, augment.pad)
        return x

    def act(params, obs, carry: PolicyCarry, key, deterministic: bool = False, aug_key=None):
        """extras: obs (what `prepare` stores), logits (B, A), value (B,), log_prob (B,) of the action."""
        agent_params, frozen = params
        stored = prepare(frozen, obs, carry)
        x = inputs(jax.tree.map(lambda a: a[None], stored), None if aug_key is None else aug_key[None])
        (core, logits, value), sown = agent.apply(agent_params, x, carry.core, mutable=["intermediates"])
        logits, value = logits[0], value[0]
        if store_z_o:
            stored = dict({k: v for k, v in stored.items() if k != "rgb"}, z_o=sown["intermediates"]["z_o"][0])
        action = categorical.mode(logits) if deterministic else categorical.sample(key, logits)
        extras = {"obs": stored, "logits": logits, "value": value,
                  "log_prob": categorical.log_prob(categorical.log_probs(logits), action)}
        return action, PolicyCarry(core, action, jnp.zeros_like(carry.first)), extras

    return Policy(init_carry, act, agent, prepare, inputs)


# ----------------------------------------------------------------------------------------------
# Policies of run folders.


class RunPolicy(NamedTuple):
    """A run's policy at one checkpoint: config (ConfigDict), agent_cfg (networks.NetworkConfig), clip
    (CLIPBundle), policy (`make_policy`, shared by every checkpoint of the same architecture and
    CLIP model, so compiled rollouts are too), params = (agent params, frozen CLIP image params or
    None), step (the checkpoint's update number), env_steps = step * num_envs * rollout_len."""

    run_dir: str
    config: Any
    agent_cfg: Any
    clip: Any
    policy: Policy
    params: Any
    step: int
    env_steps: int


run_config = load_run_config  # the ConfigDict of a run folder's config.json (one-line errors)


def checkpoint_steps(run_dir: str) -> list[int]:
    """Saved checkpoint steps (updates) of a run, ascending; FileNotFoundError if the run has no
    config.json or no checkpoint (nothing is created on disk)."""
    import os

    from psljax import checkpoint
    run_config(run_dir)
    folder = os.path.join(run_dir, "checkpoints")
    steps = sorted(checkpoint.manager(run_dir, keep=1_000_000).all_steps()) if os.path.isdir(folder) else []
    if not steps:
        raise FileNotFoundError(f"{run_dir}: no checkpoint under {run_dir}/checkpoints")
    return steps


@functools.lru_cache(maxsize=4)
def _load_vlm(name: str, pretrained, seed: int, dtype: str):
    """config.clip's CLIP bundle, loaded once per process (psljax.experiment registers the offline models)."""
    from psljax import experiment  # noqa: F401  (registers the offline CLIP models)
    from psljax.clip import load_clip
    return load_clip(name, pretrained, seed=seed, dtype=jnp.dtype(dtype))


_POLICIES: dict = {}


def _run_policy(agent_cfg, clip) -> Policy:
    """One Policy per (architecture, CLIP model): clip's params are an argument, its modules are
    fixed by its model id."""
    from psljax.clip import encode_image
    key = (agent_cfg, clip.model_id)
    if key not in _POLICIES:
        _POLICIES[key] = make_policy(agent_cfg, lambda p, rgb: encode_image(clip, p, rgb))
    return _POLICIES[key]


def load_policy(run_dir: str, step="latest", clip=None) -> RunPolicy:
    """Restore the policy of checkpoint `step` ('latest' or an update number) of a run folder:
    only learner.params are read (not the optimiser, RNG or env state).

    The architecture is the checkpoint's own config; its params must have the shapes that
    architecture initialises (ValueError naming the first parameter that differs, e.g. a checkpoint
    written by another architecture), and the run's config.json must agree with it on the
    architecture-binding fields. clip: the run's CLIP bundle when already loaded. Nothing is compiled."""
    from ml_collections import ConfigDict

    from psljax import checkpoint
    steps = checkpoint_steps(run_dir)
    step = steps[-1] if step in (None, "latest") else int(step)
    config = run_config(run_dir)
    mngr = checkpoint.manager(run_dir, keep=1_000_000)
    meta = checkpoint.read_step_meta(mngr, step)
    saved = meta["config"]
    diffs = checkpoint.config_mismatch(saved, config.to_dict())
    if diffs:
        raise ValueError(f"{run_dir} checkpoint {step} was written by another architecture than config.json: "
                         + "; ".join(diffs))
    config = ConfigDict(saved)
    acfg = networks.agent_config(config.agent)
    c = config.clip
    clip = clip if clip is not None else _load_vlm(c.name, c.pretrained, int(c.seed), str(c.dtype))
    size = int(config.env.image_size)
    d = int(clip.embed_dim)
    agent = networks.NavAgent(acfg)
    abstract = jax.eval_shape(agent.init, jax.random.key(0), networks.dummy_obs(acfg, 1, (size, size), d, d),
                              agent.initial_carry(1))
    params = read_params(mngr, step, meta, abstract, f"{run_dir} checkpoint {step}")
    frozen = clip.params["image"] if "z_s" in acfg.inputs else None
    env_steps = int(step) * int(config.ppo.num_envs) * int(config.ppo.rollout_len)
    return RunPolicy(run_dir, config, acfg, clip, _run_policy(acfg, clip), (params, frozen), int(step), env_steps)


def read_params(mngr, step: int, meta: dict, abstract, where: str):
    """learner.params alone of checkpoint `step` (orbax manager `mngr`, its meta `meta`), on the
    first device, shaped like `abstract` (flax params, abstract arrays): ValueError naming the
    first parameter whose shape differs (_check_shapes)."""
    import orbax.checkpoint as ocp
    _check_shapes(meta["shapes"], abstract, where)
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    target = {"learner": {"params": jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=device),
                                                 abstract)}}
    restore_args = ocp.checkpoint_utils.construct_restore_args(target)
    restored = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.PyTreeRestore(
        target, restore_args=restore_args, partial_restore=True)))
    return restored["state"]["learner"]["params"]


_PARAMS_PATHS = (".learner.params", "['learner']['params']")  # a Runner's, or a dict state's


def _check_shapes(saved: dict, abstract, where: str) -> None:
    """ValueError naming the first parameter of `abstract` (flax params, abstract arrays) whose
    shape differs from the checkpoint's learner params (saved shapes {keystr path: shape}), or
    that it lacks."""
    prefix = next((p for p in _PARAMS_PATHS if any(k.startswith(p + "[") for k in saved)), None)
    if prefix is None:
        raise ValueError(f"{where}: no 'learner' params in the saved state (not a train.py checkpoint)")
    for path, leaf in jax.tree_util.tree_flatten_with_path(abstract)[0]:
        have = saved.get(prefix + jax.tree_util.keystr(path))
        if have is None or tuple(have) != tuple(leaf.shape):
            name = "/".join(["params"] + [str(p.key) for p in path])
            raise ValueError(f"{where}: {name} has shape {None if have is None else tuple(have)}, this "
                             f"architecture needs {tuple(leaf.shape)} (a checkpoint of another architecture)")
