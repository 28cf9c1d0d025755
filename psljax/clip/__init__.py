"""CLIP in Flax, converted from open_clip: towers, weight conversion, loading, encoders."""
from psljax.clip.convert import build_towers, clip_config, convert_state_dict
from psljax.clip.load import (CLIP_LOADERS, CLIPBundle, bundle_from_torch, encode_image, encode_text, load_clip,
                              preprocess, register_clip_loader, tokenize)
from psljax.clip.towers import ModifiedResNet, TextTransformer, VisionTransformer

__all__ = ["CLIP_LOADERS", "CLIPBundle", "ModifiedResNet", "TextTransformer", "VisionTransformer", "build_towers",
           "bundle_from_torch", "clip_config", "convert_state_dict", "encode_image", "encode_text", "load_clip",
           "preprocess", "register_clip_loader", "tokenize"]
