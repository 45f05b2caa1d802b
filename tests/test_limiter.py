"""SOMLimiter (jointlimit.som.limiter) on a small trained map, and the Limiter protocol."""

from __future__ import annotations

import numpy as np
import pytest

from jointlimit import SwingCone, test_set, training_swings
from jointlimit.geometry import quaternion as quat
from jointlimit.som.limiter import SOM_MODES, Limiter, SOMLimiter, calibrate_threshold
from jointlimit.som.network import SOM, SOMConfig, train
from jointlimit.som.output import OutputSpec, nearest_distance

CONE = SwingCone(45.0)


@pytest.fixture(scope="module")
def data() -> np.ndarray:
    return training_swings(CONE, 1000, seed=0)


@pytest.fixture(scope="module")
def som(data) -> SOM:
    """A small map (10x10, 200 epochs) with its threshold calibrated on the training set."""
    trained = train(data, SOMConfig(rows=10, cols=10, epochs=200, seed=0))
    return trained.replace(threshold=calibrate_threshold(trained, data))


@pytest.fixture(scope="module")
def inputs() -> np.ndarray:
    """Valid and invalid swings, random orientations, and some of them with w < 0."""
    ts = test_set(CONE, 300, seed=2)
    rng = np.random.default_rng(3)
    r = rng.normal(size=(100, 4))
    r /= np.linalg.norm(r, axis=-1, keepdims=True)
    q = np.concatenate([ts.inputs, r])
    flip = rng.random(len(q)) < 0.5
    return np.where(flip[:, None], -q, q)


def limiter(som, mode, **kw) -> SOMLimiter:
    return SOMLimiter(som, mode=mode, **kw)


# ---------------------------------------------------------------------------- correct
@pytest.mark.parametrize("mode", SOM_MODES)
def test_correct_returns_unit_quaternions_in_the_inputs_hemisphere(som, inputs, mode):
    lim = limiter(som, mode)
    for q in (inputs, -inputs):
        out = lim.correct(q)
        assert out.shape == q.shape
        np.testing.assert_allclose(np.linalg.norm(out, axis=-1), 1.0, atol=1e-9)
        assert np.all(np.sum(out * q, axis=-1) >= 0.0)
    # The sign of an input changes only the sign of its correction.
    np.testing.assert_array_equal(lim.correct(-inputs), -lim.correct(inputs))


@pytest.mark.parametrize("mode", SOM_MODES)
def test_corrections_are_valid(som, inputs, mode):
    lim = limiter(som, mode)
    out = lim.correct(inputs)
    if mode == "target":
        np.testing.assert_array_equal(out, lim.target(inputs))
    else:
        # Valid inputs stay (within the threshold); the others become valid, or reach
        # the map's answer (which a far-out target may itself miss by a little).
        d = nearest_distance(som.weights, quat.canonical(out))
        tgt = lim.target(inputs)
        on_target = np.all(np.isclose(out, tgt, atol=1e-12), axis=-1)
        assert np.all((d <= som.threshold + 1e-9) | on_target)
        assert np.mean(d <= som.threshold + 1e-9) > 0.9


@pytest.mark.parametrize("mode", ["threshold", "bisect"])
def test_valid_inputs_come_back_bit_for_bit(som, inputs, data, mode):
    lim = limiter(som, mode)
    for q in (inputs, -inputs, data, -data):
        valid = lim.is_valid(q)
        out = lim.correct(q)
        assert np.array_equal(out[valid], q[valid])
    assert np.all(lim.is_valid(data))
    valid = lim.is_valid(inputs)
    assert 0 < np.count_nonzero(valid) < len(inputs)
    # One quaternion at a time as well (the physics-step path).
    for i in np.flatnonzero(valid)[:10]:
        assert np.array_equal(lim.correct(inputs[i]), inputs[i])


def test_threshold_mode_sends_invalid_inputs_to_the_target(som, inputs):
    lim = limiter(som, "threshold")
    valid = lim.is_valid(inputs)
    out = lim.correct(inputs)
    np.testing.assert_array_equal(out[~valid], lim.target(inputs)[~valid])


