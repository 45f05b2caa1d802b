"""Seeded training and test sets on a swing cone (method.md, point 2).

* Training: pure swings (twist 0) whose limb direction is uniform over the cone's solid
  angle, so every part of the valid region is equally represented.
* Test: the paper's 6000-pattern set, half uniform inside the cone and half uniform (by
  solid angle) outside it up to a half-turn, each with its *ideal* target, the exact
  nearest valid orientation (:meth:`SwingCone.project`).

All quaternions have ``w >= 0`` (a swing of at most 180 degrees).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import Error
from ..geometry import quaternion as quat
from ..geometry.cone import SwingCone

__all__ = ["DatasetError", "TestSet", "training_swings", "test_set", "uniform_cap_swings"]


class DatasetError(Error, ValueError):
    """A bad size or cone for a training or test set (still a ``ValueError``)."""


def _check_count(n, name: str) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise DatasetError(f"{name} must be a positive integer; got {n!r}")
    return int(n)


def uniform_cap_swings(
    cone: SwingCone, n: int, theta_min: float, theta_max: float, rng: np.random.Generator
) -> np.ndarray:
    """``n`` pure swings whose limb direction is uniform by solid angle over the band
    ``theta_min <= swing <= theta_max`` (radians) about the cone's axis."""
    # Uniform on the sphere means cos(theta) uniform.
    c = rng.uniform(np.cos(theta_max), np.cos(theta_min), size=n)
    theta = np.arccos(np.clip(c, -1.0, 1.0))
    azimuth = rng.uniform(-np.pi, np.pi, size=n)
    return cone.from_polar(theta, azimuth)


def _rng(cone, seed) -> np.random.Generator:
    if not isinstance(cone, SwingCone):
        raise DatasetError(f"cone must be a SwingCone; got {type(cone).__name__}")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise DatasetError(f"seed must be an integer >= 0; got {seed!r}")
    return np.random.default_rng(seed)


def training_swings(cone: SwingCone, n: int = 1000, *, seed: int = 0) -> np.ndarray:
    """``(n, 4)`` valid pure swings, uniform over the cone's solid angle."""
    n = _check_count(n, "n")
    rng = _rng(cone, seed)
    return uniform_cap_swings(cone, n, 0.0, cone.half_angle, rng)


@dataclasses.dataclass(frozen=True)
class TestSet:
    """Inputs with their ideal corrections.

    Attributes:
        inputs: ``(N, 4)`` orientations, ``w >= 0``.
        ideal: ``(N, 4)`` exact nearest valid orientations (equal to ``inputs`` where valid).
        valid: ``(N,)`` bool, True for inputs inside the cone.
        cone: the cone that defines validity.
    """

    __test__ = False  # not a pytest class

    inputs: np.ndarray
    ideal: np.ndarray
    valid: np.ndarray
    cone: SwingCone

    def __post_init__(self):
        """Check a hand-built set: unit ``(N, 4)`` inputs and ideals with N >= 1, a bool
        ``(N,)`` validity (an int 0/1 column would be read bitwise by ``~``), a cone."""
        if not isinstance(self.cone, SwingCone):
            raise DatasetError(f"TestSet cone must be a SwingCone; got {type(self.cone).__name__}")
        inputs = quat.as_unit(self.inputs, name="TestSet inputs")
        ideal = quat.as_unit(self.ideal, name="TestSet ideal")
        if inputs.ndim != 2 or len(inputs) == 0 or ideal.shape != inputs.shape:
            raise DatasetError(
                "TestSet inputs and ideal must both have shape (N, 4) with N >= 1; got "
                f"{inputs.shape} and {ideal.shape}"
            )
        valid = np.asarray(self.valid)
        if valid.dtype != np.bool_ or valid.shape != (len(inputs),):
            raise DatasetError(
                f"TestSet valid must be a bool array of shape ({len(inputs)},); got "
                f"{valid.dtype} of shape {valid.shape}"
            )
        for name, value in (("inputs", inputs), ("ideal", ideal), ("valid", valid)):
            value = np.array(value)  # a read-only copy: the set cannot change under a score
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    def __len__(self) -> int:
        return len(self.inputs)


def test_set(cone: SwingCone, n: int = 6000, *, seed: int = 1) -> TestSet:
    """The balanced test set: ``n // 2`` valid swings, then ``n - n // 2`` invalid ones.

    The default seed differs from :func:`training_swings`' so the sets are independent.
    """
    n = _check_count(n, "n")
    rng = _rng(cone, seed)
    n_in = n // 2
    inside = uniform_cap_swings(cone, n_in, 0.0, cone.half_angle, rng)
    outside = uniform_cap_swings(cone, n - n_in, cone.half_angle, np.pi, rng)
    inputs = np.concatenate([inside, outside])
    valid = np.zeros(n, dtype=bool)
    valid[:n_in] = True
    # Samples drawn exactly on the boundary (measure zero) count as valid.
    valid |= cone.is_valid(inputs)
    return TestSet(inputs=inputs, ideal=cone.project(inputs), valid=valid, cone=cone)


test_set.__test__ = False  # not a pytest function
