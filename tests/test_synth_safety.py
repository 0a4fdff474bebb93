"""``synthesize`` and ``mocaplab synth`` never lose a user's files or an old dataset."""

import json
import subprocess
import sys

import pytest

import data_synth.studio as studio
from data_synth import preset, synthesize
from mocaplab.cli import main
from mocaplab.errors import DatasetError


def tiny(seed=0):
    return preset("small", seed=seed).with_overrides({"motion": {"frames": 1}, "bar": {"positions": 60}})


def tree(folder):
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


def leftovers(parent):
    return sorted(p.name for p in parent.iterdir() if ".partial-" in p.name or ".old-" in p.name)


def test_a_folder_that_is_not_a_dataset_is_refused_and_left_alone(tmp_path, capsys):
    mine = tmp_path / "thesis"
    mine.mkdir()
    (mine / "chapter1.tex").write_text("precious")
    for overwrite in (False, True):
        with pytest.raises(DatasetError, match="not a mocaplab synthetic dataset"):
            synthesize(mine, tiny(), progress=False, overwrite=overwrite)
    assert main(["synth", str(mine), "--preset", "small", "--quiet", "--overwrite"]) == 2
    assert "refusing" in capsys.readouterr().err
    assert (mine / "chapter1.tex").read_text() == "precious" and tree(mine) == ["chapter1.tex"]
    assert leftovers(tmp_path) == []
    afile = tmp_path / "notes.txt"
    afile.write_text("x")
    with pytest.raises(DatasetError, match="not a folder"):
        synthesize(afile, tiny(), progress=False, overwrite=True)
    assert afile.read_text() == "x"


def test_overwrite_keeps_the_old_dataset_until_the_new_one_is_complete(tmp_path, monkeypatch):
    target = tmp_path / "ds"
    synthesize(target, tiny(0), progress=False)
    before = tree(target)
    meta = (target / "dataset.json").read_text()
    with pytest.raises(DatasetError, match="--overwrite"):
        synthesize(target, tiny(1), progress=False)

    def killed(*args, **kwargs):
        raise KeyboardInterrupt  # the run is stopped half-way through the bar sequence

    monkeypatch.setattr(studio.barmod, "render_bar_image", killed)
    with pytest.raises(KeyboardInterrupt):
        synthesize(target, tiny(1), progress=False, overwrite=True)
    assert tree(target) == before and (target / "dataset.json").read_text() == meta
    assert leftovers(tmp_path) == []
    monkeypatch.undo()
    synthesize(target, tiny(1), progress=False, overwrite=True)
    assert "seed 1" in json.loads((target / "dataset.json").read_text())["source"]
    assert leftovers(tmp_path) == []


def test_other_partial_folders_are_left_alone_and_dead_runs_cleaned(tmp_path):
    target = tmp_path / "ds"
    theirs = [tmp_path / "ds.partial", tmp_path / "ds.partial-by-hand"]
    for p in theirs:
        p.mkdir()
        (p / "keep.txt").write_text("not ours")
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    stale = tmp_path / "ds.partial-stale"
    stale.mkdir()
    (stale / ".mocaplab-synth-partial").write_text(dead.stdout)
    live = tmp_path / "ds.partial-live"
    live.mkdir()
    (live / ".mocaplab-synth-partial").write_text(f"{__import__('os').getpid()}\n")
    synthesize(target, tiny(), progress=False)
    assert all((p / "keep.txt").read_text() == "not ours" for p in theirs)
    assert not stale.exists() and live.exists()
    assert (target / "dataset.json").is_file()


def test_an_empty_folder_is_used(tmp_path):
    target = tmp_path / "empty"
    target.mkdir()
    ds = synthesize(target, tiny(), progress=False)
    assert ds.load_meta().frame_count == 1 and leftovers(tmp_path) == []
