"""Forward pass of Algorithm 1: the ODE of ``z = [x; x_c; int L]`` (paper, eq. (2)).

.. math::

    \\dot z = f_z(t, z, p) = \\begin{bmatrix} F(t, s, p, r) \\\\ L(t, s, p, r) \\end{bmatrix},
    \\qquad z(t_0) = \\begin{bmatrix} x_0 \\\\ x_{c0} \\\\ 0 \\end{bmatrix},

solved with the problem's adaptive diffrax solver (Tsit5 by default; an implicit one, e.g.
Kvaerno5, for a stiff plant: :func:`prepared_solver`), optionally with dense output for the
interpolating and quadrature adjoints. The per-scenario cost is
``J_j = z(t_f)[-1] + phi(s(t_f))``.

A terminating event stops a scenario as soon as its state is non-finite or leaves
the problem's valid region, so a diverging scenario does not hold back the others
under ``vmap`` (they advance in lockstep). Step-size collapse is caught by a
``dtmin`` (``dt_min_reached``), and ``max_steps`` bounds every solve.
"""

from __future__ import annotations

from typing import Any

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy as jsp
import lineax as lx
import lineax.internal as lxi
import optimistix as optx

from ctpg.model.problem import Problem
from ctpg.solve.results import Status

Array = jax.Array

# Per-scenario status codes (ScenarioResult.status) as plain ints for use inside JAX; named by Status.
OK = int(Status.OK)
LEFT_VALID_REGION = int(Status.LEFT_VALID_REGION)
SOLVER_FAILED = int(Status.SOLVER_FAILED)
BACKWARD_FAILED = int(Status.BACKWARD_FAILED)
NONFINITE_COST = int(Status.NONFINITE_COST)


def dtmin(problem: Problem, dtype: Any) -> float:
    """Smallest step before a solve counts as failed (step-size collapse)."""
    t0, t1 = problem.t_span
    return max((t1 - t0) * 1e-10, 100 * float(jnp.finfo(dtype).eps) * max(abs(t0), abs(t1), 1.0))


def controller(problem: Problem, dtype: Any, rtol: float, atol: float, norm: Any = optx.rms_norm) -> dfx.PIDController:
    return dfx.PIDController(rtol=rtol, atol=atol, norm=norm, dtmin=dtmin(problem, dtype), force_dtmin=False)


#: diffrax's marker of a root finder's tolerance "taken from the step-size controller" (the default
#: of its implicit solvers), read off a public constructor rather than imported from a private module.
_FROM_CONTROLLER = dfx.with_stepsize_controller_tols(dfx.VeryChord)().rtol


class _LU(lx.LU):
    """``lineax.LU`` (what ``lineax.AutoLinearSolver(well_posed=None)`` picks for a dense square
    Jacobian, the same factorisation and solve) without its check that the right-hand side has the
    operator's recorded structure.

    Why: inside ``jax.shard_map`` (the ensemble's split over devices) the structure the Jacobian
    operator recorded carries the mesh's sharding and the traced right-hand side's does not, so
    the check refuses equal shapes and dtypes ("pytree does not match out_structure") and every
    implicit step fails. A root find's Jacobian is square with ``in == out`` structure, so there is
    nothing else to check.
    """

    def compute(self, state: Any, vector: Any, options: dict[str, Any]) -> tuple[Any, lx.RESULTS, dict[str, Any]]:
        del options
        lu_and_piv, packed_structures, transpose = state
        leaves = jax.tree_util.tree_leaves(vector)
        dtype = jnp.result_type(*leaves)
        flat = jnp.concatenate([x.astype(dtype).reshape(-1) for x in leaves])
        solution = jsp.linalg.lu_solve(lu_and_piv, flat, trans=1 if transpose.value else 0)
        return lxi.unravel_solution(solution, packed_structures), lx.RESULTS.successful, {}


class _VeryChord(dfx.VeryChord):
    """``diffrax.VeryChord`` (the chord method of diffrax's implicit solvers: the Jacobian once per
    step) whose stage solves iterate until they converge, diverge or spend ``root_find_max_steps``.

    Why: ``VeryChord.terminate`` also returns a failure code on the iterations where it does not
    terminate (from the second on, until converged), and optimistix 0.1 stops a solve at the first
    such code; a stage that needs a third iteration then counts as diverged and the step is
    rejected. On the missile that rejected more than half of Kvaerno5's steps (the controller then
    held the steps small enough for two iterations), and one scenario ran out of ``max_steps``.
    Here the code counts only when the solve terminates, as ``VeryChord`` means it.
    """

    def terminate(self, fn: Any, y: Any, args: Any, options: dict[str, Any], state: Any, tags: frozenset[object]) -> tuple[Array, Any]:
        done, result = super().terminate(fn, y, args, options, state, tags)
        return done, optx.RESULTS.where(done, result, optx.RESULTS.successful)


