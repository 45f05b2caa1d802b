import os

# Headless plotting and rendering in every test process.
os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("MUJOCO_GL", "egl")
# Python subprocesses of the tests (`python -c`, `python -m jointlimit`) import the
# installed package, as this process does, not the checkout in their working folder: the
# two would keep two numba caches, and the first subprocess would compile every kernel
# again (about 40 s on 2 cores).
os.environ.setdefault("PYTHONSAFEPATH", "1")

import pytest  # noqa: E402


@pytest.fixture
def x64():
    """float64 JAX for one test, restored afterwards (JAX loads only where asked for)."""
    jax = pytest.importorskip("jax")
    before = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", before)
