"""Compiled (numba) per-step correction: :meth:`JointLimits.apply` for one simulation.

:func:`apply_kernel` does, for every governed joint of one ``MjData``, what the Python
path of :meth:`jointlimit.runtime.attach.JointLimits.apply` does, with the same formulas in the
same order, reading and writing ``data.qpos`` / ``data.qvel`` in place:

* the normalisation and finite checks of ``attach._checked_joint_quat`` (an error code
  instead of an exception; the Python wrapper raises the same :class:`JointLimitError`);
* the frame change of :mod:`jointlimit.geometry.frames` (``q_map = P* q A`` and back
  ``q = P q_map A*``) and :meth:`JointLimit.correct_one`'s hemisphere rule;
* :func:`jointlimit.geometry.cone.cone_project_floats` (both twist modes, ``tol_deg``);
* :meth:`SOMLimiter._correct_one` / ``_correct_free_one`` (modes target / threshold /
  bisect, the exact candidate pruning of the bisection, twist zero and free), through
  :mod:`jointlimit.som.correct`'s plain-float functions compiled as they are, with
  :func:`output.answer_one`, whose :func:`output.combine_one` (every method and
  variant) is compiled as it is;
  for a map with a learned boundary, :mod:`jointlimit.som.boundary`'s plain-float
  ``piece_holds`` and ``correct_among`` (``correct_to_boundary`` given the candidates
  the kernel's own scans list, the same ones in the same order) compiled as they are;
* :func:`jointlimit.geometry.frames.clip_velocity_floats`.

The geometry's plain-float functions (the sign rule, swing-twist, the frame change, the
cone's projection, the velocity clip) are compiled as they are, not copied: the Python
per-step path runs the very same source. The limiters' numbers come from the limiter
protocol alone (``kind``, ``engine_params()``: :mod:`jointlimit.som.limiter`) and the
joints' :class:`~jointlimit.geometry.frames.JointFrame`.

All joints are checked and corrected first, and only then written, so an error leaves
``qpos`` and ``qvel`` untouched; a joint the limiter leaves alone is never written.

Every parameter lives in four arrays built once by :func:`pack`; a call from Python
passes only their :func:`descriptor` (addresses and sizes) and the state's addresses to
:func:`apply_ptrs`, because numba checks the type of every array argument at each call
and that matters at ~4 us per physics step:

``ipar`` (int64)
    ``[nj, clip_velocity]``, then one block of ``NI`` ints per joint (the ``I_*``
    offsets; a map's first row in the tables below and its node count).
``fpar`` (float64)
    one block of ``NF`` floats per joint (the ``F_*`` offsets).
``wts`` (float64, ``(N, WROW)``) and ``nbs`` (int64, ``(N, 8 + BALL)``)
    every map's weight rows ``(w, x, y, z, |w|^2, ball radius)`` followed by the node's
    row of the learned boundary's table (columns ``W_B:``, zeros without one), and its
    grid-neighbour and nearest-node tables (local indices), stacked: memory linear in
    the nodes (the nearest-node lists are built a block of rows at a time). (Slicing
    rows of 2-D tables is cheap in numba; reshaping a flat parameter array per call
    measured ~100 ns.)

All four are read-only in the kernels. What changes from call to call lives in a per-
simulation ``state`` (int64, ``SI`` per joint, from :func:`new_state`): the pending
write's flag and the *hint*, the map node that last showed the joint valid. A valid
orientation only needs some node within the threshold, so checking the hint and its
grid neighbours first answers most steps with nine distances instead of a scan of the
map; when that fails the full scan runs, and the decision is the same as without the
hint, bit for bit (the threshold test is monotonic in the rounding). For an orientation
outside, the winner lies within twice the hint's distance of the hint, so when that
radius fits inside the hint's list of ``BALL`` nearest nodes only those are scanned
(exact, by the triangle inequality; so is the bisection's candidate set); where it
does not, the same holds around the node of the hint's list nearest the orientation,
whose own list is scanned when its radius allows. With a
learned boundary the hint is the piece that last held the joint: its piece and its grid
neighbours' are tried first, then the winner's, then the pieces in the winner's piece
list (every piece that can come near an orientation that close to the node; every piece
of the map where the orientation is not that close): the same decision and correction
either way. ``scratch``
(float64, ``SF`` per joint) holds the pending writes.

:func:`apply_batch_kernel` gives every simulation its own ``state`` and ``scratch``
rows, and writes nothing unless every simulation passed its checks.

The kernels compile lazily on the first call and numba caches the machine code on disk
(``cache=True``: in ``__pycache__/numba-<key>`` beside this module, or under
``NUMBA_CACHE_DIR`` / numba's user-wide cache directory when that is not writable), so
only the first process pays the ~10 s: later ones load the kernels in ~0.2 s. The key
(:mod:`jointlimit.runtime.jitcache`) hashes this module and every package module it
imports, so an edit to a plain-float formula compiled here recompiles the kernels.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic, register_jitable

from ..geometry import cone as cone_geometry
from ..geometry import frames
from ..geometry import quaternion as quat
from ..geometry import swingtwist as st_geometry
from ..som import boundary as som_boundary
from ..som import correct as som_correct
from ..som import output as som_output
from ..som.limiter import SOM_MODES
from ..som.output import GEOMETRIC_VARIANTS, METHODS
from . import jitcache
from .status import ERR_NONFINITE_OUT, ERR_NONFINITE_Q, ERR_NONFINITE_W, ERR_ZERO_Q, MAX_RATE

jitcache.install()  # before the first cache=True below: stamps keyed on every source

__all__ = [
    "ERROR_CODES",
    "apply_batch_kernel",
    "apply_kernel",
    "apply_ptrs",
    "descriptor",
    "new_state",
    "pack",
    "supported",
    "KINDS",
]

# Error codes returned (encoded as -(8 * joint + code)) by apply_kernel: the engines'
# one table (runtime/status.py), of which the kernels report these four.
ERROR_CODES = (ERR_NONFINITE_Q, ERR_ZERO_Q, ERR_NONFINITE_OUT, ERR_NONFINITE_W)

#: The limiter kinds (the limiter protocol's ``kind``) these kernels run.
KINDS: tuple[str, ...] = ("cone", "som", "swingtwist")
KIND_CONE, KIND_SOM, KIND_ST = (KINDS.index(k) for k in KINDS)
# The ids of named choices are their index in the public tuples (as engine_params gives).
MODE_TARGET, MODE_THRESHOLD, MODE_BISECT = (SOM_MODES.index(m) for m in SOM_MODES)
METHOD_DISCRETE, METHOD_AVERAGE, METHOD_WEIGHTED, METHOD_GEOMETRIC = (
    METHODS.index(m) for m in ("discrete", "average", "weighted", "geometric")
)
GEOM_TOPOLOGICAL, GEOM_BOUNDED, GEOM_PROJECTION = (
    GEOMETRIC_VARIANTS.index(g) for g in ("topological", "bounded", "projection")
)

# ipar: header, then per-joint blocks
HEADER = 2
I_QADR, I_VADR, I_KIND, I_IDENT, I_HOLDS, I_FREE = 0, 1, 2, 3, 4, 5
I_MODE, I_METHOD, I_NNODES, I_LITERAL, I_GEOM, I_NORMALIZE = 6, 7, 8, 9, 10, 11
I_WOFF, I_K, I_COLS = 12, 13, 14  # I_COLS: the map's grid columns (0: no grid)
I_STEPS = 15  # the bisection's halvings
I_BND = 16  # 1: the map judges by its learned boundary (columns W_B: of its weight rows)
NI = 17
# fpar: per-joint blocks
F_P, F_A, F_L, F_N, F_AXIS = 0, 4, 8, 11, 14
F_HALF, F_COS, F_SIN, F_TOL, F_THR2 = 17, 18, 19, 20, 21
# the swing-twist limit: its swing axes, half-angles and twist range (F_AXIS, F_TOL shared)
F_E1, F_E2, F_SA, F_SB, F_LO, F_HI = 22, 25, 28, 29, 30, 31
NF = 32
#: ``ipar[1]``: velocities left alone (0), checked and clipped in the joint's own rates
#: (:func:`frames.clip_velocity_floats`, the batch kernel's), or only checked
#: (:data:`CLIP_CHECK`: a single ``MjData``'s call, whose caller then projects them in
#: the mass matrix, :func:`jointlimit.runtime.hinge_kernels.apply_balls_ptrs`).
CLIP_LOCAL, CLIP_CHECK = 1, 2
# state (int64, per simulation): per joint [moved, hint]
S_MOVED, S_HINT = 0, 1
SI = 2
# scratch (float64, per simulation): per joint the pending write [q (4), omega (3)]
S_OUT, S_WOUT = 0, 4
SF = 7
# weights row: w, x, y, z, squared norm, ball radius (see BALL), then the node's row of
# the learned boundary's table (som.boundary; zeros for a map without one), then its
# piece list: a radius and up to PIECES pieces, in index order, -1 padded (see
# som.boundary.piece_lists; zeros without a boundary)
W_R = 5
W_B = 6
W_L = W_B + som_boundary.ROW
PIECES = som_boundary.PIECES
WROW = W_L + 1 + PIECES
# nbs row: 8 grid neighbours, then the BALL nearest nodes (the node itself among them):
# every node nearer than the row's ball radius (the distance of the nearest node left
# out) is in the list, so a winner search around a nearby node can stop there, exactly.
NB_BALL = 8
BALL = 40


def engine_kind(limiter) -> str | None:
    """The limiter's ``kind`` (the limiter protocol of :mod:`jointlimit.som.limiter`)
    where its own class (or the object itself) declares one, else None. An inherited
    kind does not count: a subclass may change ``correct``, so it opts in by declaring
    ``kind`` again."""
    if "kind" in vars(type(limiter)) or "kind" in getattr(limiter, "__dict__", {}):
        kind = getattr(limiter, "kind", None)
        return kind if isinstance(kind, str) else None
    return None


def supported(limiter) -> bool:
    """True if :func:`apply_kernel` runs this limiter: a declared :data:`KINDS` kind and
    an ``engine_params()`` method."""
    return engine_kind(limiter) in KINDS and callable(getattr(limiter, "engine_params", None))


def pack(joints, qadr, vadr, clip_velocity: bool) -> tuple[np.ndarray, ...]:
    """``(fpar, ipar, wts, nbs)`` for :func:`apply_kernel` from :class:`JointLimit`
    objects and their ``qpos`` / ``qvel`` addresses: the parameter blocks, then every
    map's weight rows ``(w, x, y, z, |w|^2, ball radius)`` stacked in ``wts (N, WROW)``
    and its grid neighbours and nearest nodes (local indices) in ``nbs (N, 8 + BALL)``.
    Limiter parameters are read once, here.
    """
    nj = len(joints)
    for jl in joints:
        if not supported(jl.limiter):
            raise ValueError(
                f"joint {jl.joint!r}: the kernels run limiters of kind {KINDS} only; "
                f"got {type(jl.limiter).__name__} (kind {engine_kind(jl.limiter)!r})"
            )
    params = [jl.limiter.engine_params() for jl in joints]
    maps: dict[int, tuple[int, int]] = {}  # id(limiter) -> (first row, K)
    weights, tables = [], []
    nrows = 0
    for jl, prm in zip(joints, params, strict=True):
        lim = jl.limiter
        if lim.kind == "som" and id(lim) not in maps:
            w = np.asarray(prm.weights, dtype=np.float64)
            k = len(w)
            rows = np.zeros((k, WROW))
            if prm.boundary is not None:
                rows[:, W_B:W_L] = prm.boundary
                rows[:, W_L], rows[:, W_L + 1 :] = som_boundary.piece_lists(
                    np.asarray(prm.boundary)
                )
            rows[:, :4] = w
            rows[:, 4] = prm.sq_norms
            ball, rows[:, W_R] = _balls(w)
            nb = np.concatenate([np.asarray(prm.neighbours, dtype=np.int64), ball], axis=1)
            maps[id(lim)] = (nrows, k)
            weights.append(rows)
            tables.append(nb)
            nrows += k
    wts = np.concatenate(weights) if weights else np.zeros((0, WROW))
    nbs = np.concatenate(tables) if tables else np.zeros((0, NB_BALL + BALL), dtype=np.int64)
    fsize, isize = nj * NF, HEADER + nj * NI
    fpar = np.zeros(fsize)
    ipar = np.zeros(isize, dtype=np.int64)
    ipar[0], ipar[1] = nj, int(bool(clip_velocity))
    for j, (jl, prm) in enumerate(zip(joints, params, strict=True)):
        frame = jl.frame
        ib, fb = HEADER + j * NI, j * NF
        ipar[ib + I_QADR], ipar[ib + I_VADR] = qadr[j], vadr[j]
        ipar[ib + I_IDENT] = int(frame.is_identity)
        ipar[ib + I_HOLDS] = int(jl.holds_twist)
        ipar[ib + I_FREE] = int(prm.free_twist)
        fpar[fb + F_P : fb + F_P + 4] = frame.offset_floats
        fpar[fb + F_A : fb + F_A + 4] = frame.arc_floats
        fpar[fb + F_L : fb + F_L + 3] = frame.limb_floats
        fpar[fb + F_N : fb + F_N + 3] = frame.neutral_direction_floats
        fpar[fb + F_AXIS : fb + F_AXIS + 3] = prm.axis
        if jl.limiter.kind == "cone":
            ipar[ib + I_KIND] = KIND_CONE
            fpar[fb + F_HALF] = prm.half_angle
            fpar[fb + F_COS], fpar[fb + F_SIN] = prm.cos_half, prm.sin_half
            fpar[fb + F_TOL] = prm.tol_deg
        elif jl.limiter.kind == "swingtwist":
            ipar[ib + I_KIND] = KIND_ST
            fpar[fb + F_E1 : fb + F_E1 + 3] = prm.basis[0]
            fpar[fb + F_E2 : fb + F_E2 + 3] = prm.basis[1]
            fpar[fb + F_SA], fpar[fb + F_SB] = prm.swing_a, prm.swing_b
            fpar[fb + F_LO], fpar[fb + F_HI] = prm.twist_lo, prm.twist_hi
            fpar[fb + F_TOL] = prm.tol_deg
        else:
            ipar[ib + I_KIND] = KIND_SOM
            ipar[ib + I_MODE] = prm.mode_id
            ipar[ib + I_METHOD] = prm.method_id
            ipar[ib + I_NNODES] = prm.n_nodes
            ipar[ib + I_LITERAL] = int(prm.literal)
            ipar[ib + I_GEOM] = prm.geometric_id
            ipar[ib + I_NORMALIZE] = int(prm.normalize)
            ipar[ib + I_WOFF], ipar[ib + I_K] = maps[id(jl.limiter)]
            ipar[ib + I_COLS] = prm.cols
            ipar[ib + I_STEPS] = prm.bisect_steps
            ipar[ib + I_BND] = int(prm.boundary is not None)
            if prm.threshold is not None:
                fpar[fb + F_THR2] = prm.threshold * prm.threshold
    return fpar, ipar, np.ascontiguousarray(wts), np.ascontiguousarray(nbs)


_BALL_CHUNK = 1 << 20  # distances computed at once by _balls (8 MiB)


def _balls(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(ball (K, BALL), radius (K,))``: each node's BALL nearest nodes, in no particular
    order (-1 padded when the map is smaller), and the distance of the nearest node not
    listed (inf if none), less a margin far above rounding."""
    k = len(w)
    ball = np.full((k, BALL), -1, dtype=np.int64)
    if k <= BALL:
        ball[:, :k] = np.arange(k)
        return ball, np.full(k, np.inf)
    radius = np.empty(k)
    step = max(1, _BALL_CHUNK // k)  # rows at a time: memory O(K * chunk), not O(K^2)
    for r0 in range(0, k, step):
        r1 = min(k, r0 + step)
        d2 = np.zeros((r1 - r0, k))
        for c in range(w.shape[1]):  # component by component: no (n, K, 4) temporary
            diff = w[r0:r1, None, c] - w[None, :, c]
            d2 += diff * diff
        dist = np.sqrt(d2)
        part = np.argpartition(dist, BALL, axis=1)  # the BALL nearest, then the next one
        ball[r0:r1] = part[:, :BALL]
        radius[r0:r1] = np.take_along_axis(dist, part[:, BALL : BALL + 1], axis=1)[:, 0]
    return ball, radius - 1e-9


def new_state(ipar: np.ndarray, nsim: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """``(state, scratch)`` for ``nsim`` simulations, a row each; hints start unset
    (-1)."""
    nj = int(ipar[0])
    state = np.zeros((nsim, nj * SI), dtype=np.int64)
    state[:, S_HINT::SI] = -1
    scratch = np.zeros((nsim, nj * SF))
    return state, scratch


# ------------------------------------------------------------------ quaternion helpers
# The plain-float formulas of jointlimit.geometry compiled as they are (one copy of each):
# registered so that numba compiles a call to them inside a kernel, plus flat-argument
# wrappers for the kernels' unpacked floats.
for _fn in (
    quat.flips_floats,
    quat.canonical_floats,
    quat.mul_floats,
    quat.rotate_floats,
    quat.swing_twist_floats,
    frames.to_map_floats,
    frames.from_map_floats,
    frames.rate_axes_floats,
    frames.clip_velocity_floats,
    cone_geometry.cone_project_floats,
    som_boundary.side,
    som_boundary.piece_holds,
    som_boundary.holding_piece,
    som_boundary.near_pieces,
    som_boundary.can_beat,
    som_boundary._facet_span,
    som_boundary._ball_span,
    som_boundary._signed_span,
    som_boundary.chord_span,
    som_boundary._arc_limit,
    som_boundary._arc_point,
    som_boundary.arc_entry,
    som_boundary._cut,
    som_boundary._sine,
    som_boundary._chord_floor,
    som_boundary._sq,
    som_boundary._node_chord,
    som_boundary._self_held_node,
    som_boundary.project_piece,
    som_boundary._project_from,
    som_boundary.correct_outside,
    som_boundary.correct_among,
    som_boundary.project_among,
    som_boundary.correct_to_boundary,
    st_geometry.twist_best,
    st_geometry.rim_pq,
    st_geometry.interior_candidate,
    st_geometry.compose_local,
    st_geometry.inside_local,
    st_geometry.rim_slope,
    st_geometry.refine_rim_floats,
    st_geometry.nearest_floats,
    st_geometry.project_floats,
    som_correct.hinted_valid,
    som_correct.chord,
    som_correct.bisect_reach,
    som_correct.select_near,
    som_correct.arc_point,
    som_correct.bisect_arc,
    som_correct.toward,
    som_correct.rejoin_twist,
    som_correct.winner_direction,
    som_correct.reaches_sphere,
    som_correct.fallback_node,
    som_correct.answer_end,
):
    register_jitable(_fn)
# the map's per-node distance, inlined into the scans (a call per node costs ~3x)
for _fn in (som_correct.node_dot, som_correct.node_v, som_correct.node_d2, som_correct.within):
    register_jitable(inline="always")(_fn)


@numba.njit(cache=True, inline="always")
def _mul(aw, ax, ay, az, bw, bx, by, bz):
    """quaternion.mul_floats"""
    return quat.mul_floats((aw, ax, ay, az), (bw, bx, by, bz))


@numba.njit(cache=True, inline="always")
def _rotate(w, x, y, z, vx, vy, vz):
    """quaternion.rotate_floats"""
    return quat.rotate_floats((w, x, y, z), (vx, vy, vz))


@numba.njit(cache=True, inline="always")
def _negative_key(w, x, y, z):
    """quaternion.flips_floats: True where quaternion.canonical flips the sign."""
    return quat.flips_floats((w, x, y, z))


@numba.njit(cache=True)
def _swing_twist(w, x, y, z, ax, ay, az):
    """quaternion.swing_twist_floats: ``(swing, twist)`` flat, both canonical."""
    s, t = quat.swing_twist_floats((w, x, y, z), (ax, ay, az))
    return s[0], s[1], s[2], s[3], t[0], t[1], t[2], t[3]


# ------------------------------------------------------------------------- the cone
@numba.njit(cache=True)
def _cone_project(w0, x0, y0, z0, ax, ay, az, free, h, ch, sh, tol):
    """cone.cone_project_floats: ``(moved, w, x, y, z)``; moved False means "valid,
    leave the input alone"."""
    moved, out = cone_geometry.cone_project_floats(
        (w0, x0, y0, z0), (ax, ay, az), free, h, ch, sh, tol
    )
    return moved, out[0], out[1], out[2], out[3]


# ------------------------------------------------------------- the swing-twist limit
@numba.njit(cache=True)
def _swingtwist_project(w0, x0, y0, z0, fpar, fb):
    """swingtwist.project_floats: ``(moved, w, x, y, z)``."""
    moved, out = st_geometry.project_floats(
        (w0, x0, y0, z0),
        (fpar[fb + F_E1], fpar[fb + F_E1 + 1], fpar[fb + F_E1 + 2]),
        (fpar[fb + F_E2], fpar[fb + F_E2 + 1], fpar[fb + F_E2 + 2]),
        (fpar[fb + F_AXIS], fpar[fb + F_AXIS + 1], fpar[fb + F_AXIS + 2]),
        fpar[fb + F_SA],
        fpar[fb + F_SB],
        fpar[fb + F_LO],
        fpar[fb + F_HI],
        fpar[fb + F_TOL],
    )
    return moved, out[0], out[1], out[2], out[3]


# -------------------------------------------------------------------------- the maps
@numba.njit(cache=True)
def _smallest(vals, k):
    """output._smallest for one row: indices of the ``k`` smallest values, smallest
    first (ties: lower index first)."""
    n = len(vals)
    k = min(k, n)
    idx = np.empty(k, dtype=np.int64)
    m = 0
    for i in range(n):
        v = vals[i]
        if m < k:
            pos = m
            m += 1
        elif v < vals[idx[k - 1]]:
            pos = k - 1
        else:
            continue
        while pos > 0 and v < vals[idx[pos - 1]]:
            idx[pos] = idx[pos - 1]
            pos -= 1
        idx[pos] = i
    return idx


_combine = numba.njit(cache=True)(som_output.combine_one)


@numba.njit(cache=True, inline="always")
def _wdot(wt, i, a0, a1, a2, a3):
    """som.correct.node_dot: ``w_i . a`` for weight row ``i``."""
    return som_correct.node_dot(wt, i, a0, a1, a2, a3)


@numba.njit(cache=True)
def _answer(wt, nb, x, v, cand, m, vmin, method, n_nodes, literal, geom, normalize):
    """output.answer_one: the map's answer for one canonical unit ``x``, given
    ``v[i] = |w_i|^2 - 2 w_i.x`` for the nodes ``cand[:m]`` and its minimum ``vmin``
    (from the winner scan). ``cand[:m]`` holds every node that can be the winner; the
    methods that rank more nodes than the winner's grid neighbours need all of them.
    ``wt (K, WROW)`` weight rows with squared norms, ``nb (K, 8 + BALL)`` tables."""
    xx = x[0] * x[0] + x[1] * x[1] + x[2] * x[2] + x[3] * x[3]
    n = 0 if method == METHOD_DISCRETE else n_nodes
    if n == 0 or (method == METHOD_GEOMETRIC and geom == GEOM_TOPOLOGICAL):
        # np.argmin of d2 = max(v + xx, 0), without the array: d2 is monotonic in v, so
        # its minimum is max(vmin + xx, 0), and the lowest index reaching it is the
        # argmin (rounding can tie nodes that v tells apart; argmin takes the first)
        dbest = max(vmin + xx, 0.0)
        c0 = -1
        for jj in range(m):
            i = cand[jj]
            if (c0 < 0 or i < c0) and max(v[i] + xx, 0.0) == dbest:
                c0 = i
        c0 = max(c0, 0)
        if n == 0:
            nodes = wt[c0 : c0 + 1, :4].copy()
            d = np.array([math.sqrt(dbest)])
            return _combine(nodes, d, x, method, literal, geom, normalize)
        dc = np.empty(8)
        for i in range(8):
            c = nb[c0, i]
            dc[i] = (
                np.inf
                if c < 0
                else max(wt[c, 4] - 2.0 * _wdot(wt, c, x[0], x[1], x[2], x[3]) + xx, 0.0)
            )
        pick = _smallest(dc, n)
        mm = len(pick) + 1
        nodes = np.empty((mm, 4))
        d = np.empty(mm)
        nodes[0] = wt[c0, :4]
        d[0] = math.sqrt(dbest)
        for i in range(mm - 1):
            c = nb[c0, pick[i]]
            nodes[i + 1] = wt[c0 if c < 0 else c, :4]
            d[i + 1] = math.sqrt(dc[pick[i]]) if c >= 0 else d[0]
        return _combine(nodes, d, x, method, literal, geom, normalize)
    k = wt.shape[0]
    d2 = np.empty(k)
    for i in range(k):
        d2[i] = max(v[i] + xx, 0.0)
    idx = _smallest(d2, n + 1)
    mm = len(idx)
    nodes = np.empty((mm, 4))
    d = np.empty(mm)
    for i in range(mm):
        nodes[i] = wt[idx[i], :4]
        d[i] = math.sqrt(d2[idx[i]])
    return _combine(nodes, d, x, method, literal, geom, normalize)


@numba.njit(cache=True, inline="always")
def _winner_scan(wt, nb, hint, method, geom, xw, xx, xy, xz, v, cand):
    """The winner of the unit ``x``: ``(m, best, win, local, dh, centre)``, having
    written ``v[i] = som.correct.node_v`` for the scanned nodes ``cand[:m]`` (``best``:
    the least ``v``, ``win``: its lowest node). ``v`` serves the winner, the answer and
    the pruning. Around a node ``h`` at distance ``dh`` from ``x`` the winner is within
    ``dh`` of ``x``, so within ``2 dh`` of ``h``: where that is inside ``h``'s ball
    (``local``), the ball's nodes are all the scan needs (exact), for the methods that
    rank only the winner and its grid neighbours; else every node is scanned. ``h``
    (``centre``) is the hint, or else the node of the hint's ball nearest ``x`` where
    that one's ball is wide enough (a learned boundary's hint, the piece that last held
    the input, often lies farther from it than its ball allows)."""
    k = wt.shape[0]
    local = False
    dh = 0.0
    centre = hint
    if 0 <= hint < k and (
        method == METHOD_DISCRETE or (method == METHOD_GEOMETRIC and geom == GEOM_TOPOLOGICAL)
    ):
        dh = math.sqrt(som_correct.node_d2(som_correct.node_v(wt, hint, xw, xx, xy, xz)))
        local = 2.0 * dh < wt[hint, W_R]
        if not local:
            vn = np.inf
            for jj in range(BALL):
                i = nb[hint, NB_BALL + jj]
                if i < 0:
                    break
                vi = som_correct.node_v(wt, i, xw, xx, xy, xz)
                if vi < vn:
                    vn, centre = vi, i
            dh = math.sqrt(som_correct.node_d2(vn))
            local = 2.0 * dh < wt[centre, W_R]
    m = 0
    if local:
        for jj in range(BALL):
            i = nb[centre, NB_BALL + jj]
            if i < 0:
                break
            v[i] = som_correct.node_v(wt, i, xw, xx, xy, xz)
            cand[m] = i
            m += 1
    else:
        for i in range(k):
            v[i] = som_correct.node_v(wt, i, xw, xx, xy, xz)
            cand[i] = i
        m = k
    best, win = np.inf, 0
    for jj in range(m):
        i = cand[jj]
        if v[i] < best or (v[i] == best and i < win):
            best, win = v[i], i
    return m, best, win, local, dh, centre


@numba.njit(cache=True)
def _som_correct(
    qw,
    qx,
    qy,
    qz,
    wt,
    nb,
    mode,
    thr2,
    method,
    n_nodes,
    literal,
    geom,
    normalize,
    hint,
    steps,
    bnd,
):
    """SOMLimiter._correct_one for one unit quaternion: ``(moved, w, x, y, z, hint)``;
    moved False means "valid, leave the input alone". ``hint`` is a node to try first
    (-1: none); the returned one is the node that showed validity, or the winner.
    ``bnd``: judge by the learned boundary (columns ``W_B:`` of ``wt``); the hint is then
    the piece that last held the input."""
    if qw > 0.0 or not _negative_key(qw, qx, qy, qz):
        xw, xx, xy, xz = qw, qx, qy, qz
    else:
        xw, xx, xy, xz = -qw, -qx, -qy, -qz
    if bnd:
        return _bnd_correct(
            qw,
            qx,
            qy,
            qz,
            xw,
            xx,
            xy,
            xz,
            wt,
            nb,
            mode,
            method,
            n_nodes,
            literal,
            geom,
            normalize,
            hint,
        )
    if mode != MODE_TARGET:
        h = som_correct.hinted_valid(wt, nb, hint, thr2, xw, xx, xy, xz)
        if h >= 0:
            return False, qw, qx, qy, qz, h
    k = wt.shape[0]
    v = np.empty(k)
    cand = np.empty(k, dtype=np.int64)
    m, best, win, local, dh, centre = _winner_scan(
        wt, nb, hint, method, geom, xw, xx, xy, xz, v, cand
    )
    dmin = som_correct.node_d2(best)
    if mode != MODE_TARGET and dmin <= thr2:
        return False, qw, qx, qy, qz, win
    x = np.array([xw, xx, xy, xz])
    target = _answer(wt, nb, x, v, cand, m, best, method, n_nodes, literal, geom, normalize)
    y = som_correct.toward((target[0], target[1], target[2], target[3]), (xw, xx, xy, xz))
    if mode != MODE_TARGET:  # an answer past every node's threshold: the winner's node
        y = som_correct.answer_end(wt, win, thr2, y[0], y[1], y[2], y[3], xw, xx, xy, xz)
    if mode == MODE_BISECT:
        # som.correct: the halvings ask only the nodes within the pruning radius, each
        # stopping at the first node inside; those lie in the hint's ball when it reaches
        y0, y1, y2, y3 = y
        chord = som_correct.chord(xw, xx, xy, xz, y0, y1, y2, y3)
        reach = som_correct.bisect_reach(dmin, chord, thr2)
        if local and not reach + dh < wt[centre, W_R]:  # the ball is too small: scan all
            for i in range(k):
                v[i] = som_correct.node_v(wt, i, xw, xx, xy, xz)
                cand[i] = i
            m = k
        near = np.empty(m, dtype=np.int64)
        mn = som_correct.select_near(v, cand, m, reach * reach, near)
        y = som_correct.bisect_arc(wt, near, mn, thr2, steps, xw, xx, xy, xz, y0, y1, y2, y3)
    y = som_correct.toward(y, (qw, qx, qy, qz))
    return True, y[0], y[1], y[2], y[3], win


@numba.njit(cache=True)
def _bnd_correct(
    qw, qx, qy, qz, xw, xx, xy, xz, wt, nb, mode, method, n_nodes, literal, geom, normalize, hint
):
    """The boundary branch of :func:`_som_correct` (SOMLimiter._correct_one and
    _outside_one), with the same decisions and answers (som.boundary's functions):

    1. the hint's piece and its grid neighbours' (any piece that holds ``x`` decides);
    2. the winner, within the hint's ball of nearest nodes where the triangle inequality
       allows (as :func:`_som_correct`), and its piece;
    3. the pieces near ``x`` (som.boundary.near_pieces with radius NEAR_CHORD, in index
       order) from the winner's piece list where ``x`` lies far enough inside its
       radius, else from every piece, testing each that could hold ``x`` (mode
       threshold);
    4. an invalid input goes to the answer; mode bisect goes to
       som.boundary.correct_among over those pieces, which returns ``x`` itself where
       one of them holds it (the test of step 3 made on the way). Mode bisect first
       tries som.boundary.project_among, which needs no answer: where it settles, its
       point is correct_among's for any answer, so the answer (and, for the methods that
       rank more nodes than the winner's neighbours, the scan of every node it needs) is
       computed only where it does not; the winner is then scanned as for the method
       discrete (the same winner)."""
    tab = wt[:, W_B:]
    k = wt.shape[0]
    has_hint = 0 <= hint < k
    if has_hint:
        if som_boundary.piece_holds(tab, hint, xw, xx, xy, xz):
            return False, qw, qx, qy, qz, hint
        for i in range(8):
            c = nb[hint, i]
            if c >= 0 and som_boundary.piece_holds(tab, c, xw, xx, xy, xz):
                return False, qw, qx, qy, qz, c
    v = np.empty(k)
    cand = np.empty(k, dtype=np.int64)
    # mode bisect: the answer's scan only where project_among does not settle (below)
    scan = METHOD_DISCRETE if mode == MODE_BISECT else method
    m, best, win, _, _, _ = _winner_scan(wt, nb, hint, scan, geom, xw, xx, xy, xz, v, cand)
    if win != hint and som_boundary.piece_holds(tab, win, xw, xx, xy, xz):
        return False, qw, qx, qy, qz, win
    # chord from the winner's centre to x or -x, whichever is nearer (its piece list holds
    # the pieces near either sign: som_boundary.piece_lists)
    sw, _ = som_boundary.side(tab, win, xw, xx, xy, xz)
    e0, e1 = tab[win, 0] - sw * xw, tab[win, 1] - sw * xx
    e2, e3 = tab[win, 2] - sw * xy, tab[win, 3] - sw * xz
    delta = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2 + e3 * e3)
    listed = delta + som_boundary.NEAR_CHORD <= wt[win, W_L]
    near = np.empty(k, dtype=np.int64)
    n_near = 0
    for jj in range(PIECES if listed else k):
        i = int(wt[win, W_L + 1 + jj]) if listed else jj
        if i < 0:
            break
        d = abs((tab[i, 0] * xw + tab[i, 2] * xy) + (tab[i, 1] * xx + tab[i, 3] * xz))
        # (mode bisect: the correction below finds a piece that holds x on its way)
        if (
            mode != MODE_BISECT
            and d >= tab[i, som_boundary.T_REACH] - som_boundary.HOLD_SLACK
            and som_boundary.piece_holds(tab, i, xw, xx, xy, xz)
        ):
            return False, qw, qx, qy, qz, i
        s = tab[i, som_boundary.T_CHORD] + som_boundary.NEAR_CHORD + 1e-9
        if 2.0 - 2.0 * d <= s * s:
            near[n_near] = i
            n_near += 1
    settled = False
    if mode == MODE_BISECT:
        y0, y1, y2, y3, piece, settled = som_boundary.project_among(
            tab, near, n_near, xw, xx, xy, xz
        )
    if not settled:
        if mode == MODE_BISECT and scan != method:  # the nodes the answer ranks
            m, best, win, _, _, _ = _winner_scan(
                wt, nb, hint, method, geom, xw, xx, xy, xz, v, cand
            )
        x = np.array([xw, xx, xy, xz])
        target = _answer(wt, nb, x, v, cand, m, best, method, n_nodes, literal, geom, normalize)
        y0, y1, y2, y3 = target[0], target[1], target[2], target[3]
        if xw * y0 + xx * y1 + xy * y2 + xz * y3 < 0.0:
            y0, y1, y2, y3 = -y0, -y1, -y2, -y3
        piece = win
        if mode == MODE_BISECT:  # project_among left near[:n_near] as it was
            y0, y1, y2, y3, piece = som_boundary.correct_among(
                tab, near, n_near, xw, xx, xy, xz, y0, y1, y2, y3
            )
    if mode == MODE_BISECT:
        if piece >= 0 and y0 == xw and y1 == xx and y2 == xy and y3 == xz:
            return False, qw, qx, qy, qz, piece  # a piece holds x
        if piece < 0:
            piece = win
    if y0 * qw + y1 * qx + y2 * qy + y3 * qz < 0.0:
        y0, y1, y2, y3 = -y0, -y1, -y2, -y3
    return True, y0, y1, y2, y3, piece


@numba.njit(cache=True, inline="always")
def _som_limit(w, x, y, z, fpar, ipar, wts, nbs, ib, fb, hint):
    """SOMLimiter.correct of one quaternion (twist zero: _correct_one; twist free:
    _correct_free_one): ``(moved, w, x, y, z, hint)``."""
    woff, k = ipar[ib + I_WOFF], ipar[ib + I_K]
    wt = wts[woff : woff + k]
    nb = nbs[woff : woff + k]
    mode, thr2 = ipar[ib + I_MODE], fpar[fb + F_THR2]
    method, n_nodes = ipar[ib + I_METHOD], ipar[ib + I_NNODES]
    literal, geom, normalize = ipar[ib + I_LITERAL], ipar[ib + I_GEOM], ipar[ib + I_NORMALIZE]
    steps, bnd = ipar[ib + I_STEPS], ipar[ib + I_BND]
    free = ipar[ib + I_FREE]
    sw, sx, sy, sz = w, x, y, z  # what the map judges: q, or its swing with twist free
    tw, tx, ty, tz = 1.0, 0.0, 0.0, 0.0
    if free:
        ax, ay, az = fpar[fb + F_AXIS], fpar[fb + F_AXIS + 1], fpar[fb + F_AXIS + 2]
        sw, sx, sy, sz, tw, tx, ty, tz = _swing_twist(w, x, y, z, ax, ay, az)
    moved, ow, ox, oy, oz, hint = _som_correct(
        sw, sx, sy, sz, wt, nb, mode, thr2, method, n_nodes, literal, geom, normalize, hint,
        steps, bnd,
    )  # fmt: skip
    if not moved:
        return False, w, x, y, z, hint
    if not free:
        return True, ow, ox, oy, oz, hint
    r = som_correct.rejoin_twist((ow, ox, oy, oz), (tw, tx, ty, tz), (w, x, y, z))
    return True, r[0], r[1], r[2], r[3], hint


# ------------------------------------------------------------------------ one step
@numba.njit(cache=True)
def _clip_velocity(fpar, fb, holds, qw, qx, qy, qz, vx, vy, vz):
    """frames.clip_velocity_floats with the joint's limb axis and neutral direction."""
    limb = (fpar[fb + F_L], fpar[fb + F_L + 1], fpar[fb + F_L + 2])
    ndir = (fpar[fb + F_N], fpar[fb + F_N + 1], fpar[fb + F_N + 2])
    return frames.clip_velocity_floats((qw, qx, qy, qz), (vx, vy, vz), limb, ndir, holds)


@numba.njit(cache=True)
def _finite(a, b, c, d):
    return math.isfinite(a) and math.isfinite(b) and math.isfinite(c) and math.isfinite(d)


@numba.njit(cache=True)
def _pending(qvel, r, fpar, ipar, scratch, j, ow, ox, oy, oz, w, x, y, z, clip):
    """The rest of :func:`_correct` for a joint its limiter moved: back from the map frame
    (``ow..oz``) to the joint's, checks, velocity clipping, and the pending write into
    ``scratch``; 0 or an error code. (Apart, so that the loop over the joints that stay
    valid, most of them, stays small.)"""
    ib, fb, ob = HEADER + j * NI, j * NF, j * SF
    if not ipar[ib + I_IDENT]:
        p0, p1, p2, p3 = fpar[fb + F_P], fpar[fb + F_P + 1], fpar[fb + F_P + 2], fpar[fb + F_P + 3]
        a0, a1, a2, a3 = fpar[fb + F_A], fpar[fb + F_A + 1], fpar[fb + F_A + 2], fpar[fb + F_A + 3]
        ow, ox, oy, oz = frames.from_map_floats(
            (p0, p1, p2, p3), (a0, a1, a2, a3), (ow, ox, oy, oz)
        )
    if ow * w + ox * x + oy * y + oz * z < 0.0:
        ow, ox, oy, oz = -ow, -ox, -oy, -oz
    if not _finite(ow, ox, oy, oz):
        return -(8 * j + ERR_NONFINITE_OUT)
    if clip:
        va = ipar[ib + I_VADR]
        vx, vy, vz = qvel[r, va], qvel[r, va + 1], qvel[r, va + 2]
        # finite and at most MAX_RATE (NaN fails every comparison)
        if not (abs(vx) <= MAX_RATE and abs(vy) <= MAX_RATE and abs(vz) <= MAX_RATE):
            return -(8 * j + ERR_NONFINITE_W)
    if clip == CLIP_LOCAL:
        cx, cy, cz = _clip_velocity(fpar, fb, ipar[ib + I_HOLDS], ow, ox, oy, oz, vx, vy, vz)
        scratch[r, ob + S_WOUT], scratch[r, ob + S_WOUT + 1] = cx, cy
        scratch[r, ob + S_WOUT + 2] = cz
    scratch[r, ob + S_OUT], scratch[r, ob + S_OUT + 1] = ow, ox
    scratch[r, ob + S_OUT + 2], scratch[r, ob + S_OUT + 3] = oy, oz
    return 0


@numba.njit(cache=True, inline="always")
def _correct(qpos, qvel, r, fpar, ipar, wts, nbs, state, scratch):
    """Check and correct every joint of one simulation into ``scratch``/``state``
    without writing ``qpos``/``qvel``: the number of joints to write, or
    ``-(8 * joint + code)`` for the first joint that fails (codes: ``ERR_*``)."""
    nj, clip = ipar[0], ipar[1]
    moved = 0
    for j in range(nj):
        ib, fb, sb = HEADER + j * NI, j * NF, j * SI
        state[r, sb + S_MOVED] = 0
        qa = ipar[ib + I_QADR]
        # attach._checked_joint_quat
        w, x, y, z = qpos[r, qa], qpos[r, qa + 1], qpos[r, qa + 2], qpos[r, qa + 3]
        n2 = w * w + x * x + y * y + z * z
        if not math.isfinite(n2):
            return -(8 * j + ERR_NONFINITE_Q)
        if n2 < 1e-24:
            return -(8 * j + ERR_ZERO_Q)
        if abs(n2 - 1.0) > 1e-12:
            n = math.sqrt(n2)
            w, x, y, z = w / n, x / n, y / n, z / n
        # JointLimit.correct_one
        ident = ipar[ib + I_IDENT]
        p0, p1, p2, p3 = fpar[fb + F_P], fpar[fb + F_P + 1], fpar[fb + F_P + 2], fpar[fb + F_P + 3]
        a0, a1, a2, a3 = fpar[fb + F_A], fpar[fb + F_A + 1], fpar[fb + F_A + 2], fpar[fb + F_A + 3]
        if ident:
            mw, mx, my, mz = w, x, y, z
        else:
            mw, mx, my, mz = frames.to_map_floats((p0, p1, p2, p3), (a0, a1, a2, a3), (w, x, y, z))
        changed, ow, ox, oy, oz, hint = limit_in_map(
            mw, mx, my, mz, fpar, ipar, wts, nbs, ib, fb, state[r, sb + S_HINT]
        )
        state[r, sb + S_HINT] = hint
        if not changed or (ow == mw and ox == mx and oy == my and oz == mz):
            continue
        code = _pending(qvel, r, fpar, ipar, scratch, j, ow, ox, oy, oz, w, x, y, z, clip)
        if code < 0:
            return code
        state[r, sb + S_MOVED] = 1
        moved += 1
    return moved


@numba.njit(cache=True)
def limit_in_map(mw, mx, my, mz, fpar, ipar, wts, nbs, ib, fb, hint):
    """Joint ``ib``/``fb``'s limiter on one unit quaternion of its map frame, whatever its
    kind: ``(changed, w, x, y, z, hint)`` (the hint is a map's node hint, passed through
    for the other kinds). The one dispatch that ball joints and composite joints share."""
    kind = ipar[ib + I_KIND]
    if kind == KIND_CONE:
        changed, ow, ox, oy, oz = _cone_project(
            mw,
            mx,
            my,
            mz,
            fpar[fb + F_AXIS],
            fpar[fb + F_AXIS + 1],
            fpar[fb + F_AXIS + 2],
            ipar[ib + I_FREE],
            fpar[fb + F_HALF],
            fpar[fb + F_COS],
            fpar[fb + F_SIN],
            fpar[fb + F_TOL],
        )
        return changed, ow, ox, oy, oz, hint
    if kind == KIND_ST:
        changed, ow, ox, oy, oz = _swingtwist_project(mw, mx, my, mz, fpar, fb)
        return changed, ow, ox, oy, oz, hint
    return _som_limit(mw, mx, my, mz, fpar, ipar, wts, nbs, ib, fb, hint)


@numba.njit(cache=True)
def _write(qpos, qvel, r, ipar, state, scratch):
    """Write the corrections :func:`_correct` left in ``scratch``."""
    nj, clip = ipar[0], ipar[1]
    for j in range(nj):
        if not state[r, j * SI + S_MOVED]:
            continue
        ib, ob = HEADER + j * NI, j * SF
        if clip == CLIP_LOCAL:
            va = ipar[ib + I_VADR]
            for i in range(3):
                qvel[r, va + i] = scratch[r, ob + S_WOUT + i]
        qa = ipar[ib + I_QADR]
        for i in range(4):
            qpos[r, qa + i] = scratch[r, ob + S_OUT + i]


@numba.njit(cache=True)
def apply_kernel(qpos, qvel, fpar, ipar, wts, nbs, state, scratch):
    """JointLimits.apply for one simulation (without ``forward``): the number of joints
    corrected, or ``-(8 * joint + code)`` for the first joint that fails (nothing is
    written then); codes are the ``ERR_*`` constants. ``qpos (1, nq)``, ``qvel (1, nv)``
    (views of ``MjData.qpos``/``qvel``), ``state``/``scratch`` from :func:`new_state`;
    ``state[0, j * SI + S_MOVED]`` tells afterwards whether joint ``j`` moved.

    The kernels index rows of 2-D arrays rather than take 1-D row views: a view per
    simulation measured tens of nanoseconds, a sizeable part of a ~200 ns step."""
    moved = _correct(qpos, qvel, 0, fpar, ipar, wts, nbs, state, scratch)
    if moved > 0:
        _write(qpos, qvel, 0, ipar, state, scratch)
    return moved


@intrinsic
def _prefetch(typingctx, arr, i, j):
    """Hint the CPU to fetch ``arr[i, j]``'s cache line (LLVM's prefetch; no effect on
    results)."""
    sig = types.void(arr, i, j)

    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [args[1], args[2]])
        i8p, i32 = ir.IntType(8).as_pointer(), ir.IntType(32)
        fnty = ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.prefetch.p0")
        builder.call(fn, [builder.bitcast(ptr, i8p), i32(0), i32(3), i32(1)])
        return context.get_dummy_value()

    return sig, codegen


