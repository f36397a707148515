"""Operating points: where a schedule is judged, frozen, for any problem.

A system that can be trimmed provides ``operating_points(problem, p, grid=None) ->
OperatingPoints`` (:attr:`ctpg.System.operating_points`; :mod:`ctpg.systems.missile.trim` is the
worked example); :func:`operating_points` asks it and checks what comes back. :func:`newton` is
the trim helper the systems share (``optimistix.Newton``), :func:`check_axes` the check of a
trim grid's axes.

Reference: P. Kidger, optimistix (Newton root finding in JAX).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ctpg.model.checks import require
from ctpg.model.points import AnalysisError, OperatingPoints

Array = jax.Array


def check_axes(grid: Mapping[str, Any] | None, known: Sequence[str], cls: type[ValueError], what: str) -> dict[str, np.ndarray]:
    """Grid axes by name (a table's, a trim grid's): names among ``known``; each axis a non-empty, finite, strictly
    increasing list of numbers. Raises ``cls`` naming ``what.axis`` and the reason."""
    grid = dict(grid or {})
    unknown = sorted(set(grid) - set(known))
    if unknown:
        raise cls(f"{what}: unknown axis {unknown}; the axes: {', '.join(known)}")
    out = {}
    for name, v in grid.items():
        a = np.asarray(v, float) if isinstance(v, list | tuple | np.ndarray) and all(isinstance(t, int | float) for t in v) else None
        require(a is not None and a.ndim == 1 and a.size > 0, cls, what, name, "must be a non-empty list of numbers", v)
        require(bool(np.all(np.isfinite(a))), cls, what, name, "must be finite", v)
        require(bool(np.all(np.diff(a) > 0)), cls, what, name, "must be strictly increasing", v)
        out[name] = a
    return out


def newton(residual: Any, z0: Array, rtol: float = 1e-10, atol: float = 1e-10, max_steps: int = 64) -> tuple[Array, Array, Array, Array]:
    """Trim for an operating-point hook: ``residual(z, None) = 0`` from ``z0`` by ``optimistix.Newton``, without
    raising. Returns ``(z, max abs residual, success, steps)``; success needs convergence and a finite residual."""
    import optimistix as optx

    sol = optx.root_find(residual, optx.Newton(rtol=rtol, atol=atol), z0, max_steps=max_steps, throw=False)
    res = jnp.max(jnp.abs(residual(sol.value, None)))
    return sol.value, res, (sol.result == optx.RESULTS.successful) & jnp.isfinite(res), sol.stats["num_steps"]


def operating_points(system: Any, problem: Any, p: Any, grid: Mapping[str, Sequence[float]] | None = None) -> OperatingPoints:
    """The operating points of ``problem`` at parameters ``p``: ``system.operating_points(problem, p, grid)``
    (:attr:`ctpg.System.operating_points`), checked.

    Raises :class:`AnalysisError` when the system provides none (saying how to add one) or its function
    returns something else than :class:`OperatingPoints`.
    """
    hook = getattr(system, "operating_points", None)
    name = getattr(system, "name", "") or type(problem.plant).__name__
    if hook is None:
        raise AnalysisError(
            f"the system {name} provides no operating points to analyse: give its ctpg.System an operating_points function "
            "operating_points(problem, p, grid=None) returning a ctpg.signoff.operating_points.OperatingPoints (trimmed "
            "states, references, plant parameters; see ctpg.systems.missile.trim), or call ctpg.solve.linearise.linearise "
            "at points of your own")
    pts = hook(problem, p, grid)
    if not isinstance(pts, OperatingPoints):
        raise AnalysisError(f"{name}: operating_points returned {type(pts).__name__}, not a ctpg.signoff.operating_points.OperatingPoints")
    return pts
