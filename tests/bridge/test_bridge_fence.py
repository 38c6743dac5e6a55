"""bridge.fence (the geofence of ``fly`` and the identification step test) and its use in flight.

Unit tests: the ``--fence`` syntax and its errors, margins/contains against hand-computed values
and as properties (hypothesis), the dense path check, the prediction check, the defaults derived
from every built-in scenario. Stub flights (loopback, bridge.testing): a path outside the fence
is refused before anything is armed (exit 2); a fence crossed in flight (measured, predicted)
holds zero velocity, lands and exits 7, and the JSON says where and why.
"""

import json
import math
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from bridge import fence as fz
from bridge import testing as bt
from bridge._simapi import Gust, builtin_scenarios, load_scenario
from bridge.cli import EXIT_CODES
from bridge.flight import EXIT_FENCE, Flight, FlyOptions
from cli.main import build_parser, main
from identify.excite import excitation_fence
from rti_nmpc.errors import ConfigError


class LineRef:
    """A reference moving from ``p0`` with constant velocity ``v`` (m, m/s, scenario frame)."""

    def __init__(self, p0, v):
        self.p0, self.v = np.asarray(p0, float), np.asarray(v, float)

    def sample(self, t_s, psi_hint=None):
        t = np.atleast_1d(np.asarray(t_s, float))
        state = np.zeros((t.size, 8))
        state[:, :3] = self.p0 + t[:, None] * self.v
        return SimpleNamespace(state=state)


# -- the --fence syntax -------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("text", "expect"),
    [
        ("box:3", {"shape": "box", "x_m": (-3.0, 3.0), "y_m": (-3.0, 3.0)}),
        ("box:3,2.5", {"shape": "box", "x_m": (-3.0, 3.0), "y_m": (-2.5, 2.5)}),
        ("box:-1..8,-2..0.5", {"shape": "box", "x_m": (-1.0, 8.0), "y_m": (-2.0, 0.5)}),
        ("radius:5", {"shape": "radius", "radius_m": 5.0}),
        ("alt:0.5..8", {"min_alt_m": 0.5, "max_alt_m": 8.0}),
        ("alt:..8", {"min_alt_m": None, "max_alt_m": 8.0}),
        ("alt:1..", {"min_alt_m": 1.0, "max_alt_m": None}),
        ("margin:2", {"margin_m": 2.0, "shape": None}),
        (
            "radius:5 alt:0.5..8",
            {"shape": "radius", "radius_m": 5.0, "min_alt_m": 0.5, "max_alt_m": 8.0},
        ),
        ("  BOX:2;alt:1e0..4 ; margin:0 ", {"x_m": (-2.0, 2.0), "min_alt_m": 1.0, "margin_m": 0}),
    ],
)
def test_parse_fence_spec(text, expect):
    spec = fz.parse_fence_spec(text)
    for key, value in expect.items():
        assert getattr(spec, key) == value, key
    assert spec.text == text


@pytest.mark.parametrize(
    ("text", "says"),
    [
        ("", "at least one part"),
        ("box", "KEY:VALUE"),
        ("box:", "KEY:VALUE"),
        ("box:0", "half-widths > 0"),
        ("box:-2", "half-widths > 0"),
        ("box:1,2,3", "box:HX,HY"),
        ("box:a,b", "half-widths"),
        ("box:1..,2", "both ends"),
        ("radius:0", "radius > 0"),
        ("radius:nan", "radius > 0"),
        ("radius:inf", "radius > 0"),
        ("alt:abc", "MIN..MAX"),
        ("alt:..", "at least one end"),
        ("margin:-1", "margin >= 0"),
        ("wall:3", "unknown part 'wall'"),
        ("box:3 box:2", "shape is given twice"),
        ("box:3 radius:2", "shape is given twice"),
        ("alt:1..2 alt:3..4", "alt is given twice"),
    ],
)
def test_bad_fence_specs_name_the_option_and_the_fix(text, says):
    with pytest.raises(fz.FenceError) as ei:
        fz.parse_fence_spec(text)
    msg = str(ei.value)
    assert msg.startswith("--fence: invalid value")
    assert says in msg
    assert isinstance(ei.value, ValueError) and isinstance(ei.value, ConfigError)


