"""Where numba keeps the compiled kernels on disk, keyed on every source they compile.

Numba's own cache (``cache=True``) stamps a compiled function with a hash of the one file
that defines it. The kernels of :mod:`jointlimit.runtime.kernels` compile plain-float
functions of other modules (:mod:`jointlimit.geometry.quaternion`, ``cone``,
``swingtwist``, :mod:`jointlimit.som.boundary`, ...) into their machine code, so an edit
there would leave numba loading a stale kernel with the old formula.

:class:`SourceKeyedLocator` replaces numba's stamp, for functions defined in this
package, by :func:`source_key`: a hash of the defining file and of every package module
it imports, directly or through others (:func:`module_sources`, read from the import
statements, so nothing the kernels can reach is left out). The key also names the cache
folder (:func:`cache_dir`: ``__pycache__/numba-<key>`` beside the module, or under
``NUMBA_CACHE_DIR`` / numba's user-wide folder where that is not writable), so sources
that differ (two checkouts, a branch switch) never load each other's kernels; the oldest
of the folders beyond the :data:`KEEP` most recent, unused for a day, are removed.

:func:`install` puts the locator first in numba's list; it must run before the first
``@numba.njit(cache=True)`` of the package is decorated (numba picks the locator and
reads the stamp then), which importing :mod:`jointlimit.runtime.kernels` does.
"""

from __future__ import annotations

import ast
import contextlib
import functools
import hashlib
import os
import re
import shutil
import tempfile
import time
from collections.abc import Iterable
from pathlib import Path

__all__ = [
    "DIGEST_SUFFIX",
    "KEEP",
    "STALE_SECONDS",
    "PACKAGE",
    "PACKAGE_ROOT",
    "SourceKeyedLocator",
    "cache_dir",
    "install",
    "module_sources",
    "source_key",
]

#: The package whose functions the locator serves, and its folder.
PACKAGE = "jointlimit"
PACKAGE_ROOT = Path(__file__).resolve().parents[1]
#: Cache folders of other keys kept beside the current one (the most recently used).
KEEP = 3
#: ... and those used within this many seconds (a day).
STALE_SECONDS = 86400.0
_PREFIX = "numba-"
_KEY_CHARS = 16  # of the hex digest in the folder name


def _module_file(root: Path, parts: list[str]) -> Path | None:
    """The file of module ``parts`` (below the package) inside ``root``, or None."""
    base = root.joinpath(*parts)
    for path in (base.with_suffix(".py"), base / "__init__.py"):
        if path.is_file():
            return path
    return None


# an import statement at the start of a line (indented too: imports inside functions)
_IMPORT = re.compile(
    r"^[ \t]*(from[ \t]+[.\w]+[ \t]+import[ \t]+(?:\([^)]*\)|[^\n]*)|import[ \t]+[^\n]*)",
    re.MULTILINE,
)


def _import_nodes(text: str) -> list[ast.stmt]:
    """The import statements of a module's text (parsing only those lines is ~20x
    faster than the whole module; a match inside a string only adds a dependency)."""
    nodes = []
    for match in _IMPORT.finditer(text):
        try:
            nodes += ast.parse(match.group(1)).body
        except SyntaxError:
            continue
    return [n for n in nodes if isinstance(n, (ast.Import, ast.ImportFrom))]


@functools.cache
def _imports_cached(path: Path, root: Path, package: str) -> frozenset[Path]:
    return frozenset(_imports(path, root, package))


