"""Joint frames (jointlimit.geometry.frames) against SciPy's rotations and brute force."""

from __future__ import annotations

import numpy as np
import pytest

from jointlimit.geometry import frames
from jointlimit.geometry import quaternion as quat
from jointlimit.geometry.frames import JointFrame, shortest_arc

try:  # tests/ on sys.path (pytest's default "prepend" import mode)
    from scipy_wxyz import rot_from_wxyz, rot_to_wxyz
except ImportError:  # tests/ imported as a package
    from tests.scipy_wxyz import rot_from_wxyz, rot_to_wxyz

RNG_SEED = 20


def _unit(rng, n, d):
    v = rng.normal(size=(n, d))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _frames(rng, n):
    """Random frames, the identity frame and opposite-axes frames among them."""
    out = [
        JointFrame(np.array([0.0, 0.0, 1.0])),
        JointFrame(np.array([0.0, 0.0, 1.0]), limiter_axis=np.array([0.0, 0.0, -1.0])),
        JointFrame(np.array([1.0, 0.0, 0.0]), limiter_axis=np.array([-1.0, 0.0, 0.0])),
    ]
    for la, lim, neutral in zip(_unit(rng, n, 3), _unit(rng, n, 3), _unit(rng, n, 4), strict=True):
        out.append(JointFrame(la, neutral, lim))
    return out


# ------------------------------------------------------------------------ shortest arc
@pytest.mark.parametrize("seed", range(3))
def test_shortest_arc_maps_a_to_b_with_the_smallest_angle(seed):
    rng = np.random.default_rng(seed)
    for a, b in zip(_unit(rng, 50, 3), _unit(rng, 50, 3), strict=True):
        q = shortest_arc(a, b)
        np.testing.assert_allclose(np.linalg.norm(q), 1.0, atol=1e-15)
        np.testing.assert_allclose(rot_from_wxyz(q).apply(a), b, atol=1e-12)
        # the smallest rotation taking a to b turns by the angle between them
        angle = rot_from_wxyz(q).magnitude()
        np.testing.assert_allclose(angle, np.arccos(np.clip(a @ b, -1, 1)), atol=1e-7)
        # and about an axis perpendicular to both
        axis = rot_from_wxyz(q).as_rotvec()
        np.testing.assert_allclose([axis @ a, axis @ b], 0.0, atol=1e-12)


def test_shortest_arc_equal_and_opposite_directions():
    a = np.array([0.0, 0.6, 0.8])
    np.testing.assert_array_equal(shortest_arc(a, a), quat.identity())
    q = shortest_arc(a, -a)
    np.testing.assert_allclose(rot_from_wxyz(q).apply(a), -a, atol=1e-12)
    np.testing.assert_allclose(rot_from_wxyz(q).magnitude(), np.pi, atol=1e-12)
    # unnormalised inputs are normalised
    np.testing.assert_allclose(shortest_arc(3 * a, [0, 0, 2.0]), shortest_arc(a, [0, 0, 1.0]))


@pytest.mark.parametrize("bad", [[0.0, 0.0, 0.0], [1.0, np.nan, 0.0], [1.0, 0.0], "xyz"])
def test_shortest_arc_rejects_bad_vectors(bad):
    with pytest.raises(ValueError, match="finite non-zero 3-vector"):
        shortest_arc(bad, [0.0, 0.0, 1.0])


# ---------------------------------------------------------------------------- the frame
def test_frame_maps_against_scipy():
    """q_map = P* q A with P = N A, A the shortest arc from the limiter axis to the limb."""
    rng = np.random.default_rng(RNG_SEED)
    q = _unit(rng, 200, 4)
    for f in _frames(rng, 10):
        a = rot_from_wxyz(shortest_arc(f.limiter_axis, f.limb_axis))
        p = rot_from_wxyz(f.neutral) * a
        want = rot_to_wxyz(p.inv() * rot_from_wxyz(q) * a)
        got = f.to_map(q)
        np.testing.assert_allclose(quat.geodesic_angle(got, want), 0.0, atol=1e-7)
        np.testing.assert_allclose(f.from_map(got), q, atol=1e-14)


def test_frame_carries_swing_and_twist_over():
    """The limb's swing from its neutral direction is the map's swing from the limiter
    axis, and twist about the limb is twist about the limiter axis."""
    rng = np.random.default_rng(RNG_SEED + 1)
    q = _unit(rng, 300, 4)
    for f in _frames(rng, 8):
        qm = f.to_map(q)
        d_map = quat.rotate(qm, np.broadcast_to(f.limiter_axis, (len(q), 3)))
        swing_map = np.degrees(np.arccos(np.clip(d_map @ f.limiter_axis, -1, 1)))
        np.testing.assert_allclose(f.swing_deg(q), swing_map, atol=1e-6)
        # the same twist angle: q relative to the neutral vs q_map relative to identity
        _, tw_map = quat.swing_twist(qm, f.limiter_axis)
        rel = quat.multiply(quat.conjugate(f.neutral), q)
        _, tw_joint = quat.swing_twist(quat.normalize(rel), f.limb_axis)
        np.testing.assert_allclose(
            quat.to_axis_angle(tw_map)[1], quat.to_axis_angle(tw_joint)[1], atol=1e-6
        )


