"""Wing rock's operating points for ``ctpg analyse``: frozen-estimate equilibria of the adaptive roll loop
(see :func:`operating_points`). python-control and the Newton solver load only when an analysis runs."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ctpg.model.points import AnalysisError
from ctpg.model.problem import Problem
from ctpg.solve.compiled import compiled
from ctpg.systems.wing_rock.plant import N_THETA

Array = jax.Array

#: Default operating-point grid, 5 x 3 x 3 = 45 points: roll angles (deg), scale of all of ``W``, frozen time ``t / T``.
DEFAULT_GRID = {"phi_ref_deg": (-30.0, -15.0, 0.0, 15.0, 30.0), "scale": (0.5, 1.0, 1.5), "t_over_T": (0.25, 0.5, 0.75)}
HOLD = tuple(f"theta_hat_{i}" for i in range(N_THETA))
TRIM_RTOL, TRIM_ATOL, TRIM_MAX_STEPS = 1e-10, 1e-10, 32


class WingRockTrimError(AnalysisError):
    """A bad operating-point grid (an empty or non-increasing axis, an unknown axis name, a scale <= 0)."""


def trim(problem: Problem, p: Array, phi_ref: Array, scale: Array, t: Array, W0: Array | None = None) -> tuple[Array, ...]:
    """Frozen-estimate equilibria at roll angles ``phi_ref`` (rad), plant parameters ``W = scale W_0`` and frozen
    times ``t`` (arrays of one shape); see :func:`operating_points`. ``W_0``: default :data:`W_NOMINAL`.

    Returns ``(s, r, W, residual, converged)`` per point: closed-loop states ``[x; x_c]``, scenario references
    ``r`` (the amplitude with ``r(t) = phi_ref``), plant parameters, the max abs residual of the solved equations,
    Newton's success flag.
    """
    from ctpg.signoff.operating_points import newton  # python-control only when an analysis runs

    dtype = problem.p0.dtype
    p = jnp.asarray(p, dtype)
    W0 = jnp.asarray(problem.parameters.nominal if W0 is None else W0, dtype)
    L = problem.plant.L_delta
    n_x, n_c = problem.n_x, problem.structure.n_xc

    def one(p: Array, phi_ref: Array, scale: Array, t: Array) -> tuple[Array, ...]:
        W = scale * W0

        def state(z: Array) -> tuple[Array, Array]:  # z = [x; z_ref; w; r]: every state but theta_hat, and the amplitude
            return jnp.concatenate([z[:n_x], W / L, z[n_x : n_x + n_c - N_THETA]]), z[-1:]

        def residual(z: Array, args: object) -> Array:
            s, r = state(z)
            ds, _ = problem.closed_loop(t, s, p, r, W)
            return jnp.concatenate([ds[:n_x], ds[n_x + N_THETA :], (s[0] - phi_ref)[None]])

        z0 = jnp.zeros(n_x + n_c - N_THETA + 1, dtype).at[0].set(phi_ref).at[-1].set(phi_ref)
        z, res, ok, _ = newton(residual, z0, TRIM_RTOL, TRIM_ATOL, TRIM_MAX_STEPS)
        s, r = state(z)
        return s, r, W, res, ok

    args = [jnp.asarray(a, dtype).reshape(-1) for a in (phi_ref, scale, t)]
    fn = compiled(problem, ("trim", np.asarray(W0).tobytes()), lambda: jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0))))
    return fn(p, *args)


def operating_points(problem: Problem, p: Array, grid: Mapping[str, Sequence[float]] | None = None):
    """Operating points of the adaptive roll loop over ``phi_ref_deg`` (outer) x ``scale`` x ``t_over_T`` (inner).

    At frozen time ``t`` (the policy schedules on ``t / T``; the sensor noise is the one at ``t``) and plant
    parameters ``W = scale W_0`` (:data:`W_NOMINAL`; where all the problem's scenarios share one ``W``, the problem
    folds it in as a constant: then that ``W`` and scale 1 only), the estimate is frozen at its ideal steady value
    ``theta_hat = W / L_delta`` (the matched truth: with it ``u`` cancels ``Phi^T W`` and the composite and direct
    updates vanish without noise), and the other states ``(x, x_ref, w)`` and the command amplitude ``a`` (so that
    ``r(t) = phi_ref``) solve ``x' = 0``, ``x_ref' = 0``, ``w' = 0`` and ``phi = phi_ref`` by Newton's method
    (``optimistix.Newton``): ``x = x_ref = (phi_ref, 0)``, filters at their inputs. The estimate's own rate is not
    part of the trim (with noise it is not zero): the linearisation holds ``theta_hat`` (a *frozen-estimate*
    linearisation: the adaptation is slow against the roll loop it corrects), and breaks the loop at the
    aileron ``delta``. A grid axis may be replaced by ``grid``; raises :class:`WingRockTrimError` for a bad one.
    """
    from ctpg.signoff.operating_points import OperatingPoints, check_axes

    given = check_axes(grid, tuple(DEFAULT_GRID), WingRockTrimError, "operating-point grid")
    axes = {k: given.get(k, np.asarray(v, float)) for k, v in DEFAULT_GRID.items()}
    theta = np.asarray(problem.theta, float)
    uniform = bool(np.all(theta == theta[0]))
    if uniform:  # every scenario has one W: the problem folds it in as a constant, so only that W can be analysed
        if "scale" in given and not np.all(given["scale"] == 1.0):
            raise WingRockTrimError(f"operating-point grid.scale: the problem's scenarios share one W (it is folded in as a "
                                    f"constant), so only scale 1 can be analysed, got {given['scale'].tolist()}")
        axes["scale"] = np.array([1.0])
    if not np.all(axes["scale"] > 0):
        raise WingRockTrimError(f"operating-point grid.scale: must be > 0, got {axes['scale'].tolist()}")
    P, S, Tau = (g.ravel() for g in np.meshgrid(axes["phi_ref_deg"], axes["scale"], axes["t_over_T"], indexing="ij"))
    t0, t1 = (float(v) for v in problem.t_span)
    t = t0 + Tau * (t1 - t0)
    s, r, W, res, ok = trim(problem, p, np.radians(P), S, t, theta[0] if uniform else None)
    return OperatingPoints(
        t=t, s=np.asarray(s, float), r=np.asarray(r, float), theta=np.asarray(W, float),
        coords={"phi_ref_deg": P, "scale": S, "t_over_T": Tau}, axes=axes, residual=np.asarray(res, float),
        converged=np.asarray(ok, bool), hold=HOLD, channel=0, map_axes=("phi_ref_deg", "scale", "t_over_T"),
        units={"phi_ref_deg": "deg", "scale": "-", "t_over_T": "-"},
        note=("Frozen-estimate equilibria over (phi_ref, scale of W, t/T): theta_hat = W / L_delta (the matched truth), "
              "x = x_ref = (phi_ref, 0), filters at rest, command amplitude with r(t) = phi_ref; Newton's method (optimistix) "
              "at frozen t (sensor noise at t included). Linearised with theta_hat held; loop broken at the aileron delta."),
    )
