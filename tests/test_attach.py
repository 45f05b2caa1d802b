"""MuJoCo integration (jointlimit.runtime.attach): explicit, batch and control-callback modes.

Every test leaves MuJoCo's process-global control callback as it found it (None): the
autouse fixture below checks that and cleans up after a failing test.

Tolerances used against the swing limit (degrees past the half-angle):

* explicit mode (``apply`` after ``mj_step``), analytic cone: 1e-6 (the cone's tol_deg);
* explicit mode, the shipped map in bisect mode with twist free: 3 deg (the map's
  threshold band reaches about 2.7 deg past the 45 deg cone it was trained on);
* callback mode: the correction happens at the start of a step, so the end-of-step state
  may lie one step past the rim. We check (a) the corrected state the step started from,
  recovered exactly by integrating the end state backwards, lies within 1e-6 of the rim,
  and (b) each step's excess is at most that step's own swing rate times the time step.
  Under 80 N m random torques the swing rate of the arm reaches ~30 rad/s, i.e. up to
  ~3.5 deg per 2 ms step, so a fixed 0.5 deg bound would not hold; the overall cap is 5
  deg.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

import jointlimit
from jointlimit import SOMLimiter, SwingCone
from jointlimit.geometry import quaternion as quat
from jointlimit.runtime import attach as attach_mod
from jointlimit.runtime.attach import (
    AttachError,
    JointLimit,
    JointLimitError,
    JointLimits,
    compiling,
)
from jointlimit.som import maps

ARM_PATH = maps.models_dir() / "arm.xml"
ARM_NEUTRAL_DIRECTION = np.array([-0.433, -0.25, -0.866])

try:  # tests/ on sys.path (pytest's default "prepend" import mode)
    from models_for_tests import TWO_BALLS_XML
    from threads_for_tests import at_once
except ImportError:  # tests/ imported as a package
    from tests.models_for_tests import TWO_BALLS_XML
    from tests.threads_for_tests import at_once

HINGE_ONLY_XML = """
<mujoco model="hinges">
  <worldbody>
    <body name="link">
      <joint name="knee" type="hinge" axis="1 0 0"/>
      <geom type="capsule" size="0.03" fromto="0 0 0 0 0 -0.3"/>
    </body>
  </worldbody>
</mujoco>
"""

SMALL_BALL_XML = """
<mujoco model="small">
  <worldbody>
    <body name="b"><joint name="j" type="ball"/><geom size="0.1" pos="0 0 -0.2"/></body>
  </worldbody>
</mujoco>
"""


# ------------------------------------------------------------------------------ fixtures
@pytest.fixture(autouse=True)
def _restore_control_callback():
    """No callback before a test; after it, none left behind (and cleaned if there was)."""
    if mujoco.get_mjcb_control() is not None:
        mujoco.set_mjcb_control(None)
    yield
    leaked = mujoco.get_mjcb_control()
    mujoco.set_mjcb_control(None)
    disp = attach_mod._DISPATCHER
    stale = list(disp.limits.values())
    installed = disp.installed
    disp.limits.clear()
    disp.depth.clear()
    disp.threads.clear()
    disp.previous = None
    disp.installed = False
    disp._stages = {}
    disp._chained = False
    assert leaked is None, f"a control callback was left installed: {leaked!r}"
    assert not stale and not installed, f"the dispatcher still holds {stale!r}"


@pytest.fixture
def arm() -> mujoco.MjModel:
    """A fresh copy of the shipped arm (tests may change its options)."""
    return mujoco.MjModel.from_xml_path(str(ARM_PATH))


@pytest.fixture
def two_balls() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(TWO_BALLS_XML)


@pytest.fixture(scope="module")
def som():
    return jointlimit.load_map(jointlimit.default_map_path())


# ------------------------------------------------------------------------------- helpers
def random_push(d: mujoco.MjData, rng, torque: float = 80.0, dofs=slice(0, 3)) -> None:
    v = rng.normal(size=3)
    d.qfrc_applied[dofs] = torque * v / np.linalg.norm(v)


def angle_deg(a, b) -> np.ndarray:
    """Angle between 3-vectors (degrees), computed independently of the library."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, -1)))


def swing_of(jl: JointLimit, q) -> float:
    """Swing (degrees) of the limb from the joint's neutral direction, independently."""
    return float(angle_deg(quat.rotate(q, jl.limb_axis), jl.neutral_direction))


def step_start_state(m: mujoco.MjModel, d: mujoco.MjData) -> np.ndarray:
    """The qpos a (Euler/implicit) step integrated from: qpos_end - qvel_end * dt.

    With those integrators ``qpos_end = integratePos(qpos_start, qvel_end, dt)``, where
    qpos_start is what the control callback left, so this recovers the corrected state.
    """
    q = d.qpos.copy()
    mujoco.mj_integratePos(m, q, -d.qvel, m.opt.timestep)
    return q


def swing_rate_bound_deg(jl: JointLimit, omega, dt: float) -> float:
    """Largest swing change (degrees) one step of angular velocity ``omega`` can make."""
    return math.degrees(float(np.linalg.norm(np.cross(omega, jl.limb_axis))) * dt)


def outward_rate(jl: JointLimit, q, omega) -> np.ndarray:
    """Rate (rad/s) at which the limb direction moves away from the neutral direction."""
    q = np.asarray(q, float)
    d = quat.rotate(q, np.broadcast_to(jl.limb_axis, q.shape[:-1] + (3,)))
    n = jl.neutral_direction
    u = np.sum(d * n, -1)[..., None] * d - n
    u = u / np.linalg.norm(u, axis=-1, keepdims=True)
    ddot = np.cross(quat.rotate(q, omega), d)
    return np.sum(ddot * u, -1)


