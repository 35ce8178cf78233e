import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from controllers.campaign import CampaignSettings, TrajectoryDataset, run_campaign
from controllers.expert import ExpertSettings

ARGS = ["--lander", "point-mass", "--trajectories", "6", "--nodes", "30", "--seed", "5"]


def _cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "pinpoint", *args], capture_output=True, text=True, **kw)


def test_sigkill_then_resume_equals_uninterrupted(tmp_path, root):
    env = dict(os.environ, PYTHONPATH=str(root))
    killed = tmp_path / "killed"
    proc = subprocess.Popen(
        [sys.executable, "-m", "pinpoint", "generate", *ARGS, "--out", str(killed), "--quiet"],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 120
    while time.time() < deadline:
        if len(list((killed / "trajectories").glob("0*.npz"))) >= 2 if (killed / "trajectories").exists() else False:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    partial = len(list((killed / "trajectories").glob("0*.npz")))
    assert 2 <= partial < 6
    r = _cli("generate", *ARGS, "--out", str(killed), "--quiet", "--workers", "2", env=env)
    assert r.returncode == 0, r.stderr
    clean = tmp_path / "clean"
    r = _cli("generate", *ARGS, "--out", str(clean), "--quiet", env=env)
    assert r.returncode == 0, r.stderr
    a, b = TrajectoryDataset(killed).records(), TrajectoryDataset(clean).records()
    assert sorted(a) == sorted(b) == list(range(6))
    for i in a:
        assert a[i]["success"]
        for key in ("x0", "states", "controls", "times", "cost"):
            np.testing.assert_array_equal(a[i][key], b[i][key])
    info = json.loads(_cli("dataset", "info", str(killed), "--json", env=env).stdout)
    assert info["trajectory_ids"] == list(range(6)) and info["failures"] == []
    assert sum(s["trajectories"] for s in info["splits"].values()) == 6


def test_split_is_by_trajectory_and_proportional(tmp_path):
    settings = CampaignSettings(trajectories=9, seed=1, expert=ExpertSettings(nodes=20))
    run_campaign(tmp_path / "d", settings, progress=False)
    ds = TrajectoryDataset(tmp_path / "d")
    sizes = {k: len(v) for k, v in ds.splits.items()}
    assert sizes == {"train": 4, "validation": 1, "test": 4}
    ids = [set(v) for v in ds.splits.values()]
    assert not (ids[0] & ids[1]) and not (ids[0] & ids[2]) and not (ids[1] & ids[2])
    X, U, tid = ds.pairs("train")
    assert set(tid) <= set(ds.splits["train"]) and X.shape == (4 * 20, 6) and U.shape == (80, 3)


def test_terminal_campaign_scales_positions_and_has_no_test_split(tmp_path):
    from controllers.campaign import initial_state
    from landers import get_spec

    base = CampaignSettings(lander="rigid-body", trajectories=5, seed=3, expert=ExpertSettings(nodes=20))
    term = CampaignSettings(lander="rigid-body", trajectories=5, seed=3, split=(4, 1, 0),
                            expert=ExpertSettings(nodes=20), position_scale=0.1)
    spec = get_spec("rigid-body")
    for i in range(5):
        a, b = initial_state(base, i), initial_state(term, i)
        np.testing.assert_allclose(b[:2], 0.1 * a[:2])
        np.testing.assert_array_equal(b[2:], a[2:])
        assert np.all(b >= spec.box_lower) and np.all(b <= spec.box_upper)
    assert "position_scale" not in base.identity() and term.identity()["position_scale"] == 0.1
    with pytest.raises(ValueError, match="position_scale"):
        CampaignSettings(position_scale=0.0).validate()
    run_campaign(tmp_path / "t", term, progress=False)
    ds = TrajectoryDataset(tmp_path / "t")
    assert {k: len(v) for k, v in ds.splits.items()} == {"train": 4, "validation": 1, "test": 0}
    assert ds.pairs("test")[0].shape == (0, 6)
    X, _, _ = ds.pairs("train")
    assert np.all(np.abs(X[::20, :2]) <= 0.1 * spec.box_upper[:2] + 1e-9)  # every x0 inside the scaled box


def test_cli_rejects_other_settings_and_keeps_data(tmp_path, root):
    env = dict(os.environ, PYTHONPATH=str(root))
    out = tmp_path / "d"
    assert _cli("generate", "--lander", "point-mass", "--trajectories", "2", "--nodes", "20", "--out", str(out), "--quiet", env=env).returncode == 0
    before = sorted(p.read_bytes() for p in (out / "trajectories").glob("*.npz"))
    r = _cli("generate", "--lander", "point-mass", "--trajectories", "2", "--nodes", "25", "--out", str(out), "--quiet", env=env)
    assert r.returncode == 2 and "other settings" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    after = sorted(p.read_bytes() for p in (out / "trajectories").glob("*.npz"))
    assert before == after
    for bad in (["--lander", "moon"], ["--lander", "point-mass", "--x0", "1,2"], ["--lander", "point-mass", "--x0", "1,2,nan,0,0,0"]):
        args = ["expert", *bad] if "--x0" in bad else ["expert", *bad, "--x0", "1,2,3,0,0,0"]
        r = _cli(*args, env=env)
        assert r.returncode == 2 and r.stderr.startswith("pinpoint: error:"), r.stderr
    r = _cli("dataset", "info", str(tmp_path / "missing"), env=env)
    assert r.returncode == 2 and "no dataset" in r.stderr


def test_expert_json(root):
    env = dict(os.environ, PYTHONPATH=str(root))
    x0 = [1.0, 2.0, 10.0, 0.5, 0.2, -0.3]
    r = _cli("expert", "--lander", "point-mass", "--x0", ",".join(map(str, x0)), "--nodes", "40", "--json", env=env)
    assert r.returncode == 0, r.stderr
    data = json.loads(r.stdout)
    assert data["success"] and data["reason"] == "ok" and data["lander"] == "point-mass"
    t, X, U = np.array(data["times"]), np.array(data["states"]), np.array(data["controls"])
    assert X.shape == (40, 6) and U.shape == (40, 3) and t.shape == (40,)
    np.testing.assert_allclose(X[0], x0, atol=1e-9)  # starts where asked ...
    assert np.abs(X[-1]).max() < 1e-6  # ... and lands at the target
    assert np.all(np.diff(t) > 0) and t[0] == 0 and data["t_final"] == pytest.approx(t[-1])
    assert np.all(U >= [-20 - 1e-6, -20 - 1e-6, -1e-6]) and np.all(U <= 20 + 1e-6)
    cost = np.trapezoid(np.sqrt((U ** 2).sum(1) + 0.1), t)  # the smoothed fuel integral it minimised
    assert data["cost"] == pytest.approx(cost, rel=1e-9)
    assert data["iterations"] > 0 and data["max_defect"] < 1e-5 and data["solve_seconds"] > 0


def test_more_trajectories_extend_a_folder_and_keep_solved_files(tmp_path):
    small = CampaignSettings(trajectories=3, seed=2, expert=ExpertSettings(nodes=20))
    run_campaign(tmp_path / "d", small, progress=False)
    files = {p.name: p.read_bytes() for p in (tmp_path / "d" / "trajectories").glob("*.npz")}
    grown = CampaignSettings(trajectories=5, seed=2, expert=ExpertSettings(nodes=20))
    info = run_campaign(tmp_path / "d", grown, progress=False)
    assert info["trajectory_ids"] == list(range(5)) and info["requested"] == 5
    for name, data in files.items():  # solved files are kept, not solved again
        assert (tmp_path / "d" / "trajectories" / name).read_bytes() == data
    ds = TrajectoryDataset(tmp_path / "d")
    assert sorted(i for ids in ds.splits.values() for i in ids) == list(range(5))
    assert ds.manifest["extended_from"] == [3]
    with pytest.raises(ValueError, match="other settings"):  # shrinking is not extending
        run_campaign(tmp_path / "d", small, progress=False)


def _children(pid: int) -> set:
    kids = set()
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            kids |= {int(k) for k in (task / "children").read_text().split()}
        except OSError:
            pass
    return kids


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/status").read_text().split("State:")[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="uses /proc and prctl")
def test_sigterm_leaves_no_orphaned_solver_workers(tmp_path, root):
    env = dict(os.environ, PYTHONPATH=str(root))
    out = tmp_path / "d"
    proc = subprocess.Popen(
        [sys.executable, "-m", "pinpoint", "generate", "--lander", "point-mass", "--trajectories", "12",
         "--nodes", "30", "--workers", "2", "--out", str(out), "--quiet"],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 120
    while time.time() < deadline and not list((out / "trajectories").glob("0*.npz") if (out / "trajectories").exists() else []):
        time.sleep(0.05)
    workers = _children(proc.pid)
    assert len(workers) >= 2, "the pool's workers were not found"
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=30)
    deadline = time.time() + 20
    while time.time() < deadline and any(_alive(w) for w in workers):
        time.sleep(0.1)
    assert not any(_alive(w) for w in workers), "a solver worker outlived the campaign"
    r = _cli("generate", "--lander", "point-mass", "--trajectories", "12", "--nodes", "30", "--out", str(out), "--quiet",
             env=env)  # the interrupted campaign resumes to completion
    assert r.returncode == 0 and len(list((out / "trajectories").glob("0*.npz"))) == 12


def test_pair_store_is_built_on_completion_equals_the_files_and_heals(tmp_path):
    from controllers import pair_store
    from controllers.campaign import read_trajectory, write_trajectory
    from controllers.expert import ExpertSolution

    d = tmp_path / "d"
    run_campaign(d, CampaignSettings(trajectories=6, seed=2, expert=ExpertSettings(nodes=20)), progress=False)
    assert (d / "pairs" / "index.json").exists()  # written when the campaign completed
    ds = TrajectoryDataset(d)
    for split in ds.splits:
        got, files = ds.pairs(split), ds.pairs_from_files(split)
        assert ds.store_status[split] == "fresh"
        for a, b in zip(got, files):
            np.testing.assert_array_equal(a, b)
    split = next(k for k, v in ds.splits.items() if v)
    # A damaged store array is noticed by its checksum and rebuilt from the files.
    path = d / "pairs" / f"{split}.states.npy"
    raw = bytearray(path.read_bytes())
    raw[-3] ^= 0xFF
    path.write_bytes(bytes(raw))
    ds = TrajectoryDataset(d)
    X, _, _ = ds.pairs(split)
    assert ds.store_status[split] == "rebuilt (damaged)"
    np.testing.assert_array_equal(X, ds.pairs_from_files(split)[0])
    # A trajectory file written again (another solution) makes the store stale.
    tid = ds.splits[split][0]
    rec = read_trajectory(d / "trajectories" / f"{tid:08d}.npz")
    fields = {k: rec[k] for k in ExpertSolution.__dataclass_fields__ if k in rec}
    fields.update(lander="point-mass", states=rec["states"] + 1.0)
    write_trajectory(d, tid, ExpertSolution(**fields))
    ds = TrajectoryDataset(d)
    X, _, ids = ds.pairs(split)
    assert ds.store_status[split] == "rebuilt (stale)"
    np.testing.assert_array_equal(X[ids == tid], rec["states"] + 1.0)
    assert pair_store.store_status(d, ds.manifest, split) == "fresh"
