"""Per-driver configuration schemas (pydantic 2), registered with the driver's name.

A workcell file names a device's driver and that driver's own settings in one table
(``[robots.device]``, ``[masters.device]``); the table is validated by the settings model the
driver registered (``drivers.base.register(kind, name, settings=...)``), so a driver's keys, types
and ranges are defined once, next to the driver. What every settings model says about its driver:

- ``period_range_s``: the control periods (s) the driver can serve; the workcell's
  ``loop.period_s`` must lie in every configured driver's range;
- ``simulated``: the device is simulated (it takes an initial ``placement`` or an ``operator``
  script from the workcell file; a real device's state comes from the device);
- masters: ``max_force_n`` (N), the largest force the device may be commanded; a pair's
  ``force_max`` above it is an error.
"""
from __future__ import annotations

from typing import ClassVar

from pydantic import BaseModel, BeforeValidator, ConfigDict
from pydantic_core import PydanticCustomError


class Strict(BaseModel):
    """The base of every configuration model: unknown keys, type coercion (a string for a number,
    true for 1), NaN and infinity are errors."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, validate_default=True)


class DriverSettings(Strict):
    """Base of a driver's settings: subclasses add ``driver: Literal["name"]`` and their keys."""

    period_range_s: ClassVar[tuple[float, float]] = (1e-4, 0.1)
    simulated: ClassVar[bool] = False
    # a real device that ``teleop-bridge sim-dvrk`` can stand in for: its placement / operator
    # in the file are optional and used only by that fake process
    fakeable: ClassVar[bool] = False


def fixed_length(n: int, what: str = "numbers") -> BeforeValidator:
    """An array of exactly ``n`` items: a wrong length is one error, "expected 3 numbers", with
    the array found (pydantic's own length errors do not say both bounds)."""

    def check(value):
        if isinstance(value, list) and len(value) != n:
            raise PydanticCustomError("fixed_length", "expected {n} {what}", {"n": n, "what": what})
        return value

    return BeforeValidator(check)
