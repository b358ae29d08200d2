"""The paper's headline claims recomputed: overshoot reduction, manipulability gain, Table 1.

The paper's stiffness changes are steps, under which the overshoot reduction does not
reproduce (docs/paper.md); `transition_study` repeats the classical/AVIC comparison with
each change ramped over a transition time instead, to find where, if anywhere, it does.
"""
from __future__ import annotations

import copy
import dataclasses
import itertools

import numpy as np

from avic_control.plant.environment import StiffnessSchedule
from avic_control.robot_model import PlanarArm
from avic_control.scenario import Scenario, build_arm
from avic_sim import paper
from avic_sim.simulator import run, run_metrics


def table1_check(arm: PlanarArm) -> list:
    """FK and index of each printed joint triple vs the printed position and index.

    The band is the range over the printed angles +- 0.005 rad (their rounding), evaluated on a
    3 x 3 x 3 grid of that box; a printed value inside it is consistent with the printed angles.
    """
    rows = []
    offsets = np.array(list(itertools.product((-1, 0, 1), repeat=arm.n))) * paper.ANGLE_ROUNDING_RAD
    for i, r in enumerate(paper.TABLE1, start=1):
        for method, cols in (("dls", slice(2, 5)), ("dls-sa", slice(6, 9))):
            q = r[cols]
            w_printed = r[5] if method == "dls" else r[9]
            box = q + offsets
            xy = np.array([arm.fk(b) for b in box]) * 100
            ws = np.array([arm.manipulability(b) for b in box]) * 1e4
            pos = arm.fk(q) * 100
            w = arm.manipulability(q) * 1e4
            rows.append({
                "row": i, "ik": method, "q_rad": q.tolist(),
                "printed_xy_cm": r[:2].tolist(), "fk_xy_cm": pos.round(3).tolist(),
                "position_error_cm": float(np.hypot(*(pos - r[:2]))),
                "position_in_band": bool(np.all((xy.min(0) - 0.05 <= r[:2]) & (r[:2] <= xy.max(0) + 0.05))),
                "printed_index_cm2": float(w_printed), "index_cm2": round(float(w), 3),
                "index_in_band": bool(ws.min() - 0.005 <= w_printed <= ws.max() + 0.005),
            })
    return rows


def table1_reachable(arm: PlanarArm, logs: dict) -> list:
    """Per row of Table 1: the largest index the arm reaches over its self-motion
    (PlanarArm.max_manipulability; no collision model) where the printed DLS+SA angles put the
    tool (the printed positions are ~1 cm off those, table1_check), beside the printed indices;
    and each run's own index at its sample nearest the printed position, with the largest one
    reachable at that sample's position (cm^2, cm)."""
    rows = []
    for i, r in enumerate(paper.TABLE1, start=1):
        p = r[:2] / 100
        row = {"row": i, "printed_xy_cm": r[:2].tolist(), "printed_dls_cm2": float(r[5]),
               "printed_dls_sa_cm2": float(r[9]), "max_at_printed_sa_cm2": arm.max_manipulability(arm.fk(r[6:9]))[0] * 1e4}
        for name, log in logs.items():
            k = int(np.argmin(np.hypot(*(log.x - p).T)))
            row[f"{name}_cm2"] = float(log.manipulability[k] * 1e4)
            row[f"{name}_distance_cm"] = float(np.hypot(*(log.x[k] - p)) * 100)
            row[f"max_at_{name}_cm2"] = arm.max_manipulability(log.x[k])[0] * 1e4
        rows.append(row)
    return rows


def table1_gain_pct() -> dict:
    """The manipulability gain Table 1's printed indices give, two ways."""
    d, s = paper.TABLE1[:, 5], paper.TABLE1[:, 9]
    return {"mean_of_row_gains_pct": float(np.mean(s / d - 1) * 100),
            "gain_of_means_pct": float((s.mean() / d.mean() - 1) * 100)}


def reduction_pct(reference: float, value: float) -> float:
    return float((reference - value) / reference * 100) if reference else float("nan")


TRANSITIONS_S = (0.0, 0.05, 0.2, 0.5, 1.0)
"""The transition times `avic compare` tries beside the step (s)."""


def with_transition(scenario: Scenario, transition_s: float) -> Scenario:
    """The scenario with every stiffness change ramped over transition_s (0: a step)."""
    raw = copy.deepcopy(scenario.raw)
    raw["stiffness"]["transition_s"] = float(transition_s)
    st = scenario.stiffness
    return dataclasses.replace(scenario, stiffness=StiffnessSchedule(st.times_s, st.k_e, transition_s), raw=raw)


def transition_study(scenario: Scenario, transitions_s=TRANSITIONS_S, ik: str = "dls",
                     progress: bool | None = None) -> list:
    """Per transition time: classical and AVIC overshoot after each change (N) and AVIC's reduction (%)."""
    rows = []
    for transition in transitions_s:
        sc = with_transition(scenario, transition)
        cl, av = (run_metrics(run(sc, ctrl, ik, progress=progress))["force"]["overshoot_N"]
                  for ctrl in ("classical", "avic"))
        rows.append({"transition_s": float(transition), "classical_N": cl, "avic_N": av,
                     "reduction_pct": [reduction_pct(c, a) for c, a in zip(cl, av)]})
    return rows


RUNS = (("classical", "dls"), ("avic", "dls"), ("avic", "dls-sa"))
"""The runs a comparison makes, as (controller, ik), named 'controller+ik'."""


def compare_runs(scenario: Scenario, progress: bool | None = None) -> dict:
    """The RUNS of the scenario: 'controller+ik' -> RunLog."""
    return {f"{ctrl}+{ik}": run(scenario, ctrl, ik, progress=progress) for ctrl, ik in RUNS}


def compare(scenario: Scenario, progress: bool | None = None, transitions_s=TRANSITIONS_S, logs: dict | None = None) -> dict:
    """Classical vs AVIC (same IK) and DLS vs DLS+SA (AVIC), with the paper's numbers beside;
    logs: compare_runs' (made here if None)."""
    logs = compare_runs(scenario, progress) if logs is None else logs
    runs = {name: run_metrics(log) for name, log in logs.items()}
    cl, av, sa = runs["classical+dls"], runs["avic+dls"], runs["avic+dls-sa"]
    arm = build_arm(scenario)
    per_switch = [reduction_pct(c, a) for c, a in zip(cl["force"]["overshoot_N"], av["force"]["overshoot_N"])]
    best = max(per_switch) if per_switch else float("nan")
    gain = (sa["manipulability"]["mean"] / av["manipulability"]["mean"] - 1) * 100
    return {
        "scenario": scenario.name,
        "runs": runs,
        "overshoot_reduction_pct": {
            "per_switch": per_switch, "best": best, "paper": paper.OVERSHOOT_REDUCTION_PCT,
            "matches_paper": bool(abs(best - paper.OVERSHOOT_REDUCTION_PCT) < 5.0),
        },
        "manipulability_gain_pct": {
            "mean_index": gain, "paper": paper.MANIPULABILITY_GAIN_PCT,
            "matches_paper": bool(abs(gain - paper.MANIPULABILITY_GAIN_PCT) < 1.0),
        },
        "table1": {"gain_from_printed_indices": table1_gain_pct(), "rows": table1_check(arm),
                   "reachable": table1_reachable(arm, {"dls": logs["avic+dls"], "dls_sa": logs["avic+dls-sa"]})},
        "transition_study": transition_study(scenario, transitions_s, progress=progress) if transitions_s else [],
    }
