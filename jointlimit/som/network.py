"""Batch Self-Organising Map over unit quaternions, trained with jitted JAX.

The map is a ``rows x cols`` grid of nodes, each with a weight in R^4; node ``k`` sits at
grid position ``(k // cols, k % cols)``. Training follows the paper's Table I:

* winner (best-matching unit) of a pattern ``x``: ``argmin_k |x - w_k|`` (eq 2-3), found
  as ``argmin_k (|w_k|^2 - 2 x . w_k)``;
* neighbourhood ``h = exp(-|r_k - r_c|^2 / (phi sigma_t^2))`` (eq 4) with
  ``sigma_t = sigma0 - t (sigma0 - sigma_final) / (t_f - 1)``;
* batch update ``w_k = sum_p h_{k c(p)} x_p / sum_p h_{k c(p)}`` (eq 1).

``update`` selects one of the two readings of "batch" (method.md, point 3):

* ``"epoch"`` (Lawrence et al., the default): winners of every pattern are found with the
  weights at the start of the epoch and the sums are applied once at its end. Batch size
  then changes nothing numerically.
* ``"minibatch"`` (the paper's reference implementation): each epoch shuffles the
  patterns, and each of its ``N // batch_size`` batches replaces the weights with that
  batch's neighbourhood-weighted mean.

The Gaussian on a grid is separable, ``h = h_row * h_col``, so the sums are two small
matrix products over the grid's axes rather than one dense ``K x K`` one; this is exact,
and the tests compare it with a dense NumPy reference.

The winner search is most of the work. It scores nodes along the first axis (a minimum
across rows vectorises; an argmin along the last axis did not), and for ``"epoch"``
updates on a CPU it searches a window around each pattern's previous winner, with a
proof (a lower bound on the distance to every other node) that nothing outside the
window wins, else the full search. Both give the winners of the plain ``argmin`` bit for
bit, ties included (tests/test_som_equivalence.py).
"""

from __future__ import annotations

import dataclasses
import functools
import numbers
from collections.abc import Callable, Iterable, Sequence
from typing import Literal, get_args

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import Error
from ..geometry import quaternion as quat
from ..geometry.arrays import real_array, real_number
from ..geometry.cone import SwingCone
from .boundary import Boundary

__all__ = [
    "SOMError",
    "SOMTypeError",
    "SOMConfig",
    "SOM",
    "UPDATES",
    "train",
    "train_many",
    "initial_weights",
    "sigma_schedule",
    "minibatch_order",
    "winners",
    "quantization_error",
    "topographic_error",
    "grid_positions",
]

Update = Literal["epoch", "minibatch"]
UPDATES: tuple[str, ...] = get_args(Update)  # the choices, written once

#: Ranges of the float settings of :class:`SOMConfig`: inside them the float32 training
#: neither overflows (``phi * sigma^2``, the neighbourhood's width) nor underflows (an
#: ``init_scale`` of 1e-320 gave weights of zero, which are no rotations).
_SETTING_RANGES = {
    "sigma0": (1e-6, 1e6),
    "sigma_final": (1e-6, 1e6),
    "phi": (1e-6, 1e6),
    "init_scale": (1e-30, 1e3),
}

# A node whose neighbourhood mass underflows below this keeps its weight.
_DEN_EPS = 1e-30


class SOMError(Error, ValueError):
    """A bad training setting (:class:`SOMConfig`), map (:class:`SOM`) or training
    argument (:func:`train`, :func:`train_many`): still a ``ValueError``."""


class SOMTypeError(Error, TypeError):
    """An argument of :func:`train` or :func:`train_many` of the wrong type."""


