"""Augmented physics: the point dipole extended by parametric effects.

Every effect of the catalog is a differentiable extension of the one dipole forward model
(:mod:`pirnet.dipole`) with its own parameter block; all-zero parameters give back the plain
dipole. The diagnosis fits these blocks (:mod:`calib.diagnosis`), and the fitted physics is a
:class:`~pirnet.forward.ForwardModel` the LM solver takes like any other
(``calib localize --physics physics.json``).

Parameter blocks (SI; sensor blocks are per sensor and axis, in the sensor's own axes):

================== ====== ===============================================================
effect             size   meaning
================== ====== ===============================================================
background         3      uniform field b (array frame), reading += R_iᵀ b
sensor_offset      N×3    hard-iron offset o_i, reading += o_i
sensor_gain        N×3    scale g_i, reading ← (1 + g_i) ⊙ reading
sensor_misalignment N×3   small rotation ω_i of sensor i's axes
sensor_position    N×3    displacement δ_i of sensor i
array_pose         6      rigid placement (translation τ, rotation vector ω) of the array
moment_scale       1      moment ← M (1 + α)
magnet_offset      3 | 1  magnetic centre = body origin + R_body d (1: along the axis, when
                          the body's roll is unknown)
magnetization_tilt 2      magnetic axis = R_body · normalize(a, b, 1) (needs the roll)
finite_size        0      the magnet's real geometry (:mod:`pirnet.finite_magnet`; a switch)
ferromagnetic      4      soft iron at q with polarisability volume v: induced dipole
                          m = v · B_magnet(q) / µ0  (q 3, log v 1)
saturation         1      soft compression near full scale: x ← x (1 − κ (x / FS)²)
temperature_drift  4      moment ← M (1 + β ΔT), reading += c ΔT  (β 1, c 3)
================== ====== ===============================================================

Per-frame context a model may use: the body's orientation (for the roll-dependent effects)
and the board temperature (for the drift). Effects that need context the data lacks are
not applicable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .dipole import dipole_field
from .finite_magnet import finite_magnet_field, has_finite_model
from .geometry import MU0, MagnetSpec, SensorArray
from .pose import quat_to_matrix, rotvec_to_matrix

EFFECTS = (
    "background", "sensor_offset", "sensor_gain", "sensor_misalignment", "sensor_position",
    "array_pose", "moment_scale", "magnet_offset", "magnetization_tilt", "finite_size",
    "ferromagnetic", "saturation", "temperature_drift",
)
#: effects that correct the ground truth (the body-to-magnet registration) rather than the
#: field model: they cannot be used to localize a magnet whose roll is unknown
REGISTRATION_EFFECTS = ("magnet_offset", "magnetization_tilt")
PER_SENSOR = ("sensor_offset", "sensor_gain", "sensor_misalignment", "sensor_position")
#: what each effect is a property of, which decides whether it carries to another run of the
#: same hardware: "intrinsic" — of each sensor, in its own axes (carried by sensor index);
#: "geometry" — a correction to the survey of the sensors' places; "environment" — a field
#: source fixed in the array frame of that survey (both belong to the survey they were
#: fitted on); "magnet" — of the magnet and its mounting on the tracked body
EFFECT_KINDS = {
    "sensor_offset": "intrinsic", "sensor_gain": "intrinsic", "sensor_misalignment": "intrinsic",
    "saturation": "intrinsic", "sensor_position": "geometry", "array_pose": "geometry",
    "background": "environment", "ferromagnetic": "environment", "moment_scale": "magnet",
    "magnet_offset": "magnet", "magnetization_tilt": "magnet", "finite_size": "magnet",
    "temperature_drift": "magnet",
}


#: the kinds of effect that belong to the survey they were fitted on (:mod:`pirnet.survey`)
SURVEY_KINDS = ("geometry", "environment")


def survey_effects(effects) -> list[str]:
    """Those of ``effects`` (names) that a re-survey of the array replaces: not applied on
    another survey than the one they were fitted on."""
    return [e for e in effects if EFFECT_KINDS.get(e) in SURVEY_KINDS]


@dataclass
class Context:
    """Per-frame inputs beyond the pose."""

    body_R: np.ndarray | None = None  # (P, 3, 3) body → array frame
    temperature_C: np.ndarray | None = None  # (P,)
    temperature_ref_C: float = 0.0

    def take(self, idx) -> Context:
        return Context(None if self.body_R is None else self.body_R[idx],
                       None if self.temperature_C is None else self.temperature_C[idx],
                       self.temperature_ref_C)

    @classmethod
    def from_quats(cls, body_quat_wxyz, temperature_C=None) -> Context:
        R = None if body_quat_wxyz is None else quat_to_matrix(np.asarray(body_quat_wxyz, float))
        T = None if temperature_C is None else np.asarray(temperature_C, float)
        return cls(R, T, float(np.mean(T)) if T is not None else 0.0)


def n_params(effect: str, n_sensors: int, roll_known: bool = True) -> int:
    if effect in PER_SENSOR:
        return 3 * n_sensors
    return {"background": 3, "array_pose": 6, "moment_scale": 1,
            "magnet_offset": 3 if roll_known else 1, "magnetization_tilt": 2, "finite_size": 0,
            "ferromagnetic": 4, "saturation": 1, "temperature_drift": 4}[effect]


@dataclass
class Physics:
    """The dipole plus a set of effects with their parameters; a ForwardModel for LM when
    it holds no registration effect (or with ``for_localization``)."""

    array: SensorArray
    magnet: MagnetSpec
    params: dict[str, np.ndarray] = field(default_factory=dict)
    full_scale_T: float | None = None
    roll_known: bool = True
    context: Context | None = None  # used by field() when set (diagnosis); None for LM
    # the subtracted background as the sensors read it (N, 3): saturation acts on the total
    background_reading: np.ndarray | None = None

    @property
    def moment(self) -> float:
        return self.magnet.nominal_moment_Am2

    @property
    def effects(self) -> list[str]:
        return [e for e in EFFECTS if e in self.params]

    def with_params(self, params: dict[str, np.ndarray]) -> Physics:
        return Physics(self.array, self.magnet, params, self.full_scale_T, self.roll_known, self.context,
                       self.background_reading)

    def for_localization(self) -> Physics:
        """Without the registration effects and per-frame context: a model of a magnet of
        unknown roll, for the LM solver."""
        return Physics(self.array, self.magnet,
                       {k: v for k, v in self.params.items() if k not in REGISTRATION_EFFECTS},
                       self.full_scale_T, self.roll_known, None, self.background_reading)

    # ---------------------------------------------------------------- the forward model
    def magnet_pose(self, poses: np.ndarray, ctx: Context | None) -> np.ndarray:
        """Magnetic centre and axis from the tracked (nominal) poses."""
        out = np.array(poses, dtype=np.float64, copy=True)
        p = self.params
        R = None if ctx is None else ctx.body_R
        if "magnet_offset" in p:
            d = p["magnet_offset"]
            if d.size == 3 and R is not None:
                out[..., :3] += np.einsum("...ij,j->...i", R, d)
            else:
                out[..., :3] += d.reshape(-1)[0] * out[..., 3:6]
        if "magnetization_tilt" in p and R is not None:
            a, b = p["magnetization_tilt"]
            n = np.array([a, b, 1.0]) / math.sqrt(1.0 + a * a + b * b)
            out[..., 3:6] = np.einsum("...ij,j->...i", R, n)
        return out

    def sensors(self) -> tuple[np.ndarray, np.ndarray]:
        """True sensor positions (N, 3) and rotations (N, 3, 3) under the fitted effects."""
        p = self.params
        pos = self.array.positions.copy()
        rot = self.array.rotation_stack.copy()
        if "sensor_position" in p:
            pos = pos + p["sensor_position"].reshape(-1, 3)
        if "sensor_misalignment" in p:
            w = p["sensor_misalignment"].reshape(-1, 3)
            rot = np.einsum("nij,njk->nik", rot, rotvec_to_matrix(w))
        if "array_pose" in p:
            t, w = p["array_pose"][:3], p["array_pose"][3:]
            Ra = rotvec_to_matrix(w)
            pos = pos @ Ra.T + t
            rot = np.einsum("ij,njk->nik", Ra, rot)
        return pos, rot

    def field_array_frame(self, mpose: np.ndarray, pos: np.ndarray, ctx: Context | None) -> np.ndarray:
        p = self.params
        scale = 1.0 + (float(p["moment_scale"][0]) if "moment_scale" in p else 0.0)
        moment = self.moment * scale
        if "temperature_drift" in p and ctx is not None and ctx.temperature_C is not None:
            moment = moment * (1.0 + p["temperature_drift"][0] * (ctx.temperature_C - ctx.temperature_ref_C))
        B = dipole_field(mpose, pos, moment)
        if "finite_size" in p:
            B = B + finite_size_correction(self.magnet, mpose, pos) * np.reshape(
                np.asarray(moment) / self.moment, (-1,) + (1,) * (B.ndim - 1))
        if "ferromagnetic" in p:
            q, logv = p["ferromagnetic"][:3], p["ferromagnetic"][3]
            b_at = dipole_field(mpose, q[None], moment)[..., 0, :]  # (P, 3)
            m_ind = math.exp(min(max(logv, -60.0), 0.0)) * b_at / MU0  # v in (0, 1 m³]
            mag = np.linalg.norm(m_ind, axis=-1)
            ok = mag > 0
            axis = np.where(ok[..., None], m_ind / np.where(ok, mag, 1.0)[..., None], [0.0, 0.0, 1.0])
            src = np.concatenate([np.broadcast_to(q, axis.shape), axis], axis=-1)
            B = B + dipole_field(src, pos, mag)
        return B

    def predict(self, poses: np.ndarray, ctx: Context | None = None) -> np.ndarray:
        """Readings (P, N, 3), each sensor's own axes, for tracked poses (P, 6)."""
        ctx = self.context if ctx is None else ctx
        p = self.params
        pos, rot = self.sensors()
        B = self.field_array_frame(self.magnet_pose(poses, ctx), pos, ctx)
        if "background" in p:
            B = B + p["background"]
        local = np.einsum("nji,...nj->...ni", rot, B)
        if "sensor_gain" in p:
            local = local * (1.0 + p["sensor_gain"].reshape(-1, 3))
        if "saturation" in p and self.full_scale_T:
            # the sensor compresses the total field; the data have the background subtracted
            bg = 0.0 if self.background_reading is None else self.background_reading
            k, fs = p["saturation"][0], self.full_scale_T
            tot = local + bg
            local = tot * (1.0 - k * (tot / fs) ** 2) - bg * (1.0 - k * (bg / fs) ** 2)
        if "sensor_offset" in p:
            local = local + p["sensor_offset"].reshape(-1, 3)
        if "temperature_drift" in p and ctx is not None and ctx.temperature_C is not None:
            dT = ctx.temperature_C - ctx.temperature_ref_C
            local = local + dT[:, None, None] * p["temperature_drift"][1:4]
        return local

    # ---------------------------------------------------------------- ForwardModel
    def static_reading(self) -> np.ndarray:
        """What the model reads with no magnet in range (N, 3): background, offsets. The LM
        seeds on the readings minus this, since its closed-form seeds assume a pure dipole."""
        far = np.array([[0.0, 0.0, 1e4, 0.0, 0.0, 1.0]])
        ctx = None if self.context is None else self.context.take(slice(0, 1))
        return self.predict(far, ctx)[0]

    def field(self, poses: np.ndarray) -> np.ndarray:
        return self.predict(np.asarray(poses, dtype=np.float64))

    def field_and_jacobian(self, poses: np.ndarray, h_pos: float = 1e-7, h_ax: float = 1e-7):
        """Field and its Jacobian w.r.t. the ambient pose by central differences (the
        effects are smooth; the dipole part dominates and this keeps every effect exact)."""
        poses = np.asarray(poses, dtype=np.float64)
        B = self.predict(poses)
        J = np.empty(B.shape + (6,))
        for k in range(6):
            h = h_pos if k < 3 else h_ax
            d = np.zeros(6)
            d[k] = h
            J[..., k] = (self.predict(poses + d) - self.predict(poses - d)) / (2 * h)
        return B, J

    # ---------------------------------------------------------------- the compiled fast path
    def compiled_core(self):
        """The effective dipole of :meth:`predict` for the compiled LM kernel
        (:class:`pirnet.forward.CompiledCore`), or None where :meth:`predict` needs what the
        kernel has not (registration effects or per-frame context: not a localization model).

        sensor_position, sensor_misalignment, array_pose → the true sensor places and axes
        (:meth:`sensors`); moment_scale → the moment; background → a constant reading before
        the gain; sensor_gain → a per-reading factor; saturation → the kernel's per-reading
        chain rule; sensor_offset → a constant reading; ferromagnetic → the induced dipole,
        analytic; finite_size → the magnet's tabulated correction
        (:func:`pirnet.finite_table.finite_table`, analytic Jacobian; within ~1e-6 of
        magpylib's from 30 mm out, tests/test_finite_table.py). No remainder is left."""
        from .forward import CompiledCore

        p = self.params
        if self.context is not None or any(e in p for e in REGISTRATION_EFFECTS):
            return None
        key = (tuple((k, np.asarray(v).tobytes()) for k, v in p.items()), self.full_scale_T,
               None if self.background_reading is None else np.asarray(self.background_reading).tobytes())
        hit = getattr(self, "_core_cache", None)
        if hit is not None and hit[0] == key:
            return hit[1]
        pos, rot = self.sensors()
        N = pos.shape[0]
        moment = self.moment * (1.0 + (float(p["moment_scale"][0]) if "moment_scale" in p else 0.0))
        kw = {}
        if "sensor_gain" in p:
            kw["gain"] = 1.0 + p["sensor_gain"].reshape(N, 3)
        if "background" in p:
            kw["pre"] = np.einsum("nji,j->ni", rot, p["background"])
        if "sensor_offset" in p:
            kw["post"] = p["sensor_offset"].reshape(N, 3).copy()
        if "ferromagnetic" in p:
            q, logv = p["ferromagnetic"][:3], float(p["ferromagnetic"][3])
            D = np.empty((N, 3, 3))  # field at the sensors of a unit dipole at q along x, y, z
            for j in range(3):
                e = np.zeros(6)
                e[:3], e[3 + j] = q, 1.0
                D[:, :, j] = dipole_field(e, pos, 1.0)
            kw.update(ferro_q=np.asarray(q, np.float64).copy(), ferro_D=D,
                      ferro_c=math.exp(min(max(logv, -60.0), 0.0)) / MU0)
        if "saturation" in p and self.full_scale_T:
            kw.update(sat_kappa=float(p["saturation"][0]), sat_fs=float(self.full_scale_T),
                      sat_bg=np.zeros((N, 3)) if self.background_reading is None
                      else np.broadcast_to(self.background_reading, (N, 3)).astype(np.float64))
        if "finite_size" in p and has_finite_model(self.magnet):
            from .finite_table import finite_table

            kw.update(finite=finite_table(self.magnet), finite_scale=moment / self.moment)
        core = CompiledCore(np.ascontiguousarray(pos), np.ascontiguousarray(rot), moment, **kw)
        self._core_cache = (key, core)
        return core

    def remainder(self, poses: np.ndarray):
        """What :meth:`compiled_core` leaves out: nothing (None) — finite_size is in the core
        as a table. :meth:`remainder_magpylib` is the exact form, for reference."""
        return None

    def remainder_magpylib(self, poses: np.ndarray, h: float = 1e-6):
        """The finite magnet's correction (:func:`finite_size_correction`, array frame, the
        field stage of :meth:`predict`) at ``poses`` (P, 6) and its Jacobian, or None without
        finite_size — magpylib's, exact: the reference of the tabulated core effect (a core
        without ``finite`` plus this remainder is :meth:`predict`).
        magpylib gives no derivatives, so the Jacobian is the central difference
        of this correction alone (step ``h``: m for the position, 1 for the axis; the
        correction is ≪ the field and smooth, so its truncation error, O(h²) of a small term,
        is negligible against the noise) — the only finite difference of the fast path; the
        dipole, ferro, gain and saturation parts are analytic in the kernel."""
        from .forward import Remainder

        if "finite_size" not in self.params or not has_finite_model(self.magnet):
            return None
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 6)
        pos, _ = self.sensors()
        scale = 1.0 + (float(self.params["moment_scale"][0]) if "moment_scale" in self.params else 0.0)
        P = poses.shape[0]
        X = np.empty((13, P, 6))
        X[:] = poses
        for k in range(6):
            X[1 + 2 * k, :, k] += h
            X[2 + 2 * k, :, k] -= h
        R = finite_size_correction(self.magnet, X.reshape(-1, 6), pos).reshape(13, P, -1, 3) * scale
        J = np.stack([(R[1 + 2 * k] - R[2 + 2 * k]) / (2 * h) for k in range(6)], axis=-1)
        return Remainder(field=R[0], field_jac=J)

    # ---------------------------------------------------------------- files
    def to_json(self) -> dict:
        return {"effects": self.effects,
                "params": {k: np.asarray(v).tolist() for k, v in self.params.items()},
                "full_scale_T": self.full_scale_T, "roll_known": self.roll_known,
                "background_reading_T": None if self.background_reading is None
                else np.asarray(self.background_reading).tolist()}

    @classmethod
    def from_json(cls, d: dict, array: SensorArray, magnet: MagnetSpec) -> Physics:
        unknown = set(d.get("params", {})) - set(EFFECTS)
        if unknown:
            raise ValueError(f"unknown effect(s) {sorted(unknown)}")
        params = {k: np.asarray(v, dtype=np.float64).reshape(-1) for k, v in d["params"].items()}
        for k, v in params.items():
            want = n_params(k, array.n, v.size != 1 or k != "magnet_offset")
            if k == "magnet_offset" and v.size in (1, 3):
                continue
            if v.size != want:
                raise ValueError(f"effect {k}: {v.size} parameters, expected {want} for {array.n} sensors")
        bg = d.get("background_reading_T")
        bg = None if bg is None else np.asarray(bg, dtype=np.float64).reshape(array.n, 3)
        return cls(array, magnet, params, d.get("full_scale_T"), bool(d.get("roll_known", True)),
                   None, bg)


def finite_size_correction(magnet: MagnetSpec, mpose: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """magpylib's field of the real magnet minus the point dipole, (P, N, 3), array frame."""
    if not has_finite_model(magnet):
        return np.zeros(mpose.shape[:-1] + pos.shape)
    return finite_magnet_field(magnet, mpose, pos) - dipole_field(mpose, pos, magnet.nominal_moment_Am2)
