"""Results over training seeds, with intervals: the tables of docs/RESULTS.md and the model cards.

Each run folder's eval report `eval/<task>-<goal_mode>.json` (written by eval.py) holds one row
per (method, evaluation seed, episode) under "episodes". Runs of one recipe that differ in their training seed, all
evaluated on the same episodes, stack into a matrix (R rows = runs x evaluation seeds, E episodes).
The figure is its mean; its 95 % interval comes from a two-way bootstrap: rows (seeds) and
episodes are resampled with replacement, independently, and the interval is the 2.5th and 97.5th
percentile of the resampled means. Per-category rows use the episodes of that category.

  python -m psljax.results --task objectnav-sei runs/psl-s0 runs/psl-s1 runs/psl-s2
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Sequence

import numpy as np

from envs.cli import cli

PERCENT = ("success", "spl", "soft_spl")


def bootstrap_ci(values: np.ndarray, num_samples: int = 2000, seed: int = 0,
                 level: float = 0.95) -> tuple[float, float, float]:
    """(mean, low, high) of values (R, E): the mean over all cells and the `level` interval of a
    two-way bootstrap over rows (seeds) and columns (episodes)."""
    v = np.asarray(values, np.float64)
    if v.ndim != 2 or 0 in v.shape:
        raise ValueError(f"bootstrap_ci: values must be (seeds, episodes) with both > 0, got shape {v.shape}")
    rng = np.random.default_rng(seed)
    r, e = v.shape
    rows = rng.integers(0, r, (num_samples, r))
    cols = rng.integers(0, e, (num_samples, e))
    # mean of v[rows][:, cols] = mean over the chosen rows of each row's mean over the chosen columns
    col_counts = np.stack([np.bincount(c, minlength=e) for c in cols]) / e           # (B, E)
    row_means = col_counts @ v.T                                                      # (B, R)
    means = np.take_along_axis(row_means, rows, axis=1).mean(1)
    a = (1 - level) / 2
    low, high = np.quantile(means, [a, 1 - a])
    return float(v.mean()), float(low), float(high)


def auc(score: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve: P(score of a positive row > score of a negative one), ties counted
    half (the Mann-Whitney U over the pair count); score (N,), positive (N,) bool; 0.5 is no cue."""
    from scipy.stats import mannwhitneyu
    positive = np.asarray(positive, bool)
    if positive.all() or not positive.any():
        raise ValueError(f"auc: needs positive and negative rows, got {positive.sum()} of {positive.size} positive")
    return float(mannwhitneyu(score[positive], score[~positive]).statistic / (positive.sum() * (~positive).sum()))


def episode_key(ep: dict) -> tuple[str, str]:
    """An episode row's identity across reports: (episode id, scene id; '' in reports without it)."""
    return str(ep["episode_id"]), str(ep.get("scene_id", ""))


def read_episodes(run_dirs: Sequence[str], task_mode: str, method: str | None = None) -> dict:
    """{'ids': episode ids (E,), 'episodes': their `episode_key`s, 'category': (E,), metric: (R, E),
    and the reports' 'max_steps' and 'success_distance' where they hold them} for `method`
    (default: the run's own agent, the first method of each file) of every run's
    eval/<task_mode>.json report; ValueError naming the file whose episodes or limits differ."""
    rows, ids, cats, limits = {}, None, None, {}
    for run in run_dirs:
        path = os.path.join(run, "eval", f"{task_mode}.json")
        if not os.path.exists(path):
            raise FileNotFoundError(f"{path}: no such file (run `python eval.py --run {run} --task ...` first)")
        with open(path) as f:
            report = json.load(f)
        lines = report["episodes"]
        for key in ("max_steps", "success_distance"):
            if key in report and limits.setdefault(key, report[key]) != report[key]:
                raise ValueError(f"{path}: {key} = {report[key]}, but {run_dirs[0]} has {limits[key]}: "
                                 "every run must be evaluated alike")
        name = method or (lines[0]["method"] if lines else None)
        by_seed: dict[int, list] = {}
        for ep in lines:
            if ep["method"] == name:
                by_seed.setdefault(int(ep["seed"]), []).append(ep)
        if not by_seed:
            raise ValueError(f"{path}: no episodes of method {name!r}")
        for seed, eps in sorted(by_seed.items()):
            these = [episode_key(ep) for ep in eps]
            if ids is None:
                ids, cats = these, [ep.get("category") for ep in eps]
            elif these != ids:
                raise ValueError(f"{path} (seed {seed}): its episodes are not those of {run_dirs[0]}: "
                                 "every run must be evaluated on the same dataset")
            for m in PERCENT + ("distance_to_goal", "num_steps"):
                rows.setdefault(m, []).append([float(ep[m]) * (100.0 if m in PERCENT else 1.0) for ep in eps])
            if all("start_distance" in ep for ep in eps):  # reports before 2026-12-22 lack it
                rows.setdefault("start_distance", []).append([float(ep["start_distance"]) for ep in eps])
    if len(rows.get("start_distance", ())) != len(rows["success"]):  # some reports lack it: none have it
        rows.pop("start_distance", None)
    return {"ids": np.array([i for i, _ in ids]), "episodes": ids, "category": np.array(cats, dtype=object),
            **limits, **{m: np.array(v) for m, v in rows.items()}}


