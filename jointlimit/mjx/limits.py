"""The cone, the swing-twist limit and the maps as pure JAX functions of a simulation's
``qpos`` and ``qvel``.

:func:`limit_params` reads a :class:`jointlimit.JointLimits` once (its joints' frames,
the limiters' ``engine_params()``, the joints' addresses) into a :class:`LimitParams`
pytree; :func:`limit` then corrects ``qpos``/``qvel`` as ``JointLimits.apply_batch``
does with the numba engine, in static shapes, by the library's own formulas:

* the joint's quaternion normalised where ``| |q|^2 - 1 | > 1e-12``; the frame change
  :func:`~jointlimit.geometry.frames.to_map_floats` / ``from_map_floats`` (plain
  arithmetic, so it runs on arrays of components), flipped into the input's hemisphere;
* the cone's :func:`~jointlimit.geometry.cone.cone_nearest` (``xp=jax.numpy``; twist
  ``"zero"`` and ``"free"``) with the tolerance of ``cone_project_floats``;
* the swing-twist limit's exact nearest point (:mod:`jointlimit.geometry.swingtwist`):
  a twist end with the swing inside the ellipse in closed form, or a rim point by the
  same grid of ``RIM_GRID`` rim samples, the same ranking of its local maxima and the same
  ``GOLDEN_STEPS`` golden-section steps and bisection on the rim slope (``lax.fori_loop``
  loops) as ``nearest_floats``, the twist in closed form; the geometry module's formulas
  on numbers (``rim_pq``, ``twist_best``, ``rim_slope``, ``interior_candidate``,
  ``compose_local``, ``inside_local``) run here
  unchanged, with ``jax.numpy`` in place of NumPy (:func:`_on_jax`);
* a map's correction in mode ``target``, ``threshold`` or ``bisect``, twist zero or free
  (:func:`~jointlimit.geometry.quaternion.swing_twist`), for every output method (the
  answer is :func:`jointlimit.som.output._combine`), judged by its threshold (the
  bisection a fixed-step ``lax.fori_loop`` of the limiter's halvings) or by its learned
  boundary (:mod:`jointlimit.som.boundary`, the default where the map carries one: the
  acceptance test and the correction to the nearest accepted point in static shapes,
  :mod:`jointlimit.mjx.boundary`; see "The learned boundary" below);
* :func:`~jointlimit.geometry.frames.clip_velocity`: a corrected joint loses its
  outward swing rate (and its twist rate where the limiter holds twist at zero).

Not run: hinge groups (composite joints: refused by name, never left unlimited), and
limiters of other kinds.

Swing-twist precision: the golden section locates a maximum of a smooth function from
its values, so its last steps compare values that differ by less than their rounding,
in any engine (XLA on CPU fuses a multiply and an add into one rounding where the numba
engine rounds twice): alone it puts the rim point within ~1e-8 (float64) or ~2e-4
(float32) of the maximum. Both engines then bisect on the sign of the rim slope
(:func:`_refine_rim`, the geometry's ``rim_slope`` formula), which stays meaningful to
about the epsilon: the two engines' rim points agree to ~1e-13 in float64 and to
float32 rounding in float32 (``tests/test_mjx_swingtwist.py``), not bit for bit. Where
two rim maxima are equally high to rounding the engines may pick different ones, equally
near the input. The search runs only for the joints outside,
gathered into chunks (:func:`_only_outside`): its cost follows how many are outside.

Valid joints come back bit for bit. There is no exception inside a jitted function: a
world whose governed joint holds a non-finite or zero quaternion, or whose correction is
not finite, is left unchanged and flagged in ``info["failed"]``.

Candidate pruning (maps)
------------------------
The winner of each input is found by one scan of the map. A bisection halving asks only
whether some node lies within the threshold of a point ``p`` on the arc ``x -> y`` from
the input to the answer; such a node lies within ``thr + max(|x - c|, |y - c|)`` of the
winner ``c`` (the distance to ``c`` along an arc shorter than a quarter turn is largest at
an end). Each node carries its ``candidates`` nearest nodes and the distance of the
nearest node left out, so where that bound fits inside the winner's ball the halvings
test those nodes only: the result is exact. Where it does not (an input far outside),
``exact=True`` (default) runs the halvings over the whole map for the batch in a
``lax.cond``; under ``vmap`` such a ``cond`` computes both branches, so a batch of worlds
is best passed as one ``(nworld, nq)`` array (:func:`jointlimit.mjx.limited_step` does),
not vmapped.
``info["exact"]`` says where the ball alone sufficed.

The learned boundary
-------------------
Every input's winner piece and its grid neighbours' pieces are tested first; an input
none of them holds is searched with the inputs like it, gathered in chunks
(:func:`_only_outside`): over the winner's list of pieces (``som.boundary.piece_lists``,
the numba engine's: every piece within the list's radius of the winner's centre) where
the triangle inequality shows that the list holds every piece the answer needed (those
within the largest radius the correction used), else, with ``exact=True``, over the
whole table, for those inputs only, gathered in chunks of 8. Mode ``threshold`` sends an input no
piece holds to the map's answer, mode ``bisect`` to
:func:`jointlimit.som.boundary.correct_among`'s nearest accepted point, evaluated over
every candidate at once (:mod:`jointlimit.mjx.boundary` says why that is the same
point). ``info["exact"]`` is False where ``exact=False`` left an input to a list that
could not be shown to suffice. Equal to the numba engine to 1e-10 in float64
(``tests/test_mjx_boundary.py``), except within ~1e-8 of the boundary, where every
accepted point near the input has ``p . x = 1`` to rounding and the engines (the Python
path too) break that tie differently: there they agree to the input's distance from the
boundary. float32 counts a point within ``HOLD_SLACK_F32`` (1e-6) of a piece as held.

Precision: distances are computed as ``|x - w|^2`` (not ``|w|^2 - 2 w.x + |x|^2``),
which keeps the winner and threshold decisions accurate in float32. In float32 a cone
violation below 5e-4 degrees counts as valid (rounding alone puts ~1e-5 degrees on a
valid orientation), so valid joints still come back bit for bit.
"""

from __future__ import annotations

import dataclasses
import math
import types

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import Error
from ..geometry import frames
from ..geometry import quaternion as quat
from ..geometry import swingtwist as st_geometry
from ..geometry.cone import TWIST_MODES, SwingCone, cone_nearest
from ..som import boundary as bnd_table
from ..som.limiter import _BISECT_STEPS, SOM_MODES, SOMLimiter
from ..som.output import GEOMETRIC_VARIANTS, METHODS, OutputSpec, _combine, grid_neighbours
from . import boundary as bd

__all__ = [
    "JointParams",
    "LimitParams",
    "MJXLimitError",
    "limit",
    "limit_params",
    "stack_params",
    "DEFAULT_CANDIDATES",
]

#: Nearest nodes each map node carries for the bisection's candidate search.
DEFAULT_CANDIDATES = 48
_RAD2DEG = 180.0 / math.pi  # math.degrees' factor, as the numba kernels use it


class MJXLimitError(Error, ValueError):
    """Limits that the JAX limiter cannot express, or inputs of the wrong shape."""


