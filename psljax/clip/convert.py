"""open_clip model configs -> Flax towers, and open_clip state dicts -> Flax params.

A config is open_clip's model-config dict (`open_clip.get_model_config(name)`: `embed_dim`,
`vision_cfg`, `text_cfg`, optional `quick_gelu`, `custom_text`). `clip_config` fills it with
open_clip's own defaults (CLIPVisionCfg / CLIPTextCfg) and refuses the features these towers do
not implement, naming the field, before anything is built.
"""
import dataclasses
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from psljax.clip.towers import ModifiedResNet, TextTransformer, VisionTransformer

BN_EPS = 1e-5  # torch nn.BatchNorm2d default, used by open_clip's ModifiedResNet
_UNSUPPORTED_VISION = ("timm_model_name", "attentional_pool", "qk_norm", "scaled_cosine_attn", "scale_heads",
                       "scale_attn_inner", "scale_attn", "scale_fc", "output_tokens")
_UNSUPPORTED_TEXT = ("hf_model_name", "embed_cls", "qk_norm", "scaled_cosine_attn", "scale_heads",
                     "scale_attn_inner", "scale_attn", "scale_fc", "output_tokens")


def clip_config(config: Mapping[str, Any]) -> dict:
    """Normalise an open_clip model config: vision_cfg/text_cfg become full dicts with defaults.

    Raises ValueError naming the field for anything these towers do not implement
    (timm/HF towers, custom attention blocks, attentional pooling, CoCa class tokens, ...).
    """
    from open_clip.model import CLIPTextCfg, CLIPVisionCfg

    def full(cfg, cls, kind):
        cfg = dataclasses.asdict(cfg) if dataclasses.is_dataclass(cfg) else dict(cfg)
        unknown = set(cfg) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"CLIP config {kind}: unknown fields {sorted(unknown)}")
        return dataclasses.asdict(cls(**cfg))

    for key in ("embed_dim", "vision_cfg", "text_cfg"):
        if key not in config:
            raise ValueError(f"CLIP config: missing field '{key}'")
    vision = full(config["vision_cfg"], CLIPVisionCfg, "vision_cfg")
    text = full(config["text_cfg"], CLIPTextCfg, "text_cfg")
    for kind, cfg, names in (("vision_cfg", vision, _UNSUPPORTED_VISION), ("text_cfg", text, _UNSUPPORTED_TEXT)):
        for name in names:
            if cfg[name]:
                raise ValueError(f"CLIP config {kind}.{name}={cfg[name]!r} is not supported by psljax.clip")
        if cfg["block_type"] not in (None, "default"):
            raise ValueError(f"CLIP config {kind}.block_type={cfg['block_type']!r} is not supported")
        if set(cfg["norm_kwargs"] or {}) - {"eps"}:
            raise ValueError(f"CLIP config {kind}.norm_kwargs={cfg['norm_kwargs']} (only 'eps' is supported)")
        if (cfg["act_kwargs"] or {}) not in ({}, {"approximate": "tanh"}, {"approximate": "none"}):
            raise ValueError(f"CLIP config {kind}.act_kwargs={cfg['act_kwargs']} is not supported")
    if not isinstance(vision["layers"], (list, tuple)):
        if vision["pool_type"] not in ("tok", "avg"):
            raise ValueError(f"CLIP config vision_cfg.pool_type={vision['pool_type']!r} (need 'tok' or 'avg')")
        if vision["pos_embed_type"] not in ("learnable", "sin_cos_2d"):
            raise ValueError(f"CLIP config vision_cfg.pos_embed_type={vision['pos_embed_type']!r} is not supported")
    elif len(vision["layers"]) != 4:
        raise ValueError(f"CLIP config vision_cfg.layers={vision['layers']} (a ResNet needs 4 stages)")
    if text["pool_type"] not in ("argmax", "eos", "first", "last"):
        raise ValueError(f"CLIP config text_cfg.pool_type={text['pool_type']!r} is not supported")
    extra = set(config) - {"embed_dim", "vision_cfg", "text_cfg", "quick_gelu", "custom_text",
                           "init_logit_scale", "init_logit_bias", "nonscalar_logit_scale"}
    if extra:
        raise ValueError(f"CLIP config: unsupported top-level fields {sorted(extra)}")
    return {"embed_dim": int(config["embed_dim"]), "quick_gelu": bool(config.get("quick_gelu", False)),
            "custom_text": bool(config.get("custom_text", False)), "vision_cfg": vision, "text_cfg": text}


def _act(cfg, quick_gelu):
    if quick_gelu:
        return "quick_gelu"
    return "gelu_tanh" if (cfg["act_kwargs"] or {}).get("approximate") == "tanh" else "gelu"


