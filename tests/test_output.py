"""The map's answer (jointlimit.som.output) against slow per-input implementations."""

from __future__ import annotations

import numpy as np
import pytest

from jointlimit import SwingCone, test_set
from jointlimit.som.output import (
    GEOMETRIC_VARIANTS,
    METHODS,
    OutputSpec,
    grid_neighbours,
    nearest_distance,
    output,
)

ROWS, COLS = 5, 6
N_NODES = (0, 1, 2, 4)

# Every (method, weighting, geometric variant) combination.
KINDS = [
    ("discrete", "normalized", "topological"),
    ("average", "normalized", "topological"),
    ("weighted", "normalized", "topological"),
    ("weighted", "literal", "topological"),
    ("geometric", "normalized", "topological"),
    ("geometric", "normalized", "bounded"),
    ("geometric", "normalized", "projection"),
]
KIND_IDS = ["discrete", "average", "weighted", "weighted-literal"] + [
    f"geometric-{g}" for g in GEOMETRIC_VARIANTS
]


def make_spec(kind, n, normalize=True) -> OutputSpec:
    method, weighting, geometric = kind
    return OutputSpec(
        method=method, n_nodes=n, weighting=weighting, geometric=geometric, normalize=normalize
    )


@pytest.fixture(scope="module")
def weights() -> np.ndarray:
    """A map-like grid: smooth pure swings over a 5x6 grid, slightly inside the sphere."""
    rng = np.random.default_rng(7)
    k = ROWS * COLS
    r, c = np.divmod(np.arange(k), COLS)
    a = 0.35 * (r - (ROWS - 1) / 2) / ((ROWS - 1) / 2)
    b = 0.35 * (c - (COLS - 1) / 2) / ((COLS - 1) / 2)
    w = np.stack([np.sqrt(1.0 - a**2 - b**2), a, b, np.zeros(k)], axis=-1)
    return 0.97 * w + 0.01 * rng.normal(size=(k, 4))


