"""Dynamic tracking: the adaptive Kalman filter (pirnet.tracking.filter), the linear blind
source separation (pirnet.tracking.bss) and the per-frame tracker (calib.track.run).

Workspace: the 5 × 5 array of 40 mm pitch, the paper's ring magnet 70–90 mm above it; the
"LM noise" of a frame is what the dipole LM makes of readings with the QMC5883L's σ
(0.25 µT), and its covariance is the LM's (the Cramér–Rao bound)."""

import h5py
import numpy as np
import pytest

from calib.config.sim import EffectConfig
from calib.data.files import OutputError
from calib.localize import QUALITY, Method
from calib.sim.plant import Plant
from calib.track.run import TRACK_FLAGS, TRACK_SCHEMA, frame_jitter_m, track_stream, write_track
from pirnet import lm
from pirnet.dipole import dipole_field
from pirnet.forward import DipoleModel
from pirnet.geometry import MagnetSpec, SensorArray
from pirnet.pose import axis_angle_between
from pirnet.tracking.bss import InterferenceSeparator, SeparatorConfig
from pirnet.tracking.filter import FilterConfig, PoseFilter

ARR = SensorArray.grid(5, 5, 0.04, full_scale_T=8e-4, lsb_T=1e-4 / 3000)
RING = MagnetSpec.paper_ring()
MODEL = DipoleModel.for_magnet(ARR, RING)
SIGMA = 2.5e-7  # T, the sensors' noise
HOLD = np.array([0.01, -0.005, 0.08, 0.6, 0.0, 0.8])


def lm_frames(poses, seed, sigma=SIGMA):
    """The LM's solution of each pose's dipole readings with noise ``sigma`` (scalar or
    per frame (F,)), the LM told the nominal σ."""
    B = dipole_field(poses, ARR.positions, RING.nominal_moment_Am2)
    B = B + np.random.default_rng(seed).normal(size=B.shape) * np.broadcast_to(sigma, len(poses))[:, None, None]
    return lm.solve(MODEL, B, noise_T=SIGMA)


def run_filter(t, r, config=None):
    f = PoseFilter(config or FilterConfig())
    return f, [f.update(t[k], r.pose[k], r.cov[k, :5, :5], r.basis[k]) for k in range(len(t))]


def hold(F):
    return np.tile(HOLD, (F, 1))


# ------------------------------------------------------------------ the filter


def test_filter_halves_the_jitter_of_a_static_hold():
    F = 600
    t = np.arange(F) / 200.0  # the sensor's rate
    r = lm_frames(hold(F), seed=1)
    _, out = run_filter(t, r)
    filt = np.array([o.pose6 for o in out])
    raw_jitter, filt_jitter = frame_jitter_m(r.pose[100:]), frame_jitter_m(filt[100:])
    assert filt_jitter <= 0.5 * raw_jitter, (filt_jitter, raw_jitter)
    # and it is nearer the truth, not merely smoother
    def err(p):
        return np.linalg.norm(p[100:, :3] - HOLD[:3], axis=1).mean()
    assert err(filt) < 0.8 * err(r.pose)


def test_filter_follows_a_constant_velocity_line_without_bias():
    F = 600
    t = np.arange(F) / 100.0
    v = np.array([0.02, 0.01, 0.0])  # 22 mm/s
    pos = np.array([-0.05, -0.02, 0.08]) + t[:, None] * v
    poses = np.column_stack([pos, np.tile(HOLD[3:], (F, 1))])
    r = lm_frames(poses, seed=2)
    f, out = run_filter(t, r)
    filt = np.array([o.pose6 for o in out])
    along = (filt[150:, :3] - pos[150:]) @ (v / np.linalg.norm(v))
    # a filter that lagged (no velocity state) would trail by ~v·τ, about 1 mm here
    assert abs(along.mean()) < 1e-5, along.mean()
    np.testing.assert_allclose(out[-1].velocity_m_s, v, atol=3e-3)
    raw_rms = np.sqrt(((r.pose[150:, :3] - pos[150:]) ** 2).sum(1).mean())
    filt_rms = np.sqrt(((filt[150:, :3] - pos[150:]) ** 2).sum(1).mean())
    assert filt_rms < 0.8 * raw_rms
    assert f.gated <= 1


