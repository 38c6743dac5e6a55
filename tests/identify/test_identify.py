"""Identification (issue 6): the fit, the log readers, the degenerate logs and the CLI.

Everything here is in-process and fast: the fit on simulated data, synthetic MAVLink .tlogs
written with pymavlink (a simulated vehicle "flown" by the excitation schedule, with noise,
delay, a yawed heading and per-axis gains, so mixing up frames or axes changes the numbers),
our .npz/.csv logs, and ``rti-nmpc identify`` end to end. The flights against the plant stub
(live ``--connect`` and a bridge-recorded .tlog) are in ``test_identify_live.py``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import struct
from dataclasses import replace

import numpy as np
import pytest

from bridge import dialect as dl
from bridge import frames
from bridge import setpoint as sp
from bridge.mavlink_io import mavutil_v2
from cli.main import main as rti_main
from identify import cli as identify_cli
from identify import connect as identify_connect
from identify.excite import plan_excitation
from identify.fit import AXES, FitSettings, fit_axis
from identify.logs import LogError, read_any, resample
from rti_nmpc import Reference, RtiController, Vehicle, load_vehicle
from rti_nmpc.paths import Circle
from sim.log import LogRecorder
from sim.plant import Plant, PlantConfig

# a vehicle whose axes all differ, so a frame or axis mix-up changes the identified numbers
TRUE = Vehicle("truth", (1.25, 0.85, 1.1, 0.7), (0.8, 0.55, 0.4, 0.25))
NOISE = (0.01, 0.01, 0.01, 0.005, 0.02, 0.02, 0.02, 0.01)
DELAY = 0.2


# -- helpers -----------------------------------------------------------------------------------
def exact_response(u, dt, k, tau, delay, v0=0.0):
    """Exact first-order response at t_k to the zero-order-hold input u[k] delayed by `delay`."""
    n = u.size
    y = np.empty(n)
    v = v0
    for i in range(n):
        y[i] = v
        t_a, t_b = i * dt, (i + 1) * dt
        # the delayed input changes at j dt + delay: at most once inside [t_a, t_b)
        t_sw = math.ceil((t_a - delay) / dt - 1e-9) * dt + delay
        cuts = [t_a, t_sw, t_b] if t_a + 1e-12 < t_sw < t_b - 1e-12 else [t_a, t_b]
        for a, b in itertools.pairwise(cuts):
            j = math.floor(((a + b) / 2 - delay) / dt)
            ud = u[j] if 0 <= j < n else 0.0
            v = k * ud + (v - k * ud) * math.exp(-(b - a) / tau)
    return y


def steps(n, dt, period_s=6.0, amp=0.5):
    t = np.arange(n) * dt
    ph = t % period_s
    return np.where(
        ph < period_s / 4, amp, np.where((ph >= period_s / 2) & (ph < 0.75 * period_s), -amp, 0.0)
    )


def arx_fit(u, y, delay_samples):
    """The naive one-step (equation-error) regression y[k+1] = a y[k] + b u[k-d]."""
    d = delay_samples
    yk, yk1, uk = y[d:-1], y[d + 1 :], u[: y.size - 1 - d]
    (a, b), *_ = np.linalg.lstsq(np.column_stack([yk, uk]), yk1, rcond=None)
    return b / (1 - a), -0.02 / math.log(a)


class TlogWriter:
    """A .tlog (8-byte big-endian microseconds + frame) written with pymavlink encoders."""

    def __init__(self, path):
        mavutil = mavutil_v2()
        self.fh = open(path, "wb")  # noqa: SIM115 (closed by close())
        self.mav = {}
        self._mavlink = mavutil.mavlink

    def link(self, sysid, compid):
        key = (sysid, compid)
        if key not in self.mav:
            self.mav[key] = self._mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        return self.mav[key]

    def write(self, wall_s, mav, msg):
        self.fh.write(struct.pack(">Q", int(wall_s * 1e6)) + msg.pack(mav))

    def close(self):
        self.fh.close()


def synth_tlog(
    path,
    *,
    vehicle=TRUE,
    noise=NOISE,
    delay=DELAY,
    frame="local",
    telemetry="position",
    type_mask=sp.TYPE_MASK_VELOCITY_YAW_RATE,
    axes=AXES,
    amplitude=(0.5, 0.5, 0.5, 0.5),
    yaw0=1.0,
    mode="GUIDED",
    setpoints="sent",
    telemetry_gap=None,
    setpoint_gap=None,
    second_vehicle=False,
    sysid=1,
    seed=0,
    step_s=1.5,
    hold_s=1.0,
):
    """Simulate an ArduCopter-like vehicle flying the excitation and write what a GCS records.

    The "autopilot" turns each LOCAL_NED setpoint into a body command with its *true* yaw
    (the client rotated it with its *measured* yaw); the plant (sim.plant.Plant) adds the delay
    and the measurement noise. Returns the true vehicle."""
    plan, _ = plan_excitation(axes, amplitude, step_s=step_s, hold_s=hold_s, box_m=50.0)
    plant = Plant(
        PlantConfig(vehicle=vehicle, noise_std=noise, delay_s=delay, seed=seed, substeps=5),
        (0.0, 0.0, 5.0, yaw0, 0.0, 0.0, 0.0, 0.0),
        0.1,
    )
    w = TlogWriter(path)
    veh = w.link(sysid, 1)
    gcs = w.link(255 if sysid != 255 else 254, 190)
    other = w.link(7, 1)
    wall0 = 1.7e9
    t_start, phys_dt = 2.0, 0.02  # a tick per telemetry sample (50 Hz)
    t_end = t_start + plan.duration_s + 1.0
    mode_num = dl.COPTER_MODES[mode]
    tick = 0
    x_meas = plant.measure()
    while tick * phys_dt <= t_end + 1e-9:
        t = round(tick * phys_dt, 6)
        wall = wall0 + t
        if tick % 50 == 0:
            base = dl.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | dl.MAV_MODE_FLAG_SAFETY_ARMED
            w.write(wall, veh, veh.heartbeat_encode(2, 3, base, mode_num, 4))
            w.write(wall, gcs, gcs.heartbeat_encode(6, 8, 0, 0, 4))
            if second_vehicle:
                w.write(wall, other, other.heartbeat_encode(2, 3, base, mode_num, 4))
        gap = telemetry_gap is not None and telemetry_gap[0] <= t < telemetry_gap[1]
        if not gap:
            x_meas = plant.measure()
            tel = frames.ned_from_state(x_meas)
            tbm = round(t * 1000)
            if telemetry == "position":
                w.write(
                    wall, veh, veh.attitude_encode(tbm, 0, 0, tel.yaw_ned, 0, 0, tel.yawspeed_frd)
                )
                w.write(wall, veh, veh.local_position_ned_encode(tbm, *tel.pos_ned, *tel.vel_ned))
            else:
                q = frames.quaternion_from_yaw(tel.yaw_ned)
                fu, fv, fw, fr = frames.flu_to_frd(*(float(v) for v in x_meas[4:8]))
                cov = [math.nan] + [0.0] * 20
                w.write(
                    wall,
                    veh,
                    veh.odometry_encode(
                        round(t * 1e6), 1, 12, *tel.pos_ned, list(q), fu, fv, fw, 0, 0, fr, cov, cov
                    ),
                )
            if second_vehicle:
                w.write(wall, other, other.local_position_ned_encode(tbm, 0, 0, -5, 0, 0, 0))
                w.write(wall, other, other.attitude_encode(tbm, 0, 0, 0, 0, 0, 0))
        sp_gap = setpoint_gap is not None and setpoint_gap[0] <= t < setpoint_gap[1]
        if t_start - 1e-9 <= t and tick % 5 == 0 and not sp_gap and t <= t_start + plan.duration_s:
            cmd, _ = plan.command_at(t - t_start)
            fr = sp.FRAME_NAMES[frame]
            f = sp.velocity_setpoint(
                cmd, float(x_meas[3]), frame=fr, time_boot_ms=0, target_system=sysid
            )
            f = replace(f, type_mask=type_mask)
            if setpoints == "sent":
                w.write(wall + 0.001, gcs, sp.encode(gcs, f))
            elif setpoints == "reported":
                msg = veh.position_target_local_ned_encode(
                    round(t * 1000),
                    f.coordinate_frame,
                    f.type_mask,
                    0,
                    0,
                    0,
                    f.vx,
                    f.vy,
                    f.vz,
                    0,
                    0,
                    0,
                    0,
                    f.yaw_rate,
                )
                w.write(wall + 0.001, veh, msg)
            # the autopilot: decode with its true yaw, as the plant stub does
            dec = sp.decode_velocity(
                fr, type_mask, f.vx, f.vy, f.vz, f.yaw_rate, float(plant.state[3])
            )
            if dec.cmd_flu is not None and mode == "GUIDED":
                plant.command(dec.cmd_flu / np.asarray(vehicle.input_scale), t + 0.001)
        plant.advance(round((tick + 1) * phys_dt, 6))
        tick += 1
    w.close()
    return vehicle


def run_cli(*argv):
    return rti_main(["identify", *map(str, argv)])


def check_close(values, truth, rel, what=""):
    for name, got, want in zip(AXES, values, truth, strict=True):
        assert got == pytest.approx(want, rel=rel), f"{what} {name}: {got} vs {want}"


# -- the fit -----------------------------------------------------------------------------------
def test_exact_discretization_recovers_fractional_delay_without_noise():
    dt = 0.02
    u = steps(1500, dt)
    y = exact_response(u, dt, 1.3, 0.8, 0.233, v0=0.1)
    f = fit_axis("u", np.arange(u.size) * dt, u, y, dt)
    assert f.ok, f.reason
    assert f.gain == pytest.approx(1.3, rel=1e-5)
    assert f.tau_s == pytest.approx(0.8, rel=1e-5)
    assert f.delay_s == pytest.approx(0.233, abs=1e-4)  # between grid points (0.22, 0.24)
    assert f.r2 > 0.99999
    fixed = fit_axis("u", np.arange(u.size) * dt, u, y, dt, settings=FitSettings(delay_s=0.233))
    assert fixed.tau_s == pytest.approx(0.8, rel=1e-5) and math.isnan(fixed.delay_sd)


def test_output_error_is_unbiased_by_measurement_noise_where_arx_is_not():
    dt = 0.02
    u = steps(3000, dt)
    y0 = exact_response(u, dt, 1.3, 0.8, 0.1)
    errs = []
    for seed in range(3):
        y = y0 + np.random.default_rng(seed).normal(0.0, 0.05, y0.size)
        f = fit_axis("u", np.arange(u.size) * dt, u, y, dt)
        assert f.ok, f.reason
        assert f.gain == pytest.approx(1.3, rel=0.02) and f.tau_s == pytest.approx(0.8, rel=0.03)
        assert abs(f.tau_s - 0.8) < 4 * f.tau_sd + 1e-3  # the reported sd is honest
        errs.append(arx_fit(u, y, 5)[1] / 0.8 - 1)
    assert np.mean(errs) < -0.10  # the one-step regression underestimates tau badly here


def test_refuses_axes_without_excitation():
    dt = 0.02
    t = np.arange(2000) * dt
    rng = np.random.default_rng(1)
    noise = rng.normal(0, 0.01, t.size)
    still = fit_axis("v", t, np.zeros(t.size), noise, dt)
    assert not still.ok and "too little excitation" in still.reason and "command" in still.reason
    const = fit_axis("v", t, np.full(t.size, 0.5), 0.6 + noise, dt)
    assert not const.ok and "too little excitation" in const.reason
    deaf = fit_axis("w", t, steps(t.size, dt), noise, dt)  # commanded, but nothing moved
    assert not deaf.ok and "measured w barely varies" in deaf.reason
    short = fit_axis(
        "r", t[:120], steps(120, dt, 1.0), exact_response(steps(120, dt, 1.0), dt, 1, 0.2, 0), dt
    )
    assert not short.ok and "too few samples" in short.reason
    gappy = steps(t.size, dt)
    gappy[::40] = np.nan  # never 1 s of known command in a row
    f = fit_axis("u", t, gappy, exact_response(steps(t.size, dt), dt, 1, 0.5, 0), dt)
    assert not f.ok and f.reason.startswith("no usable data")
    bad_sign = fit_axis(
        "u", t, steps(t.size, dt), -exact_response(steps(t.size, dt), dt, 1, 0.5, 0), dt
    )
    assert not bad_sign.ok and "not positive" in bad_sign.reason


# -- .tlog readers -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tlogs(tmp_path_factory):
    d = tmp_path_factory.mktemp("tlogs")
    out = {}
    for name, kw in {
        "local": {},
        "body": {"frame": "body", "seed": 1},
        "odometry": {"telemetry": "odometry", "seed": 2},
        "u_only": {"axes": ("u",), "seed": 3},
    }.items():
        out[name] = d / f"{name}.tlog"
        synth_tlog(out[name], **kw)
    return out


@pytest.mark.parametrize("name", ["local", "body", "odometry"])
def test_tlog_frames_and_telemetry_recover_each_axis(tlogs, name):
    data = resample(read_any(tlogs[name]))
    assert data.info["vehicle_system"] == 1 and data.info["autopilot"] == "ardupilot"
    assert data.dt == pytest.approx(0.02)
    from identify.fit import fit_all

    fits = fit_all(data)
    for f in fits:
        assert f.ok, f"{name} {f.axis}: {f.reason}"
    check_close([f.gain for f in fits], TRUE.gain, 0.03, name)
    check_close([f.tau_s for f in fits], TRUE.tau_s, 0.05, name)
    for f in fits:  # the autopilot applies the setpoint 1 ms after it was logged
        assert f.delay_s == pytest.approx(DELAY, abs=0.02)
        assert f.r2 > 0.97 and f.samples > 1000


def test_cli_writes_a_vehicle_that_the_controller_flies(tlogs, tmp_path, capsys):
    out, js, png = tmp_path / "quad.toml", tmp_path / "report.json", tmp_path / "fit.png"
    assert (
        run_cli(
            "--log", tlogs["local"], "--out", out, "--json", js, "--name", "quad", "--plot", png
        )
        == 0
    )
    assert png.stat().st_size > 10_000
    text = capsys.readouterr().out
    for a in AXES:
        assert f"  {a}: K = " in text
    assert "R^2" in text and "rms" in text and "samples over" in text
    veh = load_vehicle(str(out))
    assert veh.name == "quad" and veh.delays == pytest.approx((DELAY,) * 4, abs=0.02)
    check_close(veh.gain, TRUE.gain, 0.03)
    check_close(veh.tau_s, TRUE.tau_s, 0.05)
    assert Vehicle.from_toml(out) == veh
    doc = json.loads(js.read_text())
    assert doc["ok"] and [a["axis"] for a in doc["axes"]] == list(AXES)
    assert all(a["samples"] > 1000 and a["span_s"] > 20 for a in doc["axes"])
    # the controller runs with it (the way 'fly --vehicle FILE' loads it)
    ctrl = RtiController(veh, Reference(Circle(), 0.15))
    plant = Plant(PlantConfig(vehicle=veh), np.zeros(8), 0.1)
    x = plant.measure()
    for k in range(5):
        res = ctrl.step(x, 0.1 * k)
        assert np.all(np.isfinite(res.u0)) and np.max(np.abs(res.u0)) <= 1.0 + 1e-9
        x = plant.step(res.u0, 0.1 * k)
    assert np.linalg.norm(x[4:]) > 0  # it moved


def test_one_axis_log_is_refused_unless_axes_are_restricted(tlogs, tmp_path, capsys):
    out = tmp_path / "v.toml"
    assert run_cli("--log", tlogs["u_only"], "--out", out) == 2
    cap = capsys.readouterr()
    err = cap.err.strip()
    assert err.count("\n") == 0 and "Traceback" not in cap.err
    assert err.startswith("rti-nmpc: error: axis v refused (and 2 more")
    assert "too little excitation" in err and "--axes u" in err
    assert not out.exists()
    assert (
        run_cli(
            "--log", tlogs["u_only"], "--out", out, "--axes", "u", "--vehicle", "arducopter-sitl"
        )
        == 0
    )
    veh = load_vehicle(str(out))
    base = load_vehicle("arducopter-sitl")
    assert veh.gain[0] == pytest.approx(TRUE.gain[0], rel=0.03)
    assert veh.gain[1:] == base.gain[1:] and veh.tau_s[1:] == base.tau_s[1:]


# -- the dead time written to the vehicle file (issue 9) ----------------------------------------
PER_AXIS_DELAY = (0.12, 0.2, 0.28, 0.16)  # s, u v w r: far enough apart to tell the axes apart


def test_cli_writes_the_fitted_dead_time_per_axis(tmp_path, capsys):
    """Each axis' fitted dead time goes into the vehicle file (ms), four numbers when they
    differ; the JSON report and the description say the same."""
    p = tmp_path / "delays.tlog"
    synth_tlog(p, delay=PER_AXIS_DELAY, seed=6)
    out, js = tmp_path / "v.toml", tmp_path / "v.json"
    assert run_cli("--log", p, "--out", out, "--json", js) == 0
    printed = capsys.readouterr().out
    doc = json.loads(js.read_text())
    fitted = [a["delay_s"] for a in doc["axes"]]
    # the synthetic autopilot applies each setpoint 1 ms after it was logged
    assert fitted == pytest.approx([d + 0.001 for d in PER_AXIS_DELAY], abs=0.01)
    veh = load_vehicle(str(out))
    assert veh.delays == tuple(round(d, 3) for d in fitted)  # the fit, rounded to the ms
    assert all(abs(d * 1000 - round(d * 1000)) < 1e-9 for d in veh.delays)
    line = next(x for x in out.read_text().splitlines() if x.startswith("delay_s"))
    assert line == "delay_s = [" + ", ".join(repr(d) for d in veh.delays) + "]"
    assert doc["vehicle"]["delay_s"] == list(veh.delays)
    assert "median" not in veh.description and "delay 0.2" in veh.description
    assert "dead time delay_s [" in printed and "the controller compensates it" in printed
    # check_close on gains and time constants: the delay did not leak into tau
    check_close(veh.gain, TRUE.gain, 0.03)
    check_close(veh.tau_s, TRUE.tau_s, 0.05)


def test_axes_not_identified_keep_the_base_dead_time(tlogs, tmp_path, capsys):
    """--axes u: u gets the fitted K, tau and delay; v, w, r keep the base file's, delays too."""
    base_file = tmp_path / "base.toml"
    base = Vehicle(
        "base", (1.0, 1.0, 1.0, 1.0), (0.5, 0.5, 0.3, 0.1), delay_s=(0.3, 0.31, 0.32, 0.33)
    )
    base_file.write_text(base.to_toml())
    out = tmp_path / "v.toml"
    code = run_cli("--log", tlogs["u_only"], "--axes", "u", "--vehicle", base_file, "--out", out)
    assert code == 0, capsys.readouterr().err
    assert "v,w,r kept from base" in capsys.readouterr().out
    veh = load_vehicle(str(out))
    assert veh.delays[0] == pytest.approx(DELAY, abs=0.02)  # as the other .tlog fits
    assert veh.delays[1:] == base.delays[1:]
    assert veh.gain[1:] == base.gain[1:] and veh.tau_s[1:] == base.tau_s[1:]
    assert "v, w, r (K, tau, delay) kept from base" in veh.description


