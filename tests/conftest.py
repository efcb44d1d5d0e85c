"""Test-suite settings: property tests are derandomized so that a run is reproducible (CI and a
developer see the same examples); run `pytest --hypothesis-seed=N` or set
HYPOTHESIS_PROFILE=explore to search with fresh examples."""
import os

from hypothesis import settings

settings.register_profile("ci", derandomize=True, deadline=None)
settings.register_profile("explore", deadline=None, max_examples=2000)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

import pathlib  # noqa: E402

CONFIGS = pathlib.Path(__file__).resolve().parent.parent / "deploy" / "configs"


def shipped_variant(tmp_path, name: str, replace: dict | None = None, append: str = "") -> pathlib.Path:
    """A copy of the shipped workcell ``deploy/configs/NAME.toml`` in ``tmp_path`` with each
    ``old -> new`` text replacement made (each must occur) and ``append`` added at the end."""
    text = (CONFIGS / f"{name}.toml").read_text()
    for old, new in (replace or {}).items():
        assert old in text, f"{old!r} not in {name}.toml"
        text = text.replace(old, new)
    path = tmp_path / f"{name}-variant.toml"
    path.write_text(text + append)
    return path


# The dVRK workcell at a 5 ms period (200 Hz) and 100 overruns in a row before the storm fault:
# for the tests that are about the real clock or signals, not about holding 1 kHz on a shared VM
# (there a 1 kHz run often overruns for tens of cycles in a row while other jobs run).
SLOW_REAL_CLOCK = {"period_s = 0.001                # 1 kHz": "period_s = 0.005",
                   "overrun_fault_count = 10": "overrun_fault_count = 100",
                   "master_timeout_s = 0.003": "master_timeout_s = 0.015",
                   "slave_timeout_s = 0.003": "slave_timeout_s = 0.015"}


class RealClockLoop:
    """A bridge built from a workcell file in this process, stepped on the real clock at its
    period (for the two-process tests: the devices are served by another process)."""

    def __init__(self, cfg):
        import time

        from bridge import assemble as A
        from bridge import workcell as W
        from bridge.clock import RealClock
        from bridge.teleop import Bridge

        self._sleep = time.sleep
        self.wc = W.load(cfg)
        self.clock = RealClock()
        sysm = A.build(self.wc, clock=self.clock)
        self.system = sysm
        self.b = Bridge(sysm.scene, sysm.slaves, sysm.masters, sysm.pairs, sysm.params)
        assert self.b.startup(), [e.message for e in self.b.events]
        self.k = 0
        self.next = self.clock.now()

    def run(self, seconds, until=None, each=None):
        """Step for ``seconds`` or until ``until(bridge)``; ``each(bridge)`` after every cycle."""
        b, dt = self.b, self.b.dt
        t_end = self.clock.now() + seconds
        while self.clock.now() < t_end:
            b.step(self.k, self.clock.now())
            self.k += 1
            if each is not None:
                each(b)
            if until is not None and until(b):
                return True
            self.next += dt
            delay = self.next - self.clock.now()
            if delay > 0:
                self._sleep(delay)
            else:
                self.next = self.clock.now()
        return False

    def follow(self, timeout=20.0):
        from bridge.teleop import TeleopState

        self.b.enable()
        ok = self.run(timeout, lambda b: b.state is TeleopState.FOLLOWING)
        assert ok, [f"{e.source}: {e.message}" for e in self.b.events][-8:]

    def close(self):
        self.b.shutdown()


def wait_for_process(proc, pred, timeout: float, what: str, log, name: str, poll: float = 0.002):
    """``pred()``'s first true value, polled; the test fails, with the end of ``log()`` (the
    process's stderr), if process ``proc`` (called ``name``) exits first or ``timeout`` s pass."""
    import time

    import pytest

    t_end = time.monotonic() + timeout
    while True:
        value = pred()
        if value:
            return value
        if proc.poll() is not None:
            pytest.fail(f"{name} exited ({proc.returncode}) before {what}:\n{log()}")
        if time.monotonic() > t_end:
            pytest.fail(f"timed out after {timeout} s waiting for {what}:\n{log()[-3000:]}")
        time.sleep(poll)


def real_clock_retry(attempts: int = 2):
    """For the two-process tests on the real clock: a failed assertion is tried once more in a
    fresh folder (a host pause of this shared VM now and then stalls a stream past a 50 ms
    watchdog, which is the watchdog working, not the code failing). The first failure is shown as
    a warning; a second one fails the test. Only AssertionError is retried."""
    import functools
    import warnings

    def deco(fn):
        @functools.wraps(fn)
        def wrapper(tmp_path, *a, **k):
            for i in range(attempts):
                d = tmp_path / f"attempt{i}"
                d.mkdir()
                try:
                    return fn(d, *a, **k)
                except AssertionError as exc:
                    if i == attempts - 1:
                        raise
                    warnings.warn(f"{fn.__name__}: attempt {i + 1} failed on the real clock, trying "
                                  f"again: {str(exc)[:400]}")
        return wrapper
    return deco
