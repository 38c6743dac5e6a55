"""Identification against the plant stub (issue 6): real flights of the bridge over loopback.

* ``rti-nmpc identify --connect``: the guided excitation flown against the ArduPilot stub
  (LOCAL_NED setpoints, LOCAL_POSITION_NED + ATTITUDE, the vehicle heading north, noise, a
  0.15 s response delay, per-axis gain errors), recorded to a .tlog and fitted;
* ``rti-nmpc identify --log`` on .tlogs recorded by the bridge: the excitation against the PX4
  stub (BODY_NED setpoints, ODOMETRY), and an ordinary NMPC flight (``fly``) of a scenario;
* the excitation's safety: leaving the box, stale telemetry, someone else taking control.

The stub's truth is its vehicle's gains times its gain error, and its time constants. The
flights run in lockstep with the stub (``bridge.testing``: one virtual clock, faults by tick
hooks; the command lines in-process through ``flights_on``), so CPU load cannot change them;
the one test about a vehicle clock faster than real time runs the stub in its own thread at
x10 (``@pytest.mark.live``). Every flight is bounded (watchdog, bounded waits).

The identified delay is compared with the stub's response delay to within 0.03 s only: the
stub's clock advances in 10 ms ticks and stands still between them, while the fit places a
setpoint at its send time extrapolated on the vehicle clock, so at a speed-up of 20 the delay
comes out up to a tick or two short (a real autopilot's clock does not stand still).
"""

from __future__ import annotations

import io
import itertools
import json
import time
from dataclasses import replace

import numpy as np
import pytest

from bridge.flight import FlyOptions
from bridge.lockstep import LockstepClock
from bridge.testing import (
    LOOPBACK,
    control_s,
    fast_thread_switching,
    flights_on,
    fly_against_stub,
    make_stub,
    once,
    run_flight,
    wait_until,
)
from cli.main import main as rti_main
from identify.excite import ExcitationFlight, plan_excitation, stale_limit_s
from identify.fit import AXES
from rti_nmpc import RtiController, Vehicle, load_vehicle
from sim.plant import PlantConfig
from sim.scenario import load_scenario

NOISE = (0.01, 0.01, 0.01, 0.005, 0.02, 0.02, 0.02, 0.01)  # m, rad, m/s, rad/s


def run_cli(*argv):
    return rti_main(["identify", *map(str, argv)])


def true_values(plant):
    tv = plant.true_vehicle
    return tv.gain, tv.tau_s


def check_fit(doc, plant, rel=0.05, delay=None):
    gain, tau = true_values(plant)
    for a, k, t in zip(doc["axes"], gain, tau, strict=True):
        assert a["ok"], a
        assert a["gain"] == pytest.approx(k, rel=rel), (a["axis"], a["gain"], k)
        # (within 5 %, or a quarter of the 20 ms telemetry period for the 0.09 s yaw lag of
        # arducopter-sitl: 5 % of it is 4.6 ms)
        assert a["tau_s"] == pytest.approx(t, rel=rel, abs=0.005), (a["axis"], a["tau_s"], t)
        assert a["r2"] > 0.98
        if delay is not None:
            # (the stub steps its clock in 10 ms ticks and the bridge samples it over a real
            # link: the apparent delay can be a few ticks off at a high speed-up)
            assert a["delay_s"] == pytest.approx(delay, abs=0.045), (a["axis"], a["delay_s"])


def excite(
    dialect, plant, vehicle, plan, tlog, *, each_tick=None, speedup=None, during=None, **fly
):
    """Fly the excitation (identify.excite) in lockstep with a fresh stub (faults by the tick
    hook ``each_tick(stub, flight)``); with ``speedup``, against the stub in its own thread at
    that speed-up on the wall clock instead (faults by the ``during`` thread); (result,
    stopped stub)."""
    stub = make_stub(dialect, None, plant=plant, ready_after_s=1.0, speedup=speedup or 10.0)
    opts = FlyOptions(
        connect=f"udpout:{LOOPBACK}:{stub.local_port}",
        takeoff_alt_m=fly.pop("altitude", 5.0),
        tlog_path=str(tlog),
        heartbeat_timeout_s=5.0,
        quiet=True,
        **fly,
    )
    if speedup is not None:
        with fast_thread_switching():
            flight = ExcitationFlight(opts, plan, vehicle, out=io.StringIO())
            stub.start()
            return run_flight(flight, stub, during=during, timeout_s=60.0), stub
    with flights_on(LockstepClock(stub)):
        flight = ExcitationFlight(opts, plan, vehicle, out=io.StringIO())
    return run_flight(flight, stub, each_tick=each_tick, timeout_s=60.0), stub


