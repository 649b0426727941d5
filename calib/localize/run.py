"""Localize every configuration (or every reading) of a dataset with one of the methods,
and score it.

Methods (``calib localize --method``; what each needs is checked before any work):

======== ================================================ =====================
method   what estimates the pose                          needs
======== ================================================ =====================
lm       LM on the point dipole                            —
physics  LM on the diagnosed physics (augmented model)     ``--physics``
loop     PIRNet-in-the-Loop: LM on B_base + ΔB, the        ``--model``
         network's Jacobian by autodiff; B_base the
         dipole, or the physics the model was fine-tuned on
lut      LM on the point dipole, then PIRNet-LUT's         ``--lut``
         correction (paper §II-C, eq. 6)
resnet   the data-driven ResNet: readings → pose directly  ``--resnet``
======== ================================================ =====================

The readings are prepared by :func:`calib.data.frames.prepare_frames`, as for every command:
the recorded background is subtracted, saturated, overflowed and invalid readings are
masked, and the noise of what is fitted is *measured* from the scatter within bursts (so
the covariance LM reports is the Cramér–Rao bound of each frame). Then one batched call
localizes everything, and single-frame solves of a sample of frames give the per-frame
latency (each frame alone, cold start, as a tracker that lost the magnet would see it).

A method whose model carries the diagnosis' registration effects (``physics``; ``loop`` and
``lut`` built on a diagnosed physics) is scored against the recorded poses re-registered by
those effects (magnet offset, magnetic axis in the tracked body), as the model was fitted.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field, replace

import h5py
import numpy as np

from calib.data.dataset import Dataset
from calib.data.files import atomic_path, is_stdout, sha256_file
from calib.data.frames import Frames, prepare_frames, register_ground_truth, tracker_free_truth
from calib.errors import UserError
from calib.localize.methods import METHODS, Method, build_method
from calib.localize.quality import (
    QUALITY,
    UNTRUSTED_RUN,
    flag_meanings,
    quality,
    reason_counts,
)
from pirnet import lm
from pirnet.metrics import orientation_error_deg, position_error, summarize

POSES_SCHEMA = "pirnet-poses/1"
SUMMARY_SCHEMA = "pirnet-localize/1"  # the --json summary


def _torch_threads(n: int | None = None) -> int | None:
    """torch's thread count (set it to ``n`` when given); None when torch is not loaded."""
    import sys

    torch = sys.modules.get("torch")
    if torch is None:
        return None
    if n is not None:
        torch.set_num_threads(n)
    return torch.get_num_threads()


@dataclass
class Localization:
    method: str  # the method's name (lm, physics, loop, lut, resnet)
    frames: Frames
    pose: np.ndarray  # (P, 6) estimated
    result: lm.LMResult | None  # None for the ResNet
    reasons: np.ndarray  # (P,) uint8: why each frame cannot be trusted (QUALITY bits); 0: good
    latency_s: np.ndarray
    dataset_path: str | None
    label: str = ""  # what the tables call it
    files: dict = field(default_factory=dict)
    dataset_sha256: str | None = None  # of the dataset's bytes, hashed once
    _files_sha256: dict | None = None
    tracker_free: np.ndarray | None = None  # (P, 6) a simulated run's noise-free tracker poses
    latency_cpu_s: np.ndarray | None = None  # the same frames' CPU time (FrameTimes.cpu_s)

    def files_sha256(self) -> dict[str, str]:
        """sha256 of each material file (hashed once: a table can be large)."""
        if self._files_sha256 is None:
            self._files_sha256 = {role: sha256_file(path) for role, path in self.files.items() if os.path.isfile(path)}
        return self._files_sha256

    @property
    def flags(self) -> np.ndarray:
        """(P,) bool: frames that cannot be trusted."""
        return self.reasons != 0

    @property
    def untrusted(self) -> bool:
        """Most frames cannot be trusted: the run's result is not one."""
        return bool(self.flags.mean() > UNTRUSTED_RUN) if self.flags.size else False


    @property
    def pos_err_m(self) -> np.ndarray:
        return position_error(self.pose, self.frames.gt)

    @property
    def ori_err_deg(self) -> np.ndarray:
        return orientation_error_deg(self.pose, self.frames.gt)

    def summary(self) -> dict:
        r = self.result
        out = {
            "schema": SUMMARY_SCHEMA,
            "method": self.method,
            "label": self.label or METHODS.get(self.method, self.method),
            "dataset": self.dataset_path,
            "dataset_sha256": self.dataset_sha256,
            "n": int(len(self.pose)),
            "per_sample": bool((self.frames.sample_index >= 0).any()),
            "pos_err_mm": summarize(self.pos_err_m * 1e3),
            "ori_err_deg": summarize(self.ori_err_deg),
            **({} if self.tracker_free is None else {
                "pos_err_tracker_free_mm": summarize(position_error(self.pose, self.tracker_free) * 1e3),
                "tracker_pos_err_mm": summarize(position_error(self.frames.gt, self.tracker_free) * 1e3)}),
            "latency_ms": summarize(self.latency_s * 1e3),
            **({} if self.latency_cpu_s is None else {"latency_cpu_ms": summarize(self.latency_cpu_s * 1e3)}),
            "flagged_fraction": float(self.flags.mean()) if self.flags.size else 0.0,
            "flagged": {"count": int(self.flags.sum()), "reasons": reason_counts(self.reasons),
                        "meaning": flag_meanings(reason_counts(self.reasons))},
            "verdict": "untrusted" if self.untrusted else "ok",
            "files": dict(self.files),
            "files_sha256": self.files_sha256(),
            "notes": list(self.frames.notes),
        }
        if r is not None:  # "converged" means it: LM converged and nothing else is wrong with the frame
            out["converged_fraction"] = float((r.converged & ~self.flags).mean())
            out["lm_converged_fraction"] = float(r.converged.mean())
            out["iterations"] = summarize(r.iterations)
            out["residual_rms_uT"] = summarize(r.rms_T * 1e6)
            if r.noise_known:
                out["crlb_pos_mm"] = summarize(r.pos_std_m * 1e3)
                out["reduced_chi2"] = summarize(r.reduced_chi2)
            if r.background is not None:
                out["background_uT_median"] = (np.median(r.background, axis=0) * 1e6).tolist()
            if r.scale is not None:
                out["moment_scale_median"] = float(np.median(r.scale))
        return out


