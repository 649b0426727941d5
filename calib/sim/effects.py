"""The one table between the simulated plant's effects and the diagnosis' catalog.

The plant (:mod:`calib.sim.plant`) and the catalog (:mod:`pirnet.augmented`) use the same
names for the same physics. For every plant effect, :data:`TABLE` says which catalog
effect(s) it is, how the plant's hidden truth gives the catalog's parameters
(:func:`catalog_params`), and where the catalog only approximates it, with the bound
(:func:`approximation_bound_T`); plant effects with no catalog counterpart say why.
``tests/test_effects_table.py`` holds the catalog model with these parameters to the plant's
noise-free readings.

Kinds of row:

* ``model``: a catalog effect;
* ``floor``: random, part of the noise floor the diagnosis measures, not a systematic effect;
* ``outside``: systematic but deliberately outside the catalog: the diagnosis must report it
  as unexplained rather than absorb it.

The simulated bench's imperfections that are not plant effects (``[sim]`` settings) are in
:data:`OUTSIDE_PLANT`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from calib.sim.plant import Plant, body_rotation
from pirnet.augmented import Context, Physics
from pirnet.pose import matrix_to_rotvec

KINDS = ("model", "floor", "outside")


@dataclass(frozen=True)
class Row:
    plant: str  # the plant effect
    kind: str  # one of KINDS
    catalog: tuple[str, ...]  # the catalog effect(s) it is (empty unless kind == "model")
    mapping: str  # hidden truth -> catalog parameters, or why there is no counterpart
    approximation: str = ""  # where the catalog is not exact, and by how much
    derive: Callable[[Plant], np.ndarray] | None = None  # the plant -> the catalog's parameter block


_ROWS = (
    Row("finite_size", "model", ("finite_size",),
        "a switch: both build the magnet with pirnet.finite_magnet (exact)",
        derive=lambda pl: np.zeros(0)),
    Row("moment_scale", "model", ("moment_scale",), "α = moment_factor − 1 (exact)",
        derive=lambda pl: np.array([pl.moment_factor - 1.0])),
    Row("magnetization_tilt", "model", ("magnetization_tilt",),
        "(a, b) = (u_x / u_z, u_y / u_z) of the body-frame magnetic axis u (exact; needs the body's "
        "orientation)",
        derive=lambda pl: pl.magnet_axis_body[:2] / pl.magnet_axis_body[2]),
    Row("magnet_offset", "model", ("magnet_offset",),
        "d = the magnetic centre's offset in the body frame (exact; needs the body's orientation)",
        derive=lambda pl: pl.magnet_offset_body.copy()),
    Row("sensor_offset", "model", ("sensor_offset",), "o_i = each sensor's hard-iron offset (exact)",
        derive=lambda pl: pl.offset.ravel().copy()),
    Row("sensor_gain", "model", ("sensor_gain",), "g_i = gain_i − 1 (exact)",
        derive=lambda pl: (pl.gain - 1.0).ravel()),
    Row("sensor_misalignment", "model", ("sensor_misalignment",),
        "ω_i = rotation vector of sensor i's misalignment R_nominal,iᵀ R_true,i (exact)",
        derive=lambda pl: matrix_to_rotvec(pl.misalignment).ravel()),
    Row("sensor_position", "model", ("sensor_position",), "δ_i = sensor i's displacement (exact)",
        derive=lambda pl: pl.sensor_displacement.ravel().copy()),
    Row("array_pose", "model", ("array_pose",),
        "(τ, ω) = translation and rotation vector of the array's placement error (exact)",
        derive=lambda pl: np.r_[pl.array_error.t, pl.array_error.rotvec]),
    Row("background", "model", ("background",), "b = the uniform field at t = 0",
        "the catalog's background is constant, the plant's drifts at drift_T_per_h: off by "
        "|drift| · t · max gain at time t",
        derive=lambda pl: pl.background_T.copy()),
    Row("temperature_drift", "model", ("temperature_drift",),
        "β = magnet_tempco_per_K, c = the sensors' mean offset tempco, ΔT from start_C (exact "
        "alone)",
        "with sensor_offset on, the plant's offset tempco is per sensor, the catalog's common: "
        "off by max |c_i − c| · |ΔT|",
        derive=lambda pl: np.r_[pl.effects["temperature_drift"]["magnet_tempco_per_K"],
                                pl.offset_tempco.mean(axis=0)]),
    Row("ferromagnetic", "model", ("ferromagnetic",),
        "q = position_m, log v with v = 3 · volume_m3 (the plant's m = 3V·B/µ0 is the catalog's "
        "v·B/µ0; exact alone)",
        "cross-terms, not bounded here: with finite_size on, the catalog induces from the dipole "
        "field at q; with background on, the field the background induces is a static "
        "per-sensor field the catalog leaves to the background capture",
        derive=lambda pl: np.r_[pl.effects["ferromagnetic"]["position_m"],
                                math.log(3.0 * pl.effects["ferromagnetic"]["volume_m3"])]),
    Row("saturation", "model", ("saturation",),
        "κ = knee, on the total reading at the sensor's full scale (exact)",
        derive=lambda pl: np.array([pl.effects["saturation"]["knee"]])),
    Row("moving_ferromagnetic", "outside", (),
        "a steel object moving through the workspace during a time window: an interference "
        "scenario; the catalog's ferromagnetic is one static object"),
    Row("cross_axis_nonlinearity", "outside", (),
        "deliberately unmodelled (procedures/bench/sim-unmodelled.toml): what the diagnosis "
        "must report as unexplained, and what a learned correction has left to learn"),
    Row("chip_cubic_response", "outside", (),
        "each chip's own cubic response c_a b_a³ / FS², either sign (procedures/bench/sim-remainder.toml); the "
        "catalog's saturation is one compression for every sensor"),
    Row("chip_nonorthogonality", "outside", (),
        "each chip's axes sheared by a symmetric off-diagonal S_i (sim-remainder.toml); the catalog's "
        "misalignment is a rotation and its gain diagonal"),
    Row("magnet_multipole", "outside", (),
        "a magnetisation stronger on one side: ±ε·m at ±d across the axis, a quadrupole fixed in the body "
        "(sim-remainder.toml); the catalog's magnet is a dipole, or the uniform finite magnet"),
    Row("sensor_noise", "floor", (), "white noise: the within-burst scatter the floor is made of"),
    Row("adc", "floor", (),
        "quantisation (LSB/√12, in the floor) and hard clipping at full scale (readings with "
        "the OVL flag are not used)"),
)

#: plant effect -> its row
TABLE: dict[str, Row] = {r.plant: r for r in _ROWS}
#: the effects that make the noise floor (on their own, the point-dipole model is exact)
FLOOR = frozenset(r.plant for r in _ROWS if r.kind == "floor")

#: the simulated bench's other imperfections ([sim] settings, outside the plant), and why
#: the catalog has no counterpart
OUTSIDE_PLANT = {
    "tracker_noise_m": "random pose noise: the floor's pose term (/configs/pose_std)",
    "tracker_noise_rad": "random pose noise: the floor's pose term (/configs/pose_std)",
    "robot_repeatability_m": "the robot misses its target, but the tracker records where the body "
                             "is: no error in the data",
    "registration_error": "the file's registrations vs the simulated truth (calib.sim.world): "
                          "robot_array moves where the robot goes, not the data (as "
                          "robot_repeatability_m); tracker_array moves every recorded pose "
                          "rigidly, an array_pose of the whole array in the file's frame; "
                          "body_magnet is inside the plant's magnet_offset and "
                          "magnetization_tilt (their rows derive it)",
}


def catalog_effects(plant_effects: Iterable[str]) -> tuple[str, ...]:
    """The catalog effects that the given plant effects are, in their order."""
    out: list[str] = []
    for name in plant_effects:
        out += [c for c in TABLE[name].catalog if c not in out]
    return tuple(out)


def outside_catalog(plant_effects: Iterable[str]) -> tuple[str, ...]:
    """The given plant effects that are systematic and outside the catalog."""
    return tuple(n for n in plant_effects if TABLE[n].kind == "outside")


def catalog_params(plant: Plant) -> dict[str, np.ndarray]:
    """The catalog's parameter blocks (:mod:`pirnet.augmented`) for the plant's enabled
    effects, from its hidden truth (each row's ``derive``)."""
    return {r.catalog[0]: np.asarray(r.derive(plant), float) for r in _ROWS
            if r.derive is not None and plant.effects.on(r.plant)}


def catalog_physics(plant: Plant) -> Physics:
    """The catalog's model of the plant: its effects with :func:`catalog_params`, the
    sensors' full scale, full readings (no background subtracted)."""
    return Physics(plant.array, plant.magnet, catalog_params(plant), full_scale_T=plant.full_scale_T)


def catalog_context(plant: Plant, poses: np.ndarray, t_s: np.ndarray | float) -> Context:
    """The per-frame context of readings taken with the body at nominal magnet ``poses``
    (P, 6), placed as the plant places it, at times ``t_s``: the body's orientation and the
    board temperature, ΔT from the ramp's start."""
    poses = np.asarray(poses, float).reshape(-1, 6)
    t = np.broadcast_to(np.asarray(t_s, float), poses.shape[:1])
    temp = np.array([plant.temperature_C(float(x)) for x in t])
    return Context(body_rotation(poses[:, 3:6]), temp, plant.effects["temperature_drift"]["start_C"])


def approximation_bound_T(plant: Plant, t_s: float) -> float:
    """Largest difference (T, any sensor and axis) between the plant's noise-free reading at
    ``t_s`` and the catalog's model of it, from the rows' documented approximations (the
    background's drift; a per-sensor offset tempco), for plants without the cross-terms
    that :data:`TABLE` leaves unbounded."""
    e = plant.effects
    bound = 0.0
    if e.on("background"):
        bound += float(np.linalg.norm(plant.background_drift_T_per_s)) * abs(t_s) * float(np.max(np.abs(plant.gain)))
    if e.on("temperature_drift"):
        dT = plant.temperature_C(t_s) - e["temperature_drift"]["start_C"]
        spread = np.abs(plant.offset_tempco - plant.offset_tempco.mean(axis=0))
        bound += float(spread.max()) * abs(dT)
    return bound
