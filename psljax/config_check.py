"""Every config value checked against its range in one place, before anything expensive runs.

`validate(config)` raises ValueError naming the key the user typed (`env.image_size = 0: must be
an integer >= 1`), for a recipe, a command-line override or a run's config.json alike; train.py
and `psljax.experiment.build` call it before houses, goal-view stores or compiles. Unknown and
missing keys are errors too, so a misspelt recipe field is not silently ignored.
"""
from __future__ import annotations

import functools
import json
import math
import os
import sys
from typing import Any, Callable, NamedTuple

from ml_collections import ConfigDict

from envs.physics import NUM_ACTIONS
from envs.rewards import ANGLE_REWARDS, REWARD_TYPES
from envs.scene import house_seeds

TRUNCATIONS = ("bootstrap", "terminal")  # ppo.truncation: a time-limit step bootstraps from V(s_t), or ends
LR_DECAYS = ("constant", "linear")  # ppo.lr_decay: the schedules of ppo.learning_rate


class Rule(NamedTuple):
    """want: what a valid value is, in words; ok(value) -> bool."""

    want: str
    ok: Callable[[Any], bool]


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def integer(lo: int, hi: int | None = None) -> Rule:
    want = f"an integer >= {lo}" if hi is None else f"an integer in [{lo}, {hi}]"
    return Rule(want, lambda v: _is_int(v) and v >= lo and (hi is None or v <= hi))


def number(lo: float = -math.inf, hi: float = math.inf, *, lo_open: bool = False, hi_open: bool = False) -> Rule:
    """A finite number in the interval from lo to hi (open ends where asked)."""
    if hi == math.inf:
        want = f"a finite number {'>' if lo_open else '>='} {lo:g}"
    else:
        want = f"a finite number in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
    return Rule(want, lambda v: _is_number(v) and (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi))


def one_of(*choices) -> Rule:
    return Rule(f"one of {choices}", lambda v: v in choices)


def sequence(item: Rule, min_len: int = 0) -> Rule:
    return Rule(f"a list of {'at least one ' if min_len else ''}{item.want.removeprefix('a ')}",
                lambda v: isinstance(v, (list, tuple)) and len(v) >= min_len and all(item.ok(x) for x in v))


BOOL = Rule("true or false", lambda v: isinstance(v, bool))
TEXT = Rule("a string", lambda v: isinstance(v, str))
NAME = Rule("a non-empty string without '/' (it names the run folder)",
            lambda v: isinstance(v, str) and v.strip() != "" and "/" not in v and v not in (".", ".."))
POSITIVE = integer(1)

