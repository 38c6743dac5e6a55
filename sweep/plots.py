"""The sweep's figures (matplotlib, imported here only, when drawing).

Per base scenario:

* ``heatmap-success-<scenario>.png``: the share of successful runs in each cell of two swept
  axes, one panel per controller side by side (a grid axis has one cell per value; a random
  axis is cut into equal bins); with one swept axis, one row of cells;
* ``heatmap-tail-rmse-<scenario>.png``: the median tail RMSE in each cell (log colour scale;
  ``div`` marks a cell whose median run diverged);
* ``cdf-tail-rmse-<scenario>.png``: the empirical CDF of the tail RMSE per controller, over all
  rows (a curve that stays below 1 ends there because the rest diverged or raised).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .spec import Sweep
from .summary import _slug

Columns = Mapping[str, Sequence[Any]]
BINS = 8
ANNOTATE_MAX_CELLS = 120


def available() -> bool:
    """Whether matplotlib is importable."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def _axis_cells(sweep: Sweep, key: str, values: Sequence[Any]) -> tuple[list[str], list[int]]:
    """Cell labels of ``key`` and each row's cell index."""
    grid = sweep.grid_values(key)
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
    if grid is not None or not numeric:
        uniq: list[Any] = []
        seen: dict[Any, int] = {}
        src = list(grid) if grid is not None and numeric else list(values)
        for v in sorted(set(src)) if numeric else src:
            if v not in seen:
                seen[v] = len(uniq)
                uniq.append(v)
        labels = [f"{v:.3g}" if isinstance(v, float) else str(v) for v in uniq]
        return labels, [seen.get(v, -1) for v in values]
    arr = np.asarray(values, dtype=float)
    lo, hi = float(np.min(arr)), float(np.max(arr))
    if not hi > lo:
        return [f"{lo:.3g}"], [0] * len(values)
    edges = np.linspace(lo, hi, BINS + 1)
    idx = np.clip(np.searchsorted(edges, arr, side="right") - 1, 0, BINS - 1)
    labels = [f"{0.5 * (edges[i] + edges[i + 1]):.3g}" for i in range(BINS)]
    return labels, [int(i) for i in idx]


def _cells(
    sweep: Sweep, cols: Columns, rows: list[int], axes: Sequence[str]
) -> tuple[list[str], list[str], list[tuple[int, int]]]:
    """(x labels, y labels, the (iy, ix) cell of each row)."""
    xkey = axes[0]
    xl, xi = _axis_cells(sweep, xkey, [cols[xkey][i] for i in rows])
    if len(axes) > 1:
        ykey = axes[1]
        yl, yi = _axis_cells(sweep, ykey, [cols[ykey][i] for i in rows])
    else:
        yl, yi = [""], [0] * len(rows)
    return xl, yl, list(zip(yi, xi, strict=True))


def _grid_of(
    sweep: Sweep, cols: Columns, axes: Sequence[str], scenario: str, controller: str, labels: Any
) -> tuple[Any, Any]:
    """Success share and median tail RMSE per cell (NaN: no row)."""
    xl, yl = labels
    rows = [
        i
        for i in range(len(cols["run"]))
        if cols["scenario"][i] == scenario and cols["controller"][i] == controller
    ]
    _, _, cell = _cells(sweep, cols, rows, axes)
    succ = np.full((len(yl), len(xl)), np.nan)
    tail = np.full((len(yl), len(xl)), np.nan)
    buckets: dict[tuple[int, int], list[int]] = {}
    for i, c in zip(rows, cell, strict=True):
        if c[0] >= 0 and c[1] >= 0:
            buckets.setdefault(c, []).append(i)
    for (iy, ix), members in buckets.items():
        succ[iy, ix] = float(np.mean([bool(cols["success"][i]) for i in members]))
        t = [
            math.inf if cols["rmse_pos_tail_m"][i] is None else float(cols["rmse_pos_tail_m"][i])
            for i in members
        ]
        tail[iy, ix] = float(np.quantile(np.asarray(t), 0.5, method="inverted_cdf"))
    return succ, tail


@dataclass(frozen=True)
class _Out:
    """Where and how the figures are written."""

    out_dir: Path
    fmt: str
    dpi: int

    def save(self, fig: Any, name: str) -> Path:
        import matplotlib.pyplot as plt

        p = self.out_dir / f"{name}.{self.fmt}"
        fig.savefig(p, dpi=self.dpi)
        plt.close(fig)
        return p


def _log_range(data: Sequence[tuple[Any, Any]]) -> tuple[float, float]:
    """(vmin, vmax) of the positive finite median tail RMSEs over every panel, m."""
    finite = np.concatenate([d[1][np.isfinite(d[1])].ravel() for d in data] + [np.zeros(0)])
    pos = finite[finite > 0]
    vmin = float(pos.min()) if pos.size else 1e-3
    vmax = float(pos.max()) if pos.size else 1.0
    if not vmax > vmin:
        vmax = vmin * 10
    return vmin, vmax


def _show(ax: Any, what: str, succ: Any, tail: Any, vmin: float, vmax: float) -> tuple[Any, Any]:
    """Draw one panel's cells; returns (the image, the values to annotate)."""
    from matplotlib.colors import LogNorm

    if what == "success":
        im = ax.imshow(succ, origin="lower", cmap="RdYlGn", vmin=0.0, vmax=1.0, aspect="auto")
        return im, succ
    shown = np.where(np.isinf(tail), vmax, tail)
    shown = np.where(shown > 0, shown, vmin)
    im = ax.imshow(
        shown, origin="lower", cmap="viridis", norm=LogNorm(vmin=vmin, vmax=vmax), aspect="auto"
    )
    return im, tail


