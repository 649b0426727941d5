"""``calib demo``: the whole workflow on the simulated bench, each step the command you would type."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from calib.cli.common import (
    _user_errors,
    console,
    out,
)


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

    from calib.demo import demo_steps

    steps, prior = demo_steps(out_dir, pretrain=pretrain, resume=resume, overwrite=overwrite, fraction=fraction,
                              finetune_s=max_time, seed=seed, pdf=pdf)
    if prior is not None:
        console.print(f"using the shipped prior {prior} (calib demo --pretrain pretrains one instead)", highlight=False,
                      soft_wrap=True)
    t_all = time.perf_counter()
    verdict_code = _run_steps(steps, out_dir, resume=resume, overwrite=overwrite)
    t = Table(title=f"calib demo: {time.perf_counter() - t_all:.0f} s; every artefact under {out_dir}")
    t.add_column("step")
    t.add_column("wrote")
    for step in steps:
        t.add_row(step.argv[0], "\n".join(str(p) for p in step.outputs))
    out.print(t)
    _print_demo_verdict(steps[-1].outputs[0])
    raise typer.Exit(verdict_code)


def _run_steps(steps, out_dir: Path, *, resume: bool, overwrite: bool) -> int:
    """Each step as typed, said and timed; 1 when the acceptance failed (the report says why:
    the demo itself did its work), 0 otherwise. A step that fails stops the demo with its code."""
    import shlex
    import time

    verdict_code, redo, made = 0, False, False
    for i, step in enumerate(steps, 1):
        console.rule(f"step {i}/{len(steps)}: {step.title}")
        argv = step.to_run(resume=resume, overwrite=overwrite, redo=redo)
        console.print(f"$ calib {shlex.join(argv if argv is not None else step.argv)}", highlight=False,
                      soft_wrap=True, markup=False)
        if argv is None:
            console.print("done already: skipped (--resume)", highlight=False)
            made = True
            continue
        t0 = time.perf_counter()
        code, redo = _run_step(argv), True
        console.print(f"[dim]{time.perf_counter() - t0:.0f} s[/]", highlight=False)
        if code == 1 and step.argv[0] == "accept":
            verdict_code = 1
        elif code != 0:
            kept = (f"what the earlier steps made is kept: calib demo --out {shlex.quote(str(out_dir))} --resume "
                    "continues") if made or code == 130 else "nothing was made"
            console.print(f"[bold red]error:[/] step {i} ({step.argv[0]}) stopped with exit code {code}; {kept}",
                          highlight=False, soft_wrap=True)
            raise typer.Exit(code)
        made = True
    return verdict_code


def _run_step(argv: list[str]) -> int:
    """Run one ``calib`` command in this process, as typed; its exit code."""
    from calib.cli import app  # the command line this command is part of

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

    from calib.accept.criteria import display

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
