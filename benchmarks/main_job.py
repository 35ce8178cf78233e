"""Stage times of a run folder, beside a baseline: another run folder when given, and
always the figures measured on a fresh clone of 35e8877 (issue 14's table, point mass,
quick preset; its cloning time had another job on the cores, 142 s idle).

    python benchmarks/main_job.py RUN [BASELINE_RUN] [--lander point-mass]

The seconds come from RUN/<lander>/stages.json, written by each stage as it ends: the time
it took in the run that last ran it (a campaign that found its files already solved shows
the few seconds it needed to see so).
"""

import argparse
import json
import sys
from pathlib import Path

# Issue 14, fresh clone of 35e8877, point mass, quick preset [s]. A stage not listed
# there had no figure in the issue.
ISSUE_14_BASELINE = {"data": 81, "train.imitation": 475, "train.refinement": 161, "train.constrained": 294,
                     "simulate": 44}
ORDER = ("data", "data.terminal", "train.imitation", "train.refinement", "train.nnlf", "train.constrained",
         "train.local_decay", "certify", "simulate", "sos", "verify")


def stage_seconds(run: Path, lander: str) -> dict:
    path = run / lander / "stages.json"
    if not path.exists():
        print(f"error: {path} does not exist; give a run folder made by 'pinpoint run'", file=sys.stderr)
        raise SystemExit(2)
    stages = json.loads(path.read_text())
    return {k: float(v["seconds"]) for k, v in stages.items() if isinstance(v, dict) and "seconds" in v}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("baseline", type=Path, nargs="?")
    ap.add_argument("--lander", default="point-mass")
    args = ap.parse_args()
    now = stage_seconds(args.run, args.lander)
    base = stage_seconds(args.baseline, args.lander) if args.baseline else None
    names = [s for s in ORDER if s in now or (base and s in base)]
    names += sorted(set(now) - set(names))
    head = f"{'stage':<20} {'this run [s]':>13}"
    if base is not None:
        head += f" {'baseline run [s]':>17} {'ratio':>7}"
    head += f" {'issue 14 [s]':>13}"
    print(f"stage times, {args.lander}: {args.run}" + (f" against {args.baseline}" if base else ""))
    print(head)
    print("-" * len(head))
    for s in names:
        row = f"{s:<20} {now.get(s, float('nan')):>13.0f}"
        if base is not None:
            b = base.get(s, float("nan"))
            row += f" {b:>17.0f} {now.get(s, float('nan')) / b if b else float('nan'):>7.2f}"
        row += f" {ISSUE_14_BASELINE[s]:>13.0f}" if s in ISSUE_14_BASELINE else f" {'':>13}"
        print(row)
    total = sum(now.values())
    row = f"{'total':<20} {total:>13.0f}"
    if base is not None:
        row += f" {sum(base.values()):>17.0f} {total / sum(base.values()):>7.2f}"
    print(row + f" {'':>13}")


if __name__ == "__main__":
    main()
