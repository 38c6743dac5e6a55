"""First-order fit per body axis (SPEC section 1) on uniformly sampled data. Pure numpy/scipy.

Model of one axis (u forward, v left, w up in m/s; r yaw rate CCW in rad/s)::

    v_dot(t) = (-v(t) + K u(t - D)) / tau

with ``u`` the normalized command (physical setpoint / ``input_scale``), ``K`` the gain,
``tau`` the time constant and ``D >= 0`` a pure delay. The data are on a uniform grid
``t_k = t_0 + k dt``: ``command[k]`` is the setpoint in force over ``[t_k, t_k + dt)`` (zero-order
hold), ``measured[k]`` the velocity at ``t_k``. Writing ``D = (m + f) dt`` (integer ``m``,
``0 <= f < 1``), the model is discretized *exactly*::

    v[k+1] = a v[k] + K (1 - a1) u[k-m] + K (a1 - a) u[k-m-1],
    a = exp(-dt / tau),  a1 = exp(-(1 - f) dt / tau)

so delays between grid points are fitted too (not rounded to a sample).

**Output-error least squares.** The parameters minimize the sum of squared differences
between the measured velocity and the model's *simulated* response to the recorded command
(one free initial velocity per contiguous segment of data). Unlike the one-step
(equation-error, ARX) regression ``v[k+1] ~ a v[k] + b u[k]``, this is not biased by
measurement noise on ``v`` (noise on the regressor ``v[k]`` would pull ``a`` towards 0, i.e.
``tau`` down). For fixed ``(tau, D)`` the simulated output is linear in ``K`` and the initial
velocities, which are eliminated in closed form (variable projection); ``tau`` is searched on a
log grid then refined (bounded Brent), the delay over every grid step in ``[0, max_delay]`` then
refined between steps, and the best (least squared error) wins. Parameter standard deviations
come from the Gauss-Newton covariance at the optimum, scaled up for the residuals' lag-1
autocorrelation (AR(1) factor): indicative, not a guarantee (model error is not noise).

Refusals (:attr:`AxisFit.ok` False, :attr:`AxisFit.reason` says why): no usable samples, too
few samples or too short a span, a command or a response that barely varies (too little
excitation), a time constant at the search bound, a gain that is not positive, a delay at the
upper end of its search, structured residuals (the measured response lags or leads the fitted
one by more than ``max_shift_s``, see :func:`residual_shift`), or an R^2 below ``min_r2``
(0.8).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from identify.output_error import OutputErrorProblem, best_tau, segments_of
from rti_nmpc.errors import RtiNmpcError

Array = NDArray[np.float64]

AXES = ("u", "v", "w", "r")
UNITS = ("m/s", "m/s", "m/s", "rad/s")


class IdentifyError(RtiNmpcError, ValueError):
    """The data cannot be used for identification (the message says why and what to do)."""


@dataclass(frozen=True)
class FitSettings:
    """Search ranges and acceptance thresholds of :func:`fit_axis`.

    Attributes:
        delay_s: fixed pure delay, s; None searches ``[0, max_delay_s]``.
        max_delay_s: upper end of the delay search, s.
        tau_min_s, tau_max_s: time-constant search range, s (the lower end is raised to
            ``dt / 5``: a lag much faster than the sample period cannot be identified).
        min_samples: fewest usable samples per axis.
        min_span_s: shortest usable time per axis, s.
        min_segment_s: contiguous stretches shorter than this are not used, s.
        min_command_std: least standard deviation of the *physical* command, m/s or rad/s.
        min_response_std: least standard deviation of the measured response, m/s or rad/s.
        min_r2: least coefficient of determination of the fit (0.8: below it the model
            explains too little of the response for its numbers to be trusted).
        max_shift_s: largest time shift between the measured and the fitted response that
            the residuals may carry (see :func:`residual_shift`), s (default 0.02; None:
            no limit). A larger one means structured residuals (the response visibly lags
            or leads the fit), which a delay inside the search range cannot leave: refused.
    """

    delay_s: float | None = None
    max_delay_s: float = 1.0
    tau_min_s: float = 0.02
    tau_max_s: float = 20.0
    min_samples: int = 50
    min_span_s: float = 3.0
    min_segment_s: float = 1.0
    min_command_std: float = 0.05
    min_response_std: float = 0.02
    min_r2: float = 0.8
    max_shift_s: float | None = 0.02

    def __post_init__(self) -> None:
        if self.delay_s is not None and not (math.isfinite(self.delay_s) and self.delay_s >= 0):
            raise ValueError(f"delay {self.delay_s!r}: give a number of seconds >= 0")
        if not (math.isfinite(self.max_delay_s) and self.max_delay_s >= 0):
            raise ValueError(f"max delay {self.max_delay_s!r}: give a number of seconds >= 0")
        if not (0 < self.tau_min_s < self.tau_max_s):
            raise ValueError("tau search range: need 0 < tau_min_s < tau_max_s")


@dataclass(frozen=True)
class UniformData:
    """A flight on a uniform time grid, in the controller's body frame (FLU, yaw rate CCW).

    Attributes:
        t: grid times, s (vehicle clock), shape (N,).
        dt: grid period, s.
        command: physical setpoint per axis (u, v, w in m/s, r in rad/s) in force over
            ``[t_k, t_k + dt)``; NaN where unknown (no setpoint, not obeyed, mode).
        measured: measured body velocity / yaw rate at ``t_k``; NaN where missing.
        source: where the data came from (one line).
        notes: things the reader noticed (skipped messages, assumptions).
        info: details for the report (JSON-able).
    """

    t: Array
    dt: float
    command: Array
    measured: Array
    source: str = ""
    notes: tuple[str, ...] = ()
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = np.asarray(self.t).shape[0]
        if np.asarray(self.command).shape != (n, 4) or np.asarray(self.measured).shape != (n, 4):
            raise ValueError("UniformData: command and measured must be (N, 4) like t (N,)")
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"UniformData: dt {self.dt!r} must be > 0")


@dataclass(frozen=True)
class AxisFit:
    """Result for one axis; the numbers are NaN when the axis could not be fitted at all."""

    axis: str
    ok: bool
    reason: str
    gain: float = math.nan
    tau_s: float = math.nan
    delay_s: float = math.nan
    gain_sd: float = math.nan
    tau_sd: float = math.nan
    delay_sd: float = math.nan
    residual_rho: float = math.nan
    residual_shift_s: float = math.nan  # + : the response lags the fit (residual_shift)
    shift_share: float = math.nan  # share of the residual's energy that shift explains
    r2: float = math.nan
    rms: float = math.nan
    samples: int = 0
    span_s: float = 0.0
    t_first_s: float = math.nan
    t_last_s: float = math.nan
    segments: int = 0
    command_std: float = math.nan
    response_std: float = math.nan
    input_scale: float = 1.0
    notes: tuple[str, ...] = ()
    simulated: Array | None = field(default=None, repr=False, compare=False)

    @property
    def unit(self) -> str:
        return UNITS[AXES.index(self.axis)]

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary (NaN -> None)."""

        def num(x: float) -> float | None:
            return float(x) if math.isfinite(x) else None

        return {
            "axis": self.axis,
            "ok": self.ok,
            "reason": self.reason,
            "gain": num(self.gain),
            "gain_sd": num(self.gain_sd),
            "tau_s": num(self.tau_s),
            "tau_sd": num(self.tau_sd),
            "delay_s": num(self.delay_s),
            "delay_sd": num(self.delay_sd),
            "r2": num(self.r2),
            "residual_lag1_autocorrelation": num(self.residual_rho),
            "residual_shift_s": num(self.residual_shift_s),
            "residual_shift_share": num(self.shift_share),
            "rms": num(self.rms),
            "rms_unit": self.unit,
            "samples": self.samples,
            "span_s": self.span_s,
            "t_first_s": num(self.t_first_s),
            "t_last_s": num(self.t_last_s),
            "segments": self.segments,
            "command_std": num(self.command_std),
            "response_std": num(self.response_std),
            "input_scale": self.input_scale,
            "notes": list(self.notes),
        }


