"""Quaternion geometry checked against MuJoCo and SciPy, plus property tests.

References: ``mujoco.mju_mulQuat``, ``mju_rotVecQuat``, ``mju_axisAngle2Quat``,
``mju_quat2Vel`` and ``scipy.spatial.transform.Rotation`` / ``Slerp``. Every reference
call works on one quaternion at a time, so the batched library functions are compared
element by element over several batch shapes.
"""

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.spatial.transform import Rotation, Slerp

from jointlimit.geometry import quaternion as quat

SETTINGS = settings(max_examples=50, deadline=None)
BATCH_SHAPES = [(), (5,), (3, 2)]
TOL = 1e-12


# -- SciPy in MuJoCo's (w, x, y, z) order ----------------------------------------------
try:  # tests/ on sys.path (pytest's default "prepend" import mode)
    from scipy_wxyz import rot_from_wxyz, rot_to_wxyz
except ImportError:  # tests/ imported as a package
    from tests.scipy_wxyz import rot_from_wxyz, rot_to_wxyz


# -- strategies -----------------------------------------------------------------------
batch_shapes = st.sampled_from(BATCH_SHAPES)


def _unit_rows(raw: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Normalise the rows of ``raw``; rows too short to normalise become ``fallback``."""
    n = np.linalg.norm(raw, axis=-1, keepdims=True)
    ok = n > 1e-3
    return np.where(ok, raw / np.where(ok, n, 1.0), fallback)


@st.composite
def unit_quats(draw, shape=None):
    """Unit quaternions of a batch shape (drawn from BATCH_SHAPES unless given); both
    hemispheres, exact zeros in components (``w == 0`` included) are possible."""
    if shape is None:
        shape = draw(batch_shapes)
    raw = draw(
        hnp.arrays(np.float64, (*shape, 4), elements=st.floats(-1.0, 1.0, allow_subnormal=False))
    )
    return _unit_rows(raw, np.array([0.5, -0.5, 0.5, 0.5]))


@st.composite
def unit_vectors(draw, shape=()):
    raw = draw(
        hnp.arrays(np.float64, (*shape, 3), elements=st.floats(-1.0, 1.0, allow_subnormal=False))
    )
    return _unit_rows(raw, np.array([0.0, 0.6, -0.8]))


@st.composite
def quat_batch_pair(draw):
    shape = draw(batch_shapes)
    return draw(unit_quats(shape)), draw(unit_quats(shape))


def rows(x, width):
    """Flatten leading axes: ``(..., width) -> (N, width)``."""
    return np.asarray(x).reshape(-1, width)


def assert_unit(q, tol=1e-12):
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, rtol=0, atol=tol)


def assert_same_rotation(a, b, tol=1e-9):
    """``a`` and ``b`` are the same rotation: equal up to sign, element by element."""
    a = rows(a, 4)
    b = rows(b, 4)
    d = np.minimum(np.linalg.norm(a - b, axis=-1), np.linalg.norm(a + b, axis=-1))
    assert np.all(d <= tol), f"largest |a -/+ b| is {d.max():.3g}"


# -- against MuJoCo -------------------------------------------------------------------
@SETTINGS
@given(quat_batch_pair())
def test_multiply_matches_mujoco(pair):
    a, b = pair
    got = quat.multiply(a, b)
    assert got.shape == a.shape
    for qa, qb, g in zip(rows(a, 4), rows(b, 4), rows(got, 4), strict=True):
        ref = np.zeros(4)
        mujoco.mju_mulQuat(ref, qa, qb)
        np.testing.assert_allclose(g, ref, rtol=0, atol=TOL)


def test_multiply_broadcasts_one_against_many():
    rng = np.random.default_rng(3)
    a = quat.normalize(rng.normal(size=4))
    b = quat.normalize(rng.normal(size=(6, 4)))
    got = quat.multiply(a, b)
    assert got.shape == (6, 4)
    for qb, g in zip(b, got, strict=True):
        ref = np.zeros(4)
        mujoco.mju_mulQuat(ref, a, qb)
        np.testing.assert_allclose(g, ref, rtol=0, atol=TOL)


@SETTINGS
@given(st.data())
def test_rotate_matches_mujoco_and_scipy(data):
    shape = data.draw(batch_shapes)
    q = data.draw(unit_quats(shape))
    v = data.draw(
        hnp.arrays(np.float64, (*shape, 3), elements=st.floats(-10.0, 10.0, allow_subnormal=False))
    )
    got = quat.rotate(q, v)
    assert got.shape == v.shape
    for qq, vv, g in zip(rows(q, 4), rows(v, 3), rows(got, 3), strict=True):
        ref = np.zeros(3)
        mujoco.mju_rotVecQuat(ref, vv, qq)
        np.testing.assert_allclose(g, ref, rtol=0, atol=1e-11)
    np.testing.assert_allclose(
        rows(got, 3), rot_from_wxyz(rows(q, 4)).apply(rows(v, 3)), rtol=0, atol=1e-11
    )


def test_rotate_rejects_wrong_vector_shape():
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        quat.rotate(quat.identity(), np.zeros(4))


@SETTINGS
@given(st.data())
def test_from_axis_angle_matches_mujoco_and_scipy(data):
    shape = data.draw(batch_shapes)
    axis = data.draw(unit_vectors(shape))
    angle = data.draw(
        hnp.arrays(np.float64, shape, elements=st.floats(-7.0, 7.0, allow_subnormal=False))
    )
    got = quat.from_axis_angle(axis, angle)
    assert got.shape == (*shape, 4)
    assert_unit(got)
    for ax, an, g in zip(rows(axis, 3), np.ravel(angle), rows(got, 4), strict=True):
        ref = np.zeros(4)
        mujoco.mju_axisAngle2Quat(ref, ax, float(an))
        np.testing.assert_allclose(g, ref, rtol=0, atol=TOL)
    ref = rot_to_wxyz(Rotation.from_rotvec(rows(axis, 3) * np.ravel(angle)[:, None]))
    assert_same_rotation(got, ref)


def test_from_axis_angle_normalises_axis_and_broadcasts():
    axes = np.array([[0.0, 0.0, 2.0], [3.0, 4.0, 0.0], [-1.0, 1.0, 1.0]])
    # One angle for many axes, and many angles for one axis.
    many_axes = quat.from_axis_angle(axes, 0.7)
    assert many_axes.shape == (3, 4)
    many_angles = quat.from_axis_angle(axes[1], np.array([0.1, 0.2]))
    assert many_angles.shape == (2, 4)
    for ax, g in zip(axes, many_axes, strict=True):
        ref = np.zeros(4)
        mujoco.mju_axisAngle2Quat(ref, ax / np.linalg.norm(ax), 0.7)
        np.testing.assert_allclose(g, ref, rtol=0, atol=TOL)
    for an, g in zip([0.1, 0.2], many_angles, strict=True):
        ref = np.zeros(4)
        mujoco.mju_axisAngle2Quat(ref, axes[1] / 5.0, an)
        np.testing.assert_allclose(g, ref, rtol=0, atol=TOL)


@pytest.mark.parametrize(
    ("axis", "angle", "match"),
    [
        (np.zeros(3), 1.0, "non-zero"),
        (np.array([1.0, 0.0, np.nan]), 1.0, "finite"),
        (np.array([1.0, 0.0, 0.0]), np.inf, "finite"),
        (np.array([1.0, 0.0]), 1.0, r"\(\.\.\., 3\)"),
    ],
)
def test_from_axis_angle_errors(axis, angle, match):
    with pytest.raises(ValueError, match=match):
        quat.from_axis_angle(axis, angle)


@SETTINGS
@given(unit_quats())
def test_to_axis_angle_matches_mujoco_and_scipy(q):
    axis, angle = quat.to_axis_angle(q)
    assert axis.shape == q.shape[:-1] + (3,)
    assert angle.shape == q.shape[:-1]
    assert np.all((angle >= 0.0) & (angle <= np.pi))
    assert_unit(axis)
    rotvec = rows(axis, 3) * np.ravel(angle)[:, None]
    # At a half-turn the rotation vector's sign is arbitrary; compare as rotations there.
    for qq, rv, an in zip(rows(q, 4), rotvec, np.ravel(angle), strict=True):
        ref = np.zeros(3)
        mujoco.mju_quat2Vel(ref, qq, 1.0)
        if an < np.pi - 1e-6:
            np.testing.assert_allclose(rv, ref, rtol=0, atol=1e-9)
        else:
            np.testing.assert_allclose(np.abs(rv), np.abs(ref), rtol=0, atol=1e-9)
    np.testing.assert_allclose(
        np.ravel(angle), rot_from_wxyz(rows(q, 4)).magnitude(), rtol=0, atol=1e-9
    )
    # Rebuilding from axis and angle gives back the same rotation.
    assert_same_rotation(quat.from_axis_angle(axis, angle), q)


def test_to_axis_angle_of_identity_uses_x_axis():
    axis, angle = quat.to_axis_angle(quat.identity((2,)))
    np.testing.assert_array_equal(axis, [[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    np.testing.assert_array_equal(angle, [0.0, 0.0])


@SETTINGS
@given(unit_vectors(), st.floats(1e-6, np.pi - 1e-6))
def test_axis_angle_round_trip(axis, angle):
    axis2, angle2 = quat.to_axis_angle(quat.from_axis_angle(axis, angle))
    np.testing.assert_allclose(angle2, angle, rtol=0, atol=1e-9)
    np.testing.assert_allclose(axis2, axis, rtol=0, atol=1e-6)


# -- geodesic angle and slerp against SciPy -------------------------------------------
@SETTINGS
@given(quat_batch_pair())
def test_geodesic_angle_matches_scipy(pair):
    a, b = pair
    got = quat.geodesic_angle(a, b)
    assert got.shape == a.shape[:-1]
    ref = (rot_from_wxyz(rows(a, 4)).inv() * rot_from_wxyz(rows(b, 4))).magnitude()
    np.testing.assert_allclose(np.ravel(got), ref, rtol=0, atol=1e-9)
    assert np.all((got >= 0.0) & (got <= np.pi))


@SETTINGS
@given(unit_quats(), st.floats(0.01, 3.0), st.sampled_from([-1.0, 1.0]))
def test_geodesic_angle_is_accurate_for_tiny_angles(q, angle, sign):
    """A rotation by ``eps`` about any axis is ``|eps|`` away, also for ``eps ~ 1e-7``,
    where ``2 acos(|a . b|)`` would be off by about 10%."""
    eps = sign * angle * 1e-7
    r = quat.multiply(q, quat.from_axis_angle(np.array([0.3, -0.4, 0.5]), eps))
    np.testing.assert_allclose(quat.geodesic_angle(q, r), abs(eps), rtol=1e-6, atol=0)


@SETTINGS
@given(quat_batch_pair(), st.floats(0.0, 1.0))
def test_slerp_matches_scipy(pair, t):
    a, b = pair
    got = quat.slerp(a, b, t)
    assert got.shape == a.shape
    assert_unit(got)
    for qa, qb, g in zip(rows(a, 4), rows(b, 4), rows(got, 4), strict=True):
        # The shorter arc is ambiguous for rotations a half-turn apart.
        if quat.geodesic_angle(qa, qb) > np.pi - 1e-3:
            continue
        ref = rot_to_wxyz(Slerp([0.0, 1.0], rot_from_wxyz(np.stack([qa, qb])))([t]))[0]
        assert quat.geodesic_angle(g, ref) <= 1e-8


@SETTINGS
@given(quat_batch_pair(), st.floats(0.0, 1.0))
def test_slerp_moves_at_constant_speed(pair, t):
    a, b = pair
    got = quat.slerp(a, b, t)
    total = quat.geodesic_angle(a, b)
    np.testing.assert_allclose(quat.geodesic_angle(a, got), t * total, rtol=0, atol=1e-7)
    np.testing.assert_allclose(quat.geodesic_angle(got, b), (1 - t) * total, rtol=0, atol=1e-7)


@SETTINGS
@given(quat_batch_pair())
def test_slerp_endpoints(pair):
    a, b = pair
    np.testing.assert_allclose(quat.slerp(a, b, 0.0), a, rtol=0, atol=1e-12)
    end = quat.slerp(a, b, 1.0)
    # b itself, flipped into a's hemisphere (the shorter arc).
    np.testing.assert_allclose(end, quat.same_hemisphere(b, a), rtol=0, atol=1e-12)
    assert np.all(np.sum(end * a, axis=-1) >= 0.0)


def test_slerp_broadcasts_t_over_one_pair():
    a = quat.identity()
    b = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), 1.0)
    t = np.linspace(0.0, 1.0, 7)
    got = quat.slerp(a, b, t)
    assert got.shape == (7, 4)
    np.testing.assert_allclose(got, quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), t), atol=1e-12)


def test_slerp_of_nearly_equal_inputs_is_unit_and_between():
    a = quat.normalize([0.3, 0.1, -0.7, 0.2])
    b = quat.normalize(a + np.array([0.0, 1e-12, 0.0, 0.0]))
    mid = quat.slerp(a, -b, 0.5)
    assert_unit(mid)
    assert np.all(np.isfinite(mid))
    assert quat.geodesic_angle(mid, a) <= 1e-11


# -- unit outputs ---------------------------------------------------------------------
@SETTINGS
@given(
    batch_shapes.flatmap(
        lambda s: hnp.arrays(
            np.float64, (*s, 4), elements=st.floats(-1e3, 1e3, allow_subnormal=False)
        )
    )
)
def test_normalize_gives_unit_quaternions_along_the_input(raw):
    tiny = np.linalg.norm(raw, axis=-1, keepdims=True) <= 1e-6
    raw = np.where(tiny, np.array([1.0, -2.0, 3.0, 4.0]), raw)
    q = quat.normalize(raw)
    assert q.shape == raw.shape
    assert_unit(q)
    # Same direction: a positive multiple of the input.
    np.testing.assert_allclose(
        np.sum(q * raw, axis=-1), np.linalg.norm(raw, axis=-1), rtol=1e-12, atol=0
    )


@SETTINGS
@given(quat_batch_pair())
def test_multiply_of_unit_quaternions_is_unit(pair):
    assert_unit(quat.multiply(*pair))


@SETTINGS
@given(unit_quats())
def test_conjugate_is_the_inverse(q):
    np.testing.assert_allclose(
        quat.multiply(q, quat.conjugate(q)), quat.identity(q.shape[:-1]), rtol=0, atol=1e-12
    )


# -- sign invariance ------------------------------------------------------------------
@SETTINGS
@given(quat_batch_pair())
def test_geodesic_angle_is_sign_invariant(pair):
    a, b = pair
    ref = quat.geodesic_angle(a, b)
    for x, y in [(-a, b), (a, -b), (-a, -b)]:
        np.testing.assert_allclose(quat.geodesic_angle(x, y), ref, rtol=0, atol=1e-15)
    np.testing.assert_allclose(quat.geodesic_angle(a, -a), 0.0, rtol=0, atol=1e-15)
    np.testing.assert_allclose(quat.geodesic_angle(a, b), quat.geodesic_angle(b, a), atol=1e-15)


@SETTINGS
@given(unit_quats())
def test_to_axis_angle_is_sign_invariant(q):
    axis_p, angle_p = quat.to_axis_angle(q)
    axis_n, angle_n = quat.to_axis_angle(-q)
    np.testing.assert_allclose(angle_n, angle_p, rtol=0, atol=1e-15)
    np.testing.assert_allclose(axis_n, axis_p, rtol=0, atol=1e-15)


@SETTINGS
@given(unit_quats(), unit_vectors())
def test_swing_twist_is_sign_invariant(q, axis):
    s_p, t_p = quat.swing_twist(q, axis)
    s_n, t_n = quat.swing_twist(-q, axis)
    np.testing.assert_allclose(s_n, s_p, rtol=0, atol=1e-15)
    np.testing.assert_allclose(t_n, t_p, rtol=0, atol=1e-15)


# -- swing-twist ----------------------------------------------------------------------
AXES = [np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]), np.array([0.0, -1.0, 0.0])]
axes_any = st.one_of(st.sampled_from(AXES), unit_vectors())


@SETTINGS
@given(unit_quats(), axes_any)
def test_swing_twist_recomposes(q, axis):
    swing, twist = quat.swing_twist(q, axis)
    assert swing.shape == q.shape
    assert twist.shape == q.shape
    assert_unit(swing)
    assert_unit(twist)
    assert np.all(swing[..., 0] >= 0.0)
    assert np.all(twist[..., 0] >= 0.0)
    assert_same_rotation(quat.multiply(swing, twist), q, tol=1e-12)


@SETTINGS
@given(unit_quats(), axes_any)
def test_twist_is_a_rotation_about_the_axis(q, axis):
    _, twist = quat.swing_twist(q, axis)
    # The vector part is parallel to the axis ...
    v = twist[..., 1:]
    perp = v - (v @ axis)[..., None] * axis
    np.testing.assert_allclose(perp, 0.0, rtol=0, atol=1e-12)
    # ... so the twist leaves the axis where it is.
    np.testing.assert_allclose(
        quat.rotate(twist, np.broadcast_to(axis, v.shape)),
        np.broadcast_to(axis, v.shape),
        atol=1e-12,
    )


@SETTINGS
@given(unit_quats(), axes_any)
def test_swing_axis_is_perpendicular_to_the_axis(q, axis):
    swing, _ = quat.swing_twist(q, axis)
    np.testing.assert_allclose(swing[..., 1:] @ axis, 0.0, rtol=0, atol=1e-12)
    # The swing carries the axis where q does (the twist does not move it).
    a = np.broadcast_to(axis, q.shape[:-1] + (3,))
    np.testing.assert_allclose(quat.rotate(swing, a), quat.rotate(q, a), rtol=0, atol=1e-12)


@SETTINGS
@given(unit_vectors(), st.floats(-3.0, 3.0), st.floats(0.0, 2 * np.pi), st.floats(-3.0, 3.0))
def test_swing_twist_recovers_known_parts(axis, swing_angle, swing_dir, twist_angle):
    """Build ``q = swing * twist`` from parts about a random axis and split it again."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(helper, axis)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    n = np.cos(swing_dir) * e1 + np.sin(swing_dir) * e2
    swing = quat.from_axis_angle(n, swing_angle)
    twist = quat.from_axis_angle(axis, twist_angle)
    q = quat.multiply(swing, twist)
    s, t = quat.swing_twist(q, axis)
    assert_same_rotation(s, swing, tol=1e-9)
    assert_same_rotation(t, twist, tol=1e-9)


def test_swing_twist_half_turn_swing_has_identity_twist():
    q = quat.from_axis_angle(np.array([1.0, 0.0, 0.0]), np.pi)
    swing, twist = quat.swing_twist(q, np.array([0.0, 0.0, 1.0]))
    np.testing.assert_array_equal(twist, quat.identity())
    assert_same_rotation(swing, q, tol=1e-15)


@pytest.mark.parametrize("axis", [np.array([0.0, 0.0, 2.0]), np.array([0.0, 1.0]), np.zeros(3)])
def test_swing_twist_rejects_bad_axis(axis):
    with pytest.raises(ValueError, match="unit 3-vector"):
        quat.swing_twist(quat.identity(), axis)


# -- canonical and same_hemisphere ----------------------------------------------------
@SETTINGS
@given(unit_quats())
def test_canonical_has_nonnegative_w_and_same_rotation(q):
    c = quat.canonical(q)
    assert c.shape == q.shape
    assert np.all(c[..., 0] >= 0.0)
    # Exactly q or -q, element by element.
    is_q = np.all(c == q, axis=-1)
    is_neg = np.all(c == -q, axis=-1)
    assert np.all(is_q | is_neg)
    np.testing.assert_allclose(quat.geodesic_angle(c, q), 0.0, rtol=0, atol=1e-15)
    # A function of the rotation alone.
    np.testing.assert_array_equal(quat.canonical(-q), c)


def test_canonical_breaks_w_zero_ties_on_the_first_nonzero_component():
    q = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -0.6, 0.8], [0.0, 0.0, 0.0, -1.0]])
    c = quat.canonical(q)
    np.testing.assert_array_equal(c, -q)
    np.testing.assert_array_equal(quat.canonical(-q), c)


