import numpy as np
import pytest

from controllers.expert import ExpertSettings, FuelOptimalExpert, replay_open_loop

X0 = {
    "point-mass": np.array([3.0, -2.0, 12.0, 0.5, -0.4, -0.8]),
    "rigid-body": np.array([-2.5, 15.0, 0.2, 0.6, -0.5, 0.3]),
}


@pytest.fixture(scope="module")
def solutions():
    return {name: FuelOptimalExpert(name).solve(x0) for name, x0 in X0.items()}


@pytest.mark.parametrize("name", list(X0))
def test_solution_is_validated(solutions, name):
    sol = solutions[name]
    assert sol.success, sol.reason
    assert sol.states.shape == (100, 6)
    assert sol.max_defect < 1e-6 and sol.terminal_error < 1e-6 and sol.max_bound_violation < 1e-6
    np.testing.assert_allclose(sol.states[0], X0[name])
    assert sol.t_final > 0 and sol.iterations > 0


@pytest.mark.parametrize("name,tolerance", [("point-mass", 0.05), ("rigid-body", 0.2)])
def test_open_loop_replay_in_drake_simulator_lands(solutions, name, tolerance):
    states = replay_open_loop(solutions[name])
    pos = [0, 1, 2] if name == "point-mass" else [0, 1]
    assert np.linalg.norm(states[-1, pos]) < tolerance


@pytest.mark.parametrize("name", list(X0))
def test_cost_matches_high_resolution_solution(solutions, name):
    """Twice the nodes: the trapezoid rule's O(h^2) error shrinks fourfold, so the default
    grid's cost lies within 3/4 of its own error of the finer one's (measured: 1e-4 point
    mass, 4e-4 rigid body; 400 nodes moved neither by more than 1.3e-4 more)."""
    fine = FuelOptimalExpert(name, ExpertSettings(nodes=200)).solve(X0[name])
    assert fine.success, fine.reason
    assert abs(fine.cost - solutions[name].cost) / fine.cost < 2e-3


def test_point_mass_matches_global_socp_optimum(solutions):
    """At the expert's t_f the fixed-time problem is a convex SOCP: IPOPT must match it."""
    from controllers.expert import FixedTimeSocp, _affine_model

    expert = FuelOptimalExpert("point-mass")
    A, B, c = _affine_model(expert)
    socp = FixedTimeSocp(A, B, c, X0["point-mass"], 100, 0.1, expert.spec.control_lower, expert.spec.control_upper)
    cost, _, _ = socp.solve(solutions["point-mass"].t_final)
    assert abs(cost - solutions["point-mass"].cost) / cost < 1e-4


def test_bad_settings_name_the_field():
    from landers.errors import InputError

    with pytest.raises(InputError, match="expert.nodes"):
        FuelOptimalExpert("point-mass", ExpertSettings(nodes=2))
    with pytest.raises(InputError, match="x0 must have 6"):
        FuelOptimalExpert("point-mass").solve([1, 2, 3])
    with pytest.raises(InputError, match="tilt"):
        FuelOptimalExpert("rigid-body").solve([0, 10, 1.2, 0, 0, 0])
    with pytest.raises(InputError, match="expert.solver must be one of ipopt, snopt"):
        FuelOptimalExpert("point-mass", ExpertSettings(backend="drake", solver="mosek"))
    with pytest.raises(InputError, match=r"expert.solver .*snopt only with backend: drake"):
        FuelOptimalExpert("point-mass", ExpertSettings(solver="snopt"))
    with pytest.raises(InputError, match="expert.backend must be one of exact, drake"):
        FuelOptimalExpert("point-mass", ExpertSettings(backend="casadi"))
    with pytest.raises(InputError, match="expert.initial_guess must be one of"):
        FuelOptimalExpert("point-mass", ExpertSettings(initial_guess="zero"))


