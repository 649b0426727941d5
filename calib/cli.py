"""The ``calib`` command line: thin commands. Each parses its options, checks its output
paths before the work starts, calls its workflow (in ``calib/``: the data, the bench, the
simulation, the diagnosis, the learning, the studies) and prints what came of it.

Errors that a user can fix (a malformed dataset, a bad procedure file, a refused plan) end
the command with exit code 2 and one line on stderr that says what is wrong; nothing below
prints a traceback for them.
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
import sys
from dataclasses import replace
from enum import StrEnum
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from calib.errors import CalibError, UserError
from calib.result_tables import print_diagnosis, print_runs, print_summary

app = typer.Typer(
    help="Magnetic capsule tracking calibration: simulate, collect, localize, diagnose, fine-tune.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _version(value: bool) -> None:
    if value:
        from pirnet.pirnet_model import package_version

        typer.echo(f"calib (pirnet-calib) {package_version()}")
        raise typer.Exit()


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """A warning as one line on stderr, without the source line Python would print."""
    from calib.messages import one_line

    console.print(f"[yellow]warning:[/] {escape(one_line(message))}", highlight=False, soft_wrap=True)


@app.callback()
def _root(version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                                help="Print the version and exit.")] = False) -> None:
    """Magnetic capsule tracking calibration: simulate, collect, localize, diagnose, fine-tune."""
    import warnings

    warnings.showwarning = _show_warning


benchmark_app = typer.Typer(help="Speed and accuracy benchmarks (print one JSON line).",
                            no_args_is_help=True)
app.add_typer(benchmark_app, name="benchmark")

from calib.config.bench import DEFAULT_BENCH  # noqa: E402
from calib.config.plan import DEFAULT_PLAN  # noqa: E402

console = Console(stderr=True)
out = Console()


def _user_errors(fn):
    """Turn the errors a user can fix (:class:`calib.errors.CalibError`, and the checkpoint and
    grid errors of ``pirnet``, which cannot derive from it) into one line on stderr and their
    exit code (2)."""

    @functools.wraps(fn)
    def wrapper(*a, **kw):
        from pirnet.network import GridError
        from pirnet.pirnet_model import CheckpointError

        _made_folders.clear()
        try:
            return fn(*a, **kw)
        except (CalibError, CheckpointError, GridError) as e:
            _remove_empty_made_folders()
            console.print(f"[bold red]error:[/] {escape(str(e))}", highlight=False, soft_wrap=True)
            raise typer.Exit(getattr(e, "exit_code", 2)) from None

    return wrapper


#: the re-survey tolerance of a model, table or physics used on another survey of its array
MaxSurveyMoveMm = Annotated[float | None, typer.Option(
    min=0.0, max=1000.0, help="How far (mm) a sensor of a re-surveyed array may have moved from the survey a "
    "model, table or physics was fitted on (default: a quarter of the smallest sensor spacing; docs/pirnet.md, "
    "'One array, several surveys').")]


def _mm(value: float | None) -> float | None:
    """An option in mm, in metres (None stays None)."""
    return None if value is None else value * 1e-3


def _positive_fraction(value: float | None, option: str = "--fraction") -> None:
    """Fractions are in (0, 1]: the range declared on the option closes at 0, this opens it."""
    if value is not None and not value > 0.0:
        raise UserError(f"{option} must be greater than 0 (a share of the configurations, 0 < F ≤ 1), got {value:g}")


def _check_envelope(cfg, plan, plan_path) -> None:
    """The whole plan (and the park pose) against the bench's safety envelope, as
    ``calib collect`` checks it, summarised in one line when it is refused."""
    from calib.bench.devices.robot.envelope import EnvelopeError, plan_tcp_targets

    try:
        plan_tcp_targets(plan.poses, cfg.geometry, cfg.envelope, speed=cfg.speed_m_s, accel=cfg.accel_m_s2)
    except EnvelopeError as e:
        raise UserError(f"{plan_path}: {e}") from None


#: (folder, the topmost folder made with it) for this command's outputs: a command refused
#: after making them (an input found malformed once read) takes back those it left empty, so
#: nothing is left half-way; a folder that existed before is never touched
_made_folders: list[tuple[Path, Path]] = []


def _remove_empty_made_folders() -> None:
    for folder, top in reversed(_made_folders):
        for d in (folder, *folder.parents):
            try:
                d.rmdir()  # only an empty one
            except OSError:
                break
            if d == top:
                break
    _made_folders.clear()


def _say_made_folder(folder: Path) -> None:
    console.print(f"note: made the folder {folder}", highlight=False, soft_wrap=True)


@contextlib.contextmanager
def _stages(first: str):
    """Progress of work without a count: a spinner on a terminal; where stderr is not one (a
    log file) a spinner draws nothing, so each stage the work reports is said once, as a
    plain line. Yields ``say(stage)``."""
    if console.is_terminal:
        with console.status(first) as status:
            yield status.update
        return
    last: list[str] = []

    def say(stage: str) -> None:
        if last[-1:] != [stage]:
            last[:] = [stage]
            console.print(stage, highlight=False, soft_wrap=True)

    yield say


def _prepare_outputs(*outputs, overwrite: bool = False) -> None:
    """Check every ``(path, option)`` output before the work starts (an existing file needs
    --overwrite), then make the missing folders and say so; ``-`` is standard output."""
    from calib.data.files import is_stdout, prepare_outputs

    tops = {}
    for path, _ in outputs:  # the topmost folder each output's mkdir will make
        if path is not None and not is_stdout(path):
            parent = Path(path).parent
            missing = [d for d in (parent, *parent.parents) if str(d) not in ("", ".") and not d.exists()]
            if missing:
                tops[parent] = missing[-1]
    for folder in prepare_outputs(outputs, overwrite=overwrite):
        _made_folders.append((Path(folder), tops.get(Path(folder), Path(folder))))
        _say_made_folder(folder)


def _emit(path: Path | None, obj=None, *, text: str | None = None, overwrite: bool = False) -> None:
    """Write a text output: JSON of ``obj`` (or ``text``) to ``path``, atomically; ``-`` is
    standard output. Checked before the work by :func:`_prepare_outputs`."""
    from calib.data.files import is_stdout, json_text, write_text

    if path is None:
        return
    body = json_text(obj) if text is None else text
    if is_stdout(path):
        sys.stdout.write(body)
        sys.stdout.flush()
        return
    write_text(path, body, overwrite=overwrite)
    console.print(f"wrote {path}", highlight=False, soft_wrap=True)


def _the_dataset(positional: Path | None, old_option: Path | None, command: str) -> Path:
    """The dataset a command reads is its first argument everywhere; ``--data`` (its old
    spelling in finetune, train-resnet and benchmark paradigms) is still understood."""
    if positional is not None and old_option is not None:
        raise UserError(f"give the dataset once: calib {command} DATASET … (--data is its old spelling)")
    if positional is None and old_option is None:
        raise UserError(f"give the DATASET: calib {command} DATASET …")
    return positional if positional is not None else old_option


def progress_bar() -> Progress:
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeRemainingColumn(), console=console, transient=False)


@app.command()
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
    from calib.config.trajectory import check_trajectory_envelope, load_trajectory
    from calib.sim.stream import StreamError, simulate_stream

    traj = load_trajectory(plan)
    try:
        check_trajectory_envelope(traj, cfg)
    except EnvelopeError as e:
        raise UserError(f"{plan}: {e}") from None
    _prepare_outputs((out_path, "--out"), overwrite=overwrite)
    n = int(round(traj.duration_s * traj.sensor_rate_hz))
    try:
        with progress_bar() as bar:
            task = bar.add_task(f"simulating {traj.name}", total=n)
            simulate_stream(out_path, cfg, traj, seed=seed, ideal=ideal, overwrite=overwrite,
                            progress=lambda i, total: bar.update(task, completed=i, total=total))
    except StreamError as e:
        raise UserError(str(e)) from None
    console.print(f"wrote {out_path}: a {traj.duration_s:g} s stream of {traj.name} at {traj.sensor_rate_hz:g} Hz, "
                  f"the tracker at {traj.tracker_rate_hz:g} Hz{' (ideal)' if ideal else ''}", highlight=False, soft_wrap=True)


@app.command()
@_user_errors
def validate(dataset: Annotated[Path, typer.Argument(help="Dataset file to check.")]):
    """Check a dataset against the pirnet-calib/1 rules and list every problem."""
    from calib.data.dataset import summary_lines, validate_file

    problems = validate_file(str(dataset))
    for p in problems:
        console.print(f"[red]✗[/] {p}", highlight=False, soft_wrap=True)
    if problems:
        raise typer.Exit(2)
    import h5py

    with h5py.File(dataset, "r") as f:
        planned, done = f.attrs.get("n_planned"), f.attrs.get("n_complete")
    if planned is not None and done is not None and int(done) < int(planned):
        console.print(f"[green]✓[/] {dataset}: valid pirnet-calib/1, [yellow]incomplete: {int(done)}/{int(planned)} "
                      "configurations[/] (calib collect --resume continues it)", highlight=False)
    else:
        console.print(f"[green]✓[/] {dataset}: valid pirnet-calib/1")
    for line in summary_lines(dataset):
        console.print(line, highlight=False, soft_wrap=True)


class ExportFormat(StrEnum):
    csv = "csv"
    mat = "mat"


class ExportLayout(StrEnum):
    long = "long"
    wide = "wide"


@app.command("import")
@_user_errors
def import_cmd(
    table: Annotated[Path, typer.Argument(help="Another lab's recording: CSV/TSV or MATLAB .mat (v5 or v7.3).")],
    mapping: Annotated[Path, typer.Option(help="What the table's columns mean (TOML; examples in procedures/import/).")],
    out_path: Annotated[Path, typer.Option("--out", help="Dataset to write (HDF5, pirnet-calib/1).")],
    background: Annotated[Path | None, typer.Option(help="A separate table of background readings (overrides the mapping's).")] = None,
    survey: Annotated[Path | None, typer.Option(help="A separate sensor-survey table for this run (overrides the mapping's).")] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing file.")] = False,
):
    """Convert another lab's table into a validated pirnet-calib/1 dataset (source "imported")."""
    from calib.data.importer import import_table

    if table.is_file() and mapping.is_file():  # else the importer says which input is missing
        _prepare_outputs((out_path, "--out"), overwrite=overwrite)
    with _stages(f"importing {table}"):
        summary = import_table(table, mapping, out_path, overwrite=overwrite,
                               background_path=background, survey_path=survey)
    for line in summary.lines():
        console.print(line, highlight=False, soft_wrap=True)