def test_frame_float_paths_equal_array_paths():
    rng = np.random.default_rng(RNG_SEED + 2)
    q = _unit(rng, 100, 4)
    w = rng.normal(size=(100, 3)) * 3.0
    for f in _frames(rng, 6):
        one = np.array([f.to_map_one(tuple(x)) for x in q.tolist()])
        np.testing.assert_allclose(one, f.to_map(q), rtol=0, atol=1e-15)
        back = np.array([f.from_map_one(tuple(x)) for x in one.tolist()])
        np.testing.assert_allclose(back, f.from_map(one), rtol=0, atol=1e-15)
        for holds in (False, True):
            batch = f.clip_velocity(q, w, holds)
            each = np.array(
                [f.clip_velocity_one(tuple(x), tuple(v), holds) for x, v in zip(q, w, strict=True)]
            )
            np.testing.assert_allclose(each, batch, rtol=0, atol=1e-12)


def test_identity_frame_passes_inputs_through():
    f = JointFrame([0.0, 0.0, 2.0])
    assert f.is_identity
    q = np.array([0.3, -0.1, 0.5, 0.8])
    assert f.to_map(q) is not None and np.array_equal(f.to_map(q), q)
    assert f.to_map_one(tuple(q)) == tuple(q)
    assert not JointFrame([0.0, 1.0, 0.0]).is_identity
    assert not JointFrame([0.0, 0.0, 1.0], [0.9, 0.1, 0.0, 0.0]).is_identity


