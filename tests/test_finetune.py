"""Corpus, subsets, fine-tuning, checkpoints and the PIRNet commands."""

import json
import os
import pickle

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from calib.cli import app
from calib.config.bench import load_bench
from calib.config.plan import DEFAULT_PLAN, Plan, grid_plan_poses, load_plan
from calib.data.dataset import Dataset
from calib.data.subsets import SubsetError, read_subset, select, select_dataset, write_subset
from calib.learning.checkpoint import FORMAT, load_checkpoint, save_checkpoint
from calib.learning.evaluation import evaluate_pirnet
from calib.learning.pretrain import (
    CORPUS_GRID,
    RANDOMIZED_EFFECTS,
    Pretrained,
    Source,
    corpus_poses,
    make_corpus,
    random_plant,
    save_pretrained,
    source_from_bench,
)
from calib.learning.tuning import FINETUNE_DEFAULTS, finetune, pirnet_model, prepare
from calib.sim.simulate import simulate_dataset
from pirnet.dipole import dipole_field
from pirnet.geometry import MagnetSpec, SensorArray
from pirnet.network import NetConfig, PIRNet
from pirnet.pirnet_model import Checkpoint, CheckpointError, PIRNetModel, check_compatible
from pirnet.scaling import Scaling
from pirnet.training import TrainConfig, TrainLog

