"""calib.reports: the HTML builders (escaping, embedded figures, nothing fetched) and the
headless-browser check of a page as a reviewer sees it (loaded figures, verdict above the
fold, no error text, PDF, screenshot). The browser tests skip when no Chromium is installed;
the failure paths of the browser wrapper run against small fake browsers and always run."""

import base64
import io
import re
import stat
import sys
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.image as mpimg  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from calib.data.files import OutputError  # noqa: E402
from calib.reports import (  # noqa: E402
    BrowserError,
    Raw,
    esc,
    figure,
    figure_uri,
    find_browser,
    inspect_page,
    page,
    print_pdf,
    review_problems,
    screenshot,
    section,
    table,
    verdict_banner,
)

PASS_GREEN = np.array([0x1B, 0x7F, 0x3B]) / 255  # the verdict banner's pass colour (html.py's --pass)


from helpers import needs_browser  # noqa: E402


def _decode(uri):
    assert uri.startswith("data:image/png;base64,")
    return mpimg.imread(io.BytesIO(base64.b64decode(uri.split(",", 1)[1])), format="png")


def _solid_figure(color, size=(4.0, 3.0)):
    """A figure whose one axes fills the canvas with ``color`` (no ticks, no frame)."""
    fig = plt.figure(figsize=size)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.imshow(np.ones((3, 4, 3)) * np.asarray(color), aspect="auto")
    ax.set_axis_off()
    return fig


def _plot_uri(color):
    fig, ax = plt.subplots(figsize=(5, 3))
    ax.plot([0, 1, 2], [0, 1, 4], color=color, lw=3)
    ax.set_xlabel("height (mm)")
    return figure_uri(fig)


# -- the builders -----------------------------------------------------------------------------

