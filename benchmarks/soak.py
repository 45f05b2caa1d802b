"""Soak: a million steps of the shipped arm with the compiled engine, memory and rate.

The arm runs under seeded random torques (resampled every 50 steps, so it keeps
hitting its limit) with the shoulder limited by the shipped map (``som_geometric``,
bisect, twist free) or the analytic cone, through the compiled C callback
(``attached(compiled=True)``, the default) or explicit ``apply`` after every step with
the numba engine. The steps run in ``--windows`` equal windows; each window's
steps per second and the process's resident memory (RSS) after it are recorded, so
that a leak or a slowdown shows as a trend from the first window to the last. The
kernels are loaded and one window's worth of warm-up steps run before the first
window (``setup_s``). At the end every number of the state must be finite (else the
script exits with an error); the final swing is reported.

    python benchmarks/soak.py [--steps 1000000] [--limiter som_geometric|cone]
                              [--mode compiled|explicit] [--windows 10] [--json]
"""

from __future__ import annotations

import argparse
import math
import os
import resource
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from _common import emit, machine  # noqa: E402

from jointlimit.geometry.cone import SwingCone  # noqa: E402
from jointlimit.runtime.attach import JointLimits  # noqa: E402
from jointlimit.som.limiter import SOMLimiter  # noqa: E402
from jointlimit.som.maps import default_map_path, load_map, models_dir  # noqa: E402
from jointlimit.som.output import OutputSpec  # noqa: E402

HOLD = 50  # steps per torque sample
TORQUE = 40.0  # N m, the bound of each torque component (as benchmarks/step.py)


def rss_mb() -> float:
    """The process's resident memory now (MB): /proc's VmRSS, else the peak."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def limiter(name: str):
    som = load_map(default_map_path())
    if name == "cone":
        return SwingCone(som.cone.half_angle_deg, som.cone.axis, "free")
    return SOMLimiter(som, OutputSpec("geometric", 2), mode="bisect", twist="free")


def window(model, data, limits, steps: int, torques, start: int, explicit: bool) -> float:
    """Run ``steps`` steps from step ``start``; return their wall-clock seconds."""
    qfrc = data.qfrc_applied
    t0 = time.perf_counter()
    if explicit:
        for k in range(start, start + steps):
            qfrc[:3] = torques[(k // HOLD) % len(torques)]
            mujoco.mj_step(model, data)
            limits.apply(data)
    else:
        for k in range(start, start + steps):
            qfrc[:3] = torques[(k // HOLD) % len(torques)]
            mujoco.mj_step(model, data)
    return time.perf_counter() - t0


def positive(text: str) -> int:
    n = int(text)
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1; got {text}")
    return n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=positive, default=1_000_000)
    ap.add_argument("--limiter", choices=("som_geometric", "cone"), default="som_geometric")
    ap.add_argument("--mode", choices=("compiled", "explicit"), default="compiled")
    ap.add_argument("--windows", type=positive, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    explicit = args.mode == "explicit"
    per = max(1, args.steps // args.windows)
    model = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
    lim = limiter(args.limiter)
    # 4000 torque samples (200,000 steps) repeat: the drive is seeded and bounded
    torques = np.random.default_rng(args.seed).uniform(-TORQUE, TORQUE, size=(4000, 3))
    rss0 = rss_mb()
    t0 = time.perf_counter()
    limits = JointLimits(model, lim, engine="numba")
    warm = mujoco.MjData(model)
    with limits.attached(compiled=not explicit):
        window(model, warm, limits, min(per, 20_000), torques, 0, explicit)
    setup_s = time.perf_counter() - t0
    del warm
    data = mujoco.MjData(model)
    limits.corrections = 0
    rates, secs, rss = [], [], []
    rss_start = rss_mb()
    done = 0
    with limits.attached(compiled=not explicit):
        while done < args.steps:
            n = min(per, args.steps - done)
            secs.append(window(model, data, limits, n, torques, done, explicit))
            rates.append(n / secs[-1])
            rss.append(rss_mb())
            done += n
    state = np.concatenate([data.qpos, data.qvel, data.qacc])
    jl = limits.joints[0]
    swing = float(jl.swing_deg(data.qpos[:4]))
    result = {
        "steps": done,
        "limiter": args.limiter,
        "mode": args.mode,
        "setup_s": setup_s,
        "steps_per_s_first": rates[0],
        "steps_per_s_last": rates[-1],
        "steps_per_s_windows": rates,
        "steps_per_s_mean": done / sum(secs),
        "rss_mb_before_setup": rss0,
        "rss_mb_start": rss_start,
        "rss_mb_end": rss[-1],
        "rss_mb_windows": rss,
        "rss_mb_peak": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "corrections": limits.corrections,
        "finite": bool(np.all(np.isfinite(state))),
        "final_swing_deg": swing,
        "machine": machine(),
    }
    lines = [
        f"soak: {done} steps of the arm, {args.limiter} via the {args.mode} engine path "
        f"({args.windows} windows; setup {setup_s:.2f} s)",
        f"  steps/s  first window {rates[0]:10.0f}   last window {rates[-1]:10.0f}   "
        f"({rates[-1] / rates[0]:.1%} of the first)",
        f"  RSS MB   start        {rss_start:10.1f}   end         {rss[-1]:10.1f}   "
        f"(peak {result['rss_mb_peak']:.1f})",
        f"  corrections {limits.corrections}, state finite: {result['finite']}, "
        f"final swing {swing:.2f} deg",
    ]
    emit(result, args.json, lines)
    if not result["finite"] or not math.isfinite(swing):
        raise SystemExit("soak: the state is not finite at the end")


if __name__ == "__main__":
    main()
