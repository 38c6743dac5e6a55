"""The paper's Appendix F claims (SPEC section 6) as assertions on the CLI's JSON metrics.

Each run goes through ``rti-nmpc sim SCENARIO [overrides] --json PATH`` (``main``), so
these tests cover the file -> simulation -> metrics -> JSON path. Durations are
shortened where the claim allows it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from cli.main import main


def metrics(tmp_path: Path, *argv: str) -> dict[str, Any]:
    out = tmp_path / ("m-" + "-".join(a.strip("-") for a in argv).replace("/", "_") + ".json")
    assert main(["sim", *argv, "--json", str(out), "-q"]) == 0
    data = json.loads(out.read_text())
    m = data["metrics"]
    # every command within u_max, in every run
    assert m["max_abs_u"] <= data["controller"]["u_max"] + 1e-12
    assert not m["diverged"] or "sine-gust-unstable" in argv
    return m


def test_circle_nmpc_converges_faster_than_lbsc_and_uses_more_input(tmp_path: Path) -> None:
    nmpc = metrics(tmp_path, "circle", "--controller", "nmpc")
    lbsc = metrics(tmp_path, "circle", "--controller", "lbsc")
    assert nmpc["converge_time_s"] is not None
    assert lbsc["converge_time_s"] is None or nmpc["converge_time_s"] < lbsc["converge_time_s"]
    assert nmpc["converge_time_s"] < 5.0  # measured 1.2 s (LBSC: 33.9 s)
    assert nmpc["rmse_pos_tail_m"] < lbsc["rmse_pos_tail_m"]
    # NMPC uses the input range more fully: its peak |u_i| is at least LBSC's on every axis
    assert all(
        a >= b - 1e-9
        for a, b in zip(nmpc["max_abs_u_per_axis"], lbsc["max_abs_u_per_axis"], strict=True)
    )
    assert sum(nmpc["max_abs_u_per_axis"]) > sum(lbsc["max_abs_u_per_axis"]) + 0.5


@pytest.mark.parametrize(
    ("vt", "cost", "collides"),
    [
        ("0.6", "--no-obstacle-cost", True),
        ("0.6", "--obstacle-cost", False),
        ("0.3", "--no-obstacle-cost", False),
        ("0.3", "--obstacle-cost", False),
    ],
)
def test_gap_collision_claims(tmp_path: Path, vt: str, cost: str, collides: bool) -> None:
    m = metrics(tmp_path, "gap", "--vt", vt, cost, "--duration", "5")
    assert m["collided"] is collides
    # with a margin, so the claim does not hinge on rounding
    if collides:
        assert m["min_obstacle_clearance_m"] < -0.05
    else:
        assert m["min_obstacle_clearance_m"] > 0.05


def test_instability_case_diverges_without_the_constraint_and_not_with_it(tmp_path: Path) -> None:
    off = metrics(tmp_path, "sine-gust-unstable", "--no-stability", "--duration", "35")
    on = metrics(tmp_path, "sine-gust-unstable", "--stability", "--duration", "35")
    assert off["diverged"] and off["converge_time_s"] is None
    assert not on["diverged"] and on["rmse_pos_tail_m"] < 0.2
    assert on["fallback_steps"] == 0  # the constraint itself, not a fallback to h(x), stabilizes


def test_sine_gust_nmpc_n7_tracks_despite_gusts_and_lbsc_shows_error(tmp_path: Path) -> None:
    n7 = metrics(tmp_path, "sine-gust", "--duration", "26")
    lbsc = metrics(tmp_path, "sine-gust", "--controller", "lbsc", "--duration", "26")
    n2 = metrics(tmp_path, "sine-gust", "--horizon", "2", "--stability", "--duration", "26")
    assert n7["max_pos_error_m"] < 0.1 and not n2["diverged"]
    assert lbsc["rmse_pos_m"] > 2.0 * n7["rmse_pos_m"]
    assert lbsc["max_pos_error_m"] > 1.5 * n7["max_pos_error_m"]
