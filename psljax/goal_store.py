"""The goal-view store: entropy-minimised goal view selection (paper Sec. 4.3, Eq. 1).

At every goal point of a house's goal pool the camera turns a full circle of `num_yaws` views
(30 deg apart from a random base yaw) at pitch 0 and, with perspective relaxation, extra circles at
other pitches (default -30 and +30 deg). Every view is embedded with the CLIP image tower and
scored against the text embeddings q_c of the goal categories:

    p_c = softmax_c(tau * cos(v, q_c)),    H(v) = -(1 / log C) sum_c p_c log p_c             (Eq. 1)

and the `num_keep` (10) lowest-entropy views are kept with their yaw, pitch and entropy. Without
goal view selection (GVS) the store keeps ZSON's 4 views (yaw offsets 0, 90, 180, 270 deg, pitch 0).

Arrays (S houses, G goals, V kept views, D): embeddings (S, G, V, D) float16 L2-normalised;
yaw, pitch, entropy (S, G, V) float32 (radians; entropy in [0, 1]); goal_xy (S, G, 2) float32 m.
`GoalViewStore.goal_views()` gives NavEnv's `GoalViews` table.

Files (.npz) carry the CLIP model id, the render and selection settings, the house seeds and a
SHA-256 of everything; loading checks all of them. CLI:
    python -m psljax.goal_store build --houses train:32 --clip RN50 --pretrained openai --out store.npz
    python -m psljax.goal_store report --clip RN50 --pretrained openai store.npz zson_store.npz
`build` writes one shard per house under `<out>.shards/` and merges them at the end, so an
interrupted build resumes without redoing finished houses.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import zipfile
from typing import Callable, Sequence

import chex
import jax
import jax.numpy as jnp
import numpy as np

from envs.cli import cli
from envs.config import GOAL_VIEW_HFOV_DEG, AgentConfig
from envs.physics import wrap_angle
from envs.scene import GOAL_CATEGORIES
from psljax import categorical
from psljax.clip import encode_image, l2_normalize
from psljax.text_queries import clip_text_encoder, object_text_query

NUM_YAWS = 12                         # 30 deg apart
PRR_PITCHES_DEG = (0.0, -30.0, 30.0)  # pitch 0 plus the perspective-relaxation circles
NUM_KEEP = 10                         # views kept per goal (paper: 10, episodes sample among them)
ZSON_YAW_OFFSETS_DEG = (0.0, 90.0, 180.0, 270.0)
CATEGORY_TEMPLATE = "a photo of a {object}."  # text of the entropy queries q_c
PILOT_EXTRA_CLASSES = ("wall", "room")        # Fig. II's two classes of ambiguous views
_FORMAT_VERSION = 1


def view_entropy(view_emb: jax.Array, text_emb: jax.Array, temperature: float = 100.0) -> jax.Array:
    """Paper Eq. 1: normalised entropy of the category distribution of each view.

    view_emb (..., D) image embeddings (any norm); text_emb (C, D) category text embeddings (any
    norm), C >= 2; temperature tau, CLIP's logit scale exp(log_scale) (100 for OpenAI CLIP).
    p_c = softmax_c(tau cos(v, q_c)); returns H = -(1 / log C) sum_c p_c log p_c, (...) in [0, 1]:
    1 for a uniform distribution, 0 for a one-hot one.
    """
    chex.assert_rank(text_emb, 2, custom_message="view_entropy: text_emb must be (C >= 2, D)")
    chex.assert_axis_dimension_gteq(text_emb, 0, 2, custom_message="view_entropy: text_emb must be (C >= 2, D)")
    d = text_emb.shape[1]
    chex.assert_shape(view_emb, (..., d), custom_message=f"view_entropy: view_emb must be (..., {d}) "
                      "with D the text embeddings' dim")
    check_temperature(temperature, "view_entropy")
    v = l2_normalize(view_emb)
    q = l2_normalize(text_emb)
    return categorical.entropy(categorical.log_probs(temperature * (v @ q.T))) / math.log(text_emb.shape[0])


def check_temperature(temperature, where: str) -> None:
    """ValueError unless a concrete temperature (tau of Eq. 1 and Eq. 3) is finite and > 0; a traced
    one (inside jit) is left to the caller's own check."""
    if not isinstance(temperature, jax.core.Tracer) and not (np.isfinite(temperature) and temperature > 0):
        raise ValueError(f"{where}: temperature = {temperature!r}: must be a finite number > 0 (the CLIP's "
                         f"logit scale, 100 for OpenAI CLIP)")


