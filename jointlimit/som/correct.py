"""The threshold correction of one orientation by a map, as plain-float functions.

:class:`~jointlimit.som.limiter.SOMLimiter` (modes ``threshold`` and ``bisect`` without a
learned boundary) calls these for one quaternion, and
:mod:`jointlimit.runtime.kernels` compiles the very same functions with numba, so the
Python and compiled engines share one source of each formula (the boundary's
counterparts are in :mod:`jointlimit.som.boundary`).

A map is read as a table ``wt`` of rows ``(w, x, y, z, |w|^2, ...)`` (any further
columns are ignored: the kernels' rows carry more). For one unit query ``a``:

* :func:`node_v`: ``|w_i|^2 - 2 w_i.a``, the part of the squared distance that depends
  on the node (the winner minimises it), summed in the order NumPy's matrix-vector
  product sums four terms, so a vectorised scan ``w2 - 2 * (w @ a)`` gives the same
  bits (a test checks it); :func:`node_d2` turns it into the squared distance;
* :func:`within`: node ``i`` lies within the threshold of ``a``; :func:`hinted_valid`
  tries a hint node and its grid neighbours first;
* :func:`bisect_reach`: the pruning radius of the bisection, :func:`select_near` the
  nodes inside it, :func:`bisect_arc` the halvings along the arc ``x -> y``;
* :func:`arc_point`: the normalised chord point (the arc's point, as slerp's);
  :func:`toward`: the sign in a given hemisphere; :func:`rejoin_twist`: a corrected
  swing times the kept twist, in the input's hemisphere.

They use only arithmetic, ``math``, tuples and element indexing, so that numba compiles
them as they are. :func:`arc_point` and :func:`node_d2` use NumPy's ufuncs instead of
``math`` so that they also take arrays, component by component (the batch bisection of
:meth:`SOMLimiter.correct` uses them that way).
"""

from __future__ import annotations

import math

import numpy as np

from ..geometry import quaternion as quat

__all__ = [
    "REACH_MARGIN",
    "arc_point",
    "bisect_arc",
    "bisect_reach",
    "chord",
    "hinted_valid",
    "node_d2",
    "node_dot",
    "node_v",
    "rejoin_twist",
    "select_near",
    "toward",
    "within",
]

#: Added to the pruning radius of the bisection: far above rounding, far below a node's
#: spacing, so that the candidate set stays exact.
REACH_MARGIN = 1e-9


def node_dot(wt, i, a0, a1, a2, a3):
    """``w_i . a`` for row ``i`` of ``wt``, summed as NumPy's matrix-vector product
    (``w @ a``, OpenBLAS) sums four terms; any order is correct to rounding, this one
    makes a vectorised scan agree to the last bit. (Rows are read as ``wt[i][c]``, so
    that a list of rows serves too: the Python path's bisection passes one.)"""
    r = wt[i]
    return (r[0] * a0 + r[2] * a2) + (r[1] * a1 + r[3] * a3)


def node_v(wt, i, a0, a1, a2, a3):
    """``|w_i|^2 - 2 w_i.a`` (``wt[i][4]`` holds ``|w_i|^2``)."""
    return wt[i][4] - 2.0 * node_dot(wt, i, a0, a1, a2, a3)


def node_d2(v):
    """The squared distance of a unit query from a node, given its :func:`node_v`
    (floats or arrays)."""
    return np.maximum(v + 1.0, 0.0)


def within(wt, i, thr2, a0, a1, a2, a3):
    """Node ``i`` within the threshold (squared: ``thr2``) of the unit ``a``."""
    return node_d2(node_v(wt, i, a0, a1, a2, a3)) <= thr2


def answer_end(wt, win, thr2, y0, y1, y2, y3, x0, x1, x2, x3):
    """Where a threshold-judged correction of ``x`` ends: the map's answer ``y`` where
    some node lies within the threshold of it, else the direction (unit, in ``x``'s
    hemisphere) of the winner ``win`` or, where the winner lies farther than the
    threshold from the unit sphere, of the nearest node that does not
    (:func:`fallback_node`). An interpolated answer (an average of nodes along a curved
    rim) can fall past the threshold of every node, and a correction ending there would
    not be valid by the limiter's own test; that node's direction is within it."""
    for i in range(len(wt)):
        if within(wt, i, thr2, y0, y1, y2, y3):
            return y0, y1, y2, y3
    return winner_direction(wt, fallback_node(wt, win, thr2, x0, x1, x2, x3), x0, x1, x2, x3)


def reaches_sphere(wt, i, thr2):
    """Node ``i``'s own direction lies within the threshold of it: its weight is no
    farther than that from the unit sphere (a map trained briefly or on few patterns
    has nodes inside the ball by more, which accept no unit quaternion at all)."""
    gap = 1.0 - math.sqrt(wt[i][4])
    return gap * gap <= thr2


