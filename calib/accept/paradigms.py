"""`calib benchmark paradigms`: every localization method on the same held-out data.

The paper's Table II (accuracy and latency per method) and Table IV (latency per paradigm on
a platform) on one machine: the dipole LM always, and the physics LM, PIRNet-in-the-Loop,
PIRNet-LUT and the data-driven ResNet for those given material. Every method sees the same
prepared readings (:func:`calib.data.frames.prepare_frames`) and is scored against the same
ground truth: when any of the materials carries a diagnosed registration (magnet offset,
magnetic axis in the tracked body) every method is scored against the recorded poses
re-registered by it, the dipole LM included, so the rows differ only by the method.

Latency is per frame, each frame solved alone and cold, with one torch thread and the
machine's numba threads (what a tracker on this machine would see); ``batched_ms_per_frame``
is the batched call's wall time over the frames.
"""

from __future__ import annotations

import os
import platform
import time
from dataclasses import dataclass, field

import torch

from calib.data.dataset import Dataset, read_dataset
from calib.data.files import sha256_file
from calib.data.frames import prepare_frames
from calib.localize import METHODS, Localization, Method, build_method, latencies, localize
from pirnet import lm

#: each frame's latency is the best of this many solves of it (FrameTimes); the verdicts use
#: its CPU time, which other processes on the machine cannot stretch (docs/acceptance.md)
LATENCY_REPEATS = 3
LATENCY_FIGURE = ("the process's CPU time per frame, each frame alone and cold, best of "
                  f"{LATENCY_REPEATS} solves (the wall-clock time beside it)")


def _ratio(a, b) -> float | None:
    return None if a is None or not b else a / b


def _machine() -> dict:
    import numba
    import torch

    return {"cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "numba_threads": numba.get_num_threads(), "platform": platform.platform(),
            "python": platform.python_version(), "torch": torch.__version__}


@dataclass
class Paradigms:
    """Every method on one dataset: the ``pirnet-paradigms/1`` document, and per method (the
    document's keys: ``lm``, ``physics``, ``loop``, ``lut``, ``lut_inverse``, ``resnet``) its
    :class:`~calib.localize.Localization` (per-frame poses, errors, quality flags; its
    ``latency_s`` the timed single-frame solves) and the :class:`~calib.localize.Method`."""

    document: dict
    localizations: dict[str, Localization] = field(default_factory=dict)
    methods: dict[str, Method] = field(default_factory=dict)


def benchmark_paradigms(data, *, model=None, lut=None, physics=None, resnet=None,
                        latency_frames: int = 100, per_sample: bool = False, progress=None,
                        max_survey_move_m: float | None = None) -> dict:
    """``{"methods": {name: {"pos_err_mm": {...}, "ori_err_deg": {...}, "latency_ms": {...},
    ...}}, ...}`` for every method there is material for. ``progress(name)`` is called as
    each method starts. Scored, as ``calib accept`` scores, on the configurations none of the
    material was trained or fitted on (:func:`calib.accept.run.held_out_configs`); the
    document says which (``held_out``) and why (``notes``)."""
    from calib.accept.run import held_out_configs

    ds_file = read_dataset(str(data))
    held = held_out_configs(data, ds_file, model=model, lut=lut, physics=physics, resnet=resnet)
    ds = ds_file if held.all else ds_file.take(held.configs)
    doc = run_paradigms(ds, data=data, model=model, lut=lut, physics=physics,
                        resnet=resnet, latency_frames=latency_frames, per_sample=per_sample,
                        progress=progress, max_survey_move_m=max_survey_move_m).document
    doc["held_out"] = {"n_configs": int(len(held.configs)), "of": int(held.n_file),
                       "left_out_by": {k: len(v) for k, v in held.left_out.items()}}
    doc["notes"] = [*doc.get("notes", []), *held.notes]
    return doc


