"""Training time of the Table I workload, JIT compile time apart, with its quality.

Workload: 1000 swing quaternions of a 45 degree cone, 25x25 grid, sigma 12.5 -> 1
linearly, phi = 0.5, 1000 epochs, batch update once per epoch. The first call includes
XLA compilation; the figure reported is the median of the runs after it.

    python benchmarks/train.py [--repeats 3] [--update epoch|minibatch] [--json]
"""

from __future__ import annotations

import argparse
import time

from _common import emit, machine, median_time

from jointlimit.cone import SwingCone
from jointlimit.datasets import training_swings
from jointlimit.som import SOMConfig, quantization_error, topographic_error, train


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--update", choices=("epoch", "minibatch"), default="epoch")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    data = training_swings(SwingCone(45.0), 1000, seed=0)
    config = SOMConfig(update=args.update)
    t0 = time.perf_counter()
    som = train(data, config)
    first = time.perf_counter() - t0
    seconds, runs = median_time(lambda: train(data, config), repeats=args.repeats, warmup=0)
    qe = quantization_error(som, data)
    result = {
        "workload": "Table I: 1000 patterns, 25x25, 1000 epochs, sigma 12.5->1, phi 0.5",
        "update": args.update,
        "libraries": {
            "jointlimit": {
                "seconds": seconds,
                "runs": runs,
                "compile_seconds": max(first - seconds, 0.0),
                "qe": qe,
                "te": topographic_error(som, data),
            }
        },
        "machine": machine(),
    }
    jl = result["libraries"]["jointlimit"]
    lines = [
        f"Table I training ({args.update} update), median of {args.repeats} runs:",
        f"  jointlimit  {seconds:.3f} s   (first call {first:.3f} s, compile ~"
        f"{jl['compile_seconds']:.2f} s)   QE {qe:.5f}   TE {jl['te']:.3f}",
    ]
    emit(result, args.json, lines)


if __name__ == "__main__":
    main()
