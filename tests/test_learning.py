import pickle

import numpy as np
import pytest
import torch

from certification.certificates import clopper_pearson_lower, sampled_certificate
from certification.lyapunov import NeuralLyapunov, QuadraticLyapunov, default_input_scale, vdot
from certification.nnlf_training import ConstrainedSettings, constrained_training, make_nnlf, NnlfSettings
from controllers.drake_policy import make_policy_controller
from controllers.policy import PolicyNetwork
from landers import get_spec, make_lander, torch_dynamics


def _policy(name="point-mass", pin=True, seed=0):
    torch.manual_seed(seed)
    spec = get_spec(name)
    return PolicyNetwork(name, x_mean=np.linspace(-1, 1, 6), x_std=np.linspace(1, 3, 6),
                         u_mean=spec.hover_thrust, u_std=np.full(spec.num_controls, 4.0), pin_equilibrium=pin)


@pytest.mark.parametrize("name", ["point-mass", "rigid-body"])
def test_hover_pin_and_drake_controller_equal_torch(name):
    p = _policy(name).double()
    assert p.equilibrium_error() < 1e-12
    assert _policy(name, pin=False).equilibrium_error() > 1e-6  # the pin is what makes it hold
    c = make_policy_controller(p)
    ctx = c.CreateDefaultContext()
    X = get_spec(name).sample_xmc(np.random.default_rng(0), 50)
    got = []
    for x in X:
        c.GetInputPort("state").FixValue(ctx, x)
        got.append(c.GetOutputPort("thrust").Eval(ctx).copy())
    with torch.no_grad():
        ref = p.clipped(torch.as_tensor(X)).numpy()
    np.testing.assert_allclose(np.array(got), ref, atol=1e-9, rtol=0)


@pytest.mark.parametrize("name", ["point-mass", "rigid-body"])
def test_hover_pin_holds_in_float64(name):
    """The closed loop's field vanishes at the target in float64, in torch and in the Drake
    controller: the pin takes u_eq from the spec, not from a float32 copy (9.8100004 N)."""
    from controllers.policy import in_dtype

    spec = get_spec(name)
    p = in_dtype(_policy(name), torch.float64)
    zero = torch.zeros(1, 6, dtype=torch.float64)
    with torch.no_grad():
        F0 = torch_dynamics(spec, zero, p.clipped(zero))
    assert float(F0.abs().max()) < 1e-13
    c = make_policy_controller(_policy(name))
    ctx = c.CreateDefaultContext()
    c.GetInputPort("state").FixValue(ctx, np.zeros(6))
    np.testing.assert_allclose(c.GetOutputPort("thrust").Eval(ctx), spec.hover_thrust, atol=1e-12, rtol=0)


def test_exports_leave_the_torch_policy_as_it_was():
    """Drake export, the hover check and the test MSE must not convert the module in place
    (nn.Module.to does): a float32 policy stays float32 and gives the same outputs."""
    from controllers.cloning import policy_mse

    x = torch.randn(5, 6)
    for use in (make_policy_controller, lambda p: p.equilibrium_error(),
                lambda p: policy_mse(p, x.numpy().astype(float), np.zeros((5, 2)))):
        for dtype in (torch.float32, torch.float64):
            p = _policy("rigid-body").to(dtype)
            before = p(x.to(dtype))
            use(p)
            assert all(t.dtype == dtype for t in [*p.parameters(), *p.buffers()])
            assert torch.equal(p(x.to(dtype)), before)


def test_policy_files_round_trip_and_refuse_code(tmp_path):
    p = _policy()
    p.save(tmp_path / "p.pt")
    q = PolicyNetwork.load(tmp_path / "p.pt")
    x = torch.randn(4, 6)
    assert torch.equal(p(x), q(x))

    class Evil:
        def __reduce__(self):
            return (print, ("code ran",))

    with open(tmp_path / "evil.pt", "wb") as f:
        pickle.dump({"format": "pinpoint-policy-v1", "x": Evil()}, f)
    with pytest.raises(ValueError, match="refusing"):
        PolicyNetwork.load(tmp_path / "evil.pt")


