"""The root of the project's exceptions.

Every error the library raises on purpose derives from :class:`Error`, so a caller (and
the command line) can catch the project's own failures and let a bug show as a bug.
Each area's error keeps the built-in base it had (``ValueError`` for a bad file,
``RuntimeError`` for a failed simulation), so existing ``except`` clauses still work.
"""

from __future__ import annotations

__all__ = ["Error", "ExperimentError", "OutputStreamError", "SimulationFailure"]


class Error(Exception):
    """Root of every exception that jointlimit raises on purpose."""


class SimulationFailure(Error, RuntimeError):
    """A simulation could not go on: a diverged state or a failing joint correction.

    The command line reports these in one line; subclasses say which.
    """


class ExperimentError(Error, ValueError):
    """A bad argument of an experiment (:mod:`jointlimit.experiments`): an unknown
    scenario, limiter or humanoid, too few steps or seeds, a scenario with no runs."""


class OutputStreamError(Error, RuntimeError):
    """The command line's standard output cannot be written (a full device, an I/O
    error): its report is lost, which the command says on stderr in one line."""
