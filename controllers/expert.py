"""Fuel-optimal landing expert: Drake MathematicalProgram + IPOPT, free final time.

Transcription (documented choice): trapezoidal direct collocation on N nodes with a
uniform step h = t_f / (N - 1), h a decision variable (free final time). The defect
constraints are built from the lander's own Drake system converted with
``ToSymbolic()`` and evaluated on the decision variables, so the OCP has no second copy
of the equations. The running cost sqrt(u.u + eps) is integrated with the same
trapezoid rule. Controls are piecewise linear between nodes (first-order hold), which
is the interpolation to replay them with.

Two backends solve the same program (``ExpertSettings.backend``):

- ``exact`` (the default): IPOPT with the exact Hessian of the Lagrangian, taken from the
  program's own expressions (:mod:`controllers.program_nlp`, through CasADi's IPOPT).
  Newton steps converge in tens of iterations, so the straight-line guess is the first one
  tried: a search for a better guess costs more than it saves.
- ``drake``: Drake's ``IpoptSolver`` (limited-memory Hessian; the exact Jacobian sparsity
  of the defects and costs is declared to it) or ``SnoptSolver``. Its iterations are
  many and expensive, so a good guess is the lever on speed: for a fixed t_f the
  point-mass problem is a convex SOCP (sqrt(u.u + eps) = ||[u; sqrt(eps)]||), solved by
  Clarabel in milliseconds; a short search over t_f gives the global optimum of the
  fixed-t_f problems, from which IPOPT polishes t_f and the rest. For the rigid body the
  same SOCP on the planar point mass, with the tilt limit as a linear cone on the thrust
  direction, gives the translational guess, and the attitude follows the thrust.

Every solution, from either backend, is validated by the same code (defects, bounds and
the terminal state, :func:`validate_solution`).
"""

from __future__ import annotations

import dataclasses
import math
import os
import tempfile
import time
from typing import Optional

import numpy as np
import pydrake.symbolic as sym
from pydrake.math import eq
from pydrake.solvers import (
    ClarabelSolver,
    IpoptSolver,
    MathematicalProgram,
    SnoptSolver,
    SolverOptions,
)

from controllers.program_nlp import expression_sparsity
from landers.errors import InputError, raise_first_bad
from landers.spec import LanderSpec, get_spec
from landers.systems import make_lander


SOLVERS = ("ipopt", "snopt")
BACKENDS = ("exact", "drake")
GUESSES = ("auto", "linear", "socp")


