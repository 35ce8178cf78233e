"""The expert campaign: many fuel-optimal trajectories, parallel, crash-safe, resumable.

On-disk format (``pinpoint-dataset`` version 1), one folder:

    DIR/manifest.json           settings, lander parameters, seed, split, software versions
    DIR/trajectories/NNNNNNNN.npz   one NumPy .npz per trajectory id (successes and failures)

Each .npz holds plain arrays only (loaded with ``allow_pickle=False``): ``x0`` [6],
``times`` [N], ``states`` [N, 6], ``controls`` [N, n_u], and scalars ``success``,
``cost``, ``t_final``, ``iterations`` (-1: unknown), ``total_iterations``, ``attempts``,
``solve_seconds``, ``max_defect``, ``max_bound_violation``, ``terminal_error``, the
strings ``reason`` and ``guess``, and (version 2) ``checksum``, the SHA-256 of all the
other members (:func:`controllers.files.array_checksum`), checked on every read. A
file appears atomically (written to a temporary name, then renamed), so a run killed at
any moment leaves only whole trajectories; a restart with the same command solves
exactly the ids that have no file. A damaged file (truncated, bad copy, wrong
checksum) is named by ``pinpoint dataset info`` (exit 2); a resumed campaign moves it
to ``DIR/damaged/`` and solves that id again. A rerun with
more trajectories and otherwise equal settings extends the folder: the solved files are
kept, the new ids are solved, and the split is recut for the new count (the manifest
records the earlier counts under ``extended_from``).

Trajectory ``i`` always starts from the same initial state (drawn from a generator
seeded with ``[seed, i]``), and its split (train/validation/test, by trajectory) is a
seeded permutation of the ids, so an interrupted and an uninterrupted run give the
same data.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import zipfile
from pathlib import Path
from typing import Optional

import numpy as np

from controllers.expert import ExpertSettings, ExpertSolution, FuelOptimalExpert
from controllers import pair_store
from controllers.files import LOCK_NAME, FolderLock, array_checksum, software_versions, write_json_atomic
from controllers.parallel import Executor, SerialExecutor
from controllers.training_loop import progress_bar
from landers.errors import InputError
from landers.spec import canonical_lander_name, get_spec

FORMAT_NAME = "pinpoint-dataset"
FORMAT_VERSION = 2
SPLITS = ("train", "validation", "test")


class DatasetError(InputError):
    """A dataset folder that cannot be used as asked (the message says why and how to fix)."""


class DamagedTrajectoryError(DatasetError):
    """A trajectory file that cannot be read back as written."""

    def __init__(self, path: Path, why: str):
        self.path = Path(path)
        super().__init__(f"damaged trajectory file {self.path} ({why}); rerun 'pinpoint generate' with the same "
                         "settings to move it aside and solve it again")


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
            raise InputError(f"position_scale must be in (0, 1], got {self.position_scale}")
        if int(self.trajectories) != self.trajectories or self.trajectories < 1:
            raise InputError(f"trajectories must be a positive integer, got {self.trajectories}")
        if len(self.split) != 3 or min(self.split) < 0 or sum(self.split) <= 0:
            raise InputError(f"split must be three non-negative proportions, got {self.split}")
        self.expert.validate()

    def _expert_identity(self) -> dict:
        expert = dataclasses.asdict(self.expert)
        # Not recorded where they equal what folders written before the fields existed
        # solved with (Drake's IPOPT from the SOCP guess), so those folders resume under
        # expert.backend: drake.
        if expert.get("solver") == "ipopt":
            del expert["solver"]
        if expert.get("backend") == "drake":
            del expert["backend"]
        if expert.get("initial_guess") == "auto":
            del expert["initial_guess"]
        return expert

    def identity(self) -> dict:
        """The fields that must match for a folder to be resumed."""
        spec = get_spec(self.lander)
        return {
            "lander": spec.name,
            "parameters": dataclasses.asdict(spec.parameters),
            "trajectories": int(self.trajectories),
            "seed": int(self.seed),
            "split": [float(v) for v in self.split],
            "expert": self._expert_identity(),
            # Recorded only when it differs from the box, so folders written before the
            # field existed still resume.
            **({"position_scale": float(self.position_scale)} if self.position_scale != 1.0 else {}),
        }


def expert_backend_name(expert: dict) -> str:
    """How a campaign's expert solved its programs, from its recorded settings: "exact"
    (IPOPT with exact Hessians) or "drake/ipopt", "drake/snopt"."""
    backend = expert.get("backend", "drake")
    return backend if backend == "exact" else f"drake/{expert.get('solver', 'ipopt')}"


def initial_state(settings: CampaignSettings, trajectory_id: int) -> np.ndarray:
    """The initial state of trajectory ``trajectory_id`` (independent of scheduling)."""
    rng = np.random.default_rng([int(settings.seed), int(trajectory_id)])
    spec = get_spec(settings.lander)
    x0 = spec.sample_initial_states(rng, 1)[0]
    if settings.position_scale != 1.0:
        x0 = spec.scaled_positions(x0, settings.position_scale)
    return x0


def split_assignment(trajectories: int, seed: int, split=(4, 1, 4)) -> dict:
    """Maps split name -> sorted trajectory ids; a seeded permutation cut 4 : 1 : 4."""
    perm = np.random.default_rng([int(seed), 7919]).permutation(trajectories)
    w = np.asarray(split, float) / float(np.sum(split))
    cuts = np.round(np.cumsum(w) * trajectories).astype(int)
    parts = np.split(perm, cuts[:-1])
    return {name: sorted(int(i) for i in part) for name, part in zip(SPLITS, parts)}


_WORKER_EXPERTS: dict = {}


def worker_expert(lander: str, expert_dict: dict) -> FuelOptimalExpert:
    """This process's expert for (lander, settings), built at the first call (pydrake's
    import and the symbolic dynamics: seconds) and reused by every later task."""
    key = (lander, json.dumps(expert_dict, sort_keys=True))
    expert = _WORKER_EXPERTS.get(key)
    if expert is None:
        expert = FuelOptimalExpert(lander, ExpertSettings(**expert_dict))
        _WORKER_EXPERTS[key] = expert
    return expert


def solve_task(task: tuple) -> tuple:
    """Worker entry point: (lander, expert settings dict, id, x0) -> (id, solution)."""
    lander, expert_dict, trajectory_id, x0 = task
    return trajectory_id, worker_expert(lander, expert_dict).solve(x0)


# ----------------------------------------------------------------------------- storage
def _trajectory_path(root: Path, trajectory_id: int) -> Path:
    return root / "trajectories" / f"{trajectory_id:08d}.npz"


def write_trajectory(root: Path, trajectory_id: int, sol: ExpertSolution) -> None:
    """Atomic write of one trajectory file, with the checksum of its arrays."""
    path = _trajectory_path(root, trajectory_id)
    tmp = path.with_name(path.stem + ".tmp.npz")
    arrays = dict(
        x0=sol.x0, times=sol.times, states=sol.states, controls=sol.controls,
        success=np.bool_(sol.success), cost=np.float64(sol.cost), t_final=np.float64(sol.t_final),
        iterations=np.int64(sol.iterations), total_iterations=np.int64(sol.total_iterations),
        attempts=np.int64(sol.attempts), solve_seconds=np.float64(sol.solve_seconds),
        max_defect=np.float64(sol.max_defect), max_bound_violation=np.float64(sol.max_bound_violation),
        terminal_error=np.float64(sol.terminal_error), reason=np.str_(sol.reason), guess=np.str_(sol.guess),
    )
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    with open(tmp, "wb") as f:
        np.savez(f, checksum=np.str_(array_checksum(arrays)), **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def read_trajectory(path: Path) -> dict:
    """The arrays of one trajectory file (scalars as Python values).

    Raises DamagedTrajectoryError when the file cannot be read whole or its arrays do not
    match the checksum recorded when it was written (files of format version 1 carry none)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError) as err:
        raise DamagedTrajectoryError(path, f"{type(err).__name__}: {str(err)[:80]}") from None
    recorded = arrays.pop("checksum", None)
    if recorded is not None and str(recorded) != array_checksum(arrays):
        raise DamagedTrajectoryError(path, "its arrays do not match the checksum written with them")
    missing = {"x0", "times", "states", "controls", "success"} - set(arrays)
    if missing:
        raise DamagedTrajectoryError(path, f"missing {', '.join(sorted(missing))}")
    return {k: (v.item() if v.ndim == 0 else v) for k, v in arrays.items()}


