"""Run logs: metrics.csv (one row per PPO update) and TensorBoard event files (tensorboardX)."""
from __future__ import annotations

import csv
import math
import os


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
