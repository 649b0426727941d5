"""`calib benchmark tracking`: dynamic tracking on simulated streams of the default bench.

Every number comes from streams simulated in the same run (:func:`calib.sim.stream.simulate_stream`)
and tracked as ``calib track --replay`` tracks them (:func:`calib.track.run.track_stream`), each
scored against the tracker's poses brought onto the array's clock by the estimated lag
(:func:`pirnet.tracking.clock.estimate_lag`, :func:`pirnet.tracking.clock.poses_at`), as a lab
scores its own recordings:

* ``rate_hz``: sustained frames per second on one core (1 / mean solve time, warm-started)
  of the dipole LM and the LUT (and the loop, with a model) on the circle trajectory;
* ``realtime``: the same streams replayed at the sensor's 200 Hz and at 100 Hz through the
  realtime buffer (:data:`calib.track.run.BUFFER_FRAMES`): frames lost because more waited
  than it holds are counted (``dropped_frames``), and the latency from arrival to pose —
  median, p95, p99 and the worst — says how far behind a stall put the output;
* ``jitter_ratio``: filtered over unfiltered RMS frame-to-frame position change on a static
  hold (the adaptive Kalman filter's smoothing);
* ``interference``: the soft-magnetic instrument crossing the volume (``sim-interference``
  bench, ``interference`` trajectory): mean position error inside and outside the
  interval for the dipole LM alone, LM + filter, and the best paradigm there is material
  for + blind source separation + filter (the paper's Fig. 11: 3.41 → 2.03 mm);
* ``withdrawal``: track length and Fréchet distance against the ground truth (Table V).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from calib.config.bench import DEFAULT_BENCH, load_bench
from calib.config.loader import PROCEDURES_DIR
from calib.config.trajectory import load_trajectory
from calib.data.dataset import read_dataset
from calib.data.files import sha256_file
from calib.data.frames import StreamFrames, prepare_stream
from calib.localize import METHODS, build_method
from calib.sim.stream import simulate_stream
from calib.track.figure import track_figure
from calib.track.run import BUFFER_FRAMES, RejectConfig, frame_jitter_m, track_stream
from calib.track.truth import TRACK_LENGTH_RATE_HZ, ground_truth, track_metrics
from pirnet.metrics import position_error
from pirnet.tracking.bss import SeparatorConfig
from pirnet.tracking.filter import FilterConfig

SCHEMA = "pirnet-tracking-benchmark/1"
TRAJECTORIES = PROCEDURES_DIR / "trajectories"
INTERFERENCE_BENCH = PROCEDURES_DIR / "bench" / "sim-interference.toml"



def _inside(t: np.ndarray, interval) -> np.ndarray:
    return (t >= interval[0]) & (t <= interval[1]) if interval else np.zeros(t.shape, bool)


def _mean_mm(pose, gt, mask) -> float | None:
    e = position_error(pose[mask], gt[mask]) * 1e3
    e = e[np.isfinite(e)]
    return float(e.mean()) if e.size else None


def _stream(path: Path, bench, traj, seed: int | None) -> StreamFrames:
    simulate_stream(path, bench, traj, seed=seed, overwrite=True)
    return prepare_stream(read_dataset(str(path)))


def benchmark_tracking(*, bench=DEFAULT_BENCH, model=None, lut=None, physics=None, seed: int | None = None,
                       work=None, progress=None) -> tuple[dict, dict]:
    """The benchmark's document (schema :data:`SCHEMA`) and, for the figures, the tracks it
    made ``{name: {"t", "gt", "poses": {label: (F, 6)}, "interval"}}``. ``lut`` defaults to
    a coarse table built here from the project's shipped prior (for the rate only: a prior
    not fine-tuned on this bench corrects nothing). ``seed``: the plant's (default the bench's,
    as ``calib simulate``: the physical bench a model or physics of it was made on).
    ``progress(stage)``."""
    say = progress or (lambda s: None)
    cfg = load_bench(bench)
    icfg = load_bench(INTERFERENCE_BENCH)
    tmp = tempfile.TemporaryDirectory(prefix="calib-tracking-") if work is None else None
    work = Path(tmp.name if tmp else work)
    work.mkdir(parents=True, exist_ok=True)
    trajs = {k: load_trajectory(TRAJECTORIES / f"{k}.toml") for k in ("hold", "circle", "withdrawal", "interference")}
    doc: dict = {"schema": SCHEMA, "bench_file": os.fspath(bench), "bench_sha256": sha256_file(bench),
                 "interference_bench_file": os.fspath(INTERFERENCE_BENCH),
                 "interference_bench_sha256": sha256_file(INTERFERENCE_BENCH), "seed": seed,
                 "trajectories": {k: {"file": t.source, "sha256": t.sha256, "duration_s": t.duration_s,
                                      "sensor_rate_hz": t.sensor_rate_hz, "tracker_rate_hz": t.tracker_rate_hz}
                                  for k, t in trajs.items()},
                 "files": {}, "notes": []}
    for role, path in (("model", model), ("lut", lut), ("physics", physics)):
        if path is not None:
            doc["files"][f"{role}_file"], doc["files"][f"{role}_sha256"] = os.fspath(path), sha256_file(path)
    tracks: dict = {}
    streams = {}
    for k in ("hold", "circle", "withdrawal"):
        say(f"simulating the {k} stream")
        streams[k] = _stream(work / f"{k}.h5", cfg, trajs[k], seed)
    say("simulating the interference stream")
    streams["interference"] = _stream(work / "interference.h5", icfg, trajs["interference"], seed)
    ds_any = read_dataset(str(work / "circle.h5"))
    if lut is None:
        from calib.demo import SHIPPED_PRIOR
        from calib.lut.build import build_lut

        say("building a coarse table from the shipped prior (for the LUT's rate)")
        lut = work / "prior-coarse.h5"
        if not lut.exists():
            build_lut(SHIPPED_PRIOR, None, PROCEDURES_DIR / "lut" / "coarse.toml", lut)
        doc["notes"].append("LUT: a coarse table of the shipped prior (not fine-tuned on this bench), for its rate")
    methods = {"lm": build_method("lm", ds_any), "lut": build_method("lut", ds_any, lut=lut)}
    if physics is not None:
        methods["physics"] = build_method("physics", ds_any, physics=physics)
    if model is not None:
        methods["loop"] = build_method("loop", ds_any, model=model)

    def run(name, sf, **kw):
        return track_stream(sf.B, sf.t, methods[name], noise_T=sf.noise_T, valid=sf.valid, **kw)

    # ---- sustained rate, one core, warm-started, as fast as the solver goes
    from calib.machine import torch_threads

    with torch_threads(1):
        circle = streams["circle"]
        doc["rate_hz"], doc["latency_ms"] = {}, {}
        for name in methods:
            say(f"rate: {name}")
            r = run(name, circle)
            s = r.summary()
            doc["rate_hz"][name] = s["rate_hz"]
            doc["latency_ms"][name] = s["compute_ms"]
        # ---- realtime replays: what is dropped at the sensor's rate and at 100 Hz
        doc["realtime"] = {}
        for name, rate in (("lm", 200.0), ("lm", 100.0), ("lut", 100.0), *((("loop", 100.0),) if "loop" in methods else ())):
            say(f"realtime replay: {name} at {rate:g} Hz")
            r = run(name, circle, realtime=True, rate_hz=rate)
            lat = r.summary()["latency_ms"]
            doc["realtime"][f"{name}_{rate:g}hz"] = {"dropped": int(r.dropped.size), "frames": int(len(r.t)),
                                                     "output_rate_hz": r.summary()["output_rate_hz"],
                                                     "latency_ms": {k: lat[k] for k in ("median", "p95", "p99", "max")},
                                                     "buffer_frames": BUFFER_FRAMES}
        doc["dropped_frames"] = int(sum(v["dropped"] for v in doc["realtime"].values()))
        # ---- jitter on a static hold
        say("jitter on a static hold")
        hold = streams["hold"]
        r = run("lm", hold, filter=FilterConfig())
        raw_j, filt_j = frame_jitter_m(r.pose), frame_jitter_m(r.pose_filtered)
        doc["jitter"] = {"raw_um": raw_j * 1e6, "filtered_um": filt_j * 1e6}
        doc["jitter_ratio"] = filt_j / raw_j if raw_j > 0 else None
        # ---- interference
        say("interference: LM")
        inter = streams["interference"]
        interval = icfg.sim.effects.moving_interval()  # the array's clock (the stream records it too)
        r_lm = run("lm", inter)
        gt, lag = ground_truth(inter, r_lm.pose)
        inside = _inside(inter.t, interval)
        say("interference: LM + filter")
        r_lmf = run("lm", inter, filter=FilterConfig())
        best = "loop" if "loop" in methods else "physics" if "physics" in methods else "lut"
        say(f"interference: {best} + filter")
        r_bestf = run(best, inter, filter=FilterConfig())
        say(f"interference: {best} + blind source separation + filter")
        r_bss = run(best, inter, filter=FilterConfig(), separator=SeparatorConfig())
        say(f"interference: {best} + interfered sensors left out + filter")
        r_best = run(best, inter, filter=FilterConfig(), reject=RejectConfig())
        r_lmr = run("lm", inter, filter=FilterConfig(), reject=RejectConfig())
        doc["interference"] = {
            "interval_s": list(interval) if interval else None, "best_method": best, "lag": lag,
            "lm_mm": _mean_mm(r_lm.pose, gt, inside), "lm_filtered_mm": _mean_mm(r_lmf.pose_filtered, gt, inside),
            "best_filtered_mm": _mean_mm(r_bestf.pose_filtered, gt, inside),
            "best_bss_filtered_mm": _mean_mm(r_bss.pose_filtered, gt, inside),
            "lm_rejecting_filtered_mm": _mean_mm(r_lmr.pose_filtered, gt, inside),
            "filtered_pirnet_mm": _mean_mm(r_best.pose_filtered, gt, inside),
            "pipeline": f"{best} + interfered sensors left out (RejectConfig) + adaptive Kalman filter",
            "outside": {"lm_mm": _mean_mm(r_lm.pose, gt, ~inside),
                        "filtered_pirnet_mm": _mean_mm(r_best.pose_filtered, gt, ~inside)},
            "gated": {"lm_filtered": r_lmf.gated_count, "filtered_pirnet": r_best.gated_count},
            "separator": r_bss.summary().get("separator"),
            "reject": r_best.summary().get("reject"),
        }
        if best == "lut" and model is None:
            doc["notes"].append("interference: no --model or --physics, so the 'PIRNet' row is the shipped prior's "
                                "table, which corrects nothing on this bench: it measures the filter and the "
                                "separation only")
        lm_mm, fp = doc["interference"]["lm_mm"], doc["interference"]["filtered_pirnet_mm"]
        doc["interference"]["ratio"] = fp / lm_mm if lm_mm and fp is not None else None
        tracks["interference"] = {"t": inter.t, "gt": gt, "interval": interval,
                                  "poses": {"dipole LM": r_lm.pose, "dipole LM + filter": r_lmf.pose_filtered,
                                            f"{METHODS[best]} + BSS + filter": r_bss.pose_filtered,
                                            f"{METHODS[best]} + rejection + filter": r_best.pose_filtered}}
        # ---- withdrawal: track length and Fréchet distance (Table V)
        wd = streams["withdrawal"]
        doc["withdrawal"] = {}
        wposes = {}
        for name in methods:
            say(f"withdrawal: {name}")
            r = run(name, wd, filter=FilterConfig())
            wposes[name] = r
        gt_w, lag_w = ground_truth(wd, wposes["lm"].pose)
        ok = np.isfinite(gt_w).all(axis=1)
        doc["withdrawal"]["lag"] = lag_w
        doc["withdrawal"]["path_length_mm"] = trajs["withdrawal"].path_length_m() * 1e3
        doc["withdrawal"]["ground_truth_length_mm"] = track_metrics(wd.t, gt_w, gt_w)["track_length_mm"]
        doc["withdrawal"]["track_length_rate_hz"] = TRACK_LENGTH_RATE_HZ
        doc["withdrawal"]["methods"] = {}
        for name, r in wposes.items():
            row = {}
            for kind, pose in (("raw", r.pose), ("filtered", r.pose_filtered)):
                m = ok & np.isfinite(pose).all(axis=1)
                row[kind] = {**track_metrics(wd.t, pose, gt_w),
                             "pos_err_mm": float(np.mean(position_error(pose[m], gt_w[m])) * 1e3)}
            doc["withdrawal"]["methods"][name] = row
        tracks["withdrawal"] = {"t": wd.t, "gt": gt_w, "interval": None,
                                "poses": {f"{METHODS[n]}, filtered": r.pose_filtered for n, r in wposes.items()}}
    doc["machine"] = {"cpu_count": os.cpu_count(), "torch_threads": 1}
    if tmp is not None:
        tmp.cleanup()
    return doc, tracks



FIGURE_STREAMS = ("interference", "withdrawal")  # the streams benchmark_tracking returns to draw


def figure_path(folder: Path, stream: str) -> Path:
    """Where :func:`tracking_figures` draws ``stream``: ``<folder>/tracking-<stream>.png``."""
    return Path(folder) / f"tracking-{stream}.png"


def tracking_figures(tracks: dict, folder: Path, *, overwrite: bool = True) -> list[Path]:
    """:func:`track_figure` of each stream the benchmark tracked: ``tracking-<name>.png``."""
    return [track_figure(figure_path(folder, name), tr["t"], tr["gt"], tr["poses"], title=name,
                         interval=tr.get("interval"), overwrite=overwrite) for name, tr in tracks.items()]


__all__ = ["FIGURE_STREAMS", "SCHEMA", "benchmark_tracking", "figure_path", "tracking_figures"]
