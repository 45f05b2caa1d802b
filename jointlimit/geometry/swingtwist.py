"""An analytic swing-twist limit: an elliptical swing cone and a twist range.

This is the limit physics engines offer for a ball joint (PhysX, Jolt, Bullet): the limb
may swing inside an elliptical cone and twist about itself within ``[lo, hi]``.

Frame and decomposition
    The limb points along ``axis`` (unit, child frame). The first swing axis ``e1`` is
    perpendicular to it (``swing_axis``, by default ``+x`` made perpendicular to
    ``axis``, or ``+y`` when ``axis`` is within 26° of ``x``); the second is
    ``e2 = axis x e1``, so ``(e1, e2, axis)`` is right-handed. An orientation is split as
    ``q = swing * twist`` (:func:`jointlimit.geometry.quaternion.swing_twist`, the
    decomposition ``SwingCone(twist="free")`` uses): ``twist`` turns the limb about
    ``axis`` by the twist angle ``phi`` in ``(-180°, 180°]``, then ``swing`` rotates by
    the swing angle ``theta`` in ``[0°, 180°]`` about a unit axis ``n`` perpendicular to
    ``axis``. The *swing vector* is ``sigma = theta n = (sigma1, sigma2)`` in the
    ``(e1, e2)`` basis: ``sigma1`` is the swing about ``e1`` (it moves the limb toward
    ``-e2``), ``sigma2`` the swing about ``e2`` (toward ``+e1``).

Valid set
    ``(sigma1 / a)^2 + (sigma2 / b)^2 <= 1`` and ``lo <= phi <= hi``: half-angle ``a``
    about ``e1``, ``b`` about ``e2``. With ``a == b`` and the whole twist range this is
    ``SwingCone(a, twist="free")`` exactly.

Nearest valid orientation
    Clamping the swing and the twist separately is not the nearest valid rotation: moving
    the limb to a rim point off its own meridian turns it about itself (the swing to the
    new direction differs from the old swing by a twist), so the best twist depends on
    where on the rim the limb lands. Write the limb-frame components of ``q`` as
    ``(w, x, y, z)`` and a candidate as ``swing(h, gamma) * twist(u)`` with half-angles
    ``h = theta / 2``, ``u = phi / 2`` and the swing axis at azimuth ``gamma``. Then

        <q, p> = cos h (w cos u + z sin u)
                 + sin h (cos g (x cos u - y sin u) + sin g (x sin u + y cos u))

    and the geodesic distance is ``2 acos(max |<q, p>|)``. For a fixed swing this is
    ``P cos u + Q sin u``, maximised over the twist interval in closed form (the unclamped
    best ``atan2(Q, P)`` or the better end). The optimum of an invalid ``q`` has either
    (i) a twist at an end of the range and the swing strictly inside the cone: then the
    swing is the nearest pure swing to ``q * twist(u_end)^-1`` (closed form), or (ii) the
    swing on the rim: a one-parameter search over the rim (a grid, then golden-section
    refinement of the best local maxima, then a bisection on the sign of the rim slope,
    which locates a maximum to rounding where values alone locate it only to about the
    square root of the epsilon), with the twist in closed form. The best
    candidate of (i) and (ii), over both signs of ``q``, is the answer. Tests check it
    against a constrained optimiser over many starts.

The per-quaternion functions below use only arithmetic and NumPy ufuncs on numbers, so
the same bodies run on plain floats (one joint per physics step; numba can compile them)
and on NumPy arrays (a batch).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import ClassVar

import numpy as np

from ..errors import Error
from . import quaternion as quat
from .arrays import real_number
from .cone import SwingCone
from .search import GOLD, golden_max

__all__ = [
    "SwingTwistLimit",
    "SwingTwistParams",
    "SwingTwistError",
    "swing_frame",
    "swing_twist_angles",
    "from_swing_twist_angles",
    "fit_swingtwist",
    "fit_cone",
    "ellipse_solid_angle",
]

#: Rim samples of the grid search before refinement.
RIM_GRID = 128
#: Local maxima of the rim grid refined by golden section.
RIM_REFINE = 3
#: Golden-section steps (the bracket shrinks by 0.618 each: 2 grid cells to ~7e-6 rad);
#: the best maximum is then located to rounding by a bisection on the rim slope.
GOLDEN_STEPS = 20
_GOLD = GOLD  # (the scalar search below is compiled by numba: no function argument)
#: Half-width (rim parameter, radians) of the bracket around the golden section's answer
#: that the bisection on the rim slope searches, and its halvings: in float64 the golden
#: bracket is ~7e-6 wide, so 4e-5 / 2**32 ~ 1e-14; in float32 (the JAX limiter) values
#: locate a maximum only to ~2e-4, so a wider bracket to float32 rounding.
REFINE_HALF = 2e-5
REFINE_STEPS = 32
REFINE_HALF_F32 = 2e-3
REFINE_STEPS_F32 = 24
# Relative slack of the membership test (rounding of points on the rim).
_SLACK = 1e-10
# The narrowest swing half-angle accepted: below it the ellipse's axes ratio and the
# rim search lose their meaning in float64 (1e-300 overflowed), and no joint is that stiff.
MIN_SWING_DEG = 0.01


class SwingTwistError(Error, ValueError):
    """Bad parameters or data for a swing-twist limit."""


def swing_frame(axis, swing_axis=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(e1, e2, a)``: the unit limb axis and the two swing axes, right-handed.

    ``e1`` is ``swing_axis`` made perpendicular to ``axis`` (default ``+x``, or ``+y``
    when ``|axis . x| > 0.9``), ``e2 = axis x e1``.
    """
    try:
        a = quat.unit_vector(axis, name="axis")  # overflow-safe
    except quat.GeometryError as exc:
        raise SwingTwistError(str(exc)) from None
    if swing_axis is None:
        e = np.array([1.0, 0.0, 0.0]) if abs(a[0]) <= 0.9 else np.array([0.0, 1.0, 0.0])
    else:
        try:  # the check only: the axis is used as given (its length cancels below)
            quat.unit_vector(swing_axis, name="swing_axis")
        except quat.GeometryError as exc:
            raise SwingTwistError(str(exc)) from None
        e = np.asarray(swing_axis, dtype=np.float64)
    e1 = e - (e @ a) * a
    n = np.linalg.norm(e1)
    if n < 1e-6 * max(np.linalg.norm(e), 1e-300):
        raise SwingTwistError(
            f"swing_axis must not be parallel to the limb axis; got {swing_axis!r} "
            f"with axis {tuple(a)}"
        )
    e1 = e1 / n
    e2 = quat.cross(a, e1)
    return e1, e2 / np.linalg.norm(e2), a


