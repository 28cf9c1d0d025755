"""PSL at paper scale (CLIP RN50 at 224 px, ResNet-50 at 128 px, LSTM 2x512, 1G steps), and the
rows of the paper's Table 4 as named variants: `--config=configs/psl.py:<row>`."""
from configs.ablations import apply_ablation
from configs.base import base_config


def get_config(row: str = ""):
    return apply_ablation(base_config(), row)