def test_bisect_lies_on_the_geodesic_to_the_target(som, inputs):
    lim = limiter(som, "bisect")
    valid = lim.is_valid(inputs)
    q = inputs[~valid]
    assert len(q) > 50
    out = lim.correct(q)
    tgt = lim.target(q)
    a_xo = quat.geodesic_angle(q, out)
    a_ot = quat.geodesic_angle(out, tgt)
    a_xt = quat.geodesic_angle(q, tgt)
    np.testing.assert_allclose(a_xo + a_ot, a_xt, atol=1e-6)
    assert np.all(a_xo > 0.0)
    # Within the threshold, or the whole way to the target.
    d = nearest_distance(som.weights, quat.canonical(out))
    at_target = np.all(np.isclose(out, tgt, atol=1e-12), axis=-1)
    assert np.all((d <= som.threshold + 1e-9) | at_target)
    # It moves no further than threshold mode does.
    thr_out = limiter(som, "threshold").correct(q)
    assert np.all(a_xo <= quat.geodesic_angle(q, thr_out) + 1e-9)


def test_bisect_stops_near_the_boundary(som, inputs):
    # Not just inside: a slightly shorter step along the same arc is invalid again.
    lim = limiter(som, "bisect")
    q = quat.canonical(inputs[~lim.is_valid(inputs)])
    out = lim.correct(q)
    tgt = lim.target(q)
    inside = nearest_distance(som.weights, quat.canonical(tgt)) <= som.threshold
    a = quat.geodesic_angle(q, out)
    a_t = quat.geodesic_angle(q, tgt)
    back = quat.slerp(q, tgt, np.clip(a / a_t - 1e-4, 0.0, 1.0))
    assert np.all(nearest_distance(som.weights, back)[inside] > som.threshold)


@pytest.mark.parametrize("mode", SOM_MODES)
def test_single_quaternion_matches_batch(som, inputs, mode):
    lim = limiter(som, mode)
    batch = lim.correct(inputs)
    one = np.stack([lim.correct(q) for q in inputs])
    np.testing.assert_allclose(one, batch, atol=1e-9, rtol=0)


@pytest.mark.parametrize("mode", SOM_MODES)
def test_numpy_and_jax_paths_agree(som, inputs, mode):
    lim = limiter(som, mode)
    a = lim.correct(inputs, backend="numpy")
    b = lim.correct(inputs, backend="jax")
    np.testing.assert_allclose(a, b, atol=1e-5)


def test_large_batches_default_to_jax(som):
    from jointlimit.som.limiter import JAX_MIN_BATCH

    ts = test_set(CONE, JAX_MIN_BATCH, seed=4)
    lim = limiter(som, "target")
    np.testing.assert_array_equal(lim.correct(ts.inputs), lim.correct(ts.inputs, backend="jax"))


# ------------------------------------------------------------ validity and violation
def test_calibrate_threshold(som, data):
    thr = calibrate_threshold(som, data, quantile=1.0)
    assert thr == pytest.approx(np.max(nearest_distance(som.weights, data)))
    assert thr == som.threshold
    lim = limiter(som, "threshold", threshold=thr)
    assert np.all(lim.is_valid(data))
    assert np.all(lim.is_valid(-data))
    half = calibrate_threshold(som, data, quantile=0.5)
    assert half < thr
    frac = np.mean(limiter(som, "threshold", threshold=half).is_valid(data))
    assert 0.45 <= frac <= 0.55
    for bad in (0.0, -0.1, 1.5):
        with pytest.raises(ValueError, match="quantile"):
            calibrate_threshold(som, data, quantile=bad)


@pytest.mark.parametrize("mode", SOM_MODES)
def test_violation(som, inputs, mode):
    lim = limiter(som, mode)
    valid = lim.is_valid(inputs)
    v = lim.violation(inputs)
    assert v.shape == valid.shape
    assert np.all(v[valid] == 0.0)
    assert np.all(v[~valid] > 0.0)
    moved = np.rad2deg(quat.geodesic_angle(inputs, lim.correct(inputs)))
    np.testing.assert_allclose(v[~valid], moved[~valid])


