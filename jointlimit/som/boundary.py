"""A learned boundary that follows the training data's own edge (not a band around it).

Each map node ``j`` owns a *piece*: the convex hull of its patch of training samples (its
``patch`` nearest samples and every sample it wins), taken in the node's gnomonic chart
(``g(x) = B_j^T x / (w_j . x)``, ``B_j`` an orthonormal basis of the tangent space at the
unit node direction ``w_j``). The chart maps great circles to straight lines, so a hull
facet ``n . g <= h`` is the great-sphere half-space ``a . x <= 0`` with
``a = B_j n - (h + margin) w_j``: a piece is a handful of 4-vectors, tested with one dot
product each. A piece is also bounded by a ball around its node (``w_j . x >= reach``, the
angle to the farthest patch sample plus the margin). An orientation is *accepted* when
some piece holds it.

Why pieces wider than the sample spacing: any union of balls (around nodes or samples)
leaves a residual about its radius, because the boundary lies between samples; the
outermost of ``k`` samples in a patch lies about ``spacing / k`` inside the boundary, and
the hull's facets join them with straight chords. ``margin_deg`` (rotation degrees) moves
every facet outward by about that much, so that held-out valid orientations between the
outermost samples are still accepted; maps learned from samples of a range calibrate it by
cross-validation (:func:`calibrate_margin`). The hulls are SciPy's Qhull (brute force over
pairs and triples of samples where Qhull refuses degenerate points).

Flat data (pure swings, twist zero: a 2-D sheet of the 3-sphere) gives a planar patch; its
hull is taken in the patch's plane and two facets at the sheet's thickness plus the margin
bound it across. Solid data (swing and twist) keeps, of each piece's 3-D hull, the facets
with no training sample just beyond their middle (the edge of the data), and leaves the
piece's interior sides to its ball: the hull of a few dozen samples covers only part of
their ball, and neighbouring pieces would otherwise leave gaps inside the range.

The per-query tests and the correction are plain-float functions over one table (a row per
node, columns ``T_*``), written so that numba compiles them unchanged
(:mod:`jointlimit.runtime.kernels`) and the Python path calls them as they are.

The correction
--------------
An orientation ``x`` (canonical, unit) that no piece holds goes to the nearest accepted
point found among two kinds of candidates (:func:`correct_to_boundary`):

* ``x`` projected onto each candidate piece (:func:`project_piece`: the most violated
  facet's great sphere or the ball's rim in turn, :data:`PROJECT_ROUNDS` rounds at most,
  kept where the piece then holds it);
* the first point of the arc from ``x`` toward the map's answer ``y`` that a piece holds,
  computed exactly, not bisected. On the chord ``p(t) = x + t (y - x)``, ``t`` in
  ``[0, 1]`` (normalised, it runs along the arc), a facet holds ``p(t)`` where
  ``a.x + t a.(y - x) <= 0``, a half-line in ``t``; the ball holds it where
  ``c.p(t) >= reach |p(t)|``, whose sign changes only at the roots of a quadratic in
  ``t``, which cut ``[0, 1]`` into at most three stretches tested at their middles. A
  piece's held ``t`` form the first such stretch of the intersection
  (:func:`chord_span`), the entry is the least start over the pieces, and the rounded
  point is checked against its piece and nudged into its stretch by the fixed shares
  :data:`NUDGES` where it falls a rounding outside (:func:`arc_entry`).

The arc is searched only where a projection was not *exact*: a projection that
reaches a held point in one move (onto one facet's great sphere, or the ball's rim) is
its piece's nearest point (to the share :data:`STEP_SHARE` by which a facet's move
steps past its great sphere), so where every searched piece's projection is, their
nearest is the answer, and no point of the arc (held by one of those pieces) is nearer
by more than that share; the arc's entry replaces a projection only where it is nearer
by more (:data:`ARC_SHARE`), so leaving it out changes nothing. A
simulation's small corrections are mostly of that kind, and the engine then needs no map
answer ``y`` at all (:func:`project_among`).

The candidates are the pieces whose ball comes within chord :data:`NEAR_CHORD` of ``x``
(:func:`near_pieces`); a point nearer than the one found (and any earlier point of the
arc) lies within its chord of ``x``, so where that chord is longer, the pieces up to it
are taken and the search repeated. Where nothing near holds a point, the pieces along
the whole arc are searched, and where neither kind finds a held point there, the arc
heads for the nearest node whose piece holds it instead. Points are ranked by their
squared chord to ``x`` (:func:`_sq`), which stays precise where ``p . x`` rounds to 1
(within ~1e-8 of ``x``), and the bounds below take the sine of the nearest point's
angle from that chord (:func:`_chord_floor`). A piece is skipped when it cannot beat the
nearest point found so far: its ball lies too far (:func:`can_beat`), or one facet's
move would land farther, less the share :data:`PRUNE_TOL` of that distance (neighbouring
pieces share facets, so their projections coincide to rounding: :func:`_cut`), or its
arc stretch would start past that distance.
The piece with the nearest centre is searched first, then the candidates in index order,
and ties go to the lower index: the Python path and the kernel search the same pieces in
the same order and agree bit for bit.

Every loop has a fixed bound (nodes, :data:`FMAX` facets, three stretches,
:data:`PROJECT_ROUNDS`, :data:`NUDGES`); the skips only save work, so a vectorised
version may evaluate every candidate and take the same minimum.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import numbers

import numpy as np

from ..errors import Error
from ..geometry import quaternion as quat
from ..geometry.arrays import real_array


class BoundaryError(Error, ValueError):
    """A boundary that cannot be fitted or built: bad weights, data or parameters."""


class SparseCoverError(BoundaryError):
    """The calibrated margin comes out wider than :data:`MAX_MARGIN_DEG`: held-out blocks
    of the data fall that far outside the boundary of the rest, so the data do not cover
    their range densely enough to locate its edge. ``margin_deg`` holds that margin."""

    def __init__(self, margin_deg: float):
        self.margin_deg = float(margin_deg)
        super().__init__(
            f"held-out blocks of the data fall up to {self.margin_deg:.1f}° outside the "
            f"rest (more than {MAX_MARGIN_DEG:g}°): too sparse a cover to locate the "
            "range's edge"
        )


__all__ = [
    "Boundary",
    "BoundaryError",
    "SparseCoverError",
    "MAX_MARGIN_DEG",
    "MAX_PATCH",
    "table_problem",
    "fit_boundary",
    "fit_options",
    "checked_margin",
    "calibrate_margin",
    "FMAX",
    "side",
    "piece_holds",
    "holding_piece",
    "near_pieces",
    "can_beat",
    "chord_span",
    "arc_entry",
    "project_piece",
    "correct_outside",
    "correct_among",
    "project_among",
    "correct_to_boundary",
    "piece_lists",
    "PIECES",
]

#: Most facets a piece keeps (the nearest ones to its node when its hull has more). Solid
#: pieces of irregular ranges keep more than 24 edge facets (the shipped shoulder maps' up
#: to 38, below the cap): a cut facet leaves its side to the piece's ball, which reaches
#: past the data's edge (with 24, the sinus's residual p95 under ``jointlimit ranges``
#: was 1.11-1.44° on seeds 0-2, against 0.86-1.33° with every facet kept).
FMAX = 40
#: Most edges of a flat piece's polygon (two more facets bound its sheet): reduced to
#: these by :func:`_hull_2d`, which keeps the polygon inside the hull.
FLAT_EDGES = 22
# table columns: unit node direction (4), cos of the ball's angle, its chord, facet count,
# then FMAX facets of 4 floats
T_CENTRE, T_REACH, T_CHORD, T_NF, T_PLANES = 0, 4, 5, 6, 7
ROW = T_PLANES + 4 * FMAX
#: Most rounds of the projection of an input onto one piece (most violated facet first;
#: a round that moves nothing ends it). Near the boundary one or two rounds settle; far
#: outside a solid piece the alternating moves can take many more (uniformly random
#: orientations on ``shoulder_right.npz``: 59 of 50 625 projections took 13 to 96
#: rounds). A bound of 12 left those pieces unheld, and the correction of orientations
#: 35-60 degrees out then landed up to 3 degrees farther than a held point of theirs.
PROJECT_ROUNDS = 128
#: Widest ball a piece may have (quaternion radians): narrower than a hemisphere, so that
#: a piece holds a rotation in one sign only (:func:`side`).
_BALL_MAX = 0.5 * math.pi - 1e-6
#: Least angle (radians) of a piece's ball, and half of it its least chord in a table: a
#: narrower ball holds no rounded point (a map whose pieces were all points was read,
#: and then corrected nothing).
_BALL_MIN = 2e-6
_FLAT = 0.02  # a patch whose third principal spread is below this share of the first is flat


@dataclasses.dataclass(frozen=True)
class Boundary:
    """A map's learned boundary: ``table (K, ROW)`` (see the module docstring), the margin
    it was fitted with (rotation degrees) and the patch size.

    ``core`` (optional, the table's shape): the same pieces with :data:`CORE_SHARE` of the
    margin, where :class:`~jointlimit.som.limiter.SOMLimiter` with ``onto="core"`` puts
    the poses it corrects. The margin accepts the valid poses that fall between the
    outermost training samples (a cross-validated quantile of how far outside they fall),
    so the accepted region reaches past the true range by up to the margin; a pose judged
    invalid is better corrected onto a region that the samples support, inside it."""

    table: np.ndarray
    margin_deg: float = 0.3
    patch: int = 64
    core: np.ndarray | None = None

    def __post_init__(self):
        t = _checked_table(self.table, "boundary table")
        object.__setattr__(self, "table", t)
        if self.core is not None:
            core = _checked_table(self.core, "boundary core")
            if core.shape != t.shape or not np.array_equal(core[:, :4], t[:, :4]):
                raise BoundaryError("boundary core must have the table's shape and centres")
            object.__setattr__(self, "core", core)
        checked_margin(self.margin_deg)
        _check_patch(self.patch)

    @property
    def core_table(self) -> np.ndarray:
        """The table corrections of judged poses go onto: :attr:`core`, or the table
        itself where the boundary has no core (no margin)."""
        return self.table if self.core is None else self.core

    @property
    def n_nodes(self) -> int:
        return len(self.table)

    def holds(self, q) -> np.ndarray:
        """bool ``(...)``: some piece holds the (sign-canonicalised) orientation."""
        x = quat.canonical(quat.as_unit(q))
        flat = x.reshape(-1, 4)
        out = holds_batch(self.table, flat)
        return out.reshape(x.shape[:-1])


def _checked_table(table, name: str) -> np.ndarray:
    """A read-only float64 copy of a piece table, or one ValueError naming ``name``."""
    t = np.ascontiguousarray(real_array(table, name, BoundaryError, copy=True))  # (sorted below)
    if t.ndim != 2 or t.shape[1] != ROW:
        raise BoundaryError(f"{name} must have shape (K, {ROW}); got {t.shape}")
    if not np.all(np.isfinite(t)):
        raise BoundaryError(f"{name} must be finite")
    problem = table_problem(t)
    if problem is not None:
        raise BoundaryError(f"{name}: {problem}")
    _nearest_facets_first(t)
    t.setflags(write=False)
    return t


#: Tolerance of a table's unit vectors (centres, facets) and of its chords against its
#: reaches: far above the rounding of a fit, far below any real difference.
_UNIT_TOL = 1e-6


def table_problem(t: np.ndarray) -> str | None:
    """What is wrong with the contents of a finite ``(K, ROW)`` piece table (the first
    thing found), or None: no pieces; facet counts that are not whole numbers in ``[0,
    FMAX]``; centres or facets (the first ``nf`` of a row) that are not unit 4-vectors;
    a ball's reach (the cosine of its angle) outside ``(0, 1]``, its chord below
    ``_BALL_MIN / 2`` or not ``2 sin(angle / 2)`` of that angle. :class:`Boundary` and
    the map files check it."""
    if len(t) == 0:
        return "has no pieces (no rows)"
    nf = t[:, T_NF]
    bad = np.flatnonzero((nf < 0) | (nf > FMAX) | (nf != np.round(nf)))
    if len(bad):
        return f"facet counts must be whole numbers in [0, {FMAX}] (row {int(bad[0])})"
    with np.errstate(over="ignore", invalid="ignore"):  # a huge entry: an infinite length
        length = np.linalg.norm(t[:, T_CENTRE : T_CENTRE + 4], axis=1)
        facet_length = np.linalg.norm(t[:, T_PLANES:].reshape(len(t), FMAX, 4), axis=2)
    bad = np.flatnonzero(~(np.abs(length - 1.0) <= _UNIT_TOL))
    if len(bad):
        i = int(bad[0])
        return f"centres must be unit quaternions (row {i} has length {length[i]:.6g})"
    reach, chord = t[:, T_REACH], t[:, T_CHORD]
    bad = np.flatnonzero((reach <= 0.0) | (reach > 1.0) | ~(chord >= 0.5 * _BALL_MIN))
    if len(bad):
        i = int(bad[0])
        return (
            "reach or chord out of range: a ball is wider than a point and narrower than a "
            f"hemisphere (reach, a cosine, in (0, 1], chord at least {0.5 * _BALL_MIN:g}; "
            f"row {i} has reach {reach[i]:.6g} and chord {chord[i]:.6g})"
        )
    bad = np.flatnonzero(~(np.abs(chord * chord - (2.0 - 2.0 * reach)) <= _UNIT_TOL))
    if len(bad):
        i = int(bad[0])
        return (
            f"reach or chord out of range: a ball's chord must be that of its angle, "
            f"sqrt(2 - 2 reach) (row {i} has chord {chord[i]:.6g} for reach {reach[i]:.6g})"
        )
    used = np.arange(FMAX)[None, :] < nf[:, None]
    bad = np.argwhere(used & ~(np.abs(facet_length - 1.0) <= _UNIT_TOL))
    if len(bad):
        return f"facets must be unit 4-vectors (row {int(bad[0, 0])}, facet {int(bad[0, 1])})"
    return None


def _nearest_facets_first(t: np.ndarray) -> None:
    """Each piece's facets in place, the nearest its centre first (``a . c`` from 0
    down, rounded to 1e-9 so that rounding does not reorder near-equal ones; the empty
    slots stay last; equal ones by their components, so that the order is the facets'
    own and not that of the factorisation that found them: the two facets across a flat
    patch's sheet are +-v for a singular vector v whose sign each LAPACK build picks). A
    correction skips a piece at the first facet that keeps it farther than the nearest
    point found; that is mostly the facet it shares with its neighbour next to the
    input, one of the nearest its centre, so it is met early. Only the work changes:
    every test takes every facet, and the projection's ties between facets are ties of
    value (any order gives the same point to rounding)."""
    planes = t[:, T_PLANES:].reshape(len(t), FMAX, 4)
    key = np.round(-np.einsum("kfi,ki->kf", planes, t[:, :4]), 9)
    key[np.arange(FMAX)[None, :] >= t[:, T_NF, None]] = np.inf
    comp = np.round(planes, 9)
    order = np.lexsort((comp[..., 3], comp[..., 2], comp[..., 1], comp[..., 0], key), axis=1)
    t[:, T_PLANES:] = np.take_along_axis(planes, order[:, :, None], axis=1).reshape(len(t), -1)


def _tangent_basis(c: np.ndarray) -> np.ndarray:
    """``(4, 3)`` orthonormal basis of the tangent space at unit ``c``: the quaternion
    products ``c i``, ``c j``, ``c k`` (multiplying by a unit quaternion is a rotation of
    4-space, so they are orthonormal and orthogonal to ``c 1 = c``). A formula, not a
    factorisation: an SVD of the tangent projector (three equal singular values) returns
    whichever basis its LAPACK build picks, and the fitted tables then differed between
    machines."""
    return quat.multiply(c[None, :], np.eye(4)[1:]).T


def _unique_planes(n: np.ndarray, h: np.ndarray, extra: list[np.ndarray]):
    """Drop repeated facets (coplanar points give one facet several times)."""
    if len(n) == 0:
        return n, h, extra
    key = np.round(np.concatenate([n, h[:, None]], axis=1) * 1e7)
    _, first = np.unique(key, axis=0, return_index=True)
    first = np.sort(first)
    return n[first], h[first], [e[first] for e in extra]


def _qhull(p: np.ndarray):
    """SciPy's Qhull hull of ``p``, or None where Qhull refuses the points (too few, or
    all in a lower-dimensional flat)."""
    from scipy.spatial import ConvexHull, QhullError

    if len(p) <= p.shape[1]:
        return None
    try:
        return ConvexHull(p)
    except (QhullError, ValueError):
        return None


def _hull_2d(p: np.ndarray, tol: float, most: int | None = None):
    """Edges of the 2-D hull of ``p (n, 2)``: ``(normals (E, 2), offsets, centres, radii)``.

    With ``most``, a hull of more vertices is first reduced to ``most`` of them by
    dropping, one at a time, the vertex whose triangle with its two neighbours is the
    smallest: the reduced polygon lies inside the hull (its edges are chords of it).
    """
    hull = _qhull(p)
    if hull is None:
        return _hull_2d_pairs(p, tol)
    v = list(hull.vertices)  # counter-clockwise
    if most is not None:
        q = p[v]
        while len(v) > max(int(most), 3):
            a, b, c = np.roll(q, 1, axis=0), q, np.roll(q, -1, axis=0)
            area = np.abs(
                (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1])
                - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
            )
            k = int(np.argmin(area))
            del v[k]
            q = np.delete(q, k, axis=0)
    q = p[v]
    d = np.roll(q, -1, axis=0) - q
    ln = np.linalg.norm(d, axis=1)
    ok = ln > 1e-12
    q, d, ln = q[ok], d[ok], ln[ok]
    nrm = np.stack([d[:, 1], -d[:, 0]], axis=1) / ln[:, None]  # outward (counter-clockwise)
    n, h, (cen, rad) = _unique_planes(nrm, np.sum(nrm * q, axis=1), [q + 0.5 * d, 0.5 * ln])
    return n, h, cen, rad


def _hull_2d_pairs(p: np.ndarray, tol: float):
    """:func:`_hull_2d` by brute force over pairs (collinear points, a reference)."""
    n = len(p)
    i, j = np.triu_indices(n, 1)
    d = p[j] - p[i]
    nrm = np.stack([d[:, 1], -d[:, 0]], axis=1)
    ln = np.linalg.norm(nrm, axis=1)
    ok = ln > 1e-12
    i, j, nrm, ln = i[ok], j[ok], nrm[ok] / ln[ok, None], ln[ok]
    return _facets(p, nrm, np.sum(nrm * p[i], axis=1), 0.5 * (p[i] + p[j]), 0.5 * ln, tol)


def _hull_3d(p: np.ndarray, tol: float):
    """Facets of the 3-D hull of ``p (n, 3)`` (Qhull's triangles; coplanar ones give one
    facet): ``(normals (F, 3), offsets, centres, radii)``, a facet's centre and radius
    those of its triangle's vertices."""
    hull = _qhull(p)
    if hull is None:
        return _hull_3d_triples(p, tol)
    tri = hull.simplices
    nrm, off = hull.equations[:, :3], -hull.equations[:, 3]
    cen = (p[tri[:, 0]] + p[tri[:, 1]] + p[tri[:, 2]]) / 3.0
    rad = np.max(np.stack([np.linalg.norm(p[tri[:, k]] - cen, axis=1) for k in range(3)]), 0)
    return _facets(p, nrm, off, cen, rad, tol)