def test_filter_axis_stays_on_the_sphere_across_the_pole_with_uneven_steps():
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.008, 0.012, 700))  # not periodic ...
    t = t[np.sort(rng.choice(700, 600, replace=False))]  # ... and with frames missing
    ang = -1.0 + (2.0 / 6.0) * (t - t[0])  # rad: through +z (the pole of every angle chart)
    axes = np.column_stack([np.sin(ang) * np.cos(0.3), np.sin(ang) * np.sin(0.3), np.cos(ang)])
    poses = np.column_stack([np.tile([0.0, 0.01, 0.08], (len(t), 1)), axes])
    r = lm_frames(poses, seed=3)
    f, out = run_filter(t, r)
    fa = np.array([o.pose6[3:] for o in out])
    np.testing.assert_allclose(np.linalg.norm(fa, axis=1), 1.0, atol=1e-12)
    e_f = np.degrees(axis_angle_between(fa, axes))[50:]
    e_r = np.degrees(axis_angle_between(r.pose[:, 3:], axes))[50:]
    near_pole = np.abs(ang[50:]) < 0.1
    assert near_pole.sum() > 30
    assert e_f.max() < 0.5 and e_f[near_pole].max() < 0.5
    assert e_f.mean() < 0.85 * e_r.mean()
    assert out[-1].axis_rate_rad_s == pytest.approx(1.0 / 3.0, rel=0.3)
    assert f.gated <= 1 and f.resets == 0
    for o in out[::50]:  # the covariance's basis is the tangent plane of the output axis
        np.testing.assert_allclose(o.basis @ o.pose6[3:], 0.0, atol=1e-12)
        np.testing.assert_allclose(np.cross(o.basis[0], o.basis[1]), o.pose6[3:], atol=1e-12)


def test_filter_adapts_R_upward_when_the_noise_grows():
    F = 900
    t = np.arange(F) / 100.0
    sigma = np.where(np.arange(F) < 300, SIGMA, 3 * SIGMA)  # the LM is still told SIGMA
    r = lm_frames(hold(F), seed=4, sigma=sigma)
    f, out = run_filter(t, r)
    nis = np.array([o.nis for o in out])
    assert 3.5 < np.nanmean(nis[600:]) < 7.0  # back to its expectation, 5 (dof)
    assert f.r_scale > 4.0
    f0, out0 = run_filter(t, r, FilterConfig(adapt=False))
    assert np.nanmean([o.nis for o in out0[600:]]) > 15.0
    assert f0.gated > 100 > f.gated


def test_filter_gates_a_10_sigma_spike():
    F = 300
    t = np.arange(F) / 100.0
    r = lm_frames(hold(F), seed=5)
    z = r.pose.copy()
    sd = np.sqrt(r.cov[200, 0, 0])
    z[200, 0] += 10 * sd
    f = PoseFilter()
    out = [f.update(t[k], z[k], r.cov[k, :5, :5], r.basis[k]) for k in range(F)]
    assert out[200].gated and out[200].nis > 50
    assert not any(o.gated for o in out[190:200])
    assert f.gated == sum(o.gated for o in out) <= 2
    assert abs(out[200].pose6[0] - HOLD[0]) < 1.5 * sd  # not pulled by the spike
    f1 = PoseFilter(FilterConfig(gate_probability=1.0))
    out1 = [f1.update(t[k], z[k], r.cov[k, :5, :5], r.basis[k]) for k in range(F)]
    assert not out1[200].gated and out1[200].pose6[0] - out[200].pose6[0] > 2 * sd


def test_filter_restarts_after_a_jump_and_refuses_time_going_back():
    f = PoseFilter(FilterConfig(max_gated_run=5))
    C = np.diag([1e-8] * 3 + [1e-4] * 2)
    for k in range(50):
        f.update(k * 0.01, HOLD, C)
    jumped = HOLD + np.array([0.02, 0, 0, 0, 0, 0])
    outs = [f.update(0.5 + k * 0.01, jumped, C) for k in range(6)]
    assert [o.gated for o in outs[:4]] == [True] * 4 and outs[4].restarted and f.resets == 1
    np.testing.assert_allclose(outs[5].pose6[:3], jumped[:3], atol=1e-4)
    with pytest.raises(ValueError, match="backwards"):
        f.update(0.1, HOLD, C)
    # frames that only predict: after max_gap_s without a measurement there is no state to trust
    t_last = 0.55
    for k in range(1, 5):
        assert np.isnan(f.predict(t_last + 0.1 * k).nis)
    with pytest.raises(ValueError, match="max_gap_s"):
        f.predict(t_last + 0.6)
    assert f.update(t_last + 0.7, HOLD, C).restarted and f.resets == 2
    with pytest.raises(ValueError, match="window"):
        FilterConfig(window=1)
    with pytest.raises(ValueError, match="accel_std_m_s2"):
        FilterConfig(accel_std_m_s2=-1.0)


