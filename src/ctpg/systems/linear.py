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
import math
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg as sla

from ctpg.model.policies import Bounded, Constant, Linear
from ctpg.model.problem import Cost, PlantParameters, Problem, SolverSettings, StateBounds
from ctpg.model.regularisers import L2Regulariser
from ctpg.model.scenarios import Scenarios
from ctpg.model.structures import FunctionStructure, StaticFeedback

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


#: The third-order lag ``P = 1/(s + 1)^3`` in companion form (``x[0]`` the output).
LAG_A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, -3.0, -3.0]])
LAG_B = np.array([[0.0], [0.0], [1.0]])
#: The bounds of the lag problem's one gain.
LAG_GAIN_BOUNDS = (0.01, 7.9)


def lag_gain(p: Any) -> float:
    """The gain ``k`` of :func:`lag_problem`'s parameters ``p``."""
    lo, hi = LAG_GAIN_BOUNDS
    return lo + (hi - lo) / (1 + math.exp(-float(np.ravel(p)[0])))


def lag_problem(k0: float = 1.0, requirements: tuple[Any, ...] = ()) -> Problem:
    """A problem with known answers for requirements (``docs/requirements.md``, ``tests/test_requirements.py``).

    ``u = k (r - y)`` on ``P = 1/(s + 1)^3``, one scenario (a unit step from rest), cost
    ``int (y - r)^2 + 1e-3 u^2 dt`` over 30 s; ``k`` (bounded in :data:`LAG_GAIN_BOUNDS`) starts at
    ``k0``. The loop ``L = k P`` has its closed-loop poles at ``-1 + k^(1/3) e^(+-i pi/3)`` and
    ``-1 - k^(1/3)`` (unstable from ``k = 8``); the cost alone is least at ``k* = 4.75``.
    """
    lo, hi = LAG_GAIN_BOUNDS
    structure = FunctionStructure(
        n_xc=0, n_gains=1, policy_inputs_fn=lambda t, xc, y, r: jnp.zeros(1, y.dtype),
        dynamics_fn=lambda t, xc, y, r, K: jnp.zeros(0, y.dtype), control_fn=lambda t, xc, y, r, K: jnp.stack([K[0] * (r[0] - y[0])]))
    policy = Bounded(Constant(jnp.array([math.log((k0 - lo) / (hi - k0))])), (lo,), (hi,))
    return Problem(plant=LinearPlant(LAG_A, LAG_B), structure=structure, policy=policy,
                   cost=Cost(running=lambda t, x, xc, y, u, r: (x[0] - r[0]) ** 2 + 1e-3 * u[0] ** 2),
                   scenarios=Scenarios(np.zeros((1, 3)), np.ones((1, 1))), t_span=(0.0, 30.0),
                   solver=SolverSettings(rtol=1e-8, atol=1e-10), requirements=tuple(requirements))


@dataclasses.dataclass(frozen=True, eq=False)
class SecondOrderPlant:
    """``P(s) = 1 / (s (s + a))``: ``x_1' = x_2``, ``x_2' = -a x_2 + u``, ``y = x``; ``a`` is a plant
    parameter (``a < 0``: an unstable plant, which a small gain does not stabilise)."""

    parameters: ClassVar[PlantParameters] = PlantParameters(("a",), (1.0,))
    n_x: ClassVar[int] = 2
    n_u: ClassVar[int] = 1

    def dynamics(self, t: Array, x: Array, u: Array, theta: Array) -> Array:
        return jnp.stack([x[1], -theta[0] * x[1] + u[0]])

    def output(self, t: Array, x: Array, theta: Array) -> Array:
        return x


#: The bounds of :func:`second_order_problem`'s gain.
SECOND_ORDER_GAIN_BOUNDS = (0.05, 20.0)


def second_order_gain(p: Any) -> float:
    """The gain ``k`` of :func:`second_order_problem`'s parameters ``p``."""
    lo, hi = SECOND_ORDER_GAIN_BOUNDS
    return lo + (hi - lo) / (1 + math.exp(-float(np.ravel(p)[0])))