@SETTINGS
@given(quat_batch_pair())
def test_same_hemisphere(pair):
    q, ref = pair
    out = quat.same_hemisphere(q, ref)
    assert np.all(np.sum(out * ref, axis=-1) >= 0.0)
    assert np.all(np.all(out == q, axis=-1) | np.all(out == -q, axis=-1))


def test_identity_shape():
    i = quat.identity((3, 2))
    assert i.shape == (3, 2, 4)
    np.testing.assert_array_equal(i[..., 0], 1.0)
    np.testing.assert_array_equal(i[..., 1:], 0.0)


# -- input checking -------------------------------------------------------------------
def test_normalize_rejects_zero_quaternion():
    with pytest.raises(ValueError, match="zero quaternion"):
        quat.normalize(np.zeros(4))
    with pytest.raises(ValueError, match="zero quaternion"):
        quat.normalize(np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]]))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_normalize_rejects_non_finite(bad):
    q = np.array([[1.0, 0.0, 0.0, 0.0], [0.5, bad, 0.5, 0.5]])
    with pytest.raises(ValueError, match="NaN or infinite"):
        quat.normalize(q)


@pytest.mark.parametrize("shape", [(3,), (5,), (2, 3), (2, 5), ()])
def test_normalize_rejects_wrong_trailing_shape(shape):
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 4\)"):
        quat.normalize(np.ones(shape))


