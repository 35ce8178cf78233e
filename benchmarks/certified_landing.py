"""Certified landings against the budget: for each budget, the proved funnel of every
Lyapunov candidate (its level and the multiple of the landing tolerances' box proved
inside it) and the reach certificate (its proved share of the initial-condition box and
its landing-time bound), for the trained policy of each run folder given, beside the
run's terminal law (docs/training.md; its quadratic is the quadratic_lqr candidate) and
the fuel gap its Monte Carlo measured, so that a funnel and what it costs in fuel are read
in one row.

    python benchmarks/certified_landing.py RUN [RUN ...] [--lander point-mass]
                                            [--minutes 5 15 60] [--scheduler tcp://HOST:PORT]

Each budget is split in half: the Lyapunov candidates share one half (verify_lander,
counted in boxes at the quick preset's rate, verification.boxes_per_minute, so a loaded
machine proves the same levels, later), the reach certificate gets the other as a count
of boxes, converted from the rate of a timed pilot search on this machine
(``--skip-reach``: not run, its half unspent, the candidates' half the same). Each budget
starts from scratch (no checkpoint carried over); its wall time is reported beside it.
The verifier and the reach certificate otherwise take the run's own settings for the
lander (settings.json, with the preset's per-lander values, e.g. the rigid body's first
shell).
The SOS program's quadratic (candidate quadratic_sdp) comes from the run's sos.json, as
in the verify stage; every candidate is verified (``--candidates``: fewer), the SOS
quartic (sos_quartic, whose program runs inside the budget's wall time, by
``--quartic-solver`` when given) included. Each quadratic candidate also gets its Jacobian funnel
(certification/verification/jacobian.py) with JACOBIAN_BOXES_PER_MINUTE boxes per
budget minute of the candidates' half. The sound quadratic candidate whose proved set holds
the largest multiple of the tolerances' box is cross-checked in Drake's Simulator:
DRAKE_CHECK_STATES landings from its set's boundary (certification.monte_carlo.
funnel_landings), their slowest time to land beside the set's landing-time bound. The
reach certificate aims at the largest sound quadratic funnel that holds the tolerances'
box (reach.funnel_target), else at that box. Writes benchmarks/results/certified_landing.json (``--name``: another name there).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.record import run_cli, save  # noqa: E402
from certification.lyapunov import NeuralLyapunov  # noqa: E402
from certification.verification import CANDIDATES, VerificationSettings, verify_lander  # noqa: E402
from controllers.terminal_law import terminal_law  # noqa: E402
from pinpoint.settings import settings_from_record  # noqa: E402
from certification.verification.graph import CandidateGraph, ClosedLoopBounds  # noqa: E402
from certification.verification.reach import (ReachSettings, certify_reach, funnel_target, prove_reach, target_box,  # noqa: E402
                                              train_time_to_go, time_to_target)
from controllers.policy import PolicyNetwork  # noqa: E402
from landers.errors import InputError  # noqa: E402
from landers.spec import LandingTolerances  # noqa: E402
from pinpoint.settings import preset  # noqa: E402


BOXES_PER_MINUTE = preset("quick").verification.boxes_per_minute
"""The verifier's boxes per budget minute: the quick preset's."""
JACOBIAN_BOXES_PER_MINUTE = 4000
"""The Jacobian funnel's boxes per budget minute, per quadratic candidate (its own count,
beside the branch and bound's)."""


