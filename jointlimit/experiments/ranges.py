"""Irregular reference ranges of a ball joint, and the comparison ``jointlimit ranges`` runs.

Each range is a valid set of joint orientations known exactly: a membership test on the
swing vector ``sigma`` and twist ``phi`` of ``q = swing * twist`` about the limb axis
(:mod:`jointlimit.geometry.swingtwist`: ``sigma1`` is the swing about ``e1``, ``sigma2``
about ``e2 = axis x e1``), with a twist range that may depend on the swing. The ranges:

``ellipse_narrowing``
    an elliptical swing cone (70° about ``e1``, 35° about ``e2``) whose twist range
    ``[-60°, 40°]`` at the centre narrows toward the rim: both ends scale by
    ``1 - 0.75 rho^2`` (``rho`` the elliptical radius, 1 on the rim: ``[-15°, 10°]``).
``sinus``
    a concave reach cone in the manner of Wilhelms and Van Gelder's joint sinus: the limb
    direction inside a spherical polygon (great-circle edges; 10 vertices around the
    limb axis at swing angles 20° to 70°, two deep notches), and per-direction twist
    limits ``lo = -40° - 30° u``, ``hi = 35° + 25° v`` with ``(u, v)`` the direction's
    components along ``e1, e2``.
``shoulder_right``
    a right shoulder from the AAOS norms (flexion 180°, extension 60°, abduction 180°,
    internal rotation 70°, external rotation 90°). Frame (MuJoCo's): trunk ``x``
    forward, ``y`` left, ``z`` up; the arm hangs along the limb axis ``-z`` at the
    identity. ``e1 = -y`` (a swing about it is flexion, toward ``+x``; negative:
    extension), ``e2 = axis x e1 = -x`` (a swing about it is abduction, toward ``-y``, the
    right side; negative: adduction). The reach is an ellipse per quadrant of the swing
    vector with the norm of that quadrant's two motions as semi-axes (flexion or
    extension along ``sigma1``, abduction or adduction along ``sigma2``); the norms give
    no adduction, 30° is used. The twist about the arm is ``[-70°, 90°]``: positive twist
    about ``-z`` turns a forward-pointing forearm outward, external rotation.
``shoulder_left``
    the mirror image of the right one in the body's sagittal plane (``y -> -y``).

Every range has an exact :meth:`ReferenceRange.is_valid`, a seeded uniform sampler of
valid orientations (rejection from the uniform distribution on SO(3)), and a brute-force
nearest-valid distance (:meth:`ReferenceRange.distance`): for a fixed swing the best twist
in the range is closed-form (:func:`jointlimit.geometry.swingtwist.twist_best`), so the
search runs over swing vectors only: a 3° grid inside the reach refined by a pattern
search around its best cells, and a dense sampling of the reach's rim refined by golden
section (the optimum of a pose outside usually lies on the rim, which a grid cannot get
closer to than its spacing). On a range with a constant twist it agrees with the exact
projection of :class:`~jointlimit.geometry.swingtwist.SwingTwistLimit` to 1e-9°.

:func:`compare_ranges` trains a map on valid samples of each range, fits the circular
cone and the swing-twist limit to the same samples, and measures all three on held-out
valid samples and on samples 1-30° outside.
"""

from __future__ import annotations

import csv
import io
import json
import math
import time
from pathlib import Path

import numpy as np

from ..errors import Error
from ..files import atomic_output, json_ready, retire_output
from ..geometry import quaternion as quat
from ..geometry.search import golden_max
from ..geometry.swingtwist import (
    _local_angles,
    _to_local,
    fit_cone,
    fit_swingtwist,
    from_swing_twist_angles,
    swing_frame,
    twist_best,
)
from ..poses.learn import (
    BOUNDARY_MIN_FRAMES,
    checked_quats,
    fit_recorded_map,
    unused_boundary_options,
)
from ..poses.recordings import PoseSeries
from ..som.boundary import fit_options
from ..som.limiter import SOMLimiter
from ..som.maps import save_map
from ..som.network import SOM, SOMConfig

__all__ = [
    "RangeError",
    "ReferenceRange",
    "EllipseNarrowing",
    "Sinus",
    "Shoulder",
    "Mirrored",
    "reference_ranges",
    "shoulder_range",
    "fit_map",
    "compare_ranges",
    "write_ranges",
    "make_shoulder_maps",
    "ROW_KEYS",
    "LIMITER_NAMES",
    "markdown_table",
    "fit_summary",
    "plot_range",
]

#: The keys of each row of ``ranges.json``, in order.
ROW_KEYS = (
    "range",
    "limiter",
    "valid_flagged",
    "outside_flagged",
    "balanced_accuracy",
    "residual_deg_mean",
    "residual_deg_p95",
    "residual_deg_max",
    "correction_ratio_mean",
)
LIMITER_NAMES = ("cone", "swingtwist", "map")
_D = math.pi / 180.0
# Brute-force search: coarse spacing of the swing grid, cells kept, zoom levels, moves.
_COARSE_DEG = 3.0
_KEEP = 4
_ZOOM = 5
_MOVES = 8
_RIM = 1440
_CHUNK = 64


