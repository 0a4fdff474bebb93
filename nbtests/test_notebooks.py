"""Notebooks are committed clean, and the demo turns them into a report.

The notebooks themselves are executed cell by cell by nbval (``notebooks/``
is among pytest's test paths, in quick mode: the small studio preset).
"""

import json
from pathlib import Path

import nbformat
import pytest

from mocaplab.report import notebooks_dir, run_demo

NOTEBOOKS = sorted(notebooks_dir().glob("[0-9][0-9]_*.ipynb"))


def test_there_are_notebooks():
    assert [p.name for p in NOTEBOOKS][:1] == ["01_synthetic_data.ipynb"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_is_stripped_and_portable(path):
    nb = nbformat.read(path, as_version=4)
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, "strip outputs"
            assert "/work/" not in cell.source and "/tmp/" not in cell.source
    assert nb.metadata["kernelspec"]["name"] == "python3"
    # notebooks open their dataset with the one helper (MOCAPLAB_DATASET or a working copy of
    # the studio's), so demo and tests share them and none writes into the shared cache
    assert "ds = notebook_dataset()" in nb.cells[1].source


# demo_report: the session's one demo run (conftest.py)


@pytest.mark.slow
def test_demo_writes_a_report_with_figures(demo_report):
    index = demo_report.read_text()
    for nb in NOTEBOOKS:
        assert nb.stem + ".html" in index
        page = (demo_report.parent / (nb.stem + ".html")).read_text()
        assert "Traceback" not in page
    page = (demo_report.parent / "01_synthetic_data.html").read_text()
    # plotly figures are embedded with their library (offline), not only as mimetype data
    assert page.count('class="plotly-graph-div"') >= 2
    assert page.count("data:image/png;base64") >= 5  # the matplotlib figures
    stamps = json.loads((demo_report.parent / "stamps.json").read_text())
    assert all(s["error"] is None for s in stamps.values())


@pytest.mark.slow
def test_demo_rerun_skips_what_is_up_to_date(demo_report, capsys):
    run_demo(Path(demo_report).parent.parent, preset="small", timeout=600)
    assert "01_synthetic_data.ipynb: up to date" in capsys.readouterr().out
