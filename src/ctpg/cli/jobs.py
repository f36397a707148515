"""Jobs behind the command-line tool: train, evaluate, simulate, reproduce, plot, for any problem.

Each job takes a validated :class:`ctpg.runs.config.ExperimentConfig` (or a run directory);
the command-line tool (:mod:`ctpg.cli.main`) only parses arguments and calls them. The
config layer (:func:`ctpg.runs.config.build`) turns a config into the library's objects;
:func:`ctpg.runs.recorder.train_in_dir` does the training. Nothing here knows a particular plant: names
of signals and scenario labels come from the problem.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import fnmatch
import io
import json
import os
import shlex
import shutil
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ctpg.cli import interrupts
from ctpg.cli.replay import Replay
from ctpg.errors import CtpgError, UsageError
from ctpg.model.checks import ConfigError, invalid, section_from_dict
from ctpg.model.policies import Constant
from ctpg.model.problem import Problem
from ctpg.model.signals import column_names
from ctpg.optimise.records import Record, TrainState
from ctpg.reporting.analysis import write_analysis
from ctpg.reporting.export import write_export
from ctpg.reporting.files import atomic_write_bytes, atomic_write_text, write_json
from ctpg.reporting.progress import bar as progress_bar
from ctpg.reporting.validation import SamplesCsv, samples_csv_bytes, slug, write_validation
from ctpg.runs import config as cfgmod
from ctpg.runs import rundir
from ctpg.runs.config import ExperimentConfig
from ctpg.runs.recorder import RunError, load_run, refuse_existing_run
from ctpg.runs.recorder import train as train_in_dir
from ctpg.signoff.export import DEFAULT_POINTS, ExportError, schedule_export
from ctpg.signoff.margins import Case, analyse_cases
from ctpg.signoff.montecarlo import (
    STEP_METRICS,
    Controller,
    ValidationError,
    ValidationSettings,
    default_settings,
    validate_controllers,
)
from ctpg.signoff.operating_points import operating_points
from ctpg.signoff.strict_json import finite_or_none
from ctpg.solve import distributed
from ctpg.solve.ensemble import Ensemble
from ctpg.solve.linearise import Gains
from ctpg.solve.results import Status
from ctpg.solve.robustness import time_requirements_of


def _log(s: str) -> None:
    print(s, file=sys.stderr)


# ------------------------------------------------------------------- building
def _build(cfg: ExperimentConfig, **kw: Any) -> Any:
    """:func:`ctpg.runs.config.build` in the config's dtype (the command-line tool selects it)."""
    cfgmod.set_dtype(cfg.experiment.dtype)
    return cfgmod.build(cfg, **kw)


def _build_problem(cfg: ExperimentConfig) -> Problem:
    cfgmod.set_dtype(cfg.experiment.dtype)
    return cfgmod.build_problem(cfg)


def _signoff_problem(cfg: ExperimentConfig) -> Problem:
    """The config's problem as the sign-off commands simulate it (``validate``, ``falsify``, ``simulate``,
    ``analyse``): its plant's limits in the hard form (:meth:`ctpg.model.problem.Problem.for_signoff`;
    training may have used a smooth one)."""
    return _build_problem(cfg).for_signoff()


def _load_run(path: str | Path) -> Any:
    """:func:`ctpg.runs.recorder.load_run` in the run's own dtype."""
    cfg_path = Path(path) / "config.toml"
    if cfg_path.exists() and (Path(path) / "params_best.npy").exists():
        cfgmod.set_dtype(cfgmod.from_dict(cfgmod.read_toml(cfg_path)).experiment.dtype)
    return load_run(path)


# ----------------------------------------------------------------------- train
#: What ``--resume`` may change in a run's recorded config: the phases' iteration caps.
RESUMABLE_CHANGES = {"adam": ("iterations",), "bfgs": ("iterations",)}


def train(
    cfg: ExperimentConfig | None,
    out: Path,
    *,
    resume: bool = False,
    resume_changes: dict[str, dict[str, Any]] | None = None,
    stop_after: int | None = None,
    progress: bool = True,
    figures: bool = True,
    log: Callable[[str], None] = _log,
    accept_changes: bool = False,
) -> dict[str, Any]:
    """Train the config's policy (Algorithm 2) into the run directory ``out``.

    The factory's file is part of the run's fingerprint; a resume of a changed problem is refused
    unless ``accept_changes`` (:func:`ctpg.runs.recorder.train_in_dir`).

    ``resume`` continues from ``out/checkpoint.pkl`` with ``out/config.toml`` (``cfg`` is
    then ignored); ``resume_changes`` may raise or lower the phases' iteration caps
    (:data:`RESUMABLE_CHANGES`; a finished run whose last phase stopped at its cap is
    extended), and the new caps are recorded in ``config.toml``. ``stop_after`` stops
    cleanly after that many iterations in total (a later ``resume`` continues). Returns
    the summary (also in ``summary.json``); on processes other than 0 of a multi-process
    run, which write nothing, only its ``interrupted`` and ``stopped_at_iteration``.
    """
    out = Path(out)
    if resume and not (out / "config.toml").exists():
        raise FileNotFoundError(f"{out} holds no run to resume (config.toml is missing)")
    primary = distributed.is_primary()  # other processes of a multi-process run only compute
    created = primary and not out.exists()
    if primary:
        out.mkdir(parents=True, exist_ok=True)
    try:
        with rundir.RunLock(out) if primary else contextlib.nullcontext():  # the config is read and written under the run's lock too
            recorded = (out / "config.toml").read_text() if resume else None
            if resume:
                rundir.load_checkpoint(out, warn=lambda s: None)  # a usable checkpoint before the config changes
                cfg = cfgmod.from_dict(cfgmod.read_toml(out / "config.toml"))
                for section, keys in (resume_changes or {}).items():
                    bad = sorted(set(keys) - set(RESUMABLE_CHANGES.get(section, ())))
                    if bad:
                        raise UsageError(f"--resume cannot change {', '.join(f'{section}.{k}' for k in bad)}")
                if resume_changes:
                    cfg = cfg.replace(**resume_changes)
            else:
                refuse_existing_run(out)
            assert cfg is not None
            built = _build(cfg)
            if built.mining is not None:
                built.mining.check(built.problem)  # a bad [mining] range name is refused before config.toml is written
            if primary and (resume_changes or not resume):
                atomic_write_text(out / "config.toml", cfgmod.to_toml(cfg))

            def stop(rec: Record, st: TrainState) -> bool:
                interrupts.check()  # an interrupt Python swallowed (in a destructor, say) stops the run here
                return stop_after is not None and st.iteration >= stop_after

            init = cfg.training.init_params
            p0 = None if init is None else rundir.load_params(init, built.problem.n_params)
            result = train_in_dir(built.problem, out, method=built.method, phases=built.phases, callback=stop, resume=resume, p0=p0,
                             progress=progress, checkpoint_every=cfg.output.checkpoint_every, figures=figures, log=log,
                             target_J=cfg.training.target_J, sources=cfgmod.factory_files(cfg.experiment.problem),
                             accept_changes=accept_changes, constraints=built.constraints, mining=built.mining,
                             summary_extra={"problem": cfg.experiment.problem, "case": cfg.experiment.case,
                                         "schedule": cfg.experiment.schedule, "seed": cfg.experiment.seed})
            if primary and recorded is not None and resume_changes and not result.ran:
                atomic_write_text(out / "config.toml", recorded)  # nothing ran under the new caps: the record stays
    except BaseException:
        if created and out.is_dir() and not any(out.iterdir()):
            out.rmdir()  # a run that never started (a bad factory, say) leaves no empty folder behind
        raise
    if not primary:
        return {"interrupted": result.interrupted, "stopped_at_iteration": result.state.iteration - 1}
    summ = json.loads((out / "summary.json").read_text())
    summ["stopped_at_iteration"] = result.state.iteration - 1
    return summ


