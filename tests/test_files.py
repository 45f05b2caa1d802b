"""The one output writer and the bounded readers of ``jointlimit.files``.

Readers are compared with NumPy's own ``np.load``/``json``/``csv`` on valid input, and
must refuse crafted input with the caller's error before allocating what it declares.
"""

from __future__ import annotations

import io
import json
import os
import stat
import zipfile
from pathlib import Path

import numpy as np
import pytest

from jointlimit import files
from jointlimit.errors import Error
from jointlimit.files import (
    MAX_JSON_DEPTH,
    OutputError,
    atomic_output,
    check_output,
    load_json,
    output_set,
    read_csv,
    read_npy,
    read_npz,
    remove_pending,
)


class FmtError(Error, ValueError):
    pass


def err(msg: str) -> FmtError:
    return FmtError(f"f: {msg}")


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp"))


# ------------------------------------------------------------------------------ writer
def test_writes_and_replaces_atomically(tmp_path):
    p = tmp_path / "a.txt"
    with atomic_output(p, "w") as f:
        f.write("one")
    with atomic_output(p, "w") as f:
        f.write("two")
    assert p.read_text() == "two" and leftovers(tmp_path) == []


def test_exception_leaves_the_old_file_and_no_temp(tmp_path):
    p = tmp_path / "a.bin"
    p.write_bytes(b"old")
    with pytest.raises(RuntimeError), atomic_output(p) as f:
        f.write(b"new, half")
        raise RuntimeError("boom")
    assert p.read_bytes() == b"old" and leftovers(tmp_path) == []
    with pytest.raises(KeyboardInterrupt), atomic_output(p) as f:
        f.write(b"new")
        raise KeyboardInterrupt
    assert p.read_bytes() == b"old" and leftovers(tmp_path) == []


def test_new_file_gets_umask_permissions_and_existing_keeps_its_bits(tmp_path):
    p = tmp_path / "new.txt"
    with atomic_output(p, "w") as f:
        f.write("x")
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~mask
    p.chmod(0o640)
    with atomic_output(p, "w") as f:
        f.write("y")
    assert stat.S_IMODE(p.stat().st_mode) == 0o640 and p.read_text() == "y"


def test_read_only_target_is_refused(tmp_path):
    p = tmp_path / "ro.txt"
    p.write_text("keep")
    p.chmod(0o444)
    with pytest.raises(OutputError, match="read-only"), atomic_output(p, "w") as f:
        f.write("x")
    assert p.read_text() == "keep"


