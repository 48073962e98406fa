"""The run directory: everything one training run leaves behind, in one documented place.

::

    RUN_DIR/
      config.json      resolved config: method, data file and its sha256, seed, T, hyper-parameters
      metrics.jsonl    one JSON record per epoch (losses, accuracies, seconds)
      tensorboard/     those records as TensorBoard event files (--tensorboard: core/tensorboard.py)
      best.pt / last.pt checkpoints (tensors and plain containers only: loaded weights_only)
      finished.json    written last; its presence means the run is complete
      eval.json        cached evaluation (written by ``lar eval``)
      .lock            held by the one process training the run (core/locks.py: writer_lock)
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager
from pathlib import Path
from typing import Any

import torch

from lar_cli.core.errors import file_error
from lar_cli.core.locks import writer_lock
from lar_cli.core.provenance import atomic_path, make_folder, read_json, write_json_atomic
from lar_cli.core.tensorboard import EventLog

LOCK_NAME = ".lock"


class RunDir:
    """Paths and safe reads/writes of one run directory."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._events: EventLog | None = None  # inside tensorboard(): where appended records go too

    @property
    def config_path(self) -> Path:
        return self.path / "config.json"

    @property
    def metrics_path(self) -> Path:
        return self.path / "metrics.jsonl"

    @property
    def tensorboard_path(self) -> Path:
        return self.path / "tensorboard"

    @property
    def finished_path(self) -> Path:
        return self.path / "finished.json"

    @property
    def lock_path(self) -> Path:
        return self.path / LOCK_NAME

    def checkpoint_path(self, name: str) -> Path:
        return self.path / f"{name}.pt"

    # -- one writer -----------------------------------------------------------------------------
    def writer(self, wait: bool = False, on_wait: Callable[[str], None] | None = None) -> AbstractContextManager:
        """Be the one process that trains this run while inside (the folder is made if missing):
        a second ``lar train``, ``lar reproduce`` job or tune trial on it is refused, or waits."""
        make_folder(self.path, "a run directory")
        return writer_lock(self.lock_path, f"run directory {self.path}", wait, on_wait)

    def contents(self) -> list[Path]:
        """What the folder holds besides its lock file."""
        return [p for p in self.path.iterdir() if p.name != LOCK_NAME] if self.path.is_dir() else []

    def clear(self) -> None:
        """Delete everything of the run but the lock file its writer holds (--overwrite)."""
        for item in self.contents():
            if item.is_dir() and not item.is_symlink():
                shutil.rmtree(item)
            else:
                item.unlink()

    # -- config and status ----------------------------------------------------------------------
    def write_config(self, config: dict[str, Any]) -> None:
        write_json_atomic(self.config_path, config)

    def read_config(self) -> dict[str, Any]:
        if not self.config_path.is_file():
            raise file_error(self.path, "not a lar run directory (no config.json)")
        return read_json(self.config_path)

    def is_finished(self) -> bool:
        return self.finished_path.is_file()

    def mark_finished(self, summary: dict[str, Any]) -> None:
        write_json_atomic(self.finished_path, summary)

    # -- metrics --------------------------------------------------------------------------------
    def append_metrics(self, record: dict[str, Any]) -> None:
        """Append one epoch's record; one line per write so a kill loses at most that line."""
        self.path.mkdir(parents=True, exist_ok=True)
        with open(self.metrics_path, "a", encoding="utf-8") as handle:
            handle.write(json.dumps(record, sort_keys=True) + "\n")
        if self._events is not None:
            self._events.add(record, self.read_metrics)

    @contextmanager
    def tensorboard(self) -> Iterator[None]:
        """While inside, every record appended goes to TensorBoard event files in
        ``tensorboard_path`` too: here, where every method's records pass, so each gets them."""
        self._events = EventLog(self.tensorboard_path)
        try:
            yield
        finally:
            self._events.close()
            self._events = None

    def read_metrics(self) -> list[dict[str, Any]]:
        """Every epoch's record. A last line that is not whole JSON was torn by a kill during its
        append and is dropped (its epoch reruns on resume); a bad line before it is an error."""
        if not self.metrics_path.is_file():
            return []
        lines = [line for line in self.metrics_path.read_text(encoding="utf-8").splitlines() if line.strip()]
        records = []
        for number, line in enumerate(lines, start=1):
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError:
                if number == len(lines):
                    break
                raise file_error(self.metrics_path, f"line {number} is not valid JSON (a damaged log)") from None
        return records

    def truncate_metrics(self, n_records: int) -> None:
        """Keep the first ``n_records`` records (resuming from a checkpoint older than the log)."""
        kept = self.read_metrics()[:n_records]
        with atomic_path(self.metrics_path) as tmp:
            tmp.write_text("".join(json.dumps(r, sort_keys=True) + "\n" for r in kept), encoding="utf-8")

    # -- checkpoints ----------------------------------------------------------------------------
    def has_checkpoint(self, name: str) -> bool:
        return self.checkpoint_path(name).is_file()

    def save_checkpoint(self, name: str, state: dict[str, Any]) -> None:
        """Save atomically, so a kill mid-write never corrupts the previous checkpoint."""
        with atomic_path(self.checkpoint_path(name)) as tmp:
            torch.save(state, tmp)

    def load_checkpoint(self, name: str, device: str = "cpu") -> dict[str, Any]:
        path = self.checkpoint_path(name)
        if not path.is_file():
            raise file_error(path, "checkpoint missing (was the run trained?)")
        try:
            return torch.load(path, map_location=device, weights_only=True)
        except Exception as exc:  # torch raises several types for corrupt or unsafe files
            raise file_error(path, f"cannot load checkpoint ({exc.__class__.__name__})") from None
