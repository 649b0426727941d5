"""``calib accept``: the acceptance report a reviewer signs."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from calib.cli.common import (
    AllowIncomplete,
    MaxSurveyMoveMm,
    _mm,
    _prepare_outputs,
    _stages,
    _user_errors,
    _whole_runs,
    console,
    out,
)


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
    allow_incomplete: AllowIncomplete = False,
    overwrite: Annotated[bool, typer.Option(help="Replace the outputs that exist in --out.")] = False,
):
    """Run every method there is material for on validation configurations training never saw,
    check the criteria, and write acceptance.json and a self-contained report.html. Exit 0 when
    it passes, 1 when a criterion fails, 2 on an error."""
    from calib.accept.report import report_paths, write_report
    from calib.accept.run import check_inputs, default_report_dir, run_acceptance

    crit = check_inputs(criteria, method=method, dataset=dataset, model=model, lut=lut, physics=physics,
                        resnet=resnet, diagnosis=diagnosis, study=study, pdf=pdf)
    _whole_runs(dataset, allow=allow_incomplete)
    if out_dir is None:
        out_dir = default_report_dir(dataset)
    _prepare_outputs(*((p, "--out") for p in report_paths(out_dir, pdf=pdf)), overwrite=overwrite)
    with _stages("accepting…") as say:
        acc = run_acceptance(dataset, crit, model=model, lut=lut, physics=physics, resnet=resnet, method=method,
                             latency_frames=latency_frames, threads=threads,
                             progress=lambda name: say(f"accepting: {name}…"),
                             command=["calib", *sys.argv[1:]], max_survey_move_m=_mm(max_survey_move_mm))
    for note in acc.notes:
        console.print(f"note: {note}", highlight=False, soft_wrap=True)
    paths = write_report(acc, out_dir, pdf=pdf, study=study, diagnosis=diagnosis, overwrite=overwrite)
    _print_acceptance(acc.document())
    for p in paths.values():
        console.print(f"wrote {p}", highlight=False, soft_wrap=True)
    console.print(f"[bold {'green' if acc.passed else 'red'}]{escape(acc.summary_line())}[/]", highlight=False,
                  soft_wrap=True)
    if not acc.passed:
        raise typer.Exit(1)


def _print_acceptance(doc: dict) -> None:
    """The criteria with their verdicts, and every method's row (the Table II analogue)."""
    from calib.accept.criteria import display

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
