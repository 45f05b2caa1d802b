"""Joint limits inside MJX (MuJoCo in JAX): the cone, the swing-twist limit and the maps
as pure JAX functions.

Batched simulators on accelerators (MJX, and MuJoCo Warp through it) carry MuJoCo's one
total-angle ball limit; this subpackage gives them the library's limiters instead:

* :func:`limit_params` reads a :class:`jointlimit.JointLimits` into a pytree of arrays
  (map weights, thresholds, learned boundaries, swing-twist ranges, joint frames) with
  the addresses as static data;
* :func:`limit` ``(params, qpos, qvel) -> (qpos, qvel, info)`` corrects like the numba
  engine's ``apply_batch`` (same formulas, tested equal), ``jit``- and ``vmap``-safe;
* :func:`limited_step` composes ``mjx.step`` with the limit for batched ``mjx.Data``
  (``jax.lax.scan`` rollouts); :func:`check_versions` checks that the installed
  ``mujoco`` and ``mujoco-mjx`` go together.

The limiter needs only JAX (a core dependency); the step needs ``pip install
'jointlimit[mjx]'``. ``import jointlimit`` imports neither.
"""

from .limits import DEFAULT_CANDIDATES as DEFAULT_CANDIDATES
from .limits import JointParams as JointParams
from .limits import LimitParams as LimitParams
from .limits import MJXLimitError as MJXLimitError
from .limits import limit as limit
from .limits import limit_params as limit_params
from .limits import stack_params as stack_params
from .step import MIN_MJX as MIN_MJX
from .step import MJXUnavailableError as MJXUnavailableError
from .step import check_versions as check_versions
from .step import limited_step as limited_step
from .step import unlimited_step as unlimited_step

__all__ = [
    "DEFAULT_CANDIDATES",
    "JointParams",
    "LimitParams",
    "MJXLimitError",
    "MJXUnavailableError",
    "MIN_MJX",
    "check_versions",
    "limit",
    "limit_params",
    "limited_step",
    "stack_params",
    "unlimited_step",
]
