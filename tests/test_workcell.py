"""The workcell file (bridge/workcell.py): shipped files, bad files with exact key paths and
messages, property tests, the generated schema and reference page, URDF models, and workcells that
are neither paper scenario running from a file alone."""
import copy
import json
import math
import os
import pathlib
import tomllib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge import assemble as A
from bridge import cli
from bridge import workcell as W
from bridge.scenario_run import run_workcell
from bridge.teleop import TeleopState
from conftest import CONFIGS, shipped_variant
from controllers import models as M

SHIPPED = sorted(CONFIGS.glob("*.toml"))


def _data(name: str) -> dict:
    return tomllib.loads((CONFIGS / f"{name}.toml").read_text())


def _errors(data: dict, source="run.toml", base_dir=CONFIGS) -> list[W.Issue]:
    with pytest.raises(W.ConfigError) as info:
        W.parse(data, source, base_dir=base_dir)
    return info.value.errors


# ----------------------------------------------------------------------------- shipped files
@pytest.mark.parametrize("path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_shipped_files_load_and_check_config_prints_the_workcell(path, capsys):
    wc = W.load(path)
    assert wc.name == path.stem
    assert cli.main(["check-config", str(path)]) == cli.EXIT_OK
    out = capsys.readouterr().out
    assert f"{path}: ok: workcell {path.stem}" in out
    for r in wc.robots:
        assert r.name in out and r.device.driver in out
    for f in wc.constraints:
        if f.kind != "joint_limits":
            assert f.name in out and f"{getattr(f, 'd_safe', getattr(f, 'radius', 0)) * 1e3:.3f}" in out
    for load in W.can_bus_loads(wc):     # CAN workcells: each bus's load, under the 80 % rule
        assert f"{load.bus:<14}{load.axes:>6}" in out and f"{load.load * 100:.1f}%" in out and load.load <= 0.8


def test_the_scenario_names_come_from_the_shipped_files():
    assert W.shipped_names() == [p.stem for p in SHIPPED]
    assert {"dvrk-priority", "infant-peg-transfer"} <= set(W.shipped_names())
    with pytest.raises(ValueError, match="known: "):
        W.shipped("nope")


def test_schema_and_reference_page_are_generated_from_the_models():
    """deploy/teleop-bridge.schema.json and docs/configuration.md are what the models generate
    (regenerate with `python -m bridge.workcell --write`)."""
    assert json.loads(W.SCHEMA_PATH.read_text()) == W.json_schema()
    assert W.DOCS_PATH.read_text() == W.docs_markdown()
    doc = W.DOCS_PATH.read_text()
    for key in ("period_s", "overrun_fault_count", "alignment_tolerance_deg", "tracking_error_limit_rad",
                "d_safe", "radius", "registration", "force_max", "placement", "operator"):
        assert f"`{key}`" in doc


def test_schema_validates_the_shipped_files_and_rejects_a_typo():
    jsonschema = pytest.importorskip("jsonschema")
    schema = W.json_schema()
    for p in SHIPPED:
        jsonschema.validate(tomllib.loads(p.read_text()), schema)
    bad = _data("dvrk-priority")
    bad["loop"]["perod_s"] = 0.001
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, schema)


# ----------------------------------------------------------------------------- bad files
def _set(path, value):
    def f(d):
        return W.apply_overrides(d, {path: value})
    return f


def _del(*keys):
    def f(d):
        node = d
        for k in keys[:-1]:
            node = node[k]
        del node[keys[-1]]
        return d
    return f


ROT_SCALED = [[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 1.0]]
ROT_MIRROR = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]]

