"""A map's learned boundary (:mod:`jointlimit.som.boundary`) in static shapes, for the
JAX limiter: the acceptance test and the correction of mode ``bisect``.

:mod:`jointlimit.som.boundary` writes its per-query functions on plain floats, with
data-dependent loops and early exits that JAX cannot trace; the functions here are their
second expression, over a whole set of candidate pieces at once (each docstring names
the function it mirrors; the arithmetic is the same, term for term). Orientations are
tuples of 4 arrays; a set of pieces (:class:`Pieces`) holds the table's columns gathered
for each input (``(M, C)``, facets ``(M, C, F)``, ``F`` the most any piece uses) or the
whole table broadcast to every input (``(1, K)``).

Why evaluating every candidate gives the same answer
----------------------------------------------------
:func:`jointlimit.som.boundary.correct_outside` searches its candidates in an order
(the nearest centre first) and skips work, but every skip leaves the answer as it is:

* its answer is the nearest (largest ``p . x``) of the held projections, ties to the
  lower index, and the arc's entry where that is nearer still (it leaves the arc out
  where every projection it made was exact, each its piece's nearest point to the
  share :data:`~jointlimit.som.boundary.STEP_SHARE`: then the arc's entry, held by one
  of the candidates, is nearer by less than
  :data:`~jointlimit.som.boundary.ARC_SHARE`, which both engines require of it, so
  weighing it here, as here it always is, takes it no more than leaving it out); the
  arc's entry is the
  piece with the least start of its stretch (:func:`~jointlimit.som.boundary.chord_span`
  on ``[0, 1]``), ties to the lower index, and the point
  :func:`~jointlimit.som.boundary._arc_point` makes of it. Both are a lexicographic
  minimum, which no order of the candidates changes;
* a piece whose ball lies farther from ``x`` than the nearest point found
  (:func:`~jointlimit.som.boundary.can_beat`, with slack) holds no point nearer than it:
  its projection (held points lie in the ball) and its stretch of the arc cannot win, so
  taking it into the minimum changes nothing;
* a piece with a facet whose move lands farther than that point (``a . x`` above
  ``_cut``, less :data:`~jointlimit.som.boundary.PRUNE_TOL` of its distance) gives no
  projection nearer, to that share; the same holds for a stretch that would start past the point
  (``_arc_limit``, with slack): its point is farther than the projection found, which
  the answer keeps;
* cutting a piece's stretch at the least start found so far only drops stretches that
  start later; :func:`~jointlimit.som.boundary._arc_point` recomputes its piece's whole
  stretch anyway;
* :func:`~jointlimit.som.boundary.project_piece` with a floor gives up (on its first
  round) only where a facet's great sphere shows the piece farther than the floor, the
  case above; without a floor its rounds are those run here, and a round that moves
  nothing leaves every later round the same, so freezing it equals the loop's break.

So :func:`correct_outside` here evaluates every candidate (a projection and a stretch
each) and takes the same minimum. :func:`~jointlimit.som.boundary.correct_among` then
runs it over the pieces within chord ``r`` of ``x`` for a few radii in turn (1 degree,
the arc's chord, the fallback node's radius, the chord of the point found); each of
those sets is a mask of the candidates here. The candidates are the winner's list of
pieces (``som.boundary.piece_lists``: every piece within its ``radius`` of the winner's
centre) where the triangle inequality proves that it holds every piece within the
largest radius used (``|x - c_win| + r <= radius``), else every piece
(:mod:`jointlimit.mjx.limits` runs the whole table for those inputs, a few at a
time).
Distances are ranked by ``|p - x|^2`` summed component by component, as the scalar
functions rank them (``boundary._sq``): within ~1e-8 of ``x`` (float64; ~3e-4 in
float32) ``p . x`` rounds to 1 and ranks nothing, while the squared chord keeps its
relative precision, so an input within 1e-9 of the boundary gets the same answer from
both. The differences left are those of rounding (XLA may fuse a multiply and an add)
and of ``PRUNE_TOL``; in float32, also those of two pieces whose nearest points lie
equally far from ``x`` to float32's resolution (the nearest point of a union of pieces
jumps from one to the other there, so either answer is as near as float32 tells).

float32: the constants that move a point inside its piece (``1e-15``, ``1e-12``,
:data:`~jointlimit.som.boundary.INSIDE`) lie below float32's rounding, so in float32 a
point counts as held within :data:`HOLD_SLACK_F32` of its piece (facet values and the
ball's dot product), and the arc's entry is sought with that slack (the two passes of
:func:`~jointlimit.som.boundary._arc_point` become one). float64 keeps the numba
engine's tests, with its slack :data:`~jointlimit.som.boundary.HOLD_SLACK`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..som import boundary as bnd

__all__ = [
    "HOLD_SLACK_F32",
    "Pieces",
    "chord_span",
    "correct_among",
    "correct_outside",
    "covered",
    "exact_dtype",
    "gather",
    "holds",
    "project",
    "side",
    "table_pieces",
    "whole",
]

#: float32's slack of the acceptance test (facet values and the ball's dot product):
#: a few roundings of a dot product of unit 4-vectors.
HOLD_SLACK_F32 = 1e-6


class Pieces(NamedTuple):
    """Columns of a boundary table: centres ``c`` (4 arrays), ``reach`` (cos of the
    ball's angle), ``chord`` (its chord), facets ``a`` (4 arrays, a trailing axis of the
    facets the table stores, at most :data:`~jointlimit.som.boundary.FMAX`) and ``live``
    (the facets in use)."""

    c: tuple
    reach: jax.Array
    chord: jax.Array
    a: tuple
    live: jax.Array


def table_pieces(tab) -> Pieces:
    """The columns of a table ``(K, T_PLANES + 4 F)`` (``F`` facets a piece, at most
    :data:`~jointlimit.som.boundary.FMAX`: :func:`~jointlimit.mjx.limit_params` keeps as
    many as the map's pieces use): arrays ``(K,)`` and ``(K, F)``."""
    o = bnd.T_PLANES
    nf = (tab.shape[1] - o) // 4
    return Pieces(
        c=tuple(tab[:, bnd.T_CENTRE + i] for i in range(4)),
        reach=tab[:, bnd.T_REACH],
        chord=tab[:, bnd.T_CHORD],
        a=tuple(tab[:, o + i : o + 4 * nf : 4] for i in range(4)),
        live=jnp.arange(nf) < tab[:, bnd.T_NF][:, None],
    )


def gather(t: Pieces, idx) -> Pieces:
    """The pieces ``idx`` (any integer shape, entries in range) of :func:`table_pieces`."""
    return jax.tree_util.tree_map(lambda v: v[idx], t)


def whole(t: Pieces) -> Pieces:
    """Every piece, for every input: a leading axis of 1."""
    return jax.tree_util.tree_map(lambda v: v[None], t)


def _pick(v, pos):
    """``v (M, C, ...)`` (or ``(1, C, ...)``) at candidate ``pos (M,)``: ``(M, ...)``."""
    if v.shape[0] == 1:
        return v[0][pos]
    ix = pos.reshape(pos.shape + (1,) * (v.ndim - 1))
    return jnp.take_along_axis(v, ix, axis=1)[:, 0]


def _dot(t, x):
    """A table row's 4-vector with ``x``, summed as the table's functions sum it."""
    return (t[0] * x[0] + t[2] * x[2]) + (t[1] * x[1] + t[3] * x[3])


def _facets(a, p):
    """Every facet's value at ``p`` (arrays of the pieces' shape): a trailing facet axis."""
    q = tuple(v[..., None] for v in p)
    return (a[0] * q[0] + a[2] * q[2]) + (a[1] * q[1] + a[3] * q[3])


def _sq(p, x):
    """``|p - x|^2`` of tuples of 4 arrays: ``boundary._sq``, the scalar code's own
    ranking, on arrays."""
    return bnd._sq(*p, *x)


def _norm(p):
    return jnp.sqrt(p[0] * p[0] + p[1] * p[1] + p[2] * p[2] + p[3] * p[3])


def _slack(dtype) -> float:
    return bnd.HOLD_SLACK if exact_dtype(dtype) else HOLD_SLACK_F32


def exact_dtype(dtype) -> bool:
    """float64 (the numba engine's arithmetic, tests and all), not float32."""
    return jnp.finfo(dtype).eps < 1e-10


def side(pc: Pieces, x):
    """boundary.side for every piece: the sign (1 or -1) that puts ``x`` in the
    hemisphere of the piece's centre, and ``|c . x|``."""
    d = _dot(pc.c, x)
    return jnp.where(d < 0.0, -1.0, 1.0).astype(d.dtype), jnp.abs(d)


def _signed(sg, x):
    """``x`` (4 arrays) times the signs ``sg`` (broadcast)."""
    return tuple(sg * v for v in x)


def holds(pc: Pieces, p):
    """boundary.piece_holds for every piece of ``pc`` at ``p`` (arrays that broadcast
    with the pieces' shape), ``p`` in the hemisphere of each piece's centre, within
    :data:`~jointlimit.som.boundary.HOLD_SLACK` (float32: :data:`HOLD_SLACK_F32`)."""
    s = _slack(pc.reach.dtype)
    sg, d = side(pc, p)
    v = sg[..., None] * _facets(pc.a, p)
    return (d >= pc.reach - s) & jnp.all(~(v > s), axis=-1)


def project(pc: Pieces, x):
    """boundary.project_piece with no floor, for every piece: ``(held, p)``. The rounds
    run in a ``lax.while_loop``, at most :data:`~jointlimit.som.boundary.PROJECT_ROUNDS`
    and no more than the slowest piece needs; a piece stops where a round moves nothing
    (the loop's break; in float32, where nothing is violated by more than
    :data:`HOLD_SLACK_F32`) or the rim's direction vanishes (held False). ``x`` is taken in
    the hemisphere of each piece's centre and the points come back in ``x``'s."""
    shape = jnp.broadcast_shapes(pc.reach.shape, x[0].shape)
    sg, _ = side(pc, x)
    sg = jnp.broadcast_to(sg, shape)
    p0 = tuple(jnp.broadcast_to(v, shape) for v in _signed(sg, x))
    c, reach = pc.c, pc.reach
    ca = reach + 1e-12 * (1.0 - reach)
    sa = jnp.sqrt(jnp.maximum(1.0 - ca * ca, 0.0))
    live0 = jnp.ones(shape, bool)
    # float32: a point within the acceptance test's slack is held, and a move there is
    # rounding (which can keep a point moving round after round); float64 moves while
    # any facet or the ball is violated, as the numba engine does
    tol = 0.0 if exact_dtype(reach.dtype) else HOLD_SLACK_F32

    def more(state):
        i, _, live, failed = state
        return (i < bnd.PROJECT_ROUNDS) & jnp.any(live & ~failed)

    def body(state):
        i, p, live, failed = state
        v = _facets(pc.a, p)
        worst = jnp.max(v, axis=-1)
        fw = jnp.argmax(v, axis=-1)  # the first of the largest
        has = worst > tol
        af = tuple(jnp.take_along_axis(jnp.broadcast_to(ai, v.shape), fw[..., None], -1)[..., 0]
                   for ai in pc.a)  # fmt: skip
        step = worst * (1.0 + bnd.STEP_SHARE) + bnd.STEP_FLOOR
        q = tuple(pi - step * ai for pi, ai in zip(p, af, strict=True))
        n = _norm(q)
        q = tuple(jnp.where(has, qi / n, pi) for qi, pi in zip(q, p, strict=True))
        d = _dot(c, q)
        inb = d < reach - tol
        u = tuple(qi - d * ci for qi, ci in zip(q, c, strict=True))
        un = _norm(u)
        gone = inb & (un < 1e-15)
        r = tuple(ca * ci + sa * ui / un for ci, ui in zip(c, u, strict=True))
        q = tuple(jnp.where(inb, ri, qi) for ri, qi in zip(r, q, strict=True))
        go = live & ~failed
        p = tuple(jnp.where(go, qi, pi) for qi, pi in zip(q, p, strict=True))
        return i + 1, p, go & (has | inb) & ~gone, failed | (go & gone)

    _, p, _, failed = jax.lax.while_loop(
        more, body, (jnp.int32(0), p0, live0, jnp.zeros(shape, bool))
    )
    return ~failed & holds(pc, p), _signed(sg, p)


def _facet_span(pc: Pieces, x, d):
    """boundary._facet_span with no cut on ``[0, 1]``: ``(lo, hi)``, empty where
    ``lo > hi``. The facets' half-lines ``u + t w <= 0`` intersected at once (the loop
    meets the same bounds one at a time); the facets the loop skips cannot move the
    stretch (``|a . d| <= |d|``) and are left out alike."""
    reach = jnp.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2] + d[3] * d[3]) * (1.0 + 1e-6)
    u = _facets(pc.a, x)
    w = _facets(pc.a, d)
    r = reach[..., None]
    skip = -u >= r
    empty = jnp.any(~skip & ((u > r) | ((w == 0.0) & (u > 0.0))), axis=-1)
    up = ~skip & (w > 0.0)
    down = ~skip & (w < 0.0)
    one = jnp.ones_like(w)
    hi = jnp.min(jnp.where(up, -u / jnp.where(up, w, one), jnp.inf), axis=-1)
    lo = jnp.max(jnp.where(down, u / -jnp.where(down, w, -one), -jnp.inf), axis=-1)
    lo, hi = jnp.maximum(lo, 0.0), jnp.minimum(hi, 1.0)
    return jnp.where(empty, 1.0, lo), jnp.where(empty, 0.0, hi)


