"""``teleop-bridge monitor``: a live terminal view of one or more bridges over zenoh (rich).

It subscribes to what ``bridge.monitor_pub`` publishes (``{prefix}NAME/status``, ``/telemetry``,
``/events``) and watches the liveliness tokens ``{prefix}NAME/alive``: a bridge whose token goes
away is shown as GONE, a bridge asked for by name whose token has not appeared within
``find_timeout_s`` as NOT FOUND (the view keeps looking). It only subscribes and queries: it
never puts (the lab router's access control would drop it anyway, deploy/zenoh/).

The zenoh channels are polled from the main thread (no Python callbacks on zenoh threads);
Ctrl-C (SIGINT) or SIGTERM ends the view, closes the session and exits 0.
"""
from __future__ import annotations

import collections
import json
import math
import signal
import time
from dataclasses import dataclass, field

__all__ = ["BridgeView", "Monitor", "render", "margin_bar", "main"]

EVENTS_SHOWN = 6
MARGIN_FULL_M = 0.010       # a constraint margin of 10 mm or more fills its bar
FORCE_FULL_N = 10.0         # a master force of 10 N fills its bar
BAR_WIDTH = 20


@dataclass
class BridgeView:
    """What the monitor knows of one bridge."""

    name: str
    alive: bool | None = None          # None: no liveliness news yet
    asked: bool = False                # named on the command line
    since: float = field(default_factory=time.time)   # when ``alive`` last changed (wall clock)
    status: dict | None = None
    telemetry: dict | None = None
    events: collections.deque = field(default_factory=lambda: collections.deque(maxlen=EVENTS_SHOWN))
    samples: int = 0

    def add_event(self, e: dict) -> None:
        """Keep ``e`` unless it is already shown (it comes both on /events and in the status)."""
        key = (e.get("cycle"), e.get("code"), e.get("source"), e.get("message"))
        if key in {(x.get("cycle"), x.get("code"), x.get("source"), x.get("message")) for x in self.events}:
            return
        self.events.append(e)
        if len(self.events) > 1 and (self.events[-1].get("cycle") or 0) < (self.events[-2].get("cycle") or 0):
            ordered = sorted(self.events, key=lambda x: x.get("cycle") or 0)
            self.events.clear()
            self.events.extend(ordered)


class Monitor:
    """The subscriptions of one monitor session and the views they fill (``poll``)."""

    def __init__(self, session, names=(), prefix: str = "teleop_bridge/", find_timeout_s: float = 3.0):
        import zenoh

        self.z = session
        self.prefix = prefix
        self.names = list(names)
        self.find_timeout_s = float(find_timeout_s)
        self.t_start = time.monotonic()
        self.views: dict[str, BridgeView] = {n: BridgeView(n, asked=True) for n in self.names}
        self.bad_payloads = 0
        sel = self.names or ["*"]
        self.subs = []
        for n in sel:
            for kind in ("status", "telemetry", "events"):
                self.subs.append((kind, self.z.declare_subscriber(f"{prefix}{n}/{kind}",
                                                                  zenoh.handlers.RingChannel(256))))
        self.alive = [self.z.liveliness().declare_subscriber(f"{prefix}{n}/alive", zenoh.handlers.FifoChannel(256),
                                                             history=True) for n in sel]

    def _name_of(self, key: str) -> str:
        rest = key[len(self.prefix):] if key.startswith(self.prefix) else key
        return rest.split("/", 1)[0]

    def _view(self, name: str) -> BridgeView:
        v = self.views.get(name)
        if v is None:
            v = self.views[name] = BridgeView(name)
        return v

    def poll(self) -> None:
        """Take what arrived (never blocks)."""
        import zenoh

        for sub in self.alive:
            while (s := sub.try_recv()) is not None:
                v = self._view(self._name_of(str(s.key_expr)))
                alive = s.kind == zenoh.SampleKind.PUT
                if v.alive != alive:
                    v.alive, v.since = alive, time.time()
        for kind, sub in self.subs:
            while (s := sub.try_recv()) is not None:
                try:
                    msg = json.loads(s.payload.to_bytes())
                    if not isinstance(msg, dict):
                        raise ValueError("not an object")
                except ValueError:
                    self.bad_payloads += 1
                    continue
                v = self._view(self._name_of(str(s.key_expr)))
                v.samples += 1
                if kind == "events":
                    v.add_event(msg)
                else:
                    setattr(v, kind, msg)
                    if kind == "status":     # the last events, for a monitor that joined late
                        for e in msg.get("recent_events") or []:
                            if isinstance(e, dict):
                                v.add_event(e)

    def label(self, v: BridgeView) -> str:
        """ALIVE, GONE, NOT FOUND or WAITING for one bridge."""
        if v.alive:
            return "ALIVE"
        if v.alive is False:
            return "GONE"
        if time.monotonic() - self.t_start >= self.find_timeout_s:
            return "NOT FOUND"
        return "WAITING"

    def close(self) -> None:
        for _, s in self.subs:
            _undeclare(s)
        for s in self.alive:
            _undeclare(s)


