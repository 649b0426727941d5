"""`calib diagnose`: a dataset (or the few configurations of a subset) in, the diagnosis'
files out; and the self-test, whose table goes to ``self-test.json``."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

from calib.data.dataset import read_dataset
from calib.data.files import OutputError, write_json
from calib.data.subsets import check_subset_matches, read_subset
from calib.diagnosis.engine import DiagnosisResult, diagnose
from calib.diagnosis.files import write_outputs
from calib.diagnosis.selftest import run_self_test


def output_folder(path: str | os.PathLike, option: str = "--out") -> Path:
    """The folder the outputs will go to, checked before any work: refused (one line) where a
    file has its name. It is created only when there is something to write."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OutputError(f"{option} {path}: is a file; give a folder")
    return p


def diagnose_dataset(dataset: str | os.PathLike, out_dir: str | os.PathLike, *, folds: int = 3, seed: int = 0,
                     subset: str | os.PathLike | None = None, tracker_sigma_m: float | None = None,
                     bench: str | os.PathLike | None = None, log: Callable[[str], None] | None = None,
                     progress: Callable[[str], None] | None = None) -> tuple[DiagnosisResult, dict[str, Path]]:
    """Diagnose ``dataset`` (only the configurations of ``subset``, a file from ``calib
    select``, when given) and write diagnosis.json, physics.json and report.html into
    ``out_dir``; returns the result and the paths written."""
    out = output_folder(out_dir)
    ds = read_dataset(str(dataset))
    if subset is not None:
        sub = read_subset(subset)
        check_subset_matches(sub, dataset, ds.n_configs, where=str(subset))
        ds = ds.take(sub.configs)
        if log:
            log(f"diagnosing the {ds.n_configs} configurations of {subset}")
    res = diagnose(ds, folds=folds, seed=seed, progress=progress, **tracker_error(tracker_sigma_m, bench))
    return res, write_outputs(res, out)  # creates the folder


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
                  progress: Callable[[str], None] | None = None,
                  **prepare_kw) -> tuple[DiagnosisResult, dict[str, Path]]:
    """Diagnose several runs of one bench jointly (:func:`calib.diagnosis.runs.diagnose_jointly`:
    shared physics, each run on its own survey, validated by leaving one run out) and write
    diagnosis.json (with the per-run table), physics.json (refitted on every run) and
    report.html into ``out_dir``. ``prepare_kw`` goes to each run's preparation (the floor)."""
    from calib.diagnosis.runs import diagnose_jointly

    out = output_folder(out_dir)
    res = diagnose_jointly([read_dataset(str(p)) for p in datasets], seed=seed, progress=progress, **prepare_kw)
    return res, write_outputs(res, out)  # creates the folder


def self_test(out_dir: str | os.PathLike, *, quick: bool = False, progress=None) -> tuple[list[dict], Path]:
    """Run the diagnosis' self-test (:func:`calib.diagnosis.selftest.run_self_test`) and
    write its rows to ``out_dir/self-test.json``; returns the rows and that path."""
    out = output_folder(out_dir)
    rows = run_self_test(quick=quick, progress=progress)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "self-test.json"
    write_json(path, {"cases": rows})
    return rows, path
