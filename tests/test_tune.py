"""lar tune: the declared search space and --space edits, seeded random search, resuming after
a kill -9, the test split never read, workers sharing a study, the outputs and the CLI."""

from __future__ import annotations

import csv
import json
from dataclasses import fields
from pathlib import Path

import numpy as np
import optuna
import pytest

from lar_cli.app import tune as tuning
from lar_cli.app.train import resolve_config
from lar_cli.core.errors import LarError
from lar_cli.data.motions import block_motions
from lar_cli.data.viewgrid import (
    GridSpec,
    open_viewgrid,
)
from lar_cli.training.configs import LookaheadConfig, NeuralConfig, PriorConfig
from lar_cli.training.space import Choice, IntUniform, LogUniform, Uniform
from tests._train_data import write_split_features
from tests.conftest import kill_group, lar_subprocess, run_cli, wait_for, watch_test_split

# A few tenths of a second per trial on the planted file.
SMALL = {"max_epochs": 3, "hidden": 16, "batch_size": 8, "val_starts": 4, "min_epoch_episodes": 64}


def planted_grid(path: Path, dataset: str = "planted", seed: int = 0, instances: int = 120) -> Path:
    """Every view shows its class's prototype plus noise: any working learning rate finds it,
    one too small to move the weights in three epochs stays near chance."""
    classes, dim = 4, 8
    rng = np.random.default_rng(seed)
    prototypes = rng.normal(size=(classes, dim))
    labels = rng.permutation(np.arange(instances) % classes)
    feats = prototypes[labels][:, None, None, :] + 0.8 * rng.normal(size=(instances, 2, 3, dim))
    grid = GridSpec((0, 180), (0, 120, 240), True, True)
    return write_split_features(path, dataset, feats, labels, grid, block_motions(1, 1))


@pytest.fixture(scope="module")
def planted(tmp_path_factory) -> Path:
    return planted_grid(tmp_path_factory.mktemp("data") / "planted.h5")


def space_file(folder: Path, spec: dict, name: str = "space.json") -> Path:
    path = folder / name
    path.write_text(json.dumps(spec))
    return path


def lr_only(folder: Path, low: float = 1e-6, high: float = 1e-1) -> Path:
    """Only the learning rate searched, every other option fixed small."""
    return space_file(folder, {"declared": False, "search": {"lr": {"log": [low, high]}}, "fixed": SMALL})


def tune_into(data: Path, method: str, out: Path, **options) -> tuning.TuneResult:
    """``tuning.tune`` of ``method`` on ``data`` into ``out``, with these options."""
    return tuning.tune(data, method, tuning.TuneOptions(out=out, **options))


def trials_csv(result: tuning.TuneResult) -> list[dict[str, str]]:
    with open(result.target.folder / "trials.csv", newline="") as handle:
        return list(csv.DictReader(handle))


def files_under(folder: Path) -> set[Path]:
    return {p for p in folder.rglob("*")} if folder.exists() else set()


# ------------------------------------------------------------------------------------- the space


def test_each_family_declares_its_search_space_beside_its_fields():
    space = tuning.declared_space(LookaheadConfig)
    assert isinstance(space["lr"], LogUniform) and isinstance(space["weight_decay"], LogUniform)
    assert isinstance(space["dropout"], Uniform) and isinstance(space["lambda"], Uniform)
    assert isinstance(space["cell"], Choice) and {"batch_size", "view_dropout", "actor_lr", "teacher"} <= set(space)
    assert set(tuning.declared_space(PriorConfig)) == {"lr", "l2", "mc_samples", "mc_pool_per_class"}
    assert "cell" not in tuning.declared_space(NeuralConfig)  # the single-view net has no memory
    for config_class in (LookaheadConfig, PriorConfig):  # every declared range is valid for its field
        tuning.build_space(config_class())


REJECTED = {"actor_head": "clamp", "actor_norm": True, "baseline": "batch", "detach_target": False}