def fallback_node(wt, win, thr2, x0, x1, x2, x3):
    """The node whose direction a threshold-judged correction falls back on: the winner
    ``win`` where it reaches the sphere (:func:`reaches_sphere`), else the node nearest
    ``x`` that does (the lower index on ties; ``win`` if none does)."""
    if reaches_sphere(wt, win, thr2):
        return win
    best, pick = math.inf, win
    for i in range(len(wt)):
        if reaches_sphere(wt, i, thr2):
            v = node_v(wt, i, x0, x1, x2, x3)
            if v < best:
                best, pick = v, i
    return pick


def winner_direction(wt, win, x0, x1, x2, x3):
    """Node ``win``'s weight as a unit quaternion in ``x``'s hemisphere."""
    r = wt[win]
    a0, a1, a2, a3 = r[0], r[1], r[2], r[3]
    n = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2 + a3 * a3)
    return toward((a0 / n, a1 / n, a2 / n, a3 / n), (x0, x1, x2, x3))


def hinted_valid(wt, nb, hint, thr2, a0, a1, a2, a3):
    """A node within the threshold among ``hint`` and its grid neighbours (``nb[hint,
    :8]``, -1 past the edge), or -1 (also for no hint: ``hint < 0``)."""
    if hint < 0 or hint >= len(wt):
        return -1
    if within(wt, hint, thr2, a0, a1, a2, a3):
        return hint
    for i in range(8):
        c = nb[hint, i]
        if c >= 0 and within(wt, c, thr2, a0, a1, a2, a3):
            return c
    return -1


def chord(x0, x1, x2, x3, y0, y1, y2, y3):
    """``|x - y|``."""
    d0, d1, d2, d3 = x0 - y0, x1 - y1, x2 - y2, x3 - y3
    return math.sqrt(max(d0 * d0 + d1 * d1 + d2 * d2 + d3 * d3, 0.0))


def bisect_reach(dmin, chord_xy, thr2):
    """The radius around ``x`` holding every node a halving can find within the
    threshold of a point ``p`` on the arc ``x -> y``: such a node is within ``thr +
    |x - y|`` of ``x`` (triangle inequality), and no farther than ``d(x) + 2 |x - y|``
    either (the winner of ``p`` is within ``d(p) <= d(x) + |x - y|`` of ``p``). ``dmin``
    is ``d(x)^2``, ``chord_xy`` ``|x - y|``."""
    return min(math.sqrt(dmin) + 2.0 * chord_xy, math.sqrt(thr2) + chord_xy + REACH_MARGIN)


def select_near(v, cand, m, r2, near):
    """Write into ``near`` the nodes of ``cand[:m]`` within ``sqrt(r2)`` of the query
    (``v``: their :func:`node_v`, indexed by node) and return how many."""
    mn = 0
    for jj in range(m):
        i = cand[jj]
        if node_d2(v[i]) <= r2:
            near[mn] = i
            mn += 1
    return mn


def arc_point(t, x0, x1, x2, x3, y0, y1, y2, y3):
    """The point ``t`` of the way along the arc ``x -> y`` (unit, same hemisphere): the
    normalised chord point, which traces the same great-circle arc as slerp. Floats or
    arrays (component by component)."""
    s = 1.0 - t
    p0, p1, p2, p3 = s * x0 + t * y0, s * x1 + t * y1, s * x2 + t * y2, s * x3 + t * y3
    n = np.sqrt(p0 * p0 + p1 * p1 + p2 * p2 + p3 * p3)
    return p0 / n, p1 / n, p2 / n, p3 / n


def bisect_arc(wt, near, mn, thr2, steps, x0, x1, x2, x3, y0, y1, y2, y3):
    """The point nearest ``x`` on the arc ``x -> y`` with a node within the threshold,
    to ``steps`` halvings (the arc's end ``y``, the map's answer, counts as inside).
    Only the nodes ``near[:mn]`` are asked (:func:`select_near` with
    :func:`bisect_reach`), each halving stopping at the first one inside."""
    lo, hi = 0.0, 1.0
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        p0, p1, p2, p3 = arc_point(mid, x0, x1, x2, x3, y0, y1, y2, y3)
        inside = False
        for jj in range(mn):
            if within(wt, near[jj], thr2, p0, p1, p2, p3):
                inside = True
                break
        if inside:
            hi = mid
        else:
            lo = mid
    return arc_point(hi, x0, x1, x2, x3, y0, y1, y2, y3)


def toward(y, x):
    """``y`` or ``-y`` (4 floats), whichever lies in the hemisphere of ``x``
    (``x . y >= 0``)."""
    if y[0] * x[0] + y[1] * x[1] + y[2] * x[2] + y[3] * x[3] < 0.0:
        return (-y[0], -y[1], -y[2], -y[3])
    return (y[0], y[1], y[2], y[3])


def rejoin_twist(s, t, q):
    """The corrected swing ``s`` times the kept twist ``t``, in the hemisphere of the
    input ``q`` (4 floats each)."""
    return toward(quat.mul_floats(s, t), q)