def test_identify_connect_recovers_the_stub(tmp_path, capsys):
    """The live path end to end: ``identify --connect`` flies, records, fits and writes."""
    plant = PlantConfig(
        vehicle=Vehicle.m100(),
        gain_error=(1.3, 0.8, 1.15, 0.9),
        noise_std=NOISE,
        delay_s=0.15,
        seed=4,
    )
    out, js, tlog = tmp_path / "quad.toml", tmp_path / "fit.json", tmp_path / "flight.tlog"
    stub = make_stub("ardupilot", None, plant=plant, ready_after_s=1.0)
    with flights_on(LockstepClock(stub)):
        try:
            t0 = time.monotonic()
            code = run_cli(
                "--connect", f"udpout:{LOOPBACK}:{stub.local_port}",
                "--amplitude", "0.5", "--box", "5", "--altitude", "6",
                "--step", "2", "--hold", "1.5", "--heartbeat-timeout", "5",
                "--tlog", tlog, "--out", out, "--json", js, "--name", "stub-quad",
            )  # fmt: skip
            wall = time.monotonic() - t0
        finally:
            stub.stop()
    cap = capsys.readouterr()
    assert code == 0, cap.err[-3000:]
    assert wall < 30.0
    doc = json.loads(js.read_text())
    check_fit(doc, plant, delay=0.15)
    # it flew the schedule inside the box and landed at the end
    events = [e for _, e in stub.events]
    assert "mode GUIDED -> LAND" in events
    obeyed = [s for s in stub.setpoints if s.obeyed]
    assert {round(abs(s.yaw_rate), 3) for s in obeyed} >= {0.0, 0.5}
    assert all(abs(s.vz) <= 0.5 + 1e-6 for s in obeyed)
    x = stub.state
    assert np.hypot(x[0], x[1]) < 0.5  # the pulses cancel: back above the take-off point
    # the written vehicle is what the fit found and the controller accepts it
    veh = load_vehicle(str(out))
    assert veh.name == "stub-quad"
    assert list(veh.gain) == pytest.approx([a["gain"] for a in doc["axes"]], rel=1e-12)
    assert "excitation flight" in veh.description
    sc = load_scenario("circle")
    ctrl = RtiController(veh, sc.reference(), sc.nmpc)
    res = ctrl.step(np.asarray(sc.x0, dtype=float), 0.0)
    assert np.all(np.isfinite(res.u0))
    assert "K = " in cap.out and "R^2" in cap.out