class RangeError(Error, ValueError):
    """A bad argument to a reference range or the comparison."""


class ReferenceRange:
    """A valid set given by a reach (swing vectors) and a swing-dependent twist range.

    Subclasses define :meth:`swing_inside` and :meth:`twist_bounds` on swing-vector
    components (radians, arrays) and set ``name``, ``axis``, ``swing_axis``.
    """

    name: str = ""
    description: str = ""
    axis: tuple = (0.0, 0.0, -1.0)
    swing_axis: tuple | None = None

    # -- the definition --------------------------------------------------------------------
    def swing_inside(self, s1: np.ndarray, s2: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def twist_bounds(self, s1: np.ndarray, s2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def reach(self) -> float:
        """Largest swing angle (radians) of the reach, for the search grid."""
        return math.pi

    @property
    def frame(self):
        return swing_frame(self.axis, self.swing_axis)

    # -- membership ----------------------------------------------------------------------
    def angles(self, q) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(sigma1, sigma2, phi)`` in radians."""
        return _local_angles(_to_local(quat.as_unit(q), *self.frame))

    def _inside_angles(self, s1, s2, ph) -> np.ndarray:
        ok = self.swing_inside(s1, s2) & (np.hypot(s1, s2) <= math.pi)
        lo, hi = self.twist_bounds(s1, s2)
        return ok & (ph >= lo) & (ph <= hi)

    def is_valid(self, q) -> np.ndarray:
        """Exact membership of unit quaternions ``q (..., 4)``."""
        return self._inside_angles(*self.angles(q))

    # -- distance ------------------------------------------------------------------------
    def rim(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Swing vectors on the reach's boundary, a closed curve over ``t`` in [0, 1)."""
        raise NotImplementedError

    def _values(self, ql: np.ndarray, s1, s2, check: bool = True) -> np.ndarray:
        """``max |<q, p>|`` over valid ``p`` with swing vector ``(s1, s2)`` (broadcast
        against the queries ``ql (M, 1, 4)``); -inf where the swing is outside (unless
        ``check`` is False: rim points, inside by construction)."""
        th = np.hypot(s1, s2)
        safe = np.where(th > 0.0, th, 1.0)
        cg = np.where(th > 0.0, s1 / safe, 1.0)
        sg = np.where(th > 0.0, s2 / safe, 0.0)
        ch, sh = np.cos(0.5 * th), np.sin(0.5 * th)
        w, x, y, z = (ql[..., i] for i in range(4))
        p = ch * w + sh * (cg * x + sg * y)
        q = ch * z + sh * (sg * x - cg * y)
        lo, hi = self.twist_bounds(s1, s2)
        clo, slo = np.cos(0.5 * lo), np.sin(0.5 * lo)
        chi, shi = np.cos(0.5 * hi), np.sin(0.5 * hi)
        v = np.maximum(
            twist_best(p, q, clo, slo, chi, shi)[0], twist_best(-p, -q, clo, slo, chi, shi)[0]
        )
        if not check:
            return v
        ok = self.swing_inside(s1, s2) & (th <= math.pi)
        return np.where(ok, v, -np.inf)

    def _coarse(self) -> tuple[np.ndarray, np.ndarray]:
        if not hasattr(self, "_grid"):
            r = self.reach()
            g = np.arange(-r, r + 1e-9, _COARSE_DEG * _D)
            s1, s2 = (v.ravel() for v in np.meshgrid(g, g))
            keep = self.swing_inside(s1, s2) & (np.hypot(s1, s2) <= math.pi)
            self._grid = (s1[keep], s2[keep])
        return self._grid

    def distance(self, q) -> np.ndarray:
        """Geodesic distance (degrees) from each ``q`` to the valid set: 0 inside, else by
        the brute-force search of the module docstring (the distance to a valid pose it
        found: an upper bound, tight where the search finds the best basin)."""
        q = quat.as_unit(q)
        flat = q.reshape(-1, 4)
        out = np.zeros(len(flat))
        bad = np.flatnonzero(~self.is_valid(flat))
        if len(bad):
            ql = _to_local(flat[bad], *self.frame)
            out[bad] = [
                d for i in range(0, len(ql), _CHUNK) for d in self._search(ql[i : i + _CHUNK])
            ]
        return out.reshape(q.shape[:-1])

    def _search(self, ql: np.ndarray) -> np.ndarray:
        g1, g2 = self._coarse()
        v = self._values(ql[:, None, :], g1[None, :], g2[None, :], check=False)  # inside
        k = min(_KEEP, v.shape[1])
        top = np.argpartition(-v, k - 1, axis=1)[:, :k]
        best = np.max(v, axis=1)
        offs = np.arange(-3, 4) / 3.0
        o1, o2 = (a.ravel() for a in np.meshgrid(offs, offs))
        rows = np.arange(len(ql))
        for j in range(k):
            c1, c2 = g1[top[:, j]], g2[top[:, j]]
            step = np.full(len(ql), _COARSE_DEG * _D)
            moves = np.full(len(ql), _MOVES)
            for _ in range(_ZOOM + _MOVES):
                # a pattern search: the window follows its best point while that lies on
                # the window's edge (at most _MOVES times), else shrinks by 3
                t1 = c1[:, None] + step[:, None] * o1[None, :]
                t2 = c2[:, None] + step[:, None] * o2[None, :]
                vals = self._values(ql[:, None, :], t1, t2)
                i = np.argmax(vals, axis=1)
                c1, c2 = t1[rows, i], t2[rows, i]
                best = np.maximum(best, vals[rows, i])
                edge = (np.abs(o1[i]) > 0.99) | (np.abs(o2[i]) > 0.99)
                move = edge & (moves > 0)
                moves = moves - move
                step = np.where(move, step, step / 3.0)
        best = np.maximum(best, self._rim_search(ql))
        return np.rad2deg(2.0 * np.arccos(np.clip(best, -1.0, 1.0)))

    def _rim_search(self, ql: np.ndarray) -> np.ndarray:
        """Best value over the reach's rim: a dense sampling of it, then golden-section
        refinement of the best local maxima (a grid of swing vectors cannot get closer
        to the rim than its spacing, so the rim has a search of its own)."""
        n = _RIM
        t = np.arange(n) / n

        def f(tt):
            r1, r2 = self.rim(np.mod(tt, 1.0))
            return self._values(ql[:, None, :], r1, r2, check=False)

        v = f(t[None, :])
        peak = (v >= np.roll(v, 1, axis=1)) & (v >= np.roll(v, -1, axis=1))
        ranked = np.where(peak, v, -np.inf)
        top = np.argsort(-ranked, axis=1, kind="stable")[:, :_KEEP]
        best = np.max(v, axis=1)
        for j in range(top.shape[1]):
            lo = (top[:, j : j + 1] - 1.0) / n
            hi = (top[:, j : j + 1] + 1.0) / n
            best = np.maximum(best, golden_max(f, lo, hi, 30)[1][:, 0])
        return best

    # -- samples -------------------------------------------------------------------------
    def sample(self, n: int, seed: int = 0) -> np.ndarray:
        """``n`` valid orientations, uniform (Haar) over the valid set, seeded."""
        n = _count(n, "n")
        rng = np.random.default_rng(seed)
        got: list[np.ndarray] = []
        have = 0
        while have < n:
            q = quat.canonical(quat.normalize(rng.normal(size=(max(4 * n, 4096), 4))))
            q = q[self.is_valid(q)]
            got.append(q)
            have += len(q)
        return np.concatenate(got)[:n]

    def outside(
        self, n: int, seed: int = 0, lo_deg: float = 1.0, hi_deg: float = 30.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """``n`` invalid orientations whose distance to the valid set lies in
        ``[lo_deg, hi_deg]``, and those distances (degrees): valid samples turned by a
        random rotation (uniform axis, angle uniform up to ``hi_deg + 10``), kept where
        their distance falls in the band."""
        n = _count(n, "n")
        if not 0.0 <= lo_deg < hi_deg <= 180.0:
            raise RangeError(f"need 0 <= lo_deg < hi_deg <= 180; got {lo_deg}, {hi_deg}")
        rng = np.random.default_rng(seed)
        qs: list[np.ndarray] = []
        ds: list[np.ndarray] = []
        have = 0
        while have < n:
            m = max(2 * (n - have), 256)
            p = self.sample(m, seed=int(rng.integers(2**31)))
            ax = rng.normal(size=(m, 3))
            ang = rng.uniform(0.0, math.radians(hi_deg + 10.0), m)
            q = quat.multiply(p, quat.from_axis_angle(ax, ang))
            q = q[~self.is_valid(q)]
            d = self.distance(q)
            keep = (d >= lo_deg) & (d <= hi_deg)
            qs.append(q[keep])
            ds.append(d[keep])
            have += int(keep.sum())
        return np.concatenate(qs)[:n], np.concatenate(ds)[:n]


def _count(n, name: str) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise RangeError(f"{name} must be a positive integer; got {n!r}")
    return int(n)


class EllipseNarrowing(ReferenceRange):
    """Elliptical swing with a twist range narrowing toward the rim (module docstring)."""

    name = "ellipse_narrowing"
    description = "ellipse 70x35 deg, twist [-60, 40] deg narrowing to [-15, 10] at the rim"
    a, b = 70.0 * _D, 35.0 * _D
    lo0, hi0, shrink = -60.0 * _D, 40.0 * _D, 0.75

    def reach(self) -> float:
        return max(self.a, self.b)

    def _rho2(self, s1, s2):
        return (s1 / self.a) ** 2 + (s2 / self.b) ** 2

    def swing_inside(self, s1, s2):
        return self._rho2(s1, s2) <= 1.0

    def rim(self, t):
        return self.a * np.cos(2 * np.pi * t), self.b * np.sin(2 * np.pi * t)

    def twist_bounds(self, s1, s2):
        k = 1.0 - self.shrink * np.minimum(self._rho2(s1, s2), 1.0)
        return self.lo0 * k, self.hi0 * k


class Sinus(ReferenceRange):
    """A concave spherical-polygon reach with per-direction twist limits."""

    name = "sinus"
    description = "concave 10-vertex spherical polygon, twist limits varying with direction"
    #: (swing angle, azimuth from e1 toward e2) of the vertices, degrees.
    vertices_deg = (
        (60, 0),
        (70, 40),
        (50, 80),
        (20, 105),
        (55, 130),
        (65, 180),
        (45, 225),
        (18, 265),
        (50, 300),
        (40, 335),
    )

    def __init__(self):
        e1, e2, a = self.frame
        th = np.radians([v[0] for v in self.vertices_deg])
        az = np.radians([v[1] for v in self.vertices_deg])
        d = (
            np.cos(th)[:, None] * a
            + (np.sin(th) * np.cos(az))[:, None] * e1
            + (np.sin(th) * np.sin(az))[:, None] * e2
        )
        self._poly = self._gnomonic(d)

    def reach(self) -> float:
        return max(v[0] for v in self.vertices_deg) * _D

    def _gnomonic(self, d: np.ndarray) -> np.ndarray:
        """Central projection on the plane tangent at the axis: great circles become
        straight lines, so the polygon's edges are segments there."""
        e1, e2, a = self.frame
        c = d @ a
        return np.stack([(d @ e1) / c, (d @ e2) / c], axis=-1)

    def direction(self, s1, s2) -> np.ndarray:
        """Limb directions ``(..., 3)`` of swing vectors."""
        e1, e2, a = self.frame
        th = np.hypot(s1, s2)
        safe = np.where(th > 0, th, 1.0)
        n1, n2 = s1 / safe, s2 / safe  # swing axis; the limb moves toward n x a
        # rotating a about n = n1 e1 + n2 e2 by th: a cos th + (n x a) sin th
        # n x a = n1 (e1 x a) + n2 (e2 x a) = -n1 e2 + n2 e1
        st = np.sin(th)
        return np.cos(th)[..., None] * a + (st * n2)[..., None] * e1 - (st * n1)[..., None] * e2

    def swing_inside(self, s1, s2):
        s1, s2 = np.broadcast_arrays(np.asarray(s1, float), np.asarray(s2, float))
        d = self.direction(s1, s2)
        e1, e2, a = self.frame
        front = (d @ a) > 1e-9
        c = np.where(front, d @ a, 1.0)
        px, py = (d @ e1) / c, (d @ e2) / c
        inside = np.zeros(px.shape, dtype=bool)
        poly = self._poly
        for i in range(len(poly)):
            (x0, y0), (x1, y1) = poly[i], poly[(i + 1) % len(poly)]
            crosses = (y0 > py) != (y1 > py)
            xc = x0 + (py - y0) * (x1 - x0) / (y1 - y0 if y1 != y0 else 1e-300)
            inside ^= crosses & (px < xc)
        return inside & front

    def rim(self, t):
        poly = self._poly
        n = len(poly)
        k = np.floor(t * n).astype(int) % n
        f = (t * n - np.floor(t * n))[..., None]
        p = (1.0 - f) * poly[k] + f * poly[(k + 1) % n]  # edges are straight here
        e1, e2, a = self.frame
        d = a + p[..., :1] * e1 + p[..., 1:] * e2
        d = d / np.linalg.norm(d, axis=-1, keepdims=True)
        # the swing vector that takes a to d: angle theta about n = a x d / |a x d|
        c = quat.cross(np.broadcast_to(a, d.shape), d)
        sn = np.linalg.norm(c, axis=-1)
        th = np.arctan2(sn, d @ a)
        k = th / np.where(sn > 0, sn, 1.0)
        return k * (c @ e1), k * (c @ e2)

    def twist_bounds(self, s1, s2):
        d = self.direction(np.asarray(s1, float), np.asarray(s2, float))
        e1, e2, _ = self.frame
        u, v = d @ e1, d @ e2
        return (-40.0 - 30.0 * u) * _D, (35.0 + 25.0 * v) * _D


class Shoulder(ReferenceRange):
    """The right shoulder from the AAOS norms (module docstring)."""

    name = "shoulder_right"
    description = (
        "AAOS right shoulder: flexion 180, extension 60, abduction 180, adduction 30 "
        "(chosen), internal 70, external 90 deg"
    )
    axis = (0.0, 0.0, -1.0)
    swing_axis = (0.0, -1.0, 0.0)
    flexion, extension, abduction, adduction = 180 * _D, 60 * _D, 180 * _D, 30 * _D
    internal, external = 70 * _D, 90 * _D

    def swing_inside(self, s1, s2):
        s1, s2 = np.asarray(s1, float), np.asarray(s2, float)
        k1 = np.where(s1 >= 0.0, self.flexion, self.extension)
        k2 = np.where(s2 >= 0.0, self.abduction, self.adduction)
        return (s1 / k1) ** 2 + (s2 / k2) ** 2 <= 1.0

    def rim(self, t):
        c, s = np.cos(2 * np.pi * t), np.sin(2 * np.pi * t)
        k1 = np.where(c >= 0.0, self.flexion, self.extension)
        k2 = np.where(s >= 0.0, self.abduction, self.adduction)
        return k1 * c, k2 * s

    def twist_bounds(self, s1, s2):
        shape = np.broadcast(np.asarray(s1), np.asarray(s2)).shape
        return np.full(shape, -self.internal), np.full(shape, self.external)


class Mirrored(ReferenceRange):
    """The mirror image of a range in the plane ``y = 0`` of its joint frame: a rotation
    ``(w, x, y, z)`` maps to ``(w, -x, y, -z)``, an isometry of rotations."""

    def __init__(self, base: ReferenceRange, name: str, description: str = ""):
        self.base = base
        self.name = name
        self.description = description or f"mirror image of {base.name} (y -> -y)"
        self.axis = base.axis
        self.swing_axis = base.swing_axis

    @staticmethod
    def mirror(q) -> np.ndarray:
        return np.asarray(q, dtype=np.float64) * np.array([1.0, -1.0, 1.0, -1.0])

    def is_valid(self, q):
        return self.base.is_valid(self.mirror(quat.as_unit(q)))

    def distance(self, q):
        return self.base.distance(self.mirror(quat.as_unit(q)))

    def sample(self, n, seed=0):
        return self.mirror(self.base.sample(n, seed))

    def outside(self, n, seed=0, lo_deg=1.0, hi_deg=30.0):
        q, d = self.base.outside(n, seed, lo_deg, hi_deg)
        return self.mirror(q), d

    def angles(self, q):
        s1, s2, ph = self.base.angles(self.mirror(quat.as_unit(q)))
        return s1, s2, ph

    def swing_inside(self, s1, s2):
        return self.base.swing_inside(s1, s2)

    def twist_bounds(self, s1, s2):
        return self.base.twist_bounds(s1, s2)

    def rim(self, t):
        return self.base.rim(t)


def shoulder_range(side: str = "right") -> ReferenceRange:
    """The AAOS shoulder range of the ``"right"`` or ``"left"`` arm."""
    if side == "right":
        return Shoulder()
    if side == "left":
        return Mirrored(Shoulder(), "shoulder_left")
    raise RangeError(f"side must be 'right' or 'left'; got {side!r}")


def reference_ranges() -> list[ReferenceRange]:
    """The ranges ``jointlimit ranges`` compares (the right shoulder stands for both)."""
    return [EllipseNarrowing(), Sinus(), Shoulder()]


# ------------------------------------------------------------------------------ limiters
def map_grid(samples: int) -> int:
    """Grid side for a map of ``samples`` orientations: about 8 per node, 4 to 25."""
    return int(min(25, max(4, round((samples / 8) ** 0.5))))


def fit_map(
    samples: np.ndarray,
    *,
    axis,
    seed: int = 0,
    epochs: int = 1000,
    grid: int | None = None,
    margin_quantile: float | None = None,
    core_share: float | None = None,
) -> SOM:
    """A map trained on valid samples through the recorded-map fit (threshold and
    boundary calibrated on all of them); ``grid`` its side (default :func:`map_grid`);
    ``margin_quantile`` and ``core_share`` its boundary's
    (:func:`~jointlimit.som.boundary.fit_boundary`; None: the defaults)."""
    side = map_grid(len(samples)) if grid is None else _count(grid, "grid")
    poses = PoseSeries(quats=checked_quats(samples))  # (limb_axis=axis: checked there)
    som, _ = fit_recorded_map(
        poses,
        config=SOMConfig(rows=side, cols=side, epochs=epochs, seed=seed),
        holdout=0.0,
        limb_axis=axis,
        margin_quantile=margin_quantile,
        core_share=core_share,
    )
    return som


def map_limiter(som: SOM):
    """The limiter the comparison judges a map by: as ``jointlimit poses`` judges recorded
    poses, correcting onto the boundary's core."""
    return SOMLimiter(som, mode="bisect", twist="zero", onto="core")


def _row(rng_name, name, lim, truth, held, out_q, out_d) -> dict:
    valid_flagged = float(np.mean(~np.asarray(lim.is_valid(held), bool)))
    far = out_d >= 5.0
    outside_flagged = float(np.mean(~np.asarray(lim.is_valid(out_q[far]), bool)))
    fixed = lim.correct(out_q)
    residual = truth.distance(fixed)
    moved = np.rad2deg(quat.geodesic_angle(out_q, fixed))
    ratio = moved[moved > 1e-9] / out_d[moved > 1e-9]
    return {
        "range": rng_name,
        "limiter": name,
        "valid_flagged": valid_flagged,
        "outside_flagged": outside_flagged,
        "balanced_accuracy": 0.5 * (1.0 - valid_flagged + outside_flagged),
        "residual_deg_mean": float(residual.mean()),
        "residual_deg_p95": float(np.quantile(residual, 0.95)),
        "residual_deg_max": float(residual.max()),
        "correction_ratio_mean": float(ratio.mean()) if len(ratio) else float("nan"),
    }


def compare_ranges(
    *,
    samples: int = 5000,
    seed: int = 0,
    held_out: int = 2000,
    outside: int = 2000,
    ranges: list[ReferenceRange] | None = None,
    epochs: int = 1000,
    grid: int | None = None,
    margin_quantile: float | None = None,
    core_share: float | None = None,
    progress=None,
) -> tuple[list[dict], dict]:
    """Rows (:data:`ROW_KEYS`) for each range and limiter, and the fitted objects.

    For each range: ``samples`` valid orientations train the map and fit the circular
    cone and the swing-twist limit (each holding all of them); ``held_out`` other valid
    ones and ``outside`` ones 1-30° outside measure them. The maps are ``grid`` x ``grid``
    (None: :func:`map_grid` of the samples, 25 for 5000), their boundaries fitted with
    ``margin_quantile`` and ``core_share`` (None: the defaults; the trade-off between
    valid poses flagged, the residual and the correction's length).
    ``valid_flagged`` is the share of held-out valid ones a limiter rejects,
    ``outside_flagged`` the share of those 5° or more outside it rejects,
    ``balanced_accuracy`` their mean of hits; the residual is the distance of every
    outside pose, corrected, to the true range; the ratio is the correction's length over
    the exact distance, over the poses the limiter moves.
    """
    samples, held_out, outside = (
        _count(samples, "samples"),
        _count(held_out, "held_out"),
        _count(outside, "outside"),
    )
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or not 0 <= seed < 2**32:
        raise RangeError(f"seed must be an integer in [0, 2**32); got {seed!r}")
    if progress is not None and not callable(progress):
        raise RangeError(f"progress must be callable or None; got {type(progress).__name__}")
    fit_options(core_share=core_share, margin_quantile=margin_quantile)  # before any training
    given = unused_boundary_options(samples, margin_quantile, core_share)
    if given:
        raise RangeError(
            f"{', '.join(given)}: maps of {samples} samples get no learned boundary (it "
            f"needs {BOUNDARY_MIN_FRAMES}), which they calibrate; drop them or give more samples"
        )
    ranges = reference_ranges() if ranges is None else list(ranges)
    for r in ranges:
        if not isinstance(r, ReferenceRange):
            raise RangeError(f"ranges must hold ReferenceRange objects; got {type(r).__name__}")
    rows: list[dict] = []
    fitted: dict = {}
    for k, truth in enumerate(ranges):
        t0 = time.perf_counter()
        s = seed + 1000 * k
        train = truth.sample(samples, seed=s)
        held = truth.sample(held_out, seed=s + 1)
        out_q, out_d = truth.outside(outside, seed=s + 2)
        cone = fit_cone(train, coverage=1.0, axis=truth.axis)
        st = fit_swingtwist(train, coverage=1.0, axis=truth.axis, swing_axis=truth.swing_axis)
        side = map_grid(len(train)) if grid is None else grid
        som = fit_map(
            train,
            axis=truth.axis,
            seed=seed,
            epochs=epochs,
            grid=side,
            margin_quantile=margin_quantile,
            core_share=core_share,
        )
        lims = {"cone": cone, "swingtwist": st, "map": map_limiter(som)}
        for name, lim in lims.items():
            rows.append(_row(truth.name, name, lim, truth, held, out_q, out_d))
        fitted[truth.name] = {"truth": truth, "train": train, "som": som, **lims}
        if progress is not None:
            progress(truth.name, time.perf_counter() - t0)
    return rows, fitted


# ------------------------------------------------------------------------------ outputs
_COLUMNS = [
    ("range", "range"),
    ("limiter", "limiter"),
    ("valid_flagged", "valid flagged"),
    ("outside_flagged", "5°+ outside flagged"),
    ("balanced_accuracy", "balanced acc."),
    ("residual_deg_mean", "residual mean °"),
    ("residual_deg_p95", "residual p95 °"),
    ("residual_deg_max", "residual max °"),
    ("correction_ratio_mean", "correction / exact"),
]


def _cell(v) -> str:
    """A table cell: ``-`` for a figure with nothing to measure (no pose moved: NaN,
    ``null`` in ``ranges.json``, empty in ``ranges.csv``)."""
    if isinstance(v, float):
        return "-" if not math.isfinite(v) else f"{v:.3f}"
    return str(v)


def markdown_table(rows: list[dict]) -> str:
    head = "| " + " | ".join(c[1] for c in _COLUMNS) + " |"
    sep = "|" + "|".join("---" for _ in _COLUMNS) + "|"
    body = ["| " + " | ".join(_cell(r[k]) for k, _ in _COLUMNS) + " |" for r in rows]
    return "\n".join([head, sep, *body]) + "\n"


#: The tables :func:`write_ranges` writes, in order (one PNG per range besides).
TABLES = ("ranges.json", "ranges.md", "ranges.csv", "meta.json")


def range_png(name: str) -> str:
    """The file name of range ``name``'s picture."""
    return f"range_{name}.png"


def output_names(plots: bool = True) -> list[str]:
    """Every file :func:`write_ranges` writes for the :func:`reference_ranges`."""
    return list(TABLES) + ([range_png(r.name) for r in reference_ranges()] if plots else [])


def write_ranges(out, rows: list[dict], fitted: dict, meta: dict, *, plots: bool = True):
    """Write ``ranges.json``, ``ranges.md``, ``ranges.csv``, ``meta.json`` and one PNG per
    range into ``out``; return the paths."""
    out = Path(out)
    paths = [out / name for name in TABLES]
    with atomic_output(paths[0], "w") as f:
        f.write(json.dumps(json_ready(rows), indent=2, allow_nan=False) + "\n")
    with atomic_output(paths[1], "w") as f:
        f.write(markdown_table(rows))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(ROW_KEYS), lineterminator="\n")
    w.writeheader()
    w.writerows([{k: ("" if v is None else v) for k, v in r.items()} for r in json_ready(rows)])
    with atomic_output(paths[2], "w") as f:
        f.write(buf.getvalue())
    with atomic_output(paths[3], "w") as f:
        f.write(json.dumps(json_ready(meta), indent=2, allow_nan=False) + "\n")
    for name, fit in fitted.items():
        p = out / range_png(name)
        if plots:
            plot_range(fit, p)
            paths.append(p)
        else:  # an earlier run's picture is not this run's
            retire_output(p)
    return paths


def plot_range(fit: dict, path) -> None:
    """Two panels in the swing-vector plane (degrees; the distance from the centre is the
    limb's swing angle, as in ``jointlimit plot``'s azimuthal view): the true reach, the
    fitted cone and swing-twist ellipse, the map's nodes and the swing vectors it accepts
    at some twist; and along ``sigma2 = 0``, the twist ranges against ``sigma1``."""
    from ..plot import pyplot, save_figure

    plt = pyplot()

    truth: ReferenceRange = fit["truth"]
    st = fit["swingtwist"]
    cone = fit["cone"]
    lim = fit["map"]
    r = min(math.degrees(truth.reach()) * 1.15, 180.0)
    g = np.linspace(-r, r, 81)
    G1, G2 = np.meshgrid(g, g)
    s1, s2 = np.radians(G1), np.radians(G2)
    inside = truth.swing_inside(s1, s2) & (np.hypot(s1, s2) <= math.pi)
    twists = np.radians(np.linspace(-180.0, 180.0, 13))
    acc = np.zeros(G1.shape, dtype=bool)
    for ph in twists:
        q = _frame_quats(truth, s1, s2, np.full(s1.shape, ph))
        acc |= np.asarray(lim.is_valid(q.reshape(-1, 4))).reshape(G1.shape)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 5))
    ax1.contourf(G1, G2, inside.astype(float), levels=[0.5, 1.5], colors=["#cfe3f5"])
    ax1.contour(G1, G2, inside.astype(float), levels=[0.5], colors=["#1f5fa0"])
    ax1.contour(G1, G2, acc.astype(float), levels=[0.5], colors=["#c03020"], linestyles="--")
    n1, n2, _ = truth.angles(lim.som.weights / np.linalg.norm(lim.som.weights, axis=1)[:, None])
    ax1.plot(np.degrees(n1), np.degrees(n2), ".", ms=2, color="#c03020", alpha=0.6)
    t = np.linspace(0, 2 * np.pi, 361)
    h = cone.half_angle_deg
    ax1.plot(h * np.cos(t), h * np.sin(t), color="#505050", lw=1.2)
    # the fitted ellipse, in the range's swing-vector basis
    e1r = np.asarray(st.frame[0])
    e1, e2, _ = truth.frame
    c, s = float(e1r @ e1), float(e1r @ e2)
    a, b = st.swing_deg
    ex, ey = a * np.cos(t), b * np.sin(t)
    ax1.plot(c * ex - s * ey, s * ex + c * ey, color="#2a9d4a", lw=1.2)
    ax1.set_aspect("equal")
    ax1.set_xlim(-r, r)
    ax1.set_ylim(-r, r)
    ax1.set_xlabel("swing about e1 (deg)")
    ax1.set_ylabel("swing about e2 (deg)")
    ax1.set_title(f"{truth.name}: reach (blue), map (red), cone (grey), swing-twist (green)")
    ax1.title.set_fontsize(8)
    # twist against sigma1 along sigma2 = 0
    T1, P = np.meshgrid(g, np.linspace(-180, 180, 91))
    z = np.zeros_like(T1)
    qq = _frame_quats(truth, np.radians(T1), z, np.radians(P))
    true_in = truth.is_valid(qq.reshape(-1, 4)).reshape(T1.shape)
    map_in = np.asarray(lim.is_valid(qq.reshape(-1, 4))).reshape(T1.shape)
    st_in = st.is_valid(qq.reshape(-1, 4)).reshape(T1.shape)
    ax2.contourf(T1, P, true_in.astype(float), levels=[0.5, 1.5], colors=["#cfe3f5"])
    ax2.contour(T1, P, true_in.astype(float), levels=[0.5], colors=["#1f5fa0"])
    ax2.contour(T1, P, map_in.astype(float), levels=[0.5], colors=["#c03020"], linestyles="--")
    ax2.contour(T1, P, st_in.astype(float), levels=[0.5], colors=["#2a9d4a"])
    ax2.set_xlabel("swing about e1 (deg), swing about e2 = 0")
    ax2.set_ylabel("twist (deg)")
    ax2.set_title("twist range along a swing axis")
    fig.tight_layout()
    save_figure(fig, path, dpi=110)


