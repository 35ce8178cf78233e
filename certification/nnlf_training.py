"""NNLF pretraining (paper eq. 15 and 17) and the stability-constrained maximin (eq. 19-22).

Penalty on V_dot. The paper minimises max V_dot over the batch. Raw V_dot spans
orders of magnitude over X_MC (it scales with |f| and |grad V|), and a max alone sends a
gradient through one sample per step, so we penalise the *normalised* derivative

    r(x) = V_dot / (|S f| sqrt(V) + 1e-6),     penalty = mean(relu(r + margin)),

with S the network's fixed input scaling. r has the sign of V_dot, is O(1) everywhere
(|grad V| ~ 2 |J| sqrt(V)), and the penalty is zero exactly when r <= -margin on the
batch (the README compares it with a raw-V_dot hinge). The constrained problem uses L = MSE_normalised(pi, pi*) + lambda * penalty with the
outer update lambda <- max(0, lambda + max r on a validation X_MC); the paper uses
max V_dot there, which has the same sign but scales lambda by |V_dot| (tens here).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from certification.lyapunov import (EVALUATION_CHUNK, NeuralLyapunov, closed_loop_jacobian, default_input_scale,
                                    local_growth_rate)
from controllers.files import atomic_torch_save, safe_torch_load
from controllers.policy import PolicyNetwork
from controllers.training_loop import (BestWeights, Deadline, compute_device, on_device, progress_bar,
                                       to_cpu, torch_threads)
from landers.errors import InputError, raise_first_bad
from landers.spec import LanderSpec
from landers.torch_twin import torch_dynamics


@dataclasses.dataclass
class NnlfSettings:
    """Architecture and the two pretraining steps of the neural Lyapunov function."""

    layers: tuple = (100, 200, 300)
    """Widths of v(x) (the paper: 100, 200, 300)."""
    eps: float = 1e-3
    """eps in W = [G1^T G1 + eps I; G2]."""
    learning_rate: float = 1e-3
    margin: float = 0.4
    """Margin on the normalised derivative r (penalty relu(r + margin)) [-]. Once the
    penalty reaches zero the training stops moving, so a margin is what buys
    generalisation to unseen trajectories (docs/training.md, "The NNLF's margins")."""
    expert_steps: int = 600
    """Step 1: Adam steps on the expert training pairs (eq. 15)."""
    policy_steps: int = 400
    """Step 2: Adam steps on fresh X_MC batches under pi (eq. 17)."""
    batch_size: int = 10000
    """States per Adam step [-]."""
    input_scale: str = "box"
    """What each state is divided by before v(x): "box", the initial-condition box's
    half-widths (the default); "domain", the half-widths of the lander's verification
    domain D, which also holds the fast states of a landing's first seconds;
    "domain_velocities", D's half-widths for the translational velocities and the box's
    for the rest. Under "box" a landing's fast states can saturate the first tanh layer;
    "domain" also coarsens the tilt (docs/training.md)."""
    seed: int = 0

    def validate(self) -> None:
        """Raises InputError naming the first bad field."""
        widths = [int(w) for w in self.layers]
        raise_first_bad("nnlf", self, [
            ("layers", len(widths) >= 1 and all(b >= a for a, b in zip([6, *widths], widths)),
             "must be widths that do not shrink from the 6 states (e.g. [100, 200, 300])"),
            ("eps", self.eps > 0, "must be > 0"),
            ("learning_rate", self.learning_rate > 0, "must be > 0"),
            ("margin", self.margin >= 0, "must be >= 0"),
            ("expert_steps", self.expert_steps >= 0, "must be >= 0"),
            ("policy_steps", self.policy_steps >= 0, "must be >= 0"),
            ("batch_size", self.batch_size >= 1, "must be >= 1"),
            ("input_scale", self.input_scale in INPUT_SCALES, f"must be one of {', '.join(INPUT_SCALES)}"),
        ])


INPUT_SCALES = ("box", "domain", "domain_velocities")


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
    validation_pairs: int = 0
    """Validation pairs for MSE_val, a fixed draw (seeded by ``seed``) of the validation
    split, scored after every episode [-]; 0: the whole split (the paper's). A policy pass
    over 10^5 pairs costs more than the V_dot validation over as many X_MC states."""
    stop_after: int = 5
    """Stop after this many consecutive episodes with max V_dot_val < 0 and MSE_val < mse_threshold."""
    mse_threshold: float = 0.5
    """Imitation MSE on the validation split [N^2] (authors: 0.5)."""
    lambda_initial: float = 0.0
    margin: float = 0.2
    """Margin on the normalised derivative r [-] (docs/training.md, "The NNLF's margins")."""
    policy_learning_rate: float = 1e-4
    """Adam step for the policy's weights (the NNLF uses learning_rate)."""
    hover_stability_margin: float = 0.3
    """When > 0, adds relu(max Re eig(A) + margin) [1/s] to the loss, A the closed loop's
    Jacobian at hover (beyond the paper; 0 gives the paper's loss). A clone can be locally
    unstable at the target and still reach the landing tolerances; the README gives the
    effect on the rigid body."""
    rollout_weight: float = 0.0
    """Weight of the closed-loop rollout loss (controllers.refinement) in the policy's
    loss (beyond the paper; 0 gives the paper's loss). The Lyapunov penalty alone pulls
    a refined policy back towards the clone (docs/training.md, "Refinement")."""
    rollout_batch_size: int = 128
    """Rollouts per step when rollout_weight > 0."""
    seed: int = 0
    max_minutes: float = 600.0
    """Wall-clock cap [min]; the run stops after the episode that crosses it."""

    def validate(self) -> None:
        """Raises InputError naming the first bad field."""
        raise_first_bad("constrained", self, [
            ("max_episodes", self.max_episodes >= 0, "must be >= 0"),
            ("batch_size", self.batch_size >= 1, "must be >= 1"),
            ("samples_per_episode", self.samples_per_episode >= self.batch_size, "must be >= constrained.batch_size"),
            ("learning_rate", self.learning_rate > 0, "must be > 0"),
            ("policy_learning_rate", self.policy_learning_rate >= 0, "must be >= 0"),
            ("validation_samples", self.validation_samples >= 1, "must be >= 1"),
            ("validation_pairs", int(self.validation_pairs) == self.validation_pairs and self.validation_pairs >= 0,
             "must be an integer >= 0 (0: the whole validation split)"),
            ("stop_after", self.stop_after >= 1, "must be >= 1"),
            ("mse_threshold", self.mse_threshold > 0, "must be > 0 N^2"),
            ("lambda_initial", self.lambda_initial >= 0, "must be >= 0"),
            ("margin", self.margin >= 0, "must be >= 0"),
            ("hover_stability_margin", self.hover_stability_margin >= 0, "must be >= 0 (0: off)"),
            ("rollout_weight", self.rollout_weight >= 0, "must be >= 0 (0: the paper's loss)"),
            ("rollout_batch_size", self.rollout_batch_size >= 1, "must be >= 1"),
            ("max_minutes", self.max_minutes > 0, "must be > 0"),
        ])


def normalised_vdot(V, spec, x, u):
    """(r, V_dot): the scale-free derivative used by the penalties, and V_dot itself."""
    f = torch_dynamics(spec, x, u)
    v, vd = V.value_and_derivative(x, f)
    scale = (f * V.input_scale.to(x.dtype)).norm(dim=-1) * v.clamp_min(1e-12).sqrt() + 1e-6
    return vd / scale, vd


def evaluated_vdot(V, spec, policy, x: torch.Tensor, chunk: int = EVALUATION_CHUNK):
    """(r, V_dot) of normalised_vdot under u = clip(pi(x)), without gradients, in chunks."""
    with torch.no_grad():
        parts = [normalised_vdot(V, spec, x[i:i + chunk], policy.clipped(x[i:i + chunk]))
                 for i in range(0, len(x), chunk)]
    if not parts:
        return x.new_zeros(0), x.new_zeros(0)
    return torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])


