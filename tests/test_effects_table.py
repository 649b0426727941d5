"""The effects table: the plant and the diagnosis' catalog speak one vocabulary, and the
catalog model with the parameters the table derives from the plant's hidden truth is the
plant's physics."""

import numpy as np
import pytest

from calib.config.sim import EFFECTS, RENAMED, EffectConfig
from calib.diagnosis.selftest import cases
from calib.sim.effects import (
    KINDS,
    OUTSIDE_PLANT,
    TABLE,
    approximation_bound_T,
    catalog_context,
    catalog_effects,
    catalog_physics,
    outside_catalog,
)
from calib.sim.plant import Plant
from pirnet import augmented
from pirnet.geometry import MagnetSpec, SensorArray

ARR = SensorArray.grid(5, 5, 0.04, full_scale_T=8e-4, lsb_T=1e-4 / 3000)
RING = MagnetSpec.paper_ring()
CYLINDER = MagnetSpec("cylinder", 0.005, 0.0, 0.015, grade="N45")


def poses(z=(0.05, 0.10), n=6, seed=3):
    rng = np.random.default_rng(seed)
    p = np.column_stack([rng.uniform(-0.06, 0.06, n), rng.uniform(-0.06, 0.06, n), rng.uniform(*z, n)])
    u = rng.normal(size=(n, 3))
    u[:, 2] = np.abs(u[:, 2]) + 0.3  # the plan's zone: the axis within ~70° of either pole
    u *= rng.choice([-1.0, 1.0], size=(n, 1))
    return np.concatenate([p, u / np.linalg.norm(u, axis=1, keepdims=True)], axis=1)


def make(effects, params=None, magnet=RING, seed=7):
    return Plant(ARR, magnet, EffectConfig(set(effects), params or {}), seed=seed)


def plant_readings(plant, P, t_s):
    out = []
    for p in P:
        plant.set_magnet_pose_array(p)
        out.append(plant.ideal_reading(t_s))
    return np.array(out)


def catalog_readings(plant, P, t_s):
    return catalog_physics(plant).predict(P, catalog_context(plant, P, t_s))


# each catalog row alone: sizes well above the defaults, so that the effect is large
ALONE = {
    "finite_size": ({}, CYLINDER, (0.03, 0.05), 0.0),
    "moment_scale": ({"moment_scale": {"sigma": 0.0, "value": 0.04}}, RING, (0.05, 0.10), 0.0),
    "magnetization_tilt": ({"magnetization_tilt": {"angle_deg": 5.0}}, RING, (0.05, 0.10), 0.0),
    "magnet_offset": ({"magnet_offset": {"sigma_m": 1e-3}}, RING, (0.05, 0.10), 0.0),
    "sensor_offset": ({"sensor_offset": {"sigma_T": 5e-6}}, RING, (0.05, 0.10), 0.0),
    "sensor_gain": ({"sensor_gain": {"sigma": 0.03}}, RING, (0.05, 0.10), 0.0),
    "sensor_misalignment": ({"sensor_misalignment": {"sigma_deg": 2.0}}, RING, (0.05, 0.10), 0.0),
    "sensor_position": ({"sensor_position": {"sigma_m": 5e-4}}, RING, (0.05, 0.10), 0.0),
    "array_pose": ({"array_pose": {"sigma_m": 1e-3, "sigma_deg": 0.5}}, RING, (0.05, 0.10), 0.0),
    "background": ({}, RING, (0.05, 0.10), 0.0),
    "temperature_drift": ({"temperature_drift": {"rate_C_per_h": 12.0}}, RING, (0.05, 0.10), 1800.0),
    "ferromagnetic": ({"ferromagnetic": {"position_m": [0.10, -0.02, 0.01], "volume_m3": 8e-6}}, RING,
                      (0.05, 0.10), 0.0),
    "saturation": ({"saturation": {"knee": 0.15}}, RING, (0.05, 0.08), 0.0),
}


def test_every_plant_effect_has_a_row_and_every_named_catalog_effect_exists():
    assert set(TABLE) == set(EFFECTS)
    for name, row in TABLE.items():
        assert row.kind in KINDS and row.mapping, name
        if row.kind == "model":
            # one vocabulary: the plant effect carries its catalog effect's name
            assert row.catalog == (name,) and row.derive is not None, name
            assert set(row.catalog) <= set(augmented.EFFECTS), name
        else:
            assert row.catalog == () and row.derive is None, name
    # every catalog effect is some plant effect, so the self-test can simulate it
    assert set(catalog_effects(TABLE)) == set(augmented.EFFECTS)
    assert set(ALONE) == {n for n, r in TABLE.items() if r.kind == "model"}
    assert outside_catalog(TABLE) == ("moving_ferromagnetic", "cross_axis_nonlinearity", "chip_cubic_response",
                                      "chip_nonorthogonality", "magnet_multipole")
    from calib.config.bench import SimSettings

    # every physical setting of the simulated bench outside the plant has a row; the seed, the
    # effects and what the simulated tracker writes to the file are not physics
    not_physics = {"seed", "effects", "record_pose_std", "as_built"}
    assert set(OUTSIDE_PLANT) == set(SimSettings.__dataclass_fields__) - not_physics
    # no former name is still an effect, and each points at one
    assert not set(RENAMED) & set(EFFECTS) and set(RENAMED.values()) <= set(EFFECTS)


