"""The ``jointlimit`` command line.

User mistakes (bad options, unreadable or corrupt files, invalid values, output paths
that cannot be written) print one line to stderr and exit with status 2, without a
traceback. Only the project's own errors (:class:`jointlimit.Error`), argparse's and
``OSError`` on a named path count as user mistakes: anything else is a bug and shows its
traceback (exit 1).

SIGINT exits with status 130 and SIGTERM with 143, each with one line on stderr and no
traceback; temporary files of unfinished outputs are removed, and outputs already in
place are left as they were (a multi-file output is renamed into place with the signals
held back, so it is never half replaced).

Option bounds are defined once, in :data:`BOUNDS`, and enforced while parsing; shared
option blocks are parent parsers (``_cone_options``, ``_method_options``, ...), and each
subcommand is added by one ``_add_<name>`` function listed in :data:`COMMANDS`.
"""

from __future__ import annotations

import argparse
import codecs
import contextlib
import json
import math
import os
import re
import signal
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from .errors import Error
from .files import (
    check_output,
    checked_input,
    inputs_guarded,
    json_ready,
    named,
    output_set,
    remove_pending,
)
from .geometry.cone import TWIST_MODES, SwingCone
from .geometry.swingtwist import MIN_SWING_DEG
from .som.datasets import test_set, training_swings, uniform_cap_swings
from .som.evaluate import evaluate
from .som.limiter import SOM_MODES, SOMLimiter
from .som.output import GEOMETRIC_VARIANTS, METHODS, WEIGHTINGS, OutputSpec
from .version import __version__

__all__ = ["main", "build_parser", "BOUNDS", "COMMANDS", "UserError"]


class UserError(Error):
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


# ------------------------------------------------------------------- option validators
def _finite_float(lo: float | None = None, hi: float | None = None, *, open_lo: bool = False):
    def parse(s: str) -> float:
        try:
            v = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{s!r} is not a number") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"{s!r} is not finite")
        if lo is not None and (v < lo or (open_lo and v == lo)):
            raise argparse.ArgumentTypeError(f"{s} must be {'>' if open_lo else '>='} {lo:g}")
        if hi is not None and v > hi:
            raise argparse.ArgumentTypeError(f"{s} must be <= {hi:g}")
        return v

    return parse


def _int_range(lo: int, hi: int):
    def parse(s: str) -> int:
        try:
            v = int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{s!r} is not an integer") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"{s} must be from {lo} to {hi}")
        return v

    return parse


def _vector(n: int, what: str):
    """``n`` finite comma-separated numbers whose length is at least 1e-9 and whose
    squared length is finite (so any normalisation of them is exact), as an array."""

    def parse(s: str) -> np.ndarray:
        try:
            v = [float(x) for x in s.split(",")]
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{s!r}: {what} must be {n} comma-separated numbers"
            ) from None
        if len(v) != n or not all(math.isfinite(x) for x in v):
            raise argparse.ArgumentTypeError(
                f"{s!r}: {what} must be {n} finite comma-separated numbers"
            )
        # normalisable as written: the squared length neither overflows nor vanishes
        length = math.sqrt(math.fsum(x * x for x in v))
        if not math.isfinite(length):
            raise argparse.ArgumentTypeError(
                f"{s!r}: {what} is too long to normalise (its squared length overflows); "
                "give smaller numbers (only its direction counts)"
            )
        if length < 1e-9:
            raise argparse.ArgumentTypeError(f"{s!r}: {what} must not be zero (length < 1e-9)")
        return np.array(v)

    return parse


def _path(s: str) -> Path:
    if not s.strip():
        raise argparse.ArgumentTypeError("empty path")
    if "\x00" in s:
        raise argparse.ArgumentTypeError("a path cannot hold a NUL character")
    return Path(s)


_SEED_MAX = 2**32 - 1

#: Every bounded option, by its destination: the validator argparse applies. Sizes are
#: capped where a larger value would only exhaust memory or time (a 100 x 100 map has
#: 10,000 nodes; a run keeps every step's state).
BOUNDS = {
    "grid": _int_range(2, 100),  # one node is no map (its weight is not an orientation)
    "patterns": _int_range(8, 200_000),  # fewer: no threshold or boundary worth the name
    # som.fit.MIN_BOUNDARY_SAMPLES (the default patch; som.fit loads JAX, so not imported)
    "boundary_samples": _int_range(64, 200_000),
    "boundary_patch": _int_range(4, 100_000),  # som.boundary.MAX_PATCH
    "boundary_margin": _finite_float(0, 10),
    # som.boundary.MIN_MARGIN_QUANTILE (som loads JAX, so not imported)
    "margin_quantile": _finite_float(0.5, 1),
    "core_share": _finite_float(0, 1),
    "epochs": _int_range(1, 100_000),
    "batch_size": _int_range(1, 200_000),
    "seed": _int_range(0, _SEED_MAX),
    "test_seed": _int_range(0, _SEED_MAX),
    "test_patterns": _int_range(2, 200_000),
    "arrows": _int_range(0, 10_000),
    "steps": _int_range(2, 1_000_000),
    "seeds": _int_range(1, 100),
    "nodes": _int_range(0, 64),
    "half_angle": _finite_float(0, 180, open_lo=True),
    "cone": _finite_float(0, 180, open_lo=True),
    "sigma0": _finite_float(1e-6, 1000),  # inside SOMConfig's ranges (float32 training)
    "phi": _finite_float(1e-6, 1000),
    "threshold_quantile": _finite_float(0, 1, open_lo=True),
    "holdout": _finite_float(0, 0.95),
    "limb_axis": _vector(3, "the limb axis"),
    "neutral": _vector(4, "the neutral orientation"),
    "path": _path,
}


def _opt(p, *flags, bound: str | None = None, **kw):
    """``p.add_argument`` with the validator of :data:`BOUNDS` named by ``bound``
    (default: the option's destination)."""
    dest = kw.get("dest") or flags[-1].lstrip("-").replace("-", "_")
    key = bound or dest
    if key in BOUNDS and "type" not in kw and "action" not in kw:
        kw["type"] = BOUNDS[key]
    return p.add_argument(*flags, **kw)


# --------------------------------------------------------------------------- utilities
# Modules that load JAX (training, saved maps) are imported where they are used, so that
# the signal handling of `main` is in place while they load.
def _input_file(path, what: str) -> Path:
    """``path`` if it names a regular file (a link to one counts); else a one-line
    :class:`UserError` saying what is there instead (:func:`files.checked_input`)."""
    return checked_input(path, what, named(UserError))


def _load(path) -> object:
    from .som.maps import load_map

    return load_map(_input_file(path, "map"))


def _map_path(arg) -> Path:
    from .som.maps import default_map_path

    return _input_file(arg, "map") if arg is not None else default_map_path()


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


def _load_poses(path, joint):
    from .poses.recordings import load_poses

    return load_poses(_input_file(path, "pose"), joint)


def _check_joint(path, joint: str | None) -> None:
    """``--joint`` only where the file can name joints: an ``.npy`` holds one joint's
    quaternions, and the name would be passed by without a word."""
    if joint is not None and Path(path).suffix.lower() == ".npy":
        raise UserError(
            f"--joint {joint}: {path} is an .npy array of one joint's quaternions, which "
            "names no joints; drop --joint"
        )


def _refuse_given(flags, why: str) -> None:
    """One :class:`UserError` naming every option of ``flags`` (``(flag, given)`` pairs)
    that was given, where each would be passed by without a word."""
    given = [flag for flag, on in flags if on]
    if given:
        raise UserError(f"{', '.join(given)}: {why}")


def _answer_changed(args) -> dict[str, tuple[str, bool]]:
    """``--nodes``, ``--variant`` and ``--weighting``, each as ``(flag with its value,
    set away from its default)``: what a map's answer reads and nothing else does."""
    return {
        "nodes": (f"--nodes {args.nodes}", args.nodes != 2),
        "variant": (f"--variant {args.variant}", args.variant != "topological"),
        "weighting": (f"--weighting {args.weighting}", args.weighting != "normalized"),
    }


def _refuse_map_answer(args, limiter: str) -> None:
    """Refuse ``--method``, ``--nodes``, ``--variant`` and ``--weighting`` set away from
    their defaults where ``limiter`` is no map (nothing would read them)."""
    _refuse_given(
        ((f"--method {args.method}", args.method != "geometric"), *_answer_changed(args).values()),
        f"only with a map, which answers by its nodes; {limiter} is none",
    )


