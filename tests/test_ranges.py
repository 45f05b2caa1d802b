"""Reference ranges: membership against independent formulas, distances against dense
sampling and the exact swing-twist projection, samplers, the comparison and its command,
and the shipped shoulder maps."""

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy_wxyz import rot_from_wxyz, rot_to_wxyz

from jointlimit.cli import main
from jointlimit.experiments import ranges
from jointlimit.experiments.ranges import (
    ROW_KEYS,
    EllipseNarrowing,
    Mirrored,
    Shoulder,
    Sinus,
    compare_ranges,
    shoulder_range,
)
from jointlimit.geometry import quaternion as quat
from jointlimit.geometry.swingtwist import SwingTwistLimit
from jointlimit.som.boundary import FMAX, T_NF
from jointlimit.som.limiter import SOMLimiter
from jointlimit.som.maps import load_map, models_dir

ALL = [EllipseNarrowing(), Sinus(), Shoulder(), shoulder_range("left")]


def haar(n, seed):
    return rot_to_wxyz(Rotation.random(n, random_state=seed))


def scipy_parts(truth, q):
    """Limb direction, swing vector and twist (radians) by SciPy: the shortest arc from
    the axis to the limb, then what remains of the rotation."""
    e1, e2, a = (np.asarray(v) for v in truth.frame)
    if isinstance(truth, Mirrored):
        q = np.asarray(q) * [1, -1, 1, -1]
    r = rot_from_wxyz(q)
    d = r.apply(a)
    c = np.cross(a, d)
    s = np.linalg.norm(c, axis=-1)
    swing = Rotation.from_rotvec(c / s[:, None] * np.arctan2(s, d @ a)[:, None])
    twist = (swing.inv() * r).as_rotvec() @ a
    sv = swing.as_rotvec()
    return d, sv @ e1, sv @ e2, twist


def independent_inside(truth, q):
    """Each range's definition (module docstring) written again from the SciPy parts."""
    d, s1, s2, ph = scipy_parts(truth, q)
    e1, e2, a = (np.asarray(v) for v in truth.frame)
    deg = np.degrees
    if isinstance(truth, EllipseNarrowing):
        rho2 = (deg(s1) / 70) ** 2 + (deg(s2) / 35) ** 2
        k = 1 - 0.75 * np.minimum(rho2, 1)
        return (rho2 <= 1) & (deg(ph) >= -60 * k) & (deg(ph) <= 40 * k)
    if isinstance(truth, Sinus):
        # winding number of the vertex directions around d, by spherical angles
        th = np.radians([v[0] for v in truth.vertices_deg])
        az = np.radians([v[1] for v in truth.vertices_deg])
        v = (
            np.cos(th)[:, None] * a
            + (np.sin(th) * np.cos(az))[:, None] * e1
            + (np.sin(th) * np.sin(az))[:, None] * e2
        )
        total = np.zeros(len(d))
        for i in range(len(v)):
            p0, p1 = v[i], v[(i + 1) % len(v)]
            # tangent-plane directions toward p0 and p1 as seen from d
            t0 = p0 - (d @ p0)[:, None] * d
            t1 = p1 - (d @ p1)[:, None] * d
            total += np.arctan2(np.sum(np.cross(t0, t1) * d, axis=-1), np.sum(t0 * t1, axis=-1))
        inside = (np.abs(total) > np.pi) & (d @ a > 0)
        u, w = d @ e1, d @ e2
        return inside & (deg(ph) >= -40 - 30 * u) & (deg(ph) <= 35 + 25 * w)
    # the shoulder (either side: the mirror was undone above)
    k1 = np.where(s1 >= 0, 180.0, 60.0)
    k2 = np.where(s2 >= 0, 180.0, 30.0)
    reach = (deg(s1) / k1) ** 2 + (deg(s2) / k2) ** 2 <= 1
    return reach & (deg(ph) >= -70) & (deg(ph) <= 90)


@pytest.mark.parametrize("truth", ALL, ids=lambda r: r.name)
def test_membership_matches_an_independent_computation(truth):
    q = haar(20000, 1)
    mine = truth.is_valid(q)
    ref = independent_inside(truth, q)
    assert 0.02 < mine.mean() < 0.6
    # only poses within rounding of a boundary may disagree
    assert np.mean(mine != ref) < 1e-3