# ------------------------------------------------------------------ the tracker

LINE_F = 300


def line_stream(seed=6, effects=(), F=LINE_F, rate=100.0):
    """A line across the array through the plant (``readings_at``), with the sensors' noise."""
    t = np.arange(F) / rate
    pos = np.column_stack([np.linspace(-0.03, 0.03, F), np.full(F, 0.01), np.full(F, 0.085)])
    poses = np.column_stack([pos, np.tile(HOLD[3:], (F, 1))])
    plant = Plant(ARR, RING, EffectConfig(set(effects)))
    B = np.stack([plant.readings_at(poses[k], t[k])[0] for k in range(F)])
    return t, poses, B + np.random.default_rng(seed).normal(scale=SIGMA, size=B.shape)


def lm_method():
    return Method("lm", "dipole LM", model=MODEL)


def test_warm_start_gives_the_cold_start_poses_in_fewer_iterations():
    t, poses, B = line_stream()
    warm = track_stream(B, t, lm_method(), noise_T=SIGMA)
    cold = track_stream(B, t, lm_method(), noise_T=SIGMA, warm_start=False)
    assert warm.warm[1:].all() and not cold.warm.any()
    np.testing.assert_allclose(warm.pose[:, :3], cold.pose[:, :3], atol=1e-6, rtol=0)
    assert warm.iterations.sum() < 0.8 * cold.iterations.sum()
    assert (warm.reasons == 0).all() and warm.dropped.size == 0
    assert np.linalg.norm(warm.pose[:, :3] - poses[:, :3], axis=1).max() < 1e-3


class SlowMethod:
    """The dipole LM as a method that takes ``cost_s`` of a fake clock per frame."""

    def __init__(self, clock, cost_s):
        self.inner, self.clock, self.cost_s = lm_method(), clock, cost_s
        self.name, self.label, self.model, self.files = "lm", "slow LM", MODEL, {}

    def solve(self, *a, **k):
        self.clock.t += self.cost_s
        return self.inner.solve(*a, **k)


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def now(self):
        return self.t

    def sleep(self, s):
        self.t += max(s, 0.0)


@pytest.mark.parametrize("cost_s", [0.0256, 0.0047])
def test_realtime_replay_counts_every_dropped_frame(cost_s):
    """A buffer of one frame: the solver always takes the newest, the older ones are lost."""
    t, _, B = line_stream(F=60)
    period = 0.01
    clock = FakeClock()
    res = track_stream(B, t, SlowMethod(clock, cost_s), noise_T=SIGMA, realtime=True, clock=clock,
                       filter=FilterConfig(), buffer_frames=1)
    F = len(t)
    if cost_s < period:  # keeps up: every frame is solved, each waits for its arrival
        expected = np.arange(F)
    else:  # always busy: at the end of the j-th solve (j·cost) the newest arrived frame is next
        expected = np.unique(np.minimum(np.floor(np.arange(F) * cost_s / period + 1e-9).astype(int), F - 1))
    np.testing.assert_array_equal(np.flatnonzero(res.processed), expected)
    np.testing.assert_array_equal(res.dropped, np.setdiff1d(np.arange(F), expected))
    s = res.summary()
    assert s["dropped"]["count"] == F - expected.size == len(s["dropped"]["indices"])
    dropped_bit = (res.reasons & TRACK_FLAGS["dropped"]) != 0
    np.testing.assert_array_equal(np.flatnonzero(dropped_bit), res.dropped)
    assert np.isnan(res.pose[res.dropped]).all() and np.isnan(res.latency_s[res.dropped]).all()
    np.testing.assert_allclose(res.compute_s[expected], cost_s, atol=1e-12)
    # latency: from the frame's arrival (its time) to its output, waiting included
    assert (res.latency_s[expected] >= cost_s - 1e-12).all()
    if cost_s > period:
        assert res.latency_s[expected[1:]].max() > cost_s
    assert s["rate_hz"] == pytest.approx(1.0 / cost_s)


