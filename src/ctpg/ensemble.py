"""Ensemble cost and gradient over the scenarios (paper, Algorithm 2, lines 4-6).

.. math::

    J(p) = \\frac{1}{N}\\sum_{j=1}^{N} J_j(p) + R(p), \\qquad
    \\nabla J = \\frac{1}{N}\\sum_j \\nabla J_j + \\nabla R.

All scenarios run under one ``jax.vmap``: each keeps its own step size, and the
batch advances in lockstep until the slowest scenario is done (which is why the
forward solve stops diverging scenarios early with an event). Failed scenarios
contribute ``problem.failure_cost`` with zero gradient (see
:func:`ctpg.forward.finalise`) and are counted in :attr:`EnsembleResult.n_failed`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ctpg.forward import ScenarioResult
from ctpg.gradients import GradientMethod, Interpolating
from ctpg.problem import Problem

Array = jax.Array


class EnsembleResult(eqx.Module):
    """``J``, ``grad`` (ensemble mean plus regulariser) and the per-scenario results."""

    J: Array
    grad: Array
    per_scenario: ScenarioResult

    @property
    def n_failed(self) -> int:
        return int(np.sum(np.asarray(self.per_scenario.status) != 0))

    @property
    def grad_norm(self) -> float:
        return float(np.linalg.norm(np.asarray(self.grad)))


class ParameterError(ValueError):
    """The parameter vector has the wrong shape or non-finite entries."""


def check_parameters(problem: Problem, p: Any) -> Array:
    """``p`` as an array of the problem's dtype, or a :class:`ParameterError`."""
    arr = np.asarray(p)
    if arr.shape != (problem.n_params,):
        raise ParameterError(f"parameter vector has shape {arr.shape}, the policy needs ({problem.n_params},)")
    bad = np.nonzero(~np.isfinite(arr))[0]
    if bad.size:
        raise ParameterError(f"parameter vector has non-finite entries at index {bad[:10].tolist()}")
    return jnp.asarray(arr, problem.p0.dtype)


def _reduce(problem: Problem, p: Array, res: ScenarioResult) -> EnsembleResult:
    R, dR = jax.value_and_grad(problem.cost.R)(p)
    return EnsembleResult(J=jnp.mean(res.cost) + R, grad=jnp.mean(res.grad, axis=0) + dR, per_scenario=res)


class Ensemble:
    """Jitted ensemble cost / cost-and-gradient for one problem and gradient method.

    ``Ensemble(problem, method)(p)`` returns an :class:`EnsembleResult`;
    :meth:`cost` runs the forward solves only. ``compile_s`` records the first
    call's compile time per entry point.
    """

    def __init__(self, problem: Problem, method: GradientMethod | None = None):
        self.problem = problem
        self.method = method or Interpolating()
        self.x0s, self.rs = problem.scenarios.arrays(problem.p0.dtype)
        self.compile_s: dict[str, float] = {}

        def vg(p: Array, x0s: Array, rs: Array) -> EnsembleResult:
            res = jax.vmap(lambda x0, r: self.method.value_and_grad(problem, p, x0, r))(x0s, rs)
            return _reduce(problem, p, res)

        def cost(p: Array, x0s: Array, rs: Array) -> EnsembleResult:
            res = jax.vmap(lambda x0, r: self.method.cost(problem, p, x0, r))(x0s, rs)
            return _reduce(problem, p, res)

        self._fns: dict[str, Callable[..., EnsembleResult]] = {"value_and_grad": jax.jit(vg), "cost": jax.jit(cost)}
        self._compiled: dict[str, Any] = {}

    def compile(self, *which: str) -> float:
        """Compile the entry points ``which`` (default: cost and gradient) now; seconds taken."""
        total = 0.0
        for w in which or ("value_and_grad",):
            if w not in self._compiled:
                t = time.perf_counter()
                self._compiled[w] = self._fns[w].lower(self.problem.p0, self.x0s, self.rs).compile()
                self.compile_s[w] = time.perf_counter() - t
            total += self.compile_s[w]
        return total

    def _call(self, which: str, p: Any) -> EnsembleResult:
        p = check_parameters(self.problem, p)
        self.compile(which)
        out = self._compiled[which](p, self.x0s, self.rs)
        return jax.block_until_ready(out)

    def __call__(self, p: Any) -> EnsembleResult:
        return self._call("value_and_grad", p)

    def cost(self, p: Any) -> EnsembleResult:
        return self._call("cost", p)
