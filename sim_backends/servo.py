"""Simulated slave robot (driver ``"sim"``): per-joint critically damped position servos.

Each joint follows ``q'' = w^2 (r - q) + 2 w (v - q')`` with ``w = 2 pi bandwidth_hz`` (damping 1),
``r`` the commanded setpoint and ``v`` its velocity feed-forward, both held constant between
updates (zero-order hold). With ``v = 0`` a unit step gives ``y(t) = 1 - (1 + w t) e^{-w t}``; with the
feed-forward a ramp is tracked without the ``2 v / w`` lag. The linear ODE is integrated in closed form,
so the state is exact at any read time, whatever the spacing of reads.

A command written in cycle k (cycles are counted by reads) starts acting at the read of cycle
``k + delay_cycles``. Reported positions are quantized like encoders; the true state is kept
(``true_position``). Hard stops ``q_min``/``q_max`` clip the state and zero the velocity; with stops
the servo is stepped in closed form at ``period_s`` so a stop is never jumped over. They are the
arm's mechanical stops, not the controller's joint limits: the scenarios put them beyond the model
limits (``SimOptions.hard_stop_margin_rad`` / ``_m``) so that a joint overshooting a model limit
shows in the encoder readings instead of being clipped at exactly that limit.
States, watchdog, command checks and fault injection are those of ``drivers.mock.EmulatedSlave``.
Units: rad for "R" joints, m for "P" joints, s.
"""
from __future__ import annotations

import math
from collections import deque
from typing import Annotated, ClassVar, Literal, Sequence

import numpy as np

from pydantic import Field

from drivers.base import register
from drivers.mock import DEFAULT_HISTORY_LEN, EMULATED_HEARTBEAT_S, EMULATED_PERIOD_RANGE_S, ConsumingClock, EmulatedSlave
from drivers.settings import DriverSettings


class SimSlaveSettings(DriverSettings):
    """``driver = "sim"``: the servo model of ``[sim]`` (bandwidth, delay, quantization, hard stops
    beyond the model limits). Simulated: the robot's ``placement`` gives its initial joints."""

    period_range_s: ClassVar[tuple[float, float]] = EMULATED_PERIOD_RANGE_S
    simulated: ClassVar[bool] = True
    driver: Literal["sim"]
    watchdog_s: Annotated[float, Field(gt=0.0, le=0.1)] = EMULATED_HEARTBEAT_S


__all__ = ["SimSlave", "servo_step"]