def _refuse_big_grid(side: int | None, n: int, data: str, one: str, fix: str) -> None:
    """Refuse a ``--grid`` with more nodes than the ``n`` training ``data`` (nodes with
    no ``one`` of their own, and minutes of training); ``fix`` ends the advice."""
    if side is not None and side * side > n:
        raise UserError(
            f"--grid {side}: {side * side} nodes for {n} {data} leave nodes with no {one} "
            f"of their own (and train for minutes); give --grid at most "
            f"{max(math.isqrt(n), 2)}{fix}"
        )


def _model_path(arg) -> Path | None:
    """``--model``, checked to be a regular file (None: the shipped arm)."""
    return None if arg is None else _input_file(arg, "model")


def _output_spec(args, som=None, path=None) -> OutputSpec:
    """The map's answer that ``--method``, ``--nodes``, ``--variant`` and ``--weighting``
    ask for; a combination :class:`OutputSpec` refuses (``--nodes 9`` with the topological
    variant, which has 8 grid neighbours) is a :class:`UserError` naming the options, as
    is one set away from its default for a method that does not read it, and (given the
    map ``som`` read from ``path``) more runner-ups than the map has nodes besides the
    winner."""
    changed = _answer_changed(args)
    unread = {  # the options this method does not read
        "nodes": args.method == "discrete",
        "variant": args.method != "geometric",
        "weighting": args.method != "weighted",
    }
    _refuse_given(
        tuple((flag, on and unread[k]) for k, (flag, on) in changed.items()),
        f"not with --method {args.method}, which does not use it (the winner alone answers "
        "discrete; the variant is geometric's, the weighting weighted's)",
    )
    try:
        spec = OutputSpec(args.method, args.nodes, weighting=args.weighting, geometric=args.variant)
    except ValueError as exc:
        raise UserError(
            f"--method {args.method} --nodes {args.nodes} --variant {args.variant}: {exc}"
        ) from None
    n = 0 if som is None else len(som.weights)
    if som is not None and spec.method != "discrete" and spec.n_nodes >= n:
        raise UserError(
            f"--nodes {spec.n_nodes}: {path} has only {n} nodes, the "
            f"winner and at most {n - 1} runner-ups; give --nodes {n - 1} or fewer"
        )
    return spec


# ------------------------------------------------------------------------------ train
def cmd_train(args) -> int:
    from .som.fit import fit_cone_map
    from .som.maps import save_map
    from .som.network import SOMConfig, quantization_error, topographic_error

    check_output(args.output, (".npz",))
    if args.from_file is None and args.limb_axis is not None:
        raise UserError("--limb-axis: only with --from (a cone map is trained about its cone)")
    if args.from_file is None and args.joint is not None:
        raise UserError("--joint: only with --from (it picks the joint read from the file)")
    if args.from_file is None:
        _refuse_given(
            _boundary_fit_given(args),
            "only with --from (a cone map's boundary has the fixed --boundary-margin)",
        )
        _refuse_given(
            (("--holdout", args.holdout is not None),),
            "only with --from (a cone map is measured on fresh swings, not held-out frames)",
        )
    if args.update != "minibatch":
        _refuse_given(
            (("--batch-size", args.batch_size is not None),),
            f"only with --update minibatch (--update {args.update} takes every pattern at once)",
        )
    args.holdout = 0.2 if args.holdout is None else args.holdout
    if args.from_file is not None:
        _refuse_given(
            (
                ("--half-angle", args.half_angle is not None),
                ("--twist", args.twist is not None),
                ("--patterns", args.patterns is not None),
            ),
            "only for a cone map (with --from the map learns the recording's own range)",
        )
    args.half_angle = _TRAIN_HALF_ANGLE if args.half_angle is None else args.half_angle
    args.twist = "zero" if args.twist is None else args.twist
    args.patterns = _TRAIN_PATTERNS if args.patterns is None else args.patterns
    cone = SwingCone(half_angle_deg=args.half_angle, twist=args.twist)
    fields = dict(
        epochs=args.epochs,
        update=args.update,
        seed=args.seed,
        sigma0=args.sigma0,
        phi=args.phi,
    )
    if args.batch_size is not None:
        fields.update(batch_size=args.batch_size)
    if args.grid is not None:
        fields.update(rows=args.grid, cols=args.grid)
    if args.from_file is not None:
        if (
            args.boundary_samples is not None
            or args.boundary_margin is not None
            or args.boundary_patch is not None
        ):
            raise UserError(
                "--boundary-samples, --boundary-patch, --boundary-margin: only for a cone "
                "map (with --from the boundary is fitted to the recording and its margin "
                "calibrated on it)"
            )
        return _train_recorded(args, fields)
    if args.boundary_patch is not None and args.boundary_samples is None:
        raise UserError("--boundary-patch needs --boundary-samples (the samples it counts)")
    if args.boundary_patch is not None and args.boundary_patch > args.boundary_samples:
        raise UserError(
            f"--boundary-patch {args.boundary_patch} is more than the "
            f"--boundary-samples {args.boundary_samples} it takes its patches from"
        )
    fields.setdefault("rows", 25)
    fields.setdefault("cols", 25)
    config = SOMConfig(**fields)
    t0 = time.perf_counter()
    som = fit_cone_map(
        cone,
        patterns=args.patterns,
        config=config,
        threshold_quantile=args.threshold_quantile,
        margin_deg=0.3 if args.boundary_margin is None else args.boundary_margin,
        boundary_samples=args.boundary_samples,
        boundary_patch=args.boundary_patch,
        progress=ProgressBar("training"),
    )
    seconds = time.perf_counter() - t0
    save_map(som, args.output)
    data = training_swings(cone, args.patterns, seed=som.source["data_seed"])
    qe = quantization_error(som, data)
    te = topographic_error(som, data)
    print(
        f"trained {som.rows}x{som.cols} map on {args.patterns} swings "
        f"({cone.half_angle_deg:g}° cone) in {seconds:.2f} s (compile included): "
        f"quantization error {qe:.5f}, topographic error {te:.3f} -> {args.output}"
    )
    return 0


def _train_recorded(args, fields: dict) -> int:
    from .poses.learn import BOUNDARY_MIN_FRAMES, fit_recorded_map, training_frames
    from .som.maps import save_map

    _check_joint(args.from_file, args.joint)
    poses = _load_poses(args.from_file, args.joint)
    n_train = training_frames(len(poses), args.holdout)
    _refuse_big_grid(
        fields.get("rows"),
        n_train,
        f"training frames of {args.from_file}",
        "frame",
        ", or leave it out (about 8 frames a node)",
    )
    if n_train < BOUNDARY_MIN_FRAMES:  # no boundary: they would go unused
        _refuse_given(
            _boundary_fit_given(args),
            f"{args.from_file} leaves {n_train} training frames with --holdout "
            f"{args.holdout:g}, fewer than the {BOUNDARY_MIN_FRAMES} that get a learned "
            "boundary (which they calibrate); drop them, or lower --holdout",
        )
    t0 = time.perf_counter()
    som, rep = fit_recorded_map(
        poses,
        config=fields,
        holdout=args.holdout,
        threshold_quantile=args.threshold_quantile,
        limb_axis=args.limb_axis,
        margin_quantile=args.margin_quantile,
        core_share=args.core_share,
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
        f"trained {som.rows}x{som.cols} map on {rep['train_frames']} recorded frames of "
        f"{poses.joint or args.from_file} in {seconds:.2f} s: {held}training quantization "
        f"error {rep['qe_train']:.5f} -> {args.output}"
    )
    if not rep["boundary"]:
        why = rep["no_boundary_because"]
        print(f"no learned boundary ({why}): judged by its distance threshold")
    return 0


# ----------------------------------------------------------------------------- poses
def _degree_pair(what: str, lo: float, hi: float):
    """Two finite comma-separated degrees within ``[lo, hi]``."""

    def parse(s: str) -> tuple[float, float]:
        try:
            v = [float(x) for x in s.split(",")]
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{s!r}: {what} must be two comma-separated numbers (degrees)"
            ) from None
        if len(v) != 2 or not all(math.isfinite(x) and lo <= x <= hi for x in v):
            raise argparse.ArgumentTypeError(
                f"{s!r}: {what} must be two comma-separated degrees in [{lo:g}, {hi:g}]"
            )
        return v[0], v[1]

    return parse


