"""One writer per output: a run directory is trained by one process at a time (``lar train``,
``lar reproduce``'s jobs, ``lar tune``'s trials), and a reproduction's folder is written by one
``lar reproduce`` at a time; the second is refused in one line naming the holder, or waits."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest

from lar_cli.core.errors import LarError
from lar_cli.core.locks import writer_lock
from lar_cli.core.runs import LOCK_NAME, RunDir
from tests._train_data import FAST, tiny_benchmark
from tests.conftest import REPO, kill_group, lar_subprocess, run_cli, wait_for
from tests.evalkit import toy_grid


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return tiny_benchmark(tmp_path_factory.mktemp("data"))


def _sets(*pairs: str) -> list[str]:
    return [arg for pair in pairs for arg in ("--set", pair)]


def _holder_pid(lock) -> int | None:
    try:
        return int(lock.read_text().strip())
    except (OSError, ValueError):
        return None


def _hold_in_another_process(lock) -> subprocess.Popen:
    """A process that holds ``lock`` until killed (it says "held" once it does)."""
    code = (
        "import time\nfrom lar_cli.core.locks import writer_lock\n"
        f"with writer_lock({str(lock)!r}, 'X'):\n    print('held', flush=True)\n    time.sleep(120)\n"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONPATH=str(REPO))
    )
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_second_writer_is_refused_naming_the_holder(tmp_path):
    lock = tmp_path / "x.lock"
    with writer_lock(lock, "thing X"):
        assert _holder_pid(lock) == os.getpid()
        with pytest.raises(LarError, match=rf"^thing X is in use by another lar process \(pid {os.getpid()}\)"):
            with writer_lock(lock, "thing X"):
                pass
    with writer_lock(lock, "thing X"):  # released on leaving
        pass


def test_a_holder_killed_with_sigkill_leaves_no_stale_lock(tmp_path):
    lock = tmp_path / "x.lock"
    proc = _hold_in_another_process(lock)
    try:
        with pytest.raises(LarError, match=rf"\(pid {proc.pid}\)"):
            with writer_lock(lock, "X"):
                pass
        proc.send_signal(signal.SIGKILL)  # no clean-up runs: the kernel drops its lock all the same
        proc.wait(timeout=30)
        with writer_lock(lock, "X"):
            assert _holder_pid(lock) == os.getpid()
    finally:
        proc.kill()
        proc.communicate()


def test_lar_train_refuses_a_run_directory_another_process_trains(data, tmp_path):
    out = tmp_path / "run"
    args = ["train", data, "--method", "random-recurrent", "--T", "3", "--out", out, *_sets(*FAST)]
    with RunDir(out).writer():
        busy = run_cli(*args, "--resume", expect=2).output
    assert busy.strip() == (
        f"Error: run directory {out} is in use by another lar process (pid {os.getpid()});"
        " wait for it to finish, or pass --wait to wait for it"
    )
    assert RunDir(out).contents() == []  # nothing was written beside the holder
    run_cli(*args)  # the holder gone, the same command trains
    assert RunDir(out).is_finished()


@pytest.mark.slow
def test_two_lar_train_processes_on_one_run_train_it_once(data, tmp_path):
    """The issue's case: a second ``lar train --resume`` beside a running one trained too, and
    the log held epochs twice. Now it is refused while the first goes on to its own end."""
    out = tmp_path / "live"
    epochs = 30
    args = ["--method", "active-rnn", "--T", "3", "--out", out, "--quiet"]
    args += _sets(*FAST, f"max_epochs={epochs}", "patience=1000", "min_epoch_episodes=512")
    first = lar_subprocess("train", data, *args, start_new_session=True)
    try:
        run = RunDir(out)
        wait_for(lambda: len(run.read_metrics()) >= 1, 120, "the first process's first epoch")
        os.killpg(first.pid, signal.SIGSTOP)  # mid-run, holding the run, however slowly the second starts
        try:
            second = lar_subprocess("train", data, *args, "--resume")
            _, stderr = second.communicate(timeout=120)
        finally:
            os.killpg(first.pid, signal.SIGCONT)
        assert second.returncode == 2, stderr
        assert stderr.strip().endswith(
            f"is in use by another lar process (pid {first.pid}); wait for it to finish, or pass --wait to wait for it"
        )
        assert first.wait(timeout=300) == 0
    finally:
        kill_group(first)
    assert [r["epoch"] for r in run.read_metrics()] == list(range(1, epochs + 1))
    assert run.is_finished()


def test_overwrite_keeps_the_lock_file_it_holds(data, tmp_path):
    """--overwrite empties the folder but for the lock: removing the held file would let a
    third process lock a new one beside the holder."""
    out = tmp_path / "run"
    base = ["train", data, "--method", "random-recurrent", "--T", "3", "--out", out, *_sets(*FAST)]
    run_cli(*base)
    run_cli(*base, "--overwrite", "--set", "max_epochs=1")
    assert (out / LOCK_NAME).is_file() and len(RunDir(out).read_metrics()) == 1


def test_lar_reproduce_refuses_an_output_folder_another_reproduce_writes(tmp_path):
    data = toy_grid(tmp_path / "toy.h5")
    out = tmp_path / "out"
    out.mkdir()
    args = ["reproduce", data, "--methods", "chance", "--seeds", "2", "--out", out, "--quiet"]
    proc = _hold_in_another_process(out / LOCK_NAME)
    try:
        busy = lar_subprocess(*args)
        _, stderr = busy.communicate(timeout=120)
        assert busy.returncode == 2
        assert stderr.strip() == (
            f"Error: output folder {out} is in use by another lar process (pid {proc.pid});"
            " wait for it to finish, or pass --wait to wait for it"
        )
        assert not (out / "runs").exists()
        waiting = lar_subprocess(*args[:-1], "--wait")
        said = waiting.stderr.readline()  # its first word: it waits
        proc.kill()  # the first "reproduce" ends: the waiting one goes on
        stdout, stderr = waiting.communicate(timeout=120)
    finally:
        proc.kill()
        proc.communicate()
    assert (
        said.strip()
        == f"output folder {out} is in use by another lar process (pid {proc.pid}); waiting for it to finish"
    )
    assert waiting.returncode == 0, stderr
    assert "Chance" in stdout and len(list(out.glob("runs/toy/chance/seed*/finished.json"))) == 2


def test_a_run_directory_that_cannot_be_made_is_one_line(data, tmp_path):
    (tmp_path / "a-file").write_text("x")
    out = tmp_path / "a-file" / "run"
    result = run_cli("train", data, "--method", "chance", "--out", out, expect=2)
    assert result.output == f"Error: {out}: cannot be made a run directory (Not a directory)\n"
