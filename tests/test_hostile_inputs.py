"""Odd and bad inputs a user might give: each is refused in one line (exit status 2 for
the command line) before any work, or passed on where the command offers it."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import warnings

import numpy as np
import pytest

from jointlimit.cli import _output_spec, build_parser, main
from jointlimit.som.boundary import T_CHORD, T_REACH
from jointlimit.som.maps import MapFileError, load_map, models_dir, save_map
from jointlimit.som.network import SOMConfig


def _one_line_error(capsys, *needles: str) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in err, err
    return err


@pytest.fixture
def poses_file(tmp_path):
    rng = np.random.default_rng(0)
    v = rng.normal(size=(200, 3)) * 0.4
    a = np.linalg.norm(v, axis=1, keepdims=True)
    q = np.hstack([np.cos(a / 2), v / a * np.sin(a / 2)])
    path = tmp_path / "p.npy"
    np.save(path, q)
    return path


@pytest.mark.parametrize(
    "argv",
    [
        ["poses", "{poses}", "--map", "{map}", "--nodes", "9"],
        ["evaluate", "{map}", "--nodes", "9"],
        ["plot", "{map}", "-o", "{tmp}/p.png", "--nodes", "9"],
        ["simulate", "--limiter", "{map}", "--nodes", "9"],
    ],
)
def test_nodes_beyond_the_topological_variant_are_refused(
    argv, poses_file, tmp_path, capsys, monkeypatch
):
    """The topological variant has 8 grid neighbours: --nodes 9 used to end in a
    traceback (exit 1) from OutputSpec, after the map and poses were read."""
    from jointlimit.experiments import runner, setups

    monkeypatch.setattr(runner, "run", lambda *a, **k: pytest.fail("simulated"))
    monkeypatch.setattr(setups, "build_setup", lambda *a, **k: pytest.fail("built"))
    subs = {
        "{poses}": str(poses_file),
        "{map}": str(models_dir() / "default_map.npz"),
        "{tmp}": str(tmp_path),
    }
    words = [subs.get(a, a.replace("{tmp}", str(tmp_path))) for a in argv]
    assert main(words) == 2
    _one_line_error(capsys, "--nodes 9", "at most 8 grid neighbours")
    assert not (tmp_path / "p.png").exists()


@pytest.mark.parametrize("command", ["poses", "plot"])
def test_weighting_reaches_the_map_limiter(command):
    """poses and plot offer --weighting; it used to be dropped (the spec kept its
    default, normalized) without a word."""
    argv = {
        "poses": ["poses", "f.npy", "--map", "m.npz"],
        "plot": ["plot", "m.npz", "-o", "p.png"],
    }[command]
    args = build_parser().parse_args([*argv, "--method", "weighted", "--weighting", "literal"])
    spec = _output_spec(args)
    assert (spec.method, spec.weighting) == ("weighted", "literal")
    args = build_parser().parse_args([*argv, "--method", "weighted"])
    assert _output_spec(args).weighting == "normalized"


def test_simulate_refuses_a_weighting_it_would_ignore(capsys, monkeypatch):
    from jointlimit.experiments import setups

    monkeypatch.setattr(setups, "build_setup", lambda *a, **k: pytest.fail("built"))
    argv = ["simulate", "--limiter", str(models_dir() / "default_map.npz")]
    assert main([*argv, "--weighting", "literal"]) == 2
    _one_line_error(capsys, "--weighting literal")


@pytest.mark.parametrize(
    "extra, named",
    [
        (["--grid", "5"], "--grid"),
        (["--held-out", "20"], "--held-out"),
        (["--outside", "20"], "--outside"),
        (["--json"], "--json"),
        (["--no-plots", "--grid", "3"], "--grid, --no-plots"),
    ],
)
def test_make_shoulder_maps_refuses_options_it_would_ignore(
    extra, named, tmp_path, capsys, monkeypatch
):
    """--make-shoulder-maps trains with --samples and --seed only; the comparison's
    options were passed by (a --grid 5 map came out 25 x 25) and --json printed no JSON."""
    from jointlimit.experiments import ranges

    monkeypatch.setattr(ranges, "make_shoulder_maps", lambda *a, **k: pytest.fail("trained"))
    assert main(["ranges", "--make-shoulder-maps", str(tmp_path / "d"), *extra]) == 2
    _one_line_error(capsys, f"{named}: not with --make-shoulder-maps")
    assert not (tmp_path / "d").exists()


def test_ranges_keeps_its_pose_counts(tmp_path, monkeypatch):
    """--held-out and --outside default to 2000 each, and take what is given."""
    from jointlimit.experiments import ranges

    seen = []

    class Stop(Exception):
        pass

    def fake(**kw):
        seen.append((kw["held_out"], kw["outside"]))
        raise Stop

    monkeypatch.setattr(ranges, "compare_ranges", fake)
    for extra, want in (([], (2000, 2000)), (["--held-out", "30", "--outside", "40"], (30, 40))):
        with pytest.raises(Stop):
            main(["ranges", "--out", str(tmp_path / "r"), *extra])
        assert seen[-1] == want


def _shoulder():
    return load_map(models_dir() / "shoulder_right.npz")


def test_save_map_refuses_a_boundary_load_map_would_refuse(tmp_path):
    """A map saved with a margin over 30 degrees used to be written and then refused by
    load_map. A Boundary now refuses such a margin itself (and fit_boundary raises
    SparseCoverError where its calibration gives one); save_map still checks, for a
    boundary changed behind the constructor's back."""
    from jointlimit.som import boundary as bnd

    som = _shoulder()
    with pytest.raises(bnd.BoundaryError, match=r"margin_deg must be a number in \[0, 30\]"):
        dataclasses.replace(som.boundary, margin_deg=31.0)
    wide = dataclasses.replace(som.boundary)
    object.__setattr__(wide, "margin_deg", 31.0)
    out = tmp_path / "m.npz"
    with pytest.raises(MapFileError, match="margin 31 deg"):
        save_map(som.replace(boundary=wide), out)
    assert not out.exists()
    # the same map within bounds saves and loads
    ok = dataclasses.replace(som.boundary, margin_deg=30.0)
    save_map(som.replace(boundary=ok), out)
    assert load_map(out).boundary.margin_deg == 30.0


