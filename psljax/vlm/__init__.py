"""psljax's offline default VLM: small CLIP towers trained contrastively on renders of the procedural
world (issue 6). Importing this package registers `load_clip("psljax/world-small", pretrained)`:
None -> the shipped weights, 'random' -> random weights (seeded), a path -> a pretrain checkpoint.
"""
from psljax.clip.load import CLIP_LOADERS, register_clip_loader
from psljax.vlm.model import NAME, VLMConfig, load_checkpoint, load_world_vlm, make_bundle, save_checkpoint

if NAME not in CLIP_LOADERS:
    register_clip_loader(NAME, load_world_vlm)

__all__ = ["NAME", "VLMConfig", "load_checkpoint", "load_world_vlm", "make_bundle", "save_checkpoint"]
