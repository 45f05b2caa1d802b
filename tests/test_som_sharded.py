"""Sharded map training (jointlimit.som.sharded) against the single-device trainer.

Two host devices need ``XLA_FLAGS=--xla_force_host_platform_device_count=2`` before JAX
is imported, so those checks run in a child process; the checks on one device (the
test process's JAX) run here.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from jointlimit import Error
from jointlimit.geometry.cone import SwingCone
from jointlimit.som import network
from jointlimit.som.datasets import training_swings
from jointlimit.som.sharded import ShardingError, shard_devices, train_sharded

CHILD = textwrap.dedent(
    """
    import json, os, sys
    import numpy as np
    import jax
    from jointlimit.geometry.cone import SwingCone
    from jointlimit.som import network
    from jointlimit.som.datasets import training_swings
    from jointlimit.som.sharded import ShardingError, train_sharded

    out = {"devices": jax.device_count()}
    x = training_swings(SwingCone(50.0), 3001, seed=2)  # odd: the last shard is padded
    # (the local search's case runs 4 epochs: over 12, sums taken in another order (per
    # shard, then across) flip a near-tie of two winners on some CPUs, and the maps then
    # part by ~1e-2 at an equal quantization error; measured 3e-7 apart after 4 epochs)
    for name, rows, cols, epochs in (("small", 8, 9, 40), ("local", 20, 20, 4)):
        cfg = network.SOMConfig(rows=rows, cols=cols, epochs=epochs, seed=3)
        assert network._search_mode(cfg, False) == ("local" if name == "local" else "full")
        a = network.train(x, cfg)
        b = train_sharded(x, cfg, devices=2)
        out[name] = {
            "w": float(np.abs(a.weights - b.weights).max()),
            "qe": float(np.abs(b.qe_history - a.qe_history).max()),
            "moved": float(np.abs(a.weights - network.initial_weights(cfg)).max()),
        }
    try:
        train_sharded(x, network.SOMConfig(rows=4, cols=4, epochs=1), devices=3)
    except ShardingError as exc:
        out["too_many"] = str(exc)
    print(json.dumps(out))
    """
)


def test_two_host_devices_equal_the_single_device_training():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    env["JAX_PLATFORMS"] = "cpu"
    res = subprocess.run(
        [sys.executable, "-c", CHILD], env=env, capture_output=True, text=True, timeout=300
    )
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["devices"] == 2
    for name in ("small", "local"):  # the full and the local winner search
        assert out[name]["moved"] > 0.1  # training did something
        assert out[name]["w"] < 1e-5, out
        # mid-training weights differ more (1e-5 in a QE of ~0.1) than the final ones,
        # which the shrinking neighbourhood draws together again
        assert out[name]["qe"] < 1e-4, out
    assert "devices=3" in out["too_many"] and "device_count" in out["too_many"]


def test_one_device_is_the_single_device_training_bit_for_bit():
    x = training_swings(SwingCone(40.0), 1501, seed=1)
    cfg = network.SOMConfig(rows=6, cols=7, epochs=25, seed=5)
    a = network.train(x, cfg)
    b = train_sharded(x, cfg, devices=1)
    np.testing.assert_array_equal(a.weights, b.weights)
    # the QE: a masked sum over n (padding) against a mean, one rounding apart
    np.testing.assert_allclose(a.qe_history, b.qe_history, rtol=1e-6)
    assert b.config == cfg
    init = network.initial_weights(cfg, seed=9)
    c = train_sharded(x, cfg, init=init)
    np.testing.assert_array_equal(c.weights, network.train(x, cfg, init=init).weights)


def test_one_epoch_is_the_neighbourhood_quotient():
    """An independent reference: one epoch's weights from a dense NumPy neighbourhood
    sum over every pattern."""
    x = training_swings(SwingCone(60.0), 500, seed=4)
    cfg = network.SOMConfig(rows=5, cols=4, epochs=1, sigma0=2.0, seed=1)
    w0 = network.initial_weights(cfg) + np.array([1.0, 0.0, 0.0, 0.0])
    got = train_sharded(x, cfg, init=w0).weights
    xc = np.where(x[:, :1] < 0, -x, x)
    c = np.argmin(((xc[:, None, :] - w0[None]) ** 2).sum(-1), axis=1)
    pos = network.grid_positions(cfg.rows, cfg.cols)
    d2 = ((pos[:, None, :] - pos[None, :, :]) ** 2).sum(-1)
    h = np.exp(-d2 / (cfg.phi * cfg.sigma_start**2))[:, c]  # (K, N)
    ref = (h @ xc) / h.sum(axis=1, keepdims=True)
    np.testing.assert_allclose(got, ref, atol=2e-6)


def test_input_errors():
    x = training_swings(SwingCone(40.0), 50, seed=1)
    with pytest.raises(ShardingError, match="minibatch"):
        train_sharded(x, network.SOMConfig(rows=3, cols=3, epochs=1, update="minibatch"))
    with pytest.raises(ShardingError, match="SOMConfig"):
        train_sharded(x, {"rows": 3})
    for bad in (0, -1, "cpu", [], [0, 1], True):
        with pytest.raises(ShardingError):
            shard_devices(bad)
    import jax

    with pytest.raises(ShardingError, match="repeat"):
        shard_devices([jax.devices()[0]] * 2)
    assert shard_devices() == jax.devices()
    with pytest.raises(ValueError, match="data"):
        train_sharded(np.zeros((3, 3)), network.SOMConfig(rows=2, cols=2, epochs=1))
    assert issubclass(ShardingError, Error)
