"""Runs a ``Bridge`` on a clock: start devices, enable, loop at a fixed period, shut down.

The same code runs on the real clock (the service, ``--realtime``) and on the simulated clock
(tests and scenarios, deterministic and faster than real time). ``SignalStop`` turns SIGTERM and
SIGINT into an orderly stop of a run.
"""
from __future__ import annotations

import logging
import os
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Sequence

from drivers.base import MasterCommand

from .clock import RealClock, SimClock
from .phase import PhaseLock
from .events import Code, Level
from .realtime import RealtimeSettings, apply as apply_realtime
from .scheduler import Scheduler
from .sdnotify import Notifier
from .teleop import Bridge

log = logging.getLogger("teleop_bridge")
# Simulated runs start their clock here, not at 0: a stamp of 0 means "no valid data" (CRTK).
SIM_START_S = 1.0


@dataclass
class LoopConfig:
    period_s: float = 0.001
    overrun_fault_count: int = 10
    realtime: RealtimeSettings = field(default_factory=RealtimeSettings)
    simulated: bool = True
    align_to: str | None = None         # a master's name: the phase follows its stream (bridge.phase)
    align_age_s: float = 0.0007


class Runner:
    """Owns the loop of one bridge and times it (ros2_control's controller manager): the
    scheduler calls, each cycle, ``bridge.read``, ``update``, ``write`` and ``publish``, each
    timed as a named phase (``scheduler.PHASES``; ``update`` laps its own five, the
    ``scheduler.CONTROL_PHASES``). ``actions`` are (time, callable(bridge)) pairs
    run at the first cycle at or after their time (operator commands in scripts and tests)."""

    def __init__(self, bridge: Bridge, loop: LoopConfig, clock=None):
        self.bridge = bridge
        self.loop = loop
        self.clock = clock or (SimClock(start=SIM_START_S) if loop.simulated else RealClock())
        self.scheduler = Scheduler(self.clock, loop.period_s, loop.overrun_fault_count,
                                   stats_capacity=200_000)
        self.scheduler.on_overrun_storm = bridge.on_overrun_storm
        self.phase_lock: PhaseLock | None = None
        self._align_pair = None
        if loop.align_to is not None:
            pair = next((pr for pr in bridge.pairs if pr.master.name == loop.align_to), None)
            if pair is None:
                raise ValueError(f"loop.align_to: no pair with master {loop.align_to!r}")
            self.phase_lock = PhaseLock(loop.period_s, loop.align_age_s)
            self.scheduler.phase_shift = self.phase_lock.shift
            self._align_pair = pair
        self.applied = None
        self.applied_settings: dict = {}
        self.t_start = None
        self.stop_reason: str | None = None   # why the last run stopped early (should_stop)
        self.started: bool | None = None      # the last run's start-up: every device active

    def telemetry(self) -> dict:
        """The bridge's snapshot plus the loop's timing statistics (off the hot path)."""
        out = self.bridge.telemetry()
        s = self.scheduler.stats.summary()
        out["loop"] = {"cycles": s["cycles"], "overruns": s["overruns"], "lateness_us": s["lateness_us"],
                       "phases_us": s["phases_us"], "settings": self.applied_settings}
        if self.phase_lock is not None:
            out["loop"]["phase_lock"] = self.phase_lock.summary()
        return out

    def run(self, duration: float | None, actions=(), progress: Callable[[float, float], None] | None = None,
            progress_every_s: float = 0.5, enable: bool = True,
            should_stop: Callable[[], object] | None = None, notifier: Notifier | None = None,
            commands: deque | None = None, stop_if_startup_fails: bool = False):
        """Start the devices, enable (unless ``enable`` is False: then every device is asked to
        disable, as by an operator's disable; or a device did not start: the bridge is then in
        FAULT), loop for ``duration`` s (None:
        until stopped) or until ``should_stop()`` is true (checked before each cycle; a string it
        returns is the reason, e.g. ``"SIGTERM"``, kept in ``stop_reason`` and in a
        ``stop_requested`` event). Then hold (every slave its current setpoint again, every master
        zero force), shut the devices down (``Bridge.shutdown``: zero force, disable, deactivate,
        shut down; then a ``shutdown`` event, the run's last), and restore the real-time settings.
        Returns the loop's ``CycleStats``; ``progress(elapsed, duration)`` is called every
        ``progress_every_s``.

        The service's hooks: ``notifier`` (``sdnotify.Notifier``) gets ``READY=1`` once every
        device is active and the loop is about to start (never if a device failed to start),
        ``WATCHDOG=1`` from the cycle itself (``WatchdogPinger.tick``, at most every
        WatchdogSec/2) and ``STOPPING=1`` when the loop ends. ``commands``: a deque of
        ``callable(bridge)`` that other threads append to (operator requests); the cycle runs
        each at its start, in the loop thread. ``stop_if_startup_fails``: no loop after a failed
        start-up (``stop_reason`` "a device failed to start"; the devices are shut down)."""
        b = self.bridge
        self.stop_reason = None
        # a device that did not start leaves the bridge in FAULT: no enable (the run ends in FAULT)
        self.started = b.startup()
        if not self.started and stop_if_startup_fails:
            self.stop_reason = "a device failed to start"
        if self.started and enable:
            b.enable()
        elif self.started:
            # DISABLED at start is the state an operator's disable leaves: every device asked to
            # disable (a can402 robot's activate ends with its drives in OPERATION ENABLED, power
            # stage on; after a restart by systemd they must not stay energized unasked)
            b.disable_devices()
        tick = None
        if notifier is not None:
            pinger = notifier.pinger()
            tick = pinger.tick if pinger.active else None
        pending = sorted(actions, key=lambda a: a[0])
        t0 = self.clock.now()
        self.t_start = t0
        next_progress = [progress_every_s]
        stats_ref = self.scheduler
        lock, align = self.phase_lock, self._align_pair
        last_seq = [-1]
        wall = time.time

        def step(k: int, now: float) -> bool:
            el = now - t0
            while pending and pending[0][0] <= el:
                _, fn = pending.pop(0)
                fn(b)
            while commands:
                _run_command(b, commands.popleft())
            # read(); update(); write(); publish(): each phase timed by name (update laps its own)
            lap = stats_ref.stats.lap
            w0 = wall() if lock is not None else 0.0
            b.read(k, now)
            lap("read")
            if lock is not None:
                snap = align.snap
                if snap is not None and snap.seq != last_seq[0] and snap.source_stamp > 0.0:
                    last_seq[0] = snap.seq
                    # its age when this cycle's read began (synchronised clocks: a workcell rule)
                    lock.observe(w0 - snap.source_stamp)
            b.update(lap)
            b.write()
            lap("write")
            b.publish()
            lap("publish")
            if tick is not None:
                tick()       # WATCHDOG=1 from the cycle: a loop that stops cycling stops it
            if progress is not None and el >= next_progress[0]:
                next_progress[0] += progress_every_s
                progress(el, duration)
            return True

        if not self.loop.simulated:
            self.applied = apply_realtime(self.loop.realtime, log)
        else:
            # Simulated time needs no privileges, but the loop runs the same way: gc frozen and
            # off (a generation-2 collection over the devices' histories takes tens of ms).
            self.applied = apply_realtime(RealtimeSettings(freeze_gc=self.loop.realtime.freeze_gc), log)
        self.applied_settings = self.applied.as_dict()  # what took effect (restore() undoes it)

        def stop_now() -> bool:
            if self.stop_reason is not None:
                return True
            why = should_stop() if should_stop is not None else None
            if why:
                self.stop_reason = why if isinstance(why, str) else "stop requested"
            return bool(why)

        try:
            if notifier is not None and not self.started:
                notifier.status("a device failed to start (see the log); not ready")
            elif notifier is not None and self.stop_reason is None:
                notifier.ready(f"{len(b.slaves)} slaves and {len(b.pairs)} masters active; teleoperation "
                               + ("enabling" if enable else "DISABLED until an operator enables it"))
            stats = self.scheduler.run(step, duration=duration,
                                       should_stop=stop_now if should_stop is not None or self.stop_reason else None)
        finally:
            try:
                if notifier is not None:
                    notifier.stopping(f"stopping ({self.stop_reason or 'end of the run'}): slaves hold, "
                                      "masters at zero force, devices shut down")
                if self.stop_reason is not None:
                    b.emit(Level.INFO, "bridge", Code.STOP_REQUESTED,
                           f"{self.stop_reason}: stopping the run; slaves hold, masters at zero force")
                self._hold_and_shut_down()
            finally:
                if self.applied is not None:
                    self.applied.restore()
        if progress is not None and self.stop_reason is None:
            progress(duration, duration)
        return stats

    def _hold_and_shut_down(self) -> None:
        b = self.bridge
        try:
            b.safe_state()   # zero joint velocity, zero every master's force
            b.write()        # the slaves get their current setpoint again (hold), masters zero force
        finally:
            b.shutdown()     # zero force once more, then disable, deactivate, shut down
            b.emit(Level.INFO, "bridge", Code.SHUTDOWN, "devices shut down; masters at zero force")