def plot_run(out: Path) -> list[Path]:
    """(Re)generate a run directory's figures from its config, history and best parameters."""
    from ctpg.reporting import figures as fig

    run = _load_run(out)
    if run.problem is None:
        raise UsageError(f"{out}: no config.toml, so the problem is unknown; use ctpg.reporting.figures.run_figures from Python")
    return fig.run_figures(run.problem, run.params_best, run.history, Path(out) / "figures")


# -------------------------------------------------------------------- evaluate
#: The config sections that make the problem a run's parameters belong to (not the optimiser's).
_PROBLEM_SECTIONS = ("experiment", "problem", "solver", "gradient")


def run_config(run: Path, problem: str, cfg: ExperimentConfig, *, explicit: bool) -> ExperimentConfig:
    """The config to use with ``--params RUN_DIR``: the run's own (``RUN_DIR/config.toml``).

    ``problem`` must be the run's; with ``explicit`` (``--case``/``--config`` given) the config they
    make, ``cfg``, must agree with the run's on the problem, else the mix is refused, naming what
    differs (to use the parameters on another config, name ``RUN_DIR/params_best.npy``).
    """
    rcfg = cfgmod.from_dict(cfgmod.read_toml(run / "config.toml"))
    theirs = rcfg.experiment.problem
    if theirs != problem and cfgmod.resolve_system(theirs).factory is not cfgmod.resolve_system(problem).factory:
        raise UsageError(f"--params {run}: that run trained {theirs}, not {problem}")
    if explicit:
        a, b = rcfg.to_dict(), cfg.to_dict()
        diff = [f"{sec}.{k}: {a.get(sec, {}).get(k)!r} in {run / 'config.toml'}, {b.get(sec, {}).get(k)!r} here"
                for sec in _PROBLEM_SECTIONS for k in sorted(set(a.get(sec, {})) | set(b.get(sec, {})))
                if k not in ("seed", "schedule") and a.get(sec, {}).get(k) != b.get(sec, {}).get(k)]
        if diff:
            raise UsageError(f"--params {run} goes with the run's own config, which differs from the one given: "
                             + "; ".join(diff) + f" (drop --case/--config, or pass {run / 'params_best.npy'} to use the "
                             "parameters on that config)")
    return rcfg


def starting_params(problem: Problem, params: str | None, init: str | None) -> np.ndarray:
    """``--params`` (a file or run directory), ``--init zeros``, or the policy's own initial values."""
    if params is not None:
        return rundir.load_params(params, problem.n_params)
    if init == "zeros":
        return np.zeros(problem.n_params)
    return np.asarray(problem.p0, dtype=float)


def _labels(problem: Problem, j: int) -> dict[str, float]:
    return {k: float(v[j]) for k, v in problem.scenarios.labels.items()}


def evaluate(cfg: ExperimentConfig, *, params: str | None = None, init: str | None = None,
             method: str | None = None, repeats: int = 1) -> dict[str, Any]:
    """Cost and gradient at one parameter vector, with per-scenario results.

    ``wall_s`` is the median time of ``repeats`` calls after compilation (each listed in
    ``wall_s_all``); the first call is timed too, so ``repeats >= 3`` gives a steady figure.
    """
    if repeats < 1:
        raise UsageError(f"--repeats must be >= 1, got {repeats}")
    built = _build(cfg, method=method)
    prob = built.problem
    p = starting_params(prob, params, init)
    ens = Ensemble(prob, built.method)
    compile_s = ens.compile()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        res = ens(p)
        times.append(time.perf_counter() - t)
    ps = res.per_scenario
    status = np.asarray(ps.status)
    return {
        "J": float(res.J),
        "grad_norm": res.grad_norm,
        "n_params": prob.n_params,
        "n_scenarios": len(prob.scenarios),
        "n_failed": res.n_failed,
        "method": built.method.name,
        "dtype": cfg.experiment.dtype,
        "compile_s": compile_s,
        "wall_s": float(np.median(times)),
        "wall_s_all": times,
        "n_devices": ens.n_devices,
        "n_processes": distributed.process_count(),
        "grad": np.asarray(res.grad, dtype=float).tolist(),
        "per_scenario": [
            {
                **_labels(prob, j),
                "cost": float(ps.cost[j]),
                "failed": bool(status[j] != 0),
                "status": Status(int(status[j])).message,
                "fwd_steps": int(ps.fwd_accepted[j] + ps.fwd_rejected[j]),
                "bwd_steps": int(ps.bwd_accepted[j] + ps.bwd_rejected[j]),
                **({"x0_error": finite_or_none(float(ps.x0_error[j]))} if built.method.name == "backsolve" else {}),
            }
            for j in range(len(prob.scenarios))
        ],
    }


# -------------------------------------------------------------------- simulate
def constant_policy(problem: Problem, gains: Sequence[float]) -> Constant:
    """The constant-gain policy of ``--gains``: one number per gain of the structure, in its order.

    Raises:
        UsageError: another count of numbers, naming the problem's gains.
    """
    n = problem.structure.n_gains
    if len(gains) != n:
        raise UsageError(f"--gains: the problem has {n} gains ({', '.join(problem.names.K)}), got {len(gains)} numbers")
    return Constant(list(gains), problem.p0.dtype)


def _scenario_requirements(problem: Problem, p: Any) -> list[dict[str, dict[str, Any]]]:
    """Per scenario of ``problem``, each time-domain requirement's ``robustness`` (``None``: not measured,
    the solve failed; counted as violated), ``t_star``, ``covered`` and ``verdict`` (``"holds"``,
    ``"violated"``, ``"not covered"``, ``"not measured"``); empty without time-domain requirements."""
    from ctpg.solve.robustness import ensemble_robustness

    idx, reqs = time_requirements_of(problem)
    if not reqs:
        return []
    rob = ensemble_robustness(problem, p, grad=None)
    rho, t_star, covered = (np.asarray(a, float) for a in (rob.rho, rob.t_star, rob.covered))
    names = [problem.requirement_names[i] for i in idx]

    def one(j: int, k: int) -> dict[str, Any]:
        measured = bool(np.isfinite(rho[j, k]))
        verdict = ("not covered" if not covered[j, k] else "not measured" if not measured
                   else "holds" if rho[j, k] >= 0 else "violated")
        return {"robustness": finite_or_none(float(rho[j, k])) if covered[j, k] else None,
                "t_star": finite_or_none(float(t_star[j, k])) if covered[j, k] and measured else None,
                "covered": bool(covered[j, k]), "verdict": verdict}

    return [{name: one(j, k) for k, name in enumerate(names)} for j in range(rho.shape[0])]