@app.command("export")
@_user_errors
def export_cmd(
    dataset: Annotated[Path, typer.Argument(help="Dataset to export (HDF5, pirnet-calib/1).")],
    out_path: Annotated[Path, typer.Option("--out", help="Table to write: .csv or .mat; its import mapping goes beside it (OUT.mapping.toml).")],
    fmt: Annotated[ExportFormat | None, typer.Option("--format", help="csv (one row per reading or per frame) or mat (MATLAB v5 arrays); default: from the --out name (.csv, .mat).")] = None,
    layout: Annotated[ExportLayout | None, typer.Option(help="CSV only: long (a row per sensor reading, the default) or wide (a row per frame).")] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace existing files.")] = False,
):
    """Write a dataset as a CSV or MATLAB table, with the mapping that imports it back unchanged."""
    from calib.data.exporter import export_dataset

    is_mat = fmt is ExportFormat.mat or (fmt is None and out_path.suffix.lower() == ".mat")
    if layout is not None and is_mat:
        raise UserError("--layout: applies to CSV exports only (a .mat export keeps the arrays' shapes)")
    if dataset.is_file():  # else the exporter says what is wrong with it
        _prepare_outputs((out_path, "--out"), overwrite=overwrite)
    with _stages(f"exporting {dataset}"):
        summary = export_dataset(dataset, out_path, fmt=None if fmt is None else fmt.value,
                                 layout=(layout or ExportLayout.long).value, overwrite=overwrite)
    for line in summary.lines():
        console.print(line, highlight=False, soft_wrap=True)


@app.command()
@_user_errors
def localize(
    dataset: Annotated[Path, typer.Argument(help="Dataset to localize (pirnet-calib/1).")],
    method: Annotated[str, typer.Option(help="lm (point-dipole LM), physics (LM on the diagnosed physics; --physics), loop (PIRNet-in-the-Loop; --model), lut (dipole LM + PIRNet-LUT; --lut), resnet (data-driven baseline; --resnet).")] = "lm",
    physics: Annotated[Path | None, typer.Option(help="physics.json from calib diagnose (--method physics).")] = None,
    model: Annotated[Path | None, typer.Option(help="Fine-tuned PIRNet checkpoint (--method loop).")] = None,
    lut: Annotated[Path | None, typer.Option(help="Lookup table from calib lut (--method lut).")] = None,
    resnet: Annotated[Path | None, typer.Option(help="ResNet checkpoint from calib train-resnet (--method resnet).")] = None,
    lut_inverse: Annotated[bool, typer.Option(help="With --method lut: the inverse lookup (the table is keyed by the true pose; docs/lut.md) instead of the paper's direct one.")] = False,
    out_path: Annotated[Path | None, typer.Option("--out", help="Write the poses (HDF5).")] = None,
    json_path: Annotated[Path | None, typer.Option("--json", help="Write the summary (JSON, schema pirnet-localize/1); - writes it to standard output, the table then to standard error.")] = None,
    per_sample: Annotated[bool, typer.Option(help="Localize every reading, not the burst means.")] = False,
    estimate_background: Annotated[bool, typer.Option(help="Fit a uniform background field per frame (LM methods).")] = False,
    estimate_scale: Annotated[bool, typer.Option(help="Fit a moment scale per frame (LM methods).")] = False,
    threads: Annotated[int, typer.Option(min=1, max=256, help="torch threads for the networks (loop, resnet); 1 is fastest for one frame at a time.")] = 1,
    max_survey_move_mm: MaxSurveyMoveMm = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing --out or --json file.")] = False,
):
    """Localize every configuration and print its errors against the ground truth."""
    from calib.data.dataset import read_dataset
    from calib.data.files import is_stdout
    from calib.localize import build_method, write_poses
    from calib.localize import localize as run
    from pirnet import lm

    # a --physics without --method is the augmented model, as before the methods existed
    if physics is not None and method == "lm":
        method = "physics"
    to_stdout = is_stdout(json_path)
    if is_stdout(out_path):
        raise UserError("--out -: the poses file is HDF5, not text; give a file name (--json - prints the summary)")
    if lut_inverse and method != "lut":
        raise UserError("--lut-inverse needs --method lut")
    if method == "resnet" and (estimate_background or estimate_scale):
        raise UserError("--estimate-background and --estimate-scale need an LM method, not --method resnet")
    ds = read_dataset(str(dataset))
    meth = build_method(method, ds, physics=physics, model=model, lut=lut, resnet=resnet, inverse=lut_inverse,
                        max_survey_move_m=_mm(max_survey_move_mm))
    _prepare_outputs((out_path, "--out"), (json_path, "--json"), overwrite=overwrite)  # before the work
    if method in ("loop", "resnet"):
        import torch

        torch.set_num_threads(threads)
    opts = lm.LMOptions(estimate_background=estimate_background, estimate_scale=estimate_scale)
    with _stages(f"localizing {ds.n_configs} configurations ({meth.label})…"):
        loc = run(ds, meth, per_sample=per_sample, options=opts)
    summary = loc.summary()
    print_summary(console if to_stdout else out, summary)
    if out_path:
        write_poses(str(out_path), loc, overwrite=overwrite)
        console.print(f"wrote {out_path}")
    _emit(json_path, summary, overwrite=overwrite)
    if loc.untrusted:
        fl = summary["flagged"]
        console.print(f"[bold red]error:[/] {fl['count']} of {summary['n']} frames cannot be trusted "
                      f"({', '.join(f'{k}: {n}' for k, n in fl['reasons'].items())}): this run is not a "
                      "localization result", highlight=False)
        raise typer.Exit(1)


@app.command()
@_user_errors
def collect(
    out_path: Annotated[Path, typer.Option("--out", help="Dataset to write (HDF5, pirnet-calib/1), e.g. datasets/<magnet>-<date>.h5.")],
    bench: Annotated[Path, typer.Option(help="Bench config (TOML).")] = DEFAULT_BENCH,
    plan: Annotated[Path | None, typer.Option(help="Collection plan (TOML; default procedures/plans/paper-288.toml; with --resume, the plan the run was collected with).")] = None,
    resume: Annotated[bool, typer.Option(help="Continue an interrupted run in --out (its plan is taken from the file).")] = False,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing --out (a new run).")] = False,
):
    """Move, settle, record a burst with the tracker pose, check it, and write it — for every
    configuration of the plan. Ctrl-C or a fault stops cleanly and keeps what was collected."""
    from calib.bench.collect import collect as run
    from calib.bench.devices.robot.envelope import EnvelopeError
    from calib.config.bench import load_bench
    from calib.config.plan import load_plan

    if resume and overwrite:
        raise UserError("--resume continues --out and --overwrite replaces it: give one of them")
    if resume and not out_path.is_file():
        raise UserError(f"--out {out_path}: no such file to resume (leave out --resume to start a new run)")
    cfg = load_bench(bench)
    p = None
    if resume:  # the file must be a collection run; without --plan, its own plan is used
        from calib.bench.collect import NotACollectionRun, plan_of_run

        try:
            found = plan_of_run(str(out_path))
        except NotACollectionRun as e:
            raise UserError(f"--out {e}") from None
        except (OSError, ValueError) as e:
            if plan is None:
                raise UserError(str(e)) from None
            found = None
        if plan is None:
            p, plan = found, Path(found.source)
            console.print(f"resuming with the run's own plan: {plan}", highlight=False)
    if p is None:
        plan = plan or DEFAULT_PLAN
        p = load_plan(plan)
    _check_envelope(cfg, p, plan)  # before anything connects or a bar is drawn
    if out_path.exists() and not (resume or overwrite):
        raise UserError(f"--out {out_path}: file exists; add --resume to continue that run, or --overwrite "
                        "to start a new one")
    _prepare_outputs((out_path, "--out"), overwrite=True)
    console.print(f"bench {cfg.name} ({cfg.kind}), plan {p.name}: {p.n_configs} configurations × "
                  f"{p.samples_per_config} readings → {out_path}")
    try:
        with progress_bar() as bar:
            task = bar.add_task("collecting", total=p.n_configs)

            def step(done, total, info):
                bar.update(task, completed=done,
                           description=f"collecting (retakes {info['retakes']}, saturated readings "
                                       f"{info['saturated']})")

            def operator(message: str) -> None:
                bar.stop()
                if not sys.stdin.isatty():
                    raise RuntimeError(f"{message}: needs an operator at the bench (stdin is not a terminal)")
                typer.prompt(f"{message}, then press Enter", default="", show_default=False,
                             prompt_suffix=" ")
                bar.start()

            res = run(cfg, p, str(out_path), resume=resume, overwrite=overwrite, progress=step,
                      operator=operator)
    except EnvelopeError as e:
        raise UserError(f"{plan}: {e}") from None
    ls = res.link_stats
    console.print(f"{res.n_done}/{res.n_total} configurations in {out_path} ({res.n_new} new); "
                  f"retakes {res.retakes}, saturated readings {res.saturated_readings}; serial link: "
                  f"{ls.get('frames_ok', 0)} frames, {ls.get('bytes_discarded', 0)} bytes discarded, "
                  f"{ls.get('crc_errors', 0)} CRC errors, {ls.get('frames_lost', 0)} frames lost")
    for reason in res.retake_reasons[:10]:
        console.print(f"  retake: {reason}", highlight=False)
    if res.stopped:
        console.print(f"[bold red]stopped:[/] {res.stopped}", highlight=False, soft_wrap=True)
        console.print(f"nothing collected is lost; to continue: calib collect --bench {bench} "
                      f"--plan {plan} --out {out_path} --resume", highlight=False, soft_wrap=True)
        raise typer.Exit(130 if "Ctrl-C" in res.stopped else 3)


