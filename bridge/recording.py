"""MCAP recording of a run (``run --record FILE.mcap``, ``[recording]``), readable in Foxglove, and
the reader that ``teleop-bridge plot`` and the tests use.

Writing: the loop only copies each cycle record into a tap (``Bridge.add_tap``) and appends each
event to a queue (an ``EventLog`` sink); a writer thread takes them, encodes them and logs them on
foxglove-sdk channels, whose MCAP writer (and, with ``--foxglove PORT``, a live Foxglove
WebSocket server on 127.0.0.1) share one ``foxglove.Context``. The loop never encodes, writes or
waits. When a write fails (a full disk, a lost file system) the writer stops recording, and the
loop emits a ``recorder_error`` event at its next cycle; teleoperation goes on.

Channels (ROS 2 CDR with ``ros2msg`` schemas, which Foxglove decodes natively; events as
``foxglove.Log``; loop timing as JSON). Per robot R, pair P (its master M):

    /R/measured_js   sensor_msgs/msg/JointState   q_meas (rad or m)
    /R/setpoint_js   sensor_msgs/msg/JointState   q_cmd (position), qdot (velocity)
    /R/desired_cp    geometry_msgs/msg/PoseStamped  t_d (m), r_d (frame "world")
    /M/servo_cf      geometry_msgs/msg/WrenchStamped  the pair's Eq. (7) force (N, master base frame)
    /M/measured_cp   geometry_msgs/msg/PointStamped   the master's position (m)
    /teleop_bridge/cycle        teleop_bridge/msg/Cycle       t, cycle, per-pair state, QP status
    /teleop_bridge/constraints  teleop_bridge/msg/Constraints VFI distance per row (m or rad)
    /teleop_bridge/events       foxglove.Log                  each event ("code: message")
    /teleop_bridge/loop         JSON                          loop timing, once a second

Every per-cycle message of a cycle has the same log time (the bridge clock mapped to the wall
clock at the start); ``Cycle.t`` keeps the bridge clock itself as float64. Each file carries the
effective workcell (attachment ``workcell.json`` and metadata ``teleop_bridge``), so a plot needs
nothing else. Split files are ``STEM-0000.mcap``, ``STEM-0001.mcap``, ... each complete on its own.

Only the writer thread logs on the channels while a file is open (``__init__`` opens the first
one and ``close`` finishes the last, when that thread is not running): the SDK holds its writer's
lock while it calls the file's ``write``, which needs the GIL, so a second Python thread logging
at that moment would deadlock with it (seen when a test made the loop thread log too). A file
left without its footer (the process killed) is refused by ``read`` as truncated.

Why CDR and not foxglove-sdk's protobuf message classes: building a ``foxglove.JointStates`` for
7 joints costs about 14 us and a JSON encoding of 30 distances about 45 us, and the writer thread
competes with the loop for the GIL; the fixed-layout CDR encoders here write the numbers into a
preallocated message (about 1-2 us each).
"""
from __future__ import annotations

import collections
import errno
import json
import math
import pathlib
import re
import struct
import threading
import time
import uuid
from dataclasses import dataclass

import numpy as np

from .cycle import CycleRecord
from .events import Code, Level
from .recorder import Recorder, decimation

__all__ = ["RecordOptions", "McapRecorder", "Recording", "RecordingError", "read", "part_path"]

PROFILE = "ros2"
MAGIC = b"\x89MCAP0\r\n"
META_NAME = "teleop_bridge"
FORMAT_VERSION = "1"

_SEP = "=" * 80 + "\n"
_TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
_HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"


def _deps(*defs: str) -> str:
    return "".join(_SEP + d for d in defs)


SCHEMAS = {
    "sensor_msgs/msg/JointState": "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\n"
                                  "float64[] effort\n" + _deps(_HEADER, _TIME),
    "geometry_msgs/msg/PoseStamped": "std_msgs/Header header\ngeometry_msgs/Pose pose\n" + _deps(
        _HEADER, _TIME, "MSG: geometry_msgs/Pose\ngeometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n",
        "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n",
        "MSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w\n"),
    "geometry_msgs/msg/WrenchStamped": "std_msgs/Header header\ngeometry_msgs/Wrench wrench\n" + _deps(
        _HEADER, _TIME, "MSG: geometry_msgs/Wrench\ngeometry_msgs/Vector3 force\ngeometry_msgs/Vector3 torque\n",
        "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n"),
    "geometry_msgs/msg/PointStamped": "std_msgs/Header header\ngeometry_msgs/Point point\n" + _deps(
        _HEADER, _TIME, "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n"),
}

LOOP_SCHEMA = {"title": "teleop_bridge.LoopTiming", "type": "object", "properties": {
    "cycles": {"type": "integer"}, "overruns": {"type": "integer"}, "skipped_slots": {"type": "integer"},
    "window": {"type": "integer", "description": "cycles the percentiles are taken over"},
    "lateness_us": {"type": "object"}, "total_us": {"type": "object"},
    "taken": {"type": "integer", "description": "cycle records the recorder took"},
    "missed": {"type": "integer", "description": "cycle records the recorder was too slow for"}}}


