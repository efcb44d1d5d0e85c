"""Scripted operators for simulated masters, by name (``[masters.operator] script = "..."``).

A script is written in *slave* space, in the world frame (what the surgeon wants the tool to
do), and mapped into master space through the pair's motion scale and registration, from the
master's ``start`` position: a waypoint is reached exactly when nothing is in the way. Every
script's parameters are a pydantic model registered with its name (``SCRIPTS``), so a workcell
file is checked against them before anything starts.

- ``waypoints``: a list of tool-tip targets with hold times, and button events. Any workcell.
- ``dvrk-priority-left`` / ``dvrk-priority-right``: the paper's Sec. V-A operators (a peg loop
  that ends pushing into the other shaft; a hold on the central peg with one press into the board).
- ``infant-peg-transfer-left`` / ``-right``: the paper's Sec. V-B peg transfer with a hand-over in
  the middle (the right operator clutches once).

``build(params, ctx)`` returns an ``OperatorPlan``: the ``ScriptedOperator`` and the time its last
motion ends (the default run length is the longest plan plus ``RUN_TAIL_S``), with what the
scenario checks and plots need (``meta``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Callable, Literal, Union

import numpy as np
from pydantic import Field

from controllers import quaternion as Q
from drivers.settings import Strict, fixed_length
from sim_backends.operator import ScriptedOperator, Waypoint

RUN_TAIL_S = 0.5   # s, the default run goes on this long after the last scripted motion

Vec3 = Annotated[list[float], fixed_length(3), Field(min_length=3, max_length=3)]
Speed = Annotated[float, Field(gt=0.0, le=1.0)]
Seconds = Annotated[float, Field(ge=0.0, le=3600.0)]


@dataclass
class ScriptContext:
    """What a script needs to know about its pair: the robot's tool pose at its initial placement
    (``home_tip`` m, ``home_quat`` w,x,y,z), the pair's ``scale`` and ``R_registration`` (master
    base -> slave world), the simulation's tremor, and the scripts of the other masters by name
    (already built, in file order)."""

    home_tip: np.ndarray
    home_quat: np.ndarray
    scale: float
    R_registration: np.ndarray
    tremor_rms_m: float
    others: dict = field(default_factory=dict)


@dataclass
class OperatorPlan:
    operator: ScriptedOperator
    motion_end_s: float
    meta: dict = field(default_factory=dict)


class _Common(Strict):
    """Keys every script has: the master's start position (m, master base frame), the hand's
    limits along its path, the delay before it starts, the tremor seed."""

    start: Vec3 = [0.0, 0.0, 0.0]
    max_velocity: Speed = 0.05
    max_acceleration: Annotated[float, Field(gt=0.0, le=10.0)] = 0.3
    max_jerk: Annotated[float, Field(gt=0.0, le=100.0)] = 3.0
    start_delay_s: Seconds = 0.3
    seed: Annotated[int, Field(ge=0, le=2**31 - 1)] = 0


class WaypointSpec(Strict):
    tip: Vec3                     # m, slave world frame
    hold_s: Seconds = 0.0


class EventSpec(Strict):
    at_s: Seconds
    button: Literal["clutch", "operator_present"]
    value: bool


class WaypointsScript(_Common):
    """``script = "waypoints"``: tool-tip targets in order (``[[masters.operator.waypoints]]``
    with ``tip`` and ``hold_s``), and button events (``at_s``, ``button``, ``value``). The operator
    is present from t = 0 unless an event says otherwise."""

    script: Literal["waypoints"]
    waypoints: Annotated[list[WaypointSpec], Field(min_length=1, max_length=1000)]
    events: Annotated[list[EventSpec], Field(max_length=1000)] = []


class DvrkLeftScript(_Common):
    """``script = "dvrk-priority-left"``: visits ``pegs`` (tool-tip positions, m) in order, holding
    ``peg_hold_s`` at each but the last; beyond the last it aims ``push_mm`` further along the
    direction from the second-to-last peg (horizontally) and holds there for ``hold_s``."""

    script: Literal["dvrk-priority-left"]
    pegs: Annotated[list[Vec3], Field(min_length=2, max_length=100)]
    peg_hold_s: Seconds = 0.8
    push_mm: Annotated[float, Field(ge=0.0, le=100.0)] = 16.0
    hold_s: Seconds = 5.0


class DvrkRightScript(_Common):
    """``script = "dvrk-priority-right"``: holds the tool where it starts; ``press_start_s`` after
    the script starts it aims ``press_depth_mm`` below the board surface (``board_z``, m) for
    ``press_s`` (0 = no press) and comes back."""

    script: Literal["dvrk-priority-right"]
    board_z: float = 0.0
    press_depth_mm: Annotated[float, Field(ge=0.0, le=50.0)] = 5.0
    press_start_s: Seconds = 3.0
    press_s: Seconds = 2.0


class InfantLeftScript(_Common):
    """``script = "infant-peg-transfer-left"``: for each of the first ``transfers`` pegs: above it
    (``lift_m``), down ``press_m`` below it (pressing the cuboid floor), up, to the hand-over point;
    finally to ``retract``."""

    script: Literal["infant-peg-transfer-left"]
    pegs: Annotated[list[Vec3], Field(min_length=1, max_length=100)]
    transfers: Annotated[int, Field(ge=1, le=100)] = 3
    handover: Vec3
    retract: Vec3
    lift_m: Annotated[float, Field(ge=0.0, le=0.1)] = 0.012
    press_m: Annotated[float, Field(ge=0.0, le=0.1)] = 0.007
    max_velocity: Speed = 0.06
    max_acceleration: Annotated[float, Field(gt=0.0, le=10.0)] = 0.4
    max_jerk: Annotated[float, Field(gt=0.0, le=100.0)] = 4.0


class InfantRightScript(InfantLeftScript):
    """``script = "infant-peg-transfer-right"``: for each transfer: next to the hand-over point,
    onto it, over the target peg pushed ``push_m`` past it in +x, down ``press_m`` below it, up over
    the peg; finally to ``retract``. Clutches at ``clutch_fraction`` of the script named
    ``clutch_after``'s length (or ``clutch_at_s``), for ``clutch_s``."""

    script: Literal["infant-peg-transfer-right"]
    push_m: Annotated[float, Field(ge=0.0, le=0.1)] = 0.016
    clutch_after: str | None = None
    clutch_fraction: Annotated[float, Field(ge=0.0, le=1.0)] = 0.45
    clutch_at_s: Seconds | None = None
    clutch_s: Annotated[float, Field(gt=0.0, le=60.0)] = 0.4


