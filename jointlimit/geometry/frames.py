"""A joint's frame: where a limiter's map frame sits in the joint, without MuJoCo.

A limiter works in its *map frame*: its limb axis ``a`` (``SwingCone.axis``, or the axis
a map was trained with) and the identity as the centre of the valid set. A joint has its
*limb axis* ``l`` in the child body's frame and a *neutral* orientation ``N`` (the
joint's orientation at the centre of the valid set, in the parent frame). With ``A`` the
shortest rotation taking ``a`` to ``l`` (:func:`shortest_arc`) and ``P = N A``, a joint
orientation ``q`` maps to ``q_map = P* q A`` and back as ``q = P q_map A*``: the limb's
swing from the neutral direction ``N l`` is the map's swing from ``a``, and twist about
``l`` is twist about ``a``.

After a correction the joint's angular velocity ``omega`` (child frame) loses its
component that moves the limb away from the neutral direction (the outward swing rate)
and, for a limiter that holds twist at zero, its twist rate about the limb
(:func:`clip_velocity`). Inward and tangential motion is kept.

Each formula is written once per execution model: ``*_floats`` functions for one joint in
plain floats (the per-step Python path calls them; the numba kernels compile them as they
are), and array functions with an ``xp`` argument that NumPy and ``jax.numpy`` share.
:class:`JointFrame` holds one joint's frame and offers both.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from . import quaternion as quat

__all__ = [
    "JointFrame",
    "shortest_arc",
    "to_map",
    "from_map",
    "to_map_floats",
    "from_map_floats",
    "MAX_RATE",
    "clip_velocity",
    "clip_velocity_floats",
    "rate_axes_floats",
]

#: Below this length the outward direction at the neutral direction is undefined.
_TINY = 1e-9


def _unit3(v, name: str) -> np.ndarray:
    """``v`` as a unit 3-vector (overflow-safe: :func:`quaternion.unit_vector`)."""
    try:
        return quat.unit_vector(v, name=name)
    except quat.GeometryError:
        raise quat.GeometryError(f"{name} must be a finite non-zero 3-vector; got {v!r}") from None


def shortest_arc(a, b) -> np.ndarray:
    """Unit quaternion ``(4,)`` of the smallest rotation taking direction ``a`` to ``b``.

    Both are 3-vectors (normalised here). For opposite directions the result is a
    half-turn about an axis perpendicular to ``a``, chosen deterministically.

    Raises:
        GeometryError: a vector that is not a finite non-zero 3-vector.
    """
    a = _unit3(a, "a")
    b = _unit3(b, "b")
    c = float(a @ b)
    axis = quat.cross(a, b)
    s = float(np.linalg.norm(axis))
    if s < 1e-12:
        if c > 0:
            return quat.identity()
        # opposite: a half-turn about any axis perpendicular to a
        helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        axis = quat.cross(a, helper)
        return np.concatenate([[0.0], axis / np.linalg.norm(axis)])
    return quat.from_axis_angle(axis, math.atan2(s, c))


# ------------------------------------------------------------------- one joint, floats
def to_map_floats(p, a, q) -> tuple[float, float, float, float]:
    """``P* q A`` for one orientation: 4-float ``p`` (``P``), ``a`` (``A``), ``q``."""
    return quat.mul_floats(quat.mul_floats((p[0], -p[1], -p[2], -p[3]), q), a)


def from_map_floats(p, a, q) -> tuple[float, float, float, float]:
    """``P q A*`` for one map-frame orientation (the inverse of :func:`to_map_floats`)."""
    return quat.mul_floats(quat.mul_floats(p, q), (a[0], -a[1], -a[2], -a[3]))


def rate_axes_floats(q, limb, neutral_dir):
    """``(d, k, outward)`` at orientation ``q`` (4 floats): ``d`` the limb's direction
    (parent frame; ``limb`` is the limb axis, child frame), ``k`` the unit axis (parent
    frame) about which a rotation moves ``d`` away from ``neutral_dir``, and ``outward``
    False (``k`` zero) where ``d`` lies along the neutral direction (no way is outward
    there). An angular velocity ``w`` (parent frame) swings the limb outward at ``w . k``
    and twists it at ``w . d``: the rates that :func:`clip_velocity_floats` and the
    energy-safe rule of :mod:`jointlimit.runtime.composite` bound."""
    dx, dy, dz = quat.rotate_floats(q, limb)
    nx, ny, nz = neutral_dir
    dn = dx * nx + dy * ny + dz * nz
    ux, uy, uz = dn * dx - nx, dn * dy - ny, dn * dz - nz  # away from neutral, tangent at d
    un = math.sqrt(ux * ux + uy * uy + uz * uz)
    if un > _TINY:
        ux, uy, uz = ux / un, uy / un, uz / un
        # rotating about k moves d along u
        k = (dy * uz - dz * uy, dz * ux - dx * uz, dx * uy - dy * ux)
        return (dx, dy, dz), k, True
    return (dx, dy, dz), (0.0, 0.0, 0.0), False


#: Largest governed rate (an angular velocity component or a hinge rate, rad/s) that
#: the limiters' velocity rule takes: beyond it the state has diverged, and the rule's
#: products (rate times rate, in the mass matrix's metric) could overflow into NaN. The
#: engines refuse such a state like a non-finite one and write nothing.
MAX_RATE = 1e100


def clip_velocity_floats(q, omega, limb, neutral_dir, holds_twist) -> tuple[float, float, float]:
    """:func:`clip_velocity` for one joint: ``q`` 4 floats, ``omega``, ``limb`` (the limb
    axis, child frame) and ``neutral_dir`` (the neutral direction, parent frame) 3 floats
    each; returns the clipped angular velocity (child frame)."""
    (dx, dy, dz), (kx, ky, kz), outward = rate_axes_floats(q, limb, neutral_dir)
    wx, wy, wz = quat.rotate_floats(q, omega)  # parent frame
    if outward:
        r = wx * kx + wy * ky + wz * kz
        if r > 0.0:
            wx, wy, wz = wx - r * kx, wy - r * ky, wz - r * kz
    if holds_twist:
        r = wx * dx + wy * dy + wz * dz
        wx, wy, wz = wx - r * dx, wy - r * dy, wz - r * dz
    return quat.rotate_floats((q[0], -q[1], -q[2], -q[3]), (wx, wy, wz))


# ---------------------------------------------------------------------- arrays (np / jnp)
def to_map(p, a, q, *, xp=np):
    """``P* q A`` for orientations ``q (..., 4)``; ``p``, ``a`` unit ``(4,)``."""
    return quat.multiply(quat.multiply(quat.conjugate(p, xp=xp), q, xp=xp), a, xp=xp)


def from_map(p, a, q, *, xp=np):
    """``P q A*`` for map-frame orientations ``q (..., 4)``."""
    return quat.multiply(quat.multiply(p, q, xp=xp), quat.conjugate(a, xp=xp), xp=xp)


def clip_velocity(q, omega, limb, neutral_dir, holds_twist: bool, *, xp=np):
    """Angular velocities ``omega (..., 3)`` (child frame) at orientations ``q (..., 4)``
    without their outward swing rate (and twist rate where ``holds_twist``): the array
    form of :func:`clip_velocity_floats`. ``limb``: the limb axis (child frame),
    ``neutral_dir``: the neutral direction (parent frame), unit ``(3,)`` each."""
    q = quat._array(xp, q)
    lead = q.shape[:-1] + (3,)
    d = quat.rotate(q, xp.broadcast_to(xp.asarray(limb), lead), xp=xp)
    n = xp.asarray(neutral_dir)
    w = quat.rotate(q, omega, xp=xp)  # parent frame
    u = (d @ n)[..., None] * d - n  # away from neutral, tangent at d
    un = xp.linalg.norm(u, axis=-1, keepdims=True)
    ok = un > _TINY
    u = xp.where(ok, u / xp.where(ok, un, 1.0), 0.0)
    k = quat.cross(d, u, xp=xp)  # rotating about k moves d along u
    out_rate = xp.sum(w * k, axis=-1, keepdims=True)
    w = w - xp.maximum(out_rate, 0.0) * k
    if holds_twist:
        w = w - xp.sum(w * d, axis=-1, keepdims=True) * d
    return quat.rotate(quat.conjugate(q, xp=xp), w, xp=xp)


# ------------------------------------------------------------------------ one joint's frame
@dataclasses.dataclass(frozen=True, eq=False)
class JointFrame:
    """Where a limiter's map frame sits in one joint (the module docstring's maths).

    Attributes:
        limb_axis: limb direction in the child body's frame (normalised here).
        neutral: joint orientation at the centre of the valid set, parent frame, w first
            (normalised here). Default: the identity.
        limiter_axis: the limiter's limb axis in its map frame (normalised here).
            Default ``+z``.

    Derived (read-only): ``arc`` (``A``), ``offset`` (``P = N A``), ``is_identity``
    (``A`` and ``N`` both exactly the identity: the map frame is the joint's),
    ``neutral_direction`` (``N l``, parent frame), and their plain-float tuples
    ``arc_floats``, ``offset_floats``, ``limb_floats``, ``neutral_direction_floats``.

    Raises:
        GeometryError: (a ``jointlimit.Error`` and ``ValueError``) an axis that is not a
            finite non-zero 3-vector, or a zero, NaN or infinite ``neutral`` (any
            finite size normalises, ``1e308`` entries included).
    """

    limb_axis: np.ndarray
    neutral: np.ndarray = dataclasses.field(default_factory=quat.identity)
    limiter_axis: np.ndarray = dataclasses.field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))

    def __post_init__(self):
        limb = _unit3(self.limb_axis, "limb_axis")
        lim = _unit3(self.limiter_axis, "limiter_axis")
        neutral = quat.normalize(self.neutral, name="neutral")
        if neutral.shape != (4,):
            raise quat.GeometryError(
                f"neutral must be one quaternion (4,); got shape {neutral.shape}"
            )
        arc = shortest_arc(lim, limb)
        offset = quat.multiply(neutral, arc)
        ndir = quat.rotate(neutral, limb)
        ident = bool(np.all(arc == quat.identity()) and np.all(neutral == quat.identity()))
        for name, value in (
            ("limb_axis", limb),
            ("neutral", neutral),
            ("limiter_axis", lim),
            ("arc", arc),
            ("offset", offset),
            ("neutral_direction", ndir),
        ):
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "is_identity", ident)
        object.__setattr__(self, "arc_floats", tuple(arc.tolist()))
        object.__setattr__(self, "offset_floats", tuple(offset.tolist()))
        object.__setattr__(self, "limb_floats", tuple(limb.tolist()))
        object.__setattr__(self, "neutral_direction_floats", tuple(ndir.tolist()))

    def to_map(self, q) -> np.ndarray:
        """Joint orientations ``(..., 4)`` in the limiter's map frame."""
        if self.is_identity:
            return np.asarray(q, dtype=np.float64)
        return to_map(self.offset, self.arc, q)

    def from_map(self, q) -> np.ndarray:
        """Map-frame orientations ``(..., 4)`` back in the joint's frame."""
        if self.is_identity:
            return np.asarray(q, dtype=np.float64)
        return from_map(self.offset, self.arc, q)

    def to_map_one(self, q) -> tuple:
        """:meth:`to_map` of one orientation given as 4 floats."""
        if self.is_identity:
            return tuple(q)
        return to_map_floats(self.offset_floats, self.arc_floats, q)

    def from_map_one(self, q) -> tuple:
        """:meth:`from_map` of one map-frame orientation given as 4 floats."""
        if self.is_identity:
            return tuple(q)
        return from_map_floats(self.offset_floats, self.arc_floats, q)

    def correct(self, limiter, q) -> np.ndarray:
        """Orientations ``q (..., 4)`` corrected by ``limiter`` (anything with the
        limiter protocol's ``correct``, which works in the map frame), back in the
        joint's frame and ``q``'s hemisphere; those it leaves alone come back unchanged."""
        qm = self.to_map(q)
        out = limiter.correct(qm)
        moved = ~np.all(out == qm, axis=-1)
        if not np.any(moved):
            return np.array(q, dtype=np.float64)  # a copy: never the caller's own array
        back = quat.same_hemisphere(self.from_map(out), q)
        return np.where(moved[..., None], back, q)

    def swing_deg(self, q) -> np.ndarray:
        """Angle (degrees) between the limb at orientations ``q (..., 4)`` and its
        neutral direction."""
        d = quat.rotate(q, np.broadcast_to(self.limb_axis, np.shape(q)[:-1] + (3,)))
        n = self.neutral_direction
        return np.degrees(np.arctan2(np.linalg.norm(quat.cross(d, n), axis=-1), d @ n))

    def clip_velocity(self, q, omega, holds_twist: bool) -> np.ndarray:
        """:func:`clip_velocity` with this joint's limb axis and neutral direction."""
        return clip_velocity(q, omega, self.limb_axis, self.neutral_direction, holds_twist)

    def clip_velocity_one(self, q, omega, holds_twist: bool) -> tuple:
        """:func:`clip_velocity_floats` with this joint's limb axis and neutral direction."""
        return clip_velocity_floats(
            q, omega, self.limb_floats, self.neutral_direction_floats, holds_twist
        )
