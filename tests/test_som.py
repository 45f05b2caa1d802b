"""Batch SOM training (jointlimit.som.network) against a slow dense NumPy reference."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from jointlimit import SwingCone, training_swings
from jointlimit.som.network import (
    SOM,
    SOMConfig,
    _batch_update,
    grid_positions,
    initial_weights,
    minibatch_order,
    quantization_error,
    sigma_schedule,
    topographic_error,
    train,
    train_many,
    winners,
)

try:  # tests/ on sys.path (pytest's default "prepend" import mode)
    from reference_som import (
        dense_neighbourhood,
        reference_batch_update,
        reference_sigmas,
        reference_train,
    )
except ImportError:  # tests/ imported as a package
    from tests.reference_som import (
        dense_neighbourhood,
        reference_batch_update,
        reference_sigmas,
        reference_train,
    )

ROWS, COLS = 6, 5
N_DATA = 200


@pytest.fixture(scope="module")
def data() -> np.ndarray:
    return training_swings(SwingCone(45.0), N_DATA, seed=3)


def spread_init(data: np.ndarray, n_nodes: int, seed: int) -> np.ndarray:
    """Distinct training samples as initial weights (no near-coincident nodes)."""
    rng = np.random.default_rng(1000 + seed)
    return data[rng.choice(len(data), n_nodes, replace=False)]


def small_config(**kw) -> SOMConfig:
    base = dict(rows=ROWS, cols=COLS, epochs=30, batch_size=48)
    base.update(kw)
    return SOMConfig(**base)


# ------------------------------------------------------------------------- the reference
@pytest.mark.parametrize("update", ["epoch", "minibatch"])
@pytest.mark.parametrize("seed", [0, 1])
def test_train_matches_dense_reference(data, update, seed):
    cfg = small_config(update=update, seed=seed)
    init = spread_init(data, cfg.n_nodes, seed)
    som = train(data, cfg, init=init)
    ref_w, ref_qe = reference_train(data, cfg, init)
    np.testing.assert_allclose(som.weights, ref_w, atol=1e-4, rtol=0)
    np.testing.assert_allclose(som.qe_history, ref_qe, atol=1e-4, rtol=0)


def test_minibatch_remainder_and_large_batch(data):
    # 200 patterns in batches of 64: 3 batches, 8 patterns dropped per epoch.
    cfg = small_config(update="minibatch", batch_size=64, epochs=20, seed=2)
    init = spread_init(data, cfg.n_nodes, 2)
    som = train(data, cfg, init=init)
    ref_w, _ = reference_train(data, cfg, init)
    np.testing.assert_allclose(som.weights, ref_w, atol=1e-4, rtol=0)


def test_minibatch_with_one_full_batch_equals_epoch_update(data):
    # batch_size >= N: one batch of every pattern (shuffled), i.e. the epoch update.
    init = spread_init(data, ROWS * COLS, 4)
    mb = train(data, small_config(update="minibatch", batch_size=512, epochs=20), init=init)
    ep = train(data, small_config(update="epoch", batch_size=512, epochs=20), init=init)
    np.testing.assert_allclose(mb.weights, ep.weights, atol=1e-5, rtol=0)


def test_minibatch_differs_from_epoch_update(data):
    init = spread_init(data, ROWS * COLS, 5)
    mb = train(data, small_config(update="minibatch", batch_size=16, epochs=20), init=init)
    ep = train(data, small_config(update="epoch", batch_size=16, epochs=20), init=init)
    assert np.max(np.abs(mb.weights - ep.weights)) > 1e-3


def test_epoch_update_ignores_batch_size(data):
    init = spread_init(data, ROWS * COLS, 6)
    a = train(data, small_config(batch_size=8, epochs=20), init=init)
    b = train(data, small_config(batch_size=512, epochs=20), init=init)
    np.testing.assert_array_equal(a.weights, b.weights)


def test_separable_update_equals_dense():
    rng = np.random.default_rng(11)
    rows, cols = 4, 7
    x = rng.normal(size=(50, 4))
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    w = rng.normal(size=(rows * cols, 4))
    for sigma in (0.7, 2.5):
        new, qe = _batch_update(
            jnp.asarray(x, jnp.float32),
            jnp.asarray(w, jnp.float32),
            jnp.float32(sigma),
            jnp.float32(0.5),
            rows,
            cols,
        )
        ref, ref_qe = reference_batch_update(x, w, sigma, 0.5, rows, cols)
        np.testing.assert_allclose(np.asarray(new), ref, atol=2e-5, rtol=0)
        assert float(qe) == pytest.approx(ref_qe, abs=1e-5)


def test_update_keeps_weight_of_node_without_neighbourhood_mass():
    # A tiny sigma: every other node gets h < 1e-30 (or 0) and keeps its weight.
    rows, cols = 1, 40
    a = np.linspace(-1.0, 1.0, rows * cols)
    w = np.stack([np.cos(a), np.sin(a), 0.0 * a, 0.0 * a], axis=-1)
    x = w[:1] * np.array([1.0, 1.0, 0.0, 0.0])  # node 0's weight: its winner
    new, _ = _batch_update(
        jnp.asarray(x, jnp.float32), jnp.asarray(w, jnp.float32), 0.1, 0.5, rows, cols
    )
    new = np.asarray(new)
    np.testing.assert_allclose(new[0], x[0], atol=1e-6)
    np.testing.assert_allclose(new[1:], w[1:], atol=1e-7)
    ref, _ = reference_batch_update(x, w, 0.1, 0.5, rows, cols)
    np.testing.assert_allclose(new, ref, atol=1e-6)


def test_dense_neighbourhood_is_the_papers_gaussian():
    h = dense_neighbourhood(2, 3, sigma=2.0, phi=0.5)
    # node 0 at (0, 0), node 5 at (1, 2): squared grid distance 5.
    assert h[0, 5] == pytest.approx(np.exp(-5.0 / (0.5 * 4.0)))
    np.testing.assert_allclose(np.diag(h), 1.0)
    np.testing.assert_allclose(h, h.T)


# --------------------------------------------------------------------- train_many, seeds
def test_train_many_unvectorized_equals_train_exactly(data):
    cfg = small_config(epochs=20)
    seeds = [0, 3, 7]
    many = train_many(data, cfg, seeds=seeds, vectorize=False)
    for s, som in zip(seeds, many, strict=True):
        one = train(data, dataclasses.replace(cfg, seed=s))
        assert som.config.seed == s
        np.testing.assert_array_equal(som.weights, one.weights)
        np.testing.assert_array_equal(som.qe_history, one.qe_history)


@pytest.mark.parametrize("update", ["epoch", "minibatch"])
def test_train_many_vectorized_matches_train(data, update):
    cfg = small_config(update=update, epochs=20)
    seeds = [0, 1, 2]
    init = np.stack([spread_init(data, cfg.n_nodes, s) for s in seeds])
    many = train_many(data, cfg, seeds=seeds, init=init, vectorize=True)
    assert len(many) == len(seeds)
    for i, (s, som) in enumerate(zip(seeds, many, strict=True)):
        one = train(data, dataclasses.replace(cfg, seed=s), init=init[i])
        np.testing.assert_allclose(som.weights, one.weights, atol=1e-5, rtol=0)
        np.testing.assert_allclose(som.qe_history, one.qe_history, atol=1e-5, rtol=0)


def test_train_many_one_data_set_per_seed(data):
    cfg = small_config(epochs=10)
    sets = np.stack([data, data[::-1].copy()])
    many = train_many(sets, cfg, seeds=[0, 1], vectorize=False)
    np.testing.assert_array_equal(
        many[1].weights, train(sets[1], dataclasses.replace(cfg, seed=1)).weights
    )
    with pytest.raises(ValueError, match="2 sets but 3 seeds"):
        train_many(sets, cfg, seeds=[0, 1, 2])
    with pytest.raises(ValueError, match="seeds"):
        train_many(data, cfg, seeds=[])
    with pytest.raises(ValueError, match="init"):
        train_many(data, cfg, seeds=[0, 1], init=np.zeros((3, cfg.n_nodes, 4)))


def test_same_seed_same_weights_and_seed_matters(data):
    cfg = small_config(update="minibatch", epochs=10, seed=5)
    a, b = train(data, cfg), train(data, cfg)
    np.testing.assert_array_equal(a.weights, b.weights)
    np.testing.assert_array_equal(a.qe_history, b.qe_history)
    c = train(data, dataclasses.replace(cfg, seed=6))
    assert not np.array_equal(a.weights, c.weights)


def test_initial_weights_and_minibatch_order(data):
    cfg = small_config(init_scale=0.01, seed=4)
    w0 = initial_weights(cfg)
    assert w0.shape == (cfg.n_nodes, 4)
    assert np.all(np.abs(w0) <= 0.01)
    np.testing.assert_array_equal(w0, initial_weights(cfg, seed=4))
    # train() without init starts from exactly these weights.
    one = train(data, dataclasses.replace(cfg, epochs=1))
    ref_w, _ = reference_train(data, dataclasses.replace(cfg, epochs=1), w0)
    np.testing.assert_allclose(one.weights, ref_w, atol=1e-5)
    perm = minibatch_order(4, 3, 17)
    np.testing.assert_array_equal(np.sort(perm), np.arange(17))
    np.testing.assert_array_equal(perm, minibatch_order(4, 3, 17))
    assert not np.array_equal(perm, minibatch_order(4, 4, 17))


def test_progress_callback_same_result(data):
    cfg = small_config(epochs=40)
    calls = []
    with_bar = train(data, cfg, progress=lambda done, total: calls.append((done, total)))
    plain = train(data, cfg)
    assert calls[-1] == (40, 40)
    assert [d for d, _ in calls] == sorted(d for d, _ in calls)
    assert with_bar.qe_history.shape == (40,)
    np.testing.assert_allclose(with_bar.weights, plain.weights, atol=1e-6)


# ------------------------------------------------------------------------------ quality
@pytest.fixture(scope="module")
def trained(data) -> SOM:
    return train(data, SOMConfig(rows=8, cols=8, epochs=60, seed=0))


def test_quantization_error_falls(data, trained):
    qe = trained.qe_history
    assert qe.shape == (60,)
    assert np.all(np.isfinite(qe))
    assert qe[-1] < 0.5 * qe[0]
    w0 = initial_weights(trained.config)
    assert quantization_error(trained, data) < 0.5 * quantization_error(w0, data)
    assert quantization_error(trained, data) < 0.1
    # The last epoch's QE is measured before its update: close to the final map's.
    assert quantization_error(trained, data) <= qe[-1] + 1e-3


def test_quantization_error_matches_definition(data, trained):
    w = trained.weights
    d = np.min(np.linalg.norm(data[:, None, :] - w[None], axis=-1), axis=-1)
    assert quantization_error(trained, data) == pytest.approx(np.mean(d), rel=1e-9)
    # Signs are canonicalised: -q is the same pattern.
    assert quantization_error(trained, -data) == pytest.approx(np.mean(d), rel=1e-9)


def test_topographic_error(data, trained):
    te = topographic_error(trained, data)
    assert 0.0 <= te <= 1.0
    assert te < 0.2
    # A map with its nodes shuffled over the grid is topologically poor.
    perm = np.random.default_rng(0).permutation(trained.config.n_nodes)
    shuffled = trained.replace(weights=trained.weights[perm])
    assert topographic_error(shuffled, data) > te
    assert 0.0 <= topographic_error(shuffled, data) <= 1.0


def test_winners_sorted_nearest_first(trained, data):
    c = winners(trained.weights, data[:20], k=3)
    d = np.linalg.norm(data[:20, None, :] - trained.weights[c], axis=-1)
    assert np.all(np.diff(d, axis=-1) >= -1e-12)
    full = np.linalg.norm(data[:20, None, :] - trained.weights[None], axis=-1)
    np.testing.assert_allclose(d[:, 0], full.min(axis=-1), atol=1e-12)


def test_grid_positions():
    pos = grid_positions(2, 3)
    np.testing.assert_array_equal(pos, [[0, 0], [0, 1], [0, 2], [1, 0], [1, 1], [1, 2]])


# ---------------------------------------------------------------- config and validation
def test_config_defaults_are_table_one():
    c = SOMConfig()
    assert (c.rows, c.cols) == (25, 25)
    assert c.n_nodes == 625
    assert c.sigma_start == 12.5
    assert c.sigma_final == 1.0
    assert c.phi == 0.5
    assert c.epochs == 1000
    assert c.batch_size == 512
    assert c.update == "epoch"
    assert SOMConfig.from_dict(c.to_dict()) == c


def test_sigma_schedule_endpoints():
    c = SOMConfig(rows=10, cols=6, epochs=50)
    s = sigma_schedule(c)
    assert s.shape == (50,)
    assert s[0] == pytest.approx(5.0)  # half the larger side
    assert s[-1] == pytest.approx(1.0)
    assert np.all(np.diff(s) < 0)
    np.testing.assert_allclose(np.diff(s), np.diff(s)[0])
    np.testing.assert_allclose(s, reference_sigmas(5.0, 1.0, 50))
    s2 = sigma_schedule(SOMConfig(sigma0=3.0, sigma_final=0.5, epochs=11))
    assert (s2[0], s2[-1]) == pytest.approx((3.0, 0.5))
    np.testing.assert_allclose(sigma_schedule(SOMConfig(epochs=1)), [12.5])


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(rows=0), "rows"),
        (dict(cols=-2), "cols"),
        (dict(epochs=1.5), "epochs"),
        (dict(batch_size=True), "batch_size"),
        (dict(update="foo"), "update"),
        (dict(phi=0), "phi"),
        (dict(phi=float("nan")), "phi"),
        (dict(sigma_final=-1.0), "sigma_final"),
        (dict(sigma0=0.0), "sigma0"),
        (dict(init_scale=0.0), "init_scale"),
        # float32 training: the neighbourhood overflowed (a leaked RuntimeWarning), and
        # weights of 1e-320 were zero
        (dict(sigma0=1e300), "sigma0 must be from 1e-06 to 1e"),
        (dict(sigma_final=1e300), "sigma_final must be from"),
        (dict(phi=1e-308), "phi must be from"),
        (dict(init_scale=1e-320), "init_scale must be from 1e-30"),
        (dict(sigma_final=True), "sigma_final"),
        (dict(seed=True), "seed"),
    ],
)
def test_config_errors_name_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        SOMConfig(**kwargs)


def test_config_from_dict_rejects_unknown_keys():
    with pytest.raises(ValueError, match="unknown"):
        SOMConfig.from_dict({"rows": 3, "bogus": 1})


def test_train_rejects_bad_data(data):
    cfg = small_config(epochs=2)
    bad = data.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        train(bad, cfg)
    with pytest.raises(ValueError, match="unit"):
        train(2.0 * data, cfg)
    with pytest.raises(ValueError, match="shape"):
        train(data[:, :3], cfg)
    with pytest.raises(ValueError, match="shape"):
        train(data[0], cfg)
    with pytest.raises(ValueError, match="init"):
        train(data, cfg, init=np.zeros((3, 4)))
    with pytest.raises(TypeError):
        train(data, {"rows": 3})


def test_som_rejects_bad_weights():
    cfg = SOMConfig(rows=2, cols=2)
    with pytest.raises(ValueError, match="shape"):
        SOM(weights=np.zeros((3, 4)), config=cfg)
    with pytest.raises(ValueError, match="finite"):
        SOM(weights=np.full((4, 4), np.nan), config=cfg)
    with pytest.raises(ValueError, match="threshold"):
        SOM(weights=np.zeros((4, 4)), config=cfg, threshold=-1.0)


def test_config_refuses_grids_too_large_to_train():
    """A grid beyond MAX_NODES is one clear ValueError, not a NumPy MemoryError mid-training."""
    from jointlimit.som.network import MAX_NODES

    with pytest.raises(ValueError, match="grid has more than"):
        SOMConfig(rows=65536, cols=65536)
    assert SOMConfig(rows=2048, cols=MAX_NODES // 2048).rows == 2048
