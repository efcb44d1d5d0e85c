"""The paper's experiments as simulated scenarios, at durations that keep CI fast.

Everything here is computed from the simulated encoder readings (servo lag, one cycle of delay,
quantization), as the paper computed its figures from the robots' encoders.
"""
import dataclasses
import json
import math
import pathlib

import numpy as np
import pytest

from bridge import cli
from conftest import SLOW_REAL_CLOCK, shipped_variant
from bridge.clock import SimClock
from bridge.recorder import Recorder, joint_limit_summary
from bridge.runtime import LoopConfig, Runner
from bridge.scenario_run import run_scenario
from bridge.teleop import Bridge, PairConfig, TeleopParams, TeleopState
from controllers import constraints as C
from controllers import quaternion as Q
from sim_backends.operator import ScriptedOperator, SimMaster, Waypoint
from bridge import assemble as A
from bridge.assemble import SimOptions, build, hard_stops
from bridge import workcell as W
from sim_backends.scenes import dvrk_scene
from sim_backends.servo import SimSlave

HOLD_S = 3.0  # the left operator's push at the last peg (the full run holds 5 s)
INFANT_ONE_TRANSFER = {"masters[0].operator.transfers": 1, "masters[1].operator.transfers": 1}


@pytest.fixture(scope="module")
def dvrk_runs():
    return {beta: run_scenario("dvrk-priority", {"masters[0].operator.hold_s": HOLD_S}, beta=beta)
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
    board = s["constraints"]["board"]
    assert board["max_violation_mm"] <= 0.05
    assert board["min_distance_mm"] <= board["d_safe_mm"] + 0.05  # the right tool pressed the board
    assert all(j["max_violation"] == 0.0 for j in s["joint_limits"].values())


def test_dvrk_low_priority_left_tool_cannot_reach_the_last_peg(dvrk_runs):
    closest = {b: _closest_to_last_peg_mm(r) for b, r in dvrk_runs.items()}
    # measured here: 0.12 mm (0.99), 2.7 mm (0.5), 6.8 mm (0.01) from the peg's centre
    assert closest[0.99] < 1.0                           # it gets there and pushes on
    assert closest[0.01] > 5.0                           # it does not get there
    assert closest[0.99] < closest[0.5] < closest[0.01]
    forces = {b: r.summary["masters"]["MTML"]["force_N"]["max"] for b, r in dvrk_runs.items()}
    assert forces[0.01] > forces[0.5] > forces[0.99]


def _row(res, name):
    """(column of constraint row ``name`` in the encoder metrics, its constraint)."""
    rows = [(n, c) for c in res.bridge.qp.constraints for n in c.names]
    i = [n for n, _ in rows].index(name)
    return i, rows[i][1]


@pytest.mark.parametrize("beta", [0.5, 0.99, 0.01])
def test_dvrk_right_tool_presses_the_board_and_rests_at_d_safe(dvrk_runs, beta):
    """The right operator pushes the tip into the board (aimed 5 mm below it) once, early, while
    the left tool is far away: the board plane is active and holds the tip at d_safe (2 mm) from
    the encoders, the operator feels it (upward force), and the press is over long before the
    left shaft's push at the last peg."""
    res = dvrk_runs[beta]
    m, rec, meta = res.metrics, res.bridge.recorder, res.scenario.meta
    t = m["t"] - m["t"][0]                                    # script time (the loop starts with the scripts)
    t_press, t_release = meta["board_press"]["pressing_s"]
    col, plane = _row(res, "board")
    d_safe, board = plane.d_safe, m["dist"][:, col]
    pressing = (t >= t_press + 1.0) & (t < t_release)        # after the VFI's approach (eta_d = 5/s)
    assert pressing.sum() > 900
    # held at d_safe, not beyond, while the operator's target lies beyond it
    assert np.all(board[pressing] >= d_safe - 1e-5) and np.all(board[pressing] <= d_safe + 0.1e-3)
    target_z = rec.t_d[m["idx"][pressing], 1, 2]
    assert np.all(target_z < 0.0)                             # below the board surface: > d_safe past the limit
    f = rec.force[m["idx"][pressing], 1]
    fn = np.linalg.norm(f, axis=1)
    assert np.all(fn > 1.0) and np.all(f[:, 2] > 0.95 * fn)   # the right master pushes the hand up
    # before and after the press the board is far (the tip on the central peg, 10 mm up)
    assert np.all(board[(t > 1.0) & (t < meta["board_press"]["start_s"])] > 9e-3)
    back = meta["board_press"]["back_s"]
    assert np.all(board[(t > back + 1.0) & (t < meta["push_s"][0])] > 9e-3)
    peg = np.array(res.scenario.scene.meta["central_peg"])
    assert np.linalg.norm(m["tips"][(t > back + 1.0) & (t < back + 3.0), 1] - peg, axis=1).max() < 1e-3
    # no overlap with the push: the shafts are far apart while pressing and long after
    names = [n for c in res.bridge.qp.constraints for n in c.names]
    shafts = np.min(m["dist"][:, [i for i, n in enumerate(names) if n.startswith("shaft_shaft")]], axis=1)
    d_shaft = res.scenario.scene.meta["d_safe"]
    assert np.all(shafts[(t >= t_press) & (t <= back)] > d_shaft + 0.02)
    assert t[np.argmax(shafts < d_shaft + 1e-3)] > back + 3.0


# --------------------------------------------------------------------------- joint limits under teleoperation
WRIST_YAW = 5          # PSM joint 6, outer_wrist_yaw, limits +-1.396 rad
WRIST_RUN_S = 4.0


def _wrist_into_limit(controller_margin: float = 0.0, opt: SimOptions | None = None):
    """The dVRK scene through the bridge on simulated servos (hard stops beyond the model limits)
    and simulated masters: the right operator turns the master handle 100 deg about the tool's x
    axis, which asks the right wrist yaw for about -1.75 rad, past its -1.396 rad limit and past
    the servo's hard stop. ``controller_margin`` < 0 gives the controller joint limits that much
    wider than the model's (a wrong limit table)."""
    opt = opt or SimOptions()
    sc = dvrk_scene()
    if controller_margin:
        sc.constraints = [C.JointLimits(c.name, c.robot, eta_d=c.eta_d, margin=controller_margin)
                          if c.kind == "joint_limits" and c.robot == 1 else c for c in sc.constraints]
    t_home, r_home = sc.home_targets()
    clock = SimClock(1.0)
    t0 = clock.now()
    slaves = [SimSlave(k.name, k.joint_types, q, bandwidth_hz=opt.servo_bandwidth_hz, delay_cycles=opt.delay_cycles,
                       quantization_rad=opt.quantization_rad, quantization_m=opt.quantization_m, clock=clock,
                       velocity_feedforward=opt.velocity_feedforward, q_min=lo, q_max=hi)
              for k, q, (lo, hi) in zip(sc.kins, sc.q0, (hard_stops(k, opt) for k in sc.kins))]
    masters = []
    for i, r in enumerate(r_home):
        wps = [Waypoint(np.zeros(3), hold_s=WRIST_RUN_S)]
        if i == 1:
            turned = Q.mul(r, Q.from_axis_angle([1.0, 0.0, 0.0], math.radians(100.0)))
            wps = [Waypoint(np.zeros(3), hold_s=0.5), Waypoint(np.zeros(3), hold_s=WRIST_RUN_S, quaternion=turned)]
        op = ScriptedOperator(np.zeros(3), wps, orientation=r, tremor_rms_m=opt.tremor_rms_m, seed=10 + i,
                              events=[(0.0, "operator_present", True)], start_delay_s=t0 + 0.3)
        masters.append(SimMaster(f"MTM{i}", op, hand_stiffness=opt.hand_stiffness, clock=clock,
                                 handle_mass=opt.handle_mass, hand_damping=opt.hand_damping))
    pairs = [PairConfig(side, mst.name, i, scale=0.5, eta_f=350.0, eta_v=10.0, force_max=25.0)
             for i, (side, mst) in enumerate(zip(("left", "right"), masters))]
    b = Bridge(sc, slaves, masters, pairs, TeleopParams(period_s=0.001))
    b.recorder = Recorder(b, int(WRIST_RUN_S / 0.001) + 10)
    Runner(b, LoopConfig(period_s=0.001), clock).run(WRIST_RUN_S)
    return b, slaves


def test_teleoperation_drives_a_wrist_joint_into_its_limit_and_it_stops_there():
    b, slaves = _wrist_into_limit()
    k, rec = b.kins[1], b.recorder
    assert k.model.names[WRIST_YAW + 1] == "outer_wrist_yaw"
    q = rec.q_meas[:rec.n, b.qp.cols[1]]
    assert not [e for e in b.events if e.level in ("fault", "warning")] and b.state is TeleopState.FOLLOWING
    margin = q[:, WRIST_YAW] - k.q_min[WRIST_YAW]             # from the encoders
    assert margin[0] > 1.39                                    # it started 80 deg away ...
    assert np.mean(margin[-100:]) < 2e-4                       # ... and was driven onto the limit
    assert margin.min() >= -1e-5                               # never past it (one encoder quantum)
    true = slaves[1].true_position[WRIST_YAW]
    assert k.q_min[WRIST_YAW] - 1e-5 <= true < k.q_min[WRIST_YAW] + 2e-4
    s = joint_limit_summary(b, rec.q_meas[:rec.n])
    assert s["right/joint_limits"]["max_violation"] <= 1e-5 and s["right/joint_limits"]["min_margin"] < 2e-4
    # the limit is what stops it: the operator still asks for about 20 deg more
    r_d = rec.r_d[rec.n - 1, 1]
    k.update(rec.q_cmd[rec.n - 1, b.qp.cols[1]])
    assert Q.angle_between(r_d, k.r) > math.radians(15.0)


def test_joint_limit_overshoot_shows_in_the_encoder_summary():
    """The simulated servo's hard stops sit beyond the model limits (0.05 rad here), so a
    controller that lets the wrist past its limit (joint-limit rows 0.2 rad too wide) shows a
    violation in the encoder-based summary (with the stops at the model limits, as before, the
    servo clipped there and the summary read 0 whatever the controller did)."""
    opt = SimOptions()
    b, slaves = _wrist_into_limit(controller_margin=-0.2, opt=opt)
    k, rec = b.kins[1], b.recorder
    s = joint_limit_summary(b, rec.q_meas[:rec.n])["right/joint_limits"]
    assert abs(s["max_violation"] - opt.hard_stop_margin_rad) < 1e-3   # it went on to the hard stop
    assert slaves[1].true_position[WRIST_YAW] >= k.q_min[WRIST_YAW] - opt.hard_stop_margin_rad - 1e-9


def test_scenario_servos_have_hard_stops_beyond_the_model_limits():
    opt = SimOptions(hard_stop_margin_rad=0.03, hard_stop_margin_m=0.002)
    scn = build(W.load(W.shipped("dvrk-priority"), {"sim.hard_stop_margin_rad": 0.03, "sim.hard_stop_margin_m": 0.002}))
    for k, slave in zip(scn.scene.kins, scn.slaves):
        margin = np.where(np.array(k.joint_types) == "P", 0.002, 0.03)
        assert np.allclose(slave.q_min, k.q_min - margin) and np.allclose(slave.q_max, k.q_max + margin)
    lo, hi = hard_stops(scn.scene.kins[0], SimOptions(hard_stop_margin_rad=0.0, hard_stop_margin_m=0.0))
    assert np.array_equal(lo, scn.scene.kins[0].q_min) and np.array_equal(hi, scn.scene.kins[0].q_max)
    with pytest.raises(ValueError, match="hard-stop margins"):
        hard_stops(scn.scene.kins[0], SimOptions(hard_stop_margin_rad=-0.01))


@pytest.fixture(scope="module")
def infant_run():
    return run_scenario("infant-peg-transfer", INFANT_ONE_TRANSFER)


def test_infant_peg_transfer_keeps_entry_spheres_and_cuboids(infant_run):
    s = infant_run.summary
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


def test_infant_peg_transfer_on_the_daqp_solver():
    """controller.solver = "daqp" (issue 14): the same scenario keeps the entry spheres and the
    cuboids to the same bounds as OSQP, every step solved by DAQP, no fault."""
    s = run_scenario("infant-peg-transfer", {**INFANT_ONE_TRANSFER, "controller.solver": "daqp"}).summary
    c = s["constraints"]
    assert s["final_state"] == "FOLLOWING" and not s["faults"]
    assert max(c[f"{side}/entry_sphere"]["max_violation_mm"] for side in ("left", "right")) <= 0.05
    assert max(v["max_violation_mm"] for k, v in c.items() if "/cuboid/" in k) <= 0.014
    assert min(c[f"{side}/entry_sphere"]["max_distance_mm"] for side in ("left", "right")) > 1.9
    assert s["qp"]["failures"] == 0, s["qp"]


AT_5MS = {"loop.period_s": 0.005, "teleop.master_timeout_s": 0.015, "teleop.slave_timeout_s": 0.015}


def test_plain_vfi_leaks_through_the_entry_sphere_and_compensation_fixes_it():
    """Why the drift compensation exists: the plain discrete-time VFI lets the shaft drift out of
    the entry sphere (the paper measured 0.5 mm on hardware). At 5 ms, the longest period the
    simulated devices serve: measured 1.45 / 1.79 mm beyond (plain), 0.000 / 0.004 mm (compensated).
    At 1 ms it leaked 0.19 / 0.45 mm only while the massless master handle zig-zagged the commanded
    joint velocities at the cycle rate; with the handle's mass the plain VFI holds there too."""
    plain = run_scenario("infant-peg-transfer", {**INFANT_ONE_TRANSFER, **AT_5MS, "controller.drift_compensation": False},
                         duration=8.0)
    comp = run_scenario("infant-peg-transfer", {**INFANT_ONE_TRANSFER, **AT_5MS}, duration=8.0)
    worst = lambda r: max(r.summary["constraints"][f"{s}/entry_sphere"]["max_violation_mm"]  # noqa: E731
                          for s in ("left", "right"))
    assert worst(plain) > 0.1
    assert worst(comp) <= 0.05


def _period_two_content(res):
    """Per master, the mean of ``|x[k+1] - 2 x[k] + x[k-1]| / 4`` (m, worst axis) of the reported
    master position over cycles where every pair follows (a zig-zag of amplitude A at the cycle
    rate gives A; smooth motion about (2 pi f dt)^2 / 4 of its amplitude), and the lag-1
    autocorrelation of each commanded joint velocity over the same cycles."""
    rec = res.bridge.recorder
    n = rec.n
    following = (rec.state[:n] == TeleopState.FOLLOWING).all(axis=1)
    x = rec.master_pos[:n]
    zig = np.abs(x[2:] - 2.0 * x[1:-1] + x[:-2]).max(axis=2) / 4.0
    zig = zig[following[2:] & following[1:-1] & following[:-2]].mean(axis=0)
    qd = rec.qdot[:n][following]
    ac = np.array([np.corrcoef(qd[1:, j], qd[:-1, j])[0, 1] for j in range(qd.shape[1])])
    return zig, ac, int(following.sum())


AT_2MS = {"loop.period_s": 0.002, "teleop.master_timeout_s": 0.006, "teleop.slave_timeout_s": 0.006}
ZIGZAG_MAX_M = 1e-5      # 10 um; measured with the handle's mass 0.11 um (1 ms), 0.5 um (2 ms): the tremor


@pytest.mark.parametrize("overrides", [{}, AT_2MS], ids=["1ms", "2ms"])
def test_master_handle_does_not_zigzag_under_the_force_feedback(overrides):
    """The simulated master handle has mass: the bridge's Eq. (7) force accelerates it. A massless
    handle (position = hand + R F / k at once) closed an algebraic loop through the master's
    velocity estimate (gain eta_V k_v / k = 1.02 at 1 kHz): the master zig-zagged at the cycle
    rate by 0.6-0.7 mm (1 ms), 1.2-1.3 mm (2 ms) and the commanded joint velocities alternated
    (lag-1 autocorrelation down to -0.99). Measured on these 3 s: zig-zag 0.11 / 0.12 um (1 ms),
    0.45 / 0.50 um (2 ms); autocorrelation >= 0.995 on every joint."""
    zig, ac, n = _period_two_content(run_scenario("infant-peg-transfer", overrides, duration=3.0))
    assert n > 0.9 * 3.0 / overrides.get("loop.period_s", 0.001)
    assert np.all(zig < ZIGZAG_MAX_M), zig
    assert ac.min() > 0.5, ac.round(3)


def test_a_massless_master_handle_would_zigzag(monkeypatch):
    """The same measure on the massless handle (``handle_mass = 0``, the model before): it fails
    (measured 0.60 / 0.71 mm, autocorrelation min -0.985, median -0.775)."""
    sim_options = A.sim_options
    monkeypatch.setattr(A, "sim_options", lambda wc: dataclasses.replace(sim_options(wc), handle_mass=0.0))
    zig, ac, _ = _period_two_content(run_scenario("infant-peg-transfer", duration=3.0))
    assert np.all(zig > 30 * ZIGZAG_MAX_M), zig
    assert ac.min() < -0.5 and np.median(ac) < -0.5, ac.round(3)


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
    events = [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]
    assert len(events) >= 3 and events == s["events"]   # every event reached the file, in order
    out = capsys.readouterr().out
    assert "shaft_shaft" in out and "tracking error" in out


@pytest.mark.parametrize("argv, message", [
    (["run", "--beta", "1.5"], "--beta: beta must be in (0, 1), got 1.5"),
    (["run", "--beta", "1"], "--beta: beta must be in (0, 1), got 1.0: at 0 or 1 one robot's objective vanishes"),
    (["run", "--beta", "0"], "use 0.99 or 0.01 for near-absolute priority"),
    (["run", "--duration", "-1"], "--duration: expected seconds in (0, 86400], found -1"),
])
def test_cli_rejects_bad_arguments_clearly(argv, message, capsys):
    assert cli.main(argv) == 2   # usage (a bad flag value); 3 is for configuration files
    assert message in capsys.readouterr().err


def test_cli_realtime_run_on_the_real_clock(tmp_path):
    # On the shared 2-core VMs a 1 kHz run on the real clock can overrun for many cycles in a row
    # (an overrun storm: FAULT, exit status 4); this test is about the real clock, not that
    # watchdog, so it runs at 200 Hz (conftest.SLOW_REAL_CLOCK).
    cfg = shipped_variant(tmp_path, "dvrk-priority", SLOW_REAL_CLOCK)
    out = tmp_path / "out"
    rc = cli.main(["run", "--config", str(cfg), "--realtime", "--duration", "0.5", "--quiet", "--out", str(out)])
    assert rc == 0
    s = json.loads((next(out.iterdir()) / "summary.json").read_text())
    assert s["realtime"] is True and s["period_s"] == 0.005 and s["cycles"] + s["loop"]["skipped_slots"] >= 90
    assert s["loop"]["lateness_us"]["median"] is not None


SUMMARIES = pathlib.Path(__file__).parent / "data" / "scenario_summaries.json"


def test_summaries_are_unchanged_by_the_restructuring(dvrk_runs, infant_run):
    """Simulated runs are deterministic: the summary of each scenario run here (every field but
    the wall-clock timing) equals, number for number, the one recorded from the code before the
    Bridge was split into runner, pairs, watchdogs, events and cycle records, and before the
    workcell moved from Python into the shipped files (there the board plane is named as the file
    names it, ``board``; it was ``right/board/+z``)."""
    want = json.loads(SUMMARIES.read_text())
    got = {f"dvrk-priority beta {b} hold 3": r.summary for b, r in dvrk_runs.items()}
    got["infant-peg-transfer transfers 1"] = infant_run.summary
    for key, summary in got.items():
        s = json.loads(json.dumps({k: v for k, v in summary.items() if k != "loop"}))
        # since then every run ends with a "shutdown" event (the runner's, after Bridge.shutdown)
        assert s["events"][-1]["code"] == "shutdown", key
        s["events"] = s["events"][:-1]
        if "board" in s["constraints"]:
            s["constraints"]["right/board/+z"] = s["constraints"].pop("board")
        assert s == want[key], key
