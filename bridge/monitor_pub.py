"""Remote monitoring over zenoh: a publisher thread that owns its own zenoh session.

The loop never encodes or sends anything for monitoring. In its publish phase it copies every
``every``-th cycle record into a ``bridge.tap.CycleTap`` (no lock, no allocation) and its event
sink appends each event to a bounded deque (``put_event``: O(1), never blocks). This thread
takes those copies and publishes, as JSON (README, "Watch a bridge remotely"):

- ``{prefix}{name}/telemetry`` at ``telemetry_hz``: desired and measured tool poses (measured
  from ``q_meas`` on kinematics *cloned* for this thread: the loop's pinocchio ``Data`` is never
  touched here), joint setpoints and encoders, constraint distances and margins, master forces;
- ``{prefix}{name}/status`` at ``status_hz``: the state per pair, the fault, loop statistics over
  the last cycles, device health, the QP's status, the publisher's own counters;
- ``{prefix}{name}/events``: each event as it happens;
- a queryable ``{prefix}{name}/config`` answering the effective workcell (JSON);
- the liveliness token ``{prefix}{name}/alive`` (monitors see a bridge come and go).

A failure of zenoh (the session cannot be opened, a put raises) never reaches the loop: the
publisher stops, says why in a ``monitor_error`` event (posted to the bridge, emitted by the loop
in its next cycle) and the run goes on. Non-finite numbers become ``null`` in the JSON.

Start the publisher (``start``) before the real-time settings are applied: a thread inherits the
scheduling policy and CPU affinity of the thread that creates it, and zenoh's own threads those
of the thread that opens the first session; none of them may run at FIFO priority on the loop's
CPU. ``run_workcell`` does that; the service entry point calls ``start_monitoring`` the same way.
"""
from __future__ import annotations

import collections
import json
import math
import threading
import time
from typing import Callable

import numpy as np
import orjson
import pinocchio as pin

from controllers.quaternion import from_rotation

from .events import Code, Level
from .pair import TeleopState

__all__ = ["MonitorPublisher", "start_monitoring", "keys_for", "encode", "SCHEMA_VERSION", "STATUS_WINDOW"]

SCHEMA_VERSION = 1
STATUS_WINDOW = 1000      # cycles the status's loop statistics are taken over (1 s at 1 kHz)
TAP_SLOTS = 64            # records the tap holds for this thread (about 1 s at 50 Hz)
RECENT_EVENTS = 10        # the last events, repeated in every status (a monitor that joins late sees them)
GUARD_S = 150e-6          # s: no piece of work starts this close before the loop's next wake-up
PIECE_MIN_S = 100e-6      # s: an idle window shorter than this is not waited for
TAKE_LIMIT = 8            # records published per tick at most (a slow network drops, never queues)


def keys_for(prefix: str, name: str) -> dict[str, str]:
    """The zenoh keys of bridge ``name`` under ``prefix`` (``teleop_bridge/``)."""
    base = f"{prefix}{name}/"
    return {k: base + k for k in ("status", "events", "telemetry", "config", "alive")}


_ORJSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY


def encode(obj) -> bytes:
    """A payload as JSON bytes: orjson (about 5 us for a telemetry sample, against 40-70 us for
    ``json.dumps`` of the same as lists; both hold the GIL throughout), numpy arrays as arrays,
    nan and inf as ``null`` (JSON has no NaN)."""
    return orjson.dumps(obj, option=_ORJSON_OPTIONS)


def _num(x: float):
    """A JSON number, or None for nan/inf."""
    x = float(x)
    return x if math.isfinite(x) else None


def _state_name(v: int) -> str:
    try:
        return TeleopState(int(v)).name
    except ValueError:
        return f"UNKNOWN({int(v)})"