def clip_temperature(clip) -> float:
    """tau of Eq. 1 for a CLIPBundle: its logit scale exp(log_scale) (100 for OpenAI CLIP)."""
    return float(np.exp(np.asarray(clip.params["logit_scale"])))


def select_views(entropy: jax.Array, k: int) -> jax.Array:
    """Indices (..., k) of the k lowest-entropy views of entropy (..., V), lowest first
    (ties: lower index first)."""
    if not 0 < k <= entropy.shape[-1]:
        raise ValueError(f"select_views: k = {k} must be in [1, {entropy.shape[-1]}] views")
    return jax.lax.top_k(-entropy, k)[1]


def zson_views_on_grid(num_yaws: int, pitches_deg: Sequence[float]) -> bool:
    """Whether ZSON's 4 pitch-0 views are candidates of a `view_grid`: pitch 0 is one of its circles
    and each ZSON yaw offset a whole number of its 360/num_yaws deg steps (num_yaws a multiple of 4)."""
    steps = [o * num_yaws / 360.0 for o in ZSON_YAW_OFFSETS_DEG]
    return 0.0 in [float(p) for p in pitches_deg] and all(abs(x - round(x)) < 1e-9 for x in steps)


def view_grid(num_yaws: int = NUM_YAWS, pitches_deg: Sequence[float] = PRR_PITCHES_DEG) -> tuple[np.ndarray, np.ndarray]:
    """Yaw offsets and pitches (V = len(pitches) * num_yaws,) in radians: for each pitch, a full
    circle of yaws 360/num_yaws deg apart starting at offset 0."""
    if num_yaws < 1 or not pitches_deg:
        raise ValueError(f"view_grid needs num_yaws >= 1 and at least one pitch, got {num_yaws}, {pitches_deg}")
    yaw = np.tile(np.arange(num_yaws) * (2 * np.pi / num_yaws), len(pitches_deg))
    pitch = np.repeat(np.radians(np.asarray(pitches_deg, np.float64)), num_yaws)
    return yaw.astype(np.float32), pitch.astype(np.float32)


# ----------------------------------------------------------------------------------------------
# Settings and the store.


