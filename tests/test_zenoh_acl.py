"""deploy/zenoh/: the router's access control and user/password authentication, with real zenoh
sessions on loopback (the router in this process, every other party a client session of its own,
each on its own TCP link, so the router checks each link as it would across the lab).

What must hold: a monitor subscribes and queries but its puts on device command keys
(``PSM1/servo_jp``, ``PSM1/state_command``) and on the bridge's own keys never arrive, while the
bridge's telemetry reaches it; only the operator user may put on ``teleop_bridge/*/operator/**``;
a wrong password, an unknown user or no credentials are refused. Each "never arrives" has a
positive control: the same key from the party that may use it does arrive.
"""
import json
import pathlib
import threading
import time

import pytest

zenoh = pytest.importorskip("zenoh")

from bridge import workcell as W  # noqa: E402
from bridge.scenario_run import run_workcell  # noqa: E402
from test_fake_dvrk import _free_port  # noqa: E402

ZDIR = pathlib.Path(__file__).resolve().parents[1] / "deploy" / "zenoh"
USERS = ("bridge", "dvrk", "monitor", "operator")
CLIENT_FILE = {"bridge": "bridge", "dvrk": "sim-dvrk", "monitor": "monitor", "operator": "operator"}
SETTLE_S = 0.5          # after a marker arrived, how long a denied sample would still have to arrive


def _router(tmp_path, port, acl_edit=None):
    creds = tmp_path / "credentials.txt"
    # the shipped example passwords (the client files carry the same placeholders)
    creds.write_text((ZDIR / "credentials.example.txt").read_text())
    cfg = zenoh.Config.from_file(str(ZDIR / "router.json5"))
    cfg.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    cfg.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(creds)))
    if acl_edit is not None:
        acl = json.loads(cfg.get_json("access_control"))
        acl_edit(acl)
        cfg.insert_json5("access_control", json.dumps(acl))
    return zenoh.open(cfg)


def _client_config(who: str, port: int, password: str | None = None, user: str | None = None):
    cfg = zenoh.Config.from_file(str(ZDIR / f"{CLIENT_FILE[who]}.json5"))
    cfg.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    if password is not None:
        cfg.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    if user is not None:
        cfg.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
    return cfg


def _client(who, port, **kw):
    return zenoh.open(_client_config(who, port, **kw))


def _wait(pred, timeout, what):
    t_end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > t_end:
            pytest.fail(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.01)


class _Sub:
    def __init__(self, z, key):
        self.sub = z.declare_subscriber(key, zenoh.handlers.RingChannel(10_000))
        self.got: list[tuple[str, str]] = []

    def poll(self):
        while (s := self.sub.try_recv()) is not None:
            self.got.append((str(s.key_expr), s.payload.to_bytes().decode()))
        return self.got

    def payloads(self):
        return [p for _, p in self.poll()]


def _put_until_seen(z, key, sub, payload, timeout=10.0):
    """Put ``payload`` on ``key`` until ``sub`` has it (declarations take a moment to spread)."""
    t_end = time.monotonic() + timeout
    while payload not in sub.payloads():
        if time.monotonic() > t_end:
            pytest.fail(f"{payload!r} on {key} never arrived (the positive control)")
        z.put(key, payload)
        time.sleep(0.05)


@pytest.fixture
def lab(tmp_path):
    port = _free_port()
    router = _router(tmp_path, port)
    sessions = {}
    try:
        for u in USERS:
            sessions[u] = _client(u, port)
        sessions["dvrk2"] = _client("dvrk", port)
        sessions["watcher"] = _client("monitor", port)   # another monitor, watching the status
        yield port, router, sessions
    finally:
        for z in sessions.values():
            z.close()
        router.close()


def _denied_puts_never_arrive(sessions, puts, subs, markers):
    """Each (session, key, payload) in ``puts`` is put 20 times; then every marker (a put that is
    allowed, to a subscriber in ``subs``) is put until it arrives, and SETTLE_S more is waited."""
    for z, key, payload in puts:
        for _ in range(20):
            z.put(key, payload)
    for z, key, sub, payload in markers:
        _put_until_seen(z, key, sub, payload)
    time.sleep(SETTLE_S)
    return {name: s.payloads() for name, s in subs.items()}