class MonitorPublisher:
    """Publishes one bridge's monitoring keys from its own thread (see the module docstring).

    ``bridge``: the ``Bridge``; ``runner``: its ``Runner`` (loop statistics; may be None);
    ``workcell``: the effective configuration (answered on ``/config``); ``zenoh_section``: the
    session's settings (``drivers.crtk_zenoh.settings.ZenohSection``); ``open_session``: replaces
    ``zenoh.open(zenoh_config(section))`` (tests)."""

    def __init__(self, bridge, runner, workcell, name: str, zenoh_section, *, prefix: str = "teleop_bridge/",
                 telemetry_hz: float = 50.0, status_hz: float = 4.0, event_queue: int = 10_000,
                 base_dir=None, open_session: Callable[[], object] | None = None, align_to_loop: bool = True):
        if not (telemetry_hz > 0.0 and status_hz > 0.0):
            raise ValueError("telemetry_hz and status_hz must be > 0")
        self.bridge = bridge
        self.runner = runner
        self.name = name
        self.prefix = prefix
        self.keys = keys_for(prefix, name)
        self.section = zenoh_section
        self.base_dir = base_dir
        self._open_session = open_session
        # Each piece of work (a payload built, a payload encoded) starts in the loop's idle part
        # of its period, after its usual (median) step and not within GUARD_S of its next deadline:
        # the GIL is then free, and a piece that holds it (FK, json.dumps) rarely delays a wake-up.
        self.align_to_loop = bool(align_to_loop)
        self._busy_s = 0.5 * bridge.dt      # where the loop's step usually ends in its period (median)
        self.idle_waits = 0
        self.pieces_us = np.zeros(4096)     # CPU time of the last pieces of work (each holds the GIL)
        self.piece_windows = np.zeros((4096, 2))
        self._npieces = 0
        period = bridge.dt
        self.every = max(1, int(round(1.0 / (telemetry_hz * period))))
        self.telemetry_period_s = self.every * period     # loop time between two telemetry samples
        self.tick_s = min(1.0 / telemetry_hz, 1.0 / status_hz, 0.05)
        self.status_period_s = 1.0 / status_hz
        self.tap = bridge.add_tap(slots=TAP_SLOTS, every=self.every)
        self.reader = self.tap.reader()           # telemetry: every record, in order
        self.status_reader = self.tap.reader()    # status: the newest (latest() skips; its own reader)
        self._events: collections.deque = collections.deque()
        self.event_capacity = int(event_queue)
        bridge.log.add_sink(self.put_event)
        # kinematics for the measured poses: clones, never the loop's (their own pinocchio Data)
        self.kins = [k.clone() for k in bridge.kins]
        self.cols = list(bridge.qp.cols)
        self.robot_names = [k.name for k in bridge.kins]
        self.pair_names = [pr.name for pr in bridge.pairs]
        self.pair_devices = [(pr.master.name, bridge.kins[pr.robot].name) for pr in bridge.pairs]
        self.recent: collections.deque = collections.deque(maxlen=RECENT_EVENTS)   # for late-joining monitors
        self.rows = self._constraint_rows(bridge.qp)
        kept = [j for j, r in enumerate(self.rows) if r[3]]      # the reported rows
        self._row_idx = np.array(kept, dtype=int)
        self._row_info = [self.rows[j][:3] for j in kept]
        self._row_d_safe = np.array([self.rows[j][2] for j in kept])
        # margin >= 0 while a constraint holds: d - d_safe (restricted zone), d_safe - d (safe zone)
        self._row_sign = np.array([1.0 if self.rows[j][1] == "restricted" else -1.0 for j in kept])
        self.config_json = self._config_json(workcell)
        self.devices = [("slave", d) for d in bridge.slaves] + [("master", pr.master) for pr in bridge.pairs]
        # counters (read by tests and the status)
        self.telemetry_sent = 0
        self.status_sent = 0
        self.events_sent = 0
        self.events_dropped = 0
        self.queries_answered = 0
        self.query_errors = 0
        self.publish_us_max = 0.0          # the longest telemetry build + put, in this thread
        self.error: str | None = None      # why the publisher stopped (None: running or closed)
        self.session = None
        self._pubs: dict = {}
        self._token = None
        self._queryable = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False
        self.running = False

    # ------------------------------------------------------------------ the loop's side
    def put_event(self, event) -> None:
        """The event sink (runs in the cycle): queue ``event`` (O(1)); count it if the queue is
        full or the publisher has stopped."""
        if not self.running or len(self._events) >= self.event_capacity:
            self.events_dropped += 1
            return
        self._events.append(event)

    # ------------------------------------------------------------------ start and stop
    def start(self) -> bool:
        """Open the session, declare the keys, start the thread. False (and a ``monitor_error``
        event) if zenoh could not be set up: the bridge runs on without monitoring."""
        try:
            self.session = self._open()
            z = self.session
            for k in ("status", "events", "telemetry"):
                self._pubs[k] = z.declare_publisher(self.keys[k])
            import zenoh

            self._queryable = z.declare_queryable(self.keys["config"], zenoh.handlers.FifoChannel(64))
            self._token = z.liveliness().declare_token(self.keys["alive"])
        except Exception as exc:
            self.error = f"{type(exc).__name__}: {exc}"
            self._close_session()
            self.bridge.emit(Level.WARNING, "monitor", Code.MONITOR_ERROR,
                             f"remote monitoring not started: {self.error}; the bridge runs without it")
            return False
        self.running = True
        self._thread = threading.Thread(target=self._run, name="monitor publisher", daemon=True)
        self._thread.start()
        return True

    def _open(self):
        if self._open_session is not None:
            return self._open_session()
        import zenoh

        from drivers.crtk_zenoh.session import zenoh_config

        return zenoh.open(zenoh_config(self.section, self.base_dir))

    def close(self, timeout: float = 5.0) -> bool:
        """Publish what is queued, undeclare the token (monitors see the bridge gone), close the
        session, join the thread. False if the thread did not end within ``timeout`` s."""
        if self._closed:
            return True
        self._stop.set()
        ok = True
        if self._thread is not None:
            self._thread.join(timeout)
            ok = not self._thread.is_alive()
        if ok:
            self._closed = True
            self.running = False
            self._close_session()
        self.bridge.drain_posted()   # after the loop: a monitor_error posted late is still logged
        return ok

    def _close_session(self) -> None:
        z, self.session = self.session, None
        for obj in (self._token, self._queryable, *self._pubs.values()):
            try:
                if obj is not None:
                    obj.undeclare()
            except Exception:
                pass
        self._token, self._queryable, self._pubs = None, None, {}
        if z is not None:
            try:
                z.close()
            except Exception:
                pass

    def summary(self) -> dict:
        """The publisher's counters (for the run summary)."""
        return {"keys": dict(self.keys), "running": self.running, "error": self.error,
                "telemetry_every_cycles": self.every, "telemetry_sent": self.telemetry_sent,
                "records_missed": self.reader.missed, "status_sent": self.status_sent,
                "events_sent": self.events_sent, "events_dropped": self.events_dropped,
                "config_queries": self.queries_answered, "publish_us_max": round(self.publish_us_max, 1),
                "idle_waits": self.idle_waits, "gil_piece_cpu_us": self._pieces_summary()}

    def _pieces_summary(self) -> dict | None:
        n = min(self._npieces, len(self.pieces_us))
        if n == 0:
            return None
        x = self.pieces_us[:n]
        return {"pieces": int(self._npieces), "median": round(float(np.median(x)), 1),
                "p99": round(float(np.percentile(x, 99)), 1), "max": round(float(x.max()), 1)}

    def __enter__(self) -> "MonitorPublisher":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ the publisher thread
    def _run(self) -> None:
        next_status = 0.0
        try:
            while True:
                stopping = self._stop.wait(self.tick_s)
                self._send_events()
                self._send_telemetry()
                self._answer_queries()
                now = time.monotonic()
                if now >= next_status or stopping:
                    next_status = now + self.status_period_s
                    self._send_status()
                if stopping:
                    self._send_events()
                    return
        except Exception as exc:   # zenoh failed (or a bug here): stop publishing, never the loop
            self.error = f"{type(exc).__name__}: {exc}"
            self.running = False
            self.bridge.post_event(Level.WARNING, "monitor", Code.MONITOR_ERROR,
                                   f"remote monitoring stopped: {self.error}; teleoperation continues")
            self._close_session()

    def _put(self, key: str, obj: dict) -> None:
        c0, w0 = self._start_piece()
        text = encode(obj)
        self._piece(c0, w0)
        self._pubs[key].put(text)          # zenoh's put releases the GIL while it sends

    def _piece(self, c0: float, w0: float) -> None:
        """Record a piece of work that held the GIL throughout: its CPU time (us) and, on the
        loop's clock, when it ran (``w0`` to now; the bench matches them with the loop's wake-ups)."""
        i = self._npieces % len(self.pieces_us)
        self.pieces_us[i] = (time.thread_time() - c0) * 1e6
        self.piece_windows[i] = (w0, self._now())
        self._npieces += 1

    def _now(self) -> float:
        return self.runner.clock.now() if self.runner is not None else time.monotonic()

    def _start_piece(self) -> tuple[float, float]:
        """Wait for the loop's idle window; then the CPU and clock times the piece starts at."""
        self._idle()
        return time.thread_time(), self._now()

    def piece_log(self) -> np.ndarray:
        """(start, end) on the loop's clock of the last pieces of work, oldest first."""
        n, cap = self._npieces, len(self.piece_windows)
        if n <= cap:
            return self.piece_windows[:n].copy()
        i = n % cap
        return np.concatenate((self.piece_windows[i:], self.piece_windows[:i]))

    def _idle(self) -> None:
        """Wait (GIL released) until the loop is in the idle part of its period (real clock)."""
        r = self.runner
        if not self.align_to_loop or r is None or r.clock.simulated or r.scheduler.t0 is None:
            return
        period, t0, clock = r.scheduler.period_s, r.scheduler.t0, r.clock
        start, end = min(self._busy_s, period), period - GUARD_S
        if end - start < PIECE_MIN_S:
            return
        for _ in range(3):
            phase = (clock.now() - t0) % period
            if start - 5e-6 <= phase <= end:   # (5 us: float rounding of the phase)
                return
            self.idle_waits += 1
            time.sleep(start - phase if phase < start else period - phase + start)

    def _send_events(self) -> None:
        q = self._events
        while q:
            ev = q.popleft()
            d = ev.as_dict()
            d["bridge"] = self.name
            self.recent.append(d)
            self._put("events", d)
            self.events_sent += 1

    def _send_telemetry(self) -> None:
        for rec in self.reader.take(limit=TAKE_LIMIT):
            t0 = time.perf_counter()
            c0, w0 = self._start_piece()
            msg = self.telemetry_of(rec)
            self._piece(c0, w0)
            self._put("telemetry", msg)
            self.telemetry_sent += 1
            self.publish_us_max = max(self.publish_us_max, (time.perf_counter() - t0) * 1e6)
        # a slow network: skip to the newest (what is left behind is counted by the reader as missed)
        if self.reader.pending() > TAP_SLOTS // 2:
            self.reader.missed += self.reader.pending()
            self.reader.next = self.tap.seq

    def _answer_queries(self) -> None:
        if self._queryable is None:
            return
        while True:
            q = self._queryable.try_recv()
            if q is None:
                return
            try:
                q.reply(self.keys["config"], self.config_json)
                self.queries_answered += 1
            except Exception:         # a query we cannot answer (its key does not match ours...)
                self.query_errors += 1
            finally:
                try:
                    q.drop()
                except Exception:
                    pass

    def _send_status(self) -> None:
        c0, w0 = self._start_piece()
        loop = self.loop_stats()          # a piece of its own: the percentiles are most of the work
        self._piece(c0, w0)
        c0, w0 = self._start_piece()
        msg = self.status(loop)
        self._piece(c0, w0)
        self._put("status", msg)
        self.status_sent += 1

    # ------------------------------------------------------------------ payloads
    def telemetry_of(self, rec) -> dict:
        """The telemetry payload of one cycle record (measured poses on the cloned kinematics).
        Arrays are views of ``rec`` (this thread's copy) and are encoded before it changes."""
        robots = {}
        for i, (k, s) in enumerate(zip(self.kins, self.cols)):
            q = rec.q_meas[s]
            t_meas = r_meas = None
            if np.isfinite(q).all():
                t_meas, r_meas = self._tip_pose(k, q)
            robots[self.robot_names[i]] = {"t_d": rec.t_d[i], "r_d": rec.r_d[i], "t_meas": t_meas, "r_meas": r_meas,
                                           "q_cmd": rec.q_cmd[s], "q_meas": q}
        norms = np.sqrt(np.einsum("ij,ij->i", rec.force, rec.force)).tolist()
        pairs = {}
        for p, name in enumerate(self.pair_names):
            pairs[name] = {"state": _state_name(rec.state[p]), "force_N": rec.force[p], "force_norm_N": norms[p],
                           "master_pos": rec.master_pos[p]}
        idx = self._row_idx
        d = rec.dist[idx] if rec.dist.size else np.full(len(idx), np.nan)
        margin = (self._row_sign * (d - self._row_d_safe)).tolist()
        d = d.tolist()
        constraints = [{"name": name, "zone": zone, "d": d[j], "d_safe": d_safe, "margin": margin[j]}
                       for j, (name, zone, d_safe) in enumerate(self._row_info)]
        return {"schema": SCHEMA_VERSION, "bridge": self.name, "t": rec.t, "cycle": int(rec.cycle),
                "robots": robots, "pairs": pairs, "constraints": constraints,
                "qp": {"ok": bool(rec.qp_ok), "status": rec.qp_status, "solver": rec.qp_solver,
                       "step_us": rec.qp_step_us, "iterations": int(rec.qp_iterations)}}

    @staticmethod
    def _tip_pose(k, q: np.ndarray):
        """Tip translation and quaternion (w, x, y, z) of clone ``k`` at ``q``: forward kinematics
        and the tip frame only (no Jacobians), in the clone's own pinocchio Data."""
        pin.forwardKinematics(k.model, k.data, q)
        M = pin.updateFramePlacement(k.model, k.data, k.tip_id)
        return M.translation.copy(), from_rotation(M.rotation)

    def status(self, loop: dict | None = None) -> dict:
        """The status payload: from the newest tap record, the bridge's counters and the loop's
        statistics over the last ``STATUS_WINDOW`` cycles (no summary over the whole run here)."""
        b = self.bridge
        rec = self.status_reader.latest()
        pairs = {}
        for p, name in enumerate(self.pair_names):
            master, robot = self.pair_devices[p]
            if rec is None:
                pairs[name] = {"master": master, "robot": robot, "state": "DISABLED", "force_N": None,
                               "force_norm_N": None}
            else:
                f = rec.force[p]
                pairs[name] = {"master": master, "robot": robot, "state": _state_name(rec.state[p]),
                               "force_N": f, "force_norm_N": _num(math.sqrt(float(f @ f)))}
        devices = []
        for kind, d in self.devices:
            st = d.status
            devices.append({"name": d.name, "kind": kind, "lifecycle": d.lifecycle.value, "ok": bool(st.ok), "message": st.message})
        qp = None if rec is None or not rec.qp_status else {
            "ok": bool(rec.qp_ok), "status": rec.qp_status, "solver": rec.qp_solver,
            "step_us": _num(rec.qp_step_us), "iterations": int(rec.qp_iterations)}
        return {"schema": SCHEMA_VERSION, "bridge": self.name, "t": _num(b.now), "cycle": int(b.cycle),
                "state": b.state.name, "fault": b.fault_reason, "pairs": pairs,
                "loop": self.loop_stats() if loop is None else loop,
                "qp": qp, "qp_failures_total": int(b.qp_failures_total), "devices": devices,
                "recent_events": list(self.recent),
                "publisher": {"telemetry_hz": 1.0 / self.telemetry_period_s, "telemetry_sent": self.telemetry_sent,
                              "records_missed": self.reader.missed, "events_sent": self.events_sent,
                              "events_dropped": self.events_dropped}}

    def loop_stats(self) -> dict | None:
        """Counters over the run, lateness and step time over the last cycles (microseconds)."""
        if self.runner is None:
            return None
        st = self.runner.scheduler.stats
        out = {"period_s": self.bridge.dt, "cycles": int(st.cycles), "overruns": int(st.overruns),
               "skipped_slots": int(st.skipped_slots), "window": 0, "lateness_us": None, "step_us": None}
        n = min(int(st.cycles), st.capacity, STATUS_WINDOW)
        if n <= 0:
            return out
        i = st._idx
        idx = np.arange(i - n, i) % st.capacity          # the last n cycles of the ring
        late = st._lateness[idx] / 1e3
        step = st._total[idx] / 1e3
        out["window"] = int(n)
        # one partition per array: median, p99 and max together
        lq = np.percentile(late, (50.0, 99.0, 100.0)).tolist()
        sq = np.percentile(step, (50.0, 99.0, 100.0)).tolist()
        out["lateness_us"] = {"median": lq[0], "p99": lq[1], "max": lq[2]}
        out["step_us"] = {"median": sq[0], "p99": sq[1], "max": sq[2]}
        busy = np.median(np.maximum(late, 0.0) + step) * 1e-6
        self._busy_s = float(busy) if math.isfinite(busy) else self._busy_s
        return out

    @staticmethod
    def _constraint_rows(qp) -> list[tuple[str, str, float, bool]]:
        rows = []
        for c in qp.constraints:
            for r in range(c.rows):
                reported = c.reported_rows is None or r in c.reported_rows
                rows.append((c.names[r], c.zone, float(c.d_safe), reported))
        return rows

    @staticmethod
    def _config_json(workcell) -> str:
        if workcell is None:
            return "null"
        return json.dumps(workcell.model_dump(mode="json"), allow_nan=False)


