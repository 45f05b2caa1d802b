"""The learned boundary (jointlimit.som.boundary) against the global threshold, brute
force, and the shipped map's own data."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from jointlimit.geometry import quaternion as quat
from jointlimit.geometry.cone import SwingCone
from jointlimit.som import boundary as bnd
from jointlimit.som.datasets import training_swings, uniform_cap_swings
from jointlimit.som.limiter import SOMLimiter
from jointlimit.som.maps import MapFileError, default_map_path, load_map, save_map


@pytest.fixture(scope="module")
def shipped():
    return load_map(default_map_path())


@pytest.fixture(scope="module")
def data(shipped):
    """The swings the shipped map's boundary was fitted to (``--boundary-samples``)."""
    n = shipped.source.get("boundary_samples", shipped.source["patterns"])
    return training_swings(SwingCone(), n, seed=shipped.source["data_seed"])


def _holds_reference(table, x):
    """Brute force: some piece's ball and every facet hold x (matrix products)."""
    x = quat.canonical(x)
    ok = np.zeros(len(x), dtype=bool)
    for row in table:
        nf = int(row[bnd.T_NF])
        planes = row[bnd.T_PLANES : bnd.T_PLANES + 4 * nf].reshape(nf, 4)
        inside = x @ row[:4] >= row[bnd.T_REACH]
        if nf:
            inside &= np.all(x @ planes.T <= 1e-12, axis=1)
        ok |= inside
    return ok


def test_shipped_map_carries_its_boundary(shipped, data):
    assert shipped.boundary is not None
    b = shipped.boundary
    fresh = bnd.fit_boundary(shipped.weights, data, margin_deg=b.margin_deg, patch=b.patch)
    np.testing.assert_allclose(fresh.table, shipped.boundary.table, atol=1e-12)
    # dense samples and no margin: every facet is a chord inside the 45 deg rim
    assert b.margin_deg == 0.0 and len(data) == 20000
    rim = uniform_cap_swings(
        SwingCone(), 4000, np.deg2rad(45.0), np.deg2rad(45.0), np.random.default_rng(1)
    )
    beyond = quat.normalize(rim * [1.0, 1.0002, 1.0002, 1.0])  # about 0.01 deg past it
    assert not b.holds(beyond).any()


def test_every_training_sample_is_held(shipped, data):
    """All but a few at the rim, where a piece's polygon of more than FLAT_EDGES vertices
    is reduced to chords between them (inside the hull)."""
    held = shipped.boundary.holds(data)
    assert held.mean() > 0.999
    swing = np.rad2deg(quat.geodesic_angle(data[~held], quat.identity()))
    assert np.all(swing > 44.5)
    b = bnd.fit_boundary(shipped.weights, data[:1000], margin_deg=0.0)
    assert b.holds(data[:1000]).all()


def test_holds_matches_brute_force(shipped):
    rng = np.random.default_rng(3)
    cone = SwingCone()
    x = np.concatenate(
        [
            uniform_cap_swings(cone, 800, 0.0, np.deg2rad(50), rng),
            quat.normalize(rng.normal(size=(400, 4))),
        ]
    )
    got = shipped.boundary.holds(x)
    ref = _holds_reference(shipped.boundary.table, x)
    # the reference allows 1e-12 of rounding on each facet: disagreements only there
    assert np.mean(got != ref) < 0.002


def test_boundary_beats_threshold_on_held_out(shipped):
    """Held-out valid swings mostly accepted; corrections end within a margin of the
    true 45 deg rim, where the threshold's stop 2-3 deg outside."""
    rng = np.random.default_rng(11)
    cone = SwingCone()
    valid = uniform_cap_swings(cone, 2000, 0.0, cone.half_angle, rng)
    outside = uniform_cap_swings(cone, 400, cone.half_angle, np.deg2rad(70), rng)
    new = SOMLimiter(shipped, mode="bisect")
    old = SOMLimiter(shipped, mode="bisect", boundary=False)
    assert np.mean(~new.is_valid(valid)) < 0.04
    far = uniform_cap_swings(cone, 400, np.deg2rad(50), np.pi, rng)
    assert not new.is_valid(far).any()
    res_new = cone.swing_excess_deg(new.correct(outside))
    res_old = cone.swing_excess_deg(old.correct(outside))
    assert res_new.max() < 0.6 < 2.0 < res_old.max()
    exact = np.rad2deg(quat.geodesic_angle(outside, quat.identity())) - 45.0
    moved = np.rad2deg(quat.geodesic_angle(outside, new.correct(outside)))
    assert np.mean(moved[exact > 0.5] / exact[exact > 0.5]) < 1.2


