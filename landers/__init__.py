"""Pinpoint landers: Drake plants, their batched torch twins and their specs.

The dynamics of each lander are written exactly once, in :mod:`landers.dynamics`,
as functions over scalar-like elements; the Drake LeafSystems (float, AutoDiffXd,
Expression) and the torch twin both call those functions.
"""

import os as _os

# Thread counts fixed before torch (and its OpenMP and MKL) load: with dynamic teams the
# runtime may use fewer threads than torch asks for, and a reduction split over fewer
# threads sums in another order. Two fresh-clone runs of the same quick study once
# differed from the cloning's first epoch on (README, "Set-up"). A value already set in
# the environment is kept.
_os.environ.setdefault("OMP_DYNAMIC", "FALSE")
_os.environ.setdefault("MKL_DYNAMIC", "FALSE")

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
