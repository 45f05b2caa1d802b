"""The standard humanoids (from their packages): shoulders found, limits held, no divergence."""

import mujoco
import numpy as np
import pytest

from jointlimit.experiments.models import HUMANOIDS, ModelNotInstalled, humanoid_path
from jointlimit.experiments.runner import run
from jointlimit.experiments.setups import build_setup
from jointlimit.runtime.composite import find_shoulders

SHOULDERS = {
    "gymnasium_humanoid": [
        ("right_shoulder1", "right_shoulder2"),
        ("left_shoulder1", "left_shoulder2"),
    ],
    "dm_control_humanoid": [
        ("right_shoulder1", "right_shoulder2"),
        ("left_shoulder1", "left_shoulder2"),
    ],
    "dm_control_cmu": [
        ("lhumerusrz", "lhumerusry", "lhumerusrx"),
        ("rhumerusrz", "rhumerusry", "rhumerusrx"),
    ],
}
STEPS = 600
VIOLATION_MAX_DEG = 0.1


def _path(name):
    try:
        return humanoid_path(name)
    except ModelNotInstalled as exc:
        pytest.skip(str(exc))


@pytest.mark.parametrize("name", sorted(HUMANOIDS))
def test_shoulders_found(name):
    m = mujoco.MjModel.from_xml_path(str(_path(name)))
    assert find_shoulders(m) == SHOULDERS[name]


def test_unknown_humanoid_is_refused():
    from jointlimit.errors import ExperimentError

    with pytest.raises(ExperimentError, match="choose from"):
        humanoid_path("nao")


def _check_run(r, setup):
    """Cone held on every step, hinges in range after every correction, finite."""
    assert np.all(np.isfinite(r.qpos))
    assert r.violation_deg("post").max() <= VIOLATION_MAX_DEG
    corrected = np.any(r.post != r.pre, axis=-1)  # (steps, J)
    assert corrected.any()
    for i, cj in enumerate(setup.composites):
        rows = corrected[:, len(setup.qadr) + i]
        angles = cj.angles(r.qpos[rows])
        assert cj.chain.in_range(angles, tol=1e-9).all()


@pytest.mark.parametrize("scenario", ["random_swings", "random_torques"])
@pytest.mark.parametrize("name", sorted(HUMANOIDS))
def test_cone_holds_both_shoulders(name, scenario):
    setup = build_setup("cone", _path(name), joints="shoulders")
    assert [cj.hinges for cj in setup.composites] == SHOULDERS[name]
    r = run(setup, scenario, seed=1, steps=STEPS)
    _check_run(r, setup)
    # without a limiter the same drive leaves the cone: the test can fail
    free = run(build_setup("none", _path(name), joints="shoulders"), scenario, seed=1, steps=STEPS)
    assert free.violation_deg("post").max() > 5.0


@pytest.mark.parametrize("limiter", ["som_geometric", "swingtwist"])
@pytest.mark.parametrize("name", ["gymnasium_humanoid", "dm_control_cmu"])
def test_map_and_swingtwist_limiters_run_on_the_shoulders(name, limiter):
    setup = build_setup(limiter, _path(name), joints="shoulders")
    r = run(setup, "random_swings", seed=2, steps=300)
    assert np.all(np.isfinite(r.qpos))
    corrected = np.any(r.post != r.pre, axis=-1)
    for i, cj in enumerate(setup.composites):
        assert cj.chain.in_range(cj.angles(r.qpos[corrected[:, i]]), tol=1e-9).all()
    # the map's boundary lies within a few degrees of the cone it learned; the
    # swing-twist limit is that cone by default
    assert r.violation_deg("post").max() < (5.0 if limiter.startswith("som") else 0.1)


