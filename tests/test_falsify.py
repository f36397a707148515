"""Falsification (ctpg.signoff.falsify, ctpg falsify): a known worst case, the budget, the chain rule
through a scenario set's build, the missile's nominal schedule, the command line."""

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import scipy.optimize as so

from ctpg.signoff.falsify import _Evaluator, falsify, sample_search
from ctpg.signoff.montecarlo import ValidationError
from ctpg.signoff.space import SearchSpace
from ctpg.solve.gradients import Interpolating
from ctpg.systems.linear import resonance_cost, resonance_problem
from ctpg.systems.pendulum import pendulum_problem

RANGE = {"w": (0.5, 3.0)}


@pytest.fixture(scope="module")
def resonance():
    return resonance_problem()


@pytest.fixture(scope="module")
def worst_known():
    """The largest cost over the range and where: a dense grid of the closed form, refined."""
    ws = np.linspace(*RANGE["w"], 2001)
    i = int(np.argmax([resonance_cost(w) for w in ws]))
    res = so.minimize_scalar(lambda w: -resonance_cost(w), bounds=(ws[i - 1], ws[i + 1]), method="bounded",
                             options={"xatol": 1e-10})
    assert 0.6 < res.x < 2.9  # inside the range, not at its ends
    return res.x, -res.fun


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


def test_the_command_line_writes_the_report_and_names_bad_input(tmp_path, capsys):
    from ctpg.cli import main as cli

    out = tmp_path / "f"
    argv = ["falsify", "pendulum", "--gains", "5,0.5,1", "--budget", "12", "--out", str(out), "--no-progress"]
    assert cli.main([*argv, "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert [r["search"] for r in res["searches"]] == ["adjoint", "sampling"]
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
