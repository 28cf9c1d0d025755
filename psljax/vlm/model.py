"""psljax's own small vision-language model: CLIP towers (psljax.clip.towers) in a small config,
trained contrastively on renders of the procedural world (psljax.vlm.pretrain).

A checkpoint is one `.npz`: every parameter under its '/'-joined path (float16 or float32) plus
'__config__', the JSON of `VLMConfig`. The shipped weights (`weights/world-small.npz`) have a
sidecar `world-small.json` holding their sha256, checked at load, and the training figures.

    clip = load_clip("psljax/world-small")                    # shipped weights (import psljax.vlm first)
    clip = load_clip("psljax/world-small", pretrained="random", seed=3)   # the random-weight floor
    clip = load_clip("psljax/world-small", pretrained="runs/vlm/world-small.npz")  # a checkpoint
"""
import dataclasses
import functools
import hashlib
import json
import os
from typing import Union

import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from psljax.clip.load import CLIPBundle
from psljax.clip.towers import ModifiedResNet, TextTransformer

NAME = "psljax/world-small"
WEIGHTS_DIR = os.path.join(os.path.dirname(__file__), "weights")
SHIPPED_WEIGHTS = os.path.join(WEIGHTS_DIR, "world-small.npz")
SHIPPED_CARD = os.path.join(WEIGHTS_DIR, "world-small.json")
TOKENIZER = "RN50"          # open_clip's BPE tokenizer (ships with open_clip, works offline)
TOKENIZER_VOCAB = 49408     # its vocabulary size


@dataclasses.dataclass(frozen=True)
class VLMConfig:
    """Tower sizes. Image: ModifiedResNet at `image_size` px (stem + len(layers) bottleneck stages,
    attention pooling); text: causal TextTransformer over open_clip's tokenizer; both -> embed_dim."""

    embed_dim: int = 256
    image_size: int = 64
    image_layers: tuple = (1, 1, 1)
    image_width: int = 32
    image_heads: int = 4
    text_width: int = 128
    text_layers: int = 3
    text_heads: int = 4
    context_length: int = 32
    vocab_size: int = TOKENIZER_VOCAB
    tokenizer: str = TOKENIZER
    mean: tuple = (0.5, 0.5, 0.5)
    std: tuple = (0.25, 0.25, 0.25)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str, where: str) -> "VLMConfig":
        d = json.loads(text)
        known = {f.name for f in dataclasses.fields(cls)}
        if set(d) - known:
            raise ValueError(f"{where}: unknown VLM config fields {sorted(set(d) - known)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def towers(config: VLMConfig, dtype=jnp.float32) -> tuple[ModifiedResNet, TextTransformer]:
    """The (image, text) Flax modules of `config`."""
    image = ModifiedResNet(layers=tuple(config.image_layers), output_dim=config.embed_dim, heads=config.image_heads,
                           image_size=config.image_size, width=config.image_width, mean=tuple(config.mean),
                           std=tuple(config.std), interpolation="bilinear", dtype=dtype)
    text = TextTransformer(vocab_size=config.vocab_size, context_length=config.context_length,
                           width=config.text_width, layers=config.text_layers, heads=config.text_heads,
                           mlp_width=4 * config.text_width, output_dim=config.embed_dim, dtype=dtype)
    return image, text


def init_params(config: VLMConfig, key) -> dict:
    """Random parameters {'image', 'text', 'logit_scale' = log(1 / 0.07)} (CLIP's initial temperature)."""
    image, text = towers(config)
    k_image, k_text = jax.random.split(key)
    x = jnp.zeros((1, config.image_size, config.image_size, 3), jnp.float32)
    tokens = jnp.zeros((1, config.context_length), jnp.int32)
    return {"image": image.init(k_image, x)["params"], "text": text.init(k_text, tokens)["params"],
            "logit_scale": jnp.asarray(np.log(1 / 0.07), jnp.float32)}


def make_bundle(config: VLMConfig, params: dict, model_id: str, dtype=jnp.float32) -> CLIPBundle:
    """A CLIPBundle (psljax.clip) over this model: encode_image / encode_text / tokenize work on it."""
    image, text = towers(config, dtype)
    return CLIPBundle(image, text, params, model_id, tokenizer_name=config.tokenizer)


def save_checkpoint(path: str, config: VLMConfig, params: dict, dtype=np.float16) -> str:
    """Write params (cast to `dtype`) and config to `path` (.npz); returns the file's sha256."""
    flat = traverse_util.flatten_dict(jax.device_get(params), sep="/")
    arrays = {k: np.asarray(v, dtype) for k, v in flat.items()}
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "wb") as f:
        np.savez_compressed(f, __config__=np.asarray(config.to_json()), **arrays)
    return sha256(path)


