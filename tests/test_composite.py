"""Composite joints: groups of hinges governed as one orientation by JointLimits."""

import mujoco
import numpy as np
import pytest

import jointlimit
from jointlimit import JointLimits, SwingCone
from jointlimit.geometry import quaternion as quat
from jointlimit.runtime import composite
from jointlimit.runtime.composite import CompositeJointError, find_shoulders

# A welded torso with: a three-hinge shoulder on one body (z, y, x, turned body frame), a
# two-hinge shoulder on two bodies a few cm apart with a turned second body, and joints
# for the refusals (a slide, a ball, an elbow below a hinge of the first arm).
XML = """
<mujoco model="hinge_arms">
  <option timestep="0.002"/>
  <default>
    <joint damping="0.2" armature="0.01" limited="true"/>
    <geom type="capsule" size="0.03" contype="0" conaffinity="0" mass="1"/>
  </default>
  <worldbody>
    <body name="torso" pos="0 0 1">
      <geom type="box" size="0.1 0.1 0.2"/>
      <body name="r_arm" pos="0 -0.2 0.15" quat="0.9 0.1 0.3 0.2">
        <joint name="r_rz" type="hinge" axis="0 0 1" range="-90 90"/>
        <joint name="r_ry" type="hinge" axis="0 1 0" range="-90 90"/>
        <joint name="r_rx" type="hinge" axis="1 0 0" range="-60 90"/>
        <geom fromto="0 0 0 0 0 -0.3"/>
        <body name="r_fore" pos="0 0 -0.3">
          <joint name="r_elbow" type="hinge" axis="1 0 0" range="0 150"/>
          <geom fromto="0 0 0 0 0 -0.25"/>
        </body>
      </body>
      <body name="l_link" pos="0 0.2 0.15">
        <joint name="l_pitch" type="hinge" axis="0 1 0" range="-120 60"/>
        <geom type="sphere" size="0.02"/>
        <body name="l_arm" pos="0 0.04 0" quat="0.7071068 0.7071068 0 0">
          <joint name="l_roll" type="hinge" axis="1 0 0" range="-30 150"/>
          <geom fromto="0 0 0 0 0.3 0"/>
        </body>
      </body>
      <body name="extra" pos="0 0 -0.3">
        <joint name="slider" type="slide" axis="0 0 1" range="-0.1 0.1"/>
        <geom type="sphere" size="0.02"/>
        <body name="extra2">
          <joint name="knob" type="ball" range="0 60"/>
          <geom type="sphere" size="0.02"/>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""
R3 = ("r_rz", "r_ry", "r_rx")
L2 = ("l_pitch", "l_roll")


@pytest.fixture(scope="module")
def model():
    return mujoco.MjModel.from_xml_string(XML)


def _body(m, name):
    return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)


def _random_state(m, rng, groups):
    d = mujoco.MjData(m)
    for cj in groups:
        lo, hi = cj.chain.lower, cj.chain.upper
        d.qpos[cj.qadr] = rng.uniform(lo - 0.6, hi + 0.6)
        d.qvel[cj.vadr] = rng.normal(0.0, 3.0, len(cj.vadr))
    return d


def _relative(m, d, first_body, last_body):
    """MuJoCo's orientation of last_body relative to first_body's frame at rest."""
    parent = m.body_parentid[first_body]
    rest = quat.multiply(d.xquat[parent], m.body_quat[first_body])
    return quat.multiply(quat.conjugate(rest), d.xquat[last_body])


@pytest.mark.parametrize(
    ("names", "first", "last"), [(R3, "r_arm", "r_arm"), (L2, "l_link", "l_arm")]
)
def test_orientation_matches_mujoco_kinematics(model, names, first, last):
    cj = composite.bind(model, names, SwingCone(45.0))
    rng = np.random.default_rng(0)
    for _ in range(20):
        d = _random_state(model, rng, [cj])
        mujoco.mj_kinematics(model, d)
        ref = _relative(model, d, _body(model, first), _body(model, last))
        assert np.degrees(quat.geodesic_angle(cj.orientation(d.qpos), ref)) < 1e-9


@pytest.mark.parametrize(("names", "last"), [(R3, "r_arm"), (L2, "l_arm")])
def test_angular_velocity_matches_mujoco(model, names, last):
    cj = composite.bind(model, names, SwingCone(45.0))
    rng = np.random.default_rng(1)
    res = np.zeros(6)
    for _ in range(10):
        d = _random_state(model, rng, [cj])
        mujoco.mj_forward(model, d)
        mujoco.mj_objectVelocity(model, d, mujoco.mjtObj.mjOBJ_XBODY, _body(model, last), res, 1)
        assert np.allclose(cj.angular_velocity(d.qpos, d.qvel), res[:3], atol=1e-9)


def test_hinge_order_is_kinematic_and_defaults(model):
    limits = JointLimits(model, SwingCone(40.0), joints=[("r_rx", "r_rz", "r_ry")])
    (cj,) = limits.composites
    assert cj.hinges == R3 and limits.joint_names == ["r_rz+r_ry+r_rx"]
    # limb axis: toward the child body r_fore; neutral: the middle of the ranges
    assert np.allclose(cj.limit.limb_axis, [0, 0, -1])
    mid = cj.chain.compose(np.radians([0.0, 0.0, 15.0]))
    assert np.degrees(quat.geodesic_angle(cj.limit.neutral, mid)) < 1e-9


def test_overrides_per_group(model):
    axis = {"l_pitch+l_roll": [0.0, 1.0, 0.0]}
    neutral = {L2: quat.identity()}
    limits = JointLimits(
        model, SwingCone(40.0), joints=["l_pitch+l_roll"], limb_axis=axis, neutral=neutral
    )
    cj = limits.composites[0]
    assert np.allclose(cj.limit.limb_axis, [0, 1, 0]) and np.allclose(
        cj.limit.neutral, [1, 0, 0, 0]
    )


def test_mapping_of_limiters_with_group_keys(model):
    limits = JointLimits(model, {R3: SwingCone(30.0), "knob": SwingCone(50.0), L2: SwingCone(20.0)})
    assert limits.joint_names == ["knob", "r_rz+r_ry+r_rx", "l_pitch+l_roll"]
    assert [cj.limiter.half_angle_deg for cj in limits.composites] == [30.0, 20.0]


@pytest.mark.parametrize(
    ("joints", "match"),
    [
        ([("r_rz",)], "2 or 3 hinges; got 1"),
        ([("r_rz", "r_ry", "r_rx", "r_elbow")], "2 or 3 hinges; got 4"),
        ([("r_rz", "r_rz")], "names joint 'r_rz' twice"),
        ([("r_rz", "knob")], "is a ball joint, not a hinge"),
        ([("slider", "l_pitch")], "is a slide joint, not a hinge"),
        ([("r_rz", "nope")], "unknown joint 'nope'"),
        ([("r_rx", "l_roll")], "not on one chain"),
        ([("r_rz", "r_rx")], "turns the chain between"),
        ([("r_rz", "r_ry"), ("r_ry", "r_rx")], "in two composite joints"),
    ],
)
def test_refusals(model, joints, match):
    with pytest.raises(CompositeJointError, match=match) as info:
        JointLimits(model, SwingCone(40.0), joints=joints)
    assert isinstance(info.value, jointlimit.Error)


def test_parallel_hinges_are_refused():
    """Two hinges about one axis (on one body, or on two with the axis carried along)
    are one hinge: the group cannot aim the limb."""
    for inner in ('<joint name="b" type="hinge" axis="-2 0 0"/>', ""):
        second = "" if inner else '<body name="fore"><joint name="b" type="hinge" axis="0 0 1"/>'
        xml = f"""<mujoco><worldbody><body name="torso" pos="0 0 1">
        <geom type="sphere" size="0.1" mass="1"/>
        <body name="arm"><joint name="a" type="hinge" axis="1 0 0"/>{inner}
        <geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.04" mass="1"/>
        {second}{'<geom type="sphere" size="0.03" mass="0.5"/></body>' if second else ""}
        </body></body></worldbody></mujoco>"""
        if not inner:  # the second body turned so that its z axis is the first's x axis
            xml = xml.replace('<body name="fore">', '<body name="fore" euler="0 90 0">')
        m = mujoco.MjModel.from_xml_string(xml)
        with pytest.raises(CompositeJointError, match="'a' and 'b' turn about parallel axes"):
            JointLimits(m, SwingCone(40.0), joints=[("a", "b")])


def test_find_shoulders_by_name_and_structure(model):
    m = mujoco.MjModel.from_xml_string(
        XML.replace('"r_rz"', '"r_shoulder_rz"')
        .replace('"r_ry"', '"r_shoulder_ry"')
        .replace('"r_rx"', '"r_shoulder_rx"')
        .replace('"l_pitch"', '"l_shoulder_pitch"')
        .replace('"l_roll"', '"l_shoulder_roll"')
    )
    assert find_shoulders(m) == [
        ("r_shoulder_rz", "r_shoulder_ry", "r_shoulder_rx"),
        ("l_shoulder_pitch", "l_shoulder_roll"),
    ]
    with pytest.raises(CompositeJointError, match="no shoulder groups") as err:
        find_shoulders(model)
    # (the model's ball joint is named, with how to govern it)
    assert "its ball joints (knob) are governed by name or by 'all'" in str(err.value)


def _energy(m, d, v=None):
    """0.5 v^T M v with the mass matrix d holds (what mj_energyVel reads)."""
    v = d.qvel if v is None else v
    res = np.zeros(m.nv)
    mujoco.mj_mulM(m, d, res, np.asarray(v, dtype=float))
    return 0.5 * float(res @ v)


def _rates_out(cj, qpos, qvel):
    """(outward swing rate, twist rate) of a group at its orientation, from the chain's
    rate Jacobian and the ball joint's formulas (not the composite kernels' rows)."""
    w = cj.angular_velocity(qpos, qvel)
    q = cj.orientation(qpos)
    dirn = quat.rotate(q, cj.limit.limb_axis)
    n = cj.limit.neutral_direction
    u = dirn * (dirn @ n) - n
    wp = quat.rotate(q, w)
    out = 0.0
    if np.linalg.norm(u) > 1e-6:
        out = float(wp @ np.cross(dirn, u / np.linalg.norm(u)))
    return out, float(wp @ dirn)


def _moving_state(m, rng, groups):
    d = _random_state(m, rng, groups)
    d.qvel[:] += rng.normal(0.0, 1.0, m.nv)  # the torso and the other joints move too
    mujoco.mj_forward(m, d)  # the mass matrix at these positions
    return d


@pytest.mark.parametrize("twist", ["free", "zero"])
def test_correction_holds_the_cone_inside_the_ranges_without_adding_energy(model, twist):
    cone = SwingCone(35.0, twist=twist)
    limits = JointLimits(model, cone, joints=[R3, L2], engine="python")
    rng = np.random.default_rng(2)
    moved = drops = both = 0
    for _ in range(40):
        d = _moving_state(model, rng, limits.composites)
        before, qpos0 = _energy(model, d), d.qpos.copy()
        if not limits.apply(d):
            for cj in limits.composites:
                assert cj.violation(d.qpos) <= cone.tol_deg + 1e-9
            continue
        moved += 1
        after = _energy(model, d)
        assert after <= before * (1.0 + 1e-12) + 1e-12
        drops += after < before * (1.0 - 1e-9)
        corrected = [cj for cj in limits.composites if np.any(d.qpos[cj.qadr] != qpos0[cj.qadr])]
        both += len(corrected) == 2
        scale = 1.0 + np.abs(d.qvel).max()
        for cj in corrected:
            # three hinges reach the cone exactly where the ranges allow; a hinge at its
            # bound leaves the alternating rounds a small remainder
            assert cj.violation(d.qpos) < (0.01 if cj.chain.size == 3 else 1.0)
            assert cj.chain.in_range(cj.angles(d.qpos))
            out, spin = _rates_out(cj, d.qpos, d.qvel)
            assert out <= 1e-9 * scale  # no outward swing rate at the new orientation
            if twist == "zero":
                assert abs(spin) <= 1e-9 * scale
    assert moved > 10 and drops > 5 and both > 3


def test_energy_falls_by_the_closed_form_and_matches_a_dense_projection(model):
    """One row: E falls by exactly (g.v)^2 / (2 g^T M^-1 g); two groups with swing and
    twist rows: the velocity is the M-nearest one meeting every row (an active-set
    enumeration over a dense M as reference)."""
    import itertools

    for twist, joints in (("free", [R3]), ("zero", [R3, L2])):
        limits = JointLimits(model, SwingCone(35.0, twist=twist), joints=joints, engine="python")
        rng = np.random.default_rng(11)
        checked = 0
        for _ in range(30):
            d = _moving_state(model, rng, limits.composites)
            v0, qpos0 = d.qvel.copy(), d.qpos.copy()
            if not limits.apply(d):
                continue
            dense = np.zeros((model.nv, model.nv))
            mujoco.mj_fullM(model, d, dense)
            rows, eq = [], []
            for cj in limits.composites:
                if np.all(d.qpos[cj.qadr] == qpos0[cj.qadr]):
                    continue
                q = cj.orientation(d.qpos)
                jac = cj.chain.rate_jacobian(cj.angles(d.qpos))  # child frame
                dirn = quat.rotate(q, cj.limit.limb_axis)
                n = cj.limit.neutral_direction
                u = dirn * (dirn @ n) - n
                # no outward direction where the limb points along the neutral one
                k = np.cross(dirn, u / np.linalg.norm(u)) if np.linalg.norm(u) > 1e-9 else None
                for axis, is_eq in ((k, False), (dirn, True)):
                    if (is_eq and twist == "free") or axis is None:
                        continue
                    g = np.zeros(model.nv)
                    # the rate of w . axis per unit rate of each hinge (first frame)
                    g[cj.vadr] = [quat.rotate(q, jac[:, i]) @ axis for i in range(len(cj.vadr))]
                    rows.append(g)
                    eq.append(is_eq)
            G = np.array(rows)
            Minv = np.linalg.inv(dense)
            A = G @ Minv @ G.T
            b = G @ v0
            best = None
            for active in itertools.product([False, True], repeat=len(rows)):
                act = [i for i in range(len(rows)) if active[i] or eq[i]]
                lam = np.zeros(len(rows))
                if act:
                    lam[act] = np.linalg.solve(A[np.ix_(act, act)], b[act])
                v = v0 - Minv @ G.T @ lam
                ok = all(lam[i] >= -1e-9 for i in act if not eq[i])
                ok = ok and all(G[i] @ v <= 1e-9 * (1 + abs(b).max()) for i in range(len(rows)))
                if ok:
                    e = (v - v0) @ dense @ (v - v0)
                    if best is None or e < best[0]:
                        best = (e, v)
            np.testing.assert_allclose(d.qvel, best[1], rtol=1e-9, atol=1e-9)
            if len(rows) == 1 and b[0] > 0:
                drop = 0.5 * v0 @ dense @ v0 - 0.5 * d.qvel @ dense @ d.qvel
                assert drop == pytest.approx(b[0] ** 2 / (2 * A[0, 0]), rel=1e-9)
            checked += 1
        assert checked > 5


def test_without_a_mass_matrix_the_outward_rate_is_still_removed(model):
    """An MjData never forwarded has no mass matrix: the rows are projected in the
    plain metric of the rates (the outward rate goes, nothing else changes)."""
    limits = JointLimits(model, SwingCone(35.0, twist="free"), joints=[R3], engine="python")
    (cj,) = limits.composites
    rng = np.random.default_rng(12)
    moved = 0
    for _ in range(30):
        d = _random_state(model, rng, [cj])
        d.qvel[:] += rng.normal(0.0, 1.0, model.nv)
        v0 = d.qvel.copy()
        if limits.apply(d):
            moved += 1
            others = np.setdiff1d(np.arange(model.nv), cj.vadr)
            assert np.array_equal(d.qvel[others], v0[others])
            assert _rates_out(cj, d.qpos, d.qvel)[0] <= 1e-9 * (1 + np.abs(v0).max())
    assert moved > 5


def test_two_hinges_nearest_reachable_orientation_in_range(model):
    limits = JointLimits(model, SwingCone(30.0, twist="free"), joints=[L2], engine="python")
    (cj,) = limits.composites
    rng = np.random.default_rng(3)
    worst = 0.0
    for _ in range(40):
        d = _random_state(model, rng, [cj])
        if limits.apply(d):
            assert cj.chain.in_range(cj.angles(d.qpos))
            worst = max(worst, float(cj.violation(d.qpos)))
    assert worst < 0.1


def test_valid_states_are_left_alone(model):
    limits = JointLimits(model, SwingCone(60.0, twist="free"), joints=[R3, L2], engine="python")
    d = mujoco.MjData(model)
    for cj in limits.composites:  # near the neutral orientations
        d.qpos[cj.qadr] = cj.centre + cj.ref + 0.1
    before = d.qpos.copy(), d.qvel.copy()
    assert limits.apply(d) == 0
    assert np.array_equal(d.qpos, before[0]) and np.array_equal(d.qvel, before[1])


def test_apply_batch_matches_apply_and_checks_everything_first(model):
    limits = JointLimits(model, SwingCone(35.0, twist="free"), joints=[R3, L2, "knob"])
    rng = np.random.default_rng(4)
    datas = [_random_state(model, rng, limits.composites) for _ in range(12)]
    qpos = np.stack([d.qpos for d in datas])
    qvel = np.stack([d.qvel for d in datas])
    moved = limits.apply_batch(qpos, qvel)
    assert moved.shape == (12, 3) and moved[:, 1:].any()
    for i, d in enumerate(datas):
        # apply_batch builds the mass matrix at the positions before the correction, as
        # mj_forward does
        mujoco.mj_forward(model, d)
        assert limits.apply(d) == moved[i].sum()
        assert np.allclose(qpos[i], d.qpos, atol=1e-12) and np.allclose(qvel[i], d.qvel, atol=1e-11)
    bad = np.stack([d.qpos for d in datas])
    bad[5, limits.composites[1].qadr[0]] = np.nan
    keep = bad.copy()
    with pytest.raises(jointlimit.JointLimitError, match="simulation 5"):
        limits.apply_batch(bad, qvel.copy())
    assert np.array_equal(bad, keep, equal_nan=True)


@pytest.mark.parametrize("engine", ["python", "numba"])
@pytest.mark.parametrize("angle", [np.inf, np.nan, 1e17, -2e9])
def test_diverged_hinge_angles_are_reported_and_nothing_is_written(model, engine, angle):
    """Angles past 1e9 rad (float spacing over 1e-7 rad) are a diverged state as NaN is:
    at 1e20 and beyond the two engines wrote hinge angles up to 2 rad apart."""
    limits = JointLimits(model, SwingCone(35.0), joints=[R3, L2], engine=engine)
    d = _random_state(model, np.random.default_rng(5), limits.composites)
    d.qpos[limits.composites[1].qadr[1]] = angle
    keep = d.qpos.copy()
    with pytest.raises(jointlimit.JointLimitError, match=r"not finite or past ±1e\+09 rad"):
        limits.apply(d)
    assert np.array_equal(d.qpos, keep, equal_nan=True)
    d.qpos[limits.composites[1].qadr[1]] = 0.9e9 * np.sign(angle) if np.isfinite(angle) else 0.5
    assert limits.apply(d) >= 0  # a large angle within the bound is corrected as before


@pytest.mark.parametrize("engine", ["python", "numba"])
def test_diverged_hinge_rates_are_refused_and_nothing_is_written(model, engine):
    """A corrected group's finite but huge hinge rates (past MAX_RATE, 1e100 rad/s) are
    a diverged state, refused like NaN rates (the velocity rule's products would
    overflow), in ``apply`` and ``apply_batch``; just under the cap they are corrected to
    finite rates."""
    limits = JointLimits(model, SwingCone(35.0), joints=[R3], engine=engine)
    (cj,) = limits.composites
    rng = np.random.default_rng(6)
    d = _random_state(model, rng, limits.composites)
    while cj.violation(d.qpos) < 1.0:
        d = _random_state(model, rng, limits.composites)
    d.qvel[cj.vadr] = [1e101, -1e101, 1e101]
    keep = (d.qpos.copy(), d.qvel.copy())
    with pytest.raises(jointlimit.JointLimitError, match="rates, or rates over 1e[+]100 rad/s"):
        limits.apply(d)
    assert np.array_equal(d.qpos, keep[0]) and np.array_equal(d.qvel, keep[1])
    qpos, qvel = d.qpos[None].copy(), d.qvel[None].copy()
    with pytest.raises(jointlimit.JointLimitError, match="simulation 0"):
        limits.apply_batch(qpos, qvel)
    assert np.array_equal(qpos[0], keep[0]) and np.array_equal(qvel[0], keep[1])
    d.qvel[cj.vadr] = [1e99, -1e99, 1e99]
    assert limits.apply(d) == 1
    assert np.isfinite(d.qvel).all()


def test_dispatcher_corrects_composites_every_step(model):
    limits = JointLimits(model, SwingCone(25.0, twist="free"), joints=[R3], engine="python")
    (cj,) = limits.composites
    d = mujoco.MjData(model)
    d.qfrc_applied[cj.vadr] = [0.0, 30.0, 30.0]
    free = mujoco.MjData(model)
    free.qfrc_applied[:] = d.qfrc_applied
    with limits.attached():
        for _ in range(300):
            mujoco.mj_step(model, d)
            # corrected at the start of each step: at most one step's motion outside
            assert cj.violation(d.qpos) < 0.5
    assert limits.corrections > 0
    for _ in range(300):
        mujoco.mj_step(model, free)
    assert cj.violation(free.qpos) > 5.0  # without the limits the push goes far out


def test_compiled_engine_equals_the_python_engine(model):
    pytest.importorskip("numba")
    joints = [R3, L2, "knob"]
    from jointlimit.geometry.swingtwist import SwingTwistLimit

    limiters = (
        SwingCone(35.0, twist="free"),
        SwingCone(30.0),
        SwingTwistLimit(swing_deg=(40.0, 25.0), twist_deg=(-30.0, 50.0)),
    )
    for cone in limiters:
        fast = JointLimits(model, cone, joints=joints, engine="numba")
        slow = JointLimits(model, cone, joints=joints, engine="python")
        rng = np.random.default_rng(6)
        datas = [_random_state(model, rng, slow.composites) for _ in range(20)]
        qpos = np.stack([d.qpos for d in datas])
        qvel = np.stack([d.qvel for d in datas])
        q2, v2 = qpos.copy(), qvel.copy()
        assert np.array_equal(fast.apply_batch(qpos, qvel), slow.apply_batch(q2, v2))
        assert np.array_equal(qpos, q2) and np.array_equal(qvel, v2)
        for i, d in enumerate(datas):  # one MjData at a time
            e = mujoco.MjData(model)
            e.qpos[:], e.qvel[:] = d.qpos, d.qvel
            d.qpos[:] = d.qpos + 0.3
            e.qpos[:] = d.qpos
            if i % 2:  # with a mass matrix (every other one without: the rates' metric)
                mujoco.mj_forward(model, d)
                mujoco.mj_forward(model, e)
            assert fast.apply(d) == slow.apply(e)
            assert np.array_equal(d.qpos, e.qpos) and np.array_equal(d.qvel, e.qvel)
        assert fast.corrections == slow.corrections > 0


def test_compiled_engine_reports_non_finite_angles_and_writes_nothing(model):
    pytest.importorskip("numba")
    limits = JointLimits(model, SwingCone(35.0), joints=[R3, L2], engine="numba")
    d = _random_state(model, np.random.default_rng(7), limits.composites)
    d.qpos[limits.composites[1].qadr[0]] = np.nan
    keep = d.qpos.copy()
    with pytest.raises(
        jointlimit.JointLimitError, match="l_pitch\\+l_roll. has hinge angles that are not finite"
    ):
        limits.apply(d)
    assert np.array_equal(d.qpos, keep, equal_nan=True)
    qpos = np.stack([keep, keep])
    with pytest.raises(jointlimit.JointLimitError, match="simulation 0"):
        limits.apply_batch(qpos)


def test_compiled_callback_governs_composite_joints(model):
    pytest.importorskip("numba")
    limits = JointLimits(model, SwingCone(35.0), joints=[R3])
    cj = limits.composites[0]
    d = _random_state(model, np.random.default_rng(9), [cj])
    with limits.attached(compiled=True):
        for _ in range(5):
            mujoco.mj_step(model, d)
    assert limits.corrections > 0 and cj.violation(d.qpos) < 2.0


# A gymnasium-style shoulder (two hinges on oblique axes, -85..60 deg) and, in the same
# model, unnamed hinges and a ball joint.
OBLIQUE_XML = """
<mujoco>
  <option timestep="0.002"/>
  <worldbody>
    <body name="torso" pos="0 0 1">
      <geom type="box" size=".1 .1 .2" mass="10"/>
      <body name="ua" pos="0.15 0 0.15">
        <joint name="right_shoulder1" type="hinge" axis="2 1 1" range="-85 60" damping="0.5"/>
        <joint name="right_shoulder2" type="hinge" axis="0 -1 1" range="-85 60" damping="0.5"/>
        <geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.04" mass="2"/>
        <body pos="0 0 -0.3"><geom type="sphere" size="0.03" mass="1"/></body>
      </body>
      <body pos="-0.15 0 0.15">
        <joint type="hinge" axis="0 1 0" range="-90 90" damping="0.5"/>
        <joint type="hinge" axis="1 0 0" range="-90 90" damping="0.5"/>
        <geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.04" mass="2"/>
        <body pos="0 0 -0.3"><geom type="sphere" size="0.03" mass="1"/></body>
      </body>
      <body name="neck" pos="0 0 .25">
        <joint name="neck" type="ball" damping="0.3"/>
        <geom type="sphere" size=".08" pos="0 0 .1" mass="3"/>
      </body>
    </body>
  </worldbody>
