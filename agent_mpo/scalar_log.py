"""The training log: one row of scalars at a time, as JSONL and TensorBoard events."""

from __future__ import annotations

import json
import os

import numpy as np


class ScalarLog:
    """Log rows as JSONL (flushed per row, so a crash loses nothing written) and as
    TensorBoard scalars, both under the logdir."""

    def __init__(self, logdir: str):
        from tensorboardX import SummaryWriter
        self._writer = SummaryWriter(logdir)
        self._file = open(os.path.join(logdir, "log.jsonl"), "a")

    def write(self, row: dict) -> None:
        self._file.write(json.dumps(row) + "\n")
        self._file.flush()
        for key, value in row.items():
            if key != "env_steps" and isinstance(value, (int, float)) and np.isfinite(value):
                self._writer.add_scalar(key, value, row["env_steps"])

    def close(self) -> None:
        self._writer.close()
        self._file.close()
