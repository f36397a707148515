"""Requirements at frozen operating points (ctpg.model.requirements, ctpg.solve.requirements) and
their tuning (ctpg.optimise.constrained), on a plant whose answers are known.

The plant is the lag ``P = 1/(s + 1)^3`` under ``u = k (r - y)``: the loop ``L = k P`` has its
closed-loop poles at ``-1 + k^(1/3) e^(+-i pi/3)`` and ``-1 - k^(1/3)`` and goes unstable at ``k = 8``.
The tracking cost alone wants ``k* = 4.75``; a margin or pole requirement stops ``k`` below that.
"""

import functools
import math

import control
import numpy as np
import pytest
import scipy.optimize as so

import ctpg
from ctpg.model.requirements import RequirementError, disk_for, disk_gain_phase
from ctpg.solve.requirements import evaluate_requirements
from ctpg.systems.linear import lag_gain, lag_problem

POINT = ctpg.OperatingPoints(t=[0.0], s=[[0.0, 0.0, 0.0]], r=[[0.0]])
PHASES = (ctpg.BFGS(iterations=60),)
gain, lag = lag_gain, lag_problem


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
    assert gain(free.params_final) == pytest.approx(4.75, abs=0.01) and free.stop_reasons == ["bfgs: gradient tolerance"]


@functools.cache
def control_gain_bound(gm_db, pm_deg):
    """The gain at which python-control's disk margin of the loop reaches the disk for (gm_db, pm_deg)
    (a root search over 20001-point frequency grids, about 6 s: once for the tests that share it)."""
    a_req = disk_for(gm_db, pm_deg)
    return so.brentq(lambda k: control_alpha(k)[0] - a_req, 0.5, 7.0, xtol=1e-12)


@pytest.mark.parametrize("start", [1.0, 5.0])  # 5.0: beyond k*, violating the requirement
@pytest.mark.slow
def test_a_hard_gain_margin_stops_the_gain_at_the_bound_python_control_gives(start):
    k_max = control_gain_bound(8.0, 30.0)
    res = ctpg.tune(lag(start, (ctpg.Margins(8.0, 30.0, at=POINT),)), phases=PHASES)
    assert gain(res.params_final) == pytest.approx(k_max, rel=1e-5)
    last = res.history[-1]
    assert last.extra["margins_violations"] == 0 and last.extra["margins_worst"] <= 1e-6 and last.extra["infeasible"] <= 1e-6
    assert res.J_final == pytest.approx(last.extra["cost"]) and res.state.multipliers.lam[0][0, 1] > 0  # the disk is active
    assert res.state.multipliers.lam[0][0, 0] == 0.0  # stability is not
    assert gain(res.params_best) == pytest.approx(k_max, rel=1e-5)


@pytest.mark.slow
def test_an_infeasible_start_is_first_moved_inside_the_hard_requirements():
    """The restoration phase: from k0 = 5 (disk margin too small) the violation alone is minimised
    first (iteration 1, ``restore``), then the rounds end at the same bound as without it."""
    from ctpg.optimise.constrained import AugmentedLagrangian

    req = ctpg.Margins(8.0, 30.0, at=POINT)
    res = ctpg.tune(lag(5.0, (req,)), phases=PHASES)
    init, restore = res.history[:2]
    assert (init.phase, restore.phase) == ("init", "restore")
    assert init.extra["margins_violations"] == 1 and init.extra["margins_worst"] > 0.1
    assert restore.extra["margins_violations"] == 0 and restore.extra["margins_worst"] < 0
    info = res.state.restoration
    assert info["violation_before"] == pytest.approx(init.extra["margins_worst"], rel=1e-12) and info["violation_after"] == 0
    assert info["evaluations"] >= info["iterations"] >= 1 and restore.evaluations == init.evaluations + 1
    off = ctpg.tune(lag(5.0, (req,)), phases=PHASES, constraints=AugmentedLagrangian(restore=False))
    assert "restore" not in [r.phase for r in off.history] and off.state.restoration is None
    k_max = gain(off.params_final)
    assert gain(res.params_final) == pytest.approx(k_max, rel=1e-6) and gain(res.params_best) == pytest.approx(k_max, rel=1e-6)