@pytest.mark.parametrize("twist", ["free", "zero"])
@pytest.mark.parametrize("name", sorted(HUMANOIDS))
def test_corrections_add_no_kinetic_energy(name, twist):
    """Both shoulders pushed out by random torques: before and after every correction
    the kinetic energy in the MjData's mass matrix (mj_energyVel's) never rises, no
    outward swing rate (nor, holding twist, twist rate) is left, and the compiled
    engine gives the Python engine's velocities."""
    from jointlimit import JointLimits, SwingCone
    from jointlimit.geometry import quaternion as quat

    m = mujoco.MjModel.from_xml_path(str(_path(name)))
    cone = SwingCone(25.0, twist=twist)
    fast = JointLimits(m, cone, joints=["shoulders"], engine="numba")
    slow = JointLimits(m, cone, joints=["shoulders"], engine="python")
    d, e = mujoco.MjData(m), mujoco.MjData(m)
    rng = np.random.default_rng(4)
    vadr = np.concatenate([cj.vadr for cj in fast.composites])
    scale = 0.5 * m.dof_M0[vadr].max() / m.opt.timestep  # ~1 rad/s more per step
    moved = falls = 0
    for step in range(150):
        if step % 25 == 0:
            d.qfrc_applied[vadr] = rng.normal(0.0, scale, len(vadr))
        mujoco.mj_step(m, d)
        mujoco.mj_energyVel(m, d)
        before, qpos0 = d.energy[1], d.qpos.copy()
        e.qpos[:], e.qvel[:] = d.qpos, d.qvel
        _copy_mass_matrix(d, e)
        n = fast.apply(d)
        assert slow.apply(e) == n
        np.testing.assert_allclose(e.qvel, d.qvel, rtol=1e-12, atol=1e-12)
        if not n:
            continue
        moved += 1
        mujoco.mj_energyVel(m, d)
        assert d.energy[1] <= before * (1.0 + 1e-12) + 1e-12
        falls += d.energy[1] < before * (1.0 - 1e-9)
        tol = 1e-9 * (1.0 + np.abs(d.qvel).max())
        for cj in fast.composites:
            if np.all(d.qpos[cj.qadr] == qpos0[cj.qadr]):
                continue  # this group was not corrected
            q = cj.orientation(d.qpos)
            w = quat.rotate(q, cj.angular_velocity(d.qpos, d.qvel))
            dirn = quat.rotate(q, cj.limit.limb_axis)
            n_dir = cj.limit.neutral_direction
            u = dirn * (dirn @ n_dir) - n_dir
            if np.linalg.norm(u) > 1e-9:  # (at the neutral direction nothing is outward)
                assert w @ np.cross(dirn, u / np.linalg.norm(u)) <= tol
            if twist == "zero":
                assert abs(w @ dirn) <= tol
    assert moved > 20 and falls > 5


def _copy_mass_matrix(src, dst):
    """dst's mass matrix and its factor made src's (the one mj_step left)."""
    for name in ("M", "qLD", "qLDiagInv"):
        getattr(dst, name)[:] = getattr(src, name)


def test_mujoco_limit_is_refused_on_hinge_shoulders():
    from jointlimit.experiments.setups import LimiterNotApplicable

    with pytest.raises(LimiterNotApplicable, match="composite"):
        build_setup("mujoco", _path("dm_control_cmu"), joints="shoulders")


@pytest.mark.parametrize("limiter", ["none"])
def test_unlimited_setups_do_not_diverge(limiter):
    setup = build_setup(limiter, _path("dm_control_cmu"), joints="shoulders")
    r = run(setup, "random_torques", seed=3, steps=STEPS)
    assert np.all(np.isfinite(r.qpos))


def test_drives_scale_with_each_joints_inertia():
    from jointlimit.experiments.setups import arm_model_path

    arm = build_setup("cone", arm_model_path())
    assert np.all(arm.drive_scale == 1.0)  # the drives were written for this arm
    arm_inertia = arm.model.dof_M0[arm.vadr[0] : arm.vadr[0] + 3].max()
    setup = build_setup("cone", _path("gymnasium_humanoid"), joints="shoulders")
    dt = setup.model.opt.timestep
    for cj, s in zip(setup.composites, setup.drive_scale, strict=True):
        inertia = setup.model.dof_M0[cj.vadr]
        expected = inertia.max() / arm_inertia
        # capped only where the time step could not integrate the drive's damping
        cap = min(1.0, inertia.min() / (6.0 * expected * dt))
        assert s == pytest.approx(expected * min(cap, 1.0), rel=1e-12)
        assert s < 1.0  # a lighter arm than the shipped one


