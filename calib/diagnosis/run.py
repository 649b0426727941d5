"""`calib diagnose`: a dataset (or the few configurations of a subset) in, the diagnosis'
files out; and the self-test, whose table goes to ``self-test.json``.

Every output is checked before any work (:func:`check_output_folder`): a ``--out`` that is a
file is refused, and so is any output that already exists in the folder unless ``overwrite``;
a missing folder is made only once the inputs have been read and checked, and the caller is
told (``made_folder``). The files are written atomically (:mod:`calib.data.files`)."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

from calib.data.dataset import read_dataset
from calib.data.files import OutputError, check_folder_output, write_json
from calib.data.subsets import check_subset_matches, read_subset
from calib.diagnosis.document import add_provenance
from calib.diagnosis.engine import DiagnosisResult, diagnose
from calib.diagnosis.files import OUTPUT_FILES, write_outputs
from calib.diagnosis.selftest import run_self_test
from calib.errors import CalibError, UserError

#: what ``calib diagnose --self-test`` writes into ``--out``
SELF_TEST_FILES = ("self-test.json",)
#: the fewest configurations a held-out fold has (every configuration is held out once; a
#: fold of one is one pose, whose fit-and-score says nothing about the others of its fold)
MIN_PER_FOLD = 2
MIN_FOLDS = 2


class DiagnoseError(CalibError, ValueError):
    """An option of ``calib diagnose`` that does not fit the data (one line)."""


def output_folder(path: str | os.PathLike, option: str = "--out") -> Path:
    """The folder the outputs will go to, checked before any work: refused (one line) where a
    file has its name or where a file stands in its path. It is made only when there is
    something to write (:func:`make_folder`)."""
    return check_folder_output(path, f"{option} {path}")


def check_output_folder(path: str | os.PathLike, names: tuple[str, ...] = OUTPUT_FILES, *,
                        overwrite: bool = False, option: str = "--out") -> Path:
    """:func:`output_folder`, and, without ``overwrite``, refuse (one line naming them) the
    files of ``names`` that already exist in it."""
    p = output_folder(path, option)
    there = [n for n in names if (p / n).exists()]
    if there and not overwrite:
        if len(there) == 1:
            raise OutputError(f"{option} {path}: {there[0]} exists; pass --overwrite to replace it")
        raise OutputError(f"{option} {path}: {', '.join(there)} exist; pass --overwrite to replace them")
    for n in there:
        if (p / n).is_dir():
            raise OutputError(f"{option} {path}: {n} is a folder, not a file")
    return p


def make_folder(path: Path, made_folder: Callable[[Path], None] | None = None) -> None:
    """Make the output folder where it does not exist, and say so through ``made_folder``."""
    if not path.is_dir():
        path.mkdir(parents=True, exist_ok=True)
        if made_folder:
            made_folder(path)


def max_folds(n_configs: int) -> int:
    """The most folds ``n_configs`` configurations make with :data:`MIN_PER_FOLD` in each."""
    return n_configs // MIN_PER_FOLD


def check_folds(folds: int, n_configs: int, where: str, option: str = "--folds") -> None:
    """Refuse (one line naming the option and the configurations there are) more folds than
    ``n_configs`` configurations fill with :data:`MIN_PER_FOLD` each, or fewer than
    :data:`MIN_FOLDS`. ``where``: what the configurations are ("the 27 configurations of run.h5")."""
    most = max_folds(n_configs)
    rule = f"each held-out fold needs at least {MIN_PER_FOLD} configurations"
    if folds < MIN_FOLDS:
        raise DiagnoseError(f"{option} {folds}: cross-validation needs at least {MIN_FOLDS} folds")
    if most < MIN_FOLDS:
        raise DiagnoseError(f"{option} {folds}: {where} are too few to cross-validate ({rule}, and "
                            f"{MIN_FOLDS} folds need {MIN_FOLDS * MIN_PER_FOLD})")
    if folds > most:
        give = f"{MIN_FOLDS}" if most == MIN_FOLDS else f"{MIN_FOLDS}…{most}"
        raise DiagnoseError(f"{option} {folds}: {where} make at most {most} folds ({rule}); give {option} {give}")


def check_request(datasets, *, self_test: bool, folds: int | None, subset, quick: bool = False) -> None:
    """``calib diagnose``'s options against each other, before anything is read: the
    self-test's own data or DATASETs; several runs are the folds, of one run each; --quick
    only with --self-test."""
    if quick and not self_test:
        raise UserError("--quick makes --self-test's cases fewer and smaller; a DATASET is diagnosed in full: "
                        "drop --quick, or add --self-test")
    if self_test:
        if datasets:
            raise UserError("--self-test diagnoses simulated data of its own; give no DATASET with it")
        if folds is not None:
            raise UserError("--folds is not an option of --self-test (each case uses the diagnosis' 3 folds)")
        return
    if not datasets:
        raise UserError("give a DATASET to diagnose (or --self-test)")
    if len(datasets) > 1:
        if subset is not None:
            raise UserError("--subset names the configurations of one run; give one DATASET with it")
        if folds is not None:
            raise UserError(f"--folds {folds}: with {len(datasets)} DATASETs the folds are the runs (each run "
                            "withheld once); drop --folds, or give one DATASET")


def default_out_dir(datasets, *, self_test: bool) -> Path:
    """The workflow's folder for a diagnosis' reports: reports/<first dataset's name>/diagnosis
    (reports/self-test/diagnosis for the self-test)."""
    return Path("reports") / ("self-test" if self_test or not datasets else Path(datasets[0]).stem) / "diagnosis"


def diagnose_dataset(dataset: str | os.PathLike, out_dir: str | os.PathLike, *, folds: int = 3, seed: int = 0,
                     subset: str | os.PathLike | None = None, tracker_sigma_m: float | None = None,
                     bench: str | os.PathLike | None = None, log: Callable[[str], None] | None = None,
                     progress: Callable[[str], None] | None = None, overwrite: bool = False,
                     made_folder: Callable[[Path], None] | None = None
                     ) -> tuple[DiagnosisResult, dict[str, Path]]:
    """Diagnose ``dataset`` (only the configurations of ``subset``, a file from ``calib
    select``, when given) and write diagnosis.json, physics.json and report.html into
    ``out_dir``; returns the result and the paths written. The outputs, the dataset, the
    subset, the folds and the bench are checked before the work starts."""
    out = check_output_folder(out_dir, overwrite=overwrite)
    ds = read_dataset(str(dataset))
    where = f"the {ds.n_configs} configurations of {dataset}"
    if subset is not None:
        sub = read_subset(subset)
        check_subset_matches(sub, dataset, ds.n_configs, where=str(subset))
        ds = ds.take(sub.configs)
        where = f"the {ds.n_configs} configurations of {subset}"
    check_folds(folds, ds.n_configs, where)
    tracker = tracker_error(tracker_sigma_m, bench)
    make_folder(out, made_folder)
    if subset is not None and log:
        log(f"diagnosing the {ds.n_configs} configurations of {subset}")
    res = diagnose(ds, folds=folds, seed=seed, progress=progress, **tracker)
    add_provenance(res.report, subset=subset, bench=bench)  # the files that shaped it
    return res, write_outputs(res, out, overwrite=overwrite)


def tracker_error(sigma_m: float | None, bench: str | os.PathLike | None) -> dict:
    """The tracker's error as :func:`calib.diagnosis.engine.diagnose` takes it: the option's
    value, else the bench file's ``[tracker] sigma_m``, else nothing (the diagnosis uses the
    file's pose_std or estimates it)."""
    if sigma_m is not None:
        return {"tracker_sigma_m": float(sigma_m), "tracker_source": "option"}
    if bench is not None:
        from calib.config.bench import load_bench
        from calib.config.loader import ProcedureError

        cfg = load_bench(bench)
        if cfg.tracker_sigma_m is None:
            raise ProcedureError(f"{bench}: tracker.sigma_m: missing (the tracker's position error per axis, m)")
        return {"tracker_sigma_m": cfg.tracker_sigma_m, "tracker_source": "bench"}
    return {}


