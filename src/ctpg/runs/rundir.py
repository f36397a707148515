"""Run directories: everything a training run leaves behind, written so nothing is lost.

Layout of a run directory::

    config.toml        the resolved configuration
    meta.json          package versions, git revision, command line, machine, start time
    problem.json       what was tuned: sizes, signal names, scenario labels, solver, method, phases
    checkpoint.pkl     the optimiser state (atomic writes, a checksum header; ``--resume`` reads it)
    checkpoint.prev.pkl  the checkpoint before it (the fallback when the newest does not verify)
    .lock              the pid of the process writing the run (while it runs)
    params_final.npy   final parameters (flat, float64; layout in params.json)
    params_best.npy    best parameters (lowest J among iterates with fewest failures)
    params.json        both vectors as lists, plus the flat layout
    history.csv        one row per iteration
    summary.json       final/best J, iterations, times, failures
    figures/*.png      the paper's figures

The run's data (checkpoints, parameters, history, summary, config) go to a temporary
file in the same directory followed by ``os.replace``, so an interrupted write never
leaves a truncated file; figures are drawn last and can be redrawn (``ctpg plot``).
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import json
import os
import pickle
import platform
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from ctpg.errors import CheckpointError, ParameterError, RunLockedError
from ctpg.optimise.records import Record, StopReason, TrainState
from ctpg.reporting.files import atomic_write_bytes, write_json

PACKAGES = ("ctpg", "jax", "jaxlib", "diffrax", "equinox", "optax", "optimistix", "numpy", "scipy", "matplotlib", "tqdm")
HISTORY_FIELDS = [f.name for f in dataclasses.fields(Record) if f.name != "extra"]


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


def cpu_model() -> str | None:
    """The CPU's model name (Linux's ``/proc/cpuinfo``; else ``platform.processor()``), or None.

    Recorded because XLA compiles for the host's instruction set: the same run on another CPU
    agrees to rounding only, and adaptive step sequences amplify that (docs/run-notes.md).
    """
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def meta(extra: dict[str, Any] | None = None) -> dict[str, Any]:
    return {
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "command": sys.argv,
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "cpu": cpu_model(),
        "packages": package_versions(),
        "git": git_revision(),
        **(extra or {}),
    }


CHECKPOINT = "checkpoint.pkl"
PREVIOUS_CHECKPOINT = "checkpoint.prev.pkl"
_MAGIC = b"ctpg-checkpoint 1 sha256="


def save_checkpoint(run_dir: Path, state: TrainState) -> None:
    """Write the optimiser state: ``checkpoint.pkl`` (atomically), the previous one kept as
    ``checkpoint.prev.pkl``. The file is a header line with the SHA-256 of the pickled body,
    so a truncated or altered file is recognised when it is read."""
    run_dir = Path(run_dir)
    body = pickle.dumps(state, protocol=pickle.HIGHEST_PROTOCOL)
    path = run_dir / CHECKPOINT
    if _verifies(path):  # keep it as the previous one; checkpoint.pkl itself never goes missing
        tmp = run_dir / f".{PREVIOUS_CHECKPOINT}.tmp{os.getpid()}"
        tmp.unlink(missing_ok=True)
        try:
            try:
                os.link(path, tmp)
            except OSError:  # no hard links here
                shutil.copyfile(path, tmp)
            os.replace(tmp, run_dir / PREVIOUS_CHECKPOINT)
        except BaseException:  # a full disk, say: no temporary copy left behind
            tmp.unlink(missing_ok=True)
            raise
    atomic_write_bytes(path, _MAGIC + hashlib.sha256(body).hexdigest().encode() + b"\n" + body)


def _verifies(path: Path) -> bool:
    """Whether ``path`` is a checkpoint whose body matches its checksum (a damaged one is not kept)."""
    try:
        head, sep, body = path.read_bytes().partition(b"\n")
    except FileNotFoundError:
        return False
    return bool(sep) and head.startswith(_MAGIC) and hashlib.sha256(body).hexdigest().encode() == head[len(_MAGIC):]


def _read_checkpoint(path: Path) -> TrainState:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise CheckpointError(f"{path.name} is missing") from None
    head, sep, body = data.partition(b"\n")
    if not (sep and head.startswith(_MAGIC)):
        raise CheckpointError(f"{path.name} is not a ctpg checkpoint (no header)")
    if hashlib.sha256(body).hexdigest().encode() != head[len(_MAGIC):]:
        raise CheckpointError(f"{path.name} is truncated or corrupt (checksum mismatch)")
    state = _Unpickler(io.BytesIO(body)).load()
    if not isinstance(state, TrainState):
        raise CheckpointError(f"{path.name} does not hold a ctpg TrainState")
    if "stop_reasons" in vars(state):  # written before the stops were StopReason members
        old = vars(state).pop("stop_reasons")
        state.stops = [(name, StopReason(text)) for name, _, text in (s.partition(": ") for s in old)]
    return state


#: Where the classes of checkpoints written before the layer folders now live.
_MOVED = {"ctpg.training": "ctpg.optimise.records", "ctpg.forward": "ctpg.solve.forward"}


class _Unpickler(pickle.Unpickler):
    """Reads checkpoints of earlier versions too (their classes under the old module names)."""

    def find_class(self, module: str, name: str) -> Any:
        if module in _MOVED:
            module = _MOVED[module]
            if module == "ctpg.optimise.records" and name in ("Adam", "BFGS", "AbstractPhase"):
                module = "ctpg.optimise.phases"
        return super().find_class(module, name)


def load_checkpoint(run_dir: Path, warn: Any = None) -> TrainState:
    """The optimiser state of the run in ``run_dir``: ``checkpoint.pkl``, or, when that does not
    verify, ``checkpoint.prev.pkl`` with a warning (``warn(message)``, default: a
    :class:`UserWarning`). Raises :class:`CheckpointError` when neither is usable.

    The checkpoint is a Python pickle, and unpickling runs code: the checksum guards against
    truncation and accidents, not against a crafted file. Resume only run directories you
    (or your jobs) wrote.
    """
    run_dir = Path(run_dir)
    problems = []
    for i, name in enumerate((CHECKPOINT, PREVIOUS_CHECKPOINT)):
        try:
            state = _read_checkpoint(run_dir / name)
        except CheckpointError as exc:
            problems.append(str(exc))
            continue
        if i:
            msg = f"{run_dir}: {problems[0]}; resuming from {PREVIOUS_CHECKPOINT} (iteration {state.iteration})"
            if warn is None:
                import warnings

                warnings.warn(msg, UserWarning, stacklevel=2)
            else:
                warn(msg)
        return state
    raise CheckpointError(f"no usable checkpoint in {run_dir}: {'; '.join(problems)}")


class RunLock:
    """``run_dir/.lock`` holding the writer's pid, for the duration of a ``with`` block.

    A lock whose process no longer runs (a killed job) is taken over; a lock this process
    already holds is entered again without being taken or released (nesting). Raises
    :class:`RunLockedError` while another owner lives.
    """

    def __init__(self, run_dir: Path):
        self.path = Path(run_dir) / ".lock"
        self.owned = False

    def __enter__(self) -> RunLock:
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                pid = _lock_owner(self.path)
                if pid == os.getpid():
                    return self  # nested: the outer holder releases it
                if pid is not None and _alive(pid):
                    raise RunLockedError(
                        f"{self.path.parent} is in use by ctpg process {pid} (lock file {self.path}); "
                        "wait for it to finish or stop it"
                    ) from None
                self.path.unlink(missing_ok=True)  # stale: its process is gone
                continue
            with os.fdopen(fd, "w") as fh:
                fh.write(f"{os.getpid()}\n")
            self.owned = True
            return self
        raise RunLockedError(f"could not take the lock {self.path}")

    def __exit__(self, *exc: Any) -> None:
        if self.owned:
            self.path.unlink(missing_ok=True)
            self.owned = False


def _lock_owner(path: Path) -> int | None:
    try:
        return int(path.read_text().strip())
    except (OSError, ValueError):
        return None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def history_csv(history: Sequence[Record]) -> str:
    """The history as CSV: the fixed columns, then the records' ``extra`` ones (requirements), if any."""
    extra = list(dict.fromkeys(k for rec in history for k in rec.extra))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=HISTORY_FIELDS + extra, lineterminator="\n")
    w.writeheader()
    for rec in history:
        row = {k: v for k, v in dataclasses.asdict(rec).items() if k != "extra"}
        row["J"] = repr(float(row["J"]))  # full precision: resumed runs compare exactly
        row["grad_norm"] = repr(float(row["grad_norm"]))
        row.update({k: repr(float(v)) for k, v in rec.extra.items()})
        w.writerow(row)
    return buf.getvalue()


