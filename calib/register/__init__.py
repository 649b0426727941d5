"""`calib register`: the bench's three registrations measured, checked and written back to
the bench file (docs/registration.md).

* :mod:`calib.register.touch` — the points: the operator (or, on the simulated bench, the
  simulated one) puts a probe on each fiducial, the devices say where it is;
* :mod:`calib.register.robot_array`, :mod:`calib.register.tracker_array`,
  :mod:`calib.register.from_diagnosis` — the three commands' fits;
* :mod:`calib.register.outcome` — what a fit found, and the one way it is written into a
  bench file (values, the record, the before/after).
"""

from calib.errors import CalibError


class RegistrationError(CalibError):
    """A registration that cannot be made or must not be written (too few points,
    collinear, a residual over the threshold, a diagnosis of other data); one line."""
