"""End-to-end: the main command on tiny settings, caching, the report and bad input."""

import copy
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from landers.errors import InputError as PinpointError


def _cli(root, *args, cwd=None, **env_vars):
    env = dict(os.environ, PYTHONPATH=str(root), MPLBACKEND="Agg", **env_vars)
    return subprocess.run([sys.executable, "-m", "pinpoint", *args], capture_output=True, text=True, env=env, cwd=cwd)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory, root):
    out = tmp_path_factory.mktemp("run") / "RUN"
    r = _cli(root, "run", "--lander", "both", "--out", str(out), "--config", str(root / "tests" / "tiny.yaml"))
    assert r.returncode == 0, r.stderr[-3000:]
    return out


def test_report_has_every_section(tiny_run):
    from certification.certificates import clopper_pearson_lower
    from certification.verification import CHECK_SHARE
    from certification.lyapunov import NeuralLyapunov, batched_vdot
    from controllers.campaign import TrajectoryDataset

    rep = json.loads((tiny_run / "report.json").read_text())
    for lander in ("point-mass", "rigid-body"):
        r = rep[lander]
        d = tiny_run / lander
        ds = TrajectoryDataset(d / "data")
        Xt, Ut, ids = ds.pairs("test")
        # The step-1 certificate is what the files say, by trajectory and by state.
        vd = batched_vdot(NeuralLyapunov.load(d / "nnlf_step1.pt"), ds.spec, Xt, Ut)
        c = r["certificates"]["nnlf_expert_test"]
        assert c["sampling_unit"] == "trajectory" and c["total"] == len(set(ids.tolist()))
        assert c["states"] == len(Xt) and c["states_satisfied"] == int((vd <= 0).sum())
        assert c["satisfied"] == sum(bool(np.all(vd[ids == i] <= 0)) for i in set(ids.tolist()))
        assert c["test_trajectories"] == ds.split_status("test")
        for key in ("quadratic_expert_test", "nnlf_expert_test", "nnlf_mc_test", "nnlf_closed_loop"):
            c = r["certificates"][key]
            assert c["fraction"] == c["satisfied"] / c["total"]
            assert c["lower_bound_95"] == pytest.approx(clopper_pearson_lower(c["satisfied"], c["total"]), abs=1e-12)
            assert c["level"] == ("II" if c["lower_bound_95"] >= c["p_satisfy"] else "none")
        assert r["certificates"]["nnlf_mc_test"]["sampling_unit"] == "state"
        mc = r["monte_carlo"]
        assert r["certificates"]["nnlf_closed_loop"]["sampling_unit"] == "trajectory"
        assert r["certificates"]["nnlf_closed_loop"]["total"] == mc["landings"] == 6
        rows = json.loads((d / "monte_carlo.json").read_text())["rows"]
        assert mc["landed"] == sum(row["landed"] for row in rows)
        assert mc["fuel_gap_samples"] == sum(np.isfinite(row["fuel_gap_pct"]) for row in rows)
        # The first landings are the test split's trajectories, with the expert's fuel from
        # their files; the other 2 fuel landings were solved in the background.
        test = [ds.trajectory(i) for i in ds.splits["test"]]
        assert (mc["expert_fuel_from_reference"], mc["expert_fuel_solved"]) == (len(test), 6 - len(test))
        for row, rec in zip(rows, test):
            assert row["x0"] == rec["x0"].tolist()
            assert row["expert_fuel"] == pytest.approx(np.trapezoid(np.linalg.norm(rec["controls"], axis=1),
                                                                    rec["times"]), rel=1e-12)
        assert r["policy"]["equilibrium_error"] < 1e-9
        # The polish ran (tiny.yaml) from the co-trained policy, which is kept beside it.
        polish = json.loads((d / "polish_log.json").read_text())
        assert r["policy"]["polish_steps"] == 10 and r["policy"]["polish_best_step"] == polish["best_step"]
        assert (d / "policy_constrained.pt").exists() and [e["step"] for e in polish["log"]][-1] == 10
        assert np.isfinite(r["policy"]["open_loop_test_mse_refined"]) and r["policy"]["constrained_rollout_weight"] == 1.0
        loc = r["local_linearisation"]
        assert loc["nnlf_locally_decreasing"] == (loc["nnlf_growth_rate"] < 0)
        assert loc["best_possible_growth_rate"] == pytest.approx(2 * max(loc["closed_loop_eigenvalues_real"]))
        sos = r["sos"]
        assert sos["roa_caveat"] == "surrogate only, not a certificate of the true loop"
        assert sos["roa_rho"] == 0 or sos["roa_check_samples"] > 0
        for name in ("nnlf", "quadratic_funnel", "quadratic_lyapunov", "quadratic_sdp", "quadratic_half"):
            v = r["verification"][name]
            assert v["full_domain_lower"] == list(ds.spec.domain_lower) and v["sound"] in (True, False)
            assert all(lo <= d <= 0 for lo, d in zip(v["full_domain_lower"], v["domain_lower"]))  # D_c within D
            if v["sound"]:  # a proved set: its own cross-check found nothing, and its levels are ordered
                assert v["level"] > v["inner_level"] > 0 and v["delta"] > 0 and v["inner_within_tolerance"]
                assert v["sampled_check"]["violations"] == 0
                chk = v["sampled_check"]  # its pilot estimate is kept when at most CHECK_SHARE of the share
                kept = (chk["seconds_expected"] <= CHECK_SHARE * v["budget_seconds"]
                        and not v["budget_kind"].startswith("boxes"))  # a box budget keeps nothing for it
                assert chk["seconds_expected"] > 0 and chk["seconds_reserved"] == (chk["seconds_expected"] if kept else 0.0)
            else:
                assert v["reason"]
            # The funnel against the tolerances: a multiple proved inside, or none.
            assert v["contains_tolerance_box"] == (v["tolerance_box_multiple"] >= 1.0)
            assert v["tolerance_box_multiple"] == 0.0 or v["sound"]
        reach = r["reach"]
        for key in ("sound", "level", "epsilon", "time_bound", "proved_boxes", "proved_volume_fraction",
                    "sampled_fraction", "seconds", "boxes_file"):
            assert key in reach
        boxes = json.loads((d / reach["boxes_file"]).read_text())
        assert len(boxes["lower"]) == len(boxes["upper"]) == reach["proved_boxes"]
        assert (reach["time_bound"] is None) == (reach["proved_boxes"] == 0)
    # --lander both: the lander with the longer estimated study solved its campaigns on
    # every worker before the landers' processes started; the other solved its own in its
    # process, after them.
    from pinpoint.estimate import estimate_seconds
    from pinpoint.settings import settings_from_record

    made = settings_from_record(json.loads((tiny_run / "settings.json").read_text()))
    first, other = sorted(("point-mass", "rigid-body"),
                          key=lambda ld: -sum(estimate_seconds(made.for_lander(ld), ld, 1, 1).values()))
    st = {lander: json.loads((tiny_run / lander / "stages.json").read_text()) for lander in ("point-mass", "rigid-body")}
    other_start = st[other]["data"]["finished"] - st[other]["data"]["seconds"]
    assert st[first]["data.terminal"]["finished"] <= other_start + 0.5
    # Its schedule, fixed from the estimates before the landers started: one torch thread
    # each, then every core for the longer study from the stage where the other's study is
    # estimated to have ended (pinpoint.threads.CoreShare).
    from pinpoint.estimate import PIPELINE_STAGES, side_by_side_schedule

    meta = json.loads((tiny_run / "settings.json").read_text())
    cores = meta["thread_environment"]["threads"]
    schedule = meta["side_by_side"]["all_cores_from"]
    assert schedule == side_by_side_schedule(made, ["point-mass", "rigid-body"], 2) and set(schedule) <= {first}
    for lander in ("point-mass", "rigid-body"):
        start = PIPELINE_STAGES.index(schedule[lander]) if lander in schedule else len(PIPELINE_STAGES)
        for stage in PIPELINE_STAGES[1:]:
            if stage in st[lander] and stage != "train.nnlf_expert":  # step 1 runs in its own process
                want = cores if PIPELINE_STAGES.index(stage) >= start else max(1, cores // 2)
                assert st[lander][stage]["threads"] == want, (lander, stage, st[lander][stage])
    md = (tiny_run / "report.md").read_text()
    for needle in ("74.8 %", "Monte Carlo", "surrogate only, not a certificate of the true loop", "### Verified",
                   "figures/vdot_nnlf_mc_test.png", "Stage timings", "## Settings", "sampling unit"):
        assert needle in md
    for fig in ("vdot_quadratic_expert_test.png", "training_curves.png", "monte_carlo_histories.png",
                "sos_vs_nnlf_coverage.png", "verified_sets.png"):
        assert (tiny_run / "point-mass" / "figures" / fig).stat().st_size > 1000
    # The summary: at most ten lines; each proved set with its level; X_MC without Level II
    # among what fell short, and only then.
    summary = md.split("## Summary", 1)[1].split("Command:", 1)[0]
    lines = [line for line in summary.splitlines() if line.startswith("- ")]
    assert 3 <= len(lines) <= 10 and lines[0].startswith("- **Proved**")
    for lander in ("point-mass", "rigid-body"):
        for v in rep[lander]["verification"].values():
            if v["sound"]:
                assert f"c = {v['level']:.3g}" in lines[0]
                assert f"within {v['landing_time_bound']:.3g} s" in lines[0]  # every sound set has one
                assert v["xmc_mass"] > 0 or f"X_MC mass 0 of {v['size_samples']:,} samples" in lines[0]
        short = f"{lander}: X_MC's 95 % lower bound" in summary
        no_level = rep[lander]["certificates"]["nnlf_mc_test"]["level"] == "none"
        assert short == no_level or (no_level and len(lines) == 10)  # ten lines: the rest cut


def test_main_job_benchmark_prints_the_run_beside_its_estimate(tiny_run, root, tmp_path):
    """benchmarks/main_job.py: the run's own stage seconds and the estimate that
    `pinpoint run` prints for the settings the run recorded, stage by stage."""
    from pinpoint.estimate import estimate_seconds
    from pinpoint.settings import settings_from_record

    r = subprocess.run([sys.executable, str(root / "benchmarks" / "main_job.py"), str(tiny_run), "--lander",
                        "rigid-body", "--wall", "123.5", "--result", str(tmp_path / "m.json")], capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=str(root)))
    assert r.returncode == 0, r.stderr[-2000:]
    rows = {line.split()[0]: line.split()[1:] for line in r.stdout.splitlines()[3:]}
    s = settings_from_record(json.loads((tiny_run / "settings.json").read_text())).for_lander("rigid-body")
    est = estimate_seconds(s, "rigid-body", 2)
    stages = json.loads((tiny_run / "rigid-body" / "stages.json").read_text())
    for name, seconds in est.items():
        rec = stages[name]
        own = rec["waited"] if rec.get("background") else rec["seconds"]  # the critical path's share
        assert float(rows[name][0]) == pytest.approx(own, abs=0.5), name
        assert float(rows[name][1]) == pytest.approx(seconds, abs=0.5), name
    assert rows["data.terminal"][1:3] == ["(in", "data)"]
    assert float(rows["total"][1]) == pytest.approx(sum(est.values()), abs=0.5)
    saved = json.loads((tmp_path / "m.json").read_text())
    assert saved["rows"][-1][:2] == ["the command, set-up included (--wall)", 123.5]
    made = json.loads((tiny_run / "settings.json").read_text())
    assert saved["commit"] == made.get("commit", "unknown (the run did not record it)") != ""
    # The estimate follows the settings: twice the local-decay steps, more local-decay time.
    longer = copy.deepcopy(s)
    longer.local_decay.steps = 2 * max(s.local_decay.steps, 1)
    assert estimate_seconds(longer, "rigid-body", 2)["train.local_decay"] > est["train.local_decay"]
    longer.polish.steps = 2 * max(s.polish.steps, 1)
    assert estimate_seconds(longer, "rigid-body", 2)["train.polish"] > est["train.polish"] > 0
    longer.polish.steps = 0
    assert estimate_seconds(longer, "rigid-body", 2)["train.polish"] == 0