def test_build_vehicle_rounds_to_ms_and_writes_one_number_when_equal(tmp_path):
    from identify.fit import AxisFit

    base = load_vehicle("m100")
    fits = [
        AxisFit(a, True, "", gain=1.0 + i / 10, tau_s=0.5, delay_s=d, r2=0.99)
        for i, (a, d) in enumerate(zip(AXES, (0.2496, 0.2504, 0.25, 0.24951), strict=True))
    ]
    veh = identify_cli.build_vehicle(fits, base, (1, 1, 1, 1), "q", "test")
    assert veh.delays == (0.25, 0.25, 0.25, 0.25)
    assert "\ndelay_s = 0.25\n" in veh.to_toml()
    two = identify_cli.build_vehicle(fits[:2], base, (1, 1, 1, 1), "q", "test")
    assert two.delays == (0.25, 0.25, *base.delays[2:])
    mixed = [replace(f, delay_s=0.1234) if f.axis == "w" else f for f in fits]
    veh = identify_cli.build_vehicle(mixed, base, (1, 1, 1, 1), "q", "test")
    assert veh.delays == (0.25, 0.25, 0.123, 0.25)
    assert "\ndelay_s = [0.25, 0.25, 0.123, 0.25]\n" in veh.to_toml()
    f = tmp_path / "mixed.toml"
    f.write_text(veh.to_toml())
    assert Vehicle.from_toml(f) == veh and Vehicle.from_toml(f).delays == veh.delays


