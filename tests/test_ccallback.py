"""The compiled control callback (``JointLimits.attached(compiled=True)``).

Its trajectories must equal the Python dispatcher's (the same kernel at the same point
of the step; RK4 once per step), it must serve several models at once and several
threads of ``mujoco.rollout``, let models compile while installed, refuse what it cannot
do, and never write a state that failed a check.
"""

from __future__ import annotations

import ctypes

import mujoco
import mujoco.batch
import mujoco.rollout
import numpy as np
import pytest

pytest.importorskip("numba")

import jointlimit  # noqa: E402
from jointlimit import SOMLimiter, SwingCone  # noqa: E402
from jointlimit.runtime import ccallback  # noqa: E402
from jointlimit.runtime.attach import AttachError, JointLimitError, JointLimits  # noqa: E402
from jointlimit.som import maps  # noqa: E402
from jointlimit.som.output import OutputSpec  # noqa: E402

try:  # tests/ on sys.path (pytest's default "prepend" import mode)
    from models_for_tests import TWO_BALLS_XML
    from threads_for_tests import at_once
except ImportError:  # tests/ imported as a package
    from tests.models_for_tests import TWO_BALLS_XML
    from tests.threads_for_tests import at_once


@pytest.fixture(autouse=True)
def no_callback_left():
    assert mujoco.get_mjcb_control() is None
    yield
    assert mujoco.get_mjcb_control() is None
    mujoco.set_mjcb_control(None)


@pytest.fixture
def arm():  # per test: tests change the integrator
    return mujoco.MjModel.from_xml_path(str(maps.models_dir() / "arm.xml"))


@pytest.fixture(scope="module")
def som():
    return jointlimit.load_map(jointlimit.default_map_path())


LIMITERS = {
    "cone-free": lambda som: SwingCone(45.0, twist="free"),
    "cone-zero": lambda som: SwingCone(40.0),
    "som-bisect-free": lambda som: SOMLimiter(
        som, OutputSpec("geometric", 2), mode="bisect", twist="free"
    ),
    "som-threshold-zero": lambda som: SOMLimiter(som, OutputSpec("weighted", 3), mode="threshold"),
}


