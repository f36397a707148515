"""ctpg.solve.forward: the augmented forward solve, its stopping rules and the failure policy."""

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sla

from conftest import LQR
from ctpg.model.policies import Linear
from ctpg.model.problem import Cost, FunctionPlant, Problem, SolverSettings, StateBounds
from ctpg.model.scenarios import Scenarios
from ctpg.model.structures import StaticFeedback
from ctpg.solve.forward import (
    BACKWARD_FAILED,
    LEFT_VALID_REGION,
    NONFINITE_COST,
    OK,
    SOLVER_FAILED,
    final_cost,
    finalise,
    solve_forward,
    status_of,
    succeeded,
)
from ctpg.systems.linear import closed_form_cost

BOUND = 5.0


def scalar_problem(field, x0s, T, *, w=0.0, bound=BOUND, rtol=1e-8, atol=1e-10, max_steps=4096):
    """``x' = field(x) + u``, ``u = w x``, ``L = x^2``, valid ``|x| <= bound`` (``None``: no region)."""
    plant = FunctionPlant(lambda t, x, u: field(x) + u, lambda t, x: x, n_x=1, n_u=1)
    return Problem(
        plant,
        StaticFeedback(1),
        Linear(jnp.array([[w]])),
        Cost(lambda t, x, xc, y, u, r: x[0] ** 2),
        Scenarios(np.array(x0s, float)[:, None], np.zeros((len(x0s), 1))),
        t_span=(0.0, T),
        solver=SolverSettings(rtol=rtol, atol=atol, max_steps=max_steps),
        valid=None if bound is None else StateBounds((-bound,), (bound,)),
    )


def solve_first(problem, **kw):
    """``solve_forward`` (jitted) for the problem's first scenario."""
    x0s, rs, ths = problem.scenario_arrays()
    return jax.jit(lambda p: solve_forward(problem, p, x0s[0], rs[0], ths[0], **kw))(problem.p0)


@pytest.fixture(scope="module")
def lqr_solutions(lqr_tight):
    """The tight LQR problem's forward solves for its three scenarios (vmapped)."""
    prob = lqr_tight.problem
    x0s, rs, ths = prob.scenario_arrays()

    @jax.jit
    def run(p):
        def one(x0, r, th):
            sol = solve_forward(prob, p, x0, r, th)
            return sol.ts, sol.ys, final_cost(prob, sol, r), status_of(sol), succeeded(sol)

        return jax.vmap(one)(x0s, rs, ths)

    return [np.asarray(a) for a in run(prob.p0)]


def _closed(W, x0, S=None):
    return closed_form_cost(LQR["A"], LQR["B"], W, LQR["Q"], LQR["R"], LQR["S"] if S is None else S, LQR["T"], x0)


def test_lqr_final_cost_equals_closed_form(lqr_solutions):
    """J = int L + x(T)' S x(T) equals the Lyapunov/expm closed form (rel 1e-8 at rtol 1e-10)."""
    _, _, cost, _, _ = lqr_solutions
    for j, x0 in enumerate(LQR["x0s"]):
        assert cost[j] == pytest.approx(_closed(LQR["W0"], x0), rel=1e-8)


def test_lqr_last_component_is_running_cost_integral(lqr_solutions):
    """z[-1](T) = int_0^T L dt: the closed form with S = 0 (rel 1e-8)."""
    _, ys, _, _, _ = lqr_solutions
    for j, x0 in enumerate(LQR["x0s"]):
        assert ys[j, -1, -1] == pytest.approx(_closed(LQR["W0"], x0, S=np.zeros((2, 2))), rel=1e-8)


def test_lqr_final_point_is_at_tf_with_the_exact_state(lqr_solutions):
    """sol.ts[-1] = T exactly and sol.ys[-1][:2] = expm(A_cl T) x0 (rtol 1e-8)."""
    ts, ys, _, _, _ = lqr_solutions
    Acl = LQR["A"] + LQR["B"] @ LQR["W0"]
    E = sla.expm(Acl * LQR["T"])
    np.testing.assert_array_equal(ts[:, -1], LQR["T"])
    for j, x0 in enumerate(LQR["x0s"]):
        np.testing.assert_allclose(ys[j, -1, :2], E @ x0, rtol=1e-8, atol=1e-12)


def test_completed_solve_is_ok_and_succeeded(lqr_solutions):
    """A solve that reached t_f: status_of gives OK (0) and succeeded is True for every scenario."""
    _, _, _, status, ok = lqr_solutions
    np.testing.assert_array_equal(status, OK)
    assert OK == 0 and ok.all()


@pytest.fixture(scope="module")
def diverging():
    """x' = x from x0 = 1 over [0, 3] with |x| <= 5: crosses at t* = ln 5 (dense, for the step grid)."""
    prob = scalar_problem(lambda x: x, [1.0], 3.0)
    return prob, solve_first(prob, dense=True)


