"""Refinement of the clone by differentiable closed-loop rollouts (beyond the paper).

Behavioral cloning fits pi(x) to the expert's controls pair by pair. The fuel the clone
burns in a landing depends on where its own closed loop goes instead, and a small
error repeated along the way adds up: the quick rigid-body clone reached the target's
tolerances about 0.4 s after the expert's t_f, hovering (about 10 N) meanwhile, for a
median fuel gap of 15 % after cloning and 24 % after the co-training.

The objective here closes the loop. From a state x_k on an expert training trajectory,
with time to go tau_k = t_f - t_k and fuel to go F_k, roll the saturated policy forward
with the torch twin of the dynamics (RK4) for tau_k and penalise

    log(1 + |D x(tau_k)|^2)  +  fuel_weight * (F_pi - F_k) / max(F_k, 1 N s),

where D scales each state by a landing tolerance (0.1 m, 0.1 m/s, 5 deg, 0.2 rad/s by
default): the first term asks to land on the expert's schedule, the second not to buy
that with fuel. The log keeps far-off rollouts from dominating the batch. Gradients flow
through every RK4 step into the policy's weights.

Used twice in a study: :func:`refine_policy` between cloning and the NNLF pretraining
(loss = imitation MSE + rollout loss), and, with ``ConstrainedSettings.rollout_weight``,
as a third term of the co-training's loss, because the Lyapunov penalty alone undoes
most of the refinement (measured in the README).
"""

from __future__ import annotations

import dataclasses
from typing import Optional, Sequence

import numpy as np
import torch

from controllers.policy import PolicyNetwork
from controllers.training_loop import BestWeights, Deadline, compute_device, on_device, progress_bar, torch_threads
from landers.errors import InputError, raise_first_bad
from landers.spec import LanderSpec
from landers.torch_twin import torch_dynamics


@dataclasses.dataclass
class RefinementSettings:
    """The rollout objective and the refinement stage after cloning (YAML section
    ``refinement``)."""

    steps: int = 0
    """Adam steps of the refinement after cloning (0: no refinement, the paper's pipeline)."""
    learning_rate: float = 3e-4
    """Adam step size for the policy's weights."""
    batch_size: int = 256
    """Rollouts per step."""
    imitation_batch_size: int = 1000
    """Expert pairs per step for the imitation MSE that keeps the clone near the expert."""
    time_step: float = 0.04
    """RK4 step of the rollouts [s]."""
    fuel_weight: float = 0.1
    """Weight of the relative fuel excess (F_pi - F_k) / F_k [-]."""
    position_scale: float = 0.1
    """D for the position states [m] (the Monte Carlo's landed tolerance)."""
    velocity_scale: float = 0.1
    """D for the velocity states [m/s]."""
    angle_scale: float = 0.0873
    """D for the tilt [rad] (5 deg)."""
    rate_scale: float = 0.2
    """D for the tilt rate [rad/s]."""
    validation_every: int = 50
    """Evaluate the rollout loss on the validation starts every this many steps; the best
    evaluation's weights are kept."""
    validation_rollouts: int = 1024
    """Validation starts (a fixed, seeded draw from the validation trajectories)."""
    rollout_threads: int = 1
    """torch intra-op threads for the rollouts, forward and backward (here and in the
    co-training's rollout term); their operations are small, and one thread is faster
    than two on the 2-core machine the quick preset is timed on."""
    seed: int = 0
    max_minutes: float = 30.0
    """Wall-clock cap on the refinement [min] (a safety net: the step count ends it); the
    best validated weights so far are kept."""

    def validate(self) -> None:
        checks = [
            ("steps", self.steps >= 0, "must be >= 0 (0 turns the refinement off)"),
            ("learning_rate", self.learning_rate > 0, "must be > 0"),
            ("batch_size", self.batch_size >= 1, "must be >= 1"),
            ("imitation_batch_size", self.imitation_batch_size >= 1, "must be >= 1"),
            ("time_step", 0 < self.time_step <= 0.5, "must be in (0, 0.5] s"),
            ("fuel_weight", self.fuel_weight >= 0, "must be >= 0"),
            ("validation_every", self.validation_every >= 1, "must be >= 1"),
            ("validation_rollouts", self.validation_rollouts >= 1, "must be >= 1"),
            ("rollout_threads", isinstance(self.rollout_threads, int) and self.rollout_threads >= 1, "must be an integer >= 1"),
            ("max_minutes", self.max_minutes > 0, "must be > 0"),
        ]
        for name in ("position_scale", "velocity_scale", "angle_scale", "rate_scale"):
            checks.append((name, getattr(self, name) > 0, "must be > 0"))
        raise_first_bad("refinement", self, checks)


