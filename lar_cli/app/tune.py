"""``lar tune``: a method's hyper-parameters chosen on validation by random search, on Optuna.

The paper chose every method's hyper-parameters "for overall accuracy on a validation set
through iterative search over random combinations" (Bergstra & Bengio 2012). A study here is
one (data file, method, T): each trial draws a config from the method's declared search space
(``option(space=...)`` in :mod:`lar_cli.training.configs`, narrowed or replaced by ``--space``),
trains it through :func:`lar_cli.training.train_run` -- the very function ``lar train`` runs --
and scores it by its validation accuracy at T. The test split is never opened: the data file is
opened with train and val only (:data:`TUNING_SPLITS`), and so is every trial's.

Optuna keeps the study (a journal file in the study's folder by default, or a database URL that
workers on several machines share); it is why a rerun continues, why a trial whose worker was
killed is marked failed instead of poisoning the study, and why ``tpe`` is one word away. The
workers are local processes (``--jobs``) or SLURM jobs through submitit (``--launcher slurm``).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import shutil
import socket
import time
import zlib
from collections.abc import Callable, Mapping, Sequence
from contextlib import AbstractContextManager, closing
from dataclasses import dataclass, field, fields
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import optuna
from optuna.distributions import (
    CategoricalDistribution,
    FloatDistribution,
    IntDistribution,
)
from optuna.trial import TrialState

from lar_cli import __version__
from lar_cli.app.jobs import check_launcher, launch
from lar_cli.app.slurm import SlurmOptions
from lar_cli.app.train import TRAINING_SPLITS, check_T, read_config_file
from lar_cli.core.errors import LarError, file_error, one_line
from lar_cli.core.locks import exclusive_lock
from lar_cli.core.progress import progress_enabled
from lar_cli.core.provenance import (
    atomic_path,
    read_json,
    sha256_file_cached,
    utc_now,
    write_json_atomic,
    write_text_atomic,
)
from lar_cli.data.viewgrid import open_viewgrid
from lar_cli.methods import get_method
from lar_cli.training.configs import Config, dataset_kind, parse_value, user_key
from lar_cli.training.space import Choice, IntUniform, LogUniform, Range, Uniform

TUNING_SPLITS = TRAINING_SPLITS  # what anything lar tune runs may read of the data file
SAMPLERS = ("random", "tpe")
JOURNAL = "study.journal"
VAL_STARTS = 16  # validation starts per instance for methods whose training does not score them
SPACE_SECTIONS = ("search", "fixed", "declared")
RANGE_KINDS = {"log": LogUniform, "uniform": Uniform, "int": IntUniform, "choice": Choice}
DONE_STATES = ("COMPLETE", "PRUNED")  # trials that count towards --trials


# ------------------------------------------------------------------------------------- the space


@dataclass(frozen=True)
class SearchSpace:
    """What a study searches (user key -> range) and what it fixes (user key -> value)."""

    ranges: dict[str, Range]
    fixed: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"search": {k: r.describe() for k, r in self.ranges.items()}, "fixed": self.fixed}


def declared_space(config_class: type[Config]) -> dict[str, Range]:
    """The ranges a method's config declares beside its fields, in field order."""
    return {user_key(f): f.metadata["space"] for f in fields(config_class) if f.metadata.get("space")}


def _field_types(defaults: Config) -> dict[str, type]:
    """User key -> the Python type of that option."""
    return {user_key(f): type(getattr(defaults, f.name)) for f in fields(defaults)}


