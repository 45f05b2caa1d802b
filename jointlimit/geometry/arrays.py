"""Numbers from whatever a caller passes: the one check, for every module, of the values
that a plain ``np.asarray(value, dtype=np.float64)`` would take in silence or refuse
with NumPy's own words.

* complex values (float64 drops the imaginary parts), strings and bytes ("1.0" is read
  as 1.0), times and durations (read in their own units), raw records;
* a masked array's masked entries (``np.asarray`` hands over whatever lies under the
  mask, NaN included);
* array subclasses such as ``np.matrix``, whose ``q[..., 0]`` keeps two axes: the value
  comes back as a plain ndarray;
* Python ints too large for a float (``OverflowError``), ragged lists, objects that are
  no numbers.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["real_array", "real_number"]

#: NumPy dtype kinds that float64 conversion would take in silence, with their words.
NOT_NUMBERS = {"c": "complex", "U": "string", "S": "bytes", "m": "time", "M": "time", "V": "raw"}


def real_array(value, name: str, error: type[Exception], *, what: str = "an array of numbers",
               copy: bool = False) -> np.ndarray:  # fmt: skip
    """``value`` as a plain float64 ndarray, or one ``error`` naming ``name``.

    Args:
        value: an array, a list, a number.
        name: the argument's name, for the message.
        error: the exception class to raise (the caller's own, a ``ValueError``).
        what: what ``name`` must be, for the message of a value that does not convert.
        copy: always return a new array (else ``value`` itself where it is already one).

    Raises:
        error: for any of the values of this module's docstring.
    """
    if type(value) is np.ndarray and value.dtype == np.float64:  # the common case, fast
        return value.copy() if copy else value
    if isinstance(value, np.ma.MaskedArray):
        if np.ma.getmaskarray(value).any():
            raise error(
                f"{name} has masked entries, which are no numbers: fill them "
                "(numpy.ma.filled) or leave those rows out"
            )
        value = value.data
    try:
        raw = np.asarray(value)  # (a plain ndarray: a matrix's rows become rows)
    except (TypeError, ValueError, OverflowError) as exc:
        raise error(f"{name} must be {what}: {exc}") from None
    kind = NOT_NUMBERS.get(raw.dtype.kind)
    if kind is None and raw.dtype.kind == "O":  # objects: float64 must take each one
        kind = next((NOT_NUMBERS[k] for k in ("c", "U", "S") if _holds(raw, k)), None)
    if kind is not None:
        raise error(f"{name} must hold real numbers; got {kind} values ({raw.dtype})")
    try:
        return raw.astype(np.float64, copy=copy)
    except (TypeError, ValueError, OverflowError) as exc:  # (10**400; a dict in a list)
        raise error(f"{name} must be {what}: {exc}") from None


def _holds(raw: np.ndarray, kind: str) -> bool:
    """True where an object array holds a value of NumPy's dtype kind ``kind``."""
    return any(np.asarray(x).dtype.kind == kind for x in raw.flat)


def real_number(value, name: str, error: type[Exception], *, minimum: float | None = None,
                what: str = "a finite number") -> float:  # fmt: skip
    """``value`` as a finite Python float (at least ``minimum`` if given), or one
    ``error`` naming ``name``: a bool, a string or bytes (which ``float()`` reads),
    NaN, infinity, a complex value or an int too large for a float is refused."""
    bad = isinstance(value, bool | np.bool_ | str | bytes) or not _scalar(value)
    try:
        out = float(value) if not bad else math.nan
    except (TypeError, ValueError, OverflowError):
        out = math.nan
    if not math.isfinite(out) or (minimum is not None and out < minimum):
        bound = "" if minimum is None else f" >= {minimum:g}"
        raise error(f"{name} must be {what}{bound}; got {value!r:.60}")
    return out


def _scalar(value) -> bool:
    try:
        return np.ndim(value) == 0
    except (TypeError, ValueError):  # (a ragged list)
        return False
