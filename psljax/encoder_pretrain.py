"""Self-supervised pretraining of the learnable observation encoder: the part OVRL plays in PSL.

PSL starts its learnable encoder from OVRL weights (a ResNet-50 trained with DINO on indoor
images before any RL); psljax's RL otherwise starts it at random. This pretrains the very
`networks.ObservationEncoder` a recipe's agent builds, on renders of training houses, and writes
its weights for `--config.encoder_init=FILE`.

Departure (ours): the objective is InfoNCE on place pairs, not DINO. A pair is two views of one
place: the second camera stands within `shift_m` of the first and turns by up to `turn_deg`, at
the same pitch. Both frames get RL's augmentation (`psljax.augment`). With u_i, v_i the
L2-normalised projections of pair i in a batch of B,
    L = 1/2 [CE(u V^T / tau, i) + CE(v U^T / tau, i)]          (symmetric InfoNCE, tau = 0.1)
so the encoder learns what tells one place from the others, which no RL reward has to teach it.
The projection head (Linear, ReLU, Linear) is dropped after pretraining.

Objective 'localise' (ours, `--objective localise`, for an agent with agent.encoder_film): the
encoder reads the agent's frame FiLM-conditioned on a goal view's frozen VLM embedding z_G, as
the agent's does, and a head (Linear, ReLU, Linear) regresses where that goal view was taken, in
the agent's frame: p = (rho, cos phi, sin phi) (`envs.nav_env.pointgoal`), with the auxiliary
goal-position loss E[|p_hat - p|^2] (`ppo.pointgoal_loss`). Goal views are rendered as the
goal-view store renders them (its size and pitches, GOAL_VIEW_HFOV_DEG) at random yaws where an
agent fits; `views_per_goal` agent views stand within `radius_m` of each (distance uniform in
[0, radius_m], so near views are dense). z_O then carries "the goal is
there, about this far", a cue that the frozen VLM's embeddings alone give only at the goal
view's own pose (docs/LEARNING.md). The head is dropped after pretraining, unless it is the
encoder's own (agent.encoder_goal_head > 0): then the agent reads its guess p_hat beside z_O.

  python -m psljax.encoder_pretrain --config=configs/default.py --houses train:256 --out FILE

Files are `goal_store.save_checked_npz` archives: the encoder's params (flattened with '/') and a
meta that names the architecture fields (ENCODER_FIELDS) and camera they were made for, the
houses, steps, losses, and place-retrieval accuracy on held-out val houses before and after.
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
import zipfile
from functools import partial

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import traverse_util

from envs.cli import cli
from envs.config import GOAL_VIEW_HFOV_DEG, AgentConfig
from envs.geodesic import footprint_boxes, rect_distance
from envs.physics import free_start_poses, wrap_angle
from psljax import networks, results
from psljax.augment import augment
from psljax.clip import l2_normalize

# NetworkConfig fields that fix the encoder's params; a file made for others is refused. Files
# written before encoder_film and encoder_goal_head were among them hold neither (their defaults).
ENCODER_FIELDS = ("encoder", "encoder_width", "encoder_groups", "encoder_size", "embed_dim", "encoder_pool",
                  "encoder_film", "encoder_goal_head")
OBJECTIVES = ("place", "localise")
PITCH_CHOICES = (0.0, -1.0, 1.0)   # pitch of a pair in tilt steps (the agent mostly looks level)
PITCH_PROBS = (0.7, 0.15, 0.15)


@dataclasses.dataclass(frozen=True)
class PretrainSettings:
    """objective: OBJECTIVES (module docstring). place: shift_m: the second view's camera within
    this distance (m, uniform on the disc); turn_deg: its yaw within +-turn_deg; tau: InfoNCE
    temperature; proj_dim: projection head output. localise: `pairs` (agent view, goal view)
    samples, views_per_goal agent views within radius_m (m) of each goal view; proj_dim: the
    head's hidden width."""

    objective: str = "place"
    pairs: int = 16384
    steps: int = 1500
    batch: int = 256
    lr: float = 1e-3
    tau: float = 0.1
    proj_dim: int = 64
    shift_m: float = 0.25
    turn_deg: float = 30.0
    radius_m: float = 3.0
    views_per_goal: int = 16
    seed: int = 0

    def __post_init__(self):
        if self.objective not in OBJECTIVES:
            raise ValueError(f"encoder pretraining: objective = {self.objective!r} must be one of {OBJECTIVES}")
        for f in ("pairs", "steps", "batch", "proj_dim", "views_per_goal"):
            if not (isinstance(getattr(self, f), int) and getattr(self, f) >= 1):
                raise ValueError(f"encoder pretraining: {f} = {getattr(self, f)!r} must be an integer >= 1")
        for f in ("lr", "tau"):
            if not (math.isfinite(getattr(self, f)) and getattr(self, f) > 0):
                raise ValueError(f"encoder pretraining: {f} = {getattr(self, f)!r} must be a finite number > 0")
        if self.batch > self.pairs:
            raise ValueError(f"encoder pretraining: batch = {self.batch} must be <= pairs = {self.pairs}")
        if not 0 <= self.shift_m < 1 or not 0 <= self.turn_deg <= 180:
            raise ValueError(f"encoder pretraining: shift_m = {self.shift_m} must be in [0, 1) m and "
                             f"turn_deg = {self.turn_deg} in [0, 180]")
        if not (math.isfinite(self.radius_m) and 0 < self.radius_m <= 10):
            raise ValueError(f"encoder pretraining: radius_m = {self.radius_m!r} must be in (0, 10] m")


