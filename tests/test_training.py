"""Two-phase optimisation: finds the LQR gain, records, resumes exactly, rejects failures."""

import pickle

import numpy as np
import pytest

from ctpg.ensemble import Ensemble
from ctpg.systems.linear import lqr_gain, lqr_problem
from ctpg.training import BFGS, Adam, Evaluation, ensemble_evaluator, optimise

A = np.array([[0.0, 1.0], [0.0, 0.0]])  # double integrator
B = np.array([[0.0], [1.0]])
Q, R = np.eye(2), np.eye(1)
W_STAR, P_ARE = lqr_gain(A, B, Q, R)  # [-1, -sqrt(3)]
PHASES = [Adam(learning_rate=0.05, iterations=60), BFGS(iterations=60, initial_step_norm=1e-2)]


@pytest.fixture(scope="module")
def lqr_eval():
    # terminal cost x^T P_are x makes the fixed gain W* optimal for every x0 over [0, T]
    prob = lqr_problem(A, B, Q, R, P_ARE, np.array([[-0.5, -0.5]]), np.eye(2), T=2.0, rtol=1e-9, atol=1e-11)
    return prob, ensemble_evaluator(Ensemble(prob))


@pytest.fixture(scope="module")
def full_run(lqr_eval):
    prob, ev = lqr_eval
    seen = []
    res = optimise(ev, np.asarray(prob.p0), PHASES, callback=lambda rec, st: seen.append(rec.iteration))
    return res, seen


def test_two_phase_finds_the_lqr_gain(full_run):
    res, seen = full_run
    np.testing.assert_allclose(res.p_best, W_STAR.ravel(), atol=1e-5)
    assert res.J_best == pytest.approx(np.trace(P_ARE) / 2, rel=1e-7)  # mean of x0^T P x0 over e1, e2
    assert res.stop_reasons[0] == "adam: iteration cap"
    assert res.stop_reasons[1] in ("bfgs: gradient tolerance", "bfgs: cost stagnation")
    assert seen == list(range(len(res.history)))


def test_every_iteration_is_recorded(full_run):
    res, _ = full_run
    h = res.history
    assert h[0].phase == "init" and [r.phase for r in h[1:61]] == ["adam"] * 60
    assert all(r.phase == "bfgs" for r in h[61:])
    assert all(r.n_failed == 0 and r.fwd_steps > 0 and r.bwd_steps > 0 and r.evals >= 1 for r in h)
    assert all(b.wall_s >= a.wall_s for a, b in zip(h, h[1:]))
    bfgs_J = [r.J for r in h[60:]]
    assert all(b <= a for a, b in zip(bfgs_J, bfgs_J[1:]))  # Wolfe steps only decrease J


def test_first_bfgs_step_has_the_initial_step_norm(lqr_eval):
    prob, ev = lqr_eval
    points = []

    def logged(p):
        points.append(np.array(p))
        return ev(p)

    p0 = np.asarray(prob.p0)
    res = optimise(logged, p0, [BFGS(iterations=1, initial_step_norm=1e-3)])
    assert res.history[1].phase == "bfgs"
    # H0 = (1e-3 / ||g0||_inf) I: the line search's first trial point is 1e-3 away (inf-norm),
    # along -g0; the Wolfe search may then extend the step
    g0 = ev(p0).grad
    trial = points[1] - p0
    assert np.max(np.abs(trial)) == pytest.approx(1e-3, rel=1e-9)
    np.testing.assert_allclose(trial, -1e-3 * g0 / np.max(np.abs(g0)), rtol=1e-9)


def test_either_phase_can_be_skipped(lqr_eval):
    prob, ev = lqr_eval
    only_bfgs = optimise(ev, np.asarray(prob.p0), [BFGS(iterations=60, initial_step_norm=1e-2)])
    np.testing.assert_allclose(only_bfgs.p_best, W_STAR.ravel(), atol=1e-5)
    only_adam = optimise(ev, np.asarray(prob.p0), [Adam(iterations=5)])
    assert len(only_adam.history) == 6 and only_adam.J_best < only_adam.history[0].J


