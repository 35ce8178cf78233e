"""Running independent tasks on several processes: the Executor protocol and its
implementations.

A campaign or a Monte Carlo run hands a module-level function and picklable items
(arrays, settings dicts) to an executor; results come back as they finish. The solve
code never sees which executor runs it.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import multiprocessing
import os
import sys
from typing import Callable, Iterable, Iterator, Protocol


class Executor(Protocol):
    """Runs ``fn`` over ``items`` and yields results as they finish (any order).

    A distributed engine (Ray, Dask, a batch queue) plugs in by implementing this; the
    solve code and the writer do not change.
    """

    def map_unordered(self, fn: Callable, items: Iterable) -> Iterator:
        ...


class SerialExecutor:
    """Runs the tasks one after the other in this process."""

    def map_unordered(self, fn, items):
        for item in items:
            yield fn(item)


def die_with_parent(parent_pid: int) -> None:
    """Pool-worker initializer: on Linux, ask the kernel to send SIGTERM to this worker
    when the process that started it dies (prctl PR_SET_PDEATHSIG), so a campaign or a
    Monte Carlo run stopped with SIGTERM or SIGKILL leaves no orphaned solvers behind.
    Finished files are whole either way (atomic writes). A no-op elsewhere."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes
    import signal

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        PR_SET_PDEATHSIG = 1
        libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):  # pragma: no cover - no prctl in this libc
        return
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)


@contextlib.contextmanager
def single_thread_process_pool(workers: int):
    """A spawn ProcessPoolExecutor whose workers run one OpenMP thread each (they inherit
    OMP_NUM_THREADS=1, restored here afterwards) and die with this process
    (:func:`die_with_parent`). One thread each keeps SPRAL deterministic and stops K
    workers from oversubscribing the cores."""
    old = os.environ.get("OMP_NUM_THREADS")
    os.environ["OMP_NUM_THREADS"] = "1"
    try:
        with cf.ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                    initializer=die_with_parent, initargs=(os.getpid(),)) as pool:
            yield pool
    finally:
        if old is None:
            os.environ.pop("OMP_NUM_THREADS", None)
        else:
            os.environ["OMP_NUM_THREADS"] = old


class LocalProcessExecutor:
    """A process pool on this machine; one single-threaded worker per process."""

    def __init__(self, workers: int):
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers = workers

    def map_unordered(self, fn, items):
        items = list(items)
        with single_thread_process_pool(self.workers) as pool:
            futures = [pool.submit(fn, item) for item in items]
            for fut in cf.as_completed(futures):
                yield fut.result()


def local_executor(workers: int) -> Executor:
    """A process pool for ``workers`` > 1, else this process."""
    return LocalProcessExecutor(workers) if workers > 1 else SerialExecutor()
