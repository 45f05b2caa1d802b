"""The ``jointlimit`` command line.

User mistakes (bad options, unreadable or corrupt files, invalid values) print one line
to stderr and exit with status 2, without a traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from . import __version__
from .errors import SimulationFailure
from .files import json_ready
from .geometry.cone import TWIST_MODES, SwingCone
from .som.datasets import test_set, training_swings, uniform_cap_swings
from .som.evaluate import evaluate
from .som.fit import fit_cone_map
from .som.limiter import SOM_MODES, SOMLimiter
from .som.maps import MapFileError, default_map_path, load_map, save_map
from .som.network import UPDATES, SOMConfig, quantization_error, topographic_error
from .som.output import GEOMETRIC_VARIANTS, METHODS, WEIGHTINGS, OutputSpec

__all__ = ["main", "build_parser"]


class UserError(Exception):
    """A mistake in what the user asked for; reported without a traceback."""


# ------------------------------------------------------------------------------ helpers
class ProgressBar:
    """A one-line progress bar on stderr, drawn only when stderr is a terminal."""

    def __init__(self, label: str, stream=None, width: int = 30):
        self.stream = sys.stderr if stream is None else stream
        self.enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self.label, self.width, self.t0 = label, width, time.perf_counter()

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled:
            return
        filled = int(self.width * done / max(total, 1))
        bar = "#" * filled + "-" * (self.width - filled)
        dt = time.perf_counter() - self.t0
        self.stream.write(f"\r{self.label} [{bar}] {done}/{total} {dt:5.1f}s")
        if done >= total:
            self.stream.write("\n")
        self.stream.flush()


def _finite_float(lo: float | None = None, hi: float | None = None, *, open_lo: bool = False):
    def parse(s: str) -> float:
        try:
            v = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{s!r} is not a number") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"{s!r} is not finite")
        if lo is not None and (v < lo or (open_lo and v == lo)):
            raise argparse.ArgumentTypeError(f"{s} must be {'>' if open_lo else '>='} {lo}")
        if hi is not None and v > hi:
            raise argparse.ArgumentTypeError(f"{s} must be <= {hi}")
        return v

    return parse


def _int_at_least(lo: int):
    def parse(s: str) -> int:
        try:
            v = int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{s!r} is not an integer") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"{s} must be >= {lo}")
        return v

    return parse


def _load(path) -> object:
    try:
        return load_map(path)
    except MapFileError as exc:
        raise UserError(str(exc)) from None


def _map_path(arg) -> Path:
    return Path(arg) if arg is not None else default_map_path()


def _fmt(v) -> str:
    if isinstance(v, float):
        if math.isnan(v):
            return "-"
        if abs(v) < 1e-9:
            return "0"
        return f"{v:.3g}" if abs(v) < 1e-3 else f"{v:.4f}"
    return str(v)


def _table(rows: list[dict], columns: list[tuple[str, str]]) -> str:
    cells = [[title for _, title in columns]] + [
        [_fmt(r.get(k, "")) for k, _ in columns] for r in rows
    ]
    widths = [max(len(c[i]) for c in cells) for i in range(len(columns))]
    lines = [
        "  ".join(
            c.rjust(w) if j else c.ljust(w)
            for j, (c, w) in enumerate(zip(row, widths, strict=True))
        )
        for row in cells
    ]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


# ------------------------------------------------------------------------------ train
def _recorded_grid(frames: int, holdout: float) -> int:
    """Grid side for a recording: about 8 training frames per node, 4 to 25 a side.

    A 25x25 map on a few hundred frames puts a node on nearly every frame, so its
    calibrated threshold hugs the training frames and rejects new ones (on the CMU
    walking clip: 66% of held-out frames against 2.5% for 10x10).
    """
    n_train = max(1, round(frames * (1.0 - holdout)))
    return int(min(25, max(4, round((n_train / 8) ** 0.5))))


def cmd_train(args) -> int:
    cone = SwingCone(half_angle_deg=args.half_angle, twist=args.twist)
    if args.grid is None:
        args.grid = 25
        if args.from_file is not None:
            args.grid = _recorded_grid(len(_load_poses(args.from_file, args.joint)), args.holdout)
    config = SOMConfig(
        rows=args.grid,
        cols=args.grid,
        epochs=args.epochs,
        batch_size=args.batch_size,
        update=args.update,
        seed=args.seed,
        sigma0=args.sigma0,
        phi=args.phi,
    )
    if args.from_file is not None:
        return _train_recorded(args, config)
    t0 = time.perf_counter()
    som = fit_cone_map(
        cone,
        patterns=args.patterns,
        config=config,
        threshold_quantile=args.threshold_quantile,
        progress=ProgressBar("training"),
    )
    seconds = time.perf_counter() - t0
    save_map(som, args.output)
    data = training_swings(cone, args.patterns, seed=som.source["data_seed"])
    qe = quantization_error(som, data)
    te = topographic_error(som, data)
    print(
        f"trained {args.grid}x{args.grid} map on {args.patterns} swings "
        f"({cone.half_angle_deg:g}° cone) in {seconds:.2f} s (compile included): "
        f"quantization error {qe:.5f}, topographic error {te:.3f} -> {args.output}"
    )
    return 0


def _load_poses(path, joint):
    from .poses.recordings import PoseFileError, load_poses

    try:
        return load_poses(path, joint)
    except PoseFileError as exc:
        raise UserError(str(exc)) from None


def _train_recorded(args, config) -> int:
    from .poses.learn import fit_recorded_map

    poses = _load_poses(args.from_file, args.joint)
    t0 = time.perf_counter()
    som, rep = fit_recorded_map(
        poses,
        config=config,
        holdout=args.holdout,
        threshold_quantile=args.threshold_quantile,
        limb_axis=_floats(args.limb_axis, 3, "--limb-axis"),
        progress=ProgressBar("training"),
    )
    seconds = time.perf_counter() - t0
    save_map(som, args.output)
    held = (
        f"held-out {rep['holdout_frames']} frames: needless-correction rate "
        f"{rep['needless_correction_rate_holdout']:.3f}, quantization error "
        f"{rep['qe_holdout']:.5f}; "
        if rep["holdout_frames"]
        else ""
    )
    print(
        f"trained {args.grid}x{args.grid} map on {rep['train_frames']} recorded frames of "
        f"{poses.joint or args.from_file} in {seconds:.2f} s: {held}training quantization "
        f"error {rep['qe_train']:.5f} -> {args.output}"
    )
    return 0


# ----------------------------------------------------------------------------- poses
def cmd_poses(args) -> int:
    from .poses.assess import assess

    poses = _load_poses(args.file, args.joint)
    if (args.map is None) == (args.cone is None):
        raise UserError("give exactly one of --map MAP.npz or --cone DEG")
    if args.map is not None:
        som = _load(args.map)
        twist = "zero" if (som.source or {}).get("kind") == "recorded" else args.twist
        limiter = SOMLimiter(
            som,
            OutputSpec(args.method, args.nodes, geometric=args.variant),
            mode="bisect",
            twist=twist,
        )
        name = f"map {Path(args.map).name}"
    else:
        limiter = SwingCone(args.cone, twist=args.twist)
        name = f"{args.cone:g}° cone"
    rep = assess(
        limiter,
        poses,
        limb_axis=_floats(args.limb_axis, 3, "--limb-axis"),
        neutral=_floats(args.neutral, 4, "--neutral"),
    )
    out = {"file": str(args.file), "joint": poses.joint, "limiter": name, **rep.summary}
    if args.out is not None:
        out["files"] = _write_pose_outputs(Path(args.out), rep, poses, limiter, args)
    if args.json:
        print(json.dumps(json_ready(out), indent=2, allow_nan=False))
    else:
        s = rep.summary
        longest = (
            f"{s['longest_invalid_s']:.3f} s"
            if s["longest_invalid_s"] is not None
            else f"{s['longest_invalid_frames']} frames"
        )
        print(
            f"{args.file} ({poses.joint or 'poses'}), {s['n_poses']} poses against {name}: "
            f"{s['invalid_fraction']:.1%} invalid, violation max {s['violation_deg_max']:.2f}° "
            f"mean {s['violation_deg_mean']:.3f}°, longest invalid stretch {longest}"
        )
    return 0


def _write_pose_outputs(out: Path, rep, poses, limiter, args) -> list[str]:
    import csv
    import io

    from .files import atomic_output
    from .plot import plot_pose_report

    rows = rep.rows()
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    with atomic_output(out / "poses.csv", "w") as f:
        f.write(buf.getvalue())
    plot_pose_report(
        rep,
        poses,
        out,
        limb_axis=_floats(args.limb_axis, 3, "--limb-axis"),
        neutral=_floats(args.neutral, 4, "--neutral"),
        limiter=limiter,
    )
    return ["poses.csv", "violation.png", "directions.png"]


# --------------------------------------------------------------------------- evaluate
_EVAL_COLUMNS = [
    ("limiter", "limiter"),
    ("mse", "MSE"),
    ("mse_valid", "MSE valid"),
    ("mse_invalid", "MSE invalid"),
    ("angle_err_deg_mean", "err° mean"),
    ("angle_err_deg_p95", "err° p95"),
    ("angle_err_deg_mean_valid", "err° valid"),
    ("angle_err_deg_mean_invalid", "err° invalid"),
    ("needless_correction_rate", "needless"),
    ("residual_violation_deg_max", "residual° max"),
]


def _cone_of(som, args) -> SwingCone:
    cone = som.cone
    if args.half_angle is not None:
        cone = SwingCone(args.half_angle, twist=args.twist or (cone.twist if cone else "zero"))
    elif cone is None:
        raise UserError("this map does not describe its cone; pass --half-angle")
    elif args.twist is not None:
        cone = SwingCone(cone.half_angle_deg, cone.axis, twist=args.twist)
    return cone


def _specs(args) -> list[OutputSpec]:
    if args.method != "all":
        return [
            OutputSpec(args.method, args.nodes, weighting=args.weighting, geometric=args.variant)
        ]
    specs = [OutputSpec("discrete")]
    for n in (1, 2, 4):
        specs += [OutputSpec("average", n), OutputSpec("weighted", n)]
        specs += [OutputSpec("geometric", n, geometric=g) for g in GEOMETRIC_VARIANTS]
    return specs


def cmd_evaluate(args) -> int:
    path = _map_path(args.map)
    som = _load(path)
    cone = _cone_of(som, args)
    test = test_set(cone, args.test_patterns, seed=args.test_seed)
    rows = []
    if args.method in ("cone", "all"):
        rows.append({"limiter": "cone", **evaluate(cone, test)})
    if args.method != "cone":
        if args.mode != "target" and som.threshold is None:
            raise UserError(f"{path}: map has no calibrated threshold; use --mode target")
        for spec in _specs(args):
            lim = SOMLimiter(som, spec, mode=args.mode)
            name = spec.label if args.mode == "target" else f"{spec.label} ({args.mode})"
            rows.append(
                {
                    "limiter": name,
                    "method": spec.method,
                    "nodes": spec.n_nodes,
                    **evaluate(lim, test),
                }
            )
    meta = {
        "map": str(path),
        "cone_half_angle_deg": cone.half_angle_deg,
        "twist": cone.twist,
        "test_patterns": len(test),
        "mode": args.mode,
    }
    if args.json:
        out = {**meta, **rows[0]} if len(rows) == 1 else {**meta, "results": rows}
        print(json.dumps(json_ready(out), indent=2, allow_nan=False))
    else:
        print(
            f"{path} on {len(test)} test patterns ({test.valid.sum()} valid), "
            f"{cone.half_angle_deg:g}° half-angle cone, twist {cone.twist}, mode {args.mode}"
        )
        print(_table(rows, _EVAL_COLUMNS))
    return 0


# ------------------------------------------------------------------------------- plot
def cmd_plot(args) -> int:
    path = _map_path(args.map)
    som = _load(path)
    if som.cone is None and args.half_angle is None:
        return _plot_recorded(som, path, args)
    cone = _cone_of(som, args)
    from .plot import plot_map

    # Arrows from inputs a little outside the cone (and a few inside) to their corrections.
    rng = np.random.default_rng(args.seed)
    h = cone.half_angle
    n_out = (3 * args.arrows + 3) // 4
    inputs = (
        np.concatenate(
            [
                uniform_cap_swings(cone, n_out, 1.1 * h, min(1.8 * h, np.pi), rng),
                uniform_cap_swings(cone, args.arrows - n_out, 0.3 * h, 0.95 * h, rng),
            ]
        )
        if args.arrows
        else None
    )
    spec = OutputSpec(args.method, args.nodes, geometric=args.variant)
    limiter = SOMLimiter(som, spec, mode="target")
    plot_map(
        som,
        args.output,
        cone=cone,
        limiter=limiter,
        inputs=inputs,
        title=f"{path.name}: {som.rows}x{som.cols} map, {cone.half_angle_deg:g}° cone, "
        f"arrows: {spec.label} corrections",
    )
    print(f"wrote {args.output}")
    return 0


# ---------------------------------------------------------------- compare and simulate
def _headless_gl() -> None:
    """Use EGL for offscreen rendering where there is no display (before mujoco loads)."""
    if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
        os.environ["MUJOCO_GL"] = "egl"


def _names(arg: str | None, allowed, what: str) -> list[str]:
    if arg is None:
        return list(allowed)
    names = [s.strip() for s in arg.split(",") if s.strip()]
    unknown = [n for n in names if n not in allowed]
    if unknown or not names:
        raise UserError(f"unknown {what} {unknown or arg!r}; choose from {', '.join(allowed)}")
    return names


def cmd_compare(args) -> int:
    _headless_gl()
    from .experiments.compare import compare
    from .experiments.scenarios import DEFAULT_SCENARIOS, SCENARIOS
    from .experiments.setups import LIMITERS

    scenarios = (
        _names(args.scenarios, SCENARIOS, "scenario") if args.scenarios else list(DEFAULT_SCENARIOS)
    )
    limiters = _names(args.limiters, LIMITERS, "limiter")
    som = _load(args.map) if args.map else None
    res = compare(
        args.out,
        seeds=args.seeds,
        steps=args.steps,
        scenarios=scenarios,
        limiters=limiters,
        model=args.model,
        som=som,
        render=not args.no_render,
        progress=ProgressBar("simulating"),
    )
    print(res["table"])
    print(
        f"\n{len(res['summary'])} rows in {res['seconds']:.1f} s; wrote "
        f"{', '.join(res['files'])} to {args.out}"
    )
    return 0


def cmd_assist(args) -> int:
    """The assistive-dressing scenario on its own: none, the cone and a map."""
    _headless_gl()
    from .experiments.compare import compare

    som = _load(args.map) if args.map else None
    res = compare(
        args.out,
        seeds=args.seeds,
        steps=args.steps,
        scenarios=["assistive_dressing"],
        limiters=["none", "cone", "som_geometric"],
        model=args.model,
        som=som,
        render=not args.no_render,
        progress=ProgressBar("simulating"),
    )
    print(res["table"])
    print(f"wrote {', '.join(res['files'])} to {args.out}")
    return 0


def cmd_reproduce(args) -> int:
    from .experiments.reproduce import FULL, QUICK, reproduce, write_outputs

    preset = QUICK if args.quick else FULL
    if args.from_points is not None:
        from .experiments.reproduce import from_points

        if not Path(args.from_points).is_file():
            raise UserError(f"no such points file: {args.from_points}")
        res = from_points(Path(args.from_points))
    else:
        res = reproduce(preset, seeds=args.seeds, progress=ProgressBar("reproducing"))
    files = write_outputs(res, args.out)
    for c in res["claims"]:
        print(f"  {'holds ' if c['holds'] else 'fails '} {c['claim']}")
    took = f"in {res['seconds']:.1f} s" if math.isfinite(res["seconds"]) else "re-derived"
    print(f"{len(res['points'])} points {took}; wrote {', '.join(files)} to {args.out}")
    return 0


def _floats(s: str | None, n: int, what: str):
    if s is None:
        return None
    try:
        v = [float(x) for x in s.split(",")]
    except ValueError:
        raise UserError(f"{what} must be {n} comma-separated numbers; got {s!r}") from None
    if len(v) != n or not all(math.isfinite(x) for x in v):
        raise UserError(f"{what} must be {n} finite comma-separated numbers; got {s!r}")
    return np.array(v)


def cmd_simulate(args) -> int:
    _headless_gl()
    from .experiments.report import render_worst
    from .experiments.runner import METRICS, metrics, run
    from .experiments.scenarios import SCENARIOS
    from .experiments.setups import arm_model_path, build_setup

    if args.scenario not in SCENARIOS:
        raise UserError(f"unknown scenario {args.scenario!r}; choose from {', '.join(SCENARIOS)}")
    model = Path(args.model) if args.model else arm_model_path()
    som = None
    name = args.limiter
    if name not in ("none", "mujoco", "cone"):
        som = _load(Path(name))
        name = f"som_{args.method}"
    setup = build_setup(
        name,
        model,
        joints=args.joints,
        som=som,
        half_angle_deg=args.half_angle,
        nodes=args.nodes,
        variant=args.variant,
        limb_axis=_floats(args.limb_axis, 3, "--limb-axis"),
        neutral=_floats(args.neutral, 4, "--neutral"),
    )
    r = run(setup, args.scenario, seed=args.seed, steps=args.steps)
    res = {
        "model": str(model),
        "joints": setup.geometry.joint_names,
        "limiter": args.limiter,
        "scenario": args.scenario,
        "seed": args.seed,
        "steps": args.steps,
        "half_angle_deg": setup.cone.half_angle_deg,
        **metrics(r),
    }
    if args.log:
        from .poses.recordings import save_qpos_log

        qpos = np.array(r.qpos)
        for i, a in enumerate(setup.qadr):  # the governed joints in the original frames
            qpos[:, a : a + 4] = r.post[:, i]
        save_qpos_log(
            args.log,
            (np.arange(len(qpos)) + 1) * r.dt,
            qpos,
            {jl.joint: int(a) for jl, a in zip(setup.geometry.joints, setup.qadr, strict=True)},
            meta={
                "model": str(model),
                "limiter": args.limiter,
                "scenario": args.scenario,
                "limb_axis": {jl.joint: jl.limb_axis.tolist() for jl in setup.geometry.joints},
                "neutral": {jl.joint: jl.neutral.tolist() for jl in setup.geometry.joints},
            },
        )
        res["log"] = str(args.log)
    if args.render:
        if not render_worst([r], Path(args.render)):
            raise UserError("MuJoCo could not render here; set MUJOCO_GL=egl (or osmesa)")
        res["render"] = str(args.render)
    if args.json:
        print(json.dumps(json_ready(res), indent=2, allow_nan=False))
    else:
        print(
            f"{model.name}: {args.scenario} with limiter {args.limiter} on "
            f"{', '.join(res['joints'])} ({args.steps} steps, seed {args.seed}, "
            f"{res['half_angle_deg']:g}° cone)"
        )
        for k in METRICS:
            print(f"  {k:26s} {_fmt(res[k])}")
    if args.viewer:
        _replay(setup.model, r.qpos, r.dt)
    return 0


def _replay(model, qpos, dt) -> None:
    if not os.environ.get("DISPLAY") and sys.platform.startswith("linux"):
        raise UserError("--viewer needs a display (DISPLAY is not set)")
    import mujoco
    import mujoco.viewer

    data = mujoco.MjData(model)
    with mujoco.viewer.launch_passive(model, data) as viewer:
        for q in qpos:
            if not viewer.is_running():
                break
            data.qpos[:] = q
            mujoco.mj_forward(model, data)
            viewer.sync()
            time.sleep(dt)


def _plot_recorded(som, path: Path, args) -> int:
    """A map learned from recordings: the recorded limb directions, valid or not, over
    the map's nodes and their hull."""
    from .plot import plot_pose_directions
    from .poses.assess import assess

    src = som.source or {}
    data = args.data or src.get("file")
    if not data:
        raise UserError(f"{path}: the map does not name its recording; pass --data FILE")
    poses = _load_poses(data, args.joint or src.get("joint") or None)
    limiter = SOMLimiter(
        som, OutputSpec(args.method, args.nodes, geometric=args.variant), mode="bisect"
    )
    rep = assess(limiter, poses)
    plot_pose_directions(
        rep,
        poses,
        args.output,
        limiter=limiter,
        title=f"{path.name}: {poses.joint} recorded directions over the map",
    )
    print(f"wrote {args.output}")
    return 0