def _verdict(status: str, requirements: Mapping[str, Mapping[str, Any]]) -> str:
    """A scenario's verdict as validate gives it: the solve's status where it failed, else
    ``"violated NAME, ..."`` where a time-domain requirement is violated, else the status (``"ok"``)."""
    bad = [name for name, q in requirements.items() if q["verdict"] in ("violated", "not measured")]
    return status if status != Status(0).message else (f"violated {', '.join(bad)}" if bad else status)


def simulate_job(cfg: ExperimentConfig, *, gains: tuple[float, ...] | None = None, params: str | None = None,
                 scenario: Mapping[str, float] | None = None, plant_params: Mapping[str, float] | None = None,
                 csv_path: str | None = None, plot_path: str | None = None,
                 requirements: str | Path | None = None) -> dict[str, Any]:
    """Closed-loop simulation(s) with constant gains or a trained policy.

    With time-domain requirements on the problem (its config's, or ``requirements``, a file of
    ``[[requirements]]`` replacing them, :func:`problem_with_requirement_file`), each scenario also
    reports every requirement's robustness, the time of its extremum and whether it covers the scenario,
    computed as ``ctpg validate`` computes them, so that a replay line of validate or falsify reproduces
    the robustness it reported.

    ``scenario`` picks scenarios by their labels (all that match; a point off the grid
    when every label is given); a point that also names plant states or references (e.g. the
    missile's ``alpha``, as ``ctpg validate`` replays print) is built as validation builds its
    samples (:func:`ctpg.signoff.space.scenarios_at`). ``plant_params`` sets plant parameters in
    every scenario.
    """
    from ctpg.signoff.simulation import simulate

    for flag, path in (("--csv", csv_path), ("--plot", plot_path)):  # before the simulation, not after it
        if path and Path(path).is_dir():
            raise IsADirectoryError(errno.EISDIR, f"{flag}: is a folder", path)
    prob = _signoff_problem(cfg)
    if requirements is not None:
        prob = problem_with_requirement_file(prob, cfg, requirements)
    extra = set(scenario or {}) - set(prob.scenarios.labels)
    if scenario and not (extra and extra <= {*prob.names.x, *prob.names.r}):
        prob = prob.with_(scenarios=prob.scenarios.select(scenario))
    elif scenario:
        from ctpg.signoff.space import scenarios_at

        prob = prob.with_(scenarios=scenarios_at(prob, {k: [v] for k, v in scenario.items()}, "--scenario"))
    if plant_params:
        prob.parameters.check(plant_params, "--plant-params")
        prob = prob.with_(scenarios=prob.scenarios.with_params(plant_params))
    if gains is not None:
        judged = prob.with_(policy=constant_policy(prob, gains))
        p = judged.p0
        traj = simulate(prob, None, policy=judged.policy)
    else:
        if params is None:
            raise UsageError("simulate needs --gains or --params")
        judged, p = prob, rundir.load_params(params, prob.n_params)
        traj = simulate(prob, p)
    per_requirement = _scenario_requirements(judged, p)
    names = prob.names
    out = {
        "source": {"gains": dict(zip(names.K, gains))} if gains is not None else {"params": str(params)},
        "n_scenarios": len(prob.scenarios),
        "plant_params": {k: float(v) for k, v in zip(prob.parameters.names, prob.theta[0])} if prob.n_theta else {},
        "per_scenario": [
            {
                **_labels(prob, j),
                "cost": finite_or_none(float(traj.cost[j])),
                "failed": bool(traj.status[j] != 0),
                "status": Status(int(traj.status[j])).message,
                "status_code": int(traj.status[j]),
                "t_end": finite_or_none(float(traj.t_end[j])),
                "final_state": {n: finite_or_none(float(v)) for n, v in zip(names.x, traj.final_state[j])},
                "verdict": _verdict(Status(int(traj.status[j])).message, per_requirement[j] if per_requirement else {}),
                **({"requirements": per_requirement[j]} if per_requirement else {}),
            }
            for j in range(len(prob.scenarios))
        ],
    }
    if csv_path:
        write_trajectory_csv(Path(csv_path), prob, traj)
    if plot_path:
        from ctpg.reporting import figures as fig

        src = ("constant gains " + ", ".join(f"{k}={v:g}" for k, v in zip(names.K, gains))) if gains is not None else "trained policy"
        if len(prob.scenarios) == 1:
            point = ", ".join(f"{k} = {v:g}" for k, v in _labels(prob, 0).items())
            fig.single_simulation_plot(traj, names, Path(plot_path), title=f"{point} ({src})")
        else:  # several figures: into a folder, or beside a file name given (x.png: x_output_history.png, ...)
            target = Path(plot_path)
            folder, prefix = (target.parent, f"{target.stem}_") if target.suffix else (target, "")
            fig.time_histories(traj, names, prob.scenarios.labels, folder, prefix)
    return out


def write_trajectory_csv(path: Path, problem: Problem, traj: Any) -> None:
    """Every signal at the save times, one block of rows per scenario, with its labels and status."""
    names = problem.names
    labels = list(problem.scenarios.labels)
    cols = column_names(names, taken=["scenario", *labels, "status", "t_end", "t"])
    head = ["scenario", *labels, "status", "t_end", "t", *[c for c, _, _ in cols]]
    data = {"x": traj.x, "xc": traj.xc, "y": traj.y, "r": traj.r, "u": traj.u, "K": traj.K}
    lines = [",".join(head)]
    for j in range(traj.x.shape[0]):
        fixed = [str(j), *(repr(float(problem.scenarios.labels[k][j])) for k in labels),
                 Status(int(traj.status[j])).message.replace(" ", "_"), repr(float(traj.t_end[j]))]
        for i, t in enumerate(traj.t):
            lines.append(",".join([*fixed, repr(float(t)), *(repr(float(data[g][j, i, k])) for _, g, k in cols)]))
    atomic_write_text(path, "\n".join(lines) + "\n")


