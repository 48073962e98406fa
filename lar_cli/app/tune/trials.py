"""One trial and the loop of a worker: draw a config, train it through ``train_run`` (as
``lar train`` would), score it on validation and tell the study; until the study has its
trials done, counting every worker's."""

from __future__ import annotations

import json
import os
import socket
import time
from collections.abc import Callable, Mapping
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any

import optuna
from optuna.trial import TrialState

from lar_cli.app.train import train_run
from lar_cli.app.tune.study import TUNING_SPLITS, Target, requeue
from lar_cli.core.errors import LarError, one_line
from lar_cli.core.locks import exclusive_lock
from lar_cli.data.viewgrid import open_viewgrid
from lar_cli.methods import get_method

VAL_STARTS = 16  # validation starts per instance for methods whose training does not score them
DONE_STATES = ("COMPLETE", "PRUNED")  # trials that count towards --trials


def as_text(value: Any) -> str:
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
    target: Target,
    params: Mapping[str, Any],
    run_dir: Path,
    seed: int,
    on_epoch: EpochHook | None = None,
    tensorboard: bool = False,
) -> float:
    """Train one config through ``train_run`` (as ``lar train`` would, ``tensorboard`` as
    ``--tensorboard``) and score it on validation."""
    config = target.config_for(params)
    overrides = [f"{k}={as_text(v)}" for k, v in config.to_dict().items()]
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
        tensorboard=tensorboard,
    )
    return validation_accuracy(run_dir, target, seed)


def _asking(folder: Path) -> AbstractContextManager[None]:
    """Serialise "count the trials, then ask for one" between the workers on this machine, so
    that workers sharing a study start no more trials between them than were asked for."""
    return exclusive_lock(folder / "ask.lock")


def counts(study: Any) -> tuple[int, int]:
    """(trials done: complete or pruned, trials running)."""
    states = [t.state.name for t in study.get_trials(deepcopy=False)]
    return sum(s in DONE_STATES for s in states), states.count("RUNNING")


def best_value(study: Any) -> float | None:
    values = [t.value for t in study.get_trials(deepcopy=False) if t.state.name == "COMPLETE"]
    return max(values) if values else None


def run_one_trial(
    target: Target, study: optuna.Study, trial: optuna.Trial, seed: int, prune: bool, tensorboard: bool = False
) -> str:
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
        value = train_trial(target, params, run_dir, seed, report if prune else None, tensorboard)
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
    target: Target,
    study: Any,
    n_trials: int,
    seed: int,
    deadline: float | None,
    prune: bool,
    bar: Any = None,
    tensorboard: bool = False,
) -> None:
    """Run trials until the study has ``n_trials`` done (counting other workers') or the deadline
    (``tensorboard``: every trial's metrics as TensorBoard events too).

    More failures in this call than trials asked for mean something is wrong with every
    config (not one unlucky draw): stop and say what the last one was.
    """
    failures = 0
    while deadline is None or time.monotonic() < deadline:
        with _asking(target.folder):
            done, running = counts(study)
            if done + running >= n_trials:
                break
            trial = study.ask()
        error = run_one_trial(target, study, trial, seed, prune, tensorboard)
        if error:
            failures += 1
            if failures > n_trials:
                raise LarError(f"{failures} trials of {target.study_name} failed (last: {error})")
        if bar is not None:
            show_progress(bar, study, n_trials)


def show_progress(bar: Any, study: Any, n_trials: int) -> None:
    """The bar at the study's trials done (every worker's), with the best validation accuracy."""
    bar.n = min(counts(study)[0], n_trials)
    best = best_value(study)
    bar.set_postfix_str(f"best val {best:.3f}" if best is not None else "", refresh=True)
