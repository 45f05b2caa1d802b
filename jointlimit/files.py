"""Files in and out: bounded readers for every format the project reads, and one writer.

Reading
    Every reader refuses, with the caller's error type and the file named, what would
    otherwise end in an unrelated exception or an unbounded allocation:

    * :func:`read_text`: a regular file of at most ``max_bytes`` (default
      :data:`MAX_TEXT_BYTES`), decoded as UTF-8.
    * :func:`load_json`: at most :data:`MAX_JSON_BYTES` of text nested at most
      :data:`MAX_JSON_DEPTH` deep (checked before parsing, so deep nesting never reaches
      the recursive parser), strict JSON (no NaN).
    * :func:`read_npy` / :func:`read_npz`: the ``.npy`` header of every array is read and
      checked before any data is allocated: no object dtype, no more than ``max_bytes``
      (default :data:`MAX_ARRAY_BYTES`) per array, no more bytes than the file (or the
      archive member) holds. An archive is refused when its members inflate to more than
      :data:`MAX_INFLATION` times the file's size (plus 1 MiB), when it has more than
      :data:`MAX_MEMBERS` members, and when its content is not what its suffix says (an
      ``.npz`` named ``.npy`` or the other way round).
    * :func:`read_csv`: no field longer than :data:`MAX_CSV_FIELD` characters, required
      columns present, each row's line number kept for messages.

Writing
    :func:`atomic_output` writes a temporary file beside the target and renames it over
    the target when the block ends without an exception; on any exception (including
    ``KeyboardInterrupt``) the temporary file is removed and the target is left as it
    was, and :func:`remove_pending` removes every unfinished one (the command line's
    SIGINT/SIGTERM handler calls it before exiting). It refuses
    an empty path, a target that exists but is not a regular file (folder, FIFO, device,
    socket), a read-only target, a parent that is not a folder, and (with ``suffixes``) a
    name whose suffix does not match the format. A symbolic link to a regular file is
    followed: the file it points to is replaced and the link stays. An existing target's
    permission bits are kept; a new file gets ``0666 & ~umask``. Temporary names fit in
    the file system's name limit whatever the target's name length.

    Inside :func:`output_set`, every :func:`atomic_output` of the block is committed
    together when the block ends: all files are first written to temporary files, then
    all renamed, with SIGINT and SIGTERM held back during the renames; an exception
    before the renames leaves every old file untouched.
"""

from __future__ import annotations

import contextlib
import contextvars
import csv
import errno
import io
import json
import math
import os
import re
import secrets
import signal
import stat
import zipfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np

from .errors import Error

try:
    import fcntl
except ImportError:  # (not POSIX: output sets commit unlocked)
    fcntl = None

__all__ = [
    "OutputError",
    "atomic_output",
    "output_set",
    "retire_output",
    "remove_pending",
    "check_suffix",
    "check_output",
    "checked_input",
    "named",
    "path_text",
    "shown_name",
    "inputs_guarded",
    "note_input",
    "json_ready",
    "read_text",
    "load_json",
    "read_npy",
    "read_npz",
    "read_csv",
    "MAX_TEXT_BYTES",
    "MAX_JSON_BYTES",
    "MAX_JSON_DEPTH",
    "MAX_ARRAY_BYTES",
    "MAX_INFLATION",
    "MAX_MEMBERS",
    "MAX_CSV_FIELD",
]

#: Largest text file read (BVH, CSV): 256 MiB.
MAX_TEXT_BYTES = 256 << 20
#: Largest JSON document inside a file (a map's ``config``/``source``, a log's ``meta``).
MAX_JSON_BYTES = 1 << 20
#: Deepest nesting of JSON arrays and objects accepted.
MAX_JSON_DEPTH = 32
#: Largest single array read from a ``.npy`` or ``.npz``: 1 GiB.
MAX_ARRAY_BYTES = 1 << 30
#: Largest ratio of an archive's inflated members to its size on disk.
MAX_INFLATION = 100
#: Most members accepted in an ``.npz``.
MAX_MEMBERS = 64
#: Longest CSV field accepted, in characters (numbers and joint names are far shorter).
MAX_CSV_FIELD = 4096

