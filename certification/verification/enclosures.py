"""Sound enclosures over batches of boxes, in float64: affine forms inside the graph,
quadratic forms at its outputs.

Over a box with normalised coordinates s in [-1, 1]^d (s = (z - centre) / radius), an
*affine form* encloses a quantity y as

    y(s) in  c + g^T s + [-r, r]      for every s in the box,

and a *quadratic form* encloses a scalar as c + g^T s + s^T H s + [-r, r]. The graph
of a closed loop is evaluated with affine forms, one operation at a time, for B boxes
and n quantities at once: affine maps (network layers), sums, elementwise products,
tanh, sin, cos and the saturation clip(y, lo, hi). A nonlinear f gets the enclosure
f(y) in alpha y + [beta_lo, beta_hi] over y's range, with beta the exact extremes of
f(y) - alpha y (at the range's ends and where f' = alpha); of two slopes, the chord's
and f' at the middle, the narrower result is kept. A product keeps the affine terms and
encloses the bilinear rest by (g_x s)(g_y s) in [-|g_x - g_y|_1^2 / 4, |g_x + g_y|_1^2 / 4].

The outputs V = sum h_i^2 and V_dot = 2 sum h_i dh_i are formed as quadratic forms with
their quadratic terms kept exactly (:func:`sum_of_products`), and bounded by the dual
bound of :func:`box_qp_upper`. This matters near the target: there the loop is almost
linear and V_dot almost a negative definite quadratic form, which an affine enclosure
over a box of half-width r would blur by O(r^2), as much as the form itself; here what
is left is O(r^3).

Rounding: every operation widens the radius by a bound on its own float64 rounding
error: for an inner product of length n, gamma_n = 2 (n + 8) u times the sum of the
magnitudes of its terms (u = 2^-53; twice the textbook n u / (1 - n u)), and for
elementwise operations 1e-13 times the magnitudes of their operands. Library functions
(tanh, sin, cos) are accurate to a few units in the last place, far inside that margin.
So a bound computed here holds for the exact real-number value of the float64 graph.

Tensor layout: ``coef`` [B, 1 + d, n] holds c (row 0) and g (rows 1..d); ``r`` [B, n].
"""

from __future__ import annotations

import math

import torch

U_ROUND = 2.0 ** -53
ELEMENTWISE_MARGIN = 1e-13
TINY = 1e-300
"""A floor for divisors that may be zero (their quotient is then bounded otherwise)."""
DTYPE = torch.float64


def _gamma(n: int) -> float:
    return 2.0 * (n + 8) * U_ROUND


