"""The branch and bound's split rule at equal box budgets: the level each candidate is
proved to, and the multiple of the landing tolerances' box inside it, with the split
score's error share (``verification.split_error_share``: "quadratics", the default, for
the quadratic and quartic candidates; "all" for the NNLF, which the default leaves out)
and without it ("none": V_dot's sensitivity alone).

    python benchmarks/split_rule.py NAME=RUN [NAME=RUN ...] [--lander point-mass]
                                    [--candidates nnlf quadratic_lyapunov ...] [--minutes 2.5]

Each row verifies one candidate of the run's policy with the run's own verification
settings (settings.json), a budget of ``--minutes`` counted in boxes at the quick
preset's rate (verification.boxes_per_minute), so both rules bound about the same count
of boxes, and no Jacobian funnel. quadratic_lqr needs the run's terminal law; candidates
the run cannot make are rows with their reason. Where a box is split never bears on
soundness: both rules prove sound levels, and the comparison is how far each gets.
Writes benchmarks/results/split_rule.json (``--name``: another name there).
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
    from certification.verification import CANDIDATES
    from pinpoint.settings import preset

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", metavar="NAME=RUN", help="a run's name and its run folder")
    ap.add_argument("--lander", default="point-mass", help="point-mass, rigid-body or both")
    ap.add_argument("--candidates", nargs="+", default=["nnlf", "quadratic_lyapunov", "quadratic_lqr"],
                    choices=list(CANDIDATES), help="the candidates verified")
    ap.add_argument("--minutes", type=float, default=2.5, help="each candidate's budget [min], counted in boxes")
    ap.add_argument("--name", default="split_rule", help="the result file's name in benchmarks/results/")
    args = ap.parse_args()
    if not args.minutes > 0:
        raise InputError("argument --minutes must be > 0")
    landers = ["point-mass", "rigid-body"] if args.lander == "both" else [args.lander]
    rate = preset("quick").verification.boxes_per_minute
    rows = []
    for lander in landers:
        for name, run in named_runs(args.runs, lander):
            r = RunForVerification(run, lander)
            for candidate in args.candidates:
                kind_share = "all" if candidate == "nnlf" else "quadratics"
                for share in ("none", kind_share):
                    vs = dataclasses.replace(r.settings.verification, candidates=(candidate,),
                                             budget_minutes=args.minutes, boxes_per_minute=rate, jacobian_boxes=0,
                                             split_error_share=share)
                    rec, wall = r.verify(candidate, vs)
                    rule = "sensitivity alone" if share == "none" else f"sensitivity + error share ({share})"
                    rows.append([name, lander, candidate, rule, bool(rec["sound"]), rec["level"],
                                 rec.get("tolerance_box_multiple", 0.0), rec.get("boxes", 0), rec.get("reason"),
                                 round(wall, 1)])
                    print(f"{name} {lander} {candidate} ({rule}): level {rec['level']:.4g}, "
                          f"{rec.get('tolerance_box_multiple', 0.0):.4g} x the tolerances' box, {rec.get('boxes', 0)} "
                          f"boxes, {wall:.0f} s")
    save(args.name, "The split rule at equal box budgets", [
        "run", "lander", "candidate", "split score", "sound", "level c", "tolerance box ×k proved inside", "boxes",
        "reason", "wall [s]"], rows,
        notes=[f"Each row: one candidate, {args.minutes:g} budget minutes counted at {rate:,} boxes a minute (the "
               "budget also pays the boundary search and the cross-check, so the boxes column is less), "
               "the run's own verification settings otherwise. The default, split_error_share 'quadratics', is "
               "the error share for the quadratic and quartic candidates and the sensitivity alone for the NNLF; "
               "the NNLF's error-share row is split_error_share 'all'."])
    return 0


if __name__ == "__main__":
    run_cli(main)
