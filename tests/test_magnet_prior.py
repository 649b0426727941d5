"""One pretrained prior for a lab's magnet inventory: the magnet descriptor, the inventory
corpus, the shared-prior checkpoint and its compatibility rules."""

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from calib.cli import app
from calib.config.plan import grid_plan_poses
from calib.data.dataset import Dataset
from calib.data.subsets import Subset
from calib.learning.checkpoint import FORMAT, load_checkpoint, save_checkpoint
from calib.learning.finetune_files import save_finetuned
from calib.learning.pretrain import RANDOMIZED_EFFECTS, Source, make_corpus, pretrain, random_magnet, save_pretrained
from calib.learning.tuning import finetune, pirnet_model, prepare
from pirnet.dipole import dipole_field
from pirnet.finite_magnet import finite_magnet_field
from pirnet.geometry import MagnetSpec, SensorArray
from pirnet.network import NetConfig, PIRNet
from pirnet.pirnet_model import Checkpoint, CheckpointError, PIRNetModel, check_compatible
from pirnet.scaling import MagnetRange, Scaling
from pirnet.training import TrainConfig

runner = CliRunner()
SMALL = dict(channels=16, stem_channels=8, blocks=1, mlp_hidden=16, kernel_channels=False)
ARRAY = SensorArray.grid(5, 5, 0.04)
RING = MagnetSpec.paper_ring()  # Ø10/Ø5 × 10 mm N45, 0.62 A·m²
CYL = MagnetSpec("cylinder", 0.012, 0.0, 0.004, grade="N42")  # 0.47 A·m²
RANGE = MagnetRange()


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def randomize(net):
    torch.manual_seed(3)
    with torch.no_grad():
        for p in net.parameters():
            p.normal_(std=0.3)
    return net


def prior_ck(**kw) -> Checkpoint:
    """A shared prior with random (non-zero) weights."""
    sc = Scaling(magnet_range=RANGE)
    cfg = NetConfig(**{**SMALL, "zero_head": False, "n_descriptor": sc.n_descriptor, **kw})
    return Checkpoint("pirnet", randomize(PIRNet(cfg)), cfg, sc, ARRAY, RING, {}, None)


POSES = np.array([[0.01, -0.02, 0.08, 0.0, 0.6, 0.8], [-0.05, 0.03, 0.12, 1.0, 0.0, 0.0]])


# ----------------------------------------------------------------------------- descriptor


def test_descriptor_spans_the_range_and_refuses_what_is_outside():
    lo = MagnetSpec("cylinder", 0.003, 0.0, 0.002, moment_Am2=0.02)
    hi = MagnetSpec("ring", 0.015, 0.0105, 0.015, moment_Am2=1.5)
    np.testing.assert_allclose(RANGE.descriptor(lo), [-1, -1, -1, -1])
    np.testing.assert_allclose(RANGE.descriptor(hi), [1, 1, 1, 1])
    assert RANGE.outside(RING) == [] and RANGE.outside(CYL) == []
    # the paper's capsule: four Ø3 × 1 mm discs end to end = one Ø3 × 4 mm solid
    cap = MagnetSpec.paper_capsule()
    assert RANGE.outside(cap) == []
    assert RANGE.descriptor(cap)[3] == pytest.approx(RANGE.descriptor(
        MagnetSpec("cylinder", 0.003, 0.0, 0.004, grade="N45"))[3])
    big = MagnetSpec("cylinder", 0.020, 0.0, 0.010, grade="N52")
    why = RANGE.outside(big)
    assert any("moment" in w for w in why) and any("outer_diameter 20 mm" in w for w in why)
    assert "shape" in RANGE.outside(MagnetSpec("sphere", 0.005, 0.0, 0.005, grade="N45"))[0]
    assert MagnetRange.from_dict(json.loads(json.dumps(RANGE.to_dict()))) == RANGE
    rng = np.random.default_rng(0)
    drawn = [random_magnet(rng) for _ in range(200)]
    assert all(not RANGE.outside(m) for m in drawn)
    assert {m.shape for m in drawn} == {"ring", "cylinder"}
    d = np.array([RANGE.descriptor(m) for m in drawn])
    assert d.min() >= -1 - 1e-9 and d.max() <= 1 + 1e-9 and (d.max(0) - d.min(0) > 1.0).all()