def sample_pairs(scenes, num: int, rng: np.random.Generator, settings: PretrainSettings,
                 agent: AgentConfig = AgentConfig()) -> dict[str, np.ndarray]:
    """Camera poses of `num` place pairs in `scenes` (host NumPy): scene (num,), and for views a
    and b: xy (num, 2) m, yaw (num,) rad, pitch (num,) rad. View a stands where an agent may stand
    (`physics.free_start_poses`); view b moves by up to shift_m (kept only where an agent fits,
    else it stays at a's place) and turns by up to turn_deg."""
    scene, xy_a = free_start_poses(scenes, num, rng, agent)
    yaw_a = rng.uniform(-np.pi, np.pi, num)
    pitch = np.radians(agent.tilt_deg) * rng.choice(PITCH_CHOICES, num, p=PITCH_PROBS)
    r = settings.shift_m * np.sqrt(rng.uniform(size=num))
    phi = rng.uniform(-np.pi, np.pi, num)
    xy_b = xy_a + np.stack([r * np.cos(phi), r * np.sin(phi)], -1)
    for s, sc in enumerate(scenes):
        rows = np.flatnonzero(scene == s)
        boxes, _ = footprint_boxes(sc, agent.height)
        clear = rect_distance(xy_b[rows], boxes).min(-1, initial=np.inf) > agent.radius + agent.clearance
        xy_b[rows[~clear]] = xy_a[rows[~clear]]
    yaw_b = wrap_angle(yaw_a + np.radians(settings.turn_deg) * rng.uniform(-1, 1, num))
    f32 = lambda x: np.asarray(x, np.float32)  # noqa: E731
    return {"scene": scene.astype(np.int32), "xy_a": f32(xy_a), "yaw_a": f32(yaw_a), "xy_b": f32(xy_b),
            "yaw_b": f32(yaw_b), "pitch": f32(pitch)}