def ar1_inflation(residual: Array) -> tuple[float, float]:
    """(lag-1 autocorrelation rho, sd inflation sqrt((1 + rho) / (1 - rho))) of residuals.

    Correlated residuals carry less information than white ones: the Gauss-Newton sd assumes
    white residuals, so it is scaled by the AR(1) variance factor (1 when rho <= 0, at most 10).
    """
    r = np.asarray(residual, dtype=float)
    a, b = r[:-1], r[1:]
    ok = np.isfinite(a) & np.isfinite(b)
    den = float(np.sum(a[ok] ** 2))
    if den <= 0 or ok.sum() < 10:
        return math.nan, 1.0
    rho = float(np.sum(a[ok] * b[ok])) / den
    if rho <= 0:
        return rho, 1.0
    return rho, min(10.0, math.sqrt((1.0 + rho) / max(1e-6, 1.0 - rho)))


def residual_shift(measured: Array, simulated: Array, dt: float) -> tuple[float, float]:
    """(shift s, share) of the residual that is a time shift of the fitted response.

    ``measured(t) ~ simulated(t - s)`` to first order gives the residual
    ``r = measured - simulated ~ -s d(simulated)/dt``; ``s`` is its least-squares value
    (positive: the measured response *lags* the fit) and ``share`` the fraction of the
    residual's energy it explains (0..1). At a delay found inside the search range the fit
    has already taken out any such shift (the cost's slope in the delay is zero there), so
    a shift of more than a sample or so means the search ended at a bound or in a wrong local
    minimum, or the command's and the response's clocks disagree: structured residuals."""
    sim = np.asarray(simulated, dtype=float)
    y = np.asarray(measured, dtype=float)
    if sim.size < 3:
        return math.nan, math.nan
    ds = np.full(sim.size, np.nan)
    ds[1:-1] = (sim[2:] - sim[:-2]) / (2.0 * dt)
    r = y - sim
    ok = np.isfinite(ds) & np.isfinite(r)
    if ok.sum() < 10:
        return math.nan, math.nan
    rd, dd, rr = float(r[ok] @ ds[ok]), float(ds[ok] @ ds[ok]), float(r[ok] @ r[ok])
    if dd <= 0 or rr <= 0:
        return 0.0, 0.0
    return -rd / dd, rd * rd / (dd * rr)


