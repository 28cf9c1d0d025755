"""psljax.results: the two-way bootstrap over seeds and episodes, and reading eval reports."""
import json

import chex
import numpy as np
import pytest

from psljax import results


def test_bootstrap_ci_mean_and_limits():
    mean, lo, hi = results.bootstrap_ci(np.full((3, 50), 7.0))
    assert (mean, lo, hi) == pytest.approx((7.0, 7.0, 7.0))
    with pytest.raises(ValueError, match="shape"):
        results.bootstrap_ci(np.zeros((0, 4)))


def test_bootstrap_ci_matches_a_resampling_loop():
    """The vectorised resampling equals the plain loop: pick rows and columns, take the mean."""
    rng = np.random.default_rng(3)
    v = rng.random((4, 30)) * 100
    mean, lo, hi = results.bootstrap_ci(v, num_samples=500, seed=5)
    loop_rng = np.random.default_rng(5)
    rows, cols = loop_rng.integers(0, 4, (500, 4)), loop_rng.integers(0, 30, (500, 30))
    means = [v[r][:, c].mean() for r, c in zip(rows, cols)]
    assert mean == pytest.approx(v.mean())
    assert (lo, hi) == pytest.approx(tuple(np.quantile(means, [0.025, 0.975])))


def test_bootstrap_ci_covers_a_bernoulli_rate():
    """Independent Bernoulli(0.3) cells: the interval holds 0.3 and is about as wide as the
    binomial normal approximation (seeds and episodes carry no structure here)."""
    v = (np.random.default_rng(0).random((3, 400)) < 0.3) * 100.0
    mean, lo, hi = results.bootstrap_ci(v)
    assert lo < 30 < hi
    approx = 2 * 1.96 * np.sqrt(0.3 * 0.7 / v.size) * 100
    assert 0.7 * approx < hi - lo < 1.6 * approx


def write_report(run, episodes):
    (run / "eval").mkdir(parents=True)
    (run / "eval" / "objectnav-sei.json").write_text(json.dumps({"episodes": episodes}))


def ep(method, seed, i, success, cat):
    return {"method": method, "seed": seed, "episode_id": str(i), "category": cat, "success": success,
            "spl": success * 0.5, "soft_spl": 0.1, "distance_to_goal": 1.0, "num_steps": 10.0}