@app.command()
@_user_errors
def diagnose(
    datasets: Annotated[list[Path] | None, typer.Argument(metavar="DATASET", help="Dataset(s) to diagnose (pirnet-calib/1); several runs of one bench are fitted jointly and validated by leaving one run out.")] = None,
    out_dir: Annotated[Path | None, typer.Option("--out", help="Folder for diagnosis.json, physics.json, report.html (--self-test: self-test.json); default reports/<first DATASET's name>/diagnosis; made if missing; files there are replaced only with --overwrite.")] = None,
    folds: Annotated[int | None, typer.Option(min=2, max=1000, help="Cross-validation folds by configuration (default 3; each held out fold needs at least 2 configurations). Several runs: the folds are the runs, so not with several DATASETs.")] = None,
    seed: Annotated[int, typer.Option(min=0, help="Seed of the split into folds.")] = 0,
    subset: Annotated[Path | None, typer.Option(help="Subset file from calib select: diagnose only its configurations (training and validation), e.g. the few collected for a new magnet.")] = None,
    tracker_sigma_mm: Annotated[float | None, typer.Option("--tracker-sigma-mm", min=0.0, max=10.0, help="The tracker's position error per axis (mm) of a recorded pose, where the file has no /configs/pose_std (default: from --bench, else estimated from the data).")] = None,
    bench: Annotated[Path | None, typer.Option(help="Bench file whose [tracker] sigma_m is the tracker's position error (where the file has no pose_std).")] = None,
    self_test: Annotated[bool, typer.Option("--self-test", help="Check the diagnosis on simulated data whose effect is withheld.")] = False,
    quick: Annotated[bool, typer.Option(help="With --self-test: fewer, smaller cases.")] = False,
    overwrite: Annotated[bool, typer.Option(help="Replace the outputs that exist in --out.")] = False,
):
    """Where the sim-to-real gap lies, which unmodelled effect causes it, and how far it
    shrinks once that effect is modelled."""
    from calib.diagnosis.run import DiagnoseError, diagnose_dataset
    from calib.diagnosis.run import self_test as run_self_test

    made_folder = _say_made_folder
    stages = _stages
    if out_dir is None:  # the workflow's folder for this run's reports
        out_dir = Path("reports") / ("self-test" if self_test or not datasets else Path(datasets[0]).stem) / "diagnosis"
    if self_test:
        from calib.diagnosis.selftest import print_table

        if datasets:
            raise UserError("--self-test diagnoses simulated data of its own; give no DATASET with it")
        if folds is not None:
            raise UserError("--folds is not an option of --self-test (each case uses the diagnosis' 3 folds)")
        if console.is_terminal:
            with progress_bar() as bar:
                task = bar.add_task("self-test", total=None)
                rows, _ = run_self_test(out_dir, quick=quick, overwrite=overwrite, made_folder=made_folder,
                                        progress=lambda i, n, name: bar.update(
                                            task, total=n, completed=i, description=f"self-test: {name}"))
        else:
            rows, _ = run_self_test(out_dir, quick=quick, overwrite=overwrite, made_folder=made_folder,
                                    progress=lambda i, n, name: console.print(
                                        f"self-test: {name}" if i == n else f"self-test: case {i + 1}/{n}: {name}",
                                        highlight=False, soft_wrap=True))
        print_table(rows, out)
        if not all(r["passed"] for r in rows):
            raise typer.Exit(1)
        return
    if not datasets:
        raise UserError("give a DATASET to diagnose (or --self-test)")
    sigma_m = None if tracker_sigma_mm is None else tracker_sigma_mm * 1e-3
    if len(datasets) > 1:
        from calib.diagnosis.run import diagnose_runs, tracker_error

        if subset is not None:
            raise UserError("--subset names the configurations of one run; give one DATASET with it")
        if folds is not None:
            raise UserError(f"--folds {folds}: with {len(datasets)} DATASETs the folds are the runs (each run "
                            "withheld once); drop --folds, or give one DATASET")
        with stages(f"diagnosing {len(datasets)} runs jointly…") as say:
            res, paths = diagnose_runs(datasets, out_dir, seed=seed, **tracker_error(sigma_m, bench),
                                       overwrite=overwrite, made_folder=made_folder,
                                       progress=lambda s: say(f"diagnosing: {s}"))
        print_diagnosis(out, res.report, f"joint diagnosis of {len(datasets)} runs (leave one run out)")
        print_runs(out, res.report["runs"])
        for p in paths.values():
            console.print(f"wrote {p}")
        return
    dataset = datasets[0]
    try:
        with stages(f"diagnosing {dataset}…") as say:
            res, paths = diagnose_dataset(dataset, out_dir, folds=3 if folds is None else folds, seed=seed,
                                          subset=subset, tracker_sigma_m=sigma_m, bench=bench,
                                          overwrite=overwrite, made_folder=made_folder,
                                          log=lambda s: console.print(s, highlight=False),
                                          progress=lambda s: say(f"diagnosing: {s}"))
    except DiagnoseError as e:
        raise UserError(str(e)) from None
    print_diagnosis(out, res.report, f"diagnosis of {dataset}")
    for p in paths.values():
        console.print(f"wrote {p}")


bench_app = typer.Typer(help="The bench: check the devices, study the simulated plant.",
                        no_args_is_help=True)
app.add_typer(bench_app, name="bench")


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
    from calib.sim.effects_study import BASE, effect_contributions, effects_document, markdown_table

    if is_stdout(json_path) and is_stdout(markdown):
        raise UserError("--json - and --markdown -: only one of them can go to standard output")
    cfg = load_bench(bench)
    if cfg.kind != "sim":
        raise UserError(f"{bench}: effect contributions need a simulated bench (kind = \"sim\")")
    p = load_plan(plan)
    _prepare_outputs((json_path, "--json"), (markdown, "--markdown"), overwrite=overwrite)
    n = 2 + 2 * len(cfg.sim.effects.enabled - BASE)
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


@benchmark_app.command("solver")
@_user_errors
def benchmark_solver(
    json_path: Annotated[Path | None, typer.Option("--json", help="Also write the result here (- is standard output, instead of the JSON line).")] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing --json file.")] = False,
    frames: Annotated[int, typer.Option(min=1, max=10000000, help="Frames for the batched throughput.")] = 20000,
    single: Annotated[int, typer.Option(min=1, max=1000000, help="Frames timed one by one (ours and scipy).")] = 300,
):
    """Our LM vs scipy.optimize.least_squares(method='lm') on the same noise-only frames."""
    from calib.studies.solver_benchmark import benchmark_solver as bench

    _prepare_outputs((json_path, "--json"), overwrite=overwrite)
    with _stages("benchmarking the solver…"):
        res = bench(n_single=single, n_batch=frames)
    _print_solver_table(res)
    _json_line(res, json_path, overwrite)


def _json_line(res: dict, json_path: Path | None, overwrite: bool) -> None:
    """A benchmark's result: one JSON line on standard output (for scripts), and --json's
    file; with --json - the indented document replaces the line."""
    from calib.data.files import is_stdout, json_text

    if not is_stdout(json_path):
        print(json_text(res, indent=None))
    _emit(json_path, res, overwrite=overwrite)


def _print_solver_table(res: dict) -> None:
    """``calib benchmark solver``'s result as a table on standard error."""
    t = Table(title="our LM vs scipy.optimize.least_squares(method='lm'), the same frames")
    for col in ("", "value"):
        t.add_column(col, justify="left" if not col else "right")

    def walk(d: dict, prefix: str = "") -> None:
        for k, v in d.items():
            if k in ("schema", "machine", "notes") or k.endswith("_sha256"):
                continue
            if isinstance(v, dict):
                walk(v, f"{prefix}{k} ")
            elif isinstance(v, bool) or not isinstance(v, (int, float)):
                t.add_row(f"{prefix}{k}", str(v))
            else:
                t.add_row(f"{prefix}{k}", f"{v:.4g}")

    walk(res)
    console.print(t)


@benchmark_app.command("lut")
@_user_errors
def benchmark_lut_cmd(
    json_path: Annotated[Path | None, typer.Option("--json", help="Also write the result here (- is standard output, instead of the JSON line).")] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing --json file.")] = False,
    shards: Annotated[int, typer.Option(min=1, max=561, help="Shards of the paper grid timed per executor.")] = 2,
    ray: Annotated[bool, typer.Option(help="Also time the Ray executor (needs the cluster extra).")] = True,
):
    """PIRNet-LUT: build throughput (in-process, Ray), the paper grid's extrapolated build time,
    load time of a paper-size table, query cost per frame against the dipole LM, direct vs
    inverse lookup accuracy (docs/lut.md)."""
    import torch

    from calib.learning.lut import benchmark_lut, import_ray

    _prepare_outputs((json_path, "--json"), overwrite=overwrite)
    if ray:
        import_ray()
    torch.set_num_threads(1)
    with _stages("benchmarking the lookup table…"):
        res = benchmark_lut(shards=shards, ray=ray)
    _json_line(res, json_path, overwrite)


@benchmark_app.command("paradigms")
@_user_errors
def benchmark_paradigms(
    dataset: Annotated[Path | None, typer.Argument(metavar="DATASET", help="Held-out dataset (configurations no model was trained on).")] = None,
    data: Annotated[Path | None, typer.Option("--data", hidden=True, help="The dataset's old spelling (give it as DATASET).")] = None,
    model: Annotated[Path | None, typer.Option(help="Fine-tuned PIRNet checkpoint: PIRNet-in-the-Loop.")] = None,
    lut: Annotated[Path | None, typer.Option(help="Lookup table from calib lut: PIRNet-LUT.")] = None,
    physics: Annotated[Path | None, typer.Option(help="physics.json from calib diagnose: the physics LM.")] = None,
    resnet: Annotated[Path | None, typer.Option(help="ResNet checkpoint from calib train-resnet.")] = None,
    json_path: Annotated[Path | None, typer.Option("--json", help="Also write the result here (- is standard output, instead of the JSON line).")] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing --json file.")] = False,
    latency_frames: Annotated[int, typer.Option(min=1, max=100000, help="Frames timed one by one per method.")] = 100,
    threads: Annotated[int, typer.Option(min=1, max=256, help="torch threads.")] = 1,
    max_survey_move_mm: MaxSurveyMoveMm = None,
):
    """Accuracy and per-frame latency of every method there is material for, on the same
    held-out data (the paper's Tables II and IV on this machine)."""
    import torch

    from calib.studies.paradigms import benchmark_paradigms as bench

    data = _the_dataset(dataset, data, "benchmark paradigms")
    _prepare_outputs((json_path, "--json"), overwrite=overwrite)
    torch.set_num_threads(threads)
    with _stages("benchmarking…") as say:
        res = bench(data, model=model, lut=lut, physics=physics, resnet=resnet, latency_frames=latency_frames,
                    progress=lambda name: say(f"benchmarking {name}…"), max_survey_move_m=_mm(max_survey_move_mm))
    t = Table(title=f"{res['n_frames']} frames of {data}; ground truth: {res['ground_truth']}")
    for col in ("method", "position error (mm)", "orientation error (°)", "latency median (ms)", "p95 (ms)",
                "batched (ms/frame)"):
        t.add_column(col, justify="left" if col == "method" else "right")
    for r in res["methods"].values():
        t.add_row(r["name"], f"{r['pos_err_mm']['mean']:.3f} ± {r['pos_err_mm']['std']:.3f}",
                  f"{r['ori_err_deg']['mean']:.3f} ± {r['ori_err_deg']['std']:.3f}",
                  f"{r['latency_ms']['median']:.3f}", f"{r['latency_ms']['p95']:.3f}",
                  f"{r['batched_ms_per_frame']:.3f}")
    console.print(t)
    _json_line(res, json_path, overwrite)