def test_scaling_binds_the_descriptor_and_round_trips():
    sc = Scaling(magnet_range=RANGE)
    assert sc.is_shared_prior and sc.n_descriptor == 4
    with pytest.raises(ValueError, match="needs the magnet"):
        sc.pose_in(torch.zeros(2, 6))
    bound = sc.for_magnet(CYL)
    assert not bound.is_shared_prior and bound.magnet_descriptor == tuple(RANGE.descriptor(CYL))
    x = bound.pose_in(torch.as_tensor(POSES))
    assert x.shape == (2, 10)
    torch.testing.assert_close(x[:, 6:], torch.as_tensor(RANGE.descriptor(CYL)).expand(2, 4))
    for s in (sc, bound, Scaling()):
        assert Scaling.from_dict(json.loads(json.dumps(s.to_dict()))) == s
    assert Scaling().for_magnet(CYL) == Scaling()  # no descriptor: nothing to bind
    with pytest.raises(ValueError, match="outside the range"):
        sc.for_magnet(MagnetSpec("cylinder", 0.03, 0.0, 0.01, grade="N52"))


def test_the_descriptor_changes_the_correction_and_the_jacobian_stays_exact():
    ck = prior_ck(kernel_channels=True)
    d_ring = PIRNetModel(ARRAY, RING.nominal_moment_Am2, ck.net, ck.scaling.for_magnet(RING)).delta(POSES)
    same_moment = MagnetSpec("cylinder", 0.006, 0.0, 0.012, moment_Am2=RING.nominal_moment_Am2)
    m2 = PIRNetModel(ARRAY, RING.nominal_moment_Am2, ck.net, ck.scaling.for_magnet(same_moment))
    d_other = m2.delta(POSES)
    # the same pose and moment (so the same B_sim): only the descriptor differs
    assert np.abs(d_ring - d_other).max() > 1e-2 * np.abs(d_ring).max()
    # and it is the descriptor's inputs of the pose branch that make the difference
    blind = prior_ck(kernel_channels=True)
    with torch.no_grad():
        blind.net.phy[0].weight[:, 6:] = 0.0
    d = [PIRNetModel(ARRAY, RING.nominal_moment_Am2, blind.net, blind.scaling.for_magnet(m)).delta(POSES)
         for m in (RING, same_moment)]
    np.testing.assert_array_equal(d[0], d[1])
    # Jacobian by forward-mode autodiff vs central differences, with the descriptor bound
    _, J = m2.field_and_jacobian(POSES[:1])
    h = 1e-7
    for k in range(6):
        e = np.zeros(6)
        e[k] = h
        fd = (m2.field(POSES[:1] + e) - m2.field(POSES[:1] - e)) / (2 * h)
        np.testing.assert_allclose(J[0, :, :, k], fd[0], rtol=1e-5, atol=1e-9 * np.abs(fd).max())
    with pytest.raises(ValueError, match="needs the magnet"):  # an unbound prior says so
        PIRNetModel(ARRAY, RING.nominal_moment_Am2, ck.net, ck.scaling).delta(POSES)
    with pytest.raises(ValueError, match="magnet-descriptor"):  # the network checks its input too
        ck.net(torch.zeros(1, 3, 5, 5), torch.zeros(1, 6))


def test_descriptor_needs_the_pose_branch():
    with pytest.raises(ValueError, match="pose branch"):
        NetConfig(variant="no-physics", n_descriptor=4)


# ----------------------------------------------------------------------------- checkpoints


OLD_NET_KEYS = ("grid_shape", "variant", "channels", "stem_channels", "blocks", "mlp_hidden", "mlp_layers",
                "coord_channels", "kernel_channels", "zero_head")
