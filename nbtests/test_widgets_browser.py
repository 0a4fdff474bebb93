"""The widgets in a real JupyterLab, driven in a real Chromium.

Starts JupyterLab on 127.0.0.1 with throw-away notebooks: one shows a
``SeedPickerWidget`` (ipympl), clicks once in each of the three images and
runs a cell that prints what the picker received; the other shows a
``BodyPoser`` (ipywidgets sliders beside a plotly FigureWidget), types a new
joint angle into a slider and checks that the model followed and that the
plot in the page (plotly.js's data, read from the DOM) shows the new skin.
The server is stopped at the end.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request

import nbformat
import numpy as np
import pytest

pytestmark = [pytest.mark.browser, pytest.mark.slow]

CELLS = [
    "%matplotlib widget",
    """import numpy as np
from mocaplab.testing import warped_pair
from mocaplab.widgets import SeedPicker, SeedPickerWidget
rng = np.random.default_rng(0)
T, S = warped_pair(rng, np.eye(2), np.array([3.0, 0.0]), size=(90, 120))
images = [S.clip(0, 255), T.clip(0, 255), S.clip(0, 255)]
picker = SeedPicker(images)
widget = SeedPickerWidget(picker, titles=["left", "center", "right"], width=9)
display(widget.show())""",
    """import json
print("CLICKS:" + json.dumps({"clicks": picker.clicks,
      "refined": {str(k): v.tolist() for k, v in picker.refined.items()}}))""",
]


PLACER_CELLS = [
    "%matplotlib widget",
    """import numpy as np
from mocaplab.testing import warped_pair
from mocaplab.widgets import JointPlacer, JointPlacerWidget
rng = np.random.default_rng(0)
T, S = warped_pair(rng, np.eye(2), np.array([3.0, 0.0]), size=(90, 120))
placer = JointPlacer([S.clip(0, 255), T.clip(0, 255), S.clip(0, 255)],
                     joints=("pelvis", "thigh_l"))
widget = JointPlacerWidget(placer, titles=["left", "center", "right"], width=9)
display(widget.show())""",
    """import json
c = placer.clicks()
print("PLACED:" + json.dumps({"parts": list(c.parts), "xy": c.xy.tolist(),
      "current": placer.current_joint}))""",
]


POSER_CELLS = [
    """from mocaplab.body.model import default_model
from mocaplab.widgets import BodyPoser
poser = BodyPoser(default_model(), dofs=("elbow_l_flex",), shapes=("thigh_depth",))
display(poser.widget())""",
    """import json, numpy as np
