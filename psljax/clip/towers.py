"""CLIP towers in Flax linen, matching open_clip 3.3's torch modules layer for layer.

Layout is NHWC (torch is NCHW). Every module takes `dtype`, the activation dtype (float32 or
bfloat16); parameters stay float32 and are cast at use. LayerNorm statistics and attention
softmax are computed in float32 whatever `dtype` is, as open_clip's LayerNormFp32 does.

BatchNorm does not appear here: the ResNet tower is inference-only, so `convert.py` folds each
frozen BatchNorm into the convolution before it (kernel * gamma / sqrt(var + eps), plus a bias).
"""
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

ACTIVATIONS = {
    "gelu": lambda x: jax.nn.gelu(x, approximate=False),  # torch nn.GELU()
    "gelu_tanh": lambda x: jax.nn.gelu(x, approximate=True),  # torch nn.GELU(approximate="tanh")
    "quick_gelu": lambda x: x * jax.nn.sigmoid(1.702 * x),  # OpenAI CLIP's QuickGELU
}


class _AttentionFields(nn.Module):
    """The settings a resblock and a stack of them share."""

    width: int
    heads: int
    mlp_width: int
    act: str = "gelu"
    ln_eps: float = 1e-5
    layer_scale: bool = False
    causal: bool = False
    dtype: jnp.dtype = jnp.float32


class ResidualAttentionBlock(_AttentionFields):
    """Pre-norm block: x + ls_1 * attn(ln_1(x)); x + ls_2 * mlp(ln_2(x)). x: (B, L, width)."""

    @nn.compact
    def __call__(self, x):
        b, length, _ = x.shape
        head_dim = self.width // self.heads
        h = nn.LayerNorm(epsilon=self.ln_eps, dtype=self.dtype, name="ln_1")(x)
        qkv = nn.Dense(3 * self.width, dtype=self.dtype, name="in_proj")(h)
        q, k, v = (t.reshape(b, length, self.heads, head_dim) for t in jnp.split(qkv, 3, axis=-1))
        h = jax.nn.dot_product_attention(q, k, v, is_causal=self.causal).reshape(b, length, self.width)
        h = nn.Dense(self.width, dtype=self.dtype, name="out_proj")(h)
        if self.layer_scale:
            h = h * self.param("ls_1", nn.initializers.ones, (self.width,)).astype(self.dtype)
        x = x + h
        h = nn.LayerNorm(epsilon=self.ln_eps, dtype=self.dtype, name="ln_2")(x)
        h = nn.Dense(self.mlp_width, dtype=self.dtype, name="c_fc")(h)
        h = nn.Dense(self.width, dtype=self.dtype, name="c_proj")(ACTIVATIONS[self.act](h))
        if self.layer_scale:
            h = h * self.param("ls_2", nn.initializers.ones, (self.width,)).astype(self.dtype)
        return x + h


class Transformer(_AttentionFields):
    """`layers` ResidualAttentionBlocks, named resblocks_0 ... x: (B, L, width) -> same."""

    layers: int = 1

    @nn.compact
    def __call__(self, x):
        fields = {f: getattr(self, f) for f in _AttentionFields.__annotations__ if f not in ("parent", "name")}
        for i in range(self.layers):
            x = ResidualAttentionBlock(**fields, name=f"resblocks_{i}")(x)
        return x


def _conv(features, kernel, dtype, name, stride=1):
    """Conv with torch's symmetric padding (kernel // 2) and a bias (the folded BatchNorm)."""
    pad = kernel // 2
    return nn.Conv(features, (kernel, kernel), strides=stride, padding=((pad, pad), (pad, pad)),
                   use_bias=True, dtype=dtype, name=name)


def _avg_pool(x, size):
    """torch nn.AvgPool2d(size) (stride = size, floor mode); identity for size 1."""
    return x if size == 1 else nn.avg_pool(x, (size, size), strides=(size, size))


class Bottleneck(nn.Module):
    """open_clip's anti-aliased bottleneck: 1x1, 3x3, avgpool(stride), 1x1 (x4), avgpool+1x1 skip."""

    planes: int
    stride: int = 1
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        out_ch = 4 * self.planes
        out = nn.relu(_conv(self.planes, 1, self.dtype, "conv1")(x))
        out = nn.relu(_conv(self.planes, 3, self.dtype, "conv2")(out))
        out = _conv(out_ch, 1, self.dtype, "conv3")(_avg_pool(out, self.stride))
        identity = x
        if self.stride > 1 or x.shape[-1] != out_ch:
            identity = _conv(out_ch, 1, self.dtype, "downsample")(_avg_pool(x, self.stride))
        return nn.relu(out + identity)


