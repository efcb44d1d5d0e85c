"""From a validated ``Workcell`` to the running pieces: kinematics, fixtures, Problem (6), devices
(through the driver registry, by name), pairs and, for simulated masters, their operators.

- ``build_scene(wc)``: the controller's ``Scene`` (robots at their bases, joint-limit overrides,
  the fixtures in file order with each robot's joint limits after its listed ones or at the end,
  the QP configuration, initial joints from the placements);
- ``build(wc, clock, t0)``: a ``System`` with the devices, the ``PairConfig``s, the operators and
  the run length (``duration_s``, or the scripts' length plus ``RUN_TAIL_S``, or the longest run
  for a workcell of real devices);
- simulated robots' placements are checked against the fixtures (``watchdogs.fixture_violations``,
  the check the bridge makes again on the measured joints before it enables).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from controllers import constraints as C
from controllers import ik
from controllers.kinematics import RobotKinematics
from controllers.qp import QPConfig
import drivers.can402.driver  # noqa: F401  (registers the can402 slave; python-can is imported on use)
import drivers.crtk_zenoh.driver  # noqa: F401  (registers the crtk_zenoh devices; zenoh is imported on use)
from drivers.base import create
from sim_backends import scripts as SC
from sim_backends.operator import HAND_DAMPING_NS_M, HANDLE_MASS_KG
from sim_backends.scenes import Scene, cuboid_planes

from . import workcell as W
from .pair import PairConfig, RampLimits
from .teleop import TeleopParams

PLACEMENT_TOLERANCE_M = 1e-7   # IK residual accepted for a simulated robot's initial tool placement


@dataclass
class SimOptions:
    """The simulated hardware of ``[sim]`` (see ``workcell.SimSection``)."""

    servo_bandwidth_hz: float = 30.0
    delay_cycles: int = 1
    quantization_rad: float = 1e-5
    quantization_m: float = 1e-6
    velocity_feedforward: bool = False
    hand_stiffness: float = 300.0
    handle_mass: float = HANDLE_MASS_KG
    hand_damping: float = HAND_DAMPING_NS_M
    tremor_rms_m: float = 0.0003
    hard_stop_margin_rad: float = 0.05
    hard_stop_margin_m: float = 0.005


@dataclass
class System:
    """Everything a run needs: ``pairs`` are ``PairConfig``s; ``operators`` by master name."""

    name: str
    workcell: W.Workcell
    scene: Scene
    slaves: list
    masters: list
    pairs: list[PairConfig]
    params: TeleopParams
    duration_s: float
    operators: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)


def sim_options(wc: W.Workcell) -> SimOptions:
    return SimOptions(**wc.sim.model_dump())


def hard_stops(kin, opt: SimOptions) -> tuple[np.ndarray, np.ndarray]:
    """The simulated servo's hard stops: the model joint limits widened by the ``[sim]`` margins."""
    margin = np.array([opt.hard_stop_margin_m if t == "P" else opt.hard_stop_margin_rad for t in kin.joint_types])
    if not (np.all(np.isfinite(margin)) and np.all(margin >= 0.0)):
        raise ValueError(f"hard-stop margins must be finite and >= 0, got {opt.hard_stop_margin_rad!r} rad, "
                         f"{opt.hard_stop_margin_m!r} m")
    return kin.q_min - margin, kin.q_max + margin


def _kinematics(wc: W.Workcell, i: int) -> RobotKinematics:
    r = wc.robots[i]
    spec = W.model_spec(r, W.base_dir_of(wc))
    k = RobotKinematics(r.name, spec, W.base_transform(r.base))
    if r.joint_limits is not None:
        if r.joint_limits.min is not None:
            k.q_min = np.array(r.joint_limits.min, float)
        if r.joint_limits.max is not None:
            k.q_max = np.array(r.joint_limits.max, float)
    return k


