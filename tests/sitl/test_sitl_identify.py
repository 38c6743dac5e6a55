"""``rti-nmpc identify --connect`` against real autopilots in SITL (marker ``sitl``).

* ArduCopter SITL at ``--speedup 10`` (about 10 s of wall time): the whole step test with the
  defaults (0.5 m/s and 0.5 rad/s steps, the ArduPilot box +/-3 m at 4 m) -> a vehicle file
  whose K, tau and per-axis dead time are those of ``shared/sitl/README.md`` (K
  1.01/0.99/1.01/1.03, tau 0.43/0.41/0.22/0.09 s, delay 0.23/0.24/0.25/0.17 s), the file's delays
  being the fitted ones rounded to the millisecond, and the .tlog kept next to it.
* PX4 SIH in real time (about 45-60 s of wall time): with PX4's own defaults (+/-8 m at 9 m,
  chosen from the heartbeat) the climb reports its progress and a short test of u and r (the
  two axes SIH answers cleanly; its v fit is weak, R^2 0.6-0.8) fits; exit action LOITER, which
  saves the ~15 s landing from 9 m (the landing is covered by the flight tests).

Tolerances (ArduCopter), from six runs of this test's command (five at x10, one in real time):
they spanned K +/-0.007 around their median, tau +/-0.014 s (x, y), +/-0.005 s (z, yaw) and the
delay +/-0.02 s, with the fit's own standard deviations about 0.02 (K), 0.045 s (tau x, y),
0.03 s (tau z, yaw). The bounds below are about twice the fit's sd: K +/-0.05, tau +/-0.1 s in
x and y and +/-0.06 s in z and yaw, delay +/-0.05 s. They still tell a fit without the dead
time apart (tau 0.65-0.75 s, as the file had before) and a delay of 0 or 0.3 s everywhere.
PX4 (u and r with 2 s steps, eight runs of this test: u K 0.74-0.82, tau 0.41-0.81 s, delay
0.06-0.21 s, tau + delay 0.62-0.87 s, R^2 0.84-0.96; r K 0.91-0.92, tau 0.25-0.28 s, delay
0.14-0.16 s, R^2 0.99; the PX4 README: u 0.76 / 0.75 s / 0.16 s, r 0.93 / 0.30 s / 0.14 s):
r within K +/-0.08, tau +/-0.08 s, delay +/-0.05 s; u, whose SIH response is not a clean first
order with a dead time (the fit trades tau against the delay from run to run), K +/-0.15 and
tau + delay in 0.45-1.05 s, R^2 > 0.6. One run of nine failed before the excitation: PX4
left OFFBOARD for ALTCTL during the climb right after boot (a PX4 failsafe, exit 3).
Wall-time bounds only catch hangs.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from sitl_support import arducopter_sitl, fly_cli, px4_sitl

from rti_nmpc import load_vehicle

pytestmark = pytest.mark.sitl

# shared/sitl/README.md: identify --connect at 0.5 m/s (u, v, w, r)
NOTES_K = (1.01, 0.99, 1.01, 1.03)
NOTES_TAU_S = (0.43, 0.41, 0.22, 0.09)
NOTES_DELAY_S = (0.23, 0.24, 0.25, 0.17)
K_TOL = 0.05
TAU_TOL_S = (0.1, 0.1, 0.06, 0.06)
DELAY_TOL_S = 0.05


def run_identify(args: list[str], timeout_s: float) -> tuple[int, str]:
    """``python -m cli identify ARGS`` (= ``rti-nmpc identify``) in a subprocess, bounded
    (``sitl_support.fly_cli``: on timeout SIGINT, the bridge's Ctrl-C path, then SIGKILL, and
    fail)."""
    run = fly_cli(args, timeout_s=timeout_s, command="identify")
    return run.returncode, run.output


def check_written(out: Path, doc: dict, axes: str) -> None:
    """The file holds the fitted K and tau and the fitted delays rounded to the ms."""
    veh = load_vehicle(str(out))
    fits = {a["axis"]: a for a in doc["axes"]}
    for i, axis in enumerate("uvwr"):
        if axis in axes:
            assert veh.gain[i] == fits[axis]["gain"] and veh.tau_s[i] == fits[axis]["tau_s"]
            assert veh.delays[i] == round(fits[axis]["delay_s"], 3), axis
    assert doc["vehicle"]["delay_s"] == list(veh.delays)


@pytest.mark.usefixtures("sitl_dir")
def test_identify_connect_on_arducopter_sitl_fits_the_dead_time(tmp_path):
    out, js = tmp_path / "arducopter.toml", tmp_path / "fit.json"
    with arducopter_sitl(10.0) as ac:
        code, text = run_identify(
            [
                "--connect", ac.serial0, "--vehicle", "arducopter-sitl", "--amplitude", "0.5",
                "--name", "sitl-fit", "--out", str(out), "--json", str(js),
            ],
            timeout_s=150.0,
        )  # fmt: skip
    assert code == 0, text[-4000:]
    assert "ardupilot: box +/-3 m, altitude 4 m (ardupilot defaults)" in text
    doc = json.loads(js.read_text())
    assert doc["ok"] and doc["info"]["autopilot"] == "ardupilot"
    for i, a in enumerate(doc["axes"]):
        ax = a["axis"]
        assert a["r2"] > 0.97, a
        assert a["gain"] == pytest.approx(NOTES_K[i], abs=K_TOL), (ax, a["gain"])
        assert a["tau_s"] == pytest.approx(NOTES_TAU_S[i], abs=TAU_TOL_S[i]), (ax, a["tau_s"])
        assert a["delay_s"] == pytest.approx(NOTES_DELAY_S[i], abs=DELAY_TOL_S), (ax, a["delay_s"])
    check_written(out, doc, "uvwr")
    veh = load_vehicle(str(out))
    assert len(set(veh.delays)) > 1 and "delay_s = [" in out.read_text()  # per axis
    # the .tlog the file's description names exists, next to it
    tlog = tmp_path / "arducopter.tlog"
    assert tlog.is_file() and "excitation flight (arducopter.tlog)" in veh.description
    # the shipped file agrees with this fit (it was refitted the same way)
    shipped = load_vehicle("arducopter-sitl")
    for i in range(4):
        assert shipped.gain[i] == pytest.approx(veh.gain[i], abs=K_TOL)
        assert shipped.tau_s[i] == pytest.approx(veh.tau_s[i], abs=TAU_TOL_S[i])
        assert shipped.delays[i] == pytest.approx(veh.delays[i], abs=DELAY_TOL_S)
    assert "landing" in text and "disarmed" in text


@pytest.mark.usefixtures("px4_dir")
def test_identify_connect_on_px4_sih_with_its_defaults(tmp_path, px4_tree):
    out, js = tmp_path / "px4.toml", tmp_path / "fit.json"
    with px4_sitl(tree=px4_tree) as px:
        code, text = run_identify(
            [
                "--connect", px.offboard, "--vehicle", "arducopter-sitl", "--axes", "u,r",
                "--step", "2", "--hold", "1.5", "--on-exit", "loiter",
                "--out", str(out), "--json", str(js),
                # PX4 SIH's position estimate wanders (README): u's R^2 was 0.845 in one flight
                # and 0.799 in another (CI), so accept what the assertions below accept
                "--min-r2", "0.6",
            ],
            timeout_s=120.0,
        )  # fmt: skip
        px4_log = px.output()
    assert code == 0, text[-4000:] + "\nPX4 said:\n" + px4_log[-3000:]
    assert "px4: box +/-8 m, altitude 9 m (px4 defaults)" in text
    climb = re.findall(r"climbing: (-?[0-9.]+) m of 9 m", text)
    assert len(climb) >= 3 and float(climb[-1]) > float(climb[0]) + 3.0, climb
    doc = json.loads(js.read_text())
    assert doc["info"]["autopilot"] == "px4"
    u, r = doc["axes"]
    assert u["axis"] == "u" and r["axis"] == "r"
    print({a["axis"]: (a["gain"], a["tau_s"], a["delay_s"], a["r2"]) for a in doc["axes"]})
    assert r["r2"] > 0.95 and u["r2"] > 0.6, (u, r)
    assert r["gain"] == pytest.approx(0.93, abs=0.08)
    assert r["tau_s"] == pytest.approx(0.29, abs=0.08)
    assert r["delay_s"] == pytest.approx(0.14, abs=0.05)
    # u: the fit trades tau against the delay from run to run there; their sum (the lag to
    # 63 % of a step) is what is stable
    assert u["gain"] == pytest.approx(0.76, abs=0.15)
    assert 0.45 <= u["tau_s"] + u["delay_s"] <= 1.05 and 0.0 <= u["delay_s"] <= 0.35, u
    check_written(out, doc, "ur")
    base = load_vehicle("arducopter-sitl")
    veh = load_vehicle(str(out))
    assert (veh.delays[1], veh.delays[2]) == (base.delays[1], base.delays[2])  # kept
