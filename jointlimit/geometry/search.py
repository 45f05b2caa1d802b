"""One-dimensional searches shared by the geometry and the experiments."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["GOLD", "golden_max"]

#: The golden section's ratio, ``(sqrt(5) - 1) / 2``.
GOLD = 0.5 * (math.sqrt(5.0) - 1.0)


def golden_max(f, lo, hi, steps: int):
    """Golden-section search for a maximum of ``f`` inside ``[lo, hi]``, element by
    element: ``lo`` and ``hi`` are arrays of brackets (broadcast together) and ``f``
    maps an array of points of their shape to values of the same shape. Each of the
    ``steps`` rounds keeps the part of each bracket that holds the larger of its two
    inner values (ties keep the lower part) and evaluates ``f`` once.

    Returns ``(t, value)``: the better of the two final inner points and its value.
    A unimodal ``f`` is bracketed to ``GOLD ** steps`` of the width.
    """
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 0:
        raise ValueError(f"steps must be an int >= 0; got {steps!r}")
    if not callable(f):
        raise TypeError(f"f must be callable; got {type(f).__name__}")
    lo, hi = np.broadcast_arrays(np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64))
    t1 = hi - GOLD * (hi - lo)
    t2 = lo + GOLD * (hi - lo)
    f1, f2 = f(t1), f(t2)
    for _ in range(steps):
        left = f1 >= f2
        hi = np.where(left, t2, hi)
        lo = np.where(left, lo, t1)
        t_new = np.where(left, hi - GOLD * (hi - lo), lo + GOLD * (hi - lo))
        f_new = f(t_new)
        t1, t2, f1, f2 = (
            np.where(left, t_new, t2),
            np.where(left, t1, t_new),
            np.where(left, f_new, f2),
            np.where(left, f1, f_new),
        )
    left = f1 >= f2
    return np.where(left, t1, t2), np.where(left, f1, f2)
