"""A long or wide table (and its background and survey tables) into a :class:`Raw` run, or the
whole arrays of a ``.mat`` file (layout ``arrays``) into one.

Configurations: frames with the same ``configs.column`` id (in order of first appearance), K
consecutive frames (``by = "every"``) or one frame each (``by = "frame"``), ordered within a
configuration by ``configs.sample`` when given, else as in the table. Every configuration
needs the same number of frames S, unless ``configs.pad_short`` pads the short ones with
invalid (NaN) readings. The configuration's pose is that of its frames, which must agree
within ``pose.agree_tol_m`` / ``pose.agree_tol_deg``: kept bit for bit when they are all the
same (one reading per configuration, or a table that repeats the pose), their mean otherwise
(and then ``pose_std`` their scatter, unless the table gives it).
"""

from __future__ import annotations

import difflib
from typing import Any

import numpy as np

from calib.data.dataset import DatasetError
from calib.data.interop.extras import array_extras, table_extras
from calib.data.interop.grouping import Frames, Raw, _angle, frames_of, row_poses, survey
from calib.data.interop.mapping import Mapping
from calib.data.interop.orient import OrientationError, magnet_axes
from calib.data.interop.tables import DataTable, matlab_class
from calib.data.interop.units import scale_values


def _groups(path: str, fr: Frames, idx: np.ndarray, *, rule: str, K: int | None,
            what: str) -> list[np.ndarray]:
    """Frames ``idx`` (table order) split into groups by ``rule``: column, every, frame, all."""
    if rule == "all":
        return [idx] if idx.size else []
    if rule == "frame":
        return [idx[i:i + 1] for i in range(idx.size)]
    if rule == "every":
        if idx.size % K:
            raise DatasetError(f"{path}: {idx.size} {what} frames are not whole groups of {K} "
                               f"({'configs' if what == 'magnet' else 'background'}.frames)")
        return [idx[i:i + K] for i in range(0, idx.size, K)]
    labels = [fr.config[i] for i in idx]
    seen: dict = {}
    for i, lab in zip(idx, labels):
        seen.setdefault(lab, []).append(i)
    out = [np.asarray(v) for v in seen.values()]
    if fr.sample is not None:
        out = [np.asarray(sorted(g.tolist(), key=lambda i: _sort_key(fr.sample[i]))) for g in out]
    return out


def _sort_key(x):
    return (0, x, "") if isinstance(x, float) else (1, 0.0, x)


def _frame_times(m: Mapping, fr: Frames) -> np.ndarray:
    if fr.t is not None:
        return fr.t
    return np.arange(fr.B.shape[0], dtype=np.float64) * m.readings.period_s


def _time_origin(m: Mapping, t: np.ndarray, bg_t: np.ndarray | None, source: str
                 ) -> tuple[np.ndarray, np.ndarray | None, str]:
    """Times in the table's unit → seconds, after subtracting the first time when
    ``time_origin = "first"`` (in the table's unit, so whole milliseconds stay exact)."""
    rd = m.readings
    if rd.time is None:  # frame index × period, already seconds
        return t, bg_t, source
    if rd.time_origin == "first":
        t0 = float(np.nanmin(np.concatenate([t.reshape(-1)] + ([] if bg_t is None else [bg_t.reshape(-1)]))))
        t = t - t0
        bg_t = None if bg_t is None else bg_t - t0
        source += f", minus its first value {t0!r}"
    if rd.time_exp10:
        source += f" × 1e{rd.time_exp10} s"
        t = scale_values(t, rd.time_exp10)
        bg_t = None if bg_t is None else scale_values(bg_t, rd.time_exp10)
    return t, bg_t, source


