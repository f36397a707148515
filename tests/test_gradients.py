"""Gradient methods against closed forms, finite differences and each other."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import ADAPTIVE_INTERPOLATING, LQR, directional_fd
from ctpg.runs.config import method_class
from ctpg.solve.ensemble import Ensemble
from ctpg.solve.gradients import Backsolve, Interpolating, scenario_cost
from ctpg.systems.linear import closed_form_cost, lqr_problem

ADAPTIVE = ["interpolating", ADAPTIVE_INTERPOLATING, "quadrature", "backsolve", "direct"]
ALL = ADAPTIVE + ["euler"]


def lqr_exact(W):
    W = np.asarray(W).reshape(1, 2)
    return np.mean([closed_form_cost(LQR["A"], LQR["B"], W, LQR["Q"], LQR["R"], LQR["S"], LQR["T"], x) for x in LQR["x0s"]])


def lqr_exact_grad(W, h=1e-6):
    W = np.asarray(W, float).ravel()
    return np.array([(lqr_exact(W + h * e) - lqr_exact(W - h * e)) / (2 * h) for e in np.eye(W.size)])


@pytest.mark.slow
@pytest.mark.parametrize("name", ADAPTIVE)
def test_lqr_cost_and_gradient_match_closed_form(lqr_tight, name):
    res = lqr_tight[name](lqr_tight.problem.p0)
    W0 = LQR["W0"]
    assert float(res.J) == pytest.approx(lqr_exact(W0), rel=1e-9)
    np.testing.assert_allclose(np.asarray(res.grad), lqr_exact_grad(W0), rtol=1e-7)
    assert res.n_failed == 0


def test_euler_converges_to_closed_form(lqr_tight):
    res = lqr_tight["euler"](lqr_tight.problem.p0)  # dt = 1e-3, first order
    assert float(res.J) == pytest.approx(lqr_exact(LQR["W0"]), rel=3e-3)
    g, g_exact = np.asarray(res.grad), lqr_exact_grad(LQR["W0"])
    assert np.linalg.norm(g - g_exact) / np.linalg.norm(g_exact) < 1e-2


@pytest.mark.parametrize("name", ALL)
@pytest.mark.slow
def test_lqr_gradient_matches_fd_of_own_cost(lqr_tight, name):
    ens = lqr_tight[name]
    p = np.asarray(lqr_tight.problem.p0)
    g = np.asarray(ens(p).grad)
    for d in np.eye(2):
        fd = directional_fd(ens.cost, p, d, 1e-3)
        assert g @ d == pytest.approx(fd, rel=1e-8, abs=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["interpolating", ADAPTIVE_INTERPOLATING, "quadrature", "direct", "euler"])
def test_pendulum_gradient_matches_fd_of_own_cost(pendulum_tight, pendulum_p, name):
    ens = pendulum_tight[name]
    g = np.asarray(ens(pendulum_p).grad)
    rng = np.random.default_rng(7)
    for _ in range(2):
        d = rng.standard_normal(g.size)
        d /= np.linalg.norm(d)
        fd = directional_fd(ens.cost, pendulum_p, d, 1e-3)
        assert g @ d == pytest.approx(fd, rel=1e-7, abs=1e-10)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["interpolating", ADAPTIVE_INTERPOLATING, "quadrature", "backsolve"])
def test_pendulum_adjoints_match_direct_tight(pendulum_tight, pendulum_p, name):
    """Case (b) under vmap, with terminal cost and regulariser, at rtol 1e-10."""
    g = np.asarray(pendulum_tight[name](pendulum_p).grad)
    g_ref = np.asarray(pendulum_tight["direct"](pendulum_p).grad)
    assert np.linalg.norm(g - g_ref) / np.linalg.norm(g_ref) < 1e-9


@pytest.mark.slow
@pytest.mark.parametrize("name", ["interpolating", ADAPTIVE_INTERPOLATING, "quadrature"])
def test_adjoints_match_direct_at_default_tolerances(lqr_default, pendulum_default, pendulum_p, name):
    for cache, p in ((lqr_default, lqr_default.problem.p0), (pendulum_default, pendulum_p)):
        g = np.asarray(cache[name](p).grad)
        g_ref = np.asarray(cache["direct"](p).grad)
        assert np.linalg.norm(g - g_ref) / np.linalg.norm(g_ref) < 1e-2


@pytest.mark.slow
def test_per_scenario_results_under_vmap_match_single_scenario(pendulum_tight, pendulum_p):
    prob = pendulum_tight.problem
    batched = pendulum_tight["interpolating"](pendulum_p).per_scenario
    x0s, rs, thetas = prob.scenario_arrays()
    single = jax.jit(lambda p, x0, r, th: Interpolating().value_and_grad(prob, p, x0, r, th))
    for j in (0, 3, 5):
        one = single(jnp.asarray(pendulum_p), x0s[j], rs[j], thetas[j])
        assert float(one.cost) == pytest.approx(float(batched.cost[j]), rel=1e-12)
        np.testing.assert_allclose(np.asarray(one.grad), np.asarray(batched.grad[j]), rtol=1e-9, atol=1e-14)


@pytest.mark.slow
def test_custom_vjp_composes_with_grad_jit_vmap(pendulum_tight, pendulum_p):
    prob = pendulum_tight.problem
    J = scenario_cost(prob, Interpolating())
    x0s, rs, thetas = prob.scenario_arrays()
    p = jnp.asarray(pendulum_p)

    @jax.jit
    def mean_cost(p):
        return jnp.mean(jax.vmap(J, in_axes=(None, 0, 0, 0))(p, x0s, rs, thetas)) + prob.cost.R(p)

    val, g = jax.value_and_grad(mean_cost)(p)
    ref = pendulum_tight["interpolating"](pendulum_p)
    assert float(val) == pytest.approx(float(ref.J), rel=1e-12)
    np.testing.assert_allclose(np.asarray(g), np.asarray(ref.grad), rtol=1e-10, atol=1e-14)
    # a chain rule through the custom VJP: d/dc J(c * p) at c = 1 is p . grad
    dc = jax.grad(lambda c: mean_cost(c * p))(1.0)
    assert float(dc) == pytest.approx(float(p @ g), rel=1e-9)


def _fast_stable_problem(method_tol=1e-8):
    """A strongly stable loop (eigenvalues -15, -20) over 3 s: backward growth e^60."""
    A = np.array([[-15.0, 0.0], [0.0, -20.0]])
    B = np.eye(2)
    return lqr_problem(A, B, np.eye(2), 0.1 * np.eye(2), np.eye(2), -0.1 * np.eye(2), np.array([[1.0, 1.0]]), T=3.0,
                       rtol=method_tol, atol=1e-10)


def closed_form(prob, W):
    """The closed-form cost of _fast_stable_problem's scenario at feedback gain W."""
    return closed_form_cost(prob.plant.A, prob.plant.B, W, np.eye(2), 0.1 * np.eye(2), np.eye(2), 3.0, [1, 1])


