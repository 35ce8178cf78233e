"""Expert solve time: the two backends of controllers.expert and the same trapezoid
transcription written directly in CasADi (exact Hessian), all in one run on the same
initial states, and a warm start from the nearest solved neighbour.

    python benchmarks/expert.py [--states 8] [--tolerance 1e-8] [--neighbours 32] [--snopt]

Rows per lander (median over the states; "per solve" is the whole solve: guesses,
IPOPT and the validation):
- exact backend, linear guess (the default) and SOCP guess;
- warm start: the exact backend from the solution and multipliers of the nearest of
  ``--neighbours`` solved initial states (IPOPT's warm_start_init_point);
- Drake's IpoptSolver with the exact Jacobian sparsity the expert declares, and with the
  dense pattern Drake assumes without it (the comparison row for the sparsity);
- optionally Drake's SnoptSolver;
- CasADi's Opti with the same transcription, linear guess: the reference (ratio 1.0).
The expert's NLP is built once per process (its first solve, timed apart as "build").
Writes benchmarks/results/expert.json.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("OMP_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.record import save  # noqa: E402
from controllers.expert import (ExpertSettings, FuelOptimalExpert, _exact_ipopt_options,  # noqa: E402
                                trajectory_cost, validate_solution)
from controllers.program_nlp import ProgramNlp  # noqa: E402
from landers.spec import get_spec  # noqa: E402


def casadi_solve(spec, x0, N=100, eps=0.1, tol=1e-8):
    """The transcription written directly in CasADi's Opti: (seconds, iterations, cost)."""
    import casadi as ca

    opti = ca.Opti()
    n, m = spec.num_states, spec.num_controls
    X = opti.variable(N, n)
    U = opti.variable(N, m)
    tf = opti.variable()
    h = tf / (N - 1)

    class CaMath:
        sin = staticmethod(ca.sin)
        cos = staticmethod(ca.cos)

    def f(k):
        return ca.vertcat(*spec.derivatives([X[k, i] for i in range(n)], [U[k, j] for j in range(m)],
                                            spec.parameters, CaMath))

    F = [f(k) for k in range(N)]
    for k in range(N - 1):
        opti.subject_to(X[k + 1, :].T - X[k, :].T - h / 2 * (F[k] + F[k + 1]) == 0)
    c = [ca.sqrt(ca.sumsqr(U[k, :]) + eps) for k in range(N)]
    opti.minimize(sum(h / 2 * (c[k] + c[k + 1]) for k in range(N - 1)))
    opti.subject_to(X[0, :].T == x0)
    opti.subject_to(X[N - 1, :].T == 0)
    for j in range(m):
        opti.subject_to(opti.bounded(spec.control_lower[j], U[:, j], spec.control_upper[j]))
    if spec.tilt_index is not None:
        opti.subject_to(opti.bounded(-spec.tilt_limit, X[:, spec.tilt_index], spec.tilt_limit))
    opti.subject_to(opti.bounded(0.5, tf, 40.0))
    s = np.linspace(0, 1, N)[:, None]
    opti.set_initial(X, (1 - s) * x0[None])
    opti.set_initial(U, np.tile(spec.hover_thrust, (N, 1)))
    opti.set_initial(tf, 8.0)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "tol": tol, "constr_viol_tol": tol, "sb": "yes"})
    t = time.perf_counter()
    try:
        sol = opti.solve()
    except RuntimeError:
        return time.perf_counter() - t, -1, float("nan")
    return time.perf_counter() - t, int(sol.stats()["iter_count"]), float(sol.value(opti.f))


def dense_patterns(expert: FuelOptimalExpert) -> None:
    """Declares every generic binding's Jacobian dense (what Drake assumes when a symbolic
    constraint declares no pattern), for the sparsity's comparison row."""
    for b in list(expert.prog.generic_constraints()) + list(expert.prog.generic_costs()):
        rows = b.evaluator().num_outputs() if hasattr(b.evaluator(), "num_outputs") else 1
        b.evaluator().SetGradientSparsityPattern([(i, j) for i in range(rows) for j in range(len(b.variables()))])


def warm_started(expert: FuelOptimalExpert, pool: list, x0: np.ndarray):
    """(seconds, iterations, cost, ok) of the exact backend's IPOPT started from the
    nearest solved neighbour in ``pool`` (x0, primal, multipliers, bound multipliers)."""
    s = expert.settings
    if not hasattr(expert, "_bench_warm"):
        expert._bench_warm = ProgramNlp(expert.prog, {**_exact_ipopt_options(s, warm=True),
                                                      "warm_start_init_point": "yes"})
    start = time.perf_counter()
    scale = np.maximum(np.abs(expert.spec.box_upper), 1e-9)
    near = min(pool, key=lambda p: float(np.sum(((p[0] - x0) / scale) ** 2)))
    expert._initial_state.evaluator().set_bounds(x0, x0)
    out = expert._bench_warm.solve(near[1], near[2], near[3])
    prog = expert.prog
    X = out.x[prog.FindDecisionVariableIndices(expert._X.flatten())].reshape(expert._X.shape)
    U = out.x[prog.FindDecisionVariableIndices(expert._U.flatten())].reshape(expert._U.shape)
    h = float(np.mean(out.x[prog.FindDecisionVariableIndices(expert._H)]))
    defect, viol, term = validate_solution(expert.spec, X, U, h, s)
    ok = out.success and defect <= s.defect_tolerance and viol <= s.bound_tolerance and term <= s.terminal_tolerance
    cost = trajectory_cost(expert.spec, np.arange(s.nodes) * h, U, s.smoothing)
    return time.perf_counter() - start, out.iterations, cost, ok


