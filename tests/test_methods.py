"""`calib localize --method …`, `calib train-resnet` and `calib benchmark paradigms`: every
method runs from the files the commands write, is scored against the same ground truth, and
a method without its material (or with material it does not use) is refused in one line."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from calib.cli import app
from calib.config.bench import load_bench
from calib.config.plan import Plan, grid_plan_poses
from calib.data.dataset import read_dataset
from calib.localize import build_method, localize
from calib.sim.simulate import simulate_dataset

runner = CliRunner()


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A small simulated run, a tiny pretrained + fine-tuned PIRNet, a tiny ResNet and the
    diagnosis of the run (its physics.json)."""
    d = tmp_path_factory.mktemp("methods")
    poses = grid_plan_poses((-0.06, 0.06, 4), (-0.06, 0.06, 4), (0.07, 0.12, 2), 1, (30, 150), 5)
    data = d / "run.h5"
    simulate_dataset(str(data), load_bench(), Plan("small-32", poses, samples_per_config=6,
                                                   background_samples=6), seed=5)
    pre, ft, rn = d / "pre.pt", d / "ft.pt", d / "rn.pt"
    for args in (["pretrain", "--out", str(pre), "--epochs", "1", "--corpus-size", "600"],
                 ["finetune", "--pretrained", str(pre), str(data), "--fraction", "0.5",
                  "--out", str(ft), "--epochs", "5", "--no-evaluate", "--lut-grid", "procedures/lut/coarse.toml",
                  "--lut-out", str(d / "lut.h5")],
                 ["train-resnet", str(data), "--fraction", "0.5", "--out", str(rn), "--epochs", "2"],
                 ["diagnose", str(data), "--out", str(d / "diag")]):
        r = runner.invoke(app, args)
        assert r.exit_code == 0, r.output
    return {"dir": d, "data": data, "model": ft, "resnet": rn, "physics": d / "diag" / "physics.json",
            "lut": d / "lut.h5"}


def _summary(run, tmp_path, *args):
    js = tmp_path / "s.json"
    r = runner.invoke(app, ["localize", str(run["data"]), "--json", str(js), "--overwrite", *args])
    assert r.exit_code == 0, r.output
    return json.loads(js.read_text()), r.output


def test_each_method_localizes_from_the_files_the_commands_wrote(run, tmp_path):
    lm_s, _ = _summary(run, tmp_path)
    phys, _ = _summary(run, tmp_path, "--method", "physics", "--physics", str(run["physics"]))
    loop, _ = _summary(run, tmp_path, "--method", "loop", "--model", str(run["model"]))
    res, out = _summary(run, tmp_path, "--method", "resnet", "--resnet", str(run["resnet"]))
    table, _ = _summary(run, tmp_path, "--method", "lut", "--lut", str(run["lut"]))
    assert table["label"] == "PIRNet-LUT" and table["files"]["lut"] == str(run["lut"])
    assert 0.0 <= table["flagged_fraction"] < 1.0
    inverse, _ = _summary(run, tmp_path, "--method", "lut", "--lut", str(run["lut"]), "--lut-inverse")
    assert inverse["label"] == "PIRNet-LUT, inverse lookup"  # the lookups themselves: tests/test_lut.py
    assert lm_s["method"] == "lm" and lm_s["label"] == "dipole LM" and lm_s["n"] == 32
    assert phys["label"].startswith("physics LM") and phys["files"]["physics"] == str(run["physics"])
    assert loop["label"].startswith("PIRNet-in-the-Loop") and "iterations" in loop
    # the ResNet has no LM behind it: no iterations, no residual, and the table says no more
    assert res["method"] == "resnet" and "iterations" not in res and "residual_rms_uT" not in res
    assert "converged" not in out
    # the diagnosis of this very run explains the plant better than the dipole does
    assert phys["pos_err_mm"]["mean"] < lm_s["pos_err_mm"]["mean"]
    # --physics alone still means the augmented model (as before --method existed)
    alone, _ = _summary(run, tmp_path, "--physics", str(run["physics"]))
    assert alone["pos_err_mm"] == phys["pos_err_mm"]


