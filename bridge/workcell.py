"""The workcell file: robots, masters, devices, pairs and virtual fixtures in one TOML file.

The pydantic models below are the only definition of the file (keys, types, ranges, defaults,
documentation); ``deploy/teleop-bridge.schema.json`` and ``docs/configuration.md`` are generated
from them (``python -m bridge.workcell --write``, checked by the tests). A file is validated as a
whole before anything starts: first its structure (every error at once), then the rules that need
the whole workcell (names, the period against the drivers and the VFI gains, the models' limits
and frames). Every error says where and what:

    run.toml: robots[1].base.xyz: expected 3 numbers, found [0.0, 0.1]

Command-line overrides (``--beta``, ``--duration``, ``--realtime``) are applied to the parsed file
and validated with it (``load(path, overrides)``).
"""
from __future__ import annotations

import math
import os
import pathlib
import tomllib
from dataclasses import dataclass
from typing import Annotated, Any, ClassVar, Literal, Union

import numpy as np
from pydantic import AfterValidator, Field, ValidationError, model_validator

import sim_backends.operator  # noqa: F401  (registers the "sim" master)
import sim_backends.servo  # noqa: F401  (registers the "sim" slave)
from controllers import models as M
from controllers.qp import validate_beta
from drivers import base as drivers
from drivers import mock as _mock  # noqa: F401  (registers the "mock" devices)
from drivers.can402 import settings as can402  # (registers the "can402" settings)
from drivers.can402.settings import CanSection
from drivers.crtk_zenoh.settings import ZenohSection  # (registers the "crtk_zenoh" settings)
from drivers.settings import Strict, fixed_length
from sim_backends.operator import HAND_DAMPING_NS_M, HANDLE_MASS_KG
from sim_backends.scripts import Script

DURATION_MAX_S = 24 * 3600.0    # the longest run (file: duration_s; command line: --duration)
# Discrete-time VFI: the distance may close by at most eta_d * period of the remaining margin per
# cycle, plus the linearisation error of a step; kept well below 1 (measured: the infant entry
# sphere at a 10 ms period is crossed by 0.08 mm at eta_d = 1/s and by 2.2 mm at 20/s).
VFI_GAIN_PERIOD_MAX = 0.05
# The kinematic controller closes eta * period of the pose error per cycle (a contraction below 1).
ETA_PERIOD_MAX = 0.5
TIMEOUT_MIN_PERIODS = 2         # a watchdog shorter than two periods trips on ordinary jitter
ENTRY_RADIUS_MIN_M = 5e-4       # below this the QP's tolerance is a fair part of the fixture
ROTATION_TOLERANCE = 1e-6       # |R^T R - I| and |det R - 1| for a registration or a base matrix

# ----------------------------------------------------------------------------- value types
Vec3 = Annotated[list[float], fixed_length(3), Field(min_length=3, max_length=3, description="3 numbers")]
Quat = Annotated[list[float], fixed_length(4), Field(min_length=4, max_length=4, description="w, x, y, z")]
Row3 = Annotated[list[float], fixed_length(3), Field(min_length=3, max_length=3)]
Row4 = Annotated[list[float], fixed_length(4), Field(min_length=4, max_length=4)]
Matrix3 = Annotated[list[Row3], fixed_length(3, "rows of 3 numbers"),
                    Field(min_length=3, max_length=3, description="3x3, rows")]
Matrix4 = Annotated[list[Row4], fixed_length(4, "rows of 4 numbers"),
                    Field(min_length=4, max_length=4, description="4x4, rows")]
Name = Annotated[str, Field(pattern=r"^[A-Za-z][A-Za-z0-9_./-]{0,63}$",
                            description="a letter, then letters, digits, _ . / -")]
Gain = Annotated[float, Field(gt=0.0, le=1000.0)]


class RealtimeSection(Strict):
    """Real-time settings of the loop thread (each applied only when permitted; a log line says
    which were not)."""

    fifo_priority: Annotated[int, Field(ge=1, le=99)] | None = None
    cpu: Annotated[int, Field(ge=0, le=1023)] | None = None
    mlockall: bool = False
    freeze_gc: bool = True
    cpu_dma_latency: bool = False


class LoopSection(Strict):
    """The control loop."""

    period_s: Annotated[float, Field(ge=1e-4, le=0.1, description="s; must suit every driver")] = 0.001
    overrun_fault_count: Annotated[int, Field(ge=1, le=100, description="overruns in a row that fault")] = 10
    realtime: RealtimeSection | None = None
    align_to: Annotated[str, Field(min_length=1, max_length=64, description=(
        "a master's name: the loop's phase follows that master's stream, so that each read comes "
        "align_age_s after a sample's stamp (bridge/phase.py); needs a crtk_zenoh master and [zenoh] "
        "clocks_synchronized = true"))] | None = None
    align_age_s: Annotated[float, Field(gt=0.0, le=0.05, description=(
        "s: the age of the master's newest sample (from its stamp) at the read that align_to aims "
        "at: the master's own stamp-to-publish time, the transport and a margin for their jitter "
        "(against sim-dvrk: 0.4 ms read before a quarter of the samples had arrived, 0.7 ms before "
        "1 %); less than the period"))] = 0.0007


class ControllerSection(Strict):
    """Problem (6): the weights, gains and the solver."""

    alpha: Annotated[float, Field(ge=0.0, le=1.0, description="translation vs rotation weight")] = 0.99
    beta: Annotated[float, AfterValidator(validate_beta), Field(
        json_schema_extra={"exclusiveMinimum": 0.0, "exclusiveMaximum": 1.0})] | None = Field(
        None, description="two robots: weights (beta, 1 - beta), in (0, 1); default 0.5")
    weights: dict[str, Annotated[float, Field(gt=0.0, le=1e3)]] | None = Field(
        None, description="per robot name (any number of robots); default equal")
    eta: Annotated[Gain, Field(description="1/s, kinematic controller gain")] = 20.0
    eta_d: Annotated[Gain, Field(description="1/s, VFI gain of fixtures that do not set their own")] = 5.0
    time_limit_s: Annotated[float, Field(ge=0.0, le=0.1, description="OSQP time limit, 0 = none")] = 0.0
    max_iter: Annotated[int, Field(ge=10, le=10_000)] = 150
    eps_abs: Annotated[float, Field(gt=0.0, le=1e-2)] = 1e-5
    eps_rel: Annotated[float, Field(gt=0.0, le=1e-2)] = 1e-5
    fallback: bool = True
    drift_compensation: bool = True
    solver: Literal["osqp", "daqp"] = Field(
        "osqp", description="osqp: OSQP with the DAQP fallback (default); daqp: DAQP's warm-started exact "
                            "active-set solve every step (see the README, 'Which solver')")

    @model_validator(mode="after")
    def _one_weighting(self):
        if self.beta is not None and self.weights is not None:
            raise ValueError("give beta (two robots) or weights (per robot), not both")
        return self


class RampSection(Strict):
    """The blend from the tool's pose onto the master's target when following starts."""

    max_velocity: Annotated[float, Field(gt=0.0, le=10.0)] = 2.0
    max_acceleration: Annotated[float, Field(gt=0.0, le=100.0)] = 8.0
    max_jerk: Annotated[float, Field(gt=0.0, le=1000.0)] = 60.0


class TeleopSection(Strict):
    """Teleoperation and the watchdogs (limits in seconds; each capped where larger would switch
    the check off)."""

    alignment_tolerance_deg: Annotated[float, Field(gt=0.0, le=15.0)] = 5.0
    master_timeout_s: Annotated[float, Field(gt=0.0, le=0.05)] = 0.003
    slave_timeout_s: Annotated[float, Field(gt=0.0, le=0.05)] = 0.003
    qp_failures_to_fault: Annotated[int, Field(ge=1, le=20)] = 5
    enable_timeout_s: Annotated[float, Field(gt=0.0, le=600.0)] = 5.0
    tracking_error_limit_rad: Annotated[float, Field(gt=0.0, le=0.5)] = 0.5
    tracking_error_limit_m: Annotated[float, Field(gt=0.0, le=0.05)] = 0.05
    master_speed_limit_m_s: Annotated[float, Field(gt=0.0, le=5.0)] = 2.0
    tool_speed_limit_m_s: Annotated[float, Field(gt=0.0, le=2.0)] = 1.0
    tool_angular_speed_limit_rad_s: Annotated[float, Field(gt=0.0, le=20.0)] = 10.0
    ramp: RampSection = RampSection()


