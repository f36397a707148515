"""Scenario grids and seeded random samples."""

import numpy as np
import pytest

from ctpg.model.scenarios import ScenarioError, Scenarios


def build(pt):
    return [pt["a"], 0.0], [pt["b"]]


def test_grid_order_first_axis_outermost():
    sc = Scenarios.grid({"a": [1.0, 2.0], "b": [10.0, 20.0, 30.0]}, build)
    assert len(sc) == 6
    np.testing.assert_array_equal(sc.x0[:, 0], [1, 1, 1, 2, 2, 2])
    np.testing.assert_array_equal(sc.r[:, 0], [10, 20, 30, 10, 20, 30])
    assert sc.point(4) == {"a": 2.0, "b": 20.0}
    sub = sc.subset([5, 0])
    np.testing.assert_array_equal(sub.labels["b"], [30.0, 10.0])


def test_random_samples_are_seeded():
    a = Scenarios.sample(20, {"a": (0.0, 1.0), "b": (-1.0, 1.0)}, build, seed=3)
    b = Scenarios.sample(20, {"a": (0.0, 1.0), "b": (-1.0, 1.0)}, build, seed=3)
    c = Scenarios.sample(20, {"a": (0.0, 1.0), "b": (-1.0, 1.0)}, build, seed=4)
    np.testing.assert_array_equal(a.x0, b.x0)
    assert not np.array_equal(a.x0, c.x0)
    assert np.all((a.x0[:, 0] >= 0) & (a.x0[:, 0] < 1)) and np.all(np.abs(a.r) <= 1)


def test_bad_scenarios():
    with pytest.raises(ScenarioError, match="range of 'a' has lower >= upper"):
        Scenarios.sample(3, {"a": (1.0, 1.0)}, build, seed=0)
    with pytest.raises(ScenarioError, match="n must be >= 1"):
        Scenarios.sample(0, {"a": (0.0, 1.0)}, build, seed=0)
    with pytest.raises(ScenarioError, match="x0 has 2 scenarios but r has 3"):
        Scenarios(np.zeros((2, 2)), np.zeros((3, 1)))
    with pytest.raises(ScenarioError, match="finite"):
        Scenarios(np.array([[np.inf]]), np.zeros((1, 1)))


def test_plant_parameter_axes_and_constant_values():
    sc = Scenarios.grid({"a": [1.0, 2.0], "b": [10.0], "k": [0.5, 1.5]}, build, params=("k",))
    np.testing.assert_array_equal(sc.params["k"], [0.5, 1.5, 0.5, 1.5])
    np.testing.assert_array_equal(sc.labels["k"], sc.params["k"])  # a parameter axis is a label too
    sub = sc.subset([3, 0])
    np.testing.assert_array_equal(sub.params["k"], [1.5, 0.5])
    fixed = sc.with_params({"k": 2.0, "m": 3.0})
    np.testing.assert_array_equal(fixed.params["k"], [2.0] * 4)
    np.testing.assert_array_equal(fixed.labels["k"], [2.0] * 4)  # the label follows the parameter
    np.testing.assert_array_equal(fixed.params["m"], [3.0] * 4)
    assert "m" not in fixed.labels
    s = Scenarios.sample(5, {"a": (0.0, 1.0), "b": (0.0, 1.0), "k": (0.8, 1.2)}, build, seed=1, params=("k",))
    assert np.all((s.params["k"] >= 0.8) & (s.params["k"] < 1.2))
    with pytest.raises(ScenarioError, match=r"plant parameter\(s\) \['q'\] are not among the variables"):
        Scenarios.grid({"a": [1.0]}, build, params=("q",))
    with pytest.raises(ScenarioError, match="plant parameter 'k' has non-finite values"):
        Scenarios(np.zeros((1, 2)), np.zeros((1, 1)), params={"k": [np.nan]})


def test_select_by_labels_and_off_the_grid():
    sc = Scenarios.grid({"a": [1.0, 2.0], "b": [10.0, 20.0, 30.0]}, build)
    some = sc.select({"b": 20.0})
    np.testing.assert_array_equal(some.x0[:, 0], [1.0, 2.0])
    one = sc.select({"a": 2.0, "b": 30.0})
    assert len(one) == 1 and one.point(0) == {"a": 2.0, "b": 30.0}
    off = sc.select({"a": 1.5, "b": 25.0})  # every label given: built with the grid's build function
    np.testing.assert_array_equal(off.x0, [[1.5, 0.0]])
    np.testing.assert_array_equal(off.r, [[25.0]])
    with pytest.raises(ScenarioError, match=r"no scenario has \{'a': 1.5\}: a in \[1.0, 2.0\]; b in \[10.0, 20.0, 30.0\]"):
        sc.select({"a": 1.5})
    with pytest.raises(ScenarioError, match=r"unknown scenario label\(s\) \['c'\]"):
        sc.select({"c": 1.0})


def test_sampled_plant_parameters_per_point():
    grid = Scenarios.grid({"a": [1.0, 2.0], "b": [0.0, 5.0]}, lambda pt: ([pt["a"], 0.0], [pt["b"]]))
    rob = grid.with_sampled_params({"k": (0.8, 1.2)}, copies=3, seed=1)
    assert len(rob) == 12
    np.testing.assert_array_equal(rob.labels["a"], np.repeat(grid.labels["a"], 3))
    np.testing.assert_array_equal(rob.params["k"], rob.labels["k"])
    assert np.all((rob.params["k"] >= 0.8) & (rob.params["k"] <= 1.2)) and len(set(rob.params["k"])) == 12
    np.testing.assert_array_equal(rob.params["k"], grid.with_sampled_params({"k": (0.8, 1.2)}, 3, 1).params["k"])
    with pytest.raises(ScenarioError, match="copies: must be >= 1"):
        grid.with_sampled_params({"k": (0.8, 1.2)}, 0, 1)
    with pytest.raises(ScenarioError, match="k: the range needs low < high"):
        grid.with_sampled_params({"k": (1.2, 0.8)}, 2, 1)


def test_a_window_of_a_sample_is_those_points_of_the_whole_draw():
    """Chunk-by-chunk drawing (validate of any N in O(chunk) memory) gives the numbers of one draw,
    which are numpy's default_rng(seed).uniform of each range in turn."""
    ranges = {"a": (0.0, 1.0), "b": (-1.0, 1.0)}
    whole = Scenarios.sample(50, ranges, build, seed=3)
    rng = np.random.default_rng(3)
    np.testing.assert_array_equal(whole.labels["a"], rng.uniform(0.0, 1.0, size=50))
    np.testing.assert_array_equal(whole.labels["b"], rng.uniform(-1.0, 1.0, size=50))
    parts = [Scenarios.sample(50, ranges, build, seed=3, start=a, stop=b) for a, b in ((0, 17), (17, 40), (40, 50))]
    for k in ranges:
        np.testing.assert_array_equal(np.concatenate([q.labels[k] for q in parts]), whole.labels[k])
    with pytest.raises(ScenarioError, match=r"window \[40, 60\) is not inside \[0, 50\)"):
        Scenarios.sample(50, ranges, build, seed=3, start=40, stop=60)
