"""The checks of a run's readings: ``/configs``, ``/background`` and ``/stream``.

Each check takes the :class:`~calib.data.checking.CheckedFile` under check (with the sensor
count N that :func:`calib.data.check_setup.check_array` found, when it could), reports every
problem it finds and, when its part is valid, puts what it loaded in the file's parts
(``configs``, ``background``, ``stream``). Rows an interrupted run left beyond
``n_complete`` are ignored, with a note.
"""

from __future__ import annotations

import h5py
import numpy as np

from calib.data.checking import CheckedFile, read_as
from calib.data.schema import (
    CONFIG,
    CONFIG_NAMES,
    N_COMPLETE,
    Entry,
    entry,
    shape_text,
    unmarked_nonfinite,
)

# --------------------------------------------------------------------------------------
# configurations
# --------------------------------------------------------------------------------------


def _readings(c: CheckedFile, g: h5py.Group) -> tuple[h5py.Dataset | None, int | None, int | None]:
    """/configs/B when its shape is (C, S, N, 3) with S >= 1 and N from the array; and C, S
    whenever its shape tells them (the other datasets are checked against them)."""
    e = entry("/configs/B")
    B = c.dataset(g, e, desc=shape_text(e.shape))
    if B is None:
        return None, None, None
    C, S = B.shape[0], B.shape[1]
    if B.shape[3] != 3 or (c.N is not None and B.shape[2] != c.N):
        c.bad(e.path, f"has shape {B.shape}, expected {shape_text(e.shape, N=c.N)}"
              + (" with N from /array/positions" if c.N is not None else ""))
        return None, C, S
    if S < 1:
        c.bad(e.path, f"has shape {B.shape}: no samples per configuration (S = 0)")
        return None, C, S
    return B, C, S


def _config_rows(c: CheckedFile, g: h5py.Group, e: Entry, C: int | None, S: int | None,
                 partial: bool, c_from: str) -> tuple[np.ndarray | None, bool]:
    """Per-configuration dataset ``e`` checked against the table and against C, S (None when
    /configs/B does not tell them): its first C rows, or all of them when its rows are wrong
    (None when its type or shape leave its values meaningless), and whether it is right.
    ``partial``: the file counts its complete configurations (rows beyond C are an
    interrupted run's, not a problem); ``c_from`` says where C comes from, for the message."""
    tail_txt = (shape_text(e.shape, C=C, S=S)
                + (" with C, S from /configs/B" if "S" in e.shape and S is not None else ""))
    ds = c.dataset(g, e, desc=tail_txt)
    if ds is None:
        return None, e.name not in g and not e.required
    n = ds.shape[0]
    ok = C is None or (n >= C if partial else n == C)
    if not ok:
        c.bad(e.path, f"{n} rows but {c_from}")
    known = {"C": C, "S": S}
    want = tuple(known.get(x) if isinstance(x, str) else x for x in e.tail)
    if any(w is not None and w != have for w, have in zip(want, ds.shape[1:])):
        c.bad(e.path, f"has shape {ds.shape}, expected {tail_txt}")
        return None, False
    arr = ds[:C] if ok and C is not None else ds[()]
    if e.type == "bool" and arr.dtype.kind != "b" and arr.size and not np.isin(arr, (0, 1)).all():
        c.bad(e.path, "must be boolean (0/1)")
        return None, False
    return read_as(e, arr), ok


def _config_extras(c: CheckedFile, g: h5py.Group, C: int, longest: int,
                   nc: int | None) -> dict[str, np.ndarray]:
    """The project's own datasets in /configs: per configuration when they have C rows."""
    extras: dict[str, np.ndarray] = {}
    for key in g:
        if key in CONFIG_NAMES:
            continue
        c.where = f"/configs/{key}"
        obj = g[key]
        if not isinstance(obj, h5py.Dataset):
            continue
        if obj.ndim >= 1 and C <= obj.shape[0] <= longest and (nc is not None or obj.shape[0] == C):
            extras[key] = obj[:C]
        else:
            extras[key] = obj[()]
    return extras


def check_configs(c: CheckedFile) -> None:
    """/configs: every dataset is checked even when /configs/B is missing or broken (only the
    comparisons with its C and S are then left out), and the values of each dataset whose
    shape is right (poses, readings) whatever the other datasets' problems."""
    g = c.group("/configs")
    if g is None:
        return
    B, raw_C, S = _readings(c, g)
    nc = c.n_complete(c.f, "/", raw_C, "/configs/B")
    # a file that counts its complete configurations: longer rows are an interrupted run's
    # (with a broken n_complete, reported, rows are then only held against /configs/B's)
    partial = N_COMPLETE in c.f.attrs
    C = raw_C if nc is None else nc
    c_from = (f"n_complete is {C}" if nc is not None else f"/configs/B has {C}") + " configurations"
    ok = B is not None and (nc is not None or not partial)
    rows: dict[str, np.ndarray] = {}
    good: dict[str, bool] = {}
    for e in CONFIG:
        if e.name == "B":
            continue
        arr, good[e.name] = _config_rows(c, g, e, C, S, partial, c_from)
        ok = ok and good[e.name]
        if arr is not None:
            rows[e.name] = arr
    pose = rows.get("pose")
    if pose is not None:
        if not np.isfinite(pose).all():
            i = int(np.flatnonzero(~np.isfinite(pose).all(axis=1))[0])
            c.bad("/configs/pose", f"non-finite value in configuration {i}")
            ok = False
        elif not c.axes_ok(pose, "/configs/pose"):
            ok = False
    if B is None:
        return
    parts = {k: v for k, v in rows.items() if good[k]}
    Bv = None
    if "valid" not in g or good["valid"]:  # else which readings are marked cannot be told
        c.where = "/configs/B"
        Bv = B[:C]
        valid = parts.get("valid")
        unmarked = unmarked_nonfinite(Bv, valid)
        if unmarked.any():
            i, s = (int(x) for x in np.argwhere(unmarked)[0])
            how = ("no /configs/valid marks it invalid" if valid is None
                   else "not marked invalid in /configs/valid")
            c.bad("/configs/B", f"non-finite reading at configuration {i}, sample {s}: {how} "
                                f"({int(unmarked.sum())} such readings)")
            ok = False
    longest = max([raw_C] + [g[e.name].shape[0] for e in CONFIG if e.name in parts])
    extras = _config_extras(c, g, C, longest, nc)
    if nc is not None and longest > C:
        c.note("/configs", f"{longest - C} incomplete configuration(s) after "
                           f"n_complete = {C} ignored (interrupted run)")
    if ok and Bv is not None:
        parts["B"] = read_as(entry("/configs/B"), Bv)
        parts["extras"] = extras
        c.parts["configs"] = parts


