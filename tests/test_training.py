"""Two-phase optimisation: finds the LQR gain, records, resumes exactly, rejects failures."""

import dataclasses
import itertools
import pickle
import re

import equinox as eqx
import numpy as np
import pytest

from ctpg.optimise.minimise import ensemble_evaluator, minimise
from ctpg.optimise.phases import BFGS, AbstractPhase, Adam, Phase
from ctpg.optimise.records import Evaluation
from ctpg.solve.ensemble import Ensemble
from ctpg.systems.linear import lqr_gain, lqr_problem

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
    res = minimise(ev, np.asarray(prob.p0), PHASES, callback=lambda rec, st: seen.append(rec.iteration))
    return res, seen


def test_two_phase_finds_the_lqr_gain(full_run):
    res, seen = full_run
    np.testing.assert_allclose(res.params_best, W_STAR.ravel(), atol=1e-5)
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
    assert all(b.wall_s >= a.wall_s for a, b in itertools.pairwise(h))
    bfgs_J = [r.J for r in h[60:]]
    assert all(b <= a for a, b in itertools.pairwise(bfgs_J))  # Wolfe steps only decrease J


def test_first_bfgs_step_has_the_initial_step_norm(lqr_eval):
    prob, ev = lqr_eval
    points = []

    def logged(p):
        points.append(np.array(p))
        return ev(p)

    p0 = np.asarray(prob.p0)
    res = minimise(logged, p0, [BFGS(iterations=1, initial_step_norm=1e-3)])
    assert res.history[1].phase == "bfgs"
    # H0 = (1e-3 / ||g0||_inf) I: the line search's first trial point is 1e-3 away (inf-norm),
    # along -g0; the Wolfe search may then extend the step
    g0 = ev(p0).grad
    trial = points[1] - p0
    assert np.max(np.abs(trial)) == pytest.approx(1e-3, rel=1e-9)
    np.testing.assert_allclose(trial, -1e-3 * g0 / np.max(np.abs(g0)), rtol=1e-9)


def test_either_phase_can_be_skipped(lqr_eval):
    prob, ev = lqr_eval
    only_bfgs = minimise(ev, np.asarray(prob.p0), [BFGS(iterations=60, initial_step_norm=1e-2)])
    np.testing.assert_allclose(only_bfgs.params_best, W_STAR.ravel(), atol=1e-5)
    only_adam = minimise(ev, np.asarray(prob.p0), [Adam(iterations=5)])
    assert len(only_adam.history) == 6 and only_adam.J_best < only_adam.history[0].J


@pytest.mark.parametrize("stop_at", [25, 63])  # inside Adam, inside BFGS
def test_interrupted_and_resumed_run_has_the_same_history(lqr_eval, full_run, stop_at):
    prob, ev = lqr_eval
    part = minimise(ev, np.asarray(prob.p0), PHASES, callback=lambda rec, st: rec.iteration == stop_at)
    assert len(part.history) == stop_at + 1
    state = pickle.loads(pickle.dumps(part.state))  # as a checkpoint file would
    rest = minimise(ev, None, PHASES, state=state)
    full, _ = full_run
    assert [r.J for r in rest.history] == [r.J for r in full.history]
    assert [r.phase for r in rest.history] == [r.phase for r in full.history]
    np.testing.assert_array_equal(rest.params_final, full.params_final)


def test_ctrl_c_stops_cleanly_with_a_consistent_state(lqr_eval, full_run):
    prob, ev = lqr_eval

    def cb(rec, st):
        if rec.iteration == 10:
            raise KeyboardInterrupt

    part = minimise(ev, np.asarray(prob.p0), PHASES, callback=cb)
    assert part.interrupted and len(part.history) == 11
    rest = minimise(ev, None, PHASES, state=part.state)
    assert [r.J for r in rest.history] == [r.J for r in full_run[0].history]


def fenced_quadratic(p):
    """J = (p0 - 3)^2 + p1^2, but every p0 > 1 'fails' one scenario (penalty, zero gradient)."""
    if p[0] > 1.0:
        return Evaluation(J=100.0, grad=np.zeros(2), n_failed=1)
    return Evaluation(J=(p[0] - 3.0) ** 2 + p[1] ** 2, grad=np.array([2 * (p[0] - 3.0), 2 * p[1]]))


