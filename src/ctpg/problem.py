"""The structured policy optimisation problem (paper, eq. Prob_StructOC).

A :class:`Problem` bundles everything Algorithm 2 needs:

.. math::

    \\min_p J(p) = \\mathbb{E}_{x_0, r}\\Big[\\phi(x(t_f)) + \\int_{t_0}^{t_f}
        L(t, x, x_c, y, u, r)\\,dt\\Big] + R(p)

subject to the plant ``x' = f(t, x, u)``, ``y = h(t, x)``, the controller
``x_c' = f_c(t, x_c, y, r, K)``, ``u = g(t, x_c, y, r, K)`` and the policy
``K = pi(inputs; p)`` whose inputs the controller structure chooses.

The closed loop is integrated as one ODE in ``s = [x; x_c]`` (plus the running
cost integral, see :mod:`ctpg.gradients`); :meth:`Problem.closed_loop` is its
right-hand side ``F(t, s, p, r)`` together with ``L``.

Shapes are checked once, when the problem is built, with ``jax.eval_shape``:
a wrong state size, a policy whose output does not match the structure, an
empty scenario set all raise :class:`ProblemError` naming the offending piece.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from ctpg.scenarios import Scenarios

Array = jax.Array


class ProblemError(ValueError):
    """A problem definition is inconsistent; the message names the piece."""


@runtime_checkable
class Plant(Protocol):
    """Plant dynamics ``x' = f(t, x, u)`` and output ``y = h(t, x)``."""

    n_x: int
    n_u: int

    def dynamics(self, t: Array, x: Array, u: Array) -> Array: ...

    def output(self, t: Array, x: Array) -> Array: ...


@runtime_checkable
class Structure(Protocol):
    """A controller structure with tunable elements ``K`` (paper, Section 3).

    ``n_xc`` controller states with initial value ``xc0(r)``; the structure picks
    the policy's inputs, and uses ``K`` in its dynamics ``f_c`` and control law ``g``.
    """

    n_xc: int
    n_gains: int

    def xc0(self, r: Array) -> Array: ...

    def policy_inputs(self, t: Array, xc: Array, y: Array, r: Array) -> Array: ...

    def dynamics(self, t: Array, xc: Array, y: Array, r: Array, K: Array) -> Array: ...

    def control(self, t: Array, xc: Array, y: Array, r: Array, K: Array) -> Array: ...


@dataclasses.dataclass(frozen=True)
class FunctionPlant:
    """A plant from two plain functions; handy for small problems and tests."""

    dynamics_fn: Callable[[Array, Array, Array], Array]
    output_fn: Callable[[Array, Array], Array]
    n_x: int
    n_u: int

    def dynamics(self, t: Array, x: Array, u: Array) -> Array:
        return self.dynamics_fn(t, x, u)

    def output(self, t: Array, x: Array) -> Array:
        return self.output_fn(t, x)


@dataclasses.dataclass(frozen=True)
class Cost:
    """Bolza cost ``phi(x(t_f)) + int L dt`` plus a parameter regulariser ``R(p)``.

    ``running(t, x, xc, y, u, r)``, ``terminal(x, xc, r)`` and ``regulariser(p)``
    (on the flat parameter vector) each return a scalar. ``terminal`` and
    ``regulariser`` may be ``None`` (zero).
    """

    running: Callable[..., Array]
    terminal: Callable[[Array, Array, Array], Array] | None = None
    regulariser: Callable[[Array], Array] | None = None

    def phi(self, x: Array, xc: Array, r: Array) -> Array:
        if self.terminal is None:
            return jnp.zeros((), x.dtype)
        return jnp.asarray(self.terminal(x, xc, r), x.dtype)

    def R(self, p: Array) -> Array:
        if self.regulariser is None:
            return jnp.zeros((), p.dtype)
        return jnp.asarray(self.regulariser(p), p.dtype)


@dataclasses.dataclass(frozen=True)
class L2Regulariser:
    """``R(p) = weight * ||p||_2^2`` (paper, Table 2: weight 1e-4)."""

    weight: float

    def __call__(self, p: Array) -> Array:
        return self.weight * jnp.sum(p**2)


