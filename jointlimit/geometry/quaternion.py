"""Unit-quaternion geometry over ``(..., 4)`` arrays, scalar first (MuJoCo's order).

Every function is a pure NumPy function that broadcasts over leading axes. A quaternion
``q = (w, x, y, z)`` and its negative ``-q`` are the same rotation; the distances here
(:func:`geodesic_angle`) are sign-invariant, and :func:`canonical` picks the
representative in the ``w >= 0`` hemisphere.

Functions that need a *unit* quaternion say so and check it (:func:`as_unit`); functions
that make one (:func:`normalize`, :func:`unit_vector`) refuse zero, NaN and infinite
inputs instead of returning NaN, and divide by the largest entry first where a plain
norm would overflow, so that entries near the float64 limit (``1e308``) normalise
instead of giving a zero or NaN result. Their refusals are :class:`GeometryError` (a
:class:`jointlimit.Error` and a ``ValueError``).

The array formulas (:func:`canonical`, :func:`same_hemisphere`, :func:`multiply`,
:func:`cross`, :func:`conjugate`, :func:`rotate`, :func:`swing_twist`) take an array
namespace ``xp`` (NumPy by default, ``jax.numpy`` for traced code): one body serves both.
With ``xp`` other than NumPy the input checks are left out (they cannot run on traced
values). The ``*_floats`` functions are the same formulas for one quaternion as plain
floats, for the per-step path and the numba kernels.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import Error
from .arrays import real_array

__all__ = [
    "GeometryError",
    "UNIT_TOL",
    "as_quat",
    "as_unit",
    "is_single",
    "normalize",
    "unit_vector",
    "canonical",
    "same_hemisphere",
    "multiply",
    "cross",
    "conjugate",
    "rotate",
    "from_axis_angle",
    "to_axis_angle",
    "geodesic_angle",
    "slerp",
    "sqrt_finite_slope",
    "swing_twist",
    "identity",
    "flips_floats",
    "canonical_floats",
    "mul_floats",
    "rotate_floats",
    "swing_twist_floats",
]

#: Largest accepted deviation of ``|q|`` from 1 for an input that must be a unit quaternion.
UNIT_TOL = 1e-6
#: Below this norm a quaternion (or a vector) is treated as zero.
_ZERO_NORM = 1e-12
#: :func:`as_unit`'s quick test of ``|q|^2`` keeps this share inside ``(1 +- tol)^2``, so
#: that whatever it passes the exact test of ``| |q| - 1 |`` passes too.
_BAND = 1.0 + 1e-12


class GeometryError(Error, ValueError):
    """A quaternion or vector that is not what a geometric function needs (wrong shape,
    NaN or infinite entries, zero length)."""


def _unit_rows(arr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(arr / |arr|, |arr|)`` along the last axis of finite ``arr``, without overflow or
    underflow: rows whose plain norm overflows (entries near 1e308) or underflows are
    first divided by their largest absolute entry, so they still give a unit result
    (their norm may read ``inf``). Ordinary rows take the plain formula, bit for bit.
    An all-zero row gives a norm of 0 (and NaN: the callers refuse it first)."""
    with np.errstate(over="ignore", under="ignore"):
        n = np.linalg.norm(arr, axis=-1, keepdims=True)
    odd = ~np.isfinite(n) | (n < 1e-150)
    if not np.any(odd):
        return arr / n, n
    m = np.max(np.abs(arr), axis=-1, keepdims=True)
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        s = arr / np.where(odd, m, 1.0)
        sn = np.linalg.norm(s, axis=-1, keepdims=True)
        n = np.where(odd, m * sn, n)
        return np.where(odd, s / sn, arr / np.where(odd, 1.0, n)), n


