"""The GPU navigator (issue 9): the default's light agent and the shipped `psljax/world-small` VLM,
sized for one H100. 64 px frames, 3- to 6-room houses (drawn per house), many training houses with
16 goals each, goals 1-5 m away, 1024 envs.

Train it in chained runs of under 9 minutes, each resuming the last one's lean checkpoint
(`scripts/gpu_train.sh`). Build its goal-view store on a CPU first (`python -m psljax.experiment
--config=configs/navigator.py`; the `spm` row's took 2 min 37 s on 2 cores, 2026-12-25) and carry
it along with the slim wheels (`scripts/slim_wheels.sh`). docs/NAVIGATOR_MODEL_CARD.md has the
measured results.

Measured (2026-12-21, one H100, seed 0): 52.4 M steps in three chained calls (882 s of training at
60.6k env-steps/s) give 35.1 % val ImageNav and 32.1 % zero-shot ObjectNav (pretrained/navigator).
That budget misses the 60 % ImageNav target; training success was still rising (47.5 %). Trained on
an H200 to 123 M steps (3,760 updates, 1,935 s of training in all), the run gives 42.7 % ImageNav
but 24.9 % ObjectNav: the agent learns to stop short of objects (docs/LEARNING.md). The shipped
folder keeps update 1600.

Table 4's rows at this scale: `--config=configs/navigator.py:<row>` (`configs/ablations.py`). Trained
(seed 0, 52.4 M steps each): `zson` (38.0 % ImageNav, 11.1 % ObjectNav) and `spm` (45.1 % ImageNav,
the best on habitat's goal views, and 26.9 % ObjectNav; one H100, 883 s), against this recipe's
35.1 % and 32.1 % (docs/RESULTS.md). The `spm` run trained on to 114.7 M steps (3,500 updates, 1,939 s
of training on H100s) gives 52.7 % ImageNav and 40.6 % ObjectNav, above this recipe at both of its
trained budgets (52 M and 123 M steps) on both, and InstanceNav level with it
(pretrained/navigator-spm-115m). ImageNav still misses 60 %; training success (53 %) still rose.
`gvs_prr` (52.4 M steps), `gvs` (50.1 M steps, one H200) and `spm_gvs` (52.4 M steps, one H200:
40.0 % ImageNav, 22.0 % ObjectNav) are shipped too.

More envs hardly speed it up: the SPM agent at 4,096 envs (16 minibatches of 8,192 steps) made
71.9k env-steps/s on an H200 against 68.6k at 1,024 (docs/PERFORMANCE.md, forty-first session);
the 64 px render bounds the update. Learning at 4,096 envs is unmeasured.
"""
from configs.ablations import apply_ablation
from configs.default import get_config as default_config


def get_config(row: str = ""):
    c = default_config()
    c.encoder_init, c.encoder_frozen = "", False   # the default's pretrained encoder fits its architecture only
    c.name = "navigator"
    c.total_steps = 500_000_000            # stopped by time: chained runs resume from the last checkpoint
    c.agent.update(encoder_size=64, encoder_width=16, spm_hidden=(256,), spm_out=256, core_hidden=256)
    c.env.update(houses="train:512", num_rooms=0, num_goals=16, image_size=64, max_steps=160,
                 min_geodesic=1.0, max_geodesic=5.0,
                 curriculum_houses=0, curriculum_goals=0, curriculum_steps=0)   # the default's curriculum: off
    c.ppo.update(num_envs=1024, rollout_len=32, epochs=2, num_minibatches=4, lr=5e-4, updates_per_chunk=10,
                 lr_decay="constant", lr_decay_from=0)   # the default's decay: off
    c.support_bank.capacity = 20_000       # <= 10 MB, so the shipped folder stays under 20 MB
    c.log.update(checkpoint_every=4_000_000, keep_checkpoints=1)
    return apply_ablation(c, row)
