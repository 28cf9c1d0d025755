"""The categorical distribution, the one place that writes out its log-probabilities, entropy and
sampling (the policy, PPO's loss, the goal-view entropy of paper Eq. 1).

`log_probs(logits)` normalises once; `log_prob` and `entropy` read those log-probabilities, so a
loss that needs both differentiates one log-softmax."""
from __future__ import annotations

import jax
import jax.numpy as jnp


def log_probs(logits):
    """log pi (..., A): logits (..., A) normalised over the last axis (log-softmax)."""
    return jax.nn.log_softmax(logits, axis=-1)


def log_prob(logp, action):
    """log pi(action) (...) from log-probabilities logp (..., A) at integer actions (...)."""
    return jnp.take_along_axis(logp, action[..., None], axis=-1)[..., 0]


def entropy(logp):
    """-sum_a pi(a) log pi(a) (...) in nats, from log-probabilities logp (..., A)."""
    return -jnp.sum(jnp.exp(logp) * logp, axis=-1)


def sample(key, logits):
    """Actions (B,) int32 drawn from logits (B, A): with one key for the whole batch, or keys (B,),
    one per row (a row's draw then does not depend on the rest of the batch)."""
    if jnp.ndim(key) == 0:
        return jax.random.categorical(key, logits).astype(jnp.int32)
    return jax.vmap(jax.random.categorical)(key, logits).astype(jnp.int32)


def mode(logits):
    """The most probable actions (...) int32 (greedy)."""
    return jnp.argmax(logits, -1).astype(jnp.int32)
