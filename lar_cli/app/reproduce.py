"""Reproducing the paper's Table 1 in one call: train every method over the seeds on every
dataset, evaluate, and write the tables and the plot.

Each (dataset, method, seed) is one job with its own run directory under ``OUT/runs`` (with
``per_T``, one for every column's T of a method whose training depends on T); a job
whose run is finished is skipped, so an interrupted reproduction resumes where it stopped, and
an unfinished run resumes from its last checkpoint. Jobs run in parallel local processes or on
a SLURM cluster through submitit. Evaluation results are cached in the run directories, so the
final tables cost nothing when rerun. With ``tune_trials``, every method's hyper-parameters are
first chosen on validation by ``lar tune`` (its studies continue when rerun, too).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from contextlib import closing
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

from lar_cli.app.jobs import check_launcher, job_cpus, launch
from lar_cli.app.slurm import SlurmOptions
from lar_cli.app.train import resolve_config, train_run
from lar_cli.app.tune import (
    TuneOptions,
    config_provenance,
    declared_space,
    mark_untuned,
    study_settings,
    tune,
    tuned_config,
)
from lar_cli.core.errors import LarError, file_error, one_line
from lar_cli.core.locks import writer_lock
from lar_cli.core.progress import note, progress
from lar_cli.core.provenance import (
    make_folder,
    sha256_file_cached,
    write_text_atomic,
)
from lar_cli.core.runs import LOCK_NAME, RunDir
from lar_cli.core.tensorboard import require_tensorboard
from lar_cli.data.synthetic import BUILTIN_SCALES, LATEST, builtin_datasets
from lar_cli.data.viewgrid import open_viewgrid
from lar_cli.evaluation import evaluate_runs, render_tables
from lar_cli.evaluation.results import write_results_file
from lar_cli.methods import get_method, method_names
from lar_cli.training.configs import dataset_kind


@dataclass(frozen=True)
class Job:
    """One training run of the reproduction."""

    data: Path
    dataset: str
    method: str
    seed: int
    run_dir: Path
    config_file: Path | None = None  # the method's tuned best.json (lar reproduce --tuned); None: defaults
    T: int | None = None  # the episode length of a --per-T run; None: the data file's default_T
    shared_dir: Path | None = None  # where the dataset's runs share identical work (per-pose banks)
    overrides: tuple[str, ...] = ()  # key=value options of this job alone (the run a method needs)
    tensorboard: bool = False  # its metrics as TensorBoard events too: how it is watched, not what it trains

    @property
    def name(self) -> str:
        return f"{self.dataset}/{self.method}{'' if self.T is None else f'-T{self.T}'}/seed{self.seed}"


Trainer = Callable[[Job], None]


def train_job(job: Job) -> None:
    """The real trainer: :func:`lar_cli.app.train.train_run`, resuming an interrupted run."""
    train_run(
        job.data,
        job.method,
        job.run_dir,
        seed=job.seed,
        T=job.T,
        config_file=job.config_file,
        overrides=job.overrides,
        resume=True,
        quiet=True,
        shared_dir=job.shared_dir,
        tensorboard=job.tensorboard,
    )


def training_methods(methods: str | Sequence[str]) -> list[str]:
    """The methods to train, in table order: 'all' = Table 1, every recognition method that is
    neither a readout nor built on another run; the look-around rows are asked for by name or
    by group (``all,transfer,lookaround`` trains every row).

    A readout method asked for by name is trained through the method it reads; a method that
    needs another's run (:attr:`Method.needs`) brings that method along.
    """
    if methods == "all":
        return list(_members("all"))
    names = [m.strip() for m in ([methods] if isinstance(methods, str) else methods) for m in m.split(",")]
    names = [member for n in names for member in _members(n)]
    wanted = {get_method(n).readout_of or get_method(n).name for n in names if n}  # get_method rejects unknown names
    if not wanted:
        raise LarError("--methods names no method")
    wanted |= {get_method(n).needs for n in wanted if get_method(n).needs}
    return [n for n in method_names() if n in wanted]


def _members(name: str) -> tuple[str, ...]:
    """The methods a ``--methods`` word stands for: ``all`` (Table 1), a table group's key
    (``transfer``, ``lookaround``: :attr:`Method.group`), or one method's name."""
    if name == "all":
        return tuple(
            n
            for n in method_names()
            if get_method(n).readout_of is None and get_method(n).task == "recognition" and get_method(n).needs is None
        )
    group = tuple(n for n in method_names() if get_method(n).group == name)
    return group or (name,)


