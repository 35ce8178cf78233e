"""The neural policy pi_theta(x): MLP n_x -> 100 -> 100 -> n_u, tanh hidden, linear out.

Behavioral cloning, which trains it on expert pairs, is in :mod:`controllers.cloning`.

Input and output normalisation are buffers stored with the weights. With
``pin_equilibrium`` the network's output is shifted so that pi(0) = u_eq (hover)
holds up to floating-point rounding: pi(x) = g(x) - g(0) + u_eq. Without it,
V_dot cannot be <= 0 next to the origin (f(0, pi(0)) != 0).

Files are written with ``torch.save`` of plain tensors and numbers, and read with
``torch.load(weights_only=True)``, which refuses to run code from the file.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Optional

import numpy as np
import torch
from torch import nn

from controllers.files import atomic_torch_save, safe_torch_load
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
        # Kept in files for their format; the pin itself takes u_eq from the spec in float64
        # (hover_thrust_in): a float32 copy of m g = 9.81 N is 9.8100004 N, which in a
        # float64 closed loop leaves 4e-7 m/s^2 of thrust beyond hover and moves the
        # equilibrium off the target.
        self.register_buffer("u_eq", torch.as_tensor(spec.hover_thrust, dtype=torch.float32))
        self._hover = tuple(float(v) for v in spec.hover_thrust)

    @property
    def spec(self) -> LanderSpec:
        return get_spec(self.lander)

    def normalized_output(self, x: torch.Tensor) -> torch.Tensor:
        y = self.net((x - self.x_mean) / self.x_std)
        if self.pin_equilibrium:
            y0 = self.net((-self.x_mean / self.x_std)[None])
            y = y - y0 + ((self.hover_thrust_in(x) - self.u_mean) / self.u_std)[None]
        return y

    def repeated(self, like: torch.Tensor):
        """pi as a function x -> u [N] (unclipped) that evaluates the hover pin's offset
        net(normalised 0) once, for loops that call pi many times with the same weights
        (the RK4 rollouts). Its values and gradients are those of ``forward``: the same
        operations in the same order, with the pin's terms computed ahead."""
        if not self.pin_equilibrium:
            return self.forward
        y0 = self.net((-self.x_mean / self.x_std)[None])
        pin = ((self.hover_thrust_in(like) - self.u_mean) / self.u_std)[None]

        def pi(x: torch.Tensor) -> torch.Tensor:
            y = self.net((x - self.x_mean) / self.x_std)
            return (y - y0 + pin) * self.u_std + self.u_mean

        return pi

    def folded(self, like: torch.Tensor):
        """pi as a function x -> u [N] (unclipped) with the input and output normalisation
        and the hover pin folded into the first and last layers, computed once from the
        weights: a plain MLP of 2 L - 1 operations for loops that call pi many times with
        the same weights (the refinement's RK4 rollouts, whose cost is the number of
        small operations). Differentiable in the weights; it equals ``forward`` up to the
        rounding of the folded products (float32: a few ulps), not bit for bit."""
        linears = [m for m in self.net if isinstance(m, nn.Linear)]
        Ws = [lin.weight for lin in linears]
        bs = [lin.bias for lin in linears]
        inv = 1.0 / self.x_std
        first_W = Ws[0] * inv[None, :]
        first_b = bs[0] - first_W @ self.x_mean
        last_b = bs[-1]
        if self.pin_equilibrium:
            y0 = self.net((-self.x_mean / self.x_std)[None])[0]
            last_b = last_b - y0 + (self.hover_thrust_in(like) - self.u_mean) / self.u_std
        last_W = self.u_std[:, None] * Ws[-1]
        last_b = self.u_std * last_b + self.u_mean
        layers = list(zip([first_W, *Ws[1:-1], last_W], [first_b, *bs[1:-1], last_b]))  # >= 1 hidden layer

        def pi(x: torch.Tensor) -> torch.Tensor:
            h = x
            for i, (W, b) in enumerate(layers):
                h = torch.addmm(b, h, W.T)
                if i < len(layers) - 1:
                    h = torch.tanh(h)
            return h

        return pi

    def jacobian(self, x: torch.Tensor) -> torch.Tensor:
        """d pi / dx at the rows of x [B, n_u, n_x] (N per state unit), computed forward:
        diag(u_std) W_L D_{L-1} ... D_1 W_1 diag(1 / x_std), D_k = 1 - tanh^2 of layer k at
        x. Differentiable in the weights by ordinary backpropagation (no double backward:
        a training loss on the slope costs a few matrix products)."""
        linears = [m for m in self.net if isinstance(m, nn.Linear)]
        h = (x - self.x_mean) / self.x_std
        J = (linears[0].weight / self.x_std[None, :])[None].expand(len(x), -1, -1)
        for k, lin in enumerate(linears):
            if k > 0:
                J = torch.matmul(lin.weight, J)
            if k < len(linears) - 1:
                h = torch.tanh(lin(h))
                J = (1.0 - h * h)[:, :, None] * J
        return self.u_std[None, :, None] * J

    def hover_thrust_in(self, like: torch.Tensor) -> torch.Tensor:
        """u_eq [N] from the spec, in the dtype and on the device of ``like``."""
        return torch.as_tensor(self._hover, dtype=like.dtype, device=like.device)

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
        p = in_dtype(self, torch.float64)
        with torch.no_grad():
            u0 = p(torch.zeros(1, self.spec.num_states, dtype=torch.float64))[0]
        return float((u0 - p.hover_thrust_in(u0)).abs().max())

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
                net64 = in_dtype(self.net, torch.float64)
                y0 = net64(torch.as_tensor(-xm / xs)[None])[0].numpy()
            bs[-1] = bs[-1] - y0 + (np.array(self._hover) - um) / us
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
        atomic_torch_save(payload, Path(path))

    @classmethod
    def load(cls, path: "Path | bytes") -> "PolicyNetwork":
        """From a policy file (its path, or its bytes); no code in the file is executed."""
        payload = safe_torch_load(path, POLICY_FORMAT)
        net = cls(payload["lander"], hidden=payload["hidden"], pin_equilibrium=payload["pin_equilibrium"])
        net.load_state_dict(payload["state_dict"])
        return net


def in_dtype(module: nn.Module, dtype: torch.dtype) -> nn.Module:
    """A copy of ``module`` with its parameters and buffers in ``dtype``; the module
    itself is left as it was (``nn.Module.to`` converts in place)."""
    return copy.deepcopy(module).to(dtype)
