"""numba for the controller's compiled kernels (``controllers/kernels.py``, and the rows in
``constraints.py`` and ``geometry.py``): the import, ``NUMBA_DISABLE_JIT`` and the decorator.

Kept apart from the kernels and left out of mutation testing (``do_not_mutate``): mutmut turns
every function of a mutated module into a trampoline, and these run at import, where a
trampoline in a subprocess started from a temporary directory cannot find mutmut's
configuration (the stats run failed on every such test).
"""
from __future__ import annotations

import os
import warnings


def _disabled_by_env() -> bool:
    """NUMBA_DISABLE_JIT as numba reads it (an integer; unset or 0: compiled)."""
    value = os.environ.get("NUMBA_DISABLE_JIT", "").strip()
    try:
        return bool(int(value)) if value else False
    except ValueError:
        return True   # numba itself refuses such a value; here it means what it says: not compiled


# The kernels are compiled unless NUMBA_DISABLE_JIT asks otherwise (``make mutate``). numba is a
# hard dependency: without it the control step would run as plain Python, about 15x slower than
# the 1 ms period, so a numba that does not import is an error here, naming why, not a slow loop.
COMPILED = not _disabled_by_env()
if COMPILED:
    try:
        import numba
    except Exception as exc:   # ImportError, or a numba/numpy/llvmlite mismatch raising anything
        raise ImportError(f"controllers.kernels: numba does not import ({type(exc).__name__}: {exc}); the "
                          "control step needs it (reinstall from requirements.lock), or set "
                          "NUMBA_DISABLE_JIT=1 to run it as plain Python (tests only: far too slow "
                          "for the loop)") from exc
else:
    numba = None
    warnings.warn("controllers.kernels: NUMBA_DISABLE_JIT is set, the control step runs as plain Python, far "
                  "slower than a 1 kHz loop needs (for tests and mutation runs only)", RuntimeWarning, stacklevel=2)


def jit(fn, signature: str):
    """``fn`` compiled for exactly ``signature`` (at import, or loaded from numba's cache), so
    that nothing is ever compiled later, in the loop: other argument types are a TypeError.
    ``fn`` itself with ``NUMBA_DISABLE_JIT`` set (``COMPILED`` False).

    A cache entry that cannot be used (no writable cache directory; a file truncated by a power
    cut or a full disk) never stops the import: the function is then compiled without the cache
    (about 2 s for all of them), with a warning naming the cause. Keep every compiled function
    that calls another compiled function in the same file as its callee: numba's cache checks
    only the caller's own file, so a change to a callee elsewhere would not reach it."""
    if not COMPILED:
        return fn
    # error_model="numpy": a division by zero gives inf or NaN (as numpy), never an exception
    opts = dict(nogil=True, error_model="numpy")
    try:
        return numba.njit(signature, cache=True, **opts)(fn)
    except Exception as exc:
        if not isinstance(exc, RuntimeError):   # RuntimeError: no cache directory (said in the README)
            warnings.warn(f"numba's cache for {fn.__module__}.{fn.__name__} is unusable ({type(exc).__name__}: "
                          f"{exc}); compiled without it", RuntimeWarning, stacklevel=2)
        return numba.njit(signature, **opts)(fn)