def _parse_range(key: str, spec: Any, declared: Range | None, kind: type, where: str) -> Range:
    """One ``search`` entry: ``[low, high]`` (the declared kind, else by the option's type),
    ``{"log"|"uniform"|"int": [low, high]}`` or ``{"choice": [values...]}``."""
    if isinstance(spec, dict) and len(spec) == 1 and next(iter(spec)) in RANGE_KINDS:
        name, ends = next(iter(spec.items()))
    elif isinstance(spec, list):
        name = next(
            (n for n, cls in RANGE_KINDS.items() if isinstance(declared, cls) and n != "choice"),
            "int" if kind is int else "uniform" if kind is float else "choice",
        )
        ends = spec
    else:
        raise LarError(
            f'{where}: {key}: expected [low, high], {{"log": [low, high]}}, {{"uniform": ...}},'
            f' {{"int": ...}} or {{"choice": [values]}}, not {json.dumps(spec)}'
        )
    if not isinstance(ends, list) or not ends:
        raise LarError(f"{where}: {key}: the range is empty")
    if name == "choice":
        return Choice(tuple(ends))
    if len(ends) != 2 or not all(isinstance(e, (int, float)) and not isinstance(e, bool) for e in ends):
        raise LarError(f"{where}: {key}: a {name} range is two numbers [low, high], not {json.dumps(ends)}")
    low, high = ends
    if not (math.isfinite(low) and math.isfinite(high)) or low > high:
        raise LarError(f"{where}: {key}: the range {low:g}..{high:g} is empty")
    if name == "log" and low <= 0:
        raise LarError(f"{where}: {key}: a log range must be above 0, not from {low:g}")
    if name == "int" or kind is int:
        if kind is not int or not (float(low).is_integer() and float(high).is_integer()):
            raise LarError(
                f"{where}: {key}: {'an integer range needs integer ends' if kind is int else f'is a {kind.__name__} option, not an integer'}"
            )
        return IntUniform(int(low), int(high))
    return RANGE_KINDS[name](float(low), float(high))


def check_range(defaults: Config, key: str, rng: Range, where: str) -> None:
    """Every end (or choice) of ``rng`` must be a valid value of the option ``key``."""
    for value in rng.ends():
        defaults.with_values({key: value}, f"{where}: {key} range")


def build_space(defaults: Config, spec: Mapping[str, Any] | None = None, where: str = "--space") -> SearchSpace:
    """The declared space of ``defaults``'s config, with a ``--space`` file's edits applied.

    ``spec`` holds up to three sections: ``search`` (key -> range, replacing the declared
    one), ``fixed`` (key -> value, not searched) and ``declared`` (false: search only the
    ``search`` keys). Keys the method does not have are refused with the valid ones listed.
    """
    spec = dict(spec or {})
    unknown = [k for k in spec if k not in SPACE_SECTIONS]
    if unknown:
        raise LarError(f"{where}: unknown section {', '.join(map(repr, unknown))} (valid: {', '.join(SPACE_SECTIONS)})")
    search, fixed, keep = spec.get("search", {}), spec.get("fixed", {}), spec.get("declared", True)
    if not isinstance(search, dict) or not isinstance(fixed, dict) or not isinstance(keep, bool):
        raise LarError(f"{where}: 'search' and 'fixed' must be JSON objects and 'declared' true or false")
    declared = declared_space(type(defaults))
    valid = defaults.keys()
    bad = [k for k in [*search, *fixed] if k not in valid]
    if bad:
        listing = ", ".join(sorted(valid)) if valid else "none: this method has no options"
        raise LarError(
            f"{where}: unknown key{'s' if len(bad) > 1 else ''} {', '.join(map(repr, bad))} (valid keys: {listing})"
        )
    both = sorted(set(search) & set(fixed))
    if both:
        raise LarError(f"{where}: {', '.join(both)} both searched and fixed")
    types = _field_types(defaults)
    ranges = {k: r for k, r in declared.items() if keep and k not in fixed}
    for key, item in search.items():
        ranges[key] = _parse_range(key, item, declared.get(key), types[key], where)
    for key, rng in ranges.items():
        check_range(defaults, key, rng, where)
    defaults.with_values(fixed, f"{where}: fixed")
    if not ranges:
        raise LarError(
            f"{where}: nothing left to search"
            if declared
            else "this method has no hyper-parameters to search (declare a space or give --space)"
        )
    return SearchSpace(ranges, {k: parse_value(v, types[k]) for k, v in fixed.items()})


def read_space_file(path: str | Path, defaults: Config) -> SearchSpace:
    """:func:`build_space` from a JSON ``--space`` file; errors name the file."""
    path = Path(path)
    spec = read_json(path)
    if not isinstance(spec, dict):
        raise file_error(path, "must hold a JSON object (sections search, fixed, declared)")
    return build_space(defaults, spec, str(path))


