"""Obstacle-avoidance cost (SPEC section 4, [chosen] form).

For each obstacle centre ``p_o`` (horizontal plane) and horizontal position ``p``:

    logistic:     J = lambda / (1 + exp(k (d - r_s)))       d = |p - p_o|
    exponential:  J = lambda exp(-k (d - r_s))

with the paper's numbers ``lambda = 2000``, ``k = 5``, ``r_s = 0.25`` m as defaults.
The QP uses the gradient and a convexified (positive semidefinite) Hessian: the
radial and tangential curvatures ``J''(d)`` and ``J'(d)/d`` are clipped at zero.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from .errors import ConfigError

Array = NDArray[np.float64]
ObstacleForm = Literal["logistic", "exponential"]


@dataclass(frozen=True)
class Obstacle:
    """A vertical cylinder: centre ``(north/x, y)`` in m and safety radius ``radius_m`` (r_s)."""

    center_m: tuple[float, float]
    radius_m: float = 0.25

    def __post_init__(self) -> None:
        try:
            c = tuple(float(v) for v in self.center_m)
        except (TypeError, ValueError):
            raise ConfigError("obstacle.center_m", self.center_m, "give [x, y] in metres") from None
        if len(c) != 2 or not all(math.isfinite(v) for v in c):
            raise ConfigError("obstacle.center_m", self.center_m, "give two finite numbers [x, y]")
        r = float(self.radius_m)
        if not math.isfinite(r) or r <= 0.0:
            raise ConfigError("obstacle.radius_m", self.radius_m, "the safety radius must be > 0 m")
        object.__setattr__(self, "center_m", (c[0], c[1]))
        object.__setattr__(self, "radius_m", r)


@dataclass(frozen=True)
class ObstacleCost:
    """Sum over obstacles of the chosen barrier; vectorized over points."""

    obstacles: tuple[Obstacle, ...]
    weight: float = 2000.0
    steepness_per_m: float = 5.0
    form: ObstacleForm = "logistic"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.weight) and self.weight >= 0):
            raise ConfigError("obstacle_weight", self.weight, "must be a finite number >= 0")
        if not (math.isfinite(self.steepness_per_m) and self.steepness_per_m > 0):
            raise ConfigError("obstacle_steepness_per_m", self.steepness_per_m, "must be > 0")
        if self.form not in ("logistic", "exponential"):
            raise ConfigError("obstacle_form", self.form, "use 'logistic' or 'exponential'")

    def _radial(self, d: Array, r_s: float) -> tuple[Array, Array, Array]:
        """J(d), J'(d), J''(d)."""
        lam, k = self.weight, self.steepness_per_m
        if self.form == "logistic":
            arg = np.clip(k * (d - r_s), -60.0, 60.0)
            e = np.exp(arg)
            sig = 1.0 / (1.0 + e)  # J / lam
            j = lam * sig
            dj = -lam * k * sig * (1.0 - sig)
            ddj = lam * k * k * sig * (1.0 - sig) * (1.0 - 2.0 * sig)
            return j, dj, ddj
        e = lam * np.exp(np.clip(-k * (d - r_s), -60.0, 60.0))
        return e, -k * e, k * k * e

    def evaluate(self, p_xy: Array) -> tuple[Array, Array, Array]:
        """Value (M,), gradient (M, 2) and PSD Hessian (M, 2, 2) at the points ``p_xy`` (M, 2)."""
        m = p_xy.shape[0]
        val = np.zeros(m)
        grad = np.zeros((m, 2))
        hess = np.zeros((m, 2, 2))
        for ob in self.obstacles:
            diff = p_xy - np.asarray(ob.center_m)
            d = np.sqrt(np.einsum("ij,ij->i", diff, diff))
            d_safe = np.maximum(d, 1e-9)
            n = diff / d_safe[:, None]
            j, dj, ddj = self._radial(d, ob.radius_m)
            val += j
            grad += dj[:, None] * n
            nn = n[:, :, None] * n[:, None, :]
            tang = np.maximum(dj / d_safe, 0.0)  # J'/d < 0 for a barrier: clipped to 0
            hess += np.maximum(ddj, 0.0)[:, None, None] * nn + tang[:, None, None] * (
                np.eye(2) - nn
            )
        return val, grad, hess

    def exact_hessian(self, p_xy: Array) -> Array:
        """Unclipped Hessian (M, 2, 2) (for tests)."""
        hess = np.zeros((p_xy.shape[0], 2, 2))
        for ob in self.obstacles:
            diff = p_xy - np.asarray(ob.center_m)
            d = np.maximum(np.linalg.norm(diff, axis=1), 1e-9)
            n = diff / d[:, None]
            _, dj, ddj = self._radial(d, ob.radius_m)
            nn = n[:, :, None] * n[:, None, :]
            hess += ddj[:, None, None] * nn + (dj / d)[:, None, None] * (np.eye(2) - nn)
        return hess

    def clearance(self, p_xy: Array) -> Array:
        """Signed distance to the nearest collision region ``d - r_s`` (M,), m."""
        out = np.full(p_xy.shape[0], np.inf)
        for ob in self.obstacles:
            d = np.linalg.norm(p_xy - np.asarray(ob.center_m), axis=1) - ob.radius_m
            out = np.minimum(out, d)
        return out


def obstacles_from_list(items: Sequence[Obstacle | dict[str, object]]) -> tuple[Obstacle, ...]:
    """Normalize a list of :class:`Obstacle` or ``{center_m, radius_m}`` tables."""
    out: list[Obstacle] = []
    for it in items:
        out.append(it if isinstance(it, Obstacle) else Obstacle(**it))  # type: ignore[arg-type]
    return tuple(out)
