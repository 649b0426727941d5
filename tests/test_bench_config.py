"""Bench configs and plans are validated on load: one line naming file, key and problem."""

import re

import pytest

from calib.config.bench import DEFAULT_BENCH, load_bench
from calib.config.loader import ProcedureError
from calib.config.plan import DEFAULT_PLAN, load_plan

TEMPLATE = DEFAULT_BENCH.parent / "real-template.toml"


def edited(tmp_path, src, old, new, name="bench.toml"):
    text = src.read_text()
    assert old in text, old
    p = tmp_path / name
    p.write_text(text.replace(old, new, 1))
    return p


def test_shipped_configs_load():
    sim = load_bench()
    assert sim.kind == "sim" and sim.array.n == 25 and sim.sim is not None
    real = load_bench(TEMPLATE)
    assert real.kind == "real" and real.sim is None and real.link_port == "/dev/ttyUSB0"
    plan = load_plan()
    assert plan.n_configs == 288 and plan.samples_per_config == 50


@pytest.mark.parametrize("old,new,key", [
    ('range_gauss = 8 ', 'range_gauss = 4 ', "array.range_gauss"),
    ('pitch_m = 0.04 ', 'pitch_mm = 40 ', "array.pitch_mm"),
    ('magnet_axis_tcp = [1.0, 0.0, 0.0]', 'magnet_axis_tcp = [1.0, 0.5, 0.0]', "robot.magnet_axis_tcp"),
    ('max_tilt_deg = 65.0', 'max_tilt_deg = 265.0', "robot.envelope"),
    ('system = "sim"', 'system = "nokov"', "tracker.system"),
    ('"temperature_drift", "ferromagnetic"', '"temperature_drift", "ferromagnetc"', "sim.effects.enabled"),
    ('sigma = 0.035 ', 'sigma = "big" ', "sim.effects.sensor_gain.sigma"),
    ('quat_wxyz = [0.70710678118654757, 0.0, 0.0, 0.70710678118654757]', 'quat_wxyz = [1.0, 0.0, 0.0]',
     "tracker.tracker_to_array.quat_wxyz"),
])
def test_bad_bench_is_refused_naming_file_and_key(tmp_path, old, new, key):
    p = edited(tmp_path, DEFAULT_BENCH, old, new)
    with pytest.raises(ProcedureError) as e:
        load_bench(p)
    msg = str(e.value)
    assert "\n" not in msg
    assert msg.startswith(str(p)) and key in msg, msg


@pytest.mark.parametrize("old,new,expect", [
    ("[sim.effects.ferromagnetic]", "[sim.effects.soft_iron]", "sim.effects.soft_iron: renamed to ferromagnetic"),
    ("[sim.effects.moment_scale]", "[sim.effects.moment_error]", "sim.effects.moment_error: renamed to moment_scale"),
    ('"array_pose", "background",', '"array_pose", "ambient",', "sim.effects.enabled: 'ambient' renamed to background"),
])
def test_former_effect_names_are_refused_with_the_new_name(tmp_path, old, new, expect):
    p = edited(tmp_path, DEFAULT_BENCH, old, new)
    with pytest.raises(ProcedureError) as e:
        load_bench(p)
    assert str(e.value) == f"{p}: {expect}"


def test_former_effect_name_in_a_file_that_extends_the_default_is_refused(tmp_path):
    p = tmp_path / "mine.toml"
    p.write_text(f'extends = "{DEFAULT_BENCH}"\n\n[sim.effects.temperature]\nrate_C_per_h = 3.0\n')
    with pytest.raises(ProcedureError) as e:
        load_bench(p)
    assert str(e.value) == f"{p}: sim.effects.temperature: renamed to temperature_drift"


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ProcedureError, match=re.escape(f"{tmp_path / 'nope.toml'}: no such file")):
        load_bench(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[bench\nkind = 'sim'\n")
    with pytest.raises(ProcedureError, match="not valid TOML"):
        load_bench(bad)
    h5 = tmp_path / "run.h5"  # a dataset given where a TOML file is expected: one line, no traceback
    h5.write_bytes(b"\x89HDF\r\n\x1a\n" + bytes(range(256)))
    with pytest.raises(ProcedureError, match=r"run.h5: an HDF5 file, not a TOML file$"):
        load_bench(h5)
    with pytest.raises(ProcedureError, match="a folder, not a TOML file"):
        load_bench(tmp_path)


@pytest.mark.parametrize("old,new,key", [
    ("z_m = [0.06, 0.14, 4]", "z_m = [0.14, 0.06, 4]", "plan.grid.z_m"),
    ("z_m = [0.06, 0.14, 4]", "z_m = [-0.02, 0.14, 4]", "plan.grid.z_m"),
    ("axis_polar_deg = [30.0, 150.0]", "axis_polar_deg = [30.0, 190.0]", "plan.grid.axis_polar_deg"),
    ("samples_per_config = 50", "samples_per_config = 0", "plan.samples_per_config"),
    ('background = ["before", "after"]', 'background = ["during"]', "plan.background"),
])
def test_bad_plan_is_refused_naming_file_and_key(tmp_path, old, new, key):
    p = edited(tmp_path, DEFAULT_PLAN, old, new, "plan.toml")
    with pytest.raises(ProcedureError) as e:
        load_plan(p)
    assert str(e.value).startswith(str(p)) and key in str(e.value), str(e.value)


def test_plan_covers_the_workspace_and_the_axis_zone():
    import numpy as np

    p = load_plan()
    assert np.allclose(p.poses[:, :2].min(axis=0), -0.08) and np.allclose(p.poses[:, :2].max(axis=0), 0.08)
    assert np.allclose(p.poses[:, 2].min(), 0.06) and np.allclose(p.poses[:, 2].max(), 0.14)
    polar = np.degrees(np.arccos(p.poses[:, 5]))
    assert 30 <= polar.min() < 32 and 148 < polar.max() <= 150
    # every height layer sees axes over the whole zone
    for z in np.unique(p.poses[:, 2]):
        layer = polar[np.isclose(p.poses[:, 2], z)]
        assert layer.min() < 50 and layer.max() > 130