@numba.njit(cache=True, inline="always")
def _prefetch_sim(qpos, ipar, wts, nbs, state, s):
    """Prefetch what simulation ``s`` will read first: its joints' qpos and, for a map,
    the hint's weight row and neighbour table. MuJoCo's step between two corrections
    evicts them, and the hints point all over the map."""
    for j in range(ipar[0]):
        ib = HEADER + j * NI
        _prefetch(qpos, s, ipar[ib + I_QADR])
        if ipar[ib + I_KIND] != KIND_CONE:
            h, k, off = state[s, j * SI + S_HINT], ipar[ib + I_K], ipar[ib + I_WOFF]
            if 0 <= h < k:
                _prefetch(wts, off + h, 0)
                _prefetch(nbs, off + h, 0)
                # the grid neighbours (row-major: h +- 1, h +- cols), which the hint
                # test reads when the hint itself fails (one step in six)
                cols = ipar[ib + I_COLS]
                if cols > 0:
                    for c in (h - cols - 1, h - cols + 1, h - 1, h + 1, h + cols - 1, h + cols + 1):
                        if 0 <= c < k:
                            _prefetch(wts, off + c, 0)


_AHEAD = 4  # simulations prefetched ahead


@numba.njit(cache=True)
def apply_batch_kernel(qpos, qvel, fpar, ipar, wts, nbs, state, scratch):
    """:func:`apply_kernel` over the rows of ``(nsim, nq)`` / ``(nsim, nv)`` states, each
    simulation with its row of ``state``/``scratch`` (:func:`new_state` with ``nsim``).
    Returns ``(0, 0)``, or ``(sim + 1, code)`` for the first simulation that fails, and
    then nothing is written.

    One thread: numba's parallel loop measured slower here, its threads competing with
    the idle-spinning ones of ``mujoco.batch`` for the cores."""
    nsim = qpos.shape[0]
    for s in range(min(_AHEAD, nsim)):
        _prefetch_sim(qpos, ipar, wts, nbs, state, s)
    for s in range(nsim):
        if s + _AHEAD < nsim:
            _prefetch_sim(qpos, ipar, wts, nbs, state, s + _AHEAD)
        code = _correct(qpos, qvel, s, fpar, ipar, wts, nbs, state, scratch)
        if code < 0:
            return s + 1, code
    for s in range(nsim):
        _write(qpos, qvel, s, ipar, state, scratch)
    return 0, 0