def penalty(r: torch.Tensor, margin: float) -> torch.Tensor:
    return torch.relu(r + margin).mean()


def growth_rate_penalty(V: NeuralLyapunov, A: torch.Tensor, target_fraction: float) -> torch.Tensor:
    """log(1 + relu((gamma - target) / |gamma_best|)) for the closed loop's Jacobian A (detached):
    zero once V decays near the target at least ``target_fraction`` as fast as the best
    quadratic form could (gamma_best = 2 max Re eig(A); an unstable A counts as -0.1)."""
    A = A.detach().double()
    best = min(2.0 * float(torch.linalg.eigvals(A).real.max()), -0.1)
    gamma = local_growth_rate(V, None, None, jacobian=A)
    # log1p: a growth rate hundreds of times the target must not swamp the V_dot penalty
    # in the first steps (it tore the rigid body's NNLF apart on X_MC).
    return torch.log1p(torch.relu((gamma - target_fraction * best) / abs(best))).float()


@dataclasses.dataclass
class LocalDecaySettings:
    """The NNLF's last stage, with the final policy frozen (beyond the paper; YAML section
    ``local_decay``): V alone is trained until it decays near the target too, where every
    landing ends and where X_MC has almost no states.

    Loss: the V_dot penalty on batches mixing X_MC, X_MC scaled towards the target,
    states of the final closed loop (torch RK4 rollouts from the initial-condition box,
    seeded apart from the Monte Carlo) and those of its states where the penalty is still
    active (``hard_share``), plus growth_rate_weight * log(1 + relu((gamma -
    target) / |gamma_best|)), gamma the NNLF's local growth rate at hover (Lyapunov's indirect
    method: gamma < 0 proves V_dot < 0 on a neighbourhood of the target). Every term moves
    the NNLF only. The weights kept are those with the fewest violations on fresh
    validation states, among those with gamma < 0 when any has it."""

    steps: int = 0
    """Adam steps (0: none; the constrained stage's NNLF is the final one, the paper's pipeline)."""
    learning_rate: float = 3e-4
    batch_size: int = 4000
    margin: float = 0.2
    """Margin on the normalised derivative r [-]."""
    growth_rate_weight: float = 1.0
    growth_rate_target: float = 0.5
    """target = growth_rate_target * gamma_best, gamma_best = 2 max Re eig(A) < 0 the
    fastest local decay any quadratic form can show [-]."""
    near_target_share: float = 0.3
    """Share of each batch: X_MC states scaled by 10^-U(0, near_target_decades) [-]."""
    near_target_decades: float = 3.0
    domain_share: float = 0.0
    """Share of each batch: states uniform in the verifier's domain D, scaled by
    10^-U(1, 1 + near_target_decades), i.e. from a tenth of D inwards [-]. X_MC's scaled
    states keep X_MC's proportions (large positions, small velocities); these reach the
    velocity-heavy states near the target where V_dot > 0 pockets block the verifier."""
    rollout_share: float = 0.3
    """Share of each batch: states of closed-loop rollouts of the final policy [-]."""
    rollouts: int = 512
    """Rollouts from the initial-condition box in the pool (and as many for validation)."""
    rollout_horizon: float = 30.0
    """Rollout length [s] (RK4, 0.02 s steps, a state kept every 0.1 s)."""
    rollout_floor: float = 1e-4
    """Rollout states nearer the target than this (max norm, in initial-box half-widths)
    are left out: there a float32 V_dot is rounding noise, and the growth-rate term and the
    near-target states train V [-]."""
    validation_every: int = 50
    hard_share: float = 0.0
    """Share of each batch: rollout-pool states where the penalty is active (r > -margin),
    found anew on the whole pool every ``validation_every`` steps (0: off) [-]. The pool's
    violations are rare among states that already decay, so a uniformly drawn batch
    hardly holds any of them."""
    hard_xmc_states: int = 0
    """X_MC states (a fixed draw, seeded apart from the batches and the validation) added
    to the rollout pool that the hard states are found in (0: the pool alone; needs
    hard_share > 0) [-]."""
    seed: int = 0

    def validate(self) -> None:
        raise_first_bad("local_decay", self, [
            ("steps", self.steps >= 0, "must be >= 0 (0: off)"),
            ("learning_rate", self.learning_rate > 0, "must be > 0"),
            ("batch_size", self.batch_size >= 10, "must be >= 10"),
            ("margin", self.margin >= 0, "must be >= 0"),
            ("growth_rate_weight", self.growth_rate_weight >= 0, "must be >= 0"),
            ("growth_rate_target", 0 < self.growth_rate_target < 1, "must be in (0, 1)"),
            ("near_target_share", 0 <= self.near_target_share < 1, "must be in [0, 1)"),
            ("near_target_decades", self.near_target_decades > 0, "must be > 0"),
            ("rollout_share", 0 <= self.rollout_share < 1 - self.near_target_share,
             "must be >= 0, with near_target_share below 1"),
            ("domain_share", 0 <= self.domain_share < 1 - self.near_target_share - self.rollout_share,
             "must be >= 0, with near_target_share + rollout_share + domain_share below 1"),
            ("rollouts", self.rollouts >= 1, "must be >= 1"),
            ("rollout_horizon", self.rollout_horizon > 0, "must be > 0 s"),
            ("rollout_floor", 0 <= self.rollout_floor < 1, "must be in [0, 1)"),
            ("validation_every", self.validation_every >= 1, "must be >= 1"),
            ("hard_xmc_states", self.hard_xmc_states >= 0, "must be >= 0 (0: the rollout pool alone)"),
            ("hard_xmc_states", self.hard_xmc_states == 0 or self.hard_share > 0,
             "needs hard_share > 0 (the X_MC states are searched for hard states only then)"),
            ("hard_share", 0 <= self.hard_share < 1 - self.near_target_share - self.rollout_share - self.domain_share,
             "must be >= 0, with near_target_share + rollout_share + domain_share + hard_share below 1"),
        ])