def test_an_inactive_hard_requirement_leaves_the_optimum_where_it_was(free):
    res = ctpg.tune(lag(1.0, (ctpg.Margins(1.5, 10.0, at=POINT),)), phases=PHASES)  # k* = 4.75 meets 1.5 dB / 10 deg
    np.testing.assert_array_equal(res.params_final, free.params_final)
    assert [r.J for r in res.history] == [r.J for r in free.history] and res.state.multipliers.round == 1


def test_a_hard_pole_requirement_stops_the_gain_where_the_poles_reach_the_bound():
    res = ctpg.tune(lag(5.0, (ctpg.Poles(max_real=-0.3, at=POINT),)), phases=PHASES)  # -1 + k^(1/3)/2 <= -0.3
    assert gain(res.params_final) == pytest.approx(1.4**3, rel=1e-5)


def test_a_soft_requirement_is_a_weighted_penalty(free):
    req = ctpg.Margins(8.0, 30.0, at=POINT, hard=False, weight=50.0)
    pr = lag(5.0, (req,))
    ev = ctpg.ensemble_evaluator(ctpg.Ensemble(pr))
    from ctpg.optimise.constrained import RequirementsEvaluator

    merit = RequirementsEvaluator(ev, pr)(np.asarray(pr.p0))
    (v,) = evaluate_requirements(pr, pr.p0)
    assert merit.J == pytest.approx(ev(np.asarray(pr.p0)).J + 50.0 * np.sum(np.maximum(v.c, 0) ** 2), rel=1e-12)
    res = ctpg.tune(pr, phases=PHASES)
    assert 1.85 < gain(res.params_final) < gain(free.params_final)  # a compromise, between the bound and k*


# ---------------------------------------------------------------- config and command line
MISSILE_REQ = """
[problem.scenarios]
h0 = [5000.0]
V0 = [800.0]
az_cmd = [-50.0, 50.0]
[solver]
t_final = 1.0
[adam]
iterations = 0
[bfgs]
iterations = 2
[[requirements]]
kind = "margins"
name = "low_alpha"
gm_db = 6.0
pm_deg = 30.0
at = { alpha_deg = [0.0, 2.0], mach = [2.4], h = [5000.0] }
"""


@pytest.mark.parametrize("table, message", [
    ('kind = "margin"\nat = { h = [5000.0] }',
     r"requirements\[0\].kind: must be one of 'margins', 'poles', 'always', 'eventually', 'overshoot', 'settling', "
     r"'rise', 'steady_state_error', 'magnitude', got 'margin'"),
    ('kind = "poles"\nmax_real = -1.0\ngm_db = 6.0\nat = { h = [5000.0] }',
     r"unknown config key\(s\) requirements\[0\].gm_db; a poles requirement takes"),
    ('kind = "margins"\ngm_db = 6.0\npm_deg = 30.0', r"requirements\[0\].at: must be a table of operating-point grid axes"),
    ('kind = "margins"\ngm_db = "six"\npm_deg = 30.0\nat = { h = [5000.0] }', r"requirements\[0\].gm_db"),
    ('kind = "margins"\ngm_db = 6.0\npm_deg = 95.0\nat = { h = [5000.0] }', r"requirements\[0\].pm_deg: must lie in \(0, 90\) deg, got 95"),
    ('kind = "margins"\ngm_db = 6.0\npm_deg = 30.0\nat = { height = [5000.0] }', r"requirements\[0\].at: .*unknown axis \['height'\]"),
])
def test_requirement_tables_are_checked_by_name(tmp_path, table, message):
    from ctpg.runs import config as cfgmod
    from ctpg.runs.config import ConfigError

    f = tmp_path / "r.toml"
    f.write_text(MISSILE_REQ.split("[[requirements]]")[0] + "[[requirements]]\n" + table + "\n")
    with pytest.raises(ConfigError, match=message):
        cfgmod.build_problem(cfgmod.load("missile", None, f))


