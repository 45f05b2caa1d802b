"""A map learned from a recording: held-out frames, threshold calibration, description."""

from __future__ import annotations

import numbers
from collections.abc import Callable

import numpy as np

from ..errors import Error
from ..geometry import quaternion as quat
from ..som.boundary import (
    MAX_MARGIN_DEG,
    BoundaryError,
    SparseCoverError,
    fit_boundary,
    fit_options,
)
from ..som.limiter import calibrate_threshold
from ..som.network import SOM, SOMConfig, quantization_error, train
from ..som.output import nearest_distance
from .recordings import PoseSeries

__all__ = [
    "fit_recorded_map",
    "recorded_grid",
    "distinct_orientations",
    "checked_quats",
    "RecordingTrainingError",
    "RecordingTrainingTypeError",
    "MIN_DISTINCT_ORIENTATIONS",
    "BOUNDARY_MIN_FRAMES",
    "training_frames",
    "unused_boundary_options",
]

#: Fewest distinct orientations (see :func:`distinct_orientations`) among a recording's
#: training frames that a map is trained on. A handful of poses is no range of motion: a
#: map on them is a few points with nodes between them, and a still recording (every frame
#: the same pose) would give a map whose threshold is zero, calling every other pose
#: invalid. Eight is twice the nodes of the smallest grid (2x2).
MIN_DISTINCT_ORIENTATIONS = 8

#: Fewest training frames that get a learned boundary (patches of 64 frames, a margin
#: cross-validated on them); fewer are judged by the distance threshold alone. Measured on
#: the ``ranges`` ellipse and sinus (held-out valid poses and poses 1-30° outside): with
#: 300 or 600 samples the boundary's balanced accuracy is 0.90-0.99 against 0.83-0.95 for
#: the threshold, and its corrected poses' p95 distance to the range 6-11° against
#: 10-14°; with 150 the two are alike.
BOUNDARY_MIN_FRAMES = 300

#: Two orientations closer than about this many degrees count as one (quaternion
#: components, sign made canonical, are compared to 4 decimals: 1e-4 is 0.011°).
DISTINCT_RESOLUTION_DEG = 0.011


class RecordingTrainingError(Error, ValueError):
    """A recording, or the training asked of it, that cannot give a map: too few frames
    or distinct orientations, a grid of one node, a bad holdout or limb axis."""


class RecordingTrainingTypeError(Error, TypeError):
    """A recording or training settings of the wrong type (not a PoseSeries, SOMConfig,
    dict or None)."""


def checked_quats(quats) -> np.ndarray:
    """``quats`` as the ``(N, 4)`` unit quaternions a recorded map is trained on, or one
    :class:`RecordingTrainingError` naming them ``poses.quats`` (an ``(N, 3)`` array
    ended in IndexError inside the training)."""
    try:
        checked = quat.as_unit(quats, name="poses.quats")
    except quat.GeometryError as exc:
        raise RecordingTrainingError(str(exc)) from None
    if checked.ndim != 2:
        raise RecordingTrainingError(f"poses.quats must have shape (N, 4); got {checked.shape}")
    return checked


def distinct_orientations(q: np.ndarray) -> int:
    """How many orientations of ``(N, 4)`` unit quaternions differ by more than about
    :data:`DISTINCT_RESOLUTION_DEG` (q and -q are one orientation)."""
    c = np.round(quat.canonical(np.asarray(q, dtype=np.float64)), 4) + 0.0  # -0.0 -> 0.0
    return int(len(np.unique(c, axis=0))) if len(c) else 0


def training_frames(frames: int, holdout: float) -> int:
    """How many of a recording's ``frames`` :func:`fit_recorded_map` trains on with
    ``holdout`` (the rest, its last frames, are held out)."""
    return frames - int(round(frames * holdout))


