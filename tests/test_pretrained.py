"""The shipped navigator (pretrained/, docs/NAVIGATOR_MODEL_CARD.md) on the CPU: it loads offline
from its folder, and on 200 ImageNav episodes in 10 held-out val houses (the card's episodes,
generated afresh) it clearly beats the random policy on the same episodes."""
import os
import shutil

from psljax import evaluate
from psljax.policy import run_config

SHIPPED = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "pretrained",
                       "imagenav-2room-aux")


def test_shipped_navigator_beats_random_on_val(tmp_path):
    run = str(tmp_path / "ship")
    shutil.copytree(SHIPPED, run, ignore=shutil.ignore_patterns("eval"))  # the repo's folder stays as it is
    # the card's 200 episodes in 10 houses (eval.py's default is now 500 in 20; it uses a file already there)
    evaluate.default_episodes(run, "imagenav", run_config(run), num_episodes=200, num_houses=10)
    report = evaluate.evaluate_run(run, "imagenav", seeds=1, progress=False)
    sr = {m: report["methods"][m]["overall"]["success"]["mean"] for m in ("psl", "random", "forward")}
    assert report["num_episodes"] == 200 and report["split"] == "val"
    # measured 2026-12-15 (2-core CPU and one H100 alike, seed 0): psl 17.5 %, random 3.0 %, forward 0 %
    assert sr["psl"] >= max(2 * sr["random"], sr["random"] + 7.0), sr
