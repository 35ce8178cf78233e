"""Funnels of quadratic candidates proved from the closed loop's Jacobian (the mean-value
form), with a decay rate and a time bound into the landing tolerances.

The closed loop F(x) = f(x, clip(pi(x))) is Lipschitz. By Clarke's mean-value theorem,
F(x) - F(0) = J_bar x with J_bar in the convex hull of F's generalised Jacobians on the
segment [0, x]. Take V = x^T S x and E_c = {V <= c}, which is convex, so the segment lies
in E_c. Cover E_c with boxes; over each box b an interval matrix [Jc_b -+ Jr_b] holds
every generalised Jacobian of F there:

- the policy's Jacobian W_L D_{L-1} W_{L-1} ... D_1 W_1, each D_k the tanh slopes over
  the box's sound pre-activation bounds (affine forms, :mod:`.enclosures`), multiplied in
  midpoint-radius interval arithmetic;
- the saturation's slope: 1 where the thrust's bounds stay strictly inside its limits, 0
  where they stay outside, [0, 1] where it may touch one (Clarke's hull of clip');
- the lander's ∂f/∂x and ∂f/∂u, by forward-mode differentiation of the lander's own
  equations (``LanderSpec.derivatives``) on intervals of the box's states and thrusts.

If every box proves

    S J + J^T S + 2 alpha S  is negative definite for every J in [Jc_b -+ Jr_b]      (*)

then (*) holds on the convex hull of their union (it is convex in J), so for every x in
E_c, V_dot = 2 x^T S F(x) = 2 x^T S F(0) + 2 x^T S J_bar x <= -2 alpha V + 2 beta sqrt(V),
with beta^2 >= F(0)^T S F(0) (F(0) is bounded soundly too: the pinned hover thrust holds it
to rounding). So d sqrt(V)/dt <= -(alpha sqrt(V) - beta): when sqrt(c) > beta / alpha, E_c
is invariant, and a trajectory from it enters {V <= rho}, any rho > (beta / alpha)^2,
within (1 / alpha) ln((sqrt(c) - beta / alpha) / (sqrt(rho) - beta / alpha)) seconds.

Per box, (*) is proved so. With H = -(S Jc + Jc^T S) - 2 alpha S in float64, E a bound on
its rounding, N = |S| Jr + Jr^T |S| (so |2 x^T S Delta x| <= |x|^T N |x| for |Delta| <=
Jr), and D^2 = diag(H): x^T (H - N - E) x >= x^T (H - t D^2) x for every t >= the spectral
radius of D^-1 (N + E) D^-1 (bounded by the Collatz-Wielandt quotient of any positive
vector). H - t D^2 is then checked positive definite in exact rational arithmetic
(fraction-free elimination on exact integers), so no eigenvalue solver's accuracy is assumed.

The level search runs in rounds outward: each covers {V <= c_r} afresh, c_r doubling from
a quarter of the tolerances' level (the last step smaller, as far as the boxes left allow),
so that a budget too small for a large set still closes a smaller one. Within a round,
boxes are kept in a heap by their lower bound of V. A box that fails (*) is split; when
(*) fails at its centre itself, no box around that state can pass, so the level also
drops below V there (a choice of the search, not part of the proof). When the box budget
is spent, the level drops below every box left open. So at the end of a round every box
that meets its E_c has passed: the level proved is the largest of the rounds' levels.
"""

from __future__ import annotations

import dataclasses
import heapq
import math
import time
from fractions import Fraction
from typing import Callable, Optional

import numpy as np
import torch

from certification.verification.enclosures import (DTYPE, ELEMENTWISE_MARGIN, TINY, U_ROUND as U, AffineForm,
                                                   EnclosureMath, TaylorForm, _gamma)
from certification.verification.graph import ClosedLoopBounds


@dataclasses.dataclass
class JacobianSettings:
    """What prove_jacobian_funnel does; the verify stage fills max_boxes, decay_fraction and
    seed from ``verification.jacobian_boxes``, ``jacobian_decay_fraction`` and ``seed``."""

    max_boxes: int = 4000
    """Boxes bounded per candidate (the work, so the same on any machine) [-]."""
    decay_fraction: float = 0.1
    """alpha as a share of the linearisation's own decay rate for S (the largest alpha
    with S A + A^T S + 2 alpha S <= 0 at the target) [-]: a larger share gives a shorter
    time bound and a smaller proved level."""
    batch: int = 256
    """Boxes bounded per step [-]."""
    wall_guard_seconds: float = 600.0
    """The search stops after this wall time even with boxes left, and says so [s]."""
    seed: int = 13
    """The sampled states that cap the level before the cover starts [-]."""
    order: int = 2
    """The policy Jacobian's enclosure over a box: 2 second-order forms, 1 affine forms, 0
    the interval hull (benchmarks/jacobian_funnel.py compares them) [-]."""

    def validate(self, section: str = "verification.jacobian") -> None:
        from landers.errors import raise_first_bad

        raise_first_bad(section, self, [
            ("max_boxes", isinstance(self.max_boxes, int) and self.max_boxes >= 0, "must be an integer >= 0 (0: off)"),
            ("decay_fraction", 0 < self.decay_fraction < 1, "must be in (0, 1)"),
            ("batch", isinstance(self.batch, int) and self.batch >= 1, "must be an integer >= 1"),
            ("wall_guard_seconds", self.wall_guard_seconds > 0, "must be > 0"),
            ("order", self.order in (0, 1, 2), "must be 0 (interval hull), 1 or 2"),
        ])