def test_tracking_with_the_filter_and_the_track_file(tmp_path):
    t, poses, B = line_stream(seed=7)
    valid = np.ones(B.shape[:2], dtype=bool)
    valid[:, 3] = False  # a dead sensor
    B[100, 5] += 4e-6  # a glitch on one frame
    res = track_stream(B, t, lm_method(), noise_T=SIGMA, valid=valid, filter=FilterConfig())
    s = res.summary(gt=poses)
    assert s["processed"] == LINE_F and s["dropped"]["count"] == 0
    assert s["pos_err_mm"]["filtered"]["mean"] < s["pos_err_mm"]["raw"]["mean"]
    assert res.gated_count == s["gated"]
    out = tmp_path / "track.h5"
    write_track(out, res, pose_gt=poses, dataset=None)
    with h5py.File(out) as f:
        assert f.attrs["schema"] == TRACK_SCHEMA
        np.testing.assert_array_equal(f["t"][()], t)
        np.testing.assert_array_equal(f["pose_filtered"][()], res.pose_filtered)
        np.testing.assert_array_equal(f["flag_reasons"][()], res.reasons)
        assert f["dropped"].shape == (0,) and f["latency_s"].shape == (LINE_F,)
        assert "gated" in f["flag_reasons"].attrs["meaning"]
    with pytest.raises(OutputError):
        write_track(out, res, overwrite=False)
    with pytest.raises(ValueError, match="realtime"):
        track_stream(B, t, lm_method(), rate_hz=200.0)


def test_a_frame_without_the_magnet_is_flagged_and_kept_out_of_the_filter():
    t, poses, B = line_stream(seed=8, F=80)
    B[40] = np.random.default_rng(0).normal(scale=SIGMA, size=B[40].shape)  # the magnet's field gone
    res = track_stream(B, t, lm_method(), noise_T=SIGMA, filter=FilterConfig())
    assert res.reasons[40] & QUALITY["no_signal"]
    assert not res.warm[41]  # no warm start from a frame that cannot be trusted
    assert np.isnan(res.nis[40]) and np.isfinite(res.pose_filtered[40]).all()  # predicted only
    assert np.linalg.norm(res.pose_filtered[40, :3] - poses[40, :3]) < 1e-3


# ------------------------------------------------------------------ blind source separation


def test_separation_recovers_a_known_interferer():
    W = 100
    t = np.arange(W) / 100.0
    pos = np.column_stack([np.linspace(-0.01, 0.01, W), np.full(W, 0.005), np.full(W, 0.09)])
    poses = np.column_stack([pos, np.tile(HOLD[3:], (W, 1))])
    Bm = dipole_field(poses, ARR.positions, RING.nominal_moment_Am2)
    pattern = dipole_field(np.array([[0.10, 0.08, 0.04, 0, 0, 1.0]]), ARR.positions, 1.0)[0]
    amp = 0.02 * np.sign(np.sin(2 * np.pi * 3.3 * t + 0.3))  # A·m²: a source switching on and off
    Bi = amp[:, None, None] * pattern  # ~5 µT RMS against the magnet's ~40 µT
    B = Bm + Bi + np.random.default_rng(9).normal(scale=SIGMA, size=Bm.shape)
    sep = InterferenceSeparator(SeparatorConfig(), MODEL, noise_T=SIGMA)
    clean, info = sep.clean(B)
    assert len(info.removed) >= 1 and info.gain > 0.9
    corr = abs(np.corrcoef(info.sources[:, info.removed[0]], amp)[0, 1])
    assert corr > 0.95
    assert np.linalg.norm(info.interference - Bi) < 0.3 * np.linalg.norm(Bi)
    def err(X):
        return np.linalg.norm(lm.solve(MODEL, X, noise_T=SIGMA).pose[:, :3] - pos, axis=1).mean()
    assert err(clean) < 0.3 * err(B)
    # streaming: frames pass unchanged until a window is in, then the learnt removal applies
    s2 = InterferenceSeparator(SeparatorConfig(), MODEL, noise_T=SIGMA)
    out = np.stack([s2.push(b) for b in B])
    np.testing.assert_array_equal(out[:W - 1], B[:W - 1])
    assert s2.learnings == 1 and s2.active