def test_setpoints_without_yaw_rate_leave_r_unidentified(tmp_path, capsys):
    p = tmp_path / "noyaw.tlog"
    synth_tlog(p, type_mask=sp.TYPE_MASK_VELOCITY_ONLY, axes=("u", "v", "w"))
    assert run_cli("--log", p) == 2
    err = capsys.readouterr().err
    assert "axis r refused" in err and "no usable data" in err
    assert run_cli("--log", p, "--axes", "u,v,w") == 0


def test_gaps_split_the_data_and_are_reported(tmp_path, capsys):
    p = tmp_path / "gaps.tlog"
    synth_tlog(p, telemetry_gap=(9.0, 10.5), setpoint_gap=(20.0, 21.0), seed=4)
    rec = read_any(p)
    assert any("telemetry gap" in n for n in rec.notes)
    assert any("break(s) in the setpoint stream" in n for n in rec.notes)
    data = resample(rec)
    from identify.fit import fit_all

    fits = fit_all(data)
    assert all(f.ok for f in fits)
    # w and r: the setpoint break splits the data, the telemetry gap does not (their commands
    # are known through it and the model simply runs on); u and v: a LOCAL_NED setpoint cannot
    # be rotated into the body frame without a yaw, so the telemetry gap splits them too
    assert [f.segments for f in fits] == [3, 3, 2, 2]
    assert any("without a yaw measurement" in n for n in rec.notes)
    check_close([f.gain for f in fits], TRUE.gain, 0.04, "gaps")
    check_close([f.tau_s for f in fits], TRUE.tau_s, 0.06, "gaps")
    # no measurement is invented inside the telemetry gap
    inside = (data.t > 9.05) & (data.t < 10.45)
    assert inside.any() and np.all(np.isnan(data.measured[inside]))


