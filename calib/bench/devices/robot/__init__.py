"""The UR arm that carries the magnet (``docs/robot.md``).

* :mod:`.mapping` -- magnet pose <-> TCP pose, base <-> array frame, tilt;
* :mod:`.envelope` -- the safety checks of a plan and of each move (:class:`~.envelope.EnvelopeError`);
* :mod:`.faults` -- :class:`~.faults.RobotFault` and its subclasses (one-line message + hint);
* :mod:`.base` -- the :class:`~.base.Robot` protocol and :func:`~.base.execute_plan`;
* :mod:`.ur` -- :class:`~.ur.URRobot` over ur-rtde; :mod:`.sim` -- :class:`~.sim.SimRobot`.

The configuration types (``RobotGeometry``, ``SafetyEnvelope``) are in :mod:`calib.config.devices`.
"""
