"""Soundness of the verifier: every enclosure holds on sampled points of random boxes, a
planted violation is never verified, and a proved set survives a dense independent sample."""

import itertools

import numpy as np
import pytest
import torch

from certification.verification.enclosures import AffineForm, TaylorForm, box_qp_upper, sum_of_products
from certification.lyapunov import QuadraticLyapunov, closed_loop_jacobian
from certification.verification import (CandidateProblem, VerificationSettings, lyapunov_equation_P,
                                        verify_candidate, verify_lander)
from controllers.policy import PolicyNetwork
from landers import LandingTolerances, get_spec
from landers.errors import InputError
from landers.torch_twin import torch_dynamics

BOXES = 10_000
D, N = 6, 3
F64 = torch.float64


def _random_inputs(seed: int, count: int = 2, form=AffineForm):
    """``count`` inputs of class ``form`` (affine or second-order) over the same 10^4
    boxes, whose scales span four decades, and their values at sampled points: 16 random
    points and the 64 corners of each box."""
    g = torch.Generator().manual_seed(seed)
    s = torch.rand(16, BOXES, D, generator=g, dtype=F64) * 2 - 1
    corners = torch.tensor(list(itertools.product([-1.0, 1.0], repeat=D)), dtype=F64)
    s = torch.cat([s, corners[:, None, :].expand(-1, BOXES, -1)])
    out = []
    for _ in range(count):
        scale = 10.0 ** (torch.rand(BOXES, 1, 1, generator=g, dtype=F64) * 4 - 3)
        center = torch.randn(BOXES, N, generator=g, dtype=F64) * 2
        matrix = torch.randn(BOXES, N, D, generator=g, dtype=F64) * scale
        out += [form.affine_input(center, matrix), center[None] + torch.einsum("bnd,sbd->sbn", matrix, s)]
    return out


def _encloses(form, true) -> int:
    lo, hi = form.bounds()
    return int(((true < lo[None]) | (true > hi[None])).sum())


@pytest.mark.parametrize("form", [AffineForm, TaylorForm], ids=["affine", "second-order"])
@pytest.mark.parametrize("seed", [0, 1])
def test_each_operation_encloses_sampled_values(seed, form):
    x, X, y, Y = _random_inputs(seed, form=form)
    W = torch.randn(4, N, dtype=F64, generator=torch.Generator().manual_seed(seed))
    b = torch.randn(4, dtype=F64)
    lo_u, hi_u = torch.tensor([-0.5, 0.0, -2.0], dtype=F64), torch.tensor([0.7, 20.0, 2.0], dtype=F64)
    cases = {
        "matmul": (x.matmul(W, b), X @ W.T + b),
        "tanh": (x.tanh(), torch.tanh(X)),
        "sin": (x.sin(), torch.sin(X)),
        "cos": (x.cos(), torch.cos(X)),
        "clip": (x.clip(lo_u, hi_u), torch.minimum(torch.maximum(X, lo_u), hi_u)),
        "product": (x * y, X * Y),
        "square": (x.square(), X * X),
        "add, scale, constant": (x + y.scale(-2.5) - 1.5, X - 2.5 * Y - 1.5),
        "sum": (x.sum(), X.sum(-1, keepdim=True)),
        "tanh layer, then 1 - h^2 times a layer": (
            (1.0 - x.matmul(W, b).tanh().square()) * y.matmul(W),
            (1 - torch.tanh(X @ W.T + b) ** 2) * (Y @ W.T)),
    }
    h, slope = x.matmul(W, b).tanh_and_slope()
    H = torch.tanh(X @ W.T + b)
    cases["tanh_and_slope: tanh"] = (h, H)
    cases["tanh_and_slope: 1 - tanh^2"] = (slope, 1 - H * H)
    cases["tanh_and_slope: slope times a layer"] = (slope * y.matmul(W), (1 - H * H) * (Y @ W.T))
    # The same after the remainders became symbols of their own (as after the policy).
    xs = x.matmul(W, b).with_fresh_symbols()
    hs, slopes = xs.tanh_and_slope()
    cases["symbols: tanh_and_slope: tanh"] = (hs, H)
    cases["symbols: tanh_and_slope: 1 - tanh^2"] = (slopes, 1 - H * H)
    cases["symbols: product with a form without them"] = (slopes * y.matmul(W), (1 - H * H) * (Y @ W.T))
    # A layer with one quantity that may be wide and three that never are: the
    # relaxations (second-order forms) are then computed for that quantity alone.
    W_one = W * torch.tensor([[1.0], [1e-4], [1e-4], [1e-4]], dtype=F64)
    z1, Z1 = x.matmul(W_one, b), X @ W_one.T + b
    h1, slope1 = z1.tanh_and_slope()
    cases.update({"one wide: tanh": (z1.tanh(), torch.tanh(Z1)), "one wide: sin": (z1.sin(), torch.sin(Z1)),
                  "one wide: cos": (z1.cos(), torch.cos(Z1)), "one wide: tanh_and_slope: tanh": (h1, torch.tanh(Z1)),
                  "one wide: tanh_and_slope: 1 - tanh^2": (slope1, 1 - torch.tanh(Z1) ** 2)})
    for name, (form, true) in cases.items():
        assert _encloses(form, true) == 0, name
    # Quadratic forms at the outputs: both the interval and the dual bounds.
    for name, q, true in (("sum of squares", sum_of_products(h, h), (H * H).sum(-1)),
                          ("sum of products", sum_of_products(h, y.matmul(W)), (H * (Y @ W.T)).sum(-1)),
                          ("symbols: sum of squares", sum_of_products(hs, hs), (H * H).sum(-1)),
                          ("symbols: sum of products", sum_of_products(hs, slopes * y.matmul(W)),
                           (H * (1 - H * H) * (Y @ W.T)).sum(-1))):
        for lo, hi in (q.interval_bounds(), q.bounds()):
            assert int(((true < lo[None]) | (true > hi[None])).sum()) == 0, name


def test_box_qp_bound_holds_and_is_exact_in_one_dimension():
    g = torch.Generator().manual_seed(3)
    gv = torch.randn(BOXES, D, generator=g, dtype=F64)
    A = torch.randn(BOXES, D, D, generator=g, dtype=F64)
    Hm = 0.5 * (A + A.transpose(1, 2))
    ub = box_qp_upper(gv, Hm)
    s = torch.cat([torch.rand(64, BOXES, D, generator=g, dtype=F64) * 2 - 1,
                   torch.tensor(list(itertools.product([-1.0, 1.0], repeat=D)), dtype=F64)[:, None].expand(-1, BOXES, -1)])
    vals = torch.einsum("sbd,bd->sb", s, gv) + torch.einsum("sbd,bde,sbe->sb", s, Hm, s)
    assert bool((vals <= ub[None]).all())
    # With a goal per row (a decision's threshold) the search stops early: still sound, and
    # every row the full search puts clearly below its goal is still put below it.
    goal = ub * (1 + 0.2 * (torch.rand(BOXES, generator=g, dtype=F64) - 0.5))
    ub_goal = box_qp_upper(gv, Hm, goal=goal)
    assert bool((vals <= ub_goal[None]).all())
    clear = ub <= goal - 1e-5 * goal.abs()
    assert 1000 < int(clear.sum()) < BOXES
    assert bool((ub_goal[clear] <= goal[clear] + 1e-9 * goal[clear].abs()).all())
    # One coordinate, a concave quadratic: the bound reaches the exact maximum, 0.09 at s = 0.3,
    # to within the multipliers' search (the interval bound of the same form gives 0.6).
    g1, h1 = torch.tensor([[0.6]], dtype=F64), torch.tensor([[[-1.0]]], dtype=F64)
    assert 0.09 <= float(box_qp_upper(g1, h1)[0]) < 0.09 + 1e-5


