"""The simulated plant: the physics the point-dipole model leaves out, as switchable effects.

One physics source for every simulated reading. The hidden truth (sensor gains, offsets,
misalignments, placement errors, the magnet's real moment and axis …) is drawn once from a
seed when the plant is built; readings are then produced sample by sample, as the QMC5883L
array would give them, through the same interface the firmware emulator serves over a serial
port (:meth:`Plant.sample_counts`).

Frames:

* the *array frame* is the nominal one the dataset uses (sensor positions from the bench
  config); the real sensors sit where ``array_pose`` and ``sensor_position`` put them;
* the *body frame* is the tracked rigid body on the robot's tool, with its origin at the
  nominal magnet centre and +z along the nominal magnet axis; the real magnetic centre and
  axis differ by ``magnet_offset`` and ``magnetization_tilt``;
* the tracker frame maps to the nominal array frame through the configured registration.

Fields: the magnet through magpylib when ``finite_size`` is on (ring, cylinder or stack), else
the one point-dipole model of :mod:`pirnet.dipole`; soft-iron objects are induced dipoles
(moment ∝ the magnet's field at the object), also through :mod:`pirnet.dipole`.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pirnet.dipole import dipole_field
from pirnet.geometry import MU0, MagnetSpec, SensorArray
from pirnet.pose import axis_to_quat, quat_to_matrix, rotvec_to_matrix

GAUSS_T = 1e-4
QMC5883L_RANGES = {2: (0, 2 * GAUSS_T, GAUSS_T / 12000), 8: (1, 8 * GAUSS_T, GAUSS_T / 3000)}

#: effect name -> parameters and their defaults; the bench config's [sim.<name>] tables.
EFFECTS: dict[str, dict[str, Any]] = {
    "finite_size": {},
    "moment_error": {"sigma": 0.02, "value": math.nan},  # value: exact relative error (nan: drawn)
    "magnetization_tilt": {"angle_deg": 5.0},  # magnitude fixed, direction drawn
    "magnet_offset": {"sigma_m": 4e-4},
    "sensor_offset": {"sigma_T": 5e-6},
    "sensor_gain": {"sigma": 0.02},
    "sensor_misalignment": {"sigma_deg": 1.0},
    "sensor_position": {"sigma_m": 3e-4},
    "array_pose": {"sigma_m": 5e-4, "sigma_deg": 0.3},
    "ambient": {"field_T": [2.0e-5, 0.5e-5, -4.3e-5], "drift_T_per_h": 2e-7},
    "temperature": {"start_C": 23.0, "rate_C_per_h": 1.5, "magnet_tempco_per_K": -0.0012,
                    "offset_tempco_T_per_K": 3e-8},
    "soft_iron": {"position_m": [0.14, -0.03, -0.02], "volume_m3": 4e-6},
    "moving_soft_iron": {"start_m": [0.15, 0.10, 0.06], "end_m": [-0.05, 0.02, 0.06],
                         "t_start_s": 0.0, "t_end_s": 10.0, "volume_m3": 6e-6},
    "sensor_noise": {"sigma_T": 2.5e-7},
    "adc": {},  # quantization to the LSB and saturation at full scale, with the OVL flag
    "saturation": {"knee": 0.1},  # soft compression near full scale: x (1 − knee (x/FS)²)
    # outside the diagnosis' catalog, to check that it reports what it cannot explain:
    "cross_axis_nonlinearity": {"coefficient": 0.05},  # b_a += k b_b b_c / FS, k per sensor
}

#: effects that are on in the default (realistic) bench
DEFAULT_ON = {
    "finite_size", "moment_error", "magnetization_tilt", "magnet_offset", "sensor_offset",
    "sensor_gain", "sensor_misalignment", "sensor_position", "array_pose", "ambient",
    "temperature", "soft_iron", "sensor_noise", "adc",
}


@dataclass
class EffectConfig:
    """Which effects are on and with what parameters (defaults from :data:`EFFECTS`)."""

    enabled: set[str] = field(default_factory=lambda: set(DEFAULT_ON))
    params: dict[str, dict[str, Any]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        unknown = set(self.enabled) - set(EFFECTS)
        if unknown:
            raise ValueError(f"unknown effect(s): {sorted(unknown)}")
        merged = {}
        for name, defaults in EFFECTS.items():
            p = dict(defaults)
            p.update(self.params.get(name, {}))
            merged[name] = p
        self.params = merged

    def on(self, name: str) -> bool:
        return name in self.enabled

    def __getitem__(self, name: str) -> dict[str, Any]:
        return self.params[name]

    @classmethod
    def only(cls, *names: str, **params: dict) -> EffectConfig:
        return cls(set(names), params)


def _small_rotation(rng, sigma_rad: float) -> np.ndarray:
    return rotvec_to_matrix(rng.normal(scale=sigma_rad, size=3))


def _rotation_z_to(u: np.ndarray) -> np.ndarray:
    return quat_to_matrix(axis_to_quat(u))


class Plant:
    """A simulated bench's physics, drawn from ``seed``; thread-safe sample production."""

    def __init__(self, array: SensorArray, magnet: MagnetSpec, effects: EffectConfig | None = None,
                 *, seed: int = 0, range_gauss: int = 8,
                 tracker_to_array: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        if range_gauss not in QMC5883L_RANGES:
            raise ValueError(f"range_gauss must be 2 or 8, got {range_gauss}")
        self.array = array
        self.magnet = magnet
        self.effects = effects or EffectConfig()
        self.seed = seed
        self.range_code, self.full_scale_T, self.lsb_T = QMC5883L_RANGES[range_gauss]
        self.n_sensors = array.n
        R_t, t_t = tracker_to_array if tracker_to_array is not None else (np.eye(3), np.zeros(3))
        self.tracker_R, self.tracker_t = np.asarray(R_t, float), np.asarray(t_t, float)
        self._lock = threading.RLock()
        self._draw_truth(np.random.default_rng(seed))
        self._noise_rng = np.random.default_rng([seed, 1])
        self.time_s = 0.0
        self._body_R = np.eye(3)
        self._body_t = np.array([0.0, 0.0, 0.5])
        self._static = None  # cached magnet + static soft-iron field for the current pose
        self.magnet_present = True  # False: the magnet is off the tool (background captures)

    # ---------------------------------------------------------------- the hidden truth
    def _draw_truth(self, rng) -> None:
        e, N = self.effects, self.array.n
        nom_R = self.array.rotation_stack
        pos = self.array.positions.copy()
        R = nom_R.copy()
        # each draw happens whether or not the effect is on, so switching one effect does
        # not change the others' values
        d_pos = rng.normal(scale=e["sensor_position"]["sigma_m"], size=(N, 3))
        mis = [_small_rotation(rng, math.radians(e["sensor_misalignment"]["sigma_deg"])) for _ in range(N)]
        gain = 1.0 + rng.normal(scale=e["sensor_gain"]["sigma"], size=(N, 3))
        offset = rng.normal(scale=e["sensor_offset"]["sigma_T"], size=(N, 3))
        off_tc = rng.normal(scale=e["temperature"]["offset_tempco_T_per_K"], size=(N, 3))
        arr_R = _small_rotation(rng, math.radians(e["array_pose"]["sigma_deg"]))
        arr_t = rng.normal(scale=e["array_pose"]["sigma_m"], size=3)
        m_err = rng.normal(scale=e["moment_error"]["sigma"])
        if math.isfinite(e["moment_error"]["value"]):
            m_err = float(e["moment_error"]["value"])
        tilt_dir = rng.uniform(0.0, 2.0 * math.pi)
        tilt = math.tan(math.radians(e["magnetization_tilt"]["angle_deg"])) * np.array(
            [math.cos(tilt_dir), math.sin(tilt_dir)])
        m_off = rng.normal(scale=e["magnet_offset"]["sigma_m"], size=3)
        drift_dir = rng.normal(size=3)
        drift_dir /= np.linalg.norm(drift_dir)
        cross = rng.normal(scale=e["cross_axis_nonlinearity"]["coefficient"], size=(N, 3))
        if e.on("sensor_position"):
            pos = pos + d_pos
        if e.on("sensor_misalignment"):
            R = np.einsum("nij,njk->nik", R, np.stack(mis))
        if e.on("array_pose"):
            pos = pos @ arr_R.T + arr_t
            R = np.einsum("ij,njk->nik", arr_R, R)
        self.true_positions = pos
        self.true_rotations = R
        self.gain = gain if e.on("sensor_gain") else np.ones((N, 3))
        self.offset = offset if e.on("sensor_offset") else np.zeros((N, 3))
        self.offset_tempco = off_tc if (e.on("temperature") and e.on("sensor_offset")) else np.zeros((N, 3))
        self.array_error = (arr_R, arr_t) if e.on("array_pose") else (np.eye(3), np.zeros(3))
        self.moment_factor = 1.0 + (m_err if e.on("moment_error") else 0.0)
        t_axis = np.array([tilt[0], tilt[1], 1.0]) if e.on("magnetization_tilt") else np.array([0, 0, 1.0])
        self.magnet_axis_body = t_axis / np.linalg.norm(t_axis)
        self.magnet_offset_body = m_off if e.on("magnet_offset") else np.zeros(3)
        self.cross_axis = cross if e.on("cross_axis_nonlinearity") else np.zeros((N, 3))
        amb = e["ambient"]
        self.ambient_T = np.asarray(amb["field_T"], float) if e.on("ambient") else np.zeros(3)
        self.ambient_drift_T_per_s = (drift_dir * amb["drift_T_per_h"] / 3600.0
                                      if e.on("ambient") else np.zeros(3))

    # ---------------------------------------------------------------- robot / tracker side
    def set_body_pose_array(self, R: np.ndarray, t: np.ndarray) -> None:
        """Where the tracked body is (body → array frame), as the robot has put it."""
        with self._lock:
            self._body_R = np.asarray(R, float).copy()
            self._body_t = np.asarray(t, float).copy()
            self._static = None

    def set_magnet_pose_array(self, pose6) -> None:
        """Put the body so that its nominal magnet pose is ``pose6`` (roll: shortest arc)."""
        pose6 = np.asarray(pose6, float)
        self.set_body_pose_array(_rotation_z_to(pose6[3:6]), pose6[:3])

    def set_magnet_present(self, present: bool) -> None:
        """Put the magnet on the tool, or take it off (for a background capture)."""
        with self._lock:
            self.magnet_present = bool(present)
            self._static = None

    def body_pose_tracker(self) -> tuple[np.ndarray, np.ndarray]:
        """The body pose in the tracker frame (position, quaternion w-first)."""
        from pirnet.pose import matrix_to_quat

        with self._lock:
            R, t = self._body_R, self._body_t
        Rt = self.tracker_R.T
        return Rt @ (t - self.tracker_t), matrix_to_quat(Rt @ R)

    def body_quat_array(self) -> np.ndarray:
        """The body's orientation in the array frame (w first)."""
        from pirnet.pose import matrix_to_quat

        with self._lock:
            return matrix_to_quat(self._body_R)

    def nominal_pose(self) -> np.ndarray:
        """The body's nominal magnet pose in the array frame (what a perfect tracker reports)."""
        with self._lock:
            return np.r_[self._body_t, self._body_R[:, 2]]

    def true_magnet_pose(self) -> np.ndarray:
        """The real magnetic centre and axis, in the nominal array frame."""
        with self._lock:
            R, t = self._body_R, self._body_t
        return np.r_[t + R @ self.magnet_offset_body, R @ self.magnet_axis_body]

    # ---------------------------------------------------------------- fields
    def temperature_C(self, t_s: float) -> float:
        p = self.effects["temperature"]
        if not self.effects.on("temperature"):
            return float(p["start_C"])
        return float(p["start_C"] + p["rate_C_per_h"] * t_s / 3600.0)

    def _magnet_field(self, pose: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Field of the real magnet (room temperature) at ``points`` (K, 3), array frame."""
        mag = self.magnet
        if self.effects.on("finite_size") and mag.shape in ("ring", "cylinder", "stack"):
            import magpylib as magpy
            from scipy.spatial.transform import Rotation

            Br = mag.remanence * self.moment_factor
            rot = Rotation.from_matrix(_rotation_z_to(pose[3:6]))
            r_in, r_out, h = mag.inner_diameter_m / 2, mag.outer_diameter_m / 2, mag.length_m
            parts = []
            for k in range(mag.count):
                zc = (k - (mag.count - 1) / 2) * h
                if r_in > 0:
                    parts.append(magpy.magnet.CylinderSegment(
                        polarization=(0, 0, Br), dimension=(r_in, r_out, h, 0, 360), position=(0, 0, zc)))
                else:
                    parts.append(magpy.magnet.Cylinder(
                        polarization=(0, 0, Br), dimension=(2 * r_out, h), position=(0, 0, zc)))
            coll = magpy.Collection(*parts)
            coll.rotate(rot, anchor=(0, 0, 0))
            coll.move(pose[:3])
            return np.asarray(coll.getB(points), float).reshape(points.shape)
        return dipole_field(pose, points, mag.nominal_moment_Am2 * self.moment_factor)

    def _static_field(self) -> np.ndarray:
        """Magnet + static soft iron at the real sensor positions, array frame (cached)."""
        if self._static is not None:
            return self._static
        if not self.magnet_present:
            self._static = np.zeros((self.n_sensors, 3))
            return self._static
        pose = self.true_magnet_pose()
        pts = self.true_positions
        B = self._magnet_field(pose, pts)
        if self.effects.on("soft_iron"):
            p = self.effects["soft_iron"]
            # the magnet's part; the ambient's part is static and added in field_array_frame
            B = B + self._induced(pose, np.asarray(p["position_m"], float), float(p["volume_m3"]), pts,
                                  with_ambient=False)
        self._static = B
        return B

    def _induced(self, magnet_pose, where, volume, pts, with_ambient=True) -> np.ndarray:
        """Field at ``pts`` of a soft-iron body at ``where``: an induced dipole
        m = 3V (µr−1)/(µr+2) · B_ext/µ0 → 3V·B_ext/µ0 for steel (µr ≫ 1)."""
        b_ext = self._magnet_field(magnet_pose, where[None])[0]
        if with_ambient:
            b_ext = b_ext + self.ambient_T
        m = 3.0 * volume * b_ext / MU0
        mag = float(np.linalg.norm(m))
        if mag == 0.0:
            return np.zeros_like(pts)
        return dipole_field(np.r_[where, m / mag], pts, mag)

    def field_array_frame(self, t_s: float) -> np.ndarray:
        """True field at the real sensors (N, 3), array frame, at time ``t_s``."""
        e = self.effects
        with self._lock:
            B = self._static_field()
            if e.on("temperature"):
                dT = self.temperature_C(t_s) - e["temperature"]["start_C"]
                # remanence tempco scales the magnet (and what it induces)
                B = B * (1.0 + e["temperature"]["magnet_tempco_per_K"] * dT)
            B = B + self.ambient_T + self.ambient_drift_T_per_s * t_s
            if e.on("soft_iron"):
                p = e["soft_iron"]
                # the ambient field's own induced part is static (part of the background)
                B = B + self._ambient_induced(np.asarray(p["position_m"], float), float(p["volume_m3"]))
            if e.on("moving_soft_iron"):
                p = e["moving_soft_iron"]
                t0, t1 = p["t_start_s"], p["t_end_s"]
                if t0 <= t_s <= t1 and self.magnet_present:
                    f = (t_s - t0) / max(t1 - t0, 1e-9)
                    where = (1 - f) * np.asarray(p["start_m"], float) + f * np.asarray(p["end_m"], float)
                    B = B + self._induced(self.true_magnet_pose(), where, float(p["volume_m3"]),
                                          self.true_positions)
        return B

    def _ambient_induced(self, where, volume) -> np.ndarray:
        m = 3.0 * volume * self.ambient_T / MU0
        mag = float(np.linalg.norm(m))
        if mag == 0.0:
            return np.zeros((self.n_sensors, 3))
        return dipole_field(np.r_[where, m / mag], self.true_positions, mag)

    def ideal_reading(self, t_s: float) -> np.ndarray:
        """Sensor-model output before noise and ADC (N, 3) tesla, each sensor's own axes."""
        B = self.field_array_frame(t_s)
        local = np.einsum("nji,nj->ni", self.true_rotations, B)
        out = self.gain * local
        fs = self.full_scale_T
        if self.effects.on("saturation"):
            x = out / fs
            out = out * (1.0 - self.effects["saturation"]["knee"] * x * x)
        if self.effects.on("cross_axis_nonlinearity"):
            out = out + self.cross_axis * np.roll(out, -1, axis=1) * np.roll(out, -2, axis=1) / fs
        out = out + self.offset
        if self.effects.on("temperature"):
            out = out + self.offset_tempco * (self.temperature_C(t_s) - self.effects["temperature"]["start_C"])
        return out

    def sample_counts(self, t_s: float) -> tuple[np.ndarray, np.ndarray, float]:
        """One frame as the MCU reads it: int16 counts (N, 3), OVL flags (N,), board °C."""
        b = self.ideal_reading(t_s)
        with self._lock:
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

    def truth(self) -> dict:
        """The hidden parameters (for docs, tests and the diagnosis self-test)."""
        return {
            "sensor_position_error_m": self.true_positions - self.array.positions,
            "sensor_rotations": self.true_rotations,
            "gain": self.gain,
            "offset_T": self.offset,
            "offset_tempco_T_per_K": self.offset_tempco,
            "array_error": self.array_error,
            "moment_factor": self.moment_factor,
            "magnet_axis_body": self.magnet_axis_body,
            "magnet_offset_body_m": self.magnet_offset_body,
            "ambient_T": self.ambient_T,
        }