def as_quat(q, *, name: str = "q") -> np.ndarray:
    """Return ``q`` as a float64 array of shape ``(..., 4)``, checking shape and finiteness.

    Raises:
        ValueError: if the trailing axis is not 4 long or any entry is NaN or infinite.
    """
    arr = _quats(np, q, name)
    if not np.all(np.isfinite(arr)):
        bad = int(np.count_nonzero(~np.isfinite(arr).all(axis=-1)))
        raise GeometryError(f"{name} has {bad} quaternion(s) with NaN or infinite entries")
    return arr


def is_single(q) -> bool:
    """True where ``q`` has the shape ``(4,)``, one quaternion (the scalar paths'); False
    for a ragged list, which :func:`as_quat` then refuses in its own words."""
    try:
        return np.shape(q) == (4,)
    except ValueError:
        return False


def as_unit(q, *, name: str = "q", tol: float = UNIT_TOL) -> np.ndarray:
    """Return ``q`` as float64 ``(..., 4)`` after checking that every quaternion is unit.

    Raises:
        GeometryError: wrong shape, non-finite entries, or ``| |q| - 1 | > tol``.
    """
    arr = _quats(np, q, name)
    if _surely_unit(arr, tol):
        return arr
    arr = as_quat(q, name=name)
    err = np.abs(_unit_rows(arr)[1][..., 0] - 1.0)  # inf for a huge one: not unit
    bad = ~(err <= tol)  # NaN (an all-zero quaternion) counts as not unit
    if np.any(bad):
        if np.any(np.isnan(err)):  # an all-zero quaternion: no rotation at all
            zeros = int(np.count_nonzero(np.isnan(err)))
            raise GeometryError(
                f"{name} must hold unit quaternions: {zeros} {'is' if zeros == 1 else 'are'} "
                "zero, which is no rotation"
            )
        worst = float(np.max(err))
        n = int(np.count_nonzero(bad))
        raise GeometryError(
            f"{name} must hold unit quaternions: {n} have | |q| - 1 | up to {worst:.3g} "
            f"(tolerance {tol:g}); call jointlimit.geometry.quaternion.normalize first"
        )
    return arr


def _surely_unit(arr: np.ndarray, tol: float) -> bool:
    """The common case in one pass: every ``|q|^2`` well inside ``(1 +- tol)^2`` (so
    finite, and ``| |q| - 1 | <= tol``). False says only "look closer"."""
    lo, hi = (1.0 - tol) ** 2 * _BAND, (1.0 + tol) ** 2 / _BAND
    with np.errstate(over="ignore", invalid="ignore"):  # (1e300 squared: looked at closer)
        if arr.ndim == 1:  # one quaternion (a physics step's): Python floats, no temporaries
            return lo <= float(arr.dot(arr)) <= hi
        if not arr.size:
            return False
        n2 = np.einsum("...i,...i", arr, arr)
        if n2.size <= 32:  # a model's few joints: Python floats beat two reductions
            return all(lo <= x <= hi for x in n2.ravel().tolist())  # (NaN fails)
        return bool(lo <= n2.min() and n2.max() <= hi)  # (NaN fails both)


def _rotations(q, name: str) -> np.ndarray:
    """``q`` as unit quaternions: unit ones as they are, others (non-zero, finite)
    scaled to the rotations they stand for."""
    arr = _quats(np, q, name)
    return arr if _surely_unit(arr, UNIT_TOL) else normalize(arr, name=name)


def normalize(q, *, name: str = "q") -> np.ndarray:
    """Scale each quaternion to unit length (any finite size: ``(1e308, 1e308, 0, 0)``
    gives ``(0.7071, 0.7071, 0, 0)``).

    Raises:
        GeometryError: wrong shape, NaN or infinite entries, or a (near-)zero quaternion
            (norm below 1e-12).
    """
    arr = as_quat(q, name=name)
    if arr.size and np.any(np.max(np.abs(arr), axis=-1) < _ZERO_NORM / 2.0):
        raise GeometryError(
            f"{name} has a zero quaternion, which is no rotation and cannot be normalised"
        )
    unit, n = _unit_rows(arr)
    if np.any(n < _ZERO_NORM):
        raise GeometryError(
            f"{name} has a zero quaternion, which is no rotation and cannot be normalised"
        )
    return unit


