"""Training variants of one lander side by side: for each run folder, the data size and the
policy stages' settings that differ between variants, its own report's sampled targets
(X_MC, the closed-loop V_dot states, landed, the fuel gap of its Monte Carlo), and the fuel
gap of its final and its cloned policies on one common set of initial states, so that the
variants are compared on the same landings.

    python benchmarks/training_variants.py NAME=RUN [NAME=RUN ...] [--lander point-mass]
                                           [--landings 240] [--seed 3024] [--cache DIR]

The common states are ``--landings`` uniform draws of the initial-condition box by their
own generator (``--seed``, not a seed any campaign or Monte Carlo of the quick preset
uses), so no variant trained on them. The expert is solved from each once (its fuel cached
in ``--cache``), and every policy lands from them in Drake's Simulator, as the study's
Monte Carlo does. Writes benchmarks/results/training_variants.json (``--name``: another
name there).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.record import named_runs, run_cli, save  # noqa: E402
from landers.errors import InputError  # noqa: E402


def _gaps(policy: Path, mc, expert, cache: Path) -> tuple[np.ndarray, int]:
    """Fuel gaps [%] of the landings from mc's states (NaN where none) and the landed count.

    Kept in ``cache``/policy_landings.json under the policy file's SHA-256, the Monte
    Carlo's and the expert's settings and the checkout's commit, so that a policy several
    variants share (their clone) lands once."""
    import hashlib

    from benchmarks.record import commit

    key = " ".join([hashlib.sha256(policy.read_bytes()).hexdigest(), commit(),
                    json.dumps([dataclasses.asdict(mc), dataclasses.asdict(expert)], sort_keys=True, default=str)])
    store = cache / "policy_landings.json"
    known = json.loads(store.read_text()) if store.exists() else {}
    if key in known:
        gaps, landed = known[key]
        return np.array([np.nan if g is None else g for g in gaps], float), int(landed)
    gaps, landed = _land(policy, mc, expert, cache)
    known[key] = [[None if not np.isfinite(g) else float(g) for g in gaps], landed]
    store.write_text(json.dumps(known))
    return gaps, landed


def _land(policy: Path, mc, expert, cache: Path) -> tuple[np.ndarray, int]:
    from certification.monte_carlo import run_monte_carlo

    r = run_monte_carlo(policy, policy.parent / "nnlf.pt", mc, workers=2, expert_settings=expert,
                        cache_dir=cache, progress=False)
    g = np.array([row["fuel_gap_pct"] for row in r.rows])
    return g, int(r.summary["landed"])


def main() -> int:
    from pinpoint.settings import settings_from_record

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", metavar="NAME=RUN", help="a variant's name and its run folder")
    ap.add_argument("--lander", default="point-mass")
    ap.add_argument("--landings", type=int, default=240, help="common initial states")
    ap.add_argument("--seed", type=int, default=3024, help="their generator's seed")
    ap.add_argument("--cache", default="runs/training_variants", help="folder of the expert fuel cache")
    ap.add_argument("--name", default="training_variants", help="the result file's name in benchmarks/results/")
    args = ap.parse_args()
    variants = named_runs(args.runs, args.lander)
    if args.landings < 20:
        raise InputError(f"argument --landings must be >= 20 (a median and a 95th percentile), got {args.landings}")
    first = settings_from_record(json.loads((variants[0][1] / "settings.json").read_text())).for_lander(args.lander)
    expert = first.data.expert
    n = args.landings
    mc = dataclasses.replace(first.monte_carlo, landings=n, expert_fuel_landings=n, seed=args.seed)
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    rows = []
    for name, run in variants:
        s = settings_from_record(json.loads((run / "settings.json").read_text())).for_lander(args.lander)
        if s.data.expert != expert:
            raise InputError(f"argument {name}={run}: its expert settings differ from the first variant's, so one "
                             "expert fuel cannot judge both")
        rep = json.loads((run / "report.json").read_text())[args.lander]
        cl, xmc, own = rep["certificates"]["nnlf_closed_loop"], rep["certificates"]["nnlf_mc_test"], rep["monte_carlo"]
        d = run / args.lander
        final, landed = _gaps(d / "policy.pt", mc, expert, cache)
        clone, _ = _gaps(d / "policy_pretrained.pt", mc, expert, cache)
        final, clone = final[np.isfinite(final)], clone[np.isfinite(clone)]
        rows.append([name, s.data.trajectories_for(args.lander), s.imitation.max_epochs, s.refinement.steps,
                     s.constrained.rollout_weight, s.constrained.max_episodes, s.polish.steps, xmc["fraction"],
                     cl["state_fraction"],
                     cl["states"] - cl["states_satisfied"], own["landed_fraction"], own["fuel_gap_median_pct"],
                     own["fuel_gap_p95_pct"], f"{landed}/{n}", float(np.median(final)), float(np.percentile(final, 95)),
                     float(np.median(clone)), float(np.percentile(clone, 95))])
        print(rows[-1], flush=True)
    save(args.name, f"Training variants of the {args.lander}", [
        "variant", "box trajectories", "cloning epochs", "refinement steps", "co-training rollout weight",
        "co-training episodes", "polish steps", "X_MC P(V̇≤0)", "closed-loop states V̇≤0", "states V̇>0", "landed (own MC)", "fuel gap median % (own MC)",
        "fuel gap p95 % (own MC)", "common states landed", "final policy: fuel gap median % (common)",
        "final policy: p95 % (common)", "clone: fuel gap median % (common)", "clone: p95 % (common)"], rows,
        notes=[f"Common states: {n} uniform draws of the initial-condition box (seed {args.seed}, which no run "
               "trained on), each landed in Drake's Simulator by every variant's policy (the final policy.pt and the "
               "clone policy_pretrained.pt); the fuel gap is against the expert solved from each. 'Own MC': each "
               "run's report (its Monte Carlo's fuel landings, from its own test split, and its landings for landed "
               "and the closed-loop states). All shares are sampled estimates."])
    return 0


if __name__ == "__main__":
    run_cli(main)
