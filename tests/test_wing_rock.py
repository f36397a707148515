"""ctpg.systems.wing_rock: the closed-form linear case, and gradients through CompositeAdaptive."""

import dataclasses

import numpy as np
import pytest

from conftest import check_against_direct_and_fd
from ctpg.runs.config import method_class
from ctpg.solve.ensemble import Ensemble
from ctpg.solve.gradients import Direct, Interpolating
from ctpg.systems.linear import closed_form_cost
from ctpg.systems.wing_rock import PARAM_NAMES, Design, regressor, true_theta, wing_rock_problem

ZERO_W = {k: [0.0] for k in PARAM_NAMES}


def test_regressor_by_hand():
    """Phi(-0.5, 2) = [1, -0.5, 2, 0.5*2, 2*2, -0.125]."""
    np.testing.assert_allclose(np.asarray(regressor(np.array([-0.5, 2.0]))), [1, -0.5, 2, 1, 4, -0.125], rtol=1e-15)


def test_baseline_reaches_the_reference_model():
    """A + B K_x^T = A_ref and the Lyapunov matrix solves A_ref^T P + P A_ref = -I."""
    d = Design()
    np.testing.assert_allclose(d.A + np.outer(d.B, d.K_x), d.A_ref, atol=1e-15)
    np.testing.assert_allclose(d.A_ref.T @ d.P + d.P @ d.A_ref, -np.eye(2), atol=1e-12)


def test_theta_zero_baseline_is_the_closed_form_linear_quadratic_cost():
    """W = 0, no noise, r = 0, baseline (no adaptation): x' = A_ref x, x_ref = 0, u = K_x^T x, so
    J(x0) = x0^T [P + e^{A_ref^T T}(0 - P) e^{A_ref T}] x0 with A_ref^T P + P A_ref = -(Q + w_u K_x K_x^T)
    (Q = diag(1, 0.1)); rtol 1e-10 solves, agreement 1e-8."""
    prob = wing_rock_problem(policy="baseline", phi0=[0.3, -0.5], amplitude=[0.0], plant_params=ZERO_W, T=3.0,
                             noise=0.0, reg=0.0, rtol=1e-10, atol=1e-12, w_u=0.05)
    res = Ensemble(prob, Interpolating(), devices=1).cost(prob.p0)
    d = Design()
    exact = [closed_form_cost(d.A, d.B[:, None], d.K_x[None], np.diag([1.0, 0.1]), np.array([[0.05]]), np.zeros((2, 2)), 3.0,
                              [phi0, 0.0]) for phi0 in (0.3, -0.5)]
    np.testing.assert_allclose(np.asarray(res.per_scenario.cost), exact, rtol=1e-8)


@pytest.fixture(scope="module")
def small():
    """One scenario (w_p = 1.2), T = 1 s, NN-scheduled filter and composite gain (3 -> 2 tanh -> 2), no noise."""
    prob = wing_rock_problem(policy="nn", phi0=[0.4], amplitude=[0.3], plant_params={"w_p": [1.2]}, T=1.0,
                             noise=0.0, hidden=2, rtol=1e-9, atol=1e-11)
    prob = prob.with_(solver=dataclasses.replace(prob.solver, max_steps=400))
    p = np.asarray(prob.p0) + 0.3 * np.random.default_rng(0).standard_normal(prob.n_params)
    return prob, p, Ensemble(prob, Direct(), devices=1)(p)


@pytest.mark.slow
def test_composite_gradient_matches_direct_and_finite_differences(small):
    """Interpolating against direct (J 1e-9, gradient 1e-5) and a fourth-order directional difference (1e-6)."""
    prob, p, ref = small
    check_against_direct_and_fd(prob, p, ref, j_rtol=1e-9, g_rtol=1e-5, g_atol=1e-9, fd_rtol=1e-6, seed=2)


@pytest.mark.slow
@pytest.mark.parametrize("name, rtol", [("backsolve", 1e-4)])
def test_composite_gradient_other_methods(small, name, rtol):
    """Backsolve agrees with direct to its solve tolerance (quadrature and Euler left out for test time: they
    passed at 1e-5 on the LPV problem and 2 % here when checked by hand, see docs/examples/wing_rock.md)."""
    prob, p, ref = small
    res = Ensemble(prob, method_class(name)(), devices=1)(p)
    assert res.n_failed == 0
    g, g_ref = np.asarray(res.grad), np.asarray(ref.grad)
    assert np.linalg.norm(g - g_ref) <= rtol * np.linalg.norm(g_ref)


