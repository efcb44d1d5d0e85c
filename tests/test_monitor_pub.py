"""Remote monitoring (bridge/monitor_pub.py): what a simulated run publishes over a real zenoh
session on loopback (status, events, telemetry, the config queryable, the liveliness token),
that the loop thread never encodes or sends, and that a zenoh failure only stops the publisher.

Loopback only: the test's session listens on a free tcp/127.0.0.1 port, the bridge's monitoring
session connects to it, multicast scouting is off. Every wait has a timeout.
"""
import json
import math
import threading
import time

import numpy as np
import pytest

zenoh = pytest.importorskip("zenoh")

from bridge import workcell as W  # noqa: E402
from bridge.cycle import CycleRecord  # noqa: E402
from bridge.monitor_pub import MonitorPublisher, keys_for  # noqa: E402
from bridge.scenario_run import run_workcell  # noqa: E402
from test_fake_dvrk import _free_port  # noqa: E402


def _listener(port: int):
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    return zenoh.open(c)


def _workcell(port: int | None, duration: float = 2.0, **monitoring):
    mon = {"monitoring.enabled": True, "duration_s": duration, **{f"monitoring.{k}": v for k, v in monitoring.items()}}
    if port is not None:
        mon["monitoring.zenoh"] = {"connect": [f"tcp/127.0.0.1:{port}"]}
    return W.load(W.shipped("dvrk-priority"), mon)


class _Collector:
    """Subscribers on every monitoring key of any bridge, drained by a thread of the test."""

    def __init__(self, z):
        self.subs = {k: z.declare_subscriber(f"teleop_bridge/*/{k}", zenoh.handlers.RingChannel(10_000))
                     for k in ("status", "events", "telemetry")}
        self.got = {k: [] for k in self.subs}
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self):
        while not self._stop.is_set():
            for k, sub in self.subs.items():
                while (s := sub.try_recv()) is not None:
                    # strict JSON: NaN or Infinity in a payload fails here
                    self.got[k].append(json.loads(s.payload.to_bytes(), parse_constant=_no_constant))
            time.sleep(0.005)

    def stop(self):
        self._stop.set()
        self._t.join(5.0)
        self._run_once()

    def _run_once(self):
        for k, sub in self.subs.items():
            while (s := sub.try_recv()) is not None:
                self.got[k].append(json.loads(s.payload.to_bytes(), parse_constant=_no_constant))


def _no_constant(name):
    raise AssertionError(f"{name} in a JSON payload")


def _run_in_thread(wc, **kw):
    out = {}

    def target():
        try:
            out["res"] = run_workcell(wc, **kw)
        except BaseException as exc:  # pragma: no cover - reported by the test
            out["exc"] = exc
    th = threading.Thread(target=target, daemon=True)
    th.start()
    return th, out


