"""The closed-loop refinement: expert starts, the differentiable rollout, and training on it."""

import numpy as np
import pytest
import torch

from certification.monte_carlo import ClosedLoopSimulator
from certification.nnlf_training import ConstrainedSettings, constrained_training, make_nnlf, NnlfSettings
from controllers.refinement import (RefinementSettings, ExpertStarts, RolloutObjective, refine_policy, rollout,
                                    rollout_fixed_batch, state_scale)
from controllers.expert import ExpertSettings, FuelOptimalExpert
from controllers.cloning import ImitationSettings, train_policy
from landers import get_spec


def test_starts_carry_time_and_fuel_to_go():
    spec = get_spec("rigid-body")
    t = np.linspace(0.0, 2.0, 5)
    u = np.tile([12.0, 5.0], (5, 1))  # |u| = 13 N throughout
    rec = {"times": t, "states": np.arange(30.0).reshape(5, 6), "controls": u, "success": True}
    st = ExpertStarts(spec, [rec, {**rec, "success": False}], symmetry_images=True)
    assert len(st) == 2 * 4  # the final node has nothing to go; one mirror image
    np.testing.assert_allclose(st.time_to_go[:4].numpy(), [2.0, 1.5, 1.0, 0.5])
    np.testing.assert_allclose(st.fuel_to_go[:4].numpy(), 13.0 * np.array([2.0, 1.5, 1.0, 0.5]), rtol=1e-6)
    np.testing.assert_allclose(st.x[4:].numpy(), st.x[:4].numpy() * np.array(spec.symmetries[0].state_sign))
    np.testing.assert_allclose(state_scale(spec, RefinementSettings()), [10, 10, 1 / 0.0873, 10, 10, 5])


@pytest.mark.parametrize("name", ["point-mass", "rigid-body"])
def test_rollout_matches_drake_simulator(name):
    """The torch rollout (RK4, saturated policy) lands where Drake's Simulator does."""
    from tests.test_learning import _policy

    pol = _policy(name, seed=1).double()
    spec = get_spec(name)
    x0 = spec.sample_initial_states(np.random.default_rng(3), 3) * 0.2
    horizon = np.array([0.5, 0.8, 1.0])
    with torch.no_grad():
        x_end, fuel = rollout(pol, spec, torch.as_tensor(x0), torch.as_tensor(horizon), dt=0.005)
    sim = ClosedLoopSimulator(pol.float())
    for i in range(3):
        t, X, U = sim.simulate(x0[i], horizon[i])
        np.testing.assert_allclose(x_end[i].numpy(), X[-1], atol=2e-3)
        drake_fuel = np.trapezoid(np.linalg.norm(U, axis=1), t)
        assert abs(float(fuel[i]) - drake_fuel) < 0.02 * drake_fuel


@pytest.fixture(scope="module")
def tiny_clone():
    """A point-mass clone of four expert trajectories (seconds)."""
    spec = get_spec("point-mass")
    rng = np.random.default_rng(5)
    recs = []
    expert = FuelOptimalExpert("point-mass", ExpertSettings(nodes=30))
    for x0 in spec.sample_initial_states(rng, 4):
        sol = expert.solve(x0)
        assert sol.success
        recs.append({"times": sol.times, "states": sol.states, "controls": sol.controls, "success": True})
    X = np.concatenate([r["states"] for r in recs])
    U = np.concatenate([r["controls"] for r in recs])
    res = train_policy("point-mass", X, U, X, U, ImitationSettings(hidden=(32, 32), max_epochs=60, batch_size=20),
                       progress=False)
    return spec, recs, X, U, res.policy


def test_refinement_lowers_the_rollout_loss(tiny_clone):
    spec, recs, X, U, clone = tiny_clone
    starts = ExpertStarts(spec, recs)
    s = RefinementSettings(steps=100, batch_size=64, imitation_batch_size=100, validation_every=20,
                           validation_rollouts=256, learning_rate=1e-3)
    policy = type(clone)("point-mass", clone.hidden, pin_equilibrium=True)
    policy.load_state_dict(clone.state_dict())
    res = refine_policy(policy, starts, None, X, U, s, progress=False)
    first, kept = res.log[0]["loss"], min(e["loss"] for e in res.log)
    # measured: 0.73 of the first loss; 0.93 when the rollout passes no gradient
    assert res.best_step > 0 and kept < 0.85 * first, res.log
    # the kept weights are the best logged ones, and they are what the policy now holds
    with torch.no_grad():
        again = RolloutObjective(spec, starts, s).loss(
            res.policy, *starts.draw(s.validation_rollouts, torch.Generator().manual_seed(s.seed + 7)))[0]
    assert float(again) == pytest.approx(kept, rel=1e-5)
    assert res.policy.equilibrium_error() < 1e-6  # the hover pin survives the refinement


