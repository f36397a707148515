"""Falsification (ctpg.signoff.falsify, ctpg falsify): a known worst case, the budget, the chain rule
through a scenario set's build, the missile's nominal schedule, the command line."""

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from ctpg.signoff.falsify import _Evaluator, falsify, sample_search
from ctpg.signoff.montecarlo import ValidationError
from ctpg.signoff.space import SearchSpace
from ctpg.solve.gradients import Interpolating
from ctpg.systems.linear import resonance_cost, resonance_problem, resonance_worst
from ctpg.systems.pendulum import pendulum_problem

RANGE = {"w": (0.5, 3.0)}


@pytest.fixture(scope="module")
def resonance():
    return resonance_problem()


@pytest.fixture(scope="module")
def worst_known():
    """The largest cost over the range and where: a dense grid of the closed form, refined."""
    w, J = resonance_worst(RANGE["w"])
    assert 0.6 < w < 2.9  # inside the range, not at its ends
    return w, J


@pytest.mark.slow
def test_falsify_finds_the_interior_worst_case_that_sampling_misses(resonance, worst_known):
    """Budget 30: the adjoint search within 0.5 % of the closed-form maximum (it gets within 2e-5),
    sampling with the same budget and seed not (1.9 % short)."""
    w_star, J_star = worst_known
    f = falsify(resonance, resonance.p0, ranges=RANGE, budget=30, seed=0)
    s = sample_search(resonance, resonance.p0, ranges=RANGE, budget=30, seed=0)
    assert f.evaluations == s.evaluations == 30
    assert f.worst[0]["cost"] == pytest.approx(J_star, rel=5e-3) and f.worst[0]["cost"] <= J_star * (1 + 1e-6)
    assert f.worst[0]["values"]["w"] == pytest.approx(w_star, abs=2e-3)
    assert s.worst[0]["cost"] < (1 - 5e-3) * J_star
    assert np.all(np.diff(f.trace) >= 0) and f.trace[-1] == f.worst[0]["cost"] and f.failures == 0
    assert f.worst[0]["cost"] == pytest.approx(resonance_cost(f.worst[0]["values"]["w"]), rel=1e-6)


@pytest.mark.parametrize("budget", [1, 2, 5, 13])
def test_the_budget_is_spent_and_never_exceeded(resonance, budget):
    f = falsify(resonance, resonance.p0, ranges=RANGE, budget=budget, seed=3, starts=2)
    assert f.evaluations == len(f.costs) == len(f.trace) == budget
    assert falsify(resonance, resonance.p0, ranges=RANGE, budget=budget, seed=3, starts=2).costs.tolist() == f.costs.tolist()


@pytest.mark.parametrize("kw, message", [
    ({"budget": 0}, "falsify.budget: must be a positive integer"),
    ({"budget": 5, "seed": -1}, "falsify.seed"),
    ({"budget": 5, "starts": 0}, "falsify.starts"),
    ({"budget": 5, "ranges": {"q": (0.0, 1.0)}}, "unknown name 'q'"),
    ({"budget": 5, "ranges": {"w": (2.0, 1.0)}}, "needs low < high"),
    ({"budget": 5, "ranges": {"w": (-1.0, 1.0)}}, "w"),
    ({"budget": 5, "ranges": {}}, "no scenario variables"),
])
def test_bad_arguments_are_named(resonance, kw, message):
    with pytest.raises(ValidationError, match=message):
        falsify(resonance, resonance.p0, **{"ranges": RANGE, **kw})