def test_true_theta_is_the_matched_parameter():
    """theta = W / L_delta per scenario."""
    prob = wing_rock_problem(policy="baseline", phi0=[0.0], amplitude=[0.2], plant_params={"w_p": [0.6, 1.2]})
    np.testing.assert_allclose(true_theta(prob)[:, 2], [0.2, 0.4], rtol=1e-14)


def test_shipped_cases_build():
    """ctpg train wing_rock: default (NN, 3 -> 8 -> 2: 50 parameters), constant (2), baseline (2, Gamma = 0);
    16 scenarios (phi0 x amplitude x w_p x w_bias), each with its own W."""
    from ctpg.runs import config

    probs = {c: config.build_problem(config.load("wing_rock", c)) for c in ("default", "constant", "baseline")}
    assert [p.n_params for p in probs.values()] == [50, 2, 2]
    prob = probs["default"]
    assert len(prob.scenarios) == 16 and prob.theta.shape == (16, 6)
    assert sorted(set(prob.theta[:, 2])) == [0.6918, 1.2] and sorted(set(prob.theta[:, 0])) == [-0.4, 0.8]
    K = probs["default"].policy_at(prob.p0)(np.zeros(3))
    np.testing.assert_allclose(np.asarray(K), [2.0, 1.0], rtol=1e-12)  # both bounded policies start at (lam0, gamma0)


@pytest.mark.slow
def test_frozen_estimate_operating_points_are_equilibria_with_the_jacobian_poles():
    """ctpg analyse on wing rock: at phi_ref = 20 deg, W = 1.5 W_0, t = T/2 (no noise, constant gains) the trim is
    x = x_ref = (phi_ref, 0), theta_hat = W / L_delta, the whole closed-loop rate (theta_hat's included) < 1e-12;
    the frozen linearisation's poles (theta_hat held) are the eigenvalues of jacfwd of problem.closed_loop over the
    kept states (1e-9), and the aileron loop is stable with PM > 30 deg."""
    import jax
    import jax.numpy as jnp

    from ctpg.signoff.margins import margins
    from ctpg.signoff.operating_points import operating_points
    from ctpg.solve.linearise import linearise
    from ctpg.systems import wing_rock
    from ctpg.systems.wing_rock import HOLD, N_THETA, W_NOMINAL, WingRockTrimError

    prob = wing_rock_problem(policy="constant", noise=0.0, lam0=5.0, gamma0=2.0, phi0=[0.0], amplitude=[0.2],
                             plant_params={"w_p": [0.6918, 1.2]})  # scenarios with two W: the plant takes the point's W
    pts = operating_points(wing_rock.SYSTEM, prob, prob.p0, {"phi_ref_deg": [-10.0, 20.0], "scale": [1.5], "t_over_T": [0.5]})
    assert pts.converged.all() and np.all(pts.residual < 1e-12) and pts.hold == HOLD
    s, r, W, t = pts.s[1], pts.r[1], pts.theta[1], pts.t[1]
    phi = np.radians(20.0)
    np.testing.assert_allclose(s[[0, 1, N_THETA + 2, N_THETA + 3]], [phi, 0.0, phi, 0.0], atol=1e-12)
    np.testing.assert_allclose(s[2 : 2 + N_THETA], 1.5 * np.asarray(W_NOMINAL) / 3.0, rtol=1e-14)
    np.testing.assert_allclose(np.asarray(prob.reference(t, jnp.asarray(r))), [phi], rtol=1e-12)
    f = lambda s: prob.closed_loop(t, s, prob.p0, jnp.asarray(r), jnp.asarray(W))[0]
    assert np.max(np.abs(np.asarray(f(jnp.asarray(s))))) < 1e-12
    kept = np.r_[0:2, 2 + N_THETA : prob.n_s]
    J = np.asarray(jax.jacfwd(f)(jnp.asarray(s)))[np.ix_(kept, kept)]
    lin = linearise(prob, prob.p0, t, s, r, W, hold=pts.hold)
    np.testing.assert_allclose(np.sort_complex(lin.closed_loop.poles()), np.sort_complex(np.linalg.eigvals(J)), rtol=1e-9, atol=1e-10)
    assert np.max(np.real(lin.closed_loop.poles())) < 0 and margins(lin.loop_at_input(0)).pm_deg > 30.0
    with pytest.raises(WingRockTrimError, match="grid.scale: must be > 0"):
        operating_points(wing_rock.SYSTEM, prob, prob.p0, {"scale": [0.0, 1.0]})
    with pytest.raises(WingRockTrimError, match="grid.scale: the problem's scenarios share one W"):
        operating_points(wing_rock.SYSTEM, wing_rock_problem(policy="constant"), prob.p0, {"scale": [1.5]})
