"""Environment throughput: `python -m envs.bench --num-envs N --size 64 128 --house-primitives 150`.

Prints env-steps/s for (a) motion and collision alone (MJX, random actions) and the whole step
without rendering (motion, reward, metrics, episode resets), (b) rendering alone (RGB-D at the
envs' poses, turning), (c) the full `NavEnv.step_batch` with rendering and automatic resets (and,
with --vmapped-step, `jax.vmap(NavEnv.step)`), for each image size, plus the device, the houses'
primitive and proxy counts and compile times.
Every figure is the best of `--repeats` runs of a jitted `lax.scan` over `--steps` steps (so the
host is out of the loop). `--out file.json` also writes the figures. Runs unchanged on GPU.
"""
from __future__ import annotations

import argparse
import json
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from envs import physics, render
from envs.config import CameraConfig, TaskConfig
from envs.goal_pools import build_episode_space
from envs.nav_env import NUM_ACTIONS, ImageNavSampler, NavEnv, build_houses, random_goal_views
from envs.scene import generate_house, house_seeds
from envs.timing import timed


def pick_houses(num_houses: int, target_primitives: int, tolerance: float = 0.25, max_tries: int = 200):
    """The first `num_houses` training houses whose primitive count is within `tolerance` of the
    target (the closest ones if too few qualify within `max_tries` seeds)."""
    scored = []
    for seed in house_seeds("train", max_tries):
        scene = generate_house(seed)
        scored.append((abs(len(scene.primitives) - target_primitives), scene))
        if sum(err <= tolerance * target_primitives for err, _ in scored) >= num_houses:
            break
    scored.sort(key=lambda e: e[0])
    return [scene for _, scene in scored[:num_houses]]


def _jit_timed(fn, args, repeats: int) -> tuple[float, float]:
    """(compile + first run seconds, best run seconds) of fn(*args) jitted."""
    jitted = jax.jit(fn)
    t = timed(lambda: jitted(*args), repeats)
    return t.first_s, t.best_s


def bench_physics(env: NavEnv, states, steps: int, repeats: int) -> dict:
    """(a) MJX motion and collision alone, random actions from the envs' start poses."""
    rollout = physics.make_rollout(env.mjx_model, steps, env.agent)
    pose = physics.AgentPose(xy=states.agent_xy, yaw=states.agent_yaw, pitch=states.camera_pitch)
    compile_s, run_s = _jit_timed(rollout, (env.houses.geoms, states.episode.house, pose, jax.random.key(1)), repeats)
    return {"compile_s": compile_s, "steps_per_s": states.agent_yaw.shape[0] * steps / run_s}


def bench_render(env: NavEnv, states, steps: int, repeats: int, size: int) -> dict:
    """(b) RGB-D rendering alone at size x size, the cameras turning 30 deg per step."""
    house = states.episode.house
    position = jnp.concatenate([states.agent_xy, jnp.full_like(states.agent_xy[:, :1], env.agent.camera_height)], -1)

    def run(packed, yaw0, pitch):
        def body(yaw, _):
            rgb, depth = render.render_batch(packed, house, position, yaw, pitch, height=size, width=size,
                                             hfov_deg=env.camera.hfov_deg, max_depth=env.camera.max_depth,
                                             **env.render_options)
            return yaw + math.radians(30.0), rgb[:, 0, 0, 0] + depth[:, 0, 0]
        return jax.lax.scan(body, yaw0, None, length=steps)[1]

    compile_s, run_s = _jit_timed(run, (env.houses.packed, states.agent_yaw, states.camera_pitch), repeats)
    return {"compile_s": compile_s, "steps_per_s": house.shape[0] * steps / run_s}