def _ln_eps(cfg):
    return float((cfg["norm_kwargs"] or {}).get("eps", 1e-5))


def build_towers(config, *, mean, std, interpolation="bicubic", dtype=jnp.float32):
    """(image_module, text_module) for an open_clip model config (raw or from `clip_config`).

    `mean`, `std`, `interpolation`: the tower's preprocessing (open_clip's preprocess cfg).
    """
    cfg = clip_config(config)
    v, t, embed = cfg["vision_cfg"], cfg["text_cfg"], cfg["embed_dim"]
    pre = dict(mean=tuple(float(m) for m in mean), std=tuple(float(s) for s in std), interpolation=interpolation)
    size = v["image_size"]
    if not isinstance(size, int):
        if len(set(size)) != 1:
            raise ValueError(f"CLIP config vision_cfg.image_size={size}: only square inputs are supported")
        size = int(size[0])
    if isinstance(v["layers"], (list, tuple)):
        image = ModifiedResNet(layers=tuple(v["layers"]), output_dim=embed, heads=v["width"] * 32 // v["head_width"],
                               image_size=size, width=v["width"], dtype=dtype, **pre)
    else:
        image = VisionTransformer(
            patch_size=v["patch_size"], width=v["width"], layers=v["layers"], heads=v["width"] // v["head_width"],
            mlp_width=int(v["width"] * v["mlp_ratio"]), output_dim=embed, image_size=size,
            act=_act(v, cfg["quick_gelu"]), ln_eps=_ln_eps(v), layer_scale=v["ls_init_value"] is not None,
            ln_pre=not v["no_ln_pre"], pool_type=v["pool_type"], final_ln_after_pool=v["final_ln_after_pool"],
            dtype=dtype, **pre)
    no_proj = t["proj_type"] == "none" or not embed
    text = TextTransformer(
        vocab_size=t["vocab_size"], context_length=t["context_length"], width=t["width"], layers=t["layers"],
        heads=t["heads"], mlp_width=int(t["width"] * t["mlp_ratio"]), output_dim=embed or t["width"],
        act=_act(t, cfg["quick_gelu"]), ln_eps=_ln_eps(t), layer_scale=t["ls_init_value"] is not None,
        causal=not t["no_causal_mask"], pool_type=t["pool_type"], eos_id=t["eos_id"],
        proj="none" if no_proj else ("linear" if t["proj_bias"] else "param"), dtype=dtype)
    return image, text


class _StateDict:
    """Pops named tensors from a torch/NumPy state dict as float32 NumPy, with clear errors."""

    def __init__(self, sd):
        self.sd = dict(sd)

    def __call__(self, key):
        if key not in self.sd:
            raise KeyError(f"state dict has no '{key}': the checkpoint does not match this CLIP config")
        value = self.sd.pop(key)
        if hasattr(value, "detach"):
            value = value.detach().float().cpu().numpy()
        return np.asarray(value, dtype=np.float32)

    def has(self, key):
        return key in self.sd


def _dense(take, prefix):
    """torch nn.Linear (out, in) -> Flax Dense kernel (in, out)."""
    return {"kernel": take(f"{prefix}.weight").T, "bias": take(f"{prefix}.bias")}


def _layer_norm(take, prefix):
    return {"scale": take(f"{prefix}.weight"), "bias": take(f"{prefix}.bias")}


def _conv_bn(take, conv, bn):
    """Conv2d (O, I, kh, kw) + eval BatchNorm2d folded -> Flax Conv HWIO kernel and bias."""
    w = take(f"{conv}.weight")
    gamma, beta = take(f"{bn}.weight"), take(f"{bn}.bias")
    mean, var = take(f"{bn}.running_mean"), take(f"{bn}.running_var")
    take.sd.pop(f"{bn}.num_batches_tracked", None)
    s = gamma / np.sqrt(var + BN_EPS)
    return {"kernel": w.transpose(2, 3, 1, 0) * s, "bias": beta - mean * s}


def _transformer(take, prefix, layers, layer_scale):
    params = {}
    for i in range(layers):
        p = f"{prefix}.resblocks.{i}"
        block = {
            "ln_1": _layer_norm(take, f"{p}.ln_1"),
            "in_proj": {"kernel": take(f"{p}.attn.in_proj_weight").T, "bias": take(f"{p}.attn.in_proj_bias")},
            "out_proj": _dense(take, f"{p}.attn.out_proj"),
            "ln_2": _layer_norm(take, f"{p}.ln_2"),
            "c_fc": _dense(take, f"{p}.mlp.c_fc"),
            "c_proj": _dense(take, f"{p}.mlp.c_proj"),
        }
        if layer_scale:
            block["ls_1"], block["ls_2"] = take(f"{p}.ls_1.gamma"), take(f"{p}.ls_2.gamma")
        params[f"resblocks_{i}"] = block
    return params


