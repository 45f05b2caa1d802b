"""Swing-twist limit: how far the JAX limiter's answers lie from the numba engine's
(float64 and float32), and the numba engine's cost per correction.

Two swing-twist joints (the ones of ``tests/test_mjx_swingtwist.py``) on ``--states``
random states, about half of them outside; prints the largest deviation of the corrected
quaternions in each dtype and the microseconds per ``apply_batch`` state.

    python benchmarks/st_precision.py [--states 2000] [--json]
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _common import emit, median_time  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", type=int, default=2000)
    ap.add_argument("--no-jax", action="store_true", help="time the numba engine only")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.states < 8:
        ap.error("--states must be at least 8")

    import tests.mjx_for_tests as h
    import tests.test_mjx_swingtwist as t  # the joints and states of the equality tests

    model = t.mujoco.MjModel.from_xml_string(h.ball_chain_xml(len(t.LIMITS)))
    rng = np.random.default_rng(11)  # the fixture's frames
    q = t.quat
    neutral = {"b0": q.normalize(rng.normal(size=4) + [2, 0, 0, 0]), "b1": q.identity()}
    limb = {k: v.axis for k, v in t.LIMITS.items()}
    limits = t.JointLimits(model, t.LIMITS, limb_axis=limb, neutral=neutral, engine="numba")
    qpos, qvel = t._states(limits, args.states, seed=7)
    qn, vn, moved = h.numba_answers(limits, qpos, qvel)
    res = {"states": args.states, "moved": int(moved.sum())}

    def numba_run():
        a, b = qpos.copy(), qvel.copy()
        limits.apply_batch(a, b)

    sec, _ = median_time(numba_run, repeats=5, warmup=2)
    res["numba_us_per_state"] = 1e6 * sec / args.states
    lines = [f"{args.states} states, {res['moved']} joint corrections"]
    lines.append(f"numba apply_batch: {res['numba_us_per_state']:.2f} us/state")
    if not args.no_jax:
        import jax
        import jax.numpy as jnp

        from jointlimit.mjx import limit, limit_params

        jax.config.update("jax_enable_x64", True)
        qj, _, _ = jax.jit(limit)(limit_params(limits), qpos, qvel)
        res["max_dev_float64"] = float(np.abs(np.asarray(qj) - qn).max())
        jax.config.update("jax_enable_x64", False)
        q32 = qpos.astype(np.float32).astype(np.float64)
        v32 = qvel.astype(np.float32).astype(np.float64)
        q32n, _, _ = h.numba_answers(limits, q32, v32)
        qj, _, _ = jax.jit(limit)(limit_params(limits), jnp.asarray(q32), jnp.asarray(v32))
        d32 = np.abs(np.asarray(qj, np.float64) - q32n).max(axis=1)
        res["max_dev_float32"] = float(d32.max())
        # where two candidates are equally near to float32 rounding, either may be taken
        res["float32_states_over_1e-5"] = int((d32 > 1e-5).sum())
        lines.append(f"max |JAX - numba| float64: {res['max_dev_float64']:.3g}")
        lines.append(
            f"max |JAX - numba| float32: {res['max_dev_float32']:.3g}"
            f" ({res['float32_states_over_1e-5']} states over 1e-5)"
        )
    emit(res, args.json, lines)


if __name__ == "__main__":
    main()