@app.command("lut")
@_user_errors
def lut_cmd(
    model: Annotated[Path | None, typer.Option(help="Fine-tuned PIRNet checkpoint (calib finetune); its base is the physics it was fine-tuned on, else the point dipole.")] = None,
    physics: Annotated[Path | None, typer.Option(help="physics.json from calib diagnose: alone, the table of the diagnosed physics itself; with --model, it must be the physics the model was fine-tuned on.")] = None,
    grid: Annotated[Path, typer.Option(help="Grid file (procedures/lut/*.toml), or auto[:STEP_MM[,STEP_DEG]]: the model's workspace at 10 mm and 10° (or the steps given; docs/lut.md).")] = Path("procedures/lut/paper.toml"),
    out_path: Annotated[Path | None, typer.Option("--out", help="Table to write (HDF5, pirnet-lut/1); default luts/<model or physics file name>.h5. An unfinished build stays as <out>.partial.")] = None,
    resume: Annotated[bool, typer.Option(help="Continue <out>.partial: compute only the shards it lacks.")] = False,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing table (or start a partial one again).")] = False,
    ray: Annotated[str | None, typer.Option(help="Run the shards as Ray tasks: 'auto' (attach to or start a local Ray) or a cluster ADDRESS (pip install -e '.[cluster]').")] = None,
    batch: Annotated[int | None, typer.Option(min=1, help="Poses per network call (default 256; a resume must use the same).")] = None,
    threads: Annotated[int, typer.Option(min=1, max=256, help="torch threads in this process (default 1: more help only on an idle machine and slow a build many-fold on a busy one, docs/lut.md; --ray auto uses every core, one thread per task).")] = 1,
):
    """Build a magnet's PIRNet-LUT (paper §II-C): for every grid pose, the corrected model's field
    solved by the uncorrected dipole LM; the table stores Δp and the orientation quaternion
    (docs/lut.md). Sharded, resumable (--resume), optionally on Ray."""
    import torch

    torch.set_num_threads(threads)
    if out_path is None:
        src = model if model is not None else physics
        out_path = Path("luts") / f"{Path(src).stem if src is not None else 'table'}.h5"
    _build_lut(model, physics, grid, out_path, resume=resume, overwrite=overwrite, ray=ray, batch=batch)


def _build_lut(model, physics, grid, out_path: Path, *, resume=False, overwrite=False, ray=None, batch=None):
    """``calib lut``'s build with its progress bar (also run by ``calib finetune --lut-grid``)."""
    from calib.learning.lut import build_lut

    bar, task = progress_bar(), []
    new_folder = not out_path.parent.is_dir()

    def step(done: int, total: int) -> None:  # the bar starts once the inputs are checked
        if not task:  # resumed shards count as done, not as speed (the ETA is this run's)
            if new_folder:  # build_lut made it once the inputs were checked
                console.print(f"note: made the folder {out_path.parent}", highlight=False)
            bar.start()
            task.append(bar.add_task(f"building {out_path.name}", total=total, completed=done))
        else:
            bar.update(task[0], completed=done)

    try:
        b = build_lut(model, physics, grid, out_path, resume=resume, overwrite=overwrite, ray=ray,
                      progress=step, batch=batch, make_folder=True)
    except KeyboardInterrupt:
        console.print(f"interrupted: {out_path}.partial keeps the shards done; run again with --resume",
                      highlight=False)
        raise typer.Exit(130) from None
    finally:
        bar.stop()
    for note in b.notes:
        console.print(f"note: {note}", highlight=False)
    g = b.grid
    console.print(f"wrote {b.out}: {g.n_entries} entries ({' × '.join(map(str, g.shape))}), {b.source.base_label}; "
                  f"{b.shards_computed} of {b.shards} shards computed here"
                  + (f" ({b.shards_resumed} resumed)" if b.shards_resumed else "")
                  + f" in {b.seconds:.0f} s ({b.executor})"
                  + (f"; {b.not_converged} entries did not converge (flagged in queries)" if b.not_converged else ""),
                  highlight=False)
    return b


# ----------------------------------------------------------------------------------------
# PIRNet (issue: the residual network): pretrain, select, finetune, study few-shot

study_app = typer.Typer(help="Studies that train and compare models on the simulated bench.",
                        no_args_is_help=True)
app.add_typer(study_app, name="study")


def _training_bar() -> Progress:
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TextColumn("epochs"), TimeRemainingColumn(), console=console, transient=False)


def _train_progress(bar: Progress, task, what: str):
    def update(epoch: int, total: int, info: dict) -> None:
        bar.update(task, completed=epoch, total=total,
                   description=f"{what}: loss {info['train']:.4g}, val {info['val']:.4g}")

    return update


@app.command()
@_user_errors
def pretrain(
    out_path: Annotated[Path, typer.Option("--out", help="Checkpoint to write (.pt).")] = Path("models/pretrained.pt"),
    bench: Annotated[Path | None, typer.Option(help="Bench config whose array, magnet and noise the corpus is for (default: the simulated bench).")] = None,
    like: Annotated[list[Path] | None, typer.Option(help="Take the array, the magnet, the measured noise and the workspace (the poses' range with a margin) from this dataset instead; repeat it for several runs of one bench.")] = None,
    workspace: Annotated[Path | None, typer.Option(help="Workspace file (procedures/workspaces/*.toml): the box of magnet positions the corpus covers and the network is scaled for (default: --like's data, else the paper's box).")] = None,
    corpus: Annotated[str, typer.Option(help="'plain' (dipole + noise of one reading, the paper's), 'randomized' (random plant truths), 'inventory' (random plant truths × random magnets with their finite-size fields: one shared prior for every magnet of the array, docs/pirnet.md) or 'inventory-plain' (those magnets, noise only).")] = "plain",
    magnets: Annotated[int, typer.Option(min=1, max=100000, help="With an inventory corpus: how many magnets to draw from the range.")] = 72,
    max_time: Annotated[float | None, typer.Option(min=1.0, help="Wall-clock budget in seconds (default: none, the epochs decide).")] = None,
    variant: Annotated[str, typer.Option(help="Network: full, no-physics, no-gate, no-gate-concat, no-pdiv.")] = "full",
    epochs: Annotated[int | None, typer.Option(min=1, max=100000, help="Passes over the corpus (default 6).")] = None,
    seed: Annotated[int, typer.Option(min=0, help="Seed of the corpus noise, the split and the weights.")] = 0,
    kernel_channels: Annotated[bool, typer.Option(help="Also feed the unit-axis dipole fields to the CNN branch (docs/pirnet.md); --no-kernel-channels is the paper's input, B_sim only.")] = True,
    threads: Annotated[int, typer.Option(min=1, max=256, help="torch threads (1 is fastest on a busy 2-core machine).")] = 1,
    corpus_size: Annotated[int | None, typer.Option(hidden=True, help="Train on a random subset of the corpus (tests).")] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing checkpoint.")] = False,
):
    """Pretrain PIRNet on the simulated corpus: 58 320 dipole samples over x, y ∈ [−80, 80] mm,
    z ∈ [60, 140] mm (9 × 9 × 5 positions × 144 axes), with the noise of one reading."""
    import torch

    from calib.learning.pretrain import (
        CORPORA,
        PRETRAIN_DEFAULTS,
        save_pretrained,
        source_from_bench,
        source_from_dataset,
    )
    from calib.learning.pretrain import pretrain as run
    from pirnet.network import VARIANTS

    if bench is not None and like is not None:
        raise UserError("give either --bench or --like, not both")
    if corpus not in CORPORA:
        raise UserError(f"--corpus must be one of {', '.join(CORPORA)}, got {corpus!r}")
    if variant not in VARIANTS:
        raise UserError(f"--variant must be one of {', '.join(VARIANTS)}, got {variant!r}")
    if epochs is not None and epochs < 1:
        raise UserError("--epochs must be at least 1")
    ws = None
    if workspace is not None:
        from calib.config.workspace import load_workspace

        ws = load_workspace(workspace)
    _prepare_outputs((out_path, "--out"), overwrite=overwrite)
    torch.set_num_threads(max(1, threads))
    src = source_from_dataset(*like) if like else source_from_bench(bench or DEFAULT_BENCH)
    if ws is not None:
        src = replace(src, workspace=ws)
    n_ep = epochs if epochs is not None else PRETRAIN_DEFAULTS.epochs
    noise = f"σ {src.noise_T * 1e6:.3f} µT per reading" + (
        " (assumed: nothing measured or declared it)" if src.noise_assumed else "")
    console.print(f"pretraining PIRNet ({variant}) on the {corpus} corpus for {src.name}: {noise}, "
                  f"{n_ep} epoch(s); workspace {src.workspace.describe()} (from {src.workspace.source})",
                  highlight=False, soft_wrap=True)
    with _training_bar() as bar:
        task = bar.add_task("building the corpus", total=n_ep)
        pre = run(src, corpus=corpus, variant=variant, epochs=n_ep, seed=seed, corpus_size=corpus_size,
                  kernel_channels=kernel_channels, n_magnets=magnets, max_time_s=max_time, progress=_train_progress(bar, task, "pretraining"),
                  status=lambda s: bar.update(task, description=s))
    save_pretrained(out_path, src, pre)
    console.print(f"wrote {out_path}: {pre.corpus_info['n_samples']} samples, best epoch "
                  f"{pre.log.best_epoch} (validation loss {pre.log.best_val:.4g}), {pre.seconds:.0f} s",
                  highlight=False)
    if pre.log.best_epoch == 0:
        console.print("no epoch beat the initial weights (a zero correction) on the held-out samples, so "
                      "they are kept: expected on the plain corpus, whose residual is pure noise "
                      "(docs/pirnet.md)", highlight=False)


