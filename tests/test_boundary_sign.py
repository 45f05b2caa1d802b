"""The learned boundary treats ``q`` and ``-q`` as the one rotation they are, and its core.

Rotations near 180° have a canonical sign (``w >= 0``) that jumps between neighbours, so
a boundary that read quaternions with their canonical sign split its data there. The
check here is equivariance: turning the data by a rotation ``R`` (``x -> R x``, an
isometry of 4-space that moves which samples lie near ``w = 0``) must turn the fitted
boundary, its judgements and its corrections with it, whatever it does to the signs.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from jointlimit.experiments.ranges import shoulder_range
from jointlimit.geometry import quaternion as quat
from jointlimit.som import boundary as bnd
from jointlimit.som.limiter import LimiterError, SOMLimiter
from jointlimit.som.maps import MapFileError, load_map, save_map
from jointlimit.som.network import SOM, SOMConfig


def _som(weights, boundary):
    """A map of the given nodes (a k x 1 grid) carrying ``boundary``."""
    k = len(weights)
    return SOM(weights=np.asarray(weights), config=SOMConfig(rows=k, cols=1), boundary=boundary)


@pytest.fixture(scope="module")
def turned():
    """A shoulder range's samples and the same turned by ``R`` (170° about ``z``: the
    hanging arm's rotations, near the identity, go near 180°), each with its boundary
    fitted on 120 of the samples as nodes."""
    truth = shoulder_range("right")
    data = quat.canonical(truth.sample(3000, seed=5))
    rot = quat.from_axis_angle([0.0, 0.0, 1.0], math.radians(170.0))
    data_r = quat.canonical(quat.multiply(rot, data))
    nodes = data[np.random.default_rng(1).choice(len(data), 120, replace=False)]
    nodes_r = quat.canonical(quat.multiply(rot, nodes))
    b = bnd.fit_boundary(nodes, data, margin_deg=0.5)
    b_r = bnd.fit_boundary(nodes_r, data_r, margin_deg=0.5)
    return truth, rot, data, data_r, nodes, nodes_r, b, b_r


def test_the_turn_moves_samples_across_the_canonical_sign(turned):
    """The test means something: after the turn, most samples near 180° see some of
    their nearest nodes with the other canonical sign (before it, almost none do), so a
    boundary that read signs literally would split their patches."""
    _, _, data, data_r, nodes, nodes_r, *_ = turned
    for x, c, lo, hi in ((data, nodes, 0.0, 0.01), (data_r, nodes_r, 0.3, 1.0)):
        d = x @ c.T
        near = np.argsort(-np.abs(d), axis=1)[:, :8]
        mixed = (np.take_along_axis(d, near, axis=1) < 0).any(axis=1).mean()
        assert lo <= mixed <= hi


def test_fitted_pieces_turn_with_the_data(turned):
    """Each piece of the turned fit is the turned piece (left multiplication maps the
    tangent bases ``c i, c j, c k`` onto each other), its facets to rounding, in the
    sign of its canonical centre."""
    _, rot, _, _, nodes, nodes_r, b, b_r = turned
    t, t_r = b.table, b_r.table
    assert np.array_equal(t[:, bnd.T_NF], t_r[:, bnd.T_NF])
    sign = np.where(np.sum(quat.multiply(rot, nodes) * nodes_r, axis=1) < 0, -1.0, 1.0)
    for j in range(len(t)):
        nf = int(t[j, bnd.T_NF])
        if nf == 0:
            continue
        planes = t[j, bnd.T_PLANES : bnd.T_PLANES + 4 * nf].reshape(nf, 4)
        turned_planes = sign[j] * quat.multiply(rot, planes)
        got = t_r[j, bnd.T_PLANES : bnd.T_PLANES + 4 * nf].reshape(nf, 4)
        # the same facets (Qhull may list them in another order)
        gap = np.linalg.norm(got[:, None, :] - turned_planes[None, :, :], axis=2)
        assert np.all(gap.min(axis=1) < 1e-9) and np.all(gap.min(axis=0) < 1e-9)
    np.testing.assert_allclose(t_r[:, bnd.T_REACH], t[:, bnd.T_REACH], atol=1e-12)


def test_judgements_and_corrections_turn_with_the_data(turned):
    """Held-out valid poses and poses 1-30° outside: the turned boundary accepts the
    turned poses that the boundary accepts, and corrects them to the turned corrections
    (either sign of every input)."""
    truth, rot, _, _, nodes, nodes_r, b, b_r = turned
    held = truth.sample(1500, seed=6)
    out_q, _ = truth.outside(600, seed=7)
    probe = np.concatenate([held, out_q])
    probe_r = quat.multiply(rot, probe)
    agree = b.holds(probe) == b_r.holds(probe_r)
    assert agree.mean() > 0.998  # a few lie on a facet, within rounding
    assert np.array_equal(b_r.holds(probe_r), b_r.holds(-probe_r))
    lim = SOMLimiter(_som(nodes, b), mode="bisect")
    lim_r = SOMLimiter(_som(nodes_r, b_r), mode="bisect")
    fixed = lim.correct(out_q)
    fixed_r = lim_r.correct(quat.multiply(rot, out_q))
    fixed_neg = lim_r.correct(-quat.multiply(rot, out_q))
    assert np.all(b_r.holds(fixed_r))
    err = np.rad2deg(quat.geodesic_angle(quat.multiply(rot, fixed), fixed_r))
    # the maps' answers (the arc's far end) are sign-literal, so a few corrections that
    # ended on an arc may differ; the projections, most of them, agree to rounding
    assert np.mean(err < 1e-6) > 0.97
    assert np.max(quat.geodesic_angle(fixed_r, fixed_neg)) < 1e-9


def test_pieces_hold_either_sign_of_a_rotation():
    """piece_holds and holds_batch judge ``x`` and ``-x`` alike, and a brute-force test
    of each point in its centre's hemisphere agrees."""
    rng = np.random.default_rng(3)
    truth = shoulder_range("right")
    data = quat.canonical(truth.sample(2000, seed=8))
    nodes = data[rng.choice(len(data), 60, replace=False)]
    tab = bnd.fit_boundary(nodes, data, margin_deg=0.3).table
    x = quat.normalize(rng.normal(size=(3000, 4)))
    x = np.concatenate([x, truth.sample(1000, seed=9)])
    got = bnd.holds_batch(tab, x)
    assert np.array_equal(got, bnd.holds_batch(tab, -x))
    ref = np.zeros(len(x), dtype=bool)
    for row in tab:
        s = np.where(x @ row[:4] < 0.0, -1.0, 1.0)[:, None] * x
        nf = int(row[bnd.T_NF])
        ok = s @ row[:4] >= row[bnd.T_REACH]
        ok &= np.all(s @ row[bnd.T_PLANES : bnd.T_PLANES + 4 * nf].reshape(nf, 4).T <= 0, axis=1)
        ref |= ok
    assert np.array_equal(got, ref)
    assert got.mean() > 0.1
    one = [bnd.piece_holds(tab, j, *x[5]) for j in range(len(tab))]
    neg = [bnd.piece_holds(tab, j, *(-x[5])) for j in range(len(tab))]
    assert one == neg