def random_quats(rng, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def near_rim_quats(jl: JointLimit, cone: SwingCone, rng, n: int) -> np.ndarray:
    """Joint orientations whose map-frame swing is near the cone's rim, with twist."""
    theta = np.radians(cone.half_angle_deg + rng.uniform(-3.0, 3.0, n))
    qm = cone.from_polar(theta, rng.uniform(-np.pi, np.pi, n))
    tw = quat.from_axis_angle(np.broadcast_to(cone.axis_array, (n, 3)), rng.uniform(-3, 3, n))
    q = jl.from_map(quat.multiply(qm, tw))
    return q * rng.choice([-1.0, 1.0], size=(n, 1))


class CountingLimiter:
    """A limiter delegating to a SwingCone and counting its correct() calls."""

    def __init__(self, cone: SwingCone):
        self.cone = cone
        self.axis = cone.axis
        self.calls = 0

    def correct(self, q):
        self.calls += 1
        return self.cone.correct(q)

    def is_valid(self, q):
        return self.cone.is_valid(q)

    def violation(self, q):
        return self.cone.violation(q)


class FailingLimiter:
    """A limiter whose correct() always raises."""

    def correct(self, q):
        raise RuntimeError("boom: the limiter broke")

    def is_valid(self, q):
        return np.ones(np.shape(q)[:-1], dtype=bool)

    def violation(self, q):
        return np.zeros(np.shape(q)[:-1])


# ---------------------------------------------- 1. large random torques stay in the cone
@pytest.mark.parametrize("seed", [0, 1])
def test_explicit_mode_holds_the_analytic_cone_under_large_random_torques(arm, seed):
    limits = JointLimits(arm, SwingCone(45.0, twist="free"))
    jl = limits.joints[0]
    d = mujoco.MjData(arm)
    rng = np.random.default_rng(seed)
    worst = 0.0
    for i in range(3000):
        if i % 25 == 0:
            random_push(d, rng)
        mujoco.mj_step(arm, d)
        limits.apply(d)
        worst = max(worst, float(jl.swing_deg(d.qpos[:4])))
        assert worst <= 45.0 + 1e-6, f"step {i}: swing {worst} deg"
    assert worst > 45.0 - 1e-3  # the push really reached the rim
    assert limits.corrections > 100


def test_random_torques_leave_the_cone_without_a_limiter(arm):
    """The torque schedule of these tests is strong enough to need the limiter."""
    jl = JointLimits(arm, SwingCone(45.0)).joints[0]
    d = mujoco.MjData(arm)
    rng = np.random.default_rng(0)
    worst = 0.0
    for i in range(3000):
        if i % 25 == 0:
            random_push(d, rng)
        mujoco.mj_step(arm, d)
        worst = max(worst, float(jl.swing_deg(d.qpos[:4])))
    assert worst > 90.0


def test_explicit_mode_holds_the_map_band_under_large_random_torques(arm, som):
    """Shipped map, bisect mode, twist free: the swing stays within 45 + 3 deg (its
    boundary's chords lie just inside the rim, where it holds the limb)."""
    lim = SOMLimiter(som, mode="bisect", twist="free")
    limits = JointLimits(arm, lim)
    jl = limits.joints[0]
    d = mujoco.MjData(arm)
    rng = np.random.default_rng(0)
    swings = []
    for i in range(3000):
        if i % 25 == 0:
            random_push(d, rng)
        mujoco.mj_step(arm, d)
        limits.apply(d)
        swings.append(float(jl.swing_deg(d.qpos[:4])))
    worst = max(swings)
    assert worst <= 45.0 + 3.0
    assert worst > 44.9  # pushed up to the boundary, a little inside the trained cone
    assert limits.corrections > 50


@pytest.mark.parametrize("seed", [0, 2])
def test_callback_mode_holds_the_cone_within_one_step(arm, seed):
    limits = JointLimits(arm, SwingCone(45.0, twist="free"))
    jl = limits.joints[0]
    d = mujoco.MjData(arm)
    rng = np.random.default_rng(seed)
    dt = arm.opt.timestep
    worst_end = worst_start = 0.0
    with limits.attached():
        for i in range(3000):
            if i % 25 == 0:
                random_push(d, rng)
            mujoco.mj_step(arm, d)
            end = float(jl.swing_deg(d.qpos[:4]))
            start = float(jl.swing_deg(step_start_state(arm, d)[:4]))
            allowance = swing_rate_bound_deg(jl, d.qvel[:3], dt) + 1e-6
            assert start <= 45.0 + 1e-6, f"step {i}: corrected state at {start} deg"
            assert end <= 45.0 + allowance, f"step {i}: {end} deg, allowance {allowance}"
            worst_end, worst_start = max(worst_end, end), max(worst_start, start)
    assert mujoco.get_mjcb_control() is None
    assert worst_end <= 45.0 + 5.0
    assert worst_start > 45.0 - 1e-3
    assert limits.corrections > 100


# ------------------------------------------------------- 2. valid motion is untouched
def test_valid_motion_is_bit_identical_with_and_without_the_cone(arm):
    limits = JointLimits(arm, SwingCone(45.0, twist="free"))
    jl = limits.joints[0]
    free, ruled, called = mujoco.MjData(arm), mujoco.MjData(arm), mujoco.MjData(arm)
    swings = []
    for i in range(1500):
        t = i * arm.opt.timestep
        tau = 1.0 * np.array([np.sin(2.0 * t), np.cos(1.3 * t), 0.5 * np.sin(0.7 * t)])
        for d in (free, ruled, called):
            d.qfrc_applied[:3] = tau
        mujoco.mj_step(arm, free)
        mujoco.mj_step(arm, ruled)
        assert limits.apply(ruled) == 0
        with limits.attached():
            mujoco.mj_step(arm, called)
        for d in (ruled, called):
            np.testing.assert_array_equal(d.qpos, free.qpos)
            np.testing.assert_array_equal(d.qvel, free.qvel)
        swings.append(float(jl.swing_deg(free.qpos[:4])))
    assert limits.corrections == 0
    assert max(swings) < 45.0
    assert max(swings) - min(swings) > 5.0  # the arm did move


# ------------------------------------------------------ 3. long run: no NaN, no blow-up
def test_hundred_thousand_steps_stay_finite_and_bounded(arm):
    arm.opt.enableflags |= mujoco.mjtEnableBit.mjENBL_ENERGY
    limits = JointLimits(arm, SwingCone(45.0, twist="free"))
    jl = limits.joints[0]
    d = mujoco.MjData(arm)
    rng = np.random.default_rng(7)
    tau_max = 80.0
    # Generous bound: |qvel| cannot exceed what the largest torque (applied plus the
    # gravity torque of the whole arm at full reach) sustains against the weakest damping;
    # the kinetic energy then is at most 0.5 * lambda_max(M) * that speed squared.
    reach = 0.75
    mass = float(arm.body_subtreemass[arm.body("upper_arm").id])
    tau_g = mass * 9.81 * reach
    w_bound = math.sqrt(arm.nv) * (tau_max + tau_g) / float(arm.dof_damping.min())
    mujoco.mj_forward(arm, d)
    full_m = np.zeros((arm.nv, arm.nv))
    mujoco.mj_fullM(arm, d, full_m)
    ke_bound = 0.5 * 2.0 * float(np.linalg.eigvalsh(full_m).max()) * w_bound**2
    ke_max = v_max = swing_max = 0.0
    for k in range(100_000 // 25):
        random_push(d, rng, tau_max)
        for _ in range(25):
            mujoco.mj_step(arm, d)
            limits.apply(d)
        ke = float(d.energy[1])
        assert math.isfinite(ke), f"block {k}: kinetic energy {ke}"
        ke_max = max(ke_max, ke)
        v_max = max(v_max, float(np.abs(d.qvel).max()))
        swing_max = max(swing_max, float(jl.swing_deg(d.qpos[:4])))
    assert np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))
    # data.energy agrees with 0.5 qvel^T M qvel at the final state
    mujoco.mj_forward(arm, d)
    mujoco.mj_fullM(arm, d, full_m)
    np.testing.assert_allclose(d.energy[1], 0.5 * d.qvel @ full_m @ d.qvel, rtol=1e-9)
    assert ke_max < ke_bound, (ke_max, ke_bound)
    assert v_max < w_bound, (v_max, w_bound)
    assert swing_max <= 45.0 + 1e-6
    assert limits.corrections > 1000


# ------------------------------------------ 4. two models, two limiters, one process
def test_two_models_attached_at_once_each_keep_their_own_cone():
    ma = mujoco.MjModel.from_xml_path(str(ARM_PATH))
    mb = mujoco.MjModel.from_xml_path(str(ARM_PATH))
    la = JointLimits(ma, SwingCone(30.0, twist="free"))
    lb = JointLimits(mb, SwingCone(60.0, twist="free"))
    ja, jb = la.joints[0], lb.joints[0]
    da, db = mujoco.MjData(ma), mujoco.MjData(mb)
    rng = np.random.default_rng(3)
    dt = ma.opt.timestep
    worst_a = worst_b = 0.0
    with la.attached():
        with lb.attached():
            for i in range(2000):
                if i % 25 == 0:
                    random_push(da, rng)
                    random_push(db, rng)
                mujoco.mj_step(ma, da)
                mujoco.mj_step(mb, db)
                sa = float(ja.swing_deg(step_start_state(ma, da)[:4]))
                sb = float(jb.swing_deg(step_start_state(mb, db)[:4]))
                assert sa <= 30.0 + 1e-6, f"step {i}: model A at {sa} deg"
                assert sb <= 60.0 + 1e-6, f"step {i}: model B at {sb} deg"
                ea = float(ja.swing_deg(da.qpos[:4]))
                eb = float(jb.swing_deg(db.qpos[:4]))
                assert ea <= 30.0 + swing_rate_bound_deg(ja, da.qvel[:3], dt) + 1e-6
                assert eb <= 60.0 + swing_rate_bound_deg(jb, db.qvel[:3], dt) + 1e-6
                worst_a, worst_b = max(worst_a, sa), max(worst_b, sb)
        # B left; A is still governed
        assert mujoco.get_mjcb_control() is attach_mod._DISPATCHER
    assert mujoco.get_mjcb_control() is None
    assert worst_a > 30.0 - 1e-3
    assert worst_b > 60.0 - 1e-3  # B was not held by A's 30 deg cone
    assert la.corrections > 0 and lb.corrections > 0


def test_a_second_limits_on_the_same_model_is_refused(arm):
    first = JointLimits(arm, SwingCone(45.0))
    second = JointLimits(arm, SwingCone(30.0))
    with first.attached():
        with pytest.raises(AttachError, match="already attached to this model"):
            with second.attached():
                pass  # pragma: no cover
        assert mujoco.get_mjcb_control() is attach_mod._DISPATCHER
    assert mujoco.get_mjcb_control() is None