def test_validity_event_stops_at_the_end_of_the_crossing_step(diverging):
    """A boolean diffrax event stops at the end of the step on which the state left the region:
    the previous step point lies before t* = ln(5/x0) and the stop time after it; the state
    there is the exact solution x0 e^t (rel 1e-7 at rtol 1e-8), outside the box."""
    _, sol = diverging
    t_star = np.log(BOUND / 1.0)
    t_end = float(sol.ts[-1])
    n = int(sol.stats["num_accepted_steps"])
    grid = np.asarray(sol.interpolation.ts)[: n + 1]
    assert grid[-1] == t_end
    assert grid[-2] < t_star <= t_end
    x_end = float(sol.ys[-1][0])
    assert x_end == pytest.approx(np.exp(t_end), rel=1e-7)
    assert x_end > BOUND and np.exp(grid[-2]) < BOUND


def test_validity_event_status_is_left_valid_region(diverging):
    """status_of maps the event to LEFT_VALID_REGION (1); succeeded is False."""
    _, sol = diverging
    assert int(status_of(sol)) == LEFT_VALID_REGION == 1
    assert not bool(succeeded(sol))


def test_validity_event_saves_steps(diverging):
    """The stopped solve takes fewer steps than the same ODE integrated to t_f = 3 without a
    region (which passes t* and continues), and under 2 % of max_steps (4096)."""
    prob, sol = diverging
    full = solve_first(scalar_problem(lambda x: x, [1.0], 3.0, bound=None))
    assert int(status_of(full)) == OK and float(full.ts[-1]) == 3.0
    n_stop = int(sol.stats["num_steps"])
    assert n_stop < int(full.stats["num_steps"])
    assert n_stop < 0.02 * prob.solver.max_steps


def test_final_point_is_saved_with_ts_after_an_event_stop(diverging):
    """With saved times ts the last entry is still the stop point: same time and state as the solve
    without ts (which steps identically; rel 1e-12)."""
    prob, sol = diverging
    with_ts = solve_first(prob, ts=jnp.linspace(0.0, 3.0, 31))
    assert int(status_of(with_ts)) == LEFT_VALID_REGION
    assert float(with_ts.ts[-1]) == pytest.approx(float(sol.ts[-1]), rel=1e-12)
    np.testing.assert_allclose(np.asarray(with_ts.ys[-1]), np.asarray(sol.ys[-1]), rtol=1e-12)


def test_max_steps_exhausted_is_solver_failed():
    """max_steps = 3 cannot cover [0, 1] at rtol 1e-8: status SOLVER_FAILED after exactly 3 steps."""
    sol = solve_first(scalar_problem(lambda x: -x, [1.0], 1.0, max_steps=3))
    assert sol.result == dfx.RESULTS.max_steps_reached
    assert int(status_of(sol)) == SOLVER_FAILED
    assert int(sol.stats["num_steps"]) == 3 and float(sol.ts[-1]) < 1.0


def test_step_size_collapse_at_finite_time_blow_up_is_solver_failed():
    """x' = x^2 from 1 is 1/(1 - t), which blows up at t = 1; with no valid region the state
    stays finite while the steps shrink, until dtmin: dt_min_reached -> SOLVER_FAILED, stopped
    near t = 1 (|t_end - 1| < 1e-4), far from t_f = 2 and from max_steps."""
    prob = scalar_problem(lambda x: x**2, [1.0], 2.0, bound=None, rtol=1e-6, atol=1e-8)
    sol = solve_first(prob)
    assert sol.result == dfx.RESULTS.dt_min_reached
    assert int(status_of(sol)) == SOLVER_FAILED
    assert abs(float(sol.ts[-1]) - 1.0) < 1e-4
    assert int(sol.stats["num_steps"]) < prob.solver.max_steps


def test_fixed_step_euler_takes_T_over_dt_steps_and_matches_the_recursion():
    """dt = 0.01 on [0, 1] with diffrax.Euler: 100 accepted steps, and for x' = -x the end value
    is the Euler recursion (1 - dt)^100 x0 (rtol 1e-12)."""
    x0, dt, T = 0.7, 0.01, 1.0
    sol = solve_first(scalar_problem(lambda x: -x, [x0], T), solver=dfx.Euler(), dt=dt)
    assert int(sol.stats["num_accepted_steps"]) == round(T / dt)
    assert int(status_of(sol)) == OK and float(sol.ts[-1]) == T
    assert float(sol.ys[-1][0]) == pytest.approx((1 - dt) ** round(T / dt) * x0, rel=1e-12)
    # the running cost integral is the Euler sum dt * sum_k x_k^2, x_k = (1 - dt)^k x0
    euler_sum = dt * sum(((1 - dt) ** k * x0) ** 2 for k in range(round(T / dt)))
    assert float(sol.ys[-1][1]) == pytest.approx(euler_sum, rel=1e-12)


