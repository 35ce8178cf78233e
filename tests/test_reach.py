"""The reach certificate: W's bound graph is sound, the level proved holds on samples, and
states of the proved sub-boxes land in Drake's Simulator within the proved time."""

import dataclasses

import numpy as np
import pytest
import torch

from certification.lyapunov import NeuralLyapunov
from certification.verification.graph import CandidateGraph, ClosedLoopBounds
from certification.verification.reach import (ReachSettings, ReachTarget, certify_reach, funnel_target, prove_reach,
                                              read_boxes, required_rate, target_box, time_bound, time_to_target)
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
              "shell_fraction", "floor", "knee", "target", "time_to_target",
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
        assert np.all(vd[keep] <= -required_rate(v[keep], rec["epsilon"], rec["knee"]))
        if keep.any():
            assert np.all(v[keep] >= rec["floor"])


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


def test_funnel_target_boxes_inside_is_sound():
    """A box is called inside {x^T P x <= c} only when it is: every vertex and random
    state of it has x^T P x <= c; boxes just past the ellipsoid's axis are refused, and
    the test agrees with the exact answer (the vertex maximum) away from the boundary."""
    rng = np.random.default_rng(7)
    A = rng.normal(size=(6, 6))
    P = A @ A.T + 0.5 * np.eye(6)
    c = 0.3
    target = ReachTarget(target_box(get_spec("point-mass"), LandingTolerances()), P, c, 2.0, name="test funnel")
    h = target.half_widths()
    d = rng.normal(size=(4000, 6))
    centre = d * np.sqrt(c * rng.uniform(0, 1, (4000, 1)) / np.einsum("bi,ij,bj->b", d, P, d)[:, None])
    half = rng.uniform(0, 1, (4000, 6)) * h * 0.15
    lo, hi = centre - half, centre + half
    inside = target.boxes_inside(lo, hi)
    assert 100 < inside.sum() < 3900  # both outcomes occur
    corners = np.array(np.meshgrid(*[[0, 1]] * 6, indexing="ij")).reshape(6, -1).T.astype(bool)
    X = np.where(corners[None], hi[:, None], lo[:, None])
    vmax = np.einsum("bki,ij,bkj->bk", X, P, X).max(1)
    assert np.all(vmax[inside] <= c)
    clear = np.abs(vmax - c) > 1e-9 * c
    assert np.array_equal(inside[clear], (vmax <= c)[clear])
    x = rng.uniform(lo[inside], hi[inside])
    assert np.all(target.contains(torch.as_tensor(x)).numpy())
    # The axis of the ellipsoid: a box reaching a hair past it is refused.
    e = np.zeros(6)
    e[0] = np.sqrt(c / P[0, 0])
    assert not target.boxes_inside(e[None] * (1 + 1e-12), e[None] * (1 + 1e-12))[0]
    assert target.boxes_inside(e[None] * (1 - 1e-9), e[None] * (1 - 1e-9))[0]


def test_funnel_target_boxes_inside_counts_float_rounding():
    """States whose float64 x^T P x sits at the level c while the exact value lies above
    it are outside F, and the box test refuses them: it adds a bound of the rounding.
    (Taking the float64 value alone accepts every one of them.)"""
    from fractions import Fraction

    rng = np.random.default_rng(11)
    A = rng.normal(size=(6, 6))
    P = A @ A.T + 0.5 * np.eye(6)
    G = target_box(get_spec("point-mass"), LandingTolerances())
    found = 0
    for _ in range(400):
        x = rng.normal(size=6)
        X = np.broadcast_to(x, (1, 64, 6))
        v = float(np.einsum("bki,ij,bkj->bk", X, P, X).max())  # the float64 value, as the test takes it
        exact = sum(Fraction(x[i]) * Fraction(P[i, j]) * Fraction(x[j]) for i in range(6) for j in range(6))
        if exact <= Fraction(v):
            continue
        found += 1
        target = ReachTarget(G, P, v, 1.0)  # c: the float value, which x's exact value exceeds
        assert not target.boxes_inside(x[None], x[None])[0]
    assert found >= 20

def test_funnel_target_takes_the_largest_sound_funnel():
    G = target_box(get_spec("point-mass"), LandingTolerances())
    P = np.eye(6)
    rec = {"a": {"jacobian": {"sound": True, "level": 0.1, "time_to_tolerances": 3.0, "tolerance_box_multiple": 0.5,
                              "P": P.tolist()}},
           "b": {"jacobian": {"sound": True, "level": 0.2, "time_to_tolerances": 4.0, "tolerance_box_multiple": 0.9,
                              "P": (2 * P).tolist()}},
           "c": {"jacobian": {"sound": False, "level": 1.0, "time_to_tolerances": 1.0, "tolerance_box_multiple": 5.0,
                              "P": P.tolist()}},
           "d": {"jacobian": None}}
    t = funnel_target(G, rec, containing=False)
    assert t.is_funnel and t.level == 0.2 and t.funnel_time == 4.0 and "b" in t.name
    assert not funnel_target(G, rec).is_funnel  # neither holds the tolerances' whole box
    rec["a"]["jacobian"]["tolerance_box_multiple"] = 1.2
    t = funnel_target(G, rec)
    assert t.is_funnel and "a" in t.name
    assert not funnel_target(G, {"c": rec["c"], "d": rec["d"]}, containing=False).is_funnel
    assert not funnel_target(G, {}).is_funnel



