"""The diagnosis report: ``report.html``, one self-contained page on the toolkit's report
builders (:mod:`calib.reports.html`: the page, its sections, tables, embedded figures and the
verdict banner), so that it looks like, and is checked like, every other report.

- **The verdict first**: the banner says :func:`calib.diagnosis.text.headline` — PASS only when
  nothing that is left is significant, pooled or in any region (``unexplained.status``
  "at_floor"), FAIL otherwise — and the verdict and what is left follow in the words the
  printed table uses too (:mod:`calib.diagnosis.text`). Every number is a field of the
  diagnosis' report dict (``diagnosis.json``), formatted, never recomputed.
- **The tables**: before and after (:func:`summary_table`), each run withheld
  (:func:`runs_section`), what is left region by region (:func:`regions_table`), the effects
  (:func:`effects_table`) and the steps of the selection (:func:`steps_table`).
- **The figures** are built as matplotlib :class:`~matplotlib.figure.Figure` objects by
  :func:`figures` (one builder each, so that a test can look at the axes) and embedded by
  :func:`render`. Every map — the residual per sensor and the pose error over the workspace —
  is drawn in the array frame the same way: x horizontal, y vertical, in mm, equal aspect;
  panels that share an axis share it (one set of tick labels), the layout is constrained so
  that no label of one panel runs into the next, and each colour bar has its own room.
"""

from __future__ import annotations

import math
import os

import numpy as np

from calib.diagnosis.engine import DiagnosisResult
from calib.diagnosis.text import (
    floor_sentence,
    fmt_p,
    fmt_ratio,
    fmt_times,
    fmt_uT,
    headline,
    region_name,
    sensor_list,
    verdict_lines,
)
from calib.reports.heights import height_groups
from calib.reports.html import Raw, esc, figure, figure_uri, page, section, table, verdict_banner

#: the colours of a sensor's value text on the magma map: white on the dark part, black on the light
_DARK_BELOW = 0.6
#: more distinct heights than this are binned into HEIGHT_BINS quantile bands
MAX_HEIGHT_PANELS = 6
HEIGHT_BINS = 4


# -- numbers only the page shows -----------------------------------------------------------------

def _pm(stats: dict, fmt: str) -> str:
    return f"{stats['mean']:{fmt}} ± {stats['std']:{fmt}}"


def _length(m) -> str:
    """A length in m as µm below a millimetre (to the nanometre), else mm (3 significant digits)."""
    return f"{round(m * 1e6, 3):.3g} µm" if abs(m) < 1e-3 else f"{m * 1e3:.3g} mm"


# -- the page's parts -----------------------------------------------------------------------------

def scope_paragraph(rep: dict) -> str:
    """What was diagnosed and how it was scored: one dataset by K folds of configurations,
    or several runs by leaving one run out."""
    if rep.get("runs"):
        names = ", ".join(f"<code>{esc(r['dataset'])}</code>" for r in rep["runs"])
        return (f"<p>{len(rep['runs'])} runs of one bench ({names}): {rep['n_configs']} configurations in all, "
                "fitted jointly (one set of parameters; each run on its own surveyed array) and scored by "
                "leaving one run out: every run is predicted by the physics fitted on the others.</p>")
    return (f"<p>Dataset <code>{esc(rep['dataset'])}</code>: {rep['n_configs']} configurations, scored by "
            f"{rep['folds']}-fold cross-validation (split by configuration: every configuration is held out "
            "once, never a burst split).</p>")


def summary_table(rep: dict) -> str:
    """Before (the point dipole) and after (the selected effects), held out: the residual, the
    floor, the pose errors."""
    fin, un = rep["final"], rep["unexplained"]
    rows = [["held-out residual RMS (µT)", fmt_uT(fin["heldout_rms_before_T"]), fmt_uT(fin["heldout_rms_after_T"])],
            ["noise floor (µT)", fmt_uT(rep["noise_floor_T"]), fmt_uT(rep["noise_floor_T"])],
            ["ratio to the floor", "—", fmt_ratio(un["ratio_to_floor"])],
            ["position error, mean ± std (mm)", _pm(fin["pose_error_before_mm"], ".3f"),
             _pm(fin["pose_error_after_mm"], ".3f")],
            ["orientation error, mean ± std (°)", _pm(fin["orientation_error_before_deg"], ".2f"),
             _pm(fin["orientation_error_after_deg"], ".2f")]]
    return table(["", "point dipole", "after the selected effects"], rows, cls="summary")