def test_a_monitor_cannot_command_a_device_or_put_on_the_bridge_keys(lab):
    port, _, s = lab
    subs = {"servo_jp": _Sub(s["dvrk"], "PSM1/servo_jp"), "state_command": _Sub(s["dvrk"], "PSM1/state_command"),
            "status": _Sub(s["watcher"], "teleop_bridge/lab/status")}
    # positive controls first: the bridge commands the arm, publishes its status (the operator's
    # enable is a query: test_only_the_operator_user_can_enable_a_serving_bridge)
    _put_until_seen(s["bridge"], "PSM1/servo_jp", subs["servo_jp"], "bridge-servo")
    _put_until_seen(s["bridge"], "PSM1/state_command", subs["state_command"], "bridge-enable")
    _put_until_seen(s["bridge"], "teleop_bridge/lab/status", subs["status"], "bridge-status")
    m = s["monitor"]
    got = _denied_puts_never_arrive(s, [
        (m, "PSM1/servo_jp", "monitor-servo"), (m, "PSM1/state_command", "monitor-enable"),
        (m, "teleop_bridge/lab/status", "monitor-status"),
        # the operator may enable the bridge but not command an arm directly either
        (s["operator"], "PSM1/servo_jp", "operator-servo"),
        (s["operator"], "teleop_bridge/lab/status", "operator-status"),
        # nor may the dVRK side command itself or another arm
        # (another process of the dVRK side: a session's own subscribers get its puts locally)
        (s["dvrk2"], "PSM1/servo_jp", "dvrk-servo"),
    ], subs, [(s["bridge"], "PSM1/servo_jp", subs["servo_jp"], "marker-servo"),
              (s["bridge"], "PSM1/state_command", subs["state_command"], "marker-cmd"),
              (s["bridge"], "teleop_bridge/lab/status", subs["status"], "marker-status")])
    assert got["servo_jp"] and set(got["servo_jp"]) == {"bridge-servo", "marker-servo"}
    assert set(got["state_command"]) == {"bridge-enable", "marker-cmd"}
    assert set(got["status"]) == {"bridge-status", "marker-status"}


def _serve(s):
    """The operator queryable of bridge "lab" on ``s["bridge"]`` (bridge.operator), with a thread
    standing in for the loop: it runs each request against a stand-in bridge and records what ran.
    Returns (ran, server, stop, thread)."""
    from collections import deque

    from bridge.operator import OperatorCommands, ZenohOperatorServer

    ran = []

    class _Loop:
        state = type("S", (), {"name": "DISABLED"})()

        def emit(self, *a):
            ran.append(a[-1])

        def enable(self):
            ran.append("enable")

        def disable(self):
            ran.append("disable")

    cmds = OperatorCommands(deque(maxlen=64), timeout_s=5.0)
    stop = threading.Event()

    def loop():
        while not stop.is_set():
            while cmds.queue:
                cmds.queue.popleft()(_Loop())
            time.sleep(0.005)

    th = threading.Thread(target=loop, daemon=True)
    th.start()
    server = ZenohOperatorServer(s["bridge"], "lab", cmds)
    return ran, server, stop, th


def test_only_the_operator_user_can_enable_a_serving_bridge(lab):
    """The service's operator path through the router: the bridge's queryable
    teleop_bridge/<name>/operator/* (bridge.operator) answers the operator user's `enable` and
    `disable`, each reaching the loop once; the same queries from a monitor (which may query the
    config) and from the dVRK side get no answer, and nothing of theirs reaches the loop."""
    from bridge.operator import send

    _, _, s = lab
    ran, server, stop, th = _serve(s)
    try:
        t_end = time.monotonic() + 15.0   # the queryable's declaration takes a moment to reach the router
        while True:
            answer = send(s["operator"], "lab", "enable", "alice", "positive control", timeout_s=1.0)
            if answer.get("ok") or time.monotonic() > t_end:
                break
        assert answer.get("ok"), answer
        assert send(s["operator"], "lab", "disable", "alice", timeout_s=5.0).get("ok")
        before = list(ran)
        for who in ("monitor", "dvrk"):
            denied = send(s[who], "lab", "enable", "mallory", timeout_s=1.0)
            assert not denied.get("ok") and "no bridge 'lab' answered" in denied["error"], (who, denied)
        time.sleep(SETTLE_S)
        assert ran == before and ran.count("enable") == 1 and ran.count("disable") == 1, ran
        assert not any("mallory" in str(x) for x in ran)
    finally:
        server.close()
        stop.set()
        th.join(5.0)


