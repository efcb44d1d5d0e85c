"""Configuration: one TOML file, validated up front.

Every error names the file, the key path, what was expected and what was found, e.g.
``run.toml: beta: expected a number in (0, 1), found 1.5``. Unknown keys are errors
too (a typo must not silently fall back to a default). See ``deploy/examples/*.toml``.
"""
from __future__ import annotations

import math
import pathlib
import tomllib
from dataclasses import dataclass, field
from typing import Any

from sim_backends.scenarios import SCENARIOS, SimOptions

from .realtime import RealtimeSettings
from .runtime import LoopConfig


class ConfigError(ValueError):
    def __init__(self, source: str, key: str, expected: str, found: Any):
        self.source, self.key, self.expected, self.found = source, key, expected, found
        super().__init__(f"{source}: {key}: expected {expected}, found {found!r}")


@dataclass
class RunConfig:
    scenario: str = "dvrk-priority"
    beta: float | None = None
    duration_s: float | None = None
    realtime: bool = False
    loop: LoopConfig = field(default_factory=LoopConfig)
    controller: dict = field(default_factory=dict)
    teleop: dict = field(default_factory=dict)
    sim: SimOptions = field(default_factory=SimOptions)
    source: str = "<defaults>"


def _num(lo=-math.inf, hi=math.inf, lo_open=False, integer=False, hi_open=False):
    def check(v):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not isinstance(v, int)):
            return False
        if not math.isfinite(v):
            return False
        return (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
    lo_s = "(" if lo_open else "["
    hi_s = ")" if hi_open else "]"
    what = "an integer" if integer else "a number"
    return check, f"{what} in {lo_s}{lo:g}, {hi:g}{hi_s}"


_BOOL = (lambda v: isinstance(v, bool), "true or false")
_NONE_OR_INT = (lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 0, "an integer >= 0")

DURATION_MAX_S = 24 * 3600.0   # the longest run (file: duration_s; command line: --duration)

_TOP = {
    "scenario": (lambda v: v in SCENARIOS, "one of " + ", ".join(SCENARIOS)),
    "beta": _num(0.0, 1.0, lo_open=True, hi_open=True),  # see controllers.qp.validate_beta
    "duration_s": _num(0.0, DURATION_MAX_S, lo_open=True),
    "realtime": _BOOL,
}
_LOOP = {
    "period_s": _num(1e-4, 0.1),
    "overrun_fault_count": _num(1, 10_000, integer=True),
}
_RT = {
    "fifo_priority": _num(1, 99, integer=True),
    "cpu": _NONE_OR_INT,
    "mlockall": _BOOL,
    "freeze_gc": _BOOL,
    "cpu_dma_latency": _BOOL,
}
_CONTROLLER = {
    "eta": _num(0.0, 1000.0, lo_open=True),
    "eta_d": _num(0.0, 1000.0, lo_open=True),
    "time_limit_s": _num(0.0, 0.1),
    "entry_radius": _num(0.0, 0.05, lo_open=True),
    "transfers": _num(1, 3, integer=True),
    "drift_compensation": _BOOL,
}
_TELEOP = {
    "alignment_tolerance_deg": _num(0.0, 90.0, lo_open=True),
    "master_timeout_cycles": _num(1.0, 1000.0),
    "slave_timeout_cycles": _num(1.0, 1000.0),
    "qp_failures_to_fault": _num(1, 10_000, integer=True),
    "enable_timeout_s": _num(0.0, 600.0, lo_open=True),
    "tracking_error_limit_rad": _num(0.0, 10.0, lo_open=True),
    "tracking_error_limit_m": _num(0.0, 1.0, lo_open=True),
}
_SIM = {
    "driver": (lambda v: v in ("sim", "mock"), '"sim" or "mock"'),
    "servo_bandwidth_hz": _num(0.0, 1000.0, lo_open=True),
    "delay_cycles": _num(0, 100, integer=True),
    "quantization_rad": _num(0.0, 0.01),
    "quantization_m": _num(0.0, 0.001),
    "velocity_feedforward": _BOOL,
    "hand_stiffness": _num(0.0, 1e5, lo_open=True),
    "tremor_rms_m": _num(0.0, 0.01),
    "hard_stop_margin_rad": _num(0.0, 1.0),
    "hard_stop_margin_m": _num(0.0, 0.1),
}
_SECTIONS = {"loop": _LOOP, "controller": _CONTROLLER, "teleop": _TELEOP, "sim": _SIM}


def _check_table(source: str, prefix: str, table: Any, schema: dict) -> dict:
    if not isinstance(table, dict):
        raise ConfigError(source, prefix, "a table", table)
    out = {}
    for key, value in table.items():
        path = f"{prefix}.{key}" if prefix else key
        if key not in schema:
            raise ConfigError(source, path, "one of the keys " + ", ".join(sorted(schema)), key)
        check, expected = schema[key]
        if not check(value):
            raise ConfigError(source, path, expected, value)
        out[key] = value
    return out


def parse(data: dict, source: str = "<config>") -> RunConfig:
    """Validate a parsed TOML document into a RunConfig."""
    top = {k: v for k, v in data.items() if k not in _SECTIONS}
    cfg = RunConfig(source=source)
    loop_tab = dict(data.get("loop", {})) if isinstance(data.get("loop", {}), dict) else data.get("loop")
    rt_tab = loop_tab.pop("realtime", {}) if isinstance(loop_tab, dict) else {}
    for k, v in _check_table(source, "", top, _TOP).items():
        setattr(cfg, k, v)
    lp = _check_table(source, "loop", loop_tab, _LOOP)
    rt = _check_table(source, "loop.realtime", rt_tab, _RT)
    cfg.loop = LoopConfig(period_s=lp.get("period_s", 0.001), overrun_fault_count=lp.get("overrun_fault_count", 10),
                          realtime=RealtimeSettings(**rt))
    cfg.controller = _check_table(source, "controller", data.get("controller", {}), _CONTROLLER)
    check_combination(cfg)
    tele = _check_table(source, "teleop", data.get("teleop", {}), _TELEOP)
    if "alignment_tolerance_deg" in tele:
        tele["alignment_tolerance"] = math.radians(tele.pop("alignment_tolerance_deg"))
    cfg.teleop = tele
    cfg.sim = SimOptions(**_check_table(source, "sim", data.get("sim", {}), _SIM))
    return cfg


_INFANT_ONLY = ("entry_radius", "transfers")


def check_combination(cfg: RunConfig, source: str | None = None) -> None:
    """Checks that need the whole configuration (run again after command-line overrides)."""
    if cfg.scenario == "dvrk-priority":
        for key in _INFANT_ONLY:
            if key in cfg.controller:
                raise ConfigError(source or cfg.source, f"controller.{key}",
                                  "no such key for scenario dvrk-priority", key)


def load(path: str | pathlib.Path) -> RunConfig:
    """Read and validate a TOML file; ConfigError (a ValueError) with a clear message if bad."""
    p = pathlib.Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError(str(p), "(file)", "a readable TOML file", exc.strerror or str(exc)) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(p), "(syntax)", "valid TOML", str(exc)) from None
    return parse(data, str(p))
