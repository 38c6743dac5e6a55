"""The paper's claims (SPEC section 6, README "Claims and what we measure") checked on a
comparison set's metrics: the table ``rti-nmpc compare`` prints.

Each claim is evaluated from the metrics of the runs of one comparison set
(:mod:`sim.compare`), with the same thresholds as ``tests/sim/test_sim_claims.py``; a claim
whose runs are missing from the set (another ``--set``) is left out. A shortened run
(``--duration``) may make a claim fail: the table then says "no", with the figures.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from .textfmt import NEVER_CONVERGED, num


@dataclass(frozen=True)
class ClaimRow:
    """One row of the claims table: id, the paper's claim, our figure and whether it holds."""

    claim_id: str
    claim: str
    measured: str
    holds: bool

    def to_mapping(self) -> dict[str, Any]:
        """JSON-ready."""
        return {
            "id": self.claim_id,
            "claim": self.claim,
            "measured": self.measured,
            "holds": self.holds,
        }


Metrics = Mapping[str, Any]
Runs = Mapping[str, Metrics]


def _conv(m: Metrics) -> str:
    t = m.get("converge_time_s")
    return NEVER_CONVERGED if t is None else f"converges at {num(t, 's')}"


def _axes(m: Metrics) -> str:
    return " / ".join(f"{v:.2f}" for v in m.get("max_abs_u_per_axis", []))


def _err(m: Metrics) -> str:
    return (
        f"max error {num(m.get('max_pos_error_m'), 'm')}, RMSE {num(m.get('rmse_pos_m'), 'm')}"
        + (", diverged" if m.get("diverged") else "")
    )


def _clear(m: Metrics) -> str:
    c = m.get("min_obstacle_clearance_m")
    return "no obstacle" if c is None else f"clearance {c:+.3f} m"


def _circle(r: Runs, u_max: float) -> list[ClaimRow]:
    n, lb = r.get("NMPC N=7"), r.get("LBSC")
    if n is None or lb is None:
        return []
    tn, tl = n.get("converge_time_s"), lb.get("converge_time_s")
    per_n, per_l = n.get("max_abs_u_per_axis", []), lb.get("max_abs_u_per_axis", [])
    return [
        ClaimRow(
            "C1",
            "circle: NMPC converges faster than LBSC",
            f"NMPC {_conv(n)}, LBSC {_conv(lb)}; tail RMSE "
            f"{num(n.get('rmse_pos_tail_m'), 'm')} vs {num(lb.get('rmse_pos_tail_m'), 'm')}",
            tn is not None and (tl is None or tn < tl),
        ),
        ClaimRow(
            "C2",
            "circle: NMPC uses the input range more fully",
            f"peak |u_i| (x, y, z, psi): NMPC {_axes(n)}, LBSC {_axes(lb)}",
            bool(per_n)
            and len(per_n) == len(per_l)
            and all(a >= b - 1e-9 for a, b in zip(per_n, per_l, strict=True))
            and sum(per_n) > sum(per_l),
        ),
        ClaimRow(
            "C3",
            "circle: every command within u_max",
            f"max |u| NMPC {n.get('max_abs_u', float('nan')):.3f}, "
            f"LBSC {lb.get('max_abs_u', float('nan')):.3f} (u_max {u_max:g})",
            all(m.get("max_abs_u", float("inf")) <= u_max + 1e-12 for m in (n, lb)),
        ),
    ]


def _n2_rows(
    o2: Metrics | None,
    w2: Metrics | None,
    o2_claim: tuple[str, str],
    w2_claim: tuple[str, str],
    *,
    w2_fallbacks: bool = False,
) -> list[ClaimRow]:
    """The N = 2 rows, each (id, claim) left out when its run is missing: ``o2_claim``, that
    the run without the stability constraint diverges, and ``w2_claim``, that the run with it
    stays stable (its fallback steps shown too with ``w2_fallbacks``)."""
    out: list[ClaimRow] = []
    if o2 is not None:
        out.append(ClaimRow(*o2_claim, _err(o2), bool(o2.get("diverged"))))
    if w2 is not None:
        measured = _err(w2) + (f", fallbacks {w2.get('fallback_steps')}" if w2_fallbacks else "")
        out.append(ClaimRow(*w2_claim, measured, not w2.get("diverged")))
    return out


def _sine_gust(r: Runs, u_max: float) -> list[ClaimRow]:
    n7, w2 = r.get("NMPC N=7"), r.get("NMPC N=2 with stability")
    o2, lb = r.get("NMPC N=2 without stability"), r.get("LBSC")
    out = _n2_rows(
        o2,
        w2,
        ("S1", "sine-gust: N = 2 without the stability constraint can diverge"),
        ("S2", "sine-gust: N = 2 with the constraint stays stable"),
    )
    if n7 is not None:
        out.append(
            ClaimRow(
                "S3",
                "sine-gust: N = 7 tracks despite the gusts (max error < 0.1 m)",
                _err(n7),
                (n7.get("max_pos_error_m") or float("inf")) < 0.1,
            )
        )
        if lb is not None:
            ratio = (lb.get("rmse_pos_m") or 0.0) / max(n7.get("rmse_pos_m") or 1e-12, 1e-12)
            out.append(
                ClaimRow(
                    "S4",
                    "sine-gust: LBSC shows visible error (RMSE > 2 x N = 7's)",
                    f"LBSC {_err(lb)} ({num(ratio)} x N = 7)",
                    ratio > 2.0,
                )
            )
        twos = [m for m in (w2, o2) if m is not None]
        if twos:
            worst = max((m.get("rmse_pos_m") or 0.0) for m in twos)
            ratio = worst / max(n7.get("rmse_pos_m") or 1e-12, 1e-12)
            out.append(
                ClaimRow(
                    "S5",
                    "sine-gust: N = 2 shows visible error (RMSE > 2 x N = 7's)",
                    f"worst N = 2 RMSE {num(worst, 'm')} ({num(ratio)} x N = 7)",
                    ratio > 2.0,
                )
            )
    return out


