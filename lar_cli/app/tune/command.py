"""``lar tune`` itself: check the options, open (or continue) the study, run its workers
through :func:`lar_cli.app.jobs.launch` (this process, local processes or SLURM jobs) and
write the outputs, whatever stopped the workers."""

from __future__ import annotations

import time
from collections.abc import Callable
from contextlib import closing
from dataclasses import asdict, dataclass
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
from lar_cli.core.tensorboard import require_tensorboard


@dataclass(frozen=True)
class TuneOptions:
    """How ``lar tune`` runs a study: one field per option of the command, the same name and
    default (tests/test_tune.py checks that they agree); results.json's ``settings.tune`` records
    the fields of :data:`STUDY_SETTINGS` (:func:`study_settings`)."""

    out: str | Path = "tune"
    """TUNE_DIR: the study goes to TUNE_DIR/<dataset>/<method>/."""
    trials: int = 20
    """Trials the study should have done, complete or pruned (a rerun continues towards this many)."""
    T: int | None = None
    """The episode length, whose validation accuracy at T is the objective; None: the file's default_T."""
    seed: int = 0
    """Seeds the sampler and every trial's training."""
    space_file: str | Path | None = None
    """A JSON file narrowing, replacing or fixing parts of the declared search space; None: the declared one."""
    sampler: str = "random"
    """``random`` (the paper's protocol; a trial's draw depends on seed, trial and key alone) or ``tpe``."""
    timeout_min: float | None = None
    """Start no trial after this many minutes; None: no limit."""
    storage: str | None = None
    """A database URL the workers share, across machines; None: a journal file in the study's folder."""
    prune: bool = False
    """Stop trials below the median of earlier ones at the same epoch."""
    jobs: int = 1
    """Workers sharing the study: local processes (1: this one), or SLURM jobs with ``launcher`` slurm."""
    launcher: str = "local"
    """Where the workers run: ``local`` or ``slurm`` (through submitit)."""
    slurm: SlurmOptions = SlurmOptions()
    """What each SLURM job asks for."""
    tensorboard: bool = False
    """Every trial's run also writes its metrics as TensorBoard events into its tensorboard/
    folder; not a setting of the trials, so the study is the same with or without it."""
    quiet: bool = False
    """No progress bar."""


STUDY_SETTINGS = ("trials", "sampler", "seed")  # what a record of the studies that chose its configs keeps


def study_settings(options: TuneOptions) -> dict[str, Any]:
    """How the studies behind a table's configs were run, as its results.json records them."""
    recorded = asdict(options)
    return {**{key: recorded[key] for key in STUDY_SETTINGS}, "chosen_on": "validation"}


@dataclass
class TuneResult:
    target: Target
    done: int
    stale: list[int]
    best: float | None
    paths: list[Path]


def _check_options(options: TuneOptions) -> None:
    check_launcher(options.launcher)
    if options.trials < 1:
        raise LarError(f"--trials must be at least 1, not {options.trials}")
    if options.jobs < 1:
        raise LarError(f"--jobs must be at least 1, not {options.jobs}")
    if options.timeout_min is not None and options.timeout_min <= 0:
        raise LarError(f"--timeout must be a positive number of minutes, not {options.timeout_min:g}")
    if options.tensorboard:
        require_tensorboard()


def tune(data: str | Path, method: str, options: TuneOptions = TuneOptions()) -> TuneResult:
    """Run (or continue) the study of ``method`` on ``data`` until it has ``options.trials``
    done: in this process, in ``options.jobs`` local worker processes, or in as many SLURM jobs
    (:func:`lar_cli.app.jobs.launch`).

    Local workers die with this process (a kill -9 included), and their unfinished trials are
    then failed and re-queued by the next run. SLURM jobs share the study through its journal
    file (so TUNE_DIR must be on a filesystem every node mounts) or a ``storage`` database; an
    interrupted command leaves them running: they finish the study, a rerun waits less."""
    _check_options(options)
    n_trials, seed, prune = options.trials, options.seed, options.prune
    make_sampler(options.sampler, seed)  # refuse an unknown sampler before anything is written
    target = plan_study(data, method, options.out, options.T, options.space_file)
    existing_study(target, options.storage)  # refuses another file's or T's study, writing nothing
    study = open_study(target, options.storage, options.sampler, seed, prune)
    stale = fail_stale_trials(study)
    deadline = None if options.timeout_min is None else time.monotonic() + 60.0 * options.timeout_min
    from tqdm import tqdm

    bar = tqdm(
        total=n_trials,
        initial=min(counts(study)[0], n_trials),
        desc=f"tune {method}",
        leave=False,
        disable=not progress_enabled(options.quiet),
    )
    inline = options.launcher == "local" and options.jobs == 1  # this process: the study and the bar it has
    # elsewhere, the deadline as seconds left: another process (or machine) has another monotonic clock
    seconds_left = None if deadline is None else max(0.0, deadline - time.monotonic())
    workers = (
        [partial(work, target, study, n_trials, seed, deadline, prune, bar, options.tensorboard)]
        if inline
        else [partial(_worker, target, options, seconds_left)] * options.jobs
    )
    try:
        with closing(
            launch(
                workers,
                options.jobs,
                options.launcher,
                options.slurm,
                target.folder / "slurm",
                f"lar-tune-{target.method}",
                on_wait=lambda: show_progress(bar, study, n_trials),
            )
        ) as ended:
            for _, result in ended:
                _worker_done(result, inline)
    finally:
        bar.close()
        paths = write_outputs(target, study, options.sampler)
    return TuneResult(target, counts(study)[0], stale, best_value(study), paths)


def _worker(target: Target, options: TuneOptions, seconds_left: float | None) -> None:
    """One worker (a local process or a SLURM job): its own connection to the shared study, the
    same loop."""
    study = open_study(target, options.storage, options.sampler, options.seed, options.prune)
    deadline = None if seconds_left is None else time.monotonic() + seconds_left
    work(target, study, options.trials, options.seed, deadline, options.prune, tensorboard=options.tensorboard)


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
