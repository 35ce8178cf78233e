"""Pinpoint landers: Drake plants, their batched torch twins and their specs.

The dynamics of each lander are written exactly once, in :mod:`landers.dynamics`,
as functions over scalar-like elements; the Drake LeafSystems (float, AutoDiffXd,
Expression) and the torch twin both call those functions.
"""

from landers.errors import InputError
from landers.parameters import PointMassParameters, RigidBodyParameters
from landers.spec import LanderSpec, LandingTolerances, get_spec, LANDER_NAMES, canonical_lander_name
from landers.systems import (
    PointMassLander,
    PointMassLander_,
    RigidBodyLander,
    RigidBodyLander_,
    make_lander,
)
from landers.torch_twin import torch_dynamics

__all__ = [
    "InputError",
    "LandingTolerances",
    "PointMassParameters",
    "RigidBodyParameters",
    "LanderSpec",
    "get_spec",
    "LANDER_NAMES",
    "canonical_lander_name",
    "PointMassLander",
    "PointMassLander_",
    "RigidBodyLander",
    "RigidBodyLander_",
    "make_lander",
    "torch_dynamics",
]
