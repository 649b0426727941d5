"""``calib track``: dynamic tracking of a stream, replayed or recorded live."""

from __future__ import annotations

import contextlib
from enum import StrEnum
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
from rich.table import Table

from calib.cli.common import (
    MaxSurveyMoveMm,
    _emit,
    _mm,
    _prepare_outputs,
    _user_errors,
    console,
    out,
    progress_bar,
)
from calib.cli.view import KeepOpen, ViewHost, ViewPort, say, view_request
from calib.errors import UserError
from calib.view.feeds import chain


class TrackFilter(StrEnum):
    none = "none"
    kalman = "kalman"


@_user_errors
def track(
    replay: Annotated[Path | None, typer.Option(help="A recording with a /stream (calib simulate --plan TRAJECTORY.toml, or a live recording of calib track --bench).")] = None,
    bench: Annotated[Path | None, typer.Option(help="Live: the bench that drives --plan while the array streams.")] = None,
    plan: Annotated[Path | None, typer.Option(help="Live: the trajectory (procedures/trajectories/*.toml).")] = None,
    record: Annotated[Path | None, typer.Option(help="Live: where the recording goes (HDF5, pirnet-calib/1 with /stream).")] = None,
    method: Annotated[str, typer.Option(help="lm (point-dipole LM), physics (--physics), loop (PIRNet-in-the-Loop; --model), lut (--lut).")] = "lm",
    physics: Annotated[Path | None, typer.Option(help="physics.json from calib diagnose (--method physics).")] = None,
    model: Annotated[Path | None, typer.Option(help="Fine-tuned PIRNet checkpoint (--method loop).")] = None,
    lut: Annotated[Path | None, typer.Option(help="Lookup table from calib lut (--method lut).")] = None,
    filter_: Annotated[TrackFilter, typer.Option("--filter", help="kalman: the adaptive Kalman filter after the solver (constant velocity, the axis on the sphere, innovation gating).")] = TrackFilter.none,
    bss: Annotated[bool, typer.Option("--bss", help="Remove interference by blind source separation (FastICA) before the solver.")] = False,
    reject_interfered: Annotated[bool, typer.Option("--reject-interfered", help="Anti-interference: leave out the sensors a soft-magnetic instrument distorts (their residual stands out) and solve again.")] = False,
    realtime: Annotated[bool, typer.Option(help="Replay at the recorded times: frames the solver cannot keep up with are dropped and counted.")] = False,
    rate_hz: Annotated[float | None, typer.Option("--rate-hz", min=1.0, max=10000.0, help="With --realtime: replay at this rate instead of the recorded times.")] = None,
    out_path: Annotated[Path | None, typer.Option("--out", help="The tracked poses (HDF5, pirnet-track/1), one row per frame.")] = None,
    json_path: Annotated[Path | None, typer.Option("--json", help="The summary (JSON, pirnet-track-summary/1); - is standard output.")] = None,
    plot: Annotated[Path | None, typer.Option(help="A figure of the 3-D trajectory and the per-frame error (PNG).")] = None,
    threads: Annotated[int, typer.Option(min=1, max=256, help="torch threads (loop).")] = 1,
    max_survey_move_mm: MaxSurveyMoveMm = None,
    overwrite: Annotated[bool, typer.Option(help="Replace existing outputs.")] = False,
    view: Annotated[bool, typer.Option("--view", help="Show the track live in a browser (calib view): the address is printed; a slow or closed page never slows the track.")] = False,
    view_port: ViewPort = None,
    view_host: ViewHost = None,
    keep_open: KeepOpen = False,
):
    """Track a stream frame by frame at the sensor's rate: warm-started localization, the
    quality verdict per frame, optional interference separation and Kalman filter; errors
    against the tracker's poses (their clock's lag estimated) when the recording has them.
    With --view the page shows it as it is tracked (live: once recorded, at the recorded pace)."""
    from calib.track.run import check_request, open_track
    from calib.view.session import finish_view, stopped_by

    view_request(view, view_host=view_host, view_port=view_port, keep_open=keep_open)
    if check_request(method=method, replay=replay, bench=bench, plan=plan, record=record, realtime=realtime,
                     rate_hz=rate_hz, outputs=(out_path, json_path, plot)):
        replay = _record_live(bench, plan, record, overwrite=overwrite)
        realtime = True  # the recorded frames, at the times they came
    tr = open_track(replay, method, physics=physics, model=model, lut=lut, max_survey_move_m=_mm(max_survey_move_mm))
    _prepare_outputs((out_path, "--out"), (json_path, "--json"), (plot, "--plot"), overwrite=overwrite)
    for note in tr.notes:
        console.print(f"note: {note}", highlight=False, soft_wrap=True)
    session = None
    try:  # the page is told how the work ended, however it ends (a failed write included)
        session = _track_view(tr, replay, view_host, view_port) if view else None
        with _track_display(len(tr.frames.t), tr.method.label) as show:
            tr.run(kalman=filter_ is TrackFilter.kalman, bss=bss, reject_interfered=reject_interfered,
                   realtime=realtime, rate_hz=rate_hz, threads=threads,
                   progress=show if session is None else chain(show, session.feed))
        _print_track(tr.summary)
        _write_outputs(tr, replay, out_path, plot, json_path, overwrite)
    except BaseException as e:
        finish_view(session and session.view, stopped=stopped_by(e), say=say)
        raise
    finish_view(session and session.view, keep_open=keep_open, say=say)
    if tr.result.untrusted:
        console.print(f"[bold red]error:[/] {tr.untrusted_message()}", highlight=False, soft_wrap=True)
        raise typer.Exit(1)


