"""The swing-twist limit: membership, the exact projection against a constrained optimiser,
the scalar and array paths, the fits, and its place in JointLimits."""

import math

import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation
from scipy_wxyz import rot_from_wxyz

import jointlimit
from jointlimit.geometry import quaternion as quat
from jointlimit.geometry.cone import SwingCone
from jointlimit.geometry.swingtwist import (
    SwingTwistError,
    SwingTwistLimit,
    ellipse_solid_angle,
    fit_cone,
    fit_swingtwist,
    from_swing_twist_angles,
    swing_frame,
    swing_twist_angles,
)

SHAPES = [
    SwingTwistLimit((60.0, 20.0), (-30.0, 50.0)),
    SwingTwistLimit((10.0, 80.0), (-5.0, 5.0), axis=(0.0, -1.0, 0.0)),
    SwingTwistLimit((120.0, 45.0), (-90.0, -20.0), axis=(1.0, 1.0, 0.0), swing_axis=(0, 0, 1)),
]


def random_quats(n, seed):
    return quat.normalize(np.random.default_rng(seed).normal(size=(n, 4)))


def scipy_angles(lim: SwingTwistLimit, q):
    """Swing vector and twist (radians) by SciPy: the shortest arc to the limb's
    direction, then what remains."""
    e1, e2, a = (np.asarray(v) for v in swing_frame(lim.axis, lim.swing_axis))
    r = rot_from_wxyz(q)
    d = r.apply(a)
    c = np.cross(a, d)
    s = np.linalg.norm(c, axis=-1)
    ang = np.arctan2(s, d @ a)
    swing = Rotation.from_rotvec(c / s[:, None] * ang[:, None])
    twist = (swing.inv() * r).as_rotvec()
    return swing.as_rotvec() @ e1, swing.as_rotvec() @ e2, twist @ a


def scipy_inside(lim, q):
    s1, s2, ph = scipy_angles(lim, q)
    a, b, lo, hi = lim.params()
    return ((s1 / a) ** 2 + (s2 / b) ** 2 <= 1.0) & (ph >= lo) & (ph <= hi)


def brute_distance(lim: SwingTwistLimit, q, starts=20, seed=0):
    """Geodesic distance (degrees) from ``q`` to the valid set by L-BFGS-B over the
    set's parameters (radius fraction, ellipse angle, twist), from many starts; the
    candidates are built with SciPy's Rotation."""
    e1, e2, ax = (np.asarray(v) for v in swing_frame(lim.axis, lim.swing_axis))
    a, b, lo, hi = lim.params()
    rq = rot_from_wxyz(q)
    rng = np.random.default_rng(seed)

    def f(z):
        r, psi, phi = z
        sv = r * a * math.cos(psi) * e1 + r * b * math.sin(psi) * e2
        p = Rotation.from_rotvec(sv) * Rotation.from_rotvec(phi * ax)
        return math.degrees((rq.inv() * p).magnitude())

    best = math.inf
    for _ in range(starts):
        z0 = [rng.uniform(0, 1), rng.uniform(-math.pi, math.pi), rng.uniform(lo, hi)]
        res = minimize(f, z0, method="L-BFGS-B", bounds=[(0, 1), (-10, 10), (lo, hi)])
        best = min(best, float(res.fun))
    return best


@pytest.mark.parametrize("lim", SHAPES)
def test_membership_matches_scipy(lim):
    q = random_quats(4000, 1)
    s1, s2, ph = swing_twist_angles(q, lim.axis, lim.swing_axis)
    r1, r2, rp = scipy_angles(lim, q)
    np.testing.assert_allclose(s1, r1, atol=1e-9)
    np.testing.assert_allclose(s2, r2, atol=1e-9)
    np.testing.assert_allclose(ph, rp, atol=1e-9)
    expect = scipy_inside(lim, q)
    assert 0 < expect.sum() < len(q) or lim.swing_deg[0] < 20
    np.testing.assert_array_equal(lim.is_valid(q), expect)
    # valid ones come back bit for bit, in bulk and one at a time
    inside = q[expect]
    assert np.array_equal(lim.correct(inside), inside)
    for x in inside[:5]:
        assert np.array_equal(lim.correct(x), x)


