"""Velocity estimation for the master's linear velocity (the eta_V term of Eq. (7)).

``VelocityKalman`` is a constant-velocity Kalman filter per axis, state ``[position, velocity]``,
white-noise (piecewise-constant) acceleration process model. The model is built with filterpy
and its predict/update is iterated offline until the gain converges; the hot path is then the
same filter with that steady-state gain, as a few in-place numpy operations vectorised over axes.

Defaults (haptic master at 1 kHz, positions in metres):

- ``meas_noise = 2e-5`` m: standard deviation of the measured Cartesian position (encoder and
  kinematics noise of tens of micrometres). ``R = meas_noise**2``.
- ``accel_noise = 10.0`` m/s^2: standard deviation of the white acceleration that drives the
  model, ``Q = Q_discrete_white_noise(2, dt, accel_noise**2)``. It sets the noise/lag trade-off
  (tracking index ``accel_noise * dt**2 / meas_noise = 0.5``): at 1 kHz the steady-state gain is
  about ``[0.63, 305 1/s]``, the velocity noise is about 0.25x that of a finite difference and the
  estimate behaves like the true velocity delayed by about 1.6 ms (a ramp is tracked with no
  steady-state error). 50 m/s^2 would give only about 0.8x the finite-difference noise (0.5 ms);
  5 m/s^2 about 0.15x (2.4 ms).
"""
from __future__ import annotations

import math

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter


def finite_difference(z_prev: np.ndarray, z: np.ndarray, dt: float) -> np.ndarray:
    """Backward difference ``(z - z_prev) / dt`` (the baseline the filter is compared with)."""
    return (np.asarray(z, dtype=float) - np.asarray(z_prev, dtype=float)) / dt


def build_filterpy_model(dt: float, accel_noise: float, meas_noise: float) -> KalmanFilter:
    """One axis of the model as a filterpy ``KalmanFilter`` (state ``[p, v]``, measurement ``p``)."""
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.F = np.array([[1.0, dt], [0.0, 1.0]])
    kf.H = np.array([[1.0, 0.0]])
    kf.Q = Q_discrete_white_noise(dim=2, dt=dt, var=accel_noise ** 2)
    kf.R = np.array([[meas_noise ** 2]])
    return kf


def steady_state_gain(dt: float, accel_noise: float, meas_noise: float,
                      rtol: float = 1e-13, max_iter: int = 200_000) -> tuple[np.ndarray, np.ndarray]:
    """Iterate the filterpy model until its gain converges; return ``(K (2,), P_posterior (2, 2))``."""
    kf = build_filterpy_model(dt, accel_noise, meas_noise)
    kf.P = np.diag([meas_noise ** 2, 1.0])
    k_prev = np.full(2, np.inf)
    for _ in range(max_iter):
        kf.predict()
        kf.update(0.0)  # the gain and covariance do not depend on the data
        k = kf.K[:, 0].copy()
        if np.all(np.abs(k - k_prev) <= rtol * np.abs(k)):
            return k, kf.P.copy()
        k_prev = k
    raise RuntimeError("Kalman gain did not converge")


