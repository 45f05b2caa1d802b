"""The kernels' disk cache is keyed on every source they compile (runtime/jitcache.py).

Numba's own stamp covers only the file that defines a jitted function; these tests show
that the key changes with any module the kernels import (on copies, nothing in the
package is edited), that the cache folder follows the key, and, in a throw-away package
run in fresh processes, that numba alone keeps a stale kernel where the locator does
not.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

numba = pytest.importorskip("numba")

from jointlimit.runtime import jitcache  # noqa: E402

ROOT = jitcache.PACKAGE_ROOT
KERNELS = ROOT / "runtime" / "kernels.py"


def _rel(paths):
    return {p.relative_to(ROOT).as_posix() for p in paths}


def test_kernel_sources_cover_every_compiled_module():
    names = _rel(jitcache.module_sources(KERNELS))
    # the modules whose plain-float functions kernels.py compiles
    must = {
        "runtime/kernels.py",
        "geometry/quaternion.py",
        "geometry/frames.py",
        "geometry/cone.py",
        "geometry/swingtwist.py",
        "som/boundary.py",
        "som/correct.py",
        "som/limiter.py",
        "som/output.py",
        "runtime/status.py",
    }
    assert must <= names
    assert not any(n.startswith(("experiments/", "poses/", "mjx/")) for n in names)
    assert "__init__.py" not in names  # the package's init imports everything
    hinge = _rel(jitcache.module_sources(ROOT / "runtime" / "hinge_kernels.py"))
    assert {"geometry/hinges.py", "runtime/composite.py"} | names <= hinge


def test_closure_follows_imports_of_every_form(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    files = {
        "__init__.py": "from .a import f\n",
        "a.py": "def f():\n    from . import b\n    return b\n",  # inside a function
        "b.py": "import pkg.sub.c\n",
        "sub/__init__.py": "X = 1\n",
        "sub/c.py": "from ..d import g\nfrom . import X\n",  # a name from sub/__init__
        "d.py": "import os\nfrom math import pi\n",
        "e.py": "def h(): ...\n",  # imported by nobody
        "top.py": "from .a import (\n    f,\n)\n",
    }
    for name, text in files.items():
        (pkg / name).write_text(text)
    found = jitcache.module_sources(pkg / "top.py", pkg, "pkg")
    got = {p.relative_to(pkg).as_posix() for p in found}
    assert got == {"top.py", "a.py", "b.py", "sub/c.py", "sub/__init__.py", "d.py"}
    with pytest.raises(ValueError, match="not inside"):
        jitcache.module_sources(KERNELS, pkg, "pkg")
    with pytest.raises(FileNotFoundError):
        jitcache.module_sources(pkg / "missing.py", pkg, "pkg")


def test_key_changes_with_any_compiled_source(tmp_path):
    copy = tmp_path / "jointlimit"
    shutil.copytree(ROOT, copy, ignore=shutil.ignore_patterns("__pycache__"))
    start = copy / "runtime" / "kernels.py"
    sources = jitcache.module_sources(start, copy)
    key = jitcache.source_key(sources, copy)
    # the same sources at another place give the same key (and the installed one's)
    assert key == jitcache.source_key(jitcache.module_sources(KERNELS))
    keys = {key}
    for name in ("geometry/quaternion.py", "som/boundary.py", "geometry/cone.py"):
        path = copy / name
        text = path.read_text()
        path.write_text(text.replace("return", "return  ", 1))  # one changed byte run
        new = jitcache.source_key(jitcache.module_sources(start, copy), copy)
        assert new not in keys
        keys.add(new)
        path.write_text(text)
        assert jitcache.source_key(jitcache.module_sources(start, copy), copy) == key
    # a module the kernels do not import leaves the key alone
    (copy / "experiments" / "report.py").write_text("# changed\n")
    assert jitcache.source_key(jitcache.module_sources(start, copy), copy) == key


def test_cache_folder_and_stamp_follow_the_key(tmp_path):
    a = jitcache.cache_dir(tmp_path, "0123456789abcdef" * 4)
    b = jitcache.cache_dir(tmp_path, "fedcba9876543210" * 4)
    assert a != b and a.parent == b.parent == tmp_path
    with pytest.raises(ValueError, match="hex digest"):
        jitcache.cache_dir(tmp_path, "../../etc")
    # the kernels' own dispatchers use the locator, its folder and its stamp
    from jointlimit.runtime import kernels

    impl = kernels.apply_ptrs._cache._impl
    locator = impl.locator
    assert isinstance(locator, jitcache.SourceKeyedLocator)
    key = jitcache.source_key(jitcache.module_sources(KERNELS))
    assert locator.get_source_stamp() == key
    assert Path(locator.get_cache_path()).name == f"numba-{key[:16]}"
    assert kernels.apply_ptrs._cache._cache_file._source_stamp == key


def test_prune_keeps_the_most_recent_and_the_recently_used(tmp_path):
    now = 1e9
    folders = []
    for i in range(jitcache.KEEP + 4):
        f = jitcache.cache_dir(tmp_path, f"{i:016x}")
        f.mkdir()
        # the first two were used within the stale time; the others long ago
        age = jitcache.STALE_SECONDS * (0.5 if i < 2 else 3.0) + (10 - i)
        os.utime(f, (now - age, now - age))
        folders.append(f)
    other = tmp_path / "kept.nbi"
    other.write_text("")
    current = jitcache.cache_dir(tmp_path, "f" * 16)
    current.mkdir()
    os.utime(current, (0, 0))
    # by time of use: 1, 0 (recent), then the stale ones, 6 first: the KEEP most recent stay
    by_use = sorted(folders, key=lambda f: f.stat().st_mtime, reverse=True)
    kept = {f.name for f in by_use[: jitcache.KEEP]} | {folders[0].name, folders[1].name}
    jitcache._prune(current, now=now)
    left = {p.name for p in tmp_path.iterdir()}
    assert left == kept | {current.name, other.name}
    assert len(left) < len(folders) + 2
    assert current.stat().st_mtime > now - 1e6  # marked as used (now, not the fake clock)


def test_install_checks_its_argument():
    with pytest.raises(TypeError):
        jitcache.install(object)
    with pytest.raises(ValueError):
        jitcache.SourceKeyedLocator.for_package("not a name", ".")


_KERNEL = """\
import sys
import numba
from numba.extending import register_jitable
if sys.argv[1] == "keyed":
    from jointlimit.runtime import jitcache
    jitcache.install(jitcache.SourceKeyedLocator.for_package("jcpkg", sys.argv[2]))
