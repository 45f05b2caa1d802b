"""A map learned from a qpos log judges that log in the frame it learned it in, and a
recording too sparse to locate its edge gets no boundary rather than an unusable one; a
model without ball joints points to hinge groups; fit_boundary's parameters are checked
with the project's own error."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from jointlimit.cli import main
from jointlimit.poses.recordings import load_poses
from jointlimit.som.maps import MAX_MARGIN_DEG, load_map

pytest.importorskip("mujoco")


@pytest.fixture(scope="module")
def logged(tmp_path_factory):
    """A simulate log (its shoulder's neutral stored beside the quaternions) and a map
    trained on it: ``(log, map, train's stdout)``."""
    tmp = tmp_path_factory.mktemp("logged")
    log, out = tmp / "l.npz", tmp / "m.npz"
    assert main(["simulate", "--steps", "2000", "--log", str(log)]) == 0
    import contextlib
    import io

    text = io.StringIO()
    with contextlib.redirect_stdout(text):
        assert main(["train", "--from", str(log), "-o", str(out), "--epochs", "30"]) == 0
    return log, out, text.getvalue()


def test_a_map_judges_its_own_log_as_it_learned_it(logged, capsys):
    log, out, _ = logged
    poses = load_poses(log)
    assert poses.neutral is not None and not np.allclose(np.abs(poses.neutral[0]), 1.0)
    capsys.readouterr()
    assert main(["poses", str(log), "--map", str(out), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    # the training frames (the first 80%) lie inside what it learned: at most the
    # held-out 20% and the threshold's 1% come out invalid (in the log's neutral frame,
    # every frame did)
    assert rep["invalid_fraction"] < 0.25


def test_a_frame_override_is_refused_for_a_recorded_map(logged, capsys):
    log, out, _ = logged
    capsys.readouterr()
    assert main(["poses", str(log), "--map", str(out), "--neutral", "1,0,0,0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "joint's own frame" in err and str(out.name) in err


def test_a_sparse_log_gets_the_threshold_instead_of_a_boundary(logged):
    _, out, text = logged
    # 2000 steps of random swings: each fifth of the log reaches where the others do
    # not, so the cross-validated margin comes out far over the largest a map may keep
    # (53° here; 3000 steps cover the range densely enough for a boundary since the
    # velocity rule removes less energy)
    som = load_map(out)
    assert som.boundary is None and som.threshold > 0
    assert "no learned boundary" in text and f"more than {MAX_MARGIN_DEG:g}°" in text


def test_a_model_without_ball_joints_points_to_hinge_groups():
    mujoco = pytest.importorskip("mujoco")
    from jointlimit.experiments.models import ModelNotInstalled, humanoid_path
    from jointlimit.geometry.cone import SwingCone
    from jointlimit.runtime.attach import JointLimits

    try:
        path = humanoid_path("gymnasium_humanoid")
    except ModelNotInstalled:
        pytest.skip("gymnasium's Humanoid-v5 asset is not installed")
    model = mujoco.MjModel.from_xml_path(str(path))
    with pytest.raises(ValueError, match="has no ball joint.*'a\\+b'.*'shoulders'"):
        JointLimits(model, SwingCone(45.0), joints=["right_shoulder1"])


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"margin_deg": "1"}, "margin_deg must be a number"),
        ({"margin_deg": True}, "margin_deg must be a number"),
        ({"margin_deg": 31.0}, "margin_deg must be a number in [0, 30]"),
        ({"margin_deg": float("nan")}, "margin_deg must be finite"),
        ({"core_share": "a"}, "core_share must be a number"),
        ({"core_share": 2}, "core_share must be a number in [0, 1]"),
    ],
)
def test_fit_boundary_refuses_bad_parameters_with_its_own_error(kwargs, needle):
    from jointlimit import BoundaryError, Error, fit_boundary

    rng = np.random.default_rng(0)
    w = rng.normal(size=(9, 4))
    x = rng.normal(size=(100, 4))
    with pytest.raises(BoundaryError, match=re.escape(needle)) as info:
        fit_boundary(w / np.linalg.norm(w, axis=1, keepdims=True), x, **kwargs)
    assert isinstance(info.value, Error) and isinstance(info.value, ValueError)


def test_fit_boundary_takes_numpy_numbers():
    from jointlimit import fit_boundary

    rng = np.random.default_rng(1)
    w = rng.normal(size=(9, 4))
    x = rng.normal(size=(200, 4))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    a = fit_boundary(w, x, margin_deg=np.float32(0.5), core_share=np.float64(0.5))
    b = fit_boundary(w, x, margin_deg=float(np.float32(0.5)), core_share=0.5)
    assert a.margin_deg == b.margin_deg and np.array_equal(a.core, b.core)