def _survey_cells(sv: dict) -> list[str]:
    """A run's survey against run 1's: its deformation (after the best rigid alignment) and
    its rigid move (where the files share a frame)."""
    deform = ("—" if sv["deformation_max_m"] is None else "none: the same survey" if sv["same_survey"] else
              f"{_length(sv['deformation_max_m'])} (sensor {sv['deformation_max_sensor']})")
    rigid = ("—" if sv["rigid_move_m"] is None else
             f"{_length(sv['rigid_move_m'])}, {sv['rigid_turn_deg']:.2g}°")
    return [deform, rigid]


def runs_section(rep: dict) -> str:
    """The per-run table of a joint diagnosis ('' for one dataset)."""
    if not rep.get("runs"):
        return ""
    surveys = rep["survey_vs_run_1"]
    rows = [[r["run"], Raw(f"<code>{esc(os.path.basename(str(r['dataset'])))}</code>"), r["n_configs"],
             *_survey_cells(sv),
             f"{fmt_uT(r['heldout_rms_before_T'])} → {fmt_uT(r['heldout_rms_after_T'])}", fmt_uT(r["noise_floor_T"]),
             f"{r['pose_error_before_mm']['mean']:.3f} → {r['pose_error_after_mm']['mean']:.3f}",
             f"{r['orientation_error_before_deg']['mean']:.2f} → {r['orientation_error_after_deg']['mean']:.2f}"]
            for r, sv in zip(rep["runs"], surveys)]
    frames = rep["survey_frames"]
    return section("Each run withheld",
                   "<p>Each run predicted by the physics selected and fitted on the other runs (before: the "
                   "point dipole). Position and orientation: dipole-LM (before) and LM on that physics (after), "
                   "mean over the run's configurations; the runs' files are named above.</p>"
                   f"<p>The survey against run 1's. <b>Deformation</b>: {esc(frames['deformation'])}. "
                   f"<b>Rigid move</b>: {esc(frames['rigid'])}.</p>"
                   # the numeric columns do not wrap (their headers neither): short header lines
                   # leave the file's name its room
                   + table(["run", "dataset", "configurations", Raw("survey deformed<br>vs run 1 (largest)"),
                            Raw("survey rigid move<br>vs run 1"), Raw("held-out<br>RMS (µT)"), "floor (µT)",
                            Raw("position<br>error (mm)"), Raw("orientation<br>error (°)")], rows),
                   id="runs")


def regions_table(rep: dict) -> str:
    """What is left, region by region (``unexplained.regions``): the held-out residual against
    the region's own floor and its parts, the ratio, the test's p and its Holm-adjusted p."""
    un = rep["unexplained"]
    test = un["region_test"]
    rows = [[region_name(g), g["n"], fmt_uT(g["rms_T"]), fmt_uT(g["floor_T"]), fmt_uT(g["floor_parts_T"]["sensor_noise"]),
             fmt_uT(g["floor_parts_T"]["tracker_pose"]), fmt_ratio(g["ratio"]), fmt_p(g["p"]), fmt_p(g["p_holm"]),
             "yes" if g["significant"] else "no"] for g in un["regions"]]
    return (f"<p>What is left, judged region by region as the whole is (each configuration's χ² per reading "
            f"under its full covariance against 1, one-sided signed-rank; a sensor's readings under their own "
            f"block of it), against the region's own floor: the halves and thirds of the heights and of the "
            f"distances to the nearest sensor, and each sensor. Significant: the p Holm-adjusted over the "
            f"{test['family']} regions below {test['level']:g} and the residual above {fmt_times(test['ratio_above'])} "
            f"the region's floor. Pooled: {fmt_uT(rep['final']['heldout_rms_after_T'])} µT against "
            f"{fmt_uT(rep['noise_floor_T'])} µT, p {fmt_p(un['p'])}.</p>\n"
            + table(["region", "configurations", "held-out RMS (µT)", "floor (µT)", "of which sensor noise (µT)",
                     "of which tracker (µT)", "ratio", "p", "p (Holm)", "significant"], rows, cls="regions"))