def test_figure_uri_is_a_png_of_the_figure_and_closes_it():
    fig = _solid_figure((1.0, 0.0, 0.0))
    num = fig.number
    img = _decode(figure_uri(fig, dpi=50))
    # bbox tight: the axes fills the 4 × 3 in canvas, plus matplotlib's 0.1 in pad on each side
    assert img.shape[:2] == (round(3.2 * 50), round(4.2 * 50))
    assert np.allclose(img[img.shape[0] // 2, img.shape[1] // 2, :3], (1, 0, 0), atol=0.02)
    assert not plt.fignum_exists(num)
    # the resolution follows dpi
    assert _decode(figure_uri(_solid_figure((0, 0, 1)), dpi=100)).shape[:2] == (320, 420)


def test_text_is_escaped_everywhere_unless_raw():
    evil = '<script>alert("x")</script> & co'
    assert esc(evil) == "&lt;script&gt;alert(&quot;x&quot;)&lt;/script&gt; &amp; co"
    assert esc(Raw("<b>kept</b>")) == "<b>kept</b>"
    t = table([evil, "value"], [[evil, Raw("<b>bold</b>")]], caption=evil)
    assert "<script>" not in t and t.count("&lt;script&gt;") == 3
    assert "<td><b>bold</b></td>" in t
    for built in (section(evil, "<p>body</p>"), verdict_banner(False, evil, evil),
                  figure("data:image/png;base64,AA", alt=evil, caption=evil),
                  page(evil, "", subtitle=evil, generated_by=evil)):
        assert "<script>" not in built and "&lt;script&gt;" in built, built
    assert "<p>body</p>" in section("t", "<p>body</p>")  # a body is HTML, kept as it is


def test_numeric_cells_are_marked_and_formatted():
    t = table(["method", "mean (mm)", "p95", "note"],
              [["dipole LM", 0.123456, "0.5 ± 0.1", "3 configurations"],
               ["PIRNet-LUT", 12, "12 %", "—"],
               ["ResNet", "1.2e-3", "0.8 mm", "1.2 → 0.8"]])
    cells = re.findall(r"<td( class=\"num\")?>([^<]*)</td>", t)
    num = {text: bool(cls) for cls, text in cells}
    assert num == {"dipole LM": False, "0.1235": True, "0.5 ± 0.1": True, "3 configurations": False,
                   "PIRNet-LUT": False, "12": True, "12 %": True, "—": False,
                   "ResNet": False, "1.2e-3": True, "0.8 mm": True, "1.2 → 0.8": True}
    heads = re.findall(r"<th( class=\"num\")?>([^<]*)</th>", t)
    assert [bool(c) for c, _ in heads] == [False, True, True, False]  # the all-numeric columns
    with pytest.raises(ValueError, match="row 0 has 1 cells, the header 2"):
        table(["a", "b"], [["only one"]])


def test_figure_needs_alt_text_and_an_embedded_image():
    f = figure("data:image/png;base64,AA", "error map", "caption here")
    assert re.search(r'<figure><img src="data:image/png;base64,AA" alt="error map"><figcaption>caption here',
                     f)
    with pytest.raises(ValueError, match="alt text is required"):
        figure("data:image/png;base64,AA", "  ")
    with pytest.raises(ValueError, match="data: URI"):
        figure("https://example.org/plot.png", "a plot")


def test_verdict_banner_and_page_fetch_nothing():
    ok, bad = verdict_banner(True, "all met"), verdict_banner(False, "2 of 5 failed", "p95 too large")
    assert re.search(r'id="verdict" class="verdict pass"', ok) and "PASS" in ok
    assert re.search(r'id="verdict" class="verdict fail"', bad) and "FAIL" in bad and "p95 too large" in bad
    doc = page("Acceptance", ok + section("Errors", table(["a"], [[1.0]]) + figure(_plot_uri("k"), "a plot")),
               subtitle="run 3", generated_by="calib 0.1")
    assert doc.startswith("<!doctype html>") and '<meta charset="utf-8">' in doc
    assert doc.index('id="verdict"') < doc.index("<section")  # the verdict comes first
    # nothing outside the document: no http(s)/protocol-relative URL, no link/script/import, and
    # every src/href is a data: URI or a fragment
    assert not re.search(r"https?:|//[\w.-]+\.[a-z]{2,}|<link|<script|@import|@font-face", doc, re.I)
    assert all(v.startswith(("data:", "#")) for v in re.findall(r'(?:src|href)="([^"]*)"', doc))
    assert not re.search(r"url\((?!\s*['\"]?data:)", doc)
    # printable on A4: the paper size and the print rules are in the inline style sheet
    style = re.search(r"<style>(.*)</style>", doc, re.S).group(1)
    assert "@page{size:A4" in style
    prints = style[style.index("@media print"):]
    assert re.search(r"figure,table[^{]*\{break-inside:avoid", prints)
    assert re.search(r"img\{max-width:100%", prints)


# -- the browser wrapper against fake browsers (no Chromium needed) --------------------------

def _fake_browser(tmp_path, body):
    exe = tmp_path / "fake-browser"
    exe.write_text(f"#!{sys.executable}\nimport os, sys, time, subprocess\n"
                   "args = sys.argv[1:]\n"
                   "def opt(name):\n"
                   "    return next(a.split('=', 1)[1] for a in args if a.startswith(name + '='))\n" + body)
    exe.chmod(exe.stat().st_mode | stat.S_IXUSR)
    return str(exe)


@pytest.fixture
def html_file(tmp_path):
    p = tmp_path / "in" / "report.html"
    p.parent.mkdir()
    p.write_text(page("t", verdict_banner(True, "ok")))
    return p


def test_find_browser_order_and_a_wrong_setting(tmp_path, monkeypatch):
    empty = tmp_path / "bin"
    empty.mkdir()
    monkeypatch.setenv("PATH", str(empty))
    monkeypatch.delenv("CALIB_BROWSER", raising=False)
    assert find_browser() is None
    for name in ("google-chrome", "chromium"):
        (empty / name).write_text("#!/bin/sh\n")
        (empty / name).chmod(0o755)
    assert find_browser() == str(empty / "chromium")  # chromium before google-chrome
    other = _fake_browser(tmp_path, "")
    monkeypatch.setenv("CALIB_BROWSER", other)
    assert find_browser() == other
    monkeypatch.setenv("CALIB_BROWSER", str(tmp_path / "missing-browser"))
    with pytest.raises(BrowserError, match=r"^CALIB_BROWSER=.*missing-browser: no such executable$"):
        find_browser()
    monkeypatch.setenv("PATH", str(tmp_path / "nowhere"))
    monkeypatch.delenv("CALIB_BROWSER")
    with pytest.raises(BrowserError, match="no headless browser found"):
        print_pdf(tmp_path / "x.html", tmp_path / "x.pdf")


def test_a_failing_browser_is_one_line_quoting_its_error(tmp_path, html_file):
    exe = _fake_browser(tmp_path, (
        "sys.stderr.write('[1:1:ERROR:dbus/bus.cc:405] Failed to connect to the bus: no address\\n'\n"
        "                 'FATAL: Missing X server or $DISPLAY\\n'\n"
        "                 '[1:1:ERROR:dbus/object_proxy.cc:572] Failed to call method\\n')\n"
        "sys.exit(1)\n"))
    out = tmp_path / "out" / "r.pdf"
    out.parent.mkdir()
    with pytest.raises(BrowserError) as err:
        print_pdf(html_file, out, browser=exe)
    msg = str(err.value)
    assert "\n" not in msg and "exited with status 1" in msg
    assert msg.endswith("FATAL: Missing X server or $DISPLAY")  # the meaningful line, not D-Bus noise
    assert list(out.parent.iterdir()) == []  # nothing published, no temp file left


def test_a_browser_output_that_is_not_a_pdf_is_refused(tmp_path, html_file):
    exe = _fake_browser(tmp_path, "open(opt('--print-to-pdf'), 'w').write('<html>oops</html>')\n")
    out = tmp_path / "out" / "r.pdf"
    out.parent.mkdir()
    with pytest.raises(BrowserError, match="output is not a PDF file"):
        print_pdf(html_file, out, browser=exe)
    assert list(out.parent.iterdir()) == []
    silent = _fake_browser(tmp_path / "out", "pass\n")
    with pytest.raises(BrowserError, match="wrote no file"):
        screenshot(html_file, tmp_path / "out" / "s.png", browser=silent)
    assert [p.name for p in out.parent.iterdir()] == ["fake-browser"]


def test_the_pdf_is_published_atomically_and_never_over_a_file_unasked(tmp_path, html_file):
    exe = _fake_browser(tmp_path, "open(opt('--print-to-pdf'), 'wb').write(b'%PDF-1.4\\n%fake\\n')\n")
    out = tmp_path / "r.pdf"
    print_pdf(html_file, out, browser=exe)
    assert out.read_bytes().startswith(b"%PDF-1.4")
    out.write_bytes(b"%PDF keep")
    with pytest.raises(OutputError, match="file exists"):
        print_pdf(html_file, out, browser=exe, overwrite=False)
    assert out.read_bytes() == b"%PDF keep"


def test_a_hanging_browser_is_killed_with_its_children(tmp_path, html_file):
    pidfile = tmp_path / "child.pid"
    exe = _fake_browser(tmp_path, (
        "child = subprocess.Popen(['sleep', '60'])\n"
        f"open({str(pidfile)!r}, 'w').write(str(child.pid))\n"
        "time.sleep(60)\n"))
    t0 = time.monotonic()
    with pytest.raises(BrowserError, match=r"timed out after 1 s"):
        inspect_page(html_file, timeout=1, browser=exe)
    assert time.monotonic() - t0 < 15
    pid = int(pidfile.read_text())
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:  # killed (gone, or a zombie waiting for its reaper)
        try:
            state = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]
        except FileNotFoundError:
            break
        if state in ("Z", "X"):
            break
        time.sleep(0.05)
    else:
        pytest.fail(f"the browser's child {pid} survived the timeout")


def test_inspect_needs_the_page_and_leaves_it_alone(tmp_path, html_file):
    with pytest.raises(BrowserError, match="no such file"):
        inspect_page(tmp_path / "absent.html", browser=sys.executable)
    # a browser that loads nothing: no measurement comes back
    exe = _fake_browser(tmp_path, "print('<html><body></body></html>')\n")
    before = html_file.read_bytes(), html_file.stat().st_mtime_ns
    with pytest.raises(BrowserError, match="never finished loading"):
        inspect_page(html_file, browser=exe)
    assert (html_file.read_bytes(), html_file.stat().st_mtime_ns) == before
    assert [p.name for p in html_file.parent.iterdir()] == ["report.html"]


# -- in the real browser ----------------------------------------------------------------------

@pytest.fixture(scope="module")
def pages(tmp_path_factory):
    d = tmp_path_factory.mktemp("pages")
    good_body = (verdict_banner(True, "all 4 criteria met", "mean position error 0.41 mm ≤ 1.0 mm")
                 + section("Errors", table(["method", "mean (mm)", "p95 (mm)"],
                                           [["dipole LM", 0.41, 0.93], ["PIRNet-LUT", 0.22, 0.51]]), id="errors")
                 + section("Maps", figure(_plot_uri("tab:red"), "error against height", "first figure")
                           + figure(_plot_uri("tab:blue"), "error map", "second figure")))
    good = d / "good.html"
    good.write_text(page("Acceptance — magnet A", good_body, subtitle="validation run",
                         generated_by="calib accept (test)"))
    # what the checker must catch: a figure that does not decode, a verdict pushed below the
    # fold by a long preamble, a traceback and a nan printed into the page, an element wider
    # than the window, an image fetched from outside (the browser's network is off)
    bad_body = (section("Before the verdict", "<p>" + "A long explanation. " * 600 + "</p>")
                + verdict_banner(False, "1 of 4 criteria failed")
                + figure(_plot_uri("k"), "good figure")
                + figure("data:image/png;base64,AAAAnotapng", "broken figure")
                + '<img src="https://example.org/plot.png" alt="outside figure">'
                + "<pre>Traceback (most recent call last):\n  ValueError: x</pre>"
                + table(["method", "mean (mm)"], [["dipole LM", float("nan")]])
                + '<p style="display:none">None of this shows</p>'
                + '<div id="wide" style="width:3000px">wide</div>')
    bad = d / "bad.html"
    bad.write_text(page("Acceptance — broken", bad_body))
    return good, bad


@needs_browser
def test_a_good_page_passes_the_reviewer_check(pages):
    good, _ = pages
    before = good.read_bytes(), good.stat().st_mtime_ns
    info = inspect_page(good, width=1280, height=900)
    assert info["title"] == "Acceptance — magnet A"
    assert (info["images"], info["images_loaded"], info["broken_images"]) == (2, 2, [])
    assert info["verdict_text"].startswith("PASS all 4 criteria met")
    assert 0 < info["verdict_top_px"] < info["verdict_bottom_px"] <= 900 and info["verdict_above_fold"]
    assert (info["viewport_width_px"], info["viewport_height_px"]) == (1280, 900)
    assert info["error_texts"] == [] and info["overflowing"] == [] and info["external_urls"] == []
    assert review_problems(info, images=2) == []
    assert review_problems(info, images=3) == ["2 images on the page, expected 3"]
    assert (good.read_bytes(), good.stat().st_mtime_ns) == before  # the user's file untouched
    assert sorted(p.name for p in good.parent.iterdir()) == ["bad.html", "good.html"]
    # the fold is the window's height: in a short window the same verdict is below it
    short = inspect_page(good, width=1280, height=120)
    assert short["verdict_bottom_px"] > 120 and not short["verdict_above_fold"]


@needs_browser
def test_the_check_catches_what_a_reviewer_would(pages):
    _, bad = pages
    info = inspect_page(bad)
    assert info["images"] == 3 and info["images_loaded"] == 1
    assert sorted(info["broken_images"]) == ["broken figure", "outside figure"]
    assert info["verdict_text"].startswith("FAIL") and info["verdict_top_px"] > 900
    assert not info["verdict_above_fold"]
    shown = " | ".join(info["error_texts"])
    assert "Traceback (most recent call last)" in shown and "nan" in info["error_texts"]
    assert "None of this" not in shown  # hidden text is not what a reviewer sees
    assert info["overflowing"] == ["div#wide"]
    assert info["external_urls"] == ["https://example.org/plot.png"]
    problems = review_problems(info)
    assert problems[0] == "2 of 3 images did not load: broken figure, outside figure"
    assert re.match(r"the verdict ends \d+ px down, below the fold \(900 px\)", problems[1])
    assert [p for p in problems if p.startswith("error text shows")] == [
        "error text shows: Traceback (most recent call last): ValueError: x", "error text shows: nan"]
    assert problems[-2:] == ["wider than the window: div#wide",
                             "refers to outside URLs: https://example.org/plot.png"]


def _pdf_pages(data):
    return len(re.findall(rb"/Type\s*/Page(?!s)", data))


@needs_browser
def test_print_pdf_gives_a4_pages(pages, tmp_path):
    good, bad = pages
    out = tmp_path / "good.pdf"
    assert print_pdf(good, out) == out
    data = out.read_bytes()
    assert data.startswith(b"%PDF") and _pdf_pages(data) >= 1
    boxes = re.findall(rb"/MediaBox\s*\[\s*0 0 ([\d.]+) ([\d.]+)\s*\]", data)
    assert boxes and all(abs(float(w) - 595.3) < 1.5 and abs(float(h) - 841.9) < 1.5 for w, h in boxes)  # A4
    # the long page runs over several pages
    print_pdf(bad, tmp_path / "bad.pdf")
    assert _pdf_pages((tmp_path / "bad.pdf").read_bytes()) >= 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.pdf", "good.pdf"]


@needs_browser
def test_screenshot_is_the_window_as_the_reviewer_sees_it(pages, tmp_path):
    good, _ = pages
    out = tmp_path / "shot.png"
    assert screenshot(good, out, width=1000, height=700) == out
    img = mpimg.imread(out)[..., :3]
    assert img.shape[:2] == (700, 1000)
    assert img.var() > 0
    # the page fills the whole window: its lower part is not left blank (a plain headless
    # window keeps ~140 px for a toolbar and leaves them white)
    assert img[-100:].var() > 1e-4
    # the green pass banner is in the top third
    green = np.linalg.norm(img - PASS_GREEN, axis=-1) < 0.08
    rows = np.nonzero(green.any(axis=1))[0]
    assert green.sum() > 500 and rows.max() < 700 / 3
