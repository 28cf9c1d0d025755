"""Training throughput: `python -m psljax.bench_train --config configs/default.py --num-envs N`.

Prints, for one config and env count, the compile time, the end-to-end training frames/s (env steps
consumed per second by `update_chunk`: rendering, physics, CLIP, the learnable encoder and the PPO
update) and the same run's env-only frames/s (a jitted scan of NavEnv.step_batch, the trainer's
batched step, with random actions, rollout_len steps), each the best of --repeats timed calls after
a warm-up call.
Each figure is printed, and the --json file rewritten, as soon as it is measured: a run cut off by
a time limit (the GPU sweep's) still leaves the figures it got.
Extra `--config.<key>=<value>` overrides apply as in train.py.
"""
from __future__ import annotations

import argparse
import json
import sys
import time


def _best(fn, repeats: int) -> float:
    """Best seconds of fn() over `repeats` calls after one warm call (`envs.timing.timed`)."""
    from envs.timing import timed
    return timed(fn, repeats).best_s


class _Figures(dict):
    """The figures measured so far; `put` prints the new ones and rewrites the JSON file."""

    def __init__(self, path: str):
        super().__init__()
        self.path = path

    def put(self, **figures) -> None:
        self.update(figures)
        print(" ".join(f"{k}={v}" for k, v in figures.items()), flush=True)
        if self.path:
            with open(self.path, "w") as f:
                json.dump(dict(self), f, indent=1)


def main(argv=None) -> dict:
    import jax

    from psljax import experiment, ppo, recipes

    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--num-envs", type=int, default=0, help="overrides ppo.num_envs")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--cache-dir", default=".cache")
    p.add_argument("--json", default="", help="also write the figures to this file")
    p.add_argument("--random-clip", action="store_true", help="random CLIP weights (clip.pretrained=None; offline)")
    args, config, _, _ = recipes.parse_with_config(p, argv)
    if args.num_envs:
        config.ppo.num_envs = args.num_envs
    if args.random_clip:
        config.clip.pretrained = None
    n, t_len = config.ppo.num_envs, config.ppo.rollout_len

    out = _Figures(args.json)
    out.put(name=config.name, device=str(jax.devices()[0].device_kind), num_devices=jax.device_count(),
            num_envs=n, image_size=config.env.image_size, agent=config.agent.kind,
            encoder=config.agent.encoder, clip=config.clip.name)
    t = time.perf_counter()
    ex = experiment.build(config, args.cache_dir)
    trainer = ppo.make_train(config, ex.env, ex.clip_fn)
    frozen = jax.device_put(experiment.frozen_params(ex, config), trainer.shardings.learner)
    out.put(build_s=round(time.perf_counter() - t, 1))  # houses, goal-view store, CLIP weights
    t = time.perf_counter()
    runner = trainer.init(jax.random.key(0), frozen)
    chunk = trainer.update_chunk.lower(runner, frozen).compile()
    jax.block_until_ready(runner)
    compile_s = time.perf_counter() - t
    out.put(compile_s=round(compile_s, 1))

    state = {"runner": runner}

    def train_call():
        state["runner"], m = chunk(state["runner"], frozen)
        jax.block_until_ready(m)

    train_call()
    train_s = _best(train_call, args.repeats)
    per_update = train_s / config.ppo.updates_per_chunk
    frames = trainer.steps_per_update * config.ppo.updates_per_chunk
    out.put(train_frames_per_s=round(frames / train_s, 1), update_s=per_update)

    @jax.jit
    def env_rollout(s, key):
        def step(s, k):
            s = ex.env.step_batch(s, jax.random.randint(k, (n,), 0, ex.env.action_size))
            return s, s.reward
        return jax.lax.scan(step, s, jax.random.split(key, t_len))

    env_state = jax.block_until_ready(jax.jit(ex.env.reset_batch)(jax.random.split(jax.random.key(1), n)))
    env_state = jax.block_until_ready(env_rollout(env_state, jax.random.key(2))[0])
    env_s = _best(lambda: jax.block_until_ready(env_rollout(env_state, jax.random.key(3))), args.repeats)
    out.put(env_frames_per_s=round(n * t_len / env_s, 1))

    # The learner split into its parts, each timed alone on this run's sizes: one rollout with GAE
    # (rendering, physics, CLIP, the agent's forward pass), the CLIP tower on as many frames, and
    # the rest of an update (PPO epochs: the encoder's forward and backward passes, Adam).
    params, actors = state["runner"].learner.params, state["runner"].actors
    collect = jax.jit(lambda a, k: trainer.collect(params, frozen, a, k)[1].reward)
    jax.block_until_ready(collect(actors, jax.random.key(4)))
    collect_s = _best(lambda: jax.block_until_ready(collect(actors, jax.random.key(5))), args.repeats)
    clip_s = 0.0
    if frozen is not None:
        # A different batch of frames each step: on one constant batch XLA hoists the tower out of the loop.
        frames_rgb = jax.random.uniform(jax.random.key(6), (t_len, n) + tuple(env_state.obs["rgb"].shape[1:]))
        clip_scan = jax.jit(lambda f: jax.lax.scan(lambda c, x: (c, ex.clip_fn(frozen, x)), 0.0, f)[1])
        jax.block_until_ready(clip_scan(frames_rgb))
        clip_s = _best(lambda: jax.block_until_ready(clip_scan(frames_rgb)), args.repeats)
    parts = {"env_step_s": env_s, "clip_s": clip_s, "agent_forward_s": max(collect_s - env_s - clip_s, 0.0),
             "ppo_epochs_s": max(per_update - collect_s, 0.0)}
    print("one update, seconds: " + ", ".join(f"{k[:-2]} {v:.4f} ({100 * v / per_update:.0f} %)" for k, v in parts.items())
          + f"; slowest: {max(parts, key=parts.get)[:-2]}")
    out.put(**{k: round(v, 5) for k, v in parts.items()})
    return dict(out)


if __name__ == "__main__":
    main()