def field_names(names: list[str]) -> list[str]:
    """ROS field names (lower case, digits, _; starting with a letter), unique, for ``names``
    (a cuboid's walls ``right/cuboid/+x`` and ``-x`` become ``right_cuboid_plus_x``, ``..._minus_x``)."""
    out, seen = [], set()
    for n in names:
        n = n.replace("+", "_plus_").replace("-", "_minus_")
        f = re.sub(r"[^a-z0-9]+", "_", n.lower()).strip("_") or "row"
        if not f[0].isalpha():
            f = "r_" + f
        base, i = f, 1
        while f in seen:
            i += 1
            f = f"{base}_{i}"
        seen.add(f)
        out.append(f)
    return out


class _Cdr:
    """A CDR message of fixed layout, built once: ``f64(n)`` reserves n float64s (after ``done``,
    ``views[i]`` is a writable view of the i-th such block in ``buf``); ``set_stamp`` writes the
    header's stamp in place."""

    def __init__(self):
        self.buf = bytearray(b"\x00\x01\x00\x00")
        self._views: list[tuple[int, int]] = []

    def _align(self, n: int) -> None:
        self.buf += bytes((-(len(self.buf) - 4)) % n)

    def u32(self, v: int) -> None:
        self._align(4)
        self.buf += struct.pack("<I", v)

    def string(self, s: str) -> None:
        b = s.encode() + b"\x00"
        self.u32(len(b))
        self.buf += b

    def header(self, frame_id: str = "") -> None:
        self._align(4)
        self.stamp_at = len(self.buf)
        self.buf += bytes(8)
        self.string(frame_id)

    def f64(self, n: int, sequence: bool = False) -> int:
        if sequence:
            self.u32(n)
        if n:
            self._align(8)
        off = len(self.buf)
        self.buf += bytes(8 * n)
        self._views.append((off, n))
        return len(self._views) - 1

    def raw(self, fmt: str) -> int:
        """Reserve a struct ``fmt`` (little-endian, aligned by the caller) and return its offset."""
        off = len(self.buf)
        self.buf += bytes(struct.calcsize("<" + fmt))
        return off

    def done(self) -> "_Cdr":
        self.views = [np.frombuffer(self.buf, dtype="<f8", count=n, offset=off) for off, n in self._views]
        return self

    def set_stamp(self, sec: int, nsec: int) -> None:
        struct.pack_into("<iI", self.buf, self.stamp_at, sec, nsec)


def _joint_state(names: list[str], velocity: bool) -> _Cdr:
    m = _Cdr()
    m.header("")
    m.u32(len(names))
    for n in names:
        m.string(n)
    m.f64(len(names), sequence=True)
    m.f64(len(names) if velocity else 0, sequence=True)
    m.f64(0, sequence=True)
    return m.done()


def _stamped(frame: str, n: int) -> _Cdr:
    m = _Cdr()
    m.header(frame)
    m.f64(n)
    return m.done()


def _strings_tail(fixed_len: int, *strings: str) -> bytes:
    """The CDR bytes of ``strings`` that follow a fixed part of ``fixed_len`` bytes."""
    out = bytearray()
    pos = fixed_len - 4
    for s in strings:
        b = s.encode() + b"\x00"
        pad = (-pos) % 4
        out += bytes(pad) + struct.pack("<I", len(b)) + b
        pos += pad + 4 + len(b)
    return bytes(out)


class _Layout:
    """The channels of one bridge shape: names, schemas and preallocated encoders."""

    def __init__(self, robots: list[str], joints: list[list[str]], pairs: list[tuple[str, str]],
                 rows: list[str]):
        self.robots, self.joints, self.pairs, self.rows = robots, joints, pairs, rows
        self.state_fields = [f + "_state" for f in field_names([p for p, _ in pairs])]
        self.row_fields = field_names(rows)
        self.cycle_schema = (
            "# one control cycle of teleop-bridge\nstd_msgs/Header header\n"
            "float64 t  # s, the bridge clock\nuint64 cycle\nfloat64 qp_step_us\nint32 qp_iterations\nbool qp_ok\n"
            + "".join(f"uint8 {f}  # TeleopState of pair {p}\n" for f, (p, _) in zip(self.state_fields, pairs))
            + "string qp_status\nstring qp_solver\n" + _deps(_HEADER, _TIME))
        self.constraints_schema = (
            "# VFI distance per constraint row at the setpoints (m, rad for joint limits)\nstd_msgs/Header header\n"
            + "".join(f"float64 {f}  # {n}\n" for f, n in zip(self.row_fields, rows)) + _deps(_HEADER, _TIME))
        self.measured = [_joint_state(j, velocity=False) for j in joints]
        self.setpoint = [_joint_state(j, velocity=True) for j in joints]
        self.desired = [_stamped("world", 7) for _ in robots]
        self.force = [_stamped(f"{m}_base", 6) for _, m in pairs]
        self.master_pos = [_stamped(f"{m}_base", 3) for _, m in pairs]
        c = _Cdr()
        c.header("")
        c.f64(1)                       # t
        c._align(8)
        c.fixed_at = c.raw("Qdi?")     # cycle, step_us, iterations, ok
        c.state_at = c.raw(f"{len(pairs)}B")
        self.cycle = c.done()
        self._tails: dict[tuple[str, str], bytes] = {}
        d = _Cdr()
        d.header("")
        d.f64(len(rows))
        self.dist = d.done()
        # the fixed-layout messages of a cycle, in logging order, with where their numbers come
        # from in the flat record (q_meas, q_cmd, qdot, t_d, r_d, force, master_pos, dist)
        nq = sum(len(j) for j in joints)
        R, P = len(robots), len(pairs)
        o_qm, o_qc, o_qd, o_td = 0, nq, 2 * nq, 3 * nq
        o_rd = o_td + 3 * R
        o_f = o_rd + 4 * R
        o_mp = o_f + 3 * P
        o_d = o_mp + 3 * P
        self.n_flat = o_d + len(rows)
        cols, a = [], 0
        for j in joints:
            cols.append(np.arange(a, a + len(j)))
            a += len(j)
        msgs = []
        for r in range(R):
            msgs.append((self.measured[r], [o_qm + cols[r], None, None]))
            msgs.append((self.setpoint[r], [o_qc + cols[r], o_qd + cols[r], None]))
            msgs.append((self.desired[r], [np.r_[o_td + 3 * r + np.arange(3), o_rd + 4 * r + np.array([1, 2, 3, 0])]]))
        for p in range(P):
            msgs.append((self.force[p], [o_f + 3 * p + np.arange(3)]))
            msgs.append((self.master_pos[p], [o_mp + 3 * p + np.arange(3)]))
        msgs.append((self.dist, [o_d + np.arange(len(rows))]))
        self.frame = _Frame(msgs)

    def cycle_bytes(self, rec: CycleRecord) -> bytes:
        c = self.cycle
        c.views[0][0] = rec.t
        struct.pack_into("<Qdi?", c.buf, c.fixed_at, rec.cycle, rec.qp_step_us, rec.qp_iterations, rec.qp_ok)
        c.buf[c.state_at:c.state_at + rec.state.size] = rec.state.astype(np.uint8).tobytes()
        key = (rec.qp_status, rec.qp_solver)
        tail = self._tails.get(key)
        if tail is None:
            tail = self._tails[key] = _strings_tail(len(c.buf), *key)
        return bytes(c.buf) + tail


