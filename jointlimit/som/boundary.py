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
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np

from ..geometry import quaternion as quat

__all__ = [
    "Boundary",
    "fit_boundary",
    "calibrate_margin",
    "FMAX",
    "piece_holds",
    "holding_piece",
    "near_pieces",
    "correct_outside",
    "correct_to_boundary",
]

#: Most facets a piece keeps (the nearest ones to its node when its hull has more).
FMAX = 24
# table columns: unit node direction (4), cos of the ball's angle, its chord, facet count,
# then FMAX facets of 4 floats
T_CENTRE, T_REACH, T_CHORD, T_NF, T_PLANES = 0, 4, 5, 6, 7
ROW = T_PLANES + 4 * FMAX
#: Halvings of the geodesic toward the map's answer (2^-20 of the arc).
BISECT_STEPS = 20
#: Rounds of the projection of an input onto one piece (most violated facet first).
PROJECT_ROUNDS = 12
_FLAT = 0.02  # a patch whose third principal spread is below this share of the first is flat


@dataclasses.dataclass(frozen=True)
class Boundary:
    """A map's learned boundary: ``table (K, ROW)`` (see the module docstring), the margin
    it was fitted with (rotation degrees) and the patch size."""

    table: np.ndarray
    margin_deg: float = 0.3
    patch: int = 64

    def __post_init__(self):
        t = np.ascontiguousarray(self.table, dtype=np.float64)
        if t.ndim != 2 or t.shape[1] != ROW:
            raise ValueError(f"boundary table must have shape (K, {ROW}); got {t.shape}")
        if not np.all(np.isfinite(t)):
            raise ValueError("boundary table must be finite")
        nf = t[:, T_NF]
        if np.any((nf < 0) | (nf > FMAX) | (nf != np.round(nf))):
            raise ValueError(f"boundary facet counts must be whole numbers in [0, {FMAX}]")
        t.setflags(write=False)
        object.__setattr__(self, "table", t)
        if not (math.isfinite(self.margin_deg) and self.margin_deg >= 0):
            raise ValueError(f"margin_deg must be a finite number >= 0; got {self.margin_deg!r}")

    @property
    def n_nodes(self) -> int:
        return len(self.table)

    def holds(self, q) -> np.ndarray:
        """bool ``(...)``: some piece holds the (sign-canonicalised) orientation."""
        x = quat.canonical(quat.as_unit(q))
        flat = x.reshape(-1, 4)
        out = holds_batch(self.table, flat)
        return out.reshape(x.shape[:-1])


def _tangent_basis(c: np.ndarray) -> np.ndarray:
    """``(4, 3)`` orthonormal basis of the tangent space at unit ``c``."""
    u, _, _ = np.linalg.svd(np.eye(4) - np.outer(c, c))
    return u[:, :3]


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


def fit_boundary(weights, data, *, patch: int = 64, margin_deg: float | None = 0.3) -> Boundary:
    """Fit the learned boundary of a map with node ``weights (K, 4)`` to its training
    orientations ``data (N, 4)`` (unit quaternions).

    Args:
        patch: training samples in each node's patch (its nearest ones; every sample the
            node wins is added).
        margin_deg: how far (rotation degrees) every facet is moved outward; None
            calibrates it on the data by cross-validation (:func:`calibrate_margin`).
    """
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 2 or w.shape[1] != 4 or len(w) == 0 or not np.all(np.isfinite(w)):
        raise ValueError(f"weights must be a finite (K, 4) array; got shape {w.shape}")
    x = quat.canonical(quat.as_unit(data, name="data")).reshape(-1, 4)
    if isinstance(patch, bool) or not isinstance(patch, int | np.integer) or patch < 4:
        raise ValueError(f"patch must be an integer >= 4; got {patch!r}")
    if len(x) < patch:
        raise ValueError(f"{len(x)} training orientations are fewer than patch={patch}")
    if margin_deg is None:
        margin_deg = _calibrated_margin(w, x, int(patch))
    if not (math.isfinite(margin_deg) and margin_deg >= 0):
        raise ValueError(f"margin_deg must be a finite number >= 0; got {margin_deg!r}")
    table = _fit_table(w, x, int(patch), float(margin_deg))
    return Boundary(table, margin_deg=float(margin_deg), patch=int(patch))


