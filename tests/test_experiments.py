"""The scenario runner (jointlimit.experiments): runs, metrics, the MuJoCo-limit setup, reports, the
comparison and the compare/simulate commands, on short runs."""

import csv
import functools
import json
import math
import os
import re
import struct
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

from jointlimit.cli import main
from jointlimit.errors import ExperimentError
from jointlimit.experiments.compare import compare
from jointlimit.experiments.report import plot_paths, summarise, write_tables
from jointlimit.experiments.runner import METRICS, NEEDLESS_DEG, OUTSIDE_TOL_DEG, Run, metrics, run
from jointlimit.experiments.scenarios import DEFAULT_SCENARIOS, SCENARIOS
from jointlimit.experiments.setups import LIMITERS, arm_model_path, build_setup
from jointlimit.geometry import quaternion as quat
from jointlimit.som.maps import models_dir

ARM = arm_model_path()
MAP = models_dir() / "default_map.npz"
STEPS = 300
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
TABLE_FILES = {"runs.csv", "summary.csv", "summary.json", "summary.md", "meta.json"}

# Two capsule limbs in a chain, each on a ball joint; the second body's orientation is
# given as euler angles inside a <frame>, which MuJoCo resolves when compiling.
TWO_BALLS = """
<mujoco model="two_balls">
  <compiler angle="radian"/>
  <option timestep="0.002" integrator="implicitfast"/>
  <default><joint damping="1" armature="0.02"/></default>
  <worldbody>
    <body name="base" pos="0 0 1">
      <geom type="sphere" size="0.05" mass="1" contype="0" conaffinity="0"/>
      <body name="upper">
        <joint name="j1" type="ball"/>
        <geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.03" mass="2"/>
        <frame euler="0.2 0 0">
          <body name="lower" pos="0 0 -0.3" euler="0 0 0.5">
            <joint name="j2" type="ball"/>
            <geom type="capsule" fromto="0 0 0 0 0 -0.25" size="0.025" mass="1.5"/>
          </body>
        </frame>
      </body>
    </body>
  </worldbody>
</mujoco>
"""

HINGE_ONLY = """
<mujoco>
  <worldbody>
    <body name="a">
      <joint name="h" type="hinge"/>
      <geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.03"/>
    </body>
  </worldbody>
</mujoco>
"""


@functools.cache
def _setup(name: str):
    return build_setup(name, ARM)


@functools.cache
def _can_render() -> bool:
    try:
        m = mujoco.MjModel.from_xml_string(
            "<mujoco><worldbody><geom size='0.1'/></worldbody></mujoco>"
        )
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        with mujoco.Renderer(m, 16, 16) as r:
            r.update_scene(d)
            r.render()
        return True
    except Exception:
        return False


@pytest.fixture
def two_balls(tmp_path):
    path = tmp_path / "two_balls.xml"
    path.write_text(TWO_BALLS)
    return path


def _angle_deg(a, b):
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    c = np.sum(a * b, axis=-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def _assert_png(path, min_bytes=2000):
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE, path
    assert len(data) > min_bytes, (path, len(data))
    assert data[12:16] == b"IHDR"
    width, height = struct.unpack(">II", data[16:24])
    assert width >= 50 and height >= 50, (path, width, height)


# ------------------------------------------------------------------------ 1. smoke runs
_SMOKE = [(sc, lim) for sc in SCENARIOS for lim in ("none", "cone", "som_geometric")] + [
    (DEFAULT_SCENARIOS[0], lim) for lim in LIMITERS if lim not in ("none", "cone", "som_geometric")
]


@pytest.mark.parametrize("scenario, limiter", _SMOKE)
def test_short_run_is_finite_unit_and_measured(scenario, limiter):
    setup = _setup(limiter)
    r = run(setup, scenario, seed=0, steps=STEPS)
    nj = len(setup.geometry.joints)
    assert nj >= 1
    for q in (r.pre, r.post):
        assert q.shape == (STEPS, nj, 4)
        assert np.all(np.isfinite(q))
        np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-9, rtol=0)
    assert r.qpos.shape == (STEPS, setup.model.nq)
    assert (r.scenario, r.limiter, r.seed) == (scenario, limiter, 0)

    m = metrics(r)
    assert set(METRICS) <= set(m)
    for k, v in m.items():
        assert isinstance(v, float) and math.isfinite(v), (k, v)
    assert 0.0 <= m["violation_deg_mean"] <= m["violation_deg_max"]
    assert 0.0 <= m["outside_fraction"] <= 1.0
    assert 0.0 <= m["needless_correction_rate"] <= 1.0
    assert m["correction_err_deg_mean"] >= 0.0 and m["us_per_step"] > 0.0
    # every scenario drives the limb past the rim within the run, or up to a map's
    # boundary where that lies just inside the rim (the shipped map's chords), which then
    # corrects it
    assert m["steps_outside_before_correction"] > 0.0 or (
        limiter.startswith("som") and m["correction_deg_max"] > 0.0 and m["swing_deg_max"] > 44.9
    )
    if limiter == "cone":
        assert m["violation_deg_max"] <= 1e-6
        assert r.swing_deg("post").max() <= setup.cone.half_angle_deg + 1e-6
    if limiter == "none":
        assert np.array_equal(r.pre, r.post)
        assert m["needless_correction_rate"] == 0.0
        # no correction: the error on outside steps is the whole violation
        v = r.violation_deg("pre")
        outside = r.swing_deg("pre") > setup.cone.half_angle_deg
        assert m["correction_err_deg_mean"] == pytest.approx(v[outside].mean(), rel=1e-9)


