"""Load open_clip CLIP models as Flax towers, and the pure functions that run them.

`load_clip(name, pretrained)` builds the torch model with open_clip, converts its state dict
(`convert.convert_state_dict`) and returns a `CLIPBundle`. `encode_image` / `encode_text` /
`preprocess` are pure and jittable (close over the bundle, pass its params). torch and open_clip
are imported only when a model is loaded or text is tokenized.
"""
import dataclasses
import functools
import hashlib
import os
from typing import Callable, Sequence, Union

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from psljax.clip.convert import build_towers, clip_config, convert_state_dict
from psljax.clip.towers import ModifiedResNet, TextTransformer, VisionTransformer

_RESIZE_METHODS = ("nearest", "bilinear", "bicubic", "lanczos3", "lanczos5")


@dataclasses.dataclass(frozen=True, eq=False)
class CLIPBundle:
    """A converted CLIP model.

    params: {'image': image tower params, 'text': text tower params, 'logit_scale': () log of the
    softmax scale (exp = 100 for OpenAI CLIP)[, 'logit_bias']}, float32 arrays.
    model_id: '<open_clip name>/<tag>', '<name>/random-seed<k>' or '<name>/file-<sha256[:12]>';
    embedding stores record it so that embeddings of different models are never mixed.
    """

    image_module: nn.Module
    text_module: TextTransformer
    params: dict
    model_id: str
    tokenizer_name: str = ""

    @property
    def image_size(self) -> int:
        return self.image_module.image_size

    @property
    def mean(self) -> tuple:
        return self.image_module.mean

    @property
    def std(self) -> tuple:
        return self.image_module.std

    @property
    def embed_dim(self) -> int:
        return self.image_module.output_dim

    @property
    def context_length(self) -> int:
        return self.text_module.context_length


# name -> loader(pretrained=..., seed=..., dtype=...) -> CLIPBundle, for models that are not open_clip
# configs (e.g. an offline default VLM shipped with psljax). `load_clip` consults it first.
CLIP_LOADERS: dict[str, Callable[..., CLIPBundle]] = {}


def register_clip_loader(name: str, loader: Callable[..., CLIPBundle]) -> None:
    """Make `load_clip(name, ...)` call `loader(pretrained=, seed=, dtype=)`."""
    CLIP_LOADERS[name] = loader


def _weights_hint(name: str) -> str:
    registered = ", ".join(f"load_clip({n!r})" for n in sorted(CLIP_LOADERS)) or \
        "none is registered yet (psljax.clip.register_clip_loader)"
    return (f"supply them as a local checkpoint (load_clip({name!r}, pretrained='/path/to/open_clip_pytorch_model.bin')), "
            f"as a Hugging Face hub cache under HF_HOME, or use a registered offline model: {registered}.")


def _sha256(path: str) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 24), b""):
            digest.update(block)
    return digest.hexdigest()


def bundle_from_torch(model, config, model_id: str, *, tokenizer_name: str = "", dtype=jnp.float32) -> CLIPBundle:
    """Convert an open_clip `CLIP` torch model built from `config` (its model-config dict)."""
    import open_clip

    pre = open_clip.get_model_preprocess_cfg(model)
    image, text = build_towers(config, mean=pre.get("mean", open_clip.OPENAI_DATASET_MEAN),
                               std=pre.get("std", open_clip.OPENAI_DATASET_STD),
                               interpolation=pre.get("interpolation", "bicubic"), dtype=dtype)
    if image.interpolation not in _RESIZE_METHODS:
        raise ValueError(f"{model_id}: preprocess interpolation {image.interpolation!r} not in {_RESIZE_METHODS}")
    params = jax.tree.map(jnp.asarray, convert_state_dict(model.state_dict(), config))
    return CLIPBundle(image, text, params, model_id, tokenizer_name)