def _write_outputs(tr, replay: Path, out_path, plot, json_path, overwrite: bool) -> None:
    """The track file (--out), the figure (--plot) and the summary (--json) of a tracked stream."""
    from calib.track.figure import track_figure
    from calib.track.run import write_track

    if out_path is not None:
        write_track(out_path, tr.result, pose_gt=tr.pose_gt, dataset=replay, overwrite=overwrite)
        console.print(f"wrote {out_path}", highlight=False, soft_wrap=True)
    if plot is not None:
        track_figure(plot, tr.frames.t, tr.pose_gt, tr.figure_poses(), title=Path(replay).name, overwrite=overwrite)
        console.print(f"wrote {plot}", highlight=False, soft_wrap=True)
    _emit(json_path, tr.summary, overwrite=overwrite)


def _track_view(tr, replay: Path, view_host, view_port):
    """The page of ``calib track --view``: started, and the feed that sends it each frame."""
    from types import SimpleNamespace

    from calib.track.run import TRACK_FLAGS
    from calib.view.messages import setup_message
    from calib.view.session import start_view, tracker_at_frames

    sf = tr.frames
    view = start_view(setup_message(tr.array, source=f"calib track {Path(replay).name}", kind="stream",
                                    method=tr.method.label, n_frames=len(sf.t)),
                      host=view_host, port=view_port, say=say)
    return SimpleNamespace(view=view, feed=view.track_feed(tr.array, TRACK_FLAGS,
                                                           tracker=tracker_at_frames(sf.t, sf.pose_t, sf.pose)))


@contextlib.contextmanager
def _track_display(n_frames: int, label: str):
    """The live display of a track: frames, rate, latency, the current pose and the flags,
    refreshed a few times a second on a terminal; one line a second of stream time off one."""
    import time

    state = {"last": 0.0, "t_last": -1.0}
    if console.is_terminal:
        from rich.live import Live

        with Live(console=console, refresh_per_second=8, transient=False) as live:
            def show(k, F, st):
                now = time.perf_counter()
                if now - state["last"] < 0.1 and k < F - 1:
                    return
                state["last"] = now
                live.update(_track_line(k, F, st, label))

            yield show
        return

    def show(k, F, st):
        if st["t_s"] - state["t_last"] >= 1.0 or k == F - 1:
            state["t_last"] = st["t_s"]
            console.print(_track_line(k, F, st, label), highlight=False, soft_wrap=True)

    yield show


