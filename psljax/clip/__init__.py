"""CLIP in Flax, converted from open_clip: towers, weight conversion, loading, encoders.

    clip = load_clip("RN50", "openai")            # or pretrained=None (random, seeded), or a file
    embed = jax.jit(lambda p, rgb: encode_image(clip, p, rgb))
    z = embed(clip.params["image"], frames)       # frames (B, H, W, 3) in [0, 1] -> (B, 1024)
    t = encode_text(clip, clip.params["text"], tokenize(["a chair"], clip))

Embeddings are not L2-normalised (`l2_normalize`); exp(clip.params["logit_scale"]) is CLIP's softmax
scale. Importing the package registers the offline random-weight CLIP 'tiny-vit' (`psljax.clip.tiny`).
"""
from psljax.clip.convert import build_towers, clip_config, convert_state_dict
from psljax.clip.load import (CLIP_LOADERS, CLIPBundle, bundle_from_torch, encode_image, encode_text, l2_normalize,
                              load_clip, preprocess, register_clip_loader, tokenize)
from psljax.clip import tiny  # noqa: F401,E402  (registers 'tiny-vit')
from psljax.clip.towers import ModifiedResNet, TextTransformer, VisionTransformer

__all__ = ["CLIP_LOADERS", "CLIPBundle", "ModifiedResNet", "TextTransformer", "VisionTransformer", "build_towers",
           "bundle_from_torch", "clip_config", "convert_state_dict", "encode_image", "encode_text", "l2_normalize", "load_clip",
           "preprocess", "register_clip_loader", "tokenize"]
