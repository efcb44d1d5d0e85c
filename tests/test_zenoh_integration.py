"""The bridge and the fake dVRK (`teleop-bridge sim-dvrk`) as two processes on loopback, through the
crtk_zenoh driver: the dvrk-priority scenario end to end, faults through the wire, a stream too
slow for the watchdog.

Timing on these shared 2-core VMs: the bridge, the fake (a 1 kHz loop of servo models) and the
test compete for two cores, and the fake overran in 40-50 % of its cycles in trials. So these runs
use a 5 ms bridge period, watchdog timeouts of 50 ms (the schema's cap) and a 100 ms servo_jp
heartbeat in the fake (the dVRK's is 30 ms; `--heartbeat-ms`), and the tolerances are looser than
in simulated time (stated at each assertion)."""
import json
import re
import os
import pathlib
import subprocess
import sys
import time

import numpy as np
import pytest

zenoh = pytest.importorskip("zenoh")

from bridge.teleop import TeleopState  # noqa: E402
from conftest import RealClockLoop, shipped_variant  # noqa: E402
from test_fake_dvrk import Fake, _free_port  # noqa: E402

REPO = pathlib.Path(__file__).resolve().parent.parent
LOOSE = {"period_s = 0.001                # 1 kHz": "period_s = 0.005",
         "master_timeout_s = 0.003": "master_timeout_s = 0.05",
         "slave_timeout_s = 0.003": "slave_timeout_s = 0.05",
         "overrun_fault_count = 10": "overrun_fault_count = 100",
         "hold_s = 5.0": "hold_s = 3.0"}
HEARTBEAT = ("--heartbeat-ms", "100", "--script-start", "enable")


# The real clock without SCHED_FIFO: a FIFO bridge pinned to a CPU starved the fake's threads on
# that CPU in trials (its servo_jp heartbeat tripped while the bridge was sending).
PLAIN_REAL_CLOCK = "\n[loop.realtime]\nfreeze_gc = true\n"


def _workcell(tmp_path, port, extra=None) -> pathlib.Path:
    return shipped_variant(tmp_path, "dvrk-zenoh", {**LOOSE, 'connect = ["tcp/127.0.0.1:7447"]':
                                                    f'connect = ["tcp/127.0.0.1:{port}"]', **(extra or {})},
                           append=PLAIN_REAL_CLOCK)


def _fake(tmp_path, cfg, port, *extra) -> Fake:
    return Fake(tmp_path, *extra, cfg=cfg, port=port)


def _bridge_run(tmp_path, cfg, duration) -> tuple[int, dict, str]:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])]))
    summary = tmp_path / "summary.json"
    p = subprocess.run([sys.executable, "-m", "bridge.cli", "run", "--config", str(cfg), "--duration", str(duration),
                        "--quiet", "--out", str(tmp_path / "out"), "--summary", str(summary)],
                       capture_output=True, text=True, timeout=duration + 120, cwd=tmp_path, env=env)
    return p.returncode, json.loads(summary.read_text()) if summary.exists() else {}, p.stderr


@pytest.mark.parametrize("beta", [0.5, 0.2])
def test_dvrk_priority_end_to_end_through_zenoh(tmp_path, beta):
    """sim-dvrk and `teleop-bridge run` as two processes on the real clock: the bridge follows to
    the end, the left shaft pushes on the right one, the tracking error splits by beta and the
    fixtures hold. Tolerances: the split within 0.15 as in simulated time; the fixtures within
    0.1 mm of d_safe from the encoders (0.05 mm in simulated time), for the transport delay and the
    fake's overruns on a loaded VM. Measured here: split 0.501 (beta 0.5) and 0.789 (beta 0.2),
    shaft-shaft 8.98 mm, board 2.003 mm."""
    port = _free_port()
    cfg = _workcell(tmp_path, port, {"beta = 0.5 ": f"beta = {beta} "})
    fake = _fake(tmp_path, cfg, port, *HEARTBEAT, "--duration", "60")
    try:
        rc, s, err = _bridge_run(tmp_path, cfg, 17.0)
    finally:
        fake.close()
    assert rc == 0, err
    assert s["final_state"] == "FOLLOWING" and not [f for f in s["faults"] if f["level"] == "fault"], s["faults"]
    left = s["robots"]["left"]["tracking_error_mm"]["final"]
    right = s["robots"]["right"]["tracking_error_mm"]["final"]
    assert left + right > 5.0                              # the push needed added tracking error
    assert abs(left / (left + right) - (1.0 - beta)) <= 0.15, (left, right)
    shaft, board = s["constraints"]["shaft_shaft"], s["constraints"]["board"]
    assert shaft["max_violation_mm"] <= 0.1 and shaft["min_distance_mm"] < 9.0 + 0.5, shaft      # pushed
    assert board["max_violation_mm"] <= 0.1 and board["min_distance_mm"] < 2.0 + 0.5, board      # pressed


