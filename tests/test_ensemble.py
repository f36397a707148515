"""Ensemble mean, failure handling and parameter checks."""

import jax.numpy as jnp
import numpy as np
import pytest

from conftest import xla_flags
from ctpg.model.policies import Linear
from ctpg.model.problem import Cost, FunctionPlant, Problem, SolverSettings, StateBounds
from ctpg.model.regularisers import L2Regulariser
from ctpg.model.scenarios import Scenarios
from ctpg.model.structures import StaticFeedback
from ctpg.runs.config import method_class
from ctpg.solve.ensemble import Ensemble, ParameterError
from ctpg.solve.forward import LEFT_VALID_REGION, OK

PENALTY = 50.0
REG = 0.1


def blowup_problem(x0s, bound=1e3):
    """``x' = x^2 + u``, ``u = w x``: from x0 = 2 the state escapes in finite time."""
    plant = FunctionPlant(lambda t, x, u: x**2 + u, lambda t, x: x, n_x=1, n_u=1)
    return Problem(
        plant,
        StaticFeedback(1),
        Linear(jnp.array([[-0.5]])),
        Cost(lambda t, x, xc, y, u, r: x[0] ** 2 + u[0] ** 2, None, L2Regulariser(REG)),
        Scenarios(np.array(x0s, float)[:, None], np.zeros((len(x0s), 1))),
        t_span=(0.0, 3.0),
        solver=SolverSettings(rtol=1e-8, atol=1e-10, max_steps=4096),
        valid=StateBounds((-bound,), (bound,)),
        failure_cost=PENALTY,
    )


@pytest.fixture(scope="module")
def with_and_without():
    """The ensemble with the diverging scenario (x0 = 2) and, as the healthy reference, the same
    size with it replaced by another healthy one (x0 = 0.3): the scenarios are the compiled
    program's arguments, so the reference is the same program (a compile-cache hit, not a compile)."""
    return blowup_problem([0.2, 2.0, -0.5]), blowup_problem([0.2, -0.5, 0.3])


@pytest.mark.slow
@pytest.mark.parametrize("name", ["interpolating", "quadrature", "backsolve", "direct", "euler"])
def test_diverging_scenario_is_cut_off_penalised_and_counted(with_and_without, name):
    full, healthy = with_and_without
    p = full.p0
    a = Ensemble(full, method_class(name)())(p)
    b = Ensemble(healthy, method_class(name)())(p)
    ps = a.per_scenario
    assert a.n_failed == 1
    assert np.asarray(ps.status).tolist() == [OK, LEFT_VALID_REGION, OK]
    # cut off early: at the escape (t ~ 0.57 s), far from t_f = 3 s and from max_steps
    assert float(ps.t_end[1]) < 0.6
    assert int(ps.fwd_accepted[1] + ps.fwd_rejected[1]) < 0.2 * full.solver.max_steps
    assert float(ps.cost[1]) == PENALTY and np.all(np.asarray(ps.grad[1]) == 0.0)
    assert np.all(np.isfinite(np.asarray(a.grad))) and np.isfinite(float(a.J))
    # the rest of the ensemble is unaffected: same per-scenario costs and gradients as in the healthy one
    bs = b.per_scenario
    assert b.n_failed == 0
    np.testing.assert_allclose(np.asarray(ps.cost)[[0, 2]], np.asarray(bs.cost)[[0, 1]], rtol=1e-12)
    np.testing.assert_allclose(np.asarray(ps.grad)[[0, 2]], np.asarray(bs.grad)[[0, 1]], rtol=1e-12)
    # and the means: (sum of healthy)/3 + penalty/3 + R, gradient (sum of healthy)/3 + dR, the healthy
    # costs and gradients from the other ensemble (whose own mean is checked the same way)
    w = float(np.asarray(p)[0])
    dR = 2 * REG * w
    assert float(b.grad[0]) == pytest.approx(float(np.sum(np.asarray(bs.grad)[:, 0])) / 3 + dR, rel=1e-12)
    assert float(b.J) == pytest.approx(float(np.sum(np.asarray(bs.cost))) / 3 + REG * w**2, rel=1e-12)
    g_healthy_sum = float(np.sum(np.asarray(bs.grad)[:2, 0]))
    assert float(a.grad[0]) == pytest.approx(g_healthy_sum / 3 + dR, rel=1e-12)
    J_healthy_sum = float(np.sum(np.asarray(bs.cost)[:2]))
    assert float(a.J) == pytest.approx((J_healthy_sum + PENALTY) / 3 + REG * w**2, rel=1e-12)


@pytest.mark.slow
def test_step_size_collapse_is_a_reported_failure():
    """A vector field that turns NaN inside the valid region: steps collapse -> failed, finite."""
    plant = FunctionPlant(lambda t, x, u: jnp.where(x > 1.5, jnp.nan, 1.0) + 0 * u, lambda t, x: x, n_x=1, n_u=1)
    prob = Problem(
        plant, StaticFeedback(1), Linear(jnp.array([[0.1]])),
        Cost(lambda t, x, xc, y, u, r: x[0] ** 2),
        Scenarios(np.array([[0.0], [-5.0]]), np.zeros((2, 1))), t_span=(0.0, 3.0),
        solver=SolverSettings(rtol=1e-6, atol=1e-8, max_steps=500), valid=StateBounds((-10.0,), (10.0,)),
    )
    res = Ensemble(prob, method_class("interpolating")())(prob.p0)
    assert np.asarray(res.per_scenario.status)[0] != OK and np.asarray(res.per_scenario.status)[1] == OK
    assert np.isfinite(float(res.J)) and np.all(np.isfinite(np.asarray(res.grad)))
    assert int(res.per_scenario.fwd_accepted[0] + res.per_scenario.fwd_rejected[0]) < 500