def _hull_3d_triples(p: np.ndarray, tol: float):
    """:func:`_hull_3d` by brute force over triples (degenerate points, a reference)."""
    tri = np.array(list(itertools.combinations(range(len(p)), 3)), dtype=np.int64).reshape(-1, 3)
    a, b, c = p[tri[:, 0]], p[tri[:, 1]], p[tri[:, 2]]
    nrm = np.cross(b - a, c - a)
    ln = np.linalg.norm(nrm, axis=1)
    ok = ln > 1e-12
    tri, nrm, a = tri[ok], nrm[ok] / ln[ok, None], a[ok]
    cen = (p[tri[:, 0]] + p[tri[:, 1]] + p[tri[:, 2]]) / 3.0
    rad = np.max(np.stack([np.linalg.norm(p[tri[:, k]] - cen, axis=1) for k in range(3)]), 0)
    return _facets(p, nrm, np.sum(nrm * a, axis=1), cen, rad, tol)


def _facets(p, nrm, h, cen, rad, tol):
    s = p @ nrm.T - h  # (n, candidates)
    pos = np.all(s <= tol, axis=0)
    neg = np.all(s >= -tol, axis=0)
    n = np.concatenate([nrm[pos], -nrm[neg]])
    off = np.concatenate([h[pos], -h[neg]])
    n, off, (cen, rad) = _unique_planes(
        n, off, [np.concatenate([cen[pos], cen[neg]]), np.concatenate([rad[pos], rad[neg]])]
    )
    return n, off, cen, rad