def second_order_parameters(k: float) -> np.ndarray:
    """The parameters ``p`` of :func:`second_order_problem` whose gain is ``k`` (the inverse of :func:`second_order_gain`)."""
    lo, hi = SECOND_ORDER_GAIN_BOUNDS
    return np.array([math.log((k - lo) / (hi - k))])


def second_order_problem(k0: float = 1.0, *, a: Any = 1.0, rho: float = 0.01, T: float = 40.0,
                         requirements: tuple[Any, ...] = (), rtol: float = 1e-8, atol: float = 1e-10) -> Problem:
    """The known-answer problem of the time-domain requirements (``tests/test_robustness.py``,
    ``docs/requirements.md``): ``u = k (r - x_1)`` on ``1 / (s (s + a))``, a unit step from rest,
    cost ``int (r - x_1)^2 + rho u^2 dt`` over ``T``; ``k`` (bounded in
    :data:`SECOND_ORDER_GAIN_BOUNDS`) starts at ``k0``; ``a`` one value or one per scenario.

    The closed loop ``s^2 + a s + k`` has ``zeta = a / (2 sqrt k)``; the step's overshoot is
    ``exp(-pi zeta / sqrt(1 - zeta^2))``; the largest ``|u|`` is ``k``, at ``t = 0+``; and, as
    ``T -> inf``, ``J = (1 + rho k^2)(1 + a^2 / k) / (2 a)`` (:func:`second_order_cost`). The state
    must stay within ``|x_i| < 100`` (an unstable loop is stopped there).
    """
    lo, hi = SECOND_ORDER_GAIN_BOUNDS
    a = np.atleast_1d(np.asarray(a, float))
    structure = FunctionStructure(
        n_xc=0, n_gains=1, policy_inputs_fn=lambda t, xc, y, r: jnp.zeros(1, y.dtype),
        dynamics_fn=lambda t, xc, y, r, K: jnp.zeros(0, y.dtype), control_fn=lambda t, xc, y, r, K: jnp.stack([K[0] * (r[0] - y[0])]))
    policy = Bounded(Constant(jnp.array([math.log((k0 - lo) / (hi - k0))])), (lo,), (hi,))
    n = a.size
    return Problem(plant=SecondOrderPlant(), structure=structure, policy=policy,
                   cost=Cost(running=lambda t, x, xc, y, u, r: (r[0] - x[0]) ** 2 + rho * u[0] ** 2),
                   scenarios=Scenarios(np.zeros((n, 2)), np.ones((n, 1)), params={"a": a}), t_span=(0.0, T),
                   solver=SolverSettings(rtol=rtol, atol=atol), valid=StateBounds((-100.0, -100.0), (100.0, 100.0)),
                   requirements=tuple(requirements))


def second_order_cost(k: float, a: float = 1.0, rho: float = 0.01) -> float:
    """``J = (1 + rho k^2)(1 + a^2 / k) / (2 a)``: :func:`second_order_problem`'s cost over an infinite horizon."""
    return (1 + rho * k**2) * (1 + a**2 / k) / (2 * a)


def second_order_step(t: Any, k: float, a: float = 1.0) -> np.ndarray:
    """``x_1(t)`` of :func:`second_order_problem` (``zeta < 1``): ``1 - e^{-zeta w t}(cos w_d t + zeta / sqrt(1 - zeta^2) sin w_d t)``."""
    w = math.sqrt(k)
    z = a / (2 * w)
    wd = w * math.sqrt(1 - z * z)
    t = np.asarray(t, float)
    return 1 - np.exp(-z * w * t) * (np.cos(wd * t) + z / math.sqrt(1 - z * z) * np.sin(wd * t))


def second_order_overshoot(k: float, a: float = 1.0) -> float:
    """The step's overshoot ``exp(-pi zeta / sqrt(1 - zeta^2))``, ``zeta = a / (2 sqrt k)`` (0 from ``zeta >= 1``)."""
    z = a / (2 * math.sqrt(k))
    return math.exp(-math.pi * z / math.sqrt(1 - z * z)) if z < 1 else 0.0