def bridge_name(wc) -> str:
    """The name a workcell's bridge is published under: its ``name``, else its file's stem."""
    import pathlib

    from . import workcell as W

    if wc.name:
        return wc.name
    src = W.source_of(wc)
    stem = pathlib.Path(src).stem if src and not src.startswith("<") else "teleop-bridge"
    return "".join(ch if ch.isalnum() or ch in "_-." else "_" for ch in stem) or "teleop-bridge"


def start_monitoring(wc, bridge, runner=None, open_session=None) -> MonitorPublisher | None:
    """The workcell's publisher, started (``[monitoring] enabled``), or None. Call it before the
    runner applies the real-time settings (``Runner.run`` does that after start-up); ``close()``
    it after the run. A publisher that could not start is returned too (``running`` False,
    ``error`` says why; a ``monitor_error`` event was emitted)."""
    from . import workcell as W

    m = wc.monitoring
    if not m.enabled:
        return None
    pub = MonitorPublisher(bridge, runner, wc, bridge_name(wc), m.zenoh or wc.zenoh, prefix=m.prefix,
                           telemetry_hz=m.telemetry_hz, status_hz=m.status_hz, event_queue=m.event_queue,
                           base_dir=W.base_dir_of(wc), open_session=open_session)
    pub.start()
    return pub