def test_reported_targets_are_used_when_no_setpoints_were_logged(tmp_path):
    p = tmp_path / "reported.tlog"
    synth_tlog(p, setpoints="reported", seed=5)
    rec = read_any(p)
    assert "POSITION_TARGET_LOCAL_NED" in rec.info["setpoints"]
    assert any("reported targets" in n for n in rec.notes)
    from identify.fit import fit_all

    fits = fit_all(resample(rec))
    check_close([f.gain for f in fits], TRUE.gain, 0.03, "reported")


@pytest.mark.parametrize(
    ("kind", "message"),
    [
        ("no_setpoints", "no velocity setpoints to the vehicle"),
        ("position_only", "none usable as a velocity/yaw-rate"),
        ("loiter", "never report GUIDED"),
        ("two_vehicles", "several vehicles (systems 1, 7); choose one with --target-system"),
        ("heartbeats_only", "no vehicle telemetry"),
        ("garbage", "no MAVLink message could be read"),
        ("dataflash", "DataFlash"),
        ("npz_garbage", "not a log written by"),
    ],
)
def test_degenerate_logs_give_one_clear_line(tmp_path, capsys, kind, message):
    p = tmp_path / f"{kind}.tlog"
    if kind == "no_setpoints":
        synth_tlog(p, setpoints="none", step_s=1.0, hold_s=1.0, axes=("u",))
    elif kind == "position_only":
        mask = sp.IGNORE_VELOCITY | sp.IGNORE_ACCEL | sp.IGNORE_YAW | sp.IGNORE_YAW_RATE
        synth_tlog(p, type_mask=mask, step_s=1.0, hold_s=1.0, axes=("u",))
    elif kind == "loiter":
        synth_tlog(p, mode="LOITER", step_s=1.0, hold_s=1.0, axes=("u",))
    elif kind == "two_vehicles":
        synth_tlog(p, second_vehicle=True, step_s=1.0, hold_s=1.0, axes=("u",))
    elif kind == "heartbeats_only":
        w = TlogWriter(p)
        m = w.link(1, 1)
        for i in range(5):
            w.write(1.7e9 + i, m, m.heartbeat_encode(2, 3, 0, 0, 3))
            w.write(1.7e9 + i, m, m.sys_status_encode(0, 0, 0, 0, 12000, -1, -1, 0, 0, 0, 0, 0, 0))
        w.close()
    elif kind == "garbage":
        p.write_bytes(bytes(range(256)) * 20)
    elif kind == "dataflash":
        p = tmp_path / "flight.bin"
        p.write_bytes(b"\xa3\x95\x80\x80" + b"\0" * 100)
    elif kind == "npz_garbage":
        p = tmp_path / "x.npz"
        p.write_bytes(b"not a zip")
    assert run_cli("--log", p) == 2
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rti-nmpc: error: ")
    assert message in lines[0]


