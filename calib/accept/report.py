"""The acceptance report: ``acceptance.json`` and a self-contained ``report.html`` (and
``report.pdf``) a reviewer signs.

The page, in this order: the verdict banner and the criteria table (the first screen); the
Table II analogue (mean ± std and p95 of the position and orientation errors, per-frame
latency, per method); the error maps over the workspace and the error against height (the
paper's Figs. 7–8); the field correction at sample poses when a model was given (Fig. 4); the
few-shot curve when a study is given (Fig. 6); the diagnosis summary when a diagnosis.json is
given; the flagged frames and why; notes; provenance. Every figure is a PNG embedded as a
``data:`` URI (:mod:`calib.reports.html`); nothing is fetched.
"""

from __future__ import annotations

import base64
import os
from pathlib import Path

import numpy as np

from calib.accept.criteria import display
from calib.accept.run import Acceptance, read_json_input
from calib.data.files import check_output, json_text, sha256_file, write_text
from calib.reports.heights import height_groups
from calib.reports.html import Raw, esc, figure, figure_uri, page, section, table, verdict_banner

#: the files :func:`write_report` writes into its folder
OUTPUTS = {"acceptance": "acceptance.json", "report": "report.html", "pdf": "report.pdf"}
STUDY_SCHEMA = "pirnet-few-shot/"
DIAGNOSIS_SCHEMA = "pirnet-diagnosis/"

_COLOURS = {"lm": "tab:grey", "physics": "tab:orange", "loop": "tab:blue", "lut": "tab:green",
            "lut_inverse": "tab:olive", "resnet": "tab:red"}
_MARKERS = {"lm": "o", "physics": "s", "loop": "D", "lut": "^", "lut_inverse": "v", "resnet": "x"}
_MAX_FLAGGED_ROWS = 60


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _name(acc: Acceptance, key: str) -> str:
    """A method's short name (the benchmark's ``name``, e.g. "PIRNet-LUT, inverse")."""
    return acc.methods[key]["name"]


def _norm(values: np.ndarray):
    """One colour scale for every panel: logarithmic when the errors span over a decade."""
    from matplotlib.colors import LogNorm, Normalize

    v = values[np.isfinite(values) & (values > 0)]
    if v.size == 0:
        return Normalize(0, 1)
    lo, hi = np.percentile(v, 1), v.max()
    if hi > 10 * lo:
        return LogNorm(max(lo, hi * 1e-4), hi)
    return Normalize(0, hi)


def error_map_figure(acc: Acceptance) -> str:
    """Position error over the workspace (the recorded x, y of each validation frame): one row
    per method, one column per height band; x horizontal in every panel, the axes shared,
    one colour scale for all."""
    plt = _plt()
    keys = list(acc.methods)
    gt = acc.localization.frames.gt
    groups, titles, _ = height_groups(gt[:, 2], 4)
    errs = {k: acc.paradigms.localizations[k].pos_err_m * 1e3 for k in keys}
    norm = _norm(np.concatenate(list(errs.values())))
    nr, nc = len(keys), len(groups)
    fig, axes = plt.subplots(nr, nc, figsize=(2.35 * nc + 1.6, 2.05 * nr + 0.9), sharex=True, sharey=True,
                             squeeze=False, layout="constrained")
    x, y = gt[:, 0] * 1e3, gt[:, 1] * 1e3
    pad = 0.08 * max(np.ptp(x), np.ptp(y), 1.0)
    sc = None
    for i, k in enumerate(keys):
        for j, g in enumerate(groups):
            ax = axes[i, j]
            order = g[np.argsort(errs[k][g])]  # the worst frames drawn last, on top
            sc = ax.scatter(x[order], y[order], c=np.maximum(errs[k][order], 1e-9), cmap="viridis", norm=norm,
                            s=34, edgecolors="k", linewidths=0.3)
            ax.set_xlim(x.min() - pad, x.max() + pad)
            ax.set_ylim(y.min() - pad, y.max() + pad)
            ax.set_aspect("equal", adjustable="box")
            ax.tick_params(labelsize=7)
            if i == 0:
                ax.set_title(titles[j], fontsize=9)
            if i == nr - 1:
                ax.set_xlabel("x (mm)", fontsize=8)
            if j == 0:
                ax.set_ylabel(f"{_name(acc, k)}\ny (mm)", fontsize=8)
    cb = fig.colorbar(sc, ax=axes, label="position error (mm)", shrink=min(1.0, 0.35 + 0.12 * nr))
    cb.ax.yaxis.set_major_formatter(_plain())
    fig.suptitle("position error over the workspace, per method and height", fontsize=10)
    return figure_uri(fig)