@pytest.mark.parametrize(
    ("kwargs", "says"),
    [
        ({"shape": "cylinder"}, "'box' or 'radius'"),
        ({"x_min_m": 1.0, "x_max_m": 2.0}, "must contain the start point"),
        ({"y_min_m": -1.0, "y_max_m": -0.5}, "must contain the start point"),
        ({"x_min_m": 0.0, "x_max_m": 0.0}, "MIN < MAX"),
        ({"shape": "radius", "radius_m": 0.0}, "radius > 0"),
        ({"min_alt_m": 5.0, "max_alt_m": 5.0}, "MIN < MAX"),
        ({"min_alt_m": 6.0, "max_alt_m": 2.0}, "MIN < MAX"),
        ({"min_alt_m": -1.0}, "MIN >= 0"),
        ({"max_alt_m": math.nan}, "finite maximum altitude"),
        ({"x_max_m": math.inf}, "finite numbers"),
    ],
)
def test_invalid_fences_are_refused(kwargs, says):
    with pytest.raises(fz.FenceError, match="--fence") as ei:
        fz.Fence(**kwargs)
    assert says in str(ei.value)


def test_fence_is_frozen_and_round_trips_through_its_spec():
    f = fz.Fence("box", -1.0, 8.0, -2.0, 0.5, 0.0, 0.5, 3.0)
    with pytest.raises(AttributeError):
        f.x_max_m = 3.0  # type: ignore[misc]
    ref = LineRef([0, 0, 1], [0, 0, 0])
    again = fz.derive_fence(ref, 1.0, [0, 0, 1], 0.0, spec=fz.parse_fence_spec(f.spec()))
    assert again == f
    c = fz.Fence.circle(4.0, 1.0, 9.0)
    assert fz.derive_fence(ref, 1.0, [0, 0, 1], 0.0, spec=fz.parse_fence_spec(c.spec())) == c


# -- margins and contains -----------------------------------------------------------------------
def test_box_margins_against_hand_computed_values():
    f = fz.Fence.box(3.0, 2.0, 0.5, 8.0).placed([10.0, -5.0], 1.0)  # altitude = z + 1
    ms = {m.bound: m.margin_m for m in f.margins([11.0, -4.5, 2.0])}
    assert ms == pytest.approx(
        {
            "x max": 2.0,
            "x min": 4.0,
            "y max": 1.5,
            "y min": 2.5,
            "min altitude": 2.5,
            "max altitude": 5.0,
        }
    )
    m = f.margin([11.0, -4.5, 2.0])
    assert (m.bound, m.margin_m, m.altitude_m) == ("y max", pytest.approx(1.5), 3.0)
    assert f.contains([11.0, -4.5, 2.0])
    # outside: x 3.4 m from the start (0.4 m beyond), altitude 0.3 m (0.2 m below)
    out = f.margin([13.4, -5.0, -0.7])
    assert out.bound == "x max" and out.margin_m == pytest.approx(-0.4)
    assert not f.contains([13.4, -5.0, -0.7])
    low = f.margin([10.0, -5.0, -0.7])
    assert low.bound == "min altitude" and low.margin_m == pytest.approx(-0.2)
    text = low.describe()
    assert "altitude 0.30 m is 0.20 m below the fence's min altitude (0.50 m)" in text
    assert f.distance_m([10.0, -5.0, 8.0]) == pytest.approx(-1.0)  # altitude 9 > 8
    assert f.margin([10.0, -5.0, 8.0]).bound == "max altitude"


def test_circle_margins_and_the_start_point_frame():
    f = fz.Fence.circle(5.0, 0.5, 8.0).placed([1.0, 1.0], 0.0)
    assert f.distance_m([4.0, 5.0, 4.0]) == pytest.approx(0.0, abs=1e-12)  # 3-4-5 on the circle
    assert f.contains([4.0, 5.0, 4.0])
    m = f.margin([7.0, 9.0, 4.0])
    assert m.bound == "radius" and m.margin_m == pytest.approx(-5.0)
    assert "10.00 m from the start point is 5.00 m beyond the fence radius" in m.describe()


