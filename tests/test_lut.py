"""PIRNet-LUT: grid files, entries, the table file (shards, resume, refusals), the query
(interpolation, poles, edges, inverse lookup) and `calib lut`. Workspace: the paper's box,
x, y ∈ [−80, 80] mm, z ∈ [60, 140] mm, on the default simulated bench's array and magnet."""

import json
import math
import sys

import numpy as np
import pytest
from helpers import ctrl_c_after, random_poses, unit
from typer.testing import CliRunner

from calib.cli import app
from calib.config.bench import DEFAULT_BENCH, load_bench
from calib.config.loader import PROCEDURES_DIR, ProcedureError
from calib.data.files import OutputError
from calib.diagnosis.files import PHYSICS_SCHEMA, magnet_fingerprint
from calib.learning.checkpoint import save_checkpoint
from calib.lut import executors as job
from calib.lut.build import build_lut
from calib.lut.grid import LUTError, load_grid
from calib.lut.source import model_from_spec, model_spec
from calib.lut.table_file import partial_path, read_table
from calib.studies.lut_benchmark import gain_physics, perturbed_pirnet
from pirnet import lm
from pirnet.augmented import Physics
from pirnet.forward import DipoleModel
from pirnet.lut import (
    FLAG_ANGLE,
    FLAG_ENTRY,
    FLAG_OUTSIDE,
    STATUS_NOT_CONVERGED,
    STATUS_OK,
    Axis,
    LookupTable,
    LUTGrid,
    compute_entries,
)
from pirnet.pose import angles_to_axis, axis_to_angles, quat_angle, quat_mul, quat_slerp, quat_to_matrix, rotvec_to_quat

runner = CliRunner()
BENCH = load_bench(DEFAULT_BENCH)
ARRAY, MAGNET = BENCH.array, BENCH.magnet
GRIDS = PROCEDURES_DIR / "lut"
COARSE, TINY = GRIDS / "coarse.toml", GRIDS / "tiny.toml"
CLIP = 0.999 * ARRAY.full_scale_T


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def physics():
    return gain_physics(ARRAY, MAGNET)


@pytest.fixture(scope="module")
def coarse_table(tmp_path_factory, physics):
    out = tmp_path_factory.mktemp("lut") / "coarse.h5"
    build_lut(None, physics, COARSE, out)
    return out


def physics_file(path, phys: Physics):
    a = phys.array
    doc = {"schema": PHYSICS_SCHEMA, **phys.to_json(), "n_sensors": a.n,
           "fingerprint": {"positions_m": a.positions.tolist(), "rotations": None,
                           "grid_shape": list(a.grid_shape), "magnet": magnet_fingerprint(phys.magnet)}}
    path.write_text(json.dumps(doc))
    return path


def arrays(path):
    T = read_table(path, mmap=False)
    return T.dp, T.q, T.status


# ----------------------------------------------------------------------------- grids


def test_grid_files_give_the_papers_count_and_a_coarse_one_over_the_same_box():
    g = load_grid(GRIDS / "paper.toml")
    assert g.shape == (17, 33, 33, 19, 36)
    assert g.n_entries == 33 * 33 * 17 * 19 * 36 == 12_662_892
    assert g.azimuth.periodic and g.full_sphere
    assert g.distinct_entries() == 33 * 33 * 17 * (17 * 36 + 2)  # each pole once
    assert g.n_shards == 17 * 33
    np.testing.assert_allclose([g.x.start, g.x.stop, g.z.start, g.z.stop], [-0.08, 0.08, 0.06, 0.14], atol=1e-15)
    np.testing.assert_allclose([g.polar.step, g.azimuth.step], [math.radians(10)] * 2)
    np.testing.assert_allclose([g.x.step, g.y.step, g.z.step], [0.005] * 3, rtol=1e-14)
    np.testing.assert_allclose(g.z.values, np.linspace(0.06, 0.14, 17), rtol=0, atol=1e-16)
    c = load_grid(COARSE)
    assert 300 <= c.n_entries <= 3000
    assert (c.x.start, c.x.stop, c.z.start, c.z.stop) == pytest.approx((g.x.start, g.x.stop, g.z.start, g.z.stop))


