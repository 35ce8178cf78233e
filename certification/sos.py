"""Quadratic baselines with Drake's solvers: best quadratic on expert pairs (SDP) and a
region of attraction of a polynomial *surrogate* of the closed loop (SOS).

The SOS region holds for the surrogate only, not for the true closed loop (the policy
network, its saturation and the exact dynamics): the surrogate's fit error is not in the
program. It is reported as "surrogate only, not a certificate of the true loop", with the
sampled count of true-loop states inside it where V_dot > 0. The sound regions of the
true loop, the quadratics' included, come from :mod:`certification.verification`.

Only open-source solvers (SCS, Clarabel) are used. The ROA program is kept small: the
surrogate policy is a least-squares polynomial of clip(pi) around hover (degree 1 by
default), the rigid body's sin/cos are Taylor-expanded to third order, V = x^T P x
with P from the surrogate's Lyapunov equation, and rho is found by bisection on a
single SOS feasibility program (multiplier degree 2).
"""

from __future__ import annotations

import dataclasses
import itertools
import time

import numpy as np
import pydrake.symbolic as sym
import torch
from pydrake.solvers import ClarabelSolver, MathematicalProgram, ScsSolver, SolutionResult

from certification.lyapunov import QuadraticLyapunov, batched_vdot
from controllers.policy import in_dtype
from landers.errors import raise_first_bad
from landers.torch_twin import torch_dynamics

SURROGATE_CAVEAT = "surrogate only, not a certificate of the true loop"


@dataclasses.dataclass
class SosSettings:
    """The quadratic SDP/SOS baselines (YAML section ``sos``)."""

    solver: str = "scs"
    """Open-source conic solver for the SDPs: scs or clarabel (Mosek is never used)."""
    surrogate_degree: int = 1
    """Degree of the least-squares polynomial surrogate of the policy around hover."""
    surrogate_radius: float = 0.5
    """Half-width of the fit box, as a fraction of the initial-condition box [-]."""
    multiplier_degree: int = 2
    """Degree of the S-procedure multiplier in the ROA program."""
    check_samples: int = 200000
    """True-loop samples inside the SOS region checked for V_dot > 0."""

    def validate(self) -> None:
        raise_first_bad("sos", self, [
            ("solver", self.solver in ("scs", "clarabel"), "must be 'scs' or 'clarabel'"),
            ("surrogate_degree", self.surrogate_degree >= 1, "must be >= 1"),
            ("surrogate_radius", 0 < self.surrogate_radius <= 1, "must be in (0, 1]"),
            ("multiplier_degree", self.multiplier_degree >= 0 and self.multiplier_degree % 2 == 0,
             "must be an even degree >= 0"),
            ("check_samples", self.check_samples >= 1, "must be >= 1"),
        ])


def _solver(name: str):
    return ScsSolver() if name == "scs" else ClarabelSolver()


def _solve(name: str, prog, max_iterations: int | None = None):
    """Solves ``prog`` with the named open-source solver (its iteration cap when given)."""
    from pydrake.solvers import SolverOptions

    solver = _solver(name)
    options = SolverOptions()
    if max_iterations is not None:
        options.SetOption(solver.solver_id(), "max_iter" if name == "clarabel" else "max_iters", int(max_iterations))
    return solver.Solve(prog, None, options)