def move_aside_damaged(root: Path) -> list[int]:
    """Moves every damaged trajectory file of ``root`` into ``root/damaged/`` (a numbered
    name when one is there already); returns their ids, which then count as unsolved."""
    root = Path(root)
    moved = []
    for path in sorted((root / "trajectories").glob("[0-9]*.npz")):
        if not path.stem.isdigit():
            continue
        try:
            read_trajectory(path)
        except DamagedTrajectoryError:
            target_dir = root / "damaged"
            target_dir.mkdir(exist_ok=True)
            target, k = target_dir / path.name, 1
            while target.exists():
                target, k = target_dir / f"{path.name}.{k}", k + 1
            os.replace(path, target)
            moved.append(int(path.stem))
    return moved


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
    if out.exists() and any(f.name != LOCK_NAME for f in out.iterdir()):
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

    Safe to kill at any moment and to rerun with the same arguments. A second campaign on
    the same folder while this one runs stops with an InputError naming this one.
    """
    out = Path(out)
    if out.exists() and not (out / "manifest.json").exists() and any(f.name != LOCK_NAME for f in out.iterdir()):
        raise DatasetError(f"{out} exists and is not a Pinpoint dataset; choose an empty or new --out")
    with FolderLock(out, f"expert campaign ({settings.lander})"):
        return _run_campaign_locked(out, settings, executor, progress)


def _run_campaign_locked(out: Path, settings: CampaignSettings, executor, progress: bool) -> dict:
    prepare_folder(out, settings)
    for stale in (out / "trajectories").glob("*.tmp.npz"):
        stale.unlink()  # a write cut off by a kill; that id is solved again
    healed = move_aside_damaged(out)
    done = {int(p.stem) for p in (out / "trajectories").glob("[0-9]*.npz") if p.stem.isdigit()}
    todo = [i for i in range(settings.trajectories) if i not in done]
    spec = get_spec(settings.lander)
    expert_dict = dataclasses.asdict(settings.expert)
    tasks = [(spec.name, expert_dict, i, initial_state(settings, i)) for i in todo]
    executor = executor or SerialExecutor()
    failures = 0
    with progress_bar(settings.trajectories, f"expert {spec.name}", progress and bool(tasks), initial=len(done),
                      unit="traj") as bar:
        for trajectory_id, sol in executor.map_unordered(solve_task, tasks):
            write_trajectory(out, trajectory_id, sol)
            failures += not sol.success
            bar.update(1)
            bar.set_postfix(failed=failures, refresh=False)
    info = dataset_info(out)
    info["damaged_resolved"] = healed
    if info["missing"] == 0:  # complete: consolidate the pairs for fast training starts
        TrajectoryDataset(out).build_pair_store()
    return info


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
        try:
            self.manifest = json.loads(manifest_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise DatasetError(f"{manifest_path} is damaged (not valid JSON: {err})") from None
        if self.manifest.get("format") != FORMAT_NAME:
            raise DatasetError(f"{self.root} is not a {FORMAT_NAME} folder")
        self.identity = self.manifest["identity"]
        self.spec = get_spec(self.identity["lander"])
        self.splits = {k: list(v) for k, v in self.manifest["splits"].items()}
        self.store_status: dict = {}
        """Per split read by ``pairs``: how its consolidated store was found."""

    def trajectory(self, trajectory_id: int) -> Optional[dict]:
        path = _trajectory_path(self.root, trajectory_id)
        return read_trajectory(path) if path.exists() else None

    def records(self) -> dict:
        """{id: record} of every trajectory file. Raises DatasetError naming every damaged
        file when there are any."""
        out, damaged = {}, []
        for p in sorted((self.root / "trajectories").glob("[0-9]*.npz")):
            if p.stem.isdigit():
                try:
                    out[int(p.stem)] = read_trajectory(p)
                except DamagedTrajectoryError as err:
                    damaged.append(err.path.name)
        if damaged:
            raise DatasetError(f"{self.root}: {len(damaged)} damaged trajectory file(s): {', '.join(damaged[:20])}"
                               f"{' ...' if len(damaged) > 20 else ''}; rerun 'pinpoint generate' with the same "
                               "settings to move them aside and solve them again")
        return out

    def split_status(self, split: str) -> dict:
        """How the trajectories of a split stand: requested, solved, failed (the expert
        found no validated solution), missing (no file yet)."""
        solved = failed = missing = 0
        for i in self.splits[split]:
            rec = self.trajectory(i)
            if rec is None:
                missing += 1
            elif rec["success"]:
                solved += 1
            else:
                failed += 1
        return {"requested": len(self.splits[split]), "solved": solved, "failed": failed, "missing": missing}

    def pairs(self, split: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(states [P, 6], controls [P, n_u], trajectory ids [P]) of the successful
        trajectories of a split, in the manifest's order.

        Read from the consolidated store (controllers.pair_store: memory-mapped, read-only
        arrays), which is rebuilt from the trajectory files first when it is missing,
        stale or damaged; ``store_status[split]`` says which. A folder this process cannot
        write is read file by file (the same arrays, in memory)."""
        if split not in self.splits:
            raise DatasetError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
        if not os.access(self.root, os.W_OK):
            self.store_status[split] = "read-only folder: read from the trajectory files"
            return self.pairs_from_files(split)
        self.store_status[split] = self._refresh_store(split)
        return pair_store.load_split(self.root, split)

    def _refresh_store(self, split: str) -> str:
        """Rebuilds ``split``'s store unless it is fresh; returns how it was found."""
        status = pair_store.store_status(self.root, self.manifest, split)
        if status == "fresh":
            return status
        pair_store.build_split(self.root, self.manifest, split, self.trajectory, self.spec.num_states,
                               self.spec.num_controls)
        return f"rebuilt ({status})"

    def build_pair_store(self) -> None:
        """Brings every split's consolidated store up to date (see ``pairs``)."""
        for split in self.splits:
            self.store_status[split] = self._refresh_store(split)

    def pairs_from_files(self, split: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``pairs`` read file by file, without the store."""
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
    known = [r["iterations"] for r in solved if r["iterations"] >= 0]
    return {
        "lander": ds.identity["lander"],
        "requested": ds.identity["trajectories"],
        "completed": len(recs),
        "missing": ds.identity["trajectories"] - len(recs),
        "splits": splits,
        "failures": failures,
        "trajectory_ids": sorted(recs),
        "backend": expert_backend_name(ds.identity.get("expert", {})),
        "median_solve_seconds": float(np.median([r["solve_seconds"] for r in solved])) if solved else None,
        "median_iterations": float(np.median(known)) if known else None,
        "iterations_unknown": len(solved) - len(known),
        "median_cost": float(np.median([r["cost"] for r in solved])) if solved else None,
    }
