"""Requirements at frozen operating points (ctpg.model.requirements, ctpg.solve.requirements) and
their tuning (ctpg.optimise.constrained), on a plant whose answers are known.

The plant is the lag ``P = 1/(s + 1)^3`` under ``u = k (r - y)``: the loop ``L = k P`` has its
closed-loop poles at ``-1 + k^(1/3) e^(+-i pi/3)`` and ``-1 - k^(1/3)`` and goes unstable at ``k = 8``.
The tracking cost alone wants ``k* = 4.75``; a margin or pole requirement stops ``k`` below that.
"""

import math

import control
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize as so

import ctpg
from ctpg.model.policies import Bounded, Constant
from ctpg.model.requirements import RequirementError, disk_for, disk_gain_phase
from ctpg.solve.requirements import evaluate_requirements
from ctpg.systems.linear import LinearPlant

A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, -3.0, -3.0]])
B = np.array([[0.0], [0.0], [1.0]])
LO, HI = 0.01, 7.9
POINT = ctpg.OperatingPoints(t=[0.0], s=[[0.0, 0.0, 0.0]], r=[[0.0]])
STRUCTURE = ctpg.FunctionStructure(
    n_xc=0, n_gains=1, policy_inputs_fn=lambda t, xc, y, r: jnp.zeros(1, y.dtype),
    dynamics_fn=lambda t, xc, y, r, K: jnp.zeros(0, y.dtype), control_fn=lambda t, xc, y, r, K: jnp.stack([K[0] * (r[0] - y[0])]))
PHASES = (ctpg.BFGS(iterations=60),)


def gain(p):
    return LO + (HI - LO) / (1 + math.exp(-float(np.ravel(p)[0])))


def lag(k0, requirements=()):
    policy = Bounded(Constant(jnp.array([math.log((k0 - LO) / (HI - k0))])), (LO,), (HI,))  # the gain starts at k0
    return ctpg.Problem(plant=LinearPlant(A, B), structure=STRUCTURE, policy=policy,
                        cost=ctpg.Cost(running=lambda t, x, xc, y, u, r: (x[0] - r[0]) ** 2 + 1e-3 * u[0] ** 2),
                        scenarios=ctpg.Scenarios(np.zeros((1, 3)), np.ones((1, 1))), t_span=(0.0, 30.0),
                        solver=ctpg.SolverSettings(rtol=1e-8, atol=1e-10), requirements=requirements)


def control_alpha(k, skew=0.0):
    """python-control's disk margins of ``L = k/(s + 1)^3`` on a fine grid around its peak (0.1 to 10 rad/s)."""
    return control.disk_margins(control.tf([k], [1, 3, 3, 1]), np.logspace(-1, 1, 20001), skew=skew)


@pytest.fixture(scope="module")
def free():
    return ctpg.tune(lag(1.0), phases=PHASES)


# ---------------------------------------------------------------- the disk
def test_the_disk_for_a_gain_and_phase_margin():
    G = 10 ** (6 / 20)
    assert disk_for(6.0, 30.0) == pytest.approx(2 * (G - 1) / (G + 1), rel=1e-14)  # 6 dB is the harder of the two
    assert disk_for(1.0, 45.0) == pytest.approx(2 * math.tan(math.radians(22.5)), rel=1e-14)
    for skew in (-0.4, 0.0, 0.5):
        a = disk_for(6.0, 30.0, skew)
        g_min, gm, pm = disk_gain_phase(a, skew)
        assert min(20 * math.log10(gm) - 6.0, pm - 30.0) == pytest.approx(0.0, abs=1e-9)  # the smallest that meets both
        assert g_min < 1 < gm


@pytest.mark.parametrize("k", [0.5, 1.0, 2.0, 4.0, 7.0])
@pytest.mark.parametrize("skew", [0.0, 0.5])
def test_disk_margin_and_poles_match_python_control_and_finite_differences(k, skew):
    pr = lag(k, (ctpg.Margins(6.0, 30.0, skew=skew, at=POINT), ctpg.Poles(max_real=-0.3, min_damping=0.4, at=POINT)))
    margins, poles = evaluate_requirements(pr, pr.p0)
    dm, dgm, dpm = control_alpha(k, skew)
    # control's grid can only miss the peak (2e4 points): its margin is never below the refined one
    assert margins.measures["alpha"][0] == pytest.approx(dm, rel=1e-4) and margins.measures["alpha"][0] <= dm * (1 + 1e-12)
    _, gm, pm = disk_gain_phase(margins.measures["alpha"][0], skew)
    assert 20 * math.log10(gm) == pytest.approx(dgm, abs=0.05) and pm == pytest.approx(dpm, abs=0.1)
    lam = control.feedback(control.tf([k], [1, 3, 3, 1])).poles()
    assert margins.measures["abscissa"][0] == pytest.approx(np.max(lam.real), abs=1e-10)
    assert margins.c[0, 0] == pytest.approx(np.max(lam.real) + 1e-3, abs=1e-10)
    assert margins.c[0, 1] == pytest.approx(disk_for(6.0, 30.0, skew) - dm, abs=1e-6)
    zeta = -lam.real / np.abs(lam)
    np.testing.assert_allclose(poles.c[0], [np.max(lam.real) + 0.3, 0.4 - np.min(zeta)], atol=1e-10)
    h = 1e-6
    for req, up, down in zip((margins, poles), evaluate_requirements(pr, pr.p0 + h), evaluate_requirements(pr, pr.p0 - h)):
        np.testing.assert_allclose(req.jac[..., 0], (up.c - down.c) / (2 * h), rtol=1e-5, atol=1e-8)