def _usable_segments(
    u_phys: Array, dt: float, cfg: FitSettings, m_max: int
) -> list[tuple[int, int]] | str:
    """The stretches of known commands long enough to score (``min_segment_s`` plus the longest
    delay searched), or why there is none."""
    min_len = max(5, math.ceil(cfg.min_segment_s / dt - 1e-9))
    # a stretch of known commands is scored from m_max + 1 samples in to one past its end
    segs = segments_of(np.isfinite(u_phys), min_len + m_max)
    if segs:
        return segs
    n_known = int(np.isfinite(u_phys).sum())
    why = (
        "no sample with a known command"
        if n_known == 0
        else f"the known commands ({n_known} samples) come in stretches shorter than "
        f"{(min_len + m_max) * dt:.3g} s ({cfg.min_segment_s:g} s plus the longest delay "
        "searched)"
    )
    return f"no usable data: {why}"


def _data_summary(
    tt: Array, u_phys: Array, y: Array, segs: list[tuple[int, int]], m_max: int, dt: float
) -> dict[str, Any]:
    """The scored samples' count, span (s), segments, command and response spread (std) and
    first/last times (s), as :class:`AxisFit` fields."""
    used = np.zeros(u_phys.size, dtype=bool)
    for s, e in segs:
        used[s + m_max + 1 : e + 2] = True
    used &= np.isfinite(y)
    n_used = int(used.sum())
    u_at = np.concatenate([u_phys[s : e + 1] for s, e in segs])
    return {
        "samples": n_used,
        "span_s": n_used * dt,
        "segments": len(segs),
        "command_std": float(np.std(u_at)),
        "response_std": float(np.std(y[used])) if n_used else math.nan,
        "t_first_s": float(tt[used][0]) if n_used else math.nan,
        "t_last_s": float(tt[used][-1]) if n_used else math.nan,
    }


def _data_refusal(axis: str, s: dict[str, Any], cfg: FitSettings) -> str | None:
    """Why the data summary ``s`` cannot be fitted (too few samples, too little excitation),
    or None."""
    unit = UNITS[AXES.index(axis)]
    n_used, span = s["samples"], s["span_s"]
    cmd_std, resp_std = s["command_std"], s["response_std"]
    if n_used < cfg.min_samples or span < cfg.min_span_s:
        return (
            f"too few samples: {n_used} ({span:.1f} s) with a known command and a "
            f"measurement; need at least {cfg.min_samples} and {cfg.min_span_s:g} s"
        )
    if not cmd_std >= cfg.min_command_std:
        return (
            f"too little excitation: the {axis} command barely varies (std "
            f"{cmd_std:.3g} {unit} < {cfg.min_command_std:g}); fly steps or a doublet on {axis}"
        )
    if not resp_std >= cfg.min_response_std:
        return (
            f"too little excitation: the measured {axis} barely varies (std "
            f"{resp_std:.3g} {unit} < {cfg.min_response_std:g}) although the command does; "
            "was the vehicle obeying the setpoints (mode, armed, airborne)?"
        )
    return None