def test_bad_parameters_are_refused(with_and_without):
    ens = Ensemble(with_and_without[1], method_class("interpolating")())
    with pytest.raises(ParameterError, match="shape"):
        ens(np.zeros(3))
    with pytest.raises(ParameterError, match="non-finite entries at index \\[0\\]"):
        ens(np.array([np.nan]))


@pytest.mark.slow
def test_float32_problem_stays_float32_with_x64_enabled():
    from ctpg.systems.linear import lqr_problem

    kw = dict(A=[[0.0, 1.0], [-1.0, -0.5]], B=[[0.0], [1.0]], Q=np.eye(2), R=np.eye(1), S=np.eye(2), x0s=[[1.0, 0.0]])
    p32 = lqr_problem(W0=jnp.array([[-0.5, -0.3]], jnp.float32), rtol=1e-4, atol=1e-6, **kw)
    p64 = lqr_problem(W0=np.array([[-0.5, -0.3]]), rtol=1e-4, atol=1e-6, **kw)
    r32, r64 = Ensemble(p32, method_class("interpolating")())(p32.p0), Ensemble(p64, method_class("interpolating")())(p64.p0)
    assert r32.J.dtype == jnp.float32 and r32.grad.dtype == jnp.float32
    assert float(r32.J) == pytest.approx(float(r64.J), rel=1e-4)
    np.testing.assert_allclose(np.asarray(r32.grad), np.asarray(r64.grad), rtol=1e-3)


@pytest.mark.slow
def test_partial_failure_gradient_keeps_the_cost_up_to_the_cut_off():
    """failure_gradient="partial": penalty + int_0^t_e L, with that integral's gradient (t_e held)."""
    full = blowup_problem([0.2, 2.0, -0.5], bound=5.0).with_(failure_gradient="partial")
    res = Ensemble(full, method_class("interpolating")())(full.p0)
    ps = res.per_scenario
    assert res.n_failed == 1 and int(ps.status[1]) == LEFT_VALID_REGION
    t_e = float(ps.t_end[1])
    assert float(ps.cost[1]) == pytest.approx(PENALTY + float(ps.raw_cost[1]), rel=1e-12)
    # the same scenario integrated over [0, t_e] without a bound: its cost and gradient
    cut = blowup_problem([2.0], bound=50.0).with_(t_span=(0.0, t_e))
    ref = Ensemble(cut, method_class("interpolating")())(cut.p0).per_scenario
    assert int(ref.status[0]) == OK
    assert float(ps.raw_cost[1]) == pytest.approx(float(ref.cost[0]), rel=1e-6)
    np.testing.assert_allclose(np.asarray(ps.grad[1]), np.asarray(ref.grad[0]), rtol=1e-5)
    # the healthy scenarios are untouched by the mode
    zero = Ensemble(blowup_problem([0.2, 2.0, -0.5], bound=5.0), method_class("interpolating")())(full.p0).per_scenario
    np.testing.assert_allclose(np.asarray(ps.grad)[[0, 2]], np.asarray(zero.grad)[[0, 2]], rtol=1e-12)
    with pytest.raises(Exception, match="Problem.failure_gradient: must be 'zero' or 'partial', got 'some'"):
        full.with_(failure_gradient="some")


@pytest.mark.slow
def test_scenarios_split_over_two_host_devices_give_the_same_result():
    """In a fresh process with two XLA host devices: sharded == single-device, padding included."""
    import os
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent(
        """
        import jax, numpy as np
        jax.config.update("jax_enable_x64", True)
        assert jax.device_count() == 2
        from ctpg.solve.ensemble import Ensemble
        from ctpg.runs.config import method_class
        from ctpg.systems.pendulum import pendulum_problem
        prob = pendulum_problem(rtol=1e-8, atol=1e-10)
        for sub in (prob, prob.with_(scenarios=prob.scenarios.subset([0, 1, 2, 3, 4]))):  # 6, then 5 (padded)
            a, b = Ensemble(sub, method_class("interpolating")()), Ensemble(sub, method_class("interpolating")(), devices=1)
            assert a.n_devices == 2 and b.n_devices == 1
            ra, rb = a(sub.p0), b(sub.p0)
            assert ra.per_scenario.cost.shape == (len(sub.scenarios),)
            np.testing.assert_allclose(np.asarray(ra.per_scenario.grad), np.asarray(rb.per_scenario.grad), rtol=1e-12, atol=1e-15)
            assert abs(float(ra.J) - float(rb.J)) <= 1e-12 * abs(float(rb.J))
        for name in ("direct", "euler"):  # not shardable: one device, and they still run
            e = Ensemble(prob, method_class(name)())
            assert e.n_devices == 1 and np.isfinite(float(e(prob.p0).J))
        print("ok")
        """
    )
    env = {**os.environ, "XLA_FLAGS": xla_flags(2)}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert res.returncode == 0 and "ok" in res.stdout, res.stderr[-2000:]
