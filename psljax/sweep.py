"""Checkpoint sweep: evaluate every saved checkpoint of a run on one task's validation episodes
and mark the best (highest SR, ties by SPL, then the later step), as the paper reports its best
checkpoint.

  python -m psljax.sweep --run RUN --task objectnav [--episodes FILE] [--goal-mode sei]
  python eval.py --run RUN --task objectnav --all-checkpoints        # the same

Writes RUN/eval/sweep-<task>-<goal_mode>.csv (step, env_steps, SR, SPL, SoftSPL, DTG, best),
a PNG of SR and SPL against training steps, and RUN/eval/best-<task>-<goal_mode>.json, which
`python eval.py --checkpoint best` reads. One compiled rollout serves every checkpoint (params
are an argument of the jitted program).
"""
from __future__ import annotations

import argparse
import csv
import json
import os

from envs.cli import cli
from envs.files import replacing, write_text
from psljax import evaluate as ev
from psljax import policy as policy_lib
from psljax.checkpoint import DamagedCheckpoint


def best_row(rows: list[dict]) -> dict:
    """The row with the highest success, then spl, then step."""
    return max(rows, key=lambda r: (r["success"], r["spl"], r["step"]))


def plot(rows: list[dict], path: str, title: str) -> None:
    """SR and SPL (percent) against env steps, the best checkpoint marked; a PNG at `path`."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [r["env_steps"] for r in rows]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    ax.plot(x, [r["success"] for r in rows], "o-", label="SR")
    ax.plot(x, [r["spl"] for r in rows], "s-", label="SPL")
    best = best_row(rows)
    ax.axvline(best["env_steps"], color="grey", ls="--", lw=1, label=f"best (step {best['step']})")
    ax.set_xlabel("training env steps")
    ax.set_ylabel("percent")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    with replacing(path, "wb") as f:
        fig.savefig(f, format="png")
    plt.close(fig)


def sweep(run_dir: str, task: str, *, episodes_path: str | None = None, goal_mode: str | None = None,
          seeds: int = 1, num_envs: int | None = None, deterministic: bool = False, max_steps: int | None = None,
          cache_dir: str = ".cache", progress: bool = True, object_template: str | None = None) -> dict:
    """Evaluate every checkpoint of `run_dir` on `task` (module docstring); a damaged checkpoint is
    reported and skipped, the others are still evaluated and written. Returns {rows, best, damaged
    ({step: message}), csv, png, best_file, table}."""
    goal_mode = ev.check_task(task, goal_mode, ev.run_agent_kind(run_dir))
    ev.check_options(seeds=seeds, num_envs=num_envs, max_steps=max_steps)
    stem = os.path.join(run_dir, "eval", f"sweep-{task}-{goal_mode}")
    rows, damaged, prep, clip = [], {}, None, None
    for step in policy_lib.checkpoint_steps(run_dir):
        try:
            run = policy_lib.load_policy(run_dir, step, clip=clip)
        except DamagedCheckpoint as err:
            damaged[step] = str(err)
            print(f"skipped: {err}")
            continue
        if prep is None:  # the first readable checkpoint sets up the episodes
            prep = ev.prepare(run, task, episodes_path=episodes_path, goal_mode=goal_mode, max_steps=max_steps,
                              cache_dir=cache_dir, object_template=object_template)
            clip = run.clip
            os.makedirs(os.path.dirname(stem), exist_ok=True)
        summary, _ = ev.run_methods(prep, {"agent": (run.policy, run.params)}, seeds=seeds, num_envs=num_envs,
                                    deterministic=deterministic,
                                    jsonl_path=f"{stem}-{step}.episodes.jsonl", progress=progress)
        o = summary["agent"]["overall"]
        rows.append({"step": step, "env_steps": run.env_steps,
                     **{m: o[m]["mean"] for m in ("success", "spl", "soft_spl", "distance_to_goal")}})
    if not rows:
        raise DamagedCheckpoint(f"{run_dir}: every checkpoint is damaged; the first: {next(iter(damaged.values()))}")
    best = best_row(rows)
    for r in rows:
        r["best"] = int(r is best)
    with replacing(stem + ".csv", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    plot(rows, stem + ".png", f"{os.path.basename(os.path.normpath(run_dir))}: {task} ({goal_mode})")
    best_path = ev.best_file(run_dir, task, goal_mode)
    write_text(best_path, json.dumps({"step": best["step"], "env_steps": best["env_steps"], "task": task,
                                      "goal_mode": goal_mode, "episodes_file": prep.episodes_path,
                                      "success": best["success"], "spl": best["spl"],
                                      "damaged_steps": sorted(damaged)}, indent=1))
    lines = ["| step | env steps | SR | SPL | best |", "| --- | --- | --- | --- | --- |"]
    lines += [f"| {r['step']} | {r['env_steps']} | {r['success']:.1f} | {r['spl']:.1f} | {'*' if r['best'] else ''} |"
              for r in rows]
    lines += [f"| {step} | damaged: not evaluated | | | |" for step in damaged]
    return {"rows": rows, "best": best, "damaged": damaged, "csv": stem + ".csv", "png": stem + ".png",
            "best_file": best_path, "table": "\n".join(lines)}


@cli
def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", required=True)
    p.add_argument("--task", required=True, choices=tuple(ev.TASKS))
    p.add_argument("--episodes", default=None)
    p.add_argument("--goal-mode", choices=ev.GOAL_MODES, default=None)
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--num-envs", type=int, default=None)
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--deterministic", action="store_true")
    p.add_argument("--cache-dir", default=".cache")
    args = p.parse_args(argv)
    out = sweep(args.run, args.task, episodes_path=args.episodes, goal_mode=args.goal_mode, seeds=args.seeds,
                num_envs=args.num_envs, deterministic=args.deterministic, max_steps=args.max_steps,
                cache_dir=args.cache_dir)
    print(out["table"])
    print(f"wrote {out['csv']}, {out['png']}; best checkpoint {out['best']['step']} -> {out['best_file']}")


if __name__ == "__main__":
    main()