def _to_local(q: np.ndarray, e1, e2, a) -> np.ndarray:
    """Quaternions with their vector part in the ``(e1, e2, a)`` basis."""
    v = q[..., 1:]
    return np.stack([q[..., 0], v @ e1, v @ e2, v @ a], axis=-1)


def _from_local(ql: np.ndarray, e1, e2, a) -> np.ndarray:
    v = ql[..., 1:2] * e1 + ql[..., 2:3] * e2 + ql[..., 3:4] * a
    return np.concatenate([ql[..., :1], v], axis=-1)


def _local_angles(ql: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Swing vector ``(sigma1, sigma2)`` and twist ``phi`` (radians) of limb-frame
    quaternions."""
    w, x, y, z = ql[..., 0], ql[..., 1], ql[..., 2], ql[..., 3]
    sw, tw = quat.swing_twist(np.stack([w, x, y, z], axis=-1), np.array([0.0, 0.0, 1.0]))
    phi = 2.0 * np.arctan2(tw[..., 3], tw[..., 0])
    s = np.hypot(sw[..., 1], sw[..., 2])
    theta = 2.0 * np.arctan2(s, sw[..., 0])
    k = np.where(s > 0.0, theta / np.where(s > 0.0, s, 1.0), 2.0)
    return k * sw[..., 1], k * sw[..., 2], phi


def swing_twist_angles(q, axis=(0.0, 0.0, 1.0), swing_axis=None):
    """``(sigma1, sigma2, phi)`` in radians: the swing vector in the ``(e1, e2)`` basis
    of :func:`swing_frame` and the twist angle (in ``[-pi, pi]``) of unit quaternions."""
    e1, e2, a = swing_frame(axis, swing_axis)
    return _local_angles(_to_local(quat.as_unit(q), e1, e2, a))


def from_swing_twist_angles(sigma1, sigma2, phi, axis=(0.0, 0.0, 1.0), swing_axis=None):
    """Unit quaternions ``swing * twist`` from swing vectors and twist angles (radians);
    the inverse of :func:`swing_twist_angles`."""
    e1, e2, a = swing_frame(axis, swing_axis)
    s1, s2, ph = np.broadcast_arrays(
        np.asarray(sigma1, float), np.asarray(sigma2, float), np.asarray(phi, float)
    )
    theta = np.hypot(s1, s2)
    h = 0.5 * theta
    k = np.where(theta > 0.0, np.sin(h) / np.where(theta > 0.0, theta, 1.0), 0.5)
    swing = np.stack([np.cos(h), k * s1, k * s2, np.zeros_like(h)], axis=-1)
    twist = np.stack([np.cos(0.5 * ph), 0 * ph, 0 * ph, np.sin(0.5 * ph)], axis=-1)
    return _from_local(quat.multiply(swing, twist), e1, e2, a)


def ellipse_solid_angle(a: float, b: float, n: int = 720) -> float:
    """Solid angle (steradians) of the limb directions in the elliptical cone with
    half-angles ``a``, ``b`` (radians): ``integral of 1 - cos(theta_max(gamma))``."""
    g = (np.arange(n) + 0.5) * (2.0 * np.pi / n)
    rim = 1.0 / np.sqrt((np.cos(g) / a) ** 2 + (np.sin(g) / b) ** 2)
    return float(np.sum(1.0 - np.cos(rim)) * (2.0 * np.pi / n))


# -------------------------------------------------- formulas on numbers (floats or arrays)
def twist_best(p, q, clo, slo, chi, shi):
    """Largest ``p cos u + q sin u`` over ``u`` in ``[ulo, uhi]`` (an interval no longer
    than pi, given by the cosines and sines of its ends), and 1.0 where the unclamped best
    ``atan2(q, p)`` lies inside it (else 0.0)."""
    r = (p * p + q * q) ** 0.5
    inside = ((clo * q - slo * p) >= 0.0) & ((p * shi - q * chi) >= 0.0)
    fi = inside * 1.0
    elo = p * clo + q * slo
    ehi = p * chi + q * shi
    ends = 0.5 * (elo + ehi + abs(elo - ehi))
    return fi * r + (1.0 - fi) * ends, fi


def rim_pq(t, a, b, w, x, y, z):
    """The rim point at ellipse parameter ``t`` (``sigma = (a cos t, b sin t)``) as
    ``(P, Q, cos h, sin h, cos g, sin g)``: ``<q, swing * twist(u)> = P cos u + Q sin u``."""
    s1 = a * np.cos(t)
    s2 = b * np.sin(t)
    th = (s1 * s1 + s2 * s2) ** 0.5
    cg = s1 / th
    sg = s2 / th
    ch = np.cos(0.5 * th)
    sh = np.sin(0.5 * th)
    p = ch * w + sh * (cg * x + sg * y)
    q = ch * z + sh * (sg * x - cg * y)
    return p, q, ch, sh, cg, sg


def rim_slope(t, sg, a, b, w, x, y, z, clo, slo, chi, shi):
    """A number with the sign of the derivative along the rim (in ``t``) of
    ``twist_best(sg * P, sg * Q, ...)`` (:func:`rim_pq`'s ``P, Q``; ``sg = +-1`` the sign of
    ``q``). A maximum located by values is good to about the square root of the epsilon
    (their differences there fall below rounding); the sign of the derivative stays
    meaningful to about the epsilon, so a bisection on it locates the maximum to rounding."""
    ct = np.cos(t)
    st = np.sin(t)
    s1 = a * ct
    s2 = b * st
    d1 = -a * st
    d2 = b * ct
    th = (s1 * s1 + s2 * s2) ** 0.5
    dth = (s1 * d1 + s2 * d2) / th
    cg = s1 / th
    sg_ = s2 / th
    dcg = (d1 - cg * dth) / th
    dsg = (d2 - sg_ * dth) / th
    ch = np.cos(0.5 * th)
    sh = np.sin(0.5 * th)
    dch = -0.5 * sh * dth
    dsh = 0.5 * ch * dth
    p = sg * (ch * w + sh * (cg * x + sg_ * y))
    q = sg * (ch * z + sh * (sg_ * x - cg * y))
    dp = sg * (dch * w + dsh * (cg * x + sg_ * y) + sh * (dcg * x + dsg * y))
    dq = sg * (dch * z + dsh * (sg_ * x - cg * y) + sh * (dsg * x - dcg * y))
    fi = twist_best(p, q, clo, slo, chi, shi)[1]
    # at the ends, the larger one (twist_best's max of the two): the same tie rule
    low = ((p * clo + q * slo) >= (p * chi + q * shi)) * 1.0
    d_end = low * (dp * clo + dq * slo) + (1.0 - low) * (dp * chi + dq * shi)
    # inside, d|(P, Q)| / dt has the sign of P dP + Q dQ
    return fi * (p * dp + q * dq) + (1.0 - fi) * d_end


def interior_candidate(w, x, y, z, c, s, a, b):
    """The nearest swing to ``q * twist(u)^-1`` (``c, s = cos u, sin u``), if it lies
    inside the cone: ``(value, sw, sx, sy)`` with ``value = |<q, swing * twist(u)>|``
    (-1.0 where that swing is outside the cone) and the swing's components (``sw >= 0``)."""
    vw = w * c + z * s
    vx = x * c - y * s
    vy = x * s + y * c
    n = (vw * vw + vx * vx + vy * vy) ** 0.5
    sgn = 1.0 - 2.0 * ((vw < 0.0) * 1.0)
    # zero where q * twist(u)^-1 is a half-turn about the limb axis: every swing is then
    # as near (value 0, a quarter-turn of quaternion angle, 180 degrees of rotation), and
    # the identity, inside every cone, stands for them (not the zero quaternion)
    none = (n == 0.0) * 1.0
    n = n + none
    sw, sx, sy = sgn * vw / n + none, sgn * vx / n, sgn * vy / n
    hyp = (sx * sx + sy * sy) ** 0.5
    th = 2.0 * np.arctan2(hyp, sw)
    hz = (hyp == 0.0) * 1.0
    inv = (1.0 - hz) / (hyp + hz)
    e = th * th * inv * inv * ((sx / a) ** 2 + (sy / b) ** 2)
    ok = (e <= 1.0) * 1.0
    value = ok * (vw * vw + vx * vx + vy * vy) ** 0.5 - (1.0 - ok)
    return value, sw, sx, sy


def compose_local(ch, sh, cg, sg, cu, su):
    """``swing(h, g) * twist(u)`` in the limb frame (four numbers)."""
    sx, sy = sh * cg, sh * sg
    return ch * cu, sx * cu + sy * su, sy * cu - sx * su, ch * su


def inside_local(w, x, y, z, a, b, lo, hi):
    """1.0 where the limb-frame quaternion lies in the valid set, else 0.0 (exact up to a
    rounding slack of 1e-10, so that the projection's rim points count as inside)."""
    # twist = (w, 0, 0, z) / |.| in the w >= 0 hemisphere; swing = q * twist^-1
    sgn = 1.0 - 2.0 * ((w < 0.0) * 1.0)
    w, x, y, z = sgn * w, sgn * x, sgn * y, sgn * z
    tn = (w * w + z * z) ** 0.5
    deg = (tn < 1e-12) * 1.0
    tw = (1.0 - deg) * w / (tn + deg) + deg
    tz = (1.0 - deg) * z / (tn + deg)
    phi = 2.0 * np.arctan2(tz, tw)
    sw = w * tw + z * tz
    sx = x * tw - y * tz
    sy = y * tw + x * tz
    hyp = (sx * sx + sy * sy) ** 0.5
    th = 2.0 * np.arctan2(hyp, sw)
    hz = (hyp == 0.0) * 1.0
    inv = (1.0 - hz) / (hyp + hz)
    e = th * th * inv * inv * ((sx / a) ** 2 + (sy / b) ** 2)
    half_turn = abs(phi) >= math.pi - _SLACK  # +-180 is one twist
    in_twist = ((phi >= lo - _SLACK) & (phi <= hi + _SLACK)) | (
        half_turn & ((lo <= _SLACK - math.pi) | (hi >= math.pi - _SLACK))
    )
    return ((e <= 1.0 + _SLACK) & in_twist) * 1.0


# ------------------------------------------------------------ one quaternion, plain floats
def refine_rim_floats(t, sg, a, b, w, x, y, z, clo, slo, chi, shi, half, steps):
    """The rim maximum near ``t`` by bisection on the sign of :func:`rim_slope` over
    ``t +- half`` (``steps`` halvings); ``t`` itself where the slope does not go from
    rising to falling across that bracket."""
    lo_t = t - half
    hi_t = t + half
    if not (
        rim_slope(lo_t, sg, a, b, w, x, y, z, clo, slo, chi, shi) > 0.0
        and rim_slope(hi_t, sg, a, b, w, x, y, z, clo, slo, chi, shi) < 0.0
    ):
        return t
    for _ in range(steps):
        mid = 0.5 * (lo_t + hi_t)
        if rim_slope(mid, sg, a, b, w, x, y, z, clo, slo, chi, shi) > 0.0:
            lo_t = mid
        else:
            hi_t = mid
    return 0.5 * (lo_t + hi_t)


def nearest_floats(w, x, y, z, a, b, lo, hi):
    """Nearest valid limb-frame quaternion to ``(w, x, y, z)`` (unit), as four floats,
    sign not fixed: ``a, b`` the half-angles, ``lo, hi`` the twist range (radians)."""
    clo, slo = math.cos(0.5 * lo), math.sin(0.5 * lo)
    chi, shi = math.cos(0.5 * hi), math.sin(0.5 * hi)
    best = -2.0
    out = (1.0, 0.0, 0.0, 0.0)
    # (i) twist at an end, swing inside the cone
    for c, s in ((clo, slo), (chi, shi)):
        v, sw, sx, sy = interior_candidate(w, x, y, z, c, s, a, b)
        if v > best:
            best = v
            out = (sw * c, sx * c + sy * s, sy * c - sx * s, sw * s)
    # (ii) swing on the rim: grid, then golden section around the best local maxima
    n = RIM_GRID
    step = 2.0 * math.pi / n
    vals = [[0.0] * n, [0.0] * n]
    for k in range(n):
        p, q, _, _, _, _ = rim_pq(k * step, a, b, w, x, y, z)
        vals[0][k] = twist_best(p, q, clo, slo, chi, shi)[0]
        vals[1][k] = twist_best(-p, -q, clo, slo, chi, shi)[0]
    peaks = []
    for si in range(2):
        row = vals[si]
        for k in range(n):
            if row[k] >= row[k - 1] and row[k] >= row[(k + 1) % n]:
                peaks.append((row[k], si, k))
    peaks.sort(reverse=True)
    rim_v, rim_t, rim_s = -2.0, 0.0, 1.0
    for _, si, k in peaks[:RIM_REFINE]:
        sg = 1.0 - 2.0 * si
        lo_t, hi_t = (k - 1) * step, (k + 1) * step
        t1 = hi_t - _GOLD * (hi_t - lo_t)
        t2 = lo_t + _GOLD * (hi_t - lo_t)
        p, q, _, _, _, _ = rim_pq(t1, a, b, w, x, y, z)
        f1 = twist_best(sg * p, sg * q, clo, slo, chi, shi)[0]
        p, q, _, _, _, _ = rim_pq(t2, a, b, w, x, y, z)
        f2 = twist_best(sg * p, sg * q, clo, slo, chi, shi)[0]
        for _ in range(GOLDEN_STEPS):
            if f1 >= f2:
                hi_t, t2, f2 = t2, t1, f1
                t1 = hi_t - _GOLD * (hi_t - lo_t)
                p, q, _, _, _, _ = rim_pq(t1, a, b, w, x, y, z)
                f1 = twist_best(sg * p, sg * q, clo, slo, chi, shi)[0]
            else:
                lo_t, t1, f1 = t1, t2, f2
                t2 = lo_t + _GOLD * (hi_t - lo_t)
                p, q, _, _, _, _ = rim_pq(t2, a, b, w, x, y, z)
                f2 = twist_best(sg * p, sg * q, clo, slo, chi, shi)[0]
        v = f1 if f1 >= f2 else f2
        if v > rim_v:
            rim_v, rim_t, rim_s = v, (t1 if f1 >= f2 else t2), sg
    # the best rim maximum (the first of equals), located to rounding
    if rim_v > -2.0:
        sg = rim_s
        t = refine_rim_floats(
            rim_t, sg, a, b, w, x, y, z, clo, slo, chi, shi, REFINE_HALF, REFINE_STEPS
        )
        p, q, ch, sh, cg, sgm = rim_pq(t, a, b, w, x, y, z)
        v, fi = twist_best(sg * p, sg * q, clo, slo, chi, shi)
        if v > best:
            best = v
            if fi > 0.5:
                u = math.atan2(sg * q, sg * p)
                cu, su = math.cos(u), math.sin(u)
            elif sg * (p * clo + q * slo) >= sg * (p * chi + q * shi):
                cu, su = clo, slo
            else:
                cu, su = chi, shi
            out = compose_local(ch, sh, cg, sgm, cu, su)
    return out


def project_floats(q, e1, e2, axis, a, b, lo, hi, tol_deg):
    """The limit's correction of one unit quaternion, in plain floats: ``(moved, out)``.

    Args:
        q: 4 floats (w first), unit, in the joint's map frame.
        e1, e2, axis: the swing axes and the limb axis (3 floats each, right-handed).
        a, b: the half-angles about ``e1`` and ``e2``; ``lo, hi``: the twist range
            (radians).
        tol_deg: violations up to this many degrees count as valid.

    Returns:
        ``(False, q)`` where ``q`` is valid (within ``tol_deg``), else ``(True, p)`` with
        ``p`` the nearest valid orientation in ``q``'s hemisphere.
    """
    w = q[0]
    x = q[1] * e1[0] + q[2] * e1[1] + q[3] * e1[2]
    y = q[1] * e2[0] + q[2] * e2[1] + q[3] * e2[2]
    z = q[1] * axis[0] + q[2] * axis[1] + q[3] * axis[2]
    if inside_local(w, x, y, z, a, b, lo, hi) > 0.5:
        return False, (q[0], q[1], q[2], q[3])
    pw, px, py, pz = nearest_floats(w, x, y, z, a, b, lo, hi)
    ow = pw
    ox = px * e1[0] + py * e2[0] + pz * axis[0]
    oy = px * e1[1] + py * e2[1] + pz * axis[1]
    oz = px * e1[2] + py * e2[2] + pz * axis[2]
    d = ow * q[0] + ox * q[1] + oy * q[2] + oz * q[3]
    if d < 0.0:
        ow, ox, oy, oz, d = -ow, -ox, -oy, -oz, -d
    # the geodesic angle from q, as quaternion.geodesic_angle computes it
    rx = q[0] * ox - q[1] * ow - q[2] * oz + q[3] * oy
    ry = q[0] * oy + q[1] * oz - q[2] * ow - q[3] * ox
    rz = q[0] * oz - q[1] * oy + q[2] * ox - q[3] * ow
    angle = 2.0 * math.atan2(math.sqrt(rx * rx + ry * ry + rz * rz), abs(d))
    if math.degrees(angle) <= tol_deg:
        return False, (q[0], q[1], q[2], q[3])
    return True, (ow, ox, oy, oz)


# ------------------------------------------------------------------ many quaternions, NumPy
def _refine_rim_array(t, sg, a, b, w, x, y, z, ends):
    """:func:`refine_rim_floats` over arrays."""

    def slope(t):
        return rim_slope(t, sg, a, b, w, x, y, z, *ends)

    lo_t, hi_t = t - REFINE_HALF, t + REFINE_HALF
    ok = (slope(lo_t) > 0.0) & (slope(hi_t) < 0.0)
    for _ in range(REFINE_STEPS):
        mid = 0.5 * (lo_t + hi_t)
        up = slope(mid) > 0.0
        lo_t, hi_t = np.where(up, mid, lo_t), np.where(up, hi_t, mid)
    return np.where(ok, 0.5 * (lo_t + hi_t), t)


#: Rows of one chunk of :func:`_nearest_array`: its rim grids take ~12 KB a row, so a
#: million rows at once took ~12 GB; in chunks the peak stays under ~0.2 GB.
NEAREST_CHUNK = 16384


def _nearest_array(ql: np.ndarray, a: float, b: float, lo: float, hi: float) -> np.ndarray:
    """:func:`nearest_floats` over ``(M, 4)`` limb-frame quaternions, in chunks of
    :data:`NEAREST_CHUNK` rows (each row's answer is its own)."""
    if len(ql) <= NEAREST_CHUNK:
        return _nearest_chunk(ql, a, b, lo, hi)
    return np.concatenate(
        [
            _nearest_chunk(ql[i : i + NEAREST_CHUNK], a, b, lo, hi)
            for i in range(0, len(ql), NEAREST_CHUNK)
        ]
    )


def _nearest_chunk(ql: np.ndarray, a: float, b: float, lo: float, hi: float) -> np.ndarray:
    w, x, y, z = (ql[:, i] for i in range(4))
    clo, slo = math.cos(0.5 * lo), math.sin(0.5 * lo)
    chi, shi = math.cos(0.5 * hi), math.sin(0.5 * hi)
    best = np.full(len(ql), -2.0)
    out = np.tile([1.0, 0.0, 0.0, 0.0], (len(ql), 1))
    for c, s in ((clo, slo), (chi, shi)):
        v, sw, sx, sy = interior_candidate(w, x, y, z, c, s, a, b)
        cand = np.stack([sw * c, sx * c + sy * s, sy * c - sx * s, sw * s], axis=-1)
        take = v > best
        best = np.where(take, v, best)
        out = np.where(take[:, None], cand, out)
    n = RIM_GRID
    step = 2.0 * math.pi / n
    tg = np.arange(n) * step
    p, q, _, _, _, _ = rim_pq(tg[None, :], a, b, w[:, None], x[:, None], y[:, None], z[:, None])
    vals = np.stack(
        [
            twist_best(p, q, clo, slo, chi, shi)[0],
            twist_best(-p, -q, clo, slo, chi, shi)[0],
        ],
        axis=1,
    )  # (M, 2, n)
    peak = (vals >= np.roll(vals, 1, axis=-1)) & (vals >= np.roll(vals, -1, axis=-1))
    ranked = np.where(peak, vals, -np.inf).reshape(len(ql), 2 * n)
    top = np.argsort(-ranked, axis=-1, kind="stable")[:, :RIM_REFINE]
    rim_v = np.full(len(ql), -2.0)
    rim_t = np.zeros(len(ql))
    rim_s = np.ones(len(ql))
    for j in range(top.shape[1]):
        idx = top[:, j]
        real = np.isfinite(ranked[np.arange(len(ql)), idx])
        sg = 1.0 - 2.0 * (idx // n)
        k = idx % n
        lo_t, hi_t = (k - 1) * step, (k + 1) * step

        def f(t, sg=sg):
            p, q, _, _, _, _ = rim_pq(t, a, b, w, x, y, z)
            return twist_best(sg * p, sg * q, clo, slo, chi, shi)[0]

        t, v = golden_max(f, lo_t, hi_t, GOLDEN_STEPS)
        take = real & (v > rim_v)
        rim_v = np.where(take, v, rim_v)
        rim_t = np.where(take, t, rim_t)
        rim_s = np.where(take, sg, rim_s)
    sg = rim_s
    t = _refine_rim_array(rim_t, sg, a, b, w, x, y, z, (clo, slo, chi, shi))
    p, q, ch, sh, cg, sgm = rim_pq(t, a, b, w, x, y, z)
    v, fi = twist_best(sg * p, sg * q, clo, slo, chi, shi)
    u = np.arctan2(sg * q, sg * p)
    low_end = sg * (p * clo + q * slo) >= sg * (p * chi + q * shi)
    cu = np.where(fi > 0.5, np.cos(u), np.where(low_end, clo, chi))
    su = np.where(fi > 0.5, np.sin(u), np.where(low_end, slo, shi))
    cand = np.stack(compose_local(ch, sh, cg, sgm, cu, su), axis=-1)
    take = (rim_v > -2.0) & (v > best)
    out = np.where(take[:, None], cand, out)
    return out


@dataclasses.dataclass(frozen=True)
class SwingTwistParams:
    """What an engine needs to run a :class:`SwingTwistLimit` (its ``engine_params()``).

    Attributes:
        basis: ``(3, 3)`` float64 rows ``e1, e2, axis`` (read-only).
        swing_a, swing_b: the half-angles about ``e1`` and ``e2``, radians.
        twist_lo, twist_hi: the twist range, radians.
        tol_deg: violations up to this many degrees count as valid.
        axis: the limb axis (the basis' last row); ``free_twist``: True (the twist is
            limited, not held at zero), as a cone's parameters say it.
    """

    basis: np.ndarray
    swing_a: float
    swing_b: float
    twist_lo: float
    twist_hi: float
    tol_deg: float
    axis: np.ndarray
    free_twist: bool = True


@dataclasses.dataclass(frozen=True)
class SwingTwistLimit:
    """An elliptical swing cone and a twist range about a limb axis (module docstring).

    Attributes:
        swing_deg: ``(a, b)``, the half-angles (degrees, each in ``(0, 180]``) about the
            swing axes ``e1`` and ``e2``.
        twist_deg: ``(lo, hi)``, the twist range (degrees, ``-180 <= lo <= hi <= 180``).
        axis: the limb axis in the child frame (unit 3-vector after normalising).
        swing_axis: the first swing axis ``e1`` (made perpendicular to ``axis``); None for
            the default of :func:`swing_frame`.
        tol_deg: violations up to this many degrees count as valid (and are left alone).

    A half-angle of 180 degrees reaches the half-turn swings, where the decomposition into
    swing and twist is singular (a half-turn's twist is any angle): a half-turn pose
    whose swing is outside the ellipse may then lie on the closure of the valid set and
    still read a violation of about 1e-6 degrees (the square root of the epsilon; the
    rim's maximum is flat there), where everywhere else the nearest point is exact to
    rounding.
    """

    swing_deg: tuple[float, float] = (45.0, 45.0)
    twist_deg: tuple[float, float] = (-180.0, 180.0)
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    swing_axis: tuple[float, float, float] | None = None
    tol_deg: float = 1e-6

    #: The engine kind (see :mod:`jointlimit.som.limiter`).
    kind: ClassVar[str] = "swingtwist"

    def __post_init__(self):
        sw = _pair(self.swing_deg, "swing_deg")
        if not all(MIN_SWING_DEG <= v <= 180.0 for v in sw):
            raise SwingTwistError(
                f"swing_deg half-angles must be in [{MIN_SWING_DEG:g}, 180]; got {sw}"
            )
        tw = _pair(self.twist_deg, "twist_deg")
        if not -180.0 <= tw[0] <= tw[1] <= 180.0:
            raise SwingTwistError(f"twist_deg must satisfy -180 <= lo <= hi <= 180; got {tw}")
        e1, _, a = swing_frame(self.axis, self.swing_axis)
        t = real_number(self.tol_deg, "tol_deg", SwingTwistError, minimum=0.0)
        object.__setattr__(self, "swing_deg", sw)
        object.__setattr__(self, "twist_deg", tw)
        object.__setattr__(self, "axis", tuple(float(v) for v in a))
        object.__setattr__(self, "swing_axis", tuple(float(v) for v in e1))
        object.__setattr__(self, "tol_deg", t)

    # -- frame and parameters --------------------------------------------------------------
    @property
    def axis_array(self) -> np.ndarray:
        return np.asarray(self.axis)

    @property
    def frame(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(e1, e2, axis)``."""
        return swing_frame(self.axis, self.swing_axis)

    def params(self) -> tuple[float, float, float, float]:
        """``(a, b, lo, hi)`` in radians."""
        a, b = self.swing_deg
        lo, hi = self.twist_deg
        return math.radians(a), math.radians(b), math.radians(lo), math.radians(hi)

    @property
    def holds_twist(self) -> bool:
        """False: the valid set has a twist range, not zero twist."""
        return False

    def engine_params(self) -> SwingTwistParams:
        """The limit's numbers for an engine: see :class:`SwingTwistParams`."""
        basis = np.stack(self.frame)
        basis.setflags(write=False)
        sa, sb, lo, hi = self.params()
        axis = basis[2].copy()
        axis.setflags(write=False)
        return SwingTwistParams(basis, sa, sb, lo, hi, self.tol_deg, axis)

    def angles(self, q):
        """``(sigma1, sigma2, phi)`` in degrees (see the module docstring)."""
        s1, s2, ph = swing_twist_angles(q, self.axis, self.swing_axis)
        return np.rad2deg(s1), np.rad2deg(s2), np.rad2deg(ph)

    def solid_angle(self) -> float:
        """Solid angle (sr) of the limb directions the cone allows."""
        a, b, _, _ = self.params()
        return ellipse_solid_angle(a, b)

    # -- the Limiter protocol ------------------------------------------------------------
    def _local(self, q: np.ndarray) -> np.ndarray:
        return _to_local(q, *self.frame)

    def _nearest(self, q: np.ndarray) -> np.ndarray:
        """Nearest valid orientation of each ``q`` (``(M, 4)``), in ``q``'s hemisphere;
        valid inputs come back as they are."""
        e1, e2, ax = self.frame
        a, b, lo, hi = self.params()
        ql = _to_local(q, e1, e2, ax)
        inside = inside_local(*(ql[:, i] for i in range(4)), a, b, lo, hi) > 0.5
        out = q.copy()
        bad = ~inside
        if np.any(bad):
            p = _from_local(_nearest_array(ql[bad], a, b, lo, hi), e1, e2, ax)
            out[bad] = quat.same_hemisphere(p, q[bad])
        return out

    def violation(self, q) -> np.ndarray:
        """Geodesic angle (degrees) from ``q`` to the nearest valid orientation."""
        q = quat.as_unit(q)
        flat = q.reshape(-1, 4)
        d = np.rad2deg(quat.geodesic_angle(flat, self._nearest(flat)))
        return d.reshape(q.shape[:-1])

    def is_valid(self, q) -> np.ndarray:
        """True where the violation is within ``tol_deg``."""
        return self.violation(q) <= self.tol_deg

    def correct(self, q) -> np.ndarray:
        """The exact nearest valid orientation of each ``q``, in ``q``'s hemisphere.

        Valid inputs (violation within ``tol_deg``) come back bit for bit. One ``(4,)``
        quaternion takes the plain-float path (:func:`nearest_floats`).
        """
        if quat.is_single(q):
            return self._correct_one(q)
        q = quat.as_unit(q)
        flat = q.reshape(-1, 4)
        p = self._nearest(flat)
        viol = np.rad2deg(quat.geodesic_angle(flat, p))
        return np.where((viol <= self.tol_deg)[:, None], flat, p).reshape(q.shape)

    project = correct

    def _correct_one(self, q) -> np.ndarray:
        q = quat.as_unit(q)
        e1, e2, ax = (tuple(v.tolist()) for v in self.frame)
        a, b, lo, hi = self.params()
        moved, p = project_floats(tuple(q.tolist()), e1, e2, ax, a, b, lo, hi, self.tol_deg)
        return np.array(p) if moved else q.copy()  # (never the caller's own array)


def _pair(v, name: str) -> tuple[float, float]:
    try:
        items = list(v)
        if any(isinstance(x, bool | np.bool_) for x in items):  # float(True) is 1.0
            raise TypeError(name)
        lo, hi = (float(x) for x in items)
    except (TypeError, ValueError):
        raise SwingTwistError(f"{name} must be two numbers; got {v!r}") from None
    except OverflowError:  # an int past the floats
        raise SwingTwistError(f"{name} must be finite; got {v!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise SwingTwistError(f"{name} must be finite; got {v!r}")
    return lo, hi


# --------------------------------------------------------------------------------- fits
def _check_fit_input(quats, coverage: float) -> np.ndarray:
    try:
        q = quat.as_unit(quats, name="quats")
    except ValueError as exc:
        raise SwingTwistError(str(exc)) from None
    q = q.reshape(-1, 4)
    if len(q) < 1:
        raise SwingTwistError("quats is empty: nothing to fit")
    real = not isinstance(coverage, bool) and isinstance(coverage, numbers.Real)
    if not (real and 0.0 < float(coverage) <= 1.0):  # (NaN too)
        raise SwingTwistError(f"coverage must be a number in (0, 1]; got {coverage!r}")
    return q


def fit_cone(quats, coverage: float = 0.99, axis=(0.0, 0.0, 1.0)) -> SwingCone:
    """The circular swing cone about ``axis`` (twist free) with the smallest half-angle
    holding ``coverage`` of the orientations."""
    q = _check_fit_input(quats, coverage)
    _, _, a = swing_frame(axis)
    d = quat.rotate(q, np.broadcast_to(a, q.shape[:-1] + (3,)))
    theta = np.degrees(np.arctan2(np.linalg.norm(quat.cross(a, d), axis=-1), d @ a))
    m = max(1, math.ceil(coverage * len(q) - 1e-9))
    h = float(np.sort(theta)[m - 1])
    return SwingCone(min(max(h, 1e-3), 180.0), tuple(a), twist="free")


def fit_swingtwist(
    quats,
    coverage: float = 0.99,
    axis=(0.0, 0.0, 1.0),
    *,
    swing_axis=None,
    fit_swing_axes: bool = True,
    twist_floor_deg: float = 1.0,
) -> SwingTwistLimit:
    """The smallest :class:`SwingTwistLimit` about ``axis`` holding ``coverage`` of the
    orientations.

    Size is the solid angle of the swing cone times the twist width (plus
    ``twist_floor_deg``, so that data with no twist still prefers a small cone). The
    search runs over the swing axes' orientation about ``axis`` (when
    ``fit_swing_axes``; else ``swing_axis`` is kept), the ratio ``b / a`` (1/8 to 8) and
    the scale; for each candidate cone the twist range is the narrowest interval holding
    enough of the orientations inside it. The twist interval does not wrap through
    ±180° (data twisting across the half-turn gets a range that spans the turn).
    """
    q = _check_fit_input(quats, coverage)
    if not isinstance(fit_swing_axes, bool | np.bool_):  # bool("no") is True
        raise quat.GeometryError(f"fit_swing_axes must be True or False; got {fit_swing_axes!r}")
    if (
        isinstance(twist_floor_deg, bool)
        or not isinstance(twist_floor_deg, numbers.Real)
        or not 0.0 <= float(twist_floor_deg) <= 360.0
    ):
        raise quat.GeometryError(
            f"twist_floor_deg must be a number of degrees in [0, 360]; got {twist_floor_deg!r}"
        )
    e1, e2, a = swing_frame(axis, swing_axis)
    s1, s2, phi = _local_angles(_to_local(q, e1, e2, a))
    n = len(q)
    m = max(1, math.ceil(coverage * n - 1e-9))
    floor = math.radians(float(twist_floor_deg))
    ratios = np.geomspace(1.0 / 8.0, 8.0, 25)

    def best_for(psi: float):
        c, s = math.cos(psi), math.sin(psi)
        u1 = c * s1 + s * s2
        u2 = -s * s1 + c * s2
        found = (math.inf, None)
        for r in ratios:
            k = np.hypot(u1, u2 / r)  # the a that just holds each orientation
            order = np.argsort(k)
            ks = k[order]
            ph = phi[order]
            for j in np.unique(np.linspace(m - 1, n - 1, 24).round().astype(int)):
                sa = max(float(ks[j]), 1e-4)
                sb = r * sa
                if sa > math.pi + 1e-12 or sb > math.pi + 1e-12:
                    break
                t = np.sort(ph[: j + 1])
                width = t[m - 1 :] - t[: len(t) - m + 1]
                i = int(np.argmin(width))
                cost = ellipse_solid_angle(sa, sb, 180) * (float(width[i]) + floor)
                if cost < found[0]:
                    found = (cost, (psi, sa, sb, float(t[i]), float(t[i + m - 1])))
        return found

    if fit_swing_axes:
        candidates = [best_for(p) for p in np.radians(np.arange(0.0, 180.0, 15.0))]
        best = min(candidates, key=lambda f: f[0])
        for span, stepd in ((10.0, 2.5), (2.0, 0.5)):
            centre = best[1][0] if best[1] is not None else 0.0
            offs = np.radians(np.arange(-span, span + 1e-9, stepd))
            best = min([best, *(best_for(centre + o) for o in offs)], key=lambda f: f[0])
    else:
        best = best_for(0.0)
    if best[1] is None:  # no ellipse within 180 degrees holds enough: the whole sphere
        t = np.sort(phi)
        width = t[m - 1 :] - t[: n - m + 1]
        i = int(np.argmin(width))
        best = (0.0, (0.0, math.pi, math.pi, float(t[i]), float(t[i + m - 1])))
    psi, sa, sb, lo, hi = best[1]
    e1r = math.cos(psi) * e1 + math.sin(psi) * e2
    pad = 1e-9  # keep the orientations that defined the bounds inside them
    return SwingTwistLimit(
        tuple(min(max(math.degrees(s) + pad, MIN_SWING_DEG), 180.0) for s in (sa, sb)),
        (max(math.degrees(lo) - pad, -180.0), min(math.degrees(hi) + pad, 180.0)),
        tuple(a),
        tuple(e1r),
    )