def unit_vector(v, *, name: str = "v", size: int = 3) -> np.ndarray:
    """One vector of ``size`` finite numbers scaled to unit length, overflow-safe as
    :func:`normalize` (``(1e308, 1e308, 1e308)`` gives ``(1, 1, 1) / sqrt(3)``).

    Raises:
        GeometryError: not ``size`` numbers, a NaN or infinite entry, or a (near-)zero
            vector (norm below 1e-9), each named by ``name``.
    """
    a = _array(np, v, name, f"{size} numbers")
    if a.shape != (size,):
        raise GeometryError(f"{name} must be {size} numbers; got {v!r}")
    if not np.all(np.isfinite(a)):
        raise GeometryError(f"{name} must be finite; got {v!r}")
    if not np.any(a):
        raise GeometryError(f"{name} must be non-zero (a direction); got {v!r}")
    unit, n = _unit_rows(a)
    if float(n[0]) < 1e-9:
        raise GeometryError(f"{name} must be non-zero (a direction); got {v!r}")
    return unit


def identity(shape: tuple[int, ...] = ()) -> np.ndarray:
    """The identity rotation ``(1, 0, 0, 0)`` broadcast to ``shape + (4,)``."""
    out = np.zeros((*shape, 4))
    out[..., 0] = 1.0
    return out


def sqrt_finite_slope(x, *, xp=np):
    """``sqrt(x)`` of squared norms ``x >= 0``, with slope 0 rather than infinity where
    ``x == 0``: JAX's gradient through a zero norm (an unmoved joint, no swing) is then
    finite instead of NaN. NumPy's values are ``np.sqrt``'s."""
    some = x > 0.0
    return xp.where(some, xp.sqrt(xp.where(some, x, 1.0)), 0.0)


def _array(xp, a, name: str = "q", what: str = "an array of numbers"):
    """``a`` as an array of ``xp``: a plain float64 ndarray for NumPy (checked by
    :func:`~jointlimit.geometry.arrays.real_array`), the input's own dtype otherwise."""
    if xp is not np:
        return xp.asarray(a)
    return real_array(a, name, GeometryError, what=what)


def _quats(xp, a, name: str = "q"):
    """:func:`_array` of quaternions ``(..., 4)``, or one GeometryError naming the shape
    (None, a ragged list or a 0-d value too): cheap enough for every call, unlike
    :func:`as_quat`'s finiteness scan."""
    return _last_axis(xp, a, name, 4, " (w, x, y, z)")


def _vectors(xp, a, name: str):
    """:func:`_array` of 3-vectors ``(..., 3)``, checked as :func:`_quats` checks."""
    return _last_axis(xp, a, name, 3, "")


def _last_axis(xp, a, name: str, size: int, what: str):
    try:
        arr = _array(xp, a, name, f"an array of numbers of shape (..., {size})")
    except GeometryError:
        raise
    except (TypeError, ValueError, OverflowError) as exc:  # (another xp's own words)
        raise GeometryError(
            f"{name} must be an array of numbers of shape (..., {size}): {exc}"
        ) from None
    if arr.ndim == 0 or arr.shape[-1] != size:
        raise GeometryError(f"{name} must have shape (..., {size}){what}; got shape {arr.shape}")
    return arr


def _unpaired(exc: Exception, a, b, na: str, nb: str) -> Exception:
    """The GeometryError for two arrays whose batch shapes do not broadcast (called
    where their arithmetic failed, so the check costs nothing on the way that works),
    or ``exc`` itself where they do and it failed for another reason."""
    try:
        np.broadcast_shapes(a.shape[:-1], b.shape[:-1])
    except ValueError:
        return GeometryError(
            f"{na} and {nb} have batch shapes {a.shape[:-1]} and {b.shape[:-1]}, which do "
            "not broadcast together"
        )
    return exc