def _resolve_weights(name: str, config: dict, pretrained: Union[str, None], seed: int) -> tuple[bool, str]:
    """(quick_gelu, model_id) for open_clip model `name` with weights `pretrained`; raises
    FileNotFoundError saying how to supply weights when `pretrained` is neither a tag nor a file."""
    import open_clip

    quick_gelu = bool(config.get("quick_gelu", False))
    if pretrained is None:
        return quick_gelu, f"{name}/random-seed{seed}"
    tag = open_clip.get_pretrained_cfg(name, pretrained)
    if tag:  # OpenAI's weights were trained with QuickGELU: the tag says so, the plain config does not
        return quick_gelu or bool(tag.get("quick_gelu", False)), f"{name}/{pretrained}"
    if os.path.isfile(pretrained):
        return quick_gelu, f"{name}/file-{_sha256(pretrained)[:12]}"
    raise FileNotFoundError(
        f"load_clip({name!r}, pretrained={pretrained!r}): neither an open_clip tag for {name} "
        f"({open_clip.list_pretrained_tags_by_model(name)}) nor a file; " + _weights_hint(name))


def load_clip(name: str, pretrained: Union[str, None] = None, *, seed: int = 0, dtype=jnp.float32) -> CLIPBundle:
    """Load open_clip model `name` (e.g. 'RN50', 'ViT-B-32') as Flax towers.

    pretrained: None or "" -> random weights from torch.manual_seed(seed) (the same in torch and Flax);
    an open_clip tag ('openai', ...; the tag's quick_gelu setting is applied, as OpenAI weights need
    QuickGELU); or a checkpoint file path. dtype: activation dtype (params stay float32).
    Names registered with `register_clip_loader` are served by their loader.
    """
    pretrained = pretrained or None
    if name in CLIP_LOADERS:
        return CLIP_LOADERS[name](pretrained=pretrained, seed=seed, dtype=dtype)
    import open_clip
    import torch

    config = open_clip.get_model_config(name)
    if config is None:
        raise ValueError(f"load_clip: unknown CLIP model {name!r}: not an open_clip config "
                         f"(e.g. {open_clip.list_models()[:6]}...) nor registered ({sorted(CLIP_LOADERS)})")
    clip_config(config)
    quick_gelu, model_id = _resolve_weights(name, config, pretrained, seed)
    if pretrained is None:
        torch.manual_seed(seed)
    try:
        model = open_clip.create_model(name, pretrained=pretrained, force_quick_gelu=quick_gelu)
    except RuntimeError as err:
        if pretrained is None or "download" not in str(err).lower():
            raise
        # ConnectionError (an OSError): the CLIs print it as one line, like any missing file
        raise ConnectionError(f"CLIP weights {model_id} could not be fetched (offline?): " + _weights_hint(name)) from err
    return bundle_from_torch(model.eval(), {**config, "quick_gelu": quick_gelu}, model_id,
                             tokenizer_name=name, dtype=dtype)


def preprocess(images: jax.Array, size: int, mean: Sequence[float], std: Sequence[float],
               interpolation: str = "bicubic") -> jax.Array:
    """Square frames (B, H, W, 3) in [0, 1] -> CLIP input (B, size, size, 3), float32.

    Resize with `jax.image.resize` (antialiased when shrinking; its bicubic is Keys a = -0.5, the
    kernel of PIL and of torchvision's antialiased tensor resize), then (x - mean) / std per
    channel. For square frames this is CLIP's resize-shortest-side + centre crop + normalise.
    Skipped resize when H = W = size.
    """
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"preprocess: images must be (B, H, W, 3) RGB, got shape {images.shape}")
    if not jnp.issubdtype(images.dtype, jnp.floating):
        raise ValueError(f"preprocess: images must be floats in [0, 1], got {images.dtype} (divide uint8 frames by 255)")
    if images.shape[1] != images.shape[2]:
        raise ValueError(f"preprocess: frames must be square (H == W), got {images.shape[1]}x{images.shape[2]}")
    if interpolation not in _RESIZE_METHODS:
        raise ValueError(f"preprocess: interpolation {interpolation!r} not in {_RESIZE_METHODS}")
    x = images.astype(jnp.float32)
    if x.shape[1] != size:
        x = jax.image.resize(x, (x.shape[0], size, size, 3), method=interpolation, antialias=True)
    return (x - jnp.asarray(mean, jnp.float32)) / jnp.asarray(std, jnp.float32)