def test_what_validation_rejected_is_an_option_but_not_searched(tmp_path):
    """docs/tune.md: out of the declared space, but an old run's config.json, a best.json that
    chose them (both read as lar train --config reads them) and a --space file still take them."""
    assert not set(REJECTED) & set(tuning.declared_space(LookaheadConfig))
    for name, content in (
        ("config.json", {"method": "lookahead-active-rnn", "hparams": REJECTED}),
        ("best.json", REJECTED),
    ):
        (tmp_path / name).write_text(json.dumps(content))
        loaded = resolve_config(LookaheadConfig(), tmp_path / name, []).to_dict()
        assert {key: loaded[key] for key in REJECTED} == REJECTED
    searched = tuning.build_space(LookaheadConfig(), {"search": {"detach_target": {"choice": [True, False]}}})
    assert searched.ranges["detach_target"] == Choice((True, False))


def test_a_space_file_narrows_replaces_and_fixes():
    space = tuning.build_space(
        LookaheadConfig(),
        {
            "search": {"lr": [1e-3, 1e-2], "hidden": [8, 32], "dropout": {"choice": [0.0, 0.5]}},
            "fixed": {"max_epochs": 2, "cell": "lstm"},
        },
    )
    assert space.ranges["lr"] == LogUniform(1e-3, 1e-2)  # keeps the declared log scale
    assert space.ranges["hidden"] == IntUniform(8, 32)  # an int option gets an integer range
    assert space.ranges["dropout"] == Choice((0.0, 0.5)) and "cell" not in space.ranges
    assert space.fixed == {"max_epochs": 2, "cell": "lstm"}
    only = tuning.build_space(LookaheadConfig(), {"declared": False, "search": {"lambda": [0, 1]}})
    assert list(only.ranges) == ["lambda"]


@pytest.mark.parametrize(
    "spec, message",
    [
        ({"search": {"nope": [1, 2]}}, r"unknown key 'nope' \(valid keys: .*actor_head.*weight_decay"),
        ({"fixed": {"nope": 1}}, r"unknown key 'nope'"),
        ({"search": {"lr": [0.1, 0.01]}}, r"lr: the range 0.1..0.01 is empty"),
        ({"search": {"cell": {"choice": []}}}, r"cell: the range is empty"),
        ({"search": {"lr": ["a", "b"]}}, r"lr: a log range is two numbers"),
        ({"search": {"lr": {"log": [0, 1]}}}, r"log range must be above 0"),
        ({"search": {"cell": ["rnn", "gru"]}}, r"cell range: bad option cell='gru'"),
        ({"search": {"hidden": [1.5, 4]}}, r"integer range needs integer ends"),
        ({"search": {"dropout": [0.0, 1.0]}}, r"dropout range: bad option dropout=1.0 \(must be in \[0, 1\)\)"),
        ({"fixed": {"batch_size": 1}}, r"fixed: bad option batch_size=1"),
        ({"search": {"lr": 3}}, r"lr: expected \[low, high\]"),
        ({"grid": {}}, r"unknown section 'grid'"),
        ({"declared": False}, r"nothing left to search"),
    ],
)
def test_a_bad_space_is_one_line_error(spec, message):
    with pytest.raises(LarError, match=message):
        tuning.build_space(LookaheadConfig(), spec, "space.json")


# ------------------------------------------------------------------------------------- searching


def test_a_small_study_finds_the_planted_region_and_keeps_it(tmp_path, planted):
    result = tune_into(planted, "single-view", tmp_path / "tune", trials=6, space_file=lr_only(tmp_path), quiet=True)
    rows = trials_csv(result)
    assert [r["state"] for r in rows] == ["COMPLETE"] * 6 and result.done == 6
    by_lr = sorted(rows, key=lambda r: float(r["lr"]))
    assert float(by_lr[0]["lr"]) < 1e-5 < 1e-3 < float(by_lr[-1]["lr"])  # the draws span the range
    best = json.loads((result.target.folder / "best.json").read_text())
    assert best["chosen_on"] == "validation" and best["val_acc"] == max(float(r["val_acc"]) for r in rows)
    assert best["hparams"]["lr"] > 1e-4  # a learning rate far too low does not win
    assert best["val_acc"] > float(by_lr[0]["val_acc"]) + 0.2
    assert {r["seed"] for r in rows} == {"0"} and all(float(r["seconds"]) > 0 for r in rows)
    assert (result.target.folder / "trials.png").read_bytes()[:4] == b"\x89PNG"
    # best.json is a config lar train accepts, and trains the chosen learning rate
    run_cli(
        "train",
        planted,
        "--method",
        "single-view",
        "--config",
        result.target.folder / "best.json",
        "--out",
        tmp_path / "run",
        "--quiet",
    )
    assert json.loads((tmp_path / "run" / "config.json").read_text())["hparams"] == best["hparams"]