def test_adam_backtracks_steps_that_add_failures():
    iterates = []
    res = minimise(fenced_quadratic, np.array([0.95, 0.5]), [Adam(learning_rate=0.1, iterations=5)],
                   callback=lambda rec, st: iterates.append(st.p.copy()))
    h = res.history
    first = h[1]
    assert first.n_failed == 0 and first.evals == 2  # 0.95 + 0.1 fails, the halved step does not
    # Adam's first step is lr * sign(-g) = (+0.1, -0.1) (up to eps); the accepted iterate is half of it
    np.testing.assert_allclose(iterates[1], [1.0, 0.45], atol=1e-8)
    assert first.J == pytest.approx(2.0**2 + 0.45**2, rel=1e-8)
    # the second step (+0.09993, -0.09959: lr m_hat / sqrt(v_hat) after the gradients (-4.1, 1), (-4, 0.9))
    # fails at full and half length; with max_backtracks=1 the halved step is taken, and its record shows the failure
    second = h[2]
    assert (second.n_failed, second.J, second.evals) == (1, 100.0, 2)
    np.testing.assert_allclose(iterates[2], [1.049964, 0.400206], atol=1e-5)
    # from a failed iterate, a step that keeps one failure is no worse: taken without backtracking
    assert [(r.n_failed, r.J, r.evals) for r in h[3:]] == [(1, 100.0, 1)] * 3
    assert res.state.p[0] > 1.0 and res.state.ev.n_failed == 1  # a failure is never silent
    # the best iterate stays iterate 1 (fewer failures rank before a lower J; J(p0) = 4.4525 is higher)
    np.testing.assert_allclose(res.params_best, iterates[1], rtol=0, atol=0)
    assert (res.J_best, res.state.best_failed) == (first.J, 0)


def test_bfgs_rejects_trial_points_with_failures():
    res = minimise(fenced_quadratic, np.array([0.0, 0.5]), [BFGS(iterations=30, initial_step_norm=0.5)])
    assert all(r.n_failed == 0 for r in res.history)
    assert res.params_best[0] <= 1.0
    assert res.params_best[0] == pytest.approx(1.0, abs=1e-6)  # it goes right up to the fence


def test_bad_phase_settings():
    with pytest.raises(ValueError, match="adam.learning_rate: must be > 0"):
        Adam(learning_rate=0.0)
    with pytest.raises(ValueError, match="initial_step_norm"):
        BFGS(initial_step_norm=-1.0)
    with pytest.raises(TypeError, match="unknown optimiser phase"):
        minimise(fenced_quadratic, np.zeros(2), ["sgd"])


class NotAPhase:
    """Looks like a phase (a name, a run method) but is not an AbstractPhase."""

    name = "sgd"
    iterations = 3

    def run(self, drv):
        return "iteration cap"


@pytest.mark.parametrize("phase", [NotAPhase(), {"name": "adam"}, Adam])  # duck type, dict, the class itself
def test_optimise_refuses_what_is_not_a_phase(phase):
    def never(p):
        raise AssertionError("refused before anything is evaluated")

    with pytest.raises(TypeError, match=r"unknown optimiser phase .*: not a ctpg\.optimise\.phases\.AbstractPhase"):
        minimise(never, np.zeros(2), [Adam(iterations=1), phase])


BAD_SETTINGS = [
    (Adam, {"learning_rate": 0.0}, "adam.learning_rate: must be > 0, got 0.0"),
    (Adam, {"learning_rate": -0.01}, "adam.learning_rate: must be > 0, got -0.01"),
    (Adam, {"learning_rate": float("inf")}, "adam.learning_rate: must be finite, got inf"),
    (Adam, {"learning_rate": float("nan")}, "adam.learning_rate: must be > 0, got nan"),
    (Adam, {"eps": 0.0}, "adam.eps: must be > 0, got 0.0"),
    (Adam, {"b1": 1.0}, "adam.b1: must lie in [0, 1), got 1.0"),
    (Adam, {"b1": -0.1}, "adam.b1: must lie in [0, 1), got -0.1"),
    (Adam, {"b2": 1.0}, "adam.b2: must lie in [0, 1), got 1.0"),
    (Adam, {"iterations": -1}, "adam.iterations: must be >= 0, got -1"),
    (Adam, {"max_backtracks": -1}, "adam.max_backtracks: must be >= 0, got -1"),
    (Adam, {"clip_norm": -1.0}, "adam.clip_norm: must be >= 0 (0: no clipping), got -1.0"),
    (Adam, {"clip_norm": float("inf")}, "adam.clip_norm: must be finite, got inf"),
    (BFGS, {"initial_step_norm": 0.0}, "bfgs.initial_step_norm: must be > 0, got 0.0"),
    (BFGS, {"initial_step_norm": float("inf")}, "bfgs.initial_step_norm: must be finite, got inf"),
    (BFGS, {"gtol": 0.0}, "bfgs.gtol: must be > 0, got 0.0"),
    (BFGS, {"ftol": -1e-12}, "bfgs.ftol: must be >= 0, got -1e-12"),
    (BFGS, {"patience": 0}, "bfgs.patience: must be >= 1, got 0"),
    (BFGS, {"iterations": -1}, "bfgs.iterations: must be >= 0, got -1"),
    (BFGS, {"c1": 0.0}, "bfgs.c1: need 0 < c1 < c2 < 1, got (0.0, 0.9)"),
    (BFGS, {"c1": 0.9, "c2": 0.5}, "bfgs.c1: need 0 < c1 < c2 < 1, got (0.9, 0.5)"),
    (BFGS, {"c2": 1.0}, "bfgs.c1: need 0 < c1 < c2 < 1, got (0.0001, 1.0)"),
    (BFGS, {"noise_rtol": 1.0}, "bfgs.noise_rtol: must lie in [0, 1), got 1.0"),
    (BFGS, {"noise_rtol": -1e-4}, "bfgs.noise_rtol: must lie in [0, 1), got -0.0001"),
]