finite = st.floats(-50, 50, allow_nan=False)
half = st.floats(0.05, 20)


@given(
    hx=half,
    hy=half,
    lo=st.floats(0, 5),
    band=st.floats(0.1, 20),
    cx=finite,
    cy=finite,
    off=finite,
    p=st.tuples(finite, finite, finite),
)
def test_box_contains_iff_every_bound_holds(hx, hy, lo, band, cx, cy, off, p):
    f = fz.Fence.box(hx, hy, lo, lo + band).placed([cx, cy], off)
    dx, dy, alt = p[0] - cx, p[1] - cy, p[2] + off
    inside = abs(dx) <= hx and abs(dy) <= hy and lo <= alt <= lo + band
    assert f.contains(p) == inside
    d = f.distance_m(p)
    expect = min(hx - abs(dx), hy - abs(dy), alt - lo, lo + band - alt)
    assert d == pytest.approx(expect, abs=1e-9)
    # a point moved by the fence's own displacement keeps its margin (the start-point frame)
    g = fz.Fence.box(hx, hy, lo, lo + band)
    assert g.distance_m([dx, dy, alt]) == pytest.approx(d, abs=1e-9)


@given(r=half, lo=st.floats(0, 5), band=st.floats(0.1, 20), p=st.tuples(finite, finite, finite))
def test_circle_margin_is_the_distance_to_the_nearest_face(r, lo, band, p):
    f = fz.Fence.circle(r, lo, lo + band)
    expect = min(r - math.hypot(p[0], p[1]), p[2] - lo, lo + band - p[2])
    assert f.distance_m(p) == pytest.approx(expect, abs=1e-9)
    assert f.contains(p) == (expect >= 0)


@given(pts=st.lists(st.tuples(finite, finite, finite), min_size=1, max_size=30))
def test_check_points_finds_the_worst_and_the_first_breach(pts):
    f = fz.Fence.box(10.0, 5.0, 0.0, 20.0)
    chk = f.check_points(np.array(pts), t_s=np.arange(len(pts)) * 0.5)
    d = [f.distance_m(p) for p in pts]
    assert chk.points == len(pts)
    assert chk.worst.margin_m == pytest.approx(min(d))
    assert chk.worst.index == int(np.argmin(d))
    outside = [i for i, v in enumerate(d) if v < 0]
    assert chk.ok == (not outside)
    if outside:
        assert chk.first_breach.index == outside[0]
        assert chk.first_breach.t_s == pytest.approx(outside[0] * 0.5)


def test_check_points_rejects_bad_shapes_and_non_finite_points():
    f = fz.Fence()
    with pytest.raises(ValueError, match=r"\(M, 3\+\)"):
        f.check_points(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="not finite"):
        f.check_points([[0.0, 0.0, 1.0], [np.nan, 0.0, 1.0]])
    with pytest.raises(ValueError, match="3 points but 2 times"):
        f.check_points(np.ones((3, 3)), [0.0, 1.0])
    assert f.check_points(np.zeros((0, 3))).ok


# -- path and prediction checks -----------------------------------------------------------------
def test_path_check_finds_when_the_path_leaves():
    ref = LineRef([0.0, 0.0, 2.0], [0.5, 0.0, 0.0])  # leaves x max 3 at t = 6 s
    f = fz.Fence.box(3.0, 3.0, 0.5, 5.0)
    assert f.check_path(ref, 5.9).ok
    chk = f.check_path(ref, 10.0)
    b = chk.first_breach
    assert not chk.ok and b.bound == "x max"
    assert 6.0 < b.t_s <= 6.0 + fz.PATH_STEP_S + 1e-9  # dense: within one step of the crossing
    assert chk.worst.margin_m == pytest.approx(3.0 - 5.0)
    # altitude too: climbing at 0.4 m/s from 2 m crosses 5 m at t = 7.5 s
    chk = f.check_path(LineRef([0, 0, 2.0], [0, 0, 0.4]), 10.0)
    b = chk.first_breach
    assert b.bound == "max altitude" and 7.5 <= b.t_s <= 7.5 + fz.PATH_STEP_S + 1e-9


