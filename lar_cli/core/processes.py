"""Worker processes that never outlive the command that started them.

``lar prepare`` and ``lar reproduce --jobs`` hand work to pools of spawned processes. Two ways
of stopping a command used to leave those workers behind, idle and holding their memory: a
``kill -9`` of the main process (or a job manager that signals only it), and a ``SIGTERM``,
whose default action ends Python without running ``finally`` blocks or pool shutdowns.

- :func:`worker_pool` starts every worker with :func:`die_with_parent`, so the kernel (or, on
  other Unix systems, a watchdog thread) ends the worker as soon as its parent is gone, however
  it died;
  and when the block it guards is interrupted it ends its workers at once instead of waiting
  for the work in flight.
- :func:`terminate_like_ctrl_c` makes ``SIGTERM`` raise :class:`Terminated`, a
  ``KeyboardInterrupt``, so it takes the same clean path as Ctrl-C: pools are stopped, partial
  files are removed, finished work is kept.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import pickle
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from typing import Any

PR_SET_PDEATHSIG = 1  # from <linux/prctl.h>
WATCHDOG_PERIOD_S = 0.5
STOP_GRACE_S = 5.0  # how long a terminated worker may take before it is killed


class Terminated(KeyboardInterrupt):
    """A ``SIGTERM`` (or another termination signal), raised where Ctrl-C would be."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _raise_terminated(signum: int, _frame: Any) -> None:
    raise Terminated(signum)


def terminate_like_ctrl_c() -> None:
    """Make ``SIGTERM`` interrupt the main thread the way Ctrl-C does (call it from there).

    Python's default ``SIGTERM`` ends the process on the spot: no ``finally`` block runs, so
    temporary files stay and worker pools are never shut down.
    """
    signal.signal(signal.SIGTERM, _raise_terminated)


def _kernel_kills_us_with_parent() -> bool:
    """Ask Linux to send this process SIGKILL when its parent dies; False where it cannot."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, ctypes.c_ulong(signal.SIGKILL), 0, 0, 0) == 0
    except (OSError, AttributeError):  # no libc symbols to be had (a static or exotic build)
        return False


def _exit_when_orphaned(parent_pid: int) -> None:
    """Poll the parent's pid: on Unix an orphan is adopted by another process, so ``getppid``
    changes (Windows keeps reporting the dead parent: there this never fires)."""
    while os.getppid() == parent_pid:
        time.sleep(WATCHDOG_PERIOD_S)
    os._exit(1)


def die_with_parent(parent_pid: int) -> None:
    """End this process when ``parent_pid``, the process that started it, dies.

    Call it first thing in a worker. A worker has nothing of its own to save (results reach
    disk through atomic writes), so it is killed outright rather than asked to stop. The
    parent may have died before the request was made; the check afterwards catches that.
    """
    if not _kernel_kills_us_with_parent():
        watchdog = threading.Thread(
            target=_exit_when_orphaned, args=(parent_pid,), daemon=True, name="lar-parent-watchdog"
        )
        watchdog.start()
    if os.getppid() != parent_pid:
        os._exit(1)


def _start_worker(parent_pid: int, pickled_initializer: bytes) -> None:
    """Every worker's initialiser: tied to its parent, deaf to Ctrl-C, then the pool's own.

    The pool's initialiser comes pickled, so that the import it needs (torch, OpenCV: seconds
    on a busy machine) happens only once the worker is already tied to its parent.
    """
    die_with_parent(parent_pid)
    # Ctrl-C in a terminal reaches the whole process group; stopping is the parent's job.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    initializer, initargs = pickle.loads(pickled_initializer)
    if initializer is not None:
        initializer(*initargs)


def _stop_workers(pool: ProcessPoolExecutor) -> None:
    """End the pool's workers now, work in flight included, and shut the pool down.

    A worker killed halfway through sending its result leaves the pool's manager thread
    waiting forever for the rest of that message (this process keeps the result pipe's write
    end open, so no end-of-file ever comes), and ``shutdown`` waits for that thread: a
    rendered panorama is larger than a pipe's buffer, so that is no rare case. Once every
    worker is dead, closing our copy of the write end turns the wait into end-of-file, and the
    manager thread ends the pool as broken.

    Python 3.10-3.13 have no public way to reach a pool's processes, pipe or thread (3.14's
    ``terminate_workers`` has the same wait), hence the private attributes.
    """
    workers = list((pool._processes or {}).values())
    results, manager = pool._result_queue, pool._executor_manager_thread
    pool.shutdown(wait=False, cancel_futures=True)  # nothing more is handed out
    for worker in workers:
        worker.terminate()
    for worker in workers:
        worker.join(STOP_GRACE_S)
        if worker.is_alive():
            worker.kill()
            worker.join()
    if results is not None:
        results._writer.close()
    if manager is not None:
        manager.join()


@contextmanager
def worker_pool(
    workers: int, initializer: Callable[..., None] | None = None, initargs: tuple[Any, ...] = ()
) -> Iterator[ProcessPoolExecutor]:
    """A pool of ``workers`` fresh interpreters (``spawn``) that die with this process.

    ``spawn``, because forking a process that already runs torch or OpenCV threads can hang.
    Leaving the block normally waits for the work submitted, as a plain pool does; leaving it
    by an exception (Ctrl-C, ``SIGTERM``, an error, a generator closed early) ends the workers
    at once, since nobody will read their results. Submit from the thread that made the pool:
    on Linux a worker dies with the *thread* that started it.
    """
    context = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(
        workers, context, initializer=_start_worker, initargs=(os.getpid(), pickle.dumps((initializer, initargs)))
    )
    try:
        yield pool
    except BaseException:
        _stop_workers(pool)
        raise
    pool.shutdown(wait=True)


def job_threads(jobs: int) -> int:
    """Torch threads per job: the cores this process may use, shared between parallel jobs."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, cores // max(jobs, 1))