def test_validity_tracks_the_cone(som):
    # Deep inside the cone is valid, far outside is not.
    lim = limiter(som, "bisect")
    deep = CONE.from_polar(np.deg2rad([0.0, 10.0, 20.0]), np.array([0.0, 1.0, 2.0]))
    far = CONE.from_polar(np.deg2rad([90.0, 120.0, 170.0]), np.array([0.0, 1.0, 2.0]))
    assert np.all(lim.is_valid(deep))
    assert not np.any(lim.is_valid(far))
    # Corrections of far inputs land near the cone (the map only approximates it).
    assert np.all(CONE.swing_excess_deg(lim.correct(far)) < 10.0)


def test_limiters_follow_the_protocol(som):
    assert isinstance(CONE, Limiter)
    for mode in SOM_MODES:
        assert isinstance(limiter(som, mode), Limiter)
    assert not isinstance(object(), Limiter)


# --------------------------------------------------------------------------- errors
def test_bad_inputs_raise(som):
    lim = limiter(som, "bisect")
    with pytest.raises(ValueError, match="unit"):
        lim.correct(np.array([[1.0, 1.0, 0.0, 0.0]]))
    with pytest.raises(ValueError, match="unit"):
        lim.correct(np.array([2.0, 0.0, 0.0, 0.0]))
    with pytest.raises(ValueError, match="NaN"):
        lim.correct(np.array([[np.nan, 0.0, 0.0, 1.0]]))
    with pytest.raises(ValueError, match="NaN"):
        lim.correct(np.array([np.nan, 0.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match="shape"):
        lim.correct(np.array([1.0, 0.0, 0.0]))
    for method in (lim.is_valid, lim.violation, lim.target, lim.distance):
        with pytest.raises(ValueError, match="unit"):
            method(np.array([[0.5, 0.0, 0.0, 0.0]]))


def test_bad_arguments_raise(som):
    with pytest.raises(ValueError, match="mode must be one of"):
        SOMLimiter(som, mode="foo")
    bare = som.replace(threshold=None)
    for mode in ("bisect", "threshold"):
        with pytest.raises(ValueError, match="threshold"):
            SOMLimiter(bare, mode=mode)
    # An explicit threshold makes an uncalibrated map usable.
    assert SOMLimiter(bare, mode="bisect", threshold=0.05).threshold == 0.05
    target_only = SOMLimiter(bare, mode="target")
    with pytest.raises(ValueError, match="threshold"):
        target_only.is_valid(np.array([1.0, 0.0, 0.0, 0.0]))
    with pytest.raises(ValueError, match="threshold"):
        SOMLimiter(som, mode="bisect", threshold=-1.0)
    with pytest.raises(ValueError, match="threshold"):
        SOMLimiter(som, mode="bisect", threshold=float("nan"))
    with pytest.raises(TypeError):
        SOMLimiter(som.weights)
    with pytest.raises(TypeError):
        SOMLimiter(som, spec="geometric")
    with pytest.raises(ValueError, match="backend"):
        SOMLimiter(som, mode="target").correct(np.array([[1.0, 0.0, 0.0, 0.0]]), backend="x")


def test_spec_is_used(som, inputs):
    x = quat.canonical(inputs)
    disc = SOMLimiter(som, OutputSpec(method="discrete"), mode="target")
    c = np.argmin(np.linalg.norm(x[:, None] - som.weights[None], axis=-1), axis=-1)
    w = som.weights[c]
    np.testing.assert_allclose(
        disc.correct(inputs), quat.same_hemisphere(w / np.linalg.norm(w, axis=-1)[:, None], inputs)
    )
    assert "discrete" in repr(disc)


@pytest.fixture(scope="module")
def free_limiter():
    from jointlimit.som.maps import default_map_path, load_map

    return SOMLimiter(load_map(default_map_path()), mode="bisect", twist="free")


def test_twist_free_keeps_twist_and_limits_swing(free_limiter):
    lim = free_limiter
    cone = lim.som.cone
    rng = np.random.default_rng(8)
    swings = cone.from_polar(rng.uniform(0, np.pi * 0.9, 300), rng.uniform(-np.pi, np.pi, 300))
    twists = quat.from_axis_angle(np.broadcast_to(lim.axis, (300, 3)), rng.uniform(-2, 2, 300))
    q = quat.multiply(swings, twists)
    out = lim.correct(q)
    _, t_in = quat.swing_twist(q, lim.axis)
    s_out, t_out = quat.swing_twist(out, lim.axis)
    np.testing.assert_allclose(np.abs(np.sum(t_in * t_out, -1)), 1.0, atol=1e-9)
    # the swing is judged and corrected exactly as the twist-zero limiter would
    zero = SOMLimiter(lim.som, lim.spec, mode="bisect", twist="zero")
    np.testing.assert_allclose(
        quat.canonical(s_out), quat.canonical(zero.correct(swings)), atol=1e-9
    )
    assert np.array_equal(lim.is_valid(q), zero.is_valid(swings))


def test_twist_free_single_path_equals_batch(free_limiter):
    rng = np.random.default_rng(9)
    q = quat.normalize(rng.normal(size=(400, 4)))
    batch = free_limiter.correct(q, backend="numpy")
    single = np.array([free_limiter.correct(x) for x in q])
    np.testing.assert_allclose(single, batch, atol=1e-12)
    untouched = np.all(batch == q, axis=-1)
    assert untouched.any() and np.array_equal(np.all(single == q, axis=-1), untouched)


def test_twist_mode_is_checked(free_limiter):
    with pytest.raises(ValueError, match="twist"):
        SOMLimiter(free_limiter.som, twist="sideways")


# ------------------------------------------------------------------- the limiter protocol
# (kind, axis, holds_twist, engine_params: what the engines read; jointlimit.som.limiter)
class _ThirdParty:
    """A limiter from outside the library: only the three protocol methods, an axis and
    a twist mode. It clamps the rotation angle (a ball limit of 30 degrees)."""

    axis = (0.0, 1.0, 0.0)
    holds_twist = True

    def correct(self, q):
        q = np.asarray(q, dtype=np.float64)
        axis, angle = quat.to_axis_angle(q)
        out = quat.same_hemisphere(quat.from_axis_angle(axis, np.minimum(angle, np.pi / 6)), q)
        return np.where((angle <= np.pi / 6)[..., None], q, out)

    def is_valid(self, q):
        return quat.to_axis_angle(q)[1] <= np.pi / 6 + 1e-12

    def violation(self, q):
        return np.rad2deg(np.maximum(quat.to_axis_angle(q)[1] - np.pi / 6, 0.0))


def test_protocol_of_the_library_limiters(som):
    from jointlimit.geometry.cone import ConeParams
    from jointlimit.som.limiter import EngineLimiter, holds_twist, limiter_axis

    cone = SwingCone(40.0, axis=(0.0, 0.0, 2.0), twist="free", tol_deg=0.01)
    assert cone.kind == "cone" and cone.axis == (0.0, 0.0, 1.0)  # a tuple, as before
    assert not cone.holds_twist and SwingCone(40.0).holds_twist
    p = cone.engine_params()
    assert isinstance(p, ConeParams) and p.free_twist and p.tol_deg == 0.01
    np.testing.assert_array_equal(p.axis, [0.0, 0.0, 1.0])
    assert p.axis.dtype == np.float64 and not p.axis.flags.writeable
    np.testing.assert_allclose(p.half_angle, np.deg2rad(40.0), rtol=1e-15)
    half = np.deg2rad(20.0)
    np.testing.assert_allclose([p.cos_half, p.sin_half], [np.cos(half), np.sin(half)], rtol=1e-15)
    for twist in ("zero", "free"):
        lim = SOMLimiter(som, twist=twist)
        assert lim.kind == "som" and lim.holds_twist == (twist == "zero")
        assert isinstance(lim, EngineLimiter) and holds_twist(lim) == lim.holds_twist
        np.testing.assert_array_equal(limiter_axis(lim), lim.axis)
    assert isinstance(cone, EngineLimiter) and not isinstance(_ThirdParty(), EngineLimiter)
    np.testing.assert_array_equal(limiter_axis(_ThirdParty()), [0.0, 1.0, 0.0])
    assert holds_twist(_ThirdParty()) and not holds_twist(object())
    np.testing.assert_array_equal(limiter_axis(object()), [0.0, 0.0, 1.0])
    bad = _ThirdParty()
    bad.axis = (0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="_ThirdParty: axis must be a finite non-zero"):
        limiter_axis(bad)


def test_som_engine_params_carry_the_map(som):
    from jointlimit.som.limiter import SOMParams
    from jointlimit.som.output import GEOMETRIC_VARIANTS, METHODS, grid_neighbours

    spec = OutputSpec("weighted", 3, weighting="literal", geometric="bounded", normalize=False)
    lim = SOMLimiter(som, spec, mode="threshold", twist="free")
    p = lim.engine_params()
    assert isinstance(p, SOMParams)
    np.testing.assert_array_equal(p.weights, som.weights)
    np.testing.assert_allclose(p.sq_norms, np.sum(np.asarray(som.weights) ** 2, -1), rtol=1e-15)
    np.testing.assert_array_equal(p.neighbours, grid_neighbours(som.rows, som.cols))
    assert (p.rows, p.cols) == (som.rows, som.cols) and p.threshold == lim.threshold
    assert SOM_MODES[p.mode_id] == "threshold" and METHODS[p.method_id] == "weighted"
    assert GEOMETRIC_VARIANTS[p.geometric_id] == "bounded"
    assert p.n_nodes == 3 and p.literal and not p.normalize and p.free_twist
    assert p.bisect_steps >= 1
    for a in (p.weights, p.sq_norms, p.neighbours, p.axis):
        assert not a.flags.writeable


def _arm():
    import mujoco

    from jointlimit.som.maps import models_dir

    return mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))