def _pd_policy(bump: float = 0.0) -> PolicyNetwork:
    """A point-mass PD law u = u_eq - (x_pos + 2 v) per axis through tanh(0.01 x) units, and,
    with ``bump``, a planted push of ``bump`` N upward on the slab 2 < z < 3 m (the
    closed loop is not decreasing there)."""
    p = PolicyNetwork("point-mass", hidden=(8,), pin_equilibrium=True).double()
    eps, K = 0.01, np.hstack([-np.eye(3), -2 * np.eye(3)])
    W1 = np.zeros((8, 6))
    W1[:6] = eps * np.eye(6)
    b1 = np.zeros(8)
    W1[6, 2] = W1[7, 2] = 20.0
    b1[6], b1[7] = -20.0 * 2.0, -20.0 * 3.0
    W2 = np.zeros((3, 8))
    W2[:, :6] = K / eps
    W2[2, 6], W2[2, 7] = 0.5 * bump, -0.5 * bump
    with torch.no_grad():
        p.net[0].weight.copy_(torch.as_tensor(W1))
        p.net[0].bias.copy_(torch.as_tensor(b1))
        p.net[2].weight.copy_(torch.as_tensor(W2))
        p.net[2].bias.zero_()
    return p


def _problem(policy, name="quadratic_lyapunov"):
    spec = get_spec("point-mass")
    P = lyapunov_equation_P(policy)
    return CandidateProblem(name, QuadraticLyapunov(P, 6), policy, spec, spec.domain_lower, spec.domain_upper,
                            LandingTolerances())


@pytest.fixture(scope="module")
def planted():
    policy = _pd_policy(bump=6.0)
    rec = verify_candidate(_problem(policy), VerificationSettings(check_samples=0), 25.0, progress=False)
    return policy, rec


def test_planted_violation_is_never_verified(planted):
    policy, rec = planted
    spec = policy.spec
    P = lyapunov_equation_P(policy)
    violations = _planted_violation_levels(policy, 0.0)  # states in the slab where V_dot > 0 on the true loop
    assert len(violations) > 1000, "the planted bump must break the decrease"
    assert rec["sound"], rec.get("reason")
    assert rec["rounds"] >= 3, "later rounds (which take the earlier rounds' sets as proved) must be exercised"
    assert rec["decay_rate"] > 0  # the default asks V_dot <= -lambda V - delta
    assert rec["level"] < _planted_violation_levels(policy, rec["delta"], rec["decay_rate"]).min(), \
        "a proved set contains a planted violation"
    if rec["counterexample"] is not None:  # a refuting state, when the search met one, is a real one
        x = np.array(rec["counterexample"]["state"])[None]
        with torch.no_grad():
            fx = torch_dynamics(spec, torch.as_tensor(x), policy.clipped(torch.as_tensor(x))).numpy()
        assert 2 * (x @ P @ fx.T).item() + rec["decay_rate"] * (x @ P @ x.T).item() > -rec["delta"]


def test_proved_set_survives_a_dense_independent_sample(planted):
    from certification.verification import CandidateGraph, ClosedLoopBounds, sampled_check
    from certification.verification.search import _branching_map

    policy, rec = planted
    problem = _problem(policy)
    graph = CandidateGraph(problem.candidate)
    bounds = ClosedLoopBounds(graph, policy, problem.spec, _branching_map(graph, policy, problem.spec)[0])
    check = sampled_check(bounds, problem, rec["level"], rec["inner_level"], 1_000_000)
    assert check["inside"] > 10_000 and check["violations"] == 0 and check["worst_vdot"] < 0


def test_without_the_bump_the_level_is_higher_and_a_growing_candidate_fails(planted):
    _, bumped = planted
    clean = _pd_policy(bump=0.0)
    # The bumped level is capped by the violation; the clean one only by the budget
    # (wall time: 40 s leaves a margin for a loaded machine).
    rec = verify_candidate(_problem(clean), VerificationSettings(check_samples=0), 40.0, progress=False)
    assert rec["sound"] and rec["level"] > bumped["level"]
    # A box budget (12 s at 1,000 boxes per second of budget), so the shares below do not
    # depend on the machine's load.
    out = verify_lander(clean, None, VerificationSettings(candidates=("quadratic_lyapunov", "quadratic_half"),
                                                          jacobian_boxes=0, budget_minutes=0.2, boxes_per_minute=60000, check_samples=0,
                                                          sample_states=1000),
                        LandingTolerances(), clean.spec.domain_lower, clean.spec.domain_upper, progress=False,
                        log=lambda m: None)
    assert list(out) == ["quadratic_lyapunov", "quadratic_half"]  # the order asked for
    half = out["quadratic_half"]
    # The cheap candidate goes first with half of the 12 s; what it leaves goes to the next.
    assert half["budget_seconds"] == pytest.approx(6.0, abs=0.5) and half["seconds"] < 1.0
    assert out["quadratic_lyapunov"]["budget_seconds"] > 11.0 and out["quadratic_lyapunov"]["sound"]
    A = closed_loop_jacobian(clean, clean.spec).numpy()
    if np.linalg.eigvalsh(A + A.T).max() > 0:  # 1/2 x^T x grows along some direction near the target
        assert not half["sound"] and half["growth_rate"] > 0


def _quadratic_on_true_loop(policy, X):
    """(V, V_dot) of the Lyapunov-equation quadratic at states X on the true closed loop."""
    P = lyapunov_equation_P(policy)
    with torch.no_grad():
        f = torch_dynamics(policy.spec, torch.as_tensor(X), policy.clipped(torch.as_tensor(X))).numpy()
    return np.einsum("ij,jk,ik->i", X, P, X), 2 * np.einsum("ij,jk,ik->i", X, P, f)


def _planted_violation_levels(policy, delta, rate=0.0):
    """V (the Lyapunov-equation quadratic) at sampled states of the planted slab where
    V_dot > -rate V - delta on the true loop: no proved level may reach their minimum."""
    spec = policy.spec
    rng = np.random.default_rng(0)
    X = rng.uniform(spec.domain_lower, spec.domain_upper, (400_000, 6))
    X[:, 2] = rng.uniform(2.0, 3.0, len(X))
    X[:, 3:] *= 0.2
    v, vd = _quadratic_on_true_loop(policy, X)
    return v[vd + rate * v > -delta]


def test_a_weak_planted_violation_is_never_verified():
    """A push of 1.78 N on the slab makes V_dot barely positive there: at most about +0.03,
    near z = 2.1 m, vz = 0.9 m/s, against about +17 for the 6 N push of ``planted``. A verifier
    that accepted a box on an upper bound of V_dot a few hundredths above -delta (a slack
    in the acceptance, a bound too low by that much) proves a level past it: accepting at
    <= +0.05 instead of <= -delta proved c = 8.70 here, and passed the 6 N tests, whose
    violation lies far above such a slack. No decay rate is asked here (rate_fraction 0):
    lambda V, about 1 at these levels, would refuse those boxes whatever the slack."""
    policy = _pd_policy(bump=1.78)
    rec = verify_candidate(_problem(policy), VerificationSettings(check_samples=0, rate_fraction=0.0), 25.0,
                           progress=False)
    levels, vdots = _violations_in_the_vertical_plane(policy, rec["delta"])
    assert len(levels) > 100 and 0 < vdots.max() < 0.05, "the planted violation must be weak and present"
    assert rec["sound"], rec.get("reason")
    assert rec["level"] < levels.min(), "a proved set contains a weak planted violation"


