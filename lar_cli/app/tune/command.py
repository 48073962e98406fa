"""``lar tune`` itself: check the options, open (or continue) the study, run its workers
through :func:`lar_cli.app.jobs.launch` (this process, local processes or SLURM jobs) and
write the outputs, whatever stopped the workers."""

from __future__ import annotations

import time
from collections.abc import Callable
from contextlib import closing
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

from lar_cli.app.jobs import check_launcher, launch
from lar_cli.app.slurm import SlurmOptions
from lar_cli.app.tune.outputs import write_outputs
from lar_cli.app.tune.study import Target, existing_study, fail_stale_trials, make_sampler, open_study, plan_study
from lar_cli.app.tune.trials import best_value, counts, show_progress, work
from lar_cli.core.errors import LarError, one_line
from lar_cli.core.progress import progress_enabled


@dataclass
class TuneResult:
    target: Target
    done: int
    stale: list[int]
    best: float | None
    paths: list[Path]


def _check_counts(n_trials: int, jobs: int, timeout_min: float | None, launcher: str) -> None:
    check_launcher(launcher)
    if n_trials < 1:
        raise LarError(f"--trials must be at least 1, not {n_trials}")
    if jobs < 1:
        raise LarError(f"--jobs must be at least 1, not {jobs}")
    if timeout_min is not None and timeout_min <= 0:
        raise LarError(f"--timeout must be a positive number of minutes, not {timeout_min:g}")


def tune(
    data: str | Path,
    method: str,
    out: str | Path = "tune",
    n_trials: int = 20,
    T: int | None = None,
    seed: int = 0,
    space_file: str | Path | None = None,
    sampler: str = "random",
    timeout_min: float | None = None,
    storage: str | None = None,
    prune: bool = False,
    jobs: int = 1,
    quiet: bool = False,
    launcher: str = "local",
    slurm: SlurmOptions = SlurmOptions(),
) -> TuneResult:
    """Run (or continue) the study of ``method`` on ``data`` until it has ``n_trials`` done:
    in this process, in ``jobs`` local worker processes, or in ``jobs`` SLURM jobs
    (:func:`lar_cli.app.jobs.launch`).

    Local workers die with this process (a kill -9 included), and their unfinished trials are
    then failed and re-queued by the next run. SLURM jobs share the study through its journal
    file (so TUNE_DIR must be on a filesystem every node mounts) or a ``--storage`` database; an
    interrupted command leaves them running: they finish the study, a rerun waits less."""
    _check_counts(n_trials, jobs, timeout_min, launcher)
    make_sampler(sampler, seed)  # refuse an unknown sampler before anything is written
    target = plan_study(data, method, out, T, space_file)
    existing_study(target, storage)  # refuses another file's or T's study, writing nothing
    study = open_study(target, storage, sampler, seed, prune)
    stale = fail_stale_trials(study)
    deadline = None if timeout_min is None else time.monotonic() + 60.0 * timeout_min
    from tqdm import tqdm

    bar = tqdm(
        total=n_trials,
        initial=min(counts(study)[0], n_trials),
        desc=f"tune {method}",
        leave=False,
        disable=not progress_enabled(quiet),
    )
    inline = launcher == "local" and jobs == 1  # this process: the study and the bar it has
    workers = (
        [partial(work, target, study, n_trials, seed, deadline, prune, bar)]
        if inline
        else [partial(_worker, *_portable((target, storage, sampler, n_trials, seed, deadline, prune)))] * jobs
    )
    try:
        with closing(
            launch(
                workers,
                jobs,
                launcher,
                slurm,
                target.folder / "slurm",
                f"lar-tune-{target.method}",
                on_wait=lambda: show_progress(bar, study, n_trials),
            )
        ) as ended:
            for _, result in ended:
                _worker_done(result, inline)
    finally:
        bar.close()
        paths = write_outputs(target, study, sampler)
    return TuneResult(target, counts(study)[0], stale, best_value(study), paths)


WorkerArgs = tuple[Target, str | None, str, int, int, float | None, bool]  # _worker's; deadline: monotonic


def _worker(
    target: Target, storage: str | None, sampler: str, n_trials: int, seed: int, deadline_s: float | None, prune: bool
) -> None:
    """One worker (a local process or a SLURM job): its own connection to the shared study, the
    same loop."""
    study = open_study(target, storage, sampler, seed, prune)
    deadline = None if deadline_s is None else time.monotonic() + deadline_s
    work(target, study, n_trials, seed, deadline, prune)


def _portable(args: WorkerArgs) -> tuple[Any, ...]:
    """The workers' arguments with the deadline as seconds left: another process (or machine)
    has another monotonic clock."""
    *head, deadline, prune = args
    return (*head, None if deadline is None else max(0.0, deadline - time.monotonic()), prune)


def _worker_done(result: Callable[[], None], in_process: bool) -> None:
    """A worker's end: its error is raised here, in one line where it comes from another
    process (a SLURM job's arrives as its traceback's text); a LarError as it is."""
    try:
        result()
    except LarError:
        raise
    except Exception as exc:
        if in_process:
            raise
        raise LarError(f"a worker failed: {one_line(exc)}") from None
