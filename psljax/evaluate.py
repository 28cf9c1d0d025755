"""Batch evaluation on episode datasets (paper Sec. 5): the episodes run in B parallel slots of one
jitted program, a `lax.scan` over steps of vmapped environments; a slot whose episode ends starts
the next episode of the dataset in the same step (habitat's vectorised evaluation, where each
environment goes on to the next episode), so no slot idles while episodes are left.

Evaluation steps training's environment, `envs.nav_env.NavEnv`, over the dataset's episodes
(`DatasetEpisodes`): each episode starts from its dataset start pose and goal (no random reset)
and ends at STOP or after `max_steps` actions; its trajectory then repeats its last pose, with
STOP as its later actions, and `FreezeDone` keeps a slot that has no episode left as it is. The agent acts through
`psljax.policy`, as in training (without augmentation). Metrics follow habitat
(`envs.metrics`): success = STOP with geodesic distance to the nearest goal point below the task's
success distance (ImageNav 1.0 m to the goal position, ObjectNav / InstanceNav 0.1 m to a
viewpoint), spl, soft_spl, distance_to_goal (m, at the end), num_steps.

Goals come from `psljax.goals`: image goals rendered at the episode's goal camera, text goals
through the goal mode (`GOAL_MODES`: 'sei', 'text', 'nearest').

Randomness: episode e of seed s draws its step-t action with key fold_in(fold_in(key(s), e), t),
with t the episode's own step count, so its actions do not depend on the slot or the number of
slots it ran in.

    run = load_policy(run_dir)                    # psljax.policy
    result = evaluate(run.policy, run.params, dataset, settings, seed=0)
    result.metrics["success"]   # (E,) per episode
"""
from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import tqdm

from envs import episodes as episodes_lib
from envs import nav_env, render
from envs.config import AgentConfig, CameraConfig, TaskConfig
from envs.physics import MOVE_FORWARD, NUM_ACTIONS, STOP
from envs.scene import Scene
from psljax import goals
from psljax import policy as policy_lib
from psljax import support_bank as sb
from psljax.policy import Policy, RunPolicy
from psljax.tasks import GOAL_MODES, TASK_NOTES, TASKS, check_task, success_distance  # noqa: F401  (eval.py's names)

METRICS = ("success", "spl", "soft_spl", "distance_to_goal", "num_steps", "collisions")
PERCENT = ("success", "spl", "soft_spl")  # reported in percent, as in the paper


def check_options(*, seeds: int = 1, num_envs: int | None = None, max_steps: int | None = None,
                  videos: int = 0) -> None:
    """ValueError naming the eval.py flag whose value is out of range (before any file is touched)."""
    for flag, value, lo in (("--seeds", seeds, 1), ("--num-envs", num_envs, 1), ("--max-steps", max_steps, 1),
                            ("--videos", videos, 0)):
        if value is not None and not (isinstance(value, int) and value >= lo):
            raise ValueError(f"{flag} {value}: must be an integer >= {lo}")


def dataset_kind(eps: list[dict]) -> str:
    """'imagenav', 'objectnav' or 'instancenav' from the fields of loaded episodes."""
    first = eps[0]
    return "instancenav" if "goal_object_id" in first else "objectnav" if "object_category" in first else "imagenav"


# ----------------------------------------------------------------------------------------------
# The evaluation world and the batched rollout.


@flax.struct.dataclass
class EvalDataset:
    """E episodes over S houses: houses (`envs.nav_env.Houses`, stacked for the renderer and
    physics) and source (`envs.nav_env.DatasetEpisodes`: starts, goal embeddings (E, D), goal
    images (E, H, W, 3) uint8 or None (only agents that read the goal image need them), distance
    fields to every goal point, success radii)."""

    houses: nav_env.Houses
    source: nav_env.DatasetEpisodes

    @property
    def num_episodes(self) -> int:
        return self.source.num_episodes


class EvalSettings(NamedTuple):
    """Static settings of a rollout: max_steps actions per episode, the agent's camera and body."""

    max_steps: int
    camera: CameraConfig = CameraConfig()
    agent: AgentConfig = AgentConfig()


