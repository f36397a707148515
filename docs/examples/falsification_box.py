"""The falsifier's searchers at equal forward-solve cost on an 8-D known answer (docs/falsification.md, issue #37):
ctpg.systems.linear.box_problem, the cost int_0^5 x^T Q x dt of a stable x' = A x from the initial state x_0 in the box
[-1, 1]^8. J = x_0^T M x_0 is a convex quadratic, so its maximum is at a vertex: box_worst enumerates the 256 (the
second-best vertex, other than -x_0*, is 0.953 of J*). Each searcher (the adjoint, adjoint+ngopt, nevergrad's NGOpt,
CMA-ES, uniform) gets the same forward-solve budget, 10 seeds per budget.

    python docs/examples/falsification_box.py --ratio R   # writes docs/falsification/search/box_8d.{json,png}, table_8d.md

Without --ratio the cost-with-gradient ratio is measured (a timing: it moves with the machine's load).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

import ctpg
from ctpg.systems.linear import BOX_N, box_problem, box_worst

sys.path.insert(0, str(Path(__file__).resolve().parent))
from falsification_search import BUDGETS, SEEDS, arguments, compare, figure, measure_ratio, table

RANGE = {f"x[{i}]": (-1.0, 1.0) for i in range(BOX_N)}


def main(argv: list[str] | None = None) -> None:
    args = arguments(argv, __doc__)
    from ctpg.reporting.files import write_json
    from ctpg.signoff.falsify import CMAES, NGOpt, Uniform, falsify, search_named

    ctpg.set_dtype("float64")
    problem = box_problem()
    x_star, J_star, J_2 = box_worst()
    at = {k: (v - 1e-12, v) if v > 0 else (v, v + 1e-12) for k, v in zip(RANGE, x_star)}
    check = falsify(problem, problem.p0, ranges=at, budget=1, search=Uniform())
    assert abs(check.costs[0] / J_star - 1) < 1e-6, (check.costs[0], J_star)  # the closed form is the simulated cost
    points = [np.full(BOX_N, u) for u in (0.25, 0.5, 0.8)]
    ratio = measure_ratio(problem, RANGE, points) if args.ratio is None else args.ratio
    print(f"J* = {J_star:.6f} at x0 = {x_star.tolist()}; second vertex {J_2 / J_star:.4f} of J*; "
          f"a cost with its gradient = {ratio:.3f} forward solves", flush=True)
    unit = "forward_solves"
    runs = {"adjoint": (search_named("adjoint"), unit), "ngopt": (NGOpt(), unit), "cma": (CMAES(), unit),
            "uniform": (Uniform(), unit), "adjoint+ngopt (section 3)": (search_named("adjoint+ngopt"), unit)}
    rows = compare(problem, RANGE, J_star, runs, ratio)
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "box_8d.json", {
        "command": "python docs/examples/falsification_box.py" + (f" --ratio {args.ratio}" if args.ratio else ""),
        "ranges": {k: list(v) for k, v in RANGE.items()}, "x_star": x_star.tolist(), "J_star": J_star,
        "second_vertex_fraction": J_2 / J_star, "solve_ratio": ratio,
        "solve_ratio_source": "measured" if args.ratio is None else "given", "seeds": list(SEEDS),
        "budgets": list(BUDGETS), "rows": rows, "python": sys.version.split()[0], "written": time.strftime("%Y-%m-%d")})
    (out / "table_8d.md").write_text(table(rows).replace("(forward solves; evaluations for the budget-in-evaluations column)",
                                                         "(forward solves)"))
    figure(rows, ratio, out / "box_8d.png", "8-D box known answer (worst vertex): the searchers at equal forward-solve cost")


if __name__ == "__main__":
    main()