@pytest.mark.parametrize("change, key", [("x_m = [-0.08, 0.08, 1]", "x_m"), ("y_m = [0.08, -0.08, 5]", "y_m"),
                                         ("z_m = [0.06, 0.14, 2.5]", "z_m"), ("z_m = [0.06, 0.14]", "z_m"),
                                         ("azimuth_deg = [0, 360, 37]", "azimuth_deg"),
                                         ("polar_deg = [0, 190, 20]", "polar_deg"), ("colour = 1", "colour"),
                                         ("x_mm = [-80, 80]", "x_mm")])  # the old keys in mm: refused
def test_grid_file_errors_name_the_file_and_key(tmp_path, change, key):
    text = COARSE.read_text()
    k = change.split(" = ")[0]
    lines = [ln for ln in text.splitlines() if not ln.startswith(k + " ")]
    p = tmp_path / "g.toml"
    p.write_text("\n".join(lines + [change]) + "\n")
    with pytest.raises(ProcedureError) as e:
        load_grid(p)
    msg = str(e.value)
    assert "\n" not in msg and str(p) in msg and key in msg


def test_shard_poses_cover_the_grid_with_each_pole_once():
    g = load_grid(COARSE)
    axes, index = g.axes()
    assert axes.shape[0] == 2 + 3 * 4 and index.shape == (5, 4)
    assert set(index[0]) == {0} and len(set(index[-1])) == 1  # a pole row is one axis
    np.testing.assert_array_equal(axes[index[0, 0]], [0, 0, 1])
    np.testing.assert_array_equal(axes[index[-1, 0]], [0, 0, -1])
    th, ph = np.meshgrid(g.polar.values[1:-1], g.azimuth.values, indexing="ij")
    np.testing.assert_allclose(axes[index[1:-1]], angles_to_axis(th, ph), atol=1e-15)
    poses, idx = g.shard_poses(7)
    iz, ix = g.shard_index(7)
    assert idx.shape == g.shard_shape and poses.shape == (5 * 14, 6)
    np.testing.assert_allclose(poses[idx[:, 2, 1], :3],
                               np.column_stack([np.full(5, g.x.values[ix]), g.y.values, np.full(5, g.z.values[iz])]))


# ----------------------------------------------------------------------------- entries


def test_the_dipole_itself_gives_a_zero_table():
    g = load_grid(COARSE)
    e = compute_entries(Physics(ARRAY, MAGNET, {}), g.shard_poses(4)[0], clip_T=CLIP)
    assert (e.status == STATUS_OK).all()
    assert np.abs(e.dp).max() < 1e-9
    assert quat_angle(e.q).max() < 1e-7


def test_an_entry_is_the_uncorrected_lm_error_at_the_grid_pose(physics):
    P = random_poses(3, 40)
    e = compute_entries(physics, P, clip_T=CLIP)
    B = physics.field(P)
    r = lm.solve(DipoleModel(ARRAY, MAGNET.nominal_moment_Am2), B, x0=P, valid=np.abs(B) < CLIP,
                 options=lm.LMOptions(chi2_accept=np.inf))
    np.testing.assert_allclose(e.dp, P[:, :3] - r.pose[:, :3], atol=1e-15)
    assert np.median(np.linalg.norm(e.dp, axis=1)) > 2e-4  # the mismatch is real (≫ rounding)
    u = np.einsum("pij,pj->pi", quat_to_matrix(e.q), r.pose[:, 3:])  # u = q ⊗ u_LM
    np.testing.assert_allclose(u, P[:, 3:], atol=1e-12)
    assert (e.status == STATUS_OK).all()


# ----------------------------------------------------------------------------- the file


def test_build_is_memory_mapped_and_inverse_lookup_recovers_grid_poses(coarse_table, physics):
    T = read_table(coarse_table)
    assert isinstance(T.dp, np.memmap) and T.attrs["schema"] == "pirnet-lut/1" and T.attrs["complete"]
    g = T.grid
    assert np.isfinite(T.dp).all() and (T.status == STATUS_OK).all()
    poses = np.concatenate([g.shard_poses(s)[0] for s in (6, 7, 8)])
    e = compute_entries(physics, poses, clip_T=CLIP)
    inside = T.inside(e.pose_lm) == 0
    assert inside.mean() > 0.8
    lm_err = np.linalg.norm(e.pose_lm[:, :3] - poses[:, :3], axis=1)
    d, fd = T.correct(e.pose_lm)
    i, fi = T.correct(e.pose_lm, inverse=True, iterations=6)
    assert (fd[inside] == 0).all() and (fi == 0).all()  # an edge pose's estimate may lie outside
    d_err = np.linalg.norm(d[:, :3] - poses[:, :3], axis=1)[inside]
    i_err = np.linalg.norm(i[:, :3] - poses[:, :3], axis=1)
    assert i_err.max() < 1e-7  # the table's own keys: the fixed point is the grid pose (float32)
    assert d_err.mean() < 0.5 * lm_err[inside].mean()
    ang = np.degrees(np.arctan2(np.linalg.norm(np.cross(i[:, 3:], poses[:, 3:]), axis=1),
                                np.sum(i[:, 3:] * poses[:, 3:], axis=1)))
    assert ang.max() < 1e-4


