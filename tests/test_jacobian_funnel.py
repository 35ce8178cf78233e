"""The Jacobian funnel (certification/verification/jacobian.py): its exact definiteness
test, its Jacobian enclosures against autograd at sampled states, its dynamics Jacobian
against Drake's linearisation, and what it proves against simulated landings."""

import numpy as np
import pytest
import torch
from conftest import fit_to_law

from certification.lyapunov import QuadraticLyapunov
from certification.verification.graph import CandidateGraph, ClosedLoopBounds
from certification.verification.jacobian import (JacobianSettings, closed_loop_jacobian_form,
                                                 closed_loop_jacobian_hull, dynamics_jacobian,
                                                 positive_definite_exact, prove_jacobian_funnel)
from certification.verification.lander import tolerance_half_widths
from controllers.policy import PolicyNetwork
from controllers.terminal_law import TerminalLaw, TerminalLawSettings, linearized_lander
from landers.spec import LandingTolerances, point_mass_spec, rigid_body_spec
from landers.torch_twin import torch_dynamics


def test_exact_definiteness_reads_the_float_matrix_exactly():
    assert not positive_definite_exact(np.array([[1.0, 1.0], [1.0, 1.0]]))  # singular
    assert positive_definite_exact(np.array([[1.0, 1.0], [1.0, 1.0 + 2.0 ** -52]]))  # det = 2^-52 > 0
    assert not positive_definite_exact(np.array([[1.0, 0.0], [0.0, -1e-300]]))
    rng = np.random.default_rng(0)
    for _ in range(300):
        n = int(rng.integers(1, 7))
        A = rng.normal(size=(n, n))
        M = A @ A.T - rng.uniform(0, 1.5) * np.eye(n)
        M = 0.5 * (M + M.T)
        lam = np.linalg.eigvalsh(M).min()
        if abs(lam) > 1e-8:
            assert positive_definite_exact(M) == (lam > 0)


def test_the_definiteness_condition_holds_at_every_vertex_of_the_set_it_passes():
    """condition_holds against samples: wherever it proves S J + J^T S + 2 alpha S < 0 for
    every J = Jc + sum_d G_d s_d + Delta (|s_d| <= 1, |Delta| <= Jr), the largest
    eigenvalue (convex in J, so largest at a vertex) is negative at random vertices; and a
    planted J in the set that breaks the condition is refused."""
    from certification.verification.jacobian import condition_holds

    rng = np.random.default_rng(4)
    n, d, cases, passed = 3, 2, 400, 0
    A = rng.normal(size=(cases, n, n))
    S = np.eye(n) + 0.3 * (A[0] @ A[0].T)
    Jc = -2.0 * np.eye(n)[None] + 0.5 * rng.normal(size=(cases, n, n))
    scale = rng.uniform(0.0, 1.0, (cases, 1, 1))
    Jr = scale * rng.uniform(0, 1, (cases, n, n))
    G = scale[:, None] * rng.normal(size=(cases, d, n, n))
    ok = condition_holds(S, 0.1, Jc, Jr, G=G)
    for k in np.nonzero(ok)[0]:
        passed += 1
        for _ in range(200):
            J = (Jc[k] + np.einsum("d,dij->ij", rng.choice([-1.0, 1.0], d), G[k])
                 + rng.choice([-1.0, 1.0], (n, n)) * Jr[k])
            assert np.linalg.eigvalsh(S @ J + J.T @ S + 0.2 * S).max() < 0
    assert 20 < passed < cases  # both outcomes occur
    planted = np.zeros((1, n, n))
    planted[0, 0, 0] = 2.5  # J = Jc + Delta with Jc = -2 I: +0.5 on the first axis
    assert not condition_holds(np.eye(n), 0.0, -2.0 * np.eye(n)[None], planted)[0]
    assert not condition_holds(np.eye(n), 0.0, -2.0 * np.eye(n)[None], np.zeros((1, n, n)),
                               G=planted[:, None])[0]
    assert condition_holds(np.eye(n), 0.0, -2.0 * np.eye(n)[None], 0.2 * np.ones((1, n, n)))[0]


def _bounds(policy, P):
    return ClosedLoopBounds(CandidateGraph(QuadraticLyapunov(P, 6)), policy, policy.spec,
                            torch.eye(6, dtype=torch.float64))


