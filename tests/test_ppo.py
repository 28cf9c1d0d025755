"""PPO pieces against independent references: GAE vs a NumPy loop, the loss vs a hand computation,
the optimiser vs torch.optim.Adam, minibatches of whole sequences; and sharded training on two
CPU devices vs one (a subprocess, since XLA_FLAGS must be set before JAX starts)."""
import os
import subprocess
import sys
import textwrap

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch

from configs.base import base_config
from psljax import ppo

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def numpy_gae(r, v, done, trunc, boot, last, gamma, lam):
    t_len, n = r.shape
    adv = np.zeros((t_len, n))
    for i in range(n):
        nxt_adv = 0.0
        for t in reversed(range(t_len)):
            if done[t, i]:
                nv = boot[t, i] if trunc[t, i] else 0.0
                nxt_adv = 0.0
            else:
                nv = v[t + 1, i] if t + 1 < t_len else last[i]
            delta = r[t, i] + gamma * nv - v[t, i]
            nxt_adv = delta + gamma * lam * nxt_adv
            adv[t, i] = nxt_adv
    return adv, adv + v


def test_gae_matches_numpy_loop_with_terminations_and_truncations():
    rng = np.random.default_rng(0)
    t_len, n = 9, 4
    r, v, boot = (rng.normal(size=(t_len, n)).astype(np.float32) for _ in range(3))
    last = rng.normal(size=n).astype(np.float32)
    done = rng.uniform(size=(t_len, n)) < 0.3
    trunc = done & (rng.uniform(size=(t_len, n)) < 0.5)
    assert trunc.any() and (done & ~trunc).any()
    adv, ret = ppo.gae(*map(jnp.asarray, (r, v, done, trunc, boot, last)), gamma=0.99, lam=0.95)
    ref_adv, ref_ret = numpy_gae(r, v, done, trunc, boot, last, 0.99, 0.95)
    np.testing.assert_allclose(adv, ref_adv, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret, ref_ret, rtol=1e-5, atol=1e-5)


def test_ppo_loss_matches_hand_computation():
    rng = np.random.default_rng(1)
    n, a = 64, 6
    logits = rng.normal(size=(n, a)).astype(np.float32)
    action = rng.integers(0, a, n)
    old_logp = (np.log(np.exp(logits) / np.exp(logits).sum(-1, keepdims=True))[np.arange(n), action]
                + rng.normal(scale=0.3, size=n)).astype(np.float32)
    value, old_value, adv, target = (rng.normal(size=n).astype(np.float32) for _ in range(4))
    total, aux = ppo.ppo_loss(jnp.asarray(logits), jnp.asarray(value), jnp.asarray(action), jnp.asarray(old_logp),
                              jnp.asarray(old_value), jnp.asarray(adv), jnp.asarray(target), 0.2, 0.5, 0.01)
    p = np.exp(logits - logits.max(-1, keepdims=True))
    p /= p.sum(-1, keepdims=True)
    ratio = p[np.arange(n), action] / np.exp(old_logp)
    pg = -np.mean([min(rt * at, np.clip(rt, 0.8, 1.2) * at) for rt, at in zip(ratio, adv)])
    v_clip = old_value + np.clip(value - old_value, -0.2, 0.2)
    vl = 0.5 * np.mean(np.maximum((value - target) ** 2, (v_clip - target) ** 2))
    ent = np.mean(-(p * np.log(p)).sum(-1))
    np.testing.assert_allclose(aux["policy_loss"], pg, rtol=1e-5)
    np.testing.assert_allclose(aux["value_loss"], vl, rtol=1e-5)
    np.testing.assert_allclose(aux["entropy"], ent, rtol=1e-5)
    np.testing.assert_allclose(total, pg + 0.5 * vl - 0.01 * ent, rtol=1e-5)
    np.testing.assert_allclose(aux["clip_frac"], np.mean(np.abs(ratio - 1) > 0.2), rtol=1e-6)


