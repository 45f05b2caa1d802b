"""The status codes of the correction engines and the one message each turns into.

Both engines of :class:`jointlimit.runtime.attach.JointLimits` (plain Python and the
compiled kernels of :mod:`jointlimit.runtime.kernels`) and the compiled control callback
(:mod:`jointlimit.runtime.ccallback`) report a failed check as a code; a failure of
joint ``j`` travels as ``8 * j + code`` (the kernels return it negated). :func:`message`
is the only place where a code becomes words, so every path says the same thing.

This module imports neither MuJoCo nor numba: the Python engine needs it without them.
"""

from __future__ import annotations

from collections.abc import Sequence

from ..errors import Error
from ..geometry.frames import MAX_RATE  # the largest governed rate a correction takes

__all__ = [
    "AttachError",
    "ERR_HUGE_Q",
    "ERR_MODEL_SIZE",
    "ERR_NONFINITE_OUT",
    "ERR_NONFINITE_Q",
    "ERR_NONFINITE_W",
    "ERR_ZERO_Q",
    "MAX_RATE",
    "PROBLEMS",
    "decode",
    "message",
]


class AttachError(Error, RuntimeError):
    """``JointLimits.attached()`` refused: another block or control callback is installed
    that it cannot share the step with, the limits (or others on their model) are
    attached already, or the compiled callback serves its most models."""


ERR_NONFINITE_Q = 1  # non-finite joint orientation in qpos
ERR_ZERO_Q = 2  # zero quaternion in qpos
ERR_NONFINITE_OUT = 3  # the limiter returned a non-finite orientation (or a zero or scaled one)
ERR_NONFINITE_W = 4  # non-finite or diverged angular velocity (with clip_velocity)
ERR_MODEL_SIZE = 5  # (compiled callback) the model's nq/nv differ from the limits' model
# (Python checks) a finite quaternion too large to normalise (|q|^2 overflows); the
# kernels, which test |q|^2, report it as ERR_NONFINITE_Q and their callers reword it
ERR_HUGE_Q = 6

#: How far from 1 the length of a limiter's answer may be (a limiter returns unit
#: quaternions; JointLimits refuses a map's raw ``normalize=False`` output up front). An
#: answer past it (zero, a scaled quaternion) is refused like a non-finite one and
#: nothing is written; within it, the answer is written as given.
ANSWER_SLACK = 1e-6
#: How a refused answer is worded, by ball joints and hinge groups alike.
BAD_ANSWER = (
    "non-finite orientation from its limiter (or one whose length is not 1 within "
    f"{ANSWER_SLACK:g})"
)

#: What each code means, as the noun phrase of the message.
PROBLEMS: dict[int, str] = {
    ERR_NONFINITE_Q: "non-finite orientation",
    ERR_ZERO_Q: "zero quaternion",
    ERR_NONFINITE_OUT: BAD_ANSWER,
    ERR_NONFINITE_W: f"non-finite angular velocity, or one over {MAX_RATE:g} rad/s",
    ERR_MODEL_SIZE: "model whose sizes (nq, nv) differ from the limits' model",
    ERR_HUGE_Q: "diverged orientation (finite, but too large to normalise)",
}

_STRIDE = 8  # a failure of joint j is encoded as 8 * j + code


def decode(encoded: int) -> tuple[int, int]:
    """``(joint index, code)`` of an encoded failure (positive: the kernels' value
    negated)."""
    if encoded <= 0:
        raise ValueError(f"an encoded failure is positive; got {encoded}")
    return divmod(int(encoded), _STRIDE)


def message(
    joint: str,
    code: int,
    *,
    t: float | None = None,
    sims: int | Sequence[int] | None = None,
    values=None,
    note: str | None = None,
) -> str:
    """The error message of a failed check.

    Args:
        joint: the joint's name.
        code: one of the ``ERR_*`` codes.
        t: simulation time of a single state (explicit or callback mode).
        sims: (batch) the failing simulation (an int) or simulations (a list).
        values: what was found (the quaternion, the velocity, the limiter).
        note: a last clause (what happened to the state).
    """
    what = PROBLEMS.get(code, f"failure with engine status code {code}")
    if sims is not None:
        where = f"simulation {sims}" if isinstance(sims, int) else f"simulations {list(sims)[:10]}"
        text = f"joint {joint!r}, {where}: {what}"
    else:
        text = f"joint {joint!r} has a {what}"
    if values is not None:
        text += f" {values}"
    if t is not None:
        text += f" at t={t:g}"
    if note:
        text += f" ({note})" if sims is not None else f"; {note}"
    return text