def _imports(path: Path, root: Path, package: str) -> set[Path]:
    """The package modules that ``path`` imports anywhere in its body (inside functions
    too), as files under ``root`` (the folder of ``package``)."""
    rel = path.relative_to(root).with_suffix("")
    own = list(rel.parts)
    if own[-1] == "__init__":
        own = own[:-1]
        here = own
    else:
        here = own[:-1]  # the package the module sits in
    found: set[Path] = set()

    def add(parts: list[str]) -> bool:
        file = _module_file(root, parts)
        if file is not None:
            found.add(file)
        return file is not None

    for node in _import_nodes(path.read_text(encoding="utf-8")):
        if isinstance(node, ast.Import):
            for alias in node.names:
                names = alias.name.split(".")
                if names[0] == package:
                    for i in range(2, len(names) + 1):
                        add(names[1:i])
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                if node.level - 1 > len(here):
                    continue  # above the package: not ours
                base = here[: len(here) - (node.level - 1)]
                mod = base + (node.module.split(".") if node.module else [])
            elif node.module and node.module.split(".")[0] == package:
                mod = node.module.split(".")[1:]
            else:
                continue
            from_init = False
            for alias in node.names:  # a submodule, or a name the module defines
                if alias.name == "*" or not add([*mod, alias.name]):
                    from_init = True
            if from_init:
                add(mod)
    found.discard(path)
    return found


def module_sources(
    path: str | os.PathLike, root: str | os.PathLike | None = None, package: str = PACKAGE
) -> tuple[Path, ...]:
    """The files of module ``path`` and of every module of ``package`` (whose folder is
    ``root``, this package's by default) it imports, directly or through the others,
    sorted. A package's ``__init__`` counts only where a name is imported from it."""
    root = Path(PACKAGE_ROOT if root is None else root).resolve()
    start = Path(path).resolve()
    if not start.is_file():
        raise FileNotFoundError(f"no such module file: {start}")
    if root not in start.parents:
        raise ValueError(f"{start} is not inside the package folder {root}")
    seen = {start}
    todo = [start]
    while todo:
        for dep in _imports_cached(todo.pop(), root, package):
            if dep not in seen:
                seen.add(dep)
                todo.append(dep)
    return tuple(sorted(seen))


def source_key(paths: Iterable[str | os.PathLike], root: str | os.PathLike | None = None) -> str:
    """A hex SHA-256 of the files' contents, each with its path relative to ``root``
    (this package's folder by default): equal sources give equal keys wherever the
    package is installed; any changed byte, or a file added or removed, changes it."""
    root = Path(PACKAGE_ROOT if root is None else root).resolve()
    digest = hashlib.sha256()
    for path in sorted(Path(p).resolve() for p in paths):
        name = path.relative_to(root).as_posix().encode()
        data = path.read_bytes()
        digest.update(len(name).to_bytes(8, "little") + name)
        digest.update(len(data).to_bytes(8, "little") + data)
    return digest.hexdigest()


def cache_dir(base: str | os.PathLike, key: str) -> Path:
    """The cache folder for sources of ``key`` under ``base``."""
    if len(key) < _KEY_CHARS or any(c not in "0123456789abcdef" for c in key):
        raise ValueError(f"a source key is a hex digest of at least {_KEY_CHARS} digits: {key!r}")
    return Path(base) / f"{_PREFIX}{key[:_KEY_CHARS]}"


@functools.cache
def _key_of(py_file: str, root: Path, package: str) -> str:
    """:func:`source_key` of the module file's sources (once per file and process)."""
    return source_key(module_sources(py_file, root, package), root)


def _writable(path: Path) -> bool:
    try:
        path.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=path).close()
    except OSError:
        return False
    return True


_pruned: set[Path] = set()


def _prune(current: Path, now: float | None = None) -> None:
    """Mark ``current`` as in use (its modification time), then, once per folder and
    process, remove the folders of other keys beside it that are beyond the :data:`KEEP`
    most recently used and unused for :data:`STALE_SECONDS` (a folder another process
    or checkout still uses is kept). Errors are ignored: another process may be pruning
    too."""
    try:
        os.utime(current)
    except OSError:
        return
    parent = current.parent
    if parent in _pruned:
        return
    _pruned.add(parent)
    now = time.time() if now is None else now
    try:
        others = [p for p in parent.iterdir() if p.name.startswith(_PREFIX) and p != current]
        others.sort(key=lambda p: p.stat().st_mtime, reverse=True)
        old = [p for p in others[KEEP:] if now - p.stat().st_mtime > STALE_SECONDS]
    except OSError:
        return
    for p in old:
        shutil.rmtree(p, ignore_errors=True)