def test_nnlf_structure_positive_definite_and_vdot():
    spec = get_spec("rigid-body")
    V = NeuralLyapunov(input_scale=default_input_scale(spec), seed=3).double()
    assert V(torch.zeros(1, 6, dtype=torch.float64)).item() == 0.0
    X = torch.as_tensor(spec.sample_xmc(np.random.default_rng(1), 2000))
    X = torch.cat([X, 1e-4 * X[:10]])  # also close to the origin
    assert torch.all(V(X) > 0)
    U = torch.as_tensor(np.random.default_rng(2).uniform(spec.control_lower, spec.control_upper, (len(X), 2)))
    f = torch_dynamics(spec, X, U)
    h = 1e-6
    fd = (V(X + h * f) - V(X - h * f)) / (2 * h)
    np.testing.assert_allclose(vdot(V, spec, X, U).detach().numpy(), fd.detach().numpy(), rtol=1e-5, atol=1e-7)
    with pytest.raises(ValueError, match="must not shrink"):
        NeuralLyapunov(6, (100, 50))


def test_vdot_uses_the_drake_dynamics():
    spec = get_spec("point-mass")
    lander = make_lander("point-mass")
    ctx = lander.CreateDefaultContext()
    rng = np.random.default_rng(4)
    x, u = spec.sample_xmc(rng, 1)[0], np.array([3.0, -2.0, 12.0])
    ctx.SetContinuousState(x)
    lander.GetInputPort("thrust").FixValue(ctx, u)
    f = lander.EvalTimeDerivatives(ctx).CopyToVector()
    q = QuadraticLyapunov()
    got = vdot(q, spec, torch.as_tensor(x)[None], torch.as_tensor(u)[None]).item()
    assert abs(got - x @ f) < 1e-10  # V = x^T x / 2 -> V_dot = x . f


def test_clopper_pearson_and_levels():
    assert abs(clopper_pearson_lower(3000, 3000) - 0.05 ** (1 / 3000)) < 1e-12
    assert clopper_pearson_lower(0, 10) == 0.0
    c = sampled_certificate(np.full(10000, -1.0), "test", p_satisfy=0.999)
    assert c["fraction"] == 1.0 and c["level"] == "II" and c["lower_bound_95"] < 1.0
    c = sampled_certificate(np.full(1000, -1.0), "test", p_satisfy=0.999)
    assert c["level"] == "none"  # 1000/1000 is not enough evidence for 99.9 %
    c = sampled_certificate(np.r_[np.full(99, -1.0), 2.0], "test")
    assert c["satisfied"] == 99 and c["worst_vdot"] == 2.0


def test_median_interval_order_statistics():
    from certification.monte_carlo import median_interval

    assert all(np.isnan(median_interval(np.arange(5.0))))  # 5 samples cannot give 95 %
    lo, hi = median_interval(np.arange(60.0))
    assert 0 < lo < 29.5 < hi < 59 and lo + hi == 59  # symmetric order statistics
    rng = np.random.default_rng(1)
    hits = sum(lo <= np.log(2) <= hi for lo, hi in (median_interval(rng.exponential(size=40)) for _ in range(1000)))
    assert 0.95 <= hits / 1000 <= 0.995  # exponential(1) median is ln 2


def small_constrained_problem(pairs: int = 300):
    """(spec, X, U, fresh): PD-law pairs of the point mass, and a function giving the same
    fresh (policy, NNLF) each call, for co-training tests."""
    spec = get_spec("point-mass")
    rng = np.random.default_rng(0)
    X = spec.sample_initial_states(rng, pairs)
    U = np.tile(spec.hover_thrust, (pairs, 1)) - X[:, :3] - 2 * X[:, 3:]

    def fresh():
        torch.manual_seed(0)
        return _policy(), make_nnlf(spec, NnlfSettings(layers=(10, 12, 14)))

    return spec, X, U, fresh