def test_shortest_run_has_finite_metrics():
    # run() accepts 2 steps; smoothness needs three and must not warn or give NaN
    r = run(_setup("cone"), "held_push", steps=2)
    m = metrics(r)
    assert all(math.isfinite(m[k]) for k in METRICS)


def test_run_rejects_bad_arguments():
    # the project's own error (a jointlimit.Error), still a ValueError
    assert issubclass(ExperimentError, ValueError)
    with pytest.raises(ExperimentError, match="unknown scenario"):
        run(_setup("none"), "nope", steps=10)
    with pytest.raises(ExperimentError, match="steps"):
        run(_setup("none"), "held_push", steps=1)
    with pytest.raises(ExperimentError, match="unknown limiter"):
        build_setup("nope", ARM)
    with pytest.raises(ExperimentError, match="no runs of scenario"):
        plot_paths([], Path("unused.png"), "held_push")


# --------------------------------------------------------------------------- 2. seeding
@pytest.mark.parametrize("limiter", LIMITERS)
def test_runs_are_seeded(limiter):
    setup = _setup(limiter)
    a = run(setup, "random_swings", seed=3, steps=150)
    b = run(setup, "random_swings", seed=3, steps=150)
    c = run(setup, "random_swings", seed=4, steps=150)
    assert np.array_equal(a.qpos, b.qpos)
    assert np.array_equal(a.post, b.post)
    assert not np.allclose(a.qpos, c.qpos)


RANDOM_SCENARIOS = [s for s in SCENARIOS if not getattr(SCENARIOS[s], "needs_data", False)]


@pytest.mark.parametrize("scenario", RANDOM_SCENARIOS)
def test_random_draws_do_not_depend_on_the_limiter(scenario, monkeypatch):
    """The factory each run builds draws the same numbers and gives the same drive."""
    rng = np.random.default_rng(123)
    probe_q = quat.normalize(rng.normal(size=(1, 4)))
    probe_w = rng.normal(size=(1, 3))
    probe_k = (0, 17, 49)
    log = []
    original = SCENARIOS[scenario]

    def recording(joints, *, rng, **kw):
        drive = original(joints, rng=rng, **kw)
        probe = np.stack([drive(k, probe_q, probe_w) for k in probe_k])
        log.append((rng.bit_generator.state, probe))
        return drive

    monkeypatch.setitem(SCENARIOS, scenario, recording)
    for limiter in LIMITERS:
        run(_setup(limiter), scenario, seed=7, steps=50)
    run(_setup("none"), scenario, seed=8, steps=50)
    assert len(log) == len(LIMITERS) + 1
    fresh = np.random.default_rng(7).bit_generator.state
    state0, probe0 = log[0]
    assert state0 != fresh  # the factory did draw from the seed
    for state, probe in log[1 : len(LIMITERS)]:
        assert state == state0
        assert np.array_equal(probe, probe0)
    assert not np.allclose(log[-1][1], probe0)  # another seed, other draws


# -------------------------------------------------------------------- 3. MuJoCo's limit
def test_mujoco_setup_limits_the_ball_joint_at_the_half_angle():
    setup, plain = _setup("mujoco"), _setup("none")
    m, m0 = setup.model, plain.model
    for jl in setup.geometry.joints:
        j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, jl.joint)
        assert m.jnt_type[j] == mujoco.mjtJoint.mjJNT_BALL
        assert m.jnt_limited[j]
        assert m.jnt_range[j][0] == 0.0
        assert m.jnt_range[j][1] == pytest.approx(np.deg2rad(setup.cone.half_angle_deg), abs=1e-12)
        assert not m0.jnt_limited[j]
    # the other joints keep their own limits
    e = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "elbow")
    assert m.jnt_limited[e] == m0.jnt_limited[e]
    np.testing.assert_array_equal(m.jnt_range[e], m0.jnt_range[e])


def test_mujoco_setup_maps_back_to_the_original_frame():
    setup, plain = _setup("mujoco"), _setup("none")
    d, d0 = mujoco.MjData(setup.model), mujoco.MjData(plain.model)
    mujoco.mj_forward(setup.model, d)
    mujoco.mj_forward(plain.model, d0)
    q, q0 = setup.joint_quats(d), plain.joint_quats(d0)
    np.testing.assert_allclose(quat.canonical(q), quat.canonical(q0), atol=1e-9)
    for i, jl in enumerate(setup.geometry.joints):
        # at reset the arm hangs (q = identity): the limb direction is the limb axis, so
        # its swing is the angle between the limb axis and the neutral direction
        expected = _angle_deg(jl.limb_axis, quat.rotate(jl.neutral, jl.limb_axis))
        assert expected > 1.0  # the neutral orientation is not the identity
        assert jl.swing_deg(q[i]) == pytest.approx(expected, abs=1e-6)
        assert jl.swing_deg(q[i]) == pytest.approx(plain.geometry.joints[i].swing_deg(q0[i]))
    # the bodies are where the original model puts them
    np.testing.assert_allclose(d.xpos, d0.xpos, atol=1e-9)
    np.testing.assert_allclose(d.xquat, d0.xquat, atol=1e-9)


