"""``rti-nmpc identify LOG.npz``: first-order K / tau per axis from a flight (or simulation) log.

SPEC section 1: each body axis is ``v_dot = (-v + K u) / tau``. Sampled with a zero-order
hold at the log's period ``dt`` (and an optional pure delay of ``d`` samples) it is

    v[k+1] = a v[k] + b u[k-d],   a = exp(-dt/tau),  b = K (1 - a)

which is linear in (a, b): least squares per axis, then ``tau = -dt / ln a`` and
``K = b / (1 - a)``. The input is the log's normalized command, the output its measured body
velocity (``measured`` columns u, v, w, r); hold rows and non-finite rows are skipped. An axis
the flight did not excite (command standard deviation below 1e-3) is reported and keeps the
nominal value.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
AXES = ("u", "v", "w", "r")


@dataclass(frozen=True)
class AxisFit:
    axis: str
    gain: float
    tau_s: float
    r2: float
    samples: int
    excited: bool


def fit_first_order(
    u: Array, y: Array, dt: float, delay_samples: int = 0
) -> tuple[float, float, float, int]:
    """(K, tau, R^2, n) of ``y[k+1] = a y[k] + b u[k-d]`` by least squares (NaN if unusable)."""
    d = int(delay_samples)
    n = y.size - 1 - d
    if n < 5:
        return math.nan, math.nan, math.nan, 0
    yk, yk1, uk = y[d:-1], y[d + 1 :], u[: y.size - 1 - d]
    ok = np.isfinite(yk) & np.isfinite(yk1) & np.isfinite(uk)
    if ok.sum() < 5:
        return math.nan, math.nan, math.nan, int(ok.sum())
    A = np.column_stack([yk[ok], uk[ok]])
    (a, b), *_ = np.linalg.lstsq(A, yk1[ok], rcond=None)
    pred = A @ np.array([a, b])
    ss = float(np.sum((yk1[ok] - np.mean(yk1[ok])) ** 2))
    r2 = 1.0 - float(np.sum((yk1[ok] - pred) ** 2)) / ss if ss > 0 else math.nan
    if not 0.0 < a < 1.0:
        return math.nan, math.nan, r2, int(ok.sum())
    tau = -dt / math.log(a)
    return float(b / (1.0 - a)), float(tau), r2, int(ok.sum())


def identify(log: Any, delay_samples: int = 0) -> list[AxisFit]:
    """Fit every axis of a :class:`sim.log.SimLog`."""
    dt = float(log.meta.get("dt_s", 0.1))
    keep = np.array([str(f) != "hold" for f in log.fallback]) if len(log) else np.zeros(0, bool)
    fits = []
    for i, name in enumerate(AXES):
        u = np.where(keep, log.input[:, i], np.nan)
        y = log.measured[:, 4 + i]
        excited = bool(np.nanstd(u) > 1e-3) if np.isfinite(u).any() else False
        k, tau, r2, n = (
            fit_first_order(u, y, dt, delay_samples) if excited else (math.nan,) * 3 + (0,)
        )
        fits.append(AxisFit(name, k, tau, r2, n, excited))
    return fits


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``identify``."""
    p = subparsers.add_parser(
        "identify",
        help="identify K/tau of a vehicle from a flight log",
        description="Fit the first-order velocity-command model (SPEC section 1) per axis to a "
        "log written by 'rti-nmpc fly --log' or 'rti-nmpc sim --out' (.npz).",
    )
    p.add_argument("log", metavar="LOG.npz")
    p.add_argument(
        "--delay-samples",
        type=int,
        default=0,
        metavar="D",
        help="pure input delay in samples (ArduCopter: about 3 at 10 Hz)",
    )
    p.add_argument(
        "--base",
        default="m100",
        metavar="NAME|PATH",
        help="vehicle whose values are kept for axes the log does not excite",
    )
    p.add_argument(
        "--out", default=None, metavar="VEHICLE.toml", help="write the identified vehicle here"
    )
    p.add_argument("--name", default="identified", help="name of the written vehicle")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from rti_nmpc import RtiNmpcError, Vehicle, load_vehicle

    from ._simapi import SimLog

    try:
        log = SimLog.load(args.log)
        base = load_vehicle(args.base)
    except (OSError, ValueError, KeyError, RtiNmpcError) as exc:
        print(f"rti-nmpc identify: error: {exc}", file=sys.stderr)
        return 2
    fits = identify(log, args.delay_samples)
    gain, tau = list(base.gain), list(base.tau_s)
    for i, f in enumerate(fits):
        if f.excited and math.isfinite(f.gain) and math.isfinite(f.tau_s) and f.gain > 0:
            gain[i], tau[i] = f.gain, f.tau_s
            print(
                f"{f.axis}: K = {f.gain:.4f}, tau = {f.tau_s:.4f} s "
                f"(R^2 {f.r2:.4f}, {f.samples} samples)"
            )
        else:
            why = "not excited" if not f.excited else "no stable first-order fit"
            print(f"{f.axis}: {why}; keeping {base.name}'s K = {gain[i]:g}, tau = {tau[i]:g} s")
    veh = Vehicle(
        args.name,
        (gain[0], gain[1], gain[2], gain[3]),
        (tau[0], tau[1], tau[2], tau[3]),
        base.input_scale,
        args.delay_samples * float(log.meta.get("dt_s", 0.1)),
        f"identified from {Path(args.log).name}",
    )
    if args.out:
        Path(args.out).write_text(veh.to_toml())
        print(f"wrote {args.out}")
    return 0
