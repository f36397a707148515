"""The search space of sign-off (ctpg.signoff.space): names resolved once with the key path of their
table, held labels, and replay lines on a partial space that rebuild the scenario the search used."""

import json

import numpy as np
import pytest

from ctpg.errors import ValidationError
from ctpg.signoff.space import SearchSpace, scenarios_at
from ctpg.systems.pendulum import pendulum_problem


@pytest.fixture(scope="module")
def pendulum():
    return pendulum_problem(theta0=(-0.5, 0.0, 0.25, 0.5), theta_ref=(0.3, 1.0))


def test_a_partial_space_holds_the_other_labels_at_their_median(pendulum):
    space = SearchSpace.of(pendulum, {"theta_ref": [0.3, 1.0], "mass_scale": [0.9, 1.1]}, "validation.ranges")
    assert space.roles == {"theta_ref": ("label", 0), "mass_scale": ("param", 0)}
    assert space.held == {"theta0": 0.125} and space.params == ("mass_scale",)
    assert space.full_point({"theta_ref": 0.5, "mass_scale": 1.0}) == {"theta_ref": 0.5, "mass_scale": 1.0, "theta0": 0.125}
    x0, r = space.build({"theta_ref": 0.5, "mass_scale": 1.0})
    assert x0 == [0.125, 0.0] and r == [0.5]
    scen = space.sample(5, 3)
    np.testing.assert_array_equal(scen.x0[:, 0], 0.125)
    assert set(scen.labels) == {"theta_ref", "mass_scale"} and np.all((scen.r[:, 0] >= 0.3) & (scen.r[:, 0] <= 1.0))


@pytest.mark.parametrize("where", ["validation.ranges", "mining.ranges", "falsify.ranges"])
def test_errors_name_the_table_the_space_came_from(pendulum, where):
    with pytest.raises(ValidationError, match=rf"^{where}\.theta0: is empty: needs low < high, got \[1.0, 0.0\]$"):
        SearchSpace.of(pendulum, {"theta0": [1.0, 0.0]}, where)
    with pytest.raises(ValidationError, match=rf"^{where}\.theta0: must be \[low, high\], two finite numbers, got \[0.0, inf\]$"):
        SearchSpace.of(pendulum, {"theta0": [0.0, float("inf")]}, where)
    with pytest.raises(ValidationError, match=rf"^{where}: unknown name 'lenght'; known: scenario labels \['theta0', 'theta_ref'\]"):
        SearchSpace.of(pendulum, {"lenght": [0.0, 1.0]}, where)
    with pytest.raises(ValidationError, match=rf"^{where}: no scenario variables"):
        SearchSpace.of(pendulum, {}, where)


def test_mining_ranges_are_checked_as_mining_ranges():
    from ctpg.signoff.mining import Mining

    with pytest.raises(ValidationError, match=r"^mining\.ranges\.theta0: must be \[low, high\], two finite numbers, got \[0.0, inf\]"):
        Mining(ranges={"theta0": [0.0, float("inf")]})


def test_scenarios_at_points_builds_each_point_as_the_space_does(pendulum):
    scen = scenarios_at(pendulum, {"theta_ref": np.array([0.4, 0.4])})
    np.testing.assert_array_equal(scen.x0, [[0.125, 0.0], [0.125, 0.0]])
    np.testing.assert_array_equal(scen.r, [[0.4], [0.4]])


PARTIAL = "[solver]\nt_final = 1.0\n[validation.ranges]\ntheta_ref = [0.3, 1.0]\n"


@pytest.mark.slow
@pytest.mark.parametrize("command", ["falsify", "validate"])
def test_replay_lines_of_a_partial_space_reproduce_their_cost(tmp_path, capsys, command):
    """Ranges on theta_ref only: the search holds theta0 at its median, and the replay line names it, so that
    ``ctpg simulate`` rebuilds that very scenario (before, the line left theta0 out and simulate refused it)."""
    from ctpg.cli import main as cli

    cfg = tmp_path / "partial.toml"
    cfg.write_text(PARTIAL)
    budget = ["--budget", "6", "--no-baseline"] if command == "falsify" else ["--samples", "8"]
    assert cli.main([command, "pendulum", "--config", str(cfg), "--gains", "5,0.5,1", *budget, "--out", str(tmp_path / "o"),
                     "--json", "--no-progress", "--no-figures"]) == 0
    res = json.loads(capsys.readouterr().out)
    worst = res["searches"][0]["worst"] if command == "falsify" else res["worst"]
    assert len(worst) >= 2
    for w in worst[:2]:
        argv = w["replay"].split()
        named = dict(kv.split("=") for kv in argv[argv.index("--scenario") + 1].split(","))
        assert named == {"theta_ref": repr(w["values"]["theta_ref"] if command == "falsify" else w["theta_ref"]), "theta0": "0.0"}
        assert argv[:2] == ["ctpg", "simulate"] and cli.main([*argv[1:], "--json"]) == 0
        (sim,) = json.loads(capsys.readouterr().out)["per_scenario"]
        assert sim["cost"] == pytest.approx(w["cost"], rel=1e-8, abs=1e-12)
