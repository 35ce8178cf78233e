"""The expert campaign: many fuel-optimal trajectories, parallel, crash-safe, resumable.

On-disk format (``pinpoint-dataset`` version 1), one folder:

    DIR/manifest.json           settings, lander parameters, seed, split, software versions
    DIR/trajectories/NNNNNNNN.npz   one NumPy .npz per trajectory id (successes and failures)

Each .npz holds plain arrays only (loaded with ``allow_pickle=False``): ``x0`` [6],
``times`` [N], ``states`` [N, 6], ``controls`` [N, n_u], and scalars ``success``,
``cost``, ``t_final``, ``iterations``, ``total_iterations``, ``attempts``,
``solve_seconds``, ``max_defect``, ``max_bound_violation``, ``terminal_error``, and the
strings ``reason`` and ``guess``. A file appears atomically (written to a temporary
name, then renamed), so a run killed at any moment leaves only whole trajectories;
a restart with the same command solves exactly the ids that have no file. A rerun with
more trajectories and otherwise equal settings extends the folder: the solved files are
kept, the new ids are solved, and the split is recut for the new count (the manifest
records the earlier counts under ``extended_from``).

Trajectory ``i`` always starts from the same initial state (drawn from a generator
seeded with ``[seed, i]``), and its split (train/validation/test, by trajectory) is a
seeded permutation of the ids, so an interrupted and an uninterrupted run give the
same data.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import dataclasses
import datetime
import json
import multiprocessing
import os
import platform
import sys
from pathlib import Path
from typing import Callable, Iterable, Iterator, Optional, Protocol

import numpy as np

from controllers.expert import ExpertSettings, ExpertSolution, FuelOptimalExpert
from landers.spec import canonical_lander_name, get_spec

FORMAT_NAME = "pinpoint-dataset"
FORMAT_VERSION = 1
SPLITS = ("train", "validation", "test")


class DatasetError(ValueError):
    """A dataset folder that cannot be used as asked (the message says why and how to fix)."""


@dataclasses.dataclass
class CampaignSettings:
    """What a campaign generates; everything here is recorded in the manifest."""

    lander: str = "point-mass"
    """'point-mass' or 'rigid-body'."""
    trajectories: int = 90
    """Number of trajectories (initial states) to solve."""
    seed: int = 0
    """Seed of the initial states and of the split."""
    split: tuple = (4, 1, 4)
    """Train : validation : test proportions, by trajectory (the paper's 4 : 1 : 4)."""
    expert: ExpertSettings = dataclasses.field(default_factory=ExpertSettings)
    position_scale: float = 1.0
    """Initial positions are drawn from the box's position ranges times this factor
    (velocities, tilt and rate from the full box). 1: the paper's box; a terminal-phase
    campaign uses e.g. 0.1 to add trajectories that start near the target."""

    def validate(self) -> None:
        canonical_lander_name(self.lander)
        if not (0 < self.position_scale <= 1):
            raise ValueError(f"position_scale must be in (0, 1], got {self.position_scale}")
        if int(self.trajectories) != self.trajectories or self.trajectories < 1:
            raise ValueError(f"trajectories must be a positive integer, got {self.trajectories}")
        if len(self.split) != 3 or min(self.split) < 0 or sum(self.split) <= 0:
            raise ValueError(f"split must be three non-negative proportions, got {self.split}")
        self.expert.validate()

    def identity(self) -> dict:
        """The fields that must match for a folder to be resumed."""
        spec = get_spec(self.lander)
        return {
            "lander": spec.name,
            "parameters": dataclasses.asdict(spec.parameters),
            "trajectories": int(self.trajectories),
            "seed": int(self.seed),
            "split": [float(v) for v in self.split],
            "expert": dataclasses.asdict(self.expert),
            # Recorded only when it differs from the box, so folders written before the
            # field existed still resume.
            **({"position_scale": float(self.position_scale)} if self.position_scale != 1.0 else {}),
        }


def initial_state(settings: CampaignSettings, trajectory_id: int) -> np.ndarray:
    """The initial state of trajectory ``trajectory_id`` (independent of scheduling)."""
    rng = np.random.default_rng([int(settings.seed), int(trajectory_id)])
    x0 = get_spec(settings.lander).sample_initial_states(rng, 1)[0]
    if settings.position_scale != 1.0:
        n_pos = 3 if canonical_lander_name(settings.lander) == "point-mass" else 2
        x0[:n_pos] *= settings.position_scale  # the box is symmetric about the target
    return x0


def split_assignment(trajectories: int, seed: int, split=(4, 1, 4)) -> dict:
    """Maps split name -> sorted trajectory ids; a seeded permutation cut 4 : 1 : 4."""
    perm = np.random.default_rng([int(seed), 7919]).permutation(trajectories)
    w = np.asarray(split, float) / float(np.sum(split))
    cuts = np.round(np.cumsum(w) * trajectories).astype(int)
    parts = np.split(perm, cuts[:-1])
    return {name: sorted(int(i) for i in part) for name, part in zip(SPLITS, parts)}


def software_versions() -> dict:
    import pydrake

    versions = {"python": platform.python_version(), "numpy": np.__version__}
    try:
        from importlib.metadata import version

        versions["drake"] = version("drake")
    except Exception:  # pragma: no cover - drake built from source
        versions["drake"] = getattr(pydrake, "__version__", "unknown")
    try:
        import torch

        versions["torch"] = torch.__version__
    except ImportError:  # pragma: no cover
        pass
    return versions


# ----------------------------------------------------------------------------- executors
class Executor(Protocol):
    """Runs ``fn`` over ``items`` and yields results as they finish (any order).

    A distributed engine (Ray, Dask, a batch queue) plugs in by implementing this; the
    solve code (:func:`solve_task`) and the writer do not change.
    """

    def map_unordered(self, fn: Callable, items: Iterable) -> Iterator:
        ...


class SerialExecutor:
    def map_unordered(self, fn, items):
        for item in items:
            yield fn(item)


def die_with_parent(parent_pid: int) -> None:
    """Pool-worker initializer: on Linux, ask the kernel to send SIGTERM to this worker
    when the process that started it dies (prctl PR_SET_PDEATHSIG), so a campaign or a
    Monte Carlo run stopped with SIGTERM or SIGKILL leaves no orphaned solvers behind.
    Finished trajectory files are whole either way (atomic writes). A no-op elsewhere."""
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
    """A process pool on this machine; one single-threaded solver per process."""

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


_WORKER_EXPERTS: dict = {}


def solve_task(task: tuple) -> tuple:
    """Worker entry point: (lander, expert settings dict, id, x0) -> (id, solution)."""
    lander, expert_dict, trajectory_id, x0 = task
    key = (lander, json.dumps(expert_dict, sort_keys=True))
    expert = _WORKER_EXPERTS.get(key)
    if expert is None:
        expert = FuelOptimalExpert(lander, ExpertSettings(**expert_dict))
        _WORKER_EXPERTS[key] = expert
    return trajectory_id, expert.solve(x0)


# ----------------------------------------------------------------------------- storage
def _trajectory_path(root: Path, trajectory_id: int) -> Path:
    return root / "trajectories" / f"{trajectory_id:08d}.npz"


def write_trajectory(root: Path, trajectory_id: int, sol: ExpertSolution) -> None:
    """Atomic write of one trajectory file."""
    path = _trajectory_path(root, trajectory_id)
    tmp = path.with_name(path.stem + ".tmp.npz")
    with open(tmp, "wb") as f:
        np.savez(
            f,
            x0=sol.x0, times=sol.times, states=sol.states, controls=sol.controls,
            success=np.bool_(sol.success), cost=np.float64(sol.cost), t_final=np.float64(sol.t_final),
            iterations=np.int64(sol.iterations), total_iterations=np.int64(sol.total_iterations),
            attempts=np.int64(sol.attempts), solve_seconds=np.float64(sol.solve_seconds),
            max_defect=np.float64(sol.max_defect), max_bound_violation=np.float64(sol.max_bound_violation),
            terminal_error=np.float64(sol.terminal_error), reason=np.str_(sol.reason), guess=np.str_(sol.guess),
        )
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def read_trajectory(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as z:
        return {k: (z[k].item() if z[k].ndim == 0 else z[k]) for k in z.files}


def write_json_atomic(path: Path, data, default=None) -> None:
    """Writes JSON to a temporary name, then renames it: readers see the old file or the
    new one, never half of one. ``default`` as in json.dumps."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True, default=default))
    os.replace(tmp, path)


def prepare_folder(out: Path, settings: CampaignSettings) -> dict:
    """Creates DIR, or checks that an existing DIR was made with the same settings (a
    larger ``trajectories`` with all else equal extends it)."""
    settings.validate()
    out = Path(out)
    manifest_path = out / "manifest.json"
    identity = settings.identity()
    if manifest_path.exists():
        try:
            manifest = json.loads(manifest_path.read_text())
        except json.JSONDecodeError as err:
            raise DatasetError(f"{manifest_path} is not valid JSON ({err}); use another --out") from err
        if manifest.get("format") != FORMAT_NAME:
            raise DatasetError(f"{out} is not a {FORMAT_NAME} folder; use another --out")
        old = manifest.get("identity", {})
        diffs = sorted(k for k in set(old) | set(identity) if old.get(k) != identity.get(k))
        if diffs == ["trajectories"] and int(old["trajectories"]) < identity["trajectories"]:
            # Growing a campaign: trajectory i's initial state depends only on (seed, i), so
            # every solved file stays valid; the split is recut for the new count.
            manifest["identity"] = identity
            manifest["splits"] = split_assignment(settings.trajectories, settings.seed, settings.split)
            manifest.setdefault("extended_from", []).append(int(old["trajectories"]))
            write_json_atomic(manifest_path, manifest)
            return manifest
        if diffs:
            raise DatasetError(
                f"{out} was made with other settings ({', '.join(diffs)} differ); "
                "rerun with the same settings to resume, or choose another --out"
            )
        return manifest
    if out.exists() and any(out.iterdir()):
        raise DatasetError(f"{out} exists and is not a Pinpoint dataset; choose an empty or new --out")
    (out / "trajectories").mkdir(parents=True, exist_ok=True)
    manifest = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "identity": identity,
        "splits": split_assignment(settings.trajectories, settings.seed, settings.split),
        "software": software_versions(),
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(),
        "transcription": "trapezoidal collocation, uniform step, free final time; "
        "controls first-order hold; cost trapezoid of sqrt(u.u + eps)",
        "initial_states": get_spec(settings.lander).box_description(),
    }
    write_json_atomic(manifest_path, manifest)
    return manifest


def run_campaign(
    out: Path,
    settings: CampaignSettings,
    executor: Optional[Executor] = None,
    progress: bool = True,
) -> dict:
    """Solves every trajectory id without a file in ``out``; returns ``dataset_info``.

    Safe to kill at any moment and to rerun with the same arguments.
    """
    out = Path(out)
    prepare_folder(out, settings)
    for stale in (out / "trajectories").glob("*.tmp.npz"):
        stale.unlink()  # a write cut off by a kill; that id is solved again
    done = {int(p.stem) for p in (out / "trajectories").glob("[0-9]*.npz") if p.stem.isdigit()}
    todo = [i for i in range(settings.trajectories) if i not in done]
    spec = get_spec(settings.lander)
    expert_dict = dataclasses.asdict(settings.expert)
    tasks = [(spec.name, expert_dict, i, initial_state(settings, i)) for i in todo]
    executor = executor or SerialExecutor()
    bar = None
    if progress and tasks:
        from tqdm.auto import tqdm

        bar = tqdm(total=settings.trajectories, initial=len(done), desc=f"expert {spec.name}", unit="traj")
    failures = 0
    for trajectory_id, sol in executor.map_unordered(solve_task, tasks):
        write_trajectory(out, trajectory_id, sol)
        failures += not sol.success
        if bar is not None:
            bar.update(1)
            bar.set_postfix(failed=failures, refresh=False)
    if bar is not None:
        bar.close()
    return dataset_info(out)


# ----------------------------------------------------------------------------- reading
class TrajectoryDataset:
    """Read access to a campaign folder (plain arrays; no code is executed on load)."""

    def __init__(self, root: Path):
        self.root = Path(root)
        manifest_path = self.root / "manifest.json"
        if not manifest_path.exists():
            raise DatasetError(
                f"no dataset at {self.root} (missing manifest.json); create one with "
                "'pinpoint generate --out DIR'"
            )
        self.manifest = json.loads(manifest_path.read_text())
        if self.manifest.get("format") != FORMAT_NAME:
            raise DatasetError(f"{self.root} is not a {FORMAT_NAME} folder")
        self.identity = self.manifest["identity"]
        self.spec = get_spec(self.identity["lander"])
        self.splits = {k: list(v) for k, v in self.manifest["splits"].items()}

    def trajectory(self, trajectory_id: int) -> Optional[dict]:
        path = _trajectory_path(self.root, trajectory_id)
        return read_trajectory(path) if path.exists() else None

    def records(self) -> dict:
        out = {}
        for p in sorted((self.root / "trajectories").glob("[0-9]*.npz")):
            if p.stem.isdigit():
                out[int(p.stem)] = read_trajectory(p)
        return out

    def pairs(self, split: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(states [P, 6], controls [P, n_u], trajectory ids [P]) of the successful
        trajectories of a split."""
        if split not in self.splits:
            raise DatasetError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
        xs, us, ids = [], [], []
        for i in self.splits[split]:
            rec = self.trajectory(i)
            if rec is None or not rec["success"]:
                continue
            xs.append(rec["states"])
            us.append(rec["controls"])
            ids.append(np.full(len(rec["states"]), i))
        if not xs:
            n, m = self.spec.num_states, self.spec.num_controls
            return np.zeros((0, n)), np.zeros((0, m)), np.zeros(0, int)
        return np.concatenate(xs), np.concatenate(us), np.concatenate(ids)


def dataset_info(root: Path) -> dict:
    """Trajectories and pairs per split, failures, median solve seconds and iterations."""
    ds = TrajectoryDataset(root)
    recs = ds.records()
    splits = {}
    for name, ids in ds.splits.items():
        ok = [i for i in ids if i in recs and recs[i]["success"]]
        splits[name] = {
            "trajectories": len(ok),
            "pairs": int(sum(len(recs[i]["states"]) for i in ok)),
            "requested": len(ids),
        }
    failures = [
        {"trajectory_id": i, "reason": str(r["reason"]), "x0": np.asarray(r["x0"]).tolist()}
        for i, r in sorted(recs.items())
        if not r["success"]
    ]
    solved = [r for r in recs.values() if r["success"]]
    return {
        "lander": ds.identity["lander"],
        "requested": ds.identity["trajectories"],
        "completed": len(recs),
        "missing": ds.identity["trajectories"] - len(recs),
        "splits": splits,
        "failures": failures,
        "trajectory_ids": sorted(recs),
        "median_solve_seconds": float(np.median([r["solve_seconds"] for r in solved])) if solved else None,
        "median_iterations": float(np.median([r["iterations"] for r in solved])) if solved else None,
        "median_cost": float(np.median([r["cost"] for r in solved])) if solved else None,
    }