# ------------------------------------------------------------------------------------- the study


@dataclass(frozen=True)
class Target:
    """One study, resolved and validated before anything is written."""

    data: Path
    data_sha256: str
    dataset: str
    kind: str
    method: str
    T: int
    folder: Path  # TUNE_DIR/<dataset>/<method>
    defaults: Config
    space: SearchSpace

    @property
    def study_name(self) -> str:
        return f"{self.dataset}/{self.method}"

    def identity(self) -> dict[str, Any]:
        """What must agree for a rerun to continue the study (kept in its user attributes)."""
        return {"data_sha256": self.data_sha256, "dataset": self.dataset, "method": self.method, "T": self.T}

    def config_for(self, params: Mapping[str, Any]) -> Config:
        """The full config of a trial: defaults for the dataset kind <- fixed values <- drawn ones."""
        return self.defaults.with_values({**self.space.fixed, **params}, f"trial of {self.study_name}")

    def trial_dir(self, number: int) -> Path:
        return self.folder / "trials" / f"{number:04d}"


def plan_study(
    data: str | Path, method: str, out: str | Path, T: int | None = None, space_file: str | Path | None = None
) -> Target:
    """Validate the method, the data, T and the space; return the study's :class:`Target`."""
    impl = get_method(method)
    method = impl.name
    if impl.readout_of is not None:
        raise LarError(f"'{method}' is not trained on its own: tune '{impl.readout_of}', whose run it reads")
    data = Path(data)
    meta = open_viewgrid(data, TUNING_SPLITS).meta
    T = meta.default_T if T is None else int(T)
    check_T(T, meta.grid.shape)
    kind = dataset_kind(meta)
    defaults = impl.config_class.for_kind(kind)
    space = read_space_file(space_file, defaults) if space_file is not None else build_space(defaults)
    return Target(
        data.resolve(),
        sha256_file_cached(data),
        meta.dataset,
        kind,
        method,
        T,
        Path(out) / meta.dataset / method,
        defaults,
        space,
    )


def journal_path(target: Target) -> Path:
    return target.folder / JOURNAL


def open_storage(target: Target, url: str | None, create: bool) -> Any:
    """The study's storage: the folder's journal file, or a database URL; None when the journal
    does not exist yet and ``create`` is false (a study that was never started)."""
    if url is not None:
        try:
            return optuna.storages.RDBStorage(url)
        except Exception as exc:  # any driver's failure to connect or parse is the user's URL
            raise LarError(f"--storage {url}: cannot open it ({one_line(exc, first=True)})") from None
    path = journal_path(target)
    if not path.is_file() and not create:
        return None
    path.parent.mkdir(parents=True, exist_ok=True)
    return optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(str(path)))


def check_identity(study: Any, target: Target) -> None:
    """A rerun continues only the study of this very data file and T."""
    old = study.user_attrs.get("lar")
    if old is None:
        return
    if old.get("data_sha256") != target.data_sha256:
        raise file_error(
            target.data,
            f"the study in {target.folder} was started on another data file"
            f" (sha256 {str(old.get('data_sha256'))[:12]}, this one {target.data_sha256[:12]});"
            " use another --out",
        )
    if old.get("T") != target.T:
        raise LarError(f"the study in {target.folder} is for T={old.get('T')}, not T={target.T}; use another --out")


def existing_study(target: Target, url: str | None) -> Any | None:
    """The study if it was started before (checked against ``target``), without writing anything."""
    storage = open_storage(target, url, create=False)
    if storage is None or target.study_name not in optuna.get_all_study_names(storage):
        return None
    study = optuna.load_study(study_name=target.study_name, storage=storage)
    check_identity(study, target)
    return study