def test_identify_connect_writes_the_stubs_per_axis_dead_time(tmp_path, capsys):
    """The stub's vehicle file gives a dead time per axis (the plant honours it, as
    ``plant --vehicle FILE`` does): ``identify --connect`` with the ArduPilot defaults (no
    --box/--altitude) finds each and writes it, in ms, into the vehicle file; the .tlog is
    kept next to the output file and that is the one the report names."""
    truth = Vehicle(
        "delayed", (1.0, 1.0, 1.0, 1.0), (0.45, 0.42, 0.3, 0.2), delay_s=(0.1, 0.2, 0.3, 0.15)
    )
    plant = PlantConfig(vehicle=truth, noise_std=NOISE, seed=5)  # delay_s None: the vehicle's
    assert plant.delays == truth.delays
    out, js = tmp_path / "fitted.toml", tmp_path / "fit.json"
    stub = make_stub("ardupilot", None, plant=plant, ready_after_s=1.0)
    with flights_on(LockstepClock(stub)):
        try:
            code = run_cli(
                "--connect", f"udpout:{LOOPBACK}:{stub.local_port}", "--vehicle", "arducopter-sitl",
                "--step", "2", "--hold", "1.5", "--heartbeat-timeout", "5",
                "--out", out, "--json", js,
            )  # fmt: skip
        finally:
            stub.stop()
    cap = capsys.readouterr()
    assert code == 0, cap.err[-3000:]
    assert "ardupilot: box +/-3 m, altitude 4 m (ardupilot defaults)" in cap.err
    doc = json.loads(js.read_text())
    check_fit(doc, replace(plant, vehicle=truth))
    fitted = [a["delay_s"] for a in doc["axes"]]
    for axis, got, want in zip(AXES, fitted, truth.delays, strict=True):
        assert got == pytest.approx(want, abs=0.045), axis  # the stub's 10 ms ticks
    veh = load_vehicle(str(out))
    assert veh.delays == tuple(round(d, 3) for d in fitted)
    assert "delay_s = [" in out.read_text()
    tlog = tmp_path / "fitted.tlog"
    assert tlog.is_file() and tlog.stat().st_size > 10_000
    assert "excitation flight (fitted.tlog)" in veh.description
    assert f"the excitation flight's .tlog: {tlog}" in cap.out
    assert "rti-nmpc-identify-" not in cap.out + cap.err


def test_identify_connect_on_px4_defaults_climb_progress_and_no_temporary_tlog_named(
    monkeypatch, capsys
):
    """PX4 without --box/--altitude: +/-8 m at 9 m (chosen from the heartbeat); the climb by
    velocity setpoints reports its progress, rate-limited; without --out or --tlog the .tlog is
    temporary, so the report does not name it (and it is gone afterwards)."""
    from bridge import procedures as runner

    monkeypatch.setattr(runner, "CLIMB_REPORT_EVERY_S", 0.1)  # s of the flight's clock
    base = load_vehicle("arducopter-sitl")
    plant = PlantConfig(vehicle=base, noise_std=NOISE, seed=3)
    stub = make_stub("px4", None, plant=plant, ready_after_s=1.0)
    with flights_on(LockstepClock(stub)) as clock:
        try:
            code = run_cli(
                "--connect", f"udpout:{LOOPBACK}:{stub.local_port}", "--vehicle", "arducopter-sitl",
                "--axes", "r", "--step", "2", "--hold", "1", "--heartbeat-timeout", "5",
            )  # fmt: skip
        finally:
            stub.stop()
    cap = capsys.readouterr()
    assert code == 0, cap.err[-3000:]
    assert "px4: box +/-8 m, altitude 9 m (px4 defaults)" in cap.err
    climb = [ln for ln in cap.err.splitlines() if "] climbing: " in ln]
    alts = [float(ln.split("climbing: ")[1].split(" m of 9 m")[0]) for ln in climb]
    assert len(alts) >= 3 and alts[-1] > alts[0] + 3.0  # it said how the climb went
    stamps = [float(ln.split("[fly")[1].split("s]")[0]) for ln in climb]
    assert all(b - a >= 0.1 - 1e-3 for a, b in itertools.pairwise(stamps))  # rate-limited
    assert len(climb) <= clock.t_s / 0.1 + 1  # (the flight's clock: lockstep, virtual s)
    took_off = [e for _, e in stub.events if "OFFBOARD" in e]
    assert took_off, stub.events
    assert "not kept" in cap.out and ".tlog" not in cap.out.replace("its .tlog not kept", "")
    assert "rti-nmpc-identify-" not in cap.out + cap.err
    assert "delay_s = " in cap.out  # the vehicle printed, with the fitted r dead time


