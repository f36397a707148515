"""The requirements' measures in JAX, differentiable in the policy parameters ``p``.

At every point of a requirement (:mod:`ctpg.model.requirements`) the plant and controller are
linearised with the gains frozen (the Jacobians of :mod:`ctpg.solve.linearise`, held states
removed) and closed (the controller's plus-sign convention ``u = C(s) y``)::

    A_cl = [[A + B D_c C, B C_c], [B_c C, A_c]]

whose eigenvalues are the frozen closed-loop poles. The loop broken at plant input ``k`` with the
other loops closed, ``L_k``, has the sensitivity ``S_k = 1 / (1 + L_k)``, which is the closed-loop
transfer from a disturbance added at input ``k`` to that input::

    S_k(s) = e_k^T [D_c C, C_c] (s I - A_cl)^{-1} [B e_k; 0] + 1

The disk margin of skew ``sigma`` is ``alpha = 1 / max_w |S_k(jw) + (sigma - 1) / 2|`` (Seiler et al.
2020; ``control.disk_margins``). The peak is found on a logarithmic frequency grid and refined by a
golden-section search in ``log w`` around the grid's best point; its gradient is that of
``|F(jw*)|`` at the refined peak frequency ``w*`` (held constant: the envelope theorem, as the peak
is a maximum over ``w``). Eigenvalue derivatives come from ``jax.numpy.linalg.eigvals``.

Constraint values (``<= 0`` holds), per point: :class:`ctpg.model.requirements.Margins`:
``max Re(poles) + stability_margin`` and ``alpha_required - alpha``;
:class:`ctpg.model.requirements.Poles`: ``max Re - max_real``, ``min_damping - min zeta``,
``max |lambda| - max_frequency`` (those given).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ctpg.model.requirements import AbstractRequirement, Margins, Poles
from ctpg.solve.compiled import compiled
from ctpg.solve.linearise import _jacobians, _kept

#: The frequency grid of the peak search (rad/s), and the golden-section steps that refine it.
OMEGA = np.logspace(-3, 5, 321)
REFINE_STEPS = 40


def closed_loop(problem: Any, policy: Any, t: Any, s: Any, r: Any, theta: Any, kx: np.ndarray, kc: np.ndarray,
                channel: int) -> tuple[Any, Any, Any]:
    """``(A_cl, b, c)`` of the frozen closed loop at one point and the sensitivity at ``channel`` (module docstring)."""
    m = _jacobians(problem, policy, False, t, s, r, theta)
    A, B, C = m["A"][jnp.ix_(kx, kx)], m["B"][kx], m["C"][:, kx]
    Ac, Bc, Cc, Dc = m["Ac"][jnp.ix_(kc, kc)], m["Bc"][kc], m["Cc"][:, kc], m["Dc"]
    top = jnp.concatenate([A + B @ Dc @ C, B @ Cc], axis=1)
    bottom = jnp.concatenate([Bc @ C, Ac], axis=1)
    Acl = jnp.concatenate([top, bottom], axis=0)
    b = jnp.concatenate([B[:, channel], jnp.zeros((len(kc),), B.dtype)])
    c = jnp.concatenate([(Dc @ C)[channel], Cc[channel]])
    return Acl, b, c


def _response(Acl: Any, b: Any, c: Any, offset: float, w: Any) -> Any:
    """``|c^T (jw I - A_cl)^{-1} b + 1 + offset|`` at one frequency."""
    n = Acl.shape[0]
    if n == 0:
        return jnp.abs(1.0 + offset) * jnp.ones_like(w)
    M = 1j * w * jnp.eye(n) - Acl
    return jnp.abs(c @ jnp.linalg.solve(M, b.astype(M.dtype)) + 1.0 + offset)


def peak(Acl: Any, b: Any, c: Any, offset: float) -> tuple[Any, Any]:
    """``(max_w |S(jw) + offset|, w*)``: the grid's best point refined by golden-section search in ``log w``."""
    grid = jnp.asarray(OMEGA, Acl.dtype)
    vals = jax.vmap(lambda w: _response(Acl, b, c, offset, w))(jax.lax.stop_gradient(grid))
    vals = jax.lax.stop_gradient(vals)
    i = jnp.argmax(vals)
    lw = jnp.log(grid)
    lo, hi = lw[jnp.maximum(i - 1, 0)], lw[jnp.minimum(i + 1, len(OMEGA) - 1)]
    f = lambda x: jax.lax.stop_gradient(_response(Acl, b, c, offset, jnp.exp(x)))
    g = (np.sqrt(5.0) - 1.0) / 2.0

    def step(_: int, ab: tuple[Any, Any]) -> tuple[Any, Any]:
        a, z = ab
        x1, x2 = z - g * (z - a), a + g * (z - a)
        return jax.lax.cond(f(x1) >= f(x2), lambda: (a, x2), lambda: (x1, z))

    a, z = jax.lax.fori_loop(0, REFINE_STEPS, step, (lo, hi))
    w_ref = jnp.exp(0.5 * (a + z))
    w_star = jax.lax.stop_gradient(jnp.where(_response(Acl, b, c, offset, w_ref) >= vals[i], w_ref, grid[i]))
    return _response(Acl, b, c, offset, w_star), w_star


