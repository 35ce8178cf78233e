"""Quadratic Lyapunov candidates for the verifier, made from the closed loop's
linearisation at the target."""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch

from certification.lyapunov import QuadraticLyapunov, closed_loop_jacobian
from controllers.policy import PolicyNetwork


def lyapunov_equation_P(policy: PolicyNetwork) -> Optional[np.ndarray]:
    """P with A^T P + P A = -I for the closed loop's Jacobian A at hover, or None when A
    is not Hurwitz."""
    from scipy.linalg import solve_continuous_lyapunov

    A = closed_loop_jacobian(policy, policy.spec).numpy()
    if np.linalg.eigvals(A).real.max() >= 0:
        return None
    P = solve_continuous_lyapunov(A.T, -np.eye(A.shape[0]))
    return 0.5 * (P + P.T)



def sdp_candidate(P, spec) -> Optional[QuadraticLyapunov]:
    if P is None:
        return None
    P = np.asarray(P, float)
    P = 0.5 * (P + P.T)
    if P.shape != (spec.num_states, spec.num_states) or np.linalg.eigvalsh(P).min() <= 0:
        return None
    return QuadraticLyapunov(P, spec.num_states)




def _closed_loop_field64(policy: PolicyNetwork, X: np.ndarray) -> np.ndarray:
    """f(x, clip(pi(x))) at the rows of X, in float64 [state units / s]."""
    from certification.lyapunov import _forward64
    from landers.torch_twin import torch_dynamics

    spec = policy.spec
    out = []
    with torch.no_grad():
        for i in range(0, len(X), 4096):
            x = torch.as_tensor(X[i:i + 4096], dtype=torch.float64)
            u = _forward64(policy, x)
            lo, hi = (torch.as_tensor(v, dtype=torch.float64) for v in (spec.control_lower, spec.control_upper))
            out.append(torch_dynamics(spec, x, torch.minimum(torch.maximum(u, lo), hi)).numpy())
    return np.concatenate(out)


