"""docs/RESULTS.md regenerated from runs and stores: the paper's experiments in our world (issue 12).

Runs are folders `<runs>/<row>-s<seed>` (row: a Table 4 row of `configs/ablations.py`, 'psl' for
the full method; seed: the training seed), or run folders named with `--row <row>=<run>` (a shipped
run such as pretrained/navigator), each evaluated with eval.py on the same episodes, so that
`psljax.results` can stack its seeds. A row without runs is printed as "not run", never
dropped. Fig. II comes from two goal-view stores of the same houses and goals, one built with GVS
and one without (`python -m psljax.goal_store build ... [--no-gvs]`).

  python -m psljax.paper_report --runs runs/paper [--row psl=pretrained/navigator] \
      [--size-banks nav1000 nav10000] [--instance-bank iin] --gvs-store gvs.npz --no-gvs-store zson.npz \
      --out docs/RESULTS.md
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import sys

import numpy as np

from envs.cli import cli
from psljax import results

# The paper's figures (SR / SPL, %), HM3D: Table 4 (InstanceNav image, InstanceNav text, ObjectNav)
# and Table 5 (InstanceNav text goals).
TABLE4_TASKS = (("instancenav_image", "ZSIN-image"), ("instancenav_text", "ZSIN-text"), ("objectnav", "ObjectNav"))
TABLE4_PAPER = {
    "zson": ("-", "-", "-", (12.7, 6.5), (10.6, 6.5), (25.5, 12.6)),
    "spm": ("x", "-", "-", (19.5, 7.9), (13.0, 5.6), (33.7, 15.8)),
    "gvs": ("-", "x", "-", (14.8, 7.7), (11.8, 6.1), (30.4, 14.7)),
    "spm_gvs": ("x", "x", "-", (16.5, 6.5), (12.3, 5.7), (35.0, 18.1)),
    "gvs_prr": ("-", "x", "x", (10.8, None), None, None),  # the paper's text quotes its ZSIN-image SR alone
    "psl": ("x", "x", "x", (22.0, 10.7), (16.5, 7.5), (42.4, 19.2)),
}
# Table 5's rows: (the Table 4 row whose agent, goal mode, support bank: None the run's own, "instance"
# --instance-bank; the paper's InstanceNav text SR / SPL). The paper's ZSON agent without SEI is
# Table 4's ZSON row; the nearest-member and PSL-over-IIN rows are ours.
TABLE5_ROWS = (("zson", "sei", "instance", (11.1, 5.4)), ("zson", "sei", None, (12.4, 6.6)),
               ("zson", "text", None, (10.6, 6.5)), ("psl", "text", None, (6.6, 2.7)),
               ("psl", "nearest", None, None), ("psl", "sei", "instance", None), ("psl", "sei", None, (16.5, 7.5)))
TABLE5_LABEL = {"sei": "SEI (Eq. 3 over the support bank)", "text": "raw text embedding (no SEI)",
                "nearest": "nearest bank member"}


def row_runs(root: str, row: str) -> list[str]:
    """The run folders of one row (its training seeds), sorted."""
    return sorted(p for p in glob.glob(os.path.join(root, f"{row}-s*")) if os.path.isdir(p))


def table4_runs(root: str, named: list[str] = ()) -> dict[str, list[str]]:
    """{Table 4 row: its run folders}: those under `root` and those named as '<row>=<run folder>'."""
    rows = {row: row_runs(root, row) for row in TABLE4_PAPER}
    for item in named:
        row, sep, run = item.partition("=")
        if not sep or row not in rows:
            raise ValueError(f"--row {item!r}: give <row>=<run folder>, row one of {sorted(rows)}")
        if not os.path.isdir(run):
            raise FileNotFoundError(f"--row {item!r}: no run folder {run!r}")
        rows[row] = sorted(set(rows[row]) | {run})
    return rows


def evaluated(runs: list[str], task_mode: str) -> list[str]:
    """The runs that have the eval report <run>/eval/<task_mode>.json."""
    return [r for r in runs if os.path.exists(os.path.join(r, "eval", f"{task_mode}.json"))]


def _has_method(run: str, task_mode: str, method: str) -> bool:
    """Whether <run>/eval/<task_mode>.json holds episodes of `method`."""
    with open(os.path.join(run, "eval", f"{task_mode}.json")) as f:
        return any(e["method"] == method for e in json.load(f)["episodes"])


def method_report(runs: list[str], task: str, tag: str = "") -> str:
    """The report name '<task>-<goal mode><tag>' of `task` in the runs' own method's protocol: the
    goal mode eval.py gives their agent kind by default (`tasks.check_task`: the raw text embedding
    for ZSON, SEI otherwise); ValueError when the runs hold more than one method."""
    from psljax.evaluate import run_agent_kind
    from psljax.tasks import check_task
    kinds = {run_agent_kind(r) for r in runs}
    if len(kinds) > 1:
        raise ValueError(f"{runs}: agent kinds {sorted(map(str, kinds))}; the runs of one row hold one method")
    return f"{task}-{check_task(task, None, kinds.pop() if kinds else None)}{tag}"


def episodes(runs: list[str], task_mode: str, metric: str = "success") -> tuple[np.ndarray | None, list | None]:
    """((seed rows, episodes) of `metric` (percent) over the runs that have that evaluation, the
    episodes' keys (`results.episode_key`)); (None, None) if none has it."""
    have = evaluated(runs, task_mode)
    if not have:
        return None, None
    data = results.read_episodes(have, task_mode)
    return data[metric], data["episodes"]


def matrix(runs: list[str], task_mode: str, metric: str = "success") -> np.ndarray | None:
    """(seed rows, episodes) of `metric` (percent) over the runs that have that evaluation; None if none."""
    return episodes(runs, task_mode, metric)[0]


def cell(runs: list[str], task_mode: str, metric: str) -> tuple[str, tuple | None]:
    """('mean (low-high), N training seeds' over the runs' seeds and episodes, (mean, low, high));
    'not run' when no run has that evaluation."""
    have = evaluated(runs, task_mode)
    if not have:
        return "not run", None
    mean, lo, hi = results.bootstrap_ci(matrix(have, task_mode, metric))
    return f"{mean:.1f} ({lo:.1f}-{hi:.1f}), {len(have)} training seed{'s' * (len(have) > 1)}", (mean, lo, hi)


def _paper(v) -> str:
    return "-" if v is None else " / ".join("-" if x is None else f"{x:.1f}" for x in v)


def table4(rows: dict[str, list[str]]) -> str:
    """Table 4 on `rows`; each row's text goals in its method's protocol (`method_report`)."""
    head = ("| row | SPM | GVS | PRR | " + " | ".join(f"{lab} SR (ours) | {lab} SPL (ours) | {lab} paper SR / SPL"
                                                     for _, lab in TABLE4_TASKS) + " |")
    lines = [head, "|" + " --- |" * (4 + 3 * len(TABLE4_TASKS))]
    for row, (spm, gvs, prr, *paper) in TABLE4_PAPER.items():
        runs = rows[row]
        cells = []
        for (task, _), ref in zip(TABLE4_TASKS, paper):
            report = method_report(runs, task)
            cells += [cell(runs, report, "success")[0], cell(runs, report, "spl")[0], _paper(ref)]
        lines.append(f"| {row} | {spm} | {gvs} | {prr} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def table5(rows: dict[str, list[str]], instance_bank: str | None = None) -> str:
    """Table 5 in the paper's layout (TABLE5_ROWS) on the runs of `rows` ('zson' and 'psl'):
    InstanceNav and ObjectNav text goals by agent, goal mode and support bank."""
    lines = ["| agent | goal embedding of the text goal | support bank | members | InstanceNav text SR % | SPL % | "
             "paper SR / SPL | ObjectNav SR % | SPL % |", "|" + " --- |" * 9]
    for row, mode, bank, ref in TABLE5_ROWS:
        stem = instance_bank if bank == "instance" else None
        if bank == "instance" and not stem:
            continue
        runs, tag = rows[row], f"-bank-{stem}" if stem else ""
        support = "-" if mode == "text" else stem or "the run's own (lambda 0.8, training goal views)"
        size = "-" if mode == "text" else _bank_size(runs, stem)
        inst, obj = f"instancenav_text-{mode}{tag}", f"objectnav-{mode}{tag}"
        lines.append(f"| {row.upper()} | {TABLE5_LABEL[mode]} | {support} | {size} | {cell(runs, inst, 'success')[0]} | "
                     f"{cell(runs, inst, 'spl')[0]} | {_paper(ref)} | {cell(runs, obj, 'success')[0]} | "
                     f"{cell(runs, obj, 'spl')[0]} |")
    return "\n".join(lines)


def banks(runs: list[str]) -> str:
    """Table 5's support-set rows and Supp. Fig. VI: SEI over the run's own (lambda-filtered) bank
    and over each bank file it was evaluated with (`eval.py --support-bank`, reports
    <task>-sei-bank-<stem>.json)."""
    stems = sorted({os.path.basename(p).split("-bank-", 1)[1].removesuffix(".json")
                    for r in runs for p in glob.glob(os.path.join(r, "eval", "*-sei-bank-*.json"))})
    lines = ["| support bank (SEI) | members | InstanceNav text SR % | SPL % | ObjectNav SR % | SPL % |",
             "| --- | --- | --- | --- | --- | --- |"]
    for stem in [None] + stems:
        tag = "" if stem is None else f"-bank-{stem}"
        size = _bank_size(runs, stem)
        inst, obj = f"instancenav_text-sei{tag}", f"objectnav-sei{tag}"
        label = "the run's own (lambda 0.8, training goal views)" if stem is None else stem
        lines.append(f"| {label} | {size} | "
                     f"{cell(runs, inst, 'success')[0]} | {cell(runs, inst, 'spl')[0]} | "
                     f"{cell(runs, obj, 'success')[0]} | {cell(runs, obj, 'spl')[0]} |")
    return "\n".join(lines)


def _bank_size(runs: list[str], stem: str | None) -> str:
    """Members of a bank: the run's own support_bank.npz (stem None), else <run>/eval/banks/<stem>.npz
    (where `python -m psljax.goals bank --out` puts a bank small enough to ship), else the count its
    SEI reports recorded (`support_bank_members`), '-' when none of these is there."""
    from psljax.support_bank import SUPPORT_BANK_FILE
    for r in runs:
        path = os.path.join(r, SUPPORT_BANK_FILE) if stem is None else os.path.join(r, "eval", "banks", f"{stem}.npz")
        if os.path.exists(path):
            with np.load(path) as z:
                return str(z["members"].shape[0])
        for report in sorted(glob.glob(os.path.join(r, "eval", "*-sei.json" if stem is None else f"*-sei-bank-{stem}.json"))):
            with open(report) as f:
                members = json.load(f).get("support_bank_members")
            if members is not None:
                return str(members)
    return "-"


UNSEEN_PAPER = {"psl": (18.9, 6.4), "zson": (7.6, 3.6)}  # Supp. Table IV, MP3D, 15 unseen categories


def unseen(rows: dict[str, list[str]]) -> str:
    """Supp. Table IV in our world: ObjectNav of the 'psl' and 'zson' rows' runs, each in its
    method's protocol, on the 6 GVS categories and on the categories outside that list (`eval.py
    --episodes <python -m envs.episodes --categories unseen> --tag unseen`), with the random policy
    on the same episodes (from the runs evaluated with baselines), then the unseen rows per category."""
    lines = ["| agent | ObjectNav episodes | SR % | SPL % | random SR % | paper SR / SPL (MP3D) |",
             "|" + " --- |" * 6]
    tables = []
    for row in ("zson", "psl"):
        runs = rows[row]
        for label, task, ref in (("the 6 GVS categories", method_report(runs, "objectnav"), None),
                                 ("categories outside the GVS list", method_report(runs, "objectnav", "-unseen"),
                                  UNSEEN_PAPER[row])):
            baselined = [r for r in evaluated(runs, task) if _has_method(r, task, "random")]  # not --no-baselines
            rand = "-"
            if baselined:
                mean, lo, hi = results.bootstrap_ci(results.read_episodes(baselined, task, "random")["success"])
                rand = f"{mean:.1f} ({lo:.1f}-{hi:.1f})"
            lines.append(f"| {row.upper()} | {label} | {cell(runs, task, 'success')[0]} | {cell(runs, task, 'spl')[0]} | "
                         f"{rand} | {_paper(ref)} |")
        tables += per_category(runs, method_report(runs, "objectnav", "-unseen"), f"Per category (unseen), {row.upper()}")
    return "\n".join(lines + tables)


def per_category(runs: list[str], task_mode: str, title: str) -> list[str]:
    """Markdown lines: `title`, then the per-category table of `task_mode` over the runs that have it
    (`psljax.results.table`); none when no run has it."""
    have = evaluated(runs, task_mode)
    return ["", f"{title}:", "", results.table(results.read_episodes(have, task_mode))] if have else []


def verdict(claim: str, better: np.ndarray | None, worse: np.ndarray | None) -> str:
    """One line on the claim that `better` beats `worse`, each a (seed rows, episodes) matrix of SR
    (None when not run) evaluated on the same episodes: the two-way bootstrap interval of the
    paired difference (rows and episodes resampled together) decides, 'reproduced' above 0,
    'reversed' below, else 'inconclusive'. Matrices with other rows are compared unpaired (each
    row's interval alone; the claim holds when they do not overlap)."""
    if better is None or worse is None:
        return f"- {claim}: **not run**."
    a, b = results.bootstrap_ci(better), results.bootstrap_ci(worse)
    if better.shape == worse.shape:
        diff = results.bootstrap_ci(better - worse)
        low, high, how = diff[1], diff[2], f"difference {diff[0]:+.1f} ({diff[1]:+.1f} to {diff[2]:+.1f})"
    else:
        low, high, how = a[1] - b[2], a[2] - b[1], "unpaired: other seed rows"
    word = "reproduced" if low > 0 else "reversed" if high < 0 else "inconclusive"
    return (f"- {claim}: **{word}**: {a[0]:.1f} ({a[1]:.1f}-{a[2]:.1f}) against {b[0]:.1f} ({b[1]:.1f}-{b[2]:.1f}), "
            f"{how}.")


def verdict_share(claim: str, p: list[float], totals: list[int]) -> str:
    """The claim that the share p[0] of totals[0] views (without GVS) exceeds the share p[1] of
    totals[1] (with GVS): the normal interval of the difference of two independent proportions
    decides."""
    half = 1.96 * np.sqrt(sum(q * (1 - q) / n for q, n in zip(p, totals)))
    d = p[0] - p[1]
    word = "reproduced" if d - half > 0 else "reversed" if d + half < 0 else "inconclusive"
    return (f"- {claim}: **{word}**: {100 * p[0]:.1f} % of the views without GVS are classified 'wall' or "
            f"'room', {100 * p[1]:.1f} % with GVS, difference {100 * d:+.1f} ({100 * (d - half):+.1f} to "
            f"{100 * (d + half):+.1f}).")


TEXT_TASKS = (("instancenav_text", "InstanceNav text"), ("objectnav", "ObjectNav"))


def compare(claim: str, better: tuple[list[str], str], worse: tuple[list[str], str]) -> str:
    """`verdict` on two (runs, report name) evaluations; ValueError when both exist but hold other
    episodes (another dataset, or another order), which no pairing or interval can compare."""
    (a, a_eps), (b, b_eps) = episodes(*better), episodes(*worse)
    if a is not None and b is not None and a_eps != b_eps:
        raise ValueError(f"{claim}: {better[1]} of {better[0]} and {worse[1]} of {worse[0]} hold other episodes; "
                         "evaluate both on the same dataset (eval.py --episodes)")
    return verdict(claim, a, b)


def claims(rows: dict[str, list[str]], table5_runs: list[str], size_banks: list[str] = (),
           instance_bank: str | None = None) -> str:
    """The verdict lines: Table 4's claims on `rows` (text goals in each row's method's protocol),
    Table 5's on `table5_runs` (PSL) and the 'zson' row; with `size_banks` (bank stems from small to
    large) Supp. Fig. VI's, each bank over the one before it; with `instance_bank` (the stem of the
    val houses' instance images) Table 5's, that each agent's own training bank does at least as
    well (the paper, on the ZSON agent: 12.4 against 11.1 SR)."""
    row = lambda name, task, tag="": (rows[name], method_report(rows[name], task, tag))  # noqa: E731
    t5 = lambda task_mode: (table5_runs, task_mode)  # noqa: E731
    zson = lambda task_mode: (rows["zson"], task_mode)  # noqa: E731
    image = TABLE4_TASKS[0][0]
    lines = [compare(f"PSL beats ZSON on {label} (SR)", row("psl", task), row("zson", task)) for task, label in TABLE4_TASKS]
    lines += [compare(f"{name} alone adds to ZSON on {label} (SR)", row(r, task), row("zson", task))
              for r, name in (("spm", "SPM"), ("gvs", "GVS")) for task, label in TABLE4_TASKS]
    lines += [compare(f"GVS and PRR add to SPM on {label} (SR)", row("psl", task), row("spm", task))
              for task, label in TABLE4_TASKS]
    lines += [compare(f"GVS adds to SPM on {label} (SR)", row("spm_gvs", task), row("spm", task))
              for task, label in TABLE4_TASKS]
    lines += [compare(f"PRR adds to SPM+GVS on {label} (SR)", row("psl", task), row("spm_gvs", task))
              for task, label in TABLE4_TASKS]
    lines.append(compare("GVS and PRR without SPM fall below ZSON on ZSIN-image (SR; the paper's text: 12.7 against "
                         "10.8)", row("zson", image), row("gvs_prr", image)))
    lines += [compare(f"SPM adds to GVS and PRR on {label} (SR)", row("psl", task), row("gvs_prr", task))
              for task, label in TABLE4_TASKS]
    lines.append(compare("PSL beats ZSON on ObjectNav categories outside the GVS list (SR)",
                         row("psl", "objectnav", "-unseen"), row("zson", "objectnav", "-unseen")))
    lines += [compare(f"SEI lifts {label} goals over the raw text embedding (SR)", t5(f"{task}-sei"), t5(f"{task}-text"))
              for task, label in TEXT_TASKS]
    lines += [compare(f"SEI lifts the ZSON agent's {label} goals over its raw text embedding (SR)",
                      zson(f"{task}-sei"), zson(f"{task}-text")) for task, label in TEXT_TASKS]
    lines += [compare(f"PSL with SEI beats the ZSON agent with SEI on {label} goals (SR)",
                      t5(f"{task}-sei"), zson(f"{task}-sei")) for task, label in TEXT_TASKS]
    for small, large in zip(size_banks, size_banks[1:]):
        sizes = f"{large} ({_bank_size(table5_runs, large)} members) over {small} ({_bank_size(table5_runs, small)})"
        lines += [compare(f"A larger support bank lifts {label} goals: {sizes} (SR)",
                          t5(f"{task}-sei-bank-{large}"), t5(f"{task}-sei-bank-{small}"))
                  for task, label in TEXT_TASKS]
    if instance_bank:
        for agent, runs in (("PSL", t5), ("ZSON", zson)):
            lines += [compare(f"The {agent} run's own training bank beats the instance images {instance_bank} "
                              f"on {label} goals (SR)", runs(f"{task}-sei"), runs(f"{task}-sei-bank-{instance_bank}"))
                      for task, label in TEXT_TASKS]
    return "\n".join(lines)


def fig2(gvs_store: str, no_gvs_store: str, clip, png: str | None = None) -> tuple[str, str]:
    """Fig. II: the share (%) of each store's goal views that zero-shot classification gives to each
    category and to 'wall' / 'room', as (Markdown table, the claim's verdict line); a bar chart at
    `png`."""
    from psljax import goal_store as gs
    stores = [gs.load_goal_store(p, clip_id=clip.model_id) for p in (no_gvs_store, gvs_store)]
    if not np.allclose(stores[0].goal_xy, stores[1].goal_xy, atol=1e-4):
        raise ValueError(f"{gvs_store} and {no_gvs_store} hold other goals: build both from the same houses and goals")
    if stores[0].settings.gvs or not stores[1].settings.gvs:
        raise ValueError(f"--gvs-store {gvs_store} must be built with GVS and --no-gvs-store {no_gvs_store} without")
    classes, fractions = gs.pilot_shares_of_stores(stores, clip)
    shares = [100 * f for f in fractions]
    views = [int(np.prod(s.embeddings.shape[:-1])) for s in stores]
    lines = [f"| class | without GVS ({views[0]} views), % | with GVS ({views[1]} views), % |", "| --- | --- | --- |"]
    lines += [f"| {c} | {a:.1f} | {b:.1f} |" for c, a, b in zip(classes, *shares)]
    _, class_emb = gs.pilot_classes(stores, clip)
    pitches, at, by = gs.pilot_shares_by_pitch(stores[1].embeddings, stores[1].pitch, class_emb)
    lines += ["", "With GVS, by the pitch of the kept view (negative: the camera looks down), %:", "",
              "| pitch | share of the views | " + " | ".join(classes) + " |", "| --- " * (len(classes) + 2) + "|"]
    lines += [f"| {p:+.0f} deg | {100 * a:.1f} | " + " | ".join(f"{100 * x:.1f}" for x in row) + " |"
              for p, a, row in zip(pitches, at, by)]
    ambiguous = [float(f[-len(gs.PILOT_EXTRA_CLASSES):].sum()) for f in fractions]  # 'wall' + 'room'
    claim = verdict_share("GVS moves goal views away from 'wall' and 'room'", ambiguous, views)
    if png:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(figsize=(7, 3.2))
        x = np.arange(len(classes))
        ax.bar(x - 0.2, shares[0], 0.4, label="without GVS (ZSON's 4 views)")
        ax.bar(x + 0.2, shares[1], 0.4, label="with GVS (lowest entropy)")
        ax.set_xticks(x, classes, rotation=30)
        ax.set_ylabel("share of goal views, %")
        ax.set_title(f"Zero-shot classification of goal views ({stores[1].goal_xy.shape[0]} houses)")
        ax.legend()
        fig.tight_layout()
        fig.savefig(png, dpi=120)
        plt.close(fig)
    return "\n".join(lines), claim


HEADER = """# Results: the paper's experiments in our world (issue 12)

Generated by `python -m psljax.paper_report` (the command is at the end) from run folders and
goal-view stores; do not edit by hand: discussion goes in the notes file it appends. Each of our
figures is the mean over training seeds and episodes with a 95 % interval (two-way bootstrap over
seeds and episodes, `psljax.results`); "not run" marks a row whose runs do not exist yet. The
paper's figures are HM3D with habitat; ours are psljax's procedural houses, so only the
directions of the claims are comparable, not the values.
"""


TABLE4_NOTE = ("Text goals follow each row's method, as eval.py does by default: the raw text embedding "
               "for the rows without SPM (the ZSON agent), SEI over the run's own bank for the rows with it. "
               "Table 5 gives both agents in both modes.")


def report(rows: dict[str, list[str]], table5_runs: list[str], gvs_store: str | None, no_gvs_store: str | None,
           clip_name: str, figures: str, notes: str | None, command: str, size_banks: list[str] = (),
           instance_bank: str | None = None) -> str:
    t5_rows = {**rows, "psl": table5_runs}
    parts = [HEADER, "## Table 4: SPM, GVS and PRR (SR and SPL %)", TABLE4_NOTE, "", table4(rows)]
    for name in TABLE4_PAPER:
        parts += per_category(rows[name], method_report(rows[name], "objectnav"), f"Per category, ObjectNav, the {name} row")
    parts += ["", "## Table 5: goal embeddings of text goals (InstanceNav text goals, and ObjectNav beside them)",
              f"PSL: {', '.join(table5_runs) or 'no runs'}; ZSON: {', '.join(rows['zson']) or 'no runs'}.", "",
              table5(t5_rows, instance_bank), "", "## Support banks: Table 5's support sets and Supp. Fig. VI's bank sizes",
              banks(table5_runs), "", "## Unseen categories: Supp. Table IV", unseen(t5_rows), ""]
    fig_claim = None
    if gvs_store and no_gvs_store:
        from psljax import experiment  # noqa: F401  (registers the offline VLMs)
        from psljax.clip import load_clip
        os.makedirs(figures, exist_ok=True)
        png = os.path.join(figures, "fig2.png")
        table, fig_claim = fig2(gvs_store, no_gvs_store, load_clip(clip_name, None), png)
        parts += ["## Fig. II: what the goal views show", table, "",
                  f"![Fig. II]({os.path.relpath(png, os.path.dirname(figures) or '.')})", ""]
    parts += ["## The claims", claims(rows, table5_runs, size_banks, instance_bank)]
    parts += [fig_claim or "- GVS moves goal views away from 'wall' and 'room': **not run**.", ""]
    if notes:
        with open(notes) as f:
            parts += [f.read().rstrip(), ""]
    parts += ["Regenerate:", "", f"    {command}", ""]
    return "\n".join(parts)


@cli
def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m psljax.paper_report", description=__doc__.split("\n")[0])
    p.add_argument("--runs", default="runs/paper", help="folder of <row>-s<seed> run folders (Table 4)")
    p.add_argument("--row", action="append", default=[], metavar="ROW=RUN",
                   help="a run folder of a Table 4 row outside --runs (repeatable), e.g. psl=pretrained/navigator")
    p.add_argument("--table5-runs", nargs="*", default=None,
                   help="run folders of Table 5 and the bank rows (default: Table 4's psl row)")
    p.add_argument("--size-banks", nargs="*", default=[], metavar="STEM",
                   help="support-bank stems from small to large for Supp. Fig. VI's claim, e.g. nav1000 nav10000 nav32k")
    p.add_argument("--instance-bank", default=None, metavar="STEM",
                   help="the stem of the val houses' instance-image bank for Table 5's support-set claim")
    p.add_argument("--gvs-store", default=None, help="goal-view store built with GVS (Fig. II)")
    p.add_argument("--no-gvs-store", default=None, help="the same houses' store built with --no-gvs (Fig. II)")
    p.add_argument("--clip", default="psljax/world-small", help="VLM of the stores")
    p.add_argument("--figures", default="docs/results", help="folder for the PNG figures")
    p.add_argument("--notes", default=None, help="Markdown appended after the claims (the discussion)")
    p.add_argument("--out", default=None, help="Markdown file to write (default: print)")
    argv = sys.argv[1:] if argv is None else argv
    args = p.parse_args(argv)
    rows = table4_runs(args.runs, args.row)
    t5 = rows["psl"] if args.table5_runs is None else args.table5_runs
    for stem in args.size_banks + [args.instance_bank] * bool(args.instance_bank):
        if not any(glob.glob(os.path.join(r, "eval", f"*-sei-bank-{stem}.json")) for r in t5):
            raise ValueError(f"support bank {stem!r}: no run of {t5} has an eval/<task>-sei-bank-{stem}.json report")
    text = report(rows, t5, args.gvs_store, args.no_gvs_store, args.clip, args.figures, args.notes,
                  "python -m psljax.paper_report " + " ".join(argv), args.size_banks, args.instance_bank)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)
    print(text)
    return text


if __name__ == "__main__":
    main()
