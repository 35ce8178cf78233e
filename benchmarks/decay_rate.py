"""The decay rate the branch and bound proves, at equal box budgets: for each share
``verification.rate_fraction`` of the candidate's local decay rate |gamma|, the level
proved, the multiple of the landing tolerances' box inside it, and the time bound from
the proved set {V <= c} into {V <= rho} (inside the tolerances), against Drake landings
from the set's boundary.

    python benchmarks/decay_rate.py NAME=RUN [NAME=RUN ...] [--lander point-mass]
                                    [--candidates quadratic_lyapunov quadratic_lqr]
                                    [--fractions 0 0.25 0.5 0.75] [--minutes 2.5] [--drake 30]

Each row verifies one candidate of the run's policy with the run's own verification
settings (settings.json) but ``rate_fraction``, a budget of ``--minutes`` counted in
boxes at the quick preset's rate (verification.boxes_per_minute), and no Jacobian funnel,
so the time bound is the branch and bound's own (``reach_time_bound``). At share 0 the
search proves V_dot <= -delta, delta 1 % of |gamma| rho; at share s > 0 it proves
V_dot <= -s |gamma| V - delta. For a quadratic candidate's sound set, ``--drake`` landings
in Drake's Simulator start from independent draws of its boundary x^T P x = c
(certification.monte_carlo.funnel_landings): the slowest first time one has
x^T P x <= rho, which the bound must exceed, and the slowest time into the tolerances.
Writes benchmarks/results/decay_rate.json (``--name``: another name there).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.record import RunForVerification, named_runs, run_cli, save  # noqa: E402
from landers.errors import InputError  # noqa: E402


def main() -> int:
    import numpy as np

    from certification.monte_carlo import funnel_landings
    from certification.verification import CANDIDATES
    from pinpoint.settings import preset

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", metavar="NAME=RUN", help="a run's name and its run folder")
    ap.add_argument("--lander", default="point-mass", help="point-mass, rigid-body or both")
    ap.add_argument("--candidates", nargs="+", default=["quadratic_lyapunov", "quadratic_lqr"],
                    choices=list(CANDIDATES), help="the candidates verified")
    ap.add_argument("--fractions", nargs="+", type=float, default=[0.0, 0.25, 0.5, 0.75],
                    help="the shares of |gamma| asked as the decay rate (verification.rate_fraction)")
    ap.add_argument("--minutes", type=float, default=2.5, help="each row's budget [min], counted in boxes")
    ap.add_argument("--drake", type=int, default=30, help="Drake landings from each sound set's boundary")
    ap.add_argument("--name", default="decay_rate", help="the result file's name in benchmarks/results/")
    args = ap.parse_args()
    if not args.minutes > 0:
        raise InputError("argument --minutes must be > 0")
    if not all(0 <= f < 1 for f in args.fractions):
        raise InputError("argument --fractions must lie in [0, 1)")
    if args.drake < 0:
        raise InputError("argument --drake must be >= 0")
    landers = ["point-mass", "rigid-body"] if args.lander == "both" else [args.lander]
    rate = preset("quick").verification.boxes_per_minute
    rows = []
    for lander in landers:
        for name, run in named_runs(args.runs, lander):
            r = RunForVerification(run, lander)
            for candidate in args.candidates:
                for fraction in args.fractions:
                    vs = dataclasses.replace(r.settings.verification, candidates=(candidate,),
                                             budget_minutes=args.minutes, boxes_per_minute=rate, jacobian_boxes=0,
                                             rate_fraction=fraction)
                    rec, wall = r.verify(candidate, vs)
                    bound = rec.get("landing_time_bound")
                    drake = {}
                    if rec["sound"] and rec.get("P") is not None and args.drake and bound is not None:
                        drake = funnel_landings(r.policy, np.asarray(rec["P"]), rec["level"], r.tolerances,
                                                args.drake, min(max(1.05 * bound, 10.0), 120.0),
                                                seed=r.settings.verification.seed,
                                                inner_level=rec["inner_level"])
                    slow = drake.get("slowest_time_to_inner")
                    check = rec.get("sampled_check") or {}
                    rows.append([name, lander, candidate, fraction, bool(rec["sound"]), rec.get("decay_rate"),
                                 rec["level"], rec.get("inner_level"), rec.get("tolerance_box_multiple", 0.0),
                                 rec.get("boxes", 0), bound,
                                 f"{drake['reached_inner']}/{drake['states']}" if drake else None, slow,
                                 drake.get("slowest_time_to_land"),
                                 bound / slow if bound is not None and slow else None,
                                 bound / drake["slowest_time_to_land"]
                                 if bound is not None and drake.get("slowest_time_to_land") else None,
                                 f"{check.get('decay_violations')}/{check.get('inside')}" if check else None,
                                 rec.get("reason"), round(wall, 1)])
                    print(f"{name} {lander} {candidate} rate share {fraction:g}: level {rec['level']:.4g}, "
                          f"{rec.get('tolerance_box_multiple', 0.0):.4g} x the box, bound {bound} s, Drake slowest "
                          f"into rho {slow} s, {rec.get('boxes', 0)} boxes, {wall:.0f} s")
    save(args.name, "The proved decay rate at equal box budgets", [
        "run", "lander", "candidate", "rate share of |γ|", "sound", "decay rate λ [1/s]", "level c", "inner level ρ",
        "tolerance box ×k proved inside", "boxes", "landing-time bound (quadratic: into {V ≤ ρ}) [s]", "Drake: reached {V ≤ ρ}",
        "Drake: slowest into {V ≤ ρ} [s]", "Drake: slowest landing [s]", "bound / Drake slowest into {V ≤ ρ}", "bound / Drake slowest landing",
        "sampled check: decay violations / states", "reason", "wall [s]"], rows,
        notes=[f"Each row: one candidate, {args.minutes:g} budget minutes counted at {rate:,} boxes a minute (the "
               "budget also pays the boundary search and the cross-check, so the boxes column is less), no "
               "Jacobian funnel, the run's own verification settings otherwise. Drake: "
               f"{args.drake} landings from independent uniform draws of the proved set's boundary x^T P x = c, "
               "run 1.05 x the bound (at least 10 s, at most 120 s), logged states; the time into {V ≤ ρ} is the "
               "first logged state there (an upper estimate of the true first time). The sampled check counts "
               "independent states of {ρ ≤ V ≤ c} that break the proved V̇ ≤ −λV − δ."])
    return 0


if __name__ == "__main__":
    run_cli(main)