def test_correction_is_held_and_no_farther_than_the_bisection(shipped):
    rng = np.random.default_rng(5)
    lim = SOMLimiter(shipped, mode="bisect")
    tab = shipped.boundary.table
    x = quat.canonical(uniform_cap_swings(SwingCone(), 60, np.deg2rad(46), np.pi / 2, rng))
    for xi in x:
        out = lim.correct(xi)
        assert shipped.boundary.holds(out)
        y = quat.same_hemisphere(lim.target(xi), xi)
        # the plain bisection toward the answer, by brute force on a fine arc
        t = np.linspace(0.0, 1.0, 4001)[:, None]
        arc = quat.normalize((1 - t) * xi + t * y)
        held = _holds_reference(tab, arc)
        if not held.any():  # the answer itself outside: the bisection heads for a node
            continue
        first = arc[np.argmax(held)]
        assert abs(xi @ out) >= abs(xi @ first) - 1e-6


def test_valid_inputs_come_back_bit_for_bit(shipped):
    rng = np.random.default_rng(8)
    lim = SOMLimiter(shipped, mode="bisect", twist="free")
    q = uniform_cap_swings(SwingCone(), 300, 0.0, np.deg2rad(40), rng)
    twist = quat.from_axis_angle([0.0, 0.0, 1.0], rng.uniform(-1, 1, 300))
    q = quat.multiply(q, twist) * rng.choice([-1.0, 1.0], (300, 1))
    held = lim.is_valid(q)
    assert held.mean() > 0.95
    out = lim.correct(q)
    assert np.array_equal(out[held], q[held])
    for qi, ok in zip(q[:40], held[:40], strict=True):
        one = lim.correct(qi)
        assert np.array_equal(one, qi) == bool(ok)


def test_single_and_batch_paths_agree(shipped):
    rng = np.random.default_rng(9)
    for twist in ("zero", "free"):
        lim = SOMLimiter(shipped, mode="bisect", twist=twist)
        q = quat.normalize(rng.normal(size=(40, 4)) * [1.0, 0.5, 0.5, 0.2])
        batch = lim.correct(q)
        one = np.array([lim.correct(qi) for qi in q])
        np.testing.assert_allclose(one, batch, atol=1e-12)


def test_threshold_mode_sends_the_invalid_to_the_answer(shipped):
    rng = np.random.default_rng(4)
    lim = SOMLimiter(shipped, mode="threshold")
    x = uniform_cap_swings(SwingCone(), 50, np.deg2rad(55), np.pi / 2, rng)
    np.testing.assert_allclose(lim.correct(x), lim.target(x), atol=1e-12)


def test_fit_checks_its_inputs(shipped, data):
    with pytest.raises(ValueError, match="patch"):
        bnd.fit_boundary(shipped.weights, data, patch=2)
    with pytest.raises(ValueError, match="fewer"):
        bnd.fit_boundary(shipped.weights, data[:10])
    with pytest.raises(ValueError, match="margin_deg"):
        bnd.fit_boundary(shipped.weights, data, margin_deg=-1.0)
    with pytest.raises(ValueError, match="weights"):
        bnd.fit_boundary(np.zeros((3, 3)), data)
    with pytest.raises(ValueError, match="boundary"):
        SOMLimiter(shipped, boundary="yes")
    with pytest.raises(ValueError, match="shape"):
        bnd.Boundary(np.zeros((4, 5)))


def test_solid_data_keeps_the_edge_facets():
    """Swing and twist (a 3-D patch): the fit holds its samples and rejects far poses."""
    rng = np.random.default_rng(2)
    cone = SwingCone(40.0)
    swing = uniform_cap_swings(cone, 1500, 0.0, cone.half_angle, rng)
    twist = quat.from_axis_angle([0.0, 0.0, 1.0], rng.uniform(-0.4, 0.4, 1500))
    data = quat.multiply(swing, twist)
    w = data[rng.choice(len(data), 64, replace=False)]
    b = bnd.fit_boundary(w, data, patch=24)
    assert b.holds(data).all()
    far_twist = quat.multiply(swing[:200], quat.from_axis_angle([0, 0, 1.0], np.full(200, 0.8)))
    assert np.mean(b.holds(far_twist)) < 0.05


