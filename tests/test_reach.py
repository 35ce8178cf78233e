"""The reach certificate: W's bound graph is sound, the level proved holds on samples, and
states of the proved sub-boxes land in Drake's Simulator within the proved time."""

import dataclasses

import numpy as np
import pytest
import torch

from certification.lyapunov import NeuralLyapunov
from certification.verification.graph import CandidateGraph, ClosedLoopBounds
from certification.verification.reach import (ReachSettings, certify_reach, prove_reach, read_boxes, target_box,
                                              time_to_target)
from controllers.policy import PolicyNetwork
from landers.errors import InputError
from landers.spec import LandingTolerances, get_spec


def _pd_policy(steps=500, seed=0):
    """A small network cloned from a saturated PD law (u = u_eq - m (x + 2 v)): a real
    PolicyNetwork, well damped, so that a small search proves something."""
    spec = get_spec("point-mass")
    torch.manual_seed(seed)
    half = np.maximum(np.abs(spec.domain_lower), np.abs(spec.domain_upper))
    pol = PolicyNetwork("point-mass", (16, 16), x_std=half, u_std=np.full(3, 5.0), u_mean=spec.hover_thrust)
    lo, hi = (torch.as_tensor(a, dtype=torch.float32) for a in (spec.domain_lower, spec.domain_upper))
    hover = torch.as_tensor(spec.hover_thrust, dtype=torch.float32)
    opt = torch.optim.Adam(pol.parameters(), lr=3e-3)
    for _ in range(steps):
        x = (lo + (hi - lo) * torch.rand(2048, 6)) * torch.rand(2048, 1) ** 2
        loss = pol.imitation_loss(x, hover - (x[:, :3] + 2.0 * x[:, 3:]))
        opt.zero_grad()
        loss.backward()
        opt.step()
    return pol


@pytest.fixture(scope="module")
def pd_policy():
    return _pd_policy()


def test_w_graph_bounds_hold_on_random_boxes(pd_policy):
    """W's enclosures (value and derivative along the clipped loop) hold every sampled
    state of 200 random boxes, as the V candidates' do."""
    spec = pd_policy.spec
    W = NeuralLyapunov(6, (8, 8), input_scale=1.0 / np.asarray(spec.domain_upper), seed=3)
    bounds = ClosedLoopBounds(CandidateGraph(W), pd_policy, spec, torch.eye(6, dtype=torch.float64))
    rng = np.random.default_rng(0)
    c = rng.uniform(spec.domain_lower, spec.domain_upper, (200, 6)) * 0.5
    r = rng.uniform(0.01, 1.0, (200, 6)) * np.asarray(spec.domain_upper) * 0.2
    with torch.no_grad():
        out = bounds.evaluate(torch.as_tensor(c), torch.as_tensor(r), True, 0.0, None, in_state_coordinates=True)
    x = c[:, None, :] + r[:, None, :] * rng.uniform(-1, 1, (200, 50, 6))
    v, vd = bounds.true_values(x.reshape(-1, 6))
    v, vd = v.reshape(200, 50), vd.reshape(200, 50)
    assert np.all(v >= out["V_lo"].numpy()[:, None] - 1e-12) and np.all(v <= out["V_hi"].numpy()[:, None] + 1e-12)
    assert np.all(vd <= out["Vd_hi"].numpy()[:, None] + 1e-12)


def test_time_to_target_labels_a_landing(pd_policy):
    spec = pd_policy.spec
    G = target_box(spec, LandingTolerances())
    X, y = time_to_target(pd_policy, np.array([[1.0, 0, 0, 0, 0, 0], [0.0, 0, 0, 0, 0, 0]]), G, 20.0, 0.02)
    assert y.min() == 0.0 and 2.0 < y.max() < 20.0  # 1 m off: lands in seconds; the target: at once
    assert X.shape[1] == 6 and len(X) == len(y)


def _lyapunov_w(policy):
    """W(x) = |tanh(1e-6 x)|^2 + |tanh(L^T x)|^2 with P = L L^T, A^T P + P A = -I at
    hover: a one-layer Richards network (widths 6 -> 12, the second block of its weight
    free) that is x^T P x near the target, made without training."""
    from certification.verification.candidates import lyapunov_equation_P

    L = np.linalg.cholesky(lyapunov_equation_P(policy))
    W = NeuralLyapunov(6, (12,), eps=1e-6)
    with torch.no_grad():
        W.G1[0].zero_()
        W.G2[0].copy_(torch.as_tensor(L.T, dtype=torch.float32))
    return W


