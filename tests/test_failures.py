"""No silent failure: each way a result used to look valid when something failed now
gives an error or a value that says what happened."""

import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from certification.nnlf_training import ConstrainedSettings, NnlfSettings, constrained_training, make_nnlf
from certification.sos import best_quadratic_on_pairs
from controllers.campaign import CampaignSettings, TrajectoryDataset, dataset_info, run_campaign, write_trajectory
from controllers.expert import ExpertSettings, _read_iterations
from landers import get_spec


def _pairs_of(A: np.ndarray, count: int = 300, seed: int = 0):
    X = np.random.default_rng(seed).normal(size=(count, 6))
    return X, X @ A.T


def test_quadratic_sdp_on_a_linear_system_has_the_known_answer():
    """Pairs of a stable linear system: the Lyapunov equation's P certifies all of them,
    so the feasibility SDP must find some P; pairs of an unstable one: no quadratic can."""
    spec = get_spec("point-mass")
    A = -np.diag([1.0, 2.0, 3.0, 1.5, 2.5, 0.5]) + 0.3 * np.triu(np.ones((6, 6)), 1)
    X, F = _pairs_of(A)
    best = best_quadratic_on_pairs(spec, X, F, solver="clarabel")
    assert best["all_pairs_feasible"] is True and best["quadratic_expert_best_fraction"] == 1.0
    P = np.array(best["best_P"])
    assert np.all(np.einsum("ij,jk,ik->i", X, P, F) <= 1e-6 * np.abs(X).max() ** 2)
    X, F = _pairs_of(-A)  # every mode unstable: x^T P A x > 0 somewhere for any P > 0
    best = best_quadratic_on_pairs(spec, X, F, solver="clarabel")
    assert best["all_pairs_feasible"] is False and "Infeasible" in best["all_pairs_status"]


def test_a_failed_sdp_reports_no_quadratic_instead_of_the_identity():
    spec = get_spec("point-mass")
    X, F = _pairs_of(-np.eye(6))
    # Two iterations are not enough for Clarabel: a genuine solver failure.
    best = best_quadratic_on_pairs(spec, X, F, solver="clarabel", max_iterations=2)
    assert best["relaxation_solved"] is False and best["best_P"] is None
    assert np.isnan(best["quadratic_expert_best_fraction"]) and best["all_pairs_feasible"] is None


def test_diverged_or_unvalidated_co_training_says_so():
    spec = get_spec("point-mass")
    rng = np.random.default_rng(0)
    X = spec.sample_initial_states(rng, 200)
    U = np.tile(spec.hover_thrust, (200, 1)) - X[:, :3] - 2 * X[:, 3:]
    from tests.test_learning import _policy

    s = ConstrainedSettings(max_episodes=2, samples_per_episode=400, batch_size=200, validation_samples=300)
    out = constrained_training(make_nnlf(spec, NnlfSettings(layers=(8, 8, 8))), _policy(), spec, X, U,
                               np.zeros((0, 6)), np.zeros((0, 3)), s, progress=False)
    assert out["stopping_pairs"] == "training" and all(np.isfinite(e["mse_val"]) for e in out["episodes"])
    policy = _policy()
    with torch.no_grad():
        policy.net[0].weight.fill_(float("nan"))  # a diverged policy
    with pytest.raises(FloatingPointError, match="diverged at episode 0"):
        constrained_training(make_nnlf(spec, NnlfSettings(layers=(8, 8, 8))), policy, spec, X, U, X, U, s,
                             progress=False)


def test_unknown_iteration_counts_are_not_summed_or_counted(tmp_path):
    assert _read_iterations(str(tmp_path / "no_such_log.txt")) == -1
    settings = CampaignSettings(trajectories=3, seed=1, expert=ExpertSettings(nodes=20))
    run_campaign(tmp_path / "d", settings, progress=False)
    ds = TrajectoryDataset(tmp_path / "d")
    rec = ds.trajectory(0)
    from controllers.expert import ExpertSolution

    fields = {k: rec[k] for k in ("x0", "success", "reason", "cost", "t_final", "times", "states", "controls",
                                  "total_iterations", "attempts", "solve_seconds", "max_defect",
                                  "max_bound_violation", "terminal_error", "guess")}
    write_trajectory(tmp_path / "d", 0, ExpertSolution(lander="point-mass", iterations=-1, **fields))
    info = dataset_info(tmp_path / "d")
    known = [ds.trajectory(i)["iterations"] for i in (1, 2)]
    assert info["iterations_unknown"] == 1 and info["median_iterations"] == float(np.median(known))


def test_expert_failures_are_recorded_retried_and_listed(tmp_path):
    """Two IPOPT iterations cannot solve a landing: every attempt fails, each is recorded
    with its reason and attempt count, and dataset info lists the failures."""
    settings = CampaignSettings(trajectories=3, seed=4, expert=ExpertSettings(nodes=20, max_iterations=2, attempts=2))
    info = run_campaign(tmp_path / "d", settings, progress=False)
    assert len(info["failures"]) == 3 and all(f["reason"].startswith("IPOPT") for f in info["failures"])
    ds = TrajectoryDataset(tmp_path / "d")
    for i in range(3):
        rec = ds.trajectory(i)
        assert not rec["success"] and rec["attempts"] == 2 and rec["total_iterations"] >= rec["iterations"]
    assert sum(s["trajectories"] for s in info["splits"].values()) == 0
    status = ds.split_status("test")
    assert status["failed"] == status["requested"] == len(ds.splits["test"])


def test_a_damaged_fuel_cache_is_moved_aside_and_reported(tmp_path):
    from certification.monte_carlo import EXPERT_FUEL_CACHE, read_fuel_cache

    path = tmp_path / EXPERT_FUEL_CACHE
    path.write_text("{not json")
    cache, status = read_fuel_cache(path)
    assert cache == {} and status.startswith("damaged") and (tmp_path / (EXPERT_FUEL_CACHE + ".damaged")).exists()
    assert not path.exists()
    assert read_fuel_cache(path) == ({}, "none")


def test_every_subcommand_is_there_and_a_bug_is_not_bad_input(root):
    env = dict(os.environ, PYTHONPATH=str(root))
    r = subprocess.run([sys.executable, "-m", "pinpoint", "--help"], capture_output=True, text=True, env=env)
    for command in ("expert", "generate", "dataset", "train", "certify", "sos", "simulate", "verify", "run", "report"):
        assert command in r.stdout
    bug = ("import sys, pinpoint.cli as c\n"
           "def broken(args):\n    raise ValueError('an internal bug')\n"
           "c.cmd_report = broken\nsys.exit(c.main(['report', 'x']))\n")
    r = subprocess.run([sys.executable, "-c", bug], capture_output=True, text=True, env=env)
    assert r.returncode == 1 and "Traceback" in r.stderr and "ValueError: an internal bug" in r.stderr
    r = subprocess.run([sys.executable, "-m", "pinpoint", "run", "--lander", "point-mass", "--device", "tpu"],
                       capture_output=True, text=True, env=env)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "--device" in r.stderr
