"""The falsifier's searchers and its accounting (issue #37): ctpg.AdjointSearch, NGOpt (nevergrad), CMAES (pycma)
and Uniform on one evaluator reach the resonance's closed-form worst case; forward-solve equivalents, the budget's
unit, and named errors for bad searchers, units and a missing package."""

import importlib
import json

import numpy as np
import pytest

import ctpg
from ctpg.signoff import falsify as fmod
from ctpg.signoff.falsify import CMAES, AdjointSearch, MissingSearchPackage, NGOpt, Uniform, falsify, search_named
from ctpg.signoff.montecarlo import ValidationError
from ctpg.systems.linear import resonance_cost, resonance_problem, resonance_worst

RANGE = {"w": (0.5, 3.0)}


@pytest.fixture(scope="module")
def resonance():
    return resonance_problem()


@pytest.fixture(scope="module")
def J_star():
    """The largest cost over the range: a dense grid of the closed form, refined."""
    return resonance_worst(RANGE["w"])[1]


@pytest.mark.parametrize("search, tol", [
    (AdjointSearch(), 1e-5),   # 4.9e-7 short at budget 40, seed 0
    (NGOpt(), 1e-6),           # 4e-10 (NGOpt picks COBYLA here)
    (CMAES(), 1e-3),           # 1.0e-4
    (Uniform(), 3e-2),         # 1.9e-2: blind samples are the loosest
])
@pytest.mark.slow
def test_each_searcher_reaches_the_closed_form_worst_case(resonance, J_star, search, tol):
    """Budget 40 evaluations, seed 0, on the same evaluator: the best cost within ``tol`` (relative) of the closed-form
    maximum and never above it, its cost the closed form's at its frequency (the evaluator's scenario), the result
    named by the searcher, and the trace the running best."""
    f = falsify(resonance, resonance.p0, ranges=RANGE, budget=40, seed=0, search=search, solve_ratio=3.0)
    best = f.worst[0]
    assert f.search == search.name and f.evaluations == 40 and f.failures == 0
    assert J_star * (1 - tol) <= best["cost"] <= J_star * (1 + 1e-7)
    assert best["cost"] == pytest.approx(resonance_cost(best["values"]["w"]), rel=1e-6)
    assert f.trace[-1] == best["cost"] and np.all(np.diff(f.trace) >= 0)
    assert (f.gradient_evaluations > 0) == search.gradients


def test_the_black_box_searchers_are_reproducible_from_the_seed(resonance):
    """The same seed gives the same scenarios (nevergrad's parametrization and pycma are seeded from it); CMA-ES
    from another seed starts elsewhere."""
    for search in (NGOpt(), CMAES()):
        a, b = (falsify(resonance, resonance.p0, ranges=RANGE, budget=12, seed=3, search=search) for _ in range(2))
        np.testing.assert_array_equal(a.points["w"], b.points["w"])
    c = falsify(resonance, resonance.p0, ranges=RANGE, budget=12, seed=4, search=CMAES())
    assert not np.array_equal(a.points["w"], c.points["w"])


@pytest.mark.parametrize("budget", [1, 3, 7, 13, 30])
def test_a_forward_solve_budget_is_spent_and_never_exceeded(resonance, budget):
    """budget_unit='forward_solves', a cost with its gradient given as 2.5: the forward-solve equivalents are the
    cost-only evaluations plus 2.5 per gradient one, never above the budget and less than one short of it."""
    f = falsify(resonance, resonance.p0, ranges=RANGE, budget=budget, seed=1, starts=2, budget_unit="forward_solves",
                solve_ratio=2.5)
    n_grad = int(np.sum(f.gradients))
    assert f.gradient_evaluations == n_grad and len(f.gradients) == f.evaluations
    assert f.forward_solves == pytest.approx((f.evaluations - n_grad) + 2.5 * n_grad, abs=1e-12)
    assert budget - 1 < f.forward_solves <= budget + 1e-9
    assert np.all(np.diff(f.spent) > 0) and f.spent[-1] == f.forward_solves
    if budget >= 13:
        assert n_grad >= 2  # the ascent ran (at 30: a quarter on samples, the rest climbing)
    data = f.to_json()
    assert data["budget_unit"] == "forward_solves" and data["solve_ratio"] == 2.5 and data["solve_ratio_source"] == "given"
    assert data["cost_evaluations"] + data["gradient_evaluations"] == data["evaluations"]


