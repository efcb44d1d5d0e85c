"""The paper's two experiments as simulated scenarios (driver "sim" or "mock" behind the contract).

- ``dvrk-priority`` (paper Sec. V-A, Table I): two PSMs over a peg board. The left operator
  starts at the first peg, visits four more clockwise and closes the loop at the peg next to the
  right tool (where the paper's triangle started), which makes the left shaft push on the right
  shaft; the run ends with the left operator holding, pushing, at that peg. The right operator
  keeps the right tool on the central peg, except once early in the run (while the left tool is
  at pegs 1-3, far from it), when it presses the tip into the board for ``board_press_s`` s (the
  board plane holds it at d_safe) and comes back. Constraints: shaft-shaft, right tool tip vs
  board, joint limits. Run for any beta in (0, 1) (the paper: 0.5, 0.99, 0.01).
- ``infant-peg-transfer`` (paper Sec. V-B): two 7-DOF infant-surgery arms, each shaft through its
  entry sphere, a cuboid per tool tip, joint limits, motion scaling 1/3. The operators pass pegs
  from the left side of the board to the right, hand over in the middle, and press against the
  cuboid walls and the entry-sphere limit on the way; the right operator clutches once to
  re-centre the hand.

Operators are written in *slave* space (what the surgeon wants the tool to do) and mapped into
master space through the same scale and registration the bridge uses, so a waypoint is reached
exactly when nothing is in the way.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from controllers import quaternion as Q
from controllers.qp import validate_beta
from drivers.base import create
from sim_backends import scenes
from sim_backends.operator import ScriptedOperator, Waypoint

SCENARIOS = ("dvrk-priority", "infant-peg-transfer")


@dataclass
class SimOptions:
    """Simulated hardware (defaults: a 30 Hz critically damped servo, one cycle of delay,
    1e-5 rad / 1e-6 m encoder quantization)."""

    servo_bandwidth_hz: float = 30.0
    delay_cycles: int = 1
    quantization_rad: float = 1e-5
    quantization_m: float = 1e-6
    velocity_feedforward: bool = False   # a plain position servo: its lag shows in the results
    hand_stiffness: float = 300.0        # N/m, operator's grip on the master handle
    tremor_rms_m: float = 0.0003         # m at the master (divided by the scaling at the slave)
    driver: str = "sim"                  # "sim" (servo model) or "mock" (ideal devices)
    # The servo's mechanical hard stops sit this far beyond the model's joint limits (the limits
    # the controller keeps to), so a joint that overshoots a model limit shows in the encoder-based
    # joint-limit summary instead of being clipped at exactly that limit. 0 = stops at the limits.
    hard_stop_margin_rad: float = 0.05   # rad, revolute joints
    hard_stop_margin_m: float = 0.005    # m, prismatic joints


@dataclass
class Scenario:
    """Everything the bridge needs to run a scenario; ``pairs`` are plain specs (name, master
    device name, robot, scale, R_registration, eta_f, eta_v, force_max) for ``PairConfig``."""

    name: str
    scene: scenes.Scene
    slaves: list
    masters: list
    pairs: list[dict]
    duration_s: float
    operators: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)


def _master_quat(slave_quat: np.ndarray, R_reg: np.ndarray) -> np.ndarray:
    """Master orientation that maps onto ``slave_quat`` (q_s = q_reg q_m): aligned from the start."""
    return Q.mul(Q.conj(Q.from_matrix(R_reg)), slave_quat)


def _to_master(p_slave, slave_start, master_start, scale, R_reg) -> np.ndarray:
    return master_start + R_reg.T @ (np.asarray(p_slave, float) - slave_start) / scale


def hard_stops(kin, opt: SimOptions) -> tuple[np.ndarray, np.ndarray]:
    """The simulated servo's hard stops for robot ``kin``: its model joint limits widened by
    ``opt.hard_stop_margin_rad`` (revolute) / ``opt.hard_stop_margin_m`` (prismatic)."""
    margin = np.array([opt.hard_stop_margin_m if t == "P" else opt.hard_stop_margin_rad for t in kin.joint_types])
    if not (np.all(np.isfinite(margin)) and np.all(margin >= 0.0)):
        raise ValueError(f"hard-stop margins must be finite and >= 0, got {opt.hard_stop_margin_rad!r} rad, "
                         f"{opt.hard_stop_margin_m!r} m")
    return kin.q_min - margin, kin.q_max + margin


def _slaves(scene, opt: SimOptions, period_s: float, clock=None) -> list:
    """One slave device per robot, built through the driver registry."""
    out = []
    for k, q in zip(scene.kins, scene.q0):
        if opt.driver == "mock":
            out.append(create("slave", "mock", name=k.name, n_joints=k.n, q0=q, clock=clock))
        elif opt.driver == "sim":
            stop_min, stop_max = hard_stops(k, opt)
            out.append(create("slave", "sim", name=k.name, joint_types=k.joint_types, q0=q,
                              bandwidth_hz=opt.servo_bandwidth_hz, delay_cycles=opt.delay_cycles,
                              period_s=period_s, quantization_rad=opt.quantization_rad,
                              quantization_m=opt.quantization_m, clock=clock,
                              velocity_feedforward=opt.velocity_feedforward, q_min=stop_min, q_max=stop_max))
        else:
            raise ValueError(f"simulated scenarios run on driver 'sim' or 'mock', not {opt.driver!r}")
    return out


def _master(name: str, op: ScriptedOperator, opt: SimOptions, t0: float, clock=None):
    """A simulated master whose script starts at clock time ``t0``, built through the registry."""
    if opt.driver == "mock":
        return create("master", "mock", name=name, trajectory=lambda t: op.hand(t - t0),
                      events=[(t0 + te, f, v) for te, f, v in op.events], clock=clock)
    return create("master", "sim", name=name, operator=_Shifted(op, t0), hand_stiffness=opt.hand_stiffness,
                  clock=clock)


class _Shifted:
    """An operator whose script time starts at t0 on the device clock."""

    def __init__(self, op: ScriptedOperator, t0: float):
        self.op, self.t0 = op, t0

    def hand(self, t):
        return self.op.hand(t - self.t0)

    def buttons(self, t):
        return self.op.buttons(t - self.t0)


def _operator(start, waypoints, quat, opt: SimOptions, seed: int, events, v=0.05, a=0.3, j=3.0, delay=0.3):
    return ScriptedOperator(start, waypoints, max_velocity=v, max_acceleration=a, max_jerk=j, orientation=quat,
                            tremor_rms_m=opt.tremor_rms_m, seed=seed, events=events, start_delay_s=delay)


# ----------------------------------------------------------------------------- dVRK
DVRK_SCALE = 0.5
DVRK_PUSH_MM = 16.0      # the left operator aims this far beyond the last peg (slave space)
DVRK_HOLD_S = 5.0        # and holds there, pushing, for this long
# The right operator leaves the central peg once, early (while the left tool is on the far side of
# the board, pegs 1-3), and presses the tip into the board: the board plane becomes active and the
# tip rests at d_safe above it; then it returns to the central peg, long before the push at peg 5.
DVRK_BOARD_PRESS_MM = 5.0        # aimed this far below the board surface (slave space)
DVRK_BOARD_PRESS_START_S = 3.0   # script time the right hand starts down
DVRK_BOARD_PRESS_HOLD_S = 2.0    # pressing for this long (the VFI settles on d_safe at eta_d = 5/s)


def dvrk_priority(beta: float = 0.5, opt: SimOptions | None = None, period_s: float = 0.001, clock=None,
                  t0: float = 1.0, eta: float = 20.0, eta_d: float = 5.0, time_limit_s: float = 0.0,
                  hold_s: float = DVRK_HOLD_S, drift_compensation: bool = True,
                  board_press_s: float = DVRK_BOARD_PRESS_HOLD_S) -> Scenario:
    opt = opt or SimOptions()
    validate_beta(beta)
    sc = scenes.dvrk_scene(beta=beta, eta=eta, eta_d=eta_d, time_limit_s=time_limit_s)
    sc.config = replace(sc.config, drift_compensation=drift_compensation)
    t_home, r_home = sc.home_targets()
    R = np.eye(3)
    m0 = [np.array([-0.05, 0.0, 0.0]), np.array([0.05, 0.0, 0.0])]
    pegs = sc.meta["pegs"]
    last = pegs[-1]
    # beyond the last peg, along the direction the left tool travels into the right shaft
    push_dir = last - pegs[-2]
    push_dir[2] = 0.0
    push_dir /= np.linalg.norm(push_dir)
    push = last + DVRK_PUSH_MM * 1e-3 * push_dir
    wps = [Waypoint(_to_master(p, t_home[0], m0[0], DVRK_SCALE, R), hold_s=0.8) for p in pegs[:-1]]
    wps.append(Waypoint(_to_master(push, t_home[0], m0[0], DVRK_SCALE, R), hold_s=hold_s))
    present = [(0.0, "operator_present", True)]
    left = _operator(m0[0], wps, _master_quat(r_home[0], R), opt, 1, present)
    # right: hold on the central peg, press the board once (board_press_s > 0), back to the peg
    press = t_home[1].copy()
    press[2] = sc.meta["board_z"] - DVRK_BOARD_PRESS_MM * 1e-3
    delay = 0.3
    if board_press_s > 0.0:
        wpr = [Waypoint(m0[1], hold_s=DVRK_BOARD_PRESS_START_S - delay),
               Waypoint(_to_master(press, t_home[1], m0[1], DVRK_SCALE, R), hold_s=board_press_s),
               Waypoint(m0[1], hold_s=left.duration)]
    else:
        wpr = [Waypoint(m0[1], hold_s=left.duration)]
    right = _operator(m0[1], wpr, _master_quat(r_home[1], R), opt, 2, present, delay=delay)
    board_press = None
    if board_press_s > 0.0:
        # script times: leaves the peg, reaches the press target, leaves it, back on the peg
        (_, t_leave), (t_press, t_release), (t_back, _) = right.waypoint_times
        board_press = {"target": press.tolist(), "start_s": t_leave, "pressing_s": [t_press, t_release],
                       "back_s": t_back}
    slaves = _slaves(sc, opt, period_s, clock)
    masters = [_master("MTML", left, opt, t0, clock), _master("MTMR", right, opt, t0, clock)]
    pairs = [dict(name=side, master=m.name, robot=i, scale=DVRK_SCALE, R_registration=R, eta_f=350.0, eta_v=10.0,
                  force_max=25.0) for i, (side, m) in enumerate(zip(("left", "right"), masters))]
    return Scenario("dvrk-priority", sc, slaves, masters, pairs, duration_s=left.duration + 0.5,
                    operators={"left": left, "right": right},
                    meta={"beta": beta, "pegs": [p.tolist() for p in pegs], "push_target": push.tolist(),
                          "hold_s": hold_s, "scale": DVRK_SCALE, "board_press": board_press,
                          "push_s": list(left.waypoint_times[-1])})


# ----------------------------------------------------------------------------- infant
INFANT_SCALE = 1.0 / 3.0


def infant_peg_transfer(beta: float = 0.5, opt: SimOptions | None = None, period_s: float = 0.001, clock=None,
                        t0: float = 1.0, entry_radius: float = 0.002, eta: float = 80.0, eta_d: float = 1.0,
                        time_limit_s: float = 0.0, transfers: int = 3, drift_compensation: bool = True) -> Scenario:
    opt = opt or SimOptions()
    validate_beta(beta)
    sc = scenes.infant_scene(entry_radius=entry_radius, eta=eta, eta_d=eta_d, time_limit_s=time_limit_s)
    sc.config = replace(sc.config, beta=beta, drift_compensation=drift_compensation)
    t_home, r_home = sc.home_targets()
    R = np.eye(3)
    m0 = [np.array([-0.06, 0.0, 0.0]), np.array([0.06, 0.0, 0.0])]
    box = sc.meta["cuboid"]
    z_board = box["left"]["z"][0] + 0.004       # pegs stand 4 mm above the cuboid floor
    left_pegs = [np.array([-0.035, y, z_board]) for y in (-0.015, 0.0, 0.015)][:transfers]
    right_pegs = [np.array([0.035, y, z_board]) for y in (0.015, 0.0, -0.015)][:transfers]
    handover_l = np.array([-0.004, 0.0, 0.006])
    handover_r = np.array([0.004, 0.0, 0.006])
    wl, wr = [], []
    for i in range(transfers):
        # left: reach the peg (press 3 mm into the floor), lift, hand over in the middle
        lp = left_pegs[i]
        wl += [(lp + [0, 0, 0.012], 0.2), (lp - [0, 0, 0.003 + 0.004], 0.4), (lp + [0, 0, 0.012], 0.0),
               (handover_l, 1.2)]
        # right: wait, take it over, place it on the far peg pushing past the +x wall and floor
        rp = right_pegs[i]
        wr += [(handover_r + [0.01, 0, 0.006], 1.6 if i == 0 else 0.2), (handover_r, 0.6),
               (rp + [0.016, 0, 0.012], 0.2), (rp + [0.016, 0, -0.007], 0.5), (rp + [0, 0, 0.012], 0.2)]
    # finally both retract towards the entry (press the top walls and the entry-sphere limit)
    wl += [(np.array([-0.05, 0.02, 0.03]), 1.0)]
    wr += [(np.array([0.05, -0.02, 0.03]), 1.0)]
    to_m = lambda p, i: _to_master(p, t_home[i], m0[i], INFANT_SCALE, R)  # noqa: E731
    wpl = [Waypoint(to_m(p, 0), hold_s=h) for p, h in wl]
    wpr = [Waypoint(to_m(p, 1), hold_s=h) for p, h in wr]
    present = [(0.0, "operator_present", True)]
    left = _operator(m0[0], wpl, _master_quat(r_home[0], R), opt, 3, present, v=0.06, a=0.4, j=4.0)
    # the right operator clutches once mid-run to re-centre the hand (slaves hold meanwhile)
    t_clutch = 0.45 * left.duration
    right_events = present + [(t_clutch, "clutch", True), (t_clutch + 0.4, "clutch", False)]
    right = _operator(m0[1], wpr, _master_quat(r_home[1], R), opt, 4, right_events, v=0.06, a=0.4, j=4.0)
    slaves = _slaves(sc, opt, period_s, clock)
    masters = [_master("MTML", left, opt, t0, clock), _master("MTMR", right, opt, t0, clock)]
    pairs = [dict(name=side, master=m.name, robot=i, scale=INFANT_SCALE, R_registration=R, eta_f=100.0, eta_v=10.0,
                  force_max=15.0) for i, (side, m) in enumerate(zip(("left", "right"), masters))]
    duration = max(left.duration, right.duration) + 0.5
    return Scenario("infant-peg-transfer", sc, slaves, masters, pairs, duration_s=duration,
                    operators={"left": left, "right": right},
                    meta={"beta": sc.config.beta, "entry_radius": entry_radius, "scale": INFANT_SCALE,
                          "clutch_s": [t_clutch, t_clutch + 0.4]})


def build(name: str, **kw) -> Scenario:
    if name == "dvrk-priority":
        return dvrk_priority(**kw)
    if name == "infant-peg-transfer":
        return infant_peg_transfer(**kw)
    raise ValueError(f"unknown scenario {name!r}; known: {', '.join(SCENARIOS)}")
