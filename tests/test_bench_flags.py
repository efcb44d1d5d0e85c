"""Review: `bench` flags that do not apply are refused, and `--mode` reaches the mock run of
`bench loop --driver ...` (it ran SCHED_FIFO where permitted whatever --mode said)."""
import pytest

from bridge import cli


@pytest.mark.parametrize("argv", [
    ["bench", "gil", "--driver", "can402", "--seconds", "1"],
    ["bench", "record", "--mode", "fifo", "--seconds", "1"],
    ["bench", "controller", "--telemetry"],
    ["bench", "loop", "--driver", "can402", "--telemetry", "--seconds", "1"],
    ["bench", "loop", "--driver", "crtk_zenoh", "--rounds", "2", "--seconds", "1"],
])
def test_a_flag_the_bench_does_not_take_is_a_usage_error(argv, capsys, monkeypatch):
    import bridge.bench as B
    import bridge.bench_can as BC
    import bridge.bench_monitor as BM
    import bridge.bench_zenoh as BZ

    def ran(*a, **k):
        raise AssertionError(f"{argv} ran a bench")

    for mod, name in ((B, "controller"), (B, "record"), (B, "loop"), (BM, "gil"), (BC, "loop_can402"),
                      (BZ, "loop_crtk_zenoh")):
        monkeypatch.setattr(mod, name, ran)
    assert cli.main(argv) == 2
    assert "does not take" in capsys.readouterr().err


@pytest.mark.parametrize("driver,mod,name", [("can402", "bridge.bench_can", "loop_can402"),
                                             ("crtk_zenoh", "bridge.bench_zenoh", "loop_crtk_zenoh")])
def test_loop_with_a_driver_passes_mode_on(driver, mod, name, monkeypatch, capsys):
    import importlib

    got = {}
    monkeypatch.setattr(importlib.import_module(mod), name, lambda **k: got.update(k) or {})
    assert cli.main(["bench", "loop", "--driver", driver, "--mode", "default", "--seconds", "1"]) == 0
    assert got.get("modes") == ("default",), got


def test_bench_zenoh_takes_one_mode_and_passes_fifo_on_as_realtime(monkeypatch, capsys):
    import bridge.bench_zenoh as BZ

    got = []
    monkeypatch.setattr(BZ, "zenoh", lambda **k: got.append(k) or {})
    assert cli.main(["bench", "zenoh", "--mode", "fifo", "--seconds", "1"]) == 0
    assert cli.main(["bench", "zenoh", "--seconds", "1"]) == 0
    assert [g["realtime"] for g in got] == [True, False]
    assert cli.main(["bench", "zenoh", "--mode", "fifo", "--mode", "default"]) == 2
    assert "give one --mode" in capsys.readouterr().err
