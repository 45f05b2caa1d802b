"""The analytic swing cone: the exact valid set the maps learn, and its exact projection.

A limb points along ``axis`` in its own (child) frame. An orientation ``q`` takes it to
``rotate(q, axis)``; the *swing angle* is the angle between that direction and ``axis``
itself, so the neutral pose is the identity and the cone is centred on the limb's rest
direction. Valid orientations swing at most ``half_angle_deg``, in any azimuth.

Twist about the limb is handled in one of two named ways (``TwistMode``):

* ``"zero"``: the paper's model. Valid orientations are pure swings (twist held at zero),
  as in the training data. The nearest valid orientation drops the twist component and
  clamps the swing.
* ``"free"``: twist is unconstrained. ``q = swing * twist``; the swing is clamped and the
  twist kept. This is exactly the nearest valid rotation: the correction is the smallest
  rotation that brings the limb back onto the cone.

In both modes the projection is exact in the geodesic metric (tests check it by brute
force), and a valid input comes back bit-for-bit unchanged.

The projection is written once per execution model: :func:`cone_project_floats` for one
quaternion in plain floats (the per-step Python path calls it, and the numba kernels
compile it as it is), and :func:`cone_nearest` for arrays, with an ``xp`` argument so
that NumPy and ``jax.numpy`` share the body.
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar, Literal, get_args

import numpy as np

from . import quaternion as quat
from .arrays import real_array, real_number

__all__ = [
    "SwingCone",
    "ConeParams",
    "TwistMode",
    "TWIST_MODES",
    "orthonormal_basis",
    "cone_nearest",
    "cone_project_floats",
]

TwistMode = Literal["zero", "free"]
TWIST_MODES: tuple[str, ...] = get_args(TwistMode)  # the choices, written once


_RAD2DEG = 180.0 / math.pi  # math.degrees' factor


def cone_project_floats(q, axis, free, half, cos_half, sin_half, tol_deg):
    """The cone's projection of one unit quaternion, in plain floats: ``(moved, out)``.

    Args:
        q: 4 floats (w first), unit.
        axis: the cone's unit axis, 3 floats.
        free: True for ``twist="free"`` (keep the twist), False for ``"zero"``.
        half, cos_half, sin_half: the half-angle (radians), ``cos(half / 2)`` and
            ``sin(half / 2)``.
        tol_deg: violations up to this many degrees count as valid.

    Returns:
        ``(False, q)`` where ``q`` is valid (within ``tol_deg``), else ``(True, p)`` with
        ``p`` the nearest valid orientation in ``q``'s hemisphere, as 4 floats.

    Arithmetic, ``math`` and tuples only, so that numba compiles it as it is.
    """
    sign = -1.0 if quat.flips_floats(q) else 1.0
    w, x, y, z = sign * q[0], sign * q[1], sign * q[2], sign * q[3]
    if free:
        swing, twist = quat.swing_twist_floats((w, x, y, z), axis)
        sw, sx, sy, sz = swing
    else:
        twist = (1.0, 0.0, 0.0, 0.0)
        ax, ay, az = axis
        p = x * ax + y * ay + z * az
        sw, sx, sy, sz = w, x - p * ax, y - p * ay, z - p * az
        n = math.sqrt(sw * sw + sx * sx + sy * sy + sz * sz)
        if n < 1e-12:  # a half-turn pure twist: every swing is equally near
            sw, sx, sy, sz = 1.0, 0.0, 0.0, 0.0
        else:
            sw, sx, sy, sz = sw / n, sx / n, sy / n, sz / n
    sn = math.sqrt(sx * sx + sy * sy + sz * sz)
    if 2.0 * math.atan2(sn, sw) > half:
        k = sin_half / sn if sn > 0.0 else 0.0
        sw, sx, sy, sz = cos_half, sx * k, sy * k, sz * k
    if free:
        sw, sx, sy, sz = quat.mul_floats((sw, sx, sy, sz), twist)
    ow, ox, oy, oz = sign * sw, sign * sx, sign * sy, sign * sz  # the input's hemisphere
    # the geodesic angle between input and output, as quat.geodesic_angle computes it
    iw, ix, iy, iz = q
    rw, rx, ry, rz = quat.mul_floats((iw, -ix, -iy, -iz), (ow, ox, oy, oz))
    viol = 2.0 * math.atan2(math.sqrt(rx * rx + ry * ry + rz * rz), abs(rw)) * _RAD2DEG
    if viol <= tol_deg:
        return False, (iw, ix, iy, iz)
    if iw * ow + ix * ox + iy * oy + iz * oz < 0.0:
        ow, ox, oy, oz = -ow, -ox, -oy, -oz
    return True, (ow, ox, oy, oz)


def cone_nearest(q, axis, free: bool, half, *, xp=np):
    """The nearest valid orientation of each unit ``q (..., 4)`` for the cone of unit
    ``axis (3,)`` and half-angle ``half`` (radians), in ``q``'s hemisphere, without the
    validity tolerance (:meth:`SwingCone.project` applies it). ``xp``: NumPy or
    ``jax.numpy``; the array form of :func:`cone_project_floats`."""
    a = xp.asarray(axis)
    qc = quat.canonical(q, xp=xp)
    if free:
        swing, twist = quat.swing_twist(qc, a, xp=xp)
    else:
        # Nearest pure swing: drop the vector part along the axis and renormalise.
        v = qc[..., 1:]
        swing = xp.concatenate([qc[..., :1], v - (v @ a)[..., None] * a], axis=-1)
        n2 = xp.sum(swing * swing, axis=-1, keepdims=True)
        flat = n2 < 1e-24  # a half-turn pure twist: every swing is equally near
        n = xp.sqrt(xp.where(flat, 1.0, n2))  # (a finite gradient there too)
        one = xp.asarray([1.0, 0.0, 0.0, 0.0], dtype=swing.dtype)
        swing = xp.where(flat, one, swing / n)
        twist = None
    sv = swing[..., 1:]
    # |sv| whose gradient stays finite at no swing (the cone's centre, where a rollout
    # starts: the plain square root's infinite slope made JAX's gradient NaN)
    s = quat.sqrt_finite_slope(xp.sum(sv * sv, axis=-1, keepdims=True), xp=xp)
    theta = 2.0 * xp.arctan2(s, swing[..., :1])
    clamp = theta > half
    unit_axis = sv / xp.where(s > 0.0, s, 1.0)
    clamped = xp.concatenate(
        [xp.full_like(s, xp.cos(0.5 * half)), xp.sin(0.5 * half) * unit_axis], axis=-1
    )
    swing = xp.where(clamp, clamped, swing)
    out = swing if twist is None else quat.multiply(swing, twist, xp=xp)
    return quat.same_hemisphere(out, q, xp=xp)


@dataclasses.dataclass(frozen=True)
class ConeParams:
    """What an engine needs to run a :class:`SwingCone` (:meth:`SwingCone.engine_params`).

    Attributes:
        axis: unit 3-vector, float64 (read-only).
        half_angle: radians; ``cos_half``, ``sin_half``: of half of it.
        free_twist: True for ``twist="free"``.
        tol_deg: violations up to this many degrees count as valid.
    """

    axis: np.ndarray
    half_angle: float
    cos_half: float
    sin_half: float
    free_twist: bool
    tol_deg: float


def orthonormal_basis(axis) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors ``e1, e2`` with ``(e1, e2, axis)`` right-handed and orthonormal.

    The choice is deterministic, so azimuths measured with it are reproducible. A unit
    ``axis`` is used as given; another non-zero one is scaled to unit length first.

    Raises:
        GeometryError: ``axis`` is not 3 finite numbers, or is zero.
    """
    unit = quat.unit_vector(axis, name="axis")
    a = np.asarray(axis, dtype=np.float64)
    if not abs(float(a @ a) - 1.0) <= 1e-12:  # (bit for bit where it is already unit)
        a = unit
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = quat.cross(helper, a)
    e1 /= np.linalg.norm(e1)
    e2 = quat.cross(a, e1)
    return e1, e2


