"""A closed loop written out by hand: RTI NMPC on a lemniscate, plant with 20 % gain error
and a gust, then the metrics of the run (the same ones ``rti-nmpc sim --json`` reports).

    python examples/closed_loop.py [--duration 30] [--horizon 10]
"""

from __future__ import annotations

import argparse

import numpy as np

from rti_nmpc import NmpcConfig, Reference, RtiController, Vehicle
from rti_nmpc.paths import Lemniscate
from sim.log import LogRecorder
from sim.metrics import compute_metrics
from sim.plant import Gust, Plant, PlantConfig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0, help="s")
    ap.add_argument("--horizon", type=int, default=10)
    args = ap.parse_args()

    model = Vehicle.m100()  # what the controller predicts with
    reference = Reference(Lemniscate(half_width_m=1.5, center_m=(0.0, 0.0, 1.5)), v_t=0.3)
    ctrl = RtiController(model, reference, NmpcConfig(horizon=args.horizon))
    plant = Plant(
        PlantConfig(vehicle=model, gain_error=1.2, gusts=(Gust("x", 10.0, 3.0, 0.3),)),
        x0=[1.5, 0.0, 1.5, 1.57, 0, 0, 0, 0],
    )

    dt = ctrl.config.dt_s
    x = plant.measure()
    ctrl.initialize(x, 0.0)  # first guess and OSQP setup, outside the loop
    rec = LogRecorder({"name": "example", "dt_s": dt})
    for k in range(round(args.duration / dt)):
        t = k * dt
        res = ctrl.feedback(x, t)  # measurement -> command
        rec.add(t, plant.state, reference.sample(t).state[0], res.u0, res)
        x = plant.step(res.u0, t)  # the command acts for one sample
        ctrl.prepare(t + dt)  # preparation between samples
    m = compute_metrics(rec.finish())
    print(
        f"rmse {m['rmse_pos_m']:.4f} m, tail {m['rmse_pos_tail_m']:.4f} m, "
        f"max|u| {m['max_abs_u']:.3f}, fallbacks {m['fallback_steps']}, "
        f"step {m['step_time_ms']['median']:.3f} ms median"
    )
    assert np.isfinite(m["rmse_pos_m"])


if __name__ == "__main__":
    main()