def canonical(q, *, xp=np) -> np.ndarray:
    """Representative of each rotation with ``w >= 0``.

    Where ``w == 0`` exactly the first non-zero of ``x, y, z`` is made positive, so that
    the result is a function of the rotation alone (:func:`flips_floats` for one).
    """
    q = _quats(xp, q)
    key = q[..., 0]
    for i in (1, 2, 3):
        key = xp.where(key == 0.0, q[..., i], key)
    return xp.where((key < 0.0)[..., None], -q, q)


def same_hemisphere(q, ref, *, xp=np) -> np.ndarray:
    """``q`` or ``-q``, whichever has a non-negative dot product with ``ref``."""
    q = _quats(xp, q)
    ref = _quats(xp, ref, "ref")
    try:
        d = xp.sum(q * ref, axis=-1, keepdims=True)
    except (TypeError, ValueError) as exc:
        raise _unpaired(exc, q, ref, "q", "ref") from None
    return xp.where(d < 0.0, -q, q)


def multiply(a, b, *, xp=np) -> np.ndarray:
    """Hamilton product ``a * b`` (apply ``b`` first, then ``a``); like ``mju_mulQuat``."""
    a = _quats(xp, a, "a")
    b = _quats(xp, b, "b")
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    try:
        return xp.stack(
            [
                aw * bw - ax * bx - ay * by - az * bz,
                aw * bx + ax * bw + ay * bz - az * by,
                aw * by - ax * bz + ay * bw + az * bx,
                aw * bz + ax * by - ay * bx + az * bw,
            ],
            axis=-1,
        )
    except (TypeError, ValueError) as exc:
        raise _unpaired(exc, a, b, "a", "b") from None


def cross(a, b, *, xp=np) -> np.ndarray:
    """Cross product of 3-vectors over the last axis (``np.cross``, without its
    per-call overhead, which dominates for the few vectors of a physics step)."""
    a = _vectors(xp, a, "a")
    b = _vectors(xp, b, "b")
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    try:
        return xp.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=-1)
    except (TypeError, ValueError) as exc:
        raise _unpaired(exc, a, b, "a", "b") from None


def conjugate(q, *, xp=np) -> np.ndarray:
    """``(w, -x, -y, -z)``: the inverse of a unit quaternion."""
    q = _quats(xp, q)
    return xp.concatenate([q[..., :1], -q[..., 1:]], axis=-1)


def rotate(q, v, *, xp=np) -> np.ndarray:
    """Rotate 3-vectors ``v (..., 3)`` by unit quaternions ``q (..., 4)`` (``mju_rotVecQuat``).

    With NumPy ``q`` is checked to be unit (:func:`as_unit`): the formula of a longer
    quaternion is no rotation.
    """
    q = as_unit(q) if xp is np else _quats(xp, q)
    v = _vectors(xp, v, "v")
    w = q[..., :1]
    u = q[..., 1:]
    # v' = v + 2 u x (u x v + w v)
    t = cross(u, v, xp=xp) + w * v
    return v + 2.0 * cross(u, t, xp=xp)


def from_axis_angle(axis, angle) -> np.ndarray:
    """Unit quaternion of a rotation by ``angle`` radians about ``axis (..., 3)``.

    The axis is normalised; a zero axis is an error.
    """
    axis = _vectors(np, axis, "axis")
    angle = _array(np, angle, "angle", "numbers")
    if not (np.all(np.isfinite(axis)) and np.all(np.isfinite(angle))):
        raise GeometryError("axis and angle must be finite")
    try:
        np.broadcast_shapes(axis.shape[:-1], angle.shape)
    except ValueError:
        raise GeometryError(
            f"axis and angle have batch shapes {axis.shape[:-1]} and {angle.shape}, which "
            "do not broadcast together"
        ) from None
    if axis.size and np.any(np.max(np.abs(axis), axis=-1) < _ZERO_NORM / 2.0):
        raise GeometryError("axis must be non-zero")
    unit, n = _unit_rows(axis)  # (1e200, 0, 0) is the x axis, not a zero one
    if np.any(n < _ZERO_NORM):
        raise GeometryError("axis must be non-zero")
    half = 0.5 * angle[..., None]
    vec = np.sin(half) * unit
    # Broadcast the scalar part too, so one angle works for many axes.
    w = np.broadcast_to(np.cos(half), vec.shape[:-1] + (1,))
    return np.concatenate([w, vec], axis=-1)


