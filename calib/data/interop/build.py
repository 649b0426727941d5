"""A :class:`~calib.data.interop.grouping.Raw` run and its mapping into a
:class:`~calib.data.dataset.Dataset`: sensor positions and orientations, the array frame,
the magnet, the attributes.

Frames. With ``frame.build = "given"`` the table's coordinates are the array frame and are
kept bit for bit. With ``"from_sensors"`` (a tracker that surveys the sensors and the magnet
in its own frame) the array frame is built from the sensor positions, right-handed: origin
at their centroid, z the normal of their best-fit plane pointing towards the magnet (the
mean magnet position has z > 0), x along the first grid index (the mean of the last grid
row minus that of the first) or along ``frame.x_from = [i, j]`` (sensor i → j), projected
into the plane, y = z × x. Magnet positions and axes, sensor positions and surveyed sensor
rotations are moved into it (:class:`pirnet.rigid.Transform`); sensor axes given in the
mapping (``sensors.axes`` / ``sensors.rotations``) describe how the chips sit on the board
and are already relative to the array frame.
"""

from __future__ import annotations

import numpy as np

from calib.config.loader import ProcedureError
from calib.data.dataset import Dataset, DatasetError
from calib.data.interop.grouping import Raw
from calib.data.interop.mapping import Mapping
from pirnet.geometry import SensorArray
from pirnet.rigid import Transform


def array_frame(m: Mapping, positions: np.ndarray, magnet_positions: np.ndarray) -> Transform:
    """The transform table frame → array frame built from the sensor positions (module doc)."""
    N = positions.shape[0]
    if N < 3:
        raise m.fail("frame.build", f"building the array frame needs at least 3 sensors, got {N}")
    o = positions.mean(axis=0)
    X = positions - o
    _, sv, Vt = np.linalg.svd(X, full_matrices=True)
    if sv[1] <= 1e-9 * max(sv[0], 1e-300):
        raise m.fail("frame.build", "the sensor positions are collinear: no sensor plane")
    z = Vt[2]
    side = float(np.mean((magnet_positions - o) @ z))
    if side == 0.0:
        raise m.fail("frame.build", "the magnet lies in the sensor plane on average: cannot tell "
                                    "which side is the workspace")
    if side < 0:
        z = -z
    base = m.sensors.index_base
    if m.x_from is not None:
        i, j = (k - base for k in m.x_from)
        if not (0 <= i < N and 0 <= j < N):
            raise m.fail("frame.x_from", f"{list(m.x_from)}: sensors are numbered {base}..{base + N - 1}")
        d = positions[j] - positions[i]
        key = "frame.x_from"
    else:
        rows, cols = m.sensors.grid_shape
        if rows < 2:
            raise m.fail("frame.x_from", "a grid with one row has no first-index direction; give x_from")
        g = positions.reshape(rows, cols, 3)
        d = g[-1].mean(axis=0) - g[0].mean(axis=0)
        key = "sensors.grid_shape"
    x = d - (d @ z) * z
    if np.linalg.norm(x) <= 1e-9 * max(np.linalg.norm(d), 1e-300):
        raise m.fail(key, "the x direction is normal to the sensor plane")
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: the array axes in table coordinates
    return Transform(R, -(R @ o))


def _sensor_count(m: Mapping, what: str, n: int, N: int, key: str) -> None:
    if n != N:
        raise ProcedureError(f"{m.file}: {key}: {n} sensors, but the table has {N} ({what}; "
                             "sensor count mismatch)")


