"""Configuration files: valid ones load, every bad one gets an error naming file, key, expectation."""
import math
import pathlib

import pytest

from bridge import cli
from bridge.config import ConfigError, load

EXAMPLES = sorted((pathlib.Path(__file__).parent.parent / "deploy" / "examples").glob("*.toml"))


def write(tmp_path, text):
    p = tmp_path / "run.toml"
    p.write_text(text)
    return p


def test_examples_are_valid():
    assert EXAMPLES
    for p in EXAMPLES:
        cfg = load(p)
        assert cfg.scenario in ("dvrk-priority", "infant-peg-transfer")


def test_values_reach_the_run_config(tmp_path):
    cfg = load(write(tmp_path, """
scenario = "infant-peg-transfer"
beta = 0.3
[loop]
period_s = 0.002
[loop.realtime]
fifo_priority = 70
cpu = 1
[controller]
entry_radius = 0.0025
[teleop]
alignment_tolerance_deg = 8.0
[sim]
driver = "mock"
servo_bandwidth_hz = 40.0
hard_stop_margin_rad = 0.02
hard_stop_margin_m = 0.001
"""))
    assert cfg.scenario == "infant-peg-transfer" and cfg.beta == 0.3
    assert cfg.loop.period_s == 0.002 and cfg.loop.realtime.fifo_priority == 70 and cfg.loop.realtime.cpu == 1
    assert cfg.controller == {"entry_radius": 0.0025}
    assert math.isclose(cfg.teleop["alignment_tolerance"], math.radians(8.0))
    assert cfg.sim.driver == "mock" and cfg.sim.servo_bandwidth_hz == 40.0
    assert cfg.sim.hard_stop_margin_rad == 0.02 and cfg.sim.hard_stop_margin_m == 0.001


@pytest.mark.parametrize("text, key, expected", [
    ("beta = 1.5", "beta", "a number in (0, 1)"),
    ('beta = "half"', "beta", "a number in (0, 1)"),
    ("beta = 0.0", "beta", "a number in (0, 1)"),
    ("beta = 1", "beta", "a number in (0, 1)"),
    ('scenario = "surgery"', "scenario", "one of dvrk-priority, infant-peg-transfer"),
    ("[loop]\nperiod_s = 0", "loop.period_s", "a number in [0.0001, 0.1]"),
    ("[loop]\nperod_s = 0.001", "loop.perod_s", "one of the keys"),
    ("[loop.realtime]\nfifo_priority = 120", "loop.realtime.fifo_priority", "an integer in [1, 99]"),
    ("[controller]\neta = nan", "controller.eta", "a number in (0, 1000]"),
    ("[controller]\nentry_radius = 0.002", "controller.entry_radius", "no such key for scenario dvrk-priority"),
    ("[sim]\ndriver = \"can402\"", "sim.driver", '"sim" or "mock"'),
    ("[sim]\nvelocity_feedforward = 1", "sim.velocity_feedforward", "true or false"),
    ("[sim]\nhard_stop_margin_rad = -0.01", "sim.hard_stop_margin_rad", "a number in [0, 1]"),
    ("teleop = 3", "teleop", "a table"),
])
def test_bad_values_name_file_key_expected_and_found(tmp_path, text, key, expected):
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as exc:
        load(p)
    msg = str(exc.value)
    assert msg.startswith(f"{p}: {key}: expected {expected}")
    assert "found" in msg


def test_syntax_error_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="valid TOML"):
        load(write(tmp_path, "beta = = 2"))
    with pytest.raises(ConfigError, match="readable TOML file"):
        load(tmp_path / "nope.toml")


def test_check_config_command(tmp_path, capsys):
    assert cli.main(["check-config", str(EXAMPLES[0])]) == 0
    assert ": ok" in capsys.readouterr().out
    assert cli.main(["check-config", str(write(tmp_path, "beta = 2"))]) == 3
    assert "configuration error" in capsys.readouterr().err
    assert cli.main(["run", "--config", str(write(tmp_path, "beta = 2"))]) == 3


def test_command_line_override_is_validated_with_the_file(capsys):
    infant = next(p for p in EXAMPLES if "infant" in p.name)
    assert cli.main(["run", "--config", str(infant), "--scenario", "dvrk-priority"]) == 3
    assert "controller.entry_radius" in capsys.readouterr().err