@pytest.mark.slow
def test_backsolve_is_wrong_on_a_stable_loop_and_says_so():
    prob = _fast_stable_problem()
    W = np.asarray(prob.p0).reshape(2, 2)
    exact = np.array([
        (closed_form(prob, (W.ravel() + h * e).reshape(2, 2)) - closed_form(prob, (W.ravel() - h * e).reshape(2, 2))) / (2 * h)
        for h in [1e-6] for e in np.eye(4)
    ])
    good = Ensemble(prob, Interpolating())(prob.p0)
    bad = Ensemble(prob, Backsolve())(prob.p0)
    np.testing.assert_allclose(np.asarray(good.grad), exact, rtol=1e-6)
    x0_err = float(bad.per_scenario.x0_error[0])
    if bad.n_failed == 0:
        rel = np.linalg.norm(np.asarray(bad.grad) - exact) / np.linalg.norm(exact)
        assert rel > 1e-2
    assert x0_err > 1e-2 or bad.n_failed == 1
    assert np.all(np.isfinite(np.asarray(bad.grad))) and np.isfinite(float(bad.J))


def test_backsolve_reconstruction_small_where_stable(lqr_tight):
    res = lqr_tight["backsolve"](lqr_tight.problem.p0)
    assert float(np.max(res.per_scenario.x0_error)) < 1e-8


def test_unknown_method_is_refused():
    with pytest.raises(ValueError, match="gradient.method: unknown method 'adjoint'"):
        method_class("adjoint")()
    with pytest.raises(ValueError, match=r"Euler.dt: must be > 0, got 0.0"):
        method_class("euler")(dt=0.0)