def _add_swingtwist_options(p, *, fit: bool) -> None:
    p.add_argument(
        "--swing",
        type=_degree_pair("--swing", MIN_SWING_DEG, 180.0),
        default=None,
        metavar="DEG,DEG",
        help="swingtwist: half-angles about the two swing axes (default: the cone's)",
    )
    p.add_argument(
        "--twist-range",
        type=_degree_pair("--twist-range", -180.0, 180.0),
        default=None,
        metavar="LO,HI",
        help="swingtwist: twist range about the limb, degrees (default: -180,180); "
        "write a negative LO as --twist-range=-30,45",
    )
    if fit:
        p.add_argument(
            "--fit",
            action="store_true",
            help="swingtwist: fit the smallest limit holding 99%% of the file's poses",
        )


def _check_swingtwist_options(args, *, fit_allowed: bool) -> None:
    """The swing-twist options only with ``--limiter swingtwist``, and sound."""
    limiter = getattr(args, "limiter", None)
    is_st = limiter == "swingtwist"
    given = [f for f, v in (("--swing", args.swing), ("--twist-range", args.twist_range)) if v]
    if fit_allowed and getattr(args, "fit", False):
        given.append("--fit")
    if given and not is_st:
        raise UserError(f"{', '.join(given)}: only with --limiter swingtwist")
    if fit_allowed and limiter is not None and not is_st:
        raise UserError(f"poses --limiter takes swingtwist only; got {limiter!r}")
    if args.swing is not None and not all(v >= MIN_SWING_DEG for v in args.swing):
        raise UserError(
            f"--swing half-angles must be in [{MIN_SWING_DEG:g}, 180]; got {args.swing}"
        )
    if args.twist_range is not None and args.twist_range[0] > args.twist_range[1]:
        raise UserError(f"--twist-range must have LO <= HI; got {args.twist_range}")
    if getattr(args, "fit", False) and (args.swing or args.twist_range):
        raise UserError(
            "--fit chooses the swing and twist range itself; drop --swing/--twist-range"
        )


def _swingtwist_name(lim) -> str:
    a, b = lim.swing_deg
    lo, hi = lim.twist_deg
    return f"swing-twist limit {a:.3g}°x{b:.3g}°, twist [{lo:.3g}°, {hi:.3g}°]"


def _pose_swingtwist(args, poses):
    """The swing-twist limiter of ``poses --limiter swingtwist`` (fitted with ``--fit``),
    about the poses' limb axis."""
    from .geometry import quaternion as quat
    from .geometry.swingtwist import SwingTwistLimit, fit_swingtwist

    axis = args.limb_axis if args.limb_axis is not None else poses.limb_axis
    axis = (0.0, 0.0, 1.0) if axis is None else tuple(float(v) for v in axis)
    if args.fit:
        neutral = args.neutral if args.neutral is not None else poses.neutral
        q = poses.quats
        if neutral is not None:  # into the limiter's frame: q' = neutral* q
            q = quat.multiply(quat.conjugate(quat.normalize(neutral)), q)
        return fit_swingtwist(q, coverage=0.99, axis=axis)
    swing = args.swing if args.swing is not None else (45.0, 45.0)
    twist = args.twist_range if args.twist_range is not None else (-180.0, 180.0)
    return SwingTwistLimit(swing, twist, axis=axis)


def cmd_poses(args) -> int:
    from .geometry import quaternion as quat
    from .poses.assess import assess
    from .som.limiter import limiter_axis

    _check_swingtwist_options(args, fit_allowed=True)
    chosen = [args.map is not None, args.cone is not None, args.limiter is not None]
    if sum(chosen) != 1:
        raise UserError("give exactly one of --map MAP.npz, --cone DEG or --limiter swingtwist")
    if args.map is None:
        _refuse_map_answer(args, "--cone" if args.cone is not None else "--limiter swingtwist")
    if args.out is not None:
        for name in _POSE_OUTPUTS:
            check_output(args.out / name)
    if args.limiter is not None and args.twist is not None:
        raise UserError(
            f"--twist {args.twist}: not with --limiter swingtwist, which limits the twist "
            "to --twist-range"
        )
    _check_joint(args.file, args.joint)
    poses = _load_poses(args.file, args.joint)
    recorded = False  # a map learned from a recording
    if args.map is not None:
        som = _judging_map(args.map, "--map")
        twist = args.twist or "free"
        recorded = (som.source or {}).get("kind") == "recorded"
        if recorded:
            if args.twist == "free":  # it would be passed by without a word
                raise UserError(
                    f"--twist free: {args.map} was learned from a recording, twist and "
                    "all, and judges whole orientations (--twist zero)"
                )
            twist = "zero"
        limiter = SOMLimiter(
            som,
            _output_spec(args, som, args.map),
            mode="bisect",
            twist=twist,
            onto="core",  # the suggested pose inside what the samples support
        )
        name = f"map {Path(args.map).name}"
    elif args.limiter is not None:
        limiter = _pose_swingtwist(args, poses)
        name = _swingtwist_name(limiter)
    else:
        limiter = SwingCone(args.cone, twist=args.twist or "free")
        name = f"{args.cone:g}° cone"
    limb_axis, neutral = args.limb_axis, args.neutral
    if recorded:
        # it learned the recording's orientations as they are, in the joint's own frame:
        # it judges them there (a file's neutral would turn them away from what it learned)
        if limb_axis is not None or neutral is not None:
            raise UserError(
                f"--limb-axis/--neutral: {args.map} was learned from a recording and judges "
                "poses in the joint's own frame, as it learned them"
            )
        limb_axis, neutral = limiter_axis(limiter), quat.identity()
    rep = assess(limiter, poses, limb_axis=limb_axis, neutral=neutral)
    out = {"file": str(args.file), "joint": poses.joint, "limiter": name, **rep.summary}
    if args.out is not None:
        with output_set():
            out["files"] = _write_pose_outputs(args.out, rep, poses, limiter, args)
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


_POSE_OUTPUTS = ("poses.csv", "violation.png", "directions.png")


def _write_pose_outputs(out: Path, rep, poses, limiter, args) -> list[str]:
    """``poses.csv`` and the two PNGs; the caller commits them together."""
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
        rep, poses, out, limb_axis=args.limb_axis, neutral=args.neutral, limiter=limiter
    )
    return list(_POSE_OUTPUTS)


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


def _cone_of(som, args, path) -> SwingCone:
    cone = som.cone
    if args.half_angle is not None:
        cone = SwingCone(args.half_angle, twist=args.twist or (cone.twist if cone else "zero"))
    elif cone is None:
        raise UserError(f"{path}: the map does not describe its cone; pass --half-angle")
    elif args.twist is not None:
        cone = SwingCone(cone.half_angle_deg, cone.axis, twist=args.twist)
    return cone


def _specs(args) -> list[OutputSpec]:
    if args.method != "all":
        return [_output_spec(args)]
    specs = [OutputSpec("discrete")]
    for n in (1, 2, 4):
        specs += [OutputSpec("average", n), OutputSpec("weighted", n)]
        specs += [OutputSpec("geometric", n, geometric=g) for g in GEOMETRIC_VARIANTS]
    return specs


def cmd_evaluate(args) -> int:
    if args.method in ("cone", "all"):  # the cone has no nodes; 'all' takes its own set
        _refuse_given(
            (
                *_answer_changed(args).values(),
                (f"--mode {args.mode}", args.method == "cone" and args.mode != "target"),
            ),
            f"not with --method {args.method}, "
            + (
                "the analytic cone (no map answers)"
                if args.method == "cone"
                else "which compares its own set of methods, nodes and variants"
            ),
        )
    specs = _specs(args) if args.method != "cone" else []  # refused before any work
    path = _map_path(args.map)
    som = _load(path)
    if args.method not in ("cone", "all"):
        _output_spec(args, som, path)  # the runner-ups the map has, before the tests
    cone = _cone_of(som, args, path)
    test = test_set(cone, args.test_patterns, seed=args.test_seed)
    rows = []
    if args.method in ("cone", "all"):
        rows.append({"limiter": "cone", **evaluate(cone, test)})
    if args.method != "cone":
        if args.mode != "target" and som.threshold is None and som.boundary is None:
            raise UserError(
                f"{path}: map has neither a calibrated threshold nor a learned boundary; "
                "use --mode target"
            )
        if args.method == "all":  # its set, less the outputs that need more nodes
            specs = [s for s in specs if s.method == "discrete" or s.n_nodes < len(som.weights)]
        for spec in specs:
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
#: Picture formats ``plot -o`` writes (the format follows the suffix).
PLOT_SUFFIXES = (".png", ".pdf", ".svg")