def test_frame_is_read_only_and_checked():
    f = JointFrame([0.0, 0.0, 1.0], [2.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(f.neutral, [1.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError):
        f.offset[0] = 2.0
    with pytest.raises(AttributeError):
        f.limb_axis = np.zeros(3)
    with pytest.raises(ValueError, match="limb_axis must be a finite non-zero 3-vector"):
        JointFrame([0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="limiter_axis must be"):
        JointFrame([0.0, 0.0, 1.0], limiter_axis=[np.inf, 0.0, 0.0])
    with pytest.raises(ValueError, match="zero quaternion"):
        JointFrame([0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="one quaternion"):
        JointFrame([0.0, 0.0, 1.0], np.ones((2, 4)))


# ------------------------------------------------------------------------ velocity clip
@pytest.mark.parametrize("holds", [False, True])
def test_clip_velocity_removes_outward_swing_rate_only(holds):
    """Brute force: after the clip a small step along omega does not swing the limb
    further from its neutral direction (to first order), motion that kept the swing
    stays, and with twist held the limb's twist rate is zero."""
    rng = np.random.default_rng(RNG_SEED + 3)
    f = JointFrame(_unit(rng, 1, 3)[0], _unit(rng, 1, 4)[0], [0.0, 0.0, 1.0])
    q = _unit(rng, 300, 4)
    w = rng.normal(size=(300, 3)) * 2.0
    out = f.clip_velocity(q, w, holds)
    h = 1e-6

    def rate(ww):  # central difference of the swing along child-frame omega
        def at(t):
            turn = quat.from_axis_angle(ww, t * np.linalg.norm(ww, axis=-1))
            return f.swing_deg(quat.normalize(quat.multiply(q, turn)))

        return (at(h) - at(-h)) / (2 * h)

    rate_before, rate_after = rate(w), rate(out)
    assert np.all(rate_after <= 1e-3)  # no outward swing left
    inward = rate_before <= 0.0
    if not holds:  # inward motion is kept as it was
        np.testing.assert_allclose(out[inward], w[inward], atol=1e-12)
    np.testing.assert_allclose(rate_after[inward], rate_before[inward], atol=1e-3)
    if holds:
        d = quat.rotate(q, np.broadcast_to(f.limb_axis, (len(q), 3)))
        np.testing.assert_allclose(np.sum(quat.rotate(q, out) * d, axis=-1), 0.0, atol=1e-12)


def test_clip_velocity_at_the_neutral_direction_keeps_swing():
    f = JointFrame([0.0, 0.0, 1.0])
    w = np.array([0.3, -0.2, 0.9])
    np.testing.assert_allclose(f.clip_velocity(quat.identity(), w, False), w, atol=1e-15)
    np.testing.assert_allclose(f.clip_velocity(quat.identity(), w, True), [0.3, -0.2, 0.0])


# ----------------------------------------------------------------- one body for np / jnp
def test_array_bodies_run_on_jax_numpy():
    jnp = pytest.importorskip("jax.numpy")
    rng = np.random.default_rng(RNG_SEED + 4)
    q = _unit(rng, 64, 4)
    w = rng.normal(size=(64, 3))
    f = JointFrame(_unit(rng, 1, 3)[0], _unit(rng, 1, 4)[0], [0.0, 0.6, 0.8])
    qj = jnp.asarray(q, jnp.float32)
    got = frames.to_map(jnp.asarray(f.offset), jnp.asarray(f.arc), qj, xp=jnp)
    np.testing.assert_allclose(np.asarray(got), f.to_map(q), atol=1e-5)
    got = frames.from_map(jnp.asarray(f.offset), jnp.asarray(f.arc), qj, xp=jnp)
    np.testing.assert_allclose(np.asarray(got), f.from_map(q), atol=1e-5)
    for holds in (False, True):
        got = frames.clip_velocity(
            qj, jnp.asarray(w, jnp.float32), f.limb_axis, f.neutral_direction, holds, xp=jnp
        )
        np.testing.assert_allclose(np.asarray(got), f.clip_velocity(q, w, holds), atol=1e-5)


# ------------------------------------------------- overflow-safe normalisation, refusals
def test_normalize_and_unit_vector_survive_entries_near_the_float64_limit():
    import warnings

    import jointlimit

    rng = np.random.default_rng(RNG_SEED + 5)
    q = rng.normal(size=(16, 4))
    v = rng.normal(size=3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow warning either
        for scale in (1.7e308 / np.max(np.abs(q)), 1e200, 1e160):
            # the unit result does not depend on the scale: the plain formula at scale 1
            np.testing.assert_allclose(
                quat.normalize(q * scale), q / np.linalg.norm(q, axis=-1)[:, None], atol=1e-15
            )
        np.testing.assert_allclose(
            quat.normalize([1e308, 1e308, 0.0, 0.0]), [2**-0.5, 2**-0.5, 0.0, 0.0], atol=1e-16
        )
        np.testing.assert_allclose(
            quat.unit_vector([1e308, 1e308, 1e308]), np.full(3, 3**-0.5), atol=1e-16
        )
        np.testing.assert_allclose(
            quat.unit_vector(v * 1.7e308 / np.max(np.abs(v))), v / np.linalg.norm(v), atol=1e-15
        )
    # ordinary inputs take the plain formula, bit for bit
    assert np.array_equal(quat.normalize(q), q / np.linalg.norm(q, axis=-1, keepdims=True))
    assert np.array_equal(quat.unit_vector(v), v / np.linalg.norm(v))
    # a huge quaternion is not a unit one
    with pytest.raises(quat.GeometryError, match="unit quaternions"):
        quat.as_unit([1e200, 0.0, 0.0, 0.0])
    for bad, what in (
        ([0.0, 0.0, 0.0, 0.0], "zero quaternion"),
        ([1e-300, 0.0, 0.0, 0.0], "zero quaternion"),
        ([np.inf, 0.0, 0.0, 0.0], "NaN or infinite"),
        ([np.nan, 1.0, 0.0, 0.0], "NaN or infinite"),
    ):
        with pytest.raises(jointlimit.Error, match=what) as ei:
            quat.normalize(bad)
        assert isinstance(ei.value, ValueError)  # existing except clauses still work
    for bad in ([0.0, 0.0, 0.0], [1e-300, 0.0, 0.0], [np.inf, 0.0, 0.0], [1.0, 2.0], "abc"):
        with pytest.raises(quat.GeometryError, match="v must (be|hold real numbers)"):
            quat.unit_vector(bad)


def test_joint_frame_with_huge_axes_and_neutral_equals_the_scaled_down_frame():
    """An overflowing limb axis or neutral orientation normalises to the same frame as
    the same direction at ordinary size (it used to come out zero: no limiting at all)."""
    import jointlimit

    rng = np.random.default_rng(RNG_SEED + 6)
    for la, lim, neutral in zip(_unit(rng, 5, 3), _unit(rng, 5, 3), _unit(rng, 5, 4), strict=True):
        ref = JointFrame(la, neutral, lim)
        big = JointFrame(la * 1e308, neutral * 1e308, lim * 1e308)
        for name in ("limb_axis", "neutral", "limiter_axis", "offset", "neutral_direction"):
            np.testing.assert_allclose(getattr(big, name), getattr(ref, name), atol=1e-15)
        assert abs(np.linalg.norm(big.neutral) - 1.0) < 1e-15
    for kwargs, what in (
        ({"limb_axis": [np.inf, 0.0, 0.0]}, "limb_axis must be a finite non-zero"),
        ({"limb_axis": [0.0, 0.0, 0.0]}, "limb_axis must be a finite non-zero"),
        ({"limb_axis": [0.0, 0.0, 1.0], "neutral": [0.0] * 4}, "neutral has a zero"),
        ({"limb_axis": [0.0, 0.0, 1.0], "neutral": [np.nan, 1, 0, 0]}, "neutral has 1"),
        ({"limb_axis": [0.0, 0.0, 1.0], "neutral": np.eye(4)}, r"neutral must be one"),
    ):
        with pytest.raises(jointlimit.Error, match=what) as ei:
            JointFrame(**kwargs)
        assert isinstance(ei.value, ValueError)
