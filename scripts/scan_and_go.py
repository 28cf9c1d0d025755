"""A scripted ImageNav baseline that reads only the frozen VLM's cue: turn through the 12 headings
(30 deg each), keep the one whose CLIP embedding is closest (cosine) to the goal embedding, turn
back to it, walk F steps forward (0.25 m each) and STOP. No learning: it measures how far the
cos(z_S, z_G) cue alone takes an agent in these houses.

--climb: hill-climb on the cue instead of one scan. After each walk the agent scans again, and
STOPs as soon as a scan's best cosine is no higher than the last scan's (it has passed the peak),
or when the episode's steps run out. It turns back by the shorter way.

  python scripts/scan_and_go.py RUN [--episodes FILE] [--forward 2 4 6 8] [--climb] [--seeds 1]

RUN gives the VLM, frame size and episodes (as eval.py); its policy is not used.
"""
import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from envs.cli import cli  # noqa: E402

HEADINGS = 12  # 360 / turn_deg (envs.config.AgentConfig)


def scan_and_go(clip, forward: int):
    """Policy (`psljax.policy.Policy`): carry (t, best cosine, best heading) per env."""
    import jax.numpy as jnp

    from envs.physics import MOVE_FORWARD, STOP, TURN_LEFT
    from psljax.clip import encode_image, l2_normalize
    from psljax.policy import Policy, to_float

    def init(b):
        return (jnp.zeros((b,), jnp.int32), jnp.full((b,), -2.0, jnp.float32), jnp.zeros((b,), jnp.int32))

    def act(params, obs, carry, keys, deterministic=False):
        t, best, k = carry
        cos = jnp.sum(l2_normalize(encode_image(clip, params, to_float(obs["rgb"]))) * l2_normalize(obs["goal"]), -1)
        better = (t < HEADINGS) & (cos > best)
        best, k = jnp.where(better, cos, best), jnp.where(better, t, k)
        turned = HEADINGS + k                     # step at which the agent faces heading k again
        action = jnp.where(t < turned, TURN_LEFT, jnp.where(t < turned + forward, MOVE_FORWARD, STOP))
        return action.astype(jnp.int32), (t + 1, best, k), {}

    return Policy(init, act)


def scan_and_climb(clip, forward: int):
    """Policy: repeated scan (12 turns), turn back the shorter way, walk `forward` steps; STOP at
    the end of a scan whose best cosine is <= the previous scan's. carry (t in cycle, cycle, best
    cosine, best heading, previous scan's best) per env."""
    import jax.numpy as jnp

    from envs.physics import MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT
    from psljax.clip import encode_image, l2_normalize
    from psljax.policy import Policy, to_float

    def init(b):
        z = jnp.zeros((b,), jnp.int32)
        return (z, z, jnp.full((b,), -2.0, jnp.float32), z, jnp.full((b,), -2.0, jnp.float32))

    def act(params, obs, carry, keys, deterministic=False):
        t, cycle, best, k, prev = carry
        cos = jnp.sum(l2_normalize(encode_image(clip, params, to_float(obs["rgb"]))) * l2_normalize(obs["goal"]), -1)
        turns = jnp.minimum(k, HEADINGS - k)
        restart = t == HEADINGS + turns + forward  # the walk is over: this step opens a new scan
        t = jnp.where(restart, 0, t)
        cycle, prev = jnp.where(restart, cycle + 1, cycle), jnp.where(restart, best, prev)
        best, k = jnp.where(restart, -2.0, best), jnp.where(restart, 0, k)
        better = (t < HEADINGS) & (cos > best)
        best, k = jnp.where(better, cos, best), jnp.where(better, t, k)
        turns = jnp.minimum(k, HEADINGS - k)
        turn = jnp.where(k <= HEADINGS // 2, TURN_LEFT, TURN_RIGHT)
        passed = (t == HEADINGS) & (cycle > 0) & (best <= prev)
        action = jnp.where(t < HEADINGS, TURN_LEFT, jnp.where(t < HEADINGS + turns, turn, MOVE_FORWARD))
        action = jnp.where(passed, STOP, action)
        return action.astype(jnp.int32), (t + 1, cycle, best, k, prev), {}

    return Policy(init, act)


@cli
def main(argv=None):
    from psljax import evaluate, policy
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run")
    p.add_argument("--episodes", default=None)
    p.add_argument("--forward", type=int, nargs="+", default=[2, 4, 6, 8])
    p.add_argument("--climb", action="store_true", help="hill-climb on the cue (module docstring)")
    p.add_argument("--seeds", type=int, default=1)
    args = p.parse_args(argv)
    run = policy.load_policy(args.run, evaluate.resolve_checkpoint(args.run, "latest"))
    prep = evaluate.prepare(run, "imagenav", episodes_path=args.episodes)
    make, name = (scan_and_climb, "climb") if args.climb else (scan_and_go, "scan")
    methods = {f"{name}, {f} forward": (make(run.clip, f), run.clip.params["image"]) for f in args.forward}
    summaries, _ = evaluate.run_methods(prep, methods, seeds=args.seeds, progress=False)
    print(evaluate.markdown_table("imagenav", "image", summaries))
    print(f"{prep.dataset.num_episodes} episodes of {prep.episodes_path}")


if __name__ == "__main__":
    main()