# (id, base file, change, key path, phrase): one row per rule and type error
BAD = [
    ("unknown-top-key", "dvrk-priority", _set("colour", 1), "colour", "unknown key"),
    ("unknown-key-lists-known", "dvrk-priority", _set("loop.perod_s", 0.001), "loop.perod_s",
     "unknown key; expected one of align_age_s, align_to, overrun_fault_count, period_s, realtime"),
    ("old-key-cycles", "dvrk-priority", _set("teleop.master_timeout_cycles", 1000), "teleop.master_timeout_cycles",
     "unknown key"),
    ("string-for-number", "dvrk-priority", _set("loop.period_s", "fast"), "loop.period_s", "expected a number"),
    ("bool-for-number", "dvrk-priority", _set("controller.eta", True), "controller.eta", "expected a number"),
    ("float-for-int", "dvrk-priority", _set("teleop.qp_failures_to_fault", 2.5), "teleop.qp_failures_to_fault",
     "expected an integer"),
    ("string-for-bool", "dvrk-priority", _set("controller.drift_compensation", "yes"),
     "controller.drift_compensation", "expected true or false"),
    ("string-for-array", "dvrk-priority", _set("robots[0].base.xyz", "origin"), "robots[0].base.xyz",
     "expected an array"),
    ("nan", "dvrk-priority", _set("controller.eta", math.nan), "controller.eta", "expected a finite number"),
    ("inf", "dvrk-priority", _set("teleop.master_timeout_s", math.inf), "teleop.master_timeout_s",
     "expected a finite number"),
    ("nan-in-array", "dvrk-priority", _set("robots[1].base.xyz[1]", math.nan), "robots[1].base.xyz[1]",
     "expected a finite number"),
    ("xyz-two-numbers", "dvrk-priority", _set("robots[1].base.xyz", [0.0, 0.1]), "robots[1].base.xyz",
     "expected 3 numbers"),
    ("missing-key", "dvrk-priority", _del("pairs", 0, "master"), "pairs[0].master", "a required key is missing"),
    ("no-robots", "dvrk-priority", _set("robots", []), "robots", "expected at least 1 items"),
    ("bad-name", "dvrk-priority", _set("robots[0].name", "1 left"), "robots[0].name", "expected a name"),
    ("duplicate-robot", "dvrk-priority", _set("robots[1].name", "left"), "robots[1].name", "already called 'left'"),
    ("pair-unknown-master", "dvrk-priority", _set("pairs[0].master", "MTMX"), "pairs[0].master",
     "no master 'MTMX'; masters: MTML, MTMR"),
    ("pair-unknown-robot", "dvrk-priority", _set("pairs[1].robot", "middle"), "pairs[1].robot",
     "no robot 'middle'; robots: left, right"),
    ("robot-two-masters", "dvrk-priority", _set("pairs[1].robot", "left"), "pairs[1].robot",
     "robot 'left' is already driven by pairs[0]: one master per robot"),
    ("master-two-robots", "dvrk-priority", _set("pairs[1].master", "MTML"), "pairs[1].master",
     "master 'MTML' already drives a robot in pairs[0]"),
    ("constraint-unknown-robot", "dvrk-priority", _set("constraints[1].robot", "centre"), "constraints[1].robot",
     "no robot 'centre'"),
    ("shaft-unknown-robot", "dvrk-priority", _set("constraints[0].robots[1]", "x"), "constraints[0].robots[1]",
     "no robot 'x'"),
    ("unknown-frame", "dvrk-priority", _set("constraints[1].at", "elbow"), "constraints[1].at",
     "expected one of 'tip' or 'shaft'"),
    ("unknown-kind", "dvrk-priority", _set("constraints[1].kind", "torus"), "constraints[1]",
     "expected kind one of"),
    ("unknown-driver", "dvrk-priority", _set("robots[0].device.driver", "ethercat"), "robots[0].device",
     "expected driver one of 'can402', 'crtk_zenoh', 'mock', 'sim'"),
    ("unknown-script", "dvrk-priority", _set("masters[0].operator.script", "dance"), "masters[0].operator",
     "expected script one of"),
    ("eta-period", "dvrk-priority", _set("controller.eta", 600.0), "controller.eta",
     "eta * period must be <= 0.5"),
    ("eta_d-period", "dvrk-priority", _set("controller.eta_d", 60.0), "controller.eta_d",
     "eta_d * period must be <= 0.05"),
    ("eta_d-period-fixture", "dvrk-priority", _set("constraints[1].eta_d", 100.0), "constraints[1].eta_d",
     "eta_d * period must be <= 0.05"),
    ("d_safe-zero", "dvrk-priority", _set("constraints[0].d_safe", 0.0), "constraints[0].d_safe",
     "expected a number > 0"),
    ("d_safe-negative", "dvrk-priority", _set("constraints[1].d_safe", -0.001), "constraints[1].d_safe",
     "expected a number >= 0"),
    ("shaft-d_safe-below-radii", "dvrk-priority", _set("constraints[0].d_safe", 0.005), "constraints[0].d_safe",
     "expected more than the sum of the shaft radii (8 mm)"),
    ("entry-radius-zero", "infant-peg-transfer", _set("constraints[1].radius", 0.0), "constraints[1].radius",
     "expected a number >= 0.0005"),
    ("entry-radius-1e-9", "infant-peg-transfer", _set("constraints[1].radius", 1e-9), "constraints[1].radius",
     "expected a number >= 0.0005"),
    ("cuboid-zero-size", "infant-peg-transfer", _set("constraints[0].max", [-0.045, -0.025, -0.02]),
     "constraints[0].max", "a box of positive size"),
    ("registration-scaled", "dvrk-priority", _set("pairs[0].registration", {"matrix": ROT_SCALED}),
     "pairs[0].registration.matrix", "expected a rotation"),
    ("registration-mirror", "dvrk-priority", _set("pairs[0].registration", {"matrix": ROT_MIRROR}),
     "pairs[0].registration.matrix", "expected a rotation (orthonormal, determinant +1)"),
    ("scale-zero", "dvrk-priority", _set("pairs[0].scale", 0.0), "pairs[0].scale", "expected a number > 0"),
    ("scale-negative", "dvrk-priority", _set("pairs[1].scale", -0.5), "pairs[1].scale", "expected a number > 0"),
    ("joint-limit-looser", "dvrk-priority", _set("robots[0].joint_limits", {"max": [10.0] * 6}),
     "robots[0].joint_limits.max", "overrides may only tighten"),
    ("joint-limit-length", "dvrk-priority", _set("robots[0].joint_limits", {"min": [0.0] * 5}),
     "robots[0].joint_limits.min", "expected 6 numbers (one per joint)"),
    ("lambda-length", "dvrk-priority", _set("robots[0].lambda", [0.01] * 5), "robots[0].lambda",
     "expected 6 numbers (one per joint of psm)"),
    ("force-above-driver", "dvrk-priority", _set("pairs[0].force_max", 50.0), "pairs[0].force_max",
     "expected at most 40 N, the limit of master 'MTML' (driver 'sim')"),
    ("period-10ms-infant", "infant-peg-transfer", _set("loop.period_s", 0.01), "loop.period_s",
     "expected a period in [0.0001, 0.005] s, the range driver 'sim' of robots[0] (left) serves"),
    ("period-30ms", "dvrk-priority", _set("loop.period_s", 0.03), "loop.period_s", "expected a period in"),
    ("period-100ms", "dvrk-priority", _set("loop.period_s", 0.1), "loop.period_s", "expected a period in"),
    ("tracking-rad-10", "dvrk-priority", _set("teleop.tracking_error_limit_rad", 10.0),
     "teleop.tracking_error_limit_rad", "expected a number <= 0.5"),
    ("tracking-m-1", "dvrk-priority", _set("teleop.tracking_error_limit_m", 1.0), "teleop.tracking_error_limit_m",
     "expected a number <= 0.05"),
    ("overruns-10000", "dvrk-priority", _set("loop.overrun_fault_count", 10000), "loop.overrun_fault_count",
     "expected a number <= 100"),
    ("qp-failures-10000", "dvrk-priority", _set("teleop.qp_failures_to_fault", 10000), "teleop.qp_failures_to_fault",
     "expected a number <= 20"),
    ("master-timeout-1s", "dvrk-priority", _set("teleop.master_timeout_s", 1.0), "teleop.master_timeout_s",
     "expected a number <= 0.05"),
    ("timeout-below-two-periods", "dvrk-priority", _set("teleop.slave_timeout_s", 0.001), "teleop.slave_timeout_s",
     "expected at least 2 periods"),
    ("alignment-90deg", "dvrk-priority", _set("teleop.alignment_tolerance_deg", 90.0), "teleop.alignment_tolerance_deg",
     "expected a number <= 15"),
    ("hand-stiffness-1e-9", "dvrk-priority", _set("sim.hand_stiffness", 1e-9), "sim.hand_stiffness",
     "expected a number >= 10"),
    ("handle-mass-0", "dvrk-priority", _set("sim.handle_mass", 0.0), "sim.handle_mass",
     "expected a number >= 0.01"),
    ("handle-mass-1e-320", "dvrk-priority", _set("sim.handle_mass", 1e-320), "sim.handle_mass",
     "expected a number >= 0.01"),
    ("hand-damping-negative", "dvrk-priority", _set("sim.hand_damping", -1.0), "sim.hand_damping",
     "expected a number >= 0"),
    ("cpu-huge", "dvrk-priority", _set("loop.realtime", {"cpu": 2 ** 63 - 1}), "loop.realtime.cpu",
     "expected a number <= 1023"),
    ("cpu-absent", "dvrk-priority", _set("loop.realtime", {"cpu": (os.cpu_count() or 1)}), "loop.realtime.cpu",
     "this machine has CPUs 0.."),
    ("time-limit-above-period", "dvrk-priority", _set("controller.time_limit_s", 0.005), "controller.time_limit_s",
     "expected at most the period"),
    ("beta-one", "dvrk-priority", _set("controller.beta", 1.0), "controller.beta", "motion is undetermined"),
    ("beta-and-weights", "dvrk-priority", _set("controller.weights", {"left": 1.0, "right": 1.0}), "controller",
     "give beta (two robots) or weights (per robot), not both"),
    ("weights-unknown-robot", "three-psm", _set("controller.weights.middle", 1.0), "controller.weights.middle",
     "no robot 'middle'"),
    ("beta-three-robots", "three-psm", lambda d: W.apply_overrides(
        {k: v for k, v in d.items()}, {"controller": {"beta": 0.5}}), "controller.beta",
     "beta weighs two robots; this workcell has 3: use weights"),
    ("sim-robot-no-placement", "dvrk-priority", _del("robots", 0, "placement"), "robots[0].placement",
     "a simulated robot (driver 'sim') needs its initial placement"),
    ("sim-master-no-operator", "dvrk-priority", _del("masters", 1, "operator"), "masters[1].operator",
     "a simulated master (driver 'sim') needs an operator script"),
    ("two-orientations", "dvrk-priority", _set("robots[0].base.rpy", [0.0, 0.0, 0.0]), "robots[0].base",
     "give one of rpy, quat, aim or matrix, not rpy and aim"),
    ("placement-q0-length", "dvrk-priority", _set("robots[0].placement", {"q0": [0.0] * 5}), "robots[0].placement.q0",
     "expected 6 numbers (one per joint)"),
    ("urdf-missing", "dvrk-priority", _set("robots[0].model", {"urdf": "nope.urdf", "tip_frame": "tool_tip"}),
     "robots[0].model", "cannot read URDF"),
    ("duplicate-constraint", "dvrk-priority", _set("constraints[1].name", "shaft_shaft"), "constraints[1].name",
     "another constraint is already called 'shaft_shaft'"),
]