# ------------------------------------------------------------------- reproduce
def reproduce(out: Path, *, problem: str = cfgmod.DEFAULT, cases: tuple[str, ...] | None = None,
              overrides: dict[str, dict[str, Any]] | None = None, progress: bool = True, resume: bool = False,
              config_file: str | None = None) -> Path:
    """Train the cases of a built-in problem (default: its ``reproduced`` cases, the missile's
    paper three; else all) and write ``table.md`` beside their run directories (with the paper's
    numbers where the system has a ``paper_table``)."""
    from ctpg.reporting import figures as fig

    entry = cfgmod.BUILTIN.get(problem)
    if entry is None:
        raise UsageError(f"reproduce: {problem!r} is not a built-in problem with cases ({', '.join(cfgmod.BUILTIN)})")
    cases = tuple(cases or entry.reproduced or entry.cases)
    paper = dict(entry.paper_table or {})
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summaries, histories = {}, {}
    for case in cases:
        cfg = cfgmod.load(problem, case, config_file)
        if overrides:
            cfg = cfg.replace(**overrides)
        run = out / case
        if (run / "summary.json").exists() and json.loads((run / "summary.json").read_text()).get("finished"):
            summaries[case] = json.loads((run / "summary.json").read_text())  # done in an earlier call
        else:
            summaries[case] = train(cfg, run, resume=resume and (run / "checkpoint.pkl").exists(), progress=progress)
        histories[case] = rundir.read_history(run / "history.csv")
    fig.learning_curves(histories, out / "learning_curves.png", title="Learning curves (paper, Fig. 2)")
    first = cases[0]
    for png in (out / first / "figures").glob("*.png"):
        shutil.copy(png, out / f"{first}_{png.name}")
    atomic_write_text(out / "table.md", results_table(summaries, paper))
    return out / "table.md"


def results_table(summaries: dict[str, dict[str, Any]], paper: Mapping[str, Mapping[str, Any]]) -> str:
    """The paper's Table 4 (where known) and ours side by side (markdown)."""
    cases = list(summaries)

    def cols(c: str) -> list[str]:
        return [f"{c} (paper)", f"{c} (ctpg)"] if c in paper else [f"{c} (ctpg)"]

    head = "| | " + " | ".join(x for c in cases for x in cols(c)) + " |"
    sep = "| --- |" + " --- |" * sum(len(cols(c)) for c in cases)

    def row(label: str, ours: Callable[[dict[str, Any]], str], theirs: Callable[[Mapping[str, Any]], str]) -> str:
        cells = []
        for c in cases:
            if c in paper:
                cells.append(theirs(paper[c]))
            cells.append(ours(summaries[c]))
        return f"| {label} | " + " | ".join(cells) + " |"

    def failures(s: dict[str, Any]) -> str:
        if s["iterations_with_failures"] == 0:
            return "none"
        return f"{s['iterations_with_failures']} iterations with failed scenarios ({s['failed_scenarios_total']} in total)"

    lines = [
        "# Policy learning results: the paper's Table 4 beside ctpg's",
        "",
        head,
        sep,
        row("final cost J*", lambda s: f"{s['final_J']:.6f} (best {s['best_J']:.6f})", lambda p: f"{p['J']:.6f}"),
        row("number of iterations", lambda s: f"{s['iterations']} ({s['adam_iterations']} Adam + {s['bfgs_iterations']} BFGS + init)",
            lambda p: p["iterations"]),
        row("computation time [s]", lambda s: f"{s['total_wall_s']:.1f} (+{s['compile_s']:.1f} compile)", lambda p: f"{p['time_s']:.1f}"),
        row("time per iteration [s]", lambda s: f"{s['per_iteration_s']:.3f}", lambda p: f"{p['per_iter_s']:.3f}"),
        row("training failure", failures, lambda p: p["failure"]),
        "",
        ("Paper: Julia, float32, quad-core 2.8 GHz laptop, CPU multi-threading. " if paper else "")
        + "ctpg: JAX/diffrax, " + ", ".join(sorted({s['dtype'] for s in summaries.values()})) + ", this machine "
        f"({rundir.meta()['cpu_count']} cores). Stop reasons: "
        + "; ".join(f"{c}: {', '.join(s['stop_reasons']) or 'n/a'}" for c, s in summaries.items()),
        "",
    ]
    return "\n".join(lines)


# --------------------------------------------------------------------- analyse
def analysis_cases(run_dir: Path, compare: Sequence[str | Path]) -> tuple[list[Case], dict[str, Any]]:
    """The cases of ``ctpg analyse``: the run's trained policy, its start (``"initial"``: the
    ``[training] init_params`` it started from; else ``"untrained"``: the config's own initial
    parameters) and each compared run's (``[LABEL=]RUN_DIR``: named LABEL, else by its config's case), with the
    system each one's config names (case name -> system). Each problem is its sign-off form (hard limits,
    :meth:`ctpg.model.problem.Problem.for_signoff`): the training envelope and the time-domain requirements
    are simulated so; the frozen points are trimmed and linearised inside the limits."""
    run = _load_run(run_dir)
    if run.problem is None:
        raise RunError(f"{run_dir}: no config.toml, so the problem cannot be rebuilt for the analysis")
    system = cfgmod.resolve_system(run.config.experiment.problem)
    problem = run.problem.for_signoff()
    init = run.config.training.init_params if run.config is not None else None
    if init is not None and Path(init).is_file():  # the run started from given parameters: compare with those
        start = Case("initial", problem, rundir.load_params(init, problem.n_params),
                     f"the run's starting parameters ([training] init_params = {init})")
    else:
        start = Case("untrained", problem, np.asarray(problem.p0), "the same config's initial parameters (same seed)"
                     + (f"; [training] init_params = {init} is not there" if init is not None else ""))
    cases = [Case("learned", problem, run.params_best, f"{run_dir} (params_best.npy)"), start]
    systems = {"learned": system, start.name: system}
    for item in compare:
        label, other = split_label(str(item))
        o = _load_run(other)
        if o.problem is None:
            raise RunError(f"--compare {other}: no config.toml, so the problem cannot be rebuilt")
        name = label or (o.config.experiment.case if o.config is not None and o.config.experiment.case else Path(other).name) or "compared"
        while name in {c.name for c in cases}:
            name += "'"
        cases.append(Case(name, o.problem.for_signoff(), o.params_best, f"{other} (params_best.npy)"))
        systems[name] = cfgmod.resolve_system(o.config.experiment.problem)
    return cases, systems


def analyse_run(run_dir: str | Path, *, out: str | Path | None = None, compare: Sequence[str | Path] = (),
                grid: str | Path | Mapping[str, Sequence[float]] | None = None, gains: Gains = Gains.FROZEN, figures: bool = True,
                progress: bool = True, command: str | None = None) -> dict[str, Any]:
    """``ctpg analyse``: the trained policy of ``run_dir`` (and the untrained one, and each ``compare`` run's)
    at its system's operating points (:func:`ctpg.signoff.margins.analyse_cases`; ``grid``: a ``--grid`` file or
    its mapping), written to ``out`` (default ``RUN_DIR/analysis``, :func:`ctpg.reporting.analysis.write_analysis`);
    ``gains`` as there. ``command``: the line the report says it was made with (default: the ``ctpg analyse`` line
    of these arguments; a grid given as a mapping is written to ``grid.json`` beside the report and named there).
    Returns ``analysis.json``'s content with ``files``. Raises :class:`ctpg.runs.recorder.RunError` for a
    directory that is not a run, :class:`ctpg.solve.linearise.AnalysisError` when the system has no operating points."""
    run_dir = Path(run_dir)
    out_dir = run_dir / "analysis" if out is None else Path(out)
    grid_file = grid if isinstance(grid, str | Path) else None
    axes = cfgmod.read_grid(grid_file) if grid_file is not None else grid
    cases, systems = analysis_cases(run_dir, compare)
    bar = progress_bar(len(cases), unit="policy", desc="analyse", enabled=progress)
    try:
        result = analyse_cases(cases, lambda c: operating_points(systems[c.name], c.problem, c.p, axes), gains=gains,
                               on_case=lambda c: bar.update(1))
    finally:
        bar.close()
    if command is None:
        if axes is not None and grid_file is None:  # a mapping from Python: a file the line can name
            out_dir.mkdir(parents=True, exist_ok=True)
            grid_file = out_dir / "grid.json"
            write_json(grid_file, dict(axes))
        command = shlex.join(["ctpg", "analyse", str(run_dir), *(["--out", str(out)] if out is not None else []),
                              *(["--grid", str(grid_file)] if grid_file is not None else []),
                              *(["--compare", *map(str, compare)] if compare else []), "--gains", gains.value])
    files = write_analysis(result, out_dir, figures=figures, title=str(run_dir), command=command)
    return {**result.to_json(), "files": [str(f) for f in files]}