@pytest.mark.slow
def test_interpolating_mu_in_the_ode_state_matches_the_step_quadrature(pendulum_tight, pendulum_p):
    """Algorithm 1 literally (mu in the backward ODE state) against the adaptive step quadrature."""
    prob = pendulum_tight.problem
    literal = Ensemble(prob, Interpolating(grid="adaptive", mu="ode"))(pendulum_p)
    steps = pendulum_tight[ADAPTIVE_INTERPOLATING](pendulum_p)
    # same steps: the error norm sees lambda only in both
    np.testing.assert_array_equal(np.asarray(literal.per_scenario.bwd_accepted), np.asarray(steps.per_scenario.bwd_accepted))
    g, g_ref = np.asarray(literal.grad), np.asarray(pendulum_tight["direct"](pendulum_p).grad)
    assert np.linalg.norm(g - g_ref) / np.linalg.norm(g_ref) < 1e-9
    assert np.linalg.norm(g - np.asarray(steps.grad)) / np.linalg.norm(g) < 1e-9


def test_interpolating_on_the_forward_grid_refines_the_forward_steps(pendulum_default, pendulum_p):
    """The default backward pass steps on the forward grid: every forward step is taken,
    whole or subdivided, so there are at least as many backward steps as forward ones."""
    ps = pendulum_default["interpolating"](pendulum_p).per_scenario
    fwd, bwd = np.asarray(ps.fwd_accepted), np.asarray(ps.bwd_accepted)
    assert np.all(bwd >= fwd) and np.all(fwd >= 5)
    assert np.sum(bwd) <= 3 * np.sum(fwd)  # mostly whole forward steps


def test_interpolating_options_are_checked():
    with pytest.raises(ValueError, match="Interpolating.mu: must be 'steps' or 'ode', got 'rk'"):
        Interpolating(grid="adaptive", mu="rk")
    with pytest.raises(ValueError, match="Interpolating.grid: must be 'forward' or 'adaptive', got 'fixed'"):
        Interpolating(grid="fixed")
    with pytest.raises(ValueError, match="Interpolating.mu: 'ode' applies to grid='adaptive' only"):
        Interpolating(mu="ode")
    from ctpg.solve.gradients import Quadrature

    for cls in (Interpolating, Quadrature, Backsolve):
        with pytest.raises(ValueError, match=f"{cls.__name__}.rtol: must be > 0"):
            cls(rtol=0.0)


# ---------------------------------------------------------- derivatives in the scenario
def _method(name):
    return Interpolating(grid="adaptive") if name == ADAPTIVE_INTERPOLATING else method_class(name)()


def _scenario_grads(problem, method, p, x0s, rs, thetas):
    """``scenario_value_and_grad`` of every scenario, under ``vmap``."""
    fn = jax.jit(jax.vmap(lambda x0, r, th: method.scenario_value_and_grad(problem, jnp.asarray(p), x0, r, th)))
    return fn(x0s, rs, thetas)


@pytest.mark.parametrize("name", ["interpolating", "backsolve"])
@pytest.mark.slow
def test_the_derivative_in_the_initial_state_matches_the_closed_form(lqr_tight, name):
    """``J(x_0) = x_0^T M x_0`` (:func:`closed_form_cost`), so ``dJ/dx_0 = 2 M x_0``: the costate at t_0
    (the default pass and the one that re-integrates the state; every method is checked against
    differences and Direct below)."""
    prob = lqr_tight.problem.with_varying_theta()
    W = np.asarray(LQR["W0"])
    g = _scenario_grads(prob, _method(name), prob.p0, *prob.scenario_arrays())
    def J(x0):
        return closed_form_cost(LQR["A"], LQR["B"], W, LQR["Q"], LQR["R"], LQR["S"], LQR["T"], x0)

    for j, x0 in enumerate(LQR["x0s"]):
        exact = np.array([(J(x0 + 1e-6 * e) - J(x0 - 1e-6 * e)) / 2e-6 for e in np.eye(2)])  # J quadratic: exact differences
        np.testing.assert_allclose(np.asarray(g.x0[j]), exact, rtol=1e-7, atol=1e-10)
        assert float(g.cost[j]) == pytest.approx(J(x0), rel=1e-9)


