"""Closed-loop tracking cost of the RTI controller against the fully converged SQP (issue 5).

    python benchmarks/rti_vs_sqp.py [--horizons 7,20,50] [--steps 400] [--stability]

Same closed loop as the timing benchmark (paper's circle, nominal plant, RK4 x10, from rest
at the origin); cost = sum_k |x_k - x_r(t_k)|_Q^2 + |u_k|_R^2 (yaw error wrapped).
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from rti_nmpc import NmpcConfig, Reference, RtiController, SqpController, Vehicle, wrap_angle
from rti_nmpc.model import rk4_step
from rti_nmpc.paths import Circle


def closed_loop_cost(ctrl, cfg: NmpcConfig, steps: int) -> float:
    veh = Vehicle.m100()
    ref = Reference(Circle.paper(), math.pi / 20)
    xr = ref.sample(0.1 * np.arange(steps)).state
    x = np.zeros(8)
    cost = 0.0
    for k in range(steps):
        res = ctrl.step(x, 0.1 * k)
        e = x - xr[k]
        e[3] = float(wrap_angle(e[3]))
        cost += float(e @ (cfg.q * e) + res.u0 @ (cfg.r * res.u0))
        x = rk4_step(veh, x, res.u0, 0.1, 10)
    return cost


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizons", default="7,20,50")
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--stability", action="store_true", help="with the stability row (1d)")
    args = ap.parse_args()
    veh = Vehicle.m100()
    ref = Reference(Circle.paper(), math.pi / 20)
    for n in (int(v) for v in args.horizons.split(",")):
        cfg = NmpcConfig(horizon=n, stability_constraint=args.stability)
        rti = closed_loop_cost(RtiController(veh, ref, cfg), cfg, args.steps)
        sqp = closed_loop_cost(SqpController(veh, ref, cfg), cfg, args.steps)
        print(
            f"N={n:3d}  RTI {rti:12.4f}  SQP {sqp:12.4f}  RTI/SQP - 1 = {100 * (rti / sqp - 1):+.4f} %"
        )


if __name__ == "__main__":
    main()