def prepared_solver(solver: dfx.AbstractSolver, step: dfx.AbstractStepSizeController) -> dfx.AbstractSolver:
    """``solver`` ready to step under the step-size controller ``step``; explicit solvers as they are.

    An implicit solver (Kvaerno3/4/5, ImplicitEuler) solves each stage with its root finder,
    by default ``diffrax.VeryChord`` (a chord method: one Jacobian per step, LU-factorised) whose
    tolerances are "taken from the step-size controller". ``diffeqsolve`` fills them in, but the
    costate pass on the forward grid (:func:`ctpg.solve.costate.forward_grid_backward`) steps
    with ``solver.step`` itself, so it is done here for every solve: the root finder's ``rtol``,
    ``atol`` and ``norm`` left to the controller become ``step``'s (as ``diffeqsolve`` would); a
    default linear solver becomes :class:`_LU` (the same LU, which also works inside
    ``shard_map``); a ``VeryChord`` becomes :class:`_VeryChord` (the same method, iterating as it
    should). Tolerances and linear solvers given explicitly are kept; another root finder is
    used as it is.
    """
    if not isinstance(solver, dfx.AbstractImplicitSolver):
        return solver
    root = solver.root_finder
    taken = [a for a in ("rtol", "atol", "norm") if getattr(root, a, None) is _FROM_CONTROLLER]
    if taken and isinstance(step, dfx.PIDController):  # (fixed steps: diffeqsolve says what is missing)
        root = eqx.tree_at(lambda r: [getattr(r, a) for a in taken], root, [getattr(step, a) for a in taken])
    linear = getattr(root, "linear_solver", None)
    if isinstance(linear, lx.AutoLinearSolver) and linear.well_posed is None:
        root = eqx.tree_at(lambda r: r.linear_solver, root, _LU())
    if type(root) is dfx.VeryChord:
        root = _VeryChord(rtol=root.rtol, atol=root.atol, norm=root.norm, kappa=root.kappa, linear_solver=root.linear_solver)
    return eqx.tree_at(lambda s: s.root_finder, solver, root)


def augmented_field(problem: Problem) -> dfx.ODETerm:
    """``f_z``: closed-loop dynamics with the running cost appended; ``args = (p, r, theta)``."""

    def f(t: Array, z: Array, args: tuple[Array, Array, Array]) -> Array:
        p, r, theta = args
        ds, L = problem.closed_loop(t, z[:-1], p, r, theta)
        return jnp.concatenate([ds, L[None]])

    return dfx.ODETerm(f)


def validity_event(problem: Problem) -> dfx.Event:
    """Terminate once the closed-loop state is non-finite or leaves the valid region."""

    def cond(t: Array, z: Array, args: Any, **kwargs: Any) -> Array:
        return ~problem.in_valid_region(z[:-1])

    return dfx.Event(cond)


def succeeded(sol: dfx.Solution) -> Array:
    """True for a solve that reached its end time.

    diffrax reports ``dt_min_reached`` when the step proposed *after* a final step
    that was clipped to land on ``t1`` is tiny, though the solve is complete; that
    counts as success here.
    """
    done = (sol.result == dfx.RESULTS.dt_min_reached) & (sol.ts[-1] == sol.t1)
    return (sol.result == dfx.RESULTS.successful) | done


def status_of(sol: dfx.Solution) -> Array:
    """Map a diffrax result to a ctpg status code."""
    ok = succeeded(sol)
    event = sol.result == dfx.RESULTS.event_occurred
    return jnp.where(ok, OK, jnp.where(event, LEFT_VALID_REGION, SOLVER_FAILED)).astype(jnp.int32)