def test_constrained_training_resumes_identically(tmp_path):
    spec, X, U, fresh = small_constrained_problem()
    s = ConstrainedSettings(max_episodes=4, samples_per_episode=600, batch_size=300, validation_samples=500)

    p1, v1 = fresh()
    full = constrained_training(v1, p1, spec, X, U, X, U, s, checkpoint=tmp_path / "a.pt", progress=False)
    p2, v2 = fresh()
    constrained_training(v2, p2, spec, X, U, X, U, ConstrainedSettings(**{**s.__dict__, "max_episodes": 2}),
                         checkpoint=tmp_path / "b.pt", progress=False)
    p3, v3 = fresh()  # a new process would start from fresh weights and load the checkpoint
    resumed = constrained_training(v3, p3, spec, X, U, X, U, s, checkpoint=tmp_path / "b.pt", progress=False)
    assert [e["max_vdot_val"] for e in full["episodes"]] == [e["max_vdot_val"] for e in resumed["episodes"]]
    for a, b in zip(p1.state_dict().values(), p3.state_dict().values()):
        assert torch.equal(a, b)


def test_policy_polish_moves_the_policy_alone_and_its_anchor_holds_it():
    """polish: V is left as it was, the hover pin holds, the penalty on the starting
    policy's closed-loop states falls, and a large anchor weight keeps the policy's output
    where it was; the stage keeps a validated step (0, the start, is a candidate)."""
    import copy

    from certification.nnlf_training import PolishSettings, closed_loop_pool, normalised_vdot, penalty, polish_policy

    spec = get_spec("point-mass")
    V = NeuralLyapunov(6, (8, 12), input_scale=default_input_scale(spec), seed=3)
    V0 = copy.deepcopy(V)
    start = _policy()
    states = torch.as_tensor(closed_loop_pool(start, spec, 8, 5.0, np.random.default_rng([0, 42, 0])),
                             dtype=torch.float32)
    xmc = torch.as_tensor(spec.sample_xmc(np.random.default_rng(9), 2000), dtype=torch.float32)

    def loss(p):
        with torch.no_grad():
            return float(penalty(normalised_vdot(V, spec, states, p.clipped(states))[0], 0.2))

    def change(p):
        with torch.no_grad():
            return float(torch.mean((p.normalized_output(xmc) - start.normalized_output(xmc)) ** 2))

    s = PolishSettings(steps=30, learning_rate=3e-3, anchor_weight=0.0, rollouts=8, rollout_horizon=5.0,
                       mining_every=5, redraw_every=10, hard_batch=100, xmc_batch=200, rollout_batch=100)
    free = copy.deepcopy(start)
    out = polish_policy(free, V, spec, s, progress=False)
    assert all(torch.equal(a, b) for a, b in zip(V.state_dict().values(), V0.state_dict().values()))
    assert [e["step"] for e in out["log"]] == [0, 10, 20, 30] and out["best_step"] in (0, 10, 20, 30)
    assert free.equilibrium_error() < 1e-6
    assert out["best_step"] > 0 and loss(free) < 0.8 * loss(start)
    held = copy.deepcopy(start)
    out = polish_policy(held, V, spec, PolishSettings(**{**s.__dict__, "anchor_weight": 1e4}), progress=False)
    assert out["best_step"] > 0 and 0 < change(held) < 0.01 * change(free)
    with pytest.raises(Exception, match="polish.redraw_every"):
        PolishSettings(mining_every=10, redraw_every=5).validate()


def test_closed_loop_pool_records_the_same_rollouts_at_the_period_asked_for():
    """A pool every 0.02 s holds the 0.1 s pool's states (same rollouts, every fifth
    state) and about five times as many; a period off the RK4 grid is refused."""
    from certification.nnlf_training import PolishSettings, closed_loop_pool

    spec = get_spec("point-mass")
    policy = _policy()
    coarse = closed_loop_pool(policy, spec, 4, 2.0, np.random.default_rng(5), floor=0.0, period=0.1)
    fine = closed_loop_pool(policy, spec, 4, 2.0, np.random.default_rng(5), floor=0.0, period=0.02)
    assert coarse.shape == (4 * 21, 6) and fine.shape == (4 * 101, 6)
    np.testing.assert_array_equal(fine.reshape(101, 4, 6)[::5].reshape(-1, 6), coarse)
    with pytest.raises(ValueError, match="multiple of 0.02"):
        closed_loop_pool(policy, spec, 4, 2.0, np.random.default_rng(5), period=0.03)
    with pytest.raises(Exception, match="polish.pool_period"):
        PolishSettings(pool_period=0.05).validate()