@pytest.mark.slow
def test_the_gradient_in_labels_goes_through_the_scenario_set_s_build():
    """The pendulum's labels (initial angle and reference, through its build) and a plant parameter:
    dJ/du against central differences of the evaluator's own costs (rel 1e-6)."""
    prob = pendulum_problem(rtol=1e-10, atol=1e-12)
    rng = np.random.default_rng(1)
    p = np.asarray(prob.p0) + 0.3 * rng.standard_normal(prob.n_params)
    bounds = {"theta0": (-0.5, 0.5), "theta_ref": (0.3, 1.0), "mass_scale": (0.8, 1.2)}
    ev = _Evaluator(prob, p, SearchSpace.of(prob, bounds, "falsify.ranges"), Interpolating(), 100)
    u = np.array([0.3, 0.6, 0.7])
    _, g = ev.cost_and_grad(u, 100)
    fd = []
    for e in np.eye(3) * 1e-5:
        ev.costs_of(np.stack([u + e, u - e]))
        fd.append((ev.costs[-2] - ev.costs[-1]) / 2e-5)
    np.testing.assert_allclose(g, fd, rtol=1e-6)
    assert np.all(np.abs(g) > 1e-4)


@pytest.mark.slow
def test_the_nominal_missile_schedule_is_falsified_and_the_replay_reproduces_it(tmp_path, capsys):
    from ctpg.cli import main as cli

    params = Path(__file__).resolve().parents[1] / "docs" / "results" / "params_best_base.npy"
    out = tmp_path / "f"
    assert cli.main(["falsify", "missile", "--params", str(params), "--budget", "24", "--out", str(out), "--json",
                     "--no-progress", "--no-figures", "--no-baseline"]) == 0
    (res,) = json.loads(capsys.readouterr().out)["searches"]
    assert res["evaluations"] == 24 and res["failures"] >= 1
    failed = res["worst"][0]
    assert failed["status"] != "ok" and failed["cost"] == 1e4
    argv = failed["replay"].split()
    assert argv[0] == "ctpg" and cli.main([*argv[1:], "--json"]) == 0
    (sim,) = json.loads(capsys.readouterr().out)["per_scenario"]
    assert sim["failed"] and sim["status"] == failed["status"]  # (simulate reports the cost up to the exit)