@pytest.mark.parametrize("args, needle", [
    (["--method", "loop"], "--method loop needs --model"),
    (["--method", "lut"], "--method lut needs --lut"),
    (["--method", "resnet"], "--method resnet needs --resnet"),
    (["--method", "newton"], "--method newton: unknown; choose one of lm, physics, loop, lut, resnet"),
    (["--method", "lm", "--model", "MODEL"], "--method lm does not use --model"),
    (["--method", "loop", "--model", "MODEL", "--physics", "PHYS"], "comes with the model"),
    (["--method", "resnet", "--resnet", "MODEL"], "not a ResNet"),
    (["--method", "loop", "--model", "RESNET"], "is not a forward model"),
])
def test_a_method_without_its_material_is_refused_in_one_line(run, args, needle):
    args = [{"MODEL": str(run["model"]), "PHYS": str(run["physics"]), "RESNET": str(run["resnet"])}.get(a, a)
            for a in args]
    r = runner.invoke(app, ["localize", str(run["data"]), *args])
    assert r.exit_code == 2, r.output
    assert needle in r.output and "Traceback" not in r.output


def test_registration_of_the_model_is_applied_to_the_ground_truth(run):
    """A method whose material carries the diagnosed registration is scored against the
    re-registered poses; the dipole LM against the recorded ones."""
    ds = read_dataset(str(run["data"]))
    phys = build_method("physics", ds, physics=run["physics"])
    lm_loc = localize(ds, latency_frames=1)
    ph_loc = localize(ds, phys, latency_frames=1)
    reg = [e for e in ("magnet_offset", "magnetization_tilt") if e in phys.registration.params]
    if reg:
        assert not np.allclose(ph_loc.frames.gt, lm_loc.frames.gt)
    np.testing.assert_array_equal(lm_loc.frames.gt, ds.pose)


def test_benchmark_paradigms_json_has_every_method_with_material(run, tmp_path):
    """On another run of the bench (the material saw none of it: every configuration is scored)."""
    js, other = tmp_path / "p.json", tmp_path / "other.h5"
    poses = grid_plan_poses((-0.06, 0.06, 4), (-0.06, 0.06, 4), (0.07, 0.12, 2), 1, (30, 150), 6)
    simulate_dataset(str(other), load_bench(), Plan("small-32", poses, samples_per_config=6, background_samples=6),
                     seed=5, run=1)
    r = runner.invoke(app, ["benchmark", "paradigms", str(other), "--model", str(run["model"]),
                            "--physics", str(run["physics"]), "--resnet", str(run["resnet"]), "--lut", str(run["lut"]),
                            "--json", str(js), "--latency-frames", "3"])
    assert r.exit_code == 0, r.output
    res = json.loads(js.read_text())
    assert set(res["methods"]) == {"lm", "physics", "loop", "lut", "lut_inverse", "resnet"}
    assert res["held_out"]["n_configs"] == res["held_out"]["of"] == 32
    for row in res["methods"].values():
        for k in ("mean", "std"):
            assert np.isfinite(row["pos_err_mm"][k]) and np.isfinite(row["ori_err_deg"][k])
        assert 0 < row["latency_ms"]["median"] <= row["latency_ms"]["p95"]
    # one ground truth for every row: the physics' registration, the dipole LM included
    effects = json.loads(run["physics"].read_text())["effects"]
    if {"magnet_offset", "magnetization_tilt"} & set(effects):
        assert res["ground_truth"].startswith("recorded poses re-registered")
    # the --json file is not overwritten without --overwrite, and that is said before any work
    r = runner.invoke(app, ["benchmark", "paradigms", str(other), "--json", str(js)])
    assert r.exit_code == 2 and "--overwrite" in r.output


