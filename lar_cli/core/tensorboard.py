"""RUN/tensorboard: a run's metrics.jsonl as TensorBoard event files (``--tensorboard``).

The event files are a view of metrics.jsonl, never a second record of their own: the process
training a run writes the whole log again with the first epoch it appends (replacing an earlier
process's events, which may hold epochs a resume redid or lack those of a run started without
``--tensorboard``), then every epoch it appends. Each record's ``epoch`` is the step, and its
fields become TensorBoard's:

- a number (a loss term, ``seconds``): a scalar of the same name;
- a list of numbers, one per step of the episode (``train_acc``, ``val_acc``, ``val_error``,
  ``policy_entropy``): a scalar per step, ``KEY/step1``, ``KEY/step2``, ...;
- move counts (``move_hist``, ``val_move_hist``): a histogram over the moves' indices in the
  file's motion set, one bucket per move;
- anything else (the open-loop table, a shared bank's name) stays in metrics.jsonl alone.

TensorBoard stores scalars as 32-bit floats. tensorboard is an optional extra, so torch's writer
is imported only when a command is asked for it.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from lar_cli.core.errors import LarError

MISSING = "--tensorboard needs the tensorboard package: pip install 'lar[tensorboard]'"
MOVE_COUNTS = "move_hist"  # the suffix of the fields that count moves


def require_tensorboard() -> type:
    """torch's ``SummaryWriter``, or a one-line error when tensorboard is not installed.

    Commands call it before they read or write anything, so a missing package costs no
    half-made run and no traceback."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise LarError(MISSING) from None
    return SummaryWriter


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def add_move_counts(writer: Any, tag: str, counts: list[int], step: int) -> None:
    """Moves counted per index as a histogram of exactly those counts, one bucket per move
    centred on its index (TensorBoard's buckets run from ``min`` through each limit to ``max``),
    without expanding the counts into one value per move taken."""
    moves, weights = np.arange(len(counts)), np.asarray(counts, dtype=np.float64)
    writer.add_histogram_raw(
        tag,
        min=-0.5,
        max=len(counts) - 0.5,
        num=float(weights.sum()),
        sum=float((moves * weights).sum()),
        sum_squares=float((moves**2 * weights).sum()),
        bucket_limits=(moves + 0.5).tolist(),
        bucket_counts=weights.tolist(),
        global_step=step,
    )


def write_record(writer: Any, record: dict[str, Any]) -> None:
    """One epoch's record as events at its epoch (what becomes what: the module's docstring)."""
    step = int(record["epoch"])
    for key, value in record.items():
        if key == "epoch":
            continue
        if key.endswith(MOVE_COUNTS):
            add_move_counts(writer, key, value, step)
        elif _is_number(value):
            writer.add_scalar(key, value, step)
        elif isinstance(value, list) and all(_is_number(v) for v in value):
            for t, per_step in enumerate(value, start=1):
                writer.add_scalar(f"{key}/step{t}", per_step, step)


class EventLog:
    """The event files of one run's metrics, written as its records are appended."""

    def __init__(self, folder: Path):
        self.folder = folder
        self._writer_class = require_tensorboard()
        self._writer: Any = None

    def add(self, record: dict[str, Any], logged: Callable[[], list[dict[str, Any]]]) -> None:
        """Write an appended ``record``; the first of this process writes all of ``logged()``
        (the whole log, ``record`` last) into a fresh folder instead. Flushed at once, so a
        TensorBoard watching the folder shows each epoch as it ends."""
        records = [record]
        if self._writer is None:
            records = logged()
            shutil.rmtree(self.folder, ignore_errors=True)
            # a TensorBoard that read the replaced files drops their steps from the first one on
            self._writer = self._writer_class(str(self.folder), purge_step=int(records[0]["epoch"]))
        for each in records:
            write_record(self._writer, each)
        self._writer.flush()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None