def test_saved_boundary_round_trips_and_old_maps_load(shipped, tmp_path):
    path = save_map(shipped, tmp_path / "m.npz")
    again = load_map(path)
    np.testing.assert_array_equal(again.boundary.table, shipped.boundary.table)
    assert again.boundary.margin_deg == shipped.boundary.margin_deg
    old = save_map(shipped.replace(boundary=None), tmp_path / "old.npz")
    som = load_map(old)
    assert som.boundary is None
    lim = SOMLimiter(som, mode="bisect")
    assert lim.boundary is None and lim.threshold == shipped.threshold


def test_malformed_boundary_entry_is_refused(shipped, tmp_path):
    path = save_map(shipped, tmp_path / "m.npz")
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["boundary"] = arrays["boundary"][:, :5]
    bad = tmp_path / "bad.npz"
    np.savez(bad, **arrays)
    with pytest.raises(MapFileError, match="boundary"):
        load_map(bad)
    arrays["boundary"] = np.full((3, 11), 0.5)
    np.savez(bad, **arrays)
    with pytest.raises(MapFileError, match="boundary"):
        load_map(bad)


def test_engine_ball_tables_use_memory_linear_in_nodes():
    """A 100x100 map's nearest-node tables: far less than K^2 floats at any moment."""
    kernels = pytest.importorskip("jointlimit.runtime.kernels")
    rng = np.random.default_rng(0)
    k = 10_000
    w = quat.normalize(rng.normal(size=(k, 4)))
    tracemalloc.start()
    ball, radius = kernels._balls(w)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak < 0.1 * k * k * 8  # K^2 float64 would be 800 MB
    # against brute force on a few rows
    for i in (0, 4321, k - 1):
        d = np.linalg.norm(w - w[i], axis=1)
        assert set(ball[i]) == set(np.argsort(d, kind="stable")[: kernels.BALL])
        assert radius[i] == pytest.approx(np.sort(d)[kernels.BALL] - 1e-9, abs=1e-12)


def test_a_boundary_stands_in_for_the_threshold(shipped):
    bare = shipped.replace(threshold=None)
    lim = SOMLimiter(bare, mode="bisect")
    assert lim.is_valid(np.array([1.0, 0.0, 0.0, 0.0]))
    assert "boundary=True" in repr(lim)
    with pytest.raises(ValueError, match="threshold or a learned boundary"):
        SOMLimiter(bare, mode="bisect", boundary=False)
    assert SOMLimiter(shipped, mode="target").boundary is None


def test_an_answer_far_outside_falls_back_on_the_nearest_node(shipped):
    """The printed eq 8 (projection) extrapolates: inputs far outside get answers far
    outside, near themselves; the correction still ends on the learned boundary."""
    from jointlimit.som.output import OutputSpec

    rng = np.random.default_rng(12)
    cone = SwingCone()
    lim = SOMLimiter(shipped, OutputSpec("geometric", 4, geometric="projection"), mode="bisect")
    x = uniform_cap_swings(cone, 200, np.deg2rad(60), np.pi, rng)
    out = lim.correct(x)
    assert shipped.boundary.holds(out).all()
    assert cone.swing_excess_deg(out).max() < 0.6


def _plane_set(n, h):
    return {tuple(v) for v in np.round(np.concatenate([n, h[:, None]], axis=1), 7)}


def test_qhull_hulls_equal_the_brute_force_ones():
    rng = np.random.default_rng(13)
    for _ in range(4):
        p3 = rng.normal(size=(60, 3)) * [1.0, 0.6, 0.3]
        n, h, _, _ = bnd._hull_3d(p3, 1e-10)
        n_ref, h_ref, _, _ = bnd._hull_3d_triples(p3, 1e-10)
        assert len(n) >= 4 and _plane_set(n, h) == _plane_set(n_ref, h_ref)
        p2 = rng.normal(size=(80, 2))
        n, h, _, _ = bnd._hull_2d(p2, 1e-10)
        n_ref, h_ref, _, _ = bnd._hull_2d_pairs(p2, 1e-10)
        assert _plane_set(n, h) == _plane_set(n_ref, h_ref)
    # degenerate points (coplanar in 3-D, collinear in 2-D) fall back on brute force
    flat = np.c_[rng.normal(size=(20, 2)), np.zeros(20)]
    n, h, _, _ = bnd._hull_3d(flat, 1e-10)
    assert np.all(flat @ n.T - h <= 1e-9)


