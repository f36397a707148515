"""``ctpg falsify``'s outputs: ``report.md``, ``worst.csv``, ``falsification.json`` and the figure of
the best cost (or, searching time-domain requirements, the least robustness) found against
forward-solve equivalents spent, each searcher beside Monte-Carlo sampling at the same budget, with the
accounting (evaluations, forward-solve equivalents, wall and CPU time), and for a robustness
search ``falsification_worst.png``, the worst scenario's signal against the active requirement's bounds
and window (:mod:`ctpg.signoff.falsify` computes them)."""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ctpg.reporting.figures import new_figure, requirement_plot, save
from ctpg.reporting.files import atomic_write_text, write_json
from ctpg.reporting.text import fmt
from ctpg.signoff.falsify import Falsification


def write_falsification(results: Sequence[Falsification], out: Path, *, figures_on: bool = True, command: str = "",
                        title: str = "", not_run: Sequence[str] = (), problem: Any = None, p: Any = None) -> list[Path]:
    """Write the outputs of ``results`` (the adjoint search first, then its baselines) into ``out``;
    ``not_run``: the searches an interrupt left out (a search cut short says so itself, ``interrupted``).
    With ``problem`` and its parameters ``p`` and a robustness search, ``falsification_worst.png`` too:
    the worst scenario found, simulated again, against the bounds of its active requirement."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = [out / "falsification.json", out / "worst.csv", out / "report.md"]
    interrupted = any(r.interrupted for r in results) or bool(not_run)
    write_json(files[0], {"command": command, "searches": [r.to_json() for r in results],
                          **({"interrupted": True, "not_run": list(not_run)} if interrupted else {})})
    atomic_write_text(files[1], worst_csv(results))
    figs: list[Path] = []
    if figures_on:
        figs.append(figure(results, out / "falsification.png"))
        if problem is not None:
            figs += worst_requirement_figure(results, problem, p, out / "falsification_worst.png")
    atomic_write_text(files[2], report_markdown(results, command, title, not_run=not_run, figures=[f.name for f in figs]))
    return files + figs


def worst_csv(results: Sequence[Falsification]) -> str:
    """One row per worst scenario of every search: ``search, rank, <names>, cost, status, replay`` (``status``: the
    solve's, ``ok`` where it reached the final time); a robustness search adds ``robustness`` (empty: not
    measured), the active ``requirement`` and the ``verdict`` (``ok``, the failure, or ``violated NAME, ...``)
    before ``replay``."""
    names = list(results[0].ranges)
    rob = any(r.objective == "robustness" for r in results)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["search", "rank", *names, "cost", "status", *(["robustness", "requirement", "verdict"] if rob else []), "replay"])
    for r in results:
        for i, row in enumerate(r.worst, 1):
            extra = ["" if row.get("robustness") is None else repr(row["robustness"]), row.get("requirement") or "",
                     row.get("verdict", row["status"])] if rob else []
            w.writerow([r.search, i, *(repr(row["values"][k]) for k in names), repr(row["cost"]),
                        row.get("solve_status", row["status"]), *extra,
                        row["replay"] or ""])
    return buf.getvalue()


def report_markdown(results: Sequence[Falsification], command: str = "", title: str = "", not_run: Sequence[str] = (),
                    figures: Sequence[str] = ("falsification.png",)) -> str:
    """``report.md``: the searches side by side, their worst scenarios with replay lines, the ``figures`` listed."""
    names = list(results[0].ranges)
    rob = results[0].objective == "robustness"
    lines = [f"# Falsification{': ' + title if title else ''}", ""]
    cut = [r for r in results if r.interrupted]
    if cut or not_run:
        said = [f"the {r.search} search after {r.evaluations} of its {r.budget} evaluations" for r in cut]
        said += [f"the {name} search before it started (not run)" for name in not_run]
        lines += ["**Interrupted** (Ctrl-C): " + "; ".join(said) + ". Every number below is of the evaluations made; "
                  "the worst scenarios are the worst found so far.", ""]
    if command:
        lines += ["Regenerate with:", "", "```", command, "```", ""]
    lines += ["Search space: " + ", ".join(f"{k} in [{lo:g}, {hi:g}]" for k, (lo, hi) in results[0].ranges.items()), ""]
    lines += [budget_line(results), ""]
    if rob:
        lines += ["Searched: the least robustness over the time-domain requirements " + ", ".join(f"`{n}`" for n in results[0].requirements)
                  + " (robustness < 0: violated; a failed simulation is not measured and counts as violated).", "",
                  "| search | evaluations (budget) | failures found | violations found | first violation at evaluation "
                  "| least robustness | its requirement | " + ACCOUNTING_HEADER + " |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    else:
        lines += ["| search | evaluations (budget) | failures found | first failure at evaluation | worst cost | "
                  + ACCOUNTING_HEADER + " |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        best = f"{r.worst[0]['cost']:.6g}" if r.worst else "-"
        first = r.first_failure if r.first_failure is not None else "-"
        cut_short = ", interrupted" if r.interrupted else ""
        if rob:
            firstv = r.first_violation if r.first_violation is not None else "-"
            least = [w for w in r.worst if w.get("robustness") is not None]
            which = min(least, key=lambda w: w["robustness"])["requirement"] if least else "-"
            lines.append(f"| {r.search} | {r.evaluations} ({r.budget}{cut_short}) | {r.failures} | {r.violations} | {firstv} | "
                         f"{fmt(r.least_robustness)} | {which} | {accounting_cells(r)} |")
        else:
            lines.append(f"| {r.search} | {r.evaluations} ({r.budget}{cut_short}) | {r.failures} | {first} | {best} | "
                         f"{accounting_cells(r)} |")
    lines += [""] + [f"The {n} search: {SEARCH_WORDS[n]}" for n in dict.fromkeys(r.search for r in results)
                     if n in SEARCH_WORDS and n != "adjoint"]
    if "adjoint" not in [r.search for r in results]:
        lines.append("")
    elif rob:
        lines += ["", "The adjoint search: uniform samples (a quarter of the budget by default), then bounded descent (L-BFGS-B) on the "
                  "least robustness over the searched requirements from the best distinct ones, with the gradient of the "
                  "active requirement (the one attaining the minimum) in the scenario variables from its costate, "
                  "started at the extremum's time (`docs/falsification.md`).", ""]
    else:
        lines += ["", "The adjoint search: uniform samples (a quarter of the budget by default), then bounded ascent (L-BFGS-B) on the "
                  "scenario's cost from the best distinct ones, with the cost's gradient in the scenario variables from the "
                  "costate (`docs/falsification.md`). A failed scenario costs the problem's failure cost.", ""]
    for r in results:
        cols = " | robustness | requirement | verdict |" if rob else " | status |"
        lines += [f"## Worst scenarios: {r.search}", "", "| rank | " + " | ".join(names) + " | cost" + cols,
                  "| --- | " + " | ".join("---" for _ in names) + " | ---" + " | ---" * (3 if rob else 1) + " |"]
        for i, row in enumerate(r.worst, 1):
            tail = (f" | {fmt(row.get('robustness'))} | {row.get('requirement') or '-'} | {row.get('verdict', row['status'])} |"
                    if rob else f" | {row['status']} |")
            lines.append(f"| {i} | " + " | ".join(f"{row['values'][k]:.6g}" for k in names) + f" | {row['cost']:.6g}" + tail)
        replays = [row["replay"] for row in r.worst[:3] if row["replay"]]
        if replays:
            lines += ["", "Replay the worst:", "", "```", *replays, "```"]
        lines.append("")
    what = "least robustness" if rob else "best cost"
    for f in figures:
        alt = f"{what} found against forward solves" if f == "falsification.png" else "the worst scenario's signal against its bounds"
        lines += [f"![{alt}]({f})", ""]
    lines += ["All the worst scenarios with their replay lines: `worst.csv`; every search in full: `falsification.json`.", ""]
    return "\n".join(lines)


#: The accounting columns of the report's table (:func:`accounting_cells`).
ACCOUNTING_HEADER = "forward-solve equivalents (with gradient) | wall / CPU s"

#: What each black-box searcher does, for the report.
SEARCH_WORDS = {
    "uniform": "uniform samples of the box, costs only (the Monte-Carlo baseline).",
    "ngopt": "nevergrad's NGOpt (the optimizer it selects for this budget and dimension), told the costs one scenario "
             "at a time (Meunier et al., IEEE TEVC 2022).",
    "cma": "CMA-ES by the cma package (Hansen & Ostermeier 2001), one population per batch, restarted with twice the "
           "population when it stops early (IPOP, Auger & Hansen 2005).",
    "adjoint+ngopt": "NGOpt on the costs for a part of the budget (`explore`: 30 % in the `--search adjoint+ngopt` preset, "
                     "all of it where the rest would not give an ascent `min_steps` steps), then the adjoint search's bounded "
                     "ascents (L-BFGS-B with the costate's gradient) from the best distinct scenarios it found.",
    "adjoint+cma": "CMA-ES on the costs for a part of the budget (`explore`), then the adjoint search's bounded ascents "
                   "(L-BFGS-B with the costate's gradient) from the best distinct scenarios it found.",
}


def budget_line(results: Sequence[Falsification]) -> str:
    """The report's sentence on the budget's unit and what a cost with its gradient was counted as."""
    r = results[0]
    unit = ("evaluations (a cost with or without its gradient counts one)" if r.budget_unit == "evaluations" else
            "forward-solve equivalents (a cost alone counts one, a cost with its gradient its measured ratio)")
    grads = [x for x in results if x.gradient_evaluations and x.solve_ratio is not None]
    ratio = "".join(f" The {x.search} search's cost with its gradient cost {x.solve_ratio:.3g} forward solves "
                    f"({'measured on this problem' if x.ratio_measured else 'as given'})." for x in grads)
    return f"Budget: {r.budget} {unit} per search (`--budget-unit {r.budget_unit}`).{ratio}"


def accounting_cells(r: Falsification) -> str:
    """``forward-solve equivalents (with gradient) | wall / CPU s`` of one search."""
    return f"{r.forward_solves:.4g} ({r.gradient_evaluations}) | {r.wall_s:.3g} / {r.cpu_s:.3g}"


def figure(results: Sequence[Falsification], path: Path) -> Path:
    """The best cost found after each evaluation, one line per search; failures marked. A robustness search:
    the least robustness found, the line ``rho = 0`` drawn, the first violation marked."""
    if results[0].objective == "robustness":
        return _robustness_figure(results, path)
    fig = new_figure((7.0, 4.0))
    ax = fig.add_subplot(1, 1, 1)
    for r in results:
        n = r.spent
        line, = ax.step(n, r.trace, where="post", label=f"{r.search} ({r.failures} failures)")
        fail = np.nonzero(r.failed)[0]
        if fail.size:
            ax.plot(n[fail[0]], r.trace[fail[0]], "x", color=line.get_color(), ms=9, mew=2)
    ax.set_xlabel("forward-solve equivalents spent (a cost with its gradient: its measured ratio)")
    ax.set_ylabel("largest cost found")
    if all(np.all(r.trace > 0) for r in results if len(r.trace)):
        ax.set_yscale("log")
    ax.grid(True, alpha=0.3)
    ax.legend(title="x: first failure")
    ax.set_title("falsification: best cost found against the budget spent")
    return save(fig, path)


def _robustness_figure(results: Sequence[Falsification], path: Path) -> Path:
    fig = new_figure((7.0, 4.0))
    ax = fig.add_subplot(1, 1, 1)
    for r in results:
        n = r.spent
        shown = np.where(np.isfinite(r.trace), r.trace, np.nan)
        line, = ax.step(n, shown, where="post", label=f"{r.search} ({r.violations} violations, {r.failures} failures)")
        first = r.first_violation
        if first is not None and np.isfinite(r.trace[first - 1]):
            ax.plot(n[first - 1], r.trace[first - 1], "x", color=line.get_color(), ms=9, mew=2)
    ax.axhline(0.0, color="red", lw=1.0, ls="--")
    ax.set_xlabel("forward-solve equivalents spent (a cost with its gradient: its measured ratio)")
    ax.set_ylabel("least robustness found")
    ax.grid(True, alpha=0.3)
    ax.legend(title="x: first violation", fontsize=8)
    ax.set_title(f"falsification of {', '.join(results[0].requirements)}: least robustness against the budget spent", fontsize=10)
    return save(fig, path)


def worst_requirement_figure(results: Sequence[Falsification], problem: Any, p: Any, path: Path) -> list[Path]:
    """The worst measured scenario of the searches (least robustness), simulated again at its point, its
    active requirement's signal against its bounds and window; nothing for a cost search or when no worst
    scenario was measured."""
    from ctpg.signoff.simulation import requirement_history, simulate
    from ctpg.signoff.space import scenarios_at
    from ctpg.solve.robustness import time_requirements_of

    found = [(w, r) for r in results if r.objective == "robustness" for w in r.worst
             if w.get("robustness") is not None and w.get("requirement")]
    if not found:
        return []
    w, r = min(found, key=lambda wr: wr[0]["robustness"])
    idx, reqs = time_requirements_of(problem)
    names = [problem.requirement_names[i] for i in idx]
    req = reqs[names.index(w["requirement"])]
    prob = problem.with_(scenarios=scenarios_at(problem, {k: [v] for k, v in w["values"].items()}, "falsify.ranges"))
    hist = requirement_history(prob, req, w["requirement"], simulate(prob, p), 0)
    point = ", ".join(f"{k} = {v:.4g}" for k, v in w["values"].items())
    return [requirement_plot(hist, path, rho=w["robustness"], t_star=w.get("t_star"),
                             title=f"{w['requirement']}: the least robust scenario found ({r.search}): {point}")]