def cmd_plot(args) -> int:
    check_output(args.output, PLOT_SUFFIXES)
    path = _map_path(args.map)
    som = _load(path)
    if som.cone is None and args.half_angle is None:
        return _plot_recorded(som, path, args)
    given = [f for f, v in (("--data", args.data), ("--joint", args.joint)) if v is not None]
    if given:
        raise UserError(
            f"{', '.join(given)}: only for a map learned from a recording; {path} is "
            "drawn over its cone"
        )
    cone = _cone_of(som, args, path)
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
    spec = _output_spec(args, som, path)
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


def _plot_recorded(som, path: Path, args) -> int:
    """A map learned from recordings: the recorded limb directions, valid or not, over
    the map's nodes and their hull."""
    from .plot import plot_pose_directions
    from .poses.assess import assess

    src = som.source or {}
    data = args.data or src.get("file")
    if not data:
        raise UserError(f"{path}: the map does not name its recording; pass --data FILE")
    from_map = args.data is None  # the map's own record of its file
    if from_map and not Path(data).exists():
        raise UserError(
            f"{path}: the recording it was learned from, {data}, is not there (the path "
            "is as given to train, from the folder it ran in); pass --data FILE"
        )
    _check_joint(data, args.joint)
    poses = _load_poses(data, args.joint or src.get("joint") or None)
    kept = src.get("file_sha256")
    same_joint = args.joint is None or args.joint == src.get("joint")
    if from_map and same_joint and isinstance(kept, str) and poses.digest != kept:
        raise UserError(
            f"{path}: {data} no longer holds the frames the map was learned from (another "
            "file at that path, or the file changed); pass --data FILE to draw it anyway"
        )
    limiter = SOMLimiter(som, _output_spec(args, som, path), mode="bisect")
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


# ---------------------------------------------------------------- compare and simulate
def _headless_gl() -> None:
    """Use EGL for offscreen rendering where ``MUJOCO_GL`` is unset and there is no
    display (neither X11's ``DISPLAY`` nor ``WAYLAND_DISPLAY``). MuJoCo reads the
    variable when it is first imported, so :func:`main` calls this before any command
    runs."""
    if sys.platform.startswith("linux") and "MUJOCO_GL" not in os.environ:
        if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            os.environ["MUJOCO_GL"] = "egl"


def _gl_hint() -> str:
    """What to try for rendering: the headless back ends other than the one set."""
    gl = (os.environ.get("MUJOCO_GL") or "").strip().lower()
    others = [b for b in ("egl", "osmesa") if b != gl]
    return "try " + " or ".join(f"MUJOCO_GL={b}" for b in others)


def _gl_refused(exc: RuntimeError) -> str | None:
    """The line for MuJoCo's refusal of ``MUJOCO_GL`` (raised by ``import mujoco``,
    whichever command first imports it), or None for another error."""
    if "MUJOCO_GL" not in str(exc):
        return None
    gl = os.environ.get("MUJOCO_GL", "")
    return f"MuJoCo does not accept MUJOCO_GL={gl!r} ({exc}); unset it, or {_gl_hint()}"


def _names(arg: str | None, allowed, what: str) -> list[str]:
    if arg is None:
        return list(allowed)
    names = [s.strip() for s in arg.split(",")]
    if not any(names):
        raise UserError(f"no {what} named in {arg!r}; choose from {', '.join(allowed)}")
    if not all(names):
        raise UserError(f"{arg!r}: an empty {what} name between commas")
    unknown = [n for n in names if n not in allowed]
    if unknown:
        raise UserError(f"unknown {what} {unknown or arg!r}; choose from {', '.join(allowed)}")
    return names  # (a name given twice: compare refuses it)


@contextlib.contextmanager
def _no_hand_said(model, advice: str):
    """A model the assistive-dressing scenario cannot pull (``NoHandError``), named, with
    what the command can do instead (``advice``; "" for none)."""
    from .experiments.scenarios import NoHandError
    from .experiments.setups import arm_model_path

    try:
        yield
    except NoHandError as exc:
        where = _model_path(model) or arm_model_path()
        raise UserError(f"{where}: {exc}{', ' + advice if advice else ''}") from None


def _run_comparison(
    args, *, scenarios, limiters, defaulted=False, advice="or leave the scenario out (--scenarios)"
) -> dict:
    """``compare`` into ``args.out``, every file committed together at the end
    (``advice``: what to do for a model the dressing scenario cannot pull)."""
    from .experiments.compare import OUTPUTS, RENDERED, compare

    names = OUTPUTS + (() if args.no_render else (RENDERED,))
    for name in names:  # each before the runs, which would be wasted
        check_output(args.out / name)
    som = _judging_map(args.map, "--map") if args.map else None
    if som is not None and som.cone is None:  # the runs' metrics are against a cone
        raise UserError(
            f"--map {args.map}: the map describes no swing cone (it was learned from "
            "orientations, not trained on a cone), and the comparison measures every "
            "limiter against the map's cone; judge it with jointlimit poses --map, or give "
            "a map trained on a cone (jointlimit train --half-angle DEG)"
        )
    with output_set(), _no_hand_said(args.model, advice):
        return compare(
            args.out,
            seeds=args.seeds,
            steps=args.steps,
            scenarios=scenarios,
            limiters=limiters,
            model=_model_path(args.model),
            joints=getattr(args, "joints", "all"),
            som=som,
            render=not args.no_render,
            skip_inapplicable=defaulted,
            progress=ProgressBar("simulating"),
        )


def cmd_compare(args) -> int:
    from .experiments.scenarios import DEFAULT_SCENARIOS, SCENARIOS
    from .experiments.setups import LIMITERS

    scenarios = (
        _names(args.scenarios, SCENARIOS, "scenario")
        if args.scenarios is not None
        else list(DEFAULT_SCENARIOS)
    )
    # swingtwist is asked for by name: by default it is the cone again
    default = [n for n in LIMITERS if n != "swingtwist"]
    limiters = _names(args.limiters, LIMITERS, "limiter") if args.limiters is not None else default
    res = _run_comparison(
        args, scenarios=scenarios, limiters=limiters, defaulted=args.limiters is None
    )
    print(res["table"])
    if res["skipped"]:
        print(f"left out (nothing to limit on these joints): {', '.join(res['skipped'])}")
    print(
        f"\n{len(res['summary'])} rows in {res['seconds']:.1f} s; wrote "
        f"{', '.join(res['files'])} to {args.out}{_unrendered(args, res)}"
    )
    return 0


def _unrendered(args, res) -> str:
    """What the summary line says where the worst poses were asked for but not drawn."""
    if args.no_render or "worst_poses.png" in res["files"]:
        return ""
    gl = os.environ.get("MUJOCO_GL") or "glfw"
    return f" (no worst_poses.png: MuJoCo cannot render here with MUJOCO_GL={gl})"


def cmd_assist(args) -> int:
    """The assistive-dressing scenario on its own: none, the cone and a map."""
    if args.model is not None:
        import mujoco

        from .experiments.setups import load_spec

        path = _model_path(args.model)
        spec = load_spec(path)
        if not any(j.type == mujoco.mjtJoint.mjJNT_BALL for j in spec.joints):
            raise UserError(
                f"{path}: assist limits the model's ball joints (the shoulder), and it has "
                "none; for a shoulder built from hinges run jointlimit compare --model "
                f"{path} --joints HINGE+HINGE (or shoulders) --scenarios assistive_dressing"
            )
    res = _run_comparison(
        args,
        scenarios=["assistive_dressing"],
        limiters=["none", "cone", "som_geometric"],
        advice="",  # the one scenario assist runs
    )
    print(res["table"])
    print(f"wrote {', '.join(res['files'])} to {args.out}{_unrendered(args, res)}")
    return 0