@dataclasses.dataclass(frozen=True)
class StoreSettings:
    """How a store was made; a store is only valid for the same CLIP model and settings.

    clip_id: CLIPBundle.model_id; image_size: square render size (px) fed to CLIP's preprocess;
    hfov_deg: goal camera HFOV (ZSON: 90); camera_height (m); num_yaws, pitches_deg: the rendered
    circles (PRR: several pitches); num_keep: views kept per goal; gvs: entropy selection on, else
    ZSON's 4 views; categories, template: the entropy queries q_c; temperature: tau of Eq. 1;
    goal_seed: the `seed` of `envs.goal_pools.build_episode_space` whose goal pools the store covers;
    zson_views: with GVS, also keep ZSON's 4 pitch-0 views after the num_keep selected ones (a goal-view
    mix, a departure: habitat's val goals are such views); needs pitch 0 among the circles and
    num_yaws a multiple of 4, so that the 4 views are candidates.
    """

    clip_id: str
    temperature: float
    image_size: int = 64
    hfov_deg: float = GOAL_VIEW_HFOV_DEG
    camera_height: float = AgentConfig().camera_height
    num_yaws: int = NUM_YAWS
    pitches_deg: tuple[float, ...] = PRR_PITCHES_DEG
    num_keep: int = NUM_KEEP
    gvs: bool = True
    categories: tuple[str, ...] = GOAL_CATEGORIES
    template: str = CATEGORY_TEMPLATE
    goal_seed: int = 0
    zson_views: bool = False

    def __post_init__(self):
        object.__setattr__(self, "pitches_deg", tuple(float(p) for p in self.pitches_deg))
        object.__setattr__(self, "categories", tuple(self.categories))
        if self.image_size < 8 or self.num_yaws < 1 or self.temperature <= 0:
            raise ValueError(f"store settings: image_size {self.image_size} (>= 8), num_yaws {self.num_yaws} "
                             f"(>= 1) and temperature {self.temperature} (> 0) are out of range")
        if len(self.categories) < 2:
            raise ValueError(f"store settings: need at least 2 categories, got {self.categories}")
        if self.gvs and not 0 < self.num_keep <= self.num_yaws * len(self.pitches_deg):
            raise ValueError(f"store settings: num_keep {self.num_keep} must be in [1, "
                             f"{self.num_yaws * len(self.pitches_deg)}] rendered views")
        if self.zson_views and not (self.gvs and zson_views_on_grid(self.num_yaws, self.pitches_deg)):
            raise ValueError(f"store settings: zson_views needs gvs on (it is {self.gvs}), pitch 0 among "
                             f"pitches_deg {self.pitches_deg} and num_yaws {self.num_yaws} a multiple of 4")

    def zson_view_indices(self) -> np.ndarray:
        """Indices (4,) of ZSON's 4 pitch-0 views among `candidate_views()` of a GVS store."""
        step = 360.0 / self.num_yaws
        return np.array([self.pitches_deg.index(0.0) * self.num_yaws + round(o / step) for o in ZSON_YAW_OFFSETS_DEG])

    def candidate_views(self) -> tuple[np.ndarray, np.ndarray]:
        """(yaw offsets, pitches) (V_all,) radians of the views rendered at each goal."""
        if self.gvs:
            return view_grid(self.num_yaws, self.pitches_deg)
        return np.radians(np.asarray(ZSON_YAW_OFFSETS_DEG, np.float32)), np.zeros(4, np.float32)

    @property
    def views_kept(self) -> int:
        zson = len(ZSON_YAW_OFFSETS_DEG)
        return self.num_keep + zson * self.zson_views if self.gvs else zson

    def to_json(self) -> str:
        """The settings as JSON; zson_views only when on, so stores made before it keep their names."""
        fields = dataclasses.asdict(self)
        if not self.zson_views:
            del fields["zson_views"]
        return json.dumps(fields, sort_keys=True)

    def mismatch(self, other: "StoreSettings") -> list[str]:
        """Names and values of the fields that differ from `other`."""
        a, b = dataclasses.asdict(self), dataclasses.asdict(other)
        return [f"{k}: {a[k]!r} (file) vs {b[k]!r} (wanted)" for k in a if a[k] != b[k]]


@dataclasses.dataclass(frozen=True)
class GoalViewStore:
    """Kept goal views of S houses (module docstring for shapes); NumPy arrays."""

    embeddings: np.ndarray
    yaw: np.ndarray
    pitch: np.ndarray
    entropy: np.ndarray
    goal_xy: np.ndarray
    house_seeds: np.ndarray
    settings: StoreSettings

    def goal_views(self, space=None):
        """NavEnv's goal-view table (`envs.nav_env.GoalViews`; all views valid). Given the
        `envs.goal_pools.EpisodeSpace` NavEnv will use, first checks that it holds the same houses
        (seeds, in order) and goal points (ValueError naming the house otherwise)."""
        from envs.nav_env import GoalViews
        if space is not None:
            seeds, xy = np.asarray(space.seed), np.asarray(space.goal_xy, np.float32)
            if seeds.tolist() != self.house_seeds.tolist():
                raise ValueError(f"goal-view store houses {self.house_seeds.tolist()} != episode space houses "
                                 f"{seeds.tolist()}")
            for s, seed in enumerate(seeds):
                if xy[s].shape != self.goal_xy[s].shape or not np.allclose(xy[s], self.goal_xy[s], atol=1e-4):
                    raise ValueError(f"goal-view store house {seed}: goal points differ from the episode space's "
                                     f"(other num_goals or goal_seed?)")
        return GoalViews(embedding=self.embeddings, yaw=self.yaw, pitch=self.pitch,
                         valid=np.ones(self.yaw.shape, bool))


_STORE_ARRAYS = ("embeddings", "yaw", "pitch", "entropy", "goal_xy", "house_seeds")


