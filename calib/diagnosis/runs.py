"""Several runs of one bench, diagnosed jointly and validated by leaving one run out.

The runs must be of the same hardware: the same sensor count, the same array id and magnet id
where the files name them, the same magnet (shape, size, moment). Each run keeps its own
surveyed array as its base geometry — a flexible patch is re-surveyed by the tracker for
every run — and every effect has ONE set of parameters shared by all runs:

* intrinsic per-sensor effects (offset, gain, misalignment in the sensor's own axes,
  saturation) carry by sensor index;
* magnet effects (moment scale, magnet offset, tilt, finite size, temperature drift) are of
  the one magnet;
* geometry effects (sensor_position, array_pose) are corrections to each run's survey: run
  r's sensor i sits at survey_r[i] + δ_i, then the array correction moves them all — a bias
  of the survey method (the marker-to-chip offset), not a per-run deformation;
* environment effects (background, ferromagnetic) are fixed in the array frame.

The combined data (:class:`RunsData`) concatenates the runs' configurations, knows each
configuration's run, and its folds are the runs: every run is withheld once and predicted by
the physics fitted on the others. The model (:class:`RunsPhysics`) evaluates each
configuration on its own run's array. Everything else — the floor, the significance test,
the greedy selection — is the single-run diagnosis (:func:`calib.diagnosis.engine.diagnose_data`).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from calib.data.dataset import Dataset, DatasetError
from calib.data.files import sha256_file
from calib.diagnosis.data import DiagnosisData, NoiseSource, prepare
from calib.diagnosis.document import add_runs
from calib.diagnosis.engine import DiagnosisResult, diagnose_data
from calib.diagnosis.files import identifier, magnet_fingerprint, same_magnet
from calib.diagnosis.where import stats
from pirnet.augmented import EFFECTS, Context, Physics
from pirnet.geometry import SensorArray
from pirnet.rigid import Transform, fit_rigid, transform_error
from pirnet.survey import survey_change

#: per-configuration arrays of :class:`DiagnosisData` (first axis: configurations)
PER_CONFIG = ("B", "w", "sigma", "sigma_noise", "sigma_pose", "pose", "count")
#: arrays of :class:`DiagnosisData` that are per sensor, not per configuration
PER_SENSOR_FIELDS = ("sigma_bg",)


def check_same_hardware(datasets: Sequence[Dataset]) -> None:
    """Refuse (DatasetError, one line naming the file) runs that are not of one bench's
    hardware — another sensor count, array id, magnet id, or magnet — or a file given twice."""
    first = datasets[0]
    seen = set()
    for ds in datasets:
        key = None if ds.path is None else os.path.realpath(ds.path)
        if key is not None and key in seen:
            raise DatasetError(f"{ds.path}: given twice; each run is withheld once, so every run must be "
                               "another file")
        seen.add(key)
    for ds in datasets[1:]:
        if ds.n_sensors != first.n_sensors:
            raise DatasetError(f"{ds.path}: another sensor array ({ds.n_sensors} sensors, {first.path} has "
                               f"{first.n_sensors}); runs diagnosed together must be of the same hardware")
        for key, what in (("array_id", "sensor array"), ("magnet_id", "magnet")):
            a, b = identifier(first.attrs.get(key)), identifier(ds.attrs.get(key))
            if a and b and a != b:
                raise DatasetError(f"{ds.path}: another {what} ({key} {b!r}, {first.path} has {a!r}); runs "
                                   "diagnosed together must be of the same hardware")
        if not same_magnet(magnet_fingerprint(first.magnet), ds.magnet):
            m, f = ds.magnet, first.magnet
            raise DatasetError(f"{ds.path}: another magnet ({m.shape}, {m.nominal_moment_Am2:.4g} A·m²; "
                               f"{first.path} has {f.shape}, {f.nominal_moment_Am2:.4g} A·m²); runs diagnosed "
                               "together must be of the same hardware")


@dataclass
class RunContext(Context):
    """:class:`Context` that also knows each configuration's run."""

    run: np.ndarray | None = None  # (P,) run index

    def take(self, idx) -> RunContext:
        base = Context.take(self, idx)
        return RunContext(base.body_R, base.temperature_C, base.temperature_ref_C,
                          None if self.run is None else self.run[idx])