def _positive_int(value, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise SOMError(f"{name} must be a positive integer; got {value!r}")
    return int(value)


#: Most nodes a map may have (2048 x 2048): the training tables stay a few GiB at most.
MAX_NODES = 2048 * 2048
#: Most training epochs (the command line's ``--epochs`` bound; Table I trains 1000).
MAX_EPOCHS = 100_000


@dataclasses.dataclass(frozen=True)
class SOMConfig:
    """Training settings, defaulting to the paper's Table I.

    Attributes:
        rows, cols: grid shape (25 x 25).
        sigma0: initial neighbourhood radius in grid units; ``None`` means half the
            larger grid side (Table I: "output nodes / 2", read per side: 12.5).
        sigma_final: radius at the last epoch (1).
        phi: width constant of the Gaussian, ``exp(-d^2 / (phi sigma^2))`` (0.5).
        epochs: training epochs (1000).
        batch_size: patterns per batch (512); used by ``update="minibatch"`` only.
        update: ``"epoch"`` or ``"minibatch"`` (see the module docstring).
        init_scale: initial weights are uniform in ``[-init_scale, init_scale]`` ("small
            random values").
        seed: seeds the initial weights and, for ``"minibatch"``, the shuffles.
    """

    rows: int = 25
    cols: int = 25
    sigma0: float | None = None
    sigma_final: float = 1.0
    phi: float = 0.5
    epochs: int = 1000
    batch_size: int = 512
    update: Update = "epoch"
    init_scale: float = 0.01
    seed: int = 0

    def __post_init__(self):
        for name in ("rows", "cols", "epochs", "batch_size"):
            object.__setattr__(self, name, _positive_int(getattr(self, name), name))
        if self.rows * self.cols > MAX_NODES:
            raise SOMError(
                f"a {self.rows} x {self.cols} grid has more than {MAX_NODES} nodes "
                "(its weights and winner indices would not fit)"
            )
        if self.update not in UPDATES:
            raise SOMError(f"update must be one of {UPDATES}; got {self.update!r}")
        for name in ("sigma_final", "phi", "init_scale", "sigma0"):
            v = getattr(self, name)
            if v is None and name == "sigma0":
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating)):
                v = float("nan")  # refused below, with the value given
            if not np.isfinite(v) or v <= 0:
                also = " or None" if name == "sigma0" else ""
                raise SOMError(
                    f"{name} must be a finite number > 0{also}; got {getattr(self, name)!r}"
                )
            lo, hi = _SETTING_RANGES[name]
            if not lo <= v <= hi:
                raise SOMError(
                    f"{name} must be from {lo:g} to {hi:g}; got {v!r} (training runs in "
                    "float32, where the neighbourhood or the initial weights would "
                    "overflow or vanish)"
                )
            object.__setattr__(self, name, float(v))
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)):
            raise SOMError(f"seed must be an integer; got {self.seed!r}")
        if not -(2**63) <= int(self.seed) < 2**63:  # JAX's PRNGKey takes a C long
            raise SOMError(f"seed must fit in 64 bits (|seed| < 2**63); got {self.seed!r}")
        if self.epochs > MAX_EPOCHS:
            raise SOMError(
                f"epochs must be at most {MAX_EPOCHS} (the command line's bound: more only "
                f"runs for days); got {self.epochs}"
            )
        object.__setattr__(self, "seed", int(self.seed))

    @property
    def n_nodes(self) -> int:
        return self.rows * self.cols

    @property
    def sigma_start(self) -> float:
        return self.sigma0 if self.sigma0 is not None else max(self.rows, self.cols) / 2.0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> SOMConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise SOMError(f"unknown SOM config keys {sorted(unknown)}; expected {sorted(names)}")
        return cls(**d)


@dataclasses.dataclass(frozen=True, eq=False)
class SOM:
    """A trained map.

    Attributes:
        weights: ``(rows * cols, 4)`` node weights, row-major over the grid.
        config: the settings it was trained with.
        qe_history: ``(epochs,)`` quantization error seen during each epoch, if recorded.
        threshold: validity threshold on the distance to the map, if calibrated
            (:func:`jointlimit.som.limiter.calibrate_threshold`).
        source: JSON-able description of the training data, e.g. the cone's
            ``{"kind": "cone", "half_angle_deg": 45, ...}``.
    """

    weights: np.ndarray
    config: SOMConfig
    qe_history: np.ndarray | None = None
    threshold: float | None = None
    source: dict | None = None
    #: the learned boundary (:mod:`jointlimit.som.boundary`), if fitted
    boundary: Boundary | None = None

    def __post_init__(self):
        if not isinstance(self.config, SOMConfig):
            raise SOMTypeError(f"config must be a SOMConfig; got {type(self.config).__name__}")
        if self.boundary is not None and (
            not isinstance(self.boundary, Boundary) or self.boundary.n_nodes != self.config.n_nodes
        ):
            raise SOMError(f"boundary must be a Boundary of {self.config.n_nodes} nodes")
        # always a copy, so that the caller's array keeps its flags and values
        w = real_array(self.weights, "weights", SOMError, copy=True)
        if w.shape != (self.config.n_nodes, 4):
            raise SOMError(
                f"weights must have shape ({self.config.n_nodes}, 4) for a "
                f"{self.config.rows}x{self.config.cols} grid; got {w.shape}"
            )
        if not np.all(np.isfinite(w)):
            raise SOMError("weights must be finite")
        w.setflags(write=False)
        object.__setattr__(self, "weights", w)
        if self.threshold is not None:
            t = real_number(self.threshold, "threshold", SOMError, minimum=0.0)
            object.__setattr__(self, "threshold", t)
        _check_source(self.source)

    def replace(self, **changes) -> SOM:
        """A copy with some fields changed (``dataclasses.replace``)."""
        return dataclasses.replace(self, **changes)

    @property
    def cone(self):
        """The :class:`~jointlimit.geometry.cone.SwingCone` the map was trained on, or None."""
        return _source_cone(self.source or {})

    @property
    def rows(self) -> int:
        return self.config.rows

    @property
    def cols(self) -> int:
        return self.config.cols

    @property
    def grid(self) -> np.ndarray:
        """``(rows, cols, 4)`` view of the weights."""
        return self.weights.reshape(self.rows, self.cols, 4)


