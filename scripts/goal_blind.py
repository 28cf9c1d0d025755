"""Does an agent use its goal? Evaluate a run on its episodes twice: with the true goals, and with
each episode's goal swapped for another goal of the same house (`psljax.evaluate.shuffle_goals`).

  python scripts/goal_blind.py RUN [--task imagenav] [--episodes FILE] [--seeds 3]

Prints SR, SPL and episode length for both, and the paired success difference (true - blind) with a
95 % bootstrap interval over episodes (seeds averaged per episode).
"""
import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

from envs.cli import cli  # noqa: E402


@cli
def main(argv=None):
    from psljax import evaluate, policy, results
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run")
    p.add_argument("--task", default="imagenav")
    p.add_argument("--episodes", default=None, help="episode dataset (default: eval.py's)")
    p.add_argument("--seeds", type=int, default=3)
    args = p.parse_args(argv)
    run = policy.load_policy(args.run, evaluate.resolve_checkpoint(args.run, "latest"))
    prep = evaluate.prepare(run, args.task, episodes_path=args.episodes)
    success = {}
    for name, data in (("true goals", prep), ("goals of other episodes", evaluate.shuffle_goals(prep))):
        _, res = evaluate.run_methods(data, {name: (run.policy, run.params)}, seeds=args.seeds, progress=False)
        m = {k: np.stack([res[(name, s)].metrics[k] for s in range(args.seeds)]) for k in ("success", "spl", "num_steps")}
        success[name] = m["success"]
        print(f"{name}: SR {100 * m['success'].mean():.1f} %, SPL {100 * m['spl'].mean():.1f} %, "
              f"{m['num_steps'].mean():.1f} steps ({args.seeds} seeds x {m['success'].shape[1]} episodes)")
    diff = (success["true goals"] - success["goals of other episodes"]).mean(axis=0, keepdims=True)
    mean, lo, hi = results.bootstrap_ci(100 * diff)
    print(f"paired difference true - blind: {mean:+.1f} points (95 % CI {lo:+.1f} to {hi:+.1f})")


if __name__ == "__main__":
    main()
