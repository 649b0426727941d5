"""The one base of every error a user can act on (:class:`CalibError`).

A command that meets one prints its one-line message and exits with its ``exit_code`` (2: the
input, an option or a file is wrong); anything else is a defect and keeps its traceback. Each
step's own errors (a malformed dataset, mapping, checkpoint, physics file, table, ...) derive
from it, so the command line catches this one class (``calib.cli.common._user_errors``).
"""

from __future__ import annotations


class CalibError(Exception):
    """A problem the user can fix, said in one line; ``exit_code`` is what the command exits with."""

    exit_code = 2


class UserError(CalibError):
    """A refusal of the command line itself (an option, a combination of options)."""
