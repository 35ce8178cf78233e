import numpy as np
import pydrake.symbolic as sym
import pytest
import torch
from pydrake.autodiffutils import AutoDiffXd, InitializeAutoDiff, ExtractGradient

from landers import get_spec, make_lander, torch_dynamics


@pytest.mark.parametrize("name", ["point-mass", "rigid-body"])
def test_ports_state_and_scalar_conversion(name):
    lander = make_lander(name)
    spec = lander.spec
    assert lander.num_continuous_states() == 6
    assert lander.GetInputPort("thrust").size() == spec.num_controls
    assert lander.GetOutputPort("state").size() == 6
    ad = lander.ToAutoDiffXd()
    symbolic = lander.ToSymbolic()
    assert ad.spec.parameters == spec.parameters
    # Symbolic derivatives evaluated at a point equal the float ones.
    rng = np.random.default_rng(0)
    x = spec.sample_initial_states(rng, 1)[0]
    u = rng.uniform(spec.control_lower, spec.control_upper)
    ctx = lander.CreateDefaultContext()
    ctx.SetContinuousState(x)
    lander.GetInputPort("thrust").FixValue(ctx, u)
    f = lander.EvalTimeDerivatives(ctx).CopyToVector()
    sctx = symbolic.CreateDefaultContext()
    xs = [sym.Variable(f"x{i}") for i in range(6)]
    us = [sym.Variable(f"u{i}") for i in range(spec.num_controls)]
    sctx.SetContinuousState(xs)
    symbolic.GetInputPort("thrust").FixValue(sctx, us)
    fs = symbolic.EvalTimeDerivatives(sctx).CopyToVector()
    env = {**dict(zip(xs, x)), **dict(zip(us, u))}
    np.testing.assert_allclose([e.Evaluate(env) for e in fs], f, atol=1e-12)
    # AutoDiff derivative of f wrt x equals the symbolic Jacobian.
    actx = ad.CreateDefaultContext()
    actx.SetContinuousState(InitializeAutoDiff(x).reshape(-1))
    ad.GetInputPort("thrust").FixValue(actx, np.array([AutoDiffXd(v) for v in u]))
    J_ad = ExtractGradient(ad.EvalTimeDerivatives(actx).CopyToVector())
    J_sym = sym.Jacobian(fs, xs)
    J_sym = np.array([[e.Evaluate(env) for e in row] for row in J_sym])
    np.testing.assert_allclose(J_ad, J_sym, atol=1e-12)


@pytest.mark.parametrize("name", ["point-mass", "rigid-body"])
def test_torch_twin_matches_drake(name):
    lander = make_lander(name)
    spec = lander.spec
    rng = np.random.default_rng(1)
    X = spec.sample_xmc(rng, 64)
    U = rng.uniform(spec.control_lower, spec.control_upper, size=(64, spec.num_controls))
    ctx = lander.CreateDefaultContext()
    port = lander.GetInputPort("thrust")
    ref = []
    for x, u in zip(X, U):
        ctx.SetContinuousState(x)
        port.FixValue(ctx, u)
        ref.append(lander.EvalTimeDerivatives(ctx).CopyToVector())
    got = torch_dynamics(spec, torch.tensor(X), torch.tensor(U)).numpy()
    np.testing.assert_allclose(got, np.array(ref), atol=1e-10, rtol=0)