def _q0(wc: W.Workcell, i: int, k: RobotKinematics) -> np.ndarray:
    pl = wc.robots[i].placement
    if pl is None:   # a real device: the joints come from its first reading (sim-dvrk: its placement)
        return np.clip(np.zeros(k.n), k.q_min, k.q_max)
    if pl.q0 is not None:
        return np.array(pl.q0, float)
    guess = np.array(pl.guess if pl.guess is not None else np.zeros(k.n), float)
    q, err = ik.solve_tip(k, np.array(pl.tip, float), guess, None if pl.direction is None else np.array(pl.direction))
    if err > PLACEMENT_TOLERANCE_M:
        raise W.ConfigError(W.source_of(wc), [W.Issue(f"robots[{i}].placement.tip",
                                                      f"the tool cannot be placed there (IK residual {err:.2e} m "
                                                      "from the guess); move it or give another guess", pl.tip)])
    return q


def _fixture(f, idx: dict, eta_d_default: float):
    eta_d = f.eta_d if f.eta_d is not None else eta_d_default
    if f.kind == "plane":
        n = np.array(f.normal, float)
        n /= np.linalg.norm(n)
        offset = f.offset if f.offset is not None else float(n @ np.array(f.point, float))
        return C.PointPlane(f.name, C.RobotPoint(idx[f.robot], f.at), [n], [offset], plane_names=[None],
                            d_safe=f.d_safe, eta_d=eta_d)
    if f.kind == "cuboid":
        box = {ax: (f.min[j], f.max[j]) for j, ax in enumerate("xyz")}
        N, c, names = cuboid_planes(box)
        return C.PointPlane(f.name, C.RobotPoint(idx[f.robot], f.at), N, c, plane_names=names, d_safe=f.d_safe,
                            eta_d=eta_d)
    if f.kind == "entry_sphere":
        return C.entry_sphere(f.name, idx[f.robot], np.array(f.center, float), f.radius, eta_d=eta_d)
    if f.kind == "shaft_shaft":
        return C.shaft_shaft(f.name, idx[f.robots[0]], idx[f.robots[1]], d_safe=f.d_safe, eta_d=eta_d)
    if f.kind == "point_point":
        o = f.other
        other = C.WorldPoint(np.array(o.position, float)) if o.position is not None else C.RobotPoint(idx[o.robot], o.at)
        return C.PointPoint(f.name, C.RobotPoint(idx[f.robot], f.at), other, zone=f.zone, d_safe=f.d_safe, eta_d=eta_d)
    if f.kind == "point_line":
        ln = f.line
        line = (C.RobotShaft(idx[ln.shaft_of]) if ln.shaft_of is not None
                else C.WorldLine(np.array(ln.point, float), np.array(ln.direction, float)))
        return C.PointLine(f.name, C.RobotPoint(idx[f.robot], f.at), line, zone=f.zone, d_safe=f.d_safe, eta_d=eta_d)
    if f.kind == "joint_limits":
        return C.JointLimits(f.name or f"{f.robot}/joint_limits", idx[f.robot], eta_d=eta_d, margin=f.margin)
    raise AssertionError(f.kind)


def build_scene(wc: W.Workcell) -> Scene:
    """The controller's scene of a validated workcell (see the module docstring)."""
    kins = [_kinematics(wc, i) for i in range(len(wc.robots))]
    idx = {r.name: i for i, r in enumerate(wc.robots)}
    c = wc.controller
    cons = [_fixture(f, idx, c.eta_d) for f in wc.constraints]
    listed = {f.robot for f in wc.constraints if f.kind == "joint_limits"}
    cons += [C.JointLimits(f"{r.name}/joint_limits", i, eta_d=c.eta_d) for i, r in enumerate(wc.robots)
             if r.name not in listed]
    lambdas = [list(r.lambdas) if r.lambdas is not None else [0.01] * k.n for r, k in zip(wc.robots, kins)]
    cfg = QPConfig(alpha=c.alpha, beta=c.beta if c.beta is not None else 0.5, weights=W.weights_of(wc), eta=c.eta,
                   lambdas=lambdas, eps_abs=c.eps_abs, eps_rel=c.eps_rel, max_iter=c.max_iter,
                   time_limit_s=c.time_limit_s, fallback=c.fallback, dt=wc.loop.period_s,
                   drift_compensation=c.drift_compensation, solver=c.solver)
    q0 = [_q0(wc, i, k) for i, k in enumerate(kins)]
    meta = {}
    shafts = [f for f in wc.constraints if f.kind == "shaft_shaft"]
    if shafts:
        meta["d_safe"] = shafts[0].d_safe
    return Scene(wc.name or "workcell", kins, cons, cfg, q0, meta=meta)


