"""What every command shares: the consoles, the error handling, the option types, the progress
displays and the output checks."""

from __future__ import annotations

import contextlib
import functools
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from typer.core import TyperGroup

from calib.errors import CalibError, UserError

console = Console(stderr=True)  # progress, notes, what was written, errors
out = Console()  # the results: tables, verdicts


def _user_errors(fn):
    """Run a command in its :func:`~calib.data.files.command_scope` (the outputs it checks are
    locked until it ends) and turn the errors a user can fix (:class:`calib.errors.CalibError`,
    and the checkpoint and grid errors of ``pirnet``, which cannot derive from it) into one
    line on stderr and their exit code (2); Ctrl-C into one line saying what was kept, exit 130."""

    @functools.wraps(fn)
    def wrapper(*a, **kw):
        from calib.data.ownership import command_scope, take_back_folders

        with command_scope(_command_name(fn), note=_say_note) as scope:
            try:
                return fn(*a, **kw)
            except typer.Exit:  # the command's own exit code: nothing to translate (and no torch import)
                raise
            except Exception as e:
                if not isinstance(e, _fixable()):
                    raise
                take_back_folders(scope)  # its locks released first
                console.print(f"[bold red]error:[/] {escape(str(e))}", highlight=False, soft_wrap=True)
                raise typer.Exit(getattr(e, "exit_code", 2)) from None
            except KeyboardInterrupt:
                take_back_folders(scope)  # its locks released first
                kept = ", ".join(scope.published)
                console.print(f"interrupted (Ctrl-C): {'kept ' + kept if kept else 'nothing written'} "
                              "(every output is published whole or not at all)", highlight=False, soft_wrap=True)
                raise typer.Exit(130) from None

    return wrapper


def _fixable() -> tuple[type, ...]:
    """The errors a user can fix (imported when one is met: pirnet's import torch, which
    takes a second, is not made before the command runs, so a Ctrl-C then is the command's)."""
    from pirnet.network import GridError
    from pirnet.pirnet_model import CheckpointError

    return (CalibError, CheckpointError, GridError)


_invoked: list[str] = []  # the command line's command, as typed (set by CheckedGroup)


def _command_name(fn) -> str:
    """The running command as ``calib NAME`` (for the lock an output carries), as typed."""
    return " ".join(["calib", *_invoked]) if _invoked else f"calib {fn.__name__}"


def _say_note(text: str) -> None:
    console.print(f"note: {escape(text)}", highlight=False, soft_wrap=True)


MACHINE_INT = 2**63 - 1


class CheckedGroup(TyperGroup):
    """The root group: checks the numbers the command about to run was given
    (:func:`_check_numbers`) before its options are parsed, says a usage error (a missing
    option, a value out of its range, an unknown command) in one line, exit 2, as every
    other error, and ends a Ctrl-C that comes before the command runs with one line and
    130, as the command would."""

    def make_context(self, *a, **kw):
        try:  # parsing the root's options (typer would end a Ctrl-C here with 130 and no word)
            return super().make_context(*a, **kw)
        except KeyboardInterrupt:
            _interrupted_before_the_command()

    def invoke(self, ctx):
        from typer._click.exceptions import NoArgsIsHelpError, UsageError

        try:
            _check_numbers(ctx, [*ctx._protected_args, *ctx.args])
            return super().invoke(ctx)
        except KeyboardInterrupt:  # before the command's own handling began (_user_errors)
            _interrupted_before_the_command()
        except UsageError as e:
            if isinstance(e, NoArgsIsHelpError):  # a group given no command: its help
                raise
            where = e.ctx.command_path if e.ctx is not None else ctx.command_path
            console.print(f"[bold red]error:[/] {escape(e.format_message())} ({escape(where)} -h for help)",
                          highlight=False, soft_wrap=True)
            raise typer.Exit(e.exit_code) from None


def _interrupted_before_the_command() -> None:
    console.print("interrupted (Ctrl-C): nothing done", highlight=False)
    raise typer.Exit(130) from None