def _check_resumable(job: Job, data_sha: str, T: int, kind: str) -> None:
    """A run in the way must be this very job's, never one from other data, seed or T, nor one
    trained with other hyper-parameters: another tuned config, or the defaults of another lar
    version (a finished run would otherwise be reused silently after the defaults changed)."""
    run = RunDir(job.run_dir)
    if not run.config_path.is_file():
        return
    config = run.read_config()
    defaults = get_method(job.method).config_class.for_kind(kind)
    mine = {
        "method": job.method,
        "seed": job.seed,
        "data_sha256": data_sha,
        "T": T,
        "hparams": resolve_config(defaults, job.config_file, job.overrides).to_dict(),
    }
    other = {k: config.get(k) for k in mine}
    if other != mine:
        theirs = other.get("hparams") if isinstance(other.get("hparams"), dict) else {}
        differ = [f"{k}={other[k]!r} (now {v!r})" for k, v in mine.items() if k != "hparams" and other[k] != v]
        differ += [f"{k}={theirs.get(k)!r} (now {v!r})" for k, v in mine["hparams"].items() if theirs.get(k) != v]
        raise file_error(
            run.path, f"holds a run of other settings ({', '.join(differ)}); use another --out or remove it"
        )


def run_lengths(method: str, default_T: int, steps: Sequence[int], per_T: bool) -> list[int | None]:
    """The episode lengths ``method`` is trained for: the file's T (None), and with ``per_T``
    every shorter column's T too, unless its training does not depend on T (its one run serves
    every column)."""
    if not (per_T and get_method(method).depends_on_T):
        return [None]
    return [None, *sorted({t for t in steps if 1 <= t < default_T})]


def plan(
    data_files: Sequence[str | Path],
    methods: str | Sequence[str],
    seeds: int,
    out_dir: str | Path,
    tuned: str | Path | None = None,
    per_T: bool = False,
    steps: Sequence[int] = (),
    tensorboard: bool = False,
) -> list[Job]:
    """Every job of the reproduction, with run directories OUT/runs/DATASET/METHOD/seedN (and
    OUT/runs/DATASET/METHOD-T<t>/seedN for the ``per_T`` runs of the ``steps`` below the file's T);
    with ``tuned`` (a ``lar tune`` TUNE_DIR), each method's chosen config where it has one: the
    one chosen at the file's T, for the per-T runs as well. The runs of a dataset share
    OUT/runs/DATASET/shared, where work that is the same for several of them is done once.
    With ``tensorboard``, every job writes its metrics as TensorBoard events too."""
    if seeds < 1:
        raise LarError(f"--seeds must be at least 1, not {seeds}")
    names = training_methods(methods)
    jobs, datasets = [], {}
    for data in map(Path, data_files):
        meta = open_viewgrid(data).meta
        dataset = meta.dataset
        if dataset in datasets:
            raise file_error(data, f"is dataset '{dataset}' again (also {datasets[dataset]}); give each once")
        datasets[dataset] = data
        data_sha, kind = sha256_file_cached(data), dataset_kind(meta)
        shared = Path(out_dir) / "runs" / dataset / "shared"
        for method in names:
            config_file = None
            if tuned is not None:
                config_file = tuned_config(tuned, data, data_sha, dataset, method, meta.default_T)
            for T in run_lengths(method, meta.default_T, steps, per_T):
                folder = run_folder(out_dir, dataset, method, T)
                for seed in range(seeds):
                    overrides = needed_run(method, out_dir, dataset, seed)
                    job = Job(
                        data.resolve(),
                        dataset,
                        method,
                        seed,
                        folder / f"seed{seed}",
                        config_file,
                        T,
                        shared,
                        overrides,
                        tensorboard,
                    )
                    _check_resumable(job, data_sha, meta.default_T if T is None else T, kind)
                    jobs.append(job)
    return jobs


def run_folder(out_dir: str | Path, dataset: str, method: str, T: int | None) -> Path:
    """OUT/runs/DATASET/METHOD (METHOD-T<t> for a ``per_T`` run): where its seeds' runs go."""
    return Path(out_dir) / "runs" / dataset / (method if T is None else f"{method}-T{T}")


