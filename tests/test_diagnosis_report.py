"""calib diagnose's report.html as a reviewer sees it (issue 13): the verdict banner says the
diagnosis' headline from the report's own fields, the page passes the headless-browser check
(every figure loaded, the verdict above the fold, no error text, nothing wider than the
window, nothing fetched), and every map is drawn in the array frame — x horizontal, y
vertical, equal aspect — with no tick label of one panel running into another.

One small simulated run (a 4 × 3 array: x has more sensors than y, so a transposed map shows)
diagnosed twice with a few candidates: once with the effects it holds among them (PASS), once
without its dominant one (FAIL)."""

from __future__ import annotations

import re
from dataclasses import replace

import matplotlib

matplotlib.use("Agg")
import matplotlib.image as mpimg  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from calib.config.bench import load_bench  # noqa: E402
from calib.config.plan import Plan, grid_plan_poses  # noqa: E402
from calib.config.sim import EffectConfig  # noqa: E402
from calib.data.dataset import read_dataset  # noqa: E402
from calib.diagnosis import report  # noqa: E402
from calib.diagnosis.engine import diagnose  # noqa: E402
from calib.diagnosis.files import write_outputs  # noqa: E402
from calib.diagnosis.selftest import BASE  # noqa: E402
from calib.diagnosis.significance import P_SIGNIFICANT  # noqa: E402
from calib.reports import inspect_page, review_problems, screenshot  # noqa: E402
from calib.reports.heights import height_groups  # noqa: E402
from calib.sim.simulate import simulate_dataset  # noqa: E402
from pirnet.geometry import SensorArray  # noqa: E402

ROWS, COLS, PITCH_M = 4, 3, 0.04  # rows along x, columns along y (SensorArray.grid)
EFFECTS = {"sensor_gain": {"sigma": 0.05}, "magnet_offset": {"sigma_m": 3e-4}}
# temperature_drift: not applicable to a run whose temperature does not vary (a row of its own)
FOUND = ("background", "sensor_gain", "magnet_offset", "temperature_drift")
MISSING = ("background", "magnet_offset", "temperature_drift")  # without the gain it holds
PASS_GREEN = np.array([0x1B, 0x7F, 0x3B]) / 255  # calib/reports/html.py's --pass
MAP_FIGURES = ("sensors", "pose")


from helpers import needs_browser  # noqa: E402


@pytest.fixture(scope="module")
def diagnosed(tmp_path_factory):
    """``{"pass": (res, folder), "fail": (res, folder)}``: the run diagnosed with and without its
    dominant effect among the candidates, the outputs written as calib diagnose writes them."""
    tmp = tmp_path_factory.mktemp("diag-report")
    cfg = load_bench()
    arr = cfg.array
    array = SensorArray.grid(ROWS, COLS, PITCH_M, sensor_model=arr.sensor_model, full_scale_T=arr.full_scale_T,
                             lsb_T=arr.lsb_T)
    cfg = replace(cfg, array=array, sim=replace(cfg.sim, seed=41, effects=EffectConfig(set(BASE) | set(EFFECTS),
                                                                                        EFFECTS)))
    poses = grid_plan_poses((-0.04, 0.04, 3), (-0.04, 0.04, 3), (0.045, 0.09, 3), 1, (30.0, 150.0), seed=5)
    plan = Plan("report", poses, samples_per_config=4, settle_s=0.1, background=("before",), background_samples=20)
    path = tmp / "run.h5"
    simulate_dataset(str(path), cfg, plan)  # 27 configurations
    ds = read_dataset(str(path))
    out = {}
    for key, cands in (("pass", FOUND), ("fail", MISSING)):
        res = diagnose(ds, candidates=cands)
        folder = tmp / key
        write_outputs(res, folder)
        out[key] = (res, folder)
    return out


# -- the verdict --------------------------------------------------------------------------------

def _numbers(text: str) -> list[float]:
    return [float(x) for x in re.findall(r"\d+(?:\.\d+)?", text)]