def constant_background(m: Mapping, M: np.ndarray, N: int, where: str) -> tuple[np.ndarray, str]:
    """A background kept as one reading per sensor and no time, a 3 × N or N × 3 matrix
    (``where`` names it; ``background.rows`` says which, needed when N = 3): the (1, 1, N, 3)
    capture in tesla, and a note on it."""
    b, key = m.background, "background.variable"
    if not isinstance(M, np.ndarray) or M.ndim != 2 or M.dtype.kind not in "biuf":
        shape = f" of shape {M.shape}" if isinstance(M, np.ndarray) else ""
        captures = "; K × S' × N × 3 captures need background.time_variable" if np.ndim(M) == 4 else ""
        raise DatasetError(f"{where}: a MATLAB {matlab_class(M)}{shape}, not a 3 × {N} or {N} × 3 "
                           f"matrix of numbers ({key}{captures})")
    fits = {"axes": (3, N), "sensors": (N, 3)}
    have = "{} × {}".format(*M.shape)
    if b.rows is not None and M.shape != fits[b.rows]:
        raise DatasetError(f"{where}: is {have}, but background.rows = {b.rows!r} says "
                           "{} × {} for {} sensors (background.rows)".format(*fits[b.rows], N))
    rows = b.rows or next((k for k, shape in fits.items() if shape == M.shape), None)
    if rows is None:
        raise DatasetError(f"{where}: is {have}; a background of {N} sensors is 3 × {N} (a row per "
                           f"axis) or {N} × 3 (a row per sensor) ({key})")
    if b.rows is None and N == 3:
        raise m.fail("background.rows", f"{where} is 3 × 3 and there are 3 sensors: say whether its "
                                        'rows are the axes x, y, z ("axes") or the sensors ("sensors")')
    B = scale_values(M.T if rows == "axes" else M, m.background_exp10)
    bad = np.flatnonzero(~np.isfinite(B).all(axis=1))
    if bad.size:
        raise DatasetError(f"{where}: sensor {m.sensor_label(int(bad[0]))}: missing or non-finite "
                           f"background value ({key})")
    return B[None, None], (f"background: {where}, {have}, one reading per sensor and no time: "
                           "one capture of one reading at t = 0")


def _timeless_background(m: Mapping, path: str, fr: Frames) -> tuple[np.ndarray, str]:
    """A background table without the time column: one reading of each sensor, at t = 0."""
    F = fr.B.shape[0]
    if F != 1:
        raise DatasetError(f"{path}: {F} background frames and no time column {m.readings.time!r} "
                           "(readings.time): a background without time is one reading of each sensor")
    bad = np.flatnonzero(~np.isfinite(fr.B[0]).all(axis=1))
    if bad.size:
        raise DatasetError(f"{path}: sensor {m.sensor_label(int(bad[0]))}: missing background value "
                           "(background readings must be complete)")
    return fr.B[None], (f"background: {path}, one reading per sensor and no time column: one "
                        "capture of one reading at t = 0")