def test_a_reduced_polygon_lies_inside_the_hull():
    """At most ``most`` edges, each a chord between hull vertices: every point of the
    reduced polygon is in the hull, and it keeps nearly all of a disc's area."""
    rng = np.random.default_rng(14)
    r = np.sqrt(rng.random(3000))
    t = rng.uniform(0, 2 * np.pi, 3000)
    p = np.c_[r * np.cos(t), r * np.sin(t)]
    full_n, full_h, _, _ = bnd._hull_2d(p, 1e-10)
    n, h, _, _ = bnd._hull_2d(p, 1e-10, most=12)
    assert len(full_n) > 12 and len(n) == 12
    probe = rng.uniform(-1, 1, size=(20000, 2))
    inside = np.all(probe @ n.T - h <= 0, axis=1)
    assert np.all(np.all(probe[inside] @ full_n.T - full_h <= 1e-12, axis=1))
    area = 4.0 * inside.mean()
    assert 0.9 * np.pi < area < np.pi  # a 12-gon inscribed in the unit disc: 3.0


def test_dense_boundary_beats_the_training_swings_one_at_the_rim(shipped):
    """The shipped map's boundary (20000 swings, no margin) against the one of its 1000
    training swings with the former 0.3 deg margin, on new swings: it holds none past
    the rim, and rejects far fewer valid ones near it."""
    cone = SwingCone()
    old = bnd.fit_boundary(shipped.weights, training_swings(cone, 1000, seed=0), margin_deg=0.3)
    rng = np.random.default_rng(21)
    valid = uniform_cap_swings(cone, 4000, 0.0, cone.half_angle, rng)
    band = uniform_cap_swings(cone, 4000, np.deg2rad(44.5), cone.half_angle, rng)
    beyond = uniform_cap_swings(cone, 4000, cone.half_angle, np.deg2rad(45.3), rng)
    new = shipped.boundary
    assert np.mean(~new.holds(valid)) < 0.01 < 0.02 < np.mean(~old.holds(valid))
    assert np.mean(~new.holds(band)) < 0.3 < 0.5 < np.mean(~old.holds(band))
    assert not new.holds(beyond).any() and old.holds(beyond).mean() > 0.03


@pytest.fixture(scope="module")
def ellipse_fit():
    """A solid range (swing and twist): samples of an elliptical cone with a twist range,
    nodes drawn from them, boundaries fitted with the cross-validated margin."""
    from jointlimit.geometry.swingtwist import SwingTwistLimit

    truth = SwingTwistLimit((50.0, 30.0), (-40.0, 30.0))
    rng = np.random.default_rng(6)
    q = quat.canonical(quat.normalize(rng.normal(size=(200_000, 4))))
    q = q[truth.is_valid(q)]
    train, held = q[:3000], q[3000:5000]
    w = train[rng.choice(len(train), 144, replace=False)]
    return truth, train, held, w


def test_cross_validated_margin_accepts_its_quantile_of_new_samples(ellipse_fit):
    truth, train, held, w = ellipse_fit
    margin = bnd.calibrate_margin(w, train, patch=64)
    b = bnd.fit_boundary(w, train, patch=64, margin_deg=None)
    assert b.margin_deg == margin > 0.0
    assert b.holds(train).all()
    flagged = np.mean(~b.holds(held))
    assert flagged < 0.04  # the quantile asks 2%
    # no margin: the pieces hold fewer new samples; a larger one holds more
    assert np.mean(~bnd.fit_boundary(w, train, margin_deg=0.0).holds(held)) > 2 * flagged
    # what it accepts lies near the range: corrections of poses outside end near it
    rng = np.random.default_rng(7)
    probe = quat.normalize(rng.normal(size=(40000, 4)))
    acc = probe[b.holds(probe)]
    assert np.quantile(truth.violation(acc), 0.95) < 2.0 * margin + 0.5


