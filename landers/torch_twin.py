"""Batched torch twin of the lander dynamics, for training and certificates."""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch

from landers.spec import LanderSpec


def torch_dynamics(spec: LanderSpec, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """f(x, u) for a batch: x [B, 6], u [B, n_u] -> x_dot [B, 6].

    Calls the same equations as the Drake system (landers.dynamics) on tensor columns.
    When those equations are affine in (x, u) (the point mass), f = [x u] M^T + c with M
    and c read exactly off them once, symbolically (:func:`affine_form`): two operations
    per call instead of one per term, which is what the training's many small rollout
    steps pay for; the values equal the column-wise ones up to rounding (u / m against
    u * (1 / m)).
    """
    if x.shape[-1] != spec.num_states or u.shape[-1] != spec.num_controls:
        raise ValueError(
            f"{spec.name}: expected x[..., {spec.num_states}] and u[..., {spec.num_controls}],"
            f" got {tuple(x.shape)} and {tuple(u.shape)}"
        )
    form = _affine_tensors(spec, x.dtype, x.device)
    if form is not None:
        Mt, c = form
        xu = torch.cat([x, u], dim=-1)
        return torch.addmm(c, xu, Mt) if xu.dim() == 2 else xu @ Mt + c
    return columnwise_dynamics(spec, x, u)


def columnwise_dynamics(spec: LanderSpec, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """f(x, u) from the equations applied to x's and u's columns (any lander)."""
    cols = spec.derivatives(list(x.unbind(-1)), list(u.unbind(-1)), spec.parameters, torch)
    cols = [c if torch.is_tensor(c) else torch.full_like(x[..., 0], float(c)) for c in cols]
    return torch.stack(cols, dim=-1)


def affine_form(spec: LanderSpec) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """(M [n, n + m], c [n]) with f(x, u) = M [x; u] + c exactly, or None when the lander's
    equations are not affine (the rigid body's sin and cos). Decided by evaluating
    ``spec.derivatives`` on Drake symbolic variables: every derivative must be a
    polynomial of total degree <= 1."""
    key = _lander_key(spec)
    if key not in _FORMS:
        _FORMS[key] = _symbolic_affine_form(spec)
    return _FORMS[key]


_FORMS: dict = {}


def _lander_key(spec: LanderSpec) -> tuple:
    """The equations and their parameters' values, hashable (the specs and the parameter
    dataclasses are not). Taken on every torch_dynamics call, so a flat read of the
    fields, not dataclasses.asdict's deep copy."""
    return (spec.derivatives, type(spec.parameters), tuple(vars(spec.parameters).items()))


def _symbolic_affine_form(spec: LanderSpec):
    from pydrake import symbolic as sym

    n, m = spec.num_states, spec.num_controls
    xs = [sym.Variable(f"x{i}") for i in range(n)]
    us = [sym.Variable(f"u{i}") for i in range(m)]
    exprs = [e if isinstance(e, sym.Expression) else sym.Expression(e)
             for e in spec.derivatives(xs, us, spec.parameters, sym)]
    variables = sym.Variables(xs + us)
    for e in exprs:
        if not e.is_polynomial() or sym.Polynomial(e, variables).TotalDegree() > 1:
            return None
    M, c = sym.DecomposeAffineExpressions(exprs, xs + us)
    return np.asarray(M, float), np.asarray(c, float)


_TENSORS: dict = {}


def _affine_tensors(spec: LanderSpec, dtype: torch.dtype, device: torch.device):
    """(M^T, c) as tensors of ``dtype`` on ``device`` (cached), or None (not affine)."""
    key = (_lander_key(spec), dtype, device)
    if key not in _TENSORS:
        form = affine_form(spec)
        _TENSORS[key] = None if form is None else (
            torch.as_tensor(form[0].T.copy(), dtype=dtype, device=device),
            torch.as_tensor(form[1], dtype=dtype, device=device))
    return _TENSORS[key]
