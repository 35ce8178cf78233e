"""Closed-loop Monte Carlo: the landing judgement on hand-made logs, and rows that line up
with their initial states."""

import dataclasses
import json

import numpy as np
import pytest

from certification.monte_carlo import ClosedLoopSimulator, MonteCarloSettings, evaluate_landing, run_monte_carlo
from landers import LandingTolerances, get_spec


def test_evaluate_landing_on_hand_made_logs():
    spec = get_spec("point-mass")
    t = np.linspace(0.0, 4.0, 5)  # 0, 1, 2, 3, 4 s
    X = np.zeros((5, 6))
    X[:3, 2] = [10.0, 1.0, 0.2]  # z reaches 0 at t = 3 s and stays
    U = np.tile([0.0, 0.0, 10.0], (5, 1))
    row = evaluate_landing(spec, LandingTolerances(), t, X, U)
    assert row["landed"] and row["time_to_land"] == 3.0 and row["fuel"] == pytest.approx(30.0)
    X[-1, 3] = 0.2  # still moving at the end: not landed
    row = evaluate_landing(spec, LandingTolerances(), t, X, U)
    assert not row["landed"] and np.isnan(row["time_to_land"]) and row["final_velocity_error"] == pytest.approx(0.2)
    rb = get_spec("rigid-body")
    Xr = np.zeros((5, 6))
    Xr[1, 2] = np.deg2rad(60)  # beyond the 50 deg limit once: never landed, whatever the end
    row = evaluate_landing(rb, LandingTolerances(), t, Xr, U[:, :2])
    assert not row["landed"] and row["max_tilt"] == pytest.approx(np.deg2rad(60))
    Xr[1, 2] = np.deg2rad(3)  # inside the 5 deg tolerance
    row = evaluate_landing(rb, LandingTolerances(), t, Xr, U[:, :2])
    assert row["landed"] and row["time_to_land"] == 0.0


def test_monte_carlo_rows_line_up_with_their_initial_states(tmp_path):
    from tests.test_verification import _pd_policy

    policy = _pd_policy(bump=0.0).float()
    policy.save(tmp_path / "policy.pt")
    from certification.lyapunov import NeuralLyapunov

    NeuralLyapunov(6, (8, 8, 8)).save(tmp_path / "nnlf.pt")
    s = MonteCarloSettings(landings=7, expert_fuel_landings=0, min_horizon=4.0)
    res = run_monte_carlo(tmp_path / "policy.pt", tmp_path / "nnlf.pt", s, workers=2, progress=False)
    x0s = policy.spec.sample_initial_states(np.random.default_rng(s.seed), 7)
    sim = ClosedLoopSimulator(policy)
    for i in (0, 3, 6):
        assert res.rows[i]["x0"] == x0s[i].tolist()
        _, X, _ = sim.simulate(x0s[i], 3 * s.min_horizon)
        assert res.rows[i]["final_position_error"] == pytest.approx(np.linalg.norm(X[-1, :3]), rel=1e-9)
        np.testing.assert_array_equal(res.histories[i][1][0], x0s[i])
    assert res.certificate["total"] == 7 and res.summary["expert_fuel_cache"] == "unused"