def test_load_map_refuses_a_core_wider_than_its_boundary(tmp_path):
    """A core whose balls reach beyond the boundary's puts corrections onto poses the
    map itself rejects: refused at load."""
    z = dict(np.load(models_dir() / "shoulder_right.npz"))
    core = z["boundary_core"].copy()
    core[:, T_REACH] = z["boundary"][:, T_REACH] - 0.05  # wider balls
    core[:, T_CHORD] = np.sqrt(2.0 - 2.0 * core[:, T_REACH])  # the chord of that angle
    z["boundary_core"] = core
    np.savez(tmp_path / "bad.npz", **z)
    with pytest.raises(MapFileError, match="boundary_core reaches beyond boundary"):
        load_map(tmp_path / "bad.npz")
    # the shipped map's core lies inside, and its corrections onto the core are accepted
    from jointlimit import SOMLimiter

    som = _shoulder()
    assert np.all(som.boundary.core[:, T_REACH] >= som.boundary.table[:, T_REACH])
    rng = np.random.default_rng(1)
    q = rng.normal(size=(40, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    lim = SOMLimiter(som, onto="core")
    assert np.all(lim.is_valid(lim.correct(q)))


def test_poses_twist_is_refused_where_it_would_be_ignored(poses_file, capsys, monkeypatch):
    """A recorded map judges whole orientations and --limiter swingtwist its own twist
    range: --twist free used to be passed by there without a word."""
    import importlib

    assess_module = importlib.import_module("jointlimit.poses.assess")
    monkeypatch.setattr(assess_module, "assess", lambda *a, **k: pytest.fail("assessed"))
    recorded = str(models_dir() / "shoulder_right.npz")
    assert main(["poses", str(poses_file), "--map", recorded, "--twist", "free"]) == 2
    _one_line_error(capsys, "--twist free", "learned from a recording")
    for twist in ("free", "zero"):
        argv = ["poses", str(poses_file), "--limiter", "swingtwist", "--twist", twist]
        assert main(argv) == 2
        _one_line_error(capsys, f"--twist {twist}: not with --limiter swingtwist")


def test_poses_twist_still_chooses_for_a_cone(poses_file, capsys):
    """Against a cone, --twist free (the default) limits the swing only, zero the whole
    orientation: a twisted pose within the cone's swing is valid only under free."""
    import json

    twisted = np.array([[np.cos(0.5), 0.0, 0.0, np.sin(0.5)]])  # 57 deg about the limb
    np.save(poses_file, twisted)
    found = {}
    for extra in ([], ["--twist", "free"], ["--twist", "zero"]):
        assert main(["poses", str(poses_file), "--cone", "30", "--json", *extra]) == 0
        found[tuple(extra)] = json.loads(capsys.readouterr().out)["invalid_fraction"]
    assert found == {(): 0.0, ("--twist", "free"): 0.0, ("--twist", "zero"): 1.0}


@pytest.mark.parametrize(
    "argv, message",
    [
        (["poses", "{poses}", "--cone", "30", "--joint", "knee"], "--joint knee: "),
        (["train", "--from", "{poses}", "--joint", "knee", "-o", "{tmp}/m.npz"], "drop --joint"),
        (["train", "--joint", "knee", "-o", "{tmp}/m.npz"], "--joint: only with --from"),
    ],
)
def test_a_joint_name_the_file_cannot_serve_is_refused(
    argv, message, poses_file, tmp_path, capsys, monkeypatch
):
    """An .npy names no joints (the name was passed by), and a cone map reads no file."""
    from jointlimit.poses import learn
    from jointlimit.som import fit

    monkeypatch.setattr(learn, "fit_recorded_map", lambda *a, **k: pytest.fail("trained"))
    monkeypatch.setattr(fit, "fit_cone_map", lambda *a, **k: pytest.fail("trained"))
    words = [a.replace("{poses}", str(poses_file)).replace("{tmp}", str(tmp_path)) for a in argv]
    assert main(words) == 2
    _one_line_error(capsys, message)
    assert not (tmp_path / "m.npz").exists()


def test_train_writes_no_map_that_load_map_refuses(tmp_path, capsys):
    """Ten scattered frames on a 3 x 3 grid leave nodes far inside the unit sphere
    (means of orientations far apart); train used to write that map (exit 0) and every
    later command refused it. The check is the loader's own."""
    rng = np.random.default_rng(7)
    q = rng.normal(size=(10, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    np.save(tmp_path / "scattered.npy", q)
    out = tmp_path / "m.npz"
    argv = ["train", "--from", str(tmp_path / "scattered.npy"), "--grid", "3", "--epochs", "20"]
    argv += ["--holdout", "0"]
    assert main([*argv, "-o", str(out)]) == 2
    _one_line_error(capsys, "weights have norms from", "not saved", "a smaller grid")
    assert not out.exists()


@pytest.mark.parametrize("scale", [0.4, 1.6])
def test_save_map_refuses_weights_load_map_refuses(scale, tmp_path):
    som = _shoulder()
    w = np.array(som.weights)
    w[3] *= scale
    out = tmp_path / "m.npz"
    with pytest.raises(MapFileError, match="not saved"):
        save_map(som.replace(weights=w, boundary=None), out)
    assert not out.exists()
    save_map(som, out)  # the map as it is saves, and loads with the same weights
    np.testing.assert_array_equal(load_map(out).weights, som.weights)


@pytest.mark.parametrize(
    "blocked",
    ["ranges.md", "ranges.csv", "meta.json", "range_sinus.png", "range_shoulder_right.png"],
)
def test_ranges_checks_every_output_before_the_run(blocked, tmp_path, capsys, monkeypatch):
    """A folder where one of the outputs goes used to be found after the whole run
    (two minutes); each is found before it, and nothing is written."""
    from jointlimit.experiments import ranges

    monkeypatch.setattr(ranges, "compare_ranges", lambda **k: pytest.fail("ran"))
    (tmp_path / "r" / blocked).mkdir(parents=True)
    assert main(["ranges", "--out", str(tmp_path / "r")]) == 2
    _one_line_error(capsys, f"{blocked}: a folder; not replacing it")
    assert [p.name for p in (tmp_path / "r").iterdir()] == [blocked]


def test_ranges_no_plots_leaves_a_picture_slot_alone(tmp_path, monkeypatch):
    """With --no-plots no PNG is written, so a folder named like one is no obstacle."""
    from jointlimit.experiments import ranges

    class Ran(Exception):
        pass

    def fake(**k):
        raise Ran

    monkeypatch.setattr(ranges, "compare_ranges", fake)
    (tmp_path / "r" / "range_sinus.png").mkdir(parents=True)
    with pytest.raises(Ran):
        main(["ranges", "--out", str(tmp_path / "r"), "--no-plots"])


@pytest.mark.parametrize(
    "extra, named",
    [
        (["--half-angle", "30"], "--half-angle"),
        (["--twist", "free"], "--twist"),
        (["--patterns", "10", "--twist", "zero"], "--twist, --patterns"),
    ],
)
def test_train_from_refuses_cone_options(extra, named, poses_file, tmp_path, capsys, monkeypatch):
    """With --from the map learns the recording; the cone's options were passed by."""
    from jointlimit.poses import learn

    monkeypatch.setattr(learn, "fit_recorded_map", lambda *a, **k: pytest.fail("trained"))
    out = tmp_path / "m.npz"
    assert main(["train", "--from", str(poses_file), *extra, "-o", str(out)]) == 2
    _one_line_error(capsys, f"{named}: only for a cone map")
    assert not out.exists()


def test_train_cone_defaults_stay(tmp_path, monkeypatch):
    """Without --from: 45 degrees, zero twist and 1000 swings unless given."""
    from jointlimit.som import fit

    seen = []

    class Stop(Exception):
        pass

    def fake(cone, *, patterns, **k):
        seen.append((cone.half_angle_deg, cone.twist, patterns))
        raise Stop

    monkeypatch.setattr(fit, "fit_cone_map", fake)
    for extra, want in (
        ([], (45.0, "zero", 1000)),
        (["--half-angle", "30", "--twist", "free", "--patterns", "50"], (30.0, "free", 50)),
    ):
        with pytest.raises(Stop):
            main(["train", *extra, "-o", str(tmp_path / "m.npz")])
        assert seen[-1] == want


@pytest.mark.parametrize("blocked", ["runs.csv", "summary.md", "meta.json", "limb_paths.png"])
@pytest.mark.parametrize("command", ["compare", "assist"])
def test_comparisons_check_every_output_before_the_runs(
    command, blocked, tmp_path, capsys, monkeypatch
):
    """Only summary.csv was checked before the simulations; a folder in another output's
    place was found after all of them."""
    from jointlimit.experiments import compare

    monkeypatch.setattr(compare, "compare", lambda *a, **k: pytest.fail("simulated"))
    (tmp_path / "c" / blocked).mkdir(parents=True)
    assert main([command, "--out", str(tmp_path / "c"), "--no-render"]) == 2
    _one_line_error(capsys, f"{blocked}: a folder; not replacing it")


def _ranges_refused(tmp_path, capsys, monkeypatch, options, *fragments):
    """``ranges --out DIR *options`` ends in one line holding ``fragments`` and exit 2,
    before any range is trained and with nothing written."""
    from jointlimit.experiments import ranges

    monkeypatch.setattr(ranges, "compare_ranges", lambda **k: pytest.fail("ran"))
    assert main(["ranges", "--out", str(tmp_path / "r"), *options]) == 2
    _one_line_error(capsys, *fragments)
    assert not (tmp_path / "r").exists()
    monkeypatch.undo()


def test_ranges_refuses_more_nodes_than_samples(tmp_path, capsys, monkeypatch):
    """--samples 400 --grid 100 trained 10,000 nodes on 400 samples (minutes per range)."""
    options = ["--samples", "400", "--grid", "21"]
    _ranges_refused(
        tmp_path, capsys, monkeypatch, options, "--grid 21: 441 nodes for 400 samples", "at most 20"
    )


def _recording(path, frames: int):
    rng = np.random.default_rng(1)
    v = rng.normal(size=(frames, 3)) * 0.4
    a = np.linalg.norm(v, axis=1, keepdims=True)
    np.save(path, np.hstack([np.cos(a / 2), v / a * np.sin(a / 2)]))
    return path


@pytest.mark.parametrize(
    ("frames", "holdout", "options", "named"),
    [
        (200, "0.2", ["--margin-quantile", "0.9"], "--margin-quantile: "),
        (500, "0.5", ["--core-share", "0.5"], "250 training frames with --holdout 0.5"),
        (
            299,
            "0",
            ["--margin-quantile", "1", "--core-share", "0"],
            "--margin-quantile, --core-share: ",
        ),
    ],
)
def test_train_from_refuses_boundary_options_a_short_recording_cannot_use(
    frames, holdout, options, named, tmp_path, capsys, monkeypatch
):
    """Under 300 training frames a recorded map gets no learned boundary: --margin-quantile
    and --core-share, which only calibrate it, were dropped without a word (exit 0)."""
    from jointlimit.poses import learn

    monkeypatch.setattr(learn, "train", lambda *a, **k: pytest.fail("trained"))
    rec, out = _recording(tmp_path / "r.npy", frames), tmp_path / "m.npz"
    argv = ["train", "--from", str(rec), "--holdout", holdout, *options, "-o", str(out)]
    assert main(argv) == 2
    _one_line_error(capsys, named, "fewer than the 300")
    assert not out.exists()


def test_fit_recorded_map_refuses_boundary_options_it_would_not_use(monkeypatch):
    from jointlimit.poses import learn
    from jointlimit.poses.recordings import PoseSeries

    rng = np.random.default_rng(2)
    q = rng.normal(size=(360, 4))
    poses = PoseSeries(quats=q / np.linalg.norm(q, axis=1, keepdims=True))
    monkeypatch.setattr(learn, "train", lambda *a, **k: pytest.fail("trained"))
    # 360 frames, 60 held out: 300 left, enough; 61 held out: 299, too few
    assert learn.training_frames(360, 1 / 6) == 300
    with pytest.raises(learn.RecordingTrainingError, match="core_share: the recording leaves 299"):
        learn.fit_recorded_map(poses, holdout=61 / 360, core_share=0.5)
    with pytest.raises(pytest.fail.Exception, match="trained"):  # passed on to training
        learn.fit_recorded_map(poses, holdout=1 / 6, core_share=0.5)
    with pytest.raises(pytest.fail.Exception, match="trained"):  # nothing to drop
        learn.fit_recorded_map(poses, holdout=0.5)


def test_ranges_refuses_boundary_options_its_maps_cannot_use(tmp_path, capsys, monkeypatch):
    """ranges --samples 100 trains maps with no learned boundary: --core-share went unused."""
    from jointlimit.experiments import ranges

    options = ["--samples", "100", "--core-share", "0.2"]
    said = ("--core-share: maps of --samples 100", "it needs 300")
    _ranges_refused(tmp_path, capsys, monkeypatch, options, *said)

    class Unsampled(ranges.EllipseNarrowing):
        def sample(self, n, seed=0):
            raise AssertionError("sampled before the options were checked")

    with pytest.raises(ranges.RangeError, match="margin_quantile: maps of 299 samples"):
        ranges.compare_ranges(samples=299, ranges=[Unsampled()], margin_quantile=0.9)


def test_a_negative_zero_core_share_is_recorded_as_zero():
    """--core-share -0 passed the [0, 1] check and was saved in the map's source as -0.0."""
    from jointlimit.som.boundary import fit_options

    share, _ = fit_options(core_share=-0.0)
    assert share == 0.0 and math.copysign(1.0, share) == 1.0


@pytest.mark.parametrize(
    ("weights", "message"),
    [
        (np.vstack([np.eye(4), np.zeros((1, 4))]), "row 4 cannot be normalised"),
        (np.full((4, 4), 1e300), "row 0 cannot be normalised"),  # its length overflows
        (np.full((4, 4), 1e-320), "row 0 cannot be normalised"),  # its length underflows
        ("abcd", "hold real numbers"),
        ([[1, 0, 0, 0], [1, 0]], "array of numbers"),
    ],
)
def test_boundary_fits_refuse_weights_with_no_direction(weights, message):
    """Weights of zero, overflowing or underflowing length, or not numbers, ended in
    NumPy's LinAlgError (SVD did not converge) or a bare ValueError."""
    from jointlimit.som import boundary as bnd

    rng = np.random.default_rng(3)
    x = rng.normal(size=(200, 4))
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    for fit in (bnd.calibrate_margin, bnd.fit_boundary):
        with pytest.raises(bnd.BoundaryError, match=message):
            fit(weights, x)


def test_boundary_options_past_the_floats_are_refused_as_numbers():
    """An int too large for a float raised OverflowError from float(); -0.0 was kept."""
    from jointlimit.som import boundary as bnd

    for name in ("core_share", "margin_quantile"):
        with pytest.raises(bnd.BoundaryError, match=f"{name} must be finite"):
            bnd.fit_options(**{name: -(10**400)})
    rng = np.random.default_rng(0)
    x = rng.normal(size=(300, 4))
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    fit = bnd.fit_boundary(x[:16], x, margin_deg=-0.0)
    assert math.copysign(1.0, fit.margin_deg) == 1.0


def _arm_env():
    """A bare gymnasium env around the shipped arm (one ball joint, the shoulder)."""
    gym = pytest.importorskip("gymnasium")
    import mujoco

    class ArmEnv(gym.Env):
        observation_space = gym.spaces.Box(-np.inf, np.inf, (5,))
        action_space = gym.spaces.Box(-1.0, 1.0, (1,))

        def __init__(self):
            self.model = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
            self.data = mujoco.MjData(self.model)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            mujoco.mj_resetData(self.model, self.data)
            return self.data.qpos.copy(), {}

        def step(self, action):
            mujoco.mj_step(self.model, self.data)
            return self.data.qpos.copy(), 0.0, False, False, {}

    return ArmEnv()


def test_gym_state_measures_refuse_a_diverged_or_foreign_qpos():
    """violations() read a NaN shoulder as the identity (a diverged state measured as
    inside, 0°); correction_angles() returned 0° for it and divided by zero for a zero
    quaternion; a qpos of another length or shape ended in IndexError/TypeError."""
    from jointlimit import SwingCone
    from jointlimit.gym import JointLimitWrapper, StateError, correction_angles, violations

    env = JointLimitWrapper(_arm_env(), SwingCone(30.0, twist="free"), joints="all")
    env.reset(seed=0)
    lim, q = env.limits, env.unwrapped.data.qpos.copy()
    bad = q.copy()
    bad[1] = np.nan
    with pytest.raises(StateError, match=r"qpos is not finite at qpos\[1\]"):
        violations(lim, bad)
    with pytest.raises(StateError, match=r"after is not finite at qpos\[1\]"):
        correction_angles(lim, q, bad)
    for wrong in (q[:3], np.stack([q, q]), "abc"):
        with pytest.raises(StateError, match=r"\(5,\)|5 numbers|hold real numbers"):
            violations(lim, wrong)
    # a zero quaternion is the identity, as MuJoCo reads it: 2 * acos(|w|) of the other
    zero = q.copy()
    zero[:4] = 0.0
    far = q.copy()
    far[:4] = [0.6, 0.8, 0.0, 0.0]
    want = 2.0 * math.degrees(math.acos(0.6))
    np.testing.assert_allclose(correction_angles(lim, zero, far), [want], rtol=1e-12)
    huge = q.copy()
    huge[:4] = np.array([0.6, 0.8, 0.0, 0.0]) * 1e300  # its squared length overflows
    np.testing.assert_allclose(correction_angles(lim, zero, huge), [want], rtol=1e-12)


def test_gym_wrapper_passes_joints_on_with_a_mapping():
    """With a dict of limiters joints= was dropped without a word; with another mapping
    the default joints were passed on and JointLimits refused them (joints= not given)."""
    import types

    from jointlimit import SwingCone
    from jointlimit.gym import JointLimitWrapper
    from jointlimit.runtime.attach import LimitsSetupError

    cone = SwingCone(30.0, twist="free")
    with pytest.raises(LimitsSetupError, match="joints= only with a single limiter"):
        JointLimitWrapper(_arm_env(), {"shoulder": cone}, joints="all")
    env = JointLimitWrapper(_arm_env(), types.MappingProxyType({"shoulder": cone}))
    assert env.limits.joint_names == ["shoulder"]
    assert JointLimitWrapper(_arm_env(), cone, joints="all").limits.joint_names == ["shoulder"]


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"joints": 3}, "joints must be joint names"),
        ({"clip_velocity": "no"}, "clip_velocity must be True or False"),
        ({"clip_velocity": None}, "clip_velocity must be True or False"),
    ],
)
def test_joint_limits_refuse_arguments_of_the_wrong_type(kwargs, message):
    """joints=3 ended in "'int' object is not iterable"; clip_velocity='no' was read as
    True (bool('no')) and clip_velocity=None as False, without a word."""
    import mujoco

    from jointlimit import SwingCone
    from jointlimit.runtime.attach import JointLimits, LimitsSetupTypeError

    model = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
    with pytest.raises(LimitsSetupTypeError, match=message):
        JointLimits(model, SwingCone(30.0), engine="python", **kwargs)
    lim = JointLimits(model, SwingCone(30.0), engine="python")
    with pytest.raises(LimitsSetupTypeError, match="clip_velocity"):
        lim.clip_velocity = 0
    lim.clip_velocity = np.bool_(False)
    assert lim.clip_velocity is False


def test_mjx_limit_refuses_states_that_are_not_real_numbers():
    """qpos or qvel of strings or None ended in JAX's TypeError/ValueError; a complex
    qvel was cast to floats, its imaginary part dropped without a word."""
    import mujoco

    from jointlimit import SwingCone
    from jointlimit.mjx import MJXLimitError, limit, limit_params
    from jointlimit.runtime.attach import JointLimits

    model = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
    params = limit_params(JointLimits(model, SwingCone(30.0), engine="python"))
    q = np.zeros(model.nq)
    q[:2] = [0.6, 0.8]  # 106° of swing: outside the 30° cone
    v = np.zeros(model.nv)
    for qpos, qvel in ((["a"] * model.nq, v), (None, v), (q, ["a"] * model.nv)):
        with pytest.raises(MJXLimitError, match="must be an array of numbers"):
            limit(params, qpos, qvel)
    with pytest.raises(MJXLimitError, match="qvel must hold real numbers; got complex"):
        limit(params, q, v + 1j)


def test_mjx_flags_must_be_bools():
    """exact='no', per_world='no' and forward='no' were read as True (bool('no'))."""
    import mujoco

    from jointlimit import SwingCone
    from jointlimit.mjx import MJXLimitError, limit_params, limited_step
    from jointlimit.runtime.attach import JointLimits

    model = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
    limits = JointLimits(model, SwingCone(30.0), engine="python")
    with pytest.raises(MJXLimitError, match="exact must be True or False; got 'no'"):
        limit_params(limits, exact="no")
    params = limit_params(limits, exact=np.bool_(True))
    assert params.exact is True
    for flag in ("per_world", "forward"):
        with pytest.raises(MJXLimitError, match=f"{flag} must be True or False; got 'no'"):
            limited_step(model, params, **{flag: "no"})