@app.command("select")
@_user_errors
def select_cmd(
    dataset: Annotated[Path, typer.Argument(help="Dataset whose configurations to choose from.")],
    fraction: Annotated[float, typer.Option(min=0.0, max=1.0, help="Share of the configurations to use, train + validation (0 < F ≤ 1).")],
    out_path: Annotated[Path, typer.Option("--out", help="Subset file to write (JSON).")],
    strategy: Annotated[str, typer.Option(help="'spread' (even cover of positions and axes) or 'random'.")] = "spread",
    seed: Annotated[int, typer.Option(min=0, help="Seed of the draw (random) or of the first configuration (spread).")] = 0,
    val_fraction: Annotated[float, typer.Option(min=0.0, max=0.9, help="Share of the chosen configurations held out for early stopping.")] = 0.2,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing subset file.")] = False,
):
    """Choose a few-shot subset by configuration (a configuration's readings never split between
    training and validation) and write it as JSON with the dataset's sha256."""
    _positive_fraction(fraction)
    from calib.data.subsets import select_dataset, write_subset

    sub = select_dataset(dataset, fraction, strategy, seed, val_fraction)
    _prepare_outputs((out_path, "--out"), overwrite=overwrite)
    write_subset(out_path, sub, overwrite=overwrite)
    console.print(f"wrote {out_path}: {len(sub.train)} training + {len(sub.val)} validation of "
                  f"{sub.n_configs} configurations ({strategy}, seed {seed})", highlight=False)


@app.command()
@_user_errors
def finetune(
    datasets: Annotated[list[Path] | None, typer.Argument(metavar="DATASET...", help="Dataset(s) of the bench to adapt to (pirnet-calib/1): one run, or several runs of one bench (each on its own survey; judged by leaving whole runs out).")] = None,
    pretrained: Annotated[Path, typer.Option(help="Pretrained checkpoint (calib pretrain; its default --out).")] = Path("models/pretrained.pt"),
    data: Annotated[Path | None, typer.Option("--data", hidden=True, help="The dataset's old spelling (give it as DATASET).")] = None,
    fraction: Annotated[float | None, typer.Option(min=0.0, max=1.0, help="Use this share (0 < F ≤ 1) of the configurations (a 'spread' subset, seed 0); of each run when several (default there: all of them).")] = None,
    subset: Annotated[Path | None, typer.Option(help="Subset file from calib select (one run).")] = None,
    out_path: Annotated[Path | None, typer.Option("--out", help="Checkpoint to write (default models/<magnet id>.pt); the log (.log.json) and loss curve (.png) go beside it.")] = None,
    epochs: Annotated[int | None, typer.Option(min=1, max=1000000, help="Maximum epochs (default 800; early stopping usually ends sooner).")] = None,
    max_time: Annotated[float | None, typer.Option(min=1.0, help="Wall-clock budget in seconds (default 110).")] = None,
    lambda_pdiv: Annotated[float | None, typer.Option(min=0.0, max=1000.0, help="Weight λ of the pseudo-divergence penalty (default 0: the smoothness prior works against the per-sensor residual benches leave, docs/pirnet.md; 0.1 is the paper's).")] = None,
    evaluate: Annotated[bool, typer.Option(help="Judge the result against its base on the configurations training never saw (and score it on the validation ones); --no-evaluate writes the network unjudged.")] = True,
    keep_if_no_gain: Annotated[bool, typer.Option(help="Write the fine-tuned network even when it shows no gain over its base (default: the base is written, ΔB ≡ 0).")] = False,
    sensor_linear: Annotated[bool, typer.Option(help="Add the per-sensor linear term (each chip's 3 × 3 response error in its own axes, docs/pirnet.md) to a prior without it; --no-sensor-linear fine-tunes the prior's network as it is.")] = True,
    threads: Annotated[int, typer.Option(min=1, max=256, help="torch threads.")] = 1,
    seed: Annotated[int, typer.Option(min=0, help="Seed of the minibatch order.")] = 0,
    physics: Annotated[Path | None, typer.Option(help="physics.json from calib diagnose (best on the same subset): PIRNet corrects that physics instead of the point dipole, and its registration effects correct the recorded poses.")] = None,
    lut_grid: Annotated[Path | None, typer.Option(help="Then regenerate the magnet's lookup table on this grid (procedures/lut/*.toml, or auto[:STEP_MM[,STEP_DEG]] over the model's workspace) from the new checkpoint, as calib lut does.")] = None,
    lut_out: Annotated[Path | None, typer.Option(help="Where that table goes (default luts/<checkpoint name>.h5).")] = None,
    max_survey_move_mm: MaxSurveyMoveMm = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing checkpoint (its log and plot with it) and --lut-out table.")] = False,
):
    """Fine-tune a pretrained PIRNet on a few configurations of a dataset (every reading of a
    training configuration is a sample; early stopping on the validation configurations)."""
    _positive_fraction(fraction)
    import torch

    from calib.learning.finetune import FINETUNE_DEFAULTS, finetune_job, run_finetune

    if datasets and len(datasets) > 1:
        if data is not None:
            raise UserError("give the datasets as DATASET..., without --data")
        runs = list(datasets)  # finetune_job refuses --subset with several
    else:
        runs = [_the_dataset(datasets[0] if datasets else None, data, "finetune")]
        if (fraction is None) == (subset is None):
            raise UserError("give exactly one of --fraction or --subset")
    data = runs[0]
    torch.set_num_threads(max(1, threads))
    cfg = replace(FINETUNE_DEFAULTS, seed=seed, **{k: v for k, v in (("epochs", epochs), ("max_time_s", max_time),
                                                                     ("lambda_pdiv", lambda_pdiv)) if v is not None})
    job = finetune_job(pretrained, runs, fraction=fraction, subset=subset, out=out_path, physics=physics,
                       overwrite=overwrite, max_survey_move_m=_mm(max_survey_move_mm), sensor_linear=sensor_linear)
    if job.made_folder:
        console.print(f"note: made the folder {job.out.parent}", highlight=False)
    if lut_out is not None and lut_grid is None:
        raise UserError("--lut-out needs --lut-grid")
    if lut_grid is not None:  # the table's inputs and output are checked before the training
        from calib.data.files import check_output
        from calib.learning.lut import is_auto_grid, load_grid, parse_auto_grid

        parse_auto_grid(lut_grid) if is_auto_grid(lut_grid) else load_grid(lut_grid)
        lut_out = lut_out or Path("luts") / f"{job.out.stem}.h5"
        if lut_out.parent.is_dir():
            check_output(lut_out, overwrite=overwrite, option="--lut-out")
    for note in [n for r in job.runs for n in r.prep.notes]:
        console.print(f"note: {note}", highlight=False, soft_wrap=True)
    prior = job.checkpoint.meta.get("shared_prior")
    if prior:
        console.print(f"note: {pretrained} is a shared prior ({prior.get('covers', 'a range of magnets')}); the "
                      f"fine-tuned checkpoint belongs to {data}'s magnet only", highlight=False)
    n_tr, n_va = sum(len(r.subset.train) for r in job.runs), sum(len(r.subset.val) for r in job.runs)
    of = f"{data}" if len(job.runs) == 1 else f"{len(job.runs)} runs ({', '.join(str(r.data) for r in job.runs)})"
    console.print(f"fine-tuning {pretrained} on {n_tr} configurations of {of} ({n_va} for validation)"
                  + (f"; judged by leaving each run out ({len(job.runs)} more fine-tunings first)"
                     if len(job.runs) > 1 and evaluate else ""), highlight=False, soft_wrap=True)
    with _training_bar() as bar:
        task = bar.add_task("fine-tuning", total=cfg.epochs)
        ft = run_finetune(job, cfg, evaluate=evaluate, progress=_train_progress(bar, task, "fine-tuning"),
                          status=lambda s: bar.update(task, description=s), keep_if_no_gain=keep_if_no_gain)
        last = ft.log.epochs[-1] if ft.log.epochs else 0
        bar.update(task, total=last or cfg.epochs, completed=last)
    console.print(f"wrote {job.out} ({ft.seconds:.0f} s, best epoch {ft.log.best_epoch}, {ft.log.stopped})",
                  highlight=False)
    if ft.log.best_epoch == 0:
        console.print("no epoch beat the pretrained weights on the validation configurations: the model "
                      "written is the pretrained one", highlight=False)
    if ft.shrink < 1.0:
        console.print(f"the correction is scaled by {ft.shrink:.2f}, the factor that fits the validation "
                      "configurations best", highlight=False)
    _print_gain(ft.gain_over_base, evaluate)
    scores = ft.evaluation.get("runs") or ([{"data": str(data), "validation": ft.evaluation["validation"],
                                              "base_validation": ft.evaluation["base_validation"]}]
                                            if ft.evaluation.get("validation") else [])
    for sc in scores:
        ev, d = sc["validation"], sc["base_validation"]
        t = Table(title=f"validation configurations ({ev['n']})" + (f" of {sc['data']}" if len(scores) > 1 else ""))
        for col in ("", "field RMS at the recorded pose (µT)", "position error (mm)", "orientation error (°)"):
            t.add_column(col, justify="left" if not col else "right")
        for name, r, f in ((job.base_label, d, d["field_rms_uT_before"]),
                           ("PIRNet-in-the-Loop", ev, ev["field_rms_uT_after"])):
            t.add_row(name, f"{f:.2f}", f"{r['pos_err_mm']['mean']:.2f} ± {r['pos_err_mm']['std']:.2f}",
                      f"{r['ori_err_deg']['mean']:.2f} ± {r['ori_err_deg']['std']:.2f}")
        out.print(t)
    if scores:
        if job.physics_saw_validation:
            out.print(f"note: {physics} was fitted on configurations that include these validation ones, so "
                      "its rows are not held-out scores (calib localize --physics on another run gives those)",
                      highlight=False)
    if lut_grid is not None:
        _build_lut(job.out, None, lut_grid, lut_out, overwrite=overwrite)