def test_angles_round_trip():
    lim = SHAPES[2]
    rng = np.random.default_rng(3)
    s = rng.uniform(-1.2, 1.2, size=(500, 2))
    ph = rng.uniform(-3, 3, size=500)
    q = from_swing_twist_angles(s[:, 0], s[:, 1], ph, lim.axis, lim.swing_axis)
    s1, s2, p2 = swing_twist_angles(q, lim.axis, lim.swing_axis)
    np.testing.assert_allclose(np.stack([s1, s2], -1), s, atol=1e-9)
    np.testing.assert_allclose(p2, ph, atol=1e-9)


@pytest.mark.parametrize("k", range(len(SHAPES)))
def test_projection_matches_constrained_optimiser(k):
    """The exact nearest point is within 1e-4 degrees of the best of 20 L-BFGS-B runs
    and never farther than any of them (it is the optimum, not a local one)."""
    lim = SHAPES[k]
    q = random_quats(400, 10 + k)
    q = q[~lim.is_valid(q)][:12]
    mine = lim.violation(q)
    for x, d in zip(q, mine, strict=True):
        ref = brute_distance(lim, x, seed=k)
        assert d <= ref + 1e-6
        assert d == pytest.approx(ref, abs=1e-4)


@pytest.mark.parametrize("lim", SHAPES)
def test_corrected_poses_are_valid_same_hemisphere_and_at_the_violation(lim):
    q = random_quats(1000, 5)
    p = lim.correct(q)
    assert np.all(lim.is_valid(p))
    assert np.all(scipy_inside(lim, p) | (lim.violation(p) < 1e-6))
    assert np.all(np.sum(p * q, axis=-1) >= 0.0)
    np.testing.assert_allclose(np.linalg.norm(p, axis=-1), 1.0, atol=1e-12)
    moved = np.rad2deg(quat.geodesic_angle(q, p))
    np.testing.assert_allclose(moved, lim.violation(q), atol=1e-9)
    # the plain-float path gives the same quaternions
    one = np.array([lim.correct(x) for x in q[:60]])
    np.testing.assert_allclose(one, p[:60], atol=1e-6)


def test_clamping_swing_and_twist_apart_is_not_the_nearest():
    """Clamp the swing vector to the rim along its ray, then the twist: a valid rotation,
    but farther than the exact nearest for poses off the ellipse's axes."""
    lim = SwingTwistLimit((70.0, 15.0), (-10.0, 10.0))
    a, b, lo, hi = lim.params()
    rng = np.random.default_rng(2)
    q = from_swing_twist_angles(
        rng.uniform(-2, 2, 300), rng.uniform(-2, 2, 300), rng.uniform(-0.15, 0.15, 300)
    )
    q = q[~lim.is_valid(q)]
    s1, s2, ph = swing_twist_angles(q)
    k = np.minimum(1.0, 1.0 / np.sqrt((s1 / a) ** 2 + (s2 / b) ** 2))
    naive = from_swing_twist_angles(k * s1, k * s2, np.clip(ph, lo, hi))
    assert np.all(lim.is_valid(naive))
    d_naive = np.rad2deg(quat.geodesic_angle(q, naive))
    d = lim.violation(q)
    assert np.all(d <= d_naive + 1e-9)
    assert np.mean(d_naive - d) > 1.0


def test_circular_whole_twist_equals_the_free_cone():
    q = random_quats(3000, 7)
    for h, axis in ((40.0, (0, 0, 1)), (100.0, (0.3, -1.0, 0.2))):
        cone = SwingCone(h, axis, twist="free")
        lim = SwingTwistLimit((h, h), (-180.0, 180.0), axis=axis)
        np.testing.assert_allclose(lim.violation(q), cone.violation(q), atol=1e-6)
        p, c = lim.correct(q), cone.correct(q)
        np.testing.assert_allclose(quat.geodesic_angle(p, c), 0.0, atol=1e-6)


def test_circular_zero_twist_equals_the_paper_cone():
    q = random_quats(2000, 8)
    for h in (30.0, 100.0):
        cone = SwingCone(h, twist="zero")
        lim = SwingTwistLimit((h, h), (0.0, 0.0))
        np.testing.assert_allclose(lim.violation(q), cone.violation(q), atol=1e-6)
        np.testing.assert_allclose(
            np.degrees(quat.geodesic_angle(lim.correct(q), cone.correct(q))), 0.0, atol=1e-4
        )