def test_non_regular_targets_are_refused(tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    folder = tmp_path / "dir"
    folder.mkdir()
    cases = ((fifo, "a FIFO; not"), (folder, "a folder; not"), ("/dev/null", "a character device"))
    for target, what in cases:
        with pytest.raises(OutputError, match=what), atomic_output(target) as f:
            f.write(b"x")
    assert stat.S_ISFIFO(fifo.stat().st_mode) and folder.is_dir()
    assert leftovers(tmp_path) == []


def test_symlink_is_followed_to_its_regular_file(tmp_path):
    real = tmp_path / "real.txt"
    real.write_text("old")
    real.chmod(0o600)
    link = tmp_path / "link.txt"
    link.symlink_to(real)
    with atomic_output(link, "w") as f:
        f.write("new")
    assert link.is_symlink() and real.read_text() == "new"
    assert stat.S_IMODE(real.stat().st_mode) == 0o600
    dangling = tmp_path / "dangling.txt"
    dangling.symlink_to(tmp_path / "nowhere")
    with pytest.raises(OutputError, match="link to nothing"), atomic_output(dangling) as f:
        f.write(b"x")
    to_fifo = tmp_path / "to_fifo"
    os.mkfifo(tmp_path / "fifo")
    to_fifo.symlink_to(tmp_path / "fifo")
    with pytest.raises(OutputError, match="a FIFO; not replacing"), atomic_output(to_fifo) as f:
        f.write(b"x")


@pytest.mark.parametrize("length", [249, 255])
def test_long_names_get_temporary_names_that_fit(tmp_path, length):
    p = tmp_path / ("n" * (length - 4) + ".npz")
    assert len(p.name) == length
    with atomic_output(p) as f:
        f.write(b"data")
    assert p.read_bytes() == b"data" and leftovers(tmp_path) == []


def test_empty_path_and_file_parent_are_one_clear_error(tmp_path):
    for empty in ("", " "):
        with pytest.raises(OutputError, match="empty output path"), atomic_output(empty) as f:
            f.write(b"x")
    with pytest.raises(OutputError, match=r"^\.: a folder; not replacing it"):  # (was "empty")
        check_output(".")
    r, w = os.pipe()  # /dev/stdout on a pipe: a link into /proc that resolves to nothing
    try:
        link = tmp_path / "stdout"
        link.symlink_to(f"/proc/self/fd/{w}")
        if os.path.exists(link):
            with pytest.raises(OutputError, match="a symbolic link to a FIFO; not replacing"):
                check_output(link)
    finally:
        os.close(r)
        os.close(w)
    blocker = tmp_path / "file"
    blocker.write_text("I am a file")
    for target in (blocker / "x.png", blocker / "sub" / "x.png"):
        with pytest.raises(OutputError, match="not a folder"), atomic_output(target) as f:
            f.write(b"x")
        with pytest.raises(OutputError, match="not a folder"):
            check_output(target)
    assert blocker.read_text() == "I am a file"


def test_a_name_over_the_file_system_limit_is_refused_before_writing(tmp_path):
    """A name longer than the file system allows, anywhere along the path, fails the
    check made before a long run (not the first write after it), in one line."""
    long = "b" * 300
    for target in (tmp_path / long, tmp_path / long / "x.json", tmp_path / "a" / long / "x"):
        with pytest.raises(OutputError, match="300 bytes long, over the 255"):
            check_output(target)
        with pytest.raises(OutputError, match="over the 255"), atomic_output(target) as f:
            f.write(b"x")
    assert list(tmp_path.iterdir()) == []


def test_suffix_must_match_the_format(tmp_path):
    with (
        pytest.raises(OutputError, match=".npz"),
        atomic_output(tmp_path / "m.png", suffixes=(".npz",)) as f,
    ):
        f.write(b"x")
    with atomic_output(tmp_path / "m.NPZ", suffixes=(".npz",)) as f:
        f.write(b"x")
    with pytest.raises(OutputError, match=".png"):
        check_output(tmp_path / "x.pdf", (".png",))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.NPZ"]


def test_output_set_commits_all_at_once(tmp_path):
    a, b = tmp_path / "a.txt", tmp_path / "sub" / "b.txt"
    a.write_text("old a")
    with output_set():
        with atomic_output(a, "w") as f:
            f.write("new a")
        assert a.read_text() == "old a"  # nothing renamed before the set ends
        with atomic_output(b, "w") as f:
            f.write("new b")
        assert not b.exists()
    assert a.read_text() == "new a" and b.read_text() == "new b"
    assert leftovers(tmp_path) == [] and leftovers(tmp_path / "sub") == []


def test_output_set_failure_leaves_the_old_set(tmp_path):
    a, b = tmp_path / "a.txt", tmp_path / "b.txt"
    a.write_text("old a")
    b.write_text("old b")
    with pytest.raises(RuntimeError), output_set():
        with atomic_output(a, "w") as f:
            f.write("new a")
        with atomic_output(b, "w") as f:
            f.write("new b")
        raise RuntimeError("fails after both were written, before the renames")
    assert (a.read_text(), b.read_text()) == ("old a", "old b")
    # a bad second target, refused at open: the first stays as it was too
    (tmp_path / "blocker").write_text("")
    with pytest.raises(OutputError), output_set():
        with atomic_output(a, "w") as f:
            f.write("new a")
        with atomic_output(tmp_path / "blocker" / "c.txt", "w") as f:
            f.write("c")
    assert a.read_text() == "old a" and leftovers(tmp_path) == []


def test_output_set_nested_and_rewritten(tmp_path):
    a = tmp_path / "a.txt"
    with output_set():
        with atomic_output(a, "w") as f:
            f.write("first")
        with output_set():  # joins the outer set
            with atomic_output(a, "w") as f:
                f.write("second")
        assert not a.exists()
    assert a.read_text() == "second" and leftovers(tmp_path) == []


def test_remove_pending_clears_unfinished_temporaries(tmp_path):
    a = tmp_path / "a.txt"
    with pytest.raises(KeyboardInterrupt), output_set():
        with atomic_output(a, "w") as f:
            f.write("x")
        with atomic_output(tmp_path / "b.txt", "w") as f:
            assert len(leftovers(tmp_path)) == 2
            assert remove_pending() == 2  # what a signal handler does before exiting
            assert leftovers(tmp_path) == []
            raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------ JSON
def test_json_depth_and_size_are_bounded():
    deep = "[" * 100_000 + "]" * 100_000
    with pytest.raises(FmtError, match="nested 100000 deep"):
        load_json(deep, err, kind=None)
    ok = "[" * MAX_JSON_DEPTH + "]" * MAX_JSON_DEPTH
    assert load_json(ok, err, kind=None) == json.loads(ok)
    # brackets inside strings are text, not nesting
    assert load_json(json.dumps({"a": "[" * 1000}), err) == {"a": "[" * 1000}
    with pytest.raises(FmtError, match="over the"):
        load_json(json.dumps({"a": "x" * (files.MAX_JSON_BYTES + 1)}), err)
    with pytest.raises(FmtError, match="JSON object"):
        load_json("[1, 2]", err)
    with pytest.raises(FmtError, match="not valid JSON"):
        load_json('{"a": NaN}', err)
    with pytest.raises(FmtError, match="not valid JSON"):
        load_json('{"a": ', err)


# ------------------------------------------------------------------------------- NPY
@pytest.mark.parametrize(
    "array",
    [
        np.arange(12.0).reshape(3, 4),
        np.asfortranarray(np.arange(24.0).reshape(2, 3, 4)),
        np.array("a string"),
        np.array(["ab", "c"]),
        np.arange(5, dtype=np.int32),
        np.zeros((0, 4)),
        np.array(3.5),
    ],
)
def test_npy_reader_agrees_with_numpy(tmp_path, array):
    p = tmp_path / "a.npy"
    np.save(p, array)
    got = read_npy(p, err)
    ref = np.load(p, allow_pickle=False)
    assert got.dtype == ref.dtype and got.shape == ref.shape
    np.testing.assert_array_equal(got, ref)


def _npy_with_header(shape, dtype="<f8", body=b"") -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": dtype, "fortran_order": False, "shape": shape}
    )
    return buf.getvalue() + body


