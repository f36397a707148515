"""Anti-windup (ctpg.model.antiwindup): back-calculation's equation, known answers in closed loop, the
saturated step it exists for, the gradient through it against central differences, and the missile's
``[problem.actuator] anti_windup_gain``."""

from __future__ import annotations

import math
import re

import jax.numpy as jnp
import numpy as np
import pytest

from ctpg import BackCalculation
from ctpg.errors import StructureError
from ctpg.model.policies import Constant
from ctpg.model.problem import Cost, FunctionPlant, Problem, SolverSettings
from ctpg.model.scenarios import Scenarios
from ctpg.model.structures import PID
from ctpg.signoff.simulation import simulate
from ctpg.solve.ensemble import Ensemble
from ctpg.solve.gradients import Interpolating

LIMIT = 1.0


# ---------------------------------------------------------------- the equation
def test_inside_the_limit_the_rate_is_unchanged_and_beyond_it_it_is_the_back_calculation():
    bc = BackCalculation(limit=LIMIT, gain=4.0)
    for u in (-1.0, -0.999, 0.0, 0.5, 1.0):
        assert bc.rate(jnp.asarray(0.7), jnp.asarray(u), jnp.asarray(0.5)) == 0.7
    # beyond: e + k_t (sat(u) - u) / k_I = 0.7 + 4 (1 - 1.5) / 0.5
    assert float(bc.rate(jnp.asarray(0.7), jnp.asarray(1.5), jnp.asarray(0.5))) == pytest.approx(0.7 - 4.0, rel=1e-15)
    assert float(bc.rate(jnp.asarray(0.7), jnp.asarray(-1.5), jnp.asarray(0.5))) == pytest.approx(0.7 + 4.0, rel=1e-15)
    assert float(bc.rate(jnp.asarray(0.7), jnp.asarray(1.5), jnp.asarray(0.0))) == 0.7  # no integral action: off


@pytest.mark.parametrize("make, message", [
    (lambda: BackCalculation(limit=0.0, gain=1.0), r"BackCalculation.limit: must be a finite number > 0, got 0.0"),
    (lambda: BackCalculation(limit=1.0, gain=-2.0), r"BackCalculation.gain: must be a finite number > 0, got -2.0"),
    (lambda: BackCalculation(limit=math.inf, gain=1.0), r"BackCalculation.limit: must be a finite number > 0, got inf"),
])
def test_bad_fields_are_refused_by_name(make, message):
    with pytest.raises(StructureError, match=message):
        make()


def test_the_three_loop_autopilot_changes_only_beyond_the_fin_limit():
    """``dx_int/dt`` of the missile's autopilot with and without back-calculation: equal while
    ``|delta_c| <= limit``; beyond it, less by ``k_t (delta_c - limit) / K_I``."""
    from ctpg.systems.missile.autopilot import ThreeLoopAutopilot

    limit, gain = math.radians(30.0), 5.0
    plain, aw = ThreeLoopAutopilot(), ThreeLoopAutopilot(anti_windup=BackCalculation(limit=limit, gain=gain))
    y = jnp.array([10.0, 0.1, 900.0, 0.01, 0.05, 2.8, 6000.0])
    K, r = jnp.array([1.0, 0.1, 0.5]), jnp.array([20.0])
    for x_i, beyond in ((1.0, False), (5.0 + limit / 0.1, True)):
        xc = jnp.array([x_i, 15.0])
        d0, d1 = plain.dynamics(0.0, xc, y, r, K), aw.dynamics(0.0, xc, y, r, K)
        delta_c = float(plain.control(0.0, xc, y, r, K)[0])
        assert (abs(delta_c) > limit) == beyond
        want = float(d0[0]) - (gain * (delta_c - limit) / 0.1 if beyond else 0.0)
        assert float(d1[0]) == pytest.approx(want, rel=1e-14) and float(d1[1]) == float(d0[1])


# ------------------------------------------------ known answers in closed loop
KP, KI = 0.4, 0.5  # u = K_P e + K_I x_I reaches the limit 1 at t1 = (1 - K_P) / K_I = 1.2 s under e = 1
T1 = (LIMIT - KP) / KI


def pi_problem(anti_windup, plant: str, T: float = 6.0, step: float = 1.0) -> Problem:
    """PI control ``u = K_P e + K_I x_I`` (``PID`` with ``K_D = 0``) of a step; ``plant = "stuck"``:
    ``y = 0`` whatever ``u`` (the error stays the step); ``"integrator"``: ``x' = sat(u)``, an integrator
    behind a saturating actuator of the anti-windup's limit; ``"linear"``: ``x' = u``, no saturation."""
    dyn = {"stuck": lambda t, x, u: jnp.zeros(1, x.dtype),
           "integrator": lambda t, x, u: jnp.clip(u, -LIMIT, LIMIT).astype(x.dtype),
           "linear": lambda t, x, u: u.astype(x.dtype)}[plant]
    return Problem(plant=FunctionPlant(dyn, lambda t, x: jnp.stack([x[0], jnp.zeros((), x.dtype)]), n_x=1, n_u=1),
                   structure=PID(anti_windup=anti_windup), policy=Constant([KP, KI, 0.0]),
                   cost=Cost(running=lambda t, x, xc, y, u, r: (r[0] - x[0]) ** 2),
                   scenarios=Scenarios(np.zeros((1, 1)), np.full((1, 1), step)), t_span=(0.0, T),
                   solver=SolverSettings(rtol=1e-10, atol=1e-12, save_dt=0.01))