def test_the_monitor_still_gets_a_bridges_telemetry_status_events_and_config(lab, tmp_path):
    """A simulated run whose publisher is the ``bridge`` user (deploy/zenoh/bridge.json5 through
    ``[monitoring.zenoh] config_file``), watched by the ``monitor`` user through the router."""
    port, _, s = lab
    m = s["monitor"]
    subs = {k: _Sub(m, f"teleop_bridge/*/{k}") for k in ("telemetry", "status", "events")}
    alive = m.liveliness().declare_subscriber("teleop_bridge/*/alive", zenoh.handlers.FifoChannel(100))
    wc = W.load(W.shipped("dvrk-priority"), {
        "duration_s": 3.0, "name": "lab", "monitoring.enabled": True,
        # the file's client mode holds (no mode in the table)
        "monitoring.zenoh": {"config_file": str(ZDIR / "bridge.json5"), "connect": [f"tcp/127.0.0.1:{port}"]}})
    out = {}
    th = threading.Thread(target=lambda: out.update(res=run_workcell(wc)), daemon=True)
    th.start()
    config = []
    t_end = time.monotonic() + 60.0
    while th.is_alive() and not config and time.monotonic() < t_end:
        config = [json.loads(r.ok.payload.to_bytes()) for r in m.get("teleop_bridge/lab/config", timeout=1.0)
                  if r.ok is not None]
        time.sleep(0.05)
    th.join(120.0)
    assert not th.is_alive()
    time.sleep(SETTLE_S)
    assert out["res"].summary["monitoring"]["error"] is None
    assert config and config[0]["name"] == "lab"
    tel = [json.loads(p) for p in subs["telemetry"].payloads()]
    assert len(tel) >= 20 and tel[-1]["bridge"] == "lab"
    assert subs["status"].payloads() and subs["events"].payloads()
    kinds = []
    while (x := alive.try_recv()) is not None:
        kinds.append(x.kind)
    assert zenoh.SampleKind.PUT in kinds and kinds[-1] == zenoh.SampleKind.DELETE


@pytest.mark.parametrize("who, kw", [("monitor", {"password": "wrong"}), ("bridge", {"password": ""}),
                                     ("monitor", {"user": "intruder"})])
def test_a_wrong_password_or_user_is_refused(tmp_path, who, kw):
    port = _free_port()
    router = _router(tmp_path, port)
    try:
        t0 = time.monotonic()
        with pytest.raises(Exception):      # zenoh.ZError: no link accepted (client mode)
            _client(who, port, **kw).close()
        assert time.monotonic() - t0 < 30.0
        ok = _client(who, port)             # the right credentials are accepted on the same router
        ok.close()
    finally:
        router.close()


def test_no_credentials_at_all_are_refused(tmp_path):
    port = _free_port()
    router = _router(tmp_path, port)
    try:
        cfg = zenoh.Config()
        cfg.insert_json5("mode", '"client"')
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        with pytest.raises(Exception):
            zenoh.open(cfg).close()
    finally:
        router.close()