def funnel_quadratic(policy: PolicyNetwork, half_widths: np.ndarray, settings, log=lambda m: None,
                     refuting_states: Optional[np.ndarray] = None) -> dict:
    """A quadratic V = x^T P x shaped for the funnel proof around the landing tolerances.

    With h the tolerances' inscribed box's half-widths, an SDP (Drake MathematicalProgram,
    solved by Clarabel) finds P that minimises R subject to
      - V >= 1 on every face of the box [-h, h]: h_i^2 - e_i^T P^-1 e_i >= 0, an LMI;
      - V <= R at the box's corners (a convex V has its maximum over a box there);
      - A^T P + P A <= -eps diag(1/h^2), A the closed loop's Jacobian at the target;
      - V_dot(x) = 2 x^T P f(x, clip(pi(x))) <= -eps |x / h|^2 at sampled states of the
        true closed loop (the policy in float64, its saturation, the lander's dynamics):
        ``funnel_samples`` draws, uniform in directions of the box, their scales
        log-uniform from 0.05 to ``funnel_box_multiple`` times h.
    Then {V <= 1} lies in the box (the verifier's inner level rho is about 1) and
    {V <= R} contains it, so a proof of V_dot < 0 on 1 <= V <= R makes the box part of a
    proved funnel. Counterexample rounds (at most ``funnel_rounds``): ``funnel_check_samples``
    fresh draws are checked on the annulus 1 <= V <= R, and the states where
    V_dot > -eps/2 |x / h|^2 join the constraints. No step here is a proof: the verifier
    proves (or refutes) the P this returns. ``refuting_states``: states the verifier found
    with V_dot > -delta for an earlier P (its counterexamples), which join the first
    round's constraints with ``funnel_refutation_neighbours`` states drawn around each.

    Returns {"P": ndarray or None, "ratio": R, "rounds": [...], "reason": str or None}."""
    from pydrake.solvers import ClarabelSolver, MathematicalProgram

    from certification.lyapunov import closed_loop_jacobian

    spec = policy.spec
    n = spec.num_states
    h = np.asarray(half_widths, float)
    eps = float(settings.funnel_margin)
    rng = np.random.default_rng([int(settings.seed), 31])

    def draw(m):
        scale = np.exp(rng.uniform(np.log(0.05), np.log(settings.funnel_box_multiple), (m, 1)))
        return rng.uniform(-1.0, 1.0, (m, n)) * h * scale

    X = draw(int(settings.funnel_samples))
    if refuting_states is not None and len(refuting_states):
        R0 = np.atleast_2d(np.asarray(refuting_states, float))
        m = int(settings.funnel_refutation_neighbours)
        # Around each: the state moved by up to 5 % of its own size along each axis.
        near = R0[:, None, :] * (1.0 + 0.05 * rng.uniform(-1.0, 1.0, (len(R0), m, n)))
        X = np.concatenate([X, R0, near.reshape(-1, n)])
    F = _closed_loop_field64(policy, X)
    corners = np.array(np.meshgrid(*[[-1.0, 1.0]] * n)).reshape(n, -1).T * h
    A = closed_loop_jacobian(policy, spec).detach().cpu().numpy()
    iu = np.triu_indices(n)
    weight = np.where(iu[0] == iu[1], 1.0, 2.0)
    rounds, P_out, R_out = [], None, None
    for k in range(int(settings.funnel_rounds)):
        prog = MathematicalProgram()
        P = prog.NewSymmetricContinuousVariables(n, "P")
        R = prog.NewContinuousVariables(1, "R")[0]
        for i in range(n):
            e = np.zeros((n, 1))
            e[i] = 1.0
            prog.AddPositiveSemidefiniteConstraint(np.block([[P, e], [e.T, np.array([[h[i] ** 2]])]]))
        p_vars = np.array([P[i, j] for i, j in zip(*iu)])
        # c^T P c - R <= 0 at each corner, as rows over (P's upper triangle, R).
        rows = weight * (corners[:, iu[0]] * corners[:, iu[1]])
        prog.AddLinearConstraint(np.hstack([rows, -np.ones((len(corners), 1))]), np.full(len(corners), -np.inf),
                                 np.zeros(len(corners)), np.append(p_vars, R))
        # NumPy's matmul of Drake expressions (object arrays) checks its float result for
        # NaN and warns spuriously; the products here are symbolic, no float is computed.
        with np.errstate(invalid="ignore"):
            lyap = -(A.T @ P + P @ A) - eps * np.diag(1.0 / h ** 2)
        prog.AddPositiveSemidefiniteConstraint(lyap)
        G = np.einsum("ki,kj->kij", X, F)
        G = G + G.transpose(0, 2, 1)
        coef = weight * G[:, iu[0], iu[1]]  # 2 x^T P f as a row over P's upper triangle
        prog.AddLinearConstraint(coef, np.full(len(X), -np.inf), -eps * np.sum((X / h) ** 2, 1), p_vars)
        prog.AddLinearCost(R)
        result = ClarabelSolver().Solve(prog)
        if not result.is_success():
            rounds.append({"round": k, "constraints": int(len(X)), "solved": False,
                           "status": str(result.get_solution_result())})
            why = f"the funnel SDP has no solution in round {k} ({result.get_solution_result()})"
            return {"P": P_out, "ratio": R_out, "rounds": rounds, "reason": None if P_out is not None else why}
        Pv = result.GetSolution(P)
        Pv = 0.5 * (Pv + Pv.T)
        Rv = float(result.GetSolution(R))
        Y = draw(int(settings.funnel_check_samples))
        FY = _closed_loop_field64(policy, Y)
        v = np.einsum("ki,ij,kj->k", Y, Pv, Y)
        vd = 2.0 * np.einsum("ki,ij,kj->k", Y, Pv, FY)
        annulus = (v >= 1.0) & (v <= Rv)
        bad = annulus & (vd > -0.5 * eps * np.sum((Y / h) ** 2, 1))
        rounds.append({"round": k, "constraints": int(len(X)), "solved": True, "ratio": Rv,
                       "checked": int(annulus.sum()), "violations": int(bad.sum())})
        log(f"funnel quadratic, round {k}: ratio {Rv:.4g}, {int(bad.sum())} of {int(annulus.sum())} checked "
            "states violate the margin")
        if np.linalg.eigvalsh(Pv).min() > 0:
            P_out, R_out = Pv, Rv
        if not bad.any():
            break
        idx = np.nonzero(bad)[0][:2000]
        X, F = np.concatenate([X, Y[idx]]), np.concatenate([F, FY[idx]])
    return {"P": P_out, "ratio": R_out, "rounds": rounds,
            "reason": None if P_out is not None else "the funnel SDP gave no positive definite P"}