def test_the_same_seed_gives_the_same_trials_and_a_rerun_continues(tmp_path, planted):
    space = space_file(tmp_path, {"search": {"lr": [1e-3, 1e-1]}, "fixed": SMALL})
    params = []
    for out, n in (("a", 3), ("b", 3), ("b", 5)):  # b's rerun asks for 5: it adds two
        result = tune_into(planted, "single-view", tmp_path / out, trials=n, seed=7, space_file=space, quiet=True)
        params.append([{k: r[k] for k in ("trial", "lr", "dropout", "weight_decay")} for r in trials_csv(result)])
    assert params[0] == params[1] and params[2][:3] == params[0] and len(params[2]) == 5
    other = tune_into(planted, "single-view", tmp_path / "c", trials=3, seed=8, space_file=space, quiet=True)
    assert [r["lr"] for r in trials_csv(other)] != [r["lr"] for r in params[0]]


def test_a_prior_method_is_scored_on_validation_episodes(tmp_path, planted):
    space = space_file(
        tmp_path, {"declared": False, "search": {"l2": [1e-4, 1e-2]}, "fixed": {"epochs": 3, "mc_samples": 4}}
    )
    result = tune_into(planted, "seqdp", tmp_path / "tune", trials=2, space_file=space, quiet=True)
    assert result.done == 2 and 0.0 <= result.best <= 1.0


def test_the_test_split_is_never_read(tmp_path, planted, monkeypatch):
    """Every HDF5 access goes through h5py's Group; any of the test split's fails the trial."""
    touched = watch_test_split(monkeypatch, fail=True)
    with pytest.raises(AssertionError):  # the instrument works: a full open checks the test split
        open_viewgrid(planted)
    touched.clear()
    for method, spec in (
        ("single-view", {"search": {"lr": [1e-3, 1e-1]}, "fixed": SMALL}),
        ("seqdp", {"fixed": {"epochs": 2, "mc_samples": 4}}),
    ):
        result = tune_into(
            planted,
            method,
            tmp_path / "tune",
            trials=2,
            space_file=space_file(tmp_path, spec, f"{method}.json"),
            quiet=True,
        )
        assert [r["state"] for r in trials_csv(result)] == ["COMPLETE", "COMPLETE"]  # a failed trial would hide it
    assert touched == []


# ------------------------------------------------------------------------------------- bad input


def test_another_data_file_or_T_is_refused_and_nothing_written(tmp_path, planted):
    space = lr_only(tmp_path)
    tune_into(planted, "single-view", tmp_path / "tune", trials=1, space_file=space, quiet=True)
    before = {p: p.stat().st_mtime_ns for p in files_under(tmp_path / "tune")}
    other = planted_grid(tmp_path / "other.h5", seed=3)  # the same dataset name, other contents
    result = run_cli(
        "tune", other, "--method", "single-view", "--out", tmp_path / "tune", "--space", space, "--trials", 2, expect=2
    )
    assert "was started on another data file (sha256" in result.output and len(result.output.splitlines()) == 1
    result = run_cli(
        "tune", planted, "--method", "single-view", "--out", tmp_path / "tune", "--space", space, "--T", 3, expect=2
    )
    assert "is for T=2, not T=3" in result.output
    assert {p: p.stat().st_mtime_ns for p in files_under(tmp_path / "tune")} == before


@pytest.mark.parametrize(
    "args, message",
    [
        (("--method", "nope"), "unknown method 'nope'"),
        (("--method", "chance"), "no hyper-parameters to search"),
        (("--method", "lookahead-active-rnn-average"), "tune 'lookahead-active-rnn'"),
        (("--method", "single-view", "--T", "99"), "T=99 is outside"),
        (("--method", "single-view", "--trials", "0"), "--trials must be at least 1"),
        (("--method", "single-view", "--space", "missing.json"), "missing.json: no such file"),
        (("--method", "single-view", "--storage", "nodb://x"), "--storage nodb://x: cannot open it"),
    ],
)
def test_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path, planted, args, message):
    result = run_cli("tune", planted, *args, "--out", tmp_path / "tune", expect=2)
    assert message in result.output and len(result.output.strip().splitlines()) == 1
    assert not (tmp_path / "tune").exists()


