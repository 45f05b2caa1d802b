"""Ball joints' velocity rule where a mass matrix is at hand (``JointLimits.apply`` on an
``MjData`` that was stepped or forwarded, the dispatcher, the compiled callback): the
corrected joint's velocity is projected onto the allowed rates nearest in the mass
matrix's metric, with the composite joints' rule (``composite.project_rates``), so a
correction adds no kinetic energy. References: a dense mass matrix (``mj_fullM``), NumPy
solves and SciPy's rotations, independent of the engines' formulas."""

import math

import mujoco
import numpy as np
import pytest
from scipy_wxyz import rot_from_wxyz

from jointlimit import JointLimits, SwingCone, SwingTwistLimit
from jointlimit.experiments.runner import metrics, run
from jointlimit.experiments.setups import build_setup
from jointlimit.geometry import quaternion as quat
from jointlimit.runtime import hinge_kernels
from jointlimit.som.maps import models_dir

needs_solve = pytest.mark.skipif(
    not hinge_kernels.HAS_SOLVE, reason="the MuJoCo library was not found for compiled calls"
)

# A free-floating box with a two-hinge pair, a ball shoulder whose arm has an elbow and a
# ball wrist: the floating base couples every joint's rates to the root's.
FLOATING = """
<mujoco model="floating">
  <option timestep="0.002"/>
  <worldbody>
    <body name="root" pos="0 0 1">
      <freejoint name="root"/>
      <geom type="box" size="0.1 0.1 0.1" mass="5"/>
      <body name="a" pos="0.1 0 0">
        <joint name="hx" type="hinge" axis="1 0 0" range="-90 90"/>
        <geom type="sphere" size="0.01" mass="0.05"/>
        <body name="b">
          <joint name="hy" type="hinge" axis="0 1 0" range="-90 90"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.03" mass="1"/>
        </body>
      </body>
      <body name="upper" pos="-0.1 0 0">
        <joint name="sh" type="ball"/>
        <geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.03" mass="1"/>
        <body name="fore" pos="0 0 -0.3">
          <joint name="el" type="hinge" axis="1 0 0" range="0 145"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.25" size="0.025" mass="0.8"/>
          <body name="hand" pos="0 0 -0.25">
            <joint name="wr" type="ball"/>
            <geom type="capsule" fromto="0 0 0 0 0 -0.1" size="0.02" mass="0.3"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="el" gear="1"/>
    <motor joint="hx" gear="1"/>
  </actuator>
</mujoco>
"""


@pytest.fixture(scope="module")
def floating():
    return mujoco.MjModel.from_xml_string(FLOATING)


@pytest.fixture(scope="module")
def floating_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("floating") / "floating.xml"
    path.write_text(FLOATING)
    return path


def _random_states(model, n, seed, swing_deg=(50.0, 110.0)):
    """``n`` ``(qpos, qvel)`` with both ball joints swung 50-110 deg (outside a 45 deg
    cone) and random velocities everywhere."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        qpos = model.qpos0.copy()
        for name in ("sh", "wr"):
            j = model.joint(name)
            axis = rng.normal(size=3)
            axis[2] = 0.0  # a swing of the limb (-z) away from its rest direction
            ang = math.radians(rng.uniform(*swing_deg))
            qpos[j.qposadr[0] : j.qposadr[0] + 4] = quat.from_axis_angle(axis, ang)
        qvel = rng.normal(scale=2.0, size=model.nv)
        out.append((qpos, qvel))
    return out


def _energy(model, data) -> float:
    """``v^T M v / 2`` with the mass matrix ``data`` holds (``mj_fullM``)."""
    full = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, full)
    return 0.5 * float(data.qvel @ full @ data.qvel)


def _reference_rates(model, data_before, moved, v):
    """The projection of ``v`` onto the corrected joints' allowed rates nearest in the
    dense mass matrix's metric (KKT by enumeration of the active rows), with rows built
    from SciPy's rotations of the corrected orientations (``moved``: :func:`_moved`)."""
    full = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data_before, full)
    rows, kinds = [], []
    for jl, _, va, q in moved:
        r = rot_from_wxyz(q)
        limb = np.array(jl.frame.limb_axis, dtype=float)
        d = r.apply(limb)
        n = np.array(jl.neutral_direction, dtype=float)
        u = (d @ n) * d - n
        if np.linalg.norm(u) > 1e-9:
            k = np.cross(d, u / np.linalg.norm(u))
            g = np.zeros(model.nv)
            g[va : va + 3] = r.inv().apply(k)
            rows.append(g)
            kinds.append("swing")
        if jl.holds_twist:
            h = np.zeros(model.nv)
            h[va : va + 3] = limb
            rows.append(h)
            kinds.append("twist")
    G = np.array(rows)
    minv = np.linalg.inv(full)
    best = None
    swing = [i for i, k in enumerate(kinds) if k == "swing"]
    for mask in range(1 << len(swing)):
        act = [i for i in range(len(rows)) if kinds[i] == "twist" or (mask >> swing.index(i)) & 1]
        if not act:
            cand, lam = v.copy(), np.zeros(0)
        else:
            Ga = G[act]
            lam = np.linalg.solve(Ga @ minv @ Ga.T, Ga @ v)
            cand = v - minv @ Ga.T @ lam
        ok = all(G[i] @ cand <= 1e-9 for i in swing) and all(
            lam[a] >= -1e-9 for a, i in enumerate(act) if kinds[i] == "swing"
        )
        if ok:
            e = (cand - v) @ full @ (cand - v)
            if best is None or e < best[0]:
                best = (e, cand)
    return best[1]


