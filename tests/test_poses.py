"""Recorded poses: every file format in and out, BVH against SciPy, malformed files,
pose assessment against known violations, maps learned from recordings, and the
``poses`` / ``train --from`` / ``plot`` / ``simulate --log`` commands end to end."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jointlimit.cli import main
from jointlimit.geometry import quaternion as quat
from jointlimit.geometry.cone import SwingCone
from jointlimit.poses.assess import PoseReport, assess, longest_run, longest_span
from jointlimit.poses.learn import fit_recorded_map
from jointlimit.poses.recordings import (
    BVH_TO_MUJOCO,
    UNIT_TOLERANCE,
    PoseFileError,
    PoseSeries,
    euler_to_quat,
    load_poses,
    parse_bvh,
    save_poses_csv,
    save_qpos_log,
)
from jointlimit.som.fit import fit_cone_map
from jointlimit.som.limiter import SOMLimiter
from jointlimit.som.maps import load_map, save_map
from jointlimit.som.network import SOMConfig

# CMU Graphics Lab Motion Capture Database, subject 131 trial 01 (tests/data/README.md)
CMU = Path(__file__).resolve().parent / "data" / "cmu_131_01.bvh"
PNG = b"\x89PNG\r\n\x1a\n"


# ------------------------------------------------------------------------------ helpers
def random_unit_quats(n: int, seed: int = 0) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def same_rotation(a, b, atol: float) -> bool:
    """Quaternions equal up to sign, each row."""
    a, b = np.asarray(a), np.asarray(b)
    d = np.minimum(np.abs(a - b).max(axis=-1), np.abs(a + b).max(axis=-1))
    return bool(np.all(d < atol))


def scipy_wxyz(r: Rotation) -> np.ndarray:
    xyzw = r.as_quat()
    return np.concatenate([xyzw[..., 3:], xyzw[..., :3]], axis=-1)


C_SCIPY = Rotation.from_euler("x", 90, degrees=True)  # BVH Y-up -> MuJoCo Z-up


def elementary(axis: str, deg: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices about one coordinate axis, written out by hand."""
    t = np.deg2rad(deg)
    c, s = np.cos(t), np.sin(t)
    one, zero = np.ones_like(t), np.zeros_like(t)
    rows = {
        "X": [[one, zero, zero], [zero, c, -s], [zero, s, c]],
        "Y": [[c, zero, s], [zero, one, zero], [-s, zero, c]],
        "Z": [[c, -s, zero], [s, c, zero], [zero, zero, one]],
    }[axis]
    return np.moveaxis(np.array(rows), [0, 1], [-2, -1])


# A small skeleton: a 6-channel root with two children; the first child's rotation
# channels are ordered Z X Y, its own child X Y Z (with an End Site).
SHOULDER_OFFSET = (1.5, 2.0, -0.25)
ELBOW_OFFSET = (0.0, -3.0, 0.75)
HAND_END = (0.2, -1.0, 0.4)
FRAME_TIME = 0.04
N_FRAMES = 7
BVH_HIERARCHY = f"""HIERARCHY
ROOT Hips
{{
  OFFSET 0.0 0.0 0.0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
  JOINT Shoulder
  {{
    OFFSET {" ".join(map(str, SHOULDER_OFFSET))}
    CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT Elbow
    {{
      OFFSET {" ".join(map(str, ELBOW_OFFSET))}
      CHANNELS 3 Xrotation Yrotation Zrotation
      End Site
      {{
        OFFSET {" ".join(map(str, HAND_END))}
      }}
    }}
  }}
  JOINT Leg
  {{
    OFFSET -1.0 -1.0 0.0
    CHANNELS 3 Yrotation Zrotation Xrotation
    End Site
    {{
      OFFSET 0.0 -4.0 0.0
    }}
  }}
}}
"""
N_CHANNELS = 15
# column of each joint's first rotation channel, and its order
ROT_COLUMNS = {"Hips": (3, "ZYX"), "Shoulder": (6, "ZXY"), "Elbow": (9, "XYZ"), "Leg": (12, "YZX")}


def bvh_motion(seed: int = 1, frames: int = N_FRAMES) -> np.ndarray:
    rng = np.random.default_rng(seed)
    m = rng.uniform(-170.0, 170.0, size=(frames, N_CHANNELS))
    m[:, :3] = rng.uniform(-10.0, 10.0, size=(frames, 3))  # root position
    return m


def bvh_text(motion: np.ndarray, frame_time: float = FRAME_TIME) -> str:
    rows = "\n".join(" ".join(repr(float(v)) for v in row) for row in motion)
    return f"{BVH_HIERARCHY}MOTION\nFrames: {len(motion)}\nFrame Time: {frame_time!r}\n{rows}\n"


@pytest.fixture
def bvh_file(tmp_path):
    motion = bvh_motion()
    path = tmp_path / "skeleton.bvh"
    path.write_text(bvh_text(motion))
    return path, motion


def error_of(path, joint=None) -> str:
    with pytest.raises(PoseFileError) as info:
        load_poses(path, joint)
    return str(info.value)


# --------------------------------------------------------------------- round trips: NPY
def test_npy_round_trip(tmp_path):
    q = random_unit_quats(50, seed=3)
    path = tmp_path / "q.npy"
    np.save(path, q)
    s = load_poses(path)
    assert isinstance(s, PoseSeries) and len(s) == 50
    np.testing.assert_allclose(s.quats, q / np.linalg.norm(q, axis=1)[:, None], atol=1e-12)
    assert s.times is None and s.frame_time is None and s.limb_axis is None
    assert s.source == str(path)


def test_npy_near_unit_is_normalised(tmp_path):
    q = random_unit_quats(10, seed=4) * (1.0 + 0.5 * UNIT_TOLERANCE)
    path = tmp_path / "q.npy"
    np.save(path, q.astype(np.float32))
    s = load_poses(path)
    np.testing.assert_allclose(np.linalg.norm(s.quats, axis=1), 1.0, atol=1e-12)
    assert s.quats.dtype == np.float64


# --------------------------------------------------------------------- round trips: CSV
def test_csv_round_trip_single_joint(tmp_path):
    q = random_unit_quats(20, seed=5)
    t = np.cumsum(np.random.default_rng(5).uniform(0.001, 0.02, size=20))
    path = save_poses_csv(tmp_path / "one.csv", PoseSeries(q, t, "shoulder"))
    assert path.read_text().splitlines()[0] == "time,joint,w,x,y,z"
    s = load_poses(path)
    assert s.joint == "shoulder"
    np.testing.assert_array_equal(s.times, t)
    np.testing.assert_allclose(s.quats, q, atol=1e-12)
    assert s.frame_time == pytest.approx(float(np.median(np.diff(t))))
    assert load_poses(path, joint="shoulder").joint == "shoulder"


def test_csv_round_trip_two_joints(tmp_path):
    qa, qb = random_unit_quats(12, seed=6), random_unit_quats(9, seed=7)
    ta, tb = np.arange(12) * 0.01, 0.5 + np.arange(9) * 0.02
    path = save_poses_csv(
        tmp_path / "two.csv", {"a": PoseSeries(qa, ta, "a"), "b": PoseSeries(qb, tb, "b")}
    )
    for name, q, t in (("a", qa, ta), ("b", qb, tb)):
        s = load_poses(path, joint=name)
        assert s.joint == name
        np.testing.assert_array_equal(s.times, t)
        np.testing.assert_allclose(s.quats, q, atol=1e-12)