def test_npy_huge_declared_shape_is_refused_before_allocation(tmp_path):
    p = tmp_path / "huge.npy"
    p.write_bytes(_npy_with_header((10**12, 4), body=b"\0" * 64))
    with pytest.raises(FmtError, match="over the"):
        read_npy(p, err)
    p.write_bytes(_npy_with_header((1000, 4), body=b"\0" * 64))
    with pytest.raises(FmtError, match="truncated"):
        read_npy(p, err)
    p.write_bytes(_npy_with_header((2,), dtype="|O", body=b"\0" * 16))
    with pytest.raises(FmtError, match="an object array, which would need pickle"):
        read_npy(p, err)
    structured = tmp_path / "struct.npy"
    np.save(structured, np.zeros(3, dtype=[("w", "f8"), ("x", "f8"), ("y", "f8"), ("z", "f8")]))
    with pytest.raises(FmtError, match="named or nested fields") as info:
        read_npy(structured, err)
    assert "pickle" not in str(info.value)


def test_npy_and_npz_are_told_apart_by_content(tmp_path):
    npz_named_npy = tmp_path / "x.npy"
    with open(npz_named_npy, "wb") as f:
        np.savez(f, a=np.zeros(3))
    with pytest.raises(FmtError, match="npz archive, not a single"):
        read_npy(npz_named_npy, err)
    npy_named_npz = tmp_path / "x.npz"
    with open(npy_named_npz, "wb") as f:
        np.save(f, np.zeros(3))
    with pytest.raises(FmtError, match="single .npy array, not an .npz"):
        read_npz(npy_named_npz, err)