def _ball_span(pc: Pieces, x, d, lo, hi):
    """boundary._ball_span on the stretches ``[lo, hi]``: ``(start, end)``."""
    r = pc.reach
    cx = _dot(pc.c, x)
    cd = _dot(pc.c, d)
    xx = (x[0] * x[0] + x[2] * x[2]) + (x[1] * x[1] + x[3] * x[3])
    xd = (x[0] * d[0] + x[2] * d[2]) + (x[1] * d[1] + x[3] * d[3])
    e = (d[0] * d[0] + d[2] * d[2]) + (d[1] * d[1] + d[3] * d[3])
    qa = cd * cd - r * r * e
    qb = cx * cd - r * r * xd
    qc = cx * cx - r * r * xx
    disc = qb * qb - qa * qc
    real = disc >= 0.0
    q = -(qb + jnp.copysign(jnp.sqrt(jnp.maximum(disc, 0.0)), qb))
    t1 = jnp.where(real & (qa != 0.0), q / jnp.where(qa != 0.0, qa, 1.0), hi)
    t2 = jnp.where(real & (q != 0.0), qc / jnp.where(q != 0.0, q, 1.0), hi)
    t1 = jnp.where((lo < t1) & (t1 < hi), t1, hi)
    t2 = jnp.where((lo < t2) & (t2 < hi), t2, hi)
    t1, t2 = jnp.minimum(t1, t2), jnp.maximum(t1, t2)
    a = lo
    start, end = jnp.ones_like(cx), jnp.zeros_like(cx)
    stop = jnp.zeros(cx.shape, bool)
    for b in (t1, t2, hi):  # the first held stretch, joined with held ones right after it
        on = ~stop & (a <= b)
        mid = 0.5 * (a + b)
        n2 = xx + mid * (2.0 * xd + mid * e)
        held = cx + mid * cd >= r * jnp.sqrt(jnp.maximum(n2, 0.0))
        stop = stop | (on & ~held & (start <= end))
        start = jnp.where(on & held & (start > end), a, start)
        end = jnp.where(on & held, b, end)
        a = jnp.maximum(a, b)
    return start, end


