"""Several processes, one ensemble: JAX's multi-controller runtime (``jax.distributed``).

Every process runs the same program on its own devices; :class:`ctpg.solve.ensemble.Ensemble`
lays the scenarios out over the devices of *all* processes (one global mesh), so each
evaluation of J and its gradient is one collective computation whose results every
process receives. The optimiser then takes the same steps everywhere, and only process 0
writes the run directory and prints (:func:`is_primary`). On CPUs the cross-process
collectives are JAX's gloo implementation (``jax_cpu_collectives_implementation``, the
default in jax 0.10).

A launch is described by :class:`Launch` (coordinator ``HOST:PORT``, process count,
this process's id), from the command line (:mod:`ctpg.cli.options`) or
from the environment that SLURM (``srun``) and Open MPI (``mpirun``) set, which JAX
reads itself (:func:`detected`). :func:`initialize` must run before any JAX computation.

References: JAX, "Multi-controller JAX / Distributed arrays and automatic parallelization"
(https://docs.jax.dev/en/latest/multi_process.html).
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

from ctpg.errors import DistributedError
from ctpg.model.checks import require


def parse_address(text: str) -> tuple[str, int]:
    """``"HOST:PORT"`` as ``(host, port)``; an IPv6 host in brackets (``[::1]:1234``).

    Raises:
        DistributedError: no host, no port, or a port outside 1..65535.
    """
    host, sep, port = str(text).rpartition(":")
    ok = bool(sep and host.strip("[]") and port.isdigit() and 1 <= int(port) <= 65535)
    require(ok, DistributedError, "Launch", "coordinator", "must be HOST:PORT with a port in 1..65535 (e.g. node001:12345)", text)
    return host, int(port)


@dataclasses.dataclass(frozen=True)
class Launch:
    """One process's place in a multi-process run.

    Attributes:
        coordinator: ``HOST:PORT`` of process 0's coordination service (every process
            gives the same; process 0 listens on PORT).
        num_processes: how many processes take part (>= 1; 1 starts no runtime).
        process_id: this process, ``0 .. num_processes - 1``; 0 writes and prints.
        timeout_s: how long to wait for all processes to connect.

    Raises:
        DistributedError: from the checks above, naming the field.
    """

    coordinator: str
    num_processes: int
    process_id: int
    timeout_s: int = 300

    def __post_init__(self) -> None:
        parse_address(self.coordinator)
        n = self.num_processes
        require(isinstance(n, int) and n >= 1, DistributedError, "Launch", "num_processes", "must be an integer >= 1", n)
        i = self.process_id
        require(isinstance(i, int) and 0 <= i < n, DistributedError, "Launch", "process_id",
                f"must be in 0..{n - 1} (num_processes = {n})", i)
        require(self.timeout_s >= 1, DistributedError, "Launch", "timeout_s", "must be >= 1 s", self.timeout_s)


def detected() -> str | None:
    """``"SLURM"`` or ``"Open MPI"`` when this process was started as one of several tasks by
    ``srun`` or ``mpirun`` (the variables JAX's own cluster detection reads), else None."""
    env = os.environ
    slurm = ("SLURM_JOB_ID", "SLURM_STEP_NODELIST", "SLURM_NTASKS", "SLURM_PROCID", "SLURM_LOCALID")
    if all(v in env for v in slurm) and _count(env["SLURM_NTASKS"]) > 1:
        return "SLURM"
    if "OMPI_MCA_orte_hnp_uri" in env and _count(env.get("OMPI_COMM_WORLD_SIZE", "1")) > 1:
        return "Open MPI"
    return None


def _count(text: str) -> int:
    return int(text) if text.strip().isdigit() else 1


def initialize(launch: Launch | None = None, *, detect: bool = True) -> bool:
    """Start JAX's multi-controller runtime for ``launch`` (or, with ``launch=None`` and
    ``detect``, for the SLURM / Open MPI task this process is); True when one was started.

    Must run before any JAX computation (the device list is fixed when the backend starts).
    A one-process launch, or no launch outside a cluster job, starts nothing.

    Raises:
        DistributedError: JAX has already started its backend, or the processes could not
            connect within ``launch.timeout_s`` (a wrong address, a port in use, a process missing).
    """
    import jax

    if launch is None:
        where = detected() if detect else None
        if where is None:
            return False
        kwargs: dict[str, Any] = {}
        what = f"the {where} job's tasks"
    else:
        if launch.num_processes == 1:
            return False
        kwargs = {"coordinator_address": launch.coordinator, "num_processes": launch.num_processes,
                  "process_id": launch.process_id, "initialization_timeout": launch.timeout_s}
        what = f"{launch.num_processes} processes through {launch.coordinator} (this is process {launch.process_id})"
    try:
        jax.distributed.initialize(**kwargs)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise DistributedError(f"could not start the multi-process runtime for {what}: {first}") from None
    return True


def is_primary() -> bool:
    """Whether this is process 0 (the one that writes run directories and prints); True in a one-process run."""
    import jax

    return jax.process_index() == 0


def process_index() -> int:
    """This process's id (0 without :func:`initialize`)."""
    import jax

    return jax.process_index()


def process_count() -> int:
    """How many processes share the run (1 without :func:`initialize`)."""
    import jax

    return jax.process_count()


def route_output() -> None:
    """Keep standard output for the results of process 0.

    The runtime's C++ libraries write to file descriptor 1 (gloo reports each connection
    there), which would mix with, say, ``ctpg evaluate --json``: file descriptor 1 is
    pointed at standard error, and Python's ``sys.stdout`` keeps the real standard output on
    process 0 and is discarded on the others. Call once, after :func:`initialize` started a runtime.
    """
    import sys

    sys.stdout.flush()
    real = os.dup(1)
    os.dup2(2, 1)
    sys.stdout = os.fdopen(real, "w", buffering=1) if is_primary() else open(os.devnull, "w")


def failure(exc: BaseException) -> str | None:
    """A one-line account of ``exc`` when it is the runtime's error in a multi-process run (a
    collective that timed out or failed, typically because another process stopped or died);
    None for anything else."""
    import jax

    if jax.process_count() < 2 or not isinstance(exc, jax.errors.JaxRuntimeError):
        return None
    first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
    return f"the multi-process run failed, most likely because another process stopped (see its messages): {first[:300]}"
