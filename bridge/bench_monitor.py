"""``teleop-bridge bench gil``: what the monitoring publisher's work does to a 1 kHz thread that
sleeps to absolute deadlines (as the loop does), under the GIL.

A worker thread runs one operation back to back while the main thread wakes every 1 ms on
``RealClock.sleep_until`` and records how late it woke. An operation that releases the GIL
while it works (a blocking call wrapped in ``Py_BEGIN_ALLOW_THREADS``) lets the sleeper in at
once; one that holds it (``json.dumps``, pinocchio, Python bytecode) makes the sleeper wait
until it ends or until the switch interval (``sys.setswitchinterval``, 5 ms by default) forces
a hand-over. Figures are printed (JSON), not asserted: they depend on the machine and its load.
"""
from __future__ import annotations

import json
import sys
import threading
import time

import numpy as np

__all__ = ["gil"]


def _sleeper(seconds: float, period_s: float = 0.001) -> np.ndarray:
    from .clock import RealClock

    clock = RealClock()
    n = int(seconds / period_s)
    late = np.empty(n)
    t0 = clock.now() + period_s
    for k in range(n):
        d = t0 + k * period_s
        clock.sleep_until(d)
        late[k] = clock.now() - d
    return late * 1e6


def _worker(op, stop: threading.Event, counts: list) -> None:
    n = 0
    t = time.perf_counter()
    while not stop.is_set():
        op()
        n += 1
    counts.append((n, time.perf_counter() - t))


def gil(seconds: float = 3.0, switch_interval: float | None = None) -> dict:
    """Sleeper lateness (us: median, p99, max) with each operation running in a worker thread,
    and the operation's own cost per call (us)."""
    import socket

    import zenoh

    from drivers.crtk_zenoh.settings import ZenohSection

    from .bench import _mock_infant_bridge
    from .clock import RealClock
    from .monitor_pub import MonitorPublisher, encode

    old = sys.getswitchinterval()
    if switch_interval is not None:
        sys.setswitchinterval(switch_interval)
    with socket.socket() as so:
        so.bind(("127.0.0.1", 0))
        port = so.getsockname()[1]
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    sink = zenoh.open(cfg)
    sub = sink.declare_subscriber("teleop_bridge/**", zenoh.handlers.RingChannel(1))
    bridge = _mock_infant_bridge(RealClock(), 0.001)
    bridge.startup()
    for k in range(5):
        bridge.step(k, bridge.slaves[0].clock.now() if hasattr(bridge.slaves[0], "clock") else 0.0)
    pub = MonitorPublisher(bridge, None, None, "bench", ZenohSection(connect=[f"tcp/127.0.0.1:{port}"]))
    z = pub._open()
    zpub = z.declare_publisher("teleop_bridge/bench/telemetry")
    rec = bridge.record
    msg = pub.telemetry_of(rec)
    text = encode(msg)
    as_lists = json.loads(text)
    time.sleep(0.5)   # the subscriber's declaration reaches the publisher session

    def busy():
        x = 0
        for i in range(1000):
            x += i

    ops = {
        "idle (no worker)": None,
        "python bytecode (a loop of additions)": busy,
        "json.dumps(telemetry payload as lists)": lambda: json.dumps(as_lists, separators=(",", ":")),
        "orjson encode(telemetry payload) (the publisher's)": lambda: encode(msg),
        "telemetry_of(record) (FK on cloned kinematics + dict)": lambda: pub.telemetry_of(rec),
        "zenoh publisher.put(telemetry JSON)": lambda: zpub.put(text),
        "time.sleep(0) (releases the GIL)": lambda: time.sleep(0),
    }
    out = {"switch_interval_s": sys.getswitchinterval(), "seconds_per_case": seconds,
           "telemetry_payload_bytes": len(text), "cases": {}}
    try:
        for name, op in ops.items():
            stop, counts = threading.Event(), []
            th = None
            if op is not None:
                th = threading.Thread(target=_worker, args=(op, stop, counts), daemon=True)
                th.start()
                time.sleep(0.05)
            late = _sleeper(seconds)
            stop.set()
            if th is not None:
                th.join(10.0)
            case = {"sleeper_lateness_us": {"median": round(float(np.median(late)), 1),
                                            "p99": round(float(np.percentile(late, 99)), 1),
                                            "max": round(float(late.max()), 1)}}
            if counts:
                n, dt = counts[0]
                case["op_us_per_call"] = round(dt / max(n, 1) * 1e6, 2)
            out["cases"][name] = case
    finally:
        sys.setswitchinterval(old)
        zpub.undeclare()
        z.close()
        sub.undeclare()
        sink.close()
    return out