class VelocityKalman:
    """Steady-state constant-velocity Kalman filter, one independent filter per axis.

    ``update(z)`` runs predict + correct for all axes and returns the velocity estimate. The
    returned array (and ``position`` / ``velocity``) are read-only views of the filter's state:
    they are overwritten by the next call, copy them to keep a value.

    A measurement with any non-finite entry is treated as missing: only the prediction is run,
    ``last_valid`` becomes False and ``n_invalid`` counts consecutive missing samples. The first
    finite measurement of a filter that was never reset initialises it (``reset(z)``). A
    measurement of the wrong shape raises ``ValueError``.

    The hot path computes in plain floats (a few axes: numpy's per-call cost is larger than the
    arithmetic) with the same operations, in the same order, as the vectorised form
    ``p += dt v; r = z - p; p += kp r; v += kv r`` (tests/test_filters.py holds that form).
    """

    def __init__(self, n_axes: int, dt: float, accel_noise: float = 10.0, meas_noise: float = 2e-5):
        if n_axes < 1:
            raise ValueError("n_axes must be >= 1")
        for name, val in (("dt", dt), ("accel_noise", accel_noise), ("meas_noise", meas_noise)):
            if not (math.isfinite(val) and val > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {val}")
        self.n_axes = int(n_axes)
        self.dt = float(dt)
        self.accel_noise = float(accel_noise)
        self.meas_noise = float(meas_noise)
        k, p = steady_state_gain(self.dt, self.accel_noise, self.meas_noise)
        self._k = k
        self._P = p
        self._kp = float(k[0])
        self._kv = float(k[1])
        self._shape = (self.n_axes,)
        self._pf = [0.0] * self.n_axes     # the state in floats (what update computes on)
        self._vf = [0.0] * self.n_axes
        self._p = np.zeros(self.n_axes)    # the same state as arrays (what the views show)
        self._v = np.zeros(self.n_axes)
        self._p_ro = self._p.view()
        self._p_ro.flags.writeable = False
        self._v_ro = self._v.view()
        self._v_ro.flags.writeable = False
        self.initialized = False
        self.last_valid = False
        self.n_invalid = 0

    @property
    def gain(self) -> np.ndarray:
        """Steady-state Kalman gain ``[k_position, k_velocity (1/s)]``, the same for every axis."""
        return self._k.copy()

    @property
    def covariance(self) -> np.ndarray:
        """Steady-state posterior covariance of one axis ``[[p p, p v], [v p, v v]]``."""
        return self._P.copy()

    @property
    def position(self) -> np.ndarray:
        """Filtered position (read-only view, m)."""
        return self._p_ro

    @property
    def velocity(self) -> np.ndarray:
        """Filtered velocity (read-only view, m/s)."""
        return self._v_ro

    @property
    def velocity_floats(self) -> list[float]:
        """The filtered velocity as plain floats (m/s; a new list, for float callers)."""
        return self._vf.copy()

    def reset(self, z: np.ndarray, velocity: np.ndarray | None = None) -> None:
        """Initialise at position ``z`` with zero (or the given) velocity."""
        z = np.asarray(z, dtype=float)
        v = np.zeros(self.n_axes) if velocity is None else np.asarray(velocity, dtype=float)
        if z.shape != (self.n_axes,) or v.shape != (self.n_axes,):
            raise ValueError(f"expected shape ({self.n_axes},)")
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(v))):
            raise ValueError("reset needs a finite position and velocity")
        self._p[:] = z
        self._v[:] = v
        self._pf = self._p.tolist()
        self._vf = self._v.tolist()
        self.initialized = True
        self.last_valid = True
        self.n_invalid = 0

    def update(self, z: np.ndarray) -> np.ndarray:
        """Predict, then correct with the measured position ``z`` (n_axes,); return the velocity."""
        if type(z) is not np.ndarray:
            z = np.asarray(z, dtype=float)
        if not self.initialized:
            if z.shape == self._shape and np.all(np.isfinite(z)):
                self.reset(z)
            else:
                self.last_valid = False
                self.n_invalid += 1
            return self._v_ro
        if z.shape != self._shape:
            raise ValueError(f"measurement of shape {z.shape}, expected {self._shape}")
        dt = self.dt
        p = [pi + vi * dt for pi, vi in zip(self._pf, self._vf)]    # predict: p = p + dt v, v = v
        r = [zi - pi for zi, pi in zip(z.tolist(), p)]              # innovation
        s = 0.0
        for ri in r:
            s += ri * ri
        if math.isfinite(s):                       # False if any entry of z is nan or inf
            kp, kv = self._kp, self._kv
            self._pf = p = [pi + ri * kp for pi, ri in zip(p, r)]
            self._vf = v = [vi + ri * kv for vi, ri in zip(self._vf, r)]
            self._v[:] = v
            self.last_valid = True
            self.n_invalid = 0
        else:
            self._pf = p
            self.last_valid = False
            self.n_invalid += 1
        self._p[:] = p
        return self._v_ro