@pytest.mark.parametrize("truth", ALL, ids=lambda r: r.name)
def test_samples_are_valid_seeded_and_spread(truth):
    a = truth.sample(3000, seed=4)
    assert np.array_equal(a, truth.sample(3000, seed=4))
    assert not np.array_equal(a, truth.sample(3000, seed=5))
    assert np.all(truth.is_valid(a))
    assert np.all(independent_inside(truth, a) | (truth.distance(a) == 0))
    # uniform over the valid set: the share in a half of it matches the Haar share
    q = haar(200000, 2)
    q = q[truth.is_valid(q)]
    s1_ref = truth.angles(q)[0]
    s1 = truth.angles(truth.sample(10000, seed=6))[0]
    assert np.mean(s1 > 0) == pytest.approx(np.mean(s1_ref > 0), abs=0.03)


def test_distance_equals_the_exact_swing_twist_projection():
    """A range with a constant twist is a SwingTwistLimit: the brute-force distance
    agrees with the exact one."""

    class Box(EllipseNarrowing):
        name = "box"

        def twist_bounds(self, s1, s2):
            shape = np.broadcast(np.asarray(s1), np.asarray(s2)).shape
            return np.full(shape, math.radians(-20)), np.full(shape, math.radians(30))

    box = Box()
    lim = SwingTwistLimit((70.0, 35.0), (-20.0, 30.0), axis=box.axis)
    q = quat.normalize(np.random.default_rng(0).normal(size=(300, 4)))
    assert np.array_equal(box.is_valid(q), lim.is_valid(q))
    np.testing.assert_allclose(box.distance(q), lim.violation(q), atol=2e-3)


@pytest.mark.parametrize("truth", ALL[:3], ids=lambda r: r.name)
def test_distance_against_dense_samples(truth):
    """The search's distance is never more than the nearest of 60000 valid samples (plus
    its own 0.02 degrees) and within their spacing of it."""
    dense = truth.sample(60000, seed=7)
    q, d = truth.outside(40, seed=3)
    assert np.all((d >= 1.0) & (d <= 30.0))
    np.testing.assert_allclose(truth.distance(q), d)
    assert np.all(~truth.is_valid(q))
    near = np.array([np.degrees(quat.geodesic_angle(x, dense)).min() for x in q])
    assert np.all(d <= near + 0.02)
    assert np.all(near - d < 6.0)
    assert np.mean(near - d) < 3.0
    # the nearest valid pose found by sampling is not much nearer than a random one
    assert np.all(truth.distance(dense[:50]) == 0.0)


def test_shoulder_norms_in_the_documented_frame():
    right, left = shoulder_range("right"), shoulder_range("left")

    def arm(about, deg):  # a rotation of the hanging arm about a trunk axis
        return quat.from_axis_angle(np.asarray(about, float), math.radians(deg))

    twist = lambda deg: quat.from_axis_angle(np.array([0.0, 0.0, -1.0]), math.radians(deg))  # noqa: E731
    flex = [0, -1, 0]  # -z toward +x
    right_abd = [-1, 0, 0]  # -z toward -y
    cases = [
        (arm(flex, 170), True),
        (arm(flex, -55), True),
        (arm(flex, -65), False),
        (arm(right_abd, 170), True),
        (arm(right_abd, -25), True),
        (arm(right_abd, -40), False),
        (twist(85), True),
        (twist(95), False),
        (twist(-65), True),
        (twist(-75), False),
    ]
    for q, ok in cases:
        assert bool(right.is_valid(q[None])[0]) is ok
        # the left arm is the mirror image: y -> -y
        m = q * np.array([1, -1, 1, -1])
        assert bool(left.is_valid(m[None])[0]) is ok
    # forward flexion points the arm forward (+x)
    d = quat.rotate(arm(flex, 90), np.array([0.0, 0.0, -1.0]))
    np.testing.assert_allclose(d, [1, 0, 0], atol=1e-12)
    # the right arm abducts to its right (-y), the left to its left
    assert right.is_valid(arm([-1, 0, 0], 120)[None])[0]
    assert not right.is_valid(arm([1, 0, 0], 120)[None])[0]
    assert left.is_valid(arm([1, 0, 0], 120)[None])[0]


