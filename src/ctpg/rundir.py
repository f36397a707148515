"""Run directories: everything a training run leaves behind, written so nothing is lost.

Layout of a run directory::

    config.toml        the resolved configuration
    meta.json          package versions, git revision, command line, machine, start time
    checkpoint.pkl     the optimiser state (atomic writes; ``--resume`` reads it)
    params_final.npy   final parameters (flat, float64; layout in params.json)
    params_best.npy    best parameters (lowest J among iterates with fewest failures)
    params.json        both vectors as lists, plus the flat layout
    history.csv        one row per iteration
    summary.json       final/best J, iterations, times, failures
    figures/*.png      the paper's figures

Writes go to a temporary file in the same directory followed by ``os.replace``, so
an interrupted write never leaves a truncated file.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import pickle
import platform
import subprocess
import sys
import time
from collections.abc import Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from ctpg.training import Record, TrainState

PACKAGES = ("ctpg", "jax", "jaxlib", "diffrax", "equinox", "optax", "optimistix", "numpy", "scipy", "matplotlib", "tqdm")
HISTORY_FIELDS = [f.name for f in dataclasses.fields(Record)]


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def write_json(path: Path, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, allow_nan=False, default=_json_default) + "\n")


def finite_or_none(v: float) -> float | None:
    """``v``, or ``None`` (JSON ``null``) when it is not finite: strict JSON has no NaN/Inf."""
    v = float(v)
    return v if math.isfinite(v) else None


def _json_default(o: Any) -> Any:
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def git_revision() -> dict[str, Any]:
    """The git commit of the ctpg source tree (and whether it had local changes), if any."""
    here = Path(__file__).resolve().parent
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=10)
        if rev.returncode != 0:
            return {"revision": None, "dirty": None}
        dirty = subprocess.run(["git", "status", "--porcelain"], cwd=here, capture_output=True, text=True, timeout=10)
        return {"revision": rev.stdout.strip(), "dirty": bool(dirty.stdout.strip())}
    except (OSError, subprocess.SubprocessError):
        return {"revision": None, "dirty": None}


def package_versions() -> dict[str, str | None]:
    out: dict[str, str | None] = {}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def meta(extra: dict[str, Any] | None = None) -> dict[str, Any]:
    return {
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "command": sys.argv,
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "packages": package_versions(),
        "git": git_revision(),
        **(extra or {}),
    }


def save_checkpoint(run_dir: Path, state: TrainState) -> None:
    atomic_write_bytes(Path(run_dir) / "checkpoint.pkl", pickle.dumps(state, protocol=pickle.HIGHEST_PROTOCOL))


def load_checkpoint(run_dir: Path) -> TrainState:
    path = Path(run_dir) / "checkpoint.pkl"
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint in {run_dir} (checkpoint.pkl is missing)")
    with open(path, "rb") as fh:
        state = pickle.load(fh)
    if not isinstance(state, TrainState):
        raise ValueError(f"{path} does not hold a ctpg TrainState")
    return state


def history_csv(history: Sequence[Record]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=HISTORY_FIELDS, lineterminator="\n")
    w.writeheader()
    for rec in history:
        row = dataclasses.asdict(rec)
        row["J"] = repr(float(row["J"]))  # full precision: resumed runs compare exactly
        row["grad_norm"] = repr(float(row["grad_norm"]))
        w.writerow(row)
    return buf.getvalue()


def read_history(path: Path) -> list[Record]:
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    types = {f.name: f.type for f in dataclasses.fields(Record)}
    conv = {"int": int, "float": float, "str": str}
    return [Record(**{k: conv[str(types[k])](v) for k, v in row.items()}) for row in rows]


def save_params(run_dir: Path, final: np.ndarray, best: np.ndarray, layout: list[Any]) -> None:
    run_dir = Path(run_dir)
    for name, p in (("params_final.npy", final), ("params_best.npy", best)):
        buf = io.BytesIO()
        np.save(buf, np.asarray(p, dtype=np.float64))
        atomic_write_bytes(run_dir / name, buf.getvalue())
    write_json(run_dir / "params.json", {"final": np.asarray(final).tolist(), "best": np.asarray(best).tolist(), "layout": layout})


def load_params(path: str | Path, n: int | None = None) -> np.ndarray:
    """Parameters from ``.npy``, ``.json`` (a list, or ``{"best": [...]}``) or a run directory (best)."""
    path = Path(path)
    if path.is_dir():
        path = path / "params_best.npy"
    if not path.exists():
        raise FileNotFoundError(f"parameter file not found: {path}")
    if path.suffix == ".npy":
        p = np.load(path)
    elif path.suffix == ".json":
        data = json.loads(path.read_text())
        p = np.asarray(data["best"] if isinstance(data, dict) else data, dtype=float)
    else:
        raise ValueError(f"{path}: parameters must be a .npy or .json file, or a run directory")
    p = np.asarray(p, dtype=float).ravel()
    if n is not None and p.size != n:
        raise ValueError(f"{path}: holds {p.size} parameters, the policy needs {n}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{path}: parameters contain non-finite values")
    return p