from jcpkg import formula
register_jitable(formula.f)

@numba.njit(cache=True)
def g(x):
    return formula.f(x)

print(g(1.0), g.stats.cache_hits)
"""


#: What ``g.stats.cache_hits`` prints when nothing came from the cache.
NO_HITS = "Counter()"


def _run(tmp_path, mode):
    env = dict(os.environ, PYTHONPATH=str(tmp_path), NUMBA_CACHE_DIR="")
    env.pop("NUMBA_CACHE_DIR")
    out = subprocess.run(
        [sys.executable, str(tmp_path / "jcpkg" / "kern.py"), mode, str(tmp_path / "jcpkg")],
        env=env,
        capture_output=True,
        text=True,
        check=True,
        cwd=tmp_path,
    ).stdout.split()
    return float(out[0]), out[1]


@pytest.mark.parametrize("mode", ["plain", "keyed"])
def test_edit_to_a_compiled_formula_in_a_fresh_process(tmp_path, mode):
    pkg = tmp_path / "jcpkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "kern.py").write_text("from jcpkg import formula\n" + textwrap.dedent(_KERNEL))
    formula = pkg / "formula.py"
    formula.write_text("def f(x):\n    return x + 1.0\n")
    assert _run(tmp_path, mode)[0] == 2.0
    value, hits = _run(tmp_path, mode)
    assert value == 2.0 and hits != NO_HITS  # loaded from the cache (either way)
    formula.write_text("def f(x):\n    return x + 2.0\n")
    value, _ = _run(tmp_path, mode)
    # numba's own stamp misses the edit; the source key does not
    assert value == (2.0 if mode == "plain" else 3.0)


def _kernel_package(tmp_path):
    pkg = tmp_path / "jcpkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "kern.py").write_text("from jcpkg import formula\n" + textwrap.dedent(_KERNEL))
    (pkg / "formula.py").write_text("def f(x):\n    return x + 1.0\n")
    return pkg


@pytest.mark.parametrize("damage", ["empty", "garbage"])
@pytest.mark.parametrize("suffix", [".nbi", ".nbc"])
def test_a_damaged_cache_entry_is_a_miss_not_an_error(tmp_path, damage, suffix):
    """Truncated or garbled index and data files (numba unpickles them unguarded) stopped
    every command with EOFError or UnpicklingError; now the kernel is compiled again and
    its entry rewritten."""
    pkg = _kernel_package(tmp_path)
    assert _run(tmp_path, "keyed") == (2.0, NO_HITS)
    files = sorted((pkg / "__pycache__").glob(f"numba-*/*{suffix}"))
    assert files
    for f in files:
        f.write_bytes(b"" if damage == "empty" else bytes(range(256)) * 3)
    assert _run(tmp_path, "keyed") == (2.0, NO_HITS)  # compiled, no error
    value, hits = _run(tmp_path, "keyed")
    assert value == 2.0 and hits != NO_HITS  # and cached again


def test_garbled_machine_code_in_a_cache_entry_is_a_miss_not_an_abort(tmp_path):
    """The data file pickles the machine code as bytes: garbled bytes in its ELF header
    unpickled without complaint, and LLVM's loader then aborted the process (SIGABRT,
    'invalid e_shentsize in ELF header'). The digest beside each entry makes it a miss."""
    pkg = _kernel_package(tmp_path)
    assert _run(tmp_path, "keyed") == (2.0, NO_HITS)
    files = sorted((pkg / "__pycache__").glob("numba-*/*.nbc"))
    assert files and all(Path(str(f) + jitcache.DIGEST_SUFFIX).is_file() for f in files)
    damaged = 0
    for f in files:
        data = bytearray(f.read_bytes())
        at = data.find(b"\x7fELF")
        if at >= 0:
            data[at + 40 : at + 72] = bytes(range(32))  # inside the ELF header
            f.write_bytes(bytes(data))
            damaged += 1
    assert damaged
    assert _run(tmp_path, "keyed") == (2.0, NO_HITS)  # compiled again, no abort
    value, hits = _run(tmp_path, "keyed")
    assert value == 2.0 and hits != NO_HITS  # and cached again


def test_no_writable_cache_folder_compiles_in_the_process(tmp_path, monkeypatch):
    """Where no folder can be written (a read-only install, home and temp), the kernel
    is compiled and runs uncached, where numba raised 'cannot cache function'."""
    from numba.core import caching

    _kernel_package(tmp_path)
    monkeypatch.setattr(jitcache, "_writable", lambda path: False)
    locator = jitcache.SourceKeyedLocator.for_package("jcpkg", tmp_path / "jcpkg")
    code = (tmp_path / "jcpkg" / "formula.py").read_text()
    namespace = {}
    exec(compile(code, str(tmp_path / "jcpkg" / "formula.py"), "exec"), namespace)
    found = locator.from_function(namespace["f"], str(tmp_path / "jcpkg" / "formula.py"))
    assert isinstance(found, locator)  # a locator still, not None (numba's error)
    jitcache.install()
    assert getattr(caching.Cache, "_jointlimit_guarded", False)