@pytest.mark.parametrize(("cls", "settings", "message"), BAD_SETTINGS, ids=[m.split(",")[0] for *_, m in BAD_SETTINGS])
def test_every_phase_rule_names_section_field_reason_and_value(cls, settings, message):
    with pytest.raises(ValueError) as info:
        cls(**settings)
    assert str(info.value) == message
    key, rest = message.split(": ", 1)
    assert (info.value.field, info.value.reason) == (key.split(".")[1], rest.split(", got")[0])  # for the config layer
    with pytest.raises(ValueError, match=re.escape(message)):  # dataclasses.replace checks too
        dataclasses.replace(cls(), **settings)


def test_phases_are_frozen_picklable_modules_with_a_class_name():
    assert (Adam.name, BFGS.name) == ("adam", "bfgs") and Adam().name == "adam"
    assert [f.name for f in dataclasses.fields(Adam)] == ["learning_rate", "b1", "b2", "eps", "iterations", "max_backtracks",
                                                         "batch", "batch_seed", "clip_norm"]
    assert [f.name for f in dataclasses.fields(BFGS)] == [
        "iterations", "initial_step_norm", "gtol", "ftol", "patience", "c1", "c2", "noise_rtol", "rescale"]
    assert Phase is AbstractPhase and isinstance(Adam(), AbstractPhase) and isinstance(BFGS(), eqx.Module)
    with pytest.raises(TypeError):
        AbstractPhase()  # abstract: no run, no name
    for ph in (Adam(learning_rate=0.05, iterations=60), BFGS(iterations=60, initial_step_norm=1e-2)):
        assert pickle.loads(pickle.dumps(ph)) == ph
        assert ph == dataclasses.replace(ph) and hash(ph) == hash(dataclasses.replace(ph))
        assert ph != dataclasses.replace(ph, iterations=7)
        with pytest.raises(dataclasses.FrozenInstanceError):
            ph.iterations = 7
    assert dataclasses.replace(Adam(), iterations=5).iterations == 5


def test_slope_search_uses_the_gradient_where_the_cost_is_noisy():
    from ctpg.optimise.phases import _slope_search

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


def test_stop_at_the_initial_point_is_not_the_end_and_phases_must_match():
    """A callback that stops at iteration 0 leaves the run unfinished (a resume continues it), a
    resume with other phases is refused, and a phase with 0 iterations takes no step."""
    A = np.diag([1.0, 3.0])

    def ev(p):
        return Evaluation(J=float(p @ A @ p), grad=2 * A @ p)

    phases = [Adam(iterations=3), BFGS(iterations=2)]
    first = minimise(ev, np.ones(2), phases, callback=lambda rec, st: True)
    assert len(first.history) == 1 and not first.state.done
    rest = minimise(ev, None, phases, state=first.state)
    full = minimise(ev, np.ones(2), phases)
    assert [r.J for r in rest.history] == [r.J for r in full.history] and rest.state.done
    with pytest.raises(ValueError, match=r"started with the phases \['adam', 'bfgs'\], not \['bfgs'\]"):
        minimise(ev, None, [BFGS(iterations=2)], state=first.state)
    none = minimise(ev, np.ones(2), [Adam(iterations=0), BFGS(iterations=2)])
    assert [r.phase for r in none.history] == ["init", "bfgs", "bfgs"]
    assert none.stop_reasons[0] == "adam: iteration cap"


