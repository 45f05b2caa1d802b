"""The analytic swing cone and the seeded data sets built on it.

The projection is checked against brute force: no valid orientation from a dense grid of
the valid set may be nearer to the input (geodesic angle) than the projection is.
"""

import functools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from jointlimit.geometry import quaternion as quat
from jointlimit.geometry.cone import TWIST_MODES, SwingCone, orthonormal_basis
from jointlimit.som.datasets import test_set, training_swings

SETTINGS = settings(max_examples=50, deadline=None)
BATCH_SHAPES = [(), (5,), (3, 2)]

HALF_ANGLES = [10.0, 45.0, 90.0, 135.0, 170.0, 180.0]
# +z (the default), -x (the other branch of orthonormal_basis) and two arbitrary axes.
AXES = [(0.0, 0.0, 1.0), (-1.0, 0.0, 0.0), (0.3, -0.8, 0.52), (1.0, 2.0, -0.5)]
CONES = [SwingCone(h, ax, mode) for h in HALF_ANGLES for ax in AXES for mode in TWIST_MODES]
# A smaller set for the brute-force check, whose grids are cached.
BRUTE_CONES = [
    SwingCone(h, ax, mode)
    for h, ax in [(10.0, AXES[2]), (45.0, AXES[0]), (90.0, AXES[3]), (150.0, AXES[1])]
    for mode in TWIST_MODES
]


try:  # tests/ on sys.path (pytest's default "prepend" import mode)
    from scipy_wxyz import rot_from_wxyz
except ImportError:  # tests/ imported as a package
    from tests.scipy_wxyz import rot_from_wxyz


# -- strategies -----------------------------------------------------------------------
batch_shapes = st.sampled_from(BATCH_SHAPES)
unit_floats = st.floats(-1.0, 1.0, allow_subnormal=False)


def _random_quats(draw, shape):
    raw = draw(hnp.arrays(np.float64, (*shape, 4), elements=unit_floats))
    n = np.linalg.norm(raw, axis=-1, keepdims=True)
    ok = n > 1e-3
    return np.where(ok, raw / np.where(ok, n, 1.0), np.array([-0.5, 0.5, -0.5, 0.5]))


def _angles(draw, shape, lo, hi):
    return draw(hnp.arrays(np.float64, shape, elements=st.floats(lo, hi, allow_subnormal=False)))


def _signs(draw, shape):
    return draw(hnp.arrays(np.float64, shape, elements=st.sampled_from([-1.0, 1.0])))


def _swing_twist_quats(draw, cone, shape, theta_lo, theta_hi, with_twist):
    """``± from_polar(theta, az) * twist(phi)``: both hemispheres, chosen swing angles."""
    theta = _angles(draw, shape, theta_lo, theta_hi)
    az = _angles(draw, shape, -np.pi, np.pi)
    q = cone.from_polar(theta, az)
    if with_twist:
        phi = _angles(draw, shape, -np.pi, np.pi)
        q = quat.multiply(
            q, quat.from_axis_angle(np.broadcast_to(cone.axis_array, (*shape, 3)), phi)
        )
    return q * _signs(draw, shape)[..., None]


@st.composite
def cone_and_quats(draw, cones=CONES):
    """A cone and a batch of unit quaternions: random, or built near the cone's edge."""
    cone = draw(st.sampled_from(cones))
    shape = draw(batch_shapes)
    kind = draw(st.sampled_from(["random", "near edge", "anywhere"]))
    if kind == "random":
        q = _random_quats(draw, shape)
    else:
        h = cone.half_angle
        lo, hi = (max(h - 0.05, 0.0), min(h + 0.05, np.pi)) if kind == "near edge" else (0, np.pi)
        q = _swing_twist_quats(draw, cone, shape, lo, hi, with_twist=draw(st.booleans()))
    return cone, q


@st.composite
def cone_and_valid_quats(draw, cones=CONES):
    """A cone and orientations inside it (twist only where the cone's twist is free)."""
    cone = draw(st.sampled_from(cones))
    shape = draw(batch_shapes)
    q = _swing_twist_quats(draw, cone, shape, 0.0, cone.half_angle, cone.twist == "free")
    return cone, q


