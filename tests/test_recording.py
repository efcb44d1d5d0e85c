"""MCAP recording (bridge.recording): a simulated run recorded and read back equals the in-memory
recorder, split files, a failing disk, the writer thread, the live Foxglove server on loopback,
and ``teleop-bridge plot`` on good and bad files."""
from __future__ import annotations

import base64
import errno
import json
import os
import pathlib
import socket
import threading

import numpy as np
import pytest

from bridge import workcell as W
from bridge.cli import main
from bridge.plots import PlotData, plot
from bridge.recorder import ARRAYS
from bridge.recording import McapRecorder, RecordOptions, RecordingError, read
from bridge.scenario_run import run_workcell

DURATION_S = 1.0   # simulated


def _run(tmp_path, name="dvrk-priority", **opts):
    wc = W.load(W.shipped(name), {"duration_s": DURATION_S})
    path = tmp_path / "run.mcap"
    return run_workcell(wc, record=RecordOptions(path, **opts)), path


def _same_arrays(mem, got):
    assert got.n == mem.n
    for k in ARRAYS:
        a, b = getattr(mem, k)[:mem.n], getattr(got, k)[:got.n]
        assert a.dtype == b.dtype, k
        assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), k


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rec")
    res, path = _run(tmp)
    return res, path, tmp


def test_a_recorded_run_reads_back_equal_to_the_in_memory_recorder(recorded):
    res, path, _ = recorded
    st = res.summary["recording"]
    assert st["error"] is None and st["missed"] == 0 and st["records"] == res.summary["cycles"] == 1000
    got = read(path)
    _same_arrays(res.bridge.recorder, got.recorder)   # float64 exactly, NaN where there was no reading
    g = got.recorder
    assert np.isfinite(g.q_meas).all() and g.force.any() and g.qdot.any() and g.state.any()
    assert np.isnan(g.dist[0]).all() and np.isfinite(g.dist[1:]).all()   # no QP step before the first cycle
    # every event, in order, with its code and source
    assert [(e["source"], e["code"], e["message"]) for e in got.events] == \
        [(e["source"], e["code"], e["message"]) for e in res.summary["events"]]
    assert got.events[-1]["code"] == "shutdown"
    # the workcell it carries is the one that ran
    assert got.workcell == res.scenario.workcell
    assert got.pairs == [(p.name, p.master.name) for p in res.bridge.pairs]


def test_the_file_is_plain_mcap_with_schemas_foxglove_decodes(recorded):
    """The ``mcap`` package's own reader: the channels, their schemas (ros2msg, the foxglove.Log
    protobuf, JSON), one message per cycle on each per-cycle channel, the workcell attachment;
    a JointState decodes with the project's ROS 2 CDR codec."""
    from mcap.reader import make_reader

    from drivers.crtk_zenoh.cdr import JointState, PoseStamped, WrenchStamped

    res, path, _ = recorded
    with open(path, "rb") as f:
        r = make_reader(f)
        summ = r.get_summary()
        chans = {c.topic: c for c in summ.channels.values()}
        schemas = {c.topic: summ.schemas[c.schema_id] for c in summ.channels.values()}
        counts = {summ.channels[i].topic: n for i, n in summ.statistics.channel_message_counts.items()}
        atts = list(r.iter_attachments())
        msgs = {}
        for _, ch, m in r.iter_messages():
            msgs.setdefault(ch.topic, m)
    robots = [k.name for k in res.bridge.kins]
    masters = [pr.master.name for pr in res.bridge.pairs]
    per_cycle = ([f"/{r}/{s}" for r in robots for s in ("measured_js", "setpoint_js", "desired_cp")]
                 + [f"/{m}/{s}" for m in masters for s in ("servo_cf", "measured_cp")]
                 + ["/teleop_bridge/cycle", "/teleop_bridge/constraints"])
    for t in per_cycle:
        assert counts[t] == 1000, t
        assert chans[t].message_encoding == "cdr" and schemas[t].encoding == "ros2msg"
    assert schemas[f"/{robots[0]}/measured_js"].name == "sensor_msgs/msg/JointState"
    assert schemas[f"/{robots[0]}/desired_cp"].name == "geometry_msgs/msg/PoseStamped"
    assert schemas[f"/{masters[0]}/servo_cf"].name == "geometry_msgs/msg/WrenchStamped"
    assert schemas["/teleop_bridge/events"].name == "foxglove.Log" and schemas["/teleop_bridge/events"].encoding == "protobuf"
    assert counts["/teleop_bridge/events"] == len(res.summary["events"])
    assert counts["/teleop_bridge/loop"] >= 1 and chans["/teleop_bridge/loop"].message_encoding == "json"
    loop = json.loads(msgs["/teleop_bridge/loop"].data)
    assert loop["window"] >= 1 and loop["lateness_us"]["median"] is not None
    # the constraint rows are named fields of the schema, in the QP's order
    text = schemas["/teleop_bridge/constraints"].data.decode()
    assert all(f"# {n}\n" in text for n in res.bridge.qp.names)
    js = JointState.decode(msgs[f"/{robots[0]}/setpoint_js"].data)
    rec = res.bridge.recorder
    s = res.bridge.qp.cols[0]
    assert js.name == list(res.bridge.kins[0].model.names)[1:]
    assert np.array_equal(js.position, rec.q_cmd[0, s]) and np.array_equal(js.velocity, rec.qdot[0, s])
    pose = PoseStamped.decode(msgs[f"/{robots[0]}/desired_cp"].data)
    assert np.array_equal(pose.position, rec.t_d[0, 0])
    assert np.array_equal(pose.orientation_xyzw, rec.r_d[0, 0, [1, 2, 3, 0]])
    assert np.array_equal(WrenchStamped.decode(msgs[f"/{masters[0]}/servo_cf"].data).force, rec.force[0, 0])
    assert [a.name for a in atts] == ["workcell.json"]
    assert W.parse(json.loads(atts[0].data), "x", base_dir=W.base_dir_of(res.scenario.workcell)) == res.scenario.workcell


