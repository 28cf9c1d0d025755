"""PSL and baseline navigation agents (paper Sec. 4.2), pure-functional Flax linen.

One `NavAgent` serves four agent kinds, chosen by `NetworkConfig.kind`:
  psl            z_O = enc(rgb); z_SP = SPM(z_S ⊕ z_G); core input z_SP ⊕ z_O ⊕ emb(a_{t-1})
  zson           core input z_O ⊕ z_G ⊕ emb(a_{t-1})         (no CLIP observation, no SPM)
  semantic_only  core input z_S ⊕ z_G ⊕ emb(a_{t-1})         (two frozen CLIP towers)
  layout_only    core input enc(sobel(rgb)) ⊕ enc_g(sobel(goal_rgb)) ⊕ emb(a_{t-1})
With agent.encoder_film (our departure) the learnable encoder of psl and zson is enc(rgb | z_G),
FiLM-conditioned on the goal embedding after each ResNet stage. With agent.goal_fusion = "early"
(our departure, FGPrompt's early fusion, Sun et al. 2023) it is enc(rgb ⊕ goal_rgb): the goal image
joins the observation as three more input channels (image goals only).
z_S, the frozen CLIP embedding of the observation, is an *input* (computed outside with the
frozen CLIP params, never trained), so the agent's params hold only trainable weights.

Every call takes inputs with leading (T, B) axes: the encoders run on the flattened T*B frames
and only the recurrent core is scanned over T. A rollout step is the T = 1 case, so the rollout
and the PPO update share one code path.
"""
from __future__ import annotations

import dataclasses
from functools import partial
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from envs.physics import NUM_ACTIONS
from psljax.clip import l2_normalize

N_ACTIONS = NUM_ACTIONS  # the env's action set (envs.physics): STOP, FORWARD, LEFT, RIGHT, UP, DOWN
AGENT_KINDS = ("psl", "zson", "semantic_only", "layout_only")
# Which observation inputs each kind reads (besides prev_action / first).
KIND_INPUTS = {
    "psl": ("rgb", "z_s", "goal"),
    "zson": ("rgb", "goal"),
    "semantic_only": ("z_s", "goal"),
    "layout_only": ("rgb", "goal_rgb"),
}
# The kinds whose learnable encoder reads the observation (FiLM and early fusion apply to them).
OBSERVATION_ENCODER_KINDS = ("psl", "zson")


# ----------------------------------------------------------------------------- ResNet (GroupNorm)
class _ResBlock(nn.Module):
    """The settings of a residual block, and its bias-free conv and GroupNorm."""

    filters: int
    strides: int = 1
    groups: int = 16
    dtype: Any = jnp.float32

    def layers(self):
        return (partial(nn.Conv, use_bias=False, dtype=self.dtype),
                partial(nn.GroupNorm, num_groups=self.groups, dtype=self.dtype))


class BasicBlock(_ResBlock):
    """Two 3x3 convs with a residual connection (ResNet-18 block)."""

    @nn.compact
    def __call__(self, x):
        conv, norm = self.layers()
        y = nn.relu(norm()(conv(self.filters, (3, 3), self.strides)(x)))
        y = norm(scale_init=nn.initializers.zeros)(conv(self.filters, (3, 3))(y))
        if x.shape[-1] != self.filters or self.strides != 1:
            x = norm()(conv(self.filters, (1, 1), self.strides)(x))
        return nn.relu(x + y)


class BottleneckBlock(_ResBlock):
    """1x1 -> 3x3 -> 1x1 (x4) convs with a residual connection (ResNet-50 block)."""

    @nn.compact
    def __call__(self, x):
        conv, norm = self.layers()
        y = nn.relu(norm()(conv(self.filters, (1, 1))(x)))
        y = nn.relu(norm()(conv(self.filters, (3, 3), self.strides)(y)))
        y = norm(scale_init=nn.initializers.zeros)(conv(4 * self.filters, (1, 1))(y))
        if x.shape[-1] != 4 * self.filters or self.strides != 1:
            x = norm()(conv(4 * self.filters, (1, 1), self.strides)(x))
        return nn.relu(x + y)