class AffineForm:
    """Affine enclosures c + g^T s + [-r, r] of n quantities over B boxes."""

    __slots__ = ("coef", "r", "_spread", "_bounds")

    def __init__(self, coef: torch.Tensor, r: torch.Tensor):
        self.coef, self.r = coef, r
        self._spread = self._bounds = None  # computed once: the forms are never changed

    def _new(self, coef: torch.Tensor, r: torch.Tensor) -> "AffineForm":
        """A form of this kind over the same coordinates."""
        return AffineForm(coef, r)

    def _constant_like(self, value: torch.Tensor, radius: torch.Tensor | None = None) -> "AffineForm":
        """A constant of this kind over the same coordinates."""
        return AffineForm.constant(value, self.d, radius)

    # ------------------------------------------------------------------ construction
    @staticmethod
    def affine_input(center: torch.Tensor, matrix: torch.Tensor, radius: torch.Tensor | None = None) -> "AffineForm":
        """x = center + matrix s (+ [-radius, radius]): center [B, n], matrix [B, n, d]."""
        coef = torch.cat([center[:, None, :], matrix.transpose(1, 2)], 1)
        return AffineForm(coef.contiguous(), torch.zeros_like(center) if radius is None else radius)

    @staticmethod
    def constant(value: torch.Tensor, d: int, radius: torch.Tensor | None = None) -> "AffineForm":
        """A value [B, n] within ``radius``."""
        B, n = value.shape
        coef = torch.zeros(B, 1 + d, n, dtype=DTYPE)
        coef[:, 0] = value
        return AffineForm(coef, torch.zeros_like(value) if radius is None else radius)

    # ------------------------------------------------------------------ parts
    @property
    def d(self) -> int:
        return self.coef.shape[1] - 1

    @property
    def n(self) -> int:
        return self.coef.shape[2]

    @property
    def c(self) -> torch.Tensor:
        return self.coef[:, 0]

    @property
    def g(self) -> torch.Tensor:
        """[B, d, n]"""
        return self.coef[:, 1:]

    def spread(self) -> torch.Tensor:
        """sum_j |g_j| [B, n]: how far the affine part moves over the box."""
        if self._spread is None:
            self._spread = self.coef[:, 1:].abs().sum(1)
        return self._spread

    def magnitude(self) -> torch.Tensor:
        """An upper bound of |y| over the box (the scale of its rounding errors) [B, n]."""
        return self.c.abs() + self.spread() + self.r

    def bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Sound (lower, upper) of y over each box [B, n]."""
        if self._bounds is None:
            c, w = self.c, self.spread() + self.r
            w = w + ELEMENTWISE_MARGIN * (c.abs() + w)
            self._bounds = (c - w, c + w)
        return self._bounds

    def column(self, i: int) -> "AffineForm":
        return self._new(self.coef[:, :, i:i + 1], self.r[:, i:i + 1])

    def columns(self, index: torch.Tensor) -> "AffineForm":
        """The quantities ``index`` (a 1-D index tensor), copied."""
        return self._new(self.coef.index_select(2, index), self.r.index_select(1, index))

    def with_columns(self, index: torch.Tensor, part: "AffineForm") -> "AffineForm":
        """This form with the quantities ``index`` replaced by those of ``part``."""
        return self._new(self.coef.index_copy(2, index, part.coef), self.r.index_copy(1, index, part.r))

    @staticmethod
    def stack(forms: list) -> "AffineForm":
        """Concatenates forms along the quantity axis."""
        forms = _aligned(*forms)
        return AffineForm(torch.cat([f.coef for f in forms], -1), torch.cat([f.r for f in forms], -1))

    def padded(self, d: int) -> "AffineForm":
        """The same enclosure over d >= self.d coordinates (the new ones with zero weight)."""
        if d == self.d:
            return self
        B, K, n = self.coef.shape
        coef = torch.cat([self.coef, torch.zeros(B, d - self.d, n, dtype=self.coef.dtype)], 1)
        return self._new(coef, self.r)

    def with_fresh_symbols(self) -> "AffineForm":
        """Each quantity's remainder becomes a coordinate of its own, e_i in [-1, 1]
        appended after the existing ones: r_i e_i. Later operations then carry these
        errors with their signs, as they carry the box's coordinates, instead of adding
        their absolute sizes (which a layer multiplies by |W|). Forms made earlier are
        padded with zero weights where they meet this one."""
        B, K, n = self.coef.shape
        fresh = torch.diag_embed(self.r)  # [B, n, n]: symbol j moves quantity j by r_j
        return self._new(torch.cat([self.coef, fresh], 1), torch.zeros_like(self.r))

    # ------------------------------------------------------------------ linear operations
    def matmul(self, W: torch.Tensor, b: torch.Tensor | None = None) -> "AffineForm":
        """y = W x + b for W [m, n] (a network layer)."""
        B, K, n = self.coef.shape
        coef = (self.coef.reshape(B * K, n) @ W.T).reshape(B, K, W.shape[0])
        r = (self.r + _gamma(n) * self.magnitude()) @ W.abs().T
        if b is not None:
            coef[:, 0] += b
            r = r + ELEMENTWISE_MARGIN * b.abs()
        return self._new(coef, r)

    def scale(self, a) -> "AffineForm":
        """a * y for a float, a tensor [n] (per quantity) or [B, n]."""
        if isinstance(a, (int, float)):
            return self._new(self.coef * a, (self.r + ELEMENTWISE_MARGIN * self.magnitude()) * abs(a))
        a = torch.as_tensor(a, dtype=DTYPE)
        a2 = a[None] if a.dim() == 1 else a
        return self._new(self.coef * a2[:, None, :], (self.r + ELEMENTWISE_MARGIN * self.magnitude()) * a2.abs())

    def add_constant(self, a) -> "AffineForm":
        coef = self.coef.clone()
        coef[:, 0] = coef[:, 0] + a
        a_abs = abs(a) if isinstance(a, (int, float)) else torch.as_tensor(a, dtype=DTYPE).abs()
        return self._new(coef, self.r + ELEMENTWISE_MARGIN * (self.c.abs() + a_abs))

    def __add__(self, other):
        if isinstance(other, AffineForm):
            a, b = _aligned(self, other)
            err = ELEMENTWISE_MARGIN * (a.magnitude() + b.magnitude())
            # The aligned operand's kind: over its (padded) coordinates, whichever side
            # had fewer symbols (self's own _new would read the new symbol rows as
            # second-order coefficients).
            return a._new(a.coef + b.coef, a.r + b.r + err)
        return self.add_constant(other)

    __radd__ = __add__

    def __neg__(self):
        return self._new(-self.coef, self.r)

    def __sub__(self, other):
        return self + (-other)

    def __rsub__(self, other):
        return (-self) + other

    def __truediv__(self, a):
        if isinstance(a, AffineForm):
            raise TypeError("division by an enclosure is not supported (the dynamics divide by constants)")
        return self.scale(1.0 / a)

    def __mul__(self, other):
        return self.product(other) if isinstance(other, AffineForm) else self.scale(other)

    __rmul__ = __mul__

    def sum(self) -> "AffineForm":
        """The sum over the quantity axis (n -> 1)."""
        err = _gamma(self.n) * self.magnitude().sum(-1, keepdim=True)
        return self._new(self.coef.sum(-1, keepdim=True), self.r.sum(-1, keepdim=True) + err)

    def narrowed(self, lo: torch.Tensor, hi: torch.Tensor) -> "AffineForm":
        """Per quantity, this form, or the constant enclosure of a known range [lo, hi]
        where that is less than half as wide (a constant forgets how the quantity moves
        with the box's coordinates, which later operations need)."""
        w = self.spread() + self.r
        use = (hi - lo) < w
        if not use.any():
            return self
        const = self._constant_like(0.5 * (lo + hi), 0.5 * (hi - lo) * (1 + 1e-15))
        return self._new(torch.where(use[:, None], const.coef, self.coef), torch.where(use, const.r, self.r))

    # ------------------------------------------------------------------ products
    def product(self, other: "AffineForm") -> "AffineForm":
        """Elementwise x * y: the affine terms exactly, the bilinear rest enclosed."""
        if self is not other and self.d != other.d:
            return type(self).product(*_aligned(self, other))
        cx, cy = self.c, other.c
        gx, gy = self.g, other.g
        plus = (gx + gy).abs().sum(1)
        minus = (gx - gy).abs().sum(1)
        b_lo, b_hi = -0.25 * minus * minus, 0.25 * plus * plus
        coef = torch.cat([(cx * cy + 0.5 * (b_lo + b_hi))[:, None], cx[:, None] * gy + cy[:, None] * gx], 1)
        sx, sy = self.spread(), other.spread()
        r = (0.5 * (b_hi - b_lo) + self.r * (cy.abs() + sy) + other.r * (cx.abs() + sx) + self.r * other.r
             + ELEMENTWISE_MARGIN * (self.magnitude() * other.magnitude()))
        # Interval arithmetic is sometimes narrower (a wide factor times a small one).
        xl, xh = self.bounds()
        yl, yh = other.bounds()
        corners = torch.stack([xl * yl, xl * yh, xh * yl, xh * yh])
        pad = ELEMENTWISE_MARGIN * corners.abs().amax(0)
        return self._new(coef, r).narrowed(corners.amin(0) - pad, corners.amax(0) + pad)

    def square(self) -> "AffineForm":
        return self.product(self)

    # ------------------------------------------------------------------ unary functions
    def _enclosure(self, alpha, beta_lo, beta_hi, base=None) -> tuple[torch.Tensor, torch.Tensor]:
        """(mid, r) of alpha y + [beta_lo, beta_hi] [B, n]: the form alpha y + mid with
        radius r, which adds scale()'s and add_constant()'s rounding margins and the
        interval's half-width. ``base``: self.r + ELEMENTWISE_MARGIN * |y|, when known."""
        mid = 0.5 * (beta_lo + beta_hi)
        if base is None:
            base = self.r + ELEMENTWISE_MARGIN * self.magnitude()
        r = (base * alpha.abs() + ELEMENTWISE_MARGIN * ((self.c * alpha).abs() + mid.abs())
             + 0.5 * (beta_hi - beta_lo) + ELEMENTWISE_MARGIN * (beta_lo.abs() + beta_hi.abs()))
        return mid, r

    def _enclose(self, alpha, beta_lo, beta_hi) -> "AffineForm":
        """alpha y + [beta_lo, beta_hi] (valid over y's range)."""
        mid, r = self._enclosure(alpha, beta_lo, beta_hi)
        coef = self.coef * alpha[:, None, :]
        coef[:, 0] += mid
        return self._new(coef, r)

    def _relax(self, f, lo, hi, alpha, critical, ends=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Exact extremes of f(y) - alpha y over [lo, hi], padded for rounding; the
        candidates are the ends and ``critical(alpha)`` (points with f' = alpha, or NaN).
        ``ends``: f(lo), f(hi) if known."""
        flo, fhi = (f(lo), f(hi)) if ends is None else ends
        e1, e2 = flo - alpha * lo, fhi - alpha * hi
        b_lo, b_hi = torch.minimum(e1, e2), torch.maximum(e1, e2)
        for p in critical(alpha):
            ok = torch.isfinite(p) & (p >= lo) & (p <= hi)
            q = torch.where(ok, p, lo)
            val = f(q) - alpha * q
            b_lo = torch.where(ok, torch.minimum(b_lo, val), b_lo)
            b_hi = torch.where(ok, torch.maximum(b_hi, val), b_hi)
        pad = 4 * U_ROUND * (b_lo.abs() + b_hi.abs() + (alpha * lo).abs() + (alpha * hi).abs() + 1.0)
        return b_lo - pad, b_hi + pad

    def _unary(self, f, df, critical, ends=None) -> "AffineForm":
        """The narrower of the chord-slope and middle-slope enclosures of f(y), per
        quantity: alpha y + [beta_lo, beta_hi] (as _enclose builds it). The two are
        compared by their widths (_enclosure's radius plus |alpha| spread) before one of
        them is built. ``ends``: f(lo), f(hi) if known."""
        lo, hi = self.bounds()
        ends = (f(lo), f(hi)) if ends is None else ends
        width = hi - lo
        point = width <= 1e-300
        chord = torch.where(point, df(lo), (ends[1] - ends[0]) / torch.where(point, torch.ones_like(width), width))
        base = self.r + ELEMENTWISE_MARGIN * self.magnitude()  # shared by both slopes
        spread = self.spread()
        best = None
        for alpha in (chord, df(0.5 * (lo + hi))):
            b_lo, b_hi = self._relax(f, lo, hi, alpha, critical, ends)
            mid, r = self._enclosure(alpha, b_lo, b_hi, base)
            half_width = r + alpha.abs() * spread
            if best is None:
                best = [alpha, mid, r, half_width]
            else:
                keep = half_width < best[3]
                best = [torch.where(keep, new, old) for new, old in zip((alpha, mid, r, half_width), best)]
        alpha, mid, r, _ = best
        coef = self.coef * alpha[:, None, :]
        coef[:, 0] += mid
        return self._new(coef, r)

    def tanh(self) -> "AffineForm":
        def critical(alpha):  # sech^2(y) = alpha, alpha in (0, 1]
            valid = (alpha > 0) & (alpha <= 1)
            y = torch.atanh(torch.sqrt((1 - alpha.clamp(0, 1)).clamp(0, 1 - 1e-16)))
            return [torch.where(valid, y, torch.nan), torch.where(valid, -y, torch.nan)]

        lo, hi = self.bounds()
        pad = 4 * U_ROUND
        tl, th = torch.tanh(lo), torch.tanh(hi)
        out = self._unary(torch.tanh, lambda y: 1 - torch.tanh(y) ** 2, critical, (tl, th))
        return out.narrowed(tl - pad, th + pad)

    def tanh_and_slope(self) -> tuple["AffineForm", "AffineForm"]:
        """(tanh y, 1 - tanh(y)^2): the slope from the enclosure of tanh."""
        h = self.tanh()
        return h, 1.0 - h.square()

    def sin(self) -> "AffineForm":
        # sin' = cos = alpha at +-acos(alpha) + 2 pi k.
        return self._periodic(torch.sin, torch.cos,
                              lambda a: [torch.acos(a.clamp(-1, 1)), -torch.acos(a.clamp(-1, 1))])

    def cos(self) -> "AffineForm":
        # cos' = -sin = alpha at -asin(alpha) + 2 pi k and pi + asin(alpha) + 2 pi k.
        return self._periodic(torch.cos, lambda y: -torch.sin(y),
                              lambda a: [-torch.asin(a.clamp(-1, 1)), math.pi + torch.asin(a.clamp(-1, 1))])

    def _periodic(self, f, df, branches) -> "AffineForm":
        lo, _ = self.bounds()

        def critical(alpha):
            # Each branch repeats every 2 pi: take its copies from the range's low end on;
            # a range wider than 4 pi is not met here (and would only lose tightness).
            out = []
            for base in branches(alpha):
                k0 = torch.ceil((lo - base) / (2 * math.pi))
                first = base + 2 * math.pi * k0
                for j in range(3):
                    out.append(torch.where(alpha.abs() <= 1, first + 2 * math.pi * j, torch.nan))
            return out

        out = self._unary(f, df, critical)
        lo, hi = self.bounds()
        wide = (hi - lo) > 4 * math.pi
        if wide.any():  # beyond two periods: just [-1, 1]
            const = self._constant_like(torch.zeros_like(lo), torch.ones_like(lo) * (1 + 1e-15))
            out = self._new(torch.where(wide[:, None], const.coef, out.coef), torch.where(wide, const.r, out.r))
        return out

    def clip(self, lower: torch.Tensor, upper: torch.Tensor) -> "AffineForm":
        """clip(y, lower, upper) per quantity (the thrust saturation); lower, upper [n]."""
        lo, hi = self.bounds()
        L = lower.to(DTYPE)[None].expand_as(lo)
        U = upper.to(DTYPE)[None].expand_as(lo)

        def f(y):
            return torch.minimum(torch.maximum(y, L), U)

        inside = (lo >= L) & (hi <= U)
        const = (hi <= L) | (lo >= U)
        width = (hi - lo).clamp_min(1e-300)
        alpha = (f(hi) - f(lo)) / width
        # f - alpha y is piecewise linear: its extremes are at the ends and the two kinks.
        b_lo, b_hi = self._relax(f, lo, hi, alpha, lambda a: [L, U])
        relaxed = self._enclose(alpha, b_lo, b_hi)
        fixed = self._constant_like(torch.where(hi <= L, L, U))
        coef = torch.where(inside[:, None], self.coef, torch.where(const[:, None], fixed.coef, relaxed.coef))
        r = torch.where(inside, self.r, torch.where(const, fixed.r, relaxed.r))
        return self._new(coef, r)


class TaylorForm(AffineForm):
    """Second-order enclosures c + g^T s + sum_{i<=j<b} a_ij s_i s_j + [-r, r].

    The first b coordinates are the box's, with terms up to degree two; any later ones are
    fresh symbols (with_fresh_symbols) that enter linearly. ``coef`` [B, 1 + d + b(b+1)/2,
    n] holds c, g (all d coordinates) and the packed a (upper triangle, row by row).
    Products keep every term up to degree two in the box's coordinates and enclose the
    rest; tanh, sin and cos are expanded to second order around the middle of their
    input's range with a Lagrange remainder (or relaxed linearly where that is narrower).
    Where a quantity is the square of another, as 1 - h^2 in a network's tangent is, an
    affine form would push that square into its radius and let the next layer multiply it
    by |W|; here it is carried exactly."""

    __slots__ = ("_d", "_b", "_range", "_sums")

    def __init__(self, coef: torch.Tensor, r: torch.Tensor, d: int, b: int | None = None):
        super().__init__(coef, r)
        self._d, self._b = d, d if b is None else b
        self._range = self._sums = None

    def _abs_sums(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(sum |g| over the box's coordinates, over the symbols, sum |a|) [B, n], once."""
        if self._sums is None:
            absolute = self.coef.abs()
            d, b = self._d, self._b
            self._sums = (absolute[:, 1:1 + b].sum(1), absolute[:, 1 + b:1 + d].sum(1), absolute[:, 1 + d:].sum(1))
        return self._sums

    def _new(self, coef, r) -> "TaylorForm":
        return TaylorForm(coef, r, self._d, self._b)

    def _constant_like(self, value, radius=None) -> "TaylorForm":
        return TaylorForm.constant(value, self._d, radius, self._b)

    @staticmethod
    def affine_input(center: torch.Tensor, matrix: torch.Tensor, radius: torch.Tensor | None = None) -> "TaylorForm":
        B, n = center.shape
        d = matrix.shape[-1]
        coef = torch.zeros(B, 1 + d + d * (d + 1) // 2, n, dtype=DTYPE)
        coef[:, 0] = center
        coef[:, 1:1 + d] = matrix.transpose(1, 2)
        return TaylorForm(coef, torch.zeros_like(center) if radius is None else radius, d)

    @staticmethod
    def constant(value: torch.Tensor, d: int, radius: torch.Tensor | None = None,
                 b: int | None = None) -> "TaylorForm":
        b = d if b is None else b
        B, n = value.shape
        coef = torch.zeros(B, 1 + d + b * (b + 1) // 2, n, dtype=DTYPE)
        coef[:, 0] = value
        return TaylorForm(coef, torch.zeros_like(value) if radius is None else radius, d, b)

    @staticmethod
    def stack(forms: list) -> "TaylorForm":
        forms = _aligned(*forms)
        f0 = forms[0]
        return TaylorForm(torch.cat([f.coef for f in forms], -1), torch.cat([f.r for f in forms], -1), f0.d, f0._b)

    def padded(self, d: int) -> "TaylorForm":
        if d == self._d:
            return self
        B, K, n = self.coef.shape
        zeros = torch.zeros(B, d - self._d, n, dtype=self.coef.dtype)
        coef = torch.cat([self.coef[:, :1 + self._d], zeros, self.coef[:, 1 + self._d:]], 1)
        return TaylorForm(coef, self.r, d, self._b)

    def with_fresh_symbols(self) -> "TaylorForm":
        """As AffineForm.with_fresh_symbols: each radius becomes a linear symbol of its own."""
        n = self.n
        coef = torch.cat([self.coef[:, :1 + self._d], torch.diag_embed(self.r), self.coef[:, 1 + self._d:]], 1)
        return TaylorForm(coef, torch.zeros_like(self.r), self._d + n, self._b)

    @property
    def d(self) -> int:
        return self._d

    @property
    def g(self) -> torch.Tensor:
        return self.coef[:, 1:1 + self._d]

    @property
    def a(self) -> torch.Tensor:
        """The packed second-order coefficients in the box's coordinates [B, b(b+1)/2, n]."""
        return self.coef[:, 1 + self._d:]

    def _poly_range(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(lo, hi) of the polynomial part without c: each box coordinate's g_j s_j +
        a_jj s_j^2 by its exact range, the cross terms by +-|a_ij|, the symbols by +-|g|.

        g s + a s^2 spans [a - |g|, a + |g|] from s = +-1, unless its vertex -g^2 / (4 a)
        lies inside (|g| < 2 |a|). There it lowers the minimum by e = (2 |a| - |g|)^2 /
        (4 |a|) for a > 0 (-g^2 / (4 a) = a - |g| - e) and raises the maximum by e for
        a < 0. Written with clamps and signs, not torch.where: on boolean masks torch's
        CPU kernels run several times slower than its arithmetic (benchmarks/verification.py)."""
        if self._range is None:
            ad = torch.stack([self.a[:, k] for k in _packed_diagonal(self._b)], 1)
            ga, aa = self.g[:, :self._b].abs(), ad.abs()
            # e where |g| < 2 |a|, else 0 (there 2 |a| - |g| <= 0). |a| is floored at TINY,
            # which can only shrink e, by less than e <= |a| < TINY: err adds that.
            e = (2.0 * aa - ga).clamp_min_(0.0).square_().div_(aa.clamp_min(TINY).mul_(4.0))
            e_sum, e_signed = e.sum(1), (e * ad.sign()).sum(1)  # e_signed: sum over a > 0 minus a < 0
            Gb, Ge, A = self._abs_sums()
            a_sum = ad.sum(1)
            off = A - aa.sum(1) + Ge
            # Rounding: e <= |a|, so a few u of sum e lie far inside the margin on A.
            err = ELEMENTWISE_MARGIN * (Gb + Ge + A) + self._b * TINY
            self._range = (a_sum - Gb - 0.5 * (e_sum + e_signed) - off - err,
                           a_sum + Gb + 0.5 * (e_sum - e_signed) + off + err)
        return self._range

    def spread(self) -> torch.Tensor:
        """Half the width of the polynomial part's range [B, n]."""
        lo, hi = self._poly_range()
        return 0.5 * (hi - lo)

    def narrowed(self, lo: torch.Tensor, hi: torch.Tensor) -> "TaylorForm":
        """As AffineForm.narrowed, judged by the cheap width bound sum |g| + sum |a| + r."""
        Gb, Ge, A = self._abs_sums()
        use = (hi - lo) < Gb + Ge + A + self.r
        if not use.any():
            return self
        const = self._constant_like(0.5 * (lo + hi), 0.5 * (hi - lo) * (1 + 1e-15))
        return self._new(torch.where(use[:, None], const.coef, self.coef), torch.where(use, const.r, self.r))

    def magnitude(self) -> torch.Tensor:
        Gb, Ge, A = self._abs_sums()
        return self.c.abs() + Gb + Ge + A + self.r

    def bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        if self._bounds is None:
            qlo, qhi = self._poly_range()
            c = self.c
            err = ELEMENTWISE_MARGIN * (c.abs() + self.r)
            self._bounds = (c + qlo - self.r - err, c + qhi + self.r + err)
        return self._bounds

    def product(self, other: "TaylorForm") -> "TaylorForm":
        """Elementwise x * y up to degree two in the box's coordinates; the higher terms,
        the symbols' products and the remainders' are enclosed in the radius."""
        if self is not other and self.d != other.d:
            return TaylorForm.product(*_aligned(self, other))
        b = self._b
        cx, cy, gx, gy, ax, ay = self.c, other.c, self.g, other.g, self.a, other.a
        gxb = gx[:, :b]
        gyb = gxb if self is other else gy[:, :b]  # a square: _packed_outer's cheaper path
        d = self._d
        coef = torch.empty(cx.shape[0], 1 + d + b * (b + 1) // 2, cx.shape[1], dtype=DTYPE)
        torch.mul(cx, cy, out=coef[:, 0])
        torch.mul(gy, cx[:, None], out=coef[:, 1:1 + d]).addcmul_(gx, cy[:, None])
        torch.mul(ay, cx[:, None], out=coef[:, 1 + d:]).addcmul_(ax, cy[:, None])
        _add_packed_outer(coef[:, 1 + d:], gxb, gyb, b)
        Gxb, Gxe, Ax = self._abs_sums()
        Gyb, Gye, Ay = other._abs_sums()
        Px, Py = cx.abs() + Gxb + Gxe + Ax, cy.abs() + Gyb + Gye + Ay
        symbols = Gxb * Gye + Gxe * Gyb + Gxe * Gye
        r = ((Gxb + Gxe) * Ay + Ax * (Gyb + Gye) + Ax * Ay + symbols + self.r * Py + other.r * Px
             + self.r * other.r + ELEMENTWISE_MARGIN * (self.magnitude() * other.magnitude()))
        xl, xh = self.bounds()
        yl, yh = other.bounds()
        corners = torch.stack([xl * yl, xl * yh, xh * yl, xh * yh])
        pad = ELEMENTWISE_MARGIN * corners.abs().amax(0)
        return self._new(coef, r).narrowed(corners.amin(0) - pad, corners.amax(0) + pad)

    def _second_order(self, lo, hi, f0, f1, f2, m3) -> "TaylorForm":
        """f(y) = f0 + f1 (y - p) + f2 (y - p)^2 + R, p = (lo + hi) / 2, |R| <= m3 |y - p|^3 / 6."""
        return self._expansions(lo, hi, [(f0, f1, f2, m3)])[0]

    def _expansions(self, lo, hi, terms) -> list:
        """For each (f0, f1, f2, m3) of ``terms``, the second-order form of
        f0 + f1 delta + f2 delta^2 + R with delta = y - p, p = (lo + hi) / 2 and
        |R| <= m3 w^3 / 6, w = (hi - lo) / 2, built in one pass over the coefficients.

        delta = dc + L + E + Q + e (dc = c - p; L, E, Q the box-linear, symbol and
        quadratic parts, bounded by Gb, Ge and A; |e| <= r). Of delta^2 the terms up to
        degree two in the box's coordinates are kept exactly: dc^2 + 2 dc (L + E + Q) + L^2;
        the rest, 2 L E + E^2 + 2 (L + E) Q + Q^2 + 2 e delta + e^2, is at most
        2 Gb Ge + Ge^2 + 2 (Gb + Ge) A + A^2 + 2 r P + r^2 with P = |dc| + Gb + Ge + A.
        The float64 rounding of the few operations per coefficient (a few u of the terms'
        magnitudes) is covered by ELEMENTWISE_MARGIN times those magnitudes. The
        expansions share delta's sums and its outer product (tanh and its slope)."""
        b, d = self._b, self._d
        c, g, a, r = self.c, self.g, self.a, self.r
        p = 0.5 * (lo + hi)
        w = 0.5 * (hi - lo)
        dc = c - p
        Gb, Ge, A = self._abs_sums()
        P = dc.abs() + Gb + Ge + A
        rest = 2.0 * (Gb + Ge) * A + A * A + (2.0 * Gb + Ge) * Ge + r * (2.0 * P + r)
        outer = _packed_outer(g[:, :b], g[:, :b], b)  # the kept L^2
        Pr = P + r
        out = []
        for f0, f1, f2, m3 in terms:
            k1 = f1 + 2.0 * f2 * dc  # d(f0 + f1 delta + f2 delta^2)/d delta at dc
            coef = torch.empty_like(self.coef)
            coef[:, 0] = f0 + dc * (f1 + f2 * dc)
            torch.mul(g, k1[:, None], out=coef[:, 1:1 + d])
            torch.mul(a, k1[:, None], out=coef[:, 1 + d:])
            coef[:, 1 + d:].addcmul_(outer, f2[:, None])
            a1, a2 = f1.abs(), f2.abs()
            remainder = a1 * r + a2 * rest + m3 / 6.0 * w ** 3
            err = ELEMENTWISE_MARGIN * (f0.abs() + 1.0 + a1 * (Pr + w) + a2 * (Pr * Pr + w * w) + remainder)
            out.append(TaylorForm(coef, remainder + err, d, b))
        return out

    def _pick(self, first: "TaylorForm", second: "TaylorForm", keep_first=None) -> "TaylorForm":
        """Per quantity, the expansion ``first`` unless the relaxation ``second`` is less
        than half as wide: an expansion keeps how the quantity curves over the box, which
        the operations after it need, and a slightly narrower relaxation would lose it.
        Where ``keep_first`` is true, ``first`` is kept regardless."""
        lo1, hi1 = first.bounds()
        lo2, hi2 = second.bounds()
        use = 0.5 * (hi1 - lo1) <= (hi2 - lo2)
        if keep_first is not None:
            use = use | keep_first
        return self._new(torch.where(use[:, None], first.coef, second.coef), torch.where(use, first.r, second.r))

    def tanh(self) -> "TaylorForm":
        return self._tanh(False)[0]

    def tanh_and_slope(self) -> tuple["TaylorForm", "TaylorForm"]:
        """(tanh y, 1 - tanh(y)^2), the slope a network's tangent needs. Where tanh keeps
        its expansion, the slope s = sech^2 gets its own, around the same point and from
        the same delta^2: s = 1 - t^2, s' = -2 t s, s''/2 = s (3 t^2 - 1), and the third
        derivative 8 T (1 - T^2)(2 - 3 T^2) in T = tanh(y), bounded over T's range.
        Elsewhere (inputs wide enough for the relaxation to be considered) it is 1 - h^2
        of the enclosure h of tanh, as for affine forms."""
        return self._tanh(True)

    _SLOPE_CRITICAL = tuple(sign * math.sqrt(0.5 + k * math.sqrt(6720.0) / 240.0) for sign in (-1, 1) for k in (-1, 1))
    """Where sech^2's third derivative, 16 T - 40 T^3 + 24 T^5, has its extremes in T."""

    @staticmethod
    def _slope_third(T):
        """|16 T - 40 T^3 + 24 T^5|: the size of sech^2's third derivative at tanh(y) = T."""
        T2 = T * T
        return (T * (16.0 - T2 * (40.0 - 24.0 * T2))).abs()

    def _tanh(self, with_slope: bool):
        lo, hi = self.bounds()
        t = torch.tanh(0.5 * (lo + hi))
        # tanh''' = -2 + 8 t^2 - 6 t^4 in t = tanh(y); over [lo, hi], s = t^2 spans [s_lo, s_hi].
        tl, th = torch.tanh(lo), torch.tanh(hi)
        s_lo = torch.where((lo <= 0) & (hi >= 0), torch.zeros_like(lo), torch.minimum(tl * tl, th * th))
        s_hi = torch.maximum(tl * tl, th * th)

        def third(q):
            return (-2 + 8 * q - 6 * q * q).abs()

        m3 = torch.maximum(third(s_lo), third(s_hi))
        m3 = torch.where((s_lo <= 2 / 3) & (s_hi >= 2 / 3), torch.maximum(m3, torch.full_like(m3, 2 / 3)), m3)
        sech2 = 1 - t * t
        terms = [(t, sech2, -t * sech2, m3 * (1 + 1e-12) + 1e-15)]
        if with_slope:
            m3s = torch.maximum(self._slope_third(tl), self._slope_third(th))
            for point in self._SLOPE_CRITICAL:  # an extreme inside T's range (padded)
                value = float(self._slope_third(torch.tensor(point, dtype=DTYPE)))
                inside = (tl <= point + 1e-12) & (th >= point - 1e-12)
                m3s = torch.where(inside, m3s.clamp_min(value), m3s)
            terms.append((sech2, -2.0 * t * sech2, sech2 * (3.0 * t * t - 1.0), m3s * (1 + 1e-12) + 1e-13))
        forms = self._expansions(lo, hi, terms)
        narrow = (hi - lo) < self.WIDE
        h = self._pick_wide(lo, hi, forms[0], AffineForm.tanh, narrow)
        if not with_slope:
            return h, None
        slope = forms[1]
        if not bool(narrow.all()):  # where h may be the relaxation: 1 - h^2, per quantity
            cols = _wide_columns(narrow)
            part, h_part, keep = ((slope, h, narrow) if cols is None else
                                  (slope.columns(cols), h.columns(cols), narrow[:, cols]))
            fallback = 1.0 - h_part.square()
            part = self._new(torch.where(keep[:, None], part.coef, fallback.coef), torch.where(keep, part.r, fallback.r))
            slope = part if cols is None else slope.with_columns(cols, part)
        return h, slope

    def sin(self) -> "TaylorForm":
        lo, hi = self.bounds()
        p = 0.5 * (lo + hi)
        taylor = self._second_order(lo, hi, torch.sin(p), torch.cos(p), -0.5 * torch.sin(p), torch.ones_like(p))
        return self._pick_wide(lo, hi, taylor, AffineForm.sin)

    def cos(self) -> "TaylorForm":
        lo, hi = self.bounds()
        p = 0.5 * (lo + hi)
        taylor = self._second_order(lo, hi, torch.cos(p), -torch.sin(p), -0.5 * torch.cos(p), torch.ones_like(p))
        return self._pick_wide(lo, hi, taylor, AffineForm.cos)

    WIDE = 0.25
    """Inputs narrower than this everywhere keep the expansion (its remainder, ~ w^3, is
    then far below a relaxation's ~ w^2) without computing the relaxation to compare."""

    def _pick_wide(self, lo, hi, taylor: "TaylorForm", relaxation, narrow=None) -> "TaylorForm":
        # Decided per box and quantity, so a box's bounds do not depend on the others in
        # its batch; the relaxation is computed only for the quantities with a wide input
        # in some box (each quantity's enclosure is its own: the same numbers as over all).
        if narrow is None:
            narrow = (hi - lo) < self.WIDE
        if bool(narrow.all()):
            return taylor
        cols = _wide_columns(narrow)
        if cols is None:
            return self._pick(taylor, relaxation(self), keep_first=narrow)
        part = self.columns(cols)
        return taylor.with_columns(cols, part._pick(taylor.columns(cols), relaxation(part), keep_first=narrow[:, cols]))

    def to_quadratic(self) -> "QuadraticForm":
        """The scalar form (n = 1) as a QuadraticForm over all d coordinates."""
        I, J = _packed_indices(self._b)
        B = self.coef.shape[0]
        a = self.a[..., 0]
        H = torch.zeros(B, self._d, self._d, dtype=DTYPE)
        off = I != J
        H[:, I[off], J[off]] = 0.5 * a[:, off]
        H[:, J[off], I[off]] = 0.5 * a[:, off]
        H[:, I[~off], I[~off]] = a[:, ~off]
        return QuadraticForm(self.c[:, 0], self.g[..., 0], H, self.r[:, 0])


_PACKED = {}


def _wide_columns(narrow: torch.Tensor):
    """The quantities (columns of ``narrow`` [B, n]) with some box not narrow, as an
    index tensor; None when that is most of them (then all are computed)."""
    cols = (~narrow).any(0).nonzero()[:, 0]
    return None if len(cols) > narrow.shape[1] // 2 else cols


def _packed_diagonal(d: int) -> list:
    """The positions of the diagonal in the packed upper triangle (each row's first)."""
    return [i * d - i * (i - 1) // 2 for i in range(d)]


def _packed_indices(d: int):
    """(I, J): the rows and columns of the packed upper triangle of a d x d matrix."""
    if d not in _PACKED:
        _PACKED[d] = tuple(torch.triu_indices(d, d))
    return _PACKED[d]


def _packed_outer(gx: torch.Tensor, gy: torch.Tensor, d: int) -> torch.Tensor:
    """The packed coefficients of (g_x^T s)(g_y^T s): [B, d(d+1)/2, n]."""
    out = torch.zeros(gx.shape[0], d * (d + 1) // 2, gx.shape[-1], dtype=gx.dtype)
    _add_packed_outer(out, gx, gy, d)
    return out


def _add_packed_outer(out: torch.Tensor, gx: torch.Tensor, gy: torch.Tensor, d: int) -> None:
    """Adds the packed coefficients of (g_x^T s)(g_y^T s) to ``out`` [B, d(d+1)/2, n].

    Row by row of the upper triangle (the packed order): row i gets g_x,i g_y,i and, for
    j > i, g_x,i g_y,j + g_x,j g_y,i (2 g_i g_j for a square, ``gx is gy``). No
    [B, d, d, n] temporary and no gather: this runs for every product of the
    second-order forms, on the verifier's largest tensors."""
    square = gx is gy
    start = 0
    for i in range(d):
        gxi, gyi = gx[:, i:i + 1], gy[:, i:i + 1]
        row = out[:, start:start + d - i]
        row.addcmul_(gy[:, i:d], gxi)
        if i + 1 < d:
            if square:
                row[:, 1:].addcmul_(gx[:, i + 1:d], gxi)
            else:
                row[:, 1:].addcmul_(gx[:, i + 1:d], gyi)
        start += d - i


class EnclosureMath:
    """The math namespace the lander equations (landers.dynamics) take, for enclosures."""

    @staticmethod
    def sin(y: AffineForm) -> AffineForm:
        return y.sin()

    @staticmethod
    def cos(y: AffineForm) -> AffineForm:
        return y.cos()


class QuadraticForm:
    """Enclosures c + g^T s + s^T H s + [-r, r] of one scalar over B boxes, with an
    optional interval [lo, hi] known to hold too (from the factors' ranges)."""

    __slots__ = ("c", "g", "H", "r", "known")

    def __init__(self, c, g, H, r, known=None):
        self.c, self.g, self.H, self.r = c, g, H, r  # [B], [B, d], [B, d, d], [B]
        self.known = known  # (lo [B], hi [B]) or None

    def scale(self, a: float) -> "QuadraticForm":
        mag = self.c.abs() + self.g.abs().sum(-1) + self.H.abs().sum((1, 2)) + self.r
        known = None
        if self.known is not None:
            lo, hi = self.known[0] * a, self.known[1] * a
            pad = ELEMENTWISE_MARGIN * (lo.abs() + hi.abs())
            known = (torch.minimum(lo, hi) - pad, torch.maximum(lo, hi) + pad)
        return QuadraticForm(self.c * a, self.g * a, self.H * a, (self.r + ELEMENTWISE_MARGIN * mag) * abs(a), known)

    def plus_scaled(self, other: "QuadraticForm", a: float) -> "QuadraticForm":
        """self + a * other, both over the same leading symbols: the one with fewer symbols
        (V's box coordinates, say, beside V_dot's, which adds the policy's fresh symbols
        after them) is padded with zeros. Rounding: each sum of two terms is within
        ELEMENTWISE_MARGIN of their magnitudes, added to the radius."""
        b = other.scale(a)
        d = max(self.g.shape[1], b.g.shape[1])

        def padded(q):
            k = d - q.g.shape[1]
            if k == 0:
                return q.g, q.H
            return (torch.nn.functional.pad(q.g, (0, k)), torch.nn.functional.pad(q.H, (0, k, 0, k)))

        (g1, H1), (g2, H2) = padded(self), padded(b)
        mag = (self.c.abs() + self.g.abs().sum(-1) + self.H.abs().sum((1, 2)) + b.c.abs() + b.g.abs().sum(-1)
               + b.H.abs().sum((1, 2)) + self.r + b.r)
        known = None
        if self.known is not None and b.known is not None:
            lo, hi = self.known[0] + b.known[0], self.known[1] + b.known[1]
            pad = ELEMENTWISE_MARGIN * (lo.abs() + hi.abs() + self.known[0].abs() + self.known[1].abs()
                                        + b.known[0].abs() + b.known[1].abs())
            known = (lo - pad, hi + pad)
        return QuadraticForm(self.c + b.c, g1 + g2, H1 + H2, self.r + b.r + ELEMENTWISE_MARGIN * mag, known)

    def interval_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(lo, hi): each g_j s_j + H_jj s_j^2 by its exact range, cross terms by +-|H_jk|."""
        g, H = self.g, self.H
        diag = torch.diagonal(H, dim1=1, dim2=2)
        e1, e2 = g + diag, -g + diag
        lo, hi = torch.minimum(e1, e2), torch.maximum(e1, e2)
        safe = torch.where(diag != 0, diag, torch.ones_like(diag))
        inside = (diag != 0) & ((g / (2 * safe)).abs() <= 1)
        vertex = -g * g / (4 * safe)
        lo = torch.where(inside, torch.minimum(lo, vertex), lo).sum(-1)
        hi = torch.where(inside, torch.maximum(hi, vertex), hi).sum(-1)
        off = H.abs().sum((1, 2)) - diag.abs().sum(-1)
        err = ELEMENTWISE_MARGIN * (self.c.abs() + g.abs().sum(-1) + H.abs().sum((1, 2)) + self.r)
        lo, hi = self.c + lo - off - self.r - err, self.c + hi + off + self.r + err
        if self.known is not None:
            lo, hi = torch.maximum(lo, self.known[0]), torch.minimum(hi, self.known[1])
        return lo, hi

    def bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Sound (lower, upper) per box [B]: the interval bound, tightened by the dual bound."""
        lo, hi = self.interval_bounds()
        return self.tightened_lower(lo), self.tightened_upper(hi)

    def tightened_upper(self, hi: torch.Tensor, where: torch.Tensor | None = None) -> torch.Tensor:
        """``hi`` lowered by the dual bound on the boxes ``where`` (all when None)."""
        return tighten_many([(self, hi, where, None, "upper")])[0]

    def tightened_lower(self, lo: torch.Tensor, where: torch.Tensor | None = None) -> torch.Tensor:
        """``lo`` raised by the dual bound on the boxes ``where`` (all when None)."""
        return tighten_many([(self, lo, where, None, "lower")])[0]

    @staticmethod
    def cat(forms: list) -> "QuadraticForm":
        """The forms of several batches (over the same coordinates) as one batch."""
        known = None
        if all(f.known is not None for f in forms):
            known = (torch.cat([f.known[0] for f in forms]), torch.cat([f.known[1] for f in forms]))
        return QuadraticForm(*(torch.cat([getattr(f, k) for f in forms]) for k in ("c", "g", "H", "r")), known)


    def sensitivity(self) -> torch.Tensor:
        """How much each normalised coordinate moves the form [B, d] (for splitting)."""
        return self.g.abs() + self.H.abs().sum(-1) + torch.diagonal(self.H, dim1=1, dim2=2).abs()


def tighten_many(requests: list) -> list:
    """Several dual tightenings in one search over the multipliers (its cost is mostly
    per iteration, not per row). Each request is (form, bound, where, goal, side):
    ``bound`` an upper (side "upper") or lower ("lower") bound [B] of ``form``, lowered
    (raised) by the dual bound on the rows ``where`` (all when None), the search for a
    row stopping early once its bound is below ``goal`` or provably cannot get there (a
    decision's threshold: the bound stays sound, only less tight where it was already
    decided; None: never). Returns the new bounds, in order."""
    gs, Hs, cs, goals, rows = [], [], [], [], []
    for q, bound, where, goal, side in requests:
        idx = torch.arange(len(bound)) if where is None else torch.nonzero(where)[:, 0]
        # A form with a non-finite coefficient (an enclosure that failed) is not searched:
        # its interval bound, NaN or infinite, stands and decides nothing.
        finite = (torch.isfinite(q.c[idx]) & torch.isfinite(q.r[idx]) & torch.isfinite(q.g[idx]).all(-1)
                  & torch.isfinite(q.H[idx]).flatten(1).all(-1))
        idx = idx[finite]
        rows.append(idx)
        if len(idx) == 0 or q.g.shape[-1] == 0:
            continue
        sign = 1.0 if side == "upper" else -1.0
        c, r = sign * q.c[idx], q.r[idx]
        err = ELEMENTWISE_MARGIN * (c.abs() + r)
        gs.append(sign * q.g[idx])
        Hs.append(sign * q.H[idx])
        cs.append(c + r + err)
        goals.append(torch.full_like(c, math.nan) if goal is None else sign * goal - c - r - err)
    if not gs:
        return [bound for _, bound, *_ in requests]
    d = max(g.shape[-1] for g in gs)  # V has no symbols where V_dot has the policy's: zeros
    gs = [torch.nn.functional.pad(g, (0, d - g.shape[-1])) for g in gs]
    Hs = [torch.nn.functional.pad(H, (0, d - H.shape[-1], 0, d - H.shape[-1])) for H in Hs]
    qp = box_qp_upper(torch.cat(gs), torch.cat(Hs), goal=torch.cat(goals))
    ups = torch.cat(cs) + qp  # the tightened upper bound of sign * form
    out, start = [], 0
    for (q, bound, where, goal, side), idx in zip(requests, rows):
        if len(idx) == 0 or q.g.shape[-1] == 0:
            out.append(bound)
            continue
        up = ups[start:start + len(idx)]
        start += len(idx)
        new = bound.clone()
        new[idx] = torch.minimum(bound[idx], up) if side == "upper" else torch.maximum(bound[idx], -up)
        out.append(new)
    return out


def _aligned(*forms: AffineForm) -> list:
    """The forms over the same number of coordinates (fresh symbols are appended in order,
    so a form with fewer coordinates has zero weight on the later ones). Forms of
    different kinds (affine and second-order) lay out their coefficients differently and
    are refused."""
    if len({type(f) for f in forms}) > 1:
        raise TypeError(f"cannot combine enclosures of kinds {sorted({type(f).__name__ for f in forms})}")
    d = max(f.d for f in forms)
    return [f.padded(d) for f in forms]


def sum_of_products(x: AffineForm, y: AffineForm) -> QuadraticForm:
    """sum_i x_i y_i with the quadratic terms kept: the exact polynomial product of the
    affine parts (for second-order forms, everything up to degree two), the rest enclosed,
    and the interval sum of the factors' ranges as a second bound."""
    if isinstance(x, TaylorForm):
        return _taylor_sum_of_products(x, y)
    same = x is y
    x, y = _aligned(x, y)
    if same:
        y = x
    cx, cy, gx, gy = x.c, y.c, x.g, y.g
    c = (cx * cy).sum(-1)
    g = (cx[:, None] * gy + cy[:, None] * gx).sum(-1)
    M = gx @ gy.transpose(1, 2)  # [B, d, d]
    H = 0.5 * (M + M.transpose(1, 2))
    sx, sy = gx.abs().sum(1), gy.abs().sum(1)
    n = x.n
    r = (x.r * (cy.abs() + sy) + y.r * (cx.abs() + sx) + x.r * y.r).sum(-1)
    r = r + (_gamma(n) + ELEMENTWISE_MARGIN) * (x.magnitude() * y.magnitude()).sum(-1)
    return QuadraticForm(c, g, H, r, _interval_sum_of_products(x, y))


def _taylor_sum_of_products(x: "TaylorForm", y: "TaylorForm") -> QuadraticForm:
    """sum_i x_i y_i of second-order forms as one quadratic form, summed as it is built.

    Per quantity, the product keeps what TaylorForm.product keeps (c_x c_y, the linear
    terms c_x g_y + c_y g_x, and c_x a_y + c_y a_x plus the outer product of the box
    coordinates' linear parts) and encloses the same rest; the sums over the quantities
    are matrix products, with no [B, K, n] product tensor. A quantity whose interval
    product is narrower than a bound of its form's width enters as that interval.
    Rounding: the products and the n-term sums are within (ELEMENTWISE_MARGIN + 4 gamma_n)
    times the sum of the factors' magnitudes' products."""
    same = x is y
    x, y = _aligned(x, y)
    if same:
        y = x
    b, d = x._b, x._d
    cx, cy, gx, gy, ax, ay = x.c, y.c, x.g, y.g, x.a, y.a
    Gxb, Gxe, Ax = x._abs_sums()
    Gyb, Gye, Ay = y._abs_sums()
    Px, Py = cx.abs() + Gxb + Gxe + Ax, cy.abs() + Gyb + Gye + Ay
    rest = ((Gxb + Gxe) * Ay + Ax * (Gyb + Gye) + Ax * Ay + Gxb * Gye + Gxe * Gyb + Gxe * Gye
            + x.r * Py + y.r * Px + x.r * y.r)
    # The product form's width, bounded from its factors, against the interval product.
    width = cx.abs() * (Gyb + Gye + Ay) + cy.abs() * (Gxb + Gxe + Ax) + Gxb * Gyb + rest
    xl, xh = x.bounds()
    yl, yh = y.bounds()
    corners = torch.stack([xl * yl, xl * yh, xh * yl, xh * yh])  # as TaylorForm.product narrows
    p_lo, p_hi = corners.amin(0), corners.amax(0)
    pad = ELEMENTWISE_MARGIN * torch.maximum(p_lo.abs(), p_hi.abs())
    p_lo, p_hi = p_lo - pad, p_hi + pad
    interval = (p_hi - p_lo) < width
    keep = (~interval).to(DTYPE)
    mx, my = keep * cx, keep * cy  # [B, n]
    c = (mx * cy).sum(-1) + torch.where(interval, 0.5 * (p_lo + p_hi), torch.zeros_like(cx)).sum(-1)
    g = (gy @ mx[..., None] + gx @ my[..., None])[..., 0]  # [B, d]
    a = (ay @ mx[..., None] + ax @ my[..., None])[..., 0]  # [B, b(b+1)/2]
    gxb = gx[:, :b] * keep[:, None]
    M = gxb @ gy[:, :b].transpose(1, 2)  # sum_i keep_i g_x,i g_y,i^T [B, b, b]
    I, J = _packed_indices(b)
    B = cx.shape[0]
    H = torch.zeros(B, d, d, dtype=DTYPE)
    H[:, :b, :b] = 0.5 * (M + M.transpose(1, 2))
    off = I != J
    H[:, I[off], J[off]] += 0.5 * a[:, off]
    H[:, J[off], I[off]] += 0.5 * a[:, off]
    H[:, I[~off], I[~off]] += a[:, ~off]
    r = torch.where(interval, 0.5 * (p_hi - p_lo) * (1 + 1e-15), rest).sum(-1)
    mags = ((Px + x.r) * (Py + y.r)).sum(-1) + (p_lo.abs() + p_hi.abs()).sum(-1)
    r = r + (ELEMENTWISE_MARGIN + 4.0 * _gamma(x.n)) * (mags + r)
    q = QuadraticForm(c, g, H, r)
    q.known = _interval_sum_of_products(x, y)
    return q


def _interval_sum_of_products(x: AffineForm, y: AffineForm) -> tuple[torch.Tensor, torch.Tensor]:
    """Interval arithmetic on sum_i x_i y_i, exact for squares at 0: far from the target,
    where the factors are wide, it is often narrower than the forms' product."""
    xl, xh = x.bounds()
    yl, yh = y.bounds()
    if x is y:
        straddle = (xl <= 0) & (xh >= 0)
        p_lo = torch.where(straddle, torch.zeros_like(xl), torch.minimum(xl * xl, xh * xh))
        p_hi = torch.maximum(xl * xl, xh * xh)
    else:
        corners = torch.stack([xl * yl, xl * yh, xh * yl, xh * yh])
        p_lo, p_hi = corners.amin(0), corners.amax(0)
    pad = (_gamma(x.n) + ELEMENTWISE_MARGIN) * (p_lo.abs() + p_hi.abs()).sum(-1)
    return p_lo.sum(-1) - pad, p_hi.sum(-1) + pad


def box_qp_upper(g: torch.Tensor, H: torch.Tensor, iterations: int = 30,
                 goal: torch.Tensor | None = None) -> torch.Tensor:
    """A sound upper bound of g^T s + s^T H s over s in [-1, 1]^d, for a batch.

    Weak duality with diagonal multipliers lambda >= 0: for every s in the box,
    q(s) <= q(s) + sum_j lambda_j (1 - s_j^2), whose maximum over all s is
    sum(lambda) + g^T M^-1 g / 4 with M = diag(lambda) - H positive definite. lambda is
    improved by multiplicative gradient steps; the bound holds for any lambda. To be sound
    in floating point, the value is taken at the computed s0 = M^-1 g / 2 and corrected
    by |g - 2 M s0|^2 / (4 mu), mu > 0 a lower bound of M's eigenvalues.

    Args: g [B, d], H [B, d, d] symmetric; ``goal`` [B] (optional): the search stops early
    once every bound is below its goal or a feasible point's value shows it cannot get
    there. Returns [B]; +inf where no multiplier made M safely definite (the interval
    bound then stands alone).
    """
    return _sound_dual_value(g, H, _dual_search(g, H, iterations, goal))


def _dual_search(g: torch.Tensor, H: torch.Tensor, iterations: int, goal: torch.Tensor | None = None) -> torch.Tensor:
    """The multipliers lambda [B, d] with the lowest dual value seen (inf rows: none).
    With ``goal``, every 5 iterations the rows that are decided leave the search: those
    whose dual value is below their goal (with room for the sound value's correction)
    and those whose primal value, the objective at the clipped stationary point, is
    above it (no multiplier can bring them there)."""
    B, d = g.shape
    eye = torch.eye(d, dtype=DTYPE)
    top = torch.linalg.eigvalsh(H)[:, -1:]
    scale = H.abs().amax((1, 2))[:, None] + g.abs().amax(-1, keepdim=True) + 1e-300
    lam = (top.clamp_min(0) + 0.5 * g.abs().sum(-1, keepdim=True) / math.sqrt(d) + 1e-9 * scale).expand(B, d).clone()
    best_val = torch.full((B,), math.inf, dtype=DTYPE)
    best_lam = lam.clone()
    rows = None  # the rows still searched (None: all)
    gs, Hs, scales, val_best = g, H, scale, best_val.clone()
    lower = torch.full((B,), -math.inf, dtype=DTYPE)
    for it in range(iterations):
        L, info = torch.linalg.cholesky_ex(torch.diag_embed(lam) - Hs)
        ok = info == 0
        y = torch.cholesky_solve(gs[..., None], torch.where(ok[:, None, None], L, eye))[..., 0]
        val = lam.sum(-1) + 0.25 * (gs * y).sum(-1)
        improve = ok & (val < val_best)
        val_best = torch.where(improve, val, val_best)
        if rows is None:
            best_lam = torch.where(improve[:, None], lam, best_lam)
        else:
            best_lam[rows] = torch.where(improve[:, None], lam, best_lam[rows])
        if goal is not None and it % 5 == 4 and it + 1 < iterations:
            s = (0.5 * y).clamp(-1, 1)  # a point of the box: q(s) <= max q
            primal = torch.where(ok, (gs * s).sum(-1) + (s * (Hs @ s[..., None])[..., 0]).sum(-1), -math.inf)
            lower = torch.maximum(lower, primal)
            room = 1e-6 * (val_best.abs() + goal.abs())
            going = ~((val_best + room <= goal) | (lower > goal))
            _store(best_val, rows, val_best)
            if not bool(going.any()):
                rows = torch.zeros(0, dtype=torch.long)
                break
            if not bool(going.all()):
                keep = torch.nonzero(going)[:, 0]
                rows = keep if rows is None else rows[keep]
                gs, Hs, scales, val_best, lower, goal = gs[keep], Hs[keep], scales[keep], val_best[keep], lower[keep], goal[keep]
                lam, y, ok = lam[keep], y[keep], ok[keep]
        # d(value)/d lambda_j = 1 - (y_j / 2)^2; an indefinite M doubles lambda.
        grad = 1 - 0.25 * y * y
        step = torch.where(ok[:, None], torch.exp((-0.5 * grad).clamp(-1, 1)), torch.full_like(lam, 2.0))
        lam = torch.maximum(lam * step, 1e-12 * scales)
    _store(best_val, rows, val_best)
    return torch.where(torch.isfinite(best_val)[:, None], best_lam, torch.full_like(best_lam, math.inf))


def _store(full: torch.Tensor, rows, part: torch.Tensor) -> None:
    """full[rows] = part (rows None: all rows)."""
    if rows is None:
        full.copy_(part)
    elif len(rows):
        full[rows] = part


def _sound_dual_value(g: torch.Tensor, H: torch.Tensor, lam: torch.Tensor) -> torch.Tensor:
    """sum(lambda) + max over all s of (g^T s - s^T M s), M = diag(lambda) - H, bounded
    above soundly; +inf where M is not safely definite."""
    B, d = g.shape
    eye = torch.eye(d, dtype=DTYPE)
    finite = torch.isfinite(lam).all(-1)
    lam = torch.where(finite[:, None], lam, torch.ones_like(lam))
    M = torch.diag_embed(lam) - H
    mu = 0.5 * torch.linalg.eigvalsh(M)[:, 0]
    # mu bounds M's spectrum from below when M - mu I still factors, with room to spare.
    _, info = torch.linalg.cholesky_ex(M - mu[:, None, None] * eye)
    ok = finite & (mu > 1e-12 * (M.abs().amax((1, 2)) + 1e-300)) & (info == 0)
    Ls, _ = torch.linalg.cholesky_ex(torch.where(ok[:, None, None], M, eye))
    s0 = 0.5 * torch.cholesky_solve(g[..., None], Ls)[..., 0]
    Ms0 = (M @ s0[..., None])[..., 0]
    value = lam.sum(-1) + (g * s0).sum(-1) - (s0 * Ms0).sum(-1)
    res = g - 2 * Ms0
    correction = (res * res).sum(-1) / (4 * mu.clamp_min(1e-300))
    mag = lam.abs().sum(-1) + (g.abs() * s0.abs()).sum(-1) \
        + (s0.abs() * (M.abs() @ s0.abs()[..., None])[..., 0]).sum(-1)
    bound = value + correction + _gamma(2 * d) * mag
    return torch.where(ok, bound, torch.full_like(bound, math.inf))