def _print_gain(gain: dict | None, evaluated: bool) -> None:
    """The fine-tuning's one line against its base (calib.learning.gain)."""
    from calib.learning.gain import verdict_line

    if not evaluated:
        console.print("note: --no-evaluate: the network was not compared with its base", highlight=False)
    elif gain is None:
        console.print("note: no configuration outside training to compare the network with its base on",
                      highlight=False)
    else:
        for r in gain.get("per_run") or []:
            pos = r["position"]
            if pos.get("gain") is not None:
                console.print(f"  withheld {r['data']}: {pos['base_mean'] * 1e3:.3g} → {pos['model_mean'] * 1e3:.3g} mm "
                              f"({pos['gain'] * 100:+.0f} %, p {pos['p']:.2g}, {r['n_configs']} configurations)",
                              highlight=False, soft_wrap=True)
        style = "bold green" if gain["improves"] else "bold yellow"
        line = verdict_line(gain) + ("" if gain["improves"] else f"; written: {gain['written']}")
        console.print(f"[{style}]{escape(line)}[/]", highlight=False, soft_wrap=True)


@app.command("train-resnet")
@_user_errors
def train_resnet_cmd(
    out_path: Annotated[Path, typer.Option("--out", help="ResNet checkpoint to write; its log (.log.json) goes beside it.")],
    dataset: Annotated[Path | None, typer.Argument(metavar="DATASET", help="Dataset to train on (pirnet-calib/1).")] = None,
    fraction: Annotated[float | None, typer.Option(min=0.0, max=1.0, help="Use this share (0 < F ≤ 1) of the configurations (a 'spread' subset, seed 0).")] = None,
    subset: Annotated[Path | None, typer.Option(help="Subset file from calib select.")] = None,
    epochs: Annotated[int | None, typer.Option(min=1, max=100000, help="Maximum epochs (default 50).")] = None,
    seed: Annotated[int, typer.Option(min=0, help="Seed of the weights and the minibatch order.")] = 0,
    threads: Annotated[int, typer.Option(min=1, max=256, help="torch threads.")] = 1,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing checkpoint.")] = False,
    data: Annotated[Path | None, typer.Option("--data", hidden=True, help="The dataset's old spelling (give it as DATASET).")] = None,
):
    """Train the data-driven ResNet baseline (readings → pose, no physics) on a few
    configurations, for calib localize --method resnet and calib benchmark paradigms."""
    _positive_fraction(fraction)
    import torch

    from calib.learning.resnet import resnet_job, run_resnet

    data = _the_dataset(dataset, data, "train-resnet")
    _prepare_outputs((out_path, "--out"), overwrite=overwrite)
    try:
        job = resnet_job(data, fraction=fraction, subset=subset, out=out_path, overwrite=overwrite)
    except ValueError as e:
        raise UserError(str(e)) from None
    torch.set_num_threads(threads)
    with _training_bar() as bar:
        task = bar.add_task("training the ResNet", total=epochs or 50)
        log = run_resnet(job, epochs=epochs, seed=seed, progress=_train_progress(bar, task, "training the ResNet"))
    ev = log["evaluation"]["validation"]
    msg = f"wrote {out_path} ({log['seconds']:.0f} s)"
    if ev:
        msg += (f"; validation configurations ({ev['n']}): {ev['pos_err_mm']['mean']:.2f} ± "
                f"{ev['pos_err_mm']['std']:.2f} mm, {ev['ori_err_deg']['mean']:.2f} ± {ev['ori_err_deg']['std']:.2f}°")
    console.print(msg, highlight=False)


@study_app.command("few-shot")
@_user_errors
def study_few_shot(
    bench: Annotated[Path, typer.Option(help="Simulated bench config (TOML).")] = DEFAULT_BENCH,
    work: Annotated[Path, typer.Option(help="Folder for the simulated runs and few-shot.json.")] = Path("out/few-shot"),
    figure: Annotated[Path, typer.Option(help="Figure to write (PNG).")] = Path("docs/figures/few-shot.png"),
    results: Annotated[Path | None, typer.Option(help="Markdown file whose few-shot section to write (default docs/results.md; skipped with --quick unless given).")] = None,
    quick: Annotated[bool, typer.Option(help="A reduced run (small corpus, short training, fewer fractions): minutes, for checks.")] = False,
    seed: Annotated[int | None, typer.Option(min=0, help="Plant seed (default: the bench's).")] = None,
    kernel_channels: Annotated[bool, typer.Option(help="PIRNet with the unit-axis dipole fields as extra input channels (--no-kernel-channels: B_sim only, the paper's input).")] = True,
    threads: Annotated[int, typer.Option(min=1, max=256, help="torch threads.")] = 1,
):
    """The paper's few-shot study (Fig. 6) and ablation (Table III) on the simulated bench: PIRNet
    (plain and randomized priors) and the ResNet baseline at 0/5/10/20/50/100 % of 288
    configurations, the ablation over three seeds, and PIRNet on the physics diagnosed from the
    same few configurations (also on sim-unmodelled.toml), scored on a held-out simulated run of
    the same bench. About 20 minutes on 2 cores."""
    from calib.studies.few_shot import StudySettings, few_shot_study

    kw = {"bench": str(bench), "seed": seed, "kernel_channels": kernel_channels, "threads": threads}
    st = StudySettings.quick_settings(**kw) if quick else StudySettings(**kw)
    target = results if results is not None else (None if quick else Path("docs/results.md"))
    cmd = "calib study few-shot" + (" --quick" if quick else "") + ("" if kernel_channels else " --no-kernel-channels")
    few_shot_study(st, work, figure, target, cmd, log=lambda s: console.print(s, highlight=False))
    console.print(f"wrote {figure} and {work / 'few-shot.json'}", highlight=False)
    if target is not None:
        console.print(f"wrote the few-shot section of {target}", highlight=False)


@study_app.command("paper-recipe")
@_user_errors
def study_paper_recipe(
    out_dir: Annotated[Path, typer.Option("--out", help="Folder for the simulated runs and paper-recipe.json.")] = Path("out/paper-recipe"),
    bench: Annotated[Path, typer.Option(help="Simulated bench config (TOML).")] = DEFAULT_BENCH,
    quick: Annotated[bool, typer.Option(help="20 % and 100 % only (the effects still one by one).")] = False,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing paper-recipe.json.")] = False,
):
    """Why PIRNet on the point dipole (the paper's recipe) does not beat the dipole LM here: what a
    residual field can represent at all (the exact residual at the truth), the learning curve at
    5–100 % (the paper's fine-tuning and ours), the magnet registered, and each of the bench's
    effects alone. About 16 minutes on 2 cores."""
    from calib.studies.paper_recipe import run_study

    _prepare_outputs((out_dir / "paper-recipe.json", "--out"), overwrite=overwrite)
    run_study(out_dir, bench=bench, quick=quick, log=lambda s: console.print(s, highlight=False))
    console.print(f"wrote {out_dir / 'paper-recipe.json'}", highlight=False)


# ----------------------------------------------------------------------------------------
# dynamic tracking

class TrackFilter(StrEnum):
    none = "none"
    kalman = "kalman"


@app.command()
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
):
    """Track a stream frame by frame at the sensor's rate: warm-started localization, the
    quality verdict per frame, optional interference separation and Kalman filter; errors
    against the tracker's poses (their clock's lag estimated) when the recording has them."""
    import os

    import torch

    from calib.data.dataset import read_dataset
    from calib.data.files import sha256_file
    from calib.data.frames import prepare_stream
    from calib.localize import build_method
    from calib.tracking import RejectConfig, track_stream, write_track

    if method not in ("lm", "physics", "loop", "lut"):
        raise UserError(f"--method must be one of lm, physics, loop, lut, got {method!r}")
    live = bench is not None or plan is not None or record is not None
    if live and replay is not None:
        raise UserError("give --replay FILE, or --bench, --plan and --record for a live recording, not both")
    if not live and replay is None:
        raise UserError("give --replay FILE (a recording with a /stream), or --bench, --plan and --record")
    if live and (bench is None or plan is None or record is None):
        raise UserError("a live recording needs --bench, --plan (a trajectory) and --record (where it goes)")
    if rate_hz is not None and not realtime:
        raise UserError("--rate-hz is the rate of a --realtime replay: add --realtime")
    if out_path is None and json_path is None and plot is None:
        raise UserError("give --out, --json or --plot: where the track goes")
    if live:
        replay = _record_live(bench, plan, record, overwrite=overwrite)
        realtime = True  # the recorded frames, at the times they came
    ds = read_dataset(str(replay))
    sf = prepare_stream(ds)
    meth = build_method(method, ds, physics=physics, model=model, lut=lut, max_survey_move_m=_mm(max_survey_move_mm))
    _prepare_outputs((out_path, "--out"), (json_path, "--json"), (plot, "--plot"), overwrite=overwrite)
    for note in sf.notes:
        console.print(f"note: {note}", highlight=False, soft_wrap=True)
    torch.set_num_threads(threads)
    from pirnet.tracking.bss import SeparatorConfig
    from pirnet.tracking.filter import FilterConfig

    with _track_display(len(sf.t), meth.label) as show:
        res = track_stream(sf.B, sf.t, meth, noise_T=sf.noise_T, valid=sf.valid,
                           filter=FilterConfig() if filter_ is TrackFilter.kalman else None,
                           separator=SeparatorConfig() if bss else None, realtime=realtime, rate_hz=rate_hz,
                           progress=show, reject=RejectConfig() if reject_interfered else None)
    from calib.studies.tracking import ground_truth

    gt, lag = ground_truth(sf, res.pose)
    summary = res.summary(gt=gt)
    summary["dataset"], summary["dataset_sha256"] = os.fspath(replay), sha256_file(replay)
    summary["clock_lag"] = lag
    if gt is not None:
        from calib.studies.tracking import TRACK_LENGTH_RATE_HZ, track_metrics

        summary["track"] = {"rate_hz": TRACK_LENGTH_RATE_HZ,
                            "ground_truth_length_mm": track_metrics(sf.t, gt, gt)["track_length_mm"]}
        for kind, pose in (("raw", res.pose), ("filtered", res.pose_filtered)):
            if pose is not None:
                summary["track"][kind] = track_metrics(sf.t, pose, gt)
    _print_track(summary)
    if out_path is not None:
        write_track(out_path, res, pose_gt=gt, dataset=replay, overwrite=overwrite)
        console.print(f"wrote {out_path}", highlight=False, soft_wrap=True)
    if plot is not None:
        from calib.studies.tracking import track_figure

        track_figure(plot, sf.t, gt, {meth.label: res.pose, **({f"{meth.label}, filtered": res.pose_filtered}
                                                              if res.pose_filtered is not None else {})},
                     title=Path(replay).name, overwrite=overwrite)
        console.print(f"wrote {plot}", highlight=False, soft_wrap=True)
    _emit(json_path, summary, overwrite=overwrite)
    if summary["flagged"]["count"] > 0.5 * summary["n_frames"]:
        console.print(f"[bold red]error:[/] {summary['flagged']['count']} of {summary['n_frames']} frames cannot be "
                      f"trusted ({', '.join(f'{k}: {n}' for k, n in summary['flagged']['reasons'].items())})",
                      highlight=False, soft_wrap=True)
        raise typer.Exit(1)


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
    from calib.bench.stream import record_stream
    from calib.config.bench import load_bench
    from calib.config.trajectory import load_trajectory
    from calib.sim.stream import StreamError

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
    console.print(f"recorded {record}", highlight=False, soft_wrap=True)
    if res.stopped:
        console.print(f"[bold red]stopped:[/] {res.stopped}; the frames recorded until then are kept in {record}",
                      highlight=False, soft_wrap=True)
    return record


