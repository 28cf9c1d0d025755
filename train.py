"""Train a PSL (or baseline) agent: `python train.py` trains configs/default.py.

  python train.py --config=configs/psl.py --config.ppo.num_envs=512 --name=psl-big
  python train.py --config=configs/psl.py:spm_gvs          # a row of the paper's Table 4
  python train.py --resume runs/default-20260101-120000    # continue exactly where it stopped

--config=FILE[:variant] (default configs/default.py) and --config.<key>=<value> are ml_collections
config flags; the config is locked, printed, and saved with the run.

Writes runs/<name>-<YYYYmmdd-HHMMSS>/ (config.json, metrics.csv, TensorBoard events, orbax
checkpoints). The loop only calls the jitted `update_chunk`. Ctrl-C or SIGTERM ends the run after the
chunk in flight with a final checkpoint (Ctrl-C twice leaves at once); a non-finite loss stops
training, naming the update, and keeps the last good checkpoint.
"""
from __future__ import annotations

import argparse
import datetime
import os
import sys

from ml_collections import ConfigDict

from envs.cli import cli
from psljax.recipes import parse_with_config
from psljax.training import train


def parse_args(argv: list[str]):
    """(argparse namespace, the locked config of --config and --config.<key>=<value> (ml_collections'
    config flags), those overrides {key: value}); --resume refuses the flags it ignores."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workdir", default=None, help="parent folder of run directories (default: runs)")
    p.add_argument("--name", default=None, help="run name (default: the config's name)")
    p.add_argument("--resume", default="", metavar="RUN_DIR", help="continue this run from its latest checkpoint")
    p.add_argument("--cache-dir", default=".cache", help="where goal-view stores built on the fly are kept")
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar (logs still printed)")
    args, config, overrides, config_given = parse_with_config(p, argv)
    if args.resume:
        given = (["--config"] if config_given else []) + [f"--{k}" for k in ("name", "workdir")
                                                          if getattr(args, k) is not None]
        if given:
            raise ValueError(f"--resume continues {args.resume} with its own config.json, name and folder: "
                             f"drop {', '.join(given)} (change values with --config.<key>=<value>)")
    return args, config, overrides


def resolve_config(args, config, overrides) -> tuple[ConfigDict, str]:
    """(config, run_dir). A resumed run starts from its own config.json with the overrides applied.
    The config is validated (`psljax.config_check`) and locked: no key can be added after this."""
    from psljax import config_check
    if args.resume:
        config = config_check.load_run_config(args.resume)
        config.update_from_flattened_dict(overrides)
        config_check.validate(config, resumed=True)
        config.lock()
        return config, args.resume
    config_check.validate(config)
    name = config.name if args.name is None else args.name
    if not config_check.NAME.ok(name):
        raise ValueError(f"--name {name!r}: must be {config_check.NAME.want}")
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    return config, os.path.join(args.workdir or "runs", f"{name}-{stamp}")


@cli
def main(argv=None):
    args, config, overrides = parse_args(sys.argv[1:] if argv is None else argv)
    config, run_dir = resolve_config(args, config, overrides)
    print(f"config (saved as config.json in the run folder):\n{config}", flush=True)
    return train(config, run_dir, resume=bool(args.resume), cache_dir=args.cache_dir, progress=not args.no_progress,
                 unique=not args.resume)


if __name__ == "__main__":
    main()
