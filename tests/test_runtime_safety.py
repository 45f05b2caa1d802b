"""Nothing is written outside the target's memory, and limiting is never lost silently.

* every ``MjData`` handed to :meth:`JointLimits.apply` (both engines, and through the
  Python dispatcher) is checked against the limits' model before an engine reads or
  writes it through the limits' addresses: another model's data is refused with the
  sizes named, and a guard copy of every array of both models' data stays bit-equal;
* :meth:`JointLimits.apply_batch` refuses what it cannot correct in place (a list, an int
  or bool array, a read-only view, rows that are not contiguous) instead of correcting a
  private copy, and raises :class:`JointLimitError` for a zero quaternion in both engines;
* the compiled callback writes only the data of a registered model whose sizes match;
* nested ``attached()`` blocks of the same limits keep limiting until the outer one ends;
* in callback mode the post-step state may lie far outside under large torques, and an
  explicit ``apply`` after the step gives the limited state;
* every engine status code has one message, and the kernels use the same codes.
"""

from __future__ import annotations

import copy
import math

import mujoco
import numpy as np
import pytest

from jointlimit import SwingCone
from jointlimit.geometry import quaternion as quat
from jointlimit.runtime import attach as attach_mod
from jointlimit.runtime import status
from jointlimit.runtime.attach import JointLimitError, JointLimits
from jointlimit.som import maps

try:  # tests/ on sys.path (pytest's default "prepend" import mode)
    from models_for_tests import SWAPPED_ARM_XML
except ImportError:  # tests/ imported as a package
    from tests.models_for_tests import SWAPPED_ARM_XML

ARM_PATH = maps.models_dir() / "arm.xml"

SMALL_BALL_XML = """
<mujoco model="small">
  <worldbody>
    <body name="b"><joint name="j" type="ball"/><geom size="0.1" pos="0 0 -0.2"/></body>
  </worldbody>
</mujoco>
"""

# The arm's sizes (a ball joint then a hinge: nq=5, nv=4) in the other joint order.
HINGE_THEN_BALL_XML = """
<mujoco model="swapped">
  <worldbody>
    <body name="upper">
      <joint name="elbow" type="hinge" axis="1 0 0"/>
      <geom type="capsule" size="0.03" fromto="0 0 0 0 0 -0.3"/>
      <body name="fore" pos="0 0 -0.3">
        <joint name="shoulder" type="ball"/>
        <geom type="capsule" size="0.03" fromto="0 0 0 0 0 -0.3"/>
      </body>
    </body>
  </worldbody>
</mujoco>
"""

ENGINES = ["python", "numba"]


@pytest.fixture(autouse=True)
def _no_callback_left():
    assert mujoco.get_mjcb_control() is None
    yield
    leaked = mujoco.get_mjcb_control()
    mujoco.set_mjcb_control(None)
    assert leaked is None, f"a control callback was left installed: {leaked!r}"
    assert not attach_mod._DISPATCHER.installed and not attach_mod._DISPATCHER.limits


@pytest.fixture
def arm() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(str(ARM_PATH))


def _outside(jl, deg: float = 100.0) -> np.ndarray:
    """A joint orientation ``deg`` degrees of swing from the neutral direction."""
    axis = np.cross(jl.limb_axis, [1.0, 0.0, 0.0])
    return quat.multiply(jl.neutral, quat.from_axis_angle(axis, math.radians(deg)))


def _every_array(d: mujoco.MjData) -> dict[str, np.ndarray]:
    """Copies of every array an MjData exposes (its whole state and more)."""
    out = {}
    for name in dir(d):
        if name.startswith("_"):
            continue
        try:
            v = getattr(d, name)
        except Exception:  # some attributes are not readable on every build
            continue
        if isinstance(v, np.ndarray) and v.dtype.kind in "fiub":
            out[name] = v.copy()
    assert {"qpos", "qvel", "qacc", "act", "ctrl", "qfrc_applied"} <= set(out)
    return out


