"""The landers as Drake LeafSystems (scalar-type templated: float, AutoDiffXd, Expression).

Ports: input ``"thrust"`` (n_u, N), output ``"state"`` (6). The continuous state is the
full 6-vector. Time derivatives come from :mod:`landers.dynamics`.
"""

from __future__ import annotations

import copy

import numpy as np
import pydrake.math as drake_math
from pydrake.systems.framework import LeafSystem_
from pydrake.systems.scalar_conversion import TemplateSystem

from landers.parameters import PointMassParameters, RigidBodyParameters
from landers.spec import LanderSpec, canonical_lander_name, point_mass_spec, rigid_body_spec


def _declare_lander(system, spec: LanderSpec) -> None:
    system.spec = spec
    system.parameters = spec.parameters
    system.DeclareContinuousState(spec.num_states)
    system.DeclareVectorInputPort("thrust", spec.num_controls)
    system.DeclareVectorOutputPort(
        "state",
        spec.num_states,
        lambda context, output: output.SetFromVector(
            context.get_continuous_state_vector().CopyToVector()
        ),
        prerequisites_of_calc={system.xc_ticket()},
    )


def _calc_derivatives(system, context, derivatives) -> None:
    x = context.get_continuous_state_vector().CopyToVector()
    u = system.get_input_port(0).Eval(context)
    xdot = system.spec.derivatives(list(x), list(u), system.parameters, drake_math)
    derivatives.get_mutable_vector().SetFromVector(np.array(xdot, dtype=x.dtype))


@TemplateSystem.define("PointMassLander_")
def PointMassLander_(T):
    class Impl(LeafSystem_[T]):
        """Point-mass lander (3 translational DOF), z up. State [x y z vx vy vz]."""

        def _construct(self, parameters: PointMassParameters | None = None, converter=None):
            LeafSystem_[T].__init__(self, converter)
            _declare_lander(self, point_mass_spec(copy.deepcopy(parameters)))

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, other.parameters, converter=converter)

        def DoCalcTimeDerivatives(self, context, derivatives):
            _calc_derivatives(self, context, derivatives)

    return Impl


@TemplateSystem.define("RigidBodyLander_")
def RigidBodyLander_(T):
    class Impl(LeafSystem_[T]):
        """Planar rigid-body lander, y up. State [x y phi vx vy omega]."""

        def _construct(self, parameters: RigidBodyParameters | None = None, converter=None):
            LeafSystem_[T].__init__(self, converter)
            _declare_lander(self, rigid_body_spec(copy.deepcopy(parameters)))

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, other.parameters, converter=converter)

        def DoCalcTimeDerivatives(self, context, derivatives):
            _calc_derivatives(self, context, derivatives)

    return Impl


PointMassLander = PointMassLander_[None]
RigidBodyLander = RigidBodyLander_[None]


def make_lander(lander: str, parameters: object | None = None):
    """Builds the float Drake system for 'point-mass' or 'rigid-body'."""
    name = canonical_lander_name(lander)
    if name == "point-mass":
        return PointMassLander(parameters)
    return RigidBodyLander(parameters)
