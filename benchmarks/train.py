"""Training time of the Table I workload against peer SOM libraries, at equal quality.

Workload: 1000 swing quaternions of a 45 degree cone, 25x25 grid, sigma 12.5 -> 1
linearly, phi = 0.5 (``h = exp(-d^2 / (0.5 sigma^2))``), 1000 epochs, true batch update
once per epoch, and one initial codebook (``initial_weights(SOMConfig())``) for every
library. jointlimit's first call includes XLA compilation and is the warm-up; each peer
is warmed up with a short run of the same setup. Reported: the median of ``--repeats``
runs after the warm-up, and the quantization error of each library's codebook computed by
the same function (``jointlimit.som.network.quantization_error``). A peer whose QE differs from
jointlimit's by more than 1% is flagged: its run is not the same computation.

    python benchmarks/train.py [--repeats 3] [--quick] [--peers xpysom,somoclu,minisom]
                               [--update epoch|minibatch] [--json]

Peers (``pip install xpysom minisom`` and ``pip install --no-build-isolation somoclu``)
that are missing are reported as such. ``--quick`` runs 100 epochs (sigma still 12.5 ->
1) for a fast check. ``--update minibatch`` times jointlimit's mini-batch reading of the
paper alone: no peer implements it.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import time

import numpy as np
from _common import emit, machine, median_time

from jointlimit.geometry import quaternion as quat
from jointlimit.geometry.cone import SwingCone
from jointlimit.som.datasets import training_swings
from jointlimit.som.network import (
    SOMConfig,
    initial_weights,
    quantization_error,
    sigma_schedule,
    topographic_error,
    train,
)

PEERS = ("xpysom", "somoclu", "minisom")
INSTALL = {
    "xpysom": "pip install xpysom",
    "minisom": "pip install minisom",
    "somoclu": "pip install --no-build-isolation somoclu",
}
QE_TOLERANCE = 0.01  # relative: peers within 1% of jointlimit's QE ran the same algorithm
PEER_WARMUP_EPOCHS = 10


def _quiet_import(name: str):
    """Import a peer with its import-time chatter (CuPy, binary warnings) captured."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        module = __import__(name)
    return module, out.getvalue().strip()


def load_peer(name: str):
    """``(train_fn, version, None)`` for an importable peer, else ``(None, None, why)``."""
    try:
        module, chatter = _quiet_import(name)
    except Exception as exc:  # ImportError, or a broken install failing otherwise
        return None, None, f"not installed ({type(exc).__name__}: {exc}); try `{INSTALL[name]}`"
    from importlib.metadata import PackageNotFoundError, version

    try:
        ver = version(name)
    except PackageNotFoundError:
        ver = getattr(module, "__version__", "?")
    if name == "somoclu":
        import somoclu.train

        if not hasattr(somoclu.train, "wrap_train"):
            why = "installed without its compiled library (cannot train)"
            return None, ver, f"{why}: {chatter[:200]}" if chatter else why
    return {"xpysom": _xpysom, "somoclu": _somoclu, "minisom": _minisom}[name], ver, None


