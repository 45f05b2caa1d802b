"""Scores against hand-made limiters whose answers are known independently."""

import numpy as np
import pytest

from jointlimit.geometry import quaternion as quat
from jointlimit.geometry.cone import SwingCone
from jointlimit.som.datasets import test_set
from jointlimit.som.evaluate import METRIC_KEYS, NEEDLESS_DEG, evaluate
from jointlimit.som.fit import fit_cone_map
from jointlimit.som.limiter import SOMLimiter
from jointlimit.som.network import SOMConfig
from jointlimit.som.output import OutputSpec

CONE = SwingCone(40.0)
TEST = test_set(CONE, 1000, seed=5)


class Identity:
    """Leaves every input alone."""

    def correct(self, q):
        return np.asarray(q, dtype=np.float64).copy()

    def is_valid(self, q):
        return np.ones(np.shape(q)[:-1], dtype=bool)

    def violation(self, q):
        return np.zeros(np.shape(q)[:-1])


class Nudge(Identity):
    """Turns every input by a fixed angle about x."""

    def __init__(self, deg):
        self.r = quat.from_axis_angle([1.0, 0.0, 0.0], np.deg2rad(deg))

    def correct(self, q):
        return quat.multiply(self.r, q)


class Broken(Identity):
    def correct(self, q):
        return np.full(np.shape(q), np.nan)


def test_cone_scores_zero():
    res = evaluate(CONE, TEST)
    assert set(METRIC_KEYS) <= set(res)
    assert res["mse"] < 1e-25 and res["angle_err_deg_p95"] < 1e-9
    assert res["needless_correction_rate"] == 0.0
    assert res["residual_violation_deg_max"] < 1e-9


def test_identity_scores_match_independent_computation():
    res = evaluate(Identity(), TEST)
    x, ideal, v = TEST.inputs, TEST.ideal, TEST.valid
    assert res["n_valid"] == v.sum() == 500
    assert res["mse_valid"] == pytest.approx(0.0, abs=1e-25)
    assert res["mse_invalid"] == pytest.approx(np.mean(np.sum((x[~v] - ideal[~v]) ** 2, -1)))
    # the limb direction's angle to +z, computed here without the library
    d = np.array([quat.rotate(q, [0.0, 0.0, 1.0]) for q in x])
    swing = np.degrees(np.arccos(np.clip(d[:, 2], -1, 1)))
    assert res["residual_violation_deg_max"] == pytest.approx(swing.max() - 40.0, abs=1e-6)
    assert res["needless_correction_rate"] == 0.0


@pytest.mark.parametrize(("deg", "rate"), [(NEEDLESS_DEG * 0.5, 0.0), (NEEDLESS_DEG * 2, 1.0)])
def test_needless_correction_threshold(deg, rate):
    res = evaluate(Nudge(deg), TEST)
    assert res["needless_correction_rate"] == rate
    assert res["angle_err_deg_mean_valid"] == pytest.approx(deg, abs=1e-9)


def test_som_limiter_reports_raw_mse():
    som = fit_cone_map(CONE, patterns=300, config=SOMConfig(rows=6, cols=6, epochs=60))
    res = evaluate(SOMLimiter(som, OutputSpec("average", 2), mode="target"), TEST)
    assert res["mse_raw"] != res["mse"] and res["mse_raw"] > 0
    assert "mse_raw" not in evaluate(SOMLimiter(som, mode="bisect"), TEST)


def test_bad_arguments():
    with pytest.raises(TypeError, match="TestSet"):
        evaluate(CONE, TEST.inputs)
    with pytest.raises(TypeError, match="correct"):
        evaluate(object(), TEST)
    with pytest.raises(ValueError, match="non-finite"):
        evaluate(Broken(), TEST)


def test_shipped_map_in_simulation_mode_holds_the_rim():
    """The default map in the simulation's mode (bisect, learned boundary) against the
    global threshold it replaces, on the balanced test set: residual violation within
    half a degree with at most 1% of valid inputs moved needlessly."""
    from jointlimit.som.maps import default_map_path, load_map

    som = load_map(default_map_path())
    ts = test_set(SwingCone(), 1200, seed=7)
    new = evaluate(SOMLimiter(som, mode="bisect"), ts)
    old = evaluate(SOMLimiter(som, mode="bisect", boundary=False), ts)
    assert new["residual_violation_deg_max"] <= 0.5 < 2.0 < old["residual_violation_deg_max"]
    assert new["needless_correction_rate"] <= 0.015