def run_paradigms(ds: Dataset, *, data=None, model=None, lut=None, physics=None, resnet=None,
                  latency_frames: int = 100, per_sample: bool = False, progress=None,
                  max_survey_move_m: float | None = None) -> Paradigms:
    """Every method there is material for on the dataset ``ds`` (a file read, or some of its
    configurations, ``Dataset.take``), as :func:`benchmark_paradigms` runs them; ``data`` is
    the file it came from (default ``ds.path``), named and hashed in the document;
    ``max_survey_move_m``: the re-survey tolerance (:mod:`pirnet.survey`)."""
    data = ds.path if data is None else data
    # the caller's torch threads, read before any batch: a parallel numba batch sets the OpenMP
    # count torch shares to every core, and single-frame latencies timed with PIRNet on 2
    # threads of 2 busy cores came out 5–20× slower (40–90 ms instead of 4.5 ms per frame)
    threads = torch.get_num_threads()
    tol = {"max_survey_move_m": max_survey_move_m}
    methods: list[Method] = [build_method("lm", ds)]
    if physics is not None:
        methods.append(build_method("physics", ds, physics=physics, **tol))
    if model is not None:
        methods.append(build_method("loop", ds, model=model, **tol))
    if lut is not None:  # the paper's direct lookup, and the inverse one (keyed by the true pose)
        methods.append(build_method("lut", ds, lut=lut, **tol))
        methods.append(build_method("lut", ds, lut=lut, inverse=True, **tol))
    if resnet is not None:
        methods.append(build_method("resnet", ds, resnet=resnet, **tol))
    reg = next((m.registration for m in methods if m.registration is not None), None)
    reg_from = next((m.name for m in methods if m.registration is not None), None)
    fr = prepare_frames(ds, per_sample=per_sample)
    for m in methods:
        m.registration = reg
    opts = lm.LMOptions()
    locs: dict[str, Localization] = {}
    built: dict[str, Method] = {}
    out: dict = {"schema": "pirnet-paradigms/1", "dataset": None if data is None else os.fspath(data),
                 "dataset_sha256": sha256_file(data) if data is not None and os.path.isfile(data) else None,
                 "n_frames": int(fr.B.shape[0]),
                 "per_sample": per_sample, "ground_truth": (
                     f"recorded poses re-registered by the diagnosed registration of the {reg_from} "
                     "material" if reg is not None else "recorded poses"),
                 "machine": _machine(), "latency_figure": LATENCY_FIGURE, "methods": {}}
    for m in methods:
        if progress:
            progress(m.name)
        loc = localize(ds, m, options=opts, latency_frames=0, frames=fr,  # also the warm-up
                       dataset_sha256=out["dataset_sha256"] if os.fspath(data or "") == (ds.path or "") else None)
        torch.set_num_threads(threads)
        t0 = time.perf_counter()
        m.solve(fr.B, fr.noise_T, fr.valid, opts)
        batched = (time.perf_counter() - t0) / max(1, fr.B.shape[0])
        torch.set_num_threads(threads)  # a parallel numba batch changes the shared OpenMP count
        times = latencies(m, loc.frames, opts, latency_frames, repeats=LATENCY_REPEATS)
        loc.latency_s, loc.latency_cpu_s = times.wall_s, times.cpu_s
        s = loc.summary()
        row = {"label": m.label, "name": METHODS[m.name] + (", inverse" if m.inverse else ""), "pos_err_mm": s["pos_err_mm"], "ori_err_deg": s["ori_err_deg"],
               "latency_ms": s["latency_ms"], "latency_cpu_ms": s["latency_cpu_ms"],
               "load_1min": times.load,
               "batched_ms_per_frame": batched * 1e3, "flagged_fraction": s["flagged_fraction"],
               "files": s["files"]}
        for k in ("converged_fraction", "iterations"):
            if k in s:
                row[k] = s[k]
        key = "lut_inverse" if m.inverse else m.name
        out["methods"][key] = row
        locs[key], built[key] = loc, m
    base = out["methods"]["lm"]
    for row in out["methods"].values():
        row["pos_err_ratio_to_lm"] = row["pos_err_mm"]["mean"] / base["pos_err_mm"]["mean"]
        row["latency_ratio_to_lm"] = _ratio(row["latency_ms"]["median"], base["latency_ms"]["median"])
        row["latency_cpu_ratio_to_lm"] = _ratio(row["latency_cpu_ms"]["median"], base["latency_cpu_ms"]["median"])
    out["notes"] = list(fr.notes)
    return Paradigms(out, locs, built)
