"""The diagnosis in words: the verdict's headline, the verdict and what is left, what the floor
is made of, a region of what is left — plain text from diagnosis.json's fields, formatted,
never recomputed; report.html (:mod:`calib.diagnosis.report`) and the printed table of
``calib diagnose`` (:func:`calib.result_tables.print_diagnosis`) both say them.

- **The verdict first** (:func:`headline`): PASS only when nothing that is left is
  significant, pooled or in any region (``unexplained.status`` "at_floor") — "the gap is
  explained: … selected; held-out residual 6.11 → 0.21 µT (floor 0.188 µT)"; FAIL otherwise
  — "a gap remains unexplained: 0.9 µT left, 1.9× the floor, at sensors 5, 8, 2", or in one
  region, "a gap remains unexplained at height 42–60 mm: 3.44 µT vs floor 1.58 µT, 2.18×, p
  1e-09", or, where a p is significant but the residual is within the ratio guard ("within_
  floor_uncertainty"), "the residual is 1.05× the floor: significant (p 3e-06) but within the
  floor's own uncertainty (up to 1.2×)". Sensors are named by their labels (the lab's own
  numbering, ``/array/labels``).
- **The numbers** as the page and the table show them (:func:`fmt_uT`, :func:`fmt_ratio`,
  :func:`fmt_times`, :func:`fmt_p`, :func:`sensor_list`).
"""

from __future__ import annotations

import math

from calib.diagnosis.verdict import region_order

#: the significant regions the verdict's "what is left" names (the most significant first)
MAX_REGIONS_SAID = 3


# -- numbers as the page shows them ------------------------------------------------------------

def fmt_uT(t) -> str:
    """A field in T as µT text (3 significant digits)."""
    return f"{t * 1e6:.3g}"


def fmt_ratio(ratio) -> str:
    """A ratio to the floor as text ("1.11"); a floor of zero makes it "unbounded" (never
    "inf" on the page)."""
    return f"{ratio:.3g}" if math.isfinite(ratio) else "unbounded"


def fmt_times(ratio) -> str:
    """A ratio to the floor as "1.11×" (or "unbounded×")."""
    return f"{fmt_ratio(ratio)}×"


def sensor_list(labels) -> str:
    """Sensor labels as a list ("10, 9, 5")."""
    return ", ".join(str(x) for x in labels)


def fmt_p(p) -> str:
    """A p-value as text (1 significant digit)."""
    return f"{p:.1g}"


def region_name(g: dict) -> str:
    """A region of ``unexplained.regions`` in words: "height 42–60 mm", "10–25 mm from the
    nearest sensor", "sensor 10" (its label)."""
    if g["kind"] == "sensor":
        return f"sensor {g['sensor_label']}"
    lo, hi = (x * 1e3 for x in g["range_m"])
    span = f"{lo:.0f}–{hi:.0f} mm"
    return f"height {span}" if g["kind"] == "height" else f"{span} from the nearest sensor"


def _flagged(un: dict, key: str) -> list[dict]:
    """The regions flagged by ``key`` ("significant", or "p_holm" below the level), most
    significant first."""
    level = un["region_test"]["level"]
    rows = [g for g in un["regions"] if (g["significant"] if key == "significant" else g["p_holm"] < level)]
    return sorted(rows, key=region_order)


def region_sentence(g: dict) -> str:
    """One region's excess: "at height 42–60 mm: 3.44 µT vs floor 1.58 µT, 2.18×, p 1e-09"."""
    return (f"at {region_name(g)}: {fmt_uT(g['rms_T'])} µT vs floor {fmt_uT(g['floor_T'])} µT, {fmt_times(g['ratio'])}, "
            f"p {fmt_p(g['p_holm'])}")


# -- the sentences -------------------------------------------------------------------------------

def floor_sentence(rep: dict) -> str:
    """What the floor is made of, and which parts were measured, assumed (from what, and
    what would measure it) or estimated; and, where the file has repeated sensor surveys,
    the marker scatter they show beside the tracker's error."""
    parts = rep["floor_parts_T"]
    src = rep["noise_source"]
    tr = rep.get("tracker_sigma_m") or {"source": "file", "value": None}
    per = "burst mean" if src["kind"] == "bursts" else "reading"
    # the floor's part also holds the error of the subtracted background mean (and, for bursts,
    # is per mean): where that makes it differ from the source's σ of one reading, say so
    with_bg = (f" (with the error of the subtracted background mean; {fmt_uT(src['sigma_T'])} µT per reading alone)"
               if src["kind"] != "bursts" and abs(parts["sensor_noise"] - src["sigma_T"]) > 0.01 * src["sigma_T"]
               else "")
    noise = (f"sensor noise {fmt_uT(parts['sensor_noise'])} µT per {per}{with_bg}, {src['about']}" if src["measured"] else
             f"sensor noise {fmt_uT(parts['sensor_noise'])} µT per reading{with_bg}, assumed: {src['about']} "
             f"(nothing measured or declared it; {src['to_measure']})")
    how = {"file": "from the file's /configs/pose_std",
           "option": "as given by --tracker-sigma-mm",
           "bench": "from the bench file's [tracker] sigma_m",
           "estimated": "estimated from the data (the file does not say it)"}[tr["source"]]
    sig = f" ({tr['value'] * 1e3:.3g} mm per axis)" if tr.get("value") is not None else ""
    marker = tr.get("survey_marker_sigma_m")
    survey = ""
    if marker is not None:
        survey = (f" The file's repeated sensor surveys scatter by {marker * 1e3:.3g} mm per axis per marker: "
                  "a rigid body of several markers is tracked at least that well, so this bounds the tracker's "
                  "error from above without measuring it")
        if tr.get("plausible_against_survey") is False:
            survey += f"; the estimate is {tr['value'] / marker:.2g}× that, implausibly large"
        survey += "."
    return (f"The noise floor ({fmt_uT(rep['noise_floor_T'])} µT RMS): {noise}; and the tracker's pose "
            f"error{sig}, {how}, through the field gradient: {fmt_uT(parts['tracker_pose'])} µT RMS.{survey}")


