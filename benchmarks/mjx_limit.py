"""The JAX limit by itself: cone, swing-twist and the default map, as more of the joints
lie outside.

``--states`` arm states (float32, jitted :func:`jointlimit.mjx.limit`, median of
``--repeats`` calls after a warm-up) whose shoulder is a pure swing within 30 degrees of
neutral (inside the cone and the swing-twist limit), except a share (0%, 1%, 5%, 100%)
of uniformly random orientations. The cone corrects in closed form whatever the share;
the swing-twist limit searches the rim only for the joints outside; ``map`` is the
default map (geometric-topological-2, bisect, twist free) judged by its learned
boundary, which searches the pieces only for the joints its winner's pieces do not
hold, ``map_threshold`` the same map judged by its threshold.

    python benchmarks/mjx_limit.py [--states 1024] [--repeats 15] [--json]
"""

from __future__ import annotations

import argparse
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
from jointlimit.mjx import limit, limit_params
from jointlimit.runtime.attach import JointLimits
from jointlimit.som.limiter import SOMLimiter
from jointlimit.som.maps import default_map_path, load_map, models_dir
from jointlimit.som.output import OutputSpec

SHARES = (0.0, 0.01, 0.05, 1.0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--states", type=int, default=1024)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    at_least_one(ap, args, "states", "repeats")
    model = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
    n = args.states
    rng = np.random.default_rng(1)
    som = load_map(default_map_path())
    spec = OutputSpec("geometric", 2)
    limiters = {
        "cone": SwingCone(45.0, twist="free"),
        "swingtwist": SwingTwistLimit((45.0, 45.0), (-90.0, 90.0)),
        "map": SOMLimiter(som, spec, mode="bisect", twist="free"),
        "map_threshold": SOMLimiter(som, spec, mode="bisect", twist="free", boundary=False),
    }
    limits = {k: JointLimits(model, v) for k, v in limiters.items()}
    jl = limits["cone"].joints[0]
    axes = np.cross(rng.normal(size=(n, 3)), [0.0, 0.0, 1.0])
    inner = quat.from_axis_angle(axes, np.deg2rad(rng.uniform(0.0, 30.0, n)))
    far = quat.normalize(rng.normal(size=(n, 4)))
    fn = jax.jit(limit)
    params = {k: limit_params(v) for k, v in limits.items()}
    result = {"benchmark": "mjx_limit", "states": n, "machine": machine(), "rows": []}
    lines = [f"devices: {', '.join(str(d) for d in jax.devices())}; {n} states, float32"]
    for share in SHARES:
        q = inner.copy()
        k = int(round(share * n))
        q[:k] = far[:k]
        qpos = np.tile(model.qpos0, (n, 1))
        qpos[:, :4] = jl.from_map(q)
        qpos = jnp.asarray(qpos, jnp.float32)
        qvel = jnp.zeros((n, model.nv), jnp.float32)
        row = {"share_far": share}
        for name, p in params.items():
            out = jax.block_until_ready(fn(p, qpos, qvel))
            times = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                jax.block_until_ready(fn(p, qpos, qvel))
                times.append(time.perf_counter() - t0)
            row[name] = {
                "ms": 1e3 * statistics.median(times),
                "moved": int(np.asarray(out[2]["moved"]).sum()),
            }
        result["rows"].append(row)
        lines.append(
            f"{share:5.0%} random: "
            + "; ".join(
                f"{name} {row[name]['ms']:.2f} ms ({row[name]['moved']} moved)" for name in params
            )
        )
    emit(result, args.json, lines)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