def test_model_specs_rebuild_the_same_numbers():
    m = perturbed_pirnet(ARRAY, MAGNET, small=True)
    P = random_poses(1, 30)
    for model in (m, gain_physics(ARRAY, MAGNET)):
        again = model_from_spec(model_spec(model))
        np.testing.assert_array_equal(again.field(P), model.field(P))
    d = m.delta(P)
    b = DipoleModel(ARRAY, m.moment).field(P)
    assert 0.01 < np.sqrt((d ** 2).mean() / (b ** 2).mean()) < 0.1  # a few % of the field


def test_resume_after_an_interruption_is_bit_identical(tmp_path, physics, coarse_table, monkeypatch):
    calls = []
    real = job.compute_shard

    def counted(*a, **kw):
        calls.append(a[2])
        return real(*a, **kw)

    monkeypatch.setattr(job, "compute_shard", counted)
    out = tmp_path / "t.h5"
    k = 4

    with pytest.raises(KeyboardInterrupt):  # entries: 100 per shard (5 y × 5 polar × 4 azimuth)
        build_lut(None, physics, COARSE, out, progress=ctrl_c_after(k * 100))
    assert not out.exists() and partial_path(out).exists()
    assert len(calls) == k
    with pytest.raises(OutputError, match="--resume"):  # a partial build is not silently restarted
        build_lut(None, physics, COARSE, out)
    seen = []
    b = build_lut(None, physics, COARSE, out, resume=True, progress=lambda d, n: seen.append((d, n)))
    assert b.shards_resumed == k and b.shards_computed == 15 - k
    assert sorted(calls[k:]) == list(range(k, 15))  # only the missing shards
    assert seen[0] == (k * 100, 1500) and seen[-1] == (1500, 1500)
    assert out.exists() and not partial_path(out).exists()
    for a, b_ in zip(arrays(out), arrays(coarse_table)):
        np.testing.assert_array_equal(a, b_)


def test_existing_output_is_refused_before_any_work(tmp_path, physics, monkeypatch):
    out = tmp_path / "t.h5"
    out.write_bytes(b"keep")
    monkeypatch.setattr(job, "compute_shard", lambda *a, **k: pytest.fail("computed before refusing"))
    with pytest.raises(OutputError, match="--overwrite"):
        build_lut(None, physics, TINY, out)
    assert out.read_bytes() == b"keep" and not partial_path(out).exists()


def test_a_partial_build_of_another_model_is_not_resumed(tmp_path, physics):
    out = tmp_path / "t.h5"
    with pytest.raises(KeyboardInterrupt):
        build_lut(None, physics, TINY, out, progress=lambda d, n: (_ for _ in ()).throw(KeyboardInterrupt)
                  if d else None)
    with pytest.raises(LUTError, match="started with --batch 256; resume with --batch 256"):
        build_lut(None, physics, TINY, out, resume=True, batch=64)  # a network's rounding may depend on it
    other = gain_physics(ARRAY, MAGNET, seed=5)
    with pytest.raises(LUTError, match="another model"):
        build_lut(None, other, TINY, out, resume=True)
    b = build_lut(None, other, TINY, out, overwrite=True)  # starts again
    assert b.shards_resumed == 0 and out.exists()


def test_a_partial_build_of_another_fine_tuned_model_is_not_resumed(tmp_path):
    """A PIRNet model trained again (other weights) is another model: its table is never
    resumed from the partial of the one before (what ``calib demo --resume`` relies on once it
    redid the fine-tuning); the same model resumes it."""
    first, again = (perturbed_pirnet(ARRAY, MAGNET, small=True, seed=s) for s in (1, 2))
    out = tmp_path / "t.h5"
    with pytest.raises(KeyboardInterrupt):
        build_lut(first, None, TINY, out, progress=lambda d, n: (_ for _ in ()).throw(KeyboardInterrupt)
                  if d else None)
    with pytest.raises(LUTError, match="was started with another model; pass --overwrite"):
        build_lut(again, None, TINY, out, resume=True)
    assert partial_path(out).exists() and not out.exists()
    b = build_lut(first, None, TINY, out, resume=True)
    assert b.shards_resumed == 1 and out.exists()


