"""`calib accept`: every method there is material for, on validation configurations that
training never saw, checked against a criteria file; ``acceptance.json``.

The methods run exactly as ``calib benchmark paradigms`` runs them
(:func:`calib.accept.paradigms.run_paradigms`): the same prepared readings, one ground truth
for every row, the same latency measurement. What is added:

- **held-out configurations** (:func:`held_out_configs`): a model or ResNet checkpoint
  fine-tuned on this very file (its ``data_sha256``) leaves out the configurations of its
  training subset (train + val); a physics.json fitted on it those it was fitted on (all of
  them: nothing is left, an :class:`AcceptanceError`); a lookup table those of the model (or
  physics) it was built from, when that file is at hand;
- **the verdict** (:class:`Acceptance`): each criterion on the accepted method's row
  (``auto``: the best method on the held-out frames among those that meet the criteria, a tie
  to the simpler, :func:`choose_method`), pass iff every criterion passes;
- **the flagged frames** of the accepted method and why, and **provenance**: the sha256 of
  every file read, what the dataset records about its bench, the software version, the date
  and the command line.

``Acceptance.document()`` is ``acceptance.json`` (schema ``pirnet-acceptance/1``);
:mod:`calib.accept.report` writes it with ``report.html``.
"""

from __future__ import annotations

import datetime as _dt
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calib.accept.criteria import (
    DEFAULT_CRITERIA,
    METRICS,
    SIMPLEST_FIRST,
    Criteria,
    display,
    load_criteria,
    resolve_method,
)
from calib.accept.paradigms import Paradigms, run_paradigms
from calib.data.dataset import Dataset, open_checked, read_dataset
from calib.data.files import read_json_document, sha256_file
from calib.errors import CalibError, UserError
from calib.localize import QUALITY, Localization, flag_meanings
from calib.messages import one_line
from calib.provenance import software_versions

SCHEMA = "pirnet-acceptance/1"


class AcceptanceError(CalibError, ValueError):
    """An acceptance that cannot be run as asked (no configuration left to validate on, a
    method without its material, …); the message is one line."""

    def __init__(self, message) -> None:
        super().__init__(one_line(message))


# --------------------------------------------------------------------------------------
# which configurations training never saw


@dataclass
class HeldOut:
    """The configurations (indices of the file's) to validate on, and why others were left out."""

    configs: np.ndarray  # sorted indices
    n_file: int  # the file's configurations
    left_out: dict = field(default_factory=dict)  # {option: sorted indices the material saw}
    notes: list[str] = field(default_factory=list)

    @property
    def all(self) -> bool:
        return self.configs.size == self.n_file


def _checkpoint_seen(path, option: str, data, data_sha: str) -> tuple[list[int] | None, list[str]]:
    """The configurations of ``data`` a checkpoint was trained on (None: none of them), and notes."""
    from calib.learning.checkpoint import load_checkpoint

    ck = load_checkpoint(path)
    meta, notes = ck.meta, []
    seen: set[int] = set()
    touched = False
    runs = meta.get("runs") or [{"data_sha256": meta.get("data_sha256"), "subset": meta.get("subset")}]
    for run in runs if meta.get("stage") != "pretrained" else []:
        if run.get("data_sha256") != data_sha:
            continue
        sub = run.get("subset") or {}
        if not sub.get("train") and not sub.get("val"):
            raise AcceptanceError(f"{option} {path}: trained on {data} without a recorded subset: every "
                                  "configuration may have been seen; validate on another run")
        seen |= {int(i) for i in sub.get("train", []) + sub.get("val", [])}
        touched = True
    if meta.get("stage") == "pretrained" and meta.get("data_sha256") == data_sha:
        notes.append(f"{option} {path} is a pretrained checkpoint that took only the geometry and noise of "
                     f"{data} (no pose): no configuration is left out for it")
    phys = meta.get("physics_path")
    if phys:  # the physics it was fine-tuned on may have been fitted on this file too
        if os.path.isfile(phys) and sha256_file(phys) == meta.get("physics_sha256"):
            p_seen, p_notes = _physics_seen(phys, f"{option} {path}'s physics", data)
            notes += p_notes
            if p_seen is not None:
                seen |= set(p_seen)
                touched = True
        else:
            notes.append(f"the physics {option} {path} was fine-tuned on ({phys}) is not at hand: the "
                         "configurations it was fitted on could not be checked")
    return (sorted(seen) if touched else None), notes


