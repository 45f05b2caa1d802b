"""How training time grows with the grid and with the number of patterns.

Two series on the Table I setup (45 degree cone, sigma from half the larger grid side
down to 1 linearly, phi = 0.5, epoch batch update, the same initial codebook for both
libraries), each at ``--epochs`` epochs (default 100, not Table I's 1000, to keep the
100k-pattern point affordable; per-epoch cost is what grows):

* grid: 5x5, 10x10, 25x25, 50x50 nodes with 1000 patterns;
* patterns: 1k, 10k, 100k with the 25x25 grid.

jointlimit runs against one peer (``--peer``, default XPySom, the fastest in
benchmarks/train.py), both timed as there: the median of ``--repeats`` runs after a
warm-up (jointlimit's compiling first call; a 10-epoch run for the peer). The growth is
the least-squares slope of log(seconds) against log(nodes) or log(patterns): 1 means
linear.

    python benchmarks/scaling.py [--epochs 100] [--repeats 3] [--peer xpysom] [--quick]
                                 [--json]
"""

from __future__ import annotations

import argparse

import numpy as np
from _common import at_least_one, emit, machine
from train import PEERS, QE_TOLERANCE, time_jointlimit, time_peer

from jointlimit.geometry.cone import SwingCone
from jointlimit.som.datasets import training_swings
from jointlimit.som.network import SOMConfig, initial_weights

GRIDS = (5, 10, 25, 50)
PATTERNS = (1_000, 10_000, 100_000)


def slope(xs, ys) -> float | None:
    """Least-squares slope of log(ys) on log(xs), over the points that ran."""
    pts = [(x, y) for x, y in zip(xs, ys, strict=True) if y is not None and y > 0]
    if len(pts) < 2:
        return None
    lx, ly = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    return float(np.polyfit(lx, ly, 1)[0])


def point(n_patterns: int, side: int, epochs: int, peer: str | None, repeats: int) -> dict:
    data = training_swings(SwingCone(45.0), n_patterns, seed=0)
    config = SOMConfig(rows=side, cols=side, epochs=epochs)
    w0 = initial_weights(config)
    out = {
        "patterns": n_patterns,
        "grid": f"{side}x{side}",
        "nodes": config.n_nodes,
        "jointlimit": time_jointlimit(data, config, w0, repeats),
    }
    if peer:
        r = time_peer(peer, data, config, w0, repeats)
        if "seconds" in r:
            jl = out["jointlimit"]
            r["qe_matches"] = abs(r["qe"] - jl["qe"]) <= QE_TOLERANCE * jl["qe"]
            r["speedup"] = r["seconds"] / jl["seconds"]
        out[peer] = r
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--epochs", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--peer", default="xpysom", help=f"one of {PEERS}, or 'none'")
    ap.add_argument(
        "--quick", action="store_true", help="10 epochs, patterns up to 10k, one repeat"
    )
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    at_least_one(ap, args, "epochs", "repeats")
    peer = None if args.peer == "none" else args.peer
    if peer is not None and peer not in PEERS:
        ap.error(f"unknown peer {peer!r}; choose from {PEERS}")
    epochs, repeats, patterns = args.epochs, args.repeats, PATTERNS
    if args.quick:
        epochs, repeats, patterns = 10, 1, PATTERNS[:2]

    grid = [point(1000, side, epochs, peer, repeats) for side in GRIDS]
    pats = [point(n, 25, epochs, peer, repeats) for n in patterns]
    libs = ["jointlimit"] + ([peer] if peer else [])

    def secs(rows, lib):
        return [r[lib].get("seconds") for r in rows]

    growth = {
        lib: {
            "vs_nodes": slope([r["nodes"] for r in grid], secs(grid, lib)),
            "vs_patterns": slope([r["patterns"] for r in pats], secs(pats, lib)),
        }
        for lib in libs
    }
    result = {
        "epochs": epochs,
        "repeats": repeats,
        "grid_series": grid,
        "pattern_series": pats,
        "loglog_slope": growth,
        "machine": machine(),
    }

    def row(r):
        jl = r["jointlimit"]
        s = f"  {r['grid']:>6} {r['patterns']:>7}  jointlimit {jl['seconds']:8.3f} s"
        if peer:
            p = r[peer]
            if "seconds" not in p:
                return s + f"   {peer}: {p['error']}"
            flag = "" if p["qe_matches"] else "  QE differs >1%"
            s += f"   {peer} {p['seconds']:8.3f} s   ({p['speedup']:.1f}x){flag}"
        return s

    def fmt(v):
        return "n/a" if v is None else f"{v:.2f}"

    lines = [f"Training time, {epochs} epochs, median of {repeats} runs:", "  grid:"]
    lines += [row(r) for r in grid]
    lines += ["  patterns:"] + [row(r) for r in pats]
    lines.append("  log-log slope (1 = linear):")
    for lib in libs:
        g = growth[lib]
        lines.append(
            f"    {lib:<11} vs nodes {fmt(g['vs_nodes'])}   vs patterns {fmt(g['vs_patterns'])}"
        )
    emit(result, args.json, lines)


if __name__ == "__main__":
    main()