POOL_TIME_STEP = 0.02
"""RK4 step of the torch rollouts behind the closed-loop pools [s]."""


POLISH_VALIDATION_PERIOD = 0.1
"""Time between two states of the polish's validation rollouts [s] (its pool's period is
a setting, polish.pool_period)."""


def _steps_per_period(period: float) -> int:
    """RK4 steps between two recorded pool states (0 when ``period`` is not a positive
    multiple of POOL_TIME_STEP)."""
    k = round(period / POOL_TIME_STEP)
    return k if k >= 1 and abs(k * POOL_TIME_STEP - period) < 1e-9 else 0


def closed_loop_pool(policy: PolicyNetwork, spec: LanderSpec, count: int, horizon: float,
                     rng: np.random.Generator, floor: float = 1e-4, period: float = 0.1) -> np.ndarray:
    """States of ``count`` closed-loop rollouts from the initial-condition box, every
    ``period`` s (a multiple of POOL_TIME_STEP), farther from the target than ``floor``
    (max over states, in initial-box half-widths)."""
    from certification.monte_carlo import torch_rollout

    every = _steps_per_period(period)
    if not every:
        raise ValueError(f"pool period {period} s is not a positive multiple of {POOL_TIME_STEP} s")
    _, states = torch_rollout(policy, spec.sample_initial_states(rng, count), horizon, dt=POOL_TIME_STEP,
                              record_every=every)
    states = states.reshape(-1, spec.num_states)
    scale = np.maximum(np.abs(spec.box_lower), np.abs(spec.box_upper))
    return states[(np.abs(states) / scale).max(1) >= floor]


