"""Scaling on a Dask cluster: a fixed expert campaign and a fixed set of closed-loop
landings on a LocalCluster of 1 and then 2 single-threaded worker processes, beside the
local process pool, in the same run; and the scheduler's cost per task.

    python benchmarks/cluster.py [--trajectories 60] [--landings 1000] [--run runs/quick]

Each Dask configuration runs the campaign twice, into two folders: first on fresh
workers ("cold": every worker first imports pydrake and builds its expert, a cost paid
once per worker process), then again on the same workers ("warm": what every later
chunk of a long campaign costs). The landings use RUN's trained point-mass policy
(RUN/point-mass/policy.pt, nnlf.pt); without one, the landing rows are left out.
Target (issue 12): campaign speedup >= 1.8x on 2 workers; the warm speedup is the one a
campaign of the paper's 90,000 trajectories sees.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _noop(x):
    return x


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--trajectories", type=int, default=60)
    p.add_argument("--landings", type=int, default=1000)
    p.add_argument("--run", default="runs/quick", help="a run folder with a trained point-mass policy")
    p.add_argument("--tasks", type=int, default=2000, help="no-op tasks for the per-task overhead")
    args = p.parse_args()

    from distributed import Client, LocalCluster

    from certification.monte_carlo import MonteCarloSettings, run_monte_carlo
    from controllers.campaign import CampaignSettings, TrajectoryDataset, run_campaign
    from controllers.expert import ExpertSettings
    from controllers.parallel import DaskExecutor, LocalProcessExecutor

    campaign = CampaignSettings(lander="point-mass", trajectories=args.trajectories, seed=3,
                                expert=ExpertSettings(tolerance=1e-5))
    run_dir = Path(args.run) / "point-mass"
    have_policy = (run_dir / "policy.pt").exists() and (run_dir / "nnlf.pt").exists()
    mc = MonteCarloSettings(landings=args.landings, expert_fuel_landings=0)
    tmp = Path(tempfile.mkdtemp(prefix="pinpoint-cluster-"))
    rows, reference = [], {}
    try:
        def campaign_seconds(executor, out):
            t = time.perf_counter()
            run_campaign(out, campaign, executor=executor, progress=False)
            seconds = time.perf_counter() - t
            recs = TrajectoryDataset(out).records()
            ref = reference.setdefault("campaign", recs)
            same = sorted(recs) == sorted(ref) and all((recs[i]["states"] == ref[i]["states"]).all() for i in recs)
            return seconds, same

        def measure(label, make_executor, workers, warm_too):
            executor = make_executor()
            try:
                cold, same = campaign_seconds(executor, tmp / f"{label}-{workers}-cold")
                warm = float("nan")
                if warm_too:
                    warm, same_warm = campaign_seconds(executor, tmp / f"{label}-{workers}-warm")
                    same = same and same_warm
                land, landed = float("nan"), None
                if have_policy:
                    t = time.perf_counter()
                    res = run_monte_carlo(run_dir / "policy.pt", run_dir / "nnlf.pt", mc, progress=False,
                                          executor=executor)
                    land = time.perf_counter() - t
                    landed = res.summary["landed"]
                    same = same and landed == reference.setdefault("landed", landed)
                rows.append((label, workers, cold, warm, land, landed, same))
            finally:
                if isinstance(executor, DaskExecutor):
                    executor.close()

        # The local pool starts fresh processes for every campaign: it has no warm run.
        measure("local pool", lambda: LocalProcessExecutor(2), 2, warm_too=False)
        overhead = None
        for workers in (1, 2):
            with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                              dashboard_address=None) as cluster:
                measure("dask", lambda: DaskExecutor(cluster.scheduler_address), workers, warm_too=True)
                if workers == 2:
                    with Client(cluster.scheduler_address) as client:
                        client.submit(_noop, 0).result()
                        t = time.perf_counter()
                        futures = [client.submit(_noop, i, pure=False) for i in range(args.tasks)]
                        client.gather(futures)
                        overhead = (time.perf_counter() - t) / args.tasks
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"cluster scaling: {args.trajectories} point-mass expert solves (tol 1e-5), "
          f"{args.landings if have_policy else 0} landings of {run_dir if have_policy else '(no policy)'}")
    print(f"{'executor':<12} {'workers':>7} {'campaign, cold [s]':>19} {'campaign, warm [s]':>19} "
          f"{'landings [s]':>13} {'landed':>7}  same data")
    print("-" * 96)
    for label, w, cold, warm, land, landed, same in rows:
        print(f"{label:<12} {w:>7} {cold:>19.1f} {warm:>19.1f} {land:>13.1f} {'' if landed is None else landed:>7}  {same}")
    d1 = next(r for r in rows if r[0] == "dask" and r[1] == 1)
    d2 = next(r for r in rows if r[0] == "dask" and r[1] == 2)
    print(f"campaign speedup, 2 workers over 1: warm {d1[3] / d2[3]:.2f}x (target >= 1.8x), "
          f"cold {d1[2] / d2[2]:.2f}x (each worker's pydrake import and expert build included)")
    if have_policy:
        print(f"landings speedup, 2 workers over 1: {d1[4] / d2[4]:.2f}x")
    print(f"scheduler cost per task ({args.tasks} no-op tasks, 2 workers): {1e6 * overhead:.0f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
