"""Map training on a million-frame recording: one device against the patterns sharded.

Trains a Table I grid (``--rows`` x ``--cols``, epoch update) on ``--frames`` pure swings
of a 45 degree cone for ``--epochs`` epochs, three ways, each in its own process:

* ``train``: :func:`jointlimit.som.network.train` (one device);
* ``sharded-1``: :func:`jointlimit.som.sharded.train_sharded` over one device;
* ``sharded-D``: the same over ``--devices`` devices (on a CPU, host devices made with
  ``XLA_FLAGS=--xla_force_host_platform_device_count=D``; they share the machine's cores).

Each process trains twice: the first run (compile and run) is reported apart, the second
is timed. The weights of every variant are compared with ``train``'s.

    python benchmarks/sharded.py [--frames 1000000] [--epochs 10] [--devices 2] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
from _common import at_least_one


def child(args) -> None:
    import jax

    from jointlimit.geometry.cone import SwingCone
    from jointlimit.som import network
    from jointlimit.som.datasets import training_swings
    from jointlimit.som.sharded import train_sharded

    x = training_swings(SwingCone(45.0), args.frames, seed=0)
    cfg = network.SOMConfig(rows=args.rows, cols=args.cols, epochs=args.epochs)
    if args.variant == "train":
        run = lambda: network.train(x, cfg)  # noqa: E731
    else:
        run = lambda: train_sharded(x, cfg, devices=args.devices)  # noqa: E731
    t0 = time.perf_counter()
    run()
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    som = run()
    timed = time.perf_counter() - t0
    np.save(args.out, som.weights)
    print(
        json.dumps(
            {
                "devices": [str(d) for d in jax.devices()],
                "first_run_s": first,
                "run_s": timed,
                "qe_last_epoch": float(som.qe_history[-1]),
            }
        )
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=1_000_000)
    ap.add_argument("--epochs", type=int, default=10)
    ap.add_argument("--rows", type=int, default=25)
    ap.add_argument("--cols", type=int, default=25)
    ap.add_argument("--devices", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--variant", default="train", help=argparse.SUPPRESS)
    ap.add_argument("--out", default="", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    at_least_one(ap, args, "frames", "epochs", "rows", "cols", "devices")
    if args.child:
        child(args)
        return 0
    variants = [("train", 1), ("sharded-1", 1), (f"sharded-{args.devices}", args.devices)]
    result = {
        "benchmark": "sharded_training",
        "frames": args.frames,
        "epochs": args.epochs,
        "grid": [args.rows, args.cols],
        "cores": os.cpu_count(),
        "variants": {},
    }
    lines = [f"{args.frames} frames, {args.rows}x{args.cols} grid, {args.epochs} epochs"]
    ref = None
    with tempfile.TemporaryDirectory() as tmp:
        for name, d in variants:
            out = os.path.join(tmp, f"{name}.npy")
            env = dict(os.environ)
            if d > 1:
                flag = f"--xla_force_host_platform_device_count={d}"
                env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + flag).strip()
            cmd = [sys.executable, __file__, "--child", "--variant", name.split("-")[0]]
            cmd += ["--devices", str(d), "--out", out]
            for k in ("frames", "epochs", "rows", "cols"):
                cmd += [f"--{k}", str(getattr(args, k))]
            res = subprocess.run(cmd, env=env, capture_output=True, text=True)
            if res.returncode != 0:
                print(res.stderr[-2000:], file=sys.stderr)
                return 1
            entry = json.loads(res.stdout.strip().splitlines()[-1])
            w = np.load(out)
            ref = w if ref is None else ref
            entry["max_weight_diff_to_train"] = float(np.abs(w - ref).max())
            result["variants"][name] = entry
            lines.append(
                f"{name:10s} {entry['run_s']:7.2f} s (first run {entry['first_run_s']:.2f} s) "
                f"on {len(entry['devices'])} device(s); weights within "
                f"{entry['max_weight_diff_to_train']:.1e} of train"
            )
    base = result["variants"]["train"]["run_s"]
    for entry in result["variants"].values():
        entry["speedup_vs_train"] = base / entry["run_s"]
    lines.append(
        "speed-up over train: "
        + ", ".join(f"{k} x{v['speedup_vs_train']:.2f}" for k, v in result["variants"].items())
    )
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