def _drive(model, datas, limits, steps, compiled, seed=3):
    """Step every data under seeded random torques inside one attached block; return the
    qpos/qvel histories."""
    rng = np.random.default_rng(seed)
    torques = rng.uniform(-40.0, 40.0, size=(len(datas), steps // 50 + 1, 3))
    hist = [[] for _ in datas]
    with limits.attached(compiled=compiled):
        for k in range(steps):
            for i, d in enumerate(datas):
                d.qfrc_applied[:3] = torques[i, k // 50]
                mujoco.mj_step(model, d)
                hist[i].append(np.concatenate([d.qpos, d.qvel]))
    return np.array(hist)


def test_layout_checks_out():
    off = ccallback.layout()
    assert set(off) == {"qpos", "qvel", "time", "nq", "nv", "size_bytes", "timestep", "integrator"}
    m = mujoco.MjModel.from_xml_string(TWO_BALLS_XML)
    d = mujoco.MjData(m)
    read = ctypes.c_void_p.from_address(d._address + off["qvel"]).value
    assert read == d.qvel.ctypes.data
    size_t = ctypes.c_int64 if off["size_bytes"] == 8 else ctypes.c_int32
    assert size_t.from_address(m._address + off["nq"]).value == m.nq == 8
    assert size_t.from_address(m._address + off["nv"]).value == m.nv == 6
    assert ccallback.available()


@pytest.mark.parametrize("name", sorted(LIMITERS))
@pytest.mark.parametrize("integrator", ["implicitfast", "RK4"])
def test_trajectory_equals_python_dispatcher(arm, som, name, integrator):
    arm.opt.integrator = getattr(mujoco.mjtIntegrator, f"mjINT_{integrator.upper()}")
    runs = {}
    for compiled in (False, True):
        limits = JointLimits(arm, LIMITERS[name](som), engine="numba")
        datas = [mujoco.MjData(arm), mujoco.MjData(arm)]  # interleaved, as RK4 must handle
        runs[compiled] = (_drive(arm, datas, limits, 600, compiled), limits.corrections)
    (hp, cp), (hc, cc) = runs[False], runs[True]
    assert cp == cc and cc > 20  # the torques keep hitting the limit
    np.testing.assert_array_equal(hc, hp)


def test_corrections_count_live_and_after(arm):
    limits = JointLimits(arm, SwingCone(30.0, twist="free"))
    d = mujoco.MjData(arm)
    d.qfrc_applied[:3] = [40.0, 0.0, 0.0]
    with limits.attached(compiled=True):
        for _ in range(300):
            mujoco.mj_step(arm, d)
        during = limits.corrections
        assert during > 0
        assert isinstance(mujoco.get_mjcb_control(), ctypes._CFuncPtr)
    assert limits.corrections == during
    jl = limits.joints[0]
    # corrected in mj_step1; the step's integration then moves it a little on
    assert float(jl.swing_deg(d.qpos[:4])) <= 30.0 + 0.5
    limits.corrections = 0
    assert limits.corrections == 0


def test_two_models_at_once(arm, som):
    two = mujoco.MjModel.from_xml_string(TWO_BALLS_XML)
    a = JointLimits(arm, SwingCone(30.0, twist="free"))
    b = JointLimits(two, SOMLimiter(som, OutputSpec("geometric", 2), twist="free"))
    da, db = mujoco.MjData(arm), mujoco.MjData(two)
    da.qfrc_applied[:3] = [40.0, 10.0, 0.0]
    db.qfrc_applied[:] = 30.0
    with a.attached(compiled=True), b.attached(compiled=True):
        for _ in range(300):
            mujoco.mj_step(arm, da)
            mujoco.mj_step(two, db)
        with pytest.raises(AttachError, match="already attached to this model"):
            with JointLimits(arm, SwingCone(20.0)).attached(compiled=True):
                pass
        mujoco.mj_forward(arm, da)  # the callback corrects in forward too
        mujoco.mj_forward(two, db)
        assert float(a.joints[0].swing_deg(da.qpos[:4])) <= 30.0 + 1e-6
        for jl, adr in zip(b.joints, (0, 4), strict=True):
            assert bool(jl.limiter.is_valid(jl.to_map(db.qpos[adr : adr + 4])))
    assert a.corrections > 0 and b.corrections > 0


def test_models_compile_while_installed(arm):
    limits = JointLimits(arm, SwingCone(30.0))
    d = mujoco.MjData(arm)
    d.qpos[:4] = [0.5, 0.5, 0.5, 0.5]  # far outside
    with limits.attached(compiled=True):
        m = mujoco.MjModel.from_xml_string(TWO_BALLS_XML)  # fails with a Python callback
        assert m.nq == 8
        with jointlimit.runtime.attach.compiling():  # harmless here, and restores the callback
            mujoco.MjModel.from_xml_string(TWO_BALLS_XML)
        mujoco.mj_forward(arm, d)
    assert limits.corrections == 1
    assert float(limits.joints[0].swing_deg(d.qpos[:4])) == pytest.approx(30.0, abs=1e-6)


def test_rollout_threads_equal_sequential(arm):
    """Two rollout threads call the callback at once: each trajectory equals its
    sequential run (the pending writes are per call)."""
    nroll, nstep = 6, 300
    rng = np.random.default_rng(5)
    ctrl = rng.uniform(-60.0, 60.0, size=(nroll, nstep, arm.nu))
    state0 = np.zeros(mujoco.mj_stateSize(arm, mujoco.mjtState.mjSTATE_FULLPHYSICS))
    d = mujoco.MjData(arm)
    mujoco.mj_getState(arm, d, state0, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    init = np.tile(state0, (nroll, 1))
    limits = JointLimits(arm, SwingCone(35.0, twist="free"))
    with limits.attached(compiled=True):
        with mujoco.rollout.Rollout(nthread=2) as pool:
            par, _ = pool.rollout([arm] * nroll, [mujoco.MjData(arm) for _ in range(2)], init, ctrl)
        seq, _ = mujoco.rollout.rollout(arm, mujoco.MjData(arm), init, ctrl)
    assert limits.corrections > 0
    np.testing.assert_array_equal(par, seq)


def test_bad_state_is_left_alone_and_raised_at_the_end(arm):
    limits = JointLimits(arm, SwingCone(30.0))
    d = mujoco.MjData(arm)
    with pytest.raises(JointLimitError, match=r"'shoulder' has a zero quaternion at t=0"):
        with limits.attached(compiled=True):
            d.qpos[:4] = 0.0
            d.qpos[4] = 0.25
            before = d.qpos.copy()
            mujoco.mj_forward(arm, d)  # no mj_checkPos here: the callback meets it
            np.testing.assert_array_equal(d.qpos, before)
    with pytest.raises(JointLimitError, match="non-finite angular velocity"):
        with limits.attached(compiled=True):
            d.qpos[:] = arm.qpos0
            d.qpos[:4] = [0.5, 0.5, 0.5, 0.5]  # far outside: it would be corrected
            d.qvel[:3] = np.nan
            before = d.qpos.copy()
            mujoco.mj_forward(arm, d)
            np.testing.assert_array_equal(d.qpos, before)
    # a huge finite orientation: the message does not call it only non-finite
    with pytest.raises(JointLimitError, match="non-finite orientation at t=0; NaN, infinite or"):
        with limits.attached(compiled=True):
            d.qpos[:] = arm.qpos0
            d.qvel[:] = 0.0
            d.qpos[:4] = [1e200, 1e200, 0.0, 0.0]
            before = d.qpos.copy()
            mujoco.mj_forward(arm, d)
            np.testing.assert_array_equal(d.qpos, before)
    # an exception from the block itself wins, and the callback is removed
    with pytest.raises(KeyError):
        with limits.attached(compiled=True):
            mujoco.mj_forward(arm, d)
            raise KeyError("mine")


def test_refusals(arm):
    with pytest.raises(ValueError, match="needs the numba engine"):
        with JointLimits(arm, SwingCone(45.0), engine="python").attached(compiled=True):
            pass
    other = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_void_p)(lambda m, d: None)
    mujoco.set_mjcb_control(other)
    try:
        with pytest.raises(AttachError, match="already installed"):
            with JointLimits(arm, SwingCone(45.0)).attached(compiled=True):
                pass
    finally:
        mujoco.set_mjcb_control(None)
    mujoco.set_mjcb_control(lambda m, d: None)  # a Python one: no model compiles now
    try:
        with pytest.raises(AttachError, match="already installed"):
            with JointLimits(arm, SwingCone(45.0)).attached(compiled=True):
                pass
    finally:
        mujoco.set_mjcb_control(None)
    two = mujoco.MjModel.from_xml_string(TWO_BALLS_XML)
    with JointLimits(arm, SwingCone(45.0)).attached():
        with pytest.raises(AttachError, match="Python dispatcher is installed"):
            with JointLimits(two, SwingCone(45.0)).attached(compiled=True):
                pass
    with JointLimits(arm, SwingCone(45.0)).attached(compiled=True):
        with pytest.raises(AttachError, match="compiled callback is installed"):
            with JointLimits(two, SwingCone(45.0)).attached():
                pass


def test_batch_threads_equal_sequential(arm, som):
    """mujoco.batch on two threads, running on the caller's model (set_models), calls the
    compiled callback inside each simulation's step: every simulation equals its own
    sequential run, with the per-MjData hints in use."""
    nsim, steps = 12, 300
    rng = np.random.default_rng(8)
    torques = rng.uniform(-40.0, 40.0, size=(steps // 25 + 1, nsim, 3))
    limits = JointLimits(arm, SOMLimiter(som, OutputSpec("geometric", 2), twist="free"))
    batch = mujoco.batch.Batch(arm, nsim, nthread=2, persistent=True)
    batch.set_models(arm)
    qfrc = batch.bind("qfrc_applied")
    with limits.attached(compiled=True):
        for k in range(steps):
            qfrc[:, :3] = torques[k // 25]
            batch.step()
        assert not batch.status.any()
    moved = limits.corrections
    assert moved > 50
    final = np.array(batch.bind("qpos"))
    seq = JointLimits(arm, SOMLimiter(som, OutputSpec("geometric", 2), twist="free"))
    datas = [mujoco.MjData(arm) for _ in range(nsim)]
    with seq.attached(compiled=True):
        for k in range(steps):
            for i, d in enumerate(datas):
                d.qfrc_applied[:3] = torques[k // 25, i]
                mujoco.mj_step(arm, d)
    np.testing.assert_array_equal(final, np.array([d.qpos for d in datas]))
    assert seq.corrections == moved


# --------------------------------------------------------------- composite joints
# A two-hinge shoulder on oblique axes (gymnasium's and dm_control's humanoids), a
# three-hinge one on one body (the CMU humerus: z, y, x) and a ball joint, on one torso.
HINGES_XML = """
<mujoco>
  <option timestep="0.002"/>
  <default>
    <joint damping="0.3" armature="0.01" limited="true"/>
    <geom type="capsule" size="0.03" contype="0" conaffinity="0" mass="1"/>
  </default>
  <worldbody>
    <body name="torso" pos="0 0 1">
      <geom type="box" size="0.1 0.1 0.2"/>
      <body name="r_upper" pos="0 -0.2 0.15">
        <joint name="r_sh1" type="hinge" axis="2 1 1" range="-85 60"/>
        <joint name="r_sh2" type="hinge" axis="0 -1 1" range="-85 60"/>
        <geom fromto="0 0 0 .16 -.16 -.16"/>
      </body>
      <body name="l_upper" pos="0 0.2 0.15" quat="0.9 0.1 0.3 0.2">
        <joint name="l_rz" type="hinge" axis="0 0 1" range="-90 90"/>
        <joint name="l_ry" type="hinge" axis="0 1 0" range="-90 90"/>
        <joint name="l_rx" type="hinge" axis="1 0 0" range="-60 90"/>
        <geom fromto="0 0 0 0 0 -0.3"/>
      </body>
      <body name="neck" pos="0 0 0.25">
        <joint name="neck" type="ball"/>
        <geom fromto="0 0 0 0 0 0.2"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="r_sh1"/><motor joint="r_sh2"/>
    <motor joint="l_rz"/><motor joint="l_ry"/><motor joint="l_rx"/>
  </actuator>
</mujoco>
"""
GROUPS = ["r_sh1+r_sh2", ("l_rz", "l_ry", "l_rx"), "neck"]


@pytest.fixture
def hinged():
    return mujoco.MjModel.from_xml_string(HINGES_XML)


def _drive_hinged(model, limits, steps, compiled, seed=5):
    rng = np.random.default_rng(seed)
    torques = rng.uniform(-25.0, 25.0, size=(steps // 40 + 1, model.nv))
    datas = [mujoco.MjData(model), mujoco.MjData(model)]
    hist = []
    with limits.attached(compiled=compiled):
        for k in range(steps):
            for d in datas:
                d.qfrc_applied[:] = torques[k // 40]
                mujoco.mj_step(model, d)
                hist.append(np.concatenate([d.qpos, d.qvel]))
    return np.array(hist)


COMPOSITE_LIMITERS = {
    "cone-free": lambda som: SwingCone(35.0, twist="free"),
    "cone-zero": lambda som: SwingCone(30.0),
    "swingtwist": lambda som: jointlimit.SwingTwistLimit(
        swing_deg=(40.0, 25.0), twist_deg=(-30.0, 50.0)
    ),
    "som-bisect-free": lambda som: SOMLimiter(
        som, OutputSpec("geometric", 2), mode="bisect", twist="free"
    ),
}


@pytest.mark.parametrize("name", sorted(COMPOSITE_LIMITERS))
@pytest.mark.parametrize("integrator", ["implicitfast", "RK4"])
def test_composite_trajectory_equals_python_dispatcher(hinged, som, name, integrator):
    hinged.opt.integrator = getattr(mujoco.mjtIntegrator, f"mjINT_{integrator.upper()}")
    runs = {}
    for compiled in (False, True):
        limits = JointLimits(hinged, COMPOSITE_LIMITERS[name](som), joints=GROUPS)
        assert limits.engine == "numba"
        runs[compiled] = (_drive_hinged(hinged, limits, 400, compiled), limits.corrections)
    (hp, cp), (hc, cc) = runs[False], runs[True]
    assert cp == cc and cc > 20
    np.testing.assert_array_equal(hc, hp)


def test_composite_rollout_threads_equal_sequential(hinged):
    """Two rollout threads at once: the groups' buffers live on each call's stack."""
    nroll, nstep = 6, 300
    rng = np.random.default_rng(4)
    ctrl = rng.uniform(-30.0, 30.0, size=(nroll, nstep, hinged.nu))
    state0 = np.zeros(mujoco.mj_stateSize(hinged, mujoco.mjtState.mjSTATE_FULLPHYSICS))
    mujoco.mj_getState(hinged, mujoco.MjData(hinged), state0, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    init = np.tile(state0, (nroll, 1))
    limits = JointLimits(hinged, SwingCone(35.0, twist="free"), joints=GROUPS)
    with limits.attached(compiled=True):
        with mujoco.rollout.Rollout(nthread=2) as pool:
            datas = [mujoco.MjData(hinged) for _ in range(2)]
            par, _ = pool.rollout([hinged] * nroll, datas, init, ctrl)
        seq, _ = mujoco.rollout.rollout(hinged, mujoco.MjData(hinged), init, ctrl)
    assert limits.corrections > 0
    np.testing.assert_array_equal(par, seq)


def test_composite_bad_state_is_left_alone_and_raised_at_the_end(hinged):
    limits = JointLimits(hinged, SwingCone(30.0), joints=GROUPS)
    d = mujoco.MjData(hinged)
    with pytest.raises(JointLimitError, match=r"'r_sh1\+r_sh2' has non-finite hinge rates"):
        with limits.attached(compiled=True):
            d.qpos[:2] = np.radians(55.0)  # far out: corrected, so the rates are read
            d.qvel[:2] = np.nan
            before = (d.qpos.copy(), d.qvel.copy())
            mujoco.mj_forward(hinged, d)
            np.testing.assert_array_equal(d.qpos, before[0])
            np.testing.assert_array_equal(d.qvel, before[1])


def test_composite_refusal_without_a_kernel(hinged):
    class Custom(SwingCone):  # an inherited kind does not count: no kernel
        pass

    limits = JointLimits(hinged, {"neck": SwingCone(30.0), "r_sh1+r_sh2": Custom(30.0)})
    with pytest.raises(ValueError, match="compiled limiter for every composite joint"):
        with limits.attached(compiled=True):
            pass


def test_a_callback_installed_inside_the_block_is_reported_and_left_in_place(arm):
    # (the block's end once removed whatever callback was installed, the user's too; then
    # it kept it, but a block opened meanwhile registered a row nobody served, in silence)
    def mine(m, d):
        pass

    limits = JointLimits(arm, SwingCone(30.0))
    two = mujoco.MjModel.from_xml_string(TWO_BALLS_XML)
    d = mujoco.MjData(arm)
    try:
        with pytest.raises(JointLimitError, match="replaced inside attached"):
            with limits.attached(compiled=True):
                mujoco.set_mjcb_control(mine)
                with pytest.raises(AttachError, match="replaced inside an open"):
                    with JointLimits(two, SwingCone(30.0)).attached(compiled=True):
                        pass
                d.qpos[:4] = [0.5, 0.5, 0.5, 0.5]  # outside, and not corrected
                mujoco.mj_step(arm, d)
        assert mujoco.get_mjcb_control() is mine
        assert limits.corrections == 0
    finally:
        mujoco.set_mjcb_control(None)
    with limits.attached(compiled=True):  # and the compiled callback installs again
        assert mujoco.get_mjcb_control() is not None
    assert mujoco.get_mjcb_control() is None


def _step_own(model, cone_deg, steps, barrier=None):
    limits = JointLimits(model, SwingCone(cone_deg))
    d = mujoco.MjData(model)
    d.qfrc_applied[: model.nv] = 50.0
    hist = []
    if barrier is not None:
        barrier.wait()
    with limits.attached(compiled=True):
        for _ in range(steps):
            mujoco.mj_step(model, d)
            hist.append(d.qpos.copy())
    return np.array(hist), limits.corrections


def test_threads_attaching_and_stepping_their_own_models_equal_serial_runs():
    """Threads that each open a compiled block on their own model at once once took the
    same registry row (one model's limits then governed another's steps)."""
    n, steps = 6, 200
    xml = (maps.models_dir() / "arm.xml").read_text()
    models = [mujoco.MjModel.from_xml_string(xml) for _ in range(n)]
    cones = np.linspace(15.0, 40.0, n)
    serial = [_step_own(models[i], cones[i], steps) for i in range(n)]

    def check(runs):
        for (h, c), (h0, c0) in zip(runs, serial, strict=True):
            np.testing.assert_array_equal(h, h0)
            assert c == c0 > 0
        assert mujoco.get_mjcb_control() is None
        assert not ccallback.dispatcher().installed
        assert all(x is None for x in ccallback.dispatcher().limits)

    at_once(lambda i, b: _step_own(models[i], cones[i], steps, b), n, 3, check)


_FIRST_BLOCK = """\
import mujoco
import jointlimit as jl
from jointlimit.runtime import ccallback
m = mujoco.MjModel.from_xml_path(str(jl.default_map_path().parent / "arm.xml"))
d = mujoco.MjData(m)
limits = jl.JointLimits(m, jl.SwingCone(30.0))
d.qpos[:4] = [0.5, 0.5, 0.5, 0.5]  # outside: the callback corrects it
with limits.attached(compiled=True):
    mujoco.mj_step(m, d)
print(limits.corrections, ccallback._compiled_control().cache_hits)
"""


def test_the_compiled_callback_loads_from_the_disk_cache(arm):
    """The callback's machine code held the registry's address and MuJoCo's struct
    offsets as constants (a closure, ``cache=False``): every process compiled it again
    at its first ``attached(compiled=True)``, 30-40 s. They now come from the process's
    context array through a linked symbol, and a second process loads the code."""
    import subprocess
    import sys

    d = mujoco.MjData(arm)
    with JointLimits(arm, SwingCone(30.0)).attached(compiled=True):
        mujoco.mj_step(arm, d)  # compiled and saved here if not yet
    out = subprocess.run(
        [sys.executable, "-c", _FIRST_BLOCK], capture_output=True, text=True, check=True
    )
    corrections, hits = (int(v) for v in out.stdout.split())
    assert corrections == 1 and hits > 0


_RELOAD_IN_BLOCK = """\
import importlib
import mujoco, numpy as np
import jointlimit as jl
from jointlimit.runtime import ccallback
m = mujoco.MjModel.from_xml_path(str(jl.default_map_path().parent / "arm.xml"))
limits = jl.JointLimits(m, jl.SwingCone(30.0))
d = mujoco.MjData(m)
d.qvel[:] = 5.0
with limits.attached(compiled=True):
    importlib.reload(ccallback)
    junk = [np.full(16, 0x4141414141, dtype=np.int64) for _ in range(100)]
    for _ in range(200):
        mujoco.mj_step(m, d)
print(limits.corrections, bool(np.all(np.isfinite(d.qpos))))
"""


def test_reloading_the_module_inside_a_compiled_block_keeps_the_callback_s_context():
    """importlib.reload rebound the context array the installed callback reads: it was
    freed under it (a segfault once the memory was reused). It is kept through a reload."""
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-c", _RELOAD_IN_BLOCK], capture_output=True, text=True, check=True
    )
    corrections, finite = out.stdout.split()
    assert int(corrections) > 0 and finite == "True"


def test_compiling_leaves_the_compiled_callback_installed(arm):
    limits = JointLimits(arm, SwingCone(30.0))
    with limits.attached(compiled=True):
        ours = mujoco.get_mjcb_control()
        with jointlimit.runtime.attach.compiling():
            assert mujoco.get_mjcb_control() is ours  # (models compile under it)
            mujoco.MjModel.from_xml_string(TWO_BALLS_XML)
        assert mujoco.get_mjcb_control() is ours
    assert mujoco.get_mjcb_control() is None


_TOGGLE_WHILE_STEPPING = """\
import threading, time, mujoco
import jointlimit as jl
arm = mujoco.MjModel.from_xml_path(str(jl.default_map_path().parent / "arm.xml"))
other = mujoco.MjModel.from_xml_string(
    '<mujoco><worldbody><body><joint type="ball"/><geom size=".1"/></body></worldbody></mujoco>')
d = mujoco.MjData(arm)
limits = jl.JointLimits(arm, jl.SwingCone(30.0, twist="free"))
keep = jl.JointLimits(other, jl.SwingCone(30.0))
stop = False
def physics():
    d.ctrl[:] = [60, 40, 0, 0]
    while not stop:
        mujoco.mj_step(arm, d)
toggles = 0
with keep.attached(compiled=True):  # (the callback stays installed: MuJoCo reads its pointer
    th = threading.Thread(target=physics)  # twice a call, so installing it races by itself)
    th.start()
    t = time.time()
    while time.time() - t < 6.0:
        try:
            with limits.attached(compiled=True):
                pass
        except jl.Error:
            pass
        toggles += 1
    stop = True
    th.join()
print(toggles, bool(abs(d.qpos).max() < 10))
"""


def test_a_block_that_ends_while_another_thread_steps_its_model_does_not_crash():
    """Ending a block zeroed its registry row and freed its hint table while another
    thread's call was inside that row: a segfault within seconds. The row now counts its
    calls in flight and an ending block waits for them."""
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-c", _TOGGLE_WHILE_STEPPING], capture_output=True, text=True,
        timeout=240,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    toggles, finite = out.stdout.split()
    assert int(toggles) > 1000 and finite == "True"
