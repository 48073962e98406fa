"""lar reproduce: planning jobs, skipping finished runs, parallel and SLURM (submitit) launching,
and writing the tables and the plot. Training is a stand-in here (tests/evalkit.py)."""

from __future__ import annotations

import json
import os
import signal
from dataclasses import fields

import pytest

from lar_cli.app import reproduce as rep
from lar_cli.core.errors import LarError
from lar_cli.core.processes import job_threads
from lar_cli.core.runs import RunDir
from lar_cli.methods import registry
from lar_cli.methods.base import Group, Method
from tests.conftest import (
    needs_proc,
    run_cli,
    signal_main_process_when,
)
from tests.evalkit import make_run, stand_in_trainer, toy_grid


@pytest.fixture
def two_datasets(tmp_path):
    return [toy_grid(tmp_path / "a.h5", seed=1, dataset="toy-a"), toy_grid(tmp_path / "b.h5", seed=2, dataset="toy-b")]


def _trained_by(job) -> dict:
    return json.loads((job.run_dir / "trained-by.json").read_text())


def test_methods_to_train(toy_methods):
    assert rep.training_methods("all") == ["chance", "template"]  # the readout is not trained
    assert rep.training_methods("template-first,chance") == ["chance", "template"]  # table order, via parent
    with pytest.raises(LarError, match="unknown method 'nope'"):
        rep.training_methods("chance,nope")


def test_plan_lays_out_runs_and_refuses_clashes(tmp_path, two_datasets, toy_methods):
    jobs = rep.plan(two_datasets, "all", 3, tmp_path / "out")
    assert len(jobs) == 2 * 2 * 3
    assert {j.run_dir.relative_to(tmp_path / "out").as_posix() for j in jobs} >= {
        "runs/toy-a/chance/seed0",
        "runs/toy-b/template/seed2",
    }
    with pytest.raises(LarError, match="is dataset 'toy-a' again"):
        rep.plan([two_datasets[0], two_datasets[0]], "all", 1, tmp_path / "out")
    make_run(tmp_path / "out" / "runs" / "toy-a" / "chance" / "seed0", two_datasets[1], "chance")
    with pytest.raises(LarError, match="holds a run of other settings"):  # a run from other data is in the way
        rep.plan(two_datasets, "all", 1, tmp_path / "out")
    with pytest.raises(LarError, match="--seeds"):
        rep.plan(two_datasets, "all", 0, tmp_path / "x")


def test_finished_runs_are_skipped(tmp_path, two_datasets, toy_methods):
    jobs = rep.plan(two_datasets[:1], "all", 2, tmp_path / "out")
    make_run(jobs[0].run_dir, jobs[0].data, jobs[0].method, jobs[0].seed)  # finished before
    calls = []
    outcome = rep.run_jobs(jobs, trainer=lambda job: (calls.append(job), stand_in_trainer(job)))
    assert outcome.skipped == [jobs[0]] and calls == jobs[1:]
    assert rep.run_jobs(jobs, trainer=calls.append).skipped == jobs and len(calls) == 3  # nothing left


def test_a_finished_run_of_other_defaults_is_not_reused(tmp_path, two_datasets):
    """Defaults change between versions: a finished run trained with others is refused in one
    line that names the setting, instead of landing in the new table."""
    job = next(j for j in rep.plan(two_datasets[:1], "active-rnn", 1, tmp_path / "out"))
    make_run(job.run_dir, job.data, job.method, job.seed)
    rep.plan(two_datasets[:1], "active-rnn", 1, tmp_path / "out")  # the same settings: reusable
    run = RunDir(job.run_dir)
    config = run.read_config()
    config["hparams"]["baseline"] = "batch" if config["hparams"]["baseline"] == "majority" else "majority"
    run.config_path.write_text(json.dumps(config))
    with pytest.raises(LarError, match=r"holds a run of other settings \(baseline='(batch|majority)' \(now"):
        rep.plan(two_datasets[:1], "active-rnn", 1, tmp_path / "out")