# ---------------------------------------------------------------- exact rational checks
def _fractions(M: np.ndarray) -> list:
    return [[Fraction(float(v)) for v in row] for row in M]


def positive_definite_exact(M) -> bool:
    """Whether the symmetric matrix M (float64 entries, or fractions), read exactly, is
    positive definite: its leading principal minors, by fraction-free (Bareiss) elimination
    on integers, are all > 0. No rounding anywhere."""
    A = M if isinstance(M, list) else _fractions(np.asarray(M, float))
    den = max(v.denominator for row in A for v in row)  # powers of two: the largest is a common multiple
    A = [[int(v * den) for v in row] for row in A]
    n = len(A)
    prev = 1
    for k in range(n):
        p = A[k][k]  # the (k+1)-th leading principal minor, times a positive scale
        if p <= 0:
            return False
        row_k = A[k]
        for i in range(k + 1, n):
            row_i = A[i]
            a_ik = row_i[k]
            for j in range(k + 1, n):
                row_i[j] = (row_i[j] * p - a_ik * row_k[j]) // prev
        prev = p
    return True


def inverse_diagonal_exact(S: np.ndarray) -> list:
    """The diagonal of S^-1 (S read exactly), as fractions, by Gauss-Jordan elimination."""
    n = len(S)
    A = _fractions(np.asarray(S, float))
    I = [[Fraction(int(i == j)) for j in range(n)] for i in range(n)]
    for k in range(n):
        p = A[k][k]
        if p == 0:
            raise ValueError("S is singular")
        inv = 1 / p
        A[k] = [v * inv for v in A[k]]
        I[k] = [v * inv for v in I[k]]
        for i in range(n):
            if i != k and A[i][k]:
                f = A[i][k]
                A[i] = [a - f * b for a, b in zip(A[i], A[k])]
                I[i] = [a - f * b for a, b in zip(I[i], I[k])]
    return [I[i][i] for i in range(n)]


def _up(x: float) -> float:
    return float(np.nextafter(x, math.inf))


def _down(x: float) -> float:
    return float(np.nextafter(x, -math.inf))


def _sqrt_up(q: Fraction) -> float:
    """An upper bound of sqrt(q) for a fraction q >= 0."""
    r = math.sqrt(float(q))
    while Fraction(r) * Fraction(r) < q:
        r = _up(r)
    return r


def _sqrt_down(q: Fraction) -> float:
    r = math.sqrt(float(q))
    while r > 0 and Fraction(r) * Fraction(r) > q:
        r = _down(r)
    return r