def _signed_span(pc: Pieces, x, d):
    """boundary._signed_span on ``[0, 1]`` (the sign already applied)."""
    lo, hi = _facet_span(pc, x, d)
    s, t = _ball_span(pc, x, d, lo, hi)
    return jnp.where(lo > hi, lo, s), jnp.where(lo > hi, hi, t)


def chord_span(pc: Pieces, x, d):
    """boundary.chord_span on ``[0, 1]`` for every piece: ``(start, end)``, the earlier
    of the stretches held on either side of the centre's equator; the negated chord's
    only where some input's chord reaches the far side (a ``lax.cond``)."""
    cx, cd = _dot(pc.c, x), _dot(pc.c, d)
    b = cx + cd
    plus = (cx >= 0.0) | (b >= 0.0)
    minus = (cx < 0.0) | (b < 0.0)
    s1, t1 = _signed_span(pc, x, d)
    s1, t1 = jnp.where(plus, s1, 1.0), jnp.where(plus, t1, 0.0)

    def negated():
        neg = jnp.asarray(-1.0, cx.dtype)
        return _signed_span(pc, _signed(neg, x), _signed(neg, d))

    s2, t2 = jax.lax.cond(jnp.any(minus), negated, lambda: (jnp.ones_like(s1), jnp.zeros_like(t1)))
    use = minus & (s2 <= t2) & ((s1 > t1) | (s2 < s1))
    return jnp.where(use, s2, s1), jnp.where(use, t2, t1)


