"""The learned boundary's per-query functions (jointlimit.som.boundary): the arc's exact
entry against a bisection and dense sampling, each piece's stretch of the chord against
brute force (balls wider than a hemisphere too), the correction against brute-force
nearest points, and the kernel's piece lists and scans against the Python path."""

from __future__ import annotations

import math

import numpy as np
import pytest

from jointlimit.geometry import quaternion as quat
from jointlimit.geometry.cone import SwingCone
from jointlimit.som import boundary as bnd
from jointlimit.som.datasets import uniform_cap_swings
from jointlimit.som.limiter import SOMLimiter
from jointlimit.som.maps import default_map_path, load_map


@pytest.fixture(scope="module")
def shipped():
    return load_map(default_map_path())


@pytest.fixture(scope="module")
def tab(shipped):
    return shipped.boundary.table


def _chord(x, y, t):
    """Normalised chord points ``(1 - t) x + t y`` for an array of ``t``."""
    p = (1.0 - t)[:, None] * x + t[:, None] * y
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def _piece_holds_many(row, p):
    """Brute force for one piece (matrix products): ball and every facet, each point
    taken in the hemisphere of the piece's centre (``p`` and ``-p`` are one rotation)."""
    nf = int(row[bnd.T_NF])
    p = p * np.where(p @ row[:4] < 0.0, -1.0, 1.0)[:, None]
    ok = p @ row[:4] >= row[bnd.T_REACH]
    if nf:
        planes = row[bnd.T_PLANES : bnd.T_PLANES + 4 * nf].reshape(nf, 4)
        ok &= np.all(p @ planes.T <= 0.0, axis=1)
    return ok


_STACKED = {}


def _stacked(table):
    """``(centres (K, 4), reaches (K,), planes (K FMAX, 4))`` of a table, unused facets
    zero (``0 <= 0`` holds): :func:`_piece_holds_many`'s tests for every piece at once."""
    key = id(table)
    if key not in _STACKED or _STACKED[key][0] is not table:
        planes = np.zeros((len(table), bnd.FMAX, 4))
        for k, row in enumerate(table):
            nf = int(row[bnd.T_NF])
            planes[k, :nf] = row[bnd.T_PLANES : bnd.T_PLANES + 4 * nf].reshape(nf, 4)
        planes = planes.reshape(-1, 4)  # (K FMAX, 4), one matrix product for all
        _STACKED[key] = (table, table[:, :4].copy(), table[:, bnd.T_REACH].copy(), planes)
    return _STACKED[key][1:]


def _held_many(table, p, chunk=256):
    """Some piece of ``table`` holds each of ``p (n, 4)``: :func:`_piece_holds_many` over
    every row, evaluated for all rows at once, ``chunk`` points at a time."""
    centres, reach, planes = _stacked(table)
    k = len(centres)
    ok = np.zeros(len(p), dtype=bool)
    for a in range(0, len(p), chunk):
        q = p[a : a + chunk]
        d = q @ centres.T  # (n, K)
        s = np.where(d < 0.0, -1.0, 1.0)
        inside = s * d >= reach
        v = (q @ planes.T).reshape(len(q), k, bnd.FMAX) * s[:, :, None]
        ok[a : a + chunk] = (inside & np.all(v <= 0.0, axis=2)).any(axis=1)
    return ok


def _bisected_entry(table, x, y, steps=2001, halvings=45):
    """Slow reference: the first held sample of a dense arc, then bisection between it
    and the sample before (None where no sample is held)."""
    t = np.linspace(0.0, 1.0, steps)
    held = _held_many(table, _chord(x, y, t))
    if not held.any():
        return None
    i = int(np.argmax(held))
    if i == 0:
        return 0.0
    lo, hi = t[i - 1], t[i]
    for _ in range(halvings):
        mid = 0.5 * (lo + hi)
        if _held_many(table, _chord(x, y, np.array([mid])))[0]:
            hi = mid
        else:
            lo = mid
    return hi


