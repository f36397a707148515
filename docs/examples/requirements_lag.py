"""Requirements on a problem with known answers: docs/requirements.md's table and figure.

    python docs/examples/requirements_lag.py      # writes docs/requirements/lag.json and lag.png

``u = k (r - y)`` on ``P = 1/(s + 1)^3`` (:func:`ctpg.systems.linear.lag_problem`): the cost alone
wants ``k* = 4.75``; a hard disk-margin requirement (8 dB, 30 deg) stops ``k`` where python-control's
``disk_margins`` says the disk margin reaches the required one; a pole requirement
(``max Re <= -0.3``) where ``-1 + k^(1/3)/2 = -0.3``, ``k = 1.4^3``; a soft one (weight 50) settles
between. Every run is BFGS (60 iterations a round) from ``k0``.
"""

from __future__ import annotations

import json
from pathlib import Path

import control
import numpy as np
import scipy.optimize as so

import ctpg
from ctpg.model.requirements import disk_for
from ctpg.reporting.figures import new_figure, save
from ctpg.systems.linear import lag_gain, lag_problem

OUT = Path(__file__).resolve().parents[1] / "requirements"
POINT = ctpg.OperatingPoints(t=[0.0], s=[[0.0, 0.0, 0.0]], r=[[0.0]])
PHASES = (ctpg.BFGS(iterations=60),)


def control_alpha(k: float) -> float:
    return float(control.disk_margins(control.tf([k], [1, 3, 3, 1]), np.logspace(-1, 1, 20001))[0])


def main() -> None:
    ctpg.set_dtype("float64")
    k_margin = so.brentq(lambda k: control_alpha(k) - disk_for(8.0, 30.0), 0.5, 7.0, xtol=1e-12)
    runs = {
        "no requirement": (1.0, ()),
        "hard margins, feasible start k0 = 1": (1.0, (ctpg.Margins(8.0, 30.0, at=POINT),)),
        "hard margins, infeasible start k0 = 5": (5.0, (ctpg.Margins(8.0, 30.0, at=POINT),)),
        "hard margins, inactive (1.5 dB, 10 deg)": (1.0, (ctpg.Margins(1.5, 10.0, at=POINT),)),
        "hard poles, max Re <= -0.3, k0 = 5": (5.0, (ctpg.Poles(max_real=-0.3, at=POINT),)),
        "soft margins, weight 50, k0 = 5": (5.0, (ctpg.Margins(8.0, 30.0, at=POINT, hard=False, weight=50.0),)),
    }
    known = {"no requirement": 4.75, "hard margins, feasible start k0 = 1": k_margin,
             "hard margins, infeasible start k0 = 5": k_margin, "hard margins, inactive (1.5 dB, 10 deg)": 4.75,
             "hard poles, max Re <= -0.3, k0 = 5": 1.4**3}
    rows, histories = [], {}
    for label, (k0, reqs) in runs.items():
        res = ctpg.tune(lag_problem(k0, reqs), phases=PHASES)
        h = res.history
        m = res.state.multipliers
        rows.append({"run": label, "k": lag_gain(res.params_final), "known k": known.get(label), "cost J": res.J_final,
                     "iterations": len(h) - 1, "evaluations": h[-1].evaluations, "rounds": m.round if m is not None else 0,
                     "violating points at the end": int(h[-1].extra.get("margins_violations", h[-1].extra.get("poles_violations", 0)))})
        histories[label] = h
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "lag.json").write_text(json.dumps({"k_margin_python_control": k_margin, "runs": rows}, indent=2) + "\n")

    fig = new_figure((11.0, 4.2))
    ax_k, ax_h = fig.subplots(1, 2)
    ks = np.linspace(0.3, 7.5, 300)
    ax_k.plot(ks, [control_alpha(k) for k in ks], color="k", lw=1.2, label="disk margin of L = k/(s+1)^3 (python-control)")
    ax_k.axhline(disk_for(8.0, 30.0), color="C3", ls="--", lw=1.0, label="required: 8 dB and 30 deg")
    for label, colour in (("hard margins, infeasible start k0 = 5", "C0"), ("no requirement", "C2")):
        k = next(r["k"] for r in rows if r["run"] == label)
        ax_k.axvline(k, color=colour, lw=1.4, label=f"{label}: k = {k:.5f}")
    ax_k.set_xlabel("gain k")
    ax_k.set_ylabel("disk margin alpha")
    ax_k.legend(fontsize=7)
    ax_k.grid(alpha=0.3)
    for label in ("hard margins, feasible start k0 = 1", "hard margins, infeasible start k0 = 5", "hard poles, max Re <= -0.3, k0 = 5"):
        h = histories[label]
        key = "poles_worst" if "poles" in label else "margins_worst"
        ax_h.plot([r.evaluations for r in h], [r.extra[key] for r in h], lw=1.2, label=label)
    ax_h.axhline(0.0, color="k", lw=0.8)
    ax_h.set_yscale("symlog", linthresh=1e-4)
    ax_h.set_xlabel("cost-and-gradient evaluations")
    ax_h.set_ylabel("worst constraint value (> 0: violated)")
    ax_h.legend(fontsize=7)
    ax_h.grid(alpha=0.3)
    fig.suptitle("Hard requirements on the lag 1/(s+1)^3: the gain stops at the known bound")
    save(fig, OUT / "lag.png")
    for r in rows:
        print(r)


if __name__ == "__main__":
    main()