@pytest.mark.parametrize("model", ["arm", "two_balls"])
def test_mujoco_setup_preserves_kinematics(model, two_balls):
    """The same original-frame joint orientation puts every body in the same place."""
    path = ARM if model == "arm" else two_balls
    neutral = None
    if model == "two_balls":
        neutral = quat.from_axis_angle(np.array([1.0, 0.5, 0.0]), 0.4)
    setup = build_setup("mujoco", path, neutral=neutral)
    plain = build_setup("none", path, neutral=neutral)
    assert not np.allclose(setup.offsets, quat.identity())
    rng = np.random.default_rng(5)
    d, d0 = mujoco.MjData(setup.model), mujoco.MjData(plain.model)
    for _ in range(3):
        qs = quat.normalize(rng.normal(size=(len(setup.geometry.joints), 4)))
        for i, q in enumerate(qs):
            d0.qpos[plain.qadr[i] : plain.qadr[i] + 4] = q
            d.qpos[setup.qadr[i] : setup.qadr[i] + 4] = quat.multiply(
                quat.conjugate(setup.offsets[i]), q
            )
        mujoco.mj_forward(plain.model, d0)
        mujoco.mj_forward(setup.model, d)
        np.testing.assert_allclose(
            quat.canonical(setup.joint_quats(d)), quat.canonical(qs), atol=1e-9
        )
        np.testing.assert_allclose(d.xpos, d0.xpos, atol=1e-9)
        np.testing.assert_allclose(quat.canonical(d.xquat), quat.canonical(d0.xquat), atol=1e-9)
    # at reset too
    d, d0 = mujoco.MjData(setup.model), mujoco.MjData(plain.model)
    mujoco.mj_forward(setup.model, d)
    mujoco.mj_forward(plain.model, d0)
    np.testing.assert_allclose(quat.canonical(d.xquat), quat.canonical(d0.xquat), atol=1e-9)
    for jl in setup.geometry.joints:
        j = mujoco.mj_name2id(setup.model, mujoco.mjtObj.mjOBJ_JOINT, jl.joint)
        assert setup.model.jnt_range[j][1] == pytest.approx(np.deg2rad(setup.cone.half_angle_deg))


def test_mujoco_limit_reduces_violation_under_held_push():
    free = metrics(run(_setup("none"), "held_push", seed=0, steps=400))
    limited = metrics(run(_setup("mujoco"), "held_push", seed=0, steps=400))
    assert limited["violation_deg_max"] < free["violation_deg_max"]
    assert limited["violation_deg_mean"] < free["violation_deg_mean"]


