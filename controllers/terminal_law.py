"""The terminal law: a linear-quadratic regulator the policy imitates near the target.

Why: the fuel-optimal expert lands at its final time with full authority to the last
instant, so a clone of it is a very stiff feedback near the target (on the quick point
mass, 1.2e3 s^-2 of position gain: the thrust saturates a centimetre away). No quadratic
then decreases across the landing tolerances, and a proof about landing has nothing to
stand on. Inside a terminal box B_T (``box_multiple`` times the tolerances' inscribed
box), the policy is trained to follow instead

    u = u_eq - K x,   K, S = LQR(A, B, Q, R) of the lander linearised at hover,

with Bryson's weights Q = diag(w / h_T^2) (``position_weight`` on the position axes, 1 on
the others, h_T B_T's half-widths) and R = s diag(1 / m_u^2), m_u each thruster's margin
from hover to its nearer bound; s is the smallest scale (the fastest law) that keeps
|K| h_T, the law's largest thrust change over B_T, within ``thrust_share`` of m_u. So the
law never saturates in B_T, and V = x^T S x decreases along it at every state with
V_dot = -x^T (Q + K^T R K) x. The controller stays the network: the law only shapes its
training (its expert pairs inside ``band`` times B_T are left out, so that the two
targets do not meet in a step), and the verifier's ``quadratic_lqr`` candidate is S.

A and B come from Drake: ``Linearize`` of the lander's own LeafSystem at hover; K and S
from ``LinearQuadraticRegulator``.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np

from landers.errors import InputError, raise_first_bad
from landers.spec import LanderSpec, LandingTolerances


@dataclasses.dataclass
class TerminalLawSettings:
    """Where and how the policy imitates the terminal LQR law (0: off, the paper's training)."""

    box_multiple: float = 0.0
    """B_T's half-widths as a multiple of the landing tolerances' inscribed box [-] (0: no
    terminal law; every stage then trains as the paper does)."""
    band: float = 1.5
    """Expert pairs inside band x B_T are left out of every policy stage's imitation [-]."""
    position_weight: float = 15.0
    """Bryson weight of the position axes against the others in Q [-]; larger: faster
    position loop, at the same thrust share."""
    thrust_share: float = 0.8
    """The law's largest thrust change over B_T, as a share of each thruster's margin from
    hover to its nearer bound [-]."""
    weight: float = 1.0
    """Weight of the terminal loss beside each stage's own loss [-]."""
    batch: int = 256
    """Terminal states drawn per training step [-]."""
    small_share: float = 0.5
    """Share of each batch drawn at log-uniform scales from 1 % of B_T to B_T (the rest
    uniform in B_T), so that the law's slope at the target is fitted too [-]."""
    slope_weight: float = 0.0
    """Weight of the slope match beside the terminal loss [-]: the policy's Jacobian
    d pi / dx against -K over B_T, the squared Frobenius norm of (d pi/dx + K) diag(h_T)
    over that of K diag(h_T), at the batch's states. The Jacobian funnel (certification.verification.jacobian) needs
    S J + J^T S < 0 at every state of the set, which a policy whose values follow the law
    can still miss where its slope wiggles. Taken at a quarter of each batch. 0: values
    only."""

    @property
    def enabled(self) -> bool:
        return self.box_multiple > 0

    def validate(self, section: str = "terminal_law") -> None:
        raise_first_bad(section, self, [
            ("box_multiple", self.box_multiple >= 0, "must be >= 0 (0: off)"),
            ("band", self.band >= 1, "must be >= 1"),
            ("position_weight", self.position_weight > 0, "must be > 0"),
            ("thrust_share", 0 < self.thrust_share <= 1, "must be in (0, 1]"),
            ("weight", self.weight >= 0, "must be >= 0"),
            ("batch", isinstance(self.batch, int) and self.batch >= 1, "must be an integer >= 1"),
            ("small_share", 0 <= self.small_share <= 1, "must be in [0, 1]"),
            ("slope_weight", self.slope_weight >= 0, "must be >= 0 (0: no slope match)"),
        ])


def linearized_lander(spec: LanderSpec) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of the lander's Drake LeafSystem linearised at the target, at hover thrust."""
    from pydrake.systems.primitives import Linearize

    from landers.systems import make_lander

    system = make_lander(spec.name, spec.parameters)
    context = system.CreateDefaultContext()
    context.SetContinuousState(np.asarray(spec.equilibrium, float))
    system.get_input_port(0).FixValue(context, np.asarray(spec.hover_thrust, float))
    lin = Linearize(system, context, input_port_index=system.get_input_port(0).get_index(),
                    output_port_index=system.get_output_port(0).get_index(), equilibrium_check_tolerance=1e-9)
    return np.array(lin.A()), np.array(lin.B())


class TerminalLaw:
    """u = u_eq - K x on B_T, with K and S from Drake's LQR (see the module docstring)."""

    def __init__(self, spec: LanderSpec, tolerances: LandingTolerances, settings: TerminalLawSettings):
        from pydrake.systems.controllers import LinearQuadraticRegulator

        from certification.verification.lander import tolerance_half_widths

        settings.validate()
        if not settings.enabled:
            raise InputError("terminal_law.box_multiple is 0 (off): there is no terminal law to build")
        self.spec, self.settings = spec, settings
        h = tolerance_half_widths(spec, tolerances)
        reach = np.minimum(-np.asarray(spec.domain_lower, float), np.asarray(spec.domain_upper, float))
        self.half_widths = np.minimum(settings.box_multiple * h, 0.5 * reach)
        """B_T's half-widths [state units] (at most half of the verifier's domain)."""
        self.A, self.B = linearized_lander(spec)
        w = np.ones(spec.num_states)
        w[list(spec.position_indices)] = settings.position_weight
        self.Q = np.diag(w / self.half_widths ** 2)
        u_eq = np.asarray(spec.hover_thrust, float)
        self.margin = np.minimum(u_eq - spec.control_lower, spec.control_upper - u_eq)
        if not (self.margin > 0).all():
            raise InputError(f"{spec.name}: hover thrust {u_eq} is on a thrust bound; no terminal law can hold it")
        R0 = np.diag(1.0 / self.margin ** 2)

        def peak(scale):
            return self._thrust_share(LinearQuadraticRegulator(self.A, self.B, self.Q, scale * R0)[0])

        lo, hi = 1e-8, 1e8  # peak falls as the control weight grows
        for _ in range(100):
            mid = np.sqrt(lo * hi)
            lo, hi = (mid, hi) if peak(mid) > settings.thrust_share else (lo, mid)
        if peak(hi) > settings.thrust_share * (1 + 1e-6):
            raise InputError(f"{spec.name}: no LQR law keeps its thrust within terminal_law.thrust_share "
                             f"{settings.thrust_share} over {settings.box_multiple:g} x the tolerances' box; "
                             "choose a smaller terminal_law.box_multiple")
        self.R = hi * R0
        self.K, S = LinearQuadraticRegulator(self.A, self.B, self.Q, self.R)
        self.S = 0.5 * (S + S.T)
        self.u_eq = u_eq
        # The loss's constants as float64 tensors, made once: it runs at every training step.
        import torch

        self._half_widths_t, self._K_t, self._u_eq_t = (torch.as_tensor(v, dtype=torch.float64)
                                                        for v in (self.half_widths, self.K, u_eq))
        self._floor = float((1e-3 * self.margin.min()) ** 2)

    def _thrust_share(self, K: np.ndarray) -> float:
        """The largest |K x| over B_T as a share of the thrusters' margins, max_j (|K| h_T)_j / m_j."""
        return float((np.abs(K) @ self.half_widths / self.margin).max())

    def thrust(self, X: np.ndarray) -> np.ndarray:
        """u_eq - K x at the rows of X [N] (not clipped: it stays within the bounds on B_T)."""
        return self.u_eq - np.asarray(X, float) @ self.K.T

    def inside_band(self, X: np.ndarray) -> np.ndarray:
        """Mask of the rows of X inside band x B_T (the expert pairs the stages leave out)."""
        return np.all(np.abs(np.asarray(X)) <= self.settings.band * self.half_widths, axis=1)

    def closed_loop_poles(self) -> np.ndarray:
        return np.linalg.eigvals(self.A - self.B @ self.K)

    def describe(self) -> dict:
        """What the report shows of the law."""
        poles = self.closed_loop_poles()
        M = self.Q + self.K.T @ self.R @ self.K
        return {"box_half_widths": self.half_widths.tolist(), "K": self.K.tolist(), "S": self.S.tolist(),
                "peak_thrust_share": self._thrust_share(self.K),
                "slowest_pole": float(poles.real.max()), "fastest_pole": float(poles.real.min()),
                "decay_rate": float(np.linalg.eigvals(np.linalg.solve(self.S, M)).real.min())}

    def loss(self, policy, generator, count: Optional[int] = None):
        """The terminal loss for one step: sum over controls of (pi(x) - u_law(x))^2 over
        |u_law(x) - u_eq|^2 + (1e-3 min_u m_u)^2 [-], times ``weight``, plus the slope match
        times ``slope_weight``, averaged over ``count`` fresh states of B_T
        (``small_share`` of them at log-uniform scales down to 1 % of B_T), drawn with the
        torch ``generator``. Relative, so that the law's slope at the target weighs as much
        as its values at B_T's faces."""
        import torch

        n = int(count or self.settings.batch)
        dev = next(policy.parameters()).device
        u = torch.rand(n, self.spec.num_states, generator=generator, dtype=torch.float64) * 2.0 - 1.0
        small = torch.rand(n, 1, generator=generator, dtype=torch.float64) < self.settings.small_share
        scale = torch.exp(torch.rand(n, 1, generator=generator, dtype=torch.float64) * np.log(100.0) - np.log(100.0))
        x = u * self._half_widths_t * torch.where(small, scale, torch.ones_like(scale))
        target = self._u_eq_t - x @ self._K_t.T
        denom = ((target - self._u_eq_t) ** 2).sum(1, keepdim=True) + self._floor
        x32, t32, d32 = (v.to(device=dev, dtype=torch.float32) for v in (x, target, denom))
        err = policy(x32) - t32
        value = self.settings.weight * torch.mean((err ** 2 / d32).sum(1))
        if not self.settings.slope_weight:
            return value
        J = policy.jacobian(x32[: max(1, n // 4)])  # [n / 4, n_u, n_x], analytic
        K = self._K_t.to(device=dev, dtype=torch.float32)
        h = self._half_widths_t.to(device=dev, dtype=torch.float32)
        slope = (((J + K) * h) ** 2).sum((1, 2)) / ((K * h) ** 2).sum()
        return value + self.settings.slope_weight * torch.mean(slope)


def terminal_law(spec: LanderSpec, tolerances: LandingTolerances,
                 settings: TerminalLawSettings) -> Optional[TerminalLaw]:
    """The lander's terminal law, or None when ``settings`` turn it off."""
    return TerminalLaw(spec, tolerances, settings) if settings.enabled else None