def pilot_rate(policy, settings: ReachSettings, tolerances) -> float:
    """Boxes per second of the reach search on this machine (a W trained briefly)."""
    spec = policy.spec
    G = target_box(spec, tolerances)
    domain = (spec.domain_lower, spec.domain_upper)
    X0 = np.random.default_rng(0).uniform(*domain, (64, spec.num_states))
    X, y = time_to_target(policy, X0, G, settings.horizon, settings.step)
    W, _ = train_time_to_go(policy, dataclasses.replace(settings, epochs=20), X, y, G, domain)  # G: a box target
    bounds = ClosedLoopBounds(CandidateGraph(W), policy, spec, torch.eye(spec.num_states, dtype=torch.float64))
    bounds.start_pool(settings.processes or torch.get_num_threads())
    try:
        t = time.perf_counter()
        r = prove_reach(bounds, domain, G, settings.epsilon, 4000, settings.batch_boxes, settings.bound_chunk, False)
        return r["boxes"] / (time.perf_counter() - t)
    finally:
        bounds.close_pool()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", metavar="RUN", help="run folders with policy.pt and nnlf.pt")
    ap.add_argument("--lander", default="point-mass", help="point-mass, rigid-body or both (each run folder then "
                                                          "holds both landers)")
    ap.add_argument("--minutes", type=float, nargs="+", default=[5.0, 15.0, 60.0], help="budgets [min]")
    ap.add_argument("--scheduler", help="a Dask scheduler's address for the boxes (default: local processes)")
    ap.add_argument("--candidates", nargs="+", default=list(CANDIDATES), choices=list(CANDIDATES),
                    help="the Lyapunov candidates verified (default: all)")
    ap.add_argument("--quartic-solver", choices=["clarabel", "csdp"],
                    help="the SOS quartic's solver (default: the run's own verification.quartic_solver; "
                         "benchmarks/sos_quartic.py times both)")
    ap.add_argument("--rate-fraction", type=float, default=None,
                    help="verification.rate_fraction, the decay rate asked as a share of each candidate's local "
                         "rate (default: the run's own setting)")
    ap.add_argument("--skip-reach", action="store_true",
                    help="no reach certificate (its half of each budget is not spent; the candidates keep theirs)")
    ap.add_argument("--name", default="certified_landing",
                    help="the result file's name in benchmarks/results/ (default: certified_landing)")
    args = ap.parse_args()
    if args.rate_fraction is not None and not 0 <= args.rate_fraction < 1:
        raise InputError("argument --rate-fraction must lie in [0, 1)")
    landers = ["point-mass", "rigid-body"] if args.lander == "both" else [args.lander]
    for lander in landers:
        for run in args.runs:
            if not all((Path(run) / lander / f).exists() for f in ("policy.pt", "nnlf.pt")):
                raise InputError(f"argument {run!r}: give a run folder with {lander}/policy.pt and {lander}/nnlf.pt "
                                 "(--lander picks the landers)")
    rows, notes = [], []
    for lander in landers:
        for run in args.runs:
            rows += _run_rows(Path(run), lander, args, notes)
            _save(args, rows, notes)  # after each run folder, so that a stop keeps the rows done
    return 0


def _save(args, rows: list, notes: list) -> None:
    columns = ["run", "terminal law ×", "fuel gap median [%]", "lander", "budget [min]", "candidate", "sound",
               "level c", "decay rate λ [1/s]", "tolerance box ×k proved inside", "boxes",
               "Jacobian funnel: tolerance box ×k proved inside",
               "Jacobian funnel: time into the tolerances ≤ [s]", "landing-time bound from {V ≤ c} [s]",
               "Drake check: funnel", "Drake check: its landing-time bound [s]",
               "Drake: landed from its boundary", "Drake: slowest landing [s]", "Drake: max V / c",
               "reach target", "reach level w", "reach proved share (volume)",
               "reach sampled share", "reach time bound [s]", "reach boxes per round", "wall [s]"]
    common = (f"The candidates' budget counts {BOXES_PER_MINUTE:,} boxes per minute; wall: the budget's whole wall "
              "time (verifier and reach). Fuel gap: the run's own Monte Carlo (report.json), against the expert from "
              "the same initial states.")
    save(args.name, "Certified landings against the budget", columns, rows,
         notes=notes + ["The reach columns repeat per candidate: one reach certificate per budget. " + common])
    save(args.name + "_summary", "Certified landings against the budget, per lander and budget",
         ["run", "terminal law ×", "fuel gap median [%]", "lander", "budget [min]", "sound candidates",
          "largest tolerance box ×k proved (candidate)", "NNLF ×k", "SOS quadratic ×k", "SOS quartic ×k",
          "largest quadratic funnel's landing-time bound [s]", "Drake: landed from its boundary, slowest [s] (funnel)",
          "reach target", "reach proved share (volume)", "reach sampled share", "reach time bound [s]"],
         summary_rows(columns, rows),
         notes=[f"The rows of benchmarks/results/{args.name}.json, one per run, lander and budget: ×k is the "
                "largest multiple of the landing tolerances' inscribed box proved inside a candidate's funnel "
                "{V <= c} (0: none; a candidate not proved counts 0), by branch and bound or its Jacobian funnel; "
                "SOS quadratic: quadratic_sdp, SOS quartic: sos_quartic. " + common])