def _track_line(k: int, F: int, st: dict, label: str) -> str:
    p = st["pose_filtered"] if st.get("pose_filtered") is not None and np.isfinite(st["pose_filtered"]).all() else st["pose"]
    pos = "—" if not np.isfinite(p).all() else f"({p[0] * 1e3:6.1f}, {p[1] * 1e3:6.1f}, {p[2] * 1e3:6.1f}) mm"
    return (f"{label}: frame {k + 1}/{F}, t {st['t_s']:6.2f} s, {st['rate_hz']:6.0f} frames/s, latency "
            f"{st['latency_s'] * 1e3:6.2f} ms, pose {pos}, dropped {st['dropped']}"
            + ("" if not st["reasons"] else f", flagged ({st['reasons']})"))


def _print_track(s: dict) -> None:
    t = Table(title=f"{s['label']}: {s['processed']}/{s['n_frames']} frames, {s['dropped']['count']} dropped, "
                    f"{s['flagged']['count']} flagged, {s['gated']} gated")
    t.add_column("")
    t.add_column("value", justify="right")
    fmt = lambda v, f=".1f": "—" if v is None else format(v, f)  # noqa: E731
    t.add_row("sustained rate (frames/s, one solve after another)", fmt(s["rate_hz"], ".0f"))
    t.add_row("input rate (frames/s of the stream)", fmt(s["input_rate_hz"], ".0f"))
    t.add_row("latency median / p95 (ms)", f"{s['latency_ms']['median']:.2f} / {s['latency_ms']['p95']:.2f}")
    if s.get("clock_lag") and s["clock_lag"].get("lag_s") is not None:
        t.add_row("tracker clock lag (ms)", f"{s['clock_lag']['lag_s'] * 1e3:.1f} ± {s['clock_lag']['lag_uncertainty_s'] * 1e3:.1f}")
    for kind in ("raw", "filtered"):
        if kind in s.get("pos_err_mm", {}):
            pe, oe = s["pos_err_mm"][kind], s["ori_err_deg"][kind]
            t.add_row(f"position error, {kind} (mm)", f"{pe['mean']:.3f} ± {pe['std']:.3f}")
            t.add_row(f"orientation error, {kind} (°)", f"{oe['mean']:.3f} ± {oe['std']:.3f}")
        if kind in s.get("track", {}):
            tr = s["track"][kind]
            t.add_row(f"track length, {kind} (mm; ground truth {s['track']['ground_truth_length_mm']:.1f})",
                      f"{tr['track_length_mm']:.1f}")
            t.add_row(f"Fréchet distance to the ground truth, {kind} (mm)", f"{tr['frechet_mm']:.2f}")
    out.print(t)


def _record_live(bench: Path, plan: Path, record: Path, *, overwrite: bool) -> Path:
    """``calib track --bench --plan --record``: drive the trajectory while the array streams,
    with the recording's progress, and return the recording to track."""
    from calib.bench.devices.robot.envelope import EnvelopeError
    from calib.config.bench import load_bench
    from calib.config.trajectory import StreamError, load_trajectory
    from calib.track.record import record_stream, recording_outcome

    cfg = load_bench(bench)
    traj = load_trajectory(plan)
    _prepare_outputs((record, "--record"), overwrite=overwrite)
    try:
        with progress_bar() as bar:
            task = bar.add_task(f"recording {traj.name}", total=None)
            res = record_stream(cfg, traj, record, overwrite=overwrite, progress=lambda k, n, info: bar.update(
                task, completed=k + 1, total=n, description=f"recording {traj.name} (frames lost {info['frames_lost']}, "
                                                            f"CRC errors {info['crc_errors']})"))
    except (EnvelopeError, StreamError) as e:
        raise UserError(f"{plan}: {e}") from None
    for line, code in recording_outcome(res, record):
        console.print(line, highlight=False, soft_wrap=True)
        if code is not None:
            raise typer.Exit(code)
    return record
