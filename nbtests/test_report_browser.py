"""The HTML report in a real browser: the 3-D figures draw, offline."""

import pytest

from mocaplab.report import run_demo

pytestmark = [pytest.mark.browser, pytest.mark.slow]


@pytest.fixture(scope="module")
def browser(launch_chromium):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = launch_chromium(p)
        yield b
        b.close()


def test_plotly_figures_render_offline(browser, tmp_path):
    report = run_demo(tmp_path, preset="small", timeout=600)
    page = browser.new_page()
    failed = []
    page.on("requestfailed", lambda r: failed.append(r.url))
    page.goto(report.with_name("01_synthetic_data.html").as_uri())
    page.wait_for_selector(".plotly-graph-div .main-svg", timeout=60_000)
    n = page.evaluate("document.querySelectorAll('.plotly-graph-div .gl-container, "
                      ".plotly-graph-div .main-svg').length")
    assert n >= 2
    assert not [u for u in failed if u.startswith("http")]  # nothing fetched from the network
    page.screenshot(path=str(tmp_path / "report.png"), full_page=False)
    page.close()
