"""Many arms at once: ``mujoco.batch`` stepping with limited shoulders.

1024 copies of the shipped arm under seeded random torques are stepped together by
``mujoco.batch.Batch`` (``persistent=True``), with the limiter applied two ways:

* ``cone``, ``som_geometric``: between steps ``JointLimits.apply_batch`` corrects every
  shoulder on the live ``bind('qpos')``/``bind('qvel')`` arrays (vectorised correction,
  on the calling thread); each line also gives the share of the wall time spent inside
  ``apply_batch``;
* ``*/compiled``: ``attached(compiled=True)`` with ``batch.set_models(model)``, so that
  the batch's own threads call the C callback inside every simulation's step.

The baseline ``none`` is the same loop without correction; ``none/set_models`` adds
``set_models`` alone (the batch then reads the caller's model), the fair baseline of the
compiled rows. Ratios are each round's rate over that round's ``none``, median over
rounds. Even an idle gap between two ``batch.step()`` calls slows the next steps (a
200 us busy-wait there measured 5-15%: MuJoCo's pool threads go idle), so some of an
explicit correction's cost is paid inside MuJoCo's steps. OpenBLAS runs single-threaded
(``OPENBLAS_NUM_THREADS=1``, set here before NumPy loads): its threads fight MuJoCo's for
the two cores, which measured 3-10x slower (``../shared/docs/mujoco.md``).

    python benchmarks/batch.py [--nsim 1024] [--steps 400] [--nthread 2] [--repeats 7] [--json]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import mujoco  # noqa: E402
import mujoco.batch  # noqa: E402
import numpy as np  # noqa: E402
from _common import at_least_one, emit, machine  # noqa: E402

from jointlimit.geometry.cone import SwingCone  # noqa: E402
from jointlimit.runtime.attach import JointLimits  # noqa: E402
from jointlimit.som.limiter import SOMLimiter  # noqa: E402
from jointlimit.som.maps import default_map_path, load_map, models_dir  # noqa: E402
from jointlimit.som.output import OutputSpec  # noqa: E402


def run(model, case, nsim: int, steps: int, nthread: int, torques) -> tuple[float, float]:
    """``(sim-steps per second, share of the time spent in apply_batch)`` of one run.
    ``case``: ``(JointLimits or None, mode)``, mode ``"explicit"`` (apply_batch between
    steps) or ``"compiled"`` (the C callback inside the batch's own threads)."""
    limits, mode = case
    batch = mujoco.batch.Batch(model, nsim, nthread=nthread, persistent=True)
    if mode in ("compiled", "set_models"):
        batch.set_models(model)  # the simulations run on `model`, which the callback knows
    qpos, qvel = batch.bind("qpos"), batch.bind("qvel")
    qfrc = batch.bind("qfrc_applied")
    inside = 0.0
    with limits.attached(compiled=True) if mode == "compiled" else contextlib.nullcontext():
        t0 = time.perf_counter()
        for k in range(steps):
            qfrc[:, :3] = torques[k // 20]
            batch.step()
            if limits is not None and mode == "explicit":
                t1 = time.perf_counter()
                limits.apply_batch(qpos, qvel)
                inside += time.perf_counter() - t1
        total = time.perf_counter() - t0
    return nsim * steps / total, inside / total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nsim", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--nthread", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    at_least_one(ap, args, "nsim", "steps", "nthread", "repeats")

    model = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
    rng = np.random.default_rng(0)
    torques = rng.uniform(-40, 40, size=(args.steps // 20 + 1, args.nsim, 3))
    som = load_map(default_map_path())
    cone = JointLimits(model, SwingCone(45.0, twist="free"))
    som_geometric = JointLimits(
        model, SOMLimiter(som, OutputSpec("geometric", 2), mode="bisect", twist="free")
    )
    cases = {
        "none": (None, "explicit"),
        "cone": (cone, "explicit"),
        "som_geometric": (som_geometric, "explicit"),
        "none/set_models": (None, "set_models"),
        "cone/compiled": (cone, "compiled"),
        "som_geometric/compiled": (som_geometric, "compiled"),
    }
    for case in cases.values():  # warm-up (and JIT)
        run(model, case, args.nsim, 10, args.nthread, torques)
    # Rounds over all cases, the order rotated each round; each round's limited rates are
    # divided by that round's unlimited one, so a slow spell of the shared machine
    # (other jobs) shifts a round's cases together instead of one case alone.
    names = list(cases)
    samples: dict[str, list[tuple[float, float]]] = {name: [] for name in cases}
    per_round: list[dict[str, float]] = []
    for r in range(args.repeats):
        order = names[r % len(names) :] + names[: r % len(names)]
        got = {
            name: run(model, cases[name], args.nsim, args.steps, args.nthread, torques)
            for name in order
        }
        for name, v in got.items():
            samples[name].append(v)
        per_round.append({name: got[name][0] / got["none"][0] for name in names})
    rates = {name: statistics.median(r for r, _ in v) for name, v in samples.items()}
    share = {name: statistics.median(f for _, f in v) for name, v in samples.items()}
    ratios = {name: statistics.median(p[name] for p in per_round) for name in names}
    result = {
        "nsim": args.nsim,
        "steps": args.steps,
        "nthread": args.nthread,
        "steps_per_s": rates,
        "ratios": ratios,
        "limiter_cost_fraction": {k: 1.0 - v for k, v in ratios.items()},
        "apply_batch_time_fraction": share,
        "ratios_per_round": per_round,
        "machine": machine(),
    }
    lines = [
        f"{args.nsim} arms, {args.steps} steps, {args.nthread} threads, median of "
        f"{args.repeats} rounds (ratios: median of each round's ratio):"
    ]
    lines += [
        f"  {k:24s} {v:10.0f} sim-steps/s  {ratios[k]:6.1%} of none"
        + (f"  ({share[k]:5.1%} of the time in apply_batch)" if share[k] else "")
        for k, v in rates.items()
    ]
    emit(result, args.json, lines)


if __name__ == "__main__":
    main()