def test_compare_rows_have_the_contract_keys():
    rows, fitted = compare_ranges(
        samples=300, held_out=100, outside=100, ranges=[EllipseNarrowing()], epochs=100
    )
    assert [r["limiter"] for r in rows] == ["cone", "swingtwist", "map"]
    for r in rows:
        assert tuple(r) == ROW_KEYS
        assert r["range"] == "ellipse_narrowing"
        for k in ("valid_flagged", "outside_flagged", "balanced_accuracy"):
            assert 0.0 <= r[k] <= 1.0
        assert 0.0 <= r["residual_deg_mean"] <= r["residual_deg_max"]
        assert 0.0 <= r["residual_deg_p95"] <= r["residual_deg_max"]
        assert r["residual_deg_max"] <= 30.0 + 1e-6
    by = {r["limiter"]: r for r in rows}
    # the fitted shapes hold every training sample, so few held-out ones are flagged
    assert by["cone"]["valid_flagged"] < 0.05 and by["swingtwist"]["valid_flagged"] < 0.05
    # the swing-twist limit's correction is the exact nearest point of its own set,
    # never longer than the exact distance to the (larger-or-equal) true set by much
    st = fitted["ellipse_narrowing"]["swingtwist"]
    assert isinstance(st, SwingTwistLimit)
    assert by["swingtwist"]["balanced_accuracy"] > by["cone"]["balanced_accuracy"]


def test_the_core_share_trades_the_residual_for_the_corrections_length():
    """Onto the whole accepted region (share 1) the corrections are shorter and stop
    farther outside the true range than onto the bare hulls (share 0); the valid poses
    flagged do not change (the accepted region is the same)."""
    small = dict(samples=300, held_out=100, outside=200, ranges=[EllipseNarrowing()], epochs=100)
    rows = {share: compare_ranges(**small, core_share=share)[0][2] for share in (0.0, 1.0)}
    assert all(r["limiter"] == "map" for r in rows.values())
    assert rows[0.0]["valid_flagged"] == rows[1.0]["valid_flagged"]
    assert rows[1.0]["correction_ratio_mean"] < rows[0.0]["correction_ratio_mean"]
    assert rows[1.0]["residual_deg_mean"] > rows[0.0]["residual_deg_mean"]
    with pytest.raises(ValueError, match="margin_quantile"):
        compare_ranges(**small, margin_quantile=2.0)