def assert_unit(q, tol=1e-12):
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, rtol=0, atol=tol)


def swing_deg_independent(cone, q):
    """Limb swing angle in degrees, via SciPy's rotation of the axis."""
    a = cone.axis_array
    d = rot_from_wxyz(q).apply(a)
    ang = np.arctan2(np.linalg.norm(np.cross(a, d), axis=-1), d @ a)
    return np.rad2deg(ang).reshape(np.shape(q)[:-1])


# -- projection -----------------------------------------------------------------------
@SETTINGS
@given(cone_and_quats())
def test_project_is_unit_valid_and_in_the_input_hemisphere(cq):
    cone, q = cq
    p = cone.project(q)
    assert p.shape == q.shape
    assert_unit(p)
    assert np.all(np.sum(p * q, axis=-1) >= 0.0)
    assert np.all(cone.is_valid(p))
    assert np.all(cone.swing_excess_deg(p) <= 1e-9)


@SETTINGS
@given(cone_and_quats())
def test_project_is_idempotent(cq):
    cone, q = cq
    p = cone.project(q)
    assert np.array_equal(cone.project(p), p)


@SETTINGS
@given(cone_and_valid_quats())
def test_valid_input_is_returned_bit_for_bit(cq):
    cone, q = cq
    assert np.all(cone.is_valid(q))
    np.testing.assert_array_less(cone.violation(q), cone.tol_deg + 1e-12)
    assert np.array_equal(cone.project(q), q)
    assert np.array_equal(cone.correct(q), q)


@SETTINGS
@given(cone_and_quats())
def test_violation_is_the_distance_to_the_projection(cq):
    cone, q = cq
    viol = cone.violation(q)
    valid = cone.is_valid(q)
    np.testing.assert_array_equal(valid, viol <= cone.tol_deg)
    p = cone.project(q)
    dist = np.rad2deg(quat.geodesic_angle(q, p))
    np.testing.assert_allclose(dist[~valid], viol[~valid], rtol=0, atol=1e-9)
    # Valid inputs are returned as they are (up to rounding in geodesic_angle itself).
    np.testing.assert_allclose(dist[valid], 0.0, rtol=0, atol=1e-12)


@functools.cache
def brute_force_valid_set(cone: SwingCone) -> np.ndarray:
    """A dense grid of valid orientations: swings in the cone (boundary included), times
    twists about the axis where the twist is free."""
    h = cone.half_angle
    if cone.twist == "zero":
        theta, az = np.meshgrid(
            np.linspace(0.0, h, 120), np.linspace(-np.pi, np.pi, 360, endpoint=False)
        )
        return cone.from_polar(theta.ravel(), az.ravel())
    theta, az = np.meshgrid(np.linspace(0.0, h, 40), np.linspace(-np.pi, np.pi, 72, endpoint=False))
    swings = cone.from_polar(theta.ravel(), az.ravel())
    phi = np.linspace(-np.pi, np.pi, 72, endpoint=False)
    twists = quat.from_axis_angle(np.broadcast_to(cone.axis_array, (len(phi), 3)), phi)
    return quat.multiply(swings[:, None, :], twists[None, :, :]).reshape(-1, 4)


# Largest distance from any valid orientation to the nearest grid point (rad), loosely.
GRID_SPACING = {"zero": 0.05, "free": 0.15}


def check_against_brute_force(cone, q):
    grid = brute_force_valid_set(cone)
    assert np.all(cone.is_valid(grid))
    p = cone.project(q)
    for qi, pi in zip(q.reshape(-1, 4), p.reshape(-1, 4), strict=True):
        d_proj = quat.geodesic_angle(qi, pi)
        near = np.argpartition(-np.abs(grid @ qi), 16)[:16]
        d_best = np.min(quat.geodesic_angle(grid[near], qi))
        assert d_proj <= d_best + 1e-9, (cone, qi, d_proj, d_best)
        # The grid is dense: the brute-force optimum is close to the exact one.
        assert d_best - d_proj <= GRID_SPACING[cone.twist]