def best_quadratic_on_pairs(spec, X: np.ndarray, F: np.ndarray, solver: str = "clarabel", max_pairs: int = 4000,
                            max_iterations: int | None = None) -> dict:
    """SDP over P: min sum_i t_i s.t. 2 x_i^T P f_i <= t_i, t_i >= 0, P >= I, trace P <= n * 100.

    Then: the share of pairs with x^T P f <= 0, and whether some P >= I satisfies all
    pairs (feasibility SDP). ``all_pairs_feasible`` is True when the solver found such a
    P, False only when it reported the program infeasible, and None when it failed
    otherwise (the status says how). When the relaxation SDP fails, ``best_P`` is None
    and ``quadratic_expert_best_fraction`` NaN: no quadratic is reported as the best.
    """
    if len(X) > max_pairs:
        sel = np.random.default_rng(0).choice(len(X), max_pairs, replace=False)
        X, F = X[sel], F[sel]
    n = X.shape[1]
    # Scale states so the problem is well conditioned; P is mapped back after.
    d = 1.0 / np.maximum(np.abs(X).max(0), 1e-9)
    Xs, Fs = X * d, F * d

    def program(with_slack: bool):
        prog = MathematicalProgram()
        P = prog.NewSymmetricContinuousVariables(n, "P")
        with np.errstate(invalid="ignore"):  # symbolic object arrays: see controllers/expert.py's _build
            prog.AddPositiveSemidefiniteConstraint(P - np.eye(n))
        prog.AddLinearConstraint(sum(P[i, i] for i in range(n)) <= 100.0 * n)
        # 2 x^T P f = sum_jk P_jk (x_j f_k + x_k f_j): linear in P.
        idx = [(j, k) for j in range(n) for k in range(j, n)]
        A = np.zeros((len(Xs), len(idx)))
        for c, (j, k) in enumerate(idx):
            A[:, c] = 2 * Xs[:, j] * Fs[:, k] if j == k else 2 * (Xs[:, j] * Fs[:, k] + Xs[:, k] * Fs[:, j])
        pvars = np.array([P[j, k] for j, k in idx])
        if with_slack:
            t = prog.NewContinuousVariables(len(Xs), "t")
            prog.AddBoundingBoxConstraint(0, np.inf, t)
            prog.AddLinearConstraint(np.hstack([A, -np.eye(len(Xs))]), -np.inf * np.ones(len(Xs)),
                                     np.zeros(len(Xs)), np.concatenate([pvars, t]))
            prog.AddLinearCost(np.ones(len(Xs)), 0.0, t)
        else:
            prog.AddLinearConstraint(A, -np.inf * np.ones(len(Xs)), np.zeros(len(Xs)), pvars)
        return prog, P

    start = time.perf_counter()
    prog, P = program(True)
    res = _solve(solver, prog, max_iterations)
    Pv, frac = None, float("nan")
    if res.is_success():
        Pv = res.GetSolution(P)
        frac = float(np.mean(np.einsum("ij,jk,ik->i", Xs, Pv, Fs) <= 1e-9))
    feas_prog, Pf = program(False)
    feas = _solve(solver, feas_prog, max_iterations)
    if feas.is_success():
        # The L1 optimum can leave slacks at solver-tolerance size (counted as violations);
        # the feasibility solution is then the better P, and both are judged the same way.
        Pfv = feas.GetSolution(Pf)
        frac_feas = float(np.mean(np.einsum("ij,jk,ik->i", Xs, Pfv, Fs) <= 1e-9))
        if Pv is None or frac_feas > frac:
            frac, Pv = frac_feas, Pfv
    feasible = True if feas.is_success() else (
        False if feas.get_solution_result() == SolutionResult.kInfeasibleConstraints else None)
    return {
        "quadratic_expert_best_fraction": frac,
        "best_P": None if Pv is None else (np.diag(d) @ Pv @ np.diag(d)).tolist(),
        "pairs": int(len(Xs)),
        "relaxation_status": str(res.get_solution_result()),
        "relaxation_solved": bool(res.is_success()),
        "all_pairs_feasible": feasible,
        "all_pairs_status": str(feas.get_solution_result()),
        "seconds": time.perf_counter() - start,
        "solver": solver,
    }


def _monomials(x, degree):
    out = [sym.Expression(1.0)]
    for d in range(1, degree + 1):
        for combo in itertools.combinations_with_replacement(range(len(x)), d):
            e = sym.Expression(1.0)
            for i in combo:
                e = e * x[i]
            out.append(e)
    return out


def _monomial_values(X, degree):
    cols = [np.ones(len(X))]
    for d in range(1, degree + 1):
        for combo in itertools.combinations_with_replacement(range(X.shape[1]), d):
            cols.append(np.prod(X[:, combo], axis=1))
    return np.stack(cols, 1)


