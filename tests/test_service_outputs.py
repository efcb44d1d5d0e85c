"""Review: serve with recording (and monitoring) when the start fails, and a recording that
cannot be opened."""
import threading

import pytest

from bridge import workcell as W
from bridge.events import Code
from bridge.service import Service
from test_service import StopAfter, _service_workcell


def _threads():
    return {t.name for t in threading.enumerate() if t.is_alive()}


def _recording_service(tmp_path):
    """A built service of the test workcell with recording on: (service, its output folder, recorder)."""
    wc = W.load(_service_workcell(tmp_path), {"realtime": True, "recording.enabled": True})
    out = tmp_path / "s"
    out.mkdir()
    svc = Service(wc, out, None, None, None, StopAfter())
    svc.build()
    return svc, out, svc.recorder


def test_a_device_that_does_not_start_exits_4_with_the_recording_closed(tmp_path):
    from bridge.recording import read

    svc, out, rec = _recording_service(tmp_path)
    assert rec is not None and rec._thread.is_alive()

    def broken():
        raise OSError("no such device")
    svc.bridge.pairs[0].master.on_activate = broken
    assert svc.run() == 4
    assert svc.recorder is None and not rec._thread.is_alive()
    got = [e["code"] for e in read(out / "recording.mcap").events]
    assert got[-1] == "shutdown" and "device_start" in got


def test_monitoring_that_fails_to_start_closes_the_recorder(tmp_path, monkeypatch):
    import bridge.monitor_pub as MP

    def boom(*a, **k):
        raise RuntimeError("zenoh refused")
    monkeypatch.setattr(MP, "start_monitoring", boom)
    svc, out, rec = _recording_service(tmp_path)
    with pytest.raises(RuntimeError):
        svc.run()
    assert svc.recorder is None and not rec._thread.is_alive()


def test_a_recording_that_cannot_be_opened_leaves_no_tap_on_the_bridge(tmp_path):
    """The loop copies each cycle into every tap: a tap of a recorder that never started is
    copied into for the whole life of the service, read by no one."""
    taken = tmp_path / "rec.mcap"
    taken.mkdir()          # the folder can be made, the file cannot be opened: a folder of that name
    wc = W.load(_service_workcell(tmp_path), {"realtime": True, "recording.enabled": True,
                                              "recording.path": str(taken)})
    out = tmp_path / "s"
    out.mkdir()
    svc = Service(wc, out, None, None, None, StopAfter())
    svc.build()
    assert svc.recorder is None
    assert any(e.code is Code.RECORDER_ERROR for e in svc.bridge.events)
    assert svc.bridge.taps == []
    svc.close()