def test_separation_on_the_plants_moving_instrument_does_no_harm():
    """The plant's ``moving_ferromagnetic`` effect: an induced dipole driven by the magnet's
    own field, sliding across the array. Measured (docs/results.md): its interference is
    neither independent of the magnet's signal nor a fixed pattern, and linear BSS finds
    nothing it can remove that lets the dipole explain the readings better; what the test
    holds is that the separator then leaves the readings alone instead of degrading them."""
    t, poses, B = line_stream(seed=10, effects=("moving_ferromagnetic",), F=500, rate=50.0)
    base = track_stream(B, t, lm_method(), noise_T=SIGMA)
    sep = track_stream(B, t, lm_method(), noise_T=SIGMA, separator=SeparatorConfig())
    e_lm = np.linalg.norm(base.pose[:, :3] - poses[:, :3], axis=1)
    e_bss = np.linalg.norm(sep.pose[:, :3] - poses[:, :3], axis=1)
    clean = track_stream(line_stream(seed=10, F=500, rate=50.0)[2], t, lm_method(), noise_T=SIGMA)
    e_clean = np.linalg.norm(clean.pose[:, :3] - poses[:, :3], axis=1)
    assert e_lm.mean() > 1.5 * e_clean.mean()  # the instrument does disturb the LM
    assert e_bss.mean() <= 1.05 * e_lm.mean()
    assert sep.summary()["separator"]["learnings"] >= 1


class StallingMethod(SlowMethod):
    """``cost_s`` per frame, and one stall of ``stall_s`` at frame ``at``."""

    def __init__(self, clock, cost_s, stall_s, at):
        super().__init__(clock, cost_s)
        self.stall_s, self.at, self.calls = stall_s, at, 0

    def solve(self, *a, **k):
        self.calls += 1
        if self.calls == self.at + 2:  # +1: the untimed warm-up solve before the clock starts
            self.clock.t += self.stall_s
        return super().solve(*a, **k)


def test_after_a_stall_the_solver_catches_up_and_loses_nothing():
    """A 120 ms stall at 100 Hz: 12 frames wait in the buffer and are all solved, in order,
    once the solver is free; the worst latency shows the stall, the p99 reported beside it."""
    t, _, B = line_stream(F=60)
    clock = FakeClock()
    res = track_stream(B, t, StallingMethod(clock, 0.002, 0.120, at=20), noise_T=SIGMA, realtime=True, clock=clock)
    assert res.dropped.size == 0 and res.processed.all()
    s = res.summary()
    assert s["dropped"]["count"] == 0
    assert s["latency_ms"]["max"] == pytest.approx(122.0, abs=1e-6)  # the stalled frame: stall + its solve
    assert s["latency_ms"]["p99"] <= s["latency_ms"]["max"] and s["latency_ms"]["median"] == pytest.approx(2.0)
    # caught up: a few frames after the stall the latency is one solve again
    assert res.latency_s[40:].max() == pytest.approx(0.002, abs=1e-9)


def test_a_buffer_overflow_loses_the_oldest_frames_and_says_so():
    """The same stall with a buffer of 4: of the 12 frames that arrive meanwhile the oldest go."""
    t, _, B = line_stream(F=60)
    clock = FakeClock()
    res = track_stream(B, t, StallingMethod(clock, 0.002, 0.120, at=20), noise_T=SIGMA, realtime=True, clock=clock,
                       buffer_frames=4)
    assert res.dropped.size > 0 and res.dropped.min() > 20
    assert ((res.reasons[res.dropped] & TRACK_FLAGS["dropped"]) != 0).all()
    after = np.flatnonzero(res.processed)
    assert (np.diff(after) >= 1).all() and res.processed[-1]
    # frames 21–32 arrived while frame 20 stalled (it ends at 0.322 s): the buffer kept the
    # four newest, 29–32, and the eight older ones were lost
    np.testing.assert_array_equal(res.dropped, np.arange(21, 29))
    with pytest.raises(ValueError, match="buffer_frames"):
        track_stream(B, t, lm_method(), noise_T=SIGMA, realtime=True, buffer_frames=0)
