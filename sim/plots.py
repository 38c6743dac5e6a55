"""Figures drawn from :class:`~sim.log.SimLog` objects (never from a live controller).

The paper's figures: trajectory with reference and obstacle circles (F1 3-D, F4/F6 2-D),
states vs reference (F2), inputs with the ``±u_max`` bounds (F3, F5, F7), plus the
Lyapunov function V(t) and the position error over time. matplotlib is used through
``matplotlib.figure.Figure`` with the Agg canvas: no display, no global pyplot state.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .log import SimLog

try:  # optional dependency (pip install rti-nmpc[plot])
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
except ImportError:  # pragma: no cover - exercised only without matplotlib
    Figure = None  # type: ignore[assignment,misc]
    FigureCanvasAgg = None  # type: ignore[assignment,misc]

Array = NDArray[np.float64]
FORMATS = ("png", "svg", "pdf")
_COLORS = (
    "tab:blue",
    "tab:orange",
    "tab:purple",
    "tab:red",
    "tab:brown",
    "tab:pink",
    "tab:olive",
    "tab:cyan",
)
_REF_STYLE = {"color": "tab:green", "linestyle": "--", "linewidth": 1.6}
_STATE_LABELS = (
    "x [m]",
    "y [m]",
    "z [m]",
    "psi [rad]",
    "u [m/s]",
    "v [m/s]",
    "w [m/s]",
    "r [rad/s]",
)
_INPUT_LABELS = ("u_x", "u_y", "u_z", "u_psi")
_INPUT_UNITS = ("m/s", "m/s", "m/s", "rad/s")
#: the figures :func:`save_figures` writes, in order (``disturbance`` and ``stability`` only
#: when a log holds them); the files are ``<prefix>_<figure>.<fmt>``
FIGURE_NAMES = ("trajectory", "states", "inputs", "lyapunov_error", "disturbance", "stability")


def available() -> bool:
    """True when matplotlib is installed."""
    return Figure is not None


def _require() -> None:
    if Figure is None:
        raise RuntimeError("plotting needs matplotlib: pip install 'rti-nmpc[plot]'")


def _new(figsize: tuple[float, float]) -> Figure:
    _require()
    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _color(i: int) -> str:
    return _COLORS[i % len(_COLORS)]


def _finite_rows(log: SimLog) -> NDArray[np.bool_]:
    return np.all(np.isfinite(log.state), axis=1)


def _wind_windows(log: SimLog) -> list[tuple[float, float]]:
    """Time intervals where the logged wind is non-zero."""
    w = log.wind
    if w.size == 0 or not np.any(np.isfinite(w)):
        return []
    on = np.any(np.nan_to_num(np.abs(w)) > 1e-9, axis=1)
    out: list[tuple[float, float]] = []
    k = 0
    n = on.size
    while k < n:
        if on[k]:
            j = k
            while j + 1 < n and on[j + 1]:
                j += 1
            dt = float(log.meta.get("dt_s", 0.1))
            out.append((float(log.t[k]) - dt, float(log.t[j]) + dt))
            k = j + 1
        else:
            k += 1
    return out


def trajectory_figure(
    logs: Sequence[SimLog], mode: str = "auto", title: str | None = None
) -> Figure:
    """Trajectories with the reference (dashed green) and obstacle circles (dashed black).

    ``mode``: ``"3d"`` (F1), ``"xy"`` (F4, F6) or ``"auto"`` (3-D when the reference's
    altitude varies by more than 0.1 m).
    """
    ref = logs[0].reference
    if mode == "auto":
        mode = "3d" if float(np.ptp(ref[:, 2])) > 0.1 else "xy"
    fig = _new((7.5, 6.0) if mode == "3d" else (8.0, 5.5))
    obstacles = logs[0].obstacles
    if mode == "3d":
        ax = fig.add_subplot(projection="3d")
        ax.plot(ref[:, 0], ref[:, 1], ref[:, 2], label="reference", **_REF_STYLE)
        for i, lg in enumerate(logs):
            ok = _finite_rows(lg)
            p = lg.state[ok]
            ax.plot(p[:, 0], p[:, 1], p[:, 2], color=_color(i), linewidth=1.5, label=lg.name)
            ax.scatter(p[:1, 0], p[:1, 1], p[:1, 2], color=_color(i), marker="o", s=20)
        th = np.linspace(0, 2 * np.pi, 100)
        for (cx, cy), r in obstacles:
            z = float(np.median(ref[:, 2]))
            ax.plot(
                cx + r * np.cos(th), cy + r * np.sin(th), np.full_like(th, z), "k--", linewidth=1
            )
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_zlabel("z [m]")
        ax.legend(loc="upper left", fontsize=8)
    else:
        zoom = bool(obstacles)
        axes = fig.subplots(1, 2, width_ratios=(3, 2)) if zoom else [fig.add_subplot()]
        th = np.linspace(0, 2 * np.pi, 200)
        for k, ax in enumerate(axes):
            ax.plot(ref[:, 0], ref[:, 1], label="reference", **_REF_STYLE)
            for i, lg in enumerate(logs):
                ok = _finite_rows(lg)
                p = lg.state[ok]
                ax.plot(p[:, 0], p[:, 1], color=_color(i), linewidth=1.5, label=lg.name)
                ax.plot(p[:1, 0], p[:1, 1], "o", color=_color(i), markersize=4)
            for j, ((cx, cy), r) in enumerate(obstacles):
                ax.plot(
                    cx + r * np.cos(th),
                    cy + r * np.sin(th),
                    "k--",
                    linewidth=1.2,
                    label="collision region (r_s)" if j == 0 else None,
                )
                ax.plot([cx], [cy], "k+", markersize=6)
            ax.set_xlabel("x [m]")
            ax.set_ylabel("y [m]")
            ax.grid(True, alpha=0.3)
            if k == 1:  # zoom on the obstacles
                cs = np.array([c for c, _ in obstacles])
                rmax = max(r for _, r in obstacles)
                lo, hi = cs.min(axis=0) - rmax - 0.9, cs.max(axis=0) + rmax + 0.9
                ax.set_xlim(lo[0], hi[0])
                ax.set_ylim(lo[1], hi[1])
                ax.set_aspect("equal", adjustable="box")
                ax.set_title("near the obstacle", fontsize=10)
            else:
                ax.set_aspect("equal", adjustable="datalim")
        axes[0].legend(loc="best", fontsize=8)
        ax = axes[0]
        if zoom:
            fig.set_size_inches(12.0, 5.5)
    if mode == "3d" or not obstacles:
        ax.set_title(title or "Trajectory")
    else:
        fig.suptitle(title or "Trajectory")
    return fig


def states_figure(logs: Sequence[SimLog], title: str | None = None) -> Figure:
    """The eight states of every run against the reference (F2)."""
    fig = _new((11.0, 9.0))
    axes = fig.subplots(4, 2, sharex=True)
    ref = logs[0].reference
    t_ref = logs[0].t
    for j in range(8):
        ax = axes[j % 4, j // 4]
        ax.plot(t_ref, ref[:, j], label="reference", **_REF_STYLE)
        for i, lg in enumerate(logs):
            ax.plot(lg.t, lg.state[:, j], color=_color(i), linewidth=1.2, label=lg.name)
        ax.set_ylabel(_STATE_LABELS[j])
        ax.grid(True, alpha=0.3)
    axes[3, 0].set_xlabel("t [s]")
    axes[3, 1].set_xlabel("t [s]")
    axes[0, 0].legend(loc="best", fontsize=8)
    fig.suptitle(title or "States vs reference")
    return fig


def input_scale(log: SimLog) -> tuple[float, float, float, float] | None:
    """The vehicle's setpoint per unit of normalized input (m/s, m/s, m/s, rad/s), if logged."""
    s = log.meta.get("input_scale")
    if s is None:
        ctrl = log.meta.get("controller")
        veh = ctrl.get("vehicle") if isinstance(ctrl, dict) else None
        s = veh.get("input_scale") if isinstance(veh, dict) else None
    try:
        vals = tuple(float(v) for v in s) if s is not None else ()
    except (TypeError, ValueError):
        return None
    if len(vals) != 4 or not all(np.isfinite(vals)) or min(vals) <= 0:
        return None
    return (vals[0], vals[1], vals[2], vals[3])