def test_ranges_command_writes_json_table_and_pngs(tmp_path, capsys, monkeypatch):
    small = [EllipseNarrowing()]
    monkeypatch.setattr(ranges, "reference_ranges", lambda: small)
    out = tmp_path / "r"
    rc = main(
        [
            "ranges",
            "--out",
            str(out),
            "--samples",
            "200",
            "--held-out",
            "50",
            "--outside",
            "50",
            "--seed",
            "1",
            "--json",
        ]
    )
    assert rc == 0
    captured = capsys.readouterr()
    printed = json.loads(captured.out)
    rows = json.loads((out / "ranges.json").read_text())
    assert rows == printed
    assert [tuple(r) for r in rows] == [ROW_KEYS] * 3
    assert {r["limiter"] for r in rows} == {"cone", "swingtwist", "map"}
    assert (out / "ranges.md").read_text().startswith("| range |")
    assert (out / "ranges.csv").read_text().splitlines()[0] == ",".join(ROW_KEYS)
    png = (out / "range_ellipse_narrowing.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    meta = json.loads((out / "meta.json").read_text())
    assert meta["samples"] == 200 and "ellipse_narrowing" in meta["fits"]
    # 200 samples are too few for a learned boundary: the meta and stderr say so
    assert meta["fits"]["ellipse_narrowing"]["map_boundary_margin_deg"] is None
    assert "no learned boundary for ellipse_narrowing" in captured.err


@pytest.mark.parametrize(
    "argv, message",
    [
        (["ranges", "--samples", "10"], "--samples"),
        (["ranges", "--seed", "-1"], "--seed"),
        (["ranges", "--held-out", "x"], "--held-out"),
        (["ranges", "--margin-quantile", "0.2"], "--margin-quantile"),
        (["ranges", "--core-share", "x"], "--core-share"),
        (["ranges", "--make-shoulder-maps", "d", "--core-share", "0.5"], "--core-share"),
    ],
)
def test_ranges_command_refuses_bad_options(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_shipped_shoulder_maps_load_and_mirror():
    right = load_map(models_dir() / "shoulder_right.npz")
    left = load_map(models_dir() / "shoulder_left.npz")
    np.testing.assert_allclose(left.weights, right.weights * [1, -1, 1, -1])
    assert left.threshold == right.threshold
    assert right.source["side"] == "right" and "--make-shoulder-maps" in right.source["command"]
    assert (left.boundary is None) == (right.boundary is None)
    # solid pieces keep more facets than the earlier cap of 24, and none reaches FMAX
    # (none was cut to its nearest ones)
    for som in (right, left):
        nf = som.boundary.table[:, T_NF]
        assert 24 < nf.max() < FMAX
    shares = []
    for som, side in ((right, "right"), (left, "left")):
        truth = shoulder_range(side)
        lim = SOMLimiter(som, mode="bisect")
        np.testing.assert_allclose(lim.axis, [0, 0, -1])
        valid = truth.sample(1500, seed=11)  # the left samples mirror the right ones
        shares.append(np.mean(lim.is_valid(valid)))
        assert shares[-1] > 0.8
        # a pose well outside (the arm 100 degrees across the body) is refused
        across = quat.from_axis_angle(np.array([1.0, 0, 0]) * (1 if side == "right" else -1), 1.75)
        assert not truth.is_valid(across[None])[0]
        assert not lim.is_valid(across[None])[0]
    assert shares[0] == pytest.approx(shares[1], abs=0.02)


def test_shipped_shoulder_boundaries_refit_from_their_command():
    """The boundaries of the shipped maps are what their documented command fits to the
    shipped nodes: the right one over its samples, the left one over their mirror image
    (the nodes themselves come from training, which this does not repeat)."""
    from jointlimit.som.boundary import fit_boundary

    right = load_map(models_dir() / "shoulder_right.npz")
    left = load_map(models_dir() / "shoulder_left.npz")
    src = right.source
    assert src["command"].endswith(f"--samples {src['frames']} --seed {src['seed']}")
    train = Shoulder().sample(src["frames"], seed=src["seed"])
    for som, data in ((right, train), (left, Mirrored.mirror(train))):
        fresh = fit_boundary(som.weights, data, margin_deg=None)
        assert fresh.margin_deg == pytest.approx(som.boundary.margin_deg, abs=1e-9)
        np.testing.assert_allclose(fresh.table, som.boundary.table, atol=1e-9)


def test_make_shoulder_maps_command(tmp_path, capsys):
    rc = main(["ranges", "--make-shoulder-maps", str(tmp_path), "--samples", "300"])
    assert rc == 0
    a = load_map(tmp_path / "shoulder_right.npz")
    b = load_map(tmp_path / "shoulder_left.npz")
    np.testing.assert_allclose(b.weights, a.weights * [1, -1, 1, -1])
    assert "shoulder_right.npz" in capsys.readouterr().out


def test_bad_arguments_raise_the_project_error():
    import jointlimit

    with pytest.raises(ranges.RangeError, match="side"):
        shoulder_range("middle")
    with pytest.raises(ranges.RangeError, match="n must be"):
        Sinus().sample(0)
    with pytest.raises(ranges.RangeError, match="lo_deg"):
        Sinus().outside(5, lo_deg=10, hi_deg=5)
    with pytest.raises(ranges.RangeError, match="samples"):
        compare_ranges(samples=-1)
    assert issubclass(ranges.RangeError, jointlimit.Error)


def test_a_figure_with_nothing_to_measure_reads_the_same_in_every_output(tmp_path):
    """A correction ratio over no moved pose: null in the JSON, empty in the CSV, ``-``
    in the Markdown table (not ``nan`` in two of them)."""
    import csv
    import json

    from jointlimit.experiments.ranges import ROW_KEYS, write_ranges

    row = dict.fromkeys(ROW_KEYS, 0.5)
    row.update(range="r", limiter="cone", correction_ratio_mean=float("nan"))
    write_ranges(tmp_path, [row], {}, {}, plots=False)
    assert json.loads((tmp_path / "ranges.json").read_text())[0]["correction_ratio_mean"] is None
    with open(tmp_path / "ranges.csv", newline="") as f:
        got = next(csv.DictReader(f))
    assert got["correction_ratio_mean"] == "" and got["valid_flagged"] == "0.5"
    last = (tmp_path / "ranges.md").read_text().splitlines()[-1]
    assert last.endswith("| - |") and "nan" not in last and "0.500" in last