def test_expert_fuel_prefetched_in_the_background_is_what_the_monte_carlo_reads(tmp_path):
    """The pipeline solves the Monte Carlo's expert problems in a background process while
    the policy trains; run_monte_carlo then reads every one from the cache, with the same
    numbers it would have solved itself. A damaged cache is left for it to report."""
    from certification.lyapunov import NeuralLyapunov
    from certification.monte_carlo import EXPERT_FUEL_CACHE, expert_fuel_missing, prefetch_expert_fuel
    from controllers.expert import ExpertSettings
    from controllers.parallel import BackgroundTask
    from tests.test_verification import _pd_policy

    _pd_policy(bump=0.0).float().save(tmp_path / "policy.pt")
    NeuralLyapunov(6, (8, 8, 8)).save(tmp_path / "nnlf.pt")
    s = MonteCarloSettings(landings=4, expert_fuel_landings=3, min_horizon=4.0)
    expert = ExpertSettings(nodes=30, tolerance=1e-5)
    assert expert_fuel_missing("point-mass", s, expert, tmp_path) == 3
    task = BackgroundTask(prefetch_expert_fuel, "point-mass", s, expert, tmp_path)
    assert task.wait() == 3 and expert_fuel_missing("point-mass", s, expert, tmp_path) == 0
    pre = run_monte_carlo(tmp_path / "policy.pt", tmp_path / "nnlf.pt", s, expert_settings=expert,
                          cache_dir=tmp_path, progress=False)
    assert pre.summary["expert_fuel_cache"] == "read"
    (tmp_path / EXPERT_FUEL_CACHE).unlink()
    own = run_monte_carlo(tmp_path / "policy.pt", tmp_path / "nnlf.pt", s, expert_settings=expert,
                          cache_dir=tmp_path, progress=False)
    assert own.summary["expert_fuel_cache"] == "none"
    gaps = [[r["fuel_gap_pct"] for r in res.rows] for res in (pre, own)]
    np.testing.assert_array_equal(gaps[0], gaps[1])
    assert np.isfinite(gaps[0][:3]).sum() >= 1 and np.isnan(gaps[0][3])
    (tmp_path / EXPERT_FUEL_CACHE).write_text("{damaged")
    assert expert_fuel_missing("point-mass", s, expert, tmp_path) is None
    assert prefetch_expert_fuel("point-mass", s, expert, tmp_path) == 0
    assert (tmp_path / EXPERT_FUEL_CACHE).read_text() == "{damaged"  # untouched, for the stage to report


