"""Files that heal: damaged trajectories are named and solved again, damaged model files
are named, a damaged checkpoint restarts its stage, and one writer at a time per folder."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from controllers.campaign import TrajectoryDataset

ARGS = ["--lander", "point-mass", "--trajectories", "4", "--nodes", "20", "--seed", "3", "--quiet"]


def _cli(root, *args, **kw):
    env = dict(os.environ, PYTHONPATH=str(root))
    return subprocess.run([sys.executable, "-m", "pinpoint", *args], capture_output=True, text=True, env=env, **kw)


def test_truncated_trajectory_is_named_then_solved_again(tmp_path, root):
    clean, damaged = tmp_path / "clean", tmp_path / "damaged"
    for out in (clean, damaged):
        assert _cli(root, "generate", *ARGS, "--out", str(out)).returncode == 0
    victim = damaged / "trajectories" / "00000002.npz"
    data = victim.read_bytes()
    victim.write_bytes(data[: len(data) // 2])  # a disk that filled up, a bad copy
    r = _cli(root, "dataset", "info", str(damaged))
    assert r.returncode == 2 and "00000002.npz" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = _cli(root, "generate", *ARGS, "--out", str(damaged))
    assert r.returncode == 0, r.stderr
    assert "[2]" in r.stderr and (damaged / "damaged" / "00000002.npz").exists()
    a, b = TrajectoryDataset(clean).records(), TrajectoryDataset(damaged).records()
    assert sorted(a) == sorted(b) == [0, 1, 2, 3]
    for i in a:
        for key in ("x0", "states", "controls", "times", "cost"):
            np.testing.assert_array_equal(a[i][key], b[i][key])


def test_a_flipped_byte_fails_the_checksum(tmp_path, root):
    out = tmp_path / "d"
    assert _cli(root, "generate", *ARGS, "--out", str(out)).returncode == 0
    from controllers.campaign import read_trajectory, DamagedTrajectoryError

    path = out / "trajectories" / "00000001.npz"
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["states"] = arrays["states"].copy()
    arrays["states"][5, 2] += 1e-9  # a valid zip whose arrays differ from what was written
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    with pytest.raises(DamagedTrajectoryError, match="checksum"):
        read_trajectory(path)


def test_second_writer_is_refused_and_a_dead_holder_keeps_nothing(tmp_path, root):
    from controllers.files import FolderLock

    run = tmp_path / "RUN"
    with FolderLock(run, "a test holding the run"):
        r = _cli(root, "run", "--lander", "point-mass", "--out", str(run))
        assert r.returncode == 2 and "in use by 'a test holding the run'" in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1
    # A holder killed with SIGKILL: the kernel drops its lock.
    holder = subprocess.Popen([sys.executable, "-c",
                               "import sys, time; from controllers.files import FolderLock\n"
                               f"l = FolderLock({str(run)!r}, 'doomed').__enter__(); print('held', flush=True); "
                               "time.sleep(60)"], stdout=subprocess.PIPE, text=True,
                              env=dict(os.environ, PYTHONPATH=str(root)))
    assert holder.stdout.readline().strip() == "held"
    with pytest.raises(Exception, match="in use by 'doomed'"):
        FolderLock(run, "second").__enter__()
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    with FolderLock(run, "after the crash"):
        pass


def test_two_campaigns_on_one_folder(tmp_path, root):
    out = tmp_path / "d"
    env = dict(os.environ, PYTHONPATH=str(root))
    # Enough trajectories that the first campaign still holds the folder when the second
    # starts (the exact-Hessian expert solves 30 in under a second); it is killed after.
    first = subprocess.Popen([sys.executable, "-m", "pinpoint", "generate", "--lander", "point-mass", "--trajectories",
                              "5000", "--nodes", "30", "--out", str(out), "--quiet"], env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 60
        while time.time() < deadline and not (out / ".pinpoint.lock").exists():
            time.sleep(0.05)
        time.sleep(0.5)
        r = _cli(root, "generate", "--lander", "point-mass", "--trajectories", "30", "--nodes", "30", "--out", str(out),
                 "--quiet")
        assert r.returncode == 2 and "in use by" in r.stderr and "expert campaign" in r.stderr
    finally:
        first.kill()
        first.wait()


def test_damaged_model_file_is_one_line(tmp_path, root):
    d = tmp_path / "RUN" / "point-mass"
    d.mkdir(parents=True)
    (d / "stages.json").write_text("{}")
    (d / "policy.pt").write_bytes(b"PK\x03\x04 truncated")
    (d / "nnlf.pt").write_bytes(b"")
    r = _cli(root, "simulate", str(tmp_path / "RUN"), "--landings", "2")
    last = r.stderr.strip().splitlines()[-1]  # after the stage's progress line
    assert r.returncode == 2 and last.startswith("pinpoint: error:") and "policy.pt is damaged" in last
    assert "Traceback" not in r.stderr


def test_damaged_checkpoint_restarts_the_stage(tmp_path):
    from certification.nnlf_training import ConstrainedSettings, constrained_training
    from tests.test_learning import small_constrained_problem

    spec, X, U, fresh = small_constrained_problem(200)
    s = ConstrainedSettings(max_episodes=2, samples_per_episode=400, batch_size=200, validation_samples=300)

    p1, v1 = fresh()
    clean = constrained_training(v1, p1, spec, X, U, X, U, s, checkpoint=tmp_path / "a.pt", progress=False)
    bad = tmp_path / "b.pt"
    bad.write_bytes((tmp_path / "a.pt").read_bytes()[:300])
    p2, v2 = fresh()
    healed = constrained_training(v2, p2, spec, X, U, X, U, s, checkpoint=bad, progress=False)
    assert healed["checkpoint"].startswith("damaged") and (tmp_path / "b.pt.damaged").exists()
    assert [e["max_vdot_val"] for e in healed["episodes"]] == [e["max_vdot_val"] for e in clean["episodes"]]
    for a, b in zip(p1.state_dict().values(), p2.state_dict().values()):
        assert torch.equal(a, b)
