"""The paper's missile with an LPV autopilot in place of the three-loop structure (paper, eq. (9)).

Same plant, scenarios, cost and scheduling variables ``(|alpha|, M, h)`` as
:mod:`ctpg.systems.missile`; the controller is a second-order :class:`ctpg.model.structures.LPV`::

    x_c' = A_c x_c + B_c [a_z/a_s; q; a_z_cmd/a_s]
    delta_c = C_c x_c + D_c [a_z/a_s; q; a_z_cmd/a_s]          (a_s = 100 m/s^2)

with all 15 entries of ``Pi = [[A_c, B_c], [C_c, D_c]]`` (3 x 5, row-major; names from
:meth:`ctpg.model.structures.LPV.gain_names`) given by the network
``Pi = lb + (ub - lb) sigmoid(MLP(|alpha|/(pi/6), M/4, h/11000))``. The reference model
``a_z_ref = a_z_cmd (1 - e^{-t/0.2})`` is not a controller state here but part of the
reference signal ``r(t) = [a_z_cmd, a_z_ref(t)]`` (its closed form), so the LPV's states are all
tunable; the running cost is the missile's, with ``a_z_ref`` read from ``r``.

Warm start: the network's last layer starts at zero weights and a bias that makes ``Pi`` the
three-loop autopilot with constant gains ``(K_A, K_I, K_R)`` (without its small gravity
feed-forward ``(a_z_cmd + g cos(gamma))/V``), the integrator rescaled by
``s = sqrt(100 K_I K_A)`` to balance the entries: ``x_1 = K_I x_int / s``,
``x_1' = (100 K_I K_A / s)(a_z_cmd - a_z)/a_s + (K_I/s) q``, ``delta_c = s x_1 + K_R q``; the
second state weakly coupled, ``x_2' = -x_2 + c (a_z_cmd - a_z)/a_s``, ``delta_c += c x_2``
(``c = 0.1``; with ``c = 0`` it would stay at 0 with zero gradient on all its entries, a saddle).
Bounds ``+-max(4 |Pi_0|, bound)`` per entry.

Sparsity (case ``lpv_sparse``): :class:`ctpg.model.regularisers.L1OutputRegulariser` on ``Pi / (ub - lb)``
at a 3 x 3 x 3 grid of ``(|alpha|, M, h)`` over the envelope the scenarios fly
(``|alpha|`` 0-20 deg, ``M`` 1.8-2.8, ``h`` 5000-8000 m), plus the missile's ``1e-4 ||p||^2``.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Mapping, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ctpg.model.policies import MLP, Bounded, Normalised
from ctpg.model.problem import Cost, Problem, SolverSettings
from ctpg.model.regularisers import L1OutputRegulariser, L2Regulariser
from ctpg.model.structures import LPV
from ctpg.systems.missile import autopilot, plant, settings

Array = jax.Array

A_S = 100.0  #: scale of a_z and a_z_cmd in the LPV's inputs, m/s^2
WARM_START = (1.0, 0.1, 1.0)  #: (K_A, K_I, K_R) of the warm start: constant three-loop gains with J = 48.5 on the base scenarios
L1_GRID = {"abs_alpha": (0.0, math.radians(10.0), math.radians(20.0)), "M": (1.8, 2.3, 2.8), "h": (5000.0, 6500.0, 8000.0)}


def lpv_structure(order: int = 2, mask: Any = None) -> LPV:
    """The missile's LPV controller: ``y_lpv = [a_z/a_s, q]``, ``r_lpv = [a_z_cmd/a_s]``, scheduled on (|alpha|, M, h)."""
    return LPV(order, 2, 1, 1, mask=mask,
               measure=lambda t, y: jnp.stack([y[plant.Y_AZ] / A_S, y[plant.Y_Q]]),
               command=lambda t, r: r[:1] / A_S,
               schedule=lambda t, xc, y, r: jnp.stack([y[plant.Y_ABS_ALPHA], y[plant.Y_MACH], y[plant.Y_H]]))


def reference_with_model(t: Array, r: Array) -> Array:
    """``r(t) = [a_z_cmd, a_z_ref(t)]`` with the missile's first-order reference model in closed form."""
    return jnp.stack([r[0], autopilot.reference_model_az(t, r[0])]).astype(r.dtype)


def running_cost(t: Array, x: Array, xc: Array, y: Array, u: Array, r: Array) -> Array:
    """The missile's ``L`` (:func:`ctpg.systems.missile.tracking_cost`) with ``a_z_ref = r[1]``."""
    return autopilot.tracking_cost(y[plant.Y_AZ], r[1], r[0], u[0], x[plant.X_DELTA_DOT])


def warm_start_pi(order: int, KA: float, KI: float, KR: float, coupling: float = 0.0) -> np.ndarray:
    """``Pi_0`` (``(order + 1) x (order + 3)``): the three-loop autopilot with constant gains (module docstring),
    the further states coupled by ``coupling`` (0: decoupled, a saddle the gradient never leaves)."""
    s = math.sqrt(A_S * KI * KA)
    P = np.zeros((order + 1, order + 3))
    P[0, order + 0] = -A_S * KI * KA / s  # a_z / a_s
    P[0, order + 1] = KI / s  # q
    P[0, order + 2] = A_S * KI * KA / s  # a_z_cmd / a_s
    for i in range(1, order):  # weakly coupled further states: x_i' = -x_i + c (a_z_cmd - a_z)/a_s, delta_c += c x_i
        P[i, i] = -1.0
        P[i, order + 0], P[i, order + 2], P[order, i] = -coupling, coupling, coupling
    P[order, 0] = s
    P[order, order + 1] = KR
    return P


