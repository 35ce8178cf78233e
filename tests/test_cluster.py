"""The Dask executor on a real LocalCluster (two single-threaded worker processes): the
same data as a local run, with a worker killed mid-campaign."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from distributed import Client, LocalCluster

from controllers.campaign import TrajectoryDataset
from controllers.parallel import DaskExecutor
# Imported here, not inside the tests: pytest rewrites a test module's asserts as it
# imports it, and CPython 3.11's compiler is not safe to run beside the LocalCluster's
# threads ("SystemError: AST constructor recursion depth mismatch", seen once).
from tests.test_verification import _pd_policy, _problem

ARGS = ["--lander", "point-mass", "--trajectories", "12", "--nodes", "30", "--seed", "11"]


@pytest.fixture(scope="module")
def cluster():
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as c:
        yield c


def _cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "pinpoint", *args], capture_output=True, text=True, **kw)


def test_campaign_on_dask_survives_a_killed_worker_and_equals_a_local_run(tmp_path, root, cluster):
    env = dict(os.environ, PYTHONPATH=str(root))
    out = tmp_path / "dask"
    proc = subprocess.Popen([sys.executable, "-m", "pinpoint", "generate", *ARGS, "--out", str(out), "--quiet",
                             "--scheduler", cluster.scheduler_address],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 180
    while time.time() < deadline and proc.poll() is None and len(list(out.glob("trajectories/0*.npz"))) < 2:
        time.sleep(0.05)
    with Client(cluster.scheduler_address) as client:
        pids = client.run(os.getpid)
        victim = sorted(pids.values())[0]
    os.kill(victim, signal.SIGKILL)  # its chunk in flight is lost and must be solved elsewhere
    solved_when_killed = len(list(out.glob("trajectories/0*.npz")))
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stderr
    assert 2 <= solved_when_killed < 12
    local = tmp_path / "local"
    r = _cli("generate", *ARGS, "--out", str(local), "--quiet", "--workers", "2", env=env)
    assert r.returncode == 0, r.stderr
    a, b = TrajectoryDataset(out).records(), TrajectoryDataset(local).records()
    assert sorted(a) == sorted(b) == list(range(12))
    for i in a:
        for key in ("x0", "states", "controls", "times", "cost", "success"):
            np.testing.assert_array_equal(a[i][key], b[i][key])
    info = json.loads(_cli("dataset", "info", str(out), "--json", env=env).stdout)
    assert info["trajectory_ids"] == list(range(12)) and info["completed"] == 12


def test_chunks_are_few_and_every_item_comes_back_once(cluster):
    executor = DaskExecutor(cluster.scheduler_address, max_chunks=7)
    try:
        assert executor.workers == 2
        got = sorted(executor.map_unordered(abs, range(-50, 0)))
    finally:
        executor.close()
    assert got == list(range(1, 51))


def test_monte_carlo_on_dask_equals_the_local_pool(tmp_path, cluster):
    from certification.lyapunov import NeuralLyapunov
    from certification.monte_carlo import MonteCarloSettings, run_monte_carlo
    from controllers.expert import ExpertSettings

    _pd_policy(bump=0.0).float().save(tmp_path / "policy.pt")
    NeuralLyapunov(6, (8, 8, 8)).save(tmp_path / "nnlf.pt")
    s = MonteCarloSettings(landings=6, expert_fuel_landings=2, min_horizon=4.0)
    expert = ExpertSettings(nodes=30)
    local = run_monte_carlo(tmp_path / "policy.pt", tmp_path / "nnlf.pt", s, workers=2, expert_settings=expert,
                            progress=False)
    executor = DaskExecutor(cluster.scheduler_address)
    try:
        dask = run_monte_carlo(tmp_path / "policy.pt", tmp_path / "nnlf.pt", s, expert_settings=expert,
                               progress=False, executor=executor)
    finally:
        executor.close()
    assert [r["landed"] for r in dask.rows] == [r["landed"] for r in local.rows]
    for key in ("fuel", "expert_fuel", "final_position_error"):
        np.testing.assert_array_equal([r[key] for r in dask.rows], [r[key] for r in local.rows])
    assert np.isfinite(local.rows[0]["expert_fuel"])  # the expert solves ran on the workers too


def test_no_scheduler_is_one_line_and_exit_2(tmp_path, root):
    env = dict(os.environ, PYTHONPATH=str(root))
    r = _cli("generate", *ARGS, "--out", str(tmp_path / "d"), "--scheduler", "tcp://127.0.0.1:9", env=env)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "--scheduler tcp://127.0.0.1:9" in r.stderr
    assert not (tmp_path / "d").exists()


def test_verifier_bounds_on_dask_equal_the_serial_ones_and_a_search_proves_the_same(cluster):
    """The verifier's boxes bounded on the cluster's workers: the same bounds to float64
    rounding, and a whole candidate search (planted PD loop) proves a set as it does here."""
    from certification.verification import CandidateGraph, ClosedLoopBounds, VerificationSettings, verify_candidate
    from certification.verification.graph import _evaluate_np
    from certification.verification.search import _branching_map

    policy = _pd_policy(bump=6.0)
    problem = _problem(policy)
    graph = CandidateGraph(problem.candidate)
    bounds = ClosedLoopBounds(graph, policy, problem.spec, _branching_map(graph, policy, problem.spec)[0])
    rng = np.random.default_rng(5)
    zc, zr = rng.normal(size=(400, 6)) * 0.5, np.abs(rng.normal(size=(400, 6))) * 0.05
    serial = _evaluate_np(bounds, zc, zr, True, 64, 1e-3, 1e-6)
    bounds.start_pool(1, cluster.scheduler_address)
    try:
        on_dask = _evaluate_np(bounds, zc, zr, True, 64, 1e-3, 1e-6)
        assert bounds._pool.parts == 3  # this process and the two workers
    finally:
        bounds.close_pool()
    for key in serial:
        np.testing.assert_allclose(on_dask[key], serial[key], rtol=1e-9, atol=1e-12, err_msg=key)
    rec = verify_candidate(problem, VerificationSettings(check_samples=0), 15.0, progress=False,
                           scheduler=cluster.scheduler_address)
    assert rec["sound"] and rec["level"] > rec["inner_level"] > 0


def test_verify_with_no_scheduler_listening_exits_2(tmp_path, root):
    r = _cli("verify", str(tmp_path), "--scheduler", "tcp://127.0.0.1:9", env=dict(os.environ, PYTHONPATH=str(root)))
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "--scheduler tcp://127.0.0.1:9" in r.stderr
