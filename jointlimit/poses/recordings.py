"""Recorded joint orientations in and out: NPY, CSV, BVH and MuJoCo qpos logs.

Everything loads to a :class:`PoseSeries`: ``(N, 4)`` unit quaternions (w first) of one
joint's *local* orientation (relative to its parent), with timestamps where the format
has them.

Formats (by file suffix):

``.npy``
    an ``(N, 4)`` float array of quaternions (no times).
``.csv``
    a header ``time,joint,w,x,y,z`` then one row per sample; several joints may be
    interleaved (``joint=`` picks one). Time is in seconds.
``.bvh`` (parsed by :mod:`jointlimit.poses.bvh`)
    Biovision hierarchy and motion. Each joint's rotation channels are composed in the
    order the file lists them (``Zrotation Xrotation Yrotation`` means
    ``R = Rz Rx Ry``, angles in degrees), which is the joint's rotation relative to its
    parent. BVH is Y-up; the result is expressed in MuJoCo's Z-up convention by the
    fixed change of basis ``C`` = +90° about x (BVH ``+y`` up becomes ``+z``, BVH ``+z``
    forward becomes ``-y``): ``q_mujoco = C q_bvh C*``. The joint's limb axis (toward its
    first child) is converted the same way and reported.
``.npz`` written by ``jointlimit simulate --log``
    MuJoCo ``qpos`` over time with the governed ball joints' addresses.

Quaternions more than :data:`UNIT_TOLERANCE` from unit length are errors naming the row;
within it they are normalised. Every format is read through the bounded readers of
:mod:`jointlimit.files` (headers checked before allocation, content checked against the
suffix, no more than :data:`MAX_POSE_BYTES` of poses, JSON depth- and size-limited, CSV
fields of at most :data:`jointlimit.files.MAX_CSV_FIELD` characters). Malformed files
raise the format's subclass of :class:`PoseFileError` (:class:`NPYFileError`,
:class:`CSVFileError`, :class:`BVHFileError`, :class:`QposLogError`) naming the file and
the line, entry or joint.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import numpy as np

from ..files import atomic_output, checked_input, load_json, read_csv, read_npy, read_npz
from . import series
from .bvh import (
    BVH,
    BVH_TO_MUJOCO,
    MAX_BVH_CHANNELS,
    MAX_BVH_FRAMES,
    MAX_BVH_VALUE,
    MAX_FRAME_TIME,
    bvh_to_mujoco,
    euler_to_quat,
    load_bvh,
    parse_bvh,
    read_bvh,
)
from .series import *  # noqa: F403 (the series and the format errors: series.__all__)
from .series import PoseFileError, PoseSeries, _checked_quats, _err

__all__ = [
    *series.__all__,  # the series and the format errors, re-exported
    "BVH_TO_MUJOCO",
    "load_poses",
    "save_poses_csv",
    "parse_bvh",
    "BVH",
    "read_bvh",
    "euler_to_quat",
    "MAX_POSE_BYTES",
    "MAX_BVH_CHANNELS",
    "MAX_BVH_FRAMES",
    "MAX_BVH_VALUE",
    "MAX_FRAME_TIME",
    "bvh_to_mujoco",
    "save_qpos_log",
]

#: Largest array of poses (or qpos) read from a file: 512 MiB (16 million quaternions).
MAX_POSE_BYTES = 512 << 20


# ---------------------------------------------------------------------------------- NPY
def _load_npy(path: Path) -> PoseSeries:
    a = read_npy(path, lambda m: _err(path, m), max_bytes=MAX_POSE_BYTES)
    if a.dtype.kind not in "fiu":
        raise _err(path, f"expected a numeric (N, 4) array; got dtype {a.dtype}")
    return PoseSeries(_checked_quats(np.asarray(a, dtype=np.float64), path), source=str(path))


# ---------------------------------------------------------------------------------- CSV
CSV_HEADER = ("time", "joint", "w", "x", "y", "z")
#: Largest magnitude of a recorded time (seconds): a Unix time stamp fits many times
#: over; beyond it, differences of times overflow what plots and rates can use.
MAX_TIME_S = 1e12


def _load_csv(path: Path, joint: str | None) -> PoseSeries:
    header, rows = read_csv(path, lambda m: _err(path, m))
    if tuple(header) != CSV_HEADER:
        raise _err(path, f"line 1: header must be {','.join(CSV_HEADER)}; got {','.join(header)}")
    data: dict[str, list] = {}
    for lineno, row in rows:
        if len(row) != 6:
            raise _err(path, f"line {lineno}: expected 6 fields, got {len(row)}")
        try:
            t, w, x, y, z = (float(row[i]) for i in (0, 2, 3, 4, 5))
        except ValueError:
            raise _err(path, f"line {lineno}: non-numeric value in {row}") from None
        data.setdefault(row[1].strip(), []).append((lineno, t, w, x, y, z))
    if not data:
        raise _err(path, "no poses in the file")
    name = _pick_joint(path, joint, list(data))
    rec = np.array(data[name], dtype=np.float64)
    times = rec[:, 1]
    if not np.all(np.isfinite(times)):
        raise _err(path, "non-finite time")
    far = np.flatnonzero(np.abs(times) > MAX_TIME_S)
    if len(far):
        raise _err(
            path,
            f"line {int(rec[far[0], 0])}: time {times[far[0]]:g} s is beyond "
            f"±{MAX_TIME_S:g} s (about 31,700 years), not a recording's clock",
        )
    back = np.flatnonzero(times[1:] < times[:-1])  # compared, not subtracted (no overflow)
    if len(back):
        i = int(back[0]) + 1
        raise _err(path, f"line {int(rec[i, 0])}: time goes backwards for joint {name!r}")
    q = rec[:, 2:]
    try:
        q = _checked_quats(q, path, "line", numbers=rec[:, 0])
    except PoseFileError as exc:
        raise _err(path, f"joint {name!r}: {str(exc).split(': ', 1)[1]}") from None
    return PoseSeries(q, times, name, source=str(path))


def _pick_joint(path, joint: str | None, names: list[str]) -> str:
    if not names:
        raise _err(path, "the file names no joint")
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise _err(path, f"the file names joint {twice[0]!r} {names.count(twice[0])} times")
    if joint is None:
        if len(names) == 1:
            return names[0]
        raise _err(path, f"the file has several joints ({', '.join(names)}); choose one")
    if joint not in names:
        raise _err(path, f"unknown joint {joint!r}; the file has {', '.join(names)}")
    return joint


def save_poses_csv(path, poses: PoseSeries | dict[str, PoseSeries]) -> Path:
    """Write one or several joints' series as CSV (``time,joint,w,x,y,z``), atomically.

    Series without times are written with times 0, 1, 2, ... frames.
    """
    series = poses if isinstance(poses, dict) else {poses.joint or "joint": poses}
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_HEADER)
    for name, s in series.items():
        times = s.times if s.times is not None else np.arange(len(s), dtype=float)
        for t, q in zip(times, s.quats, strict=True):
            w.writerow([repr(float(t)), name, *(repr(float(v)) for v in q)])
    path = Path(path)
    with atomic_output(path, "w") as f:
        f.write(buf.getvalue())
    return path


# ------------------------------------------------------------------------ qpos log (npz)
def _load_qpos_log(path: Path, joint: str | None) -> PoseSeries:
    def err(m: str) -> PoseFileError:
        return _err(path, m)

    z = read_npz(path, err, max_bytes=MAX_POSE_BYTES)
    missing = [k for k in ("qpos", "joints", "qposadr", "time") if k not in z]
    if missing:
        raise err(
            "not a qpos log (needs 'qpos', 'joints', 'qposadr', 'time'; "
            f"missing {', '.join(repr(k) for k in missing)})"
        )
    qpos, joints, adr, times = z["qpos"], z["joints"], z["qposadr"], z["time"]
    if joints.ndim != 1 or joints.dtype.kind != "U":
        raise err(f"entry 'joints' must be a 1-d array of names; got {joints.dtype} {joints.shape}")
    if adr.ndim != 1 or adr.dtype.kind not in "iu":
        raise err(f"entry 'qposadr' must be a 1-d integer array; got {adr.dtype} {adr.shape}")
    if qpos.ndim != 2 or qpos.dtype.kind not in "fiu":
        raise err(f"entry 'qpos' must be a 2-d numeric array; got {qpos.dtype} {qpos.shape}")
    if times.ndim != 1 or times.dtype.kind not in "fiu" or not np.all(np.isfinite(times)):
        raise err(f"entry 'time' must be a 1-d array of finite numbers; got {times.shape}")
    t = np.asarray(times, dtype=np.float64)
    if np.any(np.abs(t) > MAX_TIME_S):
        i = int(np.argmax(np.abs(t) > MAX_TIME_S))
        raise err(f"entry 'time' at frame {i}: {t[i]:g} s is beyond ±{MAX_TIME_S:g} s")
    back = np.flatnonzero(t[1:] < t[:-1])  # compared, not subtracted (no overflow)
    if len(back):
        i = int(back[0]) + 1
        raise err(
            f"entry 'time' goes backwards at frame {i + 1} ({float(times[i - 1]):g} s, then "
            f"{float(times[i]):g} s)"
        )
    names = [str(n) for n in joints]
    meta: dict = {}
    if "meta" in z:
        m = z["meta"]
        if m.shape != () or m.dtype.kind != "U":
            raise err(f"entry 'meta' must be a string; got dtype {m.dtype} shape {m.shape}")
        meta = load_json(str(m), err, what="entry 'meta'")
    if adr.shape != (len(names),):
        raise err(f"{len(names)} joints but {adr.size} qpos addresses")
    name = _pick_joint(path, joint, names)
    a = int(adr[names.index(name)])
    if a < 0 or qpos.shape[1] < a + 4 or times.shape != (len(qpos),):
        raise err(f"qpos {qpos.shape} and time {times.shape} do not fit joint {name!r}")
    axis = _meta_vector(meta, "limb_axis", name, 3, err)
    neutral = _meta_vector(meta, "neutral", name, 4, err)
    return PoseSeries(
        _checked_quats(np.asarray(qpos[:, a : a + 4], dtype=np.float64), path),
        np.asarray(times, dtype=np.float64),
        name,
        axis,
        str(path),
        neutral,
    )


def _meta_vector(meta: dict, key: str, joint: str, n: int, err) -> np.ndarray | None:
    table = meta.get(key, {})
    if not isinstance(table, dict):
        raise err(f"meta {key!r} must be an object of joint names")
    v = table.get(joint)
    if v is None:
        return None
    ok = (
        isinstance(v, list)
        and len(v) == n
        and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)
    )
    if not ok or not all(math.isfinite(x) for x in v):
        raise err(f"meta {key!r} of joint {joint!r} must be {n} finite numbers; got {v!r}")
    length = math.sqrt(math.fsum(float(x) * float(x) for x in v))
    if not math.isfinite(length):
        raise err(f"meta {key!r} of joint {joint!r} is too long to normalise; got {v!r}")
    if length < 1e-9:
        raise err(f"meta {key!r} of joint {joint!r} is a zero vector")
    return np.asarray(v, dtype=np.float64)


def save_qpos_log(path, times, qpos, joints: dict[str, int], meta: dict | None = None) -> Path:
    """Write a MuJoCo trajectory: ``time (T,)``, ``qpos (T, nq)``, governed ball joints
    and their qpos addresses (read back by :func:`load_poses`)."""
    path = Path(path)
    with atomic_output(path) as f:
        np.savez(
            f,
            time=np.asarray(times, dtype=np.float64),
            qpos=np.asarray(qpos, dtype=np.float64),
            joints=np.array(list(joints)),
            qposadr=np.array(list(joints.values())),
            meta=np.array(json.dumps(meta or {})),
        )
    return path


# ---------------------------------------------------------------------------- dispatch
def load_poses(path, joint: str | None = None) -> PoseSeries:
    """Load one joint's local orientations from ``path`` (format from the suffix).

    Raises:
        PoseFileError: missing file, unknown format or joint, malformed contents.
    """
    path = checked_input(path, "pose", lambda p, m: PoseFileError(m) if p is None else _err(p, m))
    suffix = path.suffix.lower()
    if suffix == ".npy":
        return _load_npy(path)
    if suffix == ".csv":
        return _load_csv(path, joint)
    if suffix == ".bvh":
        return load_bvh(path, joint)
    if suffix == ".npz":
        return _load_qpos_log(path, joint)
    raise _err(path, f"unknown pose format {suffix!r}; use .npy, .csv, .bvh or a qpos log .npz")