def _point_values(req: AbstractRequirement, problem: Any, policy: Any, kx: np.ndarray, kc: np.ndarray,
                  t: Any, s: Any, r: Any, theta: Any, bounds: dict[str, Any]) -> dict[str, Any]:
    channel = getattr(req, "channel", 0)
    Acl, b, c = closed_loop(problem, policy, t, s, r, theta, kx, kc, channel)
    lam = jnp.linalg.eigvals(Acl) if Acl.shape[0] else jnp.zeros((1,), jnp.complex128)
    abscissa = jnp.max(jnp.real(lam))
    out: dict[str, Any] = {"abscissa": abscissa}
    if isinstance(req, Margins):
        height, w_star = peak(Acl, b, c, (float(req.skew) - 1.0) / 2.0)
        alpha = 1.0 / height
        out.update(alpha=alpha, w_peak=w_star,
                   c=jnp.stack([abscissa + float(req.stability_margin), bounds["alpha_required"] - alpha]))
    else:
        mag = jnp.abs(lam)
        zeta = -jnp.real(lam) / jnp.maximum(mag, 1e-12)
        cons = {"max_real": lambda: abscissa - bounds["max_real"],
                "min_damping": lambda: bounds["min_damping"] - jnp.min(zeta),
                "max_frequency": lambda: jnp.max(mag) - bounds["max_frequency"]}
        out.update(min_damping=jnp.min(zeta), max_frequency=jnp.max(mag),
                   c=jnp.stack([cons[k]() for k in req.constraint_names()]))
    return out


def _bounds(req: AbstractRequirement) -> dict[str, np.ndarray]:
    if isinstance(req, Margins):
        return {"alpha_required": np.asarray(req.alpha_required, float)}  # type: ignore[attr-defined]
    assert isinstance(req, Poles)
    return dict(req.bounds)  # type: ignore[attr-defined]


@dataclasses.dataclass(frozen=True)
class RequirementValues:
    """One requirement at parameters ``p``: ``c`` (N, n_c) its constraint values (``<= 0`` holds),
    ``jac`` (N, n_c, n_p) their derivatives in ``p``, and its measures per point (``alpha`` the disk
    margin, ``abscissa`` the poles' largest real part, ...)."""

    name: str
    c: np.ndarray
    jac: np.ndarray
    measures: dict[str, np.ndarray]

    @property
    def worst(self) -> float:
        """The largest constraint value over the points (> 0: violated)."""
        return float(np.max(self.c))

    @property
    def violations(self) -> int:
        """How many points violate it (any of its constraints > 0)."""
        return int(np.sum(np.any(self.c > 0, axis=1)))


def _compiled_requirement(problem: Any, index: int) -> Any:
    req = problem.requirements[index]
    pts = req.at.with_theta(problem.parameters.nominal)
    kx, kc = _kept(problem, pts.hold)
    dtype = problem.p0.dtype
    data = tuple(jnp.asarray(a, dtype) for a in (pts.t, pts.s, pts.r, pts.theta))
    bounds = {k: jnp.asarray(v, dtype) for k, v in _bounds(req).items()}

    def values(p: Any) -> dict[str, Any]:
        policy = problem.policy_at(p)
        per = lambda t, s, r, th, bd: _point_values(req, problem, policy, kx, kc, t, s, r, th, bd)
        return jax.vmap(per)(*data, bounds)

    def with_jac(p: Any) -> tuple[dict[str, Any], Any]:
        out = values(p)
        jac = jax.jacrev(lambda q: values(q)["c"])(p)
        return out, jac

    return jax.jit(with_jac)


def evaluate_requirements(problem: Any, p: Any) -> list[RequirementValues]:
    """Every requirement of ``problem`` at parameters ``p``, with the derivatives (one compiled
    function per requirement, cached on the problem)."""
    out = []
    for i, name in enumerate(problem.requirement_names):
        fn = compiled(problem, ("requirement", i), lambda i=i: _compiled_requirement(problem, i))
        vals, jac = fn(jnp.asarray(p, problem.p0.dtype))
        vals = {k: np.asarray(v, float) for k, v in vals.items()}
        c = vals.pop("c")
        out.append(RequirementValues(name, c, np.asarray(jac, float), vals))
    return out