# ---------------------------------------------------------------------- export
def export_run(run_dir: str | Path, *, out: str | Path | None = None, grid: str | Path | Mapping[str, Any] | None = None,
               points: int = DEFAULT_POINTS, command: str | None = None) -> list[Path]:
    """``ctpg export``: write the run's best policy as the files of the module docstring into ``out``
    (default ``RUN_DIR/export``); ``grid``: a file or mapping of table axes (default: the training envelope,
    ``points`` per axis). Returns the paths written. Raises :class:`ExportError` (policy not exportable,
    no scheduling variables, bad grid), :class:`ctpg.runs.recorder.RunError` (not a run directory)."""
    run_dir = Path(run_dir)
    run = _load_run(run_dir)
    if run.problem is None:
        raise RunError(f"{run_dir}: no config.toml, so the problem cannot be rebuilt for the export")
    out_dir = run_dir / "export" if out is None else Path(out)
    axes = cfgmod.read_grid(grid, ExportError) if isinstance(grid, str | Path) else grid
    ex = schedule_export(run.problem, run.params_best, grid=axes, points=points)
    if command is None:  # the line export.md says it was made with; axes from Python: a file it can name
        grid_file = grid if isinstance(grid, str | Path) else None
        if grid_file is None and (grid is not None or points != DEFAULT_POINTS):
            out_dir.mkdir(parents=True, exist_ok=True)
            grid_file = out_dir / "grid.json"
            write_json(grid_file, {n: [float(v) for v in a] for n, a in zip(ex.inputs, ex.axes)})
        command = shlex.join(["ctpg", "export", str(run_dir), *(["--out", str(out)] if out is not None else []),
                              *(["--grid", str(grid_file)] if grid_file is not None else [])])
    return write_export(ex, out_dir, source=f"{run_dir} (params_best.npy)", command=command)




# -------------------------------------------------------------------- validate
# ------------------------------------------------------ controllers by name
def settings_for(problem: Problem, spec: str, table: Mapping[str, Any] | None = None) -> ValidationSettings:
    """The uncertainty model for a problem: its system's (:attr:`ctpg.System.validation`, else
    :func:`ctpg.signoff.montecarlo.default_settings`), with the ``[validation]`` ``table`` merged over it."""
    base = cfgmod.resolve_system(spec).validation
    settings = default_settings(problem) if base is None else section_from_dict(ValidationSettings, base, "validation")
    return settings.merged(table or {})


def validation_table(path: str | Path | None, only: bool = False) -> dict[str, Any]:
    """The ``[validation]`` table of a TOML file (``only``: refuse other sections)."""
    if path is None:
        return {}
    data = cfgmod.read_toml(path)
    other = sorted(set(data) - {"validation"})
    if only and other:
        raise ConfigError(f"{path}: with a run directory the problem is the run's; the file may only hold [validation], "
                          f"not {', '.join(f'[{k}]' for k in other)}")
    table = data.get("validation", {})
    if not isinstance(table, Mapping):
        raise ConfigError(f"{path}: [validation] must be a table")
    return dict(table)


def run_controller(run_dir: str | Path, label: str | None = None, initial: bool = False) -> tuple[Controller, Any]:
    """The controller of a run directory (its ``config.toml`` and best parameters; ``initial``:
    its initial policy) and its config."""
    run = Path(run_dir)
    if not (run / "config.toml").exists():
        raise ValidationError(f"{run} is not a run directory of the command-line tool (no config.toml)")
    cfg = cfgmod.from_dict(cfgmod.read_toml(run / "config.toml"))
    problem = _signoff_problem(cfg)
    replay = Replay(cfg.experiment.problem, config=str(run / "config.toml"))
    if initial:
        return Controller(label or f"{run.name} (initial)", problem, np.asarray(problem.p0, float), replay), cfg
    p = rundir.load_params(run, problem.n_params)
    return Controller(label or run.name, problem, p, dataclasses.replace(replay, params=str(run))), cfg


def problem_controller(cfg: Any, spec: str, *, case: str | None, config: str | None, gains: Sequence[float] | None,
                       params: str | None) -> Controller:
    """The controller of a problem config: constant ``gains``, ``params`` (a file or run
    directory), or neither: the problem's initial policy (untrained). The problem is the sign-off form
    (:func:`_signoff_problem`: hard limits)."""
    problem = _signoff_problem(cfg)
    replay = Replay(spec, case=case, config=config)
    if gains is not None:
        prob = problem.with_(policy=constant_policy(problem, gains))
        return Controller("gains " + ", ".join(f"{k}={g:g}" for k, g in zip(problem.names.K, gains)), prob,
                          np.asarray(prob.p0, float), dataclasses.replace(replay, gains=tuple(float(g) for g in gains)))
    if params is not None:
        # A run directory's parameters, applied to this config (not the run's own): the replay line names the
        # file, as `ctpg simulate` takes a run directory with its own config only (run_config).
        file = rundir.params_file(params)
        return Controller(file.stem if Path(params).is_file() else Path(params).name, problem,
                          rundir.load_params(file, problem.n_params), dataclasses.replace(replay, params=str(file)))
    return Controller("initial", problem, np.asarray(problem.p0, float), replay)


def split_label(item: str) -> tuple[str, str]:
    """A ``--compare`` entry's ``(LABEL, rest)`` from ``[LABEL=]rest``; LABEL is ``""`` when none is given."""
    label, eq, rest = item.partition("=")
    return (label, rest) if eq else ("", item)