NEAR_MISS_M = 1.0  # a wrong STOP this far (m) beyond the success distance counts as a near miss


def outcomes(data: dict) -> dict[str, np.ndarray]:
    """How each episode ends, as (R, E) indicators in percent: 'success'; a STOP that fails,
    within NEAR_MISS_M of the success distance and (where the reports hold start distances) nearer
    the goal than the start ('near miss'), or else ('wrong STOP'); and 'time-out' (max_steps
    actions without success). An episode that ends with its last allowed action counts as a
    time-out. Needs reports with max_steps and success_distance."""
    if "max_steps" not in data or "success_distance" not in data:
        raise ValueError("outcomes: the eval reports hold no max_steps / success_distance (re-run eval.py)")
    success = data["success"] > 0
    stopped = data["num_steps"] < data["max_steps"]
    near = data["distance_to_goal"] <= data["success_distance"] + NEAR_MISS_M
    if "start_distance" in data:
        near &= data["distance_to_goal"] < data["start_distance"]
    cases = {"success": success, "near miss": ~success & stopped & near, "wrong STOP": ~success & stopped & ~near,
             "time-out": ~success & ~stopped}
    return {k: 100.0 * v for k, v in cases.items()}


def outcome_table(data: dict) -> str:
    """Markdown: the share of episodes (95 % CI) that ends each way (`outcomes`)."""
    progress = (" and nearer than the start" if "start_distance" in data else
                "; the reports hold no start distances, so a STOP near the start can count")
    lines = [f"| how the episode ends (near miss: within {NEAR_MISS_M:g} m of the {data.get('success_distance')} m "
             f"success distance{progress}) | % of episodes (95 % CI) |", "| --- | --- |"]
    for name, v in outcomes(data).items():
        mean, lo, hi = bootstrap_ci(v)
        lines.append(f"| {name} | {mean:.1f} ({lo:.1f}-{hi:.1f}) |")
    return "\n".join(lines)


def distance_table(data: dict, width: float = 0.5, metrics: Sequence[str] = ("success", "spl")) -> str:
    """Markdown: mean (95 % CI) of `metrics` (percent) over the episodes whose start distance
    (geodesic, m) lies in each bin [lo, lo + width), from the nearest start down; needs reports
    with start distances."""
    if "start_distance" not in data:
        raise ValueError("distance_table: the eval reports hold no start distances (re-run eval.py)")
    if not width > 0:
        raise ValueError(f"distance_table: width = {width}: must be > 0 m")
    start = data["start_distance"][0]  # the same episodes in every row
    first = np.floor(start.min() / width) * width
    lines = ["| start distance (m) | episodes | " + " | ".join(f"{m} % (95 % CI)" for m in metrics) + " |",
             "| --- | --- | " + " | ".join("---" for _ in metrics) + " |"]
    for k in range(int((start.max() - first) // width) + 1):
        lo = first + k * width
        mask = (start >= lo) & (start < lo + width)
        if not mask.any():
            continue
        cells = [("%.1f (%.1f-%.1f)" % bootstrap_ci(data[m][:, mask])) for m in metrics]
        lines.append(f"| {lo:.2f}-{lo + width:.2f} | {int(mask.sum())} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def table(data: dict, metrics: Sequence[str] = ("success", "spl"), per_category: bool = True) -> str:
    """Markdown: overall and per-category mean (95 % CI) of `metrics` (percent)."""
    lines = ["| rows | episodes | " + " | ".join(f"{m} % (95 % CI)" for m in metrics) + " |",
             "| --- | --- | " + " | ".join("---" for _ in metrics) + " |"]

    def row(label, mask):
        cells = []
        for m in metrics:
            mean, lo, hi = bootstrap_ci(data[m][:, mask])
            cells.append(f"{mean:.1f} ({lo:.1f}-{hi:.1f})")
        lines.append(f"| {label} | {int(mask.sum())} | " + " | ".join(cells) + " |")
    row(f"all ({data['success'].shape[0]} (run, evaluation seed) rows)", np.ones(len(data["ids"]), bool))
    cats = data["category"]
    if per_category and any(c is not None for c in cats):
        for c in sorted({c for c in cats if c is not None}):
            row(c, cats == c)
    return "\n".join(lines)


@cli
def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m psljax.results", description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", help="run folders of one recipe (training seeds), evaluated alike")
    p.add_argument("--task", required=True, help="<task>-<goal_mode>, e.g. objectnav-sei or imagenav-image")
    p.add_argument("--method", default=None, help="row of the eval files (default: the run's agent)")
    p.add_argument("--outcomes", action="store_true", help="also how the episodes end: success, near miss, "
                                                            "wrong STOP, time-out")
    p.add_argument("--by-distance", type=float, default=0.0, metavar="M",
                   help="also success and SPL by start distance, in bins M m wide")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    data = read_episodes(args.runs, args.task, args.method)
    out = table(data) + ("\n\n" + outcome_table(data) if args.outcomes else "")
    if args.by_distance:
        out += "\n\n" + distance_table(data, args.by_distance)
    print(out)
    return out


if __name__ == "__main__":
    main()