# ------------------------------------------------------ 5. chaining a prior callback
@pytest.mark.parametrize(
    ("integrator", "per_step"),
    [(mujoco.mjtIntegrator.mjINT_IMPLICITFAST, 1), (mujoco.mjtIntegrator.mjINT_RK4, 4)],
)
def test_prior_callback_is_chained_and_restored(arm, integrator, per_step):
    arm.opt.integrator = integrator
    limits = JointLimits(arm, SwingCone(45.0, twist="free"))
    jl = limits.joints[0]
    seen = []

    def prior(m_, d_):
        assert m_ is arm
        seen.append((d_.time, swing_of(jl, d_.qpos[:4])))

    mujoco.set_mjcb_control(prior)
    try:
        d = mujoco.MjData(arm)
        d.qfrc_applied[:3] = [60.0, 25.0, 0.0]
        n = 300
        with limits.attached():
            assert mujoco.get_mjcb_control() is attach_mod._DISPATCHER
            for _ in range(n):
                mujoco.mj_step(arm, d)
        assert mujoco.get_mjcb_control() is prior
        assert len(seen) == per_step * n
        assert limits.corrections > 0
        # The prior callback runs after the correction: at each step's first call it sees
        # the corrected orientation.
        starts = [s for k, (_, s) in enumerate(seen) if k % per_step == 0]
        assert max(starts) <= 45.0 + 1e-6
        assert max(starts) > 45.0 - 1e-3
        # after the block, the prior callback alone runs again, and nothing is corrected
        before = limits.corrections
        mujoco.mj_step(arm, d)
        assert len(seen) == per_step * (n + 1)
        assert limits.corrections == before
    finally:
        mujoco.set_mjcb_control(None)


# ------------------------------------------------------------ 6. compiling while attached
def test_compiling_while_attached(arm):
    limits = JointLimits(arm, SwingCone(45.0, twist="free"))
    d = mujoco.MjData(arm)
    with limits.attached():
        # MuJoCo cannot compile while a Python control callback is installed ...
        with pytest.raises(ValueError, match="Python exception raised"):
            mujoco.MjModel.from_xml_string(SMALL_BALL_XML)
        # ... so compiling() suspends it.
        with compiling():
            assert mujoco.get_mjcb_control() is None
            other = mujoco.MjModel.from_xml_string(SMALL_BALL_XML)
        assert other.nq == 4
        assert mujoco.get_mjcb_control() is attach_mod._DISPATCHER
        # the limiter is still active: a push is corrected
        d.qfrc_applied[:3] = [60.0, 0.0, 0.0]
        for _ in range(500):
            mujoco.mj_step(arm, d)
        assert limits.corrections > 0
        assert limits.joints[0].swing_deg(step_start_state(arm, d)[:4]) <= 45.0 + 1e-6
    assert mujoco.get_mjcb_control() is None


def test_compiling_without_a_callback_is_harmless():
    with compiling():
        m = mujoco.MjModel.from_xml_string(SMALL_BALL_XML)
    assert m.nq == 4
    assert mujoco.get_mjcb_control() is None


# ------------------------------------------------------------ 7. an exception in the callback
@pytest.mark.parametrize("with_prior", [False, True])
def test_a_failing_limiter_raises_and_restores_the_callback(arm, with_prior):
    calls = []

    def prior(m_, d_):
        calls.append(d_.time)

    if with_prior:
        mujoco.set_mjcb_control(prior)
    try:
        limits = JointLimits(arm, FailingLimiter())
        d = mujoco.MjData(arm)
        with pytest.raises(JointLimitError, match="RuntimeError: boom: the limiter broke") as ei:
            with limits.attached():
                mujoco.mj_step(arm, d)
        assert "control callback failed" in str(ei.value)
        assert isinstance(ei.value.__cause__, RuntimeError)
        expected = prior if with_prior else None
        assert mujoco.get_mjcb_control() is expected
        assert not attach_mod._DISPATCHER.installed and not attach_mod._DISPATCHER.limits
        # a fresh attachment works again
        good = JointLimits(arm, SwingCone(45.0, twist="free"))
        d = mujoco.MjData(arm)
        d.qfrc_applied[:3] = [60.0, 0.0, 0.0]
        with good.attached():
            for _ in range(400):
                mujoco.mj_step(arm, d)
        assert good.corrections > 0
        assert good.joints[0].swing_deg(step_start_state(arm, d)[:4]) <= 45.0 + 1e-6
        assert mujoco.get_mjcb_control() is expected
        if with_prior:
            assert len(calls) == 400  # the failing step raised before chaining
    finally:
        mujoco.set_mjcb_control(None)


def test_a_failing_limiter_in_explicit_mode_propagates(arm):
    limits = JointLimits(arm, FailingLimiter())
    d = mujoco.MjData(arm)
    with pytest.raises(RuntimeError, match="boom"):
        limits.apply(d)


# ------------------------------------------------------------ 8. RK4: one correction a step
def test_rk4_corrects_exactly_once_per_step(arm):
    arm.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
    lim = CountingLimiter(SwingCone(45.0, twist="free"))
    limits = JointLimits(arm, lim)
    jl = limits.joints[0]
    d = mujoco.MjData(arm)
    d.qfrc_applied[:3] = [50.0, -30.0, 0.0]
    n = 400
    worst = 0.0
    with limits.attached():
        for _ in range(n):
            mujoco.mj_step(arm, d)
            worst = max(worst, float(jl.swing_deg(d.qpos[:4])))
    assert lim.calls == n
    assert limits.corrections > 0  # the push reached the rim
    assert worst <= 45.0 + 1.0


def test_rk4_two_datas_of_one_model_are_counted_separately(arm):
    arm.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
    lim = CountingLimiter(SwingCone(45.0, twist="free"))
    limits = JointLimits(arm, lim)
    d1, d2 = mujoco.MjData(arm), mujoco.MjData(arm)
    d1.qfrc_applied[:3] = [50.0, 0.0, 0.0]
    d2.qfrc_applied[:3] = [0.0, 50.0, 0.0]
    n = 200
    with limits.attached():
        for _ in range(n):
            mujoco.mj_step(arm, d1)
            mujoco.mj_step(arm, d2)
    assert lim.calls == 2 * n


# ------------------------------------------------------------ 9. two ball joints
def test_all_ball_joints_are_governed_by_default(two_balls):
    limits = JointLimits(two_balls, SwingCone(30.0))
    assert limits.joint_names == ["hip_a", "hip_b"]
    assert attach_mod.ball_joints(two_balls) == ["hip_a", "hip_b"]
    for jl in limits.joints:
        np.testing.assert_allclose(jl.limb_axis, [0.0, 0.0, -1.0], atol=1e-12)
    assert JointLimits(two_balls, SwingCone(30.0), joints="hip_b").joint_names == ["hip_b"]


def test_two_ball_joints_each_stay_in_their_own_cone(two_balls):
    neutral_b = quat.from_axis_angle([1.0, 0.0, 0.0], math.radians(40.0))
    limits = JointLimits(
        two_balls,
        {"hip_a": SwingCone(30.0, twist="free"), "hip_b": SwingCone(20.0, twist="free")},
        neutral={"hip_b": neutral_b},
    )
    ja, jb = limits.joints
    np.testing.assert_array_equal(ja.neutral, quat.identity())
    np.testing.assert_allclose(jb.neutral, neutral_b, atol=1e-15)
    # the swing of hip_b is measured from the rotated neutral direction
    rotated = quat.rotate(neutral_b, [0.0, 0.0, -1.0])
    np.testing.assert_allclose(jb.neutral_direction, rotated, atol=1e-12)
    assert angle_deg(jb.neutral_direction, [0.0, 0.0, -1.0]) == pytest.approx(40.0)
    d = mujoco.MjData(two_balls)
    mujoco.mj_forward(two_balls, d)
    # at qpos0 both limbs hang straight down: 40 deg off hip_b's neutral direction
    assert float(jb.swing_deg(d.qpos[4:8])) == pytest.approx(40.0)
    assert limits.apply(d) == 1  # hip_b only
    assert float(jb.swing_deg(d.qpos[4:8])) == pytest.approx(20.0, abs=1e-6)
    assert swing_of(jb, d.qpos[4:8]) == pytest.approx(20.0, abs=1e-6)
    np.testing.assert_array_equal(d.qpos[:4], [1.0, 0.0, 0.0, 0.0])
    # under random torques both stay in their own cones
    rng = np.random.default_rng(5)
    worst = [0.0, 0.0]
    for i in range(2000):
        if i % 25 == 0:
            random_push(d, rng, 20.0, slice(0, 3))
            random_push(d, rng, 20.0, slice(3, 6))
        mujoco.mj_step(two_balls, d)
        limits.apply(d)
        worst[0] = max(worst[0], swing_of(ja, d.qpos[0:4]))
        worst[1] = max(worst[1], swing_of(jb, d.qpos[4:8]))
    assert worst[0] <= 30.0 + 1e-6 and worst[0] > 30.0 - 1e-3
    assert worst[1] <= 20.0 + 1e-6 and worst[1] > 20.0 - 1e-3