def _annotate(ax: Any, what: str, vals: Any, vmin: float, vmax: float) -> None:
    """Each cell's value: success in %, the tail RMSE (``div``: the median run diverged)."""
    from matplotlib.colors import LogNorm

    ny, nx = vals.shape
    for iy in range(ny):
        for ix in range(nx):
            v = vals[iy, ix]
            if np.isnan(v):
                continue
            txt = f"{100 * v:.0f}" if what == "success" else ("div" if np.isinf(v) else f"{v:.2g}")
            dark = what != "success" and (
                np.isfinite(v) and float(LogNorm(vmin, vmax)(max(v, vmin))) < 0.4
            )
            color = "white" if dark else "black"
            ax.text(ix, iy, txt, ha="center", va="center", fontsize=6, color=color)


def _heatmap(
    sweep: Sweep,
    label_of: str,
    what: str,
    data: Sequence[tuple[Any, Any]],
    axes: Sequence[str],
    labels: tuple[list[str], list[str]],
    out: _Out,
) -> Path:
    """One heat map figure (``what``: success or tail-rmse), one panel per controller."""
    import matplotlib.pyplot as plt

    xl, yl = labels
    names = [c.name for c in sweep.controllers]
    w = max(2.2, 0.3 * len(xl) + 0.8)
    h = max(1.6, 0.26 * len(yl) + 1.2)
    fig, axs = plt.subplots(
        1, len(names), figsize=(w * len(names) + 1.0, h), squeeze=False, constrained_layout=True
    )
    vmin, vmax = _log_range(data)
    im = None
    for k, (ax, (succ, tail)) in enumerate(zip(axs[0], data, strict=True)):
        im, vals = _show(ax, what, succ, tail, vmin, vmax)
        ax.set_title(names[k], fontsize=9)
        ax.set_xticks(range(len(xl)), xl, fontsize=7, rotation=90 if len(xl) > 8 else 0)
        ax.set_yticks(range(len(yl)), yl, fontsize=7)
        ax.set_xlabel(axes[0], fontsize=8)
        if k == 0 and len(axes) > 1:
            ax.set_ylabel(axes[1], fontsize=8)
        if len(xl) * len(yl) <= ANNOTATE_MAX_CELLS:
            _annotate(ax, what, vals, vmin, vmax)
    label = "success share" if what == "success" else "median tail RMSE [m]"
    if im is not None:
        fig.colorbar(im, ax=list(axs[0]), shrink=0.9, label=label)
    fig.suptitle(f"{sweep.name}: {label_of}, {label}", fontsize=10)
    return out.save(fig, f"heatmap-{what}-{_slug(label_of)}")


def _heatmaps(
    sweep: Sweep, cols: Columns, scenario: str, axes: Sequence[str], out: _Out
) -> list[Path]:
    """The success and tail-RMSE heat maps of one base scenario."""
    all_rows = [i for i in range(len(cols["run"])) if cols["scenario"][i] == scenario]
    xl, yl, _ = _cells(sweep, cols, all_rows, axes)
    names = [c.name for c in sweep.controllers]
    data = [_grid_of(sweep, cols, axes, scenario, c, (xl, yl)) for c in names]
    return [
        _heatmap(sweep, scenario, what, data, axes, (xl, yl), out)
        for what in ("success", "tail-rmse")
    ]


def _cdf(sweep: Sweep, cols: Columns, scenario: str, out: _Out) -> Path:
    """The empirical CDF of the tail RMSE per controller (share of all the group's rows)."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.0, 3.4), constrained_layout=True)
    for c in (c.name for c in sweep.controllers):
        rows = [
            i
            for i in range(len(cols["run"]))
            if cols["scenario"][i] == scenario and cols["controller"][i] == c
        ]
        tails = [cols["rmse_pos_tail_m"][i] for i in rows]
        t = np.sort(np.array([float(v) for v in tails if v is not None], dtype=float))
        t = t[np.isfinite(t) & (t > 0)]
        if not rows or not t.size:
            continue
        y = np.arange(1, t.size + 1) / len(rows)
        ax.step(np.concatenate([[t[0]], t]), np.concatenate([[0.0], y]), where="post", label=c)
    ax.set_xscale("log")
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("tail RMSE [m]")
    ax.set_ylabel("share of runs")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title(f"{sweep.name}: {scenario}", fontsize=10)
    return out.save(fig, f"cdf-tail-rmse-{_slug(scenario)}")


def save_figures(
    sweep: Sweep,
    cols: Columns,
    out_dir: Path,
    axes: Sequence[str] | None = None,
    fmt: str = "png",
    dpi: int = 90,
) -> list[Path]:
    """Draw the heat maps and CDFs of every base scenario into ``out_dir``; returns the files."""
    import matplotlib

    matplotlib.use("Agg")
    axes = list(axes if axes is not None else sweep.heatmap)
    out = _Out(Path(out_dir), fmt, dpi)
    written: list[Path] = []
    for base in sweep.scenarios:
        if axes:
            written += _heatmaps(sweep, cols, base.label, axes, out)
        written.append(_cdf(sweep, cols, base.label, out))
    return written
