"""Running notebooks for the report: waits that cannot hang, errors that name the cell."""

import asyncio
import os
import time
from queue import Empty

import nbformat
import pytest

from mocaplab import report
from mocaplab.report import poll_in_slices, run_notebook


def test_a_reply_missed_by_one_poll_is_seen_at_the_next_slice(monkeypatch):
    monkeypatch.setattr(report, "POLL_SLICE_S", 0.05)
    calls = []

    async def get_msg(timeout=None):
        # the first poll misses the message (as a lost wake-up does) and waits out its timeout
        calls.append(timeout)
        if len(calls) == 1:
            await asyncio.sleep(timeout)
            raise Empty
        return {"msg": "reply"}

    t0 = time.monotonic()
    msg = asyncio.run(poll_in_slices(get_msg)(timeout=600))
    assert msg == {"msg": "reply"} and time.monotonic() - t0 < 1.0
    assert calls == [0.05, 0.05]


def test_sliced_polls_still_time_out(monkeypatch):
    monkeypatch.setattr(report, "POLL_SLICE_S", 0.05)

    async def never(timeout=None):
        await asyncio.sleep(timeout)
        raise Empty

    t0 = time.monotonic()
    with pytest.raises(Empty):
        asyncio.run(poll_in_slices(never)(timeout=0.3))
    assert 0.25 < time.monotonic() - t0 < 1.5


def notebook(path, *sources):
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(s) for s in sources])
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nbformat.write(nb, path)
    return path


@pytest.mark.slow
def test_a_cell_that_runs_too_long_fails_and_is_named(tmp_path):
    nb = notebook(tmp_path / "slow.ipynb", "x = 1", "import time\ntime.sleep(30)", "y = 2")
    r = run_notebook(nb, tmp_path / "out", {}, timeout=3)
    assert r["error"] == "slow.ipynb, cell 2 of 3 (import time): did not finish within 3 s"
    assert (tmp_path / "out" / "slow.html").is_file()


@pytest.mark.slow
def test_a_failing_cell_is_named(tmp_path):
    nb = notebook(tmp_path / "bad.ipynb", "x = 1", "raise RuntimeError('broken')")
    r = run_notebook(nb, tmp_path / "out", {}, timeout=60)
    assert r["error"] == "bad.ipynb, cell 2 of 2 (raise RuntimeError('broken')): RuntimeError: broken"


@pytest.mark.slow
def test_notebooks_in_two_threads_see_their_own_environment_and_leave_ours(tmp_path, monkeypatch):
    from concurrent.futures import ThreadPoolExecutor

    monkeypatch.delenv("MOCAPLAB_TEST_LANE", raising=False)
    runs = []
    for lane in ("a", "b"):
        runs.append((notebook(tmp_path / f"{lane}.ipynb",
                              "import os, time\ntime.sleep(1)\nlane = os.environ['MOCAPLAB_TEST_LANE']",
                              f"assert lane == {lane!r}, lane"), lane))
    with ThreadPoolExecutor(2) as pool:
        out = list(pool.map(lambda r: run_notebook(r[0], tmp_path / "out",
                                                   {"MOCAPLAB_TEST_LANE": r[1]}, timeout=60,
                                                   html=r[1] == "a"), runs))
    assert [r["error"] for r in out] == [None, None]
    assert "MOCAPLAB_TEST_LANE" not in os.environ
    assert (tmp_path / "out" / "a.html").is_file() and not (tmp_path / "out" / "b.html").is_file()
    assert report.write_html(tmp_path / "out" / "b.ipynb").is_file()