def check_store(store: GoalViewStore, where: str = "goal-view store") -> None:
    """Shapes, dtypes and finiteness; raises ValueError naming the array."""
    s, g, v, d = np.shape(store.embeddings) if np.ndim(store.embeddings) == 4 else (None,) * 4
    if s is None:
        raise ValueError(f"{where}: embeddings must be (S, G, V, D), got shape {np.shape(store.embeddings)}")
    for name in ("yaw", "pitch", "entropy"):
        if np.shape(getattr(store, name)) != (s, g, v):
            raise ValueError(f"{where}: {name} has shape {np.shape(getattr(store, name))}, expected {(s, g, v)}")
    if np.shape(store.goal_xy) != (s, g, 2) or np.shape(store.house_seeds) != (s,):
        raise ValueError(f"{where}: goal_xy {np.shape(store.goal_xy)} / house_seeds {np.shape(store.house_seeds)} "
                         f"do not match {s} houses of {g} goals")
    if v != store.settings.views_kept:
        raise ValueError(f"{where}: {v} views per goal but settings keep {store.settings.views_kept}")
    for name in ("embeddings", "yaw", "pitch", "entropy", "goal_xy"):
        if not np.all(np.isfinite(np.asarray(getattr(store, name), np.float32))):
            raise ValueError(f"{where}: {name} holds non-finite values")


# ----------------------------------------------------------------------------------------------
# Checked .npz files (also used by the support bank).


def _digest(arrays: dict[str, np.ndarray], meta: str) -> str:
    h = hashlib.sha256(meta.encode())
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"|{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def save_checked_npz(path: str, arrays: dict[str, np.ndarray], meta: dict) -> None:
    """Write arrays plus a JSON `meta` and the SHA-256 of both, atomically (temp file + rename)."""
    meta_json = json.dumps({**meta, "format_version": _FORMAT_VERSION}, sort_keys=True)
    tmp = f"{path}.tmp-{os.getpid()}.npz"
    np.savez(tmp, **arrays, __meta__=np.str_(meta_json), __sha256__=np.str_(_digest(arrays, meta_json)))
    os.replace(tmp, path)


def load_checked_npz(path: str, names: Sequence[str], what: str) -> tuple[dict[str, np.ndarray], dict]:
    """Read `names` and the meta of a `save_checked_npz` file; ValueError naming `what` and the
    file when it is missing, truncated, lacks an array, or its checksum does not match."""
    if not os.path.exists(path):
        raise ValueError(f"{what} file {path} does not exist")
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in names}
            meta_json, sha = str(f["__meta__"]), str(f["__sha256__"])
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, KeyError) as e:
        raise ValueError(f"{what} file {path} is unreadable or incomplete: {e}") from None
    if _digest(arrays, meta_json) != sha:
        raise ValueError(f"{what} file {path} is corrupt: its SHA-256 does not match its contents")
    meta = json.loads(meta_json)
    if meta.get("format_version") != _FORMAT_VERSION:
        raise ValueError(f"{what} file {path} has format version {meta.get('format_version')}, "
                         f"expected {_FORMAT_VERSION}")
    return arrays, meta


def save_goal_store(store: GoalViewStore, path: str) -> None:
    """Write `store` (after `check_store`) to `path` (.npz)."""
    check_store(store)
    arrays = {k: np.asarray(getattr(store, k)) for k in _STORE_ARRAYS}
    arrays["embeddings"] = arrays["embeddings"].astype(np.float16)
    save_checked_npz(path, arrays, {"settings": dataclasses.asdict(store.settings)})


def load_goal_store(path: str, clip_id: str | None = None, settings: StoreSettings | None = None) -> GoalViewStore:
    """Read a store; ValueError if the file is bad (see `load_checked_npz`), if it was made with a
    CLIP model other than `clip_id`, or with settings other than `settings` (names each field)."""
    arrays, meta = load_checked_npz(path, _STORE_ARRAYS, "goal-view store")
    try:
        found = StoreSettings(**meta["settings"])
    except (TypeError, KeyError) as e:
        raise ValueError(f"goal-view store {path}: its settings do not fit StoreSettings: {e}") from None
    if clip_id is not None and found.clip_id != clip_id:
        raise ValueError(f"goal-view store {path} was made with CLIP model {found.clip_id!r}, "
                         f"but {clip_id!r} is in use")
    if settings is not None and found.mismatch(settings):
        raise ValueError(f"goal-view store {path} was made with other settings: " + "; ".join(found.mismatch(settings)))
    store = GoalViewStore(**arrays, settings=found)
    check_store(store, f"goal-view store {path}")
    return store


