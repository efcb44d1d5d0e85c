"""The ``@SECONDS`` suffix shared by the fault-injection SPECs of the simulated processes
(``sim-dvrk``'s ``--inject``, ``sim-can``'s ``--inject``): the injection happens that many seconds
after serving started."""
from __future__ import annotations

import math


def split_at(text: str) -> tuple[str, float | None]:
    """``"SPEC@T"`` -> (``"SPEC"``, T); ``"SPEC"`` -> (``"SPEC"``, None). ValueError when T is not a
    finite number >= 0."""
    raw = text.strip()
    if "@" not in raw:
        return raw, None
    raw, _, t = raw.rpartition("@")
    try:
        at = float(t)
    except ValueError:
        at = math.nan
    if not (math.isfinite(at) and at >= 0.0):
        raise ValueError(f"{text.strip()!r}: expected @SECONDS (a number >= 0) at the end, found @{t}")
    return raw, at
