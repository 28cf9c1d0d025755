"""The ZSON baseline: no CLIP observation encoder, no SPM, ZSON's 4 goal views, full-rotation reward."""
from configs.ablations import apply_ablation
from configs.base import base_config


def get_config():
    c = apply_ablation(base_config(), "zson")
    c.name = "zson"
    return c
