"""Scenario mining during training (ctpg.optimise.mining, ctpg.signoff.mining): rounds, the added
scenarios, exact resume across rounds, the command line."""

import csv
import io
import json

import numpy as np
import pytest

import ctpg
from ctpg.optimise.mining import with_mined
from ctpg.signoff.falsify import falsify
from ctpg.signoff.mining import Mining, rows
from ctpg.signoff.montecarlo import ValidationError
from ctpg.systems.pendulum import pendulum_problem

PHASES = (ctpg.Adam(iterations=3), ctpg.BFGS(iterations=3))
MINING = Mining(rounds=2, falsify_budget=6, add=2, spread=0.0)
QUIET = dict(progress=False, figures=False, log=lambda s: None)


@pytest.fixture(scope="module")
def problem():
    return pendulum_problem()


@pytest.fixture(scope="module")
def full(problem):
    return ctpg.tune(problem, phases=PHASES, mining=MINING)


@pytest.mark.slow
def test_each_round_adds_the_worst_scenarios_the_search_found(problem, full):
    st = full.state
    assert st.mining_round == 2 and [row["round"] for row in st.mined] == [1, 1, 2, 2]
    starts = [r.iteration for r in full.history if r.phase == "init"]
    assert starts == [0, 7, 14]  # each round starts with an init iterate on the enlarged ensemble
    # round 1's scenarios are the falsification's two worst at the end of round 0, rebuilt exactly
    alone = ctpg.tune(problem, phases=PHASES)  # round 0 alone: the same iterates
    assert [r.J for r in alone.history] == [r.J for r in full.history[:7]]
    found = falsify(problem, alone.params_final, ranges=MINING.bounds(problem), budget=6, seed=0, n_worst=2).worst
    assert [row["values"] for row in st.mined[:2]] == [w["values"] for w in found]
    mined = with_mined(problem, st.mined)
    assert len(mined.scenarios) == len(problem.scenarios) + 4
    np.testing.assert_array_equal(mined.scenarios.x0[-1], st.mined[-1]["x0"])
    # round 1 starts where round 0 ended, on the ensemble with round 1's scenarios
    ev = ctpg.ensemble_evaluator(ctpg.Ensemble(with_mined(problem, st.mined[:2])))
    assert ev(np.asarray(alone.params_final)).J == pytest.approx(full.history[7].J, rel=1e-12)


@pytest.mark.slow
def test_a_run_stopped_inside_a_mining_round_resumes_with_the_same_rounds(problem, full, tmp_path):
    d = tmp_path / "run"
    part = ctpg.train(problem, d, phases=PHASES, mining=MINING, checkpoint_every=1,
                     callback=lambda rec, s: s.iteration >= 11, **QUIET)
    assert not part.state.done and part.state.mining_round == 1
    rest = ctpg.train(problem, d, phases=PHASES, mining=MINING, resume=True, **QUIET)
    assert [(r.J, r.evaluations) for r in rest.history] == [(r.J, r.evaluations) for r in full.history]
    np.testing.assert_array_equal(rest.params_final, full.params_final)
    table = list(csv.DictReader((d / "mined.csv").open()))
    assert [int(r["round"]) for r in table] == [1, 1, 2, 2]
    assert float(table[0]["theta0"]) == full.state.mined[0]["values"]["theta0"]
    # the searches' cost is in the summary: 6 falsification evaluations a round, across the resume too
    mining = json.loads((d / "summary.json").read_text())["mining"]
    assert mining["evaluations"] == 12 and [r["evaluations"] for r in mining["per_round"]] == [6, 6]
    assert mining["wall_s"] == pytest.approx(sum(r["wall_s"] for r in mining["per_round"]), rel=1e-12)
    assert [c["evaluations"] for c in full.state.mining_cost] == [6, 6]
    # and in the history: each round's init iterate carries the mining spent so far (blank elsewhere)
    history = list(csv.DictReader((d / "history.csv").open()))
    assert [(int(r["iteration"]), r["mining_evaluations"]) for r in history if r["mining_evaluations"]] == [(7, "6.0"), (14, "12.0")]
    summ = json.loads((d / "summary.json").read_text())
    assert summ["mining"]["rounds"] == 2 and summ["mining"]["scenarios_added"] == 4
    assert summ["mining"]["round_start_iterations"] == [0, 7, 14]


