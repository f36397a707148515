"""ctpg.systems.missile.lpv: the LPV autopilot's config cases, warm start and sparsity term (no solves)."""

import jax.numpy as jnp
import numpy as np
import pytest

from ctpg.runs import config
from ctpg.systems.missile import Y_AZ, Y_H, Y_MACH, Y_Q
from ctpg.systems.missile import lpv as missile_lpv


@pytest.fixture(scope="module")
def problems():
    return {case: config.build_problem(config.load("missile", case)) for case in ("lpv", "lpv_sparse")}


def test_lpv_case_starts_at_the_three_loop_autopilot(problems):
    """Warm start (K_A, K_I, K_R) = (1, 0.1, 1), s = sqrt(100 * 0.1 * 1) = sqrt(10): at any scheduling point
    x_1' = sqrt(10) (a_cmd - a_z)/100 + 0.1/sqrt(10) q, x_2' = -x_2 + 0.1 (a_cmd - a_z)/100,
    delta_c = sqrt(10) x_1 + 0.1 x_2 + q."""
    prob = problems["lpv"]
    s = np.sqrt(10.0)
    pol = prob.policy_at(prob.p0)
    for v in ([0.0, 2.0, 5000.0], [0.3, 2.8, 8000.0]):
        P = np.asarray(prob.structure.pi_matrix(pol(jnp.asarray(v))))
        expect = np.array([[0, 0, -s, 0.1 / s, s], [0, -1, -0.1, 0, 0.1], [s, 0.1, 0, 1, 0]])
        np.testing.assert_allclose(P, expect, rtol=1e-12, atol=1e-12)
    assert prob.structure.n_gains == 15 and prob.n_params == 3 * 10 + 10 + 10 * 10 + 10 + 10 * 15 + 15
    y = jnp.array([50.0, 0.2, 800.0, 0.0, 0.1, 2.5, 6000.0])
    xc, r = jnp.array([0.3, 0.5]), jnp.array([100.0, 60.0])
    K = pol(prob.structure.policy_inputs(0.0, xc, y, r))
    np.testing.assert_allclose(np.asarray(prob.structure.control(0.0, xc, y, r, K)), [s * 0.3 + 0.1 * 0.5 + 0.2], rtol=1e-12)
    np.testing.assert_allclose(np.asarray(prob.structure.policy_inputs(0.0, xc, y, r)), np.asarray(y)[[4, Y_MACH, Y_H]])
    assert Y_AZ == 0 and Y_Q == 1


def test_lpv_reference_and_cost_use_the_reference_model():
    """r(t) = [a_cmd, a_cmd (1 - e^{-t/0.2})]; L = 100 ((a_z - a_ref)/(1+|a_cmd|))^2 + ... with a_ref = r[1]."""
    r = missile_lpv.reference_with_model(jnp.asarray(0.2), jnp.array([50.0]))
    np.testing.assert_allclose(np.asarray(r), [50.0, 50.0 * (1 - np.exp(-1.0))], rtol=1e-14)
    x = jnp.zeros(7)
    y = jnp.array([40.0, 0, 800, 0, 0, 2, 6000])
    L = missile_lpv.running_cost(0.0, x, jnp.zeros(2), y, jnp.zeros(1), jnp.array([50.0, 30.0]))
    np.testing.assert_allclose(float(L), 100 * (10 / 51) ** 2, rtol=1e-14)


def test_lpv_sparse_adds_the_l1_output_term(problems):
    """lpv_sparse: R(p) - R_lpv(p) = 0.5 * mean over the 27 points of sum |Pi| / (ub - lb) (smoothed abs)."""
    a, b = problems["lpv"], problems["lpv_sparse"]
    p = a.p0
    K0 = np.asarray(missile_lpv.warm_start_pi(2, 1.0, 0.1, 1.0, coupling=0.1)).ravel()
    ub = np.maximum(4 * np.abs(K0), 2.0)
    eps = 1e-4
    expect = 0.5 * np.sum((np.sqrt(K0**2 + eps**2) - eps) / (2 * ub))
    np.testing.assert_allclose(float(b.cost.R(p)) - float(a.cost.R(p)), expect, rtol=1e-10)
    assert missile_lpv.l1_points().shape == (27, 3)


def test_unknown_structure_is_a_config_error():
    with pytest.raises(config.ConfigError, match="problem.structure: unknown structure 'pid'"):
        config.build_problem(config.load("missile", "lpv").replace(problem={"structure": "pid"}))