def _survey_scatter(m: Mapping, raw: Raw, notes: list[str]) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Each sensor's survey scatter and count: measured from [sensors.survey] (the rule kept
    noted), or as the mapping gives them (an export's), or None."""
    s = m.sensors
    if raw.survey_count is not None:
        sv = s.survey
        kept = ("the mean of each sensor's surveys" if sv.reduce == "mean" else
                "the first survey of each sensor")
        if raw.survey_count.max() > 1:
            notes.append(f"sensor positions: {kept} (sensors.survey.reduce = {sv.reduce!r}); a survey "
                         f"beyond {sv.tol_m * 1e3:g} mm or {sv.tol_deg:g}° of it is refused "
                         "(sensors.survey.tol_m, tol_deg)")
        return raw.survey_rms_m, raw.survey_count
    return s.survey_rms_m, s.survey_count


def build_dataset(m: Mapping, raw: Raw, attrs: dict) -> tuple[Dataset, list[str]]:
    """The dataset (``source = "imported"``) and the notes on what was done."""
    notes: list[str] = []
    C, S, N, _ = raw.B.shape
    s = m.sensors
    if s.positions is not None:
        pos, key = s.positions, "sensors.positions"
    elif raw.positions is not None:
        pos, key = raw.positions, ("sensors.survey" if s.survey is not None else "sensors.positions_variable")
    elif s.pitch_m is not None:
        rows, cols = s.grid_shape
        pos = SensorArray.grid(rows, cols, pitch_m=s.pitch_m[0], pitch_y_m=s.pitch_m[1]).positions
        key = "sensors.grid_shape"
    else:
        raise m.fail("sensors.positions", "no sensor positions: give positions, grid_shape with "
                                          "pitch, a [sensors.survey] or positions_variable")
    _sensor_count(m, "positions", pos.shape[0], N, key)
    board = s.rotations
    if board is not None and board.ndim == 3:
        _sensor_count(m, "one rotation each", board.shape[0], N, "sensors.axes / sensors.rotations")
    table_rot = raw.rotations
    if table_rot is not None:
        _sensor_count(m, "rotations", table_rot.shape[0], N, "sensors.survey.orientation")
    pose = raw.pose.copy()
    pose_std = None if raw.pose_std is None else raw.pose_std.copy()
    if m.frame_build == "from_sensors":
        T = array_frame(m, pos, pose[:, :3])
        pos = T.apply(pos)
        pose[:, :3] = T.apply(pose[:, :3])
        pose[:, 3:] = T.apply_vector(pose[:, 3:])
        pose[:, 3:] /= np.linalg.norm(pose[:, 3:], axis=1, keepdims=True)
        if table_rot is not None:
            table_rot = np.einsum("ij,njk->nik", T.R, table_rot)
        if pose_std is not None:  # independent per-axis scatter, re-expressed in the new axes
            R2 = T.R ** 2
            pose_std = np.concatenate([np.sqrt(pose_std[:, :3] ** 2 @ R2.T),
                                       np.sqrt(pose_std[:, 3:] ** 2 @ R2.T)], axis=1)
        notes.append("array frame built from the sensor positions (frame.build = "
                     f"\"from_sensors\"): origin {np.round(T.inverse().t * 1e3, 3).tolist()} mm "
                     "in the table's frame")
        attrs = dict(attrs, import_frame="built from the sensor positions: centroid, plane "
                                         "normal towards the magnet, x along the first grid index",
                     import_frame_matrix=T.matrix)  # 4 × 4, the table's frame → the array frame
    if board is not None:
        rotations = np.broadcast_to(board, (N, 3, 3)).copy()
    else:
        rotations = table_rot
    try:
        array = SensorArray(positions=pos, rotations=rotations, grid_shape=s.grid_shape,
                            sensor_model=s.sensor_model, full_scale_T=s.full_scale_T, lsb_T=s.lsb_T,
                            labels=[m.sensor_label(i) for i in range(N)])
    except ValueError as e:
        raise m.fail("sensors.grid_shape", str(e)) from None
    rms, count = _survey_scatter(m, raw, notes)
    below = int((pose[:, 2] <= 0).sum())
    if below:
        notes.append(f"{below} configuration(s) have the magnet at z <= 0 (below the sensor plane?)")
    dtype = np.float32 if m.field.dtype == "float32" else np.float64
    B = raw.B.astype(dtype)
    if dtype == np.float32:
        lost = np.isfinite(raw.B) & (B.astype(np.float64) != raw.B)
        if lost.any():
            notes.append(f"{int(lost.sum())} field value(s) rounded to float32 (field.dtype)")
    bg_dtype = {"float32": np.float32, "float64": np.float64}[m.background.dtype or m.field.dtype]
    attrs = dict(attrs, source="imported", import_time=raw.time_source)
    ds = Dataset(path=None, attrs=attrs, array=array, magnet=m.magnet, pose=pose, B=B, t=raw.t,
                 valid=raw.valid, pose_std=pose_std, temperature=raw.temperature, tcp=raw.tcp,
                 background_B=None if raw.background_B is None else raw.background_B.astype(bg_dtype),
                 background_t=raw.background_t, extras=dict(raw.extras), survey_rms_m=rms,
                 survey_count=count)
    if not np.isfinite(pose).all():
        raise DatasetError(f"{m.file}: pose: non-finite magnet pose after conversion")
    return ds, notes
