"""Throughput of the closed-loop refinement's differentiable rollouts (controllers.refinement).

A trained policy (a run's policy file), B rollouts from the initial-condition box to
horizons drawn uniformly in [0.5, 4] s (the quick rigid-body expert's time to go spans
0-4 s), RK4 at the refinement's 0.04 s step. Rows, all in
the same run: the torch rollout with a backward pass (what one refinement step costs),
without gradients, in float64, and the same landings through Drake's Simulator one by one
(the Monte Carlo's path, error-controlled RK3), as the reference for what a step buys.

    python benchmarks/rollouts.py RUN/rigid-body/policy.pt [B]
"""

import os
import platform
import sys

import numpy as np
import torch

from certification.monte_carlo import ClosedLoopSimulator
from controllers.refinement import rollout
from controllers.policy import PolicyNetwork
from throughput import timeit as median_time  # benchmarks/throughput.py: median of reps after a warm-up


def main(policy_path: str, B: int = 256):
    policy = PolicyNetwork.load(policy_path)
    spec = policy.spec
    rng = np.random.default_rng(0)
    x0 = torch.as_tensor(spec.sample_initial_states(rng, B), dtype=torch.float32)
    horizon = torch.as_tensor(rng.uniform(0.5, 4.0, B), dtype=torch.float32)
    dt = 0.04

    def with_grad():
        x, fuel = rollout(policy, spec, x0, horizon, dt)
        (x.square().sum() + fuel.sum()).backward()

    def no_grad():
        with torch.no_grad():
            rollout(policy, spec, x0, horizon, dt)

    p64 = PolicyNetwork.load(policy_path).double()

    def grad64():
        x, fuel = rollout(p64, spec, x0.double(), horizon.double(), dt)
        (x.square().sum() + fuel.sum()).backward()

    sim = ClosedLoopSimulator(policy)
    n_drake = min(B, 32)

    def drake():
        for i in range(n_drake):
            sim.simulate(x0[i].double().numpy(), float(horizon[i]))

    rows = [("torch RK4 + backward, float32 (refinement)", median_time(with_grad), B),
            ("torch RK4, no gradients, float32", median_time(no_grad), B),
            ("torch RK4 + backward, float64", median_time(grad64), B),
            (f"Drake Simulator, one landing at a time ({n_drake})", median_time(drake, reps=1), n_drake)]
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads; {spec.name}, B = {B}, horizons U[0.5, 4] s, RK4 dt = {dt} s")
    print(f"{'what':<48} {'seconds':>9} {'rollouts/s':>11} {'vs refinement':>14}")
    base = rows[0][2] / rows[0][1]
    for name, t, n in rows:
        rate = n / t
        print(f"{name:<48} {t:>9.3f} {rate:>11.0f} {rate / base:>13.2f}x")


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit("usage: python benchmarks/rollouts.py RUN/<lander>/policy.pt [B]")
    main(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 256)