Script = Annotated[Union[WaypointsScript, DvrkLeftScript, DvrkRightScript, InfantLeftScript, InfantRightScript],
                   Field(discriminator="script")]
PRESENT = [(0.0, "operator_present", True)]


def _to_master(p_slave, ctx: ScriptContext, start: np.ndarray) -> np.ndarray:
    return start + ctx.R_registration.T @ (np.asarray(p_slave, float) - ctx.home_tip) / ctx.scale


def _master_quat(ctx: ScriptContext) -> np.ndarray:
    """Master orientation that maps onto the tool's (q_s = q_reg q_m): aligned from the start."""
    return Q.mul(Q.conj(Q.from_matrix(ctx.R_registration)), ctx.home_quat)


def _operator(p: _Common, ctx: ScriptContext, waypoints, events) -> ScriptedOperator:
    return ScriptedOperator(np.array(p.start, float), waypoints, max_velocity=p.max_velocity,
                            max_acceleration=p.max_acceleration, max_jerk=p.max_jerk, orientation=_master_quat(ctx),
                            tremor_rms_m=ctx.tremor_rms_m, seed=p.seed, events=events,
                            start_delay_s=p.start_delay_s)


def _waypoints(p: WaypointsScript, ctx: ScriptContext) -> OperatorPlan:
    start = np.array(p.start, float)
    wps = [Waypoint(_to_master(w.tip, ctx, start), hold_s=w.hold_s) for w in p.waypoints]
    events = PRESENT + [(e.at_s, e.button, e.value) for e in p.events]
    op = _operator(p, ctx, wps, events)
    return OperatorPlan(op, op.duration, {"waypoints": [w.tip for w in p.waypoints]})


def _dvrk_left(p: DvrkLeftScript, ctx: ScriptContext) -> OperatorPlan:
    start = np.array(p.start, float)
    pegs = [np.array(x, float) for x in p.pegs]
    last = pegs[-1]
    push_dir = last - pegs[-2]   # beyond the last peg, along the way the tool came (horizontal)
    push_dir[2] = 0.0
    norm = float(np.linalg.norm(push_dir))
    if norm == 0.0:
        raise ValueError("pegs: the last two pegs must differ horizontally (they set the push direction)")
    push = last + p.push_mm * 1e-3 * push_dir / norm
    wps = [Waypoint(_to_master(x, ctx, start), hold_s=p.peg_hold_s) for x in pegs[:-1]]
    wps.append(Waypoint(_to_master(push, ctx, start), hold_s=p.hold_s))
    op = _operator(p, ctx, wps, PRESENT)
    return OperatorPlan(op, op.duration, {"pegs": [x.tolist() for x in pegs], "push_target": push.tolist(),
                                          "hold_s": p.hold_s, "push_s": list(op.waypoint_times[-1])})


