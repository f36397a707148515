"""Which closed-loop pole misses the spec's damping of 0.35 at each frozen point of a run (docs/spec.md): the
dominant pair (``zeta_dom``, as ``ctpg analyse`` reports it) or another one, such as the actuator's pair.

    .venv/bin/python docs/spec/poles.py RUN_DIR
"""

from __future__ import annotations

import sys

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from ctpg.cli.jobs import _build  # noqa: E402
from ctpg.runs import config as cfgmod  # noqa: E402
from ctpg.runs import rundir  # noqa: E402
from ctpg.signoff.margins import analyse  # noqa: E402
from ctpg.signoff.operating_points import operating_points  # noqa: E402

GRID = {"alpha_deg": [0.0, 4.0, 8.0, 12.0, 16.0, 20.0], "mach": [2.0, 2.4, 2.8, 3.1], "h": [4500.0, 6500.0, 8500.0]}
ZETA = 0.35


def main(run: str) -> None:
    cfg = cfgmod.from_dict(cfgmod.read_toml(f"{run}/config.toml"))
    prob = _build(cfg).problem
    p = rundir.load_params(run, prob.n_params)
    pts = operating_points(cfgmod.resolve_system("missile"), prob, p, GRID)
    dom = other = 0
    for fp in analyse(prob, p, pts):
        P = np.asarray(fp.poles, float)
        P = P[:, 0] + 1j * P[:, 1]
        z = -P.real / np.maximum(np.abs(P), 1e-12)
        zd = 1.0 if fp.zeta_dom is None else fp.zeta_dom
        dom += zd < ZETA
        other += (z.min() < ZETA) and zd >= ZETA
        if z.min() < ZETA:
            print(f"{fp.coords}: zeta_dom {zd:.3f}, least damping {z.min():.3f} at the pole {np.round(P[np.argmin(z)], 1)}")
    print(f"{len(pts.t)} points: the dominant pair below {ZETA} at {dom}; only another pair below it at {other}")


if __name__ == "__main__":
    main(sys.argv[1])