def test_there_are_at_least_forty_bad_files():
    assert len(BAD) >= 40 and len({b[0] for b in BAD}) == len(BAD)


@pytest.mark.parametrize("case", BAD, ids=[b[0] for b in BAD])
def test_a_bad_file_names_the_key_and_what_to_change(case):
    _, base, change, path, phrase = case
    errors = _errors(change(copy.deepcopy(_data(base))))
    texts = [e.text("run.toml") for e in errors]
    mine = [t for t in texts if t.startswith(f"run.toml: {path}: ")]
    assert mine, texts
    assert any(phrase in t for t in mine), texts


def test_the_message_format_is_file_key_expected_found():
    d = _data("dvrk-priority")
    d["robots"][1]["base"]["xyz"] = [0.0, 0.1]
    errors = _errors(d)
    assert errors[0].text("run.toml") == "run.toml: robots[1].base.xyz: expected 3 numbers, found [0.0, 0.1]"


def test_every_error_is_reported_at_once():
    d = _data("dvrk-priority")
    d["loop"]["period_s"] = "fast"
    d["controller"]["eta"] = math.nan
    d["robots"][0]["base"]["xyz"] = [0.0]
    d["pairs"][0]["scale"] = -1.0
    paths = [e.path for e in _errors(d)]
    assert {"loop.period_s", "controller.eta", "robots[0].base.xyz", "pairs[0].scale"} <= set(paths)