def _outside_pairs(shipped, n, seed, lo_deg=45.5, hi_deg=60.0):
    """Canonical swings outside the boundary and the map's answers for them."""
    rng = np.random.default_rng(seed)
    x = quat.canonical(
        uniform_cap_swings(SwingCone(), n, np.deg2rad(lo_deg), np.deg2rad(hi_deg), rng)
    )
    x = x[~shipped.boundary.holds(x)]
    lim = SOMLimiter(shipped, mode="bisect")
    y = np.array([quat.same_hemisphere(lim.target(xi), xi) for xi in x])
    return x, y


def test_arc_entry_equals_the_bisection(shipped, tab):
    """From outside toward points well inside: the exact entry is held, matches a
    45-halving bisection to 1e-9 of the arc, and no dense sample before it is held."""
    x, _ = _outside_pairs(shipped, 40, 1)
    rng = np.random.default_rng(2)
    inside = quat.canonical(uniform_cap_swings(SwingCone(), len(x), 0.0, np.deg2rad(30), rng))
    cand = np.arange(len(tab))
    checked = 0
    for xi, yi in zip(x, inside, strict=True):
        piece, *p = bnd.arc_entry(tab, cand, len(tab), *xi, *yi, -2.0)
        ref = _bisected_entry(tab, xi, yi)
        if ref is None:
            assert piece < 0
            continue
        assert piece >= 0 and bnd.piece_holds(tab, piece, *p)
        # the entry's chord parameter, from the returned point
        p = np.array(p)
        t_exact = _t_of(xi, yi, p)
        assert t_exact <= ref + 1e-9
        assert (
            t_exact >= ref - 1e-9
            or not _held_many(tab, _chord(xi, yi, np.linspace(0, ref, 4001)[:-1])).any()
        )
        before = np.linspace(0.0, t_exact, 1001)[:-1] * (1.0 - 1e-9)
        assert not _held_many(tab, _chord(xi, yi, before)).any()
        checked += 1
    assert checked > 20


def _t_of(x, y, p):
    """The chord parameter of a point ``p`` on the normalised chord ``x -> y``: solve
    ``p ~ (1 - t) x + t y`` in the plane of ``x`` and ``y`` (least squares)."""
    a = np.stack([x, y], axis=1)
    c, *_ = np.linalg.lstsq(a, p, rcond=None)
    return float(c[1] / (c[0] + c[1]))


def _random_table(rng, k, nf, reach_deg):
    """A table of ``k`` random pieces: centres near the identity, ``nf`` random facets
    through points near the centre, balls of ``reach_deg`` (quaternion degrees, below 90:
    a ball narrower than a hemisphere, as every fitted piece's)."""
    table = np.zeros((k, bnd.ROW))
    for j in range(k):
        c = quat.normalize(np.array([1.0, *rng.normal(scale=0.3, size=3)]))
        table[j, :4] = c
        angle = math.radians(reach_deg[j])
        table[j, bnd.T_REACH] = math.cos(angle)
        table[j, bnd.T_CHORD] = 2.0 * math.sin(0.5 * angle)
        a = rng.normal(size=(nf, 4))
        a -= (a @ c)[:, None] * c  # great spheres through the centre, then shifted
        a = a / np.linalg.norm(a, axis=1, keepdims=True) - rng.uniform(0.05, 0.4, (nf, 1)) * c
        a /= np.linalg.norm(a, axis=1, keepdims=True)
        table[j, bnd.T_NF] = nf
        table[j, bnd.T_PLANES : bnd.T_PLANES + 4 * nf] = a.reshape(-1)
    return table