@dataclasses.dataclass(frozen=True, eq=False)
class ResonancePlant:
    """A lightly damped oscillator driven at the frequency ``w`` (a plant parameter): state
    ``z = [x, v, s, c]`` with ``x' = v``, ``v' = -k x - c_d v + u + s`` and the exosystem
    ``s' = w c``, ``c' = -w s`` (from ``s = 0, c = 1``: ``s(t) = sin(w t)``); output ``y = z``."""

    k: float = 1.0
    c_d: float = 0.06
    parameters: ClassVar[PlantParameters] = PlantParameters(("w",), (1.0,), lower=(0.0,))

    n_x: ClassVar[int] = 4
    n_u: ClassVar[int] = 1

    def dynamics(self, t: Array, z: Array, u: Array, theta: Array) -> Array:
        x, v, s, c = z
        w = theta[0]
        return jnp.stack([v, -self.k * x - self.c_d * v + u[0] + s, w * c, -w * s])

    def output(self, t: Array, z: Array, theta: Array) -> Array:
        return z


#: The resonance problem's fixed feedback ``u = W z`` (position feedback only: the closed loop's
#: natural frequency is ``sqrt(k + 1) = 1.414`` rad/s, its damping ratio 0.021).
RESONANCE_W = np.array([[-1.0, 0.0, 0.0, 0.0]])
#: Its horizon (s).
RESONANCE_T = 20.0


def resonance_problem(T: float = RESONANCE_T) -> Problem:
    """The falsification problem with a known answer (``tests/test_falsify.py``): the cost
    ``int_0^T x^2 dt`` of :class:`ResonancePlant` under ``u = W z`` (:data:`RESONANCE_W`), from rest,
    as a function of the forcing frequency ``w`` (the plant parameter). Its maximum over
    ``0.5 <= w <= 3`` is interior, near the closed loop's resonance, and
    :func:`resonance_cost` gives it exactly."""
    plant = ResonancePlant()
    z0 = np.array([[0.0, 0.0, 0.0, 1.0]])
    return Problem(plant=plant, structure=StaticFeedback(n_gains=1), policy=Linear(jnp.asarray(RESONANCE_W)),
                   cost=Cost(lambda t, x, xc, y, u, r: x[0] ** 2), scenarios=Scenarios(z0, np.zeros((1, 1))),
                   t_span=(0.0, T), solver=SolverSettings(rtol=1e-9, atol=1e-11), valid=StateBounds((-1e6,) * 4, (1e6,) * 4))


def resonance_cost(w: float, T: float = RESONANCE_T, phase: float = 0.0) -> float:
    """``int_0^T x^2 dt`` of :func:`resonance_problem` at the frequency ``w``, in closed form: with
    ``z' = M z`` and ``Q = e_1 e_1^T``, ``int_0^T e^{M^T t} Q e^{M t} dt = F^T G`` from
    ``expm([[-M^T, Q], [0, M]] T) = [[., G], [0, F]]`` (Van Loan 1978). ``phase``: the forcing's initial
    ``z_3`` (``z_0 = (0, 0, phase, 1)``; 0 in :func:`resonance_problem`, a searched name ``x[2]`` elsewhere)."""
    plant = ResonancePlant()
    A = np.array([[0.0, 1.0, 0.0, 0.0], [-plant.k, -plant.c_d, 1.0, 0.0], [0.0, 0.0, 0.0, w], [0.0, 0.0, -w, 0.0]])
    M = A + np.array([[0.0], [1.0], [0.0], [0.0]]) @ RESONANCE_W
    Q = np.zeros((4, 4))
    Q[0, 0] = 1.0
    E = sla.expm(np.block([[-M.T, Q], [np.zeros((4, 4)), M]]) * T)
    z0 = np.array([0.0, 0.0, phase, 1.0])
    return float(z0 @ (E[4:, 4:].T @ E[:4, 4:]) @ z0)


