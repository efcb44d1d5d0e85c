"""Simulated hardware behind the device contract; importing it registers the "sim" drivers."""
from . import operator, servo  # noqa: F401  (register "sim" masters and slaves)