def test_local_growth_rate_matches_generalised_eigenvalues():
    """gamma = max eig of (Q A + A^T Q, Q) with Q the NNLF's quadratic part at 0 (checked
    against its Hessian) and A the closed loop's Jacobian (checked by finite differences)."""
    import scipy.linalg

    from certification.lyapunov import closed_loop_jacobian, local_growth_rate
    from landers.torch_twin import torch_dynamics

    spec = get_spec("point-mass")
    policy = PolicyNetwork("point-mass")
    V = NeuralLyapunov(6, (8, 12, 16), 1e-3, default_input_scale(spec), seed=3)
    Q = V.local_quadratic().detach().numpy()
    H = torch.autograd.functional.hessian(lambda x: V.double()(x[None]).sum(), torch.zeros(6, dtype=torch.float64)).numpy()
    V.float()
    np.testing.assert_allclose(Q, H / 2, rtol=1e-5, atol=1e-8 * np.abs(Q).max())
    A = closed_loop_jacobian(policy, spec).numpy()
    p64 = PolicyNetwork("point-mass").double()
    p64.load_state_dict(policy.state_dict())
    h = 1e-6
    for j in range(6):
        e = torch.zeros(1, 6, dtype=torch.float64)
        e[0, j] = h
        fd = (torch_dynamics(spec, e, p64(e)) - torch_dynamics(spec, -e, p64(-e)))[0].detach().numpy() / (2 * h)
        np.testing.assert_allclose(A[:, j], fd, atol=1e-6)
    gamma = float(local_growth_rate(V, policy, spec).detach())
    expected = scipy.linalg.eigh(Q @ A + A.T @ Q, Q, eigvals_only=True).max()
    assert abs(gamma - expected) < 1e-6 * max(1.0, abs(expected))
    assert gamma >= 2 * np.linalg.eigvals(A).real.max() - 1e-9  # no Q beats the slowest mode


def test_hover_stability_term_stabilises_an_unstable_clone():
    """A random policy is unstable at hover; the constrained stage with
    hover_stability_margin moves its slowest mode left of -margin, without it it does not."""
    from certification.lyapunov import closed_loop_jacobian

    spec = get_spec("point-mass")
    rng = np.random.default_rng(0)
    X = spec.sample_initial_states(rng, 300)
    U = np.tile(spec.hover_thrust, (300, 1))  # imitating hover alone gives no stability

    def slowest(margin):
        torch.manual_seed(1)
        policy = PolicyNetwork("point-mass")
        before = np.linalg.eigvals(closed_loop_jacobian(policy, spec).numpy()).real.max()
        s = ConstrainedSettings(max_episodes=30, samples_per_episode=900, batch_size=300, validation_samples=300,
                                policy_learning_rate=1e-2, hover_stability_margin=margin)
        constrained_training(make_nnlf(spec, NnlfSettings(layers=(6, 8, 10))), policy, spec, X, U, X, U, s,
                             progress=False)
        return before, np.linalg.eigvals(closed_loop_jacobian(policy, spec).numpy()).real.max()

    before, without = slowest(0.0)
    assert before > 0 and without > 0
    _, with_term = slowest(0.3)
    assert with_term < -0.2


def test_local_decay_batch_shares_and_the_domain_states_scale():
    """domain_share draws that share of the batch uniform in D, scaled to a tenth of D and
    inwards; without it the batch is drawn exactly as before (same generator calls)."""
    from certification.nnlf_training import LocalDecaySettings, _decay_batch

    spec = get_spec("point-mass")
    pool = np.ones((50, 6))
    plain = LocalDecaySettings(batch_size=1000, near_target_share=0.2, rollout_share=0.3)
    with_domain = LocalDecaySettings(batch_size=1000, near_target_share=0.2, rollout_share=0.3, domain_share=0.25)
    a = _decay_batch(spec, plain, np.random.default_rng(4), pool)
    rng = np.random.default_rng(4)
    x = spec.sample_xmc(rng, 700)
    x[:200] *= 10.0 ** (-rng.uniform(0.0, plain.near_target_decades, (200, 1)))
    np.testing.assert_array_equal(a, np.concatenate([x, pool[rng.integers(50, size=300)]]))
    b = _decay_batch(spec, with_domain, np.random.default_rng(4), pool)
    assert b.shape == (1000, 6)
    dom = b[-250:]
    half = np.maximum(np.abs(spec.domain_lower), spec.domain_upper)
    ratio = np.abs(dom) / half
    assert ratio.max() <= 0.1 and ratio.max(1).min() < 1e-3  # a tenth of D and inwards, over 3 decades
    assert np.all(b[-550:-250] == 1.0)  # the rollout states come before them
    with pytest.raises(Exception, match="local_decay.domain_share"):
        LocalDecaySettings(near_target_share=0.5, rollout_share=0.3, domain_share=0.3).validate()