def test_the_printed_estimate_applies_the_landers_own_settings():
    """The rigid body's quick preset rolls out at 0.04 s, not 0.08 s: its printed refinement
    estimate is its own, twice the point mass's settings would give."""
    from pinpoint.estimate import estimate_line, estimate_seconds
    from pinpoint.settings import preset

    s = preset("quick")
    own = estimate_seconds(s.for_lander("rigid-body"), "rigid-body", 2)
    shared = estimate_seconds(s, "rigid-body", 2)
    assert own["train.refinement"] == pytest.approx(2 * shared["train.refinement"])
    line = estimate_line(s, "rigid-body", 2)
    assert f"train.refinement {own['train.refinement'] / 60:.1f}," in line
    assert f"{sum(own.values()) / 60:.1f} min" in line and "on 2 workers" in line


def test_rerun_is_cached_and_report_rebuilds(tiny_run, root):
    r = _cli(root, "run", "--lander", "point-mass", "--out", str(tiny_run), "--config", str(root / "tests" / "tiny.yaml"))
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stderr.count(": cached") >= 8 and ": running" not in r.stderr
    (tiny_run / "report.md").unlink()
    assert _cli(root, "report", str(tiny_run)).returncode == 0
    assert (tiny_run / "report.md").exists()


def test_a_moved_run_folder_stays_cached(tiny_run, root, tmp_path):
    """A copy of the run in another folder, named by a relative path from another working
    directory, with the settings the run recorded: every stage is cached (no key holds
    the folder's path), and its datasets are the copy's own, not the original's."""
    from pinpoint.run_folder import Run
    from pinpoint.stages import dataset_dir

    moved = tmp_path / "elsewhere" / "RUN"
    shutil.copytree(tiny_run, moved)
    recorded = json.loads((moved / "settings.json").read_text())["settings"]
    cfg = tmp_path / "recorded.yaml"
    cfg.write_text(json.dumps(recorded))  # JSON is YAML
    # The point mass: the other tests that rerun the tiny run rerun it alone, so the
    # settings the run last recorded are those of its stages (the rigid body's may differ).
    r = _cli(root, "run", "--lander", "point-mass", "--out", "elsewhere/RUN", "--config", str(cfg), cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stderr.count(": cached") >= 13 and ": running" not in r.stderr, r.stderr[-3000:]
    for lander in ("point-mass", "rigid-body"):
        assert dataset_dir(Run(moved), lander) == moved / lander / "data"
        assert dataset_dir(Run(moved), lander, "data.terminal") == moved / lander / "data_terminal"


def test_a_data_stage_of_the_earlier_key_stays_cached(tiny_run, tmp_path):
    """A data-stage record of the earlier versions (its key held the dataset's path as
    --out spelled it) counts as finished and keeps its key, so the stages after it stay
    cached; its dataset is still the run's own folder."""
    from controllers.campaign import CampaignSettings
    from pinpoint import stages
    from pinpoint.run_folder import Run, settings_hash
    from pinpoint.settings import settings_from_record

    run = tmp_path / "RUN"
    shutil.copytree(tiny_run, run)
    s = settings_from_record(json.loads((run / "settings.json").read_text())).for_lander("point-mass")
    campaign = CampaignSettings(lander="point-mass", trajectories=s.data.trajectories_for("point-mass"),
                                seed=s.data.seed, expert=s.data.expert)
    old_path = "runs/as-spelled-then/point-mass/data"
    legacy = settings_hash({"campaign": campaign.identity(), "data": old_path})
    record = run / "point-mass" / "stages.json"
    st = json.loads(record.read_text())
    assert st["data"]["key"] != legacy
    st["data"].update(key=legacy, data_dir=old_path)
    record.write_text(json.dumps(st))
    logs = []
    assert stages.stage_data(Run(run), "point-mass", s, workers=1, log=logs.append) == run / "point-mass" / "data"
    assert len(logs) == 1 and "data: cached" in logs[0], logs
    assert json.loads(record.read_text())["data"]["key"] == legacy
    assert stages.dataset_dir(Run(run), "point-mass") == run / "point-mass" / "data"


def test_late_stage_change_redoes_only_that_stage(tiny_run, root, tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text((root / "tests" / "tiny.yaml").read_text().replace("landings: 6", "landings: 4"))
    r = _cli(root, "run", "--lander", "point-mass", "--out", str(tiny_run), "--config", str(cfg))
    assert r.returncode == 0, r.stderr[-2000:]
    assert "simulate: running" in r.stderr and "train.nnlf: cached" in r.stderr and "data: cached" in r.stderr
    rep = json.loads((tiny_run / "report.json").read_text())
    assert rep["point-mass"]["monte_carlo"]["landings"] == 4
    # The expert's fuel from the same initial states came from the dataset's test split and
    # the run's cache, not new solves: the 4 landings are the test split's trajectories.
    assert "expert fuel (same x0)" not in r.stderr
    mc = rep["point-mass"]["monte_carlo"]
    test_ids = json.loads((tiny_run / "point-mass" / "data" / "manifest.json").read_text())["splits"]["test"]
    assert len(test_ids) == 4 and (mc["expert_fuel_from_reference"], mc["expert_fuel_solved"]) == (4, 0)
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
    from pinpoint.settings import load_settings, preset

    quick = preset("quick")
    assert quick.data.trajectories_for("point-mass") == 1080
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


def test_settings_rebuild_from_settings_json(root, tmp_path):
    from pinpoint.run_folder import Run
    from pinpoint.settings import load_settings, settings_from_record
    from pinpoint.stages import record_run_metadata

    s = load_settings("quick", str(root / "tests" / "tiny.yaml"))
    record_run_metadata(Run(tmp_path), s, ["point-mass"], ["pinpoint", "run"])
    back = settings_from_record(json.loads((tmp_path / "settings.json").read_text()))
    assert back == s and back.for_lander("rigid-body") == s.for_lander("rigid-body")


def test_nnlf_step1_beside_the_refinement_equals_it_in_line(tiny_run, root, tmp_path):
    """With a core to spare (2 torch threads, the refinement on 1), NNLF step 1 runs in a
    background process on one thread; it trains the network that the step gives in line on
    one thread (the tiny run's, whose landers had one thread each), and a rerun is cached."""
    import torch

    from controllers.training_loop import torch_threads
    from pinpoint.run_folder import Run
    from pinpoint.settings import load_settings
    from pinpoint.stages import load_training_pairs, start_nnlf_expert

    s = load_settings("quick", str(root / "tests" / "tiny.yaml")).for_lander("point-mass")
    d = tiny_run / "point-mass"
    pairs = load_training_pairs(Run(tiny_run), "point-mass", s, d / "data", d / "data_terminal", log=lambda m: None)
    logs = []
    with torch_threads(2):
        rec = start_nnlf_expert(Run(tmp_path / "beside"), "point-mass", s, pairs, logs.append,
                                beside="the refinement").result()
    assert rec["background"] and rec["threads"] == 1 and rec["seconds"] > 0, rec
    assert "background process" in logs[0]
    with torch_threads(1):
        inline = start_nnlf_expert(Run(tmp_path / "inline"), "point-mass", s, pairs, logs.append).result()
    assert not inline["background"] and inline["key"] == rec["key"]
    files = [tmp_path / "beside" / "point-mass" / "nnlf_step1.pt", tmp_path / "inline" / "point-mass" / "nnlf_step1.pt",
             d / "nnlf_step1.pt"]
    nets = [torch.load(f, weights_only=True)["state_dict"] for f in files]
    assert all(torch.equal(nets[0][k], other[k]) for other in nets[1:] for k in nets[0])
    with torch_threads(2):
        again = start_nnlf_expert(Run(tmp_path / "beside"), "point-mass", s, pairs, logs.append, beside="the refinement")
        assert not again.running
        again.result()
    assert "train.nnlf_expert: cached" in logs[-1]
    timings = json.loads((tmp_path / "beside" / "report.json").read_text())["point-mass"]["timings"]
    assert [k for k in timings if k.startswith("train.nnlf_expert (in a background process")], timings


def test_nnlf_step1_runs_beside_the_cloning_when_no_refinement_runs(tiny_run, root, tmp_path):
    """Without a refinement and with 2 torch threads, NNLF step 1 runs in a background
    process beside the cloning, which gives it one of the threads: both stages record one
    thread, step 1 trains the network it trains in line on one thread (the tiny run's),
    and the training goes on to the final policy."""
    import dataclasses

    import torch

    from controllers.training_loop import torch_threads
    from pinpoint.run_folder import Run
    from pinpoint.settings import load_settings
    from pinpoint.stages import stage_train

    s = load_settings("quick", str(root / "tests" / "tiny.yaml")).for_lander("point-mass")
    s = dataclasses.replace(s, refinement=dataclasses.replace(s.refinement, steps=0))
    d = tiny_run / "point-mass"
    logs = []
    run = Run(tmp_path / "run")
    with torch_threads(2):
        stage_train(run, "point-mass", s, d / "data", logs.append, terminal=d / "data_terminal")
        assert torch.get_num_threads() == 2  # the cloning's thread came back
    stages = run.stages("point-mass")
    assert stages["train.nnlf_expert"]["background"] and stages["train.nnlf_expert"]["threads"] == 1, stages
    assert stages["train.imitation"]["threads"] == 1, stages["train.imitation"]
    assert any("beside the cloning" in m for m in logs), logs
    assert "train.refinement" not in stages and (run.lander_dir("point-mass") / "policy.pt").exists()
    mine = torch.load(run.lander_dir("point-mass") / "nnlf_step1.pt", weights_only=True)["state_dict"]
    inline = torch.load(d / "nnlf_step1.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(mine[k], inline[k]) for k in inline)


def test_train_certify_simulate_sos_verify_from_the_cli(tiny_run, root, tmp_path):
    """Each stage command on its own, on the tiny run's point-mass dataset."""
    run = tmp_path / "RUN2"
    cfg = str(root / "tests" / "tiny.yaml")
    # One torch thread, as each lander of the tiny run's '--lander both' had: at two threads
    # the matrix products may sum in another order, and the networks then differ in the
    # last bits (seen on an AMD EPYC machine for the NNLF's pretraining).
    r = _cli(root, "--threads", "1", "train", "--data", str(tiny_run / "point-mass" / "data"), "--out", str(run),
             "--config", cfg, "--terminal-data", str(tiny_run / "point-mass" / "data_terminal"))
    assert r.returncode == 0, r.stderr[-2000:]
    d = run / "point-mass"
    for f in ("policy_pretrained.pt", "policy_refined.pt", "nnlf_step1.pt", "nnlf_step2.pt", "policy.pt", "nnlf.pt"):
        assert (d / f).stat().st_size > 1000
    # The same data, settings and thread count give the same networks as the full run's.
    import torch
    a = torch.load(d / "policy.pt", weights_only=True)["state_dict"]
    b = torch.load(tiny_run / "point-mass" / "policy.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    for args, out in ((["certify"], "certificates.json"), (["simulate", "--landings", "3"], "monte_carlo.json"),
                      (["sos"], "sos.json"), (["verify", "--budget-minutes", "0.1"], "verification.json")):
        r = _cli(root, *args, str(run))
        assert r.returncode == 0, (args, r.stderr[-2000:])
        assert (d / out).exists()
    rep = json.loads((run / "report.json").read_text())["point-mass"]
    assert rep["monte_carlo"]["landings"] == 3 and set(rep["verification"]) == {
        "nnlf", "quadratic_lqr", "quadratic_funnel", "quadratic_lyapunov", "quadratic_sdp", "quadratic_half"}
    # 6 s shared cheapest first: 1/2 x^T x gets a sixth, the NNLF (last) what is left.
    ver = rep["verification"]
    assert not any(v.get("wall_guard_fired") for v in ver.values())
    assert ver["quadratic_half"]["budget_seconds"] == pytest.approx(6 / 6, abs=0.05)
    # The tiny config trains without a terminal law, so its LQR candidate is refused, saying why.
    assert not ver["quadratic_lqr"]["sound"] and "terminal law" in ver["quadratic_lqr"]["reason"]
    assert 6 / 6 - 0.05 <= ver["nnlf"]["budget_seconds"] <= 6 - sum(
        ver[c]["seconds"] for c in ("quadratic_half", "quadratic_sdp", "quadratic_lyapunov", "quadratic_lqr",
                                    "quadratic_funnel")) + 0.05
    assert "ratio" in ver["quadratic_funnel"]["funnel_sdp"]
    for bad in (["verify", str(run), "--budget-minutes", "0"], ["verify", str(tmp_path / "none")]):
        r = _cli(root, *bad)
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_per_lander_overrides(tmp_path):
    from pinpoint.settings import load_settings

    cfg = tmp_path / "c.yaml"
    cfg.write_text("by_lander:\n  rigid_body:\n    local_decay: {steps: 7}\n    monte_carlo: {landings: 3}\n")
    s = load_settings("quick", str(cfg))
    rb, pm = s.for_lander("rigid-body"), s.for_lander("point-mass")
    assert (rb.local_decay.steps, rb.monte_carlo.landings) == (7, 3)
    assert (pm.local_decay.steps, pm.monte_carlo.landings) == (s.local_decay.steps, s.monte_carlo.landings)
    # Merged into the preset's per-lander values: the rigid body keeps its other ones.
    quick_rb = load_settings("quick").for_lander("rigid-body")
    assert rb.local_decay.learning_rate == quick_rb.local_decay.learning_rate != pm.local_decay.learning_rate
    assert rb.refinement.time_step == quick_rb.refinement.time_step != pm.refinement.time_step
    # A section's field set in a config is for every lander: the preset's per-lander value
    # of that field gives way (its other per-lander values stay), unless by_lander sets it.
    cfg.write_text("constrained: {max_episodes: 5}\nlocal_decay: {steps: 9}\n"
                   "by_lander: {rigid-body: {local_decay: {steps: 11}}}\n")
    s = load_settings("quick", str(cfg))
    rb, pm = s.for_lander("rigid-body"), s.for_lander("point-mass")
    assert quick_rb.constrained.max_episodes != 5 and rb.constrained.max_episodes == pm.constrained.max_episodes == 5
    assert (rb.local_decay.steps, pm.local_decay.steps) == (11, 9)
    assert rb.local_decay.learning_rate == quick_rb.local_decay.learning_rate
    for bad, needle in (("by_lander: {moon: {}}", "unknown lander"),
                        ("by_lander: {rigid-body: {local_decay: {stepz: 1}}}", "by_lander.rigid-body.local_decay.stepz"),
                        ("by_lander: {rigid-body: {local_decay: {steps: -1}}}", "local_decay.steps")):
        cfg.write_text(bad + "\n")
        with pytest.raises(PinpointError, match=needle):
            load_settings("quick", str(cfg)).for_lander("rigid-body")


def test_a_run_with_the_terminal_law_trains_to_it_and_verifies_its_quadratic(tiny_run, root, tmp_path):
    """terminal_law.box_multiple > 0: the expert pairs near the target are left out, the
    report gives the law and the policy's error to it, and the verifier runs the law's
    quadratic (refused in the tiny run, which has no law)."""
    cfg = tmp_path / "law.yaml"
    cfg.write_text((root / "tests" / "tiny.yaml").read_text() + "terminal_law:\n  box_multiple: 4.0\n  batch: 64\n")
    run = tmp_path / "RUN3"
    r = _cli(root, "train", "--data", str(tiny_run / "point-mass" / "data"), "--out", str(run), "--config", str(cfg))
    assert r.returncode == 0, r.stderr[-2000:]
    assert "terminal law inside 4 x the tolerances' box" in r.stderr
    r = _cli(root, "verify", str(run), "--budget-minutes", "0.1")
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads((run / "report.json").read_text())["point-mass"]
    law = rep["policy"]["terminal_law"]
    assert law["box_multiple"] == 4.0 and law["slowest_pole"] < 0 and law["peak_thrust_share"] == pytest.approx(0.8)
    assert np.isfinite(law["largest_error"]) and law["error_samples"] == 10000
    lqr = rep["verification"]["quadratic_lqr"]
    assert lqr["boxes"] > 0 and "terminal law" not in (lqr.get("reason") or "")
    assert "terminal LQR law" in (run / "report.md").read_text()
