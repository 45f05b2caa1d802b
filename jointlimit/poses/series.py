"""One joint's recorded orientations (:class:`PoseSeries`) and the errors of the pose
formats: :class:`PoseFileError` and one subclass per format."""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

import numpy as np

from ..errors import Error
from ..geometry.arrays import real_array

__all__ = [
    "PoseSeries",
    "PoseFileError",
    "PoseSeriesError",
    "NPYFileError",
    "CSVFileError",
    "BVHFileError",
    "QposLogError",
    "UNIT_TOLERANCE",
]

#: Largest accepted | |q| - 1 | in a recorded quaternion (rounded files are normal).
UNIT_TOLERANCE = 1e-3


class PoseFileError(Error, ValueError):
    """A pose file is missing, malformed, or lacks the requested joint."""


class PoseSeriesError(Error, ValueError):
    """A :class:`PoseSeries` built from values that are not arrays of numbers of the
    right shapes."""


def _numbers(v, name: str) -> np.ndarray:
    """``v`` as float64, where it holds real numbers (not complex values, dates or text,
    which float64 takes): :func:`~jointlimit.geometry.arrays.real_array`."""
    return real_array(v, f"PoseSeries {name}", PoseSeriesError)


@dataclasses.dataclass(frozen=True, eq=False)
class PoseSeries:
    """One joint's recorded local orientations.

    Attributes:
        quats: ``(N, 4)`` unit quaternions, w first, MuJoCo's Z-up convention.
        times: ``(N,)`` seconds, or None where the format has no times.
        joint: the joint's name ("" if the format has none).
        limb_axis: the limb's direction in the joint's (child) frame, where the format
            tells it (BVH: toward the first child), else None.
        source: the file it came from.
        neutral: the joint orientation at the centre of its valid set, where the file
            tells it (a qpos log of a model with jointlimit's custom numerics), else None.
    """

    quats: np.ndarray
    times: np.ndarray | None = None
    joint: str = ""
    limb_axis: np.ndarray | None = None
    source: str = ""
    neutral: np.ndarray | None = None

    def __post_init__(self):
        """Arrays of numbers of the right shapes (one :class:`PoseSeriesError` naming
        the field otherwise); whether the values can be judged (unit quaternions,
        finite and ordered times) is :func:`~jointlimit.poses.assess`'s and the fits'
        check, which name the problem in their own words."""
        q = _numbers(self.quats, "quats")
        if q.ndim != 2 or q.shape[-1] != 4:
            raise PoseSeriesError(f"PoseSeries quats must have shape (N, 4); got {q.shape}")
        object.__setattr__(self, "quats", q)
        for name, shape in (("times", (len(q),)), ("limb_axis", (3,)), ("neutral", (4,))):
            v = getattr(self, name)
            if v is None:
                continue
            a = _numbers(v, name)
            if a.shape != shape:
                raise PoseSeriesError(f"PoseSeries {name} must have shape {shape}; got {a.shape}")
            object.__setattr__(self, name, a)
        for name in ("joint", "source"):
            if not isinstance(getattr(self, name), str):
                raise PoseSeriesError(
                    f"PoseSeries {name} must be a string; got {getattr(self, name)!r:.60}"
                )

    def __len__(self) -> int:
        return len(self.quats)

    @property
    def digest(self) -> str:
        """SHA-256 (hex) of the orientations as read (float64, little-endian): a map
        learned from them keeps it, so that the file it names can be told from another
        one at the same path."""
        q = np.ascontiguousarray(self.quats, dtype="<f8")
        return hashlib.sha256(q.tobytes()).hexdigest()

    @property
    def frame_time(self) -> float | None:
        """Median spacing of the times (s), or None."""
        if self.times is None or len(self.times) < 2:
            return None
        with np.errstate(over="ignore", invalid="ignore"):  # times near +-1e308
            return float(np.median(np.diff(self.times)))


class NPYFileError(PoseFileError):
    """An ``.npy`` pose file that cannot be read as ``(N, 4)`` quaternions."""


class CSVFileError(PoseFileError):
    """A pose ``.csv`` that cannot be read (header, fields, numbers, times)."""


class BVHFileError(PoseFileError):
    """A ``.bvh`` file that cannot be parsed (hierarchy, motion, frame time)."""


class QposLogError(PoseFileError):
    """A qpos log ``.npz`` (``jointlimit simulate --log``) that cannot be read."""


_FORMAT_ERRORS = {".npy": NPYFileError, ".csv": CSVFileError, ".bvh": BVHFileError}
_FORMAT_ERRORS[".npz"] = QposLogError


def _err(path, msg: str) -> PoseFileError:
    """The error of ``path``'s format (by suffix; BVH text without a file is BVH)."""
    suffix = ".bvh" if str(path) == "<bvh>" else Path(str(path)).suffix.lower()
    return _FORMAT_ERRORS.get(suffix, PoseFileError)(f"{path}: {msg}")


def _checked_quats(q: np.ndarray, path, where: str = "row", numbers=None) -> np.ndarray:
    """Normalise near-unit quaternions; refuse non-finite or far-from-unit ones, naming
    the ``where`` of the first (``numbers[i]``, the file's own numbering of row ``i``
    where given, e.g. a CSV's line numbers; else ``i + 1``)."""

    def at(i) -> int:
        return int(numbers[i]) if numbers is not None else int(i) + 1

    if q.ndim != 2 or q.shape[1] != 4:
        raise _err(path, f"quaternions must have shape (N, 4); got {q.shape}")
    if len(q) == 0:
        raise _err(path, "no poses in the file")
    bad = np.flatnonzero(~np.isfinite(q).all(axis=1))
    if len(bad):
        raise _err(path, f"non-finite quaternion at {where} {at(bad[0])}")
    with np.errstate(over="ignore", invalid="ignore"):  # a huge quaternion: norm inf
        n = np.linalg.norm(q, axis=1)
    off = np.flatnonzero(~(np.abs(n - 1.0) <= UNIT_TOLERANCE))
    if len(off):
        i = off[0]
        raise _err(
            path,
            f"{where} {at(i)}: quaternion {q[i].tolist()} has norm {n[i]:.6g}, "
            f"not unit within {UNIT_TOLERANCE:g}",
        )
    return q / n[:, None]