def neighbour_pool(expert: FuelOptimalExpert, x0s: np.ndarray) -> list:
    """Solved neighbours with their multipliers (the exact backend's NLP, cold)."""
    nlp = expert._nlp(False)
    pool = []
    for x0 in x0s:
        sol = expert.solve(x0)
        if not sol.success:
            continue
        prog = expert.prog
        prog.SetInitialGuess(expert._X, sol.states)
        prog.SetInitialGuess(expert._U, sol.controls)
        prog.SetInitialGuess(expert._H, np.full(expert.settings.nodes - 1, sol.t_final / (expert.settings.nodes - 1)))
        expert._initial_state.evaluator().set_bounds(x0, x0)
        out = nlp.solve(prog.GetInitialGuess(prog.decision_variables()))
        pool.append((x0, out.x, out.multipliers, out.bound_multipliers))
    return pool


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", type=int, default=8, help="initial states per lander")
    ap.add_argument("--tolerance", type=float, default=1e-8, help="IPOPT tol (SNOPT: optimality and feasibility)")
    ap.add_argument("--neighbours", type=int, default=32, help="solved states the warm start picks from")
    ap.add_argument("--snopt", action="store_true", help="add Drake's SnoptSolver")
    args = ap.parse_args()
    rows = []
    builds = {}
    for lander in ("point-mass", "rigid-body"):
        spec = get_spec(lander)
        rng = np.random.default_rng(42)
        x0s = spec.sample_initial_states(rng, args.states)
        others = spec.sample_initial_states(rng, args.neighbours + 1)
        variants = {
            "exact backend, linear guess (default)": ExpertSettings(tolerance=args.tolerance),
            "exact backend, SOCP guess": ExpertSettings(tolerance=args.tolerance, initial_guess="socp"),
            "Drake IpoptSolver, sparsity declared, SOCP guess": ExpertSettings(backend="drake", tolerance=args.tolerance),
            "Drake IpoptSolver, dense pattern, SOCP guess": ExpertSettings(backend="drake", tolerance=args.tolerance),
        }
        if args.snopt:
            variants["Drake SnoptSolver, SOCP guess"] = ExpertSettings(backend="drake", solver="snopt",
                                                                       tolerance=args.tolerance)
        runs = {}
        for name, settings in variants.items():
            expert = FuelOptimalExpert(lander, settings)
            if "dense" in name:
                dense_patterns(expert)
            t = time.perf_counter()
            expert.solve(others[-1])  # builds the NLP (exact backend) and imports what a solve needs
            builds.setdefault(lander, {})[name] = time.perf_counter() - t
            runs[name] = [(s.solve_seconds, s.iterations, s.cost, s.success) for s in map(expert.solve, x0s)]
            if name.startswith("exact backend, linear"):
                pool = neighbour_pool(expert, others[:-1])
                runs["exact backend, warm start from the nearest solved neighbour"] = [
                    warm_started(expert, pool, x0) for x0 in x0s]
        runs["CasADi Opti, same transcription, linear guess (reference)"] = [
            (*casadi_solve(spec, x0, tol=args.tolerance), True) for x0 in x0s]
        ref_sec = statistics.median(r[0] for r in runs["CasADi Opti, same transcription, linear guess (reference)"])
        ref_cost = [r[2] for r in runs["exact backend, linear guess (default)"]]
        for name, rs in runs.items():
            sec = statistics.median(r[0] for r in rs)
            its = [r[1] for r in rs if r[1] >= 0]
            gaps = [abs(r[2] - c) / c for r, c in zip(rs, ref_cost) if np.isfinite(r[2])]
            rows.append([lander, name, round(sec, 4), round(statistics.median(its)) if its else "n/a",
                         round(sec / ref_sec, 2), f"{sum(bool(r[3]) for r in rs)}/{len(rs)}",
                         f"{max(gaps):.1e}" if gaps else "n/a"])
    notes = [f"N = 100, eps = 0.1, IPOPT tol {args.tolerance:g}; {args.states} initial states per lander "
             "(seeded draws from the initial-condition box); ratio: median seconds / the CasADi reference's; "
             "cost gap: the largest relative difference from the default backend's cost on the same state."]
    notes += [f"{lander}: first solve (NLP build and imports) " +
              ", ".join(f"{k.split(',')[0]} {v:.2f} s" for k, v in b.items() if k.startswith(("exact backend, linear", "Drake IpoptSolver, sparsity")))
              for lander, b in builds.items()]
    save("expert", "Expert solve time per backend", ["lander", "implementation", "median s", "median it",
                                                     "ratio", "ok", "cost gap"], rows, notes)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