def check_request(method: str, *, physics, poses, lut_inverse: bool, fits_background_or_scale: bool) -> str:
    """``calib localize``'s options against each other, before the dataset is read; the method
    to build: a ``physics`` file without a method is the augmented model, as before the methods
    existed. ``poses``: where the poses go (HDF5, so never standard output)."""
    if physics is not None and method == "lm":
        method = "physics"
    if is_stdout(poses):
        raise UserError("--out -: the poses file is HDF5, not text; give a file name (--json - prints the summary)")
    if lut_inverse and method != "lut":
        raise UserError("--lut-inverse needs --method lut")
    if method == "resnet" and fits_background_or_scale:
        raise UserError("--estimate-background and --estimate-scale need an LM method, not --method resnet")
    return method


def localize(
    ds: Dataset,
    method: Method | None = None,
    *,
    per_sample: bool = False,
    options: lm.LMOptions = lm.LMOptions(),
    latency_frames: int = 200,
    frames: Frames | None = None,
    dataset_sha256: str | None = None,
) -> Localization:
    """Localize ``ds`` with ``method`` (default: the point-dipole LM; :func:`build_method`).
    ``frames``: the prepared readings, when the caller prepared them once for several
    methods (the registration of the ground truth is applied to a copy); ``dataset_sha256``:
    the file's hash, when the caller has it already (a large file is read once)."""
    method = method or build_method("lm", ds)
    fr = frames if frames is not None else prepare_frames(ds, per_sample=per_sample)
    fr = replace(fr, gt=fr.gt.copy(), notes=list(fr.notes) + list(method.notes))
    if method.registration is not None:
        _correct_ground_truth(ds, fr, method.registration)
    free = tracker_free_truth(ds, fr.config_index, method.registration)
    threads = _torch_threads()
    pose, res, flags = method.solve(fr.B, fr.noise_T, fr.valid, options)
    _torch_threads(threads)  # a parallel (numba/OpenMP) batch may have changed torch's count
    reasons = quality(fr, pose, res, flags, ds.array.positions.mean(axis=0), method.workspace)
    lat = latencies(method, fr, options, latency_frames, repeats=1)
    digest = dataset_sha256 or (sha256_file(ds.path) if ds.path and os.path.exists(ds.path) else None)
    return Localization(method.name, fr, pose, res, reasons, lat.wall_s, ds.path, method.label, dict(method.files),
                        digest, tracker_free=free, latency_cpu_s=lat.cpu_s)