def test_twist_only_violation_is_the_twist_excess():
    lim = SwingTwistLimit((30.0, 50.0), (-20.0, 40.0))
    phi = np.radians([60.0, -35.0, 100.0])
    q = from_swing_twist_angles(np.zeros(3), np.zeros(3), phi)
    np.testing.assert_allclose(lim.violation(q), [20.0, 15.0, 60.0], atol=1e-9)


def test_inputs_are_checked():
    with pytest.raises(SwingTwistError, match="swing_deg"):
        SwingTwistLimit((0.0, 20.0))
    with pytest.raises(SwingTwistError, match="twist_deg"):
        SwingTwistLimit((20.0, 20.0), (30.0, 10.0))
    with pytest.raises(SwingTwistError, match="two numbers"):
        SwingTwistLimit((20.0,))
    with pytest.raises(SwingTwistError, match="parallel"):
        SwingTwistLimit(axis=(0, 0, 1), swing_axis=(0, 0, 2))
    with pytest.raises(SwingTwistError, match="axis"):
        SwingTwistLimit(axis=(0, 0, 0))
    with pytest.raises(ValueError, match="unit"):
        SwingTwistLimit().correct([1.0, 1.0, 0.0, 0.0])
    assert issubclass(SwingTwistError, jointlimit.Error)
    with pytest.raises(SwingTwistError, match="coverage"):
        fit_swingtwist(random_quats(10, 0), coverage=0.0)
    with pytest.raises(SwingTwistError, match="quats"):
        fit_cone(np.zeros((0, 4)))


def test_default_swing_axes_are_documented():
    e1, e2, a = swing_frame((0, 0, 1))
    np.testing.assert_allclose(e1, [1, 0, 0])
    np.testing.assert_allclose(e2, [0, 1, 0])
    e1, e2, a = swing_frame((1, 0, 0))
    np.testing.assert_allclose(e1, [0, 1, 0])
    np.testing.assert_allclose(np.cross(e1, e2), a)
    # a swing about e1 moves the limb toward -e2
    q = from_swing_twist_angles(0.3, 0.0, 0.0)
    d = rot_from_wxyz(q).apply([0, 0, 1])
    assert d[1] < 0 and abs(d[0]) < 1e-12


def test_solid_angle_of_a_circle():
    h = math.radians(50.0)
    assert ellipse_solid_angle(h, h) == pytest.approx(2 * math.pi * (1 - math.cos(h)))
    assert ellipse_solid_angle(0.3, 0.6) < ellipse_solid_angle(0.6, 0.6)


def test_fit_recovers_a_shape_and_holds_the_share():
    truth = SwingTwistLimit((50.0, 20.0), (-25.0, 35.0), swing_axis=(1.0, 1.0, 0.0))
    rng = np.random.default_rng(4)
    a, b, lo, hi = truth.params()
    s = rng.uniform(-1.0, 1.0, size=(20000, 2))
    s = s[np.sum(s * s, axis=-1) <= 1.0][:3000] * [a, b]
    e1 = truth.frame[0]
    q = from_swing_twist_angles(s[:, 0], s[:, 1], rng.uniform(lo, hi, 3000), swing_axis=e1)
    assert np.all(truth.is_valid(q))
    fit = fit_swingtwist(q, coverage=1.0)
    assert np.all(fit.is_valid(q))
    a, b = sorted(fit.swing_deg)
    assert a == pytest.approx(20.0, abs=1.5) and b == pytest.approx(50.0, abs=2.0)
    assert fit.twist_deg[0] == pytest.approx(-25.0, abs=1.0)
    assert fit.twist_deg[1] == pytest.approx(35.0, abs=1.0)
    # the major swing axis found is the truth's (e1 rotated by 45 degrees about z)
    big = fit.frame[0] if fit.swing_deg[0] > fit.swing_deg[1] else fit.frame[1]
    assert abs(big @ truth.frame[0]) > math.cos(math.radians(5))
    part = fit_swingtwist(q, coverage=0.9)
    share = np.mean(part.is_valid(q))
    assert 0.9 <= share <= 0.93
    assert part.solid_angle() * np.ptp(part.twist_deg) < fit.solid_angle() * np.ptp(fit.twist_deg)


def test_fit_cone_holds_the_share():
    q = random_quats(2000, 8)
    cone = fit_cone(q, coverage=0.5)
    assert np.mean(cone.is_valid(q)) == pytest.approx(0.5, abs=1e-3)
    assert cone.twist == "free"


