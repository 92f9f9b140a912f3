"""Work done in a forked child (tandem.report.alongside).

Whatever the child does, the work is done once it is waited for, and nothing runs on after the
``with`` block is left.
"""

from __future__ import annotations

import os
import sys
import time

import pytest

from tandem.report.alongside import Alongside


@pytest.fixture
def can_fork(monkeypatch):
    """As on the 2-core machine with no other Python thread (another test's may be ending)."""
    if not hasattr(os, "fork"):
        pytest.skip("this platform cannot fork")
    monkeypatch.setattr("tandem.sim.pool.start_method", lambda: "fork")
    monkeypatch.setattr("tandem.sim.pool.available_cores", lambda: 2)


def _writer(path, *, child_sleep_s=0.0, child_fails=False):
    parent = os.getpid()

    def work():
        if os.getpid() != parent:
            if child_fails:
                raise RuntimeError("the child's failure")
            time.sleep(child_sleep_s)
        path.write_text(str(os.getpid()))

    return parent, work


def test_the_work_is_done_in_a_child_and_waited_for(tmp_path, can_fork):
    parent, work = _writer(tmp_path / "out")
    with Alongside(work) as job:
        assert job.forked
        job.wait()
    assert int((tmp_path / "out").read_text()) != parent


def test_a_failing_or_hung_child_leaves_the_work_to_this_process(tmp_path, can_fork, capfd):
    parent, work = _writer(tmp_path / "failed", child_fails=True)
    with Alongside(work) as job:
        job.wait()
    assert int((tmp_path / "failed").read_text()) == parent
    assert "the child's failure" not in "".join(capfd.readouterr())

    parent, work = _writer(tmp_path / "hung", child_sleep_s=30.0)
    t0 = time.monotonic()
    with Alongside(work, timeout_s=0.5) as job:
        job.wait()
        child = job._child
    assert time.monotonic() - t0 < 10.0
    assert int((tmp_path / "hung").read_text()) == parent
    assert not child.is_alive()


def test_leaving_the_block_on_an_error_stops_the_child(tmp_path, can_fork):
    _, work = _writer(tmp_path / "late", child_sleep_s=1.0)
    job = Alongside(work)
    child = job._child

    def fails_inside_the_block() -> None:
        with job:
            raise ValueError("the parent's error")

    with pytest.raises(ValueError, match="the parent's error"):
        fails_inside_the_block()
    assert child is not None and not child.is_alive()
    time.sleep(1.5)
    assert not (tmp_path / "late").exists()  # the child wrote nothing after the error


def test_no_fork_without_two_cores_or_a_fork_slot_or_with_a_closed_stdout(
    tmp_path, can_fork, monkeypatch
):
    parent, work = _writer(tmp_path / "here")
    monkeypatch.setattr(sys, "stdout", None)  # as when the command's output is closed
    with Alongside(work) as job:
        assert job.forked
        job.wait()
    monkeypatch.undo()

    monkeypatch.setattr("tandem.sim.pool.available_cores", lambda: 1)
    with Alongside(work) as job:
        assert not job.forked
        job.wait()
    assert int((tmp_path / "here").read_text()) == parent

    def no_slot(self):
        raise OSError(11, "Resource temporarily unavailable")

    monkeypatch.setattr("tandem.sim.pool.available_cores", lambda: 2)
    monkeypatch.setattr("tandem.sim.pool.start_method", lambda: "fork")
    monkeypatch.setattr("multiprocessing.process.BaseProcess.start", no_slot)
    (tmp_path / "here").unlink()
    with Alongside(work) as job:
        assert not job.forked
        job.wait()
    assert int((tmp_path / "here").read_text()) == parent