def _assert_unchanged(d: mujoco.MjData, guard: dict[str, np.ndarray]) -> None:
    now = _every_array(d)
    for name, before in guard.items():
        np.testing.assert_array_equal(now[name], before, err_msg=f"MjData.{name} changed")


# -------------------------------------------------------------------- another model's data
@pytest.mark.parametrize("engine", ENGINES)
def test_a_smaller_models_data_is_refused_and_nothing_is_written(arm, engine):
    small = mujoco.MjModel.from_xml_string(SMALL_BALL_XML)
    limits = JointLimits(arm, SwingCone(45.0), engine=engine)
    assert limits.engine == engine
    own = mujoco.MjData(arm)
    own.qpos[:4] = _outside(limits.joints[0])
    own.qvel[:] = [1.0, 2.0, 3.0, 4.0]
    foreign = mujoco.MjData(small)
    foreign.qpos[:4] = [0.5, 0.5, 0.5, 0.5]  # far outside the arm's cone
    foreign.qvel[:] = [5.0, 6.0, 7.0]
    mujoco.mj_forward(small, foreign)
    guards = _every_array(own), _every_array(foreign)
    with pytest.raises(JointLimitError, match=r"another model \(nq=4, nv=3, 1 joints\)") as ei:
        limits.apply(foreign)
    assert "nq=5, nv=4, 2 joints" in str(ei.value)
    _assert_unchanged(own, guards[0])
    _assert_unchanged(foreign, guards[1])
    assert limits.corrections == 0
    # the limits still serve their own model's data afterwards
    assert limits.apply(own) == 1
    assert limits.joints[0].swing_deg(own.qpos[:4]) <= 45.0 + 1e-6


@pytest.mark.parametrize("engine", ENGINES)
def test_same_sizes_other_joints_is_refused(arm, engine):
    swapped = mujoco.MjModel.from_xml_string(HINGE_THEN_BALL_XML)
    assert (swapped.nq, swapped.nv) == (arm.nq, arm.nv)  # only the joint layout differs
    limits = JointLimits(arm, SwingCone(45.0), engine=engine)
    d = mujoco.MjData(swapped)
    d.qpos[:] = [2.0, 0.5, 0.5, 0.5, 0.5]
    guard = _every_array(d)
    with pytest.raises(JointLimitError, match="another model"):
        limits.apply(d)
    _assert_unchanged(d, guard)


@pytest.mark.parametrize("engine", ENGINES)
def test_a_copy_of_the_model_is_served_like_the_model(arm, engine):
    twin = copy.copy(arm)
    assert twin._address != arm._address
    limits = JointLimits(arm, SwingCone(45.0), engine=engine)
    a, b = mujoco.MjData(arm), mujoco.MjData(twin)
    for d in (a, b):
        d.qpos[:4] = _outside(limits.joints[0])
        d.qvel[:] = [1.0, -2.0, 3.0, 0.5]
    assert limits.apply(a) == limits.apply(b) == 1
    np.testing.assert_array_equal(a.qpos, b.qpos)
    np.testing.assert_array_equal(a.qvel, b.qvel)


@pytest.mark.parametrize("engine", ENGINES)
def test_a_refused_data_stays_refused_and_checked_data_are_not_kept_alive(arm, engine):
    import gc
    import weakref

    small = mujoco.MjModel.from_xml_string(SMALL_BALL_XML)
    limits = JointLimits(arm, SwingCone(45.0), engine=engine)
    foreign = mujoco.MjData(small)
    for _ in range(2):
        with pytest.raises(JointLimitError, match="another model"):
            limits.apply(foreign)
    keep, drop = mujoco.MjData(arm), mujoco.MjData(arm)
    for d in (keep, drop, keep, drop):  # alternating between two data: both corrected
        d.qpos[:4] = _outside(limits.joints[0])
        assert limits.apply(d) == 1
    limits.apply(keep)
    gone = weakref.ref(drop)
    del drop, d
    gc.collect()
    assert gone() is None