def test_per_joint_limb_axis_is_honoured(two_balls):
    limits = JointLimits(
        two_balls, SwingCone(30.0, twist="free"), limb_axis={"hip_a": [1.0, 0.0, 0.0]}
    )
    ja, jb = limits.joints
    np.testing.assert_allclose(ja.limb_axis, [1.0, 0.0, 0.0])
    np.testing.assert_allclose(jb.limb_axis, [0.0, 0.0, -1.0], atol=1e-12)
    # a 50 deg rotation about x swings -z by 50 deg but only twists the +x limb axis
    qx = quat.from_axis_angle([1.0, 0.0, 0.0], math.radians(50.0))
    assert float(ja.swing_deg(qx)) == pytest.approx(0.0, abs=1e-9)
    assert float(jb.swing_deg(qx)) == pytest.approx(50.0)
    d = mujoco.MjData(two_balls)
    d.qpos[0:4] = qx
    d.qpos[4:8] = qx
    assert limits.apply(d) == 1
    np.testing.assert_array_equal(d.qpos[0:4], qx)
    assert float(jb.swing_deg(d.qpos[4:8])) == pytest.approx(30.0, abs=1e-6)


def test_custom_numerics_set_the_frames_of_the_shipped_arm(arm):
    jl = JointLimits(arm, SwingCone(45.0)).joints[0]
    np.testing.assert_allclose(jl.limb_axis, [0.0, 0.0, -1.0])
    np.testing.assert_allclose(jl.neutral, [0.965926, -0.129410, 0.224144, 0.0], atol=1e-6)
    # explicit arguments override the numerics
    jl2 = JointLimits(arm, SwingCone(45.0), neutral=quat.identity()).joints[0]
    np.testing.assert_allclose(jl2.neutral_direction, [0.0, 0.0, -1.0], atol=1e-12)


# ------------------------------------------------------------ 10. clear errors
def test_unknown_joint_lists_the_models_joints(arm):
    with pytest.raises(ValueError, match="unknown joint 'wrist'") as ei:
        JointLimits(arm, SwingCone(45.0), joints=["wrist"])
    assert "shoulder (ball)" in str(ei.value) and "elbow (hinge)" in str(ei.value)
    with pytest.raises(ValueError, match="unknown joint 'wrist'"):
        JointLimits(arm, {"wrist": SwingCone(45.0)})


def test_a_hinge_joint_is_refused(arm):
    with pytest.raises(ValueError, match="'elbow' is not a ball joint; ball joints: shoulder"):
        JointLimits(arm, SwingCone(45.0), joints="elbow")


def test_a_model_without_ball_joints_is_refused():
    m = mujoco.MjModel.from_xml_string(HINGE_ONLY_XML)
    with pytest.raises(ValueError, match="no ball joints") as ei:
        JointLimits(m, SwingCone(45.0))
    assert "knee (hinge)" in str(ei.value)


def test_other_argument_errors(arm):
    with pytest.raises(TypeError, match="limiter must implement correct/is_valid/violation"):
        JointLimits(arm, object())
    with pytest.raises(TypeError, match="'shoulder'"):
        JointLimits(arm, {"shoulder": "a cone"})
    with pytest.raises(TypeError, match="MjModel"):
        JointLimits("arm.xml", SwingCone(45.0))
    with pytest.raises(ValueError, match="joints= only with a single limiter"):
        JointLimits(arm, {"shoulder": SwingCone(45.0)}, joints="shoulder")
    with pytest.raises(ValueError, match="joint 'shoulder' is named twice"):
        JointLimits(arm, SwingCone(45.0), joints=["shoulder", "shoulder"])
    with pytest.raises(ValueError, match="no joints selected: the mapping .* is empty"):
        JointLimits(arm, {})
    with pytest.raises(ValueError, match="limb_axis"):
        JointLimits(arm, SwingCone(45.0), limb_axis=[0.0, 0.0, 0.0])


@pytest.mark.parametrize("bad", ["nan", "inf", "zero"])
def test_a_broken_orientation_raises_and_writes_nothing(arm, bad):
    limits = JointLimits(arm, SwingCone(45.0))
    d = mujoco.MjData(arm)
    d.qpos[:4] = {"nan": np.nan, "inf": np.inf, "zero": 0.0}[bad]
    d.qpos[4] = 0.3
    d.qvel[:] = [1.0, 2.0, 3.0, 4.0]
    qpos, qvel = d.qpos.copy(), d.qvel.copy()
    message = "zero quaternion" if bad == "zero" else "non-finite orientation"
    with pytest.raises(JointLimitError, match=f"joint 'shoulder' has a {message}"):
        limits.apply(d)
    np.testing.assert_array_equal(d.qpos, qpos)
    np.testing.assert_array_equal(d.qvel, qvel)
    assert limits.corrections == 0


def test_a_broken_joint_stops_apply_before_any_joint_is_written(two_balls):
    limits = JointLimits(two_balls, SwingCone(20.0))
    d = mujoco.MjData(two_balls)
    d.qpos[0:4] = quat.from_axis_angle([1.0, 0.0, 0.0], math.radians(50.0))  # outside
    d.qpos[4:8] = np.nan
    d.qvel[:3] = [3.0, 0.0, 0.0]
    qpos, qvel = d.qpos.copy(), d.qvel.copy()
    with pytest.raises(JointLimitError, match="'hip_b'"):
        limits.apply(d)
    np.testing.assert_array_equal(d.qpos, qpos)
    np.testing.assert_array_equal(d.qvel, qvel)
    assert limits.corrections == 0


def test_a_non_finite_velocity_raises_when_clipping(arm):
    limits = JointLimits(arm, SwingCone(45.0))
    d = mujoco.MjData(arm)
    d.qpos[:4] = quat.from_axis_angle([1.0, 0.0, 0.0], math.radians(100.0))
    d.qvel[1] = np.nan
    qpos = d.qpos.copy()
    with pytest.raises(JointLimitError, match="'shoulder' has a non-finite angular velocity"):
        limits.apply(d)
    np.testing.assert_array_equal(d.qpos, qpos)


def test_the_callback_surfaces_a_broken_orientation(arm):
    limits = JointLimits(arm, SwingCone(45.0))
    d = mujoco.MjData(arm)
    mujoco.mj_forward(arm, d)
    d.qpos[:4] = np.nan
    with limits.attached():
        with pytest.raises(JointLimitError, match="'shoulder' has a non-finite orientation"):
            mujoco.mj_forward(arm, d)
    assert mujoco.get_mjcb_control() is None


def test_apply_batch_checks_shapes_and_values(arm):
    limits = JointLimits(arm, SwingCone(45.0))
    nq, nv = arm.nq, arm.nv
    qpos = np.tile(arm.qpos0, (3, 1))
    with pytest.raises(ValueError, match=rf"qpos must have shape \(nsim, {nq}\)"):
        limits.apply_batch(np.zeros((3, nq + 1)))
    with pytest.raises(ValueError, match="qpos must have shape"):
        limits.apply_batch(np.zeros(nq))
    with pytest.raises(ValueError, match=rf"qvel must have shape \(3, {nv}\)"):
        limits.apply_batch(qpos, np.zeros((3, nv + 1)))
    with pytest.raises(ValueError, match="qvel must have shape"):
        limits.apply_batch(qpos, np.zeros((2, nv)))
    with pytest.raises(ValueError, match="qvel must have shape"):
        limits.apply_batch(qpos, np.zeros(nv))
    bad = qpos.copy()
    bad[1, :4] = np.nan
    with pytest.raises(JointLimitError, match=r"'shoulder'.*simulations \[1\]"):
        limits.apply_batch(bad)
    bad[1, :4] = 0.0
    with pytest.raises(JointLimitError, match=r"'shoulder', simulations \[1\]: zero quaternion"):
        limits.apply_batch(bad)


# ------------------------------------------------------------ 11. apply_batch
def _random_states(limits: JointLimits, rng, nsim: int):
    m = limits.model
    by_name = {jl.joint: jl for jl in limits.joints}
    datas = []
    for _ in range(nsim):
        d = mujoco.MjData(m)
        for j in range(m.njnt):
            qa, va = m.jnt_qposadr[j], m.jnt_dofadr[j]
            if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_BALL:
                # random orientations, and pure swings near the neutral pose (valid for
                # a limiter holding twist at zero too)
                jl = by_name[attach_mod._joint_name(m, j)]
                if rng.random() < 0.3:
                    cone = SwingCone(45.0, axis=tuple(attach_mod.limiter_axis(jl.limiter)))
                    q = jl.from_map(cone.from_polar(rng.uniform(0, 0.6), rng.uniform(-3, 3)))
                else:
                    q = random_quats(rng, 1)[0]
                d.qpos[qa : qa + 4] = q * (1.0 + rng.uniform(-1e-9, 1e-9))
                d.qvel[va : va + 3] = rng.normal(scale=3.0, size=3)
            else:
                d.qpos[qa] = rng.uniform(0.0, 2.5)
                d.qvel[va] = rng.normal()
        datas.append(d)
    return datas