def test_reach_proof_lands_in_drake(pd_policy):
    """(i)-(iii) proved on a small domain for a W made from the Lyapunov equation; states
    drawn from the proved sub-boxes, simulated in Drake's Simulator (its own integrator,
    not the labels' RK4), enter the target box within the proved time."""
    from certification.monte_carlo import ClosedLoopSimulator
    from certification.verification.reach import prove_initial_boxes

    spec = pd_policy.spec
    W = _lyapunov_w(pd_policy)
    bounds = ClosedLoopBounds(CandidateGraph(W), pd_policy, spec, torch.eye(6, dtype=torch.float64))
    G = target_box(spec, LandingTolerances())
    D = (-np.ones(6), np.ones(6))
    eps = 1e-3
    r = prove_reach(bounds, D, G, eps, 30000, progress=False, first_level=1e-3)
    assert r["level"] > 0
    # A sample can only refute: no state of D outside G with W <= level has W_dot > -eps.
    rng = np.random.default_rng(2)
    x = rng.uniform(*D, (50000, 6)) * rng.uniform(0, 1, (50000, 1))
    v, vd = bounds.true_values(x)
    keep = (v <= r["level"]) & ~np.all((x >= G[0]) & (x <= G[1]), 1)
    assert keep.sum() > 100 and np.all(vd[keep] <= -eps)
    ic = prove_initial_boxes(bounds, (-np.full(6, 0.1), np.full(6, 0.1)), r["level"], 3000)
    assert len(ic["lower"]) > 0 and np.all(ic["w_upper"] <= r["level"])
    assert np.all(bounds.true_value(rng.uniform(ic["lower"], ic["upper"])) <= r["level"])
    bound = float(ic["w_upper"].max() / eps)
    sim = ClosedLoopSimulator(pd_policy)
    for state in rng.uniform(ic["lower"][:5], ic["upper"][:5]):
        t, X, _ = sim.simulate(state, bound)
        inside = np.all((X >= G[0]) & (X <= G[1]), 1)
        assert inside.any(), f"{state} did not enter the target box within the proved {bound:.3g} s"


def test_certify_reach_writes_its_record(pd_policy, tmp_path):
    """The stage's whole path on a small budget: the record's fields, W and the boxes
    file; whatever level is proved holds on samples."""
    spec = pd_policy.spec
    s = dataclasses.replace(ReachSettings(), layers=(8, 8), starts=96, epochs=50, max_boxes=600, ic_boxes=200,
                            rounds=2, processes=1, sampled_states=2000, horizon=10.0)
    rec = certify_reach(pd_policy, s, LandingTolerances(), folder=tmp_path, progress=False, log=lambda m: None)
    for k in ("sound", "level", "epsilon", "time_bound", "proved_boxes", "proved_volume_fraction", "sampled_fraction",
              "seconds", "boxes_file"):
        assert k in rec
    assert rec["boxes_file"] == "reach_boxes.json" and len(rec["rounds"]) == 2
    lo, hi = read_boxes(tmp_path / "reach_boxes.json")
    assert len(lo) == rec["proved_boxes"]
    W = NeuralLyapunov.load(tmp_path / "reach_W.pt")
    if rec["level"] > 0:
        bounds = ClosedLoopBounds(CandidateGraph(W), pd_policy, spec, torch.eye(6, dtype=torch.float64))
        G = target_box(spec, LandingTolerances())
        x = np.random.default_rng(4).uniform(spec.domain_lower, spec.domain_upper, (20000, 6))
        v, vd = bounds.true_values(x)
        keep = (v <= rec["level"]) & ~np.all((x >= G[0]) & (x <= G[1]), 1)
        assert np.all(vd[keep] <= -rec["epsilon"])


def test_reach_settings_name_the_field():
    with pytest.raises(InputError, match="reach.epsilon_fraction"):
        dataclasses.replace(ReachSettings(), epsilon_fraction=0.0).validate()
    with pytest.raises(InputError, match="reach.layers"):
        dataclasses.replace(ReachSettings(), layers=(32, 8)).validate()


def test_prove_reach_fails_closed_on_nan(pd_policy):
    """A W whose bounds are NaN proves no level."""
    spec = pd_policy.spec
    W = NeuralLyapunov(6, (8, 8), seed=0)
    with torch.no_grad():
        W.G2[0].fill_(float("nan"))
    bounds = ClosedLoopBounds(CandidateGraph(W), pd_policy, spec, torch.eye(6, dtype=torch.float64))
    G = target_box(spec, LandingTolerances())
    r = prove_reach(bounds, (spec.domain_lower, spec.domain_upper), G, 0.01, 200, progress=False)
    assert r["level"] == 0.0


def test_reach_level_stops_below_states_that_decrease_too_slowly(pd_policy):
    """With epsilon = 0.005 the Lyapunov-equation W (W_dot ~ -|x|^2) decreases too slowly
    just outside G: the proved level must stay below every such state (a prover that
    accepted W_dot <= +0.05 would reach D's boundary level and include them)."""
    spec = pd_policy.spec
    bounds = ClosedLoopBounds(CandidateGraph(_lyapunov_w(pd_policy)), pd_policy, spec,
                              torch.eye(6, dtype=torch.float64))
    G = target_box(spec, LandingTolerances())
    D = (-np.ones(6), np.ones(6))
    eps = 0.005
    r = prove_reach(bounds, D, G, eps, 30000, progress=False, first_level=1e-4)
    rng = np.random.default_rng(3)
    x = rng.uniform(*D, (200000, 6)) * rng.uniform(0, 1, (200000, 1)) ** 3
    v, vd = bounds.true_values(x)
    outside = ~np.all((x >= G[0]) & (x <= G[1]), 1)
    slow = outside & (vd > -eps)
    assert slow.any() and v[slow].min() < 0.1  # the planted region exists, below D's boundary level
    keep = outside & (v <= r["level"])
    assert np.all(vd[keep] <= -eps)