def test_finetune_checks_the_table_output_before_training(run, tmp_path):
    """--lut-grid's output is refused before any training when it exists (no --overwrite)."""
    r = runner.invoke(app, ["finetune", "--pretrained", str(run["model"]), str(run["data"]),
                            "--fraction", "0.5", "--out", str(tmp_path / "m.pt"), "--epochs", "1",
                            "--lut-grid", "procedures/lut/tiny.toml", "--lut-out", str(run["lut"])])
    assert r.exit_code == 2 and "--lut-out" in r.output and "--overwrite" in r.output
    assert not (tmp_path / "m.pt").exists()
    r = runner.invoke(app, ["finetune", "--pretrained", str(run["model"]), str(run["data"]),
                            "--fraction", "0.5", "--lut-out", str(tmp_path / "t.h5")])
    assert r.exit_code == 2 and "--lut-out needs --lut-grid" in r.output


def test_train_resnet_refuses_an_existing_checkpoint_and_two_subsets(run, tmp_path):
    r = runner.invoke(app, ["train-resnet", str(run["data"]), "--fraction", "0.5",
                            "--out", str(run["resnet"])])
    assert r.exit_code == 2 and "file exists; pass --overwrite" in r.output
    r = runner.invoke(app, ["train-resnet", str(run["data"]), "--out", str(tmp_path / "x.pt")])
    assert r.exit_code == 2 and "exactly one of --fraction or --subset" in r.output


def test_a_table_of_the_diagnosed_physics_carries_its_registration(run, tmp_path):
    """`calib lut --physics` stores the diagnosis' registration effects, and `--method lut`
    scores against the poses they re-register, as `--method physics` does."""
    out = tmp_path / "phys.h5"
    r = runner.invoke(app, ["lut", "--physics", str(run["physics"]), "--grid", "procedures/lut/tiny.toml",
                            "--out", str(out)])
    assert r.exit_code == 0, r.output
    ds = read_dataset(str(run["data"]))
    table = build_method("lut", ds, lut=out)
    phys = build_method("physics", ds, physics=run["physics"])
    assert (table.registration is None) == (phys.registration is None)
    if phys.registration is not None:
        assert table.registration.params.keys() == phys.registration.params.keys()
        np.testing.assert_array_equal(localize(ds, table, latency_frames=1).frames.gt,
                                      localize(ds, phys, latency_frames=1).frames.gt)
    # a file that is not a table is refused in one line naming --lut
    r = runner.invoke(app, ["localize", str(run["data"]), "--method", "lut", "--lut", str(run["data"])])
    assert r.exit_code == 2 and "--lut" in r.output and "Traceback" not in r.output


def test_pretrain_and_finetune_refuse_an_existing_checkpoint_before_any_work(run, tmp_path):
    before = run["model"].read_bytes()
    r = runner.invoke(app, ["finetune", "--pretrained", str(run["model"]), str(run["data"]),
                            "--fraction", "0.5", "--out", str(run["model"]), "--epochs", "1"])
    assert r.exit_code == 2 and "file exists; pass --overwrite" in r.output and "fine-tuning" not in r.output
    assert run["model"].read_bytes() == before
    pre = tmp_path / "pre.pt"
    pre.write_bytes(b"keep")
    r = runner.invoke(app, ["pretrain", "--out", str(pre), "--epochs", "1", "--corpus-size", "100"])
    assert r.exit_code == 2 and "--overwrite" in r.output and pre.read_bytes() == b"keep"
    # a missing folder is made, and said so
    r = runner.invoke(app, ["finetune", "--pretrained", str(run["model"]), str(run["data"]),
                            "--fraction", "0.5", "--out", str(tmp_path / "new" / "m.pt"), "--epochs", "1",
                            "--no-evaluate"])
    assert r.exit_code == 0 and "made the folder" in r.output and (tmp_path / "new" / "m.pt").exists()
