"""A run folder: RUN/report.json (all landers), RUN/settings.json, RUN/<lander>/...

Each stage records in RUN/<lander>/stages.json a key (a hash of its settings and of the
keys of the stages it depends on). A rerun skips a stage whose key and outputs are
unchanged, so changing a late stage's settings redoes only that stage and the ones
after it; an interrupted stage resumes from its own checkpoints where it has them
(the campaign per trajectory, constrained training per episode, verification per
batch of boxes).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import sys
import time
from pathlib import Path
from typing import Callable, Optional

from controllers.files import read_json, write_json_atomic
from landers.spec import canonical_lander_name


def settings_hash(obj) -> str:
    """A short, stable hash of JSON-able settings (the stage keys)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


class Run:
    """A run folder: RUN/report.json (all landers) and RUN/<lander>/ per lander."""

    def __init__(self, root: Path):
        self.root = Path(root)

    def lander_dir(self, lander: str) -> Path:
        return self.root / canonical_lander_name(lander)

    @property
    def report_path(self) -> Path:
        return self.root / "report.json"

    def report(self) -> dict:
        return read_json(self.report_path, {})

    @contextlib.contextmanager
    def _report_lock(self):
        """Serialises report.json's read-modify-write between processes (the landers of
        'pinpoint run --lander both' run side by side): a blocking flock on RUN/.report.lock."""
        import fcntl

        self.root.mkdir(parents=True, exist_ok=True)
        with open(self.root / ".report.lock", "a") as f:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f.fileno(), fcntl.LOCK_UN)

    def update_report(self, lander: str, section: str, value) -> None:
        """Sets (or, for dicts, merges into) report.json's ``lander.section``."""
        with self._report_lock():
            rep = self.report()
            entry = rep.setdefault(canonical_lander_name(lander), {})
            if isinstance(value, dict) and isinstance(entry.get(section), dict):
                entry[section].update(value)
            else:
                entry[section] = value
            write_json_atomic(self.report_path, rep)

    def landers(self) -> list[str]:
        """The landers with a stages.json in this folder."""
        if not self.root.exists():
            return []
        return [d.name for d in sorted(self.root.iterdir()) if d.is_dir() and (d / "stages.json").exists()]

    def stages(self, lander: str) -> dict:
        return read_json(self.lander_dir(lander) / "stages.json", {})

    def key(self, lander: str, name: str) -> Optional[str]:
        """The cache key of a finished stage, or None."""
        return self.stages(lander).get(name, {}).get("key")

    def stage(self, lander: str, name: str, key_material, outputs: list[str], fn: Callable[[], dict],
              log: Callable[[str], None] = print, legacy_keys: tuple = ()) -> dict:
        """Runs ``fn`` unless a record with the same key exists and every file in
        ``outputs`` (relative to RUN/<lander>) is there; returns the stage's record.
        ``legacy_keys``: keys an earlier version of the stage wrote for the same work; a
        record holding one of them counts as finished and keeps its key, so the stages
        keyed on it stay cached."""
        done, key = self._cached(lander, name, key_material, outputs, log, legacy_keys)
        if done is not None:
            return done
        log(f"[{lander}] {name}: running")
        start = time.perf_counter()
        info = fn() or {}
        return self._record(lander, name, key, time.perf_counter() - start, info)

    def stage_started(self, lander: str, name: str, key_material, outputs: list[str], start: Callable,
                      log: Callable[[str], None] = print, where: str = "in the background",
                      info: Optional[dict] = None) -> "StartedStage":
        """A stage in two halves, for work that runs beside others: ``start()`` begins it
        and returns a task with ``wait()``, which returns the record's fields ({"seconds":
        the task's own seconds, ...}), and ``cancel()`` (a BackgroundTask, or a
        FinishedTask for work done in line). Returns a StartedStage, whose ``result()``
        waits, records the stage as :meth:`stage` does, with ``info`` too (a "background"
        field makes the report's timing say so), and returns the record (at once when
        the stage was cached)."""
        done, key = self._cached(lander, name, key_material, outputs, log)
        if done is not None:
            return StartedStage(lambda: done, lambda: None, running=False)
        log(f"[{lander}] {name}: running {where}")
        task = start()

        def result() -> dict:
            waited = time.perf_counter()
            fields = {**(task.wait() or {}), **(info or {})}
            seconds = float(fields.pop("seconds"))
            return self._record(lander, name, key, seconds, {**fields, "waited": time.perf_counter() - waited})

        return StartedStage(result, task.cancel)

    def _cached(self, lander: str, name: str, key_material, outputs: list[str], log,
                legacy_keys: tuple = ()) -> tuple:
        """(the finished record, or None when the stage must run; its key)."""
        d = self.lander_dir(lander)
        d.mkdir(parents=True, exist_ok=True)
        key = settings_hash(key_material)
        done = self.stages(lander).get(name)
        accepted = {key, *(k for k in legacy_keys if k)}
        if done and done.get("key") in accepted and all((d / o).exists() for o in outputs):
            log(f"[{lander}] {name}: cached ({done.get('seconds', 0):.1f} s when run)")
            return done, key
        return None, key

    def _record(self, lander: str, name: str, key: str, seconds: float, info: dict) -> dict:
        record = {"key": key, "seconds": seconds, "finished": time.time(), **info}
        torch = sys.modules.get("torch")
        if "threads" not in record and torch is not None:  # the torch threads the stage ran on
            record["threads"] = torch.get_num_threads()
        st = self.stages(lander)
        st[name] = record
        write_json_atomic(self.lander_dir(lander) / "stages.json", st)
        with self._report_lock():
            rep = self.report()
            timings = rep.setdefault(canonical_lander_name(lander), {}).setdefault("timings", {})
            for stale in [k for k in timings if k == name or k.startswith(name + " (")]:
                del timings[stale]
            if info.get("background"):  # beside other stages: say how much of it the run waited for
                name = f"{name} (in a background process; the run waited {info.get('waited', 0.0):.1f} s)"
            timings[name] = record["seconds"]
            write_json_atomic(self.report_path, rep)
        return record


class StartedStage:
    """A stage started by :meth:`Run.stage_started`: ``result()`` finishes and records it
    (once; later calls return the same record), ``cancel()`` stops its task unrecorded."""

    def __init__(self, result: Callable[[], dict], cancel: Callable[[], None], running: bool = True):
        self._result, self._cancel, self._record = result, cancel, None
        self.running = running
        """Whether its task runs (False: the stage was cached)."""

    def result(self) -> dict:
        if self._record is None:
            self._record = self._result()
        return self._record

    def cancel(self) -> None:
        if self._record is None:
            self._cancel()


class FinishedTask:
    """A task that already ran in line: its result, as BackgroundTask.wait gives one."""

    def __init__(self, value: dict):
        self.value = value

    def wait(self) -> dict:
        return self.value

    def cancel(self) -> None:
        pass