class TrialSeededSampler(optuna.samplers.BaseSampler):
    """Random search whose draws depend on (seed, trial number, key) alone.

    Optuna's own RandomSampler draws from one generator in the order trials are asked for, so
    a resumed study or a second worker would repeat or reshuffle the draws; here trial k of a
    seed always gets the same config, whichever process runs it and whenever.
    """

    def __init__(self, seed: int):
        self.seed = seed

    def infer_relative_search_space(self, study: Any, trial: Any) -> dict[str, Any]:
        return {}  # every key is drawn on its own: nothing relative to learn

    def sample_relative(self, study: Any, trial: Any, search_space: dict[str, Any]) -> dict[str, Any]:
        return {}

    def sample_independent(self, study: Any, trial: Any, name: str, distribution: Any) -> Any:
        rng = np.random.default_rng([self.seed, trial.number, zlib.crc32(name.encode())])
        if isinstance(distribution, CategoricalDistribution):
            return distribution.choices[int(rng.integers(len(distribution.choices)))]
        low, high = distribution.low, distribution.high
        if isinstance(distribution, IntDistribution):
            return int(rng.integers(low, high + 1))
        if isinstance(distribution, FloatDistribution) and distribution.log:
            return float(min(high, math.exp(rng.uniform(math.log(low), math.log(high)))))
        return float(min(high, rng.uniform(low, high)))


def make_sampler(name: str, seed: int) -> Any:
    if name == "random":
        return TrialSeededSampler(seed)
    if name == "tpe":
        return optuna.samplers.TPESampler(seed=seed)
    raise LarError(f"unknown sampler '{name}' (choose from {', '.join(SAMPLERS)})")


def open_study(target: Target, url: str | None, sampler: str, seed: int, prune: bool = False) -> Any:
    """The study, created on first use with its identity recorded."""
    optuna.logging.set_verbosity(optuna.logging.WARNING)  # no INFO line per trial: there is a bar
    pruner = optuna.pruners.MedianPruner(n_startup_trials=3, n_warmup_steps=1) if prune else optuna.pruners.NopPruner()
    study = optuna.create_study(
        storage=open_storage(target, url, create=True),
        study_name=target.study_name,
        direction="maximize",
        sampler=make_sampler(sampler, seed),
        pruner=pruner,
        load_if_exists=True,
    )
    check_identity(study, target)
    if "lar" not in study.user_attrs:
        study.set_user_attr("lar", target.identity())
    return study


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


def requeue(study: optuna.Study, number: int, params: Mapping[str, Any]) -> None:
    """Fail an unfinished trial and queue its config again, so its draw is not lost."""
    study.tell(number, state=TrialState.FAIL)
    study.enqueue_trial(dict(params), user_attrs={"retry_of": number}, skip_if_exists=False)


def fail_stale_trials(study: optuna.Study) -> list[int]:
    """Requeue the RUNNING trials whose worker on this host is gone (a kill -9, a crash), so the
    study neither waits for them nor loses their draws; their half-trained runs are removed.

    A trial run on another host is left alone: this process cannot tell whether it still runs.
    """
    host, stale = socket.gethostname(), []
    for trial in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        attrs = trial.user_attrs
        if attrs.get("host") != host or _alive(int(attrs.get("pid", -1))):
            continue
        requeue(study, trial.number, trial.params)
        if attrs.get("dir"):
            shutil.rmtree(attrs["dir"], ignore_errors=True)
        stale.append(trial.number)
    return stale


# ------------------------------------------------------------------------------------- one trial


def _as_text(value: Any) -> str:
    """A value as ``--set`` text that parses back to exactly it."""
    if isinstance(value, bool):
        return "true" if value else "false"
    return repr(value) if isinstance(value, float) else str(value)


def validation_accuracy(run_dir: Path, target: Target, seed: int) -> float:
    """The run's validation accuracy at T: its best epoch's (as early stopping chose it), or,
    for a method whose training does not score episodes, its agent's on fixed validation starts."""
    summary = json.loads((run_dir / "finished.json").read_text(encoding="utf-8"))
    if "best_val_acc" in summary:
        return float(summary["best_val_acc"][-1])
    from lar_cli.core.runs import RunDir
    from lar_cli.env import ViewGridEnv
    from lar_cli.evaluation.protocol import Protocol, accuracy_per_step

    grid = open_viewgrid(target.data, TUNING_SPLITS)
    env = ViewGridEnv(grid.load_split("val"), grid.meta)
    agent = get_method(target.method).load_agent(RunDir(run_dir))
    per_step, _ = accuracy_per_step(agent, env, target.T, Protocol(starts=VAL_STARTS, seed=seed), quiet=True)
    return per_step[-1] / 100.0