def needed_run(method: str, out_dir: str | Path, dataset: str, seed: int) -> tuple[str, ...]:
    """The option that points a method needing another's run to it (the same seed's run of the
    file's T), or none."""
    needs = get_method(method).needs
    return (
        ()
        if needs is None
        else (f"policy_from={(run_folder(out_dir, dataset, needs, None) / f'seed{seed}').resolve()}",)
    )


def _run_one(job: Job, trainer: Trainer, threads: int) -> float:
    """Train one job with a fixed thread budget (in a worker process); returns seconds taken."""
    import torch

    torch.set_num_threads(threads)
    began = time.perf_counter()
    trainer(job)
    return time.perf_counter() - began


@dataclass
class Outcome:
    """What happened to the jobs of one call."""

    skipped: list[Job] = field(default_factory=list)
    done: dict[str, float] = field(default_factory=dict)  # job name -> seconds
    failed: dict[str, str] = field(default_factory=dict)  # job name -> error message


def _record(job: Job, result: Callable[[], float], outcome: Outcome, quiet: bool) -> None:
    """Collect one job's outcome (seconds, or its error); one failure does not stop the others."""
    try:
        outcome.done[job.name] = float(result())
    except Exception as exc:  # any error of a job is reported with the job's name, and kept going
        outcome.failed[job.name] = one_line(exc)
        return
    note(f"trained {job.name} in {outcome.done[job.name]:.0f}s", quiet)


def run_jobs(
    jobs: Sequence[Job],
    trainer: Trainer | None = None,
    n_jobs: int = 1,
    launcher: str = "local",
    slurm: SlurmOptions = SlurmOptions(),
    folder: Path | None = None,
    quiet: bool = False,
) -> Outcome:
    """Train the jobs whose runs are not finished: inline (1 job), in processes, or via SLURM
    (:func:`lar_cli.app.jobs.launch`); an interruption ends the runs in flight (they resume from
    their last checkpoint) and keeps the finished ones."""
    trainer = trainer or train_job
    outcome = Outcome(skipped=[j for j in jobs if RunDir(j.run_dir).is_finished()])
    todo = [j for j in jobs if j not in outcome.skipped]
    check_launcher(launcher)
    threads = job_cpus(n_jobs, launcher, slurm)
    # the runs other methods need first (Method.needs), then those methods
    for wave in (
        [j for j in todo if get_method(j.method).needs is None],
        [j for j in todo if get_method(j.method).needs],
    ):
        if not wave:
            continue
        calls = [partial(_run_one, job, trainer, threads) for job in wave]
        with closing(launch(calls, n_jobs, launcher, slurm, folder or Path("slurm"))) as ended:
            for index, result in progress(ended, total=len(wave), desc="runs", quiet=quiet):
                _record(wave[index], result, outcome, quiet)
    return outcome


def write_results(
    records: list[dict[str, Any]], out_dir: Path, steps: Sequence[int], settings: dict[str, Any]
) -> list[Path]:
    """results.md, results.tex, accuracy.png (and a plot per further task, such as
    accuracy-completion.png) and results.json (every record and the settings)."""
    from lar_cli.evaluation.plots import plot_accuracy

    tables = [out_dir / "results.md", out_dir / "results.tex"]
    configs = settings.get("configs")
    note = f"configs: {json.dumps(configs)}" if configs else ""  # which config every row used
    write_text_atomic(tables[0], (f"<!-- {note} -->\n" if note else "") + render_tables(records, steps, "md"))
    write_text_atomic(tables[1], (f"% {note}\n" if note else "") + render_tables(records, steps, "latex"))
    plots = plot_accuracy(records, out_dir / "accuracy.png")
    write_results_file(out_dir / "results.json", records, settings)
    return [*tables, *plots, out_dir / "results.json"]


