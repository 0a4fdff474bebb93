"""Every python snippet of the README runs on its own, in a fresh namespace.

The snippets are run in their order against a copy of the small studio
dataset named ``my_recording`` (the name the README uses), each with only
what it imports itself: a snippet that needs an import from a previous one
fails here.
"""

import re
import shutil
from pathlib import Path

import pytest

README = Path(__file__).resolve().parent.parent / "README.md"
SNIPPET = re.compile(r"```python\n(.*?)```", re.S)


def snippets() -> list[tuple[int, str]]:
    """(line, code) of every python block of the README."""
    text = README.read_text()
    return [(text[:m.start()].count("\n") + 1, m.group(1)) for m in SNIPPET.finditer(text)]


def test_the_readme_has_snippets():
    found = snippets()
    assert len(found) >= 5
    assert any("run_calibration" in code for _, code in found)


@pytest.mark.slow
def test_every_snippet_runs_on_its_own(small_dataset, tmp_path, monkeypatch):
    shutil.copytree(small_dataset.root, tmp_path / "my_recording")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MOCAPLAB_PROGRESS", "0")
    for line, code in snippets():
        namespace = {"__name__": f"readme_line_{line}"}
        try:
            exec(compile(code, f"README.md, the snippet at line {line}", "exec"), namespace)
        except NameError as e:
            pytest.fail(f"the README snippet at line {line} is not self-contained: {e}")
    assert (tmp_path / "my_recording" / "rig.json").is_file()          # calibration ran
    assert (tmp_path / "my_recording" / "results" / "reports" / "fitting.json").is_file()
    assert (tmp_path / "bend.glb").stat().st_size > 1000               # the body model snippet


def test_a_snippet_missing_an_import_is_caught(tmp_path):
    """The check above can fail: a snippet using a name it does not import raises NameError."""
    with pytest.raises(NameError, match="Dataset"):
        exec(compile('report = Dataset("x")', "snippet", "exec"), {})
