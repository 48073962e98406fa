"""The study of one (data file, method, T): validated before anything is written, kept by
Optuna (a journal file in its folder, or a database URL), drawn from by a sampler whose draws
depend on (seed, trial number, key) alone, and cleared of the trials of workers that died."""

from __future__ import annotations

import math
import os
import shutil
import socket
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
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

from lar_cli.app.train import TRAINING_SPLITS, check_T
from lar_cli.app.tune.space import SearchSpace, build_space, read_space_file
from lar_cli.core.errors import LarError, file_error, one_line
from lar_cli.core.provenance import sha256_file_cached
from lar_cli.data.viewgrid import open_viewgrid
from lar_cli.methods import get_method
from lar_cli.training.configs import Config, dataset_kind

TUNING_SPLITS = TRAINING_SPLITS  # what anything lar tune runs may read of the data file
SAMPLERS = ("random", "tpe")
JOURNAL = "study.journal"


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
