"""``calib localize``: every configuration of a dataset localized by one method."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from calib.cli.common import (
    AllowIncomplete,
    MaxSurveyMoveMm,
    _emit,
    _mm,
    _prepare_outputs,
    _reasons,
    _stages,
    _user_errors,
    _whole_runs,
    console,
    out,
)
from calib.result_tables import print_summary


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
    allow_incomplete: AllowIncomplete = False,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing --out or --json file.")] = False,
):
    """Localize every configuration and print its errors against the ground truth."""
    from calib.data.dataset import read_dataset
    from calib.data.files import is_stdout
    from calib.localize import build_method, check_request, write_poses
    from calib.localize import localize as run
    from pirnet import lm

    method = check_request(method, physics=physics, poses=out_path, lut_inverse=lut_inverse,
                           fits_background_or_scale=estimate_background or estimate_scale)
    _whole_runs(dataset, allow=allow_incomplete)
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
    print_summary(console if is_stdout(json_path) else out, summary)
    if out_path:
        write_poses(str(out_path), loc, overwrite=overwrite)
        console.print(f"wrote {out_path}")
    _emit(json_path, summary, overwrite=overwrite)
    if loc.untrusted:
        fl = summary["flagged"]
        console.print(f"[bold red]error:[/] {fl['count']} of {summary['n']} frames cannot be trusted "
                      f"({_reasons(fl['reasons'])}): this run is not a localization result", highlight=False)
        raise typer.Exit(1)
