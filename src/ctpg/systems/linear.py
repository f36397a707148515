"""Linear plant with static state feedback and quadratic cost: the closed-form test case.

``x' = A x + B u``, ``u = W x`` (policy :class:`ctpg.model.policies.Linear`), running cost
``L = x^T Q x + u^T R u``, terminal cost ``phi = x^T S x``. With
``A_cl = A + B W`` Hurwitz and ``P`` the solution of the Lyapunov equation
``A_cl^T P + P A_cl + Q + W^T R W = 0``, the cost from ``x_0`` over ``[0, T]`` is

.. math::  J(x_0) = x_0^T \\big[P + e^{A_{cl}^T T}(S - P)e^{A_{cl} T}\\big] x_0,

since ``d/dt (x^T P x) = -x^T (Q + W^T R W) x``. With ``S = P_are`` (the Riccati
solution) the LQR gain ``W* = -R^{-1} B^T P_are`` minimises ``J`` for every ``x_0``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg as sla

from ctpg.model.policies import Linear
from ctpg.model.problem import Cost, L2Regulariser, Problem, SolverSettings, StateBounds
from ctpg.model.scenarios import Scenarios
from ctpg.model.structures import StaticFeedback

Array = jax.Array


@dataclasses.dataclass(frozen=True, eq=False)
class LinearPlant:
    """``x' = A x + B u``, ``y = x``."""

    A: np.ndarray
    B: np.ndarray

    @property
    def n_x(self) -> int:
        return int(np.shape(self.A)[0])

    @property
    def n_u(self) -> int:
        return int(np.shape(self.B)[1])

    def dynamics(self, t: Array, x: Array, u: Array) -> Array:
        return jnp.asarray(self.A, x.dtype) @ x + jnp.asarray(self.B, x.dtype) @ u

    def output(self, t: Array, x: Array) -> Array:
        return x


def closed_form_cost(A, B, W, Q, R, S, T: float, x0) -> float:
    """``J(x_0)`` of the module docstring (Lyapunov equation, matrix exponential)."""
    Acl = A + B @ W
    Qbar = Q + W.T @ R @ W
    P = sla.solve_continuous_lyapunov(Acl.T, -Qbar)
    E = sla.expm(Acl * T)
    M = P + E.T @ (S - P) @ E
    x0 = np.asarray(x0, float)
    return float(x0 @ M @ x0)


def lqr_gain(A, B, Q, R) -> tuple[np.ndarray, np.ndarray]:
    """``(W*, P_are)``: the optimal feedback ``u = W* x`` and the Riccati solution."""
    P = sla.solve_continuous_are(A, B, Q, R)
    return -np.linalg.solve(R, B.T @ P), P


def lqr_problem(
    A, B, Q, R, S, W0, x0s, T: float = 1.0, *, rtol: float = 1e-8, atol: float = 1e-10, reg: float = 0.0
) -> Problem:
    """The linear-quadratic problem over the initial states ``x0s`` (rows)."""
    A, B, Q, R, S = (np.asarray(m, float) for m in (A, B, Q, R, S))
    x0s = np.atleast_2d(np.asarray(x0s, float))
    n = A.shape[0]

    def running(t, x, xc, y, u, r):
        return x @ jnp.asarray(Q, x.dtype) @ x + u @ jnp.asarray(R, x.dtype) @ u

    def terminal(x, xc, r):
        return x @ jnp.asarray(S, x.dtype) @ x

    return Problem(
        plant=LinearPlant(A, B),
        structure=StaticFeedback(n_gains=B.shape[1]),
        policy=Linear(jnp.asarray(W0)),
        dtype=np.asarray(W0).dtype,  # the gain's precision (a float32 array asks for float32)
        cost=Cost(running, terminal, L2Regulariser(reg) if reg else None),
        scenarios=Scenarios(x0s, np.zeros((x0s.shape[0], 1))),
        t_span=(0.0, T),
        solver=SolverSettings(rtol=rtol, atol=atol),
        valid=StateBounds((-1e6,) * n, (1e6,) * n),
    )
