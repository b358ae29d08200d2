"""`avic stability --map`: the measured outcome of the batch run over gamma x B, with the paper's
bound (eq. 51) and the implemented loop's linear limit (stability.analyse) drawn on it.

Each point is one run of the scenario (avic_sim.sweep, so the table resumes) and is classed:
- contact lost: f_n below the contact threshold in more than LOST_FRACTION of the run (after
  the 0.5 s transient);
- ringing: the rms force error after the transient above RINGING_N;
- settled otherwise.
The bounds are computed per B value (M and xi from the scenario; eq. 51 per axis, the smaller
one drawn); the linear limit is the smallest over the scenario's stiffness values.
"""
from __future__ import annotations

from pathlib import Path

from avic_control.scenario import load_scenario
from avic_control.stability import analyse, paper_bound
from avic_ros.progress import phase
from avic_sim.sweep import Axis, Sweep, execute, point_id

SETTLED, RINGING, LOST = "settled", "ringing", "contact lost"
RINGING_N = 1.0         # N: 5 % of the 20 N set-point; a settled flat run stays near 0.03 N
LOST_FRACTION = 0.01


def outcome(row: dict) -> str | None:
    """The class of a sweep row (None: the run failed)."""
    if row.get("status") != "ok":
        return None
    if row["contact_lost_fraction"] > LOST_FRACTION:
        return LOST
    return RINGING if row["force.rms_error_N"] > RINGING_N else SETTLED


def bounds(scenario: str, sets: dict, b: float) -> dict:
    """eq. 51 (the smaller axis) and the loop's linear limit for damping b on both axes."""
    sc = load_scenario(scenario, {**sets, "avic.B": [b, b]})
    xi = sc.period_s
    return {"paper_eq51": min(paper_bound(m, b, xi) for m in sc.avic["M"]), "loop": analyse(sc).limit}


def stability_map(scenario: str, gammas, bs, out: Path, sets: dict | None = None, *, workers: int | None = None,
                  progress: bool | None = None) -> dict:
    """Run the map into out (sweep.parquet / .csv); {gammas, bs, outcome: {(gamma, b): class}, bounds: {b: ...}}."""
    sets = sets or {}
    sweep = Sweep(scenario, (Axis("avic.gamma", tuple(gammas)), Axis("avic.B", tuple(bs))), "avic", "dls", sets)
    rows = {r["point"]: r for r in execute(sweep, Path(out), workers=workers, progress=progress)}
    classes = {(g, b): outcome(rows[point_id({"avic.gamma": g, "avic.B": b})]) for g in gammas for b in bs}
    with phase("avic stability", f"the linear bounds of {len(bs)} dampings (eq. 51, the discrete loop)",
               enabled=progress is not False):
        limits = {b: bounds(scenario, sets, b) for b in bs}
    return {"gammas": list(gammas), "bs": list(bs), "outcome": classes, "bounds": limits}
