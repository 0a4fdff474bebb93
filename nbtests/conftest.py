"""What the real-browser tests share: finding Debian's Chromium and launching it headless."""

import os
import shutil

import pytest

CHROMIUM_ARGS = ["--no-sandbox", "--headless", "--disable-gpu", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


@pytest.fixture(scope="session")
def chromium() -> str:
    """The system Chromium's path; skips the test (fails where a browser is required) without one.

    Playwright's own browser download is not used: the tests drive the
    distribution's Chromium (Debian: ``apt-get install chromium``).  Setting
    ``MOCAPLAB_REQUIRE_BROWSER=1`` (as CI does) turns the skip into a failure,
    so a missing browser can never pass unnoticed.
    """
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        reason = ("no headless Chromium on PATH: the real-browser tests drive the system's "
                  "Chromium (Debian/Ubuntu: apt-get install chromium)")
        if os.environ.get("MOCAPLAB_REQUIRE_BROWSER") == "1":
            pytest.fail(reason + "; MOCAPLAB_REQUIRE_BROWSER=1 requires it")
        pytest.skip(reason)
    return path


@pytest.fixture(scope="session")
def launch_chromium(chromium):
    """``launch(playwright) -> browser``: the system Chromium, headless, under playwright's control."""

    def launch(playwright):
        return playwright.chromium.launch(executable_path=chromium, headless=True, args=CHROMIUM_ARGS)

    return launch


@pytest.fixture(scope="session")
def demo_report(tmp_path_factory):
    """``index.html`` of one demo run on the small studio, shared by every test of the session
    that reads the report (the demo is the slowest thing the tests make)."""
    from mocaplab.report import run_demo

    out = tmp_path_factory.mktemp("demo")
    return run_demo(out, preset="small", timeout=600, progress=False)