def _unstable(r: Runs, u_max: float) -> list[ClaimRow]:
    o2, w2 = r.get("NMPC N=2 without stability"), r.get("NMPC N=2 with stability")
    return _n2_rows(
        o2,
        w2,
        ("S1'", "badly chosen weights: N = 2 without the constraint diverges"),
        ("S2", "badly chosen weights: N = 2 with the constraint stays stable"),
        w2_fallbacks=True,
    )


def _gap(r: Runs, u_max: float) -> list[ClaimRow]:
    a_on, a_off = r.get("v_t=0.3 with obstacle cost"), r.get("v_t=0.3 without obstacle cost")
    b_on, b_off = r.get("v_t=0.6 with obstacle cost"), r.get("v_t=0.6 without obstacle cost")
    out: list[ClaimRow] = []
    slow = [m for m in (a_off, a_on) if m is not None]
    if slow:
        out.append(
            ClaimRow(
                "G1",
                "gap, v_t = 0.3: no collision",
                "; ".join(_clear(m) for m in slow) + " (without / with the cost)",
                all(m.get("collided") is False for m in slow),
            )
        )
    if b_off is not None:
        out.append(
            ClaimRow(
                "G2",
                "gap, v_t = 0.6 without obstacle cost: enters the collision region",
                _clear(b_off),
                b_off.get("collided") is True,
            )
        )
    if b_on is not None:
        out.append(
            ClaimRow(
                "G3",
                "gap, v_t = 0.6 with the obstacle cost: avoids it",
                _clear(b_on),
                b_on.get("collided") is False,
            )
        )
    if a_on is not None and b_on is not None:
        ta, tb = a_on.get("traversal_time_x3m_s"), b_on.get("traversal_time_x3m_s")
        out.append(
            ClaimRow(
                "G4",
                "gap: lower v_t is slower (time to reach x = 3 m)",
                f"v_t 0.3: {num(ta, 's')}, v_t 0.6: {num(tb, 's')}",
                tb is not None and (ta is None or ta > tb),
            )
        )
    return out


def _dead_time(r: Runs, u_max: float) -> list[ClaimRow]:
    comp, off = r.get("NMPC, dead time compensated"), r.get("NMPC, compensation off")
    out: list[ClaimRow] = []
    if comp is not None and off is not None:
        tc, to = comp.get("rmse_pos_tail_m") or float("inf"), off.get("rmse_pos_tail_m")
        out.append(
            ClaimRow(
                "D1",
                "(ours) dead time compensated: no limit cycle (tail <= 0.01 m)",
                f"tail {num(tc, 'm')}, saturation {num(100 * comp['saturation_fraction'], '%')}; "
                f"compensation off: tail {num(to, 'm')}, "
                f"saturation {num(100 * off['saturation_fraction'], '%')}",
                tc <= 0.01 and (to is None or tc < to),
            )
        )
    mis = [
        (k, r[k])
        for k in ("NMPC, plant 0.15 s (model 0.3 s)", "NMPC, plant 0.45 s (model 0.3 s)")
        if k in r
    ]
    if mis:
        out.append(
            ClaimRow(
                "D2",
                "(ours) plant dead time 50 % off the model's: still tracks (tail <= 0.01 m)",
                "; ".join(
                    f"{k.split(',')[1].strip()}: tail {num(m.get('rmse_pos_tail_m'), 'm')}"
                    for k, m in mis
                ),
                all((m.get("rmse_pos_tail_m") or float("inf")) <= 0.01 for _, m in mis),
            )
        )
    return out


def _lemniscate_dead_time(r: Runs, u_max: float) -> list[ClaimRow]:
    comp, off = r.get("NMPC, dead time compensated"), r.get("NMPC, compensation off")
    if comp is None or off is None:
        return []
    tc, to = comp.get("rmse_pos_tail_m") or float("inf"), off.get("rmse_pos_tail_m")
    return [
        ClaimRow(
            "D3",
            "(ours) lemniscate with noise and a gust, 0.3 s dead time, compensated",
            f"tail {num(tc, 'm')} (compensation off: {num(to, 'm')})",
            tc <= 0.01 and (to is None or tc < to),
        )
    ]


CLAIM_SETS: dict[str, Callable[[Runs, float], list[ClaimRow]]] = {
    "circle": _circle,
    "sine-gust": _sine_gust,
    "sine-gust-unstable": _unstable,
    "gap": _gap,
    "circle-arducopter": _dead_time,
    "lemniscate-arducopter": _lemniscate_dead_time,
}


def claims_for(
    set_name: str, rows: Sequence[Mapping[str, Any]], u_max: float = 1.0
) -> list[ClaimRow]:
    """The claims of comparison set ``set_name`` evaluated on its result rows
    (``{"label", "metrics"}`` per run, as :func:`sim.compare.run_set` returns them)."""
    fn = CLAIM_SETS.get(set_name)
    if fn is None:
        return []
    runs = {str(r["label"]): r["metrics"] for r in rows}
    return fn(runs, u_max)


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def claims_markdown(claims: Sequence[ClaimRow]) -> str:
    """The claims as a Markdown table (``|`` inside a cell escaped)."""
    lines = ["| # | Paper's claim | Our measured figure | Reproduced |", "|---|---|---|---|"]
    for c in claims:
        lines.append(
            f"| {c.claim_id} | {_cell(c.claim)} | {_cell(c.measured)} | "
            f"{'yes' if c.holds else '**no**'} |"
        )
    return "\n".join(lines)