def make_policy(structure: LPV, pi0: np.ndarray, bound: float, widths: Sequence[int], activations: Sequence[str],
                seed: int, input_scale: Sequence[float]) -> tuple[eqx.Module, np.ndarray, np.ndarray]:
    """``Normalised(Bounded(MLP))`` starting exactly at ``pi0`` (zero last-layer weights); also its bounds."""
    k0 = pi0.ravel()[np.asarray(structure.free)]
    ub = np.maximum(4 * np.abs(k0), bound)
    lo = -ub
    net = MLP(widths, activations, seed=seed)
    z0 = np.log((k0 - lo) / (ub - k0))
    net = eqx.tree_at(lambda n: (n.weights[-1], n.biases[-1]), net,
                      (jnp.zeros_like(net.weights[-1]), jnp.asarray(z0, net.biases[-1].dtype)))
    return Normalised(Bounded(net, lo, ub), input_scale), lo, ub


def l1_points() -> np.ndarray:
    """The 27 scheduling points of the sparsity term (:data:`L1_GRID`)."""
    return np.array(list(itertools.product(*L1_GRID.values())))


@dataclasses.dataclass(frozen=True)
class LPVSection:
    """``[problem.lpv]``: controller order, warm start, gain bounds and the sparsity term."""

    order: int = 2
    warm_start: list[float] = dataclasses.field(default_factory=lambda: list(WARM_START))
    bound: float = 2.0  # each entry bounded by +-max(4 |warm start|, bound)
    coupling: float = 0.1  # warm start of the further states: x_i' = -x_i + c e/a_s, delta_c += c x_i
    l1_weight: float = 0.0  # weight of the L1 output regulariser (0: none)
    mask: list[list[int]] = dataclasses.field(default_factory=list)  # optional zero pattern, shape of Pi


def make_problem(seed: int, pc: Any, sc: Any, cc: Any, lc: LPVSection) -> Problem:
    """The LPV missile problem from the config sections (:func:`ctpg.systems.missile.from_config`
    with ``structure = "lpv"``)."""
    from ctpg.model.checks import ConfigError

    if pc.kind != settings.POLICY_KINDS[0]:
        raise ConfigError(f"problem.policy.kind: the LPV autopilot's gains come from the network ({settings.POLICY_KINDS[0]!r}), "
                          f"got {pc.kind!r}")
    if lc.order < 1:
        raise ConfigError(f"problem.lpv.order: must be >= 1, got {lc.order}")
    if len(lc.warm_start) != 3:
        raise ConfigError(f"problem.lpv.warm_start: needs (K_A, K_I, K_R), got {lc.warm_start}")
    structure = lpv_structure(lc.order, lc.mask or None)
    if pc.widths[0] != 3 or pc.widths[-1] != structure.n_gains:
        raise ConfigError(f"problem.policy.widths: the LPV policy maps 3 inputs to {structure.n_gains} gains, got {pc.widths}")
    pi0 = warm_start_pi(lc.order, *lc.warm_start, coupling=lc.coupling)
    policy, lo, ub = make_policy(structure, pi0, lc.bound, pc.widths, pc.activations, seed, pc.input_scale)
    l2 = L2Regulariser(cc.regulariser) if cc.regulariser else None
    reg = l2 if not lc.l1_weight else L1OutputRegulariser(policy, l1_points(), lc.l1_weight, scale=ub - lo, plus=l2)
    names = dataclasses.replace(settings.NAMES, xc=tuple(f"x_c{i}" for i in range(lc.order)), r=("a_z_cmd", "a_z_ref"),
                                K=structure.gain_names(), units={**settings.NAMES.units, **{k: "-" for k in structure.gain_names()}})
    return Problem(
        plant=plant.MissilePlant(), structure=structure, policy=policy, cost=Cost(running_cost, None, reg),
        scenarios=settings.robust_scenarios(settings.scenario_grid(sc.h0, sc.V0, sc.az_cmd, sc.plant_params), sc), t_span=settings.T_SPAN,
        solver=SolverSettings(save_dt=0.01, max_steps=settings.MAX_STEPS), reference=reference_with_model, valid=plant.valid_region(),
        failure_cost=cc.failure_cost, failure_gradient=cc.failure_gradient, names=names)


def gain_table(problem: Problem, p: Any, points: np.ndarray | None = None) -> list[tuple[str, float, float, float]]:
    """``(name, mean |Pi_ij|, max |Pi_ij|, bound)`` per LPV entry over the scheduling ``points``
    (default :func:`l1_points`): which loops the controller uses."""
    pol = problem.policy_at(jnp.asarray(p))
    pts = l1_points() if points is None else np.asarray(points)
    K = np.asarray(jax.vmap(pol)(jnp.asarray(pts, problem.p0.dtype)))
    ub = np.asarray(pol.inner.upper)
    return [(n, float(np.mean(np.abs(K[:, i]))), float(np.max(np.abs(K[:, i]))), float(ub[i]))
            for i, n in enumerate(problem.structure.gain_names())]


def lpv_kwargs(lpv: Mapping[str, Any] | None) -> LPVSection:
    from ctpg.model.checks import section_from_dict

    return section_from_dict(LPVSection, lpv, "problem.lpv")