def fit_boundary(
    weights,
    data,
    *,
    patch: int = 64,
    margin_deg: float | None = 0.3,
    core_share: float | None = None,
    margin_quantile: float | None = None,
) -> Boundary:
    """Fit the learned boundary of a map with node ``weights (K, 4)`` to its training
    orientations ``data (N, 4)`` (unit quaternions).

    Args:
        patch: training samples in each node's patch (its nearest ones; every sample the
            node wins is added).
        margin_deg: how far (rotation degrees) every facet is moved outward; None
            calibrates it on the data by cross-validation (:func:`calibrate_margin`),
            and raises :class:`SparseCoverError` where that comes out wider than
            :data:`MAX_MARGIN_DEG`.
        core_share: the share of the margin the boundary's core keeps
            (:attr:`Boundary.core`; default :data:`CORE_SHARE`); no core where the
            margin is 0 or the share 1.
        margin_quantile: with ``margin_deg=None``, the share of new samples of the data's
            range that the calibrated margin accepts (default :data:`MARGIN_QUANTILE`;
            :func:`calibrate_margin`).
    """
    share, quantile = fit_options(core_share=core_share, margin_quantile=margin_quantile)
    if margin_quantile is not None and margin_deg is not None:
        raise BoundaryError("margin_quantile calibrates the margin: give it with margin_deg=None")
    if margin_deg is not None:
        margin_deg = checked_margin(margin_deg)
    w, x = _checked(weights, data, patch)
    if len(x) < patch:
        raise BoundaryError(f"{len(x)} training orientations are fewer than patch={patch}")
    if margin_deg is None:
        margin_deg = _calibrated_margin(w, x, int(patch), quantile)
        if margin_deg > MAX_MARGIN_DEG:
            raise SparseCoverError(margin_deg)
    margin_deg = float(margin_deg)
    if margin_deg == 0.0 or share == 1.0:
        table, core = _fit_table(w, x, int(patch), margin_deg), None
    else:
        table, core = _fit_tables(w, x, int(patch), (margin_deg, share * margin_deg))
    return Boundary(table, margin_deg=margin_deg, patch=int(patch), core=core)


def _real(value, name: str) -> float:
    """``value`` as a finite float: a real number (NumPy's too), not a bool or a string."""
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real):
        raise BoundaryError(f"{name} must be a number; got {value!r}")
    try:
        v = float(value)
    except OverflowError:  # an int past the floats
        v = math.inf
    if not math.isfinite(v):
        raise BoundaryError(f"{name} must be finite; got {value!r}")
    return v + 0.0  # -0.0 -> 0.0 (as a map records it)


def checked_margin(value) -> float:
    """A margin (rotation degrees): a real number in ``[0, MAX_MARGIN_DEG]``."""
    margin = _real(value, "margin_deg")
    if not 0.0 <= margin <= MAX_MARGIN_DEG:
        raise BoundaryError(
            f"margin_deg must be a number in [0, {MAX_MARGIN_DEG:g}] (a wider margin is "
            f"no boundary of the data); got {value!r}"
        )
    return margin


def _checked(weights, data, patch):
    """``(w, x)``: finite ``(K, 4)`` weights and canonical unit data, with ``patch`` an
    integer >= 4; one ValueError naming the first that is not."""
    w = real_array(weights, "weights", BoundaryError, what="a finite (K, 4) array of numbers")
    if w.ndim != 2 or w.shape[1] != 4 or len(w) == 0:
        raise BoundaryError(f"weights must be a finite (K, 4) array; got shape {w.shape}")
    if not np.all(np.isfinite(w)):
        bad = int(np.flatnonzero(~np.isfinite(w).all(axis=1))[0])
        raise BoundaryError(f"weights must be finite; row {bad} holds NaN or infinity")
    with np.errstate(over="ignore", under="ignore"):
        length = np.linalg.norm(w, axis=1)
    if not np.all(np.isfinite(length) & (length > 0.0)):  # each is a direction
        bad = int(np.flatnonzero(~(np.isfinite(length) & (length > 0.0)))[0])
        raise BoundaryError(
            f"weights row {bad} cannot be normalised (its length is zero or overflows)"
        )
    x = quat.canonical(quat.as_unit(data, name="data")).reshape(-1, 4)
    _check_patch(patch)
    return w, x


#: The largest patch a boundary records (samples): a larger one is no patch.
MAX_PATCH = 100_000


def _check_patch(patch) -> None:
    """A patch size: an integer (not a bool) from 4 to :data:`MAX_PATCH` samples."""
    if (
        isinstance(patch, bool)
        or not isinstance(patch, int | np.integer)
        or not 4 <= patch <= MAX_PATCH
    ):
        raise BoundaryError(f"patch must be an integer in [4, {MAX_PATCH}]; got {patch!r}")


#: The widest margin a boundary may be given (rotation degrees): a wider one is no
#: boundary of the data (maps keep to it when saved and loaded).
MAX_MARGIN_DEG = 30.0

#: Folds of the margin's cross-validation, and the quantile of the held-out excess taken
#: (the share of new samples the margin accepts; ``margin_quantile`` chooses another, from
#: :data:`MIN_MARGIN_QUANTILE` to 1).
FOLDS = 5
MARGIN_QUANTILE = 0.98
#: The least ``margin_quantile``: a boundary that rejects more than half of the range's
#: new samples is no boundary of the range.
MIN_MARGIN_QUANTILE = 0.5
#: The share of the margin that a boundary's core keeps (:attr:`Boundary.core`). Where the
#: range is irregular, the hull of the patches lies about a sample spacing over the patch
#: size inside the true boundary and the margin puts the accepted region up to itself
#: outside it. Corrected onto the whole margin, poses stay up to the margin outside the
#: true range; onto no margin, the corrections run longer than the exact distance; a
#: quarter sits between (``jointlimit ranges --core-share S`` reports both figures for
#: any share; ``fit_boundary(core_share=...)`` chooses another).
CORE_SHARE = 0.25


def calibrate_margin(weights, data, *, patch: int = 64, quantile: float | None = None) -> float:
    """The margin (rotation degrees) that accepts the share ``quantile`` (default
    :data:`MARGIN_QUANTILE`) of new samples
    of the data's range, by :data:`FOLDS`-fold cross-validation: the data in that many
    contiguous blocks (a recording's neighbouring frames stay together), each block
    measured against a boundary fitted with no margin to the others, with patches of
    ``patch * (FOLDS - 1) / FOLDS`` samples (as wide as the full fit's patches); the
    margin is the quantile of how far outside the held-out samples fall."""
    q = _quantile(quantile)
    w, x = _checked(weights, data, patch)
    return _calibrated_margin(w, x, int(patch), q)


def fit_options(*, core_share=None, margin_quantile=None) -> tuple[float, float]:
    """``(core_share, margin_quantile)`` of :func:`fit_boundary`, None taken as the
    defaults (:data:`CORE_SHARE`, :data:`MARGIN_QUANTILE`), each checked: a share in
    ``[0, 1]``, a quantile in ``[MIN_MARGIN_QUANTILE, 1]``. Callers that fit a boundary
    after a long training check them first with this."""
    share = CORE_SHARE if core_share is None else _real(core_share, "core_share")
    if not 0.0 <= share <= 1.0:
        raise BoundaryError(f"core_share must be a number in [0, 1]; got {core_share!r}")
    return share, _quantile(margin_quantile)


