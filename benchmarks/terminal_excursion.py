"""What a funnel around the landing tolerances must hold: the closed loop's excursions from
states of the tolerances' inscribed box, per state axis, and how far the Lyapunov-equation
quadratic's V_dot < 0 reaches on samples.

    python benchmarks/terminal_excursion.py NAME=RUN [NAME=RUN ...] [--lander point-mass]
                                            [--draws 2000] [--multiple 1] [--horizon 8] [--seed 11]

A set that is invariant and holds a state holds that state's whole trajectory. So a proved
funnel {V <= c} that holds k x the tolerances' box h must span, on each axis i, at least the
largest |x_i(t)| / h_i reached from the states of that box: this benchmark draws
``--draws`` states uniformly in k x the box (half-widths h: the inscribed box of the
landing tolerances, with the tilt rate bounded as the verifier bounds it,
certification.verification.lander.tolerance_half_widths), lands them with the torch twin
of the closed loop (RK4 at 5 ms, float64, the saturated policy; every state recorded at
50 ms) and reports, per axis, the largest excursion as a multiple of h_i. The figures are
sampled: a lower bound on what such a funnel spans only for the draws taken.

Beside them: the share of the draws inside the box (and staying there) at the horizon,
the median and largest time after which each stays inside it, and the sampled cap of the
Lyapunov-equation quadratic (A^T P + P A = -I at hover, the verifier's
``quadratic_lyapunov``): the largest k' for which V_dot < 0 at every draw of 2 k x the box
that lies in the sublevel set holding k' x the box. The verifier cannot prove that
candidate beyond it. Writes benchmarks/results/terminal_excursion.json (``--name``:
another name there).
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


def excursions(policy, h: np.ndarray, draws: int, multiple: float, horizon: float, seed: int) -> dict:
    """Per-axis largest |x_i(t)| / h_i over rollouts from ``multiple`` x the box [-h, h],
    and when each rollout stays inside [-h, h] for good."""
    from certification.monte_carlo import torch_rollout

    n = policy.spec.num_states
    x0 = np.random.default_rng(seed).uniform(-1.0, 1.0, (draws, n)) * h * multiple
    _, states = torch_rollout(policy, x0, horizon, dt=0.005, record_every=10)  # [T, B, n], 50 ms apart
    r = np.abs(states) / h
    worst = r.max(axis=(0, 1))
    inside = np.all(r <= 1.0, axis=2)  # [T, B]
    # The first record after which a rollout never leaves the box (T: never inside for good).
    T = len(inside)
    outside_rev = ~inside[::-1]
    last_out = np.where(outside_rev.any(0), T - 1 - np.argmax(outside_rev, axis=0), -1)
    settled = last_out < T - 1
    times = (last_out[settled] + 1) * 0.05
    return {"worst": worst, "settled_share": float(settled.mean()),
            "settle_median": float(np.median(times)) if settled.any() else None,
            "settle_max": float(times.max()) if settled.any() else None}


def lyapunov_sampled_cap(policy, h: np.ndarray, multiple: float, seed: int, samples: int = 200_000):
    """The largest k' with V_dot < 0 at every draw of 2 x multiple x the box in the sublevel
    set of V = x^T P x that holds k' x the box (P: A^T P + P A = -I); None when A is not
    Hurwitz. A string: the figure, or a lower one when no draw has V_dot >= 0."""
    from certification.verification.candidates import _closed_loop_field64, lyapunov_equation_P

    P = lyapunov_equation_P(policy)
    if P is None:
        return None
    n = policy.spec.num_states
    X = np.random.default_rng(seed + 1).uniform(-1.0, 1.0, (samples, n)) * h * 2.0 * multiple
    F = _closed_loop_field64(policy, X)
    v = np.einsum("ki,ij,kj->k", X, P, X)
    vd = 2.0 * np.einsum("ki,ij,kj->k", X, P, F)
    corners = np.array(np.meshgrid(*[[-1.0, 1.0]] * n)).reshape(n, -1).T * h
    v_box = np.einsum("ki,ij,kj->k", corners, P, corners).max()  # V's largest value on [-h, h]
    if (vd >= 0).any():
        return f"{np.sqrt(v[vd >= 0].min() / v_box):.3g}"
    return f">= {np.sqrt(v.max() / v_box):.3g} (no draw with V_dot >= 0)"


def main() -> int:
    import json

    from certification.verification.lander import tolerance_half_widths
    from controllers.policy import PolicyNetwork
    from pinpoint.settings import settings_from_record

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", metavar="NAME=RUN", help="a run's name and its run folder")
    ap.add_argument("--lander", default="point-mass", help="point-mass, rigid-body or both")
    ap.add_argument("--draws", type=int, default=2000, help="initial states drawn in the box")
    ap.add_argument("--multiple", type=float, default=1.0, help="their box, as a multiple of the tolerances' box")
    ap.add_argument("--horizon", type=float, default=8.0, help="the rollouts' length [s]")
    ap.add_argument("--seed", type=int, default=11, help="the draws' generator seed")
    ap.add_argument("--name", default="terminal_excursion", help="the result file's name in benchmarks/results/")
    args = ap.parse_args()
    if args.draws < 1 or not args.horizon > 0 or not args.multiple > 0:
        raise InputError("arguments --draws must be >= 1, --horizon > 0 [s] and --multiple > 0")
    landers = ["point-mass", "rigid-body"] if args.lander == "both" else [args.lander]
    rows = []
    for lander in landers:
        for name, run in named_runs(args.runs, lander):
            policy = PolicyNetwork.load(run / lander / "policy.pt")
            spec = policy.spec
            s = settings_from_record(json.loads((run / "settings.json").read_text())).for_lander(lander)
            h = tolerance_half_widths(spec, s.monte_carlo.tolerances())
            e = excursions(policy, h, args.draws, args.multiple, args.horizon, args.seed)
            cap = lyapunov_sampled_cap(policy, h, args.multiple, args.seed)
            axis = int(np.argmax(e["worst"]))
            rows.append([name, lander, float(s.terminal_law.box_multiple), args.multiple,
                         " ".join(f"{a} {w:.3g}" for a, w in zip(spec.state_names, e["worst"])),
                         f"{spec.state_names[axis]} {e['worst'][axis]:.3g}", e["settled_share"], e["settle_median"],
                         e["settle_max"], cap])
    save(args.name, "What a funnel around the landing tolerances must hold", [
        "run", "lander", "terminal law ×", "draws' box (× tolerances' box)",
        "largest excursion per axis (× h_i)", "largest (axis)", "inside the box for good at the horizon",
        "time to stay inside: median [s]", "max [s]", "Lyapunov-equation quadratic: sampled cap (× box)"], rows,
        notes=[f"{args.draws} uniform draws (seed {args.seed}) of the draws' box, landed by the torch twin of the "
               f"closed loop for {args.horizon:g} s (RK4 at 5 ms, a state every 50 ms). h: the landing tolerances' "
               "inscribed box (the tilt rate bounded by the tilt tolerance's number in rad/s, as the verifier does). "
               "An invariant set holding the draws holds their trajectories, so a funnel holding the box spans at "
               "least the excursions on each axis. Sampled cap: the largest multiple of the box whose sublevel set "
               "of the Lyapunov-equation quadratic has V_dot < 0 at every one of 200,000 draws of twice the draws' "
               "box there. Sampled figures, not bounds."])
    return 0


if __name__ == "__main__":
    run_cli(main)