def _physics_seen(path, option: str, data) -> tuple[list[int] | None, list[str]]:
    from calib.diagnosis.files import fitted_on_configs, fitted_on_file, read_physics_document

    read_physics_document(path, AcceptanceError, said=f"{option} {path}")  # a physics file at all
    if not fitted_on_file(path, data):
        return None, []
    configs = fitted_on_configs(path)
    if configs is None:
        raise AcceptanceError(f"{option} {path}: fitted on every configuration of {data}: none is left to "
                              "validate on; diagnose a subset (calib diagnose --subset) or validate on another run")
    return sorted(int(i) for i in configs), []


def _table_seen(path, data, data_sha: str) -> tuple[list[int] | None, list[str]]:
    import h5py

    try:
        with h5py.File(path, "r") as f:
            a = dict(f.attrs)
    except OSError:
        return None, []  # build_method says what is wrong with the file
    seen: set[int] = set()
    touched, notes = False, []
    for role, option in (("model", "--lut's model"), ("physics", "--lut's physics")):
        p, sha = str(a.get(f"{role}_path") or ""), str(a.get(f"{role}_sha256") or "")
        if not p:
            continue
        if not (os.path.isfile(p) and sha256_file(p) == sha):
            notes.append(f"the {role} the table {path} was built from ({p}) is not at hand: the configurations "
                         "it was trained on could not be checked")
            continue
        s, nn = (_checkpoint_seen(p, option, data, data_sha) if role == "model"
                 else _physics_seen(p, option, data))
        notes += nn
        if s is not None:
            seen |= set(s)
            touched = True
    return (sorted(seen) if touched else None), notes


def held_out_configs(data, ds: Dataset | None = None, *, model=None, lut=None, physics=None,
                     resnet=None) -> HeldOut:
    """The configurations of the dataset file ``data`` that none of the material was trained
    or fitted on (see the module's description). :class:`AcceptanceError` when none is left,
    or when the material says it saw the whole file."""
    ds = ds if ds is not None else read_dataset(str(data))
    n = ds.n_configs
    sha = sha256_file(data)
    seen: dict[str, list[int]] = {}
    notes: list[str] = []
    for option, path in (("--model", model), ("--resnet", resnet)):
        if path is not None:
            s, nn = _checkpoint_seen(path, option, data, sha)
            notes += nn
            if s is not None:
                seen[option] = s
    if physics is not None:
        s, nn = _physics_seen(physics, "--physics", data)
        notes += nn
        if s is not None:
            seen["--physics"] = s
    if lut is not None:
        s, nn = _table_seen(lut, data, sha)
        notes += nn
        if s is not None:
            seen["--lut"] = s
    bad = sorted({i for s in seen.values() for i in s if not 0 <= i < n})
    if bad:
        raise AcceptanceError(f"{next(k for k, s in seen.items() if bad[0] in s)}: records configuration {bad[0]} "
                              f"of {data}, which has {n}: not this file's subset")
    used = sorted({i for s in seen.values() for i in s})
    keep = np.setdiff1d(np.arange(n), np.asarray(used, dtype=int))
    said = {"--model": "--model was fine-tuned", "--resnet": "--resnet was trained",
            "--physics": "--physics was fitted", "--lut": "the material --lut was built from was trained or fitted"}
    for option, s in seen.items():
        notes.append(f"{said[option]} on {len(s)} configurations of {data}: they are left out")
    if seen and keep.size == 0:
        raise AcceptanceError(f"every configuration of {data} was seen in training "
                              f"({', '.join(seen)}): none is left to validate on; validate on another run")
    if seen:
        notes.append(f"validating on the {keep.size} of {n} configurations that training never saw")
    return HeldOut(keep, n, seen, notes)


# --------------------------------------------------------------------------------------
# the acceptance