def test_minibatch_adam_is_seeded_resumable_and_means_over_the_batch(lqr_eval):
    prob, ev = lqr_eval  # 2 scenarios, minibatches of 1: only the subset size compiles anew
    phases = [Adam(learning_rate=0.05, iterations=6, batch=1, batch_seed=3), BFGS(iterations=2, initial_step_norm=1e-2)]
    a = minimise(ev, np.asarray(prob.p0), phases)
    b = minimise(ev, np.asarray(prob.p0), phases)
    assert [r.J for r in a.history] == [r.J for r in b.history]
    # init, 6 minibatch steps, the last Adam iterate on every scenario, 2 BFGS steps
    assert [r.phase for r in a.history] == ["init"] + ["adam"] * 7 + ["bfgs"] * 2
    batches = [int(phases[0].minibatch(k, 2)[0]) for k in range(1, 7)]
    assert set(batches) == {0, 1}  # a fresh subset per iteration
    full = ev(np.asarray(prob.p0))
    sub = [ev(np.asarray(prob.p0), np.array([k])) for k in (0, 1)]
    assert sub[0].batch and not full.batch
    assert full.J == pytest.approx((sub[0].J + sub[1].J) / 2, rel=1e-12)  # the mean over the subset
    # the best iterate is chosen among whole-ensemble evaluations only
    assert a.J_best == min(r.J for i, r in enumerate(a.history) if r.phase != "adam" or i == 7)
    for stop_at in (3, 7):
        part = minimise(ev, np.asarray(prob.p0), phases, callback=lambda rec, st, k=stop_at: st.iteration >= k)
        rest = minimise(ev, None, phases, state=pickle.loads(pickle.dumps(part.state)))
        assert [r.J for r in rest.history] == [r.J for r in a.history]
        np.testing.assert_array_equal(rest.params_best, a.params_best)
    with pytest.raises(ValueError, match="adam.batch: must be >= 0"):
        Adam(batch=-1)


def test_evaluation_counter_counts_every_trial_and_survives_a_resume(lqr_eval, full_run):
    """``Record.evaluations`` is the running total of ``evals`` (line-search trials and
    backtracks included), and a run stopped and resumed counts on from where it stopped."""
    res, _ = full_run
    h = res.history
    np.testing.assert_array_equal([r.evaluations for r in h], np.cumsum([r.evals for r in h]))
    assert h[-1].evaluations == res.state.evaluations
    prob, ev = lqr_eval
    calls = []

    def counted(p):
        calls.append(1)
        return ev(p)

    part = minimise(counted, np.asarray(prob.p0), PHASES, callback=lambda rec, st: st.iteration >= 70)
    state = pickle.loads(pickle.dumps(part.state))
    rest = minimise(counted, None, PHASES, state=state)
    assert [r.evaluations for r in rest.history] == [r.evaluations for r in h]
    assert len(calls) == rest.state.evaluations == h[-1].evaluations


def test_target_J_stops_at_the_first_iterate_below_it(lqr_eval, full_run):
    res, _ = full_run
    prob, ev = lqr_eval
    h = res.history
    target = h[30].J  # reached during Adam, which decreases J monotonically here
    first = next(r for r in h if r.J <= target)
    hit = minimise(ev, np.asarray(prob.p0), PHASES, target_J=target)
    assert hit.history[-1].iteration == first.iteration and hit.history[-1].evaluations == first.evaluations
    assert hit.stop_reasons == ["adam: target J reached"] and hit.state.done
    # a target below anything reached changes nothing
    never = minimise(ev, np.asarray(prob.p0), PHASES, target_J=0.0)
    assert [r.J for r in never.history] == [r.J for r in h] and never.stop_reasons == res.stop_reasons
    # met at the initial point: no step is taken
    at_init = minimise(ev, np.asarray(prob.p0), PHASES, target_J=h[0].J)
    assert len(at_init.history) == 1 and at_init.stop_reasons == ["init: target J reached"]
    with pytest.raises(ValueError, match=r"target_J: must be a finite number or None, got nan"):
        minimise(ev, np.asarray(prob.p0), PHASES, target_J=float("nan"))