def test_as_quat_rejects_non_numbers():
    with pytest.raises(ValueError, match="real numbers; got string values"):
        quat.as_quat(["a", "b", "c", "d"])
    with pytest.raises(ValueError, match="NaN or infinite"):  # (None is read as NaN)
        quat.as_quat(np.array([None, 1.0, 2.0, 3.0], dtype=object))


_NOT_REAL = [
    # (a bad value at every place that one of the calls reads)
    np.array([1 + 1j, 1j, 1j, 1j]),  # float64 would drop the imaginary parts
    np.array(["1.0", "1", "0", "0"]),  # float64 would read the strings
    np.array([b"1", b"1", b"0", b"0"]),
    np.array([1.0 + 1j, 1j, 0, 1j], dtype=object),
    np.array(["1", "1", 0.0, "1"], dtype=object),
]


@pytest.mark.parametrize("bad", _NOT_REAL, ids=lambda a: str(a.dtype))
@pytest.mark.parametrize(
    "call",
    [
        quat.as_quat,
        quat.normalize,
        quat.canonical,
        quat.conjugate,
        lambda q: quat.multiply(q, [1.0, 0, 0, 0]),
        lambda q: quat.multiply([1.0, 0, 0, 0], q),
        lambda q: quat.cross(q[1:], [0.0, 1.0, 0.0]),
        lambda q: quat.unit_vector(q[1:]),
        lambda q: quat.from_axis_angle(q[1:], 1.0),
        lambda q: quat.from_axis_angle([1.0, 0.0, 0.0], q[0]),
        lambda q: quat.rotate([1.0, 0, 0, 0], q[1:]),
        lambda q: quat.slerp(q, [1.0, 0, 0, 0], 0.5),
    ],
)
def test_values_that_are_not_real_numbers_are_refused(bad, call):
    """Complex, string and byte values (bare or inside an object array) are one
    GeometryError, never converted in silence nor left to a ComplexWarning."""
    with pytest.raises(quat.GeometryError, match="must hold real numbers; got"):
        call(bad)


