"""What the dead-time compensation costs per step (issue 9: at most +10 % on the median at N = 7).

    python benchmarks/dead_time_cost.py [--horizon 7] [--steps 400] [--dead-time 0.3] [--repeat 3]

A closed loop of the arducopter-sitl vehicle with a plant dead time (the nominal model, delayed:
``DeadTime.advance``) flown by the compensating RTI controller. In the same loop a *twin*
controller without compensation is fed the very state the compensating one predicts (computed
by an identical, untimed ``DeadTime``) at the time it predicts it for, so both solve the same
QPs: the difference of their step times is the compensation itself (prediction, history,
bookkeeping). Prints median / p90 / p99 / max of both and the ratio of the medians per repeat.
Not a CI gate: compare within one run.
"""

from __future__ import annotations

import argparse
import gc
import math

import numpy as np

from rti_nmpc import DeadTime, NmpcConfig, Reference, RtiController, load_vehicle
from rti_nmpc.paths import Circle
from rti_nmpc.profiling import stats_ms


def one_run(horizon: int, steps: int, delay_s: float) -> tuple[dict, dict, float]:
    veh = load_vehicle("arducopter-sitl").with_delay(delay_s)
    ref = Reference(Circle.paper(), math.pi / 20)
    base = NmpcConfig(horizon=horizon)
    comp = RtiController(veh, ref, base.with_(dead_time="auto"))
    twin = RtiController(veh, ref, base.with_(dead_time="off"))
    shadow = DeadTime(veh, delay_s, base.dt_s, horizon)  # the twin's (untimed) prediction
    plant = DeadTime(veh, delay_s, base.dt_s)
    dt = base.dt_s
    x = np.zeros(8)
    comp.initialize(x, 0.0)
    twin.initialize(shadow.predict(x, 0.0), delay_s)
    t_comp, t_twin = np.zeros(steps), np.zeros(steps)
    max_du = 0.0
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        for k in range(steps):
            t = k * dt
            xh = shadow.predict(x, t)
            if k % 2:  # alternate who goes first (cache effects)
                res = comp.feedback(x, t)
                r2 = twin.feedback(xh, t + delay_s)
            else:
                r2 = twin.feedback(xh, t + delay_s)
                res = comp.feedback(x, t)
            shadow.record(res.u0, t, res.u_pred)
            t_comp[k] = res.timing.total_s
            t_twin[k] = r2.timing.total_s
            max_du = max(max_du, float(np.abs(res.u0 - r2.u0).max()))
            plant.record(res.u0, t)
            x = plant.advance(x, t, dt)
            comp.prepare(t + dt)
            twin.prepare(t + delay_s + dt)
    finally:
        gc.unfreeze()
        gc.enable()
    return stats_ms(t_comp), stats_ms(t_twin), max_du


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizon", type=int, default=7)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--dead-time", type=float, default=0.3)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    print(f"N = {args.horizon}, dead time {args.dead_time:g} s, {args.steps} steps (ms per step)")
    print(f"{'':>14} {'median':>8} {'p90':>8} {'p99':>8} {'max':>8}")
    for _ in range(args.repeat):
        sc, st, du = one_run(args.horizon, args.steps, args.dead_time)
        for name, s in (("compensating", sc), ("twin (no comp)", st)):
            print(f"{name:>14} {s['p50']:8.4f} {s['p90']:8.4f} {s['p99']:8.4f} {s['max']:8.4f}")
        print(f"{'':>14} median ratio {sc['p50'] / st['p50']:.3f}; max |u0 - u0_twin| {du:.1e}")


if __name__ == "__main__":
    main()