def test_funnel_target_takes_a_proved_set_with_a_landing_time_bound():
    """The branch and bound's proved set {x^T P x <= c} qualifies as a target when the
    record gives it a landing-time bound, and is preferred when it holds the larger
    multiple of the tolerances' box; without that bound, or not sound, it does not."""
    G = target_box(get_spec("point-mass"), LandingTolerances())
    P = np.eye(6)
    jac = {"sound": True, "level": 0.1, "time_to_tolerances": 3.0, "tolerance_box_multiple": 1.1, "P": P.tolist()}
    rec = {"q": {"sound": True, "P": (3 * P).tolist(), "level": 0.7, "tolerance_box_multiple": 1.6,
                 "landing_time_bound": 9.0, "jacobian": jac}}
    t = funnel_target(G, rec)
    assert t.is_funnel and t.level == 0.7 and t.funnel_time == 9.0 and "proved set of q" in t.name
    assert np.array_equal(t.P, 3 * P)
    for change in ({"landing_time_bound": None}, {"sound": False}, {"tolerance_box_multiple": 0.5}):
        t = funnel_target(G, {"q": {**rec["q"], **change}})
        assert t.is_funnel and "Jacobian funnel of q" in t.name and t.level == 0.1
    assert not funnel_target(G, {"q": {**rec["q"], "landing_time_bound": None, "jacobian": None}}).is_funnel

def test_time_bound_integrates_the_rate_asked():
    """time_bound is the time of y' = -required_rate(y) from w0 down to the floor (here
    integrated by small Euler steps, which from above overestimate nothing: the rate
    only falls with y), and it grows with w0 and as the floor falls."""
    eps, knee, floor = 0.025, 0.1, 1e-4
    for w0 in (0.05, 0.1, 0.3):
        y, t, dt = w0, 0.0, 1e-3
        while y > floor:
            y -= dt * float(required_rate(np.array(y), eps, knee))
            t += dt
        assert abs(time_bound(w0, eps, knee, floor) - t) < 0.01 * t + 2 * dt
    assert time_bound(0.3, eps, knee, floor) > time_bound(0.1, eps, knee, floor)
    assert time_bound(0.1, eps, knee, 1e-6) > time_bound(0.1, eps, knee, floor)
    assert time_bound(0.1, eps, knee, 0.0) is None
    assert time_bound(0.3, eps, 0.0, 0.0) == pytest.approx(12.0)


def test_reach_with_the_knee_stops_below_states_that_decrease_too_slowly(pd_policy):
    """Below the knee the rate asked is epsilon W / knee. For the Lyapunov-equation W,
    W_dot / W runs from -4 to -0.6 1/s by direction; asking 1.2 1/s plants slow
    directions outside the target (here the box +-0.2). A level and a floor are proved;
    every sampled state of D outside the target with W <= that level decreases at the
    rate asked and has W >= the floor; and slow states exist below D's boundary level
    (a prover that accepted any rate includes them: checked by hand)."""
    spec = pd_policy.spec
    W = _lyapunov_w(pd_policy)
    bounds = ClosedLoopBounds(CandidateGraph(W), pd_policy, spec, torch.eye(6, dtype=torch.float64))
    G = (-np.full(6, 0.2), np.full(6, 0.2))
    D = (-np.ones(6), np.ones(6))
    eps, knee = 1.2, 1.0
    r = prove_reach(bounds, D, G, eps, 30000, progress=False, first_level=1e-3, knee=knee)
    assert r["level"] > 0 and 0 < r["floor"] <= r["level"]
    rng = np.random.default_rng(5)
    x = np.concatenate([rng.uniform(*D, (200000, 6)) * rng.uniform(0, 1, (200000, 1)) ** 3,
                        rng.uniform(1.2 * G[0], 1.2 * G[1], (200000, 6))])  # and just outside the target
    v, vd = bounds.true_values(x)
    outside = ~np.all((x >= G[0]) & (x <= G[1]), 1)
    slow = outside & (vd > -required_rate(v, eps, knee))
    assert slow.any() and v[slow].min() < 0.1
    keep = outside & (v <= r["level"])
    assert np.all(vd[keep] <= -required_rate(v[keep], eps, knee)) and np.all(v[keep] >= r["floor"])


def test_funnel_landings_start_on_the_boundary_and_land(pd_policy):
    """funnel_landings draws states on x^T P x = level and lands them in Drake: for the
    PD loop's Lyapunov-equation P, every landing stays inside (max V / level is 1, met
    at the start: the draws lie on the boundary) and lands; from inside G at once, from
    an ellipsoid 100 x the level after a positive time."""
    from certification.monte_carlo import funnel_landings
    from certification.verification.candidates import lyapunov_equation_P

    P = lyapunov_equation_P(pd_policy)
    G = target_box(pd_policy.spec, LandingTolerances())
    level = 0.5 * np.min(np.asarray(G[1]) ** 2 * np.linalg.eigvalsh(P).min())  # inside G
    out = funnel_landings(pd_policy, P, level, LandingTolerances(), 6, 10.0, seed=1)
    assert out["states"] == 6 and out["landed"] == 6
    assert abs(out["max_v_over_level"] - 1.0) < 1e-6
    assert out["slowest_time_to_land"] == 0.0  # inside G from the start
    out = funnel_landings(pd_policy, P, 100 * level, LandingTolerances(), 6, 10.0, seed=1)
    assert out["landed"] == 6 and 1.0 - 1e-6 < out["max_v_over_level"] < 1.0 + 1e-3
    assert 0.0 < out["slowest_time_to_land"] < 10.0