def test_plots_from_the_recording_are_the_plots_of_the_run(recorded, tmp_path):
    """One data path: the PNGs drawn from the MCAP file equal those drawn from the run's memory."""
    res, path, _ = recorded
    a = plot(PlotData.of_run(res), tmp_path / "mem")
    b = plot(PlotData.of_recording(read(path)), tmp_path / "mcap")
    assert [p.name for p in a] == [p.name for p in b] == ["fig3_trajectories_force.png", "shaft_distance.png"]
    for x, y in zip(a, b):
        assert x.read_bytes() == y.read_bytes()


@pytest.mark.parametrize("opts, at_least", [({"split_s": 0.3}, 4), ({"split_bytes": 150_000}, 3)])
def test_a_split_recording_reads_back_whole_from_any_of_its_parts(tmp_path, opts, at_least):
    res, path = _run(tmp_path, **opts)
    files = sorted(tmp_path.glob("run-*.mcap"))
    assert [pathlib.Path(f) for f in res.summary["recording"]["files"]] == files
    assert len(files) >= at_least and not path.exists()
    for f in files:                       # each part is a complete file of its own
        from mcap.reader import make_reader
        with open(f, "rb") as fh:
            r = make_reader(fh)
            assert r.get_summary().statistics.message_count > 0
            assert any(m.name == "teleop_bridge" for m in r.iter_metadata())
    got = read(files[-1])                 # any part finds the others
    assert got.files == files
    _same_arrays(res.bridge.recorder, got.recorder)
    if "split_s" in opts:                 # each part covers its share of the run time
        t = [read_one(f) for f in files]
        assert all(x[-1] - x[0] < opts["split_s"] for x in t)


def read_one(f):
    """The cycle times of one part alone (no siblings)."""
    from mcap.reader import make_reader
    import struct

    out = []
    with open(f, "rb") as fh:
        for _, _, m in make_reader(fh).iter_messages(topics=["/teleop_bridge/cycle"]):
            n = struct.unpack_from("<I", m.data, 12)[0]
            off = 16 + n
            off += (-(off - 4)) % 8
            out.append(struct.unpack_from("<d", m.data, off)[0])
    return out