def _arc_point(pc1: Pieces, first, last, x, y):
    """boundary._arc_point for one piece per input (``pc1`` arrays ``(M,)``), its
    stretch ``[first, last]``: ``(held, p)``, the first of the nudged points
    (:data:`~jointlimit.som.boundary.NUDGES`, all evaluated at once) that the piece holds
    by :data:`~jointlimit.som.boundary.INSIDE`, else the first it holds at all."""
    s = _slack(first.dtype)
    share = jnp.asarray(bnd.NUDGES, first.dtype)
    t = first[:, None] + share * (last - first)[:, None]  # (M, nudges)
    p = tuple((1.0 - t) * xi[:, None] + t * yi[:, None] for xi, yi in zip(x, y, strict=True))
    n = jnp.sqrt(p[0] * p[0] + p[1] * p[1] + p[2] * p[2] + p[3] * p[3])
    p = tuple(v / n for v in p)
    c = _dot(tuple(v[:, None] for v in pc1.c), p)
    sg = jnp.where(c < 0.0, -1.0, 1.0).astype(c.dtype)  # each point in its centre's side
    c = jnp.abs(c)
    v = sg[..., None] * _facets(tuple(ai[:, None, :] for ai in pc1.a), p)
    reach, live = pc1.reach[:, None], pc1.live[:, None, :]
    if exact_dtype(c.dtype):
        m = bnd.INSIDE
        held = (c >= reach + m) & jnp.all(~live | (v <= -m), axis=-1)
        plain = (c >= reach - s) & jnp.all(~(v > s), axis=-1)  # piece_holds
        held = jnp.concatenate([held, plain], axis=-1)
        p = tuple(jnp.concatenate([v, v], axis=-1) for v in p)
    else:
        held = (c >= reach - s) & jnp.all(~live | (v <= s), axis=-1)
    k = jnp.argmax(held, axis=-1)  # the first held
    return jnp.any(held, axis=-1), tuple(jnp.take_along_axis(v, k[:, None], -1)[:, 0] for v in p)


