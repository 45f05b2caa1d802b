"""Simulation steps per second of the shipped arm with each limiter, side by side.

Each limiter runs the same seeded random-torque drive (torques resampled every 50 steps,
so the arm keeps hitting its limit) in three modes: *explicit* (``apply`` after every
``mj_step``) with each engine (``python``, ``numba``: rows ``<limiter>/explicit/<engine>``),
*callback* (the Python dispatcher of ``attached()``, default engine) and *compiled*
(``attached(compiled=True)``: the C callback). The baseline is the same loop with no
limiter. Ratios are steps/s relative to it; the runs go in rounds over every case, so
that a slow spell of the machine hits them alike. The numba kernels and the C callback
are compiled before timing (``compile_seconds``). ``steps_per_s`` / ``ratios`` give the
headline figures: ``cone``, ``som_geometric`` (the shipped map with its learned boundary)
and ``som_geometric_threshold`` (the same map judged by its threshold alone) in
compiled-callback mode;
``us_per_step`` the same rates as microseconds per step.

In the same rounds, ``jointlimit simulate``'s own timing (``runner.run``: ``mj_step``
plus ``apply`` after a warm-up, the scenario's drive and recording left out of the
clock) runs the ``--scenario`` for ``none``, ``cone`` and ``som_geometric`` (numba
engine): ``simulate_us_per_step``, and its ratio in ``simulate_vs_step`` to the same
run replayed here as a plain loop (``simulate_replay_us_per_step``: the generalised
forces that run applied, recorded once, then ``mj_step`` plus ``apply`` timed as a whole,
so both figures cover the same states). ``simulate_vs_explicit`` keeps the ratio to this
script's own ``<limiter>/explicit/numba`` loop, whose drive differs (``none``'s ratio
there is the physics' share).

    python benchmarks/step.py [--steps 20000] [--repeats 3] [--scenario random_torques] [--json]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from _common import at_least_one, emit, machine  # noqa: E402
from composite import correction_costs  # noqa: E402

from jointlimit.experiments.runner import metrics, run  # noqa: E402
from jointlimit.experiments.setups import build_setup  # noqa: E402
from jointlimit.runtime.attach import JointLimits, _numba_kernels  # noqa: E402
from jointlimit.som.limiter import SOMLimiter  # noqa: E402
from jointlimit.som.maps import default_map_path, load_map, models_dir  # noqa: E402
from jointlimit.som.output import OutputSpec  # noqa: E402


def limiters():
    som = load_map(default_map_path())
    cone = som.cone.__class__(som.cone.half_angle_deg, som.cone.axis, "free")
    out = {"none": None, "cone": cone}
    for method in ("discrete", "average", "weighted", "geometric"):
        out[f"som_{method}"] = SOMLimiter(som, OutputSpec(method, 2), mode="bisect", twist="free")
    # the same map judged by its threshold alone, without the learned boundary
    out["som_geometric_threshold"] = SOMLimiter(
        som, OutputSpec("geometric", 2), mode="bisect", twist="free", boundary=False
    )
    return out


#: Steps each case runs before it is timed.
WARMUP = 500


def loop(model, limits, steps: int, mode: str, torques) -> float:
    data = mujoco.MjData(model)
    hold = 50
    t0 = time.perf_counter()
    if mode in ("callback", "compiled") and limits is not None:
        with limits.attached(compiled=mode == "compiled"):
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


def scenario_forces(setup, scenario: str, steps: int) -> np.ndarray:
    """``(steps, nv)``: the generalised forces ``runner.run`` applies at each step of one
    seeded run of ``scenario`` (recorded from such a run; the run is deterministic)."""
    log = []
    apply_torques = setup.apply_torques

    def recording(data, tau):
        apply_torques(data, tau)
        log.append(data.qfrc_applied.copy())

    setup.apply_torques = recording
    try:
        run(setup, scenario, seed=0, steps=steps)
    finally:
        del setup.apply_torques
    return np.array(log)


def replay(model, limits, forces: np.ndarray) -> float:
    """Steps/s of ``mj_step`` (plus ``apply``) under recorded forces, timed as a whole."""
    data = mujoco.MjData(model)
    t0 = time.perf_counter()
    for f in forces:
        data.qfrc_applied[:] = f
        mujoco.mj_step(model, data)
        if limits is not None:
            limits.apply(data)
    return len(forces) / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--scenario", default="random_torques", help="simulate's scenario")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    at_least_one(ap, args, "steps", "repeats")

    model = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
    # the drive for the timed runs and the 500-step warm-up, whichever is longer (a
    # longer array starts with the same rows)
    rows = max(args.steps, WARMUP) // 50 + 1
    torques = np.random.default_rng(0).uniform(-40, 40, size=(rows, 3))
    have_numba = _numba_kernels("auto", []) is not None
    engines = ("python", "numba") if have_numba else ("python",)
    compile_seconds = None
    if have_numba:  # compile the kernels once, outside the timings
        t0 = time.perf_counter()
        limits = JointLimits(model, limiters()["cone"], engine="numba")
        limits.apply(mujoco.MjData(model))
        with limits.attached(compiled=True):
            mujoco.mj_step(model, mujoco.MjData(model))
        compile_seconds = time.perf_counter() - t0
    runs = [("none", None, "explicit", "python")]
    for name, lim in limiters().items():
        if lim is not None:
            runs += [(f"{name}/explicit/{e}", lim, "explicit", e) for e in engines]
            runs.append((f"{name}/callback/auto", lim, "callback", "auto"))
            if have_numba:
                runs.append((f"{name}/compiled/numba", lim, "compiled", "numba"))
    cases = {}
    for key, lim, mode, engine in runs:
        limits = None if lim is None else JointLimits(model, lim, engine=engine)
        loop(model, limits, WARMUP, mode, torques)
        cases[key] = (limits, mode)
    sims = (
        {n: build_setup(n, models_dir() / "arm.xml") for n in ("none", "cone", "som_geometric")}
        if have_numba
        else {}
    )
    forces = {n: scenario_forces(setup, args.scenario, args.steps) for n, setup in sims.items()}
    for n, setup in sims.items():  # warm-up
        replay(setup.model, setup.limits, forces[n][:500])
    samples: dict[str, list[float]] = {key: [] for key in cases}
    sim_samples: dict[str, list[float]] = {n: [] for n in sims}
    replay_samples: dict[str, list[float]] = {n: [] for n in sims}
    for _ in range(args.repeats):
        for key, (limits, mode) in cases.items():
            samples[key].append(loop(model, limits, args.steps, mode, torques))
        for n, setup in sims.items():
            r = run(setup, args.scenario, seed=0, steps=args.steps)
            sim_samples[n].append(metrics(r)["us_per_step"])
            replay_samples[n].append(1e6 / replay(setup.model, setup.limits, forces[n]))
    results = {key: statistics.median(v) for key, v in samples.items()}
    simulate = {n: statistics.median(v) for n, v in sim_samples.items()}
    replayed = {n: statistics.median(v) for n, v in replay_samples.items()}
    vs_step = {n: v / replayed[n] for n, v in simulate.items()}
    vs_explicit = {
        n: v / (1e6 / results["none" if n == "none" else f"{n}/explicit/numba"])
        for n, v in simulate.items()
    }
    base = results["none"]
    head = "compiled/numba" if have_numba else "callback/auto"
    headline = {"none": base} | {
        name: results[f"{name}/{head}"]
        for name in ("cone", "som_geometric", "som_geometric_threshold")
    }
    result = {
        "steps_per_s": headline,
        "ratios": {k: v / base for k, v in headline.items()},
        "headline_mode": head,
        "steps_per_second": results,
        "ratio_to_none": {k: v / base for k, v in results.items()},
        # the per-step cost, comparable with `jointlimit simulate`'s us_per_step
        "us_per_step": {k: 1e6 / v for k, v in results.items()},
        "steps": args.steps,
        "compile_seconds": compile_seconds,
        "simulate_scenario": args.scenario,
        "simulate_us_per_step": simulate,
        "simulate_replay_us_per_step": replayed,
        "simulate_vs_step": vs_step,
        "simulate_vs_explicit": vs_explicit,
        # one composite joint's correction beside a ball joint's (benchmarks/composite.py)
        "composite_vs_ball": correction_costs(repeats=args.repeats) if have_numba else None,
        "machine": machine(),
    }
    lines = [f"arm steps per second, median of {args.repeats} runs of {args.steps} steps:"]
    lines += [
        f"  {k:32s} {v:10.0f} /s   {v / base:6.1%} of none   {1e6 / v:7.2f} us/step"
        for k, v in results.items()
    ]
    if compile_seconds is not None:
        lines.append(f"numba kernels compiled in {compile_seconds:.1f} s (first apply)")
    if result["composite_vs_ball"]:
        lines.append("one correction, compiled engine (benchmarks/composite.py):")
        lines += [
            f"  {k:32s} {v:8.2f} us   x{result['composite_vs_ball']['ratio'][k]:.2f} of the ball"
            for k, v in result["composite_vs_ball"]["us_per_correction"].items()
        ]
    if simulate:
        lines.append(f"simulate's us_per_step ({args.scenario}, numba), same rounds:")
        lines += [
            f"  {n:32s} {v:7.2f} us/step   {vs_step[n]:5.2f} x its run replayed "
            f"({replayed[n]:.2f} us/step), {vs_explicit[n]:5.2f} x this script's explicit loop"
            for n, v in simulate.items()
        ]
    emit(result, args.json, lines)


if __name__ == "__main__":
    main()
