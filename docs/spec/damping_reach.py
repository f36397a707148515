"""How much closed-loop damping constant three-loop gains can reach at single frozen points (docs/spec.md,
"Toward the spec design"): the spec asks for 0.35 on the dominant pair at every frozen point.

At each of the eight corners of the envelope (alpha 0 and 8 deg, Mach 2 and 3, 4.5 and 8.5 km; nominal
airframe), Nelder-Mead maximises the smallest damping ratio of the frozen closed loop's poles over the gains
``K = K_lb + (K_ub - K_lb) sigmoid(z)`` (the paper's bounding layer), from the best point of a 7^3 grid in
``z``; then one set of gains for all eight corners at once. The search is local (a start matters), so the
numbers are what it found, lower bounds on what the gains can reach.

    .venv/bin/python docs/spec/damping_reach.py                  # the paper's bounds, K_ub = 4, 0.2, 2
    .venv/bin/python docs/spec/damping_reach.py --k-ub 20,2,10   # a wider box
"""

from __future__ import annotations

import argparse
import itertools
import tempfile

import jax
import numpy as np
import scipy.optimize as so

jax.config.update("jax_enable_x64", True)

from ctpg.runs import config as cfgmod  # noqa: E402
from ctpg.solve.requirements import evaluate_requirements  # noqa: E402

K_LB = 1e-3
CORNERS = [(a, m, h) for a in (0.0, 8.0) for m in (2.0, 3.0) for h in (4500.0, 8500.0)]


def problem(k_ub: list[float]):
    toml = (f"[problem.policy]\nkind = \"constant\"\nk_ub = {k_ub}\n"
            "[problem.scenarios]\nh0 = [6500.0]\nV0 = [800.0]\naz_cmd = [50.0]\n")
    for a, m, h in CORNERS:
        toml += (f"[[requirements]]\nkind = \"poles\"\nname = \"d{int(a)}_{int(m * 10)}_{int(h)}\"\nmin_damping = 0.35\n"
                 f"at = {{ alpha_deg = [{a}], mach = [{m}], h = [{h}] }}\n")
    with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as f:
        f.write(toml)
    return cfgmod.build(cfgmod.load("missile", "base", f.name)).problem


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--k-ub", default="4,0.2,2", help="upper gain bounds K_A,K_I,K_R (default: the paper's)")
    args = ap.parse_args()
    k_ub = [float(v) for v in args.k_ub.split(",")]
    prob = problem(k_ub)
    gains = lambda z: K_LB + (np.array(k_ub) - K_LB) / (1 + np.exp(-np.asarray(z)))
    zetas = lambda z: np.array([v.measures["min_damping"][0] for v in evaluate_requirements(prob, np.asarray(z, float))])
    grid = [(zetas(z), z) for z in itertools.product(np.linspace(-4.0, 4.0, 7), repeat=3)]
    start = max(grid, key=lambda g: g[0].min())[1]
    print(f"bounds K_ub = {k_ub}")
    for i, (a, m, h) in enumerate(CORNERS):
        r = so.minimize(lambda z, i=i: -zetas(z)[i], start, method="Nelder-Mead", options={"maxfev": 150})
        print(f"alpha {a:4.1f} deg, Mach {m}, {h:6.0f} m: damping {-r.fun:.3f} at K = {np.round(gains(r.x), 4).tolist()}")
    r = so.minimize(lambda z: -zetas(z).min(), start, method="Nelder-Mead", options={"maxfev": 300})
    print(f"one set for all eight: damping {-r.fun:.3f} at K = {np.round(gains(r.x), 4).tolist()}")


if __name__ == "__main__":
    main()
