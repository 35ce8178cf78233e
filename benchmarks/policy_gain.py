"""How steep each run's policy is along its own landings: the gain of the saturated policy,
the spectral norm of d clip(pi(x)) / dx [N per state unit], at the states of closed-loop
rollouts from the initial-condition box, split at the landing tolerances' box (states
inside it: the terminal phase; outside: the approach), and the share of the states with a
thruster at a bound.

    python benchmarks/policy_gain.py NAME=RUN [NAME=RUN ...] [--lander point-mass]
                                     [--rollouts 40] [--horizon 8] [--seed 7]

A bound on V_dot or W_dot over a box is as loose as f varies over it, and f varies with
the policy's gain: a box whose enclosure is to close must be narrow against 1 / gain of
the states it holds. The rollouts are the torch twin of the closed loop (RK4 at 5 ms,
float64, the Drake controller's graph); every state is recorded at 10 ms. Writes
benchmarks/results/policy_gain.json (``--name``: another name there).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.record import named_runs, run_cli, save  # noqa: E402
from landers.errors import InputError  # noqa: E402


def gains(policy_file: Path, rollouts: int, horizon: float, seed: int, tolerances) -> dict:
    """Gain percentiles inside and outside the tolerances' box, and the saturated share."""
    import torch

    from certification.monte_carlo import torch_rollout
    from controllers.policy import PolicyNetwork, in_dtype

    policy = PolicyNetwork.load(policy_file)
    spec = policy.spec
    p64 = in_dtype(policy, torch.float64)
    x0 = spec.sample_initial_states(np.random.default_rng(seed), rollouts)
    _, states = torch_rollout(policy, x0, horizon, dt=0.005, record_every=2)
    X = torch.as_tensor(states.reshape(-1, spec.num_states))
    J = torch.func.vmap(torch.func.jacrev(lambda x: p64(x[None])[0]))(X).detach()  # [N, n_u, n_x]
    with torch.no_grad():
        u = p64(X)
    lo = torch.as_tensor(spec.control_lower, dtype=u.dtype)
    hi = torch.as_tensor(spec.control_upper, dtype=u.dtype)
    free = (u > lo) & (u < hi)  # where a thruster is at a bound, clip's slope is 0
    G = torch.linalg.matrix_norm(J * free[:, :, None].to(J.dtype), ord=2).numpy()
    glo, ghi = tolerances.inscribed_box(spec)
    x = X.numpy()
    inside = np.all((x >= glo) & (x <= ghi), 1)
    out = {"states": int(len(x)), "inside": int(inside.sum()), "saturated_share": float(1 - free.double().mean())}
    for name, mask in (("inside", inside), ("outside", ~inside)):
        q = np.percentile(G[mask], [50, 90, 99, 100]) if mask.any() else [float("nan")] * 4
        out[name + "_gain"] = [float(v) for v in q]
    return out


def main() -> int:
    import json

    from pinpoint.settings import settings_from_record

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", metavar="NAME=RUN", help="a run's name and its run folder")
    ap.add_argument("--lander", default="point-mass")
    ap.add_argument("--rollouts", type=int, default=40, help="rollouts from the initial-condition box")
    ap.add_argument("--horizon", type=float, default=8.0, help="their length [s]")
    ap.add_argument("--seed", type=int, default=7, help="their initial states' generator seed")
    ap.add_argument("--name", default="policy_gain", help="the result file's name in benchmarks/results/")
    args = ap.parse_args()
    runs = named_runs(args.runs, args.lander)
    if args.rollouts < 1 or not args.horizon > 0:
        raise InputError("arguments --rollouts must be >= 1 and --horizon > 0 [s]")
    rows = []
    for name, run in runs:
        s = settings_from_record(json.loads((run / "settings.json").read_text())).for_lander(args.lander)
        rep = json.loads((run / "report.json").read_text()).get(args.lander, {})
        g = gains(run / args.lander / "policy.pt", args.rollouts, args.horizon, args.seed, s.monte_carlo.tolerances())
        fuel = rep.get("monte_carlo", {}).get("fuel_gap_median_pct")
        out, ins = g["outside_gain"], g["inside_gain"]
        rows.append([name, float(s.terminal_law.box_multiple), fuel, out[0], out[1], out[2], ins[0], ins[3],
                     g["saturated_share"], g["states"] - g["inside"], g["inside"]])
    save(args.name, f"The policies' gains along their landings ({args.lander})", [
        "run", "terminal law ×", "fuel gap median [%]", "approach: gain median", "approach: p90", "approach: p99",
        "inside the tolerances: gain median", "inside: max", "states with a thruster at a bound",
        "approach states", "states inside"], rows,
        notes=[f"Gain: the spectral norm of d clip(pi(x))/dx [N per state unit: N/m, N/(m/s)] at the states of "
               f"{args.rollouts} rollouts from the initial-condition box (seed {args.seed}, {args.horizon:g} s, torch "
               "RK4 at 5 ms, a state every 10 ms); 'inside': in the landing tolerances' inscribed box, 'approach': "
               "outside it. Fuel gap: the run's own Monte Carlo (report.json). Sampled, not bounds."])
    return 0


if __name__ == "__main__":
    run_cli(main)