@pytest.mark.parametrize("engine", ENGINES)
def test_data_that_is_not_an_mjdata_is_refused(arm, engine):
    limits = JointLimits(arm, SwingCone(45.0), engine=engine)
    with pytest.raises(TypeError, match="data must be a mujoco.MjData; got ndarray"):
        limits.apply(np.zeros(arm.nq))
    with pytest.raises(TypeError, match="got NoneType"):
        limits.apply(None)


# ------------------------------------------------------------------------ apply_batch
@pytest.mark.parametrize("engine", ENGINES)
def test_apply_batch_refuses_what_it_cannot_correct_in_place(arm, engine):
    limits = JointLimits(arm, SwingCone(45.0), engine=engine)
    jl = limits.joints[0]
    qpos = np.tile(arm.qpos0, (3, 1))
    qpos[1, :4] = _outside(jl)
    qvel = np.ones((3, arm.nv))
    listed = qpos.tolist()
    with pytest.raises(TypeError, match="qpos must be a NumPy float64 array .* got a list"):
        limits.apply_batch(listed)
    assert listed == qpos.tolist()  # (and it was not corrected in a copy either)
    with pytest.raises(TypeError, match="qvel must be a NumPy float64 array .* got a list"):
        limits.apply_batch(qpos.copy(), qvel.tolist())
    for dtype in (np.int64, np.int32, bool, np.float32):
        with pytest.raises(TypeError, match=f"qpos must be float64; got {np.dtype(dtype)}"):
            limits.apply_batch(qpos.astype(dtype))
        with pytest.raises(TypeError, match=f"qvel must be float64; got {np.dtype(dtype)}"):
            limits.apply_batch(qpos.copy(), qvel.astype(dtype))
    ro = qpos.copy()
    ro.flags.writeable = False
    with pytest.raises(ValueError, match="qpos is read-only"):
        limits.apply_batch(ro)
    with pytest.raises(ValueError, match="rows must be contiguous"):
        limits.apply_batch(np.asfortranarray(qpos))
    with pytest.raises(ValueError, match="rows overlap"):
        limits.apply_batch(np.lib.stride_tricks.as_strided(qpos, (3, arm.nq), (8, 8)))
    assert limits.corrections == 0
    # the same values as a proper array are corrected in place
    ok, vel = qpos.copy(), qvel.copy()
    assert limits.apply_batch(ok, vel).sum() == 1
    assert jl.swing_deg(ok[1, :4]) <= 45.0 + 1e-6
    np.testing.assert_array_equal(ok[[0, 2]], qpos[[0, 2]])


@pytest.mark.parametrize("engine", ENGINES)
def test_apply_batch_zero_quaternion_is_a_joint_limit_error(arm, engine):
    limits = JointLimits(arm, SwingCone(45.0), engine=engine)
    qpos = np.tile(arm.qpos0, (4, 1))
    qpos[0, :4] = _outside(limits.joints[0])
    qpos[[1, 3], :4] = 0.0
    before = qpos.copy()
    with pytest.raises(
        JointLimitError, match=r"'shoulder', simulations \[1, 3\]: zero quaternion"
    ) as ei:
        limits.apply_batch(qpos, np.zeros((4, arm.nv)))
    assert "nothing was written" in str(ei.value)
    np.testing.assert_array_equal(qpos, before)


def test_apply_batch_messages_equal_across_engines(arm):
    messages = {}
    for engine in ENGINES:
        limits = JointLimits(arm, SwingCone(30.0, twist="free"), engine=engine)
        qpos = np.tile(arm.qpos0, (5, 1))
        qpos[:, :4] = [0.5, 0.5, 0.5, 0.5]
        qvel = np.zeros((5, arm.nv))
        qvel[2, 1] = np.nan
        with pytest.raises(JointLimitError) as ei:
            limits.apply_batch(qpos, qvel)
        messages[engine] = str(ei.value)
    assert messages["python"] == messages["numba"]
    assert "'shoulder', simulation 2: non-finite angular velocity" in messages["python"]