def test_limit_in_joint_limits_python_engine():
    import mujoco
    from models_for_tests import TWO_BALLS_XML

    model = mujoco.MjModel.from_xml_string(TWO_BALLS_XML)
    lim = SwingTwistLimit((30.0, 10.0), (-5.0, 5.0))
    jl = jointlimit.JointLimits(model, lim, engine="python")
    data = mujoco.MjData(model)
    names = jl.joint_names
    bad = from_swing_twist_angles(0.9, 0.4, 0.5)
    adr = model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, names[0])]
    data.qpos[adr : adr + 4] = bad
    assert jl.apply(data) >= 1
    fixed = jl.joint_quat(data, names[0])
    jl0 = jl.joints[0]
    assert lim.is_valid(jl0.to_map(fixed))


def test_engine_protocol():
    from jointlimit.som.limiter import ENGINE_KINDS, EngineLimiter

    lim = SwingTwistLimit((30.0, 20.0), (-10.0, 15.0), axis=(0, -1, 0))
    assert isinstance(lim, EngineLimiter)
    assert lim.kind in ENGINE_KINDS and lim.holds_twist is False
    p = lim.engine_params()
    np.testing.assert_allclose(p.basis, np.stack(lim.frame))
    assert (p.swing_a, p.twist_hi) == pytest.approx((math.radians(30), math.radians(15)))
    with pytest.raises(ValueError):
        p.basis[0, 0] = 2.0


# ------------------------------------------------------------------ the command line
def _npy(tmp_path, q):
    path = tmp_path / "poses.npy"
    np.save(path, q)
    return path