def teleop_params(wc: W.Workcell) -> TeleopParams:
    t, T = wc.teleop, wc.loop.period_s
    return TeleopParams(period_s=T, alignment_tolerance=math.radians(t.alignment_tolerance_deg),
                        master_timeout_cycles=round(t.master_timeout_s / T, 9),
                        slave_timeout_cycles=round(t.slave_timeout_s / T, 9),
                        qp_failures_to_fault=t.qp_failures_to_fault, enable_timeout_s=t.enable_timeout_s,
                        tracking_error_limit_rad=t.tracking_error_limit_rad,
                        tracking_error_limit_m=t.tracking_error_limit_m, ramp_max_velocity=t.ramp.max_velocity,
                        ramp_max_acceleration=t.ramp.max_acceleration, ramp_max_jerk=t.ramp.max_jerk,
                        master_speed_limit_m_s=t.master_speed_limit_m_s, tool_speed_limit_m_s=t.tool_speed_limit_m_s,
                        tool_angular_speed_limit_rad_s=t.tool_angular_speed_limit_rad_s)


def _slave(wc: W.Workcell, i: int, k: RobotKinematics, q0: np.ndarray, opt: SimOptions, clock):
    dev = wc.robots[i].device
    if dev.driver == "sim":
        lo, hi = hard_stops(k, opt)
        return create("slave", "sim", name=k.name, joint_types=k.joint_types, q0=q0,
                      bandwidth_hz=opt.servo_bandwidth_hz, delay_cycles=opt.delay_cycles, period_s=wc.loop.period_s,
                      quantization_rad=opt.quantization_rad, quantization_m=opt.quantization_m, clock=clock,
                      velocity_feedforward=opt.velocity_feedforward, q_min=lo, q_max=hi, watchdog_s=dev.watchdog_s)
    if dev.driver == "mock":
        return create("slave", "mock", name=k.name, n_joints=k.n, q0=q0, clock=clock, watchdog_s=dev.watchdog_s)
    return create("slave", dev.driver, name=k.name, n_joints=k.n, **_real_device_args(wc, dev, clock))


class _Shifted:
    """An operator whose script time starts at t0 on the device clock."""

    def __init__(self, op, t0: float):
        self.op, self.t0 = op, t0

    def hand(self, t):
        return self.op.hand(t - self.t0)

    def hand_state(self, t):
        return self.op.hand_state(t - self.t0)

    def buttons(self, t):
        return self.op.buttons(t - self.t0)


def _real_device_args(wc: W.Workcell, dev, clock) -> dict:
    """What a real device's driver is built with: its validated settings, the workcell's zenoh
    and can sections, the workcell's name and folder (for relative paths), the clock."""
    return dict(settings=dev, zenoh=wc.zenoh, can=wc.can, clock=clock, workcell_name=wc.name or "teleop-bridge",
                base_dir=W.base_dir_of(wc))