def test_calibration_checks_its_inputs(ellipse_fit):
    _, train, _, w = ellipse_fit
    with pytest.raises(ValueError, match="too few"):
        bnd.fit_boundary(w, train[:4], patch=4, margin_deg=None)
    with pytest.raises(ValueError, match="patch"):
        bnd.calibrate_margin(w, train, patch=3)
    with pytest.raises(ValueError, match="weights"):
        bnd.calibrate_margin(np.zeros((2, 3)), train)


def test_recordings_from_300_training_frames_get_a_boundary(ellipse_fit):
    from jointlimit.poses.learn import BOUNDARY_MIN_FRAMES, fit_recorded_map
    from jointlimit.poses.recordings import PoseSeries

    truth, train, held, _ = ellipse_fit
    small = {"epochs": 200, "seed": 0}
    som, report = fit_recorded_map(PoseSeries(quats=train[:375]), config=small, holdout=0.2)
    assert report["train_frames"] == 300 == BOUNDARY_MIN_FRAMES
    assert som.boundary is not None and som.boundary.margin_deg > 0.0
    assert som.boundary.margin_deg == bnd.calibrate_margin(som.weights, train[:300])
    # against the threshold alone, on new valid poses and poses outside the range
    rng = np.random.default_rng(3)
    out = quat.normalize(rng.normal(size=(20000, 4)))
    out = out[truth.violation(out) > 5.0][:2000]
    with_b, without = SOMLimiter(som), SOMLimiter(som, boundary=False)
    hit_b = 0.5 * (with_b.is_valid(held).mean() + (~with_b.is_valid(out)).mean())
    hit_t = 0.5 * (without.is_valid(held).mean() + (~without.is_valid(out)).mean())
    assert hit_b > hit_t
    fewer, _ = fit_recorded_map(PoseSeries(quats=train[:370]), config=small, holdout=0.2)
    assert fewer.boundary is None


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--boundary-samples", "7"], "boundary-samples"),
        (["--boundary-samples", "63"], "boundary-samples"),
        (["--boundary-margin", "-1"], "boundary-margin"),
        (["--boundary-margin", "nan"], "boundary-margin"),
    ],
)
def test_train_refuses_bad_boundary_options(argv, message, tmp_path, capsys):
    from jointlimit.cli import main

    assert main(["train", *argv, "-o", str(tmp_path / "m.npz")]) == 2
    assert message in capsys.readouterr().err


def test_train_boundary_samples_floor_is_fit_cone_maps():
    import argparse

    from jointlimit.cli import BOUNDS
    from jointlimit.som.fit import MIN_BOUNDARY_SAMPLES

    check = BOUNDS["boundary_samples"]
    assert check(str(MIN_BOUNDARY_SAMPLES)) == MIN_BOUNDARY_SAMPLES
    with pytest.raises(argparse.ArgumentTypeError):
        check(str(MIN_BOUNDARY_SAMPLES - 1))


def test_boundary_options_are_for_cone_maps(tmp_path, capsys):
    from jointlimit.cli import main

    rec = tmp_path / "q.npy"
    np.save(rec, quat.normalize(np.random.default_rng(0).normal(size=(50, 4))))
    out = str(tmp_path / "m.npz")
    assert main(["train", "--from", str(rec), "--boundary-samples", "2000", "-o", out]) == 2
    assert "only for a cone map" in capsys.readouterr().err


