"""psljax.curves: moving averages against a plain loop, the plot, and the eval table with its intervals."""
import csv
import json
import os

import numpy as np
import pytest

from psljax import curves


def _run(tmp_path, name, success, seed=0, agent="psl"):
    """A run folder with metrics.csv (one row per 512 steps) and an eval report of 100 episodes of
    `agent` and of the random policy."""
    run = tmp_path / name
    os.makedirs(run / "eval")
    with open(run / "metrics.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["env_steps", "episode/success", "episode/spl", "episode/num_steps"])
        for i, s in enumerate(success):
            w.writerow([512 * (i + 1), "" if np.isnan(s) else s, s / 2, 10])
    rng = np.random.default_rng(seed)
    eps = [{"method": m, "seed": 0, "episode_id": str(i), "success": float(v), "spl": float(v) * 0.5,
            "soft_spl": 0.5, "distance_to_goal": 1.0, "num_steps": 10}
           for m, p in ((agent, 0.3), ("random", 0.05)) for i, v in enumerate(rng.random(100) < p)]
    json.dump({"methods": {agent: {}, "random": {}}, "episodes": eps}, open(run / "eval" / "imagenav-image.json", "w"))
    return str(run)


def test_smooth_matches_a_loop():
    rng = np.random.default_rng(0)
    steps = np.arange(1, 101) * 512.0
    values = rng.random(100)
    values[[3, 50]] = np.nan
    grid = np.array([5000.0, 25_600.0, 51_200.0])
    want = [np.nanmean([v for s, v in zip(steps, values) if g - 10_000 < s <= g]) for g in grid]
    np.testing.assert_allclose(curves.smooth(steps, values, 10_000, grid), want)


def test_eval_table_intervals_are_the_two_way_bootstrap(tmp_path):
    """A label's runs stack into a (seeds, episodes) matrix whose two-way bootstrap interval
    (psljax.results, tested against a resampling loop there) is the table's."""
    from psljax import results
    runs = [_run(tmp_path, f"s{seed}", np.full(10, 0.1), seed=seed) for seed in (1, 2)]
    rows = [[100 * e["success"] for e in json.load(open(os.path.join(r, "eval", "imagenav-image.json")))["episodes"]
             if e["method"] == "psl"] for r in runs]
    mean, lo, hi = results.bootstrap_ci(np.array(rows))
    assert f"| two | 2 | 200 | {mean:.1f} ({lo:.1f}-{hi:.1f}) |" in curves.eval_table({"two": runs}, "imagenav-image")


def test_cli_plots_and_tables(tmp_path, capsys):
    a = [_run(tmp_path, f"a{s}", np.linspace(0, 0.4, 40), seed=s) for s in range(2)]
    b = _run(tmp_path, "b", np.full(40, 0.1), seed=5)
    out = tmp_path / "c.png"
    summary = curves.main([*a, b, "--labels", "up", "up", "flat", "--out", str(out), "--window", "4000",
                           "--eval", "imagenav-image"])
    assert out.stat().st_size > 1000
    assert summary["up"]["episode/success"] > 30 and summary["flat"]["episode/success"] == pytest.approx(10)
    text = capsys.readouterr().out
    assert "| up | 2 | 200 |" in text and "| flat | 1 | 100 |" in text and "| random | 1 | 100 |" in text
    with pytest.raises(FileNotFoundError, match="no metrics.csv"):
        curves.read_metrics(str(tmp_path))


def test_start_moves_a_fine_tuned_run_after_its_source(tmp_path, capsys):
    """--start shifts one run's env steps (a run begun with init_from); its own last window, and
    every other column, are unchanged; a count that does not match the runs is refused."""
    run = _run(tmp_path, "tuned", np.linspace(0.1, 0.3, 20))
    plain, moved = curves.read_metrics(run), curves.read_metrics(run, 153_600)
    np.testing.assert_array_equal(moved["env_steps"], plain["env_steps"] + 153_600)
    np.testing.assert_array_equal(moved["episode/success"], plain["episode/success"])
    base = _run(tmp_path, "base", np.full(300, 0.2))
    summary = curves.main([base, run, "--labels", "base", "tuned", "--start", "0", "153600",
                           "--out", str(tmp_path / "p.png"), "--window", "2048"])
    assert summary["tuned"]["episode/success"] == pytest.approx(100 * np.linspace(0.1, 0.3, 20)[16:].mean())
    steps = moved["env_steps"]                       # 512 * (1..20) + 153,600
    grid = np.array([150_000.0, 153_600 + 2048, 153_600 + 4096, steps[-1], steps[-1] + 512])
    drawn = curves.covered(steps, 2048, grid, np.ones(5))
    np.testing.assert_array_equal(np.isfinite(drawn), [False, True, True, True, False])
    with pytest.raises(SystemExit):
        curves.main([base, run, "--start", "0", "--out", str(tmp_path / "q.png")])
    assert "--start: 1 values for 2 runs" in capsys.readouterr().err


def test_runs_of_different_lengths_each_report_their_own_last_window(tmp_path):
    """A run that stops early is summarised over its own last window, not the longest run's."""
    long = _run(tmp_path, "long", np.full(80, 0.2))
    short = _run(tmp_path, "short", np.linspace(0.0, 0.5, 20))
    summary = curves.main([long, short, "--labels", "long", "short", "--out", str(tmp_path / "p.png"),
                           "--window", "2048"])
    # short: rows at 512 * (17..20) steps lie in its last 2048-step window
    assert summary["short"]["episode/success"] == pytest.approx(100 * np.linspace(0.0, 0.5, 20)[16:].mean())
    assert summary["long"]["episode/success"] == pytest.approx(20.0)


def test_eval_table_reads_each_rows_own_agent(tmp_path):
    """A row of another agent kind reads that kind's episodes; a report without them is an error."""
    psl = _run(tmp_path, "psl", np.full(10, 0.1), seed=1)
    sem = _run(tmp_path, "sem", np.full(10, 0.1), seed=2, agent="semantic_only")
    text = curves.eval_table({"psl": [psl], "sem": [sem]}, "imagenav-image")
    episodes = json.load(open(os.path.join(sem, "eval", "imagenav-image.json")))["episodes"]
    want = 100 * np.mean([e["success"] for e in episodes if e["method"] == "semantic_only"])
    assert f"| sem | 1 | 100 | {want:.1f} (" in text
    with pytest.raises(ValueError, match="no episodes of method 'psl'"):
        curves.eval_table({"mixed": [psl, sem]}, "imagenav-image")