def _plain():
    """Tick labels as plain numbers (0.1, 1, 10), not powers of ten."""
    from matplotlib.ticker import FuncFormatter

    return FuncFormatter(lambda v, _: f"{v:g}")


def _bars(mean: np.ndarray, std: np.ndarray, log: bool) -> np.ndarray:
    """± 1 std; on a log axis the lower bar is clipped to stay above zero."""
    return np.vstack([np.minimum(std, 0.9 * mean) if log else std, std])


def height_figure(acc: Acceptance) -> str:
    """Position and orientation error against height: mean ± 1 std per height band, per
    method (the paper's Figs. 7–8)."""
    plt = _plt()
    keys = list(acc.methods)
    gt = acc.localization.frames.gt
    groups, _, centres = height_groups(gt[:, 2], 8)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.0), sharex=True, layout="constrained")
    width = 0.012 * max(np.ptp(centres) * 1e3, 10.0)  # methods side by side within a band
    for ax, what, unit in ((axes[0], "pos", "position error (mm)"), (axes[1], "ori", "orientation error (°)")):
        stats = {}
        for k in keys:
            loc = acc.paradigms.localizations[k]
            e = loc.pos_err_m * 1e3 if what == "pos" else loc.ori_err_deg
            stats[k] = (np.array([np.nanmean(e[g]) for g in groups]), np.array([np.nanstd(e[g]) for g in groups]))
        means = np.concatenate([m for m, _ in stats.values()])
        means = means[np.isfinite(means) & (means > 0)]
        log = means.size > 0 and means.max() > 20 * means.min()
        for n, k in enumerate(keys):
            m, s = stats[k]
            off = (n - (len(keys) - 1) / 2) * width
            ax.errorbar(centres * 1e3 + off, m, yerr=_bars(m, s, log), color=_COLOURS.get(k, "k"),
                        marker=_MARKERS.get(k, "o"), ms=5, capsize=3, lw=1.2, label=_name(acc, k))
        if log:
            ax.set_yscale("log")
            ax.yaxis.set_major_formatter(_plain())
        ax.set_xlabel("height z above the array (mm)")
        ax.set_ylabel(unit)
        ax.grid(alpha=0.3, which="both")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=min(len(keys), 6), fontsize=8, frameon=False)
    fig.suptitle("error against height: mean ± 1 std per height band"
                 + (" (log scale: lower bars clipped)" if any(a.get_yscale() == "log" for a in axes) else ""),
                 fontsize=10)
    return figure_uri(fig)


def sample_frames(z: np.ndarray, n: int = 3) -> list[int]:
    """``n`` frames spread over height: the lowest, the median and the highest."""
    order = np.argsort(z, kind="stable")
    picks = order[np.unique(np.round(np.linspace(0, len(order) - 1, min(n, len(order)))).astype(int))]
    return [int(i) for i in picks]


def field_correction(acc: Acceptance, frames: list[int] | None = None) -> list[dict] | None:
    """B_sim (the model's base at the recorded pose), B_real (the measured burst mean), B_corr
    (base + PIRNet's ΔB) at sample validation frames (T, (N, 3) each; invalid readings NaN),
    with each frame's configuration and pose; None without a PIRNet model."""
    m = acc.paradigms.methods.get("loop")
    if m is None:
        return None
    loc = acc.paradigms.localizations["loop"]
    fr = loc.frames
    picks = frames if frames is not None else sample_frames(fr.gt[:, 2])
    gt = fr.gt[picks]
    B_sim = np.asarray(m.model.base.field(gt))
    B_corr = np.asarray(m.model.field(gt))
    out = []
    for n, i in enumerate(picks):
        real = np.where(fr.valid[i], fr.B[i], np.nan)
        out.append({"frame": int(i), "config": int(acc.held_out.configs[int(fr.config_index[i])]),
                    "pose": gt[n], "B_sim": B_sim[n], "B_real": real, "B_corr": B_corr[n]})
    return out


