"""Many arms at once: ``mujoco.batch`` stepping with vectorised correction.

1024 copies of the shipped arm under seeded random torques are stepped together by
``mujoco.batch.Batch``; between steps ``JointLimits.apply_batch`` corrects every
shoulder on the live ``bind('qpos')``/``bind('qvel')`` arrays. The baseline is the same
loop without correction (its arms swing free, so its MuJoCo steps differ a little from
the limited ones'); each line also gives the share of the wall time spent inside
``apply_batch``. OpenBLAS runs single-threaded (``OPENBLAS_NUM_THREADS=1``,
set here before NumPy loads): its threads fight MuJoCo's for the two cores, which
measured 3-10x slower (``../shared/docs/mujoco.md``).

    python benchmarks/batch.py [--nsim 1024] [--steps 200] [--nthread 2] [--json]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import mujoco  # noqa: E402
import mujoco.batch  # noqa: E402
import numpy as np  # noqa: E402
from _common import emit, machine  # noqa: E402

from jointlimit.attach import JointLimits  # noqa: E402
from jointlimit.cone import SwingCone  # noqa: E402
from jointlimit.limiter import SOMLimiter  # noqa: E402
from jointlimit.maps import default_map_path, load_map, models_dir  # noqa: E402
from jointlimit.output import OutputSpec  # noqa: E402


def run(model, limits, nsim: int, steps: int, nthread: int, torques) -> tuple[float, float]:
    """``(sim-steps per second, seconds spent in apply_batch)`` of one run."""
    batch = mujoco.batch.Batch(model, nsim, nthread=nthread, persistent=True)
    qpos, qvel = batch.bind("qpos"), batch.bind("qvel")
    qfrc = batch.bind("qfrc_applied")
    inside = 0.0
    t0 = time.perf_counter()
    for k in range(steps):
        qfrc[:, :3] = torques[k // 20]
        batch.step()
        if limits is not None:
            t1 = time.perf_counter()
            limits.apply_batch(qpos, qvel)
            inside += time.perf_counter() - t1
    total = time.perf_counter() - t0
    return nsim * steps / total, inside / total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nsim", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--nthread", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    model = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
    rng = np.random.default_rng(0)
    torques = rng.uniform(-40, 40, size=(args.steps // 20 + 1, args.nsim, 3))
    som = load_map(default_map_path())
    cases = {
        "none": None,
        "cone": JointLimits(model, SwingCone(45.0, twist="free")),
        "som_geometric": JointLimits(
            model, SOMLimiter(som, OutputSpec("geometric", 2), mode="bisect", twist="free")
        ),
    }
    for limits in cases.values():  # warm-up (and JIT)
        run(model, limits, args.nsim, 10, args.nthread, torques)
    # rounds over all cases, so that a slow spell of the machine hits every case alike
    samples: dict[str, list[tuple[float, float]]] = {name: [] for name in cases}
    for _ in range(args.repeats):
        for name, limits in cases.items():
            samples[name].append(run(model, limits, args.nsim, args.steps, args.nthread, torques))
    rates = {name: statistics.median(r for r, _ in v) for name, v in samples.items()}
    share = {name: statistics.median(f for _, f in v) for name, v in samples.items()}
    base = rates["none"]
    result = {
        "nsim": args.nsim,
        "steps": args.steps,
        "nthread": args.nthread,
        "steps_per_s": rates,
        "ratios": {k: v / base for k, v in rates.items()},
        "limiter_cost_fraction": {k: 1.0 - v / base for k, v in rates.items()},
        "apply_batch_time_fraction": share,
        "machine": machine(),
    }
    lines = [
        f"{args.nsim} arms, {args.steps} steps, {args.nthread} threads, median of {args.repeats}:"
    ]
    lines += [
        f"  {k:15s} {v:12.0f} sim-steps/s   {v / base:6.1%} of none"
        f"   ({share[k]:5.1%} of the time in apply_batch)"
        for k, v in rates.items()
    ]
    emit(result, args.json, lines)


if __name__ == "__main__":
    main()
