"""Exceptions shared by the library, the scenarios and the command line."""

from __future__ import annotations

__all__ = ["SimulationFailure"]


class SimulationFailure(RuntimeError):
    """A simulation could not go on: a diverged state or a failing joint correction.

    The command line reports these in one line; subclasses say which.
    """