def test_from_axis_angle_normalises_an_axis_whose_plain_norm_overflows():
    for axis in ([1e200, 0.0, 0.0], [1e308, -1e308, 0.0], [1e154, 1e154, 1e154]):
        u = np.asarray(axis) / np.max(np.abs(axis))
        want = quat.from_axis_angle(u, 1.0)
        np.testing.assert_allclose(quat.from_axis_angle(axis, 1.0), want, rtol=0, atol=1e-15)
    with pytest.raises(quat.GeometryError, match="axis must be non-zero"):
        quat.from_axis_angle([1e-200, 0.0, 0.0], 1.0)


@pytest.mark.parametrize(
    ("q", "words"),
    [
        ([2.0, 0.0, 0.0, 0.0], r"\| \|q\| - 1 \| up to 1"),
        ([0.0, 0.0, 0.0, 0.0], "is zero, which is no rotation"),
        ([np.nan, 0.0, 0.0, 1.0], "NaN or infinite"),
        ([1e300, 1e300, 0.0, 0.0], r"up to 1.41e\+300"),
    ],
)
def test_rotate_refuses_what_is_no_unit_quaternion(q, words):
    """The formula of a longer quaternion scales the vector by ``|q|^2``: no rotation."""
    with pytest.raises(quat.GeometryError, match=words):
        quat.rotate(np.asarray(q), [1.0, 0.0, 0.0])


