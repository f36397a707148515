"""Range of the three-loop gains over all 108 training trajectories, against the base bounds.

Usage: python docs/results/gains_over_trajectories.py CASE PARAMS.npy   (CASE: base, unscaled, ...)
"""

import sys

import numpy as np

from ctpg.runs import config
from ctpg.signoff.simulation import simulate
from ctpg.systems import missile as ms

case, params = sys.argv[1], sys.argv[2]
cfg = config.load("missile", case)
config.set_dtype(cfg.experiment.dtype)  # the script's choice, as the command-line tool makes it
problem = config.build_problem(cfg)
K = np.asarray(simulate(problem, np.load(params)).K)  # (scenarios, save points, 3)
lb, ub = np.asarray(ms.K_LB), np.asarray(ms.K_UB)
for i, name in enumerate(["K_A", "K_I", "K_R"]):
    k = K[..., i][np.isfinite(K[..., i])]
    band = 0.02 * (ub[i] - lb[i])
    print(f"{name}: min {k.min():.4g} max {k.max():.4g} median {np.median(k):.4g}  base bounds ({lb[i]}, {ub[i]})  "
          f"within 2% of the upper bound: {np.mean(k > ub[i] - band):.3f}, of the lower: {np.mean(k < lb[i] + band):.3f}")
