"""The one zenoh session of a bridge process (``[zenoh]`` in the workcell).

Opened when the first ``crtk_zenoh`` device is built, which is before the runner applies the
real-time settings to the loop thread (zenoh's own threads must not inherit SCHED_FIFO or the
loop's CPU), and closed when the last device using it shuts down. Multicast scouting is off
unless the section asks for it: sessions here connect and listen on explicit endpoints.
"""
from __future__ import annotations

import json
import pathlib
import threading

from .settings import ZenohSection, bridge_token

_LOCK = threading.Lock()
_SESSIONS: dict[str, "SharedSession"] = {}


def zenoh_config(section: ZenohSection, base_dir: pathlib.Path | None = None):
    """A ``zenoh.Config`` from the section (its config file first, then the section's keys; the
    mode is the section's, else the file's, else peer)."""
    import zenoh

    if section.config_file:
        path = pathlib.Path(section.config_file)
        if not path.is_absolute() and base_dir is not None:
            path = base_dir / path
        cfg = zenoh.Config.from_file(str(path))
    else:
        cfg = zenoh.Config()
    mode = section.mode or (None if section.config_file else "peer")
    if mode is not None:
        cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(section.multicast_scouting))
    if section.connect:
        cfg.insert_json5("connect/endpoints", json.dumps(section.connect))
    if section.listen:
        cfg.insert_json5("listen/endpoints", json.dumps(section.listen))
    cfg.insert_json5("transport/link/tx/lease", json.dumps(int(section.lease_s * 1000)))
    return cfg


class SharedSession:
    """A zenoh session shared by the devices of one process, reference counted."""

    def __init__(self, section: ZenohSection, name: str, base_dir: pathlib.Path | None):
        import zenoh

        self.key = section.model_dump_json()
        self.session = zenoh.open(zenoh_config(section, base_dir))
        self.users = 0
        self.token = None
        self.name = name

    def declare_bridge_token(self, prefix: str) -> None:
        if self.token is None:
            self.token = self.session.liveliness().declare_token(bridge_token(prefix, self.name))

    def release(self) -> None:
        with _LOCK:
            self.users -= 1
            if self.users > 0:
                return
            _SESSIONS.pop(self.key, None)
        try:
            if self.token is not None:
                self.token.undeclare()
        finally:
            self.session.close()


def acquire(section: ZenohSection, name: str = "teleop-bridge", base_dir: pathlib.Path | None = None) -> SharedSession:
    """The process's session for ``section`` (opened on first use)."""
    key = section.model_dump_json()
    with _LOCK:
        shared = _SESSIONS.get(key)
        if shared is None:
            shared = _SESSIONS[key] = SharedSession(section, name, base_dir)
        shared.users += 1
        return shared