@pytest.mark.parametrize("rate", [1e101, 1.7e308])
def test_a_diverged_finite_rate_is_refused_not_turned_into_nan(arm, rate):
    """A corrected joint whose angular velocity is finite but huge (1.7e308) had its
    outward rate removed by products that overflow: ``apply_batch`` wrote NaN into qvel
    without a word. Beyond MAX_RATE it is refused like a non-finite rate, in every engine
    and in ``apply``, and nothing is written."""
    for engine in ENGINES:
        limits = JointLimits(arm, SwingCone(45.0), engine=engine)
        qpos = np.tile(arm.qpos0, (3, 1))
        qpos[:, :4] = _outside(limits.joints[0])
        qvel = np.zeros((3, arm.nv))
        qvel[1, :3] = [rate, rate, -rate]
        before = (qpos.copy(), qvel.copy())
        with pytest.raises(JointLimitError, match=r"simulation 1: non-finite angular velocity, "):
            limits.apply_batch(qpos, qvel)
        np.testing.assert_array_equal(qpos, before[0])
        np.testing.assert_array_equal(qvel, before[1])
        d = mujoco.MjData(arm)
        d.qpos[:4] = qpos[1, :4]
        d.qvel[:3] = qvel[1, :3]
        with pytest.raises(JointLimitError, match="or one over 1e[+]100 rad/s"):
            limits.apply(d)
        np.testing.assert_array_equal(d.qvel[:3], qvel[1, :3])
    # just under the cap the rate is clipped, to finite numbers
    qvel[1, :3] = [1e99, 1e99, -1e99]
    limits.apply_batch(qpos, qvel)
    assert np.isfinite(qvel).all()


def test_mujoco_batch_arrays_are_accepted(arm):
    batch = pytest.importorskip("mujoco.batch")
    b = batch.Batch(arm, nsim=4, nthread=1)
    qpos, qvel = b.bind("qpos"), b.bind("qvel")
    assert not qpos.flags.c_contiguous  # rows of the simulations' MjData, spaced apart
    limits = JointLimits(arm, SwingCone(45.0))
    qpos[:, :4] = _outside(limits.joints[0])
    assert limits.apply_batch(qpos, qvel).all()
    assert np.all(limits.joints[0].swing_deg(np.array(b.bind("qpos"))[:, :4]) <= 45.0 + 1e-6)


# --------------------------------------------------------------------- compiled callback
def test_compiled_callback_leaves_an_unregistered_model_alone(arm):
    pytest.importorskip("numba")
    small = mujoco.MjModel.from_xml_string(SMALL_BALL_XML)
    limits = JointLimits(arm, SwingCone(20.0))
    ref, d = mujoco.MjData(small), mujoco.MjData(small)
    for x in (ref, d):
        x.qpos[:4] = [0.5, 0.5, 0.5, 0.5]  # outside a 20 deg cone
    for _ in range(50):
        mujoco.mj_step(small, ref)
    with limits.attached(compiled=True):
        for _ in range(50):
            mujoco.mj_step(small, d)
    assert limits.corrections == 0
    np.testing.assert_array_equal(d.qpos, ref.qpos)
    np.testing.assert_array_equal(d.qvel, ref.qvel)


def test_compiled_callback_does_not_write_when_the_sizes_differ(arm):
    """The callback compares the model's nq/nv with the sizes the limits were built for
    (here made to differ by hand) and writes nothing on a mismatch."""
    pytest.importorskip("numba")
    from jointlimit.runtime import kernels

    limits = JointLimits(arm, SwingCone(20.0))
    d, ref = mujoco.MjData(arm), mujoco.MjData(arm)
    for x in (d, ref):
        x.qpos[:4] = _outside(limits.joints[0])
    mujoco.mj_step(arm, ref)
    with pytest.raises(JointLimitError, match=r"sizes \(nq, nv\) differ"):
        with limits.attached(compiled=True):
            limits._descriptor[kernels.D_NQ] += 1
            try:
                mujoco.mj_step(arm, d)
            finally:
                limits._descriptor[kernels.D_NQ] -= 1
    np.testing.assert_array_equal(d.qpos, ref.qpos)
    np.testing.assert_array_equal(d.qvel, ref.qvel)
    assert limits.corrections == 0


