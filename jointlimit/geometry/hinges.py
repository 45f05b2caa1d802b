"""Chains of two or three hinges composed as one orientation, and back.

A shoulder built from hinges (dm_control's and gymnasium's humanoids, the CMU humanoid,
most robot arms) is a chain: hinge ``k`` turns about its axis ``a_k`` in its own body's
frame, and fixed rotations ``C_k`` (the bodies' ``body_quat``; the identity where two
hinges share a body) sit between consecutive hinges. Offsets between the bodies move the
limb but do not change its orientation, so the chain's orientation (the last hinge's
body relative to the first hinge's body at rest) is

    R(t) = H(a_0, t_0) C_1 H(a_1, t_1) C_2 H(a_2, t_2)
         = H(n_0, t_0) H(n_1, t_1) H(n_2, t_2) D,

with ``n_k = (C_1 ... C_k) a_k`` the axes expressed in the first frame at rest and
``D = C_1 ... C_{n-1}``. Angles are measured from the hinges' reference (MuJoCo's
``qpos - qpos0``).

Back from an orientation ``r`` to angles (:meth:`HingeChain.decompose`,
:meth:`HingeChain.nearest`): the angles maximise ``|<R(t), r>|``, i.e. minimise the
geodesic angle between ``R(t)`` and ``r``. With ``u_k = (cos t_k/2, sin t_k/2)`` that
inner product is multilinear in the ``u_k``, which gives closed forms:

* **two hinges**: ``<R, r> = u_0^T M u_1`` with a 2x2 ``M``; the nearest reachable
  orientation is ``M``'s top singular pair (exact; two hinges reach a 2-D surface of the
  3-D rotation group, so most orientations are not reachable at all);
* **three hinges**: the middle angle solves ``n_0^T G n_2 = n_0^T Rot(n_1, t_1) n_2``
  (``G`` the rotation of ``r D*``; Davenport's generalisation of Euler angles), two
  solutions, and for each the outer two come from the two-hinge problem with the middle
  one fixed. Where ``n_0 ⊥ n_1 ⊥ n_2`` (every Euler order) this reaches every
  orientation exactly; at gimbal lock (``Rot(n_1, t_1) n_2`` parallel to ``n_0``) only
  ``t_0 + t_2`` matters and the split nearest the ``near`` angles is kept. Oblique axes
  reach only part of the group; beyond it the middle equation is solved at its bound and
  block coordinate ascent (each pair of angles by the exact two-hinge step) polishes
  the result.

Ranges (:meth:`HingeChain.nearest`): each hinge stays in ``[lower, upper]``. The answer
is the nearest orientation *reachable within the ranges*, not a clamp of the
unconstrained angles (clamping one angle of an orientation whose other angles then no
longer fit can land far from it). A box's maximum lies inside (the unconstrained
solution, kept when in range) or on a face; on a face one angle sits at a bound and the
other two solve the two-hinge problem over their own box, which is exact (its interior
optimum is the top singular pair, else an edge, where one angle left has a closed form
too). Three hinges try both middle solutions, then every face, and polish the best by
block coordinate ascent; a local maximum inside the box other than the global one is
not searched for (none turned up in the tests against brute force).

The scalar functions below (``_compose``, ``_nearest`` ...) take plain floats and small
arrays so that one copy serves Python and compiled code.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from . import quaternion as quat
from .arrays import real_array

__all__ = ["HingeChain", "MAX_HINGES"]

#: Most hinges one chain composes (three reach every orientation).
MAX_HINGES = 3

_TWO_PI = 2.0 * math.pi
# Angles this far outside a range (radians) count as on its bound (then clamped).
_RANGE_EPS = 1e-9
# Squared norms below this count as zero; singular values closer than this are equal.
_TINY = 1e-24
_DEGENERATE = 1e-12
# Block coordinate ascent: sweeps over the three pairs, and "exact" inner product.
_SWEEPS = 4
_EXACT = 1.0 - 1e-15

_mul = quat.mul_floats
_rot = quat.rotate_floats


# --------------------------------------------------------------------- scalar core
def _wrap(t):
    """``t`` wrapped into ``[-pi, pi)``."""
    return t - _TWO_PI * math.floor((t + math.pi) / _TWO_PI)


def _rep(t, lo, hi, near):
    """The angle equivalent to ``t`` (mod 2 pi) inside ``[lo, hi]`` nearest ``near``, or
    NaN if none is."""
    x = near + _wrap(t - near)
    for c in (x, x - _TWO_PI, x + _TWO_PI):
        if lo - _RANGE_EPS <= c <= hi + _RANGE_EPS:
            return min(max(c, lo), hi)
    return math.nan


def _factor(nax, k, c, s):
    """The quaternion ``c + s n_k``."""
    return (c, s * nax[k, 0], s * nax[k, 1], s * nax[k, 2])


def _product(nax, n, cs):
    """``prod_k (c_k + s_k n_k)`` with ``(c_k, s_k) = cs[k]``."""
    q = _factor(nax, 0, cs[0, 0], cs[0, 1])
    for k in range(1, n):
        q = _mul(q, _factor(nax, k, cs[k, 0], cs[k, 1]))
    return q


def _inner(nax, n, cs, g):
    q = _product(nax, n, cs)
    return q[0] * g[0] + q[1] * g[1] + q[2] * g[2] + q[3] * g[3]


def _set_half(cs, k, t):
    cs[k, 0] = math.cos(0.5 * t)
    cs[k, 1] = math.sin(0.5 * t)


def _compose(nax, n, d, t):
    """``R(t)`` as 4 floats: the hinge rotations about the first-frame axes, then ``D``."""
    q = _factor(nax, 0, math.cos(0.5 * t[0]), math.sin(0.5 * t[0]))
    for k in range(1, n):
        q = _mul(q, _factor(nax, k, math.cos(0.5 * t[k]), math.sin(0.5 * t[k])))
    return _mul(q, d)


def _compose_cs(nax, n, d, cs):
    """:func:`_compose` from the half-angle cosines and sines (:func:`_halves`)."""
    q = _factor(nax, 0, cs[0, 0], cs[0, 1])
    for k in range(1, n):
        q = _mul(q, _factor(nax, k, cs[k, 0], cs[k, 1]))
    return _mul(q, d)


def _axis(nax, k):
    return (nax[k, 0], nax[k, 1], nax[k, 2])


def _two_matrix(x, y, g):
    """``M`` with ``<(c_a + s_a x)(c_b + s_b y), g> = u_a^T M u_b`` (unit axes ``x``,
    ``y``): ``x y = (-x.y, x cross y)``."""
    gv = (g[1], g[2], g[3])
    cr = (x[1] * y[2] - x[2] * y[1], x[2] * y[0] - x[0] * y[2], x[0] * y[1] - x[1] * y[0])
    m11 = -(x[0] * y[0] + x[1] * y[1] + x[2] * y[2]) * g[0] + _dot3(cr, gv)
    return (g[0], _dot3(y, gv), _dot3(x, gv), m11)


def _qdot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]


def _pair_matrix(nax, n, cs, g, a, b):
    """``M`` (row-major, 4 floats) with ``<prod, g> = u_a^T M u_b`` while the other slot
    of ``cs`` is fixed (``a < b``)."""
    if n == 2:
        return _two_matrix(_axis(nax, 0), _axis(nax, 1), g)
    if a == 0 and b == 1:  # <(..)(..) f2, g> = <(..)(..), g f2*>
        f = _factor(nax, 2, cs[2, 0], cs[2, 1])
        return _two_matrix(_axis(nax, 0), _axis(nax, 1), _mul(g, (f[0], -f[1], -f[2], -f[3])))
    if a == 1:  # <f0 (..)(..), g> = <(..)(..), f0* g>
        f = _factor(nax, 0, cs[0, 0], cs[0, 1])
        return _two_matrix(_axis(nax, 1), _axis(nax, 2), _mul((f[0], -f[1], -f[2], -f[3]), g))
    # the middle fixed: <e_i f1 e_j, g> with e_0 = 1, e_1 = the outer axes
    f = _factor(nax, 1, cs[1, 0], cs[1, 1])
    p0 = (0.0, nax[0, 0], nax[0, 1], nax[0, 2])
    p2 = (0.0, nax[2, 0], nax[2, 1], nax[2, 2])
    f2 = _mul(f, p2)
    return (_qdot(f, g), _qdot(f2, g), _qdot(_mul(p0, f), g), _qdot(_mul(p0, f2), g))


def _slot_coefficients(nax, n, cs, g, k):
    """``(c0, c1)`` with ``<prod, g> = c0 cos(t_k/2) + c1 sin(t_k/2)``, others fixed."""
    keep0, keep1 = cs[k, 0], cs[k, 1]
    cs[k, 0], cs[k, 1] = 1.0, 0.0
    c0 = _inner(nax, n, cs, g)
    cs[k, 0], cs[k, 1] = 0.0, 1.0
    c1 = _inner(nax, n, cs, g)
    cs[k, 0], cs[k, 1] = keep0, keep1
    return c0, c1


def _best1(c0, c1, lo, hi, near):
    """``t`` in ``[lo, hi]`` maximising ``|c0 cos(t/2) + c1 sin(t/2)|``, and the maximum."""
    r = math.hypot(c0, c1)
    if r * r < _TINY:
        return min(max(near, lo), hi), 0.0
    t = _rep(2.0 * math.atan2(c1, c0), lo, hi, near)
    if t == t:
        return t, r
    # no maximum inside: |cos| has no other local maximum, so it is at an end
    vlo = abs(c0 * math.cos(0.5 * lo) + c1 * math.sin(0.5 * lo))
    vhi = abs(c0 * math.cos(0.5 * hi) + c1 * math.sin(0.5 * hi))
    return (lo, vlo) if vlo >= vhi else (hi, vhi)


def _best2(m, lo_a, hi_a, lo_b, hi_b, near_a, near_b):
    """``(t_a, t_b, value)`` maximising ``|u_a^T M u_b|`` over the box; ``m`` is ``M``
    row-major."""
    m00, m01, m10, m11 = m[0], m[1], m[2], m[3]
    # top singular pair of M from the eigenvectors of M^T M
    p = m00 * m00 + m10 * m10
    q = m00 * m01 + m10 * m11
    r = m01 * m01 + m11 * m11
    mid = 0.5 * (p + r)
    rad = math.hypot(0.5 * (p - r), q)
    if rad <= _DEGENERATE * max(mid, 1.0):
        # equal singular values (gimbal lock, or M = 0): every u_a has a partner; keep
        # the one at near_a
        ua0, ua1 = math.cos(0.5 * near_a), math.sin(0.5 * near_a)
        ub0, ub1 = m00 * ua0 + m10 * ua1, m01 * ua0 + m11 * ua1
    else:
        phi = 0.5 * math.atan2(2.0 * q, p - r)
        ub0, ub1 = math.cos(phi), math.sin(phi)
        ua0, ua1 = m00 * ub0 + m01 * ub1, m10 * ub0 + m11 * ub1
        if ua0 * ua0 + ua1 * ua1 < _TINY:
            ua0, ua1 = math.cos(0.5 * near_a), math.sin(0.5 * near_a)
    ta = _rep(2.0 * math.atan2(ua1, ua0), lo_a, hi_a, near_a)
    tb = _rep(2.0 * math.atan2(ub1, ub0), lo_b, hi_b, near_b)
    if ub0 * ub0 + ub1 * ub1 < _TINY:
        tb = min(max(near_b, lo_b), hi_b)
    if ta == ta and tb == tb:
        return ta, tb, math.sqrt(mid + rad)
    # the edges where t_a sits at a bound, then those where t_b does (M transposed)
    best_a, best_b, best = _edges(m00, m01, m10, m11, lo_a, hi_a, lo_b, hi_b, near_b)
    tb_at, ta_at, v = _edges(m00, m10, m01, m11, lo_b, hi_b, lo_a, hi_a, near_a)
    if v > best:
        best_a, best_b, best = ta_at, tb_at, v
    return best_a, best_b, best


def _edges(m00, m01, m10, m11, lo_a, hi_a, lo_b, hi_b, near_b):
    """:func:`_best2`'s best over the edges of the box where ``t_a`` sits at one of its
    finite bounds: ``(t_a, t_b, value)`` (``value`` -1 where both bounds are
    infinite)."""
    best_a, best_b, best = math.nan, math.nan, -1.0
    for bound in (lo_a, hi_a):
        if math.isfinite(bound):
            c, s = math.cos(0.5 * bound), math.sin(0.5 * bound)
            t, v = _best1(m00 * c + m10 * s, m01 * c + m11 * s, lo_b, hi_b, near_b)
            if v > best:
                best_a, best_b, best = bound, t, v
    return best_a, best_b, best


def _solve_pair(nax, n, cs, g, t, a, b, lo, hi, near):
    """Best ``t[a], t[b]`` over their box with the other angle fixed (in ``cs``)."""
    m = _pair_matrix(nax, n, cs, g, a, b)
    return _best2(m, lo[a], hi[a], lo[b], hi[b], near[a], near[b])


def _distance2(t, near, n):
    s = 0.0
    for k in range(n):
        e = _wrap(t[k] - near[k])
        s += e * e
    return s


def _nearest(nax, n, d, q, lo, hi, near, out, cs, trial):
    """Angles (written to ``out``) whose ``R`` is nearest ``q`` within ``[lo, hi]``
    (scratch, passed in: an allocation costs more than a two-hinge solve, and so does a
    compiled reshape: ``cs`` a ``(3, 2)`` array, ``trial`` 3 floats).

    Returns ``|<R(out), q>|`` (1 where ``q`` is reached exactly).
    """
    g = _mul(q, (d[0], -d[1], -d[2], -d[3]))
    if n == 2:
        cs[0, 0], cs[0, 1], cs[1, 0], cs[1, 1] = 1.0, 0.0, 1.0, 0.0
        ta, tb, v = _solve_pair(nax, n, cs, g, out, 0, 1, lo, hi, near)
        out[0], out[1] = ta, tb
        return v
    # three hinges: the middle angle from n0^T G n2 = n0^T Rot(n1, t1) n2
    best = -1.0
    n0 = (nax[0, 0], nax[0, 1], nax[0, 2])
    n1 = (nax[1, 0], nax[1, 1], nax[1, 2])
    n2 = (nax[2, 0], nax[2, 1], nax[2, 2])
    d01 = n0[0] * n1[0] + n0[1] * n1[1] + n0[2] * n1[2]
    d12 = n1[0] * n2[0] + n1[1] * n2[1] + n1[2] * n2[2]
    d02 = n0[0] * n2[0] + n0[1] * n2[1] + n0[2] * n2[2]
    c12 = (
        n1[1] * n2[2] - n1[2] * n2[1],
        n1[2] * n2[0] - n1[0] * n2[2],
        n1[0] * n2[1] - n1[1] * n2[0],
    )
    aa = d02 - d01 * d12
    bb = n0[0] * c12[0] + n0[1] * c12[1] + n0[2] * c12[2]
    w = _rot(g, n2)
    cc = n0[0] * w[0] + n0[1] * w[1] + n0[2] * w[2] - d01 * d12
    rr = math.hypot(aa, bb)
    if rr * rr < _TINY:  # n1 parallel to n0 or n2: the chain spans less; start near
        middles = (near[1], near[1])
    else:
        base = math.atan2(bb, aa)
        spread = math.acos(min(max(cc / rr, -1.0), 1.0))
        middles = (base + spread, base - spread)
    for t1 in middles:
        r1 = _rep(t1, lo[1], hi[1], near[1])
        if r1 != r1:
            continue
        _set_half(cs, 1, r1)
        ta, tb, v = _solve_pair(nax, n, cs, g, trial, 0, 2, lo, hi, near)
        trial[0], trial[1], trial[2] = ta, r1, tb
        if v > best + 1e-15 or (
            v > best - 1e-15 and _distance2(trial, near, 3) < _distance2(out, near, 3)
        ):
            best = v
            out[0], out[1], out[2] = ta, r1, tb
    if best >= 0.0:
        # the middle equation is ill-conditioned near gimbal lock (acos near +-1): one
        # exact 1-D step on the middle angle, then the outer pair again
        _set_half(cs, 0, out[0])
        _set_half(cs, 2, out[2])
        c0, c1 = _slot_coefficients(nax, n, cs, g, 1)
        t1, _ = _best1(c0, c1, lo[1], hi[1], out[1])
        _set_half(cs, 1, t1)
        ta, tb, v = _solve_pair(nax, n, cs, g, trial, 0, 2, lo, hi, out)
        if v >= best - 1e-15:
            best = max(best, v)
            out[0], out[1], out[2] = ta, t1, tb
    if best < _EXACT:  # not reached inside the box: every face
        for k in range(3):
            a, b = (1, 2) if k == 0 else ((0, 2) if k == 1 else (0, 1))
            for bound in (lo[k], hi[k]):
                if not math.isfinite(bound):
                    continue
                _set_half(cs, k, bound)
                ta, tb, v = _solve_pair(nax, n, cs, g, trial, a, b, lo, hi, near)
                if v > best:
                    best = v
                    out[k], out[a], out[b] = bound, ta, tb
        if best < 0.0:  # no limits and no middle solution in reach: start from near
            for k in range(3):
                out[k] = near[k]
            _set_half(cs, 0, out[0])
            _set_half(cs, 1, out[1])
            _set_half(cs, 2, out[2])
            best = abs(_inner(nax, n, cs, g))
        for _ in range(_SWEEPS):  # block coordinate ascent, each step exact
            start = best
            for k in range(3):
                a, b = (1, 2) if k == 0 else ((0, 2) if k == 1 else (0, 1))
                _set_half(cs, 0, out[0])
                _set_half(cs, 1, out[1])
                _set_half(cs, 2, out[2])
                ta, tb, v = _solve_pair(nax, n, cs, g, trial, a, b, lo, hi, out)
                if v > best:
                    best = v
                    out[a], out[b] = ta, tb
            if best - start < 1e-15:
                break
    return best


def _dot3(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _aim(a0, a1, w, u, lo0, hi0, lo1, hi1, near0, near1):
    """``(found, t0, t1)``: angles within ``[lo, hi]`` with ``Rot(a0, t0) Rot(a1, t1) w
    = u`` (unit vectors; Paden and Kahan's second subproblem), of the up to two
    solutions the one nearest ``(near0, near1)``.

    The turned vector ``z = Rot(a1, t1) w = Rot(a0, -t0) u`` keeps its component along
    ``a1`` (``w``'s) and along ``a0`` (``u``'s): ``z = alpha a0 + beta a1 + gamma a0 x
    a1`` with ``alpha, beta`` from those two and ``gamma`` (two signs) from ``|z| = 1``.
    Not found: the axes are parallel, ``u`` is out of reach, or no solution is in range.
    """
    c = _dot3(a0, a1)
    s2 = 1.0 - c * c
    if s2 < 1e-12:
        return False, math.nan, math.nan
    pa, pb = _dot3(a0, u), _dot3(a1, w)
    al, be = (pa - c * pb) / s2, (pb - c * pa) / s2
    g2 = (1.0 - al * al - be * be - 2.0 * al * be * c) / s2
    if g2 < -1e-12:
        return False, math.nan, math.nan
    gm = math.sqrt(max(g2, 0.0))
    x = (
        a0[1] * a1[2] - a0[2] * a1[1],
        a0[2] * a1[0] - a0[0] * a1[2],
        a0[0] * a1[1] - a0[1] * a1[0],
    )
    # The turns, in closed form: t0 turns z's part across a0, beta (a1 - c a0) + gamma x,
    # onto u's, gu; t1 turns w's part across a1, fw, onto z's, alpha (a0 - c a1) +
    # gamma x. Each angle's cosine and sine (|f||g| cos, |f||g| sin, f and g the two
    # parts) come from gu's and fw's coordinates on those two directions; where
    # |f||g| vanishes every angle does, and the near one is kept.
    gu = (u[0] - pa * a0[0], u[1] - pa * a0[1], u[2] - pa * a0[2])
    fw = (w[0] - pb * a1[0], w[1] - pb * a1[1], w[2] - pb * a1[2])
    p0, q0 = _dot3(gu, a1), _dot3(gu, x)
    p1, q1 = _dot3(fw, a0), _dot3(fw, x)
    n0 = p0 * p0 + q0 * q0
    n1 = p1 * p1 + q1 * q1
    found, b0, b1, best = False, math.nan, math.nan, math.inf
    for sign in (1.0, -1.0):
        g = sign * gm
        t0 = near0
        if (be * be + g * g) * n0 >= _TINY:
            t0 = math.atan2(be * q0 - g * p0, be * p0 + g * q0)
        t1 = near1
        if (al * al + g * g) * n1 >= _TINY:
            t1 = math.atan2(al * q1 - g * p1, al * p1 + g * q1)
        t0 = _rep(t0, lo0, hi0, near0)
        t1 = _rep(t1, lo1, hi1, near1)
        if t0 == t0 and t1 == t1:
            e0, e1 = _wrap(t0 - near0), _wrap(t1 - near1)
            dist = e0 * e0 + e1 * e1
            if dist < best:
                found, b0, b1, best = True, t0, t1, dist
    return found, b0, b1


def _point(nax, n, d, limb, u, lo, hi, near, cs, out):
    """Angles (into ``out``) within ``[lo, hi]`` turning the last body's ``limb`` axis
    onto the first frame's unit direction ``u`` exactly, near ``near`` (``cs``: its half
    angles, :func:`_halves`); False (``out`` untouched) where none was found.

    Two hinges: :func:`_aim`, the solution nearest ``near``. Three reach each direction
    along a curve of angles: the hinge whose axis lies closest to the limb at ``near``
    (the one turning it least: at the CMU humerus, the twist) keeps its angle and the
    other two come from :func:`_aim` (a fixed middle hinge ``C`` turns the last axis into
    ``C n_2``); where that finds nothing in range, the next closest keeps its angle.
    """
    w = _rot(d, limb)
    n0 = (nax[0, 0], nax[0, 1], nax[0, 2])
    n1 = (nax[1, 0], nax[1, 1], nax[1, 2])
    if n == 2:
        found, t0, t1 = _aim(n0, n1, w, u, lo[0], hi[0], lo[1], hi[1], near[0], near[1])
        if found:
            out[0], out[1] = t0, t1
        return found
    n2 = (nax[2, 0], nax[2, 1], nax[2, 2])
    # each hinge's axis and the limb at near, in the first frame
    f0 = _factor(nax, 0, cs[0, 0], cs[0, 1])
    f01 = _mul(f0, _factor(nax, 1, cs[1, 0], cs[1, 1]))
    r = _mul(f01, _factor(nax, 2, cs[2, 0], cs[2, 1]))
    v = _rot(r, w)
    a0 = abs(_dot3(n0, v))
    a1 = abs(_dot3(_rot(f0, n1), v))
    a2 = abs(_dot3(_rot(f01, n2), v))
    first = 0 if a0 >= a1 and a0 >= a2 else (1 if a1 >= a2 else 2)
    last = 0 if a0 < a1 and a0 < a2 else (1 if a1 < a2 else 2)
    for step in range(3):
        k = first if step == 0 else (3 - first - last if step == 1 else last)
        if step == 1 and k == first:  # (ties)
            k = (first + 1) % 3
        tk = min(max(near[k], lo[k]), hi[k])
        c, s = cs[k, 0], cs[k, 1]
        if tk != near[k]:
            c, s = math.cos(0.5 * tk), math.sin(0.5 * tk)
        if k == 0:  # Rot(n1) Rot(n2) w = Rot(n0, -t0) u
            v = _rot((c, -s * n0[0], -s * n0[1], -s * n0[2]), u)
            found, ta, tb = _aim(n1, n2, w, v, lo[1], hi[1], lo[2], hi[2], near[1], near[2])
            if found:
                out[0], out[1], out[2] = tk, ta, tb
                return True
        elif k == 1:  # Rot(n0) Rot(C n2) (C w) = u
            h = (c, s * n1[0], s * n1[1], s * n1[2])
            found, ta, tb = _aim(
                n0, _rot(h, n2), _rot(h, w), u, lo[0], hi[0], lo[2], hi[2], near[0], near[2]
            )
            if found:
                out[0], out[1], out[2] = ta, tk, tb
                return True
        else:  # Rot(n0) Rot(n1) (Rot(n2, t2) w) = u
            v = _rot((c, s * n2[0], s * n2[1], s * n2[2]), w)
            found, ta, tb = _aim(n0, n1, v, u, lo[0], hi[0], lo[1], hi[1], near[0], near[1])
            if found:
                out[0], out[1], out[2] = ta, tb, tk
                return True
    return False


def _halves(t, n, cs):
    """``cs[k] = (cos t_k/2, sin t_k/2)``."""
    for k in range(n):
        cs[k, 0] = math.cos(0.5 * t[k])
        cs[k, 1] = math.sin(0.5 * t[k])


def _rates(nax, n, d, cs, out):
    """Angular velocity (child frame) per unit rate of each hinge at the angles whose
    half-angle cosines and sines are ``cs`` (:func:`_halves`): ``out[:, k]`` (a 3 x n
    array), hinge ``k``'s axis turned by the hinges before it, then into the last
    body's frame."""
    c0 = _axis(nax, 0)
    q = _factor(nax, 0, cs[0, 0], cs[0, 1])
    c1 = _rot(q, _axis(nax, 1))
    q = _mul(q, _factor(nax, 1, cs[1, 0], cs[1, 1]))
    c2 = c1
    if n == 3:
        c2 = _rot(q, _axis(nax, 2))
        q = _mul(q, _factor(nax, 2, cs[2, 0], cs[2, 1]))
    r = _mul(q, d)
    rc = (r[0], -r[1], -r[2], -r[3])
    out[0, 0], out[1, 0], out[2, 0] = _rot(rc, c0)
    out[0, 1], out[1, 1], out[2, 1] = _rot(rc, c1)
    if n == 3:
        out[0, 2], out[1, 2], out[2, 2] = _rot(rc, c2)