def test_csv_interleaved_rows_are_picked_per_joint(tmp_path):
    qa, qb = random_unit_quats(6, seed=8), random_unit_quats(6, seed=9)
    lines = ["time,joint,w,x,y,z"]
    for i in range(6):  # rows alternate between the joints
        t = 0.1 * i
        lines.append(",".join([repr(t), "left", *map(repr, qa[i].tolist())]))
        lines.append(",".join([repr(t), "right", *map(repr, qb[i].tolist())]))
    path = tmp_path / "interleaved.csv"
    path.write_text("\n".join(lines) + "\n")
    for name, q in (("left", qa), ("right", qb)):
        s = load_poses(path, joint=name)
        np.testing.assert_allclose(s.quats, q, atol=1e-12)
        np.testing.assert_allclose(s.times, 0.1 * np.arange(6), atol=1e-15)


def test_csv_without_times_writes_frame_numbers(tmp_path):
    q = random_unit_quats(4, seed=10)
    path = save_poses_csv(tmp_path / "nt.csv", PoseSeries(q))
    s = load_poses(path)
    assert s.joint == "joint"
    np.testing.assert_array_equal(s.times, [0.0, 1.0, 2.0, 3.0])


# ---------------------------------------------------------------- round trips: qpos log
def test_qpos_log_round_trip(tmp_path):
    rng = np.random.default_rng(11)
    n, nq = 15, 12
    qpos = rng.normal(size=(n, nq))
    joints = {"shoulder": 1, "hip": 8}
    quats = {}
    for k, (name, a) in enumerate(joints.items()):
        quats[name] = random_unit_quats(n, seed=20 + k)
        qpos[:, a : a + 4] = quats[name]
    times = (np.arange(n) + 1) * 0.002
    meta = {"limb_axis": {"shoulder": [0.0, 0.0, -1.0]}, "neutral": {"hip": [0.0, 1.0, 0.0, 0.0]}}
    path = save_qpos_log(tmp_path / "log.npz", times, qpos, joints, meta=meta)
    for name in joints:
        s = load_poses(path, joint=name)
        assert s.joint == name
        np.testing.assert_allclose(s.quats, quats[name], atol=1e-12)
        np.testing.assert_array_equal(s.times, times)
    sh, hip = load_poses(path, "shoulder"), load_poses(path, "hip")
    np.testing.assert_array_equal(sh.limb_axis, [0.0, 0.0, -1.0])
    assert sh.neutral is None and hip.limb_axis is None
    np.testing.assert_array_equal(hip.neutral, [0.0, 1.0, 0.0, 0.0])
    msg = error_of(path)
    assert "shoulder" in msg and "hip" in msg
    msg = error_of(path, "elbow")
    assert "elbow" in msg and "shoulder" in msg and "hip" in msg


def test_qpos_log_single_joint_needs_no_name(tmp_path):
    q = random_unit_quats(5, seed=12)
    path = save_qpos_log(tmp_path / "one.npz", np.arange(5) * 0.1, q, {"ball": 0})
    s = load_poses(path)
    assert s.joint == "ball"
    np.testing.assert_allclose(s.quats, q, atol=1e-12)


@pytest.mark.parametrize(
    ("names", "adr", "message"),
    [
        ([], [], "names no joint"),
        (["shoulder", "shoulder"], [0, 0], "names joint 'shoulder' 2 times"),
    ],
)
def test_qpos_log_joint_lists_that_name_none_or_one_twice_say_so(names, adr, message, tmp_path):
    """They were called "several joints ()" and "several joints (shoulder, shoulder)"."""
    q = random_unit_quats(5, seed=12)
    path = save_qpos_log(tmp_path / "one.npz", np.arange(5) * 0.1, q, {"ball": 0})
    entries = dict(np.load(path))
    entries["joints"] = np.array(names, dtype="<U8")
    entries["qposadr"] = np.array(adr, dtype=np.int64)
    np.savez(path, **entries)
    with pytest.raises(PoseFileError, match=message):
        load_poses(path)


