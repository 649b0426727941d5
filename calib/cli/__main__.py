"""``python -m calib.cli``: the ``calib`` command line."""

import sys

from calib.cli import app

sys.exit(app())
