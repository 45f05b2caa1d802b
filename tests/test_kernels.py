"""The numba engine of JointLimits.apply (jointlimit.runtime.kernels) against the Python path.

Both engines must give the same qpos and qvel (to 1e-12; the kernels use the same
formulas, so the differences are rounding in the map's distance scans) and the same
number of moved joints, leave a joint the limiter accepts untouched bit for bit, raise
the same JointLimitError without writing anything, and follow the same trajectory.
"""

from __future__ import annotations

import sys
import zlib

import mujoco
import numpy as np
import pytest

pytest.importorskip("numba")

import jointlimit  # noqa: E402
from jointlimit import SOMLimiter, SwingCone  # noqa: E402
from jointlimit.geometry import quaternion as quat  # noqa: E402
from jointlimit.runtime.attach import JointLimitError, JointLimits  # noqa: E402
from jointlimit.som import maps  # noqa: E402
from jointlimit.som.output import OutputSpec  # noqa: E402

ARM_PATH = maps.models_dir() / "arm.xml"

try:  # tests/ on sys.path (pytest's default "prepend" import mode)
    from models_for_tests import TWO_BALLS_XML
except ImportError:  # tests/ imported as a package
    from tests.models_for_tests import TWO_BALLS_XML

SPECS = {
    "discrete": OutputSpec("discrete", 2),
    "average": OutputSpec("average", 2),
    "weighted-normalized": OutputSpec("weighted", 2, weighting="normalized"),
    "weighted-literal": OutputSpec("weighted", 2, weighting="literal"),
    "geometric-topological": OutputSpec("geometric", 2, geometric="topological"),
    "geometric-bounded": OutputSpec("geometric", 2, geometric="bounded"),
    "geometric-projection": OutputSpec("geometric", 2, geometric="projection"),
}
MODES = ("target", "threshold", "bisect")
TWISTS = ("zero", "free")


@pytest.fixture(autouse=True)
def no_callback_left():
    assert mujoco.get_mjcb_control() is None
    yield
    mujoco.set_mjcb_control(None)


@pytest.fixture(scope="module")
def arm():
    return mujoco.MjModel.from_xml_path(str(ARM_PATH))


@pytest.fixture(scope="module")
def two_balls():
    return mujoco.MjModel.from_xml_string(TWO_BALLS_XML)


@pytest.fixture(scope="module")
def som():
    return jointlimit.load_map(jointlimit.default_map_path())


def _limiter(som, name: str):
    """A limiter by test id: ``cone-<twist>`` or ``<spec>/<mode>/<twist>`` (with
    ``/threshold-only``: the map without its learned boundary)."""
    if name.startswith("cone-"):
        return SwingCone(45.0, twist=name.removeprefix("cone-"))
    spec, mode, twist, *rest = name.split("/")
    boundary = False if rest == ["threshold-only"] else None
    return SOMLimiter(som, SPECS[spec], mode=mode, twist=twist, boundary=boundary)


LIMITERS = ["cone-free", "cone-zero"] + [
    f"{s}/{m}/{t}" for s in SPECS for m in MODES for t in TWISTS
]


