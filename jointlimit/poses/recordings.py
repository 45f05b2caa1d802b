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
``.bvh``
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
import dataclasses
import io
import json
import math
from pathlib import Path

import numpy as np

from ..errors import Error
from ..files import (
    MAX_TEXT_BYTES,
    atomic_output,
    load_json,
    read_csv,
    read_npy,
    read_npz,
    read_text,
)
from ..geometry import quaternion as quat

__all__ = [
    "PoseSeries",
    "PoseFileError",
    "NPYFileError",
    "CSVFileError",
    "BVHFileError",
    "QposLogError",
    "UNIT_TOLERANCE",
    "BVH_TO_MUJOCO",
    "load_poses",
    "save_poses_csv",
    "parse_bvh",
    "BVH",
    "read_bvh",
    "euler_to_quat",
    "MAX_POSE_BYTES",
]

#: Largest accepted | |q| - 1 | in a recorded quaternion (rounded files are normal).
UNIT_TOLERANCE = 1e-3
#: Largest array of poses (or qpos) read from a file: 512 MiB (16 million quaternions).
MAX_POSE_BYTES = 512 << 20
#: Most frames a BVH file may declare, and most channels per joint (BVH has at most 6).
MAX_BVH_FRAMES = 10_000_000
MAX_BVH_CHANNELS = 6
#: Longest BVH frame time accepted, in seconds.
MAX_FRAME_TIME = 60.0
#: Largest magnitude of a BVH number (offsets, positions, angles in degrees).
MAX_BVH_VALUE = 1e9
#: The change of basis from BVH's Y-up to MuJoCo's Z-up: +90 degrees about x.
BVH_TO_MUJOCO = np.array([math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0])


class PoseFileError(Error, ValueError):
    """A pose file is missing, malformed, or lacks the requested joint."""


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

    def __len__(self) -> int:
        return len(self.quats)

    @property
    def frame_time(self) -> float | None:
        """Median spacing of the times (s), or None."""
        if self.times is None or len(self.times) < 2:
            return None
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


def _checked_quats(q: np.ndarray, path, where: str = "row") -> np.ndarray:
    """Normalise near-unit quaternions; refuse non-finite or far-from-unit ones."""
    if q.ndim != 2 or q.shape[1] != 4:
        raise _err(path, f"quaternions must have shape (N, 4); got {q.shape}")
    if len(q) == 0:
        raise _err(path, "no poses in the file")
    bad = np.flatnonzero(~np.isfinite(q).all(axis=1))
    if len(bad):
        raise _err(path, f"non-finite quaternion at {where} {bad[0] + 1}")
    n = np.linalg.norm(q, axis=1)
    off = np.flatnonzero(np.abs(n - 1.0) > UNIT_TOLERANCE)
    if len(off):
        i = off[0]
        raise _err(
            path,
            f"{where} {i + 1}: quaternion {q[i].tolist()} has norm {n[i]:.6g}, "
            f"not unit within {UNIT_TOLERANCE:g}",
        )
    return q / n[:, None]


# ---------------------------------------------------------------------------------- NPY
def _load_npy(path: Path) -> PoseSeries:
    a = read_npy(path, lambda m: _err(path, m), max_bytes=MAX_POSE_BYTES)
    if a.dtype.kind not in "fiu":
        raise _err(path, f"expected a numeric (N, 4) array; got dtype {a.dtype}")
    return PoseSeries(_checked_quats(np.asarray(a, dtype=np.float64), path), source=str(path))


# ---------------------------------------------------------------------------------- CSV
CSV_HEADER = ("time", "joint", "w", "x", "y", "z")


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
    if np.any(np.diff(times) < 0):
        i = int(np.flatnonzero(np.diff(times) < 0)[0]) + 1
        raise _err(path, f"line {int(rec[i, 0])}: time goes backwards for joint {name!r}")
    q = rec[:, 2:]
    try:
        q = _checked_quats(q, path)
    except PoseFileError as exc:
        raise _err(path, f"joint {name!r}: {str(exc).split(': ', 1)[1]}") from None
    return PoseSeries(q, times, name, source=str(path))


def _pick_joint(path, joint: str | None, names: list[str]) -> str:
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


# ---------------------------------------------------------------------------------- BVH
_AXES = {"Xrotation": 0, "Yrotation": 1, "Zrotation": 2}
_POS = {"Xposition", "Yposition", "Zposition"}


@dataclasses.dataclass(eq=False)
class _Joint:
    name: str
    parent: int
    offset: np.ndarray
    channels: list[str]
    first_channel: int
    children: list[int] = dataclasses.field(default_factory=list)
    end_offset: np.ndarray | None = None