@dataclasses.dataclass
class ExpertSettings:
    """Settings of the fuel-optimal OCP and its solver."""

    nodes: int = 100
    """Collocation nodes N (>= 5)."""
    smoothing: float = 0.1
    """eps in the running cost sqrt(u.u + eps) [N^2]; the authors' 0.1."""
    t_final_min: float = 0.5
    """Lower bound on the free final time [s]."""
    t_final_max: float = 40.0
    """Upper bound on the free final time [s]."""
    tolerance: float = 1e-8
    """IPOPT tol and constr_viol_tol (IPOPT's default tol; Drake's default is 1.05e-10)."""
    max_iterations: int = 3000
    """IPOPT max_iter per attempt."""
    attempts: int = 4
    """Initial guesses tried before a problem is recorded as failed."""
    defect_tolerance: float = 1e-5
    """Validation: max |collocation defect| allowed [state units]."""
    bound_tolerance: float = 1e-6
    """Validation: max control-bound / tilt violation allowed [N, rad]."""
    terminal_tolerance: float = 1e-6
    """Validation: max |x(t_f) - 0| allowed [state units]."""
    t_final_grid: int = 7
    """Fixed-t_f SOCP evaluations in the coarse initial-guess search (0 disables)."""
    backend: str = "exact"
    """How the program is solved: "exact" (IPOPT with the exact Hessian, the program's
    expressions differentiated by CasADi: controllers.program_nlp) or "drake" (Drake's
    own solver interfaces, ``solver`` below). Both solve the same MathematicalProgram,
    with the same validation; benchmarks/expert.py times them in one run."""
    solver: str = "ipopt"
    """The NLP solver of the "drake" backend: "ipopt" (the authors' choice; Drake's
    interface runs IPOPT with a limited-memory Hessian) or "snopt" (in Drake's wheel; SQP
    with a quasi-Newton Hessian). The "exact" backend always runs IPOPT."""
    initial_guess: str = "auto"
    """The first initial guess: "linear" (states on the straight line to the target at
    hover thrust, t_f = 8 s), "socp" (the fixed-t_f convex problem searched over t_f, see
    the module docstring) or "auto" (linear for the exact backend, socp for drake). The
    other guesses follow while ``attempts`` last."""

    def validate(self, section: str = "expert") -> None:
        """Raises InputError naming the first bad field as ``section.field``."""
        raise_first_bad(section, self, [
            ("nodes", int(self.nodes) == self.nodes and self.nodes >= 5, "must be an integer >= 5"),
            ("smoothing", self.smoothing > 0 and math.isfinite(self.smoothing), "must be a finite eps > 0 N^2"),
            ("t_final_min", 0 < self.t_final_min < self.t_final_max, "must be > 0 s and below t_final_max"),
            ("t_final_max", math.isfinite(self.t_final_max), "must be finite [s]"),
            ("tolerance", self.tolerance > 0, "must be > 0"),
            ("max_iterations", self.max_iterations >= 1, "must be >= 1"),
            ("attempts", self.attempts >= 1, "must be >= 1"),
            ("defect_tolerance", self.defect_tolerance > 0, "must be > 0"),
            ("bound_tolerance", self.bound_tolerance >= 0, "must be >= 0"),
            ("terminal_tolerance", self.terminal_tolerance >= 0, "must be >= 0"),
            ("t_final_grid", self.t_final_grid >= 0, "must be >= 0 (0 disables the SOCP search)"),
            ("backend", self.backend in BACKENDS, f"must be one of {', '.join(BACKENDS)}"),
            ("solver", self.solver in SOLVERS and (self.backend == "drake" or self.solver == "ipopt"),
             f"must be one of {', '.join(SOLVERS)} (snopt only with backend: drake)"),
            ("initial_guess", self.initial_guess in GUESSES, f"must be one of {', '.join(GUESSES)}"),
        ])

    def first_guess(self) -> str:
        """The guess tried first ("linear" or "socp"), ``initial_guess`` resolved."""
        if self.initial_guess != "auto":
            return self.initial_guess
        return "linear" if self.backend == "exact" else "socp"


@dataclasses.dataclass
class ExpertSolution:
    """Result of one expert solve (a value: nothing is printed)."""

    lander: str
    x0: np.ndarray
    success: bool
    reason: str
    cost: float
    t_final: float
    times: np.ndarray  # [N] s
    states: np.ndarray  # [N, 6]
    controls: np.ndarray  # [N, n_u]
    iterations: int  # IPOPT iterations of the accepted (or last) attempt; -1: unknown (IPOPT's log unreadable, or SNOPT)
    total_iterations: int  # over all attempts whose count is known
    attempts: int
    solve_seconds: float  # wall time of the whole solve, guesses included
    max_defect: float
    max_bound_violation: float
    terminal_error: float
    guess: str

    def to_json(self) -> dict:
        return {
            "lander": self.lander,
            "x0": self.x0.tolist(),
            "success": bool(self.success),
            "reason": self.reason,
            "cost": float(self.cost),
            "t_final": float(self.t_final),
            "times": self.times.tolist(),
            "states": self.states.tolist(),
            "controls": self.controls.tolist(),
            "iterations": int(self.iterations),
            "total_iterations": int(self.total_iterations),
            "attempts": int(self.attempts),
            "solve_seconds": float(self.solve_seconds),
            "max_defect": float(self.max_defect),
            "max_bound_violation": float(self.max_bound_violation),
            "terminal_error": float(self.terminal_error),
            "guess": self.guess,
        }


