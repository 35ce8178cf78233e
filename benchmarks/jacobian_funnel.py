"""The Jacobian funnel (certification/verification/jacobian.py) against the branch and
bound, on the quadratic candidates of trained run folders: for each run, each candidate
(the Lyapunov-equation P and, for a policy trained to a terminal law, the law's Riccati S)
and each box count, the proved level, the multiple of the landing tolerances' box inside
it, the decay rate and the time bound into the tolerances, with the policy Jacobian's
enclosure as second-order forms, affine forms and the interval hull, all in one run;
beside them, the branch and bound's own record from the run's verify stage (its boxes,
tolerance-box multiple and level-wise reach-time bound).

    python benchmarks/jacobian_funnel.py RUN [RUN ...] [--lander point-mass] [--boxes 2000 8000]
                                         [--orders 2 1 0]

Writes benchmarks/results/jacobian_funnel.json (``--name``: another name there).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.record import save  # noqa: E402
from certification.lyapunov import QuadraticLyapunov  # noqa: E402
from certification.verification.candidates import lyapunov_equation_P  # noqa: E402
from certification.verification.graph import CandidateGraph, ClosedLoopBounds  # noqa: E402
from certification.verification.jacobian import JacobianSettings, prove_jacobian_funnel  # noqa: E402
from certification.verification.lander import tolerance_half_widths  # noqa: E402
from controllers.policy import PolicyNetwork  # noqa: E402
from controllers.terminal_law import terminal_law  # noqa: E402
from landers.spec import LandingTolerances  # noqa: E402
from pinpoint.settings import settings_from_record  # noqa: E402

ORDERS = {2: "second-order forms", 1: "affine forms", 0: "interval hull"}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", metavar="RUN", help="run folders with policy.pt (and verification.json)")
    ap.add_argument("--lander", default="point-mass", help="point-mass or rigid-body")
    ap.add_argument("--boxes", type=int, nargs="+", default=[2000, 8000], help="box counts per proof")
    ap.add_argument("--orders", type=int, nargs="+", default=[2, 1, 0],
                    help="the Jacobian enclosures: 2 second-order forms, 1 affine forms, 0 the interval hull")
    ap.add_argument("--name", default="jacobian_funnel", help="the result file's name in benchmarks/results/")
    args = ap.parse_args()
    rows = []
    for run in map(Path, args.runs):
        rows += _run_rows(run, args)
    save(args.name, "The Jacobian funnel against the branch and bound", [
        "run", "terminal law ×", "law weight", "slope weight", "fuel gap median [%]", "candidate", "method", "boxes", "sound", "level c",
        "tolerance box ×k proved inside", "decay rate α [1/s]", "time into the tolerances ≤ [s]", "wall [s]"], rows,
        notes=["Fuel gap: the run's own Monte Carlo (report.json), against the expert from the same initial states. "
               "Jacobian rows: this script, one process; decay rate α = verification.jacobian_decay_fraction's "
               "default share of each candidate's linear decay rate. Branch-and-bound rows: the run's own verify "
               "stage (verification.json), its boxes counted in its own units (V and V̇ enclosures); its time column "
               "is its level-wise reach-time bound from {V ≤ c} to {V ≤ ρ}."])
    return 0


def _run_rows(run: Path, args) -> list:
    from certification.verification.settings import VerificationSettings

    d = run / args.lander
    policy = PolicyNetwork.load(d / "policy.pt")
    spec = policy.spec
    tol = LandingTolerances()
    h = tolerance_half_widths(spec, tol)
    study = settings_from_record(json.loads((run / "settings.json").read_text()))
    law_settings = study.for_lander(spec.name).terminal_law
    law = terminal_law(spec, tol, law_settings)
    verified = json.loads((d / "verification.json").read_text()) if (d / "verification.json").exists() else {}
    candidates = {"quadratic_lyapunov": lyapunov_equation_P(policy)}
    if law is not None:
        candidates["quadratic_lqr"] = law.S
    fraction = VerificationSettings().jacobian_decay_fraction
    report = json.loads((run / "report.json").read_text()) if (run / "report.json").exists() else {}
    fuel = ((report.get(spec.name) or {}).get("monte_carlo") or {}).get("fuel_gap_median_pct")
    head = [run.name, law_settings.box_multiple, law_settings.weight if law is not None else 0.0,
            law_settings.slope_weight if law is not None else 0.0, fuel]
    rows = []
    for name, P in candidates.items():
        if P is None:
            continue
        bb = verified.get(name) or {}
        if bb:
            rows.append(head + [name, "branch and bound (verify stage)", bb.get("boxes"), bb.get("sound"),
                                bb.get("level"), bb.get("tolerance_box_multiple"), None, bb.get("reach_time_bound"),
                                bb.get("wall_seconds")])
        bounds = ClosedLoopBounds(CandidateGraph(QuadraticLyapunov(P, spec.num_states)), policy, spec,
                                  torch.eye(spec.num_states, dtype=torch.float64))
        for boxes in args.boxes:
            for order in args.orders:
                label = ORDERS[order]
                t = time.perf_counter()
                rec = prove_jacobian_funnel(bounds, np.asarray(P, float), spec.domain_lower, spec.domain_upper, h,
                                            JacobianSettings(max_boxes=boxes, decay_fraction=fraction, order=order))
                rows.append(head + [name, f"Jacobian funnel, {label}", rec["boxes"], rec["sound"], rec["level"],
                                    rec["tolerance_box_multiple"], rec["decay_rate"], rec["time_to_tolerances"],
                                    round(time.perf_counter() - t, 1)])
                print(rows[-1])
    return rows


if __name__ == "__main__":
    sys.exit(main())
