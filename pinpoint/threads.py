"""The thread environment of a ``pinpoint`` command, fixed by the command itself.

OpenMP (torch's CPU kernels), MKL and OpenBLAS (NumPy's) read their thread settings once,
when their library loads. Their results depend on how a reduction is split across
threads, so a run's numbers depend on these settings: a user's ``OMP_NUM_THREADS=1`` or an
OpenMP runtime that resizes its teams to the machine's load (``OMP_DYNAMIC``) would change
the report. :func:`fix_thread_environment` is called by :mod:`pinpoint.cli` before any of
those libraries loads and overrides whatever the environment said:

- every library gets the same thread count: ``pinpoint --threads N`` when given, else the
  cores this process may run on (``os.sched_getaffinity``; restrict it with ``taskset``
  or the cluster's CPU binding);
- OpenMP and MKL keep that count fixed (``OMP_DYNAMIC=FALSE``, ``MKL_DYNAMIC=FALSE``);
- cuBLAS uses a fixed workspace (``CUBLAS_WORKSPACE_CONFIG``), which deterministic
  cuBLAS products need on a GPU.

The values set, and what the environment had said before, are recorded in the run's
settings.json (``thread_environment``).
"""

from __future__ import annotations

import os
import sys

LIBRARIES = ("torch", "numpy")
"""Modules whose thread pools read the environment when they load."""


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def fixed_values(threads: int) -> dict:
    """The environment variables a command sets, for ``threads`` threads."""
    n = str(int(threads))
    return {"OMP_NUM_THREADS": n, "MKL_NUM_THREADS": n, "OPENBLAS_NUM_THREADS": n, "OMP_DYNAMIC": "FALSE",
            "MKL_DYNAMIC": "FALSE", "CUBLAS_WORKSPACE_CONFIG": ":4096:8"}


RECORD: dict = {}
"""What :func:`fix_thread_environment` set: {"threads", "set", "overridden", "late"}."""


def requested_threads(argv: list) -> int | None:
    """The N of ``--threads N`` (or ``--threads=N``) in a command line, None when it is
    absent or not a positive integer (the argument parser then names the error)."""
    for i, arg in enumerate(argv):
        text = arg.split("=", 1)[1] if arg.startswith("--threads=") else (
            argv[i + 1] if arg == "--threads" and i + 1 < len(argv) else None)
        if text is not None:
            try:
                n = int(text)
            except ValueError:
                return None
            return n if n >= 1 else None
    return None


def fix_thread_environment(threads: int | None = None) -> dict:
    """Sets :func:`fixed_values` for ``threads`` threads (default :func:`available_cores`)
    in ``os.environ`` and returns the record. ``late`` lists the libraries already loaded
    (whose pools the settings then no longer reach); a command started by ``pinpoint``
    has none."""
    import multiprocessing

    if multiprocessing.current_process().name != "MainProcess":
        # A process the command spawned (a pool worker, a background task) imports the
        # command's main module again; its parent already chose its environment (one
        # thread for a worker, controllers/parallel.py), which must stand.
        RECORD.clear()
        RECORD.update({"threads": int(os.environ.get("OMP_NUM_THREADS", "0") or 0), "set": {}, "overridden": {},
                       "late": [], "inherited": True})
        return dict(RECORD)
    threads = int(threads) if threads else available_cores()
    values = fixed_values(threads)
    overridden = {k: os.environ[k] for k in values if k in os.environ and os.environ[k] != values[k]}
    late = [m for m in LIBRARIES if m in sys.modules]
    os.environ.update(values)
    RECORD.clear()
    RECORD.update({"threads": threads, "set": values, "overridden": overridden, "late": late})
    return dict(RECORD)



class CoreShare:
    """The torch threads and local workers of each stage of a lander run side by side
    with others.

    While every lander runs, each has an equal share of the command's ``cores`` and
    ``workers`` (one torch thread each on two cores). The lander on the critical path
    (the longest estimated study) takes them all from stage ``full_from`` on: the first of
    its stages that the estimates say starts after every other lander has finished
    (:func:`pinpoint.estimate.side_by_side_schedule`). The schedule is fixed before the
    landers start, from the settings alone, so each stage runs on the same thread count in
    every run of the same command, and repeats its numbers; where the estimate is wrong,
    a stage runs oversubscribed for a while, slower, not different.

    ``stages``: the stage names in the order the pipeline runs them."""

    def __init__(self, cores: int, workers: int, landers: int, stages: tuple, full_from: str | None = None):
        if full_from is not None and full_from not in stages:
            raise ValueError(f"unknown stage {full_from!r}: one of {', '.join(stages)}")
        self.cores, self.workers, self.landers = int(cores), int(workers), max(1, int(landers))
        self.stages, self.full_from = tuple(stages), full_from

    def _all(self, stage: str) -> bool:
        return self.full_from is not None and self.stages.index(stage) >= self.stages.index(self.full_from)

    def threads(self, stage: str) -> int:
        """The torch threads ``stage`` runs on."""
        return self.cores if self._all(stage) else max(1, self.cores // self.landers)

    def local_workers(self, stage: str) -> int:
        """The local worker processes ``stage`` may start."""
        return self.workers if self._all(stage) else max(1, self.workers // self.landers)

    def adopt(self, stage: str, log=None, lander: str = "") -> int:
        """Sets torch's thread count to :meth:`threads` of ``stage`` (logged when it
        changes); returns it. The verifier's and the reach search's processes follow the
        thread count."""
        import torch

        n = self.threads(stage)
        if n != torch.get_num_threads():
            torch.set_num_threads(n)
            if log is not None and stage == self.full_from:
                log(f"[{lander}] {stage} on: {n} torch threads and {self.local_workers(stage)} local workers (the "
                    "other landers' studies are estimated to have finished)")
        return n