def test_parallel_jobs_run_in_worker_processes_with_shared_threads(tmp_path, two_datasets, toy_methods):
    jobs = rep.plan(two_datasets[:1], "all", 2, tmp_path / "out")
    outcome = rep.run_jobs(jobs, trainer=stand_in_trainer, n_jobs=2, quiet=True)
    assert sorted(outcome.done) == sorted(j.name for j in jobs) and not outcome.failed
    for job in jobs:
        note = _trained_by(job)
        assert note["pid"] != os.getpid() and note["threads"] == job_threads(2)
        assert RunDir(job.run_dir).is_finished()


def test_a_failed_job_is_reported_and_the_others_kept(tmp_path, two_datasets, toy_methods, monkeypatch):
    monkeypatch.setitem(
        registry._REGISTRY,
        "broken",
        type("Broken", (Method,), {"name": "broken", "label": "Broken", "group": Group.OURS}),
    )
    with pytest.raises(LarError, match=r"1 of 2 runs failed \(first: toy-a/broken/seed0: the last line"):
        rep.reproduce(
            two_datasets[:1],
            tmp_path / "out",
            rep.ReproduceOptions(seeds=1, methods="chance,broken", quiet=True),
            trainer=stand_in_trainer,
        )
    assert RunDir(tmp_path / "out" / "runs" / "toy-a" / "chance" / "seed0").is_finished()


def test_lar_reproduce_end_to_end_and_resume(tmp_path, two_datasets, toy_methods, monkeypatch):
    calls = []
    monkeypatch.setattr(rep, "train_job", lambda job: (calls.append(job.name), stand_in_trainer(job)))
    out = tmp_path / "out"
    args = ["reproduce", *two_datasets, "--seeds", "2", "--out", out, "--steps", "2,3"]
    first = run_cli(*args, "--quiet").stdout
    assert len(calls) == 2 * 2 * 2
    assert "| Ours | Template (test) |" in first and "Template first view (test)" in first
    for name in ("results.md", "results.tex", "accuracy.png", "results.json"):
        assert (out / name).is_file()
    assert (out / "results.md").read_text() == first
    saved = json.loads((out / "results.json").read_text())
    assert saved["settings"]["seeds"] == 2 and len(saved["records"]) == 2 * 2 * 3  # 3 rows a dataset
    again = run_cli(*args).output  # stdout and stderr
    assert len(calls) == 8  # all finished: nothing trained again
    assert "0 runs trained, 8 already finished" in again
    body = [line for line in again.splitlines() if line.startswith("|")]
    assert body == [line for line in first.splitlines() if line.startswith("|")]


