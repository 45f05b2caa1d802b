"""The limiter protocol shared by the analytic limiters and the map-based ones.

The limiter protocol
--------------------
A limiter answers three questions about unit quaternions ``q (..., 4)`` (w first) in its
*map frame* (:mod:`jointlimit.geometry.frames` places that frame in a joint):

* ``correct(q)``: a unit quaternion in the same hemisphere as ``q`` (so a simulation's
  ``qpos`` never flips sign), valid according to the limiter; a valid input comes back
  unchanged, bit for bit;
* ``is_valid(q)``: bool ``(...)``;
* ``violation(q)``: degrees ``(...)``, 0 where valid.

That is all :class:`Limiter` requires, and all the Python engine needs. Two attributes
are optional and read where present (:func:`limiter_axis`, :func:`holds_twist`, which
``jointlimit.runtime.attach`` re-exports):

* ``axis``: the limb axis of the map frame, a unit 3-vector (any sequence of 3 floats:
  a tuple for :class:`~jointlimit.geometry.cone.SwingCone`, a float64 array for
  :class:`SOMLimiter`); ``+z`` where absent;
* ``holds_twist``: bool, True where the valid set has zero twist about ``axis`` (the
  velocity clip then removes the twist rate as well); False where absent.

The compiled engines (the numba kernels, the JAX limiters) run a limiter from numbers,
not by calling it. A limiter they can run (:class:`EngineLimiter`) also has

* ``kind``: a string naming the formula the engine runs: ``"cone"``
  (:class:`~jointlimit.geometry.cone.SwingCone`), ``"som"`` (:class:`SOMLimiter`),
  ``"swingtwist"`` (the analytic swing-twist limit). A limiter whose ``kind`` is one of
  these promises that its ``correct`` is that formula with the parameters below. The
  engines count a kind only where the limiter's own class (or the object) declares it:
  a subclass inherits no kind, since it may change ``correct``; one that keeps the
  formula opts in by declaring ``kind`` again;
* ``engine_params()``: a frozen dataclass of plain arrays, floats, ints and bools, all
  the engine reads: :class:`~jointlimit.geometry.cone.ConeParams` for a cone,
  :class:`SOMParams` for a map. The engines read nothing else from the limiter (no
  private attributes); ids of named choices are their index in the public tuples
  (:data:`SOM_MODES`, :data:`~jointlimit.som.output.METHODS`,
  :data:`~jointlimit.som.output.GEOMETRIC_VARIANTS`).

A limiter without ``kind`` (or with another one) runs on the Python engine only;
``engine="numba"`` refuses it with an error naming it, and ``engine="auto"`` picks Python.

:class:`~jointlimit.geometry.cone.SwingCone` is the exact one. :class:`SOMLimiter` answers from a
trained map (method.md, point 8) in one of three modes (:data:`SOM_MODES`):

``target``
    every input goes to the map's answer (the paper's usage);
``threshold``
    inputs whose distance to the map is within its calibrated threshold count as valid
    and are left alone; the others go to the map's answer;
``bisect``
    as ``threshold``, but an invalid input only moves along the geodesic toward the
    answer until it is within the threshold (Herda et al.'s correction by dichotomy).

A map with a learned boundary (:mod:`jointlimit.som.boundary`, fitted with the map by
:func:`~jointlimit.som.fit.fit_cone_map`) replaces the threshold in ``threshold`` and
``bisect``: an orientation is valid when one of the map's pieces holds it, and ``bisect``
moves an invalid one to the nearest accepted orientation it finds
(:func:`~jointlimit.som.boundary.correct_outside`). ``boundary=False`` keeps the threshold.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, ClassVar, Protocol, runtime_checkable

import numpy as np

from ..errors import Error
from ..geometry import quaternion as quat
from ..geometry.arrays import real_array, real_number
from ..geometry.cone import TWIST_MODES
from . import boundary as bnd
from . import correct as corr
from .output import (
    GEOMETRIC_VARIANTS,
    METHODS,
    OutputSpec,
    answer_one,
    grid_neighbours,
    nearest_distance,
    output,
)

if TYPE_CHECKING:  # the training module loads JAX, which the per-step path must not
    from .network import SOM

__all__ = [
    "ENGINE_KINDS",
    "EngineLimiter",
    "Limiter",
    "LimiterError",
    "LimiterTypeError",
    "SOMLimiter",
    "SOMParams",
    "SOM_MODES",
    "ONTO",
    "calibrate_threshold",
    "holds_twist",
    "limiter_axis",
    "limiter_problem",
]


class LimiterError(Error, ValueError):
    """Arguments a map limiter cannot work with: an unknown mode or twist, a bad
    threshold or boundary, a mode that needs a threshold the map lacks."""


class LimiterTypeError(Error, TypeError):
    """An argument of a map limiter of the wrong type (the map, its output spec)."""


#: The ``kind`` strings of the limiter protocol (the formulas compiled engines know).
ENGINE_KINDS: tuple[str, ...] = ("cone", "som", "swingtwist")

SOM_MODES: tuple[str, ...] = ("target", "threshold", "bisect")
#: Where a map limiter's corrections go (``SOMLimiter(onto=...)``).
ONTO: tuple[str, ...] = ("accepted", "core")


def _one_of(value, allowed: tuple[str, ...], name: str) -> str:
    """``value`` where it is one of the names ``allowed`` (a string: an array or list
    holding one would pass ``in`` element by element), else one LimiterError."""
    if not isinstance(value, str) or value not in allowed:
        raise LimiterError(f"{name} must be one of {allowed}; got {value!r}")
    return value


#: Largest twist (degrees) a node may carry about the map's axis for ``twist="free"``:
#: such a limiter splits off the input's twist and judges its swing against the nodes,
#: which only pure swings can answer (rounding of a trained swing map: ~1e-13°).
FREE_TWIST_TOL_DEG = 1e-6

#: Smallest validity threshold a map limiter judges by (an R^4 distance, about 1e-4°).
#: Below it a bisected correction, which ends on the threshold's edge, lies past it by
#: float rounding, so the limiter would judge its own corrections invalid.
MIN_THRESHOLD = 1e-6


def max_node_twist_deg(weights, axis) -> float:
    """The largest twist (degrees) about ``axis`` that a map's nodes carry: 0 for a map
    trained on pure swings, tens of degrees for one learned from whole orientations."""
    w = np.asarray(weights, dtype=np.float64).reshape(-1, 4)
    a = np.asarray(axis, dtype=np.float64)
    along = np.abs(w[:, 1:] @ a)
    return float(np.degrees(2.0 * np.max(np.arctan2(along, np.abs(w[:, 0])), initial=0.0)))


#: Inputs at least this many at once go through the jitted JAX path by default.
JAX_MIN_BATCH = 2048
# 16 halvings place the boundary within 2^-16 of the arc (0.001 deg on a 60 deg arc).
_BISECT_STEPS = 16


@runtime_checkable
class Limiter(Protocol):
    """Anything that can correct, classify and measure orientations (the module
    docstring gives the contract and the optional ``axis`` / ``holds_twist``)."""

    def correct(self, q) -> np.ndarray: ...

    def is_valid(self, q) -> np.ndarray: ...

    def violation(self, q) -> np.ndarray: ...


def limiter_problem(obj) -> str | None:
    """Why ``obj`` is no :class:`Limiter` (None where it is one): a limiter is an object
    with ``correct``, ``is_valid`` and ``violation``; a limiter *class* has them too, as
    unbound functions, and is told apart."""
    if isinstance(obj, type):
        return f"limiter must be a limiter object; got the class {obj.__name__} (call it)"
    if not isinstance(obj, Limiter):
        return f"limiter must implement correct/is_valid/violation; got {type(obj).__name__}"
    return None


@runtime_checkable
class EngineLimiter(Limiter, Protocol):
    """A :class:`Limiter` that the compiled engines can run from its numbers alone."""

    kind: str | None
    axis: object
    holds_twist: bool

    def engine_params(self): ...


def limiter_axis(limiter) -> np.ndarray:
    """The unit limb axis of a limiter's map frame, float64 ``(3,)``: its ``axis``
    attribute (the limiter protocol), ``+z`` if it has none.

    Raises:
        ValueError: an ``axis`` that is not a finite non-zero 3-vector.
    """
    axis = getattr(limiter, "axis", None)
    if axis is None:
        return np.array([0.0, 0.0, 1.0])
    try:
        a = real_array(axis, "axis", LimiterError, copy=True)
    except LimiterError:
        a = np.zeros(0)  # (refused below, with the limiter's name)
    if a.shape != (3,) or not np.all(np.isfinite(a)) or np.linalg.norm(a) < 1e-12:
        raise LimiterError(
            f"limiter {type(limiter).__name__}: axis must be a finite non-zero 3-vector; "
            f"got {axis!r}"
        )
    return a / np.linalg.norm(a)


def holds_twist(limiter) -> bool:
    """True if the limiter's valid set has zero twist (the paper's model): its
    ``holds_twist`` attribute (the limiter protocol), False if it has none."""
    return bool(getattr(limiter, "holds_twist", False))


@dataclasses.dataclass(frozen=True, eq=False)
class SOMParams:
    """What an engine needs to run a :class:`SOMLimiter` (:meth:`SOMLimiter.engine_params`).

    Arrays are float64 / int64 and read-only.

    Attributes:
        weights: ``(K, 4)`` node weights; ``sq_norms``: ``(K,)`` their squared norms.
        rows, cols: the grid; ``cols`` is 0 where ``rows * cols != K`` (no grid).
        neighbours: ``(K, 8)`` grid neighbours (-1 past the edge, all -1 with no grid).
        threshold: the validity threshold (R^4 distance), or None (mode ``target``).
        mode_id: index in :data:`SOM_MODES`; ``method_id`` in ``output.METHODS``;
            ``geometric_id`` in ``output.GEOMETRIC_VARIANTS``.
        n_nodes: runner-ups; ``literal``: eq 7 as printed; ``normalize``: unit answers.
        free_twist: True for ``twist="free"``; ``axis``: the limb axis ``(3,)``.
        bisect_steps: halvings of the bisection (mode ``bisect``).
        boundary: the learned boundary's table ``(K, boundary.ROW)`` where the limiter
            judges by it (modes ``threshold``/``bisect``), else None.
    """

    weights: np.ndarray
    sq_norms: np.ndarray
    rows: int
    cols: int
    neighbours: np.ndarray
    threshold: float | None
    mode_id: int
    method_id: int
    geometric_id: int
    n_nodes: int
    literal: bool
    normalize: bool
    free_twist: bool
    axis: np.ndarray
    bisect_steps: int
    boundary: np.ndarray | None = None


def calibrate_threshold(som: SOM, data, quantile: float = 1.0) -> float:
    """Validity threshold: the ``quantile`` of training patterns' distances to the map.

    With ``quantile=1`` every training pattern counts as valid.
    """
    from .network import SOM, check_patterns

    if not isinstance(som, SOM):
        raise LimiterTypeError(f"som must be a SOM; got {type(som).__name__}")
    if isinstance(quantile, bool | np.bool_) or not isinstance(quantile, int | float | np.floating):
        raise LimiterError(f"quantile must be a number in (0, 1]; got {quantile!r}")
    if not 0.0 < quantile <= 1.0:
        raise LimiterError(f"quantile must be in (0, 1]; got {quantile!r}")
    x = check_patterns(data)
    return float(np.quantile(nearest_distance(som.weights, x), quantile))


class SOMLimiter:
    """A trained map used as a joint limiter.

    Args:
        som: the trained map.
        spec: how the map answers (default: geometric, topological, 2 runner-ups).
        mode: one of :data:`SOM_MODES` (default ``"bisect"``).
        threshold: validity threshold on the R^4 distance to the map; defaults to the
            map's calibrated ``som.threshold``. Needed by every mode but ``target`` and
            by :meth:`is_valid`.
        twist: ``"zero"`` (default, the paper's model): the map sees whole quaternions,
            so twist is pulled toward the training data's zero twist; ``"free"``:
            ``q = swing * twist`` about the map's limb axis, the map limits the swing
            and the twist is kept (method.md, point 9), as a simulated ball joint needs.
        boundary: the learned boundary to judge by (modes ``threshold``/``bisect``):
            None (default) takes the map's own (``som.boundary``) where it has one;
            False keeps the global threshold.
        onto: where mode ``bisect`` with a learned boundary puts an invalid pose:
            ``"accepted"`` (default), the nearest accepted orientation, as a simulation
            needs (a joint held on the edge of what counts as valid); ``"core"``, the
            nearest orientation of the boundary's core
            (:attr:`~jointlimit.som.boundary.Boundary.core`, inside the accepted region
            by most of the margin), for judging recorded poses: the suggested pose is
            one the training samples support. A core limiter runs in the Python path
            only (:meth:`engine_params` refuses it).
    """

    def __init__(
        self,
        som: SOM,
        spec: OutputSpec | None = None,
        *,
        mode: str = "bisect",
        threshold: float | None = None,
        twist: str = "zero",
        boundary=None,
        onto: str = "accepted",
    ):
        from .network import SOM, check_node_norms  # a SOM exists: its module is loaded

        if not isinstance(som, SOM):
            raise LimiterTypeError(
                f"som must be a jointlimit.som.network.SOM; got {type(som).__name__}"
            )
        check_node_norms(
            som.weights,
            LimiterError,
            "; a correction toward such a node is no orientation (a zero weight is no "
            "rotation): train with other settings",
        )
        self.som = som
        self.spec = OutputSpec() if spec is None else spec
        if not isinstance(self.spec, OutputSpec):
            raise LimiterTypeError(f"spec must be an OutputSpec; got {type(self.spec).__name__}")
        self.mode = _one_of(mode, SOM_MODES, "mode")
        n_used = 0 if self.spec.method == "discrete" else self.spec.n_nodes
        if n_used + 1 > len(som.weights):
            raise LimiterError(
                f"the output {self.spec.label} combines the winner and {n_used} runner-ups, "
                f"but the map has only {len(som.weights)} nodes; give at most "
                f"{len(som.weights) - 1} runner-ups"
            )
        thr = som.threshold if threshold is None else threshold
        if thr is not None:
            thr = real_number(thr, "threshold", LimiterError, minimum=0.0)
        if boundary is None:
            boundary = getattr(som, "boundary", None)
        elif boundary is False:
            boundary = None
        elif not isinstance(boundary, bnd.Boundary) or boundary.n_nodes != len(som.weights):
            raise LimiterError(
                f"boundary must be None, False or a Boundary of {len(som.weights)} nodes; "
                f"got {boundary!r}"
            )
        if thr is not None and thr < MIN_THRESHOLD and boundary is None:
            raise LimiterError(
                f"threshold {thr:.3g} is below {MIN_THRESHOLD:g}, the smallest a limiter "
                "judges by: its corrections, which end on the threshold's edge, would lie "
                "past it by float rounding (a map calibrated on its own nodes?)"
            )
        if thr is None and mode != "target" and boundary is None:
            raise LimiterError(
                f"mode {mode!r} needs a validity threshold or a learned boundary: this map "
                "has neither; pass threshold=... or use mode='target'"
            )
        self.threshold = None if thr is None else float(thr)
        #: The learned boundary judged by (None: the threshold, or mode ``target``).
        self.boundary = None if mode == "target" else boundary
        self._tab = None if self.boundary is None else self.boundary.table
        self.onto = _one_of(onto, ONTO, "onto")
        # the table corrections go onto (the accepted one, or the boundary's core)
        self._onto_tab = self._tab
        if onto == "core" and self.boundary is not None:
            self._onto_tab = self.boundary.core_table
        self.twist = _one_of(twist, TWIST_MODES, "twist")
        cone = som.cone
        #: The map's limb axis (the axis its training swings were about).
        if cone is not None:
            self.axis = cone.axis_array
        elif som.source and som.source.get("limb_axis") is not None:
            self.axis = quat.unit_vector(som.source["limb_axis"], name="limb_axis")
        else:
            self.axis = np.array([0.0, 0.0, 1.0])
        self._axis_f = tuple(self.axis.tolist())
        if self.twist == "free":
            carried = max_node_twist_deg(som.weights, self.axis)
            if carried > FREE_TWIST_TOL_DEG:
                raise LimiterError(
                    "twist='free' needs a map of pure swings about its axis (it judges "
                    f"the swing alone); this map's nodes carry up to {carried:.1f}° of "
                    "twist (a map learned from whole orientations, twist and all): use "
                    "twist='zero'"
                )
        self._w = np.asarray(som.weights, dtype=np.float64)
        self._w2 = np.sum(self._w * self._w, axis=-1)
        self._wt = np.column_stack([self._w, self._w2])  # the rows som.correct reads
        self._neighbours = grid_neighbours(som.rows, som.cols)

    #: The engine kind (see the module docstring).
    kind: ClassVar[str | None] = "som"

    @property
    def holds_twist(self) -> bool:
        """True where the map judges whole quaternions (``twist="zero"``): valid
        orientations have the training data's zero twist."""
        return self.twist == "zero"

    def engine_params(self) -> SOMParams:
        """The map's parameters for an engine (numba, JAX): see :class:`SOMParams`.

        Raises:
            LimiterError: a limiter that corrects onto its boundary's core (``onto``):
                the engines correct onto the accepted region."""
        if self._onto_tab is not self._tab:
            raise LimiterError(
                "a map limiter with onto='core' runs in the Python path only (it judges "
                "recorded poses); the engines correct onto the accepted region: use "
                "onto='accepted'"
            )
        k = len(self._w)
        grid = self.som.rows * self.som.cols == k
        nb = grid_neighbours(self.som.rows, self.som.cols)
        if not grid:
            nb = np.full((k, 8), -1, dtype=np.int64)
        spec = self.spec

        def frozen(a, dtype):
            a = np.array(a, dtype=dtype)
            a.setflags(write=False)
            return a

        return SOMParams(
            weights=frozen(self._w, np.float64),
            sq_norms=frozen(self._w2, np.float64),
            rows=int(self.som.rows),
            cols=int(self.som.cols) if grid else 0,
            neighbours=frozen(nb, np.int64),
            threshold=self.threshold,
            mode_id=SOM_MODES.index(self.mode),
            method_id=METHODS.index(spec.method),
            geometric_id=GEOMETRIC_VARIANTS.index(spec.geometric),
            n_nodes=spec.n_nodes,
            literal=spec.weighting == "literal",
            normalize=bool(spec.normalize),
            free_twist=self.twist == "free",
            axis=frozen(self.axis, np.float64),
            bisect_steps=_BISECT_STEPS,
            boundary=None if self._tab is None else frozen(self._tab, np.float64),
        )

    def __repr__(self) -> str:
        return (
            f"SOMLimiter({self.spec.label}, mode={self.mode!r}, twist={self.twist!r}, "
            f"threshold={self.threshold}, boundary={self.boundary is not None}, "
            f"onto={self.onto!r})"
        )

    def _swing(self, q) -> np.ndarray:
        """What the map judges: ``q`` itself, or its swing part when twist is free."""
        q = quat.as_unit(q)
        return quat.swing_twist(q, self.axis)[0] if self.twist == "free" else q

    # -- answers ---------------------------------------------------------------------------
    def target(self, q, *, backend: str | None = None) -> np.ndarray:
        """The map's answer for each ``q`` (for its swing, twist kept, when twist is
        free), in ``q``'s hemisphere."""
        q = quat.as_unit(q)
        if self.twist == "free":
            swing, twist = quat.swing_twist(q, self.axis)
            ans = self._answer(quat.canonical(swing), backend)
            return quat.same_hemisphere(quat.multiply(ans, twist), q)
        return quat.same_hemisphere(self._answer(quat.canonical(q), backend), q)

    def _answer(self, x: np.ndarray, backend: str | None) -> np.ndarray:
        if backend is None:
            backend = "jax" if x.size // 4 >= JAX_MIN_BATCH else "numpy"
        return output(
            self._w, x, self.spec, rows=self.som.rows, cols=self.som.cols, backend=backend
        )

    def distance(self, q) -> np.ndarray:
        """R^4 distance from each (sign-canonicalised) ``q`` (its swing, with twist
        free) to its winner."""
        return nearest_distance(self._w, quat.canonical(self._swing(q)))

    def _need_threshold(self) -> float:
        if self.threshold is None:
            raise LimiterError("this limiter has no validity threshold (map not calibrated)")
        return self.threshold

    # -- the Limiter protocol ----------------------------------------------------------
    def is_valid(self, q) -> np.ndarray:
        if self._tab is not None:
            x = quat.canonical(self._swing(q))
            return bnd.holds_batch(self._tab, x.reshape(-1, 4)).reshape(x.shape[:-1])
        return self.distance(q) <= self._need_threshold()

    def correct(self, q, *, backend: str | None = None) -> np.ndarray:
        if backend not in (None, "numpy", "jax"):  # (a boundary's paths never read it)
            raise LimiterError(f"backend must be None, 'numpy' or 'jax'; got {backend!r}")
        out = self._correct(q, backend)
        if isinstance(q, np.ndarray) and np.may_share_memory(out, q):
            return out.copy()  # a valid pose comes back equal, never as the caller's array
        return out

    def _correct(self, q, backend: str | None) -> np.ndarray:
        if self._tab is not None and self.mode != "target":
            return self._correct_rows(q)
        if self.twist == "free":
            q = quat.as_unit(q)
            if q.shape == (4,) and backend is None:
                return self._correct_free_one(q)
            swing, twist = quat.swing_twist(q, self.axis)
            out = self._correct_whole(swing, backend)
            unchanged = np.all(out == swing, axis=-1)[..., None]
            return np.where(unchanged, q, quat.same_hemisphere(quat.multiply(out, twist), q))
        return self._correct_whole(q, backend)

    def _correct_rows(self, q) -> np.ndarray:
        """The learned boundary's correction of any batch, row by row as one pose takes
        it (:meth:`_correct_one`, :meth:`_correct_free_one`), so that no answer depends on
        the batch it came in (nor on the engine: the kernels run the same floats). The
        accepted rows are found at once (:func:`~jointlimit.som.boundary.holds_batch`,
        the same arithmetic as the single pose's test) and come back bit for bit; the
        map's answer is :func:`~jointlimit.som.output.answer_one`'s in float64 (the
        ``backend`` argument does not apply)."""
        q = quat.as_unit(q)
        if q.shape == (4,):
            return self._correct_free_one(q) if self.twist == "free" else self._correct_one(q)
        flat = q.reshape(-1, 4)
        if self.twist == "free":
            axis = self._axis_f
            s = np.array([quat.swing_twist_floats(r, axis)[0] for r in flat.tolist()])
        else:
            s = flat
        s = s.reshape(-1, 4)
        x = quat.canonical(s)
        out = flat.copy()
        one = self._correct_free_one if self.twist == "free" else self._correct_one
        for i in np.flatnonzero(~bnd.holds_batch(self._tab, x)):
            out[i] = one(flat[i])
        return out.reshape(q.shape)

    def _correct_free_one(self, q: np.ndarray) -> np.ndarray:
        """The twist-free correction of one quaternion, swing-twist done in floats."""
        qf = q.tolist()
        swing, twist = quat.swing_twist_floats(qf, self._axis_f)
        s = np.array(swing)
        out = self._correct_one(s)
        if out is s:
            return q
        return np.array(corr.rejoin_twist(out.tolist(), twist, qf))

    def _correct_whole(self, q, backend: str | None) -> np.ndarray:
        if quat.is_single(q) and backend is None:
            return self._correct_one(q)
        q = quat.as_unit(q)
        x = quat.canonical(q)
        target = self._answer(x, backend)
        if self.mode == "target":
            out = target
        elif self._tab is not None:
            flat_x, flat_t = x.reshape(-1, 4), target.reshape(-1, 4)
            valid = bnd.holds_batch(self._tab, flat_x)
            out = flat_t.copy()
            if self.mode == "bisect":
                for i in np.nonzero(~valid)[0]:
                    out[i] = self._outside_one(flat_x[i], flat_t[i])
            valid = valid.reshape(x.shape[:-1])
            return np.where(valid[..., None], q, quat.same_hemisphere(out.reshape(x.shape), q))
        else:
            thr = self._need_threshold()
            valid = nearest_distance(self._w, x) <= thr
            target = self._answer_end(x, target, thr)
            if self.mode == "bisect":
                target = self._bisect(x, target, thr)
            # Valid inputs come back bit for bit.
            return np.where(valid[..., None], q, quat.same_hemisphere(target, q))
        return quat.same_hemisphere(out, q)

    def _correct_one(self, q) -> np.ndarray:
        """:meth:`correct` of one quaternion for a physics step: a valid input costs one
        distance scan of the map; only an invalid one pays for the answer and bisection."""
        q = quat.as_unit(q)
        x = q if q[0] > 0.0 else quat.canonical(q)
        if self._tab is not None:
            tab = self._tab
            # pieces whose ball can hold x in either sign (bnd.side)
            cand = np.nonzero(np.abs(tab[:, :4] @ x) >= tab[:, bnd.T_REACH] - 1e-12)[0]
            if bnd.holding_piece(tab, cand, len(cand), x[0], x[1], x[2], x[3]) >= 0:
                return q
            target = answer_one(self._w, self._w2, x, self.spec, self._neighbours)
            y = target if self.mode == "threshold" else self._outside_one(x, target)
            y = y if x @ y >= 0.0 else -y
            return y if y @ q >= 0.0 else -y
        # corr.node_v for every node at once (the same sums, so the same bits)
        v = self._w2 - 2.0 * (self._w @ x)
        dmin = float(corr.node_d2(v.min()))
        thr2 = 0.0 if self.mode == "target" else self.threshold * self.threshold
        if self.mode != "target" and dmin <= thr2:
            return q
        target = answer_one(self._w, self._w2, x, self.spec, self._neighbours)
        xf = x.tolist()
        y = corr.toward(target.tolist(), xf)
        if self.mode != "target":  # corr.answer_end, every node at once (the same bits)
            if not np.any(corr.node_d2(self._w2 - 2.0 * (self._w @ np.array(y))) <= thr2):
                win = corr.fallback_node(self._wt, int(np.argmin(v)), thr2, *xf)
                y = corr.winner_direction(self._wt, win, *xf)
        if self.mode == "bisect":
            # the halvings ask only the nodes that can decide (corr.bisect_reach)
            reach = corr.bisect_reach(dmin, corr.chord(*xf, *y), thr2)
            near = np.flatnonzero(corr.node_d2(v) <= reach * reach)  # corr.select_near
            rows = self._wt[near].tolist()  # (Python lists index faster than arrays)
            y = corr.bisect_arc(rows, range(len(rows)), len(rows), thr2, _BISECT_STEPS, *xf, *y)
        return np.array(corr.toward(y, q.tolist()))

    def _outside_one(self, x: np.ndarray, target: np.ndarray) -> np.ndarray:
        """The nearest accepted orientation to the canonical ``x`` that no piece holds
        (:func:`~jointlimit.som.boundary.correct_to_boundary`)."""
        tab = self._onto_tab
        y = target if x @ target >= 0.0 else -target
        out = np.empty(len(tab), dtype=np.int64)
        p0, p1, p2, p3, _ = bnd.correct_to_boundary(
            tab, out, x[0], x[1], x[2], x[3], y[0], y[1], y[2], y[3]
        )
        return np.array([p0, p1, p2, p3])

    def violation(self, q) -> np.ndarray:
        """Degrees the correction moves an invalid ``q``; 0 where valid."""
        q = quat.as_unit(q)
        valid = self.is_valid(q)
        moved = np.rad2deg(quat.geodesic_angle(q, self.correct(q)))
        return np.where(valid, 0.0, moved)

    def _answer_end(self, x: np.ndarray, target: np.ndarray, thr: float) -> np.ndarray:
        """:func:`~jointlimit.som.correct.answer_end` for arrays: each answer that lies
        past the threshold of every node replaced by its input's winner node (unit)."""
        y = quat.same_hemisphere(target, x)
        far = nearest_distance(self._w, quat.canonical(y)) > thr
        if not np.any(far):
            return target
        xf = x[far]
        v = self._w2[None, :] - 2.0 * (xf @ self._w.T)
        win = np.argmin(v, axis=-1)
        # corr.fallback_node: the nearest node whose direction its threshold reaches
        reach = (1.0 - np.sqrt(self._w2)) ** 2 <= thr * thr
        if np.any(reach) and not np.all(reach[win]):
            near = np.argmin(np.where(reach[None, :], v, np.inf), axis=-1)
            win = np.where(reach[win], win, near)
        w = self._w[win] / np.linalg.norm(self._w[win], axis=-1, keepdims=True)
        out = np.array(target, dtype=np.float64, copy=True)
        out[far] = quat.same_hemisphere(w, xf)
        return out

    def _bisect(self, x: np.ndarray, target: np.ndarray, thr: float) -> np.ndarray:
        """Point nearest ``x`` on the arc ``x -> target`` within ``thr`` of the map.

        The normalised chord traces the same great-circle arc as slerp, so bisecting on
        it finds the same boundary point.
        """
        y = quat.same_hemisphere(target, x)
        xs, ys = np.moveaxis(x, -1, 0), np.moveaxis(y, -1, 0)  # components: corr.arc_point
        lo = np.zeros(x.shape[:-1])
        hi = np.ones(x.shape[:-1])
        for _ in range(_BISECT_STEPS):
            mid = 0.5 * (lo + hi)
            p = np.stack(corr.arc_point(mid, *xs, *ys), axis=-1)
            inside = nearest_distance(self._w, p) <= thr
            hi = np.where(inside, mid, hi)
            lo = np.where(inside, lo, mid)
        return np.stack(corr.arc_point(hi, *xs, *ys), axis=-1)