def _decay_batch(spec, s: LocalDecaySettings, rng, pool: np.ndarray, hard: Optional[np.ndarray] = None) -> np.ndarray:
    n_near = int(round(s.near_target_share * s.batch_size))
    n_roll = int(round(s.rollout_share * s.batch_size))
    n_dom = int(round(s.domain_share * s.batch_size))
    n_hard = int(round(s.hard_share * s.batch_size))
    x = spec.sample_xmc(rng, s.batch_size - n_roll - n_dom - n_hard)
    x[:n_near] *= 10.0 ** (-rng.uniform(0.0, s.near_target_decades, (n_near, 1)))
    parts = [x, pool[rng.integers(len(pool), size=n_roll)]]
    if n_dom:  # drawn only when asked for, so the batches without it stay as they were
        d = rng.uniform(spec.domain_lower, spec.domain_upper, (n_dom, spec.num_states))
        parts.append(d * 10.0 ** (-rng.uniform(1.0, 1.0 + s.near_target_decades, (n_dom, 1))))
    if n_hard:  # none active: the pool stands in
        source = hard if hard is not None and len(hard) else pool
        parts.append(source[rng.integers(len(source), size=n_hard)])
    return np.concatenate(parts)


def _active_states(V, policy, spec, pool: torch.Tensor, margin: float, chunk: int = EVALUATION_CHUNK) -> np.ndarray:
    """Indices of the pool's states (float32, as trained) where the V_dot penalty is
    active (r > -margin)."""
    r, _ = evaluated_vdot(V, spec, policy, pool, chunk)
    return (r > -margin).nonzero()[:, 0].cpu().numpy()


def train_local_decay(V: NeuralLyapunov, policy: PolicyNetwork, spec: LanderSpec, s: LocalDecaySettings,
                      progress: bool = True, device=None) -> dict:
    """Trains V alone (the policy frozen) as LocalDecaySettings says, on ``device`` ("cpu",
    the default, or "cuda"; both modules come back on the CPU); returns the log
    {"log": [...], "best_step", "growth_rate", "validation"}."""
    s.validate()
    dev = compute_device(device)
    with on_device(dev, V, policy):
        return _train_local_decay(V, policy, spec, s, progress, dev)


def _train_local_decay(V, policy, spec, s: LocalDecaySettings, progress: bool, dev: torch.device) -> dict:
    torch.manual_seed(s.seed)
    rng = np.random.default_rng([s.seed, 31])
    pool = closed_loop_pool(policy, spec, s.rollouts, s.rollout_horizon, np.random.default_rng([s.seed, 32]),
                            s.rollout_floor)
    val_roll = torch.as_tensor(closed_loop_pool(policy, spec, s.rollouts, s.rollout_horizon,
                                                np.random.default_rng([s.seed, 33]), s.rollout_floor),
                               dtype=torch.float32, device=dev)
    val_xmc = torch.as_tensor(spec.sample_xmc(np.random.default_rng([s.seed, 34]), 20000), dtype=torch.float32,
                              device=dev)
    A = closed_loop_jacobian(policy, spec).detach()
    for p in policy.parameters():
        p.requires_grad_(False)
    opt = torch.optim.Adam(V.parameters(), lr=s.learning_rate)

    def evaluate(step):
        with torch.no_grad():
            gamma = float(local_growth_rate(V, None, None, jacobian=A.double()))
            bad = {k: float((evaluated_vdot(V, spec, policy, x)[1] > 0).double().mean())
                   for k, x in (("xmc", val_xmc), ("closed_loop", val_roll))}
        return {"step": step, "growth_rate": gamma, "violations_xmc": bad["xmc"],
                "violations_closed_loop": bad["closed_loop"]}

    def score(e):
        return e["violations_xmc"] + e["violations_closed_loop"] + (1.0 if e["growth_rate"] >= 0 else 0.0)

    log = [evaluate(0)]
    best = BestWeights(V, score(log[0]), 0)
    hard_pool = pool
    if s.hard_share > 0 and s.hard_xmc_states:
        hard_pool = np.concatenate([pool, spec.sample_xmc(np.random.default_rng([s.seed, 35]), s.hard_xmc_states)])
    pool_t = torch.as_tensor(hard_pool, dtype=torch.float32, device=dev) if s.hard_share > 0 else None
    hard = None
    try:
        with progress_bar(s.steps, "NNLF local decay (policy frozen)", progress, unit="step") as bar:
            for step in range(1, s.steps + 1):
                if pool_t is not None and (step - 1) % s.validation_every == 0:
                    hard = hard_pool[_active_states(V, policy, spec, pool_t, s.margin)]
                    log[-1]["hard_states"] = int(len(hard))
                x = torch.as_tensor(_decay_batch(spec, s, rng, pool, hard), dtype=torch.float32, device=dev)
                with torch.no_grad():
                    u = policy.clipped(x)
                r, _ = normalised_vdot(V, spec, x, u)
                loss = penalty(r, s.margin) + s.growth_rate_weight * growth_rate_penalty(V, A, s.growth_rate_target)
                opt.zero_grad()
                loss.backward()
                opt.step()
                if step % s.validation_every == 0 or step == s.steps:
                    log.append(evaluate(step))
                    best.offer(score(log[-1]), step)
                    bar.set_postfix(gamma=f"{log[-1]['growth_rate']:.3g}",
                                    bad=f"{log[-1]['violations_closed_loop']:.2e}", refresh=False)
                bar.update(1)
    finally:
        for p in policy.parameters():
            p.requires_grad_(True)
    best.restore()
    with torch.no_grad():
        gamma = float(local_growth_rate(V, None, None, jacobian=A.double()))
    return {"log": log, "best_step": best.step, "growth_rate": gamma}