def test_requirement_tables_round_trip_and_build_at_the_trimmed_points(tmp_path):
    from ctpg.runs import config as cfgmod

    f = tmp_path / "r.toml"
    f.write_text(MISSILE_REQ)
    cfg = cfgmod.load("missile", None, f)
    assert cfgmod.from_dict(cfgmod.read_toml_text(cfgmod.to_toml(cfg))) == cfg
    pr = cfgmod.build_problem(cfg)
    (req,) = pr.requirements
    assert pr.requirement_names == ["low_alpha"] and len(req.at) == 2 and req.hard and req.channel == 0
    np.testing.assert_array_equal(req.at.coords["alpha_deg"], [0.0, 2.0])
    assert req.alpha_required[0] == pytest.approx(disk_for(6.0, 30.0))


@pytest.mark.slow
def test_a_requirement_at_an_off_nominal_airframe_is_computed_at_that_airframe(tmp_path):
    """``at`` may name plant parameters (an airframe corner): the requirement's points carry them, and its measures are
    those of that airframe's frozen loops (poles against python-control's, via the analysis), not the nominal one's,
    though the problem's own scenarios all fly the nominal airframe."""
    from ctpg.runs import config as cfgmod
    from ctpg.signoff.margins import analyse
    from ctpg.signoff.operating_points import operating_points
    from ctpg.systems import missile as missile_system

    f = tmp_path / "r.toml"
    corner = "at = { alpha_deg = [0.0, 2.0], mach = [2.0], h = [6500.0], cn_scale = [1.2], cm_scale = [0.8] }"
    f.write_text(MISSILE_REQ.replace("at = { alpha_deg = [0.0, 2.0], mach = [2.4], h = [5000.0] }", corner))
    pr = cfgmod.build_problem(cfgmod.load("missile", None, f))
    (req,) = pr.requirements
    np.testing.assert_array_equal(req.at.theta, [[1.0, 1.2, 0.8, 1.0, 1.0]] * 2)
    (v,) = evaluate_requirements(pr, pr.p0)
    rows = analyse(pr, pr.p0, req.at)
    np.testing.assert_allclose(v.measures["abscissa"], [r.cl_max_real for r in rows], rtol=1e-8)
    nominal = analyse(pr, pr.p0, operating_points(missile_system.SYSTEM, pr, pr.p0, {"alpha_deg": [0.0, 2.0], "mach": [2.0],
                                                                                      "h": [6500.0]}))
    assert np.max(np.abs(v.measures["abscissa"] - [r.cl_max_real for r in nominal])) > 1e-2