def test_start_end_window_and_positional_log(tlogs, tmp_path, capsys):
    js = tmp_path / "w.json"
    # the u pulses fly 3.0-4.5 s and 5.5-7.0 s after the first measurement
    assert run_cli(tlogs["local"], "--axes", "u", "--start", "2", "--end", "9", "--json", js) == 0
    (a,) = json.loads(js.read_text())["axes"]
    assert a["span_s"] <= 7.0 and a["t_first_s"] >= 2.0 and a["t_last_s"] <= 9.0 + 1e-9
    assert a["gain"] == pytest.approx(TRUE.gain[0], rel=0.05)
    assert run_cli(tlogs["local"], "--axes", "u", "--start", "9", "--end", "16") == 2
    assert "axis u refused: too little excitation" in capsys.readouterr().err


def test_target_system_picks_one_of_two_vehicles(tmp_path):
    p = tmp_path / "two.tlog"
    synth_tlog(p, second_vehicle=True, axes=("u",), step_s=1.5, hold_s=1.0)
    with pytest.raises(LogError, match="several vehicles"):
        read_any(p)
    rec = read_any(p, target_system=1)
    assert rec.info["vehicle_system"] == 1 and rec.cmd_t.size > 50


def test_command_line_errors_are_one_line(tmp_path, capsys):
    assert run_cli() == 2
    assert "exactly one source" in capsys.readouterr().err
    assert run_cli("--log", tmp_path / "missing.tlog") == 2
    assert "no such file" in capsys.readouterr().err
    assert run_cli("--log", "x.tlog", "--connect", "udpin:127.0.0.1:1") == 2
    assert run_cli("--log", "x.tlog", "--axes", "q") == 2  # argparse: usage + message
    assert "--axes" in capsys.readouterr().err


