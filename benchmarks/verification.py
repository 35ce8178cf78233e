"""Throughput and tightness of the verifier's bounds (certification.verification) on the
point-mass NNLF graph: the enclosures (affine forms, quadratic outputs) against plain
interval arithmetic over the same boxes, and boxes per second inside the branch and
bound, all measured in one run.

    python benchmarks/verification.py [RUN]     (default RUN: runs/quick; needs
                                                 RUN/point-mass/policy.pt and nnlf.pt)

The search keeps freed memory in its heap (controllers.training_loop.retain_freed_memory);
one more search, in a child process, runs with glibc's default malloc to compare.

Without a run folder, an untrained policy and NNLF of the paper's sizes stand in.
"""

import os
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from certification.verification import search as verification_search
from certification.lyapunov import NeuralLyapunov, default_input_scale
from certification.verification import (CandidateGraph, CandidateProblem, ClosedLoopBounds, VerificationSettings,
                                        verify_candidate)
from certification.verification.search import _branching_map
from controllers.policy import PolicyNetwork
from landers import LandingTolerances, get_spec
from throughput import timeit  # benchmarks/throughput.py: median of reps after a warm-up


MALLOC_DEFAULT = "--malloc-default"
"""The child's flag: only the one-process search, without retain_freed_memory."""


def main():
    args = [a for a in sys.argv[1:] if a != MALLOC_DEFAULT]
    run = Path(args[0] if args else "runs/quick") / "point-mass"
    spec = get_spec("point-mass")
    if (run / "policy.pt").exists() and (run / "nnlf.pt").exists():
        policy, V, source = PolicyNetwork.load(run / "policy.pt"), NeuralLyapunov.load(run / "nnlf.pt"), str(run)
    else:
        torch.manual_seed(0)
        policy = PolicyNetwork("point-mass", u_mean=spec.hover_thrust, u_std=np.full(3, 4.0))
        V, source = NeuralLyapunov(input_scale=default_input_scale(spec)), "untrained stand-ins"
    problem = CandidateProblem("nnlf", V, policy, spec, spec.domain_lower, spec.domain_upper, LandingTolerances())
    if MALLOC_DEFAULT in sys.argv:
        verification_search.retain_freed_memory = lambda: False
        search_line(problem, 1, "glibc's default malloc")
        return
    graph = CandidateGraph(V)
    T, gamma = _branching_map(graph, policy, spec)
    enclosures = ClosedLoopBounds(graph, policy, spec, T)
    intervals = ClosedLoopBounds(graph, policy, spec, T, intervals_only=True)
    # Boxes like those the search meets: centres at whitened radius 10^-3..10^0, sides a
    # quarter of their distance to the target.
    rng = np.random.default_rng(0)
    B = 1024
    u = rng.normal(size=(B, 6))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    radius = 10.0 ** rng.uniform(-3, 0, (B, 1))
    zc, zr = torch.as_tensor(u * radius), torch.as_tensor(np.repeat(radius / 4 / np.sqrt(6), 6, 1))
    samples = torch.as_tensor(rng.uniform(-1, 1, (64, B, 6)))
    xs = ((zc[None] + zr[None] * samples) @ T.T).reshape(-1, 6).numpy()
    _, vd = enclosures.true_values(xs)
    vd_max = vd.reshape(64, B).max(0)
    print(f"verifier bounds, point-mass NNLF {V.widths} and policy 6-100-100-3 ({source})")
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch "
          f"{torch.__version__}, {torch.get_num_threads()} threads; batch {B} boxes; local growth rate {gamma:.3g} 1/s")
    print(f"{'bounds':<34} {'boxes/s':>10} {'V_dot upper - sampled max (median)':>36} {'proved V_dot < 0':>17}")
    chunk = VerificationSettings().bound_chunk

    def in_chunks(b, size):  # every bound tightened in full (delta None), as the search does where undecided
        return b.evaluate(zc, zr, True, 0.0, None, chunk=size)

    rows = []
    for name, b, size in ((f"enclosures, chunks of {chunk} (search)", enclosures, chunk),
                          (f"enclosures, one call of {B}", enclosures, B),
                          ("interval arithmetic", intervals, B)):
        with torch.no_grad():
            seconds = timeit(lambda: in_chunks(b, size), reps=3)
            out = in_chunks(b, size)
        gap = out["Vd_hi"].numpy() - vd_max
        rows.append((name, B / seconds, np.median(gap), np.mean(out["Vd_hi"].numpy() < 0)))
    for name, rate, gap, proved in rows:
        print(f"{name:<34} {rate:>10.0f} {gap:>36.3g} {100 * proved:>16.1f}%")
    print(f"chunks of {chunk}: {rows[0][1] / rows[1][1]:.2f}x the rate of one call; interval arithmetic bounds "
          f"{rows[2][1] / rows[0][1]:.1f}x as many boxes per second, the enclosures' V_dot bound is "
          f"{rows[2][2] / max(rows[0][2], 1e-300):.3g}x tighter")
    # Inside the branch and bound (the whole search: splitting, pruning, refutation).
    # The whole search (60 s each): with glibc's default malloc (a child process, so that
    # nothing this one allocated shapes its heap), then as it runs, on one process and on
    # one process per core.
    sys.stdout.flush()
    subprocess.run([sys.executable, __file__, *args, MALLOC_DEFAULT], check=True)
    for processes in sorted({1, torch.get_num_threads()}):
        search_line(problem, processes, "freed memory kept")


def search_line(problem: CandidateProblem, processes: int, memory: str) -> None:
    """Runs one 60 s search and prints its boxes per second."""
    threads = torch.get_num_threads()
    rec = verify_candidate(problem, VerificationSettings(check_samples=0, processes=processes), 60.0, progress=False)
    how = f"{processes} process{'es' if processes > 1 else ''}" + (f", {threads} threads" if processes == 1 else
                                                                    ", 1 thread each")
    print(f"branch and bound, 60 s budget, {how}, {memory}: {rec.get('boxes', 0)} boxes in "
          f"{rec.get('seconds', 0):.1f} s = {rec.get('boxes', 0) / max(rec.get('seconds', 1e-9), 1e-9):.0f} boxes/s "
          f"(target >= 1000); sound {rec['sound']}, level {rec.get('level', 0):.4g}", flush=True)


if __name__ == "__main__":
    main()