def _moved(limits, before, after):
    """``(joint, qpos address, dof address, corrected orientation)`` of each ball joint
    whose orientation the correction changed."""
    out = []
    for jl, qa, va in zip(limits.joints, limits._qadr, limits._vadr, strict=True):
        if not np.array_equal(before[qa : qa + 4], after[qa : qa + 4]):
            out.append((jl, qa, va, after[qa : qa + 4].copy()))
    return out


@needs_solve
@pytest.mark.parametrize("engine", ["numba", "python"])
@pytest.mark.parametrize("twist", [False, True])
def test_ball_rates_are_the_mass_metric_projection(floating, engine, twist):
    lim = SwingTwistLimit((40.0, 35.0), (-10.0, 10.0)) if twist else SwingCone(45.0)
    limits = JointLimits(floating, {"sh": lim, "wr": lim}, engine=engine)
    d = mujoco.MjData(floating)
    checked = 0
    for qpos, qvel in _random_states(floating, 40, seed=1 + twist):
        d.qpos[:], d.qvel[:] = qpos, qvel
        mujoco.mj_forward(floating, d)
        before = mujoco.MjData(floating)
        before.qpos[:], before.qvel[:] = qpos, qvel
        mujoco.mj_forward(floating, before)
        assert limits.apply(d) == 2
        ref = _reference_rates(floating, before, _moved(limits, qpos, d.qpos), qvel)
        np.testing.assert_allclose(d.qvel, ref, atol=1e-9 * (1 + np.abs(qvel).max()))
        checked += 1
    assert checked == 40


@needs_solve
def test_engines_agree_bit_for_bit(floating):
    states = _random_states(floating, 30, seed=7)
    lim = SwingCone(45.0)
    out = {}
    for engine in ("numba", "python"):
        limits = JointLimits(floating, {"sh": lim, "wr": lim}, engine=engine)
        rows = []
        d = mujoco.MjData(floating)
        for qpos, qvel in states:
            d.qpos[:], d.qvel[:] = qpos, qvel
            mujoco.mj_forward(floating, d)
            limits.apply(d)
            rows.append(np.concatenate([d.qpos, d.qvel]))
        out[engine] = np.array(rows)
    assert np.array_equal(out["numba"], out["python"])


@needs_solve
@pytest.mark.parametrize("engine", ["numba", "python"])
def test_no_correction_adds_kinetic_energy(floating, engine):
    limits = JointLimits(floating, {"sh": SwingCone(45.0), "wr": SwingCone(30.0)}, engine=engine)
    d = mujoco.MjData(floating)
    drops = []
    for qpos, qvel in _random_states(floating, 60, seed=3):
        d.qpos[:], d.qvel[:] = qpos, qvel
        mujoco.mj_forward(floating, d)
        e0 = _energy(floating, d)
        limits.apply(d)
        e1 = _energy(floating, d)  # (the same mass matrix: d was not forwarded again)
        assert e1 <= e0 * (1.0 + 1e-12) + 1e-12
        drops.append(e0 - e1)
    assert max(drops) > 0.0  # outward rates were removed


@needs_solve
def test_the_joint_local_clip_adds_energy_there(floating):
    # what the rule replaces: the joint-local clip (apply_batch's, with no MjData) raises
    # the energy of some of the same corrections on this floating base
    limits = JointLimits(floating, {"sh": SwingCone(45.0), "wr": SwingCone(30.0)})
    d = mujoco.MjData(floating)
    raised = 0
    for qpos, qvel in _random_states(floating, 60, seed=3):
        d.qpos[:], d.qvel[:] = qpos, qvel
        mujoco.mj_forward(floating, d)
        e0 = _energy(floating, d)
        qp, qv = d.qpos[None].copy(), d.qvel[None].copy()
        limits.apply_batch(qp, qv)
        d.qvel[:] = qv[0]
        raised += _energy(floating, d) > e0 * (1.0 + 1e-9)
    assert raised > 0


