"""``calib register``: the bench's registrations measured, checked and written to the bench file."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from calib.cli.common import (
    _prepare_outputs,
    _user_errors,
    console,
    out,
    progress_bar,
)
from calib.errors import UserError

register_app = typer.Typer(help="The bench's registrations: measure them, check them, write them to the bench file.",
                           no_args_is_help=True)


_REG_BENCH = Annotated[Path, typer.Option(help="Bench config (TOML) whose registration is measured.")]
_REG_OUT = Annotated[Path | None, typer.Option("--out", help="The new bench file to write (TOML: the bench file with the new registration, comments and layout kept).")]
_REG_IN_PLACE = Annotated[bool, typer.Option("--in-place", help="Replace --bench itself, after a backup beside it (<file>.bak-<UTC time>).")]
_REG_OVERWRITE = Annotated[bool, typer.Option(help="Replace an existing --out.")]
_REG_MAX_RMS = Annotated[float, typer.Option("--max-rms-mm", min=0.001, max=20.0, help="Refuse a fit whose RMS residual is over this (mm).")]


def _register_outputs(bench: Path, out_path: Path | None, in_place: bool, overwrite: bool) -> None:
    """--out or --in-place, checked before any device is touched."""
    from calib.register.outcome import check_destination

    check_destination(bench, out_path, in_place)
    if out_path is not None:
        _prepare_outputs((out_path, "--out"), overwrite=overwrite)


def _ask(message: str) -> str:
    try:
        return typer.prompt(message, default="", show_default=False, prompt_suffix=" ")
    except (EOFError, typer.Abort):
        raise UserError("no answer from the operator (Ctrl-C, or standard input closed); nothing written") from None


def _write_registration(cfg, outcomes, notes, out_path, in_place, overwrite) -> None:
    from calib.register.outcome import write_bench

    t = Table(title="registration")
    for col in ("", "", "before", "after", "change"):
        t.add_column(col)
    for o in outcomes:
        for k, (what, before, after) in enumerate(o.rows):
            change = f"{o.moved_m * 1e3:.3f} mm" if k == 0 else f"{math.degrees(o.turned_rad):.4f}°" if k == 1 else ""
            t.add_row(o.name if k == 0 else "", what, before, after, change)
    out.print(t)
    for o in outcomes:
        rec = o.record
        if "rms_m" in rec:
            out.print(f"{o.name}: {o.method}: RMS residual {rec['rms_m'] * 1e3:.3f} mm over {rec.get('n_points')} "
                      f"points, worst {rec['worst_point']} {rec['worst_m'] * 1e3:.3f} mm", highlight=False)
    for n in notes:
        console.print(f"note: {escape(n)}", highlight=False, soft_wrap=True)
    path, backup = write_bench(cfg, outcomes, out=out_path, in_place=in_place, overwrite=overwrite)
    if backup is not None:
        console.print(f"wrote {path} (the old file is {backup})", highlight=False, soft_wrap=True)
    else:
        console.print(f"wrote {path}", highlight=False, soft_wrap=True)


@register_app.command("robot-array")
@_user_errors
def register_robot_array(
    bench: _REG_BENCH,
    out_path: _REG_OUT = None,
    in_place: _REG_IN_PLACE = False,
    overwrite: _REG_OVERWRITE = False,
    fiducials: Annotated[Path | None, typer.Option(help="The array's fiducials (TOML with a \\[fiducials] table; default: the bench file's).")] = None,
    max_rms_mm: _REG_MAX_RMS = 0.5,
):
    """The array in the robot base: touch each fiducial with the robot's probe, fit, write
    \\[robot] array_in_base.

    At each fiducial the operator jogs the probe tip onto it on the pendant and presses Enter
    (s skips it, q stops); the TCP pose comes over RTDE, and nothing is sent to the arm. The
    fit is the Kabsch of the tips onto the fiducials; it is refused when the fiducials
    touched are collinear or the RMS residual is over --max-rms-mm. On the simulated bench the
    simulated operator touches them, within the arm's repeatability."""
    from calib.config.bench import load_bench
    from calib.register.run import fiducials_for
    from calib.register.run import register_robot_array as run

    _register_outputs(bench, out_path, in_place, overwrite)
    cfg = load_bench(bench)
    fid = fiducials_for(cfg, fiducials)
    console.print(f"bench {cfg.name} ({cfg.kind}): {len(fid)} fiducials from {fid.source}", highlight=False)
    outcomes, notes = run(cfg, fid, max_rms_m=max_rms_mm * 1e-3, ask=_ask,
                          say=lambda m: console.print(m, highlight=False, soft_wrap=True))
    _write_registration(cfg, outcomes, notes, out_path, in_place, overwrite)