def raw_from_table(m: Mapping, tab: DataTable, *, bg_tab: DataTable | None = None,
                   bg_matrix: tuple[str, np.ndarray] | None = None,
                   survey_tab: DataTable | None = None, N_hint: int | None = None) -> Raw:
    """The run of a long or wide table; its background from flagged rows, ``bg_tab`` or the
    constant matrix ``bg_matrix`` (where it is, its values); its survey from ``survey_tab``
    or its own columns."""
    fr, N, ctx = frames_of(m, tab, N_hint)
    r = ctx["reader"]
    notes: list[str] = []
    F = fr.B.shape[0]
    if F == 0:
        raise DatasetError(f"{tab.path}: the table has no data rows")
    mag = np.flatnonzero(~fr.background)
    if not mag.size:
        raise DatasetError(f"{tab.path}: no frames with the magnet (every row is background; "
                           "background.column)")
    cf = m.configs
    groups = _groups(tab.path, fr, mag, rule=cf.by, K=cf.frames, what="magnet")
    sizes = np.array([g.size for g in groups])
    S = int(sizes.max())
    if (sizes != S).any() and not cf.pad_short:
        c = int(np.flatnonzero(sizes != S)[0])
        raise r.bad(int(fr.first_row[groups[c][0]]), "configs.pad_short",
                    f"configuration {c} has {sizes[c]} frames, others {S} (every configuration "
                    "needs the same number; pad_short = true pads with invalid readings)")
    C = len(groups)
    t_fr = _frame_times(m, fr)
    Bfr = fr.B
    take = np.array([np.r_[g, np.full(S - g.size, g[-1])] for g in groups])  # (C, S) frame index
    present = np.array([np.r_[np.ones(g.size, bool), np.zeros(S - g.size, bool)] for g in groups])
    B = Bfr[take]
    B[~present] = np.nan
    t = t_fr[take]
    valid = None if fr.valid is None else fr.valid[take] & present
    finite = np.isfinite(B).all(axis=(2, 3))
    if not present.all():
        notes.append(f"{int((~present).sum())} missing reading(s) padded as invalid (configs.pad_short)")
        valid = present if valid is None else valid
    if not (finite | ~present).all():
        n_bad = int((~finite & present).sum())
        notes.append(f"{n_bad} reading(s) with missing field values marked invalid")
        valid = finite if valid is None else valid & finite
    temperature = None if fr.temperature is None else fr.temperature[take]

    # poses: every row of a configuration's frames against its first row
    cfg_of_frame = np.full(F, -1)
    for c, g in enumerate(groups):
        cfg_of_frame[g] = c
    row_cfg = cfg_of_frame[fr.row_frame]
    rows = np.flatnonzero(row_cfg >= 0)
    pos, axis = row_poses(m, r, rows)
    ref_row = np.array([fr.first_row[g[0]] for g in groups])
    where = np.full(fr.row_frame.size, -1)
    where[rows] = np.arange(rows.size)
    ref = where[ref_row[row_cfg[rows]]]
    d_pos = np.linalg.norm(pos - pos[ref], axis=1)
    d_ang = _angle(axis, axis[ref]) if rows.size else np.zeros(0)
    for d, tol, what, key in ((d_pos, m.pose.agree_tol_m, "position (m)", "pose.agree_tol_m"),
                              (d_ang, m.pose.agree_tol_deg, "axis (deg)", "pose.agree_tol_deg")):
        beyond = np.flatnonzero(d > tol)
        if beyond.size:
            k = int(beyond[0])
            raise r.bad(int(rows[k]), key, f"configuration {row_cfg[rows[k]]}: magnet {what} differs "
                                           f"from {tab.row_label(int(ref_row[row_cfg[rows[k]]]))} by "
                                           f"{d[k]:.4g}, beyond {tol:g}")
    pose = np.concatenate([pos[where[ref_row]], axis[where[ref_row]]], axis=1)
    exact = np.ones(C, dtype=bool)
    np.logical_and.at(exact, row_cfg[rows], (pos == pos[ref]).all(axis=1) & (axis == axis[ref]).all(axis=1))
    pose_std = None
    p = m.pose
    if p.std is not None:
        std = r.stack(p.std, "pose.std")
        std[:, :3] = np.stack([r.numbers(n, "pose.std", p.exp10) for n in p.std[:3]], axis=1)
        pose_std = std[ref_row]
    if not exact.all():
        fr_rows = fr.first_row[take]  # (C, S) first row of each frame
        P = pos[where[fr_rows]]
        U = axis[where[fr_rows]]
        w = present[:, :, None].astype(float)
        n = present.sum(axis=1)[:, None]
        mean_p = (P * w).sum(axis=1) / n
        mean_u = (U * w).sum(axis=1)
        mean_u /= np.linalg.norm(mean_u, axis=1, keepdims=True)
        moving = ~exact
        pose[moving] = np.concatenate([mean_p, mean_u], axis=1)[moving]
        notes.append(f"{int(moving.sum())} configuration(s) have frames whose poses differ (within "
                     "pose.agree_tol_m / agree_tol_deg): their mean pose is used")
        if pose_std is None:
            var_p = (((P - mean_p[:, None]) ** 2) * w).sum(axis=1) / n
            var_u = (((U - mean_u[:, None]) ** 2) * w).sum(axis=1) / n
            pose_std = np.sqrt(np.concatenate([var_p, var_u], axis=1))
            notes.append("pose_std computed as the scatter of the frames' poses")
    tcp = None
    if cf.tcp is not None:
        tcp = r.stack(cf.tcp, "configs.tcp")[ref_row]
    extras = table_extras(m, r, fr, take, present, N)

    # background captures
    bg_B = bg_t = None
    bg_sets: list[tuple[Frames, np.ndarray, np.ndarray]] = []
    bg_idx = np.flatnonzero(fr.background)
    if bg_idx.size:
        bg_sets.append((fr, bg_idx, t_fr))
    constant = None if bg_matrix is None else constant_background(m, bg_matrix[1], N, bg_matrix[0])
    if bg_tab is not None:
        bfr, _, _ = frames_of(m, bg_tab, N, background_table=True)
        if bfr.t is None and m.readings.time is not None:
            constant = _timeless_background(m, bg_tab.path, bfr)
        else:
            bg_sets.append((bfr, np.arange(bfr.B.shape[0]), _frame_times(m, bfr)))
    caps_B, caps_t = [], []
    b = m.background
    for bset, idx, tt in bg_sets:
        rule = {"same": cf.by, "all": "all", "every": "every"}[b.capture]
        K = cf.frames if b.capture == "same" else b.frames
        if rule == "column" and bset.config is None:
            rule = "all"
        for g in _groups(tab.path if bset is fr else bg_tab.path, bset, idx, rule=rule, K=K, what="background"):
            caps_B.append(bset.B[g])
            caps_t.append(tt[g])
    if caps_B:
        lens = {c.shape[0] for c in caps_B}
        if len(lens) > 1:
            raise DatasetError(f"{tab.path}: background captures have {sorted(lens)} frames; the "
                               "format needs one count (background.capture = \"all\" or \"every\")")
        bg_B, bg_t = np.stack(caps_B), np.stack(caps_t)
        if not np.isfinite(bg_B).all():
            k = int(np.flatnonzero(~np.isfinite(bg_B).all(axis=(1, 2, 3)))[0])
            raise DatasetError(f"{tab.path}: background capture {k} has missing field values "
                               "(background readings must be complete)")
    time_source = f"column {m.readings.time!r}"
    if m.readings.time is None:
        time_source = (f"frame index in the table × {m.readings.period_s!r} s "
                       "(the table has no time column)")
    t, bg_t, time_source = _time_origin(m, t, bg_t, time_source)
    if constant is not None:  # at t = 0 as stated, whatever the run's time origin
        (bg_B, note), bg_t = constant, np.zeros((1, 1))
        notes.append(note)
    raw = Raw(B=B, t=t, pose=pose, valid=valid, temperature=temperature, pose_std=pose_std, tcp=tcp,
              background_B=bg_B, background_t=bg_t, extras=extras, n_rows=ctx["rows"], n_frames=F,
              time_source=time_source, notes=notes)
    if m.sensors.survey is not None:
        sv = survey(m, tab if survey_tab is None else survey_tab, N)
        raw.positions, raw.rotations = sv.positions, sv.rotations
        raw.survey_rms_m, raw.survey_count = sv.rms_m, sv.count
    return raw


