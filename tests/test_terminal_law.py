"""The terminal LQR law (controllers/terminal_law.py): its Drake linearisation, its gain,
its Lyapunov function, its training loss and the verifier's candidate made from it."""

import itertools

import numpy as np
import pytest
import torch
from conftest import fit_to_law

from controllers.terminal_law import TerminalLaw, TerminalLawSettings, terminal_law
from landers.errors import InputError
from landers.spec import LandingTolerances, point_mass_spec, rigid_body_spec
from landers.torch_twin import torch_dynamics


@pytest.mark.parametrize("make_spec", [point_mass_spec, rigid_body_spec])
def test_the_law_is_drakes_lqr_of_the_linearised_lander_and_never_saturates_in_its_box(make_spec):
    spec = make_spec()
    law = TerminalLaw(spec, LandingTolerances(), TerminalLawSettings(box_multiple=4.0))
    # Drake's Linearize of the LeafSystem equals the torch twin's Jacobians (one set of equations).
    x0 = torch.zeros(1, 6, dtype=torch.float64)
    u0 = torch.as_tensor(spec.hover_thrust[None], dtype=torch.float64)
    A = torch.autograd.functional.jacobian(lambda x: torch_dynamics(spec, x, u0), x0).reshape(6, 6).numpy()
    B = torch.autograd.functional.jacobian(lambda u: torch_dynamics(spec, x0, u), u0).reshape(6, -1).numpy()
    np.testing.assert_allclose(law.A, A, atol=1e-12)
    np.testing.assert_allclose(law.B, B, atol=1e-12)
    # S solves the Riccati equation and K = R^-1 B^T S.
    residual = law.A.T @ law.S + law.S @ law.A - law.S @ law.B @ np.linalg.solve(law.R, law.B.T @ law.S) + law.Q
    assert np.abs(residual).max() <= 1e-8 * np.abs(law.Q).max()
    np.testing.assert_allclose(law.K, np.linalg.solve(law.R, law.B.T @ law.S), rtol=1e-8, atol=1e-10)
    assert law.closed_loop_poles().real.max() < 0
    # The fastest law whose thrust stays within the share asked for: at B_T's corners the
    # largest change is that share of the margin, and no corner leaves the thrust bounds.
    corners = np.array(list(itertools.product([-1.0, 1.0], repeat=6))) * law.half_widths
    u = law.thrust(corners)
    share = np.abs(u - spec.hover_thrust).max(0) / law.margin
    assert share.max() == pytest.approx(0.8, rel=1e-6)
    assert (u >= spec.control_lower).all() and (u <= spec.control_upper).all()
    # Along the law's linear closed loop, V = x^T S x decreases: V_dot = -x^T (Q + K^T R K) x.
    X = np.random.default_rng(0).uniform(-1, 1, (1000, 6)) * law.half_widths
    F = X @ (law.A - law.B @ law.K).T
    vdot = 2 * np.einsum("ki,ij,kj->k", X, law.S, F)
    M = law.Q + law.K.T @ law.R @ law.K
    np.testing.assert_allclose(vdot, -np.einsum("ki,ij,kj->k", X, M, X), rtol=1e-9)
    assert law.describe()["decay_rate"] > 0


def test_a_larger_box_gives_a_gentler_law():
    spec = point_mass_spec()
    small = TerminalLaw(spec, LandingTolerances(), TerminalLawSettings(box_multiple=2.0))
    large = TerminalLaw(spec, LandingTolerances(), TerminalLawSettings(box_multiple=10.0))
    assert large.closed_loop_poles().real.min() > small.closed_loop_poles().real.min()


def test_bad_terminal_settings_name_the_field():
    with pytest.raises(InputError, match="terminal_law.thrust_share"):
        TerminalLawSettings(box_multiple=2.0, thrust_share=1.5).validate()
    with pytest.raises(InputError, match="terminal_law.band"):
        TerminalLawSettings(box_multiple=2.0, band=0.5).validate()
    assert terminal_law(point_mass_spec(), LandingTolerances(), TerminalLawSettings()) is None


def test_the_terminal_loss_teaches_a_network_the_laws_slope_at_the_target():
    from certification.lyapunov import closed_loop_jacobian
    from controllers.policy import PolicyNetwork

    spec = point_mass_spec()
    law = TerminalLaw(spec, LandingTolerances(), TerminalLawSettings(box_multiple=4.0, batch=512))
    torch.manual_seed(0)
    x_std = np.array([3.0, 3.0, 10.0, 2.0, 2.0, 3.0])
    policy = PolicyNetwork("point-mass", (32, 32), np.zeros(6), x_std, spec.hover_thrust, np.full(3, 5.0))
    target = law.A - law.B @ law.K

    def slope_error():
        A = closed_loop_jacobian(policy, spec).detach().numpy()
        return np.abs(A - target)[3:].max() / np.abs(target[3:]).max()

    gen = torch.Generator().manual_seed(1)
    before, first = slope_error(), float(law.loss(policy, gen).detach())
    opt = torch.optim.Adam(policy.parameters(), lr=3e-3)
    for _ in range(600):
        loss = law.loss(policy, gen)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after, last = slope_error(), float(law.loss(policy, torch.Generator().manual_seed(2)).detach())
    assert last < 0.05 * first
    assert after < 0.25 * before and after < 0.1
    # The same generator state gives the same states, hence the same loss.
    a = law.loss(policy, torch.Generator().manual_seed(3))
    b = law.loss(policy, torch.Generator().manual_seed(3))
    assert float(a.detach()) == float(b.detach())