def build_dataset(scenes: list[Scene], ev: episodes_lib.EvalEpisodes, goal, success_distance: float,
                  goal_rgb=None, agent: AgentConfig = AgentConfig()) -> EvalDataset:
    """Stack the houses (`envs.nav_env.build_houses`) beside the episodes, their goal embeddings
    (E, D), optional goal images and the success radius (m) of every episode."""
    goal = jnp.asarray(goal, jnp.float32)
    if goal.ndim != 2 or goal.shape[0] != ev.house.shape[0]:
        raise ValueError(f"goal embeddings have shape {goal.shape}: expected ({ev.house.shape[0]}, D)")
    # Distance fields padded to a power of two (>= 8): datasets of one house set share a program.
    f = ev.goal_field.shape[0]
    padded = jnp.zeros((max(8, 1 << (f - 1).bit_length()),) + ev.goal_field.shape[1:], ev.goal_field.dtype)
    ev = ev.replace(goal_field=padded.at[:f].set(ev.goal_field))
    source = nav_env.DatasetEpisodes(ev, goal, None if goal_rgb is None else jnp.asarray(goal_rgb),
                                     jnp.full(goal.shape[:1], success_distance, jnp.float32))
    return jax.tree.map(jnp.asarray, EvalDataset(nav_env.build_houses(scenes, agent=agent), source))


def eval_env(dataset: EvalDataset, settings: EvalSettings) -> nav_env.FreezeDone:
    """The environment evaluation steps: NavEnv over the dataset's episodes with the settings'
    time limit, camera and body (goal images when the dataset has them), under FreezeDone."""
    return nav_env.FreezeDone(nav_env.NavEnv(
        dataset.houses, dataset.source, task=TaskConfig(max_steps=settings.max_steps), agent=settings.agent,
        camera=settings.camera, goal_rgb=dataset.source.goal_rgb is not None))


@flax.struct.dataclass
class Rollout:
    """B running episodes: env (the NavEnv State, (B,)); carry (the policy's); key (B,) per-episode keys."""

    env: nav_env.State
    carry: Any
    key: Any


@flax.struct.dataclass
class Queue:
    """The episodes of B slots: episode (B,) int32, the one each slot runs (E once none is left for
    it); next () int32, the first episode no slot has taken; results {metric: (E + 1,) float32}, each
    episode's metrics once it ended (row E takes the writes of slots that run none)."""

    episode: Any
    next: Any
    results: dict


def _episode_keys(seed_key, index):
    """The keys fold_in(seed_key, index) of episodes `index` (B,)."""
    return jax.vmap(lambda i: jax.random.fold_in(seed_key, i))(index)


@jax.jit
def _start(env, index, seed_key) -> tuple:
    """Episodes `index` (B,) at their dataset starts, and their keys fold_in(seed_key, index)."""
    keys = _episode_keys(seed_key, index)
    return env.reset_batch(keys, env.source.episode(index)), keys


@functools.lru_cache(maxsize=16)
def _compiled(policy: Policy, chunk: int, deterministic: bool):
    """jit of `chunk` steps of B slots (params and the environment are arguments, so one program
    serves every checkpoint of a run and every task's dataset of the same shapes). A slot whose
    episode ends writes its metrics to the queue's results and starts the next episode of the
    queue in the same step (one render for the step); with none left it stays frozen, playing STOP.
    Records per step (chunk, B): the pose after the action, the action, the slot's episode, that
    episode's step count after it, and whether the slot ran one."""

    def run(params, env, s: Rollout, q: Queue, seed_key):
        sink = q.results["success"].shape[0] - 1   # E

        def body(carry, _):
            s, q = carry
            keys = jax.vmap(jax.random.fold_in)(s.key, s.env.info["steps"])   # step t of each episode
            action, policy_carry, _ = policy.act(params, s.env.obs, s.carry, keys, deterministic)
            running = s.env.done == 0
            action = jnp.where(running, action, STOP)
            stepped = env.advance_batch(s.env, action)
            ended = running & (stepped.done > 0)
            rows = jnp.where(ended, q.episode, sink)
            results = {m: r.at[rows].set(stepped.metrics[m]) for m, r in q.results.items()}
            new = q.next + jnp.cumsum(ended) - 1          # the queue's next episodes, in slot order
            take = ended & (new < sink)
            new = jnp.where(take, new, jnp.minimum(q.episode, sink - 1))
            new_keys = _episode_keys(seed_key, new)
            fresh = env.start_batch(new_keys, env.source.episode(new))
            states = env.observe_batch(nav_env.tree_where(take, fresh, stepped))
            policy_carry = nav_env.tree_where(take, policy.init_carry(action.shape[0]), policy_carry)
            episode = jnp.where(take, new, jnp.where(ended, sink, q.episode))
            record = {"xy": stepped.agent_xy, "yaw": stepped.agent_yaw, "pitch": stepped.camera_pitch,
                      "action": action, "episode": q.episode, "steps": stepped.info["steps"], "running": running,
                      "ended": ended}
            return (Rollout(states, policy_carry, new_keys),
                    Queue(episode, q.next + take.sum(), results)), record

        return jax.lax.scan(body, (s, q), None, length=chunk)

    return jax.jit(run)