# ----------------------------------------------------------------------------- the query


def synthetic(grid: LUTGrid, dp_fn, q_fn, status=None) -> LookupTable:
    nz, nx, ny, nt, nf = grid.shape
    Z, X, Y, TH, PH = np.meshgrid(grid.z.values, grid.x.values, grid.y.values, grid.polar.values,
                                  grid.azimuth.values, indexing="ij")
    dp = dp_fn(np.stack([X, Y, Z], -1)).astype(np.float64)
    q = q_fn(TH, PH)
    st = np.zeros(grid.shape, np.uint8) if status is None else status
    return LookupTable(grid, dp, q, st)


def grid_of(polar=(0, 180, 30), azimuth=(0, 330, 30)):
    """The coarse box (5 × 5 × 3 positions) with angles (lo, hi, step) in degrees."""
    def angle(lo, hi, step, turn=False):
        return Axis.count(math.radians(lo), math.radians(hi), round((hi - lo) / step) + 1, periodic_turn=turn)

    return LUTGrid(Axis.count(-0.08, 0.08, 5), Axis.count(-0.08, 0.08, 5), Axis.count(0.06, 0.14, 3),
                   angle(*polar), angle(*azimuth, turn=True))


# The reference for the compiled query: the same interpolation written batched in numpy
# (pirnet.pose's quat_slerp / quat_to_matrix / axis_to_angles), flags included.

EDGE = 1e-6


