"""Identification and review from the onboard logs real autopilots write (marker ``sitl``).

* ArduCopter SITL (``--speedup 10``, default parameters, about 15 s of wall time): our
  ``identify --connect`` step test; the DataFlash log the SITL wrote (``logs/00000001.BIN`` in
  its working directory, 3-4 MB) is then fitted with ``identify --log FLIGHT.bin --axes u,v,w``
  and must agree with the ``--connect`` fit of the same flight's .tlog (:data:`AC_TOL`) and with
  ``shared/sitl/README.md``; its trimmed copy (``tests/dataflash_trim.py``, the way
  ``tests/data/arducopter-sitl-identify.bin`` was made) fits to the same digits; ``plot``
  reviews it with the fitted vehicle.
* PX4 SIH (real time, about 75 s of wall time): the step test of u and r with a landing (PX4
  closes the ULog at disarm); the ULog (``log/<date>/*.ulg``, about 18 MB: never kept) and
  the .tlog of the flight are both fitted with ``identify --log --axes u,r`` and must agree
  (:data:`PX4_TOL_R`, :data:`PX4_TOL_U`; the fits are compared also when the quality checks refuse
  SIH's u, whose response is not a clean first order). PX4 logs ``trajectory_setpoint`` only every 200 ms; the reader dates its
  changes by the setpoint arrivals (``offboard_control_mode``), see
  ``identify/ulog.py``.

Measured (one run each before these bounds were set, -I 3 / -i 3): ArduCopter .tlog vs .bin
u K 1.019 / 1.017, tau 0.427 / 0.412 s, delay 0.211 / 0.223 s; v 0.987 / 0.988, 0.415 / 0.407 s,
0.246 / 0.236 s; w 1.014 / 1.011, 0.219 / 0.203 s, 0.255 / 0.254 s. PX4 (whole logs) .tlog vs
.ulg: u K 0.640 / 0.647, tau 0.470 / 0.472 s, delay 0.220 / 0.244 s; r 0.912 / 0.915,
0.269 / 0.281 s, 0.150 / 0.138 s. Wall-time bounds only catch hangs.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import pytest
from dataflash_trim import trim
from sitl_support import arducopter_sitl, fly_cli, px4_sitl

pytestmark = pytest.mark.sitl

#: .bin vs .tlog fit of one ArduCopter flight: K, tau (s), delay (s)
AC_TOL = (0.03, 0.05, 0.03)
#: .ulg vs .tlog fit of one PX4 flight, r: K, tau (s), delay (s); u: K, tau + delay (s)
PX4_TOL_R = (0.04, 0.05, 0.05)
PX4_TOL_U = (0.08, 0.15)


def run(args: list[str], command: str = "identify", timeout_s: float = 150.0) -> tuple[int, str]:
    r = fly_cli(args, timeout_s=timeout_s, command=command)
    return r.returncode, r.output


def newest_stable(folder: Path, pattern: str, timeout_s: float = 10.0) -> Path:
    """The newest file matching ``pattern`` under ``folder`` once its size stops changing."""
    deadline = time.monotonic() + timeout_s
    last = -1
    while True:
        files = sorted(folder.rglob(pattern), key=lambda p: p.stat().st_mtime)
        if files:
            size = files[-1].stat().st_size
            if size == last and size > 0:
                return files[-1]
            last = size
        if time.monotonic() >= deadline:
            raise AssertionError(f"no stable {pattern} under {folder} within {timeout_s:g} s")
        time.sleep(0.5)


def fits_of(path: Path) -> dict[str, dict]:
    return {a["axis"]: a for a in json.loads(path.read_text())["axes"]}


@pytest.mark.usefixtures("sitl_dir")
def test_arducopter_dataflash_log_fits_like_the_tlog_of_the_flight(tmp_path):
    out, js = tmp_path / "ac.toml", tmp_path / "connect.json"
    with arducopter_sitl(10.0) as ac:
        code, text = run(
            [
                "--connect", ac.serial0, "--vehicle", "arducopter-sitl", "--amplitude", "0.5",
                "--out", str(out), "--json", str(js),
            ]
        )  # fmt: skip
        assert code == 0, text[-4000:]
        src = newest_stable(ac.workdir / "logs", "*.BIN")
        flight = tmp_path / "flight.bin"
        shutil.copy(src, flight)
    tlog_fit = fits_of(js)
    bin_js = tmp_path / "bin.json"
    code, text = run(["--log", str(flight), "--axes", "u,v,w", "--json", str(bin_js)])
    assert code == 0, text[-3000:]
    assert "dataflash log of ArduCopter" in text and "GUIP" in text
    bin_fit = fits_of(bin_js)
    for axis in "uvw":
        a, b = bin_fit[axis], tlog_fit[axis]
        assert a["gain"] == pytest.approx(b["gain"], abs=AC_TOL[0]), (axis, a, b)
        assert a["tau_s"] == pytest.approx(b["tau_s"], abs=AC_TOL[1]), (axis, a, b)
        assert a["delay_s"] == pytest.approx(b["delay_s"], abs=AC_TOL[2]), (axis, a, b)
    # the setpoints GUIDED logged are the ones the bridge sent (the .tlog's)
    info = json.loads(bin_js.read_text())["info"]
    assert abs(info["setpoints_used"] - json.loads(js.read_text())["info"]["setpoints_used"]) <= 2
    # the trimmed copy (how the test data was made) fits to the same digits
    small = tmp_path / "small.bin"
    trim(flight, small)
    assert small.stat().st_size < 0.2 * flight.stat().st_size
    small_js = tmp_path / "small.json"
    assert run(["--log", str(small), "--axes", "u,v,w", "--json", str(small_js)])[0] == 0
    for axis, a in fits_of(small_js).items():
        assert a["gain"] == pytest.approx(bin_fit[axis]["gain"], rel=1e-9)
        assert a["delay_s"] == pytest.approx(bin_fit[axis]["delay_s"], abs=1e-9)
    # the review, with the vehicle file the step test wrote
    code, text = run([str(flight), "--out", str(tmp_path), "--vehicle", str(out)], "plot", 60.0)
    assert code == 0, text[-2000:]
    assert (tmp_path / "flight-review.png").is_file() and "GUIDED" in text


@pytest.mark.usefixtures("px4_dir")
def test_px4_ulog_fits_like_the_tlog_of_the_flight(tmp_path, px4_tree):
    tlog = tmp_path / "px4.tlog"
    with px4_sitl(tree=px4_tree) as px:
        code, text = run(
            [
                "--connect", px.offboard, "--vehicle", "arducopter-sitl", "--axes", "u,r",
                "--step", "2", "--hold", "1.5", "--tlog", str(tlog), "--on-exit", "land",
            ],
            timeout_s=150.0,
        )  # fmt: skip
        # 2: an axis refused by the fit's quality checks (SIH's u is not a clean first
        # order): the flight itself completed and its logs are what this test compares
        assert code in (0, 2) and tlog.is_file(), text[-4000:] + "\nPX4:\n" + px.output()[-3000:]
        assert "disarmed" in text, text[-3000:]
        src = newest_stable(px.workdir / "log", "*.ulg")
        ulg = tmp_path / "flight.ulg"
        shutil.copy(src, ulg)
    fits = {}
    for name, path in (("tlog", tlog), ("ulg", ulg)):
        js = tmp_path / f"{name}.json"
        code, text = run(
            ["--log", str(path), "--axes", "u,r", "--min-r2", "0.6", "--json", str(js)]
        )
        assert code in (0, 2) and js.is_file(), text[-3000:]  # compared even if refused
        fits[name] = fits_of(js)
    assert "trajectory_setpoint" in text and "offboard_control_mode" in text
    r_t, r_u = fits["tlog"]["r"], fits["ulg"]["r"]
    assert r_u["gain"] == pytest.approx(r_t["gain"], abs=PX4_TOL_R[0]), (r_u, r_t)
    assert r_u["tau_s"] == pytest.approx(r_t["tau_s"], abs=PX4_TOL_R[1]), (r_u, r_t)
    assert r_u["delay_s"] == pytest.approx(r_t["delay_s"], abs=PX4_TOL_R[2]), (r_u, r_t)
    u_t, u_u = fits["tlog"]["u"], fits["ulg"]["u"]
    assert u_u["gain"] == pytest.approx(u_t["gain"], abs=PX4_TOL_U[0]), (u_u, u_t)
    lag_t, lag_u = u_t["tau_s"] + u_t["delay_s"], u_u["tau_s"] + u_u["delay_s"]
    assert lag_u == pytest.approx(lag_t, abs=PX4_TOL_U[1]), (u_u, u_t)
    code, text = run([str(ulg), "--out", str(tmp_path)], "plot", 60.0)
    assert code == 0 and "OFFBOARD" in text and (tmp_path / "flight-review.png").is_file()