class FiLM(nn.Module):
    """Feature-wise affine conditioning (Perez et al. 2018): x * (1 + gamma(c)) + beta(c), with
    gamma, beta linear in c and zero at initialisation (the unconditioned map).
    x (N, h, w, C), c (N, D) -> (N, h, w, C)."""

    @nn.compact
    def __call__(self, x, c):
        gamma, beta = jnp.split(nn.Dense(2 * x.shape[-1], kernel_init=nn.initializers.zeros,
                                         name="affine")(c.astype(jnp.float32)), 2, axis=-1)
        return (x * (1 + gamma[:, None, None, :]) + beta[:, None, None, :]).astype(x.dtype)


class ResNet(nn.Module):
    """GroupNorm ResNet: (N, H, W, C) -> (N, h, w, C_out), the last stage's feature map.

    Stage i has `stage_sizes[i]` blocks of width `width * 2**i` (x4 for bottlenecks); the stem is
    a stride-2 3x3 conv followed by a stride-2 max pool, as in ResNet but with a 3x3 kernel since
    our frames are small (32-128 px).
    """

    stage_sizes: Sequence[int]
    block: type = BasicBlock
    width: int = 32
    groups: int = 16
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, cond=None):
        x = nn.Conv(self.width, (3, 3), 2, use_bias=False, dtype=self.dtype)(x.astype(self.dtype))
        x = nn.relu(nn.GroupNorm(num_groups=self.groups, dtype=self.dtype)(x))
        x = nn.max_pool(x, (3, 3), (2, 2), padding="SAME")
        for i, n_blocks in enumerate(self.stage_sizes):
            for j in range(n_blocks):
                x = self.block(self.width * 2**i, strides=2 if i > 0 and j == 0 else 1,
                               groups=self.groups, dtype=self.dtype)(x)
            if cond is not None:
                x = FiLM(name=f"film{i}")(x, cond)
        return x


ResNet9 = partial(ResNet, stage_sizes=(1, 1, 1, 1), block=BasicBlock)
ResNet18 = partial(ResNet, stage_sizes=(2, 2, 2, 2), block=BasicBlock)
ResNet50 = partial(ResNet, stage_sizes=(3, 4, 6, 3), block=BottleneckBlock)
RESNETS = {"resnet9": ResNet9, "resnet18": ResNet18, "resnet50": ResNet50}


def sobel(rgb: jax.Array) -> jax.Array:
    """Gradient-magnitude image of (N, H, W, 3) frames -> (N, H, W, 1): the layout-only agent's
    input (paper Sec. 3), edges and contours with colour and texture removed."""
    gray = jnp.mean(rgb, axis=-1, keepdims=True)
    kx = jnp.array([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]], rgb.dtype)[:, :, None, None]
    dn = ("NHWC", "HWIO", "NHWC")
    pad = jnp.pad(gray, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="edge")
    gx = jax.lax.conv_general_dilated(pad, kx, (1, 1), "VALID", dimension_numbers=dn)
    gy = jax.lax.conv_general_dilated(pad, jnp.swapaxes(kx, 0, 1), (1, 1), "VALID", dimension_numbers=dn)
    return jnp.sqrt(gx**2 + gy**2 + 1e-12)


ENCODER_POOLS = ("gap", "spatial")
# Privileged goal position (NavEnv obs["pointgoal"]: rho, cos phi, sin phi), training-time only:
#   none    not read;
#   oracle  the core also reads it (habitat PointNav's GPS+compass): a diagnostic of the learner,
#           never a navigator;
#   aux     a linear head on the core output predicts it, trained with ppo.aux_coef * MSE (a
#           departure, after the auxiliary tasks of Ye et al. 2020); the policy never reads it.
#           With agent.pointgoal_near, a second linear head's logit for rho < env.success_distance
#           is trained with ppo.aux_coef * binary cross-entropy beside it (the STOP's question).
POINTGOALS = ("none", "oracle", "aux")
# How the goal meets the learnable encoder: "late" (the paper: only through z_G, after the encoder);
# "early" (departure): the encoder also reads the goal image, stacked on the observation's channels;
# "siamese" (departure): the same encoder also encodes the goal image alone, and the core reads
# z_O(goal) and z_O(obs) * z_O(goal) beside the paper's inputs (image goals only, like "early").
GOAL_FUSIONS = ("late", "early", "siamese")
# Scale of the frozen CLIP embeddings where the agent reads them:
#   raw  as the paper: z_S the raw image embedding (world-small: norm about 13, per-dimension RMS
#        0.8), z_G L2-normalised (RMS 1/sqrt(D), 0.06 for D = 256), so z_G reaches the SPM about
#        13 times weaker than z_S;
#   rms  a departure: each rescaled to unit RMS per dimension, z sqrt(D) / |z| (`rms_normalize`).
EMBED_NORMS = ("raw", "rms")
SPATIAL_FEATURES = 2048   # habitat-baselines ResNetEncoder: the compressed map holds about 2048 values


