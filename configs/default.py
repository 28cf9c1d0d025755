"""`python train.py` with no arguments: PSL on a laptop CPU in about 10 minutes.

32 small houses, 32 px frames, a miniature ResNet, the shipped offline VLM `psljax/world-small`
(trained on our world, so goal-view entropy, the support bank and text goals carry real semantics;
goal views are rendered at its native 64 px), 16 envs; short episodes with near goals so that
learning shows in the logs. `--config.clip.name=RN50 --config.clip.pretrained=openai` (or a
checkpoint path) switches to open_clip weights.

It learns visibly but cannot reach the issue 9 target in its budget. Its departures: the
learnable encoder starts from a shipped pretrained file and stays frozen (`encoder_init`,
`encoder_frozen`; pretrained by `psljax.encoder_pretrain` on place pairs in 512 training houses,
where PSL starts from OVRL), the auxiliary goal-position loss (`agent.pointgoal=aux`: a
training-only head predicts where the goal is; the policy never reads it), time-limit steps
treated as terminal (habitat-baselines), and a curriculum: episodes come from the first 4 of its
32 training houses, with the first 8 of their 32 goal points, until 153,600 env steps, then from
all (`env.curriculum_*`), with a learning rate that stays constant until that switch and then
decays linearly to 0 (`ppo.lr_decay_from`; set it anew if you move `env.curriculum_steps`). Few
goals let the policy take off early; many houses then keep it from memorising them. 399,360 steps
took 9 min 37 s on a fresh clone alone on 2 AMD EPYC cores (set-up, the goal-view store and both
compiles included). On eval.py's default 500 val
episodes (20 held-out 2-room houses, goals 1-3 m away) it reaches ImageNav success 28.4 % over 5
training seeds (95 % interval 25.7-31.3; seeds 29.7, 29.4, 26.4, 28.2, 28.5), +3.2 (+0.6 to +5.9)
over the same curriculum at a constant rate (25.2 %, the same seeds) and 21.8 % (19.4-24.4) for
the earlier default (4 houses with 8 goal points each throughout, 245,760 steps); random policy
2.9 %, forward-only 0 %; the target is 40 %. docs/LEARNING.md has the runs behind this.

`--config=configs/default.py:gpu` is the same world and agent sized for one GPU: 64 envs and six
times the steps (2,396,160, 1,170 updates), the first stage kept at the default's 300 updates
(614,400 steps). On one H100 (four runs sharing the card, 168-174 s of training each) it reaches
36.0 % (32.8-39.3) over 3 seeds, +7.5 (+4.2 to +10.9) over the CPU default's same seeds, and still
misses 40 %; training success climbs to 50 % (docs/LEARNING.md, "The default's world with more
compute").

`--config=configs/default.py:zson` (or spm, gvs, spm_gvs, gvs_prr; `gpu-zson` at the GPU scale) is
a row of the paper's Table 4 (`configs/ablations.py`) in this world: the 2-core scale of issue 12's
ablations, trained in the default's budget with the default's curriculum.
"""
from configs.ablations import ABLATIONS, apply_ablation
from configs.base import base_config


def get_config(arg: str = ""):
    """arg: "[gpu][-ROW]": scale "" (2 CPU cores) or "gpu" (64 envs, 6x the steps, the same 300
    first-stage updates), then an optional Table 4 row of configs/ablations.py (PSL when absent)."""
    scale, row = ("gpu", arg[4:]) if arg == "gpu" or arg.startswith("gpu-") else ("", arg)
    if row not in ABLATIONS:
        raise ValueError(f"configs/default.py: unknown scale or Table 4 row {arg!r} (known: 'gpu', "
                         f"{', '.join(repr(r) for r in ABLATIONS if r)}, and 'gpu-ROW')")
    c = base_config()
    c.name = "default"
    c.total_steps = 399_360                # 780 updates: about 10 minutes on 2 cores with the frozen encoder
    c.encoder_init = "pretrained/encoder-default/encoder.npz"   # psljax.encoder_pretrain, train:512 houses
    c.encoder_frozen = True
    c.agent.update(encoder="resnet9", encoder_width=8, encoder_groups=4, encoder_size=32,
                   spm_hidden=(128,), spm_out=128, core_hidden=128, core_layers=1, pointgoal="aux")
    c.clip.update(name="psljax/world-small", pretrained=None)
    c.env.update(houses="train:32", num_rooms=2, num_goals=32, image_size=32, max_steps=64,
                 min_geodesic=1.0, max_geodesic=3.0, curriculum_houses=4, curriculum_goals=8, curriculum_steps=153_600)
    c.store.update(num_yaws=8, num_keep=4, image_size=64)
    c.ppo.update(num_envs=16, rollout_len=32, epochs=2, num_minibatches=2, lr=1e-3, max_grad_norm=0.5,
                 updates_per_chunk=5, lr_decay="linear", lr_decay_from=c.env.curriculum_steps)  # decays from the switch
    c.support_bank.capacity = 10_000
    c.log.update(checkpoint_every=50_000, keep_checkpoints=2)
    if scale == "gpu":
        first_stage_updates = c.env.curriculum_steps // (c.ppo.num_envs * c.ppo.rollout_len)   # 300
        c.name = "default-gpu"
        c.ppo.num_envs = 64
        c.total_steps = 6 * c.total_steps
        c.env.curriculum_steps = first_stage_updates * c.ppo.num_envs * c.ppo.rollout_len
        c.ppo.lr_decay_from = c.env.curriculum_steps
        c.log.checkpoint_every = 500_000
    return apply_ablation(c, row)