def test_nested_compiled_blocks_of_the_same_limits_are_refused(arm):
    pytest.importorskip("numba")
    limits = JointLimits(arm, SwingCone(45.0))
    d = mujoco.MjData(arm)
    with limits.attached(compiled=True):
        with pytest.raises(RuntimeError, match="already attached with compiled=True"):
            with limits.attached(compiled=True):
                pass
        d.qpos[:4] = _outside(limits.joints[0])
        mujoco.mj_forward(arm, d)  # the outer block still corrects
    assert limits.corrections == 1


# ------------------------------------------------------------- nested Python dispatcher
def test_nested_attached_blocks_keep_limiting_until_the_outer_one_ends(arm):
    limits = JointLimits(arm, SwingCone(45.0))
    jl = limits.joints[0]
    d = mujoco.MjData(arm)
    rng = np.random.default_rng(5)
    worst = 0.0
    with limits.attached():
        with limits.attached():
            mujoco.mj_step(arm, d)
        assert mujoco.get_mjcb_control() is attach_mod._DISPATCHER
        inner = limits.corrections
        for k in range(1500):  # hard pushes after the inner block ended
            if k % 50 == 0:
                v = rng.normal(size=3)
                d.qfrc_applied[:3] = 80.0 * v / np.linalg.norm(v)
            mujoco.mj_step(arm, d)
            # the step started from a corrected state: at most one step past the rim
            slack = math.degrees(np.linalg.norm(d.qvel[:3]) * arm.opt.timestep)
            worst = max(worst, jl.swing_deg(d.qpos[:4]) - 45.0 - slack)
        assert limits.corrections > inner + 50
    assert worst <= 1e-6
    assert mujoco.get_mjcb_control() is None
    # without limits the same pushes leave the cone far behind (the test can fail)
    free = mujoco.MjData(arm)
    rng = np.random.default_rng(5)
    swing = 0.0
    for k in range(1500):
        if k % 50 == 0:
            v = rng.normal(size=3)
            free.qfrc_applied[:3] = 80.0 * v / np.linalg.norm(v)
        mujoco.mj_step(arm, free)
        swing = max(swing, float(jl.swing_deg(free.qpos[:4])))
    assert swing > 90.0


def test_nesting_of_other_limits_on_the_same_model_is_still_refused(arm):
    a, b = JointLimits(arm, SwingCone(45.0)), JointLimits(arm, SwingCone(30.0))
    with a.attached():
        with pytest.raises(RuntimeError, match="already attached to this model"):
            with b.attached():
                pass
        with a.attached():
            pass
        assert attach_mod._DISPATCHER.limits[id(arm)] is a


