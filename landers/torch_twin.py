"""Batched torch twin of the lander dynamics, for training and certificates."""

from __future__ import annotations

import torch

from landers.spec import LanderSpec


def torch_dynamics(spec: LanderSpec, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """f(x, u) for a batch: x [B, 6], u [B, n_u] -> x_dot [B, 6].

    Calls the same equations as the Drake system (landers.dynamics) on tensor columns.
    """
    if x.shape[-1] != spec.num_states or u.shape[-1] != spec.num_controls:
        raise ValueError(
            f"{spec.name}: expected x[..., {spec.num_states}] and u[..., {spec.num_controls}],"
            f" got {tuple(x.shape)} and {tuple(u.shape)}"
        )
    cols = spec.derivatives(list(x.unbind(-1)), list(u.unbind(-1)), spec.parameters, torch)
    cols = [c if torch.is_tensor(c) else torch.full_like(x[..., 0], float(c)) for c in cols]
    return torch.stack(cols, dim=-1)