def _resnet(take, module):
    params = {name: _conv_bn(take, f"visual.{name}", f"visual.bn{name[-1]}") for name in ("conv1", "conv2", "conv3")}
    for stage, blocks in enumerate(module.layers):
        for j in range(blocks):
            p = f"visual.layer{stage + 1}.{j}"
            block = {f"conv{k}": _conv_bn(take, f"{p}.conv{k}", f"{p}.bn{k}") for k in (1, 2, 3)}
            if take.has(f"{p}.downsample.0.weight"):
                block["downsample"] = _conv_bn(take, f"{p}.downsample.0", f"{p}.downsample.1")
            params[f"layer{stage + 1}_{j}"] = block
    params["attnpool"] = {"positional_embedding": take("visual.attnpool.positional_embedding"),
                          **{n: _dense(take, f"visual.attnpool.{n}") for n in ("q_proj", "k_proj", "v_proj", "c_proj")}}
    return params


def _vit(take, module):
    params = {"conv1": {"kernel": take("visual.conv1.weight").transpose(2, 3, 1, 0)},
              "class_embedding": take("visual.class_embedding"),
              "positional_embedding": take("visual.positional_embedding"),
              "transformer": _transformer(take, "visual.transformer", module.layers, module.layer_scale),
              "ln_post": _layer_norm(take, "visual.ln_post"),
              "proj": take("visual.proj")}
    if module.ln_pre:
        params["ln_pre"] = _layer_norm(take, "visual.ln_pre")
    return params


def _text(take, module, prefix):
    params = {"token_embedding": {"embedding": take(f"{prefix}token_embedding.weight")},
              "positional_embedding": take(f"{prefix}positional_embedding"),
              "transformer": _transformer(take, f"{prefix}transformer", module.layers, module.layer_scale),
              "ln_final": _layer_norm(take, f"{prefix}ln_final")}
    if module.proj == "param":
        params["text_projection"] = take(f"{prefix}text_projection")
    elif module.proj == "linear":
        params["text_projection"] = _dense(take, f"{prefix}text_projection")
    return params


def _check_shapes(params, module, example, where):
    """Every converted array has the shape the Flax module creates (no missing or extra leaves)."""
    expected = jax.eval_shape(module.init, jax.random.key(0), example)["params"]
    want = {jax.tree_util.keystr(k): v.shape for k, v in jax.tree_util.tree_leaves_with_path(expected)}
    got = {jax.tree_util.keystr(k): v.shape for k, v in jax.tree_util.tree_leaves_with_path(params)}
    for key in sorted(set(want) | set(got)):
        if want.get(key) != got.get(key):
            raise ValueError(f"{where} param {key}: checkpoint gives shape {got.get(key)}, "
                             f"the config's tower needs {want.get(key)} (does the checkpoint match the config?)")


def convert_state_dict(sd: Mapping[str, Any], config: Mapping[str, Any]) -> dict:
    """open_clip CLIP `state_dict()` -> {'image': ..., 'text': ..., 'logit_scale': ()} float32 NumPy.

    Conversions: Linear (out, in) -> Dense (in, out); Conv2d OIHW -> HWIO; eval BatchNorm folded
    into the preceding conv (scale gamma / sqrt(var + 1e-5)); torch's fused MHA in_proj kept fused
    as one Dense (q, k, v thirds of the output). `logit_scale` stays the log (exp(.) = 100 for
    OpenAI CLIP); `logit_bias` is kept when present. Keys left over raise ValueError.
    """
    cfg = clip_config(config)
    image_module, text_module = build_towers(cfg, mean=(0.0,) * 3, std=(1.0,) * 3)
    take = _StateDict(sd)
    image = _resnet(take, image_module) if isinstance(image_module, ModifiedResNet) else _vit(take, image_module)
    text = _text(take, text_module, "text." if cfg["custom_text"] else "")
    params = {"image": image, "text": text, "logit_scale": take("logit_scale").reshape(())}
    if take.has("logit_bias"):
        params["logit_bias"] = take("logit_bias").reshape(())
    leftover = sorted(k for k in take.sd if not k.endswith("attn_mask"))
    if leftover:
        raise ValueError(f"state dict keys not used by the CLIP config: {leftover[:8]}{' ...' if len(leftover) > 8 else ''}")
    size = image_module.image_size
    _check_shapes(image, image_module, jnp.zeros((1, size, size, 3)), "image tower")
    _check_shapes(text, text_module, jnp.zeros((1, text_module.context_length), jnp.int32), "text tower")
    return params