def effects_table(rep: dict) -> str:
    """One row per candidate effect: its verdict word (the one the printed table shows), the p
    at the step that selected it, its test alone at the first step, and what it is
    confounded with; below it, why each effect that does not apply does not."""
    rows, why = [], []
    for eff in rep["effects"]:
        if not eff["applicable"]:
            rows.append([eff["name"], eff["verdict"], "—", "—", "—", "—", "—", "—"])
            why.append(f"<li><b>{esc(eff['name'])}</b>: {esc(eff['why_not'])}</li>")
            continue
        at = eff["p_at_selection"]
        rows.append([eff["name"], eff["verdict"],
                     "—" if at is None else f"{fmt_p(at)} (step {eff['selected_at_step']})", fmt_p(eff["p"]),
                     f"{eff['explained_fraction'] * 100:.1f} %",
                     fmt_uT(eff["heldout_rms_before_T"]), fmt_uT(eff["heldout_rms_after_T"]),
                     ", ".join(eff["confounded_with"]) or "—"])
    out = table(["effect", "verdict", "p at selection", "p alone (first step)", "explained alone",
                 "RMS before (µT)", "RMS after alone (µT)", "confounded with"], rows, cls="effects")
    if why:
        out += f"<p>Not applicable to these data:</p><ul>{''.join(why)}</ul>\n"
    return out


def steps_table(rep: dict) -> str:
    rows = [[s["step"], s["added"], f"{s['p']:.1g}", fmt_uT(s["heldout_rms_after_T"]),
             f"{s['pose_error_after_mm']['mean']:.3f}", ", ".join(s["chosen_over"]) or "—"] for s in rep["steps"]]
    if not rows:
        return "<p>No effect selected: the point dipole is the model.</p>"
    return table(["step", "added", "p", "held-out RMS (µT)", "position error (mm)", "preferred over (confounded)"],
                 rows, cls="steps")


# -- the figures ---------------------------------------------------------------------------------

def _new_figure(size):
    """A figure with constrained layout on its own Agg canvas (no pyplot state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _cell_mm(arr) -> tuple[float, float]:
    """The size of one sensor's square on a map (mm, along x and y): the grid's pitch along
    each axis where the array is a grid along x and y, else the nearest neighbour's distance."""
    p = arr.positions[:, :2] * 1e3
    if len(p) < 2:
        return 10.0, 10.0
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    d[np.diag_indices_from(d)] = np.inf
    near = float(d.min()) or 10.0
    pitch = [abs(v) * 1e3 for v in (arr.pitch_m or ()) if math.isfinite(v)]
    if len(pitch) == 2 and min(pitch) >= 0.5 * near:
        return pitch[0], pitch[1]
    return near, near


def _map_axes(ax, xlim, ylim) -> None:
    """A map in the array frame: x horizontal, y vertical, mm, one mm the same length both ways."""
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")


def _sensor_panel(ax, arr, values_uT, vmax: float, title: str, outline=()):
    """One sensor map: each sensor a square at its (x, y), coloured by its value (µT), the value
    written in its centre (the text's gid: "sensor K", K its index) and its label
    (:meth:`SensorArray.label`, the lab's own name) in the corner; the sensors of ``outline``
    (indices) framed."""
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Rectangle

    pos = arr.positions[:, :2] * 1e3
    cx, cy = _cell_mm(arr)
    w, h = 0.94 * cx, 0.94 * cy
    cells = PatchCollection([Rectangle((x - w / 2, y - h / 2), w, h) for x, y in pos], cmap="magma")
    cells.set_array(np.asarray(values_uT, float))
    cells.set_clim(0.0, vmax)
    ax.add_collection(cells)
    for k, ((x, y), v) in enumerate(zip(pos, values_uT)):
        col = "w" if v < _DARK_BELOW * vmax else "k"  # a sensor never read (NaN) is drawn blank
        ax.text(x, y, f"{v:.2g}" if math.isfinite(v) else "no data", ha="center", va="center", color=col,
                fontsize=8, gid=f"sensor {k}")
        ax.text(x - 0.42 * cx, y + 0.42 * cy, arr.label(k), ha="left", va="top", color=col, fontsize=6.5,
                alpha=0.85, gid=f"label {k}")
    for k in outline:
        x, y = pos[int(k)]
        ax.add_patch(Rectangle((x - w / 2, y - h / 2), w, h, fill=False, edgecolor="tab:cyan", lw=2.2))
    _map_axes(ax, (pos[:, 0].min() - 0.6 * cx, pos[:, 0].max() + 0.6 * cx),
              (pos[:, 1].min() - 0.6 * cy, pos[:, 1].max() + 0.6 * cy))
    ax.set_title(title, fontsize=9)
    return cells