class _Found(NamedTuple):
    found: jax.Array
    p: tuple


def correct_outside(pc: Pieces, mask, held, pd, pp, s, t, x, y) -> _Found:
    """boundary.correct_outside over the candidates ``mask (M, C)``, given every
    candidate's projection (``held``, ``pp``, its ``pd = |p - x|^2``) and stretch
    ``(s, t)`` of the arc ``x -> y``: the nearest held projection (ties to the lower
    index), or the arc's entry where that is nearer (module docstring: the same
    answer)."""
    ok = mask & held
    dm = jnp.where(ok, pd, jnp.inf)
    jp = jnp.argmin(dm, axis=-1)  # the first of the nearest: the lower index
    anyp = jnp.any(ok, axis=-1)
    best = jnp.min(dm, axis=-1)
    b = tuple(_pick(v, jp) for v in pp)
    arc = mask & (s <= t)
    ja = jnp.argmin(jnp.where(arc, s, jnp.inf), axis=-1)
    anya = jnp.any(arc, axis=-1)
    pc1 = jax.tree_util.tree_map(lambda v: _pick(v, ja), pc)
    xa = tuple(v[:, 0] for v in x)
    ya = tuple(v[:, 0] for v in y)
    ha, pa = _arc_point(pc1, _pick(s, ja), _pick(t, ja), xa, ya)
    take = anya & ha & (_sq(pa, xa) < best * (1.0 - bnd.ARC_SHARE))
    kept = tuple(jnp.where(anyp, v, w) for v, w in zip(b, xa, strict=True))
    out = tuple(jnp.where(take, u, v) for u, v in zip(pa, kept, strict=True))
    return _Found(anyp | take, out)