# --------------------------------------------------------------------------------------
# layout = arrays (.mat with the format's shapes)
# --------------------------------------------------------------------------------------


def mat_variable(m: Mapping, variables: dict, name: str, key: str, path: str) -> Any:
    """The variable ``name`` (mapping key ``key``); a missing one refused with close matches."""
    if name not in variables:
        near = difflib.get_close_matches(name, list(variables), n=3, cutoff=0.5)
        raise m.fail(key, f"no variable {name!r} in {path}" + (
            f" (close matches: {', '.join(map(repr, near))})" if near else
            f" (variables: {', '.join(map(repr, list(variables)[:8]))})"))
    return variables[name]


def array_variable(m: Mapping, variables: dict, name: str, key: str, path: str, shape: tuple,
         kinds: str = "biuf") -> np.ndarray:
    """A variable with the given shape (None entries: any size); MATLAB drops trailing
    singleton dimensions, so they are put back."""
    v = mat_variable(m, variables, name, key, path)
    if not isinstance(v, np.ndarray) or v.dtype.kind not in kinds:
        raise DatasetError(f"{path}: {name}: not a numeric array ({key})")
    if v.ndim < len(shape):
        v = v.reshape(v.shape + (1,) * (len(shape) - v.ndim))
    ok = v.ndim == len(shape) and all(s is None or s == x for s, x in zip(shape, v.shape))
    if not ok:
        want = "(" + ", ".join("·" if s is None else str(s) for s in shape) + ")"
        raise DatasetError(f"{path}: {name}: has shape {v.shape}, expected {want} ({key})")
    return v