def rms_normalize(z):
    """z (..., D) -> z sqrt(D) / |z|: the direction of z at unit RMS per dimension."""
    return l2_normalize(z) * jnp.sqrt(z.shape[-1])


def embed_scale(embed_norm: str):
    """The map agent.embed_norm applies to z_S and z_G where the agent reads them (EMBED_NORMS)."""
    return rms_normalize if embed_norm == "rms" else (lambda z: z)


class ObservationEncoder(nn.Module):
    """Learnable image encoder z_O: resize to `image_size`, ResNet, then one of
      pool = "spatial" (habitat-baselines' ResNetEncoder, as in ZSON and PSL): a 3x3 conv compresses
               the (h, w, C) map to round(2048 / (h w)) channels, GroupNorm, ReLU, flatten, Linear
               -> `out_dim` with no activation (PSL's layout embedding), so where things are in the
               frame survives;
      pool = "gap": global average pool, Linear -> `out_dim`, ReLU (position in the frame is lost).

    rgb (N, H, W, C) in [0, 1] -> (N, out_dim). Inputs are normalised per channel to mean 0.5.
    cond (N, D), optional: FiLM-conditions the output of every ResNet stage on it (the goal
    embedding z_G with agent.encoder_film).
    goal_head > 0 (agent.encoder_goal_head, a departure): a head (Linear goal_head, ReLU, Linear 3)
    on that output predicts where the goal view was taken, p_hat = (rho, cos phi, sin phi) in the
    agent's frame (pretrained by `encoder_pretrain --objective localise`), and the encoder returns
    [z, p_hat] (N, out_dim + 3), so the agent reads the prediction itself.
    """

    arch: str = "resnet9"
    width: int = 16
    groups: int = 8
    image_size: int = 64
    out_dim: int = 128
    pool: str = "gap"
    dtype: Any = jnp.float32
    goal_head: int = 0

    @nn.compact
    def __call__(self, rgb, cond=None):
        z = self._embed(rgb, cond)
        if not self.goal_head:
            return z
        p_hat = nn.Dense(3, name="goal_head_out")(nn.relu(nn.Dense(self.goal_head, name="goal_head_hidden")(z)))
        return jnp.concatenate([z, p_hat], -1)

    def _embed(self, rgb, cond):
        if rgb.shape[1:3] != (self.image_size, self.image_size):
            rgb = jax.image.resize(rgb, (rgb.shape[0], self.image_size, self.image_size, rgb.shape[-1]),
                                   "bilinear")
        x = RESNETS[self.arch](width=self.width, groups=self.groups, dtype=self.dtype)((rgb - 0.5) / 0.25, cond)
        if self.pool == "gap":
            return nn.relu(nn.Dense(self.out_dim)(jnp.mean(x, axis=(1, 2)).astype(jnp.float32)))
        channels = max(self.groups, round(SPATIAL_FEATURES / (x.shape[1] * x.shape[2]) / self.groups) * self.groups)
        x = nn.Conv(channels, (3, 3), use_bias=False, dtype=self.dtype, name="compression")(x)
        x = nn.relu(nn.GroupNorm(num_groups=self.groups, dtype=self.dtype)(x))
        return nn.Dense(self.out_dim)(x.reshape(x.shape[0], -1).astype(jnp.float32))


class MLP(nn.Module):
    """Linear -> ReLU for each hidden size, then a final Linear (no activation): the SPM."""

    hidden: Sequence[int]
    out_dim: int

    @nn.compact
    def __call__(self, x):
        for h in self.hidden:
            x = nn.relu(nn.Dense(h)(x))
        return nn.Dense(self.out_dim)(x)


