"""Dataset scale: a synthetic campaign of the paper's size in the real trajectory format,
then the time and peak memory to consolidate it into the pairs store and to load every
pair from the store, against reading the trajectory files one by one, in the same run.

    python benchmarks/dataset_scale.py [--trajectories 90000] [--nodes 100] [--out DIR]

Each phase runs in a fresh process, so its peak resident memory (ru_maxrss) is its own.
The synthetic files are written with the campaign's own writer (checksummed .npz, one
per trajectory) and a real manifest; their arrays are seeded noise of the right shapes.
Targets (issue 12): loading 9 M pairs takes <= 60 s and <= 2 GB.
"""

from __future__ import annotations

import argparse
import multiprocessing
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _peak_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # kB on Linux


def _write_range(args) -> int:
    out, lander, nodes, ids = args
    from controllers.campaign import write_trajectory
    from controllers.expert import ExpertSolution
    from landers.spec import get_spec

    spec = get_spec(lander)
    for i in ids:
        rng = np.random.default_rng(i)
        states = rng.standard_normal((nodes, spec.num_states))
        sol = ExpertSolution(lander=spec.name, x0=states[0], success=True, reason="synthetic", cost=1.0,
                             t_final=10.0, times=np.linspace(0.0, 10.0, nodes), states=states,
                             controls=rng.standard_normal((nodes, spec.num_controls)), iterations=0,
                             total_iterations=0, attempts=1, solve_seconds=0.0, max_defect=0.0,
                             max_bound_violation=0.0, terminal_error=0.0, guess="synthetic")
        write_trajectory(Path(out), int(i), sol)
    return len(ids)


def _consolidate(out: str) -> tuple:
    from controllers.campaign import TrajectoryDataset

    t = time.perf_counter()
    TrajectoryDataset(Path(out)).build_pair_store()
    return time.perf_counter() - t, _peak_mb()


def _load(out: str, from_files: bool) -> tuple:
    """Every split's pairs, touched (summed) so that every page is really read."""
    from controllers.campaign import TrajectoryDataset

    t = time.perf_counter()
    ds = TrajectoryDataset(Path(out))
    pairs, check, status = 0, 0.0, []
    for split in ds.splits:
        X, U, ids = ds.pairs_from_files(split) if from_files else ds.pairs(split)
        pairs += len(X)
        check += float(np.asarray(X).sum()) + float(np.asarray(U).sum())
        status.append(ds.store_status.get(split, "files"))
    return time.perf_counter() - t, _peak_mb(), pairs, check, status


def _in_child(fn, *args):
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(1) as pool:
        return pool.apply(fn, args)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--trajectories", type=int, default=90000)
    p.add_argument("--nodes", type=int, default=100)
    p.add_argument("--workers", type=int, default=2, help="processes writing the synthetic files")
    p.add_argument("--out", help="dataset folder to write (default: a temporary one, removed afterwards)")
    p.add_argument("--skip-file-load", action="store_true", help="leave out the file-by-file comparison")
    args = p.parse_args()
    from controllers.campaign import CampaignSettings, prepare_folder
    from controllers.expert import ExpertSettings

    tmp = None
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="pinpoint-scale-"))
    if not args.out:
        tmp = out
    try:
        settings = CampaignSettings(lander="point-mass", trajectories=args.trajectories, seed=0,
                                    expert=ExpertSettings(nodes=args.nodes))
        prepare_folder(out / "data", settings)
        data = out / "data"
        t = time.perf_counter()
        chunks = np.array_split(np.arange(args.trajectories), max(1, args.workers * 16))
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(args.workers) as pool:
            written = sum(pool.map(_write_range, [(str(data), "point-mass", args.nodes, c.tolist()) for c in chunks]))
        write_s = time.perf_counter() - t
        size_mb = sum(f.stat().st_size for f in (data / "trajectories").iterdir()) / 2**20
        cons_s, cons_mb = _in_child(_consolidate, str(data))
        load_s, load_mb, pairs, check, status = _in_child(_load, str(data), False)
        again_s, again_mb, _, check2, status2 = _in_child(_load, str(data), False)
        rows = [("write synthetic files (the campaign's writer)", write_s, None, f"{written} files, {size_mb:.0f} MiB"),
                ("consolidate into the pairs store", cons_s, cons_mb, ""),
                ("load every pair from the store (first)", load_s, load_mb, f"{pairs:,} pairs; {'/'.join(status)}"),
                ("load every pair from the store (again)", again_s, again_mb, f"{'/'.join(status2)}")]
        if not args.skip_file_load:
            file_s, file_mb, pairs_f, check_f, _ = _in_child(_load, str(data), True)
            if pairs_f != pairs or check_f != check:
                raise AssertionError("the store's pairs differ from the files' pairs")
            rows.append(("load every pair file by file (before the store)", file_s, file_mb, f"{pairs_f:,} pairs"))
        if check2 != check:
            raise AssertionError("two loads of the store gave different pairs")
        print(f"dataset scale: {args.trajectories} point-mass trajectories x {args.nodes} nodes, "
              f"{multiprocessing.cpu_count()} cores")
        print(f"{'phase':<52} {'seconds':>9} {'peak MiB':>9}  note")
        print("-" * 100)
        for name, sec, mb, note in rows:
            print(f"{name:<52} {sec:>9.1f} {'' if mb is None else f'{mb:.0f}':>9}  {note}")
        target = load_s <= 60 and load_mb <= 2048
        print(f"target (load <= 60 s and <= 2048 MiB): {'met' if target else 'MISSED'} "
              f"({load_s:.1f} s, {load_mb:.0f} MiB)")
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