def cmd_reproduce(args) -> int:
    from .experiments.reproduce import FULL, QUICK, reproduce, write_outputs

    check_output(args.out / "points.csv")
    preset = QUICK if args.quick else FULL
    if args.from_points is not None:
        from .experiments.reproduce import from_points

        given = [o for o, v in (("--quick", args.quick), ("--seeds", args.seeds)) if v]
        if given:  # (they choose a training run; the points' run has been made)
            raise UserError(
                f"{' and '.join(given)} with --from-points: the points are re-derived as "
                "they were made, without training; drop them"
            )

        res = from_points(_input_file(args.from_points, "points"))
    else:
        res = reproduce(preset, seeds=args.seeds, progress=ProgressBar("reproducing"))
    with output_set():
        files = write_outputs(res, args.out)
    for c in res["claims"]:
        word = {None: "no data", True: "holds", False: "fails"}[c["holds"]]
        print(f"  {word:7s} {c['claim']}")
    took = f"in {res['seconds']:.1f} s" if math.isfinite(res["seconds"]) else "re-derived"
    print(f"{len(res['points'])} points {took}; wrote {', '.join(files)} to {args.out}")
    return 0


#: ``--joints``: ball joints and composite joints (hinges joined by ``+``).
JOINTS_HELP = (
    "joints to govern, comma-separated: ball joints, composite joints as 2-3 hinges "
    "joined by + (right_shoulder1+right_shoulder2), 'shoulders' (each shoulder group "
    "found by name and structure), or all (every ball joint; default)"
)


def _joints_arg(s: str) -> str:
    """``--joints``: comma-separated names, each a joint or 2-3 hinges joined by ``+``,
    none of them empty."""
    items = [item.strip() for item in s.split(",")]
    if not any(items):
        raise argparse.ArgumentTypeError(f"{s!r} names no joint")
    for item in items:
        if not item:
            raise argparse.ArgumentTypeError(f"{s!r}: an empty name between commas")
        if "+" in item and not all(h.strip() for h in item.split("+")):
            raise argparse.ArgumentTypeError(
                f"{item!r}: a composite joint is 2-3 hinge names joined by +, "
                "none of them empty (right_shoulder1+right_shoulder2)"
            )
    return s


#: ``simulate --limiter`` names that are not map files.
SIMULATE_LIMITERS = ("none", "mujoco", "cone", "swingtwist")


def cmd_simulate(args) -> int:
    from .experiments.report import render_worst
    from .experiments.runner import METRICS, metrics, run
    from .experiments.scenarios import SCENARIOS
    from .experiments.setups import arm_model_path, build_setup

    if args.scenario not in SCENARIOS:
        raise UserError(f"unknown scenario {args.scenario!r}; choose from {', '.join(SCENARIOS)}")
    if args.viewer:
        _check_display()  # before the run, which would be wasted
    if args.log is not None:
        check_output(args.log, (".npz",))
    if args.render is not None:
        check_output(args.render, (".png",))
        from .experiments.report import render_problem

        problem = render_problem()  # before the run, which would be wasted
        if problem is not None:
            raise UserError(f"--render: {problem}; {_gl_hint()}")
    model = _model_path(args.model) or arm_model_path()
    _check_swingtwist_options(args, fit_allowed=False)
    som = None
    name = args.limiter
    if not name.strip():
        raise UserError(f"--limiter: empty; give {', '.join(SIMULATE_LIMITERS)} or a MAP.npz")
    if name in SIMULATE_LIMITERS:
        _refuse_map_answer(args, f"--limiter {name}")
    if name not in SIMULATE_LIMITERS:
        som = _judging_map(name, "--limiter")
        if som.cone is None and args.half_angle is None:  # the run's metrics need a cone
            raise UserError(
                f"--limiter {name}: the map describes no swing cone (it was learned from "
                "orientations, not trained on a cone), and simulate measures the violation "
                "against a cone; give the cone to measure against (--half-angle DEG), and to "
                "judge the run by the map, add --log FILE.npz and run jointlimit poses "
                f"FILE.npz --map {name}"
            )
        if args.weighting != "normalized":
            raise UserError(
                f"--weighting {args.weighting}: a simulated map limiter weighs its nodes "
                "normalized (evaluate compares the weightings)"
            )
        _output_spec(args, som, name)  # a combination it refuses, before the model is built
        name = f"som_{args.method}"
    setup = build_setup(
        name,
        model,
        joints=args.joints,
        som=som,
        half_angle_deg=args.half_angle,
        nodes=args.nodes,
        variant=args.variant,
        limb_axis=args.limb_axis,
        neutral=args.neutral,
        swing_deg=args.swing,
        twist_range_deg=args.twist_range,
    )
    if args.log and setup.composites:
        raise UserError(
            "--log records ball joints; composite joints "
            f"({', '.join(cj.name for cj in setup.composites)}) are not logged yet"
        )
    with _no_hand_said(args.model, "or run another --scenario"):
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
    if args.limiter == "swingtwist":
        st = (setup.limits.joints or setup.limits.composites)[0].limiter
        res["swing_deg"], res["twist_range_deg"] = list(st.swing_deg), list(st.twist_deg)
    with output_set():  # the log and the picture together, or neither
        if args.log:
            from .poses.recordings import save_qpos_log

            qpos = np.array(r.qpos)
            for i, a in enumerate(setup.qadr):  # the governed joints in the original frames
                qpos[:, a : a + 4] = r.post[:, i]
            joints = setup.geometry.joints
            save_qpos_log(
                args.log,
                (np.arange(len(qpos)) + 1) * r.dt,
                qpos,
                {jl.joint: int(a) for jl, a in zip(joints, setup.qadr, strict=True)},
                meta={
                    "model": str(model),
                    "limiter": args.limiter,
                    "scenario": args.scenario,
                    "limb_axis": {jl.joint: jl.limb_axis.tolist() for jl in joints},
                    "neutral": {jl.joint: jl.neutral.tolist() for jl in joints},
                },
            )
            res["log"] = str(args.log)
        if args.render:
            if not render_worst([r], Path(args.render)):
                raise UserError(f"MuJoCo could not render here; {_gl_hint()}")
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


def _check_display() -> None:
    """Refuse ``--viewer`` where no window can open: MuJoCo's viewer ends the process
    itself (status 1, and a MUJOCO_LOG.TXT) when GLFW cannot start."""
    if not os.environ.get("DISPLAY") and sys.platform.startswith("linux"):
        raise UserError("--viewer needs a display (DISPLAY is not set)")
    try:
        import glfw  # (a dependency of mujoco's viewer, which would fail the same way)
    except ImportError as exc:  # (pyglfw raises it where the GLFW library cannot load)
        raise UserError(f"--viewer needs the GLFW library, which could not load ({exc})") from None
    said: list[str] = []
    previous = glfw.set_error_callback(lambda code, text: said.append(_decoded(text)))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # glfw's own warning repeats the callback's text
            started = glfw.init()
        if started:
            glfw.terminate()
    finally:
        glfw.set_error_callback(previous)
    if not started:
        where = os.environ.get("DISPLAY", "")
        raise UserError(
            f"--viewer could not open a window on the display {where!r}"
            + (f" ({said[0]})" if said else "")
        )


def _decoded(text) -> str:
    return text.decode(errors="replace") if isinstance(text, bytes) else str(text)


def _replay(model, qpos, dt) -> None:
    _check_display()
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


# ----------------------------------------------------------------------------- parser
class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line on stderr (exit status 2)."""

    def error(self, message: str):
        prog = self.prog
        if message.startswith("unrecognized arguments") and _RUNNING[0] != "jointlimit":
            # argparse leaves words no subcommand took to the top parser: name the
            # subcommand they were given to, as every other usage error does
            prog = _RUNNING[0]
        self.exit(2, f"{prog}: error: {' '.join(message.split())} (see --help)\n")


def _block(**kw) -> argparse.ArgumentParser:
    return argparse.ArgumentParser(add_help=False, **kw)


def _cone_options(default_half_angle: float | None) -> argparse.ArgumentParser:
    p = _block()
    _opt(
        p,
        "--half-angle",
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
    return p


def _method_options(methods=METHODS, default: str = "geometric", help=None):
    """How a map answers: the method, its runner-up nodes, variant and weighting."""
    p = _block()
    p.add_argument("--method", choices=methods, default=default, help=help)
    _opt(p, "--nodes", default=2, help="runner-up nodes besides the winner (default 2)")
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
    return p


def _run_options(*, seeds: int, model_help: str = "MJCF (default: the arm)"):
    """A batch of simulations: seeds, steps, model, map and rendering."""
    p = _block()
    _opt(p, "--seeds", default=seeds, help=f"seeds per scenario ({seeds})")
    _opt(p, "--steps", default=2000, help="steps per run (2000 = 4 s)")
    p.add_argument("--model", default=None, metavar="FILE.xml", help=model_help)
    p.add_argument("--map", default=None, metavar="MAP.npz", help="map (default: shipped)")
    p.add_argument("--no-render", action="store_true", help="skip the rendered frames")
    return p


def _out_dir(default: str) -> argparse.ArgumentParser:
    p = _block()
    _opt(
        p,
        "--out",
        bound="path",
        default=Path(default),
        metavar="DIR",
        help=f"output folder ({default}); its files are replaced together",
    )
    return p


def _frame_options(limb_help: str, neutral_help: str | None) -> argparse.ArgumentParser:
    """A joint's frame: its limb axis and (optionally) its neutral orientation."""
    p = _block()
    _opt(p, "--limb-axis", default=None, metavar="X,Y,Z", help=limb_help)
    if neutral_help is not None:
        _opt(p, "--neutral", default=None, metavar="W,X,Y,Z", help=neutral_help)
    return p