def test_a_run_publishes_status_events_telemetry_config_and_a_liveliness_token():
    port = _free_port()
    z = _listener(port)
    try:
        col = _Collector(z)
        alive = z.liveliness().declare_subscriber("teleop_bridge/*/alive", zenoh.handlers.FifoChannel(100),
                                                  history=True)
        wc = _workcell(port, duration=3.0)
        th, out = _run_in_thread(wc)
        keys = keys_for("teleop_bridge/", "dvrk-priority")
        config = None
        t_end = time.monotonic() + 60.0
        while th.is_alive() and config is None and time.monotonic() < t_end:
            for r in z.get(keys["config"], timeout=2.0):
                config = json.loads(r.ok.payload.to_bytes())
            time.sleep(0.05)
        # a query with odd parameters and a binary payload is answered the same (never a crash)
        odd = []
        if th.is_alive():
            odd = [json.loads(r.ok.payload.to_bytes()) for r in
                   z.get(keys["config"] + "?x=;;;&&y", payload=b"\xff\x00", timeout=2.0) if r.ok is not None]
        th.join(120.0)
        assert not th.is_alive(), "the run did not end"
        col.stop()
        assert "exc" not in out, out.get("exc")
        res = out["res"]
        # the config queryable answers the effective workcell (the overrides included)
        assert config == json.loads(json.dumps(wc.model_dump(mode="json")))
        assert config["monitoring"]["enabled"] is True and config["duration_s"] == 3.0
        assert odd in ([], [config])
        # liveliness: the token came, then went when the run ended
        samples = []
        t_end = time.monotonic() + 10.0
        while time.monotonic() < t_end and not any(s.kind == zenoh.SampleKind.DELETE for s in samples):
            s = alive.try_recv()
            if s is None:
                time.sleep(0.01)
            else:
                samples.append(s)
        kinds = [(str(s.key_expr), s.kind) for s in samples]
        assert (keys["alive"], zenoh.SampleKind.PUT) in kinds
        assert kinds[-1] == (keys["alive"], zenoh.SampleKind.DELETE)

        b = res.bridge
        # events: each as it happened, the same as the bridge's log (the last, shutdown, included)
        evs = col.got["events"]
        assert evs and evs[-1]["code"] == "shutdown"
        logged = {(e.cycle, e.code.value, e.message) for e in b.events}
        assert all((e["cycle"], e["code"], e["message"]) in logged for e in evs)
        assert {"following"} <= {e["code"] for e in evs}
        # telemetry: downsampled to telemetry_hz of loop time (every 20th cycle at 1 kHz, 50 Hz)
        tel = col.got["telemetry"]
        assert len(tel) >= 20
        cycles = [m["cycle"] for m in tel]
        steps = np.diff(cycles)
        assert (steps % 20 == 0).all() and (steps > 0).all()
        rec = b.recorder
        kins = [k.clone() for k in b.kins]
        checked = 0
        for m in tel:
            i = m["cycle"]            # the recorder keeps every cycle: row i is cycle i
            if i >= rec.n or rec.q_meas[i].size == 0 or not np.isfinite(rec.q_meas[i]).all():
                continue
            for r, k in enumerate(kins):
                s = b.qp.cols[r]
                rob = m["robots"][k.name]
                np.testing.assert_allclose(rob["t_d"], rec.t_d[i, r], atol=1e-12)
                np.testing.assert_allclose(rob["q_meas"], rec.q_meas[i][s], atol=1e-12)
                k.update(rec.q_meas[i][s])     # measured pose: forward kinematics of the encoders
                np.testing.assert_allclose(rob["t_meas"], k.t, atol=1e-12)
            for p, pr in enumerate(b.pairs):
                np.testing.assert_allclose(m["pairs"][pr.name]["force_N"], rec.force[i, p], atol=1e-12)
            checked += 1
        assert checked >= 10
        names = {c["name"] for c in tel[-1]["constraints"]}
        assert {"shaft_shaft", "board"} <= names
        for c in tel[-1]["constraints"]:
            assert c["margin"] == pytest.approx(c["d"] - c["d_safe"] if c["zone"] == "restricted"
                                                else c["d_safe"] - c["d"])
        # status: a few Hz, state per pair, loop statistics, devices, QP
        st = col.got["status"]
        assert len(st) >= 2
        last = st[-1]
        assert set(last["pairs"]) == {pr.name for pr in b.pairs}
        assert {d["name"] for d in last["devices"]} == {"left", "right", "MTML", "MTMR"}
        assert last["loop"]["cycles"] > 0 and last["loop"]["lateness_us"] is not None
        assert any(s["state"] == "FOLLOWING" for s in st)
        assert res.summary["monitoring"]["error"] is None
    finally:
        z.close()


class _FakePub:
    def __init__(self, owner, key):
        self.owner, self.key = owner, key

    def put(self, payload):
        self.owner.puts.append((threading.current_thread().name, self.key, payload))
        if self.owner.fail_after is not None and len(self.owner.puts) > self.owner.fail_after:
            raise RuntimeError("zenoh: session closed (injected)")

    def undeclare(self):
        pass


class _FakeSession:
    """Stands in for a zenoh session: records who puts what; can fail after some puts."""

    def __init__(self, fail_after=None):
        self.puts = []
        self.fail_after = fail_after
        self.closed = False

    def declare_publisher(self, key):
        return _FakePub(self, key)

    def declare_queryable(self, key, handler):
        return type("Q", (), {"try_recv": staticmethod(lambda: None), "undeclare": staticmethod(lambda: None)})()

    def liveliness(self):
        return type("L", (), {"declare_token": staticmethod(lambda key: _FakePub(self, key))})()

    def close(self):
        self.closed = True