# ------------------------------------------------------- calls by address (descriptor)
# A descriptor (int64) holds the addresses and sizes of one JointLimits' kernel arrays, so
# that a call passes a few integers instead of eight arrays: numba checks the type of
# every array argument at each call, ~0.1-0.2 us apiece, a third of a physics step of a
# small arm. The arrays stay owned (and alive) by their JointLimits.
D_FPAR, D_NF, D_IPAR, D_NI, D_WTS, D_NW, D_NBS, D_STATE, D_NS, D_SCRATCH, D_NSC = range(11)
D_NQ, D_NV = 11, 12
ND = 13


def descriptor(params, state, scratch, nq: int, nv: int) -> np.ndarray:
    """The descriptor of :func:`pack`'s ``params`` and :func:`new_state`'s one-simulation
    ``state``/``scratch`` for a model with ``nq``/``nv``."""
    fpar, ipar, wts, nbs = params
    for a in (fpar, ipar, wts, nbs, state, scratch):
        if not a.flags.c_contiguous:
            raise ValueError("kernel arrays must be C-contiguous")
    d = np.zeros(ND, dtype=np.int64)
    d[[D_FPAR, D_NF, D_IPAR, D_NI]] = fpar.ctypes.data, fpar.size, ipar.ctypes.data, ipar.size
    d[[D_WTS, D_NW, D_NBS]] = wts.ctypes.data, len(wts), nbs.ctypes.data
    d[[D_STATE, D_NS, D_SCRATCH, D_NSC]] = (
        state.ctypes.data,
        state.shape[1],
        scratch.ctypes.data,
        scratch.shape[1],
    )
    d[[D_NQ, D_NV]] = nq, nv
    return d