ErrorFactory = Callable[[str], Exception]

#: The files read while :func:`inputs_guarded` holds, ``(st_dev, st_ino) -> name``: an
#: output that is one of them is refused (a command whose ``--out`` or ``-o`` names its
#: own input would replace what it read). None outside a guarded block: a library user
#: may well load a map and save over it.
_INPUTS: contextvars.ContextVar[dict | None] = contextvars.ContextVar(
    "jointlimit_inputs", default=None
)


@contextlib.contextmanager
def inputs_guarded() -> Iterator[None]:
    """Within the block, every file the readers here open (and those passed to
    :func:`note_input`) is an input, and :func:`atomic_output` / :func:`check_output`
    refuse to replace one. The command line runs each command in one."""
    token = _INPUTS.set({})
    try:
        yield
    finally:
        _INPUTS.reset(token)


def note_input(path, st: os.stat_result | None = None) -> None:
    """Count ``path`` (read by other means, e.g. MuJoCo's MJCF loader) as an input of
    the guarded block, if one holds; a path that cannot be looked up is left out."""
    seen = _INPUTS.get()
    if seen is None:
        return
    if st is None:
        try:
            st = os.stat(path)
        except (OSError, ValueError):
            return
    seen.setdefault((st.st_dev, st.st_ino), str(path))


class OutputError(Error, ValueError):
    """An output path that cannot be written as asked (the message names it)."""


# ------------------------------------------------------------------------------ writing
_PENDING: set[str] = set()  # temporary files not yet renamed or removed
_MADE: list[Path] = []  # folders made for outputs not yet committed (_remove_made)
_GROUP: contextvars.ContextVar[_OutputSet | None] = contextvars.ContextVar(
    "jointlimit_output_set", default=None
)


def check_suffix(path, suffixes: Sequence[str]) -> None:
    """Raise :class:`OutputError` unless ``path`` ends in one of ``suffixes``
    (compared without case, e.g. ``(".png", ".pdf")``)."""
    name = Path(path).name
    if name.lower() in tuple(s.lower() for s in suffixes):  # ".npz": a suffix, no name
        raise OutputError(f"{path}: the file name is only its suffix; name the file before it")
    suffix = Path(path).suffix.lower()
    if suffix not in tuple(s.lower() for s in suffixes):
        raise OutputError(
            f"{path}: the file name must end in {' or '.join(suffixes)} for this output"
        )


def check_output(path, suffixes: Sequence[str] | None = None) -> Path:
    """Check, without writing anything, that :func:`atomic_output` would accept ``path``
    (so that a long computation can fail before it starts); return the file to replace."""
    target = _target(path, create=False)
    if suffixes is not None:
        check_suffix(path, suffixes)
    return target


def _target(path, create: bool = True) -> Path:
    """The regular file to replace for ``path``, after the writer's checks."""
    path = Path(path_text(path, "output", OutputError))
    _check_name_lengths(path)
    _check_no_parent_past_missing(path)
    if path.is_symlink():
        try:
            path = path.resolve(strict=True)
        except (OSError, RuntimeError):
            kind = _kind_at(path)  # /dev/stdout on a pipe: a link into /proc that stats
            if kind is not None:
                raise OutputError(f"{path}: a symbolic link to {kind}; not replacing it") from None
            raise OutputError(f"{path}: a symbolic link to nothing; not following it") from None
    try:
        st = os.stat(path)
    except FileNotFoundError:
        st = None
    except NotADirectoryError:
        raise OutputError(f"{path}: a parent of the output is a file, not a folder") from None
    except OSError as exc:  # a name too long, a loop of links, no permission to look
        raise OutputError(f"{path}: cannot be looked up ({exc.strerror or exc})") from None
    if st is not None:
        if not stat.S_ISREG(st.st_mode):
            kind = _kind(st.st_mode)
            raise OutputError(f"{path}: {kind}; not replacing it")
        read = (_INPUTS.get() or {}).get((st.st_dev, st.st_ino))
        if read is not None:
            same = "" if Path(read) == path else f" (read as {read})"
            raise OutputError(
                f"{path}: an input of this command{same}; not replacing it with an output: "
                "give another -o or --out"
            )
        if not st.st_mode & 0o222 or not os.access(path, os.W_OK):
            raise OutputError(f"{path}: read-only; not replacing it")
    parent = path.parent
    for p in (parent, *parent.parents):
        if p.exists() or p.is_symlink():
            if not p.is_dir():
                raise OutputError(f"{path}: {p} is not a folder")
            break
    if not create:
        return path
    missing = []  # the folders this creates, deepest first
    for p in (parent, *parent.parents):
        if p.exists() or p.is_symlink():
            break
        missing.append(p)
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{path}: cannot create its folder ({exc.strerror or exc})") from None
    _MADE.extend(missing)
    return path


