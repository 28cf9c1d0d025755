"""The offline CLIP 'tiny-vit', registered with `load_clip` when psljax.clip is imported."""
import jax.numpy as jnp

from psljax.clip.load import CLIP_LOADERS, bundle_from_torch, register_clip_loader

# A miniature random-weight CLIP (2-layer ViT image tower at 32 px, 32-d), for CPU recipes and
# tests: no download, builds in a second. Its embeddings are random image features: they tell
# views apart (enough for ImageNav's view matching; a random ResNet tower's do not, its attention
# pool output hardly depends on the image) but carry no semantics.
TINY_CLIP_CONFIG = {"embed_dim": 32, "vision_cfg": {"layers": 2, "width": 64, "patch_size": 8, "head_width": 32,
                                                    "image_size": 32},
                    "text_cfg": {"context_length": 16, "width": 32, "heads": 2, "layers": 1}}


def _tiny_clip(pretrained=None, seed: int = 0, dtype=jnp.float32):
    import open_clip
    import torch

    if pretrained is not None:
        raise ValueError(f"clip.pretrained = {pretrained!r}: the 'tiny-vit' CLIP has random weights only (None)")
    torch.manual_seed(seed)
    model = open_clip.CLIP(**TINY_CLIP_CONFIG).eval()
    return bundle_from_torch(model, TINY_CLIP_CONFIG, f"tiny-vit/random-seed{seed}", tokenizer_name="RN50", dtype=dtype)


if "tiny-vit" not in CLIP_LOADERS:
    register_clip_loader("tiny-vit", _tiny_clip)