@dataclass
class Acceptance:
    """One acceptance run: the criteria, the held-out configurations, every method's row and
    per-frame results (:class:`calib.accept.paradigms.Paradigms`), the verdict per criterion,
    the accepted method's flagged frames, notes and provenance."""

    criteria: Criteria
    method: str  # the accepted method's key in ``paradigms.document["methods"]``
    held_out: HeldOut
    dataset: Dataset  # the validation configurations (``Dataset.take`` of the file's)
    paradigms: Paradigms
    results: list[dict]
    flagged: list[dict]
    notes: list[str]
    provenance: dict
    choice: dict = field(default_factory=dict)  # why this method (choose_method)

    @property
    def passed(self) -> bool:
        return all(r["pass"] for r in self.results)

    @property
    def verdict(self) -> str:
        return "pass" if self.passed else "fail"

    @property
    def failed(self) -> list[dict]:
        return [r for r in self.results if not r["pass"]]

    @property
    def localization(self) -> Localization:
        """The accepted method's per-frame results."""
        return self.paradigms.localizations[self.method]

    @property
    def methods(self) -> dict:
        return self.paradigms.document["methods"]

    def summary_line(self) -> str:
        """One line: the verdict, the method, and the failed criteria by name."""
        label = self.methods[self.method]["label"]
        n = len(self.results)
        if self.passed:
            return f"pass: {label} meets all {n} criteria of {self.criteria.name}"
        failed = ", ".join(f"{r['name']} ({display(r['value'], r['unit'])} {'>' if r['op'] == '<=' else '<'} "
                           f"{display(r['threshold'], r['unit'])})" for r in self.failed)
        return f"fail: {label} fails {len(self.failed)} of {n} criteria of {self.criteria.name}: {failed}"

    def document(self) -> dict:
        """``acceptance.json`` (schema ``pirnet-acceptance/1``)."""
        doc = self.paradigms.document
        return {
            "schema": SCHEMA,
            "verdict": self.verdict,
            "accepted_method": self.method,
            "accepted_label": self.methods[self.method]["label"],
            "accepted_because": self.choice.get("why", ""),
            "method_comparison": list(self.choice.get("compared", [])),
            "criteria_name": self.criteria.name,
            "criteria": [dict(r) for r in self.results],
            "criteria_disabled": list(self.criteria.disabled),
            "dataset": doc["dataset"],
            "n_configs_file": self.held_out.n_file,
            "validation_configs": [int(i) for i in self.held_out.configs],
            "left_out": {k: list(v) for k, v in self.held_out.left_out.items()},
            "n_frames": doc["n_frames"],
            "per_sample": doc["per_sample"],
            "ground_truth": doc["ground_truth"],
            "methods": doc["methods"],
            "flagged": [dict(f) for f in self.flagged],
            "flag_meanings": flag_meanings(QUALITY),
            "notes": list(self.notes),
            "provenance": dict(self.provenance),
        }


def flagged_frames(loc: Localization, configs: np.ndarray) -> list[dict]:
    """The frames of ``loc`` the quality verdict flagged: the file's configuration index (and
    the reading, for single readings), the reasons, and the frame's errors (SI, degrees)."""
    out = []
    pe, oe = loc.pos_err_m, loc.ori_err_deg
    for i in np.flatnonzero(loc.reasons):
        r = int(loc.reasons[i])
        row = {"config": int(configs[int(loc.frames.config_index[i])]),
               "reasons": [k for k, b in QUALITY.items() if r & b],
               "pos_err_m": float(pe[i]), "ori_err_deg": float(oe[i])}
        if loc.frames.sample_index[i] >= 0:
            row["sample"] = int(loc.frames.sample_index[i])
        out.append(row)
    return out


def method_notes(par: Paradigms) -> list[str]:
    """What each method's material did (physics transfer, ground truth re-registered), beyond
    the preparation every method shares; a note of every method once."""
    by: dict[str, list[str]] = {}
    for key, lz in par.localizations.items():
        for n in lz.frames.notes:
            if n not in par.document["notes"] and key not in by.setdefault(n, []):
                by[n].append(key)
    every = len(par.localizations)
    return [f"{'every method' if len(keys) == every and every > 1 else ', '.join(keys)}: {n}" for n, keys in by.items()]


def bench_attributes(ds: Dataset) -> dict:
    """What the dataset records about the bench it came from: its root attributes (bench,
    bench config, array and magnet ids, plan, source, simulated effects, …), the array's
    sensors and the magnet."""
    attrs = {k: v for k, v in ds.attrs.items() if k not in ("schema", "configs_taken")}
    a = ds.array
    return {"attrs": attrs,
            "array": {"n_sensors": int(a.n), "grid_shape": None if a.grid_shape is None else list(a.grid_shape),
                      "sensor_model": a.sensor_model, "full_scale_T": a.full_scale_T, "lsb_T": a.lsb_T,
                      "extent_m": (a.positions.max(axis=0) - a.positions.min(axis=0)).tolist()},
            "magnet": {k: getattr(ds.magnet, k) for k in ("shape", "outer_diameter_m", "inner_diameter_m",
                                                          "length_m", "count", "grade", "remanence_T")}
            | {"nominal_moment_Am2": ds.magnet.nominal_moment_Am2}}


