"""One launcher for the work a command hands out: ``lar reproduce`` (a job per run, in two
waves) and ``lar tune`` (a job per worker of a study) give it a list of jobs and read each
job's outcome as it ends.

A job is a callable without arguments. :func:`launch` runs the jobs in this process one after
the other (``local`` with one job at a time: nothing is pickled, so a test's stand-in may be a
lambda), in ``n_jobs`` local processes that die with this one
(:func:`~lar_cli.core.processes.worker_pool`: an interruption ends the jobs in flight), or as
SLURM jobs through submitit (:mod:`lar_cli.app.slurm`: submitted jobs keep running when the
command is interrupted). Away from this process a job and what it returns are pickled.
"""

from __future__ import annotations

import concurrent.futures as futures
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, TypeVar

from lar_cli.app.slurm import SlurmOptions, slurm_executor
from lar_cli.core.errors import LarError
from lar_cli.core.processes import job_threads, worker_pool

T = TypeVar("T")
Result = Callable[[], T]  # a job's value, or its error raised
LAUNCHERS = ("local", "slurm")
POLL_S = 1.0  # how often jobs away from this process are looked at while they run


def check_launcher(launcher: str) -> None:
    if launcher not in LAUNCHERS:
        raise LarError(f"unknown launcher '{launcher}' (choose from {', '.join(LAUNCHERS)})")


def job_cpus(n_jobs: int, launcher: str, slurm: SlurmOptions) -> int:
    """The cores each job may use (its torch threads): a SLURM job's own, else this machine's
    shared between the jobs that run at once."""
    return slurm.cpus if launcher == "slurm" else job_threads(n_jobs)


def launch(
    jobs: Sequence[Callable[[], T]],
    n_jobs: int = 1,
    launcher: str = "local",
    slurm: SlurmOptions = SlurmOptions(),
    folder: Path = Path("slurm"),
    name: str = "lar",
    on_wait: Callable[[], None] | None = None,
) -> Iterator[tuple[int, Result[T]]]:
    """Run ``jobs`` and yield ``(index, result)`` for each as it ends: ``result()`` returns what
    the job returned or raises its error (a SLURM job's is submitit's, with the traceback's
    text). In this process (``local``, ``n_jobs`` <= 1) each job runs when its ``result()`` is
    called. ``on_wait`` is called after every look at jobs running elsewhere; SLURM jobs are
    named ``name`` and log to ``folder``.

    Close the iterator (leave a ``with contextlib.closing(...)`` block) to end the local
    processes at once, work in flight included.
    """
    check_launcher(launcher)
    if not jobs:
        return
    if launcher == "slurm":
        executor = slurm_executor(folder, slurm, name=name)
        with executor.batch():
            handles = [executor.submit(job) for job in jobs]
        yield from _as_they_end(handles, on_wait)
    elif n_jobs <= 1:
        yield from enumerate(jobs)
    else:
        with worker_pool(n_jobs) as pool:
            yield from _as_they_end([pool.submit(job) for job in jobs], on_wait)


def _as_they_end(handles: Sequence[Any], on_wait: Callable[[], None] | None) -> Iterator[tuple[int, Result[Any]]]:
    """Futures or submitit jobs (both answer ``done`` and ``result``), each as it is done."""
    pending = dict(enumerate(handles))
    while pending:
        for index in [i for i, handle in pending.items() if handle.done()]:
            yield index, pending.pop(index).result
        if on_wait is not None:
            on_wait()
        if pending:
            _wait_any(list(pending.values()))


def _wait_any(handles: list[Any]) -> None:
    """Until one of ``handles`` is done (a future says so) or :data:`POLL_S` have passed."""
    if all(isinstance(h, futures.Future) for h in handles):
        futures.wait(handles, timeout=POLL_S, return_when=futures.FIRST_COMPLETED)
    else:
        time.sleep(POLL_S)
