"""Operator commands to a running service: enable and disable teleoperation, explicitly.

The service (``teleop-bridge serve``) comes up DISABLED, after a boot as after a crash and a
restart by systemd: only an operator's request enables teleoperation. Two ways in, both ending in
the same place (``OperatorCommands.request``): the request is queued for the loop, which runs it
at the start of its next cycle (``Runner.run(commands=...)``: the bridge is touched by its own
thread only), writes an ``operator_command`` event naming who asked and by which way, and
answers with the bridge's state.

- zenoh: queries on ``teleop_bridge/<name>/operator/enable`` and ``.../operator/disable``
  (``<name>`` the workcell's name), payload ``{"operator": "alice"}`` (optionally ``"reason"``),
  answered with ``{"ok": true, "command": ..., "state": ...}`` or an error reply. The bridge
  declares one queryable on ``teleop_bridge/<name>/operator/*`` in its ``[zenoh]`` session. The
  name in the payload is what the operator says; what makes it trustworthy is the router's access
  control (``deploy/zenoh/``): only the operator user may query these keys. ``teleop-bridge
  operator enable|disable`` is the client.
- ``serve --console``: lines ``enable`` / ``disable`` on standard input (a terminal at the
  machine; under systemd standard input is /dev/null and the console is off).
"""
from __future__ import annotations

import json
import re
import threading
from collections import deque

from .events import Code, Level

__all__ = ["COMMANDS", "OperatorCommands", "ZenohOperatorServer", "console", "operator_key", "parse_request",
           "send"]

COMMANDS = ("enable", "disable")
KEY_ROOT = "teleop_bridge"
_OPERATOR = re.compile(r"^[A-Za-z0-9_.@-]{1,64}$")
REASON_MAX = 200
ANSWER_TIMEOUT_S = 2.0   # how long a request waits for the loop to take it
QUERY_BACKLOG = 16       # operator queries waiting to be answered; beyond it the oldest are dropped


def operator_key(name: str, command: str = "*") -> str:
    """The zenoh key of an operator command of bridge ``name`` (``*``: all of them)."""
    return f"{KEY_ROOT}/{name}/operator/{command}"


def parse_request(payload: bytes | None) -> tuple[str, str | None]:
    """(operator, reason) of a request payload ``{"operator": NAME, "reason": TEXT}``; ValueError
    saying what is wrong otherwise (not JSON, not an object, no or a bad operator name, unknown
    keys, a reason that is not a short text)."""
    try:
        req = json.loads(payload or b"")
    except (ValueError, UnicodeDecodeError):
        raise ValueError('the payload must be JSON: {"operator": "NAME"}') from None
    if not isinstance(req, dict):
        raise ValueError('the payload must be a JSON object: {"operator": "NAME"}')
    unknown = sorted(set(req) - {"operator", "reason"})
    if unknown:
        raise ValueError(f"unknown keys {', '.join(map(repr, unknown))}; expected operator and reason")
    who = req.get("operator")
    if not isinstance(who, str) or not _OPERATOR.match(who):
        raise ValueError("operator: a name of 1 to 64 letters, digits or _.@- is required")
    reason = req.get("reason")
    if reason is not None and not (isinstance(reason, str) and len(reason) <= REASON_MAX):
        raise ValueError(f"reason: a text of at most {REASON_MAX} characters")
    return who, (" ".join(reason.split()) if reason else None)


class OperatorCommands:
    """Hands operator requests to the loop (``queue``, the runner's ``commands``) and waits for
    the answer. ``request`` is called from any thread but the loop's."""

    def __init__(self, queue: deque | None = None, timeout_s: float = ANSWER_TIMEOUT_S):
        self.queue = queue if queue is not None else deque(maxlen=64)
        self.timeout_s = timeout_s

    def request(self, command: str, operator: str, via: str, reason: str | None = None) -> dict:
        """Queue ``command`` (enable or disable) asked by ``operator`` through ``via``; the answer
        once the loop took it: ``{"ok": True, "command", "state"}`` (the state before it takes
        effect, next cycle), or ``{"ok": False, "error"}``."""
        if command not in COMMANDS:
            return {"ok": False, "error": f"unknown command {command!r}; expected {' or '.join(COMMANDS)}"}
        done = threading.Event()
        answer: dict = {}
        # taken (by the loop) or withdrawn (by this thread on timeout), decided once under the
        # lock: a request whose asker was told it failed must never run later (a stalled loop, or
        # one still starting its devices, would otherwise enable teleoperation unannounced)
        decided = threading.Lock()
        fate: list[str] = []

        def run(bridge) -> None:
            with decided:
                if fate:
                    return          # withdrawn: the asker got an error and may have walked away
                fate.append("taken")
            why = f" ({reason})" if reason else ""
            bridge.emit(Level.INFO, "operator", Code.OPERATOR_COMMAND,
                        f"{command} requested by {operator} via {via}{why}; state {bridge.state.name}")
            (bridge.enable if command == "enable" else bridge.disable)()
            answer.update(ok=True, command=command, state=bridge.state.name)
            done.set()

        self.queue.append(run)
        if not done.wait(self.timeout_s):
            with decided:
                if not fate:
                    fate.append("withdrawn")
            if fate[0] == "withdrawn":
                return {"ok": False, "command": command,
                        "error": f"the loop did not take the request within {self.timeout_s:g} s "
                                 f"(withdrawn: it will not run; ask again)"}
            if not done.wait(self.timeout_s):
                return {"ok": False, "command": command, "error": "the loop took the request but it "
                        "failed (see the log)"}
        return dict(answer)