def test_former_names_are_refused_with_the_new_name():
    with pytest.raises(ValueError, match="'soft_iron' renamed to ferromagnetic"):
        EffectConfig({"soft_iron"})
    with pytest.raises(ValueError, match="'moment_error' renamed to moment_scale"):
        EffectConfig({"moment_scale"}, {"moment_error": {"sigma": 0.1}})
    with pytest.raises(ValueError, match="unknown effect 'sof_iron'"):
        EffectConfig({"sof_iron"})


@pytest.mark.parametrize("name", sorted(ALONE))
def test_the_catalog_with_the_tables_parameters_is_the_plant(name):
    params, magnet, z, t_s = ALONE[name]
    plant = make({name}, params, magnet)
    P = poses(z)
    got = plant_readings(plant, P, t_s)
    size = np.max(np.abs(got - plant_readings(make(set(), magnet=magnet), P, t_s)))
    assert size > 2e-7, size  # the effect is there, well above the sensor noise
    err = np.max(np.abs(catalog_readings(plant, P, t_s) - got))
    assert err <= 1e-9 * size, (err, size)


def test_background_drift_is_within_its_documented_bound():
    plant = make({"background"}, {"background": {"drift_T_per_h": 5e-7}})
    P = poses()
    assert np.max(np.abs(catalog_readings(plant, P, 0.0) - plant_readings(plant, P, 0.0))) < 1e-18
    t = 3600.0
    bound = approximation_bound_T(plant, t)
    assert bound == pytest.approx(5e-7, rel=1e-12)
    err = np.max(np.abs(catalog_readings(plant, P, t) - plant_readings(plant, P, t)))
    assert bound / np.sqrt(3) <= err <= bound * (1 + 1e-9)  # the bound holds and is tight


def test_per_sensor_offset_tempco_is_the_documented_approximation():
    plant = make({"temperature_drift", "sensor_offset"},
                 {"temperature_drift": {"rate_C_per_h": 10.0, "offset_tempco_T_per_K": 5e-8}})
    P = poses()
    t = 1800.0  # ΔT = 5 K
    bound = approximation_bound_T(plant, t)
    assert bound > 1e-7
    err = np.max(np.abs(catalog_readings(plant, P, t) - plant_readings(plant, P, t)))
    assert err == pytest.approx(bound, rel=1e-6)  # the whole difference is the tempco spread


def test_the_catalog_reproduces_the_plant_with_its_effects_combined():
    # every catalog row but the two with cross-terms the table leaves unbounded
    on = set(ALONE) - {"finite_size", "background"}
    params = {k: v for n in on for k, v in ALONE[n][0].items()}
    plant = make(on, params)
    P = poses(n=8)
    t = 1200.0
    got = plant_readings(plant, P, t)
    err = np.max(np.abs(catalog_readings(plant, P, t) - got))
    size = np.max(np.abs(got - plant_readings(make(set()), P, t)))
    assert size > 1e-6
    assert err <= approximation_bound_T(plant, t) + 1e-9 * size


def test_the_self_test_takes_its_expectations_from_the_table():
    cs = cases(seed=4)
    ours = [c for c in cs if c.kind == "bench"]
    single = {c.expect[0]: c for c in ours if len(c.expect) == 1}
    assert set(single) == set(augmented.EFFECTS)  # every catalog effect is checked on its own
    for effect, c in single.items():
        assert list(c.plant) == [effect]
    for c in cs:
        EffectConfig(set(c.plant), c.plant)  # only current plant effect names
        assert c.expect == catalog_effects(c.plant)
    unexplained = [c for c in cs if c.unexplained]
    assert [list(c.plant) for c in unexplained] == [["cross_axis_nonlinearity"]]
    assert unexplained[0].expect == ()
    # noise only, on each kind of bench
    assert sorted((c.kind, c.name) for c in cs if not c.plant) == [("bench", "noise only"),
                                                                   ("patch", "patch: noise only")]