sk = poser.model.skeleton
x = poser.skin.vertices[:, 0].astype(np.float32)
print("POSER:" + json.dumps({
    "elbow_deg": float(np.rad2deg(poser.theta[sk.dof_index("elbow_l_flex")])),
    "n": len(x), "x_sum": float(x.sum(dtype=np.float64)), "x_samples": x[::97].tolist()}))""",
]

# the x of the plotted skin, as plotly.js holds it in the page (a Float32Array)
PLOTTED_X = """() => { const gd = document.querySelector('.js-plotly-plot');
                      const full = gd._fullData && gd._fullData[0] && gd._fullData[0].x;
                      return {x: Array.from(gd.data[0].x), full: full ? Array.from(full) : null}; }"""
PLOTTED = """() => { const gd = document.querySelector('.js-plotly-plot');
                    return gd.data && gd.data[0].x && gd.data[0].x.length > 0; }"""
PLOT_CHANGED = """() => { const x = document.querySelector('.js-plotly-plot').data[0].x;
                         const b = window.plottedBefore;
                         return x.length !== b.length || x.some((v, i) => v !== b[i]); }"""


def _notebook(path, cells):
    nb = nbformat.v4.new_notebook()
    nb.cells = [nbformat.v4.new_code_cell(c) for c in cells]
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3",
                                 "language": "python"}
    nbformat.write(nb, path)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def lab(tmp_path_factory, chromium):
    tmp_path = tmp_path_factory.mktemp("lab")
    _notebook(tmp_path / "picker.ipynb", CELLS)
    _notebook(tmp_path / "poser.ipynb", POSER_CELLS)
    _notebook(tmp_path / "placer.ipynb", PLACER_CELLS)
    settings = tmp_path / "settings" / "@jupyterlab" / "apputils-extension"
    settings.mkdir(parents=True)
    (settings / "notification.jupyterlab-settings").write_text(
        json.dumps({"fetchNews": "false", "checkForUpdates": False}))
    port, token = _free_port(), "mocaplab-test"
    env = {**os.environ, "JUPYTERLAB_SETTINGS_DIR": str(tmp_path / "settings"),
           "JUPYTERLAB_WORKSPACES_DIR": str(tmp_path / "workspaces"), "MPLBACKEND": ""}
    env.pop("MPLBACKEND")
    proc = subprocess.Popen(
        [sys.executable, "-m", "jupyter", "lab", "--no-browser", "--allow-root",
         "--ip=127.0.0.1", f"--port={port}", f"--IdentityProvider.token={token}",
         "--LabApp.expose_app_in_browser=True", f"--ServerApp.root_dir={tmp_path}"],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        for _ in range(120):
            try:
                urllib.request.urlopen(f"{url}/api/status?token={token}", timeout=1)
                break
            except OSError:
                time.sleep(0.5)
        else:
            pytest.fail("JupyterLab did not start within 60 s")
        yield url, token
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)


def _open_and_run(browser, url, token, name):
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    page.goto(f"{url}/lab/tree/{name}?reset&token={token}")
    page.wait_for_function("window.jupyterapp !== undefined", timeout=60_000)
    # "Run All" before the kernel is connected does nothing: wait for it
    page.wait_for_function(
        """() => { const w = window.jupyterapp.shell.currentWidget;
                   const k = w && w.sessionContext && w.sessionContext.session
                             && w.sessionContext.session.kernel;
                   return k && k.connectionStatus === 'connected' && k.status === 'idle'; }""",
        timeout=90_000)
    page.evaluate("window.jupyterapp.commands.execute('notebook:run-all-cells')")
    return page


def _run_last_cell(page):
    page.evaluate("""() => { const nb = window.jupyterapp.shell.currentWidget.content;
                             nb.activeCellIndex = nb.widgets.length - 1;
                             return window.jupyterapp.commands.execute('notebook:run-cell'); }""")


def _click_figure(page, where) -> None:
    """Mouse clicks at fractions (x, y) of the last ipympl figure's canvas, one at a time."""
    canvas = page.locator(".jupyter-matplotlib-figure canvas").last
    canvas.wait_for(timeout=90_000)
    canvas.scroll_into_view_if_needed()
    page.wait_for_timeout(1500)
    box = canvas.bounding_box()
    for fx, fy in where:
        page.mouse.click(box["x"] + fx * box["width"], box["y"] + fy * box["height"])
        page.wait_for_timeout(700)


def test_clicks_reach_the_picker(lab, launch_chromium, tmp_path):
    from playwright.sync_api import sync_playwright

    url, token = lab
    with sync_playwright() as p:
        browser = launch_chromium(p)
        try:
            page = _open_and_run(browser, url, token, "picker.ipynb")
            _click_figure(page, [(1 / 6, 0.5), (1 / 2, 0.5), (5 / 6, 0.5)])  # one per image
            _run_last_cell(page)
            out = page.locator(".jp-OutputArea-output pre", has_text="CLICKS:")
            out.wait_for(timeout=60_000)
            text = out.inner_text()
            page.screenshot(path=str(tmp_path / "picker.png"))
        finally:
            browser.close()
    data = json.loads(text.split("CLICKS:", 1)[1].strip())
    assert [len(c) for c in data["clicks"]] == [1, 1, 1]
    # the centre of the middle image, in its pixel coordinates (120 x 90)
    cx, cy = data["clicks"][1][0]
    assert 40 < cx < 80 and 25 < cy < 65
    # the three clicks made a seed: in the right image (the center's content moved 3 px
    # to the right, clicked at the same place of its axes, so within about 2 px of the
    # match) LSM found the true match
    refined = data["refined"]["0"]
    assert abs(data["clicks"][2][0][0] - (cx + 3.0)) < 2.5
    assert abs(refined[2][0] - (cx + 3.0)) < 0.05 and abs(refined[2][1] - cy) < 0.05