@pytest.mark.parametrize(
    "make",
    [
        lambda som: SwingCone(45.0),
        lambda som: SwingCone(45.0, twist="free"),
        lambda som: SOMLimiter(som, mode="bisect", twist="free"),
        lambda som: SOMLimiter(som, mode="threshold"),
    ],
    ids=["cone-zero", "cone-free", "som-bisect-free", "som-threshold-zero"],
)
@pytest.mark.parametrize("model", ["arm", "two_balls"])
def test_apply_batch_equals_apply_one_by_one(request, som, make, model):
    m = request.getfixturevalue(model)
    lim = make(som)
    limits = JointLimits(m, lim)
    rng = np.random.default_rng(11)
    datas = _random_states(limits, rng, 40)
    qpos = np.array([d.qpos for d in datas])
    qvel = np.array([d.qvel for d in datas])
    moved = limits.apply_batch(qpos, qvel)
    assert moved.shape == (40, len(limits.joints)) and moved.dtype == bool
    one = JointLimits(m, lim)
    for i, d in enumerate(datas):
        assert one.apply(d) == int(moved[i].sum())
        np.testing.assert_allclose(qpos[i], d.qpos, rtol=0, atol=1e-12)
        np.testing.assert_allclose(qvel[i], d.qvel, rtol=0, atol=1e-12)
    assert 0 < moved.sum() < moved.size  # some states needed a correction, some did not
    assert limits.corrections == one.corrections == int(moved.sum())


def test_apply_batch_without_velocities_leaves_none(arm):
    limits = JointLimits(arm, SwingCone(45.0))
    rng = np.random.default_rng(1)
    qpos = np.array([d.qpos for d in _random_states(limits, rng, 20)])
    before = qpos.copy()
    moved = limits.apply_batch(qpos)[:, 0]
    assert moved.any()
    np.testing.assert_array_equal(qpos[~moved], before[~moved])
    assert np.all(limits.joints[0].swing_deg(qpos[:, :4]) <= 45.0 + 1e-6)


def test_mujoco_batch_stays_in_the_cone(arm):
    batch = pytest.importorskip("mujoco.batch")
    Batch = batch.Batch

    nsim = 16
    limits = JointLimits(arm, SwingCone(45.0, twist="free"))
    jl = limits.joints[0]
    b = Batch(arm, nsim=nsim, nthread=1)
    qpos, qvel, qfrc = b.bind("qpos"), b.bind("qvel"), b.bind("qfrc_applied")
    rng = np.random.default_rng(4)
    dt = arm.opt.timestep
    moved_any = np.zeros(nsim, dtype=bool)
    for i in range(800):
        if i % 25 == 0:
            v = rng.normal(size=(nsim, 3))
            qfrc[:, :3] = 80.0 * v / np.linalg.norm(v, axis=-1, keepdims=True)
        b.step()
        # the step started from the previous correction: at most one step past the rim
        w = np.linalg.norm(np.cross(qvel[:, :3], jl.limb_axis), axis=-1)
        assert np.all(jl.swing_deg(qpos[:, :4]) <= 45.0 + np.degrees(w * dt) + 1e-6)
        moved_any |= limits.apply_batch(qpos, qvel)[:, 0]
        assert np.all(jl.swing_deg(qpos[:, :4]) <= 45.0 + 1e-6), f"step {i}"
    assert np.all(np.isfinite(qpos)) and np.all(np.isfinite(qvel))
    assert moved_any.sum() >= nsim // 2


# ------------------------------------------------------------ 12. the velocity clip
@pytest.mark.parametrize("twist", ["free", "zero"])
def test_velocity_clip_removes_only_the_outward_rate(arm, twist):
    cone = SwingCone(45.0, twist=twist)
    jl = JointLimits(arm, cone).joints[0]
    rng = np.random.default_rng(2)
    n = 500
    theta = np.full(n, cone.half_angle)
    qm = cone.from_polar(theta, rng.uniform(-np.pi, np.pi, n))
    if twist == "free":
        tw = quat.from_axis_angle(np.broadcast_to(cone.axis_array, (n, 3)), rng.uniform(-3, 3, n))
        qm = quat.multiply(qm, tw)
    q = jl.from_map(qm)  # on the rim
    omega = rng.normal(scale=5.0, size=(n, 3))
    out = jl.clip_velocity(q, omega)
    before, after = outward_rate(jl, q, omega), outward_rate(jl, q, out)
    assert np.all(after <= 1e-12)
    np.testing.assert_allclose(after[before > 0], 0.0, atol=1e-12)
    # the tangential rate of the limb is kept
    d = quat.rotate(q, np.broadcast_to(jl.limb_axis, (n, 3)))
    tangent = np.cross(d, jl.neutral_direction)
    tangent /= np.linalg.norm(tangent, axis=-1, keepdims=True)

    def rate_along(w, t):
        return np.sum(np.cross(quat.rotate(q, w), d) * t, -1)

    np.testing.assert_allclose(rate_along(out, tangent), rate_along(omega, tangent), atol=1e-12)
    twist_in = np.sum(quat.rotate(q, omega) * d, -1)
    twist_out = np.sum(quat.rotate(q, out) * d, -1)
    if twist == "free":
        # inward motion is left alone altogether; twist rate is kept
        inward = before <= 0
        assert inward.any() and (~inward).any()
        np.testing.assert_allclose(out[inward], omega[inward], rtol=0, atol=1e-12)
        np.testing.assert_allclose(twist_out, twist_in, atol=1e-12)
    else:
        np.testing.assert_allclose(twist_out, 0.0, atol=1e-12)
    # float path == vectorised path
    for qi, wi, oi in zip(q[:100], omega[:100], out[:100], strict=True):
        np.testing.assert_allclose(
            jl.clip_velocity_one(tuple(qi), tuple(wi)), oi, rtol=0, atol=1e-12
        )


def test_apply_clips_outward_velocity_at_the_rim_and_keeps_inward(arm):
    limits = JointLimits(arm, SwingCone(45.0, twist="free"))
    jl = limits.joints[0]
    d = mujoco.MjData(arm)
    d.qfrc_applied[:3] = [60.0, 20.0, 0.0]
    corrected = 0
    for _ in range(600):
        mujoco.mj_step(arm, d)
        if limits.apply(d):
            corrected += 1
            assert outward_rate(jl, d.qpos[:4], d.qvel[:3]) <= 1e-9
            assert float(jl.swing_deg(d.qpos[:4])) == pytest.approx(45.0, abs=1e-6)
    assert corrected > 10
    # an orientation outside the cone moving inward keeps its velocity
    q_out = jl.from_map(SwingCone(45.0).from_polar(math.radians(50.0), 0.3))
    target = jl.correct(q_out)
    rim_dir = quat.rotate(target, jl.limb_axis)
    inward_axis = quat.cross(rim_dir, jl.neutral_direction)  # rotating about it: inward
    w_child = quat.rotate(quat.conjugate(target), 2.0 * inward_axis / np.linalg.norm(inward_axis))
    w_child = w_child + 1.5 * jl.limb_axis  # plus some twist
    assert outward_rate(jl, target, w_child) < -1.0
    d.qpos[:4] = q_out
    d.qvel[:3] = w_child
    assert limits.apply(d) == 1
    np.testing.assert_allclose(d.qvel[:3], w_child, rtol=0, atol=1e-12)
    np.testing.assert_allclose(d.qpos[:4], target, rtol=0, atol=1e-12)
    # without clip_velocity nothing but qpos changes
    raw = JointLimits(arm, SwingCone(45.0, twist="free"), clip_velocity=False)
    d.qpos[:4] = q_out
    d.qvel[:3] = -w_child  # outward
    assert raw.apply(d) == 1
    np.testing.assert_array_equal(d.qvel[:3], -w_child)


@pytest.mark.parametrize(
    "make",
    [
        lambda som: SwingCone(45.0),
        lambda som: SwingCone(45.0, twist="free"),
        lambda som: SOMLimiter(som, mode="bisect", twist="free"),
        lambda som: SOMLimiter(som, mode="bisect"),
        lambda som: SOMLimiter(som, mode="threshold", twist="free"),
        lambda som: SOMLimiter(som, mode="target"),
    ],
    ids=["cone-zero", "cone-free", "som-bisect-free", "som-bisect", "som-threshold", "target"],
)
def test_single_float_paths_equal_the_vectorised_ones(arm, som, make):
    lim = make(som)
    jl = JointLimits(arm, lim).joints[0]
    rng = np.random.default_rng(9)
    cone = SwingCone(45.0)
    swings = jl.from_map(cone.from_polar(rng.uniform(0.0, 0.7, 50), rng.uniform(-3, 3, 50)))
    q = np.concatenate([random_quats(rng, 100), near_rim_quats(jl, cone, rng, 100), swings])
    omega = rng.normal(scale=4.0, size=(len(q), 3))
    batch = jl.correct(q)
    vel = jl.clip_velocity(batch, omega)
    unchanged = 0
    for i in range(len(q)):
        one = jl.correct_one(tuple(q[i]))
        if one is None:
            unchanged += 1
            np.testing.assert_array_equal(batch[i], q[i])
        else:
            np.testing.assert_allclose(one, batch[i], rtol=0, atol=1e-12)
            assert np.dot(one, q[i]) >= 0.0  # same hemisphere as the input
        v1 = jl.clip_velocity_one(tuple(batch[i]), tuple(omega[i]))
        np.testing.assert_allclose(v1, vel[i], rtol=0, atol=1e-12)
    if not (isinstance(lim, SOMLimiter) and lim.mode == "target"):
        assert 0 < unchanged < len(q)