# ------------------------------------------------------------------------ the class
def _numbers(value, name: str) -> np.ndarray:
    """``value`` as a float64 array (a copy), or a GeometryError naming ``name``."""
    return real_array(value, name, quat.GeometryError, copy=True)


@dataclasses.dataclass(frozen=True, eq=False)
class HingeChain:
    """A chain of 2 or 3 hinges composed as one orientation.

    Attributes:
        axes: ``(n, 3)`` each hinge's axis in its own body's frame (normalised here).
        between: ``(n - 1, 4)`` the fixed rotation from hinge ``k - 1``'s body frame to
            hinge ``k``'s (the product of the ``body_quat`` between them; the identity
            where both sit on one body). Default: identities.
        lower, upper: ``(n,)`` each hinge's range in radians (default unlimited:
            ``-inf``, ``inf``).
    """

    axes: np.ndarray
    between: np.ndarray | None = None
    lower: np.ndarray | None = None
    upper: np.ndarray | None = None

    def __post_init__(self):
        ax = _numbers(self.axes, "axes")
        if ax.ndim != 2 or ax.shape[1] != 3 or not 2 <= len(ax) <= MAX_HINGES:
            raise quat.GeometryError(
                f"axes must have shape (2, 3) or (3, 3); got {np.shape(self.axes)}"
            )
        norms = np.linalg.norm(ax, axis=1)
        if not np.all(np.isfinite(ax)) or np.any(norms < 1e-9):
            raise quat.GeometryError(f"axes must be finite non-zero 3-vectors; got {ax.tolist()}")
        ax = ax / norms[:, None]
        n = len(ax)
        if self.between is None:
            between = np.tile(quat.identity(), (n - 1, 1))
        else:
            between = _numbers(self.between, "between")
            if between.shape != (n - 1, 4):
                raise quat.GeometryError(
                    f"between must have shape ({n - 1}, 4) for {n} hinges; got {between.shape}"
                )
            between = quat.normalize(between, name="between")
        lo = np.full(n, -np.inf) if self.lower is None else _numbers(self.lower, "lower")
        hi = np.full(n, np.inf) if self.upper is None else _numbers(self.upper, "upper")
        if lo.shape != (n,) or hi.shape != (n,):
            raise quat.GeometryError(f"lower and upper must have shape ({n},)")
        if np.any(np.isnan(lo)) or np.any(np.isnan(hi)) or np.any(lo > hi):
            raise quat.GeometryError(f"ranges must satisfy lower <= upper; got {lo}, {hi}")
        for name, value in (("axes", ax), ("between", between), ("lower", lo), ("upper", hi)):
            value.flags.writeable = False
            object.__setattr__(self, name, value)
        # the axes in the first frame at rest, and D
        c = quat.identity()
        nax = np.zeros((n, 3))
        nax[0] = ax[0]
        for k in range(1, n):
            c = quat.multiply(c, between[k - 1])
            nax[k] = quat.rotate(c, ax[k])
        object.__setattr__(self, "_nax", nax)
        object.__setattr__(self, "_d", tuple(float(v) for v in c))

    @property
    def size(self) -> int:
        """Number of hinges."""
        return len(self.axes)

    @property
    def first_frame_axes(self) -> np.ndarray:
        """``(n, 3)``: the axes ``n_k`` in the first hinge's frame at rest."""
        return self._nax.copy()

    @property
    def fixed(self) -> np.ndarray:
        """``D``: the chain's orientation with every angle at zero."""
        return np.array(self._d)

    @property
    def spans(self) -> bool:
        """True for three hinges with ``n_0 ⊥ n_1 ⊥ n_2``: every orientation is reached."""
        if self.size < 3:
            return False
        n = self._nax
        return bool(abs(n[0] @ n[1]) < 1e-9 and abs(n[1] @ n[2]) < 1e-9)

    def _angles(self, angles, name: str) -> np.ndarray:
        t = real_array(angles, name, quat.GeometryError)
        if t.ndim < 1 or t.shape[-1] != self.size:
            raise quat.GeometryError(
                f"{name} must have a trailing axis of {self.size} (one per hinge); got shape "
                f"{t.shape}"
            )
        if not np.all(np.isfinite(t)):
            raise quat.GeometryError(f"{name} must be finite; got NaN or infinity")
        return t

    def compose(self, angles) -> np.ndarray:
        """Orientations ``(..., 4)`` of angles ``(..., n)`` (radians from the reference).

        Built body by body (``H(a_0) C_1 H(a_1) ...``), not through the first-frame
        axes that :meth:`decompose` uses.
        """
        t = self._angles(angles, "angles")
        q = quat.from_axis_angle(self.axes[0], t[..., 0])
        for k in range(1, self.size):
            q = quat.multiply(q, self.between[k - 1])
            q = quat.multiply(q, quat.from_axis_angle(self.axes[k], t[..., k]))
        return q

    def clamp(self, angles) -> np.ndarray:
        """Angles clipped into each hinge's range."""
        return np.clip(self._angles(angles, "angles"), self.lower, self.upper)

    def in_range(self, angles, *, tol: float = 0.0) -> np.ndarray:
        """Bool ``(...)``: every angle inside its range (within ``tol`` radians)."""
        t = self._angles(angles, "angles")
        return np.all((t >= self.lower - tol) & (t <= self.upper + tol), axis=-1)

    def decompose(self, q, *, near=None) -> np.ndarray:
        """Angles ``(..., n)`` whose orientation is nearest ``q (..., 4)``, ranges ignored.

        Exact (``compose(decompose(q)) == ±q``) wherever ``q`` is reachable, which for a
        spanning chain (:attr:`spans`) is everywhere. Of equivalent answers (angles mod
        2 pi, the two branches of three hinges, a gimbal lock's family) the one nearest
        ``near`` (default: zeros) is returned.
        """
        inf = np.full(self.size, np.inf)
        return self._solve(q, near, -inf, inf)

    def nearest(self, q, *, near=None) -> np.ndarray:
        """Angles ``(..., n)`` within the ranges whose orientation is nearest ``q``
        (the module docstring says how).
        """
        return self._solve(q, near, self.lower, self.upper)

    def point(self, direction, limb, *, near=None) -> np.ndarray:
        """Angles ``(..., n)`` within the ranges that turn ``limb`` (a unit 3-vector in the
        last body's frame) onto ``direction (..., 3)`` (in the first frame) exactly, the
        one nearest ``near`` (default zeros) of those found; rows where none is found
        are NaN. For a limiter that leaves twist free this is the whole back-mapping
        (closed forms, no iteration; see :func:`_point` for three hinges)."""
        u = np.asarray(direction, dtype=np.float64)
        la = np.asarray(limb, dtype=np.float64)
        if u.ndim < 1 or u.shape[-1] != 3 or not np.all(np.isfinite(u)):
            raise quat.GeometryError(
                f"direction must be finite with trailing axis 3; got {u.shape}"
            )
        if la.shape != (3,) or not np.all(np.isfinite(la)) or np.linalg.norm(la) < 1e-9:
            raise quat.GeometryError(f"limb must be a finite non-zero 3-vector; got {la.tolist()}")
        nu = np.linalg.norm(u, axis=-1, keepdims=True)
        if np.any(nu < 1e-9):
            raise quat.GeometryError("direction must be non-zero")
        u, la = u / nu, la / np.linalg.norm(la)
        lead = u.shape[:-1]
        near = np.zeros(lead + (self.size,)) if near is None else self._angles(near, "near")
        flat_u = u.reshape(-1, 3)
        flat_near = np.broadcast_to(near, lead + (self.size,)).reshape(-1, self.size)
        out = np.full((len(flat_u), self.size), np.nan)
        lo, hi = np.ascontiguousarray(self.lower), np.ascontiguousarray(self.upper)
        limb_t = tuple(float(v) for v in la)
        cs = np.empty((self.size, 2))
        for i in range(len(flat_u)):
            row = np.array(flat_near[i])
            _halves(row, self.size, cs)
            nax, d = self._nax, self._d
            _point(nax, self.size, d, limb_t, tuple(flat_u[i]), lo, hi, row, cs, out[i])
        return out.reshape(lead + (self.size,))

    def _solve(self, q, near, lo, hi) -> np.ndarray:
        q = quat.as_unit(q)
        lead = q.shape[:-1]
        near = np.zeros(lead + (self.size,)) if near is None else self._angles(near, "near")
        near = np.broadcast_to(near, lead + (self.size,))
        flat_q = q.reshape(-1, 4)
        flat_near = near.reshape(-1, self.size)
        out = np.empty((len(flat_q), self.size))
        lo, hi = np.ascontiguousarray(lo), np.ascontiguousarray(hi)
        cs, trial = np.empty((MAX_HINGES, 2)), np.empty(MAX_HINGES)
        for i in range(len(flat_q)):
            row = np.array(flat_near[i])
            out[i] = row
            q_i = tuple(flat_q[i])
            _nearest(self._nax, self.size, self._d, q_i, lo, hi, row, out[i], cs, trial)
        return out.reshape(lead + (self.size,))

    def rate_jacobian(self, angles) -> np.ndarray:
        """``(..., 3, n)``: the last body's angular velocity, in its own frame, per unit
        rate of each hinge (``omega = J @ rates``)."""
        t = self._angles(angles, "angles")
        flat = t.reshape(-1, self.size)
        out = np.empty((len(flat), 3, self.size))
        for i in range(len(flat)):
            cs = np.empty((self.size, 2))
            _halves(flat[i], self.size, cs)
            _rates(self._nax, self.size, self._d, cs, out[i])
        return out.reshape(t.shape[:-1] + (3, self.size))