def test_a_full_disk_stops_the_recording_with_an_event_and_teleoperation_goes_on(tmp_path, monkeypatch):
    """The file raises ENOSPC once 200 kB are written: the recorder stops, the loop emits one
    recorder_error event, the run completes its cycles in the same state as an unrecorded run."""
    import bridge.recording as R

    threads = set()

    def full(n, k):
        threads.add(threading.current_thread().name)
        return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC)) if n + k > 200_000 else None

    init = R.McapRecorder.__init__
    monkeypatch.setattr(R.McapRecorder, "__init__", lambda self, *a, **k: init(self, *a, fail=full, **k))
    res, path = _run(tmp_path)
    st = res.summary["recording"]
    assert st["error"] == "No space left on device (errno ENOSPC)"
    assert 0 < st["records"] < 1000
    errs = [e for e in res.summary["events"] if e["code"] == "recorder_error"]
    assert len(errs) == 1 and "No space left on device" in errs[0]["message"] and errs[0]["level"] == "warning"
    assert res.summary["cycles"] == 1000 and res.summary["final_state"] == "FOLLOWING"
    assert res.summary["faults"] == errs   # the only warning of the run
    assert threads <= {"mcap recorder", "MainThread"}
    # the truncated file is refused with one clear line, not a traceback
    with pytest.raises(RecordingError, match="truncated or corrupt MCAP file"):
        read(path)


def test_the_loop_thread_never_writes_while_the_loop_runs(tmp_path, monkeypatch):
    """While the loop runs, every byte is written by the recorder's thread; the loop's thread
    (here the main thread) writes only before it (the file's header and workcell) and in close(),
    after the loop has stopped (the footer)."""
    import bridge.recording as R

    in_close = threading.Event()
    writers = []

    init, close = R.McapRecorder.__init__, R.McapRecorder.close
    made = []

    def closing(self, *a, **k):
        in_close.set()
        return close(self, *a, **k)

    def spy(n, k):   # (thread, whether the loop has started and close() has not)
        running = bool(made) and made[0]._bridge.cycle > 0 and not in_close.is_set()
        writers.append((threading.current_thread().name, running))
        return None

    def make(self, *a, **k):
        init(self, *a, fail=spy, chunk_size=4096, **k)
        made.append(self)

    monkeypatch.setattr(R.McapRecorder, "__init__", make)
    monkeypatch.setattr(R.McapRecorder, "close", closing)
    res, _ = _run(tmp_path)
    assert res.summary["recording"]["error"] is None
    during = [w for w in writers if w[1]]
    assert len(during) > 10 and {w[0] for w in during} == {"mcap recorder"}, set(writers)


def _ws_frames(port: int, want: int = 2, timeout: float = 5.0) -> list[dict]:
    """A minimal WebSocket client (RFC 6455 handshake, unmasked server text frames): the first
    ``want`` JSON messages the Foxglove server sends (serverInfo, advertise)."""
    s = socket.create_connection(("127.0.0.1", port), timeout=timeout)
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
               f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
               f"Sec-WebSocket-Protocol: foxglove.sdk.v1, foxglove.websocket.v1\r\n\r\n").encode())
    buf = b""
    while b"\r\n\r\n" not in buf:
        buf += s.recv(4096)
    head, buf = buf.split(b"\r\n\r\n", 1)
    assert head.startswith(b"HTTP/1.1 101"), head
    out = []

    def need(n):
        nonlocal buf
        while len(buf) < n:
            chunk = s.recv(65536)
            assert chunk, "closed"
            buf += chunk

    while len(out) < want:
        need(2)
        op, ln = buf[0] & 0x0F, buf[1] & 0x7F
        hdr = 2
        if ln == 126:
            need(4)
            ln, hdr = int.from_bytes(buf[2:4], "big"), 4
        elif ln == 127:
            need(10)
            ln, hdr = int.from_bytes(buf[2:10], "big"), 10
        need(hdr + ln)
        payload, buf = buf[hdr:hdr + ln], buf[hdr + ln:]
        if op == 1:
            out.append(json.loads(payload))
    s.sendall(b"\x88\x80" + os.urandom(4))   # a masked close frame: leave politely
    s.close()
    return out