def _check_no_parent_past_missing(path: Path) -> None:
    """Refuse ``..`` after a folder that does not exist (``new/../x``): the system can
    look the file up only once the writer has made that folder, so the checks above
    would pass over the file it names (an input of the command, say), and the writer
    would leave the folder behind."""
    parts = path.parts
    for i in range(1, len(parts)):
        prefix = Path(*parts[:i])
        if not os.path.lexists(prefix):
            if ".." in parts[i:]:
                raise OutputError(
                    f"{path}: '..' after {prefix}, a folder that does not exist; "
                    "give the output's path without it"
                )
            return


def _check_name_lengths(path: Path) -> None:
    """Every name along ``path`` fits the file system's limit on a name's length (that
    of the nearest folder of it that exists), so that a long run does not fail when it
    first writes."""
    folder = path.parent

    def is_dir(p: Path) -> bool:
        try:
            return p.is_dir()
        except OSError:  # (a name too long to look up)
            return False

    while not is_dir(folder) and folder != folder.parent:
        folder = folder.parent
    most = _name_max(folder)
    for part in path.parts:
        if len(os.fsencode(part)) > most:
            raise OutputError(
                f"{path}: the name {part[:24]}... is {len(os.fsencode(part))} bytes long, "
                f"over the {most} a file name may have"
            )


def _name_max(folder: Path) -> int:
    try:
        return int(os.pathconf(folder, "PC_NAME_MAX"))
    except (OSError, ValueError, AttributeError):
        return 255


def _temp_name(path: Path) -> str:
    """``.NAME.RANDOM.tmp`` beside ``path``, NAME shortened to fit the name limit."""
    tail = f".{secrets.token_hex(4)}.tmp"
    room = _name_max(path.parent) - len(tail) - 1
    name = path.name
    while len(os.fsencode(name)) > room:
        name = name[:-1]
    return str(path.parent / f".{name}{tail}")


def _open_temp(path: Path, keep_mode: int | None) -> tuple[int, str]:
    for _ in range(100):
        tmp = _temp_name(path)
        try:
            with _signals_held():  # created and registered for clean-up, or neither
                fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
                _PENDING.add(tmp)
                mode = keep_mode if keep_mode is not None else 0o666 & ~_umask()
        except FileExistsError:
            continue
        except OSError as exc:
            raise OutputError(f"{path}: cannot write beside it ({exc.strerror or exc})") from None
        os.fchmod(fd, mode)
        return fd, tmp
    raise OutputError(f"{path}: no free temporary name beside it")


#: Errors of writing an output's bytes (a full disk or quota, a file over the size
#: limit, a failing device): the target's fault, reported as an :class:`OutputError`.
_WRITE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EIO})


def _discard(tmp: str) -> None:
    with contextlib.suppress(OSError):
        os.unlink(tmp)
    _PENDING.discard(tmp)


