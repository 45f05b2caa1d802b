"""The console script's entry: signal handlers first, then the command line.

Importing :mod:`jointlimit.cli` loads NumPy, and running a command loads MuJoCo, JAX and
numba: a second or more in which a Ctrl-C would otherwise land inside an import and end
in a traceback (or leave an extension module half initialised). :func:`main` installs
handlers for SIGINT and SIGTERM before anything costly is imported; each writes one line
to stderr and ends the process at once with 130 or 143. :func:`jointlimit.cli.main`
replaces them with its own while a command runs (those also remove unfinished outputs)
and puts these back when it returns, so a signal landing after the outputs are in place
still ends the process with one line and the signal's status.

Before the handlers are in place this module imports only ``os``, ``sys`` and
``_signal`` (loaded at every Python start; ``signal`` itself would import ``enum``), and
``jointlimit/__init__`` imports nothing costly either.
"""

from __future__ import annotations

import _signal
import os
import sys

__all__ = ["main"]


_COMMAND = ["jointlimit"]  # the command being run, for the line


def _interrupted(signum, frame) -> None:
    name = "SIGINT" if signum == _signal.SIGINT else "SIGTERM"
    try:
        os.write(2, f"{_COMMAND[0]}: interrupted ({name})\n".encode())
    except OSError:
        pass
    os._exit(128 + signum)


def install() -> None:
    """Install the start-up handlers (where the signals are not ignored, and only in the
    main thread)."""
    words = sys.argv[1:2]
    if words and not words[0].startswith("-"):
        _COMMAND[0] = f"jointlimit {words[0]}"
    for s in (_signal.SIGINT, _signal.SIGTERM):
        try:
            if _signal.getsignal(s) is not _signal.SIG_IGN:  # a background job stays so
                _signal.signal(s, _interrupted)
        except ValueError:  # not the main thread
            return


def _standard_fds() -> None:
    """Descriptors 0, 1 and 2 open, onto ``/dev/null`` where the process started with
    one closed (``jointlimit ... >&-``): a file the command opens would otherwise take
    the number, and what is printed would go into it. Python leaves ``sys.stdout`` (or
    ``sys.stderr``) None then; they get a writer on the new descriptor."""
    for fd in (0, 1, 2):
        try:
            os.fstat(fd)
        except OSError:
            try:
                nul = os.open(os.devnull, os.O_RDWR)  # the lowest free number: fd
                if nul != fd:
                    os.dup2(nul, fd)
                    os.close(nul)
            except OSError:
                pass
    for name, fd in (("stdout", 1), ("stderr", 2)):
        if getattr(sys, name) is None:
            try:
                setattr(sys, name, open(fd, "w", closefd=False))  # noqa: SIM115
            except OSError:
                pass


class _Stdout:
    """``sys.stdout`` whose write errors (a full device, an I/O error) are the library's
    :class:`~jointlimit.errors.OutputStreamError`, which the command line reports in one
    line, rather than an ``OSError`` from inside a ``print`` (a traceback). A broken pipe
    stays a ``BrokenPipeError`` (the reader went away: the command stops quietly)."""

    def __init__(self, stream):
        self._stream = stream

    def _guarded(self, call, *args):
        try:
            return call(*args)
        except BrokenPipeError:
            raise
        except OSError as exc:
            from .errors import OutputStreamError

            raise OutputStreamError(
                f"cannot write to standard output: {exc.strerror or exc}"
            ) from None

    def write(self, text):
        return self._guarded(self._stream.write, text)

    def flush(self):
        return self._guarded(self._stream.flush)

    def __getattr__(self, name):
        return getattr(self._stream, name)


def main() -> None:
    """Run the ``jointlimit`` command line with the signals handled from the start, and
    end the process with its exit status."""
    _standard_fds()
    install()
    import atexit

    from .cli import main as cli_main
    from .errors import OutputStreamError

    if sys.stdout is not None:
        sys.stdout = _Stdout(sys.stdout)
    rc = cli_main()
    # The process ends here, with the handlers still in place: first what was printed
    # goes out and the exit functions run, then the process exits without the
    # interpreter's teardown of JAX, numba and MuJoCo (a few tenths of a second in
    # which a signal would find no handler and end the process with no line).
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except OutputStreamError as exc:  # the report is lost: say so, as a failure
            try:
                os.write(2, f"{_COMMAND[0]}: error: {exc}\n".encode())
            except OSError:
                pass
            rc = 2
        except (OSError, ValueError):  # a closed pipe: nothing more can be said
            pass
    atexit._run_exitfuncs()
    os._exit(rc if isinstance(rc, int) else 1)


if __name__ == "__main__":
    main()