def _check_source(source) -> None:
    """A map's ``source`` is None or a dict; what the library reads from it (a cone's
    ``half_angle_deg``, ``axis`` and ``twist``, a recording's ``limb_axis``) must make a
    cone or a direction, else one SOMError naming the key."""
    if source is None:
        return
    if not isinstance(source, dict):
        raise SOMError(f"source must be a dict or None; got {type(source).__name__}")
    missing = [k for k in ("half_angle_deg", "axis", "twist") if k not in source]
    if source.get("kind") == "cone" and missing:
        raise SOMError(f"source of kind 'cone' lacks {', '.join(missing)}")
    try:
        _source_cone(source)
        if source.get("limb_axis") is not None:
            quat.unit_vector(source["limb_axis"], name="limb_axis")
    except quat.GeometryError as exc:
        raise SOMError(f"source: {exc}") from None


def _source_cone(source: dict) -> SwingCone | None:
    """The cone a map's ``source`` describes (``kind`` "cone"), or None."""
    if source.get("kind") != "cone":
        return None
    return SwingCone(source["half_angle_deg"], axis=source["axis"], twist=source["twist"])


def grid_positions(rows: int, cols: int) -> np.ndarray:
    """``(rows * cols, 2)`` integer grid coordinates ``(row, col)`` of each node."""
    r, c = np.divmod(np.arange(rows * cols), cols)
    return np.stack([r, c], axis=-1)


def sigma_schedule(config: SOMConfig) -> np.ndarray:
    """``(epochs,)`` neighbourhood radius of each epoch, linear from sigma0 to sigma_final."""
    s0, s1, n = config.sigma_start, config.sigma_final, config.epochs
    if n == 1:
        return np.array([s0])
    t = np.arange(n)
    return s0 - t * (s0 - s1) / (n - 1)


def initial_weights(config: SOMConfig, seed: int | None = None) -> np.ndarray:
    """``(rows * cols, 4)`` small random initial weights, as :func:`train` draws them."""
    key = jax.random.split(jax.random.PRNGKey(config.seed if seed is None else seed))[0]
    return np.asarray(_init(key, config.n_nodes, config.init_scale))


def _init(key, n_nodes: int, scale: float):
    return jax.random.uniform(key, (n_nodes, 4), minval=-scale, maxval=scale, dtype=jnp.float32)


def minibatch_order(seed: int, epoch: int, n: int) -> np.ndarray:
    """The permutation of the ``n`` patterns used in ``epoch`` by ``update="minibatch"``."""
    key = jax.random.split(jax.random.PRNGKey(seed))[1]
    return np.asarray(jax.random.permutation(jax.random.fold_in(key, epoch), n))


#: Weights of a map trained on unit quaternions lie near the unit sphere (means of nearby
#: unit vectors); far from it the weights are no such map, and a correction toward them
#: (a zero weight is no rotation) no orientation.
NODE_NORM_RANGE = (0.5, 1.5)


def check_node_norms(w: np.ndarray, err, why: str = "") -> None:
    """Refuse ``(K, 4)`` node weights that are not finite or lie off the unit sphere
    (norms outside :data:`NODE_NORM_RANGE`) with ``err(message)``; ``why`` is added to
    the message. :func:`jointlimit.som.maps.load_map` reads maps so, and a limiter
    builds on such weights only."""
    if not np.all(np.isfinite(w)):
        raise err(f"weights hold NaN or infinite values{why}")
    norms = np.linalg.norm(w, axis=-1)
    lo, hi = NODE_NORM_RANGE
    if np.any((norms < lo) | (norms > hi)):
        raise err(
            f"weights have norms from {norms.min():.3g} to {norms.max():.3g}; a map of "
            f"unit quaternions has them near 1{why}"
        )