def _run_command(bridge: Bridge, fn) -> None:
    """An operator command in the loop thread; one that raises is an event, never out of the loop."""
    try:
        fn(bridge)
    except Exception as exc:
        bridge.emit(Level.WARNING, "bridge", Code.EXCEPTION, f"operator command failed: {type(exc).__name__}: {exc}")


class SignalStop:
    """SIGTERM and SIGINT, for the duration of a ``with`` block, become an orderly stop.

    Use the instance as ``Runner.run(should_stop=...)``: after the first signal it returns the
    signal's name, so the loop ends before its next cycle and the runner holds the slaves, zeroes
    the masters, shuts the devices down and restores the real-time settings; the caller then writes
    its outputs. A line on stderr says which signal arrived. A second signal exits at once
    (``os._exit(128 + signal number)``: 130 for SIGINT, 143 for SIGTERM, what a shell reports for a
    process killed by that signal), after writing a zero-force ``MasterCommand`` to every master
    given to ``attach``; nothing else is written then (summary, plots, the events not yet on disk),
    and the OS releases the real-time settings (memory locks, the scheduling policy and
    ``/dev/cpu_dma_latency`` die with the process).

    Leaving the block restores the handlers that were there before. Handlers can only be set from
    the main thread; elsewhere the block installs nothing (and ``installed`` is False).
    """

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self, signals: Sequence[int] = SIGNALS, stream=None):
        self.signals = tuple(signals)
        self.stream = stream
        self.reason: str | None = None     # the first signal's name
        self.installed = False
        self._previous: dict[int, object] = {}
        self._masters: list = []
        self._now: Callable[[], float] = time.monotonic
        self._heartbeat: Callable[[], int] = lambda: 0

    def __call__(self) -> str | None:
        """``should_stop``: the first signal's name once one arrived, else None."""
        return self.reason

    def attach(self, masters: Sequence, now: Callable[[], float],
               heartbeat: Callable[[], int] | None = None) -> None:
        """The master devices a second signal zeroes before exiting, the clock ``now`` to stamp
        that write, and where to read the bridge's heartbeat (the write carries the next one)."""
        self._masters = list(masters)
        self._now = now
        if heartbeat is not None:
            self._heartbeat = heartbeat

    def __enter__(self) -> "SignalStop":
        if threading.current_thread() is threading.main_thread():
            for sig in self.signals:
                self._previous[sig] = signal.signal(sig, self._handle)
            self.installed = True
        return self

    def __exit__(self, *exc) -> None:
        for sig, prev in self._previous.items():
            signal.signal(sig, prev if prev is not None else signal.SIG_DFL)
        self._previous.clear()
        self.installed = False

    def zero_masters(self) -> list[str]:
        """Write zero force to every attached master (``write`` never raises); their names."""
        try:
            now, hb = self._now(), self._heartbeat() + 1
        except Exception:
            now, hb = time.monotonic(), 0
        done = []
        for m in self._masters:
            m.write(now, MasterCommand(heartbeat=hb))
            done.append(m.name)
        return done

    def _handle(self, signum, frame) -> None:
        name = signal.Signals(signum).name
        if self.reason is None:
            self.reason = name
            self._say(f"{name} received: stopping (slaves hold, masters at zero force, outputs "
                      f"written); send a second signal to exit at once")
            return
        zeroed = self.zero_masters()
        code = 128 + signum
        self._say(f"second signal ({name}) during the stop: exiting at once with status {code}; "
                  f"zero force written to {', '.join(zeroed) if zeroed else 'no master (none attached)'}; "
                  f"summary and plots not written")
        os._exit(code)

    def _say(self, text: str) -> None:
        # a signal handler may interrupt a write to sys.stderr: write to the descriptor directly
        line = f"teleop-bridge: {text}\n"
        stream = self.stream or sys.stderr
        try:
            os.write(stream.fileno(), line.encode())
        except Exception:
            try:
                stream.write(line)
                stream.flush()
            except Exception:
                pass
