"""The optimised trainer (jointlimit.som.network) against plain implementations.

The trainer finds winners with a node-major full search and, for ``update="epoch"`` on a
CPU, with an exact local search (a window around the previous winner plus a lower bound
on the distance to every other node). Both must give the map of the plain algorithm:

* bit for bit the winners of the original JAX formulation
  ``argmin(|w|^2 - 2 x.w)`` written out over the 4 components (kept below as
  ``plain_bmu``), so local == full exactly, ties included;
* within float32 rounding the dense float64 NumPy reference (tests/reference_som.py).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jointlimit import SwingCone, training_swings
from jointlimit.som import network as som
from jointlimit.som.network import SOMConfig, train, train_many

try:  # tests/ on sys.path (pytest's default "prepend" import mode)
    from reference_som import reference_train
except ImportError:  # tests/ imported as a package
    from tests.reference_som import reference_train


@pytest.fixture(scope="module")
def data() -> np.ndarray:
    return training_swings(SwingCone(45.0), 240, seed=7)


def spread_init(data: np.ndarray, n_nodes: int, seed: int) -> np.ndarray:
    """Distinct training samples as initial weights (no near-coincident nodes)."""
    rng = np.random.default_rng(2000 + seed)
    return data[rng.choice(len(data), n_nodes, replace=False)]


def run(data, config: SOMConfig, init, search: str):
    """Train through the internal entry point with the winner search forced."""
    x = jnp.asarray(som.check_patterns(data), jnp.float32)
    w0 = jnp.asarray(init, jnp.float32)
    keys = som._keys(config.seed)[1]
    return som._run(x, w0, keys, config, None, batched=False, search=search)


def plain_bmu(x, w):
    """The original winner search: argmin over the last axis of the written-out score."""
    xw = sum(x[:, i, None] * w[None, :, i] for i in range(4))
    d2 = jnp.sum(w * w, axis=-1)[None, :] - 2.0 * xw
    c = jnp.argmin(d2, axis=-1)
    dmin = jnp.take_along_axis(d2, c[:, None], axis=-1)[:, 0] + jnp.sum(x * x, axis=-1)
    return c, jnp.maximum(dmin, 0.0)


@functools.partial(jax.jit, static_argnames=("rows", "cols"))
def plain_train(x, w, sigmas, phi, *, rows, cols):
    """The plain epoch-update trainer: full argmin search, then the batch update."""

    def epoch(w, sigma):
        c, d2 = plain_bmu(x, w)
        return som._apply(x, w, c, d2, sigma, phi, rows, cols)

    return jax.lax.scan(epoch, w, sigmas)


@functools.cache
def local_search(rows: int, cols: int, radius: int, capacity: int):
    """The jitted local search step, one compilation per grid shared by the tests."""
    return jax.jit(som._local_search(rows, cols, radius, capacity))


def small(**kw) -> SOMConfig:
    base = dict(rows=10, cols=10, epochs=40)
    base.update(kw)
    return SOMConfig(**base)


# --------------------------------------------------------------- full search == plain argmin
def test_full_search_equals_plain_argmin_bit_for_bit():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(300, 4)).astype(np.float32)
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    w = (0.01 * rng.uniform(-1, 1, size=(120, 4))).astype(np.float32)
    x[1:5] = x[0]
    w[[3, 7, 50]] = x[0]  # exact duplicates: ties must go to the first index, as argmin does
    c, d2 = jax.jit(som._bmu)(x, w)
    c0, d20 = jax.jit(plain_bmu)(x, w)
    np.testing.assert_array_equal(np.asarray(c), np.asarray(c0))
    np.testing.assert_array_equal(np.asarray(d2), np.asarray(d20))
    assert np.all(np.asarray(c)[:5] == 3)


def test_full_search_trainer_equals_plain_trainer_bit_for_bit(data):
    cfg = small(rows=9, cols=11, epochs=60)
    x = jnp.asarray(som.check_patterns(data), jnp.float32)
    for init in (spread_init(data, cfg.n_nodes, 0), som.initial_weights(cfg)):
        w, qe = run(data, cfg, init, "full")
        w0, qe0 = plain_train(
            x,
            jnp.asarray(init, jnp.float32),
            som.sigma_schedule(cfg).astype(np.float32),
            np.float32(cfg.phi),
            rows=cfg.rows,
            cols=cfg.cols,
        )
        np.testing.assert_array_equal(w, np.asarray(w0))
        np.testing.assert_array_equal(qe, np.asarray(qe0))


# ------------------------------------------------------------------ local search == full
@pytest.mark.parametrize(
    ("rows", "cols", "seed"), [(10, 10, 0), (7, 13, 1), (12, 9, 2), (3, 8, 3), (15, 15, 4)]
)
def test_local_search_equals_full_search_bit_for_bit(data, rows, cols, seed):
    cfg = small(rows=rows, cols=cols, epochs=50, seed=seed)
    for init in (spread_init(data, cfg.n_nodes, seed), som.initial_weights(cfg)):
        w_full, qe_full = run(data, cfg, init, "full")
        w_loc, qe_loc = run(data, cfg, init, "local")
        np.testing.assert_array_equal(w_loc, w_full)
        np.testing.assert_array_equal(qe_loc, qe_full)


def test_local_search_on_table_one_workload_equals_full_search():
    # 1000 patterns on the 25x25 grid, shortened to 150 epochs: the setting that is timed.
    data = training_swings(SwingCone(45.0), 1000, seed=0)
    cfg = SOMConfig(epochs=150)
    init = som.initial_weights(cfg)
    w_full, qe_full = run(data, cfg, init, "full")
    w_loc, qe_loc = run(data, cfg, init, "local")
    np.testing.assert_array_equal(w_loc, w_full)
    np.testing.assert_array_equal(qe_loc, qe_full)


@pytest.fixture
def local_on_small_grids(monkeypatch):
    """Let train() pick the local search on the small grids of these tests."""
    monkeypatch.setattr(som, "_LOCAL_MIN_NODES", 1)


@pytest.mark.parametrize("seed", [0, 1])
def test_optimised_epoch_trainer_matches_dense_reference(data, seed, local_on_small_grids):
    cfg = small(rows=10, cols=10, epochs=30, seed=seed)
    init = spread_init(data, cfg.n_nodes, seed)
    assert som._search_mode(cfg, batched=False) == (
        "local" if jax.default_backend() == "cpu" else "full"
    )
    trained = train(data, cfg, init=init)
    ref_w, ref_qe = reference_train(data, cfg, init)
    np.testing.assert_allclose(trained.weights, ref_w, atol=1e-4, rtol=0)
    np.testing.assert_allclose(trained.qe_history, ref_qe, atol=1e-4, rtol=0)


@pytest.mark.parametrize("seed", [0, 1])
def test_optimised_minibatch_trainer_matches_dense_reference(data, seed):
    cfg = small(rows=10, cols=10, epochs=20, update="minibatch", batch_size=64, seed=seed)
    init = spread_init(data, cfg.n_nodes, seed)
    trained = train(data, cfg, init=init)
    ref_w, ref_qe = reference_train(data, cfg, init)
    np.testing.assert_allclose(trained.weights, ref_w, atol=1e-4, rtol=0)
    np.testing.assert_allclose(trained.qe_history, ref_qe, atol=1e-4, rtol=0)


def test_local_search_is_refused_for_minibatch_updates(data):
    cfg = small(update="minibatch", batch_size=64, epochs=2)
    with pytest.raises(ValueError, match="epoch"):
        run(data, cfg, spread_init(data, cfg.n_nodes, 0), "local")


# --------------------------------------------------------------- the search step by step
def _true_outside_distance(x, w, c, rows, cols, radius):
    """float64 distance from each pattern to the nearest node outside its winner's window."""
    s = 2 * radius + 1
    r, col = np.divmod(np.arange(rows * cols), cols)
    top = np.clip(c // cols - radius, 0, rows - s)
    left = np.clip(c % cols - radius, 0, cols - s)
    out = (
        (r[None] < top[:, None])
        | (r[None] >= top[:, None] + s)
        | (col[None] < left[:, None])
        | (col[None] >= left[:, None] + s)
    )
    d = np.linalg.norm(x[:, None, :] - w[None], axis=-1)
    return np.min(np.where(out, d, np.inf), axis=1)


def test_local_search_steps_give_full_winners_and_valid_bounds(data):
    rows, cols, radius = 10, 10, som._LOCAL_RADIUS
    cfg = small(rows=rows, cols=cols, epochs=80)
    x = jnp.asarray(som.check_patterns(data), jnp.float32)
    x64 = np.asarray(x, np.float64)
    find = local_search(rows, cols, radius, som._local_capacity(len(x)))
    full = jax.jit(som._bmu)
    apply = jax.jit(som._apply, static_argnums=(6, 7))
    w = jnp.asarray(som.initial_weights(cfg))
    c = jnp.zeros(len(x), jnp.int32)
    lb = jnp.full(len(x), -1.0, jnp.float32)
    accepted = 0
    for sigma in som.sigma_schedule(cfg).astype(np.float32):
        ok_before = np.asarray(lb > 0)
        c, d2, lb = find(x, w, c, lb)
        c_full, d2_full = full(x, w)
        np.testing.assert_array_equal(np.asarray(c), np.asarray(c_full))
        np.testing.assert_array_equal(np.asarray(d2), np.asarray(d2_full))
        # The bound holds: no node outside the winner's window is nearer than lb.
        true = _true_outside_distance(
            x64, np.asarray(w, np.float64), np.asarray(c), rows, cols, radius
        )
        assert np.all(np.asarray(lb, np.float64) <= true)
        w_new, _ = apply(x, w, c, d2, sigma, np.float32(cfg.phi), rows, cols)
        lb = som._lower(lb, w, w_new)
        w = w_new
        accepted += int(ok_before.sum())
    assert accepted > 0  # the bounds did get used


def test_every_branch_of_the_fallback_gives_the_full_winners(data):
    # No valid bound: every pattern gets the full search; a few invalid bounds: the packed
    # full search; all valid: the window alone. Each must agree with the full search.
    rows, cols = 10, 10
    cfg = small(rows=rows, cols=cols, epochs=200)
    x = jnp.asarray(som.check_patterns(data), jnp.float32)
    w = jnp.asarray(train(data, cfg).weights, jnp.float32)
    capacity = som._local_capacity(len(x))
    find = local_search(rows, cols, som._LOCAL_RADIUS, capacity)
    c_full, d2_full = jax.jit(som._bmu)(x, w)
    # exact bounds from a first search with none
    c0, _, lb0 = find(x, w, jnp.zeros(len(x), jnp.int32), jnp.full(len(x), -1.0))
    np.testing.assert_array_equal(np.asarray(c0), np.asarray(c_full))
    for n_bad in (0, 1, capacity, len(x) // 2):
        lb = lb0.at[:n_bad].set(-1.0)
        c, d2, lb1 = find(x, w, c0, lb)
        np.testing.assert_array_equal(np.asarray(c), np.asarray(c_full))
        np.testing.assert_array_equal(np.asarray(d2), np.asarray(d2_full))
        assert np.all(np.asarray(lb1) > 0)
    # A stale previous winner (all patterns start at node 0) is recovered too.
    c, _, _ = find(x, w, jnp.zeros(len(x), jnp.int32), lb0)
    np.testing.assert_array_equal(np.asarray(c), np.asarray(c_full))


# ------------------------------------------------------------- entry points and settings
def test_search_mode_choice(monkeypatch):
    cpu = jax.default_backend() == "cpu"
    assert som._search_mode(SOMConfig(), batched=False) == ("local" if cpu else "full")
    assert som._search_mode(SOMConfig(), batched=True) == "full"
    assert som._search_mode(SOMConfig(update="minibatch"), batched=False) == "full"
    assert som._search_mode(SOMConfig(rows=10, cols=10), batched=False) == "full"
    monkeypatch.setattr(som, "_LOCAL_MIN_NODES", 1)
    assert som._search_mode(SOMConfig(rows=2, cols=60), batched=False) == "full"


def test_progress_chunks_give_the_same_map_with_the_local_search(data, local_on_small_grids):
    cfg = small(rows=12, cols=12, epochs=45)
    plain = train(data, cfg)
    chunked = train(data, cfg, progress=lambda done, total: None)
    np.testing.assert_array_equal(chunked.weights, plain.weights)
    np.testing.assert_array_equal(chunked.qe_history, plain.qe_history)


def test_vmapped_full_search_matches_unvmapped_local_search(data, local_on_small_grids):
    # train_many(vectorize=True) uses the full search under vmap; train uses the local one.
    cfg = small(rows=11, cols=10, epochs=30)
    assert som._search_mode(cfg, batched=False) == (
        "local" if jax.default_backend() == "cpu" else "full"
    )
    seeds = [0, 1, 2]
    init = np.stack([spread_init(data, cfg.n_nodes, s) for s in seeds])
    many = train_many(data, cfg, seeds=seeds, init=init, vectorize=True)
    for i, s in enumerate(seeds):
        one = train(data, dataclasses.replace(cfg, seed=s), init=init[i])
        np.testing.assert_allclose(many[i].weights, one.weights, atol=1e-5, rtol=0)
        np.testing.assert_allclose(many[i].qe_history, one.qe_history, atol=1e-5, rtol=0)


def test_local_search_with_fewer_patterns_than_its_packed_size(data):
    few = data[:20]  # below the packed size: only the window and the all-patterns fallback
    assert len(few) <= som._local_capacity(len(few))
    cfg = small(rows=4, cols=5, epochs=30)
    init = spread_init(few, cfg.n_nodes, 5)
    w_full, qe_full = run(few, cfg, init, "full")
    w_loc, qe_loc = run(few, cfg, init, "local")
    np.testing.assert_array_equal(w_loc, w_full)
    np.testing.assert_array_equal(qe_loc, qe_full)


@pytest.fixture
def tiny_blocks(monkeypatch):
    """Full searches over blocks of 128 patterns (as for very large problems)."""
    som._train_chunk.clear_cache()
    monkeypatch.setattr(som, "_BLOCK_ABOVE", 1000)
    monkeypatch.setattr(som, "_BLOCK_SCORES", 1000)
    yield
    som._train_chunk.clear_cache()  # the programs traced with tiny blocks


@pytest.mark.parametrize("search", ["full", "local"])
def test_full_search_in_blocks_equals_plain_trainer(data, search, tiny_blocks):
    # the shape of test_full_search_trainer_equals_plain_trainer_bit_for_bit: plain_train
    # (no blocks, so the same program) is compiled once
    cfg = small(rows=9, cols=11, epochs=60)
    init = som.initial_weights(cfg)
    x = jnp.asarray(som.check_patterns(data), jnp.float32)
    assert len(x) > 128  # more than one block, the last one padded
    w, qe = run(data, cfg, init, search)
    w0, qe0 = plain_train(
        x,
        jnp.asarray(init, jnp.float32),
        som.sigma_schedule(cfg).astype(np.float32),
        np.float32(cfg.phi),
        rows=cfg.rows,
        cols=cfg.cols,
    )
    np.testing.assert_array_equal(w, np.asarray(w0))
    np.testing.assert_array_equal(qe, np.asarray(qe0))