def _undeclare(obj) -> None:
    try:
        obj.undeclare()
    except Exception:
        pass


def _bar(frac: float | None, width: int = BAR_WIDTH) -> str:
    if frac is None or not math.isfinite(frac):
        return "?" * width
    n = int(round(max(0.0, min(1.0, frac)) * width))
    return "█" * n + "░" * (width - n)


def margin_bar(margin_m: float | None, full_m: float = MARGIN_FULL_M) -> str:
    """A bar for a constraint margin (>= 0: the constraint holds; full at ``full_m``)."""
    return _bar(None if margin_m is None else margin_m / full_m)


def _f(x, fmt: str = ".1f", none: str = "-") -> str:
    return none if x is None else format(x, fmt)


def render(mon: Monitor, endpoint: str):
    """The whole screen: one panel per bridge (a rich renderable)."""
    from rich.console import Group
    from rich.panel import Panel
    from rich.table import Table
    from rich.text import Text

    parts = []
    if not mon.views:
        waited = time.monotonic() - mon.t_start
        parts.append(Text(f"no bridge found on {endpoint} under {mon.prefix}* "
                          f"({waited:.0f} s; looking for liveliness tokens {mon.prefix}*/alive)"))
    for name in sorted(mon.views):
        v = mon.views[name]
        label = mon.label(v)
        st, tel = v.status or {}, v.telemetry or {}
        if label == "NOT FOUND":
            parts.append(Text(f"{name}: NOT FOUND: no bridge {name} on {endpoint} (no liveliness token "
                              f"{mon.prefix}{name}/alive); still looking", style="bold yellow"))
            continue
        if label == "WAITING":
            parts.append(Text(f"{name}: looking for it on {endpoint}...", style="yellow"))
            continue
        head = Text(f"{name}  ")
        if label == "GONE":
            head.append(f"GONE since {time.strftime('%H:%M:%S', time.localtime(v.since))} "
                        "(liveliness token withdrawn)", style="bold red")
        else:
            head.append(f"{st.get('state', '?')}", style="bold green" if st.get("state") == "FOLLOWING" else "bold")
        if st.get("fault"):
            head.append(f"  fault: {st['fault']}", style="red")
        body = []
        loop = st.get("loop") or {}
        late = loop.get("lateness_us") or {}
        qp = st.get("qp") or {}
        body.append(Text(f"loop: {loop.get('cycles', '-')} cycles, {loop.get('overruns', '-')} overruns; lateness "
                         f"median {_f(late.get('median'))} us, p99 {_f(late.get('p99'))} us, max "
                         f"{_f(late.get('max'))} us (last {loop.get('window', 0)} cycles); QP {qp.get('status', '-')}"
                         f" {_f(qp.get('step_us'))} us"))
        pairs = Table(box=None, pad_edge=False, show_edge=False)
        for col in ("pair", "master -> robot", "state", "force N", f"(full at {FORCE_FULL_N:g} N)"):
            pairs.add_column(col)
        tp = tel.get("pairs") or {}
        for pname, p in (st.get("pairs") or tp).items():
            f = (tp.get(pname) or p).get("force_norm_N")
            pairs.add_row(pname, f"{p.get('master', '?')} -> {p.get('robot', '?')}",
                          (tp.get(pname) or p).get("state", "?"), _f(f, ".2f"),
                          _bar(None if f is None else f / FORCE_FULL_N))
        body.append(pairs)
        cons = Table(box=None, pad_edge=False, show_edge=False)
        for col in ("constraint", "distance mm", "margin mm", f"margin (full at {MARGIN_FULL_M * 1e3:g} mm)"):
            cons.add_column(col)
        for c in tel.get("constraints") or []:
            d, m = c.get("d"), c.get("margin")
            cons.add_row(c.get("name", "?"), _f(None if d is None else d * 1e3, ".2f"),
                         _f(None if m is None else m * 1e3, ".2f"), margin_bar(m))
        body.append(cons)
        devs = st.get("devices") or []
        bad = [d for d in devs if not d.get("ok", True)]
        if devs:
            body.append(Text("devices: " + ", ".join(f"{d['name']} {d.get('lifecycle', '?')}" for d in devs)
                             + (f"; NOT OK: {', '.join(d['name'] + ' ' + d.get('message', '') for d in bad)}"
                                if bad else "")))
        body.append(Text("events:"))
        for e in v.events:
            body.append(Text(f"  t={_f(e.get('t'), '.3f')} {e.get('level', '?'):<7} {e.get('source', '?')}: "
                             f"{e.get('code', '?')}: {e.get('message', '')}"))
        parts.append(Panel(Group(*body), title=head, title_align="left"))
    if mon.bad_payloads:
        parts.append(Text(f"{mon.bad_payloads} payloads were not JSON objects (ignored)"))
    parts.append(Text("Ctrl-C to quit"))
    return Group(*parts)


