"""A physics.json across runs of the same hardware (calib.diagnosis.files.read_physics):
intrinsic effects carry by sensor index onto the new run's survey, geometry and environment
effects belong to the survey they were fitted on, magnet effects to their magnet, and another
array is refused in one line."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import random_axes, random_poses
from typer.testing import CliRunner

from calib.cli import app
from calib.data.dataset import Dataset
from calib.data.files import write_json
from calib.data.writer import write_dataset
from calib.diagnosis.files import PhysicsFileError, physics_file_document, physics_for_dataset
from pirnet.augmented import EFFECT_KINDS, Physics
from pirnet.geometry import MagnetSpec, SensorArray
from pirnet.pose import rotvec_to_matrix

runner = CliRunner()
PATCH = SensorArray.grid(4, 4, 0.02, sensor_model="MMC5983", full_scale_T=8e-4)  # the 4 × 4 patch, 20 mm pitch
CYLINDER = MagnetSpec("cylinder", 0.010, 0.0, 0.010, grade="N45")  # solid Ø10 × 10 mm
WORKSPACE = {"xy": (-0.03, 0.03), "z": (0.03, 0.06)}  # near field: 30–60 mm over the patch
C, S, NOISE_T = 40, 5, 0.3e-6
rng = np.random.default_rng(7)
# the hardware's own constants (the same in every run) and run 1's survey corrections
GAIN = rng.normal(scale=0.02, size=(16, 3))
OFFSET = rng.normal(scale=1e-6, size=(16, 3))
RUN1_FIT = {"sensor_gain": GAIN.ravel(), "sensor_offset": OFFSET.ravel(), "moment_scale": np.array([0.03]),
            "sensor_position": rng.normal(scale=3e-4, size=48), "background": np.array([2e-7, -1e-7, 3e-7])}


def resurveyed(array: SensorArray, move_m: float, turn_deg: float, seed: int) -> SensorArray:
    """The same sensors surveyed again: each moved by ``move_m`` and turned by ``turn_deg``."""
    r = np.random.default_rng(seed)
    rot = rotvec_to_matrix(np.radians(turn_deg) * random_axes(r, array.n))
    return SensorArray(array.positions + move_m * random_axes(r, array.n), rot, array.grid_shape,
                       array.sensor_model, array.full_scale_T)


def dataset(array: SensorArray, truth: dict, *, array_id="patch-A", magnet_id="cyl-1", magnet=CYLINDER,
            seed=0) -> Dataset:
    """A run of ``C`` configurations, ``S`` readings each, made by the physics ``truth``."""
    r = np.random.default_rng(seed)
    pose = random_poses(r, C, **WORKSPACE)
    B = Physics(array, magnet, truth).predict(pose)
    B = B[:, None] + r.normal(scale=NOISE_T, size=(C, S, array.n, 3))
    attrs = {"source": "sim", **({"array_id": array_id} if array_id else {}),
             **({"magnet_id": magnet_id} if magnet_id else {})}
    return Dataset(None, attrs, array, magnet, pose, B, np.arange(C * S, dtype=float).reshape(C, S) * 0.01)


def write_physics(tmp_path, params: dict, ds: Dataset, name="physics.json", old_format=False):
    doc = physics_file_document(Physics(ds.array, ds.magnet, params), ds)
    if old_format:  # as written before the run-to-run keys
        for k in ("array_id", "magnet_id", "n_sensors", "effect_kinds"):
            doc.pop(k)
    path = tmp_path / name
    write_json(path, doc)
    return path


@pytest.fixture(scope="module")
def run1():
    return dataset(PATCH, {**RUN1_FIT}, seed=1)


def rms(x) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def test_the_file_records_the_hardware_and_what_each_effect_belongs_to(run1, tmp_path):
    doc = json.loads(write_physics(tmp_path, RUN1_FIT, run1).read_text())
    assert (doc["array_id"], doc["magnet_id"], doc["n_sensors"]) == ("patch-A", "cyl-1", 16)
    assert doc["effect_kinds"] == {"background": "environment", "sensor_offset": "intrinsic",
                                   "sensor_gain": "intrinsic", "sensor_position": "geometry",
                                   "moment_scale": "magnet"}
    np.testing.assert_array_equal(doc["fingerprint"]["positions_m"], PATCH.positions)


def test_same_survey_keeps_everything(run1, tmp_path):
    tr = physics_for_dataset(write_physics(tmp_path, RUN1_FIT, run1), run1)
    assert tr.notes == [] and tr.dropped == []
    assert set(tr.physics.params) == set(RUN1_FIT)
    P = random_poses(3, 10, **WORKSPACE)
    np.testing.assert_allclose(tr.physics.predict(P), Physics(PATCH, CYLINDER, RUN1_FIT).predict(P), rtol=1e-12)


def test_resurveyed_array_carries_the_sensors_constants_and_drops_the_survey_corrections(run1, tmp_path):
    """Run 2: the same patch re-surveyed (every sensor moved by 1 mm, turned by 1°); its data
    are made by the hardware's gain and offset and the magnet's moment scale on the new survey."""
    path = write_physics(tmp_path, RUN1_FIT, run1)
    array2 = resurveyed(PATCH, 1e-3, 1.0, seed=2)
    truth2 = {k: RUN1_FIT[k] for k in ("sensor_gain", "sensor_offset", "moment_scale")}
    ds2 = dataset(array2, truth2, seed=2)
    tr = physics_for_dataset(path, ds2)
    assert set(tr.physics.params) == set(truth2) and set(tr.dropped) == {"sensor_position", "background"}
    (note,) = tr.notes
    assert "sensor_position, background not applied" in note and "carried by sensor index" in note
    assert "\n" not in note and "1 mm" in note
    assert tr.physics.array is array2  # rebuilt on the new survey
    # physics: on run 2 the carried constants leave what the true ones leave (the noise),
    # while the dipole, or run 1's physics on run 1's survey, leave far more
    Bm = ds2.B.mean(axis=1)
    left = rms(Bm - tr.physics.predict(ds2.pose))
    true = rms(Bm - Physics(array2, CYLINDER, truth2).predict(ds2.pose))
    dipole = rms(Bm - Physics(array2, CYLINDER, {}).predict(ds2.pose))
    stale = rms(Bm - Physics(PATCH, CYLINDER, RUN1_FIT).predict(ds2.pose))
    assert left < 1.02 * true and true < 2 * NOISE_T / np.sqrt(S)
    assert left < 0.05 * dipole and left < 0.05 * stale


def test_localize_applies_the_carried_physics_and_tells_what_it_dropped(run1, tmp_path):
    path = write_physics(tmp_path, RUN1_FIT, run1)
    ds2 = dataset(resurveyed(PATCH, 1e-3, 1.0, seed=2),
                  {k: RUN1_FIT[k] for k in ("sensor_gain", "sensor_offset", "moment_scale")}, seed=2)
    data = tmp_path / "run2.h5"
    write_dataset(data, ds2)
    plain, aug = tmp_path / "plain.json", tmp_path / "aug.json"
    assert runner.invoke(app, ["localize", str(data), "--json", str(plain)]).exit_code == 0
    res = runner.invoke(app, ["localize", str(data), "--physics", str(path), "--json", str(aug)])
    assert res.exit_code == 0, res.output
    assert "note: physics.json: sensor_position, background not applied" in " ".join(res.output.split())
    p, a = json.loads(plain.read_text()), json.loads(aug.read_text())
    assert any("not applied" in n for n in a["notes"])
    assert a["pos_err_mm"]["mean"] < 0.3 * p["pos_err_mm"]["mean"]


def test_another_array_is_refused_in_one_line(run1, tmp_path):
    path = write_physics(tmp_path, RUN1_FIT, run1)
    same_place = dataset(PATCH, {}, array_id="patch-B")
    with pytest.raises(PhysicsFileError, match=r"another sensor array \(array_id 'patch-A', this dataset's is 'patch-B'\)"):
        physics_for_dataset(path, same_place)
    small = dataset(SensorArray.grid(3, 3, 0.02), {})
    with pytest.raises(PhysicsFileError, match=r"another sensor array \(16 sensors, this dataset has 9\)"):
        physics_for_dataset(path, small)
    data = tmp_path / "other.h5"
    write_dataset(data, same_place)
    res = runner.invoke(app, ["localize", str(data), "--physics", str(path)])
    assert res.exit_code == 2
    (line,) = res.output.strip().splitlines()
    assert line.startswith("error:") and "another sensor array" in line


def test_without_array_ids_the_survey_decides(tmp_path):
    """No array_id in either file: a re-survey (1 mm) is the same array, 8 mm on a 20 mm pitch
    (beyond a quarter of the spacing) is another one."""
    run1 = dataset(PATCH, RUN1_FIT, array_id=None, seed=1)
    path = write_physics(tmp_path, RUN1_FIT, run1)
    near = dataset(resurveyed(PATCH, 1e-3, 1.0, seed=3), {}, array_id=None)
    tr = physics_for_dataset(path, near)
    assert set(tr.physics.params) == {"sensor_gain", "sensor_offset", "moment_scale"} and len(tr.notes) == 1
    far = dataset(resurveyed(PATCH, 8e-3, 1.0, seed=3), {}, array_id=None)
    with pytest.raises(PhysicsFileError, match="another sensor array .*more than a re-survey"):
        physics_for_dataset(path, far)
    # the same id vouches for the same hardware even then, with a note to check it
    path_id = write_physics(tmp_path, RUN1_FIT, dataset(PATCH, RUN1_FIT, seed=1), name="with-id.json")
    tr = physics_for_dataset(path_id, dataset(far.array, {}))
    assert "sensor_gain" in tr.physics.params and any("check that the id names one array" in n for n in tr.notes)


def test_another_magnet_drops_the_magnets_effects(run1, tmp_path):
    path = write_physics(tmp_path, RUN1_FIT, run1)
    tr = physics_for_dataset(path, dataset(PATCH, {}, magnet_id="cyl-2"))
    assert tr.dropped == ["moment_scale"] and "moment_scale" not in tr.physics.params
    assert {"sensor_gain", "sensor_offset", "sensor_position", "background"} == set(tr.physics.params)
    (note,) = tr.notes
    assert "moment_scale not applied" in note and "'cyl-1'" in note and "'cyl-2'" in note
    # no magnet ids: the magnet's specification decides
    ring = dataset(PATCH, {}, magnet_id=None, magnet=MagnetSpec.paper_ring())
    assert physics_for_dataset(path, ring).dropped == ["moment_scale"]
    assert physics_for_dataset(path, dataset(PATCH, {}, magnet_id=None)).dropped == []
    # a file whose every effect is the magnet's has nothing for another magnet: refused
    only = write_physics(tmp_path, {"moment_scale": np.array([0.03]), "magnet_offset": np.array([1e-4])}, run1,
                         name="magnet-only.json")
    with pytest.raises(PhysicsFileError, match=r"another magnet: its effects \(moment_scale, magnet_offset\)"):
        physics_for_dataset(only, dataset(PATCH, {}, magnet_id="cyl-2"))


def test_a_physics_json_of_the_old_format_still_loads(run1, tmp_path):
    path = write_physics(tmp_path, RUN1_FIT, run1, old_format=True)
    assert "array_id" not in json.loads(path.read_text())
    tr = physics_for_dataset(path, run1)
    assert set(tr.physics.params) == set(RUN1_FIT) and tr.notes == []
    # read with the fingerprint it has: a re-survey drops the survey's corrections ...
    tr = physics_for_dataset(path, dataset(resurveyed(PATCH, 1e-3, 0.0, seed=4), {}))
    assert set(tr.dropped) == {"sensor_position", "background"}
    # ... and another layout is refused
    with pytest.raises(PhysicsFileError, match="another sensor array"):
        physics_for_dataset(path, dataset(SensorArray.grid(4, 4, 0.03), {}))


def test_every_effect_has_a_kind_that_decides_its_transfer():
    assert set(EFFECT_KINDS.values()) == {"intrinsic", "geometry", "environment", "magnet"}
    assert {e for e, k in EFFECT_KINDS.items() if k == "intrinsic"} == {
        "sensor_offset", "sensor_gain", "sensor_misalignment", "saturation"}
    assert {e for e, k in EFFECT_KINDS.items() if k == "geometry"} == {"sensor_position", "array_pose"}



def test_a_physics_of_another_run_has_not_seen_this_runs_configurations(run1, tmp_path):
    """calib finetune flags validation scores of a physics fitted on the same configurations;
    a physics from another run file has seen none of them."""
    from calib.data.dataset import read_dataset
    from calib.diagnosis.files import fitted_on_file

    a, b = tmp_path / "run1.h5", tmp_path / "run2.h5"
    write_dataset(a, run1)
    write_dataset(b, dataset(resurveyed(PATCH, 1e-3, 1.0, seed=2), {}, seed=2))
    path = write_physics(tmp_path, RUN1_FIT, read_dataset(str(a)))
    assert json.loads(path.read_text())["dataset_sha256"]
    assert fitted_on_file(path, a) and not fitted_on_file(path, b)
    assert fitted_on_file(tmp_path / "missing.json", b)  # cannot tell: assume it has
    # a joint fit of several runs has seen each of them
    doc = json.loads(path.read_text())
    write_json(path, {**doc, "fitted_on_runs": [str(a), str(b)]})
    assert fitted_on_file(path, b)
    write_json(path, {**doc, "fitted_on_runs": [str(a)]})
    assert not fitted_on_file(path, b)