def test_prediction_check():
    f = fz.Fence.box(2.0, 2.0, 0.5, 5.0).placed([0.0, 0.0], 1.0)
    assert f.check_prediction(None).ok and f.check_prediction(None).points == 0
    x_pred = np.zeros((8, 8))
    x_pred[:, 0] = np.linspace(0.0, 1.4, 8)  # x 0..1.4 m, altitude 1 m
    chk = f.check_prediction(x_pred, 3.0, 0.1)
    assert chk.ok and chk.points == 8 and chk.worst.margin_m == pytest.approx(0.5)
    x_pred[5:, 2] = -0.7  # altitude 0.3 m from sample 5 on
    b = f.check_prediction(x_pred, 3.0, 0.1).first_breach
    assert b.index == 5 and b.t_s == pytest.approx(3.5) and b.bound == "min altitude"
    assert b.margin_m == pytest.approx(-0.2)
    with pytest.raises(ValueError):
        f.check_prediction(np.zeros((8, 2)))


@pytest.mark.parametrize("name", builtin_scenarios())
def test_derived_fence_contains_every_builtin_scenario_with_its_margins(name):
    sc = load_scenario(name)
    alt = max(1.0, float(sc.x0[2]))
    off = alt - float(sc.x0[2])
    t_end = (sc.n_steps + sc.nmpc.horizon) * sc.dt_s
    f = fz.derive_fence(sc.reference(), t_end, sc.x0, off, alt)
    chk = f.check_path(sc.reference(), t_end)
    assert chk.ok
    # horizontally 1 m around the path's bounding box, 0.5 m below its lowest point (or the
    # take-off), never below 0.3 m, 1 m above its highest point
    pts = sc.reference().sample(fz.path_times(t_end)).state[:, :3]
    dx, dy = pts[:, 0] - sc.x0[0], pts[:, 1] - sc.x0[1]
    assert f.x_max_m == pytest.approx(max(0.0, dx.max()) + 1.0, abs=1e-9)
    assert f.x_min_m == pytest.approx(min(0.0, dx.min()) - 1.0, abs=1e-9)
    assert f.y_max_m == pytest.approx(max(0.0, dy.max()) + 1.0, abs=1e-9)
    alts = pts[:, 2] + off
    assert f.min_alt_m == pytest.approx(max(0.3, min(alts.min(), alt) - 0.5))
    assert f.max_alt_m == pytest.approx(max(alts.max(), alt) + 1.0)
    expect = min(1.0, alts.min() - f.min_alt_m, f.max_alt_m - alts.max())
    assert chk.worst.margin_m == pytest.approx(expect)


def test_derived_fence_parts_and_the_margin_option():
    ref = LineRef([0.0, 0.0, 2.0], [0.3, 0.4, 0.0])  # 5 m in 10 s along (0.6, 0.8)
    f = fz.derive_fence(ref, 10.0, [0.0, 0.0, 2.0], 0.0, spec=fz.FenceSpec(shape="radius"))
    assert f.shape == "radius" and f.radius_m == pytest.approx(6.0)
    f = fz.derive_fence(ref, 10.0, [0, 0, 2.0], 0.0, spec=fz.parse_fence_spec("margin:2"))
    assert (f.x_min_m, f.x_max_m, f.y_min_m, f.y_max_m) == pytest.approx((-2, 5, -2, 6))
    assert (f.min_alt_m, f.max_alt_m) == pytest.approx((1.5, 4.0))
    f = fz.derive_fence(ref, 10.0, [0, 0, 2.0], 0.0, spec=fz.parse_fence_spec("alt:..2.5"))
    assert (f.min_alt_m, f.max_alt_m) == pytest.approx((1.5, 2.5))
    with pytest.raises(fz.FenceError, match="MIN < MAX"):
        fz.derive_fence(ref, 10.0, [0, 0, 2.0], 0.0, spec=fz.parse_fence_spec("alt:..1"))