def _rms(d: np.ndarray) -> float:
    return float(np.sqrt(np.nanmean(np.sum(d * d, axis=-1))))


def field_correction_figure(acc: Acceptance) -> tuple[str, list[dict]] | None:
    """The paper's Fig. 4 on validation frames: per sample pose, the in-plane field of B_real,
    B_sim and B_corr over the sensor grid, the error vectors B_real − B_sim and
    B_real − B_corr (one arrow scale for every row), and each sensor's |error| (3-D)."""
    samples = field_correction(acc)
    if not samples:
        return None
    plt = _plt()
    arr = acc.dataset.array
    px, py = arr.positions[:, 0] * 1e3, arr.positions[:, 1] * 1e3
    pitch = float(np.min(arr.pitch_m)) * 1e3 if getattr(arr, "pitch_m", None) else 0.2 * max(np.ptp(px), 1.0)
    err_max = max(np.nanmax(np.linalg.norm((s["B_real"] - s[k])[:, :2], axis=1))
                  for s in samples for k in ("B_sim", "B_corr")) * 1e6
    fig, axes = plt.subplots(len(samples), 3, figsize=(13, 3.9 * len(samples)), squeeze=False,
                             layout="constrained", gridspec_kw={"width_ratios": [1, 1, 1.25]})
    rows = []
    for r, s in enumerate(samples):
        p = s["pose"]
        field_max = max(np.nanmax(np.linalg.norm(s[k][:, :2], axis=1)) for k in ("B_real", "B_sim", "B_corr")) * 1e6
        ax = axes[r, 0]
        for k, col in (("B_real", "k"), ("B_sim", "tab:red"), ("B_corr", "tab:blue")):
            v = s[k] * 1e6
            q = ax.quiver(px, py, v[:, 0], v[:, 1], color=col, angles="xy", scale_units="xy",
                          scale=field_max / (0.9 * pitch), width=0.006, alpha=0.8)
        ax.quiverkey(q, 0.80, 0.94, _nice(field_max / 2), f"{_nice(field_max / 2):g} µT", labelpos="E",
                     coordinates="axes", fontproperties={"size": 7})
        ax.plot(p[0] * 1e3, p[1] * 1e3, marker="*", color="tab:purple", ms=12, ls="none")
        ax.set_title(f"configuration {s['config']}: z = {p[2] * 1e3:.0f} mm, in-plane field", fontsize=9)
        ax = axes[r, 1]
        for k, col in (("B_sim", "tab:red"), ("B_corr", "tab:blue")):
            d = (s["B_real"] - s[k]) * 1e6
            q = ax.quiver(px, py, d[:, 0], d[:, 1], color=col, angles="xy", scale_units="xy",
                          scale=max(err_max, 1e-9) / (0.9 * pitch), width=0.006)
        ax.quiverkey(q, 0.80, 0.94, _nice(err_max / 2), f"{_nice(err_max / 2):g} µT", labelpos="E",
                     coordinates="axes", fontproperties={"size": 7})
        rs, rc = _rms(s["B_real"] - s["B_sim"]) * 1e6, _rms(s["B_real"] - s["B_corr"]) * 1e6
        ax.set_title(f"error vectors (in-plane arrows); 3-D RMS {rs:.3g} → {rc:.3g} µT", fontsize=9)
        for ax in axes[r, :2]:  # room above the grid for the arrow key
            ax.set_xlim(px.min() - pitch, px.max() + pitch)
            ax.set_ylim(py.min() - pitch, py.max() + 1.5 * pitch)
            ax.set_aspect("equal", adjustable="box")
            ax.set_xlabel("sensor x (mm)", fontsize=8)
            ax.set_ylabel("sensor y (mm)", fontsize=8)
            ax.tick_params(labelsize=7)
        ax = axes[r, 2]
        idx = np.arange(arr.n)
        for k, col, off in (("B_sim", "tab:red", -0.2), ("B_corr", "tab:blue", 0.2)):
            ax.bar(idx + off, np.linalg.norm(s["B_real"] - s[k], axis=1) * 1e6, width=0.4, color=col)
        ax.set_xlabel("sensor index", fontsize=8)
        ax.set_ylabel("|error| per sensor, 3-D (µT)", fontsize=8)
        ax.tick_params(labelsize=7)
        rows.append({"config": s["config"], "z_m": float(p[2]), "rms_sim_T": rs * 1e-6, "rms_corr_T": rc * 1e-6})
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles = [Patch(color="k", label="B_real (measured)"),
               Patch(color="tab:red", label="B_sim (base model); B_real − B_sim"),
               Patch(color="tab:blue", label="B_corr (base + ΔB); B_real − B_corr"),
               Line2D([], [], marker="*", color="tab:purple", ls="none", ms=10, label="magnet (x, y)")]
    fig.legend(handles=handles, loc="outside lower center", ncol=4, fontsize=8, frameon=False)
    fig.suptitle("field correction at sample validation poses (the paper's Fig. 4)", fontsize=10)
    return figure_uri(fig), rows


