"""Backward passes: the costate equation and the parameter gradient (paper, eqs. dlambda_dt, dJ_dp).

With the closed-loop state ``s = [x; x_c]``, vector field ``F(t, s, p)`` and
running cost ``L(t, s, p)``, the costate solves, backwards from ``t_f``,

.. math::

    \\dot\\lambda = -F_s^T \\lambda - L_s^T, \\qquad \\lambda(t_f) = \\phi_s^T,

and the gradient is

.. math::

    \\frac{dJ}{dp} = \\frac{dR}{dp} + \\int_{t_0}^{t_f} \\big(L_p + \\lambda^T F_p\\big)\\,dt.

Both products ``lambda^T F_s + L_s`` and ``lambda^T F_p + L_p`` come from one
``jax.vjp`` of ``(F, L)`` with cotangent ``(lambda, 1)``.

Three ways to get ``s(t)`` during the backward solve:

- :func:`interpolating_backward` (Algorithm 1): ``w = [lambda; mu]`` with
  ``mu' = -(lambda^T F_p + L_p)``, ``mu(t_f) = 0``, so ``mu(t_0) = int (...) dt``;
  ``s(t)`` from the forward solve's dense interpolant; error control on
  ``lambda`` only (``mu`` is excluded from the error norm).
- :func:`costate_backward` + :func:`gradient_quadrature`: ``lambda`` alone
  (dense), then ``mu`` as a separate adaptive quadrature over both interpolants.
- :func:`backsolve_backward` (Chen et al. 2018): ``s`` re-integrated backwards
  with ``lambda`` and ``mu``; unstable for stable closed loops (paper, Remark 1).
"""

from __future__ import annotations

from collections.abc import Callable

import diffrax as dfx
import jax
import jax.numpy as jnp
import optimistix as optx

from ctpg.forward import controller, make_solver
from ctpg.problem import Problem

Array = jax.Array


def adjoint_products(problem: Problem, t: Array, s: Array, p: Array, r: Array, lam: Array) -> tuple[Array, Array, Array]:
    """``(F(t, s, p), lambda^T F_s + L_s, lambda^T F_p + L_p)`` by one ``jax.vjp``."""
    (ds, L), vjp = jax.vjp(lambda s_, p_: problem.closed_loop(t, s_, p_, r), s, p)
    gs, gp = vjp((lam, jnp.ones_like(L)))
    return ds, gs, gp


def terminal_costate(problem: Problem, sf: Array, r: Array) -> Array:
    """``lambda(t_f) = (d phi / d s)^T`` at the final closed-loop state."""
    return jax.grad(problem.terminal)(sf, r)


def _backward_solve(
    problem: Problem,
    field: Callable[[Array, object, object], object],
    w_f: object,
    t_start: Array,
    rtol: float,
    atol: float,
    norm: Callable[[object], Array],
    dense: bool = False,
) -> dfx.Solution:
    """Integrate ``w' = field(t, w)`` from ``t_start`` down to ``t_0``."""
    dtype = jax.tree_util.tree_leaves(w_f)[0].dtype
    return dfx.diffeqsolve(
        dfx.ODETerm(field),
        make_solver(problem.solver.solver),
        t_start,
        jnp.asarray(problem.t_span[0], dtype),
        None,
        w_f,
        stepsize_controller=controller(problem, dtype, rtol, atol, norm),
        saveat=dfx.SaveAt(t1=True, dense=dense),
        max_steps=problem.solver.max_steps,
        throw=False,
    )


def _stats(sol: dfx.Solution) -> tuple[Array, Array]:
    return sol.stats["num_accepted_steps"], sol.stats["num_rejected_steps"]


def _ok(sol: dfx.Solution) -> Array:
    return sol.result == dfx.RESULTS.successful