def sample_goal_views(scenes, num: int, rng: np.random.Generator, settings: PretrainSettings,
                      agent: AgentConfig = AgentConfig(), goal_pitches_deg=(0.0,)) -> dict[str, np.ndarray]:
    """`num` (agent view, goal view) samples for the 'localise' objective (host NumPy): scene
    (num,); the goal view's xy_g (num, 2) m, yaw_g (num,) rad and pitch_g (num,) rad (one of
    goal_pitches_deg, the store's; where an agent fits; shared by runs of views_per_goal rows); the
    agent view's xy (num, 2), yaw (num,) and pitch (num,) rad, within radius_m of xy_g where an
    agent fits (after 64 draws, the goal's own place); pointgoal (num, 3), the goal view's place
    in the agent's frame."""
    from envs.nav_env import pointgoal
    goals = -(-num // settings.views_per_goal)
    g_scene, g_xy = free_start_poses(scenes, goals, rng, agent)
    g_yaw = rng.uniform(-np.pi, np.pi, goals)
    g_pitch = np.radians(rng.choice(np.asarray(goal_pitches_deg, np.float64), goals))
    rows = np.arange(num) // settings.views_per_goal
    scene, xy_g, yaw_g, pitch_g = g_scene[rows], g_xy[rows], g_yaw[rows], g_pitch[rows]
    xy = xy_g.copy()
    for s, sc in enumerate(scenes):
        todo = np.flatnonzero(scene == s)
        boxes, _ = footprint_boxes(sc, agent.height)
        for _ in range(64):
            if len(todo) == 0:
                break
            r = settings.radius_m * rng.uniform(size=len(todo))
            phi = rng.uniform(-np.pi, np.pi, len(todo))
            cand = xy_g[todo] + np.stack([r * np.cos(phi), r * np.sin(phi)], -1)
            clear = rect_distance(cand, boxes).min(-1, initial=np.inf) > agent.radius + agent.clearance
            xy[todo[clear]] = cand[clear]
            todo = todo[~clear]
    yaw = rng.uniform(-np.pi, np.pi, num)
    pitch = np.radians(agent.tilt_deg) * rng.choice(PITCH_CHOICES, num, p=PITCH_PROBS)
    f32 = lambda x: np.asarray(x, np.float32)  # noqa: E731
    return {"scene": scene.astype(np.int32), "xy_g": f32(xy_g), "yaw_g": f32(yaw_g), "pitch_g": f32(pitch_g),
            "xy": f32(xy), "yaw": f32(yaw), "pitch": f32(pitch),
            "pointgoal": f32(pointgoal(f32(xy), f32(yaw), f32(xy_g)))}


@partial(jax.jit, static_argnames=("image_size", "hfov_deg", "camera_height"))
def _frames(packed, idx, xy, yaw, pitch, *, image_size, hfov_deg, camera_height):
    from envs import render
    pos = jnp.concatenate([xy, jnp.full(xy.shape[:1] + (1,), camera_height, xy.dtype)], -1)
    rgb, _ = render.render_batch(packed, idx, pos, yaw, pitch, height=image_size, width=image_size, hfov_deg=hfov_deg)
    return rgb.astype(jnp.float16)


def render_views(scenes, scene, xy, yaw, pitch, *, image_size: int, hfov_deg: float, camera_height: float,
                 batch: int = 512) -> np.ndarray:
    """RGB frames (N, H, W, 3) float16 in [0, 1] of N cameras (`envs.render`, the training
    camera): scene (N,), xy (N, 2) m, yaw, pitch (N,) rad, rendered in fixed batches (one compile
    per size)."""
    from envs.scene import stack_scenes
    packed = jax.tree.map(jnp.asarray, stack_scenes(scenes))
    n, chunks = len(scene), []
    for start in range(0, n, batch):
        sel = np.minimum(np.arange(start, start + batch), n - 1)
        chunks.append(np.asarray(_frames(packed, scene[sel], xy[sel], yaw[sel], pitch[sel], image_size=image_size,
                                         hfov_deg=hfov_deg, camera_height=camera_height))[: n - start])
    return np.concatenate(chunks)


def render_pairs(scenes, poses: dict, *, image_size: int, hfov_deg: float, camera_height: float,
                 batch: int = 512) -> tuple[np.ndarray, np.ndarray]:
    """`render_views` of views a and b of `sample_pairs` poses."""
    return tuple(render_views(scenes, poses["scene"], poses[f"xy_{v}"], poses[f"yaw_{v}"], poses["pitch"],
                              image_size=image_size, hfov_deg=hfov_deg, camera_height=camera_height, batch=batch)
                 for v in ("a", "b"))


def goal_embeddings(clip, frames: np.ndarray, batch: int = 512) -> np.ndarray:
    """z_G (N, D) float32: the frozen VLM's L2-normalised embeddings of goal-view frames (N, H, W, 3)."""
    from psljax.clip import encode_image
    enc = jax.jit(lambda x: l2_normalize(encode_image(clip, clip.params["image"], x)))
    return np.concatenate([np.asarray(enc(jnp.asarray(frames[i:i + batch], jnp.float32)))
                           for i in range(0, len(frames), batch)])


class LocaliserNet(nn.Module):
    """The agent's observation encoder FiLM-conditioned on z_G (scaled as the agent scales it), then
    a head: rgb (N, H, W, 3), z_g (N, D) unit -> p_hat (N, 3), the goal view's (rho, cos phi, sin phi).
    The head is the encoder's own (agent.encoder_goal_head > 0: it stays in the file and the agent
    reads p_hat) or else one of width `hidden` (dropped after pretraining)."""

    cfg: networks.NetworkConfig
    hidden: int

    @nn.compact
    def __call__(self, rgb, z_g):
        z = networks.observation_encoder(self.cfg, "encoder")(rgb, networks.embed_scale(self.cfg.embed_norm)(z_g))
        if self.cfg.encoder_goal_head:
            return z[:, -3:]
        return nn.Dense(3, name="head_out")(nn.relu(nn.Dense(self.hidden, name="head_hidden")(z)))


class PretrainNet(nn.Module):
    """The agent's observation encoder, then a projection head: rgb (N, H, W, 3) -> (N, proj_dim),
    unit norm."""

    cfg: networks.NetworkConfig
    proj_dim: int

    @nn.compact
    def __call__(self, rgb):
        z = networks.observation_encoder(self.cfg, "encoder")(rgb)
        h = nn.relu(nn.Dense(z.shape[-1], name="proj_hidden")(z))
        return l2_normalize(nn.Dense(self.proj_dim, name="proj_out")(h))


def info_nce(u: jax.Array, v: jax.Array, tau: float) -> jax.Array:
    """Symmetric InfoNCE (module docstring) of unit rows u, v (B, P): pair i is the positive of
    row i, the other B - 1 rows its negatives."""
    logits = u @ v.T / tau
    labels = jnp.arange(u.shape[0])
    ce = optax.softmax_cross_entropy_with_integer_labels
    return 0.5 * (jnp.mean(ce(logits, labels)) + jnp.mean(ce(logits.T, labels)))


def retrieval_accuracy(net: PretrainNet, params, rgb_a, rgb_b, batch: int) -> float:
    """Share of anchors a_i whose nearest b (cosine of the encoder outputs z_O, no head) among
    `batch` pairs is b_i: how well z_O tells places apart (chance 1 / batch)."""
    enc = jax.jit(lambda p, x: l2_normalize(networks.observation_encoder(net.cfg).apply(
        {"params": p["params"]["encoder"]}, x)))
    hits, total = 0, 0
    for start in range(0, len(rgb_a) - batch + 1, batch):
        za = enc(params, jnp.asarray(rgb_a[start:start + batch], jnp.float32))
        zb = enc(params, jnp.asarray(rgb_b[start:start + batch], jnp.float32))
        hits += int(jnp.sum(jnp.argmax(za @ zb.T, -1) == jnp.arange(batch)))
        total += batch
    return hits / max(total, 1)


def _fit(params, loss_fn, data: dict, settings: PretrainSettings, *, augment_cfg, augmented: tuple, desc: str,
         progress: bool) -> tuple[dict, list[float]]:
    """Adam from `params` on loss_fn(params, batch) over batches of `settings.batch` rows of `data`
    (arrays (N, ...)) drawn without replacement per epoch; the frames under `augmented` get RL's
    augmentation (augment_cfg: (jitter, pad), None for none). (params, the loss of every step)."""
    from tqdm import tqdm
    key = jax.random.fold_in(jax.random.key(settings.seed), 1)
    tx = optax.adam(settings.lr)
    opt = tx.init(params)

    @jax.jit
    def step(params, opt, batch, k):
        if augment_cfg is not None:
            jitter, pad = augment_cfg
            for name, kk in zip(augmented, jax.random.split(k, len(augmented))):
                x = batch[name]
                batch = {**batch, name: augment(jax.random.key_data(jax.random.split(kk, x.shape[0])), x, jitter, pad)}
        loss, g = jax.value_and_grad(loss_fn)(params, batch)
        upd, opt = tx.update(g, opt, params)
        return optax.apply_updates(params, upd), opt, loss

    rng = np.random.default_rng(settings.seed)
    n = len(next(iter(data.values())))
    order, pos, losses = np.array([], np.int64), 0, []
    bar = tqdm(range(settings.steps), desc=desc, unit="step", disable=not progress)
    for _ in bar:
        if pos + settings.batch > len(order):
            order, pos = rng.permutation(n), 0
        sel = order[pos:pos + settings.batch]
        pos += settings.batch
        key, k = jax.random.split(key)
        params, opt, loss = step(params, opt, {name: jnp.asarray(v[sel], jnp.float32) for name, v in data.items()}, k)
        losses.append(float(loss))
        if not math.isfinite(losses[-1]):
            raise FloatingPointError(f"{desc}: non-finite loss at step {len(losses) - 1}")
        bar.set_postfix(loss=f"{losses[-1]:.3f}")
    return params, losses


def pretrain(agent_cfg: networks.NetworkConfig, rgb_a, rgb_b, settings: PretrainSettings, *,
             augment_cfg=None, progress: bool = True) -> tuple[dict, list[float]]:
    """Train PretrainNet on the place pairs (N, H, W, 3) with InfoNCE: (its params, the loss of
    every step); augment_cfg: (jitter, pad) of RL's augmentation, None for none."""
    check_encodable(agent_cfg, "encoder pretraining")
    if agent_cfg.encoder_goal_head:
        raise ValueError("encoder pretraining: objective 'place' needs agent.encoder_goal_head = 0 (its head is "
                         "trained by objective 'localise')")
    net = PretrainNet(agent_cfg, settings.proj_dim)
    params = net.init(jax.random.key(settings.seed), jnp.asarray(rgb_a[:2], jnp.float32))
    return _fit(params, lambda p, b: info_nce(net.apply(p, b["a"]), net.apply(p, b["b"]), settings.tau),
                {"a": rgb_a, "b": rgb_b}, settings, augment_cfg=augment_cfg, augmented=("a", "b"),
                desc="encoder pretraining", progress=progress)


def pretrain_localiser(agent_cfg: networks.NetworkConfig, rgb, z_g, target, settings: PretrainSettings, *,
                       augment_cfg=None, progress: bool = True) -> tuple[dict, list[float]]:
    """Train LocaliserNet on agent frames rgb (N, H, W, 3), goal embeddings z_g (N, D) and the goal
    views' places target (N, 3) with `ppo.pointgoal_loss` (module docstring): (its params, the loss
    of every step)."""
    from psljax.ppo import pointgoal_loss
    check_localisable(agent_cfg, "encoder pretraining")
    net = LocaliserNet(agent_cfg, settings.proj_dim)
    params = net.init(jax.random.key(settings.seed), jnp.asarray(rgb[:2], jnp.float32), jnp.asarray(z_g[:2]))
    return _fit(params, lambda p, b: pointgoal_loss(net.apply(p, b["rgb"], b["z_g"]), b["target"]),
                {"rgb": rgb, "z_g": z_g, "target": target}, settings, augment_cfg=augment_cfg, augmented=("rgb",),
                desc="localiser pretraining", progress=progress)


def localisation_errors(agent_cfg: networks.NetworkConfig, params, rgb, z_g, target, constant,
                        batch: int = 512) -> dict:
    """On held-out samples: MSE of LocaliserNet's p_hat and of the constant guess `constant` (3,),
    and the AUC with which -rho_hat tells samples within 1 m from the rest (0.5: no cue)."""
    inner = params["params"]
    net = LocaliserNet(agent_cfg, inner["head_hidden"]["kernel"].shape[-1] if "head_hidden" in inner else 0)
    apply = jax.jit(net.apply)
    pred = np.concatenate([np.asarray(apply(params, jnp.asarray(rgb[i:i + batch], jnp.float32),
                                            jnp.asarray(z_g[i:i + batch]))) for i in range(0, len(rgb), batch)])
    return {"mse": float(((pred - target) ** 2).sum(-1).mean()),
            "mse_constant": float(((constant - target) ** 2).sum(-1).mean()),
            "auc_near": results.auc(-pred[:, 0], target[:, 0] < 1.0)}


def check_encodable(agent_cfg: networks.NetworkConfig, where: str) -> None:
    """ValueError naming `where` unless the agent has an observation encoder that reads rgb alone
    (kinds psl and zson, goal_fusion other than 'early', whose stem reads 6 channels)."""
    if agent_cfg.kind not in networks.OBSERVATION_ENCODER_KINDS or agent_cfg.goal_fusion == "early":
        raise ValueError(f"{where}: agent kind {agent_cfg.kind!r} with goal_fusion {agent_cfg.goal_fusion!r} "
                         "has no rgb-only observation encoder")


def check_localisable(agent_cfg: networks.NetworkConfig, where: str) -> None:
    """ValueError naming `where` unless the 'localise' objective fits the agent: an rgb-only
    encoder (`check_encodable`) that is conditioned on z_G (agent.encoder_film)."""
    check_encodable(agent_cfg, where)
    if not agent_cfg.encoder_film:
        raise ValueError(f"{where}: objective 'localise' needs agent.encoder_film = True (the encoder must read "
                         "the goal embedding)")


def encoder_meta(agent_cfg: networks.NetworkConfig) -> dict:
    """The architecture fields a file's weights fit (with encoder_film, also the scale of its
    conditioning, agent.embed_norm)."""
    fields = ENCODER_FIELDS + (("embed_norm",) if agent_cfg.encoder_film else ())
    return {f: getattr(agent_cfg, f) for f in fields}


def save_encoder(path: str, params, meta: dict) -> None:
    """Write the encoder's params (no head) and meta (`goal_store.save_checked_npz`)."""
    from psljax.goal_store import save_checked_npz
    flat = traverse_util.flatten_dict(jax.device_get(params["params"]["encoder"]), sep="/")
    save_checked_npz(path, {k: np.asarray(v) for k, v in flat.items()}, {**meta, "names": sorted(flat)})


def check_encoder_file(path: str, agent_cfg: networks.NetworkConfig, what: str = "encoder_init") -> dict:
    """The meta of a `save_encoder` file after checking (cheap: no arrays are read) that it is
    whole and fits an agent of architecture agent_cfg; ValueError naming the file and the first
    architecture field that differs."""
    check_encodable(agent_cfg, f"{what} = {path!r}")
    try:
        with np.load(path, allow_pickle=False) as f:
            meta = json.loads(str(f["__meta__"]))
    except FileNotFoundError:
        raise ValueError(f"{what} file {path} does not exist") from None
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, KeyError) as e:
        raise ValueError(f"{what} file {path} is not an encoder_pretrain file: {e}") from None
    defaults = networks.NetworkConfig()
    for f, want in encoder_meta(agent_cfg).items():
        got = meta.get(f, getattr(defaults, f))  # a file older than the field was made with its default
        if got != want:
            raise ValueError(f"{what} = {path!r} was pretrained for agent.{f} = {got!r}, "
                             f"but this agent has {want!r}")
    return meta