def _box_moments(exponents: np.ndarray) -> np.ndarray:
    """E[xi^alpha] for xi uniform on [-1, 1]^n, per row alpha of ``exponents``."""
    e = np.asarray(exponents)
    return np.where(e % 2 == 0, 1.0 / (e + 1.0), 0.0).prod(-1)


def sos_quartic(policy: PolicyNetwork, half_widths: np.ndarray, settings, log=lambda m: None) -> dict:
    """A quartic V(x) = y(x)^T M y(x), y = [x; x_i x_j] (certification.lyapunov.PolynomialLyapunov),
    from an SOS program (Drake MathematicalProgram, solved by ``quartic_solver``) on a polynomial
    surrogate of the closed loop near the target.

    With B = ``quartic_box`` x the tolerances' inscribed box (half-widths h) and the
    coordinates xi = x / h:
      - the surrogate u_hat: the least-squares polynomial of clip(pi) of degree
        ``quartic_surrogate_degree`` on B (certification.sos.fit_policy_surrogate), in the
        lander's own equations (the rigid body's sin and cos to ``quartic_trig_order``);
      - M - diag(1e-3 on x, 1e-6 on the products) is PSD (in xi), so V >= 1e-3 |xi|^2;
      - its quadratic part P = M[:n, :n] decreases along the true loop's linearisation A
        at the target: A^T P + P A <= -margin I (in xi), where the surrogate's fit over B
        need not have A's slope;
      - -V_dot(xi) - margin |xi|^2 - sum_i s_i(xi) (1 - xi_i^2) is SOS with SOS multipliers
        s_i: V decreases along the surrogate at every state of B;
      - the cost is the mean of V over B, so that its sublevel sets fill B.
    The program holds for the surrogate only: the verifier proves (or refutes) the V it
    returns on the true loop. Returns {"M": ndarray (in x) or None, "reason", "surrogate":
    {"degree", "rms_error", "max_error", "box_half_widths", "largest_gram_block" (the largest
    PSD block's rows)}, "status", "seconds", "solver"}."""
    import time

    import pydrake.symbolic as sym
    from pydrake.solvers import ClarabelSolver, CsdpSolver, MathematicalProgram, SolverOptions

    from certification.sos import _poly_closed_loop, fit_policy_surrogate

    start = time.perf_counter()
    spec = policy.spec
    n = spec.num_states
    h = float(settings.quartic_box) * np.asarray(half_widths, float)
    degree = int(settings.quartic_surrogate_degree)
    C, rms, max_err, _ = fit_policy_surrogate(policy, spec, degree, 1.0, half_widths=h, seed=int(settings.seed))
    surrogate = {"degree": degree, "rms_error": rms, "max_error": max_err, "box_half_widths": h.tolist()}
    prog = MathematicalProgram()
    xi = prog.NewIndeterminates(n, "xi")
    xs = sym.Variables(xi)
    pairs = [(i, j) for i in range(n) for j in range(i, n)]
    y = list(xi) + [xi[i] * xi[j] for i, j in pairs]
    m = len(y)
    M = prog.NewSymmetricContinuousVariables(m, "M")
    # V >= 1e-3 |xi|^2; the quartic terms only as large as the program needs them (their
    # floor keeps M positive definite for the verifier's Cholesky factor).
    with np.errstate(invalid="ignore"):  # symbolic object arrays (see funnel_quadratic)
        prog.AddPositiveSemidefiniteConstraint(M - np.diag(np.r_[np.full(n, 1e-3), np.full(m - n, 1e-6)]))
    # At the target the true loop's own linearisation rules (the surrogate is a fit over B,
    # not its slope at 0): the quadratic part decreases along it, A_xi = A scaled to xi.
    from certification.lyapunov import closed_loop_jacobian

    A = closed_loop_jacobian(policy, spec).detach().cpu().numpy()
    A_xi = A * h[None, :] / h[:, None]
    with np.errstate(invalid="ignore"):
        P_xi = M[:n, :n]
        prog.AddPositiveSemidefiniteConstraint(-(A_xi.T @ P_xi + P_xi @ A_xi)
                                               - float(settings.quartic_margin) * np.eye(n))
    with np.errstate(invalid="ignore"):  # symbolic object arrays (see funnel_quadratic)
        V = sym.Polynomial(np.array(y) @ M @ np.array(y), xs)
        f = _poly_closed_loop(spec, [h[i] * xi[i] for i in range(n)], C, degree, int(settings.quartic_trig_order))
        vdot = sum(V.Differentiate(xi[i]) * sym.Polynomial(f[i] / h[i], xs) for i in range(n))
    expr = -vdot - sym.Polynomial(float(settings.quartic_margin) * sum(xi[i] * xi[i] for i in range(n)), xs)
    sdeg = max(0, vdot.TotalDegree() - 2)
    sdeg += sdeg % 2
    for i in range(n):
        s_i, _ = prog.NewSosPolynomial(xs, sdeg)
        expr -= s_i * sym.Polynomial(1 - xi[i] * xi[i], xs)
    prog.AddSosConstraint(expr)
    # The mean of V over B: E[y y^T] entrywise, from the exponents of y_a y_b.
    exps = np.zeros((m, n), int)
    for a in range(n):
        exps[a, a] = 1
    for k, (i, j) in enumerate(pairs):
        exps[n + k, i] += 1
        exps[n + k, j] += 1
    W = _box_moments(exps[:, None, :] + exps[None, :, :])
    prog.AddLinearCost(sum(W[a, b] * M[a, b] for a in range(m) for b in range(m) if W[a, b] != 0))
    surrogate["largest_gram_block"] = max(b.evaluator().matrix_rows() for b in prog.positive_semidefinite_constraints())
    options = SolverOptions()
    limit = float(settings.quartic_time_limit)
    if settings.quartic_solver == "csdp":
        solver = CsdpSolver()
    else:
        solver = ClarabelSolver()
        if limit > 0:
            options.SetOption(solver.solver_id(), "time_limit", limit)
    result = solver.Solve(prog, None, options)
    seconds = time.perf_counter() - start
    status = str(result.get_solution_result())
    if not result.is_success():
        # The solver's own status (Clarabel's MaxTime at the time limit) names why.
        details = result.get_solver_details()
        detail = getattr(details, "status", getattr(details, "return_code", None))
        why = f"{status}, {settings.quartic_solver} status {detail}" if detail is not None else status
        log(f"sos quartic: the SOS program failed ({why}, {seconds:.1f} s)")
        limit_note = f"; time limit {limit:g} s, verification.quartic_time_limit" if (
            settings.quartic_solver == "clarabel" and limit > 0) else ""
        return {"M": None, "reason": f"the SOS program for the quartic has no solution ({why}{limit_note})",
                "surrogate": surrogate, "status": why, "seconds": seconds, "solver": settings.quartic_solver}
    Mxi = result.GetSolution(M)
    Mxi = 0.5 * (Mxi + Mxi.T)
    # y(x) = D y(xi), D = diag(h_a; h_i h_j), so M in x is D^-1 M_xi D^-1.
    d = np.concatenate([h, [h[i] * h[j] for i, j in pairs]])
    Mx = Mxi / np.outer(d, d)
    Mx = 0.5 * (Mx + Mx.T)
    if np.linalg.eigvalsh(Mxi).min() <= 0:
        return {"M": None, "reason": "the SOS program's Gram matrix is not positive definite", "surrogate": surrogate,
                "status": status, "seconds": seconds, "solver": settings.quartic_solver}
    log(f"sos quartic: solved by {settings.quartic_solver} in {seconds:.1f} s (surrogate of degree {degree}, "
        f"rms error {rms:.3g} N)")
    return {"M": Mx, "reason": None, "surrogate": surrogate, "status": status, "seconds": seconds,
            "solver": settings.quartic_solver}