def correct_among(pc: Pieces, listed, everyone: Pieces, selfheld, x, y):
    """boundary.correct_among (and correct_to_boundary) for the inputs ``x`` (canonical,
    unit, held by no piece) toward the map's answers ``y`` (``x``'s hemisphere), over the
    candidate pieces ``pc`` (``listed (M, C)``: the entries in use): ``(p, rmax)``, the
    correction and the largest chord radius whose pieces it needed (the candidates
    must hold every piece within ``rmax`` of ``x`` for the answer to be the engine's).
    ``everyone``: every piece (:func:`whole`), ``selfheld (K,)``: the pieces that hold
    their own centre (the fallback's nodes).

    The engine's steps run as four rounds of a ``lax.fori_loop`` (one copy of
    :func:`correct_outside`), each over the pieces within its radius, skipped (a
    ``lax.cond``) where no input takes it: the pieces within 1 degree; where nothing
    held a point there, those along the whole arc; where still nothing, the arc toward
    the node nearest ``x`` whose piece holds its centre; and the pieces within the chord
    of the point found, where that is farther than the round's radius."""
    xc = tuple(v[:, None] for v in x)
    held, pp = project(pc, xc)
    pd = _sq(pp, xc)
    cx = _sq(pc.c, _signed(side(pc, xc)[0], xc))  # to x or -x, the nearer
    d = tuple(b - a for a, b in zip(x, y, strict=True))
    chord = jnp.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2] + d[3] * d[3])
    # the fallback's node: near_pieces(chord, nearest=True) over every piece
    se = side(everyone, xc)[0]  # (M, K)
    ce = _sq(everyone.c, _signed(se, xc))
    r3 = jnp.maximum(chord, jnp.sqrt(jnp.min(ce, axis=-1)))
    lim3 = everyone.chord + r3[:, None] + 1e-9
    nodes = selfheld[None, :] & (ce <= lim3 * lim3)
    # where none of those holds its centre: the nearest of every piece that does, and
    # the round's radius grows to it
    near = jnp.any(nodes, axis=-1)
    nodes = jnp.where(near[:, None], nodes, selfheld[None, :])
    pick = jnp.argmin(jnp.where(nodes, ce, jnp.inf), axis=-1)
    has = jnp.any(nodes, axis=-1)
    far = jnp.maximum(chord, jnp.sqrt(jnp.take_along_axis(ce, pick[:, None], axis=-1)[:, 0]))
    r3 = jnp.where(near, r3, far)
    sp = jnp.take_along_axis(se, pick[:, None], axis=-1)[:, 0]
    node = tuple(sp * v[0][pick] for v in everyone.c)  # in x's hemisphere
    near1 = jnp.full(chord.shape, bnd.NEAR_CHORD, chord.dtype)
    no = jnp.zeros(chord.shape, bool)
    shape = jnp.broadcast_shapes(cx.shape, pd.shape)

    def spans(yy, s, t, redo):
        def new():
            s, t = chord_span(pc, xc, tuple(b - a for a, b in zip(xc, yy, strict=True)))
            return jnp.broadcast_to(s, shape), jnp.broadcast_to(t, shape)

        return jax.lax.cond(redo, new, lambda: (s, t))

    def body(i, st):
        found, p, radius, rmax, ycur, s, t = st
        three = (i == 2) & ~found
        ycur = tuple(jnp.where(three, u, v) for u, v in zip(node, ycur, strict=True))
        yc = tuple(v[:, None] for v in ycur)
        s, t = spans(yc, s, t, (i == 0) | jnp.any(three))
        reach = jnp.sqrt(_sq(p, x))
        r = jnp.where(i == 0, near1, jnp.where(i == 1, chord, jnp.where(i == 2, r3, reach)))
        on = jnp.where(
            i == 0,
            ~no,
            jnp.where(
                i == 1,
                ~found & (chord > bnd.NEAR_CHORD),
                jnp.where(i == 2, three & has, found & (reach > radius)),
            ),
        )
        # a round no input takes is skipped
        lim = pc.chord + r[:, None] + 1e-9
        mask = listed & (cx <= lim * lim)

        def take():
            return correct_outside(pc, mask, held, pd, pp, s, t, xc, yc)

        a = jax.lax.cond(jnp.any(on), take, lambda: _Found(found, p))
        found = jnp.where(three, a.found & has, jnp.where(on, a.found, found))
        p = tuple(jnp.where(on, u, v) for u, v in zip(a.p, p, strict=True))
        radius = jnp.where(on & (i == 1), chord, jnp.where(three, 0.0, radius))
        rmax = jnp.where(on | three, jnp.maximum(rmax, r), rmax)
        return found, p, radius, rmax, ycur, s, t

    zero = jnp.zeros(shape, chord.dtype)
    st0 = (no, tuple(x), near1, near1, tuple(y), zero, zero)
    found, p, _, rmax, ycur, _, _ = jax.lax.fori_loop(0, 4, body, st0)
    # where nothing holds a point: the fallback's node, or the answer (no node)
    fall = tuple(jnp.where(has, u, v) for u, v in zip(node, y, strict=True))
    out = tuple(jnp.where(found, u, v) for u, v in zip(p, fall, strict=True))
    return out, rmax


def covered(delta, rmax, radius):
    """The winner's list holds every piece within chord ``rmax`` of ``x`` where
    ``|x - c_win| + rmax <= radius[win]`` (``delta = |x - c_win|``; the triangle
    inequality, som.boundary.piece_lists)."""
    return delta + rmax <= radius