def test_the_fake_dvrk_behind_the_router_obeys_the_bridge_and_never_sees_a_monitors_command(tmp_path):
    """``sim-dvrk --zenoh-config`` (deploy/zenoh/sim-dvrk.json5, user dvrk) served through the
    router: the monitor's ``PSM1/state_command`` (enable) and ``PSM1/servo_jp`` never reach the
    arm (it stays DISABLED; its counters show none received), the bridge user's enable does."""
    import os
    import signal
    import subprocess
    import sys

    import numpy as np

    from conftest import shipped_variant
    from drivers.crtk_zenoh import cdr
    from test_fake_dvrk import _header

    port = _free_port()
    router = _router(tmp_path, port)
    zcfg = tmp_path / "sim-dvrk.json5"
    zcfg.write_text((ZDIR / "sim-dvrk.json5").read_text().replace("tcp/ROUTER-HOST:7447", f"tcp/127.0.0.1:{port}"))
    cfg = shipped_variant(tmp_path, "dvrk-zenoh")
    stats, err = tmp_path / "stats.json", tmp_path / "stderr.txt"
    repo = pathlib.Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(repo), *filter(None, [os.environ.get("PYTHONPATH")])]))
    with err.open("w") as f:
        proc = subprocess.Popen([sys.executable, "-m", "bridge.cli", "sim-dvrk", "--config", str(cfg), "--zenoh-config",
                                 str(zcfg), "--stats", str(stats), "--heartbeat-ms", "1000", "--duration", "120"],
                                stdout=subprocess.DEVNULL, stderr=f, cwd=tmp_path, env=env)
    bridge = monitor = None
    try:
        bridge, monitor = _client("bridge", port), _client("monitor", port)
        state = bridge.declare_subscriber("PSM1/operating_state", zenoh.handlers.RingChannel(100))
        seen = []

        def states():
            while (x := state.try_recv()) is not None:
                seen.append(cdr.OperatingState.decode(x.payload.to_bytes()).state)
            return seen
        _wait(lambda: proc.poll() is not None or states(), 90.0, "PSM1/operating_state through the router")
        assert proc.poll() is None, err.read_text()
        assert "client, multicast scouting off, connecting to tcp/127.0.0.1" in err.read_text()
        assert seen[-1] == "DISABLED"
        q = np.zeros(6)
        for _ in range(20):
            monitor.put("PSM1/state_command", cdr.StringStamped(_header(), "enable").encode())
            monitor.put("PSM1/servo_jp", cdr.JointState(_header(), [], q, np.zeros(6)).encode())
            time.sleep(0.02)
        time.sleep(1.0)
        seen.clear()
        _wait(lambda: len(states()) >= 3, 10.0, "operating_state after the monitor's enable")
        assert set(seen) == {"DISABLED"}, seen
        bridge.put("PSM1/state_command", cdr.StringStamped(_header(), "enable").encode())   # the control
        _wait(lambda: "ENABLED" in states(), 10.0, "ENABLED after the bridge's enable")
        bridge.put("PSM1/servo_jp", cdr.JointState(_header(), [], q, np.zeros(6)).encode())  # the control
        time.sleep(1.0)
    finally:
        for z in (bridge, monitor):
            if z is not None:
                z.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30.0)
        except subprocess.TimeoutExpired:
            proc.kill()
        router.close()
    dev = json.loads(stats.read_text())["devices"]["PSM1"]
    # the bridge's one enable and one setpoint; none of the monitor's 20 of each
    assert dev["received"].get("state_command", 0) == 1, dev["received"]
    assert dev["received"].get("servo_jp", 0) == 1, dev["received"]


def test_sim_dvrk_refuses_a_zenoh_config_it_cannot_use(tmp_path):
    from bridge import cli

    cfg = pathlib.Path(__file__).resolve().parents[1] / "deploy" / "configs" / "dvrk-zenoh.toml"
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'client', connect: { endpoints: [] }, listen: { endpoints: [] } }")
    assert cli.main(["sim-dvrk", "--config", str(cfg), "--zenoh-config", str(bad), "--duration", "1"]) == cli.EXIT_USAGE
    assert cli.main(["sim-dvrk", "--config", str(cfg), "--zenoh-config", str(tmp_path / "none.json5"),
                     "--duration", "1"]) == cli.EXIT_USAGE
    bad.write_text("{ mode: ")
    assert cli.main(["sim-dvrk", "--config", str(cfg), "--zenoh-config", str(bad), "--duration", "1"]) == cli.EXIT_USAGE


