"""The ``calib`` script (and ``python -m calib``): the command line, with a Ctrl-C during its
start (importing typer, numpy, torch, h5py takes seconds) ending it as one anywhere else does
— one line, exit 130 — instead of a traceback of the import. This module imports nothing
heavy before the ``try``."""

import os
import sys


def main() -> None:
    try:
        from calib.cli import app

        code = app()  # typer: a Ctrl-C inside the command line is its exit 130, said by the command
    except KeyboardInterrupt:  # before the command line took over: importing it, building it
        sys.stderr.write("interrupted (Ctrl-C) while starting: nothing done\n")
        sys.stderr.flush()
        # nothing was opened or written; a plain exit would let CPython, which saw the
        # KeyboardInterrupt in the import machinery, end by SIGINT instead of 130
        os._exit(130)
    sys.exit(code)


if __name__ == "__main__":
    main()
