"""The issue's humanoid targets: each shipped humanoid, both shoulders governed as
composite joints, ``random_swings`` and ``random_torques`` over several seeds.

For every (model, limiter, scenario, seed) it reports the cone violation after
correction (the metric of ``jointlimit simulate``), whether any corrected step left a
hinge outside its own range, and divergences (a run that diverges is counted, not
fatal). Targets: violation max <= 0.1 deg for ``cone``, no divergence, no hinge out of
range after a correction.

    python benchmarks/humanoids.py [--seeds 5] [--steps 3000] [--limiters cone] [--json]
"""

from __future__ import annotations

import argparse
import json

import numpy as np
from _common import at_least_one

from jointlimit.errors import SimulationFailure
from jointlimit.experiments.models import installed_humanoids
from jointlimit.experiments.runner import run
from jointlimit.experiments.setups import build_setup


def one(setup, scenario, seed, steps):
    try:
        r = run(setup, scenario, seed=seed, steps=steps)
    except SimulationFailure as exc:
        return {"diverged": str(exc)}
    corrected = np.any(r.post != r.pre, axis=-1)
    out_of_range = 0
    for i, cj in enumerate(setup.composites):
        rows = corrected[:, len(setup.qadr) + i]
        out_of_range += int((~cj.chain.in_range(cj.angles(r.qpos[rows]), tol=1e-9)).sum())
    return {
        "violation_deg_max": float(r.violation_deg("post").max()),
        "corrections": int(corrected.sum()),
        "out_of_range_after_correction": out_of_range,
        "us_per_step": 1e6 * r.seconds / steps,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--limiters", default="cone")
    ap.add_argument("--scenarios", default="random_swings,random_torques")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    at_least_one(ap, args, "seeds", "steps")
    rows = []
    for name, path in installed_humanoids().items():
        for limiter in args.limiters.split(","):
            setup = build_setup(limiter, path, joints="shoulders")
            for scenario in args.scenarios.split(","):
                res = [one(setup, scenario, s, args.steps) for s in range(args.seeds)]
                ok = [r for r in res if "diverged" not in r]
                row = {
                    "model": name,
                    "limiter": limiter,
                    "scenario": scenario,
                    "runs": len(res),
                    "diverged": len(res) - len(ok),
                    "violation_deg_max": max((r["violation_deg_max"] for r in ok), default=None),
                    "out_of_range_after_correction": sum(
                        r["out_of_range_after_correction"] for r in ok
                    ),
                    "corrections": sum(r["corrections"] for r in ok),
                    "us_per_step_median": float(np.median([r["us_per_step"] for r in ok]))
                    if ok
                    else None,
                }
                rows.append(row)
                if not args.json:
                    print(
                        f"{name:20s} {limiter:14s} {scenario:15s} runs {row['runs']} "
                        f"diverged {row['diverged']} violation max "
                        f"{row['violation_deg_max']:.2e} deg, out of range "
                        f"{row['out_of_range_after_correction']}, corrections "
                        f"{row['corrections']}, {row['us_per_step_median']:.0f} us/step",
                        flush=True,
                    )
    if args.json:
        print(json.dumps({"seeds": args.seeds, "steps": args.steps, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
