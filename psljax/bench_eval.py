"""Evaluation throughput against the slot count: `python -m psljax.bench_eval RUN --slots 500,64,32`.

Times `evaluate.evaluate` (the run's policy, seed 0, compile excluded: one warm call per slot
count first) on ImageNav episodes of the run's val houses (`evaluate.default_episodes`, written
under RUN/eval/datasets), the slot counts alternating over --rounds rounds; prints each call's
seconds with the success rate and mean episode length (the same for every slot count: an
episode's actions are its own), then each slot count's best. 0 in --slots is
`evaluate.default_num_envs`.
"""
from __future__ import annotations

import argparse
import sys
import time


def main(argv=None) -> dict:
    from psljax import evaluate
    from psljax import policy as policy_lib
    from psljax.policy import run_config

    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("run", help="a run folder (eval.py --run)")
    p.add_argument("--slots", default="0,64", help="comma-separated slot counts (0: the default)")
    p.add_argument("--episodes", type=int, default=evaluate.DEFAULT_EPISODES)
    p.add_argument("--houses", type=int, default=evaluate.DEFAULT_VAL_HOUSES)
    p.add_argument("--rounds", type=int, default=2)
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    slots = [int(s) for s in args.slots.split(",")]
    path = evaluate.default_episodes(args.run, "imagenav", run_config(args.run), num_episodes=args.episodes,
                                     num_houses=args.houses)
    run = policy_lib.load_policy(args.run)
    prep = evaluate.prepare(run, "imagenav", episodes_path=path, goal_mode="image")

    def call(b: int):
        return evaluate.evaluate(run.policy, run.params, prep.dataset, prep.settings, seed=0, progress=False,
                                 num_envs=b or None)

    label = {b: b or evaluate.default_num_envs(prep.dataset.num_episodes) for b in slots}
    for b in slots:
        call(b)  # compile
    best: dict = {}
    for r in range(args.rounds):
        for b in slots:
            t = time.perf_counter()
            res = call(b)
            s = time.perf_counter() - t
            best[b] = min(best.get(b, s), s)
            print(f"round {r} slots {label[b]}: {s:.1f} s, "
                  f"success {100 * res.metrics['success'].mean():.1f} %, "
                  f"{res.metrics['num_steps'].mean():.1f} steps an episode", flush=True)
    for b, s in best.items():
        print(f"slots {label[b]}: best {s:.1f} s")
    return best


if __name__ == "__main__":
    main()