def test_fit_cone_map_boundary_samples():
    from jointlimit.som.fit import fit_cone_map
    from jointlimit.som.network import SOMConfig

    cfg = SOMConfig(rows=6, cols=6, epochs=50)
    dense = fit_cone_map(patterns=200, config=cfg, boundary_samples=2000, margin_deg=0.0)
    plain = fit_cone_map(patterns=200, config=cfg, margin_deg=0.0)
    np.testing.assert_array_equal(dense.weights, plain.weights)
    assert dense.threshold == plain.threshold
    assert dense.source["boundary_samples"] == 2000 and dense.boundary.patch == 640
    assert plain.boundary.patch == 64
    # nearer the rim: fewer new valid swings rejected, none beyond it held
    rng = np.random.default_rng(2)
    cone = SwingCone()
    valid = uniform_cap_swings(cone, 3000, 0.0, cone.half_angle, rng)
    beyond = uniform_cap_swings(cone, 3000, cone.half_angle, np.deg2rad(46.0), rng)
    assert np.mean(~dense.boundary.holds(valid)) < np.mean(~plain.boundary.holds(valid))
    assert not dense.boundary.holds(beyond).any() and not plain.boundary.holds(beyond).any()
    with pytest.raises(ValueError, match="boundary_samples"):
        fit_cone_map(patterns=200, config=cfg, boundary_samples=True)
    # 8 samples gave pieces whose corrections the map rejected
    for few in (8, 63):
        with pytest.raises(ValueError, match="boundary_samples must be an integer >= 64"):
            fit_cone_map(patterns=200, config=cfg, boundary_samples=few)
    assert fit_cone_map(patterns=200, config=cfg, boundary_samples=64).boundary is not None


def test_margin_quantile_trades_valid_poses_flagged_for_a_wider_margin(ellipse_fit):
    """The calibrated margin grows with the share of new samples it is asked to accept,
    and the held-out valid poses it flags fall with it; the default is MARGIN_QUANTILE."""
    _, train, held, w = ellipse_fit
    margins, flagged = [], []
    for q in (0.9, bnd.MARGIN_QUANTILE, 1.0):
        b = bnd.fit_boundary(w, train, margin_deg=None, margin_quantile=q)
        assert b.margin_deg == bnd.calibrate_margin(w, train, quantile=q)
        margins.append(b.margin_deg)
        flagged.append(np.mean(~b.holds(held)))
    assert margins[0] < margins[1] < margins[2]
    assert flagged[0] > flagged[1] >= flagged[2]
    assert margins[1] == bnd.calibrate_margin(w, train)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"margin_quantile": 0.3}, "margin_quantile"),
        ({"margin_quantile": 1.5}, "margin_quantile"),
        ({"margin_quantile": "0.9"}, "margin_quantile"),
        ({"margin_quantile": True}, "margin_quantile"),
        ({"margin_quantile": float("nan")}, "margin_quantile"),
        ({"margin_quantile": 0.9, "margin_deg": 1.0}, "margin_deg=None"),
    ],
)
def test_fit_refuses_a_bad_margin_quantile(ellipse_fit, kwargs, message):
    _, train, _, w = ellipse_fit
    kwargs = {"margin_deg": None, **kwargs}
    with pytest.raises(bnd.BoundaryError, match=message):
        bnd.fit_boundary(w, train, **kwargs)


def test_recorded_map_options_are_checked_before_training_and_recorded(ellipse_fit, monkeypatch):
    from jointlimit.poses import learn
    from jointlimit.poses.recordings import PoseSeries

    _, train, _, _ = ellipse_fit
    poses = PoseSeries(quats=train[:400])
    real_train = learn.train

    def no_training(*a, **k):
        raise AssertionError("trained before the options were checked")

    monkeypatch.setattr(learn, "train", no_training)
    for bad in ({"core_share": 1.5}, {"margin_quantile": 0.1}):
        with pytest.raises(learn.RecordingTrainingError, match=next(iter(bad))):
            learn.fit_recorded_map(poses, holdout=0.0, **bad)
    monkeypatch.setattr(learn, "train", real_train)
    cfg = {"epochs": 50, "seed": 0, "rows": 5, "cols": 5}
    som, _ = learn.fit_recorded_map(
        poses, config=cfg, holdout=0.0, margin_quantile=1.0, core_share=0.5
    )
    assert som.source["margin_quantile"] == 1.0 and som.source["core_share"] == 0.5
    b = som.boundary
    assert b.margin_deg == bnd.calibrate_margin(som.weights, train[:400], quantile=1.0)
    ref = bnd.fit_boundary(som.weights, train[:400], margin_deg=b.margin_deg, core_share=0.5)
    np.testing.assert_array_equal(b.core, ref.core)