@needs_solve
def test_apply_batch_keeps_the_joint_local_clip(floating):
    limits = JointLimits(floating, {"sh": SwingCone(45.0)})
    states = _random_states(floating, 10, seed=5)
    qpos = np.array([s[0] for s in states])
    qvel = np.array([s[1] for s in states])
    v0 = qvel.copy()
    moved = limits.apply_batch(qpos, qvel)
    assert moved[:, 0].all()
    jl, qa, va = limits.joints[0], limits._qadr[0], limits._vadr[0]
    for s in range(len(states)):
        want = jl.clip_velocity(qpos[s, qa : qa + 4], v0[s, va : va + 3])
        np.testing.assert_allclose(qvel[s, va : va + 3], want, atol=1e-12)
        others = np.r_[0:va, va + 3 : floating.nv]
        assert np.array_equal(qvel[s, others], v0[s, others])


@needs_solve
def test_an_mjdata_with_no_mass_matrix_gets_the_rates_own_metric(floating):
    # never stepped or forwarded: no factor to solve with, so the joint's own rates lose
    # their outward part (what the joint-local clip does), nothing else changes
    limits = JointLimits(floating, {"sh": SwingCone(45.0)})
    qpos, qvel = _random_states(floating, 1, seed=9)[0]
    d = mujoco.MjData(floating)
    d.qpos[:], d.qvel[:] = qpos, qvel
    assert limits.apply(d) == 1
    jl, qa, va = limits.joints[0], limits._qadr[0], limits._vadr[0]
    want = jl.clip_velocity(d.qpos[qa : qa + 4], qvel[va : va + 3])
    np.testing.assert_allclose(d.qvel[va : va + 3], want, atol=1e-12)
    others = np.r_[0:va, va + 3 : floating.nv]
    assert np.array_equal(d.qvel[others], qvel[others])


@needs_solve
def test_balls_and_groups_are_projected_together(floating):
    # the hinge pair and both ball joints in one JointLimits: the compiled engine (one
    # call) and the Python path agree bit for bit, and the energy does not rise
    spec = {"sh": SwingCone(45.0), "wr": SwingCone(30.0), "hx+hy": SwingCone(20.0)}
    states = _random_states(floating, 20, seed=11)
    out = {}
    for engine in ("numba", "python"):
        limits = JointLimits(floating, spec, engine=engine)
        d = mujoco.MjData(floating)
        rows = []
        for k, (qpos, qvel) in enumerate(states):
            qpos = qpos.copy()
            qpos[7:9] = np.radians([60.0, -50.0]) * (1 if k % 2 else -1)
            d.qpos[:], d.qvel[:] = qpos, qvel
            mujoco.mj_forward(floating, d)
            e0 = _energy(floating, d)
            assert limits.apply(d) == 3
            assert _energy(floating, d) <= e0 * (1.0 + 1e-12) + 1e-12
            rows.append(np.concatenate([d.qpos, d.qvel]))
        out[engine] = np.array(rows)
    assert np.array_equal(out["numba"], out["python"])


@needs_solve
@pytest.mark.parametrize("limiter", ["cone", "swingtwist", "som_geometric"])
def test_a_floating_base_ball_joint_does_not_diverge(floating_file, limiter):
    # the joint-local clip made these runs diverge (NaN accelerations) within 0.4 s
    setup = build_setup(limiter, floating_file, joints=["sh"])
    for seed in (0, 1):
        r = run(setup, "random_swings", seed=seed, steps=800)
        m = metrics(r)
        assert np.isfinite(m["violation_deg_max"])
        assert m["violation_deg_max"] <= 0.1


@needs_solve
def test_the_compiled_callback_equals_the_dispatcher(floating):
    lim = {"sh": SwingCone(45.0), "wr": SwingCone(30.0)}
    traj = {}
    for compiled in (False, True):
        limits = JointLimits(floating, lim)
        d = mujoco.MjData(floating)
        qpos, qvel = _random_states(floating, 1, seed=13)[0]
        d.qpos[:], d.qvel[:] = qpos, qvel
        rows = []
        with limits.attached(compiled=compiled):
            for _ in range(200):
                d.ctrl[:] = [0.3, -0.2]
                mujoco.mj_step(floating, d)
                rows.append(np.concatenate([d.qpos, d.qvel]))
        traj[compiled] = np.array(rows)
        assert limits.corrections > 0
    assert np.array_equal(traj[False], traj[True])