@pytest.fixture(scope="module")
def inputs() -> np.ndarray:
    """Valid and invalid swings (w >= 0) plus random orientations."""
    ts = test_set(SwingCone(45.0), 300, seed=5)
    rng = np.random.default_rng(9)
    q = rng.normal(size=(100, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(q[:, :1] < 0, -q, q)
    return np.concatenate([ts.inputs, q])


# ------------------------------------------------------------ the slow reference answers
def brute_neighbours(k: int, rows: int, cols: int) -> list[int]:
    rk, ck = divmod(k, cols)
    return [
        j
        for j in range(rows * cols)
        if j != k and max(abs(j // cols - rk), abs(j % cols - ck)) == 1
    ]


def ref_nodes(w, x, spec: OutputSpec, rows, cols) -> tuple[int, list[int], np.ndarray]:
    """Winner, runner-ups (nearest first) and the distances of all nodes, for one input."""
    d = np.array([np.linalg.norm(x - wk) for wk in w])
    order = list(np.argsort(d, kind="stable"))
    n = 0 if spec.method == "discrete" else spec.n_nodes
    c = int(order[0])
    if spec.method == "geometric" and spec.geometric == "topological":
        nb = sorted(brute_neighbours(c, rows, cols), key=lambda j: d[j])
        run = nb[:n]
    else:
        run = [int(j) for j in order[1 : n + 1]]
    return c, run, d


def ref_answer(w, x, spec: OutputSpec, rows=ROWS, cols=COLS) -> np.ndarray:
    c, run, d = ref_nodes(w, x, spec, rows, cols)
    wc = w[c]
    n = len(run)
    if spec.method == "discrete" or spec.n_nodes == 0:
        out = wc.copy()
    elif spec.method == "average":  # eq 5
        out = (wc + sum(w[j] for j in run)) / (n + 1)
    elif spec.method == "weighted":  # eq 6-7
        idx = [c] + run
        big_d = sum(d[j] for j in idx)
        alphas = [(big_d - d[j]) / big_d for j in idx]
        if spec.weighting == "normalized":
            alphas = [a / n for a in alphas]
        out = sum(a * w[j] for a, j in zip(alphas, idx, strict=True))
    elif spec.geometric == "projection":  # eq 8 read as a projection on each line
        out = wc.copy()
        for j in run:
            u = (w[j] - wc) / np.linalg.norm(w[j] - wc)
            out = out + np.dot(x - wc, u) * u
    else:  # bounded / topological: Gram-Schmidt, each step clamped to half the spacing
        out = wc.copy()
        basis = []
        for j in run:
            v = w[j] - wc
            half = 0.5 * np.linalg.norm(v)
            for u in basis:
                v = v - np.dot(v, u) * u
            u = v / np.linalg.norm(v)
            t = min(max(np.dot(x - wc, u), -half), half)
            out = out + t * u
            basis.append(u)
    if spec.normalize:
        out = out / np.linalg.norm(out)
    return out


def clear_margin(w, x, rows=ROWS, cols=COLS, gap=1e-4) -> np.ndarray:
    """Inputs whose node ranking is unambiguous (no near-ties among the 6 nearest nodes,
    nor among the winner's grid neighbours), so float32 and float64 pick the same nodes."""
    keep = np.ones(len(x), dtype=bool)
    for i, xi in enumerate(x):
        d = np.linalg.norm(w - xi, axis=-1)
        s = np.sort(d)
        nb = np.sort(d[brute_neighbours(int(np.argmin(d)), rows, cols)])
        keep[i] = np.min(np.diff(s[:6])) > gap and np.min(np.diff(nb)) > gap
    return keep


@pytest.fixture(scope="module")
def clear_inputs(weights, inputs) -> np.ndarray:
    x = inputs[clear_margin(weights, inputs)]
    assert len(x) >= 300
    return x


# ------------------------------------------------------------------------------ tests
@pytest.mark.parametrize("n", N_NODES)
@pytest.mark.parametrize("kind", KINDS, ids=KIND_IDS)
def test_unit_quaternions_when_normalized(weights, inputs, kind, n):
    out = output(weights, inputs, make_spec(kind, n), rows=ROWS, cols=COLS)
    assert out.shape == inputs.shape
    assert np.all(np.isfinite(out))
    np.testing.assert_allclose(np.linalg.norm(out, axis=-1), 1.0, atol=1e-12)


@pytest.mark.parametrize("normalize", [True, False])
@pytest.mark.parametrize("n", N_NODES)
@pytest.mark.parametrize("kind", KINDS, ids=KIND_IDS)
def test_matches_slow_reference(weights, clear_inputs, kind, n, normalize):
    spec = make_spec(kind, n, normalize)
    out = output(weights, clear_inputs, spec, rows=ROWS, cols=COLS)
    ref = np.stack([ref_answer(weights, xi, spec) for xi in clear_inputs])
    np.testing.assert_allclose(out, ref, atol=1e-10, rtol=1e-10)


@pytest.mark.parametrize("n", N_NODES)
@pytest.mark.parametrize("kind", KINDS, ids=KIND_IDS)
def test_numpy_and_jax_backends_agree(weights, clear_inputs, kind, n):
    spec = make_spec(kind, n)
    a = output(weights, clear_inputs, spec, rows=ROWS, cols=COLS, backend="numpy")
    b = output(weights, clear_inputs, spec, rows=ROWS, cols=COLS, backend="jax")
    # The map's nodes lie near a 2-D surface: Gram-Schmidt's third and fourth directions
    # are what is left after cancelling ~99% of a difference vector, so float32 rounding
    # grows ~100x there (measured: 1.3e-5). That is conditioning, not a backend mismatch.
    atol = 5e-5 if kind[0] == "geometric" and kind[2] != "projection" and n > 2 else 1e-5
    np.testing.assert_allclose(a, b, atol=atol, rtol=0)


@pytest.mark.parametrize("kind", KINDS[1:], ids=KIND_IDS[1:])
def test_numpy_and_jax_backends_agree_unnormalized(weights, clear_inputs, kind):
    spec = make_spec(kind, 2, normalize=False)
    a = output(weights, clear_inputs, spec, rows=ROWS, cols=COLS, backend="numpy")
    b = output(weights, clear_inputs, spec, rows=ROWS, cols=COLS, backend="jax")
    np.testing.assert_allclose(a, b, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("kind", KINDS, ids=KIND_IDS)
def test_zero_nodes_is_discrete(weights, inputs, kind):
    discrete = output(weights, inputs, OutputSpec(method="discrete", normalize=False))
    out = output(weights, inputs, make_spec(kind, 0, normalize=False), rows=ROWS, cols=COLS)
    np.testing.assert_array_equal(out, discrete)
    # The discrete answer is the winner's weight itself.
    c = np.argmin(np.linalg.norm(inputs[:, None] - weights[None], axis=-1), axis=-1)
    np.testing.assert_array_equal(discrete, weights[c])


@pytest.mark.parametrize("n", [1, 2, 4])
def test_literal_weighting_is_n_times_normalized(weights, inputs, n):
    lit = output(weights, inputs, OutputSpec("weighted", n, "literal", normalize=False))
    nrm = output(weights, inputs, OutputSpec("weighted", n, "normalized", normalize=False))
    np.testing.assert_allclose(lit, n * nrm, atol=1e-12)
    # Normalised to unit length, both give the same orientation.
    a = output(weights, inputs, OutputSpec("weighted", n, "literal"))
    b = output(weights, inputs, OutputSpec("weighted", n, "normalized"))
    np.testing.assert_allclose(a, b, atol=1e-12)


def test_literal_weighting_doubles_norm_with_two_nodes(weights, inputs):
    # method.md point 5: with the winner and two runner-ups eq 7 as printed doubles the output.
    lit = output(weights, inputs, OutputSpec("weighted", 2, "literal", normalize=False))
    norms = np.linalg.norm(lit, axis=-1)
    assert np.all((norms > 1.8) & (norms < 2.05))
    nrm = output(weights, inputs, OutputSpec("weighted", 2, "normalized", normalize=False))
    assert np.all(np.linalg.norm(nrm, axis=-1) < 1.03)


def test_geometric_is_exact_on_a_node_and_within_half_spacing(weights):
    # An input on a node answers that node (bounded: no step since x - w_c = 0).
    for variant in GEOMETRIC_VARIANTS:
        spec = OutputSpec("geometric", 2, geometric=variant, normalize=False)
        out = output(weights, weights, spec, rows=ROWS, cols=COLS)
        np.testing.assert_allclose(out, weights, atol=1e-12)


def test_bounded_step_is_clamped():
    # Three nodes on one great circle; an input far beyond the end node 0 projects on the
    # line 0 -> 1 at t < -spacing / 2, so the bounded step is clamped to half the spacing.
    a = np.array([0.0, 0.1, 0.2])
    w = np.stack([np.cos(a), np.sin(a), 0 * a, 0 * a], axis=-1)
    x = np.array([[np.cos(-0.5), np.sin(-0.5), 0.0, 0.0]])
    spacing = np.linalg.norm(w[1] - w[0])
    for variant in ("bounded", "topological"):
        spec = OutputSpec("geometric", 1, geometric=variant, normalize=False)
        out = output(w, x, spec, rows=1, cols=3)
        np.testing.assert_allclose(out[0], w[0] - 0.5 * (w[1] - w[0]), atol=1e-12)
    proj = output(w, x, OutputSpec("geometric", 1, geometric="projection", normalize=False))
    t = np.dot(x[0] - w[0], (w[1] - w[0]) / spacing)
    assert t < -0.5 * spacing
    np.testing.assert_allclose(proj[0], w[0] + t * (w[1] - w[0]) / spacing, atol=1e-12)


def test_topological_at_corner_with_more_nodes_than_neighbours(weights):
    # The corner node 0 has only 3 grid neighbours; asking for 4 runner-ups must use those
    # 3 and nothing else (never a far node such as the last one in the grid).
    x = weights[0] + np.array([0.0, -0.05, -0.05, 0.0])
    x = (x / np.linalg.norm(x))[None]
    spec = OutputSpec("geometric", 4, geometric="topological", normalize=False)
    c, run, _ = ref_nodes(weights, x[0], spec, ROWS, COLS)
    assert c == 0 and sorted(run) == [1, COLS, COLS + 1]
    ref = ref_answer(weights, x[0], spec)
    for backend in ("numpy", "jax"):
        out = output(weights, x, spec, rows=ROWS, cols=COLS, backend=backend)
        np.testing.assert_allclose(out[0], ref, atol=1e-6)
    three = OutputSpec("geometric", 3, geometric="topological", normalize=False)
    np.testing.assert_allclose(
        output(weights, x, spec, rows=ROWS, cols=COLS),
        output(weights, x, three, rows=ROWS, cols=COLS),
        atol=1e-12,
    )


def test_output_keeps_leading_shape(weights, inputs):
    x = inputs[:12].reshape(3, 4, 4)
    out = output(weights, x, OutputSpec(), rows=ROWS, cols=COLS)
    assert out.shape == (3, 4, 4)
    flat = output(weights, inputs[:12], OutputSpec(), rows=ROWS, cols=COLS)
    np.testing.assert_array_equal(out.reshape(12, 4), flat)
    single = output(weights, inputs[0], OutputSpec(), rows=ROWS, cols=COLS)
    assert single.shape == (4,)
    np.testing.assert_array_equal(single, flat[0])


def test_nearest_distance(weights, inputs):
    d = nearest_distance(weights, inputs)
    ref = np.min(np.linalg.norm(inputs[:, None] - weights[None], axis=-1), axis=-1)
    np.testing.assert_allclose(d, ref, atol=1e-7)
    assert nearest_distance(weights, inputs[:6].reshape(2, 3, 4)).shape == (2, 3)


# ------------------------------------------------------------------- grid neighbours
def test_grid_neighbours_corners_and_edges():
    nb = grid_neighbours(3, 4)
    assert nb.shape == (12, 8)
    # Offsets in order (-1,-1), (-1,0), (-1,1), (0,-1), (0,1), (1,-1), (1,0), (1,1).
    np.testing.assert_array_equal(nb[0], [-1, -1, -1, -1, 1, -1, 4, 5])  # top-left
    np.testing.assert_array_equal(nb[3], [-1, -1, -1, 2, -1, 6, 7, -1])  # top-right
    np.testing.assert_array_equal(nb[8], [-1, 4, 5, -1, 9, -1, -1, -1])  # bottom-left
    np.testing.assert_array_equal(nb[11], [6, 7, -1, 10, -1, -1, -1, -1])  # bottom-right
    np.testing.assert_array_equal(nb[1], [-1, -1, -1, 0, 2, 4, 5, 6])  # top edge
    np.testing.assert_array_equal(nb[4], [-1, 0, 1, -1, 5, -1, 8, 9])  # left edge
    np.testing.assert_array_equal(nb[5], [0, 1, 2, 4, 6, 8, 9, 10])  # interior


@pytest.mark.parametrize("rows, cols", [(1, 1), (1, 5), (4, 1), (3, 4), (5, 6)])
def test_grid_neighbours_brute_force(rows, cols):
    nb = grid_neighbours(rows, cols)
    for k in range(rows * cols):
        got = sorted(int(j) for j in nb[k] if j >= 0)
        assert got == brute_neighbours(k, rows, cols)
        assert np.count_nonzero(nb[k] < 0) == 8 - len(got)


# ----------------------------------------------------------------------- spec errors
@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(method="foo"), "method"),
        (dict(n_nodes=-1), "n_nodes"),
        (dict(n_nodes=True), "n_nodes"),
        (dict(n_nodes=1.5), "n_nodes"),
        (dict(weighting="inverse"), "weighting"),
        (dict(geometric="foo"), "geometric"),
        (dict(method="geometric", geometric="topological", n_nodes=9), "8"),
    ],
)
def test_output_spec_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        OutputSpec(**kwargs)


def test_output_spec_defaults_and_labels():
    s = OutputSpec()
    assert (s.method, s.n_nodes, s.weighting, s.geometric, s.normalize) == (
        "geometric",
        2,
        "normalized",
        "topological",
        True,
    )
    assert s.label == "geometric-topological-2"
    assert OutputSpec("weighted", 3, "literal").label == "weighted-literal-3"
    assert OutputSpec("average", 0).label == "discrete"
    assert set(METHODS) == {"discrete", "average", "weighted", "geometric"}
    # Nine neighbours are fine for a non-topological method.
    assert OutputSpec("geometric", 9, geometric="bounded").n_nodes == 9


def test_output_argument_errors(weights, inputs):
    with pytest.raises(ValueError, match="grid shape"):
        output(weights, inputs, OutputSpec())
    with pytest.raises(ValueError, match="grid shape"):
        output(weights, inputs, OutputSpec(), rows=4, cols=4)
    with pytest.raises(ValueError, match="backend"):
        output(weights, inputs, OutputSpec("average"), backend="torch")