# ------------------------------------------------------------------ finalise


@pytest.fixture(scope="module")
def ok_solve():
    """A completed solve (x' = -x over [0, 1]): provides fwd.ts and fwd.stats to finalise."""
    prob = scalar_problem(lambda x: -x, [1.0], 1.0)
    sol = solve_first(prob)
    assert int(status_of(sol)) == OK
    return prob, sol


def test_finalise_keeps_a_healthy_result(ok_solve):
    """status OK, finite cost and gradient: passed through unchanged; t_end and step counts from fwd."""
    prob, sol = ok_solve
    res = finalise(prob, jnp.asarray(2.5), jnp.array([1.0, -2.0]), jnp.asarray(OK), sol)
    assert int(res.status) == OK and float(res.cost) == 2.5 and float(res.raw_cost) == 2.5
    np.testing.assert_array_equal(np.asarray(res.grad), [1.0, -2.0])
    assert float(res.t_end) == 1.0
    assert int(res.fwd_accepted) == int(sol.stats["num_accepted_steps"])
    assert int(res.bwd_accepted) == 0 and float(res.x0_error) == 0.0


def test_finalise_nonfinite_cost(ok_solve):
    """A NaN cost -> NONFINITE_COST (4), cost = failure_cost (1e3), gradient 0, raw_cost kept NaN."""
    prob, sol = ok_solve
    res = finalise(prob, jnp.asarray(jnp.nan), jnp.array([1.0, 2.0]), jnp.asarray(OK), sol)
    assert int(res.status) == NONFINITE_COST == 4
    assert float(res.cost) == prob.failure_cost == 1e3
    np.testing.assert_array_equal(np.asarray(res.grad), 0.0)
    assert np.isnan(float(res.raw_cost))


def test_finalise_nonfinite_gradient(ok_solve):
    """A finite cost with an inf gradient entry -> BACKWARD_FAILED (3), penalty cost, zero gradient."""
    prob, sol = ok_solve
    res = finalise(prob, jnp.asarray(2.5), jnp.array([1.0, jnp.inf]), jnp.asarray(OK), sol)
    assert int(res.status) == BACKWARD_FAILED == 3
    assert float(res.cost) == 1e3 and float(res.raw_cost) == 2.5
    np.testing.assert_array_equal(np.asarray(res.grad), 0.0)


def test_finalise_zero_mode_penalises_left_valid_region(ok_solve):
    """failure_gradient="zero" (default): LEFT_VALID_REGION costs failure_cost with zero gradient."""
    prob, sol = ok_solve
    res = finalise(prob, jnp.asarray(2.5), jnp.array([1.0, 2.0]), jnp.asarray(LEFT_VALID_REGION), sol)
    assert int(res.status) == LEFT_VALID_REGION and float(res.cost) == 1e3
    np.testing.assert_array_equal(np.asarray(res.grad), 0.0)


def test_finalise_partial_mode_keeps_cost_and_gradient_for_left_valid_region_only(ok_solve):
    """failure_gradient="partial": LEFT_VALID_REGION -> failure_cost + cost (1e3 + 2.5) and the
    gradient kept; SOLVER_FAILED and BACKWARD_FAILED still -> failure_cost and zero gradient."""
    prob, sol = ok_solve
    part = prob.with_(failure_gradient="partial")
    g = jnp.array([1.0, 2.0])
    res = finalise(part, jnp.asarray(2.5), g, jnp.asarray(LEFT_VALID_REGION), sol)
    assert int(res.status) == LEFT_VALID_REGION and float(res.cost) == 1002.5
    np.testing.assert_array_equal(np.asarray(res.grad), [1.0, 2.0])
    for status in (SOLVER_FAILED, BACKWARD_FAILED):
        res = finalise(part, jnp.asarray(2.5), g, jnp.asarray(status), sol)
        assert int(res.status) == status and float(res.cost) == 1e3
        np.testing.assert_array_equal(np.asarray(res.grad), 0.0)
    # a non-finite partial gradient is not kept
    res = finalise(part, jnp.asarray(2.5), jnp.array([1.0, jnp.nan]), jnp.asarray(LEFT_VALID_REGION), sol)
    assert float(res.cost) == 1e3
    np.testing.assert_array_equal(np.asarray(res.grad), 0.0)


def test_finalise_nonfinite_x0_error_becomes_inf(ok_solve):
    """A NaN backsolve reconstruction error is reported as inf; a finite one as is."""
    prob, sol = ok_solve
    res = finalise(prob, jnp.asarray(1.0), jnp.array([0.0, 0.0]), jnp.asarray(OK), sol, x0_error=jnp.asarray(jnp.nan))
    assert float(res.x0_error) == np.inf
    res = finalise(prob, jnp.asarray(1.0), jnp.array([0.0, 0.0]), jnp.asarray(OK), sol, x0_error=jnp.asarray(0.25))
    assert float(res.x0_error) == 0.25