</mujoco>
"""
OBLIQUE = ("right_shoulder1", "right_shoulder2")


def test_swing_twist_on_an_oblique_hinge_shoulder_in_both_engines():
    """The swing-twist limit on a gymnasium-style shoulder: the numba engine used to
    report a non-finite orientation from its limiter at the first state (the group's
    limiter ran the map kernel); it must move the hinges as the Python engine does."""
    pytest.importorskip("numba")
    from jointlimit.geometry.swingtwist import SwingTwistLimit

    m = mujoco.MjModel.from_xml_string(OBLIQUE_XML)
    st = SwingTwistLimit((30.0, 20.0), (-10.0, 10.0))
    fast = JointLimits(m, st, joints=[OBLIQUE], engine="numba")
    slow = JointLimits(m, st, joints=[OBLIQUE], engine="python")
    assert composite._engine(fast) is not None  # the compiled kernels, not a fallback
    d, e = mujoco.MjData(m), mujoco.MjData(m)
    assert fast.apply(d) == slow.apply(e) == 1  # the rest pose lies outside the limit
    assert np.array_equal(d.qpos, e.qpos) and np.all(np.isfinite(d.qpos))
    cj = slow.composites[0]
    assert (
        cj.violation(d.qpos) < 1e-6 and cj.chain.in_range(cj.angles(d.qpos[None]), tol=1e-9).all()
    )
    rng = np.random.default_rng(11)
    for _ in range(30):
        d.qpos[cj.qadr] = e.qpos[cj.qadr] = rng.uniform(cj.chain.lower, cj.chain.upper)
        d.qvel[cj.vadr] = e.qvel[cj.vadr] = rng.normal(0.0, 3.0, 2)
        assert fast.apply(d) == slow.apply(e)
        assert np.array_equal(d.qpos, e.qpos) and np.array_equal(d.qvel, e.qvel)


def test_unnamed_hinges_form_a_composite_joint():
    m = mujoco.MjModel.from_xml_string(OBLIQUE_XML)
    assert composite.hinge_joints(m) == [*OBLIQUE, "#2", "#3"]
    limits = JointLimits(m, SwingCone(30.0), joints=["#2+#3", "neck"])
    assert limits.joint_names == ["neck", "#2+#3"]
    assert JointLimits(m, SwingCone(30.0), joints=[("#2", "#3")]).joint_names == ["#2+#3"]
    d = mujoco.MjData(m)
    d.qpos[limits.composites[0].qadr] = np.radians([70.0, 40.0])
    assert limits.apply(d) == 1
    assert limits.composites[0].violation(d.qpos) < 1e-6
    with pytest.raises(CompositeJointError, match="unknown joint '#4'"):
        JointLimits(m, SwingCone(30.0), joints="#2+#4")


def test_mujoco_limiter_refuses_composite_joints(tmp_path):
    """MuJoCo's own limit is a ball joint's: asked for composite joints it used to run
    unlimited (as 'none') without a word."""
    from jointlimit.experiments.setups import LimiterNotApplicable, ModelError, build_setup

    path = tmp_path / "oblique.xml"
    path.write_text(OBLIQUE_XML)
    for joints in ("right_shoulder1+right_shoulder2", "neck,#2+#3", "shoulders"):
        with pytest.raises(ModelError, match="the mujoco limiter is MuJoCo's own ball-joint") as ei:
            build_setup("mujoco", path, joints=joints)
        assert "\n" not in str(ei.value) and isinstance(ei.value, jointlimit.Error)
        assert isinstance(ei.value, LimiterNotApplicable)  # a default set may skip it
    assert build_setup("mujoco", path, joints="neck").model.jnt_limited[-1]  # a ball: fine
    assert build_setup("none", path, joints="shoulders").limits is None


def test_unlimited_hinges_bind_without_warnings():
    """A group of unlimited hinges: no inf - inf on the way to its neutral orientation."""
    import warnings

    xml = """<mujoco><worldbody><body name="u">
      <joint name="a" type="hinge" axis="1 0 0"/><joint name="b" type="hinge" axis="0 1 0"/>
      <geom type="capsule" fromto="0 0 0 0 0 -.3" size=".04"/></body></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        jl = JointLimits(model, SwingCone(30.0), joints=["a+b"])
    assert np.all(np.isfinite(jl.composites[0].limit.neutral))