@pytest.mark.parametrize("code", ["ENOSPC", "EDQUOT", "EIO"])
def test_a_full_disk_is_one_error_line_and_no_output(
    code, poses_file, tmp_path, capsys, monkeypatch
):
    """A full disk (ENOSPC while PIL wrote violation.png) ended in a traceback, exit 1;
    the temporary files were removed, and still are."""
    import errno
    import os

    from jointlimit import files

    real = os.fsync

    def fsync(fd):
        if os.fstat(fd).st_size > 0:  # every output has bytes
            raise OSError(getattr(errno, code), os.strerror(getattr(errno, code)))
        return real(fd)

    monkeypatch.setattr(files.os, "fsync", fsync)
    out = tmp_path / "o"
    assert main(["poses", str(poses_file), "--cone", "30", "--out", str(out)]) == 2
    _one_line_error(
        capsys, f"{out / 'poses.csv'}: cannot write it", os.strerror(getattr(errno, code))
    )
    assert not out.exists()  # no output, and not the folder made for them either
    with pytest.raises(BrokenPipeError), files.atomic_output(tmp_path / "x.csv", "w"):
        raise BrokenPipeError(errno.EPIPE, "a write error of another stream")  # passed on
    assert not (tmp_path / "x.csv").exists()


@pytest.mark.parametrize(
    ("argv", "named"),
    [
        (["--holdout", "0.5"], "--holdout: only with --from"),
        (["--batch-size", "64"], "--batch-size: only with --update minibatch"),
        (["--from", "{poses}", "--batch-size", "64"], "--batch-size: only with --update minibatch"),
    ],
)
def test_train_refuses_options_its_training_would_ignore(
    argv, named, poses_file, tmp_path, capsys, monkeypatch
):
    """A cone map took --holdout (it holds out no frames) and the epoch update took
    --batch-size (it uses every pattern at once), without a word."""
    from jointlimit.poses import learn
    from jointlimit.som import fit

    monkeypatch.setattr(fit, "fit_cone_map", lambda *a, **k: pytest.fail("trained"))
    monkeypatch.setattr(learn, "train", lambda *a, **k: pytest.fail("trained"))
    out = tmp_path / "m.npz"
    words = [str(poses_file) if a == "{poses}" else a for a in argv]
    assert main(["train", *words, "-o", str(out)]) == 2
    _one_line_error(capsys, named)
    assert not out.exists()


def test_train_batch_size_and_holdout_defaults_reach_the_training(
    poses_file, tmp_path, monkeypatch
):
    from jointlimit.poses import learn
    from jointlimit.som import fit

    class Stop(Exception):
        pass

    seen = []

    def cone_fit(cone, *, config, **k):
        seen.append(config.batch_size)
        raise Stop

    def recorded_fit(poses, *, config, holdout, **k):
        seen.append((config.get("batch_size"), holdout))
        raise Stop

    monkeypatch.setattr(fit, "fit_cone_map", cone_fit)
    monkeypatch.setattr(learn, "fit_recorded_map", recorded_fit)
    out = str(tmp_path / "m.npz")
    for extra in ([], ["--update", "minibatch"], ["--update", "minibatch", "--batch-size", "64"]):
        with pytest.raises(Stop):
            main(["train", *extra, "-o", out])
    with pytest.raises(Stop):
        main(["train", "--from", str(poses_file), "-o", out])
    with pytest.raises(Stop):
        main(["train", "--from", str(poses_file), "--holdout", "0", "-o", out])
    assert seen == [512, 512, 64, (None, 0.2), (None, 0.0)]


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        ({"holdout": "0.2"}, "RecordingTrainingError", "holdout must be a number"),
        ({"holdout": None}, "RecordingTrainingError", "holdout must be a number"),
        ({"holdout": np.array([0.2, 0.3])}, "RecordingTrainingError", "holdout must be"),
        ({"threshold_quantile": 2}, "RecordingTrainingError", "threshold_quantile must be"),
        ({"threshold_quantile": "0.5"}, "RecordingTrainingError", "threshold_quantile must"),
        ({"config": {"foo": 1}}, "SOMError", "unknown SOM config keys"),
        ({"config": {"rows": "3"}}, "SOMError", "rows must be a positive integer"),
        ({"config": [1]}, "RecordingTrainingTypeError", "config must be a SOMConfig"),
    ],
)
def test_fit_recorded_map_refuses_bad_arguments_before_training(
    kwargs, error, message, monkeypatch
):
    """A string or array holdout ended in a bare TypeError/ValueError; threshold_quantile=2
    was refused only after the whole training; an unknown config key was SOMConfig's
    TypeError and a bad setting its plain ValueError."""
    from jointlimit.errors import Error
    from jointlimit.poses import learn
    from jointlimit.poses.recordings import PoseSeries
    from jointlimit.som import network

    rng = np.random.default_rng(4)
    q = rng.normal(size=(50, 4))
    poses = PoseSeries(quats=q / np.linalg.norm(q, axis=1, keepdims=True))
    monkeypatch.setattr(learn, "train", lambda *a, **k: pytest.fail("trained"))
    kinds = {**vars(learn), **vars(network)}
    with pytest.raises(kinds[error], match=message) as info:
        learn.fit_recorded_map(poses, **kwargs)
    assert isinstance(info.value, Error)
    with pytest.raises(learn.RecordingTrainingTypeError, match="PoseSeries"):
        learn.fit_recorded_map(poses.quats)


def test_som_settings_raise_the_projects_errors():
    """SOMConfig, SOM and train raised plain ValueError/TypeError."""
    from jointlimit.errors import Error
    from jointlimit.som.network import SOMConfig, SOMError, SOMTypeError, train

    for bad in ({"rows": 0}, {"update": "online"}, {"phi": float("nan")}, {"seed": 1.5}):
        with pytest.raises(SOMError) as info:
            SOMConfig(**bad)
        assert isinstance(info.value, Error) and isinstance(info.value, ValueError)
    with pytest.raises(SOMError, match="unknown SOM config keys"):
        SOMConfig.from_dict({"rows": 2, "colz": 2})
    with pytest.raises(SOMTypeError, match="config must be a SOMConfig"):
        train(np.eye(4), {"rows": 2})
    with pytest.raises(SOMError, match=r"data must have shape \(N, 4\)"):
        train(np.zeros((0, 4)), SOMConfig(rows=2, cols=2))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"seed": "x"}, "seed must be an integer"),
        ({"seed": -1}, "seed must be an integer"),
        ({"seed": 2**70}, "seed must be an integer"),
        ({"ranges": [object()]}, "ranges must hold ReferenceRange objects; got object"),
        ({"ranges": "abc"}, "ranges must hold ReferenceRange objects; got str"),
        ({"progress": 3}, "progress must be callable"),
    ],
)
def test_compare_ranges_refuses_bad_arguments_before_any_work(kwargs, message, monkeypatch):
    """A string, negative or huge seed ended in NumPy's TypeError, ValueError or
    OverflowError; a range that is none in AttributeError; a progress that cannot be
    called in TypeError after the first range's training."""
    from jointlimit.experiments import ranges

    monkeypatch.setattr(ranges, "fit_map", lambda *a, **k: pytest.fail("trained"))
    monkeypatch.setattr(ranges.EllipseNarrowing, "sample", lambda *a, **k: pytest.fail("ran"))
    small = dict(samples=60, held_out=10, outside=10, ranges=[ranges.EllipseNarrowing()])
    with pytest.raises(ranges.RangeError, match=message):
        ranges.compare_ranges(**{**small, **kwargs})


@pytest.mark.parametrize(
    ("quats", "axis", "message"),
    [
        (np.eye(4)[:, :3], [0, 0, 1], r"shape \(\.\.\., 4\)"),
        (np.eye(4)[None], [0, 0, 1], r"poses.quats must have shape \(N, 4\)"),
        (np.eye(4) * 2.0, [0, 0, 1], "poses.quats must hold unit quaternions"),
        (np.eye(4), "x", "limb_axis"),
    ],
)
def test_recorded_fits_check_the_orientations_and_axis_they_are_given(
    quats, axis, message, monkeypatch
):
    """fit_map of (N, 3) samples ended in IndexError inside the training's canonical
    sign, and a non-numeric axis in a bare ValueError; fit_recorded_map took a
    PoseSeries of quaternions it never checked."""
    from jointlimit.experiments import ranges
    from jointlimit.poses import learn

    monkeypatch.setattr(learn, "train", lambda *a, **k: pytest.fail("trained"))
    with pytest.raises(learn.RecordingTrainingError, match=message):
        ranges.fit_map(np.repeat(quats, 4, axis=-2), axis=axis, epochs=5)


@pytest.mark.parametrize(
    ("argv", "named"),
    [
        (["poses", "{poses}", "--cone", "30", "--method", "average"], "--method average"),
        (
            ["poses", "{poses}", "--limiter", "swingtwist", "--nodes", "3", "--variant", "bounded"],
            "--nodes 3, --variant bounded",
        ),
        (["poses", "{poses}", "--cone", "30", "--weighting", "literal"], "--weighting literal"),
        (["simulate", "--limiter", "cone", "--method", "discrete"], "--method discrete"),
        (["simulate", "--limiter", "mujoco", "--nodes", "0"], "--nodes 0"),
    ],
)
def test_map_answer_options_are_refused_where_no_map_answers(
    argv, named, poses_file, capsys, monkeypatch
):
    """poses --cone / --limiter swingtwist and simulate --limiter cone/mujoco/none took
    --method, --nodes, --variant and --weighting and ignored them."""
    import importlib

    from jointlimit.experiments import runner, setups

    # the module: jointlimit.poses.assess, as an attribute, is the function
    assess = importlib.import_module("jointlimit.poses.assess")
    monkeypatch.setattr(assess, "assess", lambda *a, **k: pytest.fail("assessed"))
    monkeypatch.setattr(setups, "build_setup", lambda *a, **k: pytest.fail("built"))
    monkeypatch.setattr(runner, "run", lambda *a, **k: pytest.fail("simulated"))
    words = [str(poses_file) if a == "{poses}" else a for a in argv]
    assert main(words) == 2
    _one_line_error(capsys, f"{named}: only with a map")


@pytest.mark.parametrize(
    ("extra", "named"),
    [
        (["--method", "cone", "--nodes", "3"], "--nodes 3: not with --method cone"),
        (["--method", "cone", "--mode", "bisect"], "--mode bisect: not with --method cone"),
        (
            ["--method", "all", "--weighting", "literal"],
            "--weighting literal: not with --method all",
        ),
        (["--method", "all", "--variant", "bounded"], "--variant bounded: not with --method all"),
    ],
)
def test_evaluate_refuses_options_its_method_would_ignore(extra, named, capsys, monkeypatch):
    """--method cone has no nodes, variant, weighting or mode to use, and --method all
    compares its own fixed set: both took these options and ignored them."""
    from jointlimit import cli

    monkeypatch.setattr(cli, "test_set", lambda *a, **k: pytest.fail("evaluated"))
    argv = ["evaluate", str(models_dir() / "default_map.npz"), "--test-patterns", "50"]
    assert main([*argv, *extra]) == 2
    _one_line_error(capsys, named)


@pytest.mark.parametrize(
    ("command", "extra", "named"),
    [
        ("evaluate", ["--method", "discrete", "--nodes", "4"], "--nodes 4"),
        ("poses", ["--method", "average", "--variant", "bounded"], "--variant bounded"),
        ("plot", ["--method", "geometric", "--weighting", "literal"], "--weighting literal"),
        ("simulate", ["--method", "weighted", "--variant", "projection"], "--variant projection"),
    ],
)
def test_map_answer_options_the_method_does_not_read_are_refused(
    command, extra, named, poses_file, tmp_path, capsys, monkeypatch
):
    """OutputSpec keeps --nodes for discrete (the winner alone answers), --variant for
    every method but geometric and --weighting for every method but weighted: each was
    accepted and ignored."""
    from jointlimit import cli
    from jointlimit.experiments import setups

    monkeypatch.setattr(cli, "test_set", lambda *a, **k: pytest.fail("evaluated"))
    monkeypatch.setattr(setups, "build_setup", lambda *a, **k: pytest.fail("built"))
    m = str(models_dir() / "default_map.npz")
    argv = {
        "evaluate": ["evaluate", m],
        "poses": ["poses", str(poses_file), "--map", m],
        "plot": ["plot", m, "-o", str(tmp_path / "p.png")],
        "simulate": ["simulate", "--limiter", m],
    }[command]
    assert main([*argv, *extra]) == 2
    _one_line_error(capsys, f"{named}: not with --method")
    assert not (tmp_path / "p.png").exists()


def test_gym_wrapper_points_a_vector_env_to_wrapping_each_env():
    """A vector env was refused as 'not a gymnasium.Env' with no word of what to do."""
    gym = pytest.importorskip("gymnasium")
    from jointlimit import SwingCone
    from jointlimit.gym import JointLimitWrapper, WrapperError

    venv = gym.vector.SyncVectorEnv([lambda: gym.make("CartPole-v1")])
    with pytest.raises(WrapperError, match=r"vector env \(SyncVectorEnv\): wrap each"):
        JointLimitWrapper(venv, SwingCone(30.0))
    venv.close()


def test_a_boundary_checks_its_margin_patch_and_table_types():
    """Boundary(margin_deg='x' or None) ended in math's TypeError, a table of strings in
    NumPy's ValueError, and a bool margin or a patch of 'x' or 0 was kept as given."""
    from jointlimit.som import boundary as bnd

    rng = np.random.default_rng(0)
    x = rng.normal(size=(300, 4))
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    table = bnd.fit_boundary(x[:16], x, margin_deg=1.0).table
    for margin in ("x", None, True, float("inf"), -1.0):
        with pytest.raises(bnd.BoundaryError, match="margin_deg must be"):
            bnd.Boundary(table, margin_deg=margin)
    for patch in ("x", 0, 3.0, True):
        with pytest.raises(bnd.BoundaryError, match=r"patch must be an integer in \[4, "):
            bnd.Boundary(table, patch=patch)
    with pytest.raises(bnd.BoundaryError, match="boundary table must hold real numbers"):
        bnd.Boundary("abc")
    assert bnd.Boundary(table, margin_deg=np.float32(1.0), patch=np.int64(64)).patch == 64