class UrdfModel(Strict):
    """A robot model from a URDF file (path relative to the workcell file). The shaft is named by
    its distal frame (z axis along the shaft, distal) and its length and radius, as in the
    built-in models."""

    urdf: str
    tip_frame: str
    shaft_frame: str | None = None
    shaft_length: Annotated[float, Field(gt=0.0, le=2.0)] | None = None
    shaft_radius: Annotated[float, Field(gt=0.0, le=0.1)] | None = None


class Base(Strict):
    """Where the robot's base frame is in the world: ``xyz`` (m) and one of ``rpy`` (rad, roll
    about x, then pitch about y, then yaw about z, fixed axes), ``quat`` (w, x, y, z),
    ``aim`` (a world point the base's -z axis points at: a PSM's tool direction at yaw = pitch =
    0), or ``matrix`` (4x4, which then also gives the translation)."""

    xyz: Vec3 | None = None
    rpy: Vec3 | None = None
    quat: Quat | None = None
    aim: Vec3 | None = None
    matrix: Matrix4 | None = None

    @model_validator(mode="after")
    def _one_orientation(self):
        given = [k for k in ("rpy", "quat", "aim", "matrix") if getattr(self, k) is not None]
        if len(given) > 1:
            raise ValueError(f"give one of rpy, quat, aim or matrix, not {' and '.join(given)}")
        if self.matrix is not None and self.xyz is not None:
            raise ValueError("a matrix gives the translation too: drop xyz")
        return self


class JointLimitOverride(Strict):
    """Tighter joint limits than the model's (one number per joint; rad or m)."""

    min: list[float] | None = None
    max: list[float] | None = None


class Placement(Strict):
    """Simulation only: the robot's initial joints, given directly (``q0``) or by a tool-tip
    position (m, world) solved by inverse kinematics from ``guess``, with an optional shaft
    ``direction``."""

    q0: list[float] | None = None
    tip: Vec3 | None = None
    guess: list[float] | None = None
    direction: Vec3 | None = None

    @model_validator(mode="after")
    def _one_way(self):
        if (self.q0 is None) == (self.tip is None):
            raise ValueError("give q0 or tip (with guess), one of them")
        return self


def _device_union(kind: str):
    models = tuple(drivers.settings_model(kind, d) for d in drivers.driver_names(kind))
    return Annotated[Union[models], Field(discriminator="driver")]  # type: ignore[valid-type]


SlaveDeviceSettings = _device_union("slave")
MasterDeviceSettings = _device_union("master")


class Robot(Strict):
    """A slave robot and the device that drives it."""

    name: Name
    model: Literal[tuple(sorted(M.MODELS))] | UrdfModel  # type: ignore[valid-type]
    base: Base = Base()
    lambdas: list[Annotated[float, Field(ge=0.0, le=1e3)]] | None = Field(
        None, alias="lambda", description="Lambda diagonal per joint (default 0.01 each)")
    joint_limits: JointLimitOverride | None = None
    device: SlaveDeviceSettings
    placement: Placement | None = None


class Master(Strict):
    """A master (haptic) device; simulated masters have a scripted ``operator``."""

    name: Name
    device: MasterDeviceSettings
    operator: Script | None = None


