"""Tracked rigid-body samples -> 5-DoF magnet poses in the array frame, through a
:class:`~calib.config.devices.Registration` (the config's ``[tracker]`` tables).

The registration is measured by ``calib register tracker-array`` (the pointer on the
array's fiducials, :func:`pirnet.rigid.fit_rigid`; or hand–eye) and corrected from a
diagnosis by ``calib register from-diagnosis`` (docs/registration.md).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from calib.bench.devices.tracker.base import RigidBodySample, TrackerLost, average_pose
from calib.config.devices import Registration


def magnet_pose_array(registration: Registration, sample: RigidBodySample) -> np.ndarray:
    """5-DoF magnet pose (6,) in the array frame; TrackerLost if the sample is invalid."""
    if not sample.valid:
        raise TrackerLost(
            f"tracker: sample of body {sample.body_id!r} is not valid (occluded); no magnet pose",
            body_id=sample.body_id,
        )
    return registration.magnet_pose_from(sample.position_m, sample.quat_wxyz)


def average_magnet_pose(registration: Registration,
                        samples: Iterable[RigidBodySample]) -> tuple[np.ndarray, np.ndarray]:
    """``(pose (6,), pose_std (6,))`` of a burst, array frame.

    The pose comes from the :func:`~calib.bench.devices.tracker.base.average_pose` mean body
    pose; ``pose_std`` is the sample standard deviation (ddof=1; zeros for one sample) of the
    per-sample 5-DoF poses, the dataset's ``pose_std`` field. Invalid samples are ignored;
    TrackerLost when none is valid.
    """
    samples = list(samples)
    avg = average_pose(samples)
    pose = registration.magnet_pose_from(avg.position_m, avg.quat_wxyz)
    good = [s for s in samples if s.valid]
    per = registration.magnet_pose_from(np.stack([s.position_m for s in good]),
                                        np.stack([s.quat_wxyz for s in good]))
    std = per.std(axis=0, ddof=1) if len(good) > 1 else np.zeros(6)
    return pose, std