def test_train_takes_the_boundary_fit_options_with_from(ellipse_fit, tmp_path, capsys):
    from jointlimit.cli import main

    _, train, _, _ = ellipse_fit
    rec, out = tmp_path / "q.npy", tmp_path / "m.npz"
    np.save(rec, train[:400])
    assert main(["train", "--margin-quantile", "0.9", "-o", str(out)]) == 2
    assert "--margin-quantile: only with --from" in capsys.readouterr().err
    assert main(["train", "--from", str(rec), "--core-share", "-0.1", "-o", str(out)]) == 2
    assert "--core-share" in capsys.readouterr().err and not out.exists()
    argv = ["train", "--from", str(rec), "--holdout", "0", "--epochs", "50", "--grid", "5"]
    assert main([*argv, "--margin-quantile", "0.99", "--core-share", "0", "-o", str(out)]) == 0
    som = load_map(out)
    assert som.source["margin_quantile"] == 0.99 and som.source["core_share"] == 0.0
    # a core share of 0: the core is the boundary fitted with no margin (to the rounding
    # of the weights as saved)
    bare = bnd.fit_boundary(som.weights, train[:400], margin_deg=0.0).table
    np.testing.assert_allclose(som.boundary.core, bare, rtol=0, atol=1e-9)
    assert not np.allclose(som.boundary.table, bare, rtol=0, atol=1e-6)


def test_facet_order_is_the_facets_own(shipped):
    """A table's facets come out in one order whatever order they are given in: a piece
    whose facets are shuffled (as a LAPACK build with another sign for a flat patch's
    sheet normal stores its two sheet facets swapped) reads back as the shipped table."""
    t = np.array(shipped.boundary.table)
    rng = np.random.default_rng(0)
    planes = t[:, bnd.T_PLANES :].reshape(len(t), bnd.FMAX, 4)
    for k in range(len(t)):
        nf = int(t[k, bnd.T_NF])
        planes[k, :nf] = planes[k, rng.permutation(nf)]
    t[:, bnd.T_PLANES :] = planes.reshape(len(t), -1)
    assert not np.array_equal(t, shipped.boundary.table)
    again = bnd.Boundary(t, margin_deg=shipped.boundary.margin_deg, patch=shipped.boundary.patch)
    np.testing.assert_array_equal(again.table, shipped.boundary.table)


def _table_with(shipped, change):
    t = np.array(shipped.boundary.table)
    change(t)
    return t


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda t: t.__setitem__((slice(None), slice(0, 4)), 0.0), "centres must be unit"),
        (lambda t: t.__setitem__((3, slice(0, 4)), t[3, :4] * 1.001), r"row 3 has length 1\.001"),
        (lambda t: t.__setitem__((slice(None), slice(bnd.T_PLANES, None)), 0.0), "facets must"),
        (lambda t: t.__setitem__((slice(None), slice(bnd.T_PLANES, None)), 1e308), "facets must"),
        (lambda t: t.__setitem__((5, bnd.T_CHORD), 0.9 * t[5, bnd.T_CHORD]), "row 5 has chord"),
        (lambda t: t.__setitem__((2, bnd.T_REACH), 1.5), "row 2 has reach 1.5"),
        # every ball a point (reach 1, the chord consistent with it): a hostile run's
        # map that loaded and then corrected nothing
        (
            lambda t: (
                (t.__setitem__((slice(None), bnd.T_REACH), 1.0),)
                + (t.__setitem__((slice(None), bnd.T_CHORD), 1e-300),)
            ),
            "row 0 has reach 1 and chord 1e-300",
        ),
        (lambda t: t.__setitem__((4, bnd.T_CHORD), 1e-7), "chord at least 1e-06"),
    ],
)
def test_a_table_with_wrong_contents_is_refused(shipped, change, message):
    """Centres and facets must be unit, a ball's chord that of its reach: a table that is
    finite and of the right shape but holds other numbers gives wrong answers silently
    (zero facets accept every orientation), so it is refused, naming the row."""
    with pytest.raises(bnd.BoundaryError, match=message):
        bnd.Boundary(_table_with(shipped, change))


def test_boundary_parameters_are_checked(shipped):
    t = shipped.boundary.table
    with pytest.raises(bnd.BoundaryError, match="no pieces"):
        bnd.Boundary(np.zeros((0, bnd.ROW)))
    with pytest.raises(bnd.BoundaryError, match="real numbers"):
        bnd.Boundary(t.astype(complex))
    for margin in (10**400, -1.0, 31.0, float("nan"), True):
        with pytest.raises(bnd.BoundaryError, match="margin_deg"):
            bnd.Boundary(t, margin_deg=margin)
    for patch in (3, 10**12, 64.0, True):
        with pytest.raises(bnd.BoundaryError, match="patch"):
            bnd.Boundary(t, patch=patch)
    assert bnd.Boundary(t, margin_deg=bnd.MAX_MARGIN_DEG, patch=bnd.MAX_PATCH).n_nodes == len(t)