def _locator_base():
    from numba.core.caching import _CacheLocator

    return _CacheLocator


class SourceKeyedLocator(_locator_base()):
    """Numba cache locator for functions defined in this package: the stamp is
    :func:`source_key` of the defining module's sources, and the folder is named by
    it. Functions of other packages are left to numba's own locators.

    ``root`` and ``package`` say which package it serves (this one):
    :meth:`for_package` makes a locator for another one."""

    root: Path = PACKAGE_ROOT
    package: str = PACKAGE

    def __init__(self, py_func, py_file: str, path: Path, key: str):
        self._py_file = py_file
        self._lineno = py_func.__code__.co_firstlineno
        self._path = path
        self.key = key

    def get_cache_path(self) -> str:
        return str(self._path)

    def get_source_stamp(self) -> str:
        return self.key

    def get_disambiguator(self) -> str:
        return str(self._lineno)

    @classmethod
    def for_package(cls, package: str, root: str | os.PathLike) -> type[SourceKeyedLocator]:
        """A locator class serving ``package``, whose folder is ``root``."""
        if not package.isidentifier():
            raise ValueError(f"not a package name: {package!r}")
        folder = Path(root).resolve()
        if not folder.is_dir():
            raise FileNotFoundError(f"no such package folder: {folder}")
        return type(f"{cls.__name__}_{package}", (cls,), {"root": folder, "package": package})

    @classmethod
    def from_function(cls, py_func, py_file):
        try:
            path = Path(py_file).resolve()
        except (OSError, TypeError):
            return None
        if cls.root not in path.parents or not path.is_file():
            return None
        from numba.core import config
        from numba.misc.appdirs import AppDirs

        key = _key_of(str(path), cls.root, cls.package)
        sub = f"{path.parent.name}_{hashlib.sha1(str(path.parent).encode()).hexdigest()}"
        bases = [path.parent / "__pycache__"]
        if config.CACHE_DIR:
            bases.insert(0, Path(config.CACHE_DIR) / sub)
        bases.append(Path(AppDirs(appname="numba", appauthor=False).user_cache_dir) / sub)
        with contextlib.suppress(OSError):  # (no usable temporary folder at all)
            bases.append(Path(tempfile.gettempdir()) / f"jointlimit-numba-{_user()}" / sub)
        for base in bases:
            folder = cache_dir(base, key)
            if _writable(folder):
                _prune(folder)
                return cls(py_func, py_file, folder, key)
        # nowhere to write (a read-only install, home and temp): read what a folder
        # holds, and compile what it lacks in each process (the save fails, and
        # install's guard takes that as "not cached"), rather than numba's "cannot
        # cache" error at the first call
        folders = [cache_dir(base, key) for base in bases]
        return cls(py_func, py_file, next((f for f in folders if f.is_dir()), folders[0]), key)


def _user() -> str:
    """A name for this user's temporary cache folder (its uid where there is one)."""
    getuid = getattr(os, "getuid", None)
    return str(getuid()) if getuid is not None else "user"


def _ours(cache) -> bool:
    """Whether numba's ``cache`` (a function's) is served by a :class:`SourceKeyedLocator`."""
    impl = getattr(cache, "_impl", None)
    return isinstance(getattr(impl, "locator", None), SourceKeyedLocator)


def _drop_index(cache) -> None:
    """Remove the index file of numba's ``cache`` (a function's): the next save starts
    it anew, and the data files it listed are overwritten in turn."""
    path = getattr(getattr(cache, "_cache_file", None), "_index_path", None)
    if path is not None:
        with contextlib.suppress(OSError):
            os.unlink(path)


