"""The falsifier's searchers at equal forward-solve cost on a 2-D known answer (docs/falsification.md, issue #37):
the resonance problem (ctpg.systems.linear.resonance_problem) driven at the frequency w in [0.5, 3] with the
forcing's initial sine component s = x[2] in [-1, 1] (z_0 = (0, 0, s, 1)), the cost int_0^20 x^2 dt in closed form
(Van Loan 1978: ctpg.systems.linear.resonance_cost with phase = x[2]). Each searcher (the adjoint, nevergrad's
NGOpt, CMA-ES, uniform) gets the same forward-solve budget (--budget-unit forward_solves: a cost with its gradient
counts the ratio measured here), 10 seeds per budget; the adjoint is also run at the same budget in evaluations
(a cost with its gradient counted as one) to show what that unit hides.

    python docs/examples/falsification_search.py                # writes docs/falsification/search/
    python docs/examples/falsification_search.py --ratio 4.523  # the same with the committed run's measured ratio

The ratio is measured by timing, so it varies from run to run and machine to machine (4.0 to 8.3 here while the
machine was shared), and with it the adjoint's rows; ``--ratio R`` gives it instead (the committed artefact's
is in its JSON, ``solve_ratio``).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

import ctpg
from ctpg.systems.linear import resonance_worst

OUT = Path(__file__).resolve().parents[1] / "falsification" / "search"
RANGE = {"w": (0.5, 3.0), "x[2]": (-1.0, 1.0)}
BUDGETS = (20, 30, 100, 300)
SEEDS = tuple(range(10))


def worst_2d() -> tuple[float, float, float]:
    """``(w*, s*, J*)``, the largest cost over the box: ``J`` is a convex quadratic in ``s`` (a Gramian's form), so
    its maximum over ``s`` is at ``s = -1`` or ``1``; over ``w``, ``resonance_worst`` at each."""
    best = (0.0, 0.0, -np.inf)
    for s in (-1.0, 1.0):
        w, J = resonance_worst(RANGE["w"], phase=s)
        if J > best[2]:
            best = (w, s, J)
    return best


def measure_ratio(problem, ranges=RANGE, points=([0.25, 0.25], [0.5, 0.5], [0.75, 0.9]), repeats: int = 31) -> float:
    """The ratio of a cost with gradient to a cost alone (wall time, single scenarios), as ``ctpg.falsify``
    measures it (the least time of each) but over more pairs and at three points of the box (the median of the
    three). (The committed run's 4.523 was the median of paired ratios, which reads higher under load.)"""
    from ctpg.signoff.falsify import _Evaluator, _space
    from ctpg.solve.gradients import Interpolating

    ev = _Evaluator(problem, problem.p0, _space(problem, ranges), Interpolating(), 1)
    ratios = []
    for u in points:
        t_cost, t_grad = ev.timings(np.array(u, float), repeats)
        ratios.append(float(np.min(t_grad) / np.min(t_cost)))
    return float(np.median(ratios))


def arguments(argv: list[str] | None, doc: str):
    """The comparison scripts' options: ``--ratio`` and ``--out``."""
    import argparse

    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--ratio", type=float, help="a cost with its gradient in forward solves (default: measured)")
    ap.add_argument("--out", type=Path, default=OUT, help="output folder (default docs/falsification/search)")
    return ap.parse_args(argv)


def compare(problem, ranges, J_star: float, runs: dict, ratio: float) -> list[dict]:
    """Each searcher of ``runs`` (name -> (searcher, budget unit)) at every budget and seed: the fraction of ``J*``
    found, the forward solves, evaluations and gradients spent (medians over the seeds), printed as it goes."""
    from ctpg.signoff.falsify import falsify

    rows = []
    for name, (search, unit) in runs.items():
        for budget in BUDGETS:
            fr, fs, ev, ng, wall = [], [], [], [], []
            for seed in SEEDS:
                f = falsify(problem, problem.p0, ranges=ranges, budget=budget, seed=seed, search=search, budget_unit=unit,
                            solve_ratio=ratio)
                fr.append(f.worst[0]["cost"] / J_star)
                fs.append(f.forward_solves)
                ev.append(f.evaluations)
                ng.append(f.gradient_evaluations)
                wall.append(f.wall_s)
            row = {"search": name, "budget": budget, "budget_unit": unit, "fraction": fr, "median": float(np.median(fr)),
                   "min": float(np.min(fr)), "max": float(np.max(fr)), "forward_solves_median": float(np.median(fs)),
                   "evaluations_median": float(np.median(ev)), "gradient_evaluations_median": float(np.median(ng)),
                   "wall_s_median": float(np.median(wall))}
            rows.append(row)
            print(f"{name:32s} {budget:4d} {unit:15s}: median {row['median']:.6f} min {row['min']:.6f} "
                  f"(forward solves {row['forward_solves_median']:.1f}, evaluations {row['evaluations_median']:.0f}, "
                  f"with gradient {row['gradient_evaluations_median']:.0f})", flush=True)
    return rows


def main(argv: list[str] | None = None) -> None:
    args = arguments(argv, __doc__)
    from ctpg.reporting.files import write_json
    from ctpg.signoff.falsify import CMAES, AdjointSearch, NGOpt, Uniform, falsify, search_named
    from ctpg.systems.linear import resonance_problem

    ctpg.set_dtype("float64")
    problem = resonance_problem()
    w_star, s_star, J_star = worst_2d()
    check = falsify(problem, problem.p0, ranges={"w": (w_star - 1e-9, w_star + 1e-9), "x[2]": (s_star - 1e-9, s_star)},
                    budget=1, search=Uniform())
    assert abs(check.costs[0] / J_star - 1) < 1e-6, (check.costs[0], J_star)  # the closed form is the simulated cost
    ratio = measure_ratio(problem) if args.ratio is None else args.ratio
    print(f"J* = {J_star:.6f} at w = {w_star:.6f}, s = {s_star:+.0f}; a cost with its gradient = {ratio:.3f} forward solves")
    runs = {"adjoint": (AdjointSearch(), "forward_solves"), "ngopt": (NGOpt(), "forward_solves"),
            "cma": (CMAES(), "forward_solves"), "uniform": (Uniform(), "forward_solves"),
            "adjoint, budget in evaluations": (AdjointSearch(), "evaluations"),
            "adjoint, starts=1 (section 3)": (AdjointSearch(starts=1), "forward_solves"),
            "adjoint+ngopt (section 3)": (search_named("adjoint+ngopt"), "forward_solves")}
    rows = compare(problem, RANGE, J_star, runs, ratio)
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "resonance_2d.json", {
        "command": "python docs/examples/falsification_search.py", "ranges": {k: list(v) for k, v in RANGE.items()},
        "w_star": w_star, "s_star": s_star, "J_star": J_star, "solve_ratio": ratio,
        "solve_ratio_source": "measured" if args.ratio is None else "given", "seeds": list(SEEDS),
        "budgets": list(BUDGETS), "rows": rows, "python": sys.version.split()[0], "written": time.strftime("%Y-%m-%d")})
    (out / "table.md").write_text(table(rows))
    figure(rows, ratio, out / "resonance_2d.png")


def table(rows: list[dict]) -> str:
    """The markdown table: median (min) of the fraction of J* found, per searcher and budget."""
    names = list(dict.fromkeys(r["search"] for r in rows))
    lines = ["| budget (forward solves; evaluations for the budget-in-evaluations column) | " + " | ".join(names) + " |",
             "| --- |" + " --- |" * len(names)]
    for b in BUDGETS:
        cells = []
        for n in names:
            (r,) = [r for r in rows if r["search"] == n and r["budget"] == b]
            spent = f", {r['forward_solves_median']:.0f} forward solves" if r["budget_unit"] == "evaluations" else ""
            cells.append(f"{r['median']:.4f} (min {r['min']:.4f}{spent})")
        lines.append(f"| {b} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def figure(rows: list[dict], ratio: float, path: Path,
           title: str = "2-D resonance known answer: the searchers at equal forward-solve cost") -> None:
    """The shortfall 1 - J_found / J* against the forward-solve budget: median (line) and range over the seeds (band)."""
    from ctpg.reporting.figures import new_figure, save

    fig = new_figure((7.0, 4.2))
    ax = fig.add_subplot(1, 1, 1)
    for name in dict.fromkeys(r["search"] for r in rows):
        rs = [r for r in rows if r["search"] == name]
        x = np.array([r["forward_solves_median"] for r in rs]) if "evaluations" in name else np.array([r["budget"] for r in rs])
        med = np.maximum([1 - r["median"] for r in rs], 1e-12)
        lo, hi = np.maximum([1 - r["max"] for r in rs], 1e-12), np.maximum([1 - r["min"] for r in rs], 1e-12)
        (line,) = ax.plot(x, med, "o-" if "evaluations" not in name else "s--", label=name)
        ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.15)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(f"forward-solve equivalents spent (a cost with its gradient = {ratio:.2f})")
    ax.set_ylabel("shortfall 1 - J_found / J*")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, title="median; band: range over 10 seeds", title_fontsize=8)
    ax.set_title(title, fontsize=10)
    save(fig, path)


if __name__ == "__main__":
    main()