def test_bfgs_rescale_sets_h0_from_the_first_step():
    """On ``J = x^T A x / 2``: with ``rescale`` the inverse Hessian after the first step is the
    BFGS update of ``(y^T s / y^T y) I`` (Nocedal & Wright eq. (6.20)); without, of the
    initial-step-norm ``H_0``. The rescaled run needs fewer evaluations to the same tolerance."""
    A = np.diag([1.0, 10.0, 100.0])

    def quad(x):
        return Evaluation(J=float(x @ A @ x / 2), grad=A @ x)

    x0 = np.array([1.0, 1.0, 1.0])

    def first_step(rescale):
        res = minimise(quad, x0, [BFGS(iterations=1, rescale=rescale)])
        s = res.params_final - x0
        y = quad(res.params_final).grad - quad(x0).grad
        return res.state, s, y

    def update(H, s, y):
        rho = 1.0 / (y @ s)
        V = np.eye(3) - rho * np.outer(y, s)
        return V.T @ H @ V + rho * np.outer(s, s)

    for rescale in (False, True):
        st, s, y = first_step(rescale)
        H0 = (y @ s) / (y @ y) * np.eye(3) if rescale else (1e-4 / np.max(np.abs(quad(x0).grad))) * np.eye(3)
        np.testing.assert_allclose(st.capped[2]["H"], update(H0, s, y), rtol=1e-12)
        assert st.capped[2]["rescaled"] is rescale
    runs = {r: minimise(quad, x0, [BFGS(iterations=200, gtol=1e-10, rescale=r)]) for r in (False, True)}
    for r in runs.values():
        np.testing.assert_allclose(r.params_final, 0.0, atol=1e-9)
    assert runs[True].state.evaluations < runs[False].state.evaluations


def test_adam_clip_norm_keeps_one_outlying_gradient_out_of_the_second_moment():
    """``J = |p|^2 / 2`` from ``p0 = (1, 1)`` (gradient norm sqrt(2)), with the first gradient
    inflated 10^4 times (a far-from-tuned initial network). Clipped to the true norm, that
    gradient is the true one again, so the run equals the run without the outlier exactly;
    unclipped, Adam's second moment keeps the outlier and the iterate barely moves."""
    calls = []

    def quad(p, outlier):
        calls.append(1)
        g = p * (1e4 if outlier and len(calls) == 1 else 1.0)
        return Evaluation(J=float(p @ p / 2), grad=g)

    def run(outlier, clip):
        calls.clear()
        res = minimise(lambda p: quad(p, outlier), np.ones(2), [Adam(learning_rate=0.05, iterations=40, clip_norm=clip)])
        return res.params_final, res.history

    clean, h_clean = run(False, 0.0)
    clipped, h_clipped = run(True, float(np.sqrt(2.0)))
    poisoned, h_poisoned = run(True, 0.0)
    np.testing.assert_allclose(clipped, clean, rtol=1e-12)
    assert [r.J for r in h_clipped] == pytest.approx([r.J for r in h_clean], rel=1e-12)
    assert np.linalg.norm(clean) < 0.2  # steps of up to 0.05 from |p| = 1.41 to about the step size
    assert np.linalg.norm(poisoned) > 0.9
    moved = np.sqrt(2 * h_poisoned[20].J) - np.sqrt(2 * h_poisoned[40].J)
    assert moved < 0.1  # 20 steps of up to 0.05 each: the outlier shrinks them about 20 times


def test_an_interrupted_iteration_counts_no_evaluation():
    """Ctrl-C inside an iteration: the evaluations of the iteration in flight are not committed, so the resumed
    history (the evaluations column included) is the uninterrupted one."""
    def quadratic(p):
        return Evaluation(J=float(p @ p + p[0] ** 4), grad=2 * p + np.array([4 * p[0] ** 3, 0.0]))

    phases = [Adam(learning_rate=0.1, iterations=4), BFGS(iterations=6, initial_step_norm=0.1)]
    full = minimise(quadratic, np.array([1.0, -0.5]), phases)
    calls = {"n": 0}

    def interrupted(p):
        calls["n"] += 1
        if calls["n"] == 9:  # inside a BFGS line search
            raise KeyboardInterrupt
        return quadratic(p)

    part = minimise(interrupted, np.array([1.0, -0.5]), phases)
    assert part.interrupted and part.state.evaluations == part.history[-1].evaluations < 9
    rest = minimise(quadratic, None, phases, state=part.state)
    assert [(r.J, r.evaluations) for r in rest.history] == [(r.J, r.evaluations) for r in full.history]


def test_all_scenarios_failing_at_the_start_stops_at_once():
    def failing(p, subset=None):
        return Evaluation(J=1e4, grad=np.zeros_like(p), n_failed=3)

    failing.n_scenarios = 3
    res = minimise(failing, np.zeros(2), [Adam(iterations=50), BFGS(iterations=50)])
    assert len(res.history) == 1 and res.state.done and res.stop_reasons == ["init: all scenarios failed at the initial point"]
    some = lambda p, subset=None: Evaluation(J=1e4, grad=np.ones_like(p), n_failed=2)
    some.n_scenarios = 3  # one scenario still healthy: the phases run
    assert len(minimise(some, np.zeros(2), [Adam(iterations=3)]).history) == 4
