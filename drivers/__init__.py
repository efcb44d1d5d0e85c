"""Device drivers behind one contract (``drivers.base``). Importing the package registers the
built-in drivers, so ``drivers.create(kind, name, ...)`` finds them by name."""
from . import mock  # noqa: F401  (registers "mock")
from .base import create, register  # noqa: F401
