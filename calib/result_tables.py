"""The result tables the ``calib`` commands print (rich tables on the terminal)."""

from __future__ import annotations

from rich.console import Console
from rich.markup import escape
from rich.table import Table


def _stats_row(name: str, s: dict, fmt: str = "{:.3f}") -> list[str]:
    f = fmt.format
    return [name, f"{f(s['mean'])} ± {f(s['std'])}", f(s["median"]), f(s["p95"]), f(s["max"])]


def print_summary(out: Console, summary: dict) -> None:
    """The error table of `calib localize`."""
    t = Table(title=f"{summary.get('label', summary['method'])} on {summary['n']} "
                    f"{'readings' if summary['per_sample'] else 'configurations'}")
    for col in ("", "mean ± std", "median", "p95", "max"):
        t.add_column(col, justify="right" if col else "left")
    t.add_row(*_stats_row("position error (mm)", summary["pos_err_mm"]))
    t.add_row(*_stats_row("orientation error (°)", summary["ori_err_deg"]))
    if "pos_err_tracker_free_mm" in summary:  # a simulated run: the tracker's part apart
        t.add_row(*_stats_row("vs the noise-free tracker (mm)", summary["pos_err_tracker_free_mm"]))
        t.add_row(*_stats_row("the tracker's own error (mm)", summary["tracker_pos_err_mm"]))
    if "crlb_pos_mm" in summary:
        t.add_row(*_stats_row("position CRLB (mm)", summary["crlb_pos_mm"]))
    if "residual_rms_uT" in summary:
        t.add_row(*_stats_row("residual RMS (µT)", summary["residual_rms_uT"]))
    t.add_row(*_stats_row("latency per frame (ms)", summary["latency_ms"]))
    out.print(t)
    if "converged_fraction" in summary:
        out.print(f"converged: {summary['converged_fraction'] * 100:.1f} %   "
                  f"median iterations: {summary['iterations']['median']:.0f}")
    fl = summary.get("flagged") or {}
    if fl.get("count"):
        out.print(f"flagged: {fl['count']} of {summary['n']} frames cannot be trusted — "
                  + "; ".join(f"{k} ({n}): {fl['meaning'][k]}" for k, n in fl["reasons"].items()), highlight=False)
    for note in summary.get("notes", []):
        out.print(f"note: {note}", highlight=False)


def print_runs(out: Console, rows: list[dict]) -> None:
    """The per-run table of a joint diagnosis: each run withheld, before → after."""
    t = Table(title="each run withheld, predicted by the physics fitted on the others")
    for col in ("run", "dataset", "held-out RMS (µT)", "floor (µT)", "position error (mm)", "orientation (°)"):
        t.add_column(col, justify="left" if col == "dataset" else "right")
    for r in rows:
        t.add_row(str(r["run"]), r["dataset"],
                  f"{r['heldout_rms_before_T'] * 1e6:.3g} → {r['heldout_rms_after_T'] * 1e6:.3g}",
                  f"{r['noise_floor_T'] * 1e6:.3g}",
                  f"{r['pose_error_before_mm']['mean']:.3f} → {r['pose_error_after_mm']['mean']:.3f}",
                  f"{r['orientation_error_before_deg']['mean']:.2f} → {r['orientation_error_after_deg']['mean']:.2f}")
    out.print(t)


def print_diagnosis(out: Console, r: dict, title: str) -> None:
    """The effects table and verdict of `calib diagnose` (the verdict's words are report.html's,
    :func:`calib.diagnosis.text.verdict_lines`)."""
    from calib.diagnosis.text import headline, verdict_lines

    fin = r["final"]
    t = Table(title=title, caption="p: of a selected effect at the step that took it (the order of 'selected' "
                                   "below), else fitted alone on the point dipole, as are explained and RMS after "
                                   "(report.html says how)")
    for col in ("effect", "verdict", "p", "explained", "RMS after (µT)"):
        t.add_column(col, justify="left" if col in ("effect", "verdict") else "right", no_wrap=True)
    pairs, why_not = {}, []
    for e in r["effects"]:
        # the word is the report's own (calib.diagnosis.document.VERDICTS), as report.html shows it
        word = escape(e["verdict"])
        if not e["applicable"]:
            t.add_row(e["name"], word, "", "", "")
            why_not.append(f"{e['name']} ({e['why_not']})")
            continue
        selected = e["selected_at_step"] is not None
        t.add_row(e["name"], f"[green]{word}[/]" if selected else word,
                  f"{e['p_at_selection'] if selected else e['p']:.1g}", f"{e['explained_fraction'] * 100:.1f} %",
                  f"{e['heldout_rms_after_T'] * 1e6:.3g}")
        pairs.update({tuple(sorted((e["name"], o))): None for o in e["confounded_with"]})
    out.print(t)
    if pairs:
        out.print("confounded (one explains what the other does): "
                  + ", ".join(f"{a} ~ {b}" for a, b in pairs), highlight=False)
    if why_not:
        out.print(f"not applicable: {'; '.join(why_not)}", highlight=False)
    out.print(f"noise floor {r['noise_floor_T'] * 1e6:.3g} µT; selected: {', '.join(r['selected']) or 'nothing'}")
    out.print(f"held-out residual {fin['heldout_rms_before_T'] * 1e6:.3g} → {fin['heldout_rms_after_T'] * 1e6:.3g} µT; "
              f"position error {fin['pose_error_before_mm']['mean']:.3f} → {fin['pose_error_after_mm']['mean']:.3f} mm; "
              f"orientation {fin['orientation_error_before_deg']['mean']:.2f} → "
              f"{fin['orientation_error_after_deg']['mean']:.2f}°")
    passed, head, _ = headline(r)
    out.print(f"{'PASS' if passed else 'FAIL'} {head}", highlight=False, soft_wrap=True)
    out.print(f"left over: {verdict_lines(r)[1]}", highlight=False, soft_wrap=True)
