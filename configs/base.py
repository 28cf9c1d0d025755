"""The paper-scale PSL recipe, and the one source of REFERENCE.md's learning values. The world's
(episode length, camera, geodesic range, reward form) are read from envs/config.py, and the
goal-view and support-bank constants from their modules: those are their sources.

Every recipe starts from `base_config()` and overrides what it changes. Sections:
agent (psljax.networks.NetworkConfig), clip (the frozen VLM), env (houses, task, camera),
store (goal-view selection, paper Eq. 1), ppo, augment, support_bank, log.
"""
from ml_collections import ConfigDict, config_dict

from envs.config import CameraConfig, TaskConfig
from envs.physics import NUM_ACTIONS
from psljax import goal_store, support_bank


def base_config() -> ConfigDict:
    c = ConfigDict()
    c.name = "psl"
    c.seed = 0
    c.total_steps = 1_000_000_000          # 1G env steps (paper)
    c.distributed = False                  # several hosts: jax.distributed from JAX_* variables (README)
    # The learnable encoder's starting weights: a `python -m psljax.encoder_pretrain` file (the part
    # OVRL plays in the paper; ours is contrastive, a departure), or "" for a random start.
    c.encoder_init = ""
    # Departure: the learnable encoder keeps its starting weights (no gradient, no weight decay).
    c.encoder_frozen = False
    # A run folder (train.py's or psljax.export's) whose latest checkpoint's policy params a new run
    # starts from, as habitat-lab's pretrained weights: the same architecture and CLIP, any env or
    # PPO settings; Adam's moments, the RNG, the env steps and every environment start fresh. It
    # supersedes encoder_init (its params hold the encoder). "": none.
    c.init_from = ""

    c.agent = ConfigDict(dict(
        kind="psl",                        # psl | zson | semantic_only | layout_only
        encoder="resnet50", encoder_width=32, encoder_groups=16, encoder_size=128,
        embed_dim=128,                     # z_O: ResNet -> 128 linear
        encoder_pool="gap",                # gap | spatial (habitat ResNetEncoder compression + flatten)
        spm_product=False,                 # departure: SPM also reads z_S * z_G
        encoder_film=False,                # departure: the learnable encoder is FiLM-conditioned on z_G
        encoder_goal_head=0,               # departure: > 0 appends the encoder's goal-position guess to z_O
        embed_norm="raw",                  # raw (paper) | rms (departure): networks.EMBED_NORMS
        goal_cosine=False,                 # departure: the core also reads cos(z_S, z_G)
        pointgoal="none",                  # none | oracle (diagnostic) | aux (departure): networks.POINTGOALS
        pointgoal_near=False,              # departure: with aux, a "goal within reach" head (BCE) beside it
        goal_fusion="late",                # late (paper) | early (departure: the encoder reads rgb ⊕ goal image)
        spm_hidden=(1024,), spm_out=1024,  # SPM output 1024: best of {256, 1024, 2048} (paper ablation)
        num_actions=NUM_ACTIONS,           # 6 (paper) | 4 (departure: no LOOK_UP / LOOK_DOWN)
        action_embed=32, core="lstm", core_hidden=512, core_layers=2,
        dtype="float32",
    ))
    # pretrained: an open_clip tag or checkpoint path; None or "" (`--config.clip.pretrained=`) is the
    # model's own choice (random weights, the shipped file for psljax/world-small). A str placeholder,
    # so that a recipe's None can still be overridden from the command line.
    c.clip = ConfigDict(dict(name="RN50", pretrained=config_dict.placeholder(str), seed=0, dtype="float32"))
    c.clip.pretrained = "openai"

    c.env = ConfigDict(dict(
        houses="train:800",                # split:count of procedural houses (envs.scene.house_seeds)
        num_rooms=0,                       # 0: drawn per house (3..6)
        num_goals=32,                      # goal pool per house
        goal_seed=0,
        reward_type="psl",                 # psl: yaw-only angle terms (PRR); zson: full rotation
        angle_reward=TaskConfig.angle_reward,  # gated: 1[d_t <= 1](theta_{t-1} - theta_t) (ZSON); atg_fix
        failed_stop_reward=TaskConfig.failed_stop_reward,  # <= 0: paid on a failed STOP (departure; envs.rewards)
        success_distance=TaskConfig.success_distance,  # m, training's STOP radius; eval keeps the dataset's (1 m)
        max_steps=TaskConfig.max_steps,
        image_size=128,                    # rendered square frame (px); CLIP resizes to its own size
        hfov_deg=CameraConfig.hfov_deg,
        min_geodesic=TaskConfig.min_geodesic, max_geodesic=TaskConfig.max_geodesic,
        goal_rgb=False,                    # render the goal image: agents that read it (layout_only, early fusion) need it
        goal_store="",                     # .npz from `python -m psljax.goal_store build`; "" builds one
        # Curriculum (a departure; off in ZSON and PSL): episodes come from the first
        # curriculum_houses houses of env.houses (0: all) and the first curriculum_goals pool goals
        # of each (0: all), with starts at most curriculum_max_geodesic m from the goal (0: up to
        # max_geodesic), until curriculum_steps env steps, then from all.
        curriculum_houses=0, curriculum_goals=0, curriculum_max_geodesic=0.0, curriculum_steps=0,
    ))
    c.store = ConfigDict(dict(
        gvs=True,                          # entropy-minimised goal view selection (paper Eq. 1)
        pitches_deg=goal_store.PRR_PITCHES_DEG,  # PRR circles; (0.0,) without perspective relaxation
        num_yaws=goal_store.NUM_YAWS, num_keep=goal_store.NUM_KEEP, image_size=224, temperature=0.0,  # 0: the CLIP's logit scale
        zson_views=False,                  # also keep ZSON's 4 pitch-0 views beside the GVS ones (a departure: a goal-view mix)
    ))
    # ZSON ImageNav PPO recipe (REFERENCE.md)
    c.ppo = ConfigDict(dict(
        num_envs=32, rollout_len=64, epochs=2, num_minibatches=2,
        gamma=0.99, gae_lambda=0.95, clip_eps=0.2, clip_value_loss=True,
        entropy_coef=0.01, value_coef=0.5,
        lr=2.25e-4,
        lr_decay="constant",               # constant (REFERENCE.md) | linear to 0 at total_steps (habitat-baselines' use_linear_lr_decay)
        lr_decay_from=0,                   # env steps: a linear decay starts here (departure when > 0; constant before; never at or past total_steps)
        adam_eps=1e-5, weight_decay=1e-6, max_grad_norm=0.2,
        normalize_advantages=False,
        aux_coef=1.0,                      # weight of the pointgoal loss (agent.pointgoal = 'aux')
        bc_coef=0.0,                       # weight of the teacher-action loss (departure; ppo.expert_loss)
        truncation="terminal",             # time limit: terminal (habitat-baselines) | bootstrap from V(s_t)
        updates_per_chunk=10,              # updates per compiled chunk (one host round trip)
    ))
    c.augment = ConfigDict(dict(enabled=True, jitter=0.3, pad=4))
    # Support bank for semantic expansion inference (paper Eq. 3), built from the goal views that
    # training shows and saved in the run directory (support_bank.npz) for eval.py.
    c.support_bank = ConfigDict(dict(enabled=True, threshold=support_bank.PAPER_THRESHOLD,
                                     capacity=support_bank.DEFAULT_CAPACITY))
    c.log = ConfigDict(dict(
        checkpoint_every=10_000_000,       # env steps (paper: every 10M)
        keep_checkpoints=5,
        tensorboard=True,
    ))
    return c