def test_bad_requirements_are_named():
    with pytest.raises(RequirementError, match="Margins.pm_deg: must lie in \\(0, 90\\) deg"):
        ctpg.Margins(6.0, 95.0, at=POINT)
    with pytest.raises(RequirementError, match="Margins.at: must be a ctpg.OperatingPoints"):
        ctpg.Margins(6.0, 30.0, at={"h": [1.0]})
    with pytest.raises(RequirementError, match="Margins.gm_db: needs one value or 1 values"):
        ctpg.Margins([6.0, 7.0], 30.0, at=POINT)
    with pytest.raises(RequirementError, match="Poles.max_real/min_damping/max_frequency: give at least one"):
        ctpg.Poles(at=POINT)
    with pytest.raises(ctpg.ProblemError, match="requirements\\[0\\].at.s: needs n_x \\+ n_xc = 3 entries"):
        lag(1.0, (ctpg.Margins(6.0, 30.0, at=ctpg.OperatingPoints(t=[0.0], s=[[0.0, 0.0]], r=[[0.0]])),))
    with pytest.raises(ctpg.ProblemError, match="requirements\\[0\\].channel: must be a plant input index below n_u = 1"):
        lag(1.0, (ctpg.Margins(6.0, 30.0, at=POINT, channel=1),))
    with pytest.raises(RequirementError, match="two are named 'm'"):
        lag(1.0, (ctpg.Margins(6.0, 30.0, at=POINT, name="m"), ctpg.Poles(max_real=0.0, at=POINT, name="m")))


def test_bounds_vary_over_the_points():
    pts = ctpg.OperatingPoints(t=[0.0, 0.0], s=np.zeros((2, 3)), r=np.zeros((2, 1)), coords={"q": np.array([1.0, 2.0])})
    by_fn = ctpg.Margins(lambda c: 4.0 + 2.0 * c["q"], 30.0, at=pts)
    by_array = ctpg.Margins(np.array([6.0, 8.0]), 30.0, at=pts)
    np.testing.assert_array_equal(by_fn.alpha_required, [disk_for(6.0, 30.0), disk_for(8.0, 30.0)])
    np.testing.assert_array_equal(by_fn.alpha_required, by_array.alpha_required)
    pr = lag(2.0, (by_fn, ctpg.Poles(max_real=-0.3, at=pts)))
    margins, poles = evaluate_requirements(pr, pr.p0)  # two points: one row each, their own bound
    assert margins.c.shape == (2, 2) and margins.jac.shape == (2, 2, 1) and poles.c.shape == (2, 1)
    np.testing.assert_array_equal(margins.measures["alpha"][0], margins.measures["alpha"][1])
    np.testing.assert_allclose(margins.c[:, 1], by_fn.alpha_required - margins.measures["alpha"], rtol=1e-14)


# ---------------------------------------------------------------- tuning with them
def test_unconstrained_optimum(free):
    assert gain(free.p_final) == pytest.approx(4.75, abs=0.01) and free.stop_reasons == ["bfgs: gradient tolerance"]


@pytest.mark.parametrize("start", [1.0, 5.0])  # 5.0: beyond k*, violating the requirement
def test_a_hard_gain_margin_stops_the_gain_at_the_bound_python_control_gives(start):
    a_req = disk_for(8.0, 30.0)
    k_max = so.brentq(lambda k: control_alpha(k)[0] - a_req, 0.5, 7.0, xtol=1e-12)
    res = ctpg.tune(lag(start, (ctpg.Margins(8.0, 30.0, at=POINT),)), phases=PHASES)
    assert gain(res.p_final) == pytest.approx(k_max, rel=1e-5)
    last = res.history[-1]
    assert last.extra["margins_violations"] == 0 and last.extra["margins_worst"] <= 1e-6 and last.extra["infeasible"] <= 1e-6
    assert res.J_final == pytest.approx(last.extra["cost"]) and res.state.multipliers.lam[0][0, 1] > 0  # the disk is active
    assert res.state.multipliers.lam[0][0, 0] == 0.0  # stability is not
    assert gain(res.p_best) == pytest.approx(k_max, rel=1e-5)


def test_an_inactive_hard_requirement_leaves_the_optimum_where_it_was(free):
    res = ctpg.tune(lag(1.0, (ctpg.Margins(1.5, 10.0, at=POINT),)), phases=PHASES)  # k* = 4.75 meets 1.5 dB / 10 deg
    np.testing.assert_array_equal(res.p_final, free.p_final)
    assert [r.J for r in res.history] == [r.J for r in free.history] and res.state.multipliers.round == 1


def test_a_hard_pole_requirement_stops_the_gain_where_the_poles_reach_the_bound():
    res = ctpg.tune(lag(5.0, (ctpg.Poles(max_real=-0.3, at=POINT),)), phases=PHASES)  # -1 + k^(1/3)/2 <= -0.3
    assert gain(res.p_final) == pytest.approx(1.4**3, rel=1e-5)


def test_a_soft_requirement_is_a_weighted_penalty(free):
    req = ctpg.Margins(8.0, 30.0, at=POINT, hard=False, weight=50.0)
    pr = lag(5.0, (req,))
    ev = ctpg.ensemble_evaluator(ctpg.Ensemble(pr))
    from ctpg.optimise.constrained import RequirementsEvaluator

    merit = RequirementsEvaluator(ev, pr)(np.asarray(pr.p0))
    (v,) = evaluate_requirements(pr, pr.p0)
    assert merit.J == pytest.approx(ev(np.asarray(pr.p0)).J + 50.0 * np.sum(np.maximum(v.c, 0) ** 2), rel=1e-12)
    res = ctpg.tune(pr, phases=PHASES)
    assert 1.85 < gain(res.p_final) < gain(free.p_final)  # a compromise, between the bound and k*