FD_STEP = 1e-5  # the central differences' step in the scenario's entries


def _scenarios_off_nominal(prob):
    x0s, rs, thetas = (np.asarray(a)[[0, 3]] for a in prob.scenario_arrays())
    return x0s, rs, thetas * np.array([[1.3, 0.7], [0.8, 1.4]])


def _with_differences(x0s, rs, thetas):
    """The scenarios, then for each of them and each entry of its x0, r and theta the scenario with
    that entry moved up and then down by FD_STEP: one batch (x0s, rs, thetas), and the rows of each
    pair, ``pairs[j][k]`` for scenario j and argument k (x0, r, theta), one (up, down) per entry."""
    args = [np.array(a, float) for a in (x0s, rs, thetas)]
    rows = [list(a) for a in args]
    pairs = []
    for j in range(len(x0s)):
        pairs.append([])
        for k, a in enumerate(args):
            pairs[j].append([])
            for i in range(a.shape[1]):
                for sign in (1.0, -1.0):
                    moved = [b[j].copy() for b in args]
                    moved[k][i] += sign * FD_STEP
                    for batch, v in zip(rows, moved):
                        batch.append(v)
                n = len(rows[0])
                pairs[j][k].append((n - 2, n - 1))
    return tuple(np.array(b) for b in rows), pairs


_SCENARIO: dict = {}


def _scenario_derivatives(cache, p, name):
    """``name``'s scenario derivatives (:func:`_scenario_grads`) at the two off-nominal scenarios and
    their central-difference neighbours, one jitted function per method, compiled once for the
    module: ``(problem, jitted function, batch, pairs, result)``. The differences are of the cost
    that function returns beside the derivatives, the method's own (its agreement with the cost-only
    entry point: test_pendulum_gradient_matches_fd_of_own_cost)."""
    if name not in _SCENARIO:
        prob = cache.problem.with_varying_theta()
        method = _method(name)
        fn = jax.jit(jax.vmap(lambda x0, r, th: method.scenario_value_and_grad(prob, jnp.asarray(p), x0, r, th)))
        batch, pairs = _with_differences(*_scenarios_off_nominal(prob))
        _SCENARIO[name] = (prob, fn, batch, pairs, fn(*batch))
    return _SCENARIO[name]


@pytest.mark.parametrize("name", ALL)
@pytest.mark.slow
def test_the_derivatives_in_the_scenario_match_finite_differences_and_direct(pendulum_tight, pendulum_p, name):
    """The pendulum's cost in its initial state, reference and plant parameters (mass and damping
    scales, set away from nominal), under vmap: central differences of the method's own cost (rel
    1e-6) and, for the continuous methods, the discretise-then-optimise derivatives (rel 1e-6), at
    the two scenarios and at each of their neighbours."""
    _, _, _, pairs, g = _scenario_derivatives(pendulum_tight, pendulum_p, name)
    assert np.all(np.asarray(g.status) == 0)
    cost = np.asarray(g.cost)
    for j in range(2):
        for k, got in enumerate((g.x0[j], g.r[j], g.theta[j])):
            fd = [(float(cost[up]) - float(cost[down])) / (2 * FD_STEP) for up, down in pairs[j][k]]
            np.testing.assert_allclose(np.asarray(got), fd, rtol=1e-6, atol=1e-9)
    if name != "euler":
        ref = _scenario_derivatives(pendulum_tight, pendulum_p, "direct")[-1]
        for a, b in ((g.x0, ref.x0), (g.r, ref.r), (g.theta, ref.theta)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-10)


@pytest.mark.slow
def test_a_failed_scenario_has_no_derivative_in_the_scenario(pendulum_tight, pendulum_p):
    """The first scenario of the batch above moved outside the valid region from the start: its cost is
    the failure cost and it has no derivatives (the same compiled function, so no new compile)."""
    prob, fn, (x0s, rs, thetas), _, _ = _scenario_derivatives(pendulum_tight, pendulum_p, "interpolating")
    x0s = x0s.copy()
    x0s[0] = 1e7
    g = fn(x0s, rs, thetas)
    assert int(g.status[0]) != 0 and float(g.cost[0]) == prob.failure_cost
    assert not np.any(np.asarray(g.x0[0])) and not np.any(np.asarray(g.r[0])) and not np.any(np.asarray(g.theta[0]))