# ----------------------------------------------------------------------------- parser
def _add_cone_options(p, *, default_half_angle):
    p.add_argument(
        "--half-angle",
        type=_finite_float(0, 180, open_lo=True),
        default=default_half_angle,
        metavar="DEG",
        help="cone half-angle in degrees (the paper's 90° range read as the apex angle is 45)",
    )
    p.add_argument(
        "--twist",
        choices=TWIST_MODES,
        default="zero" if default_half_angle else None,
        help="twist held at zero (the paper's model) or free",
    )


def _add_output_options(p):
    p.add_argument(
        "--nodes",
        type=_int_at_least(0),
        default=2,
        help="runner-up nodes besides the winner (default 2)",
    )
    p.add_argument(
        "--variant",
        choices=GEOMETRIC_VARIANTS,
        default="topological",
        help="geometric interpolation variant (default topological)",
    )
    p.add_argument(
        "--weighting",
        choices=WEIGHTINGS,
        default="normalized",
        help="eq 7 weights normalised to sum to 1, or as printed",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jointlimit",
        description="Ball-joint limits learned with interpolated self-organising maps.",
    )
    parser.add_argument("--version", action="version", version=f"jointlimit {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser(
        "train",
        help="train a map on a swing cone and save it",
        description="Train a batch SOM on seeded swings of a cone "
        "(defaults: the paper's Table I) and save it as .npz.",
    )
    _add_cone_options(p, default_half_angle=45.0)
    p.add_argument(
        "--grid",
        type=_int_at_least(1),
        default=None,
        help="grid side (25; with --from: about 8 training frames per node)",
    )
    p.add_argument("--patterns", type=_int_at_least(1), default=1000, help="training swings (1000)")
    p.add_argument("--epochs", type=_int_at_least(1), default=1000, help="epochs (1000)")
    p.add_argument(
        "--batch-size",
        type=_int_at_least(1),
        default=512,
        help="batch size (512; used by --update minibatch)",
    )
    p.add_argument(
        "--update",
        choices=UPDATES,
        default="epoch",
        help="epoch: Lawrence et al.'s batch SOM (default); minibatch: each "
        "batch replaces the weights",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of weights and data (0)")
    p.add_argument(
        "--sigma0",
        type=_finite_float(0, open_lo=True),
        default=None,
        help="initial radius (default grid/2)",
    )
    p.add_argument(
        "--phi",
        type=_finite_float(0, open_lo=True),
        default=0.5,
        help="neighbourhood width constant (0.5)",
    )
    p.add_argument(
        "--threshold-quantile",
        type=_finite_float(0, 1, open_lo=True),
        default=1.0,
        help="quantile of training distances used as validity threshold (1.0)",
    )
    p.add_argument(
        "--from",
        dest="from_file",
        default=None,
        metavar="FILE",
        help="train on recorded orientations (.bvh, .csv, .npy, qpos log .npz) instead of a cone",
    )
    p.add_argument("--joint", default=None, help="the joint to read from FILE")
    p.add_argument(
        "--holdout",
        type=_finite_float(0, 0.95),
        default=0.2,
        help="fraction of the recording held out, as its last frames (0.2)",
    )
    p.add_argument(
        "--limb-axis",
        default=None,
        metavar="X,Y,Z",
        help="limb axis in the joint's frame (BVH: toward the first child)",
    )
    p.add_argument("-o", "--output", required=True, type=Path, metavar="MAP.npz")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser(
        "poses", help="judge recorded poses: valid or not, by how much, and the nearest valid pose"
    )
    p.add_argument("file", type=Path, metavar="FILE", help=".bvh, .csv, .npy or qpos log")
    p.add_argument("--map", default=None, metavar="MAP.npz", help="a map limiter")
    p.add_argument(
        "--cone",
        type=_finite_float(0, 180, open_lo=True),
        default=None,
        metavar="DEG",
        help="the analytic cone of this half-angle",
    )
    p.add_argument("--joint", default=None)
    p.add_argument(
        "--twist",
        choices=TWIST_MODES,
        default="free",
        help="free: limit the swing only (default); zero: the paper's model",
    )
    p.add_argument("--method", choices=METHODS, default="geometric")
    _add_output_options(p)
    p.add_argument("--limb-axis", default=None, metavar="X,Y,Z")
    p.add_argument("--neutral", default=None, metavar="W,X,Y,Z")
    p.add_argument("--json", action="store_true")
    p.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help="write poses.csv, violation.png and directions.png",
    )
    p.set_defaults(func=cmd_poses)

    p = sub.add_parser(
        "evaluate",
        help="score a map's corrections against the exact ideal",
        description="Score a map (default: the shipped one) on the balanced test set of its cone.",
    )
    p.add_argument("map", nargs="?", metavar="MAP.npz", help="map file (default: shipped map)")
    p.add_argument(
        "--method",
        choices=METHODS + ("cone", "all"),
        default="geometric",
        help="output method, 'cone' for the analytic limiter, 'all' for a "
        "comparison of every method",
    )
    _add_output_options(p)
    p.add_argument(
        "--mode",
        choices=SOM_MODES,
        default="target",
        help="target: the map's answer (the paper's usage); threshold/bisect: "
        "leave inputs within the calibrated threshold alone",
    )
    _add_cone_options(p, default_half_angle=None)
    p.add_argument("--test-patterns", type=_int_at_least(2), default=6000)
    p.add_argument("--test-seed", type=int, default=1)
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("plot", help="draw a map over its cone as a PNG")
    p.add_argument("map", nargs="?", metavar="MAP.npz", help="map file (default: shipped map)")
    p.add_argument("-o", "--output", required=True, type=Path, metavar="FILE.png")
    p.add_argument("--method", choices=METHODS, default="geometric")
    _add_output_options(p)
    _add_cone_options(p, default_half_angle=None)
    p.add_argument(
        "--arrows", type=_int_at_least(0), default=16, help="corrections drawn as arrows (16)"
    )
    p.add_argument(
        "--data",
        default=None,
        metavar="FILE",
        help="recording to draw with a map learned from one (default: its own)",
    )
    p.add_argument("--joint", default=None, help="joint of --data")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_plot)

    p = sub.add_parser(
        "compare",
        help="the main job: every limiter on every scenario",
        description="Run the default scenarios with every limiter on the "
        "shipped arm and map; print the table and write CSV, "
        "JSON, Markdown and PNG files.",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=Path("out/compare"),
        metavar="DIR",
        help="output folder (out/compare)",
    )
    p.add_argument("--seeds", type=_int_at_least(1), default=5, help="seeds per scenario (5)")
    p.add_argument(
        "--steps", type=_int_at_least(2), default=2000, help="steps per run (2000 = 4 s)"
    )
    p.add_argument("--scenarios", default=None, help="comma-separated (default: all four)")
    p.add_argument("--limiters", default=None, help="comma-separated (default: all)")
    p.add_argument("--model", default=None, metavar="FILE.xml", help="MJCF (default: the arm)")
    p.add_argument("--map", default=None, metavar="MAP.npz", help="map (default: shipped)")
    p.add_argument("--no-render", action="store_true", help="skip the rendered frames")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("simulate", help="one scenario with one limiter on any MJCF model")
    p.add_argument(
        "--model", default=None, metavar="FILE.xml", help="MJCF model (default: the shipped arm)"
    )
    p.add_argument("--joints", default="all", help="ball joints to govern: a,b or all")
    p.add_argument("--limiter", default="cone", metavar="none|mujoco|cone|MAP.npz")
    p.add_argument(
        "--half-angle",
        type=_finite_float(0, 180, open_lo=True),
        default=None,
        metavar="DEG",
        help="cone half-angle (default: the map's, 45)",
    )
    p.add_argument(
        "--method", choices=METHODS, default="geometric", help="output method of a map limiter"
    )
    _add_output_options(p)
    p.add_argument("--scenario", default="random_swings")
    p.add_argument("--steps", type=_int_at_least(2), default=2000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--limb-axis",
        default=None,
        metavar="X,Y,Z",
        help="limb axis in the child body's frame (default: toward its child)",
    )
    p.add_argument(
        "--neutral",
        default=None,
        metavar="W,X,Y,Z",
        help="joint orientation at the cone's centre (default: identity)",
    )
    p.add_argument("--json", action="store_true")
    p.add_argument("--render", default=None, metavar="FILE.png", help="render the worst pose")
    p.add_argument(
        "--log",
        default=None,
        metavar="FILE.npz",
        help="write the trajectory (time, qpos) for `jointlimit poses`",
    )
    p.add_argument("--viewer", action="store_true", help="replay in MuJoCo's passive viewer")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser(
        "assist",
        help="a robot dressing the arm: shoulder validity over the "
        "task with no limiter, the cone and a map",
    )
    p.add_argument("--out", type=Path, default=Path("out/assist"), metavar="DIR")
    p.add_argument("--seeds", type=_int_at_least(1), default=1)
    p.add_argument("--steps", type=_int_at_least(2), default=2000)
    p.add_argument("--model", default=None, metavar="FILE.xml")
    p.add_argument("--map", default=None, metavar="MAP.npz")
    p.add_argument("--no-render", action="store_true")
    p.set_defaults(func=cmd_assist)

    p = sub.add_parser(
        "reproduce",
        help="rerun the paper's Figure 2 and check its claims",
        description="Every sweep of Figure 2 (and the output-grid sweep) "
        "over seeds; writes CSV, claims.json, PNGs and a report.",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="fewer points and epochs (a smoke run of under a minute)",
    )
    p.add_argument("--out", type=Path, default=Path("out/reproduce"), metavar="DIR")
    p.add_argument(
        "--seeds", type=_int_at_least(1), default=None, help="seeds per point (5; --quick: 2)"
    )
    p.add_argument(
        "--from-points",
        default=None,
        metavar="points.csv",
        help="re-derive curves, claims and report from an earlier run's points",
    )
    p.set_defaults(func=cmd_reproduce)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (
        SimulationFailure,
        UserError,
        MapFileError,
        FileNotFoundError,
        IsADirectoryError,
        PermissionError,
        ValueError,
    ) as exc:
        print(f"jointlimit {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