def _check_numbers(ctx, args: list[str]) -> None:
    """Every number option of the command about to run, checked as typed, before anything
    parses it: NaN and infinity are refused, and so is an integer beyond a machine integer —
    one line naming the option, exit 2 (a range check would say "should be ≤ 1" of NaN, and a
    huge seed would fail deep in the work)."""
    cmd = ctx.command
    _invoked.clear()
    while hasattr(cmd, "get_command") and args:
        cmd = cmd.get_command(ctx, args[0])
        _invoked.append(args[0])
        args = args[1:]
        if cmd is None:
            return
    by_opt = {o: p for p in getattr(cmd, "params", []) if p.param_type_name == "option" for o in p.opts}
    for i, tok in enumerate(args):
        if tok == "--":
            break
        name, eq, value = tok.partition("=")
        p = by_opt.get(name)
        if p is None or getattr(p, "is_flag", False):
            continue
        if not eq:
            if i + 1 >= len(args):
                continue
            value = args[i + 1]
        problem = _number_problem(_number_kinds(p), value)
        if problem:
            console.print(f"[bold red]error:[/] {name} {escape(value)}: {problem}", highlight=False, soft_wrap=True)
            raise typer.Exit(2)


def _number_problem(kinds: set, value: str) -> str | None:
    """What is wrong with a number as typed (None: nothing; one that does not parse is left
    to the option's own check)."""
    import math

    try:
        if float in kinds and not math.isfinite(float(value)):
            return "not a finite number"
        if float not in kinds and int in kinds and abs(int(value)) > MACHINE_INT:
            return f"beyond a machine integer (at most {MACHINE_INT})"
    except ValueError:
        pass
    return None


def _number_kinds(p) -> set:
    import typing

    ann = getattr(getattr(p, "type_descriptor", None), "annotation", None)
    types = [a for a in typing.get_args(ann) if a is not type(None)] or [ann]
    return {t for t in types if t in (int, float)}


#: the re-survey tolerance of a model, table or physics used on another survey of its array
MaxSurveyMoveMm = Annotated[float | None, typer.Option(
    min=0.0, max=1000.0, help="How far (mm) a sensor of a re-surveyed array may have moved from the survey a "
    "model, table or physics was fitted on (default: a quarter of the smallest sensor spacing; docs/pirnet.md, "
    "'One array, several surveys').")]


#: a step that reads a run: use one stopped before its end
AllowIncomplete = Annotated[bool, typer.Option(
    "--allow-incomplete", help="Use a run stopped before its end (calib validate says 'incomplete k/N'); every "
    "output then says it was built on an incomplete run.")]


def _whole_runs(*paths, allow: bool = False) -> None:
    """Refuse a run stopped before its end unless ``allow``; then warn (every output of the
    command carries the note: :func:`calib.data.completeness.require_all_complete`)."""
    from calib.data.completeness import require_all_complete

    for note in require_all_complete(paths, allow_incomplete=allow):
        console.print(f"[yellow]warning:[/] {escape(note)}", highlight=False, soft_wrap=True)


def _mm(value: float | None) -> float | None:
    """An option in mm, in metres (None stays None)."""
    return None if value is None else value * 1e-3


def _positive_fraction(value: float | None, option: str = "--fraction") -> None:
    """Fractions are in (0, 1]: the range declared on the option closes at 0, this opens it."""
    if value is not None and not value > 0.0:
        raise UserError(f"{option} must be greater than 0 (a share of the configurations, 0 < F ≤ 1), got {value:g}")


def _check_envelope(cfg, plan, plan_path) -> None:
    """The whole plan and the bench's park pose against the bench's safety envelope, as
    ``calib collect`` checks them (:func:`calib.bench.collect.plan_targets`), in one line
    naming the plan or the bench file when refused."""
    from calib.bench.collect import plan_targets
    from calib.bench.devices.robot.envelope import EnvelopeError, ParkPoseError

    try:
        plan_targets(cfg, plan)
    except ParkPoseError as e:
        raise UserError(str(e)) from None
    except EnvelopeError as e:
        raise UserError(f"{plan_path}: {e}") from None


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
    from calib.data.files import prepare_outputs

    for folder in prepare_outputs(outputs, overwrite=overwrite):  # taken back if the command fails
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


def _reasons(counts: dict) -> str:
    """Why frames cannot be trusted, as ``reason: count, …`` (a run's flagged frames)."""
    return ", ".join(f"{k}: {n}" for k, n in counts.items())


def progress_bar() -> Progress:
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeRemainingColumn(), console=console, transient=False)