def sha256(path: str) -> str:
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def _check_tokenizer(config: VLMConfig, where: str) -> None:
    import open_clip

    vocab = open_clip.get_tokenizer(config.tokenizer).vocab_size
    if vocab != config.vocab_size:
        raise ValueError(f"{where}: tokenizer {config.tokenizer!r} has {vocab} tokens, the text tower's "
                         f"embedding table {config.vocab_size}")


def load_checkpoint(path: str, expected_sha256: Union[str, None] = None) -> tuple[VLMConfig, dict]:
    """(config, float32 params) from a `save_checkpoint` file. Raises ValueError naming the file when
    its checksum differs from `expected_sha256`, it is not a checkpoint, or a parameter's shape does
    not match the config (embedding size, tokenizer vocabulary)."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"VLM weights {path} not found")
    if expected_sha256 is not None and sha256(path) != expected_sha256:
        raise ValueError(f"VLM weights {path}: sha256 {sha256(path)[:12]}... != {expected_sha256[:12]}... recorded "
                         f"in its card (corrupt or replaced file)")
    try:
        with np.load(path, allow_pickle=False) as z:
            flat = {k: z[k] for k in z.files}
    except Exception as err:  # zip/npy format errors come as several exception types
        raise ValueError(f"VLM weights {path}: not a readable .npz ({err})") from None
    if "__config__" not in flat:
        raise ValueError(f"VLM weights {path}: no '__config__' entry (not a psljax.vlm checkpoint)")
    config = VLMConfig.from_json(str(flat.pop("__config__")), path)
    _check_tokenizer(config, path)
    want = traverse_util.flatten_dict(jax.eval_shape(functools.partial(init_params, config), jax.random.key(0)), sep="/")
    if set(want) != set(flat):
        raise ValueError(f"VLM weights {path}: parameters {sorted(set(want) ^ set(flat))[:4]} differ from the config's towers")
    for k, spec in want.items():
        if flat[k].shape != spec.shape:
            raise ValueError(f"VLM weights {path}: {k} has shape {flat[k].shape}, the config "
                             f"(embed_dim={config.embed_dim}, vocab_size={config.vocab_size}) needs {spec.shape}")
    params = traverse_util.unflatten_dict({k: jnp.asarray(v, jnp.float32) for k, v in flat.items()}, sep="/")
    return config, params


def shipped_card() -> dict:
    """The shipped weights' card (sha256, config, training command and figures)."""
    if not os.path.isfile(SHIPPED_CARD):
        raise FileNotFoundError(f"{SHIPPED_CARD} not found: the psljax/world-small weights are not installed")
    with open(SHIPPED_CARD) as f:
        return json.load(f)


def load_world_vlm(pretrained: Union[str, None] = None, seed: int = 0, dtype=jnp.float32) -> CLIPBundle:
    """`load_clip('psljax/world-small', pretrained, seed=, dtype=)`: pretrained None -> the shipped
    weights (checksum verified), 'random' -> random weights from `seed` in the shipped config,
    a path -> that checkpoint (psljax.vlm.pretrain output)."""
    if pretrained is None:
        card = shipped_card()
        config, params = load_checkpoint(SHIPPED_WEIGHTS, card["sha256"])
        return make_bundle(config, params, f"{NAME}/{card['sha256'][:12]}", dtype)
    if pretrained == "random":
        config = VLMConfig.from_json(json.dumps(shipped_card()["config"]), SHIPPED_CARD) \
            if os.path.isfile(SHIPPED_CARD) else VLMConfig()
        return make_bundle(config, init_params(config, jax.random.key(seed)), f"{NAME}/random-seed{seed}", dtype)
    config, params = load_checkpoint(pretrained)
    return make_bundle(config, params, f"{NAME}/file-{sha256(pretrained)[:12]}", dtype)
