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

from landers.errors import InputError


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


def _start_worker(parent_pid: int, niceness: int) -> None:
    """Pool-worker initializer: die with the parent, then lower this worker's priority by
    ``niceness`` (os.nice; 0: as the parent)."""
    die_with_parent(parent_pid)
    if niceness:
        os.nice(niceness)


@contextlib.contextmanager
def _one_openmp_thread():
    """One thread for every library's pool in this process's environment inside the block
    (restored after), so that the processes started in it inherit it. All three counts:
    torch takes MKL_NUM_THREADS over OMP_NUM_THREADS when both are set, and the pinpoint
    command sets both (pinpoint/threads.py)."""
    names = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
    old = {k: os.environ.get(k) for k in names}
    os.environ.update({k: "1" for k in names})
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@contextlib.contextmanager
def single_thread_process_pool(workers: int):
    """A spawn ProcessPoolExecutor whose workers run one thread each (they inherit
    OMP_NUM_THREADS=1 and its MKL and OpenBLAS twins; the pool starts them as tasks
    arrive, so the variables stay set
    for the whole block) and die with this process (:func:`die_with_parent`). One thread
    each keeps SPRAL deterministic and stops K workers from oversubscribing the cores."""
    with _one_openmp_thread():
        with cf.ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                    initializer=_start_worker, initargs=(os.getpid(), 0)) as pool:
            yield pool


class BackgroundTask:
    """``fn(*args)`` in one spawned, single-threaded process, by default at the lowest
    priority (nice 19), so that it runs on the cores the foreground leaves idle and barely
    slows the foreground otherwise; ``niceness=0`` runs it at the foreground's priority,
    for work the foreground will wait for. :meth:`wait` returns its result (or raises its
    exception); :meth:`cancel` stops it. The process dies with this one."""

    def __init__(self, fn: Callable, *args, niceness: int = 19):
        with _one_openmp_thread():  # the pool's one worker starts at the first submit
            self._pool = cf.ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                                                initializer=_start_worker, initargs=(os.getpid(), int(niceness)))
            self._future = self._pool.submit(fn, *args)

    def wait(self):
        try:
            return self._future.result()
        finally:
            self._pool.shutdown(wait=True)

    def cancel(self) -> None:
        """Stops the task whether or not it has finished (its work is lost)."""
        for proc in list(getattr(self._pool, "_processes", {}).values()):
            proc.terminate()
        self._pool.shutdown(wait=True, cancel_futures=True)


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


def _run_chunk(fn: Callable, chunk: list) -> list:
    """Dask task: ``fn`` over one chunk of items, in order, on one worker thread."""
    import torch

    torch.set_num_threads(1)  # one thread per worker process, as in the local pool
    return [fn(item) for item in chunk]


class DaskExecutor:
    """Runs the tasks on an existing ``dask.distributed`` cluster, in chunks.

    Items are grouped into at most ``max_chunks`` chunks (every task has a fixed scheduler
    and client cost, measured in benchmarks/cluster.py, so 100k tiny tasks never reach
    the scheduler); a chunk's results come back together, and
    the caller writes them as each chunk completes. Only ``fn`` (a module-level function,
    pickled by reference) and the items (arrays and settings) travel; pydrake objects
    are built inside the workers. A worker lost mid-run loses only its unfinished chunks,
    which the scheduler runs again on another worker. Start the workers with one thread
    each (``dask worker ADDRESS --nthreads 1``; their nannies set OMP_NUM_THREADS=1), so
    that the solves are deterministic and equal a local run's."""

    def __init__(self, address: str, max_chunks: int = 500, connect_timeout_s: float = 10.0):
        if max_chunks < 1:
            raise ValueError(f"max_chunks must be >= 1, got {max_chunks}")
        try:
            from distributed import Client
        except ImportError:
            raise InputError("--scheduler needs the optional 'cluster' extra: pip install -e '.[cluster]'") from None
        self.address = address
        self.max_chunks = int(max_chunks)
        try:
            self.client = Client(address, timeout=connect_timeout_s, set_as_default=False)
        except (OSError, TimeoutError, ValueError) as err:
            raise InputError(f"--scheduler {address}: no Dask scheduler answered ({type(err).__name__}: "
                             f"{str(err).splitlines()[0][:120] if str(err) else 'no detail'}); start one with "
                             "'dask scheduler' and give its tcp:// address") from None

    @property
    def workers(self) -> int:
        """Worker threads in the cluster now (at least 1)."""
        info = self.client.scheduler_info(n_workers=-1)["workers"]
        return max(1, sum(int(w.get("nthreads", 1)) for w in info.values()))

    def map_unordered(self, fn, items):
        from distributed import as_completed

        items = list(items)
        if not items:
            return
        count = min(len(items), self.max_chunks)
        bounds = [round(k * len(items) / count) for k in range(count + 1)]
        chunks = [items[a:b] for a, b in zip(bounds[:-1], bounds[1:])]
        # pure=False: every call is its own task (no result shared between runs by key).
        futures = [self.client.submit(_run_chunk, fn, chunk, pure=False) for chunk in chunks]
        try:
            for fut in as_completed(futures, loop=self.client.loop):
                results = fut.result()
                fut.release()
                yield from results
        finally:
            for fut in futures:
                fut.cancel()

    def close(self) -> None:
        self.client.close()


@contextlib.contextmanager
def open_executor(workers: int, scheduler: str | None = None) -> Iterator[Executor]:
    """The executor a command asked for: a Dask cluster when ``scheduler`` (its address,
    e.g. tcp://127.0.0.1:8786) is given, else :func:`local_executor` with ``workers``
    processes. A Dask client is closed on exit; the cluster keeps running."""
    executor = DaskExecutor(scheduler) if scheduler else local_executor(workers)
    try:
        yield executor
    finally:
        if isinstance(executor, DaskExecutor):
            executor.close()