# ------------------------------------------------------------------------------------- faults


@pytest.mark.slow
def test_a_kill_9_mid_trial_fails_that_trial_and_the_rerun_finishes_the_study(tmp_path, planted):
    space = space_file(
        tmp_path,
        {
            "declared": False,
            "search": {"lr": {"log": [1e-3, 1e-1]}},
            "fixed": {**SMALL, "max_epochs": 40, "patience": 40},
        },
    )
    args = (
        "tune",
        planted,
        "--method",
        "single-view",
        "--trials",
        3,
        "--out",
        tmp_path / "tune",
        "--space",
        space,
        "--quiet",
    )
    folder = tmp_path / "tune" / "planted" / "single-view"
    proc = lar_subprocess(*args, start_new_session=True)
    try:  # trial 0 done and trial 1 a few epochs in
        wait_for(
            lambda: (
                len((folder / "trials" / "0001" / "metrics.jsonl").read_text().splitlines()) >= 2
                if (folder / "trials" / "0001" / "metrics.jsonl").is_file()
                else False
            ),
            120,
            "trial 1 to train",
        )
    finally:
        kill_group(proc)
    result = tune_into(planted, "single-view", tmp_path / "tune", trials=3, space_file=space, quiet=True)
    rows = trials_csv(result)
    assert result.stale == [1] and result.done == 3
    assert [r["state"] for r in rows] == ["COMPLETE", "FAIL", "COMPLETE", "COMPLETE"]
    assert rows[1]["error"] == "interrupted" and rows[2]["lr"] == rows[1]["lr"]  # its draw is tried again
    assert not (folder / "trials" / "0001").exists()  # the half-trained run is gone


@pytest.mark.slow
def test_two_local_workers_share_one_study(tmp_path, planted):
    space = space_file(tmp_path, {"search": {"lr": [1e-3, 1e-1]}, "fixed": SMALL})
    result = tune_into(planted, "single-view", tmp_path / "tune", trials=4, space_file=space, jobs=2, quiet=True)
    assert result.done == 4 and [r["state"] for r in trials_csv(result)] == ["COMPLETE"] * 4
    storage = optuna.storages.JournalStorage(
        optuna.storages.journal.JournalFileBackend(str(tuning.journal_path(result.target)))
    )
    study = optuna.load_study(study_name=result.target.study_name, storage=storage)
    assert len({t.user_attrs["pid"] for t in study.trials}) == 2  # both workers ran trials


# ------------------------------------------------------------------------------------- the CLI


def test_lar_tune_end_to_end_and_summary(tmp_path, planted):
    space = lr_only(tmp_path, 1e-3, 1e-1)
    out = tmp_path / "tune"
    result = run_cli("tune", planted, "--method", "single-view", "--trials", 2, "--out", out, "--space", space)
    assert "planted/single-view: 2 trials done, best validation accuracy at T=2" in result.output
    assert {p.name for p in (out / "planted" / "single-view").iterdir()} >= {
        "best.json",
        "trials.csv",
        "trials.png",
        "trials",
    }
    table = run_cli("tune", "--summary", out).output.splitlines()
    assert table[0].startswith("| dataset | method | T | trials | val acc |")
    assert table[2].startswith("| planted | single-view | 2 | 2 |") and "lr=" in table[2]
    assert "needs DATA.h5 and --method" in run_cli("tune", expect=2).output
    assert "holds no tuned study" in run_cli("tune", "--summary", tmp_path, expect=2).output


def test_the_options_are_the_commands_own():
    """TuneOptions is lar tune's options: a field per option, the same name and default."""
    from lar_cli.cli import tune as tune_command

    defaults = tune_command.command.make_context("lar", []).params  # as the command receives them
    slurm = tune_command.slurm_from(
        defaults.pop("slurm_partition"), defaults.pop("slurm_time"), defaults.pop("slurm_cpus")
    )
    options = tuning.TuneOptions()
    assert {f.name: getattr(options, f.name) for f in fields(options)} == {
        **{k: v for k, v in defaults.items() if k not in ("data", "method", "summary_dir")},
        "slurm": slurm,
    }