@pytest.mark.slow
def test_the_scenarios_added_are_spread_apart(problem, full):
    """With ``spread`` the rows are at least that fraction of each range apart (max over the names)."""
    mining = Mining(rounds=1, falsify_budget=12, add=3, spread=0.3)
    found = mining.find(problem, np.asarray(full.params_final), 0)
    bounds = mining.bounds(problem)
    assert 1 <= len(found) <= 3
    for i, a in enumerate(found):
        for b in found[:i]:
            assert max(abs(a["values"][k] - b["values"][k]) / (hi - lo) for k, (lo, hi) in bounds.items()) > 0.3


def test_mined_plant_parameters_leave_the_other_scenarios_nominal(problem):
    pts = [{"theta0": 0.1, "theta_ref": 0.5, "mass_scale": 1.3}]
    extended = with_mined(problem, rows(problem, pts, [{"cost": 1.0, "status": "ok"}]))
    sc = extended.scenarios
    assert len(sc) == len(problem.scenarios) + 1
    np.testing.assert_array_equal(sc.params["mass_scale"], [1.0] * len(problem.scenarios) + [1.3])
    assert sc.labels["theta0"][-1] == 0.1 and sc.r[-1, 0] == 0.5
    np.testing.assert_array_equal(extended.theta[-1], [1.3, 1.0])


@pytest.mark.parametrize("kw, message", [({"rounds": -1}, "mining.rounds"), ({"add": 0}, "mining.add"),
                                         ({"falsify_budget": 0}, "mining.falsify_budget"),
                                         ({"ranges": {"theta0": [1, 0]}}, "mining.ranges.theta0"),
                                         ({"spread": 1.0}, "mining.spread")])
def test_bad_mining_settings_are_named(kw, message):
    with pytest.raises(ValidationError, match=message):
        Mining(**kw)


@pytest.mark.slow
def test_the_command_line_mines_from_a_mining_table(tmp_path, capsys):
    from ctpg.cli import main as cli

    cfg = tmp_path / "m.toml"
    cfg.write_text("[adam]\niterations = 2\n[bfgs]\niterations = 2\n[mining]\nrounds = 1\nfalsify_budget = 4\nadd = 1\n")
    out = tmp_path / "run"
    assert cli.main(["train", "pendulum", "--config", str(cfg), "--out", str(out), "--no-progress", "--no-figures"]) == 0
    table = list(csv.DictReader((out / "mined.csv").open()))
    assert len(table) == 1 and table[0]["round"] == "1" and set(table[0]) >= {"theta0", "theta_ref", "cost", "status"}
    assert "[mining]" in (out / "config.toml").read_text()
    cfg.write_text("[mining]\nadd = 0\n")
    assert cli.main(["train", "pendulum", "--config", str(cfg), "--out", str(tmp_path / "bad"), "--no-progress"]) == 2
    assert "mining.add: must be an integer >= 1" in capsys.readouterr().err


def test_an_unknown_range_name_is_refused_before_training_starts(problem, tmp_path, capsys):
    from ctpg.cli import main as cli

    seen = []
    bad = Mining(rounds=1, falsify_budget=4, add=1, ranges={"theta_typo": [0.0, 1.0]})
    with pytest.raises(ValidationError, match="mining.ranges: unknown name 'theta_typo'"):
        ctpg.tune(problem, phases=PHASES, mining=bad, callback=lambda rec, st: seen.append(rec))
    assert seen == []  # refused before the first iterate, not when round 1 ends
    cfg = tmp_path / "m.toml"
    cfg.write_text("[mining]\nrounds = 1\n[mining.ranges]\ntheta_typo = [0.0, 1.0]\n")
    out = tmp_path / "run"
    assert cli.main(["train", "pendulum", "--config", str(cfg), "--out", str(out), "--no-progress", "--no-figures"]) == 2
    assert "mining.ranges: unknown name 'theta_typo'" in capsys.readouterr().err
    assert not (out / "history.csv").exists()


