"""The ``calib`` command line: thin commands. Each parses its options, checks its output
paths before the work starts, calls its workflow (in ``calib/``: the data, the bench, the
simulation, the diagnosis, the learning, the studies) and prints what came of it.

Errors that a user can fix (a malformed dataset, a bad procedure file, a refused plan) end
the command with exit code 2 and one line on stderr that says what is wrong; nothing below
prints a traceback for them.

This module builds :data:`app` from the command groups beside it, in the order ``calib
--help`` lists them; what they share is in :mod:`calib.cli.common`.
"""

from __future__ import annotations

import re
from typing import Annotated

import typer
from rich.markup import escape

from calib.cli import accept, bench, benchmark, data, demo, diagnose, learning, localize, register, study, track, view
from calib.cli.common import CheckedGroup, console

app = typer.Typer(
    help="Magnetic capsule tracking calibration: simulate, collect, localize, diagnose, fine-tune.",
    no_args_is_help=True,
    cls=CheckedGroup,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _version(value: bool) -> None:
    if value:
        from calib.provenance import package_version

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

    from calib.interrupts import deliver_swallowed_interrupts

    warnings.showwarning = _show_warning
    deliver_swallowed_interrupts()  # a Ctrl-C a C callback swallowed is not lost



app.command()(bench.simulate)
app.command()(data.validate)
app.command("import")(data.import_cmd)
app.command("export")(data.export_cmd)
app.command()(localize.localize)
app.command()(bench.collect)
app.command()(diagnose.diagnose)
app.command("lut")(learning.lut_cmd)
app.command()(learning.pretrain)
app.command("select")(data.select_cmd)
app.command()(learning.finetune)
app.command("train-resnet")(learning.train_resnet_cmd)
app.command()(track.track)
app.command()(view.view)
app.command()(accept.accept)
app.command()(demo.demo)
app.add_typer(benchmark.benchmark_app, name="benchmark")
app.add_typer(bench.bench_app, name="bench")
app.add_typer(study.study_app, name="study")
app.add_typer(register.register_app, name="register")


def _short_helps(typer_app: typer.Typer) -> None:
    """The command list shows each command's first sentence, on one line of its own; ``calib
    COMMAND -h`` shows the whole docstring."""
    for info in typer_app.registered_commands:
        doc = info.callback.__doc__ if info.callback is not None else None
        if info.short_help is None and doc:
            text = " ".join(doc.split("\n\n")[0].split())
            m = re.match(r"(.+?[.!?])(\s|$)", text)
            info.short_help = m.group(1) if m else text
    for group in typer_app.registered_groups:
        _short_helps(group.typer_instance)


_short_helps(app)