def make_nnlf(spec: LanderSpec, s: NnlfSettings) -> NeuralLyapunov:
    """A fresh NNLF of s.layers, its inputs scaled as s.input_scale says."""
    s.validate()
    scale = default_input_scale(spec)
    domain = 2.0 / (spec.domain_upper - spec.domain_lower)
    if s.input_scale == "domain":
        scale = domain
    elif s.input_scale == "domain_velocities":
        v = list(spec.velocity_indices)
        scale[v] = domain[v]
    return NeuralLyapunov(spec.num_states, s.layers, s.eps, scale, seed=s.seed)


def pretrain_on_expert(V: NeuralLyapunov, spec: LanderSpec, X: np.ndarray, U: np.ndarray,
                       s: NnlfSettings, progress: bool = True, device=None) -> list:
    """Step 1 (eq. 15): min_phi max over the expert pairs of V_dot(x, u*), on ``device``
    ("cpu", the default, or "cuda"; V comes back on the CPU)."""
    torch.manual_seed(s.seed)
    dev = compute_device(device)
    gen = torch.Generator().manual_seed(s.seed + 1)
    Xt = torch.as_tensor(X, dtype=torch.float32, device=dev)
    Ut = torch.as_tensor(U, dtype=torch.float32, device=dev)

    def draw():
        idx = torch.randint(len(Xt), (min(s.batch_size, len(Xt)),), generator=gen).to(dev)
        return Xt[idx], Ut[idx]

    with on_device(dev, V):
        return _penalty_steps(V, spec, s, s.expert_steps, "NNLF step 1 (expert)", draw, progress)


def pretrain_on_policy(V: NeuralLyapunov, policy: PolicyNetwork, spec: LanderSpec, s: NnlfSettings,
                       progress: bool = True, device=None) -> list:
    """Step 2 (eq. 17): min_phi max over X_MC of V_dot(x, clip(pi(x))), pi fixed, on
    ``device`` ("cpu", the default, or "cuda"; both modules come back on the CPU)."""
    torch.manual_seed(s.seed)
    dev = compute_device(device)
    rng = np.random.default_rng([s.seed, 17])

    def draw():
        x = torch.as_tensor(spec.sample_xmc(rng, s.batch_size), dtype=torch.float32, device=dev)
        with torch.no_grad():
            return x, policy.clipped(x)

    for p in policy.parameters():
        p.requires_grad_(False)
    try:
        with on_device(dev, V, policy):
            return _penalty_steps(V, spec, s, s.policy_steps, "NNLF step 2 (X_MC, policy)", draw, progress)
    finally:
        for p in policy.parameters():
            p.requires_grad_(True)


def _penalty_steps(V, spec, s: NnlfSettings, steps: int, desc: str, draw, progress: bool, extra=None) -> list:
    """Adam on V alone: ``steps`` minimisations of the V_dot penalty on batches from draw()
    (plus ``extra()``, a further loss term, when given)."""
    opt = torch.optim.Adam(V.parameters(), lr=s.learning_rate)
    log = []
    with progress_bar(steps, desc, progress, unit="step") as bar:
        for step in range(steps):
            x, u = draw()
            r, vd = normalised_vdot(V, spec, x, u)
            loss = penalty(r, s.margin)
            if extra is not None:
                loss = loss + extra()
            opt.zero_grad()
            loss.backward()
            opt.step()
            worst = float(vd.detach().max())
            log.append({"step": step, "loss": float(loss.detach()), "max_vdot": worst})
            bar.update(1)
            bar.set_postfix(max_vdot=f"{worst:.2e}", refresh=False)
    return log


CHECKPOINT_FORMAT = "pinpoint-constrained-checkpoint-v1"


def constrained_training(V: NeuralLyapunov, policy: PolicyNetwork, spec: LanderSpec,
                         X: np.ndarray, U: np.ndarray, Xv: np.ndarray, Uv: np.ndarray,
                         s: ConstrainedSettings, checkpoint: Optional[Path] = None,
                         progress: bool = True, rollout=None, device=None, terminal=None) -> dict:
    """Maximin co-training; resumable from ``checkpoint`` (written after every episode).

    Args:
        V, policy: the NNLF and the policy, trained in place.
        X, U: expert training pairs (imitation term); Xv, Uv: validation pairs for the
            stopping rule (when empty, the training pairs stand in, and the log says so).
        s: ConstrainedSettings.
        checkpoint: file written after every episode; an existing one is resumed, a
            damaged one is moved aside to ``<name>.damaged`` and the stage restarts.
        rollout: a controllers.refinement.RolloutObjective, required when
            ``s.rollout_weight > 0``; its loss joins the policy's imitation term. It must
            have been made for ``device``.
        terminal: a controllers.terminal_law.TerminalLaw whose loss joins the policy's
            every step (its states drawn per episode from the episode's seed), or None.
        device: where the episodes run ("cpu", the default, or "cuda"); V and the
            policy come back on the CPU, and the checkpoint holds CPU tensors, so a run
            can resume on either device.

    Returns {"episodes": [...log...], "converged": bool, "lambda": float,
    "stopping_pairs": "validation" | "training", "checkpoint": what happened to it}.
    Raises FloatingPointError when the validation MSE or V_dot turns NaN (diverged).
    """
    s.validate()
    if s.rollout_weight > 0 and rollout is None:
        raise InputError("constrained.rollout_weight > 0 needs the rollout objective (expert starts); "
                         "pass rollout= or set rollout_weight to 0")
    dev = compute_device(device)
    if rollout is not None and rollout.device != dev:
        raise ValueError(f"the rollout objective runs on {rollout.device}, the co-training on {dev}")
    with on_device(dev, V, policy):
        return _constrained_training(V, policy, spec, X, U, Xv, Uv, s, checkpoint, progress, rollout, dev, terminal)