class EvalResult(NamedTuple):
    """metrics {name: (E,) float}; trajectory {xy (T+1, E, 2), yaw, pitch (T+1, E), action (T, E)}
    with T the longest episode's actions (frames after an episode's end repeat its final pose,
    and its actions there are STOP)."""

    metrics: dict
    trajectory: dict


def check_dataset(policy_inputs, data: EvalDataset, settings: EvalSettings) -> None:
    """ValueError before compiling when an agent's inputs do not fit the dataset."""
    if "goal_rgb" in policy_inputs and data.source.goal_rgb is None:
        raise ValueError("this agent reads the goal image (goal_rgb): the dataset has no goal images "
                         "(text-goal tasks cannot serve a layout_only agent)")
    if settings.max_steps < 1:
        raise ValueError(f"max_steps = {settings.max_steps}: must be >= 1")


CPU_SLOTS = 64


def default_num_envs(num_episodes: int) -> int:
    """Slots `evaluate` runs when none is given: every episode at once on an accelerator; on the
    CPU, whose step costs grow with the batch, CPU_SLOTS, refilled as episodes end."""
    return num_episodes if jax.default_backend() != "cpu" else min(num_episodes, CPU_SLOTS)


def evaluate(policy_fn: Policy, params, dataset: EvalDataset, settings: EvalSettings, *, seed: int = 0,
             num_envs: int | None = None, chunk_steps: int = 16, deterministic: bool = False,
             progress: bool = True, on_batch: Callable | None = None, desc: str = "eval") -> EvalResult:
    """Run every episode of `dataset` with `policy_fn` (module docstring); returns an EvalResult.

    Episodes run in `num_envs` slots (default `default_num_envs`): slot i starts episode i, and
    each slot whose episode ends takes the next episode not yet started, in the same step, until
    none is left. `chunk_steps` steps per jitted call (a tqdm bar counts ended episodes); the
    calls stop once every episode ended. Results do not depend on num_envs (each episode's keys
    are its own). deterministic: greedy actions. on_batch(indices (K,), metrics {name: (K,)}) is
    called after each call with the episodes that ended in it (e.g. to append them to a file).
    """
    e = dataset.num_episodes
    b = min(num_envs or default_num_envs(e), e)
    if b < 1:
        raise ValueError(f"num_envs = {num_envs}: must be >= 1")
    chunk = max(1, min(chunk_steps, settings.max_steps))
    run = _compiled(policy_fn, chunk, deterministic)
    env = eval_env(dataset, settings)
    seed_key = jax.random.key(seed)
    first = jnp.arange(b, dtype=jnp.int32)
    states, keys = _start(env, first, seed_key)
    s = Rollout(states, policy_fn.init_carry(b), keys)
    q = Queue(first, jnp.int32(b), {m: jnp.zeros(e + 1, jnp.float32) for m in METRICS})
    records, done = [], 0
    bar = tqdm.tqdm(total=e, desc=desc, unit="episode", disable=not progress, dynamic_ncols=True, leave=False)
    for _ in range(-(-e // b) * -(-settings.max_steps // chunk)):   # each slot's episodes end within max_steps
        (s, q), record = run(params, env, s, q, seed_key)
        record = {k: np.asarray(v) for k, v in record.items()}
        records.append(record)
        ended = record["episode"][record["ended"]]
        if on_batch is not None and len(ended):
            results = {m: np.asarray(r)[ended] for m, r in q.results.items()}
            on_batch(ended, results)
        done += len(ended)
        bar.update(len(ended))
        if done == e:
            break
    bar.close()
    if done != e:
        raise RuntimeError(f"evaluate: {e - done} of {e} episodes did not end within their max_steps")
    metrics = {m: np.asarray(r)[:e] for m, r in q.results.items()}
    return EvalResult(metrics, _trajectories(records, dataset.source.episodes, metrics["num_steps"]))


def _trajectories(records: list[dict], episodes: episodes_lib.EvalEpisodes, num_steps) -> dict:
    """Per-episode trajectories {xy (T+1, E, 2), yaw, pitch (T+1, E), action (T, E)} from the slots'
    records (`_compiled`); row 0 is each episode's start, rows after its end repeat its last."""
    n = np.asarray(num_steps).astype(np.int64)
    e, t = n.shape[0], max(1, int(n.max()))
    out = {"xy": np.zeros((t + 1, e, 2), np.float32), "yaw": np.zeros((t + 1, e), np.float32),
           "pitch": np.zeros((t + 1, e), np.float32), "action": np.full((t, e), STOP, np.int32)}
    out["xy"][0], out["yaw"][0] = np.asarray(episodes.start_xy), np.asarray(episodes.start_yaw)
    for r in records:
        ran = r["running"]
        episode, step = r["episode"][ran], r["steps"][ran]
        for k in ("xy", "yaw", "pitch"):
            out[k][step, episode] = r[k][ran]
        out["action"][step - 1, episode] = r["action"][ran]
    last = np.minimum(np.arange(t + 1)[:, None], n[None])   # (T+1, E): frames after the end repeat the last
    for k in ("xy", "yaw", "pitch"):
        out[k] = np.take_along_axis(out[k], last.reshape(last.shape + (1,) * (out[k].ndim - 2)), 0)
    return out


# ----------------------------------------------------------------------------------------------
# Policies.


def _no_carry(b: int):
    return jnp.zeros((b,), jnp.float32)


def _random_act(params, obs, carry, keys, deterministic=False):
    return jax.vmap(lambda k: jax.random.randint(k, (), 0, NUM_ACTIONS))(keys).astype(jnp.int32), carry, {}


def _forward_act(params, obs, carry, keys, deterministic=False):
    return jnp.full(keys.shape, MOVE_FORWARD, jnp.int32), carry, {}


# Reference rows of the results table: uniform random actions, and MOVE_FORWARD only (never STOPs).
RANDOM_POLICY = Policy(_no_carry, _random_act)
FORWARD_POLICY = Policy(_no_carry, _forward_act)


# ----------------------------------------------------------------------------------------------
# Aggregation.


def summarize(per_episode: dict, categories: list[str] | None = None) -> dict:
    """Means over episodes: {'overall': {metric: mean}, 'per_category': {cat: {...}, ...}};
    success, spl and soft_spl in percent, distance_to_goal in m, num_steps in actions."""
    def mean(mask):
        return {m: float(np.mean(per_episode[m][mask])) * (100.0 if m in PERCENT else 1.0) for m in METRICS} | \
            {"episodes": int(mask.sum())}
    n = len(per_episode["success"])
    out = {"overall": mean(np.ones(n, bool))}
    if categories is not None:
        cats = np.asarray(categories)
        out["per_category"] = {c: mean(cats == c) for c in sorted(set(categories))}
    return out


def over_seeds(summaries: list[dict]) -> dict:
    """Mean and std (population, over seeds) of every value of per-seed `summarize` outputs."""
    def combine(parts):
        keys = parts[0].keys()
        return {k: (combine([p[k] for p in parts]) if isinstance(parts[0][k], dict) else
                    {"mean": float(np.mean([p[k] for p in parts])), "std": float(np.std([p[k] for p in parts]))})
                for k in keys}
    return combine(summaries)


def markdown_table(task: str, goal_mode: str, rows: dict) -> str:
    """The paper's layout: | Method | SR | SPL | (percent; mean ± std over seeds), plus SoftSPL."""
    lines = [f"**{task}** (goal mode: {goal_mode})", "", "| Method | SR | SPL | SoftSPL | DTG (m) |",
             "| --- | --- | --- | --- | --- |"]
    for name, agg in rows.items():
        o = agg["overall"]
        cell = lambda m, f=".1f": f"{o[m]['mean']:{f}} ± {o[m]['std']:{f}}"  # noqa: E731
        lines.append(f"| {name} | {cell('success')} | {cell('spl')} | {cell('soft_spl')} | "
                     f"{cell('distance_to_goal', '.2f')} |")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# Runs: checkpoints and datasets of a run made by train.py.

DEFAULT_EPISODES = 500    # episodes of a dataset generated for a run without one (issue 12: >= 500)
DEFAULT_VAL_HOUSES = 20   # held-out val houses it is generated from (issue 12: >= 20)


def best_file(run_dir: str, task: str, goal_mode: str) -> str:
    return f"{run_dir}/eval/best-{task}-{goal_mode}.json"


def resolve_checkpoint(run_dir: str, spec, task: str | None = None, goal_mode: str | None = None) -> int:
    """'latest' (or None), 'best' (the sweep's pick for task and goal mode) or a step number."""
    import json
    import os
    steps = policy_lib.checkpoint_steps(run_dir)
    if spec in (None, "latest"):
        return steps[-1]
    if spec == "best":
        path = best_file(run_dir, task, goal_mode)
        if not os.path.exists(path):
            raise FileNotFoundError(f"--checkpoint best: {path} does not exist; run the sweep first "
                                    f"(python eval.py --run {run_dir} --task {task} --all-checkpoints)")
        with open(path) as f:
            spec = json.load(f)["step"]
    try:
        step = int(spec)
    except (TypeError, ValueError):
        raise ValueError(f"--checkpoint {spec!r}: expected a step number, 'best' or 'latest'") from None
    if step not in steps:
        raise ValueError(f"--checkpoint {step}: not among the run's checkpoints {steps}")
    return step


EVAL_SPLITS = ("val", "train")  # held-out houses | the run's own training houses (the generalisation gap)


def check_split(split: str) -> str:
    if split not in EVAL_SPLITS:
        raise ValueError(f"--split {split!r}: must be one of {EVAL_SPLITS}")
    return split


def default_episodes(run_dir: str, task: str, config, split: str = "val", *, num_episodes: int = DEFAULT_EPISODES,
                     num_houses: int = DEFAULT_VAL_HOUSES) -> str:
    """The dataset a run is evaluated on when none is given. split 'val': data/datasets/<kind>/val/
    val.json.gz if it exists (relative to the working directory), else one generated once into
    <run>/eval/datasets/<kind>/val.json.gz (num_episodes episodes in num_houses held-out val
    houses with the run's room count and geodesic range; scenes/ written beside). split 'train':
    the same from the run's own training houses (config.env.houses, at most num_houses of them),
    into <run>/eval/datasets/<kind>/train.json.gz. An existing file is used as it is."""
    import os

    from envs.scene import house_seeds
    from psljax.config_check import parse_houses
    check_split(split)
    kind = TASKS[task][0]
    shipped = os.path.join("data", "datasets", kind, "val", "val.json.gz")
    if split == "val" and os.path.exists(shipped):
        return shipped
    path = os.path.join(run_dir, "eval", "datasets", kind, f"{split}.json.gz")
    if not os.path.exists(path):
        seeds = (house_seeds("val", num_houses) if split == "val" else parse_houses(config.env.houses)[:num_houses])
        write_episodes(path, kind, config, seeds, num_episodes)
    return path


def write_episodes(path: str, kind: str, config, seeds: list[int], num_episodes: int) -> None:
    """Generate `num_episodes` episodes of `kind` in the houses of `seeds` (built as the run's
    config builds them, with its geodesic range) and write them to `path`, their scenes/ beside."""
    import os

    from psljax import experiment
    scenes = [experiment.make_house(config, s) for s in seeds]
    task_cfg = TaskConfig(min_geodesic=float(config.env.min_geodesic), max_geodesic=float(config.env.max_geodesic))
    data = episodes_lib.generate_dataset(kind, scenes, num_episodes, 0, task_cfg)
    os.makedirs(os.path.join(os.path.dirname(path), "scenes"), exist_ok=True)
    for s in scenes:
        with open(os.path.join(os.path.dirname(path), "scenes", f"{s.seed}.json"), "w") as f:
            f.write(s.to_json())
    episodes_lib.write_dataset(path, data)


class Prepared(NamedTuple):
    """Everything a task needs on a run, checked and built before compiling: the dataset file and
    its episodes, scenes, device dataset, per-episode categories (None for ImageNav), settings."""

    task: str
    goal_mode: str
    episodes_path: str
    episodes: list
    scenes: list
    dataset: EvalDataset
    categories: list | None
    settings: EvalSettings


def prepare(run: RunPolicy, task: str, *, episodes_path: str | None = None, goal_mode: str | None = None,
            max_steps: int | None = None, cache_dir: str = ".cache", split: str = "val",
            object_template: str | None = None, support_bank: str | None = None) -> Prepared:
    """Load, validate and build a task's evaluation on a run (errors name the file / episode /
    field; nothing of the rollout is compiled)."""
    import os

    from psljax import experiment
    goal_mode = check_task(task, goal_mode)
    if TASKS[task][1] == "text" and (run.clip.text_module is None or "text" not in run.clip.params):
        raise ValueError(f"task {task} needs a text goal, but the run's VLM {run.clip.model_id!r} has no text tower")
    if "goal_rgb" in run.agent_cfg.inputs and TASKS[task][1] == "text":
        raise ValueError(f"agent.kind = {run.agent_cfg.kind!r} reads a goal image: it cannot serve the text task {task}")
    path = episodes_path or default_episodes(run.run_dir, task, run.config, split)
    eps = episodes_lib.load_episodes(path)
    if not eps:
        raise ValueError(f"{path}: no episodes")
    kind = dataset_kind(eps)
    if kind != TASKS[task][0]:
        raise ValueError(f"{path} holds {kind} episodes; task {task} needs a {TASKS[task][0]} dataset")
    scenes = episodes_lib.dataset_scenes(path, eps)
    try:
        ev = episodes_lib.build_eval_episodes(eps, scenes)
    except ValueError as err:
        folder = os.path.join(os.path.dirname(os.path.abspath(path)), "scenes")
        missing = [s.seed for s in scenes if not os.path.exists(os.path.join(folder, f"{s.seed}.json"))]
        hint = (f"; scenes {missing} are missing from {folder} and were regenerated with generate_house(seed), "
                "which may not be the houses the episodes were made in") if missing else ""
        raise ValueError(f"{path}: {err}{hint}") from None
    goal = goals.goal_embeddings(run, task, goal_mode, eps, scenes, ev, cache_dir, object_template, support_bank)
    goal_rgb = None
    if "goal_rgb" in run.agent_cfg.inputs:
        rgb = goals.goal_images(scenes, ev, int(run.config.env.image_size))
        goal_rgb = np.asarray(render.to_uint8(rgb))
    max_steps = run.config.env.max_steps if max_steps is None else max_steps
    settings = EvalSettings(max_steps=int(max_steps),
                            camera=experiment.camera_config(run.config))
    data = build_dataset(scenes, ev, goal, success_distance(task), goal_rgb)
    check_dataset(run.agent_cfg.inputs, data, settings)
    cats = [ep["object_category"] for ep in eps] if kind != "imagenav" else None
    return Prepared(task, goal_mode, path, eps, scenes, data, cats, settings)


def _bank_members(run_dir: str, goal_mode: str, support_bank: str | None) -> int | None:
    """Members of the bank file text goals retrieved from (`goals.support_bank_file`); None for goal
    modes that read no bank, or a bank made from the store."""
    path = goals.support_bank_file(run_dir, support_bank) if goal_mode in ("sei", "nearest") else None
    return int(sb.load_support_bank(path).count) if path else None


def shuffle_goals(prep: Prepared, seed: int = 0) -> Prepared:
    """The goal-blind control: each episode's goal embedding (and goal image) swapped for another
    episode's goal in the same house, by a random cyclic shift among that house's episodes; starts,
    goals and success are the episode's own. An agent that uses its goal scores lower on it; one
    that does not scores the same. A house with one episode keeps its goal."""
    rng = np.random.default_rng(seed)
    houses = np.array([ep["scene_id"] for ep in prep.episodes])
    perm = np.arange(len(houses))
    for house in np.unique(houses):
        idx = np.flatnonzero(houses == house)
        if len(idx) > 1:
            perm[idx] = np.roll(idx, int(rng.integers(1, len(idx))))
    src = prep.dataset.source
    rgb = None if src.goal_rgb is None else src.goal_rgb[perm]
    return prep._replace(dataset=prep.dataset.replace(source=src.replace(goal=src.goal[perm], goal_rgb=rgb)))


# ----------------------------------------------------------------------------------------------
# A run's evaluation report.

BASELINES = {"random": RANDOM_POLICY, "forward": FORWARD_POLICY}


def _episode_rows(method: str, seed: int, prep: Prepared, idx, res: dict) -> list[dict]:
    rows = []
    for j, i in enumerate(idx):
        ep = prep.episodes[i]
        row = {"method": method, "seed": seed, "episode_id": ep["episode_id"], "scene_id": ep["scene_id"],
               "start_distance": float(ep["info"]["geodesic_distance"])}
        if prep.categories is not None:
            row["category"] = prep.categories[i]
        row.update({m: float(res[m][j]) for m in METRICS})
        rows.append(row)
    return rows


def run_methods(prep: Prepared, methods: dict, *, seeds: int = 1, num_envs: int | None = None,
                deterministic: bool = False,
                jsonl_path: str | None = None, progress: bool = True) -> tuple[dict, dict]:
    """Evaluate methods {name: (Policy, params)} over `seeds` seeds (0 .. seeds-1) on prepared
    episodes. Per-episode rows are appended to `<jsonl_path>.partial` after every batch (a crash
    keeps them there) and replace `jsonl_path` once every method has run.
    Returns ({name: over_seeds summary}, {(name, seed): EvalResult})."""
    import json
    import os
    check_options(seeds=seeds, num_envs=num_envs)
    partial = f"{jsonl_path}.partial"
    if jsonl_path:
        open(partial, "w").close()
    summaries, results = {}, {}
    for name, (policy, params) in methods.items():
        per_seed = []
        for seed in range(seeds):
            def write(idx, res, name=name, seed=seed):
                if jsonl_path:
                    with open(partial, "a") as f:
                        for row in _episode_rows(name, seed, prep, idx, res):
                            f.write(json.dumps(row) + "\n")
            r = evaluate(policy, params, prep.dataset, prep.settings, seed=seed, num_envs=num_envs,
                         deterministic=deterministic,
                         progress=progress, on_batch=write, desc=f"{name} seed {seed}")
            results[(name, seed)] = r
            per_seed.append(summarize(r.metrics, prep.categories))
        summaries[name] = over_seeds(per_seed)
    if jsonl_path:
        os.replace(partial, jsonl_path)
    return summaries, results


def run_agent_kind(run_dir: str) -> str | None:
    """The method (config agent.kind) of a run folder, which picks a text goal's default mode;
    None when the folder has no readable config (the loader then names the problem)."""
    from psljax.config_check import load_run_config
    try:
        return str(load_run_config(run_dir).agent.kind)
    except (OSError, ValueError, AttributeError):
        return None


def evaluate_run(run_dir: str, task: str, *, checkpoint="latest", episodes_path: str | None = None,
                 goal_mode: str | None = None, seeds: int = 1, num_envs: int | None = None,
                 deterministic: bool = False, max_steps: int | None = None, videos: int = 0,
                 baselines: bool = True, cache_dir: str = ".cache", progress: bool = True,
                 split: str = "val", object_template: str | None = None, support_bank: str | None = None,
                 tag: str = "") -> dict:
    """`python eval.py`: evaluate a run's checkpoint on a task (and the random / forward-only
    reference rows on the same episodes); writes <run>/eval/<task>-<goal_mode>.json (summary and
    per-episode metrics; <task>-<goal_mode>-train.json for split 'train', see `default_episodes`;
    <task>-<goal_mode>-bank-<file stem>.json with another `support_bank` file, and -<tag> last when
    a tag is given, e.g. for another --episodes file),
    .episodes.jsonl and `videos` mp4/gif files. Every argument is checked before any file is
    touched, and each report replaces the previous one whole (temp file and rename). Returns the
    report."""
    import json
    import os

    from envs.files import check_writable, write_text
    goal_mode = check_task(task, goal_mode, run_agent_kind(run_dir))
    check_options(seeds=seeds, num_envs=num_envs, max_steps=max_steps, videos=videos)
    from psljax import config_check
    if tag and not config_check.NAME.ok(tag):
        raise ValueError(f"--tag {tag!r}: must be {config_check.NAME.want}")
    if support_bank and goal_mode not in ("sei", "nearest"):
        raise ValueError(f"--support-bank: goal mode {goal_mode} of task {task} reads no support bank "
                         "(sei and nearest do)")
    if support_bank and not os.path.exists(support_bank):
        raise FileNotFoundError(f"--support-bank {support_bank}: no such file")
    if check_split(split) != "val" and episodes_path:
        raise ValueError(f"--split {split} picks the generated episodes of the run's own houses: drop it or --episodes")
    step = resolve_checkpoint(run_dir, checkpoint, task, goal_mode)
    out_dir = os.path.join(run_dir, "eval")
    check_writable(out_dir)  # a read-only run folder is found before anything is loaded or compiled
    run = policy_lib.load_policy(run_dir, step)
    prep = prepare(run, task, episodes_path=episodes_path, goal_mode=goal_mode, max_steps=max_steps,
                   cache_dir=cache_dir, split=split, object_template=object_template, support_bank=support_bank)
    bank_tag = f"-bank-{os.path.basename(support_bank).removesuffix('.npz')}" if support_bank else ""
    stem = os.path.join(out_dir, f"{task}-{goal_mode}{bank_tag}" + ("" if split == "val" else f"-{split}")
                        + (f"-{tag}" if tag else ""))
    name = str(run.agent_cfg.kind)
    methods = {name: (run.policy, run.params)}
    if baselines:
        methods.update({k: (p, None) for k, p in BASELINES.items()})
    summaries, results = run_methods(prep, methods, seeds=seeds, num_envs=num_envs, deterministic=deterministic,
                                     jsonl_path=stem + ".episodes.jsonl", progress=progress)
    per_episode = [row for (m, seed), r in results.items()
                   for row in _episode_rows(m, seed, prep, np.arange(prep.dataset.num_episodes), r.metrics)]
    report = {"task": task, "goal_mode": goal_mode, "split": split, "run": run_dir, "checkpoint": step,
              "support_bank": support_bank,
              "support_bank_members": _bank_members(run_dir, goal_mode, support_bank),
              "env_steps": run.env_steps, "episodes_file": prep.episodes_path,
              "num_episodes": prep.dataset.num_episodes, "seeds": seeds,
              "deterministic": deterministic, "max_steps": prep.settings.max_steps,
              "success_distance": success_distance(task), "units": "success, spl, soft_spl in percent; "
              "distance_to_goal in m; num_steps in actions; each value mean and std over seeds",
              "methods": summaries, "episodes": per_episode}
    report["table"] = markdown_table(task, goal_mode, summaries)
    if videos:
        from psljax import videos as videos_lib
        report["videos"] = videos_lib.write_videos(prep, results[(name, 0)], min(videos, prep.dataset.num_episodes),
                                                   os.path.join(out_dir, "videos", f"{task}-{goal_mode}"))
    write_text(stem + ".json", json.dumps(report, indent=1))
    report["path"] = stem + ".json"
    return report
