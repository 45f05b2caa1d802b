"""Simulation steps per second of the shipped arm with each limiter, side by side.

Each limiter runs the same seeded random-torque drive (torques resampled every 50 steps,
so the arm keeps hitting its limit) in two modes: *explicit* (``apply`` after every
``mj_step``) and *callback* (``mujoco.set_mjcb_control`` through ``attached()``). The
baseline is the same loop with no limiter. Ratios are steps/s relative to it.

    python benchmarks/step.py [--steps 20000] [--repeats 3] [--json]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from _common import emit, machine  # noqa: E402

from jointlimit.attach import JointLimits  # noqa: E402
from jointlimit.limiter import SOMLimiter  # noqa: E402
from jointlimit.maps import default_map_path, load_map, models_dir  # noqa: E402
from jointlimit.output import OutputSpec  # noqa: E402


def limiters():
    som = load_map(default_map_path())
    cone = som.cone.__class__(som.cone.half_angle_deg, som.cone.axis, "free")
    out = {"none": None, "cone": cone}
    for method in ("discrete", "average", "weighted", "geometric"):
        out[f"som_{method}"] = SOMLimiter(som, OutputSpec(method, 2), mode="bisect", twist="free")
    return out


def loop(model, limits, steps: int, mode: str, torques) -> float:
    data = mujoco.MjData(model)
    hold = 50
    t0 = time.perf_counter()
    if mode == "callback" and limits is not None:
        with limits.attached():
            for k in range(steps):
                data.qfrc_applied[:3] = torques[k // hold]
                mujoco.mj_step(model, data)
    else:
        for k in range(steps):
            data.qfrc_applied[:3] = torques[k // hold]
            mujoco.mj_step(model, data)
            if limits is not None:
                limits.apply(data)
    return steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    model = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
    torques = np.random.default_rng(0).uniform(-40, 40, size=(args.steps // 50 + 1, 3))
    results = {}
    for name, lim in limiters().items():
        limits = None if lim is None else JointLimits(model, lim)
        for mode in ("explicit", "callback"):
            if lim is None and mode == "callback":
                continue
            loop(model, limits, 500, mode, torques)  # warm-up
            rates = [loop(model, limits, args.steps, mode, torques) for _ in range(args.repeats)]
            results[f"{name}/{mode}" if lim is not None else "none"] = statistics.median(rates)
    base = results["none"]
    result = {
        "steps_per_second": results,
        "ratio_to_none": {k: v / base for k, v in results.items()},
        "steps": args.steps,
        "machine": machine(),
    }
    lines = [f"arm steps per second, median of {args.repeats} runs of {args.steps} steps:"]
    lines += [f"  {k:28s} {v:10.0f} /s   {v / base:6.1%} of none" for k, v in results.items()]
    emit(result, args.json, lines)


if __name__ == "__main__":
    main()