OLD_SCALING_KEYS = ("grid_shape", "pos_center_m", "pos_half_range_m", "field_floor_T", "delta_rel", "noise_T",
                    "resnet_b0_T", "pdiv_length_m")


def old_delta(net, poses, moment, sc_dict):
    """ΔB as the code before the shared prior computed it (no descriptor), written out."""
    p = torch.as_tensor(poses)
    Bs = torch.as_tensor(dipole_field(poses, ARRAY.positions, moment))
    s = torch.sqrt((Bs * Bs).sum(-1).mean(-1) + sc_dict["field_floor_T"] ** 2)
    b = (Bs / s[:, None, None]).reshape(-1, 5, 5, 3).movedim(-1, -3)
    c = torch.as_tensor(sc_dict["pos_center_m"], dtype=torch.float64)
    h = torch.as_tensor(sc_dict["pos_half_range_m"], dtype=torch.float64)
    pin = torch.cat([(p[:, :3] - c) / h, p[:, 3:]], -1)
    with torch.no_grad():
        y = net.double()(b, pin)
    return (y.movedim(-3, -1).reshape(-1, 25, 3) * (sc_dict["delta_rel"] * s)[:, None, None]).numpy()


def test_an_old_format_checkpoint_loads_and_gives_the_same_correction(tmp_path):
    cfg = NetConfig(**{**SMALL, "zero_head": False})
    net = randomize(PIRNet(cfg))
    nd = {k: v for k, v in cfg.to_dict().items() if k in OLD_NET_KEYS}
    sd = {k: v for k, v in Scaling().to_dict().items() if k in OLD_SCALING_KEYS}
    assert set(nd) == set(OLD_NET_KEYS) and set(sd) == set(OLD_SCALING_KEYS)
    meta = {"stage": "finetuned", "kind": "pirnet", "net_config": nd, "scaling": sd,
            "array": {"positions_m": ARRAY.positions.tolist(), "rotations": None, "grid_shape": [5, 5],
                      "sensor_model": None, "full_scale_T": None, "lsb_T": None},
            "magnet": {"shape": "ring", "outer_diameter_m": 0.01, "inner_diameter_m": 0.005, "length_m": 0.01,
                       "count": 1, "grade": "N45", "remanence_T": None, "moment_Am2": None,
                       "nominal_moment_Am2": RING.nominal_moment_Am2}}
    path = tmp_path / "old.pt"
    torch.save({"format": FORMAT, "state_dict": {k: v.clone() for k, v in net.state_dict().items()},
                "meta_json": json.dumps(meta)}, path)
    ck = load_checkpoint(path)
    assert ck.net_config.n_descriptor == 0 and ck.scaling.magnet_range is None and ck.shared_prior is None
    model = PIRNetModel.from_checkpoint(load_checkpoint(path), ARRAY, RING)
    ref = old_delta(net, POSES, RING.nominal_moment_Am2, sd)
    assert np.abs(ref).max() > 1e-7  # a real correction, not zero
    np.testing.assert_allclose(model.delta(POSES), ref, rtol=1e-10, atol=1e-15)
    # still one magnet's model: another magnet is refused as before
    with pytest.raises(CheckpointError, match="another magnet"):
        check_compatible(ck, ARRAY, CYL)