def _violations_in_the_vertical_plane(policy, delta):
    """(V, V_dot) of the Lyapunov-equation quadratic at the states of a grid over the plane
    x = y = vx = vy = 0 (z 2-2.5 m, vz 0-2 m/s, inside D) where V_dot > -delta on the true
    loop. The weak push's violation is centred on that plane (the law is symmetric in the
    lateral axes), so its least levels lie there."""
    z, vz = np.meshgrid(np.linspace(2.0, 2.5, 501), np.linspace(0.0, 2.0, 801))
    X = np.zeros((z.size, 6))
    X[:, 2], X[:, 5] = z.ravel(), vz.ravel()
    v, vd = _quadratic_on_true_loop(policy, X)
    bad = vd > -delta
    return v[bad], vd[bad]


def test_a_search_resumed_from_its_checkpoint_stays_sound(planted, tmp_path):
    """A search cut short and resumed from its checkpoint (the queue, the boxes set aside
    for later rounds, the earlier rounds' proof) proves no level beyond the planted
    violation, and gets at least as far as the first part alone."""
    policy, _ = planted
    ck, said = tmp_path / "verify.ckpt", []
    # Box budgets (1,000 boxes per second of budget), so a loaded machine cuts neither part.
    s = VerificationSettings(check_samples=0, boxes_per_minute=60000)
    first = verify_candidate(_problem(policy), s, 4.0, ck, progress=False)
    assert ck.exists()
    resumed = verify_candidate(_problem(policy), s, 12.0, ck, progress=False, log=said.append)
    assert any("resuming" in m for m in said), said
    assert resumed["sound"] and resumed["level"] >= first["level"]
    assert resumed["level"] < _planted_violation_levels(policy, resumed["delta"], resumed["decay_rate"]).min()


def test_the_parts_beyond_a_box_cover_what_lies_outside_it_and_nothing_inside():
    """A later round bounds only the parts of its tiles beyond the last round's box
    (_beyond): every point of a tile outside that box must lie in a part, no part may
    reach inside, and the parts with the tile's inside make up its volume exactly."""
    from certification.verification.search import _beyond

    rng = np.random.default_rng(4)
    half = np.array([1.0, 2.0, 0.5])
    zc = rng.uniform(-3, 3, (300, 3))
    zr = rng.uniform(0.05, 2.0, (300, 3))
    zc[:20], zr[:20] = 0.0, 0.5 * half  # inside: nothing is left of them
    pc, pr = _beyond(zc, zr, half)
    assert np.all(np.any((pc - pr >= half - 1e-12) | (pc + pr <= -half + 1e-12), 1)), "a part reaches inside"
    count = 0
    for c, r in zip(zc, zr):
        mc, mr = _beyond(c[None], r[None], half)  # this tile's parts
        count += len(mc)
        assert np.all((mc - mr >= c - r - 1e-12) & (mc + mr <= c + r + 1e-12)), "a part leaves its tile"
        x = c + r * rng.uniform(-1, 1, (2000, 3))
        outside = np.any(np.abs(x) > half, 1)
        held = np.any(np.all(np.abs(x[:, None, :] - mc[None]) <= mr[None] + 1e-12, 2), 1)
        assert held[outside].all()
        inside_vol = np.prod(np.clip(np.minimum(c + r, half) - np.maximum(c - r, -half), 0, None))
        assert np.prod(2 * mr, 1).sum() + inside_vol == pytest.approx(np.prod(2 * r), rel=1e-9)
    assert count == len(pc)


def test_floors_rise_only_for_boxes_inside_the_earlier_rounds_box():
    from certification.verification.search import _floors, _in_prior

    prior = {"level": 0.5, "domain_lower": [-1.0] * 6, "domain_upper": [1.0] * 6}
    lo = np.array([[-0.5] * 6, [-0.5] * 6, [-1.5] + [-0.5] * 5, [2.0] * 6])
    ev = {"x_lo": lo, "x_hi": lo + 0.9, "V_lo": np.array([0.1, 0.7, 0.1, 0.2])}
    # inside and below the level: raised to it; inside and above: kept; across the
    # earlier box's face, or outside it: V's lower bound, since no proof covers them.
    assert _in_prior(ev, prior).tolist() == [True, True, False, False]
    assert _floors(ev["V_lo"], _in_prior(ev, prior), prior).tolist() == [0.5, 0.7, 0.1, 0.2]
    assert not _in_prior(ev, None).any()
    assert _floors(ev["V_lo"], _in_prior(ev, None), None).tolist() == ev["V_lo"].tolist()


def test_level_bins_carried_to_a_new_round_never_get_better():
    from certification.verification.search import _rebin, reach_time

    rng = np.random.default_rng(3)
    old_edges = np.geomspace(1e-3, 4e-3, 65)
    old = -rng.uniform(0.5, 2.0, 64)
    new_edges = np.geomspace(1e-3, 1.6e-2, 65)
    new = _rebin(old_edges, old, new_edges)
    for k in range(64):  # each new bin is at least as bad as every old bin it overlaps
        overlap = (old_edges[:-1] < new_edges[k + 1]) & (old_edges[1:] > new_edges[k])
        assert (new[k] == old[overlap].max()) if overlap.any() else new[k] == -np.inf
    # So the time bound to cross the old range never shrinks when it is read on the new bins.
    assert reach_time(1e-3, 4e-3, new_edges, new) >= reach_time(1e-3, 4e-3, old_edges, old) * (1 - 1e-12)


def test_adversarial_search_finds_the_planted_violation():
    from certification.certificates import adversarial_search

    policy = _pd_policy(bump=6.0)
    spec = policy.spec
    V = QuadraticLyapunov(lyapunov_equation_P(policy), 6)
    starts = spec.sample_initial_states(np.random.default_rng(1), 4000) * 0.5
    lo, hi = spec.domain_lower * 0.5, spec.domain_upper * 0.5
    found = adversarial_search(V, policy, spec, starts, lo, hi, steps=60)
    clean = adversarial_search(V, _pd_policy(bump=0.0), spec, starts, lo, hi, steps=60)
    assert found["worst_vdot"] > 0 and 1.9 < found["state"][2] < 3.1  # in the bump's slab
    assert clean["worst_vdot"] < found["worst_vdot"]


def test_sos_region_of_a_near_linear_loop_is_its_lyapunov_ellipsoid():
    """The PD law is almost linear, so its degree-1 surrogate is the law itself: the SOS
    program must certify the whole fit box for the P of A^T P + P A = -I."""
    from scipy.linalg import solve_continuous_lyapunov

    from certification.sos import SURROGATE_CAVEAT, roa_certificate

    policy = _pd_policy(bump=0.0)
    spec = policy.spec
    roa = roa_certificate(policy, spec, degree=1, radius=0.05, solver="scs", check_samples=5000)
    A = closed_loop_jacobian(policy, spec).numpy()
    np.testing.assert_allclose(roa["P"], solve_continuous_lyapunov(A.T, -np.eye(6)), rtol=1e-3, atol=1e-6)
    assert roa["roa_rho"] == pytest.approx(roa["roa_rho_box_limit"], rel=1e-6)
    assert roa["check_positive_vdot_true_closed_loop"] == 0 and roa["caveat"] == SURROGATE_CAVEAT


def test_bounds_on_two_processes_equal_the_serial_ones():
    """The pool cuts a call's boxes into parts, one per process; each box's bounds are its
    own, so the two results agree to float64 rounding (BLAS blocks differently)."""
    from certification.verification import CandidateGraph, ClosedLoopBounds
    from certification.verification.graph import _evaluate_np
    from certification.verification.search import _branching_map

    policy = _pd_policy(bump=6.0)
    problem = _problem(policy)
    graph = CandidateGraph(problem.candidate)
    bounds = ClosedLoopBounds(graph, policy, problem.spec, _branching_map(graph, policy, problem.spec)[0])
    rng = np.random.default_rng(3)
    zc = rng.normal(size=(300, 6)) * 0.5
    zr = np.abs(rng.normal(size=(300, 6))) * 0.05
    serial = _evaluate_np(bounds, zc, zr, True, 64, 1e-3, 1e-6)
    threads = torch.get_num_threads()
    bounds.start_pool(2)
    try:
        pooled = _evaluate_np(bounds, zc, zr, True, 64, 1e-3, 1e-6)
        assert bounds._pool is not None and torch.get_num_threads() == 1  # the workers ran, one thread here
    finally:
        bounds.close_pool()
    assert torch.get_num_threads() == threads
    assert set(pooled) == set(serial)
    for key in serial:
        np.testing.assert_allclose(pooled[key], serial[key], rtol=1e-9, atol=1e-12, err_msg=key)
    assert bounds.boxes_bounded == 600


