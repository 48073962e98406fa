"""``lar train`` end to end: run directory contents, refusals, errors, kill and resume."""

from __future__ import annotations

import json
import signal
import subprocess
import time

import pytest
import torch

from lar_cli.core.provenance import sha256_file, source_commit
from lar_cli.core.runs import RunDir
from tests._train_data import FAST, tiny_benchmark
from tests.conftest import lar_subprocess, run_cli


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return tiny_benchmark(tmp_path_factory.mktemp("data"))


def _sets(*pairs: str) -> list[str]:
    return [arg for pair in pairs for arg in ("--set", pair)]


def test_train_writes_a_complete_run_directory(data, tmp_path):
    out = tmp_path / "run"
    result = run_cli("train", data, "--method", "random-recurrent", "--T", "3", "--out", out, *_sets(*FAST))
    assert "best epoch" in result.output
    run = RunDir(out)
    config = json.loads(run.config_path.read_text())
    assert config["method"] == "random-recurrent" and config["T"] == 3 and config["seed"] == 0
    assert config["data_sha256"] == sha256_file(data) and config["dataset"] == "synthetic-sun360"
    assert config["hparams"]["max_epochs"] == 4 and config["lar_version"]
    assert config["lar_commit"] == source_commit()  # the training code, which results tables name
    assert len(run.read_metrics()) == 4 and run.has_checkpoint("best") and run.has_checkpoint("last")
    assert run.is_finished()
    # a finished run is not overwritten by accident ...
    again = run_cli("train", data, "--method", "random-recurrent", "--T", "3", "--out", out, expect=2)
    assert "holds a finished run" in again.output and "Traceback" not in again.output
    # ... but is on request
    run_cli(
        "train",
        data,
        "--method",
        "random-recurrent",
        "--T",
        "2",
        "--out",
        out,
        "--overwrite",
        *_sets(*FAST, "max_epochs=1"),
    )
    assert json.loads(run.config_path.read_text())["T"] == 2 and len(run.read_metrics()) == 1


@pytest.mark.parametrize(
    "args, message",
    [
        (["--method", "nope"], "unknown method 'nope' (choose from: chance, single-view"),
        (["--method", "active-rnn", "--set", "lambda=1"], "unknown config key 'lambda'"),
        (["--method", "active-rnn", "--set", "lr"], "expected key=value"),
        (["--method", "active-rnn", "--T", "25"], "T=25 is outside 1..24"),
        (["--method", "lookahead-active-rnn-average"], "train 'lookahead-active-rnn'"),
        (["--method", "active-rnn", "--set", "cell=gru"], "bad option cell='gru' (choose from rnn, lstm)"),
        (
            ["--method", "random-recurrent", "--set", "hidden=0", "--set", "dropout=1"],
            "bad option hidden=0 (must be > 0), dropout=1.0 (must be in [0, 1))",
        ),
    ],
)
def test_bad_options_give_one_line_errors(data, tmp_path, args, message):
    result = run_cli("train", data, *args, "--out", tmp_path / "r", expect=2)
    assert message in result.output and len(result.output.strip().splitlines()) == 1
    assert not (tmp_path / "r").exists()  # nothing half-started is left behind


def test_a_bad_data_file_is_named(tmp_path):
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not hdf5")
    result = run_cli("train", bad, "--method", "single-view", "--out", tmp_path / "r", expect=2)
    assert "bad.h5: not a readable HDF5 file" in result.output


def _logged(run: RunDir) -> int:
    """Complete metric lines so far (a line may be half-written while we look)."""
    if not run.metrics_path.is_file():
        return 0
    return run.metrics_path.read_text(encoding="utf-8").count("\n")


def _numbers(run: RunDir) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "seconds"} for r in run.read_metrics()]


def _kill_after_epochs(proc: subprocess.Popen, run: RunDir, epochs: int, timeout: float) -> None:
    """SIGKILL ``proc`` as soon as ``run`` has logged ``epochs`` epochs; fail clearly if it
    ends first or never gets there (the process is killed whatever happens)."""
    try:
        deadline = time.monotonic() + timeout
        while _logged(run) < epochs and proc.poll() is None:
            if time.monotonic() > deadline:
                pytest.fail(f"{_logged(run)} epochs logged in {timeout:.0f} s, waiting for {epochs}")
            time.sleep(0.01)
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
    finally:
        if proc.poll() is None:
            proc.kill()
        _, stderr = proc.communicate(timeout=30)  # reaps it and closes its pipes
    if proc.returncode != -signal.SIGKILL:
        pytest.fail(
            f"the run ended with exit {proc.returncode} after {_logged(run)} epochs before it could be"
            f" killed (make it longer if it finished):\n{stderr}"
        )