def test_a_prior_accepts_its_range_and_refuses_the_rest(tmp_path):
    ck = prior_ck()
    path = save_checkpoint(tmp_path / "prior.pt", ck.net, kind="pirnet", net_config=ck.net_config,
                           scaling=ck.scaling, array=ARRAY, magnet=RING, meta={"stage": "pretrained"})
    back = load_checkpoint(path)
    assert back.shared_prior == RANGE
    assert back.meta["shared_prior"]["magnet_range"] == RANGE.to_dict()
    assert "Ø3–15 mm" in back.meta["shared_prior"]["covers"]
    for m in (RING, CYL, MagnetSpec.paper_capsule()):  # ring, cylinder, stack: all in the range
        check_compatible(back, ARRAY, m)
        assert back.for_magnet(m).scaling.magnet_descriptor == tuple(RANGE.descriptor(m))
    big = MagnetSpec("cylinder", 0.020, 0.0, 0.010, grade="N52")
    with pytest.raises(CheckpointError, match="shared prior .* outside that range") as e:
        check_compatible(back, ARRAY, big, what="big.h5")
    assert "\n" not in str(e.value) and "big.h5" in str(e.value) and "moment 3.6" in str(e.value)
    with pytest.raises(CheckpointError, match="outside"):
        back.for_magnet(big)
    with pytest.raises(CheckpointError, match="another array"):
        check_compatible(back, SensorArray.grid(5, 5, 0.05), CYL)
    with pytest.raises(CheckpointError, match="outside"):
        PIRNetModel.from_checkpoint(load_checkpoint(path), ARRAY, big)


def _cyl_dataset(magnet=CYL, n_configs=20, samples=3, seed=0) -> Dataset:
    rng = np.random.default_rng(seed)
    poses = grid_plan_poses((-0.06, 0.06, 3), (-0.06, 0.06, 3), (0.07, 0.12, 2), 2, (30, 150), seed)[:n_configs]
    B = 1.02 * dipole_field(poses, ARRAY.positions, magnet.nominal_moment_Am2)
    Bs = B[:, None] + rng.normal(scale=2.5e-7, size=(len(poses), samples, 25, 3))
    return Dataset(None, {}, ARRAY, magnet, poses, Bs, np.zeros((len(poses), samples)))


def test_a_finetuning_from_a_prior_belongs_to_one_magnet(tmp_path):
    p = prior_ck()
    ck = load_checkpoint(save_checkpoint(tmp_path / "prior.pt", p.net, kind="pirnet", net_config=p.net_config,
                                         scaling=p.scaling, array=ARRAY, magnet=RING, meta={"stage": "pretrained"}))
    prep = prepare(_cyl_dataset())
    sub = Subset(list(range(16)), list(range(16, 20)), 20, "manual", 1.0, 0)
    cfg = TrainConfig(epochs=3, batch_size=8, lr=1e-3, patience=5, max_time_s=None)
    ft = finetune(ck, prep, sub, cfg)
    assert ft.checkpoint.scaling.magnet_descriptor == tuple(RANGE.descriptor(CYL))
    out = tmp_path / "cyl.pt"
    save_finetuned(out, ft, prep, "synthetic", "ef" * 32)
    back = load_checkpoint(out)
    assert back.shared_prior is None and "shared_prior" not in back.meta
    assert back.meta["pretrained"]["shared_prior"]["magnet_range"] == RANGE.to_dict()  # where it came from
    assert back.magnet == CYL and back.scaling.magnet_descriptor == tuple(RANGE.descriptor(CYL))
    check_compatible(back, ARRAY, CYL)
    with pytest.raises(CheckpointError, match="another magnet"):
        check_compatible(back, ARRAY, RING)  # inside the prior's range, but not this model's magnet
    # the same network in the loop, from the file and from memory
    m_file = PIRNetModel.from_checkpoint(load_checkpoint(out), ARRAY, CYL)
    m_mem = pirnet_model(ft.net, ft.checkpoint, prep)
    np.testing.assert_allclose(m_file.delta(POSES), m_mem.delta(POSES), rtol=1e-6, atol=1e-14)


# ----------------------------------------------------------------------------- corpus