def _dvrk_right(p: DvrkRightScript, ctx: ScriptContext) -> OperatorPlan:
    start = np.array(p.start, float)
    if p.press_s > 0.0:
        press = ctx.home_tip.copy()
        press[2] = p.board_z - p.press_depth_mm * 1e-3
        wps = [Waypoint(start, hold_s=p.press_start_s - p.start_delay_s),
               Waypoint(_to_master(press, ctx, start), hold_s=p.press_s), Waypoint(start, hold_s=0.0)]
        op = _operator(p, ctx, wps, PRESENT)
        (_, t_leave), (t_press, t_release), (t_back, _) = op.waypoint_times
        meta = {"board_press": {"target": press.tolist(), "start_s": t_leave, "pressing_s": [t_press, t_release],
                                "back_s": t_back}}
    else:
        op = _operator(p, ctx, [Waypoint(start, hold_s=0.0)], PRESENT)
        meta = {"board_press": None}
    # it holds where it is to the end of the run: only its motion counts towards the run length
    return OperatorPlan(op, op.duration, meta)


def _infant_left(p: InfantLeftScript, ctx: ScriptContext) -> OperatorPlan:
    start = np.array(p.start, float)
    pegs = [np.array(x, float) for x in p.pegs][:p.transfers]
    up, down = np.array([0.0, 0.0, p.lift_m]), np.array([0.0, 0.0, p.press_m])
    pts = []
    for peg in pegs:
        pts += [(peg + up, 0.2), (peg - down, 0.4), (peg + up, 0.0), (np.array(p.handover), 1.2)]
    pts.append((np.array(p.retract), 1.0))
    op = _operator(p, ctx, [Waypoint(_to_master(x, ctx, start), hold_s=h) for x, h in pts], PRESENT)
    return OperatorPlan(op, op.duration)


def _infant_right(p: InfantRightScript, ctx: ScriptContext) -> OperatorPlan:
    start = np.array(p.start, float)
    pegs = [np.array(x, float) for x in p.pegs][:p.transfers]
    h = np.array(p.handover)
    up, down, push = np.array([0.0, 0.0, p.lift_m]), np.array([0.0, 0.0, p.press_m]), np.array([p.push_m, 0.0, 0.0])
    pts = []
    for i, peg in enumerate(pegs):
        pts += [(h + [0.01, 0.0, 0.006], 1.6 if i == 0 else 0.2), (h, 0.6), (peg + push + up, 0.2),
                (peg + push - down, 0.5), (peg + up, 0.2)]
    pts.append((np.array(p.retract), 1.0))
    if p.clutch_at_s is not None:
        t_clutch = p.clutch_at_s
    elif p.clutch_after is not None:
        other = ctx.others.get(p.clutch_after)
        if other is None:
            raise ValueError(f"clutch_after: no scripted master {p.clutch_after!r} before this one")
        t_clutch = p.clutch_fraction * other.operator.duration
    else:
        t_clutch = None
    events = list(PRESENT)
    if t_clutch is not None:
        events += [(t_clutch, "clutch", True), (t_clutch + p.clutch_s, "clutch", False)]
    op = _operator(p, ctx, [Waypoint(_to_master(x, ctx, start), hold_s=hh) for x, hh in pts], events)
    meta = {"clutch_s": [t_clutch, t_clutch + p.clutch_s]} if t_clutch is not None else {}
    return OperatorPlan(op, op.duration, meta)


SCRIPTS: dict[str, tuple[type, Callable[..., OperatorPlan]]] = {
    "waypoints": (WaypointsScript, _waypoints),
    "dvrk-priority-left": (DvrkLeftScript, _dvrk_left),
    "dvrk-priority-right": (DvrkRightScript, _dvrk_right),
    "infant-peg-transfer-left": (InfantLeftScript, _infant_left),
    "infant-peg-transfer-right": (InfantRightScript, _infant_right),
}


def build(params, ctx: ScriptContext) -> OperatorPlan:
    """The operator of a validated script model (ValueError if the script cannot be planned)."""
    return SCRIPTS[params.script][1](params, ctx)
