"""Scenario grids and seeded random samples."""

import numpy as np
import pytest

from ctpg.scenarios import ScenarioError, Scenarios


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
