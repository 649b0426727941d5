"""What the page is sent: a frame, a collection's progress, the array, turned into JSON-ready
dicts (``calib-view/1``).

Units on the wire are SI, and every key that carries a quantity says its unit (``_m``, ``_T``,
``_s``, ``_deg``); the page turns them into mm and µT when it draws them (the display edge).
Numbers that are not finite go out as ``null`` (JSON has no NaN).

- :func:`setup_message` — the array as surveyed: each sensor's place in the array frame, its
  label, the array's plane (a least-squares fit of the sensor places; the page's top view is
  drawn in it), the full scale and the field range the colours span.
- :func:`frame_message` — one frame: per sensor the field in the array frame, its part in the
  array plane (the arrow) and along the plane's normal, its magnitude, a colour and a level
  (0–1, log scale over :func:`field_range_T`) for the arrow's length, and its state
  (``ok``, ``saturated``: finite but left out by the validity rule, i.e. at full scale or
  flagged overflowed; ``invalid``: not finite); the magnet's estimated pose, the tracker's,
  the error between them, the quality verdict (names of :data:`calib.track.run.TRACK_FLAGS`
  bits) and the latency.
- :func:`progress_message` — a collection: configuration k of N, retakes, saturated readings,
  frames lost, elapsed and remaining time, and why it stopped.
- :func:`end_message` — the source has finished (or stopped, and why), with the page's drops.
"""

from __future__ import annotations

import math

import numpy as np

from pirnet.geometry import SensorArray
from pirnet.metrics import orientation_error_deg, position_error

SCHEMA = "calib-view/1"

#: the lower end of the colour and arrow scale: under this a sensor sees no magnet (the
#: QMC5883L's noise is ~0.1 µT per reading, the Earth's field is subtracted with the background)
FIELD_FLOOR_T = 1e-6
#: the upper end when the array declares no full scale: the QMC5883L's ±8 G range
DEFAULT_FULL_SCALE_T = 8e-4

# viridis at five stops: dark blue (weak) to yellow (strong); readable on white and for the
# common colour-vision deficiencies
_STOPS = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=float)