@SETTINGS
@given(cone_and_quats(BRUTE_CONES))
def test_project_is_nearest_hypothesis(cq):
    check_against_brute_force(*cq)


@pytest.mark.parametrize("cone", BRUTE_CONES, ids=repr)
def test_project_is_nearest_seeded(cone):
    rng = np.random.default_rng(7)
    q = quat.normalize(rng.normal(size=(60, 4)))
    check_against_brute_force(cone, q)


@SETTINGS
@given(cone_and_quats([c for c in CONES if c.twist == "free"]))
def test_free_violation_is_swing_excess_and_twist_is_kept(cq):
    cone, q = cq
    swing_deg = np.rad2deg(cone.swing_angle(q))
    invalid = ~cone.is_valid(q)
    viol = cone.violation(q)
    np.testing.assert_allclose(
        viol[invalid], swing_deg[invalid] - cone.half_angle_deg, rtol=0, atol=1e-8
    )
    np.testing.assert_allclose(viol, cone.swing_excess_deg(q), rtol=0, atol=1e-8)
    # The twist is kept where it is well defined (swing short of a half-turn).
    p = cone.project(q)
    _, twist_in = quat.swing_twist(q, cone.axis_array)
    _, twist_out = quat.swing_twist(p, cone.axis_array)
    defined = swing_deg < 179.0
    assert np.all(quat.geodesic_angle(twist_in, twist_out)[defined] <= 1e-9)
    # Clamped inputs land exactly on the cone's edge.
    np.testing.assert_allclose(
        np.rad2deg(cone.swing_angle(p))[invalid], cone.half_angle_deg, rtol=0, atol=1e-8
    )


@SETTINGS
@given(cone_and_quats([c for c in CONES if c.twist == "zero"]))
def test_zero_mode_output_has_no_twist_and_costs_at_least_free_mode(cq):
    cone, q = cq
    p = cone.project(q)
    _, twist = quat.swing_twist(p, cone.axis_array)
    defined = np.rad2deg(cone.swing_angle(p)) < 179.0
    # Valid inputs are kept and may carry a twist within tol_deg.
    assert np.all(quat.geodesic_angle(twist, quat.identity())[defined] <= 1e-7)
    free = SwingCone(cone.half_angle_deg, cone.axis, "free")
    assert np.all(cone.violation(q) >= free.violation(q) - 1e-9)


@pytest.mark.parametrize("cone", [c for c in CONES if c.half_angle_deg < 180.0], ids=repr)
def test_project_clamps_polar_angle_and_keeps_azimuth(cone):
    theta = np.deg2rad(
        np.array([cone.half_angle_deg + 1.0, 179.0, 0.5 * (cone.half_angle_deg + 180)])
    )
    az = np.array([0.3, -2.0, 3.0])
    phi = np.array([0.0, 1.2, -2.5]) if cone.twist == "free" else np.zeros(3)
    twist = quat.from_axis_angle(np.broadcast_to(cone.axis_array, (3, 3)), phi)
    q = quat.multiply(cone.from_polar(theta, az), twist)
    expected = quat.multiply(cone.from_polar(np.full(3, cone.half_angle), az), twist)
    p = cone.project(q)
    np.testing.assert_allclose(p, expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        cone.violation(q), np.rad2deg(theta) - cone.half_angle_deg, rtol=0, atol=1e-8
    )
    # In zero mode a twist is an extra violation (small near a half-turn swing, where the
    # twist is barely defined).
    if cone.twist == "zero":
        extra = quat.multiply(q, quat.from_axis_angle(cone.axis_array, 0.4))
        assert np.all(cone.violation(extra) > cone.violation(q) + 1e-3)


@pytest.mark.parametrize("axis", AXES)
def test_zero_mode_half_turn_twist_goes_to_a_valid_swing(axis):
    cone = SwingCone(45.0, axis, "zero")
    q = quat.from_axis_angle(cone.axis_array, np.pi)
    p = cone.project(q)
    assert cone.is_valid(p)
    # Every pure swing is a half-turn from it; so is the answer.
    np.testing.assert_allclose(quat.geodesic_angle(q, p), np.pi, rtol=0, atol=1e-12)
    np.testing.assert_allclose(cone.violation(q), 180.0, rtol=0, atol=1e-9)
    assert np.sum(p * q) >= 0.0