# ------------------------------------------------------------------------------------- lar reproduce --tuned


def test_reproduce_tuned_trains_the_chosen_configs_and_marks_the_defaults(tmp_path, planted, monkeypatch):
    from lar_cli.app import reproduce as rep
    from lar_cli.app import train_run
    from lar_cli.core.runs import RunDir

    tune_into(planted, "single-view", tmp_path / "tune", trials=2, space_file=lr_only(tmp_path, 1e-3, 1e-1), quiet=True)
    small = space_file(tmp_path, SMALL, "small.json")
    real = rep.train_job

    def trainer(job):  # the tuned job as lar reproduce trains it; the untuned one small, to stay fast
        if job.config_file is not None or job.method == "chance":
            return real(job)
        train_run(job.data, job.method, job.run_dir, seed=job.seed, config_file=small, resume=True, quiet=True)

    out = tmp_path / "out"
    monkeypatch.setattr(rep, "train_job", trainer)
    result = run_cli(
        "reproduce",
        planted,
        "--methods",
        "chance,single-view,random-recurrent",
        "--seeds",
        1,
        "--out",
        out,
        "--tuned",
        tmp_path / "tune",
        "--steps",
        "1,2",
        "--quiet",
    )
    best = json.loads((tmp_path / "tune" / "planted" / "single-view" / "best.json").read_text())
    trained = RunDir(out / "runs" / "planted" / "single-view" / "seed0").read_config()["hparams"]
    assert trained == best["hparams"]
    lines = result.output.splitlines()
    assert (
        lines[0].startswith("<!-- configs: ")
        and '"config": "tuned"' in lines[0]
        and '"chosen_on": "validation"' in lines[0]
    )
    rows = {line.split("|")[2].strip(): line for line in lines if line.startswith("|")}
    assert {"Random views (recurrent) (defaults)", "Single view (neural net)", "Chance"} <= set(
        rows
    )  # chance: nothing to tune
    settings = json.loads((out / "results.json").read_text())["settings"]
    assert settings["configs"]["planted/single-view"]["config"] == "tuned"
    assert settings["configs"]["planted/random-recurrent"] == {"config": "defaults"}
    # a best.json chosen on another file is refused
    other = planted_grid(tmp_path / "other.h5", seed=5)
    assert (
        "was chosen on another data file"
        in run_cli(
            "reproduce",
            other,
            "--methods",
            "single-view",
            "--out",
            tmp_path / "o2",
            "--tuned",
            tmp_path / "tune",
            expect=2,
        ).output
    )


def test_prune_stops_trials_below_the_median(tmp_path, planted):
    space = space_file(
        tmp_path,
        {
            "declared": False,
            "search": {"lr": {"log": [1e-7, 1e-1]}},
            "fixed": {**SMALL, "max_epochs": 6, "patience": 6},
        },
    )
    result = tune_into(planted, "single-view", tmp_path / "tune", trials=8, space_file=space, prune=True, quiet=True)
    states = [r["state"] for r in trials_csv(result)]
    assert result.done == 8 and "PRUNED" in states and states[:3] == ["COMPLETE"] * 3  # 3 startup trials


def test_a_database_storage_holds_the_study_and_a_rerun_continues_it(tmp_path, planted):
    url = f"sqlite:///{tmp_path / 'studies.db'}"
    space = lr_only(tmp_path, 1e-3, 1e-1)
    first = tune_into(planted, "single-view", tmp_path / "a", trials=1, space_file=space, storage=url, quiet=True)
    assert not tuning.journal_path(first.target).exists()  # the study is in the database
    again = tune_into(planted, "single-view", tmp_path / "b", trials=2, space_file=space, storage=url, quiet=True)
    assert again.done == 2 and [r["trial"] for r in trials_csv(again)] == ["0", "1"]


# ------------------------------------------------------------------------------ lar reproduce --tune N


@pytest.fixture
def small_declared_space(monkeypatch):
    """The declared space narrowed to lr, every other option fixed small: trials of a blink."""
    original = tuning.build_space

    def small(defaults, spec=None, where="--space"):
        narrow = {"declared": False, "search": {"lr": {"log": [1e-3, 1e-1]}}, "fixed": SMALL}
        return original(defaults, narrow if spec is None else spec, where)

    monkeypatch.setattr(tuning.study, "build_space", small)  # where plan_study finds it