class _DenseParams(nn.Module):
    """The kernel (in, features) and bias (features,) of an nn.Dense, without applying them."""

    features: int

    @nn.compact
    def __call__(self, in_features: int):
        return (self.param("kernel", nn.initializers.lecun_normal(), (in_features, self.features)),
                self.param("bias", nn.initializers.zeros_init(), (self.features,)))


class AttentionPool2d(nn.Module):
    """QKV attention pooling: the query is the mean token, keys/values all tokens.

    x: (B, h, w, C) -> (B, output_dim). With one query per head the key and value projections
    move off the L = h*w + 1 tokens: q.(t_j W_k + b_k) = t_j.(W_k q) + q.b_k, whose last term is
    the same for every j and leaves the softmax unchanged, and sum_j a_j (t_j W_v + b_v) =
    (sum_j a_j t_j) W_v + b_v. Per image that is 2 C^2 + 2 L heads C multiply-adds in place of
    2 L C^2; the result is torch's (every token's output computed, token 0 kept) up to rounding.
    """

    heads: int
    output_dim: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        b, h, w, c = x.shape
        tokens = x.reshape(b, h * w, c)
        tokens = jnp.concatenate([tokens.mean(axis=1, keepdims=True), tokens], axis=1)
        pos = self.param("positional_embedding", nn.initializers.normal(c ** -0.5), (h * w + 1, c))
        tokens = tokens + pos.astype(tokens.dtype)
        head_dim = c // self.heads
        q = nn.Dense(c, dtype=self.dtype, name="q_proj")(tokens[:, 0]).reshape(b, self.heads, head_dim)
        w_k, _ = _DenseParams(c, name="k_proj")(c)
        w_v, b_v = _DenseParams(c, name="v_proj")(c)
        per_head = lambda m: m.astype(self.dtype).reshape(c, self.heads, head_dim)  # noqa: E731
        u = jnp.einsum("chd,bhd->bhc", per_head(w_k), q) * head_dim ** -0.5       # (B, heads, C)
        logits = jnp.einsum("bhc,blc->bhl", u, tokens).astype(jnp.float32)
        a = jax.nn.softmax(logits, axis=-1).astype(self.dtype)                   # (B, heads, L)
        pooled = jnp.einsum("bhc,chd->bhd", jnp.einsum("bhl,blc->bhc", a, tokens), per_head(w_v))
        pooled = pooled.reshape(b, c) + b_v.astype(self.dtype)
        return nn.Dense(self.output_dim, dtype=self.dtype, name="c_proj")(pooled)


class _ImageInput(nn.Module):
    """What an image tower expects as input, read by `psljax.clip.preprocess` through
    `encode_image`: square frames of `image_size`, normalised by `mean` and `std`, resized with
    `interpolation`."""

    image_size: int = 224
    mean: Sequence[float] = (0.48145466, 0.4578275, 0.40821073)
    std: Sequence[float] = (0.26862954, 0.26130258, 0.27577711)
    interpolation: str = "bicubic"
    dtype: jnp.dtype = jnp.float32


