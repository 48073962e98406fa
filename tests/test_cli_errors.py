"""What a user meets when something is wrong: one line, a hint where one helps, an exit status
that says what happened, and messages that are true for the command that printed them."""

from __future__ import annotations

import errno
import os
import signal

import pytest

from lar_cli.core.errors import one_line
from lar_cli.core.runs import RunDir
from tests._train_data import FAST, tiny_benchmark
from tests.conftest import kill_group, lar_subprocess, run_cli, wait_for


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return tiny_benchmark(tmp_path_factory.mktemp("data"))


def _one_line(result) -> str:
    assert result.output.count("\n") == 1 and "Traceback" not in result.output, result.output
    return result.output.strip()


@pytest.mark.parametrize(
    "args, message",
    [
        (["info", "."], "Error: Invalid value for 'FILE.h5': File '.' is a directory. (see 'lar info -h')"),
        (
            ["eval", "x", "--table", "html"],
            "Error: Invalid value for '--table': 'html' is not one of 'md', 'latex', 'csv', 'json'. (see 'lar eval -h')",
        ),
        (["trian"], "Error: No such command 'trian'. Did you mean 'train'? (see 'lar -h')"),
        (
            ["prepare", "sun3600", "a", "b"],
            "Error: No such command 'sun3600'. Did you mean 'sun360'? (see 'lar prepare -h')",
        ),
    ],
)
def test_click_usage_errors_take_one_line(args, message):
    assert _one_line(run_cli(*args, expect=2)) == message


def test_a_bare_command_group_still_shows_its_help():
    result = run_cli("prepare", expect=2)
    assert result.output.startswith("Usage: lar prepare") and "sun360" in result.output


def test_mistyped_methods_and_keys_get_the_closest_name(data, tmp_path):
    method = _one_line(run_cli("train", data, "--method", "active-rn", expect=2))
    assert method.startswith("Error: unknown method 'active-rn' (did you mean 'active-rnn'?) (choose from: chance,")
    key = _one_line(run_cli("train", data, "--method", "active-rnn", "--set", "max_epoch=3", expect=2))
    assert key.startswith("Error: --set: unknown config key 'max_epoch' (did you mean 'max_epochs'?) (valid keys:")


def test_a_method_may_be_written_with_underscores(data, tmp_path):
    out = tmp_path / "run"
    run_cli("train", data, "--method", "Random_Recurrent", "--T", "2", "--out", out, "--quiet", *_sets(*FAST))
    assert RunDir(out).read_config()["method"] == "random-recurrent"


def test_epochs_is_max_epochs(data, tmp_path):
    out = tmp_path / "run"
    pairs = [p for p in FAST if not p.startswith("max_epochs")]
    run_cli("train", data, "--method", "random-recurrent", "--T", "2", "--out", out, "--epochs", "2", *_sets(*pairs))
    assert len(RunDir(out).read_metrics()) == 2 and RunDir(out).read_config()["hparams"]["max_epochs"] == 2
    both = run_cli("train", data, "--method", "chance", "--epochs", "2", "--set", "max_epochs=3", expect=2)
    assert _one_line(both) == "Error: --epochs N is --set max_epochs=N: give one of them"


def _sets(*pairs: str) -> list[str]:
    return [arg for pair in pairs for arg in ("--set", pair)]


@pytest.mark.parametrize("device", ["gpu", "cuda", "cuda:3", "tpu"])
def test_an_unusable_device_is_refused_before_any_work(data, tmp_path, device):
    import torch

    if device.startswith("cuda") and torch.cuda.device_count() > 3:
        pytest.skip("this machine has the GPUs the test asks for")
    out = tmp_path / "run"
    train = _one_line(run_cli("train", data, "--method", "chance", "--device", device, "--out", out, expect=2))
    assert train.startswith(f"Error: --device {device}: ")
    assert not out.exists(), "no run directory is left behind to --overwrite"
    run_cli("train", data, "--method", "chance", "--out", out, "--quiet")
    for command in (["eval", out], ["show", out, "--out", tmp_path / "v.png"]):
        assert _one_line(run_cli(*command, "--device", device, expect=2)) == train


def test_gpu_is_pointed_to_cuda_and_auto_is_a_device_here(data, tmp_path):
    assert "(did you mean 'cuda'?)" in _one_line(run_cli("eval", tmp_path, "--device", "gpu", expect=2))
    out = tmp_path / "run"
    run_cli("train", data, "--method", "chance", "--device", "auto", "--out", out, "--quiet")
    assert RunDir(out).is_finished()


@pytest.mark.slow
def test_an_interrupted_train_says_how_to_continue_and_that_works(data, tmp_path):
    """After SIGTERM, lar train said "rerun the same command to resume", and the same command
    then failed with "holds an unfinished run; pass --resume"."""
    out = tmp_path / "run"
    args = ["train", data, "--method", "random-recurrent", "--T", "3", "--out", out, "--quiet"]
    args += _sets(*FAST, "max_epochs=30", "patience=1000", "min_epoch_episodes=256")
    proc = lar_subprocess(*args, start_new_session=True)
    try:
        wait_for(lambda: len(RunDir(out).read_metrics()) >= 1, 120, "the first epoch")
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=60)
    finally:
        kill_group(proc)
    assert proc.returncode == 143
    assert stderr.strip() == (
        "Error: terminated (SIGTERM); the run keeps its finished epochs; rerun it with --resume to continue"
    )
    run_cli(*args, "--resume")
    assert RunDir(out).is_finished()


def test_an_output_that_cannot_be_written_is_one_line_naming_it(data, tmp_path, monkeypatch):
    run = tmp_path / "run"
    run_cli("train", data, "--method", "chance", "--out", run, "--quiet")
    (tmp_path / "a-file").write_text("x")
    table = tmp_path / "a-file" / "table.md"
    result = run_cli("eval", run, "--out", table, "--quiet", expect=2)
    assert _one_line(result).startswith(f"Error: {table}: cannot be written (")

    def full(*args):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "replace", full)  # the disk fills as the table is put in place
    table = tmp_path / "table.md"
    result = run_cli("eval", run, "--out", table, "--quiet", expect=2)
    assert _one_line(result) == f"Error: {table}: cannot be written (No space left on device)"
    assert not table.exists() and not list(tmp_path.glob(".table.md.tmp-*")), "no temporary file is left"
    result = run_cli("train", data, "--method", "chance", "--out", tmp_path / "run2", "--quiet", expect=2)
    assert _one_line(result).startswith(f"Error: {tmp_path / 'run2' / 'config.json'}: cannot be written (No space")


def test_an_exception_in_one_line():
    """A job's or a library's failure is reported by one line of it: the last (a traceback's
    text ends with the error), or the first (a reason followed by details); its class without one."""
    traceback = RuntimeError("Traceback (most recent call last):\n  File 'x.py'\nValueError: bad lr  \n\n")
    assert one_line(traceback) == "ValueError: bad lr"
    assert one_line(RuntimeError("  the reason\ndetail\n"), first=True) == "the reason"
    assert one_line(KeyError(), first=True) == one_line(KeyError()) == "KeyError"
    assert one_line(RuntimeError("x" * 200), limit=160) == "x" * 160
