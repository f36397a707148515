"""A run directory from committed parameters, so that ``ctpg analyse`` (which reads run directories) can analyse them.

    python examples/run_dir_from_params.py PROBLEM CASE PARAMS.npy OUT_DIR
    ctpg analyse OUT_DIR

writes ``OUT_DIR/config.toml`` (the shipped config of ``PROBLEM --case CASE``), ``params_best.npy`` and
``params_final.npy`` (both ``PARAMS.npy``) and an empty ``history.csv``.
"""

import sys
from pathlib import Path

import numpy as np

from ctpg.runs import config as cfgmod
from ctpg.runs.rundir import save_params


def main(problem: str, case: str, params: str, out: str) -> None:
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "config.toml").write_text(cfgmod.to_toml(cfgmod.load(problem, case)))
    p = np.load(params)
    save_params(out_dir, p, p, [])
    (out_dir / "history.csv").write_text("")


if __name__ == "__main__":
    main(*sys.argv[1:5])