# ------------------------------------------------------------ 13. frames
def test_arm_frames(arm):
    cone = SwingCone(45.0)
    jl = JointLimits(arm, cone).joints[0]
    np.testing.assert_allclose(jl.neutral_direction, ARM_NEUTRAL_DIRECTION, atol=1e-3)
    rng = np.random.default_rng(6)
    q = random_quats(rng, 300)
    np.testing.assert_allclose(jl.from_map(jl.to_map(q)), q, rtol=0, atol=1e-12)
    np.testing.assert_allclose(jl.to_map(jl.from_map(q)), q, rtol=0, atol=1e-12)
    # the swing measured in the map frame is the joint's swing from its neutral direction
    np.testing.assert_allclose(
        np.degrees(cone.swing_angle(jl.to_map(q))), jl.swing_deg(q), rtol=0, atol=1e-9
    )
    np.testing.assert_allclose(
        jl.swing_deg(q),
        angle_deg(quat.rotate(q, np.broadcast_to(jl.limb_axis, (300, 3))), jl.neutral_direction),
        atol=1e-9,
    )
    # the neutral orientation maps to the identity; the hanging arm is 30 deg off centre
    np.testing.assert_allclose(quat.canonical(jl.to_map(jl.neutral)), quat.identity(), atol=1e-12)
    assert float(jl.swing_deg(quat.identity())) == pytest.approx(30.0, abs=0.01)
    # twist about the limb in the joint frame is twist about the map's axis
    tw = quat.from_axis_angle(jl.limb_axis, 0.7)
    qm = jl.to_map(quat.multiply(jl.neutral, tw))
    _, twist = quat.swing_twist(qm, cone.axis_array)
    assert float(np.degrees(quat.geodesic_angle(twist, qm))) == pytest.approx(0.0, abs=1e-9)
    assert float(np.degrees(cone.swing_angle(qm))) == pytest.approx(0.0, abs=1e-6)


def test_attach_shorthand(arm):
    limits = attach_mod.attach(arm, SwingCone(45.0))
    assert isinstance(limits, JointLimits)
    assert limits.joint_names == ["shoulder"]
    assert repr(limits) == "JointLimits(shoulder)"


class NaNLimiter(CountingLimiter):
    """A broken limiter: NaN for every orientation outside its cone."""

    def correct(self, q):
        out = self.cone.correct(q)
        return np.where(self.cone.is_valid(q)[..., None], out, np.nan)


def test_apply_batch_refuses_a_limiter_that_returns_nan(arm):
    limits = JointLimits(arm, NaNLimiter(SwingCone(30.0, twist="free")))
    assert limits.engine == "python"
    qpos = np.tile(arm.qpos0, (5, 1))
    qpos[:, :4] = limits.joints[0].neutral  # the cone's centre
    qpos[3, :4] = [0.5, 0.5, 0.5, 0.5]  # outside: the limiter answers NaN
    qvel = np.zeros((5, arm.nv))
    before = qpos.copy()
    with pytest.raises(
        JointLimitError, match="simulation 3: non-finite orientation from its limiter"
    ):
        limits.apply_batch(qpos, qvel)
    np.testing.assert_array_equal(qpos, before)
    assert np.all(np.isfinite(qvel))


class ScaledLimiter(CountingLimiter):
    """A broken limiter: its cone's answers times ``scale`` (0: the zero quaternion)."""

    def __init__(self, cone, scale):
        super().__init__(cone)
        self.scale = scale

    def correct(self, q):
        out = self.cone.correct(q)
        return np.where(self.cone.is_valid(q)[..., None], out, self.scale * out)


@pytest.mark.parametrize("scale", [0.0, 1e-200, 0.3, 0.999, 1.0 + 2e-6, 1.4, 3.0, 1e300])
def test_a_limiter_answer_that_is_no_unit_quaternion_is_refused_and_nothing_written(arm, scale):
    """A user limiter answering the zero quaternion (or 3 q) had it written into qpos by
    apply and apply_batch, where a NaN answer was refused; a scaled answer also turned
    the velocity clip (1.4 q added speed). Only answers of length 1 within ANSWER_SLACK
    are written."""
    limits = JointLimits(arm, ScaledLimiter(SwingCone(30.0, twist="free"), scale))
    assert limits.engine == "python"
    data = mujoco.MjData(arm)
    data.qpos[:4] = [0.5, 0.5, 0.5, 0.5]  # outside
    before = data.qpos.copy()
    with pytest.raises(JointLimitError, match="or one whose length is not 1 within 1e-06"):
        limits.apply(data)
    np.testing.assert_array_equal(data.qpos, before)
    qpos = np.tile(before, (3, 1))
    qpos[0, :4] = limits.joints[0].neutral  # inside: left alone
    with pytest.raises(JointLimitError, match="simulation 1: non-finite orientation"):
        limits.apply_batch(qpos)
    np.testing.assert_array_equal(qpos[1:], np.tile(before, (2, 1)))
    assert limits.corrections == 0


def test_a_limiter_answer_of_unit_length_within_the_slack_is_written_as_given(arm):
    limits = JointLimits(arm, ScaledLimiter(SwingCone(30.0, twist="free"), 1.0 + 5e-7))
    data = mujoco.MjData(arm)
    data.qpos[:4] = [0.5, 0.5, 0.5, 0.5]
    assert limits.apply(data) == 1
    assert np.linalg.norm(data.qpos[:4]) == pytest.approx(1.0 + 5e-7, abs=1e-12)


class InPlaceLimiter(CountingLimiter):
    """Writes its answer into the array it is given and returns that array."""

    def correct(self, q):
        q[...] = self.cone.correct(q)
        return q


def test_a_limiter_that_answers_in_the_array_it_was_given_corrects_in_every_path(arm):
    """apply_batch compared the answer with the very array the limiter had overwritten,
    so it read 'not moved' and left the joint outside; apply corrected it."""
    cone = SwingCone(20.0, twist="free")
    limits = JointLimits(arm, InPlaceLimiter(cone))
    data = mujoco.MjData(arm)
    data.qpos[:4] = quat.from_axis_angle([1.0, 0.0, 0.0], np.deg2rad(80.0))
    qpos = np.tile(data.qpos, (2, 1))
    moved = limits.apply_batch(qpos)
    assert moved.all()
    assert limits.apply(data) == 1
    np.testing.assert_allclose(qpos[0], data.qpos, atol=1e-12)
    assert np.all(cone.is_valid(limits.joints[0].to_map(qpos[:, :4])))


@pytest.mark.parametrize(
    ("answer", "message"),
    [
        (lambda out: out[..., :3], r"answered shape \(3,\) for orientations of shape \(4,\)"),
        (lambda out: np.concatenate([out, out[..., :1]], -1), "answered shape"),
        (lambda out: None, r"answered shape \(\) for orientations"),
        (lambda out: "wxyz", "answered a str, not an array of quaternions"),
    ],
)
def test_a_limiter_answer_of_another_shape_or_type_is_the_library_s_error(arm, answer, message):
    """Malformed answers ended in IndexError, ValueError or AttributeError from apply and
    apply_batch (a list was taken by one and not the other)."""

    class Odd(CountingLimiter):
        def correct(self, q):
            return answer(self.cone.correct(q))

    limits = JointLimits(arm, Odd(SwingCone(20.0, twist="free")))
    data = mujoco.MjData(arm)
    data.qpos[:4] = quat.from_axis_angle([1.0, 0.0, 0.0], np.deg2rad(80.0))
    before = data.qpos.copy()
    with pytest.raises(JointLimitError, match="joint 'shoulder': its limiter's correct"):
        limits.apply(data)
    qpos = np.tile(before, (2, 1))
    with pytest.raises(JointLimitError, match="joint 'shoulder': its limiter's correct"):
        limits.apply_batch(qpos)
    np.testing.assert_array_equal(data.qpos, before)
    np.testing.assert_array_equal(qpos, np.tile(before, (2, 1)))