class _Loop(RealClockLoop):
    """A bridge in this process over the fake, stepped on the real clock at its period."""

    def fault_after(self, fake, spec, timeout=2.0):
        """Inject ``spec`` in the fake at run time; the bridge's time to FAULT (s) and the event."""
        n0 = len(self.b.events)
        fake.z.put("sim-dvrk/inject", spec.encode())
        t0 = time.monotonic()
        assert self.run(timeout, lambda b: b.state is TeleopState.FAULT), f"no FAULT after {spec}"
        dt = time.monotonic() - t0
        faults = [e for e in self.b.events[n0:] if e.level == "fault"]
        return dt, faults


def test_faults_through_the_wire_hold_and_recover_on_enable(tmp_path):
    """NaN positions, a stream that stops, a device in FAULT, a killed fake: each is a FAULT with one
    fault event naming the device, within the watchdog limits (plus the transport), and an explicit
    enable recovers (the driver takes the arm out of FAULT through disable, then enable)."""
    port = _free_port()
    cfg = _workcell(tmp_path, port)
    fake = _fake(tmp_path, cfg, port, *HEARTBEAT)
    loop = None
    try:
        loop = _Loop(cfg)
        loop.follow()
        limit = 0.05 + 0.1     # the 50 ms watchdog, plus transport and scheduling on this VM
        # NaN positions are rejected by the driver (never used): the joint state then goes stale,
        # as when the stream stops; the rejection itself is a warning naming the device and why.
        for spec, code, notice in (("PSM1:nan", "slave_stale", "non-finite"), ("PSM1:drop:measured_js", "slave_stale", None),
                                   ("PSM1:fault", "slave_fault", None)):
            n0 = len(loop.b.events)
            dt, faults = loop.fault_after(fake, spec)
            assert len(faults) == 1 and faults[0].source == "right" and faults[0].code == code, \
                [(e.source, e.code, e.message) for e in faults]
            stale = code == "slave_stale"      # the sample's age must first pass the 50 ms timeout
            assert dt <= limit + (0.05 if stale else 0.0), (spec, dt)
            if notice:
                notes = [e for e in loop.b.events[n0:] if e.code == "device_notice" and e.source == "right"]
                assert notes and f"sample rejected ({notice})" in notes[0].message
            q_hold = loop.b.q_cmd[1].copy()
            loop.run(0.2)
            assert np.array_equal(loop.b.q_cmd[1], q_hold)   # held: no setpoint moves in FAULT
            fake.z.put("sim-dvrk/inject", b"PSM1:resume")
            loop.follow()                                     # explicit enable recovers
        n0 = len(loop.b.events)
        fake.z.put("sim-dvrk/inject", b"kill")
        t0 = time.monotonic()
        assert loop.run(2.0, lambda b: b.state is TeleopState.FAULT)
        assert time.monotonic() - t0 <= 0.5                 # liveliness: at once, not after a timeout
        faults = [e for e in loop.b.events[n0:] if e.level == "fault"]
        assert len(faults) == 1 and "liveliness token" in faults[0].message, [e.message for e in faults]
    finally:
        if loop is not None:
            loop.close()
        fake.close()


def test_a_dvrk_console_at_its_default_ros_period_is_refused_with_the_rate(tmp_path):
    """measured_js at 100 Hz (the console's default 10 ms ROS period) for a 15 ms watchdog: the
    bridge does not follow, and says which stream, the rate seen and the rate needed."""
    port = _free_port()
    cfg = _workcell(tmp_path, port, {"master_timeout_s = 0.05": "master_timeout_s = 0.015",
                                     "slave_timeout_s = 0.05": "slave_timeout_s = 0.015"})
    fake = _fake(tmp_path, cfg, port, *HEARTBEAT, "--ros-period", "0.01")
    loop = None
    try:
        loop = _Loop(cfg)
        loop.b.enable()
        loop.run(3.0, lambda b: any(e.code == "device_too_slow" for e in b.events))
        slow = [e for e in loop.b.events if e.code == "device_too_slow"]
        assert slow, [e.message for e in loop.b.events]
        m = re.search(r"/measured_(js|cp) arrives every ([0-9.]+) ms \(([0-9]+) Hz\)", slow[0].message)
        assert m and 9.5 <= float(m.group(2)) <= 11.0, slow[0].message      # the fake's 10 ms, as measured
        assert "needs one at least every 7.5 ms (133 Hz)" in slow[0].message and "-p 0.001" in slow[0].message
        assert loop.b.state is not TeleopState.FOLLOWING
    finally:
        if loop is not None:
            loop.close()
        fake.close()
