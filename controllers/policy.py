"""The neural policy pi_theta(x): MLP n_x -> 100 -> 100 -> n_u, tanh hidden, linear out.

Input and output normalisation are buffers stored with the weights. With
``pin_equilibrium`` the network's output is shifted so that pi(0) = u_eq (hover)
holds up to floating-point rounding: pi(x) = g(x) - g(0) + u_eq. Without it,
V_dot cannot be <= 0 next to the origin (f(0, pi(0)) != 0).

Files are written with ``torch.save`` of plain tensors and numbers, and read with
``torch.load(weights_only=True)``, which refuses to run code from the file.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
import time
from pathlib import Path
from typing import Optional

import numpy as np
import torch
from torch import nn

from landers.spec import LanderSpec, get_spec

POLICY_FORMAT = "pinpoint-policy-v1"


class PolicyNetwork(nn.Module):
    """pi(x) in physical units: x [B, n_x] in state units -> u [B, n_u] in N (unclipped)."""

    def __init__(self, lander: str, hidden=(100, 100), x_mean=None, x_std=None, u_mean=None, u_std=None,
                 pin_equilibrium: bool = True):
        super().__init__()
        spec = get_spec(lander)
        self.lander = spec.name
        self.hidden = tuple(int(h) for h in hidden)
        self.pin_equilibrium = bool(pin_equilibrium)
        n, m = spec.num_states, spec.num_controls
        sizes = [n, *self.hidden, m]
        layers = []
        for i in range(len(sizes) - 1):
            layers.append(nn.Linear(sizes[i], sizes[i + 1]))
            if i < len(sizes) - 2:
                layers.append(nn.Tanh())
        self.net = nn.Sequential(*layers)

        def buf(v, size, default):
            t = torch.as_tensor(np.full(size, default) if v is None else np.asarray(v, float), dtype=torch.float32)
            return t.reshape(size)

        self.register_buffer("x_mean", buf(x_mean, n, 0.0))
        self.register_buffer("x_std", buf(x_std, n, 1.0))
        self.register_buffer("u_mean", buf(u_mean, m, 0.0))
        self.register_buffer("u_std", buf(u_std, m, 1.0))
        self.register_buffer("u_eq", torch.as_tensor(spec.hover_thrust, dtype=torch.float32))

    @property
    def spec(self) -> LanderSpec:
        return get_spec(self.lander)

    def normalized_output(self, x: torch.Tensor) -> torch.Tensor:
        y = self.net((x - self.x_mean) / self.x_std)
        if self.pin_equilibrium:
            y0 = self.net((-self.x_mean / self.x_std)[None])
            y = y - y0 + ((self.u_eq - self.u_mean) / self.u_std)[None]
        return y

    def imitation_loss(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Mean squared error to the expert's controls u [N] in normalised output units
        (what cloning, the refinement and the co-training minimise)."""
        return torch.mean((self.normalized_output(x) - (u - self.u_mean) / self.u_std) ** 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.normalized_output(x) * self.u_std + self.u_mean

    def clipped(self, x: torch.Tensor) -> torch.Tensor:
        """pi(x) saturated to the thrust bounds (what the plant receives)."""
        spec = self.spec
        lo = torch.as_tensor(spec.control_lower, dtype=x.dtype, device=x.device)
        hi = torch.as_tensor(spec.control_upper, dtype=x.dtype, device=x.device)
        return torch.clamp(self.forward(x), lo, hi)

    def equilibrium_error(self) -> float:
        """|pi(0) - u_eq| (inf-norm, N), evaluated in float64."""
        p = copy.deepcopy(self).to(torch.float64)
        with torch.no_grad():
            u0 = p(torch.zeros(1, self.spec.num_states, dtype=torch.float64))[0]
        return float((u0 - p.u_eq).abs().max())

    def affine_layers(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(W, b) of each layer in float64 with normalisation and the hover pin folded in,
        so that the plain MLP (tanh hidden, linear output) equals ``forward``."""
        linears = [m for m in self.net if isinstance(m, nn.Linear)]
        Ws = [l.weight.detach().double().cpu().numpy().copy() for l in linears]
        bs = [l.bias.detach().double().cpu().numpy().copy() for l in linears]
        xm, xs = self.x_mean.double().cpu().numpy(), self.x_std.double().cpu().numpy()
        um, us = self.u_mean.double().cpu().numpy(), self.u_std.double().cpu().numpy()
        if self.pin_equilibrium:
            with torch.no_grad():
                net64 = copy.deepcopy(self.net).to(torch.float64)  # Module.to works in place
                y0 = net64(torch.as_tensor(-xm / xs)[None])[0].numpy()
            bs[-1] = bs[-1] - y0 + (self.u_eq.double().cpu().numpy() - um) / us
        bs[0] = bs[0] - Ws[0] @ (xm / xs)
        Ws[0] = Ws[0] / xs[None, :]
        Ws[-1] = us[:, None] * Ws[-1]
        bs[-1] = us * bs[-1] + um
        return list(zip(Ws, bs))

    # ------------------------------------------------------------------ files
    def save(self, path: Path, extra: Optional[dict] = None) -> None:
        payload = {
            "format": POLICY_FORMAT,
            "lander": self.lander,
            "hidden": list(self.hidden),
            "pin_equilibrium": self.pin_equilibrium,
            "state_dict": {k: v.detach().cpu() for k, v in self.state_dict().items()},
            "extra": extra or {},
        }
        _atomic_torch_save(payload, Path(path))

    @classmethod
    def load(cls, path: Path) -> "PolicyNetwork":
        payload = _safe_torch_load(path, POLICY_FORMAT)
        net = cls(payload["lander"], hidden=payload["hidden"], pin_equilibrium=payload["pin_equilibrium"])
        net.load_state_dict(payload["state_dict"])
        return net


def _atomic_torch_save(payload: dict, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def _safe_torch_load(path: Path, expected_format: str) -> dict:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no model file at {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # pickle.UnpicklingError for files with code in them
        raise ValueError(f"{path} is not a safe Pinpoint model file ({type(err).__name__}); refusing to load it") from err
    if not isinstance(payload, dict) or payload.get("format") != expected_format:
        raise ValueError(f"{path} is not a {expected_format} file")
    return payload


# ----------------------------------------------------------------------------- cloning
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


@dataclasses.dataclass
class ImitationResult:
    policy: PolicyNetwork
    train_loss: list
    validation_loss: list
    best_epoch: int
    seconds: float


def normalisation(X: np.ndarray, U: np.ndarray):
    xs = X.std(0)
    us = U.std(0)
    return X.mean(0), np.where(xs > 1e-8, xs, 1.0), U.mean(0), np.where(us > 1e-8, us, 1.0)


def train_policy(lander: str, X: np.ndarray, U: np.ndarray, Xv: np.ndarray, Uv: np.ndarray,
                 settings: Optional[ImitationSettings] = None, progress: bool = True) -> ImitationResult:
    """Behavioral cloning on (X, U) with early stopping on (Xv, Uv)."""
    s = settings or ImitationSettings()
    if len(X) == 0:
        raise ValueError("train_policy: the training split has no pairs; generate more trajectories")
    torch.manual_seed(s.seed)
    gen = torch.Generator().manual_seed(s.seed)
    policy = PolicyNetwork(lander, s.hidden, *normalisation(X, U), pin_equilibrium=s.pin_equilibrium)
    Xt, Ut = torch.as_tensor(X, dtype=torch.float32), torch.as_tensor(U, dtype=torch.float32)
    if len(Xv) == 0:  # tiny datasets: validate on the training pairs, and say so in the log
        Xv, Uv = X, U
    Xvt, Uvt = torch.as_tensor(Xv, dtype=torch.float32), torch.as_tensor(Uv, dtype=torch.float32)
    opt = torch.optim.Adam(policy.parameters(), lr=s.learning_rate)
    best, best_state, best_epoch, stale = math.inf, None, 0, 0
    train_hist, val_hist = [], []
    start = time.perf_counter()
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=s.max_epochs, desc="behavioral cloning", unit="epoch")
    for epoch in range(s.max_epochs):
        perm = torch.randperm(len(Xt), generator=gen)
        total = 0.0
        for i in range(0, len(Xt), s.batch_size):
            idx = perm[i:i + s.batch_size]
            loss = policy.imitation_loss(Xt[idx], Ut[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        train_hist.append(total / len(Xt))
        with torch.no_grad():
            val = float(torch.mean((policy(Xvt) - Uvt) ** 2))
        val_hist.append(val)
        if val < best:
            best, best_epoch, stale = val, epoch, 0
            best_state = {k: v.clone() for k, v in policy.state_dict().items()}
        else:
            stale += 1
        if bar is not None:
            bar.update(1)
            bar.set_postfix(val_mse=f"{val:.4f}", refresh=False)
        if stale >= s.patience or (time.perf_counter() - start) > 60 * s.max_minutes:
            break
    if bar is not None:
        bar.close()
    policy.load_state_dict(best_state)
    return ImitationResult(policy, train_hist, val_hist, best_epoch, time.perf_counter() - start)


def policy_mse(policy: PolicyNetwork, X: np.ndarray, U: np.ndarray) -> float:
    """Open-loop test error: mean over pairs and axes of (pi(x) - u*)^2 [N^2]."""
    if len(X) == 0:
        return float("nan")
    p = copy.deepcopy(policy).to(torch.float64)
    with torch.no_grad():
        out = p(torch.as_tensor(X, dtype=torch.float64)).numpy()
    return float(np.mean((out - U) ** 2))