def test_batched_vdot_in_chunks_equals_one_batch():
    """batched_vdot evaluates on the CPU in chunks of EVALUATION_CHUNK. Away from the
    target every row's value is that of one batch over all the states, bit for bit, on
    the closed loop and on given controls. Near it, where closed_loop_field integrates the
    field's Jacobian by batched forward-mode products, the rounding depends on how many
    such states share a batch (as it did across the batches before): equal to 1e-12."""
    from certification.lyapunov import EVALUATION_CHUNK, batched_vdot

    spec = get_spec("point-mass")
    policy = _policy()
    V = NeuralLyapunov(6, (16, 24), input_scale=default_input_scale(spec), seed=2)
    rng = np.random.default_rng(8)
    X = spec.sample_xmc(rng, 3 * EVALUATION_CHUNK + 123)
    X[::3] *= 10.0 ** rng.uniform(-7, -2, (len(X[::3]), 1))  # a third of them near the target
    U = rng.uniform(spec.control_lower, spec.control_upper, (len(X), spec.num_controls))
    near = np.zeros(len(X), bool)
    near[::3] = True
    chunked = batched_vdot(V, spec, X, policy=policy)
    whole = batched_vdot(V, spec, X, policy=policy, batch=len(X))
    assert chunked.shape == (len(X),) and np.array_equal(chunked[~near], whole[~near])
    np.testing.assert_allclose(chunked[near], whole[near], rtol=1e-12, atol=0)
    assert np.array_equal(np.sign(chunked), np.sign(whole))
    assert np.array_equal(batched_vdot(V, spec, X, U), batched_vdot(V, spec, X, U, batch=len(X)))


def test_local_decay_hard_states_are_the_pools_active_ones_and_fill_their_share():
    """hard_share: the pool's states with an active penalty (r > -margin, found on the whole
    pool) fill that share of the batch; with none active the pool stands in."""
    from certification.nnlf_training import LocalDecaySettings, _active_states, _decay_batch, normalised_vdot

    spec = get_spec("point-mass")
    policy = _policy()
    V = NeuralLyapunov(6, (8, 12), input_scale=default_input_scale(spec), seed=3)
    pool = spec.sample_xmc(np.random.default_rng(5), 3000)
    pool_t = torch.as_tensor(pool, dtype=torch.float32)
    with torch.no_grad():
        r, _ = normalised_vdot(V, spec, pool_t, policy.clipped(pool_t))
    for margin in (0.0, 0.2):
        want = np.flatnonzero((r > -margin).numpy())
        got = _active_states(V, policy, spec, pool_t, margin, chunk=700)  # chunked as on a long pool
        assert 0 < len(got) < len(pool) and np.array_equal(got, want)
    s = LocalDecaySettings(batch_size=1000, near_target_share=0.2, rollout_share=0.3, hard_share=0.15)
    hard = np.full((7, 6), 2.0)
    b = _decay_batch(spec, s, np.random.default_rng(4), np.ones((50, 6)), hard)
    assert b.shape == (1000, 6) and np.all(b[-150:] == 2.0) and np.all(b[-450:-150] == 1.0)
    assert not np.any(np.all(b[:-450] == 2.0, axis=1))
    b = _decay_batch(spec, s, np.random.default_rng(4), np.ones((50, 6)), hard[:0])
    assert np.all(b[-450:] == 1.0)
    with pytest.raises(Exception, match="local_decay.hard_share"):
        LocalDecaySettings(near_target_share=0.3, rollout_share=0.45, hard_share=0.3).validate()