def summary_rows(columns: list, rows: list) -> list:
    """One row per (run, lander, budget) of the full table's rows."""
    col = {c: i for i, c in enumerate(columns)}
    groups: dict = {}
    for r in rows:
        groups.setdefault((r[col["run"]], r[col["lander"]], r[col["budget [min]"]]), []).append(r)
    out = []
    for (run, lander, minutes), rs in groups.items():
        def k(r):
            j = r[col["Jacobian funnel: tolerance box ×k proved inside"]] or 0.0
            return max(r[col["tolerance box ×k proved inside"]] if r[col["sound"]] else 0.0, j)
        by = {r[col["candidate"]]: r for r in rs}
        best = max(rs, key=k)
        first = rs[0]
        checked = [r for r in rs if r[col["Drake check: funnel"]] is not None]
        drake = (f"{checked[0][col['Drake: landed from its boundary']]}, "
                 f"{_num(checked[0][col['Drake: slowest landing [s]']])} ({checked[0][col['Drake check: funnel']]})"
                 if checked else None)
        out.append([run, first[col["terminal law ×"]], first[col["fuel gap median [%]"]], lander, minutes,
                    sum(bool(r[col["sound"]]) for r in rs),
                    f"{k(best):.3g} ({best[col['candidate']]})" if k(best) > 0 else "0",
                    *(k(by[c]) if c in by else None for c in ("nnlf", "quadratic_sdp", "sos_quartic")),
                    checked[0][col["Drake check: its landing-time bound [s]"]] if checked else None, drake,
                    first[col["reach target"]], first[col["reach proved share (volume)"]], first[col["reach sampled share"]],
                    first[col["reach time bound [s]"]]])
    return out


SKIPPED_REACH = {"target": {"name": None}, "level": None, "proved_volume_fraction": None, "sampled_fraction": None,
                 "time_bound": None}
"""The reach columns of a row with --skip-reach."""

DRAKE_CHECK_STATES = 50
"""Landings in Drake's Simulator from the boundary of the largest proved quadratic funnel
per budget (certification.monte_carlo.funnel_landings)."""


def drake_check(policy, ver: dict, tol) -> dict | None:
    """funnel_landings for the sound quadratic funnel with a landing-time bound (a
    candidate's proved set or its Jacobian funnel, reach.funnel_target) that holds the
    largest multiple of the tolerances' box (None when there is none), each landing run
    for 1.05 x that bound (10 s at least, 120 s at most)."""
    from certification.monte_carlo import funnel_landings

    f = funnel_target(target_box(policy.spec, tol), ver, containing=False)
    if not f.is_funnel:
        return None
    horizon = min(max(1.05 * f.funnel_time, 10.0), 120.0)
    out = funnel_landings(policy, f.P, f.level, tol, DRAKE_CHECK_STATES, horizon, seed=11)
    return {**out, "candidate": f.name.rsplit(" ", 1)[-1], "funnel": f.name, "landing_time_bound": f.funnel_time}


def _num(x) -> str:
    return "—" if x is None else f"{x:.3g}"


