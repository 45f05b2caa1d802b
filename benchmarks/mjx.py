"""Batched MJX rollouts of the shipped arm: unlimited vs limited (cone, swing-twist, map)
steps.

``--worlds`` copies of ``models/arm.xml`` (default 1024) start hanging at rest and are
driven by seeded random shoulder and elbow torques (a new draw every step, uniform in
``--torque`` times each motor's control range). These steps are compared
(``--variants`` picks some):

* ``none``: ``jax.vmap(mjx.step)`` (:func:`jointlimit.mjx.unlimited_step`);
* ``cone``: the same, then :func:`jointlimit.mjx.limit` with ``SwingCone(45,
  twist="free")`` (:func:`jointlimit.mjx.limited_step`);
* ``swingtwist``: the same with ``SwingTwistLimit((45, 45), (-90, 90))`` (the cone's
  swing set, the twist limited to +-90 degrees; its rim search runs only for the worlds
  outside, gathered in static shapes);
* ``map``: the same with the default map, ``SOMLimiter(geometric-topological-2,
  mode="bisect", twist="free")``, judged by its learned boundary (the default): the
  correction searches the winner's list of pieces for the worlds outside;
* ``map_threshold``: the same map judged by its threshold (``boundary=False``), its
  bisection searching each winner's ``--candidates`` nearest nodes.

Each is jitted as a ``lax.scan`` of ``--steps`` steps; compile time is reported apart,
and the timed rollouts run after a warm-up, the variants interleaved round by round
(``--repeats`` rounds); a variant's ratio is its time over the same round's ``none``,
median over rounds. The targets (issue 14) are ratios of at most 1.15 (cone) and 1.5
(map); the swing-twist limit is held to the cone's. Violation: a longer rollout
(``--violation-steps``) of each variant from the same start, reporting the largest
swing of the limb beyond the 45 degree cone (from its neutral direction) over every
world and step, and the share of world-steps more than 0.5 degrees beyond it; for the
limited steps, the share of world-steps corrected.

    python benchmarks/mjx.py [--worlds 1024] [--steps 20] [--repeats 5]
        [--variants cone,swingtwist,map,map_threshold] [--json]

Prints the JAX devices; on a machine with an accelerator JAX picks it by itself
(``JAX_PLATFORMS=cuda`` to insist, ``JAX_PLATFORMS=cpu`` to measure the CPU).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import statistics
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from _common import at_least_one, emit, machine

from jointlimit.geometry import quaternion as quat
from jointlimit.geometry.cone import SwingCone
from jointlimit.geometry.swingtwist import SwingTwistLimit
from jointlimit.mjx import check_versions, limit_params, limited_step, unlimited_step
from jointlimit.runtime.attach import JointLimits
from jointlimit.som.limiter import SOMLimiter
from jointlimit.som.maps import default_map_path, load_map, models_dir
from jointlimit.som.output import OutputSpec

HALF_ANGLE = 45.0


def _mjx():
    with contextlib.redirect_stdout(io.StringIO()):  # Warp's missing-module line
        from mujoco import mjx
    return mjx


VARIANTS = ("cone", "swingtwist", "map", "map_threshold")


def build(worlds: int, candidates: int, variants=VARIANTS):
    model = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
    mjx = _mjx()
    mx = mjx.put_model(model)
    d0 = mjx.make_data(mx)
    data = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (worlds,) + x.shape), d0)
    som = load_map(default_map_path())
    limiters = {
        "cone": SwingCone(HALF_ANGLE, twist="free"),
        "swingtwist": SwingTwistLimit((HALF_ANGLE, HALF_ANGLE), (-90.0, 90.0)),
        "map": SOMLimiter(som, OutputSpec("geometric", 2), mode="bisect", twist="free"),
        "map_threshold": SOMLimiter(
            som, OutputSpec("geometric", 2), mode="bisect", twist="free", boundary=False
        ),
    }
    limiters = {k: v for k, v in limiters.items() if k in variants}
    steps = {"none": unlimited_step(mx)}
    params = {}
    for name, lim in limiters.items():
        params[name] = limit_params(JointLimits(model, lim), candidates=candidates)
        steps[name] = limited_step(mx, params[name])
    return model, data, steps, params


def rollout_fn(step, limited: bool, jl_params):
    """``run(data, ctrls) -> (data, stats)``: a scan of ``step`` over ``ctrls (T, W, nu)``,
    with per-step violation statistics of the shoulder."""
    jp = jl_params.joints[0]
    qa = jp.qadr
    limb = tuple(float(v) for v in np.asarray(jp.limb))
    ndir = np.asarray(jp.ndir)
    half = np.deg2rad(HALF_ANGLE)

    def beyond_deg(qpos):
        q = tuple(qpos[:, qa + i] for i in range(4))
        n = jnp.sqrt(sum(v * v for v in q))
        d = quat.rotate_floats(tuple(v / n for v in q), limb)
        c = d[0] * ndir[0] + d[1] * ndir[1] + d[2] * ndir[2]
        ang = jnp.arccos(jnp.clip(c, -1.0, 1.0))
        return jnp.rad2deg(jnp.maximum(ang - half, 0.0))

    def body(d, u):
        if limited:
            d, info = step(d, u)
            moved = jnp.mean(info["moved"][:, 0].astype(jnp.float32))
        else:
            d = step(d, u)
            moved = jnp.float32(0.0)
        b = beyond_deg(d.qpos)
        return d, (jnp.max(b), jnp.mean((b > 0.5).astype(jnp.float32)), moved)

    def run(d, ctrls):
        d, (bmax, bshare, moved) = jax.lax.scan(body, d, ctrls)
        return d, (jnp.max(bmax), jnp.mean(bshare), jnp.mean(moved))

    return jax.jit(run)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--worlds", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=20, help="steps per timed rollout")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--violation-steps", type=int, default=250)
    ap.add_argument("--candidates", type=int, default=48)
    ap.add_argument("--torque", type=float, default=0.5, help="share of each control range")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--variants", default=",".join(VARIANTS), help="limited steps to time")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    variants = [v for v in args.variants.split(",") if v]
    if not variants or any(v not in VARIANTS for v in variants):
        ap.error(f"--variants must name some of {', '.join(VARIANTS)}; got {args.variants!r}")
    at_least_one(ap, args, "worlds", "steps", "repeats", "candidates")
    if args.violation_steps < 0 or not 0.0 <= args.torque <= 1.0:
        ap.error("--violation-steps must be >= 0 and --torque in [0, 1]")
    mujoco_version, mjx_version = check_versions()
    devices = [str(d) for d in jax.devices()]
    model, data, steps, params = build(args.worlds, args.candidates, variants)
    rng = np.random.default_rng(args.seed)
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]

    def ctrls(n):
        u = rng.uniform(lo, hi, size=(n, args.worlds, model.nu)) * args.torque
        return jnp.asarray(u, dtype=data.qpos.dtype)

    fns = {
        name: rollout_fn(step, name != "none", params.get(name, params[variants[0]]))
        for name, step in steps.items()
    }
    u_time = ctrls(args.steps)
    compile_s = {}
    for name, fn in fns.items():
        t0 = time.perf_counter()
        jax.block_until_ready(fn(data, u_time))  # compiles, then runs once (warm-up)
        compile_s[name] = time.perf_counter() - t0
    rounds = {name: [] for name in fns}
    for _ in range(args.repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(data, u_time))
            rounds[name].append(time.perf_counter() - t0)
    sim_steps = args.worlds * args.steps
    result = {
        "benchmark": "mjx",
        "devices": devices,
        "mujoco": mujoco_version,
        "mujoco_mjx": mjx_version,
        "worlds": args.worlds,
        "steps": args.steps,
        "repeats": args.repeats,
        "candidates": args.candidates,
        "machine": machine(),
        "variants": {},
    }
    viol = {}
    if args.violation_steps:
        u_long = ctrls(args.violation_steps)
        for name, fn in fns.items():
            _, stats = fn(data, u_long)
            viol[name] = [float(v) for v in stats]
    lines = [
        f"devices: {', '.join(devices)} (mujoco {mujoco_version}, mujoco-mjx {mjx_version})",
        f"{args.worlds} arms x {args.steps} steps per rollout, {args.repeats} rounds",
    ]
    for name in fns:
        med = statistics.median(rounds[name])
        ratio = statistics.median(t / b for t, b in zip(rounds[name], rounds["none"], strict=True))
        entry = {
            "compile_and_first_run_s": round(compile_s[name], 2),
            "rollout_s_median": med,
            "rollout_s": rounds[name],
            "sim_steps_per_s": sim_steps / med,
            "ratio_to_none": ratio,
        }
        if name in viol:
            bmax, bshare, moved = viol[name]
            entry.update(
                violation_steps=args.violation_steps,
                beyond_cone_max_deg=bmax,
                beyond_cone_share=bshare,
                corrected_share=moved,
            )
        result["variants"][name] = entry
        line = (
            f"{name:13s} {sim_steps / med:10.0f} sim-steps/s  x{ratio:.3f} of none  "
            f"(compile+first {compile_s[name]:.1f} s)"
        )
        if name in viol:
            line += (
                f"  beyond cone: max {viol[name][0]:.2f} deg, {100 * viol[name][1]:.1f}% "
                f"of world-steps > 0.5 deg; corrected {100 * viol[name][2]:.1f}%"
            )
        lines.append(line)
    targets = {"cone": 1.15, "swingtwist": 1.15, "map": 1.5, "map_threshold": 1.5}
    targets = {k: v for k, v in targets.items() if k in fns}
    result["targets"] = {
        k: {"ratio_max": v, "met": result["variants"][k]["ratio_to_none"] <= v}
        for k, v in targets.items()
    }
    lines.append(
        "targets: "
        + ", ".join(
            f"{k} <= {v} {'met' if result['targets'][k]['met'] else 'NOT met'}"
            for k, v in targets.items()
        )
    )
    emit(result, args.json, lines)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