def _quantile(value) -> float:
    """A margin quantile (None: :data:`MARGIN_QUANTILE`), checked to lie in
    ``[MIN_MARGIN_QUANTILE, 1]``."""
    if value is None:
        return MARGIN_QUANTILE
    q = _real(value, "margin_quantile")
    if not MIN_MARGIN_QUANTILE <= q <= 1.0:
        raise BoundaryError(
            f"margin_quantile must be a number in [{MIN_MARGIN_QUANTILE:g}, 1] (the share of "
            f"new samples the margin accepts); got {value!r}"
        )
    return q


def _calibrated_margin(w: np.ndarray, x: np.ndarray, patch: int, quantile: float) -> float:
    fold = (np.arange(len(x)) * FOLDS) // max(len(x), 1)
    small = max(4, round(patch * (FOLDS - 1) / FOLDS))
    if np.bincount(fold, minlength=FOLDS).max() > len(x) - small:
        raise BoundaryError(f"{len(x)} orientations are too few to calibrate the margin")
    excess = np.empty(len(x))
    for f in range(FOLDS):
        out = fold == f
        probe = _fit_table(w, x[~out], small, 0.0)
        excess[out] = _excess(probe, x[out])
    return max(2.0 * math.degrees(float(np.quantile(excess, quantile))), 0.0)


def _excess(table: np.ndarray, x: np.ndarray) -> np.ndarray:
    """How far (quaternion radians, about) each ``x`` lies outside the nearest piece of a
    boundary fitted with no margin: the smallest margin that would accept it."""
    best = np.full(len(x), np.inf)
    for row in table:
        nf = int(row[T_NF])
        dot = x @ row[:4]
        sg = np.where(dot < 0.0, -1.0, 1.0)  # side(): x in the centre's hemisphere
        ball = np.arccos(np.clip(np.abs(dot), -1.0, 1.0)) - math.acos(min(row[T_REACH], 1.0))
        e = np.maximum(ball, 0.0)
        if nf:
            planes = row[T_PLANES : T_PLANES + 4 * nf].reshape(nf, 4)
            v = sg[:, None] * (x @ planes.T)
            e = np.maximum(e, np.arcsin(np.clip(v.max(axis=1), -1.0, 1.0)))
        best = np.minimum(best, e)
    return np.maximum(best, 0.0)


#: Least half-thickness (chart units) of a flat patch's sheet: pure swings recomputed
#: from a simulation's state are off the sheet by rounding.
_SHEET = 1e-9
#: Least margin (rotation degrees) of the two facets across a flat patch's sheet, whatever
#: the rim's margin: a twist-zero map accepts twist within it (its valid set, a sheet, has
#: no volume: with no margin across it, every pose of a simulation would count as outside).
SHEET_MARGIN_DEG = 0.3


def _edge_facets(gl, n, h, cen, rad, scale):
    """Which facets have no sample ``gl`` just beyond their middle (the data's edge)."""
    beyond = gl @ n.T - h  # (L, F)
    along = gl @ n.T - np.sum(cen * n, axis=1)
    rel = np.sum(gl * gl, axis=1)[:, None] - 2.0 * (gl @ cen.T) + np.sum(cen * cen, axis=1)
    near = rel - along * along <= (0.5 * rad) ** 2
    return ~np.any((beyond > 1e-9 * scale) & near, axis=0)


def _fit_table(w: np.ndarray, x: np.ndarray, patch: int, margin_deg: float) -> np.ndarray:
    """The table of :class:`Boundary` for canonical unit ``x``."""
    return _fit_tables(w, x, patch, (margin_deg,))[0]


def _fit_tables(w: np.ndarray, x: np.ndarray, patch: int, margins) -> list[np.ndarray]:
    """:func:`_fit_table` for each of ``margins`` (rotation degrees), the pieces' hulls
    found once: the margin moves the facets and widens the balls, nothing else."""
    c = w / np.linalg.norm(w, axis=1, keepdims=True)
    tables = [np.zeros((len(c), ROW)) for _ in margins]
    win = np.argmax(np.abs(x @ c.T), axis=1)
    sheet_margin = math.tan(math.radians(SHEET_MARGIN_DEG) / 2.0)
    for j in range(len(c)):
        # the data in the node's hemisphere: x and -x are one rotation, and near 180°
        # the canonical sign puts neighbouring samples on opposite sides
        signed = x * np.where(x @ c[j] < 0.0, -1.0, 1.0)[:, None]
        dots = signed @ c[j]
        idx = np.union1d(np.argpartition(-dots, patch - 1)[:patch], np.nonzero(win == j)[0])
        s = signed[idx]
        basis = _tangent_basis(c[j])
        g = (s @ basis) / (s @ c[j])[:, None]
        mid = g.mean(axis=0)
        _, sv, vt = np.linalg.svd(g - mid, full_matrices=False)
        scale = max(float(sv[0]), 1e-12)
        if sv[2] < _FLAT * sv[0]:
            p2 = (g - mid) @ vt[:2].T
            # at most FLAT_EDGES edges (two facets bound the sheet): a reduced polygon
            n2, h, _, _ = _hull_2d(p2, 1e-10 * scale, most=FLAT_EDGES)
            n = n2 @ vt[:2]
            t3 = (g - mid) @ vt[2]
            n = np.concatenate([n, vt[2:3], -vt[2:3]])
            sheet = np.zeros(len(n))
            sheet[-2:] = 1.0  # the two facets across the sheet
            h = np.concatenate([h, [max(t3.max(), _SHEET), max(-t3.min(), _SHEET)]])
        else:
            n, h, cen, rad = _hull_3d(g - mid, 1e-10 * scale)
            # keep the facets with no sample just beyond their middle: the data's edge
            cosr = float(np.min(s @ c[j]))
            look = dots >= math.cos(min(3.0 * math.acos(min(cosr, 1.0)), 1.2))
            gl = (signed[look] @ basis) / (signed[look] @ c[j])[:, None] - mid
            keep = _edge_facets(gl, n, h, cen, rad, scale)
            n, h = n[keep], h[keep]
            sheet = np.zeros(len(n))
        h = h + n @ mid
        if len(n) > FMAX:  # keep the facets nearest the node (a solid patch's)
            order = np.argsort(h, kind="stable")[:FMAX]
            n, h, sheet = n[order], h[order], sheet[order]
        far = math.acos(min(float(np.min(s @ c[j])), 1.0))
        for table, margin_deg in zip(tables, margins, strict=True):
            m = math.tan(math.radians(margin_deg) / 2.0)  # chart units: tan of the angle
            across = sheet * max(sheet_margin - m, 0.0)
            a = n @ basis.T - (h + across + m)[:, None] * c[j]
            a /= np.linalg.norm(a, axis=1, keepdims=True)
            # narrower than a hemisphere: one sign per piece
            angle = min(max(far + math.radians(margin_deg) / 2.0, _BALL_MIN), _BALL_MAX)
            table[j, T_CENTRE : T_CENTRE + 4] = c[j]
            table[j, T_REACH] = math.cos(angle)
            table[j, T_CHORD] = 2.0 * math.sin(0.5 * angle)
            table[j, T_NF] = len(a)
            table[j, T_PLANES : T_PLANES + 4 * len(a)] = a.reshape(-1)
    return tables


# ------------------------------------------------------------------ per-query formulas
# Plain floats and array indexing only: numba compiles these as they are. The module
# docstring's "The correction" gives the algorithm.

#: Slack of the acceptance test (facet values and the ball's dot product, float64): a
#: correction that ends on a piece's surface and is then carried through a joint frame
#: (its neutral orientation and back, about 1e-16 of rounding) is still held, so that
#: the same limiter judges the simulated joint as it left it. 1e-12 is some 1e-11 rad.
HOLD_SLACK = 1e-12
#: Shares of its stretch that the arc's entry point is moved into its piece, in turn,
#: until the piece holds the rounded point (the first try is the exact entry).
NUDGES = (0.0, 1e-12, 1e-9, 1e-6, 0.5)
#: How far inside its piece (facet value and ball dot) the nudges first seek the arc's
#: entry point: well above the rounding of a twist rejoined and split off (~1e-16).
INSIDE = 1e-14
# Slack of the ball's pruning bound, far above rounding and the stored tables' tolerance
# (centres unit to 1e-9: maps.py): a piece is left out only when its ball cannot come
# within this of the nearest point found so far.
_SLACK_DOT = 1e-8
#: A facet move steps this share of ``a . x`` (and :data:`STEP_FLOOR`) past the facet's
#: great sphere (:func:`_project_from`), so that the point lands inside its piece: the
#: point found lies ``sin = a . x (1 + STEP_SHARE) + STEP_FLOOR`` from ``x`` (to ~1e-14 of
#: it), not on the great sphere.
STEP_SHARE = 1e-9
STEP_FLOOR = 1e-15
#: A piece with a facet whose move would land no nearer ``x`` than the nearest point found
#: so far, less this share of its sine, is skipped (:func:`_cut`). The cut allows for the
#: step past the great sphere above: a neighbouring piece that shares the facet (the same
#: outermost samples: its move lands within rounding, ~1e-16, of the one found) is
#: skipped, which most of a simulation's small corrections rely on for their cost, while a
#: piece whose nearly coplanar facet puts it nearer by more than this share is searched.
#: So an engine that evaluates every candidate takes the same nearest point, except at
#: ties of two pieces this close in distance (a cut at the great sphere's own distance
#: with a share of 3e-9 skipped pieces up to 2e-9 nearer: the JAX limiter, which
#: searches them all, then took a point up to 5e-6 away in 4.5% of small corrections on
#: the default map).
PRUNE_TOL = 1e-12
#: The arc's entry replaces the nearest projection only where its squared chord to
#: ``x`` is shorter by more than this share. The entry lies on a facet's great sphere,
#: a projection :data:`STEP_SHARE` past it, so an entry near a projection's point
#: would otherwise win by that step alone: the rule that leaves the arc out where
#: every projection is exact (:func:`correct_outside`) holds only to that share, and
#: the JAX limiter, which weighs the arc always, took such entries (points 3e-7 to
#: 5e-6 from the projection, 1e-9 degrees nearer, in 4.5% of small corrections on the
#: default map). Beyond the share (twice the step's on a squared chord, and the
#: skipped pieces' :data:`PRUNE_TOL`) the two engines weigh the same points alike.
ARC_SHARE = 1e-8
#: The candidates' least radius (chord; 1 rotation degree): most corrections are
#: shorter, so the pieces that can hold a nearer point are among them.
NEAR_CHORD = 2.0 * math.sin(math.radians(1.0) / 4.0)