def test_third_party_limiter_runs_on_the_python_engine_only():
    import mujoco

    from jointlimit.runtime.attach import JointLimits

    model = _arm()
    limits = JointLimits(model, _ThirdParty())  # engine="auto" picks Python
    assert limits.engine == "python"
    jl = limits.joints[0]
    np.testing.assert_allclose(jl.frame.limiter_axis, [0.0, 1.0, 0.0])
    assert jl.holds_twist
    data = mujoco.MjData(model)
    q = quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), 1.2)  # outside the 30 degrees
    qa = model.jnt_qposadr[0]
    data.qpos[qa : qa + 4] = jl.frame.from_map(q)
    data.qvel[:] = 1.0
    assert limits.apply(data) == 1
    out = jl.frame.to_map(np.array(data.qpos[qa : qa + 4]))
    np.testing.assert_allclose(quat.to_axis_angle(out)[1], np.pi / 6, atol=1e-12)
    pytest.importorskip("numba")
    with pytest.raises(ValueError, match=r"unsupported: 'shoulder' \(_ThirdParty\)"):
        JointLimits(model, _ThirdParty(), engine="numba")


def test_kind_must_be_declared_by_the_class():
    """An inherited kind does not count (a subclass may change correct); declaring it
    again opts in, and the kernels then read engine_params() alone."""
    pytest.importorskip("numba")
    from jointlimit.runtime import kernels

    class Sub(SwingCone):
        pass

    class Declared(SwingCone):
        kind = "cone"

    assert kernels.supported(SwingCone(30.0)) and kernels.supported(Declared(30.0))
    assert not kernels.supported(Sub(30.0)) and not kernels.supported(_ThirdParty())

    class Claims:  # a kind without engine_params is not enough
        kind = "cone"

    assert not kernels.supported(Claims())