def fit_policy_surrogate(policy, spec, degree: int, radius: float, samples: int = 20000, seed: int = 0,
                         half_widths=None):
    """Least-squares polynomial of clip(pi(x)) on the box radius * (box half-widths), or on
    radius * ``half_widths`` when given, constrained through u_eq at 0. Returns
    (coefficients [basis, n_u], rms error [N], max error [N], the box's half-widths)."""
    base = np.maximum(np.abs(spec.box_lower), np.abs(spec.box_upper)) if half_widths is None else half_widths
    half = radius * np.asarray(base, float)
    rng = np.random.default_rng(seed)
    X = rng.uniform(-half, half, size=(samples, spec.num_states))
    p = in_dtype(policy, torch.float64)
    with torch.no_grad():
        U = p.clipped(torch.as_tensor(X)).numpy()
    Phi = _monomial_values(X, degree)[:, 1:]
    C, *_ = np.linalg.lstsq(Phi, U - spec.hover_thrust, rcond=None)
    Xv = rng.uniform(-half, half, size=(samples, spec.num_states))
    with torch.no_grad():
        Uv = p.clipped(torch.as_tensor(Xv)).numpy()
    err = _monomial_values(Xv, degree)[:, 1:] @ C + spec.hover_thrust - Uv
    return C, float(np.sqrt(np.mean(err ** 2))), float(np.abs(err).max()), half


def _poly_closed_loop(spec, x, C, degree, trig_order: int = 3):
    """f(x, u_hat(x)) as polynomials; sin and cos Taylor-expanded to ``trig_order`` (1 or 3:
    sin a = a [- a^3/6], cos a = 1 [- a^2/2])."""
    if trig_order not in (1, 3):
        raise ValueError(f"trig_order must be 1 or 3, not {trig_order}")
    basis = _monomials(x, degree)[1:]
    u = [spec.hover_thrust[j] + sum(C[i, j] * basis[i] for i in range(len(basis))) for j in range(spec.num_controls)]
    third = trig_order == 3

    class TaylorMath:
        @staticmethod
        def sin(a):
            return a - a * a * a / 6.0 if third else a

        @staticmethod
        def cos(a):
            return 1.0 - a * a / 2.0 if third else 1.0

    return [sym.Expression(e) if not isinstance(e, sym.Expression) else e
            for e in spec.derivatives(list(x), u, spec.parameters, TaylorMath)]


