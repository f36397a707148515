"""JAX's persistent compilation cache: where ctpg keeps it, and how to switch it on.

A command such as ``ctpg simulate`` traces and compiles the same functions every time it runs on
the same problem shapes. JAX can keep the compiled code on disk and load it in the next process
(its persistent compilation cache); this module says where ctpg puts that cache. The command-line
tool switches it on for every command (:func:`ctpg.cli.main.main`); the library sets nothing
process-wide, and a script switches it on with the one line :func:`enable_compilation_cache`.

Where: ``$CTPG_CACHE_DIR`` when set (the empty string switches the cache off), else
``$XDG_CACHE_HOME/ctpg``, else ``~/.cache/ctpg``. Clearing it is deleting that folder; nothing
else is kept there, and a result never depends on whether a function came from the cache.

A function is written to the cache only if it uses no host callbacks. Equinox's run-time checks
(``eqx.error_if``, which diffrax applies to a saved time grid, for example) are host callbacks
unless ``EQX_ON_ERROR`` is ``nan`` or ``off`` when equinox is imported. ctpg counts a failed solve
as a status, never through those checks, so the command-line tool sets ``EQX_ON_ERROR=nan``
unless the user set it; a script that wants its simulations cached does the same before it
imports ctpg's solvers (README, "Compilation cache").
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

#: The environment variable that names the cache folder; set to the empty string, it switches the cache off.
ENV = "CTPG_CACHE_DIR"
#: Functions that compile faster than this are not written (loading costs about as much as compiling them).
MIN_COMPILE_TIME_S = 0.2


def default_cache_dir(environ: Mapping[str, str] | None = None) -> Path | None:
    """The cache folder the environment asks for; None where ``CTPG_CACHE_DIR`` is set to the empty string.

    Args:
        environ: the environment to read (default ``os.environ``).
    """
    env = os.environ if environ is None else environ
    if ENV in env:
        value = env[ENV].strip()
        return Path(value).expanduser() if value else None
    base = env.get("XDG_CACHE_HOME", "").strip()
    return (Path(base) if base else Path.home() / ".cache") / "ctpg"


def enable_compilation_cache(path: str | os.PathLike[str] | None = None, *, min_compile_time_s: float = MIN_COMPILE_TIME_S) -> Path | None:
    """Switch JAX's persistent compilation cache on for this process, in ``path`` or :func:`default_cache_dir`.

    Process-wide (a JAX setting), so the library never calls it by itself. Call it before the first
    computation; the folder is made if missing.

    Args:
        path: the cache folder; default :func:`default_cache_dir` (None there leaves the cache off).
        min_compile_time_s: functions that compile in less time are not written.

    Returns:
        The folder in use, or None when the environment switched the cache off.

    Raises:
        OSError: the folder cannot be made.
    """
    import jax

    where = default_cache_dir() if path is None else Path(path).expanduser()
    if where is None:
        return None
    where.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(where))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_time_s))
    return where