# -- our own logs ------------------------------------------------------------------------------
def sim_log(vehicle, noise=0.02, n=600, dt=0.1, seed=1, delay=0.1):
    """An open-loop log of the simulator's plant in the format 'fly --log' writes."""
    plant = Plant(
        PlantConfig(vehicle=vehicle, noise_std=noise, seed=seed, delay_s=delay), np.zeros(8), dt
    )
    rng = np.random.default_rng(seed)
    rec = LogRecorder({"dt_s": dt, "input_scale": list(vehicle.input_scale)})
    y = plant.measure()
    u = np.zeros(4)
    for k in range(n):
        if k % 15 == 0:
            u = rng.uniform(-1, 1, 4)
        hold = 200 <= k < 205  # the bridge held on stale telemetry here
        uk = np.zeros(4) if hold else u
        result = None
        if hold:
            from types import SimpleNamespace

            result = SimpleNamespace(
                status="telemetry_stale", fallback=SimpleNamespace(value="hold")
            )
        rec.add(k * dt, plant.state, np.zeros(8), uk, result, measured=y)
        y = plant.step(uk, k * dt)
    return rec.finish()


def test_npz_and_csv_logs(tmp_path):
    truth = Vehicle(
        "t", (1.6, 1.2, 0.9, 1.1), (1.1, 0.7, 0.45, 0.3), input_scale=(2.0, 2.0, 1.0, 1.5)
    )
    log = sim_log(truth)
    npz = log.save(tmp_path / "flight.npz")
    csv_path = log.save_csv(tmp_path / "flight.csv")
    from identify.fit import fit_all

    data = resample(read_any(npz))
    assert any("hold row" in n for n in data.notes)
    # the npz records the flight's input_scale: the physical command is input * scale
    assert np.nanmax(np.abs(data.command[:, 0])) == pytest.approx(
        2.0 * np.nanmax(np.abs(log.input[:, 0]))
    )
    fits = fit_all(data, input_scale=truth.input_scale)
    check_close([f.gain for f in fits], truth.gain, 0.05, "npz")
    check_close([f.tau_s for f in fits], truth.tau_s, 0.05, "npz")
    assert all(f.delay_s == pytest.approx(0.1, abs=0.02) for f in fits)
    # the CSV does not record input_scale: its normalized input is taken as is (said so)
    rec = read_any(csv_path)
    assert any("input_scale" in n for n in rec.notes)
    fits_csv = fit_all(resample(rec))
    check_close([f.gain for f in fits_csv], truth.gain, 0.05, "csv")