def _search_delay(
    prob: OutputErrorProblem, dt: float, m_max: int, tau_lo: float, tau_hi: float
) -> tuple[float, float]:
    """(delay s, tau s) of least output error: every ``stride`` grid steps (at most ~25
    delays), then refined between the best one's neighbours, tau polished at the end."""
    stride = max(1, math.ceil(m_max / 25))
    coarse = []  # (delay, tau, mse)
    for m in [*range(0, m_max + 1, stride), *([m_max] if m_max % stride else [])]:
        tau_m, f = best_tau(prob, m * dt, tau_lo, tau_hi, 13, 1e-3)
        coarse.append((m * dt, tau_m, f))
    ib = min(range(len(coarse)), key=lambda j: coarse[j][2])
    best = (coarse[ib][2], coarse[ib][0], coarse[ib][1])
    _, d0, tau0 = best
    d_lo, d_hi = max(0.0, d0 - stride * dt), min(m_max * dt, d0 + stride * dt)
    if d_hi > d_lo:
        # tau trades off against the delay: bracket it by the neighbours' best taus
        near = [coarse[j][1] for j in (ib - 1, ib, ib + 1) if 0 <= j < len(coarse)]
        t_lo, t_hi = max(tau_lo, min(near) / 1.5), min(tau_hi, max(near) * 1.5)
        from scipy.optimize import minimize_scalar  # lazy: `rti-nmpc --help` stays fast

        res = minimize_scalar(
            lambda d: best_tau(prob, d, t_lo, t_hi, 0, 1e-4)[1],
            bounds=(d_lo, d_hi),
            method="bounded",
            options={"xatol": 1e-4 * max(dt, 1e-3)},
        )
        d1 = float(res.x)
        tau1, f1 = best_tau(prob, d1, t_lo, t_hi, 0, 1e-4)
        delay, tau = (d1, tau1) if f1 <= best[0] else (d0, tau0)
    else:
        delay, tau = d0, tau0
    # polish tau at the chosen delay
    tau, _ = best_tau(prob, delay, max(tau_lo, tau / 1.1), min(tau_hi, tau * 1.1), 0)
    return delay, tau


def _fit_numbers(
    prob: OutputErrorProblem, y: Array, dt: float, tau: float, delay: float, with_delay: bool
) -> dict[str, Any]:
    """K at (tau, delay), its simulated response and the figures of merit (R^2, rms, the
    residuals' autocorrelation and shift, the standard deviations) as :class:`AxisFit` fields."""
    sse, k, n = prob.solve(tau, delay)
    sim, _ = prob.simulate(k, tau, delay)
    res_mask = np.isfinite(sim) & np.isfinite(y)
    yr = y[res_mask]
    sst = float(np.sum((yr - yr.mean()) ** 2)) if yr.size else 0.0
    r2 = 1.0 - sse / sst if sst > 0 else math.nan
    rms = math.sqrt(sse / n) if n else math.nan
    rho, infl = ar1_inflation(y - sim)
    shift, share = residual_shift(y, sim, dt)
    k_sd, tau_sd, delay_sd = prob.jacobian_sd(k, tau, delay, sse, with_delay, infl)
    return {
        "residual_shift_s": float(shift),
        "shift_share": float(share),
        "gain": float(k),
        "tau_s": float(tau),
        "delay_s": float(delay),
        "gain_sd": k_sd,
        "tau_sd": tau_sd,
        "delay_sd": delay_sd,
        "residual_rho": rho,
        "r2": float(r2),
        "rms": float(rms),
        "simulated": sim,
    }


def _shift_refusal(
    cfg: FitSettings, f: dict[str, Any], dt: float, delay_at_max: bool
) -> str | None:
    """Why the residuals of the fit ``f`` are structured (a time shift beyond
    ``max_shift_s``), or None."""
    shift, share, delay = f["residual_shift_s"], f["shift_share"], f["delay_s"]
    max_shift = cfg.max_shift_s if cfg.max_shift_s is not None else math.inf
    if not (math.isfinite(shift) and abs(shift) > max_shift and share >= 0.02):
        return None
    lags = shift > 0
    bound = (
        " at the search bound"
        if (cfg.delay_s is None and delay <= 0.5 * dt) or delay_at_max
        else ""
    )
    why = (
        "the first-order-plus-delay model does not describe this axis, or the search "
        "ended in a wrong minimum (try --delay)"
        if lags
        else "a physical response cannot lead its command: the command's and the "
        "response's clocks disagree (setpoints stamped late, e.g. on a loaded host at a "
        "high speed-up), or the log's setpoints are not the ones the vehicle obeyed"
    )
    return (
        f"structured residuals: the measured response {'lags' if lags else 'leads'} "
        f"the fitted one by {abs(shift):.3f} s ({100 * share:.0f} % of the residual is "
        f"that shift; more than --max-shift {max_shift:g} s) with the delay "
        f"{delay:.3f} s{bound}: {why}"
    )