@pytest.mark.parametrize("reach", [20.0, 60.0, 89.0])
def test_chord_span_is_the_first_held_stretch(reach):
    """Each piece's stretch against brute force on 4001 samples of the chord: held inside,
    not held before it, its ends where the samples change (a chord that crosses the
    centre's equator can be held on either side)."""
    rng = np.random.default_rng(int(reach))
    table = _random_table(rng, 30, 6, np.full(30, reach))
    t = np.linspace(0.0, 1.0, 4001)
    spans = 0
    for j in range(len(table)):
        for _ in range(6):
            x, y = quat.normalize(rng.normal(size=(2, 4)) * [3.0, 1.0, 1.0, 1.0])
            x, y = quat.canonical(x), quat.same_hemisphere(quat.canonical(y), x)
            held = _piece_holds_many(table[j], _chord(x, y, t))
            s, e = bnd.chord_span(table, j, *x, *(y - x), 0.0, 1.0)
            if s > e:
                assert not held[1:-1].any()
                continue
            spans += 1
            inside = (t > s + 1e-6) & (t < e - 1e-6)
            assert held[inside].all()
            assert not held[t < s - 1e-6].any()
            if e < 1.0 - 1e-6:  # the stretch ends where the samples stop being held
                after = (t > e + 1e-6) & (t < e + 2e-3)
                assert not held[after][:1].any()
    assert spans > 20


def test_correction_is_the_nearest_held_point(shipped, tab):
    """The correction against brute force: no held orientation among 8000 random ones
    around the input is nearer (beyond 1e-6 of the distance), and the result is held."""
    x, y = _outside_pairs(shipped, 60, 3)
    rng = np.random.default_rng(4)
    out = np.empty(len(tab), dtype=np.int64)
    for xi, yi in zip(x[:12], y[:12], strict=True):
        p0, p1, p2, p3, piece = bnd.correct_to_boundary(tab, out, *xi, *yi)
        p = np.array([p0, p1, p2, p3])
        assert piece >= 0 and bnd.piece_holds(tab, piece, *p)
        dist = math.acos(min(1.0, abs(float(p @ xi))))
        # random points within twice that angle of x (uniform directions and angles)
        axis = rng.normal(size=(8000, 4))
        axis -= (axis @ xi)[:, None] * xi
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        ang = rng.uniform(0.0, 2.0 * dist, 8000)
        pts = np.cos(ang)[:, None] * xi + np.sin(ang)[:, None] * axis
        # only pieces whose ball comes within that angle of x can hold such points
        near = np.arccos(np.clip(tab[:, :4] @ xi, -1, 1)) - np.arccos(tab[:, bnd.T_REACH])
        held = _held_many(tab[near <= 2.0 * dist + 1e-9], pts)
        if held.any():
            assert ang[held].min() >= dist * (1.0 - 1e-6) - 1e-12


def test_correction_no_farther_than_the_arc_entry(shipped, tab):
    """Whatever the projections find, the result is at least as near as the arc's exact
    entry toward the map's answer."""
    x, y = _outside_pairs(shipped, 60, 5, 45.2, 50.0)
    out = np.empty(len(tab), dtype=np.int64)
    cand = np.arange(len(tab))
    for xi, yi in zip(x, y, strict=True):
        p = np.array(bnd.correct_to_boundary(tab, out, *xi, *yi)[:4])
        piece, *a = bnd.arc_entry(tab, cand, len(tab), *xi, *yi, -2.0)
        if piece >= 0:
            assert float(p @ xi) >= float(np.array(a) @ xi) - 1e-15


def test_near_pieces_lists_every_piece_that_can_hold_a_near_point(tab):
    rng = np.random.default_rng(6)
    x = quat.canonical(uniform_cap_swings(SwingCone(), 50, 0.0, np.deg2rad(60), rng))
    out = np.empty(len(tab), dtype=np.int64)
    for xi in x:
        for radius in (0.0, bnd.NEAR_CHORD, 0.05):
            m = bnd.near_pieces(tab, *xi, radius, False, out)
            gap = np.linalg.norm(tab[:, :4] - xi, axis=1) - tab[:, bnd.T_CHORD]
            want = np.nonzero(gap <= radius)[0]
            assert set(want) <= set(out[:m])
            assert list(out[:m]) == sorted(out[:m])
            assert (gap[out[:m]] <= radius + 1e-8).all()