def test_constrained_rollout_term_needs_its_objective_and_pulls_the_rollouts(tiny_clone):
    """Co-training with the rollout term ends with a lower rollout loss on a fixed draw of
    starts than the same co-training without it."""
    spec, recs, X, U, clone = tiny_clone
    starts = ExpertStarts(spec, recs)
    objective = RolloutObjective(spec, starts, RefinementSettings())
    s = ConstrainedSettings(max_episodes=5, samples_per_episode=800, batch_size=200, validation_samples=400,
                            rollout_weight=1.0, rollout_batch_size=32, policy_learning_rate=2e-3)
    with pytest.raises(ValueError, match="rollout_weight"):
        constrained_training(make_nnlf(spec, NnlfSettings(layers=(16, 16, 16))), clone, spec, X, U, X, U, s,
                             progress=False)
    draw = starts.draw(256, torch.Generator().manual_seed(99))
    losses = {}
    for weight in (0.0, 1.0):
        policy = type(clone)("point-mass", clone.hidden, pin_equilibrium=True)
        policy.load_state_dict(clone.state_dict())
        out = constrained_training(make_nnlf(spec, NnlfSettings(layers=(16, 16, 16))), policy, spec, X, U, X, U,
                                   ConstrainedSettings(**{**s.__dict__, "rollout_weight": weight}), progress=False,
                                   rollout=objective if weight else None)
        assert len(out["episodes"]) == 5
        with torch.no_grad():
            losses[weight] = float(objective.loss(policy, *draw)[0])
    assert losses[1.0] < 0.95 * losses[0.0], losses


def test_bad_closed_loop_setting_names_the_field():
    with pytest.raises(ValueError, match="refinement.time_step"):
        RefinementSettings(time_step=0).validate()
    with pytest.raises(ValueError, match="refinement.steps"):
        RefinementSettings(steps=-1).validate()


@pytest.mark.parametrize("pin", [True, False])
def test_repeated_policy_equals_forward_in_values_and_gradients(pin):
    """The rollouts' pi (hover pin's offset computed once) is forward, bit for bit."""
    from controllers.policy import PolicyNetwork

    torch.manual_seed(3)
    p = PolicyNetwork("rigid-body", (16, 16), x_mean=np.full(6, 0.3), x_std=np.full(6, 2.0),
                      u_mean=[10.0, 0.0], u_std=[3.0, 1.0], pin_equilibrium=pin)
    x = torch.randn(40, 6)
    a, b = p(x), p.repeated(x)(x)
    assert torch.equal(a, b)
    ga = torch.autograd.grad(a.square().sum(), list(p.parameters()))
    gb = torch.autograd.grad(b.square().sum(), list(p.parameters()))
    assert all(torch.equal(u, v) for u, v in zip(ga, gb))


@pytest.mark.parametrize("pin", [True, False])
def test_folded_policy_equals_forward_in_values_and_gradients(pin):
    """The refinement's pi (normalisation and pin folded into the layers) is forward up to
    rounding, in values and in the weights' gradients, and keeps pi(0) = u_eq."""
    from controllers.policy import PolicyNetwork

    torch.manual_seed(3)
    p = PolicyNetwork("rigid-body", (16, 16), x_mean=np.full(6, 0.3), x_std=np.full(6, 2.0),
                      u_mean=[10.0, 0.0], u_std=[3.0, 1.0], pin_equilibrium=pin).double()
    x = torch.randn(40, 6, dtype=torch.float64)
    a, b = p(x), p.folded(x)(x)
    torch.testing.assert_close(b, a, rtol=1e-12, atol=1e-12)
    ga = torch.autograd.grad(a.square().sum(), list(p.parameters()))
    gb = torch.autograd.grad(b.square().sum(), list(p.parameters()))
    for u, v in zip(ga, gb):
        torch.testing.assert_close(v, u, rtol=1e-10, atol=1e-10)
    if pin:
        z = torch.zeros(1, 6, dtype=torch.float64)
        assert float((p.folded(z)(z) - p.hover_thrust_in(z)).abs().max().detach()) < 1e-12


@pytest.mark.parametrize("name", ["point-mass", "rigid-body"])
def test_shrinking_rollout_equals_the_fixed_batch_in_values_and_gradients(name):
    """Rollouts that leave the batch at their own horizons give the states, the fuel and
    the gradients of a batch stepped to the longest horizon (float64, rounding apart),
    for horizons in shuffled order and with ties."""
    from tests.test_learning import _policy

    pol = _policy(name, seed=2).double()
    spec = get_spec(name)
    rng = np.random.default_rng(4)
    x0 = torch.as_tensor(spec.sample_initial_states(rng, 9) * 0.3)
    horizon = torch.as_tensor([0.3, 1.0, 0.05, 1.0, 0.6, 0.01, 0.45, 0.3, 0.8], dtype=torch.float64)
    a = rollout(pol, spec, x0, horizon, 0.05)
    b = rollout_fixed_batch(pol, spec, x0, horizon, 0.05)
    for u, v in zip(a, b):
        torch.testing.assert_close(u, v, rtol=1e-10, atol=1e-10)
    ga = torch.autograd.grad(a[0].square().sum() + a[1].sum(), list(pol.parameters()))
    gb = torch.autograd.grad(b[0].square().sum() + b[1].sum(), list(pol.parameters()))
    for u, v in zip(ga, gb):
        torch.testing.assert_close(u, v, rtol=1e-9, atol=1e-9)


def test_torch_threads_is_restored():
    from controllers.training_loop import torch_threads

    before = torch.get_num_threads()
    with torch_threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == before
    with pytest.raises(ValueError, match="refinement.rollout_threads"):
        RefinementSettings(rollout_threads=0).validate()