#: Suffix of the SHA-256 beside each data file the package's kernels are cached in.
DIGEST_SUFFIX = ".sha256"


def _data_file(cache, sig, codegen) -> Path | None:
    """The data file numba's index lists for ``sig`` (None where none is listed)."""
    files = cache._cache_file
    name = files._load_index().get(cache._index_key(sig, codegen))
    return None if name is None else Path(files._data_path(name))


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _intact(cache, sig, codegen) -> bool:
    """Whether the entry for ``sig`` is absent (a miss anyway) or its data file has the
    digest written beside it when it was saved. The data pickles the machine code as
    bytes, so a garbled code section unpickles without complaint and LLVM's loader then
    aborts the process (``LLVM ERROR: invalid e_shentsize``), where no Python handler
    runs: such an entry must never reach it."""
    path = _data_file(cache, sig, codegen)
    if path is None:
        return True
    try:
        return (path.parent / (path.name + DIGEST_SUFFIX)).read_text() == _digest(path)
    except (OSError, UnicodeDecodeError):
        return False


def _write_digest(cache, sig, codegen) -> None:
    """Write the digest of the data file just saved for ``sig`` (atomically)."""
    path = _data_file(cache, sig, codegen)
    if path is None:
        return
    target = path.parent / (path.name + DIGEST_SUFFIX)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=target.name + ".")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(_digest(path))
        os.replace(tmp, target)
    except OSError:
        with contextlib.suppress(OSError):
            os.unlink(tmp)


def _guard(cache_class) -> None:
    """Make the loads and saves of the package's cached kernels safe (once): numba
    unpickles its index and data files without a guard, so a truncated or garbled file
    (a full disk, an interrupted write, a copy gone wrong) stopped every command with
    ``EOFError`` or ``UnpicklingError``, and garbled machine code aborted the process in
    LLVM's loader; a folder that cannot be written failed the save. Each data file gets
    a SHA-256 beside it (:data:`DIGEST_SUFFIX`), checked before a load. For functions
    this package's locator serves, a load that fails is a miss (the kernel is compiled,
    and its entry rewritten), and a save that fails leaves it uncached; other packages'
    functions keep numba's behaviour."""
    if getattr(cache_class, "_jointlimit_guarded", False):
        return
    load, save = cache_class.load_overload, cache_class.save_overload

    def load_overload(self, sig, target_context):
        if not _ours(self):
            return load(self, sig, target_context)
        try:
            if not _intact(self, sig, target_context.codegen()):
                return None  # a miss: compiled again, and the entry with its digest rewritten
            return load(self, sig, target_context)
        except Exception:  # any unreadable entry: a miss
            _drop_index(self)
            return None

    def save_overload(self, sig, data):
        if not _ours(self):
            return save(self, sig, data)
        for _ in range(2):
            try:
                saved = save(self, sig, data)
                _write_digest(self, sig, data.codegen)
                return saved
            except OSError:  # a folder that cannot be written: not cached
                return None
            except Exception:  # the index it extends is unreadable: start it anew
                _drop_index(self)
        return None

    cache_class.load_overload = load_overload
    cache_class.save_overload = save_overload
    cache_class._jointlimit_guarded = True


def install(locator: type[SourceKeyedLocator] = SourceKeyedLocator) -> None:
    """Put ``locator`` (:class:`SourceKeyedLocator` by default) first in numba's cache
    locators (once), and guard the loads and saves of the functions it serves
    (:func:`_guard`)."""
    from numba.core import caching

    if not (isinstance(locator, type) and issubclass(locator, SourceKeyedLocator)):
        raise TypeError(f"not a SourceKeyedLocator class: {locator!r}")
    impl = getattr(caching, "CacheImpl", None) or caching._CacheImpl  # (older numba)
    if locator not in impl._locator_classes:
        impl._locator_classes.insert(0, locator)
    _guard(caching.Cache)
