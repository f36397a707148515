"""Time-domain requirement objects (ctpg.model.timedomain) and their known answers in the tuning.

``u = k (r - x_1)`` on ``1 / (s (s + a))`` (a = 1), a unit step from rest, cost
``int (r - x_1)^2 + 0.01 u^2 dt``: ``J(k) = (1 + 0.01 k^2)(1 + 1/k)/2`` is least at ``k* = 3.5247``.
A hard requirement must stop ``k`` exactly where it binds, from a feasible and from an infeasible
start: an overshoot of at most 10 % at ``zeta = 0.5912`` (``k = 0.71538``), ``|u| <= 2`` at ``k = 2``
(``max |u| = k`` at ``t = 0+``), "reach 0.9 by 0.8 s" where ``x_1(0.8) = 0.9``; an inactive one
leaves ``k*``; a soft one is the weighted penalty's optimum.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
import scipy.optimize as so

import ctpg
from ctpg.errors import RequirementError
from ctpg.optimise.mining import AbstractMining
from ctpg.systems.linear import (
    second_order_cost,
    second_order_gain,
    second_order_overshoot,
    second_order_parameters,
    second_order_problem,
    second_order_step,
)

x1 = lambda t, x, xc, y, u, r: x[0]
u0 = lambda t, x, xc, y, u, r: u[0]
PHASES = (ctpg.BFGS(iterations=60),)


# ---------------------------------------------------------------- the objects
@pytest.mark.parametrize("make, message", [
    (lambda: ctpg.Always(x1), r"Always\.upper/lower: give at least one bound"),
    (lambda: ctpg.Always(x1, upper=1.0, lower=2.0), r"Always\.lower: must be <= upper, got 2\.0"),
    (lambda: ctpg.Eventually(x1, upper=1.0, during=(2.0, 1.0)), r"Eventually\.during: needs t_a <= t_b, got \(2\.0, 1\.0\)"),
    (lambda: ctpg.Always(x1, upper=1.0, during=(0.0, float("inf"))), r"Always\.during: must be \(t_a, t_b\)"),
    (lambda: ctpg.Always(x1, upper="1"), r"Always\.upper: must be a number or a function"),
    (lambda: ctpg.Always(x1, upper=1.0, weight=0.0), r"Always\.weight: must be a number > 0, got 0\.0"),
    (lambda: ctpg.Always(x1, upper=1.0, name="over shoot"), r"Always\.name: must be an identifier"),
    (lambda: ctpg.Always(1.0, upper=1.0), r"Always\.signal: must be a function"),
    (lambda: ctpg.overshoot(x1, max_fraction=-0.1), r"overshoot\.max_fraction: must be a number >= 0, got -0\.1"),
    (lambda: ctpg.magnitude(x1, max_abs=0.0), r"magnitude\.max_abs: must be a number > 0, got 0\.0"),
])
def test_bad_objects_are_refused_naming_the_field(make, message):
    with pytest.raises(RequirementError, match=message):
        make()


def test_the_window_resolves_open_ends_on_the_horizon():
    assert ctpg.settling(x1, after=1.5).window((0.0, 3.0)) == (1.5, 3.0)
    assert ctpg.rise(x1, by=0.5).window((0.0, 3.0)) == (0.0, 0.5)
    assert ctpg.Always(x1, upper=1.0).window((0.0, 3.0)) == (0.0, 3.0)
    with pytest.raises(RequirementError, match=r"\(0, 4\) must lie in the horizon t_span = \(0, 3\)"):
        ctpg.rise(x1, by=4.0).window((0.0, 3.0))


# ---------------------------------------------------------------- known answers in the tuning
def k_overshoot(fraction: float = 0.1) -> float:
    zeta = so.brentq(lambda z: math.exp(-math.pi * z / math.sqrt(1 - z * z)) - fraction, 0.05, 0.999, xtol=1e-15)
    return (1 / (2 * zeta)) ** 2


def k_rise(by: float = 0.8, fraction: float = 0.9) -> float:
    return so.brentq(lambda k: second_order_step(by, k) - fraction, 3.6, 19.0, xtol=1e-14)


K_FREE = so.minimize_scalar(second_order_cost, bounds=(0.5, 19.0), method="bounded", options={"xatol": 1e-10}).x


@functools.cache
def problem(which: str):
    req = {"overshoot": ctpg.overshoot(x1, max_fraction=0.1), "u_max": ctpg.magnitude(u0, max_abs=2.0, name="u_max"),
           "rise": ctpg.rise(x1, by=0.8), "inactive": ctpg.magnitude(u0, max_abs=5.0, name="inactive"),
           "soft": ctpg.overshoot(x1, max_fraction=0.1, hard=False, weight=30.0, name="soft")}[which]
    return second_order_problem(1.0, requirements=(req,))


@pytest.mark.parametrize("which, starts, k_bound", [
    ("overshoot", (0.3, 3.0), k_overshoot()),
    ("u_max", (1.0, 5.0), 2.0),
    ("rise", (8.0, 1.0), k_rise()),
])
@pytest.mark.slow
def test_a_hard_time_domain_requirement_stops_the_gain_where_it_binds(which, starts, k_bound):
    assert (k_bound < K_FREE) == (which != "rise")  # each binds: the free optimum violates it
    for start in starts:  # feasible, then infeasible
        res = ctpg.tune(problem(which), phases=PHASES, p0=second_order_parameters(start))
        assert second_order_gain(res.params_final) == pytest.approx(k_bound, rel=2e-5), start
        last = res.history[-1].extra
        assert last[f"{which}_violations"] == 0 and -1e-5 <= last[f"{which}_worst"] <= 0 and last["infeasible"] == 0
        assert res.state.multipliers.lam[0][0, 0] > 0  # active


@pytest.mark.slow
def test_an_inactive_time_domain_requirement_leaves_the_unconstrained_optimum():
    res = ctpg.tune(problem("inactive"), phases=PHASES, p0=second_order_parameters(1.0))
    assert second_order_gain(res.params_final) == pytest.approx(K_FREE, rel=1e-4)
    assert res.history[-1].extra["inactive_worst"] == pytest.approx(-(5.0 - K_FREE), rel=1e-3)
    assert res.state.multipliers.lam[0][0, 0] == 0.0


@pytest.mark.slow
def test_a_soft_time_domain_requirement_is_its_weighted_penalty():
    """``J(k) + 30 max(0, overshoot(k) - 0.1)^2``, minimised in closed form."""
    merit = lambda k: second_order_cost(k) + 30.0 * max(0.0, second_order_overshoot(k) - 0.1) ** 2
    k_soft = so.minimize_scalar(merit, bounds=(0.5, 3.5), method="bounded", options={"xatol": 1e-10}).x
    assert k_overshoot() < k_soft < K_FREE
    res = ctpg.tune(problem("soft"), phases=PHASES, p0=second_order_parameters(1.0))
    assert second_order_gain(res.params_final) == pytest.approx(k_soft, rel=1e-4)
    assert res.history[-1].extra["soft_violations"] == 1  # a penalty, not a constraint: it stays violated
    assert float(np.asarray(res.history[-1].extra["cost"])) == pytest.approx(second_order_cost(k_soft), rel=1e-5)


# ---------------------------------------------------------------- mining, and a requirement that covers none
class _AddScenarios(AbstractMining):
    """Mining that appends the plants ``a`` after the first round (no search)."""

    rounds = 1
    evaluations = 0

    def __init__(self, a: tuple[float, ...]):
        self.a = a

    def find(self, problem, p, round):
        return [{"x0": [0.0, 0.0], "r": [1.0], "labels": {}, "params": {"a": a}, "values": {"a": a}, "cost": 0.0,
                 "status": "ok"} for a in self.a]

    def check(self, problem):
        pass


def overshoot_where(limit: float, name: str = "overshoot", hard: bool = True):
    """The 10 % overshoot bound on the plants with ``a <= limit`` only."""
    return ctpg.overshoot(x1, max_fraction=0.1, where=lambda r, theta: theta[0] <= limit, name=name, hard=hard,
                          **({} if hard else {"weight": 30.0}))


@pytest.mark.slow
def test_mining_extends_a_hard_time_domain_requirements_multipliers_per_covered_scenario():
    """Round 0 on a = 1, 1.2, 3 (the requirement covers the first two; a = 1 binds at k_overshoot());
    mining appends a = 2 (not covered) and a = 0.8 (covered; binds at 0.64 k_overshoot(), zeta = a / (2 sqrt k)).
    The multipliers grow from two rows to three, each old scenario keeping its own and the new one starting at 0."""
    prob = second_order_problem(1.0, a=[1.0, 1.2, 3.0], requirements=(overshoot_where(1.5),))
    seen = []  # (phase, multipliers) at every record
    res = ctpg.tune(prob, phases=PHASES, mining=_AddScenarios((2.0, 0.8)),
                    callback=lambda rec, st: seen.append((rec.phase, st.multipliers)))
    starts = [i for i, (phase, _) in enumerate(seen) if phase == "init"]
    assert len(starts) == 2 and res.state.mining_round == 1
    lam0 = seen[starts[1] - 1][1].lam[0]  # round 0's last: on the three scenarios, a = 1 binds
    assert lam0.shape == (2, 1) and lam0[0, 0] > 0 and lam0[1, 0] == 0.0
    m1 = seen[starts[1]][1]  # the mined round's start: on the five scenarios, rows for the covered 0, 1 and 4
    np.testing.assert_array_equal(m1.scenarios[0], [0, 1, 4])
    # a = 1 keeps its multiplier (round 0's last record precedes its last multiplier update, which moves it
    # by 3e-5), a = 1.2 keeps its zero, and the newly covered a = 0.8 starts at zero
    assert m1.lam[0].shape == (3, 1) and m1.lam[0][0, 0] == pytest.approx(lam0[0, 0], rel=1e-3)
    assert m1.lam[0][1, 0] == 0.0 and m1.lam[0][2, 0] == 0.0
    m = res.state.multipliers
    np.testing.assert_array_equal(m.scenarios[0], [0, 1, 4])
    assert m.lam[0].shape == (3, 1) and m.lam[0][2, 0] > 0 and m.lam[0][0, 0] == 0.0  # a = 0.8 binds now
    assert second_order_gain(res.params_final) == pytest.approx(0.64 * k_overshoot(), rel=2e-5)
    last = res.history[-1].extra
    assert last["overshoot_violations"] == 0 and -1e-5 <= last["overshoot_worst"] <= 0 and last["infeasible"] == 0


def test_multipliers_without_scenario_keys_keep_their_rows_first():
    """A state saved before the multipliers were keyed by scenario: its rows are the first covered ones."""
    from ctpg.optimise.constrained import Multipliers, RequirementsEvaluator
    from ctpg.solve.requirements import RequirementValues

    v = RequirementValues("o", np.zeros((3, 1)), np.zeros((3, 1, 1)), {"scenario": np.array([0, 2, 5])})
    old = Multipliers([np.array([[0.5], [0.25]])], 10.0, 3, 0.0)
    new = RequirementsEvaluator.aligned(old, [v])
    np.testing.assert_array_equal(new.lam[0], [[0.5], [0.25], [0.0]])
    np.testing.assert_array_equal(new.scenarios[0], [0, 2, 5])
    assert (new.mu, new.round) == (10.0, 3) and RequirementsEvaluator.aligned(new, [v]) is new
    fewer = RequirementValues("o", np.zeros((1, 1)), np.zeros((1, 1, 1)), {"scenario": np.array([2])})
    np.testing.assert_array_equal(RequirementsEvaluator.aligned(new, [fewer]).lam[0], [[0.25]])  # keyed: a = 2's


@pytest.mark.slow
def test_a_soft_time_domain_requirement_that_covers_no_scenario_adds_nothing():
    """Its ``where`` selects none of the plants (a = 1): the unconstrained optimum, reported as covering none
    (the hard form: round 0 of the next test)."""
    prob = second_order_problem(1.0, requirements=(overshoot_where(0.5, name="none", hard=False),))
    res = ctpg.tune(prob, phases=PHASES)
    assert second_order_gain(res.params_final) == pytest.approx(K_FREE, rel=1e-4)
    last = res.history[-1].extra
    assert last["none_worst"] == -math.inf and last["none_violations"] == 0 and last["infeasible"] == 0
    assert float(last["cost"]) == pytest.approx(res.history[-1].J, rel=1e-12)  # no penalty term


@pytest.mark.slow
def test_mining_a_scenario_a_requirement_covers_when_it_covered_none():
    """Round 0 on a = 1 (the hard requirement, a <= 0.9, covers none): it adds nothing, the free optimum with
    an empty multiplier, reported as covering none; mining a = 0.8 makes it bind."""
    prob = second_order_problem(1.0, requirements=(overshoot_where(0.9),))
    seen = []  # (record, multipliers, iterate) of every record
    res = ctpg.tune(prob, phases=PHASES, mining=_AddScenarios((0.8,)),
                    callback=lambda rec, st: seen.append((rec, st.multipliers, np.array(st.p, float))))
    second = [i for i, (rec, _, _) in enumerate(seen) if rec.phase == "init"][1]
    rec0, m0, p0 = seen[second - 1]  # round 0's last record
    assert second_order_gain(p0) == pytest.approx(K_FREE, rel=1e-4) and m0.lam[0].shape == (0, 1)
    assert rec0.extra["overshoot_worst"] == -math.inf and rec0.extra["overshoot_violations"] == 0
    assert rec0.extra["infeasible"] == 0 and float(rec0.extra["cost"]) == pytest.approx(rec0.J, rel=1e-12)
    m = res.state.multipliers
    np.testing.assert_array_equal(m.scenarios[0], [1])
    assert m.lam[0].shape == (1, 1) and m.lam[0][0, 0] > 0
    assert second_order_gain(res.params_final) == pytest.approx(0.64 * k_overshoot(), rel=2e-5)
    assert res.history[-1].extra["overshoot_violations"] == 0 and res.history[-1].extra["infeasible"] == 0


def test_an_offset_adds_an_absolute_part_to_the_relative_tolerance():
    """``offset`` writes a spec's ``0.05 |c| + 1``: ``max(fraction |c|, floor) + offset`` on the command's side
    (overshoot) and on both (settling, steady state); a negative one is refused naming it."""
    import jax.numpy as jnp

    sig = x1
    for c, want in ((20.0, 0.05 * 20 + 1.0), (-4.0, 1.5 + 1.0), (0.0, 1.5 + 1.0)):
        r = jnp.array([c])
        s = ctpg.settling(sig, after=1.0, band=0.05, floor=1.5 if c != 20.0 else 0.0, offset=1.0)
        assert float(s.upper(r, None)) == pytest.approx(c + want, abs=1e-14)
        assert float(s.lower(r, None)) == pytest.approx(c - want, abs=1e-14)
    o = ctpg.overshoot(sig, max_fraction=0.1, offset=1.0)
    assert float(o.upper(jnp.array([30.0]), None)) == pytest.approx(34.0, abs=1e-14)
    assert float(o.lower(jnp.array([-30.0]), None)) == pytest.approx(-34.0, abs=1e-14)
    ss = ctpg.steady_state_error(sig, tolerance=0.02, after=2.5, offset=0.5)
    assert float(ss.upper(jnp.array([50.0]), None)) == pytest.approx(51.5, abs=1e-14)
    with pytest.raises(RequirementError, match=r"offset.*must be a number >= 0"):
        ctpg.settling(sig, after=1.0, offset=-1.0)