def _fit_refusal(
    cfg: FitSettings, f: dict[str, Any], dt: float, tau_lo: float, tau_hi: float
) -> str | None:
    """Why the fit ``f`` is not accepted (tau at a bound, K not positive, the delay at its
    search limit, structured residuals, a poor R^2), or None."""
    tau, k, delay, r2 = f["tau_s"], f["gain"], f["delay_s"], f["r2"]
    delay_at_max = (
        cfg.delay_s is None and cfg.max_delay_s > 0 and delay >= cfg.max_delay_s - 0.5 * dt
    )
    if tau <= tau_lo * 1.02 or tau >= tau_hi / 1.02:
        return (
            f"no first-order fit: tau = {tau:.3g} s is at the search bound "
            f"[{tau_lo:.3g}, {tau_hi:.3g}] s"
        )
    if not k > 0:
        return (
            f"the gain K = {k:.3g} is not positive: the response opposes the command "
            "(check the log's frames and axes)"
        )
    if delay_at_max:
        return (
            f"the delay ended at the search limit ({cfg.max_delay_s:g} s, --max-delay): "
            "the response lags more than searched, or the command and the response do not "
            "belong together; raise --max-delay or give --delay"
        )
    shifted = _shift_refusal(cfg, f, dt, delay_at_max)
    if shifted is not None:
        return shifted
    if not r2 >= cfg.min_r2:
        return (
            f"poor fit: R^2 = {r2:.3f} < {cfg.min_r2:g} (--min-r2; the response is not "
            "explained by a first-order lag of the command: noise, disturbances or setpoints "
            "not obeyed); its K, tau and delay are not to be trusted"
        )
    return None


def fit_axis(
    axis: str,
    t: Array,
    command: Array,
    measured: Array,
    dt: float,
    *,
    input_scale: float = 1.0,
    settings: FitSettings | None = None,
) -> AxisFit:
    """Fit K, tau and the delay of one axis (see the module docstring).

    ``command`` is the physical setpoint (NaN where unknown), ``measured`` the response (NaN
    where missing), both on the uniform grid ``t`` of period ``dt``.
    """
    cfg = settings if settings is not None else FitSettings()
    u_phys = np.asarray(command, dtype=float)
    y = np.asarray(measured, dtype=float)
    tt = np.asarray(t, dtype=float)
    d_max = cfg.max_delay_s if cfg.delay_s is None else cfg.delay_s
    m_max = max(0, math.floor(d_max / dt + 1e-9))
    base: dict[str, Any] = {"axis": axis, "input_scale": float(input_scale)}
    segs = _usable_segments(u_phys, dt, cfg, m_max)
    if isinstance(segs, str):
        return AxisFit(ok=False, reason=segs, **base)
    base.update(_data_summary(tt, u_phys, y, segs, m_max, dt))
    why = _data_refusal(axis, base, cfg)
    if why is not None:
        return AxisFit(ok=False, reason=why, **base)
    prob = OutputErrorProblem(u_phys / float(input_scale), y, segs, dt, m_max)
    tau_lo = max(cfg.tau_min_s, dt / 5.0)
    tau_hi = cfg.tau_max_s
    if cfg.delay_s is not None:
        delay = float(cfg.delay_s)
        tau, _ = best_tau(prob, delay, tau_lo, tau_hi, 17)
    else:
        delay, tau = _search_delay(prob, dt, m_max, tau_lo, tau_hi)
    base.update(_fit_numbers(prob, y, dt, tau, delay, cfg.delay_s is None))
    why = _fit_refusal(cfg, base, dt, tau_lo, tau_hi)
    if why is not None:
        return AxisFit(ok=False, reason=why, **base)
    notes: list[str] = []
    rho, r2 = base["residual_rho"], base["r2"]
    if math.isfinite(rho) and rho > 0.9 and r2 < 0.95:
        notes.append(
            f"WARNING: structured residuals (lag-1 autocorrelation {rho:.2f}, R^2 {r2:.3f}): "
            "the model misses part of this axis' response; the +/- are optimistic"
        )
    return AxisFit(ok=True, reason="", notes=tuple(notes), **base)


def fit_all(
    data: UniformData,
    axes: tuple[str, ...] = AXES,
    *,
    input_scale: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0),
    settings: FitSettings | None = None,
) -> list[AxisFit]:
    """:func:`fit_axis` for each of ``axes`` (a subset of ``AXES``, in that order)."""
    out = []
    for name in axes:
        i = AXES.index(name)
        out.append(
            fit_axis(
                name,
                data.t,
                data.command[:, i],
                data.measured[:, i],
                data.dt,
                input_scale=float(input_scale[i]),
                settings=settings,
            )
        )
    return out