def test_per_T_trains_a_run_for_every_column_and_the_table_says_so(tmp_path, two_datasets, toy_methods, monkeypatch):
    calls = []
    monkeypatch.setattr(rep, "train_job", lambda job: (calls.append(job.name), stand_in_trainer(job)))
    out = tmp_path / "out"
    args = ["reproduce", two_datasets[0], "--seeds", "2", "--out", out, "--steps", "1,2,3", "--quiet"]
    table = run_cli(*args, "--per-T").stdout
    trained = [f"toy-a/template{T}/seed{s}" for T in ("", "-T1", "-T2") for s in (0, 1)]
    assert sorted(calls) == sorted(["toy-a/chance/seed0", "toy-a/chance/seed1", *trained])  # chance ignores T
    for T in (1, 2):
        assert RunDir(out / "runs" / "toy-a" / f"template-T{T}" / "seed1").read_config()["T"] == T
    assert "- toy-a: each column from runs trained for its T, except Chance: T=1, 2 read off runs trained for T=3" in (
        table
    )
    assert r"\footnotesize toy-a: each column from runs trained for its T" in (out / "results.tex").read_text()
    saved = json.loads((out / "results.json").read_text())
    assert saved["settings"]["per_T"] is True and {r["T"] for r in saved["records"]} == {1, 2, 3}
    run_cli(*args, "--per-T")
    assert len(calls) == 8  # a rerun trains nothing again
    read_off = run_cli(*[tmp_path / "other" if a == out else a for a in args]).stdout
    assert "- toy-a: T=1, 2 read off runs trained for T=3" in read_off


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--tune", "0"], "--tune must be at least 1 trial"),
        (["--tune", "2", "--tuned", "t"], "give one"),
        (["--tune-dir", "t"], "give --tune N too"),
    ],
)
def test_bad_tuning_options_are_one_line_errors(tmp_path, two_datasets, toy_methods, extra, message):
    result = run_cli("reproduce", two_datasets[0], "--out", tmp_path / "out", *extra, expect=2)
    assert message in result.output and len(result.output.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_slurm_launcher_through_submitit_local_executor(tmp_path, two_datasets, toy_methods):
    pytest.importorskip("submitit", reason="submitit (lar[slurm]) is not installed")
    slurm = rep.SlurmOptions(partition="ignored-locally", time_min=5, cpus=1, cluster="local")
    outcome, paths = rep.reproduce(
        two_datasets[:1],
        tmp_path / "out",
        rep.ReproduceOptions(seeds=1, methods="chance", launcher="slurm", slurm=slurm, steps=(2,), quiet=True),
        trainer=stand_in_trainer,
    )
    assert list(outcome.done) == ["toy-a/chance/seed0"] and not outcome.failed
    job = rep.plan(two_datasets[:1], "chance", 1, tmp_path / "out")[0]
    assert _trained_by(job)["pid"] != os.getpid() and _trained_by(job)["threads"] == 1
    assert any((tmp_path / "out" / "slurm").iterdir())  # submitit's job folder
    assert "toy-a T=2" in paths[0].read_text()


def test_the_options_are_the_commands_own():
    """ReproduceOptions is lar reproduce's options but DATA and --out: a field per option, the
    same name and default (as the command parses it)."""
    from lar_cli.cli import reproduce as reproduce_command
    from lar_cli.cli.eval import parse_steps
    from lar_cli.evaluation import parse_starts

    defaults = reproduce_command.command.make_context("lar", []).params  # as the command receives them
    slurm = reproduce_command.slurm_from(
        defaults.pop("slurm_partition"), defaults.pop("slurm_time"), defaults.pop("slurm_cpus")
    )
    parsed = {"steps": parse_steps, "starts": parse_starts, "benchmark_version": int}
    options = rep.ReproduceOptions()
    assert {f.name: getattr(options, f.name) for f in fields(options)} == {
        **{k: parsed.get(k, lambda v: v)(v) for k, v in defaults.items() if k not in ("data", "out")},
        "slurm": slurm,
    }


def test_builtin_benchmark_runs_the_real_preparation_pipeline(tmp_path):
    """No data argument: synthetic raw data -> prepare sun360 (hog) and prepare germs."""
    from lar_cli.data.viewgrid import open_viewgrid

    files = rep.prepare_builtin_benchmark(tmp_path, categories=3, per_category=5, objects=4, quiet=True)
    sun360, germs = (open_viewgrid(f) for f in files)
    assert (sun360.meta.dataset, germs.meta.dataset) == ("synthetic-sun360-v2", "synthetic-germs-v2")
    assert sun360.meta.backbone == "hog" and sun360.has_views and sun360.meta.grid.shape == (12, 12)
    assert sum(sun360.sizes.values()) == 15 and len(sun360.meta.classes) == 3
    assert germs.meta.grid.shape[0] == 1 and len(germs.meta.classes) == 4
    stamp = [f.stat().st_mtime_ns for f in files]
    assert rep.prepare_builtin_benchmark(tmp_path, categories=3, per_category=5, objects=4, quiet=True) == files
    assert [f.stat().st_mtime_ns for f in files] == stamp  # reused, not rebuilt


def test_both_benchmark_versions_live_side_by_side_in_one_folder(tmp_path):
    """Version 1 keeps the names earlier tables were made with; version 2 has its own."""
    from lar_cli.data.viewgrid import open_viewgrid

    small = dict(categories=3, per_category=5, objects=4, quiet=True)
    old = rep.prepare_builtin_benchmark(tmp_path, version=1, **small)
    new = rep.prepare_builtin_benchmark(tmp_path, **small)
    assert [open_viewgrid(f).meta.dataset for f in old] == ["synthetic-sun360", "synthetic-germs"]
    assert [open_viewgrid(f).meta.dataset for f in new] == ["synthetic-sun360-v2", "synthetic-germs-v2"]
    # a quarter of each category's 4 non-test panoramas validates in version 2; in version 1 a
    # tenth rounds to none, and every category of 3 or more gives validation one anyway
    assert [open_viewgrid(files[0]).sizes["val"] for files in (old, new)] == [3, 3]
    recipes = [json.loads((tmp_path / raw / "panoramas" / "recipe.json").read_text()) for raw in ("raw", "raw-v2")]
    assert [r["version"] for r in recipes] == [1, 2]
    bad = run_cli("reproduce", "--benchmark-version", "3", "--out", tmp_path / "x", expect=2)
    assert "--benchmark-version" in bad.output and "Traceback" not in bad.output


# ------------------------------------------------------------ interrupted, as real processes

SEEDS = 20  # "chance" trains in a blink: many runs keep the pool busy while the signal lands


def _signal_mid_run(tmp_path, sig: int) -> tuple[list, int, str]:
    """Run ``lar reproduce --jobs 2`` as a real process, send ``sig`` to its main process alone
    once a run has finished, and check that its whole process tree ended.

    Returns the command's arguments, its exit status and its stderr."""
    data = toy_grid(tmp_path / "toy.h5")
    out = tmp_path / "out"
    args = ["reproduce", data, "--methods", "chance", "--seeds", str(SEEDS), "--out", out, "--quiet"]
    tree, returncode, stderr = signal_main_process_when(
        [*args, "--jobs", "2"], lambda: any(out.glob("runs/toy/chance/seed*/finished.json")), "a finished run", sig
    )
    assert len(tree) >= 2, "the two training processes were running"
    assert not (out / "results.md").exists() and len(_finished(out)) < SEEDS, "the signal must land mid-run"
    return args, returncode, stderr


def _finished(out) -> list:
    return list(out.glob("runs/toy/chance/seed*/finished.json"))


@needs_proc
def test_killed_reproduce_leaves_no_training_process_behind(tmp_path):
    _, code, _ = _signal_mid_run(tmp_path, signal.SIGKILL)
    assert code == -signal.SIGKILL


@needs_proc
def test_sigterm_stops_reproduce_cleanly_and_the_rerun_keeps_finished_runs(tmp_path):
    args, code, stderr = _signal_mid_run(tmp_path, signal.SIGTERM)
    assert code == 143
    assert stderr.strip() == "Error: terminated (SIGTERM); finished work is kept, rerun the same command to resume"
    finished = len(_finished(tmp_path / "out"))
    assert finished >= 1
    again = run_cli(*args[:-1]).output  # one job at a time: nothing to spawn
    assert f"{SEEDS - finished} runs trained, {finished} already finished" in again


def test_a_method_that_needs_another_run_brings_it_and_trains_after_it(tmp_path):
    """transferred-look-around needs the same seed's look-around run: reproduce plans that run
    too, points the transfer to it, and trains it first."""
    data = toy_grid(tmp_path / "toy.h5")
    assert "look-around" not in rep.training_methods("all")  # Table 1 stays the paper's
    assert rep.training_methods("transfer") == ["transferred-look-around", "fine-tuned-look-around", "look-around"]
    everything = rep.training_methods("all,transfer,lookaround")
    assert set(everything) == set(rep.training_methods("all")) | {
        "transferred-look-around", "fine-tuned-look-around", "look-around", "look-around-one-view",
        "look-around-random", "look-around-large-moves", "look-around-best-open-loop",
    }  # fmt: skip
    assert rep.training_methods("transferred-look-around") == ["transferred-look-around", "look-around"]
    jobs = rep.plan([data], "transferred-look-around", 2, tmp_path / "out")
    needed = {j.seed: j.run_dir for j in jobs if j.method == "look-around"}
    for job in (j for j in jobs if j.method == "transferred-look-around"):
        assert job.overrides == (f"policy_from={needed[job.seed].resolve()}",)
    order = []
    rep.run_jobs(jobs, trainer=lambda job: order.append(job.method))
    assert order == ["look-around", "look-around", "transferred-look-around", "transferred-look-around"]