# Every key of a recipe (configs/base.py) and the values it may take.
SCHEMA: dict[str, Rule] = {
    "name": NAME, "seed": integer(0), "total_steps": POSITIVE, "distributed": BOOL,
    "encoder_init": TEXT,  # its file: encoder_pretrain.load_encoder
    "encoder_frozen": BOOL,
    "init_from": TEXT,  # a run folder: check_init_from
    **{f"agent.{k}": POSITIVE for k in ("encoder_width", "encoder_groups", "encoder_size", "embed_dim", "spm_out",
                                        "action_embed", "core_hidden", "core_layers", "num_actions")},
    "agent.spm_hidden": sequence(POSITIVE), "agent.kind": TEXT, "agent.encoder": TEXT, "agent.core": TEXT,
    "agent.dtype": TEXT, "agent.encoder_pool": TEXT, "agent.spm_product": BOOL,
    "agent.encoder_film": BOOL, "agent.goal_cosine": BOOL, "agent.encoder_goal_head": integer(0),
    "agent.pointgoal_near": BOOL,
    "agent.pointgoal": TEXT, "agent.embed_norm": TEXT, "agent.goal_fusion": TEXT,  # their values: networks.NetworkConfig
    "clip.name": Rule("a non-empty string", lambda v: isinstance(v, str) and v != ""),
    "clip.pretrained": Rule("a string or None", lambda v: v is None or isinstance(v, str)),
    "clip.seed": integer(0), "clip.dtype": one_of("float32", "bfloat16", "float16"),
    "env.houses": TEXT,  # its value: parse_houses
    "env.num_rooms": Rule("0 (drawn per house) or an integer in [2, 8]", lambda v: _is_int(v) and (v == 0 or 2 <= v <= 8)),
    "env.num_goals": POSITIVE, "env.goal_seed": integer(0), "env.reward_type": one_of(*REWARD_TYPES),
    "env.angle_reward": one_of(*ANGLE_REWARDS), "env.failed_stop_reward": number(hi=0),
    "env.success_distance": number(0, lo_open=True),
    "env.max_steps": POSITIVE, "env.image_size": POSITIVE, "env.hfov_deg": number(0, 180, lo_open=True, hi_open=True),
    "env.min_geodesic": number(0), "env.max_geodesic": number(0, lo_open=True), "env.goal_rgb": BOOL,
    "env.goal_store": TEXT, "env.curriculum_houses": integer(0), "env.curriculum_goals": integer(0),
    "env.curriculum_max_geodesic": number(0),
    "env.curriculum_steps": integer(0),
    "store.gvs": BOOL, "store.pitches_deg": sequence(number(-90, 90), min_len=1), "store.num_yaws": POSITIVE,
    "store.num_keep": POSITIVE, "store.image_size": integer(8), "store.zson_views": BOOL,
    "store.temperature": Rule("0 (the CLIP's logit scale) or a finite number > 0", lambda v: _is_number(v) and v >= 0),
    **{f"ppo.{k}": POSITIVE for k in ("num_envs", "rollout_len", "epochs", "num_minibatches", "updates_per_chunk")},
    "ppo.gamma": number(0, 1, lo_open=True), "ppo.gae_lambda": number(0, 1), "ppo.clip_eps": number(0, lo_open=True),
    "ppo.clip_value_loss": BOOL, "ppo.entropy_coef": number(0), "ppo.value_coef": number(0),
    "ppo.lr": number(0, lo_open=True), "ppo.lr_decay": one_of(*LR_DECAYS), "ppo.lr_decay_from": integer(0),
    "ppo.adam_eps": number(0, lo_open=True), "ppo.weight_decay": number(0),
    "ppo.max_grad_norm": number(0, lo_open=True), "ppo.normalize_advantages": BOOL, "ppo.aux_coef": number(0),
    "ppo.bc_coef": number(0),
    "ppo.truncation": one_of(*TRUNCATIONS),
    "augment.enabled": BOOL, "augment.jitter": number(0, 1), "augment.pad": integer(0),
    "support_bank.enabled": BOOL, "support_bank.threshold": number(-1, 1), "support_bank.capacity": POSITIVE,
    "log.checkpoint_every": POSITIVE, "log.keep_checkpoints": POSITIVE, "log.tensorboard": BOOL,
}


def flat_items(config, prefix: str = "") -> dict:
    """{'section.key': value} of a nested ConfigDict (or dict)."""
    out = {}
    for k, v in config.items():
        out.update(flat_items(v, f"{prefix}{k}.") if isinstance(v, (ConfigDict, dict)) else {f"{prefix}{k}": v})
    return out


def parse_houses(spec: str) -> list[int]:
    """'split:count' or 'split:offset:count' (env.houses) -> house seeds, at least one."""
    parts = str(spec).split(":")
    if len(parts) in (2, 3) and all(p.isdigit() for p in parts[1:]) and int(parts[-1]) > 0:
        try:
            return house_seeds(parts[0], int(parts[-1]), int(parts[1]) if len(parts) == 3 else 0)
        except ValueError as err:
            raise ValueError(f"env.houses = {spec!r}: {err}") from None
    raise ValueError(f"env.houses = {spec!r}: expected 'split:count' or 'split:offset:count' with count >= 1, "
                     f"e.g. 'train:4'")


