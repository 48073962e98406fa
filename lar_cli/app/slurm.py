"""SLURM jobs through submitit, shared by ``lar reproduce`` (a job per run) and ``lar tune``
(a job per worker of a study), so both ask the cluster for the same things the same way."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lar_cli.core.errors import LarError


@dataclass(frozen=True)
class SlurmOptions:
    """What each SLURM job asks for; ``cluster`` is submitit's name ("local" runs jobs here)."""

    partition: str | None = None
    time_min: int = 240
    cpus: int = 2
    cluster: str = "slurm"


def slurm_executor(folder: Path, options: SlurmOptions, name: str = "lar") -> Any:
    """A submitit executor whose jobs get ``options``; its logs go to ``folder``."""
    try:
        import submitit
    except ImportError:
        raise LarError("--launcher slurm needs submitit: pip install 'lar[slurm]'") from None
    executor = submitit.AutoExecutor(folder=folder, cluster=options.cluster)
    params: dict[str, Any] = {"timeout_min": options.time_min, "cpus_per_task": options.cpus, "name": name}
    if options.partition:
        params["slurm_partition"] = options.partition
    executor.update_parameters(**params)
    return executor
