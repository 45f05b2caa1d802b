"""Time of one correction query, per limiter: the NumPy path and the compiled kernel.

This is the cost a physics step pays per governed joint. The analytic cone is the
baseline; the figures are medians of many calls after a warm-up.

* NumPy path: ``limiter.correct(q)`` on one quaternion.
* Kernel (numba, ``jointlimit.runtime.kernels``, what ``JointLimits.apply``/``apply_batch`` and
  the compiled callback run): the batch kernel over the test set placed on the arm's
  shoulder, per joint, for the cone and the geometric map with its learned boundary and
  with its threshold alone (``boundary=False``); ``valid, hinted`` has the map-node
  hints a previous step on the same states left (a steady simulation), ``valid, no
  hint`` starts without hints (a scan of the map), ``outside ...`` (split by how far
  outside the cone) has the hints of states 0.5 degrees away (the next step of a
  simulation pushing outward; in the simulations most corrections are of the first
  kind).

``--map FILE`` times another map of a cone (default: the shipped one).

    python benchmarks/query.py [--calls 2000] [--map FILE] [--json]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np
from _common import at_least_one, emit, machine

from jointlimit.geometry import quaternion as quat
from jointlimit.som.datasets import test_set
from jointlimit.som.limiter import SOMLimiter
from jointlimit.som.maps import MapFileError, default_map_path, load_map
from jointlimit.som.output import OutputSpec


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


def kernel_ns(limiter, sets, cone, repeats: int = 5) -> dict[str, float] | None:
    """Nanoseconds per joint of the batch kernel for each input kind (None without
    numba); ``cone``: the cone whose test set ``sets`` is."""
    try:
        from jointlimit.runtime import kernels
    except ImportError:
        return None
    import mujoco

    from jointlimit.runtime.attach import JointLimits
    from jointlimit.som.maps import models_dir

    model = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
    limits = JointLimits(model, limiter, engine="numba")
    jl, params = limits.joints[0], limits._kernel_params
    rng = np.random.default_rng(1)

    def rows(q):
        out = np.tile(model.qpos0, (len(q), 1))
        out[:, :4] = jl.from_map(q)
        return out

    def timed(qpos, state, scratch):
        best = []
        for _ in range(repeats):
            q, v = qpos.copy(), np.zeros((len(qpos), model.nv))
            st = state.copy()
            t0 = time.perf_counter()
            kernels.apply_batch_kernel(q, v, *params, st, scratch)
            best.append((time.perf_counter() - t0) / len(qpos) * 1e9)
        return statistics.median(best)

    out = {}
    valid = rows(sets["valid"])
    state, scratch = kernels.new_state(params[1], len(valid))
    timed(valid, state, scratch)  # compiles
    kernels.apply_batch_kernel(
        valid.copy(), np.zeros((len(valid), model.nv)), *params, state, scratch
    )
    out["valid, hinted"] = timed(valid, state, scratch)
    out["valid, no hint"] = timed(valid, *kernels.new_state(params[1], len(valid)))
    outside = sets["invalid"]
    by = cone.violation(outside)  # degrees outside the cone the map was trained on
    for kind, pick in (("outside < 3 deg", by < 3.0), ("outside >= 3 deg", by >= 3.0)):
        invalid = rows(outside[pick])
        nudge = quat.from_axis_angle(rng.normal(size=(len(invalid), 3)), np.radians(0.5))
        near = invalid.copy()
        near[:, :4] = quat.multiply(invalid[:, :4], nudge)
        state, scratch = kernels.new_state(params[1], len(invalid))
        kernels.apply_batch_kernel(near, np.zeros((len(near), model.nv)), *params, state, scratch)
        out[kind] = timed(invalid, state, scratch)
    return out


def _refuse(why: str) -> None:
    """One line on stderr and exit status 2, as the command line does."""
    print(f"query.py: error: {why}", file=sys.stderr)
    raise SystemExit(2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=2000)
    ap.add_argument("--map", default=None, help="a map of a cone (default: the shipped map)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    at_least_one(ap, args, "calls")

    path = default_map_path() if args.map is None else args.map
    try:
        som = load_map(path)
    except MapFileError as exc:
        _refuse(str(exc))
    if som.cone is None:
        _refuse(f"{path}: not a map of a cone (its test poses are the cone's)")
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
        "map": str(path),
        "machine": machine(),
    }
    lines = [f"one correct(q) call, NumPy path, median of 5 blocks of {args.calls} calls:"]
    lines.append(f"  {'limiter':40s} {'valid input':>14s} {'invalid input':>14s}")
    for name in limiters:
        v, i = us["valid"][name], us["invalid"][name]
        lines.append(f"  {name:40s} {v:11.1f} µs {i:11.1f} µs")
    compiled = {
        "cone": cone,
        "geometric-2 (bisect)": SOMLimiter(som, OutputSpec("geometric", 2), mode="bisect"),
        "geometric-2 (threshold only)": SOMLimiter(
            som, OutputSpec("geometric", 2), mode="bisect", boundary=False
        ),
    }
    ns = {name: kernel_ns(lim, sets, cone) for name, lim in compiled.items()}
    if all(v is not None for v in ns.values()):
        result["kernel_ns_per_joint"] = ns
        kinds = list(next(iter(ns.values())))
        lines.append("compiled kernel, per joint, median of 5 passes over the set:")
        lines.append(f"  {'limiter':30s}" + "".join(f"{k:>18s}" for k in kinds))
        for name, d in ns.items():
            lines.append(f"  {name:30s}" + "".join(f"{d[k]:15.0f} ns" for k in kinds))
    emit(result, args.json, lines)


if __name__ == "__main__":
    main()