def test_per_step_path_does_not_load_jax():
    """import jointlimit.runtime.attach and one apply with a cone, in a fresh process."""
    import subprocess
    import sys

    from jointlimit.som.maps import models_dir

    code = (
        "import sys, mujoco\n"
        "from jointlimit.runtime.attach import JointLimits\n"
        "from jointlimit.geometry.cone import SwingCone\n"
        "m = mujoco.MjModel.from_xml_path(sys.argv[1])\n"
        "for engine in ('python', 'auto'):\n"
        "    limits = JointLimits(m, SwingCone(30.0), engine=engine)\n"
        "    d = mujoco.MjData(m)\n"
        "    d.qpos[:4] = [0.6, 0.8, 0.0, 0.0]\n"
        "    assert limits.apply(d) == 1\n"
        "print(sorted(k for k in sys.modules if k == 'jax' or k.startswith('jax.')))\n"
    )
    arm = str(models_dir() / "arm.xml")
    out = subprocess.run(
        [sys.executable, "-c", code, arm], capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"threshold": "0.1"}, "threshold must be a finite number"),
        ({"threshold": True}, "threshold must be a finite number"),
        ({"onto": np.array(["core"])}, "onto must be one of"),
        ({"mode": np.array(["bisect"])}, "mode must be one of"),
        ({"twist": ["free"]}, "twist must be one of"),
    ],
)
def test_options_that_only_look_right_are_refused(kwargs, needle):
    """A string threshold (float() would read it), a bool, and arrays or lists holding a
    valid name (``in`` would compare them element by element) are refused by name."""
    from jointlimit.som.limiter import LimiterError
    from jointlimit.som.maps import default_map_path, load_map

    with pytest.raises(LimiterError, match=needle):
        SOMLimiter(load_map(default_map_path()), **kwargs)