def test_the_loop_thread_never_sends_and_kinematics_are_cloned():
    """Every put is made by the publisher thread; the loop's kinematics are not the publisher's."""
    fake = _FakeSession()
    res = run_workcell(_workcell(None, duration=1.0, zenoh={"listen": ["tcp/127.0.0.1:9"]}),
                       monitor_session=lambda: fake)
    assert fake.puts, "nothing was published"
    threads = {t for t, _, _ in fake.puts}
    assert threads == {"monitor publisher"}, threads
    kinds = {k.rsplit("/", 1)[1] for _, k, _ in fake.puts}
    assert {"status", "events", "telemetry"} <= kinds
    assert fake.closed
    assert res.summary["monitoring"]["telemetry_sent"] > 0
    pub = MonitorPublisher(res.bridge, None, None, "x", None)
    assert all(pk is not bk and pk.data is not bk.data for pk, bk in zip(pub.kins, res.bridge.kins))


def test_a_zenoh_failure_stops_the_publisher_with_an_event_and_the_run_goes_on():
    base = run_workcell(_workcell(None, duration=1.5, zenoh={"listen": ["tcp/127.0.0.1:9"]}),
                        monitor_session=lambda: _FakeSession())
    # zenoh fails mid-run: the 5th put raises
    res = run_workcell(_workcell(None, duration=1.5, zenoh={"listen": ["tcp/127.0.0.1:9"]}),
                       monitor_session=lambda: _FakeSession(fail_after=5))
    codes = [e.code.value for e in res.bridge.events]
    assert "monitor_error" in codes
    ev = next(e for e in res.bridge.events if e.code.value == "monitor_error")
    assert ev.level.value == "warning" and "injected" in ev.message and "teleoperation continues" in ev.message
    assert res.summary["monitoring"]["running"] is False
    assert res.summary["cycles"] == base.summary["cycles"]
    assert res.summary["final_state"] == base.summary["final_state"] != "FAULT"
    # zenoh cannot even be opened: the run goes on without monitoring
    def refuse():
        raise RuntimeError("Unable to connect to any of [tcp/127.0.0.1:9] (injected)")
    res = run_workcell(_workcell(None, duration=1.0, zenoh={"connect": ["tcp/127.0.0.1:9"]}),
                       monitor_session=refuse)
    ev = [e for e in res.bridge.events if e.code.value == "monitor_error"]
    assert len(ev) == 1 and "not started" in ev[0].message
    assert res.summary["final_state"] != "FAULT" and res.summary["cycles"] > 900


def test_a_real_session_that_cannot_connect_is_an_event_not_a_crash():
    """Client mode towards a port where nothing listens: zenoh.open fails; the run goes on."""
    port = _free_port()
    wc = _workcell(None, duration=0.5, zenoh={"mode": "client", "connect": [f"tcp/127.0.0.1:{port}"]})
    t0 = time.monotonic()
    res = run_workcell(wc)
    assert time.monotonic() - t0 < 60.0
    ev = [e for e in res.bridge.events if e.code.value == "monitor_error"]
    assert len(ev) == 1, [e.as_dict() for e in res.bridge.events]
    assert res.summary["cycles"] == 500


def test_non_finite_values_become_null_and_the_payload_is_strict_json():
    import bridge.monitor_pub as MP

    res = run_workcell(_workcell(None, duration=0.2, zenoh={"listen": ["tcp/127.0.0.1:9"]}),
                       monitor_session=lambda: _FakeSession())
    b = res.bridge
    pub = MonitorPublisher(b, None, None, "x", None, open_session=lambda: _FakeSession())
    rec = CycleRecord(*pub.tap.shape)
    rec.copy_from(b.record)
    rec.q_meas[:] = np.nan
    rec.t_d[0, 1] = math.inf
    rec.dist[:] = np.nan
    rec.force[0] = [np.nan, 1.0, 2.0]
    msg = pub.telemetry_of(rec)
    back = json.loads(MP.encode(msg), parse_constant=_no_constant)    # strict: NaN/Infinity fail
    left = back["robots"][b.kins[0].name]
    assert left["t_meas"] is None and left["r_meas"] is None and left["q_meas"] == [None] * len(left["q_meas"])
    assert left["t_d"][1] is None and left["t_d"][0] is not None
    assert all(c["d"] is None and c["margin"] is None for c in back["constraints"])
    assert back["pairs"][b.pairs[0].name]["force_N"] == [None, 1.0, 2.0]
    assert back["pairs"][b.pairs[0].name]["force_norm_N"] is None
    # and the status of the same record
    pub.status_reader.record.copy_from(rec)
    json.loads(MP.encode(pub.status()), parse_constant=_no_constant)


