"""Expert campaigns end to end: the quick preset's point-mass campaign (180 trajectories,
2 local workers) with the exact and the Drake backend in the same run, and a slice of the
paper preset's 90,000-trajectory campaign on a Dask LocalCluster of 2 single-threaded
workers, with the full campaign's wall time estimated per worker count from it.

    python benchmarks/campaign.py [--trajectories 180] [--slice 1800] [--skip-drake]

Each campaign writes a fresh dataset folder (the same files a run writes: trajectories,
manifest, checksums) and is timed from the call to the finished dataset. The estimate
for W workers is (90,000 / slice) x (the slice's wall time - its start-up) x 2 / W +
the start-up: the slice's rate per worker, assumed to scale linearly (the campaign's
tasks are independent; benchmarks/cluster.py measures the scaling on this machine).
Writes benchmarks/results/campaign.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.record import save  # noqa: E402
from controllers.campaign import CampaignSettings, run_campaign  # noqa: E402
from controllers.expert import ExpertSettings  # noqa: E402
from controllers.parallel import local_executor  # noqa: E402

PAPER_TRAJECTORIES = 90_000


def timed_campaign(settings: CampaignSettings, executor) -> tuple[float, dict]:
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        info = run_campaign(Path(tmp) / "data", settings, executor, progress=False)
        return time.perf_counter() - t, info


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trajectories", type=int, default=180, help="the quick preset's campaign size")
    ap.add_argument("--slice", type=int, default=1800, help="trajectories of the paper-preset slice on Dask")
    ap.add_argument("--skip-drake", action="store_true", help="leave out the Drake-backend campaign")
    args = ap.parse_args()
    rows = []
    quick = CampaignSettings(lander="point-mass", trajectories=args.trajectories)
    seconds = {}
    for backend in ("exact",) + (() if args.skip_drake else ("drake",)):
        s = dataclasses.replace(quick, expert=dataclasses.replace(quick.expert, backend=backend))
        wall, info = timed_campaign(s, local_executor(2))
        seconds[backend] = wall
        rows.append([f"quick campaign, backend {backend}, 2 local workers", args.trajectories, wall,
                     args.trajectories / wall, len(info.get("failures") or []), info.get("median_solve_seconds")])
    if "drake" in seconds:
        rows.append(["ratio drake / exact (wall time)", "", seconds["drake"] / seconds["exact"], "", "", ""])

    from distributed import Client, LocalCluster

    from controllers.parallel import DaskExecutor

    paper = CampaignSettings(lander="point-mass", trajectories=args.slice,
                             expert=dataclasses.replace(ExpertSettings(), tolerance=1e-8))
    t0 = time.perf_counter()
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster):
        startup = time.perf_counter() - t0
        wall, info = timed_campaign(paper, DaskExecutor(cluster.scheduler_address))
    rows.append(["paper-preset slice (tolerance 1e-8), Dask LocalCluster 2 workers", args.slice, wall,
                 args.slice / wall, len(info.get("failures") or []), info.get("median_solve_seconds")])
    per_worker = (wall / args.slice) * 2  # seconds per trajectory per worker
    for workers in (2, 16, 64, 256):
        est = PAPER_TRAJECTORIES * per_worker / workers + startup
        rows.append([f"estimate: paper campaign, {workers} workers [h]", PAPER_TRAJECTORIES, est / 3600, "", "", ""])
    save("campaign", "Expert campaigns end to end", ["campaign", "trajectories", "wall [s]", "trajectories/s",
                                                      "failures", "median solve [s]"], rows,
         notes=[f"Dask cluster start-up {startup:.1f} s (included in the estimates); estimates assume linear "
                "scaling per worker from the slice's rate."])
    return 0


if __name__ == "__main__":
    sys.exit(main())