def _nice(v: float) -> float:
    """A round number (1, 2 or 5 × 10^k) near ``v``, for an arrow key."""
    if not np.isfinite(v) or v <= 0:
        return 1.0
    e = 10.0 ** np.floor(np.log10(v))
    return float(min((1, 2, 5, 10), key=lambda m: abs(m * e - v)) * e)


def study_figure(study: dict) -> str:
    """The few-shot curve (the paper's Fig. 6), drawn by the study's own plot."""
    import tempfile

    from calib.studies.few_shot import plot

    with tempfile.TemporaryDirectory(prefix="calib-accept-") as d:
        png = Path(d) / "few-shot.png"
        plot(study, png)
        data = png.read_bytes()
    return "data:image/png;base64," + base64.b64encode(data).decode("ascii")


# --------------------------------------------------------------------------------------
# the page


def _pm(s: dict, scale: float = 1.0) -> str:
    m, sd = s.get("mean"), s.get("std")
    if m is None or sd is None or not np.isfinite(m):
        return "—"
    d = 3 if abs(m * scale) < 0.2 else 2
    return f"{m * scale:.{d}f} ± {sd * scale:.{d}f}"


def _num(v, fmt: str = ".3g", scale: float = 1.0) -> str:
    if v is None or not np.isfinite(v):
        return "—"
    return f"{v * scale:{fmt}}"


def _latency_figure(acc: Acceptance) -> str:
    """Which latency the criteria read, and on what machine under what load."""
    doc = acc.paradigms.document
    m = doc.get("machine") or {}
    loads = [row.get("load_1min") for row in doc["methods"].values() if row.get("load_1min")]
    load = (f", the machine's load average {min(v for pair in loads for v in pair):.2f}–"
            f"{max(v for pair in loads for v in pair):.2f} while timing") if loads else ""
    return (f"{doc.get('latency_figure') or 'the wall-clock time per frame'} — {m.get('cpu_count', '?')} cores, "
            f"{m.get('torch_threads', '?')} torch thread(s), {m.get('platform', '?')}{load}")


def criteria_table(acc: Acceptance) -> str:
    rows = []
    for r in acc.results:
        sign = "≤" if r["op"] == "<=" else "≥"
        rows.append([r["description"] or r["name"], Raw(f"<code>{esc(r['metric'])}</code>"),
                     f"{sign} {display(r['threshold'], r['unit'])}", display(r["value"], r["unit"]),
                     Raw("<b>✓ pass</b>" if r["pass"] else "<b>✗ FAIL</b>")])
    return table(["criterion", "metric", "threshold", f"value ({_name(acc, acc.method)})", "result"], rows,
                 cls="criteria")


