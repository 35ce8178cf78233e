"""The SOS quartic's program (the verifier's ``sos_quartic`` candidate) by lander and solver:
its largest Gram block, its wall time and the solver's status.

    python benchmarks/sos_quartic.py NAME=RUN [NAME=RUN ...] [--lander both]
                                     [--solvers clarabel csdp] [--time-limit 180]

The program (certification.verification.candidates.sos_quartic) asks a quartic
V = y^T M y, y = [x; x_i x_j], to decrease along a polynomial surrogate of the policy on
the tolerances' box. Its size follows the degree of V_dot: on the rigid body, sin and cos
enter the surrogate's equations (``verification.quartic_trig_order``, 1 here, as in the
settings' default). Each row builds and solves the program once, at one torch thread,
with the run's own verification settings but the solver and time limit given here
(Clarabel's own option, read between its iterations; CSDP has none in Drake). Times are
wall seconds on this machine: compare rows of the same run. Writes
benchmarks/results/sos_quartic.json (``--name``: another name there).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.record import named_runs, run_cli, save  # noqa: E402
from landers.errors import InputError  # noqa: E402


def main() -> int:
    import json

    import numpy as np
    import torch

    from certification.verification.candidates import sos_quartic
    from certification.verification.lander import tolerance_half_widths
    from controllers.policy import PolicyNetwork
    from pinpoint.settings import settings_from_record

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", metavar="NAME=RUN", help="a run's name and its run folder")
    ap.add_argument("--lander", default="both", help="point-mass, rigid-body or both")
    ap.add_argument("--solvers", nargs="+", default=["clarabel", "csdp"], choices=["clarabel", "csdp"],
                    help="the SOS program's solvers")
    ap.add_argument("--time-limit", type=float, default=180.0, help="Clarabel's time limit [s] (0: none)")
    ap.add_argument("--name", default="sos_quartic", help="the result file's name in benchmarks/results/")
    args = ap.parse_args()
    if not args.time_limit >= 0:
        raise InputError("argument --time-limit must be >= 0 seconds (0: none)")
    torch.set_num_threads(1)
    landers = ["point-mass", "rigid-body"] if args.lander == "both" else [args.lander]
    rows = []
    for lander in landers:
        for name, run in named_runs(args.runs, lander):
            policy = PolicyNetwork.load(run / lander / "policy.pt")
            s = settings_from_record(json.loads((run / "settings.json").read_text())).for_lander(lander)
            h = tolerance_half_widths(policy.spec, s.monte_carlo.tolerances())
            for solver in args.solvers:
                vs = dataclasses.replace(s.verification, quartic_solver=solver, quartic_time_limit=args.time_limit)
                out = sos_quartic(policy, h, vs, log=print)
                made = out["M"] is not None
                rows.append([name, lander, solver, int(vs.quartic_trig_order), out["surrogate"]["largest_gram_block"],
                             out["seconds"], out["status"], made,
                             float(np.linalg.eigvalsh(out["M"]).min()) if made else None])
    save(args.name, "The SOS quartic's program by lander and solver", [
        "run", "lander", "solver", "sin/cos order", "largest Gram block [rows]", "wall [s]", "status",
        "candidate made", "M's least eigenvalue"], rows,
        notes=[f"Each row: the run's policy, the program built and solved once at one torch thread; Clarabel's time "
               f"limit {args.time_limit:g} s (read between its iterations, so its wall time can pass it). Wall "
               "seconds on this machine: compare rows of one run. At sin/cos order 3 the rigid body's program has a "
               "210-row Gram block; its Clarabel solve was killed for memory at 23.6 GB resident on a 24-GB machine, "
               "so it is not a row here."])
    return 0


if __name__ == "__main__":
    run_cli(main)