def test_a_limiter_answering_lists_is_taken_by_every_path(arm):
    class Listed(CountingLimiter):
        def correct(self, q):
            return self.cone.correct(q).tolist()

    limits = JointLimits(arm, Listed(SwingCone(20.0, twist="free")))
    data = mujoco.MjData(arm)
    data.qpos[:4] = quat.from_axis_angle([1.0, 0.0, 0.0], np.deg2rad(80.0))
    qpos = np.tile(data.qpos, (2, 1))
    assert limits.apply_batch(qpos).all() and limits.apply(data) == 1
    np.testing.assert_allclose(qpos[1], data.qpos, atol=1e-12)


# -------------------------------------------- overflowing frames, overflowing orientations
def test_an_overflowing_neutral_or_limb_axis_still_limits(arm):
    """Neutral orientations and limb axes with entries near 1e308 give the frame of the
    same direction at ordinary size (they used to normalise to zeros: no limiting)."""
    n = quat.from_axis_angle([0.3, -0.5, 0.8], 0.7)
    la = np.array([0.2, -0.4, -0.9])
    big = 1e308 / np.max(np.abs(n))
    ref = JointLimits(arm, SwingCone(30.0), neutral={"shoulder": n}, limb_axis=la)
    huge = JointLimits(
        arm, SwingCone(30.0), neutral={"shoulder": n * big}, limb_axis=la * (1e308 / 0.9)
    )
    np.testing.assert_allclose(huge.joints[0].neutral, n, atol=1e-15)
    np.testing.assert_allclose(huge.joints[0].limb_axis, la / np.linalg.norm(la), atol=1e-15)
    rng = np.random.default_rng(40)
    for _ in range(20):
        d, e = mujoco.MjData(arm), mujoco.MjData(arm)
        d.qpos[:4] = e.qpos[:4] = quat.normalize(rng.normal(size=4))
        assert huge.apply(d) == ref.apply(e)
        np.testing.assert_allclose(d.qpos, e.qpos, atol=1e-12)
        assert swing_of(huge.joints[0], d.qpos[:4]) <= 30.0 + 1e-6
    assert huge.corrections > 0
    for bad in ({"neutral": [np.inf, 0, 0, 0]}, {"neutral": [0.0] * 4}, {"limb_axis": [0.0] * 3}):
        with pytest.raises(jointlimit.Error, match="joint 'shoulder': ") as ei:
            JointLimits(arm, SwingCone(30.0), **bad)
        assert isinstance(ei.value, ValueError)


@pytest.mark.parametrize("engine", ["python", "numba"])
def test_a_huge_finite_orientation_is_not_called_non_finite(arm, engine):
    if engine == "numba":
        pytest.importorskip("numba")
    limits = JointLimits(arm, SwingCone(45.0), engine=engine)
    d = mujoco.MjData(arm)
    d.qpos[:4] = [1e200, 1e200, 0.0, 0.0]
    keep = d.qpos.copy()
    with pytest.raises(JointLimitError, match=r"'shoulder' has a diverged orientation \(finite"):
        limits.apply(d)
    with pytest.raises(JointLimitError, match=r"simulations \[1\]: diverged orientation"):
        limits.apply_batch(np.stack([arm.qpos0, keep]))
    np.testing.assert_array_equal(d.qpos, keep)
    d.qpos[:4] = [1e200, np.inf, 0.0, 0.0]
    with pytest.raises(JointLimitError, match="'shoulder' has a non-finite orientation"):
        limits.apply(d)


# --------------------------------------------------------------- unnamed joints ("#id")
UNNAMED_XML = """
<mujoco>
  <worldbody>
    <body name="named" pos="0 0 1">
      <joint name="first" type="ball" damping="0.5"/>
      <geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.04" mass="1"/>
      <body pos="0 0 -0.3">
        <joint type="ball" damping="0.5"/>
        <geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.04" mass="1"/>
        <body pos="0 0 -0.3"><geom size="0.05" mass="0.5"/></body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def test_unnamed_ball_joints_are_governed_by_their_hash_id(tmp_path):
    m = mujoco.MjModel.from_xml_string(UNNAMED_XML)
    assert attach_mod.ball_joints(m) == ["first", "#1"]
    assert attach_mod.joint_id(m, "#1") == 1 and attach_mod.joint_id(m, "first") == 0
    # "#0" is not the named joint 0, and no spelling but "#<id>" names an unnamed one
    for bad in ("#0", "#01", "# 1", "#2", "#-1", "#", 1):
        assert attach_mod.joint_id(m, bad) == -1
    limits = JointLimits(m, SwingCone(20.0))
    assert limits.joint_names == ["first", "#1"]
    only = JointLimits(m, SwingCone(20.0), joints="#1")
    assert only.joint_names == ["#1"] and only._qadr == [4]
    assert JointLimits(m, {"#1": SwingCone(20.0)}).joint_names == ["#1"]
    with pytest.raises(ValueError, match="unknown joint '#0'; the model's joints: first"):
        JointLimits(m, SwingCone(20.0), joints="#0")
    d = mujoco.MjData(m)
    d.qpos[4:8] = quat.from_axis_angle([1.0, 0.0, 0.0], math.radians(60.0))
    assert only.apply(d) == 1
    assert swing_of(only.joints[0], d.qpos[4:8]) == pytest.approx(20.0, abs=1e-6)
    np.testing.assert_array_equal(d.qpos[:4], [1.0, 0.0, 0.0, 0.0])  # the other one
    # the comparison setups take it too, MuJoCo's own limit included
    from jointlimit.experiments.runner import run
    from jointlimit.experiments.setups import build_setup

    path = tmp_path / "unnamed.xml"
    path.write_text(UNNAMED_XML)
    for name in ("cone", "mujoco"):
        setup = build_setup(name, path, joints="#1", half_angle_deg=30.0)
        assert setup.geometry.joint_names == ["#1"] and list(setup.qadr) == [4]
        r = run(setup, "held_push", seed=0, steps=300)
        assert r.violation_deg("post").max() < (1e-6 if name == "cone" else 5.0)
    limited = build_setup("mujoco", path, joints="#1").model
    assert limited.jnt_limited.tolist() == [0, 1]  # the unnamed joint got the limit


# ----------------------------------------------- the process-wide callback, shared by users
def _outside_start(d: mujoco.MjData) -> None:
    d.qpos[:4] = quat.from_axis_angle([1.0, 0.0, 0.0], math.radians(80.0))  # swing 80 deg


def test_a_callback_installed_inside_the_block_is_reported_and_left_in_place(arm):
    # (it took the dispatcher's place: the steps after it went uncorrected, in silence)
    limits = JointLimits(arm, SwingCone(30.0))
    other = mujoco.MjModel.from_xml_string(SMALL_BALL_XML)
    d = mujoco.MjData(arm)

    def mine(m, d_):
        pass

    try:
        with pytest.raises(JointLimitError, match="replaced inside attached"):
            with limits.attached():
                mujoco.set_mjcb_control(mine)
                with pytest.raises(AttachError, match="replaced inside an open attached"):
                    with JointLimits(other, SwingCone(30.0)).attached():
                        pass
                _outside_start(d)
                mujoco.mj_step(arm, d)
        assert mujoco.get_mjcb_control() is mine
        assert limits.corrections == 0  # it was indeed not applied
    finally:
        mujoco.set_mjcb_control(None)
    with limits.attached():  # and the dispatcher installs again afterwards
        assert mujoco.get_mjcb_control() is attach_mod._DISPATCHER


def test_a_callback_that_replaces_the_dispatcher_and_calls_it_is_no_fault(arm):
    limits = JointLimits(arm, SwingCone(30.0))
    d = mujoco.MjData(arm)
    calls = []
    try:
        with limits.attached():
            ours = mujoco.get_mjcb_control()

            def wrapper(m, d_):
                calls.append(d_.time)
                ours(m, d_)

            mujoco.set_mjcb_control(wrapper)
            _outside_start(d)
            mujoco.mj_step(arm, d)
            mujoco.set_mjcb_control(ours)
        assert calls and limits.corrections == 1
    finally:
        mujoco.set_mjcb_control(None)


def _step_own_arm(model, cone_deg, steps, start, barrier=None):
    """Attach a cone to ``model`` and step it under fixed torques; the qpos history."""
    limits = JointLimits(model, SwingCone(cone_deg))
    d = mujoco.MjData(model)
    d.qpos[:4] = start
    d.qfrc_applied[:3] = [60.0, -25.0, 10.0]
    hist = []
    if barrier is not None:
        barrier.wait()
    with limits.attached():
        for _ in range(steps):
            mujoco.mj_step(model, d)
            hist.append(d.qpos.copy())
    return np.array(hist), limits.corrections


def test_threads_attaching_and_stepping_their_own_models_equal_serial_runs():
    """Threads that each open a block on their own model at once once raced in the
    dispatcher: it recorded itself as the previous callback (RecursionError in every
    step after) or uninstalled itself under a block still open (about one round in 15
    of these)."""
    n, steps = 16, 3
    rng = np.random.default_rng(11)
    starts = quat.from_axis_angle(rng.normal(size=(n, 3)), rng.uniform(1.0, 1.5, n))
    cones = np.linspace(20.0, 45.0, n)  # each start lies outside its cone
    models = [mujoco.MjModel.from_xml_path(str(ARM_PATH)) for _ in range(n)]
    serial = [_step_own_arm(models[i], cones[i], steps, starts[i]) for i in range(n)]

    def check(runs):
        for (h, c), (h0, c0) in zip(runs, serial, strict=True):
            np.testing.assert_array_equal(h, h0)
            assert c == c0 > 0
        assert mujoco.get_mjcb_control() is None
        assert attach_mod._DISPATCHER.previous is None
        assert not attach_mod._DISPATCHER.installed

    at_once(lambda i, b: _step_own_arm(models[i], cones[i], steps, starts[i], b), n, 100, check)


def test_mj_forward_inside_the_block_corrects_qpos_after_the_kinematics(arm):
    # The documented limit of callback mode: mj_forward computes xquat before the
    # control callback corrects qpos; apply(forward=True) leaves the two consistent.
    limits = JointLimits(arm, SwingCone(30.0))
    body = arm.jnt_bodyid[mujoco.mj_name2id(arm, mujoco.mjtObj.mjOBJ_JOINT, limits.joints[0].joint)]
    d = mujoco.MjData(arm)
    _outside_start(d)
    before = d.qpos[:4].copy()
    with limits.attached():
        mujoco.mj_forward(arm, d)
    assert quat.geodesic_angle(d.qpos[:4], before) > 0.1  # corrected ...
    parent = d.xquat[arm.body_parentid[body]]
    pose = quat.multiply(quat.multiply(parent, arm.body_quat[body]), before)
    assert quat.geodesic_angle(d.xquat[body], pose) < 1e-9  # ... after xquat was computed
    e = mujoco.MjData(arm)  # apply(forward=True) in place of that mj_forward
    _outside_start(e)
    assert limits.apply(e, forward=True) == 1
    np.testing.assert_allclose(e.qpos, d.qpos, atol=1e-12)
    pose = quat.multiply(
        quat.multiply(e.xquat[arm.body_parentid[body]], arm.body_quat[body]), e.qpos[:4]
    )
    assert quat.geodesic_angle(e.xquat[body], pose) < 1e-9


def test_a_c_callback_installed_before_the_block_is_chained(arm):
    """A ctypes (C) callback was called with the Python wrappers: every step inside
    the block raised ctypes.ArgumentError. It is called with the structs' addresses."""
    import ctypes

    seen = []
    proto = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_void_p)
    mine = proto(lambda m, d: seen.append((m, d)))
    limits = JointLimits(arm, SwingCone(30.0))
    d = mujoco.MjData(arm)
    mujoco.set_mjcb_control(mine)
    try:
        with limits.attached():
            _outside_start(d)
            mujoco.mj_step(arm, d)
        assert seen == [(arm._address, d._address)]
        assert limits.corrections == 1
        assert mujoco.get_mjcb_control() is mine
    finally:
        mujoco.set_mjcb_control(None)


