"""Tracking on the real autopilot: the dead-time-compensated NMPC flown through the bridge on
ArduCopter SITL (marker ``sitl``), checked against the offline simulation of the same vehicle
file and dead time (issue 9, items 4 and 5).

Per flight: exit 0, no holds and no controller fallbacks (but at most one in the saturated
start, see ``check_tracking``); tail RMSE within 2x + 2 cm of the
offline simulation (the plant there is the vehicle file itself: first order per axis with its
dead times, no wind, no noise; SITL adds what the file does not say: acceleration and jerk
limits, attitude dynamics, a step-size dependent response); the heading within 20 degrees of the
reference yaw over the tail; every setpoint velocity + yaw rate only and within the input scale.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from sitl_support import arducopter_sitl, fly_cli, px4_sitl, sent_setpoints

from bridge import setpoint as sp
from bridge.flight import Flight, FlyOptions
from rti_nmpc import load_vehicle, wrap_angle
from sim.log import SimLog
from sim.metrics import compute_metrics
from sim.plant import PlantConfig
from sim.simulation import run

pytestmark = [pytest.mark.sitl, pytest.mark.usefixtures("sitl_dir")]

SPEEDUP = 10.0
VEHICLE = "arducopter-sitl"


def _args(connect: str, scenario: str, vehicle: str, tmp: Path, *extra: str) -> list[str]:
    """``fly`` arguments: the JSON into ``tmp/flight.json``; ``--log`` (in ``extra``) gets
    ``tmp/log``."""
    more = [a if a != "--log" else f"--log={tmp / 'log'}" for a in extra]
    return [
        *("--connect", connect, "--scenario", scenario, "--vehicle", vehicle),
        *("--json", str(tmp / "flight.json"), *more),
    ]


def offline_metrics(scenario: str, vehicle: str) -> dict:
    """The offline run of what ``fly --scenario S --vehicle V`` flies, the plant being V."""
    sc = Flight(FlyOptions(connect="udpout:127.0.0.1:9", scenario=scenario, vehicle=vehicle)).sc
    veh = load_vehicle(vehicle)
    sc = replace(sc, plant=PlantConfig(vehicle=veh, gain_error=1.0, substeps=10))
    return compute_metrics(run(sc))


def check_tracking(tmp: Path, scenario: str, off: dict) -> dict:
    doc = json.loads((tmp / "flight.json").read_text())
    m, fl = doc["metrics"], doc["flight"]
    assert fl["exit_code"] == 0
    assert fl["loop"]["hold_samples"] == 0
    assert m["rmse_pos_tail_m"] <= 2.0 * off["rmse_pos_tail_m"] + 0.02, (m, off)
    log = SimLog.load(tmp / "log" / f"{scenario}-flight.npz")
    # no controller fallback, except at most one in the saturated start: there, in about one
    # circle flight in four, one QP stops at OSQP's 4000-iteration cap with a primal residual
    # above inexact_prim_res and the step flies the bounded fallback (saturated h, kept on
    # (1d)); offline the same start needs at most 400-800 iterations (issue 13's worst case)
    t_fb = log.t[log.fallback != "none"] - log.t[0]
    assert t_fb.size <= 1 and np.all(t_fb < 3.0), (t_fb, log.status[log.fallback != "none"])
    tail = log.t >= log.t[0] + 0.75 * (log.t[-1] - log.t[0])
    yaw_err = np.degrees(np.abs(wrap_angle(log.state[tail, 3] - log.reference[tail, 3])))
    assert float(yaw_err.max()) <= 20.0
    scale = load_vehicle(VEHICLE).input_scale
    sps = sent_setpoints(tmp / "log" / f"{scenario}-flight.tlog")
    assert len(sps) >= 0.95 * len(log)
    for _, s in sps:
        assert s.type_mask == sp.TYPE_MASK_VELOCITY_YAW_RATE
        assert math.hypot(s.vx, s.vy) <= math.hypot(scale[0], scale[1]) * (1 + 1e-6)
        assert abs(s.vz) <= scale[2] * (1 + 1e-6) and abs(s.yaw_rate) <= scale[3] * (1 + 1e-6)
    return m


@pytest.mark.parametrize("scenario", ["circle", "lemniscate"])
def test_compensated_nmpc_tracks_on_arducopter_like_offline(scenario, tmp_path):
    off = offline_metrics(scenario, VEHICLE)
    with arducopter_sitl(SPEEDUP) as ac:
        res = fly_cli(_args(ac.serial0, scenario, VEHICLE, tmp_path, "--log"), timeout_s=180)
    assert res.returncode == 0, res.output[-3000:]
    m = check_tracking(tmp_path, scenario, off)
    assert m["saturation_fraction"] <= 0.10
    print(
        f"{scenario}: SITL tail {m['rmse_pos_tail_m']:.4f} m (offline {off['rmse_pos_tail_m']:.4f}),"
        f" saturation {m['saturation_fraction']:.3f}, converged {m['converge_time_s']} s,"
        f" {res.wall_s:.1f} s wall"
    )


def _fly_compare(scenario: str, tmp: Path) -> dict[str, dict]:
    with arducopter_sitl(SPEEDUP) as ac:
        res = fly_cli(_args(ac.serial0, scenario, VEHICLE, tmp, "--compare"), timeout_s=300)
    assert res.returncode == 0, res.output[-3000:]
    doc = json.loads((tmp / "flight.json").read_text())
    assert doc["source"] == "mavlink"
    rows = {r["label"]: r["metrics"] for r in doc["runs"]}
    print(res.output[res.output.find("| run") :])
    return rows


def test_paper_claims_on_the_autopilot_circle_nmpc_converges_before_lbsc(tmp_path):
    rows = _fly_compare("circle", tmp_path)
    nmpc, lbsc = rows["NMPC N=7"], rows["LBSC"]
    assert nmpc["converge_time_s"] is not None and lbsc["converge_time_s"] is not None
    assert nmpc["converge_time_s"] < lbsc["converge_time_s"]
    assert nmpc["rmse_pos_tail_m"] < lbsc["rmse_pos_tail_m"]
    assert max(nmpc["max_abs_u"], lbsc["max_abs_u"]) <= 1.0 + 1e-9


def test_paper_claims_on_the_autopilot_gap_obstacle_cost_avoids_the_collision(tmp_path):
    rows = _fly_compare("gap", tmp_path)
    for v_t in ("0.3", "0.6"):
        assert not rows[f"v_t={v_t} with obstacle cost"]["collided"]
        assert rows[f"v_t={v_t} with obstacle cost"]["min_obstacle_clearance_m"] > 0.0
    assert rows["v_t=0.6 without obstacle cost"]["collided"]


@pytest.mark.usefixtures("px4_dir")
def test_px4_circle_with_the_identified_file_does_not_limit_cycle(tmp_path):
    """PX4 SIH (real time: 30 s of circle) with the file fitted on it (rti_nmpc/vehicles/
    px4-sih.toml): no chattering limit cycle (before the dead-time work: 78-84 % saturated, u and
    v flipping between +-1). Its vehicle drifts at 0.1-0.3 m/s under zero-velocity setpoints,
    and its position estimate wanders (by metres over a 40 s step test), which no model of ours
    includes: the tail bound only catches a divergence (measured 0.08-0.22 m, the larger with a
    steady 0.2 m offset in z; the disturbance estimate of issue 10 is what removes it)."""
    with px4_sitl() as px:
        args = _args(px.offboard, "circle", "px4-sih", tmp_path, "--log", "--duration", "30")
        res = fly_cli(args, timeout_s=240)
    assert res.returncode == 0, res.output[-3000:]
    doc = json.loads((tmp_path / "flight.json").read_text())
    m, fl = doc["metrics"], doc["flight"]
    assert fl["dialect"] == "px4" and fl["loop"]["hold_samples"] == 0
    assert m["fallback_steps"] <= 1  # as check_tracking: at most one, in the saturated start
    assert m["saturation_fraction"] <= 0.15
    assert m["rmse_pos_tail_m"] <= 0.35
    log = SimLog.load(tmp_path / "log" / "circle-flight.npz")
    assert float(np.abs(np.diff(log.input[:, :2], axis=0)).mean()) < 0.2  # no +-1 flipping
    for _, s in sent_setpoints(tmp_path / "log" / "circle-flight.tlog"):
        assert s.type_mask == sp.TYPE_MASK_VELOCITY_YAW_RATE
    print(
        f"px4 circle: tail {m['rmse_pos_tail_m']:.4f} m, saturation {m['saturation_fraction']:.3f}"
    )


def test_the_whole_user_path_identify_then_fly_with_that_file(tmp_path):
    """identify --connect (step test) -> vehicle file -> fly the circle with it, on the same
    SITL vehicle: the file's dead time is what the controller compensates."""
    from test_sitl_identify import run_identify

    veh_file = tmp_path / "my-quad.toml"
    with arducopter_sitl(SPEEDUP) as ac:
        code, text = run_identify(
            ["--connect", ac.serial0, "--vehicle", VEHICLE, "--amplitude", "0.5"]
            + ["--out", str(veh_file)],
            timeout_s=150.0,
        )
        assert code == 0, text[-3000:]
        fitted = load_vehicle(str(veh_file))
        assert min(fitted.delays) >= 0.15 and max(fitted.delays) <= 0.35  # SITL: 0.17-0.25 s
        res = fly_cli(_args(ac.serial0, "circle", str(veh_file), tmp_path, "--log"), timeout_s=180)
    assert res.returncode == 0, res.output[-3000:]
    off = offline_metrics("circle", str(veh_file))
    m = check_tracking(tmp_path, "circle", off)
    assert m["saturation_fraction"] <= 0.10
    print(f"identified {fitted.delays} s; circle tail {m['rmse_pos_tail_m']:.4f} m")