def prepare_builtin_benchmark(
    out_dir: Path,
    seed: int = 0,
    quiet: bool = False,
    categories: int | None = None,
    per_category: int | None = None,
    objects: int | None = None,
    version: int = LATEST,
) -> list[Path]:
    """The built-in benchmark's two view-grid files, made under ``out_dir`` (reused when present).

    Its size is the version's :data:`~lar_cli.data.synthetic.BUILTIN_SCALES` entry, where the
    arguments do not set it (tests make smaller ones).

    It runs the real pipeline on synthetic raw data: panoramas -> ``prepare_sun360`` (HOG and
    colour features, 64-pixel views, thumbnails for ``lar show``) and turntable videos ->
    ``prepare_germs``. The SUN360-like file records its scenes' layouts (``/scenes``, from the
    panoramas' recipe), for the oracle row. Each step is skipped when its output exists, and ``prepare_sun360``
    itself resumes, so an interrupted reproduction picks up here too. Each ``version`` has its
    own raw folder and dataset names (:func:`builtin_datasets`), so versions live side by side.
    """
    from lar_cli.data.germs import GermsConfig, prepare_germs
    from lar_cli.data.sun360 import Sun360Config, prepare_sun360
    from lar_cli.data.synthetic import recipe_scenes, write_synthetic_germs, write_synthetic_panoramas

    sun360_name, germs_name = builtin_datasets(version)
    scale = BUILTIN_SCALES[version]
    categories, per_category = categories or scale.categories, per_category or scale.per_category
    out_dir = Path(out_dir)
    raw = out_dir / ("raw" if version == 1 else f"raw-v{version}")
    sun360, germs = out_dir / f"{sun360_name}.h5", out_dir / f"{germs_name}.h5"
    if not sun360.is_file():
        if not (raw / "panoramas" / "recipe.json").is_file():  # the recipe is written last
            write_synthetic_panoramas(
                raw, categories=categories, per_category=per_category, seed=seed, quiet=quiet, version=version
            )
        config = Sun360Config(
            backbone="hog",
            view_size=64,
            thumbnails=32,
            val_fraction=scale.val_fraction,
            seed=seed,
            dataset=sun360_name,
        )
        prepare_sun360(raw / "panoramas", sun360, config, quiet=quiet, scenes=recipe_scenes(raw / "panoramas"))
    if not germs.is_file():
        write_synthetic_germs(raw, objects=objects or scale.objects, seed=seed, version=version)
        prepare_germs([raw / "germs"], germs, GermsConfig(seed=seed, dataset=germs_name), quiet=quiet)
    return [sun360, germs]


def tune_methods(files: Sequence[Path], methods: str | Sequence[str], options: TuneOptions) -> None:
    """``lar reproduce --tune N``: a study (``options``) for every method with hyper-parameters,
    on every file; a study that has its trials already costs nothing, so a rerun continues."""
    for data in files:
        for method in training_methods(methods):
            if not declared_space(get_method(method).config_class):
                continue  # nothing to search (chance)
            result = tune(data, method, options)
            best = "none complete" if result.best is None else f"{result.best:.4f}"
            note(
                f"tuned {result.target.study_name}: {result.done} trials, best validation accuracy {best}",
                options.quiet,
            )


@dataclass(frozen=True)
class ReproduceOptions:
    """How ``lar reproduce`` trains, evaluates and tabulates: one field per option of the
    command but DATA and ``--out``, the same name and default (tests/test_reproduce.py checks
    that they agree); results.json's settings record the fields of :data:`RECORDED`."""

    seeds: int = 5
    """Training seeds per method (0..N-1)."""
    methods: str | Sequence[str] = "all"
    """'all' (Table 1) or methods and groups (transfer, lookaround), comma-separated or a list."""
    benchmark_version: int = LATEST
    """Without data files: the built-in benchmark's version."""
    jobs: int = 1
    """Runs trained at once (local launcher), and runs evaluated at once."""
    launcher: str = "local"
    """Where the runs train: ``local`` or ``slurm`` (a SLURM job each, through submitit)."""
    slurm: SlurmOptions = SlurmOptions()
    """What each SLURM job asks for."""
    steps: Sequence[int] = (2, 3, 5)
    """The table's columns: accuracy after these steps."""
    starts: str | int = "all"
    """Evaluation start poses: all, spread or K."""
    tuned: str | Path | None = None
    """A ``lar tune`` TUNE_DIR: every method trains with its config chosen on validation there
    (defaults where it has no study: the table marks those rows)."""
    tune_trials: int | None = None
    """First run (or continue) a study of this many trials for every method with hyper-parameters."""
    tune_dir: str | Path | None = None
    """Where ``tune_trials`` puts its studies; None: OUT/tune."""
    per_T: bool = False
    """A run for every column's T (methods whose training depends on T) instead of reading the
    shorter columns off the run trained for the file's T."""
    wait: bool = False
    """Wait for another ``lar reproduce`` writing the same OUT instead of stopping."""
    tensorboard: bool = False
    """Every run (and tuning trial) also writes its metrics as TensorBoard events into its
    RUN_DIR/tensorboard; not a setting of the runs, so they resume with or without it."""
    quiet: bool = False
    """No progress bars or messages, errors only."""

    def tune_options(self, tune_dir: Path) -> TuneOptions:
        """The studies of ``tune_trials``: ``lar tune``'s defaults (random search, seed 0, at the
        file's T), into ``tune_dir``, on this command's workers."""
        return TuneOptions(
            out=tune_dir,
            trials=self.tune_trials,
            jobs=self.jobs,
            launcher=self.launcher,
            slurm=self.slurm,
            tensorboard=self.tensorboard,
            quiet=self.quiet,
        )


