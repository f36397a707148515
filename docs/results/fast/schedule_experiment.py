"""Evaluations to the paper's J for one optimiser schedule on the missile base case (issue #11).

Usage: python docs/results/fast/schedule_experiment.py NAME '{"adam": {...}, "bfgs": {...}}' [SEED] [BUDGET]

Runs ``ctpg.optimise`` with ``Adam(**spec["adam"])`` (0 iterations if absent) and
``BFGS(**spec["bfgs"])`` from the base config's initial policy (seed SEED, default 0), stops at the
first iterate with J <= 1.993292 and no failed scenario or after BUDGET evaluations (default 800), and
writes NAME-sSEED.json (the hit, the final J, a curve every 10 iterations) and NAME-sSEED-final.npy.
It runs on one host device unless XLA_FLAGS says otherwise (the CLI uses one per core).
"""

import json
import sys
import time

import numpy as np

from ctpg.optimise.minimise import ensemble_evaluator, minimise
from ctpg.optimise.phases import BFGS, Adam
from ctpg.runs import config
from ctpg.solve.ensemble import Ensemble

TARGET = 1.993292
name, spec = sys.argv[1], json.loads(sys.argv[2])
seed = int(sys.argv[3]) if len(sys.argv) > 3 else 0
budget = int(sys.argv[4]) if len(sys.argv) > 4 else 800
cfg = config.load("missile", "base").replace(experiment={"seed": seed})
config.set_dtype(cfg.experiment.dtype)  # the script's choice, as the command-line tool makes it
built = config.build(cfg)
ensemble = Ensemble(built.problem, built.method)
ensemble.compile()
phases = [Adam(**spec.get("adam", {"iterations": 0})), BFGS(**spec.get("bfgs", {}))]
rows, hit, t0 = [], None, time.perf_counter()


def callback(rec, state):
    global hit
    rows.append((rec.iteration, rec.phase, rec.J, rec.n_failed, rec.evaluations))
    if rec.iteration % 25 == 0:
        print(rec.iteration, rec.phase, f"{rec.J:.5f}", rec.n_failed, rec.evaluations, flush=True)
    if hit is None and rec.J <= TARGET and rec.n_failed == 0:
        hit = (rec.evaluations, rec.iteration, time.perf_counter() - t0)
        return True
    return rec.evaluations >= budget


res = minimise(ensemble_evaluator(ensemble), built.problem.p0, phases, callback=callback)
out = {"name": name, "seed": seed, "spec": spec, "hit": hit, "final_J": rows[-1][2], "evals": rows[-1][4],
       "stop": res.stop_reasons, "curve": [r for r in rows if r[0] % 10 == 0 or r is rows[-1]]}
with open(f"{name}-s{seed}.json", "w") as fh:
    json.dump(out, fh)
np.save(f"{name}-s{seed}-final.npy", res.params_final)
print(name, seed, "hit", hit, "final", rows[-1][2], "evaluations", rows[-1][4], res.stop_reasons)