def inputs_figure(logs: Sequence[SimLog], title: str | None = None) -> Figure:
    """The four normalized commands of every run with the ``±u_max`` bounds (F3, F5, F7).

    The left axis is the normalized input (unitless, in [-u_max, u_max]); the right axis
    the setpoint it stands for through the vehicle's ``input_scale`` (m/s, rad/s for yaw),
    when the log records it."""
    fig = _new((10.0, 8.0))
    axes = fig.subplots(4, 1, sharex=True)
    umax = logs[0].u_max
    scale = input_scale(logs[0])
    for j in range(4):
        ax = axes[j]
        for i, lg in enumerate(logs):
            ax.step(
                lg.t, lg.input[:, j], where="post", color=_color(i), linewidth=1.0, label=lg.name
            )
        ax.axhline(
            umax, color="k", linestyle=":", linewidth=1.0, label="±u_max" if j == 0 else None
        )
        ax.axhline(-umax, color="k", linestyle=":", linewidth=1.0)
        ax.set_ylim(-1.15 * umax, 1.15 * umax)
        ax.set_ylabel(f"{_INPUT_LABELS[j]} [normalized]")
        if scale is not None:
            k = scale[j]
            sec = ax.secondary_yaxis(
                "right", functions=(lambda u, k=k: u * k, lambda v, k=k: v / k)
            )
            sec.set_ylabel(f"setpoint [{_INPUT_UNITS[j]}]")
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("t [s]")
    axes[0].legend(loc="upper right", fontsize=8, ncol=min(len(logs) + 1, 4))
    fig.suptitle(title or "Control inputs (normalized)")
    return fig


