"""Wall-clock time of the full Figure 2 reproduction (every sweep, 5 seeds).

The goal is at most 5 minutes on 2 cores. ``--quick`` times the quick preset instead,
for a fast check of the script itself.

    python benchmarks/sweep.py [--quick] [--json]
"""

from __future__ import annotations

import argparse
import time

from _common import emit, machine

from jointlimit.experiments.reproduce import FULL, QUICK, reproduce


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    preset = QUICK if args.quick else FULL
    t0 = time.perf_counter()
    res = reproduce(preset)
    seconds = time.perf_counter() - t0
    goal = 300.0
    result = {
        "preset": "quick" if args.quick else "full",
        "seconds": seconds,
        "points": len(res["points"]),
        "goal_seconds": goal,
        "ratio_to_goal": seconds / goal,
        "machine": machine(),
    }
    lines = [
        f"Figure 2 reproduction ({result['preset']} preset): {seconds:.1f} s for "
        f"{len(res['points'])} points; goal {goal:.0f} s (x{seconds / goal:.2f} of it)"
    ]
    emit(result, args.json, lines)


if __name__ == "__main__":
    main()