def stack_stores(stores: Sequence[GoalViewStore]) -> GoalViewStore:
    """Concatenate stores of the same settings along the house axis."""
    if not stores:
        raise ValueError("stack_stores: no stores given")
    for i, st in enumerate(stores[1:], 1):
        if st.settings != stores[0].settings:
            raise ValueError(f"stack_stores: store {i} has other settings: " + "; ".join(st.settings.mismatch(stores[0].settings)))
        if st.embeddings.shape[1:] != stores[0].embeddings.shape[1:]:
            raise ValueError(f"stack_stores: store {i} has (G, V, D) {st.embeddings.shape[1:]}, "
                             f"store 0 {stores[0].embeddings.shape[1:]}")
    return GoalViewStore(**{k: np.concatenate([getattr(st, k) for st in stores]) for k in _STORE_ARRAYS},
                         settings=stores[0].settings)


# ----------------------------------------------------------------------------------------------
# Building: render every candidate view, embed it, keep the lowest-entropy ones.


def keep_goal_views(view_emb, yaw, pitch, text_emb, settings: StoreSettings) -> dict[str, np.ndarray]:
    """Selection at G goals from their candidate views.

    view_emb (G, V_all, D), yaw/pitch (G, V_all) radians, text_emb (C, D). With GVS the
    `num_keep` lowest-entropy views (Eq. 1), lowest first, then with zson_views ZSON's 4 pitch-0
    views; without GVS, every candidate (ZSON's 4).
    Returns embeddings (G, V, D) float16 L2-normalised, yaw, pitch, entropy (G, V) float32.
    """
    view_emb = l2_normalize(view_emb)
    entropy = view_entropy(view_emb, jnp.asarray(text_emb), settings.temperature)
    every = lambda ix: jnp.broadcast_to(jnp.asarray(ix), entropy.shape[:-1] + (len(ix),))  # noqa: E731
    if not settings.gvs:
        idx = every(jnp.arange(entropy.shape[-1]))
    else:
        idx = select_views(entropy, settings.num_keep)
        if settings.zson_views:
            idx = jnp.concatenate([idx, every(settings.zson_view_indices())], axis=-1)
    take = lambda a: np.asarray(jnp.take_along_axis(jnp.asarray(a), idx, axis=1))  # noqa: E731
    return dict(embeddings=np.asarray(jnp.take_along_axis(view_emb, idx[..., None], axis=1), np.float16),
                yaw=take(yaw).astype(np.float32), pitch=take(pitch).astype(np.float32),
                entropy=take(entropy).astype(np.float32))


def make_view_embedder(clip, settings: StoreSettings) -> Callable:
    """fn(packed (1, ...) stacked scene, position (B, 3), yaw (B,), pitch (B,)) -> (B, D) float32
    CLIP image embeddings of the views rendered at the store's size and HFOV (`envs.render`)."""
    from envs import render

    if clip.model_id != settings.clip_id:
        raise ValueError(f"store settings name CLIP model {settings.clip_id!r}, but {clip.model_id!r} was given")
    encode = jax.jit(encode_image, static_argnums=0)  # the bundle hashes by identity: one compile per model

    def embed(packed, position, yaw, pitch):
        rgb, _ = render.render_batch(packed, jnp.zeros(yaw.shape, jnp.int32), position, yaw, pitch,
                                     height=settings.image_size, width=settings.image_size,
                                     hfov_deg=settings.hfov_deg)
        return encode(clip, clip.params["image"], rgb)
    return embed


def base_yaws(house_seed: int, num_goals: int) -> np.ndarray:
    """The random base yaw (G,) radians of each goal's circle, fixed by the house seed."""
    return np.random.default_rng([0x605E, int(house_seed)]).uniform(-np.pi, np.pi, num_goals).astype(np.float32)


PRIMITIVE_BUCKET = 64  # houses are padded to a multiple of this many primitives for rendering