def methods_table(acc: Acceptance) -> str:
    rows, full = [], []
    for k, row in acc.methods.items():
        lat, wall = row.get("latency_cpu_ms") or row["latency_ms"], row["latency_ms"]
        name = Raw(f"<b>{esc(row['name'])}</b> (accepted)") if k == acc.method else row["name"]
        if row["label"] != row["name"]:
            full.append(f"<b>{esc(row['name'])}</b>: {esc(row['label'])}")
        rows.append([name, _pm(row["pos_err_mm"]), _num(row["pos_err_mm"].get("p95"), ".3f"),
                     _pm(row["ori_err_deg"]), _num(row["ori_err_deg"].get("p95"), ".3f"),
                     f"{_num(lat['median'], '.3g')} / {_num(lat['p95'], '.3g')} ({_num(wall['median'], '.3g')})",
                     f"{_num(row['pos_err_ratio_to_lm'], '.2f')}", f"{row['flagged_fraction'] * 100:.1f} %"])
    heads = ["method", Raw("position (mm)<br>mean ± std"), Raw("position<br>p95 (mm)"),
             Raw("orientation (°)<br>mean ± std"), Raw("orientation<br>p95 (°)"), Raw("latency (ms)<br>median / p95 (wall)"),
             Raw("position<br>× dipole LM"), "flagged"]
    return table(heads, rows, cls="methods") + (f"<p>{'; '.join(full)}.</p>" if full else "")


def diagnosis_section(diag: dict) -> str:
    """What the diagnosis found, how far the held-out residual shrank, what is left and where
    (from the keys the diagnosis.json has)."""
    parts = []
    sel = diag.get("selected") or []
    final = diag.get("final") or {}
    un = diag.get("unexplained") or {}
    parts.append(f"<p>Effects found (in the order selected): <b>{esc(', '.join(sel) or 'none')}</b>"
                 + (f" — fitted on {esc(diag.get('n_configs'))} configurations" if diag.get("n_configs") else "")
                 + (f" of <code>{esc(diag['dataset'])}</code>" if isinstance(diag.get("dataset"), str) else "")
                 + ".</p>")
    rows = []
    b, a = final.get("heldout_rms_before_T"), final.get("heldout_rms_after_T")
    if b is not None and a is not None:
        rows.append(["held-out residual RMS (µT)", _num(b, ".3g", 1e6), _num(a, ".3g", 1e6),
                     f"{b / a:.3g}×" if a else "—"])
    for key, unit, label in (("pose_error", "mm", "position (mm)"), ("orientation_error", "deg", "orientation (°)")):
        pb, pa = final.get(f"{key}_before_{unit}"), final.get(f"{key}_after_{unit}")
        if isinstance(pb, dict) and isinstance(pa, dict):
            rows.append([f"held-out {label}, mean ± std", _pm(pb), _pm(pa),
                         f"{pb['mean'] / pa['mean']:.3g}×" if pa.get("mean") else "—"])
    if rows:
        parts.append(table(["quantity", "point dipole", "after the selected effects", "shrank by"], rows))
    if un:
        ratio, floor = un.get("ratio_to_floor"), diag.get("noise_floor_T")
        left = (f"What is left: {_num(ratio, '.3g')}× the noise floor"
                + (f" ({_num(floor, '.3g', 1e6)} µT)" if floor is not None else "")
                + (", still significant" if un.get("significant") else ", not significant (noise)") + ".")
        where = un.get("where") or {}
        if where.get("worst_sensors"):
            names = where.get("worst_sensor_labels") or [str(int(i)) for i in where["worst_sensors"]]
            left += f" Worst sensors: {', '.join(names)}."
        bh = where.get("by_height") or []
        if bh:
            worst = max(bh, key=lambda r: (r.get("rms_T") or 0) / max(r.get("floor_T") or 1e-30, 1e-30))
            left += (f" Largest against the floor at heights {_num(worst.get('z_m_lo'), '.3g', 1e3)}–"
                     f"{_num(worst.get('z_m_hi'), '.3g', 1e3)} mm ({_num(worst.get('rms_T'), '.3g', 1e6)} µT, "
                     f"floor {_num(worst.get('floor_T'), '.3g', 1e6)} µT).")
        parts.append(f"<p>{esc(left)}</p>")
    return "\n".join(parts)


def flagged_section(acc: Acceptance) -> str:
    fl = acc.flagged
    label = _name(acc, acc.method)
    if not fl:
        return f"<p>No validation frame was flagged by the quality verdict ({esc(label)}).</p>"
    meanings = acc.document()["flag_meanings"]
    rows = [[f["config"], f.get("sample", "burst mean"), "; ".join(meanings.get(r, r) for r in f["reasons"]),
             _num(f["pos_err_m"], ".3f", 1e3), _num(f["ori_err_deg"], ".3f")] for f in fl[:_MAX_FLAGGED_ROWS]]
    more = (f"<p>… and {len(fl) - _MAX_FLAGGED_ROWS} more (every one is in acceptance.json).</p>"
            if len(fl) > _MAX_FLAGGED_ROWS else "")
    return (f"<p>{len(fl)} of {acc.paradigms.document['n_frames']} frames of {esc(label)} cannot be trusted:</p>"
            + table(["configuration", "reading", "why", "position (mm)", "orientation (°)"], rows) + more)