def roa_certificate(policy, spec, degree: int = 1, radius: float = 0.5, multiplier_degree: int = 2,
                    solver: str = "scs", bisections: int = 12, check_samples: int = 200000,
                    device=None) -> dict:
    """Largest rho with {x^T P x <= rho} certified for the surrogate closed loop (SOS),
    inside the box where the surrogate was fitted; cross-checked by sampling the true loop.

    The result holds for the surrogate only (``caveat``). A bisection step where the
    solver neither solved nor proved infeasibility counts as "not certified" and is
    counted in ``solver_failures`` with its status."""
    from scipy.linalg import solve_continuous_lyapunov

    start = time.perf_counter()
    C, rms, max_err, half = fit_policy_surrogate(policy, spec, degree, radius)
    n = spec.num_states
    prog0 = MathematicalProgram()
    x = prog0.NewIndeterminates(n, "x")
    f = _poly_closed_loop(spec, x, C, degree)
    # Linearisation of the surrogate closed loop -> P from A^T P + P A = -I.
    J = sym.Jacobian(f, x)
    env = {xi: 0.0 for xi in x}
    A = np.array([[e.Evaluate(env) for e in row] for row in J])
    eig = np.linalg.eigvals(A)
    if eig.real.max() >= 0:
        return {"roa_rho": 0.0, "reason": f"surrogate linearisation not Hurwitz (max Re = {eig.real.max():.3g})",
                "roa_surrogate_error": rms, "roa_surrogate_max_error": max_err, "solver": solver,
                "caveat": SURROGATE_CAVEAT, "check_samples": 0, "check_positive_vdot_true_closed_loop": 0,
                "solver_failures": [], "seconds": time.perf_counter() - start}
    P = solve_continuous_lyapunov(A.T, -np.eye(n))
    P = 0.5 * (P + P.T)
    with np.errstate(invalid="ignore"):  # symbolic object arrays: see controllers/expert.py's _build
        V = x @ P @ x
        Vdot = sum(V.Differentiate(x[i]) * f[i] for i in range(n))
    # {V <= rho} must stay inside the fit box: rho <= half_i^2 / (P^-1)_ii.
    Pinv = np.linalg.inv(P)
    rho_box = float(np.min(half ** 2 / np.diag(Pinv)))

    failures = []

    def feasible(rho):
        prog = MathematicalProgram()
        prog.AddIndeterminates(x)
        lam, _ = prog.NewSosPolynomial(sym.Variables(x), multiplier_degree)
        eps = 1e-6
        with np.errstate(invalid="ignore"):  # symbolic, as above
            expr = -Vdot - lam.ToExpression() * (rho - V) - eps * (x @ x)
        prog.AddSosConstraint(expr)
        res = _solve(solver, prog)
        status = res.get_solution_result()
        if not res.is_success() and status not in (SolutionResult.kInfeasibleConstraints,
                                                   SolutionResult.kDualInfeasible):
            failures.append({"rho": float(rho), "status": str(status)})
        return res.is_success()

    lo, hi = 0.0, rho_box
    if feasible(hi):
        lo = hi
    else:
        for _ in range(bisections):
            mid = 0.5 * (lo + hi)
            if feasible(mid):
                lo = mid
            else:
                hi = mid
    rho = lo
    # Sampling cross-check inside {V <= rho}: the surrogate and the true closed loop.
    rng = np.random.default_rng(1)
    if rho <= 0:
        return {"roa_rho": 0.0, "roa_rho_box_limit": rho_box, "P": P.tolist(), "roa_surrogate_error": rms,
                "roa_surrogate_max_error": max_err, "surrogate_degree": degree, "solver": solver,
                "reason": "no positive rho certified", "check_samples": 0, "caveat": SURROGATE_CAVEAT,
                "check_positive_vdot_true_closed_loop": 0, "solver_failures": failures,
                "seconds": time.perf_counter() - start}
    L = np.linalg.cholesky(Pinv * rho)
    z = rng.normal(size=(check_samples, n))
    z = z / np.linalg.norm(z, axis=1, keepdims=True) * rng.uniform(0, 1, (check_samples, 1)) ** (1 / n)
    Xs = z @ L.T
    q = QuadraticLyapunov(P, n)
    vd_true = batched_vdot(q, spec, Xs, policy=policy, device=device) if rho > 0 else np.zeros(0)
    Phi = _monomial_values(Xs, degree)[:, 1:]
    U_hat = Phi @ C + spec.hover_thrust
    with torch.no_grad():
        F_hat = torch_dynamics(spec, torch.as_tensor(Xs), torch.as_tensor(U_hat)).numpy()
    vd_sur = 2 * np.einsum("ij,jk,ik->i", Xs, P, F_hat)
    return {
        "roa_rho": rho,
        "roa_rho_box_limit": rho_box,
        "P": P.tolist(),
        "roa_surrogate_error": rms,
        "roa_surrogate_max_error": max_err,
        "surrogate_degree": degree,
        "surrogate_box_half_widths": half.tolist(),
        "multiplier_degree": multiplier_degree,
        "solver": solver,
        "check_samples": int(len(Xs)),
        "check_positive_vdot_surrogate": int(np.sum(vd_sur > 0)),
        "check_positive_vdot_true_closed_loop": int(np.sum(vd_true > 0)),
        "caveat": SURROGATE_CAVEAT,
        "solver_failures": failures,
        "seconds": time.perf_counter() - start,
    }


def coverage(spec, P, rho, nnlf_vdot_xmc: np.ndarray, xmc: np.ndarray, box_samples: np.ndarray,
             nnlf_vdot_box: np.ndarray) -> dict:
    """Shares of X_MC and of the box inside {x^T P x <= rho} versus where NNLF V_dot <= 0."""
    P = np.asarray(P)
    in_xmc = np.einsum("ij,jk,ik->i", xmc, P, xmc) <= rho
    in_box = np.einsum("ij,jk,ik->i", box_samples, P, box_samples) <= rho
    return {
        "sos_share_xmc": float(in_xmc.mean()), "nnlf_share_xmc": float((nnlf_vdot_xmc <= 0).mean()),
        "sos_share_box": float(in_box.mean()), "nnlf_share_box": float((nnlf_vdot_box <= 0).mean()),
    }
