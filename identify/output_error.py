"""The output-error problem of one axis: the cost of a (tau, delay) with K and the initial
velocities eliminated in closed form (variable projection), and the tau search.

The model and the method: the :mod:`identify.fit` module docstring (SPEC section 1). Pure
numpy/scipy.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def segments_of(mask: NDArray[np.bool_], min_len: int) -> list[tuple[int, int]]:
    """Inclusive index ranges ``(s, e)`` of the runs of True in ``mask``, ``min_len`` or longer."""
    m = np.asarray(mask, dtype=bool)
    if m.size == 0:
        return []
    d = np.diff(np.concatenate(([0], m.astype(np.int8), [0])))
    starts = np.flatnonzero(d == 1)
    ends = np.flatnonzero(d == -1) - 1
    return [(int(s), int(e)) for s, e in zip(starts, ends, strict=True) if e - s + 1 >= min_len]


class OutputErrorProblem:
    """Output-error cost of one axis for given (tau, delay), K and initial states eliminated."""

    def __init__(
        self, u: Array, y: Array, segs: list[tuple[int, int]], dt: float, m_max: int
    ) -> None:
        self.u, self.y, self.segs, self.dt = u, y, segs, dt
        self.n_grid = y.size
        # Every candidate delay is scored on the same samples: from m_max + 1 samples into a
        # segment (where the delayed command is known for any delay up to m_max samples) to
        # one past its end. Otherwise the window would shift with the delay and the cost would
        # jump at every whole sample.
        self.m_max = int(m_max)
        self.evaluations = 0
        # per segment: scored window [s0, j_end], its measurement mask and masked values
        self._windows: list[tuple[int, int, NDArray[np.bool_], Array, bool]] = []
        for s, e in segs:
            s0 = s + self.m_max + 1
            j_end = min(e + 1, self.n_grid - 1)
            if j_end - s0 < 3:
                continue
            ys = y[s0 : j_end + 1]
            mk = np.isfinite(ys)
            self._windows.append((s0, j_end, mk, ys[mk], bool(mk.all())))

    def _coefficients(self, tau: float, delay: float) -> tuple[int, float, float, float]:
        dt = self.dt
        q = delay / dt
        m = math.floor(q + 1e-9)
        if m > self.m_max:
            raise ValueError(f"delay {delay:g} s is beyond the prepared window")
        f = max(0.0, q - m)
        a = math.exp(-dt / tau)
        a1 = math.exp(-(1.0 - f) * dt / tau)
        return m, a, 1.0 - a1, a1 - a

    def _response(self, s0: int, j_end: int, m: int, a: float, c1: float, c2: float) -> Array:
        """Unit-gain response on [s0, j_end] from a zero state at s0:
        v[j+1] = a v[j] + c1 u[j-m] + c2 u[j-m-1]."""
        w = c1 * self.u[s0 - m : j_end - m]
        if c2 != 0.0:
            w = w + c2 * self.u[s0 - m - 1 : j_end - m - 1]
        x = np.empty(j_end - s0 + 1)
        x[0] = 0.0
        from scipy.signal import lfilter  # lazy: `rti-nmpc --help` stays fast

        x[1:] = lfilter([1.0], [1.0, -a], w)
        return x

    @staticmethod
    def _basis(a: float, n: int) -> Array:
        b = np.empty(n)
        b[0] = 1.0
        b[1:] = np.cumprod(np.full(n - 1, a))
        return b

    def _pieces(
        self, tau: float, delay: float
    ) -> list[tuple[int, Array, Array, Array, NDArray[np.bool_]]]:
        """Per segment: (first index, unit-gain response x, initial-state basis b, y, mask)."""
        m, a, c1, c2 = self._coefficients(tau, delay)
        out = []
        for s0, j_end, mk, _, _ in self._windows:
            x = self._response(s0, j_end, m, a, c1, c2)
            out.append((s0, x, self._basis(a, x.size), self.y[s0 : j_end + 1], mk))
        return out

    def solve(self, tau: float, delay: float) -> tuple[float, float, int]:
        """(SSE, K, n) at (tau, delay) with K and the initial velocities at their optimum."""
        self.evaluations += 1
        m, a, c1, c2 = self._coefficients(tau, delay)
        sxx = sxy = syy = 0.0
        n = 0
        for s0, j_end, mk, ym, full in self._windows:
            if ym.size < 3:
                continue
            x = self._response(s0, j_end, m, a, c1, c2)
            b = self._basis(a, x.size)
            if not full:
                x, b = x[mk], b[mk]
            bb = float(b @ b)
            xb, yb = float(x @ b), float(ym @ b)
            sxx += float(x @ x) - xb * xb / bb
            sxy += float(x @ ym) - xb * yb / bb
            syy += float(ym @ ym) - yb * yb / bb
            n += ym.size
        if n == 0 or sxx <= 1e-300:
            return math.inf, math.nan, n
        k = sxy / sxx
        return max(0.0, syy - k * sxy), k, n

    def mse(self, tau: float, delay: float) -> float:
        """Mean squared output error at (tau s, delay s); inf without samples."""
        sse, _, n = self.solve(tau, delay)
        return sse / n if n else math.inf

    def simulate(self, k: float, tau: float, delay: float) -> tuple[Array, Array]:
        """(simulated response on the grid (NaN where not modelled), initial velocities)."""
        sim = np.full(self.n_grid, np.nan)
        v0s = []
        for s0, x, b, ys, mk in self._pieces(tau, delay):
            bm = b[mk]
            bb = float(bm @ bm)
            v0 = float((ys[mk] - k * x[mk]) @ bm) / bb if bb > 0 else 0.0
            v0s.append(v0)
            sim[s0 : s0 + x.size] = k * x + v0 * b
        return sim, np.asarray(v0s)

    def jacobian_sd(
        self,
        k: float,
        tau: float,
        delay: float,
        sse: float,
        with_delay: bool,
        inflation: float = 1.0,
    ) -> tuple[float, float, float]:
        """Standard deviations of (K, tau, delay) from the Gauss-Newton covariance.

        The initial velocities are nuisance parameters (columns of their own); the delay is a
        parameter only when it was searched (``with_delay``; else its sd is NaN). ``inflation``
        multiplies the result (correlated residuals, see :func:`identify.fit.ar1_inflation`)."""
        v0 = {s0: (x, b, mk) for s0, x, b, _, mk in self._pieces(tau, delay)}
        h_t = tau * 1e-4
        h_d = max(1e-5, self.dt * 1e-3)
        variants = [(tau + h_t, delay), (tau - h_t, delay)]
        if with_delay:
            variants += [(tau, delay + h_d), (tau, max(0.0, delay - h_d))]

        def response(tau_: float, d_: float) -> Array:
            out = np.full(self.n_grid, np.nan)
            for s0, x, _b, _, _ in self._pieces(tau_, d_):
                out[s0 : s0 + x.size] = x
            return out

        base = response(tau, delay)
        sims = [response(*v) for v in variants]
        mask = np.isfinite(self.y) & np.isfinite(base)
        for s_ in sims:
            mask &= np.isfinite(s_)
        # initial-state columns: a^(j - s0) on each segment
        blocks = []
        for s0, (x, b, _) in v0.items():
            col = np.zeros(self.n_grid)
            col[s0 : s0 + x.size] = b
            blocks.append(col[mask])
        rows = int(mask.sum())
        cols = [base[mask], k * (sims[0][mask] - sims[1][mask]) / (2 * h_t)]
        if with_delay:
            dd = delay + h_d - max(0.0, delay - h_d)
            cols.append(k * (sims[2][mask] - sims[3][mask]) / dd)
        jac = np.column_stack(cols + blocks)
        p = jac.shape[1]
        if rows <= p:
            return math.nan, math.nan, math.nan
        sigma2 = sse / (rows - p)
        try:
            cov = sigma2 * np.linalg.inv(jac.T @ jac)
        except np.linalg.LinAlgError:
            return math.nan, math.nan, math.nan
        d = np.diag(cov)
        sd = [float(math.sqrt(v)) * inflation if v >= 0 else math.nan for v in d[:3]]
        return sd[0], sd[1], (sd[2] if with_delay else math.nan)


def best_tau(
    prob: OutputErrorProblem, delay: float, lo: float, hi: float, grid: int, xatol: float = 1e-6
) -> tuple[float, float]:
    """(tau, mse) minimizing the output error at ``delay`` over ``[lo, hi]`` (log scale):
    a ``grid``-point scan (none if < 3), then bounded Brent to ``xatol`` in log tau."""
    llo, lhi = math.log(lo), math.log(hi)
    if grid >= 3:
        pts = np.linspace(llo, lhi, grid)
        vals = np.array([prob.mse(math.exp(p), delay) for p in pts])
        i = int(np.argmin(vals))
        a_, b_ = pts[max(0, i - 1)], pts[min(grid - 1, i + 1)]
    else:
        a_, b_ = llo, lhi
    if not b_ > a_:
        return math.exp(a_), prob.mse(math.exp(a_), delay)
    from scipy.optimize import minimize_scalar  # lazy: `rti-nmpc --help` stays fast

    res = minimize_scalar(
        lambda p: prob.mse(math.exp(p), delay),
        bounds=(a_, b_),
        method="bounded",
        options={"xatol": xatol},
    )
    return float(math.exp(res.x)), float(res.fun)


__all__ = ["OutputErrorProblem", "best_tau", "segments_of"]
