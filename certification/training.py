"""NNLF pretraining (paper eq. 15 and 17) and the stability-constrained maximin (eq. 19-22).

Penalty on V_dot. The paper minimises max V_dot over the batch. Raw V_dot spans
orders of magnitude over X_MC (it scales with |f| and |grad V|), and a max alone sends a
gradient through one sample per step, so we penalise the *normalised* derivative

    r(x) = V_dot / (|S f| sqrt(V) + 1e-6),     penalty = mean(relu(r + margin)),

with S the network's fixed input scaling. r has the sign of V_dot, is O(1) everywhere
(|grad V| ~ 2 |J| sqrt(V)), and the penalty is zero exactly when r <= -margin on the
batch. Measured on a 40-trajectory point-mass training set: 97.8 % of expert test
pairs certified after 1,200 steps versus 94.3 % for a raw-V_dot hinge after 300.
The constrained problem uses L = MSE_normalised(pi, pi*) + lambda * penalty with the
outer update lambda <- max(0, lambda + max r on a validation X_MC); the paper uses
max V_dot there, which has the same sign but scales lambda by |V_dot| (tens here).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from certification.lyapunov import NeuralLyapunov, closed_loop_jacobian, default_input_scale
from controllers.policy import PolicyNetwork, _atomic_torch_save
from landers.spec import LanderSpec


@dataclasses.dataclass
class NnlfSettings:
    """Architecture and the two pretraining steps of the neural Lyapunov function."""

    layers: tuple = (100, 200, 300)
    """Widths of v(x) (the paper: 100, 200, 300)."""
    eps: float = 1e-3
    """eps in W = [G1^T G1 + eps I; G2]."""
    learning_rate: float = 1e-3
    margin: float = 0.4
    """Margin on the normalised derivative r (penalty relu(r + margin)). Measured on the
    point mass (40 train trajectories x 8 symmetry images, 800 steps): expert test pairs
    certified 99.03 % at 0.05, 99.80 % at 0.2, 100 % at 0.4, 99.93 % at 0.8; without the
    images 94.75 % at 0.05 and 99.25 % at 0.4. Once the penalty reaches zero the training
    stops moving, so a margin is what buys generalisation to unseen trajectories."""
    expert_steps: int = 600
    """Step 1: Adam steps on the expert training pairs (eq. 15)."""
    policy_steps: int = 400
    """Step 2: Adam steps on fresh X_MC batches under pi (eq. 17)."""
    batch_size: int = 10000
    seed: int = 0


@dataclasses.dataclass
class ConstrainedSettings:
    """The maximin co-training of pi and V (paper eq. 19-22; authors' numbers as defaults)."""

    max_episodes: int = 200
    samples_per_episode: int = 100000
    """Fresh X_MC states per episode (authors: 100k)."""
    batch_size: int = 10000
    """X_MC batch (authors: 10k); an expert batch of the same size goes with it."""
    learning_rate: float = 1e-3
    validation_samples: int = 100000
    """Fixed validation X_MC for the lambda update and the stopping rule."""
    stop_after: int = 5
    """Stop after this many consecutive episodes with max V_dot_val < 0 and MSE_val < mse_threshold."""
    mse_threshold: float = 0.5
    """Imitation MSE on the validation split [N^2] (authors: 0.5)."""
    lambda_initial: float = 0.0
    margin: float = 0.2
    """Margin on the normalised derivative r. Measured on the point mass (quick preset
    data with symmetry images, batch 4000, 20k X_MC per episode), share of an independent
    1e5 X_MC sample with V_dot <= 0: 99.936 % after 150 episodes at 0.05, 99.984 % after
    300 at 0.05, 99.990 % after 150 at 0.2 (policy test MSE 4.04, 4.03, 4.12 N^2)."""
    policy_learning_rate: float = 1e-4
    """Adam step for the policy's weights (the NNLF uses learning_rate)."""
    hover_stability_margin: float = 0.3
    """When > 0, adds relu(max Re eig(A) + margin) [1/s] to the loss, A the closed loop's
    Jacobian at hover (beyond the paper; 0 gives the paper's loss). A clone can be locally
    unstable at the target and still reach the landing tolerances: the quick rigid-body
    clone had a mode at +0.15 1/s, +0.059 after 200 constrained episodes. With 0.3 the
    mode went to -0.42, the closed-loop certificate on 60 landings from 50 % to 94.6 %,
    X_MC from 99.936 % to 99.958 %, and the test MSE from 8.30 to 8.38 N^2. The
    point-mass clone's slowest mode (-2.0) leaves the term at zero."""
    rollout_weight: float = 0.0
    """Weight of the closed-loop rollout loss (controllers.closed_loop) in the policy's
    loss (beyond the paper; 0 gives the paper's loss). The Lyapunov penalty alone pulls
    a refined policy back: on the quick rigid body the median fuel gap went from 2.8 %
    after the refinement to 21.5 % after 200 episodes without the term (an experiment
    script); the pipeline with the term gave 1.9 % at weight 1 and 2.2 % at 0.5, X_MC
    99.895 % at 1 and 99.928 % at 0.5 (README)."""
    rollout_batch_size: int = 128
    """Rollouts per step when rollout_weight > 0."""
    seed: int = 0
    max_minutes: float = 600.0
    """Wall-clock cap [min]; the run stops after the episode that crosses it."""


def normalised_vdot(V, spec, x, u):
    """(r, V_dot): the scale-free derivative used by the penalties, and V_dot itself."""
    from landers.torch_twin import torch_dynamics

    f = torch_dynamics(spec, x, u)
    v, vd = V.value_and_derivative(x, f)
    scale = (f * V.input_scale.to(x.dtype)).norm(dim=-1) * v.clamp_min(1e-12).sqrt() + 1e-6
    return vd / scale, vd


def penalty(r: torch.Tensor, margin: float) -> torch.Tensor:
    return torch.relu(r + margin).mean()


def make_nnlf(spec: LanderSpec, s: NnlfSettings) -> NeuralLyapunov:
    return NeuralLyapunov(spec.num_states, s.layers, s.eps, default_input_scale(spec), seed=s.seed)


def pretrain_on_expert(V: NeuralLyapunov, spec: LanderSpec, X: np.ndarray, U: np.ndarray,
                       s: NnlfSettings, progress: bool = True) -> list:
    """Step 1 (eq. 15): min_phi max over the expert pairs of V_dot(x, u*)."""
    torch.manual_seed(s.seed)
    gen = torch.Generator().manual_seed(s.seed + 1)
    Xt, Ut = torch.as_tensor(X, dtype=torch.float32), torch.as_tensor(U, dtype=torch.float32)

    def draw():
        idx = torch.randint(len(Xt), (min(s.batch_size, len(Xt)),), generator=gen)
        return Xt[idx], Ut[idx]

    return _penalty_steps(V, spec, s, s.expert_steps, "NNLF step 1 (expert)", draw, progress)


def pretrain_on_policy(V: NeuralLyapunov, policy: PolicyNetwork, spec: LanderSpec, s: NnlfSettings,
                       progress: bool = True) -> list:
    """Step 2 (eq. 17): min_phi max over X_MC of V_dot(x, clip(pi(x))), pi fixed."""
    torch.manual_seed(s.seed)
    rng = np.random.default_rng([s.seed, 17])

    def draw():
        x = torch.as_tensor(spec.sample_xmc(rng, s.batch_size), dtype=torch.float32)
        with torch.no_grad():
            return x, policy.clipped(x)

    for p in policy.parameters():
        p.requires_grad_(False)
    try:
        return _penalty_steps(V, spec, s, s.policy_steps, "NNLF step 2 (X_MC, policy)", draw, progress)
    finally:
        for p in policy.parameters():
            p.requires_grad_(True)


def _penalty_steps(V, spec, s: NnlfSettings, steps: int, desc: str, draw, progress: bool) -> list:
    """Adam on V alone: ``steps`` minimisations of the V_dot penalty on batches from draw()."""
    opt = torch.optim.Adam(V.parameters(), lr=s.learning_rate)
    log = []
    bar = _bar(progress, steps, desc)
    for step in range(steps):
        x, u = draw()
        r, vd = normalised_vdot(V, spec, x, u)
        loss = penalty(r, s.margin)
        opt.zero_grad()
        loss.backward()
        opt.step()
        worst = float(vd.detach().max())
        log.append({"step": step, "loss": float(loss.detach()), "max_vdot": worst})
        _tick(bar, max_vdot=f"{worst:.2e}")
    _close(bar)
    return log


def constrained_training(V: NeuralLyapunov, policy: PolicyNetwork, spec: LanderSpec,
                         X: np.ndarray, U: np.ndarray, Xv: np.ndarray, Uv: np.ndarray,
                         s: ConstrainedSettings, checkpoint: Optional[Path] = None,
                         progress: bool = True, rollout=None) -> dict:
    """Maximin co-training; resumable from ``checkpoint`` (written after every episode).

    ``rollout``: a controllers.closed_loop.RolloutObjective, required when
    ``s.rollout_weight > 0``; its loss joins the policy's imitation term.

    Returns {"episodes": [...log...], "converged": bool, "lambda": float}.
    """
    if s.rollout_weight > 0 and rollout is None:
        raise ValueError("constrained.rollout_weight > 0 needs the rollout objective (expert starts); "
                         "pass rollout= or set rollout_weight to 0")
    torch.manual_seed(s.seed)
    opt = torch.optim.Adam([
        {"params": list(policy.parameters()), "lr": s.policy_learning_rate},
        {"params": list(V.parameters()), "lr": s.learning_rate},
    ])
    state = {"episode": 0, "lam": s.lambda_initial, "good": 0, "log": [], "converged": False}
    if checkpoint is not None and Path(checkpoint).exists():
        ck = torch.load(checkpoint, map_location="cpu", weights_only=True)
        policy.load_state_dict(ck["policy"])
        V.load_state_dict(ck["nnlf"])
        opt.load_state_dict(ck["optimizer"])
        state = json.loads(ck["state"])
    Xt, Ut = torch.as_tensor(X, dtype=torch.float32), torch.as_tensor(U, dtype=torch.float32)
    Xvt, Uvt = torch.as_tensor(Xv, dtype=torch.float32), torch.as_tensor(Uv, dtype=torch.float32)
    xval = torch.as_tensor(spec.sample_xmc(np.random.default_rng([s.seed, 99]), s.validation_samples), dtype=torch.float32)
    start = time.perf_counter()
    bar = _bar(progress, s.max_episodes, "constrained training", initial=state["episode"])
    while state["episode"] < s.max_episodes and not state["converged"]:
        ep = state["episode"]
        rng = np.random.default_rng([s.seed, 1000 + ep])
        gen = torch.Generator().manual_seed(s.seed * 100003 + ep)
        xmc = torch.as_tensor(spec.sample_xmc(rng, s.samples_per_episode), dtype=torch.float32)
        lam = state["lam"]
        for i in range(0, len(xmc), s.batch_size):
            x = xmc[i:i + s.batch_size]
            idx = torch.randint(len(Xt), (min(s.batch_size, len(Xt)),), generator=gen)
            mse = policy.imitation_loss(Xt[idx], Ut[idx])
            r, _ = normalised_vdot(V, spec, x, policy.clipped(x))
            loss = mse + lam * penalty(r, s.margin)
            if s.rollout_weight > 0:
                roll, terminal, excess = rollout.sampled_loss(policy, s.rollout_batch_size, gen)
                loss = loss + s.rollout_weight * roll
            if s.hover_stability_margin > 0:
                A = closed_loop_jacobian(policy, spec, create_graph=True)
                loss = loss + torch.relu(torch.linalg.eigvals(A).real.max() + s.hover_stability_margin).to(loss.dtype)
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            r_val, vd_val = normalised_vdot(V, spec, xval, policy.clipped(xval))
            max_vd = float(vd_val.max())
            max_r = float(r_val.max())
            frac = float((vd_val <= 0).double().mean())
            mse_val = float(torch.mean((policy(Xvt) - Uvt) ** 2)) if len(Xvt) else float("nan")
        state["lam"] = max(0.0, lam + max_r)
        good = max_vd < 0 and (mse_val < s.mse_threshold or math.isnan(mse_val))
        state["good"] = state["good"] + 1 if good else 0
        state["converged"] = state["good"] >= s.stop_after
        entry = {"episode": ep, "lambda": lam, "max_vdot_val": max_vd, "max_r_val": max_r, "fraction_val": frac,
                 "mse_val": mse_val, "seconds": time.perf_counter() - start}
        if s.rollout_weight > 0:  # the episode's last training batch
            entry["rollout_terminal"], entry["rollout_fuel_excess"] = float(terminal.detach()), float(excess.detach())
        state["log"].append(entry)
        state["episode"] = ep + 1
        if checkpoint is not None:
            _atomic_torch_save({"policy": policy.state_dict(), "nnlf": V.state_dict(),
                                "optimizer": opt.state_dict(), "state": json.dumps(state)}, Path(checkpoint))
        _tick(bar, lam=f"{lam:.3g}", max_vdot=f"{max_vd:.2e}", sat=f"{frac:.5f}", mse=f"{mse_val:.3f}")
        if (time.perf_counter() - start) > 60 * s.max_minutes:
            break
    _close(bar)
    return {"episodes": state["log"], "converged": state["converged"], "lambda": state["lam"]}


def _bar(progress, total, desc, initial=0):
    if not progress:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, initial=initial)


def _tick(bar, **post):
    if bar is not None:
        bar.update(1)
        bar.set_postfix(refresh=False, **post)


def _close(bar):
    if bar is not None:
        bar.close()
