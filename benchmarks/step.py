"""Simulation steps per second of the shipped arm with each limiter, side by side.

Each limiter runs the same seeded random-torque drive (torques resampled every 50 steps,
so the arm keeps hitting its limit) in two modes: *explicit* (``apply`` after every
``mj_step``) with each engine (``python``, ``numba``: rows ``<limiter>/explicit/<engine>``)
and *callback* (``mujoco.set_mjcb_control`` through ``attached()``) with the default
engine (``auto``). The baseline is the same loop with no limiter. Ratios are steps/s
relative to it. The numba kernels are compiled before timing (``compile_seconds``).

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

from jointlimit.attach import JointLimits, _numba_kernels  # noqa: E402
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
    have_numba = _numba_kernels("auto", []) is not None
    engines = ("python", "numba") if have_numba else ("python",)
    compile_seconds = None
    if have_numba:  # compile the kernels once, outside the timings
        t0 = time.perf_counter()
        JointLimits(model, limiters()["cone"], engine="numba").apply(mujoco.MjData(model))
        compile_seconds = time.perf_counter() - t0
    runs = [("none", None, "explicit", "python")]
    for name, lim in limiters().items():
        if lim is not None:
            runs += [(f"{name}/explicit/{e}", lim, "explicit", e) for e in engines]
            runs.append((f"{name}/callback/auto", lim, "callback", "auto"))
    results = {}
    for key, lim, mode, engine in runs:
        limits = None if lim is None else JointLimits(model, lim, engine=engine)
        loop(model, limits, 500, mode, torques)  # warm-up
        rates = [loop(model, limits, args.steps, mode, torques) for _ in range(args.repeats)]
        results[key] = statistics.median(rates)
    base = results["none"]
    result = {
        "steps_per_second": results,
        "ratio_to_none": {k: v / base for k, v in results.items()},
        "steps": args.steps,
        "compile_seconds": compile_seconds,
        "machine": machine(),
    }
    lines = [f"arm steps per second, median of {args.repeats} runs of {args.steps} steps:"]
    lines += [f"  {k:32s} {v:10.0f} /s   {v / base:6.1%} of none" for k, v in results.items()]
    if compile_seconds is not None:
        lines.append(f"numba kernels compiled in {compile_seconds:.1f} s (first apply)")
    emit(result, args.json, lines)


if __name__ == "__main__":
    main()
