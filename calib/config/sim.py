"""What a bench file's ``[sim]`` table may declare: the simulated plant's effects (their names,
the diagnosis' vocabulary, and parameters with defaults), the effects on by default, former
names, and the QMC5883L's ranges. Read by the config layer and by the simulator
(:mod:`calib.sim.plant`), so that loading a bench file imports no simulator."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

GAUSS_T = 1e-4
QMC5883L_MAX_RATE_HZ = 200.0  # the chip's maximum output data rate
QMC5883L_RANGES = {2: (0, 2 * GAUSS_T, GAUSS_T / 12000), 8: (1, 8 * GAUSS_T, GAUSS_T / 3000)}

#: effect name -> parameters and their defaults; the bench config's [sim.effects.<name>] tables.
EFFECTS: dict[str, dict[str, Any]] = {
    "finite_size": {},
    "moment_scale": {"sigma": 0.02, "value": math.nan},  # value: exact relative error (nan: drawn)
    "magnetization_tilt": {"angle_deg": 5.0},  # magnitude fixed, direction drawn
    "magnet_offset": {"sigma_m": 4e-4},
    "sensor_offset": {"sigma_T": 5e-6},
    "sensor_gain": {"sigma": 0.02},
    "sensor_misalignment": {"sigma_deg": 1.0},
    "sensor_position": {"sigma_m": 3e-4},
    "array_pose": {"sigma_m": 5e-4, "sigma_deg": 0.3},
    "background": {"field_T": [2.0e-5, 0.5e-5, -4.3e-5], "drift_T_per_h": 2e-7},
    "temperature_drift": {"start_C": 23.0, "rate_C_per_h": 1.5, "magnet_tempco_per_K": -0.0012,
                          "offset_tempco_T_per_K": 3e-8},
    "ferromagnetic": {"position_m": [0.14, -0.03, -0.02], "volume_m3": 4e-6},
    "moving_ferromagnetic": {"start_m": [0.15, 0.10, 0.06], "end_m": [-0.05, 0.02, 0.06],
                             "t_start_s": 0.0, "t_end_s": 10.0, "volume_m3": 6e-6},
    "sensor_noise": {"sigma_T": 2.5e-7},
    "adc": {},  # quantization to the LSB and saturation at full scale, with the OVL flag
    "saturation": {"knee": 0.1},  # soft compression near full scale: x (1 − knee (x/FS)²)
    # outside the diagnosis' catalog, to check that it reports what it cannot explain:
    "cross_axis_nonlinearity": {"coefficient": 0.05},  # b_a += k b_b b_c / FS, k per sensor
    # what real benches have and no catalog models (procedures/bench/sim-remainder.toml):
    "chip_cubic_response": {"sigma": 0.02},  # b_a += c_a b_a³ / FS², c per chip and axis, either sign
    "chip_nonorthogonality": {"sigma_deg": 0.5},  # each chip's axes sheared: (I + S), S symmetric off-diagonal
    "magnet_multipole": {"fraction": 0.05, "separation_m": 0.002},  # ±ε·m at ±d off the axis, in the body
}

#: effects that are on in the default (realistic) bench
DEFAULT_ON = {
    "finite_size", "moment_scale", "magnetization_tilt", "magnet_offset", "sensor_offset",
    "sensor_gain", "sensor_misalignment", "sensor_position", "array_pose", "background",
    "temperature_drift", "ferromagnetic", "sensor_noise", "adc",
}

#: former effect names (before the plant spoke the diagnosis' vocabulary) -> the new ones
RENAMED = {"moment_error": "moment_scale", "ambient": "background", "temperature": "temperature_drift",
           "soft_iron": "ferromagnetic", "moving_soft_iron": "moving_ferromagnetic"}


def unknown_effect_message(name: str) -> str:
    """Why ``name`` is not an effect: renamed, or unknown."""
    if name in RENAMED:
        return f"{name!r} renamed to {RENAMED[name]}"
    return f"unknown effect {name!r} (known: {', '.join(EFFECTS)})"


@dataclass
class EffectConfig:
    """Which effects are on and with what parameters (defaults from :data:`EFFECTS`)."""

    enabled: set[str] = field(default_factory=lambda: set(DEFAULT_ON))
    params: dict[str, dict[str, Any]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        unknown = sorted((set(self.enabled) | set(self.params)) - set(EFFECTS))
        if unknown:
            raise ValueError(unknown_effect_message(unknown[0]))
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

    def moving_interval(self) -> tuple[float, float] | None:
        """The array-clock interval (s) in which the moving ferromagnetic instrument is in the
        volume, or None when that effect is off."""
        if not self.on("moving_ferromagnetic"):
            return None
        p = self["moving_ferromagnetic"]
        return float(p["t_start_s"]), float(p["t_end_s"])