def test_a_chain_of_four_shoulder_hinges_is_refused_not_cut():
    """find_shoulders took the first three of four shoulder hinges on one chain and left
    the fourth ungoverned: a limb 86 deg out read as inside."""
    xml = XML.replace(
        '<joint name="r_rx" type="hinge" axis="1 0 0" range="-60 90"/>',
        '<joint name="r_rx" type="hinge" axis="1 0 0" range="-60 90"/>'
        '<joint name="r_shoulder_twist" type="hinge" axis="1 1 0" range="-60 90"/>',
    ).replace('name="r_r', 'name="r_shoulder_r')
    m = mujoco.MjModel.from_xml_string(xml)
    with pytest.raises(CompositeJointError, match="more than the 3 a composite joint takes"):
        find_shoulders(m)
    with pytest.raises(CompositeJointError, match="more than the 3"):
        JointLimits(m, SwingCone(45.0), joints="shoulders")
    # named by hand, the groups are the user's
    lim = JointLimits(m, SwingCone(45.0), joints=["r_shoulder_rz+r_shoulder_ry+r_shoulder_rx"])
    assert lim.joint_names == ["r_shoulder_rz+r_shoulder_ry+r_shoulder_rx"]


def test_refusals_found_by_a_hostile_run(model):
    cone = SwingCone(45.0)
    with pytest.raises(CompositeJointError, match="hinge names must be strings; got 0"):
        JointLimits(model, cone, joints=[(0, 1)])
    with pytest.raises(CompositeJointError, match="joint 'l_pitch\\+l_roll' is named twice"):
        JointLimits(model, cone, joints="l_pitch+l_roll,l_roll+l_pitch")
    with pytest.raises(TypeError, match="got the class SwingCone"):
        JointLimits(model, SwingCone, joints=[L2])
    lim = JointLimits(model, cone, joints=[L2])
    with pytest.raises(jointlimit.Error, match="trailing axis of the model's nq"):
        lim.composites[0].violation(np.zeros(1))
    with pytest.raises(jointlimit.Error, match="qpos must hold real numbers"):
        lim.composites[0].violation("ab")
    m = mujoco.MjModel.from_xml_string(XML)
    m.jnt_range[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "l_roll")] = [-np.inf, np.inf]
    with pytest.raises(CompositeJointError, match="'l_roll' is limited but its range"):
        JointLimits(m, cone, joints=[L2])