def test_optimizer_matches_torch_adam_with_weight_decay_and_clipping():
    """Reference values (REFERENCE.md): grad-norm clip, then torch Adam with L2 weight decay."""
    p = base_config().ppo
    rng = np.random.default_rng(2)
    w0 = rng.normal(size=(5, 3)).astype(np.float32)
    grads = [rng.normal(scale=s, size=(5, 3)).astype(np.float32) for s in (1.0, 0.01, 3.0)]
    tx = ppo.make_optimizer(p, num_updates=len(grads))
    params = {"w": jnp.asarray(w0)}
    state = tx.init(params)
    tw = torch.nn.Parameter(torch.tensor(w0))
    opt = torch.optim.Adam([tw], lr=p.lr, eps=p.adam_eps, weight_decay=p.weight_decay)
    for g in grads:
        updates, state = tx.update({"w": jnp.asarray(g)}, state, params)
        params = jax.tree.map(lambda a, b: a + b, params, updates)
        tw.grad = torch.tensor(g)
        torch.nn.utils.clip_grad_norm_([tw], p.max_grad_norm)
        opt.step()
    np.testing.assert_allclose(params["w"], tw.detach().numpy(), rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("decay_from", [0, 2])
def test_linear_lr_decay_matches_torch_adam_with_habitat_lambda_lr(decay_from):
    """ppo.lr_decay = 'linear': habitat-baselines' LambdaLR(1 - update / num_updates), stepped once
    an update of epochs x num_minibatches Adam steps, in torch as the reference; with decay_from
    (ppo.lr_decay_from in updates) the rate stays lr until that update, then falls linearly to 0."""
    p = base_config().ppo
    p.update(lr_decay="linear", epochs=2, num_minibatches=2, lr=0.1)
    num_updates, per_update = 4, 4
    rng = np.random.default_rng(3)
    w0 = rng.normal(size=(4,)).astype(np.float32)
    grads = [rng.normal(size=(4,)).astype(np.float32) for _ in range(num_updates * per_update + per_update)]
    tx = ppo.make_optimizer(p, num_updates=num_updates, decay_from=decay_from)
    params = {"w": jnp.asarray(w0)}
    state = tx.init(params)
    tw = torch.nn.Parameter(torch.tensor(w0))
    opt = torch.optim.Adam([tw], lr=p.lr, eps=p.adam_eps, weight_decay=p.weight_decay)
    factor = lambda u: 1.0 if u < decay_from else max(0.0, 1.0 - (u - decay_from) / (num_updates - decay_from))  # noqa: E731
    sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
    for i, g in enumerate(grads):
        updates, state = tx.update({"w": jnp.asarray(g)}, state, params)
        params = jax.tree.map(lambda a, b: a + b, params, updates)
        tw.grad = torch.tensor(g)
        torch.nn.utils.clip_grad_norm_([tw], p.max_grad_norm)
        opt.step()
        if (i + 1) % per_update == 0:
            sched.step()
        np.testing.assert_allclose(params["w"], tw.detach().numpy(), rtol=1e-5, atol=1e-5)
    last = params["w"]  # past num_updates the rate is 0: nothing moves
    updates, state = tx.update({"w": jnp.asarray(grads[0])}, state, params)
    np.testing.assert_array_equal(np.asarray(updates["w"]), 0.0)
    assert not np.allclose(last, w0)


def test_lr_decay_that_starts_at_or_past_the_end_never_starts():
    """A shortened run of a recipe whose decay starts later (the default's, from its curriculum
    switch) keeps the constant rate throughout."""
    p = base_config().ppo
    p.update(lr_decay="linear", epochs=2, num_minibatches=2, lr=0.1)
    rate = ppo.learning_rate(p, num_updates=4, decay_from=6)
    np.testing.assert_allclose([float(rate(c)) for c in range(0, 28)], 0.1, rtol=1e-6)
    assert float(ppo.learning_rate(p, num_updates=8, decay_from=6)(7 * 4)) < 0.1


def test_unknown_lr_decay_is_named():
    p = base_config().ppo
    p.lr_decay = "cosine"
    with pytest.raises(ValueError, match="ppo.lr_decay"):
        ppo.make_optimizer(p, num_updates=1)


@pytest.mark.parametrize("num_shards", [1, 2, 4])
def test_minibatches_are_whole_env_sequences_balanced_over_shards(num_shards):
    n, m = 16, 2
    idx = np.asarray(ppo.minibatch_indices(jax.random.key(0), n, m, num_shards))
    chex.assert_shape(idx, (m, n // m))
    assert sorted(idx.ravel().tolist()) == list(range(n))
    block = n // num_shards
    for row in idx:  # each minibatch takes the same number of envs from every device's block
        assert np.bincount(row // block, minlength=num_shards).tolist() == [n // m // num_shards] * num_shards
    other = np.asarray(ppo.minibatch_indices(jax.random.key(1), n, m, num_shards))
    assert not np.array_equal(idx, other)


def test_bad_batch_layout_is_named():
    c = base_config()
    c.ppo.num_envs, c.ppo.num_minibatches = 6, 4
    with pytest.raises(ValueError, match="ppo.num_minibatches = 4"):
        ppo.check_config(c, 1)
    c.ppo.num_envs, c.ppo.num_minibatches = 2, 1
    with pytest.raises(ValueError, match="ppo.num_envs = 2 does not divide over 4 devices"):
        ppo.check_config(c, 4)


def test_episode_means_divide_by_episode_count():
    m = ppo.episode_means({"episode/count": np.array([2.0, 0.0]), "episode/success": np.array([1.0, 0.0]),
                           "loss/loss": np.array([0.5, 0.7])})
    np.testing.assert_allclose(m["episode/success"], [0.5, np.nan])
    np.testing.assert_allclose(m["loss/loss"], [0.5, 0.7])


# ----------------------------------------------------------------------------- two devices
TWO_DEVICES = textwrap.dedent("""
    import json, sys
    sys.path.insert(0, {root!r})
    import jax, numpy as np
    jax.config.update("jax_compilation_cache_dir", {cache!r})
    from configs.tiny import get_config
    from psljax import experiment, ppo
    assert jax.device_count() == 2, jax.devices()
    config = get_config()
    config.ppo.update(num_envs=4, rollout_len=4, epochs=1, num_minibatches=2, updates_per_chunk=1)
    ex = experiment.build(config, {store_dir!r})
    frozen = experiment.frozen_params(ex, config)
    out = {{}}
    for name, devices, shards in (("two", jax.devices(), None), ("one", jax.devices()[:1], 2)):
        tr = ppo.make_train(config, ex.env, ex.clip_fn, mesh=ppo.make_mesh(devices), num_shards=shards)
        runner = tr.init(jax.random.key(0), frozen)
        assert len(runner.actors.carry.prev_action.sharding.device_set) == len(devices)
        p0 = jax.device_get(runner.learner.params)
        runner, m = tr.update_chunk(runner, frozen)
        out[name] = (p0, jax.device_get(runner.learner.params), jax.device_get(m))
    (a0, a1, ma), (b0, b1, mb) = out["two"], out["one"]
    leaves = lambda t: [np.asarray(x) for x in jax.tree.leaves(t)]
    for x, y in zip(leaves(a0), leaves(b0)):
        np.testing.assert_array_equal(x, y)
    moved = max(float(np.abs(x - y).max()) for x, y in zip(leaves(b1), leaves(b0)))
    diff = max(float(np.abs(x - y).max()) for x, y in zip(leaves(a1), leaves(b1)))
    np.testing.assert_array_equal(ma["episode/count"], mb["episode/count"])
    np.testing.assert_allclose(ma["loss/loss"], mb["loss/loss"], rtol=1e-4, atol=1e-6)
    print("moved", moved, "diff", diff)
    assert moved > 1e-4 and diff < 1e-3 * moved, (moved, diff)
""")


def test_two_devices_give_the_single_device_update(tmp_path):
    """Envs sharded over 2 CPU devices (gradient mean over the global batch) == the same global
    batch and minibatch layout on one device."""
    from conftest import _CACHE  # the suite's persistent compilation cache
    script = TWO_DEVICES.format(root=ROOT, cache=os.path.abspath(_CACHE), store_dir=str(tmp_path))
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    res = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert "moved" in res.stdout


def test_aux_and_expert_losses_add_to_the_ppo_loss():
    """agent.pointgoal = 'aux': the loss is PPO's plus ppo.aux_coef * mean_t,b sum_k (pred - pointgoal)^2
    (a NumPy reference from the sown prediction), and that term trains the head; agent.pointgoal_near
    adds aux_coef * the binary cross-entropy of the near head's logit against 1[rho < 1 m]; ppo.bc_coef adds
    bc_coef * mean_t,b -log softmax(logits)[expert action] (a NumPy log-sum-exp). A ZSON agent
    on one real house with random goal embeddings (no CLIP, no goal-view store to build)."""
    from configs.tiny import get_config
    from envs import goal_pools
    from envs.config import CameraConfig
    from envs.nav_env import ImageNavSampler, NavEnv, build_houses, random_goal_views
    from envs.scene import generate_house, house_seeds
    from psljax import networks

    scenes = [generate_house(s, num_rooms=2) for s in house_seeds("train", 1)]
    space = goal_pools.build_episode_space(scenes, 4)
    t, n, d, size = 3, 8, 16, 16
    env = NavEnv(build_houses(scenes), ImageNavSampler(space, random_goal_views(space, 2, d)),
                 camera=CameraConfig(height=size, width=size), expert_action=True)
    config = get_config()
    config.agent.update(kind="zson", pointgoal="aux", pointgoal_near=True)
    rng = np.random.default_rng(0)
    obs = {"rgb": jnp.asarray(rng.integers(0, 256, (t, n, size, size, 3)), jnp.uint8),
           "goal": jnp.asarray(rng.standard_normal((t, n, d)), jnp.float32),
           "pointgoal": jnp.asarray(np.abs(rng.standard_normal((t, n, 3))) * [1.5, 1, 1], jnp.float32),
           "prev_action": jnp.asarray(rng.integers(0, 6, (t, n)), jnp.int32), "first": jnp.zeros((t, n), bool)}
    f = lambda *shape: jnp.asarray(rng.standard_normal(shape), jnp.float32)  # noqa: E731
    mb = ppo.Transition(obs, None, jnp.asarray(rng.integers(0, 6, (t, n)), jnp.int32), f(t, n) - 2.0, f(t, n),
                        f(t, n), jnp.zeros((t, n), bool), jnp.zeros((t, n), bool),
                        jnp.asarray(rng.integers(0, 6, (t, n)), jnp.int32))
    adv, target = f(t, n), f(t, n)
    config.ppo.aux_coef, config.ppo.bc_coef = 2.0, 0.5
    with pytest.raises(ValueError, match=r"ppo.bc_coef = 0.5: the env gives no obs\['expert_action'\]"):
        ppo.make_train(config, env.replace(expert_action=False))
    tr = ppo.make_train(config, env)
    carry0 = tr.policy.init_carry(n).core
    x = tr.policy.inputs(obs)
    params = networks.init_params(tr.policy.agent, jax.random.key(0), x, carry0)
    (loss, aux), grads = jax.jit(jax.value_and_grad(tr.loss, has_aux=True))(params, carry0, mb, adv, target)
    (_, logits, value), sown = tr.policy.agent.apply(params, x, carry0, mutable=["intermediates"])
    want = np.mean(np.sum((np.asarray(sown["intermediates"]["pointgoal"][0]) - np.asarray(obs["pointgoal"])) ** 2, -1))
    ppo_only, _ = ppo.ppo_loss(logits, value, mb.action, mb.logp, mb.value, adv, target, config.ppo.clip_eps,
                               config.ppo.value_coef, config.ppo.entropy_coef)
    z = np.asarray(logits, np.float64)
    log_softmax = z - (z.max(-1, keepdims=True) + np.log(np.exp(z - z.max(-1, keepdims=True)).sum(-1, keepdims=True)))
    bc = -np.mean(np.take_along_axis(log_softmax, np.asarray(mb.expert)[..., None], -1))
    np.testing.assert_allclose(float(aux["pointgoal_loss"]), want, rtol=1e-5)
    np.testing.assert_allclose(float(aux["expert_loss"]), bc, rtol=1e-5)
    logit = np.asarray(sown["intermediates"]["near"][0], np.float64)
    near = np.asarray(obs["pointgoal"])[..., 0] < config.env.success_distance
    assert 0 < near.sum() < near.size
    bce = -np.mean(np.where(near, np.log(1 / (1 + np.exp(-logit))), np.log(1 - 1 / (1 + np.exp(-logit)))))
    np.testing.assert_allclose(float(aux["near_loss"]), bce, rtol=1e-5)
    np.testing.assert_allclose(float(loss), float(ppo_only) + 2.0 * (want + bce) + 0.5 * bc, rtol=1e-4)
    assert np.abs(np.asarray(grads["params"]["pointgoal_head"]["kernel"])).max() > 0
    assert np.abs(np.asarray(grads["params"]["near_head"]["kernel"])).max() > 0