def test_the_monitor_command_with_a_wrong_password_says_so_and_exits_2(tmp_path, capsys):
    from bridge import cli

    port = _free_port()
    router = _router(tmp_path, port)
    try:
        bad = tmp_path / "monitor.json5"
        bad.write_text((ZDIR / "monitor.json5").read_text().replace("CHANGE-ME-monitor", "wrong"))
        rc = cli.main(["monitor", "--zenoh-config", str(bad), "--connect", f"tcp/127.0.0.1:{port}",
                       "--duration", "1", "lab"])
        assert rc == cli.EXIT_USAGE
        assert "cannot open the zenoh session" in capsys.readouterr().err
    finally:
        router.close()


def _certs(d: pathlib.Path, ca: str, names) -> None:
    """A CA ``ca`` and a certificate signed by it per name (CN = name; the router's also for
    127.0.0.1), with the openssl command line."""
    import subprocess

    def run(*args):
        subprocess.run(["openssl", *args], check=True, capture_output=True, timeout=60)
    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(d / f"{ca}.key"), "-out", str(d / f"{ca}.pem"),
        "-days", "2", "-subj", f"/CN={ca}")
    for n in names:
        ext = d / f"{n}.ext"
        ext.write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\n")
        run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", str(d / f"{n}.key"), "-out", str(d / f"{n}.csr"),
            "-subj", f"/CN={n}")
        run("x509", "-req", "-in", str(d / f"{n}.csr"), "-CA", str(d / f"{ca}.pem"), "-CAkey", str(d / f"{ca}.key"),
            "-CAcreateserial", "-out", str(d / f"{n}.pem"), "-days", "2", "-extfile", str(ext))


def test_the_mutual_tls_variant_names_subjects_by_certificate(tmp_path):
    """README's mutual-TLS variant: the router's rules with the subjects named by certificate
    common name, no passwords; a monitor's put on PSM1/servo_jp does not arrive, the bridge's
    does; a client whose certificate another CA signed is refused."""
    import shutil

    if shutil.which("openssl") is None:
        pytest.skip("no openssl command to make the test certificates")
    _certs(tmp_path, "lab-ca", ["router", "bridge", "dvrk", "monitor"])
    _certs(tmp_path, "other-ca", ["intruder"])
    port = _free_port()
    ep = f"tls/127.0.0.1:{port}"
    cfg = zenoh.Config.from_file(str(ZDIR / "router.json5"))
    acl = json.loads(cfg.get_json("access_control"))
    for s in acl["subjects"]:
        s["cert_common_names"] = s.pop("usernames")
    cfg.insert_json5("access_control", json.dumps(acl))
    cfg.insert_json5("transport/auth/usrpwd", json.dumps({"user": None, "password": None, "dictionary_file": None}))
    cfg.insert_json5("listen/endpoints", json.dumps([ep]))
    cfg.insert_json5("transport/link/tls", json.dumps({
        "root_ca_certificate": str(tmp_path / "lab-ca.pem"), "listen_private_key": str(tmp_path / "router.key"),
        "listen_certificate": str(tmp_path / "router.pem"), "enable_mtls": True}))
    router = zenoh.open(cfg)
    opened = []

    def client(name, ca="lab-ca"):
        c = zenoh.Config()
        c.insert_json5("mode", '"client"')
        c.insert_json5("scouting/multicast/enabled", "false")
        c.insert_json5("connect/endpoints", json.dumps([ep]))
        c.insert_json5("transport/link/tls", json.dumps({
            "root_ca_certificate": str(tmp_path / "lab-ca.pem"), "connect_private_key": str(tmp_path / f"{name}.key"),
            "connect_certificate": str(tmp_path / f"{name}.pem"), "enable_mtls": True}))
        z = zenoh.open(c)
        opened.append(z)
        return z
    try:
        bridge, dvrk, monitor = client("bridge"), client("dvrk"), client("monitor")
        sub = _Sub(dvrk, "PSM1/servo_jp")
        _put_until_seen(bridge, "PSM1/servo_jp", sub, "bridge-servo")
        for _ in range(20):
            monitor.put("PSM1/servo_jp", "monitor-servo")
        _put_until_seen(bridge, "PSM1/servo_jp", sub, "marker")
        time.sleep(SETTLE_S)
        assert set(sub.payloads()) == {"bridge-servo", "marker"}
        with pytest.raises(Exception):
            client("intruder")
    finally:
        for z in opened:
            z.close()
        router.close()
