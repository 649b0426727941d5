"""Optical motion-capture ground truth (``docs/tracker.md``).

* :mod:`.base` -- :class:`~.base.RigidBodySample`, the errors, the :class:`~.base.Tracker`
  protocol, :func:`~.base.average_pose`;
* :mod:`.registration` -- tracked samples -> 5-DoF magnet poses in the array frame;
* :mod:`.stream` -- the thread-safe buffer behind the network adapters;
* :mod:`.nokov`, :mod:`.qualisys` -- the vendor adapters; :mod:`.sim` -- :class:`~.sim.SimTracker`;
* :mod:`.replay` -- CSV recording and :class:`~.replay.ReplayTracker`.

The configuration type (``Registration``) is in :mod:`calib.config.devices`.
"""