def read_history(path: Path) -> list[Record]:
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    types = {f.name: f.type for f in dataclasses.fields(Record)}
    conv = {"int": int, "float": float, "str": str}
    return [Record(**{k: conv[str(types[k])](v) for k, v in row.items() if k in types and k != "extra"},
                   extra={k: float(v) for k, v in row.items() if k not in types and v not in ("", None)}) for row in rows]


def save_params(run_dir: Path, final: np.ndarray, best: np.ndarray, layout: list[Any]) -> None:
    run_dir = Path(run_dir)
    for name, p in (("params_final.npy", final), ("params_best.npy", best)):
        buf = io.BytesIO()
        np.save(buf, np.asarray(p, dtype=np.float64))
        atomic_write_bytes(run_dir / name, buf.getvalue())
    write_json(run_dir / "params.json", {"final": np.asarray(final).tolist(), "best": np.asarray(best).tolist(), "layout": layout})


def params_file(path: str | Path) -> Path:
    """The file a ``--params`` value names: a run directory's best parameters (``params_best.npy``), or the file itself."""
    path = Path(path)
    return path / "params_best.npy" if path.is_dir() else path


def load_params(path: str | Path, n: int | None = None) -> np.ndarray:
    """Parameters from ``.npy``, ``.json`` (a list of numbers, or an object with ``"best"``, as
    ``params.json`` is) or a run directory (its best, :func:`params_file`). Raises :class:`ValueError` naming
    the file and what was expected, :class:`FileNotFoundError` for a missing one."""
    path = params_file(path)
    if not path.exists():
        raise FileNotFoundError(f"parameter file not found: {path}")
    expected = "a list of numbers or an object with a \"best\" list (as params.json)"
    if path.suffix == ".npy":
        try:
            p = np.load(path, allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            raise ParameterError(f"{path}: not a readable .npy array of numbers ({exc})") from None
    elif path.suffix == ".json":
        try:
            data = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ParameterError(f"{path}: not valid JSON ({exc}); expected {expected}") from None
        if isinstance(data, dict):
            if "best" not in data:
                raise ParameterError(f"{path}: has no \"best\" entry (keys: {', '.join(map(str, data)) or 'none'}); expected {expected}")
            data = data["best"]
        if not isinstance(data, list):
            raise ParameterError(f"{path}: holds a {type(data).__name__}, not a list; expected {expected}")
        bad = next((v for v in data if isinstance(v, bool) or not isinstance(v, int | float)), None)
        if bad is not None:
            what = "a nested list" if isinstance(bad, list) else f"{bad!r} ({type(bad).__name__})"
            raise ParameterError(f"{path}: holds {what} where a number belongs; expected {expected}")
        p = np.asarray(data, dtype=float)
    else:
        raise ParameterError(f"{path}: parameters must be a .npy or .json file, or a run directory")
    if p.dtype.kind not in "fiu":
        raise ParameterError(f"{path}: holds {p.dtype} values, not numbers")
    if p.ndim != 1:
        raise ParameterError(f"{path}: holds an array of shape {p.shape}; parameters are one flat vector (shape (n,))")
    p = np.asarray(p, dtype=float)
    if n is not None and p.size != n:
        raise ParameterError(f"{path}: holds {p.size} parameters, the policy needs {n}")
    if not np.all(np.isfinite(p)):
        raise ParameterError(f"{path}: parameters contain non-finite values")
    return p