def pack_house(scene):
    """One house stacked for `envs.render` (S = 1) on device, padded to a multiple of
    PRIMITIVE_BUCKET primitives: few shapes, few compiles."""
    from envs.scene import stack_scenes
    budget = -(-len(scene.primitives) // PRIMITIVE_BUCKET) * PRIMITIVE_BUCKET
    return jax.tree.map(jnp.asarray, stack_scenes([scene], budget))


def build_house_store(scene, goal_xy, embed: Callable, text_emb, settings: StoreSettings,
                      batch_size: int = 64) -> GoalViewStore:
    """The store of one house (S = 1): every candidate view at every goal of goal_xy (G, 2) m,
    embedded by `embed` (`make_view_embedder`) in fixed batches, then `keep_goal_views`."""
    goal_xy = np.asarray(goal_xy, np.float32).reshape(-1, 2)
    g = len(goal_xy)
    offsets, pitches = settings.candidate_views()
    yaw = wrap_angle(base_yaws(scene.seed, g)[:, None] + offsets[None, :]).astype(np.float32)
    pitch = np.broadcast_to(pitches, yaw.shape).astype(np.float32)
    position = np.concatenate([np.repeat(goal_xy[:, None], len(offsets), 1),
                               np.full(yaw.shape + (1,), settings.camera_height, np.float32)], -1)
    flat_pos, flat_yaw, flat_pitch = position.reshape(-1, 3), yaw.reshape(-1), pitch.reshape(-1)
    n = len(flat_yaw)
    packed = pack_house(scene)
    chunks = []
    for start in range(0, n, batch_size):
        sel = np.minimum(np.arange(start, start + batch_size), n - 1)  # pad the last batch: one compile
        chunks.append(np.asarray(embed(packed, flat_pos[sel], flat_yaw[sel], flat_pitch[sel]))[: n - start])
    view_emb = np.concatenate(chunks).reshape(g, len(offsets), -1)
    kept = keep_goal_views(view_emb, yaw, pitch, text_emb, settings)
    store = GoalViewStore(**{k: v[None] for k, v in kept.items()}, goal_xy=goal_xy[None],
                          house_seeds=np.array([scene.seed], np.int64), settings=settings)
    check_store(store, f"goal-view store of house {scene.seed}")
    return store


def house_goal_points(scene, num_goals: int, goal_seed: int = 0) -> np.ndarray:
    """Goal pool (G, 2) m of one house, exactly as `envs.goal_pools.build_episode_space(...,
    seed=goal_seed)` draws it for NavEnv."""
    from envs.goal_pools import build_episode_space
    return np.asarray(build_episode_space([scene], num_goals, seed=goal_seed).goal_xy[0], np.float32)


def build_store(house_seeds: Sequence[int], clip, settings: StoreSettings, out: str, *, num_goals: int,
                batch_size: int = 64, make_scene: Callable | None = None, text_emb=None,
                progress: bool = True, goal_xy=None) -> list[int]:
    """Build (or finish building) the store of `house_seeds` and write it to `out`.

    Each house is written as a shard `<out>.shards/house-<seed>.npz` as soon as it is done; a
    shard that already holds the same settings and goal count is kept, so a rerun after an
    interruption builds only the missing houses. A shard with other settings is an error (names
    the fields); an unreadable one is rebuilt. make_scene(seed) -> Scene, default
    `envs.scene.generate_house`; text_emb (C, D) default the CLIP text embeddings of
    settings.template over settings.categories; goal_xy (S, G, 2) m the houses' goal pools in
    house_seeds order, as the caller's episode space holds them (default: `house_goal_points` of
    each house, computed here). Returns the seeds built by this call.
    """
    from tqdm import tqdm

    if make_scene is None:
        from envs.scene import generate_house as make_scene
    if text_emb is None:
        text_emb = object_text_query(clip_text_encoder(clip), settings.categories, settings.template)
    embed = make_view_embedder(clip, settings)
    shard_dir = out + ".shards"
    os.makedirs(shard_dir, exist_ok=True)
    shard = lambda seed: os.path.join(shard_dir, f"house-{int(seed)}.npz")  # noqa: E731
    built = []
    for i, seed in enumerate(tqdm(list(house_seeds), desc="goal-view store", unit="house", disable=not progress)):
        if _usable_shard(shard(seed), settings, num_goals):
            continue
        scene = make_scene(int(seed))
        points = house_goal_points(scene, num_goals, settings.goal_seed) if goal_xy is None else goal_xy[i]
        save_goal_store(build_house_store(scene, points, embed, text_emb, settings, batch_size), shard(seed))
        built.append(int(seed))
    save_goal_store(stack_stores([load_goal_store(shard(s), settings=settings) for s in house_seeds]), out)
    return built


def _usable_shard(path: str, settings: StoreSettings, num_goals: int) -> bool:
    if not os.path.exists(path):
        return False
    try:
        store = load_goal_store(path)
    except ValueError:
        return False  # unreadable or corrupt (e.g. a disk error): rebuild it
    if store.settings.mismatch(settings):
        raise ValueError(f"shard {path} was built with other settings: " + "; ".join(store.settings.mismatch(settings))
                         + ". Delete the shard folder or use another --out.")
    if store.goal_xy.shape[1] != num_goals:
        raise ValueError(f"shard {path} has {store.goal_xy.shape[1]} goals, not {num_goals}. "
                         "Delete the shard folder or use another --out.")
    return True


# ----------------------------------------------------------------------------------------------
# The pilot statistic of the paper's Fig. II.


def pilot_shares(view_emb, class_emb) -> np.ndarray:
    """Zero-shot CLIP classification of views: the share (K,) of view_emb (..., D) whose highest
    cosine among class_emb (K, D) is each class (Fig. II: the 6 categories plus "wall", "room")."""
    view_emb = np.asarray(view_emb, np.float32).reshape(-1, np.shape(view_emb)[-1])
    cls = np.asarray(l2_normalize(view_emb) @ l2_normalize(class_emb).T).argmax(axis=1)
    return np.bincount(cls, minlength=np.shape(class_emb)[0]) / max(len(cls), 1)


def pilot_shares_by_pitch(view_emb, pitch, class_emb) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fig. II by camera pitch: view_emb (..., D) and pitch (...) radians of the same views, class_emb
    (K, D) -> (the distinct pitches (P,) in degrees, the share (P,) of the views at each, and the
    class shares (P, K) among the views at each, as `pilot_shares`)."""
    deg = np.round(np.degrees(np.asarray(pitch, np.float64)), 3).reshape(-1)
    view_emb = np.asarray(view_emb, np.float32).reshape(-1, np.shape(view_emb)[-1])
    if len(deg) != len(view_emb):
        raise ValueError(f"pilot_shares_by_pitch: {len(view_emb)} views but {len(deg)} pitches")
    levels = np.unique(deg)
    return (levels, np.array([np.mean(deg == p) for p in levels]),
            np.stack([pilot_shares(view_emb[deg == p], class_emb) for p in levels]))


def pilot_classes(stores: Sequence[GoalViewStore], clip) -> tuple[tuple[str, ...], np.ndarray]:
    """Fig. II's classes, the stores' categories plus "wall", "room", and their text embeddings
    (K, D) by `clip`'s text tower through the stores' prompt template."""
    for store in stores:
        if store.settings.clip_id != clip.model_id:
            raise ValueError(f"a store was made with CLIP model {store.settings.clip_id!r}, "
                             f"but {clip.model_id!r} is loaded")
    classes = tuple(stores[0].settings.categories) + PILOT_EXTRA_CLASSES
    return classes, object_text_query(clip_text_encoder(clip), classes, stores[0].settings.template)


def pilot_shares_of_stores(stores: Sequence[GoalViewStore], clip) -> tuple[tuple[str, ...], list[np.ndarray]]:
    """Fig. II: (classes, `pilot_classes`; per store the share (K,) of its goal views given to each
    class by zero-shot classification with `clip`'s text tower)."""
    classes, class_emb = pilot_classes(stores, clip)
    return classes, [pilot_shares(store.embeddings, class_emb) for store in stores]


def pilot_report(stores: Sequence[GoalViewStore], clip) -> str:
    """Fig. II table: per class, the share of each store's goal views (e.g. with and without GVS)."""
    classes, cols = pilot_shares_of_stores(stores, clip)
    label = lambda st: ("GVS" if st.settings.gvs else "no GVS") + f" ({st.embeddings[..., 0].size} views)"  # noqa: E731
    lines = [f"{'class':<12}" + "".join(f"{label(st):>22}" for st in stores)]
    for k, c in enumerate(classes):
        lines.append(f"{c:<12}" + "".join(f"{100 * col[k]:>21.1f}%" for col in cols))
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# Command line.


def _load_clip_arg(args):
    import psljax.vlm  # noqa: F401  (registers the offline VLM 'psljax/world-small'; psljax.clip has 'tiny-vit')
    from psljax.clip import load_clip
    return load_clip(args.clip, args.pretrained, seed=args.clip_seed)  # '' is the model's own weights


@cli
def _main(argv=None) -> None:
    import argparse

    from envs.scene import generate_house, house_seeds

    p = argparse.ArgumentParser(prog="python -m psljax.goal_store", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    for name in ("build", "report"):
        q = sub.add_parser(name)
        q.add_argument("--clip", default="psljax/world-small",
                       help="open_clip model name (RN50, ...) or an offline one (psljax/world-small, tiny-vit)")
        q.add_argument("--pretrained", default="", help="tag or checkpoint file (openai, ...); '' for the model's "
                       "default (random weights for open_clip models)")
        q.add_argument("--clip-seed", type=int, default=0, help="seed of random weights")
    b = sub.choices["build"]
    b.add_argument("--houses", required=True, help="split:count or split:offset:count, e.g. train:32")
    b.add_argument("--num-rooms", type=int, default=0, help="rooms per house (config env.num_rooms); 0: drawn")
    b.add_argument("--out", required=True, help="store .npz; shards go to <out>.shards/")
    b.add_argument("--num-goals", type=int, default=32, help="goal pool per house (config env.num_goals)")
    b.add_argument("--goal-seed", type=int, default=0, help="config env.goal_seed")
    b.add_argument("--image-size", type=int, default=224)
    b.add_argument("--num-yaws", type=int, default=NUM_YAWS)
    b.add_argument("--pitches", default=",".join(f"{x:g}" for x in PRR_PITCHES_DEG),
                   help="pitch circles (deg); '0' without perspective relaxation")
    b.add_argument("--num-keep", type=int, default=NUM_KEEP)
    b.add_argument("--no-gvs", action="store_true", help="keep ZSON's 4 views instead of the lowest-entropy ones")
    b.add_argument("--zson-views", action="store_true", help="keep ZSON's 4 pitch-0 views beside the lowest-entropy ones")
    b.add_argument("--template", default=CATEGORY_TEMPLATE)
    b.add_argument("--temperature", type=float, default=0.0, help="tau of Eq. 1; 0: the CLIP's logit scale")
    b.add_argument("--batch-size", type=int, default=64)
    r = sub.choices["report"]
    r.add_argument("stores", nargs="+", help="store files, e.g. one built with GVS and one with --no-gvs")
    args = p.parse_args(argv)

    clip = _load_clip_arg(args)
    if args.command == "report":
        print(pilot_report([load_goal_store(path, clip_id=clip.model_id) for path in args.stores], clip))
        return
    split, *numbers = args.houses.split(":")
    if len(numbers) not in (1, 2) or not all(x.isdigit() for x in numbers):
        p.error(f"--houses {args.houses!r}: expected split:count or split:offset:count, e.g. train:32")
    settings = StoreSettings(
        clip_id=clip.model_id, temperature=args.temperature or clip_temperature(clip), image_size=args.image_size,
        num_yaws=args.num_yaws, pitches_deg=tuple(float(x) for x in args.pitches.split(",")),
        num_keep=args.num_keep, gvs=not args.no_gvs, template=args.template, goal_seed=args.goal_seed,
        zson_views=args.zson_views)
    seeds = house_seeds(split, int(numbers[-1]), int(numbers[0]) if len(numbers) == 2 else 0)
    rooms = {"num_rooms": args.num_rooms} if args.num_rooms > 0 else {}
    built = build_store(seeds, clip, settings, args.out, num_goals=args.num_goals, batch_size=args.batch_size,
                        make_scene=lambda seed: generate_house(seed, **rooms))
    print(f"{args.out}: {len(seeds)} houses ({len(built)} built now, {len(seeds) - len(built)} from shards), "
          f"{settings.views_kept} views per goal")


if __name__ == "__main__":
    _main()
