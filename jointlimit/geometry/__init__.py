"""Rotation geometry with no simulator in it: quaternions, the swing cone, the swing-twist
limit, joint frames."""

from . import quaternion as quaternion
from .cone import TWIST_MODES as TWIST_MODES
from .cone import SwingCone as SwingCone
from .cone import orthonormal_basis as orthonormal_basis
from .hinges import HingeChain as HingeChain
from .swingtwist import SwingTwistLimit as SwingTwistLimit
from .swingtwist import fit_cone as fit_cone
from .swingtwist import fit_swingtwist as fit_swingtwist

__all__ = [
    "quaternion",
    "TWIST_MODES",
    "SwingCone",
    "orthonormal_basis",
    "HingeChain",
    "SwingTwistLimit",
    "fit_cone",
    "fit_swingtwist",
]