def lyapunov_error_figure(logs: Sequence[SimLog], title: str | None = None) -> Figure:
    """V(t) (log scale) and the position error |p - p_r| over time, gust windows shaded."""
    fig = _new((10.0, 6.5))
    ax_v, ax_e = fig.subplots(2, 1, sharex=True)
    for i, lg in enumerate(logs):
        v = np.where(lg.V > 0, lg.V, np.nan)
        ax_v.semilogy(lg.t, v, color=_color(i), linewidth=1.2, label=lg.name)
        e = np.where(lg.position_error > 0, lg.position_error, np.nan)
        ax_e.semilogy(lg.t, e, color=_color(i), linewidth=1.2, label=lg.name)
    ax_e.axhline(0.1, color="k", linestyle=":", linewidth=1.0, label="0.1 m (convergence)")
    for j, (a, b) in enumerate(_wind_windows(logs[0])):
        for ax in (ax_v, ax_e):
            ax.axvspan(
                a,
                b,
                color="tab:gray",
                alpha=0.15,
                label="gust" if (j == 0 and ax is ax_e) else None,
            )
    ax_v.set_ylabel("V (Lyapunov)")
    ax_e.set_ylabel("|p - p_r| [m]")
    ax_e.set_xlabel("t [s]")
    for ax in (ax_v, ax_e):
        ax.grid(True, which="both", alpha=0.3)
    ax_e.legend(loc="best", fontsize=8)
    fig.suptitle(title or "Lyapunov function and position error")
    return fig


def has_disturbance(log: SimLog) -> bool:
    """True when the log holds a disturbance estimate (the estimator was on)."""
    d = log.disturbance
    return d.size > 0 and bool(np.any(np.isfinite(d)))


def disturbance_figure(logs: Sequence[SimLog], title: str | None = None) -> Figure:
    """The controller's disturbance estimate (inertial velocity offset, rti_nmpc.disturbance)
    per axis x, y, z against the true wind of the simulation (dashed black, where logged),
    gust windows shaded."""
    fig = _new((10.0, 7.0))
    axes = fig.subplots(3, 1, sharex=True)
    names = ("x", "y", "z")
    for j, ax in enumerate(axes):
        w = logs[0].wind
        if w.size and np.any(np.isfinite(w[:, j])):
            ax.plot(logs[0].t, w[:, j], "k--", linewidth=1.2, label="true wind")
        for i, lg in enumerate(logs):
            if has_disturbance(lg):
                ax.plot(lg.t, lg.disturbance[:, j], color=_color(i), linewidth=1.2, label=lg.name)
        for a, b in _wind_windows(logs[0]):
            ax.axvspan(a, b, color="tab:gray", alpha=0.15)
        ax.set_ylabel(f"d_{names[j]} [m/s]")
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("t [s]")
    axes[0].legend(loc="upper right", fontsize=8, ncol=min(len(logs) + 1, 4))
    fig.suptitle(title or "Disturbance estimate vs true wind")
    return fig


def has_stability(log: SimLog) -> bool:
    """True when the log holds the stability row's values (an NMPC run with the row on)."""
    return bool(np.any(log.stab_enabled)) and bool(
        np.any(np.isfinite(log.vdot) & np.isfinite(log.vdot_lbsc))
    )