def _constrained_training(V, policy, spec, X, U, Xv, Uv, s: ConstrainedSettings, checkpoint, progress: bool,
                          rollout, dev: torch.device, terminal=None) -> dict:
    torch.manual_seed(s.seed)
    opt = torch.optim.Adam([
        {"params": list(policy.parameters()), "lr": s.policy_learning_rate},
        {"params": list(V.parameters()), "lr": s.learning_rate},
    ])
    state = {"episode": 0, "lam": s.lambda_initial, "good": 0, "log": [], "converged": False}
    checkpoint_note = "none" if checkpoint is None else "new"
    if checkpoint is not None and Path(checkpoint).exists():
        fresh = [{k: v.clone() for k, v in m.state_dict().items()} for m in (policy, V)]
        fresh_opt = copy.deepcopy(opt.state_dict())
        try:
            ck = safe_torch_load(checkpoint)
            if ck.get("format", CHECKPOINT_FORMAT) != CHECKPOINT_FORMAT:
                raise InputError(f"{checkpoint} is not a constrained-training checkpoint")
            policy.load_state_dict(ck["policy"])
            V.load_state_dict(ck["nnlf"])
            opt.load_state_dict(ck["optimizer"])
            state = json.loads(ck["state"])
            checkpoint_note = f"resumed at episode {state['episode']}"
        except (InputError, KeyError, RuntimeError, ValueError) as err:
            # A damaged checkpoint restarts the stage from its inputs (the failed load may
            # have filled some weights already) and is kept aside for inspection.
            policy.load_state_dict(fresh[0])
            V.load_state_dict(fresh[1])
            opt.load_state_dict(fresh_opt)
            state = {"episode": 0, "lam": s.lambda_initial, "good": 0, "log": [], "converged": False}
            damaged = Path(checkpoint).with_name(Path(checkpoint).name + ".damaged")
            os.replace(checkpoint, damaged)
            checkpoint_note = f"damaged ({str(err).splitlines()[0][:160]}); moved to {damaged.name}, stage restarted"
    stopping_pairs = "validation"
    if len(Xv) == 0:
        Xv, Uv, stopping_pairs = X, U, "training"
    if 0 < s.validation_pairs < len(Xv):
        keep = np.sort(np.random.default_rng([s.seed, 98]).choice(len(Xv), s.validation_pairs, replace=False))
        Xv, Uv = Xv[keep], Uv[keep]
    Xt = torch.as_tensor(X, dtype=torch.float32, device=dev)
    Ut = torch.as_tensor(U, dtype=torch.float32, device=dev)
    Xvt = torch.as_tensor(Xv, dtype=torch.float32, device=dev)
    Uvt = torch.as_tensor(Uv, dtype=torch.float32, device=dev)
    xval = torch.as_tensor(spec.sample_xmc(np.random.default_rng([s.seed, 99]), s.validation_samples),
                           dtype=torch.float32, device=dev)
    deadline = Deadline(s.max_minutes)
    with progress_bar(s.max_episodes, "constrained training", progress, initial=state["episode"], unit="episode") as bar:
        while state["episode"] < s.max_episodes and not state["converged"]:
            ep = state["episode"]
            lam = state["lam"]
            last = _constrained_episode(V, policy, spec, s, opt, Xt, Ut, ep, lam, rollout, terminal)
            r_val, vd_val = evaluated_vdot(V, spec, policy, xval)
            with torch.no_grad():
                max_vd = float(vd_val.max())
                max_r = float(r_val.max())
                frac = float((vd_val <= 0).double().mean())
                mse_val = float(torch.mean((policy(Xvt) - Uvt) ** 2))
            if not (math.isfinite(mse_val) and math.isfinite(max_r)):
                raise FloatingPointError(f"constrained training diverged at episode {ep}: validation MSE {mse_val}, "
                                         f"max r {max_r}; lower constrained.learning_rate or policy_learning_rate")
            state["lam"] = max(0.0, lam + max_r)
            good = max_vd < 0 and mse_val < s.mse_threshold
            state["good"] = state["good"] + 1 if good else 0
            state["converged"] = state["good"] >= s.stop_after
            entry = {"episode": ep, "lambda": lam, "max_vdot_val": max_vd, "max_r_val": max_r, "fraction_val": frac,
                     "mse_val": mse_val, "seconds": deadline.elapsed(), **last}
            state["log"].append(entry)
            state["episode"] = ep + 1
            if checkpoint is not None:
                atomic_torch_save({"format": CHECKPOINT_FORMAT, "policy": to_cpu(policy.state_dict()),
                                   "nnlf": to_cpu(V.state_dict()), "optimizer": to_cpu(opt.state_dict()),
                                   "state": json.dumps(state)}, Path(checkpoint))
            bar.update(1)
            bar.set_postfix(lam=f"{lam:.3g}", max_vdot=f"{max_vd:.2e}", sat=f"{frac:.5f}", mse=f"{mse_val:.3f}",
                            refresh=False)
            if deadline.passed():
                break
    return {"episodes": state["log"], "converged": state["converged"], "lambda": state["lam"],
            "stopping_pairs": stopping_pairs, "checkpoint": checkpoint_note}