# ------------------------------------------------------------------ the parameter pytree
@dataclasses.dataclass(frozen=True)
class JointParams:
    """One governed ball joint: arrays (pytree leaves) and static data.

    Leaves: ``p``, ``a`` (the frame change ``q_map = p* q a``), ``limb`` (limb axis,
    child frame), ``ndir`` (neutral limb direction, parent frame), ``axis`` (the
    limiter's limb axis), ``half`` (cone half-angle, radians), ``tol`` (cone tolerance,
    degrees), ``thr2`` (map threshold squared), ``weights`` ``(K, 4)``, ``neighbours``
    ``(K, 8)`` grid neighbours (``-1`` past the edge), ``ball`` ``(K, C)`` each node's
    ``C`` nearest nodes, ``radius`` ``(K,)`` the distance of the nearest node left out,
    ``basis`` ``(3, 3)`` the swing-twist rows ``e1, e2, axis``, ``st`` ``(8,)`` its
    half-angles ``a, b``, twist range ``lo, hi`` (radians) and ``cos, sin`` of ``lo / 2``
    and ``hi / 2`` (computed once in float64, as the numba engine has them); a map judged
    by its learned boundary: ``bnd`` ``(K, T_PLANES + 4 F)`` the boundary's table with the
    facets its pieces use, ``plist``
    ``(K, 128)`` each node's list of pieces and ``pradius`` ``(K,)`` its radius (the
    numba engine's ``som.boundary.piece_lists``), ``selfheld`` ``(K,)`` the pieces that hold their
    own centre (empty without a boundary).
    Static: ``name``, ``qadr``, ``vadr``, ``kind`` (``"cone"``/``"swingtwist"``/``"map"``),
    ``twist``, ``mode``, ``spec`` (the map's :class:`OutputSpec`), ``holds_twist``,
    ``steps``, ``judge`` (``"threshold"`` or ``"boundary"``).
    """

    p: jax.Array
    a: jax.Array
    limb: jax.Array
    ndir: jax.Array
    axis: jax.Array
    half: jax.Array
    tol: jax.Array
    thr2: jax.Array
    weights: jax.Array
    neighbours: jax.Array
    ball: jax.Array
    radius: jax.Array
    basis: jax.Array
    st: jax.Array
    bnd: jax.Array
    plist: jax.Array
    pradius: jax.Array
    selfheld: jax.Array
    name: str = ""
    qadr: int = 0
    vadr: int = 0
    kind: str = "cone"
    twist: str = "zero"
    mode: str = "bisect"
    spec: object = None
    holds_twist: bool = True
    steps: int = _BISECT_STEPS
    judge: str = "threshold"


_JOINT_DATA = (
    "p",
    "a",
    "limb",
    "ndir",
    "axis",
    "half",
    "tol",
    "thr2",
    "weights",
    "neighbours",
    "ball",
    "radius",
    "basis",
    "st",
    "bnd",
    "plist",
    "pradius",
    "selfheld",
)
_JOINT_META = (
    "name",
    "qadr",
    "vadr",
    "kind",
    "twist",
    "mode",
    "spec",
    "holds_twist",
    "steps",
    "judge",
)
jax.tree_util.register_dataclass(JointParams, data_fields=_JOINT_DATA, meta_fields=_JOINT_META)


@dataclasses.dataclass(frozen=True)
class LimitParams:
    """Every governed joint of one model (:func:`limit_params`); a pytree whose leaves
    may carry a leading world axis (:func:`stack_params`) for ``vmap``."""

    joints: tuple
    nq: int = 0
    nv: int = 0
    clip_velocity: bool = True
    exact: bool = True

    @property
    def joint_names(self) -> list[str]:
        return [j.name for j in self.joints]


jax.tree_util.register_dataclass(
    LimitParams, data_fields=("joints",), meta_fields=("nq", "nv", "clip_velocity", "exact")
)


def _engine_parts(lim) -> dict:
    """The limiter's parameters: from its ``engine_params()`` (the limiter protocol's
    engine side) where it has one, else from the public attributes of the two types."""
    kind = getattr(lim, "kind", None)
    ep = getattr(lim, "engine_params", None)
    if kind == "cone" and ep is not None:
        c = ep()
        return {
            "kind": "cone",
            "axis": np.asarray(c.axis, dtype=np.float64),
            "half": float(c.half_angle),
            "tol": float(c.tol_deg),
            "twist": "free" if c.free_twist else "zero",
        }
    if kind == "swingtwist" and ep is not None:
        c = ep()
        lo, hi = float(c.twist_lo), float(c.twist_hi)
        st = (float(c.swing_a), float(c.swing_b), lo, hi)
        # the ends' half-angle cosines and sines as nearest_floats computes them
        ends = (math.cos(0.5 * lo), math.sin(0.5 * lo), math.cos(0.5 * hi), math.sin(0.5 * hi))
        return {
            "kind": "swingtwist",
            "axis": np.asarray(c.axis, dtype=np.float64),
            "basis": np.asarray(c.basis, dtype=np.float64),
            "st": np.asarray(st + ends, dtype=np.float64),
            "tol": float(c.tol_deg),
            "twist": "free",
        }
    if kind == "som" and ep is not None:
        s = ep()
        table = getattr(s, "boundary", None)
        if table is None and s.mode_id != SOM_MODES.index("target") and s.threshold is None:
            raise MJXLimitError(f"{lim!r} has no validity threshold")
        spec = OutputSpec(
            method=METHODS[s.method_id],
            n_nodes=s.n_nodes,
            weighting="literal" if s.literal else "normalized",
            geometric=GEOMETRIC_VARIANTS[s.geometric_id],
            normalize=bool(s.normalize),
        )
        return {
            "kind": "map",
            "axis": np.asarray(s.axis, dtype=np.float64),
            "twist": "free" if s.free_twist else "zero",
            "mode": SOM_MODES[s.mode_id],
            "spec": spec,
            "weights": np.asarray(s.weights, dtype=np.float64),
            "neighbours": np.asarray(s.neighbours),
            "thr": 0.0 if s.threshold is None else float(s.threshold),
            "steps": int(s.bisect_steps),
            "table": None if table is None else np.asarray(table, dtype=np.float64),
        }
    if kind is None and ep is None and type(lim) is SwingCone:
        return {
            "kind": "cone",
            "axis": np.asarray(lim.axis_array, dtype=np.float64),
            "half": float(lim.half_angle),
            "tol": float(lim.tol_deg),
            "twist": lim.twist,
        }
    if kind is None and ep is None and type(lim) is SOMLimiter:
        boundary = getattr(lim, "boundary", None)
        if boundary is None and lim.mode != "target" and lim.threshold is None:
            raise MJXLimitError(f"{lim!r} has no validity threshold")
        w = np.asarray(lim.som.weights, dtype=np.float64)
        nb = grid_neighbours(lim.som.rows, lim.som.cols)
        return {
            "kind": "map",
            "axis": np.asarray(lim.axis, dtype=np.float64),
            "twist": lim.twist,
            "mode": lim.mode,
            "spec": lim.spec,
            "weights": w,
            "neighbours": nb if nb.shape[0] == len(w) else np.full((len(w), 8), -1),
            "thr": 0.0 if lim.threshold is None else float(lim.threshold),
            "steps": _BISECT_STEPS,
            "table": None if boundary is None else np.asarray(boundary.table, np.float64),
        }
    raise MJXLimitError(
        "the JAX limiter runs cone, swing-twist and map limiters (SwingCone, "
        "SwingTwistLimit, SOMLimiter: kind 'cone', 'swingtwist' or 'som'); got "
        f"{type(lim).__name__} with kind {kind!r}"
    )