@dataclasses.dataclass(eq=False)
class BVH:
    """A parsed BVH file.

    Attributes:
        joints: name -> joint (offset, channels, column of its first channel, children).
        motion: ``(frames, channels)`` channel values.
        frame_time: seconds per frame.
    """

    joints: dict[str, _Joint]
    order: list[str]
    motion: np.ndarray
    frame_time: float

    def local_quats(self, joint: str) -> np.ndarray:
        """``(frames, 4)`` rotation of ``joint`` relative to its parent, BVH axes."""
        j = self._joint(joint)
        rot = [(c, j.first_channel + i) for i, c in enumerate(j.channels) if c in _AXES]
        if not rot:
            return quat.identity((len(self.motion),))
        axes = "".join("XYZ"[_AXES[c]] for c, _ in rot)
        angles = np.deg2rad(self.motion[:, [col for _, col in rot]])
        return euler_to_quat(angles, axes)

    def limb_axis(self, joint: str) -> np.ndarray | None:
        """Unit direction from ``joint`` toward its first child (or end site), BVH axes."""
        j = self._joint(joint)
        if j.children:
            v = self.joints[self.order[j.children[0]]].offset
        elif j.end_offset is not None:
            v = j.end_offset
        else:
            return None
        n = np.linalg.norm(v)
        return v / n if n > 1e-12 else None

    def _joint(self, name: str) -> _Joint:
        if name not in self.joints:
            raise PoseFileError(f"unknown joint {name!r}; the file has {', '.join(self.order)}")
        return self.joints[name]


def euler_to_quat(angles: np.ndarray, axes: str) -> np.ndarray:
    """Quaternions of rotations composed in the listed order: ``axes="ZXY"`` gives
    ``R = Rz(a0) Rx(a1) Ry(a2)`` (BVH's convention; intrinsic rotations)."""
    angles = np.asarray(angles, dtype=np.float64)
    out = quat.identity(angles.shape[:-1])
    for i, ax in enumerate(axes):
        e = np.zeros(3)
        e["XYZ".index(ax)] = 1.0
        out = quat.multiply(out, quat.from_axis_angle(e, angles[..., i]))
    return out


def parse_bvh(text: str, path="<bvh>") -> BVH:
    """Parse BVH text. Errors name the line."""
    lines = text.splitlines()
    tokens: list[tuple[int, str]] = []
    motion_line = None
    for lineno, line in enumerate(lines, start=1):
        if line.strip().upper() == "MOTION":
            motion_line = lineno
            break
        tokens.extend((lineno, t) for t in line.split())
    if not tokens or tokens[0][1] != "HIERARCHY":
        raise _err(path, "line 1: a BVH file starts with HIERARCHY")
    if motion_line is None:
        raise _err(path, "no MOTION section")
    joints: dict[str, _Joint] = {}
    order: list[str] = []
    stack: list[int] = []
    pos = 1
    n_channels = 0

    def take(expect: str | None = None) -> tuple[int, str]:
        nonlocal pos
        if pos >= len(tokens):
            raise _err(path, f"line {motion_line}: the hierarchy ends early")
        tok = tokens[pos]
        pos += 1
        if expect is not None and tok[1] != expect:
            raise _err(path, f"line {tok[0]}: expected {expect!r}, got {tok[1]!r}")
        return tok

    def number(tok) -> float:
        try:
            v = float(tok[1])
        except ValueError:
            raise _err(path, f"line {tok[0]}: expected a number, got {tok[1]!r}") from None
        if not math.isfinite(v):
            raise _err(path, f"line {tok[0]}: non-finite number {tok[1]!r}")
        if abs(v) > MAX_BVH_VALUE:
            raise _err(path, f"line {tok[0]}: {tok[1]!r} is beyond +-{MAX_BVH_VALUE:g}")
        return v

    while pos < len(tokens):
        line, word = take()
        if word in ("ROOT", "JOINT"):
            if word == "ROOT" and stack:
                raise _err(path, f"line {line}: ROOT inside another joint")
            _, name = take()
            if name in joints:
                raise _err(path, f"line {line}: joint {name!r} appears twice")
            take("{")
            take("OFFSET")
            offset = np.array([number(take()) for _ in range(3)])
            cl, kw = take()
            if kw != "CHANNELS":
                raise _err(path, f"line {cl}: joint {name!r} needs CHANNELS after OFFSET")
            count_tok = take()
            try:
                count = int(count_tok[1])
            except ValueError:
                raise _err(path, f"line {count_tok[0]}: channel count must be an integer") from None
            if not 0 <= count <= MAX_BVH_CHANNELS:
                raise _err(
                    path, f"line {count_tok[0]}: channel count must be 0 to {MAX_BVH_CHANNELS}"
                )
            chans = [take()[1] for _ in range(count)]
            unknown = [c for c in chans if c not in _AXES and c not in _POS]
            if unknown:
                raise _err(path, f"line {cl}: joint {name!r} has unknown channels {unknown}")
            parent = stack[-1] if stack else -1
            joints[name] = _Joint(name, parent, offset, chans, n_channels)
            n_channels += count
            if parent >= 0:
                joints[order[parent]].children.append(len(order))
            order.append(name)
            stack.append(len(order) - 1)
        elif word == "End":
            take("Site")
            take("{")
            take("OFFSET")
            end = np.array([number(take()) for _ in range(3)])
            take("}")
            if stack:
                joints[order[stack[-1]]].end_offset = end
        elif word == "}":
            if not stack:
                raise _err(path, f"line {line}: unbalanced '}}'")
            stack.pop()
        else:
            raise _err(path, f"line {line}: unexpected {word!r} in the hierarchy")
    if stack:
        raise _err(path, f"line {motion_line}: the hierarchy is not closed")
    if not joints:
        raise _err(path, "no joints in the hierarchy")
    # MOTION
    rest = lines[motion_line:]
    if len(rest) < 2:
        raise _err(path, f"line {motion_line + 1}: MOTION needs 'Frames:' and 'Frame Time:'")
    frames = _header_value(rest[0], "Frames:", path, motion_line + 1, int)
    frame_time = _header_value(rest[1], "Frame Time:", path, motion_line + 2, float)
    if not 1 <= frames <= MAX_BVH_FRAMES:
        raise _err(
            path, f"line {motion_line + 1}: Frames must be 1 to {MAX_BVH_FRAMES}; got {frames}"
        )
    if not (math.isfinite(frame_time) and 0 < frame_time <= MAX_FRAME_TIME):
        raise _err(
            path,
            f"line {motion_line + 2}: Frame Time must be a number > 0 and <= "
            f"{MAX_FRAME_TIME:g} s; got {frame_time}",
        )
    rows = []
    for k, line in enumerate(rest[2:], start=motion_line + 3):
        if not line.strip():
            continue
        parts = line.split()
        if len(parts) != n_channels:
            raise _err(
                path, f"line {k}: {len(parts)} values, but the hierarchy has {n_channels} channels"
            )
        try:
            rows.append([float(v) for v in parts])
        except ValueError:
            bad = next(v for v in parts if not _is_float(v))
            raise _err(path, f"line {k}: non-numeric value {bad!r}") from None
    if len(rows) != frames:
        raise _err(
            path,
            f"line {motion_line + 1}: the file declares {frames} frames but has {len(rows)} "
            "(truncated?)",
        )
    motion = np.array(rows)
    if not np.all(np.isfinite(motion)):
        raise _err(path, "non-finite channel value in the motion")
    if np.any(np.abs(motion) > MAX_BVH_VALUE):
        k = int(np.flatnonzero(np.any(np.abs(motion) > MAX_BVH_VALUE, axis=1))[0])
        raise _err(path, f"frame {k + 1}: a channel value beyond +-{MAX_BVH_VALUE:g}")
    return BVH(joints, order, motion, frame_time)