def test_monitoring_needs_a_session_and_a_one_segment_name():
    with pytest.raises(W.ConfigError, match=r"monitoring\.zenoh"):
        W.load(W.shipped("dvrk-priority"), {"monitoring.enabled": True})
    with pytest.raises(W.ConfigError, match=r"name.*no '/'"):
        W.load(W.shipped("dvrk-priority"), {"monitoring.enabled": True, "name": "lab/a",
                                            "monitoring.zenoh": {"listen": ["tcp/127.0.0.1:9"]}})
    with pytest.raises(W.ConfigError, match=r"monitoring\.telemetry_hz"):
        W.load(W.shipped("dvrk-priority"), {"monitoring.telemetry_hz": 0.0})


class _Clock:
    simulated = False

    def __init__(self, t):
        self.t = t

    def now(self):
        return self.t


def test_each_piece_of_work_waits_for_the_loops_idle_part_of_the_period(monkeypatch):
    """The publisher starts a piece of work only after the loop's usual step and not within
    GUARD_S of its next deadline (the GIL is free then); it sleeps until that window otherwise."""
    import bridge.monitor_pub as MP

    res = run_workcell(_workcell(None, duration=0.05, zenoh={"listen": ["tcp/127.0.0.1:9"]}),
                       monitor_session=lambda: _FakeSession())
    clock = _Clock(10.0)
    sched = type("S", (), {"t0": 10.0, "period_s": 0.001})()
    runner = type("R", (), {"clock": clock, "scheduler": sched})()
    pub = MonitorPublisher(res.bridge, runner, None, "x", None)
    pub._busy_s = 0.0004
    slept = []

    def fake_sleep(dt):
        slept.append(dt)
        clock.t += dt
    monkeypatch.setattr(MP.time, "sleep", fake_sleep)
    clock.t = 10.0 + 5 * 0.001 + 0.0001          # 0.1 ms into a period: the loop is working
    pub._idle()
    assert slept == [pytest.approx(0.0003)]
    slept.clear()
    clock.t = 10.0 + 7 * 0.001 + 0.0009          # 0.1 ms before the next deadline: too close
    pub._idle()
    assert slept == [pytest.approx(0.0005)]
    slept.clear()
    clock.t = 10.0 + 9 * 0.001 + 0.0006          # in the window: no wait
    pub._idle()
    assert slept == []
    pub._busy_s = 0.0009                          # no window worth waiting for: go at once
    clock.t = 10.0 + 0.0001
    pub._idle()
    assert slept == []
    pub.align_to_loop = False
    clock.t = 10.0 + 0.0001
    pub._idle()
    assert slept == []


def test_bench_loop_runs_with_and_without_telemetry_in_one_session():
    from bridge import bench

    out = bench.loop(seconds=0.5, telemetry=True, modes=("default",))
    assert set(out) >= {"default", "default+telemetry"}
    assert "p99_lateness_increase_us" in out["default+telemetry"]
    assert out["default+telemetry"]["publisher"]["telemetry_sent"] > 0
    assert out["default"]["cycles"] > 100 and "publisher" not in out["default"]


def test_the_publisher_thread_exists_before_the_real_time_settings_are_applied(monkeypatch):
    """A thread inherits its creator's scheduling policy and CPU: the publisher must be started
    before ``Runner.run`` applies the loop's real-time settings."""
    import bridge.runtime as RT

    seen = []
    real_apply = RT.apply_realtime

    def spy(settings, log):
        seen.append({t.name for t in threading.enumerate()})
        return real_apply(settings, log)
    monkeypatch.setattr(RT, "apply_realtime", spy)
    run_workcell(_workcell(None, duration=0.2, zenoh={"listen": ["tcp/127.0.0.1:9"]}),
                 monitor_session=lambda: _FakeSession())
    assert seen and "monitor publisher" in seen[0]
