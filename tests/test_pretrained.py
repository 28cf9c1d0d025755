"""The shipped navigators (pretrained/, docs/NAVIGATOR_MODEL_CARD.md) on the CPU: each loads offline
from its folder, and on ImageNav episodes in held-out val houses of its own world (generated afresh)
it clearly beats the random policy on the same episodes."""
import json
import os
import shutil

import pytest

from envs import episodes as episodes_lib
from psljax import evaluate
from psljax.policy import run_config

PRETRAINED = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "pretrained")

# The random and forward-only rows, evaluated once per episode set and time limit: the folders of
# one world (the eight navigators) generate the same val episodes.
_BASELINES: dict = {}


# folder, episodes, houses, margin over random (points). Measured on the 2-core CPU, seed 0:
# imagenav-2room-aux (2026-12-22, 100 episodes in 10 houses): psl 17.0 %, random 3.0 %, forward 0 %;
# navigator (2026-12-21): 34.4 % on the card's 500 episodes in 20 houses; navigator-zson (2026-12-22):
# 38.0 % on the same 500; navigator-spm (2026-12-22): 45.1 % on them; navigator-spm-115m
# (2026-12-22): 52.7 % on them; navigator-spm-137m (2026-12-23): 60.1 % on them; navigator-gvs_prr
# (2026-12-24): 31.6 % on them; navigator-gvs (2026-12-25): 31.1 % on them; navigator-spm_gvs
# (2026-12-25): 40.0 % on them.
@pytest.mark.parametrize("name,num_episodes,num_houses,margin", [("imagenav-2room-aux", 100, 10, 7.0),
                                                                 ("navigator", 60, 6, 10.0),
                                                                 ("navigator-zson", 60, 6, 10.0),
                                                                 ("navigator-spm", 60, 6, 10.0),
                                                                 ("navigator-spm-115m", 60, 6, 10.0),
                                                                 ("navigator-spm-137m", 60, 6, 10.0),
                                                                 ("navigator-gvs_prr", 60, 6, 10.0),
                                                                 ("navigator-gvs", 60, 6, 10.0),
                                                                 ("navigator-spm_gvs", 60, 6, 10.0)])
def test_shipped_navigator_beats_random_on_val(tmp_path, name, num_episodes, num_houses, margin):
    run = str(tmp_path / "ship")
    shutil.copytree(os.path.join(PRETRAINED, name), run, ignore=shutil.ignore_patterns("eval"))  # the repo's folder stays
    config = run_config(run)
    path = evaluate.default_episodes(run, "imagenav", config, num_episodes=num_episodes, num_houses=num_houses)
    key = (json.dumps(episodes_lib.load_episodes(path), sort_keys=True), int(config.env.max_steps))
    report = evaluate.evaluate_run(run, "imagenav", seeds=1, progress=False, baselines=key not in _BASELINES)
    agent = config.agent.kind  # the method row of the folder's own agent: psl or zson
    if key not in _BASELINES:
        _BASELINES[key] = {m: report["methods"][m] for m in evaluate.BASELINES}
    rows = _BASELINES[key]
    sr = {m: row["overall"]["success"]["mean"] for m, row in {agent: report["methods"][agent], **rows}.items()}
    assert report["num_episodes"] == num_episodes and report["split"] == "val"
    assert sr[agent] >= max(2 * sr["random"], sr["random"] + margin), sr