# ----------------------------------------------------------------------------- recurrent core
def initial_carry(core: str, hidden: int, layers: int, batch: int):
    """Zero recurrent state: a tuple over layers of (c, h) (LSTM) or h (GRU), each (batch, hidden)."""
    z = jnp.zeros((batch, hidden), jnp.float32)
    return tuple((z, z) if core == "lstm" else z for _ in range(layers))


class RecurrentStep(nn.Module):
    """One step of a stacked LSTM/GRU. The state of env b is zeroed where first[b] (a new episode
    starts): h <- where(first, 0, h) before the cell runs."""

    core: str = "lstm"
    hidden: int = 512

    @nn.compact
    def __call__(self, carry, inputs):
        x, first = inputs
        cell = nn.OptimizedLSTMCell if self.core == "lstm" else nn.GRUCell
        new = []
        for i, c in enumerate(carry):
            c = jax.tree.map(lambda h: jnp.where(first[:, None], jnp.zeros_like(h), h), c)
            c, x = cell(features=self.hidden, name=f"layer{i}")(c, x)
            new.append(c)
        return tuple(new), x


# ----------------------------------------------------------------------------- the agent
@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    """Architecture of a NavAgent (hashable; built from config.agent by `agent_config`)."""

    kind: str = "psl"
    encoder: str = "resnet9"
    encoder_width: int = 16
    encoder_groups: int = 8
    encoder_size: int = 64
    embed_dim: int = 128            # z_O
    encoder_pool: str = "gap"       # ObservationEncoder.pool
    spm_hidden: tuple = (1024,)
    spm_out: int = 1024             # z_SP; paper ablation best of {256, 1024, 2048}
    spm_product: bool = False       # departure: SPM also reads z_S * z_G (a linear layer can then sum it to the cosine)
    encoder_film: bool = False      # departure: z_O = enc(rgb | z_G), FiLM on z_G after each ResNet stage
    encoder_goal_head: int = 0      # departure: > 0 appends a goal guess to z_O (ObservationEncoder.goal_head)
    pointgoal: str = "none"         # POINTGOALS
    pointgoal_near: bool = False    # departure: with pointgoal 'aux', a second head's logit for "goal within reach"
    goal_fusion: str = "late"       # GOAL_FUSIONS
    embed_norm: str = "raw"         # EMBED_NORMS: scale of z_S and z_G where the agent reads them
    goal_cosine: bool = False       # departure: the core also reads cos(z_S, z_G) (psl, semantic_only)
    num_actions: int = N_ACTIONS    # departure when 4: the first 4 env actions only (no LOOK_UP / LOOK_DOWN)
    action_embed: int = 32
    core: str = "lstm"
    core_hidden: int = 512
    core_layers: int = 2
    dtype: str = "float32"          # encoder activations; "bfloat16" on accelerators

    def __post_init__(self):
        checks = [
            ("kind", self.kind in AGENT_KINDS, f"one of {AGENT_KINDS}"),
            ("encoder", self.encoder in RESNETS, f"one of {tuple(RESNETS)}"),
            ("encoder_pool", self.encoder_pool in ENCODER_POOLS, f"one of {ENCODER_POOLS}"),
            ("pointgoal", self.pointgoal in POINTGOALS, f"one of {POINTGOALS}"),
            ("embed_norm", self.embed_norm in EMBED_NORMS, f"one of {EMBED_NORMS}"),
            ("goal_fusion", self.goal_fusion in GOAL_FUSIONS, f"one of {GOAL_FUSIONS}"),
            ("goal_fusion", self.goal_fusion == "late" or self.kind in OBSERVATION_ENCODER_KINDS,
             "'late' for kind 'semantic_only' or 'layout_only' (no observation encoder to fuse into)"),
            ("core", self.core in ("lstm", "gru"), "'lstm' or 'gru'"),
            ("dtype", self.dtype in ("float32", "bfloat16"), "'float32' or 'bfloat16'"),
            ("encoder_film", not self.encoder_film or self.kind in OBSERVATION_ENCODER_KINDS,
             "false for kind 'semantic_only' or 'layout_only' (no goal-conditioned encoder)"),
            ("encoder_goal_head", self.encoder_goal_head >= 0 and (not self.encoder_goal_head or self.encoder_film),
             ">= 0, and 0 unless encoder_film is true (the head guesses where the goal is from z_G)"),
            ("pointgoal_near", not self.pointgoal_near or self.pointgoal == "aux",
             "false unless pointgoal is 'aux' (it is a second auxiliary head)"),
            ("goal_cosine", not self.goal_cosine or self.kind in ("psl", "semantic_only"),
             "false for kind 'zson' or 'layout_only' (no z_S)"),
            ("num_actions", self.num_actions in (4, N_ACTIONS),
             f"4 (STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT) or {N_ACTIONS} (and LOOK_UP, LOOK_DOWN)"),
            ("encoder_width", self.encoder_width % self.encoder_groups == 0,
             f"a multiple of encoder_groups={self.encoder_groups}"),
        ]
        for name in ("encoder_size", "embed_dim", "spm_out", "action_embed", "core_hidden", "core_layers"):
            checks.append((name, int(getattr(self, name)) > 0, "> 0"))
        for name, ok, want in checks:
            if not ok:
                raise ValueError(f"agent.{name} = {getattr(self, name)!r}: must be {want}")

    @property
    def inputs(self) -> tuple:
        goal_image = ("goal_rgb",) if self.goal_fusion != "late" else ()
        return KIND_INPUTS[self.kind] + goal_image + (("pointgoal",) if self.pointgoal != "none" else ())