def check_patterns(data) -> np.ndarray:
    """``data`` as ``(N, 4)`` canonical unit quaternions, N >= 1 (:class:`SOMError` else)."""
    x = quat.as_unit(data, name="data")
    if x.ndim != 2 or len(x) < 1:
        raise SOMError(f"data must have shape (N, 4) with N >= 1; got {x.shape}")
    return quat.canonical(x)


def _check_progress(progress) -> None:
    if progress is not None and not callable(progress):
        raise SOMTypeError(
            f"progress must be None or a callable(epochs_done, epochs_total); "
            f"got {type(progress).__name__}"
        )


def _check_seeds(seeds) -> list[int]:
    if isinstance(seeds, str | bytes) or not isinstance(seeds, Iterable):
        raise SOMTypeError(f"seeds must be a sequence of integers; got {seeds!r}")
    out = []
    for s in seeds:
        if isinstance(s, bool | np.bool_) or not isinstance(s, numbers.Integral):
            raise SOMTypeError(f"seeds must be integers; got {s!r}")
        out.append(int(s))
    return out


def _map_weights(som) -> np.ndarray:
    """The ``(K, 4)`` node weights of a :class:`SOM`, or of a finite array of them."""
    if isinstance(som, SOM):
        return som.weights
    try:
        w = np.asarray(som, dtype=np.float64)
    except (TypeError, ValueError):
        raise SOMTypeError(
            f"som must be a SOM or (K, 4) weights; got {type(som).__name__}"
        ) from None
    if w.ndim != 2 or w.shape[1] != 4 or len(w) < 1 or not np.all(np.isfinite(w)):
        raise SOMError(f"weights must be finite with shape (K, 4), K >= 1; got shape {w.shape}")
    return w


# --------------------------------------------------------------------------- jitted core
def _neighbourhood_1d(n: int, sigma, phi):
    i = jnp.arange(n, dtype=jnp.float32)
    return jnp.exp(-((i[:, None] - i[None, :]) ** 2) / (phi * sigma**2))


def _node_table(w):
    """``(K, 5)`` rows ``[-2 w_k, |w_k|^2]``: what the winner search needs of each node."""
    return jnp.concatenate([-2.0 * w, jnp.sum(w * w, axis=-1, keepdims=True)], axis=-1)


def _score(t, x):
    """``|w|^2 - 2 x . w`` from node columns ``t[0..4]`` and pattern columns ``x[0..3]``.

    Every winner search evaluates this one expression, written out over the 4 components
    in a fixed order (not a matmul), so that a score rounds the same wherever it is
    computed: full or local search, vmapped or not. ``(-2 w_i) x_i`` rounds exactly as
    ``-2 (w_i x_i)`` (a power-of-two scaling), so the score is bit for bit
    ``|w|^2 - 2 (x . w)`` summed in component order.
    """
    return t[4] + (((t[0] * x[0] + t[1] * x[1]) + t[2] * x[2]) + t[3] * x[3])


def _scores(table, x):
    """``(K', M)`` scores of the nodes ``table`` ``(K', 5)`` for the patterns ``x`` ``(M, 4)``.

    Nodes run along the first axis so that the minimum over them is an elementwise one
    across rows, which XLA vectorises along the patterns (an argmin reduction along the
    last axis was 3-5x slower on a CPU).
    """
    return _score([table[:, i : i + 1] for i in range(5)], [x[:, i] for i in range(4)])


def _first_min(d):
    """Index (the first on ties, as ``argmin``) and value of the minimum of each column."""
    m = jnp.min(d, axis=0)
    rows = jax.lax.broadcasted_iota(jnp.int32, d.shape, 0)
    c = jnp.min(jnp.where(d == m[None, :], rows, d.shape[0] - 1), axis=0)
    return c, m


# A full search over more than _BLOCK_ABOVE scores runs over blocks of _BLOCK_SCORES
# scores (whole patterns): 100k patterns x 625 nodes in one (K, N) array ran 3x slower
# than in blocks, while up to ~10M scores one array was faster (measured, 2 cores).
_BLOCK_ABOVE = 2**24
_BLOCK_SCORES = 2**20