@benchmark_app.command("tracking")
@_user_errors
def benchmark_tracking_cmd(
    model: Annotated[Path | None, typer.Option(help="Fine-tuned PIRNet checkpoint of the default bench: the loop's rate and the best paradigm under interference.")] = None,
    lut: Annotated[Path | None, typer.Option(help="Lookup table (default: a coarse one built from the shipped prior, for its rate).")] = None,
    physics: Annotated[Path | None, typer.Option(help="physics.json of the default bench: the physics LM.")] = None,
    json_path: Annotated[Path | None, typer.Option("--json", help="Also write the result here (- is standard output, instead of the JSON line).")] = None,
    figures: Annotated[Path | None, typer.Option(help="Folder for the figures (tracking-interference.png, tracking-withdrawal.png).")] = None,
    seed: Annotated[int | None, typer.Option(min=0, help="Seed of the simulated plant and streams (default the bench's: the bench --model and --physics were made on).")] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing --json file and figures.")] = False,
):
    """Dynamic tracking on simulated streams: sustained rate per method on one core, frames
    dropped at 100 and 200 Hz, the filter's jitter ratio on a static hold, the error under a
    moving soft-magnetic instrument (LM, LM + filter, best paradigm + separation + filter),
    track length and Fréchet distance of a withdrawal."""
    from calib.studies.tracking import benchmark_tracking, tracking_figures

    _prepare_outputs((json_path, "--json"), overwrite=overwrite)
    if figures is not None:
        for name in ("tracking-interference.png", "tracking-withdrawal.png"):
            _prepare_outputs((figures / name, "--figures"), overwrite=overwrite)
    with _stages("benchmarking the tracking…") as say:
        res, tracks = benchmark_tracking(model=model, lut=lut, physics=physics, seed=seed, progress=say)
    t = Table(title="dynamic tracking (simulated streams of the default bench)")
    t.add_column("")
    t.add_column("value", justify="right")
    for name, v in res["rate_hz"].items():
        t.add_row(f"sustained rate, {name} (frames/s, one core)", f"{v:.0f}")
    for name, v in res["realtime"].items():
        t.add_row(f"dropped in a realtime replay, {name}", f"{v['dropped']} of {v['frames']}")
    t.add_row("jitter ratio on a static hold (filtered / raw)", f"{res['jitter_ratio']:.3f}")
    t.add_row("interference: best + rejection + filter over LM, inside", "—" if res["interference"]["ratio"] is None
              else f"{res['interference']['ratio']:.2f}")
    i = res["interference"]
    for k in ("lm_mm", "lm_filtered_mm", "lm_rejecting_filtered_mm", "best_filtered_mm", "best_bss_filtered_mm",
              "filtered_pirnet_mm"):
        t.add_row(f"interference: {k} (mean inside the interval)", "—" if i[k] is None else f"{i[k]:.2f}")
    console.print(t)
    for note in res["notes"]:
        console.print(f"note: {note}", highlight=False, soft_wrap=True)
    if figures is not None:
        for p in tracking_figures(tracks, figures, overwrite=overwrite):
            console.print(f"wrote {p}", highlight=False, soft_wrap=True)
    _json_line(res, json_path, overwrite)


# ----------------------------------------------------------------------------------------
# acceptance: the report a reviewer signs

@app.command()
@_user_errors
def accept(
    dataset: Annotated[Path, typer.Argument(metavar="DATASET", help="Validation run (pirnet-calib/1): configurations the model, table, physics and ResNet were not trained on (those they saw are left out, and said).")],
    criteria: Annotated[Path | None, typer.Option(help="Acceptance criteria (TOML; default procedures/acceptance/default.toml).")] = None,
    out_dir: Annotated[Path | None, typer.Option("--out", help="Folder for acceptance.json, report.html (and report.pdf); default reports/<magnet id>/.")] = None,
    model: Annotated[Path | None, typer.Option(help="Fine-tuned PIRNet checkpoint: PIRNet-in-the-Loop.")] = None,
    lut: Annotated[Path | None, typer.Option(help="Lookup table from calib lut: PIRNet-LUT (direct and inverse).")] = None,
    physics: Annotated[Path | None, typer.Option(help="physics.json from calib diagnose: the LM on the diagnosed physics.")] = None,
    resnet: Annotated[Path | None, typer.Option(help="ResNet checkpoint from calib train-resnet: the data-driven baseline.")] = None,
    method: Annotated[str | None, typer.Option(help="The method the verdict is for (lm, physics, loop, lut, lut_inverse, resnet; default: the criteria file's, 'auto' = the most refined one given).")] = None,
    diagnosis: Annotated[Path | None, typer.Option(help="diagnosis.json from calib diagnose: its summary goes in the report.")] = None,
    study: Annotated[Path | None, typer.Option(help="few-shot.json from calib study few-shot: the few-shot curve goes in the report.")] = None,
    pdf: Annotated[bool, typer.Option(help="Also print the report to report.pdf (headless Chromium).")] = False,
    latency_frames: Annotated[int, typer.Option(min=1, max=100000, help="Frames timed one by one per method.")] = 100,
    threads: Annotated[int, typer.Option(min=1, max=256, help="torch threads (1: the latency a tracker on this machine sees; more slow a busy 2-core machine many-fold).")] = 1,
    max_survey_move_mm: MaxSurveyMoveMm = None,
    overwrite: Annotated[bool, typer.Option(help="Replace the outputs that exist in --out.")] = False,
):
    """Run every method there is material for on validation configurations training never saw,
    check the criteria, and write acceptance.json and a self-contained report.html. Exit 0 when
    it passes, 1 when a criterion fails, 2 on an error."""
    from calib.acceptance.criteria import DEFAULT_CRITERIA, load_criteria
    from calib.acceptance.report import OUTPUTS, write_report
    from calib.acceptance.run import AcceptanceError, check_request, read_json_input, run_acceptance

    try:
        crit = load_criteria(criteria or DEFAULT_CRITERIA)
        check_request(crit, method=method, model=model, lut=lut, physics=physics, resnet=resnet)
        if diagnosis is not None:
            read_json_input(diagnosis, "pirnet-diagnosis/", "--diagnosis")
        if study is not None:
            read_json_input(study, "pirnet-few-shot/", "--study")
    except AcceptanceError as e:
        raise UserError(str(e)) from None
    if pdf:
        from calib.reports.browser import find_browser

        if find_browser() is None:
            raise UserError("--pdf: no headless browser found (install Debian's chromium, or set CALIB_BROWSER)")
    if out_dir is None:
        from calib.data.dataset import read_dataset
        from calib.learning.finetune import default_model_path

        out_dir = Path("reports") / default_model_path(read_dataset(str(dataset))).stem
    names = [OUTPUTS["acceptance"], OUTPUTS["report"], *([OUTPUTS["pdf"]] if pdf else [])]
    _prepare_outputs(*((out_dir / n, "--out") for n in names), overwrite=overwrite)
    try:
        with _stages("accepting…") as say:
            acc = run_acceptance(dataset, crit, model=model, lut=lut, physics=physics, resnet=resnet, method=method,
                                 latency_frames=latency_frames, threads=threads,
                                 progress=lambda name: say(f"accepting: {name}…"),
                                 command=["calib", *sys.argv[1:]], max_survey_move_m=_mm(max_survey_move_mm))
        for note in acc.notes:
            console.print(f"note: {note}", highlight=False, soft_wrap=True)
        paths = write_report(acc, out_dir, pdf=pdf, study=study, diagnosis=diagnosis, overwrite=overwrite)
    except AcceptanceError as e:
        raise UserError(str(e)) from None
    _print_acceptance(acc.document())
    for p in paths.values():
        console.print(f"wrote {p}", highlight=False, soft_wrap=True)
    if not acc.passed:
        console.print(f"[bold red]{escape(acc.summary_line())}[/]", highlight=False, soft_wrap=True)
        raise typer.Exit(1)
    console.print(f"[bold green]{escape(acc.summary_line())}[/]", highlight=False, soft_wrap=True)


def _print_acceptance(doc: dict) -> None:
    """The criteria with their verdicts, and every method's row (the Table II analogue)."""
    from calib.acceptance.criteria import display

    t = Table(title=f"acceptance of {doc['accepted_label']} ({doc['criteria_name']}): {doc['verdict'].upper()}")
    for col in ("", "criterion", "value", "threshold"):
        t.add_column(col, justify="right" if col in ("value", "threshold") else "left")
    for c in doc["criteria"]:
        t.add_row("[green]✓[/]" if c["pass"] else "[red]✗[/]", c["name"], display(c["value"], c["unit"]),
                  f"{'≤' if c['op'] == '<=' else '≥'} {display(c['threshold'], c['unit'])}")
    out.print(t)
    m = Table(title=f"{doc['n_frames']} validation frames; ground truth: {doc['ground_truth']}")
    for col in ("method", "position error (mm)", "p95 (mm)", "orientation error (°)", "latency median (ms)", "p95 (ms)"):
        m.add_column(col, justify="left" if col == "method" else "right")
    for r in doc["methods"].values():
        pe, oe, lat = r["pos_err_mm"], r["ori_err_deg"], r["latency_ms"]
        m.add_row(r["name"], f"{pe['mean']:.3f} ± {pe['std']:.3f}", f"{pe['p95']:.3f}",
                  f"{oe['mean']:.3f} ± {oe['std']:.3f}", f"{lat['median']:.3f}", f"{lat['p95']:.3f}")
    out.print(m)
    if doc.get("accepted_because"):
        out.print(f"{doc['accepted_label']}: {doc['accepted_because']}", highlight=False, soft_wrap=True)