def _frame(jl) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(P, A, limb axis, neutral direction)`` of a governed joint, float64."""
    fr = getattr(jl, "frame", None)
    if fr is not None:
        p, a = fr.offset, fr.arc
    else:
        p, a = jl._p, jl._a
    f64 = np.float64
    return (
        np.asarray(p, dtype=f64),
        np.asarray(a, dtype=f64),
        np.asarray(jl.limb_axis, dtype=f64),
        np.asarray(jl.neutral_direction, dtype=f64),
    )


def _balls(w: np.ndarray, c: int) -> tuple[np.ndarray, np.ndarray]:
    """Each node's ``c`` nearest nodes (itself first) and the distance of the nearest
    node left out, less a margin far above rounding (inf when none is left out)."""
    k = len(w)
    d2 = np.zeros((k, k))
    for i in range(w.shape[1]):  # component by component: no (K, K, 4) temporary
        diff = w[:, None, i] - w[None, :, i]
        d2 += diff * diff
    order = np.argsort(d2, axis=1, kind="stable")
    if c >= k:
        return order.astype(np.int32), np.full(k, np.inf)
    radius = np.sqrt(np.take_along_axis(d2, order[:, c : c + 1], axis=1)[:, 0]) - 1e-9
    return order[:, :c].astype(np.int32), radius


def limit_params(limits, *, candidates: int = DEFAULT_CANDIDATES, exact: bool = True):
    """A :class:`LimitParams` pytree from a :class:`jointlimit.JointLimits`.

    Args:
        limits: the joints, limiters, frames and ``clip_velocity`` setting (read once).
        candidates: nearest nodes each map node keeps for the bisection's search (static;
            the whole map when it has no more nodes).
        exact: where an input lies too far out for the winner's ball to be sure, run
            the halvings over the whole map (see the module docstring).

    Leaves get the default float type of JAX at the time of the call (float64 with
    ``jax_enable_x64``); :func:`limit` computes in the dtype of ``qpos``.

    Raises:
        MJXLimitError: a limiter other than SwingCone/SwingTwistLimit/SOMLimiter, a bad
            ``candidates``.
    """
    joints = getattr(limits, "joints", None)
    model = getattr(limits, "model", None)
    if joints is None or model is None:
        raise MJXLimitError(f"limits must be a jointlimit.JointLimits; got {type(limits).__name__}")
    if isinstance(candidates, bool) or not isinstance(candidates, (int, np.integer)):
        raise MJXLimitError(f"candidates must be an integer >= 1; got {candidates!r}")
    if candidates < 1:
        raise MJXLimitError(f"candidates must be an integer >= 1; got {candidates!r}")
    if not isinstance(exact, bool | np.bool_):  # bool("no") is True
        raise MJXLimitError(f"exact must be True or False; got {exact!r}")
    groups = getattr(limits, "composites", ())
    if groups:
        names = ", ".join(repr(cj.name) for cj in groups)
        raise MJXLimitError(
            f"the JAX limiter governs ball joints only; these hinge groups would be left "
            f"unlimited: {names} (govern them with the numba engine or the compiled callback)"
        )
    if not joints:
        raise MJXLimitError("limits govern no joint")
    import mujoco  # the JointLimits' model is a MuJoCo model: mujoco is there

    out = []
    for jl in joints:
        parts = _engine_parts(jl.limiter)
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, jl.joint)
        if jid < 0:
            raise MJXLimitError(f"joint {jl.joint!r} is not in the model")
        f = jnp.asarray
        if parts["kind"] == "map":
            w, nb = parts["weights"], parts["neighbours"]
            ball, radius = _balls(w, int(candidates))
            thr = parts["thr"]
        else:
            w, nb = np.zeros((0, 4)), np.zeros((0, 8))
            ball, radius, thr = np.zeros((0, 1)), np.zeros(0), 0.0
        tab = parts.get("table")
        if tab is not None:
            pradius, plist = bnd_table.piece_lists(tab)
            # the fallback's nodes: the pieces that hold their own centre
            selfheld = [bnd_table.piece_holds(tab, j, *tab[j, :4]) for j in range(len(tab))]
            tab = _used_facets(tab)
        else:
            tab, pradius = np.zeros((0, bnd_table.ROW)), np.zeros(0)
            plist, selfheld = np.zeros((0, bnd_table.PIECES)), []
        p, a, limb, ndir = _frame(jl)
        out.append(
            JointParams(
                p=f(p),
                a=f(a),
                limb=f(limb),
                ndir=f(ndir),
                axis=f(parts["axis"]),
                half=f(parts.get("half", 0.0)),
                tol=f(parts.get("tol", 0.0)),
                thr2=f(thr * thr),
                weights=f(w),
                neighbours=jnp.asarray(nb, dtype=jnp.int32),
                ball=jnp.asarray(ball, dtype=jnp.int32),
                radius=f(radius),
                basis=f(parts.get("basis", np.zeros((3, 3)))),
                st=f(parts.get("st", np.zeros(8))),
                bnd=f(tab),
                plist=jnp.asarray(plist, dtype=jnp.int32),
                pradius=f(pradius),
                selfheld=jnp.asarray(np.asarray(selfheld, dtype=bool)),
                name=jl.joint,
                qadr=int(model.jnt_qposadr[jid]),
                vadr=int(model.jnt_dofadr[jid]),
                kind=parts["kind"],
                twist=parts["twist"],
                mode=parts.get("mode", "bisect"),
                spec=parts.get("spec"),
                holds_twist=bool(getattr(jl.limiter, "holds_twist", parts["twist"] == "zero")),
                steps=parts.get("steps", _BISECT_STEPS),
                judge="threshold" if parts.get("table") is None else "boundary",
            )
        )
    return LimitParams(
        joints=tuple(out),
        nq=int(model.nq),
        nv=int(model.nv),
        clip_velocity=bool(limits.clip_velocity),
        exact=bool(exact),
    )


def _used_facets(tab: np.ndarray) -> np.ndarray:
    """A piece table cut to the facets its pieces use (at least one column of them): the
    JAX limit evaluates every stored facet of each candidate, and a map of flat pieces
    uses 24 of :data:`~jointlimit.som.boundary.FMAX`."""
    nf = max(1, int(tab[:, bnd_table.T_NF].max(initial=0)))
    return np.ascontiguousarray(tab[:, : bnd_table.T_PLANES + 4 * nf])


def _common_facets(params_list: list) -> list:
    """``params_list`` with each joint's piece table padded (unused facets, zero) to the
    widest the lists hold for that joint, so that maps whose pieces use different
    numbers of facets stack."""
    n = len(params_list[0].joints)
    if any(len(p.joints) != n for p in params_list):
        return params_list  # the structure check names it
    widths = [max(int(np.shape(p.joints[k].bnd)[-1]) for p in params_list) for k in range(n)]
    out = []
    for p in params_list:
        joints = []
        for k, jp in enumerate(p.joints):
            extra = widths[k] - int(np.shape(jp.bnd)[-1])
            if extra and np.ndim(jp.bnd) == 2:
                wide = jnp.pad(jnp.asarray(jp.bnd), ((0, 0), (0, extra)))
                jp = dataclasses.replace(jp, bnd=wide)
            joints.append(jp)
        out.append(dataclasses.replace(p, joints=tuple(joints)))
    return out


def stack_params(params_list) -> LimitParams:
    """Per-world parameters: the leaves of several :class:`LimitParams` of the same
    structure (same joints and limiter kinds, e.g. cones of different half-angles)
    stacked on a leading world axis, for ``jax.vmap(limit)``.

    Raises:
        MJXLimitError: not a list or tuple, an empty one, an item that is not
            LimitParams, or parameters of different structure.
    """
    if isinstance(params_list, LimitParams) or not isinstance(params_list, (list, tuple)):
        raise MJXLimitError(
            "stack_params takes a list of LimitParams (one per world); got "
            f"{type(params_list).__name__}"
        )
    params_list = list(params_list)
    if not params_list:
        raise MJXLimitError("stack_params needs at least one LimitParams")
    for i, p in enumerate(params_list):
        if not isinstance(p, LimitParams):
            raise MJXLimitError(
                f"stack_params takes LimitParams (limit_params(...)); item {i} is of type "
                f"{type(p).__name__}"
            )
    params_list = _common_facets(params_list)
    first = jax.tree_util.tree_structure(params_list[0])
    for i, p in enumerate(params_list[1:], start=1):
        if jax.tree_util.tree_structure(p) != first:
            raise MJXLimitError(
                f"params {i} differ in structure from params 0 (joints, limiter kinds, "
                "modes and addresses must match)"
            )
        shapes = [np.shape(x) for x in jax.tree_util.tree_leaves(p)]
        if shapes != [np.shape(x) for x in jax.tree_util.tree_leaves(params_list[0])]:
            raise MJXLimitError(f"params {i} differ in array shapes from params 0")
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *params_list)


# ------------------------------------------------------------ quaternions in components
# A quaternion is a tuple of 4 arrays; quaternion.mul_floats / rotate_floats are plain
# arithmetic, so the library's one copy of each formula runs on them unchanged.
_mul = quat.mul_floats


def _conj(q):
    return (q[0], -q[1], -q[2], -q[3])


def _neg(q):
    return (-q[0], -q[1], -q[2], -q[3])


def _where(c, a, b):
    return tuple(jnp.where(c, u, v) for u, v in zip(a, b, strict=True))


def _columns(cols):
    """``(M, len(cols))`` from columns ``(M,)``, written one at a time: XLA on CPU
    compiles ``jnp.stack`` of computed columns into a loop that recomputes them
    (measured 10-40x slower than these in-place column writes)."""
    out = jnp.zeros(cols[0].shape + (len(cols),), cols[0].dtype)
    for i, c in enumerate(cols):
        out = out.at[:, i].set(c)
    return out


def _finite(cols):
    ok = jnp.isfinite(cols[0])
    for c in cols[1:]:
        ok = ok & jnp.isfinite(c)
    return ok


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]


def _ident_like(q):
    one = jnp.ones_like(q[0])
    zero = jnp.zeros_like(q[0])
    return (one, zero, zero, zero)


# -------------------------------------------------------------------------- the cone
#: float32's share of slack on the swing-twist limit's size and twist range (radians)
#: and on a map's threshold (twice it, on the squared distance) where they decide
#: whether a joint is valid: a float64-valid joint on the rim, rounded to float32, can
#: test a rounding outside, and the correction the float32 search then finds lies
#: hundredths of a degree away (a valid joint moved, to a point outside). 5e-6 rad is
#: 3e-4 degrees, below :func:`_tol_floor`'s float32 resolution.
_F32_SHARE = 5e-6


def _tol_floor(dtype) -> float:
    """Smallest cone tolerance (degrees) a dtype can resolve: float32's rounding puts
    ~1e-5 degrees of noise on the violation of a valid orientation, so in float32 a
    violation below 5e-4 degrees (a 4e-6 change to a quaternion) counts as valid and
    the orientation comes back unchanged; float64 keeps the limiter's own tolerance."""
    return 0.0 if bd.exact_dtype(dtype) else 5e-4


