"""Controller structures: where the policy's outputs ``K`` enter the loop (paper, Section 3).

The three parametrisations of the paper are all structures:

- :class:`OpenLoop`: ``u = pi(t; p)`` (policy input is time);
- :class:`StaticFeedback`: ``u = pi(y; p)`` (closed-loop form; ``y = x`` for state feedback);
- a fixed structure with tunable elements ``u = C(K, x)``, ``K = pi(t, x; p)``:
  :class:`PID` here, the three-loop autopilot in :mod:`ctpg.systems.missile`, or
  :class:`FunctionStructure` from plain functions.

Every structure provides ``n_xc``, ``n_gains``, ``xc0(r)``,
``policy_inputs(t, xc, y, r)``, ``dynamics(t, xc, y, r, K)`` (``f_c``) and
``control(t, xc, y, r, K)`` (``g``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp

Array = jax.Array


class _Stateless:
    """Structures without controller states."""

    n_xc: int = 0

    def xc0(self, r: Array) -> Array:
        return jnp.zeros((0,), r.dtype)

    def dynamics(self, t: Array, xc: Array, y: Array, r: Array, K: Array) -> Array:
        return jnp.zeros((0,), y.dtype)

    def control(self, t: Array, xc: Array, y: Array, r: Array, K: Array) -> Array:
        return K


@dataclasses.dataclass(frozen=True)
class OpenLoop(_Stateless):
    """Open-loop control ``u(t) = pi(t; p)``."""

    n_gains: int

    def policy_inputs(self, t: Array, xc: Array, y: Array, r: Array) -> Array:
        return jnp.reshape(jnp.asarray(t, y.dtype), (1,))


@dataclasses.dataclass(frozen=True)
class StaticFeedback(_Stateless):
    """Closed-loop control ``u = pi(y; p)``; with ``y = x`` this is state feedback."""

    n_gains: int

    def policy_inputs(self, t: Array, xc: Array, y: Array, r: Array) -> Array:
        return y


@dataclasses.dataclass(frozen=True)
class PID:
    """PID on output ``y[index]`` tracking ``r[0]`` with gains ``K = (K_P, K_I, K_D)``.

    ``x_c' = e``, ``u = K_P e + K_I x_c - K_D y[rate_index]`` with ``e = r_0 - y[index]``
    (derivative on the measured rate, no derivative kick). The gains are scheduled
    by the policy on ``schedule(t, y, r)`` (default: ``e`` and ``y``; a kink such as
    ``|e|`` in the schedule is allowed but limits how closely continuous and
    discrete gradients agree).
    """

    index: int = 0
    rate_index: int = 1
    schedule: Callable[[Array, Array, Array], Array] | None = None
    n_xc: int = 1
    n_gains: int = 3

    def xc0(self, r: Array) -> Array:
        return jnp.zeros((1,), r.dtype)

    def _error(self, y: Array, r: Array) -> Array:
        return r[0] - y[self.index]

    def policy_inputs(self, t: Array, xc: Array, y: Array, r: Array) -> Array:
        if self.schedule is not None:
            return self.schedule(t, y, r)
        return jnp.concatenate([self._error(y, r)[None], y])

    def dynamics(self, t: Array, xc: Array, y: Array, r: Array, K: Array) -> Array:
        return self._error(y, r)[None]

    def control(self, t: Array, xc: Array, y: Array, r: Array, K: Array) -> Array:
        e = self._error(y, r)
        return (K[0] * e + K[1] * xc[0] - K[2] * y[self.rate_index])[None]


@dataclasses.dataclass(frozen=True)
class FunctionStructure:
    """A structure from plain functions (see the module docstring for signatures)."""

    n_xc: int
    n_gains: int
    policy_inputs_fn: Callable[[Array, Array, Array, Array], Array]
    dynamics_fn: Callable[[Array, Array, Array, Array, Array], Array]
    control_fn: Callable[[Array, Array, Array, Array, Array], Array]
    xc0_fn: Callable[[Array], Array] | None = None

    def xc0(self, r: Array) -> Array:
        return jnp.zeros((self.n_xc,), r.dtype) if self.xc0_fn is None else self.xc0_fn(r)

    def policy_inputs(self, t: Array, xc: Array, y: Array, r: Array) -> Array:
        return self.policy_inputs_fn(t, xc, y, r)

    def dynamics(self, t: Array, xc: Array, y: Array, r: Array, K: Array) -> Array:
        return self.dynamics_fn(t, xc, y, r, K)

    def control(self, t: Array, xc: Array, y: Array, r: Array, K: Array) -> Array:
        return self.control_fn(t, xc, y, r, K)