def _by_blocks(fn, n_nodes: int, *cols):
    """``fn(*cols)`` on blocks of patterns (axis 0 of each of ``cols``), joined.

    Each pattern's result depends on that pattern alone, so this is exact; the padding
    patterns (zeros) of the last block are dropped.
    """
    n = cols[0].shape[0]
    if n * n_nodes <= _BLOCK_ABOVE:
        return fn(*cols)
    m = max(128, _BLOCK_SCORES // n_nodes)
    nb = -(-n // m)
    blocks = [
        jnp.concatenate([a, jnp.zeros((nb * m - n, *a.shape[1:]), a.dtype)]).reshape(
            nb, m, *a.shape[1:]
        )
        for a in cols
    ]
    out = jax.lax.map(lambda b: fn(*b), blocks)
    return jax.tree.map(lambda o: o.reshape(nb * m, *o.shape[2:])[:n], out)


def _bmu(x, w):
    """Winners ``(N,)`` and squared distances ``(N,)`` of patterns ``x`` to weights ``w``."""
    table = _node_table(w)
    c, m = _by_blocks(lambda xs: _first_min(_scores(table, xs)), table.shape[0], x)
    return c, jnp.maximum(m + jnp.sum(x * x, axis=-1), 0.0)


def _apply(x, w, c, d2, sigma, phi, rows: int, cols: int):
    """The batch update of ``w`` from patterns ``x`` with winners ``c``; new weights and QE."""
    k = rows * cols
    sums = jax.ops.segment_sum(x, c, num_segments=k)
    counts = jax.ops.segment_sum(jnp.ones_like(d2), c, num_segments=k)
    return _from_sums(sums, counts, w, sigma, phi, rows, cols), jnp.mean(jnp.sqrt(d2))


def _from_sums(sums, counts, w, sigma, phi, rows: int, cols: int):
    """New weights from each node's sum of its patterns ``sums (K, 4)`` and their count
    ``counts (K,)``: ``sum_p h_{k c(p)} x_p / sum_p h_{k c(p)}`` (a node whose
    neighbourhood mass underflows keeps ``w``). The sums add over patterns, so they may
    come from shards of the data (:mod:`jointlimit.som.sharded`)."""
    k = rows * cols
    sums = sums.reshape(rows, cols, 4)
    counts = counts.reshape(rows, cols)
    hr = _neighbourhood_1d(rows, sigma, phi)
    hc = _neighbourhood_1d(cols, sigma, phi)
    num = jnp.einsum("ai,ijd->ajd", hr, sums)
    num = jnp.einsum("bj,ajd->abd", hc, num).reshape(k, 4)
    den = (hr @ counts @ hc.T).reshape(k, 1)
    ok = den > _DEN_EPS
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), w)


def _batch_update(x, w, sigma, phi, rows: int, cols: int):
    """One batch-SOM update of ``w`` from patterns ``x``; returns new weights and QE."""
    c, d2 = _bmu(x, w)
    return _apply(x, w, c, d2, sigma, phi, rows, cols)


# Local winner search. Late in training a pattern's winner stays at or next to its previous
# winner, so each search first scores only the (2r+1) x (2r+1) grid window around that
# winner and falls back to the full search where it cannot prove the window's best is the
# best of the whole map. The proof is a lower bound ``lb`` on the distance from the pattern
# to every node outside its window (Hamerly's bound for k-means, per window): it is set by
# the last search that scored those nodes and lowered after each update by the largest
# distance any node moved (triangle inequality). If the window's best squared distance,
# plus a margin larger than twice the float32 rounding of a score, is below ``lb^2``, no
# outside node can score lower or tie, so the full search would pick the same node: the
# winners, and so the map, are those of the full search bit for bit. Patterns that fail the
# test (near a cell boundary, or after large moves early in training) get the full search,
# packed into ``capacity`` rows when there are few, else all patterns at once.
# It compiles to a larger program (about 0.7 s more XLA compile time on 2 cores) and saves
# little on small grids (1000 patterns, 1000 epochs: none at 10x10, 0.06 s at 15x15,
# ~0.25 s at 25x25, ~1 s at 50x50), hence the size threshold.
_LOCAL_RADIUS = 1
_LOCAL_MIN_PACK = 32