def to_axis_angle(q) -> tuple[np.ndarray, np.ndarray]:
    """Axis ``(..., 3)`` and angle ``(...)`` in ``[0, pi]`` of unit quaternions.

    The sign of ``q`` does not matter. For the identity the axis is ``(1, 0, 0)``.
    """
    q = canonical(as_unit(q))
    s = np.linalg.norm(q[..., 1:], axis=-1)
    angle = 2.0 * np.arctan2(s, q[..., 0])
    safe = np.where(s > _ZERO_NORM, s, 1.0)[..., None]
    axis = np.where((s > _ZERO_NORM)[..., None], q[..., 1:] / safe, np.array([1.0, 0.0, 0.0]))
    return axis, angle


def geodesic_angle(a, b) -> np.ndarray:
    """Rotation angle (radians, in ``[0, pi]``) between rotations ``a`` and ``b``.

    Sign-invariant: ``geodesic_angle(q, -q) == 0``. Uses ``2 atan2(|a* b|_vec, |a . b|)``,
    which stays accurate for tiny angles where ``2 acos(|a . b|)`` does not. A quaternion
    that is not unit stands for the rotation it scales to (a float32 map's weights, say);
    a zero one is an error.
    """
    a, b = _rotations(a, "a"), _rotations(b, "b")
    rel = multiply(conjugate(a), b)
    return 2.0 * np.arctan2(np.linalg.norm(rel[..., 1:], axis=-1), np.abs(rel[..., 0]))


def slerp(a, b, t) -> np.ndarray:
    """Spherical linear interpolation from ``a`` (``t = 0``) to ``b`` (``t = 1``).

    Follows the shorter arc (``b`` is flipped into ``a``'s hemisphere). ``t`` broadcasts
    against the leading axes. Nearly equal inputs fall back to normalised lerp. Inputs
    that are not unit are scaled to unit first; a zero one is an error.
    """
    a = _rotations(a, "a")
    b = same_hemisphere(_rotations(b, "b"), a)
    t = _array(np, t, "t", "numbers")[..., None]
    if not np.all(np.isfinite(t)):
        raise GeometryError("t must be finite")
    try:
        np.broadcast_shapes(t.shape, a.shape[:-1] + (1,), b.shape[:-1] + (1,))
    except ValueError:
        raise GeometryError(
            f"t of shape {t.shape[:-1]} does not broadcast against the batch shapes "
            f"{a.shape[:-1]} and {b.shape[:-1]} of a and b"
        ) from None
    d = np.clip(np.sum(a * b, axis=-1, keepdims=True), -1.0, 1.0)
    theta = np.arccos(d)
    s = np.sin(theta)
    small = s < 1e-9
    s_safe = np.where(small, 1.0, s)
    wa = np.where(small, 1.0 - t, np.sin((1.0 - t) * theta) / s_safe)
    wb = np.where(small, t, np.sin(t * theta) / s_safe)
    out = wa * a + wb * b
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def swing_twist(q, axis, *, xp=np) -> tuple[np.ndarray, np.ndarray]:
    """Split unit quaternions into ``q = swing * twist`` about a unit ``axis (3,)``.

    ``twist`` is a rotation about ``axis`` (applied first, in the child's frame) and
    ``swing`` a rotation about an axis perpendicular to ``axis``. Where the twist is
    undefined (a half-turn swing, ``w = 0`` and the vector part perpendicular to ``axis``)
    the twist is the identity. Both parts have ``w >= 0``; ``swing * twist`` equals ``q``
    up to sign. :func:`swing_twist_floats` is the same for one quaternion.
    """
    if xp is np:
        q = as_unit(q)
        a = np.asarray(axis, dtype=np.float64)
        if a.shape != (3,) or not abs(np.linalg.norm(a) - 1.0) <= UNIT_TOL:  # NaN too
            raise GeometryError(f"axis must be a unit 3-vector; got {axis!r}")
    else:
        a = xp.asarray(axis)
    q = canonical(q, xp=xp)
    p = xp.sum(q[..., 1:] * a, axis=-1, keepdims=True)
    twist = xp.concatenate([q[..., :1], p * a], axis=-1)
    n = xp.linalg.norm(twist, axis=-1, keepdims=True)
    degenerate = n < _ZERO_NORM
    one = xp.asarray([1.0, 0.0, 0.0, 0.0], dtype=twist.dtype)
    twist = xp.where(degenerate, one, twist / xp.where(degenerate, 1.0, n))
    twist = canonical(twist, xp=xp)
    swing = canonical(multiply(q, conjugate(twist, xp=xp), xp=xp), xp=xp)
    return swing, twist