def resonance_worst(w_range: tuple[float, float] = (0.5, 3.0), phase: float = 0.0, T: float = RESONANCE_T
                    ) -> tuple[float, float]:
    """``(w*, J*)``: the largest :func:`resonance_cost` over ``w_range``, on a grid of 2001 frequencies refined by
    a bounded scalar search (``scipy.optimize.minimize_scalar``, ``xatol`` 1e-10) between the best point's
    neighbours: the known answer the falsification tests and examples compare with."""
    import scipy.optimize as so

    ws = np.linspace(*w_range, 2001)
    i = int(np.argmax([resonance_cost(w, T, phase) for w in ws]))
    res = so.minimize_scalar(lambda w: -resonance_cost(w, T, phase), bounds=(ws[max(i - 1, 0)], ws[min(i + 1, len(ws) - 1)]),
                             method="bounded", options={"xatol": 1e-10})
    return float(res.x), float(-res.fun)


#: The box problem's dimension and horizon (s).
BOX_N, BOX_T = 8, 5.0


def box_matrices(n: int = BOX_N, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(A, Q, M)`` of :func:`box_problem`: a stable ``A = U D U^T + K`` drawn from ``seed``, ``D`` diagonal in
    ``[-1.5, -0.3]`` and ``K`` skew-symmetric (so every eigenvalue's real part lies in ``[-1.5, -0.3]``:
    Bendixson's theorem bounds it by the symmetric part's eigenvalues); a positive semidefinite weight
    ``Q = C^T C`` of rank 3 with random ``C`` (entries of both signs, so the worst initial state is not the
    all-ones corner); and ``M = int_0^T e^{A^T t} Q e^{A t} dt`` (Van Loan 1978), the cost's matrix:
    ``J(x_0) = x_0^T M x_0``."""
    rng = np.random.default_rng(seed)
    U, _ = np.linalg.qr(rng.standard_normal((n, n)))
    D = np.diag(-rng.uniform(0.3, 1.5, n))
    S = rng.standard_normal((n, n))
    A = U @ D @ U.T + 0.8 * (S - S.T) / 2
    C = rng.standard_normal((3, n))
    Q = C.T @ C
    E = sla.expm(np.block([[-A.T, Q], [np.zeros((n, n)), A]]) * BOX_T)
    return A, Q, E[n:, n:].T @ E[:n, n:]


def box_problem(n: int = BOX_N, seed: int = 0) -> Problem:
    """A falsification problem with a known answer in ``n`` dimensions (issue #37): the cost
    ``int_0^T x^T Q x dt`` of ``x' = A x`` (:func:`box_matrices`; no input) from the initial state ``x_0``, searched
    in the box ``[-1, 1]^n`` (the names ``x[0]``, ..., ``x[n-1]``). ``J = x_0^T M x_0`` is a convex quadratic, so
    its maximum over the box lies at a vertex, and :func:`box_worst` finds it by enumerating the ``2^n``
    vertices; a local ascent ends at a vertex too, but not always the best."""
    A, Q, _ = box_matrices(n, seed)
    plant = LinearPlant(A, np.zeros((n, 1)))
    Qj = jnp.asarray(Q)
    return Problem(plant=plant, structure=StaticFeedback(n_gains=1), policy=Linear(jnp.zeros((1, n))),
                   cost=Cost(lambda t, x, xc, y, u, r: x @ Qj.astype(x.dtype) @ x),
                   scenarios=Scenarios(np.zeros((1, n)), np.zeros((1, 1))), t_span=(0.0, BOX_T),
                   solver=SolverSettings(rtol=1e-9, atol=1e-11), valid=StateBounds((-1e6,) * n, (1e6,) * n))


def box_worst(n: int = BOX_N, seed: int = 0) -> tuple[np.ndarray, float, float]:
    """``(x_0*, J*, J_2)``: the worst vertex of ``[-1, 1]^n`` for :func:`box_problem` by enumeration (``x_0`` and
    ``-x_0`` tie), its cost, and the second-best cost over the vertices that are not ``+-x_0*``."""
    import itertools

    M = box_matrices(n, seed)[2]
    V = np.array(list(itertools.product((-1.0, 1.0), repeat=n)))
    J = np.einsum("ij,jk,ik->i", V, M, V)
    order = np.argsort(-J)
    best = V[order[0]]
    second = next(J[i] for i in order if not (np.array_equal(V[i], best) or np.array_equal(V[i], -best)))
    return best, float(J[order[0]]), float(second)