@pytest.mark.parametrize("table, message", [
    ("theta0 = [0.0, inf]", "mining.ranges.theta0: must be [low, high], two finite numbers, got [0.0, inf]"),
    ("theta0 = [1.0, 0.0]", "mining.ranges.theta0: is empty: needs low < high, got [1.0, 0.0]"),
    ("mass_scale = [-1.0, 2.0]", "mining.ranges.mass_scale: must be > 0, got -1"),
])
def test_a_bad_mining_range_is_refused_by_its_key_before_anything_is_made(tmp_path, capsys, table, message):
    """#36 items 7 and 8: an infinite (or empty) range is refused when the config is read, a plant-parameter range
    outside the plant's before the run directory is made; each named by its key path, in a file without a
    [validation] table, and the file system is left as it was (no half-made run for --resume to stumble on)."""
    from ctpg.cli import main as cli

    cfg = tmp_path / "m.toml"
    cfg.write_text(f"[mining]\nrounds = 1\n[mining.ranges]\n{table}\n")
    out = tmp_path / "run"
    assert cli.main(["train", "pendulum", "--config", str(cfg), "--out", str(out), "--no-progress", "--no-figures"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith(f"error: {message}") and "validation" not in err
    assert [p.name for p in tmp_path.iterdir()] == ["m.toml"]


def test_mined_csv_names_every_label_also_those_the_search_held():
    """A partial mining space (here: theta0 searched, theta_ref held) still gives each row every label."""
    from ctpg.runs.recorder import mined_csv

    rows = [{"round": 1, "values": {"theta0": 0.25}, "labels": {"theta0": 0.25, "theta_ref": 0.5}, "params": {},
             "cost": 1.5, "status": "ok"},
            {"round": 1, "values": {"theta0": -0.5}, "cost": 2.0, "status": "ok"}]  # a row checkpointed without labels
    table = list(csv.DictReader(io.StringIO(mined_csv(rows))))
    assert table[0] == {"round": "1", "theta0": "0.25", "theta_ref": "0.5", "cost": "1.5", "status": "ok"}
    assert table[1]["theta0"] == "-0.5" and table[1]["theta_ref"] == ""


def test_mining_violations_needs_time_domain_requirements_and_a_flag(problem):
    with pytest.raises(ValidationError, match=r"mining.violations: must be true or false, got 'yes'"):
        Mining(violations="yes")
    with pytest.raises(ValidationError, match=r"mining.violations: the problem has no time-domain requirements to search"):
        Mining(rounds=1, violations=True).check(problem)


@pytest.mark.slow
def test_a_violated_scenario_is_mined_as_a_failed_one():
    """On 1/(s (s + a)) under u = 4 (r - x1), an overshoot bound of 20 % holds iff a >= 1.82: mining violations finds
    the least robust scenario, a = 1 (max_fraction - overshoot(4, 1)), its row names what it violated and carries
    its robustness, and it rebuilds the scenario the search saw; without the flag the search climbs the cost."""
    from ctpg.signoff.simulation import simulate
    from ctpg.systems.linear import second_order_overshoot, second_order_problem

    prob = second_order_problem(4.0, T=20.0, requirements=(ctpg.overshoot(lambda t, x, xc, y, u, r: x[0], max_fraction=0.2),))
    ranges = {"a": [1.0, 3.0]}
    mining = Mining(rounds=1, falsify_budget=30, add=2, spread=0.1, ranges=ranges, violations=True)
    mining.check(prob)
    found = mining.find(prob, np.asarray(prob.p0), 0)
    assert len(found) == 2 and all(row["status"] == "violated overshoot" for row in found)
    assert found[0]["values"]["a"] == pytest.approx(1.0, abs=1e-6)
    assert found[0]["robustness"] == pytest.approx(0.2 - second_order_overshoot(4.0, 1.0), abs=1e-6)
    assert found[1]["robustness"] >= found[0]["robustness"] and abs(found[1]["values"]["a"] - 1.0) > 0.1 * 2.0
    mined = with_mined(prob, [{**row, "round": 1} for row in found])
    np.testing.assert_array_equal(mined.scenarios.params["a"][-2:], [row["params"]["a"] for row in found])
    added = mined.with_(scenarios=mined.scenarios.subset(np.array([len(mined.scenarios) - 2])))
    assert float(simulate(added, added.p0).cost[0]) == pytest.approx(found[0]["cost"], rel=1e-8)
    by_cost = Mining(rounds=1, falsify_budget=10, add=2, spread=0.1, ranges=ranges).find(prob, np.asarray(prob.p0), 0)
    assert all(row["status"] == "ok" and "robustness" not in row for row in by_cost)