def side(tab, j, x0, x1, x2, x3):
    """``(s, |c . x|)``: the sign ``s`` (1.0 or -1.0) that puts the unit ``x`` in the
    hemisphere of piece ``j``'s centre ``c``, and ``c . (s x)``. ``x`` and ``-x`` are one
    rotation, and a piece (its ball narrower than a hemisphere) is tested with the one
    nearest its centre: the canonical sign (``w >= 0``) of a rotation near 180° can lie on
    either side of a node there."""
    d = (tab[j, 0] * x0 + tab[j, 2] * x2) + (tab[j, 1] * x1 + tab[j, 3] * x3)
    if d < 0.0:
        return -1.0, -d
    return 1.0, d


def piece_holds(tab, j, x0, x1, x2, x3):
    """Piece ``j`` holds the unit ``x`` (either sign): inside its ball and every facet,
    ``x`` taken in the hemisphere of the piece's centre (:func:`side`), each within
    :data:`HOLD_SLACK`."""
    s, d = side(tab, j, x0, x1, x2, x3)
    if d < tab[j, T_REACH] - HOLD_SLACK:
        return False
    for f in range(int(tab[j, T_NF])):
        o = T_PLANES + 4 * f
        v = (tab[j, o] * x0 + tab[j, o + 2] * x2) + (tab[j, o + 1] * x1 + tab[j, o + 3] * x3)
        if s * v > HOLD_SLACK:
            return False
    return True


def holding_piece(tab, cand, m, x0, x1, x2, x3):
    """The first of the pieces ``cand[:m]`` that holds ``x``, or -1."""
    for i in range(m):
        if piece_holds(tab, cand[i], x0, x1, x2, x3):
            return cand[i]
    return -1


def near_pieces(tab, x0, x1, x2, x3, radius, nearest, out):
    """Write into ``out`` the pieces whose ball comes within chord ``radius`` of ``x``
    (of ``x`` or ``-x``, whichever is nearer the piece's centre: every piece that can
    hold a point that near); with ``nearest``, the radius grows to
    the nearest node's chord if that is farther (so that its piece, which
    :func:`correct_to_boundary` falls back on, is among them); return how many."""
    if nearest:
        top = -2.0
        for j in range(tab.shape[0]):
            d = (tab[j, 0] * x0 + tab[j, 2] * x2) + (tab[j, 1] * x1 + tab[j, 3] * x3)
            top = max(top, abs(d))
        radius = max(radius, _node_chord(top))
    m = 0
    for j in range(tab.shape[0]):
        d = abs((tab[j, 0] * x0 + tab[j, 2] * x2) + (tab[j, 1] * x1 + tab[j, 3] * x3))
        s = tab[j, T_CHORD] + radius + 1e-9  # chord |c - s x| <= s, squared (no root)
        if 2.0 - 2.0 * d <= s * s:
            out[m] = j
            m += 1
    return m


def can_beat(tab, j, x0, x1, x2, x3, floor, sine):
    """Piece ``j``'s ball reaches nearer the unit ``x`` than ``|x . p| = floor`` (exact,
    with slack; ``floor <= -1``: always; ``sine``: the sine of that angle,
    :func:`_sine` or :func:`_chord_floor`): the ball's nearest point to ``x`` (either
    sign) lies the ball's angle closer than its centre."""
    if floor <= -1.0:
        return True
    r = tab[j, T_REACH]
    if r <= -floor:  # the ball's angle and the floor's reach past the far pole
        return True
    cx = abs((tab[j, 0] * x0 + tab[j, 2] * x2) + (tab[j, 1] * x1 + tab[j, 3] * x3))
    if cx >= r:  # x (in the centre's hemisphere) inside the ball
        return True
    # cos(ball angle + floor angle)
    bound = r * floor - _sine(r) * sine
    return cx > bound - _SLACK_DOT


def _sine(floor):
    """The sine of the angle whose cosine is ``floor`` (imprecise where ``floor`` is
    near 1: :func:`_chord_floor` keeps it there for the distance to the nearest point
    found)."""
    return math.sqrt(max(1.0 - floor * floor, 0.0))


def _chord_floor(q):
    """``(cos, sin)`` of the angle between unit vectors ``|p - x|^2 = q`` apart: ``1 -
    q / 2`` and ``c sqrt(1 - c^2 / 4)`` (``c`` the chord), the sine precise however near
    ``p`` lies to ``x``, where ``1 - (p . x)^2`` rounds to 0."""
    return 1.0 - 0.5 * q, math.sqrt(q * max(1.0 - 0.25 * q, 0.0))


def _sq(p0, p1, p2, p3, x0, x1, x2, x3):
    """``|p - x|^2``, component by component: the rank of ``p . x`` for unit vectors
    (``2 - 2 p . x``), resolved near ``x``."""
    e0, e1, e2, e3 = p0 - x0, p1 - x1, p2 - x2, p3 - x3
    return e0 * e0 + e1 * e1 + e2 * e2 + e3 * e3


def chord_span(tab, j, x0, x1, x2, x3, d0, d1, d2, d3, lo, hi):
    """The first stretch ``(start, end)`` of ``[lo, hi]`` over which piece ``j`` holds the
    chord point ``p(t) = x + t d`` (normalised; ``x`` unit, ``d = y - x``);
    ``start > end`` when there is none.

    A facet holds ``p(t)`` where ``a.x + t a.d <= 0``: a half-line in ``t``. The ball
    holds it where ``h(t) = c.p(t) - reach |p(t)| >= 0``; ``h`` changes sign only at the
    roots of the quadratic ``(c.p)^2 - reach^2 |p|^2``, so those cut ``[lo, hi]`` into at
    most three stretches, each held or not throughout (tested at its middle).

    Each point is judged in the hemisphere of the piece's centre (:func:`side`, as
    :func:`piece_holds` judges it): ``c . p(t)`` is linear in ``t`` before the
    normalisation, so the chord crosses the centre's equator at most once, and the
    stretch is the earlier of the one held as it is and the one held negated (a piece's
    ball is narrower than a hemisphere, so each lies on its own side)."""
    cx = (tab[j, 0] * x0 + tab[j, 2] * x2) + (tab[j, 1] * x1 + tab[j, 3] * x3)
    cd = (tab[j, 0] * d0 + tab[j, 2] * d2) + (tab[j, 1] * d1 + tab[j, 3] * d3)
    a, b = cx + lo * cd, cx + hi * cd
    start, end = 1.0, 0.0
    if a >= 0.0 or b >= 0.0:
        start, end = _signed_span(tab, j, 1.0, x0, x1, x2, x3, d0, d1, d2, d3, lo, hi)
    if a < 0.0 or b < 0.0:
        s2, e2 = _signed_span(tab, j, -1.0, x0, x1, x2, x3, d0, d1, d2, d3, lo, hi)
        if s2 <= e2 and (start > end or s2 < start):
            start, end = s2, e2
    return start, end


def _signed_span(tab, j, s, x0, x1, x2, x3, d0, d1, d2, d3, lo, hi):
    """:func:`chord_span` of the chord taken with the sign ``s`` (1.0 or -1.0)."""
    x0, x1, x2, x3, d0, d1, d2, d3 = s * x0, s * x1, s * x2, s * x3, s * d0, s * d1, s * d2, s * d3
    ok, lo, hi, _, _ = _facet_span(tab, j, x0, x1, x2, x3, d0, d1, d2, d3, 2.0, lo, hi)
    if lo > hi:
        return lo, hi
    return _ball_span(tab, j, x0, x1, x2, x3, d0, d1, d2, d3, lo, hi)


