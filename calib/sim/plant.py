"""The simulated plant: the physics the point-dipole model leaves out, as switchable effects.

One physics source for every simulated reading. The hidden truth (sensor gains, offsets,
misalignments, placement errors, the magnet's real moment and axis …) is drawn once from a
seed when the plant is built; readings are then produced sample by sample, as the QMC5883L
array would give them, through the same interface the firmware emulator serves over a serial
port (:meth:`Plant.sample_counts`), or batched over poses (:meth:`Plant.readings_at`).

The effects carry the names of the diagnosis' catalog (:mod:`pirnet.augmented`) where they
are the same physics; :mod:`calib.sim.effects` is the table between the two.

Frames:

* the *array frame* is the nominal one the dataset uses (sensor positions from the bench
  config); the real sensors sit where ``array_pose`` and ``sensor_position`` put them;
* the *body frame* is the tracked rigid body on the robot's tool, with its origin at the
  nominal magnet centre and +z along the nominal magnet axis; the real magnetic centre and
  axis differ by ``magnet_offset`` and ``magnetization_tilt``;
* the tracker frame maps to the nominal array frame through the configured registration.

Fields: the magnet through :mod:`pirnet.finite_magnet` (magpylib) when ``finite_size`` is on
(ring, cylinder or stack), else the one point-dipole model of :mod:`pirnet.dipole`;
ferromagnetic objects are induced dipoles (moment ∝ the field at the object), also through
:mod:`pirnet.dipole`.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable

import numpy as np

from calib.config.sim import QMC5883L_RANGES, EffectConfig
from pirnet.dipole import dipole_field
from pirnet.finite_magnet import finite_magnet_field, has_finite_model
from pirnet.geometry import MU0, MagnetSpec, SensorArray
from pirnet.pose import axis_to_quat, matrix_to_quat, quat_to_matrix, rotvec_to_matrix
from pirnet.rigid import Transform


def _small_rotation(rng, sigma_rad: float) -> np.ndarray:
    return rotvec_to_matrix(rng.normal(scale=sigma_rad, size=3))


def _turned(axis: np.ndarray, rotvec: np.ndarray) -> np.ndarray:
    """``axis`` turned by ``|rotvec|`` about ``rotvec``'s direction made perpendicular to it."""
    angle = float(np.linalg.norm(rotvec))
    if angle == 0.0:
        return axis
    d = rotvec - np.dot(rotvec, axis) * axis
    if np.linalg.norm(d) < 1e-12 * angle:  # along the axis: any perpendicular will do
        d = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    return rotvec_to_matrix(d / np.linalg.norm(d) * angle) @ axis


def body_rotation(axis: np.ndarray) -> np.ndarray:
    """Body → array rotation (..., 3, 3) that puts the body's +z on ``axis`` (..., 3) by the
    shortest arc: how the plant places a body given only a magnet pose."""
    return quat_to_matrix(axis_to_quat(np.asarray(axis, float)))