# -------------------------------------------------------------------------- the core
@pytest.fixture(scope="module")
def cored():
    truth = shoulder_range("right")
    data = quat.canonical(truth.sample(3000, seed=11))
    nodes = data[np.random.default_rng(2).choice(len(data), 100, replace=False)]
    b = bnd.fit_boundary(nodes, data, margin_deg=None)
    return truth, nodes, b


def test_core_lies_inside_the_accepted_region(cored):
    """The core has the table's pieces with a share of the margin: what it holds the
    table holds, and it holds less."""
    truth, _, b = cored
    assert b.margin_deg > 0 and b.core is not None
    np.testing.assert_array_equal(b.core[:, :4], b.table[:, :4])
    probe = np.concatenate([truth.sample(2000, seed=12), truth.outside(2000, seed=13)[0]])
    core = bnd.holds_batch(b.core, probe)
    table = bnd.holds_batch(b.table, probe)
    assert not np.any(core & ~table)
    assert (table & ~core).sum() > 10


def test_core_corrections_land_in_the_core(cored):
    """onto='core' moves every rejected pose into the core (so also into the accepted
    region), never less far than the correction onto the accepted region, and leaves
    accepted poses as they are."""
    truth, nodes, b = cored
    som = _som(nodes, b)
    acc = SOMLimiter(som, mode="bisect")
    core = SOMLimiter(som, mode="bisect", onto="core")
    out_q, _ = truth.outside(300, seed=14)
    held = truth.sample(300, seed=15)
    fixed = core.correct(out_q)
    rejected = ~acc.is_valid(out_q)
    assert rejected.sum() > 200
    assert np.all(bnd.holds_batch(b.core, quat.canonical(fixed[rejected])))
    assert np.all(acc.is_valid(fixed))
    d_core = quat.geodesic_angle(out_q, fixed)[rejected]
    d_acc = quat.geodesic_angle(out_q, acc.correct(out_q))[rejected]
    assert np.all(d_core >= d_acc - 1e-9) and np.mean(d_core > d_acc + 1e-6) > 0.5
    kept = acc.is_valid(held)
    assert np.array_equal(core.correct(held)[kept], held[kept])