def test_free_mode_full_cone_accepts_everything():
    cone = SwingCone(180.0, AXES[2], "free")
    q = quat.normalize(np.random.default_rng(2).normal(size=(200, 4)))
    assert np.all(cone.is_valid(q))
    assert np.array_equal(cone.project(q), q)


def test_tolerance_decides_what_is_left_alone():
    cone = SwingCone(30.0, AXES[3], "free", tol_deg=0.5)
    az = np.array([1.0, 1.0])
    q = cone.from_polar(np.deg2rad(np.array([30.3, 30.7])), az)
    p = cone.project(q)
    assert np.array_equal(p[0], q[0])
    assert not np.array_equal(p[1], q[1])
    np.testing.assert_array_equal(cone.is_valid(q), [True, False])


def test_project_rejects_non_unit_input():
    with pytest.raises(ValueError, match="unit quaternions"):
        SwingCone().project(np.array([1.0, 1.0, 0.0, 0.0]))
    with pytest.raises(ValueError, match="NaN or infinite"):
        SwingCone().is_valid(np.array([np.nan, 0.0, 0.0, 1.0]))


# -- polar coordinates ----------------------------------------------------------------
@SETTINGS
@given(cone_and_quats())
def test_swing_excess_deg_matches_an_independent_swing_angle(cq):
    cone, q = cq
    swing = swing_deg_independent(cone, q)
    np.testing.assert_allclose(cone.swing_angle(q), np.deg2rad(swing), rtol=0, atol=1e-9)
    expected = np.maximum(swing - cone.half_angle_deg, 0.0)
    np.testing.assert_allclose(cone.swing_excess_deg(q), expected, rtol=0, atol=1e-7)
    assert np.all(cone.swing_excess_deg(q) >= 0.0)


@SETTINGS
@given(st.sampled_from(CONES), st.data())
def test_from_polar_gives_the_requested_swing_and_azimuth(cone, data):
    shape = data.draw(batch_shapes)
    theta = _angles(data.draw, shape, 1e-3, np.pi - 1e-3)
    az = _angles(data.draw, shape, -np.pi, np.pi)
    q = cone.from_polar(theta, az)
    assert q.shape == (*shape, 4)
    assert_unit(q)
    assert np.all(q[..., 0] >= 0.0)
    got_theta, got_az = cone.polar(q)
    np.testing.assert_allclose(got_theta, theta, rtol=0, atol=1e-9)
    # Azimuths agree modulo a full turn.
    np.testing.assert_allclose(np.cos(got_az - az), 1.0, rtol=0, atol=1e-12)
    # It is a pure swing: no twist, and the limb direction is where it should be.
    np.testing.assert_allclose(q[..., 1:] @ cone.axis_array, 0.0, rtol=0, atol=1e-12)
    e1, e2 = orthonormal_basis(cone.axis_array)
    want = np.cos(theta)[..., None] * cone.axis_array + np.sin(theta)[..., None] * (
        np.cos(az)[..., None] * e1 + np.sin(az)[..., None] * e2
    )
    np.testing.assert_allclose(cone.direction(q), want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        cone.swing_excess_deg(q),
        np.maximum(np.rad2deg(theta) - cone.half_angle_deg, 0.0),
        rtol=0,
        atol=1e-7,
    )


def test_from_polar_edge_angles_and_broadcasting():
    cone = SwingCone(60.0, AXES[2])
    np.testing.assert_allclose(cone.from_polar(0.0, 1.3), quat.identity(), atol=0)
    half = cone.from_polar(np.pi, 0.4)
    np.testing.assert_allclose(cone.direction(half), -cone.axis_array, atol=1e-12)
    # theta and azimuth broadcast together, either way round.
    az = np.linspace(-3.0, 3.0, 5)
    one_theta = cone.from_polar(0.5, az)
    assert one_theta.shape == (5, 4)
    np.testing.assert_allclose(cone.polar(one_theta)[0], 0.5, atol=1e-12)
    np.testing.assert_allclose(cone.polar(one_theta)[1], az, atol=1e-12)
    one_az = cone.from_polar(np.array([0.2, 0.9]), 1.0)
    assert one_az.shape == (2, 4)
    np.testing.assert_allclose(cone.polar(one_az)[1], 1.0, atol=1e-12)