def test_piece_lists_hold_every_piece_within_their_radius(tab):
    kernels = pytest.importorskip("jointlimit.runtime.kernels")
    radius, lists = bnd.piece_lists(tab)
    c, chord = tab[:, :4], tab[:, bnd.T_CHORD]
    assert radius.min() > 0.02  # room for an orientation near its node
    for h in range(0, len(tab), 7):
        gap = np.linalg.norm(c - c[h], axis=1) - chord
        listed = lists[h][lists[h] >= 0].astype(int)
        assert list(listed) == list(np.nonzero(gap <= radius[h])[0])
        assert len(listed) <= bnd.PIECES == kernels.PIECES
    small = tab[:50]
    r, lst = bnd.piece_lists(small)
    assert np.all(r == 2.0) and np.array_equal(lst[:, :50], np.tile(np.arange(50.0), (50, 1)))


@pytest.mark.parametrize("method", ["geometric", "discrete", "weighted"])
def test_kernel_and_python_engines_agree_bit_for_bit(shipped, method):
    """Steps of a joint pushed across the rim and back, with the hints the kernel keeps
    (its piece lists, the winner's local search) against the Python path (full scans)."""
    mujoco = pytest.importorskip("mujoco")
    pytest.importorskip("numba")
    from jointlimit.runtime.attach import JointLimits
    from jointlimit.som.maps import models_dir
    from jointlimit.som.output import OutputSpec

    model = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
    lim = SOMLimiter(shipped, OutputSpec(method, 2), mode="bisect", twist="free")
    fast = JointLimits(model, lim, engine="numba")
    slow = JointLimits(model, lim, engine="python")
    rng = np.random.default_rng(7)
    # a wandering walk across the 45 deg rim: small steps, as in a simulation
    n = 300
    angle = np.deg2rad(40 + 8 * np.sin(np.linspace(0, 6, n)))
    heading = np.cumsum(rng.normal(scale=0.05, size=n))
    axis = np.stack([np.cos(heading), np.sin(heading), np.zeros(n)], axis=1)
    q = quat.from_axis_angle(axis, angle)
    q = quat.multiply(q, quat.from_axis_angle([0.0, 0.0, 1.0], rng.uniform(-0.5, 0.5, n)))
    jl = fast.joints[0]
    da, db = mujoco.MjData(model), mujoco.MjData(model)
    moved = 0
    for qi in q:
        da.qpos[:4] = db.qpos[:4] = jl.from_map(qi)
        moved += fast.apply(da)
        slow.apply(db)
        assert np.array_equal(da.qpos, db.qpos)
    assert 50 < moved < 250


def test_chord_floor_keeps_the_sine_where_the_dot_product_rounds_to_one():
    """The corrections bound the pieces left by the sine of the nearest point's angle:
    from the squared chord it stays precise down to 1e-12 rad, where 1 - (p . x)^2
    rounds to 0 (the bound would then prune every piece but those holding x)."""
    for theta in (1e-12, 1e-9, 1e-6, 1e-3, 0.3, 1.5, 3.0):
        p = np.array([np.cos(theta / 2), np.sin(theta / 2), 0.0, 0.0])  # quaternion arc
        x = np.array([1.0, 0.0, 0.0, 0.0])
        q = bnd._sq(*p, *x)
        c, s = bnd._chord_floor(q)
        assert c == pytest.approx(np.cos(theta / 2), rel=1e-15, abs=1e-15)
        assert s == pytest.approx(np.sin(theta / 2), rel=1e-9)
    assert bnd._sine(float(np.cos(1e-9))) == 0.0  # what the dot product alone gives