def raw_from_arrays(m: Mapping, variables: dict, path: str, N_hint: int | None) -> Raw:
    f, p, rd, b = m.field, m.pose, m.readings, m.background
    Bv = array_variable(m, variables, f.variable, "field.variable", path, (None, None, N_hint, 3), "f")
    C, S, N, _ = Bv.shape
    B = scale_values(Bv, f.exp10) if f.exp10 else Bv.astype(np.float64)
    k = {"axis": 3, "rotvec": 3, "quat_wxyz": 4, "quat_xyzw": 4, "matrix": 9}[p.orientation.convention]
    P = array_variable(m, variables, p.variable, "pose.variable", path, (C, 3 + k)).astype(np.float64)
    pos = scale_values(P[:, :3], p.exp10)
    o = p.orientation
    try:
        axis = magnet_axes(o.convention, P[:, 3:], o.magnetic_axis, tol=o.unit_tol,
                           angle_unit=o.angle_unit, matrix_order=o.matrix_order)
    except OrientationError as e:
        raise DatasetError(f"{path}: {p.variable}: configuration {e.row}: {e.what} "
                           f"(pose.orientation; pose.unit_tol)") from None
    if not np.isfinite(pos).all():
        c = int(np.flatnonzero(~np.isfinite(pos).all(axis=1))[0])
        raise DatasetError(f"{path}: {p.variable}: configuration {c}: non-finite position (pose.variable)")
    raw = Raw(B=B, t=np.zeros((C, S)), pose=np.concatenate([pos, axis], axis=1), n_rows=C * S,
              n_frames=C * S)
    if rd.time is not None:
        raw.t = array_variable(m, variables, rd.time, "readings.time", path, (C, S)).astype(np.float64)
        raw.time_source = f"variable {rd.time!r}"
    else:
        raw.t = np.arange(C * S, dtype=np.float64).reshape(C, S) * rd.period_s
        raw.time_source = f"reading index × {rd.period_s!r} s (the file has no time variable)"
    if rd.valid is not None:
        v = array_variable(m, variables, rd.valid, "readings.valid", path, (C, S))
        if not np.isin(v, (0, 1)).all():
            raise DatasetError(f"{path}: {rd.valid}: must be logical (0/1) (readings.valid)")
        raw.valid = v.astype(bool)
    if rd.temperature is not None:
        raw.temperature = scale_values(array_variable(m, variables, rd.temperature, "readings.temperature",
                                            path, (C, S)), 0, rd.temperature_offset)
    if p.std is not None:
        std = array_variable(m, variables, p.std, "pose.std", path, (C, 6)).astype(np.float64)
        raw.pose_std = np.concatenate([scale_values(std[:, :3], p.exp10), std[:, 3:]], axis=1)
    if m.configs.tcp is not None:
        raw.tcp = array_variable(m, variables, m.configs.tcp, "configs.tcp", path, (C, 6)).astype(np.float64)
    constant = None
    if b.time_variable is not None:
        bB = array_variable(m, variables, b.variable, "background.variable", path, (None, None, N, 3), "f")
        raw.background_B = scale_values(bB, m.background_exp10)
        raw.background_t = array_variable(m, variables, b.time_variable, "background.time_variable", path,
                                  bB.shape[:2]).astype(np.float64)
    elif b.variable is not None:  # no times: a constant 3 × N or N × 3 matrix
        constant = constant_background(m, mat_variable(m, variables, b.variable, "background.variable",
                                                       path), N, f"{path}: {b.variable}")
    raw.extras = array_extras(m, variables, path, C)
    raw.t, raw.background_t, raw.time_source = _time_origin(m, raw.t, raw.background_t, raw.time_source)
    if constant is not None:
        (raw.background_B, note), raw.background_t = constant, np.zeros((1, 1))
        raw.notes.append(note)
    s = m.sensors
    if s.positions_variable is not None:
        raw.positions = scale_values(array_variable(m, variables, s.positions_variable,
                                          "sensors.positions_variable", path, (N, 3)), s.exp10)
    if s.rotations_variable is not None:
        raw.rotations = array_variable(m, variables, s.rotations_variable, "sensors.rotations_variable", path,
                             (N, 3, 3)).astype(np.float64)
    finite = np.isfinite(B).all(axis=(2, 3))
    if not finite.all() and (raw.valid is None or (raw.valid & ~finite).any()):
        raw.notes.append(f"{int((~finite).sum())} reading(s) with non-finite field values marked invalid")
        raw.valid = finite if raw.valid is None else raw.valid & finite
    return raw
