"""Whether a correction's velocity rule adds kinetic energy, per joint kind.

For each case it drives a scenario with the cone limiter (``JointLimits.apply`` after
every ``mj_step``, the numba engine) and, on every step whose correction changed
``qvel``, compares the kinetic energy ``v^T M v / 2`` before and after, both in the mass
matrix the ``MjData`` holds after the step (the metric of the velocity rule, and what
``mj_energyVel`` measures). Cases: the shipped arm's ball shoulder and each installed
humanoid's composite shoulders; both kinds have the outward rate removed in the mass
matrix's metric over every dof (``--local`` shows the ball joint's joint-local clip
instead, what ``apply_batch`` still does with no ``MjData``). Reported per row: velocity
corrections, the share of them that raised the energy (beyond a relative 1e-9), the
largest relative rise and the mean relative change.

    python benchmarks/energy.py [--seeds 2] [--steps 3000] [--local] [--json]
"""

from __future__ import annotations

import argparse

import mujoco
import numpy as np
from _common import at_least_one, emit

from jointlimit.experiments.models import installed_humanoids
from jointlimit.experiments.scenarios import SCENARIOS, scaled_drive
from jointlimit.experiments.setups import build_setup
from jointlimit.som.maps import models_dir

#: A rise smaller than this share of the energy is rounding, not a rise.
REL_TOL = 1e-9


def _correct(limits, d, local: bool) -> bool:
    """``limits.apply(d)``, or with ``local`` ``apply_batch`` on its one row (no
    ``MjData``: a ball joint's joint-local clip)."""
    if not local:
        return bool(limits.apply(d))
    qpos, qvel = d.qpos[None].copy(), d.qvel[None].copy()
    moved = bool(limits.apply_batch(qpos, qvel).any())
    d.qpos[:], d.qvel[:] = qpos[0], qvel[0]
    return moved


def one(path, joints, scenario, seed, steps, local=False) -> dict:
    setup = build_setup("cone", path, joints=joints)
    m, limits = setup.model, setup.limits
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    drive = scaled_drive(
        SCENARIOS[scenario](
            setup.geometry.joints,
            half_angle_deg=45.0,
            steps=steps,
            dt=m.opt.timestep,
            rng=np.random.default_rng(seed),
        ),
        setup.drive_scale,
    )
    mass = np.zeros((m.nv, m.nv))
    rel = []
    for k in range(steps):
        setup.apply_torques(d, drive(k, setup.joint_quats(d), setup.joint_vels(d)))
        mujoco.mj_step(m, d)
        mujoco.mj_fullM(m, d, mass)
        v0 = d.qvel.copy()
        if _correct(limits, d, local) and np.any(d.qvel != v0):
            e0 = 0.5 * v0 @ mass @ v0
            e1 = 0.5 * d.qvel @ mass @ d.qvel
            if e0 > 0.0:
                rel.append((e1 - e0) / e0)
    return {"rel": rel}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--local", action="store_true", help="the state-batch rule (apply_batch)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    at_least_one(ap, args, "seeds", "steps")
    cases = [("arm (ball shoulder)", models_dir() / "arm.xml", "all")]
    cases += [(f"{n} (hinge shoulders)", p, "shoulders") for n, p in installed_humanoids().items()]
    rows, lines = [], []
    for label, path, joints in cases:
        for scenario in ("random_swings", "random_torques"):
            rel = []
            for seed in range(args.seeds):
                rel += one(path, joints, scenario, seed, args.steps, args.local)["rel"]
            r = np.asarray(rel) if rel else np.zeros(0)
            row = {
                "case": label,
                "scenario": scenario,
                "velocity_corrections": len(r),
                "share_raising_energy": float(np.mean(r > REL_TOL)) if len(r) else 0.0,
                "largest_rise": float(max(r.max(), 0.0)) if len(r) else 0.0,
                "mean_change": float(r.mean()) if len(r) else 0.0,
            }
            rows.append(row)
            lines.append(
                f"{label:34s} {scenario:15s} {row['velocity_corrections']:6d} velocity "
                f"corrections, energy raised in {row['share_raising_energy']:6.1%}, largest "
                f"rise {row['largest_rise']:7.2%}, mean change {row['mean_change']:+7.2%}"
            )
            if not args.json:
                print(lines[-1], flush=True)
    if args.json:
        emit(
            {"seeds": args.seeds, "steps": args.steps, "local": args.local, "rows": rows},
            True,
            lines,
        )


if __name__ == "__main__":
    main()
