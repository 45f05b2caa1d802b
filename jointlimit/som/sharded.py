"""Map training with the patterns split across devices: million-frame recordings.

The epoch update (``SOMConfig(update="epoch")``, the default) is a sum over patterns:
each pattern adds itself and a count of one to its winner's two sums, and the new
weights are the neighbourhood-weighted quotient of those sums
(:func:`jointlimit.som.network._from_sums`). A sum splits over any partition of the
patterns, so :func:`train_sharded` places ``N / D`` patterns on each of ``D`` devices
(a 1-D :class:`jax.sharding.Mesh`, ``jax.shard_map``); every epoch each device finds the
winners of its own patterns against the (replicated) weights, with the same winner
search as :func:`jointlimit.som.network.train`, adds up its share of the sums, one
``psum`` adds the shares, and every device computes the same new weights.

The result equals :func:`~jointlimit.som.network.train` up to the order of the float32
additions (the sums are added per device, then across devices): the tests hold the two
to 1e-5. Memory per device falls with the device count (the patterns, the winner
search's per-pattern state); the weights (``K x 4``) are on every device.

On one machine's CPU, ``XLA_FLAGS=--xla_force_host_platform_device_count=D`` (set before
JAX is imported) gives ``D`` host devices to try it; they share the machine's cores.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from ..errors import Error
from . import network

__all__ = ["ShardingError", "train_sharded", "shard_devices"]

_AXIS = "patterns"


class ShardingError(Error, ValueError):
    """Settings that sharded training cannot run, or devices that do not exist."""


def shard_devices(devices=None) -> list:
    """The devices to shard over: ``None`` for every device of JAX's default backend,
    an integer ``D`` for its first ``D``, or a sequence of ``jax.Device``.

    Raises:
        ShardingError: a count below 1 or above the number of devices, or an empty or
            mixed sequence.
    """
    avail = jax.devices()
    if devices is None:
        return list(avail)
    if isinstance(devices, (int, np.integer)) and not isinstance(devices, bool):
        if not 1 <= devices <= len(avail):
            raise ShardingError(
                f"devices={devices} but JAX sees {len(avail)} device(s) ({avail[0].platform}); "
                "on a CPU, XLA_FLAGS=--xla_force_host_platform_device_count=N set before "
                "importing JAX gives N host devices"
            )
        return list(avail[: int(devices)])
    if isinstance(devices, (str, bytes)) or not isinstance(devices, Sequence):
        raise ShardingError(
            f"devices must be None, a count or a sequence of jax devices; got {devices!r}"
        )
    devs = list(devices)
    if not devs or not all(isinstance(d, jax.Device) for d in devs):
        raise ShardingError(f"devices must be a non-empty sequence of jax devices; got {devs!r}")
    if len(set(devs)) != len(devs):
        raise ShardingError("devices must not repeat a device")
    return devs


@functools.lru_cache(maxsize=8)
def _trainer(devices: tuple, rows: int, cols: int, n_local: int, search: str):
    """The jitted epochs ``(x, m, w0, sigmas, phi) -> (w, qe)`` over a mesh of
    ``devices``: ``x (D * n_local, 4)`` and the pattern mask ``m`` split along the mesh,
    the weights replicated."""
    mesh = Mesh(np.asarray(devices, dtype=object), (_AXIS,))
    k = rows * cols
    local = search == "local"
    if local:
        find = network._local_search(
            rows, cols, network._LOCAL_RADIUS, network._local_capacity(n_local)
        )

    def run(x, m, w0, sigmas, phi, n):
        def epoch(carry, sigma):
            w, c, lb = carry
            if local:
                c, d2, lb = find(x, w, c, lb)
            else:
                c, d2 = network._bmu(x, w)
            sums = jax.ops.segment_sum(x * m[:, None], c, num_segments=k)
            counts = jax.ops.segment_sum(m, c, num_segments=k)
            qe = jnp.sum(jnp.sqrt(d2) * m)
            sums, counts, qe = jax.lax.psum((sums, counts, qe), _AXIS)
            w_new = network._from_sums(sums, counts, w, sigma, phi, rows, cols)
            if local:
                lb = network._lower(lb, w, w_new)
            return (w_new, c, lb), qe / n

        state = (jnp.zeros(x.shape[0], jnp.int32), jnp.full(x.shape[0], -1.0, jnp.float32))
        state = jax.lax.pcast(state, (_AXIS,), to="varying")  # per-pattern: per device
        (w, _, _), qe = jax.lax.scan(epoch, (w0, *state), sigmas)
        return w, qe

    sharded = jax.shard_map(
        run,
        mesh=mesh,
        in_specs=(P(_AXIS), P(_AXIS), P(), P(), P(), P()),
        out_specs=(P(), P()),
    )
    return mesh, jax.jit(sharded)


def train_sharded(
    data,
    config: network.SOMConfig | None = None,
    *,
    devices=None,
    init=None,
) -> network.SOM:
    """Train a map as :func:`jointlimit.som.network.train` does, the patterns split
    across ``devices`` (module docstring).

    Args:
        data: ``(N, 4)`` unit quaternions (signs canonicalised to ``w >= 0``).
        config: training settings (Table I defaults if omitted); ``update`` must be
            ``"epoch"``: the mini-batch update applies its batches one after another.
        devices: ``None`` (every device of the default backend), a count, or a sequence
            of ``jax.Device`` (:func:`shard_devices`).
        init: optional ``(rows * cols, 4)`` initial weights (default: drawn from the
            seed, as :func:`~jointlimit.som.network.train` draws them).

    Returns:
        The trained :class:`~jointlimit.som.network.SOM` with its per-epoch quantization
        error; equal to the single-device training up to float32 rounding of the sums.

    Raises:
        ShardingError: ``update="minibatch"``, or bad ``devices``.
        ValueError: bad data or ``init`` (as :func:`~jointlimit.som.network.train`).
    """
    config = network.SOMConfig() if config is None else config
    if not isinstance(config, network.SOMConfig):
        raise ShardingError(f"config must be a SOMConfig; got {type(config).__name__}")
    if config.update != "epoch":
        raise ShardingError(
            'sharded training runs update="epoch" (a sum over patterns); the "minibatch" '
            "update applies its batches one after another: train it with network.train"
        )
    devs = shard_devices(devices)
    x = network.check_patterns(data).astype(np.float32)
    n = len(x)
    d = len(devs)
    n_local = -(-n // d)
    pad = n_local * d - n
    # padding patterns (copies of the first) carry zero mass: they change no sum
    xp = np.concatenate([x, np.broadcast_to(x[:1], (pad, 4))]) if pad else x
    mask = np.concatenate([np.ones(n, np.float32), np.zeros(pad, np.float32)])
    k_init, _ = network._keys(config.seed)
    w0 = (
        network._init(k_init, config.n_nodes, config.init_scale)
        if init is None
        else network._check_init(init, config)
    )
    search = network._search_mode(config, batched=False)
    mesh, fn = _trainer(tuple(devs), config.rows, config.cols, n_local, search)
    spread = NamedSharding(mesh, P(_AXIS))
    whole = NamedSharding(mesh, P())
    sig = network.sigma_schedule(config).astype(np.float32)
    w, qe = fn(
        jax.device_put(xp, spread),
        jax.device_put(mask, spread),
        jax.device_put(w0, whole),
        jax.device_put(sig, whole),
        jax.device_put(np.float32(config.phi), whole),
        jax.device_put(np.float32(n), whole),
    )
    return network.SOM(weights=np.asarray(w), config=config, qe_history=np.asarray(qe))
