"""The registrations' fits: fiducial point pairs (Kabsch, :func:`pirnet.rigid.fit_rigid`)
and the hand–eye loop (:func:`pirnet.handeye.fit_hand_eye`), with the checks that refuse a
result the points cannot support.

A point-pair fit is refused when fewer than 3 fiducials were touched, when they lie too
close to one line (:data:`MIN_LINE_SPREAD_M`: the rotation about it would be set by the
noise), or when the RMS residual exceeds the threshold (a fiducial touched wrongly, or
fiducial positions that are not the array's); the message names the worst fiducial.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from calib.bench.devices.robot.envelope import tcp_targets
from calib.bench.devices.tracker.base import average_pose
from calib.config.bench import BenchConfig
from calib.register import RegistrationError
from calib.register.touch import Touched
from pirnet.handeye import HandEyeFit, fit_hand_eye
from pirnet.pose import rotvec_to_matrix
from pirnet.rigid import Transform, fit_rigid

#: touched fiducials whose RMS distance from their best-fit line is under this (m) are
#: refused as collinear: with a touch error of ~0.05 mm the rotation about that line would be
#: uncertain by more than ~0.3°
MIN_LINE_SPREAD_M = 0.01


def fit_points(touched: Touched, device: str, max_rms_m: float, option: str) -> tuple[Transform, dict]:
    """The rigid transform taking the device's tip positions onto the fiducials (device →
    array), and the record of the fit; RegistrationError when refused."""
    K = len(touched.names)
    if K < 3:
        raise RegistrationError(f"{K} fiducials touched; a registration needs at least 3 that span a "
                                "plane; nothing written")
    P = touched.array_m - touched.array_m.mean(axis=0)
    line = float(np.linalg.svd(P, compute_uv=False)[1] / np.sqrt(K))
    if line < MIN_LINE_SPREAD_M:
        raise RegistrationError(f"the fiducials touched ({', '.join(touched.names)}) are collinear: they stray "
                                f"{line * 1e3:.2f} mm from one line (at least {MIN_LINE_SPREAD_M * 1e3:g} mm), so "
                                "the rotation about it is not determined; touch fiducials that span a plane; "
                                "nothing written")
    try:
        T, rms, res = fit_rigid(touched.device_m, touched.array_m)
    except ValueError as e:
        raise RegistrationError(f"{e}; nothing written") from None
    k = int(np.argmax(res))
    if rms > max_rms_m:
        raise RegistrationError(f"RMS residual {rms * 1e3:.3f} mm is over {option} {max_rms_m * 1e3:g}; worst "
                                f"fiducial {touched.names[k]} ({res[k] * 1e3:.3f} mm): touch it again, or check "
                                "its position in [fiducials]; nothing written")
    return T, {"rms_m": rms, "worst_m": float(res[k]), "worst_point": touched.names[k],
               "residuals_m": res.tolist(), **touched.record(device)}


def hand_eye_targets(cfg: BenchConfig, n: int, max_tilt_rad: float, seed: int = 0) -> np.ndarray:
    """``n`` TCP poses (base frame, UR pose vectors) for a hand–eye registration: the tool
    tilted by up to ``max_tilt_rad`` in every direction and turned about its axis by up to
    ±90°, around the middle of the envelope, every pose and the moves between them inside
    the envelope (EnvelopeError otherwise, before anything moves)."""
    env = cfg.envelope
    rng = np.random.default_rng([seed, 21])
    lo_z = max(env.z_m[0], env.min_clearance_m)
    centre = np.array([np.mean(env.x_m), np.mean(env.y_m), lo_z + 0.4 * (env.z_m[1] - lo_z)])
    half = np.array([0.3 * (env.x_m[1] - env.x_m[0]), 0.3 * (env.y_m[1] - env.y_m[0]),
                     0.15 * (env.z_m[1] - lo_z)])
    down = np.diag([1.0, -1.0, -1.0])
    poses = []
    for k in range(n):
        # tilt directions spread round the circle, sizes between half and all of the maximum
        phi = 2 * np.pi * k / n + rng.uniform(-0.3, 0.3)
        tilt = max_tilt_rad * rng.uniform(0.5, 1.0)
        spin = rng.uniform(-np.pi / 2, np.pi / 2)
        R = rotvec_to_matrix(tilt * np.array([np.cos(phi), np.sin(phi), 0.0])) @ down @ rotvec_to_matrix([0, 0, spin])
        p = centre + rng.uniform(-1.0, 1.0, 3) * half
        poses.append(Transform(R, p))
    return tcp_targets(poses, cfg.geometry, env, speed=cfg.speed_m_s, accel=cfg.accel_m_s2, what="hand-eye poses")


def record_hand_eye(robot: Any, tracker: Any, body_id: str, targets: np.ndarray, *, samples: int = 100,
                    progress: Callable[[int, int], None] | None = None) -> tuple[list[Transform], list[Transform], dict]:
    """Move through ``targets`` (each move checked against the envelope by the driver); at
    each, the robot's TCP pose and the body's mean pose over ``samples`` tracker samples.
    Returns (tcp_to_base, body_to_tracker, the record)."""
    tcp, body, scatter = [], [], []
    for k, target in enumerate(targets):
        robot.move_to(target)
        got = [s for s in tracker.read_window(body_id, n=samples) if s.valid]
        if len(got) < max(3, samples // 2):
            raise RegistrationError(f"hand-eye pose {k + 1}: the body {body_id!r} was seen in {len(got)} of "
                                    f"{samples} samples; is it visible from the tracker there? nothing written")
        avg = average_pose(got)
        tcp.append(Transform.from_pose6(robot.actual_tcp_pose()))
        body.append(Transform.from_quat(avg.quat_wxyz, avg.position_m))
        scatter.append(float(np.linalg.norm(avg.position_std_m)))
        if progress:
            progress(k + 1, len(targets))
    rec = {"n_points": len(tcp), "tcp_in_base": [T.to_pose6().tolist() for T in tcp],
           "body_in_tracker": [np.r_[T.t, T.quat_wxyz].tolist() for T in body],
           "body_scatter_m": scatter}  # the body's position scatter while each pose was read
    return tcp, body, rec


def fit_loop(tcp: list[Transform], body: list[Transform], max_rms_m: float, option: str) -> tuple[HandEyeFit, dict]:
    """The hand–eye fit, refused when degenerate or when its RMS residual is over the
    threshold (the worst pose named)."""
    try:
        fit = fit_hand_eye(tcp, body)
    except ValueError as e:
        raise RegistrationError(f"{e}; nothing written") from None
    k = int(np.argmax(fit.residuals_m))
    if fit.rms_m > max_rms_m:
        raise RegistrationError(f"hand-eye RMS residual {fit.rms_m * 1e3:.3f} mm is over {option} "
                                f"{max_rms_m * 1e3:g}; worst pose {k + 1} ({fit.residuals_m[k] * 1e3:.3f} mm): "
                                "was the body knocked on the tool, or the tracker moved? nothing written")
    return fit, {"rms_m": fit.rms_m, "rms_rad": fit.rms_rad, "worst_m": float(fit.residuals_m[k]),
                 "worst_point": f"pose {k + 1}", "residuals_m": fit.residuals_m.tolist(),
                 "residuals_rad": fit.residuals_rad.tolist(), "solver": fit.method,
                 "body_in_tcp": fit.body_to_tcp.to_pose6().tolist(),
                 "tracker_in_base": fit.tracker_to_base.to_pose6().tolist()}