def sensor_map_figure(arr, before_T, after_T, worst=()):
    """The residual RMS per sensor on the array (x horizontal, y vertical), the point dipole's
    and the held-out one after the selected effects side by side, each on its own colour
    scale; the ``worst`` sensors framed on the second."""
    before, after = np.asarray(before_T, float) * 1e6, np.asarray(after_T, float) * 1e6
    span = np.ptp(arr.positions[:, :2], axis=0) + np.asarray(_cell_mm(arr)) * 1e-3
    aspect = float(span[1] / span[0]) if span[0] > 0 else 1.0
    fig = _new_figure((11.0, min(max(4.3 * aspect + 1.3, 3.0), 7.5)))  # panels about as tall as their colour bars
    axes = fig.subplots(1, 2, sharex=True, sharey=True)
    for ax, vals, title, frame in ((axes[0], before, "point dipole", ()),
                                   (axes[1], after, "after the selected effects, held out"
                                    + (" (framed: the worst sensors)" if len(worst) else ""), worst)):
        vmax = float(np.nanmax(vals)) if np.isfinite(vals).any() else 0.0
        cells = _sensor_panel(ax, arr, vals, max(vmax, 1e-6), title, frame)
        fig.colorbar(cells, ax=ax, label="residual RMS (µT)", shrink=0.9, pad=0.02)
    axes[1].set_ylabel("")
    fig.suptitle("residual RMS per sensor (in the corner: the sensor's label)", fontsize=10)
    return fig


def _log_axis(ax) -> None:
    """A log y axis labelled in plain numbers (0.2, 1, 10); where fewer than three decades
    are labelled, the minor ticks at 2 and 5 (and 3 where none is) are labelled too."""
    from matplotlib.ticker import FuncFormatter, NullFormatter

    ax.set_yscale("log")
    lo, hi = ax.get_ylim()
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    majors = math.floor(math.log10(hi)) - math.ceil(math.log10(lo)) + 1
    if majors >= 3:
        ax.yaxis.set_minor_formatter(NullFormatter())
        return
    shown = (2, 5) if majors > 0 else (2, 3, 5)

    def minor(v, _):
        m = v / 10 ** math.floor(math.log10(v) + 1e-9)
        return f"{v:g}" if round(m) in shown and abs(m - round(m)) < 1e-6 else ""
    ax.yaxis.set_minor_formatter(FuncFormatter(minor))


def where_figure(gap_where: dict, left_where: dict):
    """The residual RMS (µT, log) against height, lateral distance, the axis' polar angle and
    the field: the point dipole, after the selection (held out) and the noise floor; one y
    axis for the four panels."""
    fig = _new_figure((13.0, 3.9))
    axes = fig.subplots(1, 4, sharey=True)
    keys = [("by_height", "z_m", 1e3, "height (mm)"), ("by_lateral", "lateral_m", 1e3, "lateral distance (mm)"),
            ("by_axis_polar", "polar_deg", 1.0, "axis polar angle (°)"),
            ("by_field", "field_rms_T", 1e6, "field RMS (µT)")]
    for ax, (k, name, sc, label) in zip(axes, keys):
        for rows, lab, col in ((gap_where[k], "point dipole", "tab:red"),
                               (left_where[k], "after the selection (held out)", "tab:blue")):
            x = [0.5 * (r[f"{name}_lo"] + r[f"{name}_hi"]) * sc for r in rows]
            ax.plot(x, [r["rms_T"] * 1e6 for r in rows], "o-", color=col, label=lab)
        x = [0.5 * (r[f"{name}_lo"] + r[f"{name}_hi"]) * sc for r in left_where[k]]
        ax.plot(x, [r["floor_T"] * 1e6 for r in left_where[k]], "k--", label="noise floor")
        ax.set_xlabel(label)
    _log_axis(axes[0])
    axes[0].set_ylabel("residual RMS (µT)")
    fig.legend(*axes[0].get_legend_handles_labels(), loc="outside upper center", ncols=3, fontsize=8,
               frameon=False)
    return fig