def test_project_among_settles_on_the_correction_for_any_answer(shipped, tab):
    """Where project_among settles (no answer needed), its point and piece are
    correct_to_boundary's, bit for bit, whatever the answer: the map's, a point well
    inside, or the input's antipode side; where it does not, the engine computes the
    answer and calls correct_among with the candidates project_among was given, which
    it leaves as they were. Small corrections mostly settle, and both kinds occur."""
    rng = np.random.default_rng(11)
    x, y = _outside_pairs(shipped, 120, 12, 45.05, 47.0)
    far, yf = _outside_pairs(shipped, 60, 13, 50.0, 120.0)
    twist = quat.from_axis_angle(
        np.broadcast_to(shipped.cone.axis, (40, 3)), rng.uniform(-0.01, 0.01, 40)
    )
    tw = quat.canonical(quat.multiply(x[:40], twist))  # off the sheet of pure swings
    inside = quat.canonical(uniform_cap_swings(SwingCone(), 8, 0.0, np.deg2rad(30), rng))
    out = np.empty(len(tab), dtype=np.int64)
    settled = {"near": 0, "far": 0, "twisted": 0}
    unsettled = 0
    for group, xs, ys in (("near", x, y), ("far", far, yf), ("twisted", tw, y[:40])):
        for xi, yi in zip(xs, ys, strict=True):
            m = bnd.near_pieces(tab, *xi, bnd.NEAR_CHORD, False, out)
            listed = out[:m].copy()
            *p, piece, done = bnd.project_among(tab, out, m, *xi)
            np.testing.assert_array_equal(out[:m], listed)
            if not done:
                unsettled += 1
                ref = bnd.correct_to_boundary(tab, np.empty_like(out), *xi, *yi)
                assert bnd.correct_among(tab, out, m, *xi, *yi) == ref
                continue
            settled[group] += 1
            assert piece >= 0 and bnd.piece_holds(tab, piece, *p)
            for other in (yi, inside[settled[group] % 8], quat.same_hemisphere(-yi, xi)):
                ref = bnd.correct_to_boundary(tab, out, *xi, *other)
                assert tuple(p) + (piece,) == ref
    assert settled["near"] >= 0.75 * len(x)  # within 2 degrees of the rim: 88% settle
    assert settled["twisted"] > 0 and unsettled > 0


ONE_BALL_XML = (
    '<mujoco><worldbody><body><joint name="b" type="ball"/><geom size="0.05"/></body>'
    "</worldbody></mujoco>"
)


def two_cluster_map():
    """A map learned (as ``train --from`` does, 20 epochs) from two tight clusters of
    orientations a half-turn apart: nodes left between them own pieces that do not hold
    their own centre, and so do all the nodes near some of them."""
    from jointlimit.poses import PoseSeries, fit_recorded_map
    from jointlimit.som.network import SOMConfig

    rng = np.random.default_rng(0)
    c = np.concatenate([np.tile([1.0, 0, 0, 0], (300, 1)), np.tile([0.0, 1, 0, 0], (300, 1))])
    c = quat.normalize(c + rng.normal(size=c.shape) * 0.01)
    config = SOMConfig(rows=8, cols=8, epochs=20, seed=0)
    som, _ = fit_recorded_map(PoseSeries(quats=c), config=config, holdout=0.0)
    assert som.boundary is not None
    return som