class Registration(Strict):
    """Master base -> slave world (camera) rotation: one of ``rpy`` (rad), ``quat`` or ``matrix``."""

    rpy: Vec3 | None = None
    quat: Quat | None = None
    matrix: Matrix3 | None = None

    @model_validator(mode="after")
    def _one(self):
        given = [k for k in ("rpy", "quat", "matrix") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError("give one of rpy, quat or matrix")
        return self


class PairSection(Strict):
    """One master driving one robot."""

    name: Name | None = None
    master: Name
    robot: Name
    scale: Annotated[float, Field(gt=0.0, le=10.0, description="slave motion per master motion")] = 0.5
    registration: Registration | None = None
    eta_f: Annotated[float, Field(ge=0.0, le=2000.0, description="N/m")] = 350.0
    eta_v: Annotated[float, Field(ge=0.0, le=100.0, description="N s/m")] = 10.0
    force_max: Annotated[float, Field(gt=0.0, le=100.0, description="N")] = 10.0
    force_rate_max: Annotated[float, Field(gt=0.0, le=10_000.0, description="N/s")] = 500.0


Point = Literal["tip", "shaft"]
Zone = Literal["restricted", "safe"]
Clearance = Annotated[float, Field(ge=0.0, le=1.0, description="m")]
Positive = Annotated[float, Field(gt=0.0, le=1.0, description="m")]


class _Fixture(Strict):
    name: Name
    eta_d: Gain | None = None


class PlaneFixture(_Fixture):
    """The robot point stays on the side ``normal`` points to, ``d_safe`` (m) or more away from
    the plane through ``point`` (or at ``offset`` = n.x along the normal)."""

    kind: Literal["plane"]
    robot: Name
    at: Point = "tip"
    normal: Vec3
    point: Vec3 | None = None
    offset: float | None = None
    d_safe: Clearance = 0.0

    @model_validator(mode="after")
    def _where(self):
        if (self.point is None) == (self.offset is None):
            raise ValueError("give the plane's point or its offset, one of them")
        return self


class CuboidFixture(_Fixture):
    """The robot point stays inside the axis-aligned box [min, max] (m, world), ``d_safe`` or more
    from every wall (six rows, named by wall: ``NAME/-x`` .. ``NAME/+z``)."""

    kind: Literal["cuboid"]
    robot: Name
    at: Point = "tip"
    min: Vec3
    max: Vec3
    d_safe: Clearance = 0.0


class EntrySphereFixture(_Fixture):
    """Safe zone: the robot's shaft line stays within ``radius`` (m) of ``center`` (the paper's
    entry sphere; the run summary shows its largest distance against the radius)."""

    kind: Literal["entry_sphere"]
    robot: Name
    center: Vec3
    radius: Annotated[float, Field(ge=ENTRY_RADIUS_MIN_M, le=0.1, description="m")]


class ShaftShaftFixture(_Fixture):
    """Two robots' shafts stay ``d_safe`` (m, at least the sum of their radii) apart."""

    kind: Literal["shaft_shaft"]
    robots: Annotated[list[Name], Field(min_length=2, max_length=2)]
    d_safe: Positive


class WorldOrRobotPoint(Strict):
    """A point: fixed in the world (``position``, m) or on another robot (``robot``, ``at``)."""

    position: Vec3 | None = None
    robot: Name | None = None
    at: Point = "tip"

    @model_validator(mode="after")
    def _one(self):
        if (self.position is None) == (self.robot is None):
            raise ValueError("give position (world) or robot, one of them")
        return self


class PointPointFixture(_Fixture):
    """The robot point stays ``d_safe`` (m) or more away from ``other`` (restricted) or within
    ``d_safe`` of it (safe)."""

    kind: Literal["point_point"]
    robot: Name
    at: Point = "tip"
    other: WorldOrRobotPoint
    zone: Zone = "restricted"
    d_safe: Positive


class WorldOrShaftLine(Strict):
    """A line: through ``point`` along ``direction`` (world, m) or another robot's shaft
    (``shaft_of``)."""

    point: Vec3 | None = None
    direction: Vec3 | None = None
    shaft_of: Name | None = None

    @model_validator(mode="after")
    def _one(self):
        if self.shaft_of is None and (self.point is None or self.direction is None):
            raise ValueError("give point and direction (world), or shaft_of")
        if self.shaft_of is not None and (self.point is not None or self.direction is not None):
            raise ValueError("give point and direction (world), or shaft_of, not both")
        return self


class PointLineFixture(_Fixture):
    """The robot point stays ``d_safe`` (m) or more from ``line`` (restricted) or within it (safe)."""

    kind: Literal["point_line"]
    robot: Name
    at: Point = "tip"
    line: WorldOrShaftLine
    zone: Zone = "restricted"
    d_safe: Positive


class JointLimitsFixture(Strict):
    """A robot's joint limits are always on; list them to set their gain or margin, or their
    place among the rows (they are added after the other fixtures otherwise)."""

    kind: Literal["joint_limits"]
    name: Name | None = None
    robot: Name
    eta_d: Gain | None = None
    margin: Annotated[float, Field(ge=0.0, le=1.0, description="rad or m inside each limit")] = 0.0


Fixture = Annotated[Union[PlaneFixture, CuboidFixture, EntrySphereFixture, ShaftShaftFixture, PointPointFixture,
                          PointLineFixture, JointLimitsFixture], Field(discriminator="kind")]


class SimSection(Strict):
    """Simulation only: the servo model of simulated slaves, the operators' hands."""

    servo_bandwidth_hz: Annotated[float, Field(gt=0.0, le=1000.0)] = 30.0
    delay_cycles: Annotated[int, Field(ge=0, le=100)] = 1
    quantization_rad: Annotated[float, Field(ge=0.0, le=0.01)] = 1e-5
    quantization_m: Annotated[float, Field(ge=0.0, le=0.001)] = 1e-6
    velocity_feedforward: bool = False
    hand_stiffness: Annotated[float, Field(ge=10.0, le=1e5, description="N/m, the operator's grip on a "
                                           "simulated master's handle (a spring from the hand)")] = 300.0
    handle_mass: Annotated[float, Field(ge=0.01, le=10.0, description="kg, the simulated handle's moving mass "
                                        "(the force accelerates it; see sim_backends.operator)")] = HANDLE_MASS_KG
    hand_damping: Annotated[float, Field(ge=0.0, le=1000.0, description="N s/m, the grip's damper, in "
                                         "parallel with hand_stiffness")] = HAND_DAMPING_NS_M
    tremor_rms_m: Annotated[float, Field(ge=0.0, le=0.01)] = 0.0003
    hard_stop_margin_rad: Annotated[float, Field(ge=0.0, le=1.0)] = 0.05
    hard_stop_margin_m: Annotated[float, Field(ge=0.0, le=0.1)] = 0.005


class MonitoringSection(Strict):
    """Remote monitoring over zenoh (``bridge.monitor_pub``): a publisher thread, never the loop,
    publishes ``{prefix}{name}/status``, ``/events`` and ``/telemetry`` (JSON), answers
    ``{prefix}{name}/config`` and declares the liveliness token ``{prefix}{name}/alive``. Its own
    zenoh session: ``[monitoring.zenoh]``, or else the workcell's ``[zenoh]`` settings."""

    enabled: bool = False
    telemetry_hz: Annotated[float, Field(gt=0.0, le=200.0, description="Hz, telemetry samples (downsampled "
                                         "from the loop in its publish phase)")] = 50.0
    status_hz: Annotated[float, Field(gt=0.0, le=20.0, description="Hz, status samples")] = 4.0
    prefix: Annotated[str, Field(pattern=r"^([A-Za-z0-9_-]+/)+$", description="key prefix ending in /")] = \
        "teleop_bridge/"
    zenoh: ZenohSection | None = Field(None, description="the publisher's session (default: the workcell's "
                                       "[zenoh] endpoints, in a session of its own)")
    event_queue: Annotated[int, Field(ge=16, le=1_000_000, description="events waiting to be sent; more are "
                                      "counted as dropped")] = 10_000


class RecordingSection(Strict):
    """MCAP recording of every run (``teleop-bridge run --record FILE`` turns it on for one run and
    names the file). Relative paths are taken from the folder of the workcell file."""

    enabled: Annotated[bool, Field(description="record every run")] = False
    path: Annotated[Annotated[str, Field(min_length=1)] | None,
                    Field(description="the recording's file (.mcap)")] = None
    dir: Annotated[Annotated[str, Field(min_length=1)] | None,
                   Field(description="folder for one TIME-WORKCELL.mcap per run (default: the run folder)")] = None
    split_size_mb: Annotated[Annotated[float, Field(gt=0.0, le=1e6)] | None,
                             Field(description="MB on disk; a new file past this size")] = None
    split_duration_s: Annotated[Annotated[float, Field(gt=0.0, le=DURATION_MAX_S)] | None,
                                Field(description="s of run time; a new file after this long")] = None

    @model_validator(mode="after")
    def _one_place(self):
        if self.path is not None and self.dir is not None:
            raise ValueError("give path or dir, not both")
        return self


class Workcell(Strict):
    """A teleoperation workcell (one TOML file)."""

    name: Name | None = None
    description: str = ""
    duration_s: Annotated[float, Field(gt=0.0, le=DURATION_MAX_S)] | None = None
    realtime: bool = False
    loop: LoopSection = LoopSection()
    controller: ControllerSection = ControllerSection()
    teleop: TeleopSection = TeleopSection()
    robots: Annotated[list[Robot], Field(min_length=1, max_length=16)]
    masters: Annotated[list[Master], Field(max_length=16)] = []
    pairs: Annotated[list[PairSection], Field(max_length=16)] = []
    constraints: Annotated[list[Fixture], Field(max_length=256)] = []
    zenoh: ZenohSection | None = None
    can: CanSection | None = None
    sim: SimSection = SimSection()
    monitoring: MonitoringSection = MonitoringSection()
    recording: RecordingSection = RecordingSection()

    source: ClassVar[str] = "<config>"

    def robot_index(self, name: str) -> int:
        return [r.name for r in self.robots].index(name)


# ----------------------------------------------------------------------------- errors
@dataclass(frozen=True)
class Issue:
    """One error: the key path, what was expected, and (if any) what was found."""

    path: str
    message: str
    found: Any = None
    has_found: bool = True

    def text(self, source: str) -> str:
        found = f", found {_show(self.found)}" if self.has_found else ""
        return f"{source}: {self.path}: {self.message}{found}"


class ConfigError(ValueError):
    """Every error of a configuration file (``errors``), one line each."""

    def __init__(self, source: str, errors: list[Issue]):
        self.source, self.errors = source, list(errors)
        super().__init__("\n".join(e.text(source) for e in self.errors))

    @property
    def key(self) -> str:
        return self.errors[0].path if self.errors else ""


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 120 else text[:117] + "..."


def _path(loc: tuple) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "(file)"


_TAGGED = {"device", "operator"}       # discriminated unions whose tag pydantic puts in the path
_FIXTURE_KINDS = {"plane", "cuboid", "entry_sphere", "shaft_shaft", "point_point", "point_line", "joint_limits"}


def _clean_loc(loc: tuple) -> tuple:
    """Drop the union tags pydantic adds to a path (``device.sim.x`` -> ``device.x``) and the
    inner type names of value unions."""
    out = []
    for i, part in enumerate(loc):
        prev = loc[i - 1] if i else None
        if isinstance(part, str) and (prev in _TAGGED or (isinstance(prev, int) and len(out) >= 2
                                                           and out[-2] == "constraints" and part in _FIXTURE_KINDS)):
            continue
        if isinstance(part, str) and (part.startswith(("function-", "union[", "list[", "literal[", "str", "float",
                                                       "int", "bool", "nullable[", "json-or-python"))
                                      or part in ("UrdfModel",)):
            continue
        out.append(part)
    return tuple(out)


def _expected(err: dict) -> tuple[str, bool]:
    """The message of one pydantic error in this file's words, and whether it has a found value."""
    t, ctx = err["type"], err.get("ctx", {})
    bound = {"greater_than": "> {gt}", "greater_than_equal": ">= {ge}", "less_than": "< {lt}",
             "less_than_equal": "<= {le}"}
    if t in bound:
        return "expected a number " + bound[t].format(**{k: _g(v) for k, v in ctx.items()}), True
    if t in ("too_short", "too_long"):
        lo, hi = ctx.get("min_length"), ctx.get("max_length")
        if t == "too_short" and lo is not None and hi is None:
            return f"expected at least {lo} items", True
        n = ctx.get("min_length") if t == "too_short" else ctx.get("max_length")
        if lo is not None and lo == hi:
            return f"expected {n} numbers" if err.get("_numbers") else f"expected {n} items", True
        return (f"expected at least {n} items" if t == "too_short" else f"expected at most {n} items"), True
    simple = {
        "float_type": "expected a number", "int_type": "expected an integer", "int_from_float": "expected an integer",
        "bool_type": "expected true or false", "string_type": "expected a string", "list_type": "expected an array",
        "finite_number": "expected a finite number (no nan or inf)", "dict_type": "expected a table",
        "model_type": "expected a table", "model_attributes_type": "expected a table",
    }
    if t in simple:
        return simple[t], True
    if t == "missing":
        return "a required key is missing", False
    if t == "extra_forbidden":
        return "unknown key", False
    if t == "literal_error":
        return f"expected one of {ctx.get('expected')}", True
    if t in ("union_tag_invalid", "union_tag_not_found"):
        tag = ctx.get("discriminator", "").strip("'")
        return f"expected {tag} one of {ctx.get('expected_tags')}", t == "union_tag_invalid"
    if t == "string_pattern_mismatch":
        return "expected a name: a letter, then letters, digits, _ . / - (at most 64)", True
    if t == "fixed_length":
        return f"expected {ctx['n']} {ctx['what']}", True
    if t == "value_error":
        return str(ctx.get("error", err["msg"])), False
    return err["msg"][0].lower() + err["msg"][1:], True


def _g(v) -> str:
    return f"{v:g}" if isinstance(v, (int, float)) else str(v)


def _issues_from(exc: ValidationError, data: Any) -> list[Issue]:
    out, seen = [], set()
    for err in exc.errors(include_url=False):
        loc = _clean_loc(err["loc"])
        if err["type"] in ("too_short", "too_long") and all(_is_number(x) for x in (err.get("input") or [])):
            err = dict(err, _numbers=True)
        msg, has_found = _expected(err)
        if err["type"] == "extra_forbidden":
            known = _known_keys(loc[:-1], data)
            if known:
                msg += "; expected one of " + ", ".join(known)
        key = (loc, msg)
        if key in seen:
            continue
        seen.add(key)
        out.append(Issue(_path(loc), msg, err.get("input"), has_found))
    return out


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _known_keys(loc: tuple, data: Any) -> list[str]:
    """The keys the model at ``loc`` accepts (for 'unknown key' messages)."""
    model: Any = Workcell
    node = data
    for part in loc:
        if isinstance(part, int):
            node = node[part] if isinstance(node, list) and part < len(node) else None
            continue
        field = getattr(model, "model_fields", {}).get(part) if model else None
        if field is None:
            # by alias
            field = next((f for f in getattr(model, "model_fields", {}).values() if f.alias == part), None)
        if field is None:
            return []
        node = node.get(part) if isinstance(node, dict) else None
        model = _model_of(field.annotation, node)
    if model is None or not hasattr(model, "model_fields"):
        return []
    return sorted(f.alias or n for n, f in model.model_fields.items())


def _model_of(annotation, node):
    """The model class an annotation resolves to for the table ``node`` (unions by their tag)."""
    import typing

    args = typing.get_args(annotation)
    origin = typing.get_origin(annotation)
    if origin is typing.Annotated:
        return _model_of(args[0], node)
    if origin is list:
        return _model_of(args[0], node[0] if isinstance(node, list) and node else None)
    if origin is dict:
        return None
    if origin in (Union, getattr(__import__("types"), "UnionType", Union)):
        models = [m for a in args if (m := _model_of(a, node)) is not None]
        if len(models) == 1:
            return models[0]
        for m in models:
            for tag in ("driver", "kind", "script"):
                f = m.model_fields.get(tag)
                if f is not None and isinstance(node, dict) and node.get(tag) in typing.get_args(f.annotation):
                    return m
        return None
    if isinstance(annotation, type) and hasattr(annotation, "model_fields"):
        return annotation
    return None


# ----------------------------------------------------------------------------- loading
def read_toml(path: str | pathlib.Path) -> dict:
    """The parsed file; ConfigError for an unreadable, non-UTF-8, invalid or too deeply nested file."""
    p = pathlib.Path(path)
    src = str(p)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ConfigError(src, [Issue("(file)", "expected a readable TOML file", exc.strerror or str(exc))]) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(src, [Issue("(file)", f"expected UTF-8 text; byte {exc.start} is not",
                                      raw[exc.start:exc.start + 1])]) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(src, [Issue("(syntax)", "expected valid TOML", str(exc))]) from None
    except RecursionError:
        raise ConfigError(src, [Issue("(syntax)", "arrays or inline tables nested too deeply", None, False)]) from None


def load(path: str | pathlib.Path, overrides: dict | None = None) -> Workcell:
    """Read and validate a workcell file (``overrides``: dotted key -> value, applied first)."""
    data = read_toml(path)
    return parse(data, str(path), overrides, base_dir=pathlib.Path(path).resolve().parent)


def apply_overrides(data: dict, overrides: dict | None) -> dict:
    """``data`` with ``{"controller.beta": 0.9, "masters[0].operator.hold_s": 3.0}`` set in it."""
    import copy
    import re

    data = copy.deepcopy(data)
    for key, value in (overrides or {}).items():
        parts = [p for p in re.split(r"\.|\[(\d+)\]", key) if p]
        node = data
        for i, part in enumerate(parts):
            last = i == len(parts) - 1
            idx = int(part) if part.isdigit() else part
            if last:
                node[idx] = value
            else:
                if isinstance(idx, str) and idx not in node:
                    node[idx] = {}
                node = node[idx]
    return data


def parse(data: dict, source: str = "<config>", overrides: dict | None = None,
          base_dir: pathlib.Path | None = None) -> Workcell:
    """Validate a parsed document into a ``Workcell``; ConfigError with every error otherwise."""
    data = apply_overrides(data, overrides)
    try:
        wc = Workcell.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(source, _issues_from(exc, data)) from None
    except RecursionError:
        raise ConfigError(source, [Issue("(file)", "nested too deeply", None, False)]) from None
    wc.__dict__["_source"] = source
    wc.__dict__["_base_dir"] = base_dir or pathlib.Path.cwd()
    issues = check(wc)
    if issues:
        raise ConfigError(source, issues)
    return wc


def effective(wc: Workcell) -> dict:
    """The workcell as validated (defaults filled in, overrides applied) as plain JSON values, the
    keys as the file spells them: ``parse(effective(wc), ..., base_dir=base_dir_of(wc))`` gives
    ``wc`` back (a recording carries it)."""
    return wc.model_dump(mode="json", by_alias=True, exclude_none=True)


def source_of(wc: Workcell) -> str:
    return wc.__dict__.get("_source", "<config>")


def base_dir_of(wc: Workcell) -> pathlib.Path:
    return wc.__dict__.get("_base_dir", pathlib.Path.cwd())


# ----------------------------------------------------------------------------- whole-file rules
def model_spec(robot: Robot, base_dir: pathlib.Path) -> M.ModelSpec:
    """The model spec of a robot (built-in by name, or its URDF relative to ``base_dir``)."""
    if isinstance(robot.model, str):
        return M.get_spec(robot.model)
    m = robot.model
    path = pathlib.Path(m.urdf)
    if not path.is_absolute():
        path = base_dir / path
    return M.ModelSpec(name=path.stem, urdf=path, tip_frame=m.tip_frame, shaft_frame=m.shaft_frame,
                       shaft_length=m.shaft_length, shaft_radius=m.shaft_radius)


def load_model(spec: M.ModelSpec):
    """The pinocchio model of ``spec``; ValueError naming what is wrong (file, frame)."""
    import pinocchio

    if not spec.urdf.is_file():
        raise ValueError(f"cannot read URDF {spec.urdf}")
    try:
        model = pinocchio.buildModelFromUrdf(str(spec.urdf))
    except Exception as exc:   # pinocchio raises ValueError/RuntimeError with the parser's text
        raise ValueError(f"URDF {spec.urdf} does not load: {str(exc).strip()[:200]}") from None
    for label, frame in (("tip_frame", spec.tip_frame), ("shaft_frame", spec.shaft_frame)):
        if frame is not None and not model.existFrame(frame):
            names = sorted({f.name for f in model.frames})
            raise ValueError(f"{label} {frame!r} is not a frame of {spec.urdf.name}; its frames: "
                             + ", ".join(names[:30]))
    return model


def rotation_matrix(rpy=None, quat=None, matrix=None) -> np.ndarray:
    """A rotation from rpy (fixed axes x, y, z), a quaternion (normalised) or a matrix (as is)."""
    if matrix is not None:
        return np.array(matrix, float)
    if quat is not None:
        from controllers import quaternion as Q

        q = np.array(quat, float)
        return Q.to_matrix(q / np.linalg.norm(q))
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    Rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    Ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return Rz @ Ry @ Rx


def _is_rotation(R: np.ndarray) -> bool:
    return bool(np.all(np.isfinite(R)) and np.abs(R.T @ R - np.eye(3)).max() < ROTATION_TOLERANCE
                and abs(np.linalg.det(R) - 1.0) < ROTATION_TOLERANCE)


def base_transform(base: Base) -> np.ndarray:
    """The 4x4 base transform of a ``Base`` table (checked by ``check``)."""
    if base.matrix is not None:
        return np.array(base.matrix, float)
    xyz = np.array(base.xyz if base.xyz is not None else [0.0, 0.0, 0.0], float)
    if base.aim is not None:
        from sim_backends.scenes import aim_base

        return aim_base(xyz, base.aim)
    T = np.eye(4)
    if base.rpy is not None or base.quat is not None:
        T[:3, :3] = rotation_matrix(base.rpy, base.quat)
    T[:3, 3] = xyz
    return T


def registration_matrix(reg: Registration | None) -> np.ndarray:
    if reg is None:
        return np.eye(3)
    return rotation_matrix(reg.rpy, reg.quat, reg.matrix)


def weights_of(wc: Workcell) -> list[float] | None:
    """Per-robot weights in robot order, or None (beta, or equal weights)."""
    c = wc.controller
    if c.weights is None:
        return None
    return [c.weights[r.name] for r in wc.robots]


def check(wc: Workcell) -> list[Issue]:
    """The rules that need the whole workcell (each error with its key path)."""
    out: list[Issue] = []

    def err(path, message, found=None, has_found=True):
        out.append(Issue(path, message, found, has_found))

    robots = [r.name for r in wc.robots]
    masters = [m.name for m in wc.masters]
    for label, names, key in (("robot", robots, "robots"), ("master", masters, "masters")):
        for i, n in enumerate(names):
            if names.index(n) != i:
                err(f"{key}[{i}].name", f"another {label} is already called {n!r}", n)
    T = wc.loop.period_s
    # --- real hardware runs on the real clock: simulated time would send it setpoints as fast as
    # the CPU goes, each computed for a period that did not pass
    if not wc.realtime:
        for key, items in (("robots", wc.robots), ("masters", wc.masters)):
            for i, it in enumerate(items):
                if not type(it.device).simulated:
                    err("realtime", f"driver {it.device.driver!r} of {key}[{i}] ({it.name}) talks to devices "
                        f"on the real clock: set realtime = true (or run --realtime)", wc.realtime)
                    break
            else:
                continue
            break
    # --- periods the drivers serve
    for key, items in (("robots", wc.robots), ("masters", wc.masters)):
        for i, it in enumerate(items):
            lo, hi = type(it.device).period_range_s
            if not lo <= T <= hi:
                err("loop.period_s", f"expected a period in [{lo:g}, {hi:g}] s, the range driver "
                    f"{it.device.driver!r} of {key}[{i}] ({it.name}) serves", T)
    # --- gains against the period
    c = wc.controller
    if c.eta * T > ETA_PERIOD_MAX:
        err("controller.eta", f"eta * period must be <= {ETA_PERIOD_MAX:g} (the kinematic controller "
            f"would not contract in discrete time); at period {T:g} s use eta <= {ETA_PERIOD_MAX / T:g}", c.eta)
    if c.time_limit_s > T:
        err("controller.time_limit_s", f"expected at most the period ({T:g} s)", c.time_limit_s)

    def gain_check(path, eta_d):
        if eta_d * T > VFI_GAIN_PERIOD_MAX:
            err(path, f"eta_d * period must be <= {VFI_GAIN_PERIOD_MAX:g} (the discrete-time VFI lets the "
                f"fixture be crossed); at period {T:g} s use eta_d <= {VFI_GAIN_PERIOD_MAX / T:g}", eta_d)

    gain_check("controller.eta_d", c.eta_d)
    # --- weights
    if c.beta is not None and len(robots) != 2:
        err("controller.beta", f"beta weighs two robots; this workcell has {len(robots)}: use weights", c.beta)
    if c.weights is not None:
        for n in c.weights:
            if n not in robots:
                err(f"controller.weights.{n}", f"no robot {n!r}; robots: {', '.join(robots)}", n)
        for n in robots:
            if n not in c.weights:
                err("controller.weights", f"robot {n!r} has no weight", sorted(c.weights))
    # --- teleop timeouts against the period
    for key in ("master_timeout_s", "slave_timeout_s"):
        v = getattr(wc.teleop, key)
        if v < TIMEOUT_MIN_PERIODS * T - 1e-12:
            err(f"teleop.{key}", f"expected at least {TIMEOUT_MIN_PERIODS} periods ({TIMEOUT_MIN_PERIODS * T:g} s)", v)
    # --- the loop's phase locked to a master's stream
    if wc.loop.align_to is not None:
        m = next((m for m in wc.masters if m.name == wc.loop.align_to), None)
        if m is None:
            err("loop.align_to", f"no master {wc.loop.align_to!r}; masters: "
                f"{', '.join(x.name for x in wc.masters) or 'none'}", wc.loop.align_to)
        elif m.device.driver != "crtk_zenoh":
            err("loop.align_to", f"master {m.name!r} is {m.device.driver}: only a crtk_zenoh master's samples carry "
                "the stamp the phase lock measures", wc.loop.align_to)
        elif wc.zenoh is None or not wc.zenoh.clocks_synchronized:
            err("loop.align_to", "needs [zenoh] clocks_synchronized = true: without synchronised clocks a sample's "
                "age, which the phase lock measures, is unknown", wc.loop.align_to)
        elif not wc.realtime:
            err("loop.align_to", "needs realtime = true (a stream's phase exists on the real clock only)",
                wc.loop.align_to)
        if wc.loop.align_age_s >= T:
            err("loop.align_age_s", f"expected less than the period ({T:g} s)", wc.loop.align_age_s)
    # --- realtime
    rt = wc.loop.realtime
    if rt is not None and rt.cpu is not None:
        n = os.cpu_count() or 1
        if rt.cpu >= n:
            err("loop.realtime.cpu", f"this machine has CPUs 0..{n - 1}", rt.cpu)
    # --- robots: models, bases, lambdas, limits, placements
    base_dir = base_dir_of(wc)
    kin_models = {}
    for i, r in enumerate(wc.robots):
        p = f"robots[{i}]"
        try:
            spec = model_spec(r, base_dir)
            model = load_model(spec)
        except ValueError as exc:
            err(f"{p}.model", str(exc), None, False)
            continue
        kin_models[r.name] = (spec, model)
        n = model.nq
        b = r.base
        if b.matrix is not None:
            Tm = np.array(b.matrix, float)
            if not (_is_rotation(Tm[:3, :3]) and np.allclose(Tm[3], [0, 0, 0, 1])):
                err(f"{p}.base.matrix", "expected a rigid transform (rotation block, last row 0 0 0 1)", b.matrix)
        if b.quat is not None and np.linalg.norm(b.quat) < 1e-9:
            err(f"{p}.base.quat", "expected a non-zero quaternion", b.quat)
        if b.aim is not None and np.linalg.norm(np.array(b.aim) - np.array(b.xyz or [0, 0, 0])) < 1e-9:
            err(f"{p}.base.aim", "expected a point away from xyz", b.aim)
        if r.lambdas is not None and len(r.lambdas) != n:
            err(f"{p}.lambda", f"expected {n} numbers (one per joint of {spec.name})", r.lambdas)
        lo, hi = np.array(model.lowerPositionLimit), np.array(model.upperPositionLimit)
        jl = r.joint_limits
        if jl is not None:
            for key, vals, bad in (("min", jl.min, lambda v: v < lo - 1e-12), ("max", jl.max, lambda v: v > hi + 1e-12)):
                if vals is None:
                    continue
                if len(vals) != n:
                    err(f"{p}.joint_limits.{key}", f"expected {n} numbers (one per joint)", vals)
                    continue
                v = np.array(vals, float)
                if np.any(bad(v)):
                    j = int(np.argmax(bad(v)))
                    err(f"{p}.joint_limits.{key}", f"joint {j} limit {v[j]:g} is outside the model's "
                        f"[{lo[j]:g}, {hi[j]:g}]: overrides may only tighten", vals)
            if jl.min is not None and jl.max is not None and len(jl.min) == n == len(jl.max):
                if np.any(np.array(jl.min) >= np.array(jl.max)):
                    err(f"{p}.joint_limits", "expected min < max on every joint", [jl.min, jl.max])
        simulated = type(r.device).simulated
        if simulated and r.placement is None:
            err(f"{p}.placement", f"a simulated robot (driver {r.device.driver!r}) needs its initial placement",
                None, False)
        if not simulated and not type(r.device).fakeable and r.placement is not None:
            err(f"{p}.placement", f"only simulated robots take a placement; driver {r.device.driver!r} reads "
                "the joints from the robot", None, False)
        pl = r.placement
        if pl is not None:
            for key, vals in (("q0", pl.q0), ("guess", pl.guess)):
                if vals is not None and len(vals) != n:
                    err(f"{p}.placement.{key}", f"expected {n} numbers (one per joint)", vals)
            if pl.q0 is not None and len(pl.q0) == n:
                q = np.array(pl.q0)
                if np.any(q < lo) or np.any(q > hi):
                    err(f"{p}.placement.q0", "expected joints within the model's limits", pl.q0)
    # --- masters
    for i, m in enumerate(wc.masters):
        simulated = type(m.device).simulated
        if simulated and m.operator is None:
            err(f"masters[{i}].operator", f"a simulated master (driver {m.device.driver!r}) needs an operator "
                "script", None, False)
        if not simulated and not type(m.device).fakeable and m.operator is not None:
            err(f"masters[{i}].operator", "only simulated masters take an operator script", None, False)
    # --- zenoh devices: one session, distinct namespaces
    zenoh_devices = [(key, i, it) for key, items in (("robots", wc.robots), ("masters", wc.masters))
                     for i, it in enumerate(items) if it.device.driver == "crtk_zenoh"]
    if zenoh_devices and wc.zenoh is None:
        err("zenoh", "a workcell with crtk_zenoh devices needs a [zenoh] table (its connect or listen "
            "endpoints)", None, False)
    seen_ns: dict[str, str] = {}
    for key, i, it in zenoh_devices:
        ns = it.device.prefix + it.device.namespace
        if ns in seen_ns:
            err(f"{key}[{i}].device.namespace", f"{seen_ns[ns]} already uses namespace {ns!r}", it.device.namespace)
        seen_ns.setdefault(ns, f"{key}[{i}]")
    # --- remote monitoring
    if wc.monitoring.enabled:
        if wc.monitoring.zenoh is None and wc.zenoh is None:
            err("monitoring.zenoh", "monitoring needs a zenoh session: a [monitoring.zenoh] table (its listen "
                "or connect endpoints) or the workcell's [zenoh] table", None, False)
        mz = wc.monitoring.zenoh or wc.zenoh
        if mz is not None and not (mz.connect or mz.listen):
            where = "monitoring.zenoh" if wc.monitoring.zenoh is not None else "zenoh"
            err(f"{where}.connect", "monitoring needs an explicit endpoint (connect or listen)", None, False)
        if wc.name is not None and "/" in wc.name:
            err("name", "with monitoring enabled the name is one zenoh key segment: no '/'", wc.name)
    # --- CAN buses and can402 axes
    _check_can(wc, kin_models, err)
    # --- pairs
    used_r, used_m, pair_names = {}, {}, []
    for i, pr in enumerate(wc.pairs):
        p = f"pairs[{i}]"
        if pr.master not in masters:
            err(f"{p}.master", f"no master {pr.master!r}; masters: {', '.join(masters) or 'none'}", pr.master)
        elif pr.master in used_m:
            err(f"{p}.master", f"master {pr.master!r} already drives a robot in pairs[{used_m[pr.master]}]",
                pr.master)
        else:
            used_m[pr.master] = i
            dev = wc.masters[masters.index(pr.master)].device
            if pr.force_max > dev.max_force_n:
                err(f"{p}.force_max", f"expected at most {dev.max_force_n:g} N, the limit of master "
                    f"{pr.master!r} (driver {dev.driver!r})", pr.force_max)
        if pr.robot not in robots:
            err(f"{p}.robot", f"no robot {pr.robot!r}; robots: {', '.join(robots)}", pr.robot)
        elif pr.robot in used_r:
            err(f"{p}.robot", f"robot {pr.robot!r} is already driven by pairs[{used_r[pr.robot]}]: one master "
                "per robot", pr.robot)
        else:
            used_r[pr.robot] = i
        name = pr.name or pr.robot
        if name in pair_names:
            err(f"{p}.name", f"another pair is already called {name!r}", name)
        pair_names.append(name)
        reg = pr.registration
        if reg is not None:
            R = registration_matrix(reg)
            if reg.matrix is not None and not _is_rotation(R):
                err(f"{p}.registration.matrix", "expected a rotation (orthonormal, determinant +1)", reg.matrix)
            if reg.quat is not None and np.linalg.norm(reg.quat) < 1e-9:
                err(f"{p}.registration.quat", "expected a non-zero quaternion", reg.quat)
    # --- constraints
    cnames = []
    for i, f in enumerate(wc.constraints):
        p = f"constraints[{i}]"
        names = [f.robot] if hasattr(f, "robot") else list(f.robots)
        keys = ["robot"] if hasattr(f, "robot") else [f"robots[{j}]" for j in range(len(names))]
        for key, n in zip(keys, names):
            if n not in robots:
                err(f"{p}.{key}", f"no robot {n!r}; robots: {', '.join(robots)}", n)
        name = f.name or f"{f.robot}/joint_limits"
        if name in cnames:
            err(f"{p}.name", f"another constraint is already called {name!r}", name)
        cnames.append(name)
        if getattr(f, "eta_d", None) is not None:
            gain_check(f"{p}.eta_d", f.eta_d)
        at = getattr(f, "at", None)
        if at == "shaft" and f.robot in kin_models and kin_models[f.robot][0].shaft_frame is None:
            err(f"{p}.at", f"robot {f.robot!r} has no shaft frame", at)
        if f.kind == "plane" and np.linalg.norm(f.normal) < 1e-9:
            err(f"{p}.normal", "expected a non-zero normal", f.normal)
        if f.kind == "cuboid":
            size = np.array(f.max) - np.array(f.min)
            if np.any(size <= 2.0 * f.d_safe):
                err(f"{p}.max", f"expected max > min + 2 d_safe on every axis (a box of positive size)", f.max)
        if f.kind == "shaft_shaft":
            if len(set(f.robots)) != 2:
                err(f"{p}.robots", "expected two different robots", f.robots)
            elif all(n in kin_models for n in f.robots):
                specs = [kin_models[n][0] for n in f.robots]
                if any(s.shaft_frame is None for s in specs):
                    err(f"{p}.robots", "both robots need a shaft", f.robots)
                else:
                    r_sum = sum(float(s.shaft_radius or 0.0) for s in specs)
                    if f.d_safe <= r_sum:
                        err(f"{p}.d_safe", f"expected more than the sum of the shaft radii ({r_sum * 1e3:g} mm)",
                            f.d_safe)
        if f.kind == "point_point" and f.other.robot is not None:
            if f.other.robot not in robots:
                err(f"{p}.other.robot", f"no robot {f.other.robot!r}", f.other.robot)
            elif f.other.robot == f.robot and f.other.at == f.at:
                err(f"{p}.other", "a point against itself", f.other.robot)
        if f.kind == "point_line":
            if f.line.shaft_of is not None and f.line.shaft_of not in robots:
                err(f"{p}.line.shaft_of", f"no robot {f.line.shaft_of!r}", f.line.shaft_of)
            if f.line.direction is not None and np.linalg.norm(f.line.direction) < 1e-9:
                err(f"{p}.line.direction", "expected a non-zero direction", f.line.direction)
        if f.kind == "entry_sphere" and f.robot in kin_models and kin_models[f.robot][0].shaft_frame is None:
            err(f"{p}.robot", f"robot {f.robot!r} has no shaft to pass through the entry", f.robot)
    jl_robots = [f.robot for f in wc.constraints if f.kind == "joint_limits"]
    for i, f in enumerate(wc.constraints):
        if f.kind == "joint_limits" and jl_robots.count(f.robot) > 1 and jl_robots.index(f.robot) != \
                [j for j, g in enumerate(wc.constraints) if g.kind == "joint_limits"].index(i):
            err(f"constraints[{i}].robot", f"robot {f.robot!r} has its joint limits listed twice", f.robot)
    return out


def _check_can(wc: Workcell, kin_models: dict, err) -> None:
    """can402 robots: a [can] section, known buses, a ``remote`` bus's channel on 127.0.0.1, one
    robot per bus (its SYNC producer), node ids unique on a bus, one axis per joint (``lead_m``
    exactly on the prismatic ones), and every bus's load at the loop period within
    ``can402.BUS_LOAD_LIMIT`` (worst-case bit stuffing)."""
    from controllers.kinematics import joint_types

    can_robots = [(i, r) for i, r in enumerate(wc.robots) if r.device.driver == "can402"]
    if not can_robots:
        return
    if wc.can is None:
        err("can", "a workcell with can402 robots needs a [can] section with its [[can.buses]]", None, False)
        return
    buses = [b.name for b in wc.can.buses]
    for j, b in enumerate(wc.can.buses):
        if buses.index(b.name) != j:
            err(f"can.buses[{j}].name", f"another bus is already called {b.name!r}", b.name)
    channels: dict[tuple[str, str], int] = {}
    for j, b in enumerate(wc.can.buses):
        key = (b.interface, b.channel)
        if key in channels:
            err(f"can.buses[{j}].channel", f"can.buses[{channels[key]}] already uses {b.interface} channel "
                f"{b.channel!r}", b.channel)
        channels.setdefault(key, j)
        if b.interface in ("remote", "loopback"):
            try:
                (can402.remote_port if b.interface == "remote" else can402.loopback_port)(b.channel)
            except ValueError as exc:
                err(f"can.buses[{j}].channel", str(exc), b.channel)
    owner: dict[str, str] = {}
    nodes: dict[tuple[str, int], str] = {}
    on_bus: dict[str, list] = {b: [] for b in buses}
    for i, r in can_robots:
        p = f"robots[{i}].device"
        axes = r.device.axes
        if r.name in kin_models:
            types = joint_types(kin_models[r.name][1])
            if len(axes) != len(types):
                err(f"{p}.axes", f"expected {len(types)} axes (one per joint of {kin_models[r.name][0].name}, in "
                    f"joint order), found {len(axes)}", len(axes))
            for j, (a, t) in enumerate(zip(axes, types)):
                if t == "P" and a.lead_m is None:
                    err(f"{p}.axes[{j}].lead_m", f"joint {j + 1} is prismatic: give the lead (m per screw "
                        "revolution)", None, False)
                if t == "R" and a.lead_m is not None:
                    err(f"{p}.axes[{j}].lead_m", f"joint {j + 1} is revolute: drop lead_m", a.lead_m)
        for j, a in enumerate(axes):
            q = f"{p}.axes[{j}]"
            if a.bus not in buses:
                err(f"{q}.bus", f"no bus {a.bus!r}; buses: {', '.join(buses)}", a.bus)
                continue
            if owner.setdefault(a.bus, r.name) != r.name:
                err(f"{q}.bus", f"bus {a.bus!r} already carries robot {owner[a.bus]!r}: one robot per bus (its "
                    "driver is the bus's SYNC producer)", a.bus)
            if (a.bus, a.node) in nodes:
                err(f"{q}.node", f"node {a.node} on bus {a.bus!r} is already {nodes[(a.bus, a.node)]}", a.node)
            nodes.setdefault((a.bus, a.node), q)
            if a.node == wc.can.bridge_node and wc.can.bridge_heartbeat_timeout_s > 0.0:
                err(f"{q}.node", f"node {a.node} is the bridge's own heartbeat node (can.bridge_node): give the "
                    "drive another node id or set can.bridge_node to one no drive has", a.node)
            on_bus[a.bus].append((a, r.device.velocity_pdo))
    T = wc.loop.period_s
    watch = wc.can.bridge_heartbeat_timeout_s
    shortest = max(can402.BRIDGE_WATCH_MIN_S, can402.BRIDGE_WATCH_MIN_PERIODS * T)
    if 0.0 < watch < shortest - 1e-12:
        err("can.bridge_heartbeat_timeout_s", f"{watch:g} s is too short a watch on the bridge: the bridge sends its "
            f"heartbeat every quarter of it from a loop of period {T:g} s, so a late cycle or two would fault the "
            f"drives; give at least {shortest:g} s (20 ms and {can402.BRIDGE_WATCH_MIN_PERIODS} periods), or 0 for "
            "none", watch)
    # a robot over several real buses: its SYNCs are split on the wire by the RPDOs queued ahead of
    # each (the driver holds back every reading split by more than can.max_sync_skew_s)
    limit = wc.can.max_sync_skew_s
    for i, r in enumerate(wc.robots):
        if r.device.driver != "can402" or limit <= 0.0:
            continue
        wire = {}
        for b in wc.can.buses:
            n = sum(1 for a in r.device.axes if a.bus == b.name)
            if n and b.interface not in can402.SIMULATED_INTERFACES:
                wire[b.name] = can402.sync_wire_s(b, n)
        if len(wire) > 1 and max(wire.values()) - min(wire.values()) > limit:
            split = ", ".join(f"{name} {t * 1e3:.3f} ms" for name, t in wire.items())
            err(f"robots[{i}].device.axes", f"robot {r.name!r}'s SYNCs would leave its buses "
                f"{(max(wire.values()) - min(wire.values())) * 1e3:.3f} ms apart on the wire every cycle (the RPDOs "
                f"ahead of each: {split}), more than can.max_sync_skew_s = {limit * 1e3:g} ms, so no joint reading "
                "would ever be published: balance its axes over the buses (or raise can.max_sync_skew_s)",
                f"{(max(wire.values()) - min(wire.values())) * 1e3:.3f} ms")
    for j, b in enumerate(wc.can.buses):
        load = can402.bus_load(b.name, b.bitrate, T, on_bus[b.name], wc.can.bridge_heartbeat_ms)
        if load.load > can402.BUS_LOAD_LIMIT:
            err(f"can.buses[{j}]", f"bus {b.name!r} would be loaded {load.load * 100:.1f} % at {1.0 / T:g} Hz "
                f"({load.axes} axes, {load.bits_per_s / 1e3:.0f} kbit/s of {b.bitrate / 1e3:g}: RPDO, TPDOs, SYNC, "
                f"the drives' and the bridge's heartbeats, worst-case bit stuffing), more than {can402.BUS_LOAD_LIMIT * 100:.0f} %: "
                + load.advice(T), f"{load.load * 100:.1f} %")


def can_bus_loads(wc: Workcell) -> list:
    """Each ``[[can.buses]]`` bus's cyclic load (``drivers.can402.settings.BusLoad``) at the loop
    period, for a valid workcell (``check-config`` prints them)."""
    if wc.can is None:
        return []
    on_bus: dict[str, list] = {b.name: [] for b in wc.can.buses}
    for r in wc.robots:
        if r.device.driver == "can402":
            for a in r.device.axes:
                on_bus.setdefault(a.bus, []).append((a, r.device.velocity_pdo))
    return [can402.bus_load(b.name, b.bitrate, wc.loop.period_s, on_bus[b.name], wc.can.bridge_heartbeat_ms)
            for b in wc.can.buses]


# ----------------------------------------------------------------------------- shipped files
CONFIGS_DIR = pathlib.Path(__file__).resolve().parent.parent / "deploy" / "configs"


def shipped_names() -> list[str]:
    """The workcells shipped in ``deploy/configs`` (``run --scenario NAME``)."""
    return sorted(p.stem for p in CONFIGS_DIR.glob("*.toml"))


def shipped(name: str) -> pathlib.Path:
    """The path of shipped workcell ``name``; ValueError naming the known ones."""
    path = CONFIGS_DIR / f"{name}.toml"
    if not path.is_file():
        raise ValueError(f"no shipped workcell {name!r}; known: {', '.join(shipped_names())}")
    return path


# ----------------------------------------------------------------------------- generated files
SCHEMA_PATH = pathlib.Path(__file__).resolve().parent.parent / "deploy" / "teleop-bridge.schema.json"
DOCS_PATH = pathlib.Path(__file__).resolve().parent.parent / "docs" / "configuration.md"


def json_schema() -> dict:
    """The JSON Schema of the workcell file (for editors: taplo / Even Better TOML)."""
    s = Workcell.model_json_schema(by_alias=True)
    s["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    s["$id"] = "https://teleop-bridge.invalid/teleop-bridge.schema.json"
    return s


def _type_text(schema: dict, defs: dict) -> str:
    if "$ref" in schema:
        return "table " + schema["$ref"].split("/")[-1]
    if "anyOf" in schema:
        parts = [_type_text(s, defs) for s in schema["anyOf"] if s.get("type") != "null"]
        return " or ".join(parts)
    if "oneOf" in schema:
        return " or ".join(_type_text(s, defs) for s in schema["oneOf"])
    if "const" in schema:
        return repr(schema["const"]).replace("'", '"')
    if "enum" in schema:
        return " | ".join(f'"{v}"' for v in schema["enum"])
    t = schema.get("type")
    if t == "array":
        items = schema.get("items", {})
        n = ""
        if schema.get("minItems") is not None and schema.get("minItems") == schema.get("maxItems"):
            n = f"{schema['minItems']} x "
        return f"array of {n}{_type_text(items, defs)}"
    if t == "object" and "additionalProperties" in schema:
        return "table of " + _type_text(schema["additionalProperties"], defs)
    rng = []
    for k, sym in (("exclusiveMinimum", ">"), ("minimum", ">="), ("exclusiveMaximum", "<"), ("maximum", "<=")):
        if k in schema:
            rng.append(f"{sym} {schema[k]:g}")
    out = {"number": "number", "integer": "integer", "string": "string", "boolean": "boolean"}.get(t, str(t))
    return out + (f" ({', '.join(rng)})" if rng else "")


def docs_markdown() -> str:
    """``docs/configuration.md``: every table and key of the file, from the models."""
    schema = json_schema()
    defs = schema.get("$defs", {})
    lines = ["# Workcell file reference", "",
             "Generated from the models in `bridge/workcell.py` by `python -m bridge.workcell --write` "
             "(a test checks that this page and `deploy/teleop-bridge.schema.json` match them). "
             "A walk through a whole file is in the README, \"Describe your workcell\"; the shipped "
             "files are in `deploy/configs/`.", "",
             "Rules that need the whole file (each an error with its key path):", "",
             "- names: robots, masters, pairs and constraints have unique names; a pair names an existing "
             "master and robot; one master per robot and one robot per master;",
             f"- `loop.period_s` lies in every configured driver's range; `controller.eta * period_s <= "
             f"{ETA_PERIOD_MAX:g}`; every `eta_d * period_s <= {VFI_GAIN_PERIOD_MAX:g}` (discrete-time VFI); "
             f"watchdog timeouts are at least {TIMEOUT_MIN_PERIODS} periods; `time_limit_s` at most one period;",
             "- `beta` only with two robots, `weights` name every robot;",
             "- a model (built-in or URDF) loads and has the named frames; `lambda`, joint-limit overrides "
             "and placements have one number per joint; overrides only tighten the model's limits;",
             "- a registration or base matrix is a rotation (orthonormal, determinant +1);",
             "- a pair's `force_max` is at most its master driver's `max_force_n`;",
             "- simulated devices (`sim`, `mock`) need a `placement` (robots) or an `operator` (masters); "
             "real devices take neither;",
             "- a shaft-shaft `d_safe` exceeds the sum of the shaft radii; a cuboid has positive size;",
             "- `can402` robots: a `[can]` section; each axis names a declared bus; one robot per bus; node ids "
             "unique on a bus; one axis per joint, `lead_m` exactly on the prismatic joints; each bus's cyclic "
             f"load (RPDO, TPDOs, SYNC, heartbeats, worst-case bit stuffing) at most "
             f"{can402.BUS_LOAD_LIMIT * 100:.0f} % of its bitrate;",
             "- at start-up, a robot already inside a restricted zone or outside a safe zone is reported by "
             "name and distance and the bridge does not enable.", ""]
    order = ["Workcell"] + sorted(k for k in defs if k != "Workcell")
    top = dict(schema)
    for name in order:
        d = top if name == "Workcell" else defs[name]
        lines.append(f"## {name}")
        lines.append("")
        desc = (d.get("description") or "").strip()
        if desc:
            lines.append(" ".join(desc.split()))
            lines.append("")
        props = d.get("properties", {})
        if not props:
            continue
        req = set(d.get("required", []))
        lines.append("| key | type | default | |")
        lines.append("|---|---|---|---|")
        for key, ps in props.items():
            if key in req:
                default = "required"
            elif isinstance(ps.get("default"), dict):
                default = "(its defaults)"
            else:
                default = f"`{ps['default']!r}`" if "default" in ps else ""
            default = default.replace("None", "none").replace("True", "true").replace("False", "false")
            note = " ".join((ps.get("description") or "").split())
            lines.append(f"| `{key}` | {_type_text(ps, defs).replace('|', '/')} | {default} | {note} |")
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def main(argv: list[str] | None = None) -> int:
    import argparse
    import json

    ap = argparse.ArgumentParser(prog="python -m bridge.workcell", description="write the schema and the docs")
    ap.add_argument("--write", action="store_true", help=f"write {SCHEMA_PATH.name} and {DOCS_PATH.name}")
    args = ap.parse_args(argv)
    schema_text = json.dumps(json_schema(), indent=2) + "\n"
    if args.write:
        SCHEMA_PATH.write_text(schema_text)
        DOCS_PATH.write_text(docs_markdown())
        print(f"wrote {SCHEMA_PATH} and {DOCS_PATH}")
    else:
        print(schema_text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