# ----------------------------------------------------------------------------------------
# the whole workflow in one command

@app.command()
@_user_errors
def demo(
    out_dir: Annotated[Path, typer.Option("--out", help="Folder for the demo's datasets, subset, diagnosis, models, table and report.")] = Path("demo"),
    pretrain: Annotated[bool, typer.Option("--pretrain", help="Pretrain PIRNet afresh (about 2–3 min more) instead of using the project's shipped prior for this bench.")] = False,
    max_time: Annotated[float, typer.Option(min=5.0, max=3600.0, help="Fine-tuning budget in seconds.")] = 90.0,
    fraction: Annotated[float, typer.Option(min=0.05, max=1.0, help="Share of the training configurations the few-shot steps use.")] = 0.2,
    seed: Annotated[int, typer.Option(min=0, help="Seed of the subset, the pretraining and the fine-tuning.")] = 0,
    pdf: Annotated[bool, typer.Option(help="Also print the acceptance report to PDF (headless Chromium).")] = False,
    resume: Annotated[bool, typer.Option(help="Skip the steps whose outputs exist (an interrupted demo continues).")] = False,
    overwrite: Annotated[bool, typer.Option(help="Redo every step, replacing a previous demo's outputs in --out.")] = False,
):
    """The whole calibration workflow on the simulated bench, each step the command you would
    type: collect a training and a validation run, select a few-shot subset, diagnose it,
    pretrain (or use the shipped prior), fine-tune on the diagnosed physics, build a coarse
    LUT, accept. About 1½–2 minutes on 2 cores with the shipped prior; at the end, the verdict and where everything went."""
    import time

    from calib.demo import SHIPPED_PRIOR, existing_outputs, plan_steps

    if resume and overwrite:
        raise UserError("--resume keeps a previous demo's outputs and --overwrite replaces them: give one of them")
    prior = None if pretrain or not SHIPPED_PRIOR.is_file() else SHIPPED_PRIOR
    steps = plan_steps(out_dir, prior=prior, fraction=fraction, finetune_s=max_time, seed=seed, pdf=pdf)
    found = existing_outputs(steps)
    if found and not (resume or overwrite):
        raise UserError(f"--out {out_dir}: a demo is there already ({len(found)} outputs, e.g. {found[0]}); pass "
                        "--resume to continue it or --overwrite to redo it")
    if prior is not None:
        console.print(f"using the shipped prior {prior} (calib demo --pretrain pretrains one instead)", highlight=False,
                      soft_wrap=True)
    t_all, verdict_code = time.perf_counter(), 0
    for i, step in enumerate(steps, 1):
        console.rule(f"step {i}/{len(steps)}: {step.title}")
        console.print(f"$ {step.command_line()}", highlight=False, soft_wrap=True, markup=False)
        if resume and step.done():
            console.print("done already: skipped (--resume)", highlight=False)
            continue
        t0 = time.perf_counter()
        code = _run_step(step.argv + (["--overwrite"] if overwrite else []))
        console.print(f"[dim]{time.perf_counter() - t0:.0f} s[/]", highlight=False)
        if code == 1 and step.argv[0] == "accept":
            verdict_code = 1  # the report says why; the demo itself did its work
        elif code != 0:
            console.print(f"[bold red]error:[/] step {i} ({step.argv[0]}) stopped with exit code {code}; what the "
                          f"earlier steps made is kept: calib demo --out {out_dir} --resume continues", highlight=False,
                          soft_wrap=True)
            raise typer.Exit(code)
    t = Table(title=f"calib demo: {time.perf_counter() - t_all:.0f} s; every artefact under {out_dir}")
    t.add_column("step")
    t.add_column("wrote")
    for step in steps:
        t.add_row(step.argv[0], "\n".join(str(p) for p in step.outputs))
    out.print(t)
    _print_demo_verdict(steps[-1].outputs[0])
    raise typer.Exit(verdict_code)


def _run_step(argv: list[str]) -> int:
    """Run one ``calib`` command in this process, as typed; its exit code."""
    try:
        rv = app(argv, standalone_mode=False, prog_name="calib")
    except typer.Exit as e:
        return int(e.exit_code)
    except typer.Abort:
        return 130
    except typer.TyperException as e:  # a usage error: shown as the command line would show it
        if hasattr(e, "show"):
            e.show()
        return int(getattr(e, "exit_code", 2))
    return int(rv or 0)


def _print_demo_verdict(acceptance_json: Path) -> None:
    import json

    from calib.acceptance.criteria import display

    if not acceptance_json.is_file():
        return
    doc = json.loads(acceptance_json.read_text())
    ok = doc.get("verdict") == "pass"
    out.print(f"[bold {'green' if ok else 'red'}]acceptance: {doc['verdict'].upper()}[/] ({doc['accepted_label']}); "
              f"report: {acceptance_json.parent / 'report.html'}", highlight=False, soft_wrap=True)
    for c in doc["criteria"]:
        out.print(f"  {'[green]✓[/]' if c['pass'] else '[red]✗[/]'} {c['name']}: {display(c['value'], c['unit'])} "
                  f"({'≤' if c['op'] == '<=' else '≥'} {display(c['threshold'], c['unit'])})", highlight=False,
                  soft_wrap=True)


register_app = typer.Typer(help="The bench's registrations: measure them, check them, write them to the bench file.",
                           no_args_is_help=True)
app.add_typer(register_app, name="register")

_REG_BENCH = Annotated[Path, typer.Option(help="Bench config (TOML) whose registration is measured.")]
_REG_OUT = Annotated[Path | None, typer.Option("--out", help="The new bench file to write (TOML: the bench file with the new registration, comments and layout kept).")]
_REG_IN_PLACE = Annotated[bool, typer.Option("--in-place", help="Replace --bench itself, after a backup beside it (<file>.bak-<UTC time>).")]
_REG_OVERWRITE = Annotated[bool, typer.Option(help="Replace an existing --out.")]
_REG_MAX_RMS = Annotated[float, typer.Option("--max-rms-mm", min=0.001, max=20.0, help="Refuse a fit whose RMS residual is over this (mm).")]


def _register_outputs(bench: Path, out_path: Path | None, in_place: bool, overwrite: bool) -> None:
    """--out or --in-place, checked before any device is touched."""
    if in_place and out_path is not None:
        raise UserError("give --out NEW.toml or --in-place, not both")
    if not in_place and out_path is None:
        raise UserError("give --out NEW.toml (a new bench file) or --in-place (replace --bench after a backup)")
    if not bench.is_file():
        raise UserError(f"--bench {bench}: no such file")
    if out_path is not None:
        if out_path.exists() and out_path.resolve() == bench.resolve():
            raise UserError(f"--out {out_path} is --bench itself: use --in-place (it keeps a backup)")
        _prepare_outputs((out_path, "--out"), overwrite=overwrite)
    elif not os.access(bench, os.W_OK) or not os.access(bench.parent, os.W_OK):
        raise UserError(f"--in-place: {bench} (or its folder) cannot be written")


def _fiducials(cfg, path: Path | None):
    from calib.config.loader import load_toml
    from calib.config.registrations import parse_fiducials

    if path is not None:
        t = load_toml(path)
        t.unknown({"fiducials"})
        return parse_fiducials(t.table("fiducials"))
    if cfg.fiducials is None:
        raise UserError(f"{cfg.path}: no [fiducials] table: list the array's fiducials there (names, points_m in "
                        "the array frame), or give --fiducials FILE.toml")
    return cfg.fiducials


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
    from calib.register.run import register_robot_array as run

    _register_outputs(bench, out_path, in_place, overwrite)
    cfg = load_bench(bench)
    fid = _fiducials(cfg, fiducials)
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
    poses: Annotated[int, typer.Option(min=4, max=200, help="Poses of --method hand-eye.")] = 15,
    max_tilt_deg: Annotated[float, typer.Option(min=5.0, max=80.0, help="Largest tool tilt of --method hand-eye (deg; within the envelope's).")] = 30.0,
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
    from calib.register.run import register_hand_eye, register_tracker_probe

    if method not in (None, "probe", "hand-eye"):
        raise UserError(f"--method {method}: expected probe or hand-eye")
    _register_outputs(bench, out_path, in_place, overwrite)
    cfg = load_bench(bench)
    method = method or ("probe" if cfg.tracker_probe_id else "hand-eye")
    say = lambda m: console.print(m, highlight=False, soft_wrap=True)  # noqa: E731
    if method == "probe":
        fid = _fiducials(cfg, fiducials)
        console.print(f"bench {cfg.name} ({cfg.kind}): pointer {cfg.tracker_probe_id!r} on {len(fid)} fiducials "
                      f"from {fid.source}", highlight=False)
        outcomes, notes = register_tracker_probe(cfg, fid, max_rms_m=max_rms_mm * 1e-3, samples=samples,
                                                 ask=_ask, say=say)
    else:
        if fiducials is not None:
            raise UserError("--fiducials is for --method probe; hand-eye uses no fiducials")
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
    from calib.register.from_diagnosis import from_diagnosis

    if not physics.is_file():
        raise UserError(f"{physics}: no such file")
    _register_outputs(bench, out_path, in_place, overwrite)
    cfg = load_bench(bench)
    outcomes, notes = from_diagnosis(cfg, physics, bench=str(bench))
    _write_registration(cfg, outcomes, notes, out_path, in_place, overwrite)


def _short_helps(typer_app: typer.Typer) -> None:
    """The command list shows each command's first sentence, on one line of its own; ``calib
    COMMAND -h`` shows the whole docstring."""
    import re

    for info in typer_app.registered_commands:
        doc = info.callback.__doc__ if info.callback is not None else None
        if info.short_help is None and doc:
            text = " ".join(doc.split("\n\n")[0].split())
            m = re.match(r"(.+?[.!?])(\s|$)", text)
            info.short_help = m.group(1) if m else text
    for group in typer_app.registered_groups:
        _short_helps(group.typer_instance)


_short_helps(app)


def main() -> None:  # pragma: no cover - console entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