def _facet_span(tab, j, x0, x1, x2, x3, d0, d1, d2, d3, cut, lo, hi):
    """:func:`chord_span`'s facets (``x`` already in the hemisphere of the piece's
    centre, as for :func:`_ball_span` and :func:`_project_from`): ``(ok, lo, hi, worst,
    fw)``, the stretch of
    ``[lo, hi]`` they hold, and the largest positive ``a . x`` and its facet (0 and -1
    where ``x`` violates none: the first round of :func:`project_piece`, which
    :func:`_project_from` continues); ok False (at once) where a facet's ``a . x``
    exceeds ``cut``. A facet with ``|a . x| >= hi |d|`` cannot move the stretch
    (``|a . d| <= |d|``, ``a`` unit to rounding), so its ``a . d`` is not computed."""
    reach = hi * math.sqrt(d0 * d0 + d1 * d1 + d2 * d2 + d3 * d3) * (1.0 + 1e-6)
    worst, fw = 0.0, -1
    for f in range(int(tab[j, T_NF])):
        o = T_PLANES + 4 * f
        u = (tab[j, o] * x0 + tab[j, o + 2] * x2) + (tab[j, o + 1] * x1 + tab[j, o + 3] * x3)
        if u > cut:
            return False, 1.0, 0.0, worst, fw
        if u > worst:
            worst, fw = u, f
        if lo > hi or -u >= reach:
            continue
        if u > reach:
            lo, hi = 1.0, 0.0
            continue
        w = (tab[j, o] * d0 + tab[j, o + 2] * d2) + (tab[j, o + 1] * d1 + tab[j, o + 3] * d3)
        # u + t w <= 0; a bound is divided out only where it moves lo or hi
        if w > 0.0:  # held up to t = -u / w
            if u > -lo * w:
                lo, hi = 1.0, 0.0
            elif -u < hi * w:
                hi = max(min(hi, -u / w), lo)
        elif w < 0.0:  # held from t = u / -w
            if u > -hi * w:
                lo, hi = 1.0, 0.0
            elif u > -lo * w:
                lo = min(max(lo, u / -w), hi)
        elif u > 0.0:
            lo, hi = 1.0, 0.0
    return True, lo, hi, worst, fw


def _ball_span(tab, j, x0, x1, x2, x3, d0, d1, d2, d3, lo, hi):
    """:func:`chord_span`'s ball on the stretch ``[lo, hi]``."""
    r = tab[j, T_REACH]
    cx = (tab[j, 0] * x0 + tab[j, 2] * x2) + (tab[j, 1] * x1 + tab[j, 3] * x3)
    cd = (tab[j, 0] * d0 + tab[j, 2] * d2) + (tab[j, 1] * d1 + tab[j, 3] * d3)
    xx = (x0 * x0 + x2 * x2) + (x1 * x1 + x3 * x3)
    xd = (x0 * d0 + x2 * d2) + (x1 * d1 + x3 * d3)
    e = (d0 * d0 + d2 * d2) + (d1 * d1 + d3 * d3)
    # (cx + t cd)^2 - r^2 (xx + 2 t xd + t^2 e) = qa t^2 + 2 qb t + qc
    qa = cd * cd - r * r * e
    qb = cx * cd - r * r * xd
    qc = cx * cx - r * r * xx
    t1, t2 = hi, hi
    disc = qb * qb - qa * qc
    if disc >= 0.0:
        q = -(qb + math.copysign(math.sqrt(disc), qb))
        if qa != 0.0:
            t1 = q / qa
        if q != 0.0:
            t2 = qc / q
        if not lo < t1 < hi:
            t1 = hi
        if not lo < t2 < hi:
            t2 = hi
        if t2 < t1:
            t1, t2 = t2, t1
    a, start, end = lo, 1.0, 0.0
    for k in range(3):  # the first held stretch, joined with held ones right after it
        b = t1 if k == 0 else (t2 if k == 1 else hi)
        if a <= b:
            mid = 0.5 * (a + b)
            n2 = xx + mid * (2.0 * xd + mid * e)
            if cx + mid * cd >= r * math.sqrt(max(n2, 0.0)):
                if start > end:
                    start = a
                end = b
            elif start <= end:
                break
        a = max(a, b)
    return start, end


def arc_entry(tab, cand, m, x0, x1, x2, x3, y0, y1, y2, y3, floor):
    """The first point of the arc ``x -> y`` (the normalised chord) that one of the pieces
    ``cand[:m]`` holds, among the points nearer ``x`` than ``x . p = floor``:
    ``(piece, p0, p1, p2, p3)``, piece -1 if none.

    The first accepted ``t`` is the least start of the pieces' :func:`chord_span`; the
    rounded point is then checked against its piece (:func:`_arc_point`)."""
    d0, d1, d2, d3 = y0 - x0, y1 - x1, y2 - x2, y3 - x3
    sine = _sine(floor)
    first = _arc_limit(x0, x1, x2, x3, d0, d1, d2, d3, floor, sine)
    last, pick = first, -1
    for i in range(m):
        j = cand[i]
        if not can_beat(tab, j, x0, x1, x2, x3, floor, sine):
            continue
        s, t = chord_span(tab, j, x0, x1, x2, x3, d0, d1, d2, d3, 0.0, first)
        if s <= t and (pick < 0 or s < first or (s == first and j < pick)):
            first, last, pick = s, t, j
    return _arc_point(tab, pick, first, last, x0, x1, x2, x3, y0, y1, y2, y3)


def _arc_limit(x0, x1, x2, x3, d0, d1, d2, d3, floor, sine):
    """The chord parameter (at most 1) where the arc ``x -> x + d`` gets as far from
    ``x`` as ``x . p = floor`` (with slack; ``sine``: that angle's): ``p(t) = (1 + t
    x.d) x + t d'``, ``d'`` the part of ``d`` across ``x``, so ``tan(angle) = t |d'| / (1
    + t x.d)``."""
    if floor <= 0.0:
        return 1.0
    xd = (x0 * d0 + x2 * d2) + (x1 * d1 + x3 * d3)
    e = (d0 * d0 + d2 * d2) + (d1 * d1 + d3 * d3)
    across = math.sqrt(max(e - xd * xd, 0.0))
    tan = sine / floor
    den = across - tan * xd
    if den > 0.0 and tan < den:
        return min((tan / den) * (1.0 + 1e-6) + 1e-12, 1.0)
    return 1.0


def _arc_point(tab, pick, first, last, x0, x1, x2, x3, y0, y1, y2, y3):
    """The chord point at ``t = first`` normalised, where piece ``pick`` holds it, else
    moved into the piece's stretch ``[first, last]`` by the shares :data:`NUDGES`:
    ``(piece, p0, p1, p2, p3)``, piece -1 if none holds (or ``pick`` is -1)."""
    if pick < 0:
        return -1, x0, x1, x2, x3
    # the piece's whole stretch (the search may have cut its end short), so that the
    # nudges do not depend on the order the pieces were searched in
    d0, d1, d2, d3 = y0 - x0, y1 - x1, y2 - x2, y3 - x3
    first, last = chord_span(tab, pick, x0, x1, x2, x3, d0, d1, d2, d3, 0.0, 1.0)
    # first the nudge that holds the point by INSIDE (so that rounding, e.g. a twist
    # rejoined and split off again, keeps it held), else the first that holds it at all
    for margin in (INSIDE, 0.0):
        for share in NUDGES:
            t = first + share * (last - first)
            p0, p1 = (1.0 - t) * x0 + t * y0, (1.0 - t) * x1 + t * y1
            p2, p3 = (1.0 - t) * x2 + t * y2, (1.0 - t) * x3 + t * y3
            n = math.sqrt(p0 * p0 + p1 * p1 + p2 * p2 + p3 * p3)
            p0, p1, p2, p3 = p0 / n, p1 / n, p2 / n, p3 / n
            if margin == 0.0:
                if piece_holds(tab, pick, p0, p1, p2, p3):
                    return pick, p0, p1, p2, p3
                continue
            sg, c = side(tab, pick, p0, p1, p2, p3)
            held = c >= tab[pick, T_REACH] + margin
            for f in range(int(tab[pick, T_NF])):
                o = T_PLANES + 4 * f
                v = (tab[pick, o] * p0 + tab[pick, o + 2] * p2) + (
                    tab[pick, o + 1] * p1 + tab[pick, o + 3] * p3
                )
                held = held and sg * v <= -margin
            if held:
                return pick, p0, p1, p2, p3
    return -1, x0, x1, x2, x3


def project_piece(tab, j, x0, x1, x2, x3, floor):
    """Move ``x`` onto piece ``j``: the most violated facet's great sphere, or the ball's
    rim, in turn, up to :data:`PROJECT_ROUNDS` rounds: ``(held, p0, p1, p2, p3)``. Gives
    up (held False) as soon as a facet shows that its move lands no nearer ``x`` than
    ``x . p = floor``, less :data:`PRUNE_TOL` of that distance (:func:`_cut`). ``x`` is
    taken in the
    hemisphere of the piece's centre (:func:`side`) and the point comes back in ``x``'s."""
    s, _ = side(tab, j, x0, x1, x2, x3)
    x0, x1, x2, x3 = s * x0, s * x1, s * x2, s * x3
    cut = _cut(floor, _sine(floor))
    worst, fw = 0.0, -1
    for f in range(int(tab[j, T_NF])):
        o = T_PLANES + 4 * f
        v = (tab[j, o] * x0 + tab[j, o + 2] * x2) + (tab[j, o + 1] * x1 + tab[j, o + 3] * x3)
        if v > worst:
            if v > cut:
                return False, s * x0, s * x1, s * x2, s * x3
            worst, fw = v, f
    held, p0, p1, p2, p3, _ = _project_from(tab, j, x0, x1, x2, x3, worst, fw)
    return held, s * p0, s * p1, s * p2, s * p3