LEG_XML = """
<mujoco model="leg">
  <worldbody>
    <body name="thigh"><joint name="hip" type="ball"/>
      <geom type="capsule" size="0.05" fromto="0 0 0 0 0 -0.4"/>
      <body name="shin" pos="0 0 -0.4"><joint name="knee" type="hinge" axis="1 0 0"/>
        <geom type="capsule" size="0.04" fromto="0 0 0 0 0 -0.4"/></body></body>
  </worldbody>
</mujoco>
"""


def test_a_model_laid_out_alike_with_other_names_or_frames_is_not_the_limits_model(arm):
    """A leg (ball hip, hinge knee) has the arm's sizes, joint kinds and addresses: its
    data was corrected with the arm shoulder's cone and frame, in silence."""
    leg = mujoco.MjModel.from_xml_string(LEG_XML)
    assert (leg.nq, leg.nv, list(leg.jnt_type)) == (arm.nq, arm.nv, list(arm.jnt_type))
    limits = JointLimits(arm, SwingCone(30.0))
    d = mujoco.MjData(leg)
    _outside_start(d)
    with pytest.raises(JointLimitError, match="MjData of another model.*names"):
        limits.apply(d)
    with pytest.raises(JointLimitError, match="other joints or addresses was stepped"):
        with limits.attached():
            mujoco.mj_step(leg, d)
    e = mujoco.MjData(leg)  # the same step with no limits at all
    _outside_start(e)
    mujoco.mj_step(leg, e)
    assert limits.corrections == 0 and np.array_equal(d.qpos, e.qpos)
    # the arm again, with another neutral orientation written into its file
    spec = mujoco.MjSpec.from_file(str(ARM_PATH))
    for num in spec.numerics:
        if num.name.endswith(":neutral"):
            num.data = [1.0, 0.0, 0.0, 0.0]
    edited = spec.compile()
    with pytest.raises(JointLimitError, match="MjData of another model"):
        limits.apply(mujoco.MjData(edited))
    limits.apply(mujoco.MjData(mujoco.MjModel.from_xml_path(str(ARM_PATH))))  # (the same file)


def test_a_block_that_ends_inside_compiling_leaves_the_callback_before_it(arm):
    """The block's end saw no dispatcher installed and did nothing; compiling() then put
    the dispatcher back, with no limits, for good (every later compile failed)."""
    limits = JointLimits(arm, SwingCone(30.0))
    block = limits.attached()
    block.__enter__()
    with compiling():
        block.__exit__(None, None, None)  # (a generator holding the block, closed here)
    assert mujoco.get_mjcb_control() is None
    assert mujoco.MjModel.from_xml_string(SMALL_BALL_XML).nq == 4

    def prior(m, d):
        pass

    mujoco.set_mjcb_control(prior)
    try:
        block = limits.attached()
        block.__enter__()
        with compiling():
            block.__exit__(None, None, None)
        assert mujoco.get_mjcb_control() is prior  # what the dispatcher would have restored
    finally:
        mujoco.set_mjcb_control(None)


_RELOAD_PY_BLOCK = """\
import importlib, mujoco
import jointlimit as jl
from jointlimit.runtime import attach
m = mujoco.MjModel.from_xml_path(str(jl.default_map_path().parent / "arm.xml"))
d = mujoco.MjData(m)
limits = jl.JointLimits(m, jl.SwingCone(30.0))
with limits.attached():
    importlib.reload(attach)
    d.qpos[:4] = [0.5, 0.5, 0.5, 0.5]
    mujoco.mj_step(m, d)
inside = limits.corrections
d.qpos[:4] = [0.5, 0.5, 0.5, 0.5]
mujoco.mj_step(m, d)
mujoco.MjModel.from_xml_path(str(jl.default_map_path().parent / "arm.xml"))  # compiles
print(mujoco.get_mjcb_control(), inside, limits.corrections)
"""


def test_reloading_the_module_inside_a_block_ends_the_block_on_its_dispatcher():
    """The block's end talked to the reloaded module's new, empty dispatcher: the old
    one stayed installed, correcting every step, and every later compile failed."""
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-c", _RELOAD_PY_BLOCK], capture_output=True, text=True, check=True
    )
    assert out.stdout.split() == ["None", "1", "1"]


def test_compiling_is_refused_while_another_thread_has_a_block_open(arm):
    """A loader thread's compiling() suspended a physics thread's limits in silence
    (its arm swung to 103 deg past a 30 deg cone, with nothing reported)."""
    import threading

    limits = JointLimits(arm, SwingCone(30.0))
    opened, done = threading.Event(), threading.Event()

    def physics():
        with limits.attached():
            opened.set()
            done.wait(30.0)

    th = threading.Thread(target=physics)
    th.start()
    try:
        assert opened.wait(30.0)
        with pytest.raises(AttachError, match="attached in another thread"):
            with compiling():
                pass
        assert mujoco.get_mjcb_control() is attach_mod._DISPATCHER  # left as it was
    finally:
        done.set()
        th.join()
    with limits.attached():  # the block's own thread may compile
        with compiling():
            assert mujoco.MjModel.from_xml_string(SMALL_BALL_XML).nq == 4