def test_npz_reader_agrees_with_numpy(tmp_path):
    p = tmp_path / "a.npz"
    arrays = {"w": np.arange(8.0).reshape(2, 4), "s": np.array("{}"), "g": np.array([5, 5])}
    np.savez(p, **arrays)
    got = read_npz(p, err)
    with np.load(p, allow_pickle=False) as ref:
        assert sorted(got) == sorted(ref.files)
        for k in ref.files:
            np.testing.assert_array_equal(got[k], ref[k])
    np.savez_compressed(p, **arrays)
    for k, v in read_npz(p, err).items():
        np.testing.assert_array_equal(v, arrays[k])


def test_npz_that_inflates_far_beyond_its_size_is_refused(tmp_path):
    p = tmp_path / "bomb.npz"
    # 200 MB of zeros compress to about 200 kB: far more than the file implies
    with zipfile.ZipFile(p, "w", zipfile.ZIP_DEFLATED) as z, z.open("qe_history.npy", "w") as f:
        f.write(_npy_with_header((25_000_000,)))
        chunk = b"\0" * (1 << 20)
        for _ in range(200):
            f.write(chunk)
    assert p.stat().st_size < 2_000_000
    with pytest.raises(FmtError, match="inflate"):
        read_npz(p, err)


def test_npz_member_with_a_crafted_header_is_refused(tmp_path):
    p = tmp_path / "crafted.npz"
    with zipfile.ZipFile(p, "w") as z:
        z.writestr("weights.npy", _npy_with_header((10**9, 4), body=b"\0" * 32))
    with pytest.raises(FmtError, match="entry 'weights'"):
        read_npz(p, err)
    # not needed by the caller: left out instead of refused
    assert read_npz(p, err, keys=("other",)) == {}


# ------------------------------------------------------------------------------- CSV
def test_csv_reader_agrees_with_csv_module(tmp_path):
    import csv

    p = tmp_path / "a.csv"
    p.write_text('a,b,c\n1,"x,y",3\n\n4,5,6\n')
    header, rows = read_csv(p, err, required=("a", "c"))
    ref = list(csv.reader(io.StringIO(p.read_text())))
    assert header == ref[0] and [r for _, r in rows] == [r for r in ref[1:] if r]
    assert [line for line, _ in rows] == [2, 4]


def test_csv_long_fields_and_missing_columns_are_refused(tmp_path):
    p = tmp_path / "a.csv"
    p.write_text("a,b\n1," + "9" * (files.MAX_CSV_FIELD + 1) + "\n")
    with pytest.raises(FmtError, match="line 2: a field of"):
        read_csv(p, err)
    p.write_text("a,b\n1," + "9" * 200_000 + "\n")  # beyond the csv module's own limit
    with pytest.raises(FmtError, match="line 2"):
        read_csv(p, err)
    p.write_text("a,b\n1,2\n")
    with pytest.raises(FmtError, match="missing columns c"):
        read_csv(p, err, required=("a", "c"))
    p.write_bytes(b"a,b\n\xff\xfe,1\n")
    with pytest.raises(FmtError, match="line 2: not UTF-8"):
        read_csv(p, err)
    p.write_bytes(b"")
    with pytest.raises(FmtError, match="empty"):
        read_csv(p, err)
    with pytest.raises(FmtError, match="not a regular file"):
        read_csv(tmp_path, err)


def test_a_refused_rename_is_the_library_s_error_naming_the_output(tmp_path, monkeypatch):
    """An append-only folder refuses the final rename (EPERM): the command printed
    Python's own errno line, naming the temporary file."""
    import errno

    from jointlimit import files

    def refuse(src, dst):
        raise PermissionError(errno.EPERM, "Operation not permitted", src, None, dst)

    monkeypatch.setattr(files.os, "replace", refuse)
    target = tmp_path / "m.txt"
    with pytest.raises(files.OutputError, match=r"m\.txt: cannot put the finished file in place"):
        with files.atomic_output(target, "w") as f:
            f.write("x")
    assert list(tmp_path.iterdir()) == []  # (the temporary file is gone, nothing written)