def within_sentence(rep: dict) -> str:
    """What is significant but within the floor's own uncertainty (``unexplained.status``
    "within_floor_uncertainty"): the pooled residual, or the most significant region."""
    un = rep["unexplained"]
    guard, level = fmt_times(un["region_test"]["ratio_above"]), un["region_test"]["level"]
    if un["p"] < level:
        return (f"the residual is {fmt_times(un['ratio_to_floor'])} the floor: significant (p {fmt_p(un['p'])}) but "
                f"within the floor's own uncertainty (up to {guard})")
    g = _flagged(un, "p_holm")[0]
    return (f"at {region_name(g)} the residual is {fmt_times(g['ratio'])} its floor: significant (p {fmt_p(g['p_holm'])}) "
            f"but within the floor's own uncertainty (up to {guard})")


def verdict_lines(rep: dict) -> tuple[str, str]:
    """The verdict (which effects were found) and what is left, as plain text, never at odds
    with each other (nor with the banner: "at the floor" only where nothing is significant)."""
    un = rep["unexplained"]
    ratio = un["ratio_to_floor"]
    status = un["status"]
    regions = _flagged(un, "significant")
    if rep["selected"]:
        verdict = "selected, in order: " + ", ".join(rep["selected"])
    elif un["pooled_significant"]:
        verdict = (f"no catalog effect is significant, but the residual is {fmt_times(ratio)} the noise floor and "
                   "significantly above it")
    elif status == "unexplained":
        verdict = (f"no catalog effect is significant, but the residual is significantly above the floor "
                   f"{region_sentence(regions[0])}")
    elif status == "within_floor_uncertainty":
        verdict = f"no catalog effect is significant; {within_sentence(rep)}"
    else:
        verdict = "nothing significant: the data agree with the point dipole within the noise floor"
    if status == "unexplained":
        where = (f" ({fmt_times(ratio)} the floor)" if un["pooled_significant"] else "")
        more = [region_sentence(g) for g in regions[:MAX_REGIONS_SAID]]
        rest = len(regions) - len(more)
        left = (f"still significant{where} — an effect outside the catalog, or one it cannot separate"
                + (f"; {'; '.join(more)}" if more else "")
                + (f"; and {rest} more region{'s' if rest > 1 else ''} (the table of regions)" if rest > 0 else ""))
    elif status == "within_floor_uncertainty":
        left = within_sentence(rep)
    else:
        tr = rep["floor_parts_T"]["tracker_pose"]
        share = (tr**2 / rep["noise_floor_T"] ** 2) if rep["noise_floor_T"] > 0 else 0.0
        left = (f"not significant ({fmt_times(ratio)} the floor, nor in any region): the residual is at the floor"
                + (f", {share * 100:.0f} % of whose variance is the tracker's pose error" if share >= 0.05 else ""))
    return verdict, left


def headline(rep: dict) -> tuple[bool, str, str]:
    """The verdict banner's ``(passed, headline, detail)``: passed only when nothing that is
    left is significant (``unexplained.status`` "at_floor": no p below the level, pooled or in
    a region). The headline says it in one line, from the report's own fields: what was
    selected and how far the held-out residual fell; or how much is left, how many times the
    floor, and at which sensors (the worst three, by label); or the region where it is left;
    or that a p is significant but the residual within the floor's own uncertainty. The
    detail adds the pose errors before → after."""
    fin, un = rep["final"], rep["unexplained"]
    sel = rep["selected"]
    before, after, floor = fin["heldout_rms_before_T"], fin["heldout_rms_after_T"], rep["noise_floor_T"]
    passed = un["status"] == "at_floor"
    if passed and sel:
        head = (f"the gap is explained: {', '.join(sel)} selected; held-out residual {fmt_uT(before)} → "
                f"{fmt_uT(after)} µT (floor {fmt_uT(floor)} µT)")
    elif passed:
        head = (f"no gap: the data agree with the point dipole within the noise floor; held-out residual "
                f"{fmt_uT(before)} µT (floor {fmt_uT(floor)} µT)")
    elif un["pooled_significant"]:
        head = (f"a gap remains unexplained: {fmt_uT(after)} µT left, {fmt_times(un['ratio_to_floor'])} the floor, "
                f"at sensors {sensor_list(un['where']['worst_sensor_labels'])}")
    elif un["status"] == "unexplained":
        head = f"a gap remains unexplained {region_sentence(_flagged(un, 'significant')[0])}"
    else:
        head = within_sentence(rep)
    pe_b, pe_a = fin["pose_error_before_mm"], fin["pose_error_after_mm"]
    or_b, or_a = fin["orientation_error_before_deg"], fin["orientation_error_after_deg"]
    if sel:
        detail = (f"Position error {pe_b['mean']:.3f} → {pe_a['mean']:.3f} mm, orientation {or_b['mean']:.2f}° → "
                  f"{or_a['mean']:.2f}° (mean; dipole LM → LM on the selected effects, held out)"
                  + ("" if passed else f"; selected: {', '.join(sel)}, held-out residual {fmt_uT(before)} → "
                                       f"{fmt_uT(after)} µT") + ".")
    else:
        detail = (f"Position error {pe_b['mean']:.3f} mm, orientation {or_b['mean']:.2f}° (mean, dipole LM); "
                  "no catalog effect selected.")
    return passed, head, detail