def _value(v) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, (list, tuple)):
        return ", ".join(_value(x) for x in v)
    return str(v)


def provenance_section(doc: dict) -> str:
    prov = doc["provenance"]
    roles = [k[: -len("_file")] for k in prov if k.endswith("_file")]
    files = table(["role", "file", "sha256"],
                  [[r, Raw(f"<code>{esc(prov[f'{r}_file'])}</code>"), Raw(f"<code>{esc(prov[f'{r}_sha256'])}</code>")]
                   for r in roles], caption="files read")
    bench = prov["bench"]
    brows = [[k, _value(v)] for k, v in bench["attrs"].items()]
    brows += [[f"array {k}", _value(v)] for k, v in bench["array"].items()]
    brows += [[f"magnet {k}", _value(v)] for k, v in bench["magnet"].items()]
    sw = prov["software"]
    other = [["software", ", ".join(f"{k} {v}" for k, v in sw.items())],
             ["machine", ", ".join(f"{k} {_value(v)}" for k, v in (prov.get("machine") or {}).items()) or "—"],
             ["date (UTC)", prov["date"]],
             ["command", Raw(f"<code>{esc(prov['command'] or '—')}</code>")]]
    return (files + table(["attribute", "value"], brows, caption="what the dataset records about its bench")
            + table(["what", "value"], other, caption="the run"))


def render(acc: Acceptance, *, study: dict | None = None, diagnosis: dict | None = None,
           doc: dict | None = None) -> str:
    """The report's HTML (see the module's description)."""
    doc = doc if doc is not None else acc.document()
    label = doc["accepted_label"]
    n, nc = len(acc.results), len(acc.failed)
    ds_name = Path(doc["dataset"] or "dataset").name
    headline = (f"{label} meets all {n} criteria" if acc.passed else
                f"{label} fails {nc} of {n} criteria: {', '.join(r['name'] for r in acc.failed)}")
    held = acc.held_out
    detail = (f"criteria “{acc.criteria.name}” ({acc.criteria.source}); {held.configs.size} validation "
              f"configurations of {ds_name}" + ("" if held.all else f" (the {held.n_file - held.configs.size} "
                                                                  "that training saw left out)")
              + f"; {doc['n_frames']} frames")
    body = [verdict_banner(acc.passed, headline, detail), criteria_table(acc)]
    body.append(section("Accuracy and latency per method (the paper's Table II)",
                        methods_table(acc) + f"<p>Ground truth: {esc(doc['ground_truth'])}. Latency: each frame "
                        "solved alone and cold, as a tracker that lost the magnet sees it; the figure the criteria "
                        f"use is {esc(_latency_figure(acc))}.</p>"
                        + (f"<p>Why {esc(label)}: {esc(doc['accepted_because'])}.</p>"
                           if doc.get("accepted_because") else ""), id="methods"))
    figs = [figure(error_map_figure(acc), "position error over the workspace per method and height band",
                   "Each marker is a validation configuration at its recorded x, y; colour: position error (one "
                   "scale for all panels); the worst configurations are drawn on top."),
            figure(height_figure(acc), "position and orientation error against height per method",
                   "Mean ± 1 std of the frames in each height band (the paper's Figs. 7–8).")]
    body.append(section("Where the error lies", "".join(figs), id="maps"))
    fc = field_correction_figure(acc)
    if fc is not None:
        uri, rows = fc
        body.append(section(
            "Field correction at sample poses (the paper's Fig. 4)",
            figure(uri, "measured, base-model and corrected fields with their error vectors at sample poses",
                   "B_sim: the base model the network corrects, at the recorded pose; B_real: the measured burst "
                   "mean; B_corr: B_sim + PIRNet's ΔB. Arrows: in-plane components over the sensor grid; bars: each "
                   "sensor's 3-D error.")
            + table(["configuration", "z (mm)", "RMS |B_real − B_sim| (µT)", "RMS |B_real − B_corr| (µT)"],
                    [[r["config"], f"{r['z_m'] * 1e3:.0f}", f"{r['rms_sim_T'] * 1e6:.3g}",
                      f"{r['rms_corr_T'] * 1e6:.3g}"] for r in rows]), id="field"))
    if study is not None:
        body.append(section("Few-shot curve (the paper's Fig. 6)",
                            figure(study_figure(study), "few-shot curve: error against the share of real configurations",
                                   "From the few-shot study given (calib study few-shot): mean ± 1 std over its test "
                                   "configurations, against the share of real configurations fine-tuned on."),
                            id="study"))
    if diagnosis is not None:
        body.append(section("The diagnosis", diagnosis_section(diagnosis), id="diagnosis"))
    body.append(section("Flagged frames", flagged_section(acc), id="flagged"))
    if doc["notes"]:
        body.append(section("Notes", "<ul>" + "".join(f"<li>{esc(n)}</li>" for n in doc["notes"]) + "</ul>",
                            id="notes"))
    body.append(section("Provenance", provenance_section(doc), id="provenance"))
    prov = doc["provenance"]
    bench = prov["bench"]["attrs"]
    what = bench.get("magnet_id") or bench.get("bench") or ds_name
    return page(f"Acceptance: {what}", "\n".join(body),
                subtitle=f"{ds_name} · {prov['date']} · criteria {acc.criteria.name}",
                generated_by=f"calib accept, pirnet-calib {prov['software']['pirnet-calib']}, {prov['date']}")