def diagnose_runs(datasets: list[str | os.PathLike], out_dir: str | os.PathLike, *, seed: int = 0,
                  progress: Callable[[str], None] | None = None, overwrite: bool = False,
                  made_folder: Callable[[Path], None] | None = None,
                  **prepare_kw) -> tuple[DiagnosisResult, dict[str, Path]]:
    """Diagnose several runs of one bench jointly (:func:`calib.diagnosis.runs.diagnose_jointly`:
    shared physics, each run on its own survey, validated by leaving one run out) and write
    diagnosis.json (with the per-run table), physics.json (refitted on every run) and
    report.html into ``out_dir``. ``prepare_kw`` goes to each run's preparation (the floor)."""
    from calib.diagnosis.runs import check_same_hardware, diagnose_jointly

    out = check_output_folder(out_dir, overwrite=overwrite)
    runs = [read_dataset(str(p)) for p in datasets]
    check_same_hardware(runs)
    make_folder(out, made_folder)
    res = diagnose_jointly(runs, seed=seed, progress=progress, **prepare_kw)
    return res, write_outputs(res, out, overwrite=overwrite)


def self_test(out_dir: str | os.PathLike, *, quick: bool = False, progress=None, overwrite: bool = False,
              made_folder: Callable[[Path], None] | None = None) -> tuple[list[dict], Path]:
    """Run the diagnosis' self-test (:func:`calib.diagnosis.selftest.run_self_test`) and
    write its rows to ``out_dir/self-test.json``; returns the rows and that path."""
    out = check_output_folder(out_dir, SELF_TEST_FILES, overwrite=overwrite)
    make_folder(out, made_folder)  # the self-test has no inputs to check first
    rows = run_self_test(quick=quick, progress=progress)
    path = out / SELF_TEST_FILES[0]
    from calib.config.bench import DEFAULT_BENCH
    from calib.data.files import sha256_file
    from calib.diagnosis.selftest import PATCH_BENCH, PATCH_PLAN

    inputs = {"bench": DEFAULT_BENCH, "patch_bench": PATCH_BENCH, "patch_plan": PATCH_PLAN}
    doc = {"schema": "pirnet-diagnosis-selftest/1", "quick": quick,
           **{f"{k}_file": str(v) for k, v in inputs.items()},
           **{f"{k}_sha256": sha256_file(v) for k, v in inputs.items()}, "cases": rows}
    write_json(path, doc, overwrite=overwrite)
    return rows, path
