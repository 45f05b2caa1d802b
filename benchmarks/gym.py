"""The gymnasium wrapper's cost: Humanoid-v5 steps per second with and without it.

Both envs take the same seeded random actions (reset when an episode ends); the wrapped
one governs both shoulders (composite joints) with the cone of ``jointlimit simulate``
(45 deg, twist free) on the compiled engine. They run in alternating rounds after a
warm-up (which compiles the kernels), so a slow spell of the machine hits both alike.
``overhead`` is the wrapped step time over the plain one, minus 1 (target: <= 0.20).

    python benchmarks/gym.py [--steps 3000] [--repeats 5] [--json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import gymnasium as gym
import numpy as np
from _common import at_least_one

from jointlimit import SwingCone
from jointlimit.gym import JointLimitWrapper


def _loop(env, actions) -> tuple[float, int]:
    env.reset(seed=0)
    corrections = 0
    t0 = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, info = env.step(a)
        corrections += info.get("jointlimit", {}).get("corrections", 0)
        if terminated or truncated:
            env.reset()
    return (time.perf_counter() - t0) / len(actions), corrections


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    at_least_one(ap, args, "steps", "repeats")
    plain = gym.make("Humanoid-v5")
    wrapped = JointLimitWrapper(
        gym.make("Humanoid-v5"), SwingCone(45.0, twist="free"), joints="shoulders"
    )
    if wrapped.limits.engine != "numba":
        raise SystemExit("needs numba (the compiled engine)")
    rng = np.random.default_rng(0)
    space = plain.action_space
    actions = rng.uniform(space.low, space.high, size=(args.steps, space.shape[0]))
    _loop(plain, actions[:200])
    _loop(wrapped, actions[:200])  # compiles the kernels
    times = {"plain": [], "wrapped": []}
    corrections = 0
    for _ in range(args.repeats):
        times["plain"].append(_loop(plain, actions)[0])
        t, corrections = _loop(wrapped, actions)
        times["wrapped"].append(t)
    us = {k: 1e6 * statistics.median(v) for k, v in times.items()}
    res = {
        "us_per_step": us,
        "overhead": us["wrapped"] / us["plain"] - 1.0,
        "corrections_per_step": corrections / args.steps,
        "steps": args.steps,
        "repeats": args.repeats,
    }
    if args.json:
        print(json.dumps(res, indent=2))
        return
    print(
        f"Humanoid-v5: {us['plain']:.1f} us/step plain, {us['wrapped']:.1f} us/step wrapped "
        f"(overhead {100 * res['overhead']:.1f} %, {res['corrections_per_step']:.3f} "
        "corrections per step)"
    )


if __name__ == "__main__":
    main()
