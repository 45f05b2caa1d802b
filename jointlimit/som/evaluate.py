"""Scores of a limiter against the exact ideal corrections of a test set.

The paper scores a map by the MSE, in R^4 on the ``w >= 0`` hemisphere, between its answer
and the ideal corrected orientation: here the mean over patterns of ``|out - ideal|^2``
(summed over the four components). Beside it: the same split into valid and invalid
inputs, the angular error to the ideal in degrees, how often valid inputs are moved
needlessly, and how far outputs still lie beyond the cone.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import Error
from ..geometry import quaternion as quat
from ..geometry.arrays import real_array
from .datasets import TestSet
from .limiter import Limiter, SOMLimiter, limiter_problem

__all__ = ["evaluate", "EvaluationError", "EvaluationTypeError", "NEEDLESS_DEG", "METRIC_KEYS"]


class EvaluationError(Error, ValueError):
    """A limiter whose corrections cannot be scored (non-finite, or of another shape)."""


class EvaluationTypeError(Error, TypeError):
    """:func:`evaluate` given something that is no limiter or no test set."""


#: A valid input moved by more than this many degrees was corrected needlessly.
NEEDLESS_DEG = 0.5

METRIC_KEYS = (
    "mse",
    "mse_valid",
    "mse_invalid",
    "angle_err_deg_mean",
    "angle_err_deg_p95",
    "angle_err_deg_mean_valid",
    "angle_err_deg_mean_invalid",
    "needless_correction_rate",
    "residual_violation_deg_mean",
    "residual_violation_deg_max",
)


def _mse(a: np.ndarray, b: np.ndarray) -> float:
    if len(a) == 0:
        return float("nan")
    return float(np.mean(np.sum((quat.canonical(a) - quat.canonical(b)) ** 2, axis=-1)))


def evaluate(limiter: Limiter, test: TestSet) -> dict:
    """Score ``limiter`` on ``test``.

    Returns:
        A dict with the keys of :data:`METRIC_KEYS` (floats; a split with no patterns
        gives NaN), ``n_valid`` and ``n_invalid``, and for a :class:`SOMLimiter` whose
        output is normalised, ``mse_raw``: the paper's MSE on the unnormalised answer.
    """
    if not isinstance(test, TestSet):
        raise EvaluationTypeError(
            f"test must be a jointlimit.som.datasets.TestSet; got {type(test).__name__}"
        )
    problem = limiter_problem(limiter)
    if problem:
        raise EvaluationTypeError(problem)
    x, ideal, valid = test.inputs, test.ideal, test.valid
    out = real_array(limiter.correct(x), f"{limiter!r}'s correction", EvaluationError)
    if out.shape != x.shape or not np.all(np.isfinite(out)):
        raise EvaluationError(f"{limiter!r} returned a non-finite or misshapen correction")
    err = np.rad2deg(quat.geodesic_angle(out, ideal))
    moved = np.rad2deg(quat.geodesic_angle(out, x))
    residual = test.cone.swing_excess_deg(quat.normalize(out))
    res = {
        "n_valid": int(valid.sum()),
        "n_invalid": int((~valid).sum()),
        "mse": _mse(out, ideal),
        "mse_valid": _mse(out[valid], ideal[valid]),
        "mse_invalid": _mse(out[~valid], ideal[~valid]),
        "angle_err_deg_mean": float(err.mean()),
        "angle_err_deg_p95": float(np.percentile(err, 95)),
        "angle_err_deg_mean_valid": float(err[valid].mean()) if valid.any() else float("nan"),
        "angle_err_deg_mean_invalid": (
            float(err[~valid].mean()) if (~valid).any() else float("nan")
        ),
        "needless_correction_rate": (
            float(np.mean(moved[valid] > NEEDLESS_DEG)) if valid.any() else float("nan")
        ),
        "residual_violation_deg_mean": float(residual.mean()),
        "residual_violation_deg_max": float(residual.max()),
    }
    if isinstance(limiter, SOMLimiter) and limiter.mode == "target" and limiter.spec.normalize:
        raw_spec = dataclasses.replace(limiter.spec, normalize=False)
        raw = SOMLimiter(limiter.som, raw_spec, mode="target").target(x)
        res["mse_raw"] = _mse(raw, ideal)
    return res
