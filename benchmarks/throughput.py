"""V_dot throughput (NNLF, batched torch, float32): samples per second with and without
gradients, and the share of this CPU's measured matmul rate (the arithmetic limit).

    python benchmarks/throughput.py
"""

import os
import platform
import statistics
import time

import numpy as np
import torch

from certification.lyapunov import NeuralLyapunov, default_input_scale
from certification.nnlf_training import normalised_vdot
from controllers.policy import PolicyNetwork
from landers.spec import get_spec


def timeit(fn, reps=5):
    fn()
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def main():
    spec = get_spec("point-mass")
    V = NeuralLyapunov(input_scale=default_input_scale(spec))
    policy = PolicyNetwork("point-mass")
    B = 10000
    x = torch.as_tensor(spec.sample_xmc(np.random.default_rng(0), B), dtype=torch.float32)
    # FLOPs per sample: forward + tangent through NNLF (2 * 2 * sum n_in n_out) + policy forward.
    w = V.widths
    nnlf_mm = sum(a * b for a, b in zip(w, w[1:]))
    pol_mm = 6 * 100 + 100 * 100 + 100 * 3
    flops_fwd = 2 * (2 * nnlf_mm + pol_mm)
    flops_grad = 3 * flops_fwd  # backward ~ 2x forward
    def no_grad():
        with torch.no_grad():
            normalised_vdot(V, spec, x, policy.clipped(x))

    def with_grad():
        r, _ = normalised_vdot(V, spec, x, policy.clipped(x))
        r.relu().mean().backward()

    a = torch.randn(2048, 2048)
    t_mm = timeit(lambda: a @ a)
    peak = 2 * 2048 ** 3 / t_mm
    t0, t1 = timeit(no_grad), timeit(with_grad)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads; batch {B}, NNLF {w}, float32")
    print(f"{'what':<40} {'samples/s':>12} {'GFLOP/s':>9} {'share of matmul':>16}")
    print(f"{'2048^2 matmul (reference limit)':<40} {'':>12} {peak / 1e9:>9.1f} {'100 %':>16}")
    for name, t, fl in (("V_dot under pi, no gradients", t0, flops_fwd), ("V_dot under pi + backward (training)", t1, flops_grad)):
        print(f"{name:<40} {B / t:>12.0f} {B * fl / t / 1e9:>9.1f} {100 * B * fl / t / peak:>15.0f} %")


if __name__ == "__main__":
    main()