# --------------------------------------------------------------- 4. metrics, synthetic
def _perpendiculars(v):
    helper = np.array([1.0, 0.0, 0.0]) if abs(v[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(v, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(v, e1)


def _swung(jl, theta_deg, az):
    """Orientations whose limb lies ``theta_deg`` from the neutral direction, at azimuth
    ``az`` (radians) about it: the neutral orientation times a rotation about an axis
    perpendicular to the limb axis."""
    e1, e2 = _perpendiculars(jl.limb_axis)
    theta_deg, az = np.broadcast_arrays(np.asarray(theta_deg, float), np.asarray(az, float))
    axis = np.cos(az)[..., None] * e1 + np.sin(az)[..., None] * e2
    return quat.multiply(jl.neutral, quat.from_axis_angle(axis, np.deg2rad(theta_deg)))


def _synthetic_run(setup, pre, post, *, dt=0.002, seconds=0.25):
    pre, post = np.asarray(pre, float), np.asarray(post, float)
    if pre.ndim == 2:
        pre, post = pre[:, None], post[:, None]
    return Run(
        scenario="synthetic",
        limiter=setup.name,
        seed=0,
        dt=dt,
        pre=pre,
        post=post,
        qpos=np.zeros((len(pre), setup.model.nq)),
        seconds=seconds,
        setup=setup,
    )


def test_synthetic_swings_are_what_they_were_built_as():
    setup = _setup("none")
    jl = setup.geometry.joints[0]
    theta = np.array([0.0, 10.0, 44.0, 80.0])
    r = _synthetic_run(setup, _swung(jl, theta, 1.0), _swung(jl, theta, 1.0))
    np.testing.assert_allclose(r.swing_deg("pre")[:, 0], theta, atol=1e-9)


def test_metrics_of_a_mixed_synthetic_run():
    setup = _setup("none")
    jl = setup.geometry.joints[0]
    h = setup.cone.half_angle_deg
    rng = np.random.default_rng(11)
    n = 12  # steps per kind
    th_pre, th_post, az_pre, az_post, kinds = [], [], [], [], []

    def add(kind, pre, post, az, az2=None):
        th_pre.extend(pre)
        th_post.extend(post)
        az_pre.extend(az)
        az_post.extend(az if az2 is None else az2)
        kinds.extend([kind] * len(pre))

    az = lambda: rng.uniform(-np.pi, np.pi, n)  # noqa: E731
    t = rng.uniform(2.0, h - 2.0, n)
    add("kept", t, t, az())
    t = rng.uniform(3.0, h - 2.0, n)
    add("needless", t, t - 1.0, az())
    t = rng.uniform(3.0, h - 2.0, n)
    add("nudged", t, t - 0.2, az())
    t = rng.uniform(h + 2.0, h + 40.0, n)
    add("rim", t, np.full(n, h), az())
    t = rng.uniform(h + 6.0, h + 40.0, n)
    add("partial", t, h + rng.uniform(0.5, 5.0, n), az())
    t = rng.uniform(h + 2.0, h + 40.0, n)
    add("uncorrected", t, t, az())
    t = rng.uniform(h + 2.0, h + 40.0, n)
    a = az()
    add("rim_elsewhere", t, np.full(n, h), a, a + rng.uniform(0.1, 1.0, n))
    th_pre, th_post = np.array(th_pre), np.array(th_post)
    az_pre, az_post, kinds = np.array(az_pre), np.array(az_post), np.array(kinds)
    perm = rng.permutation(len(kinds))
    th_pre, th_post, az_pre, az_post, kinds = (
        x[perm] for x in (th_pre, th_post, az_pre, az_post, kinds)
    )
    r = _synthetic_run(setup, _swung(jl, th_pre, az_pre), _swung(jl, th_post, az_post))
    m = metrics(r)

    viol = np.maximum(th_post - h, 0.0)
    outside = th_pre > h
    # on the same azimuth the ideal (pre clamped onto the rim) is h from neutral, so the
    # error is the difference of swings; two rim points dh apart in azimuth are apart by
    # the spherical law of cosines
    err = np.abs(th_post - np.minimum(th_pre, h))
    elsewhere = kinds == "rim_elsewhere"
    hr = np.deg2rad(h)
    cos_err = np.cos(hr) ** 2 + np.sin(hr) ** 2 * np.cos(az_post - az_pre)
    err[elsewhere] = np.degrees(np.arccos(cos_err[elsewhere]))
    moved = np.abs(th_post - th_pre)

    assert m["violation_deg_max"] == pytest.approx(viol.max(), abs=1e-7)
    assert m["violation_deg_mean"] == pytest.approx(viol.mean(), abs=1e-7)
    assert m["outside_fraction"] == pytest.approx(np.mean(viol > OUTSIDE_TOL_DEG))
    assert m["correction_err_deg_mean"] == pytest.approx(err[outside].mean(), abs=1e-6)
    assert m["needless_correction_rate"] == pytest.approx(np.mean(moved[~outside] > NEEDLESS_DEG))
    # the construction covers each case
    assert 0 < m["outside_fraction"] < 1 and 0 < m["needless_correction_rate"] < 1
    assert m["us_per_step"] == pytest.approx(0.25 / len(th_pre) * 1e6)
    assert m["steps_outside_before_correction"] == pytest.approx(outside.mean())
    assert m["swing_deg_max"] == pytest.approx(th_post.max(), abs=1e-7)


def test_metrics_post_on_the_rim_is_a_perfect_correction():
    setup = _setup("none")
    jl = setup.geometry.joints[0]
    h = setup.cone.half_angle_deg
    rng = np.random.default_rng(2)
    az = rng.uniform(-np.pi, np.pi, 40)
    th = rng.uniform(h + 1.0, h + 60.0, 40)
    m = metrics(_synthetic_run(setup, _swung(jl, th, az), _swung(jl, h, az)))
    assert m["correction_err_deg_mean"] == pytest.approx(0.0, abs=1e-6)
    assert m["violation_deg_max"] <= 1e-6
    assert m["outside_fraction"] == 0.0
    assert m["steps_outside_before_correction"] == 1.0
    # no valid steps: nothing could be corrected needlessly
    assert m["needless_correction_rate"] == 0.0


@pytest.mark.parametrize("shift, rate", [(1.0, 1.0), (2 * NEEDLESS_DEG, 1.0), (0.2, 0.0)])
def test_metrics_needless_corrections(shift, rate):
    setup = _setup("none")
    jl = setup.geometry.joints[0]
    h = setup.cone.half_angle_deg
    rng = np.random.default_rng(3)
    az = rng.uniform(-np.pi, np.pi, 30)
    th = rng.uniform(5.0, h - 1.0, 30)
    m = metrics(_synthetic_run(setup, _swung(jl, th, az), _swung(jl, th - shift, az)))
    assert m["needless_correction_rate"] == rate
    assert m["violation_deg_max"] == 0.0 and m["outside_fraction"] == 0.0
    assert m["correction_err_deg_mean"] == 0.0  # no step left the cone


def test_metrics_uncorrected_error_is_the_whole_violation():
    setup = _setup("none")
    jl = setup.geometry.joints[0]
    h = setup.cone.half_angle_deg
    th = np.array([h - 10.0, h + 5.0, h + 15.0, h - 3.0, h + 30.0])
    q = _swung(jl, th, np.linspace(0, 3, len(th)))
    m = metrics(_synthetic_run(setup, q, q))
    over = th[th > h] - h
    assert m["correction_err_deg_mean"] == pytest.approx(over.mean(), abs=1e-7)
    assert m["violation_deg_max"] == pytest.approx(over.max(), abs=1e-7)
    assert m["violation_deg_mean"] == pytest.approx(over.sum() / len(th), abs=1e-7)
    assert m["outside_fraction"] == pytest.approx(len(over) / len(th))


def test_metrics_smoothness_is_the_angular_acceleration():
    setup = _setup("none")
    jl = setup.geometry.joints[0]
    n = jl.neutral_direction
    u, _ = _perpendiculars(n)
    dt, alpha, steps = 0.002, 10.0, 60
    t = np.arange(steps) * dt
    # the limb turns about a fixed parent-frame axis with constant angular acceleration
    q = quat.multiply(quat.from_axis_angle(u, 0.1 + 0.5 * alpha * t**2), jl.neutral)
    m = metrics(_synthetic_run(setup, q, q, dt=dt))
    assert m["smoothness"] == pytest.approx(alpha, rel=1e-3)
    # at constant angular velocity it is (numerically) zero
    q = quat.multiply(quat.from_axis_angle(u, 0.1 + 2.0 * t), jl.neutral)
    assert metrics(_synthetic_run(setup, q, q, dt=dt))["smoothness"] < 1e-3 * alpha


def test_metrics_cover_every_joint(two_balls):
    """With two joints the numbers are over steps and joints together."""
    setup = build_setup("none", two_balls)
    j1, j2 = setup.geometry.joints
    h = setup.cone.half_angle_deg
    pre = np.stack(
        [
            _swung(j1, [h + 10.0, h - 5.0, h - 1.0], 0.3),
            _swung(j2, [h - 5.0, h + 4.0, h - 2.0], 1.2),
        ],
        axis=1,
    )
    post = pre.copy()
    post[2, 0] = _swung(j1, h - 3.0, 0.3)  # a needless correction of the first joint
    m = metrics(_synthetic_run(setup, pre, post))
    assert m["violation_deg_max"] == pytest.approx(10.0, abs=1e-7)
    assert m["violation_deg_mean"] == pytest.approx(14.0 / 6, abs=1e-7)
    assert m["outside_fraction"] == pytest.approx(2 / 6)
    assert m["correction_err_deg_mean"] == pytest.approx(7.0, abs=1e-7)
    assert m["needless_correction_rate"] == pytest.approx(1 / 4)


# ----------------------------------------------------------------------------- 5. report
def _row(scenario, limiter, seed, rng):
    return {
        "scenario": scenario,
        "limiter": limiter,
        "seed": seed,
        **{k: float(rng.uniform(0.0, 5.0)) for k in METRICS},
    }


def test_summarise_averages_over_seeds():
    rng = np.random.default_rng(0)
    a, b = _row("held_push", "cone", 0, rng), _row("held_push", "cone", 1, rng)
    c = _row("held_push", "none", 0, rng)
    d = _row("boundary_sweep", "cone", 0, rng)
    summary = summarise([a, c, b, d])
    assert [(r["scenario"], r["limiter"]) for r in summary] == [
        ("held_push", "cone"),
        ("held_push", "none"),
        ("boundary_sweep", "cone"),
    ]
    cone = summary[0]
    assert cone["seeds"] == 2 and summary[1]["seeds"] == 1
    for k in METRICS:
        assert cone[k] == pytest.approx((a[k] + b[k]) / 2)
        assert cone[f"{k}_std"] == pytest.approx(abs(a[k] - b[k]) / 2)
        assert summary[1][k] == c[k] and summary[1][f"{k}_std"] == 0.0


def test_write_tables(tmp_path):
    rng = np.random.default_rng(1)
    rows = [
        _row(sc, lim, seed, rng)
        for sc in ("held_push", "boundary_sweep")
        for lim in ("none", "cone")
        for seed in (0, 1)
    ]
    rows[0]["smoothness"] = float("nan")  # an undefined number
    summary = summarise(rows)
    out = tmp_path / "new" / "tables"
    write_tables(out, rows, summary, {"description": "synthetic rows"})
    # exactly the tables, no temporary files left beside them
    assert {p.name for p in out.iterdir()} == TABLE_FILES

    with open(out / "runs.csv", newline="") as f:
        runs = list(csv.DictReader(f))
    assert len(runs) == len(rows)
    for got, want in zip(runs, rows, strict=True):
        assert (got["scenario"], got["limiter"], int(got["seed"])) == (
            want["scenario"],
            want["limiter"],
            want["seed"],
        )
        for k in METRICS:
            assert float(got[k]) == pytest.approx(want[k], nan_ok=True)
    with open(out / "summary.csv", newline="") as f:
        assert len(list(csv.DictReader(f))) == len(summary)

    data = json.loads((out / "summary.json").read_text())
    assert isinstance(data, list) and len(data) == len(summary)
    keys = {
        "scenario",
        "limiter",
        "violation_deg_max",
        "violation_deg_mean",
        "outside_fraction",
        "correction_err_deg_mean",
        "needless_correction_rate",
        "us_per_step",
    }
    for got, want in zip(data, summary, strict=True):
        assert keys <= set(got)
        for k in keys - {"scenario", "limiter"}:
            assert got[k] == pytest.approx(want[k])
    assert data[0]["smoothness"] is None  # NaN becomes null: strict JSON
    assert data[1]["smoothness"] == pytest.approx(summary[1]["smoothness"])

    md = (out / "summary.md").read_text()
    assert "synthetic rows" in md
    table = [line for line in md.splitlines() if line.startswith("|")]
    assert len(table) == 2 + len(summary)
    head, sep, body = table[0], table[1], table[2:]
    ncols = head.count("|")
    assert re.fullmatch(r"\|(\s*:?-{3,}:?\s*\|)+", sep) and sep.count("|") == ncols
    for line, s in zip(body, summary, strict=True):
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert len(cells) == ncols - 1
        assert cells[:2] == [s["scenario"], s["limiter"]]

    # writing again replaces the files and still leaves nothing else behind
    write_tables(out, rows[:2], summarise(rows[:2]), {"description": "again"})
    assert {p.name for p in out.iterdir()} == TABLE_FILES
    assert len(json.loads((out / "summary.json").read_text())) == 1


@pytest.mark.parametrize("scenario", ["assistive_dressing", "boundary_sweep"])
def test_the_shipped_map_slides_along_the_rim_about_as_smoothly_as_the_cone(scenario):
    """Issue 12's target (smoothness within 1.5x the cone's), on the runs where the limb
    slides along the rim longest. The shipped map's pieces hold 480 of its 20000 boundary
    swings; with 1280 (the default) the dressing run measured 1.74x."""
    model = arm_model_path()
    smooth = {
        name: metrics(run(build_setup(name, model), scenario, seed=0, steps=2000))
        for name in ("cone", "som_geometric")
    }
    assert smooth["som_geometric"]["violation_deg_max"] == 0.0
    assert smooth["som_geometric"]["needless_correction_rate"] == 0.0
    ratio = smooth["som_geometric"]["smoothness"] / smooth["cone"]["smoothness"]
    assert ratio <= 1.5, ratio


# ---------------------------------------------------------------------------- 6. compare
def test_compare_end_to_end(tmp_path):
    scenarios, limiters = ("held_push", "boundary_sweep"), ("none", "cone", "som_geometric")
    calls = []
    out = tmp_path / "cmp"
    res = compare(
        out,
        seeds=1,
        steps=200,
        scenarios=scenarios,
        limiters=limiters,
        progress=lambda done, total: calls.append((done, total)),
    )
    assert set(res) >= {"summary", "table", "seconds", "files"}
    assert calls[-1] == (len(scenarios) * len(limiters),) * 2
    assert TABLE_FILES <= set(res["files"])
    assert {"violation_over_time.png", "metrics.png", "limb_paths.png"} <= set(res["files"])
    assert ("worst_poses.png" in res["files"]) == _can_render()
    for name in res["files"]:
        assert (out / name).is_file(), name
        if name.endswith(".png"):
            _assert_png(out / name)
    assert not [p.name for p in out.iterdir() if p.name.startswith(".")]

    data = json.loads((out / "summary.json").read_text())
    pairs = {(r["scenario"], r["limiter"]) for r in data}
    assert pairs == {(s, lim) for s in scenarios for lim in limiters}
    assert len(data) == len(pairs) == len(res["summary"])
    for r in data:
        assert r["seeds"] == 1
        if r["limiter"] == "cone":
            assert r["violation_deg_max"] <= 1e-6
    for lim in limiters:
        assert lim in res["table"]
    meta = json.loads((out / "meta.json").read_text())
    assert meta["steps"] == 200 and meta["scenarios"] == list(scenarios)
    with open(out / "runs.csv", newline="") as f:
        assert len(list(csv.DictReader(f))) == len(pairs)


def test_compare_rejects_no_seeds(tmp_path):
    with pytest.raises(ExperimentError, match="seeds"):
        compare(tmp_path, seeds=0, steps=10, scenarios=("held_push",), limiters=("none",))


# -------------------------------------------------------------------------------- 7. CLI
def _json_out(capsys):
    out = capsys.readouterr().out
    return json.loads(out)


def test_cli_compare(tmp_path, capsys):
    out = tmp_path / "c"
    argv = ["compare", "--out", str(out), "--seeds", "1", "--steps", "150"]
    argv += ["--scenarios", "held_push", "--limiters", "none,cone", "--no-render"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "none" in printed and "cone" in printed and "summary.json" in printed
    data = json.loads((out / "summary.json").read_text())
    assert {(r["scenario"], r["limiter"]) for r in data} == {
        ("held_push", "none"),
        ("held_push", "cone"),
    }
    assert not (out / "worst_poses.png").exists()


def test_cli_simulate_json(capsys):
    assert main(["simulate", "--steps", "200", "--json"]) == 0
    res = _json_out(capsys)
    assert set(METRICS) <= set(res)
    assert res["joints"] == ["shoulder"] and res["limiter"] == "cone"
    assert res["steps"] == 200 and res["scenario"] == "random_swings"
    assert res["violation_deg_max"] <= 1e-6


def test_cli_simulate_with_a_map(capsys):
    argv = ["simulate", "--limiter", str(MAP), "--method", "weighted", "--steps", "200", "--json"]
    assert main(argv) == 0
    res = _json_out(capsys)
    assert set(METRICS) <= set(res)
    assert res["limiter"] == str(MAP)
    assert all(math.isfinite(res[k]) for k in METRICS)


def test_cli_simulate_mujoco_text(capsys):
    argv = ["simulate", "--limiter", "mujoco", "--steps", "200", "--scenario", "held_push"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "mujoco" in out
    for k in METRICS:
        assert k in out


def test_cli_simulate_render(tmp_path, capsys):
    png = tmp_path / "worst.png"
    rc = main(["simulate", "--render", str(png), "--steps", "150", "--json"])
    captured = capsys.readouterr()
    if _can_render():
        assert rc == 0
        assert json.loads(captured.out)["render"] == str(png)
        _assert_png(png)
    else:
        assert rc == 2 and "render" in captured.err and not png.exists()


def test_simulate_renders_a_model_whose_offscreen_buffer_is_smaller_than_the_picture(
    tmp_path, capsys
):
    """MuJoCo refuses a renderer larger than the model's ``offwidth``/``offheight``;
    ``--render`` then said "could not render here; try MUJOCO_GL=osmesa", where EGL
    renders. The picture's buffer now grows to the picture."""
    if not _can_render():
        pytest.skip("no GL context on this machine")
    model = tmp_path / "small.xml"
    model.write_text(
        '<mujoco><visual><global offwidth="200" offheight="200"/></visual><worldbody>'
        '<body name="a"><joint name="b" type="ball"/><geom type="capsule" size="0.05" '
        'fromto="0 0 0 0 0 -0.3"/></body></worldbody></mujoco>'
    )
    png = tmp_path / "r.png"
    assert main(["simulate", "--model", str(model), "--steps", "50", "--render", str(png)]) == 0
    capsys.readouterr()
    _assert_png(png)


@pytest.fixture
def bad_inputs(tmp_path):
    files = {
        "missing": tmp_path / "missing.xml",
        "malformed": tmp_path / "malformed.xml",
        "hinge": tmp_path / "hinge.xml",
        "corrupt": tmp_path / "corrupt.npz",
        "out": tmp_path / "out",
    }
    files["malformed"].write_text("<mujoco>\n  <worldbody>\n    <body\n")
    files["hinge"].write_text(HINGE_ONLY)
    files["corrupt"].write_bytes(b"this is not a zip archive\n")
    return files


_ERRORS = [
    (["simulate", "--scenario", "nope"], "nope"),
    (["compare", "--out", "{out}", "--scenarios", "held_push,nope"], "nope"),
    (["compare", "--out", "{out}", "--limiters", "none,bogus"], "bogus"),
    (["simulate", "--joints", "elbow"], "elbow"),
    (["simulate", "--joints", "nope"], "nope"),
    (["simulate", "--model", "{missing}"], "missing.xml"),
    (["simulate", "--model", "{malformed}"], "malformed.xml"),
    (["simulate", "--model", "{hinge}"], "ball joint"),
    (["simulate", "--limiter", "{corrupt}"], "corrupt.npz"),
    (["simulate", "--neutral", "1,2"], "--neutral"),
]


@pytest.mark.parametrize("argv, needle", _ERRORS, ids=[" ".join(a) for a, _ in _ERRORS])
def test_cli_user_errors_are_one_line(argv, needle, bad_inputs, capsys):
    argv = [a.format(**{k: str(v) for k, v in bad_inputs.items()}) for a in argv]
    assert main([*argv, "--steps", "20"]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert err.startswith(f"jointlimit {argv[0]}: error:")
    assert "\n" not in err, err
    assert "Traceback" not in captured.err
    assert needle in err
    assert captured.out == ""
    assert not bad_inputs["out"].exists()


# ------------------------------------------------------------- 8. a model of two joints
def test_cli_simulate_governs_every_ball_joint(two_balls, capsys):
    argv = ["simulate", "--model", str(two_balls), "--scenario", "held_push", "--steps", "300"]
    assert main([*argv, "--json"]) == 0
    res = _json_out(capsys)
    assert res["joints"] == ["j1", "j2"]
    assert res["violation_deg_max"] <= 1e-6
    # both joints were pushed past the rim and both were held on it
    setup = build_setup("cone", two_balls)
    r = run(setup, "held_push", seed=0, steps=300)
    h = setup.cone.half_angle_deg
    assert r.pre.shape[1] == 2
    assert np.all(r.swing_deg("pre").max(axis=0) > h)
    assert np.all(r.swing_deg("post").max(axis=0) <= h + 1e-6)
    free = run(build_setup("none", two_balls), "held_push", seed=0, steps=300)
    assert np.all(free.swing_deg("post").max(axis=0) > h + 1.0)

    assert main([*argv, "--joints", "j2", "--json"]) == 0
    assert _json_out(capsys)["joints"] == ["j2"]


def test_a_diverged_simulation_is_an_error_not_data(monkeypatch, tmp_path):
    """MuJoCo resets a diverged state by itself; run() must not measure on silently."""
    from jointlimit.experiments import runner as runner_mod
    from jointlimit.experiments.scenarios import SCENARIOS

    def nan_drive(joints, *, half_angle_deg, steps, dt, rng):
        return lambda k, q, omega: np.full((len(joints), 3), np.nan if k == 5 else 0.0)

    monkeypatch.setitem(SCENARIOS, "nan_push", nan_drive)
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT into the working folder
    setup = build_setup("none", arm_model_path())
    with pytest.raises(runner_mod.SimulationError, match="diverged at step 5"):
        runner_mod.run(setup, "nan_push", steps=50)


def test_assistive_dressing_is_the_same_task_for_every_limiter():
    """The robot's path is fixed from the arm's reset pose, not from the limiter."""
    runs = {
        name: run(_setup(name), "assistive_dressing", steps=400)
        for name in ("none", "cone", "som_geometric")
    }
    # the same start, and the path drives the unlimited shoulder out of the cone
    starts = {name: r.pre[0] for name, r in runs.items()}
    assert all(np.allclose(v, starts["none"], atol=1e-3) for v in starts.values())
    assert metrics(runs["none"])["violation_deg_max"] > 10.0
    assert metrics(runs["cone"])["violation_deg_max"] <= 1e-6
    again = run(_setup("none"), "assistive_dressing", steps=400)
    assert np.array_equal(again.qpos, runs["none"].qpos)


# ------------------------------------------------------------- headless rendering
def _fresh_python(code: str, env: dict) -> subprocess.Popen:
    full = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY")}
    full.pop("WAYLAND_DISPLAY", None)
    return subprocess.Popen(
        [sys.executable, "-c", code],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**full, **env},
    )


#: The fresh processes of the tests below: ``(code, environment)``, ``{tmp}`` a folder
#: of the test's own.
_FRESH = {
    "compare": (
        """
import sys
from jointlimit.cli import main
for i in range(2):
    argv = ["compare", "--steps", "30", "--seeds", "1", "--scenarios", "random_swings",
            "--limiters", "none,cone", "--out", r"{tmp}/c" + str(i)]
    assert main(argv) == 0
""",
        {"MUJOCO_GL": "egl"},
    ),
    "no_display": (
        """
import os
from jointlimit.cli import main
rc = main(["simulate", "--steps", "20", "--render", r"{tmp}/w.png"])
print("GL", os.environ.get("MUJOCO_GL"), rc)
""",
        {},
    ),
    "glfw": (
        """
import sys
from jointlimit.experiments import runner
def no_run(*a, **k):
    raise SystemExit("simulated before checking the renderer")
runner.run = no_run
from jointlimit.cli import main
sys.exit(main(["simulate", "--steps", "20", "--render", r"{tmp}/w.png"]))
""",
        {"MUJOCO_GL": "glfw"},
    ),
}


@pytest.fixture(scope="module")
def fresh(tmp_path_factory):
    """``fresh(name) -> (finished process, its folder)`` for :data:`_FRESH`: all of them
    start together on first use (each is mostly a Python start-up), so that their waits
    overlap."""
    runs = {}
    for name, (code, env) in _FRESH.items():
        tmp = tmp_path_factory.mktemp(name)
        runs[name] = (_fresh_python(code.replace("{tmp}", str(tmp)), env), tmp)

    def finished(name):
        proc, tmp = runs[name]
        out, err = proc.communicate(timeout=600)
        return subprocess.CompletedProcess(proc.args, proc.returncode, out, err), tmp

    yield finished
    for proc, _ in runs.values():  # those a test selection left waiting
        if proc.poll() is None:
            proc.kill()
        proc.communicate()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="EGL rendering is Linux's")
def test_two_rendered_comparisons_in_one_process(fresh):
    """Two ``compare`` runs with rendering in one fresh process (MUJOCO_GL=egl): both
    write their worst-pose picture, nothing aborts, and stderr stays empty (no GLFW or
    matplotlib warnings)."""
    proc, tmp_path = fresh("compare")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stderr == ""
    if "worst_poses.png" not in proc.stdout:
        pytest.skip("EGL cannot render on this machine")
    for i in range(2):
        assert (tmp_path / f"c{i}" / "worst_poses.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="X11/Wayland are Linux's")
def test_without_a_display_the_command_line_chooses_egl(fresh):
    """MUJOCO_GL unset and no display: the command line sets egl before MuJoCo loads, so
    rendering works (where EGL does) and GLFW never complains on stderr."""
    proc, _ = fresh("no_display")
    assert "GL egl" in proc.stdout, proc.stderr
    assert "GLFW" not in proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.stdout.strip().endswith(" 0") or len(lines) == 1, proc.stderr


def test_simulate_render_that_cannot_work_fails_before_simulating(fresh):
    """A GL backend that cannot render here (GLFW without a display) is found before the
    run: one line, exit 2, no GLFW warning, nothing written."""
    proc, tmp_path = fresh("glfw")
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1 and "--render: MuJoCo cannot render" in proc.stderr
    assert "GLFW" not in proc.stderr.replace("MUJOCO_GL=glfw", "")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("limiter", ["none", "cone", "som_geometric"])
def test_the_timed_replay_steps_through_the_runs_own_states(limiter, monkeypatch):
    """us_per_step times a replay of the run's recorded forces from its start; that is
    only the run's cost if the replay reproduces the run's states exactly, and leaves the
    run's correction count alone."""
    from jointlimit.experiments import runner as runner_mod

    seen = {}
    timed_replay = runner_mod._timed_replay

    def checking(m, limits, forces):
        seen["count"] = None if limits is None else limits.corrections
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        states = []
        for f in forces:
            d.qfrc_applied[:] = f
            mujoco.mj_step(m, d)
            if limits is not None:
                limits.apply(d)
            states.append(d.qpos.copy())
        if limits is not None:
            limits.corrections = seen["count"]
        seen["states"] = np.array(states)
        return timed_replay(m, limits, forces)

    monkeypatch.setattr(runner_mod, "_timed_replay", checking)
    setup = build_setup(limiter, arm_model_path())
    r = run(setup, "random_torques", seed=1, steps=300)
    np.testing.assert_array_equal(seen["states"], r.qpos)
    if setup.limits is not None:
        assert setup.limits.corrections == seen["count"]
    assert r.seconds > 0
