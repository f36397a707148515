"""Gradient methods for the per-scenario cost ``J_j(p)`` (paper, Section 2 and Remark 1).

Each method is a small strategy object, chosen by name (:func:`get_method`):

==================  ===========================================================
``interpolating``   Algorithm 1: dense forward solve, backward solve of
                    ``[lambda; mu]`` on the interpolated forward state (default;
                    on the forward steps, or adaptive with ``grid="adaptive"``).
``quadrature``      dense backward solve of ``lambda`` alone, then ``dJ/dp`` as a
                    separate adaptive quadrature of ``L_p + lambda^T F_p``.
``backsolve``       Chen et al.'s adjoint, state re-integrated backwards; reports
                    its reconstruction error of ``s(t_0)`` (``x0_error``).
``direct``          discretise-then-optimise through the adaptive solver
                    (diffrax ``RecursiveCheckpointAdjoint``); the reference.
``euler``           fixed-step explicit Euler, backpropagation through the steps
                    (the paper's ``discrete`` case), step ``dt``.
==================  ===========================================================

All return a :class:`ctpg.forward.ScenarioResult` (cost, gradient, status, step
counts). Failed scenarios carry ``problem.failure_cost`` and a zero gradient.
:func:`scenario_cost` wraps a method as a ``jax.custom_vjp`` function so that it
composes with ``jax.grad``, ``jit`` and ``vmap``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import ClassVar

import diffrax as dfx
import jax
import jax.numpy as jnp

from ctpg.costate import (
    backsolve_backward,
    costate_backward,
    forward_grid_backward,
    gradient_quadrature,
    interpolating_backward,
)
from ctpg.forward import (
    BACKWARD_FAILED,
    LEFT_VALID_REGION,
    OK,
    ScenarioResult,
    final_cost,
    finalise,
    solve_forward,
    status_of,
    succeeded,
)
from ctpg.problem import Problem

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class GradientMethod:
    """Base class: forward-only cost plus a method-specific cost-and-gradient."""

    name: ClassVar[str] = ""
    #: Whether the ensemble may split this method's scenarios over several devices.
    shardable: ClassVar[bool] = True

    def _forward(self, problem: Problem, p: Array, x0: Array, r: Array, dense: bool = False) -> dfx.Solution:
        return solve_forward(problem, p, x0, r, dense=dense)

    def cost(self, problem: Problem, p: Array, x0: Array, r: Array) -> ScenarioResult:
        """Forward solve only; ``grad`` is zero."""
        fwd = self._forward(problem, p, x0, r)
        return finalise(problem, final_cost(problem, fwd, r), jnp.zeros_like(p), status_of(fwd), fwd)

    def value_and_grad(self, problem: Problem, p: Array, x0: Array, r: Array) -> ScenarioResult:
        raise NotImplementedError

    def _tolerances(self, problem: Problem, rtol: float | None, atol: float | None) -> tuple[float, float]:
        return (problem.solver.rtol if rtol is None else rtol, problem.solver.atol if atol is None else atol)


def _backward_start(problem: Problem, status: Array, fwd: dfx.Solution, dtype: jnp.dtype) -> tuple[Array, Array]:
    """Where the backward solve starts, and the weight of ``phi`` in ``lambda`` there.

    ``t_f`` for a healthy forward solve; the cut-off time for a scenario stopped by
    the validity event under ``failure_gradient="partial"`` (no terminal cost); else
    ``t_0``, an empty backward solve (the scenario's gradient is zero anyway).
    """
    t0 = jnp.asarray(problem.t_span[0], dtype)
    start = jnp.where(status == OK, jnp.asarray(problem.t_span[1], dtype), t0)
    if problem.failure_gradient == "partial":
        start = jnp.where(status == LEFT_VALID_REGION, jnp.asarray(fwd.ts[-1], dtype), start)
    return start, (status == OK).astype(dtype)


@dataclasses.dataclass(frozen=True)
class Interpolating(GradientMethod):
    """Interpolating adjoint (paper, Algorithm 1): dense forward solve, costate solved backwards
    on the interpolated forward state.

    ``grid`` chooses the backward pass's steps:

    - ``"forward"`` (default): the forward solve's own step grid, backwards, with the same
      Runge-Kutta method and the costate's own error control; a forward step is taken
      whole where the step-size controller allows its length and subdivided where it does
      not (:func:`ctpg.costate.forward_grid_backward`).
    - ``"adaptive"``: a free error-controlled backward solve (the paper's Algorithm 1).

    Both control the costate's error with ``rtol``/``atol`` (default: the forward ones).
    With ``grid="adaptive"``, ``mu="steps"`` (default) integrates ``dJ/dp`` on the costate
    solve's own steps (Gauss-Legendre, :func:`ctpg.costate.step_quadrature`); ``mu="ode"``
    carries it in the backward ODE state, Algorithm 1 literally. Both use the same steps,
    since the error control sees ``lambda`` only.
    """

    name: ClassVar[str] = "interpolating"
    rtol: float | None = None
    atol: float | None = None
    mu: str = "steps"
    grid: str = "forward"

    def __post_init__(self) -> None:
        if self.grid not in ("forward", "adaptive"):
            raise ValueError(f"interpolating: grid must be 'forward' or 'adaptive', got {self.grid!r}")
        if self.mu not in ("steps", "ode"):
            raise ValueError(f"interpolating: mu must be 'steps' or 'ode', got {self.mu!r}")
        if self.grid == "forward" and self.mu != "steps":
            raise ValueError("interpolating: mu='ode' applies to grid='adaptive' only")

    def value_and_grad(self, problem: Problem, p: Array, x0: Array, r: Array) -> ScenarioResult:
        fwd = self._forward(problem, p, x0, r, dense=True)
        J, status = final_cost(problem, fwd, r), status_of(fwd)
        t_start, phi_w = _backward_start(problem, status, fwd, p.dtype)
        tol = self._tolerances(problem, self.rtol, self.atol)
        if self.grid == "forward":
            g, ok, stats = forward_grid_backward(problem, fwd, p, r, t_start, *tol, phi_weight=phi_w)
        else:
            g, ok, stats = interpolating_backward(problem, fwd, p, r, t_start, *tol, mu=self.mu, phi_weight=phi_w)
        status = jnp.where((status == OK) & ~ok, BACKWARD_FAILED, status)
        return finalise(problem, J, g, status, fwd, stats)


@dataclasses.dataclass(frozen=True)
class Quadrature(GradientMethod):
    """Quadrature adjoint: dense costate solve, then the ``dJ/dp`` integral separately."""

    name: ClassVar[str] = "quadrature"
    rtol: float | None = None
    atol: float | None = None

    def value_and_grad(self, problem: Problem, p: Array, x0: Array, r: Array) -> ScenarioResult:
        fwd = self._forward(problem, p, x0, r, dense=True)
        J, status = final_cost(problem, fwd, r), status_of(fwd)
        tol = self._tolerances(problem, self.rtol, self.atol)
        t_start, phi_w = _backward_start(problem, status, fwd, p.dtype)
        bwd = costate_backward(problem, fwd, p, r, t_start, *tol, phi_weight=phi_w)
        g, ok_q, (acc_q, rej_q) = gradient_quadrature(problem, fwd, bwd, p, r, t_start, *tol)
        ok = succeeded(bwd) & ok_q
        stats = (bwd.stats["num_accepted_steps"] + acc_q, bwd.stats["num_rejected_steps"] + rej_q)
        status = jnp.where((status == OK) & ~ok, BACKWARD_FAILED, status)
        return finalise(problem, J, g, status, fwd, stats)


@dataclasses.dataclass(frozen=True)
class Backsolve(GradientMethod):
    """Backsolve adjoint (Chen et al. 2018): memory-light, unstable for stable loops.

    ``x0_error`` in the result is ``||s_back(t_0) - s_0||_inf / max(1, ||s_0||_inf)``:
    when it is large, the gradient is wrong.
    """

    name: ClassVar[str] = "backsolve"
    rtol: float | None = None
    atol: float | None = None

    def value_and_grad(self, problem: Problem, p: Array, x0: Array, r: Array) -> ScenarioResult:
        fwd = self._forward(problem, p, x0, r)
        J, status = final_cost(problem, fwd, r), status_of(fwd)
        s0 = problem.s0(x0, r)
        t_start, phi_w = _backward_start(problem, status, fwd, p.dtype)
        g, s_back, ok, stats = backsolve_backward(
            problem, fwd.ys[-1][: problem.n_s], p, r, t_start, *self._tolerances(problem, self.rtol, self.atol), phi_weight=phi_w
        )
        err = jnp.max(jnp.abs(s_back - s0)) / jnp.maximum(1.0, jnp.max(jnp.abs(s0)))
        err = jnp.where(status == OK, err, jnp.zeros_like(err))
        status = jnp.where((status == OK) & ~ok, BACKWARD_FAILED, status)
        return finalise(problem, J, g, status, fwd, stats, x0_error=err)


@dataclasses.dataclass(frozen=True)
class Direct(GradientMethod):
    """Discretise-then-optimise through the adaptive solver (reverse mode, checkpointed)."""

    name: ClassVar[str] = "direct"
    # Reverse mode through diffrax's checkpointed loop fails inside shard_map (its
    # closure conversion sees differently typed arguments), so it runs on one device.
    shardable: ClassVar[bool] = False

    def _solve(self, problem: Problem, p: Array, x0: Array, r: Array) -> dfx.Solution:
        return self._forward(problem, p, x0, r)

    def value_and_grad(self, problem: Problem, p: Array, x0: Array, r: Array) -> ScenarioResult:
        def J(p_: Array) -> tuple[Array, dfx.Solution]:
            sol = self._solve(problem, p_, x0, r)
            return final_cost(problem, sol, r), sol

        (cost, fwd), g = jax.value_and_grad(J, has_aux=True)(p)
        return finalise(problem, cost, g, status_of(fwd), fwd)


@dataclasses.dataclass(frozen=True)
class Euler(Direct):
    """Fixed-step explicit Euler with backpropagation through the steps (paper, case ``discrete``)."""

    name: ClassVar[str] = "euler"
    dt: float = 1e-3

    def __post_init__(self) -> None:
        if not self.dt > 0:
            raise ValueError(f"euler: dt must be positive, got {self.dt!r}")

    def _forward(self, problem: Problem, p: Array, x0: Array, r: Array, dense: bool = False) -> dfx.Solution:
        # The step count is known, so store every step for the reverse pass (no recomputation).
        n = int(round((problem.t_span[1] - problem.t_span[0]) / self.dt)) + 1
        return solve_forward(problem, p, x0, r, solver="Euler", dt=self.dt, adjoint=dfx.RecursiveCheckpointAdjoint(checkpoints=n))


METHODS: dict[str, type[GradientMethod]] = {
    cls.name: cls for cls in (Interpolating, Quadrature, Backsolve, Direct, Euler)
}


def get_method(name: str, **options: float) -> GradientMethod:
    """A gradient method by name, e.g. ``get_method("euler", dt=1e-3)``."""
    if name not in METHODS:
        raise ValueError(f"unknown gradient method {name!r}; known: {', '.join(METHODS)}")
    return METHODS[name](**options)


def scenario_cost(problem: Problem, method: GradientMethod) -> Callable[[Array, Array, Array], Array]:
    """``J_j(p, x0, r)`` as a ``jax.custom_vjp`` function whose VJP is ``method``'s gradient.

    The primal runs the forward solve only; under differentiation the forward rule
    runs the method's forward and backward passes and keeps ``dJ_j/dp`` as the
    residual. ``x0`` and ``r`` get zero cotangents (they are data, not parameters).
    """

    @jax.custom_vjp
    def J(p: Array, x0: Array, r: Array) -> Array:
        return method.cost(problem, p, x0, r).cost

    def fwd(p: Array, x0: Array, r: Array) -> tuple[Array, tuple[Array, Array, Array]]:
        res = method.value_and_grad(problem, p, x0, r)
        return res.cost, (res.grad, x0, r)

    def bwd(resid: tuple[Array, Array, Array], ct: Array) -> tuple[Array, Array, Array]:
        g, x0, r = resid
        return ct * g, jnp.zeros_like(x0), jnp.zeros_like(r)

    J.defvjp(fwd, bwd)
    return J