@intrinsic
def as_pointer(typingctx, addr, dtype):
    """An int64 address as a typed pointer (``dtype``: a numba type, e.g. ``numba.float64``)."""
    ty = dtype.dtype if isinstance(dtype, types.DType) else dtype.instance_type
    sig = types.CPointer(ty)(addr, dtype)

    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], context.get_value_type(types.CPointer(ty)))

    return sig, codegen


@intrinsic
def address(typingctx, p):
    """A pointer's address as int64."""
    sig = types.int64(p)

    def codegen(context, builder, signature, args):
        return builder.ptrtoint(args[0], cgutils.ir.IntType(64))

    return sig, codegen


@numba.njit(cache=True, inline="always")
def params_at(desc):
    """``(fpar, ipar, wts, nbs)`` of a descriptor, as arrays over the same memory."""
    fpar = numba.carray(as_pointer(desc[D_FPAR], numba.float64), desc[D_NF])
    ipar = numba.carray(as_pointer(desc[D_IPAR], numba.int64), desc[D_NI])
    wts = numba.carray(as_pointer(desc[D_WTS], numba.float64), (desc[D_NW], WROW))
    nbs = numba.carray(as_pointer(desc[D_NBS], numba.int64), (desc[D_NW], NB_BALL + BALL))
    return fpar, ipar, wts, nbs


@numba.njit(cache=True)
def apply_ptrs(desc_addr, qpos_addr, qvel_addr):
    """:func:`apply_kernel` on the arrays of the descriptor at ``desc_addr`` and the
    ``qpos``/``qvel`` at those addresses (an ``MjData``'s)."""
    desc = numba.carray(as_pointer(desc_addr, numba.int64), ND)
    fpar, ipar, wts, nbs = params_at(desc)
    state = numba.carray(as_pointer(desc[D_STATE], numba.int64), (1, desc[D_NS]))
    scratch = numba.carray(as_pointer(desc[D_SCRATCH], numba.float64), (1, desc[D_NSC]))
    qpos = numba.carray(as_pointer(qpos_addr, numba.float64), (1, desc[D_NQ]))
    qvel = numba.carray(as_pointer(qvel_addr, numba.float64), (1, desc[D_NV]))
    return apply_kernel(qpos, qvel, fpar, ipar, wts, nbs, state, scratch)
