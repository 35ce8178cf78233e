"""Lander specs: names, bounds, equilibrium, initial-condition boxes, X_MC, symmetries,
and the landing tolerances that every later stage judges a landing by."""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

from landers.dynamics import point_mass_derivatives, rigid_body_derivatives
from landers.errors import InputError
from landers.parameters import PointMassParameters, RigidBodyParameters

LANDER_NAMES = ("point-mass", "rigid-body")


@dataclasses.dataclass(frozen=True)
class Symmetry:
    """A signed permutation g of states and controls that the lander problem is invariant
    under: f(g x, g u) = g f(x, u), and g maps the thrust bounds, the target, the
    initial-condition box, X_MC and the cost |u| onto themselves. Then g applied to an
    optimal trajectory is the optimal trajectory from g x0, so the images of expert pairs
    are expert pairs too (tested in tests/test_landers.py).

    ``state_perm[i]`` is the source index of new state i; ``state_sign[i]`` its sign.
    """

    name: str
    state_perm: tuple[int, ...]
    state_sign: tuple[float, ...]
    control_perm: tuple[int, ...]
    control_sign: tuple[float, ...]

    def states(self, X: np.ndarray) -> np.ndarray:
        return np.asarray(X)[..., list(self.state_perm)] * np.asarray(self.state_sign)

    def controls(self, U: np.ndarray) -> np.ndarray:
        return np.asarray(U)[..., list(self.control_perm)] * np.asarray(self.control_sign)


def canonical_lander_name(name: str) -> str:
    """Maps user spellings ('point_mass', 'PointMass') to 'point-mass' / 'rigid-body'."""
    key = str(name).strip().lower().replace("_", "-").replace(" ", "-")
    aliases = {"pointmass": "point-mass", "rigidbody": "rigid-body"}
    key = aliases.get(key, key)
    if key not in LANDER_NAMES:
        raise InputError(
            f"unknown lander {name!r}: choose one of {', '.join(LANDER_NAMES)}"
        )
    return key


@dataclasses.dataclass(frozen=True)
class Attitude:
    """What a lander with attitude (the planar rigid body) adds to LanderSpec.tilt_index:
    where the tilt rate is in the state, and which thruster is axial (along the body axis)
    and which lateral."""

    rate_index: int
    axial_control_index: int
    lateral_control_index: int
    rate_gain: float
    """Angular acceleration per newton of lateral thrust, r / J [rad/s^2/N]."""


@dataclasses.dataclass
class LandingTolerances:
    """When a lander has landed: |position| < position [m], |velocity| < velocity [m/s]
    (Euclidean norms over the translational axes) and, with attitude, |tilt| < tilt [rad].
    The Monte Carlo judges landings by these; the verifier proves its inner set lies in them."""

    position: float = 0.1
    velocity: float = 0.1
    tilt: float = 0.0873

    def validate(self) -> None:
        for name in ("position", "velocity", "tilt"):
            if not getattr(self, name) > 0:
                raise InputError(f"landing tolerance {name} must be > 0, got {getattr(self, name)!r}")

    def inside(self, spec: "LanderSpec", X: np.ndarray) -> np.ndarray:
        """Boolean mask of the states X [..., n_x] inside the tolerances."""
        X = np.asarray(X)
        pos = np.linalg.norm(X[..., list(spec.position_indices)], axis=-1)
        vel = np.linalg.norm(X[..., list(spec.velocity_indices)], axis=-1)
        ok = (pos < self.position) & (vel < self.velocity)
        if spec.tilt_index is not None:
            ok &= np.abs(X[..., spec.tilt_index]) < self.tilt
        return ok

    def inscribed_box(self, spec: "LanderSpec") -> tuple[np.ndarray, np.ndarray]:
        """The largest centred box (lower, upper) whose every state is inside the
        tolerances: each of the k position axes within position / sqrt(k), likewise for
        velocity, the tilt within tilt; other states (the tilt rate) unbounded."""
        hi = np.full(spec.num_states, np.inf)
        hi[list(spec.position_indices)] = self.position / np.sqrt(len(spec.position_indices))
        hi[list(spec.velocity_indices)] = self.velocity / np.sqrt(len(spec.velocity_indices))
        if spec.tilt_index is not None:
            hi[spec.tilt_index] = self.tilt
        # Strictly inside: the tolerances are strict inequalities.
        hi = np.nextafter(hi, 0.0)
        return -hi, hi


