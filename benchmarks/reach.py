"""The reach certificate (certification/verification/reach.py) on a trained run folder:
for each target (the run's largest sound Jacobian funnel, or the tolerances' box G), each
rate rule (the knee's proportional rate below reach.knee, or the uniform rate, knee 0) and
each box budget, the level of W proved, its floor, the boxes left open, W's sampled
decrease share on its training states, the proved share of the initial-condition box and
the landing-time bound, all in one run with the same settings otherwise.

    python benchmarks/reach.py RUN [--lander point-mass] [--boxes 30000 300000]
                               [--targets funnel tolerances] [--knees 0.1 0]

Writes benchmarks/results/reach.json (``--name``: another name there).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.record import save  # noqa: E402
from certification.verification.reach import (ReachSettings, ReachTarget, certify_reach, funnel_target,  # noqa: E402
                                              target_box)
from controllers.policy import PolicyNetwork  # noqa: E402
from landers.spec import LandingTolerances  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", metavar="RUN", help="a run folder with policy.pt and verification.json")
    ap.add_argument("--lander", default="point-mass", help="point-mass or rigid-body")
    ap.add_argument("--boxes", type=int, nargs="+", default=[30000], help="boxes per round's search of D")
    ap.add_argument("--targets", nargs="+", default=["funnel", "tolerances"], choices=["funnel", "tolerances"])
    ap.add_argument("--knees", type=float, nargs="+", default=[0.1, 0.0], help="reach.knee values (0: uniform rate)")
    ap.add_argument("--name", default="reach", help="the result file's name in benchmarks/results/")
    args = ap.parse_args()
    d = Path(args.run) / args.lander
    policy = PolicyNetwork.load(d / "policy.pt")
    tol = LandingTolerances()
    G = target_box(policy.spec, tol)
    verification = json.loads((d / "verification.json").read_text()) if (d / "verification.json").exists() else {}
    rows = []
    for name in args.targets:
        # The largest sound funnel even when it lies inside G (the stage takes it only
        # when it holds G's whole box), so that the two targets are compared.
        target = funnel_target(G, verification, containing=False) if name == "funnel" else ReachTarget(G)
        for knee in args.knees:
            for boxes in args.boxes:
                s = dataclasses.replace(ReachSettings(), max_boxes=boxes, knee=knee)
                t = time.perf_counter()
                rec = certify_reach(policy, s, tol, progress=False, log=lambda m: None, target=target)
                wall = time.perf_counter() - t
                last = rec["rounds"][-1]
                rows.append([Path(args.run).name, target.name, knee, boxes, rec["sound"], rec["level"],
                             rec["floor"], last["open"],
                             last["training"]["decrease_share"], rec["shell_fraction"], rec["proved_volume_fraction"],
                             rec["sampled_fraction"], rec["time_bound"], round(wall)])
                print(rows[-1], flush=True)
    save(args.name, "The reach certificate by target, rate rule and budget", [
        "run", "target", "knee [W]", "boxes per round", "sound", "level w [W]", "floor m [W]",
        "boxes open (last round)", "decrease share (training states)",
        "shell around the target in {W ≤ w} (sampled)", "IC box share proved (volume)",
        "IC box share in {W ≤ w} (sampled)", "landing-time bound [s]", "wall [s]"], rows,
        notes=["W: ReachSettings' defaults otherwise (2 counterexample-guided rounds, 400 epochs per round), "
               "one run of this script; the decrease share is the share of W's training states outside the "
               "target, with a label below the horizon, that decrease at the rate asked (twice that is trained "
               "for). Shell: uniform draws of 4 × the target's box, outside the target (0: the level proves "
               "nothing beyond the target). Knee 0: W_dot ≤ −ε everywhere; knee k: W_dot ≤ −ε min(1, W/k). W units: time to go / "
               "reach.time_scale."])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
