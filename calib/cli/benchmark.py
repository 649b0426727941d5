"""``calib benchmark``: speed and accuracy benchmarks, one JSON line each."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from calib.cli.common import (
    MaxSurveyMoveMm,
    _emit,
    _mm,
    _prepare_outputs,
    _stages,
    _the_dataset,
    _user_errors,
    console,
)

benchmark_app = typer.Typer(help="Speed and accuracy benchmarks (print one JSON line).",
                            no_args_is_help=True)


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


@benchmark_app.command("models")
@_user_errors
def benchmark_models_cmd(
    data: Annotated[Path, typer.Argument(help="A dataset (HDF5, pirnet-calib/1) whose burst means are localized.")],
    physics: Annotated[Path | None, typer.Option(help="physics.json from calib diagnose: also the physics LM and the loop on it.")] = None,
    single: Annotated[int, typer.Option(min=1, max=100000, help="Frames timed one by one, cold and warm-started.")] = 60,
    json_path: Annotated[Path | None, typer.Option("--json", help="Also write the result here (- is standard output, instead of the JSON line).")] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing --json file.")] = False,
):
    """LM per frame on each forward model in one run: the dipole, the diagnosed physics and
    PIRNet-in-the-Loop (a test network whose ΔB is 3 % of the field) — batched, single frame
    cold and warm-started — with the loop's fused inference against the eager network (the
    reference) and against a linearisation at every pass; ratios, since the machine is shared."""
    from calib.studies.lm_benchmark import benchmark_models

    _prepare_outputs((json_path, "--json"), overwrite=overwrite)
    with _stages("benchmarking LM on each forward model…"):
        res = benchmark_models(str(data), None if physics is None else str(physics), n_single=single)
    for name, row in res["methods"].items():
        console.print(f"{name:18s} batched {row['batched_ms_per_frame']:8.3f} ms/frame, cold {row['single_cold_ms']:8.3f} ms, "
                      f"warm {row['single_warm_ms']:8.3f} ms", highlight=False)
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
    shards: Annotated[int, typer.Option(min=1, max=561, help="Shards of the paper grid timed per executor.")] = 4,
    ray: Annotated[bool, typer.Option(help="Also time the Ray executor (needs Ray: pip install -e '.\\[cluster]').")] = False,
):
    """PIRNet-LUT: build throughput (in-process, in one worker process per core; --ray: on a local Ray too), the paper grid's extrapolated build time,
    load time of a paper-size table, query cost per frame against the dipole LM, direct vs
    inverse lookup accuracy (docs/lut.md)."""
    import torch

    from calib.lut.executors import import_ray
    from calib.studies.lut_benchmark import benchmark_lut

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
    dataset: Annotated[Path | None, typer.Argument(metavar="DATASET", help="Held-out dataset: the configurations a model, table, physics or ResNet was trained or fitted on are left out, as calib accept leaves them out (and said).")] = None,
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

    from calib.accept.paradigms import benchmark_paradigms as bench

    data = _the_dataset(dataset, data, "benchmark paradigms")
    _prepare_outputs((json_path, "--json"), overwrite=overwrite)
    torch.set_num_threads(threads)
    with _stages("benchmarking…") as say:
        res = bench(data, model=model, lut=lut, physics=physics, resnet=resnet, latency_frames=latency_frames,
                    progress=lambda name: say(f"benchmarking {name}…"), max_survey_move_m=_mm(max_survey_move_mm))
    for note in res["notes"]:
        console.print(f"note: {note}", highlight=False, soft_wrap=True)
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
    track length and Fréchet distance of a withdrawal. About 5–7 minutes on 2 cores (the
    realtime replays run at their streams' pace; 5 min measured with the defaults)."""
    from calib.data.files import require_material
    from calib.studies.tracking_benchmark import FIGURE_STREAMS, benchmark_tracking, figure_path, tracking_figures

    require_material(model=model, lut=lut, physics=physics)  # the inputs before the outputs and the work
    _prepare_outputs((json_path, "--json"), overwrite=overwrite)
    if figures is not None:
        for stream in FIGURE_STREAMS:
            _prepare_outputs((figure_path(figures, stream), "--figures"), overwrite=overwrite)
    console.print("benchmarking the tracking: about 5–7 minutes on 2 cores (the realtime replays run at their "
                  "streams' pace)", highlight=False)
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


@benchmark_app.command("view")
@_user_errors
def benchmark_view_cmd(
    json_path: Annotated[Path | None, typer.Option("--json", help="Also write the result here (- is standard output, instead of the JSON line).")] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing --json file.")] = False,
    duration: Annotated[float, typer.Option(min=1.0, max=600.0, help="Length of the simulated stream, s (at 200 Hz).")] = 30.0,
    repeats: Annotated[int, typer.Option(min=1, max=100, help="Runs of each of the three ways, interleaved (the median is kept).")] = 5,
    slow_read: Annotated[float, typer.Option(min=0.01, max=10.0, help="The slow page reads one message every this many seconds.")] = 0.25,
):
    """The bench loop's rate (calib track over a stream, full speed) with no view, with the
    view and no page, and with a slow page connected; the ratios say whether watching slows
    the bench (1.0: not at all)."""
    from calib.studies.view_benchmark import benchmark_view

    _prepare_outputs((json_path, "--json"), overwrite=overwrite)
    with _stages("benchmarking the view…") as say:
        res = benchmark_view(duration_s=duration, repeats=repeats, slow_read_s=slow_read, progress=say)
    t = Table(title=f"the bench loop's rate, {res['frames']} frames at full speed (median of {res['repeats']})")
    t.add_column("")
    t.add_column("frames/s", justify="right")
    t.add_column("ratio", justify="right")
    for mode, v in res["rate_hz"].items():
        t.add_row(mode.replace("_", " "), f"{v:.0f}", f"{res['ratio'].get(mode, 1.0):.3f}")
    console.print(t)
    _json_line(res, json_path, overwrite)
