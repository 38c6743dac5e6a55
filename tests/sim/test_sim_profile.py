"""``rti-nmpc profile`` and the qpsolvers back-end comparison."""

import json
import math

import numpy as np
import pytest

from rti_nmpc import NmpcConfig, OsqpSettings, Reference, RtiController, Vehicle
from rti_nmpc.model import rk4_step
from rti_nmpc.paths import Circle


def test_profile_cli_writes_documented_json(tmp_path):
    from cli.main import main

    out = tmp_path / "p.json"
    png = tmp_path / "p.png"
    code = main(
        ["profile", "--horizons", "3,6", "--steps", "30", "--json", str(out), "--plot", str(png)]
    )
    assert code == 0
    data = json.loads(out.read_text())
    assert [h["N"] for h in data["horizons"]] == [3, 6]
    for h in data["horizons"]:
        for key in ("total_ms", "feedback_ms", "preparation_ms"):
            st = h[key]
            assert 0 < st["p50"] <= st["p90"] <= st["p99"] <= st["p999"] <= st["max"]
        assert h["total_ms"]["p50"] >= h["feedback_ms"]["p50"]
        assert h["qp_iters"]["max"] >= h["qp_iters"]["p50"] >= 1
        assert sum(h["status_counts"].values()) == 30
        assert h["tracking_cost"] > 0 and h["max_abs_u"] <= 1.0
        assert h["deadline_misses"]["sample_period"] <= 1  # the first step includes setup
        bd = h["breakdown_ms"]  # (the compiled C-API path: numba and the osqp wheel here)
        if bd is not None:
            prep, fb = h["preparation_ms"]["p50"], h["feedback_ms"]["p50"]
            for phase, osqp in (("preparation", "osqp_update"), ("feedback", "osqp_solve")):
                assert 0 < bd[f"{phase}_{osqp}"]["p50"] <= bd[f"{phase}_compiled"]["p50"]
                assert bd[f"{phase}_python"]["p50"] > 0
            # the parts are of the same steps: compiled + Python medians near the phase's
            assert (
                bd["feedback_compiled"]["p50"] <= fb and bd["preparation_compiled"]["p50"] <= prep
            )
    assert png.stat().st_size > 10_000
    assert data["budget_ms"] == 0.5  # the deadline


def test_profile_cli_rejects_bad_horizons(capsys):
    from cli.main import main

    assert main(["profile", "--horizons", "7,x"]) == 2
    err = capsys.readouterr().err
    assert "--horizons" in err and "Traceback" not in err


def test_qpsolvers_problem_has_the_same_solution():
    qpsolvers = pytest.importorskip("qpsolvers")
    from sim.backends import qpsolvers_problem

    veh = Vehicle.m100()
    ref = Reference(Circle.paper(), math.pi / 20)
    tight = OsqpSettings(
        eps_abs=1e-9, eps_rel=1e-9, max_iter=50000, time_limit_s=0.0, polishing=True
    )
    ctrl = RtiController(veh, ref, NmpcConfig(osqp=tight, kernels="numpy"))
    x = np.zeros(8)
    for k in range(15):
        res = ctrl.step(x, 0.1 * k)
        x = rk4_step(veh.with_gain_error(1.3), x, res.u0, 0.1, 5)
    problem = qpsolvers_problem(ctrl.qp)
    sol = qpsolvers.solve_problem(
        problem,
        solver="osqp",
        eps_abs=1e-10,
        eps_rel=1e-10,
        polishing=True,
        max_iter=100000,
        verbose=False,
    )
    assert sol.found
    iu = ctrl.qp.iu[0]
    np.testing.assert_allclose(sol.x[iu : iu + 4], ctrl.U[0], atol=1e-5)
    # the converted problem has the equalities (x0 + dynamics) and the input bounds
    assert problem.A.shape[0] == 8 * (ctrl.n_stages + 1) + 1  # + the hard slack (s = 0)
    assert np.all(problem.lb[ctrl.qp.iu[:, None] + np.arange(4)] == -1.0)
