"""Evaluate a trained run on a navigation task: jitted batch evaluation (`psljax.evaluate`).

  python eval.py --run runs/default-20260101-120000 --task objectnav   # or: --list-tasks
  python eval.py --run RUN --task instancenav_text --goal-mode text --seeds 3 --videos 4
  python eval.py --run RUN --task objectnav --all-checkpoints     # sweep; marks the best

Episodes: --episodes FILE (`python -m envs.episodes`), else data/datasets/<kind>/val/val.json.gz,
else a dataset generated once from val houses (--split train: the run's own) into RUN/eval/datasets/.
Writes RUN/eval/<task>-<goal_mode>[-train].json (per-episode and aggregated metrics, overall and per
category) and prints the paper's table. A sweep writes RUN/eval/sweep-*.{csv,png}, best-*.json.
"""
import argparse
import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from envs.cli import cli  # noqa: E402


def parse_args(argv):
    from psljax.tasks import GOAL_MODES, TASKS
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", help="run directory made by train.py")
    p.add_argument("--task", choices=tuple(TASKS))
    p.add_argument("--checkpoint", default=None, help="STEP (update number), 'best' (after a sweep) or 'latest' (default)")
    p.add_argument("--episodes", default=None, help="episode dataset file (json.gz)")
    p.add_argument("--split", choices=("val", "train"), default="val", help="generated episodes' houses")
    p.add_argument("--goal-mode", choices=GOAL_MODES, default=None, help="text goals: sei, text or nearest "
                   "(default: text for a zson run, else sei)")
    p.add_argument("--object-template", default=None, help="ObjectNav prompt with {object} (default: the bare name)")
    p.add_argument("--support-bank", default=None, help="bank file for sei/nearest (python -m psljax.goals bank)")
    p.add_argument("--tag", default="", help="suffix of the report's name, e.g. for another --episodes file")
    p.add_argument("--seeds", type=int, default=1, help="repeat with seeds 0..N-1; report mean and std")
    p.add_argument("--num-envs", type=int, default=None,
                   help="parallel episode slots, each taking the next episode when its own ends "
                        "(default: every episode at once on a GPU, 64 on the CPU)")
    p.add_argument("--max-steps", type=int, default=None, help="default: the run's env.max_steps")
    p.add_argument("--deterministic", action="store_true", help="greedy actions (default: sampled, as the reference)")
    p.add_argument("--videos", type=int, default=0, metavar="K", help="write K episodes as mp4 (gif without ffmpeg)")
    p.add_argument("--no-baselines", action="store_true", help="skip the random and forward-only rows")
    p.add_argument("--all-checkpoints", action="store_true", help="evaluate every checkpoint; mark the best")
    p.add_argument("--cache-dir", default=".cache", help="where train.py kept goal-view stores (support bank)")
    for flag in ("--no-progress", "--list-tasks"):
        p.add_argument(flag, action="store_true")
    args = p.parse_args(argv)
    if not args.list_tasks and (not args.run or not args.task):
        p.error("--run and --task are required (or --list-tasks)")
    single = {"--checkpoint": args.checkpoint is not None, "--videos": args.videos, "--no-baselines": args.no_baselines,
              "--split train": args.split != "val", "--support-bank": args.support_bank, "--tag": args.tag}
    ignored = [flag for flag, given in single.items() if given and args.all_checkpoints]
    if ignored:
        raise ValueError(f"--all-checkpoints runs on val without videos or baselines: drop {', '.join(ignored)}")
    return args


@cli
def main(argv=None):
    args = parse_args(sys.argv[1:] if argv is None else argv)
    from psljax import evaluate, tasks
    if args.list_tasks:
        return print(tasks.describe())
    common = dict(episodes_path=args.episodes, goal_mode=args.goal_mode, seeds=args.seeds, num_envs=args.num_envs,
                  deterministic=args.deterministic, max_steps=args.max_steps, cache_dir=args.cache_dir,
                  progress=not args.no_progress, object_template=args.object_template)
    if args.all_checkpoints:
        from psljax import sweep
        out = sweep.sweep(args.run, args.task, **common)
        print(f"{out['table']}\nwrote {out['csv']}, {out['png']}; best checkpoint {out['best']['step']} -> "
              f"{out['best_file']}")
        return out
    report = evaluate.evaluate_run(args.run, args.task, checkpoint=args.checkpoint, videos=args.videos, split=args.split,
                                   baselines=not args.no_baselines, support_bank=args.support_bank, tag=args.tag, **common)
    print(f"{report['table']}\ncheckpoint {report['checkpoint']} ({report['env_steps']} env steps), "
          f"{report['num_episodes']} episodes of {report['episodes_file']}; wrote {report['path']}")
    print("".join(f"video {v}\n" for v in report.get("videos", [])), end="")
    return report


if __name__ == "__main__":
    main()