def _quartic(policy):
    """A quartic candidate: the Lyapunov quadratic plus positive-definite quartic terms."""
    from certification.lyapunov import PolynomialLyapunov

    rng = np.random.default_rng(11)
    P = lyapunov_equation_P(policy)
    A = rng.normal(size=(27, 27))
    M = 0.05 * (A @ A.T) / 27
    M[:6, :6] += P
    return PolynomialLyapunov(M, 6)


@pytest.mark.parametrize("name", ["nnlf", "quadratic_lyapunov", "sos_quartic"])
def test_closed_loop_bounds_hold_on_sampled_states(name):
    """The whole graph the search bounds (policy with its hover pin, the saturation, the
    dynamics and the candidate's V_dot, dual-tightened where asked): on 256 boxes from a
    thousandth of D to D around the target, every sampled state (64 random points and the
    64 corners of each box) lies within the bounds of x, V and V_dot."""
    from certification.lyapunov import NeuralLyapunov, default_input_scale
    from certification.verification import CandidateGraph, ClosedLoopBounds
    from certification.verification.search import _branching_map

    policy = _pd_policy(bump=6.0)
    spec = policy.spec
    torch.manual_seed(3)
    candidate = (NeuralLyapunov(6, (16, 16, 16), input_scale=default_input_scale(spec)).double() if name == "nnlf"
                 else _quartic(policy) if name == "sos_quartic"
                 else QuadraticLyapunov(lyapunov_equation_P(policy), 6))
    graph = CandidateGraph(candidate)
    T, _ = _branching_map(graph, policy, spec)
    bounds = ClosedLoopBounds(graph, policy, spec, T)
    rng = np.random.default_rng(7)
    B = 256
    u = rng.normal(size=(B, 6))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    radius = 10.0 ** rng.uniform(-3, 0, (B, 1))
    zc, zr = torch.as_tensor(u * radius), torch.as_tensor(np.repeat(radius / 4 / np.sqrt(6), 6, 1))
    s = np.concatenate([rng.uniform(-1, 1, (64, B, 6)),
                        np.broadcast_to(np.array(list(itertools.product([-1.0, 1.0], repeat=6)))[:, None], (64, B, 6))])
    X = ((zc.numpy()[None] + zr.numpy()[None] * s) @ T.numpy().T)  # [128, B, 6]
    v, vd = (a.reshape(len(s), B) for a in bounds.true_values(X.reshape(-1, 6)))
    # rho at V's median makes V's upper bound tightened where it straddles rho; delta None
    # makes V_dot's upper bound and V's lower bound tightened on every box, and a delta
    # the search's early stops for V_dot.
    out = bounds.evaluate(zc, zr, True, float(np.median(v)), None, chunk=100)
    tol = lambda a: 1e-12 * (1.0 + np.abs(a))  # the float64 samples' own rounding
    assert np.all(X >= out["x_lo"].numpy()[None] - tol(X)) and np.all(X <= out["x_hi"].numpy()[None] + tol(X))
    assert np.all(v >= out["V_lo"].numpy()[None] - tol(v)) and np.all(v <= out["V_hi"].numpy()[None] + tol(v))
    assert np.all(vd <= out["Vd_hi"].numpy()[None] + tol(vd))
    assert all(np.isfinite(out[k].numpy()).all() for k in ("V_lo", "V_hi", "Vd_hi"))  # not vacuous
    decided = bounds.evaluate(zc, zr, True, float(np.median(v)), 1e-3)  # with early stops against -delta
    assert np.all(vd <= decided["Vd_hi"].numpy()[None] + tol(vd))
    assert np.array_equal(decided["Vd_hi"].numpy() <= -1e-3, out["Vd_hi"].numpy() <= -1e-3)
    assert 0 < int((out["Vd_hi"].numpy() <= -1e-3).sum()) < B  # both kinds of boxes are met
    # With a decay rate lambda, Vd_hi bounds V_dot + lambda V from one form: it holds on the
    # samples, and it is tighter than V_dot's bound plus lambda times V's on most boxes.
    lam = 0.7
    rated = bounds.evaluate(zc, zr, True, float(np.median(v)), None, chunk=100, rate=lam)
    assert np.all(vd + lam * v <= rated["Vd_hi"].numpy()[None] + tol(vd + lam * v))
    apart = out["Vd_hi"].numpy() + lam * out["V_hi"].numpy()
    assert np.isfinite(rated["Vd_hi"].numpy()).all()
    assert np.mean(rated["Vd_hi"].numpy() < apart - 1e-9 * np.abs(apart)) > 0.5


def test_fused_second_order_operations_are_as_tight_as_their_compositions():
    """tanh_and_slope's own expansion of 1 - tanh^2 and the fused sum of products are
    faster forms of 1 - h^2 and (h * y).sum(): where the inputs are narrow (the search's
    boxes near the target) they must not be looser than those compositions (the slope,
    whose remainder is its own, by at most 1 % on 1 % of them)."""
    x, X, y, Y = _random_inputs(4, form=TaylorForm)
    W = torch.randn(4, N, dtype=F64, generator=torch.Generator().manual_seed(4))
    z = x.matmul(W)
    lo, hi = z.bounds()
    narrow = ((hi - lo) < TaylorForm.WIDE).all(-1)
    assert 1000 < int(narrow.sum()) < BOXES  # both kinds of boxes are met
    h, slope = z.tanh_and_slope()
    composed = 1.0 - h.square()
    width = lambda f: (f.bounds()[1] - f.bounds()[0])[narrow]
    ratio = width(slope) / width(composed)  # its own remainder: at most 1 % wider in the 99th percentile
    assert float(ratio.median()) <= 1.0 + 1e-9 and float(torch.quantile(ratio, 0.99)) <= 1.01
    dy = y.matmul(W)
    for fused, plain in ((sum_of_products(h, h), h.square().sum().to_quadratic()),
                         (sum_of_products(h, slope * dy), h.product(slope * dy).sum().to_quadratic())):
        (flo, fhi), (plo, phi) = fused.bounds(), plain.bounds()
        assert float(torch.quantile(((fhi - flo) / (phi - plo))[narrow], 0.99)) <= 1.0 + 1e-6


def test_relaxing_only_the_wide_quantities_gives_the_bounds_of_relaxing_all(monkeypatch):
    """tanh, sin, cos and tanh's slope relax only the quantities with a wide input in some
    box; each quantity's enclosure is its own, so the bounds are those of relaxing them
    all (to the last bits of the library's tanh, whose vector and scalar paths differ)."""
    from certification.verification import enclosures

    x, *_ = _random_inputs(5, count=1, form=TaylorForm)
    W = torch.randn(6, N, dtype=F64, generator=torch.Generator().manual_seed(5))
    z = x.matmul(W * torch.tensor([[1.0], [1.0], [1e-4], [1e-4], [1e-4], [1e-4]], dtype=F64))
    lo, hi = z.bounds()
    wide = ~((hi - lo) < TaylorForm.WIDE)
    assert wide[:, :2].any(0).all() and not wide[:, 2:].any()  # the case meant: two of six wide
    outputs = lambda: [*z.tanh_and_slope(), z.tanh(), z.sin(), z.cos()]
    part = outputs()
    monkeypatch.setattr(enclosures, "_wide_columns", lambda narrow: None)
    for name, p, a in zip(("tanh of tanh_and_slope", "slope", "tanh", "sin", "cos"), part, outputs()):
        for bp, ba in zip(p.bounds(), a.bounds()):
            torch.testing.assert_close(bp, ba, rtol=1e-12, atol=1e-14, msg=name)