@pytest.mark.parametrize("stop_at", [25, 63])  # inside Adam, inside BFGS
def test_interrupted_and_resumed_run_has_the_same_history(lqr_eval, full_run, stop_at):
    prob, ev = lqr_eval
    part = optimise(ev, np.asarray(prob.p0), PHASES, callback=lambda rec, st: rec.iteration == stop_at)
    assert len(part.history) == stop_at + 1
    state = pickle.loads(pickle.dumps(part.state))  # as a checkpoint file would
    rest = optimise(ev, None, PHASES, state=state)
    full, _ = full_run
    assert [r.J for r in rest.history] == [r.J for r in full.history]
    assert [r.phase for r in rest.history] == [r.phase for r in full.history]
    np.testing.assert_array_equal(rest.p_final, full.p_final)


def test_ctrl_c_stops_cleanly_with_a_consistent_state(lqr_eval, full_run):
    prob, ev = lqr_eval

    def cb(rec, st):
        if rec.iteration == 10:
            raise KeyboardInterrupt

    part = optimise(ev, np.asarray(prob.p0), PHASES, callback=cb)
    assert part.interrupted and len(part.history) == 11
    rest = optimise(ev, None, PHASES, state=part.state)
    assert [r.J for r in rest.history] == [r.J for r in full_run[0].history]


def fenced_quadratic(p):
    """J = (p0 - 3)^2 + p1^2, but every p0 > 1 'fails' one scenario (penalty, zero gradient)."""
    if p[0] > 1.0:
        return Evaluation(J=100.0, grad=np.zeros(2), n_failed=1)
    return Evaluation(J=(p[0] - 3.0) ** 2 + p[1] ** 2, grad=np.array([2 * (p[0] - 3.0), 2 * p[1]]))


def test_adam_backtracks_steps_that_add_failures():
    res = optimise(fenced_quadratic, np.array([0.95, 0.5]), [Adam(learning_rate=0.1, iterations=5)])
    first = res.history[1]
    assert first.n_failed == 0 and first.evals == 2  # 0.95 + 0.1 fails, the halved step does not
    assert res.state.p[0] <= 1.0 or res.history[-1].n_failed == 1  # a failure is never silent


def test_bfgs_rejects_trial_points_with_failures():
    res = optimise(fenced_quadratic, np.array([0.0, 0.5]), [BFGS(iterations=30, initial_step_norm=0.5)])
    assert all(r.n_failed == 0 for r in res.history)
    assert res.p_best[0] <= 1.0


def test_bad_phase_settings():
    with pytest.raises(ValueError, match="adam.learning_rate: must be > 0"):
        Adam(learning_rate=0.0)
    with pytest.raises(ValueError, match="initial_step_norm"):
        BFGS(initial_step_norm=-1.0)
    with pytest.raises(TypeError, match="unknown optimiser phase"):
        optimise(fenced_quadratic, np.zeros(2), ["sgd"])


def test_slope_search_uses_the_gradient_where_the_cost_is_noisy():
    from ctpg.training import _slope_search

    phase = BFGS()

    def ev(z, noise=0.0, fail_beyond=np.inf):
        a = float(z[0])
        return Evaluation(J=(a - 2.0) ** 2 + noise, grad=np.array([2 * (a - 2.0)]), n_failed=int(a > fail_beyond))

    x, d = np.zeros(1), np.ones(1)
    a = _slope_search(phase, ev, x, d, ev(x))
    assert 0 < a < 4 and abs(2 * (a - 2.0)) <= phase.c2 * 4.0
    # a cost rise within noise_rtol |J| is accepted (the slope is trusted) ...
    e0 = ev(x)
    a = _slope_search(phase, lambda z: ev(z, noise=4.0 - (float(z[0]) - 2) ** 2 + 1e-6 * (z[0] > 0)), x, d, e0)
    assert a is not None
    # ... a larger one is not, nor a step into failures
    assert _slope_search(phase, lambda z: ev(z, noise=4.0 - (float(z[0]) - 2) ** 2 + 1e-3 * (z[0] > 0)), x, d, e0) is None
    a = _slope_search(phase, lambda z: ev(z, fail_beyond=0.5), x, d, e0)
    assert a is not None and a <= 0.5