class Plant:
    """A simulated bench's physics, drawn from ``seed``; thread-safe sample production.

    ``tracker_to_array`` is the tracker registration (``p_array = R p_tracker + t``). The
    hidden truth is in attributes, each effect's part on its own (zero or identity when the
    effect is off): ``sensor_displacement``, ``misalignment``, ``array_error`` (a Transform)
    and the resulting ``true_positions`` / ``true_rotations``; ``gain``, ``offset``,
    ``offset_tempco``, ``cross_axis``, ``cubic``, ``shear``; ``moment_factor``, ``magnet_axis_body``,
    ``multipole_fraction``, ``multipole_offset_body``,
    ``magnet_offset_body``; ``background_T``, ``background_drift_T_per_s``.
    :mod:`calib.sim.effects` maps them onto the catalog's parameters.

    ``run`` numbers the runs of one bench: the same hidden truth (from ``seed``), each run
    its own sensor noise (run 0 is the plant as before runs were numbered).

    ``magnet_error_body`` is the magnet's hidden registration error in the body frame
    (:mod:`calib.sim.world`): the magnetic centre moves by its translation and the axis turns
    by its rotation's angle (about the rotation's axis made perpendicular to the magnet's, so
    that the axis turns by the full angle), on top of ``magnet_offset`` and
    ``magnetization_tilt``."""

    def __init__(self, array: SensorArray, magnet: MagnetSpec, effects: EffectConfig | None = None,
                 *, seed: int = 0, range_gauss: int = 8, tracker_to_array: Transform | None = None,
                 magnet_error_body: Transform | None = None, run: int = 0) -> None:
        if range_gauss not in QMC5883L_RANGES:
            raise ValueError(f"range_gauss must be 2 or 8, got {range_gauss}")
        if tracker_to_array is not None and not isinstance(tracker_to_array, Transform):
            raise TypeError(f"tracker_to_array must be a pirnet.rigid.Transform, got {type(tracker_to_array).__name__}")
        self.array = array
        self.magnet = magnet
        self.effects = effects or EffectConfig()
        self.seed = seed
        self.range_code, self.full_scale_T, self.lsb_T = QMC5883L_RANGES[range_gauss]
        self.n_sensors = array.n
        self.tracker_to_array = tracker_to_array if tracker_to_array is not None else Transform()
        self.magnet_error_body = magnet_error_body if magnet_error_body is not None else Transform()
        self._lock = threading.RLock()
        self._draw_truth(np.random.default_rng(seed))
        # run k of the same bench: the same hidden truth, its own noise
        self._noise_rng = np.random.default_rng([seed, 1] if run == 0 else [seed, 1, int(run)])
        self.time_s = 0.0
        self._body_R = np.eye(3)
        self._body_t = np.array([0.0, 0.0, 0.5])
        self._static = None  # cached magnet + static ferromagnetic field for the current pose
        self.magnet_present = True  # False: the magnet is off the tool (background captures)
        # a body moving on the plant's clock (follow): pose_at(t_s - start) from start on
        self._pose_at: BodyPath | None = None
        self._follow_start_s = math.inf

    # ---------------------------------------------------------------- the hidden truth
    def _draw_truth(self, rng) -> None:
        e, N = self.effects, self.array.n
        pos = self.array.positions.copy()
        R = self.array.rotation_stack.copy()
        # each draw happens whether or not the effect is on, so switching one effect does
        # not change the others' values
        d_pos = rng.normal(scale=e["sensor_position"]["sigma_m"], size=(N, 3))
        mis = np.stack([_small_rotation(rng, math.radians(e["sensor_misalignment"]["sigma_deg"]))
                        for _ in range(N)])
        gain = 1.0 + rng.normal(scale=e["sensor_gain"]["sigma"], size=(N, 3))
        offset = rng.normal(scale=e["sensor_offset"]["sigma_T"], size=(N, 3))
        off_tc = rng.normal(scale=e["temperature_drift"]["offset_tempco_T_per_K"], size=(N, 3))
        arr_R = _small_rotation(rng, math.radians(e["array_pose"]["sigma_deg"]))
        arr_t = rng.normal(scale=e["array_pose"]["sigma_m"], size=3)
        m_err = rng.normal(scale=e["moment_scale"]["sigma"])
        if math.isfinite(e["moment_scale"]["value"]):
            m_err = float(e["moment_scale"]["value"])
        tilt_dir = rng.uniform(0.0, 2.0 * math.pi)
        tilt = math.tan(math.radians(e["magnetization_tilt"]["angle_deg"])) * np.array(
            [math.cos(tilt_dir), math.sin(tilt_dir)])
        m_off = rng.normal(scale=e["magnet_offset"]["sigma_m"], size=3)
        drift_dir = rng.normal(size=3)
        drift_dir /= np.linalg.norm(drift_dir)
        cross = rng.normal(scale=e["cross_axis_nonlinearity"]["coefficient"], size=(N, 3))
        # drawn after every older effect's: a bench file of before keeps its hidden truth
        cubic = rng.normal(scale=e["chip_cubic_response"]["sigma"], size=(N, 3))
        shear = rng.normal(scale=math.radians(e["chip_nonorthogonality"]["sigma_deg"]), size=(N, 3))
        mp_dir = rng.uniform(0.0, 2.0 * math.pi)
        self.sensor_displacement = d_pos if e.on("sensor_position") else np.zeros((N, 3))
        self.misalignment = mis if e.on("sensor_misalignment") else np.broadcast_to(np.eye(3), (N, 3, 3)).copy()
        self.array_error = Transform(arr_R, arr_t) if e.on("array_pose") else Transform()
        pos = pos + self.sensor_displacement
        R = np.einsum("nij,njk->nik", R, self.misalignment)
        self.true_positions = self.array_error.apply(pos)
        self.true_rotations = np.einsum("ij,njk->nik", self.array_error.R, R)
        self.gain = gain if e.on("sensor_gain") else np.ones((N, 3))
        self.offset = offset if e.on("sensor_offset") else np.zeros((N, 3))
        self.offset_tempco = (off_tc if (e.on("temperature_drift") and e.on("sensor_offset"))
                              else np.zeros((N, 3)))
        self.moment_factor = 1.0 + (m_err if e.on("moment_scale") else 0.0)
        t_axis = np.array([tilt[0], tilt[1], 1.0]) if e.on("magnetization_tilt") else np.array([0, 0, 1.0])
        self.magnet_axis_body = _turned(t_axis / np.linalg.norm(t_axis), self.magnet_error_body.rotvec)
        self.magnet_offset_body = (m_off if e.on("magnet_offset") else np.zeros(3)) + self.magnet_error_body.t
        self.cross_axis = cross if e.on("cross_axis_nonlinearity") else np.zeros((N, 3))
        self.cubic = cubic if e.on("chip_cubic_response") else np.zeros((N, 3))
        # S_i symmetric with zero diagonal (xy, yz, zx): a shear of the chip's axes, which no
        # rotation (misalignment) and no per-axis gain can make
        S = np.zeros((N, 3, 3))
        if e.on("chip_nonorthogonality"):
            for k, (a, b) in enumerate(((0, 1), (1, 2), (2, 0))):
                S[:, a, b] = S[:, b, a] = shear[:, k]
        self.shear = S
        mp = e["magnet_multipole"]
        # two satellite moments ±ε·m at ±d (body frame, perpendicular to the nominal axis): a
        # magnetisation stronger on one side of the magnet than the other; the moment and the
        # centre unchanged, a quadrupole added
        self.multipole_fraction = float(mp["fraction"]) if e.on("magnet_multipole") else 0.0
        self.multipole_offset_body = float(mp["separation_m"]) * np.array([math.cos(mp_dir), math.sin(mp_dir), 0.0])
        bg = e["background"]
        self.background_T = np.asarray(bg["field_T"], float) if e.on("background") else np.zeros(3)
        self.background_drift_T_per_s = (drift_dir * bg["drift_T_per_h"] / 3600.0
                                         if e.on("background") else np.zeros(3))

    # ---------------------------------------------------------------- robot / tracker side
    def set_body_pose_array(self, R: np.ndarray, t: np.ndarray) -> None:
        """Where the tracked body is (body → array frame), as the robot has put it. Ends a
        :meth:`follow`: the body stays here from now on."""
        with self._lock:
            self._body_R = np.asarray(R, float).copy()
            self._body_t = np.asarray(t, float).copy()
            self._static = None
            self._pose_at, self._follow_start_s = None, math.inf

    def follow(self, pose_at: BodyPath, *, start_s: float | None = None, lead_s: float | None = None) -> float:
        """Move the body on the plant's clock: a reading sampled at ``t_s >= start`` (the
        firmware emulator's :meth:`sample_counts`, :meth:`ideal_reading`, …) sees the body at
        ``pose_at(t_s - start)`` — ``(R (3, 3), t (3,))``, body → array frame —, a reading
        before ``start`` sees it where it was. The tracker sees the same motion
        (:meth:`body_pose_at`, :meth:`tracker_clock`).

        The start is ``start_s``; with ``lead_s``, at least ``lead_s`` after the last reading
        already produced (:attr:`time_s`), decided under the plant's lock (the emulator's
        thread cannot slip a reading in between). A start at or before a reading already
        produced is refused (ValueError): that reading saw the body at rest. Returns the
        start. The motion ends with :meth:`set_body_pose_array` (or :meth:`hold`)."""
        if start_s is None and lead_s is None:
            raise ValueError("Plant.follow: give start_s, lead_s or both")
        with self._lock:
            now = self.time_s
            start = -math.inf if start_s is None else float(start_s)
            if lead_s is not None:
                start = max(start, now + float(lead_s))
            if not math.isfinite(start) or start <= now:
                raise ValueError(f"Plant.follow: start {start:.6f} s is not after the last reading "
                                 f"produced ({now:.6f} s)")
            self._pose_at, self._follow_start_s = pose_at, start
            self._static = None
            return start

    @property
    def following(self) -> bool:
        """True while the body moves on the plant's clock (:meth:`follow`)."""
        return self._pose_at is not None

    def hold(self, t_s: float | None = None) -> float:
        """End a :meth:`follow`: the body stays where the motion has it at ``t_s`` (default:
        the last reading produced), for every later reading. Returns that time."""
        with self._lock:
            t_s = self.time_s if t_s is None else float(t_s)
            R, t = self.body_pose_at(t_s)
            self.set_body_pose_array(R, t)
            return t_s

    def body_pose_at(self, t_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The body pose (R (3, 3), t (3,), body → array frame) at ``t_s`` on the plant's
        clock (None: where it is now, the pose at rest or the last reading's)."""
        with self._lock:
            if self._pose_at is not None:
                if t_s is None:
                    t_s = self.time_s
                if t_s >= self._follow_start_s:
                    R, t = self._pose_at(float(t_s) - self._follow_start_s)
                    return np.asarray(R, float), np.asarray(t, float)
            return self._body_R.copy(), self._body_t.copy()

    def tracker_clock(self, lag_s: float = 0.0) -> TrackerClock:
        """The plant as a tracker on its own clock sees it: see :class:`TrackerClock`."""
        return TrackerClock(self, lag_s)

    def set_magnet_pose_array(self, pose6) -> None:
        """Put the body so that its nominal magnet pose is ``pose6`` (roll: shortest arc)."""
        pose6 = np.asarray(pose6, float)
        self.set_body_pose_array(body_rotation(pose6[3:6]), pose6[:3])

    def set_magnet_present(self, present: bool) -> None:
        """Put the magnet on the tool, or take it off (for a background capture)."""
        with self._lock:
            self.magnet_present = bool(present)
            self._static = None

    def body_pose_tracker(self, t_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The body pose in the tracker frame (position, quaternion w-first), now or at
        ``t_s`` on the plant's clock (:meth:`body_pose_at`)."""
        R, t = self.body_pose_at(t_s)
        array_to_tracker = self.tracker_to_array.inverse()
        return array_to_tracker.apply(t), matrix_to_quat(array_to_tracker.R @ R)

    def body_quat_array(self) -> np.ndarray:
        """The body's orientation in the array frame (w first)."""
        with self._lock:
            return matrix_to_quat(self._body_R)

    def nominal_pose(self) -> np.ndarray:
        """The body's nominal magnet pose in the array frame (what a perfect tracker reports)."""
        with self._lock:
            return np.r_[self._body_t, self._body_R[:, 2]]

    def true_magnet_pose(self) -> np.ndarray:
        """The real magnetic centre and axis, in the nominal array frame."""
        with self._lock:
            return self._true_magnet_poses(self._body_R, self._body_t)

    def _true_magnet_poses(self, body_R: np.ndarray, body_t: np.ndarray) -> np.ndarray:
        """Real magnetic centres and axes (..., 6) of bodies at (body_R (..., 3, 3), body_t (..., 3))."""
        centre = body_t + body_R @ self.magnet_offset_body
        return np.concatenate([centre, body_R @ self.magnet_axis_body], axis=-1)

    # ---------------------------------------------------------------- fields (batched over poses)
    def temperature_C(self, t_s: float) -> float:
        p = self.effects["temperature_drift"]
        if not self.effects.on("temperature_drift"):
            return float(p["start_C"])
        return float(p["start_C"] + p["rate_C_per_h"] * t_s / 3600.0)

    def _magnet_field(self, mposes: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Field of the real magnet (room temperature) at ``points`` (K, 3), array frame,
        for magnet poses (P, 6): (P, K, 3)."""
        if self.effects.on("finite_size") and has_finite_model(self.magnet):
            return finite_magnet_field(self.magnet, mposes, points, self.moment_factor)
        return dipole_field(mposes, points, self.magnet.nominal_moment_Am2 * self.moment_factor)

    def _induced(self, b_ext: np.ndarray, where, volume: float) -> np.ndarray:
        """Field (P, N, 3) at the real sensors of a ferromagnetic body at ``where`` in the
        fields ``b_ext`` (P, 3): induced dipoles m = 3V (µr−1)/(µr+2) · B_ext/µ0 → 3V·B_ext/µ0
        for steel (µr ≫ 1)."""
        m = 3.0 * volume * b_ext / MU0
        mag = np.linalg.norm(m, axis=-1)
        axis = np.where(mag[:, None] > 0, m / np.where(mag > 0, mag, 1.0)[:, None], [0.0, 0.0, 1.0])
        src = np.concatenate([np.broadcast_to(np.asarray(where, float), axis.shape), axis], axis=-1)
        return dipole_field(src, self.true_positions, mag)

    def _multipole_field(self, mposes: np.ndarray, body_R: np.ndarray, points: np.ndarray) -> np.ndarray:
        """The field (P, K, 3) at ``points`` of the magnet's non-uniform magnetisation: moments
        ±ε·m along the axis at ±R_body·d from the magnetic centre."""
        m = self.magnet.nominal_moment_Am2 * self.moment_factor * self.multipole_fraction
        d = np.einsum("pij,j->pi", np.asarray(body_R, float).reshape(-1, 3, 3), self.multipole_offset_body)
        plus = np.concatenate([mposes[:, :3] + d, mposes[:, 3:6]], axis=-1)
        minus = np.concatenate([mposes[:, :3] - d, mposes[:, 3:6]], axis=-1)
        return dipole_field(plus, points, m) - dipole_field(minus, points, m)

    def _static_field(self, mposes: np.ndarray, body_R: np.ndarray | None = None) -> np.ndarray:
        """Magnet + what it induces in the static ferromagnetic part, at the real sensors,
        array frame, room temperature: (P, N, 3). ``body_R`` (P, 3, 3): the bodies'
        rotations, for the roll-dependent multipole (None: placed by the shortest arc)."""
        B = self._magnet_field(mposes, self.true_positions)
        if self.multipole_fraction:
            R = body_rotation(mposes[:, 3:6]) if body_R is None else body_R
            B = B + self._multipole_field(mposes, R, self.true_positions)
        if self.effects.on("ferromagnetic"):
            p = self.effects["ferromagnetic"]
            where = np.asarray(p["position_m"], float)
            B = B + self._induced(self._magnet_field(mposes, where[None])[:, 0], where, float(p["volume_m3"]))
        return B

    def _field(self, static: np.ndarray, mposes: np.ndarray | None, t_s: float) -> np.ndarray:
        """True field (P, N, 3) at the real sensors at time ``t_s`` from the static field of
        the magnets at ``mposes`` (None: the magnet is off the tool)."""
        e = self.effects
        B = static
        if e.on("temperature_drift"):
            dT = self.temperature_C(t_s) - e["temperature_drift"]["start_C"]
            # remanence tempco scales the magnet (and what it induces)
            B = B * (1.0 + e["temperature_drift"]["magnet_tempco_per_K"] * dT)
        B = B + self.background_T + self.background_drift_T_per_s * t_s
        if e.on("ferromagnetic"):
            # the background field's own induced part is static (part of the background)
            p = e["ferromagnetic"]
            B = B + self._induced(self.background_T[None], p["position_m"], float(p["volume_m3"]))
        if e.on("moving_ferromagnetic") and mposes is not None:
            p = e["moving_ferromagnetic"]
            t0, t1 = p["t_start_s"], p["t_end_s"]
            if t0 <= t_s <= t1:
                f = (t_s - t0) / max(t1 - t0, 1e-9)
                where = (1 - f) * np.asarray(p["start_m"], float) + f * np.asarray(p["end_m"], float)
                b_ext = self._magnet_field(mposes, where[None])[:, 0] + self.background_T
                B = B + self._induced(b_ext, where, float(p["volume_m3"]))
        return B

    def _sensor_model(self, B: np.ndarray, t_s: float) -> np.ndarray:
        """Sensor outputs (P, N, 3) before noise and ADC, each sensor's own axes, of the
        fields ``B`` (P, N, 3) at the real sensors, array frame."""
        e = self.effects
        out = self.gain * np.einsum("nji,pnj->pni", self.true_rotations, B)
        fs = self.full_scale_T
        if e.on("saturation"):
            x = out / fs
            out = out * (1.0 - e["saturation"]["knee"] * x * x)
        if e.on("cross_axis_nonlinearity"):
            out = out + self.cross_axis * np.roll(out, -1, axis=-1) * np.roll(out, -2, axis=-1) / fs
        if e.on("chip_nonorthogonality"):
            out = out + np.einsum("nab,pnb->pna", self.shear, out)
        if e.on("chip_cubic_response"):
            out = out + self.cubic * out ** 3 / fs ** 2
        out = out + self.offset
        if e.on("temperature_drift"):
            out = out + self.offset_tempco * (self.temperature_C(t_s) - e["temperature_drift"]["start_C"])
        return out

    def field_array_frame(self, t_s: float) -> np.ndarray:
        """True field at the real sensors (N, 3), array frame, at time ``t_s`` (with the body
        where :meth:`follow` has it at ``t_s``)."""
        with self._lock:
            if not self.magnet_present:
                return self._field(np.zeros((1, self.n_sensors, 3)), None, t_s)[0]
            if self._pose_at is not None and t_s >= self._follow_start_s:
                R, t = self.body_pose_at(t_s)
                mpose = self._true_magnet_poses(R, t)[None]
                return self._field(self._static_field(mpose, R[None]), mpose, t_s)[0]
            mpose = self.true_magnet_pose()[None]
            if self._static is None:
                self._static = self._static_field(mpose, self._body_R[None])
            return self._field(self._static, mpose, t_s)[0]

    def ideal_reading(self, t_s: float) -> np.ndarray:
        """Sensor-model output before noise and ADC (N, 3) tesla, each sensor's own axes."""
        return self._sensor_model(self.field_array_frame(t_s)[None], t_s)[0]

    def field_free_reading(self, t_s: float = 0.0) -> np.ndarray:
        """The noise-free reading (N, 3) with the magnet off the tool at ``t_s``: what a
        background capture removes (the background, its induced part, the offsets)."""
        return self._sensor_model(self._field(np.zeros((1, self.n_sensors, 3)), None, t_s), t_s)[0]

    def readings_at(self, poses: np.ndarray, t_s: float = 0.0, *, body_R: np.ndarray | None = None) -> np.ndarray:
        """Noise-free readings (P, N, 3) — :meth:`ideal_reading` at ``t_s`` — with the body
        placed at each nominal magnet pose of ``poses`` (P, 6) as :meth:`set_magnet_pose_array`
        places it, or with the body rotations ``body_R`` (P, 3, 3) (the roll a robot gives it;
        their third columns are then the axes, and ``poses[:, 3:]`` is not used); batched, and
        the plant's own pose is left alone."""
        poses = np.asarray(poses, float).reshape(-1, 6)
        R = body_rotation(poses[:, 3:6]) if body_R is None else np.asarray(body_R, float).reshape(-1, 3, 3)
        mposes = self._true_magnet_poses(R, poses[:, :3])
        return self._sensor_model(self._field(self._static_field(mposes, R), mposes, t_s), t_s)

    def sample_counts(self, t_s: float) -> tuple[np.ndarray, np.ndarray, float]:
        """One frame as the MCU reads it: int16 counts (N, 3), OVL flags (N,), board °C."""
        with self._lock:  # one step: a follow() starting after time_s never misses this reading
            b = self.ideal_reading(t_s)
            self.time_s = max(self.time_s, float(t_s))
            if self.effects.on("sensor_noise"):
                b = b + self._noise_rng.normal(scale=self.effects["sensor_noise"]["sigma_T"], size=b.shape)
        counts = b / self.lsb_T
        if self.effects.on("adc"):
            fs = self.full_scale_T / self.lsb_T
            over = np.any(np.abs(counts) > fs, axis=1)
            counts = np.clip(np.rint(counts), -fs, fs)
        else:
            over = np.zeros(self.n_sensors, dtype=bool)
            counts = np.clip(np.rint(counts), -32768, 32767)
        return counts.astype(np.int16), over, self.temperature_C(t_s)

    def sample_tesla(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """A reading converted to tesla as the host does (N, 3), and the OVL flags."""
        counts, over, _ = self.sample_counts(t_s)
        return counts.astype(np.float64) * self.lsb_T, over


#: a body's motion: time since the motion started (s) -> (R (3, 3), t (3,)), body -> array frame
BodyPath = Callable[[float], tuple[np.ndarray, np.ndarray]]


class TrackerClock:
    """The plant seen by an optical tracker on its own clock, in the duck type
    :class:`~calib.bench.devices.tracker.sim.SimTracker` reads (``time_s``,
    ``body_pose_tracker()``).

    At one instant the tracker's clock reads ``t_tracker = t_plant + lag_s`` (the plant's
    clock is the array's: the firmware emulator samples the plant at its frame times). The
    caller sets the tracker-clock instant of the next sample in :attr:`time_s`;
    :meth:`body_pose_tracker` is the body at that instant, i.e. at ``time_s - lag_s`` on the
    plant's clock, on the motion :meth:`Plant.follow` gives it.
    """

    def __init__(self, plant: Plant, lag_s: float = 0.0) -> None:
        self.plant = plant
        self.lag_s = float(lag_s)
        if not math.isfinite(self.lag_s):
            raise ValueError(f"TrackerClock: lag_s must be finite, got {lag_s}")
        self.time_s = plant.time_s + self.lag_s

    def body_pose_tracker(self) -> tuple[np.ndarray, np.ndarray]:
        return self.plant.body_pose_tracker(self.time_s - self.lag_s)