def _constrained_episode(V, policy, spec, s: ConstrainedSettings, opt, Xt, Ut, ep: int, lam: float, rollout,
                         law=None) -> dict:
    """One episode: fresh X_MC states, Adam steps on imitation + lam * penalty (+ the
    rollout and hover terms). Returns the rollout terms of the last batch (or {})."""
    rng = np.random.default_rng([s.seed, 1000 + ep])
    gen = torch.Generator().manual_seed(s.seed * 100003 + ep)
    xmc = torch.as_tensor(spec.sample_xmc(rng, s.samples_per_episode), dtype=torch.float32, device=Xt.device)
    last = {}
    for i in range(0, len(xmc), s.batch_size):
        x = xmc[i:i + s.batch_size]
        idx = torch.randint(len(Xt), (min(s.batch_size, len(Xt)),), generator=gen).to(Xt.device)
        mse = policy.imitation_loss(Xt[idx], Ut[idx])
        r, _ = normalised_vdot(V, spec, x, policy.clipped(x))
        loss = mse + lam * penalty(r, s.margin)
        if law is not None:  # the terminal law (controllers.terminal_law)
            loss = loss + law.loss(policy, gen)
        if s.hover_stability_margin > 0:
            A = closed_loop_jacobian(policy, spec, create_graph=True)
            if not bool(torch.isfinite(A).all()):
                raise FloatingPointError(f"constrained training diverged at episode {ep}: the closed loop's "
                                         "Jacobian at hover is not finite; lower constrained.policy_learning_rate")
            loss = loss + torch.relu(torch.linalg.eigvals(A).real.max() + s.hover_stability_margin).to(loss.dtype)
        opt.zero_grad()
        loss.backward()
        if s.rollout_weight > 0:
            # The rollout term's gradient is added by its own backward pass, on the
            # rollouts' thread count (many small operations; see RefinementSettings).
            with torch_threads(rollout.s.rollout_threads):
                roll, terminal, excess = rollout.sampled_loss(policy, s.rollout_batch_size, gen)
                (s.rollout_weight * roll).backward()
            last = {"rollout_terminal": float(terminal.detach()), "rollout_fuel_excess": float(excess.detach())}
        opt.step()
    return last


@dataclasses.dataclass
class PolishSettings:
    """The policy's last stage, with the final NNLF frozen (beyond the paper; YAML section
    ``polish``): the policy alone is trained where V cannot follow its closed loop.

    Loss: the V_dot penalty relu(r + margin) on batches mixing the policy's own
    closed-loop states where the penalty is active (found anew every ``mining_every``
    steps), X_MC states and other closed-loop states, plus anchor_weight times the mean
    squared change of the policy's normalised output on the X_MC and closed-loop states
    (the anchor: the policy the stage starts from, so the landings and their fuel stay
    those of the co-trained policy). No lambda: the NNLF is fixed, so nothing trades the
    penalty against the expert's pairs. The closed-loop states are torch RK4 rollouts from
    the initial-condition box (0.02 s steps, a state every ``pool_period``), seeded apart
    from the Monte Carlo and drawn again from the current policy every ``redraw_every``
    steps. The weights kept are those with the fewest violations on fresh validation
    rollouts (a state every 0.1 s) of the
    policy being trained and on a fixed X_MC draw (the starting policy is a candidate),
    among those with gamma < 0 when any has it."""

    steps: int = 0
    """Adam steps (0: none; the co-trained policy is the final one, the paper's pipeline)."""
    learning_rate: float = 3e-4
    anchor_weight: float = 10.0
    """Weight of the mean squared change of the normalised output [-]."""
    margin: float = 0.2
    """Margin on the normalised derivative r [-]."""
    hard_batch: int = 1000
    """Closed-loop states with an active penalty per step [-]."""
    xmc_batch: int = 2000
    """X_MC states per step [-]."""
    rollout_batch: int = 1000
    """Other closed-loop states per step [-]."""
    rollouts: int = 1024
    """Rollouts in the pool (and half as many for each validation)."""
    rollout_horizon: float = 30.0
    """Rollout length [s]."""
    rollout_floor: float = 1e-4
    """As LocalDecaySettings.rollout_floor [-]."""
    mining_every: int = 50
    redraw_every: int = 200
    """Steps between two draws of the pool from the current policy; each draw is also
    a validation [-]."""
    pool_period: float = 0.02
    """Time between two pool states along a rollout [s], a multiple of POOL_TIME_STEP.
    The violations left come in windows of a few 0.02 s (the Monte Carlo's log period),
    which a state every 0.1 s mostly misses (docs/training.md)."""
    seed: int = 0

    def validate(self) -> None:
        raise_first_bad("polish", self, [
            ("steps", self.steps >= 0, "must be >= 0 (0: off)"),
            ("learning_rate", self.learning_rate > 0, "must be > 0"),
            ("anchor_weight", self.anchor_weight >= 0, "must be >= 0"),
            ("margin", self.margin >= 0, "must be >= 0"),
            ("hard_batch", self.hard_batch >= 1, "must be >= 1"),
            ("xmc_batch", self.xmc_batch >= 1, "must be >= 1"),
            ("rollout_batch", self.rollout_batch >= 0, "must be >= 0"),
            ("rollouts", self.rollouts >= 2, "must be >= 2"),
            ("rollout_horizon", self.rollout_horizon > 0, "must be > 0 s"),
            ("rollout_floor", 0 <= self.rollout_floor < 1, "must be in [0, 1)"),
            ("mining_every", self.mining_every >= 1, "must be >= 1"),
            ("redraw_every", self.redraw_every >= self.mining_every, "must be >= polish.mining_every"),
            ("pool_period", _steps_per_period(self.pool_period) > 0,
             f"must be a positive multiple of {POOL_TIME_STEP} s"),
        ])