def test_forward_runs_with_the_datas_own_model(floating):
    # a copy with its arm moved (as domain randomisation would): forward=True must
    # describe the copy, not the limits' model
    other = mujoco.MjModel.from_xml_string(FLOATING)
    other.body_pos[other.body("upper").id] += (0.0, 0.0, 0.5)
    limits = JointLimits(floating, {"sh": SwingCone(45.0)})
    d = mujoco.MjData(other)
    d.qpos[:], d.qvel[:] = _random_states(floating, 1, seed=2)[0]
    mujoco.mj_forward(other, d)
    assert limits.apply(d, forward=True) == 1
    ref = mujoco.MjData(other)
    ref.qpos[:], ref.qvel[:] = d.qpos, d.qvel
    mujoco.mj_forward(other, ref)
    np.testing.assert_allclose(d.xpos, ref.xpos, atol=1e-12)


def test_a_model_with_the_same_joints_on_another_tree_is_refused(floating):
    # the velocity rule solves with the limits' model and the MjData's factor: their
    # trees must be the same (joint layout alone is not enough)
    flat = """
<mujoco>
  <worldbody>
    <body name="root" pos="0 0 1"><freejoint/><geom type="box" size="0.1 0.1 0.1" mass="5"/>
      <body pos="0.1 0 0"><joint name="hx" type="hinge" axis="1 0 0"/><geom size="0.01"/>
        <body><joint name="hy" type="hinge" axis="0 1 0"/><geom size="0.01"/></body></body>
      <body pos="-0.1 0 0"><joint name="sh" type="ball"/><geom size="0.01"/></body>
      <body pos="-0.1 0 -0.3"><joint name="el" type="hinge" axis="1 0 0"/><geom size="0.01"/></body>
      <body pos="-0.1 0 -0.5"><joint name="wr" type="ball"/><geom size="0.01"/></body>
    </body>
  </worldbody>
</mujoco>"""
    other = mujoco.MjModel.from_xml_string(flat)
    assert (other.nq, other.nv) == (floating.nq, floating.nv)
    limits = JointLimits(floating, {"sh": SwingCone(45.0)})
    from jointlimit.runtime.attach import JointLimitError

    with pytest.raises(JointLimitError, match="another model"):
        limits.apply(mujoco.MjData(other))


def test_small_api_inputs_are_checked(floating):
    from jointlimit.runtime.attach import JointLimitError, LimitsSetupError, LimitsSetupTypeError

    limits = JointLimits(floating, {"sh": SwingCone(45.0)})
    d = mujoco.MjData(floating)
    with pytest.raises(LimitsSetupTypeError, match="forward must be True or False"):
        limits.apply(d, forward="no")  # bool("no") is True
    assert limits.apply(d, forward=np.bool_(False)) == 0
    with pytest.raises(JointLimitError, match="'zz' is not a governed joint"):
        limits.joint_quat(d, "zz")
    arm = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
    with pytest.raises(JointLimitError, match="another model"):
        limits.joint_quat(mujoco.MjData(arm), "sh")
    np.testing.assert_array_equal(limits.joint_quat(d, "sh"), d.qpos[9:13])
    with pytest.raises(LimitsSetupError, match="corrections must be a count"):
        limits.corrections = -1
    with pytest.raises(LimitsSetupTypeError, match="corrections must be an integer"):
        limits.corrections = 1.5
    limits.corrections = 0


_FIRST_APPLY = """\
import mujoco
import jointlimit as jl
from jointlimit.runtime import hinge_kernels
m = mujoco.MjModel.from_xml_path(str(jl.default_map_path().parent / "arm.xml"))
d = mujoco.MjData(m)
jl.JointLimits(m, jl.SwingCone(45.0)).apply(d)
print(sum(hinge_kernels.apply_balls_ptrs.stats.cache_hits.values()))
"""


@needs_solve
def test_the_ball_joints_projection_loads_from_the_disk_cache():
    # (it once called mj_solveM through a ctypes pointer compiled in, which numba does
    # not cache: every process compiled it again at its first apply, about 9 s)
    import subprocess
    import sys

    m = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
    d = mujoco.MjData(m)
    mujoco.mj_step(m, d)
    JointLimits(m, SwingCone(45.0)).apply(d)  # compiled and saved here if not yet
    out = subprocess.run(
        [sys.executable, "-c", _FIRST_APPLY], capture_output=True, text=True, check=True
    )
    assert int(out.stdout.split()[-1]) > 0