def state_scale(spec: LanderSpec, s: RefinementSettings) -> np.ndarray:
    """1 / tolerance per state, chosen by the state's unit."""
    by_unit = {"m": s.position_scale, "m/s": s.velocity_scale, "rad": s.angle_scale, "rad/s": s.rate_scale}
    try:
        return np.array([1.0 / by_unit[u] for u in spec.state_units])
    except KeyError as err:
        raise ValueError(f"{spec.name}: no refinement scale for state unit {err.args[0]!r}") from None


class ExpertStarts:
    """States on expert trajectories with their time to go [s] and fuel to go [N s].

    Built from dataset records (dicts with times, states, controls, success); the lander's
    symmetry images are added (time and fuel to go are invariant under them). The final
    node of each trajectory is left out (nothing to go)."""

    def __init__(self, spec: LanderSpec, records: Sequence[dict], symmetry_images: bool = True):
        xs, tau, fuel = [], [], []
        for r in records:
            if r is None or not r["success"]:
                continue
            t, S, C = np.asarray(r["times"]), np.asarray(r["states"]), np.asarray(r["controls"])
            n = np.linalg.norm(C, axis=1)
            seg = 0.5 * (n[1:] + n[:-1]) * np.diff(t)
            to_go = np.concatenate([np.cumsum(seg[::-1])[::-1], [0.0]])
            xs.append(S[:-1])
            tau.append(t[-1] - t[:-1])
            fuel.append(to_go[:-1])
        if not xs:
            raise InputError(f"{spec.name}: no successful expert trajectories to start rollouts from; "
                             "generate more trajectories")
        X, T, F = np.concatenate(xs), np.concatenate(tau), np.concatenate(fuel)
        if symmetry_images and spec.symmetries:
            Ximg, _ = spec.symmetry_images(X, np.zeros((len(X), spec.num_controls)))
            reps = len(Ximg) // len(X)
            X, T, F = Ximg, np.tile(T, reps), np.tile(F, reps)
        self.spec = spec
        self.x = torch.as_tensor(X, dtype=torch.float32)
        self.time_to_go = torch.as_tensor(T, dtype=torch.float32)
        self.fuel_to_go = torch.as_tensor(F, dtype=torch.float32)

    def __len__(self) -> int:
        return len(self.x)

    def draw(self, count: int, generator: torch.Generator, device=None):
        """``count`` starts drawn with ``generator`` (a CPU generator, so that every device
        sees the same draws): (x [count, n_x], time to go [count], fuel to go [count]), on
        ``device`` (default: the CPU)."""
        i = torch.randint(len(self.x), (count,), generator=generator)
        out = self.x[i], self.time_to_go[i], self.fuel_to_go[i]
        return out if device is None else tuple(t.to(device) for t in out)