@pytest.mark.slow
def test_train_and_analyse_a_missile_run_with_a_requirement(tmp_path, capsys):
    import json

    from ctpg.cli import main as cli
    from ctpg.runs import rundir

    f = tmp_path / "r.toml"
    f.write_text(MISSILE_REQ)  # the untrained network's frozen loops there miss the requirement
    out = tmp_path / "run"
    assert cli.main(["train", "missile", "--config", str(f), "--out", str(out), "--no-progress", "--no-figures"]) == 0
    head = (out / "history.csv").read_text().splitlines()[0].split(",")
    assert head[-4:] == ["cost", "low_alpha_worst", "low_alpha_violations", "infeasible"]
    hist = rundir.read_history(out / "history.csv")
    summ = json.loads((out / "summary.json").read_text())
    assert summ["requirements"]["low_alpha"]["points"] == 2 and summ["requirements"]["low_alpha"]["hard"]
    assert summ["requirements"]["low_alpha"]["violations"] == int(hist[-1].extra["low_alpha_violations"])
    assert [r.phase for r in hist[:2]] == ["init", "restore"] and hist[0].extra["low_alpha_violations"] == 2
    assert hist[1].extra["low_alpha_violations"] == 0 and summ["restoration"]["violation_after"] == 0
    assert summ["requirements"]["low_alpha"]["best_violations"] == 0 and summ["requirements"]["low_alpha"]["best_worst"] < 0
    assert json.loads((out / "problem.json").read_text())["requirements"][0]["name"] == "low_alpha"
    grid = tmp_path / "g.json"
    grid.write_text(json.dumps({"h": [5000.0], "mach": [2.4], "alpha_deg": [0.0, 2.0, 4.0]}))
    assert cli.main(["analyse", str(out), "--grid", str(grid)]) == 0
    report = (out / "analysis" / "report.md").read_text()
    assert "## Requirements" in report and "low_alpha (margins, hard):" in report
    data = json.loads((out / "analysis" / "analysis.json").read_text())
    checked = data["cases"]["learned"]["requirements"]["low_alpha"]
    assert len(checked["points"]) == 2 and checked["passed"] == sum(p["pass"] for p in checked["points"])
    assert checked["passed"] == 2 and data["cases"]["untrained"]["requirements"]["low_alpha"]["passed"] == 0  # the effect
    # --gains scheduled: the same points with the schedule's coupling linearised, said in the report
    assert cli.main(["analyse", str(out), "--grid", str(grid), "--gains", "scheduled", "--out", str(tmp_path / "sched")]) == 0
    sched = json.loads((tmp_path / "sched" / "analysis.json").read_text())
    assert (data["gains"], sched["gains"]) == ("frozen", "scheduled")
    assert "--gains scheduled`." in (tmp_path / "sched" / "report.md").read_text()
    assert [p["cl_max_real"] for p in sched["points"]] != [p["cl_max_real"] for p in data["points"]]
    # a run started from given parameters is compared with them ("initial"), not with the untrained network
    from ctpg.cli import jobs

    text = (out / "config.toml").read_text().replace("[training]\n", f"[training]\ninit_params = {str(out / 'params_best.npy')!r}\n")
    (out / "config.toml").write_text(text)
    cases, _ = jobs.analysis_cases(out, ())
    assert [c.name for c in cases] == ["learned", "initial"]
    np.testing.assert_array_equal(cases[1].p, cases[0].p)
    # compared runs are named by their case, or by the label given (LABEL=RUN_DIR)
    cases, _ = jobs.analysis_cases(out, (out, f"before={out}"))
    assert [c.name for c in cases[:2]] == ["learned", "initial"] and cases[2].name not in ("learned", "initial", "before")
    assert cases[3].name == "before"
    np.testing.assert_array_equal(cases[3].p, cases[0].p)


@pytest.mark.slow
def test_a_run_with_hard_requirements_resumes_with_the_same_rounds(tmp_path):
    """Stopped inside the augmented Lagrangian's rounds (iteration 20 of 35) and resumed: the same
    history, multipliers and result as the run that was not stopped."""
    problem = lag(5.0, (ctpg.Margins(8.0, 30.0, at=POINT),))
    quiet = dict(progress=False, figures=False, log=lambda s: None)
    full = ctpg.tune(problem, phases=PHASES)
    d = tmp_path / "run"
    part = ctpg.train(problem, d, phases=PHASES, checkpoint_every=1, callback=lambda rec, st: st.iteration >= 20, **quiet)
    assert not part.state.done and 0 < part.state.multipliers.round < full.state.multipliers.round
    rest = ctpg.train(problem, d, phases=PHASES, resume=True, **quiet)
    assert [(r.J, r.evaluations, r.extra) for r in rest.history] == [(r.J, r.evaluations, r.extra) for r in full.history]
    np.testing.assert_array_equal(rest.params_final, full.params_final)
    assert rest.state.multipliers.round == full.state.multipliers.round and rest.state.multipliers.mu == full.state.multipliers.mu


