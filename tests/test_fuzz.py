"""Property-based fuzzing of every file format the project reads.

Each case mutates a valid file (truncation, bit flips, crafted ``.npy`` headers, huge
declared sizes, random text or JSON) and checks that reading it either succeeds or
raises that format's own error (``MapFileError`` for maps, ``BVHFileError``,
``CSVFileError``, ``NPYFileError`` and ``QposLogError`` for recordings, ``PointsFileError``
for ``points.csv``; all derive from ``jointlimit.Error``): never another exception.
A few cases go through the installed command (a subprocess) and must end with exit
status 2 and one line on stderr.
"""

from __future__ import annotations

import concurrent.futures
import io
import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jointlimit.experiments.reproduce import PointsFileError, from_points
from jointlimit.poses.recordings import (
    BVHFileError,
    CSVFileError,
    NPYFileError,
    PoseSeries,
    QposLogError,
    load_poses,
    save_poses_csv,
    save_qpos_log,
)
from jointlimit.som.maps import MapFileError, load_map, save_map
from jointlimit.som.network import SOM, SOMConfig

FUZZ = settings(
    max_examples=int(os.environ.get("JOINTLIMIT_FUZZ_EXAMPLES", "100")),
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)

BVH = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Shoulder
  {
    OFFSET 1 0 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 -1 0
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.0083333
0 0 0 0 0 0 10 20 30
0 0 0 0 0 0 11 21 31
0 0 0 0 0 0 12 22 32
"""


def _small_som() -> SOM:
    rng = np.random.default_rng(0)
    w = rng.normal(size=(9, 4))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    w *= np.where(w[:, :1] < 0.0, -1.0, 1.0)  # canonical (w >= 0), as load_map requires
    return SOM(
        weights=w,
        config=SOMConfig(rows=3, cols=3, epochs=4),
        qe_history=np.linspace(1, 0.5, 4),
        threshold=0.2,
        source={"kind": "cone", "half_angle_deg": 45.0, "axis": [0.0, 0.0, 1.0], "twist": "zero"},
    )


def _bytes_of(writer) -> bytes:
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        return Path(writer(Path(d))).read_bytes()


@pytest.fixture(scope="module")
def valid():
    quats = np.tile([1.0, 0.0, 0.0, 0.0], (5, 1))
    series = PoseSeries(quats, np.arange(5) * 0.01, "Shoulder")
    map_bytes = _bytes_of(lambda d: save_map(_small_som(), d / "m.npz"))
    buf = io.BytesIO()
    np.save(buf, quats)
    return {
        "map": map_bytes,
        "npy": buf.getvalue(),
        "csv": _bytes_of(lambda d: save_poses_csv(d / "p.csv", series)),
        "bvh": BVH.encode(),
        "log": _bytes_of(
            lambda d: save_qpos_log(
                d / "log.npz",
                np.arange(5) * 0.01,
                np.hstack([quats, np.zeros((5, 2))]),
                {"Shoulder": 0},
                meta={"limb_axis": {"Shoulder": [0, 0, -1]}, "neutral": {"Shoulder": [1, 0, 0, 0]}},
            )
        ),
        "points": b"sweep,x,series,seed,mse,mse_raw\nnodes,1,discrete,0,0.5,0.6\n",
    }


def test_the_fuzzed_files_start_from_readable_ones(valid, tmp_path):
    """Each kind's unfuzzed file reads: the fuzzing starts past the loaders' checks."""
    for kind, data in valid.items():
        path = tmp_path / f"ok_{kind}{SUFFIX.get(kind, '.csv')}"
        path.write_bytes(data)
        assert _read(kind, path) is not None, kind


def _read(kind: str, path: Path):
    """Read ``path`` as ``kind``; return the error class that is allowed."""
    if kind == "map":
        return load_map(path)
    if kind == "points":
        return from_points(path)
    return load_poses(path, "Shoulder")


ALLOWED = {
    "map": MapFileError,
    "npy": NPYFileError,
    "csv": CSVFileError,
    "bvh": BVHFileError,
    "log": QposLogError,
    "points": PointsFileError,
}
SUFFIX = {"map": ".npz", "npy": ".npy", "csv": ".csv", "bvh": ".bvh", "log": ".npz"}


def _check(kind: str, data: bytes, folder: Path, suffix: str | None = None) -> None:
    path = folder / f"case{suffix or SUFFIX.get(kind, '.csv')}"
    path.write_bytes(data)
    try:
        _read(kind, path)
    except ALLOWED[kind]:
        pass


def _flip(data: bytes, positions: list[int], bits: list[int]) -> bytes:
    b = bytearray(data)
    for p, bit in zip(positions, bits, strict=False):
        b[p % len(b)] ^= 1 << bit
    return bytes(b)


KINDS = sorted(ALLOWED)


@FUZZ
@given(kind=st.sampled_from(KINDS), cut=st.floats(0, 1))
def test_truncated_files(valid, tmp_path, kind, cut):
    data = valid[kind]
    if data is None:
        pytest.skip("no valid sample of this format")
    _check(kind, data[: int(len(data) * cut)], tmp_path)


@FUZZ
@given(
    kind=st.sampled_from(KINDS),
    positions=st.lists(st.integers(0, 10**6), min_size=1, max_size=8),
    bits=st.lists(st.integers(0, 7), min_size=8, max_size=8),
)
def test_bit_flips(valid, tmp_path, kind, positions, bits):
    data = valid[kind]
    if data is None:
        pytest.skip("no valid sample of this format")
    _check(kind, _flip(data, positions, bits), tmp_path)


@FUZZ
@given(kind=st.sampled_from(KINDS), data=st.binary(max_size=2000))
def test_random_bytes(tmp_path, kind, data):
    _check(kind, data, tmp_path)


@FUZZ
@given(kind=st.sampled_from(["csv", "bvh", "points"]), text=st.text(max_size=400))
def test_random_text(tmp_path, kind, text):
    _check(kind, text.encode("utf-8", "surrogatepass"), tmp_path)


@FUZZ
@given(
    kind=st.sampled_from(["csv", "bvh", "points"]),
    line=st.integers(0, 40),
    junk=st.text(st.characters(codec="utf-8"), max_size=40)
    | st.sampled_from(["inf", "nan", "-1", "0", "1e308", "99999999999", "1e-320", ",,,", '"']),
)
def test_a_line_or_token_replaced(valid, tmp_path, kind, line, junk):
    lines = valid[kind].decode().splitlines()
    i = line % len(lines)
    words = lines[i].split()
    if words:
        words[line % len(words)] = junk
        lines[i] = " ".join(words)
    else:
        lines[i] = junk
    _check(kind, "\n".join(lines).encode(), tmp_path)


def _npy_header(shape, descr: str, fortran: bool = False) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": descr, "fortran_order": fortran, "shape": shape}
    )
    return buf.getvalue()


SHAPES = st.lists(st.integers(0, 2**40), max_size=4).map(tuple)
DESCRS = st.sampled_from(["<f8", "<i8", "|b1", "<U5", "<c16", "|O", "|V8", "<f2", "|S3", ">f8"])


@FUZZ
@given(shape=SHAPES, descr=DESCRS, fortran=st.booleans(), body=st.binary(max_size=256))
def test_crafted_npy_headers(tmp_path, shape, descr, fortran, body):
    _check("npy", _npy_header(shape, descr, fortran) + body, tmp_path)


@FUZZ
@given(
    kind=st.sampled_from(["map", "log"]),
    key=st.sampled_from(
        ["weights", "grid", "config", "source", "threshold", "qe_history", "format"]
        + ["format_version", "qpos", "joints", "qposadr", "time", "meta"]
    ),
    shape=SHAPES,
    descr=DESCRS,
    body=st.binary(max_size=128),
    compress=st.booleans(),
)
def test_crafted_archive_entries(valid, tmp_path, kind, key, shape, descr, body, compress):
    """One entry of a valid archive replaced by an array with any header."""
    data = valid[kind]
    if data is None:
        pytest.skip("no valid sample of this format")
    src = zipfile.ZipFile(io.BytesIO(data))
    out = io.BytesIO()
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with zipfile.ZipFile(out, "w", method) as z:
        for info in src.infolist():
            if info.filename != f"{key}.npy":
                z.writestr(info.filename, src.read(info))
        z.writestr(f"{key}.npy", _npy_header(shape, descr) + body)
    _check(kind, out.getvalue(), tmp_path)


JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner),
    max_leaves=20,
)


def _replace_entry(data: bytes, key: str, value: np.ndarray) -> bytes:
    src = zipfile.ZipFile(io.BytesIO(data))
    buf = io.BytesIO()
    np.save(buf, value, allow_pickle=False)
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as z:
        for info in src.infolist():
            if info.filename != f"{key}.npy":
                z.writestr(info.filename, src.read(info))
        z.writestr(f"{key}.npy", buf.getvalue())
    return out.getvalue()


@FUZZ
@given(
    kind=st.sampled_from(["map", "log"]),
    key=st.sampled_from(["config", "source", "meta"]),
    doc=JSON.map(json.dumps)
    | st.integers(1, 5000).map(lambda n: "[" * n + "]" * n)
    | st.integers(1, 5000).map(lambda n: '{"a":' * n + "1" + "}" * n)
    | st.text(max_size=60),
)
def test_random_json_entries(valid, tmp_path, kind, key, doc):
    """A JSON entry (a map's config or source, a log's meta) replaced by any text."""
    data = valid[kind]
    if data is None:
        pytest.skip("no valid sample of this format")
    _check(kind, _replace_entry(data, key, np.array(doc)), tmp_path)


@FUZZ
@given(kind=st.sampled_from(["npy", "map", "log"]), other=st.sampled_from(["npy", "map", "log"]))
def test_content_of_one_format_under_the_suffix_of_another(valid, tmp_path, kind, other):
    data = valid[kind]
    if data is None:
        pytest.skip("no valid sample of this format")
    _check(other, data, tmp_path)


# ------------------------------------------------------------------ through the command
def _cli(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    return subprocess.run(
        [sys.executable, "-m", "jointlimit", *args],
        capture_output=True,
        text=True,
        timeout=180,
        check=False,
        env=env,
    )


def test_command_line_refuses_fuzzed_files_in_one_line(valid, tmp_path):
    rng = np.random.default_rng(7)
    cases = []
    bvh = tmp_path / "cut.bvh"
    bvh.write_bytes(valid["bvh"][: len(valid["bvh"]) // 2])
    cases.append(["poses", str(bvh), "--joint", "Shoulder", "--cone", "30"])
    inf_time = tmp_path / "inf.bvh"
    inf_time.write_text(BVH.replace("Frame Time: 0.0083333", "Frame Time: inf"))
    cases.append(
        ["train", "--from", str(inf_time), "--joint", "Shoulder", "-o", str(tmp_path / "m.npz")]
    )
    log = tmp_path / "flipped.npz"
    log.write_bytes(_flip(valid["log"], list(rng.integers(0, len(valid["log"]), 6)), [3] * 6))
    cases.append(["poses", str(log), "--cone", "30"])
    deep = tmp_path / "deep.npz"
    z = dict(np.load(io.BytesIO(valid["log"]), allow_pickle=False))
    z["meta"] = np.array("[" * 50_000 + "]" * 50_000)
    np.savez(deep, **z)
    cases.append(["poses", str(deep), "--cone", "30"])
    points = tmp_path / "points.csv"
    points.write_text("sweep,x\na,1\n")
    cases.append(["reproduce", "--from-points", str(points), "--out", str(tmp_path / "r")])
    npz_as_npy = tmp_path / "log.npy"
    npz_as_npy.write_bytes(valid["log"])
    cases.append(["poses", str(npz_as_npy), "--cone", "30"])
    # one process per case, three at a time (each is mostly its interpreter's start-up)
    with concurrent.futures.ThreadPoolExecutor(3) as pool:
        procs = list(pool.map(lambda argv: _cli(*argv), cases))
    for argv, proc in zip(cases, procs, strict=True):
        assert proc.returncode == 2, (argv, proc.stderr)
        assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr, proc.stderr
        assert proc.stderr.startswith(f"jointlimit {argv[0]}: error:")
    assert not (tmp_path / "m.npz").exists() and not (tmp_path / "r").exists()
    assert not [p for p in tmp_path.rglob("*.tmp")]