def _local_capacity(n: int) -> int:
    """Patterns that the packed full search of a local search takes (1/32 of them)."""
    return max(_LOCAL_MIN_PACK, n // 32)


_LOCAL_MIN_NODES = 400


def _local_search(rows: int, cols: int, radius: int, capacity: int):
    """``search(x, w, c_prev, lb) -> (c, d2, lb)`` for a ``rows x cols`` grid (see above)."""
    s = 2 * radius + 1
    node_r, node_c = np.divmod(np.arange(rows * cols), cols)
    top = np.clip(node_r - radius, 0, rows - s)
    left = np.clip(node_c - radius, 0, cols - s)
    corner = jnp.asarray(top * cols + left, jnp.int32)  # first node of each node's window
    top, left = jnp.asarray(top, jnp.int32), jnp.asarray(left, jnp.int32)
    # Window nodes in row-major order, i.e. in increasing node index: the first minimum in
    # the window is then the one argmin would pick among them.
    offsets = jnp.asarray((np.arange(s)[:, None] * cols + np.arange(s)).ravel(), jnp.int32)
    grid_r = jnp.asarray(node_r, jnp.int32)[:, None]
    grid_c = jnp.asarray(node_c, jnp.int32)[:, None]

    def outside(r, c, winner):
        a, b = top[winner], left[winner]
        return (r < a) | (r >= a + s) | (c < b) | (c >= b + s)

    def bound(e, margin):  # a lower bound on the distance of a computed squared distance e
        return jnp.sqrt(jnp.maximum(e - margin, 0.0))

    def search(x, w, c_prev, lb):
        n = x.shape[0]
        table = _node_table(w)
        xx = jnp.sum(x * x, axis=-1)
        # Rounding of a squared distance |w|^2 - 2 x.w + |x|^2 in float32 is below
        # 16 u (|x| + |w|)^2 (u = 2^-24); the margin is 4 times that.
        scale = jnp.sqrt(jnp.max(table[:, 4])) + jnp.sqrt(jnp.max(xx))
        margin = 2.0**-18 * scale * scale
        win = offsets[:, None] + corner[c_prev][None, :]  # (S, N) window nodes
        t = table[win]  # (S, N, 5)
        d = _score([t[..., i] for i in range(5)], [x[:, i] for i in range(4)])
        j, m_loc = _first_min(d)
        c_loc = jnp.take_along_axis(win, j[None, :], axis=0)[0]
        ok = (lb > 0) & (m_loc + xx + margin < lb * lb)
        # Nodes of the old window outside the new one join the new window's outside.
        gone = outside(win // cols, win % cols, c_loc[None, :])
        lb_loc = jnp.minimum(lb, bound(jnp.min(jnp.where(gone, d, jnp.inf), axis=0) + xx, margin))
        fail = ~ok
        n_fail = jnp.sum(fail, dtype=jnp.int32)

        def full_block(xs, xxs):
            d = _scores(table, xs)  # (K, M)
            c, m = _first_min(d)
            out = outside(grid_r, grid_c, c[None, :])
            # min_k fl(d_k + xx) = fl(min_k d_k + xx): rounding is monotone.
            return c, m, bound(jnp.min(jnp.where(out, d, jnp.inf), axis=0) + xxs, margin)

        def full(xs, xxs):
            return _by_blocks(full_block, table.shape[0], xs, xxs)

        def nobody(_):
            return c_loc, m_loc, lb_loc

        def packed(_):
            # The first ``capacity`` failing patterns, padded with passing ones (which the
            # full search gets right too): top_k of a key that is larger for failing
            # patterns and, among them, for earlier ones.
            key = jnp.where(fail, 2 * n - jnp.arange(n), n - jnp.arange(n))
            _, idx = jax.lax.top_k(key, capacity)
            c, m, lbf = full(x[idx], xx[idx])
            return c_loc.at[idx].set(c), m_loc.at[idx].set(m), lb_loc.at[idx].set(lbf)

        def everyone(_):
            return full(x, xx)

        if capacity < n:
            branch = (n_fail > 0).astype(jnp.int32) + (n_fail > capacity).astype(jnp.int32)
            branches = [nobody, packed, everyone]
        else:
            branch, branches = (n_fail > 0).astype(jnp.int32), [nobody, everyone]
        c, m, lb = jax.lax.switch(branch, branches, None)
        return c, jnp.maximum(m + xx, 0.0), lb

    return search


def _lower(lb, w_old, w_new):
    """Lower the bounds ``lb`` by the largest move of a node (rounding outward)."""
    move = jnp.sqrt(jnp.max(jnp.sum((w_new - w_old) ** 2, axis=-1)))
    return lb * (1.0 - 2.0**-22) - (move * (1.0 + 2.0**-12) + 1e-30)


@functools.partial(jax.jit, static_argnames=("rows", "cols", "update", "batch_size", "search"))
def _train_chunk(
    x, w, shuffle_key, epoch_ids, sigmas, phi, *, rows, cols, update, batch_size, search="full"
):
    """Run the epochs ``epoch_ids`` (with radii ``sigmas``) from weights ``w``.

    ``search="local"`` finds the same winners as ``"full"`` with the local search above.
    """
    n = x.shape[0]
    b = min(batch_size, n)
    n_batches = max(n // b, 1)
    local = search == "local"
    if local and update != "epoch":
        raise SOMError('the local search is for update="epoch" only')
    if local:
        find = _local_search(rows, cols, _LOCAL_RADIUS, _local_capacity(n))

    def epoch(carry, inputs):
        t, sigma = inputs
        w, c, lb = carry
        if update == "epoch" and local:
            c, d2, lb = find(x, w, c, lb)
            w_new, qe = _apply(x, w, c, d2, sigma, phi, rows, cols)
            return (w_new, c, _lower(lb, w, w_new)), qe
        if update == "epoch":
            w, qe = _batch_update(x, w, sigma, phi, rows, cols)
            return (w, c, lb), qe
        perm = jax.random.permutation(jax.random.fold_in(shuffle_key, t), n)
        batches = x[perm[: n_batches * b]].reshape(n_batches, b, 4)

        def one(w, xb):
            return _batch_update(xb, w, sigma, phi, rows, cols)

        w, qes = jax.lax.scan(one, w, batches)
        return (w, c, lb), jnp.mean(qes)

    state = (jnp.zeros(n, jnp.int32), jnp.full(n, -1.0, jnp.float32)) if local else (0, 0)
    (w, _, _), qe = jax.lax.scan(epoch, (w, *state), (epoch_ids, sigmas))
    return w, qe


def _search_mode(config: SOMConfig, batched: bool) -> str:
    """The winner search to use: the local one where it was measured faster, else full.

    Both give the same winners; the local search is used for ``update="epoch"`` only (a
    mini-batch update moves the nodes so much between batches that most bounds fail: it
    was measured slower), on grids of at least ``_LOCAL_MIN_NODES`` nodes, unbatched
    (under ``vmap`` its fallback's branch becomes a select that always runs the full
    search too), and on a CPU (elsewhere the full search is cheap, and the bit-for-bit
    agreement was checked on XLA's CPU backend only).
    """
    s = 2 * _LOCAL_RADIUS + 1
    if (
        batched
        or config.update != "epoch"
        or jax.default_backend() != "cpu"
        or min(config.rows, config.cols) < s
        or config.n_nodes < _LOCAL_MIN_NODES
    ):
        return "full"
    return "local"


def _run(x, w0, keys, config: SOMConfig, progress, batched: bool, search: str | None = None):
    sig = sigma_schedule(config).astype(np.float32)
    ids = np.arange(config.epochs, dtype=np.int32)
    static = dict(
        rows=config.rows,
        cols=config.cols,
        update=config.update,
        batch_size=config.batch_size,
        search=_search_mode(config, batched) if search is None else search,
    )
    fn = functools.partial(_train_chunk, **static)
    if batched:
        fn = jax.vmap(fn, in_axes=(0, 0, 0, None, None, None))
    phi = np.float32(config.phi)
    if progress is None:
        w, qe = fn(x, w0, keys, ids, sig, phi)
        return np.asarray(w), np.asarray(qe)
    # Chunks of epochs so that a progress bar can move; the arithmetic is the same (a local
    # search starts each chunk from a full one).
    step = max(1, -(-config.epochs // 20))
    w, parts = w0, []
    for start in range(0, config.epochs, step):
        stop = min(start + step, config.epochs)
        w, qe = fn(x, w, keys, ids[start:stop], sig[start:stop], phi)
        parts.append(qe)
        jax.block_until_ready(w)
        progress(stop, config.epochs)
    return np.asarray(w), np.concatenate([np.asarray(p) for p in parts], axis=-1)


def _keys(seed: int):
    return jax.random.split(jax.random.PRNGKey(seed))


def train(
    data,
    config: SOMConfig | None = None,
    *,
    init=None,
    progress: Callable[[int, int], None] | None = None,
) -> SOM:
    """Train a map on unit quaternions.

    Args:
        data: ``(N, 4)`` unit quaternions (valid orientations only). Signs are
            canonicalised to ``w >= 0``.
        config: training settings; Table I defaults if omitted.
        init: optional ``(rows * cols, 4)`` initial weights (default: drawn from the seed).
        progress: optional ``callback(epochs_done, epochs_total)``.

    Returns:
        The trained :class:`SOM`, with the per-epoch quantization error.
    """
    config = SOMConfig() if config is None else config
    if not isinstance(config, SOMConfig):
        raise SOMTypeError(f"config must be a SOMConfig; got {type(config).__name__}")
    _check_progress(progress)
    x = jnp.asarray(check_patterns(data), dtype=jnp.float32)
    k_init, k_shuffle = _keys(config.seed)
    w0 = (
        _init(k_init, config.n_nodes, config.init_scale)
        if init is None
        else _check_init(init, config)
    )
    w, qe = _run(x, w0, k_shuffle, config, progress, batched=False)
    return SOM(weights=w, config=config, qe_history=qe)


def train_many(
    data,
    config: SOMConfig | None = None,
    *,
    seeds: Sequence[int],
    init=None,
    vectorize: bool | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> list[SOM]:
    """Train one map per seed (and per data set) of equal shape in one call.

    Args:
        data: ``(N, 4)`` shared by every map, or ``(len(seeds), N, 4)``, one set each.
        config: shared settings (its ``seed`` is replaced by each of ``seeds``).
        seeds: one integer per map.
        init: optional ``(len(seeds), rows * cols, 4)`` initial weights.
        vectorize: ``True`` runs every map in one ``jax.vmap``-ed program; ``False`` runs
            the same jitted program once per map. ``None`` (default) vectorises on an
            accelerator and not on a CPU, where the vmapped program was measured slower
            (5 Table I maps on 2 cores: 4.0 s vmapped, 1.4 s one after another, the
            latter with the local winner search).
        progress: optional ``callback(epochs_done, epochs_total)`` (vectorised runs only).

    Returns:
        A list of :class:`SOM`. Unvectorised, each equals :func:`train` with that seed
        bit for bit; vectorised, the arithmetic is the same but XLA may round
        differently, and a SOM's winners amplify rounding near ties.
    """
    config = SOMConfig() if config is None else config
    if not isinstance(config, SOMConfig):
        raise SOMTypeError(f"config must be a SOMConfig; got {type(config).__name__}")
    _check_progress(progress)
    seeds = _check_seeds(seeds)
    if not seeds:
        raise SOMError("seeds must name at least one seed")
    arr = np.asarray(data, dtype=np.float64)
    if arr.ndim == 3:
        if arr.shape[0] != len(seeds):
            raise SOMError(f"data holds {arr.shape[0]} sets but {len(seeds)} seeds were given")
        x = np.stack([check_patterns(d) for d in arr])
    else:
        x = np.broadcast_to(check_patterns(arr), (len(seeds),) + arr.shape)
    configs = [dataclasses.replace(config, seed=s) for s in seeds]
    if init is not None:
        init = np.asarray(init, dtype=np.float64)
        if init.ndim != 3 or len(init) != len(seeds):
            raise SOMError(
                f"init must have shape ({len(seeds)}, {config.n_nodes}, 4); got {init.shape}"
            )
    if vectorize is None:
        vectorize = jax.default_backend() != "cpu"
    if not vectorize:
        return [
            train(x[i], c, init=None if init is None else init[i]) for i, c in enumerate(configs)
        ]
    keys = [_keys(s) for s in seeds]
    if init is None:
        w0 = jnp.stack([_init(k[0], config.n_nodes, config.init_scale) for k in keys])
    else:
        w0 = jnp.stack([_check_init(w, config) for w in init])
    shuffle = jnp.stack([k[1] for k in keys])
    w, qe = _run(jnp.asarray(x, jnp.float32), w0, shuffle, config, progress, batched=True)
    return [SOM(weights=w[i], config=c, qe_history=qe[i]) for i, c in enumerate(configs)]


def _check_init(init, config: SOMConfig):
    w = np.asarray(init, dtype=np.float64)
    if w.shape != (config.n_nodes, 4) or not np.all(np.isfinite(w)):
        raise SOMError(f"init must be finite with shape ({config.n_nodes}, 4); got shape {w.shape}")
    return jnp.asarray(w, dtype=jnp.float32)


# ------------------------------------------------------------------------------ quality
def winners(weights, x, k: int = 1) -> np.ndarray:
    """Indices ``(N, k)`` of the ``k`` nodes nearest to each pattern, nearest first."""
    w = np.asarray(weights, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64)
    d2 = np.sum(w * w, axis=-1)[None, :] - 2.0 * x @ w.T
    return np.argsort(d2, axis=-1, kind="stable")[:, :k]


def quantization_error(som: SOM | np.ndarray, data) -> float:
    """Mean Euclidean (R^4) distance from each pattern (``w >= 0``) to its winner."""
    w = _map_weights(som)
    x = check_patterns(data)
    c = winners(w, x, 1)[:, 0]
    return float(np.mean(np.linalg.norm(x - w[c], axis=-1)))


def topographic_error(som: SOM, data) -> float:
    """Fraction of patterns whose two nearest nodes are not grid neighbours.

    Neighbours are the 8 surrounding grid cells (Chebyshev distance 1).
    """
    if not isinstance(som, SOM):
        raise SOMTypeError(f"som must be a SOM; got {type(som).__name__}")
    x = check_patterns(data)
    if som.config.n_nodes < 2:
        return 0.0
    c = winners(som.weights, x, 2)
    pos = grid_positions(som.rows, som.cols)
    gap = np.max(np.abs(pos[c[:, 0]] - pos[c[:, 1]]), axis=-1)
    return float(np.mean(gap > 1))