@SETTINGS
@given(cone_and_quats(), st.floats(-np.pi, np.pi))
def test_polar_ignores_twist(cq, phi):
    cone, q = cq
    twisted = quat.multiply(q, quat.from_axis_angle(cone.axis_array, phi))
    theta, az = cone.polar(q)
    theta2, az2 = cone.polar(twisted)
    np.testing.assert_allclose(theta2, theta, rtol=0, atol=1e-9)
    ok = (theta > 1e-3) & (theta < np.pi - 1e-3)
    np.testing.assert_allclose(np.cos(az2 - az)[ok], 1.0, rtol=0, atol=1e-9)


@pytest.mark.parametrize("axis", AXES)
def test_orthonormal_basis_is_right_handed(axis):
    a = np.asarray(axis) / np.linalg.norm(axis)
    e1, e2 = orthonormal_basis(a)
    m = np.stack([e1, e2, a])
    np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(m), 1.0, atol=1e-12)


# -- construction ---------------------------------------------------------------------
def test_constructor_normalises_and_converts():
    cone = SwingCone(90, (0, 0, 2), "free")
    assert cone.axis == (0.0, 0.0, 1.0)
    assert isinstance(cone.half_angle_deg, float)
    np.testing.assert_allclose(cone.half_angle, np.pi / 2)
    assert SwingCone(180.0).half_angle_deg == 180.0
    assert SwingCone() == SwingCone(45.0, (0.0, 0.0, 1.0), "zero")


@pytest.mark.parametrize("half", [0.0, -10.0, 181.0, np.nan, np.inf])
def test_constructor_rejects_bad_half_angle(half):
    with pytest.raises(ValueError, match="half_angle_deg"):
        SwingCone(half)


@pytest.mark.parametrize("axis", [(0.0, 0.0, 0.0), (1.0, 0.0), (0.0, np.nan, 1.0), (np.inf, 0, 0)])
def test_constructor_rejects_bad_axis(axis):
    with pytest.raises(ValueError, match="axis"):
        SwingCone(45.0, axis)


@pytest.mark.parametrize("twist", ["locked", "Zero", "", None])
def test_constructor_rejects_bad_twist_mode(twist):
    with pytest.raises(ValueError, match="twist must be one of"):
        SwingCone(45.0, (0.0, 0.0, 1.0), twist)


@pytest.mark.parametrize("tol", [-1.0, np.nan])
def test_constructor_rejects_bad_tolerance(tol):
    with pytest.raises(ValueError, match="tol_deg"):
        SwingCone(tol_deg=tol)


# -- data sets ------------------------------------------------------------------------
DATA_CONES = [
    SwingCone(10.0, AXES[2], "zero"),
    SwingCone(45.0),
    SwingCone(90.0, AXES[1], "free"),
    SwingCone(135.0, AXES[3], "zero"),
    SwingCone(180.0, AXES[0], "free"),
]


@pytest.mark.parametrize("cone", DATA_CONES, ids=repr)
def test_training_swings_are_valid_unit_pure_swings(cone):
    x = training_swings(cone, 500, seed=3)
    assert x.shape == (500, 4)
    assert_unit(x)
    assert np.all(x[:, 0] >= 0.0)
    assert np.all(cone.is_valid(x))
    assert np.all(SwingCone(cone.half_angle_deg, cone.axis, "zero").is_valid(x))
    np.testing.assert_allclose(x[:, 1:] @ cone.axis_array, 0.0, atol=1e-12)
    assert training_swings(cone).shape == (1000, 4)


@pytest.mark.parametrize("cone", DATA_CONES[:2], ids=repr)
def test_training_swings_are_seeded(cone):
    a = training_swings(cone, 300, seed=11)
    assert np.array_equal(a, training_swings(cone, 300, seed=11))
    assert not np.array_equal(a, training_swings(cone, 300, seed=12))
    assert not np.array_equal(training_swings(cone, 300), a)