def few_frame_map():
    """A map learned from 10 frames (8 trained on, 20 epochs): judged by its threshold alone, with
    nodes farther inside the unit ball than that threshold, whose own directions it
    does not accept."""
    from jointlimit.poses import PoseSeries, fit_recorded_map
    from jointlimit.som.network import SOMConfig

    q = np.random.default_rng(0).normal(size=(10, 4))
    q[:, 0] = np.abs(q[:, 0]) + 1.0
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    som, _ = fit_recorded_map(
        PoseSeries(quats=q), config=SOMConfig(rows=4, cols=4, epochs=20, seed=0), holdout=0.2
    )
    assert som.boundary is None
    return som


ONE_BALL = (
    '<mujoco><worldbody><body><joint name="b" type="ball"/><geom size="0.05"/></body>'
    "</worldbody></mujoco>"
)


@pytest.mark.parametrize("mode", ["bisect", "threshold"])
@pytest.mark.parametrize("method", ["discrete", "geometric"])
def test_a_threshold_correction_falls_back_on_a_node_its_threshold_reaches(mode, method):
    """An answer past every node's threshold ended at the winner's direction; where the
    winner lies farther from the unit sphere than the threshold, that direction is not
    valid either, and correct() gave poses is_valid() rejects (with violation() 0). It
    now falls back on the nearest node whose direction the threshold reaches, in the
    Python path (one pose and a batch) and the numba engine alike."""
    import mujoco

    from jointlimit.runtime.attach import JointLimits
    from jointlimit.som.output import OutputSpec

    som = few_frame_map()
    gap = 1.0 - np.linalg.norm(som.weights, axis=1)
    assert np.any(gap > som.threshold) and np.any(gap <= som.threshold)
    lim = SOMLimiter(som, OutputSpec(method), mode=mode)
    x = quat.normalize(np.random.default_rng(11).normal(size=(600, 4)))
    batch = lim.correct(x)
    assert lim.is_valid(batch).all()
    one = np.array([lim.correct(q) for q in x[:150]])
    np.testing.assert_allclose(one, batch[:150], rtol=0, atol=1e-12)
    got = {}
    for engine in ("numba", "python"):
        qpos, qvel = x.copy(), np.zeros((len(x), 3))
        JointLimits(mujoco.MjModel.from_xml_string(ONE_BALL), lim, engine=engine).apply_batch(
            qpos, qvel
        )
        got[engine] = qpos
    np.testing.assert_allclose(got["numba"], got["python"], rtol=0, atol=1e-12)
    assert lim.is_valid(got["numba"]).all()
