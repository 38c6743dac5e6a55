"""Reference augmentation (Appendix A, eq. (A1); SPEC section 2).

From a path ``S(theta)`` and the timing law ``theta = v_t t`` (+ offset), the reference
state ``x_r = [x_r, y_r, z_r, psi_r, u_r, v_r, w_r, r_r]`` is

    psi_r = atan2(y_r', x_r'),  u_r = sqrt(x_r'^2 + y_r'^2),  v_r = 0,  w_r = z_r',
    r_r   = (x_r' y_r'' - x_r'' y_r') / (x_r'^2 + y_r'^2)

(primes: time derivatives). ``psi_r`` is unwrapped (continuous); where the horizontal
speed is below ``speed_eps_m_s`` it holds its last value and ``r_r = r_r' = 0``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from numpy.typing import NDArray

from .errors import ConfigError
from .paths import ReferencePath

Array = NDArray[np.float64]
TWO_PI = 2.0 * math.pi


def wrap_angle(a: Array | float) -> Array:
    """Wrap to (-pi, pi], rad."""
    w = np.mod(np.asarray(a, dtype=float) + math.pi, TWO_PI) - math.pi
    return np.where(w == -math.pi, math.pi, w)


@dataclass(frozen=True)
class ReferenceSamples:
    """Reference at a grid of times (all arrays have ``len(t_s)`` rows).

    Attributes:
        t_s: sample times, s.
        state: ``x_r`` (M, 8): position m (z up), yaw rad (unwrapped), body velocities m/s,
            yaw rate rad/s.
        eta_dot: ``[x_r', y_r', z_r', r_r]`` (M, 4), inertial m/s and rad/s.
        eta_ddot: ``[x_r'', y_r'', z_r'', r_r']`` (M, 4), m/s^2 and rad/s^2.
        vb_dot: time derivative of ``[u_r, v_r, w_r, r_r]`` (M, 4).
    """

    t_s: Array
    state: Array
    eta_dot: Array
    eta_ddot: Array
    vb_dot: Array


class Reference:
    """Time-parameterized reference of a path (eq. (A1)).

    Args:
        path: the geometric path.
        v_t: timing law slope, ``theta = v_t (t - t0_s)`` (path units per second, > 0).
        t0_s: time at which ``theta = 0``.
        speed_eps_m_s: horizontal speed under which the yaw reference is held.
    """

    def __init__(
        self, path: ReferencePath, v_t: float, t0_s: float = 0.0, speed_eps_m_s: float = 1e-3
    ):
        if not isinstance(path, ReferencePath):
            raise ConfigError(
                "path", path, "give an rti_nmpc.paths.ReferencePath (e.g. Circle.paper())"
            )
        if not (isinstance(v_t, (int, float)) and math.isfinite(v_t) and v_t > 0):
            raise ConfigError("v_t", v_t, "the timing law theta = v_t t needs a finite v_t > 0")
        if not math.isfinite(t0_s):
            raise ConfigError("t0_s", t0_s, "must be finite")
        if not (math.isfinite(speed_eps_m_s) and speed_eps_m_s > 0):
            raise ConfigError("speed_eps_m_s", speed_eps_m_s, "must be a finite number > 0")
        self.path = path
        self.v_t = float(v_t)
        self.t0_s = float(t0_s)
        self.speed_eps_m_s = float(speed_eps_m_s)

    def theta(self, t_s: npt.ArrayLike) -> Array:
        """Path parameter at time ``t_s``."""
        return self.v_t * (np.asarray(t_s, dtype=float) - self.t0_s)

    def sample(self, t_s: npt.ArrayLike, psi_hint: float | None = None) -> ReferenceSamples:
        """Reference at the (increasing) times ``t_s``.

        ``psi_hint``: yaw (rad) the first sample's ``psi_r`` is made continuous with (a
        2 pi multiple is added); it is also the held yaw if the first samples are at rest.
        """
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        d = self.path.derivatives(self.theta(t))
        vt = self.v_t
        p, pd, pdd, pddd = d[0], vt * d[1], vt**2 * d[2], vt**3 * d[3]
        xd, yd = pd[:, 0], pd[:, 1]
        xdd, ydd = pdd[:, 0], pdd[:, 1]
        s2 = xd * xd + yd * yd
        valid = s2 > self.speed_eps_m_s**2
        safe = np.where(valid, s2, 1.0)
        num = xd * ydd - xdd * yd
        num_dot = xd * pddd[:, 1] - pddd[:, 0] * yd
        s2_dot = 2.0 * (xd * xdd + yd * ydd)
        r_r = np.where(valid, num / safe, 0.0)
        r_r_dot = np.where(valid, (num_dot * safe - num * s2_dot) / (safe * safe), 0.0)
        u_r = np.sqrt(s2)
        u_r_dot = np.where(valid, 0.5 * s2_dot / np.sqrt(safe), 0.0)
        psi = self._yaw(xd, yd, valid, psi_hint)

        m = t.size
        state = np.zeros((m, 8))
        state[:, :3] = p
        state[:, 3] = psi
        state[:, 4] = u_r
        state[:, 6] = pd[:, 2]
        state[:, 7] = r_r
        eta_dot = np.column_stack([pd, r_r])
        eta_ddot = np.column_stack([pdd, r_r_dot])
        vb_dot = np.column_stack([u_r_dot, np.zeros(m), pdd[:, 2], r_r_dot])
        return ReferenceSamples(t, state, eta_dot, eta_ddot, vb_dot)

    @staticmethod
    def _yaw(xd: Array, yd: Array, valid: Array, psi_hint: float | None) -> Array:
        raw = np.arctan2(yd, xd)
        if not valid.all():
            idx = np.where(valid, np.arange(raw.size), -1)
            np.maximum.accumulate(idx, out=idx)
            if valid.any():
                lead = raw[np.argmax(valid)] if psi_hint is None else psi_hint
            else:
                lead = 0.0 if psi_hint is None else psi_hint
            raw = np.where(idx >= 0, raw[np.maximum(idx, 0)], lead)
        psi = np.unwrap(raw)
        if psi_hint is not None:
            psi = psi + TWO_PI * np.round((psi_hint - psi[0]) / TWO_PI)
        return psi