@dataclass
class RunsPhysics(Physics):
    """One set of effects over several runs: each configuration is evaluated on its run's
    surveyed array (and with its run's subtracted background, for saturation)."""

    arrays: tuple[SensorArray, ...] = ()
    backgrounds: tuple[np.ndarray | None, ...] = ()

    def member(self, r: int) -> Physics:
        """The physics of run ``r``: its own array, the shared parameters."""
        return Physics(self.arrays[r], self.magnet, self.params, self.full_scale_T, self.roll_known,
                       None, self.backgrounds[r])

    def with_params(self, params: dict[str, np.ndarray]) -> RunsPhysics:
        return dataclasses.replace(self, params=params)

    def predict(self, poses: np.ndarray, ctx: Context | None = None) -> np.ndarray:
        ctx = self.context if ctx is None else ctx
        run = getattr(ctx, "run", None)
        if run is None:
            raise ValueError("several runs: the model needs each configuration's run (a RunContext)")
        poses = np.asarray(poses, dtype=np.float64)
        out = np.empty(poses.shape[:-1] + (self.array.n, 3))
        for r in np.unique(run):
            m = run == r
            out[m] = self.member(int(r)).predict(poses[m], Context.take(ctx, m))
        return out


@dataclass
class RunsData(DiagnosisData):
    """The runs' configurations concatenated; ``run`` says whose each is; folds = runs."""

    runs: list[DiagnosisData] = field(default_factory=list)
    run: np.ndarray | None = None  # (C,) run index per configuration
    paths: list[str] = field(default_factory=list)

    def run_configs(self, r: int) -> np.ndarray:
        return np.flatnonzero(self.run == r)

    def background_offsets(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Each run subtracted its own background mean: the groups are the runs."""
        if all(p.sigma_bg is None for p in self.runs):
            return None
        sig = [np.broadcast_to(p.sigma_bg if p.sigma_bg is not None else 0.0, p.B.shape) for p in self.runs]
        return self.run, np.concatenate(sig)

    def nearest_sensor_m(self) -> np.ndarray:
        """(C,) the distance from each configuration's magnet to the nearest sensor of its run."""
        return np.concatenate([p.nearest_sensor_m() for p in self.runs])

    def localize(self, model, idx: np.ndarray) -> np.ndarray:
        """LM per run, on that run's array (the point dipole when ``model`` is None)."""
        idx = np.asarray(idx)
        out = np.empty((idx.size, 6))
        for r in np.unique(self.run[idx]):
            m = self.run[idx] == r
            sub = idx[m]
            part = self.runs[int(r)]
            local = sub - self.run_configs(int(r))[0]  # configurations are concatenated in run order
            out[m] = part.localize(None if model is None else model.member(int(r)), local)
        return out


def _merge_notes(parts: list[DiagnosisData], names: list[str]) -> list[str]:
    seen: dict[str, list[int]] = {}
    for r, p in enumerate(parts):
        for n in p.notes:
            seen.setdefault(n, []).append(r)
    out = []
    for n, rs in seen.items():
        who = "every run" if len(rs) == len(parts) else ", ".join(names[r] for r in rs)
        out.append(f"{who}: {n}")
    return out


def _noise_source(parts: list[DiagnosisData], names: list[str]) -> NoiseSource:
    """The runs' noise: where they all know it the same way, that way; else each run's way
    (the kind of the first run whose noise is assumed, if one is). ``sigma_T``: over the runs."""
    srcs = [p.noise_source for p in parts]
    sigma = float(np.sqrt(np.mean([s.sigma_T**2 for s in srcs])))
    if all(s.kind == srcs[0].kind and s.about == srcs[0].about for s in srcs):
        return dataclasses.replace(srcs[0], sigma_T=sigma)
    kind = next((s.kind for s in srcs if not s.measured), srcs[0].kind)
    return NoiseSource(kind, sigma, "; ".join(f"{n}: {s.about}" for n, s in zip(names, srcs)))


def _context(parts: list[DiagnosisData], run: np.ndarray, notes: list[str]) -> RunContext:
    """Body orientations when every run has them; the drift variable: temperature (one
    reference over all runs) or time (each run from its own mean: runs may be days apart)."""
    body = None
    if all(p.ctx.body_R is not None for p in parts):
        body = np.concatenate([p.ctx.body_R for p in parts])
    elif any(p.ctx.body_R is not None for p in parts):
        notes.append("only some runs record the body orientation: the magnet's roll is treated as unknown")
    kinds = {p.temperature_kind for p in parts}
    T, ref = None, 0.0
    if len(kinds) == 1 and None not in kinds and all(p.ctx.temperature_C is not None for p in parts):
        if kinds == {"temperature"}:
            T = np.concatenate([p.ctx.temperature_C for p in parts])
            ref = float(np.mean(T))
        else:
            T = np.concatenate([p.ctx.temperature_C - p.ctx.temperature_ref_C for p in parts])
    elif len(kinds) > 1:
        notes.append("some runs record temperature, others only time: temperature_drift is not fitted")
    return RunContext(body, T, ref, run)


def combine(parts: list[DiagnosisData], names: list[str]) -> RunsData:
    """The runs as one :class:`RunsData`; folds: leave one run out."""
    sizes = [p.n_configs for p in parts]
    run = np.repeat(np.arange(len(parts)), sizes)
    notes = _merge_notes(parts, names)
    ctx = _context(parts, run, notes)
    kw = {k: np.concatenate([getattr(p, k) for p in parts]) for k in PER_CONFIG
          if all(getattr(p, k) is not None for p in parts)}
    # fields the single-run preparation may add: per-configuration arrays are concatenated,
    # everything else is taken from the first run
    names_known = set(PER_CONFIG) | set(PER_SENSOR_FIELDS) | {"ds", "ctx", "folds", "notes"}
    for f in dataclasses.fields(DiagnosisData):
        v = [getattr(p, f.name) for p in parts]
        if f.name in names_known or not all(isinstance(x, np.ndarray) and x.ndim >= 1 for x in v):
            continue
        if all(x.shape[0] == n for x, n in zip(v, sizes)):
            kw[f.name] = np.concatenate(v)
    bg = [p.sigma_bg for p in parts]
    # one offset shared by the runs absorbs the mean of their background-mean errors
    sigma_bg = (np.sqrt(np.sum(np.stack(bg) ** 2, axis=0)) / len(bg)) if all(b is not None for b in bg) else None
    folds = [(np.flatnonzero(run != r), np.flatnonzero(run == r)) for r in range(len(parts))]
    markers = [p.marker_sigma_m for p in parts if p.marker_sigma_m is not None]
    base = dataclasses.replace(parts[0], ctx=ctx, folds=folds, sigma_bg=sigma_bg, notes=notes,
                               noise_source=_noise_source(parts, names),
                               marker_sigma_m=float(np.sqrt(np.mean(np.square(markers)))) if markers else None,
                               **kw)
    return RunsData(**{f.name: getattr(base, f.name) for f in dataclasses.fields(DiagnosisData)},
                    runs=parts, run=run, paths=names)


def _weighted_rms(per_config_rms: np.ndarray, n_used: np.ndarray) -> float:
    return float(np.sqrt(np.sum(per_config_rms**2 * n_used) / max(np.sum(n_used), 1)))


def per_run_table(res: DiagnosisResult, d: RunsData) -> list[dict]:
    """For each withheld run: the residual RMS and dipole-LM pose error before (the point
    dipole) and after (LM on the physics selected and fitted on the other runs)."""
    gap = np.asarray(res.gap_where["per_config_rms_T"])
    left = np.asarray(res.left_where["per_config_rms_T"])
    n_used = (d.w > 0).sum(axis=(1, 2))
    rows = []
    for r, name in enumerate(d.paths):
        idx = d.run_configs(r)
        rows.append({
            "run": r + 1, "dataset": name, "n_configs": int(idx.size),
            "dataset_sha256": sha256_file(name) if os.path.isfile(name) else None,
            "noise_floor_T": d.floor_rms(idx),
            "heldout_rms_before_T": _weighted_rms(gap[idx], n_used[idx]),
            "heldout_rms_after_T": _weighted_rms(left[idx], n_used[idx]),
            "pose_error_before_mm": stats(res.before["pos_mm"][idx]),
            "pose_error_after_mm": stats(res.after["pos_mm"][idx]),
            "orientation_error_before_deg": stats(res.before["ori_deg"][idx]),
            "orientation_error_after_deg": stats(res.after["ori_deg"][idx]),
        })
    return rows


#: what each number of :func:`survey_comparison` is, in which frame
DEFORMATION_FRAME = ("each sensor's distance from run 1's after the best rigid alignment of the run's survey onto "
                     "run 1's (Kabsch): how the array changed shape, in any frame")
RIGID_SHARED = ("the array's rigid move from run 1 (its centroid's displacement, and its turn) in the files' "
                "common array frame (given, not built from each run's survey)")
RIGID_TABLE = ("the array's rigid move from run 1 (its centroid's displacement, and its turn) in the frame of the "
               "tables the runs were imported from (the tracker's), through each file's import_frame_matrix")
RIGID_OWN = ("not known: each run's array frame is built from its own survey (root attribute import_frame), and "
             "not every file records the transform from the tracker's frame it was surveyed in "
             "(import_frame_matrix, written by calib import since it builds frames), so the array's "
             "move between runs is not in them")


def survey_comparison(datasets: Sequence[Dataset]) -> tuple[list[dict], dict]:
    """Each run's survey against run 1's, one row per run, and what the numbers mean
    (``{"deformation": …, "rigid": …}``). The deformation is each sensor's distance after
    the best rigid alignment (:func:`pirnet.rigid.fit_rigid`; the largest, with its sensor's
    label and the largest turn of a sensor's axes, by :func:`pirnet.survey.survey_change`, whose
    ``same`` says whether the aligned surveys are one): meaningful in any frame. The rigid move is given only where the runs share one frame — no
    file's array frame built from its own survey (``import_frame``): a frame built from each
    survey centres every run's sensors, so comparing them there shows ~0 whatever moved."""
    first = datasets[0].array
    shared = not any(ds.attrs.get("import_frame") for ds in datasets)
    to_table = [_table_frame(ds) for ds in datasets]
    tracked = not shared and all(T is not None for T in to_table)
    rows = []
    for r, ds in enumerate(datasets):
        arr = ds.array
        row = {"run": r + 1, "deformation_m": None, "deformation_max_m": None, "deformation_max_sensor": None,
               "turn_after_alignment_deg": None, "same_survey": None, "rigid_move_m": None, "rigid_turn_deg": None}
        try:
            fit = fit_rigid(arr.positions, first.positions)
        except ValueError:  # fewer than 3 sensors, or collinear: no rigid alignment
            rows.append(row)
            continue
        R = fit.transform.R
        aligned = SensorArray(fit.transform.apply(arr.positions),
                              None if arr.rotations is None else np.einsum("ij,njk->nik", R, arr.rotations))
        ch = survey_change(first.positions, first.rotations, aligned)
        row.update({"deformation_m": fit.residuals_m.tolist(), "deformation_max_m": ch.move_m,
                    "deformation_max_sensor": first.label(ch.move_sensor),
                    "turn_after_alignment_deg": float(np.degrees(ch.turn_rad)), "same_survey": ch.same})
        if shared:  # the rigid move of the array from run 1 to run r: the inverse of the alignment
            move, turn = transform_error(fit.transform.inverse(), Transform.identity(),
                                         first.positions.mean(axis=0))
            row.update({"rigid_move_m": move, "rigid_turn_deg": float(np.degrees(turn))})
        elif tracked:  # the same, with both surveys taken back to the tracker's frame
            one, this = to_table[0].apply(first.positions), to_table[r].apply(arr.positions)
            move, turn = transform_error(fit_rigid(one, this).transform, Transform.identity(), one.mean(axis=0))
            row.update({"rigid_move_m": move, "rigid_turn_deg": float(np.degrees(turn))})
        rows.append(row)
    rigid = RIGID_SHARED if shared else RIGID_TABLE if tracked else RIGID_OWN
    return rows, {"deformation": DEFORMATION_FRAME, "rigid": rigid}


def _table_frame(ds: Dataset) -> Transform | None:
    """The array frame → the frame of the table ``ds`` was imported from, when the import
    built the frame and recorded it (root attribute ``import_frame_matrix``, 4 × 4)."""
    M = ds.attrs.get("import_frame_matrix")
    if M is None or np.shape(M) != (4, 4):
        return None
    return Transform.from_matrix(np.asarray(M, float)).inverse()


def diagnose_jointly(datasets: Sequence[Dataset], *, seed: int = 0, candidates: tuple[str, ...] = EFFECTS,
                     progress: Callable[[str], None] | None = None, **prepare_kw) -> DiagnosisResult:
    """Diagnose several runs of one bench jointly, validated by leaving one run out.

    The result's ``physics`` is the selected effects refitted on every run, on the first run's
    survey (``physics.json``; another run's survey takes it by the rules of "Physics across
    runs" in docs/diagnosis.md); ``report["runs"]`` is the per-run table."""
    if len(datasets) < 2:
        raise ValueError("diagnose_jointly needs at least two runs (one run: engine.diagnose)")
    check_same_hardware(datasets)
    names = [str(ds.path) if ds.path else f"run {r + 1}" for r, ds in enumerate(datasets)]
    parts = [prepare(ds, seed=seed, **prepare_kw) for ds in datasets]
    d = combine(parts, names)
    first = datasets[0]
    base = RunsPhysics(first.array, first.magnet, {}, first.array.full_scale_T, d.ctx.body_R is not None,
                       None, first.background_mean(),
                       arrays=tuple(ds.array for ds in datasets),
                       backgrounds=tuple(ds.background_mean() for ds in datasets))
    res = diagnose_data(d, base, seed=seed, candidates=candidates, progress=progress)
    # the engine may return the data with the tracker's error estimated into the floor
    runs = per_run_table(res, res.data if isinstance(res.data, RunsData) else d)
    add_runs(res.report, names, runs, *survey_comparison(datasets))
    res.physics = res.physics.member(0)
    return res


__all__ = ["RunContext", "RunsPhysics", "RunsData", "check_same_hardware", "combine", "diagnose_jointly",
           "per_run_table", "survey_comparison"]