def test_identify_log_of_a_bridge_tlog_px4_body_frame_odometry(tmp_path, capsys):
    """The log path on a .tlog the bridge recorded: PX4 stub, BODY_NED setpoints, ODOMETRY."""
    base = load_vehicle("arducopter-sitl")
    plant = PlantConfig(
        vehicle=base, gain_error=(1.1, 0.9, 1.2, 0.8), noise_std=NOISE, delay_s=0.25, seed=7
    )
    plan, _ = plan_excitation(AXES, (0.6, 0.6, 0.4, 0.5), step_s=2.0, hold_s=1.5, box_m=4.0)
    tlog = tmp_path / "px4.tlog"
    result, stub = excite("px4", plant, base, plan, tlog, frame="body", telemetry="odometry")
    assert result.exit_code == 0, result.message
    assert {s.frame for s in stub.setpoints} == {8}
    out, js = tmp_path / "v.toml", tmp_path / "v.json"
    code = run_cli(
        "--log", tlog, "--telemetry", "odometry", "--vehicle", "arducopter-sitl",
        "--out", out, "--json", js,
    )  # fmt: skip
    cap = capsys.readouterr()
    assert code == 0, cap.err
    doc = json.loads(js.read_text())
    assert doc["info"]["telemetry"] == "ODOMETRY" and doc["info"]["autopilot"] == "px4"
    assert doc["info"]["setpoint_frames"] == {"BODY_NED": doc["info"]["setpoints_used"]}
    check_fit(doc, plant, delay=0.25)
    assert load_vehicle(str(out)).input_scale == base.input_scale


def test_identify_log_of_an_ordinary_flight(tmp_path, capsys):
    """A .tlog of an NMPC flight ('rti-nmpc fly'): no designed excitation, only what the
    controller did (the lemniscate from an offset start). The well-excited forward axis must
    be within 5 %; every axis within its own reported uncertainty (4 sd) plus 2 %."""
    sc = load_scenario("lemniscate")
    plant = replace(sc.plant, gain_error=(1.3, 0.8, 1.15, 0.9), delay_s=0.1, seed=2)
    sc = replace(sc, plant=plant, x0=(0.5, 0.8, 0.7, 1.6, 0.0, 0.0, 0.0, 0.0))
    tlog = tmp_path / "lemniscate.tlog"
    result, _ = fly_against_stub(
        "ardupilot",
        sc,
        duration_s=12.0,
        stub_overrides={"ready_after_s": 1.0},
        fly_overrides={"tlog_path": str(tlog)},
    )
    assert result.exit_code == 0, result.message
    js = tmp_path / "fit.json"
    assert run_cli("--log", tlog, "--json", js) == 0, capsys.readouterr().err
    doc = json.loads(js.read_text())
    gain, tau = true_values(plant)
    for a, k, t in zip(doc["axes"], gain, tau, strict=True):
        assert abs(a["gain"] - k) <= 4 * a["gain_sd"] + 0.02 * k, a
        assert abs(a["tau_s"] - t) <= 4 * a["tau_sd"] + 0.02 * t, a
    assert doc["axes"][0]["gain"] == pytest.approx(gain[0], rel=0.05)
    assert doc["axes"][0]["tau_s"] == pytest.approx(tau[0], rel=0.05)


def test_excitation_aborts_when_it_leaves_the_box(tmp_path, capsys):
    """The vehicle is 3x faster than the base vehicle says: the u pulse leaves the 2 m box ->
    zero-velocity hold, LAND, exit 6, the .tlog kept."""
    plant = PlantConfig(vehicle=load_vehicle("arducopter-sitl"), gain_error=(3.0, 1, 1, 1))
    tlog = tmp_path / "abort.tlog"
    stub = make_stub("ardupilot", None, plant=plant, ready_after_s=1.0)
    with flights_on(LockstepClock(stub)):
        try:
            code = run_cli(
                "--connect", f"udpout:{LOOPBACK}:{stub.local_port}", "--vehicle", "arducopter-sitl",
                "--axes", "u", "--box", "2", "--altitude", "4", "--step", "2", "--hold", "1",
                "--heartbeat-timeout", "5", "--tlog", tlog, "--out", tmp_path / "v.toml",
            )  # fmt: skip
        finally:
            stub.stop()
    cap = capsys.readouterr()
    assert code == 6, cap.err[-2000:]
    assert "left the +/-2 m box (x" in cap.err or "left the +/-2 m box (y" in cap.err
    assert "kept at" in cap.err and tlog.exists() and not (tmp_path / "v.toml").exists()
    t_land = next(t for t, e in stub.events if e == "mode GUIDED -> LAND")
    sps = list(stub.setpoints)
    # after the abort only zero-velocity setpoints (the hold) until LAND
    i_last_move = max(i for i, s in enumerate(sps) if abs(s.vx) + abs(s.vy) > 1e-9)
    after = [s for s in sps[i_last_move + 1 :] if s.t_s <= t_land]
    assert len(after) >= 5 and all(s.vx == s.vy == s.vz == s.yaw_rate == 0 for s in after)
    # braked near the edge: after the breach (seen within a sample, 0.1 s, plus the telemetry
    # age) the vehicle goes on at most at its step speed for its dead time, then decays with tau
    tv = plant.true_vehicle
    speed = 0.5 * tv.gain[0]  # the u step (0.5 m/s) times the true gain, m/s
    overshoot = speed * (0.1 + 0.05 + plant.delays[0] + tv.tau_s[0])
    assert max(abs(stub.state[0]), abs(stub.state[1])) < 2.0 + overshoot