# Each peer trains from ``w0`` on ``x`` (float32, w >= 0) with the Table I schedule of
# ``config``, and returns its codebook as (rows * cols, 4). The grid node (i, j) is row i,
# column j, node i * cols + j in every library, as in jointlimit.
#
# The parameter mapping, read from each library's source:
# * Gaussian width: jointlimit's exp(-d^2 / (phi sigma^2)). XPySom and somoclu use
#   exp(-d^2 / (2 (c sigma)^2)) with c = std_coeff, so c = sqrt(phi / 2) (0.5 for
#   phi = 0.5); MiniSom uses exp(-d^2 / (2 s^2)), so s = sigma * sqrt(phi / 2) = sigma / 2.
# * Schedule: sigma_t = sigma0 - t (sigma0 - sigma_final) / (epochs - 1), t = 0..epochs-1.
#   XPySom's decay_function="linear" and somoclu's radiuscooling="linear" are exactly
#   this. MiniSom has no such option (its linear_decay_to_one divides by epochs and ends
#   near 1 in its own units, i.e. at sigma 2 here), so its sigma function is replaced by
#   the schedule itself (the private attribute that train_batch_offline calls).
# * Learning rate / scale: a true batch update divides the neighbourhood-weighted sum by
#   the neighbourhood mass; a factor on both cancels. XPySom's learning rate and somoclu's
#   scale are held at 1 (linear from 1 to 1). MiniSom's train_batch_offline mixes
#   w <- (1 - lr) w + lr * batch_mean, so its lr is held at exactly 1.
# * somoclu: compactsupport=False, else the Gaussian is cut to 0 beyond the radius, which
#   Table I does not do. kerneltype=0 (dense CPU, OpenMP), planar rectangular map.
# * MiniSom: train_batch_offline is its true batch mode (train_batch is online training
#   in data order despite its name).
def _xpysom(x, w0, config: SOMConfig) -> np.ndarray:
    (xpysom_module, _) = _quiet_import("xpysom")
    som = xpysom_module.XPySom(
        config.rows,
        config.cols,
        4,
        sigma=config.sigma_start,
        sigmaN=config.sigma_final,
        learning_rate=1.0,
        learning_rateN=1.0,
        decay_function="linear",
        neighborhood_function="gaussian",
        std_coeff=float(np.sqrt(config.phi / 2.0)),
        topology="rectangular",
        activation_distance="euclidean",
        xp=np,
    )
    som._weights = np.array(w0, dtype=np.float32).reshape(config.rows, config.cols, 4)
    som.train(x, config.epochs)
    return np.asarray(som.get_weights(), dtype=np.float64).reshape(-1, 4)


def _somoclu(x, w0, config: SOMConfig) -> np.ndarray:
    import somoclu

    som = somoclu.Somoclu(
        config.cols,
        config.rows,
        initialcodebook=np.array(w0, dtype=np.float32).reshape(-1, 4).copy(),
        kerneltype=0,
        maptype="planar",
        gridtype="rectangular",
        compactsupport=False,
        neighborhood="gaussian",
        std_coeff=float(np.sqrt(config.phi / 2.0)),
        verbose=0,
    )
    som.train(
        x,
        epochs=config.epochs,
        radius0=config.sigma_start,
        radiusN=config.sigma_final,
        radiuscooling="linear",
        scale0=1.0,
        scaleN=1.0,
        scalecooling="linear",
    )
    return np.asarray(som.codebook, dtype=np.float64).reshape(-1, 4)


def _minisom(x, w0, config: SOMConfig) -> np.ndarray:
    import minisom

    width = float(np.sqrt(config.phi / 2.0))
    sigmas = sigma_schedule(config) * width
    som = minisom.MiniSom(
        config.rows,
        config.cols,
        4,
        sigma=float(sigmas[0]),
        learning_rate=1.0,
        decay_function=lambda lr, t, n: 1.0,
        neighborhood_function="gaussian",
        topology="rectangular",
        activation_distance="euclidean",
    )
    som._sigma_decay_function = lambda sigma, t, n: float(sigmas[t])
    som._weights = np.array(w0, dtype=np.float64).reshape(config.rows, config.cols, 4)
    som.train_batch_offline(np.asarray(x, dtype=np.float64), config.epochs)
    return np.asarray(som.get_weights(), dtype=np.float64).reshape(-1, 4)


def time_jointlimit(data, config: SOMConfig, w0, repeats: int) -> dict:
    """Seconds (median after the compiling first call), compile seconds, QE, TE."""
    t0 = time.perf_counter()
    som = train(data, config, init=w0)
    first = time.perf_counter() - t0
    seconds, runs = median_time(lambda: train(data, config, init=w0), repeats, warmup=0)
    return {
        "seconds": seconds,
        "runs": runs,
        "compile_seconds": max(first - seconds, 0.0),
        "first_call_seconds": first,
        "qe": quantization_error(som, data),
        "te": topographic_error(som, data),
    }


def time_peer(name: str, data, config: SOMConfig, w0, repeats: int) -> dict:
    """Seconds (median after a short warm-up) and QE of one peer, or why it did not run."""
    fn, ver, why = load_peer(name)
    if fn is None:
        return {"error": why, "version": ver}
    x = np.ascontiguousarray(quat.canonical(quat.as_unit(data)), dtype=np.float32)
    warm = SOMConfig(**{**config.to_dict(), "epochs": min(PEER_WARMUP_EPOCHS, config.epochs)})
    quiet = io.StringIO()
    try:
        with contextlib.redirect_stdout(quiet):
            fn(x, w0, warm)
            out = {}

            def run():
                out["w"] = fn(x, w0, config)

            seconds, runs = median_time(run, repeats, warmup=0)
    except Exception as exc:
        return {"error": f"failed: {type(exc).__name__}: {exc}", "version": ver}
    return {
        "seconds": seconds,
        "runs": runs,
        "qe": quantization_error(out["w"], data),
        "version": ver,
    }


