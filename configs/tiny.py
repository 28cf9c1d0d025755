"""The smallest recipe that runs end to end (tests, smoke runs): one 2-room house, 16 px frames,
a miniature encoder, the miniature random-weight 'tiny-vit' CLIP (fast to compile; no semantics), a
1-layer GRU without the default's auxiliary loss, 8 envs, near goals and short episodes."""
from configs.default import get_config as default_config


def get_config():
    c = default_config()
    c.encoder_init, c.encoder_frozen = "", False   # the default's pretrained encoder fits its architecture only
    c.name = "tiny"
    c.total_steps = 1024
    c.agent.update(encoder_width=8, encoder_groups=4, encoder_size=16, spm_hidden=(32,), spm_out=32,
                   core="gru", core_hidden=64, core_layers=1, pointgoal="none")
    c.clip.update(name="tiny-vit", pretrained=None)
    c.env.update(houses="train:1", num_rooms=2, num_goals=8, image_size=16, max_steps=32, max_geodesic=2.5,
                 curriculum_houses=0, curriculum_goals=0, curriculum_steps=0)   # the default's curriculum: off
    c.store.update(image_size=32)
    c.ppo.update(num_envs=8, rollout_len=16, updates_per_chunk=2, lr_decay="constant", lr_decay_from=0)  # the default's decay: off
    c.support_bank.enabled = False
    c.log.update(checkpoint_every=512, keep_checkpoints=3, tensorboard=False)
    return c