def agent_config(cfg) -> NetworkConfig:
    """NetworkConfig from a mapping (e.g. config.agent); unknown keys are an error naming them."""
    d = dict(cfg)
    names = {f.name for f in dataclasses.fields(NetworkConfig)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f"agent: unknown keys {unknown}; valid keys are {sorted(names)}")
    if "spm_hidden" in d:
        d["spm_hidden"] = tuple(int(h) for h in d["spm_hidden"])
    return NetworkConfig(**d)


def observation_encoder(c: NetworkConfig, name: str = "encoder") -> ObservationEncoder:
    """The learnable encoder z_O that a NavAgent of architecture `c` builds under `name` (its
    pretraining, `psljax.encoder_pretrain`, builds the same one)."""
    return ObservationEncoder(c.encoder, c.encoder_width, c.encoder_groups, c.encoder_size,
                              c.embed_dim, c.encoder_pool, jnp.dtype(c.dtype), c.encoder_goal_head, name=name)


class NavAgent(nn.Module):
    """Actor-critic navigation agent.

    __call__(obs, carry) with obs a dict of (T, B, ...) arrays:
      rgb (T, B, H, W, 3) in [0, 1]     (psl, zson, layout_only; the encoder's output z_o (T*B,
        embed_dim) is sown as intermediates['z_o'] when that collection is mutable)
      z_o (T, B, embed_dim) in place of rgb (psl, zson): that output, stored by a rollout whose
        encoder is frozen; the encoder is then not run
      z_s (T, B, D) frozen CLIP embedding of rgb   (psl, semantic_only)
      goal (T, B, D) CLIP goal embedding           (psl, zson, semantic_only)
      goal_rgb (T, B, H, W, 3) goal image          (layout_only, goal_fusion 'early')
      pointgoal (T, B, 3) privileged goal position (agent.pointgoal 'oracle' reads it; 'aux' sows
        its prediction (T, B, 3) as intermediates['pointgoal'] when that collection is mutable)
      prev_action (T, B) int32, first (T, B) bool (obs_t starts an episode: state and prev action
      are reset; the start token num_actions stands for "no previous action")
    returns (carry, logits (T, B, num_actions) float32, value (T, B) float32); action a < num_actions
    is the env's action a (envs.physics order), so num_actions 4 never tilts the camera.
    """

    cfg: NetworkConfig

    def _encoder(self, name):
        return observation_encoder(self.cfg, name)

    @nn.compact
    def __call__(self, obs, carry):
        c = self.cfg
        first = obs["first"]
        t, b = first.shape
        flat = lambda x: x.reshape((t * b,) + x.shape[2:])  # noqa: E731
        scale = embed_scale(c.embed_norm)
        goal = scale(flat(obs["goal"])) if "goal" in c.inputs else None
        z_s = scale(flat(obs["z_s"])) if "z_s" in c.inputs else None
        cond = goal if c.encoder_film else None  # what the learnable encoder is conditioned on
        if c.kind in OBSERVATION_ENCODER_KINDS:
            encoder = self._encoder("encoder")
            if "z_o" in obs:  # a frozen encoder's output, stored by the rollout (`policy.make_policy`)
                z_o = flat(obs["z_o"])
            else:
                frames = jnp.concatenate([flat(obs["rgb"]), flat(obs["goal_rgb"])], -1) \
                    if c.goal_fusion == "early" else flat(obs["rgb"])
                z_o = encoder(frames, cond)
                self.sow("intermediates", "z_o", z_o)
            if c.goal_fusion == "siamese":  # one encoder, shared weights: does the view look like the goal's?
                z_og = encoder(flat(obs["goal_rgb"]), cond)
                siamese = [z_og, z_o * z_og]
        if c.kind == "psl":
            spm_in = [z_s, goal, z_s * goal] if c.spm_product else [z_s, goal]
            z_sp = MLP(c.spm_hidden, c.spm_out, name="spm")(jnp.concatenate(spm_in, -1))
            feats = [z_sp, z_o]
        elif c.kind == "zson":
            feats = [z_o, goal]
        elif c.kind == "semantic_only":
            feats = [z_s, goal]
        else:
            feats = [self._encoder("encoder")(sobel(flat(obs["rgb"]))),
                     self._encoder("goal_encoder")(sobel(flat(obs["goal_rgb"])))]
        if c.goal_fusion == "siamese":
            feats.extend(siamese)
        if c.goal_cosine:  # the frozen VLM's view-matching cue (std about 0.3 over one house's goal views)
            feats.append(jnp.sum(l2_normalize(z_s) * l2_normalize(goal), -1, keepdims=True))
        if c.pointgoal == "oracle":
            feats.append(flat(obs["pointgoal"]))
        prev = jnp.where(first, c.num_actions, obs["prev_action"])
        feats.append(nn.Embed(c.num_actions + 1, c.action_embed, name="prev_action")(flat(prev)))
        x = jnp.concatenate([f.astype(jnp.float32) for f in feats], -1).reshape(t, b, -1)
        core = nn.scan(RecurrentStep, variable_broadcast="params", split_rngs={"params": False},
                       in_axes=0, out_axes=0)(c.core, c.core_hidden, name="core")
        carry, s = core(carry, (x, first))
        logits = nn.Dense(c.num_actions, kernel_init=nn.initializers.orthogonal(0.01), name="actor")(s)
        value = nn.Dense(1, kernel_init=nn.initializers.orthogonal(1.0), name="critic")(s)[..., 0]
        if c.pointgoal == "aux":
            self.sow("intermediates", "pointgoal", nn.Dense(3, name="pointgoal_head")(s))
        if c.pointgoal_near:
            self.sow("intermediates", "near", nn.Dense(1, name="near_head")(s)[..., 0])
        return carry, logits, value

    def initial_carry(self, batch: int):
        """Zero recurrent state for `batch` environments."""
        return initial_carry(self.cfg.core, self.cfg.core_hidden, self.cfg.core_layers, batch)


def dummy_obs(cfg: NetworkConfig, batch: int, image_hw: tuple, goal_dim: int, clip_dim: int) -> dict:
    """Zero inputs of the right shapes (T = 1) for `NavAgent.init`."""
    obs = {"prev_action": jnp.zeros((1, batch), jnp.int32), "first": jnp.ones((1, batch), bool)}
    shapes = {"rgb": image_hw + (3,), "goal_rgb": image_hw + (3,), "goal": (goal_dim,), "z_s": (clip_dim,),
              "pointgoal": (3,)}
    for k in cfg.inputs:
        obs[k] = jnp.zeros((1, batch) + shapes[k], jnp.float32)
    return obs


def init_params(agent: NavAgent, key: jax.Array, obs: dict, carry):
    """agent.init(key, obs, carry) with the parameters drawn from an RBG key derived from `key`:
    XLA compiles one RngBitGenerator far faster than a threefry program per initialiser (a
    ResNet-9's init: 33 s -> 7 s on CPU). Deterministic in `key`."""
    rbg = jax.random.wrap_key_data(jnp.tile(jax.random.key_data(key), 2), impl="rbg")
    return agent.init(rbg, obs, carry)