def test_the_accounting_in_evaluations_with_the_measured_ratio(resonance):
    """budget_unit='evaluations' (the default): every evaluation counts one and the budget is spent exactly; the
    ratio is measured on the problem (solve_ratio_source 'measured'), and the forward-solve equivalents are the
    cost-only evaluations plus the ratio per gradient evaluation. A search without gradients spends one forward
    solve per evaluation and measures nothing."""
    f = falsify(resonance, resonance.p0, ranges=RANGE, budget=20, seed=0)
    data = json.loads(json.dumps(f.to_json()))
    assert data["evaluations"] == 20 and data["budget_unit"] == "evaluations" and data["solve_ratio_source"] == "measured"
    r = data["solve_ratio"]
    assert np.isfinite(r) and r > 0 and data["gradient_evaluations"] >= 5
    assert data["forward_solves"] == pytest.approx(data["cost_evaluations"] + r * data["gradient_evaluations"], rel=1e-12)
    assert data["wall_s"] > 0 and data["cpu_s"] > 0  # both reported (their values are the machine's)
    for search in (Uniform(), NGOpt()):
        g = falsify(resonance, resonance.p0, ranges=RANGE, budget=9, seed=0, search=search, budget_unit="forward_solves")
        assert g.evaluations == 9 and g.forward_solves == 9 and g.solve_ratio is None and g.gradient_evaluations == 0
        assert g.to_json()["solve_ratio_source"] is None


def test_sample_search_is_the_uniform_searcher(resonance):
    a = fmod.sample_search(resonance, resonance.p0, ranges=RANGE, budget=7, seed=5)
    b = falsify(resonance, resonance.p0, ranges=RANGE, budget=7, seed=5, search=Uniform())
    assert a.search == b.search == "uniform" and a.costs.tolist() == b.costs.tolist()


@pytest.mark.slow
def test_black_box_searches_take_the_robustness_objective():
    """CMA-ES on the least robustness of u = k (r - x1) on 1/(s (s + a)), k = 4, a in [1, 3]: the overshoot bound's
    robustness is least at a = 1, max_fraction - overshoot(4, 1) (tests/test_falsify.py's known answer), reached
    within 1e-3 in 20 evaluations (it gets within 1e-4)."""
    from ctpg.systems.linear import second_order_overshoot, second_order_problem

    reqs = (ctpg.overshoot(lambda t, x, xc, y, u, r: x[0], max_fraction=0.2, label="x1"),)
    prob = second_order_problem(4.0, T=20.0, requirements=reqs)
    f = falsify(prob, prob.p0, ranges={"a": (1.0, 3.0)}, budget=20, seed=0, search=CMAES())
    assert f.objective == "robustness" and f.evaluations == 20
    assert f.least_robustness == pytest.approx(0.2 - second_order_overshoot(4.0, 1.0), abs=1e-3)
    assert f.worst[0]["requirement"] == "overshoot"


@pytest.mark.parametrize("kw, message", [
    ({"search": "cma"}, r"falsify.search: must be a searcher \(ctpg.AdjointSearch\(\)"),
    ({"budget_unit": "solves"}, "falsify.budget_unit: must be one of evaluations, forward_solves"),
    ({"solve_ratio": 0.0}, "falsify.solve_ratio: must be a positive number"),
    ({"solve_ratio": float("nan")}, "falsify.solve_ratio"),
])
def test_bad_searchers_and_units_are_named(resonance, kw, message):
    with pytest.raises(ValidationError, match=message):
        falsify(resonance, resonance.p0, ranges=RANGE, budget=5, **kw)