def _angle_deg(rw, rx, ry, rz):
    """The rotation angle (degrees) of a relative quaternion, ``2 atan2(|v|, |w|)``,
    with a gradient that stays finite where ``|v| = 0`` (a joint left as it was: the
    plain square root's infinite slope times 0 made the whole gradient NaN)."""
    n = quat.sqrt_finite_slope(rx * rx + ry * ry + rz * rz, xp=jnp)
    return 2.0 * jnp.arctan2(n, jnp.abs(rw)) * _RAD2DEG


def _cone(q, jp: JointParams):
    """SwingCone.project: ``(moved, out, exact)``, the nearest valid orientation by the
    library's array formula (:func:`~jointlimit.geometry.cone.cone_nearest`), the
    tolerance applied as :func:`~jointlimit.geometry.cone.cone_project_floats` does."""
    out = cone_nearest(_columns(q), jp.axis, jp.twist == "free", jp.half, xp=jnp)
    o = tuple(out[:, i] for i in range(4))
    rw, rx, ry, rz = _mul(_conj(q), o)
    viol = _angle_deg(rw, rx, ry, rz)
    moved = ~(viol <= jnp.maximum(jp.tol, _tol_floor(viol.dtype)))
    return moved, o, jnp.ones_like(moved)


# --------------------------------------------------------------- the swing-twist limit
def _keep(v):
    """``v`` computed once: XLA on CPU otherwise fuses a chain of elementwise work into
    each of its consumers and recomputes it there, broadcasts included (the swing-twist
    search measured ~20x slower without these barriers)."""
    return jax.lax.optimization_barrier(v)


class _KeptNumpy:
    """``jax.numpy`` whose transcendental functions keep their results
    (:func:`_keep`): a cosine of the rim grid ``(1, n)`` is then computed ``n`` times,
    not once per input and grid point."""

    def __getattr__(self, name):
        fn = getattr(jnp, name)
        if name in ("cos", "sin", "arctan2", "sqrt"):
            return lambda *a: _keep(fn(*a))
        return fn


def _on_jax(fn):
    """``fn`` (a formula of :mod:`jointlimit.geometry.swingtwist` on numbers) with
    ``jax.numpy`` in place of NumPy: the same code object, so the same operations in the
    same order, over JAX arrays. (Those formulas are plain arithmetic and NumPy ufuncs on
    numbers, so that numba compiles them for one quaternion and NumPy runs them on
    arrays; JAX traces them the same way.)"""
    env = dict(fn.__globals__)
    env["np"] = _KeptNumpy()
    out = types.FunctionType(fn.__code__, env, fn.__name__, fn.__defaults__, fn.__closure__)
    out.__doc__ = fn.__doc__
    return out


_rim_pq = _on_jax(st_geometry.rim_pq)
_twist_best = _on_jax(st_geometry.twist_best)
_interior = _on_jax(st_geometry.interior_candidate)
_compose_local = _on_jax(st_geometry.compose_local)
_inside_local = _on_jax(st_geometry.inside_local)
_rim_slope = _on_jax(st_geometry.rim_slope)