def _project_from(tab, j, x0, x1, x2, x3, worst, fw):
    """:func:`project_piece` after its first round's scan of the facets at ``x``
    (``worst``, ``fw``: the largest positive facet value and its facet, 0 and -1 where
    none is violated): ``(held, p0, p1, p2, p3, exact)``. A round that moves nothing has
    found every facet and the ball holding the point (:func:`piece_holds`' own tests, the
    same sums), so the loop's break answers held without testing again.

    ``exact``: the point is the piece's nearest to ``x``, because one move (onto one
    facet's great sphere, or onto the ball's rim) reached a point the piece holds. The
    piece lies inside that one half-space (or cap), whose nearest point to ``x`` that is,
    so no point of the piece is nearer. After two moves or more the alternating
    projections give a held point, not always the nearest."""
    p0, p1, p2, p3 = x0, x1, x2, x3
    c0, c1, c2, c3 = tab[j, 0], tab[j, 1], tab[j, 2], tab[j, 3]
    reach = tab[j, T_REACH]
    nf = int(tab[j, T_NF])
    moves = 0
    for rnd in range(PROJECT_ROUNDS):
        moved = False
        if rnd > 0:
            worst, fw = 0.0, -1
            for f in range(nf):
                o = T_PLANES + 4 * f
                v = (tab[j, o] * p0 + tab[j, o + 2] * p2) + (
                    tab[j, o + 1] * p1 + tab[j, o + 3] * p3
                )
                if v > worst:
                    worst, fw = v, f
        if fw >= 0:
            o = T_PLANES + 4 * fw
            step = worst * (1.0 + STEP_SHARE) + STEP_FLOOR
            p0, p1 = p0 - step * tab[j, o], p1 - step * tab[j, o + 1]
            p2, p3 = p2 - step * tab[j, o + 2], p3 - step * tab[j, o + 3]
            n = math.sqrt(p0 * p0 + p1 * p1 + p2 * p2 + p3 * p3)
            p0, p1, p2, p3 = p0 / n, p1 / n, p2 / n, p3 / n
            moved = True
            moves += 1
        d = (c0 * p0 + c2 * p2) + (c1 * p1 + c3 * p3)
        if d < reach:
            u0, u1, u2, u3 = p0 - d * c0, p1 - d * c1, p2 - d * c2, p3 - d * c3
            un = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2 + u3 * u3)
            if un < 1e-15:
                return False, x0, x1, x2, x3, False
            ca = reach + 1e-12 * (1.0 - reach)
            sa = _sine(ca)
            p0, p1 = ca * c0 + sa * u0 / un, ca * c1 + sa * u1 / un
            p2, p3 = ca * c2 + sa * u2 / un, ca * c3 + sa * u3 / un
            moved = True
            moves += 1
        if not moved:
            return True, p0, p1, p2, p3, moves <= 1
    return piece_holds(tab, j, p0, p1, p2, p3), p0, p1, p2, p3, False


def _cut(floor, sine):
    """The ``a . x`` above which a unit facet keeps all of its piece farther from ``x``
    than ``x . p = floor`` (``sine``: that angle's), less the share :data:`PRUNE_TOL`:
    the facet's move (onto its great sphere and :data:`STEP_SHARE` past it) lands at
    sine ``a . x (1 + STEP_SHARE) + STEP_FLOOR`` from ``x``; 2 for no floor."""
    if floor <= 0.0:
        return 2.0
    return (sine * (1.0 - PRUNE_TOL) - STEP_FLOOR) / (1.0 + STEP_SHARE)


def correct_outside(tab, cand, m, x0, x1, x2, x3, y0, y1, y2, y3, arc):
    """The accepted orientation nearest the canonical unit ``x`` (which no piece holds)
    among ``x`` projected onto each of the pieces ``cand[:m]`` (:func:`project_piece`)
    and the first accepted point of the arc ``x -> y`` (as :func:`arc_entry`; ``y`` the
    map's answer in ``x``'s hemisphere, its entry among these pieces). The answer is the
    nearest accepted point wherever ``cand[:m]`` holds every piece within its chord of
    ``x`` (:func:`correct_among` widens them until they do). A piece that cannot hold a
    point nearer than the nearest found so far (its ball too far, or one facet's move
    landing farther, less :data:`PRUNE_TOL` of its distance) is skipped; the piece with
    the nearest centre is
    searched first, then ``cand`` in order, and ties go to the lower index.

    The arc's entry is sought only where some projection was not ``exact``
    (:func:`_project_from`), and taken only where nearer than the nearest projection by
    the share :data:`ARC_SHARE`. Where each searched piece's projection is its nearest
    point (to the step :data:`STEP_SHARE` past its facet), the nearest of them is the
    nearest point of every searched piece to that share, and a skipped piece holds none
    nearer by more than that and :data:`PRUNE_TOL`; the arc's entry is held by one of
    these pieces, so it would not be taken. ``arc`` (bool)
    False leaves the arc out (``y`` unused): the projections, and so ``exact``, are the same
    (the arc's stretches bound no projection), so a caller that has no answer ``y`` yet
    learns whether it needs one (:func:`project_among`).

    Returns ``(p0, p1, p2, p3, piece, exact)``: the point and a piece holding it (-1 and
    ``x`` if none), ``x`` itself, bit for bit, where a piece holds it (exact then);
    ``exact``: every searched piece's projection was exact."""
    d0, d1, d2, d3 = y0 - x0, y1 - x1, y2 - x2, y3 - x3
    # the nearest found: its squared chord to x (ranks, precise near x), the cosine and
    # sine of its angle (bound the rest: _chord_floor)
    bq, best, sb, piece = 5.0, -2.0, 0.0, -1
    b0, b1, b2, b3 = x0, x1, x2, x3
    first, last, pick = 1.0, 1.0, -1
    top, lead = -2.0, 0
    for i in range(m):
        j = cand[i]
        d = abs((tab[j, 0] * x0 + tab[j, 2] * x2) + (tab[j, 1] * x1 + tab[j, 3] * x3))
        if d > top:
            top, lead = d, i
    cut, reach = 2.0, 1.0  # _cut(best) and _arc_limit(best), updated with best
    exact = True
    for i in range(-1 if m > 0 else 0, m):  # the nearest centre's piece first
        if i == lead:
            continue
        j = cand[lead if i < 0 else i]
        if not can_beat(tab, j, x0, x1, x2, x3, best, sb):
            continue
        limit = min(first, reach)
        # x and the arc in the hemisphere of the piece's centre (side), the point back
        sg, cz = side(tab, j, x0, x1, x2, x3)
        z0, z1, z2, z3 = sg * x0, sg * x1, sg * x2, sg * x3
        e0, e1, e2, e3 = sg * d0, sg * d1, sg * d2, sg * d3
        if not arc:  # the facet scan alone (the stretch is empty from the start)
            limit = -1.0
        ok, lo, hi, worst, fw = _facet_span(tab, j, z0, z1, z2, z3, e0, e1, e2, e3, cut, 0.0, limit)
        if arc:
            cd = (tab[j, 0] * e0 + tab[j, 2] * e2) + (tab[j, 1] * e1 + tab[j, 3] * e3)
            if cz + limit * cd < 0.0:
                # the arc crosses the centre's equator (a long arc): its stretch in both signs
                s, t = chord_span(tab, j, x0, x1, x2, x3, d0, d1, d2, d3, 0.0, limit)
                if s <= t and (pick < 0 or s < first or (s == first and j < pick)):
                    first, last, pick = s, t, j
            elif ok and lo <= hi:
                s, t = _ball_span(tab, j, z0, z1, z2, z3, e0, e1, e2, e3, lo, hi)
                if s <= t and (pick < 0 or s < first or (s == first and j < pick)):
                    first, last, pick = s, t, j
        if not ok:
            continue
        # project_piece(tab, j, x, best): its first round's scan is the one just made
        held, p0, p1, p2, p3, one = _project_from(tab, j, z0, z1, z2, z3, worst, fw)
        exact = exact and held and one
        p0, p1, p2, p3 = sg * p0, sg * p1, sg * p2, sg * p3
        if held and p0 == x0 and p1 == x1 and p2 == x2 and p3 == x3:
            return x0, x1, x2, x3, j, True  # the piece holds x itself (the kernel asks so)
        if held:
            q = _sq(p0, p1, p2, p3, x0, x1, x2, x3)
            # ties (neighbouring pieces share facets) go to the lower index: any order
            # of the candidates gives the same answer
            if q < bq or (q == bq and j < piece):
                bq, piece = q, j
                best, sb = _chord_floor(q)
                b0, b1, b2, b3 = p0, p1, p2, p3
                cut = _cut(best, sb)
                reach = _arc_limit(x0, x1, x2, x3, d0, d1, d2, d3, best, sb)
    if exact and piece >= 0:
        return b0, b1, b2, b3, piece, True
    j, p0, p1, p2, p3 = _arc_point(tab, pick, first, last, x0, x1, x2, x3, y0, y1, y2, y3)
    if j >= 0:
        if _sq(p0, p1, p2, p3, x0, x1, x2, x3) < bq * (1.0 - ARC_SHARE):
            piece = j
            b0, b1, b2, b3 = p0, p1, p2, p3
    return b0, b1, b2, b3, piece, exact