_ANGLE_AND_SLERP = [
    lambda q: quat.geodesic_angle(q, [1.0, 0, 0, 0]),
    lambda q: quat.geodesic_angle([1.0, 0, 0, 0], q),
    lambda q: quat.slerp(q, [1.0, 0, 0, 0], 0.5),
    lambda q: quat.slerp([1.0, 0, 0, 0], q, 0.5),
]


@pytest.mark.parametrize("call", _ANGLE_AND_SLERP)
@pytest.mark.parametrize(
    ("q", "words"),
    [([0.0, 0.0, 0.0, 0.0], "zero quaternion, which is no rotation"), ([np.nan, 0, 0, 1], "NaN")],
)
def test_geodesic_angle_and_slerp_refuse_what_is_no_rotation(call, q, words):
    """A zero quaternion once gave the angle 0 (atan2(0, 0)) and slerp a NaN."""
    with pytest.raises(quat.GeometryError, match=words):
        call(np.asarray(q))


@pytest.mark.parametrize("scale", [2.0, 1e-3, 1e300, -7.0])
def test_geodesic_angle_and_slerp_take_a_longer_quaternion_as_its_rotation(scale):
    """A float32 map's weights are unit to about 1e-3 only: they stand for the rotations
    they scale to, as SciPy's Rotation takes them."""
    a, b = Rotation.random(50, random_state=3), Rotation.random(50, random_state=4)
    qa, qb = rot_to_wxyz(a), rot_to_wxyz(b)
    want = (a.inv() * b).magnitude()
    np.testing.assert_allclose(quat.geodesic_angle(qa * scale, qb), want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(quat.geodesic_angle(qa, qb * scale), want, rtol=0, atol=1e-12)
    mid = quat.slerp(qa * scale, qb, 0.3)
    assert quat.geodesic_angle(mid, quat.slerp(qa, qb, 0.3)).max() <= 1e-12
    np.testing.assert_allclose(np.linalg.norm(mid, axis=-1), 1.0, rtol=0, atol=1e-15)


def test_as_unit_quick_test_agrees_with_the_exact_one_at_the_tolerance():
    """Around ``1 +- UNIT_TOL`` the one-pass test of ``|q|^2`` never passes what the exact
    test of ``| |q| - 1 |`` refuses (brute force over norms packed about both edges)."""
    tol = quat.UNIT_TOL
    for edge in (1.0 - tol, 1.0 + tol):
        norms = edge + np.linspace(-4e-15, 4e-15, 801)
        q = np.zeros((norms.size, 4))
        q[:, 0] = norms
        q[:, 1:] = np.random.default_rng(0).normal(size=(norms.size, 3)) * 1e-9  # (not only w)
        exact = np.abs(np.linalg.norm(q, axis=-1) - 1.0) <= tol
        # one row, a few rows (the Python-float paths) and all 801 (the reductions)
        batches = [[k] for k in range(norms.size)] + [list(range(k, k + 3)) for k in range(799)]
        for rows_ in [*batches, list(range(norms.size))]:
            try:
                quat.as_unit(q[rows_] if len(rows_) > 1 else q[rows_[0]])
                passed = True
            except quat.GeometryError:
                passed = False
            assert passed == bool(np.all(exact[rows_])), rows_[:3]


def test_as_quat_names_the_argument():
    with pytest.raises(ValueError, match="^target must"):
        quat.as_quat(np.ones(3), name="target")


def test_as_unit_rejects_non_unit():
    q = np.array([[1.0, 0.0, 0.0, 0.0], [1.0, 1.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="unit quaternions"):
        quat.as_unit(q)


def test_as_unit_accepts_within_tolerance_and_rejects_beyond():
    q = np.array([1.0 + 0.5 * quat.UNIT_TOL, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(quat.as_unit(q), q)
    with pytest.raises(ValueError, match="unit quaternions"):
        quat.as_unit(np.array([1.0 + 2 * quat.UNIT_TOL, 0.0, 0.0, 0.0]))


@pytest.mark.parametrize(
    ("q", "match"),
    [
        (np.array([np.nan, 0.0, 0.0, 1.0]), "NaN or infinite"),
        (np.ones(3), r"shape \(\.\.\., 4\)"),
        (np.array([2.0, 0.0, 0.0, 0.0]), "unit quaternions"),
    ],
)
def test_functions_needing_unit_input_check_it(q, match):
    with pytest.raises(ValueError, match=match):
        quat.to_axis_angle(q)
    with pytest.raises(ValueError, match=match):
        quat.swing_twist(q, np.array([0.0, 0.0, 1.0]))


def test_swing_twist_floats_equals_swing_twist():
    """The plain-float path of a physics step uses the same conventions."""
    rng = np.random.default_rng(4)
    q = quat.normalize(rng.normal(size=(500, 4)))
    q[:5, 0] = 0.0  # w = 0 edge cases
    q = quat.normalize(q)
    for axis in (np.array([0.0, 0.0, 1.0]), np.array([0.48, -0.6, 0.64])):
        swing, twist = quat.swing_twist(q, axis)
        pairs = [quat.swing_twist_floats(x.tolist(), tuple(axis)) for x in q]
        np.testing.assert_allclose(np.array([p[0] for p in pairs]), swing, atol=1e-14)
        np.testing.assert_allclose(np.array([p[1] for p in pairs]), twist, atol=1e-14)


def test_float_helpers_equal_array_versions():
    rng = np.random.default_rng(5)
    a, b = quat.normalize(rng.normal(size=(2, 200, 4)))
    v = rng.normal(size=(200, 3))
    np.testing.assert_allclose(
        np.array([quat.mul_floats(x.tolist(), y.tolist()) for x, y in zip(a, b, strict=True)]),
        quat.multiply(a, b),
        atol=1e-15,
    )
    np.testing.assert_allclose(
        np.array([quat.rotate_floats(x.tolist(), u.tolist()) for x, u in zip(a, v, strict=True)]),
        quat.rotate(a, v),
        atol=1e-14,
    )
    np.testing.assert_allclose(quat.cross(v[:-1], v[1:]), np.cross(v[:-1], v[1:]), atol=1e-15)


# ------------------------------------------------- the sign rule and the xp array bodies
def test_flips_floats_is_the_sign_rule_of_canonical():
    """Edge cases where w (and x, y) are zero, both zero signs, and random quaternions."""
    rng = np.random.default_rng(6)
    cases = [
        (0.0, 0.0, 0.0, -1.0),
        (0.0, 0.0, -0.0, 1.0),
        (-0.0, 0.0, -1.0, 0.0),
        (0.0, -0.5, 0.5, 0.0),
        (0.0, 0.0, 0.0, 0.0),
        (-0.0, -0.0, -0.0, -0.0),
        (-1.0, 0.0, 0.0, 0.0),
    ] + [tuple(x) for x in rng.normal(size=(200, 4)).tolist()]
    for q in cases:
        want = quat.canonical(np.array(q))
        assert quat.flips_floats(q) == bool(np.any(want != np.array(q)))
        np.testing.assert_array_equal(np.array(quat.canonical_floats(q)), want)


def test_array_bodies_on_jax_numpy_match_numpy():
    """The xp bodies are the same formulas on jax.numpy (float32 here)."""
    jnp = pytest.importorskip("jax.numpy")
    rng = np.random.default_rng(7)
    a, b = quat.normalize(rng.normal(size=(2, 100, 4)))
    a[:5, 0] = 0.0
    a = quat.normalize(a)
    v = rng.normal(size=(100, 3))
    axis = np.array([0.48, -0.6, 0.64])
    aj, bj, vj = (jnp.asarray(x, jnp.float32) for x in (a, b, v))
    for got, want in [
        (quat.canonical(aj, xp=jnp), quat.canonical(a)),
        (quat.same_hemisphere(aj, bj, xp=jnp), quat.same_hemisphere(a, b)),
        (quat.multiply(aj, bj, xp=jnp), quat.multiply(a, b)),
        (quat.conjugate(aj, xp=jnp), quat.conjugate(a)),
        (quat.cross(vj, vj[::-1], xp=jnp), np.cross(v, v[::-1])),
        (quat.rotate(aj, vj, xp=jnp), quat.rotate(a, v)),
        (quat.swing_twist(aj, axis, xp=jnp)[0], quat.swing_twist(a, axis)[0]),
        (quat.swing_twist(aj, axis, xp=jnp)[1], quat.swing_twist(a, axis)[1]),
    ]:
        np.testing.assert_allclose(np.asarray(got), want, atol=2e-5)


def test_a_zero_quaternion_is_not_unit():
    """The overflow-safe norm gives NaN for an all-zero row; as_unit must refuse it."""
    with pytest.raises(ValueError, match="unit quaternions"):
        quat.as_unit(np.zeros(4))
    with pytest.raises(ValueError, match="1 is zero"):
        quat.as_unit([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]])


def test_as_quat_refuses_complex_input():
    """A complex array is refused, not cast to float64 with its imaginary parts dropped."""
    with pytest.raises(quat.GeometryError, match="complex"):
        quat.as_quat(np.array([[1.0 + 1e-3j, 0, 0, 0]]))
    with pytest.raises(quat.GeometryError, match="complex"):
        quat.as_unit([[1j, 0, 0, 0]], name="data")


def test_as_unit_names_a_zero_quaternion_as_such():
    with pytest.raises(quat.GeometryError, match="2 are zero, which is no rotation"):
        quat.as_unit(np.array([[0.0, 0, 0, 0], [1.0, 0, 0, 0], [0.0, 0, 0, 0]]))
    with pytest.raises(quat.GeometryError, match=r"up to 1 \(tolerance"):
        quat.as_unit(np.array([2.0, 0, 0, 0]))


@pytest.mark.parametrize(
    ("fn", "args"),
    [
        (quat.canonical, (None,)),
        (quat.canonical, (np.float64(1.0),)),
        (quat.conjugate, (np.zeros((3, 3)),)),  # returned (3, 3) in silence
        (quat.multiply, (np.float64(1.0), [1.0, 0.0, 0.0, 0.0])),
        (quat.multiply, ([1.0, 0.0, 0.0, 0.0], np.zeros((2, 3)))),
        (quat.geodesic_angle, ([[1.0, 0.0, 0.0, 0.0], [1.0, 0.0]], [1.0, 0.0, 0.0, 0.0])),
        (quat.rotate, ("ab", [1.0, 0.0, 0.0])),
        (quat.same_hemisphere, (np.zeros(3), [1.0, 0.0, 0.0, 0.0])),
    ],
)
def test_helpers_refuse_what_is_not_quaternions(fn, args):
    """0-d values, None, ragged lists and (..., 3) arrays gave IndexError or NumPy's
    ValueError, or a wrong-shaped answer."""
    match = r"must (have shape|be an array of numbers|hold real numbers)"
    with pytest.raises(quat.GeometryError, match=match):
        fn(*args)