def test_nan_weights_are_named_as_such(shipped, data):
    w = np.array(shipped.weights)
    w[7, 2] = np.nan
    with pytest.raises(bnd.BoundaryError, match="row 7 holds NaN"):
        bnd.fit_boundary(w, data[:500])


def test_a_sparse_cover_is_refused_with_its_margin():
    """Five tight clusters 60 deg apart, one per cross-validation block: each held-out
    block falls far outside the others' boundary, so no margin of at most MAX_MARGIN_DEG
    locates the range's edge; the fit says so (SparseCoverError, with the margin), and a
    map trained on such a recording keeps no boundary and reports why."""
    from jointlimit.poses.learn import fit_recorded_map
    from jointlimit.poses.series import PoseSeries
    from jointlimit.som.network import SOMConfig

    rng = np.random.default_rng(0)
    axes = np.array([[1.0, 0, 0], [1.0, 0, 0], [0, 1.0, 0], [0, 1.0, 0], [1.0, 0, 0]])
    centres = quat.from_axis_angle(axes, np.radians([60.0, -60.0, 60.0, -60.0, 0.0]))
    blocks = [
        quat.multiply(
            quat.from_axis_angle(rng.normal(size=(100, 3)), np.radians(rng.uniform(0, 2, 100))),
            c,
        )
        for c in centres
    ]
    x = quat.canonical(np.concatenate(blocks))
    w = x[rng.choice(len(x), 16, replace=False)]
    with pytest.raises(bnd.SparseCoverError, match="too sparse a cover") as info:
        bnd.fit_boundary(w, x, margin_deg=None)
    assert info.value.margin_deg > bnd.MAX_MARGIN_DEG
    som, report = fit_recorded_map(
        PoseSeries(quats=x), config=SOMConfig(rows=4, cols=4, epochs=20), holdout=0.0
    )
    assert som.boundary is None and not report["boundary"]
    assert "too sparse a cover" in report["no_boundary_because"]


def test_solid_pieces_keep_every_edge_facet_where_the_range_is_concave():
    """The joint sinus (a concave reach with a twist range): some pieces have more edge
    facets than 24 (the earlier cap). Cut to their 24 nearest facets (the earlier fit:
    those sides left to the ball), the pieces accept more poses and send corrections
    of poses 1-10° outside to points farther outside the true range than with every
    facet kept, against the exact distance (brute force)."""
    from jointlimit.experiments.ranges import Sinus

    truth = Sinus()
    rng = np.random.default_rng(8)
    train = truth.sample(3000, seed=8)
    out_q, _ = truth.outside(600, seed=10, lo_deg=1.0, hi_deg=10.0)
    out_q = quat.canonical(out_q)
    w = train[rng.choice(len(train), 144, replace=False)]
    full = bnd.fit_boundary(w, train, margin_deg=0.0).table
    nf = full[:, bnd.T_NF]
    assert nf.max() > 24
    cut = full.copy()
    cut[:, bnd.T_NF] = np.minimum(nf, 24)  # facets are stored nearest the centre first
    assert not (bnd.holds_batch(full, out_q) & ~bnd.holds_batch(cut, out_q)).any()
    # the corrections, toward the nearest training sample (a point inside)
    toward = quat.same_hemisphere(train[np.argmax(np.abs(out_q @ train.T), axis=1)], out_q)
    scratch = np.empty(len(full), dtype=np.int64)
    outside = {}
    for name, t in (("full", full), ("cut", cut)):
        pairs = zip(out_q, toward, strict=True)
        fixed = [bnd.correct_to_boundary(t, scratch, *x, *y)[:4] for x, y in pairs]
        outside[name] = truth.distance(np.array(fixed))
    assert np.mean(outside["full"] > 0.5) < np.mean(outside["cut"] > 0.5)
    assert np.quantile(outside["full"], 0.95) < np.quantile(outside["cut"], 0.95)
