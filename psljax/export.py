"""Ship a trained policy: `python -m psljax.export RUN OUT [--checkpoint STEP]`.

OUT is a folder `eval.py --run` takes, with what evaluation reads of RUN and nothing more:
config.json, support_bank.npz (the run's own, else the one its goal-view store gives) and one
checkpoint holding learner.params alone. The optimiser, RNG and every environment's state stay
behind, so the folder is small enough to keep in the repository (pretrained/<name>/).
"""
from __future__ import annotations

import argparse
import os
import shutil

from envs.cli import cli


def export_policy(run_dir: str, out_dir: str, step="latest", cache_dir: str = ".cache") -> str:
    """Write `out_dir` (module docstring) from checkpoint `step` of `run_dir`; refuses an existing
    non-empty out_dir. cache_dir: where the run's goal-view store is, if the run saved no bank."""
    from psljax import checkpoint, goals, policy
    from psljax import support_bank as sb
    if os.path.isdir(out_dir) and os.listdir(out_dir):
        raise ValueError(f"{out_dir}: exists and is not empty; export writes a new folder")
    run = policy.load_policy(run_dir, step)
    bank = goals.support_bank(run, cache_dir)
    os.makedirs(out_dir, exist_ok=True)
    checkpoint.save(checkpoint.manager(out_dir, keep=1), run.step, {"learner": {"params": run.params[0]}},
                    run.config.to_json())
    shutil.copyfile(os.path.join(run_dir, "config.json"), os.path.join(out_dir, "config.json"))
    sb.save_support_bank(bank, os.path.join(out_dir, sb.SUPPORT_BANK_FILE))
    return out_dir


@cli
def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m psljax.export", description=__doc__.splitlines()[0])
    p.add_argument("run", help="run directory made by train.py")
    p.add_argument("out", help="new folder to write")
    p.add_argument("--checkpoint", default="latest", help="update number or 'latest'")
    p.add_argument("--cache-dir", default=".cache", help="where train.py kept goal-view stores")
    a = p.parse_args(argv)
    print(f"wrote {export_policy(a.run, a.out, a.checkpoint, a.cache_dir)}")


if __name__ == "__main__":
    main()