def test_retained_memory_keeps_a_freed_tensor_in_the_heap_for_the_next_one():
    """retain_freed_memory (called by the verifier) makes glibc serve a 10 MB tensor from
    its heap and keep the block there once freed, so the next tensor of that size reuses
    those warm pages instead of mapping (and page-faulting) fresh ones (one a little smaller
    here: the freed block of exactly the same size fits only when its address happens to
    suit torch's 64-byte alignment); glibc's default
    maps such a block and unmaps it at once. Read from glibc's own counters (mallinfo2)
    in a child process per setting, since the setting is process-wide. (Counting page
    faults instead proved machine-dependent: the default's adaptive threshold sometimes
    keeps blocks too.)"""
    import subprocess
    import sys

    script = """
import ctypes, sys, torch
from controllers.training_loop import retain_freed_memory
class Info(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                "fsmblks", "uordblks", "fordblks", "keepcost")]
libc = ctypes.CDLL("libc.so.6")
libc.mallinfo2.restype = Info
if sys.argv[1] == "kept":
    assert retain_freed_memory()
def counters():  # bytes in mapped blocks, bytes free in the heap, the heap's size
    m = libc.mallinfo2()
    return [m.hblkhd, m.fordblks, m.arena]
rows = [counters()]
t = torch.ones(1_310_720, dtype=torch.float64)
rows.append(counters())
del t
rows.append(counters())
t = torch.full((1_300_000,), 2.0, dtype=torch.float64)  # a little smaller: room for torch's alignment
rows.append(counters())
print(rows)
"""
    if not sys.platform.startswith("linux"):
        pytest.skip("glibc's malloc settings apply on Linux only")
    try:
        import ctypes
        ctypes.CDLL("libc.so.6").mallinfo2
    except (OSError, AttributeError):
        pytest.skip("needs glibc >= 2.33 (mallinfo2)")
    import ast
    runs = {m: ast.literal_eval(subprocess.run([sys.executable, "-c", script, m], capture_output=True, text=True,
                                               check=True).stdout.strip().splitlines()[-1])
            for m in ("kept", "default")}
    MB = 1 << 20
    (m0, _, _), (m1, f1, a1), (m2, f2, a2), (m3, f3, a3) = runs["kept"]
    assert m1 - m0 < MB, "kept: the tensor must come from the heap, not a mapping"
    assert f2 - f1 >= 10 * MB, "kept: the freed block must stay in the heap"
    assert f2 - f3 >= 9 * MB and a3 == a2 and m3 == m2, "kept: the next tensor must reuse it"
    (m0, _, _), (m1, f1, _), (m2, f2, _), _ = runs["default"]
    assert m1 - m0 >= 10 * MB and m2 - m0 < MB and f2 - f1 < MB, "the default maps the block and unmaps it"


# ----------------------------------------------------------------------------- latent defects
@pytest.mark.parametrize("order", ["x + u", "u + x", "x - u", "u - x"])
def test_a_sum_of_a_form_without_symbols_and_one_with_them_encloses_in_either_order(order):
    """x carries only the box's coordinates; u = tanh(W x) with its remainders made symbols
    of their own (as the policy's thrust is). The sum must hold the true values however the
    operands are ordered: built with the left operand's layout, x + u read u's symbol rows
    as second-order coefficients and broke its bounds on most boxes."""
    x, X = _random_inputs(5, count=1, form=TaylorForm)
    W = torch.randn(N, N, dtype=F64, generator=torch.Generator().manual_seed(5))
    u, U = x.matmul(W).tanh().with_fresh_symbols(), torch.tanh(X @ W.T)
    form = {"x + u": x + u, "u + x": u + x, "x - u": x - u, "u - x": u - x}[order]
    true = {"x + u": X + U, "u + x": U + X, "x - u": X - U, "u - x": U - X}[order]
    assert form.d == u.d
    assert _encloses(form, true) == 0


def test_forms_of_different_kinds_are_not_combined():
    a, _ = _random_inputs(6, count=1, form=AffineForm)
    t, _ = _random_inputs(6, count=1, form=TaylorForm)
    with pytest.raises(TypeError, match="cannot combine enclosures"):
        a + t


def _nan_nnlf():
    """An NNLF with one NaN weight: every bound it gives is NaN."""
    from certification.lyapunov import NeuralLyapunov, default_input_scale

    V = NeuralLyapunov(layers=(8, 8), input_scale=default_input_scale(get_spec("point-mass"))).double()
    with torch.no_grad():
        next(V.parameters()).view(-1)[3] = float("nan")
    return V


def test_a_box_whose_bounds_are_nan_proves_nothing():
    """Fail closed: a NaN lower bound of V is no floor, a NaN upper bound no proof, and a
    minimum over a NaN box is unknown (-inf), never the other boxes' minimum."""
    from certification.verification import CandidateGraph, ClosedLoopBounds, minimum_of_v, v_at_most
    from certification.verification.search import _floors

    floors = _floors(np.array([np.nan, 2.0]), np.array([False, False]), None)
    assert floors[0] == -np.inf and floors[1] == 2.0
    policy = _pd_policy()
    graph = CandidateGraph(_nan_nnlf())
    bounds = ClosedLoopBounds(graph, policy, policy.spec, torch.eye(6, dtype=F64))
    lo, hi = -0.1 * np.ones(6), 0.1 * np.ones(6)
    assert v_at_most(bounds, lo, hi, 1.0, seconds=2.0) is not True
    assert minimum_of_v(bounds, lo[None], hi[None], seconds=1.0)["lower"] == -np.inf


def test_split_halves_cover_their_box_exactly():
    """The two halves of a split, as exact real intervals [c - r, c + r], hold the whole
    box: rounded centres with unwidened half-widths left ulp-wide gaps at the cut."""
    from fractions import Fraction

    from certification.verification.search import _split, box_from_bounds

    rng = np.random.default_rng(0)
    zc = rng.uniform(-3, 3, (2000, 1)) * 10.0 ** rng.integers(-6, 3, (2000, 1))
    zr = np.abs(zc) * rng.uniform(1e-9, 1.0, (2000, 1))
    cc, cr = _split(zc, zr, np.zeros(2000, int))
    gaps = 0
    for k in range(2000):
        c, r = Fraction(zc[k, 0]), Fraction(zr[k, 0])
        c1, r1, c2, r2 = (Fraction(v) for v in (cc[k, 0], cr[k, 0], cc[2000 + k, 0], cr[2000 + k, 0]))
        covered = c1 - r1 <= c - r and c2 + r2 >= c + r and c1 + r1 >= c2 - r2
        gaps += not covered
    assert gaps == 0
    lo, hi = zc[:, 0] - zr[:, 0], zc[:, 0] + zr[:, 0]
    c, r = box_from_bounds(lo, hi)
    assert all(Fraction(c[k]) - Fraction(r[k]) <= Fraction(lo[k]) and Fraction(c[k]) + Fraction(r[k]) >= Fraction(hi[k])
               for k in range(2000))


