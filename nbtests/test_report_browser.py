"""The HTML report in a real browser, offline: every plotly figure of every page draws, and no
page shows a widget's repr.

The report is the session's one demo run (the ``demo_report`` fixture of
``conftest.py``, shared with ``test_notebooks.py``), so this adds only the
browser's time to the tests.
"""

import re
from pathlib import Path

import pytest

pytestmark = [pytest.mark.browser, pytest.mark.slow]

WIDGET_REPR = re.compile(r"(interactive|HBox|VBox|FloatSlider|IntSlider|Output|Dropdown|Tab)"
                         r"\(children=|\b(FloatSlider|IntSlider|Dropdown)\(value=")
"""What a widget's view falls back to in a page without a kernel."""


@pytest.fixture(scope="module")
def browser(launch_chromium):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = launch_chromium(p)
        yield b
        b.close()


def offline_page(browser):
    """A page that may load only files: every other request is aborted and recorded."""
    page = browser.new_page()
    blocked = []

    def route(r):
        if r.request.url.startswith("file:"):
            r.continue_()
        else:
            blocked.append(r.request.url)
            r.abort()

    page.route("**/*", route)
    return page, blocked


def linked_pages(index: Path) -> list[Path]:
    """The notebook pages ``index.html`` links to."""
    links = re.findall(r"href='([^'#]+\.html)'", index.read_text())
    return [index.parent / h for h in dict.fromkeys(links)]


def test_the_index_links_every_notebook_and_summarizes_every_stage(demo_report):
    from mocaplab.report import notebooks_dir

    pages = {p.name for p in linked_pages(demo_report)}
    assert pages == {nb.stem + ".html" for nb in notebooks_dir().glob("[0-9][0-9]_*.ipynb")}
    index = demo_report.read_text()
    for stage in ("calibration", "surface", "tracking", "fitting"):
        assert f"id='{stage}'" in index and f"figures/{stage}.png" in index
    for figure in ("focal_error_pct_max", "rms_to_truth_mm", "opencv_sgbm", "rms_3d_mm",
                   "mpjpe_mm", "separate <code>mocaplab bench"):
        assert figure in index


def test_every_page_renders_its_plotly_figures_offline(browser, demo_report, tmp_path):
    page, blocked = offline_page(browser)
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    checked = {}
    for path in [demo_report, *linked_pages(demo_report)]:
        page.goto(path.as_uri(), wait_until="load", timeout=120_000)
        n = page.evaluate("document.querySelectorAll('div.plotly-graph-div').length")
        if n:
            # every figure div gets plotly's drawing (an SVG root; WebGL scenes inside it)
            page.wait_for_function(
                "() => [...document.querySelectorAll('div.plotly-graph-div')].every("
                "d => d.classList.contains('js-plotly-plot') && d.querySelector('.main-svg'))",
                timeout=180_000, polling=1000)
        # what the page shows as results: the notebooks' output areas (their code may well
        # name widgets), the whole page for the index
        text = page.evaluate("(() => { const outs = [...document.querySelectorAll("
                             "'.jp-OutputArea')]; return outs.length ? outs.map("
                             "o => o.innerText).join('\\n') : document.body.innerText; })()")
        shown = WIDGET_REPR.search(text)
        assert shown is None, f"{path.name} shows a widget repr: {shown.group(0)}"
        img = page.evaluate("[...document.images].filter(i => !i.complete || "
                            "i.naturalWidth === 0).map(i => i.src.slice(0, 80))")
        assert img == [], f"{path.name}: images that did not load: {img}"
        checked[path.name] = n
    page.close()
    assert blocked == [], f"requests to the network: {blocked[:5]}"
    assert errors == [], f"script errors: {errors[:3]}"
    # the notebooks' 3-D views are there to check: at least one figure on most pages
    assert sum(1 for n in checked.values() if n) >= 4, checked
    assert checked["index.html"] == 0


def test_the_repr_check_can_fail():
    """What the page check looks for is what a widget's view falls back to."""
    assert WIDGET_REPR.search("interactive(children=(FloatSlider(value=404.0, min=0.0")
    assert WIDGET_REPR.search("HBox(children=(VBox(children=(FloatSlider(value=0.0")
    assert WIDGET_REPR.search("a figure of 3 cameras") is None