#: Folds of the margin's cross-validation, and the quantile of the held-out excess taken.
FOLDS = 5
MARGIN_QUANTILE = 0.98


def calibrate_margin(weights, data, *, patch: int = 64) -> float:
    """The margin (rotation degrees) that accepts :data:`MARGIN_QUANTILE` of new samples
    of the data's range, by :data:`FOLDS`-fold cross-validation: the data in that many
    contiguous blocks (a recording's neighbouring frames stay together), each block
    measured against a boundary fitted with no margin to the others, with patches of
    ``patch * (FOLDS - 1) / FOLDS`` samples (as wide as the full fit's patches); the
    margin is the quantile of how far outside the held-out samples fall."""
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 2 or w.shape[1] != 4 or len(w) == 0 or not np.all(np.isfinite(w)):
        raise ValueError(f"weights must be a finite (K, 4) array; got shape {w.shape}")
    x = quat.canonical(quat.as_unit(data, name="data")).reshape(-1, 4)
    if isinstance(patch, bool) or not isinstance(patch, int | np.integer) or patch < 4:
        raise ValueError(f"patch must be an integer >= 4; got {patch!r}")
    return _calibrated_margin(w, x, int(patch))


def _calibrated_margin(w: np.ndarray, x: np.ndarray, patch: int) -> float:
    fold = (np.arange(len(x)) * FOLDS) // max(len(x), 1)
    small = max(4, round(patch * (FOLDS - 1) / FOLDS))
    if np.bincount(fold, minlength=FOLDS).max() > len(x) - small:
        raise ValueError(f"{len(x)} orientations are too few to calibrate the margin")
    excess = np.empty(len(x))
    for f in range(FOLDS):
        out = fold == f
        probe = _fit_table(w, x[~out], small, 0.0)
        excess[out] = _excess(probe, x[out])
    return max(2.0 * math.degrees(float(np.quantile(excess, MARGIN_QUANTILE))), 0.0)


def _excess(table: np.ndarray, x: np.ndarray) -> np.ndarray:
    """How far (quaternion radians, about) each ``x`` lies outside the nearest piece of a
    boundary fitted with no margin: the smallest margin that would accept it."""
    best = np.full(len(x), np.inf)
    for row in table:
        nf = int(row[T_NF])
        ball = np.arccos(np.clip(x @ row[:4], -1.0, 1.0)) - math.acos(min(row[T_REACH], 1.0))
        e = np.maximum(ball, 0.0)
        if nf:
            planes = row[T_PLANES : T_PLANES + 4 * nf].reshape(nf, 4)
            e = np.maximum(e, np.arcsin(np.clip((x @ planes.T).max(axis=1), -1.0, 1.0)))
        best = np.minimum(best, e)
    return np.maximum(best, 0.0)


#: Least half-thickness (chart units) of a flat patch's sheet: pure swings recomputed
#: from a simulation's state are off the sheet by rounding.
_SHEET = 1e-9


def _edge_facets(gl, n, h, cen, rad, scale):
    """Which facets have no sample ``gl`` just beyond their middle (the data's edge)."""
    beyond = gl @ n.T - h  # (L, F)
    along = gl @ n.T - np.sum(cen * n, axis=1)
    rel = np.sum(gl * gl, axis=1)[:, None] - 2.0 * (gl @ cen.T) + np.sum(cen * cen, axis=1)
    near = rel - along * along <= (0.5 * rad) ** 2
    return ~np.any((beyond > 1e-9 * scale) & near, axis=0)