def _judging_map(path, option: str):
    """The map at ``path`` (``option`` names it), which must judge joints: a validity
    threshold or a learned boundary (a map with neither answers only mode target)."""
    som = _load(path)
    if som.threshold is None and som.boundary is None:
        raise UserError(
            f"{option} {path}: this map has neither a validity threshold nor a learned "
            "boundary, so it cannot judge the joints (retrain it with jointlimit train)"
        )
    return som


def _map_arg(p) -> None:
    p.add_argument("map", nargs="?", metavar="MAP.npz", help="map file (default: shipped map)")


#: ``train``'s cone defaults (the paper's Table I).
_TRAIN_HALF_ANGLE, _TRAIN_PATTERNS = 45.0, 1000


def _add_train(sub) -> None:
    from .som.network import UPDATES

    p = sub.add_parser(
        "train",
        parents=[
            _cone_options(45.0),
            _frame_options("limb axis in the joint's frame (BVH: toward the first child)", None),
        ],
        help="train a map on a swing cone and save it",
        description="Train a batch SOM on seeded swings of a cone "
        "(defaults: the paper's Table I) and save it as .npz.",
    )
    # None: not given (cmd_train applies 45 degrees, zero twist and 1000 patterns to a
    # cone map, and refuses them given with --from)
    p.set_defaults(half_angle=None, twist=None)
    _opt(
        p,
        "--grid",
        default=None,
        help="grid side (25; with --from: about 8 training frames per node)",
    )
    _opt(p, "--patterns", default=None, help=f"training swings ({_TRAIN_PATTERNS})")
    _opt(
        p,
        "--boundary-samples",
        default=None,
        metavar="N",
        help="fit the learned boundary to N swings of the cone instead of the training "
        "swings (the weights do not change)",
    )
    _opt(
        p,
        "--boundary-patch",
        default=None,
        metavar="N",
        help="with --boundary-samples: samples per boundary piece (default: as wide as "
        "64 of the training swings)",
    )
    _opt(
        p,
        "--boundary-margin",
        default=None,
        metavar="DEG",
        help="how far the learned boundary's facets move outward (0.3 degrees; with "
        "--from: calibrated on the recording)",
    )
    _opt(p, "--epochs", default=1000, help="epochs (1000)")
    # None: not given (512, SOMConfig's default)
    _opt(p, "--batch-size", default=None, help="batch size (512; used by --update minibatch)")
    p.add_argument(
        "--update",
        choices=UPDATES,
        default="epoch",
        help="epoch: Lawrence et al.'s batch SOM (default); minibatch: each "
        "batch replaces the weights",
    )
    _opt(p, "--seed", default=0, help="seed of weights and data (0)")
    _opt(p, "--sigma0", default=None, help="initial radius (default grid/2)")
    _opt(p, "--phi", default=0.5, help="neighbourhood width constant (0.5)")
    _opt(
        p,
        "--threshold-quantile",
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
    _boundary_fit_options(p, "with --from: ")
    _opt(
        p,
        "--holdout",
        default=None,  # 0.2 with --from; None: not given
        help="with --from: fraction of the recording held out, as its last frames (0.2)",
    )
    _opt(p, "-o", "--output", bound="path", required=True, metavar="MAP.npz")
    p.set_defaults(func=cmd_train)


def _boundary_fit_given(args) -> tuple:
    """``_refuse_given``'s pairs for the options of :func:`_boundary_fit_options`."""
    return (
        ("--margin-quantile", args.margin_quantile is not None),
        ("--core-share", args.core_share is not None),
    )


def _boundary_fit_options(p, lead: str) -> None:
    """``--margin-quantile`` and ``--core-share``: how a learned boundary is calibrated."""
    _opt(
        p,
        "--margin-quantile",
        default=None,
        metavar="Q",
        help=f"{lead}the share of new valid poses the learned boundary's cross-validated "
        "margin accepts (0.98; higher flags fewer valid poses and lets more outside ones "
        "through)",
    )
    _opt(
        p,
        "--core-share",
        default=None,
        metavar="S",
        help=f"{lead}the share of that margin kept by the core that judged poses are "
        "corrected onto (0.25; lower puts corrections deeper inside, with longer moves)",
    )


def _add_poses(sub) -> None:
    p = sub.add_parser(
        "poses",
        parents=[
            _method_options(),
            _frame_options(
                "limb axis in the joint's frame", "joint orientation at the cone's centre"
            ),
        ],
        help="judge recorded poses: valid or not, by how much, and the nearest valid pose",
    )
    p.add_argument("file", type=_path, metavar="FILE", help=".bvh, .csv, .npy or qpos log")
    p.add_argument("--map", default=None, metavar="MAP.npz", help="a map limiter")
    _opt(p, "--cone", default=None, metavar="DEG", help="the analytic cone of this half-angle")
    p.add_argument(
        "--limiter",
        default=None,
        metavar="swingtwist",
        help="the analytic swing-twist limit (with --swing, --twist-range or --fit)",
    )
    _add_swingtwist_options(p, fit=True)
    p.add_argument("--joint", default=None)
    p.add_argument(
        "--twist",
        choices=TWIST_MODES,
        default=None,  # free, but a recorded map or --limiter swingtwist refuses it given
        help="free: limit the swing only (default); zero: the paper's model",
    )
    p.add_argument("--json", action="store_true")
    _opt(
        p,
        "--out",
        bound="path",
        default=None,
        metavar="DIR",
        help="write poses.csv, violation.png and directions.png (all three, or none)",
    )
    p.set_defaults(func=cmd_poses)


def _add_evaluate(sub) -> None:
    p = sub.add_parser(
        "evaluate",
        parents=[
            _method_options(
                METHODS + ("cone", "all"),
                help="output method, 'cone' for the analytic limiter, 'all' for a "
                "comparison of every method",
            ),
            _cone_options(None),
        ],
        help="score a map's corrections against the exact ideal",
        description="Score a map (default: the shipped one) on the balanced test set of its cone.",
    )
    _map_arg(p)
    p.add_argument(
        "--mode",
        choices=SOM_MODES,
        default="target",
        help="target: the map's answer (the paper's usage); threshold/bisect: "
        "leave inputs within the calibrated threshold alone",
    )
    _opt(p, "--test-patterns", default=6000)
    _opt(p, "--test-seed", default=1)
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_evaluate)


def _add_plot(sub) -> None:
    p = sub.add_parser(
        "plot",
        parents=[_method_options(), _cone_options(None)],
        help="draw a map over its cone (PNG, PDF or SVG, from the suffix)",
    )
    _map_arg(p)
    _opt(p, "-o", "--output", bound="path", required=True, metavar="FILE.png")
    _opt(p, "--arrows", default=16, help="corrections drawn as arrows (16)")
    p.add_argument(
        "--data",
        default=None,
        metavar="FILE",
        help="recording to draw with a map learned from one (default: its own)",
    )
    p.add_argument("--joint", default=None, help="joint of --data")
    _opt(p, "--seed", default=0)
    p.set_defaults(func=cmd_plot)