def test_the_state_form_holds_the_exact_image_of_its_box():
    """x = T z over a box: the form's centre and columns are rounded, so its radius must
    cover the difference from the exact T z at every corner (it was 0)."""
    from fractions import Fraction

    from certification.verification import CandidateGraph, ClosedLoopBounds

    policy = _pd_policy()
    g = torch.Generator().manual_seed(2)
    T = torch.randn(6, 6, dtype=F64, generator=g) * 10.0 ** torch.randint(-3, 3, (6, 1), generator=g)
    bounds = ClosedLoopBounds(CandidateGraph(QuadraticLyapunov(num_states=6)), policy, policy.spec, T)
    zc = torch.randn(200, 6, dtype=F64, generator=g) * 3
    zr = zc.abs() * torch.rand(200, 6, dtype=F64, generator=g)
    form, _, _ = bounds._state(zc, zr, T, 1)
    Tq = [[Fraction(float(v)) for v in row] for row in T]
    misses = 0
    for b in range(0, 200, 10):
        for s in itertools.product([-1, 1], repeat=6):
            z = [Fraction(float(zc[b, j])) + s[j] * Fraction(float(zr[b, j])) for j in range(6)]
            for i in range(6):
                exact = sum(Tq[i][j] * z[j] for j in range(6))
                value = Fraction(float(form.c[b, i])) + sum(s[j] * Fraction(float(form.g[b, j, i])) for j in range(6))
                misses += abs(exact - value) > Fraction(float(form.r[b, i]))
    assert misses == 0


def test_a_box_budget_proves_the_same_levels_twice():
    """With verification.boxes_per_minute the budget counts boxes: two runs of the same
    candidates prove the same levels with the same box counts, whatever the load."""
    policy = _pd_policy(bump=0.0)
    s = VerificationSettings(candidates=("quadratic_lyapunov",), budget_minutes=0.1, boxes_per_minute=60000,
                             jacobian_boxes=0, check_samples=0, sample_states=1000, processes=1)
    runs = [verify_lander(policy, None, s, LandingTolerances(), policy.spec.domain_lower, policy.spec.domain_upper,
                          progress=False, log=lambda m: None)["quadratic_lyapunov"] for _ in range(2)]
    assert runs[0]["sound"] and runs[0]["budget_kind"].startswith("boxes")
    for key in ("level", "inner_level", "boxes", "tolerance_box_multiple", "inner_box_half_widths"):
        assert runs[0][key] == runs[1][key], key
    assert not runs[0]["wall_guard_fired"]


def test_a_resumed_verification_charges_its_checkpoints_seconds_to_the_shared_budget(tmp_path):
    """verify_lander run again on its own checkpoints (a stage resumed after a stop): the
    seconds the first candidate's checkpoint brings count against the shared budget, so
    the next candidate gets the share it had in the first run, not the first's too."""
    policy = _pd_policy(bump=0.0)
    S = 2.0 * lyapunov_equation_P(policy)  # a second quadratic, verified after the first
    s = VerificationSettings(candidates=("quadratic_lyapunov", "quadratic_lqr"), budget_minutes=0.1,
                             boxes_per_minute=60000, jacobian_boxes=0, check_samples=0, sample_states=1000,
                             processes=1)
    runs = [verify_lander(policy, None, s, LandingTolerances(), policy.spec.domain_lower, policy.spec.domain_upper,
                          checkpoint_dir=tmp_path, progress=False, log=lambda m: None, terminal_S=S)
            for _ in range(2)]
    first, again = runs
    assert first["quadratic_lyapunov"]["resumed_seconds"] == 0.0
    assert again["quadratic_lyapunov"]["resumed_seconds"] > 0.5, "the second run did not resume"
    assert first["quadratic_lqr"]["budget_seconds"] < 5.5  # the first candidate spent part of its half of 12 s
    for name in ("quadratic_lyapunov", "quadratic_lqr"):
        assert again[name]["budget_seconds"] == pytest.approx(first[name]["budget_seconds"], abs=0.05), name


def test_the_quartic_candidate_is_positive_and_its_derivative_is_its_gradient_along_f():
    from certification.lyapunov import PolynomialLyapunov

    V = _quartic(_pd_policy())
    x = torch.randn(500, 6, dtype=F64, requires_grad=True)
    xdot = torch.randn(500, 6, dtype=F64)
    v, vd = V.value_and_derivative(x, xdot)
    grad, = torch.autograd.grad(v.sum(), x)
    assert torch.allclose(vd, (grad * xdot).sum(-1), rtol=1e-10, atol=1e-12)
    assert bool((v > 0).all()) and torch.allclose(V(x), v)
    assert float(V(torch.zeros(1, 6, dtype=F64))) == 0.0
    with pytest.raises(ValueError, match="positive definite"):
        PolynomialLyapunov(-np.eye(27), 6)


def test_the_sos_quartic_of_a_well_damped_loop_is_proved_on_the_true_loop():
    """The SOS program's quartic (candidates.sos_quartic, on a degree-1 surrogate fitted on
    the tolerances' box) of the PD law: the verifier proves a set of it on the true loop,
    a real share of the tolerances' box, which the sampled cross-check does not refute;
    the record names the program's surrogate and status."""
    pol = _pd_policy()
    s = VerificationSettings(candidates=("sos_quartic",), budget_minutes=0.2, boxes_per_minute=60000,
                             jacobian_boxes=0, check_samples=20000, sample_states=1000, processes=1)
    rec = verify_lander(pol, None, s, LandingTolerances(), pol.spec.domain_lower, pol.spec.domain_upper,
                        progress=False, log=lambda m: None)["sos_quartic"]
    assert rec["sound"] and rec["tolerance_box_multiple"] > 0.2, rec.get("reason")
    assert rec["sampled_check"]["violations"] == 0 and rec["sampled_check"]["inside"] > 0
    prog = rec["sos_program"]
    assert prog["status"].endswith("kSolutionFound") and prog["surrogate"]["degree"] == 1
    assert np.array(rec["M"]).shape == (27, 27)
    with pytest.raises(InputError, match="quartic_surrogate_degree"):
        VerificationSettings(quartic_surrogate_degree=4).validate()


def test_the_sos_quartic_program_stops_at_its_time_limit_and_says_so():
    """A program stopped by verification.quartic_time_limit (Clarabel's own option) makes
    no candidate: the candidate is not sound, and its record names Clarabel's status and
    the setting. CSDP, the other solver, solves the same program; the record names it."""
    from certification.verification.candidates import sos_quartic
    from certification.verification.lander import tolerance_half_widths

    pol = _pd_policy()
    h = tolerance_half_widths(pol.spec, LandingTolerances())
    stopped = sos_quartic(pol, h, VerificationSettings(quartic_time_limit=1e-4))
    assert stopped["M"] is None and "MaxTime" in stopped["status"], stopped["status"]
    assert "quartic_time_limit" in stopped["reason"] and stopped["solver"] == "clarabel"
    s = VerificationSettings(candidates=("sos_quartic",), quartic_time_limit=1e-4, budget_minutes=0.05,
                             boxes_per_minute=60000, jacobian_boxes=0, processes=1)
    rec = verify_lander(pol, None, s, LandingTolerances(), pol.spec.domain_lower, pol.spec.domain_upper,
                        progress=False, log=lambda m: None)["sos_quartic"]
    assert not rec["sound"] and rec["tolerance_box_multiple"] == 0 and "MaxTime" in rec["reason"]
    assert rec["sos_program"]["solver"] == "clarabel"
    csdp = sos_quartic(pol, h, VerificationSettings(quartic_solver="csdp"))
    assert csdp["M"] is not None and csdp["solver"] == "csdp", csdp["reason"]
    assert np.linalg.eigvalsh(csdp["M"]).min() > 0
    with pytest.raises(InputError, match="quartic_solver"):
        VerificationSettings(quartic_solver="mosek").validate()