def interpolating_backward(
    problem: Problem, fwd: dfx.Solution, p: Array, r: Array, t_start: Array, rtol: float, atol: float
) -> tuple[Array, Array, tuple[Array, Array]]:
    """Algorithm 1's backward pass on the dense forward solution ``fwd``.

    Returns ``(int (L_p + lambda^T F_p) dt, ok, (accepted, rejected))``.
    """
    n_s = problem.n_s

    def field(t: Array, w: tuple[Array, Array], args: object) -> tuple[Array, Array]:
        lam, _ = w
        s = fwd.evaluate(t)[:n_s]  # one interpolant evaluation per stage
        _, gs, gp = adjoint_products(problem, t, s, p, r, lam)
        return -gs, -gp

    sf = fwd.ys[-1][:n_s]
    w_f = (terminal_costate(problem, sf, r), jnp.zeros_like(p))
    sol = _backward_solve(problem, field, w_f, t_start, rtol, atol, norm=lambda w: optx.rms_norm(w[0]))
    mu0 = sol.ys[1][-1]
    return mu0, _ok(sol), _stats(sol)


def costate_backward(
    problem: Problem, fwd: dfx.Solution, p: Array, r: Array, t_start: Array, rtol: float, atol: float
) -> dfx.Solution:
    """``lambda(t)`` alone, backwards on the dense forward solution, with dense output."""
    n_s = problem.n_s

    def field(t: Array, lam: Array, args: object) -> Array:
        s = fwd.evaluate(t)[:n_s]
        _, gs, _ = adjoint_products(problem, t, s, p, r, lam)
        return -gs

    lam_f = terminal_costate(problem, fwd.ys[-1][:n_s], r)
    return _backward_solve(problem, field, lam_f, t_start, rtol, atol, norm=optx.rms_norm, dense=True)


def gradient_quadrature(
    problem: Problem,
    fwd: dfx.Solution,
    bwd: dfx.Solution,
    p: Array,
    r: Array,
    t_start: Array,
    rtol: float,
    atol: float,
) -> tuple[Array, Array, tuple[Array, Array]]:
    """``int_{t_0}^{t_f} (L_p + lambda^T F_p) dt`` over the two dense solutions.

    An adaptive quadrature: ``mu' = -(L_p + lambda^T F_p)`` whose right-hand side
    does not depend on ``mu``, integrated with error control on ``mu``.
    """
    n_s = problem.n_s

    def field(t: Array, mu: Array, args: object) -> Array:
        s = fwd.evaluate(t)[:n_s]
        lam = bwd.evaluate(t)
        _, _, gp = adjoint_products(problem, t, s, p, r, lam)
        return -gp

    sol = _backward_solve(problem, field, jnp.zeros_like(p), t_start, rtol, atol, norm=optx.rms_norm)
    return sol.ys[-1], _ok(sol), _stats(sol)


def backsolve_backward(
    problem: Problem, sf: Array, p: Array, r: Array, t_start: Array, rtol: float, atol: float
) -> tuple[Array, Array, Array, tuple[Array, Array]]:
    """Backsolve adjoint: ``w = [s; lambda; mu]`` from ``[s(t_f); phi_s; 0]`` down to ``t_0``.

    ``s' = F``, ``lambda' = -(lambda^T F_s + L_s)``, ``mu' = -(lambda^T F_p + L_p)``;
    error control on ``s`` and ``lambda``. Returns ``(mu(t_0), s_back(t_0), ok, stats)``.
    """

    def field(t: Array, w: tuple[Array, Array, Array], args: object) -> tuple[Array, Array, Array]:
        s, lam, _ = w
        ds, gs, gp = adjoint_products(problem, t, s, p, r, lam)
        return ds, -gs, -gp

    w_f = (sf, terminal_costate(problem, sf, r), jnp.zeros_like(p))
    sol = _backward_solve(
        problem, field, w_f, t_start, rtol, atol, norm=lambda w: optx.rms_norm((w[0], w[1]))
    )
    return sol.ys[2][-1], sol.ys[0][-1], _ok(sol), _stats(sol)