def test_monte_carlo_takes_its_first_landings_and_their_fuel_from_the_campaigns_test_split(tmp_path):
    """The first landings start from the dataset's held-out test trajectories and take the
    expert's fuel from them: it is the fuel the Monte Carlo would have solved itself from
    those states. Only the remaining fuel landings are solved, from the seeded draws; a
    dataset of another expert is refused as a reference."""
    from certification.lyapunov import NeuralLyapunov
    from certification.monte_carlo import (expert_fuel_missing, expert_reference_from_dataset,
                                           landing_initial_states, reference_mismatch)
    from controllers.campaign import CampaignSettings, initial_state, run_campaign, worker_expert
    from controllers.expert import ExpertSettings
    from tests.test_verification import _pd_policy

    expert = ExpertSettings(nodes=30, tolerance=1e-5)
    campaign = CampaignSettings(lander="point-mass", trajectories=5, seed=3, expert=expert)
    run_campaign(tmp_path / "d", campaign, progress=False)
    ref = expert_reference_from_dataset(tmp_path / "d", "point-mass", expert)
    test_ids = sorted(json.loads((tmp_path / "d" / "manifest.json").read_text())["splits"]["test"])
    assert len(ref) == len(test_ids) >= 2
    np.testing.assert_array_equal(ref.initial_states, [initial_state(campaign, i) for i in test_ids])
    sol = worker_expert("point-mass", dataclasses.asdict(expert)).solve(ref.initial_states[0])
    assert sol.success and ref.fuel[0] == pytest.approx(np.trapezoid(np.linalg.norm(sol.controls, axis=1), sol.times),
                                                        rel=1e-9)
    assert ref.t_final[0] == pytest.approx(sol.t_final, rel=1e-9)

    _pd_policy(bump=0.0).float().save(tmp_path / "policy.pt")
    NeuralLyapunov(6, (8, 8, 8)).save(tmp_path / "nnlf.pt")
    k = len(ref)
    s = MonteCarloSettings(landings=k + 2, expert_fuel_landings=k + 1, min_horizon=4.0)
    assert expert_fuel_missing("point-mass", s, expert, tmp_path, ref) == 1  # only the landing past the split
    res = run_monte_carlo(tmp_path / "policy.pt", tmp_path / "nnlf.pt", s, expert_settings=expert,
                          cache_dir=tmp_path, progress=False, reference=ref)
    drawn = landing_initial_states(get_spec("point-mass"), s)
    for i, row in enumerate(res.rows):
        np.testing.assert_array_equal(row["x0"], ref.initial_states[i] if i < k else drawn[i])
    np.testing.assert_array_equal([r["expert_fuel"] for r in res.rows[:k]], ref.fuel)
    assert np.isfinite(res.rows[k]["expert_fuel"]) and np.isnan(res.rows[k + 1]["expert_fuel"])
    assert (res.summary["expert_fuel_from_reference"], res.summary["expert_fuel_solved"]) == (k, 1)
    # Capped to one reference landing: the others are the seeded draws, their expert solved
    # for the fuel gap, and their horizon that of a draw (3 x min_horizon) whether solved or
    # not; the reference landing keeps its t_f's.
    capped = dataclasses.replace(s, reference_landings=1)
    assert expert_fuel_missing("point-mass", capped, expert, tmp_path, ref) == k - 1  # landing k is cached
    res1 = run_monte_carlo(tmp_path / "policy.pt", tmp_path / "nnlf.pt", capped, expert_settings=expert,
                           cache_dir=tmp_path, progress=False, reference=ref)
    np.testing.assert_array_equal(res1.rows[0]["x0"], ref.initial_states[0])
    for i in range(1, k + 2):
        np.testing.assert_array_equal(res1.rows[i]["x0"], drawn[i])
    assert all(np.isfinite(r["expert_fuel"]) for r in res1.rows[:k + 1]) and np.isnan(res1.rows[k + 1]["expert_fuel"])
    assert (res1.summary["expert_fuel_from_reference"], res1.summary["expert_fuel_solved"]) == (1, k)
    assert res1.rows[0]["horizon"] == res.rows[0]["horizon"] == max(s.horizon_factor * ref.t_final[0], s.min_horizon)
    assert all(r["horizon"] == 3 * s.min_horizon for r in res1.rows[1:])
    assert res.rows[k]["horizon"] == 3 * s.min_horizon  # solved past the reference: still a draw's horizon
    other = ExpertSettings(nodes=40, tolerance=1e-5)
    assert "expert" in reference_mismatch(tmp_path / "d", "point-mass", other)
    assert "lander" in reference_mismatch(tmp_path / "d", "rigid-body", expert)
    with pytest.raises(ValueError, match="expert reference"):
        expert_reference_from_dataset(tmp_path / "d", "point-mass", other)

    # The pipeline's choice: the run's own dataset when it matches the study's expert;
    # otherwise no reference, and the log says why (the Monte Carlo then solves them all).
    from pinpoint.run_folder import Run
    from pinpoint.settings import StudySettings
    from pinpoint.stages import _expert_reference

    run = Run(tmp_path / "RUN")
    run.lander_dir("point-mass").mkdir(parents=True)
    (tmp_path / "d").rename(run.lander_dir("point-mass") / "data")
    study, logged = StudySettings(), []
    study.data.expert = expert
    assert _expert_reference(run, "point-mass", study, logged.append).fuel.tolist() == ref.fuel.tolist()
    study.data.expert = other
    assert _expert_reference(run, "point-mass", study, logged.append) is None
    assert len(logged) == 1 and "no expert reference" in logged[0] and "expert" in logged[0]
    assert _expert_reference(Run(tmp_path / "empty"), "point-mass", study, logged.append) is None
    assert "no dataset in the run" in logged[1]


def test_background_task_can_be_cancelled():
    import time

    from controllers.parallel import BackgroundTask

    task = BackgroundTask(time.sleep, 60)
    t = time.perf_counter()
    task.cancel()
    assert time.perf_counter() - t < 20


def test_a_landing_does_not_depend_on_the_landings_simulated_before_it(tmp_path):
    """One ClosedLoopSimulator serves many landings (a worker's share): each starts from a
    fresh integrator, so a landing simulated after others equals the same landing simulated
    first, to the bit. (Drake's error-controlled integrator would otherwise carry its step
    size over, and a Monte Carlo's numbers would depend on which worker ran what first.)"""
    from certification.monte_carlo import ClosedLoopSimulator
    from controllers.policy import PolicyNetwork
    from tests.test_verification import _pd_policy

    _pd_policy(bump=0.0).float().save(tmp_path / "policy.pt")
    policy = PolicyNetwork.load(tmp_path / "policy.pt")
    x0s = get_spec("point-mass").sample_initial_states(np.random.default_rng(5), 2)
    first = ClosedLoopSimulator(policy).simulate(x0s[0], 8.0)
    sim = ClosedLoopSimulator(policy)
    sim.simulate(x0s[1], 8.0)
    after = sim.simulate(x0s[0], 8.0)
    for a, b in zip(first, after):
        np.testing.assert_array_equal(a, b)