def test_affine_twin_is_read_off_the_equations():
    """The point mass's twin is f = M [x; u] + c, read off landers.dynamics symbolically:
    equal to the column-wise equations bit for bit at the default 1 kg (every product is by
    1 or 0), to rounding at another mass, with batch dimensions, and with gradients; the
    rigid body's sin and cos keep it column-wise."""
    from landers.parameters import PointMassParameters
    from landers.torch_twin import affine_form, columnwise_dynamics

    assert affine_form(get_spec("rigid-body")) is None
    spec = get_spec("point-mass")
    M, c = affine_form(spec)
    np.testing.assert_array_equal(M[:3, 3:6], np.eye(3))
    np.testing.assert_array_equal(c, [0, 0, 0, 0, 0, -spec.parameters.gravity])
    rng = np.random.default_rng(3)
    x = torch.tensor(spec.sample_xmc(rng, 200), requires_grad=True)
    u = torch.tensor(rng.uniform(spec.control_lower, spec.control_upper, (200, 3)))
    a, b = torch_dynamics(spec, x, u), columnwise_dynamics(spec, x, u)
    assert torch.equal(a, b)
    ga, gb = (torch.autograd.grad(f.square().sum(), x)[0] for f in (a, b))
    assert torch.equal(ga, gb)
    assert torch.equal(torch_dynamics(spec, x[:12].reshape(3, 4, 6), u[:12].reshape(3, 4, 3)),
                       b[:12].reshape(3, 4, 6))
    heavy = get_spec("point-mass", PointMassParameters(mass=3.0, gravity=1.62))
    a, b = torch_dynamics(heavy, x, u), columnwise_dynamics(heavy, x, u)
    torch.testing.assert_close(a, b, rtol=1e-15, atol=1e-15)
    assert float((a[0, 5] - u[0, 2] / 3.0 + 1.62).detach()) == pytest.approx(0.0, abs=1e-14)


@pytest.mark.parametrize("name", ["point-mass", "rigid-body"])
def test_equilibrium_is_hover(name):
    spec = get_spec(name)
    f = torch_dynamics(spec, torch.zeros(1, 6, dtype=torch.float64), torch.tensor(spec.hover_thrust)[None])
    assert torch.all(f.abs() < 1e-12)
    assert np.all(spec.hover_thrust >= spec.control_lower) and np.all(spec.hover_thrust <= spec.control_upper)


def test_xmc_rigid_body_respects_tilt_limit():
    spec = get_spec("rigid-body")
    X = spec.sample_xmc(np.random.default_rng(2), 20000)
    assert np.abs(X[:, 2]).max() <= spec.tilt_limit
    assert abs(X[:, 1].std() - 10.0) < 0.3  # untruncated axes keep their sigma


def test_unknown_lander_message():
    with pytest.raises(ValueError, match="choose one of point-mass, rigid-body"):
        get_spec("lunar-module")


@pytest.mark.parametrize("name,count", [("point-mass", 7), ("rigid-body", 1)])
def test_symmetries_are_symmetries_of_the_drake_system(name, count):
    """f(g x, g u) = g f(x, u) through the Drake LeafSystem, and g maps the bounds, the
    initial-condition box and X_MC onto themselves."""
    lander = make_lander(name)
    spec = lander.spec
    assert len(spec.symmetries) == count
    ctx = lander.CreateDefaultContext()
    rng = np.random.default_rng(3)

    def f(x, u):
        ctx.SetContinuousState(x)
        lander.GetInputPort("thrust").FixValue(ctx, u)
        return lander.EvalTimeDerivatives(ctx).CopyToVector()

    for g in spec.symmetries:
        for _ in range(5):
            x = spec.sample_xmc(rng, 1)[0]
            u = rng.uniform(spec.control_lower, spec.control_upper)
            np.testing.assert_allclose(f(g.states(x), g.controls(u)), g.states(f(x, u)), atol=1e-12)
        lo, hi = g.controls(spec.control_lower), g.controls(spec.control_upper)
        np.testing.assert_allclose(np.minimum(lo, hi), spec.control_lower)
        np.testing.assert_allclose(np.maximum(lo, hi), spec.control_upper)
        blo, bhi = g.states(spec.box_lower), g.states(spec.box_upper)
        np.testing.assert_allclose(np.minimum(blo, bhi), spec.box_lower)
        np.testing.assert_allclose(np.abs(g.states(spec.xmc_sigma)), spec.xmc_sigma)
        np.testing.assert_allclose(g.controls(spec.hover_thrust), spec.hover_thrust)
    X = rng.normal(size=(4, 6))
    U = rng.normal(size=(4, spec.num_controls))
    XA, UA = spec.symmetry_images(X, U)
    assert XA.shape == (4 * (count + 1), 6) and UA.shape == (4 * (count + 1), spec.num_controls)
    np.testing.assert_array_equal(XA[:4], X)
