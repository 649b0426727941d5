"""A simulated optical tracker looking at a simulated plant."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from calib.bench.devices.tracker.base import (
    DEFAULT_LOST_AFTER_S,
    RigidBodySample,
    TrackerBase,
    TrackerError,
    check_window_args,
    invalid_sample,
    lost_error,
)
from calib.config.devices import Registration, integer, number
from pirnet.pose import quat_canonical, quat_mul, rotvec_to_quat


class SimTracker(TrackerBase):
    """A simulated optical tracker looking at a simulated plant.

    ``plant`` is duck-typed: ``plant.body_pose_tracker()`` returns the true body pose in the
    tracker frame ``(position (3,) m, quat_wxyz (4,))`` and ``plant.time_s`` its clock. Each
    sample adds Gaussian noise: ``noise_pos_m`` per axis to the position, and a rotation
    ``exp(delta)``, ``delta ~ N(0, noise_rot_rad^2 I)`` (body frame: ``q = q_true * q(delta)``).
    ``registration`` is the truth the simulated world was built with, kept for callers
    (``magnet_pose_array(sim.registration, sample)``).

    Faults: each sample is independently invalid with probability ``dropout_prob``; after
    ``lose_after_samples`` samples every sample is invalid (the body is lost), and
    :meth:`latest` raises TrackerLost once no valid sample occurs within ``lost_after_s`` of
    simulated frames. Nothing sleeps: ``read_window(duration_s=d)`` produces
    ``round(d * rate_hz)`` samples at once; ``system_time`` advances by 1/rate_hz per sample
    and never falls behind ``plant.time_s``; ``frame`` counts all samples.
    """

    system = "SimTracker"

    def __init__(self, plant: Any, registration: Registration | None = None, *,
                 noise_pos_m: float = 5e-5, noise_rot_rad: float = 5e-4, rate_hz: float = 380.0,
                 seed: int = 0, dropout_prob: float = 0.0, lose_after_samples: int | None = None,
                 body_id: str = "magnet", lost_after_s: float = DEFAULT_LOST_AFTER_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__()
        self.plant = plant
        self.registration = registration
        self.noise_pos_m = number(noise_pos_m, "SimTracker: noise_pos_m", lo=0.0)
        self.noise_rot_rad = number(noise_rot_rad, "SimTracker: noise_rot_rad", lo=0.0)
        self.rate_hz = number(rate_hz, "SimTracker: rate_hz", above=0.0)
        self.dropout_prob = number(dropout_prob, "SimTracker: dropout_prob", lo=0.0, hi=1.0)
        self.lose_after_samples = (None if lose_after_samples is None else
                                   integer(lose_after_samples, "SimTracker: lose_after_samples", lo=0))
        self.body_id = body_id
        self.lost_after_s = number(lost_after_s, "SimTracker: lost_after_s", above=0.0)
        self._clock = clock
        self._rng = np.random.default_rng(seed)
        self._count = 0
        self._t_next = -math.inf

    def connect(self) -> None:
        self._connected = True

    def close(self) -> None:
        self._connected = False

    def _check_body(self, body_id: str) -> None:
        if body_id != self.body_id:
            raise TrackerError(f"tracker: body {body_id!r} is not defined in the simulation "
                               f"(defined: {self.body_id})")

    def _sample(self, k: int = 0) -> RigidBodySample:
        frame = self._count
        self._count += 1
        # the tracker's own clock: frames 1/rate apart, catching up with the plant's clock
        # between windows (in a fast simulation the plant's clock runs ahead of ours)
        t_sys = max(self._t_next, float(self.plant.time_s))
        self._t_next = t_sys + 1.0 / self.rate_hz
        host = self._clock()
        lost = self.lose_after_samples is not None and frame >= self.lose_after_samples
        dropped = self.dropout_prob > 0 and self._rng.random() < self.dropout_prob
        # draw the noise regardless, so the noise stream does not depend on the faults
        dp = self._rng.normal(scale=self.noise_pos_m, size=3) if self.noise_pos_m else np.zeros(3)
        dr = self._rng.normal(scale=self.noise_rot_rad, size=3) if self.noise_rot_rad else np.zeros(3)
        if lost or dropped:
            return invalid_sample(self.body_id, host, t_sys, frame)
        p, q = self.plant.body_pose_tracker()
        p = np.asarray(p, float) + dp
        q = np.asarray(q, float)
        q = quat_mul(q / np.linalg.norm(q), rotvec_to_quat(dr))
        return RigidBodySample(host, t_sys, frame, self.body_id, p, quat_canonical(q / np.linalg.norm(q)), True)

    def latest(self, body_id: str) -> RigidBodySample:
        self._require(body_id)
        budget = max(1, int(math.ceil(self.lost_after_s * self.rate_hz)))
        for k in range(budget):
            s = self._sample(k)
            if s.valid:
                return s
        raise lost_error(body_id, budget / self.rate_hz)

    def read_window(self, body_id: str, duration_s: float | None = None,
                    n: int | None = None) -> list[RigidBodySample]:
        check_window_args(duration_s, n)
        self._require(body_id)
        count = n if n is not None else max(1, int(round(duration_s * self.rate_hz)))
        return [self._sample(k) for k in range(count)]