@pytest.mark.slow
def test_resume_after_sigkill_matches_an_uninterrupted_run(data, tmp_path):
    # 40 epochs of ~0.1-0.25 s: the kill after the 3rd leaves seconds of run to interrupt
    epochs = 40
    args = [
        "--method",
        "lookahead-active-rnn",
        "--T",
        "3",
        "--seed",
        "5",
        "--quiet",
        *_sets(*FAST, f"max_epochs={epochs}", "patience=100", "val_starts=8"),
    ]
    killed = RunDir(tmp_path / "killed")
    _kill_after_epochs(lar_subprocess("train", data, "--out", killed.path, *args), killed, 3, timeout=120)
    before = killed.read_metrics()
    assert 3 <= len(before) < epochs and not killed.is_finished()
    run_cli("train", data, "--out", killed.path, *args, "--resume")
    # the epochs finished before the kill were kept, not recomputed (their timings survive)
    kept = len(before) - 1  # the last line may have been logged after the last checkpoint
    assert [r["seconds"] for r in killed.read_metrics()[:kept]] == [r["seconds"] for r in before[:kept]]
    clean = RunDir(tmp_path / "clean")
    run_cli("train", data, "--out", clean.path, *args)
    assert killed.is_finished() and len(_numbers(killed)) == epochs
    assert _numbers(killed) == _numbers(clean)
    for name in ("last", "best"):
        a, b = killed.load_checkpoint(name)["model"], clean.load_checkpoint(name)["model"]
        assert all(torch.equal(a[k], b[k]) for k in a)


def test_resume_refuses_a_changed_config(data, tmp_path):
    out = tmp_path / "r"
    run_cli("train", data, "--method", "single-view", "--out", out, *_sets(*FAST, "max_epochs=1"))
    result = run_cli(
        "train",
        data,
        "--method",
        "single-view",
        "--out",
        out,
        "--resume",
        "--seed",
        "9",
        *_sets(*FAST, "max_epochs=1"),
        expect=2,
    )
    assert "cannot resume: seed changed" in result.output


def _stopped_after(data, out, epochs: int, *pairs: str) -> RunDir:
    """An unfinished run of ``epochs`` epochs (stopped by an exception, as a kill would)."""
    from lar_cli.app import train_run

    def stop(record):
        if record["epoch"] == epochs:
            raise RuntimeError("stopped")

    with pytest.raises(RuntimeError, match="stopped"):
        train_run(data, "random-recurrent", out, T=3, overrides=pairs, quiet=True, on_epoch=stop)
    return RunDir(out)


def test_resume_drops_a_last_metrics_line_torn_by_a_kill(data, tmp_path):
    pairs = (*FAST, "max_epochs=4")
    run = _stopped_after(data, tmp_path / "run", 2, *pairs)
    with open(run.metrics_path, "a", encoding="utf-8") as log:
        log.write('{"epoch": 3, "loss": 1.2')  # killed halfway through appending epoch 3
    assert [r["epoch"] for r in run.read_metrics()] == [1, 2]
    run_cli("train", data, "--method", "random-recurrent", "--T", "3", "--out", run.path, "--resume", *_sets(*pairs))
    assert [r["epoch"] for r in run.read_metrics()] == [1, 2, 3, 4] and run.is_finished()


def test_a_damaged_line_before_the_last_is_an_error_naming_it(data, tmp_path):
    pairs = (*FAST, "max_epochs=4")
    run = _stopped_after(data, tmp_path / "run", 2, *pairs)
    lines = run.metrics_path.read_text().splitlines()
    run.metrics_path.write_text("\n".join(["{oops", *lines[1:]]) + "\n")
    args = ("train", data, "--method", "random-recurrent", "--T", "3", "--out", run.path, "--resume", *_sets(*pairs))
    error = run_cli(*args, expect=2).output.splitlines()[-1]
    assert error == f"Error: {run.metrics_path}: line 1 is not valid JSON (a damaged log)"


def test_a_diverging_run_stops_at_the_first_non_finite_loss(data, tmp_path):
    """A loss of NaN used to train on to the end and exit 0, its "best" epoch a NaN model's."""
    out = tmp_path / "run"
    args = ("train", data, "--method", "random-recurrent", "--out", out, "--quiet", *_sets(*FAST, "lr=1e30"))
    result = run_cli(*args, expect=2)
    assert result.output.startswith("Error: epoch 1: the training loss is nan") and result.output.count("\n") == 1
    assert "smaller lr" in result.output
    run = RunDir(out)
    assert not run.is_finished() and run.read_metrics() == []
