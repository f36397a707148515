"""Parameter regularisers: the term ``R(p)`` of the cost (paper, eq. (8)).

A regulariser is any function of the flat parameter vector ``p`` that returns a scalar; it is
passed as ``Cost(..., regulariser=...)`` (:class:`ctpg.model.problem.Cost`). Its gradient is
taken by JAX directly, not through the costate, so it is the same for every gradient method.
Two are provided:

- :class:`L2Regulariser`: ``R(p) = w ||p||_2^2``, the paper's weight decay (Table 2: ``w = 1e-4``);
- :class:`L1OutputRegulariser`: a smoothed L1 penalty on the policy's *outputs* ``K`` at fixed
  scheduling points, to find a sparse loop structure of an LPV controller (Section 3, after
  eq. (9)); it takes another regulariser as ``plus``.

Both also stay importable from their former modules, :mod:`ctpg.model.problem` and
:mod:`ctpg.model.structures`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ctpg.errors import StructureError
from ctpg.model.checks import require
from ctpg.model.policies import from_flat

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class L2Regulariser:
    """``R(p) = weight * ||p||_2^2`` (paper, Table 2: weight 1e-4)."""

    weight: float

    def __call__(self, p: Array) -> Array:
        return self.weight * jnp.sum(p**2)


@dataclasses.dataclass(frozen=True, eq=False)
class L1OutputRegulariser:
    """Sparsity-promoting regulariser on the policy's *outputs* (paper, Section 3, after eq. (9)).

    .. math::  R(p) = w \\frac{1}{M}\\sum_{m=1}^{M} \\sum_i
               \\frac{\\sqrt{K_i(v_m; p)^2 + \\epsilon^2} - \\epsilon}{s_i} \\;(+\\; R_0(p))

    ``K(v_m; p)`` is the policy at the fixed scheduling points ``points`` (``(M, n_inputs)``,
    e.g. a grid over the flight envelope, or the scenarios' initial scheduling values),
    ``s_i`` per-gain scales (default 1) and ``epsilon`` a small smoothing of ``|K|`` (so that
    BFGS sees a differentiable cost; the penalty is ``|K_i| - epsilon`` for ``|K_i| >> epsilon``).
    ``plus`` adds another regulariser on ``p`` (e.g. :class:`L2Regulariser`).
    Plug it in as ``Cost(..., regulariser=L1OutputRegulariser(policy, points, weight))``.

    Why fixed points and not the trajectories: ``R(p)`` is a function of ``p`` alone, so its
    gradient is exact (JAX) and the same for every gradient method, it leaves the closed-loop
    ODE and its costate untouched, and it costs ``M`` policy evaluations. A penalty along the
    trajectories would need ``K`` in the running cost (it is not an argument of ``L``) and
    would reward a controller for steering the state to where the gains are small, which
    is not the loop-structure question. Choose points that cover where the loop operates;
    a gain the penalty keeps far from 0 over all of them is a loop the task needs.

    ``policy`` is the template whose flat parameter layout ``p`` follows
    (:func:`ctpg.model.policies.from_flat`); it must be the problem's policy.
    """

    policy: Any
    points: Any
    weight: float
    scale: Any = None
    epsilon: float = 1e-4
    plus: Callable[[Array], Array] | None = None

    def __post_init__(self) -> None:
        pts = np.atleast_2d(np.asarray(self.points, float))
        require(pts.ndim == 2 and pts.shape[0] >= 1 and np.all(np.isfinite(pts)), StructureError,
                "L1OutputRegulariser", "points", "must be a finite (M, n_inputs) array with M >= 1", np.shape(self.points))
        object.__setattr__(self, "points", pts)
        owner = "L1OutputRegulariser"
        require(np.isfinite(self.weight) and self.weight >= 0, StructureError, owner, "weight", "must be >= 0", self.weight)
        require(np.isfinite(self.epsilon) and self.epsilon > 0, StructureError, owner, "epsilon", "must be > 0", self.epsilon)
        if self.scale is not None:
            sc = np.asarray(self.scale, float)
            require(sc.ndim == 1 and np.all(sc > 0), StructureError, "L1OutputRegulariser", "scale", "must be positive, one per gain",
                    self.scale)
            object.__setattr__(self, "scale", sc)

    def gains(self, p: Array) -> Array:
        """``K(v_m; p)`` at every point: ``(M, n_gains)``."""
        pol = from_flat(self.policy, p)
        return jax.vmap(pol)(jnp.asarray(self.points, p.dtype))

    def __call__(self, p: Array) -> Array:
        K = self.gains(p)
        eps = jnp.asarray(self.epsilon, p.dtype)
        a = jnp.sqrt(K**2 + eps**2) - eps
        if self.scale is not None:
            a = a / jnp.asarray(self.scale, p.dtype)
        R = self.weight * jnp.mean(jnp.sum(a, axis=1))
        return R if self.plus is None else R + self.plus(p)