def _tower_params(params, tower: str, where: str):
    if isinstance(params, dict) and "image" in params and "text" in params:
        raise TypeError(f"{where}: pass the {tower} tower's params (bundle.params[{tower!r}]), not the whole bundle.params")
    return params


def _image_module(clip) -> nn.Module:
    module = clip.image_module if isinstance(clip, CLIPBundle) else clip
    if not isinstance(module, (ModifiedResNet, VisionTransformer)):
        raise TypeError(f"encode_image: expected a CLIPBundle or a CLIP image tower, got {type(clip).__name__}")
    return module


def l2_normalize(x, eps: float = 1e-12) -> jax.Array:
    """x / max(||x||, eps) along the last axis, float32: psljax's one L2 normalisation."""
    x = jnp.asarray(x, jnp.float32)
    return x / jnp.maximum(jnp.linalg.norm(x, axis=-1, keepdims=True), eps)


def encode_image(clip: Union[CLIPBundle, nn.Module], params, images: jax.Array) -> jax.Array:
    """Frames (B, H, W, 3) in [0, 1], any square size -> image embeddings (B, D) float32, NOT L2-normalised.

    params: the image tower's params (`bundle.params['image']`). PSL uses this raw RN50 embedding
    (D = 1024) as z_S; goal embeddings are L2-normalised by the caller.
    """
    module = _image_module(clip)
    x = preprocess(images, module.image_size, module.mean, module.std, module.interpolation)
    return module.apply({"params": _tower_params(params, "image", "encode_image")}, x).astype(jnp.float32)


def encode_text(clip: Union[CLIPBundle, TextTransformer], params, tokens: jax.Array) -> jax.Array:
    """Token ids (B, L) int, L <= context_length (from `tokenize`) -> text embeddings (B, D) float32,
    NOT L2-normalised. params: the text tower's params (`bundle.params['text']`)."""
    module = clip.text_module if isinstance(clip, CLIPBundle) else clip
    if not isinstance(module, TextTransformer):
        raise TypeError(f"encode_text: expected a CLIPBundle or a CLIP text tower, got {type(clip).__name__}")
    if tokens.ndim != 2 or not jnp.issubdtype(tokens.dtype, jnp.integer):
        raise ValueError(f"encode_text: tokens must be (B, L) integers, got {tokens.dtype} {tokens.shape}")
    if tokens.shape[1] > module.context_length:
        raise ValueError(f"encode_text: {tokens.shape[1]} tokens exceed the context length {module.context_length}")
    return module.apply({"params": _tower_params(params, "text", "encode_text")}, tokens).astype(jnp.float32)


@functools.lru_cache(maxsize=8)
def _tokenizer(name: str, context_length: Union[int, None]):
    import open_clip

    return open_clip.get_tokenizer(name, context_length=context_length)


def tokenize(texts: Union[str, Sequence[str]], clip: Union[CLIPBundle, str] = "RN50") -> np.ndarray:
    """Texts -> (N, context_length) int32 token ids with open_clip's tokenizer (offline; the BPE
    vocabulary ships with open_clip). Texts longer than the context are truncated, EOT kept."""
    texts = [texts] if isinstance(texts, str) else list(texts)
    if isinstance(clip, CLIPBundle):
        name, length = clip.tokenizer_name, clip.context_length
    else:
        name, length = clip, None  # the config's context length
    return np.asarray(_tokenizer(name, length)(texts), dtype=np.int32)
