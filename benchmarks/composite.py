"""The cost of one composite-joint correction beside one ball joint's, compiled engine.

Each case calls ``JointLimits.apply`` (numba engine) on states that the cone corrects,
cycling through 64 states restored before every call: the states met just after
``mj_step`` in the seeded ``random_torques`` scenario that the cone then corrected (a
real step's correction, a few degrees), in an ``MjData`` with the mass matrix of the
first (``mj_forward``), which a composite joint's velocity rule solves with. The
restore loop alone is timed too and subtracted; the runs are short and interleaved
across the cases, and the fastest run of each is kept (on a shared machine an
interrupted run only comes out slower).
Cases: the shipped arm's ball shoulder, gymnasium Humanoid-v5's
two-hinge shoulder and the CMU humanoid's three-hinge humerus (each one joint, the cone
of ``jointlimit simulate``: the map's 45 deg, twist free). ``ratio`` is each composite
case over the ball joint's (target: <= 1.5). ``--split`` adds each case with
``clip_velocity`` off: what the positions cost, apart from the velocity rule (every
joint kind's solve with the mass matrix, ``mj_solveM``, which costs more the more dofs
the model has: the arm's 4, Humanoid-v5's 23, the CMU humanoid's 62).
``benchmarks/step.py`` adds these figures as its ``composite_vs_ball`` row.

    python benchmarks/composite.py [--calls 20000] [--repeats 3] [--split] [--json]
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np
from _common import at_least_one

from jointlimit.experiments.models import ModelNotInstalled, humanoid_path
from jointlimit.experiments.scenarios import SCENARIOS, scaled_drive
from jointlimit.experiments.setups import build_setup
from jointlimit.som.maps import models_dir


def _states(path, joints, n=64):
    """``(model, limits, states)``: ``n`` states (qpos, qvel) met just after ``mj_step``
    in the ``random_torques`` scenario that the cone then corrects."""
    setup = build_setup("cone", path, joints=joints)
    m, limits = setup.model, setup.limits
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    steps = 20 * n
    drive = scaled_drive(
        SCENARIOS["random_torques"](
            setup.geometry.joints,
            half_angle_deg=45.0,
            steps=steps,
            dt=m.opt.timestep,
            rng=np.random.default_rng(0),
        ),
        setup.drive_scale,
    )
    out = []
    for k in range(steps):
        setup.apply_torques(d, drive(k, setup.joint_quats(d), setup.joint_vels(d)))
        mujoco.mj_step(m, d)
        qpos, qvel = d.qpos.copy(), d.qvel.copy()
        if limits.apply(d):
            out.append((qpos, qvel))
    return m, limits, out[:n]


def _time(model, limits, states, calls):
    d = mujoco.MjData(model)
    n = len(states)
    # a mass matrix in d (the composite velocity rule solves with it, as after mj_step)
    d.qpos[:], d.qvel[:] = states[0]
    mujoco.mj_forward(model, d)
    t0 = time.perf_counter()
    for k in range(calls):
        qpos, qvel = states[k % n]
        d.qpos[:] = qpos
        d.qvel[:] = qvel
        if limits is not None:
            limits.apply(d)
    return (time.perf_counter() - t0) / calls


def correction_costs(calls: int = 20000, repeats: int = 3, split: bool = False) -> dict:
    """Microseconds per correction of each case and the composite/ball ratios (``split``:
    each case also with ``clip_velocity`` off, the positions' share)."""
    cases = {"ball (arm shoulder)": _states(models_dir() / "arm.xml", "shoulder")}
    for label, name, group in (
        ("2 hinges (Humanoid-v5)", "gymnasium_humanoid", "right_shoulder1+right_shoulder2"),
        ("3 hinges (CMU humerus)", "dm_control_cmu", "rhumerusrz+rhumerusry+rhumerusrx"),
    ):
        try:
            cases[label] = _states(humanoid_path(name), group)
        except ModelNotInstalled:
            continue
    for _, limits, _ in cases.values():
        if limits.engine != "numba":
            raise SystemExit("needs numba (the compiled engine)")
    states = {k: v[2] for k, v in cases.items()}
    cases = {k: v[:2] for k, v in cases.items()}
    for k, (m, lim) in cases.items():  # compile and warm up
        _time(m, lim, states[k], 500)
    # short runs interleaved case after case, the fastest of each kept: on a shared
    # machine a run that another process interrupts only comes out slower
    samples = {k: [] for k in cases}
    floor = {k: [] for k in cases}
    chunk = max(calls // 10, 100)
    positions = {k: [] for k in cases}
    for _ in range(repeats * 10):
        for k, (m, lim) in cases.items():
            samples[k].append(_time(m, lim, states[k], chunk))
            floor[k].append(_time(m, None, states[k], chunk))
            if split:
                lim.clip_velocity = False
                positions[k].append(_time(m, lim, states[k], chunk))
                lim.clip_velocity = True
    us = {k: 1e6 * (min(samples[k]) - min(floor[k])) for k in cases}
    if split:
        for k in cases:
            us[f"{k}, positions only"] = 1e6 * (min(positions[k]) - min(floor[k]))
    ball = us["ball (arm shoulder)"]
    return {"us_per_correction": us, "ratio": {k: v / ball for k, v in us.items()}}


def main() -> None:
    import json

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--split", action="store_true", help="each case also without the velocity rule")
    args = ap.parse_args()
    at_least_one(ap, args, "calls", "repeats")
    res = correction_costs(args.calls, args.repeats, args.split)
    if args.json:
        print(json.dumps(res, indent=2))
        return
    for k, v in res["us_per_correction"].items():
        print(f"{k:40s} {v:8.2f} us per correction   x{res['ratio'][k]:.2f} of the ball joint")


if __name__ == "__main__":
    main()