RECORDED = ("seeds", "methods", "launcher", "jobs", "steps", "starts", "per_T")  # results.json's settings


def _check_tuning(options: ReproduceOptions) -> None:
    if options.tune_trials is None:
        if options.tune_dir is not None:
            raise LarError("--tune-dir is where --tune N puts its studies: give --tune N too")
        return
    if options.tune_trials < 1:
        raise LarError(f"--tune must be at least 1 trial, not {options.tune_trials}")
    if options.tuned is not None:
        raise LarError("--tune N tunes into --tune-dir (default OUT/tune); --tuned reuses a TUNE_DIR: give one")


def reproduce(
    data_files: Sequence[str | Path],
    out_dir: str | Path,
    options: ReproduceOptions = ReproduceOptions(),
    trainer: Trainer | None = None,
) -> tuple[Outcome, list[Path]]:
    """Train what is missing, evaluate every run and write the results into ``out_dir``.

    Without ``data_files``, on the built-in benchmark of ``options.benchmark_version``. With
    ``tuned``, every method trains with its config chosen on validation by ``lar tune``; with
    ``tune_trials``, those studies are run (or continued) first, into ``tune_dir``. With
    ``per_T``, the methods whose training depends on T train a run for every column's T. One
    reproduction at a time writes ``out_dir``: another one there makes this a one-line error,
    or, with ``wait``, waits for it. ``trainer`` trains one :class:`Job` (the tests' stand-in;
    default :func:`train_job`)."""
    _check_tuning(options)
    if options.tensorboard:
        require_tensorboard()  # a missing package, before any run starts
    quiet, steps = options.quiet, options.steps
    out = Path(out_dir)
    make_folder(out, "an output folder")
    with writer_lock(
        out / LOCK_NAME, f"output folder {out}", options.wait, on_wait=lambda message: note(message, quiet)
    ):
        files = [Path(f) for f in data_files] or prepare_builtin_benchmark(
            out / "data", quiet=quiet, version=options.benchmark_version
        )
        tuned = options.tuned
        if options.tune_trials is not None:
            tuned = Path(options.tune_dir) if options.tune_dir is not None else out / "tune"
        # refuses bad input before any tuning (with --tune, against the configs its studies chose so far)
        jobs = plan(files, options.methods, options.seeds, out, tuned, options.per_T, steps, options.tensorboard)
        if options.tune_trials is not None:
            tune_methods(files, options.methods, options.tune_options(tuned))
            jobs = plan(files, options.methods, options.seeds, out, tuned, options.per_T, steps, options.tensorboard)
        outcome = run_jobs(jobs, trainer, options.jobs, options.launcher, options.slurm, out / "slurm", quiet)
        if outcome.failed:
            name, message = next(iter(outcome.failed.items()))
            job = next(j for j in jobs if j.name == name)
            raise LarError(
                f"{len(outcome.failed)} of {len(jobs)} runs failed (first: {name}: {message}); finished runs"
                f" are kept, rerun to resume; to see the failure: lar train {job.data} --method {job.method}"
                f" --seed {job.seed}{'' if job.T is None else f' --T {job.T}'} --out {job.run_dir} --resume"
            )
        records = evaluate_runs(
            [j.run_dir for j in jobs], steps, options.starts, quiet=quiet, jobs=options.jobs, variants=False
        )
        recorded = asdict(options)
        settings = {
            "data": [str(f) for f in files],
            **{key: recorded[key] for key in RECORDED},
            "methods": training_methods(options.methods),  # every word of the option, expanded
        }
        if options.tune_trials is not None:
            settings["tune"] = study_settings(options.tune_options(tuned))
        if not data_files:
            settings["benchmark_version"] = options.benchmark_version
        if tuned is not None:
            settings["tuned"] = str(tuned)
            settings["configs"] = config_provenance(jobs)
            mark_untuned(records, settings["configs"])
        return outcome, write_results(records, out, steps, settings)