def _input(obj, schema: str, option: str) -> tuple[dict | None, str | None]:
    if obj is None or isinstance(obj, dict):
        return obj, None
    return read_json_input(obj, schema, option), os.fspath(obj)


def report_paths(out_dir, *, pdf: bool = False) -> list[Path]:
    """The files :func:`write_report` writes in ``out_dir``: acceptance.json, report.html (and
    report.pdf with ``pdf``)."""
    return [Path(out_dir) / OUTPUTS[k] for k in ("acceptance", "report", *(("pdf",) if pdf else ()))]


def write_report(acc: Acceptance, out_dir, *, pdf: bool = False, study=None, diagnosis=None,
                 overwrite: bool = True) -> dict[str, Path]:
    """Write ``acceptance.json`` and ``report.html`` into ``out_dir`` (made if missing), and
    ``report.pdf`` with ``pdf`` (printed by the headless browser:
    :func:`calib.reports.browser.print_pdf`, BrowserError when there is none), each
    atomically; without ``overwrite`` an existing one is never replaced (OutputError).
    ``study`` (a few-shot.json, path or its content) adds the few-shot curve, ``diagnosis``
    (a diagnosis.json) the diagnosis summary; a file given by path is hashed in the provenance.
    Returns ``{"acceptance": path, "report": path[, "pdf": path]}``."""
    out = Path(out_dir)
    for path in report_paths(out, pdf=pdf):  # refused before anything is drawn
        check_output(path, overwrite=overwrite, new_folder=True)
    study_doc, study_path = _input(study, STUDY_SCHEMA, "--study")
    diag_doc, diag_path = _input(diagnosis, DIAGNOSIS_SCHEMA, "--diagnosis")
    doc = acc.document()
    for role, path in (("study", study_path), ("diagnosis", diag_path)):
        if path is not None:
            doc["provenance"][f"{role}_file"], doc["provenance"][f"{role}_sha256"] = path, sha256_file(path)
    texts = {"acceptance": json_text(doc), "report": render(acc, study=study_doc, diagnosis=diag_doc, doc=doc)}
    out.mkdir(parents=True, exist_ok=True)
    paths = {k: out / OUTPUTS[k] for k in texts}
    for k, p in paths.items():  # everything rendered before the first file is published
        write_text(p, texts[k], overwrite=overwrite)
    if pdf:
        from calib.reports.browser import print_pdf

        paths["pdf"] = print_pdf(paths["report"], out / OUTPUTS["pdf"], overwrite=overwrite)
    return paths


__all__ = ["OUTPUTS", "report_paths", "error_map_figure", "field_correction", "field_correction_figure", "height_figure",
           "height_groups", "render", "sample_frames", "study_figure", "write_report"]