def stability_figure(logs: Sequence[SimLog], title: str | None = None) -> Figure:
    """The stability row (1d) at work, per run: ``V_dot(x, u0)`` of the applied input against
    its bound ``V_dot(x, h(x))`` (the LBSC law's), and the margin between them.

    The row demands ``V_dot(x, u0) <= V_dot(x, h(x))``; steps where it is active (``u0`` on
    the row), where ``u0`` was projected onto it after the solve, and where it was infeasible
    and softened are marked. Values are in V's units per second (symlog scale)."""
    runs = [lg for lg in logs if has_stability(lg)] or list(logs[:1])
    fig = _new((10.0, 3.2 * len(runs) + 2.0))
    axes = fig.subplots(len(runs) + 1, 1, sharex=True, squeeze=False)[:, 0]
    marks = (
        ("stab_active", "active", "^", "tab:green"),
        ("stab_projected", "projected", "x", "tab:orange"),
        ("stab_softened", "softened", "o", "tab:red"),
    )
    for i, lg in enumerate(runs):
        ax = axes[i]
        ax.plot(lg.t, lg.vdot_lbsc, "k--", linewidth=1.2, label="V_dot(x, h(x)) (bound)")
        ax.plot(lg.t, lg.vdot, color=_color(i), linewidth=1.2, label="V_dot(x, u0) (applied)")
        for attr, label, marker, color in marks:
            on = np.asarray(getattr(lg, attr), dtype=bool) & np.isfinite(lg.vdot)
            if np.any(on):
                hollow = attr == "stab_active"  # drawn under the others, so left open
                ax.scatter(
                    lg.t[on],
                    lg.vdot[on],
                    marker=marker,
                    s=55 if hollow else 18,
                    **({"facecolors": "none", "edgecolors": color} if hollow else {"color": color}),
                    label=f"{label} ({int(on.sum())} steps)",
                    zorder=3,
                )
        ax.set_yscale("symlog", linthresh=1e-3)
        ax.set_ylabel("V_dot [1/s]")
        ax.set_title(lg.name, fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
        margin = lg.vdot - lg.vdot_lbsc
        axes[-1].plot(lg.t, margin, color=_color(i), linewidth=1.0, label=lg.name)
    axm = axes[-1]
    axm.axhline(0.0, color="k", linestyle=":", linewidth=1.0, label="row boundary")
    axm.set_yscale("symlog", linthresh=1e-4)
    axm.set_ylabel("V_dot(x,u0) - V_dot(x,h(x))")
    axm.set_xlabel("t [s]")
    axm.grid(True, which="both", alpha=0.3)
    axm.legend(loc="best", fontsize=8)
    fig.suptitle(title or "Stability row (1d): V_dot(x, u0) <= V_dot(x, h(x))")
    return fig


def figure_prefix(logs: Sequence[SimLog]) -> str:
    """The file-name prefix of ``plot``: the first log's scenario name (as ``sim --plot``)."""
    if not logs:
        return ""
    name = logs[0].meta.get("scenario_name") or logs[0].name
    return "".join(c if c.isalnum() or c in "-_." else "-" for c in str(name)) or "run"


def save_figures(
    logs: Sequence[SimLog],
    out_dir: str | Path,
    prefix: str = "",
    fmt: str = "png",
    title: str | None = None,
    trajectory_mode: str = "auto",
) -> list[Path]:
    """Draw the four figures from ``logs`` and save them in ``out_dir``; returns the paths.

    Files are ``<prefix>_<figure>.<fmt>`` (:data:`FIGURE_NAMES`). ``disturbance`` (the
    estimate against the true wind) is drawn when a log holds a disturbance estimate and
    ``stability`` (:func:`stability_figure`) when a log holds the stability row's values."""
    if fmt not in FORMATS:
        raise ValueError(f"figure format {fmt!r}: use one of {', '.join(FORMATS)}")
    if not logs:
        return []
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pre = f"{prefix}_" if prefix else ""
    t = f"{title}: " if title else ""
    figs = {
        "trajectory": trajectory_figure(logs, trajectory_mode, f"{t}trajectory"),
        "states": states_figure(logs, f"{t}states vs reference"),
        "inputs": inputs_figure(logs, f"{t}control inputs"),
        "lyapunov_error": lyapunov_error_figure(logs, f"{t}Lyapunov function and position error"),
    }
    if any(has_disturbance(lg) for lg in logs):
        figs["disturbance"] = disturbance_figure(logs, f"{t}disturbance estimate vs true wind")
    if any(has_stability(lg) for lg in logs):
        figs["stability"] = stability_figure(
            logs, f"{t}stability row (1d): V_dot(x, u0) <= V_dot(x, h(x))"
        )
    paths = []
    for name, fig in figs.items():
        p = out / f"{pre}{name}.{fmt}"
        fig.savefig(p, dpi=120)
        paths.append(p)
    return paths