def test_per_joint_mappings_name_governed_joints(model):
    """A misspelt key of limb_axis= or neutral= left its joint on the default silently."""
    cone = SwingCone(45.0)
    with pytest.raises(ValueError, match="limb_axis names 'r_rz\\+r_ry', which is not"):
        JointLimits(model, cone, joints=[R3], limb_axis={"r_rz+r_ry": [0, 0, -1]})
    with pytest.raises(ValueError, match="neutral names 'knobb'"):
        JointLimits(model, cone, joints=["knob"], neutral={"knobb": [1, 0, 0, 0]})
    # a group's key in any order of its hinges, string or tuple, is the group's
    axis = np.array([0.0, 0.6, -0.8])
    for key in ("r_rx+r_rz+r_ry", ("r_ry", "r_rz", "r_rx")):
        lim = JointLimits(model, cone, joints=[R3], limb_axis={key: axis})
        assert np.allclose(lim.composites[0].limit.limb_axis, axis)


def test_both_engines_word_a_diverged_batch_row_alike(model):
    """The Python engine said "simulation 1: ... at t=nan ... (nothing was written)"
    where the compiled one said "... (simulation 1; nothing was written)"."""
    said = {}
    for engine in ("python", "numba"):
        limits = JointLimits(model, SwingCone(35.0), joints=[R3, L2], engine=engine)
        d = _random_state(model, np.random.default_rng(5), limits.composites)
        qpos, qvel = np.tile(d.qpos, (3, 1)), np.tile(d.qvel, (3, 1))
        qpos[1, limits.composites[0].qadr[0]] = np.nan
        with pytest.raises(jointlimit.JointLimitError) as info:
            limits.apply_batch(qpos, qvel)
        said[engine] = str(info.value)
    assert said["python"] == said["numba"], said
    assert (
        said["python"].endswith("(simulation 1; nothing was written)")
        and "t=" not in said["python"]
    )


def test_a_hinge_group_refuses_a_limiter_answer_of_zero_length():
    """A user limiter on a hinge shoulder answering the zero quaternion: refused, as a
    NaN answer is, and no hinge is moved (it was turned into hinge angles)."""

    class Zero:
        def __init__(self):
            self.cone = SwingCone(20.0, twist="free")
            self.axis = self.cone.axis

        def correct(self, q):
            return np.where(self.cone.is_valid(q)[..., None], self.cone.correct(q), 0.0)

        def is_valid(self, q):
            return self.cone.is_valid(q)

        def violation(self, q):
            return self.cone.violation(q)

    m = mujoco.MjModel.from_xml_string(OBLIQUE_XML)
    limits = JointLimits(m, Zero(), joints=[OBLIQUE])
    d = mujoco.MjData(m)
    cj = limits.composites[0]
    d.qpos[cj.qadr] = cj.chain.upper * 0.9  # far outside a 20° cone
    before = d.qpos.copy()
    with pytest.raises(jointlimit.JointLimitError, match="whose length is not 1 within 1e-06"):
        limits.apply(d)
    np.testing.assert_array_equal(d.qpos, before)
