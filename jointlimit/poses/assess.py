"""Say of each recorded arm pose whether it is anatomically valid, by how much it is not,
and what the nearest valid pose is.

:func:`assess` takes a limiter (an analytic :class:`~jointlimit.geometry.cone.SwingCone` or a
:class:`~jointlimit.som.limiter.SOMLimiter`, for instance one learned from recordings) and a
joint's local orientations, expressed in the joint's frame; ``limb_axis`` and ``neutral``
place the limiter's map frame in it with :class:`jointlimit.geometry.frames.JointFrame`,
as :class:`jointlimit.runtime.attach.JointLimit` does for a simulation.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import Error
from ..geometry import quaternion as quat
from ..geometry.arrays import real_array
from ..geometry.frames import JointFrame
from ..som.limiter import Limiter, limiter_axis, limiter_problem
from .recordings import MAX_TIME_S, PoseSeries

__all__ = [
    "PoseReport",
    "assess",
    "longest_run",
    "longest_span",
    "AssessError",
    "AssessTypeError",
]


class AssessError(Error, ValueError):
    """Poses or times that cannot be judged (wrong shape, none, non-finite or decreasing
    times)."""


class AssessTypeError(Error, TypeError):
    """``assess`` was given something that is not a limiter (a ``TypeError``)."""


@dataclasses.dataclass(frozen=True, eq=False)
class PoseReport:
    """Per-pose verdicts and their summary.

    Attributes:
        valid: ``(N,)`` bool.
        violation_deg: ``(N,)`` degrees beyond the limiter's boundary (0 where valid).
        corrected: ``(N, 4)`` nearest valid orientation (the pose itself where valid).
        correction_deg: ``(N,)`` rotation angle from each pose to its correction.
        times: ``(N,)`` seconds, or None.
        summary: ``n_poses``, ``invalid_fraction``, ``violation_deg_max``,
            ``violation_deg_mean``, ``longest_invalid_frames`` (the longest run of
            invalid frames) and ``longest_invalid_s`` (the longest invalid stretch in
            seconds, each frame lasting until the next; None without times).
    """

    valid: np.ndarray
    violation_deg: np.ndarray
    corrected: np.ndarray
    correction_deg: np.ndarray
    times: np.ndarray | None
    summary: dict

    def rows(self) -> list[dict]:
        """One dict per pose, for CSV."""
        out = []
        for i in range(len(self.valid)):
            out.append(
                {
                    "frame": i,
                    "time": None if self.times is None else float(self.times[i]),
                    "valid": bool(self.valid[i]),
                    "violation_deg": float(self.violation_deg[i]),
                    "correction_deg": float(self.correction_deg[i]),
                    **{
                        f"corrected_{c}": float(v)
                        for c, v in zip("wxyz", self.corrected[i], strict=True)
                    },
                }
            )
        return out


def longest_run(mask: np.ndarray) -> tuple[int, int]:
    """Length and start index of the longest run of True in a 1-D bool array."""
    best, start, cur, cur_start = 0, 0, 0, 0
    for i, v in enumerate(np.asarray(mask, dtype=bool)):
        if v:
            if cur == 0:
                cur_start = i
            cur += 1
            if cur > best:
                best, start = cur, cur_start
        else:
            cur = 0
    return best, start


def longest_span(mask: np.ndarray, times: np.ndarray) -> float:
    """Seconds of the longest run of True in ``mask``, each frame lasting until the next
    one's time (the last frame the median interval): on uneven sampling the longest run
    in seconds need not be the longest in frames. ``times`` ``(N,)``, N >= 2, not
    decreasing."""
    mask = np.asarray(mask)
    times = real_array(times, "times", AssessError, what="numbers")
    if mask.ndim != 1 or times.shape != mask.shape or len(mask) < 2:
        raise AssessError(
            f"mask and times must be 1-D of one length, at least 2; got {mask.shape} and "
            f"{times.shape}"
        )
    steps = np.diff(times)
    if not (np.all(np.isfinite(times)) and np.all(steps >= 0.0)):
        raise AssessError("times must be finite and must not decrease")
    lasting = np.append(steps, np.median(steps))
    best = cur = 0.0
    for bad, dt in zip(np.asarray(mask, dtype=bool), lasting, strict=True):
        cur = cur + float(dt) if bad else 0.0
        best = max(best, cur)
    return best


def assess(limiter: Limiter, poses, times=None, *, limb_axis=None, neutral=None) -> PoseReport:
    """Judge each pose with ``limiter``.

    Args:
        limiter: the limiter (its ``violation`` is the distance beyond its boundary).
        poses: ``(N, 4)`` unit quaternions or a :class:`~jointlimit.poses.PoseSeries`.
        times: ``(N,)`` seconds (taken from the series if omitted).
        limb_axis: the limb's direction in the joint's frame (default: the series' limb
            axis, else the limiter's own axis).
        neutral: the joint orientation at the centre of the valid set (default: the
            series' neutral, else the identity).
    """
    if isinstance(poses, PoseSeries):
        times = poses.times if times is None else times
        limb_axis = poses.limb_axis if limb_axis is None else limb_axis
        neutral = poses.neutral if neutral is None else neutral
        poses = poses.quats
    q = quat.as_unit(poses, name="poses")
    if q.ndim != 2 or len(q) == 0:
        raise AssessError(f"poses must have shape (N, 4) with N >= 1; got {q.shape}")
    if times is not None:
        times = real_array(times, "times", AssessError, what=f"{len(q)} finite numbers")
        if times.shape != (len(q),) or not np.all(np.isfinite(times)):
            raise AssessError(f"times must be {len(q)} finite numbers; got shape {times.shape}")
        if np.any(np.abs(times) > MAX_TIME_S):
            worst = float(times[np.argmax(np.abs(times))])
            raise AssessError(
                f"times must lie within ±{MAX_TIME_S:g} s, as the pose files' do; got "
                f"{worst:g} (spans of such times overflow)"
            )
        back = np.flatnonzero(times[1:] < times[:-1])  # compared, not subtracted
        if len(back):
            raise AssessError(f"times must not decrease; frame {int(back[0]) + 2} goes back")
    problem = limiter_problem(limiter)
    if problem:
        raise AssessTypeError(problem)
    axis = limiter_axis(limiter)
    frame = JointFrame(
        axis if limb_axis is None else limb_axis,
        quat.identity() if neutral is None else neutral,
        axis,
    )
    qm = frame.to_map(q)
    valid = np.asarray(limiter.is_valid(qm), dtype=bool)
    violation = np.where(valid, 0.0, np.asarray(limiter.violation(qm), dtype=np.float64))
    corrected = frame.correct(limiter, q)
    moved = np.rad2deg(quat.geodesic_angle(q, corrected))
    n_bad, _ = longest_run(~valid)
    seconds = None
    if times is not None and len(times) > 1:
        seconds = longest_span(~valid, times)
    summary = {
        "n_poses": int(len(q)),
        "invalid_fraction": float(np.mean(~valid)),
        "violation_deg_max": float(violation.max()),
        "violation_deg_mean": float(violation.mean()),
        "longest_invalid_frames": int(n_bad),
        "longest_invalid_s": seconds,
    }
    return PoseReport(valid, violation, corrected, moved, times, summary)