def compare(results: dict) -> dict:
    """Flag peers whose QE is off jointlimit's by > 1%; the speedup over the fastest peer."""
    jl = results["jointlimit"]
    best = None
    for name, r in results.items():
        if name == "jointlimit" or "seconds" not in r:
            continue
        r["qe_rel_diff"] = (r["qe"] - jl["qe"]) / jl["qe"]
        r["qe_matches"] = abs(r["qe_rel_diff"]) <= QE_TOLERANCE
        r["speedup"] = r["seconds"] / jl["seconds"]
        if best is None or r["seconds"] < results[best]["seconds"]:
            best = name
    return {
        "best_peer": best,
        "speedup_vs_best_peer": None if best is None else results[best]["speedup"],
        "best_peer_qe_matches": None if best is None else results[best]["qe_matches"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="timed runs after the warm-up")
    ap.add_argument("--update", choices=("epoch", "minibatch"), default="epoch")
    ap.add_argument("--quick", action="store_true", help="100 epochs instead of 1000")
    ap.add_argument(
        "--peers",
        default=",".join(PEERS),
        help=f"comma-separated subset of {','.join(PEERS)}, or 'none'",
    )
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.repeats < 3:
        ap.error("--repeats must be at least 3 (a median of 3 or more runs)")
    peers = [] if args.peers == "none" else [p for p in args.peers.split(",") if p]
    unknown = set(peers) - set(PEERS)
    if unknown:
        ap.error(f"unknown peers {sorted(unknown)}; choose from {PEERS}")

    data = training_swings(SwingCone(45.0), 1000, seed=0)
    config = SOMConfig(update=args.update, epochs=100 if args.quick else 1000)
    w0 = initial_weights(config)
    libs = {"jointlimit": time_jointlimit(data, config, w0, args.repeats)}
    skipped = None
    if args.update == "epoch":
        for name in peers:
            libs[name] = time_peer(name, data, config, w0, args.repeats)
    elif peers:
        skipped = "peers implement the epoch batch update only"
    summary = compare(libs)
    result = {
        "workload": (
            f"Table I: 1000 patterns, 25x25, {config.epochs} epochs, sigma 12.5->1, "
            "phi 0.5, same initial codebook"
        ),
        "update": args.update,
        "epochs": config.epochs,
        "repeats": args.repeats,
        "peer_warmup_epochs": PEER_WARMUP_EPOCHS,
        "libraries": libs,
        **summary,
        "machine": machine(),
    }
    if skipped:
        result["peers_skipped"] = skipped

    jl = libs["jointlimit"]
    lines = [
        f"Table I training ({args.update} update, {config.epochs} epochs), "
        f"median of {args.repeats} runs after a warm-up:",
        f"  {'library':<11} {'seconds':>8} {'QE':>9} {'vs jointlimit':>14}",
        f"  {'jointlimit':<11} {jl['seconds']:8.3f} {jl['qe']:9.5f} {'':>14}"
        f"   (first call {jl['first_call_seconds']:.2f} s, compile ~"
        f"{jl['compile_seconds']:.2f} s; TE {jl['te']:.3f})",
    ]
    for name in peers if args.update == "epoch" else []:
        r = libs[name]
        if "seconds" not in r:
            lines.append(f"  {name:<11} {r['error']}")
            continue
        flag = "" if r["qe_matches"] else f"   QE OFF BY {100 * r['qe_rel_diff']:+.1f}%"
        lines.append(
            f"  {name:<11} {r['seconds']:8.3f} {r['qe']:9.5f} {r['speedup']:13.1f}x"
            f"   ({name} {r['version']}){flag}"
        )
    if summary["best_peer"]:
        lines.append(
            f"  jointlimit is {summary['speedup_vs_best_peer']:.1f}x faster than the fastest "
            f"peer ({summary['best_peer']})"
            + ("" if summary["best_peer_qe_matches"] else " -- whose QE does not match")
        )
    if skipped:
        lines.append(f"  ({skipped})")
    emit(result, args.json, lines)


if __name__ == "__main__":
    main()