def test_the_sos_surrogate_expands_sin_and_cos_to_the_order_asked():
    """The rigid body's surrogate equations: sin and cos to first order give f of degree 2
    (thrust times tilt), to third order of degree 4; at a tilt of 0.1 rad the two differ by
    the expansions' higher terms, thrust times (theta^3/6, theta^2/2), only."""
    import pydrake.symbolic as sym

    from certification.sos import _poly_closed_loop

    spec = get_spec("rigid-body")
    x = [sym.Variable(f"x{i}") for i in range(6)]
    C = np.full((6, 2), 0.1)
    degrees = {order: max(sym.Polynomial(e, sym.Variables(x)).TotalDegree()
                          for e in _poly_closed_loop(spec, x, C, 1, order)) for order in (1, 3)}
    assert degrees == {1: 2, 3: 4}
    env = {v: (0.1 if i == 2 else 0.0) for i, v in enumerate(x)}
    first, third = ([e.Evaluate(env) for e in _poly_closed_loop(spec, x, C, 1, order)] for order in (1, 3))
    th, m = 0.1, spec.parameters.mass
    u1, u2 = np.asarray(spec.hover_thrust, float) + 0.1 * th  # u_hat = u_eq + C^T x at this state
    ds, dc = -th ** 3 / 6.0, -th ** 2 / 2.0  # third order minus first: sin, cos
    expected = [0.0, 0.0, 0.0, (u2 * dc - u1 * ds) / m, (u2 * ds + u1 * dc) / m, 0.0]
    np.testing.assert_allclose(np.subtract(third, first), expected, atol=1e-12)
    assert abs(expected[4]) > 0.01
    with pytest.raises(InputError, match="quartic_trig_order"):
        VerificationSettings(quartic_trig_order=2).validate()


def test_a_well_damped_loop_gets_a_proved_funnel_around_the_tolerances_box():
    """The funnel quadratic of a well-damped loop (the PD law): its SDP's level ratio is
    close to the box's own (V = |x/h|^2 gives 6 in six dimensions), and the verifier,
    with a box budget, proves a set {V <= c} that holds the tolerances' whole box, and
    {V <= rho} inside it."""
    from certification.verification.candidates import funnel_quadratic
    from certification.verification.lander import tolerance_half_widths

    pol = _pd_policy()
    spec = pol.spec
    s = VerificationSettings(candidates=("quadratic_funnel",), budget_minutes=0.3, boxes_per_minute=60000,
                             jacobian_boxes=0, check_samples=20000, sample_states=2000, funnel_check_samples=50000)
    h = tolerance_half_widths(spec, LandingTolerances())
    f = funnel_quadratic(pol, h, s)
    assert f["P"] is not None and 6.0 <= f["ratio"] < 10.0 and f["rounds"][-1]["violations"] == 0
    P = f["P"]
    for i in range(6):  # V >= 1 on the box's faces: min over face i of x^T P x = h_i^2 / (P^-1)_ii
        assert h[i] ** 2 / np.linalg.inv(P)[i, i] >= 1.0 - 1e-6
    rec = verify_lander(pol, None, s, LandingTolerances(), spec.domain_lower, spec.domain_upper, progress=False,
                        log=lambda m: None)["quadratic_funnel"]
    assert rec["sound"] and rec["contains_tolerance_box"] and rec["tolerance_box_multiple"] >= 1.0
    assert rec["inner_level"] <= 1.0 and rec["level"] >= f["ratio"]
    assert rec["sampled_check"]["violations"] == 0 and rec["sampled_check"]["inside"] > 1000
    assert rec["funnel_sdp"]["ratio"] == pytest.approx(f["ratio"])


def test_the_funnel_quadratic_of_a_loop_with_a_planted_violation_is_refuted():
    """The PD law with a destabilising position gain along x (u_x = 29 x - 2 v_x): no
    quadratic decreases near the target, so the SDP has no solution and the verifier
    proves nothing; a proof would be wrong."""
    from certification.verification.candidates import funnel_quadratic
    from certification.verification.lander import tolerance_half_widths

    pol = _pd_policy()
    h = tolerance_half_widths(pol.spec, LandingTolerances())
    with torch.no_grad():  # + 30 N/m along x, through the tanh(0.01 x) unit
        pol.net[2].weight[0, 0] += 30.0 / 0.01
    A = closed_loop_jacobian(pol, pol.spec).numpy()
    assert np.linalg.eigvals(A).real.max() > 0  # the planted term makes the target unstable
    s = VerificationSettings(candidates=("quadratic_funnel",), budget_minutes=0.1, boxes_per_minute=60000,
                             jacobian_boxes=0, check_samples=0, sample_states=1000, funnel_check_samples=20000, funnel_rounds=2)
    f = funnel_quadratic(pol, h, s)
    assert f["P"] is None and "no solution" in f["reason"]
    rec = verify_lander(pol, None, s, LandingTolerances(), pol.spec.domain_lower, pol.spec.domain_upper,
                        progress=False, log=lambda m: None)["quadratic_funnel"]
    assert not rec["sound"] and rec["reason"]


@pytest.mark.parametrize("budget", [6.0, 9.0])  # ends between rounds at 6 s, in a round at 9 s
def test_a_finished_search_rerun_on_its_checkpoint_repeats_its_result(tmp_path, budget):
    """A candidate verified, then verified again with the same budget and checkpoint file
    (a stage rerun after its key changed, or after a stop once the candidate was done):
    the second proves what the first did, with the same boxes, whether the search ended in
    a round (its final state is in the file) or between rounds (the file then goes)."""
    policy = _pd_policy(bump=0.0)
    s = VerificationSettings(check_samples=0, boxes_per_minute=60000, checkpoint_seconds=0.5, processes=1)
    ck = tmp_path / "verify.ckpt"
    first = verify_candidate(_problem(policy), s, budget, ck, progress=False)
    again = verify_candidate(_problem(policy), s, budget, ck, progress=False)
    assert first["sound"] and (again["level"], again["boxes"]) == (first["level"], first["boxes"])


def test_the_terminal_excursions_of_a_linear_loop_are_its_exact_solutions_maxima():
    """benchmarks/terminal_excursion.py on the PD law (linear on the tolerances' box: its
    tanh units are linear to 1e-7 there and no thruster saturates): each axis's largest
    excursion equals the largest |x_i(t)| / h_i of the exact solutions expm(A t) x0 at the
    same records, and every draw settles in the box."""
    from scipy.linalg import expm

    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from benchmarks.terminal_excursion import excursions
    from certification.verification.lander import tolerance_half_widths

    policy = _pd_policy()
    h = tolerance_half_widths(policy.spec, LandingTolerances())
    e = excursions(policy, h, draws=64, multiple=1.0, horizon=12.0, seed=0)
    A = closed_loop_jacobian(policy, policy.spec).numpy()
    x0 = np.random.default_rng(0).uniform(-1.0, 1.0, (64, 6)) * h
    exact = np.stack([x0 @ expm(A * 0.05 * k).T for k in range(241)])
    np.testing.assert_allclose(e["worst"], (np.abs(exact) / h).max(axis=(0, 1)), rtol=1e-4)
    assert e["worst"].min() >= 0.9  # the draws themselves fill the box
    # Draws that never leave the box count 0 s; those carried out of it come back.
    assert e["settled_share"] == 1.0 and 0.0 <= e["settle_median"] <= e["settle_max"] < 12.0
    assert e["worst"].max() > 1.0 and e["settle_max"] > 0.0


