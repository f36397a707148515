"""The robustness of time-domain requirements and its gradient (ctpg.solve.robustness).

Known answers on ``u = k (r - x_1)`` and ``1 / (s (s + a))`` with a unit step from rest
(:func:`ctpg.systems.linear.second_order_problem`): the overshoot ``exp(-pi zeta / sqrt(1 - zeta^2))``
at the peak time ``pi / w_d``, ``max |u| = k`` at ``t = 0``, the step response in closed form for
rise and settling; gradients against central differences, against discretise-then-optimise through
diffrax (a second method) and against the closed form's derivative; the robustness against rtamt,
an established STL monitor, on the same sampled signals.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import rtamt
import scipy.optimize as so

import ctpg
from ctpg.errors import ProblemError
from ctpg.solve.costate import dense_state
from ctpg.solve.forward import LEFT_VALID_REGION, OK, solve_forward
from ctpg.solve.requirements import evaluate_requirements
from ctpg.solve.robustness import ensemble_robustness, margin, scenario_robustness
from ctpg.systems.linear import (
    SECOND_ORDER_GAIN_BOUNDS,
    second_order_overshoot,
    second_order_parameters,
    second_order_problem,
    second_order_step,
)

K = 2.0  # zeta = 1 / (2 sqrt 2) = 0.354 at a = 1: overshoot 30.5 %
A = (0.5, 1.0, 2.0)  # one scenario each
x1 = lambda t, x, xc, y, u, r: x[0]
u0 = lambda t, x, xc, y, u, r: u[0]
REQS = (
    ctpg.overshoot(x1, max_fraction=0.1),
    ctpg.magnitude(u0, max_abs=1.5, name="u_max"),
    ctpg.rise(x1, by=1.0),
    ctpg.settling(x1, after=5.0, band=0.05),
    ctpg.Eventually(x1, lower=0.5, upper=0.7, during=(0.2, None), name="visit"),  # an inner band, reached on the way up
    ctpg.Always(x1, upper=lambda r, theta: 1.2 + 0.1 * theta[0], where=lambda r, theta: theta[0] >= 1.0, name="scheduled"),
)


@functools.cache
def problem():
    return second_order_problem(K, a=np.array(A), requirements=REQS)


def robustness(k: float = K, grad: str | None = "p"):
    return ensemble_robustness(problem(), second_order_parameters(k), grad=grad)


def peak_deviation(k: float, a: float, after: float, T: float = 40.0) -> float:
    """``max_{t >= after} |x_1(t) - 1|`` of the closed-form step response (fine grid, then refined)."""
    ts = np.linspace(after, T, 400001)
    dev = np.abs(second_order_step(ts, k, a) - 1)
    i = int(np.argmax(dev))
    if i == 0:
        return float(dev[0])
    res = so.minimize_scalar(lambda t: -abs(second_order_step(t, k, a) - 1), bounds=(ts[i - 1], ts[min(i + 1, ts.size - 1)]),
                             method="bounded", options={"xatol": 1e-12})
    return float(-res.fun)


@pytest.mark.slow
def test_the_robustness_of_each_kind_is_the_closed_form_and_its_time_the_extremum():
    res = robustness()
    rho, t_star = np.asarray(res.rho), np.asarray(res.t_star)
    assert np.all(np.asarray(res.status) == OK)
    for j, a in enumerate(A):
        w, zeta = math.sqrt(K), a / (2 * math.sqrt(K))
        t_peak = math.pi / (w * math.sqrt(1 - zeta**2))
        assert rho[j, 0] == pytest.approx(0.1 - second_order_overshoot(K, a), abs=1e-7)  # overshoot
        assert t_star[j, 0] == pytest.approx(t_peak, abs=1e-4)
        assert rho[j, 1] == pytest.approx(1.5 - K, abs=1e-12) and t_star[j, 1] == pytest.approx(0.0, abs=1e-8)  # |u| <= 1.5
        assert rho[j, 2] == pytest.approx(second_order_step(1.0, K, a) - 0.9, abs=1e-7)  # rise: x_1(1) - 0.9, rising
        assert t_star[j, 2] == pytest.approx(1.0, abs=1e-8)
        assert rho[j, 3] == pytest.approx(0.05 - peak_deviation(K, a, 5.0), abs=1e-7)  # settling after 5 s
        # eventually in [0.5, 0.7] after 0.2 s: the margin peaks where x_1 = 0.6, at the middle of the band
        assert rho[j, 4] == pytest.approx(0.1, abs=1e-7)
        assert second_order_step(t_star[j, 4], K, a) == pytest.approx(0.6, abs=1e-6)
        assert rho[j, 5] == pytest.approx(0.2 + 0.1 * a - second_order_overshoot(K, a), abs=1e-7)  # bound from theta
    assert np.asarray(res.covered)[:, 5].tolist() == [False, True, True]  # where: a >= 1
    assert np.asarray(res.covered)[:, :5].all()


@pytest.mark.slow
def test_the_gradient_matches_central_differences_the_closed_form_and_discretise_then_optimise():
    p = second_order_parameters(K)
    g = np.asarray(robustness().grad)[..., 0]  # (scenario, requirement)
    h = 1e-5
    fd = (np.asarray(robustness(_gain(p + h)).rho) - np.asarray(robustness(_gain(p - h)).rho)) / (2 * h)  # one compiled function
    # the values are accurate to ~1e-10 (rtol 1e-8), so a difference quotient with h = 1e-5 to ~1e-6
    smooth = [i for i, req in enumerate(REQS) if req.name != "visit"]
    np.testing.assert_allclose(g[:, smooth], fd[:, smooth], rtol=2e-6, atol=1e-6)
    # at the Eventually band's kink the value is found to ~1e-10, so its difference quotient is ~1e-5 noise about 0
    np.testing.assert_allclose(fd[:, 4], 0.0, atol=5e-5)
    # the closed form: d/dp (0.1 - overshoot(k(p))) and d/dp (1.5 - k(p))
    lo, hi = SECOND_ORDER_GAIN_BOUNDS
    dk_dp = (K - lo) * (hi - K) / (hi - lo)
    for j, a in enumerate(A):
        d_os = (second_order_overshoot(K + 1e-6, a) - second_order_overshoot(K - 1e-6, a)) / 2e-6
        assert g[j, 0] == pytest.approx(-d_os * dk_dp, rel=1e-6)
        assert g[j, 1] == pytest.approx(-dk_dp, rel=1e-9)
    # a second method: reverse mode through the adaptive solve to the extremum's time (diffrax's
    # RecursiveCheckpointAdjoint), the time held, as the envelope theorem holds it; not for the
    # Eventually band's kink ("visit"), where the envelope theorem does not apply (its gradient is 0 above)
    pr, res = problem(), robustness()
    data = pr.scenario_arrays()
    assert np.all(g[:, 4] == 0.0)  # half the band's width while x_1 crosses its middle

    def rhos(p_, x0, r, theta, t_star):
        order = jnp.argsort(t_star)  # saved times must increase
        sol = solve_forward(pr, p_, x0, r, theta, ts=t_star[order])
        s_at = sol.ys[:-1][jnp.argsort(order), : pr.n_s]
        return jnp.stack([margin(pr, REQS[i], t_star[i], s_at[i], p_, r, theta) for i in smooth])

    direct = jax.jit(jax.vmap(jax.jacrev(rhos), in_axes=(None, 0, 0, 0, 0)))(jnp.asarray(p), *data, res.t_star[:, smooth])
    np.testing.assert_allclose(g[:, smooth], np.asarray(direct)[..., 0], rtol=1e-5, atol=1e-8)


def _gain(p: np.ndarray) -> float:
    lo, hi = SECOND_ORDER_GAIN_BOUNDS
    return lo + (hi - lo) / (1 + math.exp(-float(p[0])))


@pytest.mark.slow
def test_the_derivatives_in_the_scenario_match_central_differences():
    pr = second_order_problem(K, a=np.array(A), requirements=REQS[:1] + REQS[5:]).with_varying_theta()
    p = jnp.asarray(pr.p0)
    x0, r, theta = (np.asarray(a) for a in pr.scenario_arrays())
    fn = jax.jit(lambda x0_, r_, th_: scenario_robustness(pr, pr.requirements, p, x0_, r_, th_, grad="scenario"))
    out = fn(x0[1], r[1], theta[1])
    h = 1e-5
    for what, arg in (("d_x0", 0), ("d_r", 1), ("d_theta", 2)):
        base = [x0[1], r[1], theta[1]]
        got = np.asarray(getattr(out, what))
        for e in range(base[arg].size):
            plus, minus = [b.copy() for b in base], [b.copy() for b in base]
            plus[arg][e] += h
            minus[arg][e] -= h
            fd = (np.asarray(fn(*plus).rho) - np.asarray(fn(*minus).rho)) / (2 * h)
            np.testing.assert_allclose(got[:, e], fd, rtol=1e-5, atol=1e-7, err_msg=f"{what}[{e}]")
    # the overshoot falls with the damping a: d rho / d a > 0 (both requirements, a = 1 covered by the second)
    assert np.all(np.asarray(out.d_theta)[:, 0] > 0)


@pytest.mark.slow
def test_a_diverging_scenario_is_not_measured_and_counts_as_violated():
    pr = second_order_problem(0.2, a=np.array([1.0, -1.0]), requirements=REQS[:1])  # a = -1, k = 0.2: s^2 - s + 0.2 is unstable
    res = ensemble_robustness(pr, pr.p0, grad="p")
    assert np.asarray(res.status).tolist() == [OK, LEFT_VALID_REGION]
    assert np.isfinite(res.rho[0, 0]) and np.isnan(res.rho[1, 0]) and float(res.grad[1, 0, 0]) == 0.0
    (v,) = evaluate_requirements(pr, pr.p0)
    assert v.violations == 1 and v.counted()[0][1, 0] > 0 and v.worst == math.inf


@pytest.mark.slow
def test_a_requirement_without_a_gradient_keeps_its_robustness_and_spares_the_others():
    """``x_1 >= -1`` on a signal whose derivative is NaN (a custom JVP; m_s is not finite), added to the
    six requirements: its robustness is still 1, at t = 0, but its gradient is not computed (grad_ok
    false, a zero derivative), and its constraint is judged by that robustness (it holds); the six beside
    it keep the values and gradients they have without it (the joint backward solve's steps differ slightly)."""

    @jax.custom_jvp
    def no_derivative(v):
        return v

    no_derivative.defjvp(lambda primals, tangents: (primals[0], jnp.nan * tangents[0]))
    absx = ctpg.Always(lambda t, x, xc, y, u, r: no_derivative(x[0]), lower=-1.0, name="abs")
    both = second_order_problem(K, a=np.array(A), requirements=(*REQS, absx))
    res, alone = ensemble_robustness(both, second_order_parameters(K), grad="p"), robustness()
    ok = np.asarray(res.grad_ok)
    assert ok[:, :6].all() and not ok[:, 6].any()
    np.testing.assert_allclose(res.rho[:, 6], 1.0, atol=1e-9)
    np.testing.assert_allclose(res.t_star[:, 6], 0.0, atol=1e-6)
    np.testing.assert_allclose(res.rho[:, :6], alone.rho, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(res.grad[:, :6], alone.grad, rtol=1e-6, atol=1e-9)
    assert np.all(np.asarray(res.grad[:, 6]) == 0.0)
    *_, ab = evaluate_requirements(both, second_order_parameters(K))
    assert ab.violations == 0 and ab.worst == pytest.approx(-1.0, abs=1e-9) and not ab.measures["grad_ok"].any()
    np.testing.assert_allclose(ab.measures["robustness"], 1.0, atol=1e-9)
    assert np.all(ab.jac == 0.0)


@pytest.mark.slow
def test_the_robustness_agrees_with_rtamt_on_the_same_sampled_signals():
    """rtamt's discrete-time monitor on x_1 sampled every 10 ms from the same dense solution: its
    robustness is that of the samples, so it may exceed the dense one (an ``always`` extremum
    between samples) by at most the signal's change over a sample, and equals ours to that."""
    pr, res = problem(), robustness()
    x0, r, theta = pr.scenario_arrays()
    dt = 1e-2
    ts = np.arange(0.0, 40.0 + dt / 2, dt)
    for j, a in list(enumerate(A))[1:2]:  # a = 1 (rtamt's monitor takes ~0.3 ms a sample)
        fwd = solve_forward(pr, jnp.asarray(pr.p0), x0[j], r[j], theta[j], dense=True)
        x = np.asarray(jax.vmap(functools.partial(dense_state, fwd))(jnp.asarray(ts)))[:, 0]
        specs = {0: f"always[0:40](x <= {1.1})", 2: "eventually[0:1](x >= 0.9)", 3: "always[5:40]((x <= 1.05) and (x >= 0.95))",
                 4: "eventually[0.2:40]((x >= 0.5) and (x <= 0.7))"}
        for i, text in specs.items():
            spec = rtamt.StlDiscreteTimeSpecification()
            spec.declare_var("x", "float")
            spec.spec = text
            spec.set_sampling_period(dt, "s", dt / 10)
            spec.parse()
            theirs = spec.evaluate({"time": ts.tolist(), "x": x.tolist()})[0][1]
            ours = float(res.rho[j, i])
            step = float(np.max(np.abs(np.diff(x))))
            assert abs(theirs - ours) <= step, (a, text, theirs, ours)
            if REQS[i].quantifier == "always":
                assert theirs >= ours - 1e-9  # samples never see a lower minimum than the dense solution
            else:
                assert theirs <= ours + 1e-9


def test_bad_windows_and_signals_are_refused_naming_the_requirement():
    with pytest.raises(ProblemError, match=r"requirements\[0\]: .*during: \(5, 50\) must lie in the horizon"):
        second_order_problem(1.0, requirements=(ctpg.Always(x1, upper=1.0, during=(5.0, 50.0)),))
    with pytest.raises(ProblemError, match=r"requirements\[1\]\.signal: must give one value per time, got shape \(2,\)"):
        second_order_problem(1.0, requirements=(REQS[0], ctpg.Always(lambda t, x, xc, y, u, r: x, upper=1.0)))
    with pytest.raises(ProblemError, match=r"requirements\[0\]\.upper: evaluating it failed"):
        second_order_problem(1.0, requirements=(ctpg.Always(x1, upper=lambda r, theta: r["a"]),))