@pytest.mark.parametrize("method", ["discrete", "geometric"])
def test_a_correction_far_from_every_self_holding_node_still_lands_inside(method):
    """The last fallback heads for the nearest node whose piece holds its centre, but it
    looked only among the pieces near the nearest node: where none of those holds its
    own centre (a map with nodes left between its data), the correction gave back its
    invalid input, and JointLimits left poses up to 100 degrees outside in the state.
    Now it takes the nearest such node of every piece; the engines agree."""
    import mujoco

    from jointlimit.runtime.attach import JointLimits
    from jointlimit.som.output import OutputSpec

    som = two_cluster_map()
    tab = som.boundary.table
    own = np.array([bnd.piece_holds(tab, j, *tab[j, :4]) for j in range(len(tab))])
    assert 0 < (~own).sum() < len(tab)
    lim = SOMLimiter(som, OutputSpec(method, n_nodes=2), mode="bisect")
    rng = np.random.default_rng(1)
    q = np.concatenate([quat.normalize(rng.normal(size=(600, 4))), tab[~own, :4]])
    # some of these need the wider fallback: nothing near their nearest node holds its centre
    out = np.empty(len(tab), dtype=np.int64)
    wider = 0
    for x in quat.canonical(q):
        m = bnd.near_pieces(tab, *x, 0.0, True, out)
        wider += not any(own[out[:m]])
    assert wider > 0
    fixed = lim.correct(q)
    assert lim.is_valid(fixed).all()
    held = lim.is_valid(q)
    np.testing.assert_array_equal(fixed[held], q[held])
    model = mujoco.MjModel.from_xml_string(ONE_BALL_XML)
    got = {}
    for engine in ("numba", "python"):
        qpos, qvel = q.copy(), np.zeros((len(q), 3))
        JointLimits(model, lim, engine=engine).apply_batch(qpos, qvel)
        got[engine] = qpos
    np.testing.assert_array_equal(got["numba"], got["python"])
    assert lim.is_valid(got["numba"]).all()


def _converged_projections(tab, x, rounds=5000):
    """Slow reference for every piece at once: ``x`` (in each centre's hemisphere) moved
    onto the most violated facet's great sphere (a step ``1e-9`` past it) or onto the
    ball's rim, in turn, until no facet and no ball is violated, with no bound on the
    rounds but ``rounds``: ``(points (K, 4), held (K,))``."""
    c, reach, planes = _stacked(tab)
    k = len(tab)
    planes = planes.reshape(k, bnd.FMAX, 4)
    p = np.where((c @ x < 0.0)[:, None], -x, x)
    ca = reach + 1e-12 * (1.0 - reach)
    for _ in range(rounds):
        v = np.einsum("kfi,ki->kf", planes, p)
        f = np.argmax(v, axis=1)
        worst = v[np.arange(k), f]
        face = worst > 0.0
        step = worst * (1.0 + 1e-9) + 1e-15
        q = p - np.where(face, step, 0.0)[:, None] * planes[np.arange(k), f]
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        d = np.sum(c * q, axis=1)
        rim = d < reach
        u = q - d[:, None] * c
        u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-300)
        q = np.where(rim[:, None], ca[:, None] * c + np.sqrt(1.0 - ca * ca)[:, None] * u, q)
        if not (face | rim).any():
            break
        p = q
    held = np.array([_piece_holds_many(tab[j], p[j : j + 1])[0] for j in range(k)])
    return p, held


def test_far_corrections_reach_pieces_that_need_many_projection_rounds():
    """Far outside a solid piece the alternating moves of a projection can take many
    rounds (up to about 100 on ``shoulder_right.npz``); with 12 at most, such a piece
    was left unheld and the correction of orientations 35-60 degrees out landed up to
    3 degrees farther than that piece's point. Against the slow reference (the same
    moves, run until nothing is violated), no piece's point is nearer than the
    correction, for 150 random orientations outside the shoulder map's boundary."""
    from jointlimit.som.maps import models_dir

    som = load_map(models_dir() / "shoulder_right.npz")
    lim = SOMLimiter(som, mode="bisect")
    tab = som.boundary.table
    rng = np.random.default_rng(5)
    x = quat.normalize(rng.normal(size=(300, 4)))
    x = x[~lim.is_valid(x)][:150]
    worse = []
    for xi in x:
        c = lim.correct(xi)
        assert lim.is_valid(c)
        got = quat.geodesic_angle(xi, c)
        p, held = _converged_projections(tab, xi)
        best = quat.geodesic_angle(np.broadcast_to(xi, p[held].shape), p[held]).min()
        if got > best + 1e-9:
            worse.append((np.rad2deg(got), np.rad2deg(best)))
    assert not worse, worse