@pytest.mark.slow
def test_against_an_error_that_persists_the_integrator_follows_the_closed_form():
    """``e = 1`` throughout: windup ``x_I = t``; back-calculation ``x_I = t`` up to ``t1``, then
    ``x* - exp(-k_t (t - t1)) / k_t`` with ``x* = t1 + 1/k_t``, where ``u`` settles at ``limit + K_I / k_t``."""
    gain = 3.0
    windup = simulate(pi_problem(None, "stuck"), None)
    np.testing.assert_allclose(windup.xc[0, :, 0], windup.t, rtol=0, atol=1e-9)
    back = simulate(pi_problem(BackCalculation(limit=LIMIT, gain=gain), "stuck"), None)
    t, x_i = back.t, back.xc[0, :, 0]
    x_star = T1 + 1 / gain
    np.testing.assert_allclose(x_i, np.where(t < T1, t, x_star - np.exp(-gain * (t - T1)) / gain), rtol=0, atol=1e-7)
    assert KP + KI * x_i[-1] == pytest.approx(LIMIT + KI / gain, rel=1e-6)


def overshoot(anti_windup, plant: str = "integrator", step: float = 3.0) -> float:
    traj = simulate(pi_problem(anti_windup, plant, T=15.0, step=step), None)
    assert traj.status[0] == 0
    return float(np.max(traj.x[0, :, 0]) / step - 1.0)


@pytest.mark.slow
def test_on_a_saturated_step_back_calculation_removes_the_overshoot_windup_adds():
    """A step of 3 to an integrator behind the saturating actuator (``u`` starts at 1.2, beyond the limit 1):
    the integrator winds up and the overshoot grows beyond the unsaturated loop's (47 %, the same for any
    step: the loop is linear); back-calculation brings it below."""
    linear, windup = overshoot(None, "linear"), overshoot(None)
    back = overshoot(BackCalculation(limit=LIMIT, gain=2.0))
    assert linear == pytest.approx(0.4689, abs=1e-4)  # the zero of K_P s + K_I adds to the 40 % of zeta = 0.28
    # the values docs/fin-limits.md quotes (docs/fin-limits/antiwindup.py, the same loop at rtol 1e-10)
    assert windup == pytest.approx(0.6687, abs=1e-3) and back == pytest.approx(0.2909, abs=1e-3)


# ---------------------------------------------------------------- the gradient
@pytest.mark.slow
def test_the_gradient_through_the_back_calculation_matches_central_differences_and_discretise_then_optimise():
    """``dJ/dK`` of the saturated step at constant gains (the policy's parameters are the gains) by the
    interpolating adjoint, against central differences and against :class:`ctpg.solve.gradients.Direct`
    (autodiff through the solver's steps). The saturation's kinks (where ``u`` enters and leaves the limit,
    in the plant and in the back-calculation) make ``J`` smooth only piecewise in time: central differences
    with ``h`` from 1e-4 to 1e-6 spread by 1.7e-4 of the gradient, and the three methods agree to 2.5e-4
    (a missing or wrong anti-windup term in the adjoint would be an O(1) error)."""
    from ctpg.solve.gradients import Direct

    prob = pi_problem(BackCalculation(limit=LIMIT, gain=2.0), "integrator", T=8.0, step=3.0)
    p = np.asarray(prob.p0, float)
    ens = Ensemble(prob, Interpolating(), devices=1)
    grad = np.asarray(ens(p).grad, float)
    direct = np.asarray(Ensemble(prob, Direct(), devices=1)(p).grad, float)
    h = 1e-4
    fd = np.array([(float(ens(p + h * e).J) - float(ens(p - h * e).J)) / (2 * h) for e in np.eye(p.size)])
    np.testing.assert_allclose(grad, fd, rtol=2.5e-4, atol=1e-8)
    np.testing.assert_allclose(grad, direct, rtol=2.5e-4, atol=1e-8)
    assert np.all(np.abs(grad[:2]) > 1.0)  # the step is sensitive to K_P and K_I: not a check of zeros


# ---------------------------------------------------------------- the missile's config key
def test_the_actuator_table_gives_the_autopilot_back_calculation_at_the_deflection_limit():
    import ctpg.systems.missile as ms

    prob = ms.from_config(actuator={"max_deflection_deg": 30, "anti_windup_gain": 20.0})
    assert prob.structure.anti_windup == BackCalculation(limit=math.radians(30.0), gain=20.0)
    assert prob.plant.limits.max_deflection == pytest.approx(math.radians(30.0), rel=1e-15)
    assert ms.from_config(actuator={"max_deflection_deg": 30}).structure.anti_windup is None
    assert ms.from_config().structure.anti_windup is None  # the paper's autopilot


@pytest.mark.parametrize("table, structure, message", [
    ({"max_rate_deg_s": 500, "anti_windup_gain": 20.0}, "three_loop",
     "problem.actuator.anti_windup_gain: anti-windup acts at the deflection limit; give max_deflection_deg too"),
    ({"max_deflection_deg": 30, "anti_windup_gain": 0}, "three_loop",
     "problem.actuator.anti_windup_gain: must be a finite number > 0, got 0"),
    ({"max_deflection_deg": 30, "anti_windup_gain": "fast"}, "three_loop",
     "problem.actuator.anti_windup_gain: expected a number"),
    ({"max_deflection_deg": 30, "anti_windup_gain": 20.0}, "lpv",
     "problem.actuator.anti_windup_gain: only for the three-loop autopilot"),
])
def test_bad_anti_windup_keys_are_refused_by_name(table, structure, message):
    import ctpg.systems.missile as ms
    from ctpg.errors import ConfigError

    with pytest.raises(ConfigError, match="^" + re.escape(message)):
        ms.from_config(actuator=table, structure=structure)
