"""SciPy's Rotation in MuJoCo's (w, x, y, z) order, for the reference tests."""

import numpy as np
from scipy.spatial.transform import Rotation


def _scipy_has_scalar_first() -> bool:
    try:
        Rotation.from_quat([1.0, 0.0, 0.0, 0.0], scalar_first=True)
    except TypeError:
        return False
    return True


_SCALAR_FIRST = _scipy_has_scalar_first()


def rot_from_wxyz(q) -> Rotation:
    q = np.asarray(q, dtype=np.float64)
    if _SCALAR_FIRST:
        return Rotation.from_quat(q, scalar_first=True)
    return Rotation.from_quat(q[..., [1, 2, 3, 0]])


def rot_to_wxyz(r: Rotation) -> np.ndarray:
    if _SCALAR_FIRST:
        return r.as_quat(scalar_first=True)
    return r.as_quat()[..., [3, 0, 1, 2]]