def compared_controller(item: str) -> Controller:
    """A ``--compare`` entry: ``[LABEL=]RUN_DIR`` or ``[LABEL=]CONFIG.toml,PARAMS`` (a full config
    as a run directory keeps it, e.g. ``docs/results/config_constant.toml``, and its parameters). A resolved
    config (:func:`ctpg.runs.files.is_resolved`: marked ``[experiment] resolved = true``, or a run directory's
    ``config.toml``) is read as it is; another file is merged over today's case, as ``--config`` is."""
    label, rest = split_label(item)
    if "," not in rest:
        return run_controller(rest, label or None)[0]
    config, params = rest.split(",", 1)
    exp = cfgmod.read_toml(config).get("experiment", {})
    spec = exp.get("problem") if isinstance(exp, Mapping) else None
    if not isinstance(spec, str):
        raise ValidationError(f"--compare {item}: {config} names no experiment.problem (a run's config.toml does)")
    cfg = cfgmod.load(spec, None, config, ignore=("validation",))
    ctrl = problem_controller(cfg, spec, case=None, config=config, gains=None, params=params)
    return dataclasses.replace(ctrl, label=label) if label else ctrl


def _time_requirement_columns(problem: Problem) -> int:
    """The columns ``samples.csv`` gives a controller's time-domain requirements: a verdict and one robustness each."""
    n = len(time_requirements_of(problem)[0])
    return n + 1 if n else 0


def _check_disk(folder: Path, n: int, values_per_row: int) -> None:
    """Refuse a ``samples.csv`` the disk under ``folder`` cannot hold, with the estimate."""
    need = samples_csv_bytes(n, values_per_row)
    free = shutil.disk_usage(folder).free
    if need > 0.95 * free:
        raise ValidationError(f"validate: samples.csv for {n} samples would take about {need / 1e9:.3g} GB and {folder} has "
                              f"{free / 1e9:.3g} GB free: sample fewer, or leave the file out with --no-samples-csv "
                              "(the summary, report and figures need O(chunk + validation.keep) memory for any number)")


def source_controller(job: str, source: str, *, case: str | None, config: str | None, gains: Sequence[float] | None,
                      params: str | None) -> tuple[Controller, ExperimentConfig, dict[str, Any], Path]:
    """``(controller, config, [validation] table, default output folder)`` of ``ctpg validate`` and
    ``ctpg falsify``'s source: a run directory (its own policy) or a problem (with ``case``,
    ``config``, ``gains`` or ``params``)."""
    src = Path(source)
    if src.is_dir() and (src / "config.toml").exists():
        if gains is not None or params is not None or case is not None:
            raise ValidationError(f"{job} RUN_DIR takes the run's own policy: --gains, --params and --case are for a PROBLEM")
        first, cfg = run_controller(src)
        return first, cfg, validation_table(config, only=True), src / ("validation" if job == "validate" else "falsification")
    cfg = cfgmod.load(source, case, config, ignore=("validation",))
    first = problem_controller(cfg, source, case=case, config=config, gains=gains, params=params)
    return first, cfg, validation_table(config), Path("validation" if job == "validate" else "falsification")


#: What ``ctpg validate`` and ``ctpg falsify`` write into their output folder (``--overwrite`` replaces a
#: folder that holds nothing else): file-name patterns; a name starting with "." and holding ".tmp" is a
#: temporary file of theirs.
OUTPUT_NAMES = {
    "validate": ("summary.json", "samples.csv", "report.md", "figures", "params_*.npy"),
    "falsify": ("falsification.json", "worst.csv", "report.md", "falsification.png", "falsification_worst.png", "params_*.npy"),
}


@dataclasses.dataclass(frozen=True)
class OutputFolder:
    """Where a sign-off command's outputs go: ``path``, the folder named in its files and printed;
    ``staging``, where they are written first when an earlier result in ``path`` is to be replaced
    whole (:meth:`commit` swaps it in; :meth:`discard` drops it and leaves the earlier result)."""

    path: Path
    staging: Path | None = None

    @property
    def written(self) -> Path:
        """The folder the files are written into now."""
        return self.path if self.staging is None else self.staging

    def make(self) -> None:
        """Make the folder the files are written into (an OSError names a file in the way)."""
        if self.staging is None:
            self.path.mkdir(parents=True, exist_ok=True)
        else:
            shutil.rmtree(self.staging, ignore_errors=True)  # a leftover of a killed process with this pid
            self.staging.mkdir()

    def commit(self) -> None:
        """Put the new outputs in place of the earlier ones (a rename each; the old folder is then removed)."""
        if self.staging is None:
            return
        old = self.path.with_name(f".{self.path.name}.old-{os.getpid()}")
        shutil.rmtree(old, ignore_errors=True)  # a leftover of a killed process with this pid
        os.rename(self.path, old)
        os.rename(self.staging, self.path)
        shutil.rmtree(old, ignore_errors=True)

    def discard(self) -> None:
        if self.staging is not None:
            shutil.rmtree(self.staging, ignore_errors=True)