def load_encoder(path: str, agent_cfg: networks.NetworkConfig, what: str = "encoder_init") -> dict:
    """The nested encoder params of a `save_encoder` file (checksum verified) for an agent of
    architecture agent_cfg (`check_encoder_file`)."""
    from psljax.goal_store import load_checked_npz
    meta = check_encoder_file(path, agent_cfg, what)
    arrays, _ = load_checked_npz(path, meta["names"], what)
    return traverse_util.unflatten_dict(arrays, sep="/")


def with_encoder(params, encoder: dict, path: str):
    """params (a NavAgent's {'params': ...}) with its 'encoder' subtree replaced by `encoder`,
    each leaf placed like the one it replaces; ValueError naming the first leaf whose name or
    shape differs."""
    old = traverse_util.flatten_dict(params["params"]["encoder"], sep="/")
    new = traverse_util.flatten_dict(encoder, sep="/")
    if sorted(old) != sorted(new):
        missing = sorted(set(old) ^ set(new))
        raise ValueError(f"encoder_init = {path!r}: its parameters do not match the agent's encoder (first "
                         f"differing name: encoder/{missing[0]})")
    for k in old:
        if old[k].shape != new[k].shape:
            raise ValueError(f"encoder_init = {path!r}: encoder/{k} has shape {new[k].shape}, the agent's "
                             f"{old[k].shape}")
    placed = {k: jax.device_put(jnp.asarray(new[k], old[k].dtype), getattr(old[k], "sharding", None)) for k in old}
    inner = dict(params["params"])
    inner["encoder"] = traverse_util.unflatten_dict(placed, sep="/")
    return {**params, "params": inner}