def trapezoid_weights(nodes: int) -> np.ndarray:
    w = np.ones(nodes)
    w[0] = w[-1] = 0.5
    return w


def numeric_derivatives(spec: LanderSpec, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
    """f at each node, vectorised, from the same dynamics function as the Drake system."""
    cols = spec.derivatives(list(states.T), list(controls.T), spec.parameters, np)
    return np.stack([np.broadcast_to(np.asarray(c, float), states.shape[:1]) for c in cols], 1)


def trajectory_cost(spec: LanderSpec, times: np.ndarray, controls: np.ndarray, eps: float) -> float:
    c = np.sqrt(np.sum(controls**2, axis=1) + eps)
    return float(np.trapezoid(c, times))


def validate_solution(spec, states, controls, h, settings) -> tuple[float, float, float]:
    """(max defect, max bound violation, terminal error) of a trapezoid solution."""
    f = numeric_derivatives(spec, states, controls)
    defects = states[1:] - states[:-1] - 0.5 * h * (f[1:] + f[:-1])
    max_defect = float(np.max(np.abs(defects)))
    viol = max(
        float(np.max(spec.control_lower - controls)),
        float(np.max(controls - spec.control_upper)),
        0.0,
    )
    if spec.tilt_index is not None:
        viol = max(viol, float(np.max(np.abs(states[:, spec.tilt_index]) - spec.tilt_limit)))
    terminal = float(np.max(np.abs(states[-1] - spec.equilibrium)))
    return max_defect, viol, terminal


# ----------------------------------------------------------------------------- guesses
class FixedTimeSocp:
    """Fuel-optimal landing of a linear model x_dot = A x + B u + c at a fixed t_f (SOCP).

    Same trapezoid transcription and cost as the OCP; sqrt(u.u + eps) is the Lorentz
    cone ||[u; sqrt(eps)]|| <= s. Built once per initial state; ``cost(t_f)`` only
    updates the coefficients that depend on the step h, then calls Clarabel.

    Args:
        A, B, c: the linear model (n x n, n x m, n).
        x0: initial state (n); the target is x = 0.
        nodes, eps: as in ExpertSettings.
        u_lower, u_upper: per-axis thrust bounds [N] (or None).
        norm_max: bound on ||u|| [N] (or None).
        cone: (lateral index, vertical index, tan(max tilt)) for |u_lat| <= tan * u_vert.
    """

    def __init__(self, A, B, c, x0, nodes, eps, u_lower=None, u_upper=None, norm_max=None, cone=None):
        n, m = B.shape
        self.A, self.B, self.c, self.nodes, self.n, self.m = A, B, c, nodes, n, m
        prog = self.prog = MathematicalProgram()
        self.X = prog.NewContinuousVariables(nodes, n, "x")
        self.U = prog.NewContinuousVariables(nodes, m, "u")
        s = prog.NewContinuousVariables(nodes, "s")
        prog.AddBoundingBoxConstraint(x0, x0, self.X[0])
        prog.AddBoundingBoxConstraint(np.zeros(n), np.zeros(n), self.X[-1])
        self._dyn = []
        for k in range(nodes - 1):
            v = np.concatenate([self.X[k], self.X[k + 1], self.U[k], self.U[k + 1]])
            A_eq, b_eq = self._defect_matrix(1.0)
            self._dyn.append(prog.AddLinearEqualityConstraint(A_eq, b_eq, v))
        self._cost = prog.AddLinearCost(trapezoid_weights(nodes), 0.0, s)
        se = math.sqrt(eps)
        Acone = np.zeros((m + 2, m + 1))
        Acone[0, 0] = 1.0
        Acone[1:m + 1, 1:] = np.eye(m)
        bcone = np.zeros(m + 2)
        bcone[-1] = se
        for k in range(nodes):
            prog.AddLorentzConeConstraint(Acone, bcone, np.concatenate([[s[k]], self.U[k]]))
            if norm_max is not None:
                An = np.zeros((m + 1, m))
                An[1:] = np.eye(m)
                bn = np.zeros(m + 1)
                bn[0] = norm_max
                prog.AddLorentzConeConstraint(An, bn, self.U[k])
            if cone is not None:
                i_lat, i_vert, tan = cone
                row = np.zeros((2, m))
                row[0, i_lat], row[0, i_vert] = 1.0, -tan
                row[1, i_lat], row[1, i_vert] = -1.0, -tan
                prog.AddLinearConstraint(row, -np.inf * np.ones(2), np.zeros(2), self.U[k])
        if u_lower is not None:
            prog.AddBoundingBoxConstraint(np.tile(u_lower, nodes), np.tile(u_upper, nodes), self.U.flatten())
        self.solver = ClarabelSolver()
        self.evaluations = 0

    def _defect_matrix(self, h):
        I = np.eye(self.n)
        A_eq = np.hstack([-(I + 0.5 * h * self.A), I - 0.5 * h * self.A, -0.5 * h * self.B, -0.5 * h * self.B])
        return A_eq, h * self.c

    def solve(self, t_final):
        """(cost, X, U) at this t_final [s], or (inf, None, None) if infeasible."""
        h = t_final / (self.nodes - 1)
        A_eq, b_eq = self._defect_matrix(h)
        for b in self._dyn:
            b.evaluator().UpdateCoefficients(A_eq, b_eq)
        self._cost.evaluator().UpdateCoefficients(h * trapezoid_weights(self.nodes), 0.0)
        self.evaluations += 1
        result = self.solver.Solve(self.prog)
        if not result.is_success():
            return np.inf, None, None
        return float(result.get_optimal_cost()), result.GetSolution(self.X), result.GetSolution(self.U)

    def best_final_time(self, t_min, t_max, grid=7, xtol=0.01):
        """Minimises the fixed-t_f optimum over t_f: a log grid, then Brent in log t_f.

        Returns (cost, t_final, X, U), or None when no grid point is feasible.
        """
        from scipy.optimize import minimize_scalar

        ts = np.geomspace(t_min, t_max, grid)
        costs = [self.solve(t)[0] for t in ts]
        i = int(np.argmin(costs))
        if not np.isfinite(costs[i]):
            return None
        lo = math.log(ts[max(i - 1, 0)])
        hi = math.log(ts[min(i + 1, grid - 1)])
        res = minimize_scalar(
            lambda z: min(self.solve(math.exp(z))[0], 1e12), bounds=(lo, hi), method="bounded",
            options={"xatol": xtol},
        )
        t_best = math.exp(res.x) if res.fun < costs[i] else ts[i]
        cost, X, U = self.solve(t_best)
        return cost, t_best, X, U


def _affine_model(expert):
    """x_dot = A x + B u + c, read exactly off the lander system's symbolic derivatives.

    Raises ValueError when the dynamics are not affine (the rigid body)."""
    variables = np.concatenate([expert._xs, expert._us])
    for fi in expert._f:
        if not fi.is_polynomial() or sym.Polynomial(fi, sym.Variables(variables)).TotalDegree() > 1:
            raise ValueError("dynamics are not affine")
    M, c = sym.DecomposeAffineExpressions(expert._f, variables)
    n = len(expert._xs)
    return M[:, :n], M[:, n:], c


def _socp_guess(expert, x0):
    """(t_f, X, U) from the fixed-t_f SOCP searched over t_f, or None.

    Affine dynamics (the point mass) give the SOCP exactly. A lander with attitude gets
    the SOCP of its translational part, a point mass driven by a thrust vector T, with
    the tilt limit as a cone on T's direction; the attitude then follows T."""
    spec, s = expert.spec, expert.settings
    t_min, t_max = max(s.t_final_min, 0.5), min(s.t_final_max, 40.0)
    try:
        A, B, c = _affine_model(expert)
    except ValueError:
        return None if spec.attitude is None else _attitude_following_guess(expert, x0, t_min, t_max)
    socp = FixedTimeSocp(A, B, c, x0, s.nodes, s.smoothing, spec.control_lower, spec.control_upper)
    best = socp.best_final_time(t_min, t_max, grid=s.t_final_grid)
    if best is None:
        return None
    _, tf, X, U = best
    return tf, X, U


def _attitude_following_guess(expert, x0, t_min, t_max):
    """The translational SOCP (position and velocity states of ``spec``) with 10 % of the
    axial thrust and 20 % of the tilt left in reserve for attitude control; the tilt is
    set along the thrust vector and the lateral thrust from the tilt's second derivative."""
    spec, s, att = expert.spec, expert.settings, expert.spec.attitude
    p = spec.parameters
    pos, vel = list(spec.position_indices), list(spec.velocity_indices)
    k = len(pos)
    A = np.zeros((2 * k, 2 * k))
    A[:k, k:] = np.eye(k)
    B = np.zeros((2 * k, k))
    B[k:, :] = np.eye(k) / p.mass
    c = np.zeros(2 * k)
    c[-1] = -p.gravity  # the last translational axis is up
    z0 = x0[pos + vel]
    axial_max = spec.control_upper[att.axial_control_index]
    socp = FixedTimeSocp(A, B, c, z0, s.nodes, s.smoothing, norm_max=0.9 * axial_max,
                         cone=(0, k - 1, math.tan(0.8 * spec.tilt_limit)))
    best = socp.best_final_time(t_min, t_max, grid=s.t_final_grid)
    if best is None:
        return None
    _, tf, Z, T = best
    n = s.nodes
    t = np.linspace(0.0, tf, n)
    # Body axis along the axial thrust: [-sin phi, cos phi] in the (lateral, up) plane.
    phi = np.arctan2(-T[:, 0], np.maximum(T[:, -1], 1e-6))
    phi[0], phi[-1] = x0[spec.tilt_index], 0.0
    omega = np.gradient(phi, t)
    omega[0], omega[-1] = x0[att.rate_index], 0.0
    X = np.zeros((n, spec.num_states))
    X[:, pos + vel] = Z
    X[:, spec.tilt_index] = phi
    X[:, att.rate_index] = omega
    U = np.zeros((n, spec.num_controls))
    a, l = att.axial_control_index, att.lateral_control_index
    U[:, a] = np.clip(np.linalg.norm(T, axis=1), spec.control_lower[a], spec.control_upper[a])
    U[:, l] = np.clip(np.gradient(omega, t) / att.rate_gain, spec.control_lower[l], spec.control_upper[l])
    return tf, X, U


def _linear_guess(spec, x0, tf, nodes):
    s = np.linspace(0, 1, nodes)[:, None]
    X = (1 - s) * x0[None, :] + s * spec.equilibrium[None, :]
    U = np.tile(spec.hover_thrust, (nodes, 1))
    return tf, X, U


# ----------------------------------------------------------------------------- OCP
class FuelOptimalExpert:
    """Builds and solves the free-final-time fuel-optimal landing OCP for one lander.

    The symbolic dynamics are taken once from the lander system (``ToSymbolic()``), and
    the program is built once from them; a solve changes only the bounds of the initial
    state (and, for the exact backend, its NLP is made once, at the first solve).
    """

    def __init__(self, lander: str, settings: Optional[ExpertSettings] = None, parameters=None):
        self.settings = settings or ExpertSettings()
        self.settings.validate()
        self.spec = get_spec(lander, parameters)
        self.system = make_lander(self.spec.name, self.spec.parameters)
        symbolic = self.system.ToSymbolic()
        context = symbolic.CreateDefaultContext()
        self._xs = np.array([sym.Variable(f"x{i}") for i in range(self.spec.num_states)])
        self._us = np.array([sym.Variable(f"u{i}") for i in range(self.spec.num_controls)])
        context.SetContinuousState(self._xs)
        symbolic.get_input_port(0).FixValue(context, self._us)
        self._f = symbolic.EvalTimeDerivatives(context).CopyToVector()
        self.prog, self._X, self._U, self._H, self._initial_state = self._build()
        self._nlps = {}  # exact backend: {warm: ProgramNlp}, made at first use

    def _f_at(self, x_vars, u_vars):
        env = {v: e for v, e in zip(self._xs, x_vars)}
        env.update({v: e for v, e in zip(self._us, u_vars)})
        return np.array([fi.Substitute(env) for fi in self._f])

    def _build(self):
        """(prog, X, U, H, the initial state's bounding box) with x(0) = 0 until a solve
        sets it."""
        s, spec, n = self.settings, self.spec, self.settings.nodes
        prog = MathematicalProgram()
        X = prog.NewContinuousVariables(n, spec.num_states, "x")
        U = prog.NewContinuousVariables(n, spec.num_controls, "u")
        # One step variable per interval, chained equal. A single shared h would be a
        # dense column in the KKT matrix, and SPRAL's ordering then fills the factor
        # completely (docs/expert.md).
        H = prog.NewContinuousVariables(n - 1, "h")
        prog.AddBoundingBoxConstraint(
            s.t_final_min / (n - 1) * np.ones(n - 1), s.t_final_max / (n - 1) * np.ones(n - 1), H
        )
        for k in range(n - 2):
            prog.AddLinearEqualityConstraint(np.array([[1.0, -1.0]]), np.zeros(1), H[k:k + 2])
        initial = prog.AddBoundingBoxConstraint(np.zeros(spec.num_states), np.zeros(spec.num_states), X[0])
        prog.AddBoundingBoxConstraint(spec.equilibrium, spec.equilibrium, X[-1])
        prog.AddBoundingBoxConstraint(
            np.tile(spec.control_lower, n), np.tile(spec.control_upper, n), U.flatten()
        )
        if spec.tilt_index is not None:
            prog.AddBoundingBoxConstraint(
                -spec.tilt_limit * np.ones(n), spec.tilt_limit * np.ones(n), X[:, spec.tilt_index]
            )
        # numpy checks the floating-point flags after each operation on these object
        # arrays of symbolic Expressions, and Drake's symbolic arithmetic leaves the
        # "invalid" flag set: the warnings name no number of ours (nothing is evaluated).
        with np.errstate(invalid="ignore"):
            F = [self._f_at(X[k], U[k]) for k in range(n)]
            defects = [X[k + 1] - X[k] - 0.5 * H[k] * (F[k] + F[k + 1]) for k in range(n - 1)]
            # Trapezoid cost: sum_k h_k (c_k + c_{k+1}) / 2, c_k = sqrt(u_k.u_k + eps).
            c = [sym.sqrt(U[k].dot(U[k]) + s.smoothing) for k in range(n)]
        for defect in defects:
            with np.errstate(invalid="ignore"):  # eq() is numpy-vectorised over Expressions too
                binding = prog.AddConstraint(eq(defect, 0))
            binding.evaluator().SetGradientSparsityPattern(expression_sparsity(binding))
        for k in range(n - 1):
            binding = prog.AddCost(0.5 * H[k] * (c[k] + c[k + 1]))
            binding.evaluator().SetGradientSparsityPattern(expression_sparsity(binding))
        return prog, X, U, H, initial

    def _guesses(self, x0):
        """(name, thunk) per initial guess, in the order tried; a thunk gives (t_f, X, U),
        or None when the guess does not exist (an infeasible SOCP)."""
        s, spec, n = self.settings, self.spec, self.settings.nodes
        tf_mid = math.sqrt(s.t_final_min * s.t_final_max)
        linear = []
        for tf in (8.0, 15.0, tf_mid, 4.0):
            tf = min(max(tf, s.t_final_min), s.t_final_max)
            linear.append((f"linear(tf={tf:g})", lambda tf=tf: _linear_guess(spec, x0, tf, n)))
        socp = ("socp", lambda: _socp_guess(self, x0))
        return [linear[0], socp] + linear[1:] if s.first_guess() == "linear" else [socp] + linear

    def _nlp(self, warm: bool):
        if warm not in self._nlps:
            from controllers.program_nlp import ProgramNlp

            self._nlps[warm] = ProgramNlp(self.prog, _exact_ipopt_options(self.settings, warm))
        return self._nlps[warm]

    def solve(self, x0) -> ExpertSolution:
        """Solves the OCP from x0 (6 floats), trying several initial guesses."""
        spec, s, n = self.spec, self.settings, self.settings.nodes
        x0 = np.asarray(x0, dtype=float).reshape(-1)
        if x0.shape != (spec.num_states,):
            raise InputError(f"x0 must have {spec.num_states} entries for {spec.name}, got {x0.size}")
        if not np.all(np.isfinite(x0)):
            raise InputError(f"x0 must be finite, got {x0.tolist()}")
        if spec.tilt_index is not None and abs(x0[spec.tilt_index]) > spec.tilt_limit:
            raise InputError(
                f"x0 tilt |{x0[spec.tilt_index]:.4f}| rad exceeds the limit {spec.tilt_limit:.4f} rad"
            )
        start = time.perf_counter()
        prog, X, U, h = self.prog, self._X, self._U, self._H
        self._initial_state.evaluator().set_bounds(x0, x0)
        if s.backend == "drake":
            solver = IpoptSolver() if s.solver == "ipopt" else SnoptSolver()
        total_iters = 0
        attempt = 0
        last = None
        for name, make in self._guesses(x0):
            if attempt >= s.attempts:
                break
            guess = make()
            if guess is None:
                continue
            attempt += 1
            tf, Xg, Ug = guess
            prog.SetInitialGuess(X, Xg)
            prog.SetInitialGuess(U, Ug)
            prog.SetInitialGuess(h, np.full(n - 1, tf / (n - 1)))
            warm = name == "socp"
            if s.backend == "exact":
                out = self._nlp(warm).solve(prog.GetInitialGuess(prog.decision_variables()))
                iters, ok = out.iterations, out.success
                reason = "ok" if ok else f"IPOPT: {out.status}"
                solution = out.x
                Xs = solution[prog.FindDecisionVariableIndices(X.flatten())].reshape(X.shape)
                Us = solution[prog.FindDecisionVariableIndices(U.flatten())].reshape(U.shape)
                hs = float(np.mean(solution[prog.FindDecisionVariableIndices(h)]))
            else:
                if s.solver == "ipopt":
                    options, log_path = _ipopt_options(solver, s, warm=warm)
                    try:
                        result = solver.Solve(prog, None, options)
                        iters = _read_iterations(log_path)
                    finally:
                        if os.path.exists(log_path):
                            os.remove(log_path)
                else:  # SNOPT reports no iteration count through Drake: -1, unknown
                    result, iters = solver.Solve(prog, None, _snopt_options(s)), -1
                ok = result.is_success()
                reason = "ok"
                if not ok:
                    details = result.get_solver_details()
                    reason = (f"IPOPT: {details.ConvertStatusToString()}" if s.solver == "ipopt"
                              else f"SNOPT: info {details.info}")
                Xs, Us, hs = result.GetSolution(X), result.GetSolution(U), float(np.mean(result.GetSolution(h)))
            total_iters += max(iters, 0)  # an unknown count (-1) is not summed
            times = np.arange(n) * hs
            defect, viol, term = validate_solution(spec, Xs, Us, hs, s)
            if not ok:  # the solver's own failure (reason says which)
                pass
            elif defect > s.defect_tolerance:
                ok, reason = False, f"max defect {defect:.2e} > {s.defect_tolerance:.0e}"
            elif viol > s.bound_tolerance:
                ok, reason = False, f"bound violation {viol:.2e} > {s.bound_tolerance:.0e}"
            elif term > s.terminal_tolerance:
                ok, reason = False, f"terminal error {term:.2e} > {s.terminal_tolerance:.0e}"
            last = ExpertSolution(
                lander=spec.name, x0=x0, success=ok, reason=reason,
                cost=trajectory_cost(spec, times, Us, s.smoothing), t_final=hs * (n - 1),
                times=times, states=Xs, controls=Us, iterations=iters,
                total_iterations=total_iters, attempts=attempt, solve_seconds=0.0,
                max_defect=defect, max_bound_violation=viol, terminal_error=term, guess=name,
            )
            if ok:
                break
        last.solve_seconds = time.perf_counter() - start
        return last


def _ipopt_tolerances(s: ExpertSettings, warm: bool) -> dict:
    """The IPOPT options both backends set (names as IPOPT spells them)."""
    options = {"tol": s.tolerance, "constr_viol_tol": s.tolerance, "acceptable_tol": 1e-6,
               "acceptable_constr_viol_tol": 1e-6, "dual_inf_tol": 1.0, "compl_inf_tol": 1e-4,
               "max_iter": int(s.max_iterations)}
    if warm:
        # Start near the guess: a small barrier and bound push keep IPOPT from
        # first pushing a near-optimal guess far from its active bounds.
        options.update({"mu_init": 1e-4, "bound_push": 1e-6, "bound_frac": 1e-6})
    return options


def _exact_ipopt_options(s: ExpertSettings, warm: bool) -> dict:
    """CasADi's IPOPT: the shared tolerances, MUMPS (the linear solver it bundles)."""
    return {**_ipopt_tolerances(s, warm), "linear_solver": "mumps"}


def _ipopt_options(solver, s: ExpertSettings, warm: bool = False):
    options = SolverOptions()
    sid = solver.solver_id()
    fd, path = tempfile.mkstemp(prefix="pinpoint_ipopt_", suffix=".txt")
    os.close(fd)
    for name, value in _ipopt_tolerances(s, warm).items():
        options.SetOption(sid, name, value)
    # SPRAL's default MC64-style scaling and supernode amalgamation make each iteration
    # several times slower on these banded KKT systems.
    options.SetOption(sid, "spral_scaling", "none")
    options.SetOption(sid, "spral_nemin", 8)
    options.SetOption(sid, "print_level", 0)
    options.SetOption(sid, "output_file", path)
    options.SetOption(sid, "file_print_level", 3)
    return options, path


def _snopt_options(s: ExpertSettings) -> SolverOptions:
    """SNOPT at the same tolerance as IPOPT: ``tolerance`` on optimality and on the
    constraints (every solution is validated afterwards either way)."""
    options = SolverOptions()
    sid = SnoptSolver.id()
    options.SetOption(sid, "Major optimality tolerance", s.tolerance)
    options.SetOption(sid, "Major feasibility tolerance", s.tolerance)
    options.SetOption(sid, "Major iterations limit", int(s.max_iterations))
    options.SetOption(sid, "Iterations limit", 100 * int(s.max_iterations))
    return options


def _read_iterations(path: str) -> int:
    """IPOPT's iteration count from its output file; -1 when the file holds none."""
    try:
        with open(path) as f:
            for line in f:
                if line.startswith("Number of Iterations"):
                    return int(line.split(":")[1])
    except OSError:
        pass
    return -1


def replay_open_loop(solution: ExpertSolution, parameters=None, accuracy: float = 1e-10) -> np.ndarray:
    """Replays the expert's controls (first-order hold, as transcribed) through the
    lander's Drake system in Drake's Simulator; returns the states at the node times."""
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import TrajectorySource
    from pydrake.trajectories import PiecewisePolynomial

    builder = DiagramBuilder()
    lander = builder.AddNamedSystem("lander", make_lander(solution.lander, parameters))
    source = builder.AddNamedSystem(
        "expert_controls",
        TrajectorySource(PiecewisePolynomial.FirstOrderHold(solution.times, solution.controls.T)),
    )
    builder.Connect(source.get_output_port(), lander.GetInputPort("thrust"))
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    lander.GetMyMutableContextFromRoot(context).SetContinuousState(solution.x0)
    simulator.get_mutable_integrator().set_target_accuracy(accuracy)
    out = [solution.x0.copy()]
    for t in solution.times[1:]:
        simulator.AdvanceTo(float(t))
        out.append(lander.GetMyContextFromRoot(context).get_continuous_state_vector().CopyToVector())
    return np.array(out)
