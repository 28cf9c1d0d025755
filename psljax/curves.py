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


def read_metrics(run_dir: str, start: float = 0.0) -> dict:
    """metrics.csv of a run -> {column: float array}, env_steps moved on by `start` (a run begun with
    init_from counts from 0); FileNotFoundError naming the run."""
    path = os.path.join(run_dir, "metrics.csv")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{run_dir}: no metrics.csv (not a train.py run folder?)")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    m = {k: np.array([float(r[k]) if r[k] not in ("", None) else np.nan for r in rows]) for k in rows[0]}
    return {**m, "env_steps": m["env_steps"] + start}


def smooth(steps: np.ndarray, values: np.ndarray, window: float, grid: np.ndarray) -> np.ndarray:
    """Mean of the finite `values` whose step lies in (g - window, g] for each grid point g."""
    out = np.full(grid.shape, np.nan)
    for i, g in enumerate(grid):
        sel = (steps > g - window) & (steps <= g) & np.isfinite(values)
        if sel.any():
            out[i] = values[sel].mean()
    return out


def covered(steps: np.ndarray, window: float, grid: np.ndarray, curve: np.ndarray) -> np.ndarray:
    """`curve` with NaN at the grid points whose window the run does not fill: past its last row,
    or reaching back before its first (a run that starts late, `--start`), where a mean over the
    few rows left would draw a spike."""
    spacing = np.median(np.diff(steps)) if steps.size > 1 else 0.0
    inside = (grid <= steps[-1]) & (grid - window >= steps[0] - spacing - 1e-6)
    return np.where(inside, curve, np.nan)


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
            curves = np.stack([covered(m["env_steps"], window, grid, smooth(m["env_steps"], m[col], window, grid))
                               for m in ms]) * scale
            drawn = np.isfinite(curves).any(0)          # grid points that some seed's window fills
            mean, low, high = (np.full(grid.shape, np.nan) for _ in range(3))
            mean[drawn], low[drawn], high[drawn] = (f(curves[:, drawn], 0) for f in (np.nanmean, np.nanmin, np.nanmax))
            line, = ax.plot(grid, mean, label=f"{label} ({len(ms)} seed{'s' * (len(ms) > 1)})")
            if len(ms) > 1:
                ax.fill_between(grid, low, high, color=line.get_color(), alpha=0.2)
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


def eval_table(runs: dict[str, list[str]], report: str) -> str:
    """Markdown rows of SR and SPL with 95 % intervals from each run's eval/<report>.json (eval.py),
    one row per label (its runs are seeds), plus the random and forward-only rows of the first run.
    The intervals are `psljax.results`' two-way bootstrap over (training x evaluation) seeds and
    episodes, as in docs/RESULTS.md."""
    import json

    from psljax import results

    def methods(run_dir):
        path = os.path.join(run_dir, "eval", f"{report}.json")
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{run_dir}: no eval/{report}.json (run eval.py on it first)")
        return list(json.load(open(path))["methods"])

    lines = ["| agent | seeds | episodes | SR % (95 % CI) | SPL % (95 % CI) |", "| --- | --- | --- | --- | --- |"]
    first = next(iter(runs.values()))[0]
    rows = [(label, dirs, next(m for m in methods(dirs[0]) if m not in ("random", "forward")))
            for label, dirs in runs.items()]
    rows += [(m, [first], m) for m in ("random", "forward") if m in methods(first)]
    for label, dirs, method in rows:
        data = results.read_episodes(dirs, report, method)
        cells = ["{:.1f} ({:.1f}-{:.1f})".format(*results.bootstrap_ci(data[m])) for m in ("success", "spl")]
        lines.append(f"| {label} | {len(dirs)} | {data['success'].size} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", help="run folders (each with metrics.csv)")
    p.add_argument("--labels", nargs="+", help="one label per run (default: folder names); equal labels are seeds")
    p.add_argument("--out", required=True, help="PNG path")
    p.add_argument("--window", type=float, default=20_000, help="moving-average window in env steps")
    p.add_argument("--title", default="")
    p.add_argument("--start", nargs="+", type=float, metavar="STEPS",
                   help="one per run: the env steps its curve starts at (0; a run begun with init_from starts where "
                        "its source ended)")
    p.add_argument("--eval", default="", metavar="REPORT",
                   help="also print SR/SPL with 95 %% intervals from each run's eval/REPORT.json, e.g. imagenav-image")
    args = p.parse_args(argv)
    labels = args.labels or [os.path.basename(os.path.normpath(r)) for r in args.runs]
    if len(labels) != len(args.runs):
        p.error(f"--labels: {len(labels)} labels for {len(args.runs)} runs")
    starts = args.start or [0.0] * len(args.runs)
    if len(starts) != len(args.runs):
        p.error(f"--start: {len(starts)} values for {len(args.runs)} runs")
    folders, metrics = defaultdict(list), defaultdict(list)
    for label, run, start in zip(labels, args.runs, starts):
        folders[label].append(run)
        metrics[label].append(read_metrics(run, start))
    summary = plot(dict(metrics), args.out, args.window, args.title)
    print(f"{'label':28s} {'success %':>10s} {'SPL %':>8s} {'ep. length':>10s}   (last {args.window:.0f} steps)")
    for label, s in summary.items():
        print(f"{label:28s} {s['episode/success']:>10.1f} {s['episode/spl']:>8.1f} {s['episode/num_steps']:>10.1f}")
    print(f"wrote {args.out}")
    if args.eval:
        print(eval_table(dict(folders), args.eval))
    return summary


if __name__ == "__main__":
    main()
