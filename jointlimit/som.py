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
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Sequence
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from . import quaternion as quat
from .cone import SwingCone

__all__ = [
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
UPDATES: tuple[str, ...] = ("epoch", "minibatch")

# A node whose neighbourhood mass underflows below this keeps its weight.
_DEN_EPS = 1e-30


def _positive_int(value, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be a positive integer; got {value!r}")
    return int(value)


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
        if self.update not in UPDATES:
            raise ValueError(f"update must be one of {UPDATES}; got {self.update!r}")
        for name in ("sigma_final", "phi", "init_scale"):
            v = getattr(self, name)
            if not isinstance(v, (int, float, np.floating)) or not np.isfinite(v) or v <= 0:
                raise ValueError(f"{name} must be a finite number > 0; got {v!r}")
            object.__setattr__(self, name, float(v))
        if self.sigma0 is not None:
            s = self.sigma0
            if not isinstance(s, (int, float, np.floating)) or not np.isfinite(s) or s <= 0:
                raise ValueError(f"sigma0 must be a finite number > 0 or None; got {s!r}")
            object.__setattr__(self, "sigma0", float(s))
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)):
            raise ValueError(f"seed must be an integer; got {self.seed!r}")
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
            raise ValueError(f"unknown SOM config keys {sorted(unknown)}; expected {sorted(names)}")
        return cls(**d)


@dataclasses.dataclass(frozen=True, eq=False)
class SOM:
    """A trained map.

    Attributes:
        weights: ``(rows * cols, 4)`` node weights, row-major over the grid.
        config: the settings it was trained with.
        qe_history: ``(epochs,)`` quantization error seen during each epoch, if recorded.
        threshold: validity threshold on the distance to the map, if calibrated
            (:func:`jointlimit.limiter.calibrate_threshold`).
        source: JSON-able description of the training data, e.g. the cone's
            ``{"kind": "cone", "half_angle_deg": 45, ...}``.
    """

    weights: np.ndarray
    config: SOMConfig
    qe_history: np.ndarray | None = None
    threshold: float | None = None
    source: dict | None = None

    def __post_init__(self):
        w = np.asarray(self.weights, dtype=np.float64)
        if w.shape != (self.config.n_nodes, 4):
            raise ValueError(
                f"weights must have shape ({self.config.n_nodes}, 4) for a "
                f"{self.config.rows}x{self.config.cols} grid; got {w.shape}"
            )
        if not np.all(np.isfinite(w)):
            raise ValueError("weights must be finite")
        w.setflags(write=False)
        object.__setattr__(self, "weights", w)
        if self.threshold is not None:
            t = float(self.threshold)
            if not np.isfinite(t) or t < 0:
                raise ValueError(f"threshold must be a finite number >= 0; got {self.threshold!r}")
            object.__setattr__(self, "threshold", t)

    def replace(self, **changes) -> SOM:
        """A copy with some fields changed (``dataclasses.replace``)."""
        return dataclasses.replace(self, **changes)

    @property
    def cone(self):
        """The :class:`~jointlimit.cone.SwingCone` the map was trained on, or None."""
        src = self.source or {}
        if src.get("kind") != "cone":
            return None
        return SwingCone(
            half_angle_deg=src["half_angle_deg"], axis=tuple(src["axis"]), twist=src["twist"]
        )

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


def _check_data(data) -> np.ndarray:
    x = quat.as_unit(data, name="data")
    if x.ndim != 2 or len(x) < 1:
        raise ValueError(f"data must have shape (N, 4) with N >= 1; got {x.shape}")
    return quat.canonical(x)


# --------------------------------------------------------------------------- jitted core
def _neighbourhood_1d(n: int, sigma, phi):
    i = jnp.arange(n, dtype=jnp.float32)
    return jnp.exp(-((i[:, None] - i[None, :]) ** 2) / (phi * sigma**2))


def _bmu(x, w):
    """Winners ``(N,)`` and squared distances ``(N,)`` of patterns ``x`` to weights ``w``."""
    # Written out over the 4 components (not a matmul) so that the rounding, and so the
    # winners, are the same whether or not the call is vmapped.
    xw = sum(x[:, i, None] * w[None, :, i] for i in range(4))
    d2 = jnp.sum(w * w, axis=-1)[None, :] - 2.0 * xw
    c = jnp.argmin(d2, axis=-1)
    dmin = jnp.take_along_axis(d2, c[:, None], axis=-1)[:, 0] + jnp.sum(x * x, axis=-1)
    return c, jnp.maximum(dmin, 0.0)