def test_bad_names_and_settings_and_a_missing_package_are_named(monkeypatch):
    with pytest.raises(ValidationError, match="--search: unknown search 'nelder'; known: adjoint, ngopt, cma, uniform, adjoint\\+ngopt"):
        search_named("nelder", "--search")
    assert isinstance(search_named("cma"), CMAES) and isinstance(search_named("uniform"), Uniform)
    with pytest.raises(ValidationError, match="falsify.starts: must be a positive integer"):
        AdjointSearch(starts=0)
    with pytest.raises(ValidationError, match=r"falsify.explore: must be a fraction of the budget in \(0, 1\), got 1.0"):
        AdjointSearch(explore=1.0)
    with pytest.raises(ValidationError, match=r"falsify.explorer: must be a searcher on costs alone"):
        AdjointSearch(explorer=AdjointSearch())
    with pytest.raises(ValidationError, match="falsify.min_steps: must be an integer >= 0"):
        AdjointSearch(min_steps=-1)
    with pytest.raises(ValidationError, match=r"falsify.search.sigma0: must be in \(0, 1\]"):
        CMAES(sigma0=0.0)
    with pytest.raises(ValidationError, match="falsify.search.popsize"):
        CMAES(popsize=1)
    real = importlib.import_module

    def missing(name, *a, **k):
        if name in ("nevergrad", "cma"):
            raise ImportError(f"No module named {name!r}")
        return real(name, *a, **k)

    monkeypatch.setattr(importlib, "import_module", missing)
    for search, name, module in ((NGOpt(), "ngopt", "nevergrad"), (CMAES(), "cma", "cma"),
                                 (search_named("adjoint+ngopt"), "ngopt", "nevergrad")):  # its global phase's package
        with pytest.raises(MissingSearchPackage, match=rf"the {name} search needs the '{module}' package, which is not "
                           r"installed: pip install 'ctpg\[search\]'"):
            search.check_available()
    assert issubclass(MissingSearchPackage, ValidationError)