def test_poses_fit_and_given_limits(tmp_path, capsys):
    import json

    from jointlimit.cli import main

    truth = SwingTwistLimit((50.0, 25.0), (-20.0, 30.0), axis=(0, 0, -1))
    rng = np.random.default_rng(0)
    s = rng.uniform(-1, 1, size=(6000, 2))
    s = s[np.sum(s * s, -1) <= 1][:2000] * np.radians([50.0, 25.0])
    q = from_swing_twist_angles(s[:, 0], s[:, 1], rng.uniform(-0.34, 0.52, 2000), (0, 0, -1))
    path = _npy(tmp_path, q)
    argv = ["poses", str(path), "--limiter", "swingtwist", "--limb-axis", "0,0,-1", "--json"]
    assert main([*argv, "--fit"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["invalid_fraction"] == pytest.approx(0.01, abs=0.003)
    assert "swing-twist" in out["limiter"]
    assert main([*argv, "--swing", "50,25", "--twist-range=-20,30"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["invalid_fraction"] == 0.0 and np.all(truth.is_valid(q))
    assert main([*argv, "--swing", "20,20", "--twist-range=-5,5"]) == 0
    out = json.loads(capsys.readouterr().out)
    expect = np.mean(~SwingTwistLimit((20, 20), (-5, 5), axis=(0, 0, -1)).is_valid(q))
    assert out["invalid_fraction"] == pytest.approx(expect)


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--swing", "30,20"], "only with --limiter swingtwist"),
        (["--cone", "30", "--fit"], "only with --limiter swingtwist"),
        (["--limiter", "cone"], "swingtwist only"),
        (["--limiter", "swingtwist", "--swing", "0,20"], "--swing"),
        (["--limiter", "swingtwist", "--swing", "30"], "--swing"),
        (["--limiter", "swingtwist", "--twist-range=20,10"], "LO <= HI"),
        (["--limiter", "swingtwist", "--fit", "--swing", "30,30"], "--fit"),
        (["--limiter", "swingtwist", "--cone", "30"], "exactly one"),
    ],
)
def test_poses_refuses_bad_swingtwist_options(tmp_path, capsys, extra, message):
    from jointlimit.cli import main

    path = _npy(tmp_path, random_quats(20, 0))
    assert main(["poses", str(path), *extra]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_simulate_with_the_swingtwist_limiter(capsys):
    import json

    from jointlimit.cli import main

    argv = ["simulate", "--limiter", "swingtwist", "--steps", "60", "--json"]
    assert main([*argv, "--swing", "40,20", "--twist-range=-30,30"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["limiter"] == "swingtwist" and out["steps"] == 60
    assert out["swing_deg"] == [40.0, 20.0] and out["twist_range_deg"] == [-30.0, 30.0]
    assert main(["simulate", "--limiter", "cone", "--swing", "40,20", "--steps", "10"]) == 2
    assert "only with --limiter swingtwist" in capsys.readouterr().err


def test_setup_swingtwist_defaults_to_the_cone():
    from jointlimit.experiments.setups import LIMITERS, arm_model_path, build_setup

    assert "swingtwist" in LIMITERS
    s = build_setup("swingtwist", arm_model_path(), half_angle_deg=40.0)
    lim = s.limits.joints[0].limiter
    assert isinstance(lim, SwingTwistLimit)
    assert lim.swing_deg == (40.0, 40.0) and lim.twist_deg == (-180.0, 180.0)
    s = build_setup("swingtwist", arm_model_path(), swing_deg=(30, 10), twist_range_deg=(-5, 5))
    assert s.limits.joints[0].limiter.swing_deg == (30.0, 10.0)


# a short run may leave a log-scaled panel of the report with nothing above zero
@pytest.mark.filterwarnings("ignore:Data has no positive values")
def test_compare_takes_swingtwist_by_name(tmp_path, capsys):
    import json

    from jointlimit.cli import main

    argv = ["compare", "--out", str(tmp_path), "--seeds", "1", "--steps", "40"]
    argv += ["--scenarios", "random_swings", "--limiters", "cone,swingtwist", "--no-render"]
    assert main(argv) == 0
    rows = json.loads((tmp_path / "summary.json").read_text())
    by = {r["limiter"]: r for r in rows}
    assert set(by) == {"cone", "swingtwist"}
    # by default the swing-twist limit is the free cone: the same simulation
    for k in ("violation_deg_max", "outside_fraction", "smoothness"):
        assert by["swingtwist"][k] == pytest.approx(by["cone"][k], rel=1e-6, abs=1e-6)


def test_scalar_formulas_compile_with_numba():
    """The plain-float functions are the ones a compiled engine would run: numba compiles
    them as they are and gets the Python path's answer."""
    numba = pytest.importorskip("numba")
    from numba.extending import register_jitable

    from jointlimit.geometry import swingtwist as st

    for f in (
        st.twist_best,
        st.rim_pq,
        st.rim_slope,
        st.refine_rim_floats,
        st.interior_candidate,
        st.compose_local,
    ):
        register_jitable(f)
    nearest = numba.njit(st.nearest_floats)
    inside = numba.njit(st.inside_local)
    lim = SwingTwistLimit((60.0, 20.0), (-30.0, 50.0))
    a, b, lo, hi = lim.params()
    for q in random_quats(20, 3):
        got = nearest(*q, a, b, lo, hi)
        np.testing.assert_allclose(got, st.nearest_floats(*q, a, b, lo, hi), atol=1e-12)
        assert inside(*q, a, b, lo, hi) == st.inside_local(*q, a, b, lo, hi)


def test_joint_limits_numba_engine_equals_the_python_engine():
    pytest.importorskip("numba")
    import mujoco
    from models_for_tests import TWO_BALLS_XML

    model = mujoco.MjModel.from_xml_string(TWO_BALLS_XML)
    lims = {
        "hip_a": SwingTwistLimit((30.0, 20.0), (-10.0, 10.0)),
        "hip_b": SwingTwistLimit((50.0, 15.0), (-40.0, 5.0), axis=(0, 0, 1), swing_axis=(1, 1, 0)),
    }
    fast = jointlimit.JointLimits(model, lims, engine="numba")
    slow = jointlimit.JointLimits(model, lims, engine="python")
    assert fast.engine == "numba"
    adr = [model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)] for n in lims]
    rng = np.random.default_rng(9)
    qpos = np.tile(model.qpos0, (40, 1))
    qvel = rng.normal(size=(40, model.nv))
    for a in adr:
        qpos[:, a : a + 4] = random_quats(40, int(a) + 1)
    # a few valid ones stay as they are
    qpos[:5, adr[0] : adr[0] + 4] = from_swing_twist_angles(np.zeros(5), np.zeros(5), np.zeros(5))
    q1, v1 = qpos.copy(), qvel.copy()
    q2, v2 = qpos.copy(), qvel.copy()
    fast.apply_batch(q1, v1)
    slow.apply_batch(q2, v2)
    # the optimum is flat to ~1e-8 along the rim: the paths agree to that
    np.testing.assert_allclose(q1, q2, atol=1e-6)
    np.testing.assert_allclose(v1, v2, atol=1e-6)
    assert np.array_equal(q1[:5, adr[0] : adr[0] + 4], qpos[:5, adr[0] : adr[0] + 4])
    for name, a in zip(lims, adr, strict=True):
        jl0 = next(j for j in fast.joints if j.joint == name)
        assert np.all(lims[name].is_valid(jl0.to_map(q1[:, a : a + 4])))
    # one MjData through apply
    data = mujoco.MjData(model)
    data.qpos[:] = qpos[7]
    fast.apply(data)
    np.testing.assert_allclose(data.qpos, q2[7], atol=1e-6)


def test_joint_limits_batch_on_the_python_engine():
    import mujoco
    from models_for_tests import TWO_BALLS_XML

    model = mujoco.MjModel.from_xml_string(TWO_BALLS_XML)
    lim = SwingTwistLimit((30.0, 20.0), (-10.0, 10.0))
    jl = jointlimit.JointLimits(model, lim, engine="python")
    qpos = np.tile(model.qpos0, (5, 1))
    bad = from_swing_twist_angles(np.full(5, 0.9), np.full(5, -0.2), np.linspace(-1, 1, 5))
    adr = [
        model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)]
        for n in jl.joint_names
    ]
    qpos[:, adr[0] : adr[0] + 4] = bad
    jl.apply_batch(qpos)
    fixed = qpos[:, adr[0] : adr[0] + 4]
    mapped = jl.joints[0].to_map(fixed)
    assert np.all(lim.is_valid(mapped))
    np.testing.assert_allclose(
        np.rad2deg(quat.geodesic_angle(bad, fixed)),
        lim.violation(jl.joints[0].to_map(bad)),
        atol=1e-6,
    )


def test_swing_half_angles_below_the_floor_are_refused_and_the_floor_works():
    """1e-300 degrees overflowed in the projection; the floor is refused below, and at
    the floor every correction is finite and valid."""
    from jointlimit.geometry.swingtwist import MIN_SWING_DEG, SwingTwistError, SwingTwistLimit

    for bad in ((1e-300, 1e-300), (1e-200, 30.0), (MIN_SWING_DEG / 2, 10.0)):
        with pytest.raises(SwingTwistError, match="half-angles"):
            SwingTwistLimit(bad, (-10.0, 10.0))
    lim = SwingTwistLimit((MIN_SWING_DEG, MIN_SWING_DEG), (-10.0, 10.0))
    rng = np.random.default_rng(4)
    q = rng.normal(size=(64, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    c = lim.correct(q)
    assert np.all(np.isfinite(c)) and lim.is_valid(c).all()


def test_rim_slope_is_the_derivative_along_the_rim():
    """rim_slope against a central difference of twist_best along the rim: ``P dP + Q dQ``
    (``|(P, Q)| d|(P, Q)|/dt``) where the unclamped twist is inside the range, else the
    derivative of the nearer end's value."""
    from jointlimit.geometry import swingtwist as st

    rng = np.random.default_rng(4)
    h = 1e-6
    seen = set()
    for lim in SHAPES:
        a, b, lo, hi = lim.params()
        ends = (math.cos(0.5 * lo), math.sin(0.5 * lo), math.cos(0.5 * hi), math.sin(0.5 * hi))
        for q in random_quats(60, 5):
            t = rng.uniform(0, 2 * math.pi)
            sg = rng.choice([-1.0, 1.0])

            def f(t, q=q, sg=sg, a=a, b=b, ends=ends):
                p, qq, _, _, _, _ = st.rim_pq(t, a, b, *q)
                return st.twist_best(sg * p, sg * qq, *ends)

            (fm, im), (f0, i0), (fp, ip) = f(t - h), f(t), f(t + h)
            p, qq, _, _, _, _ = st.rim_pq(t, a, b, *q)
            e_lo, e_hi = sg * (p * ends[0] + qq * ends[1]), sg * (p * ends[2] + qq * ends[3])
            if im != ip or abs(e_lo - e_hi) < 1e-4:
                continue  # a switch of the twist's case inside the difference
            fd = (fp - fm) / (2 * h)
            want = fd * f0 if i0 > 0.5 else fd
            got = st.rim_slope(t, sg, a, b, *q, *ends)
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-8)
            seen.add(i0)
    assert seen == {0.0, 1.0}  # both cases met


def test_rim_point_is_located_to_rounding():
    """Inputs that differ by a rounding get the same rim point to 1e-12: the bisection on
    the slope's sign, not the values' comparison, places it (a golden section alone moved
    it by ~1e-8 along the rim's flat top). The scalar and array paths agree alike."""
    from jointlimit.geometry import swingtwist as st

    moved = 0
    for lim in SHAPES:
        a, b, lo, hi = lim.params()
        qs = random_quats(80, 6)
        arr = st._nearest_array(qs, a, b, lo, hi)
        for q, qa in zip(qs, arr, strict=True):
            if st.inside_local(*q, a, b, lo, hi) > 0.5:
                continue
            p0 = np.array(st.nearest_floats(*q, a, b, lo, hi))
            p1 = np.array(st.nearest_floats(*(q * (1.0 + 2.0**-52)), a, b, lo, hi))
            p1 *= np.sign(p1 @ p0)
            np.testing.assert_allclose(p1, p0, rtol=0, atol=1e-12)
            np.testing.assert_allclose(qa * np.sign(qa @ p0), p0, rtol=0, atol=1e-12)
            moved += 1
    assert moved > 100


def test_large_batches_are_corrected_in_chunks_with_the_same_answers(monkeypatch):
    """The rim search took ~12 KB a row at once (2e5 rows: 2.5 GB); chunks give each row
    the answer it gets alone."""
    from jointlimit.geometry import swingtwist as stm

    lim = stm.SwingTwistLimit((60.0, 25.0), (-30.0, 45.0))
    rng = np.random.default_rng(5)
    q = rng.normal(size=(257, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    whole = lim.correct(q)
    monkeypatch.setattr(stm, "NEAREST_CHUNK", 16)
    np.testing.assert_array_equal(lim.correct(q), whole)
    assert lim.is_valid(whole).all()


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_a_half_turn_from_a_zero_width_twist_range_is_half_a_turn_outside(sign):
    """With ``lo == hi == 0``, the half-turn of twist ``(0, 0, 0, 1)`` was called valid
    (violation 0, left as it was): the nearest swing to ``q * twist(u)^-1`` was the zero
    quaternion where that product is exactly a half-turn about the limb axis (every swing
    is then equally near). Its truth: every valid pose is 180 degrees away. (Other widths
    and twists do not give an exact zero in floats: 1e-7 away it was right.)"""
    twist = 0.0
    lim = SwingTwistLimit((45.0, 30.0), (twist, twist))
    q = np.array([0.0, 0.0, 0.0, sign])  # 180° about +z
    # brute force: the valid poses are swing * twist(twist)
    rng = np.random.default_rng(1)
    s = rng.normal(size=(20000, 4))
    s[:, 3] = 0.0
    s /= np.linalg.norm(s, axis=1, keepdims=True)
    valid = quat.multiply(s, quat.from_axis_angle([0.0, 0.0, 1.0], math.radians(twist)))
    assert math.degrees(quat.geodesic_angle(q, valid).min()) == pytest.approx(180.0, abs=0.5)
    assert not lim.is_valid(q)
    assert float(lim.violation(q)) == pytest.approx(180.0, abs=1e-9)
    for out in (lim.correct(q), lim.correct(q[None])[0]):
        assert lim.is_valid(out) and np.linalg.norm(out) == pytest.approx(1.0)
        assert math.degrees(quat.geodesic_angle(q, out)) == pytest.approx(180.0, abs=1e-9)
    # both engines of JointLimits write such a correction
    pytest.importorskip("numba")
    import mujoco
    from models_for_tests import TWO_BALLS_XML

    model = mujoco.MjModel.from_xml_string(TWO_BALLS_XML)
    for engine in ("python", "numba"):
        limits = jointlimit.JointLimits(model, {"hip_a": lim}, engine=engine)
        joint = limits.joints[0]
        data = mujoco.MjData(model)
        a = model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "hip_a")]
        data.qpos[a : a + 4] = joint.from_map(q)  # q in the limiter's frame
        assert limits.apply(data) == 1, engine
        out = joint.to_map(data.qpos[a : a + 4])
        assert lim.is_valid(out), engine
        assert math.degrees(quat.geodesic_angle(q, out)) == pytest.approx(180.0, abs=1e-6)