class ModifiedResNet(_ImageInput, kw_only=True):
    """open_clip's ModifiedResNet (CLIP RN50/RN101/RN50x4...): 3-conv stem, bottleneck stages,
    attention pooling. x: (B, S, S, 3) normalised, S = image_size -> (B, output_dim).
    Keyword-only fields: `_ImageInput`'s and these.
    """

    layers: Sequence[int]
    output_dim: int
    heads: int
    width: int = 64

    @nn.compact
    def __call__(self, x):
        x = x.astype(self.dtype)
        x = nn.relu(_conv(self.width // 2, 3, self.dtype, "conv1", stride=2)(x))
        x = nn.relu(_conv(self.width // 2, 3, self.dtype, "conv2")(x))
        x = nn.relu(_conv(self.width, 3, self.dtype, "conv3")(x))
        x = _avg_pool(x, 2)
        for stage, blocks in enumerate(self.layers):
            for j in range(blocks):
                stride = 2 if (stage > 0 and j == 0) else 1
                x = Bottleneck(self.width * 2 ** stage, stride, self.dtype, name=f"layer{stage + 1}_{j}")(x)
        return AttentionPool2d(self.heads, self.output_dim, self.dtype, name="attnpool")(x)


class VisionTransformer(_ImageInput, kw_only=True):
    """open_clip's VisionTransformer: patch conv, class token, positional embedding, ln_pre,
    resblocks, ln_post, pooling ('tok' or 'avg'), projection. x: (B, S, S, 3) -> (B, output_dim).
    Keyword-only fields: `_ImageInput`'s and these."""

    patch_size: int
    width: int
    layers: int
    heads: int
    mlp_width: int
    output_dim: int
    act: str = "gelu"
    ln_eps: float = 1e-5
    layer_scale: bool = False
    ln_pre: bool = True
    pool_type: str = "tok"
    final_ln_after_pool: bool = False

    @nn.compact
    def __call__(self, x):
        p = self.patch_size
        x = nn.Conv(self.width, (p, p), strides=p, padding="VALID", use_bias=False, dtype=self.dtype,
                    name="conv1")(x.astype(self.dtype))
        b, gh, gw, _ = x.shape
        x = x.reshape(b, gh * gw, self.width)
        scale = self.width ** -0.5
        cls = self.param("class_embedding", nn.initializers.normal(scale), (self.width,))
        pos = self.param("positional_embedding", nn.initializers.normal(scale), (gh * gw + 1, self.width))
        x = jnp.concatenate([jnp.broadcast_to(cls.astype(x.dtype), (b, 1, self.width)), x], axis=1)
        x = x + pos.astype(x.dtype)
        if self.ln_pre:
            x = nn.LayerNorm(epsilon=self.ln_eps, dtype=self.dtype, name="ln_pre")(x)
        x = Transformer(self.width, self.heads, self.mlp_width, self.act, self.ln_eps, self.layer_scale, False,
                        self.dtype, layers=self.layers, name="transformer")(x)
        ln_post = nn.LayerNorm(epsilon=self.ln_eps, dtype=self.dtype, name="ln_post")
        pool = (lambda t: t[:, 0]) if self.pool_type == "tok" else (lambda t: t[:, 1:].mean(axis=1))
        pooled = ln_post(pool(x)) if self.final_ln_after_pool else pool(ln_post(x))
        proj = self.param("proj", nn.initializers.normal(scale), (self.width, self.output_dim))
        return pooled @ proj.astype(pooled.dtype)


class TextTransformer(_AttentionFields, kw_only=True):
    """open_clip's CLIP text tower: token + positional embedding, (causal) resblocks, ln_final,
    pooling, projection. tokens: (B, L) int, L <= context_length -> (B, output_dim).

    Pooling `pool_type`: 'argmax' (the EOT token has the largest id), 'eos' (first `eos_id`),
    'first', 'last'. `proj` is 'param' (x @ W), 'linear' (with bias) or 'none'.
    With the causal mask, a token sequence cut after its EOT token gives the same embedding as the
    full padded one, so L may be shorter than context_length. Keyword-only fields: those of
    `_AttentionFields` (width, heads, mlp_width, act, ln_eps, layer_scale, causal, dtype) and these.
    """

    vocab_size: int
    context_length: int
    layers: int
    output_dim: int
    causal: bool = True
    pool_type: str = "argmax"
    eos_id: int = 2
    proj: str = "param"

    @nn.compact
    def __call__(self, tokens):
        length = tokens.shape[1]
        x = nn.Embed(self.vocab_size, self.width, dtype=self.dtype, name="token_embedding")(tokens)
        pos = self.param("positional_embedding", nn.initializers.normal(0.01), (self.context_length, self.width))
        x = x + pos[:length].astype(x.dtype)
        x = Transformer(self.width, self.heads, self.mlp_width, self.act, self.ln_eps, self.layer_scale,
                        self.causal, self.dtype, layers=self.layers, name="transformer")(x)
        x = nn.LayerNorm(epsilon=self.ln_eps, dtype=self.dtype, name="ln_final")(x)
        if self.pool_type == "argmax":
            index = jnp.argmax(tokens, axis=-1)
        elif self.pool_type == "eos":
            index = jnp.argmax(tokens == self.eos_id, axis=-1)
        else:
            index = jnp.full(tokens.shape[:1], 0 if self.pool_type == "first" else length - 1)
        pooled = jnp.take_along_axis(x, index[:, None, None], axis=1)[:, 0]
        if self.proj == "param":
            w = self.param("text_projection", nn.initializers.normal(self.width ** -0.5), (self.width, self.output_dim))
            return pooled @ w.astype(pooled.dtype)
        if self.proj == "linear":
            return nn.Dense(self.output_dim, dtype=self.dtype, name="text_projection")(pooled)
        return pooled
