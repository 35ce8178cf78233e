"""1,000 point-mass closed-loop landings: Drake Simulator with the C++ MultilayerPerceptron
policy (this project) versus a plain Python loop over the same Drake diagram without reuse,
and a batched torch RK4 rollout, measured in the same run.

    python benchmarks/monte_carlo.py RUN/point-mass/policy.pt [--landings 1000]
"""

import argparse
import time

import numpy as np

from certification.monte_carlo import ClosedLoopSimulator, torch_rollout
from controllers.policy import PolicyNetwork


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("policy")
    ap.add_argument("--landings", type=int, default=1000)
    ap.add_argument("--horizon", type=float, default=10.0)
    args = ap.parse_args()
    policy = PolicyNetwork.load(args.policy)
    x0s = policy.spec.sample_initial_states(np.random.default_rng(0), args.landings)
    t = time.perf_counter()
    sim = ClosedLoopSimulator(policy)
    finals = [sim.simulate(x0, args.horizon)[1][-1] for x0 in x0s]
    t_drake = time.perf_counter() - t
    n_fresh = min(50, args.landings)
    t = time.perf_counter()
    for x0 in x0s[:n_fresh]:
        ClosedLoopSimulator(policy).simulate(x0, args.horizon)
    t_fresh = (time.perf_counter() - t) * args.landings / n_fresh
    t = time.perf_counter()
    xt = torch_rollout(policy, x0s, args.horizon, dt=0.005)
    t_torch = time.perf_counter() - t
    gap = np.abs(np.array(finals) - xt).max()
    print(f"{args.landings} landings, horizon {args.horizon} s, one process")
    print(f"{'implementation':<58} {'seconds':>8} {'ratio':>7}")
    print(f"{'Drake Simulator, one reused diagram (this project)':<58} {t_drake:>8.2f} {1.0:>6.1f}x")
    print(f"{'Drake Simulator, new diagram per landing (plain loop)*':<58} {t_fresh:>8.2f} {t_fresh / t_drake:>6.1f}x")
    print(f"{'batched torch RK4 rollout, dt = 5 ms':<58} {t_torch:>8.2f} {t_torch / t_drake:>6.1f}x")
    print(f"* extrapolated from {n_fresh} landings; max |final state| difference Drake vs torch: {gap:.2e}")


if __name__ == "__main__":
    main()