def _entries(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def _foreign(job: str, names: Sequence[str]) -> list[str]:
    """The entries a folder holds that ``job`` does not write."""
    ours = OUTPUT_NAMES[job]
    return [n for n in names if not (any(fnmatch.fnmatchcase(n, pat) for pat in ours) or (n.startswith(".") and ".tmp" in n))]


def output_folder(job: str, out: str | Path | None, default: Path, *, overwrite: bool = False) -> OutputFolder:
    """The output folder of ``ctpg validate`` / ``ctpg falsify`` (``job``), so that a result is never replaced
    silently nor mixed with an earlier one:

    - ``out`` not given: ``default`` (``RUN_DIR/validation``, ``./falsification``, ...) when it does not exist
      or is empty, else the first of ``default-2``, ``default-3``, ... that does not exist or is empty;
    - ``out`` given: used when it does not exist or is empty; a folder that holds files is refused
      (:class:`ctpg.errors.UsageError`) unless ``overwrite``;
    - ``overwrite`` (with ``out``, or without: the default folder itself): the earlier result is replaced
      whole: the new outputs are written into a hidden folder beside it and swapped in when they are
      written (after an interrupt too; an error leaves the earlier result as it was). Only a folder of
      this command's own outputs (:data:`OUTPUT_NAMES`) is replaced; one holding other files is refused.

    Only looks: :meth:`OutputFolder.make` makes the folder (so a refusal leaves the file system as it was).
    """
    given = out is not None
    path = Path(os.path.normpath(out if given else default))  # x/.. is the folder it names
    if not given and not overwrite:
        n = 1
        while path.is_dir() and any(path.iterdir()):
            n += 1
            path = Path(default).with_name(f"{Path(default).name}-{n}")
    if not path.is_dir() or not any(path.iterdir()):
        return OutputFolder(path)  # a file there, or above: make's OSError names it
    names = _entries(path)
    flag = f"--out {path}" if given else f"{path}"
    if not overwrite:
        shown = ", ".join(names[:4]) + (", ..." if len(names) > 4 else "")
        raise UsageError(f"{flag}: holds an earlier result ({shown}); give another folder, leave --out out for a fresh one, "
                         "or add --overwrite to replace it whole")
    foreign = _foreign(job, names)
    if foreign:
        shown = ", ".join(foreign[:4]) + (", ..." if len(foreign) > 4 else "")
        raise UsageError(f"--overwrite {path}: the folder holds files ctpg {job} does not write ({shown}), so it is not "
                         "replaced; remove them or give another folder")
    here = Path.cwd().resolve()
    if path.resolve() in (here, *here.parents):
        raise UsageError(f"--overwrite {path}: that is the working folder (or holds it), which is not replaced; "
                         "run from outside it, or give another folder")
    return OutputFolder(path, path.with_name(f".{path.name}.new-{os.getpid()}"))


def _rebased(files: Sequence[Path], folder: OutputFolder) -> list[Path]:
    """Paths written into ``folder.written``, as they are once the folder is in place."""
    return [folder.path / Path(f).relative_to(folder.written) for f in files]


def replayable(c: Controller, out_dir: Path, write_dir: Path | None = None, *, write: bool = True) -> Controller:
    """``c``, with its parameters written to ``out_dir`` when it has no file a replay line can name
    (into ``write_dir`` when given, the folder that becomes ``out_dir``; ``write=False``: only named, by a
    process of a multi-process run that writes nothing)."""
    if c.replay.has_policy_file:
        return c
    path = out_dir / f"params_{slug(c.label)}.npy"
    if write:
        buf = io.BytesIO()
        np.save(buf, np.asarray(c.p, float))
        atomic_write_bytes((write_dir or out_dir) / path.name, buf.getvalue())
    return dataclasses.replace(c, replay=dataclasses.replace(c.replay, params=str(path)))


def problem_with_requirement_file(problem: Problem, cfg: ExperimentConfig, path: str | Path) -> Problem:
    """``problem`` with the time-domain requirements of the file ``path`` (``--requirements``: a TOML of
    ``[[requirements]]`` tables only, :func:`ctpg.runs.config.load_requirement_file`) in place of its own
    (from the run's or problem's config); its frozen-point ones (margins, poles, which validate, falsify
    and simulate do not judge) are kept, and nothing is retrained.

    Raises:
        ConfigError: a bad file or table (named by the file and key), a frozen-point table in the file
            (``ctpg analyse`` judges those), a name the kept requirements already use.
    """
    from ctpg.model.timedomain import AbstractTimeRequirement

    tables = cfgmod.load_requirement_file(path)
    frozen = [f"requirements[{i}] (kind = {t['kind']!r})" for i, t in enumerate(tables) if not cfgmod.is_time_kind(t["kind"])]
    if frozen:
        raise ConfigError(f"{path}: {', '.join(frozen)}: --requirements takes time-domain requirements (validate, falsify "
                          "and simulate simulate them); frozen-point margins and poles are judged by ctpg analyse on the run's config")
    reqs = cfgmod.requirements_from_tables(tables, problem, cfg, source=str(path))
    kept = tuple(r for r in problem.requirements if not isinstance(r, AbstractTimeRequirement))
    try:
        return problem.with_(requirements=(*kept, *reqs))
    except CtpgError as exc:  # two requirements of one name, say
        raise ConfigError(f"{path}: {exc}") from None


def with_requirement_file(ctrl: Controller, cfg: ExperimentConfig, path: str | Path) -> Controller:
    """``ctrl`` judged against the time-domain requirements of the file ``path``
    (:func:`problem_with_requirement_file`); its replay lines name the file, so that ``ctpg simulate``
    reports the same robustness."""
    return dataclasses.replace(ctrl, problem=problem_with_requirement_file(ctrl.problem, cfg, path),
                               replay=dataclasses.replace(ctrl.replay, requirements=str(path)))


def validate_job(source: str, *, samples: int, seed: int, case: str | None = None, config: str | None = None,
        gains: Sequence[float] | None = None, params: str | None = None, compare: Sequence[str] = (),
        with_initial: bool = False, out: str | Path | None = None, progress: bool = True, figures_on: bool = True,
        command: str = "", label: str | None = None, samples_csv: bool = True, overwrite: bool = False,
        requirements: str | Path | None = None) -> dict[str, Any]:
    """``ctpg validate``: ``source`` is a run directory or a problem (with ``case``, ``config``,
    ``gains`` or ``params`` as ``ctpg simulate`` takes them); ``compare`` adds controllers
    (:func:`compared_controller`: run directories or config-and-parameter pairs),
    ``with_initial`` the source's initial (untrained) policy, all on the same samples. Writes the
    outputs into the folder :func:`output_folder` picks from ``out`` and ``overwrite`` (default
    ``RUN_DIR/validation`` or ``./validation``, numbered when it holds a result); ``samples.csv`` is
    streamed as the chunks go (``samples_csv=False`` leaves it out) and refused up front when the
    disk cannot take it. Ctrl-C writes the outputs of the scenarios done, then raises
    ``KeyboardInterrupt``. ``requirements``: a file of time-domain ``[[requirements]]`` that every controller
    is judged against in place of its own time-domain ones (:func:`with_requirement_file`). Returns
    ``{"summaries": [one per controller], "out": the folder}``."""
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:  # before anything is written
        raise invalid(ValidationError, "validate", "samples", "must be a positive integer", samples)
    first, cfg, table, default_out = source_controller("validate", source, case=case, config=config, gains=gains, params=params)
    if label:
        first = dataclasses.replace(first, label=label)
    settings = settings_for(first.problem, cfg.experiment.problem, table)
    controllers = [first]
    if with_initial and first.label != "initial":
        base = first.problem if gains is None else _signoff_problem(cfg)
        controllers.append(Controller("initial", base, np.asarray(base.p0, float),
                                      dataclasses.replace(first.replay, params=None, gains=None)))
    controllers += [compared_controller(c) for c in compare]
    if requirements is not None:
        controllers = [with_requirement_file(c, cfg, requirements) for c in controllers]
    labels = [c.label for c in controllers]
    for i, c in enumerate(controllers):  # distinct labels for the table and the CSV columns
        if labels.count(c.label) > 1:
            controllers[i] = dataclasses.replace(c, label=f"{c.label}-{i}")
    for c in controllers:
        settings.space(c.problem)  # the uncertainty model is checked on every controller before anything is written
    primary = distributed.is_primary()
    folder = output_folder("validate", out, default_out, overwrite=overwrite)  # every process looks before any writes
    if distributed.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("ctpg validate: output folder chosen")
    if primary:  # in a multi-process run, process 0 alone writes
        folder.make()
    out_dir = folder.path
    try:
        controllers = [replayable(c, out_dir, folder.written, write=primary) for c in controllers]
        show = progress and primary
        if samples_csv and primary:
            _check_disk(folder.written, samples,
                        len(settings.ranges) + 1 + sum(2 + len(STEP_METRICS) + len(settings.peaks)
                                                       + _time_requirement_columns(c.problem) for c in controllers))
        bars: dict[str, Any] = {}
        started = [0.0, 0]

        def on_chunk(label: str, done: int, total: int) -> None:
            interrupts.check()
            bar = bars.get(label) or bars.setdefault(label, progress_bar(total, unit="scenario", desc=f"validate {label}".strip(),
                                                                           enabled=show, leave=False))
            bar.update(done - bar.n)
            now = time.perf_counter()
            if started[1] == 0 and done > 0:
                started[:] = [now, done]  # the first chunk compiles: the rate is measured from the next
            elif started[1] and started[1] < done < total and started[1] * 2 >= done:
                eta = (now - started[0]) / (done - started[1]) * (total - done)
                if eta > 600:
                    _log(f"validate: about {eta / 3600:.1f} h for the remaining {total - done} scenarios; "
                         "Ctrl-C stops and writes what is done")
            if done >= total:
                bar.close()

        with SamplesCsv(folder.written / "samples.csv") as rows:
            result = validate_controllers(controllers, settings, samples, seed, on_chunk=on_chunk,
                              on_rows=rows if samples_csv and primary else None)
            for bar in bars.values():
                bar.close()
            if primary:
                rows.commit()
                write_validation(result, folder.written, figures_on=figures_on, command=command, samples=False)
    except BaseException:
        if primary:
            folder.discard()  # the earlier result, if one is being replaced, stays as it was
        raise
    if primary:
        folder.commit()
    if result.interrupted:
        _log(f"validate: interrupted after {result.n} of {samples} scenarios; {out_dir} holds the outputs of those")
        raise KeyboardInterrupt
    return {"summaries": [s.to_json() for s in result.summaries], "out": str(out_dir)}


# --------------------------------------------------------------------- falsify
def falsify_job(source: str, *, budget: int, seed: int = 0, case: str | None = None, config: str | None = None,
                gains: Sequence[float] | None = None, params: str | None = None, out: str | Path | None = None,
                progress: bool = True, figures_on: bool = True, command: str = "", baseline: bool = True,
                overwrite: bool = False, requirement: str | None = None, requirements: str | Path | None = None,
                search: str | Sequence[str] = ("adjoint",), budget_unit: str = "evaluations") -> dict[str, Any]:
    """``ctpg falsify``: search the uncertainty model of ``ctpg validate`` (the system's, or the
    ``[validation]`` table of ``config``) for the worst scenarios of the source's controller with each
    searcher ``search`` names (``adjoint``, ``ngopt``, ``cma``, ``uniform``: a name, a comma-separated list or a
    list; :func:`ctpg.signoff.falsify.falsify`) and, with ``baseline``, by Monte-Carlo sampling (``uniform``,
    unless named already) at the same budget (in ``budget_unit``: ``evaluations`` or ``forward_solves``) and
    seed; writes ``report.md``, ``worst.csv``, ``falsification.json`` and
    the figure into the folder :func:`output_folder` picks from ``out`` and ``overwrite`` (default
    ``RUN_DIR/falsification`` or ``./falsification``, numbered when it holds a result). Returns
    ``{"searches": [...]}`` (each :meth:`ctpg.signoff.falsify.Falsification.to_json`), ``files`` and
    ``out``. Ctrl-C writes the outputs of the evaluations made (the search cut short says so; a
    baseline not started is named), then raises ``KeyboardInterrupt``.

    With time-domain requirements on the controller's problem (its config's, or ``requirements``, a file
    of ``[[requirements]]`` replacing them, :func:`with_requirement_file`) the searches look for the least
    robustness: of ``requirement`` (a name), else over all of them (:mod:`ctpg.signoff.falsify`), and
    ``falsification_worst.png`` draws the worst scenario's signal against its bounds."""
    from ctpg.reporting.falsification import write_falsification
    from ctpg.signoff.falsify import BUDGET_UNITS, SearchInterrupted, check_budget, falsify, search_named, search_requirements

    if isinstance(budget, bool) or not isinstance(budget, int) or budget < 1:  # before anything is written
        raise invalid(ValidationError, "falsify", "budget", "must be a positive integer", budget)
    if budget_unit not in BUDGET_UNITS:
        raise ValidationError(f"--budget-unit: must be one of {', '.join(BUDGET_UNITS)}, got {budget_unit!r}")
    names = [n.strip() for n in search.split(",")] if isinstance(search, str) else [str(n).strip() for n in search]
    if not names or not all(names):
        raise ValidationError(f"--search: name one or more searchers, comma-separated, got {search!r}")
    names = list(dict.fromkeys(names + (["uniform"] if baseline else [])))
    searchers = [search_named(n, "--search") for n in names]
    for s in searchers:  # a missing package is named before anything is written
        s.check_available()
    ctrl, cfg, table, default_out = source_controller("falsify", source, case=case, config=config, gains=gains, params=params)
    if requirements is not None:
        ctrl = with_requirement_file(ctrl, cfg, requirements)
    reqs = search_requirements(ctrl.problem, requirement, key="--requirement")  # an unknown name before anything is written
    settings = settings_for(ctrl.problem, cfg.experiment.problem, table)
    space = settings.space(ctrl.problem)  # the search space is checked before anything is written
    searches = list(zip(names, searchers))
    check_budget(budget, len(space.names), len(searches), len(reqs or ()))  # a budget beyond memory is refused before too
    shown = "least robustness" if reqs is not None else "worst cost"
    folder = output_folder("falsify", out, default_out, overwrite=overwrite)
    folder.make()
    results = []
    not_run: list[str] = []
    try:
        ctrl = replayable(ctrl, folder.path, folder.written)
        for i, (name, searcher) in enumerate(searches):
            bars: list[Any] = []
            try:
                bars.append(progress_bar(budget, unit="scenario", desc=f"falsify ({name})",
                                         enabled=progress and distributed.is_primary()))

                def on_evaluation(done: int, best: float, bar: Any = bars[0]) -> None:
                    interrupts.check()  # an interrupt Python swallowed stops the search here
                    bar.update(done - bar.n)
                    bar.set_postfix_str(f"{shown} {best:.4g}")

                results.append(falsify(ctrl.problem, ctrl.p, ranges=space, budget=budget, seed=seed, replay=ctrl.replay,
                                       on_evaluation=on_evaluation, requirement=requirement, search=searcher,
                                       budget_unit=budget_unit))
            except KeyboardInterrupt as exc:
                if isinstance(exc, SearchInterrupted):  # the search so far
                    results.append(exc.result)
                    not_run = [n for n, _ in searches[i + 1:]]
                else:  # before the search started (its bar, its checks): it and the next were not run
                    not_run = [n for n, _ in searches[i:]]
                if not results:
                    raise
                break
            finally:
                for bar in bars:
                    bar.close()
        files = write_falsification(results, folder.written, figures_on=figures_on, command=command, title=ctrl.label,
                                    not_run=not_run, problem=ctrl.problem, p=ctrl.p)
    except BaseException:
        folder.discard()  # the earlier result, if one is being replaced, stays as it was
        raise
    folder.commit()
    if not_run or any(r.interrupted for r in results):
        done = ", ".join(f"{r.search} {r.evaluations} of {r.budget}" for r in results)
        _log(f"falsify: interrupted ({done} evaluations{'; not run: ' + ', '.join(not_run) if not_run else ''}); "
             f"{folder.path} holds the outputs of those")
        raise KeyboardInterrupt
    return {"searches": [r.to_json() for r in results], "files": [str(f) for f in _rebased(files, folder)],
            "out": str(folder.path)}