def test_the_command_line_runs_the_named_searchers_and_reports_the_accounting(tmp_path, capsys, monkeypatch):
    """`ctpg falsify ... --search ngopt,cma --budget-unit forward_solves`: one result per searcher plus the uniform
    baseline, each spending the budget in forward solves, the report naming the unit; an unknown searcher and a
    missing package are refused in one line (exit 2) before any folder is made."""
    from ctpg.cli import main as cli

    cfg = tmp_path / "resonance.toml"
    cfg.write_text("[validation.ranges]\nw = [0.5, 3.0]\n")
    out = tmp_path / "f"
    argv = ["falsify", "ctpg.systems.linear:resonance_problem", "--config", str(cfg), "--budget", "10", "--no-progress",
            "--no-figures"]
    assert cli.main([*argv, "--search", "ngopt,cma", "--budget-unit", "forward_solves", "--out", str(out), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert [r["search"] for r in res["searches"]] == ["ngopt", "cma", "uniform"]
    assert all(r["evaluations"] == 10 and r["forward_solves"] == 10 and r["budget_unit"] == "forward_solves"
               for r in res["searches"])
    report = (out / "report.md").read_text()
    assert "Budget: 10 forward-solve equivalents" in report and "`--budget-unit forward_solves`" in report
    assert "| ngopt | 10 (10) |" in report and "The cma search: CMA-ES by the cma package" in report
    assert cli.main([*argv, "--search", "adjoint,nelder", "--out", str(tmp_path / "g")]) == 2
    assert "--search: unknown search 'nelder'; known: adjoint, ngopt, cma, uniform, adjoint+ngopt" in capsys.readouterr().err
    real = importlib.import_module
    monkeypatch.setattr(importlib, "import_module",
                        lambda name, *a, **k: (_ for _ in ()).throw(ImportError(name)) if name == "cma" else real(name, *a, **k))
    assert cli.main([*argv, "--search", "cma", "--out", str(tmp_path / "g")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "the cma search needs the 'cma' package" in err and "ctpg[search]" in err
    assert not (tmp_path / "g").exists()



@pytest.mark.slow
def test_the_2d_known_answer_of_the_comparison_is_the_simulated_cost(resonance):
    """docs/examples/falsification_search.py's closed form (resonance_cost with the phase z_0 = (0, 0, s, 1)) is the
    cost ctpg simulates at three points of its box (rel 1e-6), and its worst case the larger of the two corners'."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "docs" / "examples" / "falsification_search.py"
    spec = importlib.util.spec_from_file_location("falsification_search", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    ranges = {"w": (0.5, 3.0), "x[2]": (-1.0, 1.0)}
    f = falsify(resonance, resonance.p0, ranges=ranges, budget=3, seed=2, search=Uniform())
    for w, s, cost in zip(f.points["w"], f.points["x[2]"], f.costs):
        assert cost == pytest.approx(resonance_cost(w, phase=s), rel=1e-6)
    w_star, s_star, J_star = mod.worst_2d()
    # docs/falsification.md's known answer
    assert (w_star, s_star, J_star) == (pytest.approx(1.4053, abs=1e-4), 1.0, pytest.approx(238.935460, rel=1e-8))
    assert resonance_worst((0.5, 3.0), phase=-1.0)[1] == pytest.approx(0.833 * J_star, rel=1e-3)  # the other corner's peak


RANGE_2D = {"w": (0.5, 3.0), "x[2]": (-1.0, 1.0)}


@pytest.mark.slow
def test_the_adjoint_search_with_ngopts_global_phase(resonance):
    """``adjoint+ngopt``: NGOpt spends the global phase (30 %), the adjoint's ascents the rest. On the 2-D resonance
    at 100 forward solves (a cost with its gradient counted 4.523), it reaches the closed-form worst case in every
    seed, where the uniform global phase stops short (below 0.9 of J* in one of seeds 0 to 2); below one six-step
    ascent (20 forward solves) the whole budget is NGOpt's, scenario for scenario."""
    search = search_named("adjoint+ngopt")
    assert search.explorer == NGOpt() and fmod.search_label(search) == "adjoint+ngopt"
    J = max(resonance_worst(RANGE_2D["w"], phase=s)[1] for s in (-1.0, 1.0))  # J is convex in s: a side of the box
    found = {}
    for name, s in (("hybrid", search), ("adjoint", AdjointSearch())):
        for seed in (0, 1, 2):
            f = falsify(resonance, resonance.p0, ranges=RANGE_2D, budget=100, seed=seed, search=s,
                        budget_unit="forward_solves", solve_ratio=4.523)
            found[name, seed] = f.worst[0]["cost"] / J
            assert f.forward_solves <= 100 + 1e-9 and f.search == fmod.search_label(s)
    assert min(found["hybrid", s] for s in (0, 1, 2)) >= 1 - 1e-5, found
    assert min(found["adjoint", s] for s in (0, 1, 2)) < 0.9, found
    a = falsify(resonance, resonance.p0, ranges=RANGE_2D, budget=20, seed=3, search=search, budget_unit="forward_solves",
                solve_ratio=4.523)
    b = falsify(resonance, resonance.p0, ranges=RANGE_2D, budget=20, seed=3, search=NGOpt(), budget_unit="forward_solves",
                solve_ratio=4.523)
    assert a.gradient_evaluations == 0 and a.evaluations == 20
    np.testing.assert_array_equal(a.points["w"], b.points["w"])


@pytest.mark.slow
def test_the_8d_known_answer_and_the_adjoint_search_on_it():
    """ctpg.systems.linear.box_problem: the enumerated worst vertex's cost is the simulated one (to 1e-8); J is a
    convex quadratic (M positive definite), so nothing inside the box beats it; the adjoint search reaches it
    at 100 forward solves in seeds 0 to 2 (docs/falsification.md, the 8-D table: every seed), where NGOpt's
    global phase leads the hybrid's ascents to another vertex (0.897 of J*)."""
    from ctpg.systems.linear import BOX_N, box_matrices, box_problem, box_worst

    prob = box_problem()
    x_star, J_star, J_2 = box_worst()
    assert np.all(np.linalg.eigvalsh(box_matrices()[2]) > 0) and J_2 < J_star
    at = {f"x[{i}]": ((v - 1e-12, v) if v > 0 else (v, v + 1e-12)) for i, v in enumerate(x_star)}
    sim = falsify(prob, prob.p0, ranges=at, budget=1, search=Uniform()).costs[0]
    assert sim == pytest.approx(J_star, rel=1e-8)
    box = {f"x[{i}]": (-1.0, 1.0) for i in range(BOX_N)}
    for seed in (0, 1, 2):
        f = falsify(prob, prob.p0, ranges=box, budget=100, seed=seed, budget_unit="forward_solves", solve_ratio=4.523)
        assert f.worst[0]["cost"] == pytest.approx(J_star, rel=1e-6)
        assert f.worst[0]["cost"] <= J_star * (1 + 1e-7)
    h = falsify(prob, prob.p0, ranges=box, budget=100, seed=0, search=search_named("adjoint+ngopt"),
                budget_unit="forward_solves", solve_ratio=4.523)
    assert h.worst[0]["cost"] / J_star == pytest.approx(0.896695, abs=1e-5)
