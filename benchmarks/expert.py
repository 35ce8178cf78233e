"""Expert solve time: Drake MathematicalProgram + IPOPT (this project) versus the same
trapezoid transcription in CasADi + IPOPT with exact Hessians, measured in the same run.

    python benchmarks/expert.py [--states 5]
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


def casadi_solve(spec, x0, N=100, eps=0.1, tf_guess=None, X_guess=None, U_guess=None):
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
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "tol": 1e-8, "constr_viol_tol": 1e-8})
    t = time.perf_counter()
    sol = opti.solve()
    dt = time.perf_counter() - t
    return dt, int(sol.stats()["iter_count"]), float(sol.value(opti.f))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--states", type=int, default=5)
    args = ap.parse_args()
    try:
        import casadi  # noqa: F401
        have_casadi = True
    except ImportError:
        have_casadi = False
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; N = 100, eps = 0.1, tol 1e-8")
    print(f"{'lander':<11} {'implementation':<46} {'median s':>9} {'median it':>10} {'ratio':>7}")
    for lander in ("point-mass", "rigid-body"):
        spec = get_spec(lander)
        x0s = spec.sample_initial_states(np.random.default_rng(42), args.states)
        expert = FuelOptimalExpert(lander, ExpertSettings())
        sols = [expert.solve(x0) for x0 in x0s]
        d_sec = statistics.median(s.solve_seconds for s in sols)
        d_it = statistics.median(s.iterations for s in sols)
        ok = sum(s.success for s in sols)
        print(f"{lander:<11} {'Drake MathProg + IPOPT (L-BFGS), SOCP warm start':<46} {d_sec:>9.3f} {d_it:>10.0f} {'':>7}  ({ok}/{len(sols)} ok)")
        if have_casadi:
            rows = []
            for x0, s in zip(x0s, sols):
                try:
                    rows.append(casadi_solve(spec, x0))
                except RuntimeError:
                    rows.append((float("nan"), -1, float("nan")))
            c_sec = statistics.median(r[0] for r in rows)
            c_it = statistics.median(r[1] for r in rows)
            print(f"{lander:<11} {'CasADi + IPOPT exact Hessian, linear guess':<46} {c_sec:>9.3f} {c_it:>10.0f} {d_sec / c_sec:>6.1f}x")
            gaps = [abs(r[2] - s.cost) / s.cost for r, s in zip(rows, sols) if np.isfinite(r[2])]
            print(f"{'':<11} {'cost agreement Drake vs CasADi (max rel.)':<46} {max(gaps):>9.1e}")
        else:
            print("  (casadi not installed: pip install -e '.[benchmarks]' for the comparison row)")


if __name__ == "__main__":
    main()