@dataclasses.dataclass(frozen=True)
class StateBounds:
    """The region the problem declares valid: ``lower <= x <= upper`` elementwise.

    Use ``inf`` for unbounded components. A scenario whose plant state leaves the
    region (or becomes non-finite) is stopped by a terminating event.
    """

    lower: tuple[float, ...]
    upper: tuple[float, ...]

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.lower, float), np.asarray(self.upper, float)
        if lo.shape != hi.shape or lo.ndim != 1:
            raise ProblemError(
                f"StateBounds: lower {lo.shape} and upper {hi.shape} must be 1-D of equal length"
            )
        bad = np.nonzero(~(lo < hi))[0]
        if bad.size:
            raise ProblemError(
                f"StateBounds: lower >= upper at state index {bad.tolist()} "
                f"(lower={lo[bad].tolist()}, upper={hi[bad].tolist()})"
            )

    def contains(self, x: Array) -> Array:
        lo = jnp.asarray(self.lower, x.dtype)
        hi = jnp.asarray(self.upper, x.dtype)
        return jnp.all((x >= lo) & (x <= hi))


@dataclasses.dataclass(frozen=True)
class SolverSettings:
    """Forward solve settings (paper, Table 2). ``solver`` is a diffrax solver name.

    ``save_dt`` is the spacing of saved points for simulation output (not used by
    the gradient). ``max_steps`` bounds every adaptive solve.
    """

    solver: str = "Tsit5"
    rtol: float = 1e-3
    atol: float = 1e-6
    dt0: float | None = None
    max_steps: int = 4096
    save_dt: float = 1e-2

    def __post_init__(self) -> None:
        for name in ("rtol", "atol"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ProblemError(f"SolverSettings.{name} must be a positive number, got {v!r}")
        if self.dt0 is not None and not self.dt0 > 0:
            raise ProblemError(f"SolverSettings.dt0 must be positive, got {self.dt0!r}")
        if int(self.max_steps) < 1:
            raise ProblemError(f"SolverSettings.max_steps must be >= 1, got {self.max_steps!r}")
        if not self.save_dt > 0:
            raise ProblemError(f"SolverSettings.save_dt must be positive, got {self.save_dt!r}")


def constant_reference(t: Array, r: Array) -> Array:
    """Default reference signal: the scenario's reference vector, held constant."""
    del t
    return r


@dataclasses.dataclass(frozen=True, eq=False)
class Problem:
    """Structured controller optimisation problem (paper, eq. Prob_StructOC).

    Parameters
    ----------
    plant, structure:
        See :class:`Plant` and :class:`Structure`.
    policy:
        An equinox module ``K = policy(inputs)``; its array leaves are the tunable
        parameters ``p``. :attr:`p0` is their flat vector (layout: ``ravel_pytree``
        of the array leaves, in pytree order; see :func:`ctpg.policies.flat_layout`).
    cost:
        :class:`Cost`.
    scenarios:
        :class:`ctpg.scenarios.Scenarios`: initial plant states and references.
    t_span:
        ``(t_0, t_f)``.
    solver:
        :class:`SolverSettings`.
    reference:
        ``r(t) = reference(t, r_j)`` from the scenario's reference parameters
        ``r_j``; default: constant.
    valid:
        :class:`StateBounds` or ``None``: where the state must stay.
    failure_cost:
        the documented penalty a failed scenario contributes to the ensemble mean
        in place of its cost, with zero gradient.
    failure_gradient:
        ``"zero"`` (default): as above. ``"partial"``: a scenario stopped by the
        validity event contributes ``failure_cost + int_{t_0}^{t_e} L dt`` (the
        cost accumulated up to the cut-off time ``t_e``) and the gradient of that
        integral, so that an ensemble whose scenarios mostly diverge (e.g. an
        unbounded policy at initialisation) still gives the optimiser a direction.
        Solver and backward failures keep a zero gradient in both modes.
    """

    plant: Any
    structure: Any
    policy: eqx.Module
    cost: Cost
    scenarios: Scenarios
    t_span: tuple[float, float] = (0.0, 1.0)
    solver: SolverSettings = SolverSettings()
    reference: Callable[[Array, Array], Array] = constant_reference
    valid: StateBounds | None = None
    failure_cost: float = 1e3
    failure_gradient: str = "zero"

    def __post_init__(self) -> None:
        params, static = eqx.partition(self.policy, eqx.is_inexact_array)
        p0, unravel = ravel_pytree(params)
        object.__setattr__(self, "_static", static)
        object.__setattr__(self, "_unravel", unravel)
        object.__setattr__(self, "p0", p0)
        self._check()

    # ------------------------------------------------------------------ sizes
    @property
    def n_x(self) -> int:
        return int(self.plant.n_x)

    @property
    def n_xc(self) -> int:
        return int(self.structure.n_xc)

    @property
    def n_s(self) -> int:
        """Size of the closed-loop state ``s = [x; x_c]``."""
        return self.n_x + self.n_xc

    @property
    def n_params(self) -> int:
        return int(self.p0.size)

    # -------------------------------------------------------------- functions
    def policy_at(self, p: Array) -> eqx.Module:
        """The policy module with flat parameters ``p``."""
        return eqx.combine(self._unravel(p), self._static)

    def s0(self, x0: Array, r: Array) -> Array:
        """Closed-loop initial state ``[x_0; x_c0(r)]``."""
        xc0 = jnp.asarray(self.structure.xc0(r), x0.dtype).reshape(self.n_xc)
        return jnp.concatenate([x0, xc0])

    def signals(self, t: Array, s: Array, p: Array, r: Array, policy: Any = None) -> dict[str, Array]:
        """All closed-loop signals at ``(t, s)``: x, xc, y, r(t), K, u, ds, L."""
        x, xc = s[: self.n_x], s[self.n_x :]
        pol = self.policy_at(p) if policy is None else policy
        rt = self.reference(t, r)
        y = self.plant.output(t, x)
        K = pol(self.structure.policy_inputs(t, xc, y, rt))
        u = self.structure.control(t, xc, y, rt, K)
        dx = self.plant.dynamics(t, x, u)
        dxc = jnp.reshape(self.structure.dynamics(t, xc, y, rt, K), (self.n_xc,))
        L = self.cost.running(t, x, xc, y, u, rt)
        return dict(x=x, xc=xc, y=y, r=rt, K=K, u=u, ds=jnp.concatenate([dx, dxc.astype(dx.dtype)]), L=L)

    def closed_loop(self, t: Array, s: Array, p: Array, r: Array) -> tuple[Array, Array]:
        """``(F(t, s, p, r), L(t, s, p, r))``: closed-loop vector field and running cost."""
        sig = self.signals(t, s, p, r)
        return sig["ds"], jnp.asarray(sig["L"], s.dtype)

    def terminal(self, s: Array, r: Array) -> Array:
        """``phi`` at the closed-loop state ``s``."""
        return self.cost.phi(s[: self.n_x], s[self.n_x :], self.reference(jnp.asarray(self.t_span[1], s.dtype), r))

    def in_valid_region(self, s: Array) -> Array:
        """False once the state is non-finite or leaves :attr:`valid`."""
        ok = jnp.all(jnp.isfinite(s))
        if self.valid is not None:
            ok = ok & self.valid.contains(s[: self.n_x])
        return ok

    def with_(self, **changes: Any) -> "Problem":
        """A copy with some fields replaced (the policy template included)."""
        return dataclasses.replace(self, **changes)

    # ------------------------------------------------------------------ checks
    def _check(self) -> None:
        t0, t1 = (float(v) for v in self.t_span)
        if not (np.isfinite(t0) and np.isfinite(t1) and t1 > t0):
            raise ProblemError(f"t_span must be finite with t_f > t_0, got {self.t_span!r}")
        if not (np.isfinite(self.failure_cost)):
            raise ProblemError(f"failure_cost must be finite, got {self.failure_cost!r}")
        if self.failure_gradient not in ("zero", "partial"):
            raise ProblemError(f"failure_gradient must be 'zero' or 'partial', got {self.failure_gradient!r}")
        if not isinstance(self.scenarios, Scenarios):
            raise ProblemError("scenarios must be a ctpg.scenarios.Scenarios")
        if len(self.scenarios) == 0:
            raise ProblemError("scenarios: the scenario set is empty")
        for name in ("n_x", "n_u"):
            if not isinstance(getattr(self.plant, name, None), int):
                raise ProblemError(f"plant.{name} must be an int")
        for name in ("n_xc", "n_gains"):
            if not isinstance(getattr(self.structure, name, None), int):
                raise ProblemError(f"structure.{name} must be an int")
        if self.n_params == 0:
            raise ProblemError("policy: it has no tunable (inexact array) parameters")
        x0 = self.scenarios.x0
        if x0.shape[1] != self.n_x:
            raise ProblemError(
                f"scenarios.x0: initial states have size {x0.shape[1]}, plant.n_x is {self.n_x}"
            )
        if self.valid is not None and len(self.valid.lower) != self.n_x:
            raise ProblemError(
                f"valid: StateBounds has {len(self.valid.lower)} entries, plant.n_x is {self.n_x}"
            )
        dtype = self.p0.dtype
        t = jax.ShapeDtypeStruct((), dtype)
        xs = jax.ShapeDtypeStruct((self.n_x,), dtype)
        r = jax.ShapeDtypeStruct(self.scenarios.r.shape[1:], dtype)
        pol = self.policy_at(self.p0)

        def shape(what: str, fn: Callable[..., Any], *args: Any) -> tuple[int, ...]:
            try:
                return tuple(jax.eval_shape(fn, *args).shape)
            except Exception as exc:  # report which piece failed to trace
                raise ProblemError(f"{what}: evaluating it failed: {type(exc).__name__}: {exc}") from exc

        xc_shape = shape("structure.xc0", self.structure.xc0, r)
        if int(np.prod(xc_shape)) != self.n_xc:
            raise ProblemError(f"structure.xc0 returns shape {xc_shape}, structure.n_xc is {self.n_xc}")
        xc = jax.ShapeDtypeStruct((self.n_xc,), dtype)
        rt_shape = shape("reference", self.reference, t, r)
        rt = jax.ShapeDtypeStruct(rt_shape, dtype)
        y_shape = shape("plant.output", self.plant.output, t, xs)
        y = jax.ShapeDtypeStruct(y_shape, dtype)
        in_shape = shape("structure.policy_inputs", self.structure.policy_inputs, t, xc, y, rt)
        k_shape = shape(f"policy (inputs of shape {in_shape})", pol, jax.ShapeDtypeStruct(in_shape, dtype))
        if k_shape != (self.structure.n_gains,):
            raise ProblemError(
                f"policy: output shape {k_shape} does not match the structure's "
                f"n_gains = {self.structure.n_gains}"
            )
        K = jax.ShapeDtypeStruct(k_shape, dtype)
        u_shape = shape("structure.control", self.structure.control, t, xc, y, rt, K)
        if u_shape != (self.plant.n_u,):
            raise ProblemError(f"structure.control returns shape {u_shape}, plant.n_u is {self.plant.n_u}")
        u = jax.ShapeDtypeStruct(u_shape, dtype)
        dxc_shape = shape("structure.dynamics", self.structure.dynamics, t, xc, y, rt, K)
        if int(np.prod(dxc_shape)) != self.n_xc:
            raise ProblemError(f"structure.dynamics returns shape {dxc_shape}, structure.n_xc is {self.n_xc}")
        dx_shape = shape("plant.dynamics", self.plant.dynamics, t, xs, u)
        if dx_shape != (self.n_x,):
            raise ProblemError(f"plant.dynamics returns shape {dx_shape}, plant.n_x is {self.n_x}")
        l_shape = shape("cost.running", self.cost.running, t, xs, xc, y, u, rt)
        if int(np.prod(l_shape)) != 1:
            raise ProblemError(f"cost.running must return a scalar, got shape {l_shape}")
        phi_shape = shape("cost.terminal", self.cost.phi, xs, xc, rt)
        if phi_shape != ():
            raise ProblemError(f"cost.terminal must return a scalar, got shape {phi_shape}")
        reg_shape = shape("cost.regulariser", self.cost.R, self.p0)
        if reg_shape != ():
            raise ProblemError(f"cost.regulariser must return a scalar, got shape {reg_shape}")