# ---------------------------------------------------------------- impossible, empty and contradictory requirements
def test_margins_no_loop_can_meet_are_refused_naming_the_margin():
    """A loop broken at a plant input is strictly proper (the output does not depend on the input), so its disk margin
    is at most 2/(1 + skew); margins that need that much are refused, naming the one that does it. Before, 10000 dB
    overflowed into a NaN disk that ended the run with a traceback (NaN in problem.json)."""
    assert disk_for(80.0, 30.0) == pytest.approx(2 * (1e4 - 1) / (1e4 + 1), rel=1e-14)  # large but below 2: tuned, reported
    with pytest.raises(RequirementError, match=r"^Margins.gm_db: no loop can meet 10000 dB and 30 deg \(skew 0\): they need a "
                                               r"disk margin of 2 = 2/\(1 \+ skew\) or more"):
        disk_for(10000.0, 30.0)
    with pytest.raises(RequirementError, match=r"^Margins.gm_db: no loop can meet 400 dB"):
        ctpg.Margins(400.0, 30.0, at=POINT)
    with pytest.raises(RequirementError, match=r"^Margins.gm_db: .*disk margin of 1.33333 = 2/\(1 \+ skew\)"):
        disk_for(400.0, 30.0, 0.5)
    assert disk_for(6.0, 30.0, 0.5) < 2 / 1.5  # what can be met still is (test_the_disk_for_a_gain_and_phase_margin)


def test_contradictory_pole_bounds_are_refused():
    """|lambda| >= -Re(lambda): a pole left of max_real = -10 is faster than max_frequency = 5 allows."""
    with pytest.raises(RequirementError, match=r"^Poles.max_real: contradicts max_frequency: a pole with Re <= max_real has "
                                               r"\|lambda\| >= -max_real > max_frequency = 5, got -10.0$"):
        ctpg.Poles(max_real=-10.0, max_frequency=5.0, at=POINT)
    two = ctpg.OperatingPoints(t=[0.0, 0.0], s=np.zeros((2, 3)), r=np.zeros((2, 1)))
    with pytest.raises(RequirementError, match=r"\(at 1 of 2 points, e.g. max_real -10 with max_frequency 5\)"):
        ctpg.Poles(max_real=np.array([-1.0, -10.0]), max_frequency=5.0, at=two)
    assert ctpg.Poles(max_real=-5.0, max_frequency=5.0, at=POINT).constraint_names() == ("max_real", "max_frequency")  # -5 meets both


PENDULUM = {"experiment": {"problem": "pendulum", "case": "default"}}


@pytest.mark.parametrize("tables, message", [
    ([{}], r"^requirements\[0\].kind: must be one of 'margins', 'poles', 'always', 'eventually', 'overshoot', 'settling', 'rise', "
      r"'steady_state_error', 'magnitude', got None$"),
    ([{"kind": "poles", "at": {}}], r"^requirements\[0\]: a poles requirement needs at least one of max_real, min_damping, "
                                    r"max_frequency; none given$"),
    ([{"kind": "margins", "gm_db": 6.0, "at": {}}], r"^requirements\[0\].pm_deg: a margins requirement needs gm_db and pm_deg; "
                                                    r"pm_deg missing$"),
    ([{"kind": "margins", "gm_db": 1e4, "pm_deg": 30.0, "at": {}}], r"^requirements\[0\].gm_db: no loop can meet 10000 dB"),
    ([{"kind": "margins", "gm_db": 6.0, "pm_deg": 90.0, "at": {}}], r"^requirements\[0\].pm_deg: must lie in \(0, 90\) deg, got 90.0$"),
    ([{"kind": "margins", "gm_db": -6.0, "pm_deg": 30.0, "at": {}}], r"^requirements\[0\].gm_db: must be > 0 dB, got -6.0$"),
    ([{"kind": "poles", "max_real": -10.0, "max_frequency": 5.0, "at": {}}], r"^requirements\[0\].max_real: contradicts max_frequency"),
    ([{"kind": "poles", "min_damping": 1.5, "at": {}}], r"^requirements\[0\].min_damping: must lie in \[0, 1\), got 1.5$"),
    ([{"kind": "poles", "max_frequency": 0.0, "at": {}}], r"^requirements\[0\].max_frequency: must be > 0, got 0.0$"),
    ([{"kind": "poles", "max_real": 0.0, "weight": 0.0, "hard": False, "at": {}}], r"^requirements\[0\].weight: must be a number > 0"),
    ([{"kind": "poles", "max_real": 0.0, "at": {}}, {"kind": "margins", "gm_db": 6.0, "pm_deg": 30.0, "skew": 1.0, "at": {}}],
     r"^requirements\[1\].skew: must lie in \(-1, 1\), got 1.0$"),
    ([{"kind": "poles", "max_real": 0.0, "name": "a", "at": {}}, {"kind": "margins", "gm_db": 6.0, "pm_deg": 30.0, "name": "a",
                                                                  "at": {}}], r"^requirements: two are named 'a'"),
])
def test_empty_impossible_and_contradictory_tables_are_refused_when_the_config_is_read(tables, message):
    """#36 item 10: each a named error when the config is read, before a problem, a trim or a run directory is made
    (before: a missing pm_deg was a TypeError's wording, the values were checked only after the system's trim)."""
    from ctpg.runs.config import ConfigError, from_dict

    with pytest.raises(ConfigError, match=message):
        from_dict({**PENDULUM, "requirements": tables})


