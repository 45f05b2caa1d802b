"""Rotation geometry with no simulator in it: quaternions, the swing cone, joint frames."""

from . import quaternion as quaternion
from .cone import TWIST_MODES as TWIST_MODES
from .cone import SwingCone as SwingCone
from .cone import orthonormal_basis as orthonormal_basis

__all__ = ["quaternion", "TWIST_MODES", "SwingCone", "orthonormal_basis"]
