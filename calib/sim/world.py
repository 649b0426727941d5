"""The simulated bench's true registrations: where the array really is for the robot and
the tracker, and how far the magnet is from where the bench file puts it in the body.

A bench file holds what the lab *believes* ([robot] array_in_base, [tracker.tracker_to_array],
[tracker.body_to_magnet]). On the simulated bench the truth may differ by hidden errors,
``[sim.registration_error] <name> = [translation_m, rotation_deg]``: each registration is
displaced by exactly that translation and rotation, in directions drawn from ``[sim] seed``
(docs/registration.md). The simulated devices see the truth; every command sees the file.

The errors apply to the registrations the file was built with. ``calib register`` edits the
registrations, so on its first edit it pins them in ``[sim.registration_error]``
(``base_to_array``, ``tracker_to_array``): the corrected file describes the same simulated
world, with better beliefs.

Frames: each error is a displacement in the array frame (origin at the array's centre), so
"2 mm / 1°" is what a point at the array centre moves and how much the frame turns:
``base_to_array_true = E_robot @ base_to_array_file``, ``tracker_to_array_true = E_tracker @
tracker_to_array_file``. The magnet's error is in the body frame: its centre is ``t`` further,
its axis turned by ``R`` (about an axis across the magnet's, so that the axis tilts by the full
angle), on top of the plant's ``magnet_offset`` and ``magnetization_tilt``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calib.config.bench import BenchConfig
from pirnet.pose import rotvec_to_matrix
from pirnet.rigid import Transform


@dataclass(frozen=True)
class SimWorld:
    """The true registrations of a simulated bench (see the module docstring)."""

    base_to_array: Transform  # where the robot really is for the array
    tracker_to_array: Transform  # where the tracker really is for the array
    magnet_error_body: Transform  # the magnet's hidden displacement in the body frame

    def robot_error(self, cfg: BenchConfig) -> Transform:
        """The displacement, array frame, between where the file's robot registration puts a
        point and where the robot really puts it: ``true @ file.inverse()``."""
        return self.base_to_array @ cfg.geometry.base_to_array.inverse()

    def tracker_error(self, cfg: BenchConfig) -> Transform:
        return self.tracker_to_array @ cfg.registration.tracker_to_array.inverse()


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _displacement(rng: np.random.Generator, size: tuple[float, float], *, across_z: bool = False) -> Transform:
    """A rigid displacement of exactly ``size`` = (translation m, rotation rad), directions
    from ``rng`` (drawn whatever the size, so one error's size does not move another's)."""
    t_dir, r_dir = _unit(rng), _unit(rng)
    if across_z:  # a rotation axis across z: the z axis tilts by the full angle
        r_dir = np.array([r_dir[0], r_dir[1], 0.0])
        r_dir /= np.linalg.norm(r_dir)
    return Transform(rotvec_to_matrix(r_dir * size[1]), t_dir * size[0])


def sim_world(cfg: BenchConfig) -> SimWorld:
    """The truth of the simulated bench ``cfg`` (``kind = "sim"``)."""
    if cfg.sim is None:
        raise ValueError(f"{cfg.path}: a real bench has no simulated truth")
    err, built = cfg.sim.registration_error, cfg.sim.as_built
    rng = np.random.default_rng([cfg.sim.seed, 15])  # its own stream: the plant's draws stay
    zero = (0.0, 0.0)
    e_robot = _displacement(rng, err.get("robot_array", zero))
    e_tracker = _displacement(rng, err.get("tracker_array", zero))
    e_magnet = _displacement(rng, err.get("body_magnet", zero), across_z=True)
    b2a = (Transform.from_pose6(built["base_to_array"]) if "base_to_array" in built
           else cfg.geometry.base_to_array)
    t2a = (Transform.from_pose6(built["tracker_to_array"]) if "tracker_to_array" in built
           else cfg.registration.tracker_to_array)
    return SimWorld(e_robot @ b2a, e_tracker @ t2a, e_magnet)
