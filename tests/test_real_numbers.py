"""Values that ``np.asarray(x, dtype=np.float64)`` takes in silence or refuses in NumPy's
own words, at the public functions that read numbers
(``jointlimit.geometry.arrays``): masked entries, array subclasses, complex, text and
time values, ints too large for a float, and the hand-built records (a ``TestSet``, a
map's ``source``) whose fields nobody checked."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

import jointlimit as jl
from jointlimit import quaternion as Q
from jointlimit.geometry.arrays import real_array, real_number
from jointlimit.som import maps

BIG = 10**400  # a Python int: float() raises OverflowError
ROWS = np.array([[0.9238795325112867, 0.3826834323650898, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])


@pytest.fixture(scope="module")
def som():
    return jl.load_map(jl.default_map_path())


# ------------------------------------------------------------------ the two helpers
@pytest.mark.parametrize(
    ("value", "words"),
    [
        (np.array([1 + 2j]), "complex values"),
        (["1.0"], "string values"),
        (np.array([b"1"]), "bytes values"),
        (np.array([1], dtype="datetime64[s]"), "time values"),
        (np.array([1], dtype="timedelta64[ms]"), "time values"),
        (np.array([1.0, "a"], dtype=object), "string values"),
        ([1.0, BIG], "must be numbers: int too large"),
        ([1.0, [2.0, 3.0]], "must be numbers"),
        (np.ma.masked_array([1.0, np.nan], mask=[False, True]), "masked entries"),
    ],
)
def test_real_array_refuses_with_the_caller_s_error(value, words):
    class MyError(ValueError):
        pass

    with pytest.raises(MyError, match=words):
        real_array(value, "x", MyError, what="numbers")


@pytest.mark.filterwarnings("ignore::PendingDeprecationWarning")  # (np.matrix's own)
def test_real_array_gives_plain_float64_and_copies_when_asked():
    plain = np.arange(4.0)
    assert real_array(plain, "x", ValueError) is plain
    copy = real_array(plain, "x", ValueError, copy=True)
    assert copy is not plain and np.array_equal(copy, plain)
    m = real_array(np.asmatrix(ROWS), "x", ValueError)
    assert type(m) is np.ndarray and m.shape == (2, 4) and m[..., 0].shape == (2,)
    unmasked = real_array(np.ma.masked_array(ROWS, mask=False), "x", ValueError)
    assert type(unmasked) is np.ndarray and np.array_equal(unmasked, ROWS)
    assert real_array([1, True, 2.5], "x", ValueError).dtype == np.float64


@pytest.mark.parametrize("bad", ["0.5", b"1", True, np.bool_(False), BIG, 1j, None, math.nan,
                                 math.inf, -0.5, np.array([1.0]), [1.0, [2.0]]])  # fmt: skip
def test_real_number_refuses_what_float_would_misread(bad):
    with pytest.raises(ValueError, match=r"^x must be a finite number >= 0; got"):
        real_number(bad, "x", ValueError, minimum=0.0)


def test_real_number_takes_numbers_of_any_kind():
    from decimal import Decimal
    from fractions import Fraction

    for v in (0, 2, 0.25, np.float32(0.5), np.int64(3), Fraction(1, 4), Decimal("0.5")):
        assert real_number(v, "x", ValueError) == float(v)


# ------------------------------------------------------ through the public functions
def _calls(som):
    cone = jl.SwingCone(45.0)
    return {
        "normalize": Q.normalize,
        "canonical": Q.canonical,
        "geodesic_angle": lambda q: Q.geodesic_angle(q, ROWS),
        "multiply": lambda q: Q.multiply(q, ROWS),
        "SwingCone.correct": cone.correct,
        "SwingCone.violation": cone.violation,
        "SwingTwistLimit.correct": jl.SwingTwistLimit(swing_deg=(40.0, 30.0)).correct,
        "SOMLimiter.correct": jl.SOMLimiter(som).correct,
        "SOMLimiter.distance": jl.SOMLimiter(som).distance,
    }


def test_masked_entries_are_refused_everywhere_and_no_nan_comes_back(som):
    """A masked NaN passed the finiteness checks (np.isfinite skips masked entries):
    normalize, canonical and geodesic_angle answered NaN, the limiters NumPy's errors."""
    masked = np.ma.masked_array(ROWS.copy(), mask=[[False] * 4, [False, True, False, False]])
    masked.data[1, 1] = np.nan
    for name, call in _calls(som).items():
        with pytest.raises(jl.Error, match="masked entries"):
            call(masked)
        with pytest.raises(jl.Error, match="masked entries"):
            call(masked[1])  # one quaternion: the scalar paths
        unmasked = np.ma.masked_array(ROWS, mask=False)
        np.testing.assert_array_equal(call(unmasked), call(ROWS), err_msg=name)