def _add_compare(sub) -> None:
    p = sub.add_parser(
        "compare",
        parents=[_out_dir("out/compare"), _run_options(seeds=5)],
        help="the main job: every limiter on every scenario",
        description="Run the default scenarios with every limiter on the "
        "shipped arm and map; print the table and write CSV, "
        "JSON, Markdown and PNG files.",
    )
    p.add_argument("--scenarios", default=None, help="comma-separated (default: all five)")
    p.add_argument("--joints", type=_joints_arg, default="all", help=JOINTS_HELP)
    p.add_argument(
        "--limiters",
        default=None,
        help="comma-separated (default: all but swingtwist, which is the cone by default)",
    )
    p.set_defaults(func=cmd_compare)


def _add_simulate(sub) -> None:
    p = sub.add_parser(
        "simulate",
        parents=[
            _method_options(help="output method of a map limiter"),
            _frame_options(
                "limb axis in the child body's frame (default: toward its child)",
                "joint orientation at the cone's centre (default: identity)",
            ),
        ],
        help="one scenario with one limiter on any MJCF model",
    )
    p.add_argument(
        "--model", default=None, metavar="FILE.xml", help="MJCF model (default: the shipped arm)"
    )
    p.add_argument("--joints", type=_joints_arg, default="all", help=JOINTS_HELP)
    p.add_argument("--limiter", default="cone", metavar="|".join((*SIMULATE_LIMITERS, "MAP.npz")))
    _opt(
        p,
        "--half-angle",
        default=None,
        metavar="DEG",
        help="cone half-angle (default: the map's, 45)",
    )
    _add_swingtwist_options(p, fit=False)
    p.add_argument("--scenario", default="random_swings")
    _opt(p, "--steps", default=2000)
    _opt(p, "--seed", default=0)
    p.add_argument("--json", action="store_true")
    _opt(
        p, "--render", bound="path", default=None, metavar="FILE.png", help="render the worst pose"
    )
    _opt(
        p,
        "--log",
        bound="path",
        default=None,
        metavar="FILE.npz",
        help="write the trajectory (time, qpos) for `jointlimit poses`",
    )
    p.add_argument("--viewer", action="store_true", help="replay in MuJoCo's passive viewer")
    p.set_defaults(func=cmd_simulate)


def _add_assist(sub) -> None:
    p = sub.add_parser(
        "assist",
        parents=[_out_dir("out/assist"), _run_options(seeds=1)],
        help="a robot dressing the arm: shoulder validity over the "
        "task with no limiter, the cone and a map",
    )
    p.set_defaults(func=cmd_assist)


def _add_reproduce(sub) -> None:
    p = sub.add_parser(
        "reproduce",
        parents=[_out_dir("out/reproduce")],
        help="rerun the paper's Figure 2 and check its claims",
        description="Every sweep of Figure 2 (and the output-grid sweep) "
        "over seeds; writes CSV, claims.json, PNGs and a report.",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="fewer points and epochs (a smoke run of under a minute)",
    )
    _opt(p, "--seeds", default=None, help="seeds per point (5; --quick: 2)")
    p.add_argument(
        "--from-points",
        default=None,
        metavar="points.csv",
        help="re-derive curves, claims and report from an earlier run's points",
    )
    p.set_defaults(func=cmd_reproduce)


#: The subcommands, in the order ``--help`` lists them: each adds its parser.
def cmd_ranges(args) -> int:
    """The reference ranges: map, circular cone and swing-twist limit side by side."""
    from .experiments import ranges

    if args.make_shoulder_maps is not None:
        if args.out is not None:
            raise UserError(
                "--make-shoulder-maps DIR writes only the two maps, into DIR; drop --out"
            )
        _refuse_given(
            (
                ("--grid", args.grid is not None),
                ("--held-out", args.held_out is not None),
                ("--outside", args.outside is not None),
                ("--json", args.json),
                ("--no-plots", args.no_plots),
                *_boundary_fit_given(args),
            ),
            "not with --make-shoulder-maps DIR, which trains the shoulder map (its grid "
            "from --samples) and writes only the two maps",
        )
        for side in ("right", "left"):  # before the training, not after it
            check_output(args.make_shoulder_maps / f"shoulder_{side}.npz", (".npz",))
        with output_set():
            paths = ranges.make_shoulder_maps(
                args.make_shoulder_maps, samples=args.samples, seed=args.seed
            )
        print(f"wrote {', '.join(str(p) for p in paths)}")
        return 0
    _refuse_big_grid(args.grid, args.samples, "samples", "sample", " or more --samples")
    if args.samples < ranges.BOUNDARY_MIN_FRAMES:  # the maps get no boundary
        _refuse_given(
            _boundary_fit_given(args),
            f"maps of --samples {args.samples} get no learned boundary (it needs "
            f"{ranges.BOUNDARY_MIN_FRAMES}), which they calibrate; drop them or give "
            "more --samples",
        )
    if args.out is None:
        args.out = Path(_RANGES_OUT)
    for name in ranges.output_names(plots=not args.no_plots):  # before the run
        check_output(args.out / name)
    args.held_out = _RANGES_POSES if args.held_out is None else args.held_out
    args.outside = _RANGES_POSES if args.outside is None else args.outside
    t0 = time.perf_counter()
    rows, fitted = ranges.compare_ranges(
        samples=args.samples,
        seed=args.seed,
        held_out=args.held_out,
        outside=args.outside,
        grid=args.grid,
        margin_quantile=args.margin_quantile,
        core_share=args.core_share,
        progress=None if args.json else (lambda n, s: print(f"  {n}: {s:.1f} s", flush=True)),
    )
    meta = {
        "command": "jointlimit ranges",
        "samples": args.samples,
        "held_out": args.held_out,
        "grid": args.grid,
        "margin_quantile": args.margin_quantile,
        "core_share": args.core_share,
        "outside": args.outside,
        "seed": args.seed,
        "seconds": time.perf_counter() - t0,
        "ranges": {r.name: r.description for r in ranges.reference_ranges()},
        "fits": ranges.fit_summary(fitted),
    }
    with output_set():
        files = ranges.write_ranges(args.out, rows, fitted, meta, plots=not args.no_plots)
    bare = [n for n, f in meta["fits"].items() if f["map_boundary_margin_deg"] is None]
    if bare:  # (stderr: with --json, stdout holds the rows alone)
        print(
            f"note: no learned boundary for {', '.join(bare)} (too few samples, or too "
            "sparse a cover): judged by the distance threshold",
            file=sys.stderr,
        )
    if args.json:
        print(json.dumps(json_ready(rows), indent=2, allow_nan=False))
    else:
        print(ranges.markdown_table(rows))
        print(
            f"{len(rows)} rows in {meta['seconds']:.1f} s; wrote {len(files)} files to {args.out}"
        )
    return 0


_RANGES_OUT = "out/ranges"
_RANGES_POSES = 2000  # held-out and outside poses per range, by default


def _add_ranges(sub) -> None:
    p = sub.add_parser(
        "ranges",
        parents=[_out_dir(_RANGES_OUT)],
        help="irregular reference ranges: a learned map against the fitted cone and "
        "swing-twist limit",
        description="For each reference range (a narrowing ellipse, a concave sinus, an "
        "AAOS shoulder) train a map and fit the circular cone and the swing-twist limit "
        "to the same valid samples, then measure them on held-out valid poses and on "
        "poses 1-30 degrees outside; write ranges.json, ranges.md, ranges.csv and PNGs.",
    )
    p.add_argument(
        "--samples",
        type=_int_range(50, 100_000),
        default=5000,
        help="valid samples to train and fit on (5000)",
    )
    _opt(p, "--seed", default=0)
    p.add_argument(
        "--held-out",
        type=_int_range(10, 100_000),
        default=None,  # 2000 (_RANGES_POSES); None: not given
        help="held-out valid poses per range (2000)",
    )
    p.add_argument(
        "--outside",
        type=_int_range(10, 100_000),
        default=None,  # 2000 (_RANGES_POSES); None: not given
        help="poses 1-30 degrees outside per range (2000)",
    )
    p.add_argument(
        "--grid",
        type=_int_range(2, 100),
        default=None,
        help="side of the maps (default: about 8 samples a node, at most 25)",
    )
    _boundary_fit_options(p, "the maps' boundaries: ")
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    p.add_argument("--no-plots", action="store_true", help="skip the PNGs")
    _opt(
        p,
        "--make-shoulder-maps",
        bound="path",
        default=None,
        metavar="DIR",
        help="instead: train the AAOS shoulder map and write DIR/shoulder_right.npz and "
        "its mirror image DIR/shoulder_left.npz",
    )
    # None: --out not given (it does not go with --make-shoulder-maps)
    p.set_defaults(func=cmd_ranges, out=None)