def test_nnlf_input_scale_domain_divides_by_the_domain_and_stays_positive_definite():
    """nnlf.input_scale: "box" (default) divides by the initial box's half-widths, "domain"
    by the verification domain's; V stays positive definite either way, and a bad value
    gets the one-line settings error."""
    spec = get_spec("rigid-body")
    box = make_nnlf(spec, NnlfSettings(layers=(8, 8)))
    dom = make_nnlf(spec, NnlfSettings(layers=(8, 8), input_scale="domain"))
    np.testing.assert_allclose(box.input_scale.numpy(), (2.0 / (spec.box_upper - spec.box_lower)).astype(np.float32))
    np.testing.assert_allclose(dom.input_scale.numpy(),
                               (2.0 / (spec.domain_upper - spec.domain_lower)).astype(np.float32))
    assert np.all(dom.input_scale.numpy()[3:] < box.input_scale.numpy()[3:])  # D's velocities are wider
    vel = make_nnlf(spec, NnlfSettings(layers=(8, 8), input_scale="domain_velocities")).input_scale.numpy()
    v = list(spec.velocity_indices)
    rest = [i for i in range(spec.num_states) if i not in v]
    np.testing.assert_array_equal(vel[v], dom.input_scale.numpy()[v])
    np.testing.assert_array_equal(vel[rest], box.input_scale.numpy()[rest])
    X = torch.as_tensor(spec.sample_xmc(np.random.default_rng(1), 500))
    V = dom.double()
    assert V(torch.zeros(1, 6, dtype=torch.float64)).item() == 0.0 and torch.all(V(X) > 0)
    with pytest.raises(Exception, match="nnlf.input_scale"):
        make_nnlf(spec, NnlfSettings(input_scale="sigma"))


def test_local_decay_finds_hard_states_in_the_xmc_draw_too():
    """hard_xmc_states: the hard states are found in the rollout pool and a fixed X_MC draw
    together (counted at the first step, before any update)."""
    import copy

    from certification.nnlf_training import LocalDecaySettings, _active_states, closed_loop_pool, train_local_decay

    spec = get_spec("point-mass")
    policy = _policy()
    V = NeuralLyapunov(6, (8, 12), input_scale=default_input_scale(spec), seed=3)
    counts = {}
    for extra in (0, 3000):
        s = LocalDecaySettings(steps=1, batch_size=200, rollouts=8, rollout_horizon=2.0, hard_share=0.2,
                               hard_xmc_states=extra, validation_every=1)
        pool = closed_loop_pool(policy, spec, s.rollouts, s.rollout_horizon, np.random.default_rng([s.seed, 32]),
                                s.rollout_floor)
        if extra:
            pool = np.concatenate([pool, spec.sample_xmc(np.random.default_rng([s.seed, 35]), extra)])
        want = len(_active_states(V, policy, spec, torch.as_tensor(pool, dtype=torch.float32), s.margin))
        out = train_local_decay(copy.deepcopy(V), policy, spec, s, progress=False)
        counts[extra] = out["log"][0]["hard_states"]
        assert counts[extra] == want
    assert counts[3000] > counts[0]
    for bad in (dict(hard_xmc_states=-1, hard_share=0.1), dict(hard_xmc_states=100)):
        with pytest.raises(Exception, match="local_decay.hard_xmc_states"):
            LocalDecaySettings(**bad).validate()


def test_policy_mse_reads_a_read_only_memory_map_without_a_warning(tmp_path):
    """The pairs store is memory-mapped read-only; torch wraps such an array only with a
    warning (an error in this suite), so policy_mse must copy it."""
    import warnings

    from controllers.cloning import policy_mse
    from controllers.policy import PolicyNetwork

    np.save(tmp_path / "x.npy", np.zeros((5, 6)))
    X = np.load(tmp_path / "x.npy", mmap_mode="r")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        mse = policy_mse(PolicyNetwork("point-mass"), X, np.zeros((5, 3)))
    assert np.isfinite(mse) and mse > 0