@pytest.mark.slow
def test_the_command_line_writes_the_report_and_names_bad_input(tmp_path, capsys):
    from ctpg.cli import main as cli

    out = tmp_path / "f"
    argv = ["falsify", "pendulum", "--gains", "5,0.5,1", "--budget", "12", "--out", str(out), "--no-progress"]
    assert cli.main([*argv, "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert [r["search"] for r in res["searches"]] == ["adjoint", "uniform"]
    assert all(r["evaluations"] == 12 for r in res["searches"])
    assert {Path(f).name for f in res["files"]} == {"falsification.json", "worst.csv", "report.md", "falsification.png"}
    rows = list(csv.DictReader((out / "worst.csv").open()))
    assert rows[0]["search"] == "adjoint" and rows[0]["replay"].startswith("ctpg simulate pendulum --gains 5.0,0.5,1.0")
    assert float(rows[0]["cost"]) == max(float(r["cost"]) for r in rows if r["search"] == "adjoint")
    report = (out / "report.md").read_text()
    assert "| adjoint | 12 (12) |" in report and "theta0 in [-0.5, 0.5]" in report
    assert cli.main(["falsify", "pendulum", "--budget", "0", "--no-progress"]) == 2
    assert "falsify.budget: must be a positive integer" in capsys.readouterr().err
    assert cli.main(["falsify", str(out), "--budget", "3"]) == 2  # a folder that is not a run: a problem name
    assert capsys.readouterr().err.count("\n") == 1


def test_a_parameter_range_outside_the_plant_is_a_validation_error_for_either_form():
    from ctpg.signoff.montecarlo import ValidationSettings
    from ctpg.systems.pendulum import pendulum_problem as pend

    prob = pend()
    for ranges in ({"mass_scale": [-0.5, 1.0]}, ValidationSettings(ranges={"mass_scale": [-0.5, 1.0]})):
        with pytest.raises(ValidationError, match=r"mass_scale: must be > 0"):
            falsify(prob, prob.p0, ranges=ranges, budget=4)


SHORT = "[solver]\nt_final = 1.0\n"


@pytest.mark.slow
@pytest.mark.parametrize("at, how, baseline", [
    (0, "compile", True),   # before the first evaluation: the baseline is not run either
    (2, "signal", False),   # SIGINT inside the initial batch of samples
    (7, "flag", False),     # an interrupt Python swallowed (the flag alone) during the ascent
    (19, "signal", True),   # during the sampling baseline, after the adjoint search's 16
])
def test_an_interrupt_at_any_evaluation_keeps_a_readable_partial_report(tmp_path, capsys, monkeypatch, at, how, baseline):
    """Ctrl-C at a chosen evaluation of `ctpg falsify` (SIGINT itself, or the flag a swallowed one leaves): exit 130,
    and the folder holds the report, worst.csv with replay lines and falsification.json of the evaluations made,
    each saying the search was interrupted (before: exit 130 with nothing but the parameter file)."""
    import signal

    from ctpg.cli import interrupts
    from ctpg.cli import main as cli
    from ctpg.signoff import falsify as fmod

    made = [0]
    record, costs_of = fmod._Evaluator._record, fmod._Evaluator.costs_of

    def counted(self, u, cost, status):
        record(self, u, cost, status)
        made[0] += 1
        if made[0] == at:
            if how == "signal":
                signal.raise_signal(signal.SIGINT)  # the handler ctpg installed raises KeyboardInterrupt here
            else:
                interrupts._seen = True

    def compiling(self, us):
        if how == "compile":
            raise KeyboardInterrupt  # as SIGINT during the first compilation
        return costs_of(self, us)

    monkeypatch.setattr(fmod._Evaluator, "_record", counted)
    monkeypatch.setattr(fmod._Evaluator, "costs_of", compiling)
    cfg = tmp_path / "short.toml"
    cfg.write_text(SHORT)
    out = tmp_path / "f"
    argv = ["falsify", "pendulum", "--config", str(cfg), "--params", str(_params(tmp_path)), "--budget", "16", "--out", str(out),
            "--no-progress", *([] if baseline else ["--no-baseline"])]
    assert cli.main(argv) == 130
    err = capsys.readouterr().err
    assert "falsify: interrupted (adjoint " in err and f"{out} holds the outputs" in err
    data = json.loads((out / "falsification.json").read_text())
    searches = {r["search"]: r for r in data["searches"]}
    adjoint = searches["adjoint"]
    assert data["interrupted"] and adjoint["evaluations"] == min(at, 16) and adjoint.get("interrupted", False) == (at <= 16)
    assert len(adjoint["trace"]) == adjoint["evaluations"]
    assert data["not_run"] == (["uniform"] if baseline and at <= 16 else [])
    if at > 16:
        assert searches["uniform"]["interrupted"] and searches["uniform"]["evaluations"] == at - 16
    report = (out / "report.md").read_text()
    assert "**Interrupted** (Ctrl-C)" in report and "Regenerate with:" in report
    assert f"| adjoint | {min(at, 16)} (16{', interrupted' if at <= 16 else ''}) |" in report
    if baseline and at <= 16:
        assert "the uniform search before it started (not run)" in report
    rows = list(csv.DictReader((out / "worst.csv").open()))
    assert len([r for r in rows if r["search"] == "adjoint"]) == len(adjoint["worst"]) <= min(adjoint["evaluations"], 10)
    assert len(adjoint["worst"]) >= min(adjoint["evaluations"], 2)  # distinct scenarios (a converging ascent repeats one)
    assert all(r["replay"].startswith("ctpg simulate pendulum --config") for r in rows)
    if adjoint["evaluations"]:
        assert float(rows[0]["cost"]) == adjoint["best_cost"] == max(adjoint["trace"])
    assert (out / "falsification.png").stat().st_size > 0
    assert not list(tmp_path.glob(".*"))


def _params(folder):
    """A perturbed pendulum policy, written once to a file (its replay lines name it)."""
    prob = pendulum_problem()
    path = folder / "p.npy"
    np.save(path, np.asarray(prob.p0) + 0.3 * np.random.default_rng(1).standard_normal(prob.n_params))
    return path


def test_a_budget_beyond_memory_is_refused_in_one_line_before_any_folder(tmp_path, capsys, monkeypatch):
    """`falsify --budget 1000000000000` was a MemoryError traceback (3.64 TiB of samples at once); now it is
    refused with the estimate of the records a search keeps, exit 2, and no folder made."""
    from ctpg.cli import main as cli
    from ctpg.signoff import falsify as fmod

    monkeypatch.setattr(fmod, "memory_bytes", lambda: 16 * 10**9, raising=False)  # (before: no such check)
    out = tmp_path / "f"
    assert cli.main(["falsify", "pendulum", "--gains", "5,0.5,1", "--budget", "1000000000000", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "falsify.budget: 1000000000000 evaluations in each of 2 searches" in err
    assert "TB of records in memory" in err and "more than this machine's 16 GB: give a smaller budget" in err
    assert not out.exists()
    with pytest.raises(ValidationError, match=r"falsify.budget: 5000000000 evaluations would keep about 1.\d+ TB"):
        fmod.check_budget(5 * 10**9, 2)
    fmod.check_budget(10**6, 2)  # 0.4 GB: kept


def test_samples_are_drawn_a_chunk_at_a_time_with_the_same_numbers(resonance, monkeypatch):
    """No budget is drawn at once (a budget of 10**8 asks the generator for `chunk` rows at most, and Ctrl-C from the
    progress callback stops it with the evaluations made); the costs are those of the draws made at once."""
    from ctpg.signoff import falsify as fmod

    rows = []
    make = np.random.default_rng

    class Spy:
        def __init__(self, seed):
            self.g = make(seed)

        def random(self, size):
            rows.append(size[0])
            return self.g.random(size)

    def stop_at(n):
        def cb(done, best):
            if done >= n:
                raise KeyboardInterrupt
        return cb

    monkeypatch.setattr(fmod, "memory_bytes", lambda: 10**15)
    monkeypatch.setattr(np.random, "default_rng", Spy)
    for search in (falsify, sample_search):
        rows.clear()
        with pytest.raises(fmod.SearchInterrupted) as caught:
            search(resonance, resonance.p0, ranges=RANGE, budget=10**8, seed=0, chunk=2, on_evaluation=stop_at(10))
        r = caught.value.result
        assert r.interrupted and r.evaluations == 10 and len(r.trace) == 10 and max(rows) <= 2, rows
        assert isinstance(caught.value, KeyboardInterrupt)  # code that stops on Ctrl-C (mining's rounds) stops on it
    monkeypatch.setattr(np.random, "default_rng", make)
    lo, hi = RANGE["w"]
    a = sample_search(resonance, resonance.p0, ranges=RANGE, budget=6, seed=4, chunk=2)
    np.testing.assert_array_equal(a.points["w"], lo + (hi - lo) * make(4).random((6, 1))[:, 0])  # the draws made at once
    c = falsify(resonance, resonance.p0, ranges=RANGE, budget=16, seed=4, chunk=2, starts=2)
    np.testing.assert_array_equal(c.points["w"][:4], lo + (hi - lo) * make(4).random((4, 1))[:, 0])
    assert c.evaluations == 16 and not c.interrupted


# ------------------------------------------------------------------ time-domain requirements (issue #33)
#: u = k (r - x1) on 1/(s (s + a)), a unit step, k fixed: the overshoot grows as a falls.
K, MAX_FRACTION, MAX_U = 4.0, 0.2, 6.0
A_RANGE = {"a": (1.0, 3.0)}


@pytest.fixture(scope="module")
def overshoot_problem():
    """An overshoot bound and a bound on |u| the loop meets by MAX_U - k everywhere (its peak |u| = k at t = 0): the
    least robustness over both is the overshoot's, least at the smallest a, max_fraction - overshoot(k, a_min)."""
    import ctpg
    from ctpg.systems.linear import second_order_problem

    reqs = (ctpg.overshoot(lambda t, x, xc, y, u, r: x[0], max_fraction=MAX_FRACTION, label="x1"),
            ctpg.magnitude(lambda t, x, xc, y, u, r: u[0], max_abs=MAX_U, name="effort", label="u"))
    return second_order_problem(K, T=20.0, requirements=reqs)


@pytest.mark.slow
def test_the_falsifier_reaches_the_analytic_least_robustness_by_the_adjoint_and_by_sampling(overshoot_problem):
    """Budget 30 over a in [1, 3]: the adjoint search descends the active requirement's (the overshoot's) robustness to
    the range's end a = 1, within 1e-6 of max_fraction - overshoot(k, 1) (it gets within 1e-9); sampling finds the
    closed form at its own smallest sample exactly, within 5e-3 of the least (its smallest a is 1.0055)."""
    from ctpg.systems.linear import second_order_overshoot

    prob = overshoot_problem
    exact = MAX_FRACTION - second_order_overshoot(K, A_RANGE["a"][0])
    f = falsify(prob, prob.p0, ranges=A_RANGE, budget=30, seed=0)
    s = sample_search(prob, prob.p0, ranges=A_RANGE, budget=30, seed=0)
    assert f.objective == s.objective == "robustness" and f.requirements == ("overshoot", "effort")
    assert f.evaluations == s.evaluations == 30 and f.failures == s.failures == 0
    w = f.worst[0]
    assert w["robustness"] == pytest.approx(exact, abs=1e-6) and w["values"]["a"] == pytest.approx(1.0, abs=1e-6)
    assert w["requirement"] == "overshoot" and w["verdict"] == w["status"] == "violated overshoot" and w["solve_status"] == "ok"
    assert w["robustness_by_requirement"]["effort"] == pytest.approx(MAX_U - K, abs=1e-9)
    zeta = 1.0 / (2 * np.sqrt(K))
    assert w["t_star"] == pytest.approx(np.pi / (np.sqrt(K) * np.sqrt(1 - zeta**2)), rel=1e-5)  # the first peak
    assert f.least_robustness == w["robustness"] and f.trace[-1] == w["robustness"] and np.all(np.diff(f.trace) <= 0)
    a_min = float(np.min(s.points["a"]))
    assert s.least_robustness == pytest.approx(MAX_FRACTION - second_order_overshoot(K, a_min), abs=1e-6)
    assert s.least_robustness == pytest.approx(exact, abs=5e-3) and s.least_robustness > f.least_robustness
    rho = np.array([MAX_FRACTION - second_order_overshoot(K, a) for a in s.points["a"]])
    np.testing.assert_allclose(s.robustness, rho, atol=1e-6)  # every sample's robustness is the closed form's
    assert s.violations == int(np.sum(rho < 0)) and s.first_violation == int(np.argmax(rho < 0)) + 1
    out = f.to_json()
    assert out["least_robustness"] == w["robustness"] and out["requirements"] == ["overshoot", "effort"]
    assert out["worst"][0]["robustness"] == w["robustness"] and out["violations"] == f.violations
    json.dumps(out, allow_nan=False)


def test_an_unknown_requirement_is_refused_by_name_listing_the_problem_s(overshoot_problem, resonance):
    """Named before anything is compiled or simulated; a problem without time-domain requirements says so."""
    with pytest.raises(ValidationError, match=r"falsify.requirement: unknown requirement 'oversh'; the problem's "
                                              r"time-domain requirements: overshoot, effort"):
        falsify(overshoot_problem, overshoot_problem.p0, ranges=A_RANGE, budget=5, requirement="oversh")
    with pytest.raises(ValidationError, match=r"falsify.requirement: the problem has no time-domain requirements to search "
                                              r"for 'overshoot'"):
        sample_search(resonance, resonance.p0, ranges=RANGE, budget=5, requirement="overshoot")
    with pytest.raises(ValidationError, match=r"objective: must be 'cost' or 'robustness', got 'rho'"):
        falsify(overshoot_problem, overshoot_problem.p0, ranges=A_RANGE, budget=5, objective="rho")


def test_the_command_line_names_an_unknown_requirement_and_exits_2(tmp_path, capsys):
    """--requirement NAME with a name the problem (here: its --requirements file) does not have: one line naming it
    and the requirements there are, exit 2, no output folder; --requirements with a frozen-point table is refused."""
    from ctpg.cli import main as cli

    cfg, reqs = _second_order_files(tmp_path)
    out = tmp_path / "f"
    argv = ["falsify", "ctpg.systems.linear:second_order_problem", "--config", str(cfg), "--requirements", str(reqs),
            "--budget", "4", "--out", str(out), "--no-progress"]
    assert cli.main([*argv, "--requirement", "oversh"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--requirement: unknown requirement 'oversh'; the problem's time-domain requirements: " \
                                   "overshoot, effort" in err
    assert not out.exists()
    assert cli.main([*argv[:4], "--budget", "4", "--out", str(out), "--requirement", "overshoot"]) == 2  # no time requirements
    assert "--requirement: the problem has no time-domain requirements to search for 'overshoot'" in capsys.readouterr().err
    frozen = tmp_path / "frozen.toml"
    frozen.write_text('[[requirements]]\nkind = "margins"\ngm_db = 6.0\npm_deg = 45.0\nat = { alpha_deg = [0.0, 2.0] }\n')
    assert cli.main([*argv[:4], "--requirements", str(frozen), "--budget", "4", "--out", str(out)]) == 2
    assert "requirements[0] (kind = 'margins'): --requirements takes time-domain requirements" in capsys.readouterr().err
    assert not out.exists()


def _second_order_files(folder):
    """A config of the known-answer loop (k = 4, a searched in [1, 3]) and a requirements file as the fixture's."""
    cfg = folder / "second_order.toml"
    cfg.write_text("[problem]\nk0 = 4.0\nT = 20.0\n[validation.ranges]\na = [1.0, 3.0]\n")
    reqs = folder / "reqs.toml"
    reqs.write_text('[[requirements]]\nkind = "overshoot"\nsignal = "x[0]"\nmax_fraction = 0.2\n\n'
                    '[[requirements]]\nkind = "magnitude"\nname = "effort"\nsignal = "u[0]"\nmax_abs = 6.0\n')
    return cfg, reqs


@pytest.mark.slow
def test_the_command_line_falsifies_a_requirement_file_and_writes_its_figures(tmp_path, capsys):
    """`ctpg falsify ... --requirements FILE --requirement overshoot`: the JSON's worst carry their robustness, the
    report names the requirement, worst.csv its column, and the worst scenario's signal figure is written."""
    from ctpg.cli import main as cli
    from ctpg.systems.linear import second_order_overshoot

    cfg, reqs = _second_order_files(tmp_path)
    out = tmp_path / "f"
    assert cli.main(["falsify", "ctpg.systems.linear:second_order_problem", "--config", str(cfg), "--requirements", str(reqs),
                     "--requirement", "overshoot", "--budget", "12", "--no-baseline", "--out", str(out), "--json",
                     "--no-progress"]) == 0
    (res,) = json.loads(capsys.readouterr().out)["searches"]
    assert res["objective"] == "robustness" and res["requirements"] == ["overshoot"]
    assert res["least_robustness"] == pytest.approx(MAX_FRACTION - second_order_overshoot(K, 1.0), abs=1e-6)
    assert all("robustness" in w for w in res["worst"]) and res["worst"][0]["replay"].endswith("--plant-params a=1.0")
    assert {p.name for p in out.iterdir()} >= {"falsification.json", "worst.csv", "report.md", "falsification.png",
                                               "falsification_worst.png"}
    assert "least robustness over the time-domain requirements `overshoot`" in (out / "report.md").read_text()
    rows = list(csv.DictReader((out / "worst.csv").open()))
    assert float(rows[0]["robustness"]) == res["least_robustness"] and rows[0]["requirement"] == "overshoot"
    assert (rows[0]["status"], rows[0]["verdict"]) == ("ok", "violated overshoot")  # the solve's status beside the verdict