COMMANDS = [
    _add_train,
    _add_poses,
    _add_evaluate,
    _add_plot,
    _add_compare,
    _add_simulate,
    _add_assist,
    _add_reproduce,
    _add_ranges,
]


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="jointlimit",
        description="Ball-joint limits learned with interpolated self-organising maps.",
    )
    parser.add_argument("--version", action="version", version=f"jointlimit {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in COMMANDS:
        add(sub)
    return parser


# ------------------------------------------------------------------------------- main
_RUNNING = ["jointlimit"]  # the command being run, for the interruption message


def _exit_on_signal(signum, frame):
    """Remove unfinished outputs, say so in one line, and end the process at once.

    Exiting from the handler (rather than raising an exception that unwinds through
    whatever was running, a JAX compilation or a garbage-collector callback, say) means
    no library thread runs on into interpreter shutdown, and no callback can swallow the
    interruption.
    """
    remove_pending()
    name = signal.Signals(signum).name
    with contextlib.suppress(OSError):
        os.write(2, f"{_RUNNING[0]}: interrupted ({name}); unfinished outputs removed\n".encode())
    os._exit(128 + signum)


@contextlib.contextmanager
def _signals():
    """SIGINT (exit 130) and SIGTERM (exit 143) end the run through
    :func:`_exit_on_signal`; the previous handlers come back afterwards."""
    old = {}
    try:
        for s in (signal.SIGINT, signal.SIGTERM):
            if signal.getsignal(s) is not signal.SIG_IGN:  # ignored (a background job): stay so
                old[s] = signal.signal(s, _exit_on_signal)
    except ValueError:  # not the main thread: leave signals alone
        pass
    try:
        yield
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)


def _user_path_error(exc: OSError) -> bool:
    return exc.filename is not None or isinstance(exc, (FileNotFoundError, PermissionError))


#: Options whose value is a comma list that may start with a minus sign.
_SIGNED_LISTS = ("--swing", "--twist-range", "--limb-axis", "--neutral")
_SIGNED_VALUE = re.compile(r"-[0-9.][0-9.,eE+ -]*")


def _join_signed(words: list[str]) -> list[str]:
    """``--twist-range -20,20`` as ``--twist-range=-20,20``: argparse takes a word that
    starts with ``-`` and is not a plain number for an option, and would refuse it."""
    out, i = [], 0
    while i < len(words):
        w = str(words[i])
        if w in _SIGNED_LISTS and i + 1 < len(words) and _SIGNED_VALUE.fullmatch(str(words[i + 1])):
            out.append(f"{w}={words[i + 1]}")
            i += 2
        else:
            out.append(words[i])
            i += 1
    return out


#: Longest error or warning line a command prints (characters): a message quoting the
#: bad input (a file's header, a joint's name) quotes at most this much of it.
MAX_LINE = 2000


def _clipped(text: str) -> str:
    """``text`` on one line, cut to :data:`MAX_LINE` characters with the count left out."""
    line = " ".join(text.split())
    if len(line) <= MAX_LINE:
        return line
    return f"{line[:MAX_LINE]}... ({len(line) - MAX_LINE} more characters)"


_WARNED: set[str] = set()  # the warnings said, each once (MuJoCo's prefix aside)


def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """A warning from a library a command calls (MuJoCo's compiler, NumPy), as one line
    of the command's own instead of Python's two with the source file and line; once
    each (MuJoCo's compiler and its runtime may both say the same thing)."""
    said = str(message).removeprefix("MuJoCo: ")
    if said in _WARNED:
        return
    _WARNED.add(said)
    with contextlib.suppress(OSError):
        print(
            f"{_RUNNING[0]}: warning: {_clipped(str(message))}",
            file=sys.stderr if file is None else file,
        )


@contextlib.contextmanager
def _mujoco_warnings():
    """MuJoCo's own warnings (``mju_warning``: a NaN in an XML file, an unstable
    simulation) as the command's one-line warnings for its duration, instead of MuJoCo's
    print to the terminal and its ``MUJOCO_LOG.TXT`` in the working folder. Where MuJoCo
    cannot be imported (a MUJOCO_GL it refuses), nothing is installed: a command that
    needs MuJoCo then fails with its one line."""
    try:
        import mujoco
    except RuntimeError:
        yield
        return

    seen: set[str] = set()

    def warn(message: str) -> None:
        # called from MuJoCo's C code, so printed here, once each, and not through
        # warnings.warn, which raises there under an "error" filter
        if message not in seen:
            seen.add(message)
            _one_line_warning(f"MuJoCo: {message}", RuntimeWarning, "", 0)

    from .runtime.attach import mujoco_hook

    with mujoco_hook(mujoco.get_mju_user_warning, mujoco.set_mju_user_warning, warn):
        yield


#: What the command line's own characters become on a terminal that cannot show them
#: (an ASCII locale): the rest become ``?``.
_PLAIN = {"°": " deg", "µ": "u", "×": "x", "≤": "<=", "≥": ">=", "−": "-", "…": "..."}


def _plain_text(exc: UnicodeError):
    bad = exc.object[exc.start : exc.end]
    return "".join(_plain_char(c) for c in bad), exc.end


def _plain_char(c: str) -> str:
    if "\udc80" <= c <= "\udcff":  # a byte of a file name that is not UTF-8
        return f"\\x{ord(c) - 0xDC00:02x}"
    return _PLAIN.get(c, "?")


def _plain_streams() -> None:
    """Let stdout and stderr print the degree sign and the like where their encoding
    has no such character (``LC_ALL=C``): as ``deg`` and the like, and a file name that
    is not UTF-8 (``PYTHONIOENCODING=utf-8`` makes the stream strict) with ``\\xff``
    for its odd bytes, not a UnicodeEncodeError after the command's work. Files are
    written as UTF-8 anyway."""
    codecs.register_error("jointlimit.plain", _plain_text)
    for stream in (sys.stdout, sys.stderr):
        try:
            "".join(_PLAIN).encode(getattr(stream, "encoding", None) or "utf-8")
            strict = getattr(stream, "errors", "strict") == "strict"
        except (UnicodeError, LookupError):
            strict = True
        if strict:
            with contextlib.suppress(AttributeError, ValueError, OSError):
                stream.reconfigure(errors="jointlimit.plain")


def _tell(line: str) -> None:
    """The command's last line on stderr; where stderr cannot take it (a full device, a
    closed one), the exit status still says what happened."""
    with contextlib.suppress(OSError, ValueError, AttributeError):
        print(line, file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """Run the command line; return its exit status (0 success, 2 user error; SIGINT
    and SIGTERM end the process with 130 and 143)."""
    words = sys.argv[1:] if argv is None else list(argv)
    _WARNED.clear()  # once each per command
    _plain_streams()  # before the parser, whose help has degree signs
    with _signals():
        first = words[0] if words and not str(words[0]).startswith("-") else None
        _RUNNING[0] = "jointlimit" + (f" {first}" if first else "")
        try:
            args = build_parser().parse_args(_join_signed(words))
        except SystemExit as exc:  # --help, --version, or a usage error (printed)
            return exc.code if isinstance(exc.code, int) else 2
        except Error as exc:  # (the help or version could not be printed: stdout full)
            _tell(f"{_RUNNING[0]}: error: {_clipped(str(exc))}")
            return 2
        _RUNNING[0] = f"jointlimit {args.command}"
        _headless_gl()
        try:
            with warnings.catch_warnings(), inputs_guarded(), _mujoco_warnings():
                warnings.showwarning = _one_line_warning
                return args.func(args)
        except BrokenPipeError:  # the reader went away (| head): stop quietly
            with contextlib.suppress(OSError):
                os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            return 141  # 128 + SIGPIPE, as a shell reports it
        except (Error, OSError) as exc:
            if isinstance(exc, OSError) and not _user_path_error(exc):
                raise
            _tell(f"{_RUNNING[0]}: error: {_clipped(str(exc))}")
            return 2
        except RuntimeError as exc:
            line = _gl_refused(exc)
            if line is None:
                raise
            _tell(f"{_RUNNING[0]}: error: {_clipped(line)}")
            return 2
        except KeyboardInterrupt:  # where the handler could not be installed
            remove_pending()
            _tell(f"{_RUNNING[0]}: interrupted (SIGINT)")
            return 130


if __name__ == "__main__":
    sys.exit(main())