def open_session(connect: list[str], config_file: str | None = None):
    """The monitor's zenoh session: ``config_file`` (e.g. deploy/zenoh/monitor.json5) if given,
    else a peer; ``connect`` endpoints when given; multicast scouting off; it never listens."""
    import zenoh

    cfg = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    if not config_file:
        cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("listen/endpoints", "[]")
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(connect))
    return zenoh.open(cfg)


def main(connect: list[str], names=(), config_file: str | None = None, prefix: str = "teleop_bridge/",
         find_timeout_s: float = 3.0, duration_s: float | None = None, refresh_hz: float = 4.0,
         console=None) -> int:
    """Run the view until Ctrl-C / SIGTERM (or ``duration_s``); 0 then. Raises what zenoh raises
    when the session cannot be opened (the CLI reports it)."""
    from rich.console import Console
    from rich.live import Live

    console = console or Console()
    z = open_session(connect, config_file)
    mon = Monitor(z, names, prefix, find_timeout_s)
    where = ", ".join(connect) if connect else (config_file or "?")
    stop = {"why": None}

    def on_term(signum, frame):
        stop["why"] = "SIGTERM"
    prev = signal.signal(signal.SIGTERM, on_term)
    t_end = None if duration_s is None else time.monotonic() + duration_s
    try:
        with Live(render(mon, where), console=console, refresh_per_second=refresh_hz, transient=False) as live:
            while stop["why"] is None and (t_end is None or time.monotonic() < t_end):
                time.sleep(1.0 / refresh_hz)
                mon.poll()
                live.update(render(mon, where))
    except KeyboardInterrupt:
        stop["why"] = "SIGINT"
    finally:
        signal.signal(signal.SIGTERM, prev)
        mon.close()
        try:
            z.close()
        except Exception:
            pass
    console.print()
    console.print(f"monitor: stopped{' by ' + stop['why'] if stop['why'] else ''}; session closed")
    return 0