def test_analytic_limits_refuse_bools_and_ints_past_the_floats():
    """SwingCone(10**400) and SwingTwistLimit((10**400, 10), ...) ended in float()'s
    OverflowError; SwingCone(True) and a swing of (True, 10) were read as 1 degree."""
    from jointlimit import SwingCone, SwingTwistLimit
    from jointlimit.geometry.quaternion import GeometryError
    from jointlimit.geometry.swingtwist import SwingTwistError

    for h in (10**400, True, np.True_):
        with pytest.raises(GeometryError, match="half_angle_deg must be in"):
            SwingCone(h)
    with pytest.raises(SwingTwistError, match="swing_deg must be finite"):
        SwingTwistLimit((10**400, 10), (-10, 10))
    with pytest.raises(SwingTwistError, match="twist_deg must be two numbers"):
        SwingTwistLimit((10, 10), (False, 10))
    assert SwingTwistLimit(np.array([30, 20]), (-10, 10)).swing_deg == (30.0, 20.0)
    assert SwingCone(np.float32(30.0)).half_angle_deg == 30.0


def test_output_spec_raises_the_projects_error():
    """OutputSpec refused an unknown method, weighting or variant, or a bad node count,
    with a plain ValueError."""
    from jointlimit.errors import Error
    from jointlimit.som.output import OutputSpec, OutputSpecError

    bad = (
        {"method": "median"},
        {"method": "average", "n_nodes": -1},
        {"method": "weighted", "weighting": "raw"},
        {"method": "geometric", "geometric": "affine"},
        {"method": "geometric", "n_nodes": 9},
    )
    for kwargs in bad:
        with pytest.raises(OutputSpecError) as info:
            OutputSpec(**kwargs)
        assert isinstance(info.value, Error) and isinstance(info.value, ValueError)


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        ({"cone": "x"}, "SOMTypeError", "cone must be a SwingCone"),
        ({"config": {"rows": 3}}, "SOMTypeError", "config must be a SOMConfig"),
        ({"threshold_quantile": 2}, "SOMError", "threshold_quantile must be a number"),
        ({"threshold_quantile": "1"}, "SOMError", "threshold_quantile must be a number"),
        ({"patch": "x"}, "SOMError", "patch must be an integer >= 4"),
        ({"margin_deg": 40}, "SOMError", r"margin_deg must be a number in \[0, 30\]"),
        ({"margin_deg": float("nan")}, "SOMError", "margin_deg must be finite"),
        ({"data_seed": -1}, "SOMError", "data_seed must be an integer >= 0"),
        (
            {"config": SOMConfig(rows=3, cols=3, seed=-1)},
            "SOMError",
            r"seed defaults to config.seed \(-1\), which must then be >= 0",
        ),
        ({"patterns": 5}, "SOMError", "patterns must be an integer >= 8"),
        ({"boundary_samples": "x"}, "SOMError", "boundary_samples must be an integer >= 64"),
        ({"boundary_samples": 10}, "SOMError", "boundary_samples must be an integer >= 64"),
        (
            {"patch": 200_000, "patterns": 300_000},
            "SOMError",
            "patch would hold 200000 samples .*more than the 100000",
        ),
        (
            {"patch": 64, "boundary_samples": 40_000_000},
            "SOMError",
            "scaled by 40000000 / 20.*more than the 100000",
        ),
    ],
)
def test_fit_cone_map_checks_its_arguments_before_training(kwargs, error, message, monkeypatch):
    """threshold_quantile=2 and margin_deg=40 were refused only after the training; a
    string cone or a dict config ended in AttributeError, a string patch or quantile in
    TypeError, a negative data seed (given, or the config's negative seed it defaults to) in
    NumPy's ValueError. A bad boundary_samples, and a
    boundary patch past MAX_PATCH (given, or scaled up by boundary_samples), were refused
    only after the training too (and the swings drawn before it)."""
    from jointlimit.som import fit, network

    monkeypatch.setattr(fit, "train", lambda *a, **k: pytest.fail("trained"))
    monkeypatch.setattr(fit, "training_swings", lambda *a, **k: pytest.fail("drew swings"))
    with pytest.raises(getattr(network, error), match=message):
        fit.fit_cone_map(**{"patterns": 20, **kwargs})


def test_datasets_and_evaluate_raise_the_projects_errors():
    """training_swings and test_set took a string cone (AttributeError) or seed (NumPy's
    TypeError), and evaluate raised plain TypeError/ValueError."""
    from jointlimit import SwingCone
    from jointlimit.som.datasets import DatasetError, test_set, training_swings
    from jointlimit.som.evaluate import EvaluationError, EvaluationTypeError, evaluate

    cone = SwingCone(30.0)
    for make in (training_swings, test_set):
        with pytest.raises(DatasetError, match="cone must be a SwingCone"):
            make("cone", 10)
        with pytest.raises(DatasetError, match="seed must be an integer >= 0"):
            make(cone, 10, seed="x")
        with pytest.raises(DatasetError, match="n must be a positive integer"):
            make(cone, 0)
    test = test_set(cone, 20)
    with pytest.raises(EvaluationTypeError, match="test must be"):
        evaluate(cone, "test")

    class Broken(SwingCone):
        def correct(self, q):
            return np.full(np.shape(q), np.nan)

    with pytest.raises(EvaluationError, match="non-finite or misshapen"):
        evaluate(Broken(30.0), test)


def test_quaternion_helpers_raise_geometry_errors():
    """rotate, from_axis_angle and swing_twist raised plain ValueErrors."""
    from jointlimit.geometry import quaternion as quat

    with pytest.raises(quat.GeometryError, match=r"v must have shape \(\.\.\., 3\)"):
        quat.rotate(quat.identity(), [1.0, 0.0])
    for axis, angle, message in (
        ([1.0, 0.0], 0.5, "axis must have shape"),
        ([np.nan, 0.0, 1.0], 0.5, "axis and angle must be finite"),
        ([0.0, 0.0, 0.0], 0.5, "axis must be non-zero"),
    ):
        with pytest.raises(quat.GeometryError, match=message):
            quat.from_axis_angle(axis, angle)
    with pytest.raises(quat.GeometryError, match="axis must be a unit 3-vector"):
        quat.swing_twist(quat.identity(), [0.0, 0.0, 2.0])


def test_hinge_chains_raise_geometry_errors():
    """HingeChain raised plain ValueErrors, and NumPy's for entries that are no numbers."""
    from jointlimit import HingeChain
    from jointlimit.geometry.quaternion import GeometryError

    eye = np.eye(3)
    for kwargs, message in (
        ({"axes": eye[:1]}, r"axes must have shape \(2, 3\) or \(3, 3\)"),
        ({"axes": "abc"}, "axes must hold real numbers"),
        ({"axes": np.zeros((2, 3))}, "axes must be finite non-zero 3-vectors"),
        ({"axes": eye[:2], "between": "x"}, "between must hold real numbers"),
        ({"axes": eye[:2], "lower": "ab", "upper": [1, 1]}, "lower must hold real numbers"),
        ({"axes": eye[:2], "lower": [1, 1], "upper": [0, 0]}, "lower <= upper"),
    ):
        with pytest.raises(GeometryError, match=message):
            HingeChain(**kwargs)


def test_train_from_refuses_more_nodes_than_training_frames(tmp_path, capsys, monkeypatch):
    """train --from 200 frames --grid 100 trained 10,000 nodes on 160 frames (minutes)."""
    from jointlimit.poses import learn

    rec = tmp_path / "q.npy"
    q = np.random.default_rng(0).normal(size=(200, 4))
    np.save(rec, q / np.linalg.norm(q, axis=1, keepdims=True))
    monkeypatch.setattr(learn, "fit_recorded_map", lambda *a, **k: pytest.fail("trained"))
    out = tmp_path / "m.npz"
    assert main(["train", "--from", str(rec), "--grid", "13", "-o", str(out)]) == 2
    _one_line_error(capsys, "--grid 13: 169 nodes for 160 training frames", "at most 12")
    assert not out.exists()


@pytest.fixture(scope="module")
def four_node_map(tmp_path_factory):
    path = tmp_path_factory.mktemp("tiny") / "g2.npz"
    args = ["train", "--patterns", "64", "--grid", "2", "--epochs", "20"]
    assert main([*args, "-o", str(path)]) == 0
    return path


def test_more_runner_ups_than_the_map_has_nodes(four_node_map, capsys):
    """evaluate --nodes 4 on a 2x2 map ended in a traceback from JAX's top_k (batches of
    2048 or more: smaller ones took every node in silence); --method all did too."""
    from jointlimit.som.limiter import LimiterError, SOMLimiter
    from jointlimit.som.output import OutputSpec, _smallest

    som = load_map(four_node_map)
    with pytest.raises(LimiterError, match="the map has only 4 nodes; give at most 3"):
        SOMLimiter(som, OutputSpec("weighted", 4), mode="target")
    lim = SOMLimiter(som, OutputSpec("weighted", 3), mode="target")
    x = np.tile([1.0, 0.0, 0.0, 0.0], (3000, 1))  # the JAX path
    assert np.allclose(lim.correct(x)[:5], lim.correct(x[:5]), atol=1e-6)
    jnp = pytest.importorskip("jax.numpy")
    d2 = np.random.default_rng(0).random((6, 4))
    assert np.array_equal(np.asarray(_smallest(jnp, jnp.asarray(d2), 9)), _smallest(np, d2, 9))
    m = str(four_node_map)
    assert main(["evaluate", m, "--method", "weighted", "--nodes", "4"]) == 2
    assert "give --nodes 3 or fewer" in capsys.readouterr().err
    assert main(["evaluate", m, "--method", "all", "--json"]) == 0
    import json

    rows = json.loads(capsys.readouterr().out)["results"]
    labels = {r["limiter"] for r in rows}
    assert {"cone", "discrete", "weighted-1", "weighted-2"} <= labels
    assert not any(name.endswith("-4") for name in labels)  # the set, less what needs 5


def test_ragged_quaternion_lists_get_one_geometry_error():
    from jointlimit import SwingCone
    from jointlimit.geometry.quaternion import GeometryError
    from jointlimit.geometry.swingtwist import SwingTwistLimit
    from jointlimit.som.limiter import SOMLimiter
    from jointlimit.som.maps import default_map_path

    rag = [[1.0, 0.0, 0.0, 0.0], [1.0, 0.0]]
    for lim in (
        SwingCone(45.0),
        SwingTwistLimit((30.0, 40.0), (-10.0, 10.0)),
        SOMLimiter(load_map(default_map_path())),
    ):
        for f in ("correct", "is_valid", "violation"):
            with pytest.raises(GeometryError, match="must be an array of numbers"):
                getattr(lim, f)(rag)