def _fit_table(w: np.ndarray, x: np.ndarray, patch: int, margin_deg: float) -> np.ndarray:
    """The table of :class:`Boundary` for canonical unit ``x``."""
    m = math.tan(math.radians(margin_deg) / 2.0)  # chart units: tan of the quaternion angle
    c = w / np.linalg.norm(w, axis=1, keepdims=True)
    table = np.zeros((len(c), ROW))
    win = np.argmax(x @ c.T, axis=1)
    for j in range(len(c)):
        dots = x @ c[j]
        idx = np.union1d(np.argpartition(-dots, patch - 1)[:patch], np.nonzero(win == j)[0])
        s = x[idx]
        basis = _tangent_basis(c[j])
        g = (s @ basis) / (s @ c[j])[:, None]
        mid = g.mean(axis=0)
        _, sv, vt = np.linalg.svd(g - mid, full_matrices=False)
        scale = max(float(sv[0]), 1e-12)
        if sv[2] < _FLAT * sv[0]:
            p2 = (g - mid) @ vt[:2].T
            # at most FMAX - 2 edges (two facets bound the sheet): a reduced polygon
            n2, h, _, _ = _hull_2d(p2, 1e-10 * scale, most=FMAX - 2)
            n = n2 @ vt[:2]
            t3 = (g - mid) @ vt[2]
            n = np.concatenate([n, vt[2:3], -vt[2:3]])
            h = np.concatenate([h, [max(t3.max(), _SHEET), max(-t3.min(), _SHEET)]])
        else:
            n, h, cen, rad = _hull_3d(g - mid, 1e-10 * scale)
            # keep the facets with no sample just beyond their middle: the data's edge
            cosr = float(np.min(s @ c[j]))
            look = dots >= math.cos(min(3.0 * math.acos(min(cosr, 1.0)), 1.2))
            gl = (x[look] @ basis) / (x[look] @ c[j])[:, None] - mid
            keep = _edge_facets(gl, n, h, cen, rad, scale)
            n, h = n[keep], h[keep]
        h = h + n @ mid
        if len(n) > FMAX:  # keep the facets nearest the node
            order = np.argsort(h, kind="stable")[:FMAX]
            n, h = n[order], h[order]
        a = n @ basis.T - (h + m)[:, None] * c[j]
        a /= np.linalg.norm(a, axis=1, keepdims=True)
        angle = math.acos(min(float(np.min(s @ c[j])), 1.0)) + math.radians(margin_deg) / 2.0
        table[j, T_CENTRE : T_CENTRE + 4] = c[j]
        table[j, T_REACH] = math.cos(min(angle, math.pi))
        table[j, T_CHORD] = 2.0 * math.sin(0.5 * min(angle, math.pi))
        table[j, T_NF] = len(a)
        table[j, T_PLANES : T_PLANES + 4 * len(a)] = a.reshape(-1)
    return table


# ------------------------------------------------------------------ per-query formulas
# Plain floats and array indexing only: numba compiles these as they are.