@dataclass
class FrameTimes:
    """The time a method takes per frame, each frame alone and cold, best of ``repeats`` solves
    of it (a robust statistic: one solve that another process interrupted does not count):
    ``wall_s`` the clock on the wall, ``cpu_s`` this process's CPU time (every thread of it:
    the method's own work, which other processes on the machine cannot stretch; the figure a
    verdict uses). ``load`` the machine's 1-minute load average before and after."""

    wall_s: np.ndarray
    cpu_s: np.ndarray
    repeats: int = 1
    load: tuple[float, float] | None = None



def _load_1min() -> float | None:
    try:
        return float(os.getloadavg()[0])
    except (OSError, AttributeError):  # pragma: no cover - a platform without it
        return None


def latencies(method: Method, fr: Frames, options: lm.LMOptions, n: int = 200, repeats: int = 3) -> FrameTimes:
    """Per-frame time of ``method`` on up to ``n`` frames spread over ``fr``, each frame alone
    and cold (after one untimed warm-up), best of ``repeats`` solves of each (:class:`FrameTimes`)."""
    P = fr.B.shape[0]
    idx = np.linspace(0, P - 1, min(P, n)).astype(int)
    wall, cpu = np.full(idx.size, np.inf), np.full(idx.size, np.inf)
    if idx.size == 0:
        return FrameTimes(wall, cpu, repeats)

    def one(i):
        method.solve(fr.B[i], None if fr.noise_T is None else fr.noise_T[i], fr.valid[i], options)

    before = _load_1min()
    one(0)
    for _ in range(max(1, repeats)):  # interleaved: a burst of load spoils one trial of a frame, not all
        for k, i in enumerate(idx):
            c0, t0 = time.process_time(), time.perf_counter()
            one(i)
            t1, c1 = time.perf_counter(), time.process_time()
            wall[k], cpu[k] = min(wall[k], t1 - t0), min(cpu[k], c1 - c0)
    after = _load_1min()
    return FrameTimes(wall, cpu, max(1, repeats), None if before is None or after is None else (before, after))


def _correct_ground_truth(ds: Dataset, fr: Frames, physics) -> None:
    fr.gt, note = register_ground_truth(ds, physics, fr.gt, fr.config_index)
    if note:
        fr.notes.append(note)


def write_poses(path: str, loc: Localization, *, overwrite: bool = True) -> None:
    """Estimated poses with their errors and uncertainties, written atomically (an existing
    ``path`` is replaced only with ``overwrite``)."""
    r, fr = loc.result, loc.frames
    with atomic_path(path, overwrite=overwrite) as tmp, h5py.File(tmp, "w") as f:
        f.attrs["schema"] = POSES_SCHEMA
        f.attrs["method"] = loc.method
        f.attrs["method_label"] = loc.label
        if loc.dataset_path:
            f.attrs["dataset"] = os.fspath(loc.dataset_path)
            f.attrs["dataset_sha256"] = loc.dataset_sha256 or sha256_file(loc.dataset_path)
        f.attrs["noise_known"] = bool(r is not None and r.noise_known)
        f["pose"] = loc.pose
        f["pose"].attrs["meaning"] = "estimated (x, y, z, ux, uy, uz), array frame, m"
        f["pose_gt"] = fr.gt
        f["config_index"] = fr.config_index
        f["sample_index"] = fr.sample_index
        f["pos_err_m"] = loc.pos_err_m
        f["ori_err_deg"] = loc.ori_err_deg
        f["flagged"] = loc.flags
        f["flag_reasons"] = loc.reasons
        f["flag_reasons"].attrs["meaning"] = "bits: " + ", ".join(f"{b} {k}" for k, b in QUALITY.items())
        f["latency_s"] = loc.latency_s
        for role, path in loc.files.items():
            f.attrs[f"{role}_path"] = path
            f.attrs[f"{role}_sha256"] = sha256_file(path)
        if r is None:
            return
        f["iterations"] = r.iterations
        f["converged"] = r.converged
        f["residual_rms_T"] = r.rms_T
        f["pos_std_m"] = r.pos_std_m
        f["ori_std_rad"] = r.ori_std_rad
        f["cov"] = r.cov
        f["cov"].attrs["meaning"] = ("covariance in tangent coordinates: position (3, m), "
                                     "axis along tangent_basis e1, e2 (2, rad), then background "
                                     "(3, T) and moment scale (1) when estimated"
                                     + ("; of the LM estimate before the table's correction" if loc.files.get("lut") else ""))
        f["tangent_basis"] = r.basis
        if r.background is not None:
            f["background_T"] = r.background
        if r.scale is not None:
            f["moment_scale"] = r.scale