def _frame_quats(truth: ReferenceRange, s1, s2, ph) -> np.ndarray:
    q = from_swing_twist_angles(s1, s2, ph, truth.axis, truth.swing_axis)
    if isinstance(truth, Mirrored):
        q = Mirrored.mirror(q)
    return q


# --------------------------------------------------------------------- the shoulder maps
SHOULDER_SAMPLES = 5000
SHOULDER_SEED = 0


def make_shoulder_maps(out, *, samples: int = SHOULDER_SAMPLES, seed: int = SHOULDER_SEED):
    """Train the right shoulder's map on ``samples`` valid orientations of the AAOS range
    and write it, with its mirror image for the left shoulder, to
    ``out/shoulder_right.npz`` and ``out/shoulder_left.npz``; return the paths.

    The left map is the right one's nodes mirrored (``(w, x, y, z) -> (w, -x, y, -z)``),
    so the two are exact mirror images with the same threshold; a learned boundary is
    fitted again to the mirrored nodes and samples.
    """
    truth = Shoulder()
    train = truth.sample(_count(samples, "samples"), seed=seed)
    som = fit_map(train, axis=truth.axis, seed=seed)
    src = {
        "kind": "recorded",
        "file": "",
        "joint": "shoulder_right",
        "frames": len(train),
        "train_frames": len(train),
        "holdout": 0.0,
        "threshold_quantile": 1.0,
        "limb_axis": list(truth.axis),
        "range": "AAOS shoulder (jointlimit.experiments.ranges.Shoulder)",
        "side": "right",
        "seed": seed,
        "command": f"jointlimit ranges --make-shoulder-maps DIR --samples {samples} --seed {seed}",
    }
    right = som.replace(source=src)
    left_w = Mirrored.mirror(som.weights)
    changes = {}
    if getattr(som, "boundary", None) is not None:
        # the learned boundary of the mirrored nodes over the mirrored samples (built as
        # the right map's was)
        from ..som.boundary import fit_boundary

        changes["boundary"] = fit_boundary(left_w, Mirrored.mirror(train), margin_deg=None)
    left = som.replace(
        weights=left_w,
        source={**src, "joint": "shoulder_left", "side": "left (mirror of the right map)"},
        **changes,
    )
    out = Path(out)
    return [save_map(right, out / "shoulder_right.npz"), save_map(left, out / "shoulder_left.npz")]


def fit_summary(fitted: dict) -> dict:
    """The fitted shapes' parameters, for ``meta.json``."""
    out = {}
    for name, f in fitted.items():
        st = f["swingtwist"]
        out[name] = {
            "cone_half_angle_deg": f["cone"].half_angle_deg,
            "swingtwist_swing_deg": list(st.swing_deg),
            "swingtwist_twist_deg": list(st.twist_deg),
            "swingtwist_swing_axis": list(st.swing_axis),
            "map_grid": [f["som"].rows, f["som"].cols],
            "map_threshold": f["som"].threshold,
            # None: no learned boundary (too few samples, or too sparse a cover), the map
            # judged by its threshold alone
            "map_boundary_margin_deg": (
                None if f["som"].boundary is None else f["som"].boundary.margin_deg
            ),
        }
    return out