def test_the_headline_is_the_reports_own_numbers(diagnosed):
    rep = diagnosed["pass"][0].report
    fin, un = rep["final"], rep["unexplained"]
    assert rep["selected"] == ["sensor_gain", "magnet_offset"] and not un["significant"]
    passed, head, detail = report.headline(rep)
    assert passed
    assert head.startswith("the gap is explained: sensor_gain, magnet_offset selected; held-out residual ")
    # before → after (floor), each the report's field to 3 significant digits
    want = [fin["heldout_rms_before_T"], fin["heldout_rms_after_T"], rep["noise_floor_T"]]
    got = _numbers(head.split("held-out residual", 1)[1])
    assert len(got) == 3 and np.allclose(got, np.asarray(want) * 1e6, rtol=5e-3), (got, want)
    assert got[1] < 0.1 * got[0]  # the gain and the offset explained: it fell to near the floor
    assert _numbers(detail)[:2] == pytest.approx([fin["pose_error_before_mm"]["mean"],
                                                  fin["pose_error_after_mm"]["mean"]], abs=6e-4)

    rep = diagnosed["fail"][0].report
    fin, un = rep["final"], rep["unexplained"]
    assert "sensor_gain" not in rep["selected"] and un["significant"]  # the gain it holds, unmodelled
    passed, head, _ = report.headline(rep)
    assert not passed
    m = re.fullmatch(r"a gap remains unexplained: ([\d.]+) µT left, ([\d.]+)× the floor, at sensors ([\d, ]+)", head)
    assert m, head
    assert float(m[1]) == pytest.approx(fin["heldout_rms_after_T"] * 1e6, rel=5e-3)
    assert float(m[2]) == pytest.approx(un["ratio_to_floor"], rel=5e-3) and float(m[2]) > 1.2
    worst = [int(s) for s in m[3].split(", ")]
    assert worst == un["where"]["worst_sensors"]
    # the worst sensors named are the ones with the largest held-out residual
    per = np.asarray(un["where"]["per_sensor_rms_T"])
    assert set(worst) == set(np.argsort(per)[-len(worst):])


def test_a_selected_effect_shows_the_p_of_the_step_that_selected_it(diagnosed):
    """"p alone" is the effect on the point dipole at the first step; an effect selected later
    is significant on top of those before it: the table shows that step's p beside "selected"."""
    rep = diagnosed["pass"][0].report
    html = report.effects_table(rep).replace(' class="num"', "")  # the cells, whatever their alignment
    assert "<th>p at selection</th><th>p alone (first step)</th>" in html
    by_name = {e["name"]: e for e in rep["effects"]}
    for step in rep["steps"]:
        eff = by_name[step["added"]]
        assert eff["verdict"] == "selected" and eff["selected_at_step"] == step["step"]
        assert eff["p_at_selection"] == step["p"] < P_SIGNIFICANT
        assert (f"<td>{eff['name']}</td><td>selected</td><td>{step['p']:.1g} (step {step['step']})</td>"
                f"<td>{eff['p']:.1g}</td>") in html
    for eff in rep["effects"]:
        if eff["verdict"] != "selected":
            assert eff["p_at_selection"] is None
            assert f"<td>{eff['name']}</td><td>{eff['verdict']}</td><td>—</td>" in html


# -- in the browser ----------------------------------------------------------------------------

@needs_browser
@pytest.mark.parametrize("case", ["pass", "fail"])
def test_report_html_passes_the_reviewer_check(diagnosed, case):
    res, folder = diagnosed[case]
    page = folder / "report.html"
    info = inspect_page(page, width=1280, height=900)
    n_figures = 4 if res.report["steps"] else 3
    assert review_problems(info, images=n_figures) == []
    assert info["images_loaded"] == info["images"] == n_figures
    assert info["verdict_above_fold"] and info["verdict_bottom_px"] <= 900
    word, head = ("PASS", "the gap is explained") if case == "pass" else ("FAIL", "a gap remains unexplained")
    assert info["verdict_text"].startswith(f"{word} {head}")
    assert info["error_texts"] == [] and info["overflowing"] == [] and info["external_urls"] == []
    assert info["title"].startswith("Sim-to-real diagnosis")
    # every effect diagnosed has its row with its verdict word, as the printed table has
    html = page.read_text()
    for eff in res.report["effects"]:
        assert f"<td>{eff['name']}</td><td>{eff['verdict']}</td>" in html, eff["name"]