def ref_locate(T: LookupTable, poses, clamp=False):
    g = T.grid
    P = poses.shape[0]
    flags = np.zeros(P, dtype=np.uint8)
    finite = np.isfinite(poses).all(axis=1)
    flags[~finite] = FLAG_OUTSIDE
    poses = np.where(finite[:, None], poses, [0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    theta, phi = axis_to_angles(poses[:, 3:6])
    base, frac = np.empty((P, 5), dtype=np.int64), np.empty((P, 5))
    for k, (ax, v) in enumerate(((g.z, poses[:, 2]), (g.x, poses[:, 0]), (g.y, poses[:, 1]), (g.polar, theta))):
        f = (v - ax.start) / ax.step
        if not clamp:
            flags[(f < -EDGE) | (f > ax.n - 1 + EDGE)] |= FLAG_OUTSIDE if k < 3 else FLAG_ANGLE
        i = np.clip(np.floor(f), 0, ax.n - 2).astype(np.int64)
        base[:, k], frac[:, k] = i, np.clip(f - i, 0.0, 1.0)
    az = g.azimuth
    f = (phi - az.start) / az.step
    if az.periodic:
        f = np.mod(f, az.n)
        f = np.where(f >= az.n, 0.0, f)
        j = np.floor(f).astype(np.int64)
        base[:, 4], frac[:, 4], j1 = j, f - j, (j + 1) % az.n
    else:
        f = np.where(f < -EDGE, f + 2 * math.pi / az.step, f)
        at_pole = (theta < 1e-9) | (theta > math.pi - 1e-9)
        if not clamp:
            flags[((f < -EDGE) | (f > az.n - 1 + EDGE)) & ~at_pole] |= FLAG_ANGLE
        j = np.clip(np.floor(f), 0, az.n - 2).astype(np.int64)
        base[:, 4], frac[:, 4], j1 = j, np.clip(f - j, 0.0, 1.0), j + 1
    nz, nx, ny, nt, nf = g.shape
    s = [nx * ny * nt * nf, ny * nt * nf, nt * nf, nf]
    two = np.array([0, 1])
    lin = (base[:, 0, None] * s[0] + two * s[0])[:, :, None, None, None, None] \
        + (base[:, 1, None] * s[1] + two * s[1])[:, None, :, None, None, None] \
        + (base[:, 2, None] * s[2] + two * s[2])[:, None, None, :, None, None] \
        + (base[:, 3, None] * s[3] + two * s[3])[:, None, None, None, :, None] \
        + np.stack([j, j1], axis=1)[:, None, None, None, None, :]
    return lin.reshape(P, 32), frac, flags


def ref_lookup(T: LookupTable, poses, clamp=False):
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 6)
    P = poses.shape[0]
    lin, t, flags = ref_locate(T, poses, clamp)
    ok = flags == 0
    lin = np.where(ok[:, None], lin, 0)
    dpf, qf, stf = (np.asarray(a).reshape(-1, k) for a, k in ((T.dp, 3), (T.q, 4), (T.status, 1)))
    w = np.ones((P, 1))
    for k in range(5):
        w = (w[:, :, None] * np.stack([1.0 - t[:, k], t[:, k]], axis=1)[:, None, :]).reshape(P, -1)
    bad = ((stf[lin, 0] != STATUS_OK) & (w > 0)).any(axis=1)
    flags[bad & ok] |= FLAG_ENTRY
    dp = np.einsum("pv,pvk->pk", w, dpf[lin].astype(np.float64))
    q = qf[lin].astype(np.float64).reshape(P, 2, 2, 2, 2, 2, 4)
    for k in (4, 3, 2, 1, 0):
        q = quat_slerp(q[..., 0, :], q[..., 1, :], t[:, k].reshape((P,) + (1,) * k))
    dp[flags != 0] = 0.0
    q[flags != 0] = (1.0, 0.0, 0.0, 0.0)
    return dp, q, flags


def ref_correct(T: LookupTable, pl, inverse=False, iterations=3):
    pl = np.asarray(pl, dtype=np.float64).reshape(-1, 6)
    with np.errstate(invalid="ignore"):  # a pose not finite is flagged and returned as given
        ul = pl[:, 3:6] / np.linalg.norm(pl[:, 3:6], axis=1, keepdims=True)
    cur = pl
    for _ in range(max(1, iterations) if inverse else 1):
        dp, q, flags = ref_lookup(T, cur, clamp=inverse)
        cur = np.column_stack([pl[:, :3] + dp, np.einsum("pij,pj->pi", quat_to_matrix(q), ul)])
    if inverse:
        flags = flags | ref_locate(T, cur)[2]
    return np.where((flags == 0)[:, None], cur, pl), flags


def hard_poses(g: LUTGrid, rng, n=400):
    """Random poses over (and a little beyond) the grid's box, with axes at and near the poles,
    on and across the azimuth seam, on grid angles, and positions on the box's faces and
    grid points; a few not finite."""
    lo = np.array([g.x.start, g.y.start, g.z.start])
    hi = np.array([g.x.stop, g.y.stop, g.z.stop])
    p = rng.uniform(lo - 0.05 * (hi - lo), hi + 0.05 * (hi - lo), (n, 3))
    face = rng.integers(0, 3, n // 4)
    p[np.arange(n // 4), face] = np.where(rng.random(n // 4) < 0.5, lo[face], hi[face])  # on a face
    k = n // 4 + np.arange(n // 8)
    steps = np.array([g.x.step, g.y.step, g.z.step])
    p[k] = lo + np.round(rng.uniform(0, 1, (n // 8, 3)) * (hi - lo) / steps) * steps  # on grid points
    th = rng.uniform(0, math.pi, n)
    ph = rng.uniform(-math.pi, math.pi, n)
    m = n // 8
    th[:m] = rng.choice([0.0, math.pi, 1e-10, math.pi - 1e-10, 1e-7, math.pi - 1e-7], m)  # poles
    ph[m:2 * m] = rng.choice([0.0, -1e-12, 1e-12, math.pi, -math.pi + 1e-15, g.azimuth.start,
                              g.azimuth.stop, g.azimuth.stop + 0.5 * g.azimuth.step], m)  # the seam
    th[2 * m:3 * m] = g.polar.start + g.polar.step * rng.integers(0, g.polar.n, m)  # grid angles
    u = angles_to_axis(th, ph) * rng.uniform(0.5, 2.0, (n, 1))  # not unit: only the direction counts
    u[:4] = [[0, 0, 1.0], [0, 0, -1.0], [0.0, -0.0, 2.0], [-0.0, 0.0, -0.5]]  # exact poles, signed zeros
    P = np.column_stack([p, u])
    P[-3:, [0, 4, 2]] = [np.nan, np.inf, np.nan]  # not finite
    return P


def random_table(g: LUTGrid, rng, *, dtype=np.float32, bad=0) -> LookupTable:
    dp = (rng.normal(size=g.shape + (3,)) * 1e-3).astype(dtype)
    q = np.column_stack([np.ones(g.n_entries), rng.normal(size=(g.n_entries, 3)) * 0.05])
    q = (q / np.linalg.norm(q, axis=1, keepdims=True)).reshape(g.shape + (4,))
    q[rng.random(g.shape) < 0.1] *= -1  # either sign of a rotation
    st = np.zeros(g.shape, np.uint8)
    st.reshape(-1)[rng.choice(g.n_entries, bad, replace=False)] = STATUS_NOT_CONVERGED
    return LookupTable(g, dp, q.astype(dtype), st)


@pytest.mark.parametrize("grid", ["coarse", "partial", "shifted"])
def test_the_compiled_query_is_the_numpy_interpolation(grid, coarse_table):
    rng = np.random.default_rng(11)
    if grid == "coarse":  # a built table, memory-mapped float32
        tables = [read_table(coarse_table)]
        g = tables[0].grid
    else:  # a grid missing part of the sphere; one whose azimuth starts below 0 (random tables)
        g = grid_of(polar=(0, 90, 30), azimuth=(0, 90, 30)) if grid == "partial" else \
            grid_of(polar=(10, 170, 40), azimuth=(-20, 310, 30))
        tables = [random_table(g, rng), random_table(g, rng, dtype=np.float64, bad=3)]
    P = hard_poses(g, rng)
    for T in tables:
        for clamp in (True, False):
            dp, q, f = T.lookup(P, clamp=clamp)
            rdp, rq, rf = ref_lookup(T, P, clamp)
            np.testing.assert_array_equal(f, rf)
            np.testing.assert_allclose(dp, rdp, rtol=0, atol=1e-15)
            np.testing.assert_allclose(q, rq, rtol=0, atol=1e-12)
        assert 0.1 < (f == 0).mean() < 0.95  # the sample has poses on the grid and beyond it
        np.testing.assert_array_equal(T.inside(P), ref_locate(T, P)[2])
        for inverse in (False, True):
            c, f = T.correct(P, inverse=inverse)
            rc, rf = ref_correct(T, P, inverse)
            np.testing.assert_array_equal(f, rf)
            np.testing.assert_allclose(c, rc, rtol=0, atol=1e-12)
            for i in range(0, len(P), 37):  # one frame at a time (the plain loop): the same numbers
                c1, f1 = T.correct(P[i], inverse=inverse)
                assert c1.shape == (6,) and f1 == f[i]
                np.testing.assert_allclose(c1, c[i], rtol=0, atol=1e-15)


def test_compiled_quaternion_helpers_are_the_numpy_formulas():
    from pirnet.pose import nb_axis_to_angles, nb_quat_rotate, nb_quat_slerp

    rng = np.random.default_rng(3)
    a = unit(rng.normal(size=(200, 4)))
    b = np.concatenate([unit(rng.normal(size=(100, 4))), -a[100:150],  # opposite sign: the same rotation
                        unit(a[150:] + rng.normal(size=(50, 4)) * 1e-8)])  # below the nlerp threshold
    t = rng.uniform(0, 1, 200)
    got = np.array([nb_quat_slerp(tuple(x), tuple(y), s) for x, y, s in zip(a, b, t)])
    np.testing.assert_allclose(got, quat_slerp(a, b, t), rtol=0, atol=1e-15)
    v = rng.normal(size=(200, 3))
    got = np.array([nb_quat_rotate(tuple(x * 1.7), tuple(w)) for x, w in zip(a, v)])  # non-unit q: as R(q/|q|)
    np.testing.assert_allclose(got, np.einsum("pij,pj->pi", quat_to_matrix(a), v), rtol=0, atol=1e-14)
    u = np.concatenate([rng.normal(size=(100, 3)), [[0, 0, 1.0], [0, 0, -2.0], [1e-300, 0, -1], [-1, -0.0, 0],
                                                     [-1, 0.0, 0], [0, 0, 0]]])
    th, ph = axis_to_angles(u)
    got = np.array([nb_axis_to_angles(*x) for x in u])
    np.testing.assert_allclose(got, np.column_stack([th, ph]), rtol=0, atol=1e-15)  # libm vs numpy: 1 ulp
    np.testing.assert_array_equal(got[-6:], [[0, 0], [math.pi, 0], [math.pi - 1e-300, 0], [math.pi / 2, math.pi],
                                             [math.pi / 2, math.pi], [0, 0]])  # poles, -π → π, zero


def test_trilinear_and_slerp_are_exact_where_they_should_be():
    g = grid_of()
    M = np.array([[1.0, 0.2, -0.3], [0.1, -0.5, 0.4], [0.3, 0.3, 0.2]]) * 1e-2
    # q: a turn about z of 0.05·φ — slerp between two turns about one axis is the turn in between
    T = synthetic(g, lambda p: p @ M.T + [1e-3, -2e-3, 5e-4],
                  lambda th, ph: rotvec_to_quat(np.stack([0 * ph, 0 * ph, 0.05 * ph], -1)))
    rng = np.random.default_rng(0)
    n = 200
    th = rng.uniform(0.01, math.pi - 0.01, n)
    ph = rng.uniform(0.01, math.radians(329), n)  # not across the 330° → 360° wrap
    P = np.column_stack([rng.uniform(-0.08, 0.08, (n, 2)), rng.uniform(0.06, 0.14, n), angles_to_axis(th, ph)])
    dp, q, f = T.lookup(P)
    assert (f == 0).all()
    np.testing.assert_allclose(dp, P[:, :3] @ M.T + [1e-3, -2e-3, 5e-4], atol=1e-15)
    want = rotvec_to_quat(np.column_stack([0 * ph, 0 * ph, 0.05 * ph]))
    np.testing.assert_allclose(q, want, atol=1e-12)
    # eq. 6: the corrected pose is p_LM + Δp and q ⊗ u_LM
    c, _ = T.correct(P)
    np.testing.assert_allclose(c[:, :3], P[:, :3] + dp, atol=1e-15)
    np.testing.assert_allclose(c[:, 3:], np.einsum("pij,pj->pi", quat_to_matrix(q), P[:, 3:]), atol=1e-12)


def test_azimuth_wraps_and_the_poles_have_no_azimuth(coarse_table):
    T = read_table(coarse_table)
    # across the wrap: between 270° and 360° the correction moves continuously to that at 0°
    base = np.array([0.01, -0.02, 0.09])
    th = math.radians(60)
    ph = np.radians([-1e-6, 0.0, 1e-6, 359.999999])
    P = np.column_stack([np.tile(base, (4, 1)), angles_to_axis(np.full(4, th), ph)])
    dp, q, f = T.lookup(P)
    assert (f == 0).all()
    assert np.abs(dp - dp[1]).max() < 1e-9 and quat_angle(quat_mul(q, q[1] * [1, -1, -1, -1])).max() < 1e-6
    for pole_th in (0.0, math.pi):
        phis = np.linspace(-math.pi, math.pi, 13)
        for eps in (0.0, 1e-8):
            t = abs(pole_th - eps)
            P = np.column_stack([np.tile(base, (13, 1)), angles_to_axis(np.full(13, t), phis)])
            dp, q, f = T.lookup(P)
            assert (f == 0).all() and np.isfinite(dp).all() and np.isfinite(q).all()
            assert np.abs(dp - dp[0]).max() < 1e-9  # the same at every azimuth
            assert quat_angle(quat_mul(q, q[0] * [1, -1, -1, -1])).max() < 1e-6


def test_outside_the_grid_is_flagged_and_returned_uncorrected(coarse_table):
    T = read_table(coarse_table)
    P = np.array([[0.0, 0.0, 0.1, 0.0, 0.6, 0.8],
                  [0.081, 0.0, 0.1, 0.0, 0.6, 0.8],
                  [0.0, -0.09, 0.1, 0.0, 0.6, 0.8],
                  [0.0, 0.0, 0.059, 0.0, 0.6, 0.8],
                  [0.0, 0.0, np.nan, 0.0, 0.6, 0.8]])
    for inverse in (False, True):
        c, f = T.correct(P, inverse=inverse)
        assert f[0] == 0 and (f[1:] & FLAG_OUTSIDE).all()
        np.testing.assert_array_equal(c[1:], P[1:])
        assert np.abs(c[0] - P[0]).max() > 1e-5
    one, f1 = T.correct(P[0])
    np.testing.assert_array_equal(one, T.correct(P[:1])[0][0])
    assert f1 == 0


def test_a_partial_angular_grid_flags_other_axes_but_not_its_pole():
    g = grid_of(polar=(0, 90, 30), azimuth=(0, 90, 30))
    assert not g.azimuth.periodic
    T = synthetic(g, lambda p: 0 * p + 1e-3, lambda th, ph: np.stack([np.ones_like(th)] + [0 * th] * 3, -1))
    ax = np.array([angles_to_axis(0.5, 0.5), angles_to_axis(0.5, 2.0), angles_to_axis(2.0, 0.5), [0, 0, 1.0]])
    P = np.column_stack([np.zeros((4, 2)), np.full(4, 0.1), ax])
    _, f = T.correct(P)
    np.testing.assert_array_equal(f, [0, FLAG_ANGLE, FLAG_ANGLE, 0])


def test_a_failed_entry_flags_the_queries_that_need_it():
    g = grid_of()
    st = np.zeros(g.shape, np.uint8)
    st[1, 2, 2, 2, 3] = STATUS_NOT_CONVERGED  # z 100, x 0, y 0, θ 60°, φ 90°
    T = synthetic(g, lambda p: 0 * p + 1e-3, lambda th, ph: np.stack([np.ones_like(th)] + [0 * th] * 3, -1), st)
    near = [0.01, 0.01, 0.11, *angles_to_axis(math.radians(65), math.radians(95))]
    far = [0.05, 0.05, 0.07, *angles_to_axis(math.radians(65), math.radians(95))]
    on_other = [0.0, 0.0, 0.1, *angles_to_axis(math.radians(60), math.radians(120))]  # weight 0 on it
    c, f = T.correct(np.array([near, far, on_other]))
    np.testing.assert_array_equal(f, [FLAG_ENTRY, 0, 0])
    np.testing.assert_array_equal(c[0], near)


# ----------------------------------------------------------------------------- sources and the command


def test_a_checkpoint_builds_and_a_foreign_physics_is_refused(tmp_path):
    m = perturbed_pirnet(ARRAY, MAGNET, small=True)
    ck = tmp_path / "m.pt"
    save_checkpoint(ck, m.net, kind="pirnet", net_config=m.net.cfg, scaling=m.scaling, array=ARRAY, magnet=MAGNET)
    b = build_lut(ck, None, TINY, tmp_path / "t.h5")
    T = read_table(b.out)
    assert T.attrs["model_path"] == str(ck) and len(T.attrs["model_sha256"]) == 64
    assert T.attrs["base"] == "PIRNet on the point dipole" and (T.status == STATUS_OK).all()
    # the same numbers as the model object itself (float32 network in both)
    b2 = build_lut(m, None, TINY, tmp_path / "t2.h5")
    for a, c in zip(arrays(b.out), arrays(b2.out)):
        np.testing.assert_array_equal(a, c)
    pf = physics_file(tmp_path / "physics.json", gain_physics(ARRAY, MAGNET))
    with pytest.raises(LUTError, match="point dipole"):
        build_lut(ck, pf, TINY, tmp_path / "t3.h5")


def test_cli_builds_the_table_of_a_physics_alone_and_refuses_to_overwrite(tmp_path):
    pf = physics_file(tmp_path / "physics.json", gain_physics(ARRAY, MAGNET))
    out = tmp_path / "luts" / "ring.h5"  # the folder is made
    r = runner.invoke(app, ["lut", "--physics", str(pf), "--grid", str(TINY), "--out", str(out)])
    assert r.exit_code == 0, r.output
    T = read_table(out)
    assert T.attrs["model_kind"] == "physics" and T.attrs["physics_path"] == str(pf)
    assert T.grid.n_entries == 162 and np.abs(T.dp).max() > 1e-5
    r = runner.invoke(app, ["lut", "--physics", str(pf), "--grid", str(TINY), "--out", str(out)])
    assert r.exit_code == 2 and "file exists" in r.output and "--overwrite" in r.output
    r = runner.invoke(app, ["lut", "--grid", str(TINY), "--out", str(tmp_path / "x.h5")])
    assert r.exit_code == 2 and "--model" in r.output


def test_cli_ray_without_ray_says_how_to_install(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray → ImportError
    pf = physics_file(tmp_path / "physics.json", gain_physics(ARRAY, MAGNET))
    r = runner.invoke(app, ["lut", "--physics", str(pf), "--grid", str(TINY), "--out", str(tmp_path / "t.h5"),
                            "--ray", "auto"])
    assert r.exit_code == 2
    assert "pip install -e '.[cluster]'" in r.output and len(r.output.strip().splitlines()) == 1
    assert not (tmp_path / "t.h5.partial").exists()


def test_float32_storage_rounds_far_below_the_correction(physics):
    e = compute_entries(physics, random_poses(9, 50), clip_T=CLIP)
    r32 = np.abs(e.dp.astype(np.float32) - e.dp).max()
    assert r32 < 1e-6 * np.median(np.abs(e.dp))
    assert quat_angle(quat_mul(e.q.astype(np.float32).astype(float), e.q * [1, -1, -1, -1])).max() < 1e-6