def _true_jacobian(bounds, x):
    spec = bounds.spec
    return torch.autograd.functional.jacobian(
        lambda y: torch_dynamics(spec, y[None], bounds.policy64.clipped(y[None]))[0], x)


@pytest.mark.parametrize("make_spec", [point_mass_spec, rigid_body_spec])
def test_the_jacobian_enclosures_hold_at_sampled_states(make_spec):
    """Boxes near the target and far out (where the thrust saturates): the generalised
    Jacobian of the true closed loop at states drawn in each box lies in the second-order
    form's Jc + sum G s -+ Jr, in the first-order one's and in the interval hull."""
    spec = make_spec()
    torch.manual_seed(1)
    m = spec.num_controls
    policy = PolicyNetwork(spec.name, (12, 10), np.zeros(6), np.full(6, 1.5), spec.hover_thrust, np.full(m, 20.0))
    b = _bounds(policy, np.eye(6))
    rng = np.random.default_rng(2)
    reach = np.minimum(-spec.domain_lower, spec.domain_upper)
    for scale in (0.001, 0.05, 0.3):
        c = rng.uniform(-1, 1, (6, 6)) * reach * scale
        r = rng.uniform(0.2, 1.0, (6, 6)) * reach * scale * 0.5
        lo, hi = torch.as_tensor(c - r), torch.as_tensor(c + r)
        forms = [closed_loop_jacobian_form(b, lo, hi, 2), closed_loop_jacobian_form(b, lo, hi, 1)]
        Hc, Hr = closed_loop_jacobian_hull(b, lo, hi)
        for k in range(6):
            for _ in range(25):
                s = rng.uniform(-1, 1, 6)
                J = _true_jacobian(b, torch.as_tensor(c[k] + r[k] * s))
                for Jc, G, Jr in forms:
                    pred = Jc[k] + torch.einsum("d,dij->ij", torch.as_tensor(s), G[k])
                    assert ((J - pred).abs() <= Jr[k]).all()
                assert ((J - Hc[k]).abs() <= Hr[k]).all()
        if scale == 0.001:  # small boxes: the second-order form's remainder is the smaller
            (_, G2, Jr2), (_, G1, Jr1) = forms
            assert (G2.abs().sum(1) + Jr2).sum() < (G1.abs().sum(1) + Jr1).sum()


@pytest.mark.parametrize("make_spec", [point_mass_spec, rigid_body_spec])
def test_the_dynamics_jacobian_at_hover_is_drakes_linearisation(make_spec):
    spec = make_spec()
    A, B = linearized_lander(spec)
    x = torch.zeros(1, 6, dtype=torch.float64)
    u = torch.as_tensor(spec.hover_thrust, dtype=torch.float64)[None]
    lo, hi = dynamics_jacobian(spec, x, x, u, u)
    assert torch.allclose(lo[0], hi[0], atol=1e-12)
    np.testing.assert_allclose(lo[0].numpy(), np.hstack([A, B]), atol=1e-12)


@pytest.fixture(scope="module")
def law_policy():
    """A network fitted to the terminal law alone (values and slope), and the law."""
    spec = point_mass_spec()
    law = TerminalLaw(spec, LandingTolerances(), TerminalLawSettings(box_multiple=4.0, batch=512, slope_weight=1.0))
    torch.manual_seed(0)
    policy = PolicyNetwork("point-mass", (16,), np.zeros(6), np.full(6, 2.0), spec.hover_thrust, np.full(3, 5.0))
    fit_to_law(policy, law, 800)
    return policy, law


