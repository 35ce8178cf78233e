"""Stage times of a run folder, beside the estimate `pinpoint run` printed for it and,
when given, a baseline run folder.

    python benchmarks/main_job.py RUN [BASELINE_RUN] [--lander point-mass] [--workers 2] [--threads 2]

The seconds come from RUN/<lander>/stages.json, written by each stage as it ends: the time
it took in the run that last ran it (a campaign that found its files already solved shows
the few seconds it needed to see so). The estimate column is what `pinpoint run` prints
before it starts (pinpoint/estimate.py) for RUN's recorded settings, on --workers
campaign workers; its data row covers both campaigns. --wall adds the command's own wall
time, set-up included (as `time` measured it). Writes benchmarks/results/main_job_<lander>.json.
"""

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.record import save  # noqa: E402

ORDER = ("data", "data.terminal", "train.imitation", "train.refinement", "train.nnlf_expert", "train.nnlf",
         "train.constrained",
         "train.local_decay", "train.polish", "certify", "simulate", "sos", "verify")


def _run_json(path: Path) -> dict:
    """A run folder's JSON file, or exit 2 with one line naming it."""
    if not path.exists():
        print(f"error: {path} does not exist; give a run folder made by 'pinpoint run'", file=sys.stderr)
        raise SystemExit(2)
    return json.loads(path.read_text())


def _records(run: Path, lander: str) -> dict:
    stages = _run_json(run / lander / "stages.json")
    return {k: v for k, v in stages.items() if isinstance(v, dict) and "seconds" in v}


def stage_seconds(records: dict) -> dict:
    """{stage: seconds on the run's critical path} of a run's stage records: a stage that
    ran in a background process beside others (its record says "background") counts the
    seconds the run waited for it, not its own (background_seconds gives those)."""
    return {k: float(v["waited"] if v.get("background") else v["seconds"]) for k, v in records.items()}


def background_seconds(records: dict) -> dict:
    """{stage: its own seconds} for the stages that ran in a background process."""
    return {k: float(v["seconds"]) for k, v in records.items() if v.get("background")}


def estimated_seconds(run: Path, lander: str, workers: int, threads: int = 2) -> dict:
    """pinpoint/estimate.py's stage seconds for the settings RUN/settings.json records, on
    ``threads`` torch threads (1 for each lander of `--lander both`, then its recorded
    side-by-side schedule)."""
    from pinpoint.estimate import estimate_seconds
    from pinpoint.settings import settings_from_record

    meta = _run_json(run / "settings.json")
    s = settings_from_record(meta)
    schedule = ((meta.get("side_by_side") or {}).get("all_cores_from") or {}) if threads == 1 else {}
    return estimate_seconds(s.for_lander(lander), lander, workers, threads, schedule.get(lander))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("baseline", type=Path, nargs="?")
    ap.add_argument("--lander", default="point-mass")
    ap.add_argument("--workers", type=int, default=2, help="campaign workers the estimate assumes (default 2)")
    ap.add_argument("--threads", type=int, default=2,
                    help="torch threads the estimate assumes: 2, or 1 for a lander of --lander both (default 2)")
    ap.add_argument("--wall", type=float, help="the command's measured wall time with its set-up [s], for the table")
    ap.add_argument("--note", action="append", default=[], help="a line for the table's notes (repeatable)")
    ap.add_argument("--name", help="the result file's name (default: main_job_<lander>)")
    ap.add_argument("--result", type=Path, help="write the result file here instead of benchmarks/results/")
    args = ap.parse_args()
    if args.workers < 1 or args.threads < 1:
        print("error: --workers and --threads must be >= 1", file=sys.stderr)
        raise SystemExit(2)
    records = _records(args.run, args.lander)
    now = stage_seconds(records)
    est = estimated_seconds(args.run, args.lander, args.workers, args.threads)
    base = stage_seconds(_records(args.baseline, args.lander)) if args.baseline else None
    names = [s for s in ORDER if s in now or (base and s in base)]
    names += sorted(set(now) - set(names))
    cols = ["stage", "this run [s]"] + (["baseline run [s]", "ratio"] if base is not None else [])
    cols += ["estimate [s]"]
    rows = []
    for s in names:
        row = [s, now.get(s)]
        if base is not None:
            b = base.get(s)
            row += [b, now[s] / b if b and s in now else None]
        row += [est.get(s, "(in data)" if s == "data.terminal" else None)]
        rows.append(row)
    total = sum(now.values())
    row = ["total", total]
    if base is not None:
        row += [sum(base.values()), total / sum(base.values())]
    rows.append(row + [sum(est.values())])
    if args.wall is not None:
        rows.append(["the command, set-up included (--wall)", args.wall] + [None] * (len(cols) - 2))
    notes = [f"{s}: {own:.0f} s of its own in a background process; its row counts the wait for it"
             for s, own in background_seconds(records).items()] + list(args.note)
    print(f"stage times, {args.lander}: {args.run}" + (f" against {args.baseline}" if base else ""))
    made = _run_json(args.run / "settings.json")
    save(args.name or f"main_job_{args.lander.replace('-', '_')}", f"Stage times of {args.run.name}, {args.lander}",
         cols, rows, notes=notes, extra={"commit": made.get("commit", "unknown (the run did not record it)"),
                                         "command": " ".join(made.get("command", [])) or "unknown"},
         out=args.result)


if __name__ == "__main__":
    main()