@needs_browser
def test_the_screenshot_shows_the_pass_banner_at_the_top(diagnosed, tmp_path):
    _, folder = diagnosed["pass"]
    shot = screenshot(folder / "report.html", tmp_path / "shot.png", width=1280, height=900)
    img = mpimg.imread(shot)[..., :3]
    assert img.shape[:2] == (900, 1280)
    green = np.linalg.norm(img - PASS_GREEN, axis=-1) < 0.08
    rows = np.nonzero(green.any(axis=1))[0]
    assert green.sum() > 2000 and rows.max() < 300  # the banner's border and words, in the top third


# -- the figures ---------------------------------------------------------------------------------

def _is_colorbar(ax) -> bool:
    return ax.get_label() == "<colorbar>"


def _map_axes(fig):
    return [ax for ax in fig.axes if not _is_colorbar(ax)]


def check_maps(figs, array, pose, pos_err_mm) -> None:
    """Every map axis: x horizontal and y vertical in mm, equal aspect, y labelled (or shared
    with one that is); the sensor squares at their (x, y) and the pose dots at theirs."""
    for name in MAP_FIGURES:
        axes = _map_axes(figs[name])
        assert axes, name
        for ax in axes:
            assert ax.get_xlabel() == "x (mm)", (name, ax.get_title(), ax.get_xlabel())
            labelled = ax.get_ylabel() == "y (mm)" or any(
                o.get_ylabel() == "y (mm)" for o in ax.get_shared_y_axes().get_siblings(ax))
            assert labelled, (name, ax.get_title(), ax.get_ylabel())
            assert ax.get_aspect() == 1.0, (name, ax.get_aspect())
    pos_mm = array.positions[:, :2] * 1e3
    for ax in _map_axes(figs["sensors"]):
        # each sensor's value is written at the centre of its square, at its (x, y)
        centres = {int(t.get_gid().split()[1]): t.get_position() for t in ax.texts
                   if (t.get_gid() or "").startswith("sensor ")}
        assert sorted(centres) == list(range(array.n))
        assert np.allclose([centres[k] for k in range(array.n)], pos_mm, atol=1e-9)
        (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
        assert x0 < pos_mm[:, 0].min() < pos_mm[:, 0].max() < x1 and y0 < pos_mm[:, 1].min() < pos_mm[:, 1].max() < y1
        # the array is 4 sensors along x and 3 along y: wider than tall
        assert (x1 - x0) > 1.2 * (y1 - y0)
    drawn = np.vstack([c.get_offsets() for ax in _map_axes(figs["pose"]) for c in ax.collections])
    colours = np.concatenate([c.get_array() for ax in _map_axes(figs["pose"]) for c in ax.collections])
    want = np.column_stack([pose[:, :2] * 1e3, pos_err_mm])
    got = np.column_stack([drawn, colours])
    assert got.shape == want.shape
    order = lambda a: a[np.lexsort(a.T[::-1])]  # noqa: E731
    assert np.allclose(order(got), order(want), atol=1e-9)  # every configuration, at its x, y


def _name(ax) -> str:
    return repr(ax.get_title() or ax.get_label())


def _overlap(a, b, tol=0.5) -> bool:
    return (min(a.x1, b.x1) - max(a.x0, b.x0) > tol) and (min(a.y1, b.y1) - max(a.y0, b.y0) > tol)


def _drawn_tick_labels(ax) -> list:
    """The tick labels ``ax`` draws: visible, not empty, at a tick inside the view (an axis keeps
    labels for the ticks just outside it, which are not drawn), either side of the axis."""
    out = []
    for axis in (ax.xaxis, ax.yaxis):
        lo, hi = sorted(axis.get_view_interval())
        eps = 1e-9 * max(abs(lo), abs(hi), 1.0)
        for tick in axis.get_major_ticks() + axis.get_minor_ticks():
            if not (tick.get_visible() and lo - eps <= tick.get_loc() <= hi + eps):
                continue
            out += [t for t in (tick.label1, tick.label2) if t.get_visible() and t.get_text().strip()]
    return out


def tick_label_clashes(fig) -> list[str]:
    """Pairs of neighbouring panels (colour bars included) where a tick label of one overlaps
    a tick label of the other, or the other's plotting area."""
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    labels = {ax: [(t.get_text(), t.get_window_extent(r)) for t in _drawn_tick_labels(ax)] for ax in fig.axes}
    out = []
    for i, a in enumerate(fig.axes):
        for b in fig.axes[i + 1:]:
            for (one, other) in ((a, b), (b, a)):
                for text, box in labels[one]:
                    hits = [t for t, bb in labels[other] if _overlap(box, bb)]
                    if hits:
                        out.append(f"{_name(one)} label {text!r} over {_name(other)} label {hits[0]!r}")
                    if _overlap(box, other.get_window_extent(r)):
                        out.append(f"{_name(one)} label {text!r} inside the panel {_name(other)}")
    return out


@pytest.mark.parametrize("case", ["pass", "fail"])
def test_every_map_has_x_across_and_y_up(diagnosed, case):
    res, _ = diagnosed[case]
    figs = report.figures(res)
    check_maps(figs, res.data.ds.array, res.data.pose, res.before["pos_mm"])
    # the heights of the plan, one panel each (the tracker's scatter does not split a height)
    titles = [ax.get_title() for ax in _map_axes(figs["pose"])]
    assert titles == ["z ≈ 45 mm", "z ≈ 68 mm", "z ≈ 90 mm"]


@pytest.mark.parametrize("case", ["pass", "fail"])
def test_no_tick_label_runs_into_a_neighbouring_panel(diagnosed, case):
    res, _ = diagnosed[case]
    figs = report.figures(res)
    assert set(figs) == {"sensors", "where", "pose"} | ({"steps"} if res.report["steps"] else set())
    for name, fig in figs.items():
        assert tick_label_clashes(fig) == [], name
        # panels side by side share their y axis: the right-hand ones print no y tick labels
        panels = _map_axes(fig)
        for ax in panels[1:]:
            if panels[0] in ax.get_shared_y_axes().get_siblings(ax):
                assert not any(t.get_visible() and t.get_text() for t in ax.get_yticklabels()), name
        if name in ("sensors", "where", "pose"):
            assert len(panels) > 1 and all(panels[0] in ax.get_shared_y_axes().get_siblings(ax) for ax in panels)


def test_the_height_panels_follow_the_plan():
    rng = np.random.default_rng(1)
    z = np.repeat([0.06, 0.0867, 0.1133, 0.14], 10) + rng.normal(scale=2e-4, size=40)  # tracker scatter
    groups, titles, _ = height_groups(z, report.MAX_HEIGHT_PANELS, report.HEIGHT_BINS)
    assert titles == ["z ≈ 60 mm", "z ≈ 87 mm", "z ≈ 113 mm", "z ≈ 140 mm"]
    assert sorted(np.concatenate(groups).tolist()) == list(range(40))
    # heights everywhere: four quantile bands, every configuration in one
    z = rng.uniform(0.05, 0.15, 200)
    groups, titles, _ = height_groups(z, report.MAX_HEIGHT_PANELS, report.HEIGHT_BINS)
    assert len(groups) == report.HEIGHT_BINS and sum(len(g) for g in groups) == 200
    assert all(re.fullmatch(r"z \d+–\d+ mm", t) for t in titles)


def test_the_clash_check_sees_labels_running_into_the_next_panel():
    """The instrument of the test above: three equal-aspect panels each with its own y tick
    labels, packed without a layout (as the report's pose map was), do clash."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.0, 2.2))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 3)
    fig.subplots_adjust(wspace=0.02)
    for ax in axes:
        ax.scatter([-40, 0, 40], [-40000, 0, 40000])
        ax.set_title(f"panel {list(axes).index(ax)}")
    clashes = tick_label_clashes(fig)
    assert clashes and all("'panel " in c for c in clashes)
    assert any("inside the panel 'panel 0'" in c for c in clashes)
