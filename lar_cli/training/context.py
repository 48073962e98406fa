"""What a method's ``train`` receives: the run directory, the data and the resolved config."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lar_cli.core.runs import RunDir
from lar_cli.data.viewgrid import SplitData, ViewGridMeta
from lar_cli.training.configs import Config


@dataclass
class TrainContext:
    """Everything a method's ``train`` needs, resolved by ``lar_cli.app.train_run``."""

    run: RunDir
    meta: ViewGridMeta
    train: SplitData
    val: SplitData
    config: Config  # the method's resolved hyper-parameters (defaults <- --config <- --set)
    seed: int
    T: int
    device: str = "cpu"
    quiet: bool = False
    # called with each epoch's metrics record once it is saved (lar tune's pruning listens);
    # an exception it raises stops training, the epoch's checkpoint kept
    on_epoch: Callable[[dict[str, Any]], None] | None = None
    # the sha256 of the data file, and a folder where the runs of one reproduction share work
    # that is the same for several of them (the prior rows' per-pose banks); None: no sharing
    data_sha256: str = ""
    shared_dir: Path | None = None
