"""lar_cli.core.processes: workers die with their parent however it dies, an interrupted pool ends its
workers at once, and SIGTERM takes Ctrl-C's clean path. The commands that use them are tested
end to end in test_prepare_sun360.py and test_reproduce.py."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from lar_cli.core.processes import Terminated, worker_pool
from tests.conftest import REPO, kill_group, needs_proc, process_tree, run_cli, still_running, wait_for

GONE_WITHIN_S = 10


def _python(code: str, **kwargs) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(code)],
        env=env,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        **kwargs,
    )


@needs_proc
@pytest.mark.parametrize("watchdog", [False, True], ids=["kernel", "watchdog"])
def test_a_child_dies_when_its_parent_is_killed(watchdog):
    # parent -> child; the child ties itself to the parent (via prctl, or the fallback thread).
    child = textwrap.dedent(f"""
        import time
        from lar_cli.core import processes
        if {watchdog}:
            processes._kernel_kills_us_with_parent = lambda: False
        processes.die_with_parent({{parent}})
        print("tied", flush=True)
        time.sleep(600)
    """)
    parent = _python(
        f"""
        import os, subprocess, sys, time
        child = subprocess.Popen([sys.executable, "-c", {child!r}.format(parent=os.getpid())],
                                 stdout=subprocess.PIPE, text=True)
        line = child.stdout.readline()  # empty when the child failed before tying itself
        print(line, end="", flush=True)
        time.sleep(600 if line else 0)  # a failed child ends the parent: the test reads EOF
    """,
        start_new_session=True,
    )
    try:
        assert parent.stdout.readline() == "tied\n"
        tree = process_tree(parent.pid)
        assert len(tree) == 1
        parent.kill()
        parent.wait()
        wait_for(lambda: not still_running(tree), GONE_WITHIN_S, "the orphaned child to exit")
    finally:
        kill_group(parent)


def test_a_parent_already_gone_ends_the_child_at_once():
    # The parent may die between starting a worker and the worker's request to die with it.
    child = _python("""
        import os
        from lar_cli.core.processes import die_with_parent
        die_with_parent(os.getpid())  # never its own parent: as if the real one had gone
        print("still here")
    """)
    out, _ = child.communicate(timeout=60)
    assert child.returncode == 1 and "still here" not in out


def _pool_workers() -> set[tuple[int, int]]:
    """This process's pool workers (not multiprocessing's resource tracker, which stays)."""
    return {
        (pid, start)
        for pid, start in process_tree(os.getpid())
        if b"spawn_main" in Path(f"/proc/{pid}/cmdline").read_bytes()
    }


@needs_proc
def test_an_interrupted_pool_ends_its_workers_at_once():
    with pytest.raises(KeyboardInterrupt):
        with worker_pool(2) as pool:
            busy = [pool.submit(time.sleep, 600) for _ in range(2)]
            wait_for(lambda: len(_pool_workers()) == 2, 60, "the workers to start")
            workers = _pool_workers()
            began = time.monotonic()
            raise KeyboardInterrupt
    assert time.monotonic() - began < 30  # the sleeps in flight were not waited for
    assert all(future.done() for future in busy) and not still_running(workers)


def test_a_pool_interrupted_while_a_worker_sends_a_large_result_still_ends():
    # A result larger than a pipe's buffer is sent in pieces; a worker killed between two of
    # them once left the pool's reader waiting forever for the rest, and the command hung.
    child = _python("""
        import os, signal
        from lar_cli.core.processes import worker_pool
        try:
            with worker_pool(2) as pool:
                results = [pool.submit(bytes, 20_000_000) for _ in range(100)]
                results[0].result()  # the workers are now busy sending the others
                os.kill(os.getpid(), signal.SIGINT)
                signal.pause()
        except KeyboardInterrupt:
            print("stopped", flush=True)
    """)
    try:
        out, _ = child.communicate(timeout=60)
    finally:
        child.kill()
    assert out == "stopped\n" and child.returncode == 0


def test_a_pool_left_normally_finishes_its_work():
    with worker_pool(1) as pool:
        future = pool.submit(sum, [1, 2, 3])
    assert future.result() == 6


def test_sigterm_runs_finally_blocks_like_ctrl_c():
    child = _python("""
        import os, signal
        from lar_cli.core.processes import terminate_like_ctrl_c
        terminate_like_ctrl_c()
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            signal.pause()
        except KeyboardInterrupt as exc:
            print("caught", type(exc).__name__, exc.signum)
        finally:
            print("cleaned up")
    """)
    out, _ = child.communicate(timeout=60)
    assert out.splitlines() == [f"caught Terminated {int(signal.SIGTERM)}", "cleaned up"]


@pytest.mark.parametrize(
    "interruption, code, message",
    [
        (KeyboardInterrupt(), 130, "interrupted; finished work is kept, rerun the same command to resume"),
        (Terminated(signal.SIGTERM), 143, "terminated (SIGTERM); finished work is kept, rerun the same command"),
    ],
)
def test_the_cli_reports_an_interruption_in_one_line(monkeypatch, tmp_path, interruption, code, message):
    def interrupted(*args, **kwargs):
        raise interruption

    monkeypatch.setattr("lar_cli.app.reproduce.reproduce", interrupted)  # the command imports it when run
    result = run_cli("reproduce", "--out", tmp_path, expect=code)
    assert message in result.output and "Traceback" not in result.output
    assert len(result.output.strip().splitlines()) == 1