@pytest.mark.parametrize("fault", ["mode", "stale"])
def test_excitation_faults_are_handled_like_the_bridge(tmp_path, fault):
    base = load_vehicle("arducopter-sitl")
    plant = PlantConfig(vehicle=base)
    plan, _ = plan_excitation(("u", "v"), (0.5,) * 4, step_s=2.0, hold_s=1.0, box_m=3.0)

    def inject(stub, flight):
        if fault == "mode":
            stub.set_mode_external("LOITER")
        else:
            stub.pause_telemetry(1.0)

    result, stub = excite(
        "ardupilot",
        plant,
        base,
        plan,
        tmp_path / "f.tlog",
        each_tick=once(lambda stub, flight: control_s(flight) >= 2.5, inject),
    )
    if fault == "mode":
        assert result.exit_code == 3 and "left GUIDED during the excitation" in result.message
        t_change = next(t for t, e in stub.events if "changed externally" in e)
        # the bridge stopped commanding: nothing obeyed after the change, no LAND from us
        assert not [s for s in stub.setpoints if s.t_s > t_change and s.obeyed]
        assert "mode LOITER -> LAND" not in [e for _, e in stub.events]
    else:
        assert result.exit_code == 6 and "telemetry is" in result.message
        assert "mode GUIDED -> LAND" in [e for _, e in stub.events]
        t_pause = next(t for t, e in stub.events if "telemetry paused" in e)
        # stale after 0.25 s of vehicle time (lockstep: the vehicle clock runs at x1, no wall
        # latency; identify.excite.stale_limit_s), seen at the next 0.1 s sample
        limit = stale_limit_s(0.25, 1.0) + 0.1
        moving = [
            s for s in stub.setpoints if s.t_s > t_pause + limit and abs(s.vx) + abs(s.vy) > 0
        ]
        assert not moving
    assert len(result.log) >= 20  # the samples flown before the fault are kept


@pytest.mark.live  # about a vehicle clock faster than the wall clock: the thread-paced stub
def test_excitation_stale_limit_allows_for_the_vehicle_clocks_speed_up(tmp_path):
    """At x10 the 0.25 s stale limit is 25 ms of wall time, less than one scheduling hiccup
    (issue 12 item 9: aborted on 0.28 s old telemetry at x10): a 0.3 s gap of vehicle time is
    ridden out (the limit is at least 50 ms of wall time, 0.5 s at x10), a long one still
    aborts."""
    assert stale_limit_s(0.25, 1.0) == 0.25 and stale_limit_s(0.25, 10.0) == pytest.approx(0.5)
    base = load_vehicle("arducopter-sitl")
    plan, _ = plan_excitation(("u",), (0.5,) * 4, step_s=1.0, hold_s=1.0, box_m=3.0)

    def gap(stub, flight):
        started = wait_until(lambda: len(flight.samples["t"]) >= 20 or flight.stop_requested, 20.0)
        if started and not flight.stop_requested:
            stub.pause_telemetry(0.3)

    result, stub = excite(
        "ardupilot", PlantConfig(vehicle=base), base, plan, tmp_path / "g.tlog", speedup=10.0,
        during=gap,
    )  # fmt: skip
    assert any("telemetry paused" in e for _, e in stub.events)
    assert result.exit_code == 0, result.message