def validate(config, *, resumed: bool = False) -> None:
    """Raise ValueError naming the first config key whose value is missing, unknown or out of
    range (SCHEMA), or that contradicts another key. Cheap: builds nothing. resumed: the run
    continues from its checkpoint, so its encoder_init file (read at a run's start only) is not
    checked."""
    from psljax.networks import OBSERVATION_ENCODER_KINDS, agent_config
    from psljax.goal_store import zson_views_on_grid  # StoreSettings' own rule, checked before anything is built

    values = flat_items(config)
    unknown = sorted(set(values) - set(SCHEMA))
    if unknown:
        raise ValueError(f"unknown config key {unknown[0]!r}" + (f" (and {len(unknown) - 1} more)" if unknown[1:] else ""))
    for key, rule in SCHEMA.items():
        if key not in values:
            raise ValueError(f"config has no key {key!r} (every recipe starts from configs/base.py)")
        if not rule.ok(values[key]):
            raise ValueError(f"{key} = {values[key]!r}: must be {rule.want}")
    env, store = config.env, config.store
    if env.max_geodesic <= env.min_geodesic:
        raise ValueError(f"env.max_geodesic = {env.max_geodesic!r}: must be > env.min_geodesic = {env.min_geodesic!r}")
    views = store.num_yaws * len(store.pitches_deg)
    if store.gvs and store.num_keep > views:
        raise ValueError(f"store.num_keep = {store.num_keep}: must be <= store.num_yaws x len(store.pitches_deg) "
                         f"= {views} (the candidate views per goal)")
    if store.zson_views and not (store.gvs and zson_views_on_grid(store.num_yaws, store.pitches_deg)):
        raise ValueError(f"store.zson_views = True: needs store.gvs = True (it is {store.gvs}), 0.0 in "
                         f"store.pitches_deg = {tuple(store.pitches_deg)} and store.num_yaws = {store.num_yaws} "
                         f"a multiple of 4 (ZSON's 4 pitch-0 views must be candidates)")
    num_houses = len(parse_houses(env.houses))
    if env.curriculum_houses and not (env.curriculum_houses < num_houses and env.curriculum_steps > 0):
        raise ValueError(f"env.curriculum_houses = {env.curriculum_houses}: must be below the {num_houses} houses of "
                         f"env.houses = {env.houses!r}, with env.curriculum_steps > 0 (it is "
                         f"{env.curriculum_steps}); 0 turns the curriculum off")
    if env.curriculum_goals and not (env.curriculum_goals < env.num_goals and env.curriculum_steps > 0):
        raise ValueError(f"env.curriculum_goals = {env.curriculum_goals}: must be below env.num_goals = "
                         f"{env.num_goals}, with env.curriculum_steps > 0 (it is {env.curriculum_steps}); "
                         f"0 opens every goal")
    if env.curriculum_max_geodesic and not (env.min_geodesic < env.curriculum_max_geodesic < env.max_geodesic
                                            and env.curriculum_steps > 0):
        raise ValueError(f"env.curriculum_max_geodesic = {env.curriculum_max_geodesic}: must lie between "
                         f"env.min_geodesic = {env.min_geodesic} and env.max_geodesic = {env.max_geodesic} m, with "
                         f"env.curriculum_steps > 0 (it is {env.curriculum_steps}); 0 turns it off")
    if config.ppo.lr_decay_from and config.ppo.lr_decay != "linear":
        raise ValueError(f"ppo.lr_decay_from = {config.ppo.lr_decay_from}: a linear decay's start, so it needs "
                         f"ppo.lr_decay = 'linear' (it is {config.ppo.lr_decay!r}); 0 turns it off")
    agent = agent_config(config.agent)
    if config.encoder_init and not (resumed or config.init_from):  # its meta only: the architecture it fits
        from psljax.encoder_pretrain import check_encoder_file
        check_encoder_file(config.encoder_init, agent)
    if config.init_from and not resumed:
        check_init_from(config)
    if agent.encoder_goal_head and not (config.encoder_init or config.init_from or resumed):
        raise ValueError(f"agent.encoder_goal_head = {agent.encoder_goal_head}: the head's guess means something only "
                         "once trained; start from a file of `python -m psljax.encoder_pretrain --objective localise` "
                         "(encoder_init) or a run that has one (init_from)")
    if config.encoder_frozen and agent.kind not in OBSERVATION_ENCODER_KINDS:
        raise ValueError(f"encoder_frozen = True: agent.kind = {agent.kind!r} has no learnable observation "
                         f"encoder to freeze (kinds {OBSERVATION_ENCODER_KINDS} have one)")
    if "goal_rgb" in agent.inputs and not env.goal_rgb:
        raise ValueError(f"env.goal_rgb = False: this agent (kind {agent.kind!r}, goal_fusion {agent.goal_fusion!r}) "
                         "reads the goal image; set --config.env.goal_rgb=true")


