"""LPV missile autopilot: the results table of docs/examples/lpv_missile.md from two training runs.

    python examples/lpv_missile_table.py runs/lpv runs/lpv_sparse docs/examples/lpv_missile

Writes table.md (J against the three-loop base result, and the mean/max |Pi_ij| of each LPV entry
over the 27 sparsity points, relative to its bound) and the trained parameters
(params_lpv.npy, params_lpv_sparse.npy) into the output folder.
"""

import json
import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from ctpg import load_run  # noqa: E402
from ctpg.systems.missile.lpv import gain_table  # noqa: E402

BASE = Path(__file__).resolve().parents[1] / "docs" / "results" / "summary_base.json"


def main(lpv_dir: str, sparse_dir: str, out: str) -> None:
    out_p = Path(out)
    out_p.mkdir(parents=True, exist_ok=True)
    base = json.loads(BASE.read_text())
    rows = ["| design | J (best) | of which R(p) | iterations | iterations with failures |", "|---|---:|---:|---:|---:|",
            f"| three-loop, docs/results base | {base['best_J']:.6f} | | {base['iterations']} | 0 |"]
    tables = {}
    for label, d in (("lpv", lpv_dir), ("lpv_sparse", sparse_dir)):
        run = load_run(d)
        p = np.asarray(run.params_best)
        np.save(out_p / f"params_{label}.npy", p)
        R = float(run.problem.cost.R(jax.numpy.asarray(p)))
        s = run.summary
        rows.append(f"| {label} | {s['best_J']:.6f} | {R:.6f} | {s['iterations']} | {s['iterations_with_failures']} |")
        tables[label] = gain_table(run.problem, p)
    rows += ["", "Mean |Pi_ij| over the 27 scheduling points, as a fraction of its bound (max in brackets):", "",
             "| entry | lpv | lpv_sparse |", "|---|---:|---:|"]
    for (name, m1, x1, b1), (_, m2, x2, b2) in zip(tables["lpv"], tables["lpv_sparse"]):
        rows.append(f"| {name} | {m1 / b1:.4f} ({x1 / b1:.4f}) | {m2 / b2:.4f} ({x2 / b2:.4f}) |")
    (out_p / "table.md").write_text("\n".join(rows) + "\n")
    print("\n".join(rows))


if __name__ == "__main__":
    main(*sys.argv[1:4])