def test_the_expert_pairs_inside_the_band_are_the_ones_left_out():
    law = TerminalLaw(point_mass_spec(), LandingTolerances(), TerminalLawSettings(box_multiple=2.0, band=1.5))
    edge = 1.5 * law.half_widths
    X = np.array([0.99 * edge, 1.01 * edge, np.zeros(6), np.r_[1.01 * edge[0], np.zeros(5)]])
    assert law.inside_band(X).tolist() == [True, False, True, False]


def test_the_lqr_candidate_is_verified_on_a_policy_that_follows_the_law():
    """A network fitted to the law alone: the verifier proves its Riccati quadratic sound
    around the target, and refuses the candidate when no law is given."""
    from certification.lyapunov import NeuralLyapunov
    from certification.verification import VerificationSettings, verify_lander
    from controllers.policy import PolicyNetwork

    spec = point_mass_spec()
    tol = LandingTolerances()
    law = TerminalLaw(spec, tol, TerminalLawSettings(box_multiple=4.0, batch=512))
    torch.manual_seed(0)
    policy = PolicyNetwork("point-mass", (16,), np.zeros(6), np.full(6, 2.0), spec.hover_thrust, np.full(3, 5.0))
    fit_to_law(policy, law, 800)
    V = NeuralLyapunov(6, layers=(8, 8, 8))
    s = VerificationSettings(candidates=("quadratic_lqr",), budget_minutes=0.2, boxes_per_minute=120000,
                             check_samples=5000, processes=1, jacobian_boxes=1500)
    out = verify_lander(policy, V, s, tol, spec.domain_lower, spec.domain_upper, progress=False,
                        log=lambda m: None, terminal_S=law.S)["quadratic_lqr"]
    assert out["sound"] and out["level"] > out["inner_level"] > 0
    assert out["sampled_check"]["violations"] == 0
    # Its second proof, from the Jacobian's bounds, with S itself and a time bound.
    jac = out["jacobian"]
    assert jac["sound"] and jac["level"] > jac["tolerance_level"] and jac["time_to_tolerances"] > 0
    assert np.allclose(jac["P"], law.S) and jac["boxes"] <= 1500 + 256
    # Both proofs hold for S: a landing-time bound from the branch and bound's set.
    assert out["landing_time_bound"] is not None and 0 < out["landing_time_bound"] < np.inf
    refused = verify_lander(policy, V, s, tol, spec.domain_lower, spec.domain_upper, progress=False,
                            log=lambda m: None)["quadratic_lqr"]
    assert not refused["sound"] and "terminal law" in refused["reason"]


def test_nnlf_step1_is_not_reused_across_a_change_of_the_terminal_law():
    """Step 1 trains on the expert pairs, which the law's band thins; its cache key must
    change with the law (as the imitation stage's, from which the others chain)."""
    from types import SimpleNamespace

    from pinpoint.settings import preset
    from pinpoint.stages import _nnlf_expert_key

    s = preset("quick")
    off = _nnlf_expert_key(s, SimpleNamespace(data_key="d", terminal_key=None, law=None))
    s.terminal_law.box_multiple = 4.0
    law = terminal_law(point_mass_spec(), LandingTolerances(), s.terminal_law)
    on = _nnlf_expert_key(s, SimpleNamespace(data_key="d", terminal_key=None, law=law))
    assert off != on and on["terminal_law"]["box_multiple"] == 4.0


def test_the_policys_forward_jacobian_is_autograds():
    from controllers.policy import PolicyNetwork

    spec = rigid_body_spec()
    torch.manual_seed(3)
    p = PolicyNetwork(spec.name, (20, 12, 9), np.full(6, 0.3), np.linspace(0.5, 3, 6), spec.hover_thrust, [4.0, 2.0])
    x = torch.randn(9, 6)
    J = p.jacobian(x)
    Ja = torch.stack([torch.autograd.functional.jacobian(lambda y: p(y[None])[0], xi) for xi in x])
    assert J.shape == (9, 2, 6) and torch.allclose(J, Ja, atol=1e-6, rtol=1e-5)


def test_the_slope_match_brings_the_networks_jacobian_closer_to_the_laws():
    from controllers.policy import PolicyNetwork

    spec = point_mass_spec()
    errors = []
    for slope_weight in (0.0, 5.0):
        law = TerminalLaw(spec, LandingTolerances(), TerminalLawSettings(box_multiple=10.0, slope_weight=slope_weight))
        torch.manual_seed(0)
        policy = PolicyNetwork("point-mass", (32, 32), np.zeros(6), np.full(6, 2.0), spec.hover_thrust, np.full(3, 5.0))
        fit_to_law(policy, law, 300)
        X = (torch.rand(2000, 6, generator=torch.Generator().manual_seed(5)) * 2 - 1) * torch.as_tensor(
            law.half_widths, dtype=torch.float32)
        K, h = (torch.as_tensor(v, dtype=torch.float32) for v in (law.K, law.half_widths))
        with torch.no_grad():
            J = policy.jacobian(X)
        errors.append(float(((((J + K) * h) ** 2).sum((1, 2)) / ((K * h) ** 2).sum()).mean().sqrt()))
    assert errors[1] < 0.92 * errors[0]