@pytest.mark.filterwarnings("ignore::PendingDeprecationWarning")
def test_a_matrix_gives_the_plain_array_s_answers(som):
    """np.matrix kept two axes under q[..., 0]: canonical answered shape (2, 2, 4) and
    topographic_error 0.992 where the plain array gives 0.0."""
    m = np.asmatrix(ROWS)
    for name, call in _calls(som).items():
        np.testing.assert_array_equal(np.asarray(call(m)), call(ROWS), err_msg=name)
    for got, want in zip(Q.to_axis_angle(m), Q.to_axis_angle(ROWS), strict=True):
        np.testing.assert_array_equal(got, want)
    for got, want in zip(Q.swing_twist(m, [0, 0, 1.0]), Q.swing_twist(ROWS, [0, 0, 1.0]),
                         strict=True):  # fmt: skip
        np.testing.assert_array_equal(got, want)
    lim = jl.SOMLimiter(som)
    assert lim.is_valid(m).shape == (2,)
    assert jl.topographic_error(som, m) == jl.topographic_error(som, ROWS)


def _arm():
    return mujoco.MjModel.from_xml_path(str(maps.models_dir() / "arm.xml"))


@pytest.mark.parametrize(
    "call",
    [
        lambda: Q.as_unit([BIG, 0, 0, 0]),
        lambda: Q.normalize([BIG, 0, 0, 0]),
        lambda: Q.from_axis_angle([1.0, 0, 0], BIG),
        lambda: Q.slerp([1.0, 0, 0, 0], [0, 1.0, 0, 0], BIG),
        lambda: jl.SwingCone(45.0).correct([BIG, 0, 0, 0]),
        lambda: jl.SwingCone(45.0, axis=(BIG, 0, 0)),
        lambda: jl.SwingCone(45.0, tol_deg=BIG),
        lambda: jl.SwingTwistLimit(tol_deg=BIG),
        lambda: jl.SwingTwistLimit(swing_axis=(BIG, 0, 0)),
        lambda: jl.SOMLimiter(jl.load_map(jl.default_map_path()), threshold=BIG),
        lambda: jl.JointLimits(_arm(), jl.SwingCone(45.0), limb_axis=(0, 0, BIG)),
        lambda: jl.JointLimits(_arm(), jl.SwingCone(45.0), neutral=(BIG, 0, 0, 0)),
        lambda: jl.assess(jl.SwingCone(45.0), np.eye(4)[:2], times=[0, BIG]),
        lambda: jl.fit_cone(np.eye(4)[:2], axis=(BIG, 0, 0)),
    ],
)
def test_an_int_too_large_for_a_float_is_the_library_s_error(call):
    """Each raised Python's OverflowError: the checks caught TypeError and ValueError."""
    with pytest.raises(jl.Error):
        call()


@pytest.mark.parametrize(
    "times",
    [
        np.array([0, 1, 2], dtype="datetime64[D]"),  # read as 0, 1, 2: days as seconds
        np.array([0, 500, 1000], dtype="timedelta64[ms]"),  # read as 0, 500, 1000 s
        ["0", "0.5", "1"],
        np.array([0, 0.5, 1]) + 0j,
    ],
)
def test_assess_times_must_be_real_numbers_of_seconds(times):
    cone = jl.SwingCone(20.0)
    poses = Q.from_axis_angle([1.0, 0.0, 0.0], np.radians([30.0, 30.0, 30.0]))
    with pytest.raises(jl.Error, match="times must hold real numbers"):
        jl.assess(cone, poses, times=times)
    with pytest.raises(jl.Error, match="times must hold real numbers"):
        jl.PoseSeries(poses, times=times)


@pytest.mark.parametrize("field", ["quats", "times", "limb_axis", "neutral"])
def test_pose_series_refuses_complex_values(field):
    """Complex values were cut to their real parts (a ComplexWarning the only sign)."""
    args = {
        "quats": np.array([[1.0, 0, 0, 0], [0, 1j, 0, 1]]),
        "times": np.array([0.0, 1j]),
        "limb_axis": np.array([0.0, 0.0, 1j]),
        "neutral": np.array([1.0, 0.0, 0.0, 1j]),
    }
    kwargs = {"quats": np.eye(4)[:2]} | {field: args[field]}
    quats = kwargs.pop("quats")
    with pytest.raises(jl.Error, match=f"PoseSeries {field} must hold real numbers; got complex"):
        jl.PoseSeries(quats, **kwargs)