def test_excitation_box_is_a_fence():
    f = excitation_fence(np.array([2.0, -1.0, 4.0]), 3.0)
    assert f.contains([4.9, 1.9, 6.9]) and not f.contains([5.1, -1.0, 4.0])
    assert f.margin([2.0, -1.0, 0.9]).bound == "min altitude"
    assert excitation_fence(np.array([0.0, 0.0, 1.0]), 3.0).min_alt_m == 0.0  # clipped at 0


# -- fly: command line ---------------------------------------------------------------------------
def test_cli_fence_options_and_exit_code_7_documented(capsys):
    args = build_parser().parse_args(["fly", "--connect", "udpout:127.0.0.1:9", "--fence", "box:2"])
    assert args.fence == "box:2" and not args.no_fence
    args = build_parser().parse_args(["fly", "--connect", "udpout:127.0.0.1:9", "--no-fence"])
    assert args.fence is None and args.no_fence
    assert "  7    geofence" in EXIT_CODES
    for bad in (["--fence", "radius:-1"], ["--fence", "box:2", "--no-fence"]):
        assert main(["fly", "--connect", "udpout:127.0.0.1:9", *bad]) == 2  # argparse's error
    err = capsys.readouterr().err
    assert "--fence: invalid value 'radius:-1'; give a radius > 0 m" in err
    assert "not allowed with argument" in err


def test_cli_refuses_a_path_outside_the_fence_before_connecting(capsys):
    # nobody listens on port 9: the refusal comes before any connection attempt
    code = main(["fly", "--connect", "udpout:127.0.0.1:9", "--scenario", "gap", "--fence", "box:2"])
    assert code == 2
    err = capsys.readouterr().err
    assert "geofence: the scenario's reference path leaves the fence" in err
    assert "leaves the fence (box x -2.00..+2.00 m, y -2.00..+2.00 m" in err
    assert "farthest out: x +7.32 m from the start point is 5.32 m beyond the fence's x max" in err
    assert "nothing armed" in err and "--fence 'box:" in err  # suggests the default fence
    assert "connecting" not in err


# -- fly: stub flights ---------------------------------------------------------------------------
STUB = {"ready_after_s": 1.0}


def test_stub_flight_path_outside_the_fence_is_refused_and_nothing_armed(tmp_path):
    sc = load_scenario("circle").with_overrides(duration_s=10.0)
    result, stub = bt.fly_against_stub(
        "ardupilot",
        sc,
        duration_s=10.0,
        stub_overrides=STUB,
        fly_overrides={"fence": "alt:..2.5", "json_path": str(tmp_path / "f.json")},
    )
    assert result.exit_code == 2
    assert "reference path leaves the fence" in result.message
    assert "above the fence's max altitude (2.50 m)" in result.message
    assert not stub.armed and len(stub.setpoints) == 0
    assert not any("armed" in e for _, e in stub.events)
    assert stub.rx_messages == 0  # refused before connecting
    doc = json.loads((tmp_path / "f.json").read_text())
    refused = doc["flight"]["fence"]["refused"]
    assert refused["bound"] == "max altitude" and refused["margin_m"] < 0


def test_stub_flight_vehicle_outside_the_fence_with_origin_local_is_refused():
    sc = load_scenario("circle").with_overrides(duration_s=10.0)
    result, stub = bt.fly_against_stub(
        "ardupilot",
        sc,
        duration_s=10.0,
        stub_overrides={**STUB, "x0": (4.0, 0.0, 0.0, math.pi / 2, 0, 0, 0, 0)},
        fly_overrides={"origin": "local"},
    )
    assert result.exit_code == 2
    assert "the vehicle is outside the fence before take-off" in result.message
    assert "x +4.00 m from the start point" in result.message
    assert not stub.armed and not any("armed" in e for _, e in stub.events)


def _check_hold_then_land(result, stub):
    assert result.exit_code == EXIT_FENCE == 7, result.message + result.output
    t_land = next(t for t, e in stub.events if "-> LAND" in e)
    before = [s for s in stub.setpoints if t_land - 0.8 < s.t_s < t_land]
    assert before and all((s.vx, s.vy, s.vz, s.yaw_rate) == (0.0, 0.0, 0.0, 0.0) for s in before)
    assert "FENCE: geofence:" in result.output  # the line printed at the breach
    assert (
        result.log is not None
    )  # it flew, held, then LAND (touchdown: tests/sitl/test_sitl_fence)


