"""ctpg.signoff.simulation: save grid, closed-loop histories against closed forms, early stops, plant parameters."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sla

from conftest import LQR
from ctpg.model.policies import Constant, Linear
from ctpg.model.problem import Cost, FunctionPlant, Problem, SolverSettings, StateBounds
from ctpg.model.scenarios import Scenarios
from ctpg.model.structures import StaticFeedback
from ctpg.signoff.simulation import save_times, simulate
from ctpg.solve.forward import LEFT_VALID_REGION, OK, solve_forward
from ctpg.systems.linear import closed_form_cost
from ctpg.systems.pendulum import pendulum_problem

TS = np.linspace(0.0, LQR["T"], 21)  # a short save grid for the LQR runs (spacing 0.1)
ACL = LQR["A"] + LQR["B"] @ LQR["W0"]


def test_save_times_default_spacing(lqr_tight):
    """t_span (0, 2), save_dt 1e-2 (default): 201 points 0, 0.01, ..., 2."""
    ts = save_times(lqr_tight.problem)
    assert ts.shape == (201,) and ts[0] == 0.0 and ts[-1] == 2.0
    np.testing.assert_allclose(np.diff(ts), 1e-2, rtol=1e-12)


def test_save_times_rounds_the_count():
    """save_dt 0.3 on (0, 1): round(1 / 0.3) = 3 intervals, so 4 points spaced 1/3 ending at t_f."""
    prob = lqr_problem_like(T=1.0, save_dt=0.3)
    ts = save_times(prob)
    np.testing.assert_allclose(ts, [0.0, 1 / 3, 2 / 3, 1.0], rtol=1e-15, atol=1e-15)


def lqr_problem_like(T, save_dt):
    from ctpg.systems.linear import lqr_problem

    kw = {k: LQR[k] for k in ("A", "B", "Q", "R", "S", "W0", "x0s")}
    prob = lqr_problem(**kw, T=T)
    return prob.with_(solver=SolverSettings(rtol=1e-8, atol=1e-10, save_dt=save_dt))


@pytest.fixture(scope="module")
def lqr_sim(lqr_tight):
    return simulate(lqr_tight.problem, None, ts=TS)


def test_lqr_state_history_is_the_matrix_exponential(lqr_sim):
    """x(t) = expm(A_cl t) x0 at every save time (rtol 1e-7 at solver rtol 1e-10)."""
    for j, x0 in enumerate(LQR["x0s"]):
        exact = np.stack([sla.expm(ACL * t) @ x0 for t in TS])
        np.testing.assert_allclose(lqr_sim.x[j], exact, rtol=1e-7, atol=1e-10)


def test_lqr_signals(lqr_sim):
    """u = W x, K = W x (the Linear policy's output is the input u), y = x, L = x'Qx + u'Ru,
    r = the scenario reference (0); shapes (N, T, .)."""
    tr = lqr_sim
    W = LQR["W0"]
    assert tr.x.shape == (3, 21, 2) and tr.u.shape == (3, 21, 1) and tr.L.shape == (3, 21) and tr.xc.shape == (3, 21, 0)
    np.testing.assert_allclose(tr.u, tr.x @ W.T, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(tr.K, tr.x @ W.T, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(tr.y, tr.x, rtol=0, atol=0)
    L = np.einsum("ntk,kl,ntl->nt", tr.x, LQR["Q"], tr.x) + np.einsum("ntk,kl,ntl->nt", tr.u, LQR["R"], tr.u)
    np.testing.assert_allclose(tr.L, L, rtol=1e-13, atol=1e-15)
    np.testing.assert_array_equal(tr.r, 0.0)
    np.testing.assert_array_equal(tr.t, TS)


def test_lqr_inputs_are_the_static_feedback_inputs(lqr_sim):
    """StaticFeedback's policy inputs are y (= x for the linear plant)."""
    np.testing.assert_array_equal(lqr_sim.inputs, lqr_sim.y)


def test_lqr_cost_status_and_end(lqr_sim):
    """cost = closed_form_cost (rel 1e-8), every status OK, t_end = T, final_state = expm(A_cl T) x0."""
    for j, x0 in enumerate(LQR["x0s"]):
        exact = closed_form_cost(LQR["A"], LQR["B"], LQR["W0"], LQR["Q"], LQR["R"], LQR["S"], LQR["T"], x0)
        assert lqr_sim.cost[j] == pytest.approx(exact, rel=1e-8)
        np.testing.assert_allclose(lqr_sim.final_state[j], sla.expm(ACL * LQR["T"]) @ x0, rtol=1e-8, atol=1e-12)
    np.testing.assert_array_equal(lqr_sim.status, OK)
    np.testing.assert_array_equal(lqr_sim.t_end, LQR["T"])


def test_fixed_policy_module_is_used(lqr_tight):
    """simulate(problem, None, policy=Constant([-0.7])): K = u = -0.7 at every point and the state is
    that of the affine system x' = A x - 0.7 B, i.e. expm([[A, -0.7 B], [0, 0]] t) [x0; 1] (rtol 1e-7)."""
    k = -0.7
    tr = simulate(lqr_tight.problem, None, policy=Constant([k]), ts=TS)
    np.testing.assert_array_equal(tr.K, k)
    np.testing.assert_array_equal(tr.u, k)
    M = np.zeros((3, 3))
    M[:2, :2], M[:2, 2:] = LQR["A"], k * LQR["B"]
    for j, x0 in enumerate(LQR["x0s"]):
        exact = np.stack([(sla.expm(M * t) @ np.append(x0, 1.0))[:2] for t in TS])
        np.testing.assert_allclose(tr.x[j], exact, rtol=1e-7, atol=1e-10)


# ------------------------------------------------------------ early stop

# ctpg bug: with saved times ``ts`` and a validity-event stop, diffrax writes the stop point into
# the save slot after the last save time reached and leaves the rest, the final (``t1``) slot
# included, at inf; ``solve_forward``'s "the final point is always saved (sol.ys[-1])" then fails
# and ``simulate`` (always called with ts) reports t_end = cost = final_state = inf for the stopped
# scenario and keeps the stop state at the next save time (mislabelled) instead of NaN.
def _stop_problem():
    """x' = x with |x| <= 5 over [0, 2]: from x0 = 1 it leaves at t* = ln 5 ~ 1.609; from 0.1 it
    stays (0.1 e^2 < 5)."""
    plant = FunctionPlant(lambda t, x, u: x + u, lambda t, x: x, n_x=1, n_u=1)
    return Problem(
        plant,
        StaticFeedback(1),
        Linear(jnp.array([[0.0]])),
        Cost(lambda t, x, xc, y, u, r: x[0] ** 2),
        Scenarios(np.array([[1.0], [0.1]]), np.zeros((2, 1))),
        t_span=(0.0, 2.0),
        solver=SolverSettings(rtol=1e-8, atol=1e-10),
        valid=StateBounds((-5.0,), (5.0,)),
    )


@pytest.fixture(scope="module")
def stopped():
    """The simulation on a 0.05 grid, and the stop time of the same solve without saved times
    (solve_forward's sol.ts[-1], the end of the step on which the state left the box)."""
    prob = _stop_problem()
    x0s, rs, ths = prob.scenario_arrays()
    t_stop = float(jax.jit(lambda p: solve_forward(prob, p, x0s[0], rs[0], ths[0]).ts[-1])(prob.p0))
    assert np.log(5.0) <= t_stop < 2.0
    return simulate(prob, None, ts=np.linspace(0.0, 2.0, 41)), t_stop


def test_stopped_scenario_status(stopped):
    """status [LEFT_VALID_REGION, OK]; the scenario that stays in the box ends at T with x = 0.1 e^t."""
    tr, _ = stopped
    np.testing.assert_array_equal(tr.status, [LEFT_VALID_REGION, OK])
    assert tr.t_end[1] == 2.0
    np.testing.assert_allclose(tr.x[1, :, 0], 0.1 * np.exp(tr.t), rtol=1e-7)


def test_stopped_scenario_end_time_and_final_state(stopped):
    """t_end = the stop time of the solve without saved times (rel 1e-8: here two scenarios run under
    vmap, there one alone; observed 1.4e-10), and the final state the exact e^{t_end} (rel 1e-7)."""
    tr, t_stop = stopped
    assert tr.t_end[0] == pytest.approx(t_stop, rel=1e-8)
    assert tr.final_state[0, 0] == pytest.approx(np.exp(t_stop), rel=1e-7)


def test_stopped_scenario_cost_is_the_integral_up_to_the_stop(stopped):
    """Unpenalised cost of the stopped scenario: int_0^{t_stop} e^{2t} dt = (e^{2 t_stop} - 1)/2 (rel 1e-7),
    no terminal cost (there is none here anyway)."""
    tr, t_stop = stopped
    assert tr.cost[0] == pytest.approx((np.exp(2 * t_stop) - 1) / 2, rel=1e-7)


def test_stopped_scenario_is_nan_after_its_stop(stopped):
    """Save points t <= t_stop are finite and equal x0 e^t (rtol 1e-7); every later point is NaN in
    every signal."""
    tr, t_stop = stopped
    before = tr.t <= t_stop
    assert before.sum() >= 30 and (~before).sum() >= 5  # t_stop ~ 1.6-1.7 on a 0.05 grid
    np.testing.assert_allclose(tr.x[0, before, 0], np.exp(tr.t[before]), rtol=1e-7)
    for name in ("x", "y", "K", "u", "inputs", "L"):
        v = getattr(tr, name)[0]
        assert np.all(np.isfinite(v[before])), name
        assert np.all(np.isnan(v[~before])), name


# ------------------------------------------------------------ plant parameters

PEND_TS = np.linspace(0.0, 2.0, 41)
G = 9.81  # Pendulum defaults: g = 9.81, l = 1, m = 1


@pytest.fixture(scope="module")
def pendulum_sims():
    """One initial angle 0.3, reference 0; damping scale 1 and 3, and the problem without plant_params."""
    kw = dict(theta0=(0.3,), theta_ref=(0.0,), rtol=1e-10, atol=1e-12)
    with_params = pendulum_problem(**kw, plant_params={"damping_scale": [1.0, 3.0]})
    assert with_params.theta.tolist() == [[1.0, 1.0], [1.0, 3.0]]
    nominal = pendulum_problem(**kw)
    return simulate(with_params, None, ts=PEND_TS), simulate(nominal, None, ts=PEND_TS)


@pytest.mark.slow
def test_nominal_parameter_scenario_matches_the_problem_without_parameters(pendulum_sims):
    """damping_scale 1 is the nominal plant: its history equals the parameter-free problem's (rtol 1e-12)."""
    tr, nominal = pendulum_sims
    for name in ("x", "xc", "K", "u", "L"):
        np.testing.assert_allclose(getattr(tr, name)[0], getattr(nominal, name)[0], rtol=1e-12, atol=1e-14, err_msg=name)
    assert tr.cost[0] == pytest.approx(nominal.cost[0], rel=1e-12)


def test_more_damping_decays_faster(pendulum_sims):
    """The mean of E = omega^2/2 + g (1 - cos theta) over t in [1, 2] is lower with damping x3.
    A run (rtol 1e-10) gives 0.0208 against 0.0259, a ratio of 0.80; the bound 0.9 leaves a margin."""
    tr, _ = pendulum_sims
    E = 0.5 * tr.x[:, :, 1] ** 2 + G * (1.0 - np.cos(tr.x[:, :, 0]))
    late = PEND_TS >= 1.0
    e1, e3 = E[0, late].mean(), E[1, late].mean()
    assert e3 < 0.9 * e1
    # and identical at t = 0 (same initial state)
    assert E[0, 0] == E[1, 0] == pytest.approx(G * (1 - np.cos(0.3)), rel=1e-14)


def test_pid_inputs_along_the_trajectory(pendulum_sims):
    """PID's default policy inputs along the history: [r - theta, theta, omega]."""
    tr, _ = pendulum_sims
    np.testing.assert_allclose(tr.inputs[:, :, 0], tr.r[:, :, 0] - tr.x[:, :, 0], rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(tr.inputs[:, :, 1:], tr.x, rtol=0, atol=0)