EpochHook = Callable[[dict[str, Any]], None]


def train_trial(
    target: Target, params: Mapping[str, Any], run_dir: Path, seed: int, on_epoch: EpochHook | None = None
) -> float:
    """Train one config through ``train_run`` (as ``lar train`` would) and score it on validation."""
    from lar_cli.app import train_run

    config = target.config_for(params)
    overrides = [f"{k}={_as_text(v)}" for k, v in config.to_dict().items()]
    train_run(
        target.data,
        target.method,
        out=run_dir,
        seed=seed,
        T=target.T,
        overrides=overrides,
        overwrite=True,
        quiet=True,
        on_epoch=on_epoch,
    )
    return validation_accuracy(run_dir, target, seed)


def _asking(folder: Path) -> AbstractContextManager[None]:
    """Serialise "count the trials, then ask for one" between the workers on this machine, so
    that workers sharing a study start no more trials between them than were asked for."""
    return exclusive_lock(folder / "ask.lock")


def _counts(study: Any) -> tuple[int, int]:
    """(trials done: complete or pruned, trials running)."""
    states = [t.state.name for t in study.get_trials(deepcopy=False)]
    return sum(s in DONE_STATES for s in states), states.count("RUNNING")


def best_value(study: Any) -> float | None:
    values = [t.value for t in study.get_trials(deepcopy=False) if t.state.name == "COMPLETE"]
    return max(values) if values else None


def run_one_trial(target: Target, study: optuna.Study, trial: optuna.Trial, seed: int, prune: bool) -> str:
    """Draw, train, score and tell one trial; returns the error of a failed one ("" otherwise).

    A config that cannot train fails its trial, not the study. An interruption (Ctrl-C,
    SIGTERM) fails and requeues the trial before it propagates, as a later run would.
    """
    began = time.perf_counter()
    run_dir = target.trial_dir(trial.number)
    for key, attr in (("host", socket.gethostname()), ("pid", os.getpid()), ("seed", seed), ("dir", str(run_dir))):
        trial.set_user_attr(key, attr)
    params = {key: rng.draw(trial, key) for key, rng in target.space.ranges.items()}

    def report(record: dict[str, Any]) -> None:
        trial.report(float(record["val_acc"][-1]), int(record["epoch"]))
        if trial.should_prune():
            raise optuna.TrialPruned()

    try:
        value = train_trial(target, params, run_dir, seed, report if prune else None)
    except optuna.TrialPruned:
        trial.set_user_attr("seconds", time.perf_counter() - began)
        study.tell(trial, state=TrialState.PRUNED)
        return ""
    except KeyboardInterrupt:
        requeue(study, trial.number, params)
        raise
    except Exception as exc:  # noqa: BLE001 - any error of a trial is recorded with it
        error = one_line(exc)
        trial.set_user_attr("error", error)
        trial.set_user_attr("seconds", time.perf_counter() - began)
        study.tell(trial, state=TrialState.FAIL)
        return error
    trial.set_user_attr("seconds", time.perf_counter() - began)
    study.tell(trial, value)
    return ""


def work(
    target: Target, study: Any, n_trials: int, seed: int, deadline: float | None, prune: bool, bar: Any = None
) -> None:
    """Run trials until the study has ``n_trials`` done (counting other workers') or the deadline.

    More failures in this call than trials asked for mean something is wrong with every
    config (not one unlucky draw): stop and say what the last one was.
    """
    failures = 0
    while deadline is None or time.monotonic() < deadline:
        with _asking(target.folder):
            done, running = _counts(study)
            if done + running >= n_trials:
                break
            trial = study.ask()
        error = run_one_trial(target, study, trial, seed, prune)
        if error:
            failures += 1
            if failures > n_trials:
                raise LarError(f"{failures} trials of {target.study_name} failed (last: {error})")
        if bar is not None:
            show_progress(bar, study, n_trials)


