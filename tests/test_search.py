"""jointlimit.geometry.search.golden_max against brute force and SciPy."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from jointlimit.geometry.search import GOLD, golden_max


def test_finds_each_brackets_maximum():
    rng = np.random.default_rng(0)
    c = rng.uniform(-1.0, 1.0, 50)
    lo, hi = c - rng.uniform(0.1, 2.0, 50), c + rng.uniform(0.1, 2.0, 50)

    def f(t):
        return np.cos(t - c) - 0.1 * (t - c) ** 2

    t, v = golden_max(f, lo, hi, 40)
    # to the bracket's final width, or where the flat top ties in floats (~sqrt(eps))
    width = np.maximum((hi - lo) * GOLD**40, 1e-7)
    assert np.all(np.abs(t - c) <= width)
    np.testing.assert_array_equal(v, f(t))
    for i in range(5):
        ref = minimize_scalar(lambda s, i=i: -f(s)[i], bounds=(lo[i], hi[i]), method="bounded")
        assert t[i] == pytest.approx(ref.x, abs=1e-5)


def test_brackets_broadcast_and_stay_separate():
    def f(t):
        return -np.abs(t - 0.3)

    lo = np.zeros((3, 1))
    hi = np.array([1.0, 2.0, 0.2])[:, None] * np.ones((1, 2))
    t, v = golden_max(f, lo, hi, 60)
    assert t.shape == (3, 2)
    np.testing.assert_allclose(t[:2], 0.3, atol=1e-9)
    np.testing.assert_allclose(t[2], 0.2, atol=1e-9)  # the maximum at the bracket's end
    assert np.all(v <= 0.0)


def test_zero_steps_and_refusals():
    t, v = golden_max(lambda t: -t * t, -1.0, 2.0, 0)
    # the inner points 2 - 3 GOLD (value -0.0213) and -1 + 3 GOLD (-0.7295)
    assert t == pytest.approx(2.0 - GOLD * 3.0) and v == pytest.approx(-t * t)
    with pytest.raises(ValueError, match="steps"):
        golden_max(lambda t: t, 0.0, 1.0, -1)
    with pytest.raises(ValueError, match="steps"):
        golden_max(lambda t: t, 0.0, 1.0, 2.5)
    with pytest.raises(TypeError, match="callable"):
        golden_max(3, 0.0, 1.0, 2)
