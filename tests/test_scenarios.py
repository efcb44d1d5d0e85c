"""The paper's experiments as simulated scenarios, at durations that keep CI fast.

Everything here is computed from the simulated encoder readings (servo lag, one cycle of delay,
quantization), as the paper computed its figures from the robots' encoders.
"""
import json

import numpy as np
import pytest

from bridge import cli
from bridge.scenario_run import run_scenario

HOLD_S = 3.0  # the left operator's push at the last peg (the full run holds 5 s)


@pytest.fixture(scope="module")
def dvrk_runs():
    return {beta: run_scenario("dvrk-priority", beta=beta, controller={"hold_s": HOLD_S})
            for beta in (0.5, 0.99, 0.01)}


def _final(res, robot):
    return res.summary["robots"][robot]["tracking_error_mm"]["final"]


def _closest_to_last_peg_mm(res):
    peg = np.array(res.scenario.meta["pegs"][-1])
    return float(np.nanmin(np.linalg.norm(res.metrics["tips"][:, 0] - peg, axis=1))) * 1e3


@pytest.mark.parametrize("beta", [0.5, 0.99, 0.01])
def test_dvrk_beta_splits_the_final_tracking_errors(dvrk_runs, beta):
    res = dvrk_runs[beta]
    s = res.summary
    assert set(s["robots"]) == {"left", "right"}
    assert s["final_state"] == "FOLLOWING" and not s["faults"]
    left, right = _final(res, "left"), _final(res, "right")
    assert left + right > 5.0                       # the push really needed added tracking error
    frac_left = left / (left + right)
    assert abs(frac_left - (1.0 - beta)) <= 0.15, (left, right)
    assert s["constraints"]["shaft_shaft"]["max_violation_mm"] <= 0.05
    assert s["constraints"]["right/board/+z"]["max_violation_mm"] <= 0.05
    assert all(j["max_violation"] == 0.0 for j in s["joint_limits"].values())


def test_dvrk_low_priority_left_tool_cannot_reach_the_last_peg(dvrk_runs):
    closest = {b: _closest_to_last_peg_mm(r) for b, r in dvrk_runs.items()}
    # measured here: 0.13 mm (0.99), 2.8 mm (0.5), 6.8 mm (0.01) from the peg's centre
    assert closest[0.99] < 1.0                           # it gets there and pushes on
    assert closest[0.01] > 5.0                           # it does not get there
    assert closest[0.99] < closest[0.5] < closest[0.01]
    forces = {b: r.summary["masters"]["MTML"]["force_N"]["max"] for b, r in dvrk_runs.items()}
    assert forces[0.01] > forces[0.5] > forces[0.99]


def test_infant_peg_transfer_keeps_entry_spheres_and_cuboids():
    res = run_scenario("infant-peg-transfer", controller={"transfers": 1})
    s = res.summary
    c = s["constraints"]
    assert s["final_state"] == "FOLLOWING" and not s["faults"]
    entry = max(c[f"{side}/entry_sphere"]["max_violation_mm"] for side in ("left", "right"))
    planes = max(v["max_violation_mm"] for k, v in c.items() if "/cuboid/" in k)
    assert entry <= 0.05
    assert planes <= 0.014
    # the operator really pressed: shafts at the sphere boundary and tips near the walls
    assert min(c[f"{side}/entry_sphere"]["max_distance_mm"] for side in ("left", "right")) > 1.9
    assert min(v["min_distance_mm"] for k, v in c.items() if "/cuboid/" in k) < 0.5
    assert len([k for k in c if "/cuboid/" in k]) == 12
    # the right operator clutched once and came back
    codes = [e["code"] for e in s["events"] if e["source"] == "right"]
    assert "clutched" in codes and codes.count("following") >= 2


def test_plain_vfi_leaks_through_the_entry_sphere_and_compensation_fixes_it():
    """Why the drift compensation exists: the plain discrete-time VFI lets the shaft drift out of
    the entry sphere by a fraction of a millimetre (the paper measured 0.5 mm on hardware)."""
    plain = run_scenario("infant-peg-transfer", controller={"transfers": 1, "drift_compensation": False},
                         duration=8.0)
    comp = run_scenario("infant-peg-transfer", controller={"transfers": 1}, duration=8.0)
    worst = lambda r: max(r.summary["constraints"][f"{s}/entry_sphere"]["max_violation_mm"]  # noqa: E731
                          for s in ("left", "right"))
    assert worst(plain) > 0.1
    assert worst(comp) <= 0.05


def test_cli_run_writes_summary_plots_and_events(tmp_path, capsys):
    rc = cli.main(["run", "--scenario", "dvrk-priority", "--beta", "0.3", "--duration", "1.5", "--quiet",
                   "--out", str(tmp_path)])
    assert rc == 0
    run_dir = next(tmp_path.iterdir())
    assert run_dir.name.endswith("-dvrk-priority")
    s = json.loads((run_dir / "summary.json").read_text())
    for key in ("scenario", "beta", "cycles", "period_s", "loop", "robots", "constraints", "masters", "faults"):
        assert key in s
    assert s["beta"] == 0.3 and s["cycles"] == 1500 and s["period_s"] == 0.001
    assert set(s["robots"]["left"]["tracking_error_mm"]) == {"max", "rms", "final"}
    assert {"min_distance_mm", "max_violation_mm"} <= set(s["constraints"]["shaft_shaft"])
    assert set(s["masters"]["MTML"]["force_N"]) == {"max", "rms"}
    assert {"median", "p99", "max"} <= set(s["loop"]["step_time_us"])
    pngs = sorted(p.name for p in run_dir.glob("*.png"))
    assert pngs == ["fig3_trajectories_force.png", "shaft_distance.png"]
    assert all((run_dir / p).stat().st_size > 10_000 for p in pngs)
    assert (run_dir / "events.jsonl").read_text().count("\n") >= 3
    out = capsys.readouterr().out
    assert "shaft_shaft" in out and "tracking error" in out


@pytest.mark.parametrize("argv, message", [
    (["run", "--beta", "1.5"], "--beta: beta must be in (0, 1), got 1.5"),
    (["run", "--beta", "1"], "--beta: beta must be in (0, 1), got 1.0: at 0 or 1 one robot's objective vanishes"),
    (["run", "--beta", "0"], "use 0.99 or 0.01 for near-absolute priority"),
    (["run", "--duration", "-1"], "--duration: expected seconds > 0"),
])
def test_cli_rejects_bad_arguments_clearly(argv, message, capsys):
    assert cli.main(argv) == 3
    assert message in capsys.readouterr().err


def test_cli_realtime_run_on_the_real_clock(tmp_path):
    rc = cli.main(["run", "--realtime", "--duration", "0.5", "--quiet", "--out", str(tmp_path)])
    assert rc == 0
    s = json.loads((next(tmp_path.iterdir()) / "summary.json").read_text())
    assert s["realtime"] is True and s["cycles"] + s["loop"]["skipped_slots"] >= 450
    assert s["loop"]["lateness_us"]["median"] is not None
