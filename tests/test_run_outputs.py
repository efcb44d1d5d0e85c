"""Review: run_workcell with monitoring and recording together: start-up failures leave no thread."""
import threading

import pytest

from bridge import scenario_run as SR
from bridge import workcell as W
from bridge.recording import RecordOptions


def _mcap_threads():
    return [t for t in threading.enumerate() if t.name == "mcap recorder" and t.is_alive()]


def _wc():
    return W.load(W.shipped("dvrk-priority"), {"duration_s": 0.3, "monitoring.enabled": True,
                                               "monitoring.zenoh": {"connect": ["tcp/127.0.0.1:9"]}})


def test_monitoring_that_raises_at_start_closes_the_recorder(tmp_path, monkeypatch):
    before = len(_mcap_threads())

    def boom(*a, **k):
        raise RuntimeError("monitoring could not start")
    monkeypatch.setattr(SR, "start_monitoring", boom)
    with pytest.raises(RuntimeError):
        SR.run_workcell(_wc(), record=RecordOptions(path=tmp_path / "r.mcap"))
    assert len(_mcap_threads()) == before


def test_a_monitoring_session_that_cannot_open_still_records_and_closes(tmp_path):
    from bridge.recording import read

    def no_session(cfg):
        raise OSError("no route")
    before = len(_mcap_threads())
    res = SR.run_workcell(_wc(), record=RecordOptions(path=tmp_path / "r.mcap"), monitor_session=no_session)
    assert len(_mcap_threads()) == before
    assert res.summary["monitoring"] and res.summary["recording"]["error"] is None
    got = [e["code"] for e in read(tmp_path / "r.mcap").events]
    assert "monitor_error" in got and got[-1] == "shutdown", got