@pytest.mark.filterwarnings("default")  # as a shell runs the command (the suite errs)
def test_a_library_warning_is_one_line_of_the_command(tmp_path, capsys):
    """MuJoCo's compiler warned through Python's warnings: two lines naming a source file
    of the package before the command's own error."""
    xml = tmp_path / "parallel.xml"
    xml.write_text(
        '<mujoco><worldbody><body name="t" pos="0 0 1"><geom type="box" size=".1 .1 .1"/>'
        '<body name="u" pos=".2 0 0"><joint name="a" axis="1 0 0" range="-1 1"/>'
        '<joint name="b" axis="1 0 0" range="-1 1"/><geom type="capsule" '
        'fromto="0 0 0 0 0 -.3" size=".03"/></body></body></worldbody>'
        '<actuator><motor joint="a"/><motor joint="b"/></actuator></mujoco>'
    )
    rc = main(["simulate", "--model", str(xml), "--joints", "a+b", "--steps", "10"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1].startswith("jointlimit simulate: error: ")
    assert err and all(line.startswith("jointlimit simulate: ") for line in err)
    assert any("warning: Inertia matrix is too close to singular" in line for line in err)


def test_evaluate_and_assess_refuse_a_limiter_class():
    from jointlimit import SwingCone
    from jointlimit.poses.assess import assess
    from jointlimit.som.datasets import test_set
    from jointlimit.som.evaluate import EvaluationTypeError, evaluate

    with pytest.raises(EvaluationTypeError, match="got the class SwingCone"):
        evaluate(SwingCone, test_set(SwingCone(45.0), 20))
    with pytest.raises(TypeError, match="got the class SwingCone"):
        assess(SwingCone, np.tile([1.0, 0.0, 0.0, 0.0], (3, 1)))


def test_an_error_quoting_huge_input_is_cut_to_one_readable_line(tmp_path, capsys):
    """A 12 MB CSV header came back whole in the error line (8 MB); a field over the csv
    module's own limit got a message that contradicted itself (131072 and 4096)."""
    from jointlimit.cli import MAX_LINE

    wide = tmp_path / "wide.csv"
    wide.write_text("t," + ",".join(f"c{i}" for i in range(100_000)) + "\n0,1\n")
    assert main(["poses", str(wide), "--cone", "45"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("jointlimit poses: error: ")
    assert len(err[0]) < MAX_LINE + 100 and err[0].endswith("more characters)")
    long = tmp_path / "long.csv"
    long.write_text("t," + "x" * 200_000 + "\n0,1\n")
    assert main(["poses", str(long), "--cone", "45"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith("line 1: a field of more than 4096 characters, over the 4096 limit")


def test_compare_refuses_a_name_given_twice(tmp_path, capsys):
    """--limiters cone,cone ran every run twice and reported the copies as 2 seeds."""
    from jointlimit.errors import ExperimentError
    from jointlimit.experiments.compare import compare

    for opt, names in (("--limiters", "cone,cone"), ("--scenarios", "held_push,held_push")):
        assert main(["compare", opt, names, "--seeds", "1", "--out", str(tmp_path / "c")]) == 2
        assert "named twice" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()
    with pytest.raises(ExperimentError, match="limiter 'cone' named twice"):
        compare(tmp_path / "d", limiters=["cone", "none", "cone"], seeds=1)


def test_a_rerun_without_its_picture_removes_the_old_one(tmp_path, capsys):
    """A rendered run's worst_poses.png stayed beside a --no-render rerun's tables."""
    out = tmp_path / "c"
    out.mkdir()
    (out / "worst_poses.png").write_bytes(b"an earlier run's")
    (out / "notes.txt").write_text("the user's")
    args = ["compare", "--seeds", "1", "--steps", "20", "--limiters", "cone", "--scenarios"]
    assert main([*args, "held_push", "--no-render", "--out", str(out)]) == 0
    capsys.readouterr()
    assert not (out / "worst_poses.png").exists() and (out / "summary.csv").is_file()
    assert (out / "notes.txt").read_text() == "the user's"


def test_retire_output_commits_with_its_set(tmp_path):
    from jointlimit.files import atomic_output, output_set, retire_output

    old, kept = tmp_path / "old.png", tmp_path / "dir.png"
    old.write_text("x")
    kept.mkdir()
    with pytest.raises(RuntimeError), output_set():
        retire_output(old)
        raise RuntimeError("the run failed")
    assert old.exists()  # nothing changes on a failed run
    with output_set():
        with atomic_output(tmp_path / "new.csv", "w") as f:
            f.write("a\n")
        retire_output(old)
        retire_output(kept)
        assert old.exists()  # until the set commits
    assert not old.exists() and kept.is_dir() and (tmp_path / "new.csv").is_file()
    old.write_text("y")
    retire_output(old)  # outside a set: at once
    assert not old.exists()


def test_reproduce_from_points_refuses_what_no_run_writes(tmp_path, capsys):
    """nan, inf, 1e400 and negative MSEs went into the tables (claim (1) 'held' with
    inf), and a point given twice counted twice."""
    head = "sweep,x,series,seed,mse,mse_raw,apex_deg\n"
    good = "nodes,0,discrete,0,0.00125,0.00125,\n"
    cases = {
        "inf": (head + "nodes,0,discrete,0,inf,0.00125,\n", "mse must be a number from 0"),
        "nan": (head + "nodes,0,discrete,0,0.00125,nan,\n", "mse_raw must be a number from 0"),
        "neg": (head + "nodes,0,discrete,0,-1,0.00125,\n", "mse must be a number from 0"),
        "dup": (head + good + good, "line 3: the point (nodes, x 0, discrete, seed 0) is also"),
    }
    for name, (text, message) in cases.items():
        path = tmp_path / f"{name}.csv"
        path.write_text(text)
        assert main(["reproduce", "--from-points", str(path), "--out", str(tmp_path / name)]) == 2
        err = capsys.readouterr().err
        assert message in err and str(path) in err


def test_library_refusals_found_by_a_second_hostile_run(tmp_path):
    import mujoco

    from jointlimit import JointLimits, SwingCone
    from jointlimit.geometry.quaternion import GeometryError
    from jointlimit.geometry.swingtwist import fit_swingtwist
    from jointlimit.runtime.attach import LimitsSetupError, StateArrayError
    from jointlimit.som.limiter import SOMLimiter
    from jointlimit.som.maps import default_map_path
    from jointlimit.som.network import MAX_EPOCHS, SOMConfig, SOMError, SOMTypeError
    from jointlimit.som.output import OutputSpec

    arm = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
    raw = SOMLimiter(load_map(default_map_path()), OutputSpec("average", 8, normalize=False))
    with pytest.raises(LimitsSetupError, match="normalize=False"):  # wrote |q| = 0.998
        JointLimits(arm, raw, engine="python")
    limits = JointLimits(arm, SwingCone(45.0, twist="free"))
    state = np.zeros((3, arm.nq + arm.nv))
    state[:, 0] = 1.0
    with pytest.raises(StateArrayError, match="qpos and qvel share memory"):
        limits.apply_batch(state[:, : arm.nq], state[:, : arm.nv])
    # the two halves of one array are separate memory: accepted
    limits.apply_batch(state[:, : arm.nq], state[:, arm.nq :])
    with pytest.raises(SOMError, match="seed must fit in 64 bits"):
        SOMConfig(seed=2**70)  # an OverflowError once the training began
    with pytest.raises(SOMError, match=f"epochs must be at most {MAX_EPOCHS}"):
        SOMConfig(epochs=10**12)
    with pytest.raises(SOMTypeError, match="som must be a jointlimit.som.network.SOM"):
        save_map("x", tmp_path / "y.npz")
    q = np.tile([1.0, 0.0, 0.0, 0.0], (10, 1))
    for floor in (-1.0, 400.0, float("nan"), "1"):
        with pytest.raises(GeometryError, match="twist_floor_deg must be"):
            fit_swingtwist(q, twist_floor_deg=floor)


def test_a_run_that_ends_early_leaves_no_empty_folder(tmp_path):
    """A Ctrl-C (or an error) before the outputs were committed left the --out folders
    the run had made, empty (5 times in 12 interrupted compares)."""
    from jointlimit.files import OutputError, atomic_output, output_set, remove_pending

    deep = tmp_path / "a" / "b" / "out.csv"
    with pytest.raises(RuntimeError), output_set():
        with atomic_output(deep, "w") as f:
            f.write("x\n")
        raise RuntimeError("the run failed")
    assert not (tmp_path / "a").exists()
    # a signal lands in the run: its handler removes what is pending, then the process
    # ends (here the set goes on to commit, and finds its files gone)
    with pytest.raises(OutputError, match="renaming failed"), output_set():
        with atomic_output(deep, "w") as f:
            f.write("x\n")
        assert deep.parent.is_dir()
        assert remove_pending() == 1 and not (tmp_path / "a").exists()
    keep = tmp_path / "mine"
    keep.mkdir()  # a folder the user made stays, as do committed outputs' folders
    with output_set():
        with atomic_output(keep / "out.csv", "w") as f:
            f.write("x\n")
        with atomic_output(tmp_path / "c" / "out.csv", "w") as f:
            f.write("x\n")
    remove_pending()
    assert (keep / "out.csv").is_file() and (tmp_path / "c" / "out.csv").is_file()
    assert keep.is_dir()


def test_viewer_without_a_display_is_refused_before_the_run(monkeypatch, capsys):
    """simulate --viewer with no DISPLAY ran and printed the whole simulation first."""
    import sys

    if not sys.platform.startswith("linux"):
        pytest.skip("the display check is Linux's (DISPLAY)")
    monkeypatch.delenv("DISPLAY", raising=False)
    assert main(["simulate", "--steps", "50", "--viewer"]) == 2
    out = capsys.readouterr()
    assert out.out == "" and "--viewer needs a display" in out.err


def test_viewer_without_a_loadable_glfw_is_one_line_before_the_run(monkeypatch, capsys):
    """Where the GLFW library cannot load (pyglfw raises ImportError), the run went on
    and MuJoCo's viewer ended it with a traceback (status 1)."""
    import sys

    if not sys.platform.startswith("linux"):
        pytest.skip("the display check is Linux's (DISPLAY)")
    monkeypatch.setenv("DISPLAY", ":987654")
    monkeypatch.setitem(sys.modules, "glfw", None)  # import glfw raises ImportError
    assert main(["simulate", "--steps", "50", "--viewer"]) == 2
    out = capsys.readouterr()
    assert out.out == "" and out.err.count("\n") == 1
    assert "--viewer needs the GLFW library, which could not load" in out.err


def test_viewer_on_a_display_that_cannot_be_opened_is_one_line(monkeypatch, capsys, tmp_path):
    """With DISPLAY set to a display no X server serves, MuJoCo's viewer ended the process
    itself (status 1, GLFW's warning and MuJoCo's error on stderr, a MUJOCO_LOG.TXT in the
    working folder); now one line and status 2, before the run."""
    import sys

    if not sys.platform.startswith("linux"):
        pytest.skip("the display check is Linux's (DISPLAY)")
    pytest.importorskip("glfw")
    monkeypatch.setenv("DISPLAY", ":987654")  # no server there
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.chdir(tmp_path)
    assert main(["simulate", "--steps", "50", "--viewer"]) == 2
    out = capsys.readouterr()
    assert out.out == ""
    lines = out.err.strip().splitlines()
    assert len(lines) == 1
    assert "--viewer could not open a window on the display ':987654'" in lines[0]
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------ faults a third hostile run found


def test_an_output_that_is_an_input_is_refused(tmp_path, capsys, poses_file):
    """``--out``/``-o`` naming the command's own input replaced what it read (a
    recording with the poses report, a qpos log with the map, a map with its PNG)."""
    import shutil

    csv = tmp_path / "same" / "poses.csv"
    csv.parent.mkdir()
    q = np.load(poses_file)[:50]
    rows = [f"{i * 0.01},sh,{w},{x},{y},{z}" for i, (w, x, y, z) in enumerate(q)]
    csv.write_text("time,joint,w,x,y,z\n" + "\n".join(rows) + "\n")
    before = csv.read_bytes()
    assert main(["poses", str(csv), "--cone", "45", "--out", str(csv.parent)]) == 2
    _one_line_error(capsys, str(csv), "an input of this command")
    assert csv.read_bytes() == before
    assert sorted(p.name for p in csv.parent.iterdir()) == ["poses.csv"]  # no half set
    assert main(["simulate", "--steps", "200", "--log", str(tmp_path / "log.npz")]) == 0
    capsys.readouterr()
    rec = tmp_path / "log.npz"  # a qpos log, trained from, then the map's name
    kept = rec.read_bytes()
    argv = ["train", "--from", str(rec), "--epochs", "5", "--grid", "3", "-o", str(rec)]
    assert main(argv) == 2
    _one_line_error(capsys, "an input of this command")
    assert rec.read_bytes() == kept
    m = tmp_path / "m.npz"
    assert main(["train", "--grid", "3", "--epochs", "3", "--patterns", "50", "-o", str(m)]) == 0
    capsys.readouterr()
    png = tmp_path / "m.png"
    shutil.copy(m, png)
    assert main(["plot", str(png), "-o", str(png)]) == 2  # read as a map, then replaced
    _one_line_error(capsys, "an input of this command")
    assert png.read_bytes() == m.read_bytes()
    link = tmp_path / "link.png"
    link.symlink_to(m)
    assert main(["plot", str(m), "-o", str(link)]) == 2  # the same file by another name
    _one_line_error(capsys, "an input of this command")
    hard = tmp_path / "hard.png"
    hard.hardlink_to(m)
    assert main(["plot", str(m), "-o", str(hard)]) == 2
    _one_line_error(capsys, "an input of this command", f"read as {m}")
    # the library has no such rule: a map may be loaded and saved over
    save_map(load_map(m), m)


def test_an_output_through_a_missing_folder_and_back_is_refused(tmp_path, capsys, poses_file):
    """``new/../FILE`` named an input past the input check (the system cannot look it
    up before ``new`` exists), so the input was replaced and ``new`` left behind."""
    m = tmp_path / "m.npz"
    assert main(["train", "--grid", "3", "--epochs", "3", "--patterns", "50", "-o", str(m)]) == 0
    capsys.readouterr()
    kept = m.read_bytes()
    back = str(tmp_path / "new" / ".." / "m.npz")
    assert main(["simulate", "--limiter", str(m), "--steps", "20", "--log", back]) == 2
    _one_line_error(capsys, "'..' after", "new, a folder that does not exist")
    assert main(["plot", str(m), "-o", str(tmp_path / "a" / "b" / ".." / "m.png")]) == 2
    _one_line_error(capsys, "'..' after")
    out = str(tmp_path / "n2" / ".." / "rep")
    assert main(["poses", str(poses_file), "--cone", "45", "--out", out]) == 2
    _one_line_error(capsys, "'..' after")
    assert m.read_bytes() == kept
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.npz", "p.npy"]  # no folder made
    # '..' through folders that exist is the system's to resolve, as before
    (tmp_path / "real").mkdir()
    ok = tmp_path / "real" / ".." / "m2.png"
    assert main(["plot", str(m), "-o", str(ok)]) == 0
    assert (tmp_path / "m2.png").is_file()


def test_plot_draws_the_recording_the_map_was_learned_from(
    tmp_path, capsys, poses_file, monkeypatch
):
    """The recording a map names is a path as given to train: from another folder it
    named another file, which plot drew without a word."""
    import shutil

    (tmp_path / "a" / "rec").mkdir(parents=True)
    (tmp_path / "b" / "rec").mkdir(parents=True)
    shutil.copy(poses_file, tmp_path / "a" / "rec" / "r.npy")
    monkeypatch.chdir(tmp_path / "a")
    assert (
        main(["train", "--from", "rec/r.npy", "--epochs", "20", "--grid", "4", "-o", "m.npz"]) == 0
    )
    assert load_map("m.npz").source["file_sha256"]
    assert main(["plot", "m.npz", "-o", "ok.png"]) == 0
    capsys.readouterr()
    other = np.load(poses_file)[::-1].copy()
    np.save(tmp_path / "b" / "rec" / "r.npy", other)
    monkeypatch.chdir(tmp_path / "b")
    assert main(["plot", "../a/m.npz", "-o", "x.png"]) == 2
    _one_line_error(capsys, "rec/r.npy no longer holds the frames", "--data")
    assert not (tmp_path / "b" / "x.png").exists()
    assert main(["plot", "../a/m.npz", "-o", "x.png", "--data", "rec/r.npy"]) == 0  # asked for
    capsys.readouterr()
    monkeypatch.chdir(tmp_path)
    assert main(["plot", "a/m.npz", "-o", "y.png"]) == 2
    _one_line_error(capsys, "the recording it was learned from, rec/r.npy, is not there")


def test_reproduce_from_points_refuses_names_no_run_writes(tmp_path, capsys):
    """A sweep or series no run writes was taken in, and claims with no data at all were
    reported as failing."""
    from jointlimit.experiments.reproduce import SERIES, from_points

    head = "sweep,x,series,seed,mse,mse_raw,apex_deg\n"
    for text, message in (
        (head + "bogus,0,discrete,0,0.1,0.1,\n", "line 2: no sweep 'bogus'"),
        (head + "nodes,0,bogus,0,0.1,0.1,\n", "line 2: no series 'bogus' in the nodes sweep"),
        (head + "grid,5,average,0,0.1,0.1,\n", "no series 'average' in the grid sweep"),
    ):
        path = tmp_path / "p.csv"
        path.write_text(text)
        assert main(["reproduce", "--from-points", str(path), "--out", str(tmp_path / "r")]) == 2
        _one_line_error(capsys, message, str(path))
    # a file with one sweep decides only the claims that sweep feeds
    rows = [f"patterns,{n},discrete,0,{0.01 + 1e-4 * k},0.01," for k, n in enumerate((50, 100))]
    path = tmp_path / "patterns.csv"
    path.write_text(head + "\n".join(rows) + "\n")
    claims = from_points(path)["claims"]
    assert [c["holds"] for c in claims[:3]] == [None, None, None]  # nodes: none given
    assert claims[4]["holds"] is not None  # (5): the patterns sweep
    assert set(SERIES) == {"nodes", "range", "patterns", "batch", "grid"}
    assert main(["reproduce", "--from-points", str(path), "--out", str(tmp_path / "r2")]) == 0
    out = capsys.readouterr().out
    assert "no data (1)" in out
    assert "| no data |" in (tmp_path / "r2" / "reproduction.md").read_text()


def test_recording_times_and_lines_in_messages(tmp_path, capsys):
    """Times near 1e308 reached matplotlib (a traceback from its ticker); a CSV's
    quaternion errors named the joint's row, not the file's line."""
    from jointlimit.poses.recordings import MAX_TIME_S, load_poses
    from jointlimit.poses.series import CSVFileError

    far = tmp_path / "far.csv"
    far.write_text("time,joint,w,x,y,z\n0,sh,1,0,0,0\n1.7e308,sh,0.5,0.5,0.5,0.5\n")
    assert main(["poses", str(far), "--cone", "45", "--out", str(tmp_path / "o")]) == 2
    _one_line_error(capsys, "line 3: time 1.7e+308 s is beyond")
    assert not (tmp_path / "o").exists()
    stamp = tmp_path / "stamp.csv"  # Unix time stamps are a clock
    stamp.write_text("time,joint,w,x,y,z\n1.7e9,sh,1,0,0,0\n1.7e9,sh,1,0,0,0\n")
    assert load_poses(stamp).times[0] == 1.7e9 < MAX_TIME_S
    two = "time,joint,w,x,y,z\n0,a,1,0,0,0\n0,b,1,0,0,0\n1,a,1,0,0,0\n1,b,{},0,0,0\n"
    for value, message in (("nan", "non-finite quaternion at line 5"), ("2", "line 5: quaternion")):
        path = tmp_path / f"two_{value}.csv"
        path.write_text(two.format(value))
        with pytest.raises(CSVFileError, match=message):
            load_poses(path, "b")


def test_library_readers_and_writers_raise_the_projects_errors(tmp_path):
    """load_map, save_map, load_poses, assess and fit_swingtwist raised TypeError,
    OSError or ValueError of Python's own on odd arguments, and load_map said 'no such
    map file' of a folder, a FIFO or a loop of links."""
    import os

    import jointlimit as jl
    from jointlimit.poses.assess import AssessTypeError, assess
    from jointlimit.poses.recordings import load_poses
    from jointlimit.poses.series import PoseFileError

    som = load_map(models_dir() / "default_map.npz")
    os.mkfifo(tmp_path / "fifo.npz")
    (tmp_path / "dir.npz").mkdir()
    (tmp_path / "loop.npz").symlink_to(tmp_path / "loop.npz")
    for arg, message in (
        (123, "must be named by a str or os.PathLike; got int"),
        (None, "got NoneType"),
        ("x" * 300 + ".npz", "cannot read the map file"),
        (tmp_path / "dir.npz", "is a folder, not a map file"),
        (tmp_path / "fifo.npz", "is a FIFO, not a map file"),
        (tmp_path / "loop.npz", "cannot read the map file"),
        ("/dev/zero", "is a character device, not a map file"),
    ):
        with pytest.raises(MapFileError, match=message):
            load_map(arg)
    assert load_map(os.fsencode(models_dir() / "default_map.npz")).rows == som.rows  # bytes
    for arg, message in ((None, "got NoneType"), (123, "got int"), ("a\0b.npz", "NUL")):
        with pytest.raises(MapFileError, match=message):
            save_map(som, arg)
    assert list(tmp_path.glob("a*")) == []
    for arg in (None, 123):
        with pytest.raises(PoseFileError, match="the pose file must be named"):
            load_poses(arg)
    with pytest.raises(PoseFileError, match="is a folder, not a pose file"):
        load_poses(tmp_path)
    q = np.array([[1.0, 0.0, 0.0, 0.0]])
    with pytest.raises(AssessTypeError, match="limiter must implement"):
        assess(None, q)
    assert issubclass(AssessTypeError, TypeError) and issubclass(AssessTypeError, jl.Error)
    for bad in ("a", float("nan"), True):
        with pytest.raises(jl.Error, match="coverage must be a number in"):
            jl.fit_swingtwist(q, coverage=bad)


def test_evaluate_names_a_map_without_a_cone(tmp_path, capsys, poses_file):
    out = tmp_path / "rec.npz"
    argv = ["train", "--from", str(poses_file), "--epochs", "20", "--grid", "4", "-o", str(out)]
    assert main(argv) == 0
    capsys.readouterr()
    assert main(["evaluate", str(out)]) == 2
    _one_line_error(capsys, f"{out}: the map does not describe its cone")


# ------------------------------------------------ faults a fourth hostile run found


def _ball(name: str, x: float) -> str:
    return (
        f'<body pos="{x} 0 1"><joint name="{name}" type="ball"/><geom type="capsule" '
        'fromto="0 0 0 0 0 -0.3" size="0.03" mass="1"/><body pos="0 0 -0.3"><geom '
        'size="0.03" mass="0.5"/></body></body>'
    )


def test_joint_names_that_look_like_syntax_are_joints():
    """A ball joint named 'shoulders' or 'a+b' broke the default 'all' (reparsed as a
    group), and one named 'c,d' could not be selected at all."""
    import mujoco

    import jointlimit as jl
    from jointlimit.runtime.attach import JointLimits

    names = ["a+b", "c,d", "sp ace", "shoulders", "all"]
    xml = "<mujoco><worldbody>" + "".join(_ball(n, i) for i, n in enumerate(names))
    model = mujoco.MjModel.from_xml_string(xml + "</worldbody></mujoco>")
    assert JointLimits(model, jl.SwingCone(45.0)).joint_names == names
    for one in ("c,d", "a+b", "shoulders"):
        assert JointLimits(model, jl.SwingCone(45.0), joints=one).joint_names == [one]
    assert JointLimits(model, jl.SwingCone(45.0), joints=["c,d", "a+b"]).joint_names == [
        "c,d",
        "a+b",
    ]
    with pytest.raises(jl.Error, match="unknown joint 'c'"):  # not a name: split on commas
        JointLimits(model, jl.SwingCone(45.0), joints="c, a+b")


def test_files_the_model_loads_are_inputs_too(tmp_path, capsys):
    """A texture the MJCF model loads was written over by compare --out and simulate
    --render (the guard knew only the MJCF file)."""
    from jointlimit.experiments.setups import _model_files, load_spec

    out = tmp_path / "out"
    out.mkdir()
    tex = out / "metrics.png"
    tex.write_bytes(_png(4, 4))
    (tmp_path / "part.xml").write_text(
        "<mujoco><worldbody>" + _ball("b", 0.0) + "</worldbody></mujoco>"
    )
    model = tmp_path / "m.xml"
    model.write_text(
        '<mujoco><asset><texture name="t" type="2d" file="out/metrics.png"/>'
        '<material name="m" texture="t"/></asset><worldbody><geom type="plane" '
        'size="1 1 0.1" material="m"/></worldbody><include file="part.xml"/></mujoco>'
    )
    files = _model_files(load_spec(model), model)
    assert files == [model, tmp_path / "part.xml", tmp_path / "out" / "metrics.png"]
    before = tex.read_bytes()
    argv = ["compare", "--model", str(model), "--seeds", "1", "--steps", "50", "--out", str(out)]
    assert main([*argv, "--scenarios", "random_swings", "--limiters", "none", "--no-render"]) == 2
    _one_line_error(capsys, "metrics.png: an input of this command")
    assert tex.read_bytes() == before and sorted(p.name for p in out.iterdir()) == ["metrics.png"]


def _png(w: int, h: int) -> bytes:
    import io

    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    plt.imsave(buf, np.zeros((h, w, 3)), format="png")
    return buf.getvalue()


def test_output_sets_into_one_folder_commit_one_after_the_other(tmp_path):
    """Two commands committing into one --out at once could leave a folder mixing both
    runs' files; a set's commit holds a lock on its folders."""
    import subprocess
    import sys

    from jointlimit import files

    probe = (
        "import fcntl, os, sys\n"
        "fd = os.open(sys.argv[1], os.O_RDONLY)\n"
        "try:\n    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)\nexcept BlockingIOError:\n"
        "    print('held')\nelse:\n    print('free')\n"
    )

    def other_process_sees() -> str:
        run = subprocess.run([sys.executable, "-c", probe, str(tmp_path)], capture_output=True)
        return run.stdout.decode().strip()

    seen = []
    real = files.os.replace

    def replace(a, b):
        seen.append(other_process_sees())
        real(a, b)

    import unittest.mock

    with unittest.mock.patch.object(files.os, "replace", replace), files.output_set():
        for name in ("a.txt", "b.txt"):
            with files.atomic_output(tmp_path / name, "w") as f:
                f.write(name)
    assert seen == ["held", "held"]
    assert other_process_sees() == "free"
    assert (tmp_path / "b.txt").read_text() == "b.txt"


# ------------------------------------------------ faults a numeric property run found


def test_free_twist_is_refused_for_a_map_whose_nodes_carry_twist():
    """A shoulder map (learned twist and all) with twist='free' corrected 610 of 1016
    random poses to orientations its own is_valid refused, by up to 19°; simulate
    --limiter models/shoulder_right.npz built it so."""
    import jointlimit as jl
    from jointlimit.experiments.setups import build_setup
    from jointlimit.som.limiter import LimiterError, max_node_twist_deg

    som = load_map(models_dir() / "shoulder_right.npz")
    with pytest.raises(LimiterError, match="nodes carry up to 82.0° of twist"):
        jl.SOMLimiter(som, mode="bisect", twist="free")
    default = load_map(models_dir() / "default_map.npz")
    assert max_node_twist_deg(default.weights, (0.0, 0.0, 1.0)) == 0.0
    jl.SOMLimiter(default, twist="free")  # pure swings: fine
    rng = np.random.default_rng(0)
    q = rng.normal(size=(400, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    zero = jl.SOMLimiter(som, mode="bisect", twist="zero")
    assert zero.is_valid(zero.correct(q)).all()
    setup = build_setup("som_geometric", models_dir() / "arm.xml", som=som)
    assert setup.limits.joints[0].limiter.twist == "zero"  # chosen for such a map
    with pytest.raises(LimiterError, match="use twist='zero'"):
        build_setup("som_geometric", models_dir() / "arm.xml", som=som, twist="free")


def test_python_engine_batches_stay_in_float64_at_any_size():
    """At 2048 rows and more a map's correct took its float32 JAX path, so the Python
    engine's apply_batch left a threshold-judged map's joints up to 1e-5 from the
    compiled engine's (and a row's answer depended on the batch it came in)."""
    import mujoco

    import jointlimit as jl
    from jointlimit.runtime.attach import JointLimits

    model = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
    lim = jl.SOMLimiter(load_map(models_dir() / "default_map.npz"), mode="bisect", boundary=False)
    rng = np.random.default_rng(1)
    n = 2500
    qpos = np.tile(model.qpos0, (n, 1))
    q = rng.normal(size=(n, 4))
    qpos[:, 0:4] = q / np.linalg.norm(q, axis=1, keepdims=True)
    qvel = rng.normal(size=(n, model.nv))
    out = {}
    for engine in ("python", "numba"):
        p, v = qpos.copy(), qvel.copy()
        JointLimits(model, lim, engine=engine).apply_batch(p, v)
        out[engine] = (p, v)
    assert np.abs(out["python"][0] - out["numba"][0]).max() <= 1e-12
    assert np.abs(out["python"][1] - out["numba"][1]).max() <= 1e-12


@pytest.mark.parametrize("mode", ["bisect", "threshold"])
def test_an_answer_past_every_nodes_threshold_ends_at_the_winner(mode):
    """A threshold-judged map with an averaging output corrected some poses to the
    average of nodes on a curved rim, past the threshold of every node: not valid by
    its own is_valid (13 of 1994 random poses, average of 3 nodes)."""
    import mujoco

    import jointlimit as jl
    from jointlimit.runtime.attach import JointLimits

    som = load_map(models_dir() / "default_map.npz")
    lim = jl.SOMLimiter(som, jl.OutputSpec("average", n_nodes=3), mode=mode, boundary=False)
    q = np.array([-0.2865666043373554, -0.6585674342860005, -0.570060567868455, 0.398998076108152])
    assert lim.is_valid(lim.correct(q))
    rng = np.random.default_rng(7)
    many = rng.normal(size=(1500, 4))
    many /= np.linalg.norm(many, axis=1, keepdims=True)
    fixed = lim.correct(many, backend="numpy")
    assert lim.is_valid(fixed).all()
    one = np.array([lim.correct(r) for r in many[:200]])  # the scalar path: the same
    np.testing.assert_allclose(one, fixed[:200], atol=1e-15)
    model = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
    out = {}
    for engine in ("python", "numba"):
        limits = JointLimits(model, lim, engine=engine)
        d = mujoco.MjData(model)
        rows = []
        for r in many[:300]:
            d.qpos[0:4] = r
            limits.apply(d)
            rows.append(d.qpos[0:4].copy())
        out[engine] = np.array(rows)
    np.testing.assert_array_equal(out["python"], out["numba"])


# ------------------------------------------------ faults a sixth hostile run found


def test_assist_refuses_what_it_cannot_judge(tmp_path, capsys):
    """A limb of one body (its deepest body on the joint) gave every limiter zeros, read
    as 'never outside'; a map with no cone was judged against a 45° one; a hinge-only
    model was pointed at an option assist does not have."""
    one = tmp_path / "one.xml"
    one.write_text(
        '<mujoco><worldbody><body name="a"><joint name="b" type="ball"/><geom '
        'type="capsule" size="0.03" fromto="0 0 0 0 0 -0.3"/></body></worldbody></mujoco>'
    )
    argv = ["--no-render", "--steps", "300", "--seeds", "1"]
    # its deepest body's origin sits on the joint: the spring pulls its centre of mass
    assert main(["assist", "--model", str(one), "--out", str(tmp_path / "a"), *argv]) == 0
    capsys.readouterr()
    import json

    rows = json.loads((tmp_path / "a" / "summary.json").read_text())
    rows = rows["rows"] if isinstance(rows, dict) else rows
    free = next(r for r in rows if r["limiter"] == "none")
    assert free["violation_deg_max"] > 10.0 and free["outside_fraction"] > 0.2  # it moved
    point = tmp_path / "point.xml"  # no mass away from the joint at all
    point.write_text(
        '<mujoco><worldbody><body name="a"><joint name="b" type="ball"/><geom '
        'type="sphere" size="0.03"/></body></worldbody></mujoco>'
    )
    assert main(["assist", "--model", str(point), "--out", str(tmp_path / "p"), *argv]) == 2
    # the model named; no advice to leave out the one scenario assist runs (it has no
    # --scenarios), which compare and simulate give
    err = _one_line_error(capsys, f"{point}: assistive_dressing: joint 'b' moves no mass")
    assert "--scenario" not in err
    assert not (tmp_path / "p").exists()
    for command, advice in (
        (
            ["compare", "--scenarios", "assistive_dressing", "--out", str(tmp_path / "c")],
            "--scenarios)",
        ),
        (["simulate", "--scenario", "assistive_dressing"], "or run another --scenario"),
    ):
        assert main([*command, "--model", str(point), "--steps", "300"]) == 2
        assert _one_line_error(capsys, str(point)).rstrip().endswith(advice)
    shoulder = models_dir() / "shoulder_right.npz"
    for command in ("assist", "compare"):
        out = str(tmp_path / command)
        assert main([command, "--map", str(shoulder), "--out", out, *argv]) == 2
        _one_line_error(capsys, "the map describes no swing cone")
    # simulate too measures against a cone: it needs one given for such a map
    assert main(["simulate", "--limiter", str(shoulder), "--steps", "5"]) == 2
    _one_line_error(capsys, "the map describes no swing cone", "--half-angle")
    hinges = tmp_path / "hinges.xml"
    hinges.write_text(
        '<mujoco><worldbody><body name="a"><joint name="h1" type="hinge" axis="1 0 0"/>'
        '<joint name="h2" type="hinge" axis="0 1 0"/><geom type="capsule" size="0.03" '
        'fromto="0 0 0 0 0 -0.3"/><body name="c" pos="0 0 -0.3"><geom size="0.03"/>'
        "</body></body></worldbody></mujoco>"
    )
    assert main(["assist", "--model", str(hinges), "--out", str(tmp_path / "h"), *argv]) == 2
    err = _one_line_error(capsys, "assist limits the model's ball joints", "HINGE+HINGE")
    assert "joints=[" not in err


@pytest.mark.parametrize("dt", ["1e-170", "1e-300"])
def test_a_tiny_timestep_runs_instead_of_dividing_by_zero(tmp_path, capsys, dt):
    """The drives' bounds divided by ``kp dt^2``, which a timestep under about 1e-162 s
    takes to 0 (ZeroDivisionError), and random_swings cast its switch steps past int64
    before clipping them."""
    model = tmp_path / "tiny.xml"
    model.write_text(
        f'<mujoco><option timestep="{dt}"/><worldbody>{_ball("b", 0.0)}</worldbody></mujoco>'
    )
    argv = ["--model", str(model), "--steps", "40"]
    assert main(["simulate", *argv, "--limiter", "cone", "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert all(math.isfinite(v) for v in got.values() if isinstance(v, float))
    out = tmp_path / "c"
    assert main(["compare", *argv, "--seeds", "1", "--no-render", "--out", str(out)]) == 0
    capsys.readouterr()
    rows = json.loads((out / "summary.json").read_text())
    rows = rows["rows"] if isinstance(rows, dict) else rows
    assert {r["scenario"] for r in rows} >= {"random_swings", "assistive_dressing"}
    assert all(math.isfinite(r[k]) for r in rows for k in ("violation_deg_max", "outside_fraction"))


def test_a_mujoco_gl_that_mujoco_refuses_is_one_line(tmp_path, monkeypatch):
    """``import mujoco`` raises RuntimeError for a MUJOCO_GL it does not know, wherever
    a command first imports it (simulate and compare without --render too): a
    traceback and status 1. A fresh process, since MuJoCo reads it when imported."""
    import subprocess
    import sys

    from jointlimit.cli import _gl_hint

    env = dict(os.environ, MUJOCO_GL="bogus")
    argv = [sys.executable, "-m", "jointlimit", "simulate", "--steps", "5", "--json"]
    run = subprocess.run(argv, env=env, cwd=tmp_path, capture_output=True, text=True)
    assert run.returncode == 2 and run.stdout == ""
    assert run.stderr.count("\n") == 1 and "Traceback" not in run.stderr, run.stderr
    assert "MUJOCO_GL='bogus'" in run.stderr
    # the hint names the back ends other than the one that failed
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert _gl_hint() == "try MUJOCO_GL=egl"
    monkeypatch.delenv("MUJOCO_GL")
    assert _gl_hint() == "try MUJOCO_GL=egl or MUJOCO_GL=osmesa"


def test_mujoco_warnings_are_the_command_s_own_lines(tmp_path, capsys, monkeypatch):
    """MuJoCo's C warnings (a NaN in the XML) went to the terminal as two lines of its
    own and into a MUJOCO_LOG.TXT written to the working folder; a command shows them as
    its one-line warnings, writes no log, and puts MuJoCo's handler back after."""
    import mujoco

    monkeypatch.chdir(tmp_path)
    body = _ball("b", 0.0)
    xml = f'<mujoco><custom><numeric name="n" data="nan 0 1"/></custom><worldbody>{body}'
    (tmp_path / "nan.xml").write_text(xml + "</worldbody></mujoco>")
    before = mujoco.get_mju_user_warning()
    assert main(["simulate", "--model", "nan.xml", "--steps", "5", "--json"]) == 0
    err = capsys.readouterr().err
    warned = "jointlimit simulate: warning: MuJoCo: XML contains a 'NaN'"
    assert err.startswith(warned) and err.count("\n") == 1, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["nan.xml"]  # no MUJOCO_LOG.TXT
    assert mujoco.get_mju_user_warning() is before


def _library_cases():
    """``(label, call, error class, message fragment)`` a fourth hostile run found: a
    bare AttributeError, IndexError, numpy or JAX error from inside, or a NaN result."""
    import mujoco

    import jointlimit as jl
    from jointlimit.geometry import quaternion as quat
    from jointlimit.geometry.cone import orthonormal_basis
    from jointlimit.geometry.quaternion import GeometryError
    from jointlimit.geometry.swingtwist import SwingTwistError
    from jointlimit.poses.learn import RecordingTrainingError
    from jointlimit.poses.series import PoseSeriesError
    from jointlimit.runtime.attach import (
        JointLimit,
        LimitsSetupTypeError,
        StateArrayTypeError,
    )
    from jointlimit.som.limiter import LimiterError, LimiterTypeError
    from jointlimit.som.network import SOMError, SOMTypeError
    from jointlimit.som.output import OutputSpecError

    cfg = jl.SOMConfig(rows=3, cols=3, epochs=3, batch_size=16)
    x = jl.training_swings(jl.SwingCone(45.0), 60)
    som = jl.train(x, cfg)
    rng = np.random.default_rng(0)
    q = rng.normal(size=(80, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    arm = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
    state = np.tile(arm.qpos0, (3, 1))
    one, many = np.tile([1.0, 0, 0, 0], (3, 1)), np.tile([1.0, 0, 0, 0], (2, 1))
    with warnings.catch_warnings():  # (NumPy's own note that np.matrix is deprecated)
        warnings.simplefilter("ignore", PendingDeprecationWarning)
        mats = [np.asmatrix(state.copy()) for _ in range(2)]
    return [
        ("SOM without a config", lambda: jl.SOM(som.weights, None), SOMTypeError, "SOMConfig"),
        ("qe of 3-D data", lambda: jl.quantization_error(som, x[None]), SOMError, "(N, 4)"),
        ("qe of 1-D weights", lambda: jl.quantization_error(np.ones(3), x), SOMError, "(K, 4)"),
        ("qe of no data", lambda: jl.quantization_error(som, x[:0]), SOMError, "N >= 1"),
        ("te of no data", lambda: jl.topographic_error(som, x[:0]), SOMError, "N >= 1"),
        ("te of weights", lambda: jl.topographic_error(som.weights, x), SOMTypeError, "SOM"),
        ("threshold of no data", lambda: jl.calibrate_threshold(som, x[:0]), SOMError, "N >= 1"),
        ("threshold of no map", lambda: jl.calibrate_threshold(None, x), LimiterTypeError, "SOM"),
        ("threshold quantile", lambda: jl.calibrate_threshold(som, x, "1"), LimiterError, "number"),
        ("seeds as a string", lambda: jl.train_many(x, cfg, seeds="ab"), SOMTypeError, "seeds"),
        ("seeds as floats", lambda: jl.train_many(x, cfg, seeds=[1.5]), SOMTypeError, "integers"),
        ("progress not callable", lambda: jl.train(x, cfg, progress=3), SOMTypeError, "progress"),
        ("ball_joints(None)", lambda: jl.ball_joints(None), LimitsSetupTypeError, "MjModel"),
        ("find_shoulders('x')", lambda: jl.find_shoulders("x"), LimitsSetupTypeError, "MjModel"),
        ("basis of 2 numbers", lambda: orthonormal_basis((1.0, 0.0)), GeometryError, "3 numbers"),
        ("basis of zero", lambda: orthonormal_basis((0.0, 0.0, 0.0)), GeometryError, "non-zero"),
        ("basis of inf", lambda: orthonormal_basis((np.inf, 0, 0)), GeometryError, "finite"),
        (
            "a PoseSeries' zero limb axis",
            lambda: jl.fit_recorded_map(jl.PoseSeries(q, limb_axis=np.zeros(3)), config=cfg),
            RecordingTrainingError,
            "poses.limb_axis must be non-zero",
        ),
        (
            "times as a string",
            lambda: jl.assess(jl.SwingCone(45.0), jl.PoseSeries(q, times="abc")),
            PoseSeriesError,
            "times must hold real numbers",
        ),
        (
            "np.matrix state, Python engine",
            lambda: jl.JointLimits(arm, jl.SwingCone(45.0), engine="python").apply_batch(mats[0]),
            StateArrayTypeError,
            "plain NumPy array",
        ),
        (
            "np.matrix state, numba engine",
            lambda: jl.JointLimits(arm, jl.SwingCone(45.0), engine="numba").apply_batch(mats[1]),
            StateArrayTypeError,
            "plain NumPy array",
        ),
        ("cross of 2-vectors", lambda: quat.cross(np.ones(2), np.ones(3)), GeometryError, "3)"),
        ("angle of 3 vs 2", lambda: quat.geodesic_angle(one, many), GeometryError, "broadcast"),
        ("product of 3 vs 2", lambda: quat.multiply(one, many), GeometryError, "broadcast"),
        ("hemisphere 3 vs 2", lambda: quat.same_hemisphere(one, many), GeometryError, "broadcast"),
        ("axis as a string", lambda: quat.from_axis_angle("abc", 1.0), GeometryError, "numbers"),
        ("slerp at NaN", lambda: quat.slerp(one[0], q[0], np.nan), GeometryError, "finite"),
        ("slerp at 'a'", lambda: quat.slerp(one[0], q[0], "a"), GeometryError, "numbers"),
        ("tol_deg 'a'", lambda: jl.SwingTwistLimit(tol_deg="a"), SwingTwistError, "tol_deg"),
        ("a cone of '45'", lambda: jl.SwingCone("45"), GeometryError, "half_angle_deg"),
        (
            "a joint named by a number",
            lambda: JointLimit(
                3, jl.SwingCone(45.0), np.array([0.0, 0, 1]), np.array([1.0, 0, 0, 0])
            ),
            LimitsSetupTypeError,
            "joint must be a joint's name",
        ),
        ("a cone's tol '0'", lambda: jl.SwingCone(45.0, tol_deg="0"), GeometryError, "tol_deg"),
        ("normalize='no'", lambda: jl.OutputSpec(normalize="no"), OutputSpecError, "normalize"),
        (
            "fit_swing_axes='no'",
            lambda: jl.fit_swingtwist(q, fit_swing_axes="no"),
            GeometryError,
            "fit_swing_axes",
        ),
    ]


def test_library_inputs_a_fourth_hostile_run_found():
    """Each bad call raises the library's own error, naming the problem."""
    import jointlimit as jl

    for label, call, cls, fragment in _library_cases():
        with pytest.raises(cls, match=re.escape(fragment)) as info:
            call()
        assert isinstance(info.value, jl.Error), label
    # what still works: a non-unit basis axis is scaled, a unit one used as given
    from jointlimit.geometry.cone import orthonormal_basis

    e1, e2 = orthonormal_basis((0.0, 0.0, 2.0))
    np.testing.assert_allclose(np.cross(e1, e2), [0.0, 0.0, 1.0], atol=1e-15)
    unit, scaled = orthonormal_basis((0.0, 0.0, 1.0)), orthonormal_basis((0, 0, 2))
    assert unit[0].tolist() == scaled[0].tolist()


def test_an_ascii_terminal_gets_plain_degrees_not_a_traceback(tmp_path):
    """Under an ASCII locale (``LC_ALL=C``, no UTF-8 mode) every command's text output
    ended in UnicodeEncodeError on the degree sign (status 1), ``train -o`` after it had
    written its map. The streams now write such characters as plain text; --json and
    the files (UTF-8) are as before."""
    import subprocess
    import sys

    q = np.random.default_rng(0).normal(size=(50, 4))
    np.save(tmp_path / "poses.npy", q / np.linalg.norm(q, axis=1, keepdims=True))
    env = dict(os.environ, LC_ALL="C", PYTHONUTF8="0", PYTHONCOERCECLOCALE="0")
    env.pop("PYTHONIOENCODING", None)
    env.pop("LANG", None)

    def run(*argv):
        cmd = [sys.executable, "-m", "jointlimit", *argv]
        return subprocess.run(cmd, env=env, cwd=tmp_path, capture_output=True)

    probe = run("--version")
    assert probe.returncode == 0
    got = run("poses", "poses.npy", "--cone", "45")
    assert got.returncode == 0, got.stderr.decode("utf-8", "replace")
    out = got.stdout.decode("ascii")  # nothing but ASCII reached the terminal
    assert "45 deg cone" in out and "violation max" in out
    helped = run("simulate", "--help")
    assert helped.returncode == 0 and helped.stdout.decode("ascii")


@pytest.mark.parametrize("swing_axis", ["abc", [1, "x", 0], [1.0, 0.0]])
def test_a_swing_axis_that_is_not_numbers_is_the_library_s_error(swing_axis):
    """``swing_axis`` went through ``np.asarray(..., float)`` unchecked: a string gave
    numpy's bare ValueError, where ``axis=`` gets a SwingTwistError naming it."""
    import jointlimit as jl
    from jointlimit.geometry.swingtwist import SwingTwistError

    with pytest.raises(SwingTwistError, match="swing_axis must (be 3|hold real) numbers"):
        jl.SwingTwistLimit((30, 20), (-10, 10), swing_axis=swing_axis)
    with pytest.raises(SwingTwistError, match="swing_axis must (be 3|hold real) numbers"):
        jl.fit_swingtwist(np.tile([1.0, 0, 0, 0], (10, 1)), swing_axis=swing_axis)


def test_simulate_limits_a_recorded_map_in_the_frame_it_learned(tmp_path, capsys):
    """``train --from`` a simulate log learns the joint's orientations as recorded (qpos),
    and ``poses --map`` judges them so; ``simulate --limiter MAP`` judged them in the
    model's neutral frame instead, so a run it limited had 40% of its frames outside
    the same map by ``poses``. Now simulate limits such a map in its own frame, and the
    two commands agree."""
    rec, m, sim = (str(tmp_path / n) for n in ("rec.npz", "map.npz", "sim.npz"))
    steps = ["--steps", "1500", "--json"]
    assert main(["simulate", "--limiter", "cone", "--half-angle", "30", *steps, "--log", rec]) == 0
    assert main(["train", "--from", rec, "-o", m, "--epochs", "200"]) == 0
    capsys.readouterr()
    assert main(["simulate", "--limiter", m, "--half-angle", "30", *steps, "--log", sim]) == 0
    capsys.readouterr()
    assert main(["poses", sim, "--map", m, "--json"]) == 0
    judged = json.loads(capsys.readouterr().out)
    assert judged["invalid_fraction"] == 0.0, judged


# ------------------------------------------------ library faults a hostile run found
def _point_map(weights, threshold):
    import jointlimit as jl

    w = np.asarray(weights, dtype=np.float64)
    return jl.SOM(weights=w, config=jl.SOMConfig(rows=1, cols=len(w)), threshold=threshold)


def test_a_map_of_zero_weights_is_refused_before_it_writes_no_rotation():
    """A map whose weights are all zero (``train`` with ``init_scale=1e-320`` makes one)
    corrected every pose to ``(0, 0, 0, 0)`` in target mode, and ``JointLimits.apply``
    (both engines) and ``mjx.limit`` wrote that into qpos. A limiter now refuses such
    weights, as ``load_map`` does."""
    import jointlimit as jl
    from jointlimit.som.limiter import LimiterError

    som = _point_map(np.zeros((4, 4)), 0.1)
    for mode in ("target", "bisect"):
        with pytest.raises(LimiterError, match="weights have norms from 0 to 0"):
            jl.SOMLimiter(som, jl.OutputSpec("discrete", n_nodes=0), mode=mode)
    half = _point_map([[1.0, 0, 0, 0], [0.3, 0, 0, 0]], 0.1)  # a node deep inside
    with pytest.raises(LimiterError, match="norms from 0.3 to 1"):
        jl.SOMLimiter(half)


@pytest.mark.parametrize("threshold", [0.0, 1e-12, 1e-9])
def test_a_threshold_too_small_to_hold_its_own_corrections_is_refused(threshold):
    """With a stored threshold of 0 (``load_map`` reads any >= 0), a bisected correction
    ends on the threshold's edge and past it by float rounding: ``is_valid`` rejected 17
    of 200 of the limiter's own corrections. Such thresholds are refused; the smallest
    accepted one holds every correction."""
    import jointlimit as jl
    from jointlimit.som.limiter import MIN_THRESHOLD, LimiterError

    w = np.array([[1.0, 0, 0, 0], [0.9, 0.1, 0, 0]])
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    spec = jl.OutputSpec("discrete", n_nodes=1)
    with pytest.raises(LimiterError, match="is below 1e-06"):
        jl.SOMLimiter(_point_map(w, threshold), spec, mode="bisect", twist="free")
    rng = np.random.default_rng(1)
    q = jl.quaternion.normalize(rng.normal(size=(200, 4)))
    lim = jl.SOMLimiter(_point_map(w, MIN_THRESHOLD), spec, mode="bisect", twist="free")
    corrected = lim.correct(q)
    assert np.mean(~lim.is_valid(q)) > 0.9  # nearly every random pose was outside
    assert lim.is_valid(corrected).all()


def test_geometry_inputs_the_float_conversion_would_take_are_the_library_s_errors():
    """Each gave NumPy's or Python's own error, or NaN results: a datetime array taken
    as numbers (``SwingCone.correct`` then failed in ``float()``), axes and angles that
    do not broadcast, and a NaN swing-twist axis that passed the unit check."""
    import jointlimit as jl
    from jointlimit.geometry.quaternion import GeometryError

    stamp = np.array([1, 0, 0, 0], dtype="datetime64[s]")
    for call in (jl.SwingCone(45.0).correct, jl.SwingCone(45.0).violation, jl.quaternion.as_unit):
        with pytest.raises(GeometryError, match=r"got time values \(datetime64"):
            call(stamp)
    with pytest.raises(GeometryError, match=r"got time values \(timedelta64"):
        jl.quaternion.as_quat(stamp - stamp)
    with pytest.raises(GeometryError, match=r"batch shapes \(3,\) and \(2,\)"):
        jl.quaternion.from_axis_angle(np.eye(3), np.array([1.0, 2.0]))
    assert jl.quaternion.from_axis_angle(np.eye(3), np.ones((2, 3))).shape == (2, 3, 4)
    q = jl.quaternion.from_axis_angle([1.0, 0.0, 0.0], 1.0)
    for axis in ([np.nan, 0.0, 0.0], [np.nan] * 3):
        with pytest.raises(GeometryError, match="axis must be a unit 3-vector"):
            jl.quaternion.swing_twist(q, np.array(axis))


def test_assess_refuses_times_whose_span_overflows():
    """Finite times near 1e308 gave a summary with ``longest_invalid_s = inf``."""
    import jointlimit as jl
    from jointlimit.poses.assess import AssessError

    q = np.tile(jl.quaternion.from_axis_angle([1.0, 0, 0], np.deg2rad(70.0)), (3, 1))
    with pytest.raises(AssessError, match=r"within ±1e\+12 s, as the pose files. do; got -1e\+308"):
        jl.assess(jl.SwingCone(45.0), q, times=[-1e308, 0.0, 1e308])
    report = jl.assess(jl.SwingCone(45.0), q, times=[-1e11, 0.0, 1e11])
    assert report.summary["longest_invalid_s"] == 3e11


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"times": "abc"}, "times must hold real numbers; got string"),
        ({"times": ["1", "2", "3"]}, "times must hold real numbers"),
        ({"times": np.arange(2.0)}, r"times must have shape \(3,\); got \(2,\)"),
        ({"limb_axis": [0, 1]}, r"limb_axis must have shape \(3,\)"),
        ({"neutral": np.zeros(3)}, r"neutral must have shape \(4,\)"),
        ({"joint": 3}, "joint must be a string"),
        ({"quats": np.zeros((3, 3))}, r"quats must have shape \(N, 4\); got \(3, 3\)"),
        ({"quats": np.zeros(3, dtype="datetime64[s]")}, "quats must hold real numbers; got time"),
    ],
)
def test_a_pose_series_of_values_that_are_not_its_arrays_is_refused(kwargs, message):
    """``PoseSeries(q, times="abc")`` was built, and its ``frame_time`` then raised
    NumPy's own ValueError."""
    import jointlimit as jl
    from jointlimit.poses.series import PoseSeriesError

    given = {"quats": np.tile([1.0, 0.0, 0.0, 0.0], (3, 1)), **kwargs}
    with pytest.raises(PoseSeriesError, match=message) as info:
        jl.PoseSeries(**given)
    assert "\n" not in str(info.value)
    series = jl.PoseSeries(given["quats"] if "quats" not in kwargs else np.eye(4)[:3], [0, 1, 3])
    assert series.frame_time == 1.5 and series.times.dtype == np.float64


def _fresh_process(tmp_path, env_changes, *argv):
    import subprocess
    import sys

    env = dict(os.environ, **env_changes)
    cmd = [sys.executable, "-m", "jointlimit", *argv]
    return subprocess.run(cmd, env=env, cwd=tmp_path, capture_output=True, text=True)


@pytest.mark.parametrize(
    ("setting", "said"),
    [
        ({"NUMBA_DISABLE_JIT": "1"}, "numba compiles nothing under NUMBA_DISABLE_JIT=1"),
        ({"NUMBA_NUM_THREADS": "0"}, "numba refused to load (Number of threads"),
    ],
)
def test_a_numba_that_cannot_compile_leaves_the_python_engine(setting, said, tmp_path):
    """Under numba's debugging switch, ``simulate`` ended in AttributeError (status 1);
    with a thread count numba refuses on import, the error blamed the model file. The
    limits now run in the Python engine, with one warning."""
    got = _fresh_process(tmp_path, setting, "simulate", "--steps", "30", "--json")
    assert got.returncode == 0, got.stderr
    assert got.stderr.count("\n") == 1 and said in got.stderr, got.stderr
    assert "Traceback" not in got.stderr and json.loads(got.stdout)["steps"] == 30


def test_a_backend_matplotlib_refuses_is_one_line_and_no_output(tmp_path):
    """``MPLBACKEND=bogus`` made every command that draws end in matplotlib's ValueError
    (a traceback, status 1)."""
    got = _fresh_process(tmp_path, {"MPLBACKEND": "bogus"}, "plot", "-o", "m.png")
    assert got.returncode == 2, got.stderr
    assert got.stderr.startswith("jointlimit plot: error: MPLBACKEND='bogus': matplotlib refuses")
    assert got.stderr.count("\n") == 1 and list(tmp_path.iterdir()) == []


def test_a_run_limited_by_a_map_is_inside_the_same_map_when_judged(tmp_path, capsys):
    """A correction ends on the map's boundary, and the joint's neutral frame carries it
    there and back with ~1e-16 of rounding: ``poses --map`` on the run's log called 3.7%
    of the poses invalid (outside by ~5e-15°), and the same limits corrected 17 of 300
    logged states again. The boundary now holds points within HOLD_SLACK of it."""
    m, log = str(tmp_path / "one.npz"), str(tmp_path / "run.npz")
    train = ["train", "--grid", "6", "--patterns", "500", "--epochs", "50", "--half-angle", "1"]
    assert main([*train, "-o", m]) == 0
    assert main(["simulate", "--limiter", m, "--steps", "300", "--log", log, "--json"]) == 0
    capsys.readouterr()
    assert main(["poses", log, "--map", m, "--json"]) == 0
    judged = json.loads(capsys.readouterr().out)
    assert judged["invalid_fraction"] == 0.0, judged
    import mujoco

    import jointlimit as jl

    model = mujoco.MjModel.from_xml_path(str(models_dir() / "arm.xml"))
    limits = jl.JointLimits(model, jl.SOMLimiter(load_map(m), twist="free"), joints=["shoulder"])
    d, again = mujoco.MjData(model), 0
    for q in np.load(log)["qpos"]:
        d.qpos[:] = q
        again += limits.apply(d, forward=False)
    assert again == 0


def test_a_nested_include_is_an_input_and_a_commented_one_is_never_read(tmp_path, capsys):
    """MuJoCo finds a nested include beside the file that names it; the guard looked
    beside the top model, so compare --out replaced it (the model no longer loaded).
    A commented-out include of a FIFO hung the command, one of /dev/zero read until
    memory ran out."""
    from jointlimit.experiments.setups import _model_files, load_spec

    sub = tmp_path / "sub"
    sub.mkdir()
    (sub / "a.xml").write_text('<mujocoinclude><include file="summary.md"/></mujocoinclude>')
    (sub / "summary.md").write_text("<mujocoinclude>" + _ball("b", 0.0) + "</mujocoinclude>")
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    model = tmp_path / "m.xml"
    model.write_text(
        f'<mujoco><!-- <include file="{fifo}"/> <include file="/dev/zero"/> --><worldbody>'
        '<include file="sub/a.xml"/></worldbody></mujoco>'
    )
    assert _model_files(load_spec(model), model) == [model, sub / "a.xml", sub / "summary.md"]
    before = (sub / "summary.md").read_bytes()
    argv = ["compare", "--model", str(model), "--seeds", "1", "--steps", "50", "--out", str(sub)]
    assert main([*argv, "--scenarios", "random_swings", "--limiters", "none", "--no-render"]) == 2
    _one_line_error(capsys, "summary.md: an input of this command")
    assert (sub / "summary.md").read_bytes() == before