def test_inventory_corpus_follows_the_physics_of_each_magnet():
    """Geometrically similar cylinders (Ø12 × 4 and Ø6 × 2 mm): the finite-size part of the
    field relative to the dipole goes as (size / distance)², so 4× at the same distance."""
    big = MagnetSpec("cylinder", 0.012, 0.0, 0.004, grade="N52")
    small = MagnetSpec("cylinder", 0.006, 0.0, 0.002, grade="N52")
    src = Source(ARRAY, RING, 1e-15, name="noise-free")
    c = make_corpus(src, "inventory-plain", seed=0, size=1200, magnets=[big, small])
    assert [m for m in c.magnets] == [big, small] and c.info["effects"] == ["finite_size"]
    rel = {}
    for k, m in enumerate((big, small)):
        sel = c.magnet_id == k
        assert np.allclose(c.moment[sel], m.nominal_moment_Am2)
        np.testing.assert_allclose(c.descriptor[sel], np.broadcast_to(RANGE.descriptor(m), (sel.sum(), 4)))
        np.testing.assert_allclose(c.B_sim[sel], dipole_field(c.pose[sel], ARRAY.positions, m.nominal_moment_Am2))
        np.testing.assert_allclose(c.B_real[sel], finite_magnet_field(m, c.pose[sel], ARRAY.positions),
                                   rtol=1e-9, atol=1e-13)
        low = sel & (c.pose[:, 2] < 0.065)  # at 60 mm
        r = np.linalg.norm(c.B_real[low] - c.B_sim[low], axis=(1, 2)) / np.linalg.norm(c.B_sim[low], axis=(1, 2))
        rel[k] = np.median(r)
    assert rel[0] > 1e-3  # ~0.7 % for the Ø12 × 4 disc: ~20× the noise at the nearest sensor
    assert 3.5 < rel[0] / rel[1] < 5.0


def test_inventory_corpus_keeps_the_domain_randomisation():
    src = Source(ARRAY, RING, 2.5e-7, name="test")
    c = make_corpus(src, "inventory", seed=1, size=1500, n_plants=6, n_magnets=5)
    assert c.info["effects"] == list(RANDOMIZED_EFFECTS) + ["finite_size"]
    assert len(c.magnets) == 5 and len({(m.shape, m.outer_diameter_m) for m in c.magnets}) == 5
    # magnets and plant truths are crossed: a magnet (its descriptor) does not name the plant
    for i in range(5):
        assert len(np.unique(c.plant_id[c.magnet_id == i])) == 6
    rel = np.linalg.norm(c.B_real - c.B_sim, axis=(1, 2)) / np.linalg.norm(c.B_sim, axis=(1, 2))
    assert 0.01 < np.median(rel) < 0.3  # the randomized effects' few to ten per cent
    with pytest.raises(ValueError, match="outside the prior's range"):
        make_corpus(src, "inventory", size=100, magnets=[MagnetSpec("cylinder", 0.03, 0.0, 0.01, grade="N52")])
    with pytest.raises(ValueError, match="inventory corpus"):
        make_corpus(src, "plain", size=100, magnets=[CYL])


def test_pretrain_on_the_inventory_writes_a_shared_prior(tmp_path):
    src = Source(ARRAY, RING, 2.5e-7, name="test", sha256="cd" * 32)
    pre = pretrain(src, corpus="inventory-plain", corpus_size=400, epochs=1, n_plants=4, n_magnets=4,
                   net_config=NetConfig(**{**SMALL, "n_descriptor": 4}))
    out = save_pretrained(tmp_path / "prior.pt", src, pre)
    ck = load_checkpoint(out)
    assert ck.shared_prior == RANGE and ck.meta["corpus"]["kind"] == "inventory-plain"
    assert len(ck.meta["corpus"]["magnets"]) == 4
    check_compatible(ck, ARRAY, CYL)
    with pytest.raises(ValueError, match="descriptor inputs"):
        pretrain(src, corpus="inventory", corpus_size=100, epochs=1, net_config=NetConfig(**SMALL))


def test_calib_pretrain_takes_the_inventory_corpus(tmp_path):
    out = tmp_path / "prior.pt"
    r = runner.invoke(app, ["pretrain", "--out", str(out), "--corpus", "inventory", "--epochs", "1",
                            "--corpus-size", "300"])
    assert r.exit_code == 0, r.output
    ck = load_checkpoint(out)
    assert ck.shared_prior is not None and ck.net_config.n_descriptor == 4
    assert ck.meta["shared_prior"]["descriptor"] == ["log_moment", "outer_diameter", "inner_ratio", "length"]
