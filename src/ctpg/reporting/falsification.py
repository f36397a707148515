"""``ctpg falsify``'s outputs: ``report.md``, ``worst.csv``, ``falsification.json`` and the figure of
the best cost found against evaluations, the adjoint search beside Monte-Carlo sampling at the same
budget (:mod:`ctpg.signoff.falsify` computes them)."""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ctpg.reporting.figures import new_figure, save
from ctpg.reporting.files import atomic_write_text, write_json
from ctpg.signoff.falsify import Falsification


def write_falsification(results: Sequence[Falsification], out: Path, *, figures_on: bool = True, command: str = "",
                        title: str = "", not_run: Sequence[str] = ()) -> list[Path]:
    """Write the outputs of ``results`` (the adjoint search first, then its baselines) into ``out``;
    ``not_run``: the searches an interrupt left out (a search cut short says so itself, ``interrupted``)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = [out / "falsification.json", out / "worst.csv", out / "report.md"]
    interrupted = any(r.interrupted for r in results) or bool(not_run)
    write_json(files[0], {"command": command, "searches": [r.to_json() for r in results],
                          **({"interrupted": True, "not_run": list(not_run)} if interrupted else {})})
    atomic_write_text(files[1], worst_csv(results))
    atomic_write_text(files[2], report_markdown(results, command, title, not_run=not_run))
    if figures_on:
        files.append(figure(results, out / "falsification.png"))
    return files


def worst_csv(results: Sequence[Falsification]) -> str:
    """One row per worst scenario of every search: ``search, rank, <names>, cost, status, replay``."""
    names = list(results[0].ranges)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["search", "rank", *names, "cost", "status", "replay"])
    for r in results:
        for i, row in enumerate(r.worst, 1):
            w.writerow([r.search, i, *(repr(row["values"][k]) for k in names), repr(row["cost"]), row["status"], row["replay"] or ""])
    return buf.getvalue()


def report_markdown(results: Sequence[Falsification], command: str = "", title: str = "", not_run: Sequence[str] = ()) -> str:
    names = list(results[0].ranges)
    lines = [f"# Falsification{': ' + title if title else ''}", ""]
    cut = [r for r in results if r.interrupted]
    if cut or not_run:
        said = [f"the {r.search} search after {r.evaluations} of its {r.budget} evaluations" for r in cut]
        said += [f"the {name} search before it started (not run)" for name in not_run]
        lines += ["**Interrupted** (Ctrl-C): " + "; ".join(said) + ". Every number below is of the evaluations made; "
                  "the worst scenarios are the worst found so far.", ""]
    if command:
        lines += ["Regenerate with:", "", "```", command, "```", ""]
    lines += ["Search space: " + ", ".join(f"{k} in [{lo:g}, {hi:g}]" for k, (lo, hi) in results[0].ranges.items()), "",
              "| search | evaluations (budget) | failures found | first failure at evaluation | worst cost |",
              "| --- | --- | --- | --- | --- |"]
    for r in results:
        best = f"{r.worst[0]['cost']:.6g}" if r.worst else "-"
        first = r.first_failure if r.first_failure is not None else "-"
        cut_short = ", interrupted" if r.interrupted else ""
        lines.append(f"| {r.search} | {r.evaluations} ({r.budget}{cut_short}) | {r.failures} | {first} | {best} |")
    lines += ["", "The adjoint search: uniform samples (a quarter of the budget), then bounded ascent (L-BFGS-B) on the "
              "scenario's cost from the best distinct ones, with the cost's gradient in the scenario variables from the "
              "costate (`docs/falsification.md`). A failed scenario costs the problem's failure cost.", ""]
    for r in results:
        lines += [f"## Worst scenarios: {r.search}", "", "| rank | " + " | ".join(names) + " | cost | status |",
                  "| --- | " + " | ".join("---" for _ in names) + " | --- | --- |"]
        for i, row in enumerate(r.worst, 1):
            lines.append(f"| {i} | " + " | ".join(f"{row['values'][k]:.6g}" for k in names) + f" | {row['cost']:.6g} | {row['status']} |")
        replays = [row["replay"] for row in r.worst[:3] if row["replay"]]
        if replays:
            lines += ["", "Replay the worst:", "", "```", *replays, "```"]
        lines.append("")
    lines += ["![best cost found against evaluations](falsification.png)", "",
              "All the worst scenarios with their replay lines: `worst.csv`; every search in full: `falsification.json`.", ""]
    return "\n".join(lines)


def figure(results: Sequence[Falsification], path: Path) -> Path:
    """The best cost found after each evaluation, one line per search; failures marked."""
    fig = new_figure((7.0, 4.0))
    ax = fig.add_subplot(1, 1, 1)
    for r in results:
        n = np.arange(1, len(r.trace) + 1)
        line, = ax.step(n, r.trace, where="post", label=f"{r.search} ({r.failures} failures)")
        fail = np.nonzero(r.failed)[0]
        if fail.size:
            ax.plot(fail[0] + 1, r.trace[fail[0]], "x", color=line.get_color(), ms=9, mew=2)
    ax.set_xlabel("evaluations")
    ax.set_ylabel("largest cost found")
    if all(np.all(r.trace > 0) for r in results if len(r.trace)):
        ax.set_yscale("log")
    ax.grid(True, alpha=0.3)
    ax.legend(title="x: first failure")
    ax.set_title("falsification: best cost found against the budget spent")
    return save(fig, path)
