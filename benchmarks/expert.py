"""Expert solve time: Drake MathematicalProgram + IPOPT (this project's default), the same
program with SNOPT (expert.solver: snopt), and the same trapezoid transcription in
CasADi + IPOPT with exact Hessians, all measured in the same run on the same states.

    python benchmarks/expert.py [--states 5] [--tolerance 1e-8]
"""

import argparse
import os
import platform
import statistics
import time

import numpy as np

os.environ.setdefault("OMP_NUM_THREADS", "1")

from controllers.expert import ExpertSettings, FuelOptimalExpert  # noqa: E402
from landers.spec import get_spec  # noqa: E402


def casadi_solve(spec, x0, N=100, eps=0.1, tf_guess=None, X_guess=None, U_guess=None, tol=1e-8):
    import casadi as ca

    opti = ca.Opti()
    n, m = 6, spec.num_controls
    X = opti.variable(N, n)
    U = opti.variable(N, m)
    tf = opti.variable()
    h = tf / (N - 1)

    class CaMath:
        sin = staticmethod(ca.sin)
        cos = staticmethod(ca.cos)

    def f(k):
        return ca.vertcat(*spec.derivatives([X[k, i] for i in range(n)], [U[k, j] for j in range(m)], spec.parameters, CaMath))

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
    opti.set_initial(X, (1 - s) * x0[None] if X_guess is None else X_guess)
    opti.set_initial(U, np.tile(spec.hover_thrust, (N, 1)) if U_guess is None else U_guess)
    opti.set_initial(tf, tf_guess or 8.0)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "tol": tol, "constr_viol_tol": tol})
    t = time.perf_counter()
    sol = opti.solve()
    dt = time.perf_counter() - t
    return dt, int(sol.stats()["iter_count"]), float(sol.value(opti.f))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--states", type=int, default=5)
    ap.add_argument("--tolerance", type=float, default=1e-8, help="IPOPT tol (SNOPT: optimality and feasibility)")
    args = ap.parse_args()
    try:
        import casadi  # noqa: F401
        have_casadi = True
    except ImportError:
        have_casadi = False
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; N = 100, eps = 0.1, "
          f"tol {args.tolerance:g}; {args.states} initial states per lander; ratio: median time / CasADi's")
    print(f"{'lander':<11} {'implementation':<46} {'median s':>9} {'median it':>10} {'ratio':>7}")
    for lander in ("point-mass", "rigid-body"):
        spec = get_spec(lander)
        x0s = spec.sample_initial_states(np.random.default_rng(42), args.states)
        runs = {}
        for solver in ("ipopt", "snopt"):
            expert = FuelOptimalExpert(lander, ExpertSettings(solver=solver, tolerance=args.tolerance))
            runs[solver] = [expert.solve(x0) for x0 in x0s]
        c_sec = None
        if have_casadi:
            rows = []
            for x0 in x0s:
                try:
                    rows.append(casadi_solve(spec, x0, tol=args.tolerance))
                except RuntimeError:
                    rows.append((float("nan"), -1, float("nan")))
            c_sec = statistics.median(r[0] for r in rows)
        names = {"ipopt": "Drake MathProg + IPOPT (L-BFGS), SOCP warm start",
                 "snopt": "Drake MathProg + SNOPT, SOCP warm start"}
        for solver, sols in runs.items():
            sec = statistics.median(s.solve_seconds for s in sols)
            known = [s.iterations for s in sols if s.iterations >= 0]
            it = f"{statistics.median(known):.0f}" if known else "n/a"
            ratio = f"{sec / c_sec:.1f}x" if c_sec else ""
            ok = sum(s.success for s in sols)
            print(f"{lander:<11} {names[solver]:<46} {sec:>9.3f} {it:>10} {ratio:>7}  ({ok}/{len(sols)} ok)")
        i_sec = statistics.median(s.solve_seconds for s in runs["ipopt"])
        s_sec = statistics.median(s.solve_seconds for s in runs["snopt"])
        gap = max(abs(a.cost - b.cost) / b.cost for a, b in zip(runs["snopt"], runs["ipopt"]) if a.success and b.success)
        print(f"{'':<11} {'SNOPT speedup over IPOPT (median times)':<46} {i_sec / s_sec:>9.2f}x; cost agreement "
              f"(max rel.) {gap:.1e}")
        if have_casadi:
            c_it = statistics.median(r[1] for r in rows)
            print(f"{lander:<11} {'CasADi + IPOPT exact Hessian, linear guess':<46} {c_sec:>9.3f} {c_it:>10.0f} "
                  f"{'1.0x':>7}")
            gaps = [abs(r[2] - s.cost) / s.cost for r, s in zip(rows, runs["ipopt"]) if np.isfinite(r[2])]
            print(f"{'':<11} {'cost agreement Drake vs CasADi (max rel.)':<46} {max(gaps):>9.1e}")
        else:
            print("  (casadi not installed: pip install -e '.[benchmarks]' for the comparison row)")


if __name__ == "__main__":
    main()
