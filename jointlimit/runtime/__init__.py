"""Limits inside a running MuJoCo simulation: attachment, compiled kernels, C callback.

The compiled modules (``kernels``, ``ccallback``) load numba on first use, not here.
"""

from .attach import JointLimit as JointLimit
from .attach import JointLimitError as JointLimitError
from .attach import JointLimits as JointLimits
from .attach import ball_joints as ball_joints
from .attach import compiling as compiling
from .composite import CompositeJointError as CompositeJointError
from .composite import find_shoulders as find_shoulders

__all__ = [
    "JointLimit",
    "JointLimitError",
    "JointLimits",
    "ball_joints",
    "compiling",
    "CompositeJointError",
    "find_shoulders",
]
