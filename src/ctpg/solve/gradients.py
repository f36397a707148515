"""Gradient methods for the per-scenario cost ``J_j(p)`` (paper, Section 2 and Remark 1).

Each method is a small strategy object (equinox's abstract/final pattern: the
abstract base :class:`AbstractGradientMethod` declares the interface, the concrete
classes are final):

=======================  ===========================================================
:class:`Interpolating`   Algorithm 1: dense forward solve, backward solve of the
                         costate (eq. (6)) on the interpolated forward state and
                         ``dJ/dp`` (eq. (7)) (default; on the forward steps, or a
                         free adaptive backward solve with ``grid="adaptive"``).
:class:`Quadrature`      dense backward solve of ``lambda`` alone, then ``dJ/dp`` as a
                         separate adaptive quadrature of ``L_p + lambda^T F_p``.
:class:`Backsolve`       Chen et al.'s adjoint, state re-integrated backwards; reports
                         its reconstruction error of ``s(t_0)`` (``x0_error``).
:class:`Direct`          discretise-then-optimise through the adaptive solver
                         (diffrax ``RecursiveCheckpointAdjoint``); the reference.
:class:`Euler`           fixed-step explicit Euler, backpropagation through the steps
                         (the paper's ``discrete`` case), step ``dt``.
=======================  ===========================================================

All take one scenario ``(x0, r, theta)`` and return a
:class:`ctpg.solve.forward.ScenarioResult` (cost, gradient, status, step counts). Failed
scenarios carry ``problem.failure_cost`` and a zero gradient. :func:`scenario_cost`
wraps a method as a ``jax.custom_vjp`` function so that it composes with
``jax.grad``, ``jit`` and ``vmap``. Names (``"interpolating"``, ...) are mapped to
these objects by the config layer (:mod:`ctpg.runs.config`), not here.

References: R. T. Q. Chen, Y. Rubanova, J. Bettencourt, D. Duvenaud, "Neural ordinary
differential equations", NeurIPS 2018 (backsolve).
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from typing import ClassVar

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp

from ctpg.model._validation import require
from ctpg.model.problem import Problem
from ctpg.solve.costate import (
    backsolve_backward,
    costate_backward,
    forward_grid_backward,
    gradient_quadrature,
    interpolating_backward,
)
from ctpg.solve.forward import (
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

Array = jax.Array


class AbstractGradientMethod(eqx.Module):
    """A way to compute ``J_j`` and ``dJ_j/dp`` for one scenario ``(x0, r, theta)``.

    Concrete methods define ``name`` (for reports), ``shardable`` (whether the
    ensemble may split the scenarios over several devices), :meth:`forward` (the
    forward solve they differentiate) and :meth:`value_and_grad`.
    """

    name: eqx.AbstractClassVar[str]
    shardable: eqx.AbstractClassVar[bool]

    @abc.abstractmethod
    def forward(self, problem: Problem, p: Array, x0: Array, r: Array, theta: Array, dense: bool = False) -> dfx.Solution:
        """The forward solve of ``[x; x_c; int L]``."""

    @abc.abstractmethod
    def value_and_grad(self, problem: Problem, p: Array, x0: Array, r: Array, theta: Array) -> ScenarioResult:
        """Cost and gradient of one scenario."""

    def cost(self, problem: Problem, p: Array, x0: Array, r: Array, theta: Array) -> ScenarioResult:
        """Forward solve only; ``grad`` is zero."""
        fwd = self.forward(problem, p, x0, r, theta)
        return finalise(problem, final_cost(problem, fwd, r), jnp.zeros_like(p), status_of(fwd), fwd)


GradientMethod = AbstractGradientMethod  # the name used in signatures and reports


def _tolerances(problem: Problem, rtol: float | None, atol: float | None) -> tuple[float, float]:
    return (problem.solver.rtol if rtol is None else rtol, problem.solver.atol if atol is None else atol)


class AbstractAdjointMethod(AbstractGradientMethod):
    """A continuous adjoint: a backward solve with its own tolerances ``rtol``/``atol``
    (``None``: the problem's), after the problem's adaptive forward solve."""

    rtol: float | None = eqx.field(default=None, static=True)
    atol: float | None = eqx.field(default=None, static=True)

    def __check_init__(self) -> None:
        for key in ("rtol", "atol"):
            v = getattr(self, key)
            require(v is None or 0 < v < float("inf"), ValueError, type(self).__name__, key, "must be > 0 (or None: the problem's)", v)

    def forward(self, problem: Problem, p: Array, x0: Array, r: Array, theta: Array, dense: bool = False) -> dfx.Solution:
        return solve_forward(problem, p, x0, r, theta, dense=dense)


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


class Interpolating(AbstractAdjointMethod):
    """Interpolating adjoint (paper, Algorithm 1): dense forward solve, costate solved backwards
    on the interpolated forward state.

    ``grid`` chooses the backward pass's steps:

    - ``"forward"`` (default): the forward solve's own step grid, backwards, with the same
      Runge-Kutta method and the costate's own error control; a forward step is taken
      whole where the step-size controller allows its length and subdivided where it does
      not (:func:`ctpg.solve.costate.forward_grid_backward`).
    - ``"adaptive"``: a free error-controlled backward solve (the paper's Algorithm 1).

    Both control the costate's error with ``rtol``/``atol`` (default: the forward ones).
    With ``grid="adaptive"``, ``mu="steps"`` (default) integrates ``dJ/dp`` on the costate
    solve's own steps (Gauss-Legendre, :func:`ctpg.solve.costate.step_quadrature`); ``mu="ode"``
    carries it in the backward ODE state, Algorithm 1 literally. Both use the same steps,
    since the error control sees ``lambda`` only.
    """

    name: ClassVar[str] = "interpolating"
    shardable: ClassVar[bool] = True
    mu: str = eqx.field(default="steps", static=True)
    grid: str = eqx.field(default="forward", static=True)

    def __check_init__(self) -> None:
        require(self.grid in ("forward", "adaptive"), ValueError, "Interpolating", "grid", "must be 'forward' or 'adaptive'", self.grid)
        require(self.mu in ("steps", "ode"), ValueError, "Interpolating", "mu", "must be 'steps' or 'ode'", self.mu)
        require(self.grid == "adaptive" or self.mu == "steps", ValueError, "Interpolating", "mu",
                "'ode' applies to grid='adaptive' only", self.mu)

    def value_and_grad(self, problem: Problem, p: Array, x0: Array, r: Array, theta: Array) -> ScenarioResult:
        fwd = self.forward(problem, p, x0, r, theta, dense=True)
        J, status = final_cost(problem, fwd, r), status_of(fwd)
        t_start, phi_w = _backward_start(problem, status, fwd, p.dtype)
        tol = _tolerances(problem, self.rtol, self.atol)
        if self.grid == "forward":
            g, ok, stats = forward_grid_backward(problem, fwd, p, r, theta, t_start, *tol, phi_weight=phi_w)
        else:
            g, ok, stats = interpolating_backward(problem, fwd, p, r, theta, t_start, *tol, mu=self.mu, phi_weight=phi_w)
        status = jnp.where((status == OK) & ~ok, BACKWARD_FAILED, status)
        return finalise(problem, J, g, status, fwd, stats)


class Quadrature(AbstractAdjointMethod):
    """Quadrature adjoint: dense costate solve (eq. (6)), then the ``dJ/dp`` integral (eq. (7))
    as a separate adaptive quadrature."""

    name: ClassVar[str] = "quadrature"
    shardable: ClassVar[bool] = True

    def value_and_grad(self, problem: Problem, p: Array, x0: Array, r: Array, theta: Array) -> ScenarioResult:
        fwd = self.forward(problem, p, x0, r, theta, dense=True)
        J, status = final_cost(problem, fwd, r), status_of(fwd)
        tol = _tolerances(problem, self.rtol, self.atol)
        t_start, phi_w = _backward_start(problem, status, fwd, p.dtype)
        bwd = costate_backward(problem, fwd, p, r, theta, t_start, *tol, phi_weight=phi_w)
        g, ok_q, (acc_q, rej_q) = gradient_quadrature(problem, fwd, bwd, p, r, theta, t_start, *tol)
        ok = succeeded(bwd) & ok_q
        stats = (bwd.stats["num_accepted_steps"] + acc_q, bwd.stats["num_rejected_steps"] + rej_q)
        status = jnp.where((status == OK) & ~ok, BACKWARD_FAILED, status)
        return finalise(problem, J, g, status, fwd, stats)


class Backsolve(AbstractAdjointMethod):
    """Backsolve adjoint (Chen et al. 2018): memory-light, unstable for stable loops.

    ``x0_error`` in the result is ``||s_back(t_0) - s_0||_inf / max(1, ||s_0||_inf)``:
    when it is large, the gradient is wrong.
    """

    name: ClassVar[str] = "backsolve"
    shardable: ClassVar[bool] = True

    def value_and_grad(self, problem: Problem, p: Array, x0: Array, r: Array, theta: Array) -> ScenarioResult:
        fwd = self.forward(problem, p, x0, r, theta)
        J, status = final_cost(problem, fwd, r), status_of(fwd)
        s0 = problem.s0(x0, r)
        t_start, phi_w = _backward_start(problem, status, fwd, p.dtype)
        g, s_back, ok, stats = backsolve_backward(
            problem, fwd.ys[-1][: problem.n_s], p, r, theta, t_start, *_tolerances(problem, self.rtol, self.atol), phi_weight=phi_w
        )
        err = jnp.max(jnp.abs(s_back - s0)) / jnp.maximum(1.0, jnp.max(jnp.abs(s0)))
        err = jnp.where(status == OK, err, jnp.zeros_like(err))
        status = jnp.where((status == OK) & ~ok, BACKWARD_FAILED, status)
        return finalise(problem, J, g, status, fwd, stats, x0_error=err)


def _backpropagated(method: AbstractGradientMethod, problem: Problem, p: Array, x0: Array, r: Array, theta: Array) -> ScenarioResult:
    """Cost and gradient by reverse-mode differentiation of ``method.forward``."""

    def J(p_: Array) -> tuple[Array, dfx.Solution]:
        sol = method.forward(problem, p_, x0, r, theta)
        return final_cost(problem, sol, r), sol

    (cost, fwd), g = jax.value_and_grad(J, has_aux=True)(p)
    return finalise(problem, cost, g, status_of(fwd), fwd)


class Direct(AbstractGradientMethod):
    """Discretise-then-optimise through the adaptive solver (reverse mode, checkpointed)."""

    name: ClassVar[str] = "direct"
    # Reverse mode through diffrax's checkpointed loop fails inside shard_map (its
    # closure conversion sees differently typed arguments), so it runs on one device.
    shardable: ClassVar[bool] = False

    def forward(self, problem: Problem, p: Array, x0: Array, r: Array, theta: Array, dense: bool = False) -> dfx.Solution:
        return solve_forward(problem, p, x0, r, theta, dense=dense)

    def value_and_grad(self, problem: Problem, p: Array, x0: Array, r: Array, theta: Array) -> ScenarioResult:
        return _backpropagated(self, problem, p, x0, r, theta)


class Euler(AbstractGradientMethod):
    """Fixed-step explicit Euler with backpropagation through the steps (paper, case ``discrete``)."""

    name: ClassVar[str] = "euler"
    shardable: ClassVar[bool] = False  # reverse mode through diffrax's loop, as Direct
    dt: float = eqx.field(default=1e-3, static=True)

    def __check_init__(self) -> None:
        require(self.dt > 0, ValueError, "Euler", "dt", "must be > 0", self.dt)

    def forward(self, problem: Problem, p: Array, x0: Array, r: Array, theta: Array, dense: bool = False) -> dfx.Solution:
        # The step count is known, so store every step for the reverse pass (no recomputation).
        n = round((problem.t_span[1] - problem.t_span[0]) / self.dt) + 1
        return solve_forward(problem, p, x0, r, theta, solver=dfx.Euler(), dt=self.dt,
                             adjoint=dfx.RecursiveCheckpointAdjoint(checkpoints=n), dense=dense)

    def value_and_grad(self, problem: Problem, p: Array, x0: Array, r: Array, theta: Array) -> ScenarioResult:
        return _backpropagated(self, problem, p, x0, r, theta)


def scenario_cost(problem: Problem, method: AbstractGradientMethod) -> Callable[[Array, Array, Array, Array], Array]:
    """``J_j(p, x0, r, theta)`` as a ``jax.custom_vjp`` function whose VJP is ``method``'s gradient.

    The primal runs the forward solve only; under differentiation the forward rule
    runs the method's forward and backward passes and keeps ``dJ_j/dp`` as the
    residual. ``x0``, ``r`` and ``theta`` get zero cotangents (they are data, not
    parameters).
    """

    @jax.custom_vjp
    def J(p: Array, x0: Array, r: Array, theta: Array) -> Array:
        return method.cost(problem, p, x0, r, theta).cost

    def fwd(p: Array, x0: Array, r: Array, theta: Array) -> tuple[Array, tuple[Array, Array, Array, Array]]:
        res = method.value_and_grad(problem, p, x0, r, theta)
        return res.cost, (res.grad, x0, r, theta)

    def bwd(resid: tuple[Array, Array, Array, Array], ct: Array) -> tuple[Array, Array, Array, Array]:
        g, x0, r, theta = resid
        return ct * g, jnp.zeros_like(x0), jnp.zeros_like(r), jnp.zeros_like(theta)

    J.defvjp(fwd, bwd)
    return J