def _master(wc: W.Workcell, m: W.Master, plan, opt: SimOptions, t0: float, clock):
    dev = m.device
    if dev.driver == "mock":
        op = plan.operator
        return create("master", "mock", name=m.name, trajectory=lambda t: op.hand(t - t0),
                      events=[(t0 + te, f, v) for te, f, v in op.events], clock=clock)
    if dev.driver == "sim":
        return create("master", "sim", name=m.name, operator=_Shifted(plan.operator, t0),
                      hand_stiffness=opt.hand_stiffness, handle_mass=opt.handle_mass,
                      hand_damping=opt.hand_damping, clock=clock)
    return create("master", dev.driver, name=m.name, **_real_device_args(wc, dev, clock))


def pair_configs(wc: W.Workcell) -> list[PairConfig]:
    idx = {r.name: i for i, r in enumerate(wc.robots)}
    return [PairConfig(name=p.name or p.robot, master=p.master, robot=idx[p.robot], scale=p.scale,
                       R_registration=W.registration_matrix(p.registration), eta_f=p.eta_f, eta_v=p.eta_v,
                       force_max=p.force_max, force_rate_max=p.force_rate_max) for p in wc.pairs]


def operator_plans(wc: W.Workcell, scene: Scene, pairs: list[PairConfig], opt: SimOptions,
                   which=lambda master: True) -> dict[str, SC.OperatorPlan]:
    """The scripted operators of the masters ``which`` selects (with an ``operator`` table), by
    name: each with its pair's scale and registration, its robot's tool pose at the placement,
    the ``[sim]`` tremor, and the plans built before it (file order). The bridge builds those of
    its simulated masters; ``sim-dvrk`` those of the masters it stands in for."""
    by_master = {p.master: p for p in pairs}
    home_t, home_r = scene.home_targets()
    plans: dict[str, SC.OperatorPlan] = {}
    for i, m in enumerate(wc.masters):
        if m.operator is None or not which(m):
            continue
        pc = by_master.get(m.name)
        if pc is None:
            raise W.ConfigError(W.source_of(wc), [W.Issue(f"masters[{i}].operator", "a scripted master that no "
                                                          "pair uses", None, False)])
        ctx = SC.ScriptContext(home_tip=home_t[pc.robot], home_quat=home_r[pc.robot], scale=pc.scale,
                               R_registration=pc.R_registration, tremor_rms_m=opt.tremor_rms_m, others=plans)
        try:
            plans[m.name] = SC.build(m.operator, ctx)
        except ValueError as exc:
            raise W.ConfigError(W.source_of(wc), [W.Issue(f"masters[{i}].operator", str(exc), None, False)]) from None
    return plans


def build(wc: W.Workcell, clock=None, t0: float = 0.0) -> System:
    """Devices, pairs and operators of a validated workcell; the scripts start at clock time ``t0``."""
    scene = build_scene(wc)
    opt = sim_options(wc)
    pairs = pair_configs(wc)
    home_t, _ = scene.home_targets()
    plans = operator_plans(wc, scene, pairs, opt, lambda m: type(m.device).simulated)
    meta: dict = {}
    for plan in plans.values():
        meta.update(plan.meta)
    slaves = [_slave(wc, i, k, q, opt, clock) for i, (k, q) in enumerate(zip(scene.kins, scene.q0))]
    masters = [_master(wc, m, plans.get(m.name), opt, t0, clock) for m in wc.masters]
    if wc.duration_s is not None:
        duration = wc.duration_s
    elif plans:
        duration = max(p.motion_end_s for p in plans.values()) + SC.RUN_TAIL_S
    else:
        duration = W.DURATION_MAX_S
    meta["scale"] = pairs[0].scale if pairs else None
    meta["beta"] = scene.config.beta
    for f in wc.constraints:
        if f.kind == "entry_sphere":
            meta.setdefault("entry_radius", f.radius)
    # the dVRK figure's central peg: where the second robot's tool starts
    if len(scene.kins) > 1:
        scene.meta.setdefault("central_peg", home_t[1].tolist())
    return System(wc.name or "workcell", wc, scene, slaves, masters, pairs, teleop_params(wc), duration,
                  operators={n: p.operator for n, p in plans.items()}, meta=meta)
