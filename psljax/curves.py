"""Learning curves of several runs side by side: success, SPL and episode length against env steps.

  python -m psljax.curves runs/a runs/b --labels base spatial --out docs/learning/encoder.png

Reads each run's metrics.csv (one row per PPO update; episode/* columns are means over the
episodes that ended in that update). Runs that share a label (seeds) are drawn as their mean with
a band from the lowest to the highest seed; each curve is a moving average over `--window` env
steps. Prints a table of the last window's means per label, and with `--eval REPORT` the runs'
held-out evaluation (eval.py's report) with 95 % bootstrap intervals over seeds and episodes.
"""
from __future__ import annotations

import argparse
import csv
import os
from collections import defaultdict

import numpy as np

PANELS = (("episode/success", "training success", 100.0), ("episode/spl", "training SPL", 100.0),
          ("episode/num_steps", "episode length (steps)", 1.0))


def read_metrics(run_dir: str) -> dict:
    """metrics.csv of a run -> {column: float array}; FileNotFoundError naming the run."""
    path = os.path.join(run_dir, "metrics.csv")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{run_dir}: no metrics.csv (not a train.py run folder?)")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return {k: np.array([float(r[k]) if r[k] not in ("", None) else np.nan for r in rows]) for k in rows[0]}


def smooth(steps: np.ndarray, values: np.ndarray, window: float, grid: np.ndarray) -> np.ndarray:
    """Mean of the finite `values` whose step lies in (g - window, g] for each grid point g."""
    out = np.full(grid.shape, np.nan)
    for i, g in enumerate(grid):
        sel = (steps > g - window) & (steps <= g) & np.isfinite(values)
        if sel.any():
            out[i] = values[sel].mean()
    return out


def plot(runs: dict[str, list[dict]], out: str, window: float, title: str = "") -> dict:
    """One PNG with a panel per PANELS entry; returns {label: {column: mean over seeds of each run's
    last window}} (runs of different lengths each end at their own last step)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    end = max(m["env_steps"].max() for ms in runs.values() for m in ms)
    grid = np.linspace(window, end, 60)
    fig, axes = plt.subplots(1, len(PANELS), figsize=(5 * len(PANELS), 3.6), dpi=100)
    summary = {}
    for label, ms in runs.items():
        summary[label] = {}
        for ax, (col, name, scale) in zip(axes, PANELS):
            curves = np.stack([smooth(m["env_steps"], m[col], window, grid) for m in ms]) * scale
            line, = ax.plot(grid, np.nanmean(curves, 0), label=f"{label} ({len(ms)} seed{'s' * (len(ms) > 1)})")
            if len(ms) > 1:
                ax.fill_between(grid, np.nanmin(curves, 0), np.nanmax(curves, 0), color=line.get_color(), alpha=0.2)
            ax.set_title(name)
            ax.set_xlabel("env steps")
            own_end = [smooth(m["env_steps"], m[col], window, m["env_steps"][-1:])[0] for m in ms]
            summary[label][col] = float(np.nanmean(own_end)) * scale  # each run's own last window
    axes[0].legend(fontsize=7)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return summary


def bootstrap_interval(per_seed: list[np.ndarray], reps: int = 2000, seed: int = 0) -> tuple[float, float, float]:
    """(mean, lo, hi) in percent of 0/1 or [0, 1] per-episode values, one array per training seed:
    the mean over seeds and a 95 % interval from resampling seeds, then episodes within each."""
    rng = np.random.default_rng(seed)
    means = np.empty(reps)
    for r in range(reps):
        pick = rng.integers(len(per_seed), size=len(per_seed))
        means[r] = np.mean([rng.choice(per_seed[i], size=len(per_seed[i])).mean() for i in pick])
    lo, hi = np.percentile(means, [2.5, 97.5])
    return 100 * float(np.mean([x.mean() for x in per_seed])), 100 * float(lo), 100 * float(hi)


def eval_table(runs: dict[str, list[str]], report: str) -> str:
    """Markdown rows of SR and SPL with 95 % intervals from each run's eval/<report>.json (eval.py),
    one row per label (its runs are seeds), plus the random and forward-only rows of the first run."""
    import json

    reports = {}

    def load(run_dir):
        """The run's eval report, read once."""
        if run_dir not in reports:
            path = os.path.join(run_dir, "eval", f"{report}.json")
            if not os.path.isfile(path):
                raise FileNotFoundError(f"{run_dir}: no eval/{report}.json (run eval.py on it first)")
            reports[run_dir] = json.load(open(path))
        return reports[run_dir]

    def episodes(run_dir, method):
        rows = [e for e in load(run_dir)["episodes"] if e["method"] == method]
        if not rows:
            raise ValueError(f"{run_dir}: eval/{report}.json has no episodes of method {method!r}")
        return {m: np.array([e[m] for e in rows], float) for m in ("success", "spl")}, len(rows)

    lines = ["| agent | seeds | episodes | SR % (95 % CI) | SPL % (95 % CI) |", "| --- | --- | --- | --- | --- |"]
    first = next(iter(runs.values()))[0]
    rows = [(label, dirs, next(m for m in load(dirs[0])["methods"] if m not in ("random", "forward")))
            for label, dirs in runs.items()]
    rows += [(m, [first], m) for m in ("random", "forward") if m in load(first)["methods"]]
    for label, dirs, method in rows:
        eps = [episodes(d, method) for d in dirs]
        cells = []
        for m in ("success", "spl"):
            mean, lo, hi = bootstrap_interval([e[m] for e, _ in eps])
            cells.append(f"{mean:.1f} ({lo:.1f}-{hi:.1f})")
        lines.append(f"| {label} | {len(dirs)} | {sum(n for _, n in eps)} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", help="run folders (each with metrics.csv)")
    p.add_argument("--labels", nargs="+", help="one label per run (default: folder names); equal labels are seeds")
    p.add_argument("--out", required=True, help="PNG path")
    p.add_argument("--window", type=float, default=20_000, help="moving-average window in env steps")
    p.add_argument("--title", default="")
    p.add_argument("--eval", default="", metavar="REPORT",
                   help="also print SR/SPL with 95 %% intervals from each run's eval/REPORT.json, e.g. imagenav-image")
    args = p.parse_args(argv)
    labels = args.labels or [os.path.basename(os.path.normpath(r)) for r in args.runs]
    if len(labels) != len(args.runs):
        p.error(f"--labels: {len(labels)} labels for {len(args.runs)} runs")
    folders = defaultdict(list)
    for label, run in zip(labels, args.runs):
        folders[label].append(run)
    summary = plot({k: [read_metrics(r) for r in v] for k, v in folders.items()}, args.out, args.window, args.title)
    print(f"{'label':28s} {'success %':>10s} {'SPL %':>8s} {'ep. length':>10s}   (last {args.window:.0f} steps)")
    for label, s in summary.items():
        print(f"{label:28s} {s['episode/success']:>10.1f} {s['episode/spl']:>8.1f} {s['episode/num_steps']:>10.1f}")
    print(f"wrote {args.out}")
    if args.eval:
        print(eval_table(dict(folders), args.eval))
    return summary


if __name__ == "__main__":
    main()