@contextlib.contextmanager
def atomic_output(path, mode: str = "wb", *, suffixes: Sequence[str] | None = None) -> Iterator:
    """Open a temporary file beside ``path``; when the block succeeds, rename it over
    ``path`` (or, inside :func:`output_set`, when the set commits).

    Args:
        path: the target (see the module docstring for what is refused).
        mode: ``"wb"`` or ``"w"`` (UTF-8 text).
        suffixes: the suffixes the format allows, e.g. ``(".npz",)``; None: any.

    Raises:
        OutputError: the target cannot be written as asked.
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"mode must be 'wb' or 'w'; got {mode!r}")
    target = _target(path)
    if suffixes is not None:
        check_suffix(path, suffixes)
    keep = stat.S_IMODE(os.stat(target).st_mode) if target.exists() else None
    fd, tmp = _open_temp(target, keep)
    try:
        kw = {"encoding": "utf-8", "newline": ""} if mode == "w" else {}
        with os.fdopen(fd, mode, **kw) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        group = _GROUP.get()
        if group is not None:
            group.add(tmp, target)
        else:
            try:
                os.replace(tmp, target)
            except OSError as exc:  # (EPERM: an append-only folder, another's sticky file)
                raise OutputError(
                    f"{path}: cannot put the finished file in place ({exc.strerror or exc});"
                    " it was not written"
                ) from None
            _PENDING.discard(tmp)
    except OSError as exc:
        _discard(tmp)
        if _GROUP.get() is None:  # (a set's discard does it for the set)
            _remove_made()
        if exc.errno in _WRITE_ERRNOS:
            raise OutputError(
                f"{path}: cannot write it ({exc.strerror or exc}); it was not written"
            ) from None
        raise
    except BaseException:
        _discard(tmp)
        if _GROUP.get() is None:
            _remove_made()
        raise


class _OutputSet:
    def __init__(self):
        self.items: dict[Path, str] = {}
        self.retired: list[Path] = []

    def add(self, tmp: str, target: Path) -> None:
        old = self.items.pop(target, None)
        if old is not None:
            _discard(old)
        self.items[target] = tmp

    def discard(self) -> None:
        for tmp in self.items.values():
            _discard(tmp)
        self.items.clear()
        self.retired.clear()
        _remove_made()

    def commit(self) -> None:
        done: list[Path] = []
        try:
            # a SIGINT/SIGTERM waits until every file is renamed; another process's set
            # into the same folders waits for this one (never a mix of the two runs)
            with _signals_held(), _folders_locked([*self.items, *self.retired]):
                for target, tmp in self.items.items():
                    os.replace(tmp, target)
                    _PENDING.discard(tmp)
                    done.append(target)
                for target in self.retired:
                    if target not in self.items and (target.is_file() or target.is_symlink()):
                        target.unlink(missing_ok=True)
        except OSError as exc:
            self.discard()
            raise OutputError(
                f"{exc.filename or 'output'}: renaming failed ({exc.strerror or exc}); "
                f"already replaced: {', '.join(map(str, done)) or 'none'}"
            ) from None
        self.items.clear()
        self.retired.clear()
        _MADE.clear()  # they hold the outputs now


def retire_output(target) -> None:
    """Remove ``target`` (a file a command writes on some runs only: a picture it could
    not draw this time), so that an earlier run's copy does not stand beside this run's
    outputs as if it were one of them: when the :func:`output_set` commits, or now
    outside one. A directory or other non-file is left alone (the check before the run
    refuses those)."""
    target = Path(target)
    group = _GROUP.get()
    if group is not None:
        group.retired.append(target)
    elif target.is_file() or target.is_symlink():
        target.unlink(missing_ok=True)


@contextlib.contextmanager
def output_set() -> Iterator[None]:
    """Commit every :func:`atomic_output` inside the block at once, when it ends.

    Nested sets join the outermost one. On an exception in the block no target changes.
    """
    if _GROUP.get() is not None:
        yield
        return
    group = _OutputSet()
    token = _GROUP.set(group)
    try:
        yield
    except BaseException:
        group.discard()
        raise
    finally:
        _GROUP.reset(token)
    group.commit()


@contextlib.contextmanager
def _folders_locked(targets) -> Iterator[None]:
    """Hold an exclusive ``flock`` on the folder of each of ``targets`` (in one order,
    so that two sets sharing folders cannot wait on each other) for the block: two
    commands committing their sets into one ``--out`` at once then commit one after
    the other. Where a folder cannot be locked (no ``fcntl``, a file system without
    locks) the block runs unlocked, as before."""
    with contextlib.ExitStack() as stack:
        for folder in sorted({Path(t).parent for t in targets}, key=str):
            if fcntl is None:
                break
            try:
                fd = os.open(folder, os.O_RDONLY)
            except OSError:
                continue
            stack.callback(os.close, fd)
            with contextlib.suppress(OSError):
                fcntl.flock(fd, fcntl.LOCK_EX)
        yield


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """Hold SIGINT and SIGTERM back (they are delivered when the block ends)."""
    held = {signal.SIGINT, signal.SIGTERM}
    try:
        old = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    except (AttributeError, OSError, ValueError):  # no POSIX signal masks here
        yield
        return
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def remove_pending() -> int:
    """Remove every temporary file this process has open and not yet committed, and the
    folders it made for them that are left empty (for a signal handler about to exit);
    return how many files."""
    n = 0
    for tmp in list(_PENDING):
        _discard(tmp)
        n += 1
    _remove_made()
    return n


def _remove_made() -> None:
    """Remove the folders made for outputs (:data:`_MADE`) that hold nothing: a run that
    ends before its outputs are committed leaves no empty folder behind."""
    for folder in sorted(set(_MADE), key=lambda p: len(p.parts), reverse=True):
        with contextlib.suppress(OSError):  # not empty (or gone): left as it is
            folder.rmdir()
    _MADE.clear()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def json_ready(o):
    """``o`` with NaN and infinities as None, NumPy scalars as Python numbers, tuples as
    lists and keys as strings, so that ``json.dumps(..., allow_nan=False)`` gives strict
    JSON."""
    if isinstance(o, dict):
        return {str(k): json_ready(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [json_ready(v) for v in o]
    if hasattr(o, "item") and not isinstance(o, (str, bytes)):  # NumPy scalar
        o = o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


# ------------------------------------------------------------------------------ reading
#: What a path names where it is not a regular file, by the test of its mode.
_KINDS = (
    (stat.S_ISDIR, "a folder"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISFIFO, "a FIFO"),
    (stat.S_ISSOCK, "a socket"),
)


def path_text(path, what: str, error: ErrorFactory) -> str:
    """``path`` (a ``str``, ``bytes`` or ``os.PathLike``) as text, checked to be a
    usable name: the caller's ``error`` for another type, an empty name or a NUL
    character (which no file system takes)."""
    if not isinstance(path, str | bytes | os.PathLike):
        raise error(f"the {what} must be named by a str or os.PathLike; got {type(path).__name__}")
    try:
        text = os.fsdecode(os.fspath(path))
    except (TypeError, UnicodeError) as exc:
        raise error(f"the {what} name cannot be read as a path ({exc})") from None
    if not text.strip():
        raise error(f"empty {what} path")
    if "\0" in text:
        raise error(f"a {what} name cannot hold a NUL character")
    return text


def shown_name(name) -> str:
    """``name`` (a path or text) as it can be printed or drawn: bytes of a file name that
    are not UTF-8 (legal on Linux; Python reads them as escapes, which neither MuJoCo
    nor matplotlib takes) shown as ``\\xff``."""
    return os.fsencode(os.fspath(name)).decode("utf-8", "backslashreplace")


def checked_input(path, what: str, error: Callable[[Path | None, str], Exception]) -> Path:
    """``path`` if it names a regular file (a link to one counts); else
    ``error(path, message)`` saying what is there instead: no such file (or a broken
    link), a folder, a FIFO, a device, a loop of links; ``error(None, message)`` where
    ``path`` is no file name at all (:func:`path_text`). ``what`` names the file's role
    ("map", "pose")."""
    p = Path(path_text(path, f"{what} file", lambda m: error(None, m)))
    try:
        mode = os.stat(p).st_mode
    except FileNotFoundError:
        link = " (a broken symbolic link)" if p.is_symlink() else ""
        raise error(p, f"no such {what} file{link}") from None
    except OSError as exc:  # a loop of links, a name too long, no permission to look
        raise error(p, f"cannot read the {what} file ({exc.strerror or exc})") from None
    if not stat.S_ISREG(mode):
        raise error(p, f"is {_kind(mode)}, not a {what} file")
    return p


def _kind(mode: int, default: str | None = "not a regular file") -> str | None:
    """What a file of ``mode`` is where it is not a regular one (:data:`_KINDS`), else
    ``default``."""
    return next((name for test, name in _KINDS if test(mode)), default)


def _kind_at(path) -> str | None:
    """What ``path`` names where it is not a regular file (:data:`_KINDS`), or None."""
    try:
        mode = os.stat(path).st_mode
    except (OSError, ValueError):
        return None
    return _kind(mode, None)


def named(cls: type[Exception]) -> Callable[[Path | None, str], Exception]:
    """The ``error`` of :func:`checked_input` for an exception class: the message
    after the path, where there is one."""
    return lambda p, m: cls(m if p is None else f"{p}: {m}")


def _regular_size(path: Path, error: ErrorFactory) -> int:
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise error("no such file") from None
    except OSError as exc:
        raise error(f"cannot read ({exc.strerror or exc})") from None
    if not stat.S_ISREG(st.st_mode):
        raise error("not a regular file")
    note_input(path, st)
    return st.st_size


def read_text(path, error: ErrorFactory, *, max_bytes: int = MAX_TEXT_BYTES) -> str:
    """The UTF-8 text of the regular file ``path``, at most ``max_bytes`` long.

    ``error(message)`` builds the exception raised (it should name the file).
    """
    path = Path(path)
    size = _regular_size(path, error)
    if size > max_bytes:
        raise error(f"{size} bytes, over the {max_bytes}-byte limit for this format")
    try:
        with open(path, "rb") as f:
            data = f.read(max_bytes + 1)
    except OSError as exc:
        raise error(f"cannot read ({exc.strerror or exc})") from None
    if len(data) > max_bytes:
        raise error(f"over the {max_bytes}-byte limit for this format")
    if b"\x00" in data:
        raise error("binary data (a NUL byte) in a text format")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise error(f"line {line}: not UTF-8 text") from None


_STRING = re.compile(r'"(?:[^"\\]|\\.)*"', re.DOTALL)


def _json_depth(text: str) -> int:
    brackets = re.sub(r"[^\[\]{}]", "", _STRING.sub("", text))
    if not brackets:
        return 0
    steps = np.frombuffer(brackets.encode("ascii"), dtype=np.uint8)
    depth = np.cumsum(np.where((steps == ord("[")) | (steps == ord("{")), 1, -1))
    return int(depth.max())


def _no_constant(name: str):
    raise ValueError(f"{name} is not valid JSON")


def load_json(
    text: str,
    error: ErrorFactory,
    *,
    what: str = "JSON",
    max_bytes: int = MAX_JSON_BYTES,
    max_depth: int = MAX_JSON_DEPTH,
    kind: type | None = dict,
):
    """Parse ``text`` as strict JSON of bounded size and depth.

    Args:
        error: builds the exception raised; ``what`` names the entry in its message.
        kind: the type the document must have (``dict`` by default; None: any).
    """
    if not isinstance(text, str):
        raise error(f"{what} must be text")
    if len(text) > max_bytes:
        raise error(f"{what} is {len(text)} characters, over the {max_bytes} limit")
    depth = _json_depth(text)
    if depth > max_depth:
        raise error(f"{what} is nested {depth} deep, over the {max_depth} limit")
    try:
        value = json.loads(text, parse_constant=_no_constant)
    except (ValueError, RecursionError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise error(f"{what} is not valid JSON ({msg})") from None
    if kind is not None and not isinstance(value, kind):
        raise error(f"{what} must be a JSON {'object' if kind is dict else kind.__name__}")
    return value


def _first_line(exc: BaseException) -> str:
    text = str(exc)
    return text.splitlines()[0] if text else type(exc).__name__


_NPY_MAGIC = b"\x93NUMPY"
_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")


def _npy_header(f, error: ErrorFactory, where: str, available: int, max_bytes: int):
    """Read and check an ``.npy`` header from ``f``; return (shape, fortran, dtype)."""
    fmt = np.lib.format
    try:
        version = fmt.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = fmt.read_array_header_1_0(f)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = fmt.read_array_header_2_0(f)
        else:
            raise ValueError(f"unsupported .npy version {version}")
    except Exception as exc:  # noqa: BLE001 - numpy's header parser raises many kinds on junk
        raise error(f"{where}: unreadable .npy header ({_first_line(exc)})") from None
    if dtype.hasobject:
        raise error(
            f"{where}: not a readable .npy array (an object array, which would need pickle; "
            "save plain numbers)"
        )
    if dtype.names is not None or dtype.subdtype is not None:
        raise error(
            f"{where}: not a readable .npy array (dtype {dtype} has named or nested fields; "
            "save a plain (N, 4) array of numbers)"
        )
    if dtype.itemsize == 0 and dtype.kind != "U":
        raise error(f"{where}: dtype {dtype} has no size")
    if any(not isinstance(n, int) or n < 0 for n in shape):
        raise error(f"{where}: invalid shape {shape}")
    nbytes = math.prod(shape) * dtype.itemsize
    if math.prod(max(n, 1) for n in shape) * max(dtype.itemsize, 1) > max_bytes:
        raise error(
            f"{where}: declares {shape} {dtype} ({nbytes} bytes), over the {max_bytes} limit"
        )
    if nbytes > available:
        raise error(
            f"{where}: declares {shape} {dtype} ({nbytes} bytes) but holds fewer (truncated?)"
        )
    return shape, fortran, dtype


def _read_body(f, shape, fortran, dtype, error: ErrorFactory, where: str) -> np.ndarray:
    n = math.prod(shape)
    data = f.read(n * dtype.itemsize)
    if len(data) != n * dtype.itemsize:
        raise error(f"{where}: data ends early (truncated?)")
    a = np.frombuffer(data, dtype=dtype, count=n).copy() if n else np.zeros(0, dtype=dtype)
    if fortran:
        return a.reshape(shape[::-1]).transpose()
    return a.reshape(shape)


def _magic(path: Path, error: ErrorFactory) -> bytes:
    try:
        with open(path, "rb") as f:
            return f.read(6)
    except OSError as exc:
        raise error(f"cannot read ({exc.strerror or exc})") from None


def read_npy(path, error: ErrorFactory, *, max_bytes: int = MAX_ARRAY_BYTES) -> np.ndarray:
    """The array in the ``.npy`` file ``path``; header checked before allocation."""
    path = Path(path)
    size = _regular_size(path, error)
    head = _magic(path, error)
    if head[:4] in _ZIP_MAGIC:
        raise error("an .npz archive, not a single .npy array")
    if head != _NPY_MAGIC:
        raise error("not a readable .npy array (no NUMPY header)")
    try:
        with open(path, "rb") as f:
            shape, fortran, dtype = _npy_header(f, error, "array", size, max_bytes)
            return _read_body(f, shape, fortran, dtype, error, "array")
    except OSError as exc:
        raise error(f"cannot read ({exc.strerror or exc})") from None


def read_npz(
    path,
    error: ErrorFactory,
    *,
    max_bytes: int = MAX_ARRAY_BYTES,
    max_members: int = MAX_MEMBERS,
    keys: Sequence[str] | None = None,
) -> dict[str, np.ndarray]:
    """Every array of the ``.npz`` archive ``path`` by name (without ``.npy``).

    Each member's header is checked before its data is read; the members together may
    not inflate to more than :data:`MAX_INFLATION` times the file's size (plus 1 MiB).

    Args:
        keys: the entries the caller needs. A problem in one of them raises; any other
            member that is not a readable array is left out of the result (so a format
            can grow optional entries). None: every member must be readable.
    """
    path = Path(path)
    size = _regular_size(path, error)
    head = _magic(path, error)
    if head == _NPY_MAGIC:
        raise error("a single .npy array, not an .npz archive")
    if head[:4] not in _ZIP_MAGIC:
        raise error("not a readable .npz archive (no zip header)")
    budget = MAX_INFLATION * size + (1 << 20)
    out: dict[str, np.ndarray] = {}
    try:
        with zipfile.ZipFile(path) as z:
            infos = z.infolist()
            if len(infos) > max_members:
                raise error(f"{len(infos)} members, over the {max_members} limit")
            total = sum(i.file_size for i in infos)
            if total > budget:
                raise error(
                    f"members inflate to {total} bytes from a {size}-byte file, over the "
                    f"{MAX_INFLATION}x limit"
                )
            seen: set[str] = set()
            for info in infos:
                name = info.filename
                key = name[:-4] if name.endswith(".npy") else name
                if key in seen:
                    raise error(f"entry {key!r} appears twice")
                seen.add(key)
                try:
                    out[key] = _npz_member(z, info, key, error, max_bytes)
                except Error:
                    if keys is None or key in keys:
                        raise
    except Error:
        raise
    except OSError as exc:
        raise error(f"cannot read ({exc.strerror or exc})") from None
    except Exception as exc:  # noqa: BLE001 - zipfile and zlib raise many kinds on junk
        raise error(f"corrupt .npz archive ({type(exc).__name__}: {_first_line(exc)})") from None
    return out


def _npz_member(z: zipfile.ZipFile, info, key: str, error: ErrorFactory, max_bytes: int):
    where = f"entry {key!r}"
    if not info.filename.endswith(".npy") or "/" in info.filename:
        raise error(f"member {info.filename!r} is not an .npy array")
    with z.open(info) as f:
        if f.read(6) != _NPY_MAGIC:
            raise error(f"{where}: not an .npy array")
    with z.open(info) as f:
        shape, fortran, dtype = _npy_header(f, error, where, info.file_size, max_bytes)
        return _read_body(f, shape, fortran, dtype, error, where)


def read_csv(
    path,
    error: ErrorFactory,
    *,
    required: Sequence[str] = (),
    max_bytes: int = MAX_TEXT_BYTES,
    max_field: int = MAX_CSV_FIELD,
) -> tuple[list[str], list[tuple[int, list[str]]]]:
    """The header and the non-blank rows (with their line numbers) of a CSV file.

    Raises the caller's error for a missing required column, a field over ``max_field``
    characters, or malformed quoting, naming the line.
    """
    text = read_text(path, error, max_bytes=max_bytes)
    reader = csv.reader(io.StringIO(text, newline=""))
    rows: list[tuple[int, list[str]]] = []
    header: list[str] | None = None
    try:
        for row in reader:
            line = reader.line_num
            long = [len(c) for c in row if len(c) > max_field]
            if long:
                raise error(
                    f"line {line}: a field of {long[0]} characters, over the {max_field} limit"
                )
            if header is None:
                header = [c.strip() for c in row]
                continue
            if not row or all(not c.strip() for c in row):
                continue
            rows.append((line, row))
    except csv.Error as exc:
        if "field larger than field limit" in str(exc):  # the csv module's own, above ours
            raise error(
                f"line {reader.line_num}: a field of more than {max_field} characters, over "
                f"the {max_field} limit"
            ) from None
        raise error(
            f"line {reader.line_num}: malformed CSV ({_first_line(exc)}); fields are "
            f"limited to {max_field} characters"
        ) from None
    if header is None:
        raise error("empty file")
    missing = [c for c in required if c not in header]
    if missing:
        raise error(f"line 1: missing columns {', '.join(missing)}")
    return header, rows