def _num(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _vec(v) -> list | None:
    v = np.asarray(v, dtype=float).reshape(-1)
    return [float(a) for a in v] if np.isfinite(v).all() else None


def array_plane(positions) -> dict:
    """The plane the sensors lie in (least squares): its origin (the sensors' centroid, m), two
    orthonormal in-plane axes ``e1`` (the array's x projected into the plane) and ``e2``, and
    the ``normal`` (turned towards the array's +z, the side the magnet is on)."""
    p = np.asarray(positions, dtype=float)
    c = p.mean(axis=0)
    d = p - c
    if len(p) >= 3 and np.linalg.matrix_rank(d, tol=1e-9) >= 2:
        n = np.linalg.svd(d, full_matrices=False)[2][-1]
    else:  # a line or a point: the array frame's own plane
        n = np.array([0.0, 0.0, 1.0])
    if n[2] < 0 or (n[2] == 0 and n.sum() < 0):
        n = -n
    x = np.array([1.0, 0.0, 0.0])
    e1 = x - n * (x @ n)
    if np.linalg.norm(e1) < 1e-6:  # the normal lies along x
        e1 = np.array([0.0, 1.0, 0.0]) - n * n[1]
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    return {"origin_m": _vec(c), "e1": _vec(e1), "e2": _vec(e2), "normal": _vec(n)}


def field_range_T(array: SensorArray) -> tuple[float, float]:
    """The magnitudes the colour scale spans: :data:`FIELD_FLOOR_T` to the full scale."""
    fs = array.full_scale_T or DEFAULT_FULL_SCALE_T
    return FIELD_FLOOR_T, max(float(fs), 10 * FIELD_FLOOR_T)


def field_level(magnitude_T, lo_T: float, hi_T: float) -> np.ndarray:
    """(…) in [0, 1]: where each magnitude lies between ``lo_T`` and ``hi_T`` on a log scale
    (0 at or under ``lo_T``, 1 at or over ``hi_T``; non-finite: 0)."""
    m = np.asarray(magnitude_T, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.log(np.maximum(m, lo_T) / lo_T) / math.log(hi_T / lo_T)
    return np.where(np.isfinite(s), np.clip(s, 0.0, 1.0), 0.0)


def level_color(level) -> list[str]:
    """``#rrggbb`` of each level (0–1) on the viridis ramp."""
    s = np.clip(np.asarray(level, dtype=float).reshape(-1), 0.0, 1.0) * (len(_STOPS) - 1)
    i = np.minimum(s.astype(int), len(_STOPS) - 2)
    f = (s - i)[:, None]
    rgb = np.rint(_STOPS[i] * (1 - f) + _STOPS[i + 1] * f).astype(int)
    return [f"#{r:02x}{g:02x}{b:02x}" for r, g, b in rgb]


def setup_message(array: SensorArray, *, source: str, kind: str, method: str | None = None,
                  n_frames: int | None = None, n_configs: int | None = None) -> dict:
    """The array and what is shown (see the module's description); ``kind``: ``stream`` (a
    track, live or replayed), ``run`` (a collected run replayed) or ``collect``."""
    lo, hi = field_range_T(array)
    return {
        "type": "setup", "schema": SCHEMA, "source": source, "kind": kind, "method": method,
        "n_frames": n_frames, "n_configs": n_configs,
        "sensors": [{"index": i, "label": array.label(i), "position_m": _vec(array.positions[i])}
                    for i in range(array.n)],
        "plane": array_plane(array.positions),
        "full_scale_T": None if array.full_scale_T is None else float(array.full_scale_T),
        "field_range_T": [lo, hi],
    }


def sensor_states(B, valid=None, saturated=None) -> list[str]:
    """Each sensor's state: ``invalid`` (a component not finite), ``saturated`` (finite, but
    left out by the validity rule — ``valid`` false on a component — or flagged in
    ``saturated``), else ``ok``."""
    B = np.asarray(B, dtype=float)
    finite = np.isfinite(B).all(axis=-1)
    left_out = np.zeros(len(B), dtype=bool)
    if valid is not None:
        v = np.asarray(valid, dtype=bool)
        left_out |= ~(v if v.ndim == 1 else v.all(axis=-1))
    if saturated is not None:
        left_out |= np.asarray(saturated, dtype=bool).reshape(len(B))
    return ["invalid" if not f else "saturated" if s else "ok" for f, s in zip(finite, left_out)]


def _pose(p) -> dict | None:
    p = None if p is None else np.asarray(p, dtype=float).reshape(-1)
    if p is None or p.shape != (6,) or not np.isfinite(p).all():
        return None
    u = p[3:] / (np.linalg.norm(p[3:]) or 1.0)
    return {"position_m": _vec(p[:3]), "axis": _vec(u)}


def frame_message(array: SensorArray, plane: dict, B, *, k: int, t_s: float, valid=None, saturated=None,
                  pose=None, tracker=None, reasons: list[str] | None = None, latency_s: float | None = None,
                  n_frames: int | None = None, extra: dict | None = None) -> dict:
    """One frame (module description). ``B`` (N, 3) T, sensor axes; ``valid``: the validity
    rule's (N,) or (N, 3) mask; ``saturated`` (N,) flags; ``pose``, ``tracker``: (6,) poses
    in the array frame (None or NaN: none); ``reasons``: why the frame cannot be trusted
    (empty: a good frame, None: not judged); ``extra``: more keys (e.g. the solver's rate)."""
    Ba = array.to_array_frame(np.asarray(B, dtype=float))  # the readings (sensor axes) in the array frame
    e1, e2, n = (np.asarray(plane[k_]) for k_ in ("e1", "e2", "normal"))
    mag = np.linalg.norm(Ba, axis=1)
    lo, hi = field_range_T(array)
    level = field_level(mag, lo, hi)
    colors = level_color(level)
    states = sensor_states(B, valid, saturated)
    finite = np.isfinite(Ba).all(axis=1).tolist()
    b_l, ip_l = Ba.tolist(), (Ba @ np.stack([e1, e2]).T).tolist()
    n_l, m_l, lv_l = (Ba @ n).tolist(), mag.tolist(), level.tolist()
    sensors = [{"i": i, "state": states[i], "B_T": b_l[i], "inplane_T": ip_l[i], "normal_T": n_l[i],
                "magnitude_T": m_l[i], "level": lv_l[i], "color": colors[i]} if finite[i] else
               {"i": i, "state": states[i], "B_T": None, "inplane_T": None, "normal_T": None, "magnitude_T": None,
                "level": 0.0, "color": "#9e9e9e"} for i in range(len(Ba))]
    est, trk = _pose(pose), _pose(tracker)
    error = None
    if est is not None and trk is not None:
        pe, te = np.asarray(pose, dtype=float)[None], np.asarray(tracker, dtype=float)[None]
        error = {"position_m": float(position_error(pe, te)[0]), "axis_deg": float(orientation_error_deg(pe, te)[0])}
    msg = {"type": "frame", "k": int(k), "n_frames": n_frames, "t_s": _num(t_s), "sensors": sensors,
           "magnet": est, "tracker": trk, "error": error,
           "quality": None if reasons is None else {"ok": not reasons, "reasons": list(reasons)},
           "latency_s": None if latency_s is None else _num(latency_s)}
    if extra:
        msg.update(extra)
    return msg


def progress_message(done: int, total: int, *, elapsed_s: float, retakes: int = 0, saturated: int = 0,
                     frames_lost: int = 0, done_at_start: int = 0, state: str = "collecting",
                     stopped: str | None = None) -> dict:
    """A collection's progress: ``done`` of ``total`` configurations (``done_at_start`` of them
    were in the file before: a resumed run), and the time left at the pace of this session
    (None until one configuration is done)."""
    new = done - done_at_start
    left = None
    if new > 0 and elapsed_s > 0:
        left = (total - done) * elapsed_s / new
    return {"type": "progress", "done": int(done), "n_configs": int(total), "config": min(int(done) + 1, int(total)),
            "retakes": int(retakes), "saturated": int(saturated), "frames_lost": int(frames_lost),
            "elapsed_s": _num(elapsed_s), "time_left_s": None if left is None else _num(left),
            "state": state, "stopped": stopped}


def end_message(*, state: str, reason: str | None = None, shown: int = 0, published: int = 0,
                dropped: int = 0) -> dict:
    """The source has finished: ``state`` ``done`` or ``stopped`` (``reason``: why), how many
    frames were built for the page (``published``) and how many the slowest tab lost."""
    return {"type": "end", "state": state, "reason": reason, "published": int(published), "shown": int(shown),
            "dropped": int(dropped)}


def reason_names(bits: int, flags: dict) -> list[str]:
    """The names of the bits set in ``bits`` (``flags``: name → bit)."""
    return [name for name, bit in flags.items() if int(bits) & bit]