@dataclasses.dataclass(frozen=True)
class SwingCone:
    """A circular swing cone about a limb axis.

    Attributes:
        half_angle_deg: largest swing of the limb from ``axis``, degrees, in ``(0, 180]``.
            The paper's "range of 90°" is read as the apex angle: the default is 45°.
        axis: the limb axis in the child frame, a unit 3-vector (also the neutral
            direction). Default ``+z``.
        twist: ``"zero"`` (the paper's model: twist held at zero) or ``"free"``.
        tol_deg: violations up to this many degrees count as valid (and are left alone).
    """

    half_angle_deg: float = 45.0
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    twist: TwistMode = "zero"
    tol_deg: float = 1e-6

    #: The engine kind (see :mod:`jointlimit.som.limiter`): engines run a cone from
    #: :meth:`engine_params` alone.
    kind: ClassVar[str] = "cone"

    def __post_init__(self):
        try:
            # float(True) is 1.0 and float("45") 45.0: a number is wanted
            if isinstance(self.half_angle_deg, bool | np.bool_ | str | bytes):
                raise TypeError("half_angle_deg")
            h = float(self.half_angle_deg)
        except (TypeError, ValueError, OverflowError):  # (an int past the floats)
            h = math.nan
        if not np.isfinite(h) or not 0.0 < h <= 180.0:
            raise quat.GeometryError(
                f"half_angle_deg must be in (0, 180]; got {self.half_angle_deg!r}"
            )
        object.__setattr__(self, "half_angle_deg", h)
        a = quat.unit_vector(self.axis, name="axis")  # overflow-safe; GeometryError
        object.__setattr__(self, "axis", tuple(float(x) for x in a))
        if self.twist not in TWIST_MODES:
            raise quat.GeometryError(f"twist must be one of {TWIST_MODES}; got {self.twist!r}")
        t = real_number(self.tol_deg, "tol_deg", quat.GeometryError, minimum=0.0)
        object.__setattr__(self, "tol_deg", t)

    # -- geometry -----------------------------------------------------------------------
    @property
    def half_angle(self) -> float:
        """Half-angle in radians."""
        return np.deg2rad(self.half_angle_deg)

    @property
    def axis_array(self) -> np.ndarray:
        """:attr:`axis` as a float64 array."""
        return np.asarray(self.axis)

    @property
    def holds_twist(self) -> bool:
        """True where valid orientations have zero twist (``twist="zero"``)."""
        return self.twist == "zero"

    def engine_params(self) -> ConeParams:
        """The cone's parameters for an engine (numba, JAX): see :class:`ConeParams`."""
        h = float(self.half_angle)
        axis = np.array(self.axis, dtype=np.float64)
        axis.setflags(write=False)
        return ConeParams(
            axis=axis,
            half_angle=h,
            cos_half=math.cos(0.5 * h),
            sin_half=math.sin(0.5 * h),
            free_twist=self.twist == "free",
            tol_deg=self.tol_deg,
        )

    def direction(self, q) -> np.ndarray:
        """Limb direction ``(..., 3)`` of unit quaternions ``q (..., 4)``."""
        q = quat.as_unit(q)
        return quat.rotate(q, np.broadcast_to(self.axis_array, q.shape[:-1] + (3,)))

    def polar(self, q) -> tuple[np.ndarray, np.ndarray]:
        """Swing angle and azimuth (radians) of the limb direction about ``axis``."""
        d = self.direction(q)
        e1, e2 = orthonormal_basis(self.axis_array)
        a = self.axis_array
        along = d @ a
        across = np.linalg.norm(quat.cross(a, d), axis=-1)
        return np.arctan2(across, along), np.arctan2(d @ e2, d @ e1)

    def swing_angle(self, q) -> np.ndarray:
        """Angle (radians) between the limb direction and the axis."""
        return self.polar(q)[0]

    def swing_excess_deg(self, q) -> np.ndarray:
        """Degrees by which the limb lies beyond the cone (0 inside); twist ignored."""
        return np.maximum(np.rad2deg(self.swing_angle(q)) - self.half_angle_deg, 0.0)

    def from_polar(self, theta, azimuth) -> np.ndarray:
        """Pure swings (twist 0, ``w >= 0``) taking the limb to polar angle ``theta`` and
        ``azimuth`` (radians, broadcast together) about ``axis``."""
        theta = real_array(theta, "theta", quat.GeometryError, what="angles in radians")
        azimuth = real_array(azimuth, "azimuth", quat.GeometryError, what="angles in radians")
        if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(azimuth))):
            raise quat.GeometryError("theta and azimuth must be finite")
        try:
            np.broadcast_shapes(theta.shape, azimuth.shape)
        except ValueError:
            raise quat.GeometryError(
                f"theta and azimuth have shapes {theta.shape} and {azimuth.shape}, which do "
                "not broadcast together"
            ) from None
        e1, e2 = orthonormal_basis(self.axis_array)
        # The rotation axis is axis x direction / sin(theta) = cos(az) e2 - sin(az) e1,
        # which is defined at every theta, the half-turn included.
        n = np.cos(azimuth)[..., None] * e2 - np.sin(azimuth)[..., None] * e1
        half = 0.5 * theta[..., None]
        vec = np.sin(half) * n
        w = np.broadcast_to(np.cos(half), vec.shape[:-1] + (1,))
        return np.concatenate([w, vec], axis=-1)

    # -- the Limiter protocol ------------------------------------------------------------
    def project(self, q) -> np.ndarray:
        """The exact nearest valid orientation of each ``q``, in ``q``'s hemisphere.

        Valid inputs (violation within ``tol_deg``) are returned unchanged, bit for bit.
        A single ``(4,)`` quaternion takes a scalar path (one call per physics step).
        """
        if quat.is_single(q):
            return self._project_one(q)
        q = quat.as_unit(q)
        proj = self._nearest(q)
        viol = np.rad2deg(quat.geodesic_angle(q, proj))
        return np.where((viol <= self.tol_deg)[..., None], q, proj)

    correct = project

    def violation(self, q) -> np.ndarray:
        """Geodesic angle (degrees) from ``q`` to the nearest valid orientation."""
        q = quat.as_unit(q)
        return np.rad2deg(quat.geodesic_angle(q, self._nearest(q)))

    def is_valid(self, q) -> np.ndarray:
        """True where the violation is within ``tol_deg``."""
        return self.violation(q) <= self.tol_deg

    def _project_one(self, q) -> np.ndarray:
        """:meth:`project` of one quaternion: :func:`cone_project_floats`, without
        NumPy's per-call overhead on 4 numbers."""
        h = self.half_angle
        moved, out = cone_project_floats(
            _unit_floats(q),
            self.axis,
            self.twist == "free",
            h,
            math.cos(0.5 * h),
            math.sin(0.5 * h),
            self.tol_deg,
        )
        return np.array(out) if moved else np.array(q, dtype=np.float64)

    def _nearest(self, q: np.ndarray) -> np.ndarray:
        return cone_nearest(q, self.axis_array, self.twist == "free", self.half_angle)


def _unit_floats(q) -> tuple[float, float, float, float]:
    """Four floats of one unit quaternion, with the checks of :func:`quat.as_unit`."""
    try:
        w, x, y, z = (float(v) for v in (q.tolist() if hasattr(q, "tolist") else q))
    except (TypeError, ValueError, OverflowError):
        quat.as_unit(q)  # raises the library's message
        raise
    n2 = w * w + x * x + y * y + z * z
    if not math.isfinite(n2) or abs(math.sqrt(n2) - 1.0) > quat.UNIT_TOL:
        quat.as_unit(np.array([w, x, y, z]))  # raises the library's message
    return w, x, y, z