def _batch_update(x, w, sigma, phi, rows: int, cols: int):
    """One batch-SOM update of ``w`` from patterns ``x``; returns new weights and QE."""
    c, d2 = _bmu(x, w)
    k = rows * cols
    sums = jax.ops.segment_sum(x, c, num_segments=k).reshape(rows, cols, 4)
    counts = jax.ops.segment_sum(jnp.ones_like(d2), c, num_segments=k).reshape(rows, cols)
    hr = _neighbourhood_1d(rows, sigma, phi)
    hc = _neighbourhood_1d(cols, sigma, phi)
    num = jnp.einsum("ai,ijd->ajd", hr, sums)
    num = jnp.einsum("bj,ajd->abd", hc, num).reshape(k, 4)
    den = (hr @ counts @ hc.T).reshape(k, 1)
    ok = den > _DEN_EPS
    w_new = jnp.where(ok, num / jnp.where(ok, den, 1.0), w)
    return w_new, jnp.mean(jnp.sqrt(d2))


@functools.partial(jax.jit, static_argnames=("rows", "cols", "update", "batch_size"))
def _train_chunk(x, w, shuffle_key, epoch_ids, sigmas, phi, *, rows, cols, update, batch_size):
    """Run the epochs ``epoch_ids`` (with radii ``sigmas``) from weights ``w``."""
    n = x.shape[0]
    b = min(batch_size, n)
    n_batches = max(n // b, 1)

    def epoch(w, inputs):
        t, sigma = inputs
        if update == "epoch":
            return _batch_update(x, w, sigma, phi, rows, cols)
        perm = jax.random.permutation(jax.random.fold_in(shuffle_key, t), n)
        batches = x[perm[: n_batches * b]].reshape(n_batches, b, 4)

        def one(w, xb):
            return _batch_update(xb, w, sigma, phi, rows, cols)

        w, qes = jax.lax.scan(one, w, batches)
        return w, jnp.mean(qes)

    return jax.lax.scan(epoch, w, (epoch_ids, sigmas))


def _run(x, w0, keys, config: SOMConfig, progress, batched: bool):
    sig = sigma_schedule(config).astype(np.float32)
    ids = np.arange(config.epochs, dtype=np.int32)
    static = dict(
        rows=config.rows, cols=config.cols, update=config.update, batch_size=config.batch_size
    )
    fn = functools.partial(_train_chunk, **static)
    if batched:
        fn = jax.vmap(fn, in_axes=(0, 0, 0, None, None, None))
    phi = np.float32(config.phi)
    if progress is None:
        w, qe = fn(x, w0, keys, ids, sig, phi)
        return np.asarray(w), np.asarray(qe)
    # Chunks of epochs so that a progress bar can move; the arithmetic is the same.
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
        raise TypeError(f"config must be a SOMConfig; got {type(config).__name__}")
    x = jnp.asarray(_check_data(data), dtype=jnp.float32)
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
            (5 Table I maps on 2 cores: 8.7 s vmapped, 6.0 s one after another).
        progress: optional ``callback(epochs_done, epochs_total)`` (vectorised runs only).

    Returns:
        A list of :class:`SOM`. Unvectorised, each equals :func:`train` with that seed
        bit for bit; vectorised, the arithmetic is the same but XLA may round
        differently, and a SOM's winners amplify rounding near ties.
    """
    config = SOMConfig() if config is None else config
    if not isinstance(config, SOMConfig):
        raise TypeError(f"config must be a SOMConfig; got {type(config).__name__}")
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("seeds must name at least one seed")
    arr = np.asarray(data, dtype=np.float64)
    if arr.ndim == 3:
        if arr.shape[0] != len(seeds):
            raise ValueError(f"data holds {arr.shape[0]} sets but {len(seeds)} seeds were given")
        x = np.stack([_check_data(d) for d in arr])
    else:
        x = np.broadcast_to(_check_data(arr), (len(seeds),) + arr.shape)
    configs = [dataclasses.replace(config, seed=s) for s in seeds]
    if init is not None:
        init = np.asarray(init, dtype=np.float64)
        if init.ndim != 3 or len(init) != len(seeds):
            raise ValueError(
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
        raise ValueError(
            f"init must be finite with shape ({config.n_nodes}, 4); got shape {w.shape}"
        )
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
    w = som.weights if isinstance(som, SOM) else np.asarray(som, dtype=np.float64)
    x = quat.canonical(quat.as_unit(data, name="data"))
    c = winners(w, x, 1)[:, 0]
    return float(np.mean(np.linalg.norm(x - w[c], axis=-1)))


def topographic_error(som: SOM, data) -> float:
    """Fraction of patterns whose two nearest nodes are not grid neighbours.

    Neighbours are the 8 surrounding grid cells (Chebyshev distance 1).
    """
    x = quat.canonical(quat.as_unit(data, name="data"))
    if som.config.n_nodes < 2:
        return 0.0
    c = winners(som.weights, x, 2)
    pos = grid_positions(som.rows, som.cols)
    gap = np.max(np.abs(pos[c[:, 0]] - pos[c[:, 1]]), axis=-1)
    return float(np.mean(gap > 1))