def test_exact_backend_without_casadi_says_how_to_install_it(monkeypatch):
    import sys

    from landers.errors import InputError

    monkeypatch.setitem(sys.modules, "casadi", None)  # import casadi now raises ImportError
    with pytest.raises(InputError, match="expert.backend 'exact' needs the casadi package"):
        FuelOptimalExpert("point-mass", ExpertSettings(nodes=10)).solve(X0["point-mass"])


@pytest.mark.parametrize("name", list(X0))
def test_exact_nlp_evaluates_the_program_itself(name):
    """The NLP handed to IPOPT is the MathematicalProgram: at random points its cost and
    every constraint row equal what Drake's own bindings evaluate to (1e-12 relative)."""
    from controllers.program_nlp import ProgramNlp

    prog = FuelOptimalExpert(name, ExpertSettings(nodes=12)).prog
    nlp = ProgramNlp(prog)
    rng = np.random.default_rng(3)

    def drake_eval(binding, z):
        return binding.evaluator().Eval(z[prog.FindDecisionVariableIndices(binding.variables())])

    for _ in range(3):
        z = rng.normal(size=prog.num_vars())
        cost, rows = nlp.evaluate(z)
        np.testing.assert_allclose(cost, sum(float(drake_eval(b, z)[0]) for b in prog.GetAllCosts()), rtol=1e-12)
        np.testing.assert_allclose(rows, np.concatenate([drake_eval(b, z) for b in nlp.row_bindings]),
                                   rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name", list(X0))
def test_both_backends_solve_to_the_same_optimum(solutions, name):
    """Drake's IpoptSolver (limited-memory Hessian, SOCP guess) and the exact-Hessian
    backend (linear guess): the same program, so the same cost to 1e-6, the same final
    time, and the same validation passed."""
    drake = FuelOptimalExpert(name, ExpertSettings(backend="drake")).solve(X0[name])
    exact = solutions[name]
    assert drake.success and exact.success, (drake.reason, exact.reason)
    assert drake.guess == "socp" and exact.guess.startswith("linear")
    assert abs(drake.cost - exact.cost) / exact.cost < 1e-6
    assert abs(drake.t_final - exact.t_final) < 1e-3
    for sol in (drake, exact):
        assert sol.max_defect < 1e-6 and sol.terminal_error < 1e-6 and sol.max_bound_violation < 1e-6
    assert exact.iterations < drake.iterations


def test_symmetry_image_of_expert_solution_is_the_expert_solution(solutions):
    """The data augmentation rests on this: g maps the optimal trajectory from x0 onto the
    optimal trajectory from g x0 (point mass, swap x-y with a mirror)."""
    from landers import get_spec

    spec = get_spec("point-mass")
    g = next(s for s in spec.symmetries if s.name == "swap x-y mirror x")
    sol = solutions["point-mass"]
    image = FuelOptimalExpert("point-mass").solve(g.states(X0["point-mass"]))
    assert image.success, image.reason
    assert abs(image.cost - sol.cost) / sol.cost < 1e-5
    assert abs(image.t_final - sol.t_final) < 1e-3
    np.testing.assert_allclose(image.states, g.states(sol.states), atol=1e-2)
    np.testing.assert_allclose(image.controls, g.controls(sol.controls), atol=0.2)


@pytest.mark.parametrize("name", list(X0))
def test_snopt_solves_the_same_program_to_the_same_optimum(solutions, name):
    """The same program, guesses and validation with SNOPT: the same optimum as IPOPT's."""
    sol = FuelOptimalExpert(name, ExpertSettings(backend="drake", solver="snopt")).solve(X0[name])
    assert sol.success, sol.reason
    assert sol.iterations == -1  # Drake reports no SNOPT iteration count
    assert sol.max_defect < 1e-6 and sol.terminal_error < 1e-6 and sol.max_bound_violation < 1e-6
    assert abs(sol.cost - solutions[name].cost) / solutions[name].cost < 1e-5
    assert abs(sol.t_final - solutions[name].t_final) < 1e-2