def solve_forward(
    problem: Problem,
    p: Array,
    x0: Array,
    r: Array,
    theta: Array,
    *,
    dense: bool = False,
    ts: Array | None = None,
    solver: dfx.AbstractSolver | None = None,
    dt: float | None = None,
    adjoint: dfx.AbstractAdjoint | None = None,
    rtol: float | None = None,
    atol: float | None = None,
) -> dfx.Solution:
    """Solve ``z' = f_z`` over ``t_span`` for the scenario ``(x0, r, theta)``.

    ``solver`` overrides the problem's diffrax solver object; ``dt`` selects fixed
    steps (no error control); otherwise the problem's
    adaptive settings apply (``rtol``/``atol`` override them). ``ts`` adds saved
    points (``sol.ys[:-1]``, ``inf`` after a scenario stopped early); the final point is
    always saved (``sol.ts[-1]``, ``sol.ys[-1]``: where the solve ended, also when an
    event stopped it).
    """
    t0, t1 = problem.t_span
    s0 = problem.s0(x0, r)
    z0 = jnp.concatenate([s0, jnp.zeros((1,), s0.dtype)])
    settings = problem.solver
    if dt is None:
        step = controller(problem, z0.dtype, settings.rtol if rtol is None else rtol, settings.atol if atol is None else atol)
        dt0, max_steps = settings.dt0, settings.max_steps
    else:
        step = dfx.ConstantStepSize()
        dt0 = dt
        max_steps = round((t1 - t0) / dt) + 1
    if ts is None:
        saveat = dfx.SaveAt(t1=True, dense=dense)
    else:
        # Two save requests: with one SaveAt(ts=..., t1=True), a solve stopped by the event
        # writes its end point into the first unused slot of ts and leaves the last one inf.
        saveat = dfx.SaveAt(subs=(dfx.SubSaveAt(ts=jnp.asarray(ts, z0.dtype)), dfx.SubSaveAt(t1=True)), dense=dense)
    dt0 = None if dt0 is None else jnp.asarray(dt0, z0.dtype)
    sol = dfx.diffeqsolve(
        augmented_field(problem),
        prepared_solver(settings.solver if solver is None else solver, step),
        jnp.asarray(t0, z0.dtype),  # typed times keep a float32 problem in float32
        jnp.asarray(t1, z0.dtype),
        dt0,
        z0,
        args=(p, r, theta),
        stepsize_controller=step,
        saveat=saveat,
        event=validity_event(problem),
        max_steps=max_steps,
        adjoint=adjoint if adjoint is not None else dfx.RecursiveCheckpointAdjoint(),
        throw=False,
    )
    if ts is not None:  # one ts/ys pair again: the saved points, then the end point
        (ts_saved, t_end), (ys_saved, y_end) = sol.ts, sol.ys
        sol = eqx.tree_at(lambda s: (s.ts, s.ys), sol, (jnp.concatenate([ts_saved, t_end]), jnp.concatenate([ys_saved, y_end])))
    return sol


def final_cost(problem: Problem, sol: dfx.Solution, r: Array) -> Array:
    """``J_j = int L dt + phi(s(t_f))`` from a forward solution.

    For a solve that stopped early the terminal cost is left out: the value is the
    cost accumulated up to the stop (used by ``failure_gradient="partial"``).
    """
    zf = sol.ys[-1]
    phi = problem.terminal(zf[:-1], r)
    return zf[-1] + jnp.where(status_of(sol) == OK, phi, jnp.zeros_like(phi))


class ScenarioResult(eqx.Module):
    """Per-scenario outcome of a cost or cost-and-gradient evaluation.

    ``cost`` is already the documented penalty (``problem.failure_cost``) and
    ``grad`` zero where ``status != OK``; ``raw_cost`` keeps the unpenalised value
    (may be non-finite). ``x0_error`` is the backsolve reconstruction error
    ``||s_back(t_0) - s_0||_inf / max(1, ||s_0||_inf)`` (0 for other methods).
    """

    cost: Array
    raw_cost: Array
    grad: Array
    status: Array
    t_end: Array
    fwd_accepted: Array
    fwd_rejected: Array
    bwd_accepted: Array
    bwd_rejected: Array
    x0_error: Array

    @property
    def failed(self) -> Array:
        return self.status != OK


def finalise(
    problem: Problem,
    cost: Array,
    grad: Array,
    status: Array,
    fwd: dfx.Solution,
    bwd_stats: tuple[Array, Array] | None = None,
    x0_error: Array | None = None,
) -> ScenarioResult:
    """Apply the failure policy: a failed scenario costs ``failure_cost``, gradient 0."""
    status = jnp.where((status == OK) & ~jnp.isfinite(cost), NONFINITE_COST, status)
    status = jnp.where((status == OK) & ~jnp.all(jnp.isfinite(grad)), BACKWARD_FAILED, status)
    failed = status != OK
    penalty = jnp.asarray(problem.failure_cost, cost.dtype)
    pen_cost = jnp.full_like(cost, penalty)
    pen_grad = jnp.zeros_like(grad)
    if problem.failure_gradient == "partial":
        # stopped by the validity event, with a finite partial cost and gradient: keep them
        keep = (status == LEFT_VALID_REGION) & jnp.isfinite(cost) & jnp.all(jnp.isfinite(grad))
        pen_cost = jnp.where(keep, penalty + cost, pen_cost)
        pen_grad = jnp.where(keep, grad, pen_grad)
    zero = jnp.zeros((), jnp.int32)
    acc, rej = bwd_stats if bwd_stats is not None else (zero, zero)
    return ScenarioResult(
        cost=jnp.where(failed, pen_cost, cost),
        raw_cost=cost,
        grad=jnp.where(failed, pen_grad, grad),
        status=status.astype(jnp.int32),
        t_end=jnp.asarray(fwd.ts[-1], cost.dtype),
        fwd_accepted=jnp.asarray(fwd.stats["num_accepted_steps"], jnp.int32),
        fwd_rejected=jnp.asarray(fwd.stats["num_rejected_steps"], jnp.int32),
        bwd_accepted=jnp.asarray(acc, jnp.int32),
        bwd_rejected=jnp.asarray(rej, jnp.int32),
        x0_error=jnp.zeros((), cost.dtype) if x0_error is None else jnp.where(jnp.isfinite(x0_error), x0_error, jnp.inf),
    )
