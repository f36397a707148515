"""The spec's valid envelope (issue #34, part 3): which Monte-Carlo samples a row can be met in at all, with the
physical evidence, and each row's pass rate there.

Two rows of docs/requirements/spec.toml are out of any controller's reach in part of the uncertainty model:

- overshoot: a sample whose initial angle of attack (+-2 deg, with the fin at zero) already puts ``a_z(0)``
  beyond ``c + 0.10 c + 1`` on the command's side has overshot before the controller acts. Evidence: ``a_z(0)``,
  the plant's own output at the sample's initial state.
- settled, steady state and the fin command: a command beyond the fin's authority at the flight condition the
  response has reached at 3 s (``ctpg.systems.missile.trim.fin_authority``: the steady ``a_z`` that a trim
  with ``|delta| <= 30 deg`` holds there, on the sample's own airframe) cannot be held with a fin inside its
  limit, whatever the controller (docs/fin-limits.md, "The fin's authority").

The script reads the samples that ``ctpg validate`` wrote (``samples.csv``: the labels and each row's
robustness, judged with the hard fin limits), simulates them again with the same controller for the initial
output and the flight condition at 3 s, and prints and writes (``--json``) each row's pass rate over all
samples and inside its valid envelope, with Wilson 95 % intervals:

    ctpg validate missile --case spec --params docs/results/spec/params_best.npy --samples 10000 --seed 3401 \\
        --requirements docs/requirements/spec.toml --out /tmp/spec-validation
    .venv/bin/python docs/spec/envelope.py /tmp/spec-validation --case spec --params docs/results/spec/params_best.npy \\
        --json docs/spec/envelope_spec.json

The controller is given as to ``ctpg validate`` (a run directory, or ``missile`` with ``--case``, ``--config``,
``--params``).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from ctpg.cli.jobs import problem_with_requirement_file, source_controller  # noqa: E402
from ctpg.signoff.simulation import simulate  # noqa: E402
from ctpg.signoff.space import scenarios_at  # noqa: E402
from ctpg.signoff.statistics import wilson_interval  # noqa: E402
from ctpg.systems.missile.trim import fin_authority  # noqa: E402

SPEC = "docs/requirements/spec.toml"
LIMIT_DEG = 30.0
#: The authority's trim grid: 0 to 30 deg of alpha in 0.25 deg steps (no command of the model needs more).
ALPHA_GRID = np.arange(0.0, 30.0 + 1e-9, 0.25)
#: Below this |command| the trim is skipped and the command counted inside (judged): the output records the
#: least authority found at 3 s over the samples trimmed, which must lie well above it.
AUTHORITY_FROM = 20.0
#: The rows whose envelope is the fin's authority, and the one whose envelope is the initial output.
AUTHORITY_ROWS = ("settled", "steady_state", "fin_command")
INITIAL_ROWS = ("overshoot",)


def rate(passed: np.ndarray) -> dict:
    n, k = int(passed.size), int(np.sum(passed))
    lo, hi = wilson_interval(k, n) if n else (math.nan, math.nan)
    return {"n": n, "passed": k, "pass_rate": k / n if n else None, "wilson_95": [lo, hi]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("validation", help="ctpg validate's output folder (its samples.csv)")
    ap.add_argument("source", nargs="?", default="missile")
    ap.add_argument("--case")
    ap.add_argument("--config")
    ap.add_argument("--params")
    ap.add_argument("--json", help="write the result here")
    args = ap.parse_args()

    ctrl, cfg, _, _ = source_controller("validate", args.source, case=args.case, config=args.config, gains=None,
                                        params=args.params)
    pr = problem_with_requirement_file(ctrl.problem, cfg, SPEC)
    with open(Path(args.validation) / "samples.csv") as f:
        rows = list(csv.DictReader(f))
    labels = [k for k in pr.scenarios.labels]
    pts = {k: np.array([float(r[k]) for r in rows]) for k in labels}
    pr = pr.with_(scenarios=scenarios_at(pr, pts))
    tr = simulate(pr, ctrl.p)
    iaz = list(pr.names.y).index("a_z")
    ih, iv = list(pr.names.x).index("h"), list(pr.names.x).index("V")
    _, r, theta = (np.asarray(a) for a in pr.scenario_arrays())
    c = r[:, 0]
    az0 = tr.y[:, 0, iaz]
    tol = 0.10 * np.abs(c) + 1.0
    initially_beyond = (np.abs(c) >= 5.0) & np.where(c >= 0, az0 > c + tol, az0 < c - tol)

    inside = np.ones(len(c), bool)
    big = np.nonzero(np.abs(c) >= AUTHORITY_FROM)[0]
    h3, V3 = tr.final_state[:, ih], tr.final_state[:, iv]
    if big.size:
        auth = fin_authority(pr, ctrl.p, h3[big], V3[big], LIMIT_DEG, theta=theta[big], alpha_deg=ALPHA_GRID)
        inside[big] = auth.holds(c[big])
        side = np.where(c[big] >= 0, auth.a_z_max, -auth.a_z_min)  # the authority on the command's side
        least_authority = float(np.min(side))
    else:
        least_authority = None
    out: dict = {"validation": str(args.validation), "samples": len(rows), "spec": SPEC,
                 "cost_median": float(np.median([float(r["cost"]) for r in rows])),
                 "failed": int(sum(r["status"] != "ok" for r in rows)),
                 "initially_beyond_the_overshoot_bound": int(np.sum(initially_beyond)),
                 "beyond_the_fin_authority_at_3_s": int(np.sum(~inside)), "authority_trimmed_from": AUTHORITY_FROM,
                 "least_authority_at_3_s": least_authority, "rows": {}}
    for name in ("settled", "overshoot", "rise", "steady_state", "fin_command"):
        col = np.array([float(r[f"robustness_{name}"]) if r[f"robustness_{name}"] != "" else np.nan for r in rows])
        covered = np.isfinite(col)
        ok = col >= 0
        valid = covered.copy()
        envelope = "every covered sample"
        if name in AUTHORITY_ROWS:
            valid &= inside
            envelope = "command inside the fin's authority at the flight condition at 3 s"
        elif name in INITIAL_ROWS:
            valid &= ~initially_beyond
            envelope = "a_z(0) not already beyond the bound"
        out["rows"][name] = {"all": rate(ok[covered]), "envelope": envelope, "inside": rate(ok[valid]),
                             "outside": rate(ok[covered & ~valid]), "least_robustness_inside": float(np.min(col[valid]))
                             if valid.any() else None}
        a, i = out["rows"][name]["all"], out["rows"][name]["inside"]
        print(f"{name:13s} all {a['passed']}/{a['n']} ({100 * a['pass_rate']:.2f} %)   inside its envelope {i['passed']}/{i['n']} "
              f"({100 * i['pass_rate']:.2f} %, Wilson 95 % {100 * i['wilson_95'][0]:.2f}-{100 * i['wilson_95'][1]:.2f} %), "
              f"least robustness inside {out['rows'][name]['least_robustness_inside']:.4g}")
    print(f"a_z(0) beyond the overshoot bound: {out['initially_beyond_the_overshoot_bound']}; beyond the fin's authority at 3 s: "
          f"{out['beyond_the_fin_authority_at_3_s']} (least authority trimmed {least_authority:.2f} m/s^2); failed: {out['failed']}; "
          f"median cost {out['cost_median']:.4f}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