INIT_BINDING_KEYS = ("agent", "clip", "env.image_size")  # what the policy's params depend on


def check_init_from(config) -> None:
    """Reads init_from's latest checkpoint meta only: ValueError naming init_from when the folder
    has no checkpoint, or when its architecture or CLIP differs from the config's
    (INIT_BINDING_KEYS)."""
    from psljax import checkpoint
    where = f"init_from = {config.init_from!r}"
    try:
        step, saved = checkpoint.read_meta(config.init_from)
    except FileNotFoundError as err:
        raise ValueError(f"{where}: {err}") from None
    wanted = config.to_dict()
    diffs = checkpoint.config_mismatch(saved, wanted, INIT_BINDING_KEYS)
    if diffs:
        raise ValueError(f"{where} (update {step}) holds another policy than this config's: " + "; ".join(diffs))


# Keys added to the recipes after runs were made, each with the value that reproduces what runs
# made before it did. A run's config.json (or checkpoint meta) that lacks one reads as having it.
ADDED_KEYS = {"agent.goal_fusion": "late", "encoder_init": "", "encoder_frozen": False, "init_from": "", "ppo.bc_coef": 0.0,
              "ppo.lr_decay": "constant", "env.failed_stop_reward": 0.0, "env.curriculum_houses": 0, "env.curriculum_steps": 0,
              "env.curriculum_goals": 0, "ppo.lr_decay_from": 0, "env.curriculum_max_geodesic": 0.0,
              "env.success_distance": 1.0, "store.zson_views": False,
              "agent.num_actions": NUM_ACTIONS}


def with_added_keys(data: dict) -> tuple[dict, list[str]]:
    """(a copy of the nested config dict `data` with each absent ADDED_KEYS entry set, the dotted
    keys set)."""
    data = json.loads(json.dumps(data))
    added = []
    for dotted, value in ADDED_KEYS.items():
        *parents, leaf = dotted.split(".")
        node = data
        for part in parents:
            node = node.get(part) if isinstance(node, dict) else None
        if isinstance(node, dict) and leaf not in node:
            node[leaf] = value
            added.append(dotted)
    return data, added


def load_run_config(run_dir: str) -> ConfigDict:
    """The ConfigDict of `<run_dir>/config.json`, keys added since the run was made filled in with
    their old behaviour (ADDED_KEYS; a note names them); one-line errors for a folder that is not
    a run and for a config.json that is not JSON."""
    path = os.path.join(run_dir, "config.json")
    try:
        with open(path) as f:
            data = json.load(f)
    except FileNotFoundError:
        raise FileNotFoundError(f"{run_dir}: no config.json (not a run folder made by train.py)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path} is not JSON ({err}); restore it from a copy, or from the config saved "
                         f"with each checkpoint (checkpoints/<step>/meta)") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object of config sections, got a {type(data).__name__}")
    data, added = with_added_keys(data)
    if added:
        _note_added_keys(path, tuple(added))
    return ConfigDict(data)


@functools.lru_cache(maxsize=None)
def _note_added_keys(path: str, added: tuple[str, ...]) -> None:
    """The note on a run's older config, printed once a process per file (eval.py reads it often)."""
    print(f"{path} predates the config keys {', '.join(added)}: read as "
          + ", ".join(f"{k} = {ADDED_KEYS[k]!r}" for k in added), file=sys.stderr)