def test_the_funnel_is_proved_and_its_claims_hold_along_simulated_landings(law_policy):
    """On a policy that follows the law, S's funnel is proved; at states drawn in it,
    V_dot <= -2 alpha V + 2 beta sqrt(V); landings from its boundary (Drake's Simulator of
    the closed-loop Diagram) stay in it and enter the tolerances' box within the bound."""
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder

    from controllers.drake_policy import NeuralPolicyController
    from landers import make_lander

    policy, law = law_policy
    spec = policy.spec
    tol = LandingTolerances()
    h = tolerance_half_widths(spec, tol)
    b = _bounds(policy, law.S)
    rec = prove_jacobian_funnel(b, law.S, spec.domain_lower, spec.domain_upper, h,
                                JacobianSettings(max_boxes=3000, decay_fraction=0.1))
    assert rec["sound"] and rec["level"] > rec["tolerance_level"] > 0 and rec["passed"] > 0
    assert rec["time_to_tolerances"] > 0 and rec["tolerance_box_multiple"] > 0
    c, alpha, beta = rec["level"], rec["decay_rate"], rec["beta"]
    S = law.S
    rng = np.random.default_rng(3)
    L_inv_t = np.linalg.inv(np.linalg.cholesky(S).T)
    u = rng.normal(size=(4000, 6))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    X = (u * np.sqrt(c) * rng.uniform(size=(4000, 1)) ** (1 / 6)) @ L_inv_t.T
    v, vd = b.true_values(X)
    assert (v <= c * (1 + 1e-9)).all()
    assert (vd <= -2 * alpha * v + 2 * beta * np.sqrt(v) + 1e-12).all()
    # Landings from the boundary of {V <= c}.
    builder = DiagramBuilder()
    lander = builder.AddNamedSystem("lander", make_lander("point-mass"))
    ctrl = builder.AddNamedSystem("policy", NeuralPolicyController(policy))
    builder.Connect(lander.GetOutputPort("state"), ctrl.GetInputPort("state"))
    builder.Connect(ctrl.GetOutputPort("thrust"), lander.GetInputPort("thrust"))
    sim = Simulator(builder.Build())
    ctx = sim.get_mutable_context()
    ctrl.set_weights(ctx)
    T = rec["time_to_tolerances"]
    for x0 in X[np.argsort(-v)[:4]] * np.sqrt(c / np.sort(v)[::-1][:4])[:, None] * (1 - 1e-6):
        ctx.SetTime(0.0)
        lander.GetMyMutableContextFromRoot(ctx).SetContinuousState(x0)
        sim.Initialize()
        sim.AdvanceTo(T)
        x = lander.GetOutputPort("state").Eval(lander.GetMyContextFromRoot(ctx))
        assert (np.abs(x) <= h).all() and float(x @ S @ x) <= c


def test_a_quadratic_that_does_not_decrease_is_refused(law_policy):
    policy, law = law_policy
    spec = policy.spec
    h = tolerance_half_widths(spec, LandingTolerances())
    P = np.diag([1.0, 1.0, 1.0, 1e-4, 1e-4, 1e-4])  # positions only: V_dot = 2 r.v changes sign
    rec = prove_jacobian_funnel(_bounds(policy, P), P, spec.domain_lower, spec.domain_upper, h,
                                JacobianSettings(max_boxes=200))
    assert not rec["sound"] and rec["level"] == 0.0 and "linearisation" in rec["reason"]
    off = prove_jacobian_funnel(_bounds(policy, law.S), law.S, spec.domain_lower, spec.domain_upper, h,
                                JacobianSettings(max_boxes=0))
    assert not off["sound"] and "off" in off["reason"]


def test_a_cover_that_closes_past_the_box_count_ends_the_search_with_its_level(law_policy):
    """A cover's last batch may take the box count past max_boxes: when that cover closed,
    the search ends with the level it proved (it once raised a TypeError there, computing
    the next round's growth from a negative count of boxes left)."""
    policy, law = law_policy
    spec = policy.spec
    h = tolerance_half_widths(spec, LandingTolerances())
    b = _bounds(policy, law.S)
    full = prove_jacobian_funnel(b, law.S, spec.domain_lower, spec.domain_upper, h,
                                 JacobianSettings(max_boxes=3000, decay_fraction=0.1))
    closed = [r for r in full["rounds"] if r["closed"]]
    last = closed[-1]  # the last cover that closed: cut the count just below what it used
    assert len(closed) >= 2 and last["boxes"] > closed[-2]["boxes"] + 2
    cut = prove_jacobian_funnel(b, law.S, spec.domain_lower, spec.domain_upper, h,
                                JacobianSettings(max_boxes=last["boxes"] - 1, decay_fraction=0.1))
    assert cut["boxes"] > last["boxes"] - 1  # the cover's last batch passed the count
    assert cut["sound"] and cut["level"] == pytest.approx(last["level"]) and cut["rounds"][-1]["closed"]
