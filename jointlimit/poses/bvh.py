"""Biovision hierarchy (BVH) files: parsing, bounded, and one joint's orientations.

Each joint's rotation channels are composed in the order the file lists them
(``Zrotation Xrotation Yrotation`` means ``R = Rz Rx Ry``, angles in degrees), which is
the joint's rotation relative to its parent. BVH is Y-up; results are expressed in
MuJoCo's Z-up convention by the fixed change of basis :data:`BVH_TO_MUJOCO`. Errors are
:class:`~jointlimit.poses.series.BVHFileError` naming the file and line. Bounds:
:data:`MAX_BVH_FRAMES` frames, :data:`MAX_BVH_CHANNELS` channels a joint, numbers within
+-:data:`MAX_BVH_VALUE`, a frame time in (0, :data:`MAX_FRAME_TIME`] seconds, and the
text size limit of :func:`jointlimit.files.read_text`.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from pathlib import Path

import numpy as np

from ..files import MAX_TEXT_BYTES, read_text
from ..geometry import quaternion as quat
from .series import PoseFileError, PoseSeries, _err

__all__ = [
    "BVH",
    "BVH_TO_MUJOCO",
    "MAX_BVH_CHANNELS",
    "MAX_BVH_FRAMES",
    "MAX_BVH_VALUE",
    "MAX_FRAME_TIME",
    "bvh_to_mujoco",
    "euler_to_quat",
    "load_bvh",
    "parse_bvh",
    "read_bvh",
]

#: Most frames a BVH file may declare, and most channels per joint (BVH has at most 6).
MAX_BVH_FRAMES = 10_000_000
MAX_BVH_CHANNELS = 6
#: Longest BVH frame time accepted, in seconds.
MAX_FRAME_TIME = 60.0
#: Largest magnitude of a BVH number (offsets, positions, angles in degrees).
MAX_BVH_VALUE = 1e9
#: The change of basis from BVH's Y-up to MuJoCo's Z-up: +90 degrees about x.
BVH_TO_MUJOCO = np.array([math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0])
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
        """Unit direction from ``joint`` toward its first child away from it (a child
        at the joint itself, offset zero, points nowhere: the next one is taken), else
        its end site, in BVH axes; None where none lies away from the joint."""
        j = self._joint(joint)
        offsets = [self.joints[self.order[c]].offset for c in j.children]
        if j.end_offset is not None:
            offsets.append(j.end_offset)
        for v in offsets:
            n = np.linalg.norm(v)
            if n > 1e-12:
                return v / n
        return None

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
            + ("(truncated?)" if len(rows) < frames else "(fix its Frames: line)"),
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
    s = " ".join(line.split(None, key.count(" ")))  # "Frame\tTime:" is "Frame Time:"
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


def load_bvh(path, joint: str | None) -> PoseSeries:
    """One joint's local orientations (MuJoCo axes), times and limb axis from a BVH file."""
    path = Path(path)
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
    else:  # said, not left to a default in silence
        warnings.warn(
            f"{path}: joint {joint!r} has no child or end site away from it to give its "
            "limb axis; the default axis is used (pass --limb-axis / limb_axis= to set it)",
            stacklevel=2,
        )
    times = np.arange(len(q)) * bvh.frame_time
    return PoseSeries(q, times, joint, axis, str(path))
