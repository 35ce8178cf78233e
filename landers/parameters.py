"""Physical parameters of the two 3-DOF landers (typed, YAML-loadable)."""

from __future__ import annotations

import dataclasses

from landers.errors import InputError


@dataclasses.dataclass
class PointMassParameters:
    """Translational point-mass lander, z up.

    Source: Mulekar et al. (2023) give no mass; the authors' public code uses 1 kg.
    """

    mass: float = 1.0
    """Vehicle mass m [kg] (constant; fuel mass is not modelled)."""
    gravity: float = 9.81
    """Gravitational acceleration g [m/s^2], acting along -z."""

    def validate(self) -> None:
        if not self.mass > 0:
            raise InputError(f"PointMassParameters.mass must be > 0 kg, got {self.mass}")
        if not self.gravity >= 0:
            raise InputError(f"PointMassParameters.gravity must be >= 0, got {self.gravity}")


@dataclasses.dataclass
class RigidBodyParameters:
    """Planar rigid-body lander, y up, tilt phi from vertical.

    Source: the paper gives no m, J, r. The authors' small rigid-body code uses
    m = 1 and omega_dot = u2 / m, i.e. r / J = 1; we take m = 1 kg, r = 0.25 m,
    J = 0.25 kg m^2, which reproduces that ratio.
    """

    mass: float = 1.0
    """Vehicle mass m [kg]."""
    inertia: float = 0.25
    """Moment of inertia J about the centre of mass [kg m^2]."""
    moment_arm: float = 0.25
    """Moment arm r of the lateral thruster about the centre of mass [m]."""
    gravity: float = 9.81
    """Gravitational acceleration g [m/s^2], acting along -y."""

    def validate(self) -> None:
        for name in ("mass", "inertia", "moment_arm"):
            value = getattr(self, name)
            if not value > 0:
                raise InputError(f"RigidBodyParameters.{name} must be > 0, got {value}")
        if not self.gravity >= 0:
            raise InputError(f"RigidBodyParameters.gravity must be >= 0, got {self.gravity}")
