"""Review: through the router, only the operator user gets an enable to a serving bridge (not a
second process holding the bridge's credentials, not a monitor using a wildcard key)."""
import threading
import time
from collections import deque

import pytest

zenoh = pytest.importorskip("zenoh")

from test_zenoh_acl import SETTLE_S, _client, _router, _serve  # noqa: E402
from test_fake_dvrk import _free_port  # noqa: E402


@pytest.fixture
def lab2(tmp_path):
    port = _free_port()
    router = _router(tmp_path, port)
    s = {}
    try:
        for u in ("bridge", "monitor", "operator", "dvrk"):
            s[u] = _client(u, port)
        s["bridge2"] = _client("bridge", port)     # another process with the bridge's user
        yield s
    finally:
        for z in s.values():
            z.close()
        router.close()


def test_no_subject_but_the_operator_gets_an_enable_through(lab2):
    from bridge.operator import send
    s = lab2
    ran, server, stop, th = _serve(s)
    try:
        t_end = time.monotonic() + 15.0
        while True:   # positive control
            answer = send(s["operator"], "lab", "disable", "alice", timeout_s=1.0)
            if answer.get("ok") or time.monotonic() > t_end:
                break
        assert answer.get("ok"), answer
        results = {}
        for who in ("bridge2", "monitor", "dvrk"):
            results[who] = send(s[who], "lab", "enable", "mallory", timeout_s=1.0).get("ok")
        # a monitor's wildcard queries (the operator queryable matches them too)
        for key in ("teleop_bridge/**", "teleop_bridge/lab/**", "teleop_bridge/*/*", "**"):
            got = list(s["monitor"].get(key, payload='{"operator": "mallory"}', timeout=1.0))
            results[f"monitor {key}"] = [str(r.ok.key_expr) for r in got if r.ok is not None]
        time.sleep(SETTLE_S)
        assert "enable" not in ran and not any("mallory" in str(x) for x in ran), (ran, results)
    finally:
        server.close()
        stop.set()
        th.join(5.0)


def test_the_operator_and_monitor_commands_work_through_the_router(tmp_path, capsys):
    from bridge import cli
    from bridge import workcell as W
    from bridge.scenario_run import run_workcell
    from test_zenoh_acl import ZDIR

    port = _free_port()
    router = _router(tmp_path, port)
    bridge = _client("bridge", port)
    s = {"bridge": bridge}
    ran, server, stop, th = _serve(s)
    try:
        ep = f"tcp/127.0.0.1:{port}"
        t_end = time.monotonic() + 15.0
        while True:
            rc = cli.main(["operator", "enable", "--name", "lab", "--as", "alice", "--timeout", "1",
                           "--zenoh-config", str(ZDIR / "operator.json5"), "--connect", ep])
            if rc == 0 or time.monotonic() > t_end:
                break
        assert rc == 0 and "enable" in ran, (rc, capsys.readouterr())
        wc = W.load(W.shipped("dvrk-priority"), {
            "duration_s": 6.0, "name": "lab2", "monitoring.enabled": True,
            "monitoring.zenoh": {"config_file": str(ZDIR / "bridge.json5"), "connect": [ep]}})
        out = {}
        run = threading.Thread(target=lambda: out.update(res=run_workcell(wc)), daemon=True)
        run.start()
        time.sleep(1.0)
        capsys.readouterr()
        rc = cli.main(["monitor", "--zenoh-config", str(ZDIR / "monitor.json5"), "--connect", ep,
                       "--duration", "2", "lab2"])
        text = capsys.readouterr()
        run.join(120)
        assert rc == 0, text
        assert "lab2" in text.out and "NOT FOUND" not in text.out, text.out[-2000:]
    finally:
        server.close()
        stop.set()
        th.join(5.0)
        bridge.close()
        router.close()
