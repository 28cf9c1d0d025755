"""Recurrent PPO in one compiled program (PureJaxRL's `make_train`, habitat/ZSON's loss).

`make_train(config, env, clip_fn, mesh)` returns a `Trainer`:
  init(key, frozen) -> Runner            the whole training state (params, Adam state, envs, RNG)
  update_chunk(runner, frozen) -> (runner, m)   K = ppo.updates_per_chunk updates (rollout + PPO
                                         epochs) in one jit; m holds per-update metrics (K,)
  train(key, frozen) -> (runner, m)      init + every update, one pure function (jit it whole)
  lean(runner) / unlean(runner)          the runner without every env's observation (what a
                                         checkpoint keeps: frames are most of its bytes) and back,
                                         the observation rendered again from the env state
`frozen` is the frozen CLIP image tower's params (None for agents without z_s): an argument, not
a closed-over constant (RN50 would be 400 MB of program constants), never in the optimiser.
The Python outer loop (train.py) only calls `update_chunk`, logs and checkpoints.

Per update: a `lax.scan` of `rollout_len` steps over vmapped environments; GAE (Eq. below); then
`epochs` passes over `num_minibatches` minibatches of WHOLE environment sequences, the recurrent
state at each sequence start taken from the rollout, re-run with the episode-start resets.

  delta_t = r_t + gamma * V_next_t - V(s_t),  V_next_t = V(s_{t+1}) if not done_t,
            B_t if truncated_t (time limit: bootstrap), 0 if terminated_t;
  B_t = V(s_t): NavEnv keeps no terminal observation, so a truncated step's own value stands in
  A_t = delta_t + gamma * lambda * (1 - done_t) * A_{t+1},   R_t = A_t + V(s_t)
  L = -E[min(rho A, clip(rho, 1 +- eps) A)] + c_v * 0.5 E[max((V - R)^2, (V_clip - R)^2)] - c_e H
    (+ c_aux * `pointgoal_loss` with agent.pointgoal = 'aux', + c_aux * `near_loss` with
     agent.pointgoal_near, + c_bc * `expert_loss` with ppo.bc_coef > 0)
with rho = pi/pi_old and V_clip = V_old + clip(V - V_old, +-eps). Advantages are not normalised
(ZSON). Adam(lr, eps) with L2 weight decay added to the clipped gradient (torch Adam semantics).

Many devices: the env axis of every per-env array is sharded over the 'data' axis of `mesh`,
params and optimiser state are replicated; the loss is a mean over the global minibatch, so jit
inserts the gradient all-reduce. Minibatches take an equal share of envs from each of the
`num_shards` contiguous env blocks (one per device), shuffled within the block, so no trajectory
crosses devices; for a given num_shards the update is the same on any number of devices.
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from psljax import categorical, networks
from psljax import policy as policy_lib
from psljax.config_check import LR_DECAYS, TRUNCATIONS


# ----------------------------------------------------------------------------- pure PPO pieces
def gae(reward, value, done, truncation, bootstrap_value, last_value, gamma: float, lam: float):
    """Generalised advantage estimation over a rollout (module docstring).

    reward, value, done, truncation, bootstrap_value: (T, N); last_value: (N,) = V(s_T).
    truncation marks steps that ended by the time limit (done and not terminated);
    bootstrap_value holds the value to bootstrap from there (ideally V(final pre-reset obs)). Returns (advantages, returns), (T, N).
    """
    done = done.astype(jnp.float32)
    next_value = jnp.concatenate([value[1:], last_value[None]], axis=0)
    next_value = jnp.where(done > 0, jnp.where(truncation > 0, bootstrap_value, 0.0), next_value)
    delta = reward + gamma * next_value - value

    def back(adv, x):
        d, dn = x
        adv = d + gamma * lam * (1.0 - dn) * adv
        return adv, adv

    _, adv = jax.lax.scan(back, jnp.zeros_like(last_value), (delta, done), reverse=True)
    return adv, adv + value


def ppo_loss(logits, value, action, old_logp, old_value, advantage, target, clip_eps: float,
             value_coef: float, entropy_coef: float, clip_value: bool = True):
    """Clipped PPO objective (module docstring); all inputs (..., ) per sample, logits (..., A).

    Returns (total loss, dict of policy_loss, value_loss, entropy, approx_kl, clip_frac)."""
    logp_all = categorical.log_probs(logits)
    logp = categorical.log_prob(logp_all, action)
    log_ratio = logp - old_logp
    ratio = jnp.exp(log_ratio)
    policy_loss = -jnp.mean(jnp.minimum(ratio * advantage,
                                        jnp.clip(ratio, 1 - clip_eps, 1 + clip_eps) * advantage))
    v_err = (value - target) ** 2
    if clip_value:
        v_clip = old_value + jnp.clip(value - old_value, -clip_eps, clip_eps)
        v_err = jnp.maximum(v_err, (v_clip - target) ** 2)
    value_loss = 0.5 * jnp.mean(v_err)
    entropy = jnp.mean(categorical.entropy(logp_all))
    total = policy_loss + value_coef * value_loss - entropy_coef * entropy
    return total, {
        "policy_loss": policy_loss, "value_loss": value_loss, "entropy": entropy,
        "approx_kl": jnp.mean((ratio - 1.0) - log_ratio),
        "clip_frac": jnp.mean((jnp.abs(ratio - 1.0) > clip_eps).astype(jnp.float32)),
    }


def pointgoal_loss(predicted, pointgoal):
    """Auxiliary goal-position loss (agent.pointgoal = 'aux'): E[sum_k (pred_k - pointgoal_k)^2]
    over (rho m, cos phi, sin phi); predicted, pointgoal (..., 3)."""
    return jnp.mean(jnp.sum((predicted - pointgoal) ** 2, axis=-1))


def near_loss(logit, pointgoal, success_distance: float):
    """Auxiliary "goal within reach" loss (agent.pointgoal_near): the binary cross-entropy of
    sigmoid(logit) (...,) against 1[rho < success_distance], rho = pointgoal[..., 0] (m)."""
    near = (pointgoal[..., 0] < success_distance).astype(jnp.float32)
    return jnp.mean(optax.sigmoid_binary_cross_entropy(logit, near))


def expert_loss(logits, expert):
    """Cross-entropy of the policy (T, B, A) against the teacher's actions (T, B):
    -mean_t,b log pi(a*_t,b | s_t,b) (a departure: PPO plus a DAgger-style term on the learner's own states)."""
    return -jnp.mean(categorical.log_prob(categorical.log_probs(logits), expert))


def minibatch_indices(key, num_envs: int, num_minibatches: int, num_shards: int):
    """Env indices of each minibatch, (M, N / M): envs split into `num_shards` contiguous blocks,
    each block shuffled with its own key, minibatch m taking the m-th slice of every block."""
    per_block = num_envs // num_shards
    perms = jax.vmap(lambda k: jax.random.permutation(k, per_block))(jax.random.split(key, num_shards))
    idx = perms + per_block * jnp.arange(num_shards)[:, None]
    idx = idx.reshape(num_shards, num_minibatches, per_block // num_minibatches)
    return jnp.swapaxes(idx, 0, 1).reshape(num_minibatches, -1)


def trainable(params):
    """A tree of bools shaped like params ({'params': ...} of a NavAgent): False on the learnable
    encoder's leaves ('encoder'), True elsewhere (the weight-decay mask of a frozen encoder)."""
    return {"params": {name: jax.tree.map(lambda _: name != "encoder", sub) for name, sub in params["params"].items()}}


def freeze(params, encoder_frozen: bool):
    """params with no gradient into the encoder when encoder_frozen (its gradient is then 0, and
    Adam's update of it 0)."""
    if not encoder_frozen:
        return params
    return {"params": dict(params["params"], encoder=jax.lax.stop_gradient(params["params"]["encoder"]))}


def learning_rate(ppo, num_updates: int, decay_from: int = 0):
    """ppo.lr_decay's learning rate against the Adam step count c (epochs * num_minibatches steps an
    update): 'constant' lr (REFERENCE.md's PPO); 'linear' lr * clip(1 - (u - u0) / (num_updates - u0),
    0, 1), with u = floor(c / steps an update) the update in flight and u0 = decay_from the update
    the decay starts at (0: habitat-baselines' use_linear_lr_decay, PureJaxRL's anneal_lr; lr is
    constant before u0). num_updates comes from this run's config.total_steps: a resume with
    another value moves the end."""
    if ppo.lr_decay == "constant":
        return ppo.lr
    if ppo.lr_decay != "linear":
        raise ValueError(f"ppo.lr_decay = {ppo.lr_decay!r}: expected one of {LR_DECAYS}")
    per_update = ppo.epochs * ppo.num_minibatches
    span = max(1, num_updates - decay_from)
    return lambda count: ppo.lr * jnp.clip(1.0 - (count // per_update - decay_from) / span, 0.0, 1.0)


def make_optimizer(ppo, num_updates: int, encoder_frozen: bool = False, decay_from: int = 0) -> optax.GradientTransformation:
    """Global-norm clip, L2 weight decay added to the gradient (not to a frozen encoder), Adam
    (torch.optim.Adam semantics), the step scaled by `learning_rate` (its count is in the optimiser
    state, so a resumed run goes on where it stopped). num_updates: the run's updates, the
    schedule's length; decay_from: the update a linear decay starts at."""
    return optax.chain(
        optax.clip_by_global_norm(ppo.max_grad_norm),
        optax.add_decayed_weights(ppo.weight_decay, mask=trainable if encoder_frozen else None),
        optax.scale_by_adam(eps=ppo.adam_eps),
        optax.scale_by_learning_rate(learning_rate(ppo, num_updates, decay_from)),
    )


# ----------------------------------------------------------------------------- training state
@flax.struct.dataclass
class Learner:
    """Replicated part of the training state."""

    params: Any
    opt_state: Any
    key: jax.Array
    update_step: jax.Array   # int32 (); env steps consumed = update_step * Trainer.steps_per_update


@flax.struct.dataclass
class Actors:
    """Per-env part (leading axis N, sharded over devices)."""

    env_state: Any
    carry: policy_lib.PolicyCarry  # before the current obs: recurrent state, previous action, episode start
    ep_return: jax.Array     # (N,) float32 return of the current episode so far


@flax.struct.dataclass
class Runner:
    learner: Learner
    actors: Actors


class Transition(NamedTuple):
    """One rollout step of every env (leading (T, N) once stacked)."""

    obs: dict                # what the agent reads: env obs (uint8 frames), z_s, prev_action, first
    aug_key: jax.Array       # (N, 2) uint32 key data of each env's augmentation draw
    action: jax.Array
    logp: jax.Array
    value: jax.Array
    reward: jax.Array
    done: jax.Array
    truncation: jax.Array
    expert: jax.Array        # (N,) int32 the env's teacher action for obs (`NavEnv._expert_action`)


class Trainer(NamedTuple):
    policy: policy_lib.Policy
    init: Callable           # jitted (key, frozen) -> Runner
    update_chunk: Callable   # jitted (Runner, frozen) -> (Runner, metrics (K,))
    train: Callable          # pure (key, frozen) -> (Runner, metrics (num_updates,))
    collect: Callable        # pure (params, frozen, Actors, key) -> (Actors, Transition, adv, returns, stats)
    loss: Callable           # pure (params, carry0, Transition, adv, returns) -> (loss, aux)
    lean: Callable           # pure Runner -> Runner with env_state.obs = {} (module docstring)
    unlean: Callable         # jitted lean Runner -> Runner, obs rendered again
    steps_per_update: int
    num_updates: int
    shardings: Any


def check_config(config, num_devices: int) -> None:
    """Raise ValueError naming the field if the PPO batch cannot be laid out on the devices."""
    p = config.ppo
    for name in ("num_envs", "rollout_len", "epochs", "num_minibatches", "updates_per_chunk"):
        v = p[name]
        if not isinstance(v, int) or v <= 0:
            raise ValueError(f"ppo.{name} = {v!r}: must be a positive integer")
    if p.num_envs < num_devices or p.num_envs % num_devices:
        raise ValueError(f"ppo.num_envs = {p.num_envs} does not divide over {num_devices} devices")
    per_device = p.num_envs // num_devices
    if per_device % p.num_minibatches:
        raise ValueError(f"ppo.num_minibatches = {p.num_minibatches} does not divide the "
                         f"{per_device} environments on each of {num_devices} devices "
                         f"(ppo.num_envs = {p.num_envs})")
    if p.truncation not in TRUNCATIONS:
        raise ValueError(f"ppo.truncation = {p.truncation!r}: must be one of {TRUNCATIONS}")
    if not (0 < p.gamma <= 1 and 0 <= p.gae_lambda <= 1):
        raise ValueError(f"ppo.gamma = {p.gamma}, ppo.gae_lambda = {p.gae_lambda}: must be in (0, 1] and [0, 1]")


def make_mesh(devices=None) -> Mesh:
    """1-D device mesh with axis 'data' over the given (default: all) devices."""
    return Mesh(np.asarray(devices if devices is not None else jax.devices()), ("data",))


def episode_means(metrics: dict) -> dict:
    """Host side: per-update sums from `update_chunk` -> means. 'episode/<m>' are sums over the
    episodes that ended in the update (divided by 'episode/count'); 'step/<m>' are means already."""
    count = np.asarray(metrics["episode/count"], np.float64)
    out = {}
    for k, v in metrics.items():
        v = np.asarray(v, np.float64)
        if k.startswith("episode/") and k != "episode/count":
            out[k] = np.where(count > 0, v / np.maximum(count, 1), np.nan)
        else:
            out[k] = v
    return out


def make_train(config, env, clip_fn: Callable | None = None, mesh: Mesh | None = None,
               num_shards: int | None = None) -> Trainer:
    """Build the trainer (module docstring). Checks everything it can before any compilation.

    env: NavEnv-like with pure per-env `reset(key)` / `step(state, action)` (vmapped here) that
      auto-resets at episode end (brax convention: `reward`, `done`, `metrics` of the finished
      episode, `obs` of the new one) and sets info['truncation'] at the time limit. NavEnv keeps
      no terminal observation, so a truncated step bootstraps from V(s_t), the value of its own
      observation, in place of V(s_{t+1}). `observe_batch(states)` renders a batch's obs again
      (`Trainer.unlean`, for checkpoints saved without frames).
    clip_fn(frozen, rgb (B, H, W, 3) float in [0, 1]) -> (B, D): the frozen CLIP image tower, for
      agent kinds that read z_s (computed once in the rollout, stored, never differentiated).
      The agent acts through `psljax.policy.make_policy`, the evaluator's policy, with the
      config's augmentation.
    mesh: devices the envs are sharded over (default: all). num_shards: minibatch blocks
      (default: the mesh size; pass it to reproduce a multi-device update on one device).
    """
    mesh = mesh if mesh is not None else make_mesh()
    num_devices = mesh.devices.size
    check_config(config, num_devices)
    p = config.ppo
    success_distance = float(config.env.success_distance)   # near_loss's reach (m)
    n = p.num_envs
    num_shards = num_shards or num_devices
    if n % num_shards or (n // num_shards) % p.num_minibatches:
        raise ValueError(f"num_shards = {num_shards} with ppo.num_minibatches = {p.num_minibatches} "
                         f"does not divide ppo.num_envs = {n}")
    acfg = networks.agent_config(config.agent)
    aug = config.augment
    encoder_frozen = bool(config.encoder_frozen)
    # A frozen encoder runs once per frame, in the rollout: the update reads its stored output.
    policy = policy_lib.make_policy(acfg, clip_fn, augment=aug if aug.enabled else None, store_z_o=encoder_frozen)
    agent = policy.agent
    steps_per_update = n * p.rollout_len
    num_updates = max(1, int(config.total_steps) // steps_per_update)
    tx = make_optimizer(p, num_updates, encoder_frozen, int(p.lr_decay_from) // steps_per_update)

    # One env state's shapes, traced without compiling, to check the observation contract.
    state_shape = jax.eval_shape(env.reset, jax.random.key(0))
    env_keys = policy_lib.env_inputs(acfg)
    missing = sorted((set(env_keys) | ({"rgb"} if "z_s" in acfg.inputs else set())) - set(state_shape.obs))
    if missing:
        raise ValueError(f"agent.kind = {acfg.kind!r} needs observation keys {missing}; the env "
                         f"provides {sorted(state_shape.obs)}")
    if p.bc_coef > 0 and "expert_action" not in state_shape.obs:
        raise ValueError(f"ppo.bc_coef = {p.bc_coef}: the env gives no obs['expert_action'] to imitate")
    if "truncation" not in state_shape.info:
        raise ValueError(f"env info must hold 'truncation' (time-limit flag); it has {sorted(state_shape.info)}")
    metric_names = tuple(sorted(state_shape.metrics))
    step_metrics = tuple(k for k in metric_names if k.startswith("reward/"))     # per-step terms
    final_metrics = tuple(k for k in metric_names if k not in step_metrics)      # read at episode end

    replicated = NamedSharding(mesh, P())
    sharded = NamedSharding(mesh, P("data"))

    # NavEnv steps a batch with one render call (under vmap, the renderer's lax.cond would run its
    # brute-force branch as well); with several devices each one steps its own shard, so that the
    # renderer's batch-wide work list stays on its device.
    step_batch = getattr(env, "step_batch", None) or jax.vmap(env.step)
    reset_batch = getattr(env, "reset_batch", None) or jax.vmap(env.reset)
    observe_batch = env.observe_batch
    if mesh.size > 1:
        step_batch, reset_batch, observe_batch = (
            jax.shard_map(f, mesh=mesh, in_specs=P("data"), out_specs=P("data"), check_vma=False)
            for f in (step_batch, reset_batch, observe_batch))

    def act(params, frozen, actors: Actors, key, aug_key):
        """The policy on the current obs: (action (N,), carry, extras) (`policy_lib.make_policy`)."""
        return policy.act((params, frozen), actors.env_state.obs, actors.carry, key, aug_key=aug_key)

    def init(key, frozen) -> Runner:
        k_env, k_par, k_run = jax.random.split(key, 3)
        actors = Actors(reset_batch(jax.random.split(k_env, n)), policy.init_carry(n), jnp.zeros((n,), jnp.float32))
        obs = policy.prepare(frozen, actors.env_state.obs, actors.carry)
        inputs = policy.inputs(jax.tree.map(lambda a: a[None], obs),
                               jax.random.key_data(jax.random.split(k_par, n))[None])
        params = networks.init_params(agent, k_par, inputs, actors.carry.core)
        learner = Learner(params, tx.init(params), k_run, jnp.zeros((), jnp.int32))
        return Runner(learner, actors)

    def rollout(params, frozen, actors: Actors, key):
        def step(a: Actors, k):
            k_aug, k_act = jax.random.split(k)
            aug_key = jax.random.key_data(jax.random.split(k_aug, n))
            action, carry, extras = act(params, frozen, a, k_act, aug_key)
            s = step_batch(a.env_state, action)
            done = s.done > 0
            trunc = jnp.logical_and(done, s.info["truncation"] > 0)
            ep_return = a.ep_return + s.reward
            stats = {"episode/count": done.astype(jnp.float32), "episode/return": jnp.where(done, ep_return, 0.0)}
            stats.update({f"episode/{m}": jnp.where(done, s.metrics[m], 0.0) for m in final_metrics})
            stats.update({f"step/{m}": s.metrics[m] / steps_per_update for m in step_metrics})
            tr = Transition(extras["obs"], aug_key, action, extras["log_prob"], extras["value"],
                            s.reward.astype(jnp.float32), done, trunc,
                            a.env_state.obs.get("expert_action", jnp.zeros((n,), jnp.int32)))
            nxt = Actors(s, carry.replace(first=done), jnp.where(done, 0.0, ep_return))
            return nxt, (tr, jax.tree.map(jnp.sum, stats))

        last, (traj, stats) = jax.lax.scan(step, actors, jax.random.split(key, p.rollout_len))
        return last, traj, jax.tree.map(jnp.sum, stats)

    def loss_fn(params, carry0, mb: Transition, adv, target):
        x = policy.inputs(mb.obs, mb.aug_key)
        (_, logits, value), sown = agent.apply(freeze(params, encoder_frozen), x, carry0, mutable=["intermediates"])
        loss, aux = ppo_loss(logits, value, mb.action, mb.logp, mb.value, adv, target, p.clip_eps,
                             p.value_coef, p.entropy_coef, p.clip_value_loss)
        if acfg.pointgoal == "aux":
            aux["pointgoal_loss"] = pointgoal_loss(sown["intermediates"]["pointgoal"][0], x["pointgoal"])
            loss = loss + p.aux_coef * aux["pointgoal_loss"]
        if acfg.pointgoal_near:
            aux["near_loss"] = near_loss(sown["intermediates"]["near"][0], x["pointgoal"], success_distance)
            loss = loss + p.aux_coef * aux["near_loss"]
        if p.bc_coef > 0:
            aux["expert_loss"] = expert_loss(logits, mb.expert)
            loss = loss + p.bc_coef * aux["expert_loss"]
        return loss, aux

    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)

    def collect(params, frozen, actors: Actors, key):
        """Rollout and GAE: (actors after, Transition (T, N), advantages, returns, episode stats)."""
        k_roll, k_last = jax.random.split(key)
        actors, traj, stats = rollout(params, frozen, actors, k_roll)
        last_value = act(params, frozen, actors, k_last, jax.random.key_data(jax.random.split(k_last, n)))[2]["value"]
        # NavEnv keeps no terminal observation: a truncated step bootstraps from its own V(s_t)
        # ("bootstrap"), or counts as terminal ("terminal", habitat-baselines).
        truncation = traj.truncation if p.truncation == "bootstrap" else jnp.zeros_like(traj.truncation)
        adv, target = gae(traj.reward, traj.value, traj.done, truncation, traj.value, last_value,
                          p.gamma, p.gae_lambda)
        if p.normalize_advantages:
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        return actors, traj, adv, target, stats

    def update(runner: Runner, frozen):
        lr: Learner = runner.learner
        key, k_collect, k_epochs = jax.random.split(lr.key, 3)
        carry0 = runner.actors.carry.core
        actors, traj, adv, target, stats = collect(lr.params, frozen, runner.actors, k_collect)

        def epoch(c, k):
            def minibatch(c, idx):
                params, opt_state = c
                take = lambda x: jnp.take(x, idx, axis=1)  # noqa: E731
                mb = jax.tree.map(take, traj)
                c0 = jax.tree.map(lambda x: jnp.take(x, idx, axis=0), carry0)
                (loss, aux), grads = grad_fn(params, c0, mb, take(adv), take(target))
                updates, opt_state = tx.update(grads, opt_state, params)
                aux = dict(aux, loss=loss, grad_norm=optax.global_norm(grads))
                return (optax.apply_updates(params, updates), opt_state), aux

            return jax.lax.scan(minibatch, c, minibatch_indices(k, n, p.num_minibatches, num_shards))

        (params, opt_state), losses = jax.lax.scan(epoch, (lr.params, lr.opt_state),
                                                   jax.random.split(k_epochs, p.epochs))
        learner = Learner(params, opt_state, key, lr.update_step + 1)
        metrics = {f"loss/{k}": jnp.mean(v) for k, v in losses.items()}
        metrics.update(stats)
        metrics.update({"value_mean": traj.value.mean(), "reward_mean": traj.reward.mean(),
                        "update_step": learner.update_step})
        return Runner(learner, actors), metrics

    # A pytree prefix: every learner leaf replicated, every per-env leaf split over 'data'.
    runner_sharding = Runner(replicated, sharded)

    def chunk(runner, frozen):
        return jax.lax.scan(lambda r, _: update(r, frozen), runner, None, length=p.updates_per_chunk)

    def train(key, frozen):
        return jax.lax.scan(lambda r, _: update(r, frozen), init(key, frozen), None, length=num_updates)

    def lean(runner: Runner) -> Runner:
        a = runner.actors
        return runner.replace(actors=a.replace(env_state=a.env_state.replace(obs={})))

    def unlean(runner: Runner) -> Runner:
        a = runner.actors
        return runner.replace(actors=a.replace(env_state=observe_batch(a.env_state)))

    update_chunk = jax.jit(chunk, in_shardings=(runner_sharding, replicated),
                           out_shardings=(runner_sharding, replicated), donate_argnums=0)
    init_jit = jax.jit(init, out_shardings=runner_sharding)
    unlean_jit = jax.jit(unlean, in_shardings=(runner_sharding,), out_shardings=runner_sharding)
    return Trainer(policy, init_jit, update_chunk, train, collect, loss_fn, lean, unlean_jit, steps_per_update,
                   num_updates, runner_sharding)