def test_core_limiter_stays_out_of_the_engines(cored):
    _, nodes, b = cored
    som = _som(nodes, b)
    with pytest.raises(LimiterError, match="onto='core'"):
        SOMLimiter(som, mode="bisect", onto="core").engine_params()
    SOMLimiter(som, mode="bisect").engine_params()
    with pytest.raises(LimiterError, match="onto must be one of"):
        SOMLimiter(som, mode="bisect", onto="inside")


def test_core_round_trips_and_bad_cores_are_refused(cored, tmp_path):
    _, nodes, b = cored
    som = _som(nodes, b)
    path = save_map(som, tmp_path / "m.npz")
    back = load_map(path).boundary
    np.testing.assert_array_equal(back.core, b.core)
    np.testing.assert_array_equal(back.table, b.table)
    z = dict(np.load(path))
    bad = z["boundary_core"].copy()
    bad[0, bnd.T_NF] -= 1
    for name, entries in {
        "counts": {**z, "boundary_core": bad},
        "orphan": {k: v for k, v in z.items() if k not in ("boundary", "boundary_params")},
    }.items():
        p = tmp_path / f"{name}.npz"
        np.savez(p, **entries)
        with pytest.raises(MapFileError) as err:
            load_map(p)
        assert "boundary_core" in str(err.value) and "\n" not in str(err.value)


def test_fit_refuses_a_bad_core_share(cored):
    truth, nodes, _ = cored
    data = truth.sample(500, seed=16)
    for share in (-0.1, 1.5, "half", True):
        with pytest.raises(ValueError, match="core_share"):
            bnd.fit_boundary(nodes, data, margin_deg=1.0, core_share=share)
    assert bnd.fit_boundary(nodes, data, margin_deg=0.0).core is None
    assert bnd.fit_boundary(nodes, data, margin_deg=1.0, core_share=1.0).core is None


def test_engines_agree_near_180_degrees(turned, x64):
    """The numba engine (kernel scans, piece lists, hints) and the JAX limiter (float64)
    against the Python path on the turned range, whose poses lie near 180°: held-out
    valid ones, ones outside, and both signs of each."""
    mujoco = pytest.importorskip("mujoco")
    pytest.importorskip("numba")
    jax = pytest.importorskip("jax")
    from mjx_for_tests import ball_chain_xml, numba_answers

    from jointlimit.mjx import limit, limit_params
    from jointlimit.runtime.attach import JointLimits

    truth, rot, _, _, _, nodes_r, _, b_r = turned
    lim = SOMLimiter(_som(nodes_r, b_r), mode="bisect")
    model = mujoco.MjModel.from_xml_string(ball_chain_xml(1))
    limits = JointLimits(model, lim, engine="numba")
    jl = limits.joints[0]
    probe = quat.multiply(
        rot, np.concatenate([truth.sample(200, seed=21), truth.outside(200, seed=22)[0]])
    )
    probe = probe * np.random.default_rng(4).choice([-1.0, 1.0], size=(len(probe), 1))
    qpos = np.zeros((len(probe), model.nq))
    qpos[:, 1:5] = jl.from_map(probe)
    qvel = np.zeros((len(probe), model.nv))
    qn, _, moved = numba_answers(limits, qpos, qvel)
    assert 100 < moved.sum() < 350
    py = jl.from_map(lim.correct(jl.to_map(qpos[:, 1:5])))
    np.testing.assert_allclose(np.abs(np.sum(qn[:, 1:5] * py, axis=1)), 1.0, atol=1e-12)
    qj, _, info = jax.jit(limit)(limit_params(limits), qpos, qvel)
    qj = np.asarray(qj)
    assert np.array_equal(np.asarray(info["moved"]).ravel(), moved.ravel())
    np.testing.assert_allclose(qj, qn, rtol=0, atol=1e-10)