def pose_map_figure(pose, pos_err_mm, arr=None):
    """The dipole-LM position error (mm) over the workspace, one panel per height, in the
    array frame as the sensor maps (x horizontal, y vertical, mm, equal aspect; the sensors
    as grey crosses when ``arr`` is given); the panels share both axes and one colour bar."""
    pose = np.asarray(pose, float)
    pe = np.asarray(pos_err_mm, float)
    groups = list(zip(*height_groups(pose[:, 2], MAX_HEIGHT_PANELS, HEIGHT_BINS)[:2]))
    xy = pose[:, :2] * 1e3
    pts = xy if arr is None else np.vstack([xy, arr.positions[:, :2] * 1e3])
    pad = 0.06 * max(float(np.ptp(pts[:, 0])), float(np.ptp(pts[:, 1])), 1.0)
    xlim = (pts[:, 0].min() - pad, pts[:, 0].max() + pad)
    ylim = (pts[:, 1].min() - pad, pts[:, 1].max() + pad)
    n = len(groups)
    aspect = (ylim[1] - ylim[0]) / (xlim[1] - xlim[0])
    panel = min(3.2, 13.0 / n)
    fig = _new_figure((panel * n + 1.3, panel * aspect + 1.0))
    axes = np.atleast_1d(fig.subplots(1, n, sharex=True, sharey=True, squeeze=False)[0])
    vmax = max(float(np.nanpercentile(pe, 95)) if np.isfinite(pe).any() else 0.0, 1e-9)
    for ax, (g, title) in zip(axes, groups):
        if arr is not None:
            s = arr.positions[:, :2] * 1e3
            ax.plot(s[:, 0], s[:, 1], "+", color="0.7", ms=5, zorder=1)
        dots = ax.scatter(xy[g, 0], xy[g, 1], c=pe[g], cmap="viridis", vmin=0, vmax=vmax, s=40, zorder=2)
        _map_axes(ax, xlim, ylim)
        ax.set_title(title, fontsize=9)
    for ax in axes[1:]:
        ax.set_ylabel("")
    fig.colorbar(dots, ax=list(axes), label="dipole-LM position error (mm)", shrink=0.9, pad=0.02)
    return fig


def steps_figure(rep: dict):
    """The held-out residual (µT, log) after each step of the greedy selection, with the floor;
    ``None`` when nothing was selected."""
    steps = rep["steps"]
    if not steps:
        return None
    fig = _new_figure((6.5, 3.6))
    ax = fig.subplots()
    labels = ["point dipole"] + [f"+ {s['added']}" for s in steps]
    vals = [rep["final"]["heldout_rms_before_T"] * 1e6] + [s["heldout_rms_after_T"] * 1e6 for s in steps]
    ax.plot(range(len(vals)), vals, "o-")
    ax.axhline(rep["noise_floor_T"] * 1e6, color="k", ls="--", label="noise floor")
    ax.set_xticks(range(len(vals)), labels, rotation=30, ha="right", fontsize=8)
    _log_axis(ax)
    ax.set_ylabel("held-out residual RMS (µT)")
    ax.legend(fontsize=8)
    return fig


def figures(res: DiagnosisResult) -> dict:
    """The report's figures as matplotlib Figures: ``sensors`` (the residual per sensor),
    ``where`` (against height, lateral distance, axis and field), ``pose`` (the dipole-LM
    position error over the workspace) and ``steps`` (the greedy selection; absent when
    nothing was selected)."""
    rep, d = res.report, res.data
    out = {"sensors": sensor_map_figure(d.ds.array, rep["where"]["per_sensor_rms_T"],
                                        rep["unexplained"]["where"]["per_sensor_rms_T"],
                                        rep["unexplained"]["where"].get("worst_sensors") or ()),
           "where": where_figure(res.gap_where, res.left_where),
           "pose": pose_map_figure(d.pose, res.before["pos_mm"], d.ds.array)}
    steps = steps_figure(rep)
    if steps is not None:
        out["steps"] = steps
    return out


# -- the page ------------------------------------------------------------------------------------

def _names(dataset) -> str:
    if isinstance(dataset, (list, tuple)):
        return ", ".join(os.path.basename(str(p)) for p in dataset)
    return os.path.basename(str(dataset)) if dataset else "dataset"


