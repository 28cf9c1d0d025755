"""Observation augmentation as in the ZSON/PSL reference: colour jitter, then a random shift.

Pure JAX, one key per frame, so a batch of environments draws independent augmentations and the
result is reproducible from the keys alone.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp


def _gray(x):
    return x @ jnp.array([0.2989, 0.587, 0.114], x.dtype)  # torchvision's rgb_to_grayscale


def adjust(rgb: jax.Array, brightness, contrast, saturation) -> jax.Array:
    """torchvision's adjust_brightness, adjust_contrast, adjust_saturation in that order on one
    frame (H, W, 3) in [0, 1]: each blends with black / the mean gray level / the per-pixel gray
    image by its factor, then clips to [0, 1]."""
    x = jnp.clip(rgb * brightness, 0.0, 1.0)
    m = jnp.mean(_gray(x))
    x = jnp.clip(contrast * x + (1.0 - contrast) * m, 0.0, 1.0)
    g = _gray(x)[..., None]
    return jnp.clip(saturation * x + (1.0 - saturation) * g, 0.0, 1.0)


def color_jitter(key: jax.Array, rgb: jax.Array, strength: float) -> jax.Array:
    """One frame (H, W, 3): `adjust` with each factor drawn from U[1 - strength, 1 + strength]."""
    f = jax.random.uniform(key, (3,), minval=1.0 - strength, maxval=1.0 + strength)
    return adjust(rgb, f[0], f[1], f[2])


def random_shift(key: jax.Array, img: jax.Array, pad: int) -> jax.Array:
    """One frame (H, W, C): pad by `pad` pixels replicating the border, then crop H x W at an
    offset drawn uniformly from {0..2 pad}^2 (DrQ's random shift)."""
    h, w, c = img.shape
    padded = jnp.pad(img, ((pad, pad), (pad, pad), (0, 0)), mode="edge")
    dy, dx = jax.random.randint(key, (2,), 0, 2 * pad + 1)
    return jax.lax.dynamic_slice(padded, (dy, dx, 0), (h, w, c))


def augment(keys: jax.Array, rgb: jax.Array, jitter: float = 0.3, pad: int = 4) -> jax.Array:
    """Augment frames rgb (..., H, W, 3) with keys of shape rgb.shape[:-3]: colour jitter (0.3
    brightness/contrast/saturation) then a random shift (pad 4)."""

    def one(key, img):
        k1, k2 = jax.random.split(key)
        return random_shift(k2, color_jitter(k1, img, jitter), pad)

    batch = rgb.shape[:-3]
    flat_keys = keys.reshape((-1,) + keys.shape[len(batch):])
    out = jax.vmap(one)(flat_keys, rgb.reshape((-1,) + rgb.shape[-3:]))
    return out.reshape(rgb.shape)
