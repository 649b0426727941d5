"""The ``calib`` script (and ``python -m calib``): the command line, with a Ctrl-C during its
start (importing typer, numpy, torch, h5py takes seconds) ending it as one anywhere else does
— one line, exit 130 — instead of a traceback of the import, and a Ctrl-C once the command
has ended (while the interpreter shuts down, which takes a few hundred milliseconds with torch
loaded) changing nothing: the command's own exit code, not death by SIGINT. This module
imports nothing heavy before the ``try``.

Before this module runs, the interpreter's own start (its first tens of milliseconds: the
runtime, then ``site`` and the ``.pth`` files of the installed packages) is Python's: a Ctrl-C
then ends it as Python does, before any handler of ours can exist."""

import atexit
import os
import signal
import sys


def _started() -> None:
    sys.stderr.write("interrupted (Ctrl-C) while starting: nothing done\n")
    sys.stderr.flush()
    # nothing was opened or written; a plain exit would let CPython, which saw the
    # KeyboardInterrupt in the import machinery, end by SIGINT instead of 130
    os._exit(130)


def _ended(code: int) -> None:
    """The command has ended and said so: a Ctrl-C from now on ends the process at once with
    that code (everything it wrote is published), and once the interpreter stops running
    Python code (it restores SIGINT's default before tearing the modules down) it is ignored."""

    signal.signal(signal.SIGINT, lambda signum, frame: exit_now(code))


def exit_now(code: int) -> None:
    """End the process at once with ``code``, after publishing what stdout and stderr hold
    (no exit callbacks, no teardown)."""
    for s in (sys.stdout, sys.stderr):
        try:
            s.flush()
        except Exception:
            pass
    os._exit(code)


def main() -> None:
    # registered first, so run last of the exit callbacks: what follows them is the
    # interpreter's teardown, where no Python handler runs
    atexit.register(signal.signal, signal.SIGINT, signal.SIG_IGN)
    from calib.interrupts import deliver_swallowed_interrupts  # light: no numpy, no torch

    deliver_swallowed_interrupts()  # a Ctrl-C swallowed by an import's callback is not lost
    # while the command line is imported a Ctrl-C ends the start at once instead of raising
    # KeyboardInterrupt inside an import (numpy turns one raised in its C initialisation into
    # "ImportError: numpy._core.multiarray failed to import"); nothing is written yet
    signal.signal(signal.SIGINT, lambda signum, frame: _started())
    try:
        from calib.cli import app

        signal.signal(signal.SIGINT, signal.default_int_handler)  # the commands' own Ctrl-C from here
        code = app()  # typer: a Ctrl-C inside the command line is its exit 130, said by the command
    except KeyboardInterrupt:  # before the command line took over: building it
        _started()
    except SystemExit as e:  # the command's end (typer exits by SystemExit)
        code = e.code
    _ended(code if isinstance(code, int) else (0 if code is None else 1))
    sys.exit(code)


if __name__ == "__main__":
    main()
