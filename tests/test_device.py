"""--device: the torch stages on another device than the CPU.

Without a GPU (this project's CI machine), the tests check the errors, the CPU path and,
on torch's "meta" device (shapes and devices, no values), that the per-step pieces
create their tensors where their inputs live. With one, ``test_cuda_matches_the_cpu``
runs each stage's function on both devices and compares."""

import subprocess
import sys

import numpy as np
import pytest
import torch

from certification.lyapunov import closed_loop_jacobian, local_growth_rate
from certification.nnlf_training import NnlfSettings, make_nnlf, normalised_vdot
from controllers.policy import PolicyNetwork
from controllers.training_loop import compute_device, module_device, on_device, to_cpu
from landers import get_spec
from landers.errors import InputError

HAS_CUDA = torch.cuda.is_available()


def _policy(name="point-mass", width=8):
    spec = get_spec(name)
    return PolicyNetwork(name, (width, width), np.zeros(6), np.ones(6), np.zeros(spec.num_controls),
                         np.ones(spec.num_controls))


def test_device_names_and_their_errors():
    assert compute_device(None) == torch.device("cpu") == compute_device("cpu")
    with pytest.raises(InputError, match="setting device must be one of cpu, cuda"):
        compute_device("tpu")
    if not HAS_CUDA:
        with pytest.raises(InputError, match="use --device cpu"):
            compute_device("cuda")


def test_to_cpu_and_on_device_leave_cpu_modules_as_they_are():
    p = _policy()
    params = [id(t) for t in p.parameters()]
    with on_device(torch.device("cpu"), p):
        assert module_device(p).type == "cpu"
    assert [id(t) for t in p.parameters()] == params
    opt = torch.optim.Adam(p.parameters())
    p(torch.zeros(2, 6)).sum().backward()
    opt.step()
    out = to_cpu({"a": [torch.ones(2)], "opt": opt.state_dict()})
    assert out["a"][0].device.type == "cpu" and out["opt"]["state"][0]["exp_avg"].device.type == "cpu"


@pytest.mark.skipif(HAS_CUDA, reason="the machine has a GPU")
@pytest.mark.parametrize("command", [["certify", "RUN"], ["verify", "RUN"], ["simulate", "RUN"],
                                     ["train", "--data", "DATA", "--out", "RUN"],
                                     ["run", "--lander", "point-mass", "--out", "RUN"]])
def test_cuda_without_a_gpu_exits_2_before_reading_anything(tmp_path, command):
    argv = [str(tmp_path / a) if a in ("RUN", "DATA") else a for a in command]
    r = subprocess.run([sys.executable, "-m", "pinpoint", *argv, "--device", "cuda"], capture_output=True, text=True)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().splitlines() == ["pinpoint: error: --device cuda: no CUDA device is visible to torch; "
                                             "use --device cpu"]
    assert not any(tmp_path.iterdir())  # nothing written


@pytest.mark.parametrize("name", ["point-mass", "rigid-body"])
def test_per_step_pieces_follow_their_inputs_device(name):
    """On torch's meta device every tensor carries a device but no value: a constant made
    on the CPU inside these functions would raise a device mismatch here, as on a GPU."""
    spec = get_spec(name)
    meta = torch.device("meta")
    p = _policy(name).to(meta)
    V = make_nnlf(spec, NnlfSettings(layers=(8, 8))).to(meta)
    x = torch.zeros(5, 6, device=meta)
    u = p.clipped(x)
    assert u.device == meta and p.repeated(x)(x).device == meta and p.folded(x)(x).device == meta
    assert p.imitation_loss(x, torch.zeros(5, spec.num_controls, device=meta)).device == meta
    r, vd = normalised_vdot(V, spec, x, u)
    assert r.device == vd.device == meta
    A = closed_loop_jacobian(p, spec)
    assert A.device == meta and A.shape == (6, 6)
    assert local_growth_rate(V, None, None, jacobian=A).device == meta


@pytest.mark.skipif(not HAS_CUDA, reason="no CUDA device (the GPU path is checked where one is lent)")
def test_cuda_matches_the_cpu(tmp_path):
    """Each torch stage on CUDA and on the CPU, from the same weights and batches: the
    results agree to float32 rounding, and what comes back lives on the CPU."""
    from certification.certificates import adversarial_search
    from certification.lyapunov import batched_vdot
    from certification.nnlf_training import (ConstrainedSettings, LocalDecaySettings, constrained_training,
                                             pretrain_on_expert, train_local_decay)
    from controllers.cloning import ImitationSettings, train_policy
    from controllers.refinement import ExpertStarts, RefinementSettings, RolloutObjective, refine_policy

    spec = get_spec("point-mass")
    rng = np.random.default_rng(0)
    X = spec.sample_initial_states(rng, 400)
    U = np.tile(spec.hover_thrust, (400, 1)) + rng.normal(size=(400, 3))
    t = np.linspace(0, 4, 5)
    recs = [{"times": t, "states": X[i:i + 5], "controls": U[i:i + 5], "success": True} for i in range(0, 400, 5)]
    out = {}
    for dev in ("cpu", "cuda"):
        bc = train_policy("point-mass", X, U, X[:50], U[:50], ImitationSettings(hidden=(16, 16), max_epochs=3,
                                                                             batch_size=100), progress=False,
                          device=dev)
        rs = RefinementSettings(steps=4, batch_size=16, validation_rollouts=16, validation_every=2, time_step=0.2)
        starts = ExpertStarts(spec, recs)
        ref = refine_policy(bc.policy, starts, None, X, U, rs, progress=False, device=dev)
        V = make_nnlf(spec, NnlfSettings(layers=(16, 16)))
        log1 = pretrain_on_expert(V, spec, X, U, NnlfSettings(layers=(16, 16), expert_steps=3, batch_size=200),
                                  progress=False, device=dev)
        cs = ConstrainedSettings(max_episodes=2, samples_per_episode=200, batch_size=100, validation_samples=200,
                                 rollout_weight=0.5, rollout_batch_size=8)
        con = constrained_training(V, ref.policy, spec, X, U, X[:50], U[:50], cs, checkpoint=tmp_path / f"{dev}.pt",
                                   progress=False, rollout=RolloutObjective(spec, starts, rs, dev), device=dev)
        ld = train_local_decay(V, ref.policy, spec, LocalDecaySettings(steps=2, batch_size=100, rollouts=8,
                                                                       rollout_horizon=2.0, validation_every=1),
                               progress=False, device=dev)
        for m in (ref.policy, V):
            assert module_device(m).type == "cpu"
        torch.load(tmp_path / f"{dev}.pt", map_location="cpu", weights_only=True)
        xs = spec.sample_xmc(np.random.default_rng(1), 500)
        out[dev] = {"bc": bc.validation_loss, "ref": [e["loss"] for e in ref.log], "nnlf": [e["loss"] for e in log1],
                    "con": [e["fraction_val"] for e in con["episodes"]], "ld": ld["growth_rate"],
                    "vdot": batched_vdot(V, spec, xs, policy=ref.policy, device=dev),
                    "adv": adversarial_search(V, ref.policy, spec, xs, xs.min(0), xs.max(0), steps=3,
                                              device=dev)["worst_vdot"]}
    for k in out["cpu"]:
        np.testing.assert_allclose(out["cuda"][k], out["cpu"][k], rtol=1e-3, atol=1e-4, err_msg=k)