def test_parse_helpers():
    assert identify_cli.parse_axes("u,w") == ("u", "w")
    assert identify_cli.parse_axes("rvu") == ("u", "v", "r")
    assert identify_cli.parse_four("0.5", "x") == (0.5,) * 4
    assert identify_cli.parse_delay("auto") is None and identify_cli.parse_delay("0.3") == 0.3
    for bad in ("", "x", "u,u,q"):
        with pytest.raises(argparse.ArgumentTypeError):
            identify_cli.parse_axes(bad)
    with pytest.raises(argparse.ArgumentTypeError):
        identify_cli.parse_four("1,2", "--amplitude")
    with pytest.raises(argparse.ArgumentTypeError):
        identify_cli.parse_delay("-1")


def test_excitation_plan_fits_the_box():
    plan, notes = plan_excitation(AXES, (0.5, 0.5, 0.5, 0.5), step_s=3.0, hold_s=2.0, box_m=3.0)
    assert plan.step_s == (3.0, 3.0, 3.0, 3.0) and not notes
    assert plan.duration_s == pytest.approx(1 + 4 * 2 * (3 + 2) + 1)
    cmd, label = plan.command_at(1.5)
    assert label == "u +0.5" and list(cmd) == [0.5, 0, 0, 0]
    assert plan.command_at(4.5)[0].tolist() == [0, 0, 0, 0]
    assert plan.command_at(6.5)[0].tolist() == [-0.5, 0, 0, 0]
    # a fast vehicle (2 m/s per m/s) in a 2 m box: the translational steps get shorter
    fast, notes = plan_excitation(
        AXES, (0.5,) * 4, box_m=2.0, speed_per_setpoint=(2.0, 2.0, 2.0, 2.0)
    )
    assert fast.step_s[0] == pytest.approx(0.6 * 2.0 / (0.5 * 2.0)) and fast.step_s[3] == 3.0
    assert len(notes) == 3
    # the pulses cancel: the net displacement of every axis is zero
    t = np.arange(0, fast.duration_s, 0.01)
    cmds = np.array([fast.command_at(x)[0] for x in t])
    assert np.allclose(cmds.sum(axis=0) * 0.01, 0.0, atol=1e-6)
    with pytest.raises(ValueError, match="too small"):
        plan_excitation(AXES, (2.0,) * 4, box_m=1.0)


