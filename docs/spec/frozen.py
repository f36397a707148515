"""The spec's frozen-point row (issue #34, part 3) from ``ctpg analyse --json``: at every frozen point inside
the training envelope, stable, gain margin >= 6 dB (up or down: the classical margin python-control reports,
whichever side it lies on), phase margin >= 30 deg, and the damping of the dominant closed-loop pair
(``zeta_dom``, the complex pair with the largest real part) >= 0.35.

    ctpg analyse docs/results/signoff --json --no-progress --out /tmp/signoff-analysis > /tmp/signoff-analysis.json
    .venv/bin/python docs/spec/frozen.py /tmp/signoff-analysis.json [--json docs/spec/frozen_signoff.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

GM_DB, PM_DEG, ZETA = 6.0, 30.0, 0.35


def summary(points: list[dict]) -> dict:
    inside = [p for p in points if p["in_envelope"]]
    num = lambda k: np.array([np.nan if p[k] is None else p[k] for p in inside], float)
    stable, gm, pm, zeta, wn = num("cl_max_real") < 0, num("gm_db"), num("pm_deg"), num("zeta_dom"), num("wn_dom")
    rows = {"stable": stable, "gm_6db": np.abs(gm) >= GM_DB, "pm_30deg": pm >= PM_DEG, "damping_0.35": zeta >= ZETA}
    every = np.logical_and.reduce(list(rows.values()))
    return {"points": len(points), "inside_envelope": len(inside), **{k: int(v.sum()) for k, v in rows.items()},
            "all_four": int(every.sum()), "zeta_dom": {"min": float(np.nanmin(zeta)), "median": float(np.nanmedian(zeta)),
                                                      "max": float(np.nanmax(zeta))},
            "wn_dom_rad_s": {"min": float(np.nanmin(wn)), "max": float(np.nanmax(wn))},
            "gm_db_min": float(np.nanmin(np.abs(gm))), "pm_deg_min": float(np.nanmin(pm))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("analysis", help="the JSON that ctpg analyse --json printed")
    ap.add_argument("--json", help="write the summary here")
    args = ap.parse_args()
    out = summary(json.loads(Path(args.analysis).read_text())["points"])
    print(json.dumps(out, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