def unused_boundary_options(train_frames: int, margin_quantile, core_share) -> list[str]:
    """The names of ``margin_quantile`` and ``core_share`` that were given (not None)
    where ``train_frames`` are fewer than :data:`BOUNDARY_MIN_FRAMES`: a map fitted to
    them gets no learned boundary for them to calibrate."""
    if train_frames >= BOUNDARY_MIN_FRAMES:
        return []
    given = (("margin_quantile", margin_quantile), ("core_share", core_share))
    return [name for name, value in given if value is not None]


def recorded_grid(frames: int, holdout: float) -> int:
    """Grid side for a recording: about 8 training frames per node, 4 to 25 a side.

    A 25x25 map on a few hundred frames puts a node on nearly every frame, so its
    calibrated threshold hugs the training frames and rejects new ones (on the CMU
    walking clip: 66% of held-out frames against 2.5% for 10x10).
    """
    n_train = max(1, round(frames * (1.0 - holdout)))
    return int(min(25, max(4, round((n_train / 8) ** 0.5))))


def fit_recorded_map(
    poses: PoseSeries,
    *,
    config: SOMConfig | dict | None = None,
    holdout: float = 0.2,
    threshold_quantile: float = 1.0,
    limb_axis=None,
    margin_quantile: float | None = None,
    core_share: float | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[SOM, dict]:
    """Train a map on recorded orientations (swing and twist as recorded, no cone).

    The last ``holdout`` fraction of the recording is held out as one contiguous block:
    neighbouring frames of a 120 Hz recording are near copies of each other, so frames
    drawn at random would test the map on poses it has all but seen. The validity
    threshold is calibrated on the training frames only.

    Args:
        config: the training settings; a dict of :class:`SOMConfig` fields (or None)
            takes the grid from :func:`recorded_grid` unless it names ``rows``/``cols``.
        limb_axis: the limb's direction in the joint's frame (3 finite numbers, not
            zero); default: the recording's own, if any.
        margin_quantile, core_share: the learned boundary's share of new frames its
            cross-validated margin accepts, and the share of the margin its core keeps
            (:func:`~jointlimit.som.boundary.fit_boundary`; None: the defaults).

    Raises:
        RecordingTrainingError: a bad ``holdout``, ``threshold_quantile``, ``limb_axis``,
            ``margin_quantile`` or ``core_share``, either of the last two given for fewer than
            :data:`BOUNDARY_MIN_FRAMES` training frames (no boundary), a grid side under 2,
            fewer than 2 training frames, or fewer than :data:`MIN_DISTINCT_ORIENTATIONS`
            distinct orientations among them.

    Returns:
        The map (its ``source`` describes the recording) and a report with, on the
        held-out frames, the needless-correction rate (valid recorded frames the limiter
        would move: those beyond the threshold) and the quantization error.
    """
    if not isinstance(poses, PoseSeries):
        raise RecordingTrainingTypeError(f"poses must be a PoseSeries; got {type(poses).__name__}")
    real = (numbers.Real, np.floating, np.integer)
    if isinstance(holdout, bool) or not isinstance(holdout, real) or not 0.0 <= holdout < 1.0:
        raise RecordingTrainingError(f"holdout must be a number in [0, 1); got {holdout!r}")
    # checked before the training (calibrate_threshold, which follows it, checks it too)
    if (
        isinstance(threshold_quantile, bool)
        or not isinstance(threshold_quantile, real)
        or not 0.0 < threshold_quantile <= 1.0
    ):
        raise RecordingTrainingError(
            f"threshold_quantile must be a number in (0, 1]; got {threshold_quantile!r}"
        )
    quats = checked_quats(poses.quats)  # here, not first inside the training
    n = len(quats)
    if config is None or isinstance(config, dict):
        fields = dict(config or {})
        side = recorded_grid(n, holdout)
        fields.setdefault("rows", fields.get("cols", side))
        fields.setdefault("cols", fields["rows"])
        config = SOMConfig.from_dict(fields)  # unknown keys: SOMError, not TypeError
    elif not isinstance(config, SOMConfig):
        raise RecordingTrainingTypeError(
            f"config must be a SOMConfig, a dict or None; got {type(config).__name__}"
        )
    try:  # checked before the training, which the boundary's fit follows
        share, quantile = fit_options(core_share=core_share, margin_quantile=margin_quantile)
    except BoundaryError as exc:
        raise RecordingTrainingError(str(exc)) from None
    if limb_axis is None and poses.limb_axis is not None:
        limb_axis, axis_name = poses.limb_axis, "poses.limb_axis"
    else:
        axis_name = "limb_axis"
    if limb_axis is not None:
        try:  # stored unit length (overflow-safe), so every later reader accepts it
            limb_axis = quat.unit_vector(limb_axis, name=axis_name)
        except quat.GeometryError as exc:
            raise RecordingTrainingError(str(exc)) from None
    if config.rows < 2 or config.cols < 2:
        raise RecordingTrainingError(
            f"a {config.rows}x{config.cols} grid is no map; give each side at least 2 nodes"
        )
    n_test = n - training_frames(n, holdout)
    if n - n_test < 2:
        raise RecordingTrainingError(
            f"{poses.source or 'the recording'}: {n} frame{'s leave' if n != 1 else ' leaves'} "
            f"too few to train on with holdout {holdout:g}"
        )
    given = unused_boundary_options(n - n_test, margin_quantile, core_share)
    if given:  # they would go unused without a word
        raise RecordingTrainingError(
            f"{', '.join(given)}: {poses.source or 'the recording'} leaves {n - n_test} "
            f"training frames, fewer than the {BOUNDARY_MIN_FRAMES} that get a learned "
            "boundary (which they calibrate); drop them, or hold out fewer frames"
        )
    train_q, test_q = quats[: n - n_test], quats[n - n_test :]
    distinct = distinct_orientations(train_q)
    if distinct < MIN_DISTINCT_ORIENTATIONS:
        raise RecordingTrainingError(
            f"{poses.source or 'the recording'}: its {len(train_q)} training frames hold "
            f"{distinct} distinct orientation{'s' * (distinct != 1)}, fewer than the "
            f"{MIN_DISTINCT_ORIENTATIONS} a map needs (a still or near-still recording "
            "describes no range of motion)"
        )
    som = train(train_q, config, progress=progress)
    source = {
        "kind": "recorded",
        "file": poses.source,
        "file_sha256": poses.digest,
        "joint": poses.joint,
        "frames": n,
        "train_frames": n - n_test,
        "holdout": holdout,
        "threshold_quantile": threshold_quantile,
        "limb_axis": None if limb_axis is None else [float(v) for v in np.asarray(limb_axis)],
    }
    # the learned boundary: patches of 64 frames, a margin cross-validated on them
    boundary, why = None, f"fewer than {BOUNDARY_MIN_FRAMES} training frames"
    if len(train_q) >= BOUNDARY_MIN_FRAMES:
        try:
            boundary = fit_boundary(
                som.weights,
                train_q,
                margin_deg=None,
                margin_quantile=quantile,
                core_share=share,
            )
            why = None
            source.update(margin_quantile=quantile, core_share=share)
        except SparseCoverError as exc:
            # held-out stretches of the recording fall far outside the rest's boundary:
            # the frames do not cover their range densely enough to locate its edge
            why = (
                f"held-out stretches of the recording fall up to {exc.margin_deg:.1f}° "
                f"outside the rest (more than {MAX_MARGIN_DEG:g}°): too sparse a cover"
            )
    som = som.replace(
        threshold=calibrate_threshold(som, train_q, threshold_quantile),
        source=source,
        boundary=boundary,
    )
    report = {
        "boundary": why is None,
        "no_boundary_because": why,
        "frames": n,
        "train_frames": n - n_test,
        "holdout_frames": n_test,
        "grid": (config.rows, config.cols),
        "threshold": som.threshold,
        "qe_train": quantization_error(som, train_q),
    }
    if n_test:
        d = nearest_distance(som.weights, quat.canonical(test_q))
        report["qe_holdout"] = float(d.mean())
        rejected = ~som.boundary.holds(test_q) if som.boundary else d > som.threshold
        report["needless_correction_rate_holdout"] = float(np.mean(rejected))
    return som, report