class _Frame:
    """All fixed-layout messages of a cycle in one buffer, each at a multiple of 8 bytes, so their
    float64s (at 4 mod 8: the CDR body starts after a 4-byte header) are slots of one float64 view
    and their stamps slots of one int32 view: a cycle is one gather (``fill``), then a slice per
    message."""

    def __init__(self, msgs: list[tuple[_Cdr, list]]):
        starts, pos = [], 0
        for m, _ in msgs:
            pos += (-pos) % 8
            starts.append(pos)
            pos += len(m.buf)
        pos += (-pos) % 8 + 8
        self.buf = bytearray(pos)
        dst, src, sec, nsec, self.spans = [], [], [], [], []
        for (m, srcs), a in zip(msgs, starts):
            self.buf[a:a + len(m.buf)] = m.buf
            self.spans.append((a, a + len(m.buf)))
            sec.append((a + m.stamp_at) // 4)
            nsec.append((a + m.stamp_at + 4) // 4)
            for (off, n), s in zip(m._views, srcs):
                if s is None:
                    continue
                assert len(s) <= n and (a + off - 4) % 8 == 0
                base = (a + off - 4) // 8
                dst.extend(range(base, base + len(s)))
                src.extend(int(i) for i in s)
        self.F = np.frombuffer(self.buf, dtype="<f8", offset=4, count=(len(self.buf) - 8) // 8)
        self.I = np.frombuffer(self.buf, dtype="<i4")
        self.dst, self.src = np.array(dst, dtype=np.intp), np.array(src, dtype=np.intp)
        self.sec, self.nsec = np.array(sec, dtype=np.intp), np.array(nsec, dtype=np.intp)

    def fill(self, flat: np.ndarray, sec: int, nsec: int) -> bytes:
        self.F[self.dst] = flat[self.src]
        self.I[self.sec] = sec
        self.I[self.nsec] = nsec
        return bytes(self.buf)


# ----------------------------------------------------------------------------- writing
@dataclass
class RecordOptions:
    """Where and how a run is recorded (``--record``, ``--foxglove``, ``[recording]``)."""

    path: pathlib.Path
    split_bytes: int | None = None
    split_s: float | None = None
    foxglove_port: int | None = None


class _File:
    """The file a part is written to: counts bytes, keeps the first OSError (re-raised to the
    MCAP writer, which then fails every later write)."""

    def __init__(self, path: pathlib.Path, fail=None):
        self.path = path
        self.f = open(path, "wb")
        self.n = 0
        self.error: OSError | None = None
        self._fail = fail   # tests: a callable(bytes_so_far, len) -> OSError | None

    def write(self, b) -> int:
        if self.error is not None:
            raise self.error
        try:
            if self._fail is not None:
                exc = self._fail(self.n, len(b))
                if exc is not None:
                    raise exc
            k = self.f.write(b)
        except OSError as exc:
            self.error = exc
            raise
        self.n += len(b)
        return k

    def seek(self, offset: int, whence: int = 0) -> int:
        return self.f.seek(offset, whence)

    def tell(self) -> int:
        return self.f.tell()

    def flush(self) -> None:
        try:
            self.f.flush()
        except OSError as exc:
            self.error = exc
            raise

    def close(self) -> None:
        try:
            self.f.close()
        except OSError as exc:
            if self.error is None:
                self.error = exc


def part_path(path: pathlib.Path, index: int) -> pathlib.Path:
    """The ``index``-th file of a split recording: ``STEM-0000.mcap``, ..."""
    return path.with_name(f"{path.stem}-{index:04d}{path.suffix or '.mcap'}")


class McapRecorder:
    """Records a bridge to MCAP from its own thread (see the module docstring).

    Create it before ``Runner.run`` (it adds a tap and an event sink, and its thread must not
    inherit the loop's real-time settings). ``close()`` writes what is left and finishes the file;
    it may be called from any thread, more than once, and returns at once if a close is already
    under way (the shutdown path). ``status()`` says what was written.

    ``clock_now``: the run's clock (``Runner.clock.now``), to map the bridge's time onto the wall
    clock for the log times; ``stats``: a callable giving the scheduler's ``CycleStats`` (the
    loop-timing channel); ``split_bytes`` / ``split_s``: start a new file past that size (bytes
    on disk, compressed, so in steps of a chunk) or that much run time; ``fail``: tests only, a
    ``fail(bytes_written, n)`` that returns an OSError to raise from the file's next write."""

    def __init__(self, bridge, path, *, workcell=None, meta: dict | None = None, split_bytes: int | None = None,
                 split_s: float | None = None, foxglove_port: int | None = None, foxglove_host: str = "127.0.0.1",
                 stats=None, slots: int = 4096, interval_s: float = 0.02,
                 burst: int = 2, pause_s: float = 2e-4, chunk_size: int = 256 * 1024,
                 fail=None, clock_now=None, wall_offset_s: float | None = None):
        import logging

        import foxglove
        from foxglove.channels import LogChannel

        # the SDK logs every message it cannot write after a failure; _File sees the first error
        # and the recorder reports it once (an event), so those lines are kept out of the journal
        logging.getLogger("foxglove.log_sink_set").setLevel(logging.CRITICAL)

        self.path = pathlib.Path(path)
        self.split_bytes = split_bytes
        self.split_s = split_s
        self.interval_s = float(interval_s)
        self.burst = int(burst)
        self.pause_s = float(pause_s)
        self.chunk_size = int(chunk_size)
        self._bridge = bridge
        self._stats = stats             # callable -> scheduler.CycleStats (loop timing), or None
        self._fail = fail
        kins = bridge.kins
        self.layout = _Layout([k.name for k in kins], [list(k.model.names)[1:] for k in kins],
                              [(pr.name, pr.master.name) for pr in bridge.pairs], list(bridge.qp.names))
        self.id = uuid.uuid4().hex
        self._meta = {"format": FORMAT_VERSION, "recording_id": self.id,
                      "robots": json.dumps(self.layout.robots), "joints": json.dumps(self.layout.joints),
                      "pairs": json.dumps(self.layout.pairs), "rows": json.dumps(self.layout.rows),
                      "d_safe": json.dumps([float(x) for x in bridge.qp.d_safe]), "period_s": repr(bridge.dt),
                      "meta": json.dumps(meta or {}, default=_plain)}
        self._workcell = None
        if workcell is not None:
            from . import workcell as W

            self._workcell = json.dumps(W.effective(workcell)).encode()
            self._meta["workcell"] = self._workcell.decode()
            self._meta["base_dir"] = str(W.base_dir_of(workcell))
            self._meta["name"] = workcell.name or ""
        self.ctx = foxglove.Context()
        sch = {name: foxglove.Schema(name=name, encoding="ros2msg", data=text.encode())
               for name, text in SCHEMAS.items()}
        cyc = foxglove.Schema(name="teleop_bridge/msg/Cycle", encoding="ros2msg", data=self.layout.cycle_schema.encode())
        con = foxglove.Schema(name="teleop_bridge/msg/Constraints", encoding="ros2msg",
                              data=self.layout.constraints_schema.encode())

        def ch(topic, schema, **md):
            # the SDK's BaseChannel: log(bytes, log_time) without the Python wrapper's type checks
            return foxglove.Channel(topic, schema=schema, message_encoding="cdr", context=self.ctx,
                                    metadata={k: str(v) for k, v in md.items()}).base

        L = self.layout
        self._robot_ch = [(ch(f"/{r}/measured_js", sch["sensor_msgs/msg/JointState"], robot=r),
                           ch(f"/{r}/setpoint_js", sch["sensor_msgs/msg/JointState"], robot=r),
                           ch(f"/{r}/desired_cp", sch["geometry_msgs/msg/PoseStamped"], robot=r)) for r in L.robots]
        self._pair_ch = [(ch(f"/{m}/servo_cf", sch["geometry_msgs/msg/WrenchStamped"], pair=p),
                          ch(f"/{m}/measured_cp", sch["geometry_msgs/msg/PointStamped"], pair=p)) for p, m in L.pairs]
        self._cycle_ch = ch("/teleop_bridge/cycle", cyc, pairs=json.dumps([p for p, _ in L.pairs]))
        self._dist_ch = ch("/teleop_bridge/constraints", con, rows=json.dumps(L.rows))
        self._fixed_ch = [c for rc in self._robot_ch for c in rc] + [c for pc in self._pair_ch for c in pc] + \
            [self._dist_ch]   # the order of layout.frame
        self._events_ch = LogChannel("/teleop_bridge/events", context=self.ctx)
        self._loop_ch = foxglove.Channel("/teleop_bridge/loop", schema=LOOP_SCHEMA, context=self.ctx)
        self.server = None
        if foxglove_port is not None:
            try:
                self.server = foxglove.start_server(name=f"teleop-bridge {self._meta.get('name', '')}".strip(),
                                                    host=foxglove_host, port=int(foxglove_port), context=self.ctx)
            except Exception as exc:   # the port is taken, not permitted, ...
                raise RecordingError(f"cannot serve Foxglove on {foxglove_host}:{foxglove_port}: {exc}") from None
        # log times: the bridge clock (simulated, or CLOCK_MONOTONIC) mapped onto the wall clock
        if wall_offset_s is None:
            wall_offset_s = time.time() - (clock_now() if clock_now is not None else bridge.now)
        self._offset_ns = int(round(wall_offset_s * 1e9))
        self.tap = bridge.add_tap(slots=slots, every=1)
        self.reader = self.tap.reader()
        r = self.reader.record          # take() fills this one record: its arrays, flattened
        self._rec_arrays = [r.q_meas, r.q_cmd, r.qdot, r.t_d.reshape(-1), r.r_d.reshape(-1), r.force.reshape(-1),
                            r.master_pos.reshape(-1), r.dist]
        self._flat = np.zeros(self.layout.n_flat)
        self._events: collections.deque = collections.deque()
        self.events_capacity = 100_000
        self.files: list[pathlib.Path] = []
        self.error: str | None = None
        self.records = 0
        self.events_written = 0
        self.events_dropped = 0
        self.bytes = 0
        self.cpu_s = 0.0               # CPU time of the writer thread (when it has finished)
        self._writer = None
        self._file: _File | None = None
        self._part_t0: float | None = None
        self._next_loop_t: float | None = None
        self._stop = threading.Event()
        self._closing = threading.Lock()
        self._closed = False
        try:
            self._open_part()        # the first file opens now: a path that cannot be written fails here
        except Exception as exc:
            if self.server is not None:
                self.server.stop()
            bridge.taps.remove(self.tap)   # no reader will ever take from it: the loop would fill it for nothing
            raise RecordingError(f"cannot write {self.files[-1] if self.files else self.path}: "
                                 f"{_describe(exc)}") from None
        bridge.log.add_sink(self.put_event)
        self._thread = threading.Thread(target=self._run, name="mcap recorder", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ the loop's side
    def put_event(self, ev) -> None:
        """The event sink: queue the event (no encoding, no I/O)."""
        if self.error is not None or self._stop.is_set():
            return
        if len(self._events) >= self.events_capacity:
            self.events_dropped += 1
            return
        self._events.append(ev)

    # ------------------------------------------------------------------ the writer thread
    def _run(self) -> None:
        c0 = time.thread_time()
        try:
            while True:
                stopping = self._stop.wait(self.interval_s)
                while self.error is None:
                    try:
                        n = self._drain(self.burst)
                    except Exception as exc:     # any failure: stop recording, the loop goes on
                        self._failed(exc)
                        break
                    if n < self.burst:
                        break
                    # the GIL: a short burst, then a real sleep, so the loop thread waking at its
                    # deadline waits for at most one burst, not for a whole batch
                    time.sleep(self.pause_s)
                if stopping:
                    return
        finally:
            self.cpu_s = time.thread_time() - c0

    def _drain(self, limit: int | None = None) -> int:
        """Write up to ``limit`` cycle records and the queued events; the records written."""
        L = self.layout
        frame, flat, fixed = L.frame, self._flat, self._fixed_ch
        done = 0
        for rec in self.reader.take(limit):
            done += 1
            if self._part_t0 is None:
                self._part_t0 = rec.t
            elif (self.split_s is not None and rec.t - self._part_t0 >= self.split_s) or \
                    (self.split_bytes is not None and self._file.n >= self.split_bytes):
                self._next_part(rec.t)
            ns = self._ns(rec.t)
            sec, nsec = divmod(ns, 1_000_000_000)
            np.concatenate(self._rec_arrays, out=flat)
            fb = frame.fill(flat, sec, nsec)
            for ch, (a, b) in zip(fixed, frame.spans):
                ch.log(fb[a:b], ns)
            L.cycle.set_stamp(sec, nsec)     # last: a reader that finds it has the cycle's others (salvage)
            self._cycle_ch.log(L.cycle_bytes(rec), ns)
            self.records += 1
            if self._file.error is not None:
                raise self._file.error
            if self._next_loop_t is None or rec.t >= self._next_loop_t:
                self._next_loop_t = rec.t + 1.0
                self._loop_timing(ns)
        self._write_events()
        if self._file.error is not None:
            raise self._file.error
        return done

    def _write_events(self) -> None:
        from foxglove.messages import Log, LogLevel, Timestamp

        levels = {Level.INFO: LogLevel.Info, Level.WARNING: LogLevel.Warning, Level.FAULT: LogLevel.Error}
        q = self._events
        while q:
            ev = q.popleft()
            ns = self._ns(ev.t)
            msg = Log(timestamp=Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000),
                      level=levels.get(ev.level, LogLevel.Unknown), message=f"{ev.code.value}: {ev.message}",
                      name=ev.source, file=f"cycle {ev.cycle}", line=0)
            self._events_ch.log(msg, log_time=ns)
            self.events_written += 1

    def _loop_timing(self, ns: int) -> None:
        if self._stats is None:
            return
        st = self._stats()
        window = 1000
        s = st.window_summary(window)
        s.update(taken=self.reader.taken, missed=self.reader.missed)
        self._loop_ch.log(s, log_time=ns)

    def _ns(self, t: float) -> int:
        # integer offset: (t + offset) as one float64 of ~1.8e9 s would keep only 0.24 us steps
        return self._offset_ns + int(round(t * 1e9))

    def _open_part(self) -> None:
        import foxglove
        from foxglove.mcap import MCAPCompression, MCAPWriteOptions

        split = self.split_bytes is not None or self.split_s is not None
        path = part_path(self.path, len(self.files)) if split else self.path
        self._file = _File(path, self._fail)
        self.files.append(path)
        opts = MCAPWriteOptions(compression=MCAPCompression.Zstd, chunk_size=self.chunk_size, profile=PROFILE,
                                compression_threads=0)
        self._writer = foxglove.open_mcap(self._file, context=self.ctx, writer_options=opts)
        now = time.time_ns()
        self._writer.write_metadata(META_NAME, {**self._meta, "part": str(len(self.files) - 1)})
        if self._workcell is not None:
            self._writer.attach(log_time=now, create_time=now, name="workcell.json", media_type="application/json",
                                data=self._workcell)
        if self._file.error is not None:
            raise self._file.error

    def _close_part(self) -> None:
        w, f = self._writer, self._file
        self._writer = None
        if w is not None:
            try:
                w.close()
            finally:
                f.close()
                self.bytes += f.n
        if f is not None and f.error is not None:
            raise f.error

    def _next_part(self, t: float) -> None:
        self._close_part()
        self._part_t0 = t
        self._open_part()

    def _failed(self, exc: BaseException) -> None:
        self.error = _describe(exc)
        try:
            self._close_part()
        except Exception:
            pass
        self._events.clear()
        post = getattr(self._bridge, "post", None)
        if post is not None:
            post(Level.WARNING, "recorder", Code.RECORDER_ERROR,
                 f"recording stopped ({self.files[-1] if self.files else self.path}): {self.error}; "
                 f"teleoperation goes on")

    # ------------------------------------------------------------------ shutdown
    def close(self, timeout: float | None = 10.0) -> bool:
        """Write what the tap and the event queue still hold, finish the file, stop the server.
        False if the writer thread did not finish within ``timeout`` s (or another close is
        under way); True once done (again on later calls)."""
        if self._closed:
            return True
        if not self._closing.acquire(blocking=False):
            return False
        try:
            self._stop.set()
            self._thread.join(timeout)
            if self._thread.is_alive():
                return False
            if self.error is None:
                try:
                    self._write_events()      # events emitted after the last drain (shutdown)
                    self._close_part()
                except Exception as exc:
                    self.error = _describe(exc)
            if self.server is not None:
                try:
                    self.server.stop()
                except Exception:
                    pass
            self._closed = True
            return True
        finally:
            self._closing.release()

    def status(self) -> dict:
        return {"files": [str(p) for p in self.files], "records": self.records, "missed": self.reader.missed,
                "events": self.events_written, "events_dropped": self.events_dropped,
                "bytes": self.bytes, "error": self.error,
                "foxglove": None if self.server is None else f"ws://127.0.0.1:{self.server.port}"}


def _describe(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.errno is not None:
        return f"{exc.strerror or errno.errorcode.get(exc.errno, exc.errno)} (errno {errno.errorcode.get(exc.errno, exc.errno)})"
    return f"{type(exc).__name__}: {exc}"


def _plain(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return str(x)


# ----------------------------------------------------------------------------- reading
class RecordingError(ValueError):
    """A file that is not a readable teleop-bridge recording (the message says which and why)."""


class Recording:
    """What ``read`` gives: the workcell, the names, the events and a ``Recorder`` filled with the
    recorded cycles (the same arrays as the in-memory recorder of a run)."""

    def __init__(self, files, meta: dict, workcell, recorder: Recorder, events: list[dict], pairs, robots, rows):
        self.files = files
        self.meta = meta
        self.workcell = workcell
        self.recorder = recorder
        self.events = events
        self.pairs = pairs
        self.robots = robots
        self.rows = rows
        self.name = (meta.get("scenario") or (workcell.name if workcell is not None else None) or "workcell")
        self._scene = None
        self._qp = None
        self.notes: list[str] = []     # what salvage had to leave out

    @property
    def scene(self):
        """The controller's scene rebuilt from the recorded workcell."""
        if self._scene is None:
            from . import assemble as A

            self._scene = A.build_scene(self.workcell)
        return self._scene

    @property
    def qp(self):
        if self._qp is None:
            self._qp = self.scene.make_qp(dt=self.workcell.loop.period_s)
        return self._qp


def _parts_of(path: pathlib.Path) -> list[pathlib.Path]:
    m = re.fullmatch(r"(.*)-(\d{4})(\.mcap)", path.name)
    if not m:
        return [path]
    found = sorted(path.parent.glob(f"{glob_escape(m.group(1))}-[0-9][0-9][0-9][0-9]{m.group(3)}"))
    return found or [path]


def glob_escape(s: str) -> str:
    import glob

    return glob.escape(s)


def _summary_meta(reader, path) -> dict:
    for rec in reader.iter_metadata():
        if rec.name == META_NAME:
            return dict(rec.metadata)
    raise RecordingError(f"{path}: not a teleop-bridge recording (no '{META_NAME}' metadata)")


_READ_ERRORS = (OSError, ValueError, EOFError, struct.error, KeyError, IndexError)


def _stream(f: pathlib.Path):
    """The records of ``f`` in file order (the stream reader raises at the first damage)."""
    from mcap.stream_reader import StreamReader

    with open(f, "rb") as fh:
        yield from StreamReader(fh, emit_chunks=False).records


def read(paths, salvage: bool = False) -> Recording:
    """Read one recording: a file, a part of a split recording (its sibling parts with the same
    recording id are read too), several parts, or a folder of parts. ``RecordingError`` for a
    missing, truncated or foreign file. ``salvage``: a file without its footer (the process was
    killed, the disk filled up) is read in file order up to the damage instead, the cycles that
    were written whole are kept, and ``Recording.notes`` says so."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    from mcap.records import Channel as ChannelRecord, Message as MessageRecord, Metadata as MetadataRecord

    errors = (McapError,) + _READ_ERRORS
    if isinstance(paths, (str, pathlib.Path)):
        paths = [paths]
    files: list[pathlib.Path] = []
    for p in map(pathlib.Path, paths):
        if p.is_dir():
            files += sorted(p.glob("*.mcap"))
        elif not p.exists():
            raise RecordingError(f"{p}: no such file")
        else:
            files += [q for q in _parts_of(p) if q not in files]
    if not files:
        raise RecordingError(f"{', '.join(map(str, paths))}: no .mcap files")
    parts, damaged, notes = [], set(), []
    for f in files:
        try:
            with open(f, "rb") as fh:
                if fh.read(len(MAGIC)) != MAGIC:
                    raise RecordingError(f"{f}: not an MCAP file (it does not start with the MCAP magic bytes)")
                fh.seek(0)
                r = make_reader(fh)
                if r.get_summary() is None:
                    raise EOFError("no summary section")
                meta = _summary_meta(r, f)
                parts.append((f, meta))
        except RecordingError:
            raise
        except errors as exc:
            if not salvage:
                raise RecordingError(f"{f}: truncated or corrupt MCAP file ({_describe(exc)}); "
                                     f"--salvage reads what it holds") from None
            meta = None
            try:
                for rec in _stream(f):
                    if isinstance(rec, MetadataRecord) and rec.name == META_NAME:
                        meta = dict(rec.metadata)
                        break
            except errors:
                pass
            if meta is None:
                raise RecordingError(f"{f}: truncated or corrupt MCAP file, and no '{META_NAME}' metadata before "
                                     f"the damage ({_describe(exc)})") from None
            damaged.add(f)
            parts.append((f, meta))
    ids = {m.get("recording_id") for _, m in parts}
    if len(ids) > 1:
        first = parts[0][1].get("recording_id")
        parts = [(f, m) for f, m in parts if m.get("recording_id") == first]
    parts.sort(key=lambda fm: int(fm[1].get("part", "0")))
    meta0 = parts[0][1]
    try:
        robots = json.loads(meta0["robots"])
        joints = json.loads(meta0["joints"])
        pairs = [tuple(p) for p in json.loads(meta0["pairs"])]
        rows = json.loads(meta0["rows"])
        run_meta = json.loads(meta0.get("meta", "{}"))
    except (KeyError, ValueError) as exc:
        raise RecordingError(f"{parts[0][0]}: the '{META_NAME}' metadata is incomplete ({exc})") from None
    wc = None
    if "workcell" in meta0:
        from . import workcell as W

        try:
            wc = W.parse(json.loads(meta0["workcell"]), f"{parts[0][0]}:workcell.json",
                         base_dir=pathlib.Path(meta0.get("base_dir", ".")))
        except W.ConfigError as exc:
            raise RecordingError(f"the recorded workcell cannot be rebuilt here: {exc}") from None
    nj = [len(j) for j in joints]
    cols = []
    a = 0
    for n in nj:
        cols.append(slice(a, a + n))
        a += n
    R, P, m = len(robots), len(pairs), len(rows)

    def messages(topics):
        """(topic, message) of every part for ``topics``; a damaged part in file order."""
        wanted = set(topics)
        for f, _ in parts:
            if f in damaged:
                chans = {}
                try:
                    for rec in _stream(f):
                        if isinstance(rec, ChannelRecord):
                            chans[rec.id] = rec.topic
                        elif isinstance(rec, MessageRecord) and chans.get(rec.channel_id) in wanted:
                            yield chans[rec.channel_id], rec
                except errors:
                    pass
                continue
            try:
                with open(f, "rb") as fh:
                    for _, ch, msg in make_reader(fh).iter_messages(topics=topics):
                        yield ch.topic, msg
            except errors as exc:
                raise RecordingError(f"{f}: truncated or corrupt MCAP file ({_describe(exc)})") from None

    # first pass: the cycles (their log times index every other channel)
    times, cyc = [], []
    for _, msg in messages(["/teleop_bridge/cycle"]):
        times.append(msg.log_time)
        cyc.append(msg.data)
    every = decimation(len(times))
    keep = np.arange(0, len(times), every)
    rec = Recorder.of_shape(sum(nj), R, P, m, max(1, len(keep)), cols=cols)   # every == 1: decimated here
    ts = np.array(times, dtype=np.int64)[keep]
    for i, j in enumerate(keep):
        _decode_cycle(cyc[j], rec, i, P)
    rec.n = len(keep)
    del cyc
    topics = {}
    for r, name in enumerate(robots):
        topics[f"/{name}/measured_js"] = ("measured", r)
        topics[f"/{name}/setpoint_js"] = ("setpoint", r)
        topics[f"/{name}/desired_cp"] = ("desired", r)
    for p, (_, master) in enumerate(pairs):
        topics[f"/{master}/servo_cf"] = ("force", p)
        topics[f"/{master}/measured_cp"] = ("master_pos", p)
    topics["/teleop_bridge/constraints"] = ("dist", 0)
    events = []
    for topic, msg in messages(list(topics) + ["/teleop_bridge/events"]):
        if topic == "/teleop_bridge/events":
            events.append(_decode_log(msg.data))
            continue
        i = int(np.searchsorted(ts, msg.log_time))
        if i >= len(ts) or ts[i] != msg.log_time:
            continue    # a decimated cycle, or one whose cycle message was not written
        kind, k = topics[topic]
        try:
            _decode_into(kind, k, msg.data, rec, i, cols, m)
        except (struct.error, ValueError, IndexError) as exc:
            raise RecordingError(f"{topic}: a message that is not what the schema says ({exc})") from None
    # a damaged file keeps whole cycles only: the writer logs a cycle's message on
    # /teleop_bridge/cycle after all its others, and the stream reader stops at the first damage
    notes = [f"{', '.join(map(str, sorted(damaged)))}: no MCAP footer (not closed: a killed process or a full "
             f"disk); read in file order up to the damage: {len(ts)} whole cycles"] if damaged else []
    out = Recording([f for f, _ in parts], {**run_meta, "d_safe": json.loads(meta0.get("d_safe", "[]"))},
                    wc, rec, events, pairs, robots, rows)
    out.notes = notes
    return out


def _f64(data: bytes, off: int, n: int) -> tuple[np.ndarray, int]:
    """``n`` float64s at ``off`` (aligned to 8 bytes of the body, which starts at byte 4)."""
    if n:
        off += (-(off - 4)) % 8
    return np.frombuffer(data, dtype="<f8", count=n, offset=off), off + 8 * n


def _skip_header(data: bytes) -> int:
    (length,) = struct.unpack_from("<I", data, 12)
    return 16 + length


def _decode_into(kind: str, k: int, data: bytes, rec: Recorder, i: int, cols, m: int) -> None:
    if kind in ("measured", "setpoint"):
        from drivers.crtk_zenoh.cdr import JointState

        js = JointState.decode(data)
        if kind == "measured":
            rec.q_meas[i, cols[k]] = js.position
        else:
            rec.q_cmd[i, cols[k]] = js.position
            rec.qdot[i, cols[k]] = js.velocity
        return
    off = _skip_header(data)
    if kind == "desired":
        v, _ = _f64(data, off, 7)
        rec.t_d[i, k] = v[:3]
        rec.r_d[i, k, 0] = v[6]
        rec.r_d[i, k, 1:] = v[3:6]
    elif kind == "force":
        v, _ = _f64(data, off, 6)
        rec.force[i, k] = v[:3]
    elif kind == "master_pos":
        v, _ = _f64(data, off, 3)
        rec.master_pos[i, k] = v
    elif kind == "dist":
        v, _ = _f64(data, off, m)
        rec.dist[i] = v


def _decode_cycle(data: bytes, rec: Recorder, i: int, P: int) -> None:
    off = _skip_header(data)
    t, off = _f64(data, off, 1)
    cycle, step_us, iters, ok = struct.unpack_from("<Qdi?", data, off)
    off += struct.calcsize("<Qdi?")
    state = np.frombuffer(data, dtype=np.uint8, count=P, offset=off)
    off += P
    strings = []
    for _ in range(2):
        off += (-(off - 4)) % 4
        (n,) = struct.unpack_from("<I", data, off)
        strings.append(data[off + 4:off + 4 + n - 1].decode())
        off += 4 + n
    rec.t[i] = t[0]
    rec.state[i] = state
    rec.step_us[i] = step_us
    rec.qp_ok[i] = ok
    rec.qp_daqp[i] = strings[1] == "daqp"


def _decode_log(data: bytes) -> dict:
    """A foxglove.Log message (protobuf) as ``{t, level, source, code, message}`` (just the
    fields written here: a minimal protobuf reader)."""
    fields = {}
    pos = 0

    def varint():
        nonlocal pos
        out = shift = 0
        while True:
            b = data[pos]
            pos += 1
            out |= (b & 0x7F) << shift
            shift += 7
            if not b & 0x80:
                return out

    while pos < len(data):
        key = varint()
        num, wt = key >> 3, key & 7
        if wt == 0:
            fields[num] = varint()
        elif wt == 2:
            n = varint()
            fields[num] = data[pos:pos + n]
            pos += n
        elif wt == 1:
            pos += 8
        elif wt == 5:
            pos += 4
        else:
            break
    msg = fields.get(3, b"").decode()
    code, _, text = msg.partition(": ")
    level = {1: "debug", 2: "info", 3: "warning", 4: "fault", 5: "fault"}.get(fields.get(2, 0), "unknown")
    return {"level": level, "source": fields.get(4, b"").decode(), "code": code, "message": text,
            "where": fields.get(5, b"").decode()}
