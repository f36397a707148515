"""ctpg.solve.costate: the adjoint products, the terminal costate and every backward pass against
closed-form LQR gradients and each other."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import LQR
from ctpg.solve.costate import (
    Backward,
    adjoint_products,
    backsolve_backward,
    costate_backward,
    dense_state,
    forward_grid_backward,
    gradient_quadrature,
    interpolating_backward,
    terminal_costate,
)
from ctpg.solve.forward import OK, solve_forward, status_of
from ctpg.systems.linear import closed_form_cost


def lqr_scenario_grad(W, x0, h=1e-6):
    """d J(x0) / d W of the closed form (central differences, step 1e-6; W is 1 x 2, row-major =
    the Linear policy's flat layout)."""
    W = np.asarray(W, float).ravel()

    def J(w):
        return closed_form_cost(LQR["A"], LQR["B"], w.reshape(1, 2), LQR["Q"], LQR["R"], LQR["S"], LQR["T"], x0)

    return np.array([(J(W + h * e) - J(W - h * e)) / (2 * h) for e in np.eye(W.size)])


# ------------------------------------------------------------------ products


def test_adjoint_products_match_jacobians(pendulum_tight, pendulum_p):
    """(F, lambda^T F_s + L_s, lambda^T F_p + L_p) at a random pendulum state equal the products
    built from jax.jacrev Jacobians of closed_loop (rtol 1e-12)."""
    prob = pendulum_tight.problem
    rng = np.random.default_rng(3)
    t = jnp.asarray(0.37)
    s = jnp.asarray(rng.standard_normal(prob.n_s))
    lam = jnp.asarray(rng.standard_normal(prob.n_s))
    p, r, th = jnp.asarray(pendulum_p), jnp.array([0.3]), jnp.asarray(prob.theta[0])
    F = lambda s_, p_: prob.closed_loop(t, s_, p_, r, th)[0]
    L = lambda s_, p_: prob.closed_loop(t, s_, p_, r, th)[1]

    @jax.jit
    def both(s, p, lam):
        F_s, F_p = jax.jacrev(F, argnums=(0, 1))(s, p)
        L_s, L_p = jax.jacrev(L, argnums=(0, 1))(s, p)
        return adjoint_products(prob, t, s, p, r, th, lam), (F_s, F_p, L_s, L_p)

    (ds, gs, gp), (F_s, F_p, L_s, L_p) = both(s, p, lam)
    np.testing.assert_allclose(np.asarray(ds), np.asarray(F(s, p)), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(gs), np.asarray(lam @ F_s + L_s), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(np.asarray(gp), np.asarray(lam @ F_p + L_p), rtol=1e-12, atol=1e-14)


def test_terminal_costate_is_weighted_terminal_gradient(pendulum_tight):
    """Pendulum phi = (theta - r)^2 + omega^2 (w_f = 1): lambda(t_f) = weight [2 (theta - r), 2 omega, 0]."""
    prob = pendulum_tight.problem
    sf, r = jnp.array([0.5, -0.2, 0.9]), jnp.array([0.3])
    np.testing.assert_allclose(np.asarray(terminal_costate(prob, sf, r)), [0.4, -0.4, 0.0], rtol=1e-14)
    np.testing.assert_allclose(np.asarray(terminal_costate(prob, sf, r, 0.5)), [0.2, -0.2, 0.0], rtol=1e-14)
    np.testing.assert_array_equal(np.asarray(terminal_costate(prob, sf, r, 0.0)), 0.0)


# ------------------------------------------------------- backward passes (LQR)

N_T = 7  # random evaluation times for dense_state


@pytest.fixture(scope="module")
def lqr_passes(lqr_tight):
    """Every backward pass for the three tight LQR scenarios, from t_start = t_f and from t_0 (one
    compilation: t_start is traced), plus dense_state / evaluate at random times."""
    prob = lqr_tight.problem
    x0s, rs, ths = prob.scenario_arrays()
    rtol, atol = prob.solver.rtol, prob.solver.atol
    t0, tf = prob.t_span
    tq = jnp.asarray(np.random.default_rng(5).uniform(t0, tf, N_T))

    @jax.jit
    def run(p, t_start):
        def one(x0, r, th):
            fwd = solve_forward(prob, p, x0, r, th, dense=True)
            b = Backward(prob, p, r, th, t_start, rtol, atol)
            bwd = costate_backward(b, fwd)
            g_bs, lam_bs, s_back, ok_bs, st_bs = backsolve_backward(b, fwd.ys[-1][: prob.n_s])
            passes = dict(grid=forward_grid_backward(b, fwd),
                          steps=interpolating_backward(b, fwd, mu="steps"),
                          ode=interpolating_backward(b, fwd, mu="ode"))
            return dict(
                status=status_of(fwd),
                fwd_accepted=fwd.stats["num_accepted_steps"],
                **{k: (g, ok, st) for k, (g, _, ok, st) in passes.items()},
                quadrature=gradient_quadrature(b, fwd, bwd),
                backsolve=(g_bs, ok_bs, st_bs),
                lam0={**{k: v[1] for k, v in passes.items()}, "quadrature": bwd.ys[-1], "backsolve": lam_bs},
                s_back=s_back,
                dense=jax.vmap(lambda t: dense_state(fwd, t))(tq),
                evaluate=jax.vmap(fwd.evaluate)(tq),
            )

        return jax.vmap(one)(x0s, rs, ths)

    p = prob.p0
    full = jax.tree_util.tree_map(np.asarray, run(p, jnp.asarray(tf)))
    empty = jax.tree_util.tree_map(np.asarray, run(p, jnp.asarray(t0)))
    return full, empty


PASSES = ["grid", "steps", "ode", "quadrature", "backsolve"]


def test_every_pass_ends_at_the_same_costate(lqr_passes):
    """``lambda(t_0) = dJ/ds_0``, the same from every backward pass (rel 1e-7 at rtol 1e-10), and
    from t_start = t_0 the terminal costate itself (no step taken)."""
    full, empty = lqr_passes
    ref = full["lam0"]["grid"]
    assert np.all(np.abs(ref) > 1e-3)
    for name in PASSES[1:]:
        np.testing.assert_allclose(full["lam0"][name], ref, rtol=1e-7, atol=1e-12)
    for name in PASSES[1:]:
        np.testing.assert_allclose(empty["lam0"][name], empty["lam0"]["grid"], rtol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("name", PASSES)
def test_backward_pass_gives_the_closed_form_gradient(lqr_passes, name):
    """For the LQR problem (no regulariser, phi independent of p) dJ_j/dW is exactly the returned
    integral int (L_p + lambda^T F_p) dt: equal to the closed form's gradient (rel 1e-7), ok."""
    full, _ = lqr_passes
    np.testing.assert_array_equal(full["status"], OK)
    g, ok, _ = full[name]
    assert ok.all()
    for j, x0 in enumerate(LQR["x0s"]):
        np.testing.assert_allclose(g[j], lqr_scenario_grad(LQR["W0"], x0), rtol=1e-7)


def test_forward_grid_agrees_with_the_adaptive_pass(lqr_passes):
    """Forward-grid and free adaptive (mu on the steps) backward passes: same integral to rel 1e-8."""
    full, _ = lqr_passes
    np.testing.assert_allclose(full["grid"][0], full["steps"][0], rtol=1e-8)


def test_mu_in_the_ode_uses_the_same_steps_as_the_step_quadrature(lqr_passes):
    """mu="ode" keeps mu out of the error norm, so its steps are those of mu="steps" (equal counts)
    and the two integrals agree (rel 1e-9)."""
    full, _ = lqr_passes
    np.testing.assert_array_equal(full["ode"][2][0], full["steps"][2][0])
    np.testing.assert_array_equal(full["ode"][2][1], full["steps"][2][1])
    np.testing.assert_allclose(full["ode"][0], full["steps"][0], rtol=1e-9)


def test_backsolve_reconstructs_the_initial_state(lqr_passes):
    """The stable LQR loop over 2 s: the backwards re-integrated s(t_0) is x0 (atol 1e-8)."""
    full, _ = lqr_passes
    np.testing.assert_allclose(full["s_back"], LQR["x0s"], atol=1e-8)


def test_forward_grid_no_backward_pass_from_t0(lqr_passes):
    """t_start = t_0: forward_grid_backward does no step: gradient 0, ok, (0, 0) steps."""
    _, empty = lqr_passes
    g, ok, (acc, rej) = empty["grid"]
    np.testing.assert_array_equal(g, 0.0)
    assert ok.all()
    np.testing.assert_array_equal(acc, 0)
    np.testing.assert_array_equal(rej, 0)


@pytest.mark.parametrize("name", ["steps", "ode", "quadrature", "backsolve"])
def test_adaptive_passes_from_t0_are_empty(lqr_passes, name):
    """The diffrax-based passes from t_start = t_0 (how a failed scenario is skipped) integrate
    over an empty interval: gradient 0, ok, no accepted steps."""
    _, empty = lqr_passes
    g, ok, (acc, _) = empty[name]
    np.testing.assert_array_equal(g, 0.0)
    assert ok.all()
    np.testing.assert_array_equal(acc, 0)


def test_dense_state_equals_evaluate(lqr_passes):
    """dense_state(sol, t) is diffrax's sol.evaluate(t) at random t inside the span (rtol 1e-13)."""
    full, _ = lqr_passes
    assert full["dense"].shape == (3, N_T, 3)
    np.testing.assert_allclose(full["dense"], full["evaluate"], rtol=1e-13, atol=1e-15)


# ------------------------------------------------------ step accounting (pendulum)


@pytest.mark.slow
def test_forward_grid_takes_no_step_longer_than_a_forward_step(pendulum_default, pendulum_p):
    """At default tolerances on the pendulum the forward-grid pass never crosses a forward grid
    point, so its accepted steps are at least the forward solve's accepted steps (each scenario)."""
    prob = pendulum_default.problem
    x0s, rs, ths = prob.scenario_arrays()
    rtol, atol = prob.solver.rtol, prob.solver.atol

    @jax.jit
    def run(p):
        def one(x0, r, th):
            fwd = solve_forward(prob, p, x0, r, th, dense=True)
            _, _, ok, (acc, _) = forward_grid_backward(Backward(prob, p, r, th, jnp.asarray(prob.t_span[1]), rtol, atol), fwd)
            return status_of(fwd), fwd.stats["num_accepted_steps"], ok, acc

        return jax.vmap(one)(x0s, rs, ths)

    status, fwd_acc, ok, bwd_acc = (np.asarray(a) for a in run(jnp.asarray(pendulum_p)))
    np.testing.assert_array_equal(status, OK)
    assert ok.all() and np.all(fwd_acc >= 5)
    assert np.all(bwd_acc >= fwd_acc), (bwd_acc, fwd_acc)