@dataclasses.dataclass(frozen=True)
class LanderSpec:
    """Everything the other packages need to know about a lander but its dynamics code.

    All arrays are float64 numpy arrays; units follow ``state_units``/``control_units``.
    """

    name: str
    state_names: tuple[str, ...]
    state_units: tuple[str, ...]
    control_names: tuple[str, ...]
    control_lower: np.ndarray  # [N]
    control_upper: np.ndarray  # [N]
    hover_thrust: np.ndarray  # u_eq [N], holds x = 0 at rest
    equilibrium: np.ndarray  # x_eq = 0 (the landing target)
    tilt_index: int | None  # index of phi in the state, rigid body only
    tilt_limit: float | None  # |phi| <= tilt_limit [rad]
    box_lower: np.ndarray  # initial-condition box (uniform)
    box_upper: np.ndarray
    xmc_sigma: np.ndarray  # X_MC: zero-mean Gaussian standard deviations
    parameters: object
    derivatives: Callable  # landers.dynamics function (state, thrust, params, math)
    phase_plane: tuple[int, int]  # state indices for the V_dot-sign phase plot
    position_indices: tuple[int, ...]  # translational position states [m]
    velocity_indices: tuple[int, ...]  # translational velocity states [m/s]
    domain_lower: np.ndarray  # the box D the verifier proves stability in: it holds the
    domain_upper: np.ndarray  # initial-condition box and the states the landings visit
    attitude: Attitude | None = None  # the rigid body's attitude (None: a point mass)
    symmetries: tuple = ()  # Symmetry maps other than the identity (see Symmetry)

    @property
    def num_states(self) -> int:
        return len(self.state_names)

    @property
    def num_controls(self) -> int:
        return len(self.control_names)

    def sample_initial_states(self, rng: np.random.Generator, count: int) -> np.ndarray:
        """Uniform samples from the initial-condition box, shape [count, n_x]."""
        return rng.uniform(self.box_lower, self.box_upper, size=(count, self.num_states))

    def sample_xmc(self, rng: np.random.Generator, count: int) -> np.ndarray:
        """Samples of X_MC: zero-mean Gaussian with ``xmc_sigma``.

        For the rigid body the tilt is resampled until |phi| <= tilt_limit
        (a truncated Gaussian), so no sample violates the state constraint.
        """
        x = rng.normal(size=(count, self.num_states)) * self.xmc_sigma
        if self.tilt_index is not None:
            i = self.tilt_index
            bad = np.abs(x[:, i]) > self.tilt_limit
            while bad.any():
                x[bad, i] = rng.normal(size=int(bad.sum())) * self.xmc_sigma[i]
                bad = np.abs(x[:, i]) > self.tilt_limit
        return x

    def symmetry_images(self, X: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(X, U) followed by their images under every symmetry: (1 + len(symmetries)) times
        the pairs, in blocks [identity, g1, g2, ...]."""
        xs, us = [np.asarray(X)], [np.asarray(U)]
        for g in self.symmetries:
            xs.append(g.states(X))
            us.append(g.controls(U))
        return np.concatenate(xs), np.concatenate(us)

    def scaled_positions(self, x: np.ndarray, factor: float) -> np.ndarray:
        """x with its position states times ``factor`` (the box is symmetric about the target)."""
        x = np.array(x, dtype=float)
        x[..., list(self.position_indices)] *= factor
        return x

    def clip_controls(self, u: np.ndarray) -> np.ndarray:
        return np.clip(u, self.control_lower, self.control_upper)

    def xmc_description(self) -> str:
        s = ", ".join(f"{n}:{v:g}" for n, v in zip(self.state_names, self.xmc_sigma))
        extra = (
            f"; |{self.state_names[self.tilt_index]}| <= {self.tilt_limit:.4f} rad (truncated)"
            if self.tilt_index is not None
            else ""
        )
        return f"X_MC Gaussian N(0, diag(sigma^2)), sigma = [{s}]{extra}"

    def box_description(self) -> str:
        s = ", ".join(
            f"{n} in [{lo:g}, {hi:g}]"
            for n, lo, hi in zip(self.state_names, self.box_lower, self.box_upper)
        )
        return f"uniform box: {s}"


def point_mass_spec(params: PointMassParameters | None = None) -> LanderSpec:
    """Point mass: bounds, box and X_MC from the authors' public code (rakmo97/StabilityAnalysis)."""
    p = params or PointMassParameters()
    p.validate()
    return LanderSpec(
        name="point-mass",
        state_names=("x", "y", "z", "vx", "vy", "vz"),
        state_units=("m", "m", "m", "m/s", "m/s", "m/s"),
        control_names=("u1", "u2", "u3"),
        control_lower=np.array([-20.0, -20.0, 0.0]),
        control_upper=np.array([20.0, 20.0, 20.0]),
        hover_thrust=np.array([0.0, 0.0, p.mass * p.gravity]),
        equilibrium=np.zeros(6),
        tilt_index=None,
        tilt_limit=None,
        box_lower=np.array([-5.0, -5.0, -20.0, -1.0, -1.0, -1.0]),
        box_upper=np.array([5.0, 5.0, 20.0, 1.0, 1.0, 1.0]),
        xmc_sigma=np.array([3.0, 3.0, 10.0, 3.0, 3.0, 3.0]),
        parameters=p,
        derivatives=point_mass_derivatives,
        phase_plane=(2, 5),
        position_indices=(0, 1, 2),
        velocity_indices=(3, 4, 5),
        # Landings from the box fall at up to ~14 m/s and swing sideways at ~6 m/s.
        domain_lower=-np.array([6.0, 6.0, 24.0, 8.0, 8.0, 16.0]),
        domain_upper=np.array([6.0, 6.0, 24.0, 8.0, 8.0, 16.0]),
        symmetries=_point_mass_symmetries(),
    )


def _point_mass_symmetries() -> tuple:
    """The 7 non-identity elements of the square's symmetry group in the x-y plane
    (mirrors x -> -x, y -> -y and the swap x <-> y). The thrust box |u1|, |u2| <= 20 N
    admits no other rotation about z."""
    out = []
    for swap in (False, True):
        for sx in (1.0, -1.0):
            for sy in (1.0, -1.0):
                if not swap and sx > 0 and sy > 0:
                    continue
                sp = (1, 0, 2, 4, 3, 5) if swap else (0, 1, 2, 3, 4, 5)
                cp = (1, 0, 2) if swap else (0, 1, 2)
                name = ("swap x-y" if swap else "") + (" mirror x" if sx < 0 else "") + (" mirror y" if sy < 0 else "")
                out.append(Symmetry(name.strip(), sp, (sx, sy, 1.0, sx, sy, 1.0), cp, (sx, sy, 1.0)))
    return tuple(out)


def rigid_body_spec(params: RigidBodyParameters | None = None) -> LanderSpec:
    """Planar rigid body.

    X_MC is our choice (the authors publish none for this lander): the point-mass
    sigmas for position and velocity, sigma_phi = 0.3 rad truncated at the 50 deg tilt
    limit, and sigma_omega = 1 rad/s (the initial-condition box's range).
    """
    p = params or RigidBodyParameters()
    p.validate()
    return LanderSpec(
        name="rigid-body",
        state_names=("x", "y", "phi", "vx", "vy", "omega"),
        state_units=("m", "m", "rad", "m/s", "m/s", "rad/s"),
        control_names=("u1", "u2"),
        control_lower=np.array([0.0, -20.0]),
        control_upper=np.array([20.0, 20.0]),
        hover_thrust=np.array([p.mass * p.gravity, 0.0]),
        equilibrium=np.zeros(6),
        tilt_index=2,
        tilt_limit=float(np.deg2rad(50.0)),
        box_lower=np.array([-5.0, -20.0, -np.pi / 10, -1.0, -1.0, -1.0]),
        box_upper=np.array([5.0, 20.0, np.pi / 10, 1.0, 1.0, 1.0]),
        xmc_sigma=np.array([3.0, 10.0, 0.3, 3.0, 3.0, 1.0]),
        parameters=p,
        derivatives=rigid_body_derivatives,
        phase_plane=(2, 5),
        position_indices=(0, 1),
        velocity_indices=(3, 4),
        # As the point mass's, with the tilt at its 50 deg limit and the tilt rate at 4 rad/s.
        domain_lower=-np.array([6.0, 24.0, np.deg2rad(50.0), 8.0, 16.0, 4.0]),
        domain_upper=np.array([6.0, 24.0, np.deg2rad(50.0), 8.0, 16.0, 4.0]),
        attitude=Attitude(rate_index=5, axial_control_index=0, lateral_control_index=1,
                          rate_gain=p.moment_arm / p.inertia),
        symmetries=(Symmetry("mirror x", (0, 1, 2, 3, 4, 5), (-1, 1, -1, -1, 1, -1), (0, 1), (1, -1)),),
    )


def get_spec(lander: str, params: object | None = None) -> LanderSpec:
    """The spec of 'point-mass' or 'rigid-body' (optionally with custom parameters)."""
    name = canonical_lander_name(lander)
    if name == "point-mass":
        if params is not None and not isinstance(params, PointMassParameters):
            raise InputError("point-mass needs PointMassParameters")
        return point_mass_spec(params)
    if params is not None and not isinstance(params, RigidBodyParameters):
        raise InputError("rigid-body needs RigidBodyParameters")
    return rigid_body_spec(params)