def plan_args(**kw):
    base = {
        "dialect": None,
        "box": None,
        "altitude": None,
        "axes": AXES,
        "amplitude": (0.5,) * 4,
        "step": 3.0,
        "hold_s": 2.0,
    }
    return argparse.Namespace(**{**base, **kw})


def test_excitation_defaults_depend_on_the_autopilot():
    """No --box/--altitude: +/-3 m at 4 m on ArduPilot, +/-8 m at 9 m on PX4 (its position
    estimate wanders by metres over the test); the choice is made once the heartbeat is in."""
    speed = (1.0, 1.0, 1.0, 1.0)
    first, by = identify_connect.plan_for_dialects(plan_args(), speed)
    assert set(by) == {"ardupilot", "px4"} and first is by["ardupilot"]
    assert (by["ardupilot"].plan.box_m, by["ardupilot"].altitude_m) == (3.0, 4.0)
    assert (by["px4"].plan.box_m, by["px4"].altitude_m) == (8.0, 9.0)
    assert "px4 defaults" in by["px4"].why
    # --box alone: the altitude follows it (box + 1 m, at least the autopilot's default)
    _, by = identify_connect.plan_for_dialects(plan_args(box=5.0), speed)
    assert by["ardupilot"].altitude_m == 6.0 and by["px4"].altitude_m == 9.0
    assert by["px4"].plan.box_m == 5.0 and "--box given" in by["px4"].why
    # --dialect: only that one; both given: one plan, no choice after connecting
    _, by = identify_connect.plan_for_dialects(plan_args(dialect="px4"), speed)
    assert set(by) == {"px4"}
    first, by = identify_connect.plan_for_dialects(plan_args(box=2.0, altitude=3.0), speed)
    assert by is None and (first.plan.box_m, first.altitude_m) == (2.0, 3.0)
    with pytest.raises(ValueError, match="below 0.5 m"):
        identify_connect.plan_for_dialects(plan_args(box=4.0, altitude=4.0), speed)
    with pytest.raises(ValueError, match="the px4 default box"):
        identify_connect.plan_for_dialects(plan_args(altitude=5.0), speed)
    with pytest.raises(ValueError, match="on ardupilot the default --box is 3 m"):
        identify_connect.plan_for_dialects(plan_args(amplitude=(2.5,) * 4), speed)


def test_shipped_arducopter_sitl_file_has_the_identified_dead_time():
    """The built-in file was refitted with the dead time (shared/sitl/README.md: identify at
    0.5 m/s found tau 0.43/0.41/0.22/0.09 s and delay 0.23/0.24/0.25/0.17 s); before, it held
    the fit without one (tau 0.75 s) and a single "informational" 0.3 s."""
    veh = load_vehicle("arducopter-sitl")
    notes_tau, notes_delay = (0.43, 0.41, 0.22, 0.09), (0.23, 0.24, 0.25, 0.17)
    for i in range(4):
        assert veh.gain[i] == pytest.approx(1.0, abs=0.05)
        assert veh.tau_s[i] == pytest.approx(notes_tau[i], abs=0.03)
        assert veh.delays[i] == pytest.approx(notes_delay[i], abs=0.02)
    assert len(set(veh.delays)) == 4 and veh.input_scale == (1.0, 1.0, 1.0, 1.0)
