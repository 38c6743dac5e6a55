"""``identify --log`` and ``plot`` of onboard logs: ArduPilot DataFlash (.bin) and PX4 ULog (.ulg).

* DataFlash: ``tests/data/arducopter-sitl-identify.bin`` is the log the ArduCopter SITL (4.7.0-dev,
  ``shared/sitl``, default parameters) wrote during ``rti-nmpc identify --connect
  tcp:127.0.0.1:5790 --vehicle arducopter-sitl --amplitude 0.5`` (SITL ``-I 3 --speedup 10``),
  trimmed to the messages the reader uses with ``tests/dataflash_trim.py`` (3.8 MB -> 278 kB;
  the trimmed copy fits to the same digits). The .tlog of that flight (429 setpoints) fitted
  u K 1.019 tau 0.427 s delay 0.211 s, v 0.987 / 0.415 s / 0.246 s, w 1.014 / 0.219 s / 0.255 s
  (r 1.026 / 0.089 s / 0.187 s): :data:`TLOG_FIT`. The DataFlash fit must agree with it
  (:data:`TOL`; its grid is ArduCopter's 10 Hz logging rate, the .tlog's 50 Hz telemetry).
* ULog: files written with pyulog's own writer (``tests/ulog_synth.py``) from a known first-order
  plant with dead time and noise: K, tau and delay recovered within 5 %, 10 % and one sample.
  A PX4-like log whose ``trajectory_setpoint`` is decimated to 200 ms (PX4's logger default)
  dates each step only to within the logging interval; placing each change at the mean
  arrival time of the setpoint messages (``offboard_control_mode``) is unbiased over the poll
  phase (checked over four phases).
* Damaged, empty and truncated files: one clear line and exit 2, never a traceback.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pymavlink")

from dataflash_trim import IDENTIFY_TYPES, trim

from cli.main import main as rti_main
from identify.dataflash import DataFlashRaw, read_dataflash, valid_intervals
from identify.logs import LogError, read_any

try:
    import pyulog
    from ulog_synth import AxisTruth, offboard_flight
except ImportError:  # the ULog tests skip (needs_pyulog); the DataFlash ones still run
    pyulog = None

DATA = Path(__file__).parents[1] / "data"
BIN = DATA / "arducopter-sitl-identify.bin"
#: the .tlog fit of the same flight (u, v, w): K, tau (s), delay (s)
TLOG_FIT = {"u": (1.019, 0.4267, 0.211), "v": (0.9874, 0.4147, 0.246), "w": (1.014, 0.2194, 0.255)}
#: DataFlash vs .tlog fit of one flight: K, tau (s), delay (s)
TOL = (0.02, 0.03, 0.02)


def run_cli(*argv: object) -> int:
    return rti_main(["identify", *map(str, argv)])


def one_error(capsys: pytest.CaptureFixture[str], prefix: str = "rti-nmpc: error: ") -> str:
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err and "Traceback" not in cap.out
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(prefix), cap.err
    return lines[0]


# -- DataFlash: the SITL log ---------------------------------------------------------------------
def test_dataflash_fit_agrees_with_the_tlog_of_the_same_flight(tmp_path, capsys):
    out, js = tmp_path / "ac.toml", tmp_path / "fit.json"
    code = run_cli(
        "--log", BIN, "--axes", "u,v,w", "--vehicle", "arducopter-sitl", "--out", out, "--json", js
    )
    text = capsys.readouterr().out
    assert code == 0, text
    doc = json.loads(js.read_text())
    info = doc["info"]
    assert info["kind"] == "dataflash" and info["setpoints_used"] == 429  # = sent in the .tlog
    assert "GUIP" in info["setpoints"] and info["telemetry"].startswith("PSCN.VN")
    assert info["firmware"].startswith("ArduCopter V4.7.0")
    assert "dataflash log of ArduCopter V4.7.0-dev" in text and "autopilot clock" in text
    for a in doc["axes"]:
        k, tau, delay = TLOG_FIT[a["axis"]]
        assert a["gain"] == pytest.approx(k, abs=TOL[0]), a
        assert a["tau_s"] == pytest.approx(tau, abs=TOL[1]), a
        assert a["delay_s"] == pytest.approx(delay, abs=TOL[2]), a
        assert a["r2"] > 0.98
        assert 40.0 < a["span_s"] < 44.0  # the 42 s excitation in GUIDED, not the take-off
    from rti_nmpc import load_vehicle

    veh = load_vehicle(str(out))
    assert veh.delays[:3] == tuple(round(a["delay_s"], 3) for a in doc["axes"])
    base = load_vehicle("arducopter-sitl")
    assert veh.delays[3] == base.delays[3]  # r not identified: kept


def test_dataflash_has_no_yaw_rate_setpoint_and_says_so(capsys):
    assert run_cli("--log", BIN) == 2
    cap = capsys.readouterr()
    assert "no yaw-rate setpoint (GUIP holds velocities only)" in cap.out
    line = cap.err.strip()
    assert "axis r refused" in line and "--axes u,v,w" in line


def test_dataflash_reported_targets_fit_the_inner_loops():
    """--setpoints reported: PSCx.DV and RATE.YDes are the controllers' own (shaped) targets:
    the response to them is much faster than to the setpoints (here r: tau ~0.12 s, K ~0.7)."""
    rec = read_dataflash(BIN, setpoints="reported")
    assert "RATE.YDes" in rec.info["setpoints"]
    from identify.fit import fit_all
    from identify.logs import resample

    (r,) = fit_all(resample(rec), ("r",))
    assert r.ok and r.tau_s < 0.2


def test_dataflash_start_end_count_from_the_first_measurement(tmp_path, capsys):
    js = tmp_path / "w.json"
    # the log's first measurement is at 44.8 s of autopilot time; the u steps fly 9-12 s and
    # 14-17 s after it
    assert run_cli(BIN, "--axes", "u", "--start", "7", "--end", "20", "--json", js) == 0
    (a,) = json.loads(js.read_text())["axes"]
    assert a["t_first_s"] >= 44.8 + 7.0 and a["t_last_s"] <= 44.9 + 20.0
    assert a["gain"] == pytest.approx(TLOG_FIT["u"][0], abs=0.03)
    assert run_cli(BIN, "--axes", "u", "--start", "25", "--end", "35") == 2  # no u steps there
    capsys.readouterr()


def test_misnamed_dataflash_is_read_by_its_first_bytes(tmp_path):
    p = tmp_path / "flight.tlog"
    shutil.copy(BIN, p)
    assert read_any(p).kind == "dataflash"


@pytest.mark.parametrize(
    ("drop", "message"),
    [
        (("PSCN", "PSCE", "PSCD", "XKF1"), "LOG_BITMASK bit 5 (NTUN, +32)"),
        (("GUIP",), "no GUIP (guided-mode target) message"),
        (("ATT", "XKF1"), "no heading (ATT or XKF1)"),
        (("MODE",), "no MODE message"),
    ],
)
def test_dataflash_without_the_messages_is_refused_naming_the_parameter(
    tmp_path, capsys, drop, message
):
    p = tmp_path / "trimmed.bin"
    trim(BIN, p, [t for t in IDENTIFY_TYPES if t not in drop])
    assert run_cli("--log", p, "--axes", "u,v,w") == 2
    assert message in one_error(capsys)


def test_dataflash_falls_back_to_the_ekf_velocity(tmp_path, capsys):
    p = tmp_path / "ekf.bin"
    trim(BIN, p, [t for t in IDENTIFY_TYPES if t not in ("PSCN", "PSCE", "PSCD", "RATE")])
    rec = read_dataflash(p)
    assert rec.info["telemetry"].startswith("XKF1.VN/VE/VD (EKF core 0)")
    assert any("no RATE message" in n and "LOG_BITMASK bit 1" in n for n in rec.notes)
    js = tmp_path / "ekf.json"
    assert run_cli("--log", p, "--axes", "u,v,w", "--json", js) == 0
    for a in json.loads(js.read_text())["axes"]:
        k, _, delay = TLOG_FIT[a["axis"]]
        assert a["gain"] == pytest.approx(k, abs=0.03) and a["delay_s"] == pytest.approx(
            delay, abs=0.04
        )
    capsys.readouterr()


def _raw(**kw: object) -> DataFlashRaw:
    raw = DataFlashRaw(source="x.bin", first_s=0.0, last_s=100.0)
    for k, v in kw.items():
        setattr(raw, k, v)
    return raw


def test_dataflash_valid_time_is_guided_armed_and_airborne():
    raw = _raw(
        modes=[(0.0, 0), (10.0, 4), (60.0, 9), (70.0, 4)],
        armed=[(5.0, True), (90.0, False)],
        airborne=[(12.0, True), (65.0, False), (75.0, True)],
    )
    notes: list[str] = []
    assert valid_intervals(raw, 4, notes) == [(12.0, 60.0), (75.0, 90.0)]
    # a log that starts armed (LOG_DISARMED=0): before the first disarm it was armed
    raw = _raw(modes=[(0.0, 4)], armed=[(50.0, False)], airborne=[])
    assert valid_intervals(raw, 4, notes) == [(0.0, 50.0)]
    assert any("airborne is not checked" in n for n in notes)


# -- damaged, empty, truncated -------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kind", "message"),
    [
        ("empty", "the file is empty"),
        ("garbage", "not an ArduPilot DataFlash log"),
        ("formats_only", "no measured velocity"),
        ("header_cut", "DataFlash"),
    ],
)
def test_damaged_dataflash_gives_one_clear_line(tmp_path, capsys, kind, message):
    p = tmp_path / f"{kind}.bin"
    data = BIN.read_bytes()
    if kind == "empty":
        p.write_bytes(b"")
    elif kind == "garbage":
        p.write_bytes(bytes(range(7, 256)) * 40)
    elif kind == "formats_only":
        p.write_bytes(data[:9000])  # the FMT records and a few others: no flight
    elif kind == "header_cut":
        p.write_bytes(data[:50])  # in the middle of the first FMT record
    assert run_cli("--log", p, "--axes", "u,v,w") == 2
    line = one_error(capsys)
    assert message in line and str(p) in line


@pytest.mark.parametrize("cut", [0.3, 0.6])
def test_truncated_or_corrupted_dataflash_uses_what_it_can_or_says_why(tmp_path, capsys, cut):
    data = bytearray(BIN.read_bytes())
    p = tmp_path / "cut.bin"
    p.write_bytes(bytes(data[: int(cut * len(data))]))
    code = run_cli("--log", p, "--axes", "u")
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err
    if code != 0:
        assert code == 2 and len(cap.err.strip().splitlines()) == 1
    q = tmp_path / "corrupt.bin"
    mid = len(data) // 2
    data[mid : mid + 4000] = bytes(4000)  # a hole of zeros in the middle
    q.write_bytes(bytes(data))
    assert run_cli("--log", q, "--axes", "u") in (0, 2)
    assert "Traceback" not in capsys.readouterr().err


# -- ULog (pyulog) ---------------------------------------------------------------------------------
needs_pyulog = pytest.mark.skipif(pyulog is None, reason="pyulog is not installed (rti-nmpc[ulog])")

TRUTH = (
    AxisTruth(0.9, 0.4, 0.15),
    AxisTruth(1.1, 0.5, 0.2),
    AxisTruth(0.95, 0.3, 0.1),
    AxisTruth(1.05, 0.2, 0.12),
)


@pytest.fixture(scope="module")
def synth_ulog(tmp_path_factory: pytest.TempPathFactory) -> Path:
    p = tmp_path_factory.mktemp("ulog") / "offboard.ulg"
    offboard_flight(p, TRUTH)
    return p


@needs_pyulog
def test_pyulog_reads_back_what_its_writer_wrote(synth_ulog):
    u = pyulog.ULog(str(synth_ulog))
    names = {d.name for d in u.data_list}
    assert {"trajectory_setpoint", "vehicle_local_position", "vehicle_status"} <= names
    lp = u.get_dataset("vehicle_local_position")
    assert lp.data["timestamp"][0] == 30_000_000 and lp.data["vx"].dtype == np.float32


@needs_pyulog
def test_ulog_recovers_gain_time_constant_and_dead_time(synth_ulog, tmp_path, capsys):
    js, out = tmp_path / "fit.json", tmp_path / "px4.toml"
    assert run_cli("--log", synth_ulog, "--json", js, "--out", out) == 0
    text = capsys.readouterr().out
    assert "ulog log of PX4" in text and "trajectory_setpoint" in text
    doc = json.loads(js.read_text())
    assert doc["info"]["kind"] == "ulog" and doc["info"]["grid_dt_s"] == pytest.approx(0.02)
    for a, truth in zip(doc["axes"], TRUTH, strict=True):
        assert a["gain"] == pytest.approx(truth.gain, rel=0.05), a
        assert a["tau_s"] == pytest.approx(truth.tau_s, rel=0.10), a
        assert a["delay_s"] == pytest.approx(truth.delay_s, abs=0.02), a  # one sample
        # OFFBOARD starts 5 s after boot + 30 s; the POSCTL time before it does not count
        assert a["t_first_s"] >= 35.0
    from rti_nmpc import load_vehicle

    assert load_vehicle(str(out)).delays == tuple(round(a["delay_s"], 3) for a in doc["axes"])


@needs_pyulog
def test_ulog_start_end_and_axes_work_as_for_a_tlog(synth_ulog, tmp_path, capsys):
    js = tmp_path / "w.json"
    # the u steps fly 6-9 s and 11-14 s after the first measurement (t = 0 at boot + 30 s)
    assert run_cli(synth_ulog, "--axes", "u", "--start", "5", "--end", "16", "--json", js) == 0
    (a,) = json.loads(js.read_text())["axes"]
    assert a["axis"] == "u" and a["t_first_s"] >= 35.0 and a["t_last_s"] <= 46.0 + 1e-9
    assert a["gain"] == pytest.approx(TRUTH[0].gain, rel=0.05)
    capsys.readouterr()


@needs_pyulog
def test_decimated_ulog_setpoints_are_dated_without_bias(tmp_path):
    """PX4 logs trajectory_setpoint every 200 ms: a 20 Hz setpoint stream's steps are seen up to
    150 ms late. Placed at the mean arrival time in between, the delay's error depends on the
    poll phase (up to +/-(200 - 50) / 2 ms) and averages out over the phases."""
    from identify.fit import fit_all
    from identify.logs import resample

    errors = []
    for phase in (0.013, 0.063, 0.113, 0.163):
        p = tmp_path / f"dec{phase}.ulg"
        offboard_flight(p, TRUTH, setpoint_log_every_s=0.2, log_phase_s=phase, seed=3)
        rec = read_any(p)
        assert any("logged every 200 ms" in n for n in rec.notes)
        fits = fit_all(resample(rec))
        for f, truth in zip(fits, TRUTH, strict=True):
            assert f.gain == pytest.approx(truth.gain, rel=0.05)
            assert f.tau_s == pytest.approx(truth.tau_s, rel=0.10)
            errors.append(f.delay_s - truth.delay_s)
    assert max(abs(e) for e in errors) < 0.075 + 0.01
    assert abs(float(np.mean(errors))) < 0.01


@needs_pyulog
def test_ulog_outside_offboard_is_refused(tmp_path, capsys):
    p = tmp_path / "never.ulg"
    offboard_flight(p, TRUTH[:4], offboard_from_s=5.0)
    u = pyulog.ULog(str(p))
    st = u.get_dataset("vehicle_status")
    st.data["nav_state"][:] = 2  # POSCTL throughout
    u.write_ulog(str(p))
    assert run_cli("--log", p) == 2
    assert "never in OFFBOARD and armed" in one_error(capsys)


@needs_pyulog
@pytest.mark.parametrize(
    ("kind", "message"),
    [
        ("empty", "the file is empty"),
        ("garbage", "not a PX4 ULog"),
        ("header_only", "ULog"),
    ],
)
def test_damaged_ulog_gives_one_clear_line(tmp_path, capsys, synth_ulog, kind, message):
    p = tmp_path / f"{kind}.ulg"
    if kind == "empty":
        p.write_bytes(b"")
    elif kind == "garbage":
        p.write_bytes(b"\x00ULog" + bytes(range(256)) * 10)
    else:
        p.write_bytes(synth_ulog.read_bytes()[:40])
    assert run_cli("--log", p) == 2
    line = one_error(capsys)
    assert message in line and str(p) in line


@needs_pyulog
def test_truncated_ulog_uses_what_it_can_or_says_why(tmp_path, capsys, synth_ulog):
    data = synth_ulog.read_bytes()
    for frac in (0.05, 0.5, 0.9):
        p = tmp_path / f"cut{frac}.ulg"
        p.write_bytes(data[: int(frac * len(data))])
        code = run_cli("--log", p, "--axes", "u")
        cap = capsys.readouterr()
        assert "Traceback" not in cap.err and code in (0, 2)
        if code == 2:
            assert len(cap.err.strip().splitlines()) == 1


@needs_pyulog
def test_missing_pyulog_is_one_line_with_the_extra(monkeypatch, capsys, synth_ulog):
    monkeypatch.setitem(sys.modules, "pyulog", None)
    assert run_cli("--log", synth_ulog) == 2
    assert "needs pyulog: pip install 'rti-nmpc[ulog]'" in one_error(capsys)


# -- plot: the flight review -------------------------------------------------------------------
def test_plot_reviews_the_dataflash_log_with_the_model(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    code = rti_main(["plot", str(BIN), "--out", str(tmp_path), "--vehicle", "arducopter-sitl"])
    out = capsys.readouterr().out
    assert code == 0, out
    png = tmp_path / "arducopter-sitl-identify-review.png"
    assert png.is_file() and png.stat().st_size > 20_000
    assert "(dataflash): GUIDED" in out and "LAND" in out
    rms = {
        ln.split(":")[0].strip(): float(ln.split()[4])
        for ln in out.splitlines()
        if "model rms" in ln
    }
    assert set(rms) == {"u", "v", "w"} and max(rms.values()) < 0.03  # m/s: the model fits


@needs_pyulog
def test_plot_reviews_ulog_and_our_npz_and_tlog(tmp_path, capsys, synth_ulog):
    pytest.importorskip("matplotlib")
    from rti_nmpc import Vehicle

    veh = tmp_path / "truth.toml"
    veh.write_text(
        Vehicle(
            "truth",
            tuple(t.gain for t in TRUTH),
            tuple(t.tau_s for t in TRUTH),
            (1.0, 1.0, 1.0, 1.0),
            tuple(t.delay_s for t in TRUTH),
            "the synthetic plant",
        ).to_toml()
    )
    assert rti_main(["plot", str(synth_ulog), "--out", str(tmp_path), "--vehicle", str(veh)]) == 0
    out = capsys.readouterr().out
    assert "(ulog): POSCTL" in out or "(ulog):" in out
    assert "OFFBOARD" in out and (tmp_path / "offboard-review.png").is_file()
    rms = [float(ln.split()[4]) for ln in out.splitlines() if "model rms" in ln]
    assert len(rms) == 4 and max(rms) < 0.02  # the true plant: only the 0.01 noise is left
    from test_identify import synth_tlog

    tlog = tmp_path / "flight.tlog"
    synth_tlog(tlog, step_s=1.0, hold_s=1.0, axes=("u",))
    assert rti_main(["plot", str(tlog), "--out", str(tmp_path)]) == 0
    assert "(tlog): " in capsys.readouterr().out and (tmp_path / "flight-review.png").is_file()
    npz = Path(__file__).parents[2] / "tests" / "data" / "traces" / "circle-lbsc.npz"
    assert rti_main(["plot", str(npz), "--review", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "circle-lbsc-review.png").is_file()
    capsys.readouterr()


@needs_pyulog
def test_plot_of_a_damaged_onboard_log_is_one_line(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    p = tmp_path / "bad.ulg"
    p.write_bytes(b"")
    assert rti_main(["plot", str(p)]) == 2
    assert "the file is empty" in one_error(capsys, "rti-nmpc: error: ")


def test_reader_errors_are_log_errors():
    with pytest.raises(LogError, match="no such file"):
        read_any(DATA / "missing.ulg")


@pytest.mark.parametrize("name", ["flight.bin", "flight.ulg", "flight.tlog"])
def test_a_directory_given_as_the_log_is_named_so(tmp_path, capsys, name):
    d = tmp_path / name
    d.mkdir()
    with pytest.raises(LogError, match="is a directory"):
        read_any(d)
    assert rti_main(["identify", "--log", str(d)]) == 2
    assert "is a directory" in capsys.readouterr().err