def polish_policy(policy: PolicyNetwork, V: NeuralLyapunov, spec: LanderSpec, s: PolishSettings,
                  progress: bool = True, device=None, terminal=None) -> dict:
    """Trains the policy alone (V frozen) as PolishSettings says, on ``device`` ("cpu", the
    default, or "cuda"; both modules come back on the CPU); returns the log
    {"log": [...], "best_step", "growth_rate", "growth_rate_before"}. ``terminal``: a
    controllers.terminal_law.TerminalLaw whose loss joins every step's, or None."""
    s.validate()
    dev = compute_device(device)
    with on_device(dev, V, policy):
        for p in V.parameters():
            p.requires_grad_(False)
        try:
            return _polish_policy(policy, V, spec, s, progress, dev, terminal)
        finally:
            for p in V.parameters():
                p.requires_grad_(True)


def _polish_policy(policy, V, spec, s: PolishSettings, progress: bool, dev: torch.device, terminal=None) -> dict:
    torch.manual_seed(s.seed)
    terminal_gen = torch.Generator().manual_seed(s.seed + 7919)
    rng = np.random.default_rng([s.seed, 41])
    anchor = copy.deepcopy(policy)
    for p in anchor.parameters():
        p.requires_grad_(False)
    val_xmc = torch.as_tensor(spec.sample_xmc(np.random.default_rng([s.seed, 44]), 20000), dtype=torch.float32,
                              device=dev)

    def draw_pool(k):
        return torch.as_tensor(closed_loop_pool(policy, spec, s.rollouts, s.rollout_horizon,
                                                np.random.default_rng([s.seed, 42, k]), s.rollout_floor,
                                                s.pool_period),
                               dtype=torch.float32, device=dev)

    def growth_rate():
        return float(local_growth_rate(V, policy, spec).detach())

    def evaluate(step):
        # the same starts at every validation (a fresh generator of the same seed)
        roll = torch.as_tensor(closed_loop_pool(policy, spec, max(1, s.rollouts // 2), s.rollout_horizon,
                                                np.random.default_rng([s.seed, 43]), s.rollout_floor,
                                                POLISH_VALIDATION_PERIOD),
                               dtype=torch.float32, device=dev)
        bad = {k: float((evaluated_vdot(V, spec, policy, x)[1] > 0).double().mean())
               for k, x in (("xmc", val_xmc), ("closed_loop", roll))}
        return {"step": step, "growth_rate": growth_rate(), "violations_xmc": bad["xmc"],
                "violations_closed_loop": bad["closed_loop"]}

    def score(e):
        return e["violations_xmc"] + e["violations_closed_loop"] + (1.0 if e["growth_rate"] >= 0 else 0.0)

    log = [evaluate(0)]
    best = BestWeights(policy, score(log[0]), 0)
    opt = torch.optim.Adam(policy.parameters(), lr=s.learning_rate)
    pool = draw_pool(0)
    with progress_bar(s.steps, "policy polish (NNLF frozen)", progress, unit="step") as bar:
        for step in range(1, s.steps + 1):
            if (step - 1) % s.mining_every == 0:
                if step > 1 and (step - 1) % s.redraw_every == 0:
                    pool = draw_pool(step - 1)
                hard = pool[torch.as_tensor(_active_states(V, policy, spec, pool, s.margin), device=dev)]
                log[-1].setdefault("hard_states", int(len(hard)))
            source = hard if len(hard) else pool  # none active: the pool stands in
            xm = torch.as_tensor(spec.sample_xmc(rng, s.xmc_batch), dtype=torch.float32, device=dev)
            xc = pool[torch.as_tensor(rng.integers(len(pool), size=s.rollout_batch), device=dev)]
            xh = source[torch.as_tensor(rng.integers(len(source), size=s.hard_batch), device=dev)]
            x = torch.cat([xh, xm, xc])
            r, _ = normalised_vdot(V, spec, x, policy.clipped(x))
            kept = torch.cat([xm, xc])
            change = torch.mean((policy.normalized_output(kept) - anchor.normalized_output(kept)) ** 2)
            loss = penalty(r, s.margin) + s.anchor_weight * change
            if terminal is not None:
                loss = loss + terminal.loss(policy, terminal_gen)
            opt.zero_grad()
            loss.backward()
            opt.step()
            if step % s.redraw_every == 0 or step == s.steps:
                log.append(evaluate(step))
                best.offer(score(log[-1]), step)
                bar.set_postfix(gamma=f"{log[-1]['growth_rate']:.3g}",
                                bad=f"{log[-1]['violations_closed_loop']:.2e}", refresh=False)
            bar.update(1)
    best.restore()
    return {"log": log, "best_step": best.step, "growth_rate": growth_rate(),
            "growth_rate_before": log[0]["growth_rate"]}