@cli
def _main(argv=None) -> None:
    """`python -m psljax.encoder_pretrain --config=FILE --houses SPLIT:N --out FILE`: pretrain the
    recipe's observation encoder on renders of those houses and write it for --config.encoder_init."""
    import argparse
    import os
    import sys

    from envs.files import check_writable
    from psljax import experiment, recipes
    from psljax.config_check import parse_houses

    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(prog="python -m psljax.encoder_pretrain", description=_main.__doc__.split("\n")[0])
    p.add_argument("--houses", default="train:256", help="training houses, split:count (keep val out)")
    p.add_argument("--val-houses", default="val:16", help="held-out houses for the retrieval or localisation figures")
    p.add_argument("--out", required=True)
    p.add_argument("--no-progress", action="store_true")
    for f in dataclasses.fields(PretrainSettings):
        p.add_argument(f"--{f.name.replace('_', '-')}", type=type(f.default), default=f.default)
    args, config, _, _ = recipes.parse_with_config(p, argv)
    settings = PretrainSettings(**{f.name: getattr(args, f.name) for f in dataclasses.fields(PretrainSettings)})
    agent_cfg = networks.agent_config(config.agent)
    seeds, val_seeds = parse_houses(args.houses), parse_houses(args.val_houses)
    if set(seeds) & set(val_seeds):
        raise ValueError(f"--houses {args.houses!r} and --val-houses {args.val_houses!r} share houses")
    check_writable(os.path.dirname(os.path.abspath(args.out)))
    cam, agent = experiment.camera_config(config), AgentConfig()
    size = int(config.env.image_size)
    aug = (float(config.augment.jitter), int(config.augment.pad)) if config.augment.enabled else None

    scenes_of = lambda houses: [experiment.make_house(config, s) for s in houses]  # noqa: E731
    meta = {**encoder_meta(agent_cfg), "image_size": size, "hfov_deg": cam.hfov_deg, "houses": args.houses,
            "val_houses": args.val_houses, "settings": dataclasses.asdict(settings), "recipe": config.name}
    t0 = time.time()
    if settings.objective == "place":
        def data(house_list, num, seed):
            scenes = scenes_of(house_list)
            poses = sample_pairs(scenes, num, np.random.default_rng(seed), settings, agent)
            return render_pairs(scenes, poses, image_size=size, hfov_deg=cam.hfov_deg,
                                camera_height=agent.camera_height)

        rgb_a, rgb_b = data(seeds, settings.pairs, settings.seed)
        val_a, val_b = data(val_seeds, 4 * settings.batch, settings.seed + 1)
        print(f"rendered {2 * settings.pairs} training and {8 * settings.batch} val frames at {size} px "
              f"in {time.time() - t0:.1f}s")
        net = PretrainNet(agent_cfg, settings.proj_dim)
        before = retrieval_accuracy(net, net.init(jax.random.key(settings.seed), jnp.asarray(val_a[:2], jnp.float32)),
                                    val_a, val_b, settings.batch)
        t0 = time.time()
        params, losses = pretrain(agent_cfg, rgb_a, rgb_b, settings, augment_cfg=aug, progress=not args.no_progress)
        after = retrieval_accuracy(net, params, val_a, val_b, settings.batch)
        meta.update(val_retrieval_random_init=before, val_retrieval=after)
        result = (f"place retrieval on {args.val_houses} (top-1 of {settings.batch}): {before:.3f} at random init "
                  f"-> {after:.3f}")
    else:
        check_localisable(agent_cfg, f"--config {config.name}")
        clip, goal_size, v = experiment.load_vlm(config), int(config.store.image_size), settings.views_per_goal

        def data(house_list, num, seed):
            scenes = scenes_of(house_list)
            q = sample_goal_views(scenes, num, np.random.default_rng(seed), settings, agent,
                                  tuple(config.store.pitches_deg))
            rgb = render_views(scenes, q["scene"], q["xy"], q["yaw"], q["pitch"], image_size=size,
                               hfov_deg=cam.hfov_deg, camera_height=agent.camera_height)
            first = np.arange(0, num, v)  # one row per goal view
            goal = render_views(scenes, q["scene"][first], q["xy_g"][first], q["yaw_g"][first], q["pitch_g"][first],
                                image_size=goal_size, hfov_deg=GOAL_VIEW_HFOV_DEG, camera_height=agent.camera_height)
            return rgb, goal_embeddings(clip, goal)[np.arange(num) // v], q["pointgoal"]

        train_d = data(seeds, settings.pairs, settings.seed)
        val_d = data(val_seeds, 32 * settings.batch, settings.seed + 1)
        print(f"rendered {settings.pairs} training and {32 * settings.batch} val samples ({size} px frames, "
              f"{goal_size} px goal views) in {time.time() - t0:.1f}s")
        constant = np.median(train_d[2], 0)
        net = LocaliserNet(agent_cfg, settings.proj_dim)
        init = net.init(jax.random.key(settings.seed), jnp.asarray(val_d[0][:2], jnp.float32),
                        jnp.asarray(val_d[1][:2]))
        before = localisation_errors(agent_cfg, init, *val_d, constant)
        t0 = time.time()
        params, losses = pretrain_localiser(agent_cfg, *train_d, settings, augment_cfg=aug,
                                            progress=not args.no_progress)
        after = localisation_errors(agent_cfg, params, *val_d, constant)
        meta.update(val_localisation_random_init=before, val_localisation=after, clip=clip.model_id)
        result = (f"goal localisation on {args.val_houses}: MSE {before['mse']:.3f} at random init -> "
                  f"{after['mse']:.3f} "
                  f"(constant guess {after['mse_constant']:.3f}); AUC within 1 m {after['auc_near']:.3f}")
    t_train = time.time() - t0
    k = max(1, len(losses) // 20)
    meta.update(loss_first=float(np.mean(losses[:k])), loss_last=float(np.mean(losses[-k:])),
                train_seconds=round(t_train, 1))
    save_encoder(args.out, params, meta)
    print(f"{args.out}: loss {meta['loss_first']:.3f} -> {meta['loss_last']:.3f} in {t_train:.0f}s; {result}")


if __name__ == "__main__":
    _main()