def render(res: DiagnosisResult) -> str:
    """The report's HTML: the verdict, the scope and the before/after table, then where the gap
    lies, which effect causes it, how far it shrinks, and the notes."""
    rep = res.report
    uris = {k: figure_uri(f) for k, f in figures(res).items()}
    fin = rep["final"]
    passed, head, detail = headline(rep)
    verdict, left = verdict_lines(rep)
    worst = rep["unexplained"]["where"]["worst_sensor_labels"]

    top = (verdict_banner(passed, head, detail) + scope_paragraph(rep) + summary_table(rep)
           + f"<p><b>Verdict:</b> {esc(verdict)}. <b>What is left:</b> {esc(left)}.</p>\n")
    where = (f"<p>{esc(floor_sentence(rep))}</p>\n"
             + figure(uris["sensors"], "residual RMS per sensor on the array, point dipole and after the "
                      "selected effects",
                      "Each square is a sensor at its position in the array frame (x across, y up), coloured and "
                      "labelled by its residual RMS in µT; left: the point dipole, right: held out after the "
                      "selected effects" + (f", the worst sensors ({sensor_list(worst)}) framed" if worst else "")
                      + ". Each panel has its own colour scale.")
             + figure(uris["where"], "residual against height, lateral distance, axis and field",
                      "Residual RMS (µT, log scale) of the configurations binned by height, lateral distance, the "
                      "axis' polar angle and the field, against the noise floor of the same configurations.")
             + figure(uris["pose"], "point-dipole LM position error over the workspace, per height",
                      "Point-dipole LM position error over the workspace: each dot a configuration at its recorded "
                      "x, y (one panel per height; grey crosses: the sensors), one colour scale to the 95th "
                      "percentile.")
             + "<h3>What is left, region by region</h3>\n" + regions_table(rep))
    which = (f"<p>Each effect fitted alone on the training configurations, scored on the held-out ones "
             f"(p alone: the one-sided signed-rank test's p-value at the first step, the effect on the point "
             f"dipole; p at selection: the same test at the step of the greedy selection that took it, on top of "
             f"the effects selected before it; diagnosis.json also keeps the t-statistic of the "
             f"χ² decrease for comparison. An effect is significant when the one-sided signed-rank test of each "
             f"configuration's χ² decrease, as a fraction of its own χ², gives p &lt; "
             f"{rep['method'].get('p_significant', 1e-3):g} and at least 2 % of the excess over the floor is "
             f"explained). Verdict: <i>selected</i> by the greedy selection below (significant at its step, on "
             f"top of the effects selected before it — so possibly not alone); <i>significant</i> alone but not "
             f"selected (confounded with, or explained by, a selected effect); <i>not significant</i>; <i>not "
             f"applicable</i> to these data. The printed table says the same. RMS: the held-out residual RMS, "
             f"the point dipole's and with the effect fitted alone.</p>\n"
             + effects_table(rep))
    hints = [f"<li><b>{esc(eff['name'])}</b> ~ <b>{esc(o)}</b>: {esc(h)}</li>"
             for eff in rep["effects"] if eff.get("applicable") for o, h in eff.get("separate_by", {}).items()
             if eff["name"] < o]
    which += ("<p>Confounded effects and the measurements that would separate them:</p><ul>"
              + ("".join(hints) or "<li>none</li>") + "</ul>\n")
    shrink = ((figure(uris["steps"], "held-out residual after each step of the greedy selection",
                      "Held-out residual RMS (µT, log scale) after each effect the greedy selection added, "
                      "against the noise floor.") if "steps" in uris else "")
              + steps_table(rep)
              + "<p>The selected effects, refitted on every configuration, are in <code>physics.json</code>: "
                "<code>calib localize DATASET --physics physics.json</code> runs LM on the augmented model. "
              + esc(", ".join(fin["registration_corrected"]) or "No")
              + " registration effect(s) correct the ground truth (the tracked body's magnet offset / axis) "
                "rather than the field model.</p>")
    notes = "".join(f"<li>{esc(n)}</li>" for n in rep["notes"]) or "<li>none</li>"
    method = (f"<p class=\"method\">{esc(rep['method']['significance'])}; confounded if the largest canonical "
              f"correlation of the Jacobians ≥ {rep['method']['confounded_if_canonical_correlation_at_least']}.</p>")
    body = (top + runs_section(rep)
            + section("1. Where the gap lies", where, id="where")
            + section("2. Which effect causes it", which, id="effects")
            + section("3. How far it shrinks", shrink, id="shrinks")
            + section("Notes", f"<ul>{notes}</ul>\n{method}", id="notes"))
    sha = rep.get("dataset_sha256")
    sha_text = (", ".join(s[:12] for s in sha if s) if isinstance(sha, (list, tuple)) else (sha or "")[:12])
    return page(f"Sim-to-real diagnosis: {_names(rep['dataset'])}", body,
                subtitle=f"{rep['n_configs']} configurations"
                + (f" · dataset sha256 {sha_text}…" if sha_text else ""),
                generated_by="calib diagnose; the numbers on this page are diagnosis.json's")