runner = CliRunner()
SMALL = dict(channels=16, stem_channels=8, blocks=1, mlp_hidden=16, kernel_channels=False)
ARRAY = SensorArray.grid(5, 5, 0.04)
MAGNET = MagnetSpec.paper_ring()


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """Train on one torch thread, as the commands do (``--threads 1``). With torch's default
    (one per core) the small per-op parallel regions spin-wait for a descheduled thread on a
    busy machine: the 300-epoch fine-tune below took 115–170 s instead of 5 s with one other
    busy process on 2 cores, and can run into pytest's --timeout. The results do not depend
    on it (checked: the same ratios with 1 and 2 threads)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def small_ck(**kw) -> Checkpoint:
    cfg = NetConfig(**{**SMALL, **kw})
    torch.manual_seed(0)
    return Checkpoint("pirnet", PIRNet(cfg), cfg, Scaling(), ARRAY, MAGNET, {}, None)


# ----------------------------------------------------------------------------- corpus


def test_corpus_grid_is_the_papers_count_and_workspace():
    P = corpus_poses(**CORPUS_GRID)
    assert P.shape == (58320, 6)
    assert np.allclose(P[:, :2].min(0), -0.08) and np.allclose(P[:, :2].max(0), 0.08)
    assert np.isclose(P[:, 2].min(), 0.06) and np.isclose(P[:, 2].max(), 0.14)
    np.testing.assert_allclose(np.linalg.norm(P[:, 3:], axis=1), 1.0)
    assert len(np.unique(P[:, :3].round(9), axis=0)) == 405  # 9 × 9 × 5 positions
    assert len(np.unique(P[:, 3:].round(9), axis=0)) == 144  # × 144 axes


def test_plain_corpus_is_dipole_plus_reading_noise():
    src = source_from_bench(os.fspath(load_bench().path))
    assert src.noise_T == pytest.approx(2.5e-7, rel=0.01)  # sensor noise ⊕ LSB/√12
    c = make_corpus(src, "plain", seed=1, size=3000)
    np.testing.assert_allclose(c.B_sim, dipole_field(c.pose, src.array.positions,
                                                     src.magnet.nominal_moment_Am2), rtol=1e-12)
    r = c.B_real - c.B_sim
    assert np.std(r) == pytest.approx(src.noise_T, rel=0.02)
    assert abs(np.mean(r)) < 0.05 * src.noise_T


def test_randomized_corpus_matches_the_plant_and_varies_between_plants():
    src = source_from_bench(os.fspath(load_bench().path))
    rng = np.random.default_rng(0)
    plant = random_plant(src, rng, seed=5)
    assert plant.effects.enabled == set(RANDOMIZED_EFFECTS)
    poses = corpus_poses(**CORPUS_GRID)[::2917]
    batched = plant.readings_at(poses)
    one_by_one = []
    for p in poses:
        plant.set_magnet_pose_array(p)
        one_by_one.append(plant.ideal_reading(0.0))
    np.testing.assert_allclose(batched, np.array(one_by_one), rtol=1e-12, atol=1e-20)
    c = make_corpus(src, "randomized", seed=2, size=4000)
    assert len(np.unique(c.plant_id)) == c.info["n_plants"]
    rel = np.linalg.norm(c.B_real - c.B_sim, axis=(1, 2)) / np.linalg.norm(c.B_sim, axis=(1, 2))
    assert 0.01 < np.median(rel) < 0.3  # residuals of a few to ten per cent, as on the bench


# ----------------------------------------------------------------------------- subsets


def test_select_is_by_configuration_honours_the_fraction_and_is_deterministic():
    poses = load_plan(DEFAULT_PLAN).poses
    for strategy in ("random", "spread"):
        for f, n in ((0.05, 14), (0.2, 58), (1.0, 288)):
            tr, va = select(poses, f, strategy, seed=3)
            assert not set(tr) & set(va)
            assert len(tr) + len(va) == n and len(va) == max(1, round(0.2 * n))
            assert (tr, va) == select(poses, f, strategy, seed=3)
        assert select(poses, 0.2, strategy, seed=3) != select(poses, 0.2, strategy, seed=4)
    with pytest.raises(SubsetError):
        select(poses, 0.0)
    with pytest.raises(SubsetError):
        select(poses, 0.2, "clever")


def test_spread_is_more_uniform_than_random():
    from calib.data.subsets import normalized_poses

    poses = load_plan(DEFAULT_PLAN).poses
    X = normalized_poses(poses)

    def min_dist(idx):
        d = np.linalg.norm(X[idx][:, None] - X[idx][None], axis=-1)
        return d[np.triu_indices(len(idx), 1)].min()

    for f in (0.05, 0.2):
        tr, va = select(poses, f, "spread", seed=0)
        spread = min_dist(tr + va)
        rand = [min_dist(sum(select(poses, f, "random", seed=s), [])) for s in range(10)]
        assert spread > max(rand)


def test_subset_file_round_trip_and_refusals(tmp_path):
    path = tmp_path / "d.h5"
    path.write_bytes(b"not really a dataset, but it has a sha256")
    sub = select_dataset(path, 0.2, "spread", 1, poses=load_plan(DEFAULT_PLAN).poses)
    write_subset(tmp_path / "s.json", sub)
    d = json.loads((tmp_path / "s.json").read_text())
    assert d["schema"] == "pirnet-subset/1" and d["dataset_sha256"] == sub.dataset_sha256
    assert {"train", "val", "strategy", "fraction", "seed", "dataset"} <= set(d)
    back = read_subset(tmp_path / "s.json")
    assert back.train == sub.train and back.val == sub.val
    d["val"].append(d["train"][0])
    (tmp_path / "bad.json").write_text(json.dumps(d))
    with pytest.raises(SubsetError, match="both train and val"):
        read_subset(tmp_path / "bad.json")


# ----------------------------------------------------------------------------- checkpoints


def test_checkpoint_round_trip_is_bit_exact(tmp_path):
    ck = small_ck()
    with torch.no_grad():
        for p in ck.net.parameters():
            p.normal_()
    path = save_checkpoint(tmp_path / "m.pt", ck.net, kind="pirnet", net_config=ck.net_config,
                           scaling=ck.scaling, array=ARRAY, magnet=MAGNET,
                           meta={"data_sha256": "ab" * 32, "train_config": FINETUNE_DEFAULTS.to_dict()})
    assert os.listdir(tmp_path) == ["m.pt"]  # written where it was told, nothing beside it
    back = load_checkpoint(path)
    a, b = ck.net.state_dict(), back.net.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert back.net_config == ck.net_config and back.scaling == ck.scaling
    np.testing.assert_array_equal(back.array.positions, ARRAY.positions)
    assert back.magnet == MAGNET and back.meta["data_sha256"] == "ab" * 32
    assert {"pirnet-calib", "torch", "numpy"} <= set(back.meta["software"])
    x, p = torch.randn(3, 3, 5, 5), torch.randn(3, 6)
    assert torch.equal(ck.net(x, p), back.net(x, p))


def test_pretrained_checkpoint_is_published_atomically(tmp_path, monkeypatch):
    ck = small_ck()
    pre = Pretrained(ck.net, ck.net_config, ck.scaling, TrainLog(), {"n_samples": 1}, TrainConfig(), 1.0)
    src = Source(ARRAY, MAGNET, 1e-7, name="test", sha256="cd" * 32)
    out = tmp_path / "models" / "pre.pt"
    assert save_pretrained(out, src, pre) == str(out)
    assert os.listdir(out.parent) == ["pre.pt"]  # folder made, no temp file left
    back = load_checkpoint(out)  # weights-only load
    assert back.meta["stage"] == "pretrained" and back.meta["data_sha256"] == "cd" * 32
    before = out.read_bytes()

    def crash(obj, path):  # a save that dies half-way: a partial file, then an error
        with open(path, "wb") as f:
            f.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", crash)
    with pytest.raises(OSError, match="disk full"):
        save_pretrained(out, src, pre)
    assert out.read_bytes() == before and os.listdir(out.parent) == ["pre.pt"]  # old one intact


def test_checkpoint_refuses_another_array_or_magnet(tmp_path):
    ck = small_ck()
    path = save_checkpoint(tmp_path / "m.pt", ck.net, kind="pirnet", net_config=ck.net_config,
                           scaling=ck.scaling, array=ARRAY, magnet=MAGNET)
    back = load_checkpoint(path)
    assert check_compatible(back, SensorArray.grid(5, 5, 0.04), MagnetSpec.paper_ring()) == []  # the same
    # a re-survey (every sensor within a quarter of the 40 mm pitch): the same array, said
    resurveyed = SensorArray(ARRAY.positions + np.r_[2e-3, 0, 0], grid_shape=(5, 5))
    notes = check_compatible(back, resurveyed, MAGNET, what="run2.h5")
    assert len(notes) == 1 and "another survey of this array" in notes[0] and "moved by 2 mm" in notes[0]
    # one sensor 12 mm away: another array, and the refusal says which sensor and how far
    pos = ARRAY.positions.copy()
    pos[7, 1] += 0.012
    moved = SensorArray(pos, grid_shape=(5, 5))
    with pytest.raises(CheckpointError, match="another array") as e:
        check_compatible(back, moved, MAGNET)
    assert "\n" not in str(e.value) and "sensor 7 moved by 12 mm" in str(e.value)
    assert "--max-survey-move-mm" in str(e.value)
    assert check_compatible(back, moved, MAGNET, max_survey_move_m=0.015)  # a wider tolerance: accepted
    with pytest.raises(CheckpointError, match="grid"):
        check_compatible(back, SensorArray.grid(4, 6, 0.04), MAGNET)
    with pytest.raises(CheckpointError, match="another magnet"):
        check_compatible(back, ARRAY, MagnetSpec.paper_capsule())
    with pytest.raises(CheckpointError, match="moment"):
        check_compatible(back, ARRAY, MagnetSpec("ring", 0.010, 0.005, 0.010, grade="N52"))
    with pytest.raises(CheckpointError, match="another array"):
        PIRNetModel.from_checkpoint(load_checkpoint(path), moved, MAGNET)


def test_checkpoints_load_weights_only(tmp_path):
    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    torch.save({"format": FORMAT, "state_dict": {}, "meta_json": "{}", "x": Evil()}, tmp_path / "evil.pt")
    with pytest.raises(CheckpointError, match="pickled objects or code, which are never loaded") as e:
        load_checkpoint(tmp_path / "evil.pt")
    assert "weights_only" not in str(e.value)  # torch's advice to load unsafely is never shown
    with open(tmp_path / "plain.pkl", "wb") as f:
        pickle.dump({"format": FORMAT}, f)
    with pytest.raises(CheckpointError, match="not a PyTorch checkpoint file"):
        load_checkpoint(tmp_path / "plain.pkl")
    (tmp_path / "notes.txt").write_text("e" * 101)
    with pytest.raises(CheckpointError, match="not a PyTorch checkpoint file") as e:
        load_checkpoint(tmp_path / "notes.txt")
    assert "101" not in str(e.value)
    import h5py

    with h5py.File(tmp_path / "run.h5", "w") as f:
        f["x"] = [1.0]
    with pytest.raises(CheckpointError, match="an HDF5 file") as e:
        load_checkpoint(tmp_path / "run.h5")
    assert "weights_only" not in str(e.value)
    with pytest.raises(CheckpointError, match="no such"):
        load_checkpoint(tmp_path / "missing.pt")


# ----------------------------------------------------------------------------- fine-tuning


def gain_dataset(n_configs=36, samples=4, gain=1.03, seed=0) -> Dataset:
    """Synthetic bench: every sensor reads 3 % high (a smooth residual ΔB = 0.03 B)."""
    rng = np.random.default_rng(seed)
    poses = grid_plan_poses((-0.07, 0.07, 3), (-0.07, 0.07, 3), (0.07, 0.13, 2), 2, (30, 150), seed)
    poses = poses[:n_configs]
    B = gain * dipole_field(poses, ARRAY.positions, MAGNET.nominal_moment_Am2)
    Bs = B[:, None] + rng.normal(scale=2.5e-7, size=(len(poses), samples, 25, 3))
    return Dataset(None, {}, ARRAY, MAGNET, poses, Bs, np.zeros((len(poses), samples)))


def test_tiny_finetune_learns_a_gain_and_improves_the_loop():
    from calib.data.subsets import Subset

    prep = prepare(gain_dataset())
    test = np.arange(28, 36)  # held out entirely
    sub = Subset(list(range(0, 24)), list(range(24, 28)), 36, "manual", 0.8, 0)
    # no time budget: the result must not depend on how busy the machine is
    cfg = FINETUNE_DEFAULTS.__class__(**{**FINETUNE_DEFAULTS.to_dict(), "epochs": 300, "patience": 300,
                                         "max_time_s": None, "lr": 3e-3})
    ft = finetune(small_ck(kernel_channels=True), prep, sub, cfg)
    model = pirnet_model(ft.net, ft.checkpoint, prep)
    ev = evaluate_pirnet(model, prep, test)
    base = evaluate_pirnet(None, prep, test)
    assert ev["field_rms_uT_after"] < 0.5 * ev["field_rms_uT_before"]
    assert ev["pos_err_mm"]["mean"] < 0.7 * base["pos_err_mm"]["mean"]
    assert base["pos_err_mm"]["mean"] > 0.3  # the gain does bias the plain dipole


def test_resnet_reading_split_trains_and_scores_disjoint_readings():
    """The seen-pose protocol: the first readings train, the last ones are scored."""
    from calib.data.subsets import Subset
    from calib.learning.resnet_baseline import reading_means, resnet_scaling, train_resnet
    from pirnet.training import TrainConfig

    prep = prepare(gain_dataset(n_configs=6, samples=5))
    Bm, v = reading_means(prep, [4, 1], slice(3, 5))
    np.testing.assert_allclose(Bm, prep.B[[4, 1], 3:5].mean(axis=1), rtol=1e-12)
    assert v.all() and not np.allclose(Bm, prep.Bm[[4, 1]])
    sub = Subset([0, 1, 2, 3], [4, 5], 6, "manual", 1.0, 0)
    cfg = TrainConfig(epochs=2, batch_size=4, lr=1e-3, lambda_pdiv=0.0, patience=5, max_time_s=None)
    _, log, _ = train_resnet(prep, sub, resnet_scaling(prep), cfg, net_config=NetConfig(**SMALL),
                             readings=slice(0, 3), val_readings=slice(3, 5))
    assert log.samples_seen == 2 * 4 * 3  # epochs × configurations × readings trained on


def test_per_reading_rows_give_the_same_gradient_as_weighted_means():
    from calib.learning.tuning import mean_rows, sample_rows
    from pirnet.training import pirnet_loss

    prep = prepare(gain_dataset(n_configs=6, samples=5))
    ck = small_ck(zero_head=False)
    sc = ck.scaling
    grads = []
    for rows in (sample_rows(prep, range(6), sc), mean_rows(prep, range(6), sc, weighted=True)):
        ck.net.zero_grad()
        loss, _ = pirnet_loss(ck.net, sc, rows, torch.arange(len(rows)), lambda_pdiv=0.0,
                              pitch_m=(0.04, 0.04), rotations=None)
        loss.backward()
        grads.append(torch.cat([p.grad.flatten() for p in ck.net.parameters()]))
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-4, atol=1e-7)


# ----------------------------------------------------------------------------- commands


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("pirnet")
    cfg = load_bench()
    poses = grid_plan_poses((-0.06, 0.06, 3), (-0.06, 0.06, 3), (0.07, 0.12, 2), 1, (30, 150), 5)
    plan = Plan("small-18", poses, samples_per_config=6, background_samples=6)
    path = d / "small.h5"
    simulate_dataset(str(path), cfg, plan, seed=11)
    return d, path


def test_pretrain_select_finetune_end_to_end(small_run):
    d, data = small_run
    pre = d / "pre.pt"
    r = runner.invoke(app, ["pretrain", "--out", str(pre), "--epochs", "1", "--corpus-size", "600"])
    assert r.exit_code == 0, r.output
    ck = load_checkpoint(pre)
    assert ck.meta["corpus"]["n_samples"] == 600 and ck.meta["stage"] == "pretrained"
    like = d / "like.pt"
    r = runner.invoke(app, ["pretrain", "--like", str(data), "--out", str(like), "--epochs", "1",
                            "--corpus-size", "300", "--corpus", "randomized", "--variant", "no-gate"])
    assert r.exit_code == 0, r.output
    lk = load_checkpoint(like)
    assert lk.variant == "no-gate" and lk.meta["corpus"]["kind"] == "randomized"
    assert lk.meta["corpus"]["source"].startswith("like dataset")
    assert 1e-7 < lk.scaling.noise_T < 1e-6  # the dataset's measured within-burst σ
    sub = d / "sub.json"
    r = runner.invoke(app, ["select", str(data), "--fraction", "0.5", "--strategy", "spread", "--seed", "2",
                            "--out", str(sub)])
    assert r.exit_code == 0, r.output
    s = read_subset(sub)
    assert len(s.train) + len(s.val) == 9 and not set(s.train) & set(s.val)
    out = d / "models" / "ring.pt"
    r = runner.invoke(app, ["finetune", "--pretrained", str(pre), str(data), "--subset", str(sub),
                            "--out", str(out), "--epochs", "15", "--max-time", "600"])  # budget by epochs
    assert r.exit_code == 0, r.output
    log = json.loads((d / "models" / "ring.log.json").read_text())
    assert (d / "models" / "ring.png").stat().st_size > 1000
    assert log["subset"]["train"] == s.train
    assert log["train_log"]["epochs"] == list(range(1, 16)) and log["train_log"]["stopped"] == "epochs"
    assert "validation" in log["evaluation"]
    ft = load_checkpoint(out)
    assert ft.meta["stage"] == "finetuned" and len(ft.meta["data_sha256"]) == 64
    m = PIRNetModel.from_checkpoint(load_checkpoint(out), ft.array, ft.magnet)
    assert m.field(np.array([[0, 0, 0.1, 0, 0, 1.0]])).shape == (1, 25, 3)


def test_finetune_refuses_a_checkpoint_of_another_array(small_run, tmp_path):
    _, data = small_run
    ck = small_ck()
    other = save_checkpoint(tmp_path / "other.pt", ck.net, kind="pirnet", net_config=ck.net_config,
                            scaling=ck.scaling, array=SensorArray.grid(5, 5, 0.05), magnet=MAGNET)
    r = runner.invoke(app, ["finetune", "--pretrained", str(other), str(data), "--fraction", "0.5",
                            "--out", str(tmp_path / "x.pt")])
    assert r.exit_code == 2
    lines = [ln for ln in r.output.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "another array" in lines[0], r.output
    assert not (tmp_path / "x.pt").exists()
    r = runner.invoke(app, ["finetune", "--pretrained", str(tmp_path / "nope.pt"), str(data),
                            "--fraction", "0.5"])
    assert r.exit_code == 2 and "no such checkpoint" in r.output


def _resurveyed_copy(data, path, move_m: float, turn_deg: float, seed: int = 3, array_id: str | None = "keep"):
    """``data`` again with its array surveyed anew: each sensor moved by ``move_m`` and turned
    by ``turn_deg`` (the readings unchanged: only the model's survey is at stake here)."""
    from dataclasses import replace as dc_replace

    from calib.data.dataset import read_dataset
    from calib.data.writer import write_dataset
    from pirnet.pose import rotvec_to_matrix

    ds = read_dataset(str(data))
    r = np.random.default_rng(seed)
    axes = r.normal(size=(ds.array.n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    rot = rotvec_to_matrix(np.radians(turn_deg) * axes) @ ds.array.rotation_stack
    arr = dc_replace(ds.array, positions=ds.array.positions + move_m * axes, rotations=rot)
    attrs = dict(ds.attrs)
    if array_id != "keep":
        attrs.pop("array_id", None)
        attrs.update({"array_id": array_id} if array_id else {})
    write_dataset(path, dc_replace(ds, path=None, array=arr, attrs=attrs))
    return path


def test_a_model_of_one_survey_runs_on_another_survey_of_its_array(small_run, tmp_path):
    """A checkpoint fine-tuned on run 1 localizes run 2 of the same array, re-surveyed (every
    sensor 1 mm and 1° elsewhere), on run 2's survey, and says so; a sensor that moved further
    than the tolerance is refused by name, and --max-survey-move-mm widens the tolerance."""
    d, data = small_run
    pre = tmp_path / "pre.pt"
    ck = small_ck()
    save_checkpoint(pre, ck.net, kind="pirnet", net_config=ck.net_config, scaling=ck.scaling,
                    array=load_bench().array, magnet=load_bench().magnet)
    model = tmp_path / "m.pt"
    r = runner.invoke(app, ["finetune", "--pretrained", str(pre), str(data), "--fraction", "0.5",
                            "--out", str(model), "--epochs", "2", "--no-evaluate"])
    assert r.exit_code == 0, r.output
    run2 = _resurveyed_copy(data, tmp_path / "run2.h5", 1e-3, 1.0)
    r = runner.invoke(app, ["localize", str(run2), "--method", "loop", "--model", str(model)])
    assert r.exit_code == 0, r.output
    assert "another survey of this array" in r.output and "moved by 1 mm" in r.output
    r = runner.invoke(app, ["localize", str(run2), "--method", "loop", "--model", str(model),
                            "--max-survey-move-mm", "0.5"])
    assert r.exit_code == 2 and "another array" in r.output and "--max-survey-move-mm" in r.output, r.output
    assert "moved by 1 mm" in r.output
    # the same prior fine-tuned on the re-surveyed run: accepted, and the checkpoint has run 2's survey
    out2 = tmp_path / "m2.pt"
    r = runner.invoke(app, ["finetune", "--pretrained", str(model), str(run2), "--fraction", "0.5",
                            "--out", str(out2), "--epochs", "1", "--no-evaluate"])
    assert r.exit_code == 0, r.output
    assert np.allclose(load_checkpoint(out2).array.positions, read_dataset_array(run2).positions)
    # past a quarter of the 40 mm pitch: another array, unless both files name one array_id
    far = _resurveyed_copy(data, tmp_path / "far.h5", 12e-3, 1.0, array_id=None)
    r = runner.invoke(app, ["localize", str(far), "--method", "loop", "--model", str(model)])
    assert r.exit_code == 2 and "another array" in r.output, r.output
    r = runner.invoke(app, ["localize", str(far), "--method", "loop", "--model", str(model),
                            "--max-survey-move-mm", "20"])
    assert r.exit_code in (0, 1) and "another survey of this array" in r.output, r.output
    named = _resurveyed_copy(data, tmp_path / "named.h5", 12e-3, 1.0)
    r = runner.invoke(app, ["localize", str(named), "--method", "loop", "--model", str(model)])
    assert r.exit_code in (0, 1) and "more than a re-survey usually does" in r.output, r.output


def test_a_checkpoints_physics_on_another_survey_keeps_the_sensors_and_drops_the_survey(tmp_path):
    """The physics a model was fine-tuned on follows the physics-file rule on a re-survey: the
    sensors' own effects carry by index, the old survey's corrections are not applied."""
    from pirnet.augmented import Physics
    from pirnet.pirnet_model import base_physics

    ck = small_ck()
    params = {"sensor_gain": np.full(75, 0.01), "sensor_position": np.full(75, 1e-4)}
    meta = {"physics": Physics(ARRAY, MAGNET, params).to_json(), "array_id": "A"}
    path = save_checkpoint(tmp_path / "m.pt", ck.net, kind="pirnet", net_config=ck.net_config,
                           scaling=ck.scaling, array=ARRAY, magnet=MAGNET, meta=meta)
    back = load_checkpoint(path)
    assert set(base_physics(back, ARRAY, MAGNET).params) == {"sensor_gain", "sensor_position"}
    moved = SensorArray(ARRAY.positions + np.r_[1e-3, 0, 0], grid_shape=(5, 5))
    assert set(base_physics(back, moved, MAGNET).params) == {"sensor_gain"}
    notes = check_compatible(back, moved, MAGNET, array_id="A")
    assert "sensor_position (of the old survey) are not applied" in notes[0]
    with pytest.raises(CheckpointError, match="array_id 'A'"):
        check_compatible(back, ARRAY, MAGNET, array_id="B")


def read_dataset_array(path):
    from calib.data.dataset import read_dataset

    return read_dataset(str(path)).array


def test_select_refuses_bad_requests(small_run, tmp_path):
    _, data = small_run
    r = runner.invoke(app, ["select", str(data), "--fraction", "0.01", "--out", str(tmp_path / "s.json")])
    assert r.exit_code == 2 and "at least 2" in r.output
    r = runner.invoke(app, ["select", str(data), "--fraction", "0.5", "--strategy", "best",
                            "--out", str(tmp_path / "s.json")])
    assert r.exit_code == 2


@pytest.mark.slow
def test_study_quick_runs(tmp_path, request):
    if "slow" not in (request.config.getoption("markexpr") or ""):
        pytest.skip("a few minutes: run with -m slow")
    r = runner.invoke(app, ["study", "few-shot", "--quick", "--work", str(tmp_path / "w"),
                            "--figure", str(tmp_path / "f.png"), "--results", str(tmp_path / "r.md")])
    assert r.exit_code == 0, r.output
    text = (tmp_path / "r.md").read_text()
    assert "<!-- few-shot study -->" in text and "<!-- /few-shot study -->" in text
    res = json.loads((tmp_path / "w" / "few-shot.json").read_text())
    assert {"dipole", "pirnet", "resnet", "ablation", "physics_base", "physics_base_unmodelled"} <= set(res)
    assert "### The diagnosed physics as PIRNet's base" in text