def test_cli_simulate_with_composite_joints(capsys):
    import json

    from jointlimit.cli import main

    path = str(_path("gymnasium_humanoid"))
    pair = "right_shoulder1+right_shoulder2,left_shoulder1+left_shoulder2"
    argv = ["simulate", "--model", path, "--steps", "200", "--json"]
    assert main([*argv, "--joints", pair]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["joints"] == pair.split(",")
    assert res["violation_deg_max"] <= VIOLATION_MAX_DEG
    assert main([*argv, "--joints", "shoulders"]) == 0
    assert json.loads(capsys.readouterr().out)["joints"] == pair.split(",")


@pytest.mark.parametrize(
    ("joints", "message"),
    [
        ("all", "no ball joints"),
        ("right_shoulder1+left_shoulder1", "not on one chain"),
        ("right_shoulder1+right_elbow+right_shoulder2+left_elbow", "2 or 3 hinges"),
        ("root+right_shoulder1", "is a free joint, not a hinge"),
    ],
)
def test_cli_refuses_bad_groups_in_one_line(joints, message, capsys):
    from jointlimit.cli import main

    path = str(_path("gymnasium_humanoid"))
    assert main(["simulate", "--model", path, "--joints", joints, "--steps", "20"]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_cli_compare_on_any_model(tmp_path, capsys):
    import json

    from jointlimit.cli import main

    argv = ["compare", "--model", str(_path("dm_control_humanoid")), "--joints", "shoulders"]
    argv += ["--seeds", "1", "--steps", "150", "--scenarios", "random_torques"]
    argv += ["--limiters", "none,cone", "--out", str(tmp_path), "--no-render"]
    assert main(argv) == 0
    meta = json.loads((tmp_path / "meta.json").read_text())
    assert meta["joints"] == [g[0] + "+" + g[1] for g in SHOULDERS["dm_control_humanoid"]]
    rows = json.loads((tmp_path / "summary.json").read_text())
    cone = [r for r in (rows if isinstance(rows, list) else rows["rows"]) if r["limiter"] == "cone"]
    assert cone and all(r["violation_deg_max"] <= VIOLATION_MAX_DEG for r in cone)


def test_cli_swingtwist_on_hinge_shoulders(capsys):
    import json

    from jointlimit.cli import main

    path = str(_path("gymnasium_humanoid"))
    argv = ["simulate", "--model", path, "--joints", "right_shoulder1+right_shoulder2"]
    argv += ["--limiter", "swingtwist", "--swing", "30,20", "--twist-range=-10,10"]
    assert main([*argv, "--steps", "200", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["swing_deg"] == [30.0, 20.0] and res["twist_range_deg"] == [-10.0, 10.0]
    assert res["violation_deg_max"] <= VIOLATION_MAX_DEG


def test_cli_compare_defaults_leave_out_the_mujoco_limit_on_hinges(tmp_path, capsys):
    """The default limiter list on hinge shoulders runs without MuJoCo's ball limit (it has
    nothing to limit there) and says so; naming it is an error."""
    import json

    from jointlimit.cli import main

    argv = ["compare", "--model", str(_path("dm_control_humanoid")), "--joints", "shoulders"]
    argv += ["--seeds", "1", "--steps", "60", "--scenarios", "random_torques", "--no-render"]
    assert main([*argv, "--out", str(tmp_path / "a")]) == 0
    assert "left out (nothing to limit on these joints): mujoco" in capsys.readouterr().out
    rows = json.loads((tmp_path / "a" / "summary.json").read_text())
    rows = rows if isinstance(rows, list) else rows["rows"]
    assert {r["limiter"] for r in rows} >= {"none", "cone"} and "mujoco" not in {
        r["limiter"] for r in rows
    }
    assert main([*argv, "--limiters", "none,mujoco", "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err
    assert "mujoco limiter" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "b" / "summary.json").exists()