def piece_holds(tab, j, x0, x1, x2, x3):
    """Piece ``j`` holds the canonical unit ``x``: inside its ball and every facet."""
    d = (tab[j, 0] * x0 + tab[j, 2] * x2) + (tab[j, 1] * x1 + tab[j, 3] * x3)
    if d < tab[j, T_REACH]:
        return False
    for f in range(int(tab[j, T_NF])):
        o = T_PLANES + 4 * f
        v = (tab[j, o] * x0 + tab[j, o + 2] * x2) + (tab[j, o + 1] * x1 + tab[j, o + 3] * x3)
        if v > 0.0:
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
    (every piece that can hold a point that near); with ``nearest``, the radius grows to
    the nearest node's chord if that is farther (so that its piece, which
    :func:`correct_outside` falls back on, is among them); return how many."""
    if nearest:
        top = -2.0
        for j in range(tab.shape[0]):
            d = (tab[j, 0] * x0 + tab[j, 2] * x2) + (tab[j, 1] * x1 + tab[j, 3] * x3)
            top = max(top, d)
        radius = max(radius, math.sqrt(max(2.0 - 2.0 * top, 0.0)))
    m = 0
    for j in range(tab.shape[0]):
        d = (tab[j, 0] * x0 + tab[j, 2] * x2) + (tab[j, 1] * x1 + tab[j, 3] * x3)
        chord = math.sqrt(max(2.0 - 2.0 * d, 0.0))
        if chord <= tab[j, T_CHORD] + radius + 1e-9:
            out[m] = j
            m += 1
    return m


def _project_piece(tab, j, x0, x1, x2, x3):
    """Move ``x`` onto piece ``j``: the most violated facet's great sphere, or the ball's
    rim, in turn, a few rounds: ``(held, p0, p1, p2, p3)``."""
    p0, p1, p2, p3 = x0, x1, x2, x3
    c0, c1, c2, c3 = tab[j, 0], tab[j, 1], tab[j, 2], tab[j, 3]
    reach = tab[j, T_REACH]
    for _ in range(PROJECT_ROUNDS):
        moved = False
        worst, fw = 0.0, -1
        for f in range(int(tab[j, T_NF])):
            o = T_PLANES + 4 * f
            v = (tab[j, o] * p0 + tab[j, o + 2] * p2) + (tab[j, o + 1] * p1 + tab[j, o + 3] * p3)
            if v > worst:
                worst, fw = v, f
        if fw >= 0:
            o = T_PLANES + 4 * fw
            step = worst * (1.0 + 1e-9) + 1e-15
            p0, p1 = p0 - step * tab[j, o], p1 - step * tab[j, o + 1]
            p2, p3 = p2 - step * tab[j, o + 2], p3 - step * tab[j, o + 3]
            n = math.sqrt(p0 * p0 + p1 * p1 + p2 * p2 + p3 * p3)
            p0, p1, p2, p3 = p0 / n, p1 / n, p2 / n, p3 / n
            moved = True
        d = (c0 * p0 + c2 * p2) + (c1 * p1 + c3 * p3)
        if d < reach:
            u0, u1, u2, u3 = p0 - d * c0, p1 - d * c1, p2 - d * c2, p3 - d * c3
            un = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2 + u3 * u3)
            if un < 1e-15:
                return False, x0, x1, x2, x3
            ca = reach + 1e-12 * (1.0 - reach)
            sa = math.sqrt(max(1.0 - ca * ca, 0.0))
            p0, p1 = ca * c0 + sa * u0 / un, ca * c1 + sa * u1 / un
            p2, p3 = ca * c2 + sa * u2 / un, ca * c3 + sa * u3 / un
            moved = True
        if not moved:
            break
    return piece_holds(tab, j, p0, p1, p2, p3), p0, p1, p2, p3


def correct_outside(tab, cand, m, x0, x1, x2, x3, y0, y1, y2, y3):
    """The accepted orientation nearest the canonical unit ``x`` (which no piece holds)
    found among: the first accepted point of the geodesic ``x -> y`` (``y`` the map's
    answer in ``x``'s hemisphere, bisected; a piece's node stands in when no piece holds
    ``y``) and ``x`` projected onto each of the pieces ``cand[:m]``, which must include
    every piece within chord ``|x - y|`` of ``x`` (:func:`near_pieces`).

    Returns ``(p0, p1, p2, p3, piece)``: the point and a piece holding it (-1 if none).
    """
    if holding_piece(tab, cand, m, y0, y1, y2, y3) < 0:
        best, pick = -2.0, -1
        for i in range(m):
            j = cand[i]
            if piece_holds(tab, j, tab[j, 0], tab[j, 1], tab[j, 2], tab[j, 3]):
                d = (tab[j, 0] * x0 + tab[j, 2] * x2) + (tab[j, 1] * x1 + tab[j, 3] * x3)
                if d > best:
                    best, pick = d, j
        if pick < 0:
            return y0, y1, y2, y3, -1
        y0, y1, y2, y3 = tab[pick, 0], tab[pick, 1], tab[pick, 2], tab[pick, 3]
    lo, hi = 0.0, 1.0
    for _ in range(BISECT_STEPS):
        mid = 0.5 * (lo + hi)
        p0, p1 = (1.0 - mid) * x0 + mid * y0, (1.0 - mid) * x1 + mid * y1
        p2, p3 = (1.0 - mid) * x2 + mid * y2, (1.0 - mid) * x3 + mid * y3
        n = math.sqrt(p0 * p0 + p1 * p1 + p2 * p2 + p3 * p3)
        if holding_piece(tab, cand, m, p0 / n, p1 / n, p2 / n, p3 / n) >= 0:
            hi = mid
        else:
            lo = mid
    b0, b1 = (1.0 - hi) * x0 + hi * y0, (1.0 - hi) * x1 + hi * y1
    b2, b3 = (1.0 - hi) * x2 + hi * y2, (1.0 - hi) * x3 + hi * y3
    n = math.sqrt(b0 * b0 + b1 * b1 + b2 * b2 + b3 * b3)
    b0, b1, b2, b3 = b0 / n, b1 / n, b2 / n, b3 / n
    piece = holding_piece(tab, cand, m, b0, b1, b2, b3)
    best = (b0 * x0 + b2 * x2) + (b1 * x1 + b3 * x3)
    # a nearer accepted point lies within chord |x - b| of x: only pieces that near count
    reach = math.sqrt(max(2.0 - 2.0 * best, 0.0)) + 1e-9
    for i in range(m):
        j = cand[i]
        d = (tab[j, 0] * x0 + tab[j, 2] * x2) + (tab[j, 1] * x1 + tab[j, 3] * x3)
        if math.sqrt(max(2.0 - 2.0 * d, 0.0)) > tab[j, T_CHORD] + reach:
            continue
        held, p0, p1, p2, p3 = _project_piece(tab, j, x0, x1, x2, x3)
        if held:
            d = (p0 * x0 + p2 * x2) + (p1 * x1 + p3 * x3)
            if d > best:
                best, piece = d, j
                b0, b1, b2, b3 = p0, p1, p2, p3
    return b0, b1, b2, b3, piece


def correct_to_boundary(tab, out, x0, x1, x2, x3, y0, y1, y2, y3):
    """:func:`correct_outside` with its candidates found by :func:`near_pieces` into the
    int array ``out (K,)``: the pieces within chord ``|x - y|`` of ``x``, and where none
    of them holds ``y``, those reaching the nearest node's piece as well."""
    d0, d1, d2, d3 = y0 - x0, y1 - x1, y2 - x2, y3 - x3
    chord = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2 + d3 * d3)
    m = near_pieces(tab, x0, x1, x2, x3, chord, False, out)
    if holding_piece(tab, out, m, y0, y1, y2, y3) < 0:
        m = near_pieces(tab, x0, x1, x2, x3, chord, True, out)
    return correct_outside(tab, out, m, x0, x1, x2, x3, y0, y1, y2, y3)


def holds_batch(tab: np.ndarray, x: np.ndarray) -> np.ndarray:
    """:func:`piece_holds` of any piece for canonical unit ``x (N, 4)``, node by node over
    the inputs, with the same arithmetic (so the answers agree bit for bit)."""
    x0, x1, x2, x3 = (np.ascontiguousarray(x[:, i]) for i in range(4))
    out = np.zeros(len(x), dtype=bool)
    for j in range(len(tab)):
        d = (tab[j, 0] * x0 + tab[j, 2] * x2) + (tab[j, 1] * x1 + tab[j, 3] * x3)
        inside = (~out) & (d >= tab[j, T_REACH])
        if not inside.any():
            continue
        ii = np.nonzero(inside)[0]
        ok = np.ones(len(ii), dtype=bool)
        for f in range(int(tab[j, T_NF])):
            o = T_PLANES + 4 * f
            v = (tab[j, o] * x0[ii] + tab[j, o + 2] * x2[ii]) + (
                tab[j, o + 1] * x1[ii] + tab[j, o + 3] * x3[ii]
            )
            ok &= ~(v > 0.0)
        out[ii[ok]] = True
    return out