# ---------------------------------------------------------------- interval arithmetic
def _widen(lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """[lo, hi] widened by the elementwise rounding margin (one float64 operation)."""
    w = ELEMENTWISE_MARGIN * torch.maximum(lo.abs(), hi.abs()) + TINY
    return lo - w, hi + w


class _Interval:
    """Elementwise intervals [lo, hi] (tensors of one shape), each operation rounded out."""

    __slots__ = ("lo", "hi")

    def __init__(self, lo: torch.Tensor, hi: torch.Tensor):
        self.lo, self.hi = lo, hi

    @staticmethod
    def of(x) -> "_Interval":
        return x if isinstance(x, _Interval) else _Interval(torch.as_tensor(x, dtype=DTYPE),
                                                            torch.as_tensor(x, dtype=DTYPE))

    def __add__(self, o):
        o = _Interval.of(o)
        return _Interval(*_widen(self.lo + o.lo, self.hi + o.hi))

    __radd__ = __add__

    def __neg__(self):
        return _Interval(-self.hi, -self.lo)

    def __sub__(self, o):
        return self + (-_Interval.of(o))

    def __rsub__(self, o):
        return _Interval.of(o) + (-self)

    def __mul__(self, o):
        o = _Interval.of(o)
        p = torch.stack(torch.broadcast_tensors(self.lo * o.lo, self.lo * o.hi, self.hi * o.lo, self.hi * o.hi))
        return _Interval(*_widen(p.min(0).values, p.max(0).values))

    __rmul__ = __mul__

    def __truediv__(self, a):
        if isinstance(a, _Interval):
            raise TypeError("division by an interval is not supported (the dynamics divide by constants)")
        a = float(a)
        lo, hi = self.lo / a, self.hi / a
        return _Interval(*_widen(torch.minimum(lo, hi), torch.maximum(lo, hi)))

    def _periodic(self, name: str) -> "_Interval":
        mid = 0.5 * (self.lo + self.hi)
        rad = torch.maximum(self.hi - mid, mid - self.lo)
        rad = rad + ELEMENTWISE_MARGIN * (mid.abs() + rad) + TINY
        shape = mid.shape
        form = AffineForm.constant(mid.reshape(-1, 1), 0, rad.reshape(-1, 1))
        lo, hi = getattr(form, name)().bounds()  # the enclosures' own sound sin and cos
        return _Interval(lo.reshape(shape), hi.reshape(shape))


class _Dual:
    """A value interval and its derivative intervals along k directions (forward mode)."""

    __slots__ = ("v", "g")

    def __init__(self, v: _Interval, g: _Interval):
        self.v, self.g = v, g  # v [B], g [B, k]

    def __add__(self, o):
        if isinstance(o, _Dual):
            return _Dual(self.v + o.v, self.g + o.g)
        return _Dual(self.v + o, self.g)

    __radd__ = __add__

    def __neg__(self):
        return _Dual(-self.v, -self.g)

    def __sub__(self, o):
        return self + (-o)

    def __rsub__(self, o):
        return (-self) + o

    def __mul__(self, o):
        if isinstance(o, _Dual):
            return _Dual(self.v * o.v, _col(self.v) * o.g + _col(o.v) * self.g)
        return _Dual(self.v * o, self.g * o)

    __rmul__ = __mul__

    def __truediv__(self, a):
        return _Dual(self.v / a, self.g / a)


def _col(v: _Interval) -> _Interval:
    return _Interval(v.lo[:, None], v.hi[:, None])


class _DualMath:
    """The math namespace the lander equations take, for interval duals."""

    @staticmethod
    def sin(y: _Dual) -> _Dual:
        return _Dual(y.v._periodic("sin"), _col(y.v._periodic("cos")) * y.g)

    @staticmethod
    def cos(y: _Dual) -> _Dual:
        return _Dual(y.v._periodic("cos"), -(_col(y.v._periodic("sin")) * y.g))


def dynamics_jacobian(spec, x_lo: torch.Tensor, x_hi: torch.Tensor, u_lo: torch.Tensor, u_hi: torch.Tensor):
    """Intervals (lo, hi) [B, n_x, n_x + n_u] holding [∂f/∂x, ∂f/∂u] of the lander's
    equations at every (x, u) of the boxes [x_lo, x_hi] x [u_lo, u_hi]."""
    B, n = x_lo.shape
    m = u_lo.shape[1]
    k = n + m
    eye = torch.eye(k, dtype=DTYPE)
    args = []
    for i, (lo, hi) in enumerate([(x_lo[:, j], x_hi[:, j]) for j in range(n)] +
                                 [(u_lo[:, j], u_hi[:, j]) for j in range(m)]):
        g = eye[i][None].expand(B, k)
        args.append(_Dual(_Interval(lo, hi), _Interval(g, g)))
    out = spec.derivatives(args[:n], args[n:], spec.parameters, _DualMath)
    lo, hi = [], []
    for y in out:
        if isinstance(y, _Dual):
            lo.append(y.g.lo.expand(B, k))
            hi.append(y.g.hi.expand(B, k))
        else:  # a constant derivative
            lo.append(torch.zeros(B, k, dtype=DTYPE))
            hi.append(torch.zeros(B, k, dtype=DTYPE))
    return torch.stack(lo, 1), torch.stack(hi, 1)


# ---------------------------------------------------------------- interval matrices
def _mid_rad(lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    c = 0.5 * (lo + hi)
    r = torch.maximum(hi - c, c - lo)
    return c, r + ELEMENTWISE_MARGIN * (c.abs() + r) + TINY


def _scale_rows(dc, dr, Mc, Mr):
    """diag([dc -+ dr]) [Mc -+ Mr]: d [B, n], M [B, n, k]."""
    c = dc[..., None] * Mc
    r = dc.abs()[..., None] * Mr + dr[..., None] * (Mc.abs() + Mr)
    return c, r + ELEMENTWISE_MARGIN * (c.abs() + r) + TINY


def _left_exact(W: torch.Tensor, Mc, Mr):
    """W [Mc -+ Mr] for an exact W [m, n] and M [B, n, k]."""
    n = W.shape[1]
    c = torch.einsum("ij,bjk->bik", W, Mc)
    Wa = W.abs()
    r = torch.einsum("ij,bjk->bik", Wa, Mr + _gamma(n) * (Mc.abs() + Mr))
    return c, r * (1 + 2 * _gamma(n)) + TINY


def _product(Ac, Ar, Mc, Mr):
    """[Ac -+ Ar] [Mc -+ Mr] for A [B, m, n], M [B, n, k]."""
    n = Ac.shape[2]
    c = Ac @ Mc
    r = Ac.abs() @ Mr + Ar @ (Mc.abs() + Mr) + _gamma(n) * (Ac.abs() @ Mc.abs())
    return c, r * (1 + 2 * _gamma(n)) + TINY


def _tanh_slope(lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Sound bounds of tanh'(z) = cosh(z)^-2 over [lo, hi]: it falls with |z|."""
    a_min = torch.where((lo <= 0) & (hi >= 0), torch.zeros_like(lo), torch.minimum(lo.abs(), hi.abs()))
    a_max = torch.maximum(lo.abs(), hi.abs())
    s_hi = torch.clamp(torch.cosh(a_min) ** -2 * (1 + 1e-12), max=1.0)
    s_lo = torch.nan_to_num(torch.cosh(a_max) ** -2, nan=0.0) * (1 - 1e-12)
    return s_lo.clamp_min(0.0), s_hi


def _saturation_and_dynamics(bounds: ClosedLoopBounds, x_lo, x_hi, y_lo, y_hi):
    """For the policy's unclipped thrust in [y_lo, y_hi] over each box: (the thrusts that
    stay strictly inside their limits, those that stay outside them, and the midpoint and
    radius of [∂f/∂x, ∂f/∂u] over the box's states and clipped thrusts)."""
    lower, upper = bounds.u_lo[None], bounds.u_hi[None]
    inside = (y_lo > lower) & (y_hi < upper)
    outside = (y_hi < lower) | (y_lo > upper)
    u_lo = torch.minimum(torch.maximum(y_lo, lower), upper)
    u_hi = torch.minimum(torch.maximum(y_hi, lower), upper)
    return (inside, outside, *_mid_rad(*dynamics_jacobian(bounds.spec, x_lo, x_hi, u_lo, u_hi)))


def closed_loop_jacobian_hull(bounds: ClosedLoopBounds, lo: torch.Tensor, hi: torch.Tensor):
    """(Jc, Jr) [B, n_x, n_x]: every generalised Jacobian of x -> f(x, clip(pi(x))) over each
    box [lo, hi] (state units) lies in [Jc - Jr, Jc + Jr]."""
    spec = bounds.spec
    zc, zr = 0.5 * (lo + hi), 0.5 * (hi - lo)
    x, x_lo, x_hi = bounds._state(zc, zr, torch.eye(spec.num_states, dtype=DTYPE), 1)
    B, n = zc.shape
    h = x
    Mc = Mr = None
    for k, (W, b) in enumerate(bounds.layers):
        z = h.matmul(W, b)
        if k == 0:
            Mc, Mr = W[None].expand(B, *W.shape), torch.zeros(B, *W.shape, dtype=DTYPE)
        else:
            Mc, Mr = _left_exact(W, Mc, Mr)
        if k < len(bounds.layers) - 1:
            s_lo, s_hi = _tanh_slope(*z.bounds())
            Mc, Mr = _scale_rows(*_mid_rad(s_lo, s_hi), Mc, Mr)
            h = z.tanh()
        else:
            y_lo, y_hi = z.bounds()
    inside, outside, Fc, Fr = _saturation_and_dynamics(bounds, x_lo, x_hi, y_lo, y_hi)
    g_lo = torch.where(inside, 1.0, 0.0).to(DTYPE)
    g_hi = torch.where(outside, 0.0, 1.0).to(DTYPE)
    Juc, Jur = _scale_rows(*_mid_rad(g_lo, g_hi), Mc, Mr)  # [B, n_u, n_x]
    Pc, Pr = _product(Fc[:, :, n:], Fr[:, :, n:], Juc, Jur)
    c = Fc[:, :, :n] + Pc
    r = Fr[:, :, :n] + Pr
    return c, (r + ELEMENTWISE_MARGIN * (c.abs() + r)) * (1 + 1e-15) + TINY


def closed_loop_jacobian_form(bounds: ClosedLoopBounds, lo: torch.Tensor, hi: torch.Tensor, order: int = 2):
    """(Jc [B, n, n], G [B, d, n, n], Jr [B, n, n]): every generalised Jacobian of
    x -> f(x, clip(pi(x))) at the state x = centre + diag(half-widths) s of each box
    [lo, hi] lies in Jc + sum_d G_d s_d + [-Jr, Jr]. The policy's Jacobian is carried as
    affine forms over the box's coordinates (the tanh slopes' enclosures, multiplied
    through the layers), so that how the units' slopes move together with x is kept; an
    interval hull (closed_loop_jacobian_hull) adds their sizes instead. ``order`` 2 carries
    them as second-order forms (TaylorForm), whose quadratic terms cancel across units
    before their sizes go into Jr; 1 as affine forms."""
    spec = bounds.spec
    n, m = spec.num_states, spec.num_controls
    zc, zr = 0.5 * (lo + hi), 0.5 * (hi - lo)
    x, x_lo, x_hi = bounds._state(zc, zr, torch.eye(n, dtype=DTYPE), order)
    d = x.d
    h, slopes = x, []
    for W, b in bounds.layers[:-1]:
        h, slope = h.matmul(W, b).tanh_and_slope()
        slopes.append(slope)
    W_L, b_L = bounds.layers[-1]
    y_lo, y_hi = h.matmul(W_L, b_L).bounds()
    coefs, rads = [], []
    for i in range(n):  # column i of the policy's Jacobian, d pi / d x_i
        a = slopes[0].scale(bounds.layers[0][0][:, i])
        for k in range(1, len(bounds.layers) - 1):
            a = slopes[k] * a.matmul(bounds.layers[k][0])
        col = a.matmul(W_L)
        rest = col.r
        if isinstance(col, TaylorForm):  # the quadratic terms, by their sizes
            rest = (rest + col.a.abs().sum(1)) * (1 + 4 * _gamma(col.a.shape[1])) + TINY
        coefs.append(col.coef[:, :1 + d])
        rads.append(rest)
    C = torch.stack(coefs, -1)  # [B, 1 + d, m, n]
    R = torch.stack(rads, -1)  # [B, m, n]
    # The saturation: rows that may touch a bound become intervals times [0, 1].
    inside, outside, Fc, Fr = _saturation_and_dynamics(bounds, x_lo, x_hi, y_lo, y_hi)
    e_lo = C[:, 0] - C[:, 1:].abs().sum(1) - R
    e_hi = C[:, 0] + C[:, 1:].abs().sum(1) + R
    e_lo, e_hi = _widen(torch.minimum(e_lo, torch.zeros_like(e_lo)), torch.maximum(e_hi, torch.zeros_like(e_hi)))
    mc, mr = _mid_rad(e_lo, e_hi)
    maybe = (~inside & ~outside)[..., None]
    keep = inside[..., None]
    Juc = torch.where(keep, C[:, 0], torch.where(maybe, mc, torch.zeros_like(mc)))
    JuG = torch.where(keep[:, None], C[:, 1:], torch.zeros_like(C[:, 1:]))
    Jur = torch.where(keep, R, torch.where(maybe, mr, torch.zeros_like(mr)))
    Fxc, Fxr, Fuc, Fur = Fc[:, :, :n], Fr[:, :, :n], Fc[:, :, n:], Fr[:, :, n:]
    gm = _gamma(m)
    Jc = Fxc + Fuc @ Juc
    G = torch.einsum("bij,bdjk->bdik", Fuc, JuG)
    size = Juc.abs() + JuG.abs().sum(1)
    Jr = (Fxr + Fuc.abs() @ Jur + Fur @ (size + Jur) + gm * (Fuc.abs() @ size)
          + ELEMENTWISE_MARGIN * (Fxc.abs() + Fuc.abs() @ size))
    Jr = Jr * (1 + 4 * gm) + TINY
    Jr = Jr + ELEMENTWISE_MARGIN * (Jc.abs() + G.abs().sum(1))
    return Jc, G, Jr


def equilibrium_residual(bounds: ClosedLoopBounds) -> np.ndarray:
    """|F(0)| bounded soundly [n_x] (state units / s): the pinned hover thrust holds the
    target to the rounding of the float64 layers."""
    spec = bounds.spec
    n = spec.num_states
    x, _, _ = bounds._state(torch.zeros(1, n, dtype=DTYPE), torch.zeros(1, n, dtype=DTYPE),
                            torch.eye(n, dtype=DTYPE), 1)
    u = bounds.thrust(x)
    xs = [x.column(i) for i in range(n)]
    us = [u.column(j) for j in range(spec.num_controls)]
    f = AffineForm.stack(spec.derivatives(xs, us, spec.parameters, EnclosureMath))
    lo, hi = f.bounds()
    return torch.maximum(lo.abs(), hi.abs())[0].numpy()


# ---------------------------------------------------------------- the test of (*)
def _perron_bound(M: np.ndarray, iterations: int = 12) -> np.ndarray:
    """Upper bounds of the spectral radius of nonnegative symmetric matrices M [B, n, n]:
    the Collatz-Wielandt quotient max_i (M w)_i / w_i of a positive w (a few power steps),
    rounded up with a margin far beyond its float64 error."""
    w = np.ones(M.shape[:2])
    for _ in range(iterations):
        w = np.einsum("bij,bj->bi", M, w) + 1e-300
        w = w / w.max(1, keepdims=True)
    w = np.maximum(w, 1e-6)  # positive, and the quotient stays well conditioned
    q = (np.einsum("bij,bj->bi", M, w) / w).max(1)
    return q * (1 + 1e-10) + 1e-300


def condition_holds(S: np.ndarray, alpha: float, Jc: np.ndarray, Jr: np.ndarray, exact: bool = True,
                    G: Optional[np.ndarray] = None) -> np.ndarray:
    """Mask [B]: (*) proved, S J + J^T S + 2 alpha S negative definite for every J =
    Jc + sum_d G_d s_d + Delta with |s_d| <= 1 and |Delta| <= Jr (see the module docstring;
    G [B, d, n, n], None: no affine part). Each G_d adds |S G_d + G_d^T S| (and its rounding)
    to N. ``exact`` False stops after the float test (a filter: only the exact test is a
    proof)."""
    n = S.shape[0]
    g = _gamma(n)
    Sa = np.abs(S)
    SJ = np.einsum("ij,bjk->bik", S, Jc)
    H = -(SJ + SJ.transpose(0, 2, 1)) - 2.0 * alpha * S[None]
    err_SJ = g * np.einsum("ij,bjk->bik", Sa, np.abs(Jc))
    aSJ = np.abs(SJ)
    E = (2 * (err_SJ + err_SJ.transpose(0, 2, 1))
         + 4 * ELEMENTWISE_MARGIN * (aSJ + aSJ.transpose(0, 2, 1) + abs(alpha) * Sa[None] + np.abs(H)) + TINY)
    N = np.einsum("ij,bjk->bik", Sa, Jr)
    N = (N + N.transpose(0, 2, 1)) * (1 + 4 * g)
    if G is not None and G.shape[1]:
        SG = np.einsum("ij,bdjk->bdik", S, G)
        M = np.abs(SG + SG.transpose(0, 1, 3, 2))
        err = g * np.einsum("ij,bdjk->bdik", Sa, np.abs(G))
        M = M + 2 * (err + err.transpose(0, 1, 3, 2)) + ELEMENTWISE_MARGIN * M
        N = N + M.sum(1) * (1 + 4 * _gamma(G.shape[1]))
    d = np.einsum("bii->bi", H)
    ok = (d > 0).all(1)
    out = np.zeros(len(Jc), bool)
    if not ok.any():
        return out
    idx = np.nonzero(ok)[0]
    dd = np.sqrt(d[idx])
    M = (N[idx] + E[idx]) / (dd[:, :, None] * dd[:, None, :])
    t = _perron_bound(M)
    A = H[idx] - t[:, None, None] * np.einsum("bi,ij->bij", d[idx], np.eye(n))
    Ad = A / (dd[:, :, None] * dd[:, None, :])
    passed = np.linalg.eigvalsh(0.5 * (Ad + Ad.transpose(0, 2, 1))).min(1) > 1e-12
    for j, b in enumerate(idx):
        if passed[j] and (not exact or _exact_margin(H[b], float(t[j]), d[b])):
            out[b] = True
    return out


def _exact_margin(H: np.ndarray, t: float, d: np.ndarray) -> bool:
    """H - t diag(d) positive definite, H, t and d read exactly."""
    A = _fractions(H)
    for i in range(len(A)):
        A[i][i] -= Fraction(t) * Fraction(float(d[i]))
    return positive_definite_exact(A)


def linear_decay_rate(S: np.ndarray, A: np.ndarray) -> float:
    """The largest alpha with S A + A^T S + 2 alpha S <= 0 [1/s] (negative: none)."""
    L = np.linalg.cholesky(S)
    Li = np.linalg.inv(L)
    M = -(S @ A + A.T @ S)
    return 0.5 * float(np.linalg.eigvalsh(Li @ M @ Li.T).min())


# ---------------------------------------------------------------- the level search
def prove_jacobian_funnel(bounds: ClosedLoopBounds, S: np.ndarray, domain_lower: np.ndarray,
                          domain_upper: np.ndarray, tolerance_half_widths: np.ndarray, settings: JacobianSettings,
                          progress: Optional[Callable[[int], None]] = None) -> dict:
    """The largest level c with {x^T S x <= c} proved a funnel by (*) over a cover of boxes.

    Returns a record: ``sound``, ``level`` c, ``decay_rate`` alpha [1/s], ``beta``
    [sqrt(V)/s], ``tolerance_box_multiple`` (the largest k with k x the tolerances' box
    inside {V <= c}, from the box's corners, exactly), ``contains_tolerance_box``,
    ``time_to_tolerances`` [s] (the proved bound from any state of {V <= c} into the
    tolerances' box), ``half_widths`` of the set's bounding box, ``boxes``, ``passed``,
    ``refuted`` (boxes whose centre fails (*)), ``reason`` when nothing is proved."""
    from certification.lyapunov import closed_loop_jacobian

    settings.validate()
    spec = bounds.spec
    n = spec.num_states
    S = 0.5 * (np.asarray(S, float) + np.asarray(S, float).T)
    t0 = time.perf_counter()
    rec = {"method": "jacobian hull (mean-value form)", "sound": False, "level": 0.0, "boxes": 0, "passed": 0,
           "refuted": 0, "tolerance_box_multiple": 0.0, "contains_tolerance_box": False, "decay_rate": 0.0,
           "time_to_tolerances": None, "reason": None, "budget_boxes": int(settings.max_boxes)}

    def done(reason=None):
        rec["reason"] = reason
        rec["seconds"] = time.perf_counter() - t0
        return rec

    if settings.max_boxes <= 0:
        return done("verification.jacobian.max_boxes is 0 (off)")
    A0 = closed_loop_jacobian(bounds.policy64, spec).detach().cpu().numpy()
    alpha_lin = linear_decay_rate(S, A0)
    rec["linear_decay_rate"] = alpha_lin
    if alpha_lin <= 0:
        return done(f"V = x^T P x does not decrease along the linearisation at the target (its decay rate is "
                    f"{alpha_lin:.3g} 1/s)")
    alpha = settings.decay_fraction * alpha_lin
    rec["decay_rate"] = alpha
    q = inverse_diagonal_exact(S)  # the bounding box of {V <= c}: |x_i| <= sqrt(c q_i)
    reach = np.minimum(-np.asarray(domain_lower, float), np.asarray(domain_upper, float))
    c_top = min(Fraction(float(r)) ** 2 / qi for r, qi in zip(reach, q))
    c = _down(float(c_top))
    rec["level_domain"] = c
    # Samples cap the level where (*) already fails at a single state (no cover can pass
    # there), so that the cover starts at the scale where it can close.
    c = min(c, _sampled_cap(bounds, S, alpha, c, settings.seed))
    rec["level_sampled_cap"] = c
    f0 = equilibrium_residual(bounds)
    beta = math.sqrt(float(np.abs(S) @ f0 @ f0) * (1 + 1e-9)) * (1 + 1e-9) + 1e-300
    rec["beta"] = beta
    h = np.asarray(tolerance_half_widths, float)
    rho_tol = min(Fraction(float(hi)) ** 2 / qi for hi, qi in zip(h, q))  # {V <= rho_tol} lies in the box
    # Rounds outward: each covers {V <= c_r} afresh, from a quarter of the tolerances' level
    # up to the cap, so that a budget too small for the cap still closes a smaller set. A
    # cover's cost grows with the set's volume, c^(n/2): the next level is twice this one
    # while the boxes left allow that growth, else as large as they do (at least 5 % up).
    cap, c_round, proved = c, min(c, float(rho_tol) / 4), 0.0
    rec["rounds"] = []
    while rec["boxes"] < settings.max_boxes:
        before = rec["boxes"]
        level, closed = _cover(bounds, S, q, alpha, c_round, settings, rec, t0, progress)
        rec["rounds"].append({"aimed": c_round, "level": level, "closed": closed, "boxes": rec["boxes"]})
        proved = max(proved, level)
        if not closed or c_round >= cap or rec.get("wall_guard_fired"):
            break
        used = max(rec["boxes"] - before, 1)
        left = settings.max_boxes - rec["boxes"]  # a cover's last batch may pass the count
        if left <= 0:
            break
        growth = min(2.0, (left / used) ** (2.0 / n))
        if growth < 1.05:
            break
        c_round = min(growth * c_round, cap)
    c = proved
    if c <= 0 or not math.sqrt(c) > beta / alpha:
        return done("no cover closed around the target within verification.jacobian.max_boxes "
                    f"({rec['boxes']} boxes bounded, {rec['refuted']} refuted at their centre)")
    rec["sound"], rec["level"] = True, float(c)
    rec["half_widths"] = [_sqrt_up(Fraction(c) * qi) for qi in q]
    corners = np.array(np.meshgrid(*[[-1.0, 1.0]] * n)).reshape(n, -1).T * h
    corner_max = max(_quad_exact(S, x) for x in corners)  # V's largest value on the box (convex: at a corner)
    k = _sqrt_down(Fraction(c) / corner_max)
    rec["tolerance_box_multiple"] = float(k)
    rec["contains_tolerance_box"] = bool(Fraction(c) >= corner_max)
    rec["tolerance_level"] = float(_down(float(rho_tol)))
    rec["time_to_tolerances"] = time_to_tolerances(rec, c)
    return done()


def time_to_tolerances(rec: dict, level: float) -> Optional[float]:
    """The proved bound [s] from any state of {V <= level} into the tolerances' box, for a
    sound record and level <= its level: (1/alpha) ln((sqrt(level) - b)/(sqrt(rho_tol) - b)),
    b = beta / alpha, rounded up (None when rho_tol is not above the residual's level)."""
    if not rec.get("sound") or not level <= rec["level"]:
        raise ValueError("time_to_tolerances: the level must be at most a sound record's level")
    alpha, rho_tol = rec["decay_rate"], Fraction(rec["tolerance_level"])
    b = rec["beta"] / alpha * (1 + 1e-12)  # the bound grows with b: rounded up
    sr = _sqrt_down(rho_tol)
    if Fraction(level) <= rho_tol:
        return 0.0
    if not sr > b * (1 + 1e-9):
        return None
    return _up(math.log((_sqrt_up(Fraction(level)) - b) / (sr - b)) / alpha * (1 + 1e-12))


def _cover(bounds: ClosedLoopBounds, S: np.ndarray, q: list, alpha: float, c: float, settings: JacobianSettings,
           rec: dict, t0: float, progress) -> tuple[float, bool]:
    """One cover of {V <= c}, from its bounding box, with what is left of the budget:
    (the level proved, whether the cover closed at c itself)."""
    n = S.shape[0]
    aim = c
    half = np.array([_sqrt_up(Fraction(c) * qi) for qi in q])
    heap = [(0.0, 0, np.zeros(n), half)]  # (V's lower bound, tie-break, centre, half-widths)
    counter = 1
    S_t = torch.as_tensor(S, dtype=DTYPE)
    while heap and rec["boxes"] < settings.max_boxes:
        if time.perf_counter() - t0 > settings.wall_guard_seconds:
            rec["wall_guard_fired"] = True
            break
        take = []
        while heap and len(take) < settings.batch and heap[0][0] < c:
            take.append(heapq.heappop(heap))
        if not take:
            break
        zc = torch.as_tensor(np.array([t[2] for t in take]), dtype=DTYPE)
        zr = torch.as_tensor(np.array([t[3] for t in take]), dtype=DTYPE)
        with torch.no_grad():
            if settings.order:
                Jc, G, Jr = closed_loop_jacobian_form(bounds, zc - zr, zc + zr, settings.order)
            else:
                Jc, Jr = closed_loop_jacobian_hull(bounds, zc - zr, zc + zr)
                G = torch.zeros(len(take), 0, *Jc.shape[1:], dtype=DTYPE)
        rec["boxes"] += len(take)
        ok = condition_holds(S, alpha, Jc.numpy(), Jr.numpy(), G=G.numpy())
        rec["passed"] += int(ok.sum())
        failed = [t for t, o in zip(take, ok) if not o]
        if failed:
            fc = torch.as_tensor(np.array([t[2] for t in failed]), dtype=DTYPE)
            with torch.no_grad():
                Pc, Pr = closed_loop_jacobian_hull(bounds, fc, fc)
            at_centre = condition_holds(S, alpha, Pc.numpy(), Pr.numpy(), exact=False)
            children = []
            for t, centre_ok in zip(failed, at_centre):
                if not centre_ok:  # no box around this state passes: the level stays below V there
                    rec["refuted"] += 1
                    c = min(c, float(t[2] @ S @ t[2]) * (1 - 1e-9))
                    if t[0] > c:  # the box lies outside {V <= c} now
                        continue
                k = int(np.argmax(t[3] / half))
                for sgn in (-1.0, 1.0):
                    ctr, hw = t[2].copy(), t[3].copy()
                    hw[k] *= 0.5
                    ctr[k] += sgn * hw[k]
                    # The rounded centre must not leave a hole between the halves: widen.
                    hw[k] += 4 * U * (abs(ctr[k]) + hw[k]) + TINY
                    children.append((ctr, hw))
            if children:
                cc = torch.as_tensor(np.array([ch[0] for ch in children]), dtype=DTYPE)
                cr = torch.as_tensor(np.array([ch[1] for ch in children]), dtype=DTYPE)
                for (ctr, hw), v in zip(children, _quadratic_lower(S_t, cc, cr)):
                    if v <= c:  # a child with V > c everywhere does not meet {V <= c}
                        heapq.heappush(heap, (float(v), counter, ctr, hw))
                        counter += 1
        if progress:
            progress(rec["boxes"])
    rec["boxes_open"] = sum(1 for t in heap if t[0] < c)
    if heap:  # the level drops strictly below every box not proved (the budget ran out, or V_lo = c)
        c = min(c, _down(heap[0][0]))
    return max(c, 0.0), c >= aim * (1 - 1e-12)


def _sampled_cap(bounds: ClosedLoopBounds, S: np.ndarray, alpha: float, c_top: float, seed: int,
                 directions: int = 512, radii: int = 32) -> float:
    """The least V, times 0.999, of the sampled states (rays uniform in the whitened
    coordinates, radii geometric up to V = c_top) where (*) fails at the state itself; c_top
    when none does. A sample decides nothing proved: it only says where no cover can pass."""
    n = S.shape[0]
    rng = np.random.default_rng([seed, 53])
    u = rng.normal(size=(directions, n))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    Lt_inv = np.linalg.inv(np.linalg.cholesky(S).T)
    X = (u[:, None, :] * (math.sqrt(c_top) * np.geomspace(1e-4, 1.0, radii))[None, :, None]) @ Lt_inv.T
    X = X.reshape(-1, n)
    bad = np.zeros(len(X), bool)
    for i in range(0, len(X), 4096):
        x = torch.as_tensor(X[i:i + 4096], dtype=DTYPE)
        with torch.no_grad():
            Jc, Jr = closed_loop_jacobian_hull(bounds, x, x)
        bad[i:i + 4096] = ~condition_holds(S, alpha, Jc.numpy(), Jr.numpy(), exact=False)
    if not bad.any():
        return c_top
    v = np.einsum("bi,ij,bj->b", X[bad], S, X[bad])
    return float(min(c_top, 0.999 * v.min()))


def _quad_exact(S: np.ndarray, x: np.ndarray) -> Fraction:
    X = [Fraction(float(v)) for v in x]
    return sum(Fraction(float(S[i, j])) * X[i] * X[j] for i in range(len(X)) for j in range(len(X)))


def _quadratic_lower(S: torch.Tensor, zc: torch.Tensor, zr: torch.Tensor) -> np.ndarray:
    """A sound lower bound of x^T S x over each box zc -+ zr [B]: with a float Cholesky
    factor L, x^T S x = |L^T x|^2 + x^T (S - L L^T) x; each coordinate of L^T x gets its
    interval, and the second term is bounded by |x|^T E |x|, E >= |S - L L^T| with the
    rounding of L L^T included."""
    n = S.shape[0]
    g = _gamma(n)
    L = torch.linalg.cholesky(S)
    La = L.abs()
    E = (S - L @ L.T).abs() * (1 + 4 * U) + g * (La @ La.T) + TINY
    c = zc @ L
    r = zr @ La
    r = r + g * (zc.abs() @ La + r) + TINY
    y_lo = (c.abs() - r).clamp_min(0.0)
    xa = zc.abs() + zr
    rest = torch.einsum("bi,ij,bj->b", xa, E, xa) * (1 + 4 * g)
    v = ((y_lo * y_lo).sum(1) * (1 - 4 * g) - rest).numpy()
    return np.nan_to_num(v, nan=-np.inf)  # fail closed: a box with no bound is kept