class ZenohOperatorServer:
    """The queryable ``teleop_bridge/<name>/operator/*`` on ``session`` (a ``zenoh.Session``)."""

    def __init__(self, session, name: str, commands: OperatorCommands):
        self.name = name
        self.commands = commands
        self.prefix = operator_key(name, "")
        self.refused = 0
        # A channel, not a callback: a request waits for the loop, which must not hold up zenoh's
        # own threads (they also carry the devices' data). This thread answers the queries. A ring,
        # not the default FIFO: a full FIFO blocks zenoh's receive thread (the session is shared with
        # the devices: a flood of queries would stop their samples); the ring drops the oldest
        # waiting query instead (its querier gets no reply: "no bridge answered").
        import zenoh

        self._queryable = session.declare_queryable(operator_key(name), zenoh.handlers.RingChannel(QUERY_BACKLOG))
        self._thread = threading.Thread(target=self._serve, name="operator queries", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        try:
            for query in self._queryable:
                try:
                    self._on_query(query)
                finally:
                    query.drop()   # the final reply: the querier's get returns now
                    del query
        except Exception:   # the queryable was undeclared, the session closed
            pass

    def _on_query(self, query) -> None:
        try:
            key = str(query.key_expr)
            command = key[len(self.prefix):] if key.startswith(self.prefix) else key
            try:
                if command not in COMMANDS:
                    raise ValueError(f"unknown command {command!r}; expected {' or '.join(COMMANDS)}")
                payload = query.payload.to_bytes() if query.payload is not None else b""
                operator, reason = parse_request(payload)
            except ValueError as exc:
                self.refused += 1
                query.reply_err(json.dumps({"ok": False, "error": str(exc)}))
                return
            src = getattr(query, "source_info", None)
            zid = getattr(src, "source_id", None) if src is not None else None
            via = "zenoh" + (f" (session {getattr(zid, 'zid', zid)})" if zid is not None else "")
            answer = self.commands.request(command, operator, via, reason)
            if answer.get("ok"):
                query.reply(query.key_expr, json.dumps(answer))
            else:
                query.reply_err(json.dumps(answer))
        except Exception:   # one bad query must not end the serving thread
            self.refused += 1

    def close(self) -> None:
        try:
            self._queryable.undeclare()
        except Exception:
            pass
        self._thread.join(5.0)


def console(stream, commands: OperatorCommands, out=None) -> threading.Thread:
    """A daemon thread reading ``enable`` / ``disable`` lines from ``stream`` (standard input)."""
    import sys

    out = out or sys.stderr

    def run() -> None:
        for line in stream:
            word = line.strip()
            if not word:
                continue
            answer = commands.request(word, "console", "the local console")
            text = (f"{answer['command']}: requested (state {answer['state']})" if answer.get("ok")
                    else f"{word}: {answer['error']}")
            try:
                out.write(f"teleop-bridge: console: {text}\n")
                out.flush()
            except Exception:
                pass

    t = threading.Thread(target=run, name="operator console", daemon=True)
    t.start()
    return t


def send(session, name: str, command: str, operator: str, reason: str | None = None,
         timeout_s: float = 5.0) -> dict:
    """The client: query ``command`` on bridge ``name``; the bridge's answer, or
    ``{"ok": False, "error"}`` (an error reply, or no bridge answered within ``timeout_s``)."""
    body = {"operator": operator, **({"reason": reason} if reason else {})}
    for reply in session.get(operator_key(name, command), payload=json.dumps(body), timeout=timeout_s):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
        try:
            return json.loads(reply.err.payload.to_bytes())
        except ValueError:
            return {"ok": False, "error": reply.err.payload.to_string()}
    return {"ok": False, "error": f"no bridge {name!r} answered on {operator_key(name, command)} (not serving, "
                                  f"not reachable, or the access control refused the query)"}