def test_files_that_are_not_utf8_or_nest_too_deeply_give_a_message(tmp_path):
    p = tmp_path / "latin1.toml"
    p.write_bytes('name = "caf\xe9"\n'.encode("latin-1"))
    with pytest.raises(W.ConfigError, match=r"\(file\): expected UTF-8 text; byte 11 is not"):
        W.load(p)
    deep = tmp_path / "deep.toml"
    deep.write_text("x = " + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(W.ConfigError, match="nested too deeply"):
        W.load(deep)
    tables = tmp_path / "tables.toml"
    tables.write_text("x = " + "{a = " * 3000 + "1" + "}" * 3000 + "\n")
    with pytest.raises(W.ConfigError, match="nested too deeply"):
        W.load(tables)
    assert cli.main(["check-config", str(deep)]) == cli.EXIT_CONFIG


def test_command_line_overrides_are_validated_with_the_file(capsys, tmp_path):
    rc = cli.main(["run", "--scenario", "three-psm", "--beta", "0.5", "--out", str(tmp_path), "--quiet"])
    assert rc == cli.EXIT_CONFIG
    assert "controller: give beta (two robots) or weights (per robot), not both" in capsys.readouterr().err
    rc = cli.main(["run", "--config", str(CONFIGS / "dvrk-priority.toml"), "--scenario", "dvrk-priority",
                   "--out", str(tmp_path)])
    assert rc == cli.EXIT_USAGE


# ----------------------------------------------------------------------------- URDF models
def _urdf_workcell(tmp_path, urdf_text: str, **model) -> dict:
    (tmp_path / "arm.urdf").write_text(urdf_text)
    d = _data("dvrk-priority")
    spec = M.get_spec("psm")
    d["robots"][0]["model"] = {"urdf": "arm.urdf", "tip_frame": spec.tip_frame, "shaft_frame": spec.shaft_frame,
                               "shaft_length": spec.shaft_length, "shaft_radius": spec.shaft_radius, **model}
    return d


def test_a_lab_urdf_loads_and_gives_the_same_scene_as_the_built_in_model(tmp_path):
    d = _urdf_workcell(tmp_path, M.get_spec("psm").urdf.read_text())
    wc = W.parse(d, "lab.toml", base_dir=tmp_path)
    a, b = A.build_scene(wc), A.build_scene(W.load(CONFIGS / "dvrk-priority.toml"))
    assert np.array_equal(a.q0[0], b.q0[0])
    a.kins[0].update(a.q0[0])
    b.kins[0].update(b.q0[0])
    assert np.allclose(a.kins[0].J6, b.kins[0].J6) and np.allclose(a.kins[0].shaft_p, b.kins[0].shaft_p)


def test_a_urdf_without_the_named_frame_or_broken_is_an_error_saying_which(tmp_path):
    d = _urdf_workcell(tmp_path, M.get_spec("psm").urdf.read_text(), tip_frame="no_such_frame")
    (e,) = [e for e in _errors(d, base_dir=tmp_path) if e.path == "robots[0].model"]
    assert "tip_frame 'no_such_frame' is not a frame of arm.urdf; its frames: " in e.message
    d = _urdf_workcell(tmp_path, "<robot name='x'><link name='a'>")
    (e,) = [e for e in _errors(d, base_dir=tmp_path) if e.path == "robots[0].model"]
    assert "does not load" in e.message


# ----------------------------------------------------------------------------- start-up checks
def test_a_robot_that_starts_inside_a_fixture_is_reported_and_not_enabled(tmp_path, capsys):
    """The board plane moved up to 20 mm: the right tool (tip at 10 mm) starts inside the
    restricted zone. check-config says so, and a run does not enable (FAULT, by name and distance)."""
    path = shipped_variant(tmp_path, "dvrk-priority", {"offset = 0.0 ": "offset = 0.02 "})
    assert cli.main(["check-config", str(path)]) == cli.EXIT_CONFIG
    assert "board inside the restricted zone (distance -10.000 mm, d_safe 2.000 mm)" in capsys.readouterr().err
    res = run_workcell(W.load(path, {"duration_s": 0.2}))
    b = res.bridge
    assert b.state is TeleopState.FAULT and b.fault_reason.startswith("bridge: not enabling: board inside")
    (ev,) = [e for e in b.events if e.code == "start_in_fixture"]
    assert ev.message == ("not enabling: board inside the restricted zone (distance -10.000 mm, d_safe 2.000 mm); "
                          "move the robot out by hand and enable again")
    assert not any(e.code == "enabled" for e in b.events)
    rec = res.bridge.recorder    # the right robot was held where it stands (one encoder quantum)
    assert rec.n > 100 and np.allclose(rec.q_cmd[rec.n - 1, b.qp.cols[1]], b.scene.q0[1], atol=2e-5)


def test_a_safe_zone_start_outside_is_reported_too():
    d = _data("infant-peg-transfer")
    d["constraints"][1]["center"] = [-0.03, 0.01, 0.08]   # the left entry point 10 mm off the shaft
    wc = W.parse(d, "run.toml")
    sc = A.build_scene(wc)
    from bridge.watchdogs import fixture_violations

    found = fixture_violations(sc.constraints, sc.kins, sc.q0)
    assert [f[0] for f in found] == ["left/entry_sphere"] and found[0][3] == "safe"
    assert 9e-3 < found[0][1] < 11e-3


# ----------------------------------------------------------------------------- workcells from files alone
def test_three_psms_with_shaft_shaft_fixtures_run_from_the_file_alone():
    """deploy/configs/three-psm.toml: all three operators drive their tools into the middle of
    the site; the three shaft-shaft fixtures hold, and the left tool (weight 0.5) tracks better
    than the others (0.25 each)."""
    res = run_workcell(W.load(CONFIGS / "three-psm.toml"))
    s = res.summary
    assert s["final_state"] == "FOLLOWING" and not s["faults"]
    c = s["constraints"]
    for name in ("left-front", "front-right", "left-right"):
        assert c[name]["max_violation_mm"] <= 0.05, c[name]
    assert min(c[n]["min_distance_mm"] for n in ("left-front", "front-right")) < 9.0 + 0.1   # they pressed
    err = {r: s["robots"][r]["tracking_error_mm"]["max"] for r in ("left", "front", "right")}
    assert err["left"] < min(err["front"], err["right"]), err


ONE_PSM = """
name = "one-psm"
[controller]
eta = 20.0
eta_d = 5.0
[[robots]]
name = "psm"
model = "psm"
base = { xyz = [0.0, 0.0, 0.10], rpy = [0.0, 0.0, 0.0] }
device = { driver = "mock" }
placement = { tip = [0.0, 0.0, 0.02], guess = [0.0, 0.0, 0.08, 0.0, 0.0, 0.0] }
[[masters]]
name = "touch"
device = { driver = "mock" }
operator = { script = "waypoints", waypoints = [{ tip = [0.03, 0.0, -0.01], hold_s = 1.0 }] }
[[pairs]]
master = "touch"
robot = "psm"
scale = 0.5
registration = { rpy = [0.0, 0.0, 1.5707963267948966] }
[[constraints]]
name = "floor"
kind = "plane"
robot = "psm"
normal = [0.0, 0.0, 1.0]
point = [0.0, 0.0, 0.005]
d_safe = 0.001
[[constraints]]
name = "vessel"
kind = "point_point"
robot = "psm"
other = { position = [0.015, 0.0, 0.008] }
d_safe = 0.004
"""


def test_one_psm_with_a_plane_and_a_point_point_fixture_runs_from_the_file_alone(tmp_path):
    """A straight path from (0, 0, 20) mm to (30, 0, -10) mm passes through a 4 mm sphere around a
    vessel point at (15, 0, 8) mm and ends below a floor at 5 mm: both fixtures hold, both bind,
    and the registration (90 deg about z) maps the master's motion."""
    p = tmp_path / "one.toml"
    p.write_text(ONE_PSM)
    res = run_workcell(W.load(p))
    s = res.summary
    assert s["final_state"] == "FOLLOWING" and not s["faults"]
    floor, vessel = s["constraints"]["floor"], s["constraints"]["vessel"]
    assert floor["max_violation_mm"] <= 0.05 and vessel["max_violation_mm"] <= 0.05
    assert floor["min_distance_mm"] < 1.0 + 0.1      # resting on the floor at d_safe
    assert vessel["min_distance_mm"] < 4.0 + 0.5     # went round the vessel (the straight path is 3 mm from it)
    tip = res.metrics["tips"][-1, 0]
    assert tip[0] > 0.025 and abs(tip[1]) < 2e-3     # got there in x (the master moved along its -y)
    assert res.scenario.operators["touch"].waypoints[0].position[1] < -0.05


# ----------------------------------------------------------------------------- properties
def _numeric_leaves(node, path=""):
    if isinstance(node, bool):
        return
    if isinstance(node, (int, float)):
        yield path, node
    elif isinstance(node, dict):
        for k, v in node.items():
            yield from _numeric_leaves(v, f"{path}.{k}" if path else k)
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _numeric_leaves(v, f"{path}[{i}]")


def _schema_at(path: str, node: dict):
    """The JSON-schema node of a key path in ``node`` (the parsed file), following $refs, nullable
    unions and tagged unions."""
    import re

    schema = W.json_schema()
    defs = schema["$defs"]
    s, data = schema, node
    for part in [p for p in re.split(r"\.|\[(\d+)\]", path) if p]:
        s = _resolve(s, defs, data)
        if part.isdigit():
            s, data = s["items"], data[int(part)]
        else:
            props = s.get("properties")
            s = props[part] if props and part in props else s.get("additionalProperties", {})
            data = data[part]
    return _resolve(s, defs, data)


def _resolve(s, defs, data):
    while True:
        if "$ref" in s:
            s = defs[s["$ref"].split("/")[-1]]
        elif "anyOf" in s or "oneOf" in s:
            options = [o for o in s.get("anyOf", s.get("oneOf", [])) if o.get("type") != "null"]
            picked = options[0]
            for o in options:
                o2 = defs[o["$ref"].split("/")[-1]] if "$ref" in o else o
                tag = next((t for t in ("driver", "kind", "script") if t in o2.get("properties", {})), None)
                if tag and isinstance(data, dict) and o2["properties"][tag].get("const") == data.get(tag):
                    picked = o
                elif not tag and o2.get("type") == ("array" if isinstance(data, list) else
                                                     "object" if isinstance(data, dict) else "number"):
                    picked = o
            s = picked
        else:
            return s


LEAVES = {p.stem: list(_numeric_leaves(tomllib.loads(p.read_text()))) for p in SHIPPED}
LEAF_CASES = [(name, path) for name, leaves in LEAVES.items() for path, _ in leaves]


@settings(max_examples=60)
@given(case=st.sampled_from(LEAF_CASES), bad=st.sampled_from(["nan", "inf", "string"]))
def test_a_number_made_nan_inf_or_a_string_is_an_error_naming_that_key(case, bad):
    name, path = case
    value = {"nan": math.nan, "inf": -math.inf, "string": "12"}[bad]
    d = W.apply_overrides(_data(name), {path: value})
    paths = [e.path for e in _errors(d)]
    assert path in paths, (path, paths)


@settings(max_examples=60)
@given(case=st.sampled_from(LEAF_CASES))
def test_a_negative_number_where_the_schema_forbids_it_is_an_error_naming_that_key(case):
    name, path = case
    data = _data(name)
    s = _schema_at(path, data)
    lower = s.get("minimum", s.get("exclusiveMinimum"))
    value = -abs(dict(LEAVES[name])[path]) - 1.0
    d = W.apply_overrides(data, {path: value})
    if lower is not None and lower >= 0:
        assert path in [e.path for e in _errors(d)], path
    else:
        try:   # allowed by the schema; a whole-file rule may still object, but never with a crash
            W.parse(d, "run.toml")
        except W.ConfigError:
            pass


@st.composite
def workcells(draw):
    """Random valid workcells: 1-3 PSMs at random places, mock or sim devices, a master and a
    pair each, random fixtures between and on them."""
    n = draw(st.integers(1, 3))
    f = st.floats(-0.3, 0.3, allow_nan=False)
    robots, masters, pairs, cons = [], [], [], []
    spec = M.get_spec("psm")
    for i in range(n):
        xyz = [draw(f), draw(f), draw(st.floats(0.05, 0.3))]
        q0 = [draw(st.floats(-0.5, 0.5)), draw(st.floats(-0.5, 0.5)), draw(st.floats(0.05, 0.2)), 0.0, 0.0, 0.0]
        robots.append({"name": f"r{i}", "model": "psm", "base": {"xyz": xyz, "aim": [0.0, 0.0, 0.0]},
                       "device": {"driver": draw(st.sampled_from(["sim", "mock"]))}, "placement": {"q0": q0}})
        masters.append({"name": f"m{i}", "device": {"driver": draw(st.sampled_from(["sim", "mock"]))},
                        "operator": {"script": "waypoints", "waypoints": [{"tip": [draw(f), draw(f), draw(f)]}]}})
        pairs.append({"master": f"m{i}", "robot": f"r{i}", "scale": draw(st.floats(0.1, 2.0)),
                      "force_max": draw(st.floats(1.0, 40.0))})
        cons.append({"name": f"p{i}", "kind": "plane", "robot": f"r{i}", "normal": [0.0, 0.0, 1.0],
                     "offset": draw(f), "d_safe": draw(st.floats(0.0, 0.01))})
    for i in range(n - 1):
        cons.append({"name": f"s{i}", "kind": "shaft_shaft", "robots": [f"r{i}", f"r{i + 1}"],
                     "d_safe": draw(st.floats(2.0 * spec.shaft_radius + 1e-4, 0.05))})
    d = {"robots": robots, "masters": masters, "pairs": pairs, "constraints": cons,
         "controller": {"eta": draw(st.floats(0.1, 500.0)), "eta_d": draw(st.floats(0.1, 50.0))}}
    if n == 2 and draw(st.booleans()):
        d["controller"]["beta"] = draw(st.floats(0.01, 0.99))
    return d


@settings(max_examples=40)
@given(d=workcells())
def test_random_valid_workcells_load_and_build(d):
    wc = W.parse(d, "random.toml")
    sc = A.build_scene(wc)
    assert [k.name for k in sc.kins] == [r["name"] for r in d["robots"]]
    assert len(sc.constraints) == len(d["constraints"]) + len(d["robots"])   # + joint limits


def test_every_shipped_file_round_trips_through_the_builder():
    for p in SHIPPED:
        wc = W.load(p)
        system = A.build(wc)
        assert len(system.slaves) == len(wc.robots) and len(system.masters) == len(wc.masters)
        assert system.duration_s > 1.0


def test_at_the_longest_period_the_simulated_drivers_serve_the_infant_fixtures_hold():
    """The simulated drivers serve periods up to 5 ms (at 10 ms a safety review saw the entry
    sphere crossed by 0.08-4.7 mm, still FOLLOWING). At 5 ms (watchdogs at 3 periods) the infant
    workcell keeps its cuboids and stays within 0.15 mm of its entry spheres. Measured on this
    code: one transfer 0.101 mm (left entry sphere), two 0.018 mm; at 4 ms 0.015 / 0 mm, at 2 and
    3 ms 0. The 0.1 mm is the infant arm's period-2 chatter at the Table II gains (joint1
    alternating about +-0.15 rad/s from one cycle to the next while the shaft sits in its 2 mm
    entry sphere; README "Known limits"), which grows with the period; the bound is what a 5 ms
    loop is allowed to do, not a target."""
    from drivers.mock import EMULATED_PERIOD_RANGE_S

    T = EMULATED_PERIOD_RANGE_S[1]
    from bridge.scenario_run import run_scenario

    for transfers in (1, 2):
        ov = {"loop.period_s": T, "teleop.master_timeout_s": 3 * T, "teleop.slave_timeout_s": 3 * T,
              "masters[0].operator.transfers": transfers, "masters[1].operator.transfers": transfers}
        s = run_scenario("infant-peg-transfer", ov).summary
        assert not s["faults"] and s["period_s"] == T
        assert transfers != 1 or s["final_state"] == "FOLLOWING"
        worst = {k: c["max_violation_mm"] for k, c in s["constraints"].items()}
        assert max(worst.values()) <= 0.15, worst
        assert max(v for k, v in worst.items() if "cuboid" in k) <= 0.05, worst
    with pytest.raises(W.ConfigError, match="expected a period in"):
        W.load(W.shipped("infant-peg-transfer"), {**ov, "loop.period_s": 2 * T})


@pytest.mark.parametrize("name, line", [("dvrk-zenoh", "realtime = true\n"),
                                        ("infant-can", "realtime = true                 # drives (real or sim-can's) run on the real clock\n")])
def test_real_hardware_is_refused_on_the_simulated_clock(tmp_path, capsys, name, line):
    """Simulated time runs as fast as the CPU: real drives or a dVRK would get setpoints computed for
    periods that did not pass. A workcell with a real-device driver must say realtime = true."""
    path = shipped_variant(tmp_path, name, {line: "realtime = false\n"})
    assert cli.main(["check-config", str(path)]) == cli.EXIT_CONFIG
    err = capsys.readouterr().err
    assert "realtime: driver " in err and "set realtime = true (or run --realtime)" in err
    assert err.count("set realtime = true") == 1          # one line for the file, not one per device
    assert W.load(path, {"realtime": True}).realtime      # the flag's override makes it valid


def test_every_violated_fixture_is_found_whatever_comes_first_and_each_is_described():
    """The check before enabling looks at every constraint, also those after the joint limits in
    the list (which it skips: a joint beyond its limit is the QP's to bring back), and the message
    names each violated row, safe and restricted zones each in its own words, "; " between them."""
    from bridge.watchdogs import describe_violations, fixture_violations
    from controllers.constraints import JointLimits

    d = _data("infant-peg-transfer")
    d["constraints"][1]["center"] = [-0.03, 0.01, 0.08]   # the left entry point 10 mm off the shaft
    sc = A.build_scene(W.parse(d, "run.toml"))
    limits = [c for c in sc.constraints if isinstance(c, JointLimits)]
    others = [c for c in sc.constraints if not isinstance(c, JointLimits)]
    assert limits and others
    found = fixture_violations([*limits, *others], sc.kins, sc.q0)
    assert [f[0] for f in found] == ["left/entry_sphere"]
    two = [("a/plane", 0.001, 0.002, "restricted"), ("b/entry", 0.012, 0.002, "safe")]
    assert describe_violations(two) == ("a/plane inside the restricted zone (distance 1.000 mm, d_safe 2.000 mm); "
                                        "b/entry outside the safe zone (distance 12.000 mm, d_safe 2.000 mm)")


@pytest.mark.parametrize("zone", ["restricted", "safe"])
def test_a_robot_exactly_at_d_safe_is_no_fixture_violation(zone):
    """At exactly d_safe a robot is on the boundary the VFI allows (d >= d_safe restricted, d <=
    d_safe safe): not a violation; a hair inside is. A plane through z = 0 and d_safe the tip's z
    make the distance equal d_safe to the last bit."""
    from bridge.watchdogs import fixture_violations
    from controllers import constraints as C

    sc = A.build_scene(W.parse(_data("infant-peg-transfer"), "run.toml"))
    k = sc.kins[0]
    k.update(sc.q0[0])
    z = float(k.t[2])
    assert z > 0.0
    for d_safe, violated in ((z, False), (np.nextafter(z, np.inf if zone == "restricted" else -np.inf), True)):
        plane = C.PointPlane("floor", C.RobotPoint(0), [[0.0, 0.0, 1.0]], [0.0], zone=zone, d_safe=float(d_safe))
        found = fixture_violations([plane], sc.kins, sc.q0)
        assert bool(found) is violated, (zone, d_safe, found)