def show_progress(bar: Any, study: Any, n_trials: int) -> None:
    """The bar at the study's trials done (every worker's), with the best validation accuracy."""
    bar.n = min(_counts(study)[0], n_trials)
    best = best_value(study)
    bar.set_postfix_str(f"best val {best:.3f}" if best is not None else "", refresh=True)


# ------------------------------------------------------------------------------------- outputs


def _trial_rows(study: Any) -> tuple[list[str], list[dict[str, Any]]]:
    trials = study.get_trials(deepcopy=False)
    keys = list(dict.fromkeys(k for t in trials for k in t.params))
    rows = [
        {
            "trial": t.number,
            "state": t.state.name,
            "val_acc": "" if t.value is None else repr(t.value),
            "seconds": f"{t.user_attrs.get('seconds', 0.0):.2f}",
            "seed": t.user_attrs.get("seed", ""),
            **{k: _as_text(t.params[k]) if k in t.params else "" for k in keys},
            "error": t.user_attrs.get("error", "interrupted" if t.state == TrialState.FAIL else ""),
        }
        for t in trials
    ]
    return ["trial", "state", "val_acc", "seconds", "seed", *keys, "error"], rows


def write_trials_csv(study: Any, path: Path) -> None:
    header, rows = _trial_rows(study)
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=header, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    write_text_atomic(path, buffer.getvalue())


def plot_trials(study: Any, path: Path, title: str) -> None:
    """Validation accuracy of every complete trial against its number, and the best so far."""
    from lar_cli.evaluation.plots import pyplot

    plt = pyplot()
    done = [(t.number, t.value) for t in study.get_trials(deepcopy=False) if t.state.name == "COMPLETE"]
    fig, ax = plt.subplots(figsize=(6, 4))
    if done:
        numbers, values = zip(*done)
        ax.plot(numbers, values, "o", alpha=0.6, label="trial")
        ax.step(numbers, [max(values[: i + 1]) for i in range(len(values))], where="post", label="best so far")
        ax.legend(loc="lower right")
    ax.set_xlabel("trial")
    ax.set_ylabel("validation accuracy at T")
    ax.set_title(title)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


def best_config(target: Target, study: Any, sampler: str) -> dict[str, Any] | None:
    """The chosen config as ``lar train --config`` reads it (``hparams``), with how it was chosen."""
    complete = [t for t in study.get_trials(deepcopy=False) if t.state.name == "COMPLETE"]
    if not complete:
        return None
    best = max(complete, key=lambda t: (t.value, -t.number))
    return {
        "hparams": target.config_for(best.params).to_dict(),
        "chosen_on": "validation",
        "objective": "validation accuracy at T (best epoch)",
        "method": target.method,
        "dataset": target.dataset,
        "data": str(target.data),
        "data_sha256": target.data_sha256,
        "T": target.T,
        "trial": best.number,
        "val_acc": best.value,
        "params": dict(best.params),
        "trials_complete": len(complete),
        "sampler": sampler,
        "space": target.space.to_dict(),
        "lar_version": __version__,
        "created": utc_now(),
    }


def write_outputs(target: Target, study: Any, sampler: str) -> list[Path]:
    """best.json (when a trial completed), trials.csv and trials.png in the study's folder."""
    folder = target.folder
    paths = [folder / "trials.csv", folder / "trials.png"]
    write_trials_csv(study, paths[0])
    plot_trials(study, paths[1], f"{target.dataset} / {target.method} (T={target.T})")
    chosen = best_config(target, study, sampler)
    if chosen is not None:
        write_json_atomic(folder / "best.json", chosen)
        paths.insert(0, folder / "best.json")
    return paths


# ------------------------------------------------------------------------------------- the command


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
        initial=min(_counts(study)[0], n_trials),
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
    return TuneResult(target, _counts(study)[0], stale, best_value(study), paths)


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


# ------------------------------------------------------------------------------------- summary


