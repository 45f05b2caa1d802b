"""A slow, obvious NumPy reference for the batch SOM (float64, loops, dense neighbourhood).

It follows ``docs/method.md`` and the paper's eq 1-4 literally, with none of the tricks of
:mod:`jointlimit.som.network` (no separable Gaussian, no segment sums, no matmul winner search):

* winner ``c(p) = argmin_k |x_p - w_k|^2`` (first index on ties);
* neighbourhood ``h_kc = exp(-|r_k - r_c|^2 / (phi sigma^2))`` as a dense ``K x K`` matrix;
* batch update ``w_k = sum_p h_{k c(p)} x_p / sum_p h_{k c(p)}``; a node whose denominator
  is (nearly) zero keeps its weight;
* ``sigma_t = sigma0 - t (sigma0 - sigma_final) / (epochs - 1)``;
* ``update="epoch"``: winners of every pattern from the start-of-epoch weights, sums over
  all patterns, applied once per epoch;
* ``update="minibatch"``: the patterns of epoch ``t`` are taken in the order
  ``jointlimit.som.network.minibatch_order(seed, t, n)``, cut into ``n // b`` batches of
  ``b = min(batch_size, n)`` (the remainder is dropped), and each batch replaces the
  weights with its own neighbourhood-weighted mean.

Not a test module (pytest only collects ``test_*.py``); the tests import it.
"""

from __future__ import annotations

import numpy as np

from jointlimit.som.network import SOMConfig, minibatch_order

DEN_EPS = 1e-30


def reference_positions(rows: int, cols: int) -> np.ndarray:
    """``(rows * cols, 2)`` float grid coordinates ``(row, col)``, node ``k`` row-major."""
    pos = np.zeros((rows * cols, 2))
    for k in range(rows * cols):
        pos[k] = (k // cols, k % cols)
    return pos


def reference_sigmas(sigma0: float, sigma_final: float, epochs: int) -> np.ndarray:
    """Radius of each epoch, linear from ``sigma0`` (first) to ``sigma_final`` (last)."""
    if epochs == 1:
        return np.array([float(sigma0)])
    return np.array([sigma0 - t * (sigma0 - sigma_final) / (epochs - 1) for t in range(epochs)])


def dense_neighbourhood(rows: int, cols: int, sigma: float, phi: float) -> np.ndarray:
    """``(K, K)`` matrix ``h[k, c] = exp(-|r_k - r_c|^2 / (phi sigma^2))``."""
    pos = reference_positions(rows, cols)
    k = rows * cols
    h = np.zeros((k, k))
    for a in range(k):
        for c in range(k):
            d2 = np.sum((pos[a] - pos[c]) ** 2)
            h[a, c] = np.exp(-d2 / (phi * sigma**2))
    return h


def reference_winners(x: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Winner index and Euclidean distance of each pattern, one pattern at a time."""
    c = np.zeros(len(x), dtype=np.int64)
    d = np.zeros(len(x))
    for p in range(len(x)):
        d2 = np.sum((w - x[p]) ** 2, axis=-1)
        c[p] = int(np.argmin(d2))
        d[p] = np.sqrt(d2[c[p]])
    return c, d


def reference_batch_update(
    x: np.ndarray,
    w: np.ndarray,
    sigma: float,
    phi: float,
    rows: int,
    cols: int,
    h: np.ndarray | None = None,
) -> tuple[np.ndarray, float]:
    """One dense batch update of ``w`` from the patterns ``x``; returns new weights and QE.

    ``h`` may pass the precomputed :func:`dense_neighbourhood` of ``sigma`` (for speed).
    """
    x = np.asarray(x, dtype=np.float64)
    w = np.asarray(w, dtype=np.float64)
    if h is None:
        h = dense_neighbourhood(rows, cols, sigma, phi)
    c, d = reference_winners(x, w)
    num = np.zeros_like(w)
    den = np.zeros(len(w))
    for p in range(len(x)):
        num += h[:, c[p], None] * x[p][None, :]
        den += h[:, c[p]]
    new = w.copy()
    for k in range(len(w)):
        if den[k] > DEN_EPS:
            new[k] = num[k] / den[k]
    return new, float(np.mean(d))


def reference_train(data, config: SOMConfig, init) -> tuple[np.ndarray, np.ndarray]:
    """Train from ``init`` with ``config``'s settings; returns weights and per-epoch QE.

    ``data`` must already be unit quaternions with ``w >= 0`` (as :func:`jointlimit.train`
    makes them). The QE of an epoch is the mean winner distance seen by its update(s), the
    mean over batches for ``"minibatch"``.
    """
    x = np.asarray(data, dtype=np.float64)
    w = np.array(init, dtype=np.float64)
    n = len(x)
    sigmas = reference_sigmas(config.sigma_start, config.sigma_final, config.epochs)
    qe = np.zeros(config.epochs)
    for t in range(config.epochs):
        h = dense_neighbourhood(config.rows, config.cols, sigmas[t], config.phi)
        if config.update == "epoch":
            w, qe[t] = reference_batch_update(
                x, w, sigmas[t], config.phi, config.rows, config.cols, h
            )
        elif config.update == "minibatch":
            order = minibatch_order(config.seed, t, n)
            b = min(config.batch_size, n)
            errs = []
            for i in range(n // b):
                batch = x[order[i * b : (i + 1) * b]]
                w, e = reference_batch_update(
                    batch, w, sigmas[t], config.phi, config.rows, config.cols, h
                )
                errs.append(e)
            qe[t] = np.mean(errs)
        else:
            raise ValueError(f"unknown update {config.update!r}")
    return w, qe
