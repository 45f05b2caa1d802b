"""Time of one correction query (a single quaternion, NumPy path), per limiter.

This is the cost a physics step pays per governed joint. The analytic cone is the
baseline; the figures are medians of many calls after a warm-up.

    python benchmarks/query.py [--calls 2000] [--json]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from _common import emit, machine

from jointlimit.datasets import test_set
from jointlimit.limiter import SOMLimiter
from jointlimit.maps import default_map_path, load_map
from jointlimit.output import OutputSpec


def per_call_us(fn, inputs, calls: int) -> float:
    for q in inputs[:50]:
        fn(q)
    blocks = []
    n = len(inputs)
    for b in range(5):
        t0 = time.perf_counter()
        for i in range(calls):
            fn(inputs[(b * calls + i) % n])
        blocks.append((time.perf_counter() - t0) / calls * 1e6)
    return statistics.median(blocks)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=2000)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    som = load_map(default_map_path())
    cone = som.cone
    test = test_set(cone, 2000, seed=7)
    rng = np.random.default_rng(0)
    sets = {"valid": test.inputs[test.valid], "invalid": test.inputs[~test.valid]}
    for x in sets.values():
        rng.shuffle(x)
    limiters = {"cone": cone}
    for spec in (
        OutputSpec("discrete"),
        OutputSpec("average", 2),
        OutputSpec("weighted", 2),
        OutputSpec("geometric", 2),
        OutputSpec("geometric", 2, geometric="bounded"),
    ):
        for mode in ("target", "bisect"):
            limiters[f"{spec.label} ({mode})"] = SOMLimiter(som, spec, mode=mode)
    us = {
        kind: {name: per_call_us(lim.correct, x, args.calls) for name, lim in limiters.items()}
        for kind, x in sets.items()
    }
    result = {
        "per_query_us": us,
        "ratio_to_cone": {k: {n: v / us[k]["cone"] for n, v in d.items()} for k, d in us.items()},
        "machine": machine(),
    }
    lines = [f"one correct(q) call, NumPy path, median of 5 blocks of {args.calls} calls:"]
    lines.append(f"  {'limiter':40s} {'valid input':>14s} {'invalid input':>14s}")
    for name in limiters:
        v, i = us["valid"][name], us["invalid"][name]
        lines.append(f"  {name:40s} {v:11.1f} µs {i:11.1f} µs")
    emit(result, args.json, lines)


if __name__ == "__main__":
    main()