def _run_rows(run: Path, lander: str, args, notes: list) -> list:
    d = run / lander
    policy = PolicyNetwork.load(d / "policy.pt")
    V = NeuralLyapunov.load(d / "nnlf.pt")
    sos = json.loads((d / "sos.json").read_text()) if (d / "sos.json").exists() else {}
    sdp_P = (sos.get("best_quadratic") or {}).get("best_P")  # the SOS stage's quadratic, as verify uses it
    spec = policy.spec
    tol = LandingTolerances()
    # The terminal law the run's policy was trained to follow (its quadratic_lqr candidate).
    settings_file = run / "settings.json"
    study = settings_from_record(json.loads(settings_file.read_text())) if settings_file.exists() else None
    law_settings = study.for_lander(spec.name).terminal_law if study is not None else None
    law = terminal_law(spec, tol, law_settings) if law_settings is not None else None
    report = json.loads((run / "report.json").read_text()) if (run / "report.json").exists() else {}
    fuel = ((report.get(spec.name) or {}).get("monte_carlo") or {}).get("fuel_gap_median_pct")
    # The run's own settings for the lander (the preset's per-lander verification and reach
    # settings included), with only the budget replaced below.
    own = study.for_lander(spec.name) if study is not None else None
    reach = own.reach if own is not None else ReachSettings()
    if args.skip_reach:
        rate = 0.0
        notes.append(f"Run folder {run} ({lander}); no reach certificate (--skip-reach).")
    else:
        rate = pilot_rate(policy, reach, tol)
        print(f"{run}: reach search {rate:.0f} boxes/s on this machine")
        notes.append(f"Run folder {run} ({lander}); reach search rate {rate:.0f} boxes/s (pilot).")
    rows = []
    for minutes in args.minutes:
        with tempfile.TemporaryDirectory() as tmp:
            wall = time.perf_counter()
            vs = dataclasses.replace(own.verification if own is not None else VerificationSettings(),
                                     budget_minutes=minutes / 2, boxes_per_minute=BOXES_PER_MINUTE,
                                     candidates=tuple(args.candidates),
                                     jacobian_boxes=int(JACOBIAN_BOXES_PER_MINUTE * minutes / 2))
            if args.quartic_solver is not None:
                vs = dataclasses.replace(vs, quartic_solver=args.quartic_solver)
            if args.rate_fraction is not None:
                vs = dataclasses.replace(vs, rate_fraction=args.rate_fraction)
            ver = verify_lander(policy, V, vs, tol, spec.domain_lower, spec.domain_upper, sdp_P,
                                checkpoint_dir=Path(tmp), progress=False, scheduler=args.scheduler,
                                terminal_S=None if law is None else law.S)
            boxes = int(rate * 60 * minutes / 2 / reach.rounds)
            rec = SKIPPED_REACH if args.skip_reach else certify_reach(policy, dataclasses.replace(reach, max_boxes=max(boxes, 100)), tol, progress=False,
                                scheduler=args.scheduler, target=funnel_target(target_box(spec, tol), ver))
            check = drake_check(policy, ver, tol)
            wall = time.perf_counter() - wall
        if check is not None:
            notes.append(f"{run.name}, {lander}, {minutes:g} min: Drake check of {check['funnel']} (bound {check['landing_time_bound']:.3g} s): "
                         f"{check['landed']}/{check['states']} landed from its boundary within {check['horizon']:.3g} s, "
                         f"slowest {_num(check['slowest_time_to_land'])} s, max V/c {check['max_v_over_level']:.4g}.")
        for name, v in ver.items():
            c = check if check is not None and check["candidate"] == name else {}
            rows.append([run.name, law_settings.box_multiple if law is not None else 0.0, fuel, lander, minutes,
                         name, v["sound"], v["level"], v.get("decay_rate"), v.get("tolerance_box_multiple", 0.0),
                         v.get("boxes", 0),
                         (v.get("jacobian") or {}).get("tolerance_box_multiple"),
                         (v.get("jacobian") or {}).get("time_to_tolerances"), v.get("landing_time_bound"),
                         c.get("funnel"), c.get("landing_time_bound"),
                         f"{c['landed']}/{c['states']}" if c else None, c.get("slowest_time_to_land"),
                         c.get("max_v_over_level"), rec["target"]["name"], rec["level"],
                         rec["proved_volume_fraction"], rec["sampled_fraction"], rec["time_bound"],
                         None if args.skip_reach else boxes, round(wall)])
    return rows


if __name__ == "__main__":
    run_cli(main)