# ---------------------------------------------------------- post-step state (callback)
@pytest.mark.parametrize("torque", [3e3, 1e6])
@pytest.mark.parametrize("compiled", [False, True], ids=["dispatcher", "compiled"])
def test_explicit_apply_after_the_step_gives_the_limited_state(arm, compiled, torque):
    """Under large torques the state after mj_step in callback mode lies far outside the
    cone (the correction happens inside the step, before integration); apply() after
    the step, inside the same block, gives the limited state. At 3e3 N m MuJoCo stays
    stable; at 1e6 N m it reports bad accelerations and resets, and the explicit
    state still holds."""
    if compiled:
        pytest.importorskip("numba")
    arm.opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    limits = JointLimits(arm, SwingCone(45.0))
    jl = limits.joints[0]
    rng = np.random.default_rng(2)
    pushes = rng.normal(size=(20, 3))
    pushes *= torque / np.linalg.norm(pushes, axis=-1, keepdims=True)

    def run(explicit: bool) -> tuple[float, int]:
        d = mujoco.MjData(arm)
        worst = 0.0
        with limits.attached(compiled=compiled):
            for k in range(400):
                d.qfrc_applied[:3] = pushes[k // 20]
                mujoco.mj_step(arm, d)
                if explicit:
                    limits.apply(d)
                worst = max(worst, float(jl.swing_deg(d.qpos[:4])) - 45.0)
        return worst, d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number

    callback_only, unstable = run(False)
    assert callback_only > 10.0  # degrees past the cone after the step
    assert (unstable == 0) == (torque < 1e4)
    assert run(True)[0] <= 1e-6


# --------------------------------------------------------------------------- status
def test_every_kernel_code_has_one_message():
    kernels = pytest.importorskip("jointlimit.runtime.kernels")
    for name in ("ERR_NONFINITE_Q", "ERR_ZERO_Q", "ERR_NONFINITE_OUT", "ERR_NONFINITE_W"):
        assert getattr(kernels, name) == getattr(status, name), name
    assert set(kernels.ERROR_CODES) < set(status.PROBLEMS)
    assert status.decode(8 * 3 + status.ERR_ZERO_Q) == (3, status.ERR_ZERO_Q)
    with pytest.raises(ValueError):
        status.decode(0)
    one = status.message("hip", status.ERR_ZERO_Q, values=[0, 0, 0, 0], t=0.5)
    assert one == "joint 'hip' has a zero quaternion [0, 0, 0, 0] at t=0.5"
    many = status.message("hip", status.ERR_NONFINITE_W, sims=7, note="nothing was written")
    assert many == (
        "joint 'hip', simulation 7: non-finite angular velocity, or one over 1e+100 rad/s "
        "(nothing was written)"
    )


# ------------------------------------------------ a copy of the model stepped while attached
def _push_steps(m, d, steps: int = 200, jl=None) -> float:
    """Push the arm's shoulder for ``steps`` steps; the largest swing of ``jl`` seen."""
    most = 0.0
    for _ in range(steps):
        d.qfrc_applied[:3] = [0.0, 60.0, 20.0]
        mujoco.mj_step(m, d)
        if jl is not None:
            most = max(most, float(jl.swing_deg(d.qpos[:4])))
    return most


def _like_models(arm):
    return {
        "copy": copy.copy(arm),
        "deepcopy": copy.deepcopy(arm),
        "reloaded": mujoco.MjModel.from_xml_path(str(ARM_PATH)),
    }


@pytest.mark.parametrize("kind", ["copy", "deepcopy", "reloaded"])
@pytest.mark.parametrize("engine", ENGINES)
def test_the_dispatcher_governs_a_copy_of_the_model_as_the_model(arm, engine, kind):
    """copy.copy(model), or the same file loaded again, stepped inside attached(): it
    used to run uncorrected without a word; it is corrected as the model itself is."""
    if engine == "numba":
        pytest.importorskip("numba")
    other = _like_models(arm)[kind]
    ref_limits = JointLimits(arm, SwingCone(30.0), engine=engine)
    limits = JointLimits(arm, SwingCone(30.0), engine=engine)
    ref, d = mujoco.MjData(arm), mujoco.MjData(other)
    with ref_limits.attached():
        _push_steps(arm, ref)
    jl = limits.joints[0]
    with limits.attached():
        held = _push_steps(other, d, jl=jl)
    assert limits.corrections == ref_limits.corrections > 100
    np.testing.assert_array_equal(d.qpos, ref.qpos)
    # without the limits the push goes far out
    assert _push_steps(other, mujoco.MjData(other), jl=jl) > 60.0
    assert held < 35.0  # corrected at each step's start: one step's motion past the rim


def test_the_dispatcher_reports_a_copy_it_cannot_attribute(arm):
    """A model laid out like two attached models (two limits, one on the arm, one on
    its copy) is left alone and reported when each block ends."""
    twin = copy.copy(arm)
    third = copy.copy(arm)
    a, b = JointLimits(arm, SwingCone(30.0)), JointLimits(twin, SwingCone(40.0))
    d = mujoco.MjData(third)
    with pytest.raises(JointLimitError, match="same joints as the models of .* ambiguous"):
        with a.attached():
            with pytest.raises(JointLimitError, match="was not corrected"):
                with b.attached():
                    _push_steps(third, d, 20)
    assert a.corrections == b.corrections == 0
    # an unrelated model stepped inside a block is none of the limits' business
    small = mujoco.MjModel.from_xml_string(SMALL_BALL_XML)
    s = mujoco.MjData(small)
    s.qpos[:4] = [0.5, 0.5, 0.5, 0.5]
    with a.attached():
        for _ in range(20):
            mujoco.mj_step(small, s)
    assert a.corrections == 0


@pytest.mark.parametrize("kind", ["copy", "reloaded"])
def test_the_compiled_callback_reports_a_copy_it_does_not_govern(arm, kind):
    """The compiled callback serves the limits' own mjModel only; a copy stepped inside
    its block is left alone and reported when the block ends (it used to go unnoticed)."""
    pytest.importorskip("numba")
    other = _like_models(arm)[kind]
    limits = JointLimits(arm, SwingCone(30.0))
    d, ref = mujoco.MjData(other), mujoco.MjData(other)
    _push_steps(other, ref, 50)
    with pytest.raises(JointLimitError, match=r"stepped 50 time\(s\) inside attached\(compiled"):
        with limits.attached(compiled=True):
            _push_steps(other, d, 50)
    np.testing.assert_array_equal(d.qpos, ref.qpos)  # nothing was written
    assert limits.corrections == 0
    # the model itself in the same block is governed, and nothing is reported
    e = mujoco.MjData(arm)
    with limits.attached(compiled=True):
        _push_steps(arm, e, 50)
    assert limits.corrections > 0


@pytest.mark.parametrize("engine", ENGINES)
def test_apply_batch_argument_errors_are_project_errors(arm, engine):
    """Each refusal of apply_batch is a jointlimit.Error (so the CLI and callers catch
    the project's own failures) and still the TypeError / ValueError it was."""
    import jointlimit

    if engine == "numba":
        pytest.importorskip("numba")
    limits = JointLimits(arm, SwingCone(45.0), engine=engine)
    qpos = np.tile(arm.qpos0, (2, 1))
    ro = qpos.copy()
    ro.flags.writeable = False
    typed = [qpos.tolist(), qpos.astype(np.float32), qpos.astype(bool)]
    valued = [np.zeros((2, arm.nq + 1)), np.zeros(arm.nq), ro, np.asfortranarray(qpos)]
    for bad, base, cls in [(a, TypeError, attach_mod.StateArrayTypeError) for a in typed] + [
        (a, ValueError, attach_mod.StateArrayError) for a in valued
    ]:
        with pytest.raises(cls) as ei:
            limits.apply_batch(bad)
        assert isinstance(ei.value, jointlimit.Error) and isinstance(ei.value, base)
        assert "\n" not in str(ei.value)
    with pytest.raises(attach_mod.StateArrayError, match=r"qvel must have shape \(2, 4\)"):
        limits.apply_batch(qpos.copy(), np.zeros((3, arm.nv)))


def test_the_dispatcher_reports_a_model_of_the_same_sizes_and_other_joints(arm):
    """The arm's sizes (nq 5, nv 4) with the hinge first: its qpos cannot be read with the
    arm's addresses, so it is left alone, and reported when the block ends (as the
    compiled callback reports a model of its sizes it does not govern)."""
    other = mujoco.MjModel.from_xml_string(SWAPPED_ARM_XML)
    assert (other.nq, other.nv) == (arm.nq, arm.nv)
    limits = JointLimits(arm, SwingCone(45.0, twist="free"))
    d = mujoco.MjData(other)
    d.qpos[:] = [1.2, 0.0, 1.0, 0.0, 0.0]  # elbow 1.2 rad; the ball joint half a turn out
    before = d.qpos.copy()
    with pytest.raises(JointLimitError, match="but other joints or addresses"):
        with limits.attached():
            mujoco.mj_step(other, d)
    assert limits.corrections == 0
    assert abs(d.qpos[0] - before[0]) < 0.1  # the elbow was not overwritten with a quaternion
