"""The training stages' inner steps, each beside the implementation it replaced, in one run.

On a run folder's networks (the policy the co-training starts from, policy_refined.pt, or
policy_pretrained.pt where the lander skips the refinement, and nnlf_step2.pt of RUN/<lander>):
- a co-training rollout batch (128 starts, horizons uniform up to the quick datasets'
  longest time to go, the preset's RK4 step), forward and backward on one torch thread:
  every rollout stepped to the longest horizon with the policy's own forward and the
  column-wise dynamics (before), and the rollouts leaving the batch at their horizons
  with the folded policy and the affine twin where the lander has one (now); for the
  point mass also the shrinking rollouts with the column-wise dynamics, the twin's share;
- the co-training's validation, V_dot on 20,000 X_MC states without gradients: one batch
  (before) and chunks of EVALUATION_CHUNK (now);
- a cloning step (1,000 pairs, Adam): Adam's per-tensor loop (before) and fused (now).
Each row is the median of repeated timings, the two variants alternating.

    python benchmarks/training_steps.py RUN [--lander point-mass]
"""

import argparse
import os
import platform
import statistics
import sys
from pathlib import Path

import numpy as np
import torch

import controllers.refinement as refinement
from certification.lyapunov import NeuralLyapunov
from certification.nnlf_training import EVALUATION_CHUNK, evaluated_vdot, normalised_vdot
from controllers.policy import PolicyNetwork
from controllers.training_loop import torch_threads
from landers.torch_twin import affine_form, columnwise_dynamics, torch_dynamics
from pinpoint.settings import preset
from throughput import timeit as median_time  # benchmarks/throughput.py: median of reps after a warm-up


def _median_ms(fn, reps: int) -> float:
    return 1000 * median_time(fn, reps)


def _alternate(before, after, reps: int, rounds: int = 3) -> tuple:
    """Medians over ``rounds`` alternations, so that a drift of the machine hits both."""
    b, a = [], []
    for _ in range(rounds):
        b.append(_median_ms(before, reps))
        a.append(_median_ms(after, reps))
    return statistics.median(b), statistics.median(a)


class _ColumnWise:
    """Inside the block, the rollouts use the column-wise dynamics (the twin as it was)."""

    def __enter__(self):
        refinement.torch_dynamics = columnwise_dynamics

    def __exit__(self, *exc):
        refinement.torch_dynamics = torch_dynamics


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--lander", default="point-mass")
    ap.add_argument("--reps", type=int, default=5)
    args = ap.parse_args()
    d = args.run / args.lander
    start = "policy_refined.pt" if (d / "policy_refined.pt").exists() else "policy_pretrained.pt"
    for f in (start, "nnlf_step2.pt"):
        if not (d / f).exists():
            print(f"error: {d / f} does not exist; give a run folder made by 'pinpoint run'", file=sys.stderr)
            raise SystemExit(2)
    print(f"policy: {d / start} (the co-training's start)")
    policy = PolicyNetwork.load(d / start)
    V = NeuralLyapunov.load(d / "nnlf_step2.pt")
    spec = policy.spec
    s = preset("quick").for_lander(spec.name)
    rng = np.random.default_rng(0)
    rows = []

    x0 = torch.as_tensor(spec.sample_initial_states(rng, s.constrained.rollout_batch_size), dtype=torch.float32)
    longest = 3.3 if spec.name == "rigid-body" else 2.9  # the quick datasets' longest t_f [s]
    horizon = torch.as_tensor(rng.uniform(0.0, longest, len(x0)), dtype=torch.float32)
    dt = s.refinement.time_step

    def step(fn):
        def run():
            x, fuel = fn(policy, spec, x0, horizon, dt)
            (x.square().sum() + fuel.sum()).backward()
        return run

    def before():
        with _ColumnWise():
            step(refinement.rollout_fixed_batch)()

    def shrinking_columns():
        with _ColumnWise():
            step(refinement.rollout)()

    with torch_threads(1):
        b, a = _alternate(before, step(refinement.rollout), args.reps)
        rows.append((f"rollouts, {len(x0)} starts, fwd + bwd, 1 thread", "fixed batch, forward", b,
                     "shrinking, folded", a))
        if affine_form(spec) is not None:
            b, a = _alternate(shrinking_columns, step(refinement.rollout), args.reps)
            rows.append(("  of which the dynamics", "column-wise", b, "affine twin", a))

    xval = torch.as_tensor(spec.sample_xmc(np.random.default_rng(9), 20000), dtype=torch.float32)

    def one_batch():
        with torch.no_grad():
            normalised_vdot(V, spec, xval, policy.clipped(xval))

    b, a = _alternate(one_batch, lambda: evaluated_vdot(V, spec, policy, xval), args.reps)
    rows.append(("V_dot on 20,000 X_MC states, no gradients", "one batch", b, f"chunks of {EVALUATION_CHUNK}", a))

    X = torch.as_tensor(spec.sample_xmc(np.random.default_rng(3), 100000), dtype=torch.float32)
    U = policy(X).detach() + 0.1 * torch.randn(len(X), spec.num_controls)

    def cloning(fused: bool):
        p = PolicyNetwork(spec.name, policy.hidden, x_mean=policy.x_mean.numpy(), x_std=policy.x_std.numpy(),
                          u_mean=policy.u_mean.numpy(), u_std=policy.u_std.numpy())
        opt = torch.optim.Adam(p.parameters(), lr=3e-3, fused=fused)
        state = {"i": 0}

        def run():
            for _ in range(20):
                i = state["i"] = (state["i"] + 1) % 100
                loss = p.imitation_loss(X[1000 * i:1000 * (i + 1)], U[1000 * i:1000 * (i + 1)])
                opt.zero_grad()
                loss.backward()
                opt.step()
                float(loss.detach())
        return run

    b, a = _alternate(cloning(False), cloning(True), args.reps)
    rows.append(("cloning, 20 Adam steps of 1,000 pairs", "Adam", b, "Adam, fused", a))

    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads; {spec.name}, RK4 dt = {dt} s")
    head = f"{'step':<46} {'before':<22} {'[ms]':>8} {'now':<20} {'[ms]':>8} {'speed-up':>9}"
    print(head)
    print("-" * len(head))
    for what, before, tb, now, ta in rows:
        print(f"{what:<46} {before:<22} {tb:>8.1f} {now:<20} {ta:>8.1f} {tb / ta:>8.2f}x")


if __name__ == "__main__":
    main()
