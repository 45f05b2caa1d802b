"""The threshold correction of a map (jointlimit/som/correct.py), one source for both
engines.

The Python limiter and the numba kernels run the same plain-float functions, so maps
judged by their threshold (``boundary=False``) give the same corrections bit for bit;
the bisection matches a slow reference that scans every node at every halving with
NumPy's own distances, and its pruning radius keeps every node that can decide.
"""

from __future__ import annotations

import zlib

import mujoco
import numpy as np
import pytest

import jointlimit
from jointlimit import SOMLimiter, SwingCone
from jointlimit.geometry import quaternion as quat
from jointlimit.som import correct, maps
from jointlimit.som.output import OutputSpec, answer_one

ARM_PATH = maps.models_dir() / "arm.xml"
SPECS = {
    "discrete": OutputSpec("discrete", 2),
    "average": OutputSpec("average", 2),
    "weighted": OutputSpec("weighted", 2),
    "geometric-topological": OutputSpec("geometric", 2, geometric="topological"),
    "geometric-projection": OutputSpec("geometric", 3, geometric="projection"),
}
NAMES = [f"{s}/{m}/{t}" for s in SPECS for m in ("threshold", "bisect") for t in ("zero", "free")]


@pytest.fixture(scope="module")
def som():
    return jointlimit.load_map(jointlimit.default_map_path())


def _limiter(som, name):
    spec, mode, twist = name.split("/")
    return SOMLimiter(som, SPECS[spec], mode=mode, twist=twist, boundary=False)


def _rim_states(rng, n, axis, lo=30.0, hi=70.0):
    """Swings from ``lo`` to ``hi`` degrees off ``axis`` (around the 45 deg limit),
    random twist for half of them."""
    cone = SwingCone(45.0, axis=tuple(axis))
    swing = cone.from_polar(np.radians(rng.uniform(lo, hi, n)), rng.uniform(-np.pi, np.pi, n))
    tw = np.where(rng.random(n) < 0.5, 0.0, rng.uniform(-np.pi, np.pi, n))
    return quat.multiply(swing, quat.from_axis_angle(np.broadcast_to(axis, (n, 3)), tw))


def test_node_v_is_numpys_vectorised_scan_bit_for_bit(som):
    w = np.asarray(som.weights, dtype=np.float64)
    w2 = np.sum(w * w, axis=-1)
    wt = np.column_stack([w, w2])
    x = quat.canonical(quat.normalize(np.random.default_rng(0).normal(size=(50, 4))))
    for a in x:
        ref = w2 - 2.0 * (w @ a)
        got = np.array([correct.node_v(wt, i, *a) for i in range(len(w))])
        np.testing.assert_array_equal(got, ref)
        assert correct.node_d2(float(ref.min())) == np.maximum(ref + 1.0, 0.0).min()


def test_arc_point_takes_floats_and_arrays():
    rng = np.random.default_rng(1)
    x = quat.canonical(quat.normalize(rng.normal(size=(20, 4))))
    y = quat.same_hemisphere(quat.normalize(rng.normal(size=(20, 4))), x)
    t = rng.uniform(0, 1, 20)
    batch = np.stack(correct.arc_point(t, *x.T, *y.T), axis=-1)
    for i in range(20):
        one = correct.arc_point(float(t[i]), *x[i].tolist(), *y[i].tolist())
        np.testing.assert_array_equal(np.array(one, dtype=float), batch[i])
    # the normalised chord is slerp's point at the matching angle (same great circle)
    ref = quat.slerp(x, y, 0.0)
    np.testing.assert_allclose(np.stack(correct.arc_point(0.0, *x.T, *y.T), -1), ref, atol=1e-15)
    p = np.stack(correct.arc_point(t, *x.T, *y.T), axis=-1)
    ang_xp, ang_py = quat.geodesic_angle(x, p), quat.geodesic_angle(p, y)
    np.testing.assert_allclose(ang_xp + ang_py, quat.geodesic_angle(x, y), atol=1e-12)


def _reference_bisect(w, thr, x, y, steps):
    """Bisection on the arc with every node scanned by plain NumPy norms."""
    lo, hi = 0.0, 1.0
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        p = (1.0 - mid) * x + mid * y
        p /= np.linalg.norm(p)
        if np.min(np.linalg.norm(w - p, axis=1)) <= thr:
            hi = mid
        else:
            lo = mid
    p = (1.0 - hi) * x + hi * y
    return p / np.linalg.norm(p), hi