def servo_step(q: np.ndarray, qd: np.ndarray, r: np.ndarray, v: np.ndarray, omega: float,
               dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact state after ``dt`` s of the critically damped servo with ``r``, ``v`` held constant.

    With ``x = q - r - 2 v / w`` the ODE is ``x'' + 2 w x' + w^2 x = 0``, whose solution is
    ``x(t) = (x0 + (x0' + w x0) t) e^{-w t}``, ``x'(t) = (x0' - w (x0' + w x0) t) e^{-w t}``.
    """
    offset = r + 2.0 * v / omega
    x0 = q - offset
    c = qd + omega * x0
    decay = math.exp(-omega * dt)
    return offset + (x0 + c * dt) * decay, (qd - omega * c * dt) * decay


@register("slave", "sim", settings=SimSlaveSettings)
class SimSlave(EmulatedSlave):
    """Slave arm simulated by critically damped joint servos with delay, quantization and hard stops.

    ``joint_types``: "R" (rad) or "P" (m) per joint; ``q0`` (n,) initial position; ``bandwidth_hz`` Hz;
    ``delay_cycles`` >= 0 commands of transport delay; ``period_s`` s, the servo's own step, used
    only to enforce hard stops between reads; ``quantization_rad`` / ``quantization_m`` encoder
    resolution (0 = none); ``q_min`` / ``q_max`` (n,) hard stops (None = none); ``watchdog_s`` s;
    ``velocity_feedforward``: use the command's velocity in the servo (else it is ignored).
    Reported velocity is the true (unquantized) joint velocity. Deterministic.
    """

    def __init__(self, name: str, joint_types: Sequence[str], q0: Sequence[float],
                 bandwidth_hz: float = 30.0, delay_cycles: int = 1, period_s: float = 0.001,
                 quantization_rad: float = 1e-5, quantization_m: float = 1e-6,
                 clock: ConsumingClock | None = None, watchdog_s: float = 0.03,
                 q_min: Sequence[float] | None = None, q_max: Sequence[float] | None = None,
                 velocity_feedforward: bool = True, history_len: int = DEFAULT_HISTORY_LEN) -> None:
        types = tuple(str(t).upper() for t in joint_types)
        if not types or any(t not in ("R", "P") for t in types):
            raise ValueError(f"joint_types must be a non-empty sequence of 'R'/'P', got {joint_types!r}")
        super().__init__(name, len(types), clock, watchdog_s, history_len)
        n = self.n_joints
        if not bandwidth_hz > 0.0:
            raise ValueError(f"bandwidth_hz must be > 0 Hz, got {bandwidth_hz!r}")
        if int(delay_cycles) < 0:
            raise ValueError(f"delay_cycles must be >= 0, got {delay_cycles!r}")
        if not period_s > 0.0:
            raise ValueError(f"period_s must be > 0 s, got {period_s!r}")
        if quantization_rad < 0.0 or quantization_m < 0.0:
            raise ValueError("quantization must be >= 0")
        self.joint_types = types
        self.bandwidth_hz = float(bandwidth_hz)
        self.omega = 2.0 * math.pi * self.bandwidth_hz          # rad/s
        self.delay_cycles = int(delay_cycles)
        self.period_s = float(period_s)
        self.velocity_feedforward = bool(velocity_feedforward)
        self.quantization = np.array([quantization_rad if t == "R" else quantization_m for t in types])
        self.q_min = self._limit(q_min, -np.inf, "q_min")
        self.q_max = self._limit(q_max, np.inf, "q_max")
        if np.any(self.q_min > self.q_max):
            raise ValueError("q_min must be <= q_max")
        self._has_stops = bool(np.any(np.isfinite(self.q_min)) or np.any(np.isfinite(self.q_max)))
        q = np.array(q0, dtype=float).reshape(-1)
        if q.shape != (n,) or not np.all(np.isfinite(q)):
            raise ValueError(f"q0 must be {n} finite values, got {q0!r}")
        if np.any(q < self.q_min) or np.any(q > self.q_max):
            raise ValueError(f"q0 {q} outside the hard stops [{self.q_min}, {self.q_max}]")
        self._q = q                          # true position
        self._qd = np.zeros(n)               # true velocity
        self._r = q.copy()                   # active setpoint
        self._v = np.zeros(n)                # active velocity feed-forward
        self._pending: deque[tuple[int, np.ndarray, np.ndarray]] = deque()
        self._reads = 0
        self._t: float | None = None         # time the state refers to

    def _limit(self, values: Sequence[float] | None, default: float, label: str) -> np.ndarray:
        if values is None:
            return np.full(self.n_joints, default)
        a = np.array(values, dtype=float).reshape(-1)
        if a.shape != (self.n_joints,) or np.any(np.isnan(a)):
            raise ValueError(f"{label} must be {self.n_joints} numbers, got {values!r}")
        return a

    @property
    def true_position(self) -> np.ndarray:
        """Unquantized joint position (n,) at the last read/write time."""
        return self._q.copy()

    @property
    def true_velocity(self) -> np.ndarray:
        return self._qd.copy()

    @property
    def setpoint(self) -> np.ndarray:
        """Setpoint the servo is tracking now (after the transport delay)."""
        return self._r.copy()

    def quantize(self, q: np.ndarray) -> np.ndarray:
        """Encoder reading of ``q``: rounded to the joint type's resolution."""
        step = self.quantization
        safe = np.where(step > 0.0, step, 1.0)
        return np.where(step > 0.0, np.round(q / safe) * safe, q)

    # Motion-model hooks of EmulatedSlave.
    def _advance(self, now: float) -> None:
        if self._t is None:
            self._t = now
            return
        dt = now - self._t
        if dt <= 0.0:
            return
        if not self._has_stops:
            self._q, self._qd = servo_step(self._q, self._qd, self._r, self._v, self.omega, dt)
        else:
            steps = max(1, math.ceil(dt / self.period_s - 1e-9))
            h = dt / steps
            for _ in range(steps):
                q, qd = servo_step(self._q, self._qd, self._r, self._v, self.omega, h)
                hit = (q < self.q_min) | (q > self.q_max)
                if np.any(hit):
                    q = np.clip(q, self.q_min, self.q_max)
                    qd = np.where(hit, 0.0, qd)
                self._q, self._qd = q, qd
        self._t = now

    def _begin_cycle(self) -> None:
        self._reads += 1
        self._release()

    def _release(self) -> None:
        while self._pending and self._pending[0][0] <= self._reads:
            _, self._r, self._v = self._pending.popleft()

    def _command(self, now: float, position: np.ndarray, velocity: np.ndarray) -> None:
        v = velocity if self.velocity_feedforward else np.zeros(self.n_joints)
        self._pending.append((self._reads + self.delay_cycles, position, v))
        self._release()

    def _hold(self, now: float) -> None:
        self._pending.clear()
        self._r = self._q.copy()
        self._v = np.zeros(self.n_joints)

    def _measured(self) -> tuple[np.ndarray, np.ndarray]:
        return self.quantize(self._q), self._qd.copy()