@register_app.command("tracker-array")
@_user_errors
def register_tracker_array(
    bench: _REG_BENCH,
    out_path: _REG_OUT = None,
    in_place: _REG_IN_PLACE = False,
    overwrite: _REG_OVERWRITE = False,
    method: Annotated[str | None, typer.Option(help="probe: the tracker's pointer on each fiducial; hand-eye: the robot carries the tracked body through poses (default: probe when \\[tracker] probe_id is set).")] = None,
    fiducials: Annotated[Path | None, typer.Option(help="The array's fiducials for --method probe (TOML with a \\[fiducials] table; default: the bench file's).")] = None,
    poses: Annotated[int | None, typer.Option(min=4, max=200, help="Poses of --method hand-eye (default 15).")] = None,
    max_tilt_deg: Annotated[float | None, typer.Option(min=5.0, max=80.0, help="Largest tool tilt of --method hand-eye (deg, default 30; within the envelope's).")] = None,
    samples: Annotated[int, typer.Option(min=10, max=100000, help="Tracker samples averaged at each point or pose.")] = 100,
    max_rms_mm: _REG_MAX_RMS = 0.5,
):
    """The tracker in the array: the tracker's pointer on each fiducial, or the robot
    carrying the tracked body (hand-eye); fit, write \\[tracker.tracker_to_array].

    --method probe: at each fiducial the operator holds the pointer (\\[tracker] probe_id,
    tip at probe_tip_m) still and presses Enter; the tracker's mean pose gives the tip, and
    the Kabsch of the tips onto the fiducials the registration. --method hand-eye: the arm
    moves the tracked body through --poses poses (checked against the envelope before
    anything moves); the robot-world/hand-eye loop (OpenCV's closed form, then least squares)
    gives the tracker in the robot base and the body on the TCP, and \\[robot] array_in_base the
    tracker in the array."""
    from calib.config.bench import load_bench
    from calib.register.run import fiducials_for, register_hand_eye, register_tracker_probe, tracker_array_method

    if method not in (None, "probe", "hand-eye"):
        raise UserError(f"--method {method}: expected probe or hand-eye")
    _register_outputs(bench, out_path, in_place, overwrite)
    cfg = load_bench(bench)
    method = method or ("probe" if cfg.tracker_probe_id else "hand-eye")
    poses, max_tilt_deg = tracker_array_method(method, fiducials=fiducials, poses=poses, max_tilt_deg=max_tilt_deg)
    say = lambda m: console.print(m, highlight=False, soft_wrap=True)  # noqa: E731
    if method == "probe":
        fid = fiducials_for(cfg, fiducials)
        console.print(f"bench {cfg.name} ({cfg.kind}): pointer {cfg.tracker_probe_id!r} on {len(fid)} fiducials "
                      f"from {fid.source}", highlight=False)
        outcomes, notes = register_tracker_probe(cfg, fid, max_rms_m=max_rms_mm * 1e-3, samples=samples,
                                                 ask=_ask, say=say)
    else:
        console.print(f"bench {cfg.name} ({cfg.kind}): hand-eye, {poses} poses of body {cfg.tracker_body!r}",
                      highlight=False)
        with progress_bar() as bar:
            task = bar.add_task("hand-eye poses", total=poses)
            outcomes, notes = register_hand_eye(cfg, n_poses=poses, max_tilt_rad=math.radians(max_tilt_deg),
                                                samples=samples, max_rms_m=max_rms_mm * 1e-3, say=say,
                                                progress=lambda k, n: bar.update(task, completed=k))
    _write_registration(cfg, outcomes, notes, out_path, in_place, overwrite)


@register_app.command("from-diagnosis")
@_user_errors
def register_from_diagnosis(
    physics: Annotated[Path, typer.Argument(help="physics.json of calib diagnose (on data collected with --bench).")],
    bench: _REG_BENCH,
    out_path: _REG_OUT = None,
    in_place: _REG_IN_PLACE = False,
    overwrite: _REG_OVERWRITE = False,
):
    """The registration errors a diagnosis found, written to the bench file: the magnet in
    the body (\\[tracker.body_to_magnet] from magnet_offset and magnetization_tilt) and the
    array's pose (\\[tracker.tracker_to_array] from array_pose).

    Refused when the data were collected with another registration than --bench's (the
    correction is relative to it), or on another array or magnet."""
    from calib.config.bench import load_bench
    from calib.data.files import not_what_expected
    from calib.register.from_diagnosis import from_diagnosis

    if not physics.is_file():
        raise UserError(not_what_expected(physics, "a physics.json of calib diagnose"))
    _register_outputs(bench, out_path, in_place, overwrite)
    cfg = load_bench(bench)
    outcomes, notes = from_diagnosis(cfg, physics, bench=str(bench))
    _write_registration(cfg, outcomes, notes, out_path, in_place, overwrite)