@pytest.mark.parametrize("cone", DATA_CONES, ids=repr)
def test_training_swings_are_uniform_by_solid_angle(cone):
    n = 20000
    theta, az = cone.polar(training_swings(cone, n, seed=5))
    c = np.cos(theta)
    ch = np.cos(cone.half_angle)
    # Uniform by solid angle means cos(theta) uniform on [cos h, 1]: equal-width bins
    # in cos(theta) hold equal shares. Tolerance: 5 binomial standard deviations.
    tol = 5.0 * np.sqrt(0.25 / n)
    assert abs(np.mean(c > 0.5 * (ch + 1.0)) - 0.5) <= tol
    edges = np.linspace(ch, 1.0, 5)
    shares = np.histogram(c, bins=edges)[0] / n
    np.testing.assert_allclose(shares, 0.25, rtol=0, atol=tol)
    # The azimuth is uniform too.
    assert abs(np.mean(az > 0.0) - 0.5) <= tol
    assert abs(np.mean(np.abs(az) < 0.5 * np.pi) - 0.5) <= tol


@pytest.mark.parametrize("cone", [c for c in DATA_CONES if c.half_angle_deg < 180], ids=repr)
@pytest.mark.parametrize("n", [7, 600])
def test_test_set_is_balanced_with_exact_targets(cone, n):
    ts = test_set(cone, n, seed=4)
    assert len(ts) == n
    assert ts.cone == cone
    assert ts.inputs.shape == ts.ideal.shape == (n, 4)
    assert ts.valid.dtype == bool
    assert_unit(ts.inputs)
    assert np.all(ts.inputs[:, 0] >= 0.0)
    assert np.count_nonzero(ts.valid) == n // 2
    assert np.all(ts.valid[: n // 2])
    np.testing.assert_array_equal(ts.valid, cone.is_valid(ts.inputs))
    assert np.array_equal(ts.ideal, cone.project(ts.inputs))
    assert np.array_equal(ts.ideal[ts.valid], ts.inputs[ts.valid])
    outside = ts.inputs[~ts.valid]
    assert np.all(cone.swing_excess_deg(outside) > 0.0)
    assert np.all(cone.violation(outside) > cone.tol_deg)
    assert np.all(cone.is_valid(ts.ideal))


def test_test_set_outside_half_is_uniform_by_solid_angle():
    cone = SwingCone(60.0, AXES[2])
    n = 40000
    ts = test_set(cone, n, seed=9)
    c = np.cos(cone.polar(ts.inputs[~ts.valid])[0])
    m = len(c)
    tol = 5.0 * np.sqrt(0.25 / m)
    assert np.all(c <= np.cos(cone.half_angle))
    assert abs(np.mean(c > 0.5 * (np.cos(cone.half_angle) - 1.0)) - 0.5) <= tol


def test_test_set_is_seeded_and_independent_of_training():
    cone = SwingCone(50.0, AXES[3])
    a = test_set(cone, 400, seed=2)
    assert np.array_equal(a.inputs, test_set(cone, 400, seed=2).inputs)
    assert not np.array_equal(a.inputs, test_set(cone, 400, seed=3).inputs)
    assert not np.array_equal(test_set(cone, 400).inputs[:200], training_swings(cone, 200))


@pytest.mark.parametrize("n", [0, -1, 2.5, True, False, "10", None])
def test_bad_counts_are_rejected(n):
    cone = SwingCone()
    with pytest.raises(ValueError, match="n must be a positive integer"):
        training_swings(cone, n)
    with pytest.raises(ValueError, match="n must be a positive integer"):
        test_set(cone, n)


def test_numpy_integer_counts_are_accepted():
    cone = SwingCone()
    assert training_swings(cone, np.int64(3)).shape == (3, 4)
    assert len(test_set(cone, np.int32(4))) == 4


@pytest.mark.parametrize("twist", ["zero", "free"])
@pytest.mark.parametrize("axis", [(0.0, 0.0, 1.0), (0.3, -0.5, 0.8), (-1.0, 0.0, 0.0)])
def test_single_quaternion_path_equals_batch_path(twist, axis):
    """One (4,) quaternion takes a scalar path for physics steps; it must agree."""
    cone = SwingCone(50.0, axis, twist)
    rng = np.random.default_rng(11)
    q = rng.normal(size=(3000, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    # add inputs right at the boundary and valid ones, which must come back unchanged
    q = np.concatenate([q, cone.project(q), cone.from_polar(rng.uniform(0, 0.8, 200), 0.3)])
    batch = cone.project(q)
    single = np.array([cone.project(x) for x in q])
    np.testing.assert_allclose(single, batch, atol=1e-12)
    unchanged = np.all(batch == q, axis=-1)
    assert np.array_equal(np.all(single == q, axis=-1), unchanged)
    with pytest.raises(ValueError, match="unit"):
        cone.project(np.array([1.0, 1.0, 0.0, 0.0]))
    with pytest.raises(ValueError, match="NaN"):
        cone.project(np.array([np.nan, 0.0, 0.0, 1.0]))


# --------------------------------------- one projection: the float form and the xp form
@pytest.mark.parametrize("cone", CONES, ids=str)
def test_float_projection_equals_array_projection(cone):
    """cone_project_floats (the per-step path and the numba kernels) against
    cone_nearest (arrays) on inputs inside, near and far outside, both signs."""
    from jointlimit.geometry.cone import cone_nearest, cone_project_floats

    rng = np.random.default_rng(12)
    n = 300
    theta = rng.uniform(0.0, np.pi, n)
    q = cone.from_polar(theta, rng.uniform(-np.pi, np.pi, n))
    tw = quat.from_axis_angle(np.broadcast_to(cone.axis_array, (n, 3)), rng.uniform(-3, 3, n))
    q = quat.multiply(q, tw) * rng.choice([-1.0, 1.0], size=(n, 1))
    h = cone.half_angle
    near = cone_nearest(q, cone.axis_array, cone.twist == "free", h)
    for qi, ni in zip(q, near, strict=True):
        moved, out = cone_project_floats(
            tuple(qi.tolist()),
            cone.axis,
            cone.twist == "free",
            h,
            np.cos(0.5 * h),
            np.sin(0.5 * h),
            cone.tol_deg,
        )
        if moved:
            np.testing.assert_allclose(out, ni, rtol=0, atol=1e-12)
        else:
            assert out == tuple(qi.tolist())
            assert np.degrees(quat.geodesic_angle(qi, ni)) <= cone.tol_deg + 1e-9


def test_cone_nearest_runs_on_jax_numpy():
    jnp = pytest.importorskip("jax.numpy")
    from jointlimit.geometry.cone import cone_nearest

    rng = np.random.default_rng(13)
    q = quat.normalize(rng.normal(size=(200, 4)))
    for cone in (SwingCone(30.0, (0.0, 0.6, 0.8), "free"), SwingCone(60.0)):
        args = (cone.axis_array, cone.twist == "free", cone.half_angle)
        got = np.asarray(cone_nearest(jnp.asarray(q, jnp.float32), *args, xp=jnp))
        np.testing.assert_allclose(got, cone_nearest(q, *args), atol=2e-5)


def test_an_overflowing_axis_is_scaled_not_lost():
    """(1e308, 1e308, 1e308) has no float norm; the cone and the swing-twist limit take
    its direction, and the recorded-map fit stores it unit length."""
    from jointlimit import SwingTwistLimit

    huge = (1e308, 1e308, 1e308)
    expected = np.ones(3) / np.sqrt(3.0)
    np.testing.assert_allclose(SwingCone(30.0, axis=huge).axis, expected, rtol=0, atol=1e-15)
    np.testing.assert_allclose(
        SwingTwistLimit((30.0, 20.0), (-10.0, 10.0), axis=huge).axis, expected, atol=1e-15
    )
    with pytest.raises(ValueError, match="non-zero"):
        SwingCone(30.0, axis=(0.0, 0.0, 0.0))