def find_studies(tune_dir: str | Path) -> list[Path]:
    """Every best.json under TUNE_DIR/<dataset>/<method>/, sorted."""
    root = Path(tune_dir)
    if not root.is_dir():
        raise file_error(root, "no such directory")
    return sorted(root.glob("*/*/best.json"))


def read_best(path: Path) -> dict[str, Any]:
    """A best.json, checked enough to be used as a config."""
    loaded = read_config_file(path)
    whole = json.loads(path.read_text(encoding="utf-8"))
    if whole.get("chosen_on") != "validation" or not isinstance(loaded, dict):
        raise file_error(path, "is not a best.json written by lar tune")
    return whole


def summary_table(tune_dir: str | Path) -> str:
    """The chosen configs under ``tune_dir`` as a Markdown table (the searched keys only)."""
    found = [read_best(p) for p in find_studies(tune_dir)]
    if not found:
        raise file_error(Path(tune_dir), "holds no tuned study (no */*/best.json)")
    lines = ["| dataset | method | T | trials | val acc | chosen config |", "| --- | --- | --- | --- | --- | --- |"]
    for best in found:
        chosen = ", ".join(
            f"{k}={_as_text(v) if not isinstance(v, float) else f'{v:.4g}'}" for k, v in best["params"].items()
        )
        lines.append(
            f"| {best['dataset']} | {best['method']} | {best['T']} | {best['trials_complete']} |"
            f" {100 * best['val_acc']:.2f} | {chosen} |"
        )
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------ lar reproduce --tuned


def tuned_config(tune_dir: str | Path, data: Path, data_sha: str, dataset: str, method: str, T: int) -> Path | None:
    """The best.json chosen for ``method`` on this very data file and T, or None without a study.

    A best.json chosen on another file or for another T is an error, not a silent default.
    """
    path = Path(tune_dir) / dataset / method / "best.json"
    if not path.is_file():
        return None
    best = read_best(path)
    if best.get("data_sha256") != data_sha:
        raise file_error(path, f"was chosen on another data file than {data} (sha256 differs); tune it again")
    if best.get("T") != T:
        raise file_error(path, f"was chosen for T={best.get('T')}; lar reproduce trains {dataset} at T={T}")
    return path


def config_provenance(jobs: Sequence[Any]) -> dict[str, dict[str, Any]]:
    """dataset/method -> which config its runs used: the tuned best.json (chosen on validation,
    with its trial and validation accuracy) or the method's defaults."""
    rows: dict[str, dict[str, Any]] = {}
    for job in jobs:
        key = f"{job.dataset}/{job.method}"
        if key in rows:
            continue
        if job.config_file is None:
            rows[key] = {"config": "defaults"}
            continue
        best = read_best(Path(job.config_file))
        rows[key] = {
            "config": "tuned",
            "best_json": str(job.config_file),
            "chosen_on": best["chosen_on"],
            "chosen_at_T": best["T"],
            "trial": best["trial"],
            "val_acc": best["val_acc"],
            "trials_complete": best["trials_complete"],
            "sampler": best.get("sampler"),
            "params": best["params"],
        }
    return rows


def mark_untuned(records: list[dict[str, Any]], provenance: Mapping[str, Mapping[str, Any]]) -> None:
    """Label the table rows whose method ran on its defaults (on every dataset, or on some), so a
    tuned table never passes an untuned row off as tuned. Methods with nothing to tune are not marked."""
    untuned: dict[str, list[str]] = {}
    datasets: dict[str, set[str]] = {}
    for record in records:
        trained = record.get("run_method", record["method"])
        if not declared_space(get_method(trained).config_class):
            continue
        datasets.setdefault(record["method"], set()).add(record["dataset"])
        if provenance.get(f"{record['dataset']}/{trained}", {}).get("config") == "defaults":
            untuned.setdefault(record["method"], []).append(record["dataset"])
    for record in records:
        where = sorted(set(untuned.get(record["method"], [])))
        if where:
            every = set(where) == datasets[record["method"]]
            record["label"] += " (defaults)" if every else f" (defaults on {', '.join(where)})"