@pytest.mark.parametrize("spec", ["discrete", "geometric-topological"])
def test_single_correction_against_a_full_scan_reference(som, spec):
    lim = SOMLimiter(som, SPECS[spec], mode="bisect", boundary=False)
    w = np.asarray(som.weights, dtype=np.float64)
    steps = lim.engine_params().bisect_steps
    rng = np.random.default_rng(zlib.crc32(spec.encode()))
    q = _rim_states(rng, 200, lim.axis, 46.0, 120.0)
    checked = 0
    for qi in q:
        out = lim.correct(qi)
        x = quat.canonical(qi)
        if lim.is_valid(qi):
            assert np.array_equal(out, qi)
            continue
        t = answer_one(w, np.sum(w * w, -1), x, lim.spec, lim.engine_params().neighbours)
        y = quat.same_hemisphere(t, x)
        ref, hi = _reference_bisect(w, lim.threshold, x, y, steps)
        # within one halving of the reference (the scans round differently at the edge)
        tol = 2.0 * np.linalg.norm(x - y) * 2.0**-steps + 1e-12
        assert np.linalg.norm(quat.same_hemisphere(out, x) - ref) <= tol
        assert out @ qi >= 0.0
        assert np.min(np.linalg.norm(w - quat.canonical(out), axis=1)) <= lim.threshold + 1e-9
        checked += 1
    assert checked > 50


def test_pruning_keeps_every_deciding_node(som):
    """The bisection over the pruned nodes equals the one over every node, bit for bit."""
    w = np.asarray(som.weights, dtype=np.float64)
    w2 = np.sum(w * w, -1)
    wt = np.column_stack([w, w2])
    lim = SOMLimiter(som, SPECS["average"], mode="bisect", boundary=False)
    thr2 = lim.threshold**2
    rng = np.random.default_rng(3)
    every = np.arange(len(w))
    pruned_any = False
    for x in quat.canonical(_rim_states(rng, 150, lim.axis, 46.0, 150.0)):
        v = w2 - 2.0 * (w @ x)
        dmin = float(correct.node_d2(v.min()))
        if dmin <= thr2:
            continue
        t = answer_one(w, w2, x, lim.spec)
        y = t if x @ t >= 0 else -t
        reach = correct.bisect_reach(dmin, correct.chord(*x, *y), thr2)
        near = np.empty(len(w), dtype=np.int64)
        mn = correct.select_near(v, every, len(w), reach * reach, near)
        pruned_any |= mn < len(w)
        a = correct.bisect_arc(wt, near, mn, thr2, 16, *x, *y)
        b = correct.bisect_arc(wt, every, len(w), thr2, 16, *x, *y)
        assert a == b
    assert pruned_any


def test_rejoin_twist_keeps_the_hemisphere():
    rng = np.random.default_rng(4)
    for _ in range(50):
        s, t, q = (tuple(quat.normalize(rng.normal(size=4)).tolist()) for _ in range(3))
        r = np.array(correct.rejoin_twist(s, t, q))
        ref = quat.multiply(np.array(s), np.array(t))
        assert r @ np.array(q) >= 0.0
        np.testing.assert_allclose(np.abs(r @ ref), 1.0, atol=1e-12)


# ------------------------------------------------------ the two engines, bit for bit
@pytest.fixture(scope="module")
def arm():
    return mujoco.MjModel.from_xml_path(str(ARM_PATH))


@pytest.mark.parametrize("name", NAMES)
def test_python_and_numba_engines_agree_bit_for_bit(arm, som, name):
    pytest.importorskip("numba")
    from jointlimit.runtime.attach import JointLimits

    lim = _limiter(som, name)
    # both engines combine with output.combine_one, but the weighted answer (eq 6-7) uses
    # the distances' values, which answer_one takes from a BLAS dot and the kernels from
    # their own loop: the two differ in the last bit there
    exact = not name.startswith("weighted")
    py = JointLimits(arm, lim, joints="shoulder", engine="python")
    nb = JointLimits(arm, lim, joints="shoulder", engine="numba")
    assert py.engine == "python" and nb.engine == "numba"
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    jl = py.joints[0]
    # a wandering trajectory across the rim (the kernel's hints then matter), and jumps
    n = 240
    steps = quat.from_axis_angle(rng.normal(size=(n, 3)), np.radians(rng.uniform(0, 3, n)))
    walk = [_rim_states(rng, 1, lim.axis)[0]]
    for s in steps[: n // 2]:
        walk.append(quat.normalize(quat.multiply(walk[-1], s)))
    states = np.concatenate([np.array(walk), _rim_states(rng, n // 2, lim.axis, 0.0, 179.0)])
    states = jl.from_map(states) * rng.choice([-1.0, 1.0], size=(len(states), 1))
    qpos = rng.normal(size=(len(states), arm.nq))  # the other joints anywhere
    qpos[:, py._qadr[0] : py._qadr[0] + 4] = states
    qvel = rng.normal(size=(len(states), arm.nv)) * 3.0
    dp, dn = mujoco.MjData(arm), mujoco.MjData(arm)
    moved = 0
    for qp, qv in zip(qpos, qvel, strict=True):
        dp.qpos[:], dp.qvel[:], dn.qpos[:], dn.qvel[:] = qp, qv, qp, qv
        mp, mn = py.apply(dp), nb.apply(dn)
        assert mp == mn
        moved += mp
        if exact:
            np.testing.assert_array_equal(dn.qpos, dp.qpos)
            np.testing.assert_array_equal(dn.qvel, dp.qvel)
        else:
            np.testing.assert_allclose(dn.qpos, dp.qpos, rtol=0, atol=1e-15)
            np.testing.assert_allclose(dn.qvel, dp.qvel, rtol=0, atol=1e-14)
    assert 0 < moved < len(states)