def correct_among(tab, out, m, x0, x1, x2, x3, y0, y1, y2, y3):
    """:func:`correct_to_boundary` given its first candidates: ``out[:m]``, the pieces
    within chord :data:`NEAR_CHORD` of ``x`` as :func:`near_pieces` lists them (the kernel
    finds them with its own scans)."""
    d0, d1, d2, d3 = y0 - x0, y1 - x1, y2 - x2, y3 - x3
    chord = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2 + d3 * d3)
    radius = NEAR_CHORD
    b0, b1, b2, b3, piece, _ = correct_outside(tab, out, m, x0, x1, x2, x3, y0, y1, y2, y3, True)
    if piece < 0 and chord > radius:  # nothing near: the pieces along the whole arc
        radius = chord
        m = near_pieces(tab, x0, x1, x2, x3, radius, False, out)
        b0, b1, b2, b3, piece, _ = correct_outside(
            tab, out, m, x0, x1, x2, x3, y0, y1, y2, y3, True
        )
    if piece < 0:
        # neither the arc nor a projection reaches a piece: head for the node nearest x
        # whose piece holds it, among the pieces reaching the nearest node's
        m = near_pieces(tab, x0, x1, x2, x3, chord, True, out)
        best, pick = _self_held_node(tab, out, m, x0, x1, x2, x3)
        if pick < 0:  # none of those holds its centre: the nearest of every piece that does
            best, pick = _self_held_node(tab, out, -1, x0, x1, x2, x3)
            if pick < 0:
                return y0, y1, y2, y3, -1
            m = near_pieces(tab, x0, x1, x2, x3, max(chord, _node_chord(best)), False, out)
        sg, _ = side(tab, pick, x0, x1, x2, x3)  # the node in x's hemisphere
        y0, y1, y2, y3 = sg * tab[pick, 0], sg * tab[pick, 1], sg * tab[pick, 2], sg * tab[pick, 3]
        b0, b1, b2, b3, piece, _ = correct_outside(
            tab, out, m, x0, x1, x2, x3, y0, y1, y2, y3, True
        )
        radius = 0.0  # the nearest-node radius: checked below like any other
        if piece < 0:
            return y0, y1, y2, y3, -1
    # a nearer point lies within the chord of the one found (and an earlier point of the
    # arc as well): where the candidates stop short of it, take those up to there
    reach = math.sqrt(_sq(b0, b1, b2, b3, x0, x1, x2, x3))
    if reach > radius:
        m = near_pieces(tab, x0, x1, x2, x3, reach, False, out)
        b0, b1, b2, b3, piece, _ = correct_outside(
            tab, out, m, x0, x1, x2, x3, y0, y1, y2, y3, True
        )
    return b0, b1, b2, b3, piece


def _self_held_node(tab, out, m, x0, x1, x2, x3):
    """``(|c . x|, j)`` of the piece nearest ``x`` among ``out[:m]`` (every piece where
    ``m`` is -1) that holds its own centre ``c``, the lower index on ties; ``(-2, -1)``
    if none does."""
    best, pick = -2.0, -1
    for i in range(tab.shape[0] if m < 0 else m):
        j = i if m < 0 else out[i]
        if piece_holds(tab, j, tab[j, 0], tab[j, 1], tab[j, 2], tab[j, 3]):
            d = abs((tab[j, 0] * x0 + tab[j, 2] * x2) + (tab[j, 1] * x1 + tab[j, 3] * x3))
            if d > best:
                best, pick = d, j
    return best, pick


def _node_chord(d):
    """The chord to a unit centre whose ``|c . x|`` is ``d`` (as :func:`near_pieces`
    grows its radius to the nearest node's)."""
    return math.sqrt(max(2.0 - 2.0 * d, 0.0))


def project_among(tab, out, m, x0, x1, x2, x3):
    """:func:`correct_among` where it needs no answer ``y``: ``(p0, p1, p2, p3, piece,
    settled)``. Its first search (the pieces ``out[:m]`` within chord
    :data:`NEAR_CHORD` of ``x``), and the wider one up to the chord of the point found
    where that is farther, run with the arc left out (:func:`correct_outside`);
    ``settled`` where each found a held point and every projection was exact. Then
    :func:`correct_among` would have left its arc out too and taken no other branch,
    so the point is its answer for every ``y``, bit for bit. ``out[:m]`` is left as it
    was (the wider search lists its pieces in an array of its own), so where not
    settled, the caller computes the map's answer and calls :func:`correct_among` with
    the same ``out`` and ``m``. A physics step's small corrections mostly settle here, so
    the engine skips the map's answer (its scan of every node for the methods that rank
    more than the winner's neighbours) and the arc."""
    b0, b1, b2, b3, piece, exact = correct_outside(
        tab, out, m, x0, x1, x2, x3, x0, x1, x2, x3, False
    )
    if piece < 0 or not exact:
        return b0, b1, b2, b3, piece, False
    reach = math.sqrt(_sq(b0, b1, b2, b3, x0, x1, x2, x3))
    if reach > NEAR_CHORD:  # as correct_among: the pieces up to the point found
        wide = np.empty_like(out)
        m = near_pieces(tab, x0, x1, x2, x3, reach, False, wide)
        b0, b1, b2, b3, piece, exact = correct_outside(
            tab, wide, m, x0, x1, x2, x3, x0, x1, x2, x3, False
        )
    return b0, b1, b2, b3, piece, piece >= 0 and exact


def correct_to_boundary(tab, out, x0, x1, x2, x3, y0, y1, y2, y3):
    """The correction of the canonical unit ``x`` that no piece holds, toward the map's
    answer ``y`` (in ``x``'s hemisphere): :func:`correct_outside` over the pieces within
    chord :data:`NEAR_CHORD` of ``x`` (:func:`near_pieces`, into the int array
    ``out (K,)``), then over those within the chord of the point found where that is
    farther; where nothing near holds a point of the arc or a projection, over the
    pieces along the whole arc, and where nothing does, the arc heads for the node
    nearest ``x`` whose piece holds it instead. ``(p0, p1, p2, p3, piece)``."""
    m = near_pieces(tab, x0, x1, x2, x3, NEAR_CHORD, False, out)
    return correct_among(tab, out, m, x0, x1, x2, x3, y0, y1, y2, y3)


#: Most pieces in a node's list (:func:`piece_lists`), which the engines scan instead
#: of the map for an orientation near that node.
PIECES = 128
_LIST_CHUNK = 1 << 20  # distances computed at once by piece_lists (8 MiB)


def piece_lists(tab: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(radius (K,), lists (K, PIECES))`` for a learned boundary's table: node ``h``'s
    list holds, in index order, every piece ``j`` whose ball comes within chord
    ``radius[h]`` of the node's centre, or of its negation (``min |c_j -+ c_h| <= chord_j
    + radius[h]``, -1
    padded), the radius as large as :data:`PIECES` pieces allow (at most 2) less a
    margin far above rounding. For an orientation ``x`` within chord ``delta`` of
    ``c_h``, the pieces within chord ``r`` of ``x`` are all in the list when
    ``delta + r <= radius[h]`` (triangle inequality), so the engines scan the list
    instead of the map. Memory linear in the nodes (a block of rows at a time)."""
    c = np.asarray(tab[:, T_CENTRE : T_CENTRE + 4], dtype=np.float64)
    chord = np.asarray(tab[:, T_CHORD], dtype=np.float64)
    k = len(c)
    lists = np.full((k, PIECES), -1.0)
    if k <= PIECES:
        lists[:, :k] = np.arange(k)
        return np.full(k, 2.0), lists
    radius = np.empty(k)
    step = max(1, _LIST_CHUNK // k)
    for r0 in range(0, k, step):
        r1 = min(k, r0 + step)
        d2 = np.zeros((r1 - r0, k))
        d2_flip = np.zeros((r1 - r0, k))  # to -c_j: pieces test x in either sign
        for i in range(4):
            diff = c[r0:r1, None, i] - c[None, :, i]
            d2 += diff * diff
            diff = c[r0:r1, None, i] + c[None, :, i]
            d2_flip += diff * diff
        gap = np.sqrt(np.minimum(d2, d2_flip)) - chord[None, :]
        part = np.partition(gap, PIECES, axis=1)[:, PIECES]  # the first left out
        radius[r0:r1] = np.minimum(part - 1e-8, 2.0)
        for h in range(r0, r1):
            inside = np.nonzero(gap[h - r0] <= radius[h])[0]
            lists[h, : len(inside)] = inside
    return radius, lists


def holds_batch(tab: np.ndarray, x: np.ndarray) -> np.ndarray:
    """:func:`piece_holds` of any piece for unit ``x (N, 4)``, node by node over
    the inputs, with the same arithmetic (so the answers agree bit for bit)."""
    x0, x1, x2, x3 = (np.ascontiguousarray(x[:, i]) for i in range(4))
    out = np.zeros(len(x), dtype=bool)
    for j in range(len(tab)):
        d = (tab[j, 0] * x0 + tab[j, 2] * x2) + (tab[j, 1] * x1 + tab[j, 3] * x3)
        inside = (~out) & (np.abs(d) >= tab[j, T_REACH] - HOLD_SLACK)
        if not inside.any():
            continue
        ii = np.nonzero(inside)[0]
        sg = np.where(d[ii] < 0.0, -1.0, 1.0)  # side(): x in the centre's hemisphere
        ok = np.ones(len(ii), dtype=bool)
        for f in range(int(tab[j, T_NF])):
            o = T_PLANES + 4 * f
            v = (tab[j, o] * x0[ii] + tab[j, o + 2] * x2[ii]) + (
                tab[j, o + 1] * x1[ii] + tab[j, o + 3] * x3[ii]
            )
            ok &= ~(sg * v > HOLD_SLACK)
        out[ii[ok]] = True
    return out
