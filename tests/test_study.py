"""End-to-end: the main command on tiny settings, caching, the report and bad input."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest


def _cli(root, *args):
    env = dict(os.environ, PYTHONPATH=str(root), MPLBACKEND="Agg")
    return subprocess.run([sys.executable, "-m", "pinpoint", *args], capture_output=True, text=True, env=env)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory, root):
    out = tmp_path_factory.mktemp("run") / "RUN"
    r = _cli(root, "run", "--lander", "both", "--out", str(out), "--config", str(root / "tests" / "tiny.yaml"))
    assert r.returncode == 0, r.stderr[-3000:]
    return out


def test_report_has_every_section(tiny_run):
    rep = json.loads((tiny_run / "report.json").read_text())
    for lander in ("point-mass", "rigid-body"):
        r = rep[lander]
        for key in ("quadratic_expert_test", "nnlf_expert_test", "nnlf_mc_test", "nnlf_closed_loop"):
            c = r["certificates"][key]
            assert 0 <= c["fraction"] <= 1 and c["total"] > 0 and c["lower_bound_95"] <= c["fraction"]
            assert c["distribution"] and "worst_vdot" in c and c["level"] in ("I", "II", "none")
        assert r["policy"]["equilibrium_error"] < 1e-9
        assert np.isfinite(r["policy"]["open_loop_test_mse_refined"]) and r["policy"]["constrained_rollout_weight"] == 1.0
        for key in ("landings", "landed", "landed_fraction", "landed_lower_95", "fuel_gap_median_pct", "fuel_gap_p95_pct",
                    "fuel_gap_median_ci95", "fuel_gap_samples"):
            assert key in r["monte_carlo"]
        assert np.isfinite(r["local_linearisation"]["nnlf_growth_rate"]) and len(r["local_linearisation"]["closed_loop_eigenvalues_real"]) == 6
        for key in ("quadratic_expert_best_fraction", "roa_rho", "roa_surrogate_error", "solver"):
            assert key in r["sos"]
        assert r["sos"]["roa_rho"] >= 0
    md = (tiny_run / "report.md").read_text()
    for needle in ("74.8 %", "Monte Carlo", "SOS", "figures/vdot_nnlf_mc_test.png", "Stage timings", "## Settings"):
        assert needle in md
    for fig in ("vdot_quadratic_expert_test.png", "training_curves.png", "monte_carlo_histories.png", "sos_vs_nnlf_coverage.png"):
        assert (tiny_run / "point-mass" / "figures" / fig).stat().st_size > 1000


def test_rerun_is_cached_and_report_rebuilds(tiny_run, root):
    r = _cli(root, "run", "--lander", "point-mass", "--out", str(tiny_run), "--config", str(root / "tests" / "tiny.yaml"))
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stderr.count(": cached") >= 6 and ": running" not in r.stderr
    (tiny_run / "report.md").unlink()
    assert _cli(root, "report", str(tiny_run)).returncode == 0
    assert (tiny_run / "report.md").exists()


def test_late_stage_change_redoes_only_that_stage(tiny_run, root, tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text((root / "tests" / "tiny.yaml").read_text().replace("landings: 6", "landings: 4"))
    r = _cli(root, "run", "--lander", "point-mass", "--out", str(tiny_run), "--config", str(cfg))
    assert r.returncode == 0, r.stderr[-2000:]
    assert "simulate: running" in r.stderr and "train.nnlf: cached" in r.stderr and "data: cached" in r.stderr
    rep = json.loads((tiny_run / "report.json").read_text())
    assert rep["point-mass"]["monte_carlo"]["landings"] == 4
    # The expert's fuel from the same initial states came from the run's cache, not new solves.
    assert "expert fuel (same x0)" not in r.stderr
    rows = json.loads((tiny_run / "point-mass" / "monte_carlo.json").read_text())["rows"]
    assert all(np.isfinite(row["expert_fuel"]) for row in rows)


@pytest.mark.parametrize("args,needle", [
    (["run", "--lander", "moon"], "unknown lander"),
    (["train", "--data", "/nonexistent/data", "--out", "/tmp/x"], "no dataset"),
    (["certify", "/nonexistent/run"], "not a Pinpoint run folder"),
])
def test_bad_input_one_line_exit_2(root, args, needle):
    r = _cli(root, *args)
    assert r.returncode == 2 and needle in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_bad_setting_names_the_field(root, tmp_path):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("monte_carlo:\n  landings: 0\n")
    r = _cli(root, "run", "--lander", "point-mass", "--out", str(tmp_path / "r"), "--config", str(cfg))
    assert r.returncode == 2 and "monte_carlo.landings" in r.stderr
    cfg.write_text("imitation:\n  learning_rat: 0.1\n")
    r = _cli(root, "run", "--lander", "point-mass", "--out", str(tmp_path / "r"), "--config", str(cfg))
    assert r.returncode == 2 and "learning_rat" in r.stderr


def test_per_lander_trajectory_counts(tmp_path):
    from landers.errors import InputError as PinpointError
    from pinpoint.settings import load_settings, preset

    quick = preset("quick")
    assert quick.data.trajectories_for("point-mass") == 180
    assert quick.data.trajectories_for("rigid_body") == 360  # any spelling of the name
    cfg = tmp_path / "c.yaml"
    cfg.write_text("data:\n  trajectories: 12\n")  # one count for every lander
    s = load_settings("quick", str(cfg))
    assert s.data.trajectories_for("point-mass") == s.data.trajectories_for("rigid-body") == 12
    cfg.write_text("data:\n  trajectories: 12\n  trajectories_by_lander: {rigid-body: 20}\n")
    s = load_settings("quick", str(cfg))
    assert (s.data.trajectories_for("point-mass"), s.data.trajectories_for("rigid-body")) == (12, 20)
    for bad, needle in (("{moon: 20}", "unknown lander"), ("{rigid-body: 2}", "trajectories_by_lander.rigid-body"),
                        ("[1, 2]", "data.trajectories_by_lander. must be dict")):
        cfg.write_text(f"data:\n  trajectories_by_lander: {bad}\n")
        with pytest.raises(PinpointError, match=needle):
            load_settings("quick", str(cfg))