def provenance(data, criteria: Criteria, *, model=None, lut=None, physics=None, resnet=None,
               ds: Dataset, command=None, machine: dict | None = None) -> dict:
    """Where the acceptance came from: ``<role>_file`` and ``<role>_sha256`` of every file read
    (dataset, criteria, and the material given), the bench as the dataset records it, the
    software, the date (UTC) and the command line."""
    out: dict = {"dataset_file": os.fspath(data), "dataset_sha256": sha256_file(data),
                 "criteria_file": criteria.source, "criteria_sha256": criteria.sha256}
    for role, path in (("model", model), ("lut", lut), ("physics", physics), ("resnet", resnet)):
        if path is not None:
            out[f"{role}_file"], out[f"{role}_sha256"] = os.fspath(path), sha256_file(path)
    if command is not None and not isinstance(command, str):
        import shlex

        command = shlex.join(str(c) for c in command)
    out.update({"bench": bench_attributes(ds),
                "software": software_versions(),
                "machine": machine or {},
                "date": _dt.datetime.now(_dt.UTC).replace(microsecond=0).isoformat().replace("+00:00", "Z"),
                "command": command})
    return out


def _meets(criteria: Criteria, row: dict) -> bool:
    return all(c.passes(c.value(row)) for c in criteria.criteria)


def choose_method(par: Paradigms, criteria: Criteria, asked: str = "auto") -> dict:
    """The method the verdict is for, and why: ``{"method", "why", "compared"}``.

    ``auto``: among the methods that ran and meet every criterion (all of them, when none
    does), the simplest (:data:`SIMPLEST_FIRST`) unless a more elaborate one is better on the
    held-out frames — its position error smaller by the paired test of a fine-tuning against
    its base (:func:`calib.learning.gain.paired_gain`: p < 0.01 and the interval above 0);
    a tie goes to the simpler one. So no method is accepted that another method that ran and
    met the criteria beats. A method asked for by name is the one judged; ``compared`` still
    says which of the others are better on these frames."""
    from calib.learning.gain import paired_gain, significant

    rows, locs = par.document["methods"], par.localizations
    ran = [m for m in SIMPLEST_FIRST if m in rows and m in locs]
    meets = [m for m in ran if _meets(criteria, rows[m])]
    pool = meets or ran
    label = lambda m: rows[m]["label"]  # noqa: E731
    if asked != "auto":
        best, why = asked, "asked for by name"
    else:
        best = pool[0]
        for m in pool[1:]:
            if significant(paired_gain(locs[best].pos_err_m, locs[m].pos_err_m)):
                best = m
        if not meets:
            why = "no method meets every criterion; the best of those that ran"
        elif len(meets) == 1:
            why = "the only method that meets every criterion"
        else:
            why = "the best on the held-out frames among those that meet every criterion (a tie goes to the simpler)"
    compared = []
    for m in ran:
        if m == best:
            continue
        g = paired_gain(locs[best].pos_err_m, locs[m].pos_err_m)
        h = paired_gain(locs[m].pos_err_m, locs[best].pos_err_m)
        compared.append({"method": m, "label": label(m), "meets_criteria": m in meets,
                         "position_mean_mm": g["model_mean"] * 1e3 if g["model_mean"] is not None else None,
                         "better_than_accepted": significant(g), "worse_than_accepted": significant(h),
                         "p_better": g["p"]})
    better = [c["label"] for c in compared if c["better_than_accepted"]]
    if better:
        why += ("; better on these frames: " + ", ".join(better)
                + (" (each fails a criterion)" if asked == "auto" else ""))
    return {"method": best, "why": why, "compared": compared}


def check_request(criteria: Criteria, *, method: str | None = None, model=None, lut=None, physics=None,
                  resnet=None) -> str:
    """The method the verdict will be for, checked before any work (AcceptanceError, one line)."""
    try:
        return resolve_method(criteria, method, model=model, lut=lut, physics=physics, resnet=resnet)
    except ValueError as e:
        raise AcceptanceError(str(e)) from None