def _st_nearest(w, x, y, z, jp: JointParams):
    """swingtwist.nearest_floats on limb-frame components ``(M,)``, in static shapes:
    both twist-end candidates, the rim grid for both signs of ``q``, its best
    ``RIM_REFINE`` local maxima ranked as ``nearest_floats`` ranks them (value, then the
    sign, then the grid index, all descending), each refined by the same golden-section
    steps, the best of them (the first of equals) then by the same bisection on the rim
    slope; candidates taken in the same order with the same strict comparison."""
    a, b = jp.st[0], jp.st[1]
    clo, slo, chi, shi = jp.st[4], jp.st[5], jp.st[6], jp.st[7]
    dt = w.dtype
    best = jnp.full(w.shape, -2.0, dt)
    one, zero = jnp.ones_like(w), jnp.zeros_like(w)
    out = (one, zero, zero, zero)
    # (i) twist at an end, swing inside the cone
    for c, s in ((clo, slo), (chi, shi)):
        v, sw, sx, sy = _keep(_interior(w, x, y, z, c, s, a, b))
        cand = (sw * c, sx * c + sy * s, sy * c - sx * s, sw * s)
        take = v > best
        best = jnp.where(take, v, best)
        out = _keep(_where(take, cand, out))
    # (ii) the rim: grid values for both signs, local maxima, the best ones refined
    n = st_geometry.RIM_GRID
    step = 2.0 * math.pi / n
    tg = jnp.arange(n, dtype=dt) * step
    col = (w[:, None], x[:, None], y[:, None], z[:, None])
    p, q, _, _, _, _ = _rim_pq(tg[None, :], a, b, *col)
    vals = jnp.concatenate(
        [_twist_best(p, q, clo, slo, chi, shi)[0], _twist_best(-p, -q, clo, slo, chi, shi)[0]],
        axis=-1,
    )  # (M, 2n): sign si, grid index k at si * n + k
    vals = _keep(vals)
    rows = vals.reshape(-1, 2, n)
    peak = (rows >= jnp.roll(rows, 1, axis=-1)) & (rows >= jnp.roll(rows, -1, axis=-1))
    ranked = jnp.where(peak.reshape(vals.shape), vals, -jnp.inf)
    # top_k puts the lower index first among equals; reversed, that is the higher (si, k)
    r = st_geometry.RIM_REFINE
    top_v, top_j = jax.lax.top_k(ranked[:, ::-1], r)
    idx = 2 * n - 1 - top_j  # (M, r)
    real = jnp.isfinite(top_v)
    sg = 1.0 - 2.0 * (idx // n).astype(dt)
    k = idx % n
    lo_t = (k - 1).astype(dt) * step
    hi_t = (k + 1).astype(dt) * step
    col = (w[:, None], x[:, None], y[:, None], z[:, None])

    def f(t):
        p, q, _, _, _, _ = _rim_pq(t, a, b, *col)
        return _twist_best(sg * p, sg * q, clo, slo, chi, shi)[0]

    gold = st_geometry._GOLD
    t1 = hi_t - gold * (hi_t - lo_t)
    t2 = lo_t + gold * (hi_t - lo_t)

    def body(_, s):
        lo_t, hi_t, t1, t2, f1, f2 = s
        left = f1 >= f2
        hi_t = jnp.where(left, t2, hi_t)
        lo_t = jnp.where(left, lo_t, t1)
        t_new = jnp.where(left, hi_t - gold * (hi_t - lo_t), lo_t + gold * (hi_t - lo_t))
        f_new = f(t_new)
        return (
            lo_t,
            hi_t,
            jnp.where(left, t_new, t2),
            jnp.where(left, t1, t_new),
            jnp.where(left, f_new, f2),
            jnp.where(left, f1, f_new),
        )

    s0 = (lo_t, hi_t, t1, t2, f(t1), f(t2))
    _, _, t1, t2, f1, f2 = jax.lax.fori_loop(0, st_geometry.GOLDEN_STEPS, body, s0)
    t = jnp.where(f1 >= f2, t1, t2)
    fv = jnp.where(f1 >= f2, f1, f2)
    # the best rim maximum (the first of equals), located to rounding
    rim_v = jnp.full(w.shape, -2.0, dt)
    rim_t, rim_s = jnp.zeros_like(w), jnp.ones_like(w)
    for j in range(r):
        take = real[:, j] & (fv[:, j] > rim_v)
        rim_v = jnp.where(take, fv[:, j], rim_v)
        rim_t = jnp.where(take, t[:, j], rim_t)
        rim_s = jnp.where(take, sg[:, j], rim_s)
    sg = rim_s
    t = _refine_rim(rim_t, sg, a, b, (w, x, y, z), (clo, slo, chi, shi))
    p, q, ch, sh, cg, sgm = _keep(_rim_pq(t, a, b, w, x, y, z))
    v, fi = _twist_best(sg * p, sg * q, clo, slo, chi, shi)
    u = jnp.arctan2(sg * q, sg * p)
    low_end = sg * (p * clo + q * slo) >= sg * (p * chi + q * shi)
    cu = jnp.where(fi > 0.5, jnp.cos(u), jnp.where(low_end, clo, chi))
    su = jnp.where(fi > 0.5, jnp.sin(u), jnp.where(low_end, slo, shi))
    cand = _keep(_compose_local(ch, sh, cg, sgm, cu, su))
    take = (rim_v > -2.0) & (_keep(v) > best)
    return _keep(_where(take, cand, out))


def _refine_rim(t, sg, a, b, col, ends):
    """swingtwist.refine_rim_floats in static shapes: the rim maximum near ``t`` by
    bisection on the sign of the rim slope (the geometry's :func:`rim_slope`), a
    ``lax.fori_loop`` of ``REFINE_STEPS`` halvings over ``t +- REFINE_HALF`` (float64) or
    their float32 counterparts (float32's golden section is good to ~2e-4 only); ``t``
    kept where the slope does not change sign across the bracket."""
    f64 = bd.exact_dtype(t.dtype)
    half = st_geometry.REFINE_HALF if f64 else st_geometry.REFINE_HALF_F32
    steps = st_geometry.REFINE_STEPS if f64 else st_geometry.REFINE_STEPS_F32

    def slope(t):
        return _rim_slope(t, sg, a, b, *col, *ends)

    lo, hi = t - half, t + half
    ok = (slope(lo) > 0.0) & (slope(hi) < 0.0)

    def body(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        up = slope(mid) > 0.0
        return jnp.where(up, mid, lo), jnp.where(up, hi, mid)

    lo, hi = jax.lax.fori_loop(0, steps, body, (lo, hi))
    return jnp.where(ok, 0.5 * (lo + hi), t)


#: Inputs searched together: at least this many, or 1/16 of the batch.
_PACK_MIN = 32
#: Inputs searched together over a learned boundary's whole table.
_FULL_CAP = 8


def _only_outside(search, cols, inside, jp, fill=None, cap=None):
    """``search(*cols, jp)`` for the inputs outside only, in static shapes: they are
    gathered (in order) into chunks of ``max(_PACK_MIN, M / 16)`` (or ``cap``) and a loop
    searches as many chunks as there are inputs outside (none where all are inside); the
    last chunk is padded with repeats, whose answers are the same. Each input's answer
    depends on that input alone. Inside inputs get ``fill`` (default ``(1, 0, 0, 0)``)."""
    m = cols[0].shape[0]
    cap = min(m, max(_PACK_MIN, m // 16) if cap is None else cap)
    if fill is None:
        fill = (jnp.ones_like(cols[0]),) + tuple(jnp.zeros_like(c) for c in cols[1:4])
    unit = tuple(fill)
    if m == 0:  # no inputs (an empty batch): nothing to search
        return unit
    outside = ~inside
    order = jnp.argsort(jnp.where(outside, 0, 1), stable=True).astype(jnp.int32)
    chunks = -(-m // cap)
    order = jnp.concatenate([order, order[: chunks * cap - m]])
    n_out = jnp.sum(outside, dtype=jnp.int32)

    def body(i, acc):
        idx = jax.lax.dynamic_slice(order, (i * cap,), (cap,))
        found = search(*(c[idx] for c in cols), jp)
        return tuple(a.at[idx].set(f) for a, f in zip(acc, found, strict=True))

    acc = jax.lax.fori_loop(0, (n_out + cap - 1) // cap, body, unit)
    return _where(inside, unit, acc)


def _swingtwist(q, jp: JointParams):
    """swingtwist.project_floats: ``(moved, out, exact)``."""
    e1, e2, ax = jp.basis[0], jp.basis[1], jp.basis[2]
    w = q[0]
    x = q[1] * e1[0] + q[2] * e1[1] + q[3] * e1[2]
    y = q[1] * e2[0] + q[2] * e2[1] + q[3] * e2[2]
    z = q[1] * ax[0] + q[2] * ax[1] + q[3] * ax[2]
    a, b, lo, hi = jp.st[0], jp.st[1], jp.st[2], jp.st[3]
    if bd.exact_dtype(w.dtype):
        inside = _inside_local(w, x, y, z, a, b, lo, hi) > 0.5
    else:  # float32: within its rounding of the rim counts as inside (_F32_SHARE)
        s = _F32_SHARE
        inside = _inside_local(w, x, y, z, a * (1 + s), b * (1 + s), lo - s, hi + s) > 0.5
    pw, px, py, pz = _keep(_only_outside(_st_nearest, (w, x, y, z), inside, jp))
    ow = pw
    ox = px * e1[0] + py * e2[0] + pz * ax[0]
    oy = px * e1[1] + py * e2[1] + pz * ax[1]
    oz = px * e1[2] + py * e2[2] + pz * ax[2]
    o = (ow, ox, oy, oz)
    o = _where(_dot(o, q) < 0.0, _neg(o), o)
    rw, rx, ry, rz = _mul(_conj(q), o)
    viol = _angle_deg(rw, rx, ry, rz)
    moved = ~inside & ~(viol <= jnp.maximum(jp.tol, _tol_floor(viol.dtype)))
    return moved, o, jnp.ones_like(moved)


# -------------------------------------------------------------------------- the maps
def _sq_dist(x, w):
    """Squared distances ``|x - w|^2``, summed component by component: ``x`` 4 arrays
    ``(M,)``, ``w`` 4 arrays ``(K,)`` (every node) or ``(M, K)`` (nodes per input);
    ``(M, K)``. (Differences over a trailing axis of 4 measured ~10x slower in XLA.)"""
    out = None
    for xi, wi in zip(x, w, strict=True):
        t = xi[:, None] - (wi[None, :] if wi.ndim == 1 else wi)
        out = t * t if out is None else out + t * t
    return out


def _argmin(d2, dmin):
    """``jnp.argmin`` along the last axis (ties: lowest index) as two plain reductions
    (XLA's variadic argmin reduction measured ~3x slower on CPU)."""
    k = d2.shape[-1]
    iota = jnp.arange(k, dtype=jnp.int32)
    return jnp.min(jnp.where(d2 == dmin[..., None], iota, k), axis=-1)


def _nodes(d2, c0, jp: JointParams):
    """Winner first, then runner-ups: indices ``(M, n + 1)`` as output._nodes chooses
    them (ties: lower index first), and their distances."""
    spec = jp.spec
    n = 0 if spec.method == "discrete" else spec.n_nodes
    if n == 0:
        idx = c0[:, None]
    elif spec.method == "geometric" and spec.geometric == "topological":
        cand = jp.neighbours[c0]  # (M, 8)
        dc = jnp.take_along_axis(d2, jnp.maximum(cand, 0), axis=-1)
        dc = jnp.where(cand < 0, jnp.inf, dc)
        pick = jax.lax.top_k(-dc, n)[1]
        picked = jnp.take_along_axis(cand, pick, axis=-1)
        picked = jnp.where(picked < 0, c0[:, None], picked)
        idx = jnp.concatenate([c0[:, None], picked], axis=-1)
    else:
        idx = jax.lax.top_k(-d2, min(n + 1, d2.shape[-1]))[1]
    return idx, jnp.sqrt(jnp.take_along_axis(d2, idx, axis=-1))


def _map_correct(q, jp: JointParams, exact: bool):
    """SOMLimiter._correct_one (the kernels' _som_correct) on unit ``q`` (4 arrays
    ``(M,)``): ``(moved (M,), out (4 arrays), exact (M,))``."""
    w = jp.weights
    wc = tuple(w[:, i] for i in range(4))
    thr2 = jp.thr2
    xc = quat.canonical(_columns(q), xp=jnp)
    x = tuple(xc[:, i] for i in range(4))
    d2 = _sq_dist(x, wc)
    dmin = jnp.min(d2, axis=-1)
    c0 = _argmin(d2, dmin)
    if jp.mode == "target":
        valid = jnp.zeros(dmin.shape, dtype=bool)
    elif bd.exact_dtype(dmin.dtype):
        valid = dmin <= thr2
    else:  # float32: within its rounding of the threshold counts as valid (_F32_SHARE)
        valid = dmin <= thr2 * (1 + 2 * _F32_SHARE)
    idx, d = _nodes(d2, c0, jp)
    target = _combine(jnp, w[idx], d, _columns(x), jp.spec)
    t = tuple(target[:, i] for i in range(4))
    y = _where(_dot(x, t) >= 0.0, t, _neg(t))
    if jp.judge != "boundary" and jp.mode != "target":
        # som.correct.answer_end: an answer past every node's threshold ends at a
        # node's direction (unit, in x's hemisphere)
        far = jnp.min(_sq_dist(y, wc), axis=-1) > thr2
        # som.correct.fallback_node: the winner where its direction is within the
        # threshold of it, else the nearest node whose direction is (the scan of every
        # input against every node skipped for maps whose nodes all reach: trained ones)
        gap = 1.0 - jnp.sqrt(_dot(wc, wc))
        reach = gap * gap <= thr2

        def nearest_reaching():
            near = jnp.argmin(jnp.where(reach[None, :], d2, jnp.inf), axis=-1)
            return jnp.where(reach[c0] | ~jnp.any(reach), c0, near).astype(c0.dtype)

        c1 = jax.lax.cond(jnp.all(reach), lambda: c0, nearest_reaching)
        c = tuple(a[c1] for a in wc)
        n = jnp.sqrt(_dot(c, c))
        c = tuple(a / n for a in c)
        c = _where(_dot(x, c) >= 0.0, c, _neg(c))
        y = _where(far, c, y)
    sure = jnp.ones_like(valid)
    if jp.judge == "boundary" and jp.mode != "target":
        valid, y, sure = _boundary_correct(x, y, c0, jp, exact)
    elif jp.mode == "bisect":
        centre = tuple(c[c0] for c in wc)
        # the arc ends at y / |y| (an answer need not be unit, OutputSpec.normalize)
        yn = jnp.sqrt(_dot(y, y))
        dy = jnp.sqrt(sum((a / yn - b) ** 2 for a, b in zip(y, centre, strict=True)))
        reach = jnp.sqrt(thr2) + jnp.maximum(jnp.sqrt(dmin), dy)
        sure = valid | (reach < jp.radius[c0])

        def halvings(nodes):
            def body(_, lohi):
                lo, hi = lohi
                mid = 0.5 * (lo + hi)
                p = tuple((1.0 - mid) * a + mid * b for a, b in zip(x, y, strict=True))
                pn = jnp.sqrt(_dot(p, p))
                p = tuple(v / pn for v in p)
                inside = jnp.min(_sq_dist(p, nodes), axis=-1) <= thr2
                return jnp.where(inside, lo, mid), jnp.where(inside, mid, hi)

            lo0 = jnp.zeros(dmin.shape, dmin.dtype)
            return jax.lax.fori_loop(0, jp.steps, body, (lo0, jnp.ones_like(lo0)))[1]

        if jp.ball.shape[-1] >= w.shape[0]:  # the ball is the whole map
            hi = halvings(wc)
            sure = jnp.ones_like(valid)
        else:
            cand = jp.ball[c0]  # (M, C)

            def pruned():
                return halvings(tuple(c[cand] for c in wc))

            if exact:
                hi = jax.lax.cond(jnp.all(sure), pruned, lambda: halvings(wc))
            else:
                hi = pruned()
        y = tuple((1.0 - hi) * a + hi * b for a, b in zip(x, y, strict=True))
        yn = jnp.sqrt(_dot(y, y))
        y = tuple(v / yn for v in y)
    y = _where(_dot(y, q) < 0.0, _neg(y), y)
    return ~valid, y, sure


def _boundary_correct(x, y, c0, jp: JointParams, exact: bool):
    """The boundary branch of the kernels' _som_correct (``_bnd_correct``) for canonical
    unit ``x`` with winners ``c0`` and the map's answers ``y`` (``x``'s hemisphere):
    ``(valid, out, sure)``. The winner's piece and its grid neighbours' are tested for
    every input; the others are searched in chunks (:func:`_only_outside`) over the
    winner's list of pieces where it is sure to hold every piece needed
    (:mod:`jointlimit.mjx.boundary`), else (``exact``) over the whole table, those
    inputs gathered again in chunks of :data:`_FULL_CAP`. Mode ``threshold``: an input no
    piece holds goes to ``y``; mode ``bisect``: to boundary.correct_among's point."""
    every = bd.table_pieces(jp.bnd)
    idx = jnp.concatenate([c0[:, None], jp.neighbours[c0]], axis=-1)
    xc = tuple(v[:, None] for v in x)
    quick = jnp.any(bd.holds(bd.gather(every, jnp.maximum(idx, 0)), xc) & (idx >= 0), axis=-1)
    k = jp.bnd.shape[0]

    def run(pc, listed, xs, ys):
        xcol = tuple(v[:, None] for v in xs)
        held = jnp.any(listed & bd.holds(pc, xcol), axis=-1)
        if jp.mode == "bisect":
            out, rmax = bd.correct_among(pc, listed, bd.whole(every), jp.selfheld, xs, ys)
        else:
            out, rmax = ys, jnp.zeros_like(xs[0])
        return held, out, rmax

    def full(x0, x1, x2, x3, y0, y1, y2, y3, win, jp):
        held, out, _ = run(
            bd.whole(every), jnp.ones((1, k), bool), (x0, x1, x2, x3), (y0, y1, y2, y3)
        )
        return (held,) + tuple(out) + (jnp.ones_like(held),)

    def search(x0, x1, x2, x3, y0, y1, y2, y3, win, jp):
        xs, ys = (x0, x1, x2, x3), (y0, y1, y2, y3)
        if k <= jp.plist.shape[-1]:  # the list is the whole table
            return full(*xs, *ys, win, jp)
        cand = jp.plist[win]
        held, out, rmax = run(bd.gather(every, jnp.maximum(cand, 0)), cand >= 0, xs, ys)
        # chord from the winner's centre to x or -x, the nearer (as the kernel)
        pw = bd.gather(every, win)
        sw, _ = bd.side(pw, xs)
        e = tuple(c - sw * v for c, v in zip(pw.c, xs, strict=True))
        delta = jnp.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2] + e[3] * e[3])
        sure = bd.covered(delta, rmax, jp.pradius[win])
        listed = (held,) + tuple(out) + (sure,)
        if not exact:
            return listed
        # the inputs the list cannot serve: over every piece, a few at a time
        return _only_outside(full, xs + ys + (win,), sure, jp, listed, cap=_FULL_CAP)

    true = jnp.ones_like(quick)
    fill = (true,) + tuple(x) + (true,)
    res = _only_outside(search, tuple(x) + tuple(y) + (c0,), quick, jp, fill)
    return res[0], res[1:5], res[5]


def _map(q, jp: JointParams, exact: bool):
    """SOMLimiter.correct for one joint (twist zero, or free about the map's axis)."""
    if jp.twist != "free":
        return _map_correct(q, jp, exact)
    swing, twist = quat.swing_twist(_columns(q), jp.axis, xp=jnp)
    s = tuple(swing[:, i] for i in range(4))
    t = tuple(twist[:, i] for i in range(4))
    moved, out, sure = _map_correct(s, jp, exact)
    r = _mul(out, t)
    r = _where(_dot(r, q) < 0.0, _neg(r), r)
    return moved, r, sure


# ------------------------------------------------------------------------- the limit
def limit(params: LimitParams, qpos, qvel):
    """Correct the governed joints of ``qpos (..., nq)`` and ``qvel (..., nv)``.

    Pure and static-shaped: safe under ``jax.jit`` and ``jax.vmap`` (over the states, and
    over the parameters for per-world limits, :func:`stack_params`). Computes in the
    dtype of ``qpos`` (float32, or float64 with ``jax_enable_x64``).

    Returns:
        ``(qpos, qvel, info)``; ``info`` holds ``moved (..., nj)`` (joints corrected),
        ``correction_deg (..., nj)`` (the rotation each correction made, 0 where none),
        ``exact (..., nj)`` (False where a map's bisection could not be sure from the
        winner's ball alone; with ``params.exact`` the whole map was searched then) and
        ``failed (...)`` (a non-finite or zero joint quaternion, or a non-finite
        correction: that world was left unchanged).

    Raises:
        MJXLimitError: (at trace time) ``qpos``/``qvel`` of the wrong shape or dtype, or
            params stacked for several worlds (:func:`stack_params`) outside ``vmap``.
    """
    if not isinstance(params, LimitParams):
        raise MJXLimitError(f"params must be a LimitParams; got {type(params).__name__}")
    problem = params_problem(params)
    if problem:
        raise MJXLimitError(f"params: {problem} (make them with limit_params)")
    check_world_axis(  # (under vmap the axis is gone)
        params,
        False,
        "map the limit over the worlds, jax.vmap(limit)(params, qpos, qvel), or use "
        "limited_step(..., per_world=True)",
    )
    qpos, qvel = _numbers(qpos, "qpos"), _numbers(qvel, "qvel")
    if qpos.ndim < 1 or qpos.shape[-1] != params.nq:
        raise MJXLimitError(f"qpos must have shape (..., {params.nq}); got {qpos.shape}")
    if qvel.shape != qpos.shape[:-1] + (params.nv,):
        raise MJXLimitError(
            f"qvel must have shape {qpos.shape[:-1] + (params.nv,)}; got {qvel.shape}"
        )
    if not jnp.issubdtype(qpos.dtype, jnp.floating):
        raise MJXLimitError(f"qpos must hold floats; got {qpos.dtype}")
    if jnp.finfo(qpos.dtype).bits < 32:  # the limit computes in qpos's dtype
        raise MJXLimitError(
            f"qpos must hold float32 or float64; got {qpos.dtype}, whose rounding "
            "(a few hundredths of a degree and more) leaves corrected joints outside"
        )
    if jnp.issubdtype(qvel.dtype, jnp.complexfloating):  # the cast would drop its imaginary part
        raise MJXLimitError(f"qvel must hold real numbers; got {qvel.dtype}")
    lead = qpos.shape[:-1]
    qp = qpos.reshape(-1, params.nq)
    qv = qvel.reshape(-1, params.nv).astype(qpos.dtype)
    dt = qp.dtype
    new_q, new_v = qp, qv
    moved_all, angle_all, sure_all = [], [], []
    failed = jnp.zeros(qp.shape[:1], dtype=bool)
    for jp in params.joints:
        qa, va = jp.qadr, jp.vadr
        q0 = tuple(qp[:, qa + i] for i in range(4))
        n2 = _dot(q0, q0)
        bad = ~jnp.isfinite(n2) | (n2 < 1e-24)
        # attach._checked_joint_quat: normalised only where needed (unit inputs keep
        # their bits); a bad one is replaced to keep NaN out, and its world flagged
        need = (jnp.abs(n2 - 1.0) > 1e-12) & ~bad
        scale = jnp.where(need, jnp.sqrt(n2), 1.0)
        q = _where(need, tuple(v / scale for v in q0), q0)
        q = _where(bad, _ident_like(q0), q)
        p = tuple(jp.p[i].astype(dt) for i in range(4))
        a = tuple(jp.a[i].astype(dt) for i in range(4))
        qm = frames.to_map_floats(p, a, q)  # plain arithmetic: it runs on columns
        if jp.kind == "cone":
            moved, o, sure = _cone(qm, _cast(jp, dt))
        elif jp.kind == "swingtwist":
            moved, o, sure = _swingtwist(qm, _cast(jp, dt))
        else:
            moved, o, sure = _map(qm, _cast(jp, dt), params.exact)
        same = (o[0] == qm[0]) & (o[1] == qm[1]) & (o[2] == qm[2]) & (o[3] == qm[3])
        moved = moved & ~same & ~bad
        o = frames.from_map_floats(p, a, o)
        o = _where(_dot(o, q) < 0.0, _neg(o), o)
        bad = bad | (moved & ~_finite(o))
        rel = _mul(_conj(q), o)
        angle_all.append(jnp.where(moved, _angle_deg(*rel), 0.0))
        failed = failed | bad
        for i in range(4):
            new_q = new_q.at[:, qa + i].set(jnp.where(moved, o[i], new_q[:, qa + i]))
        if params.clip_velocity:
            om = tuple(qv[:, va + i] for i in range(3))
            # finite and at most MAX_RATE, as the numba engine takes them (NaN fails)
            cap = min(frames.MAX_RATE, float(jnp.finfo(dt).max))  # float32: finite
            rates = (jnp.abs(om[0]) <= cap) & (jnp.abs(om[1]) <= cap) & (jnp.abs(om[2]) <= cap)
            bad = bad | (moved & ~rates)
            jc = _cast(jp, dt)
            cw = frames.clip_velocity(
                _columns(o), _columns(om), jc.limb, jc.ndir, jp.holds_twist, xp=jnp
            )
            # float32's range is narrower: a clip that overflows is refused alike
            bad = bad | (moved & ~jnp.all(jnp.isfinite(cw), axis=-1))
            failed = failed | bad
            for i in range(3):
                new_v = new_v.at[:, va + i].set(jnp.where(moved, cw[:, i], new_v[:, va + i]))
        moved_all.append(moved)
        sure_all.append(sure | ~moved)
    new_q = jnp.where(failed[:, None], qp, new_q)
    new_v = jnp.where(failed[:, None], qv, new_v)
    moved = jnp.stack(moved_all, axis=-1) & ~failed[:, None]
    info = {
        "moved": moved.reshape(lead + (len(params.joints),)),
        "correction_deg": jnp.where(moved, jnp.stack(angle_all, axis=-1), 0.0).reshape(
            lead + (len(params.joints),)
        ),
        "exact": jnp.stack(sure_all, axis=-1).reshape(lead + (len(params.joints),)),
        "failed": failed.reshape(lead),
    }
    return new_q.reshape(qpos.shape), new_v.reshape(qvel.shape), info


#: The JointParams kinds :func:`limit` runs.
KINDS = ("cone", "swingtwist", "map")
_JUDGES = ("threshold", "boundary")


def check_world_axis(params: LimitParams, per_world: bool, fix: str, make: str = "") -> None:
    """``per_world`` params carry a leading world axis (:func:`stack_params`) on every
    joint's leaves, others none; else :class:`MJXLimitError`, with ``fix`` (how to pass
    stacked params) or ``make`` (how to stack them) in its message."""
    for jp in params.joints:
        nd = len(getattr(jp.p, "shape", ()))
        if per_world and nd != 2:
            raise MJXLimitError(f"per_world=True needs params with a leading world axis {make}")
        if not per_world and nd != 1:
            raise MJXLimitError(f"these params carry a world axis (stack_params): {fix}")


def params_problem(params: LimitParams) -> str | None:
    """What makes ``params`` unfit for :func:`limit`, or None: :func:`limit_params` makes
    fit ones, and a copy edited by hand (``dataclasses.replace``) is checked here, at
    trace time, on its static fields and its leaves' shapes. A kind, mode or judge the
    limit does not know would run another branch's arithmetic on its arrays, and a
    column address past ``nq``/``nv`` would be clamped by JAX's indexing: another joint's
    columns read and written, not an error."""
    for name in ("nq", "nv"):
        v = getattr(params, name)
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 0:
            return f"{name} must be a non-negative integer; got {v!r}"
    if not isinstance(params.joints, tuple):
        return f"joints must be a tuple of JointParams; got {type(params.joints).__name__}"
    seen = {}
    for k, jp in enumerate(params.joints):
        if not isinstance(jp, JointParams):
            return f"joints[{k}] must be a JointParams; got {type(jp).__name__}"
        label = f"joint {jp.name!r}" if isinstance(jp.name, str) and jp.name else f"joints[{k}]"
        for field, choices in (
            ("kind", KINDS),
            ("twist", TWIST_MODES),
            ("mode", SOM_MODES),
            ("judge", _JUDGES),
        ):
            v = getattr(jp, field)
            if not isinstance(v, str) or v not in choices:
                return f"{label}: {field} must be one of {', '.join(choices)}; got {v!r}"
        for field, width, total in (("qadr", 4, params.nq), ("vadr", 3, params.nv)):
            v = getattr(jp, field)
            if isinstance(v, bool) or not isinstance(v, int | np.integer):
                return f"{label}: {field} must be an integer; got {v!r}"
            if not 0 <= v <= total - width:
                return (
                    f"{label}: {field} {v} leaves no room for its {width} columns in "
                    f"{'qpos' if field == 'qadr' else 'qvel'} of {total}"
                )
        if jp.qadr in seen:
            return f"{label} and {seen[jp.qadr]} share qpos columns from {jp.qadr}"
        seen[jp.qadr] = label
        if isinstance(jp.steps, bool) or not isinstance(jp.steps, int | np.integer) or jp.steps < 0:
            return f"{label}: steps must be a non-negative integer; got {jp.steps!r}"
        problem = _leaf_problem(jp)
        if problem:
            return f"{label}: {problem}"
    return None


def _leaf_problem(jp: JointParams) -> str | None:
    """The first of ``jp``'s leaves its kind uses whose trailing shape is not the one
    :func:`limit_params` gives it (``K`` the map's nodes, one size for every leaf), or a
    map's ``spec`` that is not an :class:`OutputSpec`; None if all are."""
    want = {"p": (4,), "a": (4,), "limb": (3,), "ndir": (3,), "axis": (3,)}
    if jp.kind == "cone":
        want.update(half=(), tol=())
    elif jp.kind == "swingtwist":
        want.update(basis=(3, 3), st=(8,))
    else:
        if not isinstance(jp.spec, OutputSpec):
            return f"spec must be an OutputSpec; got {type(jp.spec).__name__}"
        want.update(thr2=(), weights=("K", 4), neighbours=("K", 8), ball=("K", None))
        want.update(radius=("K",))
        if jp.judge == "boundary":
            want.update(bnd=("K", None), plist=("K", None), pradius=("K",), selfheld=("K",))
    # one world's leaves, or every leaf with the same leading world axis (stack_params:
    # check_world_axis then says where such params belong)
    lead = len(getattr(jp.p, "shape", ())) - 1
    lead = lead if lead in (0, 1) else 0
    nodes = None
    for field, dims in want.items():
        shape = getattr(getattr(jp, field), "shape", None)
        ok = shape is not None and len(shape) == lead + len(dims)
        for d, n in zip(dims, tuple(shape)[lead:], strict=True) if ok else ():
            if d == "K":
                nodes = n if nodes is None else nodes
                ok = ok and n == nodes and n > 0
            elif d is not None:
                ok = ok and n == d
        if not ok:
            sizes = ", ".join("K" if d == "K" else "any" if d is None else str(d) for d in dims)
            return (
                f"{field} must have shape ({sizes}{',' if len(dims) == 1 else ''})"
                f"{', K the map node count, one for every node leaf' if 'K' in dims else ''}; got "
                f"shape {shape}"
            )
    return None


def _numbers(x, name: str):
    """``x`` as a JAX array, checked (where it is not one already: a traced one is) to
    hold numbers, not strings or objects."""
    if not isinstance(x, jax.Array):
        try:
            kind = np.asarray(x).dtype.kind
        except (TypeError, ValueError) as exc:  # ragged
            raise MJXLimitError(f"{name} must be an array of numbers: {exc}") from None
        if kind not in "biufc":
            raise MJXLimitError(f"{name} must be an array of numbers; got {type(x).__name__}")
    return jnp.asarray(x)


def _cast(jp: JointParams, dt) -> JointParams:
    """The joint's float leaves in the computation's dtype (indices left alone)."""
    return jax.tree_util.tree_map(
        lambda v: v.astype(dt) if jnp.issubdtype(v.dtype, jnp.floating) else v, jp
    )
