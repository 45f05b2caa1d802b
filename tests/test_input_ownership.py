"""The library never writes into, nor hands back, memory its caller owns.

A valid pose comes back equal to its input, but as a new array: writing into a limiter's
answer must not change the input. Tables and weights given to a map's constructors are
copied before they are sorted or made read-only, whatever kind of array they come in.
"""

from __future__ import annotations

import numpy as np
import pytest

import jointlimit as jl
from jointlimit.runtime.attach import JointLimit
from jointlimit.som import boundary as bnd


@pytest.fixture(scope="module")
def default_map():
    return jl.load_map(jl.default_map_path())


def _limiters(som):
    return {
        "cone": jl.SwingCone(45.0),
        "swingtwist": jl.SwingTwistLimit((30.0, 40.0), (-10.0, 10.0)),
        "map": jl.SOMLimiter(som),
        "map twist free": jl.SOMLimiter(som, twist="free"),
        "map threshold": jl.SOMLimiter(som, boundary=False, mode="threshold"),
        "map target": jl.SOMLimiter(som, mode="target"),
    }


_INSIDE = np.array([1.0, 0.0, 0.0, 0.0])
_OUTSIDE = jl.quaternion.from_axis_angle([1.0, 0.0, 0.0], np.deg2rad(80.0))


@pytest.mark.parametrize(
    "q",
    [_INSIDE, _OUTSIDE, np.stack([_INSIDE, _OUTSIDE]), np.stack([_INSIDE, _INSIDE])],
    ids=["one inside", "one outside", "two mixed", "two inside"],
)
def test_a_limiters_answer_is_never_the_callers_array(q, default_map):
    for label, lim in _limiters(default_map).items():
        given = q.copy()
        out = lim.correct(given)
        assert not np.shares_memory(out, given), label
        out[...] = -7.0  # the caller edits the answer
        np.testing.assert_array_equal(given, q, err_msg=label)


def test_a_joint_limits_answer_is_never_the_callers_array(default_map):
    for label, lim in _limiters(default_map).items():
        if label == "map target":  # (a joint's limit needs a judging limiter)
            continue
        jl_ = JointLimit("j", lim, np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0, 0.0]))
        for q in (_INSIDE, np.stack([_INSIDE, _INSIDE])):
            given = q.copy()
            out = jl_.correct(given)
            np.testing.assert_array_equal(out, q, err_msg=label)
            assert not np.shares_memory(out, given), label


def _reordered_table(som):
    """The default map's table with the first row's facets in reverse order: a valid
    table that its constructor sorts (nearest facets first)."""
    t = np.array(som.boundary.table)
    nf = int(t[0, bnd.T_NF])
    block = t[0, bnd.T_PLANES : bnd.T_PLANES + 4 * nf].reshape(nf, 4)[::-1].copy()
    t[0, bnd.T_PLANES : bnd.T_PLANES + 4 * nf] = block.ravel()
    return t


@pytest.mark.parametrize("kind", ["ndarray", "matrix", "memmap", "fortran", "view"])
def test_a_boundary_sorts_a_copy_of_the_table_it_is_given(kind, default_map, tmp_path):
    t = _reordered_table(default_map)
    if kind == "matrix":
        with pytest.warns(PendingDeprecationWarning):  # (NumPy's word on np.matrix)
            given = np.asmatrix(t.copy())
    elif kind == "memmap":
        given = np.memmap(tmp_path / "t.dat", dtype=np.float64, mode="w+", shape=t.shape)
        given[:] = t
    elif kind == "fortran":
        given = np.asfortranarray(t)
    elif kind == "view":
        given = np.vstack([t, t])[: len(t)]
    else:
        given = t.copy()
    b = bnd.Boundary(given, margin_deg=0.0, patch=480)
    np.testing.assert_array_equal(np.asarray(given), t)  # the caller's rows as they were
    assert not np.shares_memory(b.table, given)
    assert not b.table.flags.writeable
    assert not np.array_equal(b.table, t)  # (the facets were sorted: the copy differs)
    ref = bnd.Boundary(t.copy(), margin_deg=0.0, patch=480)
    np.testing.assert_array_equal(b.table, ref.table)


def test_a_map_keeps_its_own_copy_of_the_weights(default_map):
    w = np.array(default_map.weights)
    som = jl.SOM(w, default_map.config, threshold=default_map.threshold)
    assert w.flags.writeable  # the caller's array keeps its flags
    assert not som.weights.flags.writeable
    q = jl.quaternion.from_axis_angle([0.3, 1.0, 0.0], np.deg2rad(70.0))
    lim = jl.SOMLimiter(som, boundary=False)
    before = lim.correct(q)
    w[:] = np.nan  # the caller reuses its array
    assert np.all(np.isfinite(som.weights))
    np.testing.assert_array_equal(lim.correct(q), before)


@pytest.mark.parametrize("bad", ["0.1", b"0.1", True, 1j, [0.1], object()])
def test_a_maps_threshold_must_be_a_number(bad, default_map):
    with pytest.raises(jl.Error, match="threshold must be a finite number >= 0"):
        jl.SOM(default_map.weights, default_map.config, threshold=bad)


def test_a_maps_weights_must_be_real_numbers(default_map):
    with pytest.raises(jl.Error, match="weights must hold real numbers; got complex"):
        jl.SOM(default_map.weights + 0j, default_map.config)
    with pytest.raises(jl.Error, match="weights must be an array of numbers"):
        jl.SOM(np.full((default_map.config.n_nodes, 4), object()), default_map.config)
