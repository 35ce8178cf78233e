"""A Drake MathematicalProgram solved by IPOPT with exact second derivatives.

Drake's ``IpoptSolver`` always runs IPOPT with a limited-memory quasi-Newton Hessian
(it implements no ``eval_h``), and its symbolic ``ExpressionConstraint`` s declare no
Jacobian sparsity. On the expert's collocation program that costs hundreds of
iterations per solve. This module keeps the ``MathematicalProgram`` as the single
definition of the problem and hands it to IPOPT with exact derivatives:

- the decision variables, costs, constraints and bounds are read from the program's
  bindings (generic expression costs and constraints, linear and quadratic costs, linear
  (equality) constraints, bounding boxes; any other binding is refused by name);
- the costs' and constraints' own symbolic expressions are written once, term by term,
  as one CasADi expression graph (:func:`to_casadi`), from which CasADi takes the
  sparse Jacobian and the exact Hessian of the Lagrangian;
- IPOPT is CasADi's (``casadi`` on PyPI bundles IPOPT 3.14 with MUMPS), run with
  ``hessian_approximation exact``.

The NLP is built once per program; a solve re-reads only the bounds (the initial state
of a landing is a bounding box), so one :class:`ProgramNlp` serves every solve of a
campaign worker.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Optional

import numpy as np

from landers.errors import InputError

_CASADI_MISSING = ("expert.backend 'exact' needs the casadi package (IPOPT with exact Hessians): "
                   "install it with .ci/setup-env or 'pip install casadi', or set expert.backend: drake")


def require_casadi():
    """The casadi module, or InputError saying how to install it."""
    try:
        import casadi
    except ImportError:
        raise InputError(_CASADI_MISSING) from None
    return casadi


def to_casadi(expression, variables: dict):
    """A pydrake.symbolic Expression as a CasADi SX expression.

    ``variables`` maps each Drake variable's id to its SX symbol. Raises TypeError for a
    kind of term with no CasADi counterpart here (a program this module cannot solve)."""
    import pydrake.symbolic as sym

    ca = require_casadi()
    K = sym.ExpressionKind

    def add(*args):
        out = args[0]
        for a in args[1:]:
            out = out + a
        return out

    def mul(*args):
        out = args[0]
        for a in args[1:]:
            out = out * a
        return out

    table = {K.Add: add, K.Mul: mul, K.Div: lambda a, b: a / b, K.Pow: lambda a, b: a ** b,
             K.Sqrt: ca.sqrt, K.Exp: ca.exp, K.Log: ca.log, K.Abs: ca.fabs, K.Sin: ca.sin, K.Cos: ca.cos,
             K.Tan: ca.tan, K.Tanh: ca.tanh, K.Atan2: ca.atan2, K.Min: ca.fmin, K.Max: ca.fmax}

    def walk(e):
        if isinstance(e, (float, int)):
            return float(e)
        if isinstance(e, sym.Variable):
            return variables[e.get_id()]
        kind = e.get_kind()
        if kind == K.Constant:
            return float(e.Evaluate())
        if kind == K.Var:
            return variables[e.Unapply()[1][0].get_id()]
        fn = table.get(kind)
        if fn is None:
            raise TypeError(f"no CasADi counterpart for a {kind} term in {e}")
        return fn(*[walk(a) for a in e.Unapply()[1]])

    return walk(expression)


@dataclasses.dataclass
class NlpResult:
    """One IPOPT solve (a value: nothing is printed)."""

    success: bool
    status: str  # IPOPT's return status, e.g. "Solve_Succeeded"
    iterations: int
    cost: float
    x: np.ndarray  # the decision variables, in the program's order
    multipliers: np.ndarray  # of the constraint rows, in this NLP's order
    bound_multipliers: np.ndarray  # of the variable bounds
    seconds: float


class ProgramNlp:
    """The program's costs and constraints as one CasADi NLP, solved by IPOPT with the
    exact Hessian.

    Args:
        prog: the MathematicalProgram (kept: each solve reads its current bounds).
        ipopt_options: IPOPT options (name -> value) for every solve.
    """

    SUPPORTED = ("generic_costs", "linear_costs", "quadratic_costs", "generic_constraints",
                 "linear_equality_constraints", "linear_constraints", "bounding_box_constraints")

    def __init__(self, prog, ipopt_options: Optional[dict] = None):
        ca = require_casadi()
        self.prog = prog
        self._check_supported(prog)
        n = prog.num_vars()
        x = ca.SX.sym("x", n)
        symbols = {v.get_id(): x[i] for i, v in enumerate(prog.decision_variables())}
        cost = 0
        for b in prog.generic_costs():
            cost = cost + to_casadi(b.evaluator().expression(), symbols)
        for b in prog.linear_costs():
            xi = ca.vertcat(*[x[j] for j in self._indices(b)])
            cost = cost + ca.dot(ca.DM(b.evaluator().a()), xi) + float(b.evaluator().b())
        for b in prog.quadratic_costs():
            xi = ca.vertcat(*[x[j] for j in self._indices(b)])
            ev = b.evaluator()
            cost = cost + 0.5 * ca.bilin(ca.DM(ev.Q()), xi, xi) + ca.dot(ca.DM(ev.b()), xi) + float(ev.c())
        rows = []
        self._constraints = list(prog.generic_constraints())
        for b in self._constraints:
            rows += [to_casadi(e, symbols) for e in b.evaluator().expressions()]
        self._linear = list(prog.linear_equality_constraints()) + list(prog.linear_constraints())
        for b in self._linear:
            A = b.evaluator().GetDenseA()
            xi = ca.vertcat(*[x[j] for j in self._indices(b)])
            rows += [ca.dot(ca.DM(A[r]), xi) for r in range(A.shape[0])]
        self.num_rows = len(rows)
        self.row_bindings = self._constraints + self._linear
        """The bindings whose rows the NLP's constraint vector holds, in its order."""
        self._shape = self._structure(prog)
        self._evaluate = ca.Function("program", [x], [cost, ca.vertcat(*rows)])
        options = {"hessian_approximation": "exact", "print_level": 0, "sb": "yes"}
        options.update(ipopt_options or {})
        self._solver = ca.nlpsol("program", "ipopt", {"x": x, "f": cost, "g": ca.vertcat(*rows)},
                                 {"print_time": False, "ipopt": options})

    def _check_supported(self, prog) -> None:
        known = sum(len(getattr(prog, name)()) for name in self.SUPPORTED)
        total = len(prog.GetAllCosts()) + len(prog.GetAllConstraints())
        if known != total:
            raise TypeError(f"ProgramNlp reads only {', '.join(self.SUPPORTED)}; this program has "
                            f"{total - known} other bindings")

    def _indices(self, binding) -> list:
        return [self.prog.FindDecisionVariableIndex(v) for v in binding.variables()]

    @staticmethod
    def _structure(prog) -> tuple:
        return tuple(len(getattr(prog, name)()) for name in ProgramNlp.SUPPORTED)

    def bounds(self) -> tuple:
        """(lbx, ubx, lbg, ubg): the program's current variable and row bounds."""
        prog = self.prog
        if self._structure(prog) != self._shape:
            raise RuntimeError("the program gained or lost bindings after its NLP was built")
        n = prog.num_vars()
        lbx, ubx = np.full(n, -np.inf), np.full(n, np.inf)
        for b in prog.bounding_box_constraints():
            idx = self._indices(b)
            lbx[idx] = np.maximum(lbx[idx], b.evaluator().lower_bound())
            ubx[idx] = np.minimum(ubx[idx], b.evaluator().upper_bound())
        lbg = np.concatenate([b.evaluator().lower_bound() for b in self.row_bindings])
        ubg = np.concatenate([b.evaluator().upper_bound() for b in self.row_bindings])
        return lbx, ubx, lbg, ubg

    def evaluate(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        """(cost, constraint rows) of the NLP at the program's variables ``x``."""
        f, g = self._evaluate(np.asarray(x, float))
        return float(f), np.asarray(g).reshape(-1)

    def solve(self, initial_guess: np.ndarray, multipliers: Optional[np.ndarray] = None,
              bound_multipliers: Optional[np.ndarray] = None) -> NlpResult:
        """IPOPT from ``initial_guess`` (the program's variables, in its order), and from
        the multipliers of an earlier solve when given (IPOPT's warm start needs
        ``warm_start_init_point yes`` among the options to use them)."""
        lbx, ubx, lbg, ubg = self.bounds()
        args = {"x0": np.asarray(initial_guess, float), "lbx": lbx, "ubx": ubx, "lbg": lbg, "ubg": ubg}
        if multipliers is not None:
            args["lam_g0"] = multipliers
        if bound_multipliers is not None:
            args["lam_x0"] = bound_multipliers
        start = time.perf_counter()
        out = self._solver(**args)
        seconds = time.perf_counter() - start
        stats = self._solver.stats()
        return NlpResult(success=bool(stats["success"]), status=str(stats["return_status"]),
                         iterations=int(stats.get("iter_count", -1)), cost=float(out["f"]),
                         x=np.asarray(out["x"]).reshape(-1), multipliers=np.asarray(out["lam_g"]).reshape(-1),
                         bound_multipliers=np.asarray(out["lam_x"]).reshape(-1), seconds=seconds)


def expression_sparsity(binding) -> list:
    """(row, column) pairs where the binding's expressions depend on its variables: the
    Jacobian pattern a generic constraint or cost can declare to Drake's solvers
    (``SetGradientSparsityPattern``), which otherwise take its blocks as dense."""
    ev = binding.evaluator()
    expressions = ev.expressions() if hasattr(ev, "expressions") else [ev.expression()]
    variables = list(binding.variables())
    pattern = []
    for i, e in enumerate(expressions):
        used = e.GetVariables()
        pattern += [(i, j) for j, v in enumerate(variables) if used.include(v)]
    return pattern