def _is_float(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def _header_value(line: str, key: str, path, lineno: int, kind):
    s = line.strip()
    if not s.startswith(key):
        raise _err(path, f"line {lineno}: expected {key!r}")
    try:
        return kind(s[len(key) :].strip())
    except ValueError:
        raise _err(
            path, f"line {lineno}: {key} needs a number, got {s[len(key) :].strip()!r}"
        ) from None


def bvh_to_mujoco(q: np.ndarray) -> np.ndarray:
    """Express BVH-axis rotations in MuJoCo's Z-up axes: ``C q C*``."""
    return quat.multiply(quat.multiply(BVH_TO_MUJOCO, q), quat.conjugate(BVH_TO_MUJOCO))


def read_bvh(path) -> BVH:
    """Parse the BVH file ``path`` (bounded in size; errors name the file and line)."""
    path = Path(path)
    return parse_bvh(read_text(path, lambda m: _err(path, m), max_bytes=MAX_TEXT_BYTES), path)


def _load_bvh(path: Path, joint: str | None) -> PoseSeries:
    bvh = read_bvh(path)
    if joint is None:
        raise _err(path, f"a BVH file holds many joints; choose one of {', '.join(bvh.order)}")
    try:
        q_bvh = bvh.local_quats(joint)
        axis = bvh.limb_axis(joint)
    except PoseFileError as exc:
        raise _err(path, str(exc)) from None
    q = quat.canonical(bvh_to_mujoco(q_bvh))
    if axis is not None:
        axis = quat.rotate(BVH_TO_MUJOCO, axis)
    times = np.arange(len(q)) * bvh.frame_time
    return PoseSeries(q, times, joint, axis, str(path))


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
    a = np.asarray(v, dtype=np.float64)
    if np.linalg.norm(a) < 1e-9:
        raise err(f"meta {key!r} of joint {joint!r} is a zero vector")
    return a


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
    path = Path(path)
    if not path.is_file():
        raise _err(path, "no such pose file")
    suffix = path.suffix.lower()
    if suffix == ".npy":
        return _load_npy(path)
    if suffix == ".csv":
        return _load_csv(path, joint)
    if suffix == ".bvh":
        return _load_bvh(path, joint)
    if suffix == ".npz":
        return _load_qpos_log(path, joint)
    raise _err(path, f"unknown pose format {suffix!r}; use .npy, .csv, .bvh or a qpos log .npz")
