"""The bench's commands: simulate a run, collect one, check the bench, study the simulated effects."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
from rich.markup import escape
from rich.progress import Progress
from rich.table import Table

from calib.cli.common import (
    _check_envelope,
    _emit,
    _prepare_outputs,
    _stages,
    _user_errors,
    console,
    out,
    progress_bar,
)
from calib.cli.view import ViewHost, ViewPort, say, view_request
from calib.config.bench import DEFAULT_BENCH
from calib.config.plan import DEFAULT_PLAN
from calib.errors import UserError
from calib.view.feeds import chain

bench_app = typer.Typer(help="The bench: check the devices, study the simulated plant.",
                        no_args_is_help=True)


@_user_errors
def simulate(
    out_path: Annotated[Path, typer.Option("--out", help="Dataset to write (HDF5, pirnet-calib/1).")],
    bench: Annotated[Path, typer.Option(help="Simulated bench config (TOML).")] = DEFAULT_BENCH,
    plan: Annotated[Path, typer.Option(help="Collection plan (TOML), or a trajectory (procedures/trajectories/*.toml: a continuous /stream at the sensor's rate, the tracker on its own clock).")] = DEFAULT_PLAN,
    ideal: Annotated[bool, typer.Option(help="Sensor noise and ADC only: the point dipole is exact.")] = False,
    seed: Annotated[int | None, typer.Option(min=0, help="Seed of the plant's hidden truth and noise (default: the bench's).")] = None,
    run: Annotated[int, typer.Option(min=0, max=1000000, help="Which run of the bench: the same hidden truth, its own sensor and tracker noise (0: the bench's first run).")] = 0,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing file.")] = False,
):
    """Read a collection run straight from the simulated plant (no serial link or robot loop)."""
    from calib.config.bench import load_bench
    from calib.config.plan import load_plan
    from calib.sim.simulate import simulate_dataset

    cfg = load_bench(bench)
    if cfg.kind != "sim":
        raise UserError(f"{bench}: not a simulated bench (kind = \"{cfg.kind}\")")
    from calib.config.trajectory import is_trajectory_file

    if is_trajectory_file(plan):  # a trajectory: a continuous /stream instead of bursts
        if run:
            raise UserError("--run is for a collection plan; a trajectory's stream takes --seed")
        _simulate_stream(cfg, plan, out_path, ideal=ideal, seed=seed, overwrite=overwrite)
        return
    p = load_plan(plan)
    _check_envelope(cfg, p, plan)  # what collect would refuse, simulate refuses too
    _prepare_outputs((out_path, "--out"), overwrite=overwrite)  # before the simulation, not after
    with progress_bar() as bar:
        task = bar.add_task(f"simulating {p.name}", total=p.n_configs)
        simulate_dataset(str(out_path), cfg, p, ideal=ideal, seed=seed, overwrite=overwrite,
                         progress=lambda i, n: bar.update(task, completed=i), run=run)
    console.print(f"wrote {out_path}: {p.n_configs} configurations × {p.samples_per_config} readings"
                  f"{' (ideal: sensor noise and ADC only)' if ideal else ''}")


def _simulate_stream(cfg, plan: Path, out_path: Path, *, ideal: bool, seed, overwrite: bool) -> None:
    from calib.bench.devices.robot.envelope import EnvelopeError
    from calib.config.trajectory import check_sim_rates, check_trajectory_envelope, load_trajectory
    from calib.sim.stream import simulate_stream

    traj = load_trajectory(plan)
    try:
        check_trajectory_envelope(traj, cfg)
    except EnvelopeError as e:
        raise UserError(f"{plan}: {e}") from None
    check_sim_rates(cfg, traj)  # a StreamError (one line, exit 2), before any folder is made
    _prepare_outputs((out_path, "--out"), overwrite=overwrite)
    n = int(round(traj.duration_s * traj.sensor_rate_hz))
    with progress_bar() as bar:
        task = bar.add_task(f"simulating {traj.name}", total=n)
        simulate_stream(out_path, cfg, traj, seed=seed, ideal=ideal, overwrite=overwrite,
                        progress=lambda i, total: bar.update(task, completed=i, total=total))
    console.print(f"wrote {out_path}: a {traj.duration_s:g} s stream of {traj.name} at {traj.sensor_rate_hz:g} Hz, "
                  f"the tracker at {traj.tracker_rate_hz:g} Hz{' (ideal)' if ideal else ''}", highlight=False, soft_wrap=True)


@_user_errors
def collect(
    out_path: Annotated[Path, typer.Option("--out", help="Dataset to write (HDF5, pirnet-calib/1), e.g. datasets/<magnet>-<date>.h5.")],
    bench: Annotated[Path, typer.Option(help="Bench config (TOML).")] = DEFAULT_BENCH,
    plan: Annotated[Path | None, typer.Option(help="Collection plan (TOML; default procedures/plans/paper-288.toml; with --resume, the plan the run was collected with).")] = None,
    resume: Annotated[bool, typer.Option(help="Continue an interrupted run in --out (its plan is taken from the file).")] = False,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing --out (a new run).")] = False,
    view: Annotated[bool, typer.Option("--view", help="Show the collection live in a browser (calib view): configuration k of N, the current burst, retakes, time left; the address is printed, and the server shuts down when the collection ends.")] = False,
    view_port: ViewPort = None,
    view_host: ViewHost = None,
):
    """Move, settle, record a burst with the tracker pose, check it, and write it — for every
    configuration of the plan. Ctrl-C or a fault stops cleanly and keeps what was collected."""
    from calib.bench.collect import check_request, plan_to_collect
    from calib.bench.collect import collect as run
    from calib.bench.devices.robot.envelope import EnvelopeError
    from calib.config.bench import load_bench

    check_request(out_path, resume=resume, overwrite=overwrite)
    view_request(view, view_host=view_host, view_port=view_port)
    cfg = load_bench(bench)
    p, plan, own = plan_to_collect(out_path, plan, resume=resume)
    if own:
        console.print(f"resuming with the run's own plan: {plan}", highlight=False, soft_wrap=True)
    _check_envelope(cfg, p, plan)  # before anything connects or a bar is drawn
    _prepare_outputs((out_path, "--out"), overwrite=True)
    console.print(f"bench {cfg.name} ({cfg.kind}), plan {p.name}: {p.n_configs} configurations × "
                  f"{p.samples_per_config} readings → {out_path}")
    from calib.view.session import collect_view, finish_view, stopped_by

    session, feed = (collect_view(cfg, p, out_path, resume=resume, host=view_host, port=view_port, say=say)
                     if view else (None, None))
    try:
        with progress_bar() as bar:
            task = bar.add_task("collecting", total=p.n_configs)
            step = _collect_progress(bar, task)
            res = run(cfg, p, str(out_path), resume=resume, overwrite=overwrite,
                      progress=step if feed is None else chain(step, feed), operator=_operator(bar))
    except BaseException as e:
        finish_view(session, stopped=stopped_by(e), say=say)
        if isinstance(e, EnvelopeError):
            raise UserError(f"{plan}: {e}") from None
        raise
    finish_view(session, stopped=res.stopped, say=say)
    _print_collected(res, out_path)
    if res.stopped:
        _stopped(res.stopped, bench, plan, out_path)


def _stopped(why: str, bench: Path, plan: Path, out_path: Path):
    """A collection that stopped: why, how to continue, and its exit code (130 Ctrl-C, 3 the bench)."""
    console.print(f"[bold red]stopped:[/] {why}", highlight=False, soft_wrap=True)
    from calib.messages import command_line

    console.print("nothing collected is lost; to continue: " + escape(command_line(
        "calib", "collect", "--bench", bench, "--plan", plan, "--out", out_path, "--resume")),
        highlight=False, soft_wrap=True)
    raise typer.Exit(130 if "Ctrl-C" in why else 3)


def _collect_progress(bar: Progress, task):
    def step(done, total, info):
        bar.update(task, completed=done,
                   description=f"collecting (retakes {info['retakes']}, saturated readings {info['saturated']})")

    return step


def _operator(bar: Progress):
    """What the collection asks of the operator at the bench (the bar paused meanwhile)."""
    def operator(message: str) -> None:
        bar.stop()
        if not sys.stdin.isatty():
            raise RuntimeError(f"{message}: needs an operator at the bench (stdin is not a terminal)")
        typer.prompt(f"{message}, then press Enter", default="", show_default=False, prompt_suffix=" ")
        bar.start()

    return operator


def _print_collected(res, out_path: Path) -> None:
    ls = res.link_stats
    console.print(f"{res.n_done}/{res.n_total} configurations in {out_path} ({res.n_new} new); "
                  f"retakes {res.retakes}, saturated readings {res.saturated_readings}; serial link: "
                  f"{ls.get('frames_ok', 0)} frames, {ls.get('bytes_discarded', 0)} bytes discarded, "
                  f"{ls.get('crc_errors', 0)} CRC errors, {ls.get('frames_lost', 0)} frames lost")
    for reason in res.retake_reasons[:10]:
        console.print(f"  retake: {reason}", highlight=False)


@bench_app.command("check")
@_user_errors
def bench_check(
    bench: Annotated[Path, typer.Option(help="Bench config (TOML).")] = DEFAULT_BENCH,
    plan: Annotated[Path, typer.Option(help="Plan whose envelope fit and saturation margin to check.")] = DEFAULT_PLAN,
    frames: Annotated[int, typer.Option(min=2, max=1000000, help="Frames read for the rate and noise figures.")] = 200,
):
    """Connect to each device and report rates, noise per sensor, the background field, the
    saturation margin at the plan's closest pose, and whether the plan fits the envelope."""
    from calib.bench.check import check_bench
    from calib.config.bench import load_bench
    from calib.config.plan import load_plan

    cfg = load_bench(bench)
    with _stages(f"checking bench {cfg.name}…"):
        rep = check_bench(cfg, load_plan(plan), frames=frames)
    t = Table(title=f"bench {cfg.name} ({cfg.kind})")
    for col in ("", "check", "result", "detail"):
        t.add_column(col)
    for c in rep.checks:
        t.add_row("[green]✓[/]" if c.ok else "[red]✗[/]", escape(c.name), escape(c.value), escape(c.detail))
    out.print(t)
    if rep.noise_T is not None and cfg.array.grid_shape:
        r, cc = cfg.array.grid_shape
        grid = np.linalg.norm(rep.noise_T, axis=1).reshape(r, cc) * 1e6
        g = Table(title="noise per sensor, |σ| (µT), rows along x")
        for j in range(cc):
            g.add_column(f"y{j}", justify="right")
        for i in range(r):
            g.add_row(*[f"{v:.2f}" for v in grid[i]])
        out.print(g)
    if not rep.ok:
        raise typer.Exit(1)