def _map_states(rng, n: int, axis) -> np.ndarray:
    """Map-frame orientations: a third inside the 45 deg cone, a third just outside,
    a third far outside; random azimuth, and twist (zero for half of them)."""
    theta = np.concatenate(
        [
            rng.uniform(0.0, 40.0, n // 3),
            rng.uniform(45.01, 48.0, n // 3),
            rng.uniform(60.0, 179.0, n - 2 * (n // 3)),
        ]
    )
    cone = SwingCone(45.0, axis=tuple(axis))
    swing = cone.from_polar(np.radians(theta), rng.uniform(-np.pi, np.pi, n))
    tw = np.where(rng.random(n) < 0.5, 0.0, rng.uniform(-np.pi, np.pi, n))
    twist = quat.from_axis_angle(np.broadcast_to(axis, (n, 3)), tw)
    return quat.multiply(swing, twist)


def _joint_states(rng, limits: JointLimits, n: int) -> np.ndarray:
    """``(n, njoints, 4)`` joint quaternions around each joint's limiter, with random
    sign and, for some, a non-unit scale (apply normalises)."""
    out = []
    for jl in limits.joints:
        axis = jointlimit.runtime.attach.limiter_axis(jl.limiter)
        q = jl.from_map(_map_states(rng, n, axis))
        q = q * rng.choice([-1.0, 1.0], size=(n, 1))
        q = q * np.where(rng.random((n, 1)) < 0.2, rng.uniform(0.5, 2.0, (n, 1)), 1.0)
        out.append(q[rng.permutation(n)])
    return np.stack(out, axis=1)


def _pair(model, limits, **kw):
    py = JointLimits(model, limits, engine="python", **kw)
    nb = JointLimits(model, limits, engine="numba", **kw)
    assert py.engine == "python" and nb.engine == "numba"
    return py, nb


def _compare(model, py, nb, states, rng):
    """Apply both engines to each state; check equality and untouched joints."""
    dp, dn = mujoco.MjData(model), mujoco.MjData(model)
    moved_total = 0
    for qs in states:
        qpos0 = rng.normal(size=model.nq)
        qvel0 = rng.normal(size=model.nv) * 3.0
        for qa, q in zip(py._qadr, qs, strict=True):
            qpos0[qa : qa + 4] = q
        for d in (dp, dn):
            d.qpos[:] = qpos0
            d.qvel[:] = qvel0
        mp, mn = py.apply(dp), nb.apply(dn)
        assert mp == mn
        moved_total += mp
        np.testing.assert_allclose(dn.qpos, dp.qpos, rtol=0, atol=1e-12)
        np.testing.assert_allclose(dn.qvel, dp.qvel, rtol=0, atol=1e-12)
        for qa, va in zip(py._qadr, py._vadr, strict=True):
            if np.array_equal(dp.qpos[qa : qa + 4], qpos0[qa : qa + 4]):  # left alone
                assert np.array_equal(dn.qpos[qa : qa + 4], qpos0[qa : qa + 4])
                assert np.array_equal(dn.qvel[va : va + 3], qvel0[va : va + 3])
    return moved_total


@pytest.mark.parametrize("name", LIMITERS)
def test_arm_matches_python(arm, som, name):
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    py, nb = _pair(arm, _limiter(som, name), joints="shoulder")
    moved = _compare(arm, py, nb, _joint_states(rng, py, 150), rng)
    assert moved > 0
    assert nb.corrections == py.corrections == moved


@pytest.mark.parametrize("name", LIMITERS)
def test_two_balls_match_python(two_balls, som, name):
    rng = np.random.default_rng(zlib.crc32(name.encode()) + 1)
    other = "cone-zero" if name != "cone-zero" else "cone-free"
    limits = {"hip_a": _limiter(som, name), "hip_b": _limiter(som, other)}
    neutral = {"hip_b": quat.normalize(np.array([0.9, 0.2, -0.3, 0.1]))}
    py, nb = _pair(two_balls, limits, neutral=neutral)
    assert _compare(two_balls, py, nb, _joint_states(rng, py, 100), rng) > 0


class _DeclaredCone:
    """A limiter from outside the library that declares the cone kind: the kernels run
    it from its engine_params() alone (the limiter protocol), the Python engine from its
    correct()."""

    kind = "cone"

    def __init__(self, cone: SwingCone):
        self._cone = cone
        self.axis = cone.axis_array * 3.0  # any length: read through limiter_axis
        self.holds_twist = cone.holds_twist

    def correct(self, q):
        return self._cone.correct(q)

    def is_valid(self, q):
        return self._cone.is_valid(q)

    def violation(self, q):
        return self._cone.violation(q)

    def engine_params(self):
        return self._cone.engine_params()


@pytest.mark.parametrize("twist", TWISTS)
def test_kernels_read_only_the_protocol(two_balls, twist):
    rng = np.random.default_rng(31)
    limits = {
        "hip_a": _DeclaredCone(SwingCone(35.0, axis=(0.0, 0.6, 0.8), twist=twist)),
        "hip_b": _DeclaredCone(SwingCone(50.0, twist=twist, tol_deg=0.5)),
    }
    py, nb = _pair(two_balls, limits, neutral={"hip_a": [0.9, 0.1, 0.3, -0.2]})
    assert _compare(two_balls, py, nb, _joint_states(rng, py, 100), rng) > 0


def test_shared_limiter_and_no_clip(two_balls, som):
    rng = np.random.default_rng(5)
    lim = SOMLimiter(som, mode="bisect", twist="free")
    py, nb = _pair(two_balls, lim, clip_velocity=False)
    _compare(two_balls, py, nb, _joint_states(rng, py, 60), rng)
    # switching the clip afterwards reaches the kernel too
    py.clip_velocity = nb.clip_velocity = True
    _compare(two_balls, py, nb, _joint_states(rng, py, 60), rng)


@pytest.mark.parametrize("method", ["weighted", "average", "geometric"])
@pytest.mark.parametrize("engine", ["python", "numba"])
def test_not_normalized_output_is_refused(arm, som, method, engine):
    """normalize=False answers are not unit quaternions (|q| 0.998 was written into a
    simulation's qpos): a joint's orientation must be one, in every engine."""
    from jointlimit.runtime.attach import LimitsSetupError

    spec = OutputSpec(method, 2, "literal", normalize=False)
    with pytest.raises(LimitsSetupError, match="normalize=False"):
        JointLimits(arm, SOMLimiter(som, spec, mode="threshold"), engine=engine)


def test_inside_the_cone_untouched(arm):
    rng = np.random.default_rng(3)
    for twist in TWISTS:
        nb = JointLimits(arm, SwingCone(45.0, twist=twist), engine="numba")
        jl = nb.joints[0]
        d = mujoco.MjData(arm)
        inside = _map_states(rng, 90, np.array([0.0, 0.0, 1.0]))[:30]
        if twist == "zero":  # pure swings: twist held at zero
            inside = quat.swing_twist(inside, np.array([0.0, 0.0, 1.0]))[0]
        for q in jl.from_map(inside):
            d.qpos[:4] = q * 1.5  # not unit: untouched means not normalised either
            d.qvel[:] = rng.normal(size=arm.nv)
            before = (d.qpos.copy(), d.qvel.copy())
            assert nb.apply(d) == 0
            assert np.array_equal(d.qpos, before[0]) and np.array_equal(d.qvel, before[1])


@pytest.mark.parametrize(
    "bad",
    [
        [np.nan, 0.0, 0.0, 1.0],
        [np.inf, 0.0, 0.0, 0.0],
        [0.0, 0.0, 0.0, 0.0],
        [1e-13, 0.0, 0.0, 0.0],
    ],
)
@pytest.mark.parametrize("which", ["cone", "som"])
def test_bad_quaternion_raises_and_writes_nothing(two_balls, som, bad, which):
    lim = SwingCone(30.0) if which == "cone" else SOMLimiter(som, twist="free")
    messages = []
    for engine in ("python", "numba"):
        limits = JointLimits(two_balls, lim, engine=engine)
        d = mujoco.MjData(two_balls)
        d.time = 0.25
        d.qpos[:4] = quat.from_axis_angle([1.0, 0.0, 0.0], 2.0)  # would be corrected
        d.qpos[4:] = bad
        d.qvel[:] = 1.0
        before = (d.qpos.copy(), d.qvel.copy())
        with pytest.raises(JointLimitError) as err:
            limits.apply(d)
        messages.append(str(err.value))
        np.testing.assert_array_equal(d.qpos, before[0])
        np.testing.assert_array_equal(d.qvel, before[1])
        assert limits.corrections == 0
    assert messages[0] == messages[1]
    assert "hip_b" in messages[1]


def test_bad_velocity_raises_and_writes_nothing(two_balls):
    messages = []
    for engine in ("python", "numba"):
        limits = JointLimits(two_balls, SwingCone(30.0), engine=engine)
        d = mujoco.MjData(two_balls)
        d.qpos[:4] = quat.from_axis_angle([1.0, 0.0, 0.0], 2.0)
        d.qpos[4:] = quat.from_axis_angle([0.0, 1.0, 0.0], 2.0)
        d.qvel[:] = 1.0
        d.qvel[4] = np.nan
        before = (d.qpos.copy(), d.qvel.copy())
        with pytest.raises(JointLimitError, match="non-finite angular velocity") as err:
            limits.apply(d)
        messages.append(str(err.value))
        np.testing.assert_array_equal(d.qpos, before[0])
        np.testing.assert_array_equal(d.qvel, before[1], strict=True)
    assert messages[0] == messages[1]


class _Custom:
    """A limiter the kernels do not know."""

    def correct(self, q):
        return np.asarray(q, dtype=np.float64)

    def is_valid(self, q):
        return np.ones(np.shape(q)[:-1], dtype=bool)

    def violation(self, q):
        return np.zeros(np.shape(q)[:-1])


class _SubCone(SwingCone):
    pass


def test_engine_selection(arm, two_balls, monkeypatch):
    assert JointLimits(arm, SwingCone(45.0)).engine == "numba"
    assert JointLimits(arm, SwingCone(45.0), engine="python").engine == "python"
    assert JointLimits(arm, _Custom()).engine == "python"
    mixed = {"hip_a": SwingCone(45.0), "hip_b": _SubCone(30.0)}
    assert JointLimits(two_balls, mixed).engine == "python"
    with pytest.raises(ValueError, match="SwingCone and SOMLimiter.*'hip_b' \\(_SubCone\\)"):
        JointLimits(two_balls, mixed, engine="numba")
    with pytest.raises(ValueError, match="unsupported: 'shoulder' \\(_Custom\\)"):
        JointLimits(arm, _Custom(), engine="numba")
    with pytest.raises(ValueError, match="engine must be one of"):
        JointLimits(arm, SwingCone(45.0), engine="fast")
    # without numba: auto falls back silently, numba says what is missing
    monkeypatch.delattr(jointlimit.runtime, "kernels", raising=False)
    monkeypatch.setitem(sys.modules, "jointlimit.runtime.kernels", None)
    assert JointLimits(arm, SwingCone(45.0)).engine == "python"
    with pytest.raises(ImportError, match="engine='numba' needs numba"):
        JointLimits(arm, SwingCone(45.0), engine="numba")


def _run(model, limits, steps: int, callback: bool = False):
    rng = np.random.default_rng(11)
    torques = rng.uniform(-40.0, 40.0, size=(steps // 50 + 1, 3))
    d = mujoco.MjData(model)
    qpos, qvel, moved = [], [], 0
    for k in range(steps):
        d.qfrc_applied[:3] = torques[k // 50]
        if callback:
            with limits.attached():
                mujoco.mj_step(model, d)
        else:
            mujoco.mj_step(model, d)
            moved += limits.apply(d)
        qpos.append(d.qpos.copy())
        qvel.append(d.qvel.copy())
    return np.array(qpos), np.array(qvel), moved + limits.corrections * callback


@pytest.mark.parametrize(
    "name,callback",
    [
        ("cone-free", False),
        ("cone-zero", False),
        ("geometric-topological/bisect/free", False),
        ("weighted-normalized/threshold/zero", False),
        ("geometric-topological/bisect/free", True),
    ],
)
def test_trajectory_matches_python(arm, som, name, callback):
    runs = [
        _run(arm, JointLimits(arm, _limiter(som, name), engine=e), 2000, callback)
        for e in ("python", "numba")
    ]
    (qp, vp, mp), (qn, vn, mn) = runs
    assert mp == mn and mp > 50  # the drive keeps hitting the limit
    np.testing.assert_allclose(qn, qp, rtol=0, atol=1e-9)
    np.testing.assert_allclose(vn, vp, rtol=0, atol=1e-9)


def test_batch_kernel_equals_python_batch():
    """apply_batch through the kernel equals the vectorised Python path."""
    jl = jointlimit
    model = mujoco.MjModel.from_xml_path(str(maps.models_dir() / "arm.xml"))
    som = jl.load_map(jl.default_map_path())
    rng = np.random.default_rng(21)
    for limiter in (
        jl.SwingCone(45.0, twist="free"),
        jl.SOMLimiter(som, jl.OutputSpec("geometric", 2), mode="bisect", twist="free"),
    ):
        qpos = np.tile(model.qpos0, (300, 1))
        qpos[:, :4] = jl.quaternion.normalize(rng.normal(size=(300, 4)))
        qvel = rng.normal(size=(300, model.nv))
        a_q, a_v, b_q, b_v = qpos.copy(), qvel.copy(), qpos.copy(), qvel.copy()
        fast = JointLimits(model, limiter, engine="numba")
        slow = JointLimits(model, limiter, engine="python")
        m_fast = fast.apply_batch(a_q, a_v)
        m_slow = slow.apply_batch(b_q, b_v)
        assert np.array_equal(m_fast, m_slow) and m_fast.any() and not m_fast.all()
        np.testing.assert_allclose(a_q, b_q, atol=1e-12)
        np.testing.assert_allclose(a_v, b_v, atol=1e-12)
        c_q = qpos.copy()
        assert np.array_equal(fast.apply_batch(c_q), m_slow)  # without velocities
        np.testing.assert_allclose(c_q, b_q, atol=1e-12)
    bad = np.tile(model.qpos0, (3, 1))
    bad[1, :4] = np.nan
    with pytest.raises(JointLimitError, match=r"simulations \[1\]"):
        JointLimits(model, jl.SwingCone(45.0), engine="numba").apply_batch(bad)


def _near_rim(rng, n: int, model) -> np.ndarray:
    """Shoulder states with swings of 35-55 degrees (the maps' rim is at 45) and random
    twist (zero for half of them: a twist-zero map's valid set), in qpos rows."""
    jl = jointlimit
    phi = rng.uniform(0.0, 2.0 * np.pi, n)
    axis = np.stack([np.cos(phi), np.sin(phi), np.zeros(n)], axis=-1)
    swing = jl.quaternion.from_axis_angle(axis, np.radians(rng.uniform(35.0, 55.0, n)))
    tw = np.where(np.arange(n) % 2 == 0, 0.0, rng.uniform(-1.0, 1.0, n))
    twist = jl.quaternion.from_axis_angle([0.0, 0.0, 1.0], tw)
    qpos = np.tile(model.qpos0, (n, 1))
    qpos[:, :4] = jl.quaternion.multiply(swing, twist)
    return qpos


@pytest.mark.parametrize(
    "name",
    [
        "geometric-topological/bisect/free",
        "geometric-topological/threshold/zero",
        "geometric-topological/bisect/free/threshold-only",
        "weighted-normalized/bisect/zero",
        "discrete/threshold/free",
    ],
)
def test_hints_change_nothing(arm, som, name):
    """The node hints only shortcut the search: with no hints (full scans), with random
    (even out-of-range) hints and with the hints a call on nearby states left (the
    validity shortcut and the winner search within the hint's ball, or within the ball
    of the hint's nearest listed node), every output is the same bit for bit."""
    from jointlimit.runtime import kernels as k

    limits = JointLimits(arm, _limiter(som, name), engine="numba")
    params = limits._kernel_params
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    qpos = _near_rim(rng, 400, arm)
    qvel = rng.normal(size=(400, arm.nv))
    nodes = len(params[2])
    outs = []
    for hints in ("none", "random", "left"):
        state, scratch = k.new_state(params[1], len(qpos))
        if hints == "random":
            state[:, k.S_HINT :: k.SI] = rng.integers(-3, nodes + 3, size=(len(qpos), 1))
        elif hints == "left":  # from a call on states 0-1 degree away: the local search
            nudge = jointlimit.geometry.quaternion.from_axis_angle(
                rng.normal(size=(len(qpos), 3)), np.radians(rng.uniform(0, 1, len(qpos)))
            )
            near = qpos.copy()
            near[:, :4] = jointlimit.geometry.quaternion.multiply(qpos[:, :4], nudge)
            k.apply_batch_kernel(near, qvel.copy(), *params, state, scratch)
        q, v = qpos.copy(), qvel.copy()
        assert k.apply_batch_kernel(q, v, *params, state, scratch) == (0, 0)
        outs.append((q, v, state[:, k.S_MOVED :: k.SI].copy()))
    moved = outs[0][2]
    assert moved.any() and not moved.all()
    for q, v, m in outs[1:]:
        np.testing.assert_array_equal(m, moved)
        np.testing.assert_array_equal(q, outs[0][0])
        np.testing.assert_array_equal(v, outs[0][1])


@pytest.mark.parametrize("engine", ["numba", "python"])
def test_batch_error_writes_nothing(arm, engine):
    limits = JointLimits(arm, SwingCone(30.0, twist="free"), engine=engine)
    rng = np.random.default_rng(4)
    qpos = _near_rim(rng, 50, arm)
    qvel = rng.normal(size=(50, arm.nv))
    qvel[37, :3] = np.inf  # a joint that needs correcting, with a bad velocity
    qpos[37, :4] = [0.5, 0.5, 0.5, 0.5]
    before = qpos.copy(), qvel.copy()
    with pytest.raises(
        JointLimitError, match="'shoulder', simulation 37: non-finite angular velocity"
    ):
        limits.apply_batch(qpos, qvel)
    np.testing.assert_array_equal(qpos, before[0])
    np.testing.assert_array_equal(qvel, before[1])
    assert limits.corrections == 0
    qvel[37, :3] = 0.0
    assert limits.apply_batch(qpos, qvel).sum() > 10  # the others did need correcting
