"""A map's answer to an input: the winner's weight, or an interpolation (eq 5-10).

Each input ``x`` (sign-canonicalised to ``w >= 0``, the hemisphere the map was trained on)
is answered from its winner ``w_c`` and ``n`` runner-up nodes ``w_c1 .. w_cn`` (method.md,
point 4: ``n`` runner-ups *besides* the winner). Methods (:data:`METHODS`):

``discrete``
    ``w_c``.
``average`` (eq 5)
    mean of the ``n + 1`` nodes.
``weighted`` (eq 6-7)
    ``sum_i alpha_i w_ci`` with ``alpha_i = (D - d_i) / D``, ``D = sum_j d_j`` and
    ``d_i = |x - w_ci|``. As printed the weights sum to ``n`` (method.md, point 5), so by
    default they are divided by ``n``; ``weighting="literal"`` keeps the printed form.
``geometric`` (eq 8-10)
    the winner plus the component of ``x - w_c`` along the directions to the runner-ups
    (method.md, point 6). Variants (:data:`GEOMETRIC_VARIANTS`):

    * ``projection``: eq 8 as printed (with ``|d_xc|`` read as ``|x - w_c|``), the
      unbounded projection on each line ``w_c -> w_ci``, summed;
    * ``bounded``: directions Gram-Schmidt orthogonalised in runner-up order, each step
      clamped to half the spacing ``|w_ci - w_c| / 2``;
    * ``topological``: ``bounded``, with the runner-ups chosen among the winner's eight
      grid neighbours (Goppert and Rosenstiel's topological neighbourhood) instead of the
      whole map.

    The default is ``topological``: on the default map (45 degree cone, 2 runner-ups) it
    scores nearly the MSE of ``bounded`` while its answers stay much closer to the cone
    for inputs far outside, where the nearest runner-ups of ``bounded`` can lie across
    the map (``benchmarks``/note of the core issue give the figures; ``jointlimit
    evaluate`` reproduces them). ``projection`` extrapolates without bound and is kept to
    show the printed equation's behaviour.

The result is normalised to a unit quaternion unless ``normalize=False`` (method.md,
point 7), which gives the raw value the paper's MSE is computed on.

The same function body serves NumPy (one query per physics step) and ``jax.numpy``
(jitted, for data sets): :func:`output` picks by ``backend``. The tests check that both
give the same numbers. JAX is imported only when the ``jax`` backend is first used, so
the per-step path does not load it.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Literal

import numpy as np

from ..errors import Error

__all__ = [
    "METHODS",
    "GEOMETRIC_VARIANTS",
    "WEIGHTINGS",
    "OutputSpec",
    "OutputSpecError",
    "output",
    "nearest_distance",
    "grid_neighbours",
    "answer_one",
    "combine_one",
    "EPS",
]


class OutputSpecError(Error, ValueError):
    """A map answer that cannot be given: an unknown method, weighting or variant, a bad
    node count, or what a variant needs missing (still a ``ValueError``)."""


Method = Literal["discrete", "average", "weighted", "geometric"]
METHODS: tuple[str, ...] = ("discrete", "average", "weighted", "geometric")
GEOMETRIC_VARIANTS: tuple[str, ...] = ("topological", "bounded", "projection")
WEIGHTINGS: tuple[str, ...] = ("normalized", "literal")
# the indices that :func:`combine_one` takes for a method and a geometric variant
_M_DISCRETE, _M_AVERAGE, _M_WEIGHTED = (METHODS.index(m) for m in METHODS[:3])
_G_PROJECTION = GEOMETRIC_VARIANTS.index("projection")

#: Below this a length or a sum of distances counts as zero in the answer's formulas
#: (the compiled engines use the same value).
EPS = 1e-12
_EPS = EPS


@dataclasses.dataclass(frozen=True)
class OutputSpec:
    """How a map answers.

    Attributes:
        method: one of :data:`METHODS` (default ``"geometric"``).
        n_nodes: runner-up nodes besides the winner (Table I: 2). Ignored by ``discrete``.
        weighting: ``"normalized"`` (default) or ``"literal"`` eq 7.
        geometric: the geometric variant, one of :data:`GEOMETRIC_VARIANTS` (default
            ``"topological"``).
        normalize: return unit quaternions (default) or the raw interpolation.
    """

    method: Method = "geometric"
    n_nodes: int = 2
    weighting: str = "normalized"
    geometric: str = "topological"
    normalize: bool = True

    def __post_init__(self):
        if self.method not in METHODS:
            raise OutputSpecError(f"method must be one of {METHODS}; got {self.method!r}")
        n = self.n_nodes
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
            raise OutputSpecError(f"n_nodes must be an integer >= 0; got {n!r}")
        object.__setattr__(self, "n_nodes", int(n))
        if self.weighting not in WEIGHTINGS:
            raise OutputSpecError(f"weighting must be one of {WEIGHTINGS}; got {self.weighting!r}")
        if self.geometric not in GEOMETRIC_VARIANTS:
            raise OutputSpecError(
                f"geometric must be one of {GEOMETRIC_VARIANTS}; got {self.geometric!r}"
            )
        if not isinstance(self.normalize, bool | np.bool_):  # bool("no") is True
            raise OutputSpecError(f"normalize must be True or False; got {self.normalize!r}")
        object.__setattr__(self, "normalize", bool(self.normalize))
        if self.method == "geometric" and self.geometric == "topological" and self.n_nodes > 8:
            raise OutputSpecError(
                "the topological variant has at most 8 grid neighbours (n_nodes <= 8)"
            )

    @property
    def label(self) -> str:
        """Short name such as ``geometric-bounded-2`` for tables and plots."""
        if self.method == "discrete" or self.n_nodes == 0:
            return "discrete"
        extra = {
            "weighted": f"-{self.weighting}" if self.weighting != "normalized" else "",
            "geometric": f"-{self.geometric}",
        }.get(self.method, "")
        return f"{self.method}{extra}-{self.n_nodes}"


@functools.lru_cache(maxsize=32)
def grid_neighbours(rows: int, cols: int) -> np.ndarray:
    """``(rows * cols, 8)`` indices of each node's 8 grid neighbours, ``-1`` past the edge.

    The result is cached and read-only.
    """
    r, c = np.divmod(np.arange(rows * cols), cols)
    out = []
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            if dr == 0 and dc == 0:
                continue
            rr, cc = r + dr, c + dc
            inside = (rr >= 0) & (rr < rows) & (cc >= 0) & (cc < cols)
            out.append(np.where(inside, rr * cols + cc, -1))
    table = np.stack(out, axis=-1)
    table.setflags(write=False)
    return table


# ------------------------------------------------------------------ shared body (np / jnp)
def _sq_dist(xp, w, x):
    """``(M, K)`` squared distances from inputs ``x (M, 4)`` to nodes ``w (K, 4)``."""
    d2 = xp.sum(w * w, axis=-1)[None, :] - 2.0 * (x @ w.T) + xp.sum(x * x, axis=-1)[:, None]
    return xp.maximum(d2, 0.0)


def _smallest(xp, d2, k: int):
    """Indices ``(M, k)`` of the ``k`` smallest entries of each row, smallest first."""
    if xp is np:
        if k < d2.shape[-1]:
            part = np.argpartition(d2, k - 1, axis=-1)[:, :k]
        else:
            part = np.broadcast_to(np.arange(d2.shape[-1]), d2.shape)
        order = np.argsort(np.take_along_axis(d2, part, axis=-1), axis=-1, kind="stable")
        return np.take_along_axis(part, order, axis=-1)
    import jax  # only traced code gets here

    # as NumPy's branch: asked for more than the row holds, every entry (a static shape)
    return jax.lax.top_k(-d2, min(k, d2.shape[-1]))[1]


def _nodes(xp, w, x, spec: OutputSpec, neighbours):
    """Winner first, then runner-ups: indices ``(M, n + 1)`` and distances ``(M, n + 1)``."""
    d2 = _sq_dist(xp, w, x)
    n = 0 if spec.method == "discrete" else spec.n_nodes
    if spec.method == "geometric" and spec.geometric == "topological" and n > 0:
        c0 = xp.argmin(d2, axis=-1)[:, None]
        cand = neighbours[c0[:, 0]]  # (M, 8)
        dc = xp.take_along_axis(d2, xp.maximum(cand, 0), axis=-1)
        dc = xp.where(cand < 0, xp.inf, dc)
        pick = _smallest(xp, dc, n)
        picked = xp.take_along_axis(cand, pick, axis=-1)
        # A winner on an edge or corner has fewer than 8 neighbours: a missing one (-1)
        # must not index the map from its end; it repeats the winner, whose zero step
        # adds nothing.
        picked = xp.where(picked < 0, c0, picked)
        idx = xp.concatenate([c0, picked], axis=-1)
    else:
        idx = _smallest(xp, d2, n + 1)
    return idx, xp.sqrt(xp.take_along_axis(d2, idx, axis=-1))


def _answer(xp, w, x, spec: OutputSpec, neighbours):
    idx, d = _nodes(xp, w, x, spec, neighbours)
    return _combine(xp, w[idx], d, x, spec)


def _combine(xp, nodes, d, x, spec: OutputSpec):
    """The answer from the chosen ``nodes (M, n + 1, 4)`` (winner first), their distances
    ``d (M, n + 1)`` to the inputs ``x (M, 4)``."""
    wc = nodes[:, 0]
    n = nodes.shape[1] - 1
    if spec.method == "discrete" or n == 0:
        out = wc
    elif spec.method == "average":  # eq 5
        out = xp.mean(nodes, axis=1)
    elif spec.method == "weighted":  # eq 6-7
        total = xp.sum(d, axis=-1, keepdims=True)
        ok = total > _EPS
        alpha = (total - d) / xp.where(ok, total, 1.0)
        if spec.weighting == "normalized":
            alpha = alpha / n
        onehot = xp.zeros_like(d)
        onehot = xp.concatenate([xp.ones_like(d[:, :1]), onehot[:, 1:]], axis=-1)
        alpha = xp.where(ok, alpha, onehot)  # x sits on every node: answer the winner
        out = xp.sum(alpha[..., None] * nodes, axis=1)
    else:  # geometric, eq 8-10
        e = x - wc
        out = wc
        basis = []
        for i in range(1, n + 1):
            v = nodes[:, i] - wc
            spacing = xp.linalg.norm(v, axis=-1, keepdims=True)
            if spec.geometric != "projection":
                for u in basis:  # Gram-Schmidt against earlier directions
                    v = v - xp.sum(v * u, axis=-1, keepdims=True) * u
            length = xp.linalg.norm(v, axis=-1, keepdims=True)
            ok = length > _EPS
            u = xp.where(ok, v / xp.where(ok, length, 1.0), 0.0)
            t = xp.sum(e * u, axis=-1, keepdims=True)
            if spec.geometric != "projection":
                t = xp.clip(t, -0.5 * spacing, 0.5 * spacing)
            out = out + t * u
            basis.append(u)
    if spec.normalize:
        norm = xp.linalg.norm(out, axis=-1, keepdims=True)
        ok = norm > _EPS
        wc_norm = xp.linalg.norm(wc, axis=-1, keepdims=True)
        out = xp.where(ok, out / xp.where(ok, norm, 1.0), wc / xp.maximum(wc_norm, _EPS))
    return out


def combine_one(nodes, d, x, method, literal, geom, normalize):
    """:func:`_combine` for one input, in plain floats and loops (numba compiles it for
    the kernels; :func:`answer_one` calls it as it is): ``nodes (n + 1, 4)`` winner
    first, distances ``d (n + 1,)``, input ``x (4,)``; ``method`` and ``geom`` are
    indices into :data:`METHODS` and :data:`GEOMETRIC_VARIANTS`, ``literal`` the eq 7
    weighting as printed, ``normalize`` whether to return a unit answer."""
    n = nodes.shape[0] - 1
    out = nodes[0].copy()
    if method == _M_DISCRETE or n == 0:
        pass
    elif method == _M_AVERAGE:  # eq 5
        for i in range(1, n + 1):
            out += nodes[i]
        out /= n + 1
    elif method == _M_WEIGHTED:  # eq 6-7
        total = 0.0
        for i in range(n + 1):
            total += d[i]
        out[:] = 0.0
        for i in range(n + 1):
            if total > _EPS:
                alpha = (total - d[i]) / total
                if not literal:
                    alpha = alpha / n
            else:  # x sits on every node: answer the winner
                alpha = 1.0 if i == 0 else 0.0
            out += alpha * nodes[i]
    else:  # geometric, eq 8-10, in loops over the 4 components (no temporary arrays;
        # the sums run in np.sum's order, from 0 upwards)
        basis = np.zeros((n, 4))
        v = np.empty(4)
        for i in range(1, n + 1):
            ss = 0.0
            for c in range(4):
                v[c] = nodes[i, c] - nodes[0, c]
                ss += v[c] * v[c]
            spacing = math.sqrt(ss)
            if geom != _G_PROJECTION:
                for b in range(i - 1):  # Gram-Schmidt against earlier directions
                    dot = 0.0
                    for c in range(4):
                        dot += v[c] * basis[b, c]
                    for c in range(4):
                        v[c] = v[c] - dot * basis[b, c]
            ss = v[0] * v[0] + v[1] * v[1] + v[2] * v[2] + v[3] * v[3]
            length = math.sqrt(ss)
            if length > _EPS:
                for c in range(4):
                    basis[i - 1, c] = v[c] / length
            t = 0.0
            for c in range(4):
                t += (x[c] - nodes[0, c]) * basis[i - 1, c]
            if geom != _G_PROJECTION:
                t = min(max(t, -0.5 * spacing), 0.5 * spacing)
            for c in range(4):
                out[c] = out[c] + t * basis[i - 1, c]
    if normalize:
        ss = out[0] * out[0] + out[1] * out[1] + out[2] * out[2] + out[3] * out[3]
        norm = math.sqrt(ss)
        if norm > _EPS:
            for c in range(4):
                out[c] = out[c] / norm
        else:
            ss = (
                nodes[0, 0] * nodes[0, 0]
                + nodes[0, 1] * nodes[0, 1]
                + nodes[0, 2] * nodes[0, 2]
                + nodes[0, 3] * nodes[0, 3]
            )
            w0 = max(math.sqrt(ss), _EPS)
            for c in range(4):
                out[c] = nodes[0, c] / w0
    return out


def answer_one(w, w2, x, spec: OutputSpec, neighbours=None) -> np.ndarray:
    """:func:`output` for one input ``x (4,)`` (unit, ``w >= 0``): the same selection
    and the same :func:`_combine`, without the batch machinery.

    Args:
        w: ``(K, 4)`` float64 weights; ``w2``: their squared norms ``(K,)``.
        neighbours: :func:`grid_neighbours` table, for the ``topological`` variant.
    """
    d2 = np.maximum(w2 - 2.0 * (w @ x) + x @ x, 0.0)
    n = 0 if spec.method == "discrete" else spec.n_nodes
    if n == 0:
        idx = np.array([np.argmin(d2)])
    elif spec.method == "geometric" and spec.geometric == "topological":
        c0 = int(np.argmin(d2))
        cand = neighbours[c0]
        dc = np.where(cand < 0, np.inf, d2[np.maximum(cand, 0)])
        pick = cand[_smallest(np, dc[None], n)[0]]
        idx = np.concatenate([[c0], np.where(pick < 0, c0, pick)])
    else:
        idx = _smallest(np, d2[None], n + 1)[0]
    return combine_one(
        w[idx],
        np.sqrt(d2[idx]),
        x,
        METHODS.index(spec.method),
        spec.weighting == "literal",
        GEOMETRIC_VARIANTS.index(spec.geometric),
        spec.normalize,
    )


@functools.cache
def _answer_jax():
    """The jitted JAX form of :func:`_answer`, made on first use (JAX loads then)."""
    import jax
    import jax.numpy as jnp

    def answer(w, x, neighbours, spec):
        return _answer(jnp, w, x, spec, neighbours)

    return jax.jit(answer, static_argnames=("spec",))


def output(
    weights,
    x,
    spec: OutputSpec = OutputSpec(),
    *,
    rows: int | None = None,
    cols: int | None = None,
    backend: str = "numpy",
) -> np.ndarray:
    """The map's answer for each input.

    Args:
        weights: ``(K, 4)`` node weights.
        x: ``(..., 4)`` inputs, already sign-canonicalised (``w >= 0``) and checked.
        spec: the output method.
        rows, cols: grid shape, needed by the ``topological`` variant only.
        backend: ``"numpy"`` (float64) or ``"jax"`` (jitted, float32).

    Returns:
        ``(..., 4)`` answers (unit quaternions unless ``spec.normalize`` is False).
    """
    shape = np.shape(x)
    flat = np.reshape(np.asarray(x, dtype=np.float64), (-1, 4))
    neighbours = None
    if spec.method == "geometric" and spec.geometric == "topological":
        if rows is None or cols is None or rows * cols != len(weights):
            raise OutputSpecError("the topological variant needs the grid shape (rows, cols)")
        neighbours = grid_neighbours(rows, cols)
    if backend == "numpy":
        out = _answer(np, np.asarray(weights, dtype=np.float64), flat, spec, neighbours)
    elif backend == "jax":
        import jax.numpy as jnp

        nb = None if neighbours is None else jnp.asarray(neighbours)
        out = np.asarray(
            _answer_jax()(
                jnp.asarray(weights, jnp.float32), jnp.asarray(flat, jnp.float32), nb, spec
            ),
            dtype=np.float64,
        )
    else:
        raise OutputSpecError(f"backend must be 'numpy' or 'jax'; got {backend!r}")
    return out.reshape(shape)


def nearest_distance(weights, x) -> np.ndarray:
    """Euclidean (R^4) distance ``(...)`` from each input ``x (..., 4)`` to its winner."""
    shape = np.shape(x)[:-1]
    flat = np.reshape(np.asarray(x, dtype=np.float64), (-1, 4))
    d2 = _sq_dist(np, np.asarray(weights, dtype=np.float64), flat)
    return np.sqrt(np.min(d2, axis=-1)).reshape(shape)
