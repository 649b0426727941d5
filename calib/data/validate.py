"""Checking an open ``pirnet-calib/1`` file against the format, listing every problem.

:func:`inspect_file` runs one check per part of the format (root attributes, array, magnet,
configurations, background, stream) and returns every problem found, one line each
(``<file>: <HDF5 path>: <what is wrong>``; an attribute is ``<object>@<name>``), the notes
about an interrupted run whose incomplete rows were ignored, and the parts it could load.
The datasets' shapes and types come from :data:`calib.data.schema.LAYOUT`.

Every independent problem is listed: a bad ``schema`` attribute is reported and the file is
checked as ``pirnet-calib/1`` all the same, a missing or broken dataset does not stop the
checks that do not need it, and a part HDF5 cannot read (a damaged file) is reported where
it is and the other parts are checked. A problem that is only a consequence of another (the
shape of a dataset against one that is missing) is not listed again.

The checks are in :mod:`calib.data.check_setup` (root attributes, ``/array``, ``/magnet``) and
:mod:`calib.data.check_readings` (``/configs``, ``/background``, ``/stream``); the file under
check, its findings and the words for a damaged object in :mod:`calib.data.checking`.
"""

from __future__ import annotations

import h5py

from calib.data.check_readings import check_background, check_configs, check_stream
from calib.data.check_setup import check_array, check_magnet, check_root
from calib.data.checking import CheckedFile, Findings, read_problem

CHECKS = (check_root, check_array, check_magnet, check_configs, check_background, check_stream)


def inspect_file(name: str, f: h5py.File) -> Findings:
    """Every problem of the open file ``f`` (named ``name`` in the messages), and its parts.
    A part HDF5 cannot read is reported where it is, and the other parts are still checked."""
    c = CheckedFile(name, f)
    try:
        list(f)  # the root group's links: when they cannot be read, no part can be found
    except Exception as e:
        c.bad("/", read_problem(e))
        return c.found
    for check in CHECKS:
        c.where = "/"
        try:
            check(c)
        except Exception as e:  # anything h5py/numpy raise on a damaged part
            c.bad(c.where, read_problem(e))
    return c.found
