"""``python -m calib.cli``: the ``calib`` command line, through the same entry point as the
``calib`` script and ``python -m calib`` (:func:`calib.__main__.main`: its handling of a Ctrl-C
while the command line starts and once the command has ended)."""

from calib.__main__ import main

main()