# --------------------------------------------------------------------- round trips: BVH
def test_change_of_basis_is_plus_90_about_x():
    np.testing.assert_allclose(quat.rotate(BVH_TO_MUJOCO, [0.0, 1.0, 0.0]), [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(quat.rotate(BVH_TO_MUJOCO, [0.0, 0.0, 1.0]), [0, -1, 0], atol=1e-15)
    np.testing.assert_allclose(quat.rotate(BVH_TO_MUJOCO, [1.0, 0.0, 0.0]), [1, 0, 0], atol=1e-15)
    assert same_rotation(BVH_TO_MUJOCO, scipy_wxyz(C_SCIPY), 1e-15)


def test_euler_to_quat_composes_in_listed_order():
    rng = np.random.default_rng(13)
    deg = rng.uniform(-180, 180, size=(25, 3))
    for axes in ("ZXY", "XYZ", "ZYX", "YZX"):
        q = euler_to_quat(np.deg2rad(deg), axes)
        # by hand: R = R_axes[0](a0) R_axes[1](a1) R_axes[2](a2)
        m = elementary(axes[0], deg[:, 0]) @ elementary(axes[1], deg[:, 1])
        m = m @ elementary(axes[2], deg[:, 2])
        assert same_rotation(q, scipy_wxyz(Rotation.from_matrix(m)), 1e-12), axes
        # and SciPy's intrinsic (upper-case) convention is the same thing
        ref = scipy_wxyz(Rotation.from_euler(axes, deg, degrees=True))
        assert same_rotation(q, ref, 1e-12), axes


def test_bvh_local_quats_match_scipy(bvh_file):
    path, motion = bvh_file
    bvh = parse_bvh(path.read_text(), path)
    assert bvh.order == ["Hips", "Shoulder", "Elbow", "Leg"]
    assert bvh.motion.shape == (N_FRAMES, N_CHANNELS)
    assert bvh.frame_time == FRAME_TIME
    for name, (col, order) in ROT_COLUMNS.items():
        ref = scipy_wxyz(Rotation.from_euler(order, motion[:, col : col + 3], degrees=True))
        assert same_rotation(bvh.local_quats(name), ref, 1e-9), name


def test_bvh_load_poses_in_mujoco_axes(bvh_file):
    path, motion = bvh_file
    for name, (col, order) in ROT_COLUMNS.items():
        r = Rotation.from_euler(order, motion[:, col : col + 3], degrees=True)
        ref = scipy_wxyz(C_SCIPY * r * C_SCIPY.inv())
        s = load_poses(path, joint=name)
        assert s.joint == name and s.quats.shape == (N_FRAMES, 4)
        assert same_rotation(s.quats, ref, 1e-9), name
        np.testing.assert_allclose(np.linalg.norm(s.quats, axis=1), 1.0, atol=1e-12)
        np.testing.assert_allclose(s.times, np.arange(N_FRAMES) * FRAME_TIME, rtol=0, atol=1e-15)
        assert s.frame_time == pytest.approx(FRAME_TIME)


def test_bvh_rotations_act_as_in_the_file(bvh_file):
    """A limb vector v in the child's BVH frame maps to the parent's MuJoCo frame as
    C R v: the loaded quaternion rotates C v to C R v."""
    path, motion = bvh_file
    col, order = ROT_COLUMNS["Shoulder"]
    r = Rotation.from_euler(order, motion[:, col : col + 3], degrees=True)
    v = np.array(ELBOW_OFFSET)
    s = load_poses(path, "Shoulder")
    got = quat.rotate(s.quats, np.broadcast_to(C_SCIPY.apply(v), (N_FRAMES, 3)))
    np.testing.assert_allclose(got, C_SCIPY.apply(r.apply(v)), atol=1e-9)


def test_bvh_limb_axis_points_at_first_child(bvh_file):
    path, _ = bvh_file

    def unit(v):
        v = np.asarray(v, dtype=float)
        return v / np.linalg.norm(v)

    expected = {
        "Hips": unit(SHOULDER_OFFSET),  # the first of two children
        "Shoulder": unit(ELBOW_OFFSET),
        "Elbow": unit(HAND_END),  # no child joint: its End Site
        "Leg": unit([0.0, -4.0, 0.0]),
    }
    bvh = parse_bvh(path.read_text(), path)
    for name, v in expected.items():
        np.testing.assert_allclose(bvh.limb_axis(name), v, atol=1e-12)
        np.testing.assert_allclose(load_poses(path, name).limb_axis, C_SCIPY.apply(v), atol=1e-12)
    # the shoulder's arm hangs down in BVH (-y) and so points down in MuJoCo (-z)
    assert load_poses(path, "Shoulder").limb_axis[2] < -0.9


def test_bvh_zero_angles_are_identity(tmp_path):
    motion = np.zeros((3, N_CHANNELS))
    path = tmp_path / "rest.bvh"
    path.write_text(bvh_text(motion))
    for name in ROT_COLUMNS:
        np.testing.assert_allclose(load_poses(path, name).quats, quat.identity((3,)), atol=0)


# ---------------------------------------------------------------------- the CMU sample
@pytest.mark.parametrize("joint", ["LeftShoulder", "RightShoulder"])
def test_cmu_shoulders(joint):
    s = load_poses(CMU, joint=joint)
    assert s.joint == joint and s.quats.shape == (994, 4)
    np.testing.assert_allclose(np.linalg.norm(s.quats, axis=1), 1.0, atol=1e-12)
    assert len(s.times) == 994 and s.times[0] == 0.0
    np.testing.assert_allclose(np.diff(s.times), 1.0 / 120.0, atol=1e-6)
    assert s.frame_time == pytest.approx(1.0 / 120.0, abs=1e-6)
    axis = s.limb_axis
    assert axis is not None
    np.testing.assert_allclose(np.linalg.norm(axis), 1.0, atol=1e-12)
    assert axis[2] < -0.9, "the CMU rest pose has the arm hanging down (-z in MuJoCo)"
    d = quat.rotate(s.quats, np.broadcast_to(axis, (len(s), 3)))
    swing = np.degrees(np.arccos(np.clip(d @ axis, -1.0, 1.0)))
    # a walk: the arm swings some tens of degrees around hanging, rarely past horizontal
    assert 0.0 <= swing.min() < 20.0
    assert 5.0 < np.median(swing) < 60.0
    assert np.mean(swing < 90.0) > 0.75
    assert swing.max() < 150.0
    assert swing.max() - swing.min() >= 20.0


def test_cmu_unknown_joint_lists_every_joint():
    bvh = parse_bvh(CMU.read_text(), CMU)
    assert len(bvh.order) > 20 and "LeftShoulder" in bvh.order
    msg = error_of(CMU, "LeftShoulderX")
    assert "LeftShoulderX" in msg and str(CMU) in msg
    for name in bvh.order:
        assert name in msg
    msg = error_of(CMU)  # no joint at all
    assert all(name in msg for name in bvh.order)


# ------------------------------------------------------------------ malformed BVH files
def bvh_error(tmp_path, text: str) -> str:
    path = tmp_path / "bad.bvh"
    path.write_text(text)
    msg = error_of(path, "Shoulder")
    assert str(path) in msg
    return msg


def line_of(text: str, needle: str, nth: int = 0) -> int:
    hits = [i for i, line in enumerate(text.splitlines(), start=1) if needle in line]
    return hits[nth]


def test_bvh_truncated_motion(tmp_path):
    text = bvh_text(bvh_motion())
    text = "\n".join(text.splitlines()[:-2]) + "\n"  # two frames short
    msg = bvh_error(tmp_path, text)
    assert f"{N_FRAMES} frames" in msg and f"has {N_FRAMES - 2}" in msg
    assert f"line {line_of(text, 'Frames:')}:" in msg and "truncated?" in msg
    longer = text.replace(f"Frames: {N_FRAMES}", f"Frames: {N_FRAMES - 4}")
    msg = bvh_error(tmp_path, longer)  # more frames than declared: not "truncated?"
    assert f"has {N_FRAMES - 2} (fix its Frames: line)" in msg, msg


def test_bvh_row_with_wrong_count(tmp_path):
    motion = bvh_motion()
    lines = bvh_text(motion).splitlines()
    k = line_of("\n".join(lines), "Frame Time:") + 3  # the third frame
    lines[k - 1] = " ".join(lines[k - 1].split()[:-1])
    msg = bvh_error(tmp_path, "\n".join(lines) + "\n")
    assert f"line {k}:" in msg and f"{N_CHANNELS - 1} values" in msg and str(N_CHANNELS) in msg


def test_bvh_non_numeric_value(tmp_path):
    lines = bvh_text(bvh_motion()).splitlines()
    k = line_of("\n".join(lines), "Frame Time:") + 2
    parts = lines[k - 1].split()
    parts[4] = "12.5oops"
    lines[k - 1] = " ".join(parts)
    msg = bvh_error(tmp_path, "\n".join(lines) + "\n")
    assert f"line {k}:" in msg and "12.5oops" in msg


def test_bvh_missing_motion(tmp_path):
    assert "MOTION" in bvh_error(tmp_path, BVH_HIERARCHY)


def test_bvh_unbalanced_braces(tmp_path):
    text = bvh_text(bvh_motion())
    extra = text.replace("MOTION\n", "}\nMOTION\n")
    msg = bvh_error(tmp_path, extra)
    assert "unbalanced" in msg and f"line {line_of(extra, 'MOTION') - 1}:" in msg
    # one '}' short: the Leg joint is never closed
    lines = text.splitlines()
    last = line_of(text, "MOTION") - 1
    assert lines[last - 1] == "}"
    short = "\n".join(lines[: last - 1] + lines[last:]) + "\n"
    msg = bvh_error(tmp_path, short)
    assert "not closed" in msg and f"line {line_of(short, 'MOTION')}:" in msg


def test_bvh_unknown_channel(tmp_path):
    text = bvh_text(bvh_motion()).replace(
        "CHANNELS 3 Zrotation Xrotation Yrotation", "CHANNELS 3 Zrotation Xrotation Wrotation"
    )
    msg = bvh_error(tmp_path, text)
    assert "Wrotation" in msg and "'Shoulder'" in msg
    assert f"line {line_of(text, 'Wrotation')}:" in msg


def test_bvh_bad_offset_and_header(tmp_path):
    text = bvh_text(bvh_motion())
    msg = bvh_error(tmp_path, text.replace("OFFSET 0.0 0.0 0.0", "OFFSET 0.0 zero 0.0", 1))
    assert "line 4:" in msg and "'zero'" in msg
    assert "HIERARCHY" in bvh_error(tmp_path, text.replace("HIERARCHY", "HIERARCH", 1))
    bad_time = text.replace(f"Frame Time: {FRAME_TIME!r}", "Frame Time: fast")
    assert f"line {line_of(bad_time, 'Frame Time:')}:" in bvh_error(tmp_path, bad_time)


def test_bvh_header_words_may_be_apart_by_any_whitespace():
    """'Frame\\tTime:' (a tab between the words) was refused as no 'Frame Time:'."""
    from jointlimit.poses.bvh import parse_bvh

    text = bvh_text(bvh_motion())
    tabbed = text.replace("Frame Time: ", "Frame\t Time:\t").replace("Frames: ", "\tFrames:\t")
    a, b = parse_bvh(text), parse_bvh(tabbed)
    assert a.frame_time == b.frame_time == FRAME_TIME
    assert np.array_equal(a.motion, b.motion)


def test_bvh_unknown_joint(bvh_file):
    path, _ = bvh_file
    msg = error_of(path, "Wrist")
    assert "'Wrist'" in msg and str(path) in msg
    assert all(name in msg for name in ROT_COLUMNS)
    msg = error_of(path)  # a BVH file needs a joint
    assert all(name in msg for name in ROT_COLUMNS)


# ------------------------------------------------------------------ malformed CSV files
CSV_OK = "time,joint,w,x,y,z\n0.0,a,1,0,0,0\n0.1,a,0,1,0,0\n0.2,a,0,0,1,0\n"


def csv_error(tmp_path, text: str, joint=None) -> str:
    path = tmp_path / "bad.csv"
    path.write_text(text)
    msg = error_of(path, joint)
    assert str(path) in msg
    return msg


def test_csv_ok_baseline(tmp_path):
    path = tmp_path / "ok.csv"
    path.write_text(CSV_OK)
    s = load_poses(path)
    np.testing.assert_array_equal(s.quats, np.eye(4)[:3])


def test_csv_wrong_header(tmp_path):
    msg = csv_error(tmp_path, CSV_OK.replace("time,joint", "t,joint"))
    assert "line 1:" in msg and "time,joint,w,x,y,z" in msg


def test_csv_wrong_field_count(tmp_path):
    msg = csv_error(tmp_path, CSV_OK.replace("0.1,a,0,1,0,0", "0.1,a,0,1,0"))
    assert "line 3:" in msg and "6 fields" in msg and "got 5" in msg


def test_csv_non_numeric(tmp_path):
    msg = csv_error(tmp_path, CSV_OK.replace("0.2,a,0,0,1,0", "0.2,a,0,0,one,0"))
    assert "line 4:" in msg and "non-numeric" in msg


def test_csv_time_backwards(tmp_path):
    msg = csv_error(tmp_path, CSV_OK.replace("0.2,a", "0.05,a"))
    assert "line 4:" in msg and "backwards" in msg and "'a'" in msg


def test_csv_non_unit_quaternion(tmp_path):
    msg = csv_error(tmp_path, CSV_OK.replace("0.2,a,0,0,1,0", "0.2,a,0,0,1.1,0"))
    assert "line 4" in msg and "1.1" in msg and "'a'" in msg  # the file's line
    # within the tolerance it is normalised instead
    path = tmp_path / "near.csv"
    near = 1.0 + 0.5 * UNIT_TOLERANCE
    path.write_text(CSV_OK.replace("0.2,a,0,0,1,0", f"0.2,a,0,0,{near!r},0"))
    np.testing.assert_allclose(load_poses(path).quats[2], [0, 0, 1, 0], atol=1e-15)


def test_csv_several_joints_need_a_choice(tmp_path):
    text = CSV_OK + "0.0,b,1,0,0,0\n0.3,shoulder_r,1,0,0,0\n"
    msg = csv_error(tmp_path, text)
    assert "several joints (a, b, shoulder_r)" in msg
    msg = csv_error(tmp_path, text, joint="c")
    assert "'c'" in msg and "shoulder_r" in msg


def test_csv_empty(tmp_path):
    assert "empty" in csv_error(tmp_path, "")
    assert "no poses" in csv_error(tmp_path, "time,joint,w,x,y,z\n")


# ---------------------------------------------------------- malformed NPY, other files
def test_npy_wrong_shape(tmp_path):
    for bad in (np.zeros((5, 3)), np.ones(4), np.ones((2, 2, 4))):
        path = tmp_path / "bad.npy"
        np.save(path, bad)
        msg = error_of(path)
        assert "shape" in msg and str(bad.shape) in msg


def test_npy_non_numeric_and_unreadable(tmp_path):
    path = tmp_path / "text.npy"
    np.save(path, np.array([["1", "0", "0", "0"]]))
    assert "numeric" in error_of(path)
    path = tmp_path / "objects.npy"
    np.save(path, np.array([{"w": 1}], dtype=object), allow_pickle=True)
    assert "not a readable .npy" in error_of(path)
    path = tmp_path / "garbage.npy"
    path.write_bytes(b"not an array at all")
    assert "not a readable .npy" in error_of(path)


def test_npy_non_unit_and_non_finite(tmp_path):
    q = random_unit_quats(6, seed=14)
    q[4] *= 1.1
    path = tmp_path / "q.npy"
    np.save(path, q)
    msg = error_of(path)
    assert "row 5" in msg and "1.1" in msg
    q[4] = [np.nan, 0, 0, 0]
    np.save(path, q)
    assert "non-finite" in error_of(path) and "row 5" in error_of(path)
    np.save(path, np.zeros((0, 4)))
    assert "no poses" in error_of(path)


def test_unknown_suffix_and_missing_file(tmp_path):
    path = tmp_path / "poses.txt"
    path.write_text(CSV_OK)
    msg = error_of(path)
    assert "unknown pose format" in msg and "'.txt'" in msg
    msg = error_of(tmp_path / "nowhere.csv")
    assert "no such pose file" in msg and "nowhere.csv" in msg
    assert "is a folder, not a pose file" in error_of(tmp_path)


@pytest.mark.parametrize("drop", ["qpos", "joints", "qposadr", "time"])
def test_qpos_log_missing_keys(tmp_path, drop):
    arrays = {
        "time": np.arange(3) * 0.1,
        "qpos": np.tile([1.0, 0.0, 0.0, 0.0], (3, 1)),
        "joints": np.array(["ball"]),
        "qposadr": np.array([0]),
    }
    del arrays[drop]
    path = tmp_path / "log.npz"
    np.savez(path, **arrays)
    msg = error_of(path, "ball")
    assert "not a qpos log" in msg and repr(drop) in msg


def test_qpos_log_shape_mismatch_and_garbage(tmp_path):
    path = save_qpos_log(tmp_path / "log.npz", np.arange(4) * 0.1, np.ones((4, 5)) / 2, {"b": 3})
    msg = error_of(path, "b")
    assert "'b'" in msg and "(4, 5)" in msg
    path = tmp_path / "garbage.npz"
    path.write_bytes(b"PK but not really")
    assert "not a readable .npz" in error_of(path)


# --------------------------------------------------------------------------- longest_run
def test_longest_run():
    assert longest_run(np.array([0, 1, 1, 0, 1, 1, 1, 0], dtype=bool)) == (3, 4)
    assert longest_run(np.array([1, 1, 0, 1], dtype=bool)) == (2, 0)
    assert longest_run(np.array([1, 0, 0, 1, 1], dtype=bool)) == (2, 3)
    assert longest_run(np.array([1, 1, 0, 1, 1], dtype=bool)) == (2, 0)  # the first of a tie
    assert longest_run(np.zeros(5, dtype=bool)) == (0, 0)
    assert longest_run(np.ones(4, dtype=bool)) == (4, 0)
    assert longest_run(np.array([], dtype=bool)) == (0, 0)


# ------------------------------------------------------------------------------- assess
CONE = SwingCone(30, twist="free")


def known_trajectory(twist_deg: float = 0.0):
    """Frames 0-9 swing 10°, 10-19 swing 40° (10° beyond a 30° cone), 20-29 swing 20°."""
    theta = np.deg2rad(np.repeat([10.0, 40.0, 20.0], 10))
    az = np.random.default_rng(15).uniform(-np.pi, np.pi, size=30)
    q = CONE.from_polar(theta, az)
    if twist_deg:
        tw = quat.from_axis_angle(CONE.axis_array, np.deg2rad(twist_deg) * np.ones(30))
        q = quat.multiply(q, tw)
    times = np.arange(30) * 0.01
    expect_valid = np.repeat([True, False, True], 10)
    return q, times, expect_valid


@pytest.mark.parametrize("twist_deg", [0.0, 70.0])
def test_assess_known_violations(twist_deg):
    q, times, expect_valid = known_trajectory(twist_deg)
    rep = assess(CONE, q, times)
    assert isinstance(rep, PoseReport)
    np.testing.assert_array_equal(rep.valid, expect_valid)
    np.testing.assert_allclose(rep.violation_deg[~expect_valid], 10.0, atol=1e-6)
    assert np.all(rep.violation_deg[expect_valid] == 0.0)
    s = rep.summary
    assert s["n_poses"] == 30
    assert s["invalid_fraction"] == pytest.approx(1 / 3)
    assert s["violation_deg_max"] == pytest.approx(10.0, abs=1e-6)
    assert s["violation_deg_mean"] == pytest.approx(10.0 / 3, abs=1e-6)
    assert s["longest_invalid_frames"] == 10
    assert s["longest_invalid_s"] == pytest.approx(0.1)
    # corrections: valid, the input itself where valid (bit for bit), 10° moves otherwise
    assert np.all(CONE.is_valid(rep.corrected))
    assert np.array_equal(rep.corrected[expect_valid], q[expect_valid])
    np.testing.assert_allclose(
        np.degrees(CONE.swing_angle(rep.corrected[~expect_valid])), 30.0, atol=1e-6
    )
    np.testing.assert_allclose(rep.correction_deg[~expect_valid], 10.0, atol=1e-6)
    np.testing.assert_allclose(rep.correction_deg[expect_valid], 0.0, atol=1e-9)
    np.testing.assert_array_equal(rep.times, times)
    rows = rep.rows()
    assert len(rows) == 30 and rows[12]["valid"] is False and rows[3]["valid"] is True
    assert rows[12]["time"] == pytest.approx(0.12)
    assert {f"corrected_{c}" for c in "wxyz"} <= set(rows[0])


def _longest_span_brute(mask, times):
    """Every run of invalid frames, its seconds summed frame by frame (a frame lasts until
    the next one's time, the last one the median interval)."""
    dts = [times[k + 1] - times[k] for k in range(len(times) - 1)]
    dts.append(float(np.median(dts)))
    best = 0.0
    for i in range(len(mask)):
        for j in range(i, len(mask)):
            if all(mask[i : j + 1]):
                best = max(best, sum(dts[i : j + 1]))
    return best


def test_longest_invalid_s_is_the_longest_stretch_in_seconds_on_uneven_sampling():
    """It was ``longest_invalid_frames`` times the median interval: 10 invalid frames
    spread over 4.5 s while the recording slowed read 0.1 s, and the run with the most
    frames was taken even where a run with fewer frames lasted longer."""
    q, _, expect_valid = known_trajectory()
    # frames 10-19 (invalid) spread 0.5 s apart; the rest 0.01 s apart
    steps = np.where((np.arange(29) >= 10) & (np.arange(29) < 19), 0.5, 0.01)
    times = np.concatenate([[0.0], np.cumsum(steps)])
    rep = assess(CONE, q, times)
    assert rep.summary["longest_invalid_frames"] == 10
    assert rep.summary["longest_invalid_s"] == pytest.approx(9 * 0.5 + 0.01)
    rng = np.random.default_rng(3)
    for _ in range(200):
        n = int(rng.integers(2, 14))
        mask = rng.random(n) < 0.6
        times = np.cumsum(rng.choice([0.0, 0.01, 0.3, 2.0], size=n))
        assert longest_span(mask, times) == pytest.approx(
            _longest_span_brute(mask, times), abs=1e-12
        )
    # a run of 2 frames lasting 4 s beats a run of 5 frames lasting 0.05 s
    mask = np.array([True] * 5 + [False] + [True] * 2 + [False])
    times = np.array([0.0, 0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 2.06, 4.06])
    assert longest_run(mask)[0] == 5
    assert longest_span(mask, times) == pytest.approx(4.0)
    from jointlimit.poses.assess import AssessError

    for bad_mask, bad_times, words in (
        ([True, False], [0.0], "1-D of one length"),
        ([True], [0.0], "at least 2"),
        ([True, True], [1.0, 0.0], "must not decrease"),
        ([True, True], [0.0, np.nan], "finite"),
        ([True, True], "ab", "times must hold real numbers"),
    ):
        with pytest.raises(AssessError, match=words):
            longest_span(np.array(bad_mask), bad_times)


def test_assess_without_times():
    q, _, expect_valid = known_trajectory()
    rep = assess(CONE, q)
    np.testing.assert_array_equal(rep.valid, expect_valid)
    assert rep.times is None and rep.summary["longest_invalid_s"] is None
    assert rep.summary["longest_invalid_frames"] == 10
    assert rep.rows()[0]["time"] is None


def test_assess_neutral_and_limb_axis():
    q, times, expect_valid = known_trajectory(twist_deg=25.0)
    base = assess(CONE, q, times)
    # the whole trajectory about a neutral orientation N, in the joint's frame
    n = quat.from_axis_angle(np.array([1.0, 2.0, -0.5]) / math.sqrt(5.25), 1.1)
    qn = quat.multiply(n, q)
    assert not np.array_equal(assess(CONE, qn, times).valid, expect_valid)
    rep = assess(CONE, qn, times, neutral=n)
    np.testing.assert_array_equal(rep.valid, expect_valid)
    np.testing.assert_allclose(rep.violation_deg, base.violation_deg, atol=1e-6)
    assert same_rotation(rep.corrected, quat.multiply(n, base.corrected), 1e-9)
    assert np.array_equal(rep.corrected[expect_valid], qn[expect_valid])
    # a limb along +x instead of the cone's +z: A takes z to x, q_x = A q A*
    a = quat.from_axis_angle([0.0, 1.0, 0.0], np.pi / 2)
    np.testing.assert_allclose(quat.rotate(a, [0.0, 0.0, 1.0]), [1, 0, 0], atol=1e-15)
    qx = quat.multiply(quat.multiply(a, q), quat.conjugate(a))
    rep = assess(CONE, qx, times, limb_axis=[1.0, 0.0, 0.0])
    np.testing.assert_array_equal(rep.valid, expect_valid)
    np.testing.assert_allclose(rep.violation_deg, base.violation_deg, atol=1e-6)
    # both at once, taken from a PoseSeries
    qnx = quat.multiply(n, qx)
    series = PoseSeries(qnx, times, "j", limb_axis=np.array([1.0, 0.0, 0.0]), neutral=n)
    rep = assess(CONE, series)
    np.testing.assert_array_equal(rep.valid, expect_valid)
    np.testing.assert_allclose(rep.violation_deg, base.violation_deg, atol=1e-6)
    assert rep.summary["longest_invalid_s"] == pytest.approx(0.1)


def test_assess_with_a_map_flags_far_outside_frames():
    cone = SwingCone(30)
    som = fit_cone_map(cone, patterns=300, config=SOMConfig(rows=6, cols=6, epochs=40))
    limiter = SOMLimiter(som, mode="bisect")
    rng = np.random.default_rng(16)
    inside = cone.from_polar(np.deg2rad(rng.uniform(0, 12, 20)), rng.uniform(-np.pi, np.pi, 20))
    far = cone.from_polar(np.deg2rad(rng.uniform(60, 80, 10)), rng.uniform(-np.pi, np.pi, 10))
    q = np.concatenate([inside[:10], far, inside[10:]])
    rep = assess(limiter, q, np.arange(30) / 120)
    assert not np.any(rep.valid[10:20]), "frames swung 60-80° out of a 30° map pass"
    assert np.all(rep.violation_deg[10:20] > 0.0)
    assert np.mean(rep.valid[np.r_[0:10, 20:30]]) >= 0.8
    assert np.all(rep.violation_deg[rep.valid] == 0.0)
    assert np.array_equal(rep.corrected[rep.valid], q[rep.valid])
    assert np.all(limiter.is_valid(rep.corrected[10:20]))
    assert rep.summary["longest_invalid_frames"] >= 10


def test_assess_errors():
    q, times, _ = known_trajectory()
    with pytest.raises(ValueError):
        assess(CONE, q[:, :3])
    with pytest.raises(ValueError):
        assess(CONE, np.zeros((0, 4)))
    with pytest.raises(ValueError, match="unit"):
        assess(CONE, q * 1.01)
    with pytest.raises(ValueError, match="times"):
        assess(CONE, q, times[:-1])
    with pytest.raises(ValueError, match="times"):
        assess(CONE, q, np.where(np.arange(30) == 5, np.nan, times))
    with pytest.raises(ValueError, match="decrease"):
        assess(CONE, q, times[::-1])


# ------------------------------------------------------------------ fit_recorded_map
LIMB = np.array([0.0, 0.0, -1.0])


def synthetic_recording(n: int = 600, period: float = 97.3, seed: int = 17) -> PoseSeries:
    """A slow periodic swing of an arm hanging along -z, a little noisy: 20-40° from
    the limb axis, all the way round, about six times over, at 100 Hz."""
    k = np.arange(n)
    phase = 2 * np.pi * k / period
    theta = np.deg2rad(30.0 + 10.0 * np.sin(2 * phase))
    rng = np.random.default_rng(seed)
    theta = theta + np.deg2rad(rng.normal(0.0, 0.3, n))
    q = SwingCone(60, axis=tuple(LIMB)).from_polar(theta, phase)
    return PoseSeries(q, k * 0.01, "shoulder", LIMB.copy(), source="synthetic")


SMALL_RECORDED = SOMConfig(rows=8, cols=8, epochs=60)


def test_fit_recorded_map_holdout_is_mostly_untouched():
    poses = synthetic_recording()
    som, rep = fit_recorded_map(poses, config=SMALL_RECORDED, holdout=0.2)
    assert rep["frames"] == 600 and rep["holdout_frames"] == 120 and rep["train_frames"] == 480
    rate = rep["needless_correction_rate_holdout"]
    # measured: see the report (0.2 is the stated bound)
    assert rate < 0.2, f"needless-correction rate on the held-out tail: {rate:.3f}"
    assert rep["qe_holdout"] > 0 and rep["qe_train"] > 0
    assert rep["threshold"] == som.threshold > 0
    src = som.source
    assert src["kind"] == "recorded" and src["joint"] == "shoulder"
    assert src["file"] == "synthetic" and src["frames"] == 600 and src["train_frames"] == 480
    assert src["limb_axis"] == [0.0, 0.0, -1.0]
    assert som.cone is None
    limiter = SOMLimiter(som)
    np.testing.assert_array_equal(limiter.axis, LIMB)
    # every training frame counts as valid (threshold quantile 1) ...
    assert np.all(limiter.is_valid(poses.quats[:480]))
    # ... and a pose far from anything recorded does not
    far = SwingCone(60, axis=tuple(LIMB)).from_polar(np.deg2rad([100.0, 150.0]), [0.3, 2.0])
    assert not np.any(limiter.is_valid(far))


def test_fit_recorded_map_limb_axis_override_and_no_holdout():
    poses = synthetic_recording(n=200)
    som, rep = fit_recorded_map(
        poses, config=SOMConfig(rows=4, cols=4, epochs=10), holdout=0.0, limb_axis=[1, 0, 0]
    )
    assert rep["holdout_frames"] == 0 and rep["train_frames"] == 200
    assert "needless_correction_rate_holdout" not in rep and "qe_holdout" not in rep
    assert som.source["limb_axis"] == [1.0, 0.0, 0.0] and som.source["holdout"] == 0.0
    np.testing.assert_array_equal(SOMLimiter(som).axis, [1.0, 0.0, 0.0])
    som, _ = fit_recorded_map(PoseSeries(poses.quats), config=SOMConfig(rows=3, cols=3, epochs=5))
    assert som.source["limb_axis"] is None


def test_fit_recorded_map_rejects_bad_arguments():
    poses = synthetic_recording(n=50)
    cfg = SOMConfig(rows=3, cols=3, epochs=5)
    for bad in (1.0, -0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="holdout"):
            fit_recorded_map(poses, config=cfg, holdout=bad)
    with pytest.raises(ValueError, match="too few"):
        fit_recorded_map(PoseSeries(poses.quats[:3]), config=cfg, holdout=0.5)
    with pytest.raises(TypeError):
        fit_recorded_map(poses.quats, config=cfg)


# ---------------------------------------------------------------------------------- CLI
def run_cli(capsys, *argv) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def assert_user_error(capsys, *argv, contains: str = "") -> str:
    code, _, err = run_cli(capsys, *argv)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err and lines[0].startswith("jointlimit ")
    assert contains in lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A recorded CSV and a small map trained from it with `train --from`."""
    d = tmp_path_factory.mktemp("recorded")
    poses = synthetic_recording(n=300)
    csv_path = save_poses_csv(d / "rec.csv", poses)
    map_path = d / "rec_map.npz"
    argv = ["train", "--from", csv_path, "--grid", "6", "--epochs", "40", "-o", map_path]
    assert main([str(a) for a in argv]) == 0
    return csv_path, map_path


def test_cli_train_from_recording(recorded, tmp_path, capsys):
    csv_path, _ = recorded
    out = tmp_path / "m.npz"
    code, text, _ = run_cli(
        capsys, "train", "--from", csv_path, "--grid", "6", "--epochs", "40", "-o", out
    )
    assert code == 0
    assert "needless-correction rate" in text and "held-out 60 frames" in text
    assert "240 recorded frames" in text and str(out) in text
    som = load_map(out)
    assert (som.rows, som.cols) == (6, 6) and som.source["kind"] == "recorded"
    assert som.source["joint"] == "shoulder" and som.source["file"] == str(csv_path)
    code, text, _ = run_cli(
        capsys,
        "train",
        "--from",
        csv_path,
        "--grid",
        "3",
        "--epochs",
        "5",
        "--holdout",
        "0",
        "--limb-axis",
        "0,1,0",
        "-o",
        out,
    )
    assert code == 0 and "needless-correction rate" not in text and "300 recorded frames" in text
    assert load_map(out).source["limb_axis"] == [0.0, 1.0, 0.0]


def test_cli_poses_with_a_map_json(recorded, capsys):
    csv_path, map_path = recorded
    code, text, _ = run_cli(capsys, "poses", csv_path, "--map", map_path, "--json")
    assert code == 0
    res = json.loads(text)
    for key in (
        "n_poses",
        "invalid_fraction",
        "violation_deg_max",
        "violation_deg_mean",
        "longest_invalid_s",
        "longest_invalid_frames",
    ):
        assert key in res, key
    assert res["n_poses"] == 300 and res["joint"] == "shoulder"
    assert 0.0 <= res["invalid_fraction"] < 0.5  # its own recording, mostly trained on
    assert res["violation_deg_max"] >= res["violation_deg_mean"] >= 0.0
    assert res["longest_invalid_s"] == pytest.approx(res["longest_invalid_frames"] * 0.01)


def test_cli_poses_with_a_cone_writes_outputs(recorded, tmp_path, capsys):
    csv_path, _ = recorded
    out = tmp_path / "report"
    code, text, _ = run_cli(capsys, "poses", csv_path, "--cone", "30", "--out", out)
    assert code == 0 and "poses against 30° cone" in text and "invalid" in text
    with open(out / "poses.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 300
    for col in ("valid", "violation_deg", "corrected_w", "corrected_x", "corrected_y"):
        assert col in rows[0]
    assert "corrected_z" in rows[0]
    # the CSV says what assess says, pose by pose
    ref = assess(SwingCone(30, twist="free"), load_poses(csv_path))
    assert [r["valid"] == "True" for r in rows] == ref.valid.tolist()
    assert 0 < np.sum(~ref.valid) < 300  # the recording swings 20-40° about a 30° cone
    np.testing.assert_allclose([float(r["violation_deg"]) for r in rows], ref.violation_deg)
    got = np.array([[float(r[f"corrected_{c}"]) for c in "wxyz"] for r in rows])
    np.testing.assert_allclose(got, ref.corrected, atol=1e-12)
    for name in ("violation.png", "directions.png"):
        assert (out / name).read_bytes()[:8] == PNG, name


def test_cli_plot_recorded_map(recorded, tmp_path, capsys):
    _, map_path = recorded
    png = tmp_path / "map.png"
    code, text, _ = run_cli(capsys, "plot", map_path, "-o", png)
    assert code == 0 and str(png) in text
    assert png.read_bytes()[:8] == PNG


def test_cli_plot_recorded_map_needs_its_recording(recorded, tmp_path, capsys):
    csv_path, map_path = recorded
    moved = tmp_path / "elsewhere.npz"
    som = load_map(map_path)
    save_map(som.replace(source={**som.source, "file": str(tmp_path / "gone.csv")}), moved)
    assert_user_error(capsys, "plot", moved, "-o", tmp_path / "x.png", contains="gone.csv")
    code, _, _ = run_cli(capsys, "plot", moved, "-o", tmp_path / "x.png", "--data", csv_path)
    assert code == 0 and (tmp_path / "x.png").read_bytes()[:8] == PNG


def test_cli_simulate_log_then_poses(tmp_path, capsys):
    results = {}
    for limiter in ("none", "cone"):
        log = tmp_path / f"{limiter}.npz"
        code, _, _ = run_cli(
            capsys, "simulate", "--steps", "200", "--limiter", limiter, "--log", log, "--json"
        )
        assert code == 0 and log.is_file()
        s = load_poses(log)
        assert len(s) == 200 and s.limb_axis is not None and s.neutral is not None
        code, text, _ = run_cli(capsys, "poses", log, "--cone", "45", "--json")
        assert code == 0
        results[limiter] = json.loads(text)
        assert results[limiter]["n_poses"] == 200
    assert results["none"]["invalid_fraction"] > 0.0
    assert results["none"]["violation_deg_max"] > 1.0
    assert results["cone"]["invalid_fraction"] == 0.0
    assert results["cone"]["violation_deg_max"] == 0.0


def test_cli_poses_cmu(capsys):
    code, text, _ = run_cli(
        capsys, "poses", CMU, "--joint", "LeftShoulder", "--cone", "30", "--json"
    )
    assert code == 0
    res = json.loads(text)
    assert res["n_poses"] == 994 and res["joint"] == "LeftShoulder"
    assert 0.0 <= res["invalid_fraction"] <= 1.0
    assert res["violation_deg_max"] >= res["violation_deg_mean"] >= 0.0
    assert res["longest_invalid_s"] == pytest.approx(
        res["longest_invalid_frames"] / 120.0, abs=1e-4
    )


def test_cli_poses_errors(recorded, bvh_file, tmp_path, capsys):
    csv_path, map_path = recorded
    assert_user_error(
        capsys, "poses", csv_path, "--map", map_path, "--cone", "30", contains="exactly one"
    )
    assert_user_error(capsys, "poses", csv_path, contains="exactly one")
    bad = tmp_path / "bad.bvh"
    bad.write_text(BVH_HIERARCHY.replace("}\n", "", 1) + "MOTION\nFrames: 1\nFrame Time: 0.1\n")
    assert_user_error(capsys, "poses", bad, "--joint", "Shoulder", "--cone", "30", contains="line")
    path, _ = bvh_file
    line = assert_user_error(
        capsys, "poses", path, "--joint", "Wrist", "--cone", "30", contains="'Wrist'"
    )
    assert all(name in line for name in ROT_COLUMNS)
    assert_user_error(capsys, "poses", tmp_path / "none.csv", "--cone", "30", contains="none.csv")
    log = tmp_path / "log.npz"
    np.savez(log, qpos=np.ones((2, 4)) / 2, joints=np.array(["b"]))
    assert_user_error(capsys, "poses", log, "--cone", "30", contains="qposadr")
    assert_user_error(
        capsys, "train", "--from", bad, "--joint", "Shoulder", "-o", tmp_path / "m.npz"
    )
    assert not (tmp_path / "m.npz").exists()


def test_recorded_grid_default_scales_with_the_recording():
    from jointlimit.poses.learn import recorded_grid

    assert recorded_grid(994, 0.2) == 10  # 795 training frames, ~8 per node
    assert recorded_grid(20, 0.2) == 4  # never below 4 a side
    assert recorded_grid(100_000, 0.2) == 25  # never above the paper's grid


def test_library_callers_get_the_recorded_grid():
    """fit_recorded_map sizes the grid itself unless the caller names one."""
    from jointlimit.poses.learn import recorded_grid

    rng = np.random.default_rng(0)
    q = quat.from_axis_angle(
        np.array([1.0, 0.0, 0.0]), rng.uniform(-0.5, 0.5, 300)
    )  # 300 frames: 240 to train on
    series = PoseSeries(q, joint="j")
    som, rep = fit_recorded_map(series, config={"epochs": 5})
    side = recorded_grid(300, 0.2)
    assert side == round((240 / 8) ** 0.5) and (som.rows, som.cols) == (side, side)
    assert rep["grid"] == (side, side)
    som, _ = fit_recorded_map(series, config={"epochs": 5, "rows": 3})
    assert (som.rows, som.cols) == (3, 3)
    som, _ = fit_recorded_map(series, config=SOMConfig(rows=2, cols=7, epochs=5))
    assert (som.rows, som.cols) == (2, 7)
    with pytest.raises(ValueError, match="limb_axis"):
        fit_recorded_map(series, config={"epochs": 5}, limb_axis=[0, 0, 0])


def test_qpos_log_with_mismatched_addresses_is_refused(tmp_path):
    p = tmp_path / "log.npz"
    np.savez(
        p,
        time=np.arange(3.0),
        qpos=np.tile([1.0, 0, 0, 0, 0], (3, 1)),
        joints=np.array(["a", "b"]),
        qposadr=np.array([0]),
    )
    with pytest.raises(PoseFileError, match="addresses"):
        load_poses(p, "a")


def test_cli_poses_out_is_all_or_nothing(recorded, tmp_path, capsys):
    """A failing PNG leaves the old poses.csv as it was (no file of the set replaced)."""
    csv_path, _ = recorded
    out = tmp_path / "report"
    out.mkdir()
    (out / "poses.csv").write_text("old\n")
    (out / "directions.png").mkdir()  # a folder where a picture should go
    assert_user_error(
        capsys, "poses", csv_path, "--cone", "30", "--out", out, contains="directions.png"
    )
    assert (out / "poses.csv").read_text() == "old\n"
    assert sorted(p.name for p in out.iterdir()) == ["directions.png", "poses.csv"]
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert_user_error(
        capsys, "poses", csv_path, "--cone", "30", "--out", blocker, contains="folder"
    )


def test_bvh_frame_time_refused_alike_by_poses_and_train(tmp_path, capsys):
    """One reader: `poses` and `train --from` refuse the same bad BVH with one message."""
    text = (
        "HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 3 Zrotation Xrotation Yrotation\n"
        " End Site\n {\n  OFFSET 0 1 0\n }\n}\nMOTION\nFrames: 2\nFrame Time: {ft}\n"
        "0 0 0\n1 2 3\n"
    )
    for ft in ("inf", "nan", "0", "-0.01", "1e308"):
        p = tmp_path / "bad.bvh"
        p.write_text(text.replace("{ft}", ft))
        with pytest.raises(PoseFileError, match="line 13: Frame Time"):
            load_poses(p, "Hips")
        a = assert_user_error(capsys, "poses", p, "--joint", "Hips", "--cone", "30")
        b = assert_user_error(
            capsys, "train", "--from", p, "--joint", "Hips", "-o", tmp_path / "m.npz"
        )
        assert a.split(": error: ", 1)[1] == b.split(": error: ", 1)[1]
    assert not (tmp_path / "m.npz").exists()


def test_qpos_log_entries_of_the_wrong_kind_are_refused(tmp_path):
    base = dict(
        time=np.arange(3.0),
        qpos=np.tile([1.0, 0, 0, 0], (3, 1)),
        joints=np.array(["a"]),
        qposadr=np.array([0]),
    )
    cases = [
        ({"joints": np.array("a")}, "'joints' must be a 1-d array"),
        ({"meta": np.array("[1, 2]")}, "must be a JSON object"),
        ({"meta": np.array("[" * 10_000 + "]" * 10_000)}, "nested"),
        ({"meta": np.array(json.dumps({"limb_axis": {"a": [0, 0, 0]}}))}, "zero vector"),
        ({"meta": np.array(json.dumps({"neutral": {"a": [1, 0]}}))}, "4 finite numbers"),
        ({"meta": np.array(3.0)}, "'meta' must be a string"),
        ({"qpos": np.ones(4)}, "'qpos' must be a 2-d"),
        ({"time": np.array([0, np.inf, 1])}, "'time'"),
        ({"qposadr": np.array([-4])}, "do not fit"),
    ]
    for change, message in cases:
        p = tmp_path / "log.npz"
        np.savez(p, **{**base, **change})
        with pytest.raises(PoseFileError, match=message):
            load_poses(p, "a")
    npy = tmp_path / "log.npy"
    with open(npy, "wb") as f:
        np.savez(f, **base)
    with pytest.raises(PoseFileError, match="an .npz archive, not a single .npy"):
        load_poses(npy)


# ------------------------------------------------- degenerate recordings and readers
def test_a_qpos_log_whose_time_goes_back_is_refused_by_every_reader(tmp_path, capsys):
    from jointlimit.poses.recordings import QposLogError

    q = random_unit_quats(30, seed=4)
    times = np.arange(30) * 0.01
    times[12] = times[10]  # frame 13 is earlier than frame 12
    path = save_qpos_log(tmp_path / "back.npz", times, q, {"ball": 0})
    with pytest.raises(QposLogError, match="'time' goes backwards at frame 13"):
        load_poses(path)
    for argv in (
        ["poses", str(path), "--cone", "45"],
        ["train", "--from", str(path), "--epochs", "2", "-o", str(tmp_path / "m.npz")],
    ):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "goes backwards at frame 13" in err, err
    assert not (tmp_path / "m.npz").exists()
    # equal times (a paused recording) are fine
    times[12] = times[11]
    assert len(load_poses(save_qpos_log(tmp_path / "same.npz", times, q, {"ball": 0}))) == 30


def test_assess_errors_are_project_errors():
    import jointlimit as jl
    from jointlimit.poses.assess import AssessError

    q = random_unit_quats(5)
    with pytest.raises(AssessError, match="must not decrease; frame 3"):
        assess(SwingCone(45), q, times=[0.0, 0.2, 0.1, 0.3, 0.4])
    with pytest.raises(jl.Error):
        assess(SwingCone(45), q, times=[0.0, 0.1])
    assert issubclass(AssessError, ValueError)


def test_too_short_or_still_recordings_train_no_map(tmp_path, capsys):
    """One frame, two frames, and 300 copies of one pose (or of one pose and its
    negative, the same orientation) are refused with a project error; the CLI says so in
    one line and writes nothing."""
    import jointlimit as jl
    from jointlimit.poses.learn import (
        MIN_DISTINCT_ORIENTATIONS,
        RecordingTrainingError,
        distinct_orientations,
    )

    q0 = random_unit_quats(1, seed=9)
    still = np.repeat(q0, 300, axis=0)
    still[::2] *= -1.0
    assert distinct_orientations(still) == 1
    assert distinct_orientations(random_unit_quats(50)) == 50
    cfg = SOMConfig(rows=3, cols=3, epochs=2)
    with pytest.raises(RecordingTrainingError, match="1 frame leaves too few"):
        fit_recorded_map(PoseSeries(q0, source="one"), config=cfg)
    with pytest.raises(RecordingTrainingError, match="1 distinct orientation, fewer than"):
        fit_recorded_map(PoseSeries(still), config=cfg)
    few = random_unit_quats(MIN_DISTINCT_ORIENTATIONS - 1, seed=2)
    with pytest.raises(RecordingTrainingError, match="distinct"):
        fit_recorded_map(PoseSeries(np.repeat(few, 10, axis=0)), config=cfg, holdout=0.0)
    with pytest.raises(jl.Error, match="1x3 grid is no map"):
        fit_recorded_map(PoseSeries(random_unit_quats(50)), config=SOMConfig(rows=1, cols=3))
    # just enough distinct orientations train
    ok = random_unit_quats(MIN_DISTINCT_ORIENTATIONS, seed=2)
    fit_recorded_map(PoseSeries(ok), config=cfg, holdout=0.0)
    for name, arr in (("one.npy", q0), ("still.npy", still)):
        np.save(tmp_path / name, arr)
        out = tmp_path / f"{name}.npz"
        assert main(["train", "--from", str(tmp_path / name), "-o", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "Traceback" not in err and "jointlimit train" in err
        assert not out.exists()


def test_a_huge_quaternion_file_is_one_line_without_warnings(tmp_path, capsys):
    """np.save(q * 1e300): the norm overflows to inf inside the reader, silently (the test
    run turns any warning into an error), and the file is refused in one line."""
    from jointlimit.poses.recordings import NPYFileError

    path = tmp_path / "huge.npy"
    np.save(path, random_unit_quats(10) * 1e300)
    with pytest.raises(NPYFileError, match="row 1: .* has norm inf, not unit"):
        load_poses(path)
    assert main(["poses", str(path), "--cone", "45"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "norm inf" in err


def test_a_qpos_log_limb_axis_too_long_to_normalise_is_refused(tmp_path):
    from jointlimit.poses.recordings import QposLogError

    q = random_unit_quats(5, seed=3)
    meta = {"limb_axis": {"ball": [1e308, 1e308, 1e308]}}
    path = save_qpos_log(tmp_path / "m.npz", np.arange(5) * 0.1, q, {"ball": 0}, meta=meta)
    with pytest.raises(QposLogError, match="'limb_axis' of joint 'ball' is too long"):
        load_poses(path)


def test_bvh_limb_axis_skips_a_child_at_the_joint_and_says_when_there_is_none(tmp_path):
    """A first child at the joint itself (offset 0) gave no limb axis, and the default
    was used without a word: the next child away from the joint gives it, and a joint
    with none warns."""
    import warnings

    text = bvh_text(bvh_motion(frames=3))
    # Hips' first child (Shoulder) moved onto the joint: the second (Leg) gives the axis
    zero = text.replace(f"OFFSET {' '.join(map(str, SHOULDER_OFFSET))}", "OFFSET 0.0 0.0 0.0", 1)
    path = tmp_path / "zero.bvh"
    path.write_text(zero)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        hips = load_poses(path, "Hips")
    leg = np.array([-1.0, -1.0, 0.0]) / np.sqrt(2.0)
    expected = quat.rotate(BVH_TO_MUJOCO, leg)
    np.testing.assert_allclose(hips.limb_axis, expected, atol=1e-12)
    # a leaf whose end site sits at the joint: no axis, and a warning that says so
    leafless = text.replace("OFFSET 0.0 -4.0 0.0", "OFFSET 0.0 0.0 0.0", 1)
    path2 = tmp_path / "leaf.bvh"
    path2.write_text(leafless)
    with pytest.warns(UserWarning, match="joint 'Leg' has no child or end site away from it"):
        leg_series = load_poses(path2, "Leg")
    assert leg_series.limb_axis is None
