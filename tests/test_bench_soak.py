"""``teleop-bridge bench soak``: the script player, the argument checks and a short real-clock run."""
import io
import math

import numpy as np
import pytest

from bridge import bench, cli


class _Recording:
    def __init__(self):
        self.times = []

    def hand(self, t):
        self.times.append(t)
        return np.array([t, 0.0, 0.0]), np.array([1.0, 0.0, 0.0, 0.0])

    def buttons(self, t):
        self.times.append(t)
        return t


def test_ping_pong_plays_the_script_forwards_then_backwards_without_a_jump():
    op = _Recording()
    p = bench._PingPong(op, 10.0)
    p.start = 100.0
    for t, want in [(99.0, -1.0), (100.0, 0.0), (103.0, 3.0), (110.0, 10.0), (112.5, 7.5), (120.0, 0.0),
                    (121.0, 1.0), (137.0, 3.0), (100.0 + 1e6 + 0.25, 0.25)]:
        assert math.isclose(p.hand(t)[0][0], want, abs_tol=1e-6), t
        assert math.isclose(p.buttons(t), want, abs_tol=1e-6), t
    ts = np.linspace(100.0, 160.0, 60001)
    s = np.array([p.hand(t)[0][0] for t in ts])
    assert np.abs(np.diff(s)).max() <= 1e-3 + 1e-9  # continuous: never moves more than the time step


def test_soak_rejects_bad_minutes():
    for bad in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(ValueError, match="minutes"):
            bench.soak(minutes=bad)


def test_cli_has_bench_soak_with_minutes():
    args = cli.build_parser().parse_args(["bench", "soak", "--minutes", "2.5"])
    assert (args.what, args.minutes) == ("soak", 2.5)


def test_short_soak_reports_slope_rss_events_overruns_and_cycles(monkeypatch):
    monkeypatch.setattr(bench, "SOAK_WARMUP_CYCLES", 0)
    err = io.StringIO()
    out = bench.soak(minutes=3.0 / 60.0, scenarios=("dvrk-priority",), warmup_s=0.5, sample_every_s=0.25,
                     progress_every_s=1.0, stream=err)
    r = out["scenarios"]["dvrk-priority"]
    assert r["cycles"] > 100 and r["samples_fitted"] >= 3
    for key in ("rss_slope_B_per_h", "rss_start_B", "rss_end_B", "events", "overruns", "cycles"):
        assert r[key] is not None, key
    assert r["events"] >= 3 and r["final_state"] != "FAULT"
    assert r["recorder"]["rows"] >= 3000
    assert "soak dvrk-priority" in err.getvalue()