def bench_step(env: NavEnv, states, steps: int, repeats: int, mode: str = "batch") -> dict:
    """(c) the full step (motion, collision, reward, metrics, auto-reset, rendering): mode 'batch'
    = `step_batch` (one renderer call per batch), 'vmap' = `jax.vmap(step)`, 'logic' = everything
    but rendering (the state transition `step_batch` renders after)."""
    def run(env, states, key):
        step = {"batch": env.step_batch, "vmap": jax.vmap(env.step),
                "logic": lambda s, a: jax.vmap(env._advance)(s, a).replace(obs=s.obs)}[mode]

        def body(s, k):
            actions = jax.random.randint(k, s.reward.shape, 0, NUM_ACTIONS)
            s = step(s, actions)
            return s, s.reward
        return jax.lax.scan(body, states, jax.random.split(key, steps))

    compile_s, run_s = _jit_timed(run, (env, states, jax.random.key(2)), repeats)
    return {"compile_s": compile_s, "steps_per_s": states.reward.shape[0] * steps / run_s}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-envs", type=int, default=64)
    parser.add_argument("--size", type=int, nargs="+", default=[64, 128], help="square image sizes")
    parser.add_argument("--house-primitives", type=int, default=150, help="target primitives per house")
    parser.add_argument("--num-houses", type=int, default=2)
    parser.add_argument("--num-goals", type=int, default=8, help="goal pool per house")
    parser.add_argument("--steps", type=int, default=20, help="steps per timed scan")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--reward-type", default="psl")
    parser.add_argument("--vmapped-step", action="store_true", help="also time jax.vmap(env.step)")
    parser.add_argument("--render-method", default=None, help="renderer strategy (envs.render.METHODS)")
    parser.add_argument("--out", default=None, help="write the figures as JSON here")
    args = parser.parse_args(argv)
    for name in ("num_envs", "num_houses", "num_goals", "steps", "repeats", "house_primitives"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")

    device = jax.devices()[0]
    t0 = time.perf_counter()
    scenes = pick_houses(args.num_houses, args.house_primitives)
    houses = build_houses(scenes)
    space = build_episode_space(scenes, args.num_goals)
    build_s = time.perf_counter() - t0
    figures = {
        "device": f"{device.platform}:{device.device_kind}", "num_envs": args.num_envs, "steps": args.steps,
        "house_seeds": [s.seed for s in scenes], "house_primitives": [len(s.primitives) for s in scenes],
        "house_proxies": [int(n) for n in np.asarray(houses.geoms.num)], "build_houses_s": build_s, "rows": [],
    }
    print(f"device {figures['device']}; {args.num_envs} envs; houses {figures['house_seeds']} with "
          f"{figures['house_primitives']} primitives, {figures['house_proxies']} collision proxies "
          f"(built in {build_s:.1f} s)")
    print(f"{'what':<28}{'size':>6}{'compile s':>11}{'env-steps/s':>14}")

    def row(what, size, result):
        figures["rows"].append({"what": what, "size": size, **result})
        print(f"{what:<28}{size or '-':>6}{result['compile_s']:>11.1f}{result['steps_per_s']:>14,.0f}", flush=True)

    sampler = ImageNavSampler(space, random_goal_views(space, num_views=4, dim=64, seed=0))
    for i, size in enumerate(args.size):
        camera = CameraConfig(height=size, width=size)
        env = NavEnv(houses, sampler, reward_type=args.reward_type, task=TaskConfig(), camera=camera,
                     render_options=None if args.render_method is None else {"method": args.render_method})
        states = jax.jit(NavEnv.reset_batch)(env, jax.random.split(jax.random.key(0), args.num_envs))
        if i == 0:
            row("(a) motion + collision", None, bench_physics(env, states, args.steps, args.repeats))
            row("(a) step without render", None, bench_step(env, states, args.steps, args.repeats, "logic"))
        row("(b) render rgb-d", size, bench_render(env, states, args.steps, args.repeats, size))
        row("(c) full step_batch", size, bench_step(env, states, args.steps, args.repeats))
        if args.vmapped_step:
            row("(c) full vmap(step)", size, bench_step(env, states, args.steps, args.repeats, "vmap"))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(figures, f, indent=1)
    return figures


if __name__ == "__main__":
    main()
