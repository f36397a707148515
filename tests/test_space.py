"""The search space of sign-off (ctpg.signoff.space): names resolved once with the key path of their
table, held labels (the replay lines on a partial space that rebuild the scenario the search used, for
every command and problem: tests/test_replay.py)."""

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


def test_a_plant_parameter_label_the_space_does_not_search_is_held_at_its_nominal_value():
    """A grid axis that is a plant parameter (``mass_scale`` over 0.8 and 1.25) is a label too: a space without it flies
    the nominal plant, so it is held at its nominal 1.0 (not the grid's median 1.025), and the point and the replay
    line name it, as ``simulate`` needs every label for a point off the grid (before: left out, so refused)."""
    from ctpg.cli.replay import Replay

    problem = pendulum_problem(theta0=(-0.5, 0.0, 0.25, 0.5), plant_params={"mass_scale": [0.8, 1.25]})
    space = SearchSpace.of(problem, {"theta_ref": [0.3, 1.0]}, "validation.ranges")
    assert space.held == {"theta0": 0.125, "mass_scale": 1.0}
    point = space.full_point({"theta_ref": 0.5})
    assert point == {"theta_ref": 0.5, "theta0": 0.125, "mass_scale": 1.0}
    assert space.build(point) == ([0.125, 0.0], [0.5])
    assert Replay("pendulum", gains=(5.0, 0.5, 1.0))(point, problem) == (
        "ctpg simulate pendulum --gains 5.0,0.5,1.0 --scenario theta_ref=0.5,theta0=0.125,mass_scale=1.0")
    rebuilt = problem.scenarios.select(point)  # what simulate does with the line: the nominal plant, off the grid
    np.testing.assert_array_equal(rebuilt.x0, [[0.125, 0.0]])
    np.testing.assert_array_equal(problem.with_(scenarios=rebuilt).theta, [[1.0, 1.0]])
    scen = space.sample(3, 0)  # and what the search flies: the nominal plant too
    np.testing.assert_array_equal(problem.with_(scenarios=scen).theta, [[1.0, 1.0]] * 3)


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


@pytest.mark.parametrize("command", ["validate", "falsify"])
def test_a_bad_validation_range_is_named_by_its_key_path_before_anything_is_made(tmp_path, capsys, monkeypatch, command):
    """#36 item 8: ``validation.ranges.theta0``, with ``.ranges`` (the section's re-wording said ``validation.theta0``);
    a plant-parameter range outside the plant's by its key too (it said ``validation.ranges mass_scale``)."""
    from ctpg.cli import main as cli

    monkeypatch.chdir(tmp_path)
    cfg = tmp_path / "v.toml"
    size = ["--budget", "4"] if command == "falsify" else ["--samples", "4"]
    for table, message in (("theta0 = [0.0, inf]", "validation.ranges.theta0: must be [low, high], two finite numbers, got [0.0, inf]"),
                           ("theta0 = [1.0, 0.0]", "validation.ranges.theta0: is empty: needs low < high, got [1.0, 0.0]"),
                           ("mass_scale = [-1.0, 2.0]", "validation.ranges.mass_scale: must be > 0, got -1")):
        cfg.write_text(f"[validation.ranges]\n{table}\n")
        assert cli.main([command, "pendulum", "--config", str(cfg), "--gains", "5,0.5,1", *size, "--no-progress"]) == 2
        assert capsys.readouterr().err.strip().endswith(f"error: {message}")
    assert [p.name for p in tmp_path.iterdir()] == ["v.toml"]


def test_scenarios_at_points_builds_each_point_as_the_space_does(pendulum):
    scen = scenarios_at(pendulum, {"theta_ref": np.array([0.4, 0.4])})
    np.testing.assert_array_equal(scen.x0, [[0.125, 0.0], [0.125, 0.0]])
    np.testing.assert_array_equal(scen.r, [[0.4], [0.4]])