@bench_app.command("effects")
@_user_errors
def bench_effects(
    bench: Annotated[Path, typer.Option(help="Simulated bench config (TOML).")] = DEFAULT_BENCH,
    plan: Annotated[Path, typer.Option(help="Collection plan (TOML).")] = DEFAULT_PLAN,
    json_path: Annotated[Path | None, typer.Option("--json", help="Write the rows (JSON, schema pirnet-effects/1; - is standard output).")] = None,
    markdown: Annotated[Path | None, typer.Option(help="Write the table (Markdown; - is standard output).")] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing --json or --markdown file.")] = False,
):
    """How much each simulated effect contributes to the point-dipole LM error: every effect,
    none, each alone, and all but each one."""
    from calib.config.bench import load_bench
    from calib.config.plan import load_plan
    from calib.data.files import is_stdout
    from calib.sim.effects_study import effect_contributions, effects_document, markdown_table, n_scenarios

    if is_stdout(json_path) and is_stdout(markdown):
        raise UserError("--json - and --markdown -: only one of them can go to standard output")
    cfg = load_bench(bench)
    if cfg.kind != "sim":
        raise UserError(f"{bench}: effect contributions need a simulated bench (kind = \"sim\")")
    p = load_plan(plan)
    _prepare_outputs((json_path, "--json"), (markdown, "--markdown"), overwrite=overwrite)
    n = n_scenarios(cfg)
    with progress_bar() as bar:
        task = bar.add_task("scenarios", total=n)
        rows = effect_contributions(cfg, p, progress=lambda name: bar.update(
            task, advance=1 if bar.tasks[0].description != "scenarios" else 0, description=name))
        bar.update(task, completed=n)
    t = Table(title=f"dipole-LM error on {cfg.name}, plan {p.name}")
    for col in ("scenario", "position error (mm)", "orientation error (°)", "residual RMS (µT)"):
        t.add_column(col, justify="left" if col == "scenario" else "right")
    for r in rows:
        pe, oe = r["pos_err_mm"], r["ori_err_deg"]
        t.add_row(r["scenario"], f"{pe['mean']:.2f} ± {pe['std']:.2f}", f"{oe['mean']:.2f} ± {oe['std']:.2f}",
                  f"{r['residual_rms_uT']:.2f}")
    (console if is_stdout(json_path) or is_stdout(markdown) else out).print(t)
    _emit(json_path, effects_document(cfg, p, rows, bench, plan), overwrite=overwrite)
    _emit(markdown, text=markdown_table(rows) + "\n", overwrite=overwrite)