def test_a_box_is_split_along_its_widest_coordinate_when_the_score_picks_a_thin_one():
    """search._split_dims: the score's choice, unless that coordinate is thinner than
    THIN_SPLIT_RATIO x the box's widest (a saturated thrust moves a coordinate's dependence
    into the relaxation's errors, and its score is then near 0 however wide the box is)."""
    from certification.verification.search import THIN_SPLIT_RATIO, _split_dims

    zr = np.array([[5.8e-9, 2.3e-8, 2.3e-8, 2.3e-8, 0.39, 3.7e-7],
                   [0.1, 0.2, 0.3, 0.05, 0.1, 0.1],
                   [1.0, THIN_SPLIT_RATIO * 2.0, 1.0, 1.0, 1.0, 1.0]])
    score = np.array([[1.4e-7, 1.6e-7, 1.1e-7, 1.0e-7, 1.5e-7, 1.6e-7],   # picks 1 (thin): the widest, 4
                      [0.0, 0.0, 0.0, 5.0, 0.0, 0.0],                      # picks 3, not thin: kept
                      [0.0, 9.0, 0.0, 0.0, 0.0, 0.0]])                     # picks 1, above the ratio: kept
    assert _split_dims(score, zr).tolist() == [4, 3, 1]


def test_the_split_score_shares_the_relaxation_error_by_squared_width():
    """ClosedLoopBounds.split_score: V_dot's sensitivity, plus, for the kinds the setting
    names, its relaxation error (the fresh symbols' |g| and the remainder) shared among
    the box's coordinates in proportion to their squared half-widths, so that a wide side
    whose dependence the saturation moved into those errors is split. A bad setting is a
    one-line error naming it."""
    from certification.lyapunov import NeuralLyapunov, default_input_scale
    from certification.verification import CandidateGraph, ClosedLoopBounds
    from certification.verification.search import _branching_map

    policy = _pd_policy(bump=6.0)
    spec = policy.spec
    torch.manual_seed(3)
    quadratic = CandidateGraph(QuadraticLyapunov(lyapunov_equation_P(policy), 6))
    nnlf = CandidateGraph(NeuralLyapunov(6, (8, 8), input_scale=default_input_scale(spec)).double())
    rng = np.random.default_rng(4)
    zc = torch.as_tensor(rng.normal(size=(32, 6)) * 10.0)  # far enough out that the thrust saturates
    zr = torch.as_tensor(rng.uniform(0.1, 3.0, (32, 6)))
    for graph, shared_by_default in ((quadratic, True), (nnlf, False)):
        T, _ = _branching_map(graph, policy, spec)
        scores = {}
        for share in ("none", "quadratics", "all"):
            b = ClosedLoopBounds(graph, policy, spec, T, split_error_share=share)
            forms = b._forms(zc, zr, T, True)[2]
            scores[share] = b.evaluate(zc, zr, True)["score"].numpy()
        sens = forms.sensitivity()[:, :6].numpy()
        error = (forms.g[:, 6:].abs().sum(-1) + forms.r).numpy()
        w2 = zr.numpy() ** 2
        shared = sens + error[:, None] * w2 / w2.sum(1, keepdims=True)
        assert error.max() > 0.1 * sens.max()  # the boxes relax something: the share is not vacuous
        np.testing.assert_allclose(scores["none"], sens, rtol=1e-12)
        np.testing.assert_allclose(scores["all"], shared, rtol=1e-12)
        np.testing.assert_allclose(scores["quadratics"], shared if shared_by_default else sens, rtol=1e-12)
    with pytest.raises(ValueError, match="split_error_share"):
        ClosedLoopBounds(quadratic, policy, spec, torch.eye(6, dtype=F64), split_error_share="yes")
    with pytest.raises(InputError, match="split_error_share"):
        VerificationSettings(split_error_share="yes").validate()


def test_the_level_wise_time_with_a_decay_rate_is_the_time_of_its_differential_bound():
    """reach_time with rate lambda: where V_dot = w_k - lambda V on each level bin (the
    bound taken with equality), V falls from c to rho in exactly the time it returns;
    simple_reach_time does the same for V_dot = -lambda V - delta. Checked against the
    quadrature of dt = dV / -V_dot over a fine grid of levels."""
    from certification.verification.search import reach_time, simple_reach_time

    edges = np.geomspace(1e-3, 1.0, 9)
    worst = -np.linspace(1e-4, 3e-3, 8)
    lam, rho, c = 0.8, 2e-3, 0.7
    v = np.geomspace(rho, c, 2_000_001)
    k = np.minimum(np.searchsorted(edges, v, side="right") - 1, len(worst) - 1)

    def time(vdot):
        return float(np.sum(np.diff(v) * 0.5 * (1 / -vdot[1:] + 1 / -vdot[:-1])))

    assert reach_time(rho, c, edges, worst, lam) == pytest.approx(time(worst[k] - lam * v), rel=1e-4)
    assert reach_time(rho, c, edges, worst, 0.0) == pytest.approx(time(worst[k]), rel=1e-4)
    assert simple_reach_time(rho, c, 1e-3, lam) == pytest.approx(time(-lam * v - 1e-3), rel=1e-6)
    assert simple_reach_time(rho, c, 1e-3, 0.0) == pytest.approx((c - rho) / 1e-3)


def test_a_proved_decay_rate_bounds_the_time_drake_landings_take_into_the_inner_level():
    """The PD loop verified with verification.rate_fraction 0.5: the proof V_dot <=
    -lambda V - delta survives an independent sample, its time bound into {V <= rho} is
    several times shorter than the bound from delta alone (the same set), and Drake
    landings from the proved set's boundary reach {V <= rho} within it."""
    from certification.monte_carlo import funnel_landings

    pol = _pd_policy()
    spec = pol.spec
    recs = {}
    for rate in (0.0, 0.5):
        s = VerificationSettings(candidates=("quadratic_lyapunov",), budget_minutes=0.1, boxes_per_minute=60000,
                                 jacobian_boxes=0, check_samples=20000, sample_states=1000, processes=1,
                                 rate_fraction=rate)
        recs[rate] = verify_lander(pol, None, s, LandingTolerances(), spec.domain_lower, spec.domain_upper,
                                   progress=False, log=lambda m: None)["quadratic_lyapunov"]
    plain, rated = recs[0.0], recs[0.5]
    assert plain["sound"] and rated["sound"] and rated["level"] > 1.2 * rated["inner_level"]
    assert rated["decay_rate"] == pytest.approx(-0.5 * rated["growth_rate"]) and plain["decay_rate"] == 0.0
    check = rated["sampled_check"]
    assert check["inside"] > 1000 and check["decay_violations"] == 0 and check["violations"] == 0
    bound = rated["landing_time_bound"]
    assert bound == rated["reach_time_bound"] and 3 * bound < plain["landing_time_bound"]
    drake = funnel_landings(pol, np.asarray(rated["P"]), rated["level"], LandingTolerances(), 12, 1.5 * bound,
                            seed=3, inner_level=rated["inner_level"])
    assert drake["reached_inner"] == 12 and drake["slowest_time_to_inner"] <= bound
    assert drake["slowest_time_to_inner"] > 0.2 * bound  # the bound is not vacuous either


def test_a_landing_time_bound_adds_the_way_out_of_a_sublevel_set_that_may_leave_the_box():
    """A quadratic's {V <= rho} lies in the tolerances' box; another candidate's may not,
    so its landing-time bound adds the time V_dot <= -lambda V - delta takes from rho to
    0; an unproved record has none."""
    from certification.verification.lander import landing_time_bound

    rec = {"sound": True, "reach_time_bound": 2.0, "inner_level": 0.01, "delta": 1e-4, "decay_rate": 0.5,
           "level": 0.1}
    assert landing_time_bound({**rec, "P": np.eye(6).tolist()}) == 2.0
    assert landing_time_bound(rec) == pytest.approx(2.0 + np.log(1 + 0.5 * 0.01 / 1e-4) / 0.5)
    assert landing_time_bound({**rec, "decay_rate": 0.0}) == pytest.approx(2.0 + 0.01 / 1e-4)
    assert landing_time_bound({**rec, "sound": False}) is None