def test_stub_flight_gust_pushes_the_vehicle_out_hold_land_exit_7(tmp_path):
    sc = load_scenario("circle").with_overrides(duration_s=12.0)
    # 4 m/s north (local ENU y = the scenario's x: the stub heads north) from 3 s on
    plant = replace(sc.plant, gusts=(Gust("y", 3.0, 3.0, 4.0),))
    result, stub = bt.fly_against_stub(
        "ardupilot",
        sc,
        duration_s=12.0,
        stub_overrides={**STUB, "plant": plant},
        fly_overrides={"json_path": str(tmp_path / "f.json")},
        out=None,
    )
    _check_hold_then_land(result, stub)
    assert "left the fence at t = " in result.message and "x max (+1.50 m)" in result.message
    breach = json.loads((tmp_path / "f.json").read_text())["flight"]["fence"]["breach"]
    assert breach["bound"] == "x max" and breach["margin_m"] < 0
    assert 3.0 < breach["t_s"] < 6.0  # during the gust
    assert breach["point_m"][0] > 1.5 and len(breach["local_enu_m"]) == 3  # pushed along x
    assert len(result.log) == pytest.approx(breach["t_s"] / 0.1, abs=1.5)


class _PredictsOut(Flight):
    """A flight whose controller predicts leaving the fence from t = 2 s (the prediction check)."""

    def controller_step(self, ctrl, lbsc, x, t, prepared):
        res = super().controller_step(ctrl, lbsc, x, t, prepared)
        if t >= 2.0 - 1e-9 and getattr(res, "x_pred", None) is not None:
            xp = res.x_pred.copy()
            xp[-1, 2] += 50.0  # the last predicted sample 50 m up
            res = res._replace(x_pred=xp)
        return res


def test_stub_flight_predicted_trajectory_out_hold_land_exit_7(monkeypatch, tmp_path):
    monkeypatch.setattr(bt, "Flight", _PredictsOut)
    sc = load_scenario("circle").with_overrides(duration_s=10.0)
    result, stub = bt.fly_against_stub(
        "ardupilot",
        sc,
        duration_s=10.0,
        stub_overrides=STUB,
        fly_overrides={"json_path": str(tmp_path / "f.json")},
    )
    _check_hold_then_land(result, stub)
    ahead = 0.7 + sc.controller_vehicle.max_delay_s  # x_pred[0] is at t + the dead time
    assert f"predicted trajectory (sample 7 of 7, {ahead:.2f} s ahead)" in result.message
    assert "above the fence's max altitude" in result.message
    fence = json.loads((tmp_path / "f.json").read_text())["flight"]["fence"]
    assert fence["breach"]["t_s"] == pytest.approx(2.0, abs=0.01)
    assert fence["breach"]["point_t_s"] == pytest.approx(2.0 + ahead, abs=0.01)
    assert fence["breach"]["bound"] == "max altitude" and fence["enabled"]
    # the measured trajectory never left the fence (only the prediction did)
    f = fz.Fence.from_dict(fence["fence"])
    assert f.spec() == fence["fence"]["spec"]
    assert f.check_points(result.log.state[:, :3]).ok


def test_no_fence_flies_through(tmp_path):
    sc = load_scenario("circle").with_overrides(duration_s=6.0)
    result, _stub = bt.fly_against_stub(
        "px4",
        sc,
        duration_s=6.0,
        stub_overrides=STUB,
        fly_overrides={"no_fence": True, "json_path": str(tmp_path / "f.json")},
    )
    assert result.exit_code == 0, result.message
    assert json.loads((tmp_path / "f.json").read_text())["flight"]["fence"] == {"enabled": False}


def test_flight_options_contradiction_is_a_config_error():
    with pytest.raises(ValueError, match="contradict"):
        Flight(FlyOptions(connect="udpout:127.0.0.1:9", fence="box:3", no_fence=True))