# --------------------------------------------------------- one quaternion as plain floats
# A physics step corrects one joint at a time; on 4 numbers NumPy's per-call overhead
# dominates, so the single-quaternion paths use these tuple versions of the same formulas.
# They use only arithmetic, ``math`` and tuples, so numba compiles them as they are
# (``numba.njit(fn)``: jointlimit.runtime.kernels does): one source for both paths.
def flips_floats(q) -> bool:
    """True where :func:`canonical` negates ``q`` (4 floats): the first non-zero of
    ``w, x, y, z`` is negative. The sign rule of every single-quaternion path."""
    w, x, y, z = q
    return w < 0.0 or (w == 0.0 and (x < 0.0 or (x == 0.0 and (y < 0.0 or (y == 0.0 and z < 0.0)))))


def canonical_floats(q) -> tuple[float, float, float, float]:
    """:func:`canonical` of one quaternion given as 4 floats."""
    w, x, y, z = q
    if flips_floats(q):
        return (-w, -x, -y, -z)
    return (w, x, y, z)


def mul_floats(a, b) -> tuple[float, float, float, float]:
    """:func:`multiply` of two quaternions given as 4 floats each."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def rotate_floats(q, v) -> tuple[float, float, float]:
    """:func:`rotate` of one 3-vector by one unit quaternion, as floats."""
    w, x, y, z = q
    vx, vy, vz = v
    tx = y * vz - z * vy + w * vx
    ty = z * vx - x * vz + w * vy
    tz = x * vy - y * vx + w * vz
    return (
        vx + 2.0 * (y * tz - z * ty),
        vy + 2.0 * (z * tx - x * tz),
        vz + 2.0 * (x * ty - y * tx),
    )


def swing_twist_floats(q, axis) -> tuple[tuple, tuple]:
    """:func:`swing_twist` of one unit quaternion about a unit axis, as floats:
    ``((sw, sx, sy, sz), (tw, tx, ty, tz))``.

    Same conventions: both parts canonical (``w >= 0``) and an undefined twist is the
    identity.
    """
    w, x, y, z = canonical_floats(q)
    ax, ay, az = axis
    p = x * ax + y * ay + z * az
    n = math.sqrt(w * w + p * p)
    if n < _ZERO_NORM:
        twist = (1.0, 0.0, 0.0, 0.0)
    else:
        twist = canonical_floats((w / n, p * ax / n, p * ay / n, p * az / n))
    tw, tx, ty, tz = twist
    swing = canonical_floats(mul_floats((w, x, y, z), (tw, -tx, -ty, -tz)))
    return swing, twist