def test_from_polar_checks_its_angles():
    cone = jl.SwingCone(45.0)
    limb = Q.rotate(cone.from_polar([0.5, 1.0], [0.3, 2.0]), [[0.0, 0.0, 1.0]] * 2)
    np.testing.assert_allclose(np.arccos(limb[:, 2]), [0.5, 1.0], rtol=0, atol=1e-12)
    for theta, azimuth, words in (
        (math.nan, 0.0, "finite"),
        (0.5, math.inf, "finite"),
        ("0.5", "0", "theta must hold real numbers"),
        (0.5 + 2j, 0.0, "theta must hold real numbers"),
        ([1.0, 2.0, 3.0], [1.0, 2.0], "do not broadcast"),
    ):
        with pytest.raises(Q.GeometryError, match=words):
            cone.from_polar(theta, azimuth)


def test_slerp_checks_t():
    a, b = ROWS[:1].repeat(2, 0), ROWS[1:].repeat(2, 0)
    for t, words in (("0.5", "string"), (b"0.5", "bytes"), (np.timedelta64(1, "s"), "time")):
        with pytest.raises(Q.GeometryError, match=f"t must hold real numbers; got {words}"):
            Q.slerp(a, b, t)
    with pytest.raises(Q.GeometryError, match=r"t of shape \(3,\) does not broadcast"):
        Q.slerp(a, b, [0.1, 0.2, 0.3])
    assert Q.slerp(a, b, [[0.0], [1.0]]).shape == (2, 2, 4)  # (broadcasting still works)


def test_a_hand_built_test_set_is_checked():
    """An int 0/1 validity column gave n_invalid = -15 on 10 patterns (``~`` on ints);
    an empty set, a missing cone and a limiter answering text gave NumPy's errors."""
    cone = jl.SwingCone(45.0, twist="free")
    ts = jl.test_set(cone, 10)
    assert jl.evaluate(cone, ts)["n_invalid"] == 5
    bad = [
        ((ts.inputs, ts.ideal, ts.valid.astype(int), cone), "valid must be a bool array"),
        ((np.zeros((0, 4)), np.zeros((0, 4)), np.zeros(0, bool), cone), "N >= 1"),
        ((ts.inputs, ts.ideal, ts.valid, None), "cone must be a SwingCone"),
        ((ts.inputs, ts.ideal[:3], ts.valid, cone), "must both have shape"),
        ((ts.inputs * 2, ts.ideal, ts.valid, cone), "unit quaternions"),
    ]
    for args, words in bad:
        with pytest.raises(jl.Error, match=words):
            jl.TestSet(*args)
    held = jl.TestSet(ts.inputs, ts.ideal, ts.valid, cone)
    assert not held.inputs.flags.writeable and held.inputs is not ts.inputs

    class Strings:
        def correct(self, q):
            return np.full(np.shape(q), "a")

        def is_valid(self, q):
            return True

        def violation(self, q):
            return 0.0

    with pytest.raises(jl.Error, match="correction must hold real numbers"):
        jl.evaluate(Strings(), ts)


@pytest.mark.parametrize(
    ("source", "words"),
    [
        ({"limb_axis": [0, 0, 0]}, "limb_axis must be non-zero"),
        ({"limb_axis": [1, 0]}, "limb_axis must be 3 numbers"),
        ({"limb_axis": "abc"}, "limb_axis must hold real numbers"),
        ({"kind": "cone", "half_angle_deg": 45}, "lacks axis, twist"),
        ({"kind": "cone", "half_angle_deg": 400, "axis": [0, 0, 1], "twist": "zero"}, "half"),
        ([1, 2], "source must be a dict or None; got list"),
    ],
)
def test_a_map_s_source_is_checked(som, source, words):
    """A zero limb axis built a limiter whose axis (and engines' axis) was NaN; the
    others ended in KeyError, AttributeError or NumPy's errors."""
    with pytest.raises(jl.Error, match=words):
        som.replace(source=source)


@pytest.mark.parametrize("backend", ["bogus", 3, "NUMPY"])
def test_an_unknown_backend_is_refused_on_every_path(som, backend):
    """A map with a learned boundary took any backend in silence (its paths never read
    it); without one, and in target mode, it was refused."""
    for lim in (jl.SOMLimiter(som), jl.SOMLimiter(som, mode="target")):
        with pytest.raises(jl.Error, match="backend must be"):
            lim.correct(ROWS, backend=backend)