# --------------------------------------------------------------------------------------
# background and stream
# --------------------------------------------------------------------------------------


def check_background(c: CheckedFile) -> None:
    """/background: /background/B's shape and values are checked whatever /background/t's
    problems; the two are compared when both are there."""
    g = c.group("/background")
    if g is None:
        return
    eB, et = entry("/background/B"), entry("/background/t")
    B, t = c.dataset(g, eB), c.dataset(g, et)
    ok = B is not None and t is not None
    if B is not None and (B.shape[3] != 3 or (c.N is not None and B.shape[2] != c.N)):
        c.bad(eB.path, f"has shape {B.shape}, expected {shape_text(eB.shape, N=c.N)}")
        B, ok = None, False
    lengths = [x.shape[0] for x in (B, t) if x is not None]
    nc = c.n_complete(g, "/background", min(lengths) if lengths else None, "/background/B or t")
    partial = N_COMPLETE in g.attrs
    if nc is not None:
        K = nc
    elif partial:  # broken n_complete (reported): the captures both datasets hold
        K, ok = (min(lengths) if lengths else None), False
    else:
        K = None if B is None else B.shape[0]
    if B is not None and t is not None and ((not partial and t.shape[0] != K)
                                            or t.shape[1] != B.shape[1]):
        c.bad(et.path, f"has shape {t.shape}, expected ({K}, {B.shape[1]}) from /background/B")
        ok = False
    Bv = None
    if B is not None:
        Bv = read_as(eB, B[:K])
        if not np.isfinite(Bv).all():
            k, s = (int(x) for x in np.argwhere(~np.isfinite(Bv).all(axis=(2, 3)))[0])
            c.bad(eB.path, f"non-finite reading at capture {k}, sample {s}")
            ok = False
    if not ok:
        return
    if nc is not None and max(lengths) > K:
        c.note("/background", f"incomplete capture after n_complete = {K} ignored (interrupted run)")
    c.parts["background"] = (Bv, read_as(et, t[:K]))


def _stream_readings(c: CheckedFile, g: h5py.Group, out: dict) -> bool:
    eB, et = entry("/stream/B"), entry("/stream/t")
    B, t = c.dataset(g, eB), c.dataset(g, et)
    ok = B is not None and t is not None
    if B is not None and (B.shape[2] != 3 or (c.N is not None and B.shape[1] != c.N)):
        c.bad(eB.path, f"has shape {B.shape}, expected {shape_text(eB.shape, N=c.N)}")
        ok = False
        if B.shape[2] != 3:  # not readings of (x, y, z): their frames cannot be told either
            B = None
    if B is not None and t is not None and t.shape[0] != B.shape[0]:
        c.bad(et.path, f"{t.shape[0]} rows but /stream/B has {B.shape[0]} frames")
        ok = False
    if t is not None:
        out["t"] = read_as(et, t[()])
    if B is not None:
        out["B"] = read_as(eB, B[()])
        if not np.isfinite(out["B"]).all():
            i = int(np.flatnonzero(~np.isfinite(out["B"]).all(axis=(1, 2)))[0])
            c.bad(eB.path, f"non-finite reading in frame {i}")
            ok = False
    return ok


def _stream_poses(c: CheckedFile, g: h5py.Group, out: dict) -> bool:
    ep, et = entry("/stream/pose"), entry("/stream/pose_t")
    has_p, has_t = c.pair(g, ep, et)
    if not has_p and not has_t:
        return True
    ok = has_p and has_t
    pose = c.dataset(g, ep) if has_p else None
    pt = c.dataset(g, et) if has_t else None
    ok = ok and pose is not None and pt is not None
    if pose is not None and pose.shape[1] != 6:
        c.bad(ep.path, f"has shape {pose.shape}, expected {shape_text(ep.shape)}")
        pose, ok = None, False
    if pose is not None and pt is not None and pt.shape[0] != pose.shape[0]:
        c.bad(et.path, f"{pt.shape[0]} rows but /stream/pose has {pose.shape[0]}")
        ok = False
    if pt is not None:
        out["pose_t"] = read_as(et, pt[()])
    if pose is not None:
        p = out["pose"] = read_as(ep, pose[()])
        if not np.isfinite(p).all():
            c.bad(ep.path, "contains non-finite values")
            ok = False
        elif not c.axes_ok(p, ep.path):
            ok = False
    return ok


def check_stream(c: CheckedFile) -> None:
    """/stream: its readings and times, and its poses with their times (both or neither)."""
    g = c.group("/stream")
    if g is None:
        return
    out: dict[str, np.ndarray] = {}
    ok = _stream_readings(c, g, out)
    ok = _stream_poses(c, g, out) and ok
    if ok:
        c.parts["stream"] = out