LAG_SYSTEM = """
import ctpg
from ctpg.systems.linear import lag_problem


def points(problem, p, grid=None):
    return ctpg.OperatingPoints(t=[0.0], s=[[0.0, 0.0, 0.0]], r=[[0.0]], coords={"k": [0.0]})


SYSTEM = ctpg.System(factory=lag_problem, name="lag", operating_points=points)
"""
LAG_RUN = "[adam]\niterations = 0\n[bfgs]\niterations = 3\n[constraints]\nrounds = 2\n"


def test_a_refused_requirement_table_leaves_the_file_system_as_it_was(tmp_path, capsys, monkeypatch):
    from ctpg.cli import main as cli

    monkeypatch.chdir(tmp_path)
    (tmp_path / "lag.py").write_text(LAG_SYSTEM)
    cfg = tmp_path / "r.toml"
    cfg.write_text(LAG_RUN + '[[requirements]]\nkind = "poles"\nmax_real = -10.0\nmax_frequency = 5.0\nat = {}\n')
    assert cli.main(["train", "lag.py:SYSTEM", "--config", str(cfg), "--no-progress", "--no-figures"]) == 2
    assert "error: requirements[0].max_real: contradicts max_frequency" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lag.py", "r.toml"]  # no runs/ folder


@pytest.mark.slow
def test_requirements_no_design_can_meet_are_reported_unmet(tmp_path, capsys):
    """Bounds that no gain of the lag meets, though each is possible for some loop: every pole of ``k/(s + 1)^3``
    has ``|lambda| >= 1`` (max_frequency 0.5), and its disk margin stays below 1.996 for ``k >= 0.01`` (80 dB needs
    1.9996). The run finishes, its last lines name both, it exits 3, and summary.json says they are not met."""
    import json

    from ctpg.cli import main as cli

    (tmp_path / "lag.py").write_text(LAG_SYSTEM)
    cfg = tmp_path / "r.toml"
    cfg.write_text(LAG_RUN + '[[requirements]]\nkind = "poles"\nmax_frequency = 0.5\nat = {}\n'
                   '[[requirements]]\nkind = "margins"\ngm_db = 80.0\npm_deg = 30.0\nat = {}\n')
    out = tmp_path / "run"
    assert cli.main(["train", f"{tmp_path / 'lag.py'}:SYSTEM", "--config", str(cfg), "--out", str(out), "--no-progress",
                     "--no-figures"]) == cli.EXIT_REQUIREMENT_UNMET
    err = capsys.readouterr().err.strip().splitlines()
    assert [line.split(" NOT met: ")[0] for line in err[-2:]] == ["hard requirement poles", "hard requirement margins"]
    assert all("1 of 1 points violate it" in line for line in err[-2:])
    reqs = json.loads((out / "summary.json").read_text())["requirements"]
    assert not reqs["poles"]["met"] and reqs["poles"]["worst"] >= 0.5 - 1e-9  # |lambda| - 0.5 >= 0.5 at every gain
    assert not reqs["margins"]["met"] and reqs["margins"]["worst"] > 1e-3