def check_inputs(criteria=None, *, method: str | None = None, dataset=None, model=None, lut=None, physics=None,
                 resnet=None, diagnosis=None, study=None, pdf: bool = False) -> Criteria:
    """``calib accept``'s inputs, checked before any work (before its report folder is made):
    the criteria file (default :data:`calib.accept.criteria.DEFAULT_CRITERIA`), the material
    of the method asked (:func:`check_request`), the dataset and each material file by its
    kind, the diagnosis and study the report shows, a browser for the PDF. The criteria."""
    from calib.data.files import DATASET_KIND, require_kind, require_material

    crit = load_criteria(criteria or DEFAULT_CRITERIA)
    check_request(crit, method=method, model=model, lut=lut, physics=physics, resnet=resnet)
    if dataset is not None:
        open_checked(dataset).close()  # missing, a folder, cut short: said as the reader says it
        require_kind(dataset, DATASET_KIND, "a dataset (HDF5, pirnet-calib/1)", error=AcceptanceError)
    require_material(AcceptanceError, model=model, lut=lut, physics=physics, resnet=resnet)
    if diagnosis is not None:
        read_json_input(diagnosis, "pirnet-diagnosis/", "--diagnosis")
    if study is not None:
        read_json_input(study, "pirnet-few-shot/", "--study")
    if pdf:
        from calib.reports.browser import find_browser

        if find_browser() is None:
            raise UserError("--pdf: no headless browser found (install Debian's chromium, or set CALIB_BROWSER)")
    return crit


def default_report_dir(data) -> Path:
    """Where an acceptance of the dataset file ``data`` goes by default: reports/<magnet id>/,
    named as the checkpoint fine-tuned for that magnet
    (:func:`calib.learning.finetune.default_model_path`)."""
    from calib.learning.finetune import default_model_path

    return Path("reports") / default_model_path(read_dataset(str(data))).stem


def run_acceptance(data, criteria: Criteria, *, model=None, lut=None, physics=None, resnet=None,
                   method: str | None = None, latency_frames: int = 100, threads: int = 1, progress=None,
                   command=None, max_survey_move_m: float | None = None) -> Acceptance:
    """Accept (or not) the material for the dataset file ``data`` against ``criteria``
    (:func:`calib.accept.criteria.load_criteria`). ``method`` overrides the criteria
    file's method; ``progress(name)`` is called as each method starts; ``command`` (a string
    or argv list) is recorded in the provenance. The methods run on ``threads`` torch threads
    (one, as ``calib benchmark paradigms`` by default: what a tracker's latency is quoted at;
    restored afterwards). Raises :class:`AcceptanceError` for a method
    without its material and when no configuration is left to validate on, and what
    :func:`calib.localize.build_method` raises for material that does not fit the data."""
    accepted = check_request(criteria, method=method, model=model, lut=lut, physics=physics, resnet=resnet)
    ds_file = read_dataset(str(data))
    held = held_out_configs(data, ds_file, model=model, lut=lut, physics=physics, resnet=resnet)
    ds = ds_file if held.all else ds_file.take(held.configs)
    from calib.machine import torch_threads

    with torch_threads(threads):
        par = run_paradigms(ds, data=data, model=model, lut=lut, physics=physics, resnet=resnet,
                            latency_frames=latency_frames, progress=progress, max_survey_move_m=max_survey_move_m)
    choice = choose_method(par, criteria, accepted)
    accepted = choice["method"]
    row = par.document["methods"][accepted]
    results = []
    for c in criteria.criteria:
        v = c.value(row)
        results.append({"name": c.name, "metric": c.metric, "description": c.description,
                        "threshold": c.threshold, "op": c.op, "unit": c.unit, "value": v,
                        "pass": c.passes(v)})
    loc = par.localizations[accepted]
    notes = list(held.notes) + list(par.document["notes"])
    notes += method_notes(par)
    if criteria.disabled:
        notes.append(f"criteria switched off in {criteria.source}: {', '.join(criteria.disabled)}")
    prov = provenance(data, criteria, model=model, lut=lut, physics=physics, resnet=resnet, ds=ds_file,
                      command=command, machine=par.document.get("machine"))
    return Acceptance(criteria, accepted, held, ds, par, results, flagged_frames(loc, held.configs), notes, prov,
                      choice)


def read_json_input(path, schema_prefix: str, option: str) -> dict:
    """A JSON file the report shows (``--study`` few-shot.json, ``--diagnosis`` diagnosis.json),
    checked to be of its schema (AcceptanceError, one line naming the option and file)."""
    return read_json_document(path, schema_prefix, AcceptanceError, said=f"{option} {path}", prefix=True)


__all__ = ["SCHEMA", "Acceptance", "AcceptanceError", "HeldOut", "METRICS", "bench_attributes",
           "check_inputs", "check_request", "default_report_dir", "flagged_frames", "held_out_configs", "provenance", "read_json_input",
           "run_acceptance"]
