"""Lyapunov candidates and their time derivative along the lander dynamics.

V_dot(x, u) = grad V(x) . f(x, u) with f the lander's torch twin (the same equations
as the Drake system). Both candidates return V and V_dot for a batch together, by
forward-mode propagation of the tangent f through the network (one pass, differentiable
with respect to the weights and the states).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Optional

import numpy as np
import torch
from torch import nn

from controllers.files import atomic_torch_save, safe_torch_load
from controllers.policy import in_dtype
from controllers.training_loop import compute_device, module_device
from landers.spec import LanderSpec
from landers.torch_twin import torch_dynamics

NNLF_FORMAT = "pinpoint-nnlf-v1"


class QuadraticLyapunov(nn.Module):
    """V(x) = x^T P x with P > 0 (default P = I / 2, the paper's V = x^T x / 2)."""

    def __init__(self, P: Optional[np.ndarray] = None, num_states: int = 6):
        super().__init__()
        P = 0.5 * np.eye(num_states) if P is None else np.asarray(P, float)
        if P.shape != (num_states, num_states) or not np.allclose(P, P.T):
            raise ValueError("QuadraticLyapunov: P must be a symmetric n_x x n_x matrix")
        if np.linalg.eigvalsh(P).min() <= 0:
            raise ValueError("QuadraticLyapunov: P must be positive definite")
        self.register_buffer("P", torch.as_tensor(P, dtype=torch.float64))

    def value_and_derivative(self, x: torch.Tensor, xdot: torch.Tensor):
        P = self.P.to(x.dtype)
        Px = x @ P
        return (Px * x).sum(-1), 2.0 * (Px * xdot).sum(-1)

    def forward(self, x):
        P = self.P.to(x.dtype)
        return ((x @ P) * x).sum(-1)


class PolynomialLyapunov(nn.Module):
    """V(x) = y(x)^T M y(x) with y = [x; x_i x_j for i <= j] and M > 0: a quartic, a sum
    of squares by construction (Gram matrix M), V(0) = 0 and V > 0 elsewhere. Its
    quadratic part is x^T M[:n, :n] x. Made by an SOS program
    (certification.verification.candidates.sos_quartic)."""

    def __init__(self, M: np.ndarray, num_states: int = 6):
        super().__init__()
        n = int(num_states)
        pairs = [(i, j) for i in range(n) for j in range(i, n)]
        M = np.asarray(M, float)
        if M.shape != (n + len(pairs),) * 2 or not np.allclose(M, M.T):
            raise ValueError(f"PolynomialLyapunov: M must be a symmetric {n + len(pairs)} x {n + len(pairs)} matrix")
        if np.linalg.eigvalsh(M).min() <= 0:
            raise ValueError("PolynomialLyapunov: M must be positive definite")
        self.num_states = n
        self.register_buffer("M", torch.as_tensor(M, dtype=torch.float64))
        self.register_buffer("I", torch.tensor([i for i, _ in pairs]))
        self.register_buffer("J", torch.tensor([j for _, j in pairs]))

    @property
    def P(self) -> torch.Tensor:
        """The quadratic part's matrix, M[:n, :n]."""
        return self.M[:self.num_states, :self.num_states]

    def lift(self, x: torch.Tensor) -> torch.Tensor:
        """y(x) = [x; x_i x_j] [B, n + n (n + 1) / 2]."""
        return torch.cat([x, x[:, self.I] * x[:, self.J]], -1)

    def value_and_derivative(self, x: torch.Tensor, xdot: torch.Tensor):
        M = self.M.to(x.dtype)
        y = self.lift(x)
        ydot = torch.cat([xdot, xdot[:, self.I] * x[:, self.J] + x[:, self.I] * xdot[:, self.J]], -1)
        My = y @ M
        return (My * y).sum(-1), 2.0 * (My * ydot).sum(-1)

    def forward(self, x):
        y = self.lift(x)
        return ((y @ self.M.to(x.dtype)) * y).sum(-1)


class NeuralLyapunov(nn.Module):
    """Richards, Berkenkamp & Krause (2018) Lyapunov network: V(x) = v(x)^T v(x).

    v = tanh layers without biases, widths ``layers`` (default 6 -> 100 -> 200 -> 300),
    each weight W_l = [G_l1^T G_l1 + eps I ; G_l2] with G_l1 in R^{q_l x n_{l-1}},
    q_l = ceil((n_{l-1} + 1) / 2). Since each W_l has full column rank and tanh is
    injective with tanh(0) = 0, v(x) = 0 only at x = 0: V(0) = 0 and V > 0 elsewhere by
    construction. The input is scaled by the fixed positive diagonal ``input_scale``
    (1 / the initial-condition box half-widths by default), which keeps both properties.
    """

    def __init__(self, num_states: int = 6, layers=(100, 200, 300), eps: float = 1e-3,
                 input_scale: Optional[np.ndarray] = None, seed: int = 0):
        super().__init__()
        widths = [int(num_states), *[int(w) for w in layers]]
        for a, b in zip(widths, widths[1:]):
            if b < a:
                raise ValueError(f"NeuralLyapunov: layer widths must not shrink, got {widths}")
        self.widths = widths
        self.eps = float(eps)
        gen = torch.Generator().manual_seed(seed)
        self.G1 = nn.ParameterList()
        self.G2 = nn.ParameterList()
        for n_in, n_out in zip(widths, widths[1:]):
            q = math.ceil((n_in + 1) / 2)
            scale = 1.0 / math.sqrt(n_in)
            self.G1.append(nn.Parameter(torch.randn(q, n_in, generator=gen) * scale))
            self.G2.append(nn.Parameter(torch.randn(n_out - n_in, n_in, generator=gen) * scale))
        s = np.ones(num_states) if input_scale is None else np.asarray(input_scale, float)
        if s.shape != (num_states,) or np.any(s <= 0):
            raise ValueError("NeuralLyapunov: input_scale must be n_x positive numbers")
        self.register_buffer("input_scale", torch.as_tensor(s, dtype=torch.float32))

    def weights(self):
        for G1, G2 in zip(self.G1, self.G2):
            eye = torch.eye(G1.shape[1], dtype=G1.dtype, device=G1.device)
            yield torch.cat([G1.T @ G1 + self.eps * eye, G2], dim=0)

    def local_quadratic(self, dtype=torch.float64) -> torch.Tensor:
        """Q with V(x) = x^T Q x + O(|x|^4) at the target: Q = M^T M, M = W_L ... W_1 diag(s)
        (tanh(z) = z + O(z^3), no biases). Differentiable in the weights; Q > 0."""
        M = torch.diag(self.input_scale.to(dtype))
        for W in self.weights():
            M = W.to(dtype) @ M
        return M.T @ M

    def value_and_derivative(self, x: torch.Tensor, xdot: torch.Tensor):
        """(V [B], V_dot [B]) for states x [B, n] and their time derivatives xdot [B, n]."""
        s = self.input_scale.to(x.dtype)
        h, dh = x * s, xdot * s
        for W in self.weights():
            W = W.to(x.dtype)
            h = torch.tanh(h @ W.T)
            dh = (1.0 - h * h) * (dh @ W.T)
        return (h * h).sum(-1), 2.0 * (h * dh).sum(-1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s = self.input_scale.to(x.dtype)
        h = x * s
        for W in self.weights():
            h = torch.tanh(h @ W.to(x.dtype).T)
        return (h * h).sum(-1)

    def save(self, path: Path, extra: Optional[dict] = None) -> None:
        atomic_torch_save({
            "format": NNLF_FORMAT, "widths": self.widths, "eps": self.eps,
            "state_dict": {k: v.detach().cpu() for k, v in self.state_dict().items()},
            "extra": extra or {},
        }, Path(path))

    @classmethod
    def load(cls, path: Path) -> "NeuralLyapunov":
        payload = safe_torch_load(path, NNLF_FORMAT)
        w = payload["widths"]
        net = cls(w[0], w[1:], payload["eps"])
        net.load_state_dict(payload["state_dict"])
        return net


def closed_loop_jacobian(policy, spec: LanderSpec, create_graph: bool = False) -> torch.Tensor:
    """A = d f(x, pi(x)) / dx at the target, float64 (the policy is unsaturated there:
    pi(0) = u_eq lies inside the thrust bounds). Differentiable in the policy's weights
    with ``create_graph``. On the policy's device."""
    x0 = torch.zeros(spec.num_states, dtype=torch.float64, device=module_device(policy))

    def f(x):
        xb = x[None]
        return torch_dynamics(spec, xb, _forward64(policy, xb))[0]

    return torch.autograd.functional.jacobian(f, x0, create_graph=create_graph)


def _forward64(policy, x: torch.Tensor) -> torch.Tensor:
    """pi(x) evaluated in float64 without converting the module in place."""
    from torch.func import functional_call

    params = {k: v.double() for k, v in policy.named_parameters()}
    buffers = {k: v.double() for k, v in policy.named_buffers()}
    return functional_call(policy, {**params, **buffers}, (x,))


def growth_rates(Q: torch.Tensor, A: torch.Tensor):
    """(rates, R, L) for V = x^T Q x along x_dot = A x: Q = L L^T, and the eigenvalues
    ``rates`` (ascending) and eigenvectors R of L^-1 (Q A + A^T Q) L^-T. In z = R^T L^T x,
    V = |z|^2 and V_dot = sum_k rates_k z_k^2, so V_dot <= rates[-1] V."""
    L = torch.linalg.cholesky(0.5 * (Q + Q.T))
    S = Q @ A + A.T @ Q
    K = torch.linalg.solve_triangular(L, torch.linalg.solve_triangular(L, S, upper=False).T, upper=False)
    rates, R = torch.linalg.eigh(0.5 * (K + K.T))
    return rates, R, L


def local_growth_rate(V: "NeuralLyapunov", policy, spec: LanderSpec, create_graph: bool = False,
                      jacobian: Optional[torch.Tensor] = None) -> torch.Tensor:
    """gamma [1/s], the least number with V_dot <= gamma V along the closed loop's
    linearisation at the target: the largest eigenvalue of Q^(-1/2) (Q A + A^T Q) Q^(-1/2)
    with Q = V.local_quadratic() and A = closed_loop_jacobian (or ``jacobian`` when given,
    e.g. detached so that no gradient reaches the policy). gamma < 0 proves V_dot < 0 in
    a neighbourhood of the target (Lyapunov's indirect method); gamma >= 2 max Re eig(A)
    for any Q, so a slow closed-loop mode bounds how negative it can be."""
    A = closed_loop_jacobian(policy, spec, create_graph=create_graph) if jacobian is None else jacobian
    return growth_rates(V.local_quadratic(), A)[0][-1]


def default_input_scale(spec: LanderSpec) -> np.ndarray:
    return 2.0 / (spec.box_upper - spec.box_lower)


def vdot(candidate: nn.Module, spec: LanderSpec, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """V_dot(x, u) = grad V . f(x, u) for a batch (u is used as given; clip it first)."""
    _, d = candidate.value_and_derivative(x, torch_dynamics(spec, x, u))
    return d


def vdot_policy(candidate: nn.Module, policy, x: torch.Tensor) -> torch.Tensor:
    """V_dot under the saturated policy, u = clip(pi(x))."""
    return vdot(candidate, policy.spec, x, policy.clipped(x))


NEAR_TARGET = 1e-3
"""Below this distance from the target, in initial-box half-widths (max norm),
closed_loop_field integrates the field's derivative instead of evaluating it directly."""

_GAUSS_NODES = np.array([0.0694318442029737, 0.3300094782075719, 0.6699905217924281, 0.9305681557970263])
_GAUSS_WEIGHTS = np.array([0.1739274225843399, 0.3260725774156601, 0.3260725774156601, 0.1739274225843399])


def closed_loop_field(policy, x: torch.Tensor) -> torch.Tensor:
    """F(x) = f(x, clip(pi(x))) for a batch, accurate near the target too.

    Evaluated directly, F loses its relative precision as x -> 0: pi(x) - u_eq and thrust
    minus gravity are differences of numbers near u_eq, so their rounding error stays
    ~1e-15 N while F shrinks with |x|. For a stiff loop, V_dot = grad V . F is itself a
    small difference of large terms, and in float64 its sign is lost below |x| ~ 1e-10
    box half-widths (README). Within NEAR_TARGET of the target, F is therefore computed as
    F(0) + int_0^1 DF(t x) x dt, the integral by 4-point Gauss-Legendre quadrature of
    forward-mode directional derivatives, which carry no such cancellation; there F is
    smooth (the thrust is not saturated at hover) and the quadrature error is below
    1e-20 of |F|."""
    from torch.func import jvp

    spec = policy.spec

    def field(z):
        return torch_dynamics(spec, z, policy.clipped(z))

    out = field(x)
    scale = torch.as_tensor(np.maximum(np.abs(spec.box_lower), np.abs(spec.box_upper)), dtype=x.dtype,
                            device=x.device)
    near = (x.abs() / scale).amax(-1) < NEAR_TARGET
    if bool(near.any()):
        xn = x[near]
        acc = field(torch.zeros_like(xn[:1])).expand_as(xn).clone()
        for t, w in zip(_GAUSS_NODES, _GAUSS_WEIGHTS):
            acc = acc + float(w) * jvp(field, (float(t) * xn,), (xn,))[1]
        out = out.clone()
        out[near] = acc
    return out


EVALUATION_CHUNK = 4096
"""States per batch when V_dot is only evaluated, on the CPU (validation, mining, the
sampled certificates): [chunk, 300] layers stay in cache, where one batch of 20,000 states
or more streams hundreds of MB through memory on every operation. The values are the
same, row by row, except in batched_vdot near the target, where closed_loop_field's
batched derivatives round differently with the batch's make-up (to 1e-14 relative;
tested)."""

GPU_EVALUATION_BATCH = 65536
"""States per batch for batched_vdot on a GPU, where large batches fill the device."""


def batched_vdot(candidate, spec, X: np.ndarray, U: Optional[np.ndarray] = None, policy=None,
                 batch: Optional[int] = None, dtype=torch.float64, device=None) -> np.ndarray:
    """V_dot over a large array in batches, float64 by default, no gradients; the
    candidate and the policy are evaluated on copies in ``dtype`` (the modules keep theirs),
    and the closed loop's field by closed_loop_field, accurate near the target.

    Args:
        candidate: a Lyapunov candidate (value_and_derivative).
        spec: the lander.
        X: states [P, n_x]; U: their controls [P, n_u] (N), or None with ``policy``.
        policy: u = clip(pi(x)) when given.
        batch: states per batch (default: EVALUATION_CHUNK on the CPU,
            GPU_EVALUATION_BATCH on a GPU); away from the target the values do not
            depend on it, near it only in the last bits (see EVALUATION_CHUNK).
        device: where the batches run ("cpu", the default, or "cuda"); the copies are
            made there, the modules given stay where they are.
    """
    dev = compute_device(device)
    if batch is None:
        batch = EVALUATION_CHUNK if dev.type == "cpu" else GPU_EVALUATION_BATCH
    cand = in_dtype(candidate, dtype).to(dev)
    pol = in_dtype(policy, dtype).to(dev) if policy is not None else None
    out = []
    with torch.no_grad():
        for i in range(0, len(X), batch):
            # A copy: X may be a read-only memory map (the pairs store), which torch
            # refuses to wrap without a warning.
            x = torch.as_tensor(np.array(X[i:i + batch]), dtype=dtype, device=dev)
            if pol is not None:  # the closed loop, accurate near the target (closed_loop_field)
                out.append(cand.value_and_derivative(x, closed_loop_field(pol, x))[1].cpu().numpy())
            else:
                u = torch.as_tensor(np.array(U[i:i + batch]), dtype=dtype, device=dev)
                out.append(vdot(cand, spec, x, u).cpu().numpy())
    return np.concatenate(out) if out else np.zeros(0)