def test_read_runs_and_table(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    write_report(a, [ep("psl", s, i, float(i % 2), "bed" if i < 2 else "sofa") for s in (0, 1) for i in range(4)]
                 + [ep("random", 0, i, 0.0, "bed") for i in range(4)])
    write_report(b, [ep("psl", 0, i, 1.0, "bed" if i < 2 else "sofa") for i in range(4)])
    data = results.read_episodes([str(a), str(b)], "objectnav-sei")
    chex.assert_shape(data["success"], (3, 4))
    assert data["success"].mean() == pytest.approx(100 * 8 / 12)
    out = results.main([str(a), str(b), "--task", "objectnav-sei"])
    assert "| all (3 (run, evaluation seed) rows) | 4 | 66.7" in out and "| bed | 2 |" in out and "| sofa | 2 |" in out
    assert "0.0 (0.0-0.0)" in results.table(results.read_episodes([str(a)], "objectnav-sei", "random"))
    c = tmp_path / "c"
    write_report(c, [ep("psl", 0, i + 10, 1.0, "bed") for i in range(4)])
    with pytest.raises(ValueError, match="not those of"):
        results.read_episodes([str(a), str(c)], "objectnav-sei")
    with pytest.raises(FileNotFoundError, match="python eval.py --run"):
        results.read_episodes([str(tmp_path / "none")], "objectnav-sei")


def test_paper_report_rows_fill_from_runs_and_say_not_run(tmp_path):
    """Table 4's 'psl' row stacks its seed folders like psljax.results; rows without runs, and
    tasks a run was not evaluated on, print 'not run'."""
    from psljax import paper_report
    for seed in (0, 1):
        run = tmp_path / f"psl-s{seed}"
        write_report(run, [ep("psl", 0, i, float(i < 3), "bed") for i in range(4)])
        (run / "eval" / "objectnav-sei.json").rename(run / "eval" / "instancenav_text-sei.json")
    runs = paper_report.row_runs(str(tmp_path), "psl")
    assert [p.rsplit("/", 1)[1] for p in runs] == ["psl-s0", "psl-s1"]
    text, (mean, lo, hi) = paper_report.cell(runs, "instancenav_text-sei", "success")
    assert mean == pytest.approx(75.0) and lo <= mean <= hi and text.endswith("2 training seeds")
    assert paper_report.cell(runs, "objectnav-sei", "success") == ("not run", None)
    cats = paper_report.per_category(runs, "instancenav_text-sei", "By category")
    assert cats[1] == "By category:" and "| bed | 4 | 75.0 (" in cats[3]  # both seeds' rows of the 4 episodes
    assert paper_report.per_category(runs, "objectnav-sei", "By category") == []
    t5 = paper_report.table5({"psl": runs, "zson": []}).splitlines()
    assert t5[-1].startswith("| PSL | SEI (Eq. 3 over the support bank) | the run's own") and "| 75.0 (" in t5[-1]
    assert t5[2].startswith("| ZSON | SEI (Eq. 3 over the support bank) | the run's own (lambda 0.8, training goal "
                            "views) | - | not run | not run | 12.4 / 6.6 |")  # no instance bank named: no IIN rows
    assert any(x.startswith("| PSL | raw text embedding (no SEI) | - | - | not run |") for x in t5)
    t4 = paper_report.table4(paper_report.table4_runs(str(tmp_path)))
    assert t4.count("not run") == 5 * 6 + 4  # five rows with no runs, and psl without its 2 other tasks
    assert "| gvs_prr | - | x | x | not run | not run | 10.8 / - | not run | not run | - |" in t4  # SR alone quoted
    shipped = tmp_path / "shipped"  # a run folder outside --runs, named for the zson row
    write_report(shipped, [ep("zson", 0, i, 0.0, "bed") for i in range(4)])
    rows4 = paper_report.table4_runs(str(tmp_path), [f"zson={shipped}"])
    assert rows4["zson"] == [str(shipped)] and rows4["psl"] == runs
    assert "| zson | - | - | - | not run | not run | 12.7 / 6.5 | not run | not run | 10.6 / 6.5 | 0.0 (" in \
        paper_report.table4(rows4)
    with pytest.raises(ValueError, match="row one of"):
        paper_report.table4_runs(str(tmp_path), [f"zsn={shipped}"])
    with pytest.raises(FileNotFoundError, match="no run folder"):
        paper_report.table4_runs(str(tmp_path), [f"zson={tmp_path / 'none'}"])
    (tmp_path / "psl-s0" / "eval" / "instancenav_text-sei.json").rename(
        tmp_path / "psl-s0" / "eval" / "objectnav-sei-bank-random1k.json")
    rows = paper_report.banks(runs).splitlines()
    assert rows[2].startswith("| the run's own") and rows[2].endswith("| not run | not run |")
    assert rows[3].startswith("| random1k | - | not run | not run | 75.0 (")  # one seed: its bootstrap is over episodes
    big = tmp_path / "psl-s1" / "eval" / "objectnav-sei-bank-big.json"  # a bank too large to ship: its report's count
    big.write_text(json.dumps({"episodes": [ep("psl", 0, i, 1.0, "bed") for i in range(4)], "support_bank_members": 7}))
    assert paper_report.banks(runs).splitlines()[3].startswith("| big | 7 | not run | not run | 100.0 (")
    own = tmp_path / "psl-s1" / "eval" / "instancenav_text-sei.json"  # the own bank's count, from its SEI report
    own.write_text(json.dumps({**json.loads(own.read_text()), "support_bank_members": 5}))
    assert paper_report.banks(runs).splitlines()[2].startswith("| the run's own (lambda 0.8, training goal views) | 5 |")
    lines = paper_report.claims(rows4, runs, ["random1k", "big"], "big").splitlines()
    assert "- A larger support bank lifts InstanceNav text goals: big (7 members) over random1k (-) (SR): **not run**." in lines
    assert any(x.startswith("- A larger support bank lifts ObjectNav goals: big (7 members) over random1k (-) (SR): "
                            "**inconclusive**: 100.0") for x in lines)  # 100 % against 75 % on 4 episodes
    assert any(x.startswith("- The PSL run's own training bank beats the instance images big on ObjectNav goals (SR): "
                            "**not run**") for x in lines)  # the runs have no objectnav-sei report left


def test_paper_report_reads_each_row_in_its_methods_protocol(tmp_path):
    """A ZSON run (config agent.kind 'zson') fills its text columns from its raw-text reports, as
    eval.py evaluates it by default; a PSL run from SEI. A row mixing the two methods, and a claim
    over reports of other episodes, are errors rather than numbers."""
    from psljax import paper_report
    zson, psl = tmp_path / "zson-s0", tmp_path / "psl-s0"
    write_report(zson, [ep("zson", 0, i, float(i == 0), "bed") for i in range(4)])
    (zson / "eval" / "objectnav-sei.json").rename(zson / "eval" / "objectnav-text.json")
    (zson / "config.json").write_text(json.dumps({"agent": {"kind": "zson"}}))
    write_report(psl, [ep("psl", 0, i, 1.0, "bed") for i in range(4)])
    rows = paper_report.table4_runs(str(tmp_path))
    assert paper_report.method_report(rows["zson"], "objectnav") == "objectnav-text"
    assert paper_report.method_report(rows["psl"], "objectnav", "-unseen") == "objectnav-sei-unseen"
    assert paper_report.method_report(rows["zson"], "instancenav_image") == "instancenav_image-image"
    table = paper_report.table4(rows)
    assert "| zson | - | - | - | not run | not run | 12.7 / 6.5 | not run | not run | 10.6 / 6.5 | 25.0 (" in table
    line = paper_report.claims(rows, rows["psl"]).splitlines()[2]
    assert line.startswith("- PSL beats ZSON on ObjectNav (SR): **reproduced**: 100.0") and "difference +75.0" in line
    spm = tmp_path / "spm-s0"  # the PSL agent without GVS and PRR: its text goals through SEI too
    write_report(spm, [ep("psl", 0, i, float(i < 2), "bed") for i in range(4)])
    lines = paper_report.claims(paper_report.table4_runs(str(tmp_path)), rows["psl"]).splitlines()
    assert any(x.startswith("- SPM alone adds to ZSON on ObjectNav (SR): **inconclusive**: 50.0") for x in lines)
    assert any(x.startswith("- GVS and PRR add to SPM on ObjectNav (SR): **inconclusive**: 100.0") for x in lines)
    assert "- GVS and PRR add to SPM on ZSIN-image (SR): **not run**." in lines
    assert "- GVS and PRR without SPM fall below ZSON on ZSIN-image (SR; the paper's text: 12.7 against 10.8): " \
           "**not run**." in lines and "- SPM adds to GVS and PRR on ObjectNav (SR): **not run**." in lines
    with pytest.raises(ValueError, match="agent kinds"):
        paper_report.method_report([str(zson), str(psl)], "objectnav")
    report = psl / "eval" / "objectnav-sei.json"  # the same ids in other scenes: another dataset
    report.write_text(json.dumps({"episodes": [{**ep("psl", 0, i, 1.0, "bed"), "scene_id": 7} for i in range(4)]}))
    with pytest.raises(ValueError, match="hold other episodes"):
        paper_report.claims(rows, rows["psl"])


def test_unseen_table_takes_the_random_floor_from_the_runs_evaluated_with_it(tmp_path):
    """Supp. Table IV's random column: seeds evaluated with --no-baselines do not hide the floor of
    the one that was evaluated with baselines (its random episodes alone: 1 of 4 found)."""
    from psljax import paper_report
    for seed in (0, 1):
        run = tmp_path / f"psl-s{seed}"
        write_report(run, [ep("psl", 0, i, 1.0, "bed") for i in range(4)])
        floor = [ep("random", 0, i, float(i == 0), "lamp") for i in range(4)] if seed == 0 else []
        (run / "eval" / "objectnav-sei-unseen.json").write_text(json.dumps(
            {"episodes": [ep("psl", 0, i, float(i < 2), "lamp") for i in range(4)] + floor}))
    rows = paper_report.table4_runs(str(tmp_path))
    line = [x for x in paper_report.unseen(rows).splitlines() if x.startswith("| PSL | categories outside")][0]
    assert "| 50.0 (" in line and "| 25.0 (" in line, line
    assert "| PSL | the 6 GVS categories | 100.0 (" in paper_report.unseen(rows)  # no random there: "-"
    assert [x for x in paper_report.unseen(rows).splitlines() if x.startswith("| PSL | the 6")][0].split(" | ")[4] == "-"


def test_paper_report_verdicts_follow_the_paired_interval():
    from psljax import paper_report
    rng = np.random.default_rng(1)
    worse = (rng.random((3, 200)) < 0.2) * 100.0
    better = np.maximum(worse, (rng.random((3, 200)) < 0.3) * 100.0)  # the same episodes, never worse
    assert "**reproduced**" in paper_report.verdict("c", better, worse)
    assert "**reversed**" in paper_report.verdict("c", worse, better)
    assert "**inconclusive**" in paper_report.verdict("c", worse, worse.copy())
    assert "**not run**" in paper_report.verdict("c", None, worse)
    assert "unpaired" in paper_report.verdict("c", better[:2], worse)
    assert "**reproduced**" in paper_report.verdict_share("s", [0.6, 0.3], [1000, 1000])
    assert "**inconclusive**" in paper_report.verdict_share("s", [0.30, 0.29], [100, 100])


def test_outcomes_split_every_episode_once(tmp_path):
    """Each episode ends one way: success, a failed STOP near the goal or far from it, or a time-out
    (a plain loop over the episodes is the reference)."""
    rng = np.random.default_rng(3)
    eps = [{"method": "psl", "seed": s, "episode_id": str(i), "category": None, "success": float(rng.random() < 0.3),
            "spl": 0.0, "soft_spl": 0.0, "distance_to_goal": float(rng.uniform(0, 4)),
            "num_steps": float(rng.choice([12, 40, 64])), "collisions": 0.0, "start_distance": float(rng.uniform(1, 3))}
           for s in (0, 1) for i in range(50)]
    (tmp_path / "eval").mkdir()
    (tmp_path / "eval" / "imagenav-image.json").write_text(
        json.dumps({"episodes": eps, "max_steps": 64, "success_distance": 1.0}))
    data = results.read_episodes([str(tmp_path)], "imagenav-image")
    got = {k: v.sum() / 100 for k, v in results.outcomes(data).items()}
    want = {"success": 0, "near miss": 0, "wrong STOP": 0, "time-out": 0}
    for e in eps:
        if e["success"]:
            want["success"] += 1
        elif e["num_steps"] >= 64:
            want["time-out"] += 1
        else:
            near = e["distance_to_goal"] <= 2.0 and e["distance_to_goal"] < e["start_distance"]
            want["near miss" if near else "wrong STOP"] += 1
    assert got == pytest.approx(want) and sum(want.values()) == len(eps)
    for e in eps:  # a report without start distances: any failed STOP within 2 m is a near miss
        del e["start_distance"]
    (tmp_path / "eval" / "imagenav-image.json").write_text(
        json.dumps({"episodes": eps, "max_steps": 64, "success_distance": 1.0}))
    old = results.outcomes(results.read_episodes([str(tmp_path)], "imagenav-image"))
    assert old["near miss"].sum() / 100 == sum(not e["success"] and e["num_steps"] < 64 and e["distance_to_goal"] <= 2.0
                                               for e in eps)
    newer = tmp_path / "newer"  # one report with start distances beside one without: neither's are used
    (newer / "eval").mkdir(parents=True)
    (newer / "eval" / "imagenav-image.json").write_text(json.dumps(
        {"episodes": [dict(e, start_distance=9.0) for e in eps], "max_steps": 64, "success_distance": 1.0}))
    mixed = results.read_episodes([str(tmp_path), str(newer)], "imagenav-image")
    assert "start_distance" not in mixed and results.outcomes(mixed)["near miss"].shape == (4, 50)
    assert "| time-out | " in results.main([str(tmp_path), "--task", "imagenav-image", "--outcomes"])
    other = tmp_path / "other"
    (other / "eval").mkdir(parents=True)
    (other / "eval" / "imagenav-image.json").write_text(json.dumps({"episodes": eps, "max_steps": 32}))
    with pytest.raises(ValueError, match="max_steps = 32"):
        results.read_episodes([str(tmp_path), str(other)], "imagenav-image")


def test_distance_table_bins_episodes_by_start_distance(tmp_path):
    """Success by start distance: each bin's episode count and mean equal a plain loop's."""
    rng = np.random.default_rng(4)
    starts = rng.uniform(1, 3, 40)
    eps = [{"method": "psl", "seed": s, "episode_id": str(i), "category": None, "success": float(rng.random() < 0.4),
            "spl": 0.0, "soft_spl": 0.0, "distance_to_goal": 1.0, "num_steps": 10.0, "start_distance": float(starts[i])}
           for s in (0, 1) for i in range(40)]
    (tmp_path / "eval").mkdir()
    (tmp_path / "eval" / "imagenav-image.json").write_text(json.dumps({"episodes": eps}))
    out = results.main([str(tmp_path), "--task", "imagenav-image", "--by-distance", "0.5"])
    for lo in (1.0, 1.5, 2.0, 2.5):
        inside = [e for e in eps if lo <= e["start_distance"] < lo + 0.5]
        mean = 100 * sum(e["success"] for e in inside) / len(inside)
        assert f"| {lo:.2f}-{lo + 0.5:.2f} | {len(inside) // 2} | {mean:.1f} (" in out
    data = results.read_episodes([str(tmp_path)], "imagenav-image")
    with pytest.raises(ValueError, match="width"):
        results.distance_table(data, 0.0)
    data.pop("start_distance")
    with pytest.raises(ValueError, match="start distances"):
        results.distance_table(data)


def test_auc_matches_a_pair_count_and_refuses_one_class():
    """results.auc against a double loop over (positive, negative) pairs, ties counted half."""
    rng = np.random.default_rng(0)
    score, positive = rng.integers(0, 5, 40).astype(float), rng.random(40) < 0.4
    pairs = [1.0 if a > b else 0.5 if a == b else 0.0 for a in score[positive] for b in score[~positive]]
    assert results.auc(score, positive) == pytest.approx(np.mean(pairs))
    with pytest.raises(ValueError, match="positive and negative"):
        results.auc(score, np.ones(40, bool))
