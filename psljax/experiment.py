"""From a config to the things training runs on: the frozen CLIP, the houses, the goal-view store
and the NavEnv. Host-side set-up shared by train.py and the benchmark; checks every config value
(`psljax.config_check`), the store file and the CLIP model with errors naming the config key,
before anything is built or compiled.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
from typing import Any, Callable, NamedTuple

import jax.numpy as jnp
import numpy as np

from envs import goal_pools, nav_env
from envs.config import AgentConfig, CameraConfig, TaskConfig
from envs.scene import generate_house
import psljax.vlm  # noqa: F401  (registers the offline default VLM 'psljax/world-small' with load_clip)
from psljax import goal_store as gs
from psljax.clip import encode_image, load_clip
from psljax.config_check import parse_houses, validate


class Experiment(NamedTuple):
    env: nav_env.NavEnv
    clip: Any                       # CLIPBundle
    clip_fn: Callable               # (image params, rgb (B, H, W, 3) in [0, 1]) -> (B, D)
    store: gs.GoalViewStore
    house_seeds: list


def task_config(config) -> TaskConfig:
    e = config.env
    return TaskConfig(max_steps=int(e.max_steps), min_geodesic=float(e.min_geodesic), max_geodesic=float(e.max_geodesic),
                      angle_reward=str(e.angle_reward), failed_stop_reward=float(e.failed_stop_reward),
                      success_distance=float(e.success_distance))


def camera_config(config) -> CameraConfig:
    return CameraConfig(height=int(config.env.image_size), width=int(config.env.image_size),
                        hfov_deg=float(config.env.hfov_deg))


def load_vlm(config):
    """The frozen CLIP bundle named by config.clip."""
    c = config.clip
    return load_clip(c.name, c.pretrained, seed=int(c.seed), dtype=jnp.dtype(c.dtype))


def store_settings(config, clip) -> gs.StoreSettings:
    s = config.store
    temperature = float(s.temperature) or gs.clip_temperature(clip)
    return gs.StoreSettings(clip_id=clip.model_id, temperature=temperature, image_size=int(s.image_size),
                            num_yaws=int(s.num_yaws), pitches_deg=tuple(s.pitches_deg), num_keep=int(s.num_keep),
                            gvs=bool(s.gvs), goal_seed=int(config.env.goal_seed), zson_views=bool(s.zson_views))


def goal_store(config, clip, space, cache_dir: str) -> gs.GoalViewStore:
    """config.env.goal_store if set (checked against the CLIP model, store settings, houses and goal
    points of the episode space), else the store built (once, resumably) under cache_dir for these
    houses and settings; a cached store whose goal points no longer match is rebuilt."""
    settings = store_settings(config, clip)
    seeds = [int(x) for x in np.asarray(space.seed)]
    path = config.env.goal_store
    if path:
        if not os.path.exists(path):
            raise FileNotFoundError(f"env.goal_store = {path!r}: no such file (build one with "
                                    f"`python -m psljax.goal_store build`, or set it to '' to build it here)")
        store = gs.load_goal_store(path, clip_id=clip.model_id, settings=settings)
        if store.house_seeds.tolist() != seeds:
            raise ValueError(f"env.goal_store {path}: houses {store.house_seeds.tolist()[:8]}... are not env.houses "
                             f"{config.env.houses!r} ({seeds[:8]}...)")
        store.goal_views(space)  # raises naming the house whose goal points differ
        return store
    key = json.dumps([settings.to_json(), seeds, int(config.env.num_goals), int(config.env.num_rooms)])
    path = os.path.join(cache_dir, f"store-{hashlib.sha256(key.encode()).hexdigest()[:16]}.npz")
    for attempt in range(2):
        if not os.path.exists(path):
            gs.build_store(seeds, clip, settings, path, num_goals=int(config.env.num_goals),
                           make_scene=lambda s: make_house(config, s), goal_xy=np.asarray(space.goal_xy))
        store = gs.load_goal_store(path, clip_id=clip.model_id, settings=settings)
        try:
            store.goal_views(space)
            return store
        except ValueError:
            if attempt:
                raise
            os.remove(path)  # stale cache (the houses' goal pools changed): rebuild it
            shutil.rmtree(path + ".shards", ignore_errors=True)


def make_house(config, seed: int):
    rooms = int(config.env.num_rooms)
    return generate_house(int(seed), num_rooms=rooms if rooms > 0 else None)


def world(config, cache_dir: str = ".cache", clip=None) -> tuple:
    """(CLIP bundle, house seeds, scenes, episode space, goal-view store) of `config`, after
    `config_check.validate`: host work, the store built under cache_dir if it is missing. clip:
    the config's VLM when already loaded."""
    validate(config)
    seeds = parse_houses(config.env.houses)
    clip = load_vlm(config) if clip is None else clip
    scenes = [make_house(config, s) for s in seeds]
    space = goal_pools.build_episode_space(scenes, int(config.env.num_goals), int(config.env.goal_seed),
                                           task_config(config), processes=None)  # hundreds of houses: shared by processes
    return clip, seeds, scenes, space, goal_store(config, clip, space, cache_dir)


def build(config, cache_dir: str = ".cache") -> Experiment:
    """CLIP, houses, goal-view store and NavEnv for `config` (`world`, then the NavEnv; nothing is
    compiled)."""
    clip, seeds, scenes, space, store = world(config, cache_dir)
    task = task_config(config)
    env = nav_env.NavEnv(nav_env.build_houses(scenes), nav_env.ImageNavSampler(space, store.goal_views(space)),
                         reward_type=config.env.reward_type, task=task, agent=AgentConfig(),
                         camera=camera_config(config), goal_rgb=bool(config.env.goal_rgb),
                         expert_action=float(config.ppo.bc_coef) > 0)
    clip_fn = lambda params, rgb: encode_image(clip, params, rgb)  # noqa: E731
    return Experiment(env, clip, clip_fn, store, seeds)


def frozen_params(experiment: Experiment, config):
    """The frozen tower's params the trainer passes through (None when the agent reads no z_s)."""
    from psljax.networks import agent_config
    return experiment.clip.params["image"] if "z_s" in agent_config(config.agent).inputs else None


def _main(argv=None) -> None:
    """`python -m psljax.experiment --config=FILE [--config.<key>=<value> ...]`: build (or finish)
    the recipe's goal-view store under --cache-dir, host work only, and print its path. For GPU
    runs whose store is built on a CPU beforehand and carried along."""
    import argparse
    import sys

    from psljax import recipes

    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(prog="python -m psljax.experiment", description=_main.__doc__.split("\n")[0])
    p.add_argument("--cache-dir", default=".cache")
    args, config, _, _ = recipes.parse_with_config(p, argv)
    _, seeds, _, _, store = world(config, args.cache_dir)
    print(f"{len(seeds)} houses, goal-view store {store.embeddings.shape} under {args.cache_dir}")


if __name__ == "__main__":
    _main()