def test_the_foxglove_server_serves_the_recording_channels_on_loopback(tmp_path):
    """``--foxglove PORT``: a Foxglove WebSocket server on 127.0.0.1 advertises the same channels
    as the file, and is gone after close()."""
    from bridge.bench import _mock_loop
    from bridge.realtime import RealtimeSettings

    bridge, runner = _mock_loop(0.001, RealtimeSettings(freeze_gc=True))
    rec = McapRecorder(bridge, tmp_path / "live.mcap", foxglove_port=0)
    try:
        port = rec.server.port
        assert port > 0
        msgs = _ws_frames(port)
        assert msgs[0]["op"] == "serverInfo"
        topics = {c["topic"]: c for m in msgs[1:] if m["op"] == "advertise" for c in m["channels"]}
        assert {"/teleop_bridge/cycle", "/teleop_bridge/constraints", "/teleop_bridge/events",
                f"/{bridge.kins[0].name}/measured_js"} <= set(topics)
        assert topics["/teleop_bridge/cycle"]["encoding"] == "cdr"
        assert rec.status()["foxglove"] == f"ws://127.0.0.1:{port}"
    finally:
        assert rec.close()
    assert _refused_within(port, 3.0)
    assert rec.close()   # again: a no-op


def _refused_within(port: int, seconds: float) -> bool:
    import time

    end = time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
        except OSError:
            return True
        time.sleep(0.05)
    return False


# ----------------------------------------------------------------------------- the command line
def test_cli_run_record_then_plot(tmp_path, capsys):
    rec = tmp_path / "rec" / "s.mcap"
    assert main(["run", "--duration", "0.5", "--quiet", "--out", str(tmp_path / "runs"), "--record", str(rec)]) == 0
    out = capsys.readouterr().out
    assert f"record:  {rec}" in out and rec.exists()
    assert main(["plot", str(rec), "--out", str(tmp_path / "p")]) == 0
    out = capsys.readouterr().out
    assert "workcell dvrk-priority, 500 cycles" in out
    assert sorted(p.name for p in (tmp_path / "p").iterdir()) == ["fig3_trajectories_force.png", "shaft_distance.png"]


def test_the_recording_table_records_every_run_into_its_folder(tmp_path, capsys):
    src = W.shipped("dvrk-priority").read_text()
    cfg = tmp_path / "cell.toml"
    base = W.shipped("dvrk-priority").parent
    cfg.write_text(src.replace('"../', f'"{base}/../') + '\n[recording]\nenabled = true\ndir = "recs"\n'
                   'split_duration_s = 0.25\n')
    assert main(["run", "--config", str(cfg), "--duration", "0.5", "--quiet", "--out", str(tmp_path / "runs")]) == 0
    files = sorted((tmp_path / "recs").glob("*.mcap"))
    assert len(files) == 2 and all(f.name.endswith(("-0000.mcap", "-0001.mcap")) for f in files)
    assert read(files[0]).recorder.n == 500


def test_the_recording_table_rejects_path_and_dir_together(tmp_path):
    src = W.shipped("dvrk-priority").read_text()
    cfg = tmp_path / "cell.toml"
    cfg.write_text(src + '\n[recording]\npath = "a.mcap"\ndir = "b"\n')
    with pytest.raises(W.ConfigError, match="recording: give path or dir, not both"):
        W.load(cfg)


