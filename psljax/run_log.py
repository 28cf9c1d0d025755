"""Run folders and their logs: a folder claimed by one run only, metrics.csv (one row per PPO
update) and TensorBoard event files (tensorboardX)."""
from __future__ import annotations

import csv
import itertools
import math
import os

from envs.files import check_writable


def _taken(path: str) -> bool:
    """True if `path` exists and is anything but an empty folder."""
    return os.path.exists(path) and not (os.path.isdir(path) and not os.listdir(path))


def _taken_error(path: str) -> FileExistsError:
    return FileExistsError(f"{path} already exists and is not empty: choose a new run folder, or continue "
                           f"that run with --resume {path}")


def check_claimable(run_dir: str, unique: bool = False) -> None:
    """Before anything is built: OSError naming the folder if run_dir's parent cannot be created or
    written (a read-only --workdir), and without `unique`, FileExistsError if run_dir exists and is
    not an empty folder. Creates at most the parent folder."""
    check_writable(os.path.dirname(os.path.abspath(run_dir)))
    if not unique and _taken(run_dir):
        raise _taken_error(run_dir)


def claim_run_dir(run_dir: str, config_json: str, unique: bool = False) -> str:
    """Make `run_dir` this run's folder by creating its config.json exclusively (O_EXCL), so two
    runs never share a folder, even when started in the same second. A folder that exists and is
    not empty is FileExistsError, or with `unique` the first free one of run_dir-2, run_dir-3, ...
    is taken. Returns the folder claimed."""
    for n in itertools.count(1):
        path = run_dir if n == 1 else f"{run_dir}-{n}"
        if not _taken(path):
            os.makedirs(path, exist_ok=True)
            try:
                with open(os.path.join(path, "config.json"), "x") as f:
                    f.write(config_json)
                return path
            except FileExistsError:  # another run claimed it first
                pass
        if not unique:
            raise _taken_error(path)


class RunLog:
    """Append per-update scalars to `<run_dir>/metrics.csv` and, if asked, TensorBoard.

    The CSV columns are fixed by the first row written (a resumed run appends to the same file);
    TensorBoard gets every key, e.g. loss/entropy, episode/success, step/reward/<term>, sps.
    """

    def __init__(self, run_dir: str, tensorboard: bool = True):
        self.path = os.path.join(run_dir, "metrics.csv")
        self.fields = None
        if os.path.exists(self.path):
            with open(self.path, newline="") as f:
                self.fields = next(csv.reader(f), None)
        self.writer = None
        if tensorboard:
            from tensorboardX import SummaryWriter
            self.writer = SummaryWriter(run_dir)

    def write(self, step: int, row: dict) -> None:
        """One update's scalars at env step `step`; NaN (no episode ended) is left out of TensorBoard."""
        row = {"env_steps": int(step), **{k: float(v) for k, v in row.items() if k != "env_steps"}}
        new = self.fields is None
        if new:
            self.fields = list(row)
        with open(self.path, "a", newline="") as f:
            w = csv.DictWriter(f, self.fields, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow(row)
        if self.writer is not None:
            for k, v in row.items():
                if k != "env_steps" and not math.isnan(v):
                    self.writer.add_scalar(k, v, int(step))

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
