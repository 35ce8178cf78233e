"""The lander equations of motion: the single source of truth.

Each function takes the state and control as sequences of scalar-like elements
(Python floats, AutoDiffXd, symbolic Expression, or torch tensors holding a batch)
and a math namespace providing ``sin`` and ``cos`` (``pydrake.math`` or ``torch``).
It returns the list of the six state derivatives. The Drake systems in
:mod:`landers.systems` and the torch twin in :mod:`landers.torch_twin` both call
these functions, so there is no second hand-written copy of the equations.
"""

from __future__ import annotations

from typing import Any, Sequence

from landers.parameters import PointMassParameters, RigidBodyParameters


def point_mass_derivatives(
    state: Sequence[Any], thrust: Sequence[Any], params: PointMassParameters, math: Any
) -> list:
    """Point mass: r_dot = v, v_dot = u / m - [0, 0, g].

    Args:
        state: [x, y, z, vx, vy, vz] in m and m/s (z up).
        thrust: [u1, u2, u3] in N (inertial frame).
        params: mass [kg] and gravity [m/s^2].
        math: namespace with sin/cos (unused here; kept for a uniform signature).
    """
    del math
    _, _, _, vx, vy, vz = state
    u1, u2, u3 = thrust
    m = params.mass
    return [vx, vy, vz, u1 / m, u2 / m, u3 / m - params.gravity]


def rigid_body_derivatives(
    state: Sequence[Any], thrust: Sequence[Any], params: RigidBodyParameters, math: Any
) -> list:
    """Planar rigid body with an axial and a lateral thruster.

    x_dot = vx, y_dot = vy, phi_dot = omega,
    vx_dot = (u2 cos(phi) - u1 sin(phi)) / m,
    vy_dot = (u2 sin(phi) + u1 cos(phi)) / m - g,
    omega_dot = (r / J) u2.

    Args:
        state: [x, y, phi, vx, vy, omega] in m, rad, m/s, rad/s (y up).
        thrust: [u1 axial, u2 lateral] in N.
        params: mass [kg], inertia [kg m^2], moment arm [m], gravity [m/s^2].
        math: namespace with sin and cos for the element type.
    """
    _, _, phi, vx, vy, omega = state
    u1, u2 = thrust
    m = params.mass
    s = math.sin(phi)
    c = math.cos(phi)
    return [
        vx,
        vy,
        omega,
        (u2 * c - u1 * s) / m,
        (u2 * s + u1 * c) / m - params.gravity,
        (params.moment_arm / params.inertia) * u2,
    ]
