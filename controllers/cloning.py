"""Behavioral cloning of the expert: the policy network fitted to expert (state, control)
pairs by mean squared error on normalised controls (Adam, early stopping; paper
section 3.2, the authors' learning rate, batch size and patience as defaults)."""

from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np
import torch

from controllers.policy import PolicyNetwork, in_dtype
from controllers.training_loop import BestWeights, Deadline, compute_device, on_device, progress_bar
from landers.errors import InputError, raise_first_bad


@dataclasses.dataclass
class ImitationSettings:
    """Behavioral cloning of the expert (MSE on normalised controls, Adam)."""

    hidden: tuple = (100, 100)
    """Hidden layer widths (the paper: 100, 100)."""
    learning_rate: float = 1e-3
    """Adam step size (authors: 1e-3)."""
    batch_size: int = 100
    """Mini-batch size (authors: 100)."""
    max_epochs: int = 200
    """Upper bound on epochs."""
    patience: int = 25
    """Early stopping: epochs without validation improvement (authors: 25)."""
    pin_equilibrium: bool = True
    """Enforce pi(0) = u_eq exactly (beyond the paper)."""
    symmetry_augmentation: bool = True
    """Add the lander's symmetry images (LanderSpec.symmetries) of the train and validation
    pairs: 8x for the point mass, 2x for the rigid body (beyond the paper). The study uses
    the augmented pairs for cloning, NNLF step 1 and the constrained stage; the test split
    is never augmented."""
    seed: int = 0
    max_minutes: float = 30.0
    """Wall-clock cap on training [min]; the best validation checkpoint is kept."""

    def validate(self) -> None:
        """Raises InputError naming the first bad field."""
        checks = [
            ("hidden", len(self.hidden) >= 1 and all(int(h) >= 1 for h in self.hidden), "must be positive widths"),
            ("learning_rate", self.learning_rate > 0, "must be > 0"),
            ("batch_size", self.batch_size >= 1, "must be >= 1"),
            ("max_epochs", self.max_epochs >= 1, "must be >= 1"),
            ("patience", self.patience >= 1, "must be >= 1"),
            ("max_minutes", self.max_minutes > 0, "must be > 0"),
        ]
        raise_first_bad("imitation", self, checks)


@dataclasses.dataclass
class ImitationResult:
    """What cloning returns: the policy at its best validation epoch and the loss history."""

    policy: PolicyNetwork
    train_loss: list
    """Mean normalised imitation loss per epoch [-]."""
    validation_loss: list
    """Validation MSE per epoch [N^2]."""
    best_epoch: int
    seconds: float


def normalisation(X: np.ndarray, U: np.ndarray):
    """(x mean, x std, u mean, u std) of the pairs; a constant column gets std 1."""
    xs = X.std(0)
    us = U.std(0)
    return X.mean(0), np.where(xs > 1e-8, xs, 1.0), U.mean(0), np.where(us > 1e-8, us, 1.0)


def train_policy(lander: str, X: np.ndarray, U: np.ndarray, Xv: np.ndarray, Uv: np.ndarray,
                 settings: Optional[ImitationSettings] = None, progress: bool = True,
                 device=None, terminal=None) -> ImitationResult:
    """Behavioral cloning on (X, U) with early stopping on (Xv, Uv).

    Args:
        lander: 'point-mass' or 'rigid-body'.
        X, U: training states [P, n_x] (state units) and expert controls [P, n_u] (N).
        Xv, Uv: validation pairs; when empty, the training pairs stand in for them.
        settings: ImitationSettings (defaults: the authors').
        progress: draw a progress bar.
        device: where the epochs run ("cpu", the default, or "cuda"); the returned
            policy is on the CPU either way, and the batches are drawn on the CPU, so
            both devices see the same batches.
        terminal: a controllers.terminal_law.TerminalLaw whose loss joins every step's
            (its states drawn from their own seeded generator), or None.
    """
    s = settings or ImitationSettings()
    s.validate()
    if len(X) == 0:
        raise InputError("train_policy: the training split has no pairs; generate more trajectories")
    torch.manual_seed(s.seed)
    gen = torch.Generator().manual_seed(s.seed)
    terminal_gen = torch.Generator().manual_seed(s.seed + 7919)
    policy = PolicyNetwork(lander, s.hidden, *normalisation(X, U), pin_equilibrium=s.pin_equilibrium)
    dev = compute_device(device)
    Xt = torch.as_tensor(X, dtype=torch.float32, device=dev)
    Ut = torch.as_tensor(U, dtype=torch.float32, device=dev)
    if len(Xv) == 0:  # tiny datasets: validate on the training pairs
        Xv, Uv = X, U
    Xvt = torch.as_tensor(Xv, dtype=torch.float32, device=dev)
    Uvt = torch.as_tensor(Uv, dtype=torch.float32, device=dev)
    with on_device(dev, policy):
        # One fused kernel per step for all the weights: a cloning step is small enough
        # (1,000 pairs through 100-wide layers) that Adam's per-tensor updates weigh.
        opt = torch.optim.Adam(policy.parameters(), lr=s.learning_rate, fused=True)
        best = BestWeights(policy)
        stale = 0
        train_hist, val_hist = [], []
        deadline = Deadline(s.max_minutes)
        with progress_bar(s.max_epochs, "behavioral cloning", progress, unit="epoch") as bar:
            for epoch in range(s.max_epochs):
                perm = torch.randperm(len(Xt), generator=gen).to(dev)
                total = 0.0
                for i in range(0, len(Xt), s.batch_size):
                    idx = perm[i:i + s.batch_size]
                    loss = policy.imitation_loss(Xt[idx], Ut[idx])
                    if terminal is not None:
                        loss = loss + terminal.loss(policy, terminal_gen)
                    opt.zero_grad()
                    loss.backward()
                    opt.step()
                    total += float(loss.detach()) * len(idx)
                train_hist.append(total / len(Xt))
                with torch.no_grad():
                    val = float(torch.mean((policy(Xvt) - Uvt) ** 2))
                val_hist.append(val)
                stale = 0 if best.offer(val, epoch) else stale + 1
                bar.update(1)
                bar.set_postfix(val_mse=f"{val:.4f}", refresh=False)
                if stale >= s.patience or deadline.passed():
                    break
        best.restore()
    if not np.isfinite(best.score):
        raise FloatingPointError(f"behavioral cloning diverged: validation MSE {val_hist[-1]} after "
                                 f"{len(val_hist)} epochs; lower imitation.learning_rate")
    return ImitationResult(policy, train_hist, val_hist, best.step, deadline.elapsed())


def policy_mse(policy: PolicyNetwork, X: np.ndarray, U: np.ndarray) -> float:
    """Open-loop test error: mean over pairs and axes of (pi(x) - u*)^2 [N^2]."""
    if len(X) == 0:
        return float("nan")
    p = in_dtype(policy, torch.float64)
    with torch.no_grad():  # a copy: the pairs are a read-only memory map, which torch wraps only with a warning
        out = p(torch.from_numpy(np.array(X, dtype=np.float64))).numpy()
    return float(np.mean((out - U) ** 2))