def test_clicks_place_joints(lab, launch_chromium, tmp_path):
    from playwright.sync_api import sync_playwright

    url, token = lab
    with sync_playwright() as p:
        browser = launch_chromium(p)
        try:
            page = _open_and_run(browser, url, token, "placer.ipynb")
            # the first joint in each image, then the second in the middle one, higher up
            _click_figure(page, [(1 / 6, 0.5), (1 / 2, 0.5), (5 / 6, 0.5), (1 / 2, 0.3)])
            _run_last_cell(page)
            out = page.locator(".jp-OutputArea-output pre", has_text="PLACED:")
            out.wait_for(timeout=60_000)
            text = out.inner_text()
            page.screenshot(path=str(tmp_path / "placer.png"))
        finally:
            browser.close()
    data = json.loads(text.split("PLACED:", 1)[1].strip())
    # the first joint in all three images, then the second (now current) in the middle one
    assert data["parts"] == ["pelvis", "thigh_l"] and data["current"] == "thigh_l"
    xy = np.array([[[np.nan if v is None else v for v in p] for p in cam] for cam in data["xy"]],
                  dtype=float)
    assert np.isfinite(xy[:, 0]).all()
    assert 40 < xy[1, 0, 0] < 80 and 25 < xy[1, 0, 1] < 65   # the centre of the 120 x 90 image
    assert np.isfinite(xy[1, 1]).all() and np.isnan(xy[0, 1]).all()
    assert xy[1, 1, 1] < xy[1, 0, 1] - 10                     # clicked higher up


def test_poser_slider_moves_the_model_and_its_view(lab, launch_chromium, tmp_path):
    """The slider's new angle reaches the kernel, and the skin it rebuilds reaches the plot in
    the page: plotly.js's own data, read from the plot element, not the kernel's FigureWidget."""
    from playwright.sync_api import sync_playwright

    url, token = lab
    with sync_playwright() as p:
        browser = launch_chromium(p)
        try:
            page = _open_and_run(browser, url, token, "poser.ipynb")
            page.locator(".js-plotly-plot").first.wait_for(timeout=90_000)
            page.wait_for_function(PLOTTED, timeout=60_000)  # the FigureWidget drew its 3-D view
            before = page.evaluate(PLOTTED_X)["x"]
            page.evaluate("(x) => { window.plottedBefore = x; }", before)
            readout = page.locator(".widget-readout").first
            readout.wait_for(timeout=30_000)
            readout.click()
            page.keyboard.press("Control+A")
            page.keyboard.type("75")
            page.keyboard.press("Enter")
            # the kernel rebuilds the skin and sends it to the view, which restyles its plot
            page.wait_for_function(PLOT_CHANGED, timeout=60_000)
            _run_last_cell(page)
            out = page.locator(".jp-OutputArea-output pre", has_text="POSER:")
            out.wait_for(timeout=60_000)
            text = out.inner_text()
            after = page.evaluate(PLOTTED_X)
            page.screenshot(path=str(tmp_path / "poser.png"))
        finally:
            browser.close()
    data = json.loads(text.split("POSER:", 1)[1].strip())
    assert abs(data["elbow_deg"] - 75.0) < 1e-6
    x, before = np.array(after["x"], dtype=np.float32), np.array(before, dtype=np.float32)
    assert len(before) == len(x) == data["n"]
    assert np.abs(x - before).max() > 0.05  # the forearm swung by more than 5 cm
    assert np.array_equal(x[::97], np.array(data["x_samples"], dtype=np.float32))
    assert abs(float(x.sum(dtype=np.float64)) - data["x_sum"]) < 1e-9
    if after["full"] is not None:  # what plotly.js computed its drawing from
        assert np.array_equal(np.array(after["full"], dtype=np.float32), x)