@pytest.mark.parametrize("case", ["truncated", "text", "missing", "foreign", "empty-dir"])
def test_plot_refuses_a_bad_file_with_one_line_and_exit_2(recorded, tmp_path, capsys, case):
    _, path, _ = recorded
    bad = tmp_path / "bad.mcap"
    if case == "truncated":
        data = path.read_bytes()
        bad.write_bytes(data[:len(data) // 2])
    elif case == "text":
        bad.write_text("not an mcap file\n")
    elif case == "foreign":
        import foxglove

        ctx = foxglove.Context()
        with foxglove.open_mcap(str(bad), context=ctx):
            foxglove.Channel("/x", context=ctx).log({"a": 1})
    elif case == "empty-dir":
        bad = tmp_path / "nothing"
        bad.mkdir()
    assert main(["plot", str(bad), "--out", str(tmp_path / "p")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("teleop-bridge: plot: "), err
    assert "Traceback" not in err[0]
    expect = {"truncated": "truncated or corrupt", "text": "not an MCAP file", "missing": "no such file",
              "foreign": "not a teleop-bridge recording", "empty-dir": "no .mcap files"}[case]
    assert expect in err[0]


def test_run_record_to_an_unwritable_place_is_a_usage_error(tmp_path, capsys):
    a_file = tmp_path / "f"
    a_file.write_text("x")
    assert main(["run", "--duration", "0.1", "--quiet", "--out", str(tmp_path / "o"),
                 "--record", str(a_file / "r.mcap")]) == 2
    err = capsys.readouterr().err
    assert f"--record: {a_file} is a file, expected a folder for the file" in err and "Traceback" not in err


def test_every_cdr_channel_decodes_by_its_own_schema_text_with_an_independent_parser(recorded):
    """What Foxglove does with a ros2msg channel: parse the schema text (with its MSG:
    dependencies) and decode each message by it. rosbags' parser and CDR deserializer, given only
    the schema text of the file, read back the recorder's values (the custom Cycle and
    Constraints messages too: one named field per pair state and per constraint row)."""
    from mcap.reader import make_reader
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    res, path, _ = recorded
    mem = res.bridge.recorder
    seen = {}
    with open(path, "rb") as f:
        for schema, ch, m in make_reader(f).iter_messages():
            if ch.message_encoding != "cdr":
                continue
            seen.setdefault(ch.topic, [schema, []])[1].append(m.data)
    qp, kins, pairs = res.bridge.qp, res.bridge.kins, res.bridge.pairs
    for topic, (schema, datas) in seen.items():
        ts = get_typestore(Stores.EMPTY)
        parts = schema.data.decode().split("=" * 80 + "\n")
        types = get_types_from_msg(parts[0], schema.name)
        for dep in parts[1:]:
            head, _, body = dep.partition("\n")
            name = head.removeprefix("MSG: ").strip()
            types.update(get_types_from_msg(body, name.replace("/", "/msg/") if "/msg/" not in name else name))
        ts.register(types)
        for i in (0, 1, 500, len(datas) - 1):
            msg = ts.deserialize_cdr(datas[i], schema.name)
            _check_against_memory(topic, msg, mem, i, qp, kins, pairs)
    assert len(seen) == 3 * len(kins) + 2 * len(pairs) + 2


def _check_against_memory(topic, msg, mem, i, qp, kins, pairs):
    def eq(a, b):
        return np.array_equal(np.asarray(a, dtype=float), np.asarray(b, dtype=float), equal_nan=True)

    for r, k in enumerate(kins):
        s = qp.cols[r]
        if topic == f"/{k.name}/measured_js":
            assert eq(msg.position, mem.q_meas[i, s]) and list(msg.name) == list(k.model.names)[1:]
            return
        if topic == f"/{k.name}/setpoint_js":
            assert eq(msg.position, mem.q_cmd[i, s]) and eq(msg.velocity, mem.qdot[i, s])
            return
        if topic == f"/{k.name}/desired_cp":
            p, o = msg.pose.position, msg.pose.orientation
            assert eq([p.x, p.y, p.z], mem.t_d[i, r]) and eq([o.w, o.x, o.y, o.z], mem.r_d[i, r])
            return
    for p, pr in enumerate(pairs):
        if topic == f"/{pr.master.name}/servo_cf":
            f = msg.wrench.force
            assert eq([f.x, f.y, f.z], mem.force[i, p])
            return
        if topic == f"/{pr.master.name}/measured_cp":
            assert eq([msg.point.x, msg.point.y, msg.point.z], mem.master_pos[i, p])
            return
    if topic == "/teleop_bridge/cycle":
        assert msg.t == mem.t[i] and msg.qp_step_us == mem.step_us[i] and msg.qp_ok == mem.qp_ok[i]
        states = [getattr(msg, f) for f in vars(msg) if f.endswith("_state")]
        assert states == list(mem.state[i]) and (msg.qp_solver == "daqp") == mem.qp_daqp[i]
        return
    if topic == "/teleop_bridge/constraints":
        from bridge.recording import field_names

        assert eq([getattr(msg, f) for f in field_names(qp.names)], mem.dist[i])
        return
    raise AssertionError(f"unexpected channel {topic}")


def test_run_with_a_foxglove_port_already_taken_is_a_usage_error_before_the_run(tmp_path, capsys):
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    port = s.getsockname()[1]
    try:
        assert main(["run", "--duration", "0.1", "--quiet", "--out", str(tmp_path / "o"),
                     "--foxglove", str(port)]) == 2
    finally:
        s.close()
    err = capsys.readouterr().err
    assert f"teleop-bridge: recording: cannot serve Foxglove on 127.0.0.1:{port}:" in err and "Traceback" not in err
    assert not list((tmp_path / "o").glob("*/summary.json"))   # nothing ran


def test_the_infant_figures_from_a_recording_are_those_of_the_run(tmp_path):
    """Fig. 6 and Fig. 7 (entry spheres, cuboid walls) go through the same data path."""
    res, path = _run(tmp_path, name="infant-peg-transfer")
    a = plot(PlotData.of_run(res), tmp_path / "mem")
    b = plot(PlotData.of_recording(read(path)), tmp_path / "mcap")
    assert [p.name for p in b] == ["fig6_entry_sphere.png", "fig7_cuboid_walls.png"]
    assert [x.read_bytes() for x in a] == [y.read_bytes() for y in b]


def test_log_times_are_wall_clock_times_on_the_real_clock(tmp_path):
    """A real-clock run (CLOCK_MONOTONIC inside the bridge) is stamped with the wall clock, so
    Foxglove shows when it happened (50 ms at 1 kHz; on a loaded machine some slots are skipped)."""
    import time

    from mcap.reader import make_reader

    from bridge.bench import _mock_loop
    from bridge.realtime import RealtimeSettings

    bridge, runner = _mock_loop(0.001, RealtimeSettings(freeze_gc=True))
    t0 = time.time()
    rec = McapRecorder(bridge, tmp_path / "rt.mcap", clock_now=runner.clock.now)
    try:
        runner.run(0.05)
    finally:
        rec.close()
    t1 = time.time()
    with open(tmp_path / "rt.mcap", "rb") as f:
        times = [m.log_time for _, _, m in make_reader(f).iter_messages(topics=["/teleop_bridge/cycle"])]
    assert len(times) >= 2
    assert t0 * 1e9 <= times[0] <= times[-1] <= t1 * 1e9
    # one offset for the whole run: log-time steps are the bridge clock's steps (ns rounding)
    t = read(tmp_path / "rt.mcap").recorder.t
    assert np.allclose(np.diff(times), np.diff(t) * 1e9, atol=2.0)


def _same_prefix(mem, got):
    n = got.n
    assert 0 < n <= mem.n
    for k in ARRAYS:
        a, b = getattr(mem, k)[:n], getattr(got, k)[:n]
        assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), k


def test_salvage_reads_the_whole_cycles_of_a_file_that_was_never_closed(recorded, tmp_path, capsys):
    """A recording cut in half (what a killed process leaves): refused by default, read by
    ``--salvage`` up to the damage, every cycle it keeps equal to the run's, and said so."""
    res, path, _ = recorded
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:len(data) // 2])
    with pytest.raises(RecordingError, match="--salvage reads what it holds"):
        read(cut)
    got = read(cut, salvage=True)
    _same_prefix(res.bridge.recorder, got.recorder)
    assert 100 < got.recorder.n < 1000
    assert len(got.notes) == 1 and "no MCAP footer" in got.notes[0] and f"{got.recorder.n} whole cycles" in got.notes[0]
    assert main(["plot", "--salvage", str(cut), "--out", str(tmp_path / "p")]) == 0
    cap = capsys.readouterr()
    assert cap.err.count("\n") == 1 and "teleop-bridge: plot: " in cap.err and "no MCAP footer" in cap.err
    assert f"{got.recorder.n} cycles" in cap.out and len(list((tmp_path / "p").glob("*.png"))) == 2


def test_salvage_reads_what_a_full_disk_let_through(tmp_path, monkeypatch):
    import bridge.recording as R

    init = R.McapRecorder.__init__
    full = lambda n, k: OSError(errno.ENOSPC, os.strerror(errno.ENOSPC)) if n + k > 300_000 else None  # noqa: E731
    monkeypatch.setattr(R.McapRecorder, "__init__", lambda self, *a, **k: init(self, *a, fail=full, **k))
    res, path = _run(tmp_path)
    got = read(path, salvage=True)
    _same_prefix(res.bridge.recorder, got.recorder)
    assert got.recorder.n <= res.summary["recording"]["records"]
