"""The vehicle clock of a telemetry log: recorder wall stamps mapped to the vehicle's boot time.

Measurements carry the vehicle's own time (``time_boot_ms`` / ``time_usec``); everything else
in a ``.tlog`` only its stamp (the recorder's wall clock). :class:`VehicleClock` maps a stamp to
the vehicle clock through the newest telemetry received before it and the clock rate fitted over
the log (so a SITL running faster than real time is handled); a vehicle reboot (its clock going
back) starts a new, separate stretch 1000 s later.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


class VehicleClock:
    """Wall stamp -> continuous vehicle time, from the vehicle's telemetry (see the module doc)."""

    def __init__(self, wall: Array, vehicle: Array, notes: list[str]) -> None:
        order = np.argsort(wall, kind="stable")
        w = np.asarray(wall, dtype=float)[order]
        v = np.asarray(vehicle, dtype=float)[order]
        self.w = w
        self.resets = 0
        self.usable = bool(
            w.size >= 2
            and np.all(np.isfinite(v))
            and np.ptp(v) > 0
            and np.mean(np.diff(v) >= 0) > 0.5
        )
        if not self.usable:
            notes.append(
                "the telemetry carries no usable boot time: the log's own stamps are used as "
                "the vehicle clock (rate 1)"
            )
            self.v = w.copy()
            self.offsets = w - v if v.size else np.zeros(0)
            self.rate = 1.0
            return
        # a reboot (the clock going back by more than 1 s) starts a new stretch, 1000 s later
        offsets = np.zeros(v.size)
        offset, vmax = 0.0, v[0]
        for i in range(1, v.size):
            if v[i] < vmax - 1.0:
                offset += vmax - v[i] + 1000.0
                vmax = v[i]
                self.resets += 1
            vmax = max(vmax, v[i])
            offsets[i] = offset
        if self.resets:
            notes.append(
                f"the vehicle clock went back {self.resets} time(s) (reboot): separate stretches"
            )
        self.offsets = offsets
        self.v = np.maximum.accumulate(v + offsets)
        # vehicle seconds per wall second over the log (jumps at reboots left out)
        dv, dw = np.diff(self.v), np.diff(w)
        ok = (dv >= 0) & (dv < 100.0) & (dw >= 0)
        sw = float(dw[ok].sum())
        rate = float(dv[ok].sum()) / sw if sw > 0.2 else 1.0
        self.rate = float(min(max(rate, 0.01), 1000.0)) if rate > 0 else 1.0

    def _index(self, wall: Array) -> Array:
        return np.clip(np.searchsorted(self.w, wall, side="right") - 1, 0, self.w.size - 1)

    def to_vehicle(self, wall: Array) -> Array:
        """Vehicle time at recorder wall times: the newest telemetry before + rate * elapsed."""
        ww = np.asarray(wall, dtype=float)
        if self.w.size == 0:
            return ww.copy()
        i = self._index(ww)
        return self.v[i] + self.rate * (ww - self.w[i])

    def own_time(self, wall: Array, boot_s: Array) -> Array:
        """A telemetry message's own boot time on the continuous clock (its stretch's offset)."""
        if not self.usable:
            return self.to_vehicle(wall)
        b = np.asarray(boot_s, dtype=float)
        if not self.resets:
            return b.copy()
        return b + self.offsets[self._index(np.asarray(wall, dtype=float))]


__all__ = ["VehicleClock"]