def test_reproduce_tune_tunes_every_method_then_trains_the_chosen_configs_per_T(
    tmp_path, planted, small_declared_space
):
    from lar_cli.core.runs import RunDir

    out = tmp_path / "out"
    study = out / "tune" / "planted" / "single-view"
    tune_into(planted, "single-view", out / "tune", trials=1, quiet=True)  # a study begun earlier
    first_trial = (study / "trials.csv").read_text().splitlines()[1]
    args = ["reproduce", planted, "--methods", "chance,single-view,random-recurrent", "--seeds", 1, "--out", out]
    lines = run_cli(*args, "--tune", 2, "--per-T", "--steps", "1,2", "--quiet").stdout.splitlines()
    for method in ("single-view", "random-recurrent"):  # each tuned with 2 trials; chance has nothing to tune
        rows = (out / "tune" / "planted" / method / "trials.csv").read_text().splitlines()[1:]
        assert [r.split(",")[1] for r in rows] == ["COMPLETE", "COMPLETE"]
    assert (study / "trials.csv").read_text().splitlines()[1] == first_trial  # the study was continued
    assert not (out / "tune" / "planted" / "chance").exists()
    best = json.loads((out / "tune" / "planted" / "random-recurrent" / "best.json").read_text())
    for folder, T in (("random-recurrent", 2), ("random-recurrent-T1", 1)):  # the T=1 run: the config chosen at T=2
        config = RunDir(out / "runs" / "planted" / folder / "seed0").read_config()
        assert config["hparams"] == best["hparams"] and config["T"] == T
    assert not (out / "runs" / "planted" / "single-view-T1").exists()  # single-view does not depend on T
    assert lines[0].startswith("<!-- configs: ") and '"chosen_on": "validation"' in lines[0]
    assert "(defaults)" not in "\n".join(lines)
    assert lines[-1] == (
        "- planted: each column from runs trained for its T, except Chance, Single view (neural net),"
        " Random views (average): T=1 read off runs trained for T=2"
    )
    settings = json.loads((out / "results.json").read_text())["settings"]
    assert settings["tune"]["trials"] == 2 and settings["tuned"] == str(out / "tune")
    provenance = settings["configs"]["planted/random-recurrent"]
    assert provenance["config"] == "tuned" and provenance["chosen_at_T"] == 2 and provenance["trials_complete"] == 2
    again = run_cli(*args, "--tune", 2, "--per-T", "--steps", "1,2").output  # a rerun: nothing tuned or trained
    assert "0 runs trained, 4 already finished" in again
    assert len((study / "trials.csv").read_text().splitlines()) == 3


# ------------------------------------------------------------------------------ lar tune --launcher slurm


def test_lar_tune_launcher_slurm_runs_workers_as_submitit_jobs(tmp_path, planted, monkeypatch):
    pytest.importorskip("submitit", reason="submitit (lar[slurm]) is not installed")
    import os

    from lar_cli.app.slurm import SlurmOptions
    from lar_cli.cli import tune as tune_command

    asked = []

    def local_cluster(partition, time_min, cpus):  # what the options asked for, on submitit's local executor
        asked.append((partition, time_min, cpus))
        return SlurmOptions(partition, time_min, cpus, cluster="local")

    monkeypatch.setattr(tune_command, "slurm_from", local_cluster)
    out = tmp_path / "tune"
    args = ["tune", planted, "--method", "single-view", "--trials", 2, "--out", out, "--space", lr_only(tmp_path)]
    result = run_cli(*args, "--launcher", "slurm", "--slurm-partition", "p", "--slurm-cpus", 1, "--slurm-time", 5)
    assert "2 trials done" in result.output and asked == [("p", 5, 1)]
    folder = out / "planted" / "single-view"
    storage = optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(str(folder / "study.journal")))
    study = optuna.load_study(study_name="planted/single-view", storage=storage)
    assert [t.state.name for t in study.trials] == ["COMPLETE", "COMPLETE"]
    assert {t.user_attrs["pid"] for t in study.trials} != {os.getpid()}  # trained in the job, not here
    assert any((folder / "slurm").iterdir())  # submitit's job folder, beside the study