def rollout(policy: PolicyNetwork, spec: LanderSpec, x0: torch.Tensor, horizon: torch.Tensor, dt: float):
    """RK4 rollouts of the saturated policy, each to its own horizon [s] (rounded to a
    multiple of dt). Returns (x(horizon) [B, n_x], fuel integral of |u| [B] in N s).

    The rollouts run longest first, and each leaves the batch at its own horizon, so a
    step costs what the rollouts still running need: horizons drawn along the expert's
    trajectories (the refinement's) average well under the longest, and a batch stepped
    to the longest throughout spent most of its steps on finished rollouts. pi is the
    policy folded into plain layers (PolicyNetwork.folded). The states, the fuel and the
    gradients equal :func:`rollout_fixed_batch`'s up to rounding (tested)."""
    lo = torch.as_tensor(spec.control_lower, dtype=x0.dtype, device=x0.device)
    hi = torch.as_tensor(spec.control_upper, dtype=x0.dtype, device=x0.device)
    n = torch.round(horizon / dt).long().clamp_min(1)
    order = torch.argsort(n, descending=True, stable=True)
    steps = n[order].tolist()  # descending: the rollouts still running are a prefix
    x = x0[order]
    fuel = torch.zeros(len(x0), dtype=x0.dtype, device=x0.device)
    done_x, done_fuel = [], []

    pi = policy.folded(x0)

    def f(z):
        u = torch.clamp(pi(z), lo, hi)
        return torch_dynamics(spec, z, u), u

    running = len(steps)
    for k in range(steps[0] if steps else 0):
        while steps[running - 1] <= k:  # these have taken their k steps
            running -= 1
        if running < len(x):
            done_x.append(x[running:])
            done_fuel.append(fuel[running:])
            x, fuel = x[:running], fuel[:running]
        k1, u1 = f(x)
        k2, u2 = f(x + 0.5 * dt * k1)
        k3, u3 = f(x + 0.5 * dt * k2)
        k4, u4 = f(x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        # The fuel integral rides along as a seventh RK4 state.
        fuel = fuel + dt / 6 * (u1.norm(dim=1) + 2 * u2.norm(dim=1) + 2 * u3.norm(dim=1) + u4.norm(dim=1))
    done_x.append(x)
    done_fuel.append(fuel)
    inverse = torch.empty_like(order)
    inverse[order] = torch.arange(len(order), device=order.device)
    return torch.cat(done_x[::-1])[inverse], torch.cat(done_fuel[::-1])[inverse]


def rollout_fixed_batch(policy: PolicyNetwork, spec: LanderSpec, x0: torch.Tensor, horizon: torch.Tensor, dt: float):
    """The same rollouts with every one stepped to the longest horizon and pi evaluated as
    ``forward`` does (PolicyNetwork.repeated): the earlier implementation, kept as the
    reference that the tests and benchmarks/training_steps.py compare :func:`rollout` with."""
    lo = torch.as_tensor(spec.control_lower, dtype=x0.dtype, device=x0.device)
    hi = torch.as_tensor(spec.control_upper, dtype=x0.dtype, device=x0.device)
    n = torch.round(horizon / dt).long().clamp_min(1)
    x, x_end = x0, x0
    fuel = torch.zeros(len(x0), dtype=x0.dtype, device=x0.device)

    pi = policy.repeated(x0)

    def f(z):
        u = torch.maximum(torch.minimum(pi(z), hi), lo)
        return torch_dynamics(spec, z, u), u

    for k in range(int(n.max())):
        active = (k < n).to(x0.dtype)
        k1, u1 = f(x)
        k2, u2 = f(x + 0.5 * dt * k1)
        k3, u3 = f(x + 0.5 * dt * k2)
        k4, u4 = f(x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        fuel = fuel + active * dt / 6 * (u1.norm(dim=1) + 2 * u2.norm(dim=1) + 2 * u3.norm(dim=1) + u4.norm(dim=1))
        x_end = torch.where((k + 1 == n)[:, None], x, x_end)
    return x_end, fuel


class RolloutObjective:
    """The closed-loop loss on draws from ``starts`` (see the module docstring)."""

    def __init__(self, spec: LanderSpec, starts: ExpertStarts, settings: RefinementSettings, device=None):
        settings.validate()
        self.spec, self.starts, self.s = spec, starts, settings
        self.device = compute_device(device)
        """Where the rollouts run (the policy must be there too)."""
        self.scale = torch.as_tensor(state_scale(spec, settings), dtype=torch.float32, device=self.device)

    def loss(self, policy: PolicyNetwork, x0, time_to_go, fuel_to_go):
        """(loss, terminal term, relative fuel excess), all scalars."""
        x_end, fuel = rollout(policy, self.spec, x0, time_to_go, self.s.time_step)
        terminal = torch.log1p(((x_end * self.scale) ** 2).sum(dim=1)).mean()
        excess = ((fuel - fuel_to_go) / fuel_to_go.clamp_min(1.0)).mean()
        return terminal + self.s.fuel_weight * excess, terminal, excess

    def sampled_loss(self, policy: PolicyNetwork, count: int, generator: torch.Generator):
        return self.loss(policy, *self.starts.draw(count, generator, self.device))


@dataclasses.dataclass
class RefinementResult:
    policy: PolicyNetwork
    log: list
    """{step, loss, terminal, fuel_excess, mse_normalised} on the validation starts (the
    MSE on the training pairs), at step 0 and every validation_every steps."""
    best_step: int
    seconds: float


def refine_policy(policy: PolicyNetwork, train: ExpertStarts, validation: Optional[ExpertStarts],
                  X: np.ndarray, U: np.ndarray, s: RefinementSettings, progress: bool = True,
                  device=None, terminal=None) -> RefinementResult:
    """Adam on normalised imitation MSE + rollout loss, from the clone's weights, on
    ``device`` ("cpu", the default, or "cuda"; the policy comes back on the CPU).

    ``validation`` (None: the training starts) gives a fixed draw of starts whose rollout
    loss picks the weights that are kept; step 0 (the clone itself) is a candidate, so
    the refinement never returns a policy with a higher loss on that draw than the clone.
    ``terminal``: a controllers.terminal_law.TerminalLaw whose loss joins every step's, or None."""
    s.validate()
    spec = policy.spec
    torch.manual_seed(s.seed)
    gen = torch.Generator().manual_seed(s.seed)
    dev = compute_device(device)
    objective = RolloutObjective(spec, train, s, dev)
    val = validation if validation is not None else train
    x_val = val.draw(s.validation_rollouts, torch.Generator().manual_seed(s.seed + 7), dev)
    Xt = torch.as_tensor(X, dtype=torch.float32, device=dev)
    Ut = torch.as_tensor(U, dtype=torch.float32, device=dev)

    def evaluate(step):
        with torch.no_grad():
            loss, term, excess = objective.loss(policy, *x_val)
            mse = policy.imitation_loss(Xt, Ut)
        return {"step": step, "loss": float(loss), "terminal": float(term), "fuel_excess": float(excess),
                "mse_normalised": float(mse)}

    with torch_threads(s.rollout_threads), on_device(dev, policy):
        opt = torch.optim.Adam(policy.parameters(), lr=s.learning_rate)
        return _refine(policy, objective, x_val, Xt, Ut, opt, evaluate, gen, s, progress, terminal)


def _refine(policy, objective, x_val, Xt, Ut, opt, evaluate, gen, s: RefinementSettings, progress: bool,
            terminal=None):
    terminal_gen = torch.Generator().manual_seed(s.seed + 7919)
    log = [evaluate(0)]
    best = BestWeights(policy, log[0]["loss"], 0)
    deadline = Deadline(s.max_minutes)
    with progress_bar(s.steps, "refinement (closed-loop rollouts)", progress, unit="step") as bar:
        for step in range(1, s.steps + 1):
            j = torch.randint(len(Xt), (min(s.imitation_batch_size, len(Xt)),), generator=gen).to(Xt.device)
            mse = policy.imitation_loss(Xt[j], Ut[j])
            roll, _, _ = objective.sampled_loss(policy, s.batch_size, gen)
            loss = mse + roll
            if terminal is not None:
                loss = loss + terminal.loss(policy, terminal_gen)
            opt.zero_grad()
            loss.backward()
            opt.step()
            if step % s.validation_every == 0 or step == s.steps:
                log.append(evaluate(step))
                best.offer(log[-1]["loss"], step)
                bar.set_postfix(val_rollout=f"{log[-1]['loss']:.3f}", refresh=False)
            bar.update(1)
            if deadline.passed():
                break
    best.restore()
    return RefinementResult(policy, log, best.step, deadline.elapsed())
